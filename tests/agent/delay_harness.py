"""A closed loop of real agents on a simulated clock, with late, bursty and jittered states.

Each vehicle is a point mass whose velocity follows its setpoint with a first-order lag; each
agent is a real ``flockctl.agent.runner.Agent`` (its neighbour table, orphan tracker, law,
flock-loss rule and safety layer: ``Agent._on_flocking`` ticked as the control loop ticks it);
the bus between them delivers every published state late by a delay model. No wall clock, no
sockets: seconds of flight run in a fraction of that, the same every time for a seed.

Used by tests/agent/test_delay.py and benchmarks/study_delay.py (docs/reliability.md).
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field, replace
from types import SimpleNamespace

import numpy as np

from flockctl.agent.config import load_agent_config
from flockctl.agent.lifecycle import State
from flockctl.agent.runner import Agent
from flockctl.frames import enu_to_geodetic
from flockctl.swarm import spawn_square
from flockctl.transport import Lifecycle, StartEpoch

T0_UNIX_S = 1_766_400_000.0


@dataclass(frozen=True)
class DelayModel:
    """How late each published state arrives (s): ``delay_s`` + uniform(0, ``jitter_s``) per
    message and recipient; during a burst (every ``burst_every_s``, lasting uniform
    ``burst_s``) every state is withheld and delivered at once when it ends."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    burst_every_s: float = 0.0  # 0: no bursts
    burst_s: tuple[float, float] = (0.5, 1.5)

    def bursts(self, duration_s: float, rng: np.random.Generator) -> list[tuple[float, float]]:
        if not self.burst_every_s > 0:
            return []
        out, t = [], self.burst_every_s / 2
        while t < duration_s:
            out.append((t, t + float(rng.uniform(*self.burst_s))))
            t += self.burst_every_s
        return out


@dataclass
class Result:
    min_sep_m: float  # closest pair over the run (ground truth, horizontal)
    pairs_under_0_5: int  # distinct pairs that came under 0.5 m
    dispersion_m_s: float  # mean |v_i - mean v| over the last quarter of the run
    guard_ticks: int
    breach_ticks: int
    events: list[tuple[float, int, str]] = field(default_factory=list)  # (t, agent, event)
    worst_pair: tuple[int, int] = (-1, -1)
    travel_m: float = 0.0  # how far the flock's centroid moved from t0 to the end


class _Bus:
    """What the agent's flocking tick uses of a bus: publish (captured), members, p(0)s."""

    def __init__(self, ids, out: list):
        self._ids, self._out = set(ids), out

    def publish_state(self, st) -> None:
        self._out.append(st)

    def publish_command(self, cmd) -> None:
        pass

    def members(self) -> set:
        return set(self._ids)

    def initials(self, epoch_id):
        return {}


class _Clock:
    def __init__(self, offset_s: float = 0.0):
        self.t, self.offset_s = 0.0, offset_s

    def time(self) -> float:
        return T0_UNIX_S + self.t + self.offset_s

    def monotonic(self) -> float:
        return 100.0 + self.t


class _Link:
    """The vehicle's telemetry as the agent reads it, and its setpoint."""

    def __init__(self, cfg, clock: _Clock):
        self.cfg, self.clock = cfg, clock
        self.sp_enu = np.zeros(3)
        self.fix = (0.0, 0.0, 0.0)
        self.fix_mono = 0.0

    def observe(self, pos_enu: np.ndarray) -> None:
        lat, lon, alt = enu_to_geodetic(pos_enu, self.cfg.swarm.datum)
        self.fix, self.fix_mono = (float(lat), float(lon), float(alt)), self.clock.monotonic()

    def telemetry(self):
        mode = SimpleNamespace(name="OFFBOARD")
        return SimpleNamespace(has_position=True, gps_fix_type=3, lat_deg=self.fix[0], lon_deg=self.fix[1],
                               alt_amsl_m=self.fix[2], position_monotonic_s=self.fix_mono,
                               heartbeat_age_s=0.1, armed=True, mode=mode)

    async def set_velocity_ned(self, vn, ve, vd, yaw_rad=None):
        self.sp_enu = np.array([ve, vn, -vd])


def run(n: int = 10, duration_s: float = 30.0, delay: DelayModel = DelayModel(), *,
        migrate_m_s: tuple[float, float] = (0.0, 0.0), seed: int = 0, lag_s: float = 0.4,
        skew_s: float = 0.0, plant_dt_s: float = 0.01, spacing_m: float = 2.5,
        kick_m_s: float = 0.0, swap: bool = False, law_speed_m_s: float | None = None,
        warmup_s: float = 2.0) -> Result:
    """Fly ``n`` agents for ``duration_s`` (simulated) with ``delay`` on every state.

    The agents start at rest on their p(0)s (spawned ``spacing_m`` apart at least), their
    clocks ``skew_s`` apart at most; ``kick_m_s``: each vehicle starts with a random velocity
    of that size (a disturbed flock: gusts, a late start); ``swap``: each vehicle starts on the
    p(0) of another (a random permutation), so that reaching their places crosses their paths
    (the guard's work); ``law_speed_m_s``: the law's command bound (``[field]
    max_cmd_speed_m_s``). For ``warmup_s`` before the epoch's t0 the agents hover and publish
    (as before a real t0: every agent has heard the others when the flock starts)."""
    return asyncio.run(_run(n, duration_s, delay, migrate_m_s, seed, lag_s, skew_s, plant_dt_s, spacing_m,
                            kick_m_s, swap, law_speed_m_s, warmup_s))


async def _run(n, duration_s, delay, migrate_m_s, seed, lag_s, skew_s, plant_dt_s, spacing_m,
               kick_m_s, swap, law_speed_m_s, warmup_s) -> Result:
    rng = np.random.default_rng(seed)
    cfg = load_agent_config(None)
    if law_speed_m_s is not None:
        cfg = cfg.with_(field_=replace(cfg.field_, max_cmd_speed_m_s=law_speed_m_s))
    alt = cfg.agent.altitude_m
    spawn = spawn_square(n, rng, spacing_m)
    start = spawn[rng.permutation(n)] if swap else spawn
    pos = np.column_stack([start, np.full(n, alt)])
    vel = np.zeros((n, 3))
    if kick_m_s > 0:
        ang = rng.uniform(0, 2 * math.pi, n)
        vel[:, 0], vel[:, 1] = kick_m_s * np.cos(ang), kick_m_s * np.sin(ang)
    ids = list(range(1, n + 1))
    outbox: list = []
    bus = _Bus(ids, outbox)
    epoch = StartEpoch(epoch_id=7, t0_unix_s=T0_UNIX_S + warmup_s,
                       migration_vel_enu_m_s=tuple(map(float, migrate_m_s)) if any(migrate_m_s) else None)
    agents, links, clocks = [], [], []
    for k, i in enumerate(ids):
        clock = _Clock(float(rng.uniform(-skew_s, skew_s)) if skew_s > 0 else 0.0)
        link = _Link(cfg, clock)
        a = Agent(i, cfg, link, bus, clock=clock)
        a._set_epoch(epoch)
        for kk, j in enumerate(ids):
            a.table.set_pos0(j, spawn[kk].copy())
        a.pos0 = spawn[k].copy()
        a._p0_epoch = epoch.epoch_id
        a.state, a.s.lifecycle = State.FLOCKING, Lifecycle.FLOCKING
        agents.append(a)
        links.append(link)
        clocks.append(clock)
    period = 1.0 / cfg.agent.control_rate_hz
    phase = rng.uniform(0.0, period, n)
    next_tick = phase.copy()
    held = [False] * n
    bursts = delay.bursts(duration_s, rng)
    pending: list[tuple[float, int, int, object]] = []  # (deliver at, order, recipient index, state)
    order = 0
    min_sep, worst, under = math.inf, (-1, -1), set()
    guard = breach = 0
    events: list[tuple[float, int, str]] = []
    disp: list[float] = []
    iu, ju = np.triu_indices(n, 1)
    steps = round((warmup_s + duration_s) / plant_dt_s)
    c0 = pos[:, :2].mean(axis=0)
    for step in range(steps):
        t = step * plant_dt_s
        for c in clocks:
            c.t = t
        # deliver what is due, in order, to each recipient
        if pending:
            due = [p for p in pending if p[0] <= t]
            if due:
                pending = [p for p in pending if p[0] > t]
                due.sort(key=lambda p: (p[0], p[1]))
                per: dict[int, list] = {}
                for _, _, r, st in due:
                    per.setdefault(r, []).append(st)
                for r, sts in per.items():
                    agents[r]._on_events(sts)
        # control ticks
        for k, a in enumerate(agents):
            if t + 1e-9 < next_tick[k]:
                continue
            next_tick[k] += period
            links[k].observe(pos[k])
            a._row = {}
            if t < warmup_s:  # hovering before t0, publishing
                a._update_own()
                a._publish()
            elif held[k]:
                links[k].sp_enu = np.zeros(3)
                a._update_own()
                a._publish()
            else:
                ev = await a._on_flocking()
                if ev is not None:
                    events.append((t, ids[k], ev.name))
                    held[k] = True
                    a.s.lifecycle = Lifecycle.HOLD
                    links[k].sp_enu = np.zeros(3)
            # what it published: to every other agent, late
            for st in outbox:
                for r in range(n):
                    if r == k:
                        continue
                    d = t + delay.delay_s + (float(rng.uniform(0, delay.jitter_s)) if delay.jitter_s > 0 else 0.0)
                    for b0, b1 in bursts:
                        if b0 <= t < b1:
                            d = max(d, b1)
                    order += 1
                    pending.append((d, order, r, st))
            outbox.clear()
        # the vehicles: velocity follows the setpoint with a first-order lag (still before t0)
        sp = np.array([ln.sp_enu for ln in links]) if t >= warmup_s else np.zeros((n, 3))
        vel += (sp - vel) * (plant_dt_s / lag_s)
        pos += vel * plant_dt_s
        dxy = pos[iu, :2] - pos[ju, :2]
        d = np.sqrt(np.einsum("ij,ij->i", dxy, dxy))
        m = int(np.argmin(d))
        if d[m] < min_sep:
            min_sep, worst = float(d[m]), (ids[iu[m]], ids[ju[m]])
        for q in np.flatnonzero(d < 0.5):
            under.add((int(iu[q]), int(ju[q])))
        if t >= warmup_s + 0.75 * duration_s:
            v = vel[:, :2]
            disp.append(float(np.linalg.norm(v - v.mean(axis=0), axis=1).mean()))
    guard = sum(a.counters["guard"] for a in agents)
    breach = sum(a.counters["breach"] for a in agents)
    return Result(min_sep, len(under), float(np.mean(disp)) if disp else math.nan, guard, breach, events, worst,
                  float(np.linalg.norm(pos[:, :2].mean(axis=0) - c0)))
