"""End-to-end latency: a neighbour's Zenoh publish -> the resulting setpoint on the wire.

    python benchmarks/bench_latency.py [--trials 200] [--seed 0]
                                                      [--no-baseline] [--no-background]

Black box, on the real product: a ``sim_bridge`` vehicle (its own process, real UDP), a real
``flockctl agent`` process (``--mavlink udpin:...``, client of the Zenoh router that the
ground-station bus hosts, no multicast), and this process as the ground station (flockctl's own
``Swarm``: START, the epoch, shutdown) and as the fake neighbour(s), each a Zenoh session of its
own (``ZenohBus``, client of the router, explicit ``tcp/127.0.0.1`` endpoints).

How a trial works
- A UDP tap between ``sim_bridge`` and the agent forwards every datagram both ways and decodes
  the agent's SET_POSITION_TARGET_LOCAL_NED (pymavlink codec); each one is time-stamped by the
  kernel on receipt (SO_TIMESTAMPNS; on loopback that is the agent's ``sendto``), so the stamps do
  not depend on this process's own scheduling.
- Neighbour 1 publishes a valid 20 Hz AgentState stream (FLOCKING, its p(0) served for the
  epoch), measured position and reference 12 m away: out of the model's radius and of every guard.
  At a random instant (seeded) it publishes a state whose *measured* position is 0.7 m from the
  agent's latest published position (its reference stays out of range, so only the separation
  guards see it). The field law's guard adds ~1.5 m/s away from it and the safety layer its own
  push; the safety layer's acceleration bound lets the first setpoint move by
  ``max_accel_m_s2 / control_rate`` (0.125 m/s at 20 Hz), which is what the detector looks for:
  the first setpoint on the wire after the publish whose change, projected on the away
  direction, exceeds a threshold set from the setpoint noise measured beforehand, confirmed by
  the next setpoint ramping the same way.
- Then the neighbour steps back out and the setpoint is left to settle before the next trial.

Check and decomposition, from the agent's flight record: the reacting tick is the first flagged
``law_guard`` after the publish; its command is the detected setpoint, or it never reached the
wire (superseded in the link, see ``decompose``) - anything else counts as a detector error. The
tick's ``nbr_delay_s`` = tick start - the neighbour's stamp, which is the publish instant (the
record's ``wall_s``, 1 ms, where other neighbours are in the table), splits the latency into
``publish -> tick start`` and ``tick start -> wire``; a raw Zenoh probe session (same two hops
through the router) gives ``publish -> received``.

Baselines in the same run: the analytic expectation (transport + half a control period + tick ->
wire; the control loop is periodic and does not wake on a bus event) and the same measurement at
a 50 Hz control rate (link stream rate 50 Hz too).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import select
import socket
import struct
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flockctl.agent.record import read_record
from flockctl.swarm import Swarm, SwarmOptions, free_udp_ports
from flockctl.transport import AgentState, InitialPosition, Lifecycle, ZenohBus, ZenohConfig

log = logging.getLogger("bench_latency")

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; == SCM_TIMESTAMPNS
MSG_SET_POSITION_TARGET_LOCAL_NED = 84
NEIGHBOUR_ID = 1
BACKGROUND_FIRST_ID = 100
EPOCH_ID = 1  # flockctl.swarm.Swarm announces epoch 1
# Out of the model radius (7.5 m) and of the guards (1.2 m), and near enough that the bus's speed
# gate lets each trial's teleport in and out through: at the 100 m/s the config allows, a move of
# d metres costs d/100 s of a 0.5 s credit refilled at real time. From 30 m the pair of moves cost
# 0.59 s, so on a loaded machine (a short settle) the move in was refused and the agent never
# reacted (4 of 40 trials missed); from 12 m it is 0.23 s.
FAR_M = 12.0
NEAR_M = 0.7  # inside the guards (1.2 m), outside the safety layer's breach distance (0.6 m)


# --------------------------------------------------------------------------------- the wire tap
@dataclass(frozen=True)
class WireSetpoint:
    t_ns: int  # CLOCK_REALTIME, kernel receive stamp (loopback: the agent's send)
    vel_ned_m_s: tuple[float, float, float]


class WireTap:
    """UDP proxy ``sim_bridge`` <-> agent in a thread; records the agent's velocity setpoints.

    ``vehicle_port``: where sim_bridge sends (it latches onto whoever answers from there);
    ``agent_port``: the agent's ``udpin`` port. Packets are forwarded before they are decoded.
    """

    def __init__(self, vehicle_port: int, agent_port: int):
        from pymavlink.dialects.v20 import common as mavlink2

        self.agent_addr = ("127.0.0.1", agent_port)
        self._sv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sv.bind(("127.0.0.1", vehicle_port))
        self._sa = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sa.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self._sa.bind(("127.0.0.1", 0))
        self._vehicle: tuple[str, int] | None = None
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self.setpoints: list[WireSetpoint] = []  # appended by the tap thread only
        self.from_agent = 0
        self.from_vehicle = 0
        self.bad_datagrams = 0
        self.kernel_stamps = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="wire-tap", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sv.close()
        self._sa.close()

    def _run(self) -> None:
        socks = [self._sv, self._sa]
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(socks, [], [], 0.1)
            except (OSError, ValueError):
                return
            for s in ready:
                if s is self._sv:
                    with contextlib.suppress(OSError):
                        data, self._vehicle = s.recvfrom(65536)
                        self.from_vehicle += 1
                        self._sa.sendto(data, self.agent_addr)
                    continue
                try:
                    data, anc, _, _ = s.recvmsg(65536, socket.CMSG_SPACE(16))
                except OSError:
                    continue
                t_ns = None
                for level, kind, payload in anc:
                    if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
                        sec, nsec = struct.unpack("qq", payload[:16])
                        t_ns = sec * 1_000_000_000 + nsec
                if t_ns is None:
                    self.kernel_stamps = False
                    t_ns = time.time_ns()
                if self._vehicle is not None:
                    with contextlib.suppress(OSError):
                        self._sv.sendto(data, self._vehicle)
                self.from_agent += 1
                try:
                    msgs = self._mav.parse_buffer(data) or []
                except Exception:  # noqa: BLE001 - a bad datagram is not the benchmark's business
                    self.bad_datagrams += 1
                    continue
                for m in msgs:
                    if m.get_msgId() == MSG_SET_POSITION_TARGET_LOCAL_NED:
                        self.setpoints.append(WireSetpoint(t_ns, (float(m.vx), float(m.vy), float(m.vz))))


def horizontal_enu(sp: WireSetpoint) -> np.ndarray:
    """(east, north) m/s of a NED setpoint."""
    return np.array([sp.vel_ned_m_s[1], sp.vel_ned_m_s[0]])


# --------------------------------------------------------------------------------- the swarm
class TappedSwarm(Swarm):
    """flockctl's ``Swarm`` with a ``WireTap`` between each vehicle and its agent."""

    def __init__(self, opts: SwarmOptions):
        super().__init__(opts)
        self.taps: dict[int, WireTap] = {}

    async def start_agent(self, i: int) -> None:
        agent_port = free_udp_ports(1)
        self.taps[i] = WireTap(self.base_port + i, agent_port)
        # Swarm.start_agent points agent i at base_port + i: aim it at the tap's far side.
        real, self.base_port = self.base_port, agent_port - i
        try:
            await super().start_agent(i)
        finally:
            self.base_port = real

    def close_taps(self) -> None:
        for tap in self.taps.values():
            tap.close()


def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process, seconds (/proc/<pid>/stat)."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_mem_mb(pid: int) -> dict[str, float]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, val = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(val.split()[0]) / 1024.0
    return out


# --------------------------------------------------------------------------------- neighbours
class FakeNeighbour:
    """Neighbour 1: its own Zenoh session; a valid 20 Hz AgentState stream."""

    def __init__(self, bus: ZenohBus, far_enu_m: np.ndarray, rate_hz: float = 20.0):
        self.bus = bus
        self.far = np.asarray(far_enu_m, dtype=float)
        self.pos = self.far.copy()
        self.ref = self.far.copy()  # its reference stays out of the model's radius throughout
        self.period_s = 1.0 / rate_hz
        self.seq = 0
        self.published: dict[int, int] = {}  # seq -> t_ns (wall)
        self.paused = False

    def publish_now(self) -> tuple[int, int]:
        """Publish the current state; returns (seq, wall time ns of the publish)."""
        self.seq += 1
        t_ns = time.time_ns()
        self.bus.publish_state(AgentState(
            agent_id=NEIGHBOUR_ID, seq=self.seq, t_s=t_ns * 1e-9, pos_enu_m=tuple(map(float, self.pos)),
            ref_enu_m=tuple(map(float, self.ref)), lifecycle=Lifecycle.FLOCKING))
        self.published[self.seq] = t_ns
        return self.seq, t_ns

    async def stream(self) -> None:
        """The 20 Hz stream; skipped while a trial's step is pending, so that the trial's state
        is the latest the agent holds (its stamp then dates the reacting tick exactly)."""
        while True:
            if not self.paused:
                self.publish_now()
            await asyncio.sleep(self.period_s)


class Background:
    """K more neighbours (one ZenohBus without an own id), 20 Hz each, spread over the period,
    far from the agent and from each other: they cost the agent decoding and table work, not
    the law's reaction."""

    def __init__(self, bus: ZenohBus, centre_enu_m: np.ndarray):
        self.bus = bus
        self.centre = np.asarray(centre_enu_m, dtype=float)
        self.count = 0
        self.seq = 0

    def position(self, j: int) -> tuple[float, float, float]:
        a = 2 * math.pi * j / 64
        r = 40.0 + 10.0 * (j // 64)
        return (float(self.centre[0] + r * math.cos(a)), float(self.centre[1] + r * math.sin(a)),
                float(self.centre[2]))

    async def stream(self) -> None:
        slots = 10
        k = 0
        while True:
            n = self.count
            if n:
                self.seq += 1 if k == 0 else 0
                for j in range(k, n, slots):
                    p = self.position(j)
                    self.bus.publish_state(AgentState(
                        agent_id=BACKGROUND_FIRST_ID + j, seq=self.seq, t_s=time.time(), pos_enu_m=p,
                        ref_enu_m=p, lifecycle=Lifecycle.FLOCKING))
            k = (k + 1) % slots
            await asyncio.sleep(0.05 / slots)


class ZenohProbe:
    """A raw Zenoh session (client of the router, like the agent) that time-stamps neighbour 1's
    states in Zenoh's callback thread: publish -> received over the same two hops."""

    def __init__(self, router: str, key: str, codec):
        import zenoh

        from flockctl.transport.zenoh_bus import zenoh_config

        self.codec = codec
        self.got: list[tuple[int, int]] = []  # (seq, receive wall ns)
        cfg = ZenohConfig(mode="client", connect=(router,), multicast_scouting=False, gossip_scouting=False)
        self.session = zenoh.open(zenoh_config(cfg))
        self.sub = self.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        t_ns = time.time_ns()
        try:
            msg = self.codec.decode(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - never raise into zenoh
            return
        self.got.append((int(msg.seq), t_ns))

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.sub.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


# --------------------------------------------------------------------------------- trials
@dataclass
class Trial:
    background: int
    seq: int
    t_pub_ns: int
    away_enu: np.ndarray  # (2,) unit, from the neighbour to the agent
    t_wire_ns: int | None = None
    setpoint_enu: np.ndarray | None = None  # detected setpoint (east, north)
    jump_m_s: float = math.nan
    setpoints_before: int = 0  # setpoints on the wire after the publish that did not jump
    settled: bool = True
    # a missed trial: (ms after the publish, step along the away direction m/s) of each new
    # setpoint seen in the detection window, so a miss says what the wire did instead
    missed_steps: list[tuple[float, float]] = field(default_factory=list)

    @property
    def latency_s(self) -> float:
        return math.nan if self.t_wire_ns is None else (self.t_wire_ns - self.t_pub_ns) * 1e-9


@dataclass
class PhaseResult:
    name: str
    control_rate_hz: float
    trials: list[Trial] = field(default_factory=list)
    noise_m_s: dict[str, float] = field(default_factory=dict)
    threshold_m_s: float = math.nan
    expected_step_m_s: float = math.nan
    agent_cpu_pct: float = math.nan
    agent_mem_mb: dict[str, float] = field(default_factory=dict)
    bridge_cpu_pct: float = math.nan
    bench_cpu_pct: float = math.nan
    transport_s: list[float] = field(default_factory=list)
    decomposition: dict[str, list[float]] = field(default_factory=dict)
    record_checks: dict[str, int] = field(default_factory=dict)
    wire_rate_hz: float = math.nan
    wall_s: float = math.nan
    kernel_stamps: bool = True  # wire times from SO_TIMESTAMPNS (else user space, on receipt)


class Session:
    """One agent process at one control rate, its vehicle, the neighbours and the probe."""

    def __init__(self, out: Path, control_rate_hz: float, seed: int, name: str):
        self.out = out
        self.rate = control_rate_hz
        self.rng = np.random.default_rng(seed)
        self.name = name
        self.cfg_path = out / "swarm.toml"
        self.agent_pos: np.ndarray | None = None
        self.agent_lifecycle: Lifecycle | None = None
        self.cursor = 0  # setpoints already examined

    def write_config(self) -> None:
        self.cfg_path.write_text(
            "[swarm]\nname = \"latbench\"\n"
            f"[agent]\ncontrol_rate_hz = {self.rate}\npublish_rate_hz = 20.0\n"
            f"[link]\nsetpoint_rate_hz = {self.rate}\n"
            # the fake neighbour teleports 29 m in and out for each trial: the bus's speed gate
            # (docs/security.md) would refuse a real neighbour that did so
            "[security]\nmax_neighbor_speed_m_s = 100.0\n"
        )

    # -------------------------------------------------------------- bus side
    def drain(self, sw: Swarm) -> None:
        assert sw.bus is not None
        for ev in sw.bus.poll_events():
            if isinstance(ev, AgentState) and ev.agent_id == 0:
                sw.states[0] = ev
                self.agent_pos = np.asarray(ev.pos_enu_m, dtype=float)
                self.agent_lifecycle = ev.lifecycle

    async def wait_for(self, sw: Swarm, what: str, pred, timeout_s: float) -> None:
        try:
            async with asyncio.timeout(timeout_s):
                while not pred():
                    self.drain(sw)
                    await asyncio.sleep(0.01)
        except TimeoutError:
            log_tail = tail(self.out / "logs" / "agent_0.log")
            raise RuntimeError(f"{self.name}: {what} not within {timeout_s:.0f} s "
                               f"(agent lifecycle {self.agent_lifecycle}); agent log tail:\n{log_tail}") from None

    def check_agent(self, sw: Swarm) -> None:
        """The agent process is alive and flocking, else a clear error (no 1 s timeouts x N)."""
        code = sw.procs[0].returncode
        if code is not None or self.agent_lifecycle is not Lifecycle.FLOCKING:
            what = f"exited with {code}" if code is not None else f"left FLOCKING ({self.agent_lifecycle})"
            raise RuntimeError(f"{self.name}: the agent {what}; agent log tail:\n"
                               f"{tail(self.out / 'logs' / 'agent_0.log')}")

    # -------------------------------------------------------------- measurement
    async def calibrate(self, sw: Swarm, tap: WireTap, seconds: float) -> tuple[dict[str, float], float]:
        """Setpoint noise with every neighbour out of range: |change| between setpoints."""
        start = len(tap.setpoints)
        await self.sleep_draining(sw, seconds)
        sps = tap.setpoints[start:]
        if len(sps) < 10:
            raise RuntimeError(f"{self.name}: only {len(sps)} setpoints on the wire in {seconds:.1f} s")
        v = np.array([horizontal_enu(s) for s in sps])
        d = np.linalg.norm(np.diff(v, axis=0), axis=1)
        span = (sps[-1].t_ns - sps[0].t_ns) * 1e-9
        noise = {"p50": float(np.percentile(d, 50)), "p99": float(np.percentile(d, 99)),
                 "max": float(d.max()), "n": float(len(d))}
        return noise, (len(sps) - 1) / span if span > 0 else math.nan

    async def sleep_draining(self, sw: Swarm, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.drain(sw)
            await asyncio.sleep(min(0.01, max(end - time.monotonic(), 0.0)))

    async def trial(self, sw: Swarm, tap: WireTap, nb: FakeNeighbour, threshold: float,
                    background: int) -> Trial:
        period = 1.0 / self.rate
        # A random phase against the agent's ticks (the previous trial ended on one).
        await self.sleep_draining(sw, float(self.rng.uniform(0.2 * period, 1.2 * period)))
        self.drain(sw)
        assert self.agent_pos is not None
        ang = float(self.rng.uniform(0.0, 2 * math.pi))
        toward = np.array([math.cos(ang), math.sin(ang)])
        nb.pos = self.agent_pos.copy()
        nb.pos[:2] += NEAR_M * toward
        n_before = len(tap.setpoints)
        nb.paused = True
        seq, t_pub = nb.publish_now()
        tr = Trial(background, seq, t_pub, -toward)
        # The setpoints since the last one before the publish, re-sends (same value) dropped.
        k = n_before - 1
        while k > 0 and tap.setpoints[k].t_ns > t_pub:
            k -= 1
        try:
            async with asyncio.timeout(1.0):
                while tr.t_wire_ns is None:
                    self.detect(tr, tap.setpoints[k:], threshold)
                    if tr.t_wire_ns is None:
                        await asyncio.sleep(0.002)
        except TimeoutError:
            tr.missed_steps = self.steps_after(tr, tap.setpoints[k:])
            log.warning("%s: trial seq %d not detected within 1 s (threshold %.3f m/s); steps "
                        "along away after the publish (ms, m/s): %s", self.name, seq, threshold,
                        [(round(a, 1), round(b, 3)) for a, b in tr.missed_steps])
        # Step back out and let the setpoint settle (the acceleration bound ramps it back).
        nb.pos = nb.far.copy()
        _, t_out = nb.publish_now()
        nb.paused = False
        tr.settled = await self.settle(sw, tap, t_out, threshold)
        return tr

    @staticmethod
    def detect(tr: Trial, sps: list[WireSetpoint], threshold: float) -> None:
        """The first setpoint after the publish whose change along the away direction exceeds
        ``threshold``, confirmed by the next new setpoint stepping the same way (while the
        neighbour stays close the acceleration bound ramps the command by one step per tick;
        noise does not do that twice in a row). ``sps[0]`` is the last setpoint before it."""
        vals: list[tuple[WireSetpoint, np.ndarray]] = []
        for sp in sps:
            v = horizontal_enu(sp)
            if not vals or not np.array_equal(v, vals[-1][1]):
                vals.append((sp, v))
        before = 0
        for i in range(1, len(vals) - 1):
            sp, v = vals[i]
            if sp.t_ns <= tr.t_pub_ns:
                continue
            jump = float((v - vals[i - 1][1]) @ tr.away_enu)
            if jump > threshold and float((vals[i + 1][1] - v) @ tr.away_enu) > threshold:
                tr.t_wire_ns, tr.setpoint_enu, tr.jump_m_s = sp.t_ns, v, jump
                tr.setpoints_before = before
                return
            before += 1

    @staticmethod
    def steps_after(tr: Trial, sps: list[WireSetpoint]) -> list[tuple[float, float]]:
        out, prev = [], None
        for sp in sps:
            v = horizontal_enu(sp)
            if prev is not None and not np.array_equal(v, prev) and sp.t_ns > tr.t_pub_ns:
                out.append(((sp.t_ns - tr.t_pub_ns) * 1e-6, float((v - prev) @ tr.away_enu)))
            prev = v
        return out

    async def settle(self, sw: Swarm, tap: WireTap, t_out_ns: int, threshold: float) -> bool:
        min_s, quiet_n = max(0.15, 4.0 / self.rate), 3
        t_end = time.monotonic() + 3.0
        t_min = time.monotonic() + min_s
        while time.monotonic() < t_end:
            await asyncio.sleep(0.01)
            self.drain(sw)
            if time.monotonic() < t_min:
                continue
            sps = [s for s in tap.setpoints[-(quiet_n + 1):] if s.t_ns > t_out_ns]
            if len(sps) == quiet_n + 1:
                v = np.array([horizontal_enu(s) for s in sps])
                if float(np.linalg.norm(np.diff(v, axis=0), axis=1).max()) < 0.5 * threshold:
                    return True
        return False


def tail(path: Path, lines: int = 15) -> str:
    """The last lines of an agent's log (``Swarm`` names it agent_<id>.log or .jsonl)."""
    for p in [path, *sorted(path.parent.glob(path.stem + ".*"))]:
        with contextlib.suppress(OSError):
            return "\n".join(p.read_text(errors="replace").splitlines()[-lines:])
    return "(no log)"


def pct(xs, q: float) -> float:
    xs = np.asarray([x for x in xs if math.isfinite(x)], dtype=float)
    return float(np.percentile(xs, q)) if xs.size else math.nan


async def run_session(out: Path, control_rate_hz: float, trials: int, backgrounds: list[tuple[int, int]],
                      seed: int, name: str) -> list[PhaseResult]:
    """One agent process; phases: (background neighbours, trials) each."""
    out.mkdir(parents=True, exist_ok=True)
    ses = Session(out, control_rate_hz, seed, name)
    ses.write_config()
    opts = SwarmOptions(vehicles=1, duration_s=1.0, out_dir=out, config=ses.cfg_path, seed=seed,
                        plots=False, join_timeout_s=60.0, ready_timeout_s=90.0, epoch_delay_s=1.0,
                        sample_period_s=0.5)
    sw = TappedSwarm(opts)
    phases: list[PhaseResult] = []
    probe: ZenohProbe | None = None
    try:
        async with sw:
            router = f"tcp/127.0.0.1:{sw.zenoh_port}"
            zc = ZenohConfig(mode="client", connect=(router,), multicast_scouting=False,
                             gossip_scouting=False)
            datum = sw.cfg.swarm.datum
            # Publishers only: state_source="digest" keeps the others' states out of their inboxes.
            async with (ZenohBus(sw.cfg.swarm.name, NEIGHBOUR_ID, datum, config=zc, dims=3,
                                 state_source="digest") as nbus,
                        ZenohBus(sw.cfg.swarm.name, None, datum, config=zc, dims=3,
                                 state_source="digest") as bgbus,
                        asyncio.TaskGroup() as tg):
                probe = ZenohProbe(router, nbus.keys.state(NEIGHBOUR_ID), nbus.codec)
                far = np.array([FAR_M, 0.0, sw.cfg.agent.altitude_m])
                nb = FakeNeighbour(nbus, far)
                nbus.publish_initial(InitialPosition(agent_id=NEIGHBOUR_ID, epoch_id=EPOCH_ID,
                                                     pos0_enu_m=tuple(map(float, far))))
                if not await sw.start():
                    raise RuntimeError(f"{name}: the agent did not take off and hover in OFFBOARD "
                                       f"(events: {sw.events_log[-3:]}); agent log tail:\n"
                                       f"{tail(out / 'logs' / 'agent_0.log')}")
                await ses.wait_for(sw, "FLOCKING", lambda: ses.agent_lifecycle is Lifecycle.FLOCKING
                                   and ses.agent_pos is not None, 15.0)
                tap = sw.taps[0]
                bg = Background(bgbus, np.array([0.0, 0.0, sw.cfg.agent.altitude_m]))
                tasks = [tg.create_task(nb.stream(), name="neighbour"),
                         tg.create_task(bg.stream(), name="background")]
                await ses.sleep_draining(sw, 1.0)  # the neighbour is in the agent's table
                noise, wire_hz = await ses.calibrate(sw, tap, 2.0)
                step = sw.cfg.safety.max_accel_m_s2 / control_rate_hz
                threshold = 0.5 * step
                if noise["max"] > 0.5 * threshold:
                    threshold = min(2.0 * noise["max"], 0.8 * step)
                    log.info("%s: setpoint noise %.3f m/s: threshold raised to %.3f m/s", name,
                                noise["max"], threshold)
                pid_a, pid_b = sw.procs[0].pid, sw.bridge.proc.pid
                for count, n_trials in backgrounds:
                    if n_trials <= 0:
                        continue
                    bg.count = count
                    if count:
                        await ses.sleep_draining(sw, 1.0)
                    ph = PhaseResult(f"{name}" + (f" + {count} neighbours" if count else ""), control_rate_hz,
                                     noise_m_s=noise, threshold_m_s=threshold, expected_step_m_s=step,
                                     wire_rate_hz=wire_hz)
                    c0 = (time.monotonic(), proc_cpu_s(pid_a), proc_cpu_s(pid_b), time.process_time())
                    for _ in range(n_trials):
                        ses.check_agent(sw)
                        ph.trials.append(await ses.trial(sw, tap, nb, threshold, count))
                    c1 = (time.monotonic(), proc_cpu_s(pid_a), proc_cpu_s(pid_b), time.process_time())
                    dt = c1[0] - c0[0]
                    ph.wall_s = dt
                    ph.agent_cpu_pct = 100 * (c1[1] - c0[1]) / dt
                    ph.bridge_cpu_pct = 100 * (c1[2] - c0[2]) / dt
                    ph.bench_cpu_pct = 100 * (c1[3] - c0[3]) / dt
                    ph.agent_mem_mb = proc_mem_mb(pid_a)
                    ph.kernel_stamps = tap.kernel_stamps
                    phases.append(ph)
                bg.count = 0
                for t in tasks:
                    t.cancel()
                probe_got = list(probe.got)
                published = dict(nb.published)
                wire_sps = list(tap.setpoints)
                wire = np.array([(s.t_ns, *s.vel_ned_m_s) for s in wire_sps], dtype=np.float64)
                np.save(out / "wire_setpoints.npy", wire)  # t_ns (realtime), vn, ve, vd
    finally:
        if probe is not None:
            probe.close()
        sw.close_taps()
    # Zenoh publish -> received (probe), per phase by the trial states' and the stream's seqs.
    lat = {seq: (t - published[seq]) * 1e-9 for seq, t in probe_got if seq in published}
    for ph in phases:
        seqs = [t.seq for t in ph.trials]
        lo, hi = min(seqs), max(seqs) + 1
        ph.transport_s = [v for s, v in lat.items() if lo <= s <= hi]
    decompose(phases, out / "records" / "agent_0.csv", wire_sps)
    (out / "trials.json").write_text(json.dumps([
        {"phase": ph.name, "trials": [{"seq": t.seq, "background": t.background, "t_pub_ns": t.t_pub_ns,
                                       "t_wire_ns": t.t_wire_ns, "latency_s": t.latency_s,
                                       "jump_m_s": t.jump_m_s, "settled": t.settled} for t in ph.trials],
         "decomposition": ph.decomposition, "transport_s": ph.transport_s}
        for ph in phases], allow_nan=True))
    return phases


def decompose(phases: list[PhaseResult], record: Path, wire: list[WireSetpoint]) -> None:
    """Explain each detected setpoint by the agent's flight record, and split its latency.

    The reacting tick is the first one flagged ``law_guard`` after the publish. Its command is
    either the detected setpoint (``setpoint_matches_tick``), or it never reached the wire and a
    later guard tick's command is the detected one (``superseded_in_link``: the link deferred it
    behind a re-send and the next tick replaced it); anything else is a detector error
    (``unexplained``). The split is publish -> start of the reacting tick -> wire, so a setpoint
    lost in the link counts in ``tick_start_to_wire``.
    """
    try:
        rec = read_record(record)
    except (OSError, ValueError) as exc:
        log.warning("no flight record (%s): no decomposition", exc)
        return
    wall = rec["wall_s"]
    flags = rec["flags"]
    cmd = np.stack([rec["cmd_e"], rec["cmd_n"]], axis=1)
    wire_t = np.array([sp.t_ns for sp in wire], dtype=np.int64)

    def on_wire(value: np.ndarray, t0_ns: int, t1_ns: int) -> bool:
        lo, hi = np.searchsorted(wire_t, t0_ns), np.searchsorted(wire_t, t1_ns, side="right")
        return any(np.abs(horizontal_enu(wire[k]) - value).max() <= 2e-3 for k in range(lo, hi))

    for ph in phases:
        pub_tick, tick_wire = [], []
        checks = dict.fromkeys(("guard_tick_found", "setpoint_matches_tick", "superseded_in_link",
                                "unexplained", "reacted_first_tick", "stamp_timed"), 0)
        for tr in ph.trials:
            if tr.t_wire_ns is None:
                continue
            t_pub = tr.t_pub_ns * 1e-9
            i0 = int(np.searchsorted(wall, t_pub - 0.0015))  # wall_s has ms resolution
            guard = [i for i in range(i0, min(i0 + 40, len(wall))) if "law_guard" in flags[i].split("|")]
            if not guard:
                checks["unexplained"] += 1
                continue
            idx = guard[0]
            checks["guard_tick_found"] += 1
            if np.abs(cmd[idx] - tr.setpoint_enu).max() <= 2e-3:
                checks["setpoint_matches_tick"] += 1
            elif (any(np.abs(cmd[i] - tr.setpoint_enu).max() <= 2e-3 for i in guard[1:3])
                  and not on_wire(cmd[idx], int((wall[idx] - 0.002) * 1e9), tr.t_wire_ns)):
                checks["superseded_in_link"] += 1
            else:
                checks["unexplained"] += 1
                continue
            # reacted on the first tick that started after the publish?
            checks["reacted_first_tick"] += int(not any(wall[j] > t_pub + 0.0005 for j in range(i0, idx)))
            # Tick start: the trial's stamp + the record's nbr_delay_s (us resolution) when that
            # agrees with the record's wall_s (ms resolution), else wall_s itself.
            tick_s = float(wall[idx])
            if tr.background == 0:
                d = float(rec["nbr_delay_s"][idx])
                if math.isfinite(d) and abs(t_pub + d - tick_s) <= 0.0006:
                    tick_s = t_pub + d
                    checks["stamp_timed"] += 1
            pub_tick.append(tick_s - t_pub)
            tick_wire.append(tr.t_wire_ns * 1e-9 - tick_s)
        ph.record_checks = checks
        if pub_tick:
            ph.decomposition = {"publish_to_tick_start_s": pub_tick, "tick_start_to_wire_s": tick_wire}


# --------------------------------------------------------------------------------- report
def ms(x: float) -> str:
    return f"{1e3 * x:7.1f}" if math.isfinite(x) else "      -"


def report(phases: list[PhaseResult], load: tuple[tuple[float, ...], tuple[float, ...]], wall_s: float) -> None:
    print("end-to-end latency: neighbour's Zenoh publish -> SET_POSITION_TARGET_LOCAL_NED on the wire")
    print(f"  machine: {os.cpu_count()} cores; load average before {load[0][0]:.2f} {load[0][1]:.2f} "
          f"{load[0][2]:.2f}, after {load[1][0]:.2f} {load[1][1]:.2f} {load[1][2]:.2f}; run {wall_s:.0f} s")
    kernel = all(ph.kernel_stamps for ph in phases)
    print(f"  wire times: {'kernel receive stamps (SO_TIMESTAMPNS)' if kernel else 'user space (no kernel stamps)'}"
          f" on the tap's socket, CLOCK_REALTIME like the publish stamps")
    print()
    print(f"  {'phase':<26}{'trials':>7}{'found':>6}{'p50':>8}{'p90':>8}{'p99':>8}{'max':>8}{'mean':>8}"
          f"{'expect':>8}{'ratio':>7}   (ms)")
    for ph in phases:
        lat = [t.latency_s for t in ph.trials]
        found = sum(1 for x in lat if math.isfinite(x))
        period = 1.0 / ph.control_rate_hz
        tw = ph.decomposition.get("tick_start_to_wire_s", [])
        expect = pct(ph.transport_s, 50) + period / 2 + (pct(tw, 50) if tw else 0.0)
        mean = float(np.nanmean(lat)) if found else math.nan
        print(f"  {ph.name:<26}{len(lat):>7}{found:>6}{ms(pct(lat, 50))}{ms(pct(lat, 90))}"
              f"{ms(pct(lat, 99))}{ms(pct(lat, 100))}{ms(mean)}{ms(expect)}{mean / expect:7.2f}")
    means = {ph.control_rate_hz: float(np.nanmean([t.latency_s for t in ph.trials])) for ph in phases
             if not ph.trials or ph.trials[0].background == 0}
    if 20.0 in means and 50.0 in means:
        print(f"  50 Hz / 20 Hz mean latency: {means[50.0] / means[20.0]:.2f} (control periods: 0.40)")
    print("  expect = Zenoh publish -> received (p50) + half a control period + tick start -> wire (p50):")
    print("  the control loop is periodic (it does not wake on a bus event), so a publish waits")
    print("  U(0, period) for the next tick; ratio = mean / expect")
    for ph in phases:
        if not ph.decomposition:
            continue
        d = ph.decomposition
        print()
        n_st = ph.record_checks.get("stamp_timed", 0)
        print(f"  decomposition, {ph.name} ({len(d['publish_to_tick_start_s'])} trials; tick start from the "
              f"flight record: nbr_delay_s for {n_st}, wall_s (1 ms) for the rest):")
        print(f"    {'':<42}{'p50':>8}{'p90':>8}{'p99':>8}{'max':>8}   (ms)")
        tr = ph.transport_s
        wait = [p - pct(tr, 50) for p in d["publish_to_tick_start_s"]]
        rows = [("Zenoh publish -> received (probe, 2 hops)", tr),
                ("publish -> start of the reacting tick", d["publish_to_tick_start_s"]),
                ("  of which waiting for the tick (- p50 above)", wait),
                ("tick start -> setpoint on the wire", d["tick_start_to_wire_s"])]
        for label, xs in rows:
            print(f"    {label:<42}{ms(pct(xs, 50))}{ms(pct(xs, 90))}{ms(pct(xs, 99))}{ms(pct(xs, 100))}")
        print(f"    uniform wait expectation: p50 {1e3 / ph.control_rate_hz / 2:.1f}, "
              f"p90 {0.9e3 / ph.control_rate_hz:.1f}, max {1e3 / ph.control_rate_hz:.1f} ms")
    print()
    print(f"  {'phase':<26}{'wire Hz':>8}{'noise p99':>10}{'max':>7}{'step':>7}{'thresh':>7}"
          f"{'jump p50':>9}{'tick = wire':>12}{'superseded':>11}{'unexpl.':>8}{'1st tick':>9}{'unsettled':>10}")
    for ph in phases:
        found = [t for t in ph.trials if t.t_wire_ns is not None]
        rc = ph.record_checks
        explained = rc.get("setpoint_matches_tick", 0) + rc.get("superseded_in_link", 0)
        print(f"  {ph.name:<26}{ph.wire_rate_hz:8.1f}{ph.noise_m_s.get('p99', math.nan):10.3f}"
              f"{ph.noise_m_s.get('max', math.nan):7.3f}{ph.expected_step_m_s:7.3f}{ph.threshold_m_s:7.3f}"
              f"{pct([t.jump_m_s for t in found], 50):9.3f}"
              f"{rc.get('setpoint_matches_tick', 0):>8}/{len(found):<3}{rc.get('superseded_in_link', 0):>11}"
              f"{rc.get('unexplained', 0):>8}{rc.get('reacted_first_tick', 0):>5}/{explained:<3}"
              f"{sum(not t.settled for t in ph.trials):>10}")
    print("  (m/s; noise = |setpoint change| with the neighbour out of range; step = max_accel / rate,")
    print("   the safety layer's bound on the first reacting setpoint. From the flight record: tick = wire:")
    print("   the detected setpoint is the command of the first tick flagged law_guard; superseded: that")
    print("   command never reached the wire (the link deferred it behind a re-send and the next tick")
    print("   replaced it), the next guard tick's did; unexpl.: neither (a detector error); 1st tick:")
    print("   the reacting tick is the first that started after the publish)")
    print()
    print(f"  {'agent process':<26}{'CPU % core':>11}{'VmRSS MB':>10}{'VmHWM MB':>10}"
          f"{'sim_bridge %':>13}{'bench %':>9}{'phase s':>9}")
    for ph in phases:
        print(f"  {ph.name:<26}{ph.agent_cpu_pct:11.1f}{ph.agent_mem_mb.get('VmRSS', math.nan):10.1f}"
              f"{ph.agent_mem_mb.get('VmHWM', math.nan):10.1f}{ph.bridge_cpu_pct:13.1f}{ph.bench_cpu_pct:9.1f}"
              f"{ph.wall_s:9.0f}")
    print("  (CPU from /proc/<pid>/stat utime+stime over the phase, % of one core; memory from")
    print("   /proc/<pid>/status at the end of the phase; bench = this process: GCS, neighbours, tap)")


async def run(trials: int, seed: int, baseline: bool, background: bool, out: Path) -> list[PhaseResult]:
    plan = [(0, trials)]
    if background:
        plan += [(10, max(trials // 4, 3)), (50, max(trials // 4, 3))]
    phases = await run_session(out / "rate20", 20.0, trials, plan, seed, "20 Hz")
    if baseline:
        phases += await run_session(out / "rate50", 50.0, max(trials // 2, 3), [(0, max(trials // 2, 3))],
                                    seed + 1, "50 Hz (baseline)")
    return phases


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=200, help="trials at 20 Hz without background (default 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-baseline", action="store_true", help="skip the 50 Hz session")
    p.add_argument("--no-background", action="store_true", help="skip the 10/50-neighbour phases")
    p.add_argument("--out", type=Path, help="keep logs and flight records here (default: a temp dir)")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.trials < 1:
        p.error("--trials must be >= 1")
    load0 = os.getloadavg()
    t0 = time.monotonic()
    failed: list[BaseException] = []
    with contextlib.ExitStack() as stack:
        out = args.out or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench_latency_")))
        try:
            phases = asyncio.run(run(args.trials, args.seed, not args.no_baseline, not args.no_background, out))
        except* (RuntimeError, TimeoutError) as eg:  # set-up or agent failures: a clear message
            failed.extend(eg.exceptions)
    if failed:
        print(f"bench_latency: {failed[0]!s}", file=sys.stderr)
        return 1
    report(phases, (load0, os.getloadavg()), time.monotonic() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
