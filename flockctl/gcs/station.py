"""The ground station process's core: one bus, the monitor, the recorder, commands.

``GroundStation`` owns the tasks that move data (the bus's events into the monitor, the
monitor's ticks, the bus's counters, the vehicles' telemetry) and sends commands through the
bus API (``publish_command``), so whatever the transport adds to a command (signing) applies.
It runs in two ways:
- ``gcs serve``: it owns its bus and pumps the events itself;
- ``flockctl swarm --monitor``: the swarm runner owns the bus and drains it; the station is
  handed each event (``feed``) and calls the runner's drain every tick (``pull``).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import secrets
from collections.abc import Callable
from typing import Any

import msgspec

from flockctl import clock as _clock
from flockctl.gcs.delivery import MIN_SENDS, deliver
from flockctl.gcs.monitor import (
    VEHICLE_COMMANDS,
    CommandRecord,
    Monitor,
    VehicleCommandRecord,
    command_text,
)
from flockctl.transport import (
    MAX_AGENT_ID,
    Command,
    CommandKind,
    new_command_id,
)
from flockctl.transport.payloads import MAX_ABS_VEL_M_S

log = logging.getLogger(__name__)

__all__ = ["GroundStation", "CommandError", "parse_command", "parse_vehicle_command", "KINDS"]

KINDS = ("start", "hold", "resume", "land", "rtl", "kill", "migrate", "goto", "station")
#: a goto's goal (east, north) must lie this close to the datum (m); the agents' geofence, which
#: a goal beyond it cannot be reached inside, is checked by the agents themselves
MAX_GOAL_M = 10_000.0
#: A command is re-sent every RESEND_PERIOD_S until each target has acknowledged it, one to all
#: at least RESENDS times, for at most ACK_WAIT_S (gcs/delivery.py; the agents de-duplicate by
#: command id, so a resend does no harm).
RESENDS = MIN_SENDS
TICK_PERIOD_S = 0.1
#: With a pulled bus (``pull``: the swarm runner's polled bus), it is drained this often, and the
#: monitor ticks every PULLS_PER_TICK pulls (TICK_PERIOD_S, as without one).
PULL_PERIOD_S = 0.05
PULLS_PER_TICK = 2
#: A vehicle command (COMMAND_LONG) unanswered is sent again this often, this many times in all
#: (MAVLink's command protocol: the same command, ``confirmation`` counting up); then "no ack".
VEHICLE_RETRY_S = 1.0
VEHICLE_ATTEMPTS = 3
#: a vehicle's autopilot telemetry goes to the recording this often (``/vehicles/<sysid>/status``),
#: and at once when one of these changes (a percent of charge at most 100 times a flight)
VEHICLE_RECORD_PERIOD_S = 1.0
_STATUS_CHANGES = ("mode", "armed", "landed_state", "gnss_fix", "battery_pct")


class CommandError(ValueError):
    """A command request that cannot be sent (the API answers 400 with its text)."""


def parse_command(body: Any) -> tuple[CommandKind, list[int] | None, tuple[float, float] | None,
                                      str | None, tuple[float, float] | None]:
    """Validate ``POST /api/command``'s JSON. Returns (kind, targets or None, velocity, client
    id, goal): ``velocity`` [vx, vy] m/s for migrate (and optionally start), ``goal`` [east,
    north] m for goto (and only there)."""
    if not isinstance(body, dict):
        raise CommandError("expected a JSON object")
    kind = body.get("kind")
    if kind not in KINDS:
        raise CommandError(f"kind must be one of {', '.join(KINDS)}")
    targets = body.get("targets")
    if targets is not None:
        if not isinstance(targets, list) or not targets or len(targets) > 1024 or not all(
                isinstance(t, int) and not isinstance(t, bool) and 0 <= t <= MAX_AGENT_ID for t in targets):
            raise CommandError(f"targets must be a non-empty list of agent ids 0..{MAX_AGENT_ID} "
                               "(omit it for all)")
        targets = sorted(set(targets))
    vel = body.get("velocity")
    if kind == "station":  # keep station where the flock is: a migration at 0 m/s (docs/agent.md)
        if vel is not None or body.get("goal") is not None:
            raise CommandError("station takes no velocity and no goal")
        return CommandKind.MIGRATE, targets, (0.0, 0.0), _client_id(body), None
    if kind == "migrate" or vel is not None:
        if (not isinstance(vel, list) or len(vel) != 2 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                and abs(v) <= MAX_ABS_VEL_M_S for v in vel)):
            raise CommandError(f"velocity must be [vx, vy] in m/s (east, north), |v| <= {MAX_ABS_VEL_M_S:g}")
        vel = (float(vel[0]), float(vel[1]))
    goal = body.get("goal")
    if kind == "goto" or goal is not None:
        if kind != "goto":
            raise CommandError("goal is the argument of goto only")
        if (not isinstance(goal, list) or len(goal) != 2 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                and abs(v) <= MAX_GOAL_M for v in goal)):
            raise CommandError(f"goal must be [east, north] in m about the datum, |x| <= {MAX_GOAL_M:g}")
        goal = (float(goal[0]), float(goal[1]))
    return CommandKind[kind.upper()], targets, vel, _client_id(body), goal


def _client_id(body: dict) -> str | None:
    cid = body.get("id")
    if cid is not None and (not isinstance(cid, str) or not 1 <= len(cid) <= 64
                            or not all(c.isalnum() or c in "-_." for c in cid)):
        raise CommandError("id must be 1-64 characters of [A-Za-z0-9-_.]")
    return cid


def parse_vehicle_command(body: Any) -> tuple[str, int]:
    """Validate ``POST /api/vehicle/command``'s JSON ``{"kind": "land"|"rtl", "sysid": n}``
    (or ``"agent": i`` for agent i's vehicle). Returns (kind, sysid or -1 - agent id)."""
    if not isinstance(body, dict):
        raise CommandError("expected a JSON object")
    kind = body.get("kind")
    if kind not in VEHICLE_COMMANDS:
        raise CommandError(f"kind must be one of {', '.join(VEHICLE_COMMANDS)}")
    sysid, agent = body.get("sysid"), body.get("agent")
    ok = lambda x, hi: isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= hi
    if (sysid is None) == (agent is None):
        raise CommandError("give the vehicle's MAVLink system id (sysid) or its agent id (agent)")
    if sysid is not None and not ok(sysid, 255) or sysid == 0:
        raise CommandError("sysid must be a MAVLink system id 1..255")
    if agent is not None and not ok(agent, MAX_AGENT_ID):
        raise CommandError(f"agent must be an agent id 0..{MAX_AGENT_ID}")
    return kind, (sysid if sysid is not None else -1 - agent)


class GroundStation:
    """See the module docstring.

    Args:
        bus: an open NeighborBus (observer: ``agent_id`` None).
        monitor: the Monitor it feeds.
        recorder: optional Recorder (tapped on the bus by the caller; it gets membership here).
        own_pump: consume the bus's events itself (``gcs serve``); else call ``feed``.
        pull: called every tick (the swarm runner's drain, which then calls ``feed``).
        clock: UNIX seconds.
    """

    def __init__(self, bus: Any, monitor: Monitor, *, recorder: Any = None, own_pump: bool = True,
                 pull: Callable[[], None] | None = None, clock: Callable[[], float] = _clock.now):
        self.bus = bus
        self.monitor = monitor
        self.recorder = recorder
        self._vehicle_recorded: dict[int, tuple[float, tuple]] = {}
        self.own_pump = own_pump
        self.pull = pull
        self.clock = clock
        self._tasks: list[asyncio.Task] = []
        self._delivering: set[str] = set()  # command records whose delivery is running
        self._ids = itertools.count(1)
        self._prefix = secrets.token_hex(2)
        self._by_client_id: dict[str, str] = {}
        self._cache: tuple[int, bytes] | None = None
        self.replay: Any = None  # a replay Player (flockctl replay --serve): no bus, no commands
        #: the VehicleListener on the MAVLink port (``send_command``): vehicle commands go there
        self.vehicle_link: Any = None
        self._vids = itertools.count(1)

    # ---------------------------------------------------------------- inputs
    def feed(self, ev: Any) -> None:
        self.monitor.on_event(ev, self.clock())
        if self.recorder is not None:
            self.recorder.on_event(ev)

    def on_vehicle(self, sysid: int, info: dict) -> None:
        now = self.clock()
        self.monitor.on_vehicle(sysid, info, now)
        if self.recorder is not None:
            veh = self.monitor.vehicles[sysid]
            key = tuple(veh.get(k) for k in _STATUS_CHANGES)
            last_s, last_key = self._vehicle_recorded.get(sysid, (-math.inf, None))
            if key != last_key or now - last_s >= VEHICLE_RECORD_PERIOD_S:
                self._vehicle_recorded[sysid] = (now, key)
                hb = veh.get("hb_s")
                self.recorder.vehicle_status(sysid, {
                    **{k: v for k, v in veh.items() if k not in ("sysid", "rx_s", "hb_s")},
                    "heartbeat_age_s": None if hb is None else round(max(now - hb, 0.0), 3)})

    def on_vehicle_ack(self, sysid: int, command: int, result: int) -> None:
        self.monitor.on_vehicle_ack(sysid, command, result, self.clock())

    async def _pump(self) -> None:
        async for ev in self.bus.events():
            self.feed(ev)

    async def _ticker(self) -> None:
        last_alerts = 0
        pulls = 0
        while True:
            if self.pull is not None:
                # a pulled bus is drained every PULL_PERIOD_S; the monitor judges at its own
                # period, every TICK_PERIOD_S (~22 % of a swarm runner's Python at 20 Hz):
                # the first pull, then every PULLS_PER_TICK-th
                self.pull()
                pulls += 1
            if self.pull is None or (pulls - 1) % PULLS_PER_TICK == 0:
                c = self.bus.counters()
                self.monitor.on_bad_payload({k.name: v for k, v in c.invalid.items()})
                self.monitor.on_refused(dict(c.rejected))
                self.monitor.tick(self.clock())
                if self.recorder is not None and len(self.monitor.alerts) > last_alerts:
                    for al in self.monitor.alerts[last_alerts:]:
                        self.recorder.log_event(f"ALERT {al.kind}: {al.text}", level="warning", name="alert")
                    last_alerts = len(self.monitor.alerts)
            await asyncio.sleep(TICK_PERIOD_S if self.pull is None else PULL_PERIOD_S)

    async def __aenter__(self) -> "GroundStation":
        if self.own_pump:
            self._tasks.append(asyncio.create_task(self._pump(), name="gcs-pump"))
        self._tasks.append(asyncio.create_task(self._ticker(), name="gcs-tick"))
        return self

    async def __aexit__(self, *exc: Any) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._tasks.clear()

    # ---------------------------------------------------------------- commands
    def command(self, kind: CommandKind, targets: list[int] | None = None,
                velocity: tuple[float, float] | None = None, client_id: str | None = None,
                goal: tuple[float, float] | None = None) -> CommandRecord:
        """Send a command now (re-sent until every target acknowledged it); returns its record.

        A repeated ``client_id`` resends the same wire commands (same ids: the agents do not act
        twice) and returns the first record."""
        if self.bus is None:
            raise CommandError("this ground station replays a recording: commands are off")
        if client_id is not None and client_id in self._by_client_id:
            rec = self.monitor.commands.get(self._by_client_id[client_id])
            if rec is not None:
                self._send(rec)
                return rec
        vel3 = (velocity[0], velocity[1], 0.0) if velocity is not None else None
        goal3 = (goal[0], goal[1], 0.0) if goal is not None else None
        wire = [Command(kind=kind, command_id=new_command_id(), target=t, vel_enu_m_s=vel3,
                        goal_enu_m=goal3) for t in (targets if targets is not None else [None])]
        cid = client_id or f"{self._prefix}-{next(self._ids)}"
        rec = CommandRecord(cid, kind, targets, velocity, self.clock(), wire, goal=goal)
        self.monitor.add_command(rec)
        if client_id is not None:
            self._by_client_id[client_id] = cid
        self._send(rec)
        if self.recorder is not None:
            # "command <id> <what>": a replay puts <what> back on the timeline
            self.recorder.log_event(f"command {cid} {command_text(kind, targets, velocity, goal)}",
                                    name="command")
        log.info("command %s %s -> %s", cid, kind.name, "all" if targets is None else targets)
        return rec

    def _send(self, rec: CommandRecord) -> None:
        """Publish ``rec``'s wire commands now, then re-send them until every target has
        acknowledged (gcs/delivery.py): a targeted one by its target, one to all by every agent
        not gone (the live ones when each round is checked)."""
        for c in rec.wire:
            self.bus.publish_command(c)
        if rec.id in self._delivering:
            return  # a repeated client id: the running delivery goes on with the same commands
        self._delivering.add(rec.id)

        def live() -> list[int]:
            return [i for i, a in self.monitor.agents.items() if not a.left]

        async def run() -> None:
            try:
                await deliver(self.bus, rec.wire, live, sent=True)
            finally:
                self._delivering.discard(rec.id)

        task = asyncio.create_task(run(), name="gcs-deliver")
        self._tasks.append(task)
        task.add_done_callback(lambda t: self._tasks.remove(t) if t in self._tasks else None)

    def vehicle_command(self, kind: str, sysid: int) -> VehicleCommandRecord:
        """Land (MAV_CMD_NAV_LAND) or send home (MAV_CMD_NAV_RETURN_TO_LAUNCH) one vehicle over
        its own MAVLink link, whatever its agent does (a lost vehicle has none); sent again every
        VEHICLE_RETRY_S until PX4 answers (COMMAND_ACK), VEHICLE_ATTEMPTS times in all.
        ``sysid`` < 0 names agent ``-1 - sysid``'s vehicle. Returns its record."""
        if kind not in VEHICLE_COMMANDS:
            raise CommandError(f"kind must be one of {', '.join(VEHICLE_COMMANDS)}")
        if sysid < 0:
            sysid = -1 - sysid + self.monitor.p.sysid_offset
        link = self.vehicle_link
        if link is None:
            raise CommandError("this ground station hears no vehicle telemetry (MAVLink port off)")
        rec = VehicleCommandRecord(f"{self._prefix}-v{next(self._vids)}", kind, sysid,
                                   self.monitor.agent_of(sysid), VEHICLE_COMMANDS[kind], self.clock())
        if not link.send_command(sysid, rec.command):
            rec.state = "not sent"
            self.monitor.add_vehicle_command(rec)
            raise CommandError(f"vehicle {sysid} was never heard on the MAVLink port")
        self.monitor.add_vehicle_command(rec)
        task = asyncio.create_task(self._vehicle_retry(rec), name="gcs-vehicle-cmd")
        self._tasks.append(task)
        task.add_done_callback(lambda t: self._tasks.remove(t) if t in self._tasks else None)
        msg = f"vehicle command {rec.id} {kind.upper()} -> vehicle {sysid} (agent {rec.agent})"
        if self.recorder is not None:
            self.recorder.log_event(msg, name="command")
        log.info("%s", msg)
        return rec

    async def _vehicle_retry(self, rec: VehicleCommandRecord) -> None:
        for attempt in range(1, VEHICLE_ATTEMPTS + 1):
            await asyncio.sleep(VEHICLE_RETRY_S)
            if rec.state != "pending":
                break
            if attempt == VEHICLE_ATTEMPTS:
                rec.state = "no ack"
                self.monitor.version += 1
                break
            rec.attempts += 1
            try:
                self.vehicle_link.send_command(rec.sysid, rec.command, confirmation=attempt)
            except Exception as exc:  # noqa: BLE001 - the socket closed under us
                log.warning("vehicle command resend failed: %s", exc)
                return
        if self.recorder is not None:
            self.recorder.log_event(f"vehicle command {rec.id} {rec.kind.upper()} -> vehicle {rec.sysid}: "
                                    f"{rec.state}", name="command")

    # ---------------------------------------------------------------- output
    def state_json(self, history: bool = False) -> bytes:
        """The snapshot as JSON bytes (cached per monitor version)."""
        m = self.monitor
        if not history and self._cache is not None and self._cache[0] == m.version:
            return self._cache[1]
        # msgspec encodes it ~6x faster than json (100 agents: 0.2 ms instead of 1.2 of the 3 ms a
        # push costs, measured in-process); the page gets it up to 20 times a second
        data = _ENCODER.encode(m.snapshot(history=history))
        if not history:
            self._cache = (m.version, data)
        return data


def _json_default(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


_ENCODER = msgspec.json.Encoder(enc_hook=_json_default)
