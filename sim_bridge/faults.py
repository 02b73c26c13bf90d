"""Fault injection: lossy/delayed channels, per-vehicle fault state, time-scripted fault files.

Packet loss, delay and link cuts are one wrapper, :class:`FaultyChannel`, placed around any
channel (a callable that takes an item); the bridge wraps each link's outgoing and incoming
message paths and, separately, the incoming setpoint stream. There is no second code path for
a lossy link. Randomness comes from a seeded ``np.random.Generator`` per channel, so a run is
deterministic for a given seed and message sequence.

Fault file (TOML or JSON), times in simulated seconds since the bridge started::

    [[event]]
    t = 5.0
    vehicles = [0, 2]        # or "all"
    api_loss = 0.3           # fraction of messages dropped on the API link (both directions)
    api_delay_s = 0.2

    [[event]]
    t = 12.0
    vehicles = "all"
    motor_failure = true

Keys are those of :class:`VehicleFaults` (see docs/sim_bridge.md).
"""

from __future__ import annotations

import heapq
import json
import logging
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np

log = logging.getLogger(__name__)

__all__ = [
    "FaultError",
    "FaultEvent",
    "FaultScript",
    "FaultyChannel",
    "VehicleFaults",
    "load_fault_script",
    "validate_fault_fields",
]

T = TypeVar("T")


class FaultError(ValueError):
    """A fault specification is invalid (names the key and, when known, the file)."""


class FaultyChannel(Generic[T]):
    """Wrap a channel ``sink(item)`` with loss, constant delay and cut, deterministically.

    ``send`` drops an item with probability ``loss`` (or always when ``cut``), else delivers it
    after ``delay_s`` of the injected clock. Delayed items are released by :meth:`pump`, in
    order of due time (FIFO for equal delays).
    """

    def __init__(
        self, sink: Callable[[T], None], rng: np.random.Generator, clock: Callable[[], float]
    ) -> None:
        self.sink = sink
        self.rng = rng
        self.clock = clock
        self.loss = 0.0
        self.delay_s = 0.0
        self.cut = False
        self.sent = 0
        self.dropped = 0
        self._queue: list[tuple[float, int, T]] = []
        self._seq = 0

    @property
    def active(self) -> bool:
        return self.cut or self.loss > 0.0 or self.delay_s > 0.0 or bool(self._queue)

    def send(self, item: T) -> None:
        if self.cut or (self.loss > 0.0 and self.rng.random() < self.loss):
            self.dropped += 1
            return
        self.sent += 1
        if self.delay_s > 0.0:
            self._seq += 1
            heapq.heappush(self._queue, (self.clock() + self.delay_s, self._seq, item))
        else:
            self.sink(item)

    def pump(self, now_s: float) -> None:
        q = self._queue
        while q and q[0][0] <= now_s:
            self.sink(heapq.heappop(q)[2])


@dataclass
class VehicleFaults:
    """Faults currently applied to one vehicle. Defaults = healthy."""

    api_loss: float = 0.0
    api_delay_s: float = 0.0
    gcs_loss: float = 0.0
    gcs_delay_s: float = 0.0
    setpoint_loss: float = 0.0  # incoming SET_POSITION_TARGET_* only
    setpoint_delay_s: float = 0.0
    api_cut: bool = False
    gcs_cut: bool = False
    gps: str = "ok"  # "ok" | "degraded" | "lost"
    gps_noise_m: float | None = None  # override of the configured GPS noise std
    battery: float | None = None  # force remaining charge fraction (battery failsafe)
    motor_failure: bool = False  # vehicle falls and stops answering
    # a failing PX4 pre-arm check (e.g. "ekf2 not ready"): PREARM_CHECK health cleared in
    # SYS_STATUS, ARM refused with TEMPORARILY_REJECTED and PX4's STATUSTEXTs ("" = none)
    prearm_fail: str = ""


_FIELD_TYPES = {f.name: f.type for f in fields(VehicleFaults)}


def validate_fault_fields(spec: dict[str, Any], where: str = "fault") -> dict[str, Any]:
    """Check names and values of a fault update; returns the normalised dict."""
    out: dict[str, Any] = {}
    for key, value in spec.items():
        if key == "link_cut":
            out["api_cut"] = out["gcs_cut"] = _as_bool(value, key, where)
            continue
        if key not in _FIELD_TYPES:
            raise FaultError(
                f"{where}: unknown fault key {key!r} (known: {sorted(_FIELD_TYPES) + ['link_cut']})"
            )
        if key in ("api_cut", "gcs_cut", "motor_failure"):
            out[key] = _as_bool(value, key, where)
        elif key == "prearm_fail":
            if not isinstance(value, str) or len(value) > 40:
                raise FaultError(f"{where}: prearm_fail must be a string of <= 40 characters")
            out[key] = value
        elif key == "gps":
            if value not in ("ok", "degraded", "lost"):
                raise FaultError(f"{where}: gps must be 'ok', 'degraded' or 'lost', not {value!r}")
            out[key] = value
        elif key.endswith("_loss") or key == "battery":
            if value is None and key == "battery":
                out[key] = None
                continue
            v = _as_float(value, key, where)
            if not 0.0 <= v <= 1.0:
                raise FaultError(f"{where}: {key} must be in [0, 1], got {v}")
            out[key] = v
        else:  # delays, noise
            if value is None and key == "gps_noise_m":
                out[key] = None
                continue
            v = _as_float(value, key, where)
            if not 0.0 <= v <= 60.0:
                raise FaultError(f"{where}: {key} must be in [0, 60], got {v}")
            out[key] = v
    return out


def _as_bool(value: Any, key: str, where: str) -> bool:
    if not isinstance(value, bool):
        raise FaultError(f"{where}: {key} must be true/false, got {value!r}")
    return value


def _as_float(value: Any, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise FaultError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class FaultEvent:
    t_s: float
    vehicles: tuple[int, ...] | None  # None = all
    changes: dict[str, Any] = field(default_factory=dict)


@dataclass
class FaultScript:
    """Time-ordered fault events; :meth:`due` pops the events whose time has come."""

    events: list[FaultEvent]
    _next: int = 0

    def due(self, now_s: float) -> list[FaultEvent]:
        out = []
        while self._next < len(self.events) and self.events[self._next].t_s <= now_s:
            out.append(self.events[self._next])
            self._next += 1
        return out


def parse_fault_script(data: dict[str, Any], n_vehicles: int, where: str = "faults") -> FaultScript:
    raw = data.get("event", data.get("events", []))
    if not isinstance(raw, list):
        raise FaultError(f"{where}: 'event' must be a list of tables")
    unknown = set(data) - {"event", "events"}
    if unknown:
        raise FaultError(f"{where}: unknown top-level keys {sorted(unknown)}")
    events = []
    for k, ev in enumerate(raw):
        loc = f"{where}: event[{k}]"
        if not isinstance(ev, dict):
            raise FaultError(f"{loc} must be a table")
        ev = dict(ev)
        t = _as_float(ev.pop("t", None), "t", loc)
        if t < 0:
            raise FaultError(f"{loc}: t must be >= 0")
        veh = ev.pop("vehicles", "all")
        if veh == "all":
            vehicles = None
        elif isinstance(veh, list) and all(
            isinstance(v, int) and not isinstance(v, bool) for v in veh
        ):
            bad = [v for v in veh if not 0 <= v < n_vehicles]
            if bad:
                raise FaultError(f"{loc}: vehicle indices {bad} out of range 0..{n_vehicles - 1}")
            vehicles = tuple(veh)
        else:
            raise FaultError(f'{loc}: vehicles must be "all" or a list of 0-based indices')
        events.append(FaultEvent(t, vehicles, validate_fault_fields(ev, loc)))
    events.sort(key=lambda e: e.t_s)
    return FaultScript(events)


def load_fault_script(path: str | Path, n_vehicles: int) -> FaultScript:
    """Read a TOML (``.toml``) or JSON fault file; errors name the file and the key."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise FaultError(f"{p}: cannot read fault file: {exc}") from exc
    try:
        data = json.loads(text) if p.suffix.lower() == ".json" else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise FaultError(f"{p}: cannot parse fault file: {exc}") from exc
    if not isinstance(data, dict):
        raise FaultError(f"{p}: top level must be a table/object")
    return parse_fault_script(data, n_vehicles, str(p))
