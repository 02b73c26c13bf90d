"""The ground station's picture of the swarm: agents, vehicles, metrics, alerts, commands.

``Monitor`` is the core shared by ``flockctl gcs serve``, ``flockctl swarm --monitor`` and
``flockctl replay --serve``: it is fed bus events (``on_event``), vehicle telemetry
(``on_vehicle``) and ticks (``tick``), always with the time as an argument (UNIX seconds), and
answers ``snapshot()`` - the JSON of ``GET /api/state``. It does no I/O and reads no clock, so
the tests drive it with simulated time and a replay drives it with recorded time.

What it derives (nothing here is exchanged between agents):
- each agent's velocity, heading and speed from its successive published positions (over about
  ``VEL_WINDOW_S``, on the publisher's time stamps);
- stale (no state for ``stale_s``, or its liveliness token vanished) and then left (no state
  for ``expiry_s``, the agents' own neighbour expiry);
- the flock's metrics (gamma, minimum separation, velocity dispersion, neighbourhood size) over
  the fresh airborne agents, with the model's interaction radius, as ``flockctl sim`` does;
- alerts that stay until acknowledged; command records with each target's acknowledgement, read
  from its published lifecycle (the agents publish no explicit acknowledgement);
- each vehicle's status from its own MAVLink telemetry and its agent (``vehicle_status``): a
  vehicle whose agent was heard and then left, while its autopilot's heartbeat goes on armed or
  in the air, is **lost** (PX4 holds it there until its battery ends); the operator's Land / RTL
  to it (``VehicleCommandRecord``) and PX4's COMMAND_ACK.
"""

from __future__ import annotations

import collections
import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flockctl.model import flock_metrics
from flockctl.transport import (
    AgentState,
    Command,
    CommandAck,
    CommandKind,
    InitialPosition,
    Lifecycle,
    MemberJoined,
    MemberLeft,
    StartEpoch,
)

__all__ = ["Monitor", "MonitorParams", "ACK_STATES", "AIRBORNE", "TIMELINE_KINDS", "VehicleCommandRecord",
           "command_text", "vehicle_status", "MAV_RESULT_NAMES", "VEHICLE_COMMANDS"]

#: Velocity is estimated over the positions of about this long (publisher's clock).
VEL_WINDOW_S = 0.6
#: Metric history kept (for ``/api/state?history=1`` and a late page).
HISTORY_S = 180.0
#: A command's acknowledgement not seen within this long is reported as "no ack".
ACK_TIMEOUT_S = 15.0

#: Lifecycle states in which an agent's vehicle is in the air and counts in the metrics.
AIRBORNE = frozenset({Lifecycle.TAKEOFF, Lifecycle.READY, Lifecycle.FLOCKING, Lifecycle.HOLD,
                      Lifecycle.LANDING, Lifecycle.RTL})
#: A target has acknowledged a command when it publishes one of these states.
ACK_STATES: dict[CommandKind, frozenset[Lifecycle]] = {
    CommandKind.START: frozenset({Lifecycle.ARMING, Lifecycle.TAKEOFF, Lifecycle.READY,
                                  Lifecycle.FLOCKING}),
    CommandKind.HOLD: frozenset({Lifecycle.HOLD}),
    CommandKind.RESUME: frozenset({Lifecycle.FLOCKING, Lifecycle.READY}),
    CommandKind.LAND: frozenset({Lifecycle.LANDING, Lifecycle.LANDED}),
    CommandKind.RTL: frozenset({Lifecycle.RTL, Lifecycle.LANDED}),
    CommandKind.KILL: frozenset({Lifecycle.FAULT}),
    CommandKind.MIGRATE: frozenset(),  # not observable in a lifecycle: "sent"
}
for _k in CommandKind:  # kinds without a lifecycle of their own (goto, ...): "sent"
    ACK_STATES.setdefault(_k, frozenset())
_FAILSAFE = frozenset({Lifecycle.HOLD, Lifecycle.LANDING, Lifecycle.RTL, Lifecycle.FAULT})

#: The operator's commands to one vehicle over its own MAVLink link: kind -> MAV_CMD.
VEHICLE_COMMANDS = {"land": 21, "rtl": 20}  # MAV_CMD_NAV_LAND, MAV_CMD_NAV_RETURN_TO_LAUNCH
MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                    4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}


def vehicle_status(*, agent_heard: bool, agent_left: bool, heartbeat_age_s: float | None,
                   armed: bool, in_air: bool | None, timeout_s: float) -> str:
    """One vehicle's status at the ground station (pure). Returns one of:

    - ``"silent"``: no autopilot heartbeat for ``timeout_s`` (or never): nothing to say or command;
    - ``"no agent"``: its agent was never heard by this station (never started, or this station
      came later): not a member, whatever the vehicle does;
    - ``"agent"``: its agent is still in the swarm (not left);
    - ``"lost"``: its agent was heard, then left (silent for the agents' own neighbour expiry),
      and the vehicle is armed or in the air: nobody flies it but PX4's failsafe (Hold);
    - ``"down"``: its agent left and the vehicle is disarmed on the ground (landed and exited).

    ``in_air`` None: no EXTENDED_SYS_STATE heard (armed alone decides).
    """
    if heartbeat_age_s is None or heartbeat_age_s > timeout_s:
        return "silent"
    if not agent_heard:
        return "no agent"
    if not agent_left:
        return "agent"
    return "lost" if (armed or bool(in_air)) else "down"


@dataclass(frozen=True)
class MonitorParams:
    """What the monitor judges by (from the swarm config; see ``from_config``)."""

    radius_m: float = 8.4
    guard_distance_m: float = 1.2
    geofence_radius_m: float = 300.0
    stale_s: float = 0.5
    expiry_s: float = 1.5
    trail_s: float = 20.0
    datum: tuple[float, float, float] = (0.0, 0.0, 0.0)
    swarm: str = "flock"
    #: MAVLink system id of agent i's vehicle is i + sysid_offset (PX4 multi-vehicle convention)
    sysid_offset: int = 1
    #: a vehicle whose autopilot heartbeat (1 Hz on PX4's GCS link) is older than this is silent
    vehicle_timeout_s: float = 3.0
    #: a vehicle whose autopilot reports this much charge or less raises a "battery" alert
    #: (percent; PX4's own low-battery warning, BAT_LOW_THR, is at 15 %)
    low_battery_pct: float = 25.0

    @classmethod
    def from_config(cls, cfg: Any) -> "MonitorParams":
        """From an AgentConfig: the model's radius, the safety layer's distances, the datum."""
        sw = cfg.swarm
        return cls(
            radius_m=float(cfg.model_params.radius_m),
            guard_distance_m=float(cfg.safety.guard_distance_m),
            geofence_radius_m=float(cfg.safety.geofence_radius_m),
            stale_s=max(0.5, 10.0 / cfg.agent.publish_rate_hz),
            expiry_s=float(cfg.agent.neighbor_timeout_s),
            datum=(sw.datum_lat_deg, sw.datum_lon_deg, sw.datum_alt_m),
            swarm=sw.name,
        )


@dataclass
class _Agent:
    id: int
    lifecycle: Lifecycle = Lifecycle.IDLE
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # ENU, m (floats: one state costs no numpy)
    ref: tuple[float, ...] | None = None
    t_s: float = math.nan
    seq: int = 0
    rx_s: float = math.nan
    member: bool = False
    member_seen: bool = False  # a liveliness token was seen once (so its loss means something)
    left_s: float | None = None  # time it was judged gone
    hist: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64))
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)  # estimated, ENU, m/s
    since_s: float = math.nan  # when it entered its lifecycle state
    states: int = 0

    @property
    def left(self) -> bool:
        return self.left_s is not None


@dataclass
class _Alert:
    id: int
    kind: str
    text: str
    t_s: float
    agent: int | None = None
    active: bool = True
    acked: bool = False
    count: int = 1

    def as_dict(self) -> dict:
        return {"id": self.id, "kind": self.kind, "text": self.text, "t_unix_s": self.t_s,
                "agent": self.agent, "active": self.active, "acked": self.acked, "count": self.count}


@dataclass
class CommandRecord:
    """One operator command: its id, the wire commands it went out as, each target's ack."""

    id: str
    kind: CommandKind
    targets: list[int] | None  # None = all
    velocity: tuple[float, float] | None
    issued_s: float
    wire: list[Command]
    acks: dict[int, dict] = field(default_factory=dict)
    goal: tuple[float, float] | None = None  # a goto's (east, north), m

    def as_dict(self) -> dict:
        return {"id": self.id, "kind": self.kind.name.lower(), "targets": self.targets,
                "velocity": list(self.velocity) if self.velocity else None,
                "goal": list(self.goal) if self.goal else None,
                "issued_unix_s": self.issued_s, "wire_ids": [c.command_id for c in self.wire],
                "acks": {str(k): v for k, v in sorted(self.acks.items())}}


#: the timeline's marks kept (the oldest go first) and those in each ``GET /api/state``
TIMELINE_MAX = 5000
TIMELINE_IN_STATE = 40
#: what a mark is: an operator command, an agent's lifecycle change, an alert, an event of the run
#: (a fault script's fault, a kill, a join: ``flockctl swarm``'s notes)
TIMELINE_KINDS = ("command", "lifecycle", "alert", "run")


def command_text(kind: CommandKind, targets: list[int] | None, velocity: Any, goal: Any) -> str:
    """A command as the timeline and the recording's log say it: ``GOTO [30.0, 20.0] -> all``."""
    name = kind.name
    if kind is CommandKind.MIGRATE and velocity is not None and not any(velocity):
        name = "STATION"
    arg = f" {[round(float(x), 2) for x in goal]}" if goal else (
        f" {[round(float(x), 2) for x in velocity]}" if velocity and name != "STATION" else "")
    return f"{name}{arg} -> {'all' if targets is None else 'agents ' + ','.join(map(str, targets))}"


@dataclass
class VehicleCommandRecord:
    """One operator command to one vehicle over MAVLink (COMMAND_LONG) and PX4's answer.

    ``state``: "pending" (sent, no answer yet), "in progress" (IN_PROGRESS heard), the final
    MAV_RESULT's name ("ACCEPTED", "DENIED", ...), "no ack" (none after every attempt) or
    "not sent" (the vehicle was never heard on the MAVLink port)."""

    id: str
    kind: str  # "land" | "rtl"
    sysid: int
    agent: int | None
    command: int  # MAV_CMD
    issued_s: float
    state: str = "pending"
    result: int | None = None
    latency_s: float | None = None
    attempts: int = 1

    def as_dict(self) -> dict:
        return {"id": self.id, "kind": self.kind, "sysid": self.sysid, "agent": self.agent,
                "command": self.command, "issued_unix_s": self.issued_s, "state": self.state,
                "result": self.result, "latency_s": self.latency_s, "attempts": self.attempts}


class Monitor:
    """The ground station's state. Single-threaded: call it from one event loop."""

    def __init__(self, params: MonitorParams | None = None):
        self.p = params or MonitorParams()
        self.agents: dict[int, _Agent] = {}
        self.vehicles: dict[int, dict] = {}
        self.epoch: StartEpoch | None = None
        self.initials: dict[int, tuple[float, ...]] = {}
        self.metrics: dict[str, float] = {}
        self.history: collections.deque = collections.deque()
        self.alerts: list[_Alert] = []
        self._active: dict[tuple[str, int | None], _Alert] = {}
        self._alert_ids = itertools.count(1)
        self.commands: dict[str, CommandRecord] = {}
        self._by_wire: dict[int, str] = {}  # wire command id -> its record's id
        self._command_order: collections.deque[str] = collections.deque()
        self.vehicle_commands: collections.deque[VehicleCommandRecord] = collections.deque(maxlen=50)
        self.bad_payloads = 0
        self.bad_by_kind: dict[str, int] = {}
        #: well-formed payloads the bus refused (auth, replay, bounds, sequence, speed, ...)
        self.refused = 0
        self.refused_by_reason: dict[str, int] = {}
        self.bus_counters: dict = {}
        #: the flight's timeline: commands, lifecycle changes, alerts and the run's events
        #: (faults, kills, joins) as marks on a time axis (``mark``); ``GET /api/timeline``
        self.timeline: collections.deque[dict] = collections.deque(maxlen=TIMELINE_MAX)
        self._mark_ids = itertools.count(1)
        self.now_s = 0.0
        self.version = 0  # bumped on every change the page should see
        self.info: dict[str, Any] = {}

    def reset(self) -> None:
        """Forget everything but the parameters and ``info`` (a replay seeking backwards)."""
        info, version = self.info, self.version
        self.__init__(self.p)
        self.info, self.version = info, version + 1

    def mark(self, t_unix_s: float, kind: str, text: str, agent: int | None = None) -> dict:
        """A mark on the timeline: ``kind`` one of TIMELINE_KINDS, at ``t_unix_s``."""
        m = {"id": next(self._mark_ids), "t_unix_s": round(float(t_unix_s), 3), "kind": kind,
             "text": str(text), "agent": agent}
        self.timeline.append(m)
        self.version += 1
        return m

    def timeline_since(self, after_id: int = 0) -> list[dict]:
        """The timeline's marks with an id above ``after_id`` (oldest first)."""
        return [m for m in self.timeline if m["id"] > after_id]

    # ---------------------------------------------------------------- inputs
    def on_event(self, ev: Any, now_s: float) -> None:
        """A bus event (AgentState, MemberJoined/Left, StartEpoch, InitialPosition, Command)."""
        self.now_s = max(self.now_s, now_s)
        if isinstance(ev, AgentState):
            self._on_state(ev, now_s)
        elif isinstance(ev, MemberJoined):
            a = self._agent(ev.agent_id)
            a.member = True
            a.member_seen = True
            if a.left and (math.isnan(a.rx_s) or now_s - a.rx_s < self.p.expiry_s):
                a.left_s = None
        elif isinstance(ev, MemberLeft):
            a = self.agents.get(ev.agent_id)
            if a is not None and not a.left:
                a.member = False  # stale at once; left when silent for expiry_s (tick)
                self._raise("stale", a.id, f"agent {a.id} stale: its liveliness token vanished", now_s)
        elif isinstance(ev, CommandAck):
            self._on_command_ack(ev, now_s)
        elif isinstance(ev, StartEpoch):
            self.epoch = ev
        elif isinstance(ev, InitialPosition):
            self.initials[ev.agent_id] = tuple(ev.pos0_enu_m)
        self.version += 1

    def on_bad_payload(self, counts: dict[str, int]) -> None:
        """The bus's invalid-payload counters (per kind), cumulative."""
        total = self._count_alert("bad_payload", counts, self.bad_payloads, "bad payload(s) dropped",
                                  {k: k.lower() for k in counts})
        if total is not None:
            self.bad_by_kind, self.bad_payloads = dict(counts), total

    def on_refused(self, counts: dict[str, int]) -> None:
        """The bus's refusals of well-formed payloads (per reason: auth, replay, bounds,
        sequence, speed, full, epoch), cumulative: a stranger without the keys, an impersonator."""
        total = self._count_alert("refused", dict(sorted(counts.items())), self.refused,
                                  "payload(s) refused", {})
        if total is not None:
            self.refused_by_reason, self.refused = dict(counts), total

    def _count_alert(self, kind: str, counts: dict[str, int], seen: int, what: str,
                     names: dict[str, str]) -> int | None:
        """One alert for cumulative counters: raised (or updated) when their total grew past
        ``seen``; the new total, or None if it did not grow."""
        total = sum(counts.values())
        if total <= seen:
            return None
        detail = ", ".join(f"{names.get(k, k)} {v}" for k, v in counts.items() if v)
        al = self._raise(kind, None, f"{total} {what} ({detail})", self.now_s)
        if al is not None and al.count < total:
            al.count = total
        self.version += 1
        return total

    def on_vehicle(self, sysid: int, info: dict, now_s: float) -> None:
        """Telemetry heard from a vehicle's own autopilot (MAVLink GCS link)."""
        v = self.vehicles.setdefault(sysid, {"sysid": sysid})
        v.update((k, x) for k, x in info.items() if k != "heartbeat")
        v["rx_s"] = now_s
        if info.get("heartbeat"):  # the autopilot's own HEARTBEAT: the vehicle is alive
            v["hb_s"] = now_s
        self.version += 1

    # ---------------------------------------------------------------- vehicles
    def agent_of(self, sysid: int) -> int | None:
        i = sysid - self.p.sysid_offset
        return i if i >= 0 else None

    def vehicle_view(self, sysid: int, now_s: float | None = None) -> dict:
        """A vehicle's status and what the station knows of its agent (see ``vehicle_status``)."""
        now = self.now_s if now_s is None else now_s
        veh = self.vehicles.get(sysid, {"sysid": sysid})
        i = self.agent_of(sysid)
        a = self.agents.get(i) if i is not None else None
        heard = a is not None and (a.states > 0 or a.member_seen)
        hb = veh.get("hb_s")
        status = vehicle_status(agent_heard=heard, agent_left=heard and a.left,
                                heartbeat_age_s=None if hb is None else now - hb,
                                armed=bool(veh.get("armed")), in_air=veh.get("in_air"),
                                timeout_s=self.p.vehicle_timeout_s)
        last = a.rx_s if a is not None and math.isfinite(a.rx_s) else None
        return {"status": status, "lost": status == "lost", "agent": i,
                "agent_last_heard_s": None if last is None else round(max(now - last, 0.0), 2)}

    def add_vehicle_command(self, rec: VehicleCommandRecord) -> None:
        self.mark(rec.issued_s, "command", f"{rec.kind.upper()} -> vehicle {rec.sysid}"
                  + (f" (agent {rec.agent})" if rec.agent is not None else ""), rec.agent)
        self.vehicle_commands.append(rec)
        self.version += 1

    def on_vehicle_ack(self, sysid: int, command: int, result: int, now_s: float) -> None:
        """A COMMAND_ACK from ``sysid``: answers its newest open record of that command."""
        for rec in reversed(self.vehicle_commands):
            if rec.sysid == sysid and rec.command == command and rec.state in ("pending", "in progress"):
                rec.result = int(result)
                rec.state = "in progress" if result == 5 else MAV_RESULT_NAMES.get(result, str(result))
                rec.latency_s = round(now_s - rec.issued_s, 4)
                self.version += 1
                return

    def _agent(self, agent_id: int) -> _Agent:
        a = self.agents.get(agent_id)
        if a is None:
            a = self.agents[agent_id] = _Agent(agent_id)
        return a

    def _on_state(self, st: AgentState, now_s: float) -> None:
        a = self._agent(st.agent_id)
        p = st.pos_enu_m
        pos = (float(p[0]), float(p[1]), float(p[2]) if len(p) > 2 else 0.0)
        if st.lifecycle is not a.lifecycle or a.states == 0:
            a.since_s = now_s
            if a.states > 0:
                self.mark(now_s, "lifecycle", f"agent {a.id} {a.lifecycle.name} -> {st.lifecycle.name}", a.id)
            if st.lifecycle is Lifecycle.FAULT:
                self._raise("failsafe", a.id, f"agent {a.id} in FAULT", now_s)
            elif st.lifecycle in _FAILSAFE and not self._commanded(a.id, st.lifecycle, now_s):
                self._raise("failsafe", a.id, f"agent {a.id} entered {st.lifecycle.name} "
                            "without an operator command", now_s)
        a.lifecycle = st.lifecycle
        a.pos = pos
        a.ref = None if st.ref_enu_m is None else tuple(float(x) for x in st.ref_enu_m)
        a.seq = st.seq
        a.states += 1
        t_pub = st.t_s if math.isfinite(st.t_s) else now_s
        if a.hist and t_pub <= a.hist[-1][0]:
            t_pub = now_s  # a publisher's clock that jumped back: use receipt time
            a.hist.clear()
        a.t_s = t_pub
        a.rx_s = now_s
        a.hist.append((t_pub, pos))
        while len(a.hist) > 2 and t_pub - a.hist[1][0] >= VEL_WINDOW_S:
            a.hist.popleft()
        t0, p0 = a.hist[0]
        dt = t_pub - t0
        a.vel = ((pos[0] - p0[0]) / dt, (pos[1] - p0[1]) / dt, (pos[2] - p0[2]) / dt) if dt >= 0.05 \
            else (0.0, 0.0, 0.0)
        if a.left:
            a.left_s = None  # it came back
            self._clear("left", a.id)
        self._check_acks(a, now_s)

    def _commanded(self, agent_id: int, state: Lifecycle, now_s: float) -> bool:
        for cid in reversed(self._command_order):
            rec = self.commands[cid]
            if now_s - rec.issued_s > ACK_TIMEOUT_S:
                break
            if state in ACK_STATES[rec.kind] and (rec.targets is None or agent_id in rec.targets):
                return True
        return False

    def _mark_left(self, a: _Agent, now_s: float, why: str) -> None:
        if a.left:
            return
        a.left_s = now_s
        self._raise("left", a.id, f"agent {a.id} left the swarm ({why})", now_s)
        self.version += 1

    # ---------------------------------------------------------------- commands
    def add_command(self, rec: CommandRecord) -> None:
        """A command just sent: each target starts "pending" (or "acked" if already there)."""
        self.mark(rec.issued_s, "command", command_text(rec.kind, rec.targets, rec.velocity, rec.goal))
        self.commands[rec.id] = rec
        self._command_order.append(rec.id)
        for c in rec.wire:
            self._by_wire[c.command_id] = rec.id
        while len(self._command_order) > 200:
            old = self.commands.pop(self._command_order.popleft(), None)
            for c in old.wire if old is not None else ():
                if self._by_wire.get(c.command_id) == old.id:
                    del self._by_wire[c.command_id]
        targets = rec.targets if rec.targets is not None else [
            i for i, a in self.agents.items() if not a.left]
        want = ACK_STATES[rec.kind]
        for i in targets:
            a = self.agents.get(i)
            if not want:
                rec.acks[i] = {"state": "sent"}
            elif a is not None and a.lifecycle in want and not a.left:
                rec.acks[i] = {"state": "acked", "lifecycle": a.lifecycle.name, "latency_s": 0.0}
            else:
                rec.acks[i] = {"state": "pending"}
        self.version += 1

    def _on_command_ack(self, ev: CommandAck, now_s: float) -> None:
        """An agent's bus received one of our wire commands: its ack says "received" (a kind
        without a lifecycle of its own: MIGRATE, GOTO) and when; a lifecycle kind stays
        pending until the agent's state shows it done."""
        rec = self.commands.get(self._by_wire.get(ev.command_id, ""))
        if rec is None:
            return
        lat = round(max(0.0, now_s - rec.issued_s), 4)
        ack = rec.acks.get(ev.agent_id)
        if ack is None:  # one to all, and an agent this monitor had not heard when it was sent
            ack = rec.acks[ev.agent_id] = {"state": "pending" if ACK_STATES[rec.kind] else "sent"}
        ack.setdefault("received_s", lat)
        if ack["state"] in ("sent", "no ack") and not ACK_STATES[rec.kind]:
            ack["state"], ack["latency_s"] = "received", lat

    def _check_acks(self, a: _Agent, now_s: float) -> None:
        for cid in reversed(self._command_order):
            rec = self.commands[cid]
            if now_s - rec.issued_s > ACK_TIMEOUT_S:
                break
            ack = rec.acks.get(a.id)
            if ack is not None and ack["state"] == "pending" and a.lifecycle in ACK_STATES[rec.kind]:
                rec.acks[a.id] = {"state": "acked", "lifecycle": a.lifecycle.name,
                                  "latency_s": round(now_s - rec.issued_s, 4)}

    # ---------------------------------------------------------------- alerts
    def _raise(self, kind: str, agent: int | None, text: str, now_s: float) -> _Alert | None:
        key = (kind, agent)
        al = self._active.get(key)
        if al is not None:
            al.text = text
            return al
        al = _Alert(next(self._alert_ids), kind, text, now_s, agent)
        self.mark(now_s, "alert", text, agent)
        self._active[key] = al
        self.alerts.append(al)
        if len(self.alerts) > 500:  # bounded: the oldest acknowledged go first
            for old in [x for x in self.alerts if x.acked and not x.active][:100]:
                self.alerts.remove(old)
        self.version += 1
        return al

    def _clear(self, kind: str, agent: int | None) -> None:
        al = self._active.pop((kind, agent), None)
        if al is not None:
            al.active = False
            self.version += 1

    def acknowledge(self, ids: list[int] | None = None) -> int:
        """Acknowledge alerts (None = all). Returns how many were acknowledged."""
        n = 0
        for al in self.alerts:
            if not al.acked and (ids is None or al.id in ids):
                al.acked = True
                n += 1
        self.version += 1
        return n

    # ---------------------------------------------------------------- periodic
    def tick(self, now_s: float) -> None:
        """Judge ages, compute the metrics, raise/clear alerts (call at ~5-10 Hz)."""
        self.now_s = max(self.now_s, now_s)
        now_s = self.now_s
        for a in self.agents.values():
            if a.left or a.states == 0:  # a member not heard yet is neither stale nor gone
                continue
            age = now_s - a.rx_s
            if age > self.p.expiry_s:
                self._mark_left(a, now_s, f"silent for {age:.1f} s")
                self._clear("stale", a.id)
            elif age > self.p.stale_s:
                self._raise("stale", a.id, f"agent {a.id} stale: no state for {age:.1f} s", now_s)
            elif a.member_seen and not a.member:
                self._raise("stale", a.id, f"agent {a.id} stale: its liveliness token vanished", now_s)
            else:
                self._clear("stale", a.id)
            r = math.hypot(a.pos[0], a.pos[1])
            if r > self.p.geofence_radius_m:
                self._raise("geofence", a.id, f"agent {a.id} outside the geofence "
                            f"({r:.0f} m > {self.p.geofence_radius_m:.0f} m)", now_s)
            else:
                self._clear("geofence", a.id)
        for sysid, veh in self.vehicles.items():
            vv = self.vehicle_view(sysid, now_s)
            if vv["lost"]:
                self._raise("lost", vv["agent"], f"vehicle {sysid} (agent {vv['agent']}) lost: its agent "
                            f"silent for {vv['agent_last_heard_s']:.0f} s, PX4 {veh.get('mode', '?')}, "
                            f"{'armed' if veh.get('armed') else 'disarmed'}"
                            + (", in air" if veh.get("in_air") else ""), now_s)
            else:
                self._clear("lost", vv["agent"])
            pct = veh.get("battery_pct")
            if pct is not None and pct <= self.p.low_battery_pct:
                volts = veh.get("battery_v")
                self._raise("battery", vv["agent"], f"vehicle {sysid} (agent {vv['agent']}) battery "
                            f"{pct:.0f} %" + (f" ({volts:.1f} V)" if volts is not None else "")
                            + f", at or below {self.p.low_battery_pct:g} %", now_s)
            else:
                self._clear("battery", vv["agent"])
        for rec in self.commands.values():
            if now_s - rec.issued_s > ACK_TIMEOUT_S:
                for i, ack in rec.acks.items():
                    if ack["state"] == "pending":
                        rec.acks[i] = {"state": "no ack"}
        fresh = [a for a in self.agents.values() if not a.left and now_s - a.rx_s <= self.p.stale_s
                 and a.lifecycle in AIRBORNE]
        m: dict[str, float] = {"agents": len([a for a in self.agents.values() if not a.left]),
                               "airborne": len(fresh)}
        if len(fresh) >= 2:
            pos = np.array([a.pos[:2] for a in fresh])
            vel = np.array([a.vel[:2] for a in fresh])
            fm = flock_metrics(pos, vel, self.p.radius_m)
            m.update(gamma=fm.gamma, min_separation_m=fm.min_separation,
                     velocity_dispersion_m_s=fm.velocity_dispersion,
                     neighbors_mean=fm.neighbors_mean, neighbors_min=float(fm.neighbors_min))
            # which pair is closest only when it is too close (the metrics' minimum separation is
            # its distance: no O(n^2) distance matrix at every tick)
            if fm.min_separation < self.p.guard_distance_m:
                d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
                np.fill_diagonal(d, np.inf)
                i, j = np.unravel_index(int(np.argmin(d)), d.shape)
                pair = tuple(sorted((fresh[i].id, fresh[j].id)))
                self._raise("separation", None, f"agents {pair[0]} and {pair[1]} {d[i, j]:.2f} m "
                            f"apart (guard {self.p.guard_distance_m:g} m)", now_s)
            else:
                self._clear("separation", None)
        self.metrics = {k: (round(v, 4) if math.isfinite(v) else None) for k, v in m.items()}
        self.history.append((now_s, self.metrics))
        while self.history and now_s - self.history[0][0] > HISTORY_S:
            self.history.popleft()
        self.version += 1

    # ---------------------------------------------------------------- output
    def _neighbours(self) -> dict[int, list[int]]:
        """Ids within the interaction radius of each agent still in the swarm (numpy, O(n^2))."""
        live = [a for _, a in sorted(self.agents.items()) if not a.left]
        if len(live) < 2:
            return {}
        pos = np.array([a.pos[:2] for a in live])
        d2 = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(axis=-1)
        near = d2 <= self.p.radius_m ** 2
        np.fill_diagonal(near, False)
        ids = np.array([a.id for a in live])
        return {a.id: ids[near[k]].tolist() for k, a in enumerate(live)}

    def agent_dict(self, a: _Agent, neighbours: dict[int, list[int]] | None = None) -> dict:
        now = self.now_s
        speed = float(np.hypot(a.vel[0], a.vel[1]))
        heading = (math.degrees(math.atan2(a.vel[0], a.vel[1])) % 360.0) if speed > 0.05 else None
        age = now - a.rx_s if math.isfinite(a.rx_s) else None
        if neighbours is None:
            neighbours = self._neighbours()
        neigh = neighbours.get(a.id, []) if not a.left else []
        veh = self.vehicles.get(a.id + self.p.sysid_offset)
        return {
            "id": a.id,
            "lifecycle": a.lifecycle.name,
            "pos_enu_m": [round(float(x), 3) for x in a.pos],
            "ref_enu_m": None if a.ref is None else [round(float(x), 3) for x in a.ref],
            "alt_m": round(float(a.pos[2]), 2),
            "vel_est_enu_m_s": [round(float(x), 3) for x in a.vel],
            "speed_m_s": round(speed, 3),
            "heading_deg": None if heading is None else round(heading, 1),
            "age_s": None if age is None else round(age, 3),
            "t_s": a.t_s if math.isfinite(a.t_s) else None,
            "seq": a.seq,
            "neighbors": sorted(neigh),
            "member": a.member,
            "stale": (not a.left) and a.states > 0 and ((age is not None and age > self.p.stale_s)
                                                        or (a.member_seen and not a.member)),
            "fault": a.lifecycle is Lifecycle.FAULT,
            "left": a.left,
            "left_ago_s": None if a.left_s is None else round(now - a.left_s, 2),
            "in_state_s": round(now - a.since_s, 2) if math.isfinite(a.since_s) else None,
            "vehicle": None if veh is None else veh.get("sysid"),
            **self._agent_vehicle(a.id + self.p.sysid_offset, veh),
        }

    def _agent_vehicle(self, sysid: int, veh: dict | None) -> dict:
        keys = ("mode", "armed", "in_air", "battery_pct", "battery_v", "gnss_fix", "satellites")
        if veh is None:
            return {"lost": False, **{f"vehicle_{k}": None for k in keys}, "vehicle_link_age_s": None}
        return {"lost": self.vehicle_view(sysid)["lost"], **{f"vehicle_{k}": veh.get(k) for k in keys},
                "vehicle_link_age_s": round(max(self.now_s - veh["rx_s"], 0.0), 3)}

    def steering(self) -> dict | None:
        """What the flock was last told to fly (the newest GOTO, STATION or MIGRATE sent to all)
        and its progress: the centroid of the airborne agents and, for a goto, its distance to
        the goal. None before any such command."""
        steer = (CommandKind.GOTO, CommandKind.MIGRATE)  # station: a migration at 0 m/s
        rec = next((self.commands[c] for c in reversed(self._command_order)
                    if c in self.commands and self.commands[c].kind in steer
                    and self.commands[c].targets is None), None)
        if rec is None:
            return None
        air = [a.pos[:2] for a in self.agents.values() if not a.left and a.lifecycle in AIRBORNE]
        centroid = np.mean(np.array(air), axis=0) if air else None
        kind = rec.kind.name.lower()
        if rec.kind is CommandKind.MIGRATE and rec.velocity is not None and not any(rec.velocity):
            kind = "station"
        out = {"kind": kind, "command": rec.id, "issued_unix_s": rec.issued_s,
               "goal_enu_m": list(rec.goal) if rec.goal else None,
               "velocity": list(rec.velocity) if rec.velocity else None,
               "centroid_enu_m": None if centroid is None else [round(float(x), 2) for x in centroid],
               "distance_m": None}
        if rec.goal is not None and centroid is not None:
            out["distance_m"] = round(float(np.hypot(*(centroid - np.asarray(rec.goal)))), 2)
        return out

    def snapshot(self, history: bool = False) -> dict:
        """The JSON of ``GET /api/state``."""
        now = self.now_s
        nb = self._neighbours()
        out = {
            "t_unix_s": now,
            "swarm": self.p.swarm,
            "agents": [self.agent_dict(a, nb) for _, a in sorted(self.agents.items())],
            "vehicles": [
                {**{k: v for k, v in veh.items() if k not in ("rx_s", "hb_s")},
                 "age_s": round(max(now - veh["rx_s"], 0.0), 3), **self.vehicle_view(sysid)}
                for sysid, veh in sorted(self.vehicles.items())
            ],
            "vehicle_commands": [r.as_dict() for r in list(self.vehicle_commands)[-10:]][::-1],
            "metrics": self.metrics,
            "alerts": [al.as_dict() for al in self.alerts if not al.acked],
            "alerts_acknowledged": sum(1 for al in self.alerts if al.acked),
            "commands": [self.commands[c].as_dict() for c in list(self._command_order)[-10:]][::-1],
            "steering": self.steering(),
            # the newest marks (the page keeps them by id; GET /api/timeline has them all)
            "timeline": list(itertools.islice(reversed(self.timeline), TIMELINE_IN_STATE))[::-1],
            "bad_payloads": {"total": self.bad_payloads, "by_kind": self.bad_by_kind},
            "refused": {"total": self.refused, "by_reason": self.refused_by_reason},
            "epoch": None if self.epoch is None else {
                "id": self.epoch.epoch_id, "t0_unix_s": self.epoch.t0_unix_s,
                "t_s": round(now - self.epoch.t0_unix_s, 2),
                "migration_vel_enu_m_s": self.epoch.migration_vel_enu_m_s},
            "frame": {"datum": {"lat_deg": self.p.datum[0], "lon_deg": self.p.datum[1],
                                "alt_m": self.p.datum[2]},
                      "geofence_radius_m": self.p.geofence_radius_m, "radius_m": self.p.radius_m,
                      "guard_distance_m": self.p.guard_distance_m, "stale_s": self.p.stale_s,
                      "expiry_s": self.p.expiry_s, "trail_s": self.p.trail_s,
                      "low_battery_pct": self.p.low_battery_pct},
            "info": self.info,
        }
        if history:
            out["history"] = [{"t_unix_s": t, **m} for t, m in self.history]
        return out
