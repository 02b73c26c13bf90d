"""Bridge configuration: one frozen dataclass, validated once, every default defined here."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PX4_DEFAULT_HOME", "BridgeConfig", "ConfigError", "spawn_positions_enu"]

PX4_DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL default (Zurich)


class ConfigError(ValueError):
    """Invalid bridge configuration; the message names the offending key."""


@dataclass(frozen=True)
class BridgeConfig:
    """Everything a :class:`~sim_bridge.bridge.SimBridge` needs.

    Ports: vehicle ``i`` (0-based, MAVLink sysid ``1 + i``) binds its API link on
    ``api_bind_base + i`` (0 = an ephemeral port) and sends to
    ``remote_addr:(base_port + i)``; its GCS link binds ``gcs_bind_base + i`` and sends to
    ``remote_addr:gcs_port`` (``gcs_port = 0`` disables the GCS links).

    ``first_id`` (default 0) lets several bridges share one swarm: vehicle ``i`` of this bridge is
    the swarm's vehicle ``first_id + i`` - MAVLink sysid ``first_id + i + 1``, ports
    ``base_port + first_id + i`` (and the bind bases likewise), ground-truth ``id``
    ``first_id + i``, and the ``grid`` / ``random`` spawn point of that global id in a swarm of
    ``swarm_vehicles`` (default ``first_id + vehicles``; give every bridge the swarm's total and
    bridges of ids 0..k-1 and k..n-1 spawn exactly as one bridge of n). Fault scripts and
    per-vehicle overrides address this bridge's vehicles by their local index ``i``.

    ``spawn`` is ``"grid"``, ``"random"``, a path to a JSON/CSV file of ENU positions, or an
    array-like of shape (N, 2) or (N, 3): east, north[, up] metres about ``home`` (up is
    ignored: vehicles spawn on the ground).
    """

    vehicles: int = 1
    base_port: int = 14540
    gcs_port: int = 14550
    api_bind_base: int = 14580
    gcs_bind_base: int = 18570
    bind_addr: str = "127.0.0.1"
    remote_addr: str = "127.0.0.1"
    home: tuple[float, float, float] = PX4_DEFAULT_HOME  # lat deg, lon deg, alt AMSL m
    spawn: Any = "grid"
    spacing_m: float = 3.0
    seed: int = 0
    physics_rate_hz: float = 250.0
    tick_rate_hz: float = (
        100.0  # loop wake-ups (telemetry resolution); physics sub-steps in between
    )
    commander_rate_hz: float = (
        20.0  # PX4 commander/navigator rate order; failsafe timing resolution
    )
    rate_scale: float = 1.0  # multiplies every default telemetry rate except HEARTBEAT
    stream_rates_hz: dict[str, float] = field(default_factory=dict)  # e.g. {"ATTITUDE": 50}
    time_scale: float = 1.0  # simulated seconds per wall-clock second
    # Elastic clock: if the loop wakes more than max_lag_s late (host overload), simulated time
    # stalls instead of jumping. None (default) = stay aligned with the wall clock, which is what
    # wall-clock peers (agents) need; tests that own every peer set e.g. 0.25.
    max_lag_s: float | None = None
    params: dict[str, float] = field(default_factory=dict)  # PX4 parameter overrides (all vehicles)
    dynamics: dict[str, Any] = field(
        default_factory=dict
    )  # DynamicsParams overrides (all vehicles)
    vehicle_dynamics: dict[int, dict[str, Any]] = field(
        default_factory=dict
    )  # per-vehicle overrides
    gps_noise_m: float = 0.05  # GPS position error std (Gauss-Markov), metres
    gps_noise_corr_s: float = 2.0
    faults_file: str | None = None
    truth_port: int = 0  # 0 = no ground-truth stream destination (subscribe still possible)
    truth_addr: str = "127.0.0.1"
    truth_bind_port: int | None = None  # control/subscribe socket; None = ephemeral when truth used
    truth_rate_hz: float = 50.0
    signing_key: bytes | None = None  # 32 bytes: sign outgoing and verify incoming
    signing_required: bool = False  # MAV_SIGN_CFG 2: refuse unsigned (MAVSDK cannot sign!)
    gcs_link: bool = True
    first_id: int = 0  # the swarm's id of this bridge's vehicle 0 (several bridges, one swarm)
    swarm_vehicles: int | None = None  # the whole swarm's size, for the spawn layout

    def __post_init__(self) -> None:
        def need(cond: bool, key: str, msg: str) -> None:
            if not cond:
                raise ConfigError(f"{key}: {msg}")

        need(
            isinstance(self.vehicles, int) and 1 <= self.vehicles <= 2000,
            "vehicles",
            "must be 1..2000",
        )
        for key in ("base_port", "gcs_port", "api_bind_base", "gcs_bind_base", "truth_port"):
            v = getattr(self, key)
            need(isinstance(v, int) and 0 <= v <= 65535, key, "must be a port number 0..65535")
        need(
            isinstance(self.first_id, int) and not isinstance(self.first_id, bool)
            and 0 <= self.first_id and self.first_id + self.vehicles <= 255,
            "first_id",
            "must be an integer >= 0 with first_id + vehicles <= 255 (MAVLink sysids 1..255)",
        )
        need(
            self.swarm_vehicles is None or (
                isinstance(self.swarm_vehicles, int) and not isinstance(self.swarm_vehicles, bool)
                and self.first_id + self.vehicles <= self.swarm_vehicles <= 255),
            "swarm_vehicles",
            "must be an integer with first_id + vehicles <= swarm_vehicles <= 255",
        )
        need(
            self.api_bind_base == 0 or self.api_bind_base + self.first_id + self.vehicles <= 65536,
            "api_bind_base",
            "too high for N",
        )
        need(
            self.base_port == 0 or self.base_port + self.first_id + self.vehicles <= 65536,
            "base_port",
            "too high for N",
        )
        need(
            len(self.home) == 3 and all(math.isfinite(float(x)) for x in self.home),
            "home",
            "LAT,LON,ALT finite",
        )
        need(
            -90 <= self.home[0] <= 90 and -180 <= self.home[1] <= 180,
            "home",
            "lat/lon out of range",
        )
        for key in (
            "spacing_m",
            "physics_rate_hz",
            "tick_rate_hz",
            "commander_rate_hz",
            "rate_scale",
            "time_scale",
            "truth_rate_hz",
            "gps_noise_corr_s",
        ):
            v = float(getattr(self, key))
            need(math.isfinite(v) and v > 0, key, "must be a positive number")
        need(
            self.max_lag_s is None or (math.isfinite(self.max_lag_s) and self.max_lag_s > 0),
            "max_lag_s",
            "must be None or a positive number",
        )
        need(
            math.isfinite(self.gps_noise_m) and self.gps_noise_m >= 0, "gps_noise_m", "must be >= 0"
        )
        need(
            self.tick_rate_hz <= self.physics_rate_hz, "tick_rate_hz", "must be <= physics_rate_hz"
        )
        for name, hz in self.stream_rates_hz.items():
            need(
                math.isfinite(float(hz)) and float(hz) >= 0,
                f"stream_rates_hz.{name}",
                "must be >= 0",
            )
        if self.signing_key is not None:
            need(
                isinstance(self.signing_key, (bytes, bytearray)) and len(self.signing_key) == 32,
                "signing_key",
                "must be 32 bytes",
            )
        need(
            not self.signing_required or self.signing_key is not None,
            "signing_required",
            "needs signing_key",
        )

    @property
    def physics_dt_s(self) -> float:
        return 1.0 / self.physics_rate_hz


def spawn_positions_enu(cfg: BridgeConfig) -> np.ndarray:
    """Spawn points of all vehicles, (N, 3) ENU metres about ``cfg.home`` (up = 0)."""
    n = cfg.vehicles
    s = cfg.spawn
    # grid / random: the points of ids k..k+n-1 in the layout of the whole swarm (total vehicles)
    k = cfg.first_id
    total = cfg.swarm_vehicles if cfg.swarm_vehicles is not None else k + n
    if isinstance(s, str) and s == "grid":
        cols = math.ceil(math.sqrt(total))
        idx = np.arange(k, k + n)
        pts = np.stack([(idx % cols) * cfg.spacing_m, (idx // cols) * cfg.spacing_m], axis=1)
    elif isinstance(s, str) and s == "random":
        rng = np.random.default_rng(cfg.seed + 7919)
        side = cfg.spacing_m * math.ceil(math.sqrt(total))
        pts = rng.uniform(0.0, side, size=(total, 2))[k:k + n]
    elif isinstance(s, (str, Path)):
        pts = _read_spawn_file(Path(s))
    else:
        pts = np.asarray(s, dtype=float)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3) or pts.shape[0] != n:
        raise ConfigError(f"spawn: need shape ({n}, 2) or ({n}, 3) ENU metres, got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ConfigError("spawn: positions must be finite")
    out = np.zeros((n, 3))
    out[:, :2] = pts[:, :2]
    return out


def _read_spawn_file(p: Path) -> np.ndarray:
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"spawn: cannot read {p}: {exc}") from exc
    try:
        if p.suffix.lower() == ".json":
            return np.asarray(json.loads(text), dtype=float)
        rows = [r for r in csv.reader(text.splitlines()) if r and not r[0].lstrip().startswith("#")]
        return np.asarray([[float(x) for x in r] for r in rows], dtype=float)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"spawn: {p}: not a list of [east, north(, up)] numbers: {exc}") from exc
