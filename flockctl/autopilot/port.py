"""The AutopilotLink port: what the onboard agent needs from a PX4 autopilot.

Everything here is pure (standard library only): the telemetry snapshot, PX4's custom-mode
codec, the link options and the setpoint validator. The adapters live in
``pymavlink_link.py`` (the default) and ``mavsdk_link.py``; both satisfy :class:`AutopilotLink`
and pass the same contract suite (``tests/autopilot/test_contract.py``).

Frames and units: positions are WGS84 (``lat_deg``/``lon_deg``), altitudes metres AMSL
(``alt_amsl_m``) or above home (``rel_alt_m``); velocities NED in m/s; yaw in radians (0 = north,
clockwise positive); times from the link's monotonic clock in seconds.

Errors (see ``flockctl.errors``): a command the autopilot answers with a non-ACCEPTED result, or
whose effect is not confirmed by the vehicle's HEARTBEAT in time, raises
:class:`~flockctl.errors.CommandRejected` (``.command`` = command name, ``.result`` = result
name, e.g. ``"TEMPORARILY_REJECTED"`` or ``"NOT_CONFIRMED"``); no answer at all raises
:class:`~flockctl.errors.LinkError`. ``set_velocity_ned`` never raises: it returns a
:class:`SetpointVerdict`.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Protocol, runtime_checkable

from flockctl import clock as _clock
from flockctl.errors import ConfigError

__all__ = [
    "DEFAULT_MESSAGE_RATES_HZ",
    "AutopilotLink",
    "FlightMode",
    "HomePosition",
    "LandedState",
    "LinkOptions",
    "SetpointVerdict",
    "Telemetry",
    "VelocitySetpoint",
    "clamp_velocity_ned",
    "decode_px4_custom_mode",
    "px4_main_sub_mode",
]


class FlightMode(enum.Enum):
    """PX4 flight modes (decoded from HEARTBEAT.custom_mode; see ``px4_custom_mode.h``)."""

    UNKNOWN = "UNKNOWN"
    MANUAL = "MANUAL"
    ALTCTL = "ALTCTL"
    POSCTL = "POSCTL"
    ORBIT = "ORBIT"
    READY = "READY"
    TAKEOFF = "TAKEOFF"
    HOLD = "HOLD"  # AUTO.LOITER
    MISSION = "MISSION"
    RTL = "RTL"
    LAND = "LAND"
    FOLLOW_TARGET = "FOLLOW_TARGET"
    PRECLAND = "PRECLAND"
    VTOL_TAKEOFF = "VTOL_TAKEOFF"
    ACRO = "ACRO"
    OFFBOARD = "OFFBOARD"
    STABILIZED = "STABILIZED"
    TERMINATION = "TERMINATION"


# (main_mode, sub_mode) as PX4 packs them: custom_mode = main << 16 | sub << 24.
_PX4_MODES: dict[tuple[int, int], FlightMode] = {
    (1, 0): FlightMode.MANUAL,
    (2, 0): FlightMode.ALTCTL,
    (3, 0): FlightMode.POSCTL,
    (3, 1): FlightMode.ORBIT,
    (4, 1): FlightMode.READY,
    (4, 2): FlightMode.TAKEOFF,
    (4, 3): FlightMode.HOLD,
    (4, 4): FlightMode.MISSION,
    (4, 5): FlightMode.RTL,
    (4, 6): FlightMode.LAND,
    (4, 8): FlightMode.FOLLOW_TARGET,
    (4, 9): FlightMode.PRECLAND,
    (4, 10): FlightMode.VTOL_TAKEOFF,
    (5, 0): FlightMode.ACRO,
    (6, 0): FlightMode.OFFBOARD,
    (7, 0): FlightMode.STABILIZED,
    (10, 0): FlightMode.TERMINATION,
}
_PX4_MAIN_SUB: dict[FlightMode, tuple[int, int]] = {v: k for k, v in _PX4_MODES.items()}


def decode_px4_custom_mode(custom_mode: int) -> FlightMode:
    """PX4 ``custom_mode`` (``main << 16 | sub << 24``) -> :class:`FlightMode`.

    AUTO with sub-mode 0 is MISSION (as PX4's commander treats it); unknown values -> UNKNOWN.
    """
    main = (int(custom_mode) >> 16) & 0xFF
    sub = (int(custom_mode) >> 24) & 0xFF
    if main == 4 and sub == 0:
        return FlightMode.MISSION
    if main != 4:
        sub = 0 if (main, sub) not in _PX4_MODES else sub
    return _PX4_MODES.get((main, sub), FlightMode.UNKNOWN)


def px4_main_sub_mode(mode: FlightMode) -> tuple[int, int]:
    """(main, sub) mode numbers for DO_SET_MODE param2/param3. Raises ValueError for UNKNOWN."""
    try:
        return _PX4_MAIN_SUB[mode]
    except KeyError:
        raise ValueError(f"flight mode {mode} has no PX4 encoding") from None


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE from EXTENDED_SYS_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class SetpointVerdict(enum.Enum):
    """What ``set_velocity_ned`` did with a setpoint."""

    ACCEPTED = "accepted"  # streamed as given
    CLAMPED = "clamped"  # scaled down to the configured speed bounds, then streamed
    REJECTED = "rejected"  # non-finite input: the stream was switched to zero velocity


@dataclass(frozen=True, slots=True)
class HomePosition:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


@dataclass(frozen=True, slots=True)
class VelocitySetpoint:
    """A validated velocity setpoint, NED, m/s; ``yaw_rad`` None = yaw not controlled."""

    vn_m_s: float
    ve_m_s: float
    vd_m_s: float
    yaw_rad: float | None = None


ZERO_SETPOINT = VelocitySetpoint(0.0, 0.0, 0.0, None)


@dataclass(frozen=True, slots=True)
class Telemetry:
    """Latest-telemetry snapshot of one vehicle. Unknown floats are NaN.

    Times are the link clock's monotonic seconds. ``heartbeat_age_s`` is inf before the first
    HEARTBEAT. ``position_seq`` counts GLOBAL_POSITION_INT (or its MAVSDK equivalent) updates.
    ``system_status`` is MAV_STATE from HEARTBEAT (None where the adapter cannot see it).
    ``battery_remaining_frac`` is 0..1 (NaN unknown). ``armable`` is PX4's pre-arm verdict
    (SYS_STATUS health bit MAV_SYS_STATUS_PREARM_CHECK; MAVSDK ``health.is_armable``), None
    before it is known.
    """

    snapshot_monotonic_s: float
    received_monotonic_s: float
    heartbeat_age_s: float
    link_alive: bool
    system_id: int | None
    armed: bool
    mode: FlightMode
    landed_state: LandedState
    system_status: int | None
    position_seq: int
    position_monotonic_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    vel_ned_m_s: tuple[float, float, float]
    heading_deg: float
    gps_fix_type: int
    gps_satellites: int
    home: HomePosition | None
    battery_remaining_frac: float
    armable: bool | None = None
    # For preflight (flockctl.preflight); unknown where an adapter cannot see them.
    autopilot_type: int | None = None  # MAV_AUTOPILOT of the HEARTBEAT (12 = PX4)
    gps_h_acc_m: float = math.nan  # GPS_RAW_INT h_acc (receiver's horizontal accuracy)
    ekf_flags: int | None = None  # ESTIMATOR_STATUS.flags (ESTIMATOR_STATUS_FLAGS)
    ekf_pos_horiz_accuracy_m: float = math.nan  # ESTIMATOR_STATUS.pos_horiz_accuracy
    sensors_health: int | None = None  # SYS_STATUS onboard_control_sensors_health
    vehicle_unix_time_s: float = math.nan  # SYSTEM_TIME.time_unix_usec (PX4: from GNSS)
    vehicle_time_offset_s: float = math.nan  # local UNIX time at receipt - vehicle_unix_time_s

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.lat_deg) and math.isfinite(self.lon_deg)

    @property
    def in_air(self) -> bool:
        return self.landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING)


# Streams the pymavlink adapter asks for on connect and after a link loss (SET_MESSAGE_INTERVAL,
# per link). Rate 0 = stop the stream (sent as interval -1). PX4's ONBOARD defaults are ~24 kB/s
# and ~450 msg/s: a Python client should not parse what it does not use, so every stream the
# adapter does not decode is off (ATTITUDE and LOCAL_POSITION_NED included: the agent's position
# is GLOBAL_POSITION_INT in the swarm's frame, and nothing reads the attitude).
DEFAULT_MESSAGE_RATES_HZ: Mapping[str, float] = MappingProxyType(
    {
        "GLOBAL_POSITION_INT": 20.0,
        "EXTENDED_SYS_STATE": 5.0,
        "SYS_STATUS": 2.0,
        "GPS_RAW_INT": 2.0,
        "HOME_POSITION": 0.5,
        "BATTERY_STATUS": 0.5,
        "ATTITUDE": 0.0,
        "LOCAL_POSITION_NED": 0.0,
        "ATTITUDE_QUATERNION": 0.0,
        "HIGHRES_IMU": 0.0,
        "ODOMETRY": 0.0,
        "ATTITUDE_TARGET": 0.0,
        "POSITION_TARGET_LOCAL_NED": 0.0,
        "SERVO_OUTPUT_RAW": 0.0,
        "ALTITUDE": 0.0,
        "DISTANCE_SENSOR": 0.0,
        "VFR_HUD": 0.0,
        "TIMESYNC": 0.0,
        "ESTIMATOR_STATUS": 1.0,  # preflight and monitoring: EKF flags and accuracy
        "SYSTEM_TIME": 0.5,  # the autopilot's GNSS time against ours
    }
)


def _finite_positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"must be a finite number > 0, got {value!r}", key=name)


@dataclass(frozen=True)
class LinkOptions:
    """Options shared by both adapters (every default defined here, once).

    Source ids: default 250/191. 191 is MAV_COMP_ID_ONBOARD_COMPUTER; sysid 250 is unused by
    the common tools (QGC and MAVProxy are 255, MAVSDK's ground station 245) and cannot be a
    swarm vehicle's sysid in a swarm under 250 vehicles, so COMMAND_ACKs and PX4's forwarding
    never confuse the agent with a GCS or with a vehicle (the companion-computer convention
    "vehicle sysid / 191" would make vehicle 1's agent look like vehicle 1).
    """

    source_system: int = 250
    source_component: int = 191
    target_system: int | None = None  # None: the first HEARTBEAT from a compid-1 autopilot
    target_component: int = 1
    heartbeat_timeout_s: float = 3.0  # like MAVSDK: link lost after 3 s without HEARTBEAT
    gcs_heartbeat_rate_hz: float = 1.0
    command_timeout_s: float = 0.5  # per try (MAVSDK: 0.5 s x (1 + 3 retries))
    command_retries: int = 3
    mode_confirm_timeout_s: float = 3.5  # PX4 HEARTBEAT is 1 Hz
    setpoint_rate_hz: float = 20.0
    offboard_prestream_s: float = 1.0
    arm_ready_timeout_s: float = 10.0  # arm(): wait this long for PX4's pre-arm checks to pass
    setpoint_timeout_s: float = 0.5  # agent silent this long -> zero velocity + Hold
    max_horizontal_speed_m_s: float = 5.0
    max_vertical_speed_m_s: float = 1.5
    message_rates_hz: Mapping[str, float] = field(default_factory=lambda: DEFAULT_MESSAGE_RATES_HZ)
    clock: Callable[[], float] = _clock.monotonic

    def __post_init__(self) -> None:
        for name in ("source_system", "source_component", "target_component"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 1 <= v <= 255):
                raise ConfigError(f"must be an integer 1..255, got {v!r}", key=name)
        if self.target_system is not None and not (
            isinstance(self.target_system, int) and 1 <= self.target_system <= 255
        ):
            raise ConfigError(
                f"must be None or 1..255, got {self.target_system!r}", key="target_system"
            )
        for name in (
            "heartbeat_timeout_s",
            "gcs_heartbeat_rate_hz",
            "command_timeout_s",
            "mode_confirm_timeout_s",
            "setpoint_rate_hz",
            "setpoint_timeout_s",
            "max_horizontal_speed_m_s",
            "max_vertical_speed_m_s",
        ):
            _finite_positive(name, getattr(self, name))
        if not (
            isinstance(self.offboard_prestream_s, (int, float))
            and 0 <= self.offboard_prestream_s < 60
        ):
            raise ConfigError("must be 0..60 s", key="offboard_prestream_s")
        if not (
            isinstance(self.arm_ready_timeout_s, (int, float))
            and 0 <= self.arm_ready_timeout_s <= 600
        ):
            raise ConfigError("must be 0..600 s", key="arm_ready_timeout_s")
        if not (isinstance(self.command_retries, int) and 0 <= self.command_retries <= 10):
            raise ConfigError("must be an integer 0..10", key="command_retries")
        if self.setpoint_rate_hz < 2.0:
            raise ConfigError("PX4 needs >= 2 Hz (use 10-20 Hz)", key="setpoint_rate_hz")
        for k, v in self.message_rates_hz.items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 1000):
                raise ConfigError(
                    f"rate for {k} must be 0..1000 Hz, got {v!r}", key="message_rates_hz"
                )


def clamp_velocity_ned(
    vn: float, ve: float, vd: float, yaw_rad: float | None, *, max_h_m_s: float, max_v_m_s: float
) -> tuple[VelocitySetpoint, SetpointVerdict]:
    """Validate and bound a velocity setpoint (pure).

    Non-finite components (or a non-finite yaw) -> (zero setpoint, REJECTED). The horizontal
    vector is scaled down to ``max_h_m_s`` preserving its direction, ``vd`` clipped to
    ``+-max_v_m_s`` -> CLAMPED. Yaw is wrapped to [-pi, pi).
    """
    try:
        vals = (float(vn), float(ve), float(vd))
        yaw = None if yaw_rad is None else float(yaw_rad)
    except (TypeError, ValueError):
        return ZERO_SETPOINT, SetpointVerdict.REJECTED
    if not all(math.isfinite(x) for x in vals) or (yaw is not None and not math.isfinite(yaw)):
        return ZERO_SETPOINT, SetpointVerdict.REJECTED
    n, e, d = vals
    verdict = SetpointVerdict.ACCEPTED
    h = math.hypot(n, e)
    if h > max_h_m_s:
        s = max_h_m_s / h
        n, e = n * s, e * s
        verdict = SetpointVerdict.CLAMPED
    if abs(d) > max_v_m_s:
        d = math.copysign(max_v_m_s, d)
        verdict = SetpointVerdict.CLAMPED
    if yaw is not None:
        yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return VelocitySetpoint(n, e, d, yaw), verdict


@runtime_checkable
class AutopilotLink(Protocol):
    """One MAVLink connection to one PX4 vehicle. Use as ``async with link: await link.connect()``.

    Commands are serialised per link. Mode-changing commands return once the vehicle's
    HEARTBEAT shows the new state (never on the first COMMAND_ACK).
    """

    options: LinkOptions

    async def __aenter__(self) -> AutopilotLink: ...

    async def __aexit__(self, *exc: object) -> None: ...

    async def connect(self, timeout_s: float = 10.0) -> None:
        """Wait for the autopilot's HEARTBEAT (LinkError on timeout), set up streams."""
        ...

    def telemetry(self) -> Telemetry:
        """The latest snapshot (cheap, no I/O)."""
        ...

    async def wait_position(self, timeout_s: float) -> Telemetry:
        """The snapshot after the next position update (TimeoutError after ``timeout_s``)."""
        ...

    async def wait_for(self, predicate: Callable[[Telemetry], bool], timeout_s: float) -> Telemetry:
        """The first snapshot satisfying ``predicate`` (TimeoutError after ``timeout_s``)."""
        ...

    @property
    def link_alive(self) -> bool: ...

    @property
    def heartbeat_age_s(self) -> float: ...

    @property
    def setpoint_streaming(self) -> bool:
        """True while the link re-sends a velocity setpoint in the background."""
        ...

    async def arm(self) -> None: ...

    async def disarm(self) -> None: ...

    async def takeoff(self, alt_m_above_home: float) -> None: ...

    async def start_offboard(self) -> None: ...

    async def set_velocity_ned(
        self, vn_m_s: float, ve_m_s: float, vd_m_s: float, yaw_rad: float | None = None
    ) -> SetpointVerdict: ...

    async def hold(self) -> None: ...

    async def land(self) -> None: ...

    async def return_to_launch(self) -> None: ...

    async def kill(self) -> None: ...

    async def set_param(self, name: str, value: float) -> int | float: ...

    async def get_param(self, name: str) -> int | float: ...

    async def autopilot_version(self, timeout_s: float = 2.0) -> str | None:
        """The flight software as text (e.g. ``"PX4 v1.16.0"``), None if the vehicle does not say."""
        ...

    async def close(self) -> None: ...
