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

ACTIONS = ("kill", "restart", "mute", "unmute", "land", "join")


class FaultFileError(ConfigError):
    """A fault file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class AgentEvent:
    t_flock_s: float
    agents: tuple[int, ...] | None  # None = all
    action: str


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
    unknown = set(data) - {"event", "events", "agent_event"}
    if unknown:
        raise FaultFileError(f"{where}: unknown top-level keys {sorted(unknown)}"
                             " (expected event, agent_event)")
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
        extra = set(ev) - {"t_flock", "agents", "action"}
        if extra:
            raise FaultFileError(f"{loc}: unknown keys {sorted(extra)} (expected t_flock, agents, action)")
        if "t_flock" not in ev:
            raise FaultFileError(f"{loc}: t_flock (s since the flocking epoch) is required")
        action = ev.get("action")
        if action not in ACTIONS:
            raise FaultFileError(f"{loc}: action must be one of {', '.join(ACTIONS)}, got {action!r}")
        agent_events.append(AgentEvent(_time(ev["t_flock"], "t_flock", loc),
                                       _ids(ev.get("agents", "all"), n_vehicles, "agents", loc), action))
    return FaultPlan({"event": bridge} if bridge else {},
                     tuple(sorted(vehicle_events, key=lambda e: e.t_flock_s)),
                     tuple(sorted(agent_events, key=lambda e: e.t_flock_s)))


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
