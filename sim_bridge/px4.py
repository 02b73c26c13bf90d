"""Per-vehicle PX4 v1.16 commander/navigator emulation (modes, arming, offboard rules).

One :class:`Commander` per vehicle. It owns the vehicle's flight state machine, its
parameters and its rows of the shared :class:`~sim_bridge.vehicle.Setpoints`; the
dynamics (all vehicles at once) live in :mod:`sim_bridge.vehicle`. It never touches
sockets: replies go out through an :class:`Outbox` (the link the request came in on, or all
links of the vehicle). Behaviour follows docs/px4_conformance.md (what real PX4 v1.16
does, measured for this project): PX4 custom_mode encoding, base_mode flags,
COMMAND_ACK results, STATUSTEXT strings, offboard gating on a live setpoint stream and the
offboard-loss failsafe.

Nothing on this path raises into the bridge loop: bad commands get a result code.
"""

from __future__ import annotations

import enum
import logging
import math
import struct
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from .codec import mavlink2
from .geo import geodetic_to_ned
from .vehicle import Dynamics

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_PARAMS",
    "MAV_RESULT",
    "MODE_MAIN_SUB",
    "Commander",
    "Mode",
    "Outbox",
    "ParamStore",
    "custom_mode_of",
    "mode_from_main_sub",
]


class Mode(enum.Enum):
    """PX4 navigation states a sim vehicle can be in."""

    MANUAL = "MANUAL"
    ALTCTL = "ALTCTL"
    POSCTL = "POSCTL"
    AUTO_READY = "AUTO_READY"
    AUTO_TAKEOFF = "AUTO_TAKEOFF"
    AUTO_LOITER = "AUTO_LOITER"
    AUTO_MISSION = "AUTO_MISSION"
    AUTO_RTL = "AUTO_RTL"
    AUTO_LAND = "AUTO_LAND"
    ACRO = "ACRO"
    OFFBOARD = "OFFBOARD"
    STABILIZED = "STABILIZED"
    TERMINATION = "TERMINATION"


# px4_custom_mode.h: custom_mode = main << 16 | sub << 24
MODE_MAIN_SUB: dict[Mode, tuple[int, int]] = {
    Mode.MANUAL: (1, 0),
    Mode.ALTCTL: (2, 0),
    Mode.POSCTL: (3, 0),
    Mode.AUTO_READY: (4, 1),
    Mode.AUTO_TAKEOFF: (4, 2),
    Mode.AUTO_LOITER: (4, 3),
    Mode.AUTO_MISSION: (4, 4),
    Mode.AUTO_RTL: (4, 5),
    Mode.AUTO_LAND: (4, 6),
    Mode.ACRO: (5, 0),
    Mode.OFFBOARD: (6, 0),
    Mode.STABILIZED: (7, 0),
    Mode.TERMINATION: (10, 0),  # newer PX4: PX4_CUSTOM_MAIN_MODE_TERMINATION
}
_LABEL = {
    Mode.MANUAL: "Manual",
    Mode.ALTCTL: "Altitude",
    Mode.POSCTL: "Position",
    Mode.AUTO_TAKEOFF: "Takeoff",
    Mode.AUTO_LOITER: "Hold",
    Mode.AUTO_MISSION: "Mission",
    Mode.AUTO_RTL: "Return",
    Mode.AUTO_LAND: "Land",
    Mode.ACRO: "Acro",
    Mode.OFFBOARD: "Offboard",
    Mode.STABILIZED: "Stabilized",
    Mode.AUTO_READY: "Ready",
    Mode.TERMINATION: "Termination",
}
_MANUAL_MODES = {Mode.MANUAL, Mode.ALTCTL, Mode.POSCTL, Mode.ACRO, Mode.STABILIZED}


def custom_mode_of(mode: Mode) -> int:
    main, sub = MODE_MAIN_SUB[mode]
    return (main << 16) | (sub << 24)


_AUTO_SUBS = {
    1: Mode.AUTO_READY,
    2: Mode.AUTO_TAKEOFF,
    3: Mode.AUTO_LOITER,
    4: Mode.AUTO_MISSION,
    5: Mode.AUTO_RTL,
    6: Mode.AUTO_LAND,
}
_MAINS = {
    1: Mode.MANUAL,
    2: Mode.ALTCTL,
    3: Mode.POSCTL,
    5: Mode.ACRO,
    6: Mode.OFFBOARD,
    7: Mode.STABILIZED,
}


def mode_from_main_sub(main: int, sub: int) -> Mode | None:
    """Decode DO_SET_MODE p2/p3 as PX4 Commander does (AUTO sub 0 = MISSION); None if unknown."""
    if main == 4:
        return Mode.AUTO_MISSION if sub == 0 else _AUTO_SUBS.get(sub)
    if main == 3 and sub == 1:
        return None  # ORBIT: not emulated
    return _MAINS.get(main)


class MAV_RESULT:
    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
FORCE_MAGIC = 21196

# name -> (default, type). Defaults are PX4 v1.16's.
DEFAULT_PARAMS: dict[str, tuple[float, int]] = {
    "MIS_TAKEOFF_ALT": (2.5, MAV_PARAM_TYPE_REAL32),
    "RTL_RETURN_ALT": (60.0, MAV_PARAM_TYPE_REAL32),
    "COM_OF_LOSS_T": (1.0, MAV_PARAM_TYPE_REAL32),
    "COM_OBL_RC_ACT": (0, MAV_PARAM_TYPE_INT32),
    "COM_DISARM_LAND": (2.0, MAV_PARAM_TYPE_REAL32),
    "COM_DISARM_PRFLT": (10.0, MAV_PARAM_TYPE_REAL32),
    "COM_LOW_BAT_ACT": (0, MAV_PARAM_TYPE_INT32),
    "COM_RC_IN_MODE": (1, MAV_PARAM_TYPE_INT32),
    "COM_DL_LOSS_T": (10, MAV_PARAM_TYPE_INT32),
    "NAV_DLL_ACT": (0, MAV_PARAM_TYPE_INT32),
    "NAV_RCL_ACT": (2, MAV_PARAM_TYPE_INT32),
    "BAT_LOW_THR": (0.15, MAV_PARAM_TYPE_REAL32),
    "BAT_CRIT_THR": (0.07, MAV_PARAM_TYPE_REAL32),
    "BAT_EMERGEN_THR": (0.05, MAV_PARAM_TYPE_REAL32),
    "MPC_XY_CRUISE": (5.0, MAV_PARAM_TYPE_REAL32),
    "MPC_XY_VEL_MAX": (12.0, MAV_PARAM_TYPE_REAL32),
    "MPC_Z_VEL_MAX_UP": (3.0, MAV_PARAM_TYPE_REAL32),
    "MPC_Z_VEL_MAX_DN": (1.0, MAV_PARAM_TYPE_REAL32),
    "MPC_TKO_SPEED": (1.5, MAV_PARAM_TYPE_REAL32),
    "MPC_LAND_SPEED": (0.7, MAV_PARAM_TYPE_REAL32),
    "MPC_LAND_ALT1": (10.0, MAV_PARAM_TYPE_REAL32),
    "MPC_LAND_ALT2": (5.0, MAV_PARAM_TYPE_REAL32),
    "MPC_LAND_ALT3": (1.0, MAV_PARAM_TYPE_REAL32),  # below: MPC_LAND_CRWL (px4_timing)
    "MPC_LAND_CRWL": (0.3, MAV_PARAM_TYPE_REAL32),
    "MPC_TKO_RAMP_T": (3.0, MAV_PARAM_TYPE_REAL32),  # take-off velocity ramp (px4_timing)
    "COM_SPOOLUP_TIME": (1.0, MAV_PARAM_TYPE_REAL32),  # motors spool up before a take-off
    "LNDMC_TRIG_TIME": (1.0, MAV_PARAM_TYPE_REAL32),  # land detector stage time (px4_timing)
    "MPC_XY_VEL_P_ACC": (1.8, MAV_PARAM_TYPE_REAL32),
    "MPC_XY_VEL_I_ACC": (0.4, MAV_PARAM_TYPE_REAL32),
    "MAV_SYS_ID": (1, MAV_PARAM_TYPE_INT32),
    "MAV_TYPE": (2, MAV_PARAM_TYPE_INT32),
    "MAV_SIGN_CFG": (0, MAV_PARAM_TYPE_INT32),
    "SYS_AUTOSTART": (10040, MAV_PARAM_TYPE_INT32),
    # geofence (PX4 geofence.cpp / failsafe framework): 0 = that limit is off
    "GF_ACTION": (
        2,
        MAV_PARAM_TYPE_INT32,
    ),  # 0 none, 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land
    "GF_MAX_HOR_DIST": (0.0, MAV_PARAM_TYPE_REAL32),  # m from home
    "GF_MAX_VER_DIST": (0.0, MAV_PARAM_TYPE_REAL32),  # m above home
}


def _int_bytewise_to_float(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def _float_bytewise_to_int(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", float(value)))[0]


class ParamStore:
    """PX4-style parameters of one vehicle (ordered, INT32 sent bytewise in PARAM_VALUE)."""

    def __init__(self, overrides: dict[str, float] | None = None, sysid: int = 1) -> None:
        self._types = {k: t for k, (_, t) in DEFAULT_PARAMS.items()}
        self._values: dict[str, float] = {k: v for k, (v, _) in DEFAULT_PARAMS.items()}
        self._values["MAV_SYS_ID"] = sysid
        self._names = list(self._values)
        for k, v in (overrides or {}).items():
            if k not in self._values:
                raise KeyError(f"unknown parameter {k!r} in params override")
            self.set(k, v)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def __len__(self) -> int:
        return len(self._names)

    def set(self, name: str, value: float) -> None:
        if not math.isfinite(float(value)):
            raise ValueError(f"parameter {name} must be finite")
        self._values[name] = (
            round(value) if self._types[name] == MAV_PARAM_TYPE_INT32 else float(value)
        )

    def name_at(self, index: int) -> str | None:
        return self._names[index] if 0 <= index < len(self._names) else None

    def value_msg(self, name: str) -> Any:
        t = self._types[name]
        v = self._values[name]
        wire = _int_bytewise_to_float(int(v)) if t == MAV_PARAM_TYPE_INT32 else float(v)
        return mavlink2.MAVLink_param_value_message(
            name.encode(), wire, t, len(self._names), self._names.index(name)
        )

    def set_from_wire(self, name: str, wire_value: float, wire_type: int) -> bool:
        """PARAM_SET: INT32 values come bytewise (PX4/MAVSDK). Returns False if rejected."""
        if name not in self._types:
            return False
        if self._types[name] == MAV_PARAM_TYPE_INT32:
            value = (
                _float_bytewise_to_int(wire_value)
                if wire_type != MAV_PARAM_TYPE_REAL32
                else round(wire_value)
            )
        else:
            value = float(wire_value)
        if not math.isfinite(float(value)):
            return False
        self.set(name, value)
        return True


class Outbox(Protocol):
    def reply(self, msg: Any) -> None: ...  # to the link the current request came from
    def broadcast(self, msg: Any) -> None: ...  # to every link of this vehicle


MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6


def statustext(text: str, severity: int = MAV_SEVERITY_INFO) -> Any:
    """A STATUSTEXT; texts over 50 bytes are split into chunks by the outbox (MAVLink 2 id/chunk_seq)."""
    msg = mavlink2.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0)
    msg.full_text = text
    return msg


_chunk_id = [0]


def statustext_chunks(msg: Any) -> list[Any]:
    """Split a long STATUSTEXT into MAVLink 2 chunks (same id, chunk_seq 0..k)."""
    full = getattr(msg, "full_text", None)
    raw = full.encode() if full is not None else b""
    if len(raw) <= 50:
        return [msg]
    _chunk_id[0] = _chunk_id[0] % 65535 + 1
    parts = [raw[k : k + 50] for k in range(0, len(raw), 50)]
    return [
        mavlink2.MAVLink_statustext_message(msg.severity, part, _chunk_id[0], seq)
        for seq, part in enumerate(parts)
    ]


@dataclass
class VehicleGeo:
    """Where a vehicle lives: its spawn (= EKF origin and home) in the world NED frame."""

    spawn_ned_m: np.ndarray  # (3,) world NED of the spawn point (z = 0)
    home_alt_amsl_m: float


# MAV_STATE
STANDBY, ACTIVE, CRITICAL, EMERGENCY, FLIGHT_TERMINATION = 3, 4, 5, 6, 8
# MAV_LANDED_STATE
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4


class Commander:
    """PX4 commander + navigator for vehicle ``index`` of a shared :class:`Dynamics`."""

    def __init__(
        self, index: int, sysid: int, dyn: Dynamics, geo: VehicleGeo, params: ParamStore
    ) -> None:
        self.i = index
        self.sysid = sysid
        self.dyn = dyn
        self.geo = geo
        self.params = params
        self.mode = Mode.AUTO_LOITER
        self.armed = False
        self.failsafe = False
        self.terminated = False
        self.motor_failed = False
        self.gps_ok = True
        self.prearm_fail = ""  # an injected failing pre-arm check (faults.VehicleFaults)
        self.has_rc = False
        self.geofence_breached = False
        self.mode_at_arm = Mode.AUTO_LOITER
        self.home_ned_m = geo.spawn_ned_m.astype(float).copy()
        self.armed_at_s = 0.0
        self.took_off = False
        self.landed_since_s: float | None = None
        self.last_pol_s = -math.inf  # offboard proof of life
        self.ob_pos_ned_m = np.full(3, np.nan)  # world NED
        self.ob_vel_ned_m_s = np.full(3, np.nan)
        self.ob_yaw_rad = math.nan
        self.ob_yaw_rate_rad_s = math.nan
        self.takeoff_z_m = math.nan  # world NED z target
        self.hold_pos_ned_m = geo.spawn_ned_m.astype(float).copy()
        self.rtl_phase = 0
        self.rtl_target_z = 0.0
        self.cruise_m_s = float(params["MPC_XY_CRUISE"])
        self.battery_level = 0  # 0 ok, 1 low, 2 critical, 3 emergency
        self.landed_state = LANDED_ON_GROUND
        self._apply_outputs_needed = True
        self.px4_timing = False  # PX4's take-off and landing timing (BridgeConfig.px4_timing)
        self.takeoff_started_s = math.nan
        self.ground_since_s = -math.inf  # ground contact since (land detector)

    # ------------------------------------------------------------------ state queries
    @property
    def custom_mode(self) -> int:
        return custom_mode_of(self.mode)

    @property
    def base_mode(self) -> int:
        b = 1  # CUSTOM_MODE_ENABLED
        if self.armed:
            b |= 128
        if self.mode in (Mode.MANUAL, Mode.ALTCTL, Mode.POSCTL, Mode.ACRO, Mode.STABILIZED):
            b |= 64 | 16
        elif self.mode.name.startswith("AUTO"):
            b |= 4 | 8 | 16
        elif self.mode == Mode.OFFBOARD:
            b |= 16
        return b

    @property
    def system_status(self) -> int:
        if self.terminated:
            return FLIGHT_TERMINATION
        if not self.armed:
            return STANDBY
        return CRITICAL if self.failsafe else ACTIVE

    def _pos(self) -> np.ndarray:
        return self.dyn.state.pos_ned_m[self.i]

    def _vel(self) -> np.ndarray:
        return self.dyn.state.vel_ned_m_s[self.i]

    def _on_ground(self) -> bool:
        return bool(self.dyn.state.on_ground[self.i])

    def armable(self) -> bool:
        """SYS_STATUS PREARM_CHECK health: the preflight checks pass."""
        return (
            self.gps_ok
            and not self.terminated
            and not self.motor_failed
            and self.battery_level < 2
            and not self.prearm_fail
        )

    def offboard_available(self, now_s: float) -> bool:
        return self.gps_ok and (now_s - self.last_pol_s) <= float(self.params["COM_OF_LOSS_T"])

    def can_run(self, mode: Mode, now_s: float) -> tuple[bool, str]:
        label = _LABEL.get(mode, mode.value)
        if mode == Mode.OFFBOARD:
            ok = self.offboard_available(now_s)
            return ok, "" if ok else "Switching to Offboard is currently not available"
        if mode in _MANUAL_MODES:
            return (self.has_rc, "" if self.has_rc else "No manual control input")
        if mode in (Mode.AUTO_MISSION, Mode.AUTO_READY):
            return False, f"Switching to {label} is currently not available"
        if mode == Mode.TERMINATION:
            return True, ""
        ok = self.gps_ok
        return ok, "" if ok else f"Switching to {label} is currently not available"

    # ------------------------------------------------------------------ commands
    def handle_command(self, cmd: int, p: list[float], now_s: float, out: Outbox) -> int | None:
        """Handle a routed COMMAND_LONG/INT (p = 7 params, NaN = unset). Returns MAV_RESULT.

        None means the result was already sent (DO_SET_MODE sends two ACKs itself).
        """
        try:
            return self._handle_command(cmd, p, now_s, out)
        except Exception:  # never raise into the loop; a command bug is a FAILED result
            log.exception("vehicle %d: command %d failed", self.sysid, cmd)
            return MAV_RESULT.FAILED

    def _handle_command(self, cmd: int, p: list[float], now_s: float, out: Outbox) -> int | None:
        if cmd == 400:  # COMPONENT_ARM_DISARM
            return self._cmd_arm(p, now_s, out)
        if cmd == 22:  # NAV_TAKEOFF
            return self._cmd_takeoff(p, now_s, out)
        if cmd == 21:  # NAV_LAND
            ok, why = self.can_run(Mode.AUTO_LAND, now_s)
            if not ok:
                out.broadcast(statustext(why, MAV_SEVERITY_CRITICAL))
                return MAV_RESULT.TEMPORARILY_REJECTED
            self.set_mode(Mode.AUTO_LAND, now_s, out)
            return MAV_RESULT.ACCEPTED
        if cmd == 20:  # NAV_RETURN_TO_LAUNCH
            ok, why = self.can_run(Mode.AUTO_RTL, now_s)
            if not ok:
                out.broadcast(statustext(why, MAV_SEVERITY_CRITICAL))
                return MAV_RESULT.TEMPORARILY_REJECTED
            self.set_mode(Mode.AUTO_RTL, now_s, out)
            return MAV_RESULT.ACCEPTED
        if cmd == 17:  # NAV_LOITER_UNLIM
            return self._user_mode(Mode.AUTO_LOITER, now_s, out)
        if cmd == 176:  # DO_SET_MODE: receiver ACCEPTED, then the commander's result
            out.reply(self._ack(176, MAV_RESULT.ACCEPTED))
            out.reply(self._ack(176, self.do_set_mode(p[0], p[1], p[2], now_s, out)))
            return None
        if cmd == 185:  # DO_FLIGHTTERMINATION
            if not (p[0] > 0.5):
                return MAV_RESULT.ACCEPTED
            if not self.armed:
                return MAV_RESULT.DENIED
            self.terminate(now_s, out)
            return MAV_RESULT.ACCEPTED
        if cmd == 192:  # DO_REPOSITION (lat/lon in p5/p6 degrees, alt AMSL p7)
            return self._cmd_reposition(p, now_s, out)
        if cmd == 178:  # DO_CHANGE_SPEED
            if math.isfinite(p[1]) and p[1] > 0:
                self.cruise_m_s = min(float(p[1]), float(self.params["MPC_XY_VEL_MAX"]))
            return MAV_RESULT.ACCEPTED
        return MAV_RESULT.UNSUPPORTED

    def _ack(self, cmd: int, result: int) -> Any:
        # target ids are filled in by the endpoint (the requester's)
        return mavlink2.MAVLink_command_ack_message(cmd, result, 0, 0, 0, 0)

    def _cmd_arm(self, p: list[float], now_s: float, out: Outbox) -> int:
        if not math.isfinite(p[0]):
            return MAV_RESULT.UNSUPPORTED
        arm = round(p[0])
        forced = math.isfinite(p[1]) and round(p[1]) == FORCE_MAGIC
        if arm not in (0, 1):
            out.broadcast(statustext("Unsupported ARM_DISARM param", MAV_SEVERITY_CRITICAL))
            return MAV_RESULT.UNSUPPORTED
        if arm == 1:
            if self.armed:
                return MAV_RESULT.ACCEPTED
            if self.terminated or self.motor_failed:
                out.broadcast(
                    statustext("Arming denied: flight termination active", MAV_SEVERITY_CRITICAL)
                )
                return MAV_RESULT.TEMPORARILY_REJECTED
            reason = self._preflight_failure(now_s)
            if reason and not forced:
                out.broadcast(
                    statustext(
                        "Arming denied: Resolve system health failures first", MAV_SEVERITY_CRITICAL
                    )
                )
                out.broadcast(statustext(f"Preflight Fail: {reason}", MAV_SEVERITY_CRITICAL))
                return MAV_RESULT.TEMPORARILY_REJECTED
            self.arm(now_s, out)
            return MAV_RESULT.ACCEPTED
        if not self.armed:
            return MAV_RESULT.ACCEPTED
        if not forced and not self._on_ground():
            out.broadcast(statustext("Disarming denied: not landed", MAV_SEVERITY_CRITICAL))
            return MAV_RESULT.TEMPORARILY_REJECTED
        self.disarm("Disarmed by external command", out)
        return MAV_RESULT.ACCEPTED

    def _preflight_failure(self, now_s: float) -> str:
        if self.prearm_fail:
            return self.prearm_fail
        if not self.gps_ok:
            return "No valid global position"
        if self.battery_level >= 2:
            return "Battery critically low"
        ok, _ = self.can_run(self.mode, now_s)
        if not ok:
            return f"mode {_LABEL.get(self.mode, self.mode.value)} not available"
        return ""

    def arm(self, now_s: float, out: Outbox) -> None:
        self.armed = True
        self.armed_at_s = now_s
        self.took_off = not self._on_ground()
        self.landed_since_s = None
        self.mode_at_arm = self.mode
        if self.mode == Mode.AUTO_TAKEOFF:  # a take-off commanded while disarmed starts now
            self.takeoff_started_s = now_s
        if self._on_ground():  # COM_HOME_EN: home is updated on arming
            self.home_ned_m = self._pos().copy()
            self.home_ned_m[2] = 0.0
        out.broadcast(statustext("Armed by external command"))
        self._enter_mode_outputs(self.mode, now_s)

    def disarm(self, reason: str, out: Outbox) -> None:
        """Disarm; like PX4 the vehicle returns to the mode it was armed in."""
        self.armed = False
        self.failsafe = False
        self.took_off = False
        if not self.terminated:
            self.mode = self.mode_at_arm
            pos = self._pos()
            self.hold_pos_ned_m = np.array([pos[0], pos[1], 0.0])
        log.info("vehicle %d: %s", self.sysid, reason)
        out.broadcast(statustext(reason))

    def terminate(self, now_s: float, out: Outbox) -> None:
        self.terminated = True
        self.armed = False
        self.mode = Mode.TERMINATION
        out.broadcast(statustext("Flight termination active", MAV_SEVERITY_CRITICAL))

    def _cmd_takeoff(self, p: list[float], now_s: float, out: Outbox) -> int:
        ok, why = self.can_run(Mode.AUTO_TAKEOFF, now_s)
        if not ok:
            out.broadcast(statustext(why, MAV_SEVERITY_CRITICAL))
            return MAV_RESULT.TEMPORARILY_REJECTED
        home_alt = self.geo.home_alt_amsl_m - self.home_ned_m[2]
        min_alt = home_alt + float(self.params["MIS_TAKEOFF_ALT"])
        target = p[6]
        if not math.isfinite(target) or target < min_alt:
            target = min_alt
            out.broadcast(
                statustext(
                    f"Using minimum takeoff altitude: {float(self.params['MIS_TAKEOFF_ALT']):.2f} m"
                )
            )
        cur_alt = self.geo.home_alt_amsl_m - self._pos()[2]
        if cur_alt > target:
            out.broadcast(statustext("Already higher than takeoff altitude"))
            target = cur_alt
        self.takeoff_z_m = self.geo.home_alt_amsl_m - target
        self.takeoff_started_s = now_s
        self.hold_pos_ned_m = self._pos().copy()
        if math.isfinite(p[3]):
            self.ob_yaw_rad = float(p[3])
        self.set_mode(Mode.AUTO_TAKEOFF, now_s, out)
        return MAV_RESULT.ACCEPTED

    def _cmd_reposition(self, p: list[float], now_s: float, out: Outbox) -> int:
        if not math.isfinite(p[1]) or not (int(p[1]) & 1):
            return MAV_RESULT.UNSUPPORTED
        ok, why = self.can_run(Mode.AUTO_LOITER, now_s)
        if not ok:
            out.broadcast(statustext(why, MAV_SEVERITY_CRITICAL))
            return MAV_RESULT.TEMPORARILY_REJECTED
        target = self._pos().copy()
        if math.isfinite(p[4]) and math.isfinite(p[5]):
            n, e = geodetic_to_ned(p[4], p[5], self.world_lat0, self.world_lon0)
            target[0], target[1] = float(n), float(e)
        if math.isfinite(p[6]):
            target[2] = self.geo.home_alt_amsl_m - p[6]
        self.set_mode(Mode.AUTO_LOITER, now_s, out)
        self.hold_pos_ned_m = target
        return MAV_RESULT.ACCEPTED

    world_lat0 = 0.0  # set by the bridge (shared world datum)
    world_lon0 = 0.0

    def do_set_mode(self, base: float, main: float, sub: float, now_s: float, out: Outbox) -> int:
        """DO_SET_MODE / SET_MODE semantics (PX4 Commander). Returns the commander's MAV_RESULT."""
        if not math.isfinite(base):
            return MAV_RESULT.DENIED
        if int(base) & 1:
            m = int(main) if math.isfinite(main) else 0
            s = int(sub) if math.isfinite(sub) else 0
            mode = mode_from_main_sub(m, s)
            if mode is None:
                out.broadcast(
                    statustext(
                        "Unsupported auto mode" if m == 4 else "Unsupported mode",
                        MAV_SEVERITY_CRITICAL,
                    )
                )
                return MAV_RESULT.TEMPORARILY_REJECTED
        else:
            b = int(base)
            if b & 4:
                mode = Mode.AUTO_MISSION
            elif b & 8:
                mode = Mode.POSCTL
            elif b & 16:
                mode = Mode.STABILIZED
            elif b & 64:
                mode = Mode.MANUAL
            else:
                return MAV_RESULT.ACCEPTED  # only arming flags: nothing to change
        return self._user_mode(mode, now_s, out)

    def _user_mode(self, mode: Mode, now_s: float, out: Outbox) -> int:
        ok, why = self.can_run(mode, now_s)
        if not ok:
            out.broadcast(statustext(why, MAV_SEVERITY_CRITICAL))
            return MAV_RESULT.TEMPORARILY_REJECTED
        self.failsafe = False
        self.set_mode(mode, now_s, out)
        return MAV_RESULT.ACCEPTED

    def set_mode(self, mode: Mode, now_s: float, out: Outbox | None) -> None:
        if mode == Mode.AUTO_LAND and out is not None and self.mode != Mode.AUTO_LAND:
            out.broadcast(statustext("Landing at current position"))
        if mode == Mode.AUTO_RTL and out is not None and self.mode != Mode.AUTO_RTL:
            out.broadcast(statustext(f"RTL: start return at {round(self._rtl_alt_m())} m"))
        prev = self.mode
        self.mode = mode
        if mode != prev:
            log.info("vehicle %d: %s -> %s at t=%.2f", self.sysid, prev.value, mode.value, now_s)
        if mode != prev or mode == Mode.AUTO_LOITER:
            self._enter_mode_outputs(mode, now_s, prev)

    def _rtl_alt_m(self) -> float:
        return max(-self._pos()[2], float(self.params["RTL_RETURN_ALT"]))

    def _enter_mode_outputs(self, mode: Mode, now_s: float, prev: Mode | None = None) -> None:
        pos, vel = self._pos(), self._vel()
        if mode == Mode.AUTO_LOITER:
            if self._on_ground():
                self.hold_pos_ned_m = pos.copy()
                self.hold_pos_ned_m[2] = 0.0
            elif prev != Mode.AUTO_LOITER or not np.all(np.isfinite(self.hold_pos_ned_m)):
                # PX4 loiters where it stops (a braking stop point), not at an older hold point
                self.hold_pos_ned_m = pos + vel * 0.8
        elif mode == Mode.AUTO_LAND:
            self.hold_pos_ned_m = pos.copy()
        elif mode == Mode.AUTO_RTL:
            self.rtl_phase = 0
            self.hold_pos_ned_m = pos.copy()
        elif mode in _MANUAL_MODES or (
            mode == Mode.AUTO_TAKEOFF and not np.all(np.isfinite(self.hold_pos_ned_m))
        ):
            self.hold_pos_ned_m = pos.copy()

    # ------------------------------------------------------------------ setpoint stream
    def handle_local_setpoint(
        self,
        frame: int,
        mask: int,
        xyz: tuple,
        vxyz: tuple,
        axyz: tuple,
        yaw: float,
        yaw_rate: float,
        now_s: float,
    ) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED (already routed). True if it was a valid setpoint."""
        if frame not in (1, 8):
            log.debug(
                "vehicle %d: SET_POSITION_TARGET_LOCAL_NED coordinate frame %d unsupported",
                self.sysid,
                frame,
            )
            return False

        # plain floats (3-element numpy arrays cost ~10x more; the same values, pinned by
        # tests/sim_bridge/test_hot_paths.py): a masked or non-finite field is NaN ("not set")
        nan, isfinite = math.nan, math.isfinite
        pos = [nan if mask & (1 << k) else float(xyz[k]) for k in range(3)]
        vel = [nan if mask & (8 << k) else float(vxyz[k]) for k in range(3)]
        acc = [nan if mask & (64 << k) else float(axyz[k]) for k in range(3)]
        acc_set = isfinite(acc[0]) or isfinite(acc[1]) or isfinite(acc[2])
        if mask & (1 << 9) and acc_set:
            return False  # FORCE setpoints are rejected
        pos = [v if isfinite(v) else nan for v in pos]
        vel = [v if isfinite(v) else nan for v in vel]
        if not (
            isfinite(pos[0]) or isfinite(pos[1]) or isfinite(pos[2])
            or isfinite(vel[0]) or isfinite(vel[1]) or isfinite(vel[2]) or acc_set
        ):
            log.debug("vehicle %d: SET_POSITION_TARGET_LOCAL_NED invalid", self.sysid)
            return False
        yaw_v = math.nan if mask & (1 << 10) else float(yaw)
        rate_v = math.nan if mask & (1 << 11) else float(yaw_rate)
        if frame == 8:  # BODY_NED: rotate by yaw only; position ignored
            psi = float(self.dyn.state.yaw_rad[self.i])
            c, s = math.cos(psi), math.sin(psi)
            vel = [c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]]
            pos = [nan, nan, nan]
        self.last_pol_s = now_s
        self.ob_pos_ned_m = np.array(pos) + self.geo.spawn_ned_m  # local frame origin = spawn
        self.ob_vel_ned_m_s = np.array(vel)
        self.ob_yaw_rad = yaw_v if math.isfinite(yaw_v) else math.nan
        self.ob_yaw_rate_rad_s = rate_v if math.isfinite(rate_v) else math.nan
        return True

    # ------------------------------------------------------------------ periodic update
    def update(self, now_s: float, out: Outbox) -> None:
        """Run the state machine (PX4's commander/navigator/land detector) and write setpoints."""
        on_ground = self._detected_on_ground(now_s)
        pos = self._pos()
        # offboard loss failsafe
        if self.mode == Mode.OFFBOARD and self.armed and not self.offboard_available(now_s):
            log.info(
                "vehicle %d: offboard lost (last setpoint %.2f s ago)",
                self.sysid,
                now_s - self.last_pol_s,
            )
            out.broadcast(statustext("Failsafe activated", MAV_SEVERITY_CRITICAL))
            self.failsafe = True
            self._offboard_loss_action(now_s, out)
        # position loss
        if (
            not self.gps_ok
            and self.armed
            and self.mode not in (Mode.AUTO_LAND, Mode.TERMINATION)
            and not on_ground
        ):
            out.broadcast(statustext("Failsafe activated", MAV_SEVERITY_CRITICAL))
            self.failsafe = True
            self.set_mode(Mode.AUTO_LAND, now_s, None)
        self._geofence_check(now_s, out)
        self._battery_checks(now_s, out)
        # land detector and auto-disarm
        if self.armed:
            if not on_ground and not self.took_off:
                self.took_off = True
                out.broadcast(statustext("Takeoff detected"))
            sp = self.dyn.setpoints
            wants_up = (
                bool(sp.vel_sp_ned_m_s[self.i, 2] < -0.05)
                or bool(sp.pos_sp_ned_m[self.i, 2] < -0.3)
                or (self.px4_timing and self.mode == Mode.AUTO_TAKEOFF)  # spooling up to climb
            )
            if (
                on_ground and not wants_up
            ):  # PX4's land detector needs low thrust, i.e. no climb demand
                if self.landed_since_s is None:
                    self.landed_since_s = now_s
                    if self.took_off:
                        out.broadcast(statustext("Landing detected"))
                if self.took_off:
                    limit, since = float(self.params["COM_DISARM_LAND"]), self.landed_since_s
                else:
                    limit, since = float(self.params["COM_DISARM_PRFLT"]), self.armed_at_s
                if limit > 0 and now_s - since >= limit:
                    self.disarm(
                        "Disarmed by landing"
                        if self.took_off
                        else "Disarmed by auto preflight disarming",
                        out,
                    )
            else:
                self.landed_since_s = None
        # navigator
        if self.mode == Mode.AUTO_TAKEOFF and self.armed and math.isfinite(self.takeoff_z_m):
            if abs(pos[2] - self.takeoff_z_m) < 0.15:
                self.hold_pos_ned_m = np.array(
                    [self.hold_pos_ned_m[0], self.hold_pos_ned_m[1], self.takeoff_z_m]
                )
                self.mode = Mode.AUTO_LOITER
        if self.mode == Mode.AUTO_RTL and self.armed:
            self._rtl_step(now_s, out)
        self._landed_state(on_ground)
        self._write_setpoints(now_s)

    def _detected_on_ground(self, now_s: float) -> bool:
        """PX4's land detector: with ``px4_timing`` ground contact must last 1.5 x
        LNDMC_TRIG_TIME (ground contact -> maybe landed -> landed) before it says landed."""
        contact = self._on_ground()
        if not contact:
            self.ground_since_s = math.nan
            return False
        if not math.isfinite(self.ground_since_s) and self.ground_since_s != -math.inf:
            self.ground_since_s = now_s
        if not self.px4_timing or not self.took_off:
            return True
        return now_s - self.ground_since_s >= 1.5 * float(self.params["LNDMC_TRIG_TIME"])

    def _geofence_check(self, now_s: float, out: Outbox) -> None:
        """PX4's geofence: max distance from home / height above home -> GF_ACTION, once per
        breach, in every mode (OFFBOARD included). 0 disables a limit (PX4 default)."""
        hor = float(self.params["GF_MAX_HOR_DIST"])
        ver = float(self.params["GF_MAX_VER_DIST"])
        if not self.armed or (hor <= 0 and ver <= 0) or self._on_ground():
            self.geofence_breached = False
            return
        pos = self._pos()
        d_hor = math.hypot(pos[0] - self.home_ned_m[0], pos[1] - self.home_ned_m[1])
        up = self.home_ned_m[2] - pos[2]
        if not ((hor > 0 and d_hor > hor) or (ver > 0 and up > ver)):
            self.geofence_breached = False
            return
        if self.geofence_breached:
            return
        self.geofence_breached = True
        act = int(self.params["GF_ACTION"])
        log.info(
            "vehicle %d: geofence breached (%.1f m from home, %.1f m up)", self.sysid, d_hor, up
        )
        out.broadcast(statustext("Geofence violation", MAV_SEVERITY_CRITICAL))
        if act <= 1:
            return
        if act == 4:
            self.terminate(now_s, out)
            return
        mode = {2: Mode.AUTO_LOITER, 3: Mode.AUTO_RTL, 5: Mode.AUTO_LAND}.get(act, Mode.AUTO_LOITER)
        out.broadcast(statustext("Failsafe activated", MAV_SEVERITY_CRITICAL))
        self.failsafe = True
        self.set_mode(mode, now_s, out)

    def _offboard_loss_action(self, now_s: float, out: Outbox) -> None:
        act = int(self.params["COM_OBL_RC_ACT"])
        # 0 Position, 1 Altitude, 2 Stabilized are manual modes. Measured on PX4 v1.16 SITL
        # (SIH, no RC): the stock COM_OBL_RC_ACT = 0 switched to POSCTL and the vehicle
        # descended at ~1 m/s (4.1 -> 1.2 m in 3 s), not Hold. Without RC the sim does that
        # (see _write_setpoints); with RC the pilot has the sticks (position hold here).
        chain = {
            0: Mode.POSCTL,
            1: Mode.ALTCTL,
            2: Mode.STABILIZED,
            3: Mode.AUTO_RTL,
            4: Mode.AUTO_LAND,
            5: Mode.AUTO_LOITER,
        }
        if act == 6:
            self.terminate(now_s, out)
            return
        if act == 7:
            self.disarm("Disarmed by failsafe", out)
            self.armed = False
            return
        mode = chain.get(act, Mode.AUTO_LOITER)
        if mode not in _MANUAL_MODES and not self.can_run(mode, now_s)[0]:
            mode = Mode.AUTO_LAND
        self.set_mode(mode, now_s, out)

    def _battery_checks(self, now_s: float, out: Outbox) -> None:
        frac = float(self.dyn.state.battery_frac[self.i])
        level = 0
        if frac < float(self.params["BAT_EMERGEN_THR"]):
            level = 3
        elif frac < float(self.params["BAT_CRIT_THR"]):
            level = 2
        elif frac < float(self.params["BAT_LOW_THR"]):
            level = 1
        if level <= self.battery_level:
            self.battery_level = min(self.battery_level, level)
            return
        self.battery_level = level
        text = {
            1: "Low battery level! Return advised",
            2: "Critical battery level! Land or return",
            3: "Emergency battery level! Landing",
        }[level]
        out.broadcast(
            statustext(text, MAV_SEVERITY_CRITICAL if level > 1 else MAV_SEVERITY_WARNING)
        )
        act = int(self.params["COM_LOW_BAT_ACT"])
        if not self.armed or self._on_ground() or act == 0:
            return
        if level == 3 or (level == 2 and act == 2):
            self.failsafe = True
            self.set_mode(Mode.AUTO_LAND, now_s, out)
        elif level == 2 and act == 3:
            self.failsafe = True
            self.set_mode(Mode.AUTO_RTL, now_s, out)

    def _rtl_step(self, now_s: float, out: Outbox) -> None:
        pos = self._pos()
        if self.rtl_phase == 0:
            self.rtl_target_z = min(pos[2], -float(self.params["RTL_RETURN_ALT"]))
            self.rtl_phase = 1
        if self.rtl_phase == 1 and abs(pos[2] - self.rtl_target_z) < 0.3:
            self.rtl_phase = 2
        if self.rtl_phase == 2 and math.hypot(*(pos[:2] - self.home_ned_m[:2])) < 0.5:
            self.rtl_phase = 3
            out.broadcast(statustext("RTL: land at home"))

    def _takeoff_delay_s(self) -> float:
        """Take-off command -> the climb starts (px4_timing): spool-up, then 3/4 of the ramp
        (PX4's ramp starts below hover thrust; fitted: climb ~4.5 s after START)."""
        if not self.px4_timing:
            return 0.0
        return float(self.params["COM_SPOOLUP_TIME"]) + 0.75 * float(self.params["MPC_TKO_RAMP_T"])

    def _landed_state(self, on_ground: bool) -> None:
        # PX4's land detector: "when not armed, consider to be landed" (a killed vehicle still
        # falling says ON_GROUND; an agent must not read it as a vehicle to fly)
        if on_ground or not self.armed:
            self.landed_state = LANDED_ON_GROUND
        elif self.mode == Mode.AUTO_TAKEOFF:
            self.landed_state = LANDED_TAKEOFF
        elif self.mode == Mode.AUTO_LAND or (self.mode == Mode.AUTO_RTL and self.rtl_phase == 3):
            self.landed_state = LANDED_LANDING
        else:
            self.landed_state = LANDED_IN_AIR

    def _write_setpoints(self, now_s: float) -> None:
        sp = self.dyn.setpoints
        i = self.i
        thrust = self.armed and not self.motor_failed and not self.terminated
        sp.armed[i] = self.armed
        sp.thrust_on[i] = thrust
        nan3 = (math.nan, math.nan, math.nan)
        pos_sp, vel_sp = nan3, nan3
        yaw_sp, yaw_rate_sp = math.nan, math.nan
        max_xy = math.inf
        pos = self._pos()
        if not thrust:
            pass
        elif self.mode == Mode.OFFBOARD:
            pos_sp, vel_sp = tuple(self.ob_pos_ned_m), tuple(self.ob_vel_ned_m_s)
            yaw_sp, yaw_rate_sp = self.ob_yaw_rad, self.ob_yaw_rate_rad_s
        elif self.mode == Mode.AUTO_TAKEOFF:
            h = self.hold_pos_ned_m
            climb_s = now_s - self.takeoff_started_s - self._takeoff_delay_s()
            if not math.isfinite(self.takeoff_z_m):
                pos_sp = (h[0], h[1], 0.0)
            elif self.px4_timing and climb_s < 0.0:  # spool-up and the start of the ramp
                pos_sp = (h[0], h[1], math.nan)
                vel_sp = (0.0, 0.0, 0.0) if pos[2] < -0.05 else (0.0, 0.0, 0.2)
            elif pos[2] - self.takeoff_z_m > 1.0:
                v = float(self.params["MPC_TKO_SPEED"])
                if self.px4_timing:  # the smooth (jerk-limited) climb of PX4's take-off ramp
                    tau = max(float(self.params["MPC_TKO_RAMP_T"]), 1e-3)
                    v *= 1.0 - math.exp(-climb_s / tau)
                pos_sp, vel_sp = ((h[0], h[1], math.nan), (0.0, 0.0, -v))
            else:
                pos_sp = (h[0], h[1], self.takeoff_z_m)
            yaw_sp = self.ob_yaw_rad if math.isfinite(self.ob_yaw_rad) else math.nan
        elif self.mode == Mode.AUTO_LAND or (self.mode == Mode.AUTO_RTL and self.rtl_phase == 3):
            alt = -pos[2]
            lo, hi = float(self.params["MPC_LAND_ALT2"]), float(self.params["MPC_LAND_ALT1"])
            v_land, v_max = (
                float(self.params["MPC_LAND_SPEED"]),
                float(self.params["MPC_Z_VEL_MAX_DN"]),
            )
            v = (
                v_land
                if alt <= lo
                else v_max
                if alt >= hi
                else v_land + (v_max - v_land) * (alt - lo) / max(hi - lo, 1e-6)
            )
            if self.px4_timing and alt <= float(self.params["MPC_LAND_ALT3"]):
                v = float(self.params["MPC_LAND_CRWL"])  # the last metre at crawl speed
            h = self.hold_pos_ned_m if self.mode == Mode.AUTO_LAND else self.home_ned_m
            if self.gps_ok:
                pos_sp, vel_sp = (h[0], h[1], math.nan), (0.0, 0.0, v)
            else:
                vel_sp = (0.0, 0.0, v)
        elif self.mode == Mode.AUTO_RTL:
            max_xy = self.cruise_m_s
            if self.rtl_phase <= 1:
                h = self.hold_pos_ned_m
                pos_sp = (h[0], h[1], self.rtl_target_z)
            else:
                pos_sp = (self.home_ned_m[0], self.home_ned_m[1], self.rtl_target_z)
        elif self.mode == Mode.AUTO_LOITER:
            h = self.hold_pos_ned_m
            pos_sp = (h[0], h[1], h[2])
            max_xy = self.cruise_m_s
        elif self.has_rc:  # manual modes, sticks centred: hold position
            pos_sp = tuple(pos)
        else:  # manual mode without RC (offboard-loss fallback): PX4 SITL descended at ~1 m/s
            h = self.hold_pos_ned_m
            pos_sp = (h[0], h[1], math.nan)
            vel_sp = (0.0, 0.0, float(self.params["MPC_Z_VEL_MAX_DN"]))
        sp.pos_sp_ned_m[i] = pos_sp
        sp.vel_sp_ned_m_s[i] = vel_sp
        sp.yaw_sp_rad[i] = yaw_sp
        sp.yaw_rate_sp_rad_s[i] = yaw_rate_sp
        sp.max_speed_xy_m_s[i] = max_xy
