"""The agent's lifecycle as an explicit state machine. Pure: no I/O, no clock.

The runner (``runner.py``) has one handler per :class:`State`; a handler does the state's work
and returns the :class:`Event` that ends it (or ``None``: stay). :data:`TRANSITIONS` is the one
place that says where each event leads; :func:`next_state` applies it and refuses anything else.
:func:`published` maps a state to the :class:`~flockctl.transport.Lifecycle` the agent publishes
(what neighbours and the ground station see). docs/agent.md draws the same table.

    CONNECTING --LINK_UP--> IDLE --START--> ARMING --ARMED--> TAKEOFF --CLIMBED--> ENTERING
    CONNECTING --JOIN--> ARMING (a running flock, vehicle on the ground)
    CONNECTING --JOIN_IN_AIR / IDLE --START_IN_AIR--> ENTERING (vehicle already flying)
    ENTERING --OFFBOARD--> READY --T0--> FLOCKING          (ENTERING: pre-stream, enter OFFBOARD)
    READY / FLOCKING --HOLD--> HOLD --RESUME--> ENTERING    (operator or failsafe Hold: passive)
    READY / FLOCKING --MODE_CHANGED--> PASSIVE --RESUME--> ENTERING   (RC, QGC, PX4 failsafe)
    READY / FLOCKING --STREAM_GAP--> ENTERING              (our own stream stopped: re-enter)
    flying --LINK_LOST--> LINK_LOST --LINK_BACK_*--> ENTERING | HOLD | PASSIVE, --GIVE_UP--> LOST
    flying --LAND--> LANDING, --RTL--> RTL; LANDING / RTL --LANDED--> LANDED
    --KILL--> KILLED; --REFUSED / DISARMED--> FAULT

Terminal states: LANDED, KILLED, LOST, FAULT (the runner's ``EXIT_CODES`` gives each its exit
code). :func:`mermaid` draws the table.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from types import MappingProxyType

from flockctl.transport import Lifecycle


class State(enum.Enum):
    CONNECTING = "connecting"  # link, heartbeat, 3D fix, PX4 parameters, running flock?
    IDLE = "idle"  # on the ground, waiting for START (or an epoch)
    ARMING = "arming"
    TAKEOFF = "takeoff"  # NAV_TAKEOFF, climbing to the swarm altitude
    ENTERING = "entering"  # pre-stream zero velocity, enter OFFBOARD (take-off, resume, take-over)
    READY = "ready"  # OFFBOARD, position-held hover until the epoch's t0
    FLOCKING = "flocking"
    HOLD = "hold"  # PX4 Hold on our command (operator, failsafe, OFFBOARD refused): passive
    PASSIVE = "passive"  # someone else changed the mode (RC, GCS, PX4 failsafe): passive
    LINK_LOST = "link_lost"  # no HEARTBEAT: PX4's offboard-loss failsafe holds the vehicle
    LANDING = "landing"
    RTL = "rtl"
    LANDED = "landed"  # terminal
    KILLED = "killed"  # terminal
    LOST = "lost"  # terminal: the autopilot link stayed lost
    FAULT = "fault"  # terminal: refused arm / take-off, disarmed in flight


class Event(enum.Enum):
    LINK_UP = "link up, no running flock"
    JOIN = "a flock is running, vehicle on the ground"
    JOIN_IN_AIR = "a flock is running, vehicle in the air"
    START = "START (or an epoch) received"
    START_IN_AIR = "START received, vehicle already in the air"
    ARMED = "armed"
    CLIMBED = "climbed to altitude"
    OFFBOARD = "in OFFBOARD"
    T0 = "the epoch's t0 has come"
    HOLD = "hold (operator, failsafe or OFFBOARD refused)"
    RESUME = "RESUME"
    MODE_CHANGED = "the vehicle left OFFBOARD on someone else's command"
    STREAM_GAP = "our setpoint stream stopped (stall, link guard): re-enter OFFBOARD"
    LINK_LOST = "autopilot link lost"
    LINK_BACK_RESUME = "link back, vehicle holding for us: re-enter OFFBOARD"
    LINK_BACK_HOLD = "link back, we were holding"
    LINK_BACK_PASSIVE = "link back, vehicle in someone else's mode"
    GIVE_UP = "link lost for link_lost_exit_s"
    LAND = "land (operator or failsafe)"
    RTL = "return to launch (operator or failsafe)"
    LANDED = "landed and disarmed"
    KILL = "KILL"
    REFUSED = "PX4 refused"
    DISARMED = "disarmed in the air phase"


S, E = State, Event

#: Where each event leads, per state. The only transition table; handlers never set a state.
TRANSITIONS: Mapping[State, Mapping[Event, State]] = MappingProxyType({
    S.CONNECTING: {E.LINK_UP: S.IDLE, E.JOIN: S.ARMING, E.JOIN_IN_AIR: S.ENTERING},
    S.IDLE: {E.START: S.ARMING, E.START_IN_AIR: S.ENTERING, E.KILL: S.KILLED},
    S.ARMING: {E.ARMED: S.TAKEOFF, E.REFUSED: S.FAULT},
    S.TAKEOFF: {E.CLIMBED: S.ENTERING, E.REFUSED: S.FAULT},
    S.ENTERING: {E.OFFBOARD: S.READY, E.REFUSED: S.HOLD},
    S.READY: {E.T0: S.FLOCKING, E.HOLD: S.HOLD, E.MODE_CHANGED: S.PASSIVE, E.STREAM_GAP: S.ENTERING,
              E.LINK_LOST: S.LINK_LOST, E.LAND: S.LANDING, E.RTL: S.RTL, E.KILL: S.KILLED,
              E.DISARMED: S.FAULT},
    S.FLOCKING: {E.HOLD: S.HOLD, E.MODE_CHANGED: S.PASSIVE, E.STREAM_GAP: S.ENTERING,
                 E.LINK_LOST: S.LINK_LOST, E.LAND: S.LANDING, E.RTL: S.RTL, E.KILL: S.KILLED,
                 E.DISARMED: S.FAULT},
    S.HOLD: {E.RESUME: S.ENTERING, E.LINK_LOST: S.LINK_LOST, E.LAND: S.LANDING, E.RTL: S.RTL,
             E.KILL: S.KILLED, E.DISARMED: S.FAULT},
    S.PASSIVE: {E.RESUME: S.ENTERING, E.LINK_LOST: S.LINK_LOST, E.LAND: S.LANDING, E.RTL: S.RTL,
                E.KILL: S.KILLED, E.DISARMED: S.FAULT},
    S.LINK_LOST: {E.LINK_BACK_RESUME: S.ENTERING, E.LINK_BACK_HOLD: S.HOLD,
                  E.LINK_BACK_PASSIVE: S.PASSIVE, E.GIVE_UP: S.LOST},
    S.LANDING: {E.LANDED: S.LANDED, E.KILL: S.KILLED, E.GIVE_UP: S.LOST},
    S.RTL: {E.LANDED: S.LANDED, E.KILL: S.KILLED, E.GIVE_UP: S.LOST},
    S.LANDED: {},
    S.KILLED: {},
    S.LOST: {},
    S.FAULT: {},
})

TERMINAL = frozenset(s for s, out in TRANSITIONS.items() if not out)

#: States whose handler runs once per control tick (the runner paces them and writes one flight
#: record row per tick); the others run one long step (a command and its confirmation).
TICKED = frozenset({S.READY, S.FLOCKING, S.HOLD, S.PASSIVE, S.LINK_LOST, S.LANDING, S.RTL})

#: The vehicle is in the air under this agent's watch (the setpoint stream may run).
AIRBORNE = frozenset({S.ENTERING, S.READY, S.FLOCKING, S.HOLD, S.PASSIVE, S.LINK_LOST})

_PUBLISHED = {
    S.CONNECTING: Lifecycle.IDLE, S.IDLE: Lifecycle.IDLE, S.ARMING: Lifecycle.ARMING,
    S.TAKEOFF: Lifecycle.TAKEOFF, S.READY: Lifecycle.READY, S.FLOCKING: Lifecycle.FLOCKING,
    S.HOLD: Lifecycle.HOLD, S.PASSIVE: Lifecycle.HOLD,
    # FAULT: neighbours drop us from the flocking law (our position is no longer known) and keep
    # us as an obstacle at the last known position (orphans.py).
    S.LINK_LOST: Lifecycle.FAULT,
    S.LANDING: Lifecycle.LANDING, S.RTL: Lifecycle.RTL, S.LANDED: Lifecycle.LANDED,
    S.KILLED: Lifecycle.FAULT, S.LOST: Lifecycle.FAULT, S.FAULT: Lifecycle.FAULT,
}


def published(state: State, before: Lifecycle) -> Lifecycle:
    """The lifecycle published in ``state``; ``before``: the one published until now.

    ENTERING keeps a holding vehicle's HOLD (a resume) and is TAKEOFF otherwise (after the
    climb, or taking over a vehicle in the air)."""
    if state is S.ENTERING:
        return Lifecycle.HOLD if before in (Lifecycle.HOLD, Lifecycle.FAULT) else Lifecycle.TAKEOFF
    return _PUBLISHED[state]


def next_state(state: State, event: Event) -> State:
    """The state ``event`` leads to from ``state``; ``ValueError`` if the table has no such edge."""
    try:
        return TRANSITIONS[state][event]
    except KeyError:
        raise ValueError(f"no transition from {state.name} on {event.name}") from None


def mermaid() -> str:
    """The table as a Mermaid state diagram (docs/agent.md carries this text; a test checks it)."""
    lines = ["stateDiagram-v2", "    [*] --> CONNECTING"]
    for s, e, t in edges():
        lines.append(f"    {s.name} --> {t.name}: {e.name}")
    lines += [f"    {s.name} --> [*]" for s in State if s in TERMINAL]
    return "\n".join(lines)


def edges() -> list[tuple[State, Event, State]]:
    """Every transition of the table, as (from, event, to)."""
    return [(s, e, t) for s, out in TRANSITIONS.items() for e, t in out.items()]
