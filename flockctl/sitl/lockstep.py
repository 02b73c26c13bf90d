"""Lockstep: a whole SITL swarm - sim_bridge and the real agents - on one virtual clock.

``flockctl swarm --lockstep`` flies the same run as ``flockctl swarm`` (config, faults, agent
events, commands, outputs) in one process and one asyncio loop whose clock jumps straight to the
next timer once every task waits (looptime's loop: trio's autojump clock for asyncio). Nothing
waits on the wall, so a run goes as fast as the CPU computes it and two runs of one seed are the
same run, byte for byte.

The code that flies is the code of a real-time run, not a second implementation of it:

- the agents are ``cli_fleet._host_agents`` - lifecycle, law, steering, safety, orphans, table,
  security, flight record - handed a :class:`LockstepEnv` instead of the process's: the
  virtual clock (:class:`VirtualClock`), an in-memory bus (``MemoryBus`` on one ``MemoryHub``)
  instead of a Zenoh session, and signals the runner sends by calling a method;
- the vehicles are ``sim_bridge.SimBridge``, built from the very command line a real-time run
  gives the ``sim-bridge`` process, its ``ScaledClock`` on the loop's (virtual) time;
- the MAVLink and ground-truth bytes go over :class:`DatagramNet`, the loop's own in-process
  datagram network: ``loop.create_datagram_endpoint`` is the one place that differs, so the
  agents' ``udpin:`` links, sim_bridge's sockets and the runner's truth socket are unchanged.

What only real time shows stays in real-time runs: the real Zenoh and UDP path, a busy host's
scheduling, real PX4 (refused here), the web page (refused here). See docs/lockstep.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import dataclasses
import errno
import itertools
import json
import logging
import signal
import socket
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import looptime

from flockctl.errors import ConfigError
from flockctl.swarm import Swarm, SwarmOptions

log = logging.getLogger(__name__)

__all__ = ["T0_UNIX_S", "DatagramNet", "LockstepLoop", "LockstepSwarm", "VirtualClock", "run"]

#: the virtual swarm clock's UNIX time at loop time 0 (2027-01-15 08:00 UTC): fixed, so that
#: every run of a seed stamps the same times
T0_UNIX_S = 1_800_000_000.0

#: looptime's idle passes of the loop before its clock jumps (it lets a chain of awaits that
#: schedules nothing run first); its default is 42. 0, 2 and 42 fly the same trajectory, byte for
#: byte, in the same time within noise (a 4-vehicle flight: 8.3-8.7 s): 2 keeps a little of the guard
NOOP_CYCLES = 2

LOOPBACK = "127.0.0.1"
_TICK_S = 1e-6  # looptime's resolution


class VirtualClock:
    """The swarm clock of a lockstep run: UNIX seconds ``T0_UNIX_S + loop.time()``;
    monotonic seconds ``loop.time()``. Agents, sim_bridge and the runner read this one clock."""

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self._loop = loop

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        if self._loop is None:
            self._loop = asyncio.get_running_loop()
        return self._loop

    def time(self) -> float:
        return T0_UNIX_S + self.loop.time()

    def monotonic(self) -> float:
        return self.loop.time()


# ------------------------------------------------------------------ in-process datagrams


class _Endpoint(asyncio.DatagramTransport):
    """One bound port of a :class:`DatagramNet`: the asyncio DatagramTransport a socket gives."""

    def __init__(self, net: DatagramNet, port: int, protocol: asyncio.DatagramProtocol,
                 remote: tuple[str, int] | None) -> None:
        super().__init__()
        self._net, self.port, self._protocol, self._remote = net, port, protocol, remote
        self._closing = False
        self._sock: socket.socket | None = None
        self.context = contextvars.copy_context()  # the opener's: its datagrams are handled there

    def sendto(self, data, addr=None) -> None:
        if self._closing:
            return
        dst = addr if addr is not None else self._remote
        if dst is None:
            raise ValueError("no destination: the endpoint is not connected")
        self._net.deliver(bytes(data), self.port, dst)

    def _received(self, data: bytes, src: tuple[str, int]) -> None:
        if self._closing:
            return
        if self._remote is not None and src[1] != self._remote[1]:
            return  # a connected socket hears its peer only
        self._protocol.datagram_received(data, src)

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return {"sockname": (LOOPBACK, self.port), "peername": self._remote}.get(name, default)

    def is_closing(self) -> bool:
        return self._closing

    def close(self) -> None:
        if not self._closing:
            self._closing = True
            self._net.unbind(self.port)
            if self._sock is not None:
                self._sock.close()
            self._net.loop.call_soon(self._protocol.connection_lost, None)

    def abort(self) -> None:
        self.close()

    def get_protocol(self) -> asyncio.BaseProtocol:
        return self._protocol

    def set_protocol(self, protocol: asyncio.BaseProtocol) -> None:
        self._protocol = protocol  # type: ignore[assignment]

    def get_write_buffer_size(self) -> int:
        return 0


class DatagramNet:
    """Loopback UDP inside one event loop: ports bound by endpoints, each datagram handed to the
    bound endpoint's protocol on the next pass of the loop (``call_soon``: in send order, never
    reordered, never lost unless nothing is bound there - as loopback UDP)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self._ports: dict[int, _Endpoint] = {}
        self._ephemeral = itertools.count(40000)
        self.datagrams = 0
        self.dropped = 0

    def open(self, protocol_factory: Callable[[], asyncio.DatagramProtocol],
             local_addr: tuple[str, int] | None, remote_addr: tuple[str, int] | None,
             sock: socket.socket | None) -> tuple[_Endpoint, asyncio.DatagramProtocol]:
        if sock is not None:  # bound by the caller: its port is the endpoint's; the socket is
            port = sock.getsockname()[1]  # kept (it holds the port) and closed with the endpoint
        else:
            port = local_addr[1] if local_addr else 0
        if port == 0:
            port = next(p for p in self._ephemeral if p not in self._ports)
        if port in self._ports:
            raise OSError(errno.EADDRINUSE, f"[lockstep] port {port} is bound already")
        protocol = protocol_factory()
        ep = _Endpoint(self, port, protocol, tuple(remote_addr) if remote_addr else None)
        ep._sock = sock
        self._ports[port] = ep
        self.loop.call_soon(protocol.connection_made, ep)
        return ep, protocol

    def unbind(self, port: int) -> None:
        self._ports.pop(port, None)

    def deliver(self, data: bytes, src_port: int, dst: tuple[str, int]) -> None:
        ep = self._ports.get(int(dst[1]))
        self.datagrams += 1
        if ep is None:
            self.dropped += 1
            return
        self.loop.call_soon(ep._received, data, (LOOPBACK, src_port), context=ep.context)


class LockstepLoop(looptime.LoopTimeEventLoop, asyncio.SelectorEventLoop):
    """The selector event loop with looptime's virtual clock (it jumps to the next timer once
    nothing is ready) and :class:`DatagramNet` behind ``create_datagram_endpoint``."""

    #: what makes the stack's default clocks (flockctl/clock.py) read this loop's time
    unix_offset_s = T0_UNIX_S

    def __init__(self) -> None:
        super().__init__(start=0.0, noop_cycles=NOOP_CYCLES)
        self.datagram_net = DatagramNet(self)

    def call_later(self, delay, callback, *args, context=None):
        if 0 < delay < _TICK_S:  # (as call_at's; here also below a float's step at this time)
            delay = _TICK_S
        return super().call_later(delay, callback, *args, context=context)

    def call_at(self, when, callback, *args, context=None):
        # A wait shorter than the clock's tick (1 us) is a tick: a loop "sleep until due" whose
        # due is 1e-16 s away would otherwise wake at the same instant forever (the wall moves
        # on by itself, this clock only when the loop lets it).
        now = self.time()
        if now < when < now + _TICK_S:
            when = now + _TICK_S
        return super().call_at(when, callback, *args, context=context)

    async def create_datagram_endpoint(self, protocol_factory, local_addr=None, remote_addr=None,
                                       *, family=0, proto=0, flags=0, reuse_port=None,
                                       allow_broadcast=None, sock=None):
        return self.datagram_net.open(protocol_factory, local_addr, remote_addr, sock)

    async def getaddrinfo(self, host, port, *, family=0, type=0, proto=0, flags=0):
        # numeric addresses only, resolved here: the default resolver runs in a thread, whose
        # real time would leak into the virtual clock
        return socket.getaddrinfo(host, port, family, type, proto, flags | socket.AI_NUMERICHOST)


def run(main: Coroutine[Any, Any, Any]) -> Any:
    """``asyncio.run(main)`` on a :class:`LockstepLoop`."""
    with asyncio.Runner(loop_factory=LockstepLoop) as runner:
        return runner.run(main)


# ------------------------------------------------------------------ agents as tasks

#: the log file of the agent "process" whose task is running (contextvars follow tasks)
_AGENT_LOG: contextvars.ContextVar[Any] = contextvars.ContextVar("flockctl_lockstep_agent_log",
                                                                 default=None)


class _AgentLogRouter(logging.Handler):
    """An agent task's log records to its own file, as JSON lines stamped on the virtual clock
    (what ``flockctl -v --log-format json agent`` writes), instead of the runner's stderr."""

    def __init__(self, clock: VirtualClock) -> None:
        super().__init__(logging.INFO)
        from flockctl.logs import JsonLinesFormatter

        self.clock = clock
        self.setFormatter(JsonLinesFormatter())

    def emit(self, record: logging.LogRecord) -> None:
        f = _AGENT_LOG.get()
        if f is None:
            return
        record.created = self.clock.time()
        with contextlib.suppress(Exception):
            f.write((self.format(record) + "\n").encode())


class _NotAgents(logging.Filter):
    """On the runner's own handlers: an agent task's records are its file's, and the runner's
    own keep the runner's level (the root is lowered to INFO for the agents' files)."""

    def __init__(self, level: int) -> None:
        super().__init__()
        self.level = level

    def filter(self, record: logging.LogRecord) -> bool:
        return _AGENT_LOG.get() is None and record.levelno >= self.level


class LockstepEnv:
    """``cli_fleet.ProcessEnv`` for an agent task of a lockstep run (see the module docstring)."""

    def __init__(self, swarm: LockstepSwarm, proc: AgentTask) -> None:
        self.swarm, self.proc = swarm, proc
        self.clock = swarm.clock

    def install_signals(self, host, stop) -> None:
        self.proc.host, self.proc.stop = host, stop

    def watch_bus_faults(self, bus, path: Path) -> None:
        from flockctl.cli_fleet import _apply_bus_faults

        self.proc.on_sighup = lambda: _apply_bus_faults(bus, path)

    def link_options(self, cfg):
        return dataclasses.replace(cfg.link, clock=self.clock.monotonic)

    def make_bus(self, cfg, agent_id: int | None, state_source: str):
        from flockctl.security import bus_options
        from flockctl.transport import MemoryBus

        return MemoryBus(self.swarm.hub, cfg.swarm.name, agent_id, cfg.swarm.datum, dims=3,
                         clock=self.clock.monotonic, wall_clock=self.clock.time,
                         state_source=state_source,
                         **bus_options(cfg, clock=self.clock.time, monotonic=self.clock.monotonic))

    def chrony(self):
        return None  # one virtual clock: nothing to synchronise

    def memory_keeper(self):
        return None  # one process for the whole run: its memory is not an agent's


class AgentTask:
    """An agent process of a lockstep run: ``_host_agents`` as a task. It has what
    ``Swarm`` uses of ``asyncio.subprocess.Process``: ``pid``, ``returncode``, ``wait()``,
    ``send_signal()``, ``kill()``; a signal does what the process's handler would."""

    _pids = itertools.count(1_000_000)

    def __init__(self, swarm: LockstepSwarm, coro_fn: Callable[[LockstepEnv], Coroutine],
                 logf) -> None:
        self.pid = next(self._pids)
        self.returncode: int | None = None
        self.host = None  # cli_fleet._Host, once the agents install their "signal handlers"
        self.stop: Callable[[], None] | None = None
        self.on_sighup: Callable[[], None] | None = None
        self._killed = False
        self._logf = logf
        env = LockstepEnv(swarm, self)
        self.task = asyncio.get_running_loop().create_task(self._main(coro_fn(env)),
                                                           name=f"agent-process-{self.pid}")

    async def _main(self, coro: Coroutine) -> None:
        _AGENT_LOG.set(self._logf)
        try:
            code = await coro
        except asyncio.CancelledError:
            code = -signal.SIGKILL if self._killed else 130
        except BaseException as exc:  # as a crashed process: exit 1, logged
            log.error("agent process %d failed: %r", self.pid, exc, exc_info=exc)
            code = 1
        self.returncode = -signal.SIGKILL if self._killed else int(code)
        with contextlib.suppress(Exception):
            self._logf.flush()

    async def wait(self) -> int:
        await asyncio.shield(self.task)
        return self.returncode  # type: ignore[return-value]

    def kill(self) -> None:
        """SIGKILL: nothing more leaves the process - its links and bus are cut first - then it
        stops (its cleanup runs into closed transports, as a killed process's would not run)."""
        if self.returncode is not None or self._killed:
            return
        self._killed = True
        host = self.host
        if host is not None:
            for link in host.links.values():
                tr = getattr(link, "_transport", None)
                if tr is not None:
                    with contextlib.suppress(Exception):
                        tr.close()
            for bus in host.buses.values():
                with contextlib.suppress(Exception):
                    bus._hub.drop(bus)  # its session gone: its liveliness token with it
        self.task.cancel()

    def send_signal(self, sig: int) -> None:
        if self.returncode is not None:
            raise ProcessLookupError(self.pid)
        if sig == signal.SIGKILL:
            self.kill()
        elif sig in (signal.SIGTERM, signal.SIGINT):
            if self.stop is not None:
                self.stop()
            else:
                self.task.cancel()
        elif sig in (signal.SIGUSR1, signal.SIGUSR2):
            if self.host is not None:
                self.host.set_muted(sig == signal.SIGUSR1)
        elif sig == signal.SIGHUP:
            if self.on_sighup is not None:
                self.on_sighup()
        else:
            raise ValueError(f"lockstep agents take SIGKILL, SIGTERM, SIGINT, SIGUSR1/2, SIGHUP, not {sig}")


class _InProcessBridge:
    """``sim_bridge.process.BridgeProcess``'s interface over an in-process ``SimBridge``, built
    from the same command line."""

    def __init__(self, args: list[str]) -> None:
        self.args = list(args)
        self.bridge = None
        self.ready: dict[str, Any] = {}

    async def __aenter__(self) -> _InProcessBridge:
        from sim_bridge.bridge import SimBridge
        from sim_bridge.cli import config_from_args, parse_args

        self.bridge = SimBridge(config_from_args(parse_args(self.args)))
        await self.bridge.start()
        self.ready = json.loads(json.dumps({"vehicles": self.bridge.n, **self.bridge.ports()}))
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self.bridge is not None:
            await self.bridge.close()


class LockstepSwarm(Swarm):
    """A :class:`flockctl.swarm.Swarm` on one virtual clock (module docstring). Run it in a
    :class:`LockstepLoop` (:func:`run`)."""

    def __init__(self, opts: SwarmOptions):
        refuse = [("autopilot px4", (opts.autopilot or "") == "px4"),
                  ("a web page (--monitor)", bool(opts.monitor)),
                  ("the MAVSDK link (its server runs in real time, in threads)", opts.link == "mavsdk")]
        for what, bad in refuse:
            if bad:
                raise ConfigError(f"lockstep runs sim_bridge and the pymavlink link only, not {what}",
                                  key="lockstep")
        if not isinstance(asyncio.get_running_loop(), LockstepLoop):
            raise RuntimeError("a LockstepSwarm runs in a LockstepLoop (flockctl.sitl.lockstep.run)")
        # hosting is a real-time matter: one task per agent, as one process per vehicle
        opts = dataclasses.replace(opts, allow_overload=True, status=False, agents_per_process=1)
        super().__init__(opts, clock=VirtualClock())
        if self.autopilot == "px4":
            raise ConfigError("lockstep runs sim_bridge, not real PX4 ([sitl] autopilot)", key="lockstep")
        from flockctl.transport import MemoryHub

        self.hub = MemoryHub()
        self._log_router: _AgentLogRouter | None = None
        self._saved_logging: tuple[int, list[tuple[logging.Handler, logging.Filter]]] | None = None

    def host_groups(self) -> list[tuple[int, ...]]:
        return [(i,) for i in range(self.n_flock)]

    async def __aenter__(self) -> LockstepSwarm:
        self._route_agent_logs()
        try:
            await super().__aenter__()
        except BaseException:
            self._unroute_agent_logs()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        try:
            await super().__aexit__(*exc)
        finally:
            self._unroute_agent_logs()

    def _route_agent_logs(self) -> None:
        root = logging.getLogger()
        level = root.getEffectiveLevel()
        filt = _NotAgents(level)
        saved = []
        for h in root.handlers:
            h.addFilter(filt)
            saved.append((h, filt))
        self._saved_logging = (root.level, saved)
        self._log_router = _AgentLogRouter(self.clock)
        root.addHandler(self._log_router)
        root.setLevel(min(level, logging.INFO))  # the agents' files hold INFO, as `flockctl -v`

    def _unroute_agent_logs(self) -> None:
        root = logging.getLogger()
        if self._log_router is not None:
            root.removeHandler(self._log_router)
            self._log_router = None
        if self._saved_logging is not None:
            level, saved = self._saved_logging
            for h, f in saved:
                h.removeFilter(f)
            root.setLevel(level)
            self._saved_logging = None

    def _runner_bus(self, zc, guards: dict[str, Any]):
        from flockctl.swarm import RELAY_PERIOD_S
        from flockctl.transport import MemoryBus

        sw = self.cfg.swarm
        return MemoryBus(self.hub, sw.name, None, sw.datum, dims=3, clock=self.clock.monotonic,
                         wall_clock=self.clock.time,
                         relay_period_s=RELAY_PERIOD_S if self.opts.use_relay else None, **guards)

    def _bridge_process(self, args: list[str]):
        return _InProcessBridge(args)

    async def _launch_agents(self, ids: tuple[int, ...], argv: list[str], logf) -> Any:
        from flockctl.cli import build_parser
        from flockctl.cli_fleet import _host_agents, agent_setup

        args = build_parser().parse_args(argv)
        targets, cfg, kind, source, bus_faults = agent_setup(args)
        return AgentTask(self, lambda env: _host_agents(targets, cfg, kind, source, bus_faults, env=env),
                         logf)
