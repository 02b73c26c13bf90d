"""``flockctl swarm --faults FILE``: the fault file, split between sim_bridge and the runner.

One TOML (or JSON) file holds both sides::

    [[event]]              # sim_bridge's vehicle faults (docs/sim_bridge.md), timed by ``t``:
    t = 10.0               #   simulated seconds since sim_bridge started - passed to sim_bridge
    vehicles = [1]
    api_loss = 0.3

    [[event]]              # the same faults timed by ``t_flock`` (s since the flocking epoch t0):
    t_flock = 30.0         #   applied by the runner over sim_bridge's control socket
    vehicles = [4]
    api_cut = true

    [[agent_event]]        # agent-side events, timed by ``t_flock``
    t_flock = 30.0
    agents = [4]           # or "all"
    action = "kill"        # kill (SIGKILL) | restart | mute (stop its Zenoh traffic) | unmute
                           # | land (LAND to that agent) | join (start the agent of a reserve)

    [[agent_event]]        # faults of the agents' Zenoh receive path (transport/faults.py)
    t_flock = 20.0
    agents = "all"
    action = "zenoh"
    zenoh_loss = 0.3       # fraction of received payloads dropped (0 heals)
    zenoh_delay_s = 0.2    # every received payload delayed (0 heals)
    zenoh_jitter_s = 0.1   # and a further uniform(0, jitter) (0 heals)
    zenoh_burst_every_s = 4.0   # every 4 s the path stalls (0 heals) ...
    zenoh_burst_min_s = 0.5     # ... for uniform(min, max) s, then delivers all it held at once
    zenoh_burst_max_s = 1.5

    [[agent_event]]        # a partition: each group drops the other groups' states and p(0)
    t_flock = 30.0
    action = "partition"
    groups = [[0, 1, 2], [3, 4, 5]]

    [[agent_event]]
    t_flock = 45.0
    action = "heal"        # the partition ends

    [[hostile]]            # a hostile Zenoh client with no keys (flockctl/hostile.py)
    t_flock = 20.0
    duration_s = 20.0
    rate_hz = 10.0
    attacks = ["garbage", "nan", "impersonate", "forged_command", "wrong_key", "forged_epoch"]
    impersonate = 0        # the id it claims
    near = 1               # its fake position: 0.3 m from this agent

Pure: parsing and validation only; errors name the file and the key (``FaultFileError``).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flockctl.errors import ConfigError

ACTIONS = ("kill", "restart", "mute", "unmute", "land", "join", "zenoh", "partition", "heal")
ATTACKS = ("garbage", "nan", "impersonate", "forged_command", "wrong_key", "forged_epoch")


class FaultFileError(ConfigError):
    """A fault file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class AgentEvent:
    t_flock_s: float
    agents: tuple[int, ...] | None  # None = all
    action: str
    zenoh_loss: float | None = None  # action "zenoh": None = unchanged
    zenoh_delay_s: float | None = None
    zenoh_extra: tuple[tuple[str, float], ...] = ()  # action "zenoh": jitter and stalls, as BusFaults keys
    groups: tuple[tuple[int, ...], ...] = ()  # action "partition"


@dataclass(frozen=True)
class HostileSpec:
    """A hostile node (``[[hostile]]``): from ``t_flock_s`` for ``duration_s`` it sends, at
    ``rate_hz`` rounds a second, one payload of each of its ``attacks``."""

    t_flock_s: float
    duration_s: float
    rate_hz: float = 10.0
    attacks: tuple[str, ...] = ATTACKS
    impersonate: int = 0
    near: int = 1


@dataclass(frozen=True)
class VehicleEvent:
    """A sim_bridge fault applied by the runner at ``t_flock_s`` (``changes`` as in sim_bridge)."""

    t_flock_s: float
    vehicles: tuple[int, ...] | None
    changes: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FaultPlan:
    bridge: dict[str, Any]  # what sim_bridge gets ({"event": [...]} with ``t`` timing), may be empty
    vehicle_events: tuple[VehicleEvent, ...]  # sorted by time
    agent_events: tuple[AgentEvent, ...]  # sorted by time
    hostile: tuple[HostileSpec, ...] = ()

    @property
    def bus_faults(self) -> bool:
        """Whether the agents need their bus fault file (zenoh / partition events)."""
        return any(e.action in ("zenoh", "partition", "heal") for e in self.agent_events)


#: action "zenoh": fault-file key -> (BusFaults key, upper bound)
_ZENOH_EXTRA = {"zenoh_jitter_s": ("jitter_s", 10.0), "zenoh_burst_every_s": ("burst_every_s", 3600.0),
                "zenoh_burst_min_s": ("burst_min_s", 60.0), "zenoh_burst_max_s": ("burst_max_s", 60.0)}


def _ids(value: Any, n: int, key: str, where: str) -> tuple[int, ...] | None:
    if value == "all":
        return None
    if isinstance(value, list) and value and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        bad = [v for v in value if not 0 <= v < n]
        if bad:
            raise FaultFileError(f"{where}: {key} {bad} out of range 0..{n - 1}")
        return tuple(value)
    raise FaultFileError(f'{where}: {key} must be "all" or a list of vehicle ids, got {value!r}')


def _time(value: Any, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise FaultFileError(f"{where}: {key} must be a finite number >= 0, got {value!r}")
    return float(value)


def parse_fault_plan(data: dict[str, Any], n_vehicles: int, where: str = "faults") -> FaultPlan:
    """Split a parsed fault file; ``n_vehicles`` counts the reserve too."""
    unknown = set(data) - {"event", "events", "agent_event", "hostile"}
    if unknown:
        raise FaultFileError(f"{where}: unknown top-level keys {sorted(unknown)}"
                             " (expected event, agent_event, hostile)")
    raw = data.get("event", data.get("events", []))
    if not isinstance(raw, list):
        raise FaultFileError(f"{where}: 'event' must be a list of tables")
    bridge, vehicle_events = [], []
    for k, ev in enumerate(raw):
        loc = f"{where}: event[{k}]"
        if not isinstance(ev, dict):
            raise FaultFileError(f"{loc} must be a table")
        if "t_flock" in ev:
            if "t" in ev:
                raise FaultFileError(f"{loc}: give t (sim_bridge time) or t_flock, not both")
            ev = dict(ev)
            t = _time(ev.pop("t_flock"), "t_flock", loc)
            vehicles = _ids(ev.pop("vehicles", "all"), n_vehicles, "vehicles", loc)
            if not ev:
                raise FaultFileError(f"{loc}: no fault to apply")
            from sim_bridge.faults import FaultError, validate_fault_fields

            try:
                validate_fault_fields(dict(ev), loc)  # sim_bridge's own rules, checked up front
            except FaultError as exc:
                raise FaultFileError(str(exc)) from None
            vehicle_events.append(VehicleEvent(t, vehicles, ev))
        else:
            bridge.append(ev)  # sim_bridge validates its own events (and names the key)
    agent_events = []
    raw_a = data.get("agent_event", [])
    if not isinstance(raw_a, list):
        raise FaultFileError(f"{where}: 'agent_event' must be a list of tables")
    for k, ev in enumerate(raw_a):
        loc = f"{where}: agent_event[{k}]"
        if not isinstance(ev, dict):
            raise FaultFileError(f"{loc} must be a table")
        action = ev.get("action")
        if action not in ACTIONS:
            raise FaultFileError(f"{loc}: action must be one of {', '.join(ACTIONS)}, got {action!r}")
        allowed = {"t_flock", "agents", "action"} | (
            {"zenoh_loss", "zenoh_delay_s", *_ZENOH_EXTRA} if action == "zenoh" else
            {"groups"} if action == "partition" else set())
        extra = set(ev) - allowed
        if extra:
            raise FaultFileError(f"{loc}: unknown keys {sorted(extra)} for action {action!r}"
                                 f" (expected {', '.join(sorted(allowed))})")
        if "t_flock" not in ev:
            raise FaultFileError(f"{loc}: t_flock (s since the flocking epoch) is required")
        extra_fields: dict[str, Any] = {}
        if action == "zenoh":
            if not {"zenoh_loss", "zenoh_delay_s", *_ZENOH_EXTRA} & set(ev):
                raise FaultFileError(f"{loc}: action 'zenoh' needs zenoh_loss, zenoh_delay_s, zenoh_jitter_s "
                                     "and/or zenoh_burst_*")
            extra_fields["zenoh_extra"] = tuple(
                (key, _bounded(ev[name], name, 0.0, hi, loc)) for name, (key, hi) in _ZENOH_EXTRA.items()
                if name in ev)
            if "zenoh_loss" in ev:
                extra_fields["zenoh_loss"] = _bounded(ev["zenoh_loss"], "zenoh_loss", 0.0, 1.0, loc)
            if "zenoh_delay_s" in ev:
                extra_fields["zenoh_delay_s"] = _bounded(ev["zenoh_delay_s"], "zenoh_delay_s", 0.0, 10.0, loc)
        elif action == "partition":
            extra_fields["groups"] = _groups(ev.get("groups"), n_vehicles, loc)
        agent_events.append(AgentEvent(_time(ev["t_flock"], "t_flock", loc),
                                       _ids(ev.get("agents", "all"), n_vehicles, "agents", loc), action,
                                       **extra_fields))
    raw_h = data.get("hostile", [])
    if not isinstance(raw_h, list):
        raise FaultFileError(f"{where}: 'hostile' must be a list of tables ([[hostile]])")
    hostile = tuple(_hostile(h, n_vehicles, f"{where}: hostile[{k}]") for k, h in enumerate(raw_h))
    return FaultPlan({"event": bridge} if bridge else {},
                     tuple(sorted(vehicle_events, key=lambda e: e.t_flock_s)),
                     tuple(sorted(agent_events, key=lambda e: e.t_flock_s)), hostile)


def _bounded(value: Any, key: str, lo: float, hi: float, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or not lo <= value <= hi:
        raise FaultFileError(f"{where}: {key} must be a number in [{lo:g}, {hi:g}], got {value!r}")
    return float(value)


def _groups(value: Any, n: int, where: str) -> tuple[tuple[int, ...], ...]:
    if not isinstance(value, list) or len(value) < 2 or not all(isinstance(g, list) and g for g in value):
        raise FaultFileError(f"{where}: groups must be a list of at least two non-empty lists of ids,"
                             f" got {value!r}")
    groups = tuple(_ids(g, n, "groups", where) or () for g in value)
    flat = [i for g in groups for i in g]
    if len(flat) != len(set(flat)):
        raise FaultFileError(f"{where}: groups overlap: {value!r}")
    return groups


def _hostile(h: Any, n: int, where: str) -> HostileSpec:
    if not isinstance(h, dict):
        raise FaultFileError(f"{where} must be a table")
    allowed = {"t_flock", "duration_s", "rate_hz", "attacks", "impersonate", "near"}
    extra = set(h) - allowed
    if extra:
        raise FaultFileError(f"{where}: unknown keys {sorted(extra)} (expected {', '.join(sorted(allowed))})")
    for key in ("t_flock", "duration_s"):
        if key not in h:
            raise FaultFileError(f"{where}: {key} is required")
    attacks = h.get("attacks", list(ATTACKS))
    if not isinstance(attacks, list) or not attacks or any(a not in ATTACKS for a in attacks):
        raise FaultFileError(f"{where}: attacks must be a non-empty list of {', '.join(ATTACKS)},"
                             f" got {attacks!r}")
    ids = {}
    for key, default in (("impersonate", 0), ("near", 1)):
        v = h.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < n:
            raise FaultFileError(f"{where}: {key} must be a vehicle id 0..{n - 1}, got {v!r}")
        ids[key] = v
    return HostileSpec(_time(h["t_flock"], "t_flock", where),
                       _bounded(h["duration_s"], "duration_s", 0.1, 3600.0, where),
                       _bounded(h.get("rate_hz", 10.0), "rate_hz", 0.1, 1000.0, where),
                       tuple(attacks), ids["impersonate"], ids["near"])


def load_fault_plan(path: str | Path, n_vehicles: int) -> FaultPlan:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise FaultFileError(f"{p}: cannot read fault file: {exc}") from exc
    try:
        data = json.loads(text) if p.suffix.lower() == ".json" else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise FaultFileError(f"{p}: cannot parse fault file: {exc}") from exc
    if not isinstance(data, dict):
        raise FaultFileError(f"{p}: top level must be a table")
    return parse_fault_plan(data, n_vehicles, str(p))
