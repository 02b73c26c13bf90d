"""The onboard agent: lifecycle, control loop and failsafes over the two ports.

    connect -> heartbeat and fix -> wait for start -> arm -> take off -> pre-stream setpoints
    -> OFFBOARD (position-held hover) -> epoch: record p(0), flock -> hold / land / RTL

The lifecycle is the explicit state machine of ``lifecycle.py``: ``Agent._fly`` runs one handler
per state (``_on_<state>``), each returns the event that ends its state, and ``_transition`` (the
table ``TRANSITIONS``) is the only place the state changes; ``_enter`` holds the entry actions.
The agent knows only the ports (``AutopilotLink``, ``NeighborBus``) and a clock. Decisions are
pure functions (``safety.check``, the law, ``lifecycle.next_state``, the orphan rule in
``orphans.py``); the coroutines only move data.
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from flockctl import clock as _clock
from flockctl.agent import safety
from flockctl.agent.config import AgentConfig
from flockctl.agent.law import make_law
from flockctl.agent.lifecycle import TERMINAL, TICKED, Event, State, next_state, published
from flockctl.agent.navigation import Steering
from flockctl.agent.orphans import OrphanParams, OrphanTracker
from flockctl.agent.record import FlightRecorder
from flockctl.agent.table import NeighbourTable
from flockctl.autopilot.port import LandedState
from flockctl.errors import CommandRejected, FlockctlError, LinkError
from flockctl.frames import fix_to_enu
from flockctl.model.navigation import SteerCommand
from flockctl.model.pairref import join_transit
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
    """The swarm clock of the running loop (flockctl/clock.py): the wall's, or a lockstep run's."""

    def time(self) -> float:
        return _clock.now()

    def monotonic(self) -> float:
        return _clock.monotonic()


class ExitCode(enum.IntEnum):
    LANDED = 0  # landed after LAND / RTL (or ended on the ground)
    KILLED = 3
    LINK_LOST = 4
    FAULT = 5
    HELD = 6  # left the vehicle holding (operator hold at shutdown, or a failsafe hold)


S = State
#: transitions in a row without the control period passing (then one period: _tick)
_MAX_UNPACED_EVENTS = 4
#: the exit code of each terminal state
EXIT_CODES = {S.LANDED: ExitCode.LANDED, S.KILLED: ExitCode.KILLED, S.LOST: ExitCode.LINK_LOST,
              S.FAULT: ExitCode.FAULT}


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
        self.law = make_law(a.law, cfg.model_params, cfg.field_, cfg.nav,
                            pair_reference=a.pair_reference)
        # the operator's current command and the commanded frame (agent/navigation.py)
        self.steering = Steering(cfg.nav, a.dim, SteerCommand.migrate(self.s.migrate_m_s[: a.dim]))
        self.pos0: np.ndarray | None = None
        self._center0_version, self._center0_m = -1, None  # Steering.center0 of the table's p(0)s
        self._p0_epoch: int | None = None
        self._p0_late = False
        self.prev_cmd = np.zeros(3)
        self._seq = 0
        self._last_pub = -math.inf
        self._event = asyncio.Event()
        self._lifecycle_changed = asyncio.Event()  # set when the published lifecycle changes
        self.exit_code: ExitCode | None = None
        rec = Path(a.record_dir) / f"agent_{agent_id}.csv" if a.record_dir else None
        self.recorder = FlightRecorder(rec)
        self.counters = {"ticks": 0, "overruns": 0, "holds": 0, "guard": 0, "breach": 0, "clamped": 0,
                         "auto_resumes": 0, "flock_loss_brakes": 0}
        self.orphans = OrphanTracker(agent_id, OrphanParams(loss_fraction=cfg.agent.flock_loss_fraction))
        self.muted = False  # set_muted
        # the state machine (lifecycle.py) and the bookkeeping its handlers share
        self.state = State.CONNECTING
        self.transitions: list[tuple[State, Event, State]] = []  # history, oldest first
        self._why = ""  # the reason of the event being returned (logged with the transition)
        self._hold_point = np.zeros(3)  # READY hovers here (ENU m), taken on entering OFFBOARD
        self._law_epoch: int | None = None  # the epoch the law was started for
        self._pos0_query: asyncio.Task | None = None  # the p(0)s missed, asked for (_fetch_pos0_soon)
        self._hover_epoch: int | None = None  # a new epoch we hover for until its t0
        self._last_tick_m = self._next_tick_m = 0.0
        self._interrupted_at = -math.inf  # when our own setpoint stream last had a gap
        self._stale_seen = 0  # the link's stale_events seen so far
        self._stale_since: float | None = None  # flocking without any neighbour since
        self._had_neighbours = False
        self._brake_point: np.ndarray | None = None  # braking here for a flock loss (orphans.py)
        self._unpaced = 0  # transitions since the last paced tick
        self._stop_point: np.ndarray | None = None  # the guard stopped us here (safety.check)
        self._joined = False  # a late joiner has met the flock (join transit off)
        self._lost_from, self._lost_since = State.FLOCKING, 0.0  # LINK_LOST: entered from, at
        self._next_try_m = -math.inf  # LANDING / RTL: when to send the command again
        self._row: dict[str, Any] = {}  # this tick's flight-record fields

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
    def set_muted(self, muted: bool) -> None:
        """Mute (True) the agent's bus traffic both ways - nothing published, everything received
        dropped - as a lost network would; False: back. (A test hook: SIGUSR1 / SIGUSR2.)"""
        if muted != self.muted:
            log.warning("agent %d: bus traffic %s", self.id, "muted" if muted else "unmuted")
        self.muted = muted

    def _on_event(self, ev: Any) -> None:
        if self.muted:
            return
        now = self.clock.monotonic()
        if isinstance(ev, AgentState):
            self.table.update_state(ev, now)
            self.orphans.observe_state(ev, now, self.clock.time())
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

    def _on_events(self, events: list[Any]) -> None:
        """``_on_event`` of each, in order; the states (all but a few) handled here with the
        clocks read once for the batch instead of once per state (~1 us a state less; 1000
        states/s at 50 neighbours)."""
        if self.muted or not events:
            return
        now, wall = self.clock.monotonic(), self.clock.time()
        update, observe = self.table.update_state, self.orphans.observe_state
        for ev in events:
            if type(ev) is AgentState:
                update(ev, now)
                observe(ev, now, wall)
            else:
                self._on_event(ev)
        self._event.set()

    def _set_epoch(self, ev: StartEpoch) -> None:
        self.s.epoch = ev
        self.table.set_epoch(ev.epoch_id)
        # The p(0)s of this epoch heard before the epoch itself (the bus hands over what each
        # key received in turn: p(0)s can come before the epoch they belong to, and the event
        # handler drops a p(0) of an epoch not yet known): measured, a host of 25 knew 6-45
        # of its 49 neighbours' p(0)s at t0 where its bus had all of them.
        for init in self.bus.initials(ev.epoch_id).values():
            if init.agent_id != self.id:
                self.table.update_initial(init)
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
            if self.steering.on_command(cmd):  # an older one never replaces the current command
                v = np.zeros(3)
                if cmd.vel_enu_m_s is not None:
                    mv = np.asarray(cmd.vel_enu_m_s, dtype=float)
                    v[: mv.size] = mv
                self.s.migrate_m_s = v
        elif cmd.kind is CommandKind.GOTO:
            self.steering.on_command(cmd)
        else:
            self.s.command = cmd

    async def _pump(self) -> None:
        async for ev in self.bus.events():
            self._on_event(ev)

    def _take_bus_events(self) -> None:
        """At a tick's start: what the bus has received by now (a polled receive holds samples
        until drained, ZenohBus), handled here, so the tick sees every state received before it."""
        drain = getattr(self.bus, "drain", None)
        if drain is not None and drain():
            self._on_events(self.bus.poll_events())
        defer = getattr(self.bus, "defer_poll", None)
        if defer is not None:  # the next tick drains: the bus's own poll only if it does not come
            defer(1.5 / self.cfg.agent.control_rate_hz)

    def _publish(self) -> None:
        """Own state on the bus. While flocking with a reference, the time stamp is the swarm
        time the reference belongs to (t0 + the law's model time), so that receivers can
        compensate the delay exactly."""
        pos = self.s.own_pos_m
        if pos is None or self.muted:
            return
        ref = None
        # Outside flocking the stamp is the time the position was measured: a receiver can tell
        # a stale position (our autopilot link lost) from a fresh one (orphans.py).
        t_stamp = self.clock.time() - min(max(self._fix_age_s(), 0.0), 3600.0)
        flocking = self.state is S.FLOCKING and self.s.epoch is not None
        pos_t = np.asarray(pos, dtype=np.float64).tolist()  # Python floats, as float(x) each
        if flocking and self.s.ref_pos_m is not None and self.law.publishes_reference:
            r = list(pos_t)
            ref_m = np.asarray(self.s.ref_pos_m, dtype=np.float64).ravel()
            r[: ref_m.size] = ref_m.tolist()
            ref = tuple(r)
            t_law = getattr(self.law, "clock", None)
            if t_law is not None and t_law.t_s is not None:
                t_stamp = self.s.epoch.t0_unix_s + t_law.t_s
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._last_pub = self.clock.monotonic()
        self.bus.publish_state(AgentState(
            agent_id=self.id, seq=self._seq, t_s=t_stamp,
            pos_enu_m=tuple(pos_t), lifecycle=self.s.lifecycle, ref_enu_m=ref,
        ))
        if self.s.lifecycle is Lifecycle.FLOCKING and (rep := self.steering.repeat(self._last_pub)):
            # late joiners learn the current command: the ground station's own signed payload,
            # as this bus received it (an agent never seals a command)
            self.bus.repeat_command(rep.command_id)

    async def _publisher(self) -> None:
        """Publishes when the control loop does not (before take-off, in hold, landing)."""
        period = 1.0 / self.cfg.agent.publish_rate_hz
        while True:
            # While flocking the control loop publishes after each tick (exact time stamps):
            # nothing to do here until the lifecycle changes (no wake-up per period).
            if self.s.lifecycle is Lifecycle.FLOCKING:
                self._lifecycle_changed.clear()
                await self._lifecycle_changed.wait()
                continue
            if self.clock.monotonic() - self._last_pub >= 0.9 * period:
                # The position as measured now: states without a tick (take-off waits for the
                # climb) would otherwise publish a frozen position that then jumps metres (the
                # neighbours' speed gate refused every such jump: docs/reliability.md).
                self._update_own()
                self._publish()
            await asyncio.sleep(period)

    # ------------------------------------------------------------------ helpers
    def _state(self, lc: Lifecycle) -> None:
        if lc is not self.s.lifecycle:
            log.debug("agent %d: publishing %s (was %s)", self.id, lc.name, self.s.lifecycle.name)
            self.s.lifecycle = lc
            self._lifecycle_changed.set()
            self._publish()

    def _fix_age_s(self) -> float:
        tel = self.link.telemetry()
        return self.clock.monotonic() - tel.position_monotonic_s if tel.has_position else math.inf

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
        e, n, u = np.asarray(v_enu, dtype=np.float64).reshape(3).tolist()  # enu_to_ned, in floats
        verdict = await self.link.set_velocity_ned(n, e, -u)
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
                    if self._pos0_query is not None:
                        self._pos0_query.cancel()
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

    # ------------------------------------------------------------------ the state machine
    async def _fly(self) -> ExitCode:
        """Run the lifecycle (``lifecycle.py``) until a terminal state: one handler per state;
        a handler returns the event that ends its state (``None``: stay); ``_transition`` is the
        only place the state changes. Ticked states run one control tick per call."""
        handlers = {
            S.CONNECTING: self._on_connecting, S.IDLE: self._on_idle, S.ARMING: self._on_arming,
            S.TAKEOFF: self._on_takeoff, S.ENTERING: self._on_entering, S.READY: self._on_ready,
            S.FLOCKING: self._on_flocking, S.HOLD: self._on_holding, S.PASSIVE: self._on_holding,
            S.LINK_LOST: self._on_link_lost, S.LANDING: self._on_landing, S.RTL: self._on_landing,
        }
        while self.state not in TERMINAL:
            if self.state in TICKED:
                event = await self._tick(handlers[self.state])
            else:
                event = await handlers[self.state]()
            if event is not None:
                await self._transition(event)
        return EXIT_CODES[self.state]

    async def _transition(self, event: Event) -> None:
        """Apply ``event`` (TRANSITIONS), log it, publish the new lifecycle, run the entry action."""
        before = self.state
        after = next_state(before, event)
        why = f" ({self._why})" if self._why else ""
        log.info("agent %d: %s -> %s on %s%s", self.id, before.name, after.name, event.name, why)
        self.transitions.append((before, event, after))
        self._why = ""
        self.state = after
        # the guard's stop point is one stay's: a stop in a later state holds where it begins
        self._stop_point = None
        self._state(published(after, self.s.lifecycle))
        await self._enter(after, before, event)
        # Time spent in a command (hold, OFFBOARD entry) is not a stall of the control loop.
        self._last_tick_m = self._next_tick_m = self.clock.monotonic()

    async def _enter(self, state: State, before: State, event: Event) -> None:
        """Entry actions: what the vehicle is commanded on entering ``state``."""
        if state is S.HOLD and event in (Event.HOLD, Event.REFUSED):
            self.counters["holds"] += 1
            with contextlib.suppress(FlockctlError, TimeoutError):
                await self.link.hold()
        elif state is S.PASSIVE:
            self.counters["holds"] += 1
        elif state is S.KILLED and self.link.telemetry().armed:
            log.critical("agent %d: KILL by operator", self.id)
            with contextlib.suppress(FlockctlError, TimeoutError):
                await self.link.kill()
        elif state is S.READY:
            # OFFBOARD (re-)entered: the stream is ours again - unless the link's guard stopped
            # it while we were away (LINK_LOST): the Hold it commanded may still be on its way
            # (a lossy, delayed link: measured landing 1 s after the re-entry), and is ours.
            stale_now = getattr(self.link, "stale_events", 0)
            self._interrupted_at = self.clock.monotonic() if stale_now != self._stale_seen else -math.inf
            self._stale_seen = stale_now
        elif state is S.FLOCKING:
            self._stale_since = None
        elif state is S.LINK_LOST:
            self._lost_from, self._lost_since = before, self.clock.monotonic()
        elif state in (S.LANDING, S.RTL):
            self._next_try_m = -math.inf
        if state in (S.HOLD, S.PASSIVE, S.LINK_LOST, S.LANDING, S.RTL, S.ENTERING):
            self.prev_cmd = np.zeros(3)

    async def _tick(self, handler) -> Event | None:
        """One control tick of a ticked state: the handler, one flight-record row, pacing."""
        now = self.clock.monotonic()
        if now - self._last_tick_m > 0.8:  # this process stalled: the setpoint stream had a gap
            self._interrupted_at = now
        self._last_tick_m = now
        self._take_bus_events()
        self._row = {"wall": self.clock.time()}  # the row's wall_s: the tick's start
        event = await handler()
        self._write_record()
        self.counters["ticks"] += 1
        period = 1.0 / self.cfg.agent.control_rate_hz
        self._next_tick_m += period
        delay = self._next_tick_m - self.clock.monotonic()
        if delay < -period:  # overrun: do not try to catch up with a burst
            self.counters["overruns"] += 1
            self._next_tick_m = self.clock.monotonic()
            delay = 0.0
        # A transition runs the next state's tick at once (a prompt reaction), but never more
        # than a few in a row without the clock moving: two rules that disagree about one
        # reading would otherwise flap between two states forever at one instant.
        self._unpaced = self._unpaced + 1 if event is not None else 0
        if event is None or self._unpaced > _MAX_UNPACED_EVENTS:
            self._unpaced = 0
            await asyncio.sleep(max(delay, 0.0) if event is None else period)
        return event

    # ------------------------------------------------------------------ one-step states
    async def _on_connecting(self) -> Event:
        a = self.cfg.agent
        await self.link.connect(timeout_s=a.connect_timeout_s)
        tel = await self.link.wait_for(lambda t: own_position(self.cfg, t) is not None, a.connect_timeout_s)
        self._update_own()
        log.info("agent %d: link up (sysid %s), fix at %s", self.id, tel.system_id,
                 np.round(self.s.own_pos_m, 2))
        if a.set_px4_params:
            await self._check_px4_params()
        epoch = await self.bus.query_epoch(timeout_s=1.0)  # a running flock (late join / restart)?
        if epoch is not None and epoch != self.s.epoch:  # the bus's guard orders epochs
            self._set_epoch(epoch)
        if epoch is not None:  # and its running command (delivered as events: _on_command)
            cmd = await self.bus.query_command(timeout_s=1.0)
            if cmd is not None:
                log.info("agent %d: the flock's running command is %s (id %d)", self.id,
                         cmd.kind.name, cmd.command_id)
        # In the air or on the ground decides the way in (JOIN / JOIN_IN_AIR here, START /
        # START_IN_AIR in IDLE): wait (bounded) until the autopilot has said which (MAVSDK's
        # landed state arrives after the first position).
        with contextlib.suppress(TimeoutError):
            await self.link.wait_for(lambda t: t.landed_state is not LandedState.UNDEFINED, 3.0)
        if self.s.epoch is None:
            return Event.LINK_UP
        return Event.JOIN_IN_AIR if self._in_air() else Event.JOIN

    async def _on_idle(self) -> Event | None:
        cmd = self._take_command()
        if cmd is not None and cmd.kind is CommandKind.KILL:
            return Event.KILL
        if self.s.start_requested or self.s.epoch is not None:
            return Event.START_IN_AIR if self._in_air() else Event.START
        await self._wait_event(0.5)
        self._update_own()
        return None

    async def _on_arming(self) -> Event:
        try:  # PX4 refuses with TEMPORARILY_REJECTED while a pre-arm check fails
            await self._retry("arm", self.link.arm, lambda t: t.armed, rejected_tries=2)
        except CommandRejected as exc:
            self._why = "arm refused"
            log.error("agent %d: PX4 refused to arm (%s): staying on the ground, disarmed"
                      " (PX4's detailed reasons: its events, e.g. in QGC)", self.id, exc)
            return Event.REFUSED
        return Event.ARMED

    async def _on_takeoff(self) -> Event:
        a = self.cfg.agent
        tel = self.link.telemetry()
        home_alt = tel.home.alt_amsl_m if tel.home else self.cfg.swarm.datum_alt_m
        climb = a.altitude_m + self.cfg.swarm.datum_alt_m - home_alt
        try:
            await self._retry("takeoff", lambda: self.link.takeoff(max(climb, 1.0)),
                              lambda t: t.mode.name == "TAKEOFF" or t.rel_alt_m > 1.0,
                              before=lambda: self._rearm_if_needed())
        except CommandRejected as exc:
            self._why = "take-off refused"
            log.error("agent %d: PX4 refused the take-off (%s): disarming on the ground", self.id, exc)
            with contextlib.suppress(FlockctlError, TimeoutError):
                await self.link.disarm()
            return Event.REFUSED
        # Climbing ends in Hold at the target (PX4 clamps it to >= MIS_TAKEOFF_ALT).
        target = max(min(climb - 1.0, 0.8 * climb), 0.5)
        await self.link.wait_for(lambda t: t.rel_alt_m >= target, a.takeoff_timeout_s)
        return Event.CLIMBED

    async def _on_entering(self) -> Event:
        """Stream zero velocity, enter OFFBOARD, hover where the vehicle is (the hold point)."""
        pos, _ = self._update_own()
        self._hold_point = pos.copy() if pos is not None else np.zeros(3)
        self._hold_point[2] = self.cfg.agent.altitude_m
        await self._send(np.zeros(3))
        retries = self.cfg.agent.offboard_retries
        # PX4: TEMPORARILY_REJECTED (after its receiver's ACCEPTED: the link then says
        # NOT_CONFIRMED) without a live stream or a valid position estimate. The link keeps the
        # zero stream running through a refusal and the pause before the next request.
        try:
            await self._retry("offboard", self.link.start_offboard,
                              lambda t: t.mode.name == "OFFBOARD", tries=max(4, retries + 1),
                              rejected_tries=retries)
        except (CommandRejected, LinkError, TimeoutError) as exc:
            self._why = "OFFBOARD refused"
            log.error("agent %d: PX4 refused OFFBOARD (%s): holding, setpoint stream stopped;"
                      " waiting for RESUME / LAND / RTL", self.id, exc)
            return Event.REFUSED
        return Event.OFFBOARD

    # ------------------------------------------------------------------ ticked states
    def _in_flight_checks(self) -> Event | None:
        """READY and FLOCKING, first in every tick: link health, operator commands, the mode."""
        a = self.cfg.agent
        tel = self.link.telemetry()
        if (ev := self._vehicle_checks(tel)) is not None:
            return ev
        now = self.clock.monotonic()
        stale_now = getattr(self.link, "stale_events", 0)
        if stale_now != self._stale_seen:  # the link's own guard stopped our stream
            self._stale_seen, self._interrupted_at = stale_now, now
        if tel.mode.name != "OFFBOARD":
            ours = now - self._interrupted_at < 10.0
            if ours and tel.mode.name == "HOLD" and self.counters["auto_resumes"] < a.max_auto_resumes:
                # PX4 (or our link's guard) left OFFBOARD because *our* stream stopped: the
                # cause is gone, so fly on (the reference kept running, tethered).
                log.warning("agent %d: stream was interrupted; re-entering OFFBOARD", self.id)
                self.counters["auto_resumes"] += 1
                return Event.STREAM_GAP
            # Someone else (RC, another GCS, a PX4 failsafe) changed the mode: do not fight.
            log.warning("agent %d: vehicle left OFFBOARD (mode %s): passive until RESUME",
                        self.id, tel.mode.name)
            self._why = f"mode {tel.mode.name}"
            return Event.MODE_CHANGED
        return None

    def _command_event(self, cmd: Command) -> Event | None:
        """An operator command as an event (RESUME only means something where holding)."""
        k = cmd.kind
        self._why = "operator"
        if k is CommandKind.HOLD and self.state is not S.HOLD:
            return Event.HOLD
        if k is CommandKind.RESUME and self.state in (S.HOLD, S.PASSIVE):
            self.counters["auto_resumes"] = 0
            return Event.RESUME
        if k is CommandKind.LAND:
            return Event.LAND
        if k is CommandKind.RTL:
            return Event.RTL
        if k is CommandKind.KILL:
            return Event.KILL
        self._why = ""
        return None

    async def _on_ready(self) -> Event | None:
        """OFFBOARD hover at the hold point until the epoch's t0; p(0) announced meanwhile."""
        if (ev := self._in_flight_checks()) is not None:
            return ev
        a = self.cfg.agent
        pos, fix_age = self._update_own()
        ep = self.s.epoch
        if ep is not None and pos is not None and self._p0_epoch != ep.epoch_id:
            self._announce_p0(pos)
        if ep is not None and pos is not None and self.clock.time() >= ep.t0_unix_s:
            return Event.T0
        cmd_v = np.zeros(3)
        if pos is not None:
            cmd_v = a.hover_gain_s * (self._hold_point - pos)
            cmd_v[2] = a.altitude_gain_s * (a.altitude_m - pos[2])
        nbrs = self._nbr_arrays()
        return await self._guard_and_send(cmd_v, pos, fix_age, nbrs, flocking=False)

    async def _on_flocking(self) -> Event | None:
        if (ev := self._in_flight_checks()) is not None:
            return ev
        a = self.cfg.agent
        pos, fix_age = self._update_own()
        ep = self.s.epoch
        assert ep is not None
        if self._p0_epoch != ep.epoch_id and pos is not None:
            self._announce_p0(pos)
        if self._law_epoch not in (None, ep.epoch_id) and self.clock.time() < ep.t0_unix_s:
            # A new epoch while flocking: hover where we are until its t0, then the law restarts
            # from rest at that t0 (its model clock never runs backwards nor stands still).
            if self._hover_epoch != ep.epoch_id and pos is not None:
                self._hover_epoch = ep.epoch_id
                self._hold_point = pos.copy()
                self._hold_point[2] = a.altitude_m
            cmd_v = np.zeros(3)
            if pos is not None and self._hover_epoch == ep.epoch_id:
                cmd_v = a.hover_gain_s * (self._hold_point - pos)
                cmd_v[2] = a.altitude_gain_s * (a.altitude_m - pos[2])
            nbrs = self._nbr_arrays()
            return await self._guard_and_send(cmd_v, pos, fix_age, nbrs, flocking=True)
        if self._law_epoch != ep.epoch_id:  # first tick of this epoch: the law from rest
            self._fetch_pos0_soon()
            if pos is not None:
                self._start_flocking(pos)
                self._law_epoch = ep.epoch_id
        nbrs = self._nbr_arrays()
        if pos is None or self._law_epoch != ep.epoch_id:
            return await self._guard_and_send(np.zeros(3), pos, fix_age, nbrs, flocking=True)
        t_model = self.clock.time() - ep.t0_unix_s
        transit = self._join_transit(pos, nbrs)
        # The law flocks with the neighbours whose positions it can use (docs/agent.md,
        # "Separation on aged positions"); the guard below keeps away from all of them.
        out = self.law.step(pos[: self.dim], self.pos0, nbrs.usable(), t_model, 1.0 / a.control_rate_hz,
                            self.s.migrate_m_s[: self.dim], t0_swarm_s=ep.t0_unix_s,
                            steering=self.steering, center0_m=self._center0(),
                            transit_m_s=transit if transit.any() else None)
        self.s.ref_pos_m = out.ref_pos_m
        self._row.update(acc=out.accel_m_s2, n_in=out.n_neighbors, flags=list(out.flags))
        cmd_v = np.zeros(3)
        cmd_v[: self.dim] = out.vel_cmd_m_s
        if self.dim == 2:
            cmd_v[2] = a.altitude_gain_s * (a.altitude_m - pos[2])
        # All neighbours gone for a while (bus lost, everyone else down): hold.
        now = self.clock.monotonic()
        if len(nbrs.ids):
            self._had_neighbours, self._stale_since = True, None
        elif self._had_neighbours:
            self._stale_since = self._stale_since if self._stale_since is not None else now
            if now - self._stale_since > a.stale_neighbors_hold_s:
                self._why = f"no neighbour for {a.stale_neighbors_hold_s:.1f} s"
                log.warning("agent %d: no neighbour for %.1f s: holding", self.id, a.stale_neighbors_hold_s)
                return Event.HOLD
        # Half the flock silent at once (a partition, most likely): brake where we are (orphans.py)
        if (loss := self.orphans.flock_loss(now)) is not None:
            if self._brake_point is None:
                self._brake_point = pos.copy()
                self._brake_point[2] = a.altitude_m
                self.counters["flock_loss_brakes"] += 1
                log.warning("agent %d: flock loss: %d of %d flying members silent at once (%s): braking",
                            self.id, len(loss.lost), len(loss.lost) + loss.n_live,
                            ", ".join(map(str, loss.lost)))
            if now - loss.since_s > a.flock_loss_hold_s:
                self._why = f"flock loss for {a.flock_loss_hold_s:.1f} s (members {', '.join(map(str, loss.lost))} silent)"
                log.warning("agent %d: %s: holding", self.id, self._why)
                return Event.HOLD
            cmd_v = a.hover_gain_s * (self._brake_point - pos)
            cmd_v[2] = a.altitude_gain_s * (a.altitude_m - pos[2])
            self._row.setdefault("flags", []).append("flock_loss")
        elif self._brake_point is not None:
            self._brake_point = None
            log.warning("agent %d: flock loss over: flocking again", self.id)
        ev = await self._guard_and_send(cmd_v, pos, fix_age, nbrs, flocking=True)
        if ev is None and self.state is S.FLOCKING:
            self._publish()  # right after the tick, stamped with the reference's model time
        return ev

    def _nbr_arrays(self):
        """The neighbour table's arrays now, with each position's age on the swarm clock."""
        return self.table.arrays(self.clock.monotonic(), now_wall_s=self.clock.time())

    def _center0(self) -> np.ndarray | None:
        """``Steering.center0`` of the table's p(0)s, computed again only when they change."""
        if self.table.pos0_version != self._center0_version:
            self._center0_version = self.table.pos0_version
            self._center0_m = Steering.center0(self.table.pos0)
        return self._center0_m

    def _join_transit(self, pos: np.ndarray, nbrs) -> np.ndarray:
        """A late joiner far from the flock flies to its nearest member until it meets it (then
        never again): outside the model, added to the migration (pairref.join_transit)."""
        if not self._p0_late or self._joined or self.cfg.agent.join_speed_m_s <= 0:
            return np.zeros(self.dim)
        v = join_transit(pos[: self.dim], nbrs.pos_m, self.cfg.model_params.radius_m,
                         self.cfg.agent.join_speed_m_s)
        if len(nbrs.ids) and not v.any():
            self._joined = True
            log.info("agent %d: joined the flock (a member within reach)", self.id)
        return v

    async def _guard_and_send(self, cmd_v: np.ndarray, pos, fix_age: float, nbrs, *,
                              flocking: bool) -> Event | None:
        """The safety layer (pure) on the law's command, neighbours and orphans; send or fail safe."""
        a = self.cfg.agent
        own = pos if pos is not None else np.full(3, np.nan)
        obst = self.orphans.obstacles(self.clock.monotonic(), self.cfg.safety.guard_distance_m)
        verdict = safety.check(cmd_v, own, self.prev_cmd, nbrs.pos3_m, 1.0 / a.control_rate_hz,
                               self.cfg.safety, fix_age_s=fix_age, fix_timeout_s=a.fix_timeout_s,
                               fix_lost_hold_s=a.fix_lost_hold_s, check_altitude=flocking,
                               obstacle_pos_enu_m=obst.pos_m, obstacle_radius_m=obst.radius_m,
                               nbr_age_s=nbrs.pos_age_s, nbr_vel_enu_m_s=nbrs.vel_m_s,
                               hold_enu_m=self._stop_point, hold_gain_s=a.hover_gain_s)
        # the point a guard's stop holds, from its first tick until the guard lets go
        if not verdict.stopped:
            self._stop_point = None
        elif self._stop_point is None and pos is not None:
            self._stop_point = pos.copy()
        self._row.setdefault("flags", []).extend(verdict.reasons)
        self._row.update(action=verdict.action.value, nbrs=nbrs, n_orphans=len(obst))
        if verdict.guard_active:
            self.counters["guard"] += 1
        if verdict.breach:
            self.counters["breach"] += 1
        if verdict.action in (safety.Action.CONTINUE, safety.Action.BRAKE):
            await self._send(verdict.vel_enu_m_s)
            self.prev_cmd = verdict.vel_enu_m_s
            return None
        self._why = "; ".join(verdict.reasons)
        tel = self.link.telemetry()
        if verdict.action is safety.Action.HOLD and tel.heartbeat_age_s > 2.0:  # 2 beats missed
            # No fix because the whole autopilot link is silent: that is a lost link (passive,
            # rejoins when it is back), not a reason to hold (which would stay passive).
            log.error("agent %d: autopilot link silent for %.1f s (%s)", self.id,
                      tel.heartbeat_age_s, self._why)
            return Event.LINK_LOST
        log.warning("agent %d: safety %s: %s", self.id, verdict.action.value, self._why)
        return {safety.Action.HOLD: Event.HOLD, safety.Action.LAND: Event.LAND,
                safety.Action.RTL: Event.RTL}[verdict.action]

    async def _on_holding(self) -> Event | None:
        """HOLD (we commanded PX4 Hold) and PASSIVE (someone else's mode): the vehicle is not ours
        to fly; no setpoint, no automatic re-entry. Only RESUME / LAND / RTL / KILL leave it."""
        tel = self.link.telemetry()
        self._update_own()
        self._row.update(action="passive" if self.state is S.PASSIVE else "hold")
        return self._vehicle_checks(tel)

    def _vehicle_checks(self, tel) -> Event | None:
        """Every tick with the vehicle in the air and ours or held: the link's health, an
        operator command, the vehicle disarmed by someone else (in that order)."""
        a = self.cfg.agent
        if tel.heartbeat_age_s > a.link_timeout_s:
            self._why = f"no HEARTBEAT for {tel.heartbeat_age_s:.1f} s"
            log.error("agent %d: autopilot link lost (%.1f s)", self.id, tel.heartbeat_age_s)
            return Event.LINK_LOST
        cmd = self._take_command()
        if cmd is not None and (ev := self._command_event(cmd)) is not None:
            return ev
        if not tel.armed:
            self._why = f"mode {tel.mode.name}"
            log.error("agent %d: vehicle disarmed in flight phase (mode %s)", self.id, tel.mode.name)
            return Event.DISARMED
        return None

    async def _on_link_lost(self) -> Event | None:
        """Passive (PX4's offboard-loss failsafe holds the vehicle); commands wait for the link."""
        a = self.cfg.agent
        tel = self.link.telemetry()
        self._row.update(action="link_lost")
        now = self.clock.monotonic()
        # Back: a HEARTBEAT within 2 s (two 1 Hz beats) and a fresh fix (the loss may have been
        # declared on a silent link before link_timeout_s, by the fix).
        # (younger than link_timeout_s too: a link declared lost at 1.5 s must hear a new beat,
        # not be "back" at 1.7 s and lost again at the next tick)
        if tel.heartbeat_age_s < min(2.0, a.link_timeout_s) and self._fix_age_s() <= a.fix_timeout_s:
            log.warning("agent %d: autopilot link back after %.1f s", self.id, now - self._lost_since)
            self._update_own()
            if self._lost_from is S.HOLD:
                return Event.LINK_BACK_HOLD
            holding_for_us = tel.armed and tel.mode.name in ("HOLD", "OFFBOARD")
            if (self._lost_from in (S.READY, S.FLOCKING) and holding_for_us
                    and self.counters["auto_resumes"] < a.max_auto_resumes):
                self.counters["auto_resumes"] += 1
                return Event.LINK_BACK_RESUME
            self._why = f"mode {tel.mode.name}"
            return Event.LINK_BACK_PASSIVE
        if now - self._lost_since > a.link_lost_exit_s:
            return Event.GIVE_UP
        return None

    async def _on_landing(self) -> Event | None:
        """LAND / RTL until the vehicle shows it, then until touchdown and disarm.

        A command whose ACK is lost (a lossy link, a saturated companion computer) is sent
        again every 3 s while the vehicle is not in the mode yet; the agent keeps publishing, a
        KILL still applies, and it gives up only if the link stays lost for ``link_lost_exit_s``."""
        a = self.cfg.agent
        rtl = self.state is S.RTL
        mode = "RTL" if rtl else "LAND"
        tel = self.link.telemetry()
        self._update_own()
        self._row.update(action=mode.lower())
        if not tel.armed and not tel.in_air:
            return Event.LANDED
        if tel.heartbeat_age_s > a.link_lost_exit_s:
            return Event.GIVE_UP
        cmd = self._take_command()
        if cmd is not None and cmd.kind is CommandKind.KILL:
            self._why = "operator"
            return Event.KILL
        in_mode = tel.mode.name == mode or (rtl and tel.mode.name == "LAND")
        if not in_mode and tel.armed and self.clock.monotonic() >= self._next_try_m:
            self._next_try_m = self.clock.monotonic() + 3.0
            try:
                await (self.link.return_to_launch() if rtl else self.link.land())
            except CommandRejected as exc:
                log.error("agent %d: %s rejected: %s", self.id, mode, exc)
            except (LinkError, TimeoutError) as exc:
                log.warning("agent %d: %s not confirmed (%s); retrying", self.id, mode, exc)
        return None

    # ------------------------------------------------------------------ helpers of the states
    def _in_air(self) -> bool:
        """The autopilot's landed state says flying (not "armed": a MAVSDK link may not have
        read the armed flag of a vehicle that was armed before it connected)."""
        return bool(self.link.telemetry().in_air)

    def _take_command(self) -> Command | None:
        cmd, self.s.command = self.s.command, None
        return cmd

    def _write_record(self) -> None:
        """One flight-record row per tick, in every ticked state (hold and landing included)."""
        r = self._row
        nbrs = r.get("nbrs")
        if nbrs is None:
            nbrs = self._nbr_arrays()
        pos = self.s.own_pos_m if self.s.own_pos_m is not None else np.full(3, np.nan)
        now_wall = r.get("wall", self.clock.time())
        acc = r.get("acc", np.zeros(2))
        ref = self.s.ref_pos_m
        self.recorder.write(
            wall_s=now_wall, t_model_s=self._t_model(), state=self.s.lifecycle.name,
            pos_e=pos[0], pos_n=pos[1], pos_u=pos[2],
            ref_e=(ref[0] if ref is not None else math.nan), ref_n=(ref[1] if ref is not None else math.nan),
            n_neighbors=r.get("n_in", 0), n_known=len(nbrs.ids),
            nbr_age_max_s=float(nbrs.age_s.max()) if len(nbrs.ids) else math.nan,
            nbr_delay_s=(float(np.add.reduce(now_wall - nbrs.ref_t_s) / len(nbrs.ids))  # = np.mean
                         if len(nbrs.ids) else math.nan),
            acc_e=acc[0], acc_n=acc[1], cmd_e=self.prev_cmd[0], cmd_n=self.prev_cmd[1],
            cmd_u=self.prev_cmd[2], action=r.get("action", ""), flags="|".join(r.get("flags", ())),
            n_orphans=r.get("n_orphans", 0),
        )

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
        self.table.set_pos0(self.id, self.pos0)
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

    def _fetch_pos0_soon(self) -> None:
        """Ask the flock for the p(0)s this agent missed (announced before it listened), in the
        background. The query waits for every member's answer, up to 1 s, and the control loop
        must not: a second without setpoints is an offboard loss (measured: a SITL swarm of 50,
        every agent's first tick awaiting it, every vehicle went to Hold at t0). Until the
        answers arrive the law goes without the p(0)s it lacks, as with an announcement lost.
        Nothing is asked when every live member's p(0) is known (the start of a flock: each
        announced its own before t0), so a swarm of N does not make N x N answers at t0."""
        members = self.bus.members()
        if members and members <= self.table.pos0.keys():
            return
        if self._pos0_query is None or self._pos0_query.done():
            self._pos0_query = asyncio.get_running_loop().create_task(
                self._fetch_pos0(), name=f"agent{self.id}-pos0")

    async def _fetch_pos0(self) -> None:
        if self.s.epoch is None:
            return
        try:
            got = await self.bus.query_initial(timeout_s=1.0, epoch_id=self.s.epoch.epoch_id)
        except (FlockctlError, TimeoutError):
            return
        except Exception as exc:  # noqa: BLE001 - a background task: logged, never unobserved
            log.error("agent %d: p(0) query failed: %r", self.id, exc)
            return
        for init in got.values():  # a new epoch meanwhile: the table refuses the old one's
            self.table.update_initial(init)

