"""CLI commands of the flying side.

    flockctl agent --id ID [--config FILE] [--mavlink URL] [--link pymavlink|mavsdk]
    flockctl swarm [--vehicles N] [--config FILE] [--duration S] [--out DIR] [--link ...]
    flockctl preflight [--config FILE] --mavlink URL [--id ID]
    flockctl keys  init [--out DIR] [--swarm NAME] [--agents N]

The ground station's commands (``flockctl gcs ...``, ``flockctl replay``) are in flockctl/gcs/cli.py.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

log = logging.getLogger("flockctl")

DEFAULT_MAVLINK = "udpin:0.0.0.0:14540"
HOST_SWITCH_INTERVAL_S = 0.001  # several agents in one process: see _host_agents


def _vec2(text: str) -> tuple[float, float]:
    try:
        vx, vy = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError("expected two numbers: VX,VY (m/s) or E,N (m), east and north") from None
    return vx, vy


def _zenoh_overrides(cfg, args):
    """Apply --zenoh-* command line overrides to the config's ZenohConfig."""
    from dataclasses import replace

    z = cfg.zenoh
    changes = {}
    if getattr(args, "zenoh_mode", None):
        changes["mode"] = args.zenoh_mode
    if getattr(args, "zenoh_connect", None):
        changes["connect"] = tuple(args.zenoh_connect)
    if getattr(args, "zenoh_listen", None):
        changes["listen"] = tuple(args.zenoh_listen)
    if getattr(args, "no_multicast", False):
        changes["multicast_scouting"] = False
    return cfg.with_(zenoh=replace(z, **changes)) if changes else cfg


def _security_overrides(cfg, args):
    """``--keys DIR``: security on with the keys in DIR (overrides the config's [security]);
    ``--mavlink-signing``: sign the autopilot link with DIR/mavlink.key."""
    keys = getattr(args, "keys", None)
    if keys:
        cfg = cfg.with_(security=cfg.security.with_(enabled=True, keys_dir=str(Path(keys).resolve()),
                                                    base_dir=""))
    if getattr(args, "mavlink_signing", False):
        cfg = cfg.with_(security=cfg.security.with_(mavlink_signing=True))
    return cfg


def _add_zenoh_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--keys", metavar="DIR",
                   help="security on with the swarm's keys in DIR (flockctl keys init)")
    p.add_argument("--zenoh-mode", choices=["peer", "client", "router"])
    p.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.1:7447 (repeatable)")
    p.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT")
    p.add_argument("--no-multicast", action="store_true", help="disable Zenoh multicast scouting")


# ---------------------------------------------------------------------------------- agent


def cmd_agent(args: argparse.Namespace) -> int:
    import asyncio
    from flockctl.transport.zenoh_bus import AGENT_RUNTIME, use_runtime

    targets, cfg, kind, source, bus_faults = agent_setup(args)
    if len(targets) == 1:
        # one agent in this process: one Zenoh worker thread (docs/zenoh.md); a process hosting
        # many agents keeps Zenoh's defaults (measure before changing that)
        use_runtime(AGENT_RUNTIME)
    return asyncio.run(_host_agents(targets, cfg, kind, source, bus_faults))


def agent_setup(args: argparse.Namespace) -> tuple[list[tuple[int, str]], Any, str, str, Path | None]:
    """``flockctl agent``'s command line -> (targets, config, link kind, state source, bus
    faults file): what ``_host_agents`` flies (a lockstep run parses the same command line)."""
    from flockctl.agent import load_agent_config

    targets = _agent_targets(args)
    cfg = load_agent_config(args.config, law=args.law, record_dir=args.record_dir,
                            state_dir=args.state_dir)
    cfg = _security_overrides(_zenoh_overrides(cfg, args), args)
    source = "digest" if args.zenoh_digest else "direct"
    return targets, cfg, args.link, source, args.bus_faults


def _agent_targets(args: argparse.Namespace) -> list[tuple[int, str]]:
    """``--id`` / ``--mavlink`` pairs: one agent (the onboard case), or several hosted in this
    process (SITL swarms at scale: docs/performance.md), the k-th --id flying the k-th --mavlink."""
    from flockctl.errors import ConfigError

    ids = args.id
    urls = args.mavlink or [DEFAULT_MAVLINK]
    if len(ids) != len(urls):
        raise ConfigError(f"{len(ids)} --id but {len(urls)} --mavlink: hosting several agents "
                          "needs one --mavlink per --id, in the same order", key="--mavlink")
    if len(set(ids)) != len(ids):
        raise ConfigError("an id is given twice", key="--id")
    if len(set(urls)) != len(urls):
        raise ConfigError("two agents cannot fly one autopilot link", key="--mavlink")
    bad = [i for i in ids if not 0 <= i <= 65534]
    if bad:
        raise ConfigError(f"must be in 0..65534, got {bad[0]}", key="--id")
    if len(ids) > 1 and args.bus_faults is not None:
        raise ConfigError("is for one agent per process", key="--bus-faults")
    return list(zip(ids, urls))


def _apply_bus_faults(bus, path: Path) -> None:
    """(Re)read the bus fault file (SIGHUP) and apply it; a bad file is logged, never fatal."""
    from flockctl.errors import ConfigError
    from flockctl.transport.faults import load_bus_faults

    try:
        bus.set_faults(load_bus_faults(path))
    except ConfigError as exc:
        log.error("bus faults not applied: %s", exc)


def _write_bus_counters(bus, agent_id: int, record_dir: str | None) -> None:
    """Append the bus's counters (what it refused) to RECORD_DIR/agent_<id>_bus.jsonl at exit:
    the chaos report's 'bad inputs rejected' (flockctl/chaos.py)."""
    if not record_dir:
        return
    import json
    import time

    c = bus.counters()
    row = {"agent": agent_id, "t_unix_s": time.time(),
           "invalid": {k.name: v for k, v in c.invalid.items() if v},
           "rejected": dict(c.rejected), "datum_mismatch": c.datum_mismatch,
           "duplicates": c.duplicates, "overflow": c.overflow,
           "received": {k.name: v for k, v in c.received.items() if v}}
    try:
        with open(Path(record_dir) / f"agent_{agent_id}_bus.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
    except OSError as exc:
        log.warning("agent %d: bus counters not written: %s", agent_id, exc)


class _Host:
    """The agents of this process, for the process-wide signal handlers."""

    def __init__(self) -> None:
        self.agents: dict[int, Any] = {}
        self.buses: dict[int, Any] = {}  # agent id -> its open bus
        self.links: dict[int, Any] = {}  # agent id -> its open autopilot link

    def set_muted(self, muted: bool) -> None:
        for agent in self.agents.values():
            agent.set_muted(muted)


class ProcessEnv:
    """What an agent process takes from its computer: the wall clock, Zenoh, the OS's signals,
    chrony. A lockstep run (flockctl/sitl/lockstep.py) hands ``_host_agents`` its own: a virtual
    clock, an in-memory bus and signals sent by the runner, the agent code unchanged."""

    clock = None  # the agent's default: SystemClock

    def install_signals(self, host: _Host, stop) -> None:
        import asyncio
        import signal

        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop)
        # SIGUSR1 / SIGUSR2: mute / unmute the agents' bus traffic (a lost network, for tests)
        loop.add_signal_handler(signal.SIGUSR1, host.set_muted, True)
        loop.add_signal_handler(signal.SIGUSR2, host.set_muted, False)

    def watch_bus_faults(self, bus, path: Path) -> None:
        import asyncio
        import signal

        asyncio.get_running_loop().add_signal_handler(signal.SIGHUP, _apply_bus_faults, bus, path)

    def link_options(self, cfg):
        return cfg.link

    def make_bus(self, cfg, agent_id: int | None, state_source: str):
        from flockctl.security import bus_options
        from flockctl.transport import ZenohBus

        return ZenohBus(cfg.swarm.name, agent_id, cfg.swarm.datum, config=cfg.zenoh, dims=3,
                        state_source=state_source, **bus_options(cfg))

    def chrony(self):
        from flockctl.preflight import chrony_tracking

        return chrony_tracking

    def memory_keeper(self):
        """The process's heap trimmer (flockctl/agent/memory.py): a flood's memory given back."""
        from flockctl.agent.memory import MemoryKeeper

        return MemoryKeeper()


PROCESS_ENV = ProcessEnv()


async def _host_agents(targets: list[tuple[int, str]], cfg, kind: str, state_source: str = "direct",
                       bus_faults: Path | None = None, env: ProcessEnv = PROCESS_ENV,
                       host: _Host | None = None) -> int:
    """Run the agents of ``targets`` in this process until each ends; the exit code is the
    agent's (one agent), else 0 if every agent's is 0, else the largest.

    One agent is the onboard case. Several (a SITL swarm's host, ``flockctl swarm
    --agents-per-process``) each run ``_run_agent`` unchanged: their own autopilot link, their own
    Zenoh session and bus, their own tasks, sharing this process's event loop (so their ticks
    take turns on one core), Zenoh's runtime threads and the signals: SIGTERM / SIGINT stop them
    all, SIGUSR1 / SIGUSR2 mute / unmute them all (--bus-faults: one agent only). One agent's
    failure does not stop the others."""
    import asyncio

    task = asyncio.current_task()
    host = host if host is not None else _Host()
    env.install_signals(host, task.cancel)
    keeper = env.memory_keeper()
    keeping = asyncio.create_task(keeper.run(), name="memory") if keeper is not None else None
    try:
        return await _host_targets(targets, cfg, kind, state_source, bus_faults, env, host)
    finally:
        if keeping is not None:
            keeping.cancel()


async def _host_targets(targets, cfg, kind, state_source, bus_faults, env, host) -> int:
    import asyncio

    if len(targets) == 1:
        (agent_id, url), = targets
        return await _run_agent(agent_id, cfg, url, kind, state_source, bus_faults, host, env)
    log.info("hosting %d agents: %s", len(targets), ", ".join(str(i) for i, _ in targets))
    # Zenoh hands query replies, queryables and liveliness to Python on its own threads, each
    # call waiting for the GIL; with many agents busy on the loop thread every hand-over waited
    # the default 5 ms switch interval (at t0 every agent queries every p(0): ticks stalled
    # 1.2-1.7 s in a host of 15). 1 ms: the loop thread yields the GIL to them sooner.
    sys.setswitchinterval(HOST_SWITCH_INTERVAL_S)
    runs = [asyncio.create_task(_run_agent(i, cfg, url, kind, state_source, None, host, env),
                                name=f"agent-{i}") for i, url in targets]
    try:
        codes = await asyncio.gather(*runs, return_exceptions=True)
    except asyncio.CancelledError:  # a signal: every agent stops as a lone one would
        for r in runs:
            r.cancel()
        await asyncio.gather(*runs, return_exceptions=True)
        return 130
    out = []
    for (agent_id, _), code in zip(targets, codes):
        if isinstance(code, BaseException):  # as main() would have exited for a lone agent
            from flockctl.errors import FlockctlError
            from flockctl.exitcodes import exit_code_for

            log.error("agent %d: failed: %r", agent_id, code, exc_info=code)
            code = exit_code_for(code) if isinstance(code, FlockctlError) else 1
        out.append(int(code))
    return max(out)


async def _run_agent(agent_id: int, cfg, url: str, kind: str, state_source: str = "direct",
                     bus_faults: Path | None = None, host: _Host | None = None,
                     env: ProcessEnv = PROCESS_ENV) -> int:
    import asyncio
    from flockctl.agent import Agent
    from flockctl.autopilot import open_link

    host = host if host is not None else _Host()
    from flockctl.security.keys import load_mavlink_key

    signing_key = load_mavlink_key(cfg.security)
    if signing_key is not None and kind != "pymavlink":
        from flockctl.errors import ConfigError

        raise ConfigError("MAVLink signing needs the pymavlink link (MAVSDK cannot sign, "
                          "docs/security.md)", key="security.mavlink_signing")
    options = env.link_options(cfg)
    link = (open_link(url, kind, options=options) if signing_key is None else
            open_link(url, kind, options=options, signing_key=signing_key, accept_unsigned=False))
    bus = env.make_bus(cfg, agent_id, state_source)
    host.links[agent_id], host.buses[agent_id] = link, bus
    if bus.secure:
        log.info("agent %d: security on (keys %s)", agent_id, cfg.security.keys_path)
    try:
        async with link:
            if cfg.preflight.at_startup:  # the checklist before the id is claimed on the bus
                from flockctl.preflight import log_report, run_preflight

                report = await run_preflight(  # the bus: a large swarm's relay (one digest,
                    cfg, link, agent_id,  # not N states); the keys: it must read MACs
                    bus_factory=lambda: env.make_bus(cfg, None, state_source),
                    chrony=env.chrony(), early_listen=True)
                log_report(report, log, prefix=f"agent {agent_id}: ")
                if not report.ok:
                    log.error("agent %d: preflight failed: not taking off", agent_id)
                    return report.exit_code()
            async with bus:
                agent = host.agents[agent_id] = Agent(agent_id, cfg, link, bus, clock=env.clock)
                if bus_faults is not None:  # chaos tests: receive-path faults, re-read on SIGHUP
                    _apply_bus_faults(bus, bus_faults)
                    env.watch_bus_faults(bus, bus_faults)
                try:
                    code = await agent.run()
                finally:
                    host.agents.pop(agent_id, None)
                    _write_bus_counters(bus, agent_id, cfg.agent.record_dir)
    except asyncio.CancelledError:
        log.warning("agent %d: stopped by signal", agent_id)
        return 130
    log.info("agent %d: exit %s", agent_id, code.name)
    return int(code)


# ---------------------------------------------------------------------------------- preflight


def cmd_preflight(args: argparse.Namespace) -> int:
    import asyncio
    from flockctl.agent import load_agent_config

    cfg = _zenoh_overrides(load_agent_config(args.config), args)
    if args.listen is not None:
        from dataclasses import replace

        cfg = cfg.with_(preflight=replace(cfg.preflight, listen_s=args.listen))
    return asyncio.run(_preflight(cfg, args))


async def _preflight(cfg, args) -> int:
    from flockctl.autopilot import open_link
    from flockctl.preflight import run_preflight

    async with open_link(args.mavlink, args.link, options=cfg.link) as link:
        report = await run_preflight(cfg, link, args.id)
    for line in report.lines():
        print(line)
    print(report.summary())
    return report.exit_code()


# ---------------------------------------------------------------------------------- swarm


def cmd_swarm(args: argparse.Namespace) -> int:
    import asyncio
    from flockctl.swarm import SwarmOptions, print_summary

    opts = SwarmOptions(
        vehicles=args.vehicles, reserve=args.reserve, duration_s=args.duration,
        out_dir=Path(args.out), link=args.link,
        config=args.config, law=args.law, migrate_m_s=args.migrate, goto_m=args.goto, seed=args.seed,
        faults=args.faults, plots=not args.no_plots, packet_loss=args.packet_loss,
        relay={"auto": None, "on": True, "off": False}[args.relay],
        secure=args.secure,
        monitor=args.monitor, record=not args.no_record, status=not args.no_status,
        bridges=args.bridges, agents_per_process=args.agents_per_process,
        autopilot=args.autopilot, px4_build=args.px4_build, allow_overload=args.allow_overload,
        lockstep=args.lockstep,
    )
    if opts.lockstep:
        from flockctl.sitl import lockstep

        summary = lockstep.run(_run_swarm_until_signal(opts))
    else:
        summary = asyncio.run(_run_swarm_until_signal(opts))
    print_summary(summary)
    if summary.get("stopped"):
        return 128 + _STOP_SIGNALS[summary["stopped"]]  # as a shell reports a signal's end
    return 0 if summary["ok"] else 1


#: the signals that stop a swarm: the flock lands, then everything the run started stops
_STOP_SIGNALS = {"SIGTERM": 15, "SIGHUP": 1, "SIGINT": 2}


async def _run_swarm_until_signal(opts) -> dict:
    """``run_swarm`` with SIGTERM / SIGHUP / SIGINT handled: the first lands the flock and stops
    everything (agents, sim_bridge, PX4) within the landing bound; a second stops everything at
    once (the run's exit stack still stops each process by its PID)."""
    import asyncio
    import signal

    from flockctl.swarm import run_swarm

    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    holder: dict = {}

    def on_signal(name: str) -> None:
        sw = holder.get("swarm")
        if sw is None or sw.stop_requested is not None:
            task.cancel()  # before the swarm exists, or a second signal: stop at once
        else:
            sw.request_stop(name)

    for name in _STOP_SIGNALS:
        loop.add_signal_handler(getattr(signal, name), on_signal, name)
    try:
        return await run_swarm(opts, announce=lambda line: print(line, flush=True),
                               on_swarm=lambda sw: holder.__setitem__("swarm", sw))
    except asyncio.CancelledError:
        sw = holder.get("swarm")
        reason = sw.stop_requested if sw is not None and sw.stop_requested else "SIGTERM"
        return {"ok": False, "stopped": reason, "out_dir": str(opts.out_dir),
                "note": "stopped at once (a second signal): nothing written"}
    finally:
        for name in _STOP_SIGNALS:
            loop.remove_signal_handler(getattr(signal, name))


def add_commands(sub: "argparse._SubParsersAction") -> None:
    """Register the flying-side subcommands on the ``flockctl`` parser."""
    p = sub.add_parser("agent", help="the onboard agent: fly one drone in the flock")
    p.add_argument("--id", type=int, required=True, action="append",
                   help="agent id (0..65534), unique in the swarm; repeat --id and --mavlink to host "
                        "several agents in this process (SITL swarms, docs/performance.md)")
    p.add_argument("--config", type=Path, help="swarm TOML (default: embedded defaults)")
    p.add_argument("--mavlink", action="append",
                   help="autopilot URL: udpin:HOST:PORT, udpout:HOST:PORT, serial:/dev/ttyX:BAUD "
                        f"(default {DEFAULT_MAVLINK})")
    p.add_argument("--link", choices=["pymavlink", "mavsdk"], default="pymavlink")
    p.add_argument("--law", choices=["field", "position", "nothreshold"],
                   help="flocking law (default: the config's, else field)")
    p.add_argument("--record-dir", help="write the flight record here")
    p.add_argument("--state-dir", help="where p(0) is persisted for restarts")
    p.add_argument("--zenoh-digest", action="store_true",
                   help="take neighbours' states from the router's relay digest (large swarms)")
    p.add_argument("--mavlink-signing", action="store_true",
                   help="MAVLink 2 signing with the autopilot (key: KEYS/mavlink.key; pymavlink only)")
    p.add_argument("--bus-faults", type=Path, metavar="FILE",
                   help="chaos tests: loss / delay / partition of the bus's receive path from this "
                        "JSON file, re-read on SIGHUP (docs/reliability.md)")
    _add_zenoh_args(p)
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("preflight", help="checklist before a flight: PASS / WARN / FAIL per item",
                       description="The checklist the agent also runs at start-up (docs/field.md): "
                                   "autopilot, PX4 parameters, GNSS, EKF, datum, clock, Zenoh, battery. "
                                   "Exit 0 without FAIL, 8 on any FAIL.")
    p.add_argument("--config", type=Path, help="swarm TOML (default: embedded defaults)")
    p.add_argument("--mavlink", required=True,
                   help="autopilot URL: udpin:HOST:PORT, udpout:HOST:PORT, serial:/dev/ttyX:BAUD")
    p.add_argument("--id", type=int, help="this agent's id: checked not taken by a live member")
    p.add_argument("--link", choices=["pymavlink", "mavsdk"], default="pymavlink")
    p.add_argument("--listen", type=float, help="listen to the swarm this long, s (default [preflight] listen_s)")
    _add_zenoh_args(p)
    p.set_defaults(func=cmd_preflight)

    p = sub.add_parser("swarm", help="SITL swarm: sim_bridge vehicles flown by real agent processes")
    p.add_argument("--vehicles", "-n", type=int, default=10)
    p.add_argument("--config", type=Path, help="swarm TOML (default: embedded defaults)")
    p.add_argument("--duration", type=float, default=100.0, help="flocking time, s (default 100)")
    p.add_argument("--out", default="out/swarm")
    p.add_argument("--link", choices=["pymavlink", "mavsdk"], default="pymavlink")
    p.add_argument("--law", choices=["field", "position", "nothreshold"])
    p.add_argument("--migrate", type=_vec2, help="migration velocity VX,VY (m/s, east, north)")
    p.add_argument("--goto", type=_vec2,
                   help="at t0, send GOTO E,N (m, ENU about the datum; the spawn is centred on 0,0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reserve", type=int, default=0, metavar="K",
                   help="K more vehicles on the ground (ids N..N+K-1), agents started by a join event")
    p.add_argument("--faults", help="fault file (TOML/JSON): sim_bridge's [[event]] tables and"
                   " agent-side [[agent_event]] tables (docs/agent.md)")
    p.add_argument("--packet-loss", type=float, default=0.0,
                   help="loss ratio on every MAVLink link, both ways (0..1)")
    p.add_argument("--bridges", type=int, default=1,
                   help="sim_bridge processes to split the vehicles over (--first-id ranges; "
                        "docs/sim_bridge.md)")
    p.add_argument("--agents-per-process", type=int, metavar="K",
                   help="host K agents in each agent process; default: chosen for this host (one "
                        "a process, as on vehicles, while that holds real time; else one process "
                        "per core; docs/performance.md)")
    p.add_argument("--allow-overload", action="store_true",
                   help="fly a requested --agents-per-process even where it is predicted not to "
                        "hold real time")
    p.add_argument("--lockstep", action="store_true",
                   help="the whole run in this process on a virtual clock: as fast as the CPU "
                        "allows, the same twice for a seed (sim_bridge and pymavlink only; "
                        "docs/lockstep.md)")
    p.add_argument("--relay", choices=["auto", "on", "off"], default="auto",
                   help="Zenoh state relay (one digest per 50 ms instead of N states): auto = on above 10 vehicles")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--secure", action="store_true",
                   help="security on: fresh keys in OUT/keys, signed commands and epochs, "
                        "authenticated states (docs/security.md)")
    p.add_argument("--monitor", metavar="[HOST:]PORT",
                   help="serve the ground station's live page for the run (e.g. 8470: loopback)")
    p.add_argument("--no-record", action="store_true",
                   help="do not record the swarm traffic to <out>/recording.mcap")
    p.add_argument("--no-status", action="store_true", help="no live status on stderr while it runs")
    p.add_argument("--autopilot", choices=["sim_bridge", "px4"],
                   help="the vehicles: sim_bridge (built in) or px4 (real PX4 SITL instances, "
                        "docs/px4_sitl.md); default: the config's [sitl] autopilot, else sim_bridge")
    p.add_argument("--px4-build", type=Path, metavar="DIR",
                   help="a PX4 SITL build folder (bin/px4, etc/: PX4-Autopilot's "
                        "build/px4_sitl_default); default: [sitl] px4_build, else $FLOCKCTL_PX4_BUILD")
    p.set_defaults(func=cmd_swarm)

    p = sub.add_parser("keys", help="the swarm's keys: Ed25519 ground-station key, swarm key, TLS")
    p.add_argument("action", choices=["init"])
    p.add_argument("--out", default="keys", help="directory to write (default: keys/)")
    p.add_argument("--swarm", default="demo", help="swarm name (TLS names, ACL key space)")
    p.add_argument("--agents", type=int, default=10, help="agent certificates and ACL rules 0..N-1")
    p.add_argument("--router", default="tls/127.0.0.1:7447", help="the router's TLS endpoint")
    p.add_argument("--host", action="append", help="router host name / IP in the certificates")
    p.add_argument("--no-tls", action="store_true", help="only the application keys")
    p.add_argument("--force", action="store_true", help="replace existing keys")
    p.set_defaults(func=cmd_keys)


def cmd_keys(args: argparse.Namespace) -> int:
    from flockctl.security import init_keys

    files = init_keys(args.out, swarm=args.swarm, agents=args.agents, tls=not args.no_tls,
                      hosts=tuple(args.host or ("127.0.0.1", "localhost")),
                      router_endpoint=args.router, force=args.force)
    print(f"flockctl keys: {len(files)} files in {args.out}/")
    print(f"  ground station only : {args.out}/gcs.key (Ed25519 private; keep it off the drones)")
    print(f"  every agent         : {args.out}/gcs.pub, {args.out}/swarm.key"
          f"{', ' + args.out + '/tls/agent-<id>.*' if not args.no_tls else ''}")
    print("  then [security] enabled = true, keys_dir = ... in the swarm config (docs/security.md)")
    return 0
