"""``flockctl swarm``: a SITL swarm - ``sim_bridge`` vehicles flown by real agent processes.

One ``sim_bridge`` process with N vehicles on the ground (spawned in the paper's initial square,
scaled to N), N ``flockctl agent`` processes (each its own Zenoh session, client of a router the
runner hosts, and its own MAVLink link over UDP), a ground station (start, epoch, land over Zenoh)
and a recorder of ``sim_bridge``'s ground truth (its documented side channel, not the agents'
reports). The run writes what ``flockctl sim`` writes, computed from the vehicles' true states:
``metrics.csv``, ``trajectory.npz``, ``summary.json`` and the figures, plus per-agent flight
records (``records/``) and logs (``logs/``).

``Swarm`` is the programmable form used by the fault tests (kill/restart an agent, fail a
motor, lossy links, a garbage publisher); ``run_swarm`` is the default script.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from flockctl.agent import load_agent_config
from flockctl.agent.runner import Clock, SystemClock
from flockctl.errors import ConfigError
from flockctl.gcs.delivery import deliver
from flockctl.model import flock_metrics
from flockctl.model.metrics import METRIC_COLUMNS
from flockctl.ports import free_tcp_port, free_udp_ports
from flockctl.sim import SimConfig, SimResult, write_outputs
from flockctl.sitl.hosting import host_health, plan_hosting
from flockctl.swarm_events import FaultPlan, HostileSpec, VehicleEvent, load_fault_plan
from flockctl.transport.faults import BusFaults
from flockctl.transport import (
    AgentState,
    Command,
    CommandKind,
    Lifecycle,
    StartEpoch,
    ZenohBus,
    ZenohConfig,
    new_command_id,
)

log = logging.getLogger(__name__)

ON_GROUND = 1
RELAY_AUTO_N = 10  # bench_swarm: N = 15 misses 20 Hz without it (10.3 % CPU per agent), holds with it (7.8 %)
RELAY_PERIOD_S = 0.05
#: The runner's bus receives by polling (ZenohBus ``receive_poll_s``): Zenoh queues the N agents'
#: states and the loop takes them in batches this often, and before each relay digest and each
#: ground-station tick, instead of a Python callback on a Zenoh thread and a loop wake-up per
#: sample. The recording's receive time of a payload is when the loop took it (<= this late).
RECEIVE_POLL_S = 0.01
#: sim_bridge's slow velocity bias in a swarm run, fitted to real PX4 v1.16 SIH
#: (benchmarks/fidelity_px4.py, docs/sim_bridge.md "Fidelity"); sim_bridge's own default is off
SIM_BRIDGE_VEL_BIAS_M_S = 0.25


@dataclass(frozen=True)
class SwarmOptions:
    vehicles: int = 10
    #: K more vehicles (ids vehicles..vehicles+K-1) on the ground beside the flock, their agents
    #: started only by a ``join`` agent event (--faults)
    reserve: int = 0
    duration_s: float = 100.0
    out_dir: Path = Path("out/swarm")
    link: str = "pymavlink"
    config: Path | None = None
    law: str | None = None
    migrate_m_s: tuple[float, float] | None = None
    #: a GOTO (E, N in the shared frame, m) published on the bus at the epoch's t0
    goto_m: tuple[float, float] | None = None
    seed: int = 0
    faults: str | None = None
    plots: bool = True
    packet_loss: float = 0.0
    min_spawn_spacing_m: float = 2.5
    sample_period_s: float = 0.1
    join_timeout_s: float = 60.0
    ready_timeout_s: float = 120.0
    land_timeout_s: float = 120.0
    epoch_delay_s: float = 2.0
    #: Zenoh state relay in the router (one digest per period instead of N states per agent);
    #: None = on above RELAY_AUTO_N vehicles (docs/zenoh.md: needed for 20 Hz at N = 50)
    relay: bool | None = None
    #: PX4 parameters for the simulated vehicles (sim_bridge --param), e.g. {"RTL_RETURN_ALT": 15}
    px4_params: tuple[tuple[str, float], ...] = ()
    #: security on (docs/security.md): fresh keys in out_dir/keys, the ground station signs
    #: commands and epochs, agents authenticate states and p(0) with the swarm key
    secure: bool = False
    #: serve the ground station's live page for the run at [HOST:]PORT (flockctl/gcs/)
    monitor: str | None = None
    #: record all swarm traffic and the ground truth to <out>/recording.mcap
    record: bool = True
    #: a live status on stderr while the run goes on (rich on a TTY, plain lines otherwise)
    status: bool = False
    #: sim_bridge processes the vehicles are split over (contiguous id ranges, --first-id): one
    #: swarm served by several bridges, as across machines (docs/sim_bridge.md)
    bridges: int = 1
    #: spawn points (east, north) m about the datum instead of the paper's square (studies)
    spawn_enu_m: tuple[tuple[float, float], ...] | None = None
    #: extra sim-bridge arguments, e.g. ("--no-estimator-error",)
    sim_args: tuple[str, ...] = ()
    #: agents hosted per process (``flockctl agent --id A --mavlink U --id B ...``): 1 = one
    #: process per agent, as on vehicles; more lets a 2-core machine fly a larger swarm
    #: (docs/performance.md). None: chosen for the host (flockctl/sitl/hosting.py). Agents a
    #: fault script addresses always get a process of their own.
    agents_per_process: int | None = None
    #: fly a requested hosting even where it is predicted not to hold real time
    allow_overload: bool = False
    #: the vehicles: "sim_bridge" (built in) or "px4" (real PX4 SITL instances from
    #: ``px4_build``); None: the config's [sitl] autopilot (default sim_bridge)
    autopilot: str | None = None
    #: a PX4 SITL build folder (bin/px4, etc/); None: the config's [sitl] px4_build, else the
    #: FLOCKCTL_PX4_BUILD environment variable (flockctl/sitl/px4.py)
    px4_build: Path | None = None
    #: the whole run in one process on a virtual clock, as fast as the CPU allows and the same
    #: twice for a seed (flockctl/sitl/lockstep.py; run it with ``lockstep.run``)
    lockstep: bool = False

    @property
    def use_relay(self) -> bool:
        return self.relay if self.relay is not None else self.vehicles > RELAY_AUTO_N

    def __post_init__(self) -> None:
        if not isinstance(self.vehicles, int) or self.vehicles < 1:
            raise ValueError("vehicles must be an integer >= 1")
        if not isinstance(self.reserve, int) or self.reserve < 0:
            raise ValueError("reserve must be an integer >= 0")
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise ValueError("duration must be > 0")
        if not 0.0 <= self.packet_loss < 1.0:
            raise ValueError("packet loss must be in [0, 1)")
        if self.migrate_m_s is not None and self.goto_m is not None:
            raise ValueError("give either a migration or a goto, not both")
        if not isinstance(self.bridges, int) or not 1 <= self.bridges <= self.vehicles:
            raise ValueError("bridges must be an integer in 1..vehicles")
        if self.bridges > 1 and self.faults:
            raise ValueError("a fault script addresses one bridge's vehicles: use bridges = 1")
        if self.agents_per_process is not None and (
                not isinstance(self.agents_per_process, int) or self.agents_per_process < 1):
            raise ValueError("agents per process must be an integer >= 1")
        if self.autopilot not in (None, "sim_bridge", "px4"):
            raise ValueError(f"autopilot must be sim_bridge or px4, not {self.autopilot!r}")


def _refuse_on_px4(opts: SwarmOptions, plan: FaultPlan | None) -> None:
    """What only sim_bridge can do, refused up front on real PX4 (with what to do instead)."""
    why = []
    if opts.bridges != 1:
        why.append("--bridges splits sim_bridge processes")
    if opts.packet_loss:
        why.append("--packet-loss is sim_bridge's link loss (PX4 SITL has none)")
    if opts.sim_args:
        why.append(f"sim_bridge arguments {list(opts.sim_args)}")
    if plan is not None and plan.bridge:
        why.append("the fault file's sim_bridge [[event]] tables timed by t (use t_flock)")
    if plan is not None:
        from flockctl.sitl.px4 import px4_failure

        for ev in plan.vehicle_events:
            try:
                px4_failure(ev.changes)
            except ValueError as exc:
                why.append(str(exc))
    if why:
        raise ConfigError("not on real PX4 (--autopilot px4): " + "; ".join(why), key="autopilot")


def spawn_square(n: int, rng: np.random.Generator, min_spacing_m: float) -> np.ndarray:
    """Positions (n, 2) uniform in the paper's square (25 m x sqrt(n/50)), at least
    ``min_spacing_m`` apart (vehicles on the ground cannot overlap)."""
    side = max(25.0 * math.sqrt(n / 50.0), min_spacing_m * math.sqrt(n) * 1.6)
    pts: list[np.ndarray] = []
    tries = 0
    while len(pts) < n:
        p = rng.uniform(0.0, side, 2)
        tries += 1
        if all(np.linalg.norm(p - q) >= min_spacing_m for q in pts):
            pts.append(p)
        if tries > 200 * n:  # too dense: grow the square
            side *= 1.1
            tries = 0
    out = np.array(pts)
    return out - out.mean(axis=0)


class _TruthDecoder(msgspec.Struct):
    type: str = ""
    seq: int = 0
    t_s: float = 0.0
    part: int = 0
    parts: int = 1
    vehicles: list[dict] = []


class TruthRecorder(asyncio.DatagramProtocol):
    """Collects sim_bridge ground-truth datagrams into arrays (swarm-clock time of receipt)."""

    def __init__(self, n: int, clock: Clock | None = None):
        self.n = n
        self.clock = clock or SystemClock()
        self.wall: list[float] = []
        self.sim_t: list[float] = []  # sim_bridge's own clock, for its real-time factor
        self.pos: list[np.ndarray] = []
        self.vel: list[np.ndarray] = []
        self.armed: list[np.ndarray] = []
        self.landed: list[np.ndarray] = []
        self.failed: list[np.ndarray] = []
        self.modes: list[list[str]] = []
        self._partial: dict[tuple, dict[int, dict]] = {}  # (source, seq) -> id -> vehicle
        self._latest: dict[Any, dict[int, dict]] = {}  # source -> its latest complete snapshot
        self._latest_t: dict[Any, float] = {}
        self._primary: Any = None  # the first source: its clock is the sim_t series
        self._dec = msgspec.json.Decoder(_TruthDecoder)
        self.transport: asyncio.DatagramTransport | None = None
        self.bad = 0
        self.on_sample = None  # (wall time, {"t_s", "vehicles"}) of each sample: the recorder

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        try:
            msg = self._dec.decode(data)
        except msgspec.DecodeError:
            self.bad += 1
            return
        if msg.type != "truth":
            return
        key = (addr, msg.seq)  # one snapshot of one bridge (several bridges: --first-id ranges)
        got = self._partial.setdefault(key, {})
        got.setdefault(-1 - msg.part, {})  # parts seen (negative keys: never a vehicle id)
        for v in msg.vehicles:
            got[int(v["id"])] = v
        if sum(1 for k in got if k < 0) < msg.parts:
            if len(self._partial) > 8:  # a lost part: forget old incomplete samples
                for k in sorted(self._partial, key=lambda q: q[1])[:-4]:
                    self._partial.pop(k, None)
            return
        del self._partial[key]
        if self._primary is None:
            self._primary = addr
        self._latest[addr] = {i: v for i, v in got.items() if i >= 0}
        self._latest_t[addr] = msg.t_s
        merged: dict[int, dict] = {}
        for snap in self._latest.values():
            merged.update(snap)
        if any(i not in merged for i in range(self.n)):
            return
        self.add_sample(self._latest_t.get(self._primary, msg.t_s), [merged[i] for i in range(self.n)],
                        msg.t_s)

    def add_sample(self, sim_t: float, vs: list[dict], t_s: float | None = None) -> None:
        """One snapshot of every vehicle (sim_bridge's truth fields), stamped now."""
        self.wall.append(self.clock.time())
        self.sim_t.append(sim_t)
        self.pos.append(np.array([v["pos_enu_m"] for v in vs], dtype=float))
        self.vel.append(np.array([v["vel_enu_m_s"] for v in vs], dtype=float))
        self.armed.append(np.array([bool(v["armed"]) for v in vs]))
        self.landed.append(np.array([int(v["landed_state"]) for v in vs]))
        self.failed.append(np.array([bool(v.get("motor_failed", False)) for v in vs]))
        self.modes.append([str(v["mode"]) for v in vs])
        if self.on_sample is not None:
            self.on_sample(self.wall[-1], {"t_s": sim_t if t_s is None else t_s, "vehicles": vs})

    def latest(self) -> dict[str, Any] | None:
        if not self.wall:
            return None
        return {"pos": self.pos[-1], "armed": self.armed[-1], "landed": self.landed[-1],
                "failed": self.failed[-1], "modes": self.modes[-1]}


class Swarm:
    """A running SITL swarm. ``async with Swarm(opts) as sw: await sw.start(); await sw.fly(30)``."""

    def __init__(self, opts: SwarmOptions, clock: Clock | None = None):
        self.opts = opts
        #: the swarm clock of the run (UNIX seconds, monotonic): the wall's, or a lockstep run's
        #: virtual one (flockctl/sitl/lockstep.py), the same the agents read
        self.clock = clock or SystemClock()
        self.out = Path(opts.out_dir)
        overrides = {"law": opts.law}
        if opts.migrate_m_s is not None:
            overrides.update(migrate_east_m_s=opts.migrate_m_s[0], migrate_north_m_s=opts.migrate_m_s[1])
        self.cfg = load_agent_config(opts.config, **overrides)
        self.n_flock = opts.vehicles  # agents started at once
        self.n = opts.vehicles + opts.reserve  # vehicles in sim_bridge (the reserve last)
        self.plan: FaultPlan | None = None
        self.muted: set[int] = set()
        self.states: dict[int, AgentState] = {}
        self.procs: dict[int, asyncio.subprocess.Process] = {}
        self.exit_codes: dict[int, list[int]] = {}
        self._exited: set[tuple[int, int]] = set()  # (agent, pid) exits recorded
        self.epoch: StartEpoch | None = None
        self.events_log: list[tuple[float, str]] = []
        #: called with (UNIX time, text) for every note of the run (a fault, a kill, a join)
        self.note_hooks: list[Callable[[float, str], None]] = []
        self._stack = contextlib.AsyncExitStack()
        self.bus: ZenohBus | None = None
        self.truth = TruthRecorder(self.n, self.clock)
        self.autopilot = opts.autopilot or self.cfg.sitl.autopilot
        self.bridge = None
        self.bridges: list[Any] = []  # sim_bridge processes (none on real PX4)
        self.px4 = None  # flockctl.sitl.px4.Px4Fleet on real PX4
        self.px4_truth = None
        self.hosting = plan_hosting(self.n_flock, requested=opts.agents_per_process,
                                    autopilot=self.autopilot, allow_overload=opts.allow_overload)
        if self.hosting.verdict == "refuse":
            raise ConfigError(self.hosting.describe(), key="agents_per_process")
        self._log_files: list[Any] = []
        self.observers: list[Any] = []  # called with every bus event the runner drains
        self.phase = "spawning"
        self.gcs = None  # flockctl.gcs.swarm_hook.SwarmGroundStation
        self.gcs_port = 0
        #: every change of an agent's published lifecycle: (flock time s, agent, lifecycle name)
        self.lifecycle_log: list[tuple[float, int, str]] = []
        #: per agent, the receive-path faults its bus has now (transport/faults.py), and the
        #: partition's blocked ids: written to state/bus_faults_<i>.json, sent with SIGHUP
        self.bus_faults: dict[int, dict[str, Any]] = {}
        self.hostile_sent: list[dict[str, int]] = []
        self._hostile_tasks: list[asyncio.Task] = []
        self._deliveries: set[asyncio.Task] = set()  # commands re-sent until acknowledged
        self.setpoint_stats: list[dict] | None = None  # sim_bridge's (spstats.py), at the end
        self.restarts: list[tuple[float, int]] = []  # (flock time, agent) of each fault restart
        self._started_at: dict[int, float] = {}  # agent -> UNIX time its process started
        #: set by a stop request (SIGTERM / SIGHUP / SIGINT in ``flockctl swarm``): the waits of
        #: the flight end early, the flock lands, then everything the run started stops
        self.stop_requested: str | None = None

    @property
    def zenoh_endpoint(self) -> str:
        """The router's endpoint (the runner's ground-station bus is the swarm's router)."""
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    @property
    def keys_dir(self) -> Path:
        return self.out / "keys"

    # ---------------------------------------------------------------- set-up
    async def __aenter__(self) -> "Swarm":
        self.out.mkdir(parents=True, exist_ok=True)
        for d in ("logs", "records", "state"):
            (self.out / d).mkdir(exist_ok=True)
        for old in (self.out / "records").glob("agent_*_bus.jsonl"):  # a reused out dir
            old.unlink()
        rng = np.random.default_rng(self.opts.seed)
        if self.opts.spawn_enu_m is not None:  # a study's own spawn points
            spawn = np.asarray(self.opts.spawn_enu_m, dtype=float)
        else:
            spawn = spawn_square(self.n_flock, rng, self.opts.min_spawn_spacing_m)
            if self.opts.reserve:  # a row of pads just west of the flock's square
                k = np.arange(self.opts.reserve)
                pads = np.stack([np.full(k.size, spawn[:, 0].min() - 4.0),
                                 spawn[:, 1].min() + 3.0 * k], axis=1)
                spawn = np.concatenate([spawn, pads])
        (self.out / "spawn.json").write_text(json.dumps(spawn.round(3).tolist()))
        self.zenoh_port = free_tcp_port()
        if self.opts.faults:
            self.plan = load_fault_plan(self.opts.faults, self.n)
        sw = self.cfg.swarm
        if self.opts.secure:  # keys first: sim_bridge's vehicles sign MAVLink with the swarm's key
            from flockctl.security import init_keys

            init_keys(self.keys_dir, swarm=sw.name, agents=self.n, tls=False, force=True)
        if self.autopilot == "px4":
            await self._start_px4(spawn)
        else:
            await self._start_bridges(spawn)
        zc = ZenohConfig(mode="router", listen=(self.zenoh_endpoint,),
                         multicast_scouting=False, gossip_scouting=False)
        guards: dict[str, Any] = {}
        if self.opts.secure:
            from flockctl.security import bus_options

            self.cfg = self.cfg.with_(security=self.cfg.security.with_(
                enabled=True, keys_dir=str(self.keys_dir.resolve()), base_dir=""))
            guards = bus_options(self.cfg, ground_station=True, clock=self.clock.time,
                                 monotonic=self.clock.monotonic)
            self.note(f"security on: keys in {self.keys_dir}")
        self.bus = await self._stack.enter_async_context(self._runner_bus(zc, guards))
        if self.opts.record or self.opts.monitor or self.opts.status:
            from flockctl.gcs.swarm_hook import SwarmGroundStation

            self.gcs = await self._stack.enter_async_context(SwarmGroundStation(self))
        self._stack.push_async_callback(self._stop_agents)
        for group in self.host_groups():  # one id: start_agent, the hook subclasses override
            await (self.start_agent(group[0]) if len(group) == 1 else self.start_agents(group))
        return self

    def _runner_bus(self, zc: ZenohConfig, guards: dict[str, Any]):
        """The runner's own bus (the ground station's): the swarm's Zenoh router."""
        sw = self.cfg.swarm
        return ZenohBus(sw.name, None, sw.datum, config=zc, dims=3, receive_poll_s=RECEIVE_POLL_S,
                        relay_period_s=RELAY_PERIOD_S if self.opts.use_relay else None, **guards)

    def _bridge_process(self, args: list[str]):
        """One sim_bridge with the command line ``args``: a ``sim-bridge`` child process."""
        from sim_bridge.process import BridgeProcess

        return BridgeProcess(args, startup_timeout_s=60.0)

    async def _start_bridges(self, spawn: np.ndarray) -> None:
        """sim_bridge process(es) with the swarm's vehicles; their ground truth to ``truth``."""
        self.base_port = free_udp_ports(self.n)
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(lambda: self.truth, local_addr=("127.0.0.1", 0))
        self._stack.callback(transport.close)
        truth_port = transport.get_extra_info("sockname")[1]
        if self.opts.monitor:  # the vehicles' own telemetry for the monitor (PX4's GCS link)
            self.gcs_port = free_udp_ports(1)
        sw = self.cfg.swarm
        args = [
            "--vehicles", str(self.n), "--base-port", str(self.base_port), "--api-bind-base", "0",
            # ephemeral GCS-link ports (PX4 binds 18570 + i: a PX4 SITL on this machine has them)
            "--gcs-bind-base", "0",
            "--gcs-port", str(self.gcs_port), "--spawn", str(self.out / "spawn.json"),
            "--home", f"{sw.datum_lat_deg},{sw.datum_lon_deg},{sw.datum_alt_m}",
            "--truth-port", str(truth_port), "--truth-rate", str(1.0 / self.opts.sample_period_s),
            "--seed", str(self.opts.seed), "--log-level", "WARNING",
        ]
        if self.plan is not None and self.plan.bridge:  # its own [[event]] tables (timed by t)
            bridge_faults = self.out / "faults_bridge.json"
            bridge_faults.write_text(json.dumps(self.plan.bridge))
            args += ["--faults", str(bridge_faults)]
        if self.opts.secure and self.opts.link == "pymavlink":  # MAVSDK cannot sign (security.md)
            key_hex = (self.keys_dir / "mavlink.key").read_text().strip()
            args += ["--signing-key", key_hex, "--signing-required"]
        for name, value in self.opts.px4_params:
            args += ["--param", f"{name}={value}"]
        args += ["--estimator", f"vel_bias_sigma_m_s={SIM_BRIDGE_VEL_BIAS_M_S}"]  # fitted to PX4
        args += list(self.opts.sim_args)  # after it: a study's --estimator wins
        self.bridges = []
        for k, ids in enumerate(np.array_split(np.arange(self.n), self.opts.bridges)):
            a = list(args)
            if self.opts.bridges > 1:  # vehicles ids[0].. of the swarm, their own spawn points
                part = self.out / f"spawn_{k}.json"
                part.write_text(json.dumps(spawn[ids].round(3).tolist()))
                a[a.index("--vehicles") + 1] = str(len(ids))
                a[a.index("--spawn") + 1] = str(part)
                a += ["--first-id", str(int(ids[0])), "--swarm-vehicles", str(self.n)]
            self.bridges.append(await self._stack.enter_async_context(self._bridge_process(a)))
        self.bridge = self.bridges[0]
        self.truth_control = ("127.0.0.1", self.bridge.ready["truth"]["control"])
        sp_bound = [self.cfg.safety.max_speed_m_s, self.cfg.safety.max_vertical_speed_m_s]
        for b in self.bridges:  # count setpoints above the agents' own bounds (spstats.py)
            with contextlib.suppress(OSError, TimeoutError, ValueError):
                await self.bridge_request({"cmd": "setpoints", "bound": sp_bound}, bridge=b)
        if self.opts.packet_loss > 0:
            for b in self.bridges:
                await self.bridge_request({"cmd": "fault", "vehicles": "all",
                                           "set": {"api_loss": self.opts.packet_loss}}, bridge=b)

    async def _start_px4(self, spawn: np.ndarray) -> None:
        """Real PX4 SITL instances (flockctl/sitl/px4.py) at the spawn points, SIH's ground truth
        sampled into ``truth`` every sample period."""
        from flockctl.sitl.px4 import GCS_REMOTE, Px4Build, Px4Fleet, Px4Truth, homes_from_spawn

        sitl = self.cfg.sitl
        _refuse_on_px4(self.opts, self.plan)
        build_dir = self.opts.px4_build or sitl.px4_build
        build = Px4Build.at(build_dir) if build_dir else Px4Build.from_env()
        params = {**sitl.px4_params, **dict(self.opts.px4_params)}
        datum = self.cfg.swarm.datum
        self.px4 = Px4Fleet(build, homes_from_spawn(spawn, datum), self.out / "px4", params=params)
        self._stack.callback(self.px4.kill_now)  # the last resort if the stop below cannot run
        await self._stack.enter_async_context(self.px4)
        self.note(f"PX4 SITL: {self.n} instances from {build.root} (pids {self.px4.pids})")
        self.base_port = 14540  # instance i sends its API link to 14540 + i
        if self.opts.monitor:
            self.gcs_port = GCS_REMOTE  # every instance's GCS link
        self.px4_truth = await self._stack.enter_async_context(Px4Truth(self.n, datum))
        t_start = time.monotonic()

        async def sample() -> None:
            while True:
                snap = self.px4_truth.snapshot()
                if snap is not None:
                    self.truth.add_sample(time.monotonic() - t_start, snap)
                await asyncio.sleep(self.opts.sample_period_s)

        task = asyncio.create_task(sample(), name="swarm-px4-truth")
        self._stack.callback(task.cancel)

    def host_groups(self) -> list[tuple[int, ...]]:
        """The flock's agents by process: ``agents_per_process`` ids a process, in id order, but
        every agent a fault script addresses (kill, restart, mute, bus faults) alone, since its
        events are signals to its process."""
        k = self.opts.agents_per_process or self.hosting.agents_per_process
        alone: set[int] = set()
        if k > 1 and self.plan is not None:
            for ev in self.plan.agent_events:
                if ev.action in ("land", "join", "heal"):  # a bus command; a reserve agent
                    continue  # starts alone; a heal reaches the partition's (alone already)
                if ev.action == "partition":
                    alone |= {i for g in ev.groups for i in g}
                else:
                    alone |= set(range(self.n) if ev.agents is None else ev.agents)
        ids = [i for i in range(self.n_flock) if i not in alone]
        return ([(i,) for i in sorted(alone) if i < self.n_flock]
                + [tuple(ids[j:j + k]) for j in range(0, len(ids), k)])

    async def __aexit__(self, *exc: Any) -> None:
        for t in list(self._deliveries):
            t.cancel()
        await self._stack.aclose()
        for f in self._log_files:
            f.close()

    async def fetch_setpoint_stats(self) -> list[dict] | None:
        """What every vehicle received as setpoints (sim_bridge's spstats), all bridges."""
        if not self.bridges:  # real PX4: no setpoint statistics
            return None
        out: list[dict] = []
        try:
            for b in self.bridges:
                reply = await self.bridge_request({"cmd": "setpoints"}, bridge=b)
                out += reply.get("setpoints", [])
        except (OSError, TimeoutError, ValueError) as exc:
            self.note(f"setpoint stats not fetched: {exc}")
            return None
        self.setpoint_stats = sorted(out, key=lambda r: r["id"])
        return self.setpoint_stats

    async def bridge_request(self, obj: dict, bridge=None) -> dict:
        """One request to a sim_bridge's ground-truth control socket (faults, snapshots);
        ``bridge``: which of ``self.bridges`` (default: the first, ``truth_control``)."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future = loop.create_future()

        class P(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                if not fut.done():
                    fut.set_result(json.loads(data))

        addr = (self.truth_control if bridge is None
                else ("127.0.0.1", bridge.ready["truth"]["control"]))
        tr, _ = await loop.create_datagram_endpoint(P, remote_addr=addr)
        try:
            tr.sendto(json.dumps(obj).encode())
            async with asyncio.timeout(3.0):
                return await fut
        finally:
            tr.close()

    # ---------------------------------------------------------------- agents
    async def start_agent(self, i: int) -> None:
        await self.start_agents((i,))

    async def start_agents(self, ids: tuple[int, ...]) -> None:
        """One agent process flying ``ids`` (one id: ``flockctl agent`` as on a vehicle)."""
        cmd = ["agent"]
        for i in ids:
            cmd += ["--id", str(i), "--mavlink", f"udpin:127.0.0.1:{self.base_port + i}"]
        cmd += [
            "--link", self.opts.link,
            "--record-dir", str(self.out / "records"), "--state-dir", str(self.out / "state"),
            "--zenoh-mode", "client", "--zenoh-connect", f"tcp/127.0.0.1:{self.zenoh_port}",
            "--no-multicast",
        ]
        if self.opts.config is not None:
            cmd += ["--config", str(self.opts.config)]
        if self.opts.law is not None:
            cmd += ["--law", self.opts.law]
        if self.opts.use_relay:
            cmd += ["--zenoh-digest"]
        if len(ids) == 1 and self.plan is not None and self.plan.bus_faults:  # zenoh / partition
            self._write_bus_faults(ids[0])
            cmd += ["--bus-faults", str(self._bus_faults_path(ids[0]))]
        if self.opts.secure:
            cmd += ["--keys", str(self.keys_dir.resolve())]
            if self.opts.link == "pymavlink" and self.autopilot == "sim_bridge":
                cmd += ["--mavlink-signing"]  # PX4 SITL: unsigned (docs/px4_sitl.md)
        for i in ids:
            self._started_at[i] = self.clock.time()
            self.states.pop(i, None)  # the new process's first state is a lifecycle change
        name = f"agent_{ids[0]}" if len(ids) == 1 else f"agents_{ids[0]}-{ids[-1]}"
        logf = open(self.out / "logs" / f"{name}.jsonl", "ab")
        self._log_files.append(logf)
        proc = await self._launch_agents(ids, cmd, logf)
        for i in ids:
            self.procs[i] = proc
        self.note(f"agent{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))} started "
                  f"(pid {proc.pid})")

    async def _launch_agents(self, ids: tuple[int, ...], argv: list[str], logf) -> Any:
        """``flockctl -v --log-format json <argv>`` as a child process, its output to ``logf``."""
        from flockctl.sitl.px4 import dies_with_parent

        cmd = [*dies_with_parent(), sys.executable, "-m", "flockctl", "-v", "--log-format", "json",
               *argv]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        return await asyncio.create_subprocess_exec(
            *cmd, stdout=logf, stderr=logf, stdin=asyncio.subprocess.DEVNULL, env=env)

    def _bus_faults_path(self, i: int) -> Path:
        return self.out / "state" / f"bus_faults_{i}.json"

    def _write_bus_faults(self, i: int) -> None:
        f = self.bus_faults.get(i, {})
        tmp = self._bus_faults_path(i).with_suffix(".tmp")
        # every key BusFaults has (jitter and stalls too: a file of loss and delay only flew the
        # jitter and burst cases without them)
        row = {k: f.get(k, 0.0) for k in BusFaults._KEYS if k != "blocked"}
        tmp.write_text(json.dumps({**row, "blocked": sorted(f.get("blocked", ()))}))
        os.replace(tmp, self._bus_faults_path(i))  # the agent never reads half a file

    def set_bus_faults(self, i: int, **changes: Any) -> None:
        """Change agent i's receive-path faults (``BusFaults`` keys: loss, delay_s, jitter_s, the
        stalls, blocked) and tell it (SIGHUP)."""
        self.bus_faults.setdefault(i, {}).update(changes)
        self._write_bus_faults(i)
        p = self.procs.get(i)
        if p is not None and p.returncode is None:
            p.send_signal(signal.SIGHUP)
        self.note(f"agent {i} bus faults {self.bus_faults[i]}")

    def kill_agent(self, i: int, sig: int = signal.SIGKILL) -> None:
        """Kill an agent process (SIGKILL: a crash; no chance to hold)."""
        p = self.procs.get(i)
        if p is not None and sum(q is p for q in self.procs.values()) > 1:
            raise ValueError(f"agent {i} shares its process with other agents: its signals "
                             "would reach them too (agents_per_process)")
        if p is not None and p.returncode is None:
            p.send_signal(sig)
            self.note(f"agent {i} killed with signal {sig}")

    async def start_agent_after_exit(self, i: int) -> None:
        p = self.procs.get(i)
        if p is not None:
            await p.wait()
            self._collect_exits()
        await self.start_agent(i)

    def processes(self) -> list[asyncio.subprocess.Process]:
        """Every agent process of the run, once each (a host flies several ids)."""
        return list({id(p): p for p in self.procs.values()}.values())

    async def _stop_agents(self) -> None:
        for p in self.processes():
            if p.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
        for p in self.processes():
            try:
                async with asyncio.timeout(10.0):
                    await p.wait()
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                await p.wait()
        self._collect_exits()

    def _collect_exits(self) -> None:
        """Record each agent process's exit code once (a restarted agent has several)."""
        for i, p in self.procs.items():
            if p.returncode is not None and (i, p.pid) not in self._exited:
                self._exited.add((i, p.pid))  # a host's exit code is each of its agents'
                self.exit_codes.setdefault(i, []).append(p.returncode)
                self.note(f"agent {i} exited with {p.returncode}")

    def note(self, text: str) -> None:
        now = self.clock.time()
        t = now - self.epoch.t0_unix_s if self.epoch else math.nan
        self.events_log.append((t, text))
        log.info("swarm [t=%.1f]: %s", t, text)
        for hook in self.note_hooks:  # the ground station's timeline and recording
            hook(now, text)

    # ---------------------------------------------------------------- ground station
    def _drain(self) -> None:
        assert self.bus is not None
        self.bus.drain()  # what Zenoh holds received (polled receive), then the bus's events
        for ev in self.bus.poll_events():
            if isinstance(ev, AgentState):
                if ev.t_s < self._started_at.get(ev.agent_id, -math.inf):
                    continue  # a state of the process before a restart, drained late
                old = self.states.get(ev.agent_id)
                if old is None or old.lifecycle is not ev.lifecycle:
                    t = self.clock.time() - self.epoch.t0_unix_s if self.epoch else math.nan
                    self.lifecycle_log.append((t, ev.agent_id, ev.lifecycle.name))
                self.states[ev.agent_id] = ev
            for obs in self.observers:
                obs(ev)

    def request_stop(self, reason: str) -> None:
        """End the flight early: the current wait returns, the flock lands (``land``), the run
        stops what it started. A second request is the caller's to escalate (cancel the run)."""
        if self.stop_requested is None:
            self.stop_requested = reason
            self.note(f"stop requested ({reason}): landing, then stopping everything")

    async def _wait(self, what: str, pred, timeout_s: float, stoppable: bool = True) -> bool:
        end = self.clock.monotonic() + timeout_s
        while self.clock.monotonic() < end:
            self._drain()
            if pred():
                return True
            if stoppable and self.stop_requested is not None:
                return False
            self._collect_exits()
            await asyncio.sleep(0.1)
        self.note(f"timeout waiting for {what}")
        return False

    def lifecycle_count(self, *states: Lifecycle) -> int:
        return sum(1 for s in self.states.values() if s.lifecycle in states)

    def command(self, kind: CommandKind, target: int | None = None, vel=None, goal=None) -> None:
        """Send a command now; it is re-sent in the background until every target's bus has
        acknowledged it (gcs/delivery.py): one to all, by every agent heard whose process runs."""
        assert self.bus is not None
        cmd = Command(kind=kind, command_id=new_command_id(), target=target, vel_enu_m_s=vel,
                      goal_enu_m=goal)
        self.bus.publish_command(cmd)
        self.note(f"command {kind.name} -> {'all' if target is None else target}")

        def live() -> list[int]:
            return [i for i in self.states
                    if (p := self.procs.get(i)) is not None and p.returncode is None]

        task = asyncio.create_task(deliver(self.bus, [cmd], live, sent=True), name="swarm-command")
        self._deliveries.add(task)
        task.add_done_callback(self._deliveries.discard)

    async def start(self) -> bool:
        """All agents up -> START -> all hovering in OFFBOARD -> announce the epoch."""
        ok = await self._wait("agents", lambda: len(self.states) >= self.n_flock, self.opts.join_timeout_s)
        if self.stop_requested is not None:
            return False
        self.phase = "take-off"
        self.command(CommandKind.START)
        ready = (Lifecycle.READY, Lifecycle.FLOCKING)
        # an agent that gave up (PX4 refused OFFBOARD on every try: HOLD; arming: FAULT) is not
        # waited for until ready_timeout_s: the flock starts without it, RESUME brings it in
        gave_up = (Lifecycle.HOLD, Lifecycle.FAULT)
        ok &= await self._wait("ready", lambda: self.lifecycle_count(*ready) >= self.n_flock
                               or (self.lifecycle_count(*ready) > 0
                                   and self.lifecycle_count(*ready, *gave_up) >= self.n_flock),
                               self.opts.ready_timeout_s)
        if self.stop_requested is not None:
            return False  # land() brings down those that took off
        held = sorted(i for i, st in self.states.items() if st.lifecycle in gave_up)
        if held:
            ok = False
            self.note(f"agents {held} gave up (HOLD / FAULT, e.g. PX4 refused OFFBOARD): the flock "
                      "starts without them; RESUME (flockctl gcs resume --target ID) brings one in")
        mig = None
        if self.opts.migrate_m_s is not None:
            mig = (float(self.opts.migrate_m_s[0]), float(self.opts.migrate_m_s[1]), 0.0)
        self.epoch = StartEpoch(epoch_id=1, t0_unix_s=self.clock.time() + self.opts.epoch_delay_s,
                                migration_vel_enu_m_s=mig)
        assert self.bus is not None
        self.bus.publish_start(self.epoch)
        self.note(f"epoch 1 announced, t0 in {self.opts.epoch_delay_s:.1f} s")
        if self.plan is not None and (self.plan.agent_events or self.plan.vehicle_events
                                      or self.plan.hostile):
            events = asyncio.create_task(self._run_fault_plan(self.plan), name="swarm-faults")
            self._stack.callback(events.cancel)
        await asyncio.sleep(self.opts.epoch_delay_s)
        self.phase = "flocking"
        if self.opts.goto_m is not None:
            self.command(CommandKind.GOTO, goal=(float(self.opts.goto_m[0]), float(self.opts.goto_m[1]), 0.0))
        return ok

    async def _run_fault_plan(self, plan: FaultPlan) -> None:
        """The file's events timed by t_flock: agent events and sim_bridge faults, in time order."""
        assert self.epoch is not None
        timeline = sorted([(e.t_flock_s, 0, e) for e in plan.vehicle_events]
                          + [(e.t_flock_s, 1, e) for e in plan.agent_events]
                          + [(e.t_flock_s, 2, e) for e in plan.hostile], key=lambda x: x[:2])
        for t, _, ev in timeline:
            await asyncio.sleep(max(self.epoch.t0_unix_s + t - self.clock.time(), 0.0))
            if isinstance(ev, HostileSpec):
                self._start_hostile(ev)
                continue
            if isinstance(ev, VehicleEvent) and self.px4_truth is not None:
                await self._px4_vehicle_event(ev)
                continue
            if isinstance(ev, VehicleEvent):
                which = "all" if ev.vehicles is None else list(ev.vehicles)
                reply = await self.bridge_request({"cmd": "fault", "vehicles": which, "set": ev.changes})
                self.note(f"fault {ev.changes} -> vehicles {which}: {'ok' if reply.get('ok') else reply}")
                continue
            ids = range(self.n) if ev.agents is None else ev.agents
            if ev.action == "zenoh":
                changes = {k: v for k, v in (("loss", ev.zenoh_loss), ("delay_s", ev.zenoh_delay_s),
                                             *ev.zenoh_extra) if v is not None}
                for i in ids:
                    self.set_bus_faults(i, **changes)
            elif ev.action == "partition":  # each group drops every other group's traffic
                everyone = {i for g in ev.groups for i in g}
                for g in ev.groups:
                    for i in g:
                        self.set_bus_faults(i, blocked=sorted(everyone - set(g)))
                self.note(f"partition {[list(g) for g in ev.groups]}")
            elif ev.action == "heal":
                for i in ids:
                    if self.bus_faults.get(i, {}).get("blocked"):
                        self.set_bus_faults(i, blocked=[])
                self.note("partition healed")
            else:
                for i in ids:
                    await self.agent_event(i, ev.action)

    async def _px4_vehicle_event(self, ev: VehicleEvent) -> None:
        """A vehicle fault on real PX4 (Px4Truth.vehicle_fault: PX4's failure injection, or the
        simulated GNSS receiver's parameter where the build has no injection for it)."""
        from flockctl.sitl.px4 import Px4Error, px4_failure

        for i in range(self.n) if ev.vehicles is None else ev.vehicles:
            for unit, kind in px4_failure(ev.changes):
                try:
                    what = await self.px4_truth.vehicle_fault(i, unit, kind)
                except Px4Error as exc:
                    what = str(exc)
                self.note(f"PX4 fault {unit} {kind} -> vehicle {i}: {what}")

    def _start_hostile(self, spec: HostileSpec) -> None:
        """A hostile Zenoh client with no keys (flockctl/hostile.py), owned by this runner."""
        from flockctl.hostile import run_hostile

        def near():
            st = self.states.get(spec.near)
            return None if st is None else st.pos_enu_m

        async def go():
            try:
                self.hostile_sent.append(await run_hostile(
                    spec, self.zenoh_endpoint, self.cfg.swarm.name, self.cfg.swarm.datum.tag, near,
                    seed=self.opts.seed + len(self._hostile_tasks)))
                self.note(f"hostile node stopped: sent {self.hostile_sent[-1]}")
            except Exception as exc:  # noqa: BLE001 - the hostile node never breaks the run
                self.note(f"hostile node failed: {exc!r}")

        self._hostile_tasks.append(asyncio.create_task(go(), name="swarm-hostile"))
        self._stack.callback(self._hostile_tasks[-1].cancel)
        self.note(f"hostile node starts: {', '.join(spec.attacks)} for {spec.duration_s:g} s")

    async def agent_event(self, i: int, action: str) -> None:
        """One agent-side event (--faults [[agent_event]]): kill | restart | mute | unmute | land | join."""
        p = self.procs.get(i)
        running = p is not None and p.returncode is None
        if action == "kill":
            self.kill_agent(i, signal.SIGKILL)
        elif action == "restart":
            if running:
                self.kill_agent(i, signal.SIGKILL)
            await self.start_agent_after_exit(i)
            self.restarts.append((self.clock.time() - self.epoch.t0_unix_s if self.epoch else math.nan, i))
        elif action in ("mute", "unmute"):
            if running:  # the agent's SIGUSR1 / SIGUSR2 handlers (cli_fleet): its bus goes quiet / back
                p.send_signal(signal.SIGUSR1 if action == "mute" else signal.SIGUSR2)
                (self.muted.add if action == "mute" else self.muted.discard)(i)
                self.note(f"agent {i} {action}d")
        elif action == "land":
            self.command(CommandKind.LAND, target=i)
        elif action == "join":
            if not running:
                await self.start_agent(i)
                self.note(f"agent {i} joins")

    async def fly(self, seconds: float) -> None:
        end = self.clock.monotonic() + seconds
        await self._wait("flight", lambda: self.clock.monotonic() >= end, seconds + 1.0)

    async def land(self) -> bool:
        self.phase = "landing"
        for _ in range(3):
            self.command(CommandKind.LAND)
            await asyncio.sleep(0.3)

        def all_down() -> bool:
            t = self.truth.latest()
            return t is not None and bool(np.all(~t["armed"] & (t["landed"] == ON_GROUND) | t["failed"]))

        ok = await self._wait("landing", all_down, self.opts.land_timeout_s, stoppable=False)
        await self._wait("agents exit", lambda: all(p.returncode is not None for p in self.procs.values()),
                         15.0, stoppable=False)
        return ok

    # ---------------------------------------------------------------- results
    def trace(self):
        """The ground truth recorded so far as a chaos.Trace (flock time)."""
        from flockctl.chaos import Trace

        if self.epoch is None or not self.truth.wall:
            raise RuntimeError("no flight to evaluate")
        return Trace(np.asarray(self.truth.wall) - self.epoch.t0_unix_s, np.stack(self.truth.pos),
                     np.stack(self.truth.vel), np.stack(self.truth.armed), np.stack(self.truth.landed),
                     np.stack(self.truth.failed), list(self.truth.modes))

    def chaos_report(self) -> dict:
        """The chaos report of this run (flockctl/chaos.py); needs a fault plan."""
        from flockctl.chaos import chaos_report, read_bus_counters

        assert self.plan is not None
        extra = {"faults": str(self.opts.faults), "vehicles": self.n, "secure": self.opts.secure,
                 "migrate_m_s": self.opts.migrate_m_s, "seed": self.opts.seed,
                 "ground_station_rejected": _counters(self.bus).get("rejected", {})}
        inputs = {"faults": str(Path(str(self.opts.faults)).resolve()), "vehicles": self.n,
                  "duration_s": self.opts.duration_s, "radius_m": self.cfg.model_params.radius_m,
                  "t0_unix_s": self.epoch.t0_unix_s if self.epoch else None,
                  "lifecycle_log": self.lifecycle_log,  # NaN before the epoch (JSON's NaN)
                  "restarts": self.restarts, "setpoint_stats": self.setpoint_stats,
                  "hostile_sent": self.hostile_sent, "flock_ids": sorted(self.procs), "extra": extra}
        # what report_from_run needs beside the recording (a definition changed: recompute)
        (self.out / "chaos_inputs.json").write_text(json.dumps(inputs, default=_json) + "\n")
        return chaos_report(
            self.trace(), self.plan, duration_s=self.opts.duration_s,
            radius_m=self.cfg.model_params.radius_m, lifecycle_log=self.lifecycle_log,
            setpoint_stats=self.setpoint_stats, bus_counters=read_bus_counters(self.out / "records"),
            hostile_sent=self.hostile_sent, restarts=self.restarts,
            flock_ids=tuple(sorted(self.procs)), extra=extra)

    def result(self) -> tuple[SimResult, dict]:
        """Metrics from ground truth over [t0, t0 + duration] on the flock's airborne vehicles."""
        if self.epoch is None or not self.truth.wall:
            raise RuntimeError("no flight to evaluate")
        wall = np.asarray(self.truth.wall)
        t_all = wall - self.epoch.t0_unix_s
        pos_all = np.stack(self.truth.pos)
        vel_all = np.stack(self.truth.vel)
        airborne_all = (np.stack(self.truth.landed) != ON_GROUND) & ~np.stack(self.truth.failed)
        dur = self.opts.duration_s
        grid = np.arange(0.0, dur + 1e-9, self.opts.sample_period_s)
        idx = np.clip(np.searchsorted(t_all, grid), 0, len(t_all) - 1)
        valid = (np.abs(t_all[idx] - grid) <= 2 * self.opts.sample_period_s)
        idx, grid = idx[valid], grid[valid]
        pos, vel, air = pos_all[idx], vel_all[idx], airborne_all[idx]
        model = self.cfg.model_params
        cols = {c: np.full(len(grid), np.nan) for c in METRIC_COLUMNS}
        for s in range(len(grid)):
            a = air[s]
            if a.sum() < 2:
                continue
            fm = flock_metrics(pos[s][a, :2], vel[s][a, :2], model.radius_m)
            for k, v in fm.as_dict().items():
                cols[k][s] = v
        field_law = self.cfg.agent.law == "field"
        cfg = SimConfig(model=model, agents=max(self.n, 2), duration_s=dur,
                        sample_period_s=self.opts.sample_period_s, seed=self.opts.seed,
                        law="field" if field_law else "paper",
                        migrate_m_s=tuple(map(float, self.opts.migrate_m_s)) if self.opts.migrate_m_s else None,
                        goto_m=tuple(map(float, self.opts.goto_m)) if self.opts.goto_m and field_law else None)
        res = SimResult(cfg, grid, pos[:, :, :2], vel[:, :, :2], cols)
        # Whole-flight safety figures (take-off and landing included), 3D true distances.
        min3d = math.inf
        for s in range(0, len(pos_all), 2):
            a = airborne_all[s]
            p = pos_all[s][a]
            if len(p) >= 2:
                d = np.linalg.norm(p[:, None] - p[None], axis=-1)
                min3d = min(min3d, float(d[np.triu_indices(len(p), 1)].min()))
        last = self.truth.latest()
        landed = [int(i) for i in np.flatnonzero(
            ~last["armed"] & (last["landed"] == ON_GROUND) & ~last["failed"])] if last else []
        extra = {
            "vehicles": self.n,
            "reserve": self.opts.reserve,
            "link": self.opts.link,
            "law": self.cfg.agent.law,
            "migrate_m_s": self.opts.migrate_m_s,
            "goto_m": self.opts.goto_m,
            "packet_loss": self.opts.packet_loss,
            "zenoh_relay": self.opts.use_relay,
            "min_separation_3d_whole_flight_m": min3d,
            "landed": landed,
            "all_landed": len(landed) == self.n,  # a vehicle whose motors failed did not land
            "motor_failed": [int(i) for i in np.flatnonzero(last["failed"])] if last else [],
            "agent_exit_codes": {str(k): v for k, v in self.exit_codes.items()},
            "events": [[round(t, 2) if math.isfinite(t) else None, e] for t, e in self.events_log],
            "bus_counters": _counters(self.bus),
            "truth_samples": len(self.truth.wall),
            "hosting": {"agents_per_process": self.opts.agents_per_process
                        or self.hosting.agents_per_process,
                        "predicted_share": round(self.hosting.predicted_share, 3),
                        "cores": self.hosting.cores, "verdict": self.hosting.verdict},
        }
        health = host_health(self.out / "records", self.cfg.agent.control_rate_hz)
        if health is not None:
            extra["host_health"] = health.as_dict()
        res.extra = extra
        return res, extra


def _counters(bus) -> dict:
    if bus is None:
        return {}
    c = bus.counters()
    return {"received": {k.name: v for k, v in c.received.items()},
            "invalid": {k.name: v for k, v in c.invalid.items()}, "duplicates": c.duplicates,
            "rejected": dict(c.rejected)}


def make_swarm(opts: SwarmOptions) -> Swarm:
    """The run ``opts`` asks for: a real-time ``Swarm``, or with ``opts.lockstep`` a
    ``LockstepSwarm`` (which must be made and flown in ``flockctl.sitl.lockstep.run``)."""
    if opts.lockstep:
        from flockctl.sitl.lockstep import LockstepSwarm

        return LockstepSwarm(opts)
    return Swarm(opts)


def run_flight(opts: SwarmOptions, main):
    """Run the coroutine ``main`` on the loop ``opts`` needs: asyncio's, or a lockstep run's
    (flockctl/sitl/lockstep.py)."""
    if opts.lockstep:
        from flockctl.sitl.lockstep import run

        return run(main)
    return asyncio.run(main)


async def run_swarm(opts: SwarmOptions, announce=None, on_swarm=None) -> dict:
    """The default script: take off, start, flock ``duration_s``, land; write the outputs.

    ``announce(line)``: called first with the hosting chosen (``hosting: ...``), then once the
    router is up with ``zenoh: <endpoint>`` (the CLI
    prints it, so that a monitor or a test can join the run's bus). ``on_swarm(sw)``: called with
    the running ``Swarm`` (the CLI's signal handlers call its ``request_stop``). A stop request
    cuts the flight short: the flock lands, the outputs are written from what was flown, and
    ``summary["stopped"]`` names the reason."""
    t0 = time.monotonic()
    sw = make_swarm(opts)
    if announce is not None:
        announce("hosting: lockstep, one virtual clock" if opts.lockstep else sw.hosting.describe())
    if on_swarm is not None:
        on_swarm(sw)
    async with sw:
        if announce is not None and not opts.lockstep:
            announce(f"zenoh: {sw.zenoh_endpoint}")
        started = await sw.start()
        await sw.fly(opts.duration_s)
        landed = await sw.land()
        await sw.fetch_setpoint_stats()
    if sw.epoch is None or not sw.truth.wall:  # stopped (or failed) before the flock started
        summary = {"ok": False, "stopped": sw.stop_requested, "wall_s": time.monotonic() - t0,
                   "out_dir": str(sw.out), "events": [e for _, e in sw.events_log],
                   "agent_exit_codes": {str(k): v for k, v in sw.exit_codes.items()}}
        (sw.out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json) + "\n")
        return summary
    res, extra = sw.result()
    if sw.plan is not None:  # --faults: the chaos report (docs/reliability.md)
        from flockctl.chaos import write_report

        rep = sw.chaos_report()
        write_report(sw.out, rep, title=f"chaos report: {Path(str(opts.faults)).name}, N = {opts.vehicles}")
        extra["chaos"] = {"ok": rep["ok"], "must_hold": rep["must_hold"]}
    title = f"{extra['law']} law, SITL, N = {opts.vehicles}"
    summary = write_outputs(res, sw.out, plots=opts.plots, title=title)
    crashed = {k: v for k, v in sw.exit_codes.items() if any(c not in (0,) for c in v)}
    summary["ok"] = bool(started and landed and extra["all_landed"] and not crashed)
    if "chaos" in extra:  # a fault run is judged by its must-holds (killed agents, dead motors)
        summary["ok"] = bool(started and extra["chaos"]["ok"])
    summary["stopped"] = sw.stop_requested
    if sw.stop_requested is not None:
        summary["ok"] = False  # not the flight that was asked for
    summary["wall_s"] = time.monotonic() - t0
    summary["out_dir"] = str(sw.out)
    if sw.gcs is not None and sw.gcs.recorder is not None:
        summary["recording"] = sw.gcs.recorder.path.name  # relative to the run's folder
    (sw.out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json) + "\n")
    return summary


def _json(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def print_summary(summary: dict) -> None:
    if "results" not in summary:  # stopped before the flock flew
        print(f"flockctl swarm: stopped before the flock started ({summary.get('stopped')}); "
              f"outputs in {summary.get('out_dir')}/")
        return
    r, x = summary["results"], summary.get("extra", {})
    print(f"flockctl swarm: {x.get('vehicles')} vehicles, {x.get('law')} law, link {x.get('link')}, "
          f"{summary['config']['duration_s']:g} s flocking ({summary.get('wall_s', 0):.0f} s wall)")
    print(f"  alignment gamma (mean after 30 s)   {r['gamma_mean_after_30s']:.3f}")
    print(f"  velocity dispersion after 30 s      {r['velocity_dispersion_after_30s_m_s']:.3f} m/s")
    print(f"  min separation while flocking       {r['min_separation_m']:.2f} m   "
          f"(whole flight, 3D: {x.get('min_separation_3d_whole_flight_m', float('nan')):.2f} m)")
    print(f"  collisions (pairs < 0.5 m)          {r['collisions_max']}")
    if "goto_error_final_m" in r:
        print(f"  goto: centroid to the goal at end   {r['goto_error_final_m']:.2f} m   "
              f"(speed {r['centroid_speed_final_m_s']:.3f} m/s)")
    elif "centroid_drift_after_30s_m_s" in r:
        print(f"  centroid velocity - command, 30 s+  {r['centroid_drift_after_30s_m_s']:.3f} m/s mean   "
              f"({r['centroid_vel_error_max_after_30s_m_s']:.3f} max)")
    print(f"  landed                              {len(x.get('landed', []))}/{x.get('vehicles')}")
    codes = x.get("agent_exit_codes", {})
    bad = {k: v for k, v in codes.items() if any(c != 0 for c in v)}
    print(f"  agents exited cleanly               {len(codes) - len(bad)}/{len(codes)}"
          + (f"   (others: {bad})" if bad else ""))
    rejected = x.get("bus_counters", {}).get("rejected") or {}
    if rejected:  # what the ground station's bus refused (docs/security.md)
        print(f"  bus inputs rejected (ground station) {', '.join(f'{k} {v}' for k, v in sorted(rejected.items()))}")
    chaos = x.get("chaos")
    if chaos:
        for k, v in chaos["must_hold"].items():
            print(f"  {v:<5} {k}")
        print(f"  chaos report                        {summary.get('out_dir')}/report.md")
    if summary.get("recording"):
        print(f"  recording                           {summary['recording']} "
              f"(flockctl replay {summary.get('out_dir')}/{summary['recording']})")
    health = x.get("host_health")
    if health and health["degraded"]:
        print(f"  the host could not keep up          {'; '.join(health['findings'])}")
        h = x.get("hosting", {})
        print(f"                                      (hosting {h.get('agents_per_process')} a "
              f"process, predicted {100 * h.get('predicted_share', 0):.0f} % of "
              f"{h.get('cores')} cores; docs/performance.md)")
    if summary.get("stopped"):
        print(f"  stopped early                       {summary['stopped']} (landed, then stopped)")
    print(f"  result: {'OK' if summary['ok'] else 'NOT OK'}   outputs in {summary.get('out_dir')}/")
