"""The onboard agent: lifecycle, control loop and failsafes over the two ports.

    connect -> heartbeat and fix -> wait for start -> arm -> take off -> pre-stream setpoints
    -> OFFBOARD (position-held hover) -> epoch: record p(0), flock -> hold / land / RTL

The agent knows only the ports (``AutopilotLink``, ``NeighborBus``) and a clock. Decisions are
pure functions (``control_tick`` here, ``safety.check``, the law); the coroutines only move data.
Every path out of the flight loop - an operator command, a failsafe, an internal fault,
cancellation - leaves the vehicle commanded to something safe (hold, land, RTL or kill) before
the agent exits: never a stale velocity left running.

Time: ``clock.time()`` is the swarm clock (UNIX seconds; agents on different computers need it
synchronised, e.g. by GNSS-disciplined chrony); ``clock.monotonic()`` measures ages and rates.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from flockctl.agent import safety
from flockctl.agent.config import AgentConfig
from flockctl.agent.law import make_law
from flockctl.agent.navigation import Steering
from flockctl.model.navigation import SteerCommand
from flockctl.agent.record import FlightRecorder
from flockctl.agent.table import NeighbourTable
from flockctl.errors import CommandRejected, FlockctlError, LinkError
from flockctl.frames import enu_to_ned, fix_to_enu
from flockctl.transport import (
    AgentState,
    Command,
    CommandKind,
    InitialPosition,
    Lifecycle,
    MemberLeft,
    StartEpoch,
)

log = logging.getLogger(__name__)


class Clock(Protocol):
    def time(self) -> float: ...
    def monotonic(self) -> float: ...


class SystemClock:
    def time(self) -> float:
        return time.time()

    def monotonic(self) -> float:
        return time.monotonic()


class ExitCode(enum.IntEnum):
    LANDED = 0  # landed after LAND / RTL (or ended on the ground)
    KILLED = 3
    LINK_LOST = 4
    FAULT = 5
    HELD = 6  # left the vehicle holding (operator hold at shutdown, or a failsafe hold)


@dataclass
class Shared:
    """State shared between the agent's tasks (only the event loop thread touches it)."""

    epoch: StartEpoch | None = None
    start_requested: bool = False
    command: Command | None = None  # latest operator command not yet acted upon
    migrate_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lifecycle: Lifecycle = Lifecycle.IDLE
    own_pos_m: np.ndarray | None = None  # (3,) ENU, measured
    ref_pos_m: np.ndarray | None = None  # law's reference (m,)
    members_left: set[int] = field(default_factory=set)


def own_position(cfg: AgentConfig, tel) -> np.ndarray | None:
    """Own WGS84 fix -> shared ENU frame (3,), or None without a valid fix."""
    if not tel.has_position or tel.gps_fix_type < 3:
        return None
    return fix_to_enu(tel.lat_deg, tel.lon_deg, tel.alt_amsl_m, cfg.swarm.datum)


class Agent:
    def __init__(self, agent_id: int, cfg: AgentConfig, link, bus, clock: Clock | None = None):
        self.id = agent_id
        self.cfg = cfg
        self.link = link
        self.bus = bus
        self.clock = clock or SystemClock()
        self.s = Shared()
        a = cfg.agent
        self.s.migrate_m_s = np.array([a.migrate_east_m_s, a.migrate_north_m_s, 0.0])
        self.dim = a.dim
        self.table = NeighbourTable(agent_id, a.dim, a.neighbor_timeout_s,
                                    max_entries=cfg.security.max_neighbors)  # = the bus's cap
        self.law = make_law(a.law, cfg.model_params, cfg.field_, cfg.nav)
        # the operator's current command and the commanded frame (agent/navigation.py)
        self.steering = Steering(cfg.nav, a.dim, SteerCommand.migrate(self.s.migrate_m_s[: a.dim]))
        self.pos0: np.ndarray | None = None
        self._p0_epoch: int | None = None
        self._p0_late = False
        self.prev_cmd = np.zeros(3)
        self._seq = 0
        self._last_pub = -math.inf
        self._event = asyncio.Event()
        self.exit_code: ExitCode | None = None
        rec = Path(a.record_dir) / f"agent_{agent_id}.csv" if a.record_dir else None
        self.recorder = FlightRecorder(rec)
        self.counters = {"ticks": 0, "overruns": 0, "holds": 0, "guard": 0, "breach": 0, "clamped": 0,
                         "auto_resumes": 0}

    # ------------------------------------------------------------------ persistence of p(0)
    def _state_file(self, epoch_id: int) -> Path:
        base = Path(self.cfg.agent.state_dir or Path.home() / ".local" / "state" / "flockctl")
        return base / f"{self.cfg.swarm.name}-agent{self.id}-epoch{epoch_id}.json"

    def _persist_p0(self, epoch_id: int, p0: np.ndarray) -> None:
        path = self._state_file(epoch_id)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps({"epoch_id": epoch_id, "pos0_enu_m": list(map(float, p0)),
                                       "datum_tag": self.cfg.swarm.datum.tag}))
            os.replace(tmp, path)  # atomic: a crash never leaves half a file
        except OSError as exc:
            log.warning("agent %d: cannot persist p(0) to %s: %s", self.id, path, exc)

    def _load_p0(self, epoch_id: int) -> np.ndarray | None:
        path = self._state_file(epoch_id)
        try:
            d = json.loads(path.read_text())
            if d.get("epoch_id") != epoch_id or d.get("datum_tag") != self.cfg.swarm.datum.tag:
                return None
            p = np.asarray(d["pos0_enu_m"], dtype=float)
            return p if np.isfinite(p).all() else None
        except (OSError, ValueError, KeyError, TypeError):
            return None

    # ------------------------------------------------------------------ bus side
    def _on_event(self, ev: Any) -> None:
        now = self.clock.monotonic()
        if isinstance(ev, AgentState):
            self.table.update_state(ev, now)
        elif isinstance(ev, InitialPosition):
            if self.s.epoch is not None and ev.epoch_id == self.s.epoch.epoch_id:
                self.table.update_initial(ev)
        elif isinstance(ev, StartEpoch):  # the bus delivers only later, plausible (signed) epochs
            if ev != self.s.epoch:
                self._set_epoch(ev)
        elif isinstance(ev, Command):
            self._on_command(ev)
        elif isinstance(ev, MemberLeft):
            self.table.remove(ev.agent_id)
        self._event.set()

    def _set_epoch(self, ev: StartEpoch) -> None:
        self.s.epoch = ev
        self.table.set_epoch(ev.epoch_id)
        if ev.migration_vel_enu_m_s is not None:
            v = np.zeros(3)
            mv = np.asarray(ev.migration_vel_enu_m_s, dtype=float)
            v[: mv.size] = mv
            self.s.migrate_m_s = v
            self.steering.set_initial(SteerCommand.migrate(v[: self.dim]))
        log.info("agent %d: epoch %d at t0 = %.3f", self.id, ev.epoch_id, ev.t0_unix_s)

    def _on_command(self, cmd: Command) -> None:
        log.info("agent %d: command %s", self.id, cmd.kind.name)
        if cmd.kind is CommandKind.START:
            self.s.start_requested = True
        elif cmd.kind is CommandKind.MIGRATE:
            v = np.zeros(3)
            if cmd.vel_enu_m_s is not None:
                mv = np.asarray(cmd.vel_enu_m_s, dtype=float)
                v[: mv.size] = mv
            self.s.migrate_m_s = v
            self.steering.on_command(cmd)
        elif cmd.kind is CommandKind.GOTO:
            self.steering.on_command(cmd)
        else:
            self.s.command = cmd

    async def _pump(self) -> None:
        async for ev in self.bus.events():
            self._on_event(ev)

    def _publish(self) -> None:
        """Own state on the bus. While flocking with a reference, the time stamp is the swarm
        time the reference belongs to (t0 + the law's model time), so that receivers can
        compensate the delay exactly."""
        pos = self.s.own_pos_m
        if pos is None:
            return
        ref = None
        t_stamp = self.clock.time()
        if (self.s.ref_pos_m is not None and self.law.publishes_reference and self.s.epoch is not None
                and self.s.lifecycle is Lifecycle.FLOCKING):  # the law's time stands still otherwise
            r = np.array(pos, dtype=float)
            r[: self.s.ref_pos_m.size] = self.s.ref_pos_m
            ref = tuple(float(x) for x in r)
            t_law = getattr(self.law, "clock", None)
            if t_law is not None and t_law.t_s is not None:
                t_stamp = self.s.epoch.t0_unix_s + t_law.t_s
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._last_pub = self.clock.monotonic()
        self.bus.publish_state(AgentState(
            agent_id=self.id, seq=self._seq, t_s=t_stamp,
            pos_enu_m=tuple(float(x) for x in pos), lifecycle=self.s.lifecycle, ref_enu_m=ref,
        ))
        if self.s.lifecycle is Lifecycle.FLOCKING and (rep := self.steering.repeat(self._last_pub)):
            with contextlib.suppress(FlockctlError):  # late joiners learn the current command
                self.bus.publish_command(rep)

    async def _publisher(self) -> None:
        """Publishes when the control loop does not (before take-off, in hold, landing)."""
        period = 1.0 / self.cfg.agent.publish_rate_hz
        while True:
            # While flocking the control loop publishes after each tick (exact time stamps).
            if (self.s.lifecycle is not Lifecycle.FLOCKING
                    and self.clock.monotonic() - self._last_pub >= 0.9 * period):
                self._publish()
            await asyncio.sleep(period)

    # ------------------------------------------------------------------ helpers
    def _state(self, lc: Lifecycle) -> None:
        if lc is not self.s.lifecycle:
            log.info("agent %d: %s -> %s", self.id, self.s.lifecycle.name, lc.name)
            self.s.lifecycle = lc
            self._publish()

    def _update_own(self) -> tuple[np.ndarray | None, float]:
        tel = self.link.telemetry()
        pos = own_position(self.cfg, tel)
        age = self.clock.monotonic() - tel.position_monotonic_s if pos is not None else math.inf
        if pos is not None:
            self.s.own_pos_m = pos
        return pos, age

    def _t_model(self) -> float:
        if self.s.epoch is None:
            return math.nan
        return self.clock.time() - self.s.epoch.t0_unix_s

    async def _send(self, v_enu: np.ndarray) -> None:
        ned = enu_to_ned(v_enu)
        verdict = await self.link.set_velocity_ned(float(ned[0]), float(ned[1]), float(ned[2]))
        if getattr(verdict, "name", "") == "CLAMPED":
            self.counters["clamped"] += 1

    # ------------------------------------------------------------------ the run
    async def run(self) -> ExitCode:
        """Fly until landed / killed / a failsafe; returns the exit code. Never leaves a stale
        velocity setpoint running."""
        cancelled = False
        try:
            async with asyncio.TaskGroup() as tg:
                pump = tg.create_task(self._pump(), name=f"agent{self.id}-bus")
                pub = tg.create_task(self._publisher(), name=f"agent{self.id}-publish")
                try:
                    self.exit_code = await self._fly()
                finally:
                    pump.cancel()
                    pub.cancel()
        except* asyncio.CancelledError:  # stopped (a signal): hold, then stop as asked
            cancelled = True
            await self._safe_stop("cancelled")
        except* Exception as eg:  # an internal fault: hold before exiting
            log.error("agent %d: fault: %r", self.id, eg.exceptions[0], exc_info=eg.exceptions[0])
            await self._safe_stop("internal fault")
            self.exit_code = ExitCode.FAULT
        finally:
            self.recorder.close()
            with contextlib.suppress(Exception):
                self._state(self.s.lifecycle)
        if cancelled:  # a plain CancelledError (except* would re-raise it wrapped in a group)
            raise asyncio.CancelledError
        return self.exit_code if self.exit_code is not None else ExitCode.FAULT

    async def _safe_stop(self, why: str) -> None:
        """Best effort, bounded: command Hold if the vehicle is in the air under our control."""
        try:
            tel = self.link.telemetry()
            if tel.link_alive and tel.armed and tel.in_air and tel.mode.name == "OFFBOARD":
                log.warning("agent %d: %s -> commanding HOLD", self.id, why)
                async with asyncio.timeout(5.0):
                    await self.link.hold()
        except BaseException as exc:  # noqa: BLE001 - shutting down: log, never raise
            log.error("agent %d: hold on %s failed: %r", self.id, why, exc)
        self.s.lifecycle = Lifecycle.FAULT if why != "cancelled" else Lifecycle.HOLD

    async def _fly(self) -> ExitCode:
        a = self.cfg.agent
        await self.link.connect(timeout_s=a.connect_timeout_s)
        tel = await self.link.wait_for(lambda t: own_position(self.cfg, t) is not None, a.connect_timeout_s)
        self._update_own()
        log.info("agent %d: link up (sysid %s), fix at %s", self.id, tel.system_id,
                 np.round(self.s.own_pos_m, 2))
        if a.set_px4_params:
            await self._check_px4_params()

        # A running flock (late join / restart)?
        epoch = await self.bus.query_epoch(timeout_s=1.0)
        if epoch is not None and epoch != self.s.epoch:
            self._set_epoch(epoch)
        joining = self.s.epoch is not None
        if not joining:
            self._state(Lifecycle.IDLE)
            while not self.s.start_requested and self.s.epoch is None:
                if (code := await self._idle_command()) is not None:
                    return code
                await self._wait_event(0.5)
                self._update_own()
        # Take off unless already flying (a restarted agent over a vehicle in the air).
        tel = self.link.telemetry()
        if not (tel.armed and tel.in_air):
            self._state(Lifecycle.ARMING)
            try:  # PX4 refuses with TEMPORARILY_REJECTED while a pre-arm check fails
                await self._retry("arm", self.link.arm, lambda t: t.armed, rejected_tries=2)
            except CommandRejected as exc:
                log.error("agent %d: PX4 refused to arm (%s): staying on the ground, disarmed"
                          " (PX4's detailed reasons: its events, e.g. in QGC)", self.id, exc)
                self._state(Lifecycle.FAULT)
                return ExitCode.FAULT
            self._state(Lifecycle.TAKEOFF)
            home_alt = tel.home.alt_amsl_m if tel.home else self.cfg.swarm.datum_alt_m
            climb = a.altitude_m + self.cfg.swarm.datum_alt_m - home_alt
            try:
                await self._retry("takeoff", lambda: self.link.takeoff(max(climb, 1.0)),
                                  lambda t: t.mode.name == "TAKEOFF" or t.rel_alt_m > 1.0,
                                  before=lambda: self._rearm_if_needed())
            except CommandRejected as exc:
                log.error("agent %d: PX4 refused the take-off (%s): disarming on the ground",
                          self.id, exc)
                with contextlib.suppress(FlockctlError, TimeoutError):
                    await self.link.disarm()
                self._state(Lifecycle.FAULT)
                return ExitCode.FAULT
            # Climbing ends in Hold at the target (PX4 clamps it to >= MIS_TAKEOFF_ALT).
            target = max(min(climb - 1.0, 0.8 * climb), 0.5)
            await self.link.wait_for(lambda t: t.rel_alt_m >= target, a.takeoff_timeout_s)
        # OFFBOARD hover at the current point, then flock from the epoch.
        pos, _ = self._update_own()
        hold_point = pos.copy() if pos is not None else np.zeros(3)
        hold_point[2] = a.altitude_m
        await self._send(np.zeros(3))
        try:  # PX4: TEMPORARILY_REJECTED without a live stream or a valid position estimate
            await self._retry("offboard", self.link.start_offboard,
                              lambda t: t.mode.name == "OFFBOARD", rejected_tries=1)
        except CommandRejected as exc:
            log.error("agent %d: PX4 refused OFFBOARD (%s): holding, setpoint stream stopped;"
                      " waiting for RESUME / LAND / RTL", self.id, exc)
            await self._do_hold("OFFBOARD refused")
            return await self._control_loop(hold_point)
        self._state(Lifecycle.READY)
        return await self._control_loop(hold_point)

    async def _retry(self, what: str, fn, done, *, tries: int = 4, before=None,
                     rejected_tries: int = 0) -> None:
        """A lifecycle command over a lossy link: its ACK (or the command) may be lost, so on
        no answer check whether the vehicle did it anyway (``done(telemetry)``), else send it
        again. A refusal (CommandRejected) is retried ``rejected_tries`` times, 1 s apart
        (PX4's TEMPORARILY_REJECTED), then raised."""
        for k in range(tries):
            if before is not None:
                await before()
            try:
                await fn()
                return
            except CommandRejected as exc:
                if rejected_tries <= 0 or k == tries - 1:
                    raise
                rejected_tries -= 1
                log.warning("agent %d: %s refused (%s); trying again in 1 s", self.id, what, exc)
                await asyncio.sleep(1.0)
                continue
            except (LinkError, TimeoutError) as exc:
                if done(self.link.telemetry()):
                    log.info("agent %d: %s: no answer, but the vehicle did it", self.id, what)
                    return
                if k == tries - 1:
                    raise
                log.warning("agent %d: %s: %s; retrying", self.id, what, exc)
                await asyncio.sleep(0.5)

    async def _rearm_if_needed(self) -> None:
        """PX4 disarms 10 s after arming without take-off; a retried take-off re-arms first."""
        if not self.link.telemetry().armed:
            await self._retry("arm", self.link.arm, lambda t: t.armed)

    async def _check_px4_params(self) -> None:
        """Offboard loss must end in Hold (COM_OBL_RC_ACT = 5), not PX4's default Position mode,
        which without RC descends (docs/px4_conformance.md)."""
        try:
            v = await self.link.get_param("COM_OBL_RC_ACT")
            if int(v) != 5:
                await self.link.set_param("COM_OBL_RC_ACT", 5)
                log.warning("agent %d: set COM_OBL_RC_ACT 5 (was %s): offboard loss -> Hold", self.id, v)
        except (FlockctlError, TimeoutError) as exc:
            log.warning("agent %d: cannot check COM_OBL_RC_ACT: %s", self.id, exc)

    async def _wait_event(self, timeout_s: float) -> None:
        self._event.clear()
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s):
                await self._event.wait()

    async def _idle_command(self) -> ExitCode | None:
        cmd, self.s.command = self.s.command, None
        if cmd is not None and cmd.kind is CommandKind.KILL:
            return ExitCode.KILLED
        return None

    def _announce_p0(self, pos: np.ndarray) -> None:
        """Record own p(0) once the epoch is announced (hovering, before t0), persist and
        publish it, so that every neighbour knows it at t0: a p(0) that arrives after t0 meets
        the stiff early phase (w = |N|/t) and kicks the flock."""
        ep = self.s.epoch
        assert ep is not None
        m = self.dim
        late = self.clock.time() - ep.t0_unix_s > 0.5
        p0 = None
        if late:  # joining a running epoch: the p(0) recorded then, if any
            p0 = self._load_p0(ep.epoch_id)
            if p0 is None:
                p0 = self.table.pos0.get(self.id)
        self._p0_fresh = p0 is None
        if p0 is None:
            p0 = pos[:m].copy()
            log.info("agent %d: p(0) = %s (epoch %d)", self.id, np.round(p0, 2), ep.epoch_id)
        else:
            log.info("agent %d: rejoining epoch %d with p(0) = %s", self.id, ep.epoch_id, np.round(p0, 2))
        self.pos0 = np.asarray(p0, dtype=float)[:m]
        self._p0_epoch = ep.epoch_id
        self._p0_late = late
        self._persist_p0(ep.epoch_id, self.pos0)
        self.table.pos0[self.id] = self.pos0
        p0_wire = np.array(pos, dtype=float)  # the bus carries 3D vectors: z = own altitude
        p0_wire[:m] = self.pos0
        try:
            self.bus.publish_initial(InitialPosition(
                agent_id=self.id, epoch_id=ep.epoch_id, pos0_enu_m=tuple(map(float, p0_wire))))
        except FlockctlError as exc:
            log.error("agent %d: cannot publish p(0): %s", self.id, exc)

    def _start_flocking(self, pos: np.ndarray) -> None:
        """At t0 the law starts from p(0) at rest; a late joiner starts where its vehicle is."""
        m = self.dim
        start = pos[:m] if self._p0_late else self.pos0
        self.law.reset(start, t_s=self._t_model())
        self.steering.start(self._p0_late, fresh_pos0=getattr(self, "_p0_fresh", False))

    async def _fetch_pos0(self) -> None:
        if self.s.epoch is None:
            return
        with contextlib.suppress(FlockctlError, TimeoutError):
            got = await self.bus.query_initial(timeout_s=1.0, epoch_id=self.s.epoch.epoch_id)
            for init in got.values():
                self.table.update_initial(init)

    async def _control_loop(self, hold_point: np.ndarray) -> ExitCode:
        a = self.cfg.agent
        period = 1.0 / a.control_rate_hz
        next_tick = self.clock.monotonic()
        flocking = False
        stale_since: float | None = None
        had_neighbours = False
        fetched_pos0 = False
        last_tick = self.clock.monotonic()
        link_lost_since: float | None = None
        stale_seen = getattr(self.link, "stale_events", 0)
        interrupted_at = -math.inf
        operator_hold = False
        while True:
            now_m = self.clock.monotonic()
            if now_m - last_tick > 0.8:  # this process stalled: the setpoint stream had a gap
                interrupted_at = now_m
            last_tick = now_m
            stale_now = getattr(self.link, "stale_events", 0)
            if stale_now != stale_seen:  # the link's own guard stopped our stream
                stale_seen, interrupted_at = stale_now, now_m
            # Link health first: lost -> passive; back -> resume if the loss was ours.
            tel = self.link.telemetry()
            if tel.heartbeat_age_s > a.link_timeout_s:
                if link_lost_since is None:
                    link_lost_since = now_m
                    log.error("agent %d: autopilot link lost (%.1f s)", self.id, tel.heartbeat_age_s)
                    # FAULT: neighbours drop us from the flock (our position is no longer known;
                    # a ghost at the last position would hold the flock back).
                    self._state(Lifecycle.FAULT)
                if now_m - link_lost_since > a.link_lost_exit_s:
                    self._state(Lifecycle.FAULT)
                    return ExitCode.LINK_LOST
                await asyncio.sleep(period)
                continue
            if link_lost_since is not None:
                log.warning("agent %d: autopilot link back after %.1f s", self.id, now_m - link_lost_since)
                link_lost_since, interrupted_at = None, now_m
                self._state(Lifecycle.HOLD)  # then resumes below if the vehicle is holding for us
            cmd, self.s.command = self.s.command, None
            if cmd is not None:
                code = await self._operator(cmd)
                if code is not None:
                    return code
                operator_hold = self.s.lifecycle is Lifecycle.HOLD
            if self.s.lifecycle is Lifecycle.HOLD or not tel.armed or tel.mode.name != "OFFBOARD":
                if not tel.armed:
                    log.error("agent %d: vehicle disarmed in flight phase (mode %s)", self.id, tel.mode.name)
                    self._state(Lifecycle.FAULT)
                    return ExitCode.FAULT
                ours = now_m - interrupted_at < 10.0
                if (tel.mode.name in ("HOLD", "OFFBOARD") and ours and not operator_hold
                        and self.counters["auto_resumes"] < a.max_auto_resumes):
                    # PX4 (or our link's guard) left OFFBOARD because *our* stream stopped:
                    # the cause is gone, so fly on (the reference kept running, tethered).
                    log.warning("agent %d: stream was interrupted; re-entering OFFBOARD", self.id)
                    self.counters["auto_resumes"] += 1
                    interrupted_at = -math.inf
                    with contextlib.suppress(FlockctlError, TimeoutError):
                        self.prev_cmd = np.zeros(3)
                        await self._send(np.zeros(3))
                        await self.link.start_offboard()
                        self._state(Lifecycle.FLOCKING if flocking else Lifecycle.READY)
                    continue
                if self.s.lifecycle is not Lifecycle.HOLD:
                    # Someone else (RC, another GCS, a PX4 failsafe) changed the mode: do not fight.
                    log.warning("agent %d: vehicle left OFFBOARD (mode %s): passive until RESUME",
                                self.id, tel.mode.name)
                    self.counters["holds"] += 1
                    self._state(Lifecycle.HOLD)
                await self._wait_event(period)
                continue
            pos, fix_age = self._update_own()
            now_wall = self.clock.time()
            ep = self.s.epoch
            nbrs = self.table.arrays(self.clock.monotonic())
            flags: list[str] = []
            acc = np.zeros(self.dim)
            n_in = 0
            if ep is not None and pos is not None and self._p0_epoch != ep.epoch_id:
                if flocking:  # a new epoch: the law restarts at its t0 (never a frozen clock)
                    flocking, fetched_pos0, hold_point = False, False, pos.copy()
                    hold_point[2] = a.altitude_m
                self._announce_p0(pos)
            if ep is not None and now_wall >= ep.t0_unix_s and pos is not None:
                if not fetched_pos0:
                    await self._fetch_pos0()
                    fetched_pos0 = True
                    nbrs = self.table.arrays(self.clock.monotonic())
                if not flocking:
                    self._start_flocking(pos)
                    flocking = True
                    self._state(Lifecycle.FLOCKING)
                t_model = now_wall - ep.t0_unix_s
                out = self.law.step(pos[: self.dim], self.pos0, nbrs, t_model, period,
                                    self.s.migrate_m_s[: self.dim], t0_swarm_s=ep.t0_unix_s,
                                    steering=self.steering, center0_m=Steering.center0(self.table.pos0))
                self.s.ref_pos_m = out.ref_pos_m
                acc, n_in, flags = out.accel_m_s2, out.n_neighbors, list(out.flags)
                cmd_v = np.zeros(3)
                cmd_v[: self.dim] = out.vel_cmd_m_s
                if self.dim == 2:
                    cmd_v[2] = a.altitude_gain_s * (a.altitude_m - pos[2])
                # All neighbours gone for a while (bus lost, everyone else down): hold.
                if len(nbrs.ids):
                    had_neighbours, stale_since = True, None
                elif had_neighbours:
                    stale_since = stale_since if stale_since is not None else self.clock.monotonic()
                    if self.clock.monotonic() - stale_since > a.stale_neighbors_hold_s:
                        log.warning("agent %d: no neighbour for %.1f s: holding", self.id,
                                    a.stale_neighbors_hold_s)
                        await self._do_hold("all neighbours stale")
                        continue
            else:  # hover at the hold point until the epoch
                cmd_v = np.zeros(3)
                if pos is not None:
                    cmd_v = a.hover_gain_s * (hold_point - pos)
                    cmd_v[2] = a.altitude_gain_s * (a.altitude_m - pos[2])
            own = pos if pos is not None else np.full(3, np.nan)
            verdict = safety.check(cmd_v, own, self.prev_cmd, nbrs.pos3_m, period, self.cfg.safety,
                                   fix_age_s=fix_age, fix_timeout_s=a.fix_timeout_s,
                                   fix_lost_hold_s=a.fix_lost_hold_s, check_altitude=flocking)
            flags += list(verdict.reasons)
            if verdict.guard_active:
                self.counters["guard"] += 1
            if verdict.breach:
                self.counters["breach"] += 1
            if verdict.action in (safety.Action.CONTINUE, safety.Action.BRAKE):
                await self._send(verdict.vel_enu_m_s)
                self.prev_cmd = verdict.vel_enu_m_s
            else:
                log.warning("agent %d: safety %s: %s", self.id, verdict.action.value, "; ".join(verdict.reasons))
                code = await self._failsafe(verdict.action, "; ".join(verdict.reasons))
                if code is not None:
                    return code
            if flocking and self.s.lifecycle is Lifecycle.FLOCKING:
                self._publish()
            self.recorder.write(
                wall_s=now_wall, t_model_s=self._t_model(), state=self.s.lifecycle.name,
                pos_e=own[0], pos_n=own[1], pos_u=own[2],
                ref_e=(self.s.ref_pos_m[0] if self.s.ref_pos_m is not None else math.nan),
                ref_n=(self.s.ref_pos_m[1] if self.s.ref_pos_m is not None else math.nan),
                n_neighbors=n_in, n_known=len(nbrs.ids),
                nbr_age_max_s=float(nbrs.age_s.max()) if len(nbrs.ids) else math.nan,
                nbr_delay_s=float(np.mean(now_wall - nbrs.ref_t_s)) if len(nbrs.ids) else math.nan,
                acc_e=acc[0], acc_n=acc[1], cmd_e=self.prev_cmd[0], cmd_n=self.prev_cmd[1],
                cmd_u=self.prev_cmd[2], action=verdict.action.value, flags="|".join(flags),
            )
            self.counters["ticks"] += 1
            next_tick += period
            delay = next_tick - self.clock.monotonic()
            if delay < -period:  # overrun: do not try to catch up with a burst
                self.counters["overruns"] += 1
                next_tick = self.clock.monotonic()
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))

    async def _do_hold(self, why: str) -> None:
        self.counters["holds"] += 1
        with contextlib.suppress(FlockctlError, TimeoutError):
            await self.link.hold()
        self.prev_cmd = np.zeros(3)
        self._state(Lifecycle.HOLD)
        log.warning("agent %d: HOLD (%s)", self.id, why)

    async def _failsafe(self, action: safety.Action, why: str) -> ExitCode | None:
        if action is safety.Action.HOLD:
            await self._do_hold(why)
            return None
        if action is safety.Action.LAND:
            return await self._land()
        return await self._rtl()

    async def _operator(self, cmd: Command) -> ExitCode | None:
        k = cmd.kind
        if k is CommandKind.HOLD:
            await self._do_hold("operator")
        elif k is CommandKind.RESUME and self.s.lifecycle is Lifecycle.HOLD:
            self.counters["auto_resumes"] = 0
            await self._send(np.zeros(3))
            self.prev_cmd = np.zeros(3)
            try:
                await self.link.start_offboard()
            except (FlockctlError, TimeoutError) as exc:
                log.error("agent %d: RESUME: OFFBOARD not entered (%s): still holding", self.id, exc)
                await self._do_hold("RESUME refused")
                return None
            self._state(Lifecycle.FLOCKING if self.s.epoch else Lifecycle.READY)
        elif k is CommandKind.LAND:
            return await self._land()
        elif k is CommandKind.RTL:
            return await self._rtl()
        elif k is CommandKind.KILL:
            log.critical("agent %d: KILL by operator", self.id)
            with contextlib.suppress(FlockctlError, TimeoutError):
                await self.link.kill()
            self._state(Lifecycle.FAULT)
            return ExitCode.KILLED
        return None

    async def _land(self) -> ExitCode:
        self._state(Lifecycle.LANDING)
        return await self._until_landed(self.link.land, "LAND")

    async def _rtl(self) -> ExitCode:
        self._state(Lifecycle.RTL)
        return await self._until_landed(self.link.return_to_launch, "RTL")

    async def _until_landed(self, command, mode: str) -> ExitCode:
        """Command LAND / RTL until the vehicle shows it, then wait for touchdown and disarm.

        A command whose ACK is lost (a lossy link, a saturated companion computer) is sent
        again while the vehicle is not in the mode yet; the agent keeps publishing, a KILL
        still applies, and it gives up only if the link stays lost for ``link_lost_exit_s``."""
        a = self.cfg.agent
        next_try = -math.inf
        while True:
            tel = self.link.telemetry()
            self._update_own()
            if not tel.armed and not tel.in_air:
                self._state(Lifecycle.LANDED)
                return ExitCode.LANDED
            if tel.heartbeat_age_s > a.link_lost_exit_s:
                self._state(Lifecycle.FAULT)
                return ExitCode.LINK_LOST
            cmd, self.s.command = self.s.command, None
            if cmd is not None and cmd.kind is CommandKind.KILL:
                with contextlib.suppress(FlockctlError, TimeoutError):
                    await self.link.kill()
                self._state(Lifecycle.FAULT)
                return ExitCode.KILLED
            in_mode = tel.mode.name == mode or (mode == "RTL" and tel.mode.name == "LAND")
            if not in_mode and tel.armed and self.clock.monotonic() >= next_try:
                next_try = self.clock.monotonic() + 3.0
                try:
                    await command()
                except CommandRejected as exc:
                    log.error("agent %d: %s rejected: %s", self.id, mode, exc)
                except (LinkError, TimeoutError) as exc:
                    log.warning("agent %d: %s not confirmed (%s); retrying", self.id, mode, exc)
            await self._wait_event(0.5)
