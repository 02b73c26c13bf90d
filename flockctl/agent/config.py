"""Agent configuration: one TOML file per swarm (every agent reads the same), typed and validated.

Layout (see ``configs/swarm.toml``)::

    [swarm]    name, datum_lat_deg, datum_lon_deg, datum_alt_m     the shared frame
    [agent]    AgentParams: altitude, rates, law, timeouts
    [model]    flockctl.model.ModelParams (the paper's law)
    [field]    flockctl.model.field.FieldParams (the field-stable law)
    [nav]      flockctl.model.navigation.NavParams (how commands are flown: goto cruise, ramps)
    [safety]   SafetyParams
    [zenoh]    flockctl.transport.ZenohConfig
    [link]     flockctl.autopilot.LinkOptions (ids, rates, setpoint bounds)
    [preflight] flockctl.preflight.PreflightParams (checklist thresholds; run at start-up)

The frame is ENU (x east, y north, z up) about the datum; the flocking is horizontal (2D) at
``agent.altitude_m`` above the datum unless ``agent.dim = 3``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from flockctl.errors import ConfigError, ParameterError
from flockctl.frames import Datum
from flockctl.model import ModelParams

LAWS = ("field", "position", "nothreshold")


def _positive(obj: Any, *names: str, allow_zero: bool = False) -> None:
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ParameterError(name, f"must be a finite number, got {v!r}")
        if v < 0 or (v == 0 and not allow_zero):
            raise ParameterError(name, f"must be {'>=' if allow_zero else '>'} 0, got {v!r}")


@dataclass(frozen=True)
class SwarmParams:
    """The swarm's name (Zenoh key space ``flock/<name>/...``) and the shared frame's datum."""

    name: str = "demo"
    datum_lat_deg: float = 47.397742  # PX4 SITL's default home (Zurich)
    datum_lon_deg: float = 8.545594
    datum_alt_m: float = 488.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or any(c in self.name for c in "/*$?#"):
            raise ParameterError("name", f"must be a non-empty key segment, got {self.name!r}")
        try:
            self.datum
        except (ValueError, TypeError) as exc:
            text = str(exc)  # name the key the datum refused (lat, lon or alt)
            name = next((f"datum_{k}" for k in ("lon_deg", "alt_m", "lat_deg") if k in text),
                        "datum_lat_deg")
            raise ParameterError(name, text) from None

    @property
    def datum(self) -> Datum:
        return Datum(self.datum_lat_deg, self.datum_lon_deg, self.datum_alt_m)


@dataclass(frozen=True)
class AgentParams:
    """How one agent flies (shared by the swarm)."""

    law: str = "field"  # field | position | nothreshold (the paper's laws, for research)
    dim: int = 2  # 2: horizontal flocking at altitude_m; 3: full 3D
    altitude_m: float = 10.0  # flocking altitude above the datum altitude (ENU z)
    altitude_gain_s: float = 0.8  # vertical velocity = gain x altitude error (1/s)
    control_rate_hz: float = 20.0
    publish_rate_hz: float = 20.0  # own state on the bus
    neighbor_timeout_s: float = 1.5  # a neighbour not heard of for this long is dropped
    fix_timeout_s: float = 1.0  # own position older than this -> brake (zero velocity)
    fix_lost_hold_s: float = 3.0  # ... and still lost after this -> PX4 Hold
    link_timeout_s: float = 5.0  # no autopilot HEARTBEAT for this long -> link lost: passive
    link_lost_exit_s: float = 30.0  # ... and not back after this long -> the agent exits
    max_auto_resumes: int = 3  # re-enter OFFBOARD after *our own* stream gap, at most this often
    offboard_retries: int = 3  # a refused OFFBOARD request is retried this often (1 s apart, stream on), then Hold
    stale_neighbors_hold_s: float = 3.0  # flocking with neighbours known, then none for this long -> hold
    # flock loss (a partition, most likely): this share of the flying members silent at once ->
    # brake where we are (0: off), for at most flock_loss_hold_s, then PX4 Hold (orphans.py)
    flock_loss_fraction: float = 0.5
    flock_loss_hold_s: float = 30.0
    takeoff_timeout_s: float = 40.0
    hover_gain_s: float = 0.8  # position hold before the epoch: v = gain x (p_hold - p)
    connect_timeout_s: float = 30.0
    migrate_east_m_s: float = 0.0
    migrate_north_m_s: float = 0.0
    state_dir: str = ""  # where p(0) is persisted ("" = ~/.local/state/flockctl)
    record_dir: str = ""  # flight records ("" = no record)
    set_px4_params: bool = True  # set COM_OBL_RC_ACT=5 (offboard loss -> Hold) if not so
    # field law: each pair's alignment reference taken when the pair meets (a late joiner, a
    # replacement merges); false = the paper's global p_j(0) - p_i(0) (docs/agent.md, join and leave)
    pair_reference: bool = True
    join_speed_m_s: float = 2.0  # a late joiner with no member within 0.8 r flies to the nearest (0: off)

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise ParameterError("law", f"must be one of {', '.join(LAWS)}, got {self.law!r}")
        if self.dim not in (2, 3):
            raise ParameterError("dim", f"must be 2 or 3, got {self.dim!r}")
        _positive(self, "altitude_m", "altitude_gain_s", "control_rate_hz", "publish_rate_hz",
                  "neighbor_timeout_s", "fix_timeout_s", "fix_lost_hold_s", "link_timeout_s", "link_lost_exit_s", "stale_neighbors_hold_s", "flock_loss_hold_s",
                  "takeoff_timeout_s", "hover_gain_s", "connect_timeout_s")
        _positive(self, "join_speed_m_s", allow_zero=True)
        if isinstance(self.flock_loss_fraction, bool) or not isinstance(self.flock_loss_fraction, (int, float)) \
                or not 0.0 <= self.flock_loss_fraction <= 1.0:
            raise ParameterError("flock_loss_fraction", f"must be within 0..1 (0: off), got {self.flock_loss_fraction!r}")
        if isinstance(self.max_auto_resumes, bool) or not isinstance(self.max_auto_resumes, int) \
                or not 0 <= self.max_auto_resumes <= 100:
            raise ParameterError("max_auto_resumes", f"must be an integer 0..100, got {self.max_auto_resumes!r}")
        if isinstance(self.offboard_retries, bool) or not isinstance(self.offboard_retries, int) \
                or not 0 <= self.offboard_retries <= 10:
            raise ParameterError("offboard_retries", f"must be an integer 0..10, got {self.offboard_retries!r}")
        if self.control_rate_hz < 2 or self.control_rate_hz > 200:
            raise ParameterError("control_rate_hz", "must be within 2..200 Hz")
        for name in ("migrate_east_m_s", "migrate_north_m_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or abs(v) > 10:
                raise ParameterError(name, f"must be finite and within +-10 m/s, got {v!r}")


@dataclass(frozen=True)
class SafetyParams:
    """The safety layer, separate from the flocking law (all on measured positions)."""

    max_speed_m_s: float = 3.0  # horizontal setpoint bound
    max_vertical_speed_m_s: float = 1.0
    max_accel_m_s2: float = 2.5  # setpoint rate limit
    min_altitude_m: float = 3.0  # above the datum altitude, while flocking
    max_altitude_m: float = 60.0
    geofence_radius_m: float = 300.0  # horizontal circle about the datum
    geofence_margin_m: float = 15.0  # soft zone: outward velocity braked to 0 at the edge
    geofence_action: str = "hold"  # past the edge (hard): hold | rtl | land
    guard_distance_m: float = 1.2  # last-resort separation guard: repel inside this distance
    guard_gain_s: float = 2.0  # repulsion speed per metre of intrusion (1/s)
    breach_distance_m: float = 0.6  # closer than this: drop the law's command, only repel
    # aged positions (docs/agent.md, "Separation on aged positions"): a neighbour's position
    # measured ``a`` s ago is at most max_speed_m_s x a from where it was, and at most
    # (nbr_speed_error_m_s x a + nbr_accel_m_s2 x a^2 / 2) from where its own recent velocity
    # takes it; the guard acts on the larger of the two lower bounds of the true distance.
    nbr_accel_m_s2: float = 2.5  # bound on a neighbour's acceleration (every agent's setpoint rate limit)
    nbr_speed_error_m_s: float = 0.3  # error of a velocity estimated from a neighbour's positions
    max_position_age_s: float = 2.0  # older ages (and NaN) count as this: the keep-out stops growing
    # stopping room: moving towards a neighbour at u m/s, the approach is removed from
    # u x (stop_lag_s + tick) + u^2 / (2 max_accel_m_s2) further out (the vehicle's velocity lags
    # its setpoint by about stop_lag_s: sim_bridge's PX4-like response ~0.4 s)
    stop_lag_s: float = 0.4

    def __post_init__(self) -> None:
        _positive(self, "max_speed_m_s", "max_vertical_speed_m_s", "max_accel_m_s2",
                  "geofence_radius_m", "guard_distance_m", "guard_gain_s", "breach_distance_m",
                  "max_position_age_s")
        _positive(self, "nbr_accel_m_s2", "nbr_speed_error_m_s", "stop_lag_s", allow_zero=True)
        _positive(self, "min_altitude_m", "geofence_margin_m", allow_zero=True)
        if self.max_altitude_m <= self.min_altitude_m:
            raise ParameterError("max_altitude_m", "must be above min_altitude_m")
        if self.geofence_action not in ("hold", "rtl", "land"):
            raise ParameterError("geofence_action", f"must be hold, rtl or land, got {self.geofence_action!r}")
        if self.geofence_margin_m >= self.geofence_radius_m:
            raise ParameterError("geofence_margin_m", "must be smaller than geofence_radius_m")
        if self.breach_distance_m >= self.guard_distance_m:
            raise ParameterError("breach_distance_m", "must be smaller than guard_distance_m")


AUTOPILOTS = ("sim_bridge", "px4")


@dataclass(frozen=True)
class SitlParams:
    """``[sitl]``: what ``flockctl swarm`` flies (agents ignore it; docs/px4_sitl.md).

    ``autopilot``: ``sim_bridge`` (the built-in simulator) or ``px4`` (real PX4 SITL instances
    from ``px4_build``, a PX4 SITL build folder, relative to the config file; empty: the
    ``FLOCKCTL_PX4_BUILD`` environment variable). ``px4_params``: PX4 parameters every instance
    gets at boot (name -> number).
    """

    autopilot: str = "sim_bridge"
    px4_build: str = ""
    px4_params: Any = None  # {NAME: number}

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise ParameterError("autopilot", f"must be one of {', '.join(AUTOPILOTS)}, "
                                 f"not {self.autopilot!r}")
        params = {} if self.px4_params is None else self.px4_params
        if not isinstance(params, dict):
            raise ParameterError("px4_params", "must be a table of PX4 parameter = number")
        for name, value in params.items():
            if not (isinstance(name, str) and name.isupper() and name.replace("_", "").isalnum()):
                raise ParameterError("px4_params", f"{name!r} is not a PX4 parameter name")
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                raise ParameterError("px4_params", f"{name} must be a finite number, not {value!r}")
        object.__setattr__(self, "px4_params", dict(params))


@dataclass(frozen=True)
class AgentConfig:
    """Everything an agent needs; ``agent_id`` and the MAVLink URL come from the command line."""

    swarm: SwarmParams = field(default_factory=SwarmParams)
    agent: AgentParams = field(default_factory=AgentParams)
    model: ModelParams = field(default_factory=ModelParams)
    field_: Any = None  # FieldParams (set in __post_init__; TOML section [field])
    safety: SafetyParams = field(default_factory=SafetyParams)
    zenoh: Any = None  # ZenohConfig
    link: Any = None  # LinkOptions
    preflight: Any = None  # flockctl.preflight.PreflightParams
    nav: Any = None  # NavParams (TOML section [nav]); every agent of a swarm must use the same
    security: Any = None  # flockctl.security.SecurityParams (TOML section [security])
    sitl: SitlParams = field(default_factory=SitlParams)  # [sitl]: flockctl swarm only

    def __post_init__(self) -> None:
        from flockctl.autopilot import LinkOptions
        from flockctl.model.field import FieldParams
        from flockctl.model.navigation import NavParams
        from flockctl.preflight import PreflightParams
        from flockctl.security import SecurityParams
        from flockctl.transport import ZenohConfig

        if self.preflight is None:
            object.__setattr__(self, "preflight", PreflightParams())
        if self.security is None:
            object.__setattr__(self, "security", SecurityParams())

        if self.field_ is None:
            object.__setattr__(self, "field_", FieldParams())
        if self.nav is None:
            object.__setattr__(self, "nav", NavParams())
        if self.zenoh is None:
            object.__setattr__(self, "zenoh", ZenohConfig())
        if self.link is None:
            object.__setattr__(self, "link", LinkOptions(**LINK_DEFAULTS,
                max_horizontal_speed_m_s=self.safety.max_speed_m_s,
                max_vertical_speed_m_s=self.safety.max_vertical_speed_m_s,
                setpoint_rate_hz=self.agent.control_rate_hz))

    @property
    def model_params(self) -> ModelParams:
        """The law the flocking model runs (``field`` runs the paper's position law inside)."""
        law = "position" if self.agent.law == "field" else self.agent.law
        return self.model.with_(model=law)

    def with_(self, **changes: Any) -> AgentConfig:
        return replace(self, **changes)


# The agent's own link defaults (on top of LinkOptions'): a stream gap shorter than PX4's
# COM_OF_LOSS_T (1 s) re-sends the last setpoint rather than switching to Hold.
LINK_DEFAULTS = {"setpoint_timeout_s": 1.0}

SECTIONS = ("swarm", "agent", "model", "field", "safety", "zenoh", "link", "nav", "preflight",
            "security", "sitl")


def load_agent_config(path: str | Path | None, **agent_overrides: Any) -> AgentConfig:
    """Load and validate a swarm/agent TOML file (None: embedded defaults)."""
    from flockctl.autopilot import LinkOptions
    from flockctl.config import build, load_toml
    from flockctl.model.field import FieldParams
    from flockctl.security import SecurityParams
    from flockctl.transport import ZenohConfig

    data: dict[str, Any] = {}
    file = None
    if path is not None:
        file = str(path)
        data = load_toml(path)
        unknown = sorted(set(data) - set(SECTIONS))
        if unknown:
            raise ConfigError(f"unknown section (expected one of: {', '.join(SECTIONS)})",
                              key=unknown[0], file=file)
        for sec in SECTIONS:
            if sec in data and not isinstance(data[sec], dict):
                raise ConfigError(f"expected a table [{sec}], got {data[sec]!r}", key=sec, file=file)
    swarm = build(SwarmParams, data.get("swarm", {}), section="swarm", file=file)
    agent = build(AgentParams, data.get("agent", {}), section="agent", file=file)
    if agent_overrides:
        try:
            agent = replace(agent, **{k: v for k, v in agent_overrides.items() if v is not None})
        except ParameterError as exc:
            raise ConfigError(str(exc), key="agent." + exc.name) from None
    model = build(ModelParams, data.get("model", {}), section="model", file=file)
    fld = build(FieldParams, data.get("field", {}), section="field", file=file)
    from flockctl.model.navigation import NavParams

    nav = build(NavParams, data.get("nav", {}), section="nav", file=file)
    safety = build(SafetyParams, data.get("safety", {}), section="safety", file=file)
    zen = build(ZenohConfig, data.get("zenoh", {}), section="zenoh", file=file)
    link_tab = {**LINK_DEFAULTS, **data.get("link", {})}
    link_tab.setdefault("max_horizontal_speed_m_s", safety.max_speed_m_s)
    link_tab.setdefault("max_vertical_speed_m_s", safety.max_vertical_speed_m_s)
    link_tab.setdefault("setpoint_rate_hz", agent.control_rate_hz)  # the stream follows the loop
    link = build(LinkOptions, link_tab, section="link", file=file, skip=("clock", "message_rates_hz"))
    from flockctl.preflight import PreflightParams

    pre = build(PreflightParams, data.get("preflight", {}), section="preflight", file=file)
    sec_tab = dict(data.get("security", {}))
    if "base_dir" in sec_tab:
        raise ConfigError("unknown key (set by the loader)", key="security.base_dir", file=file)
    sec_tab["base_dir"] = str(Path(file).parent) if file else ""
    security = build(SecurityParams, sec_tab, section="security", file=file)
    sitl_tab = dict(data.get("sitl", {}))
    if sitl_tab.get("px4_build") and file:  # relative to the config file, as keys_dir is
        sitl_tab["px4_build"] = str(Path(file).parent / Path(sitl_tab["px4_build"]).expanduser())
    sitl = build(SitlParams, sitl_tab, section="sitl", file=file)
    cfg = AgentConfig(swarm=swarm, agent=agent, model=model, field_=fld, safety=safety,
                      zenoh=zen, link=link, nav=nav, preflight=pre, security=security, sitl=sitl)
    check_flight_bounds(cfg, file)
    return cfg


#: Values beyond these can only fail in flight (section.key -> (low, high), inclusive).
FLIGHT_BOUNDS: dict[str, tuple[float, float]] = {
    "model.radius_m": (0.5, 1000.0),
    "model.max_speed_m_s": (0.1, 30.0),
    "model.time_to_max_speed_s": (0.05, 60.0),
    "model.threshold_k": (0.0, 100.0),
    "field.kp_s": (0.0, 20.0),
    "field.tether_m": (0.0, 1000.0),
    "field.guard_distance_m": (0.0, 100.0),
    "field.guard_gain_s": (0.0, 100.0),
    "field.max_cmd_speed_m_s": (0.1, 30.0),
    "safety.max_speed_m_s": (0.1, 30.0),
    "safety.max_vertical_speed_m_s": (0.1, 10.0),
    "safety.max_accel_m_s2": (0.1, 30.0),
    "safety.min_altitude_m": (0.0, 10_000.0),
    "safety.max_altitude_m": (0.5, 10_000.0),
    "safety.geofence_radius_m": (1.0, 100_000.0),
    "safety.geofence_margin_m": (0.0, 100_000.0),
    "safety.guard_distance_m": (0.05, 100.0),
    "safety.guard_gain_s": (0.01, 100.0),
    "safety.breach_distance_m": (0.01, 100.0),
    "safety.nbr_accel_m_s2": (0.0, 30.0),
    "safety.nbr_speed_error_m_s": (0.0, 30.0),
    "safety.max_position_age_s": (0.05, 60.0),
    "safety.stop_lag_s": (0.0, 10.0),
    "agent.altitude_m": (0.5, 10_000.0),
    "agent.altitude_gain_s": (0.01, 20.0),
    "agent.publish_rate_hz": (0.5, 200.0),
    "agent.neighbor_timeout_s": (0.05, 600.0),
    "agent.fix_timeout_s": (0.05, 600.0),
    "agent.fix_lost_hold_s": (0.05, 3600.0),
    "agent.link_timeout_s": (0.1, 3600.0),
    "agent.link_lost_exit_s": (0.1, 86400.0),
    "agent.stale_neighbors_hold_s": (0.05, 3600.0),
    "agent.flock_loss_hold_s": (0.05, 3600.0),
    "agent.takeoff_timeout_s": (1.0, 3600.0),
    "agent.hover_gain_s": (0.01, 20.0),
    "agent.connect_timeout_s": (0.1, 3600.0),
}


def check_flight_bounds(cfg: AgentConfig, file: str | None = None) -> None:
    """Refuse values that pass type checks but can only fail in flight (radius 1e300, speed
    bounds of 1e300, ...): ConfigError naming the key and the file."""
    sections = {"model": cfg.model, "field": cfg.field_, "safety": cfg.safety, "agent": cfg.agent}
    for key, (lo, hi) in FLIGHT_BOUNDS.items():
        sec, name = key.split(".")
        v = getattr(sections[sec], name, None)
        if v is None:
            continue
        if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
            raise ConfigError(f"{v!r} is outside the flyable range [{lo:g}, {hi:g}]", key=key, file=file)
    if cfg.safety.geofence_radius_m > cfg.security.max_distance_m:
        raise ConfigError(
            f"geofence_radius_m {cfg.safety.geofence_radius_m:g} m exceeds security.max_distance_m "
            f"{cfg.security.max_distance_m:g} m (positions beyond it are refused)",
            key="safety.geofence_radius_m", file=file)
