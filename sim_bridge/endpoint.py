"""MAVLink over UDP: one :class:`Link` per (vehicle, link kind), telemetry streams and builders.

Like PX4's mavlink module each link has its own codec (sequence numbers, signing state), its
own stream-interval table (SET_MESSAGE_INTERVAL is per link), and latches its partner from the
first datagram it receives; before that it sends to ``127.0.0.1:<remote port>``. Messages
produced during one loop tick are packed into as few datagrams as possible (as PX4 does),
after passing one by one through the link's :class:`~sim_bridge.faults.FaultyChannel`.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from .codec import LinkCodec, mavlink2, numpy_dtype
from .faults import FaultyChannel
from .geo import ned_to_geodetic
from .vehicle import attitude_from_accel

if TYPE_CHECKING:
    from .px4 import Commander

log = logging.getLogger(__name__)

__all__ = ["NORMAL_RATES_HZ", "ONBOARD_RATES_HZ", "STREAM_IDS", "Link", "Snapshot", "build_message"]

M = mavlink2
MAX_DATAGRAM = 1400  # MAVSDK reads 2 kB datagrams; stay below a typical MTU

# PX4 Mavlink::configure_streams_to_default(), ONBOARD and NORMAL modes (msg name -> Hz)
ONBOARD_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "GLOBAL_POSITION_INT": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "GPS_RAW_INT": 10.0,
    "HOME_POSITION": 0.5,
    "ALTITUDE": 10.0,
    "BATTERY_STATUS": 0.5,
    "VFR_HUD": 10.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "SYSTEM_TIME": 1.0,
    "POSITION_TARGET_LOCAL_NED": 10.0,
    "ESTIMATOR_STATUS": 1.0,
}
NORMAL_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "GLOBAL_POSITION_INT": 5.0,
    "LOCAL_POSITION_NED": 1.0,
    "ATTITUDE": 15.0,
    "ATTITUDE_QUATERNION": 10.0,
    "GPS_RAW_INT": 5.0,
    "HOME_POSITION": 0.5,
    "ALTITUDE": 1.0,
    "BATTERY_STATUS": 0.5,
    "VFR_HUD": 4.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "POSITION_TARGET_LOCAL_NED": 1.5,
    "ESTIMATOR_STATUS": 1.0,
}
_CLASSES = {
    "HEARTBEAT": M.MAVLink_heartbeat_message,
    "SYS_STATUS": M.MAVLink_sys_status_message,
    "EXTENDED_SYS_STATE": M.MAVLink_extended_sys_state_message,
    "GLOBAL_POSITION_INT": M.MAVLink_global_position_int_message,
    "LOCAL_POSITION_NED": M.MAVLink_local_position_ned_message,
    "ATTITUDE": M.MAVLink_attitude_message,
    "ATTITUDE_QUATERNION": M.MAVLink_attitude_quaternion_message,
    "GPS_RAW_INT": M.MAVLink_gps_raw_int_message,
    "HOME_POSITION": M.MAVLink_home_position_message,
    "ALTITUDE": M.MAVLink_altitude_message,
    "BATTERY_STATUS": M.MAVLink_battery_status_message,
    "VFR_HUD": M.MAVLink_vfr_hud_message,
    "GPS_GLOBAL_ORIGIN": M.MAVLink_gps_global_origin_message,
    "SYSTEM_TIME": M.MAVLink_system_time_message,
    "POSITION_TARGET_LOCAL_NED": M.MAVLink_position_target_local_ned_message,
    "ESTIMATOR_STATUS": M.MAVLink_estimator_status_message,
}
STREAM_IDS: dict[str, int] = {name: cls.id for name, cls in _CLASSES.items()}
_CLASS_BY_ID = {cls.id: cls for cls in _CLASSES.values()}
NAME_BY_ID = {v: k for k, v in STREAM_IDS.items()}

# SYS_STATUS sensor bits
_GYRO, _ACCEL, _MAG, _BARO, _GPS = 0x1, 0x2, 0x4, 0x8, 0x20
_RATE_CTL, _ATT_CTL, _YAW_CTL, _Z_CTL, _XY_CTL, _MOTORS = (
    0x400,
    0x800,
    0x1000,
    0x2000,
    0x4000,
    0x8000,
)
_AHRS, _BATTERY, _PREARM, _EXT = 0x200000, 0x2000000, 0x10000000, 0x80000000
_LANDED_ON_GROUND = 1  # EXTENDED_SYS_STATE.landed_state (px4.LANDED_ON_GROUND)
_SENSORS = _GYRO | _ACCEL | _MAG | _BARO | _GPS | _AHRS | _BATTERY
_CONTROLS = _RATE_CTL | _ATT_CTL | _YAW_CTL | _Z_CTL | _XY_CTL | _MOTORS
_NAN = math.nan
# ESTIMATOR_STATUS flags as PX4 v1.16's EKF2 reports them (measured on PX4 SIH; docs/sim_bridge.md):
# GNSS fused, flying: attitude, velocity (horizontal, vertical), position (horizontal relative and
# absolute, vertical absolute, above ground), predicted horizontal position (relative, absolute)
# = 0x37f; without GNSS only attitude, vertical velocity and the heights remain = 0x65. On the
# ground at rest EKF2 adds CONST_POS_MODE (its zero-motion aiding), GNSS or not: 0x3ff / 0xe5.
_EKF_OK = 0x1 | 0x2 | 0x4 | 0x8 | 0x10 | 0x20 | 0x40 | 0x100 | 0x200
_EKF_NO_GPS = 0x1 | 0x4 | 0x20 | 0x40
_EKF_AT_REST = 0x80  # CONST_POS_MODE


class Snapshot:
    """Telemetry view of all vehicles at one instant, in wire units.

    Each group of quantities is converted for every vehicle at once (numpy) the first time a
    stream asks for it, then kept: a tick that sends only GLOBAL_POSITION_INT converts no
    attitude. The values are those an eager conversion of the same state gives (a test pins
    them to it). Valid until the bridge's state changes: build it, use it, drop it within one
    tick. Python lists (``lat_e7``, ``local``, ...) for per-message builders; ``arrays`` holds the
    numpy forms for batch packing.
    """

    def __init__(self, bridge: Any) -> None:
        st = bridge.dyn.state
        self._st = st
        self._home = bridge.cfg.home
        self._home_z_m = bridge.home_z_m
        self._spawn_ned_m = bridge.spawn_ned_m
        self._pos_sp_ned_m = bridge.dyn.setpoints.pos_sp_ned_m
        # the estimate PX4 reports
        self._pos = st.pos_ned_m + bridge.gps_noise_m + bridge.est_pos_err_m
        self._vel = st.vel_ned_m_s + bridge.est_vel_err_m_s
        t = bridge.sim_t_s
        self.t_s = t
        self.time_boot_ms = int(t * 1000.0) & 0xFFFFFFFF
        self.time_usec = int(t * 1e6)
        self.unix_usec = int(time.time() * 1e6)
        self.arrays = _SnapshotArrays(self)

    # ---------------------------------------------------------------- numpy, all vehicles
    @cached_property
    def _geo(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(lat_e7, lon_e7, alt_mm, rel_alt_mm, alt AMSL m), each (N,)."""
        lat0, lon0, alt0 = self._home
        pos = self._pos
        lat, lon = ned_to_geodetic(pos[:, 0], pos[:, 1], lat0, lon0)
        alt = alt0 - pos[:, 2]
        rel = -(pos[:, 2] - self._home_z_m)
        return (
            np.round(lat * 1e7).astype(np.int64),
            np.round(lon * 1e7).astype(np.int64),
            np.round(alt * 1000.0).astype(np.int64),
            np.round(rel * 1000.0).astype(np.int64),
            alt,
        )

    @cached_property
    def _local(self) -> np.ndarray:
        """x, y, z, vx, vy, vz (N, 6), the vehicle's own origin (its spawn)."""
        return np.concatenate([self._pos - self._spawn_ned_m, self._vel], axis=1)

    @cached_property
    def _vel_cm(self) -> np.ndarray:
        return np.clip(np.round(self._vel * 100.0), -32767, 32767).astype(np.int64)

    @cached_property
    def _hdg_cdeg(self) -> np.ndarray:
        hdg = np.rad2deg(self._st.yaw_rad) % 360.0
        return np.round(hdg * 100.0).astype(np.int64) % 36000

    @cached_property
    def _roll_pitch(self) -> tuple[np.ndarray, np.ndarray]:
        return attitude_from_accel(self._st.acc_ned_m_s2, self._st.yaw_rad)

    @cached_property
    def _att(self) -> np.ndarray:
        """roll, pitch, yaw, yaw rate (N, 4)."""
        roll, pitch = self._roll_pitch
        return np.stack([roll, pitch, self._st.yaw_rad, self._st.yaw_rate_rad_s], axis=1)

    @cached_property
    def _quat(self) -> np.ndarray:
        roll, pitch = self._roll_pitch
        yaw = self._st.yaw_rad
        cr, sr = np.cos(roll / 2), np.sin(roll / 2)
        cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
        cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
        return np.stack(
            [
                cr * cp * cy + sr * sp * sy,
                sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy,
            ],
            axis=1,
        )

    @cached_property
    def _ground(self) -> tuple[np.ndarray, np.ndarray]:
        """(ground speed m/s, course over ground cdeg), each (N,)."""
        vel = self._vel
        gs = np.hypot(vel[:, 0], vel[:, 1])
        cog = np.where(gs > 0.1, np.rad2deg(np.arctan2(vel[:, 1], vel[:, 0])) % 360.0, 0.0)
        return gs, np.round(cog * 100.0).astype(np.int64) % 36000

    # ---------------------------------------------------------------- lists, per message
    @cached_property
    def lat_e7(self) -> list[int]:
        return self._geo[0].tolist()

    @cached_property
    def lon_e7(self) -> list[int]:
        return self._geo[1].tolist()

    @cached_property
    def alt_mm(self) -> list[int]:
        return self._geo[2].tolist()

    @cached_property
    def rel_alt_mm(self) -> list[int]:
        return self._geo[3].tolist()

    @cached_property
    def alt_amsl_m(self) -> list[float]:
        return self._geo[4].tolist()

    @cached_property
    def local(self) -> list[list[float]]:
        """x, y, z, vx, vy, vz (vehicle's own origin)."""
        return self._local.tolist()

    @cached_property
    def vel_cm(self) -> list[list[int]]:
        return self._vel_cm.tolist()

    @cached_property
    def hdg_cdeg(self) -> list[int]:
        return self._hdg_cdeg.tolist()

    @cached_property
    def att(self) -> list[list[float]]:
        """roll, pitch, yaw, yawrate."""
        return self._att.tolist()

    @cached_property
    def quat(self) -> list[list[float]]:
        return self._quat.tolist()

    @cached_property
    def groundspeed(self) -> list[float]:
        return self._ground[0].tolist()

    @cached_property
    def cog_cdeg(self) -> list[int]:
        return self._ground[1].tolist()

    @cached_property
    def battery_frac(self) -> list[float]:
        return self._st.battery_frac.tolist()

    @cached_property
    def sp_local(self) -> list[list[float]]:
        return (self._pos_sp_ned_m - self._spawn_ned_m).tolist()


class _SnapshotArrays:
    """``Snapshot.arrays``: the numpy forms by name, converted on first use."""

    _GET: dict[str, Callable[[Snapshot], np.ndarray]] = {
        "lat_e7": lambda s: s._geo[0],
        "lon_e7": lambda s: s._geo[1],
        "alt_mm": lambda s: s._geo[2],
        "rel_alt_mm": lambda s: s._geo[3],
        "vel_cm": lambda s: s._vel_cm,
        "hdg_cdeg": lambda s: s._hdg_cdeg,
        "local": lambda s: s._local,
        "att": lambda s: s._att,
        "quat": lambda s: s._quat,
    }

    def __init__(self, snap: Snapshot) -> None:
        self._snap = snap

    def __getitem__(self, name: str) -> np.ndarray:
        return self._GET[name](self._snap)

    def keys(self) -> list[str]:
        return list(self._GET)


def make_snapshot(bridge: Any) -> Snapshot:
    """The reported (noisy) state of every vehicle, converted to wire units as streams need it."""
    return Snapshot(bridge)


BATCH_MSGIDS = frozenset({30, 31, 32, 33})  # the high-rate streams, packed for all vehicles at once


def batch_payloads(msgid: int, snap: Snapshot, veh: np.ndarray) -> tuple[Any, list[bytes]]:
    """Full-length payloads of stream ``msgid`` for vehicles ``veh`` (int array), vectorised.

    Same values as :func:`build_message` (a test pins the bytes); GPS gating is the caller's.
    """
    cls = _CLASS_BY_ID[msgid]
    a = snap.arrays
    arr = np.zeros(len(veh), dtype=numpy_dtype(cls))
    arr["time_boot_ms"] = snap.time_boot_ms
    if msgid == 33:
        arr["lat"], arr["lon"] = a["lat_e7"][veh], a["lon_e7"][veh]
        arr["alt"], arr["relative_alt"] = a["alt_mm"][veh], a["rel_alt_mm"][veh]
        v = a["vel_cm"][veh]
        arr["vx"], arr["vy"], arr["vz"] = v[:, 0], v[:, 1], v[:, 2]
        arr["hdg"] = a["hdg_cdeg"][veh]
    elif msgid == 32:
        loc = a["local"][veh]
        for k, name in enumerate(("x", "y", "z", "vx", "vy", "vz")):
            arr[name] = loc[:, k]
    elif msgid == 30:
        att = a["att"][veh]
        arr["roll"], arr["pitch"], arr["yaw"], arr["yawspeed"] = (
            att[:, 0],
            att[:, 1],
            att[:, 2],
            att[:, 3],
        )
    else:  # 31
        q, att = a["quat"][veh], a["att"][veh]
        arr["q1"], arr["q2"], arr["q3"], arr["q4"] = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        arr["yawspeed"] = att[:, 3]
    raw = arr.tobytes()
    size = arr.dtype.itemsize
    return cls, [raw[k : k + size] for k in range(0, len(raw), size)]


def build_message(
    msgid: int, snap: Snapshot, i: int, cmd: Commander, bridge: Any
) -> tuple[Any, list[Any]] | None:
    """(message class, values in wire order) for stream ``msgid`` of vehicle ``i``, or None to skip."""
    cls = _CLASS_BY_ID.get(msgid)
    gps_ok = cmd.gps_ok
    if msgid == 0:
        return cls, [cmd.custom_mode, 2, 12, cmd.base_mode, cmd.system_status, 3]
    if msgid == 1:
        health = _SENSORS | _CONTROLS | _EXT
        if not gps_ok:
            health &= ~_GPS
        if cmd.armable():
            health |= _PREARM
        present = _SENSORS | _CONTROLS | _EXT | _PREARM
        enabled = (_SENSORS | _EXT) | (_CONTROLS if cmd.armed else 0)
        v_mv, cur_ca, rem = bridge.battery_wire(i)
        return cls, [present, enabled, health, 250, v_mv, cur_ca, 0, 0, 0, 0, 0, 0, rem, 0, 0, 0]
    if msgid == 245:
        return cls, [0, cmd.landed_state]
    if msgid == 33:
        if not gps_ok:
            return None
        vc = snap.vel_cm[i]
        return cls, [
            snap.time_boot_ms,
            snap.lat_e7[i],
            snap.lon_e7[i],
            snap.alt_mm[i],
            snap.rel_alt_mm[i],
            vc[0],
            vc[1],
            vc[2],
            snap.hdg_cdeg[i],
        ]
    if msgid == 32:
        if not gps_ok:
            return None
        return cls, [snap.time_boot_ms, *snap.local[i]]
    if msgid == 30:
        a = snap.att[i]
        return cls, [snap.time_boot_ms, a[0], a[1], a[2], 0.0, 0.0, a[3]]
    if msgid == 31:
        q = snap.quat[i]
        return cls, [
            snap.time_boot_ms,
            q[0],
            q[1],
            q[2],
            q[3],
            0.0,
            0.0,
            snap.att[i][3],
            0.0,
            0.0,
            0.0,
            0.0,
        ]
    if msgid == 24:
        mode = bridge.gps_mode(i)
        fix, sats, eph = (
            (bridge.cfg.gps_fix_type, 12, 70)
            if mode == "ok"
            else (2, 5, 450)
            if mode == "degraded"
            else (0, 0, 65535)
        )
        if mode == "lost":
            return cls, [
                snap.time_usec,
                0,
                0,
                0,
                eph,
                eph,
                65535,
                65535,
                fix,
                sats,
                0,
                0,
                0,
                0,
                0,
                0,
            ]
        return cls, [
            snap.time_usec,
            snap.lat_e7[i],
            snap.lon_e7[i],
            snap.alt_mm[i],
            eph,
            eph + 30,
            int(snap.groundspeed[i] * 100.0),
            snap.cog_cdeg[i],
            fix,
            sats,
            snap.alt_mm[i],
            max(10, round(2000.0 * float(bridge.gps_sigma_m[i]))),  # h_acc, mm (2 sigma)
            (eph + 30) * 10,
            30,
            0,
            0,
        ]
    if msgid == 242:
        h = bridge.home_wire(i)
        return cls, [
            h[0],
            h[1],
            h[2],
            h[3],
            h[4],
            h[5],
            1.0,
            0.0,
            0.0,
            0.0,
            _NAN,
            _NAN,
            _NAN,
            snap.time_usec,
        ]
    if msgid == 141:
        amsl = snap.alt_amsl_m[i]
        local_up = -snap.local[i][2]
        rel = snap.rel_alt_mm[i] / 1000.0
        return cls, [snap.time_usec, amsl, amsl, local_up, rel, _NAN, rel]
    if msgid == 147:
        v_mv, cur_ca, rem = bridge.battery_wire(i)
        level = cmd.battery_level
        # PX4 v1.16 SIH (measured on its GCS link): the pack's voltage in voltages[0], every
        # other cell UINT16_MAX (no cell voltages known)
        return cls, [
            int((1.0 - snap.battery_frac[i]) * 5000),
            -1,
            32767,
            v_mv,
            65535,
            65535,
            65535,
            65535,
            65535,
            65535,
            65535,
            65535,
            65535,
            cur_ca,
            0,
            0,
            1,
            rem,
            0,
            1 + level,
            0,
            0,
            0,
            0,
            0,
            0,
        ]
    if msgid == 74:
        loc = snap.local[i]
        hdg = int(snap.hdg_cdeg[i] // 100)
        throttle = 50 if cmd.armed and not cmd.motor_failed else 0
        return cls, [
            snap.groundspeed[i],
            snap.groundspeed[i],
            snap.alt_amsl_m[i],
            -loc[5],
            hdg,
            throttle,
        ]
    if msgid == 49:
        o = bridge.origin_wire(i)
        return cls, [o[0], o[1], o[2], snap.time_usec]
    if msgid == 2:
        return cls, [snap.unix_usec, snap.time_boot_ms]
    if msgid == 230:
        acc = bridge.estimator_accuracy_m(i)
        flags = _EKF_OK if gps_ok else _EKF_NO_GPS
        if cmd.landed_state == _LANDED_ON_GROUND and bridge.dyn.state.on_ground[i]:
            flags |= _EKF_AT_REST
        return cls, [snap.time_usec, 0.1, 0.2, 0.1, 0.1, 0.0, 0.0, acc, 1.5 * acc, flags]
    if msgid == 85:
        sp = snap.sp_local[i]
        vs = bridge.dyn.setpoints.vel_sp_ned_m_s[i]
        vals = [0.0 if not math.isfinite(x) else x for x in sp] + [
            0.0 if not math.isfinite(x) else float(x) for x in vs
        ]
        mask = (
            (0 if math.isfinite(sp[0]) else 0b111)
            | (0 if math.isfinite(vs[0]) else 0b111000)
            | 0b111000000
        )
        return cls, [
            snap.time_boot_ms,
            *vals,
            0.0,
            0.0,
            0.0,
            float(cmd.dyn.state.yaw_rad[i]),
            0.0,
            mask | 0x800,
            1,
        ]
    return None


class Link:
    """One MAVLink link of one vehicle (API or GCS), over one UDP socket."""

    def __init__(
        self,
        bridge: Any,
        vehicle: int,
        kind: str,
        remote: tuple[str, int],
        default_rates_hz: dict[str, float],
        rng: np.random.Generator,
        codec: LinkCodec,
    ) -> None:
        self.bridge = bridge
        self.vehicle = vehicle
        self.kind = kind
        self.remote = remote
        self.latched = False
        self.index = -1  # position in the bridge's link list
        self.codec = codec
        self.transport: asyncio.DatagramTransport | None = None
        self.local_port = 0
        self._buf: list[bytes] = []
        self._buf_len = 0
        self.tx_datagrams = 0
        self.rx_datagrams = 0
        self.rx_messages = 0
        self.default_interval_s: dict[int, float] = {msgid: -1.0 for msgid in STREAM_IDS.values()}
        for name, hz in default_rates_hz.items():
            self.default_interval_s[STREAM_IDS[name]] = 1.0 / hz if hz > 0 else -1.0
        self.interval_s: dict[int, float] = dict(self.default_interval_s)  # -1 = off
        clock = bridge.clock_now
        self.tx = FaultyChannel(self._enqueue, rng, clock)
        self.rx = FaultyChannel(bridge.dispatch_item, rng, clock)

    # ---------------------------------------------------------------- sending
    def send_msg(self, msg: Any) -> None:
        self.tx.send(self.codec.pack(msg))

    def send_fast(self, cls: Any, values: list[Any]) -> None:
        self.tx.send(self.codec.pack_fast(cls, values))

    def _enqueue(self, frame: bytes) -> None:
        if self._buf_len + len(frame) > MAX_DATAGRAM:
            self.flush()
        self._buf.append(frame)
        self._buf_len += len(frame)
        self.bridge.dirty_links.add(self)

    def flush(self) -> None:
        if not self._buf:
            return
        data = b"".join(self._buf)
        self._buf.clear()
        self._buf_len = 0
        if self.transport is None or self.transport.is_closing():
            return
        try:
            self.transport.sendto(data, self.remote)
            self.tx_datagrams += 1
        except OSError as exc:  # e.g. nobody listening yet: harmless
            log.debug("link %s/%d send failed: %s", self.kind, self.vehicle, exc)

    # ---------------------------------------------------------------- receiving
    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if not self.latched:  # PX4 latches its partner from the first datagram
            self.remote = (addr[0], addr[1])
            self.latched = True
            log.info(
                "vehicle %d %s link: partner %s:%d", self.vehicle + 1, self.kind, addr[0], addr[1]
            )
        self.rx_datagrams += 1
        for msg in self.codec.decode(data):
            self.rx_messages += 1
            self.rx.send((self, msg))

    # ---------------------------------------------------------------- intervals
    def set_interval(self, msgid: int, interval_us: float) -> bool:
        """SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, > 0 interval (us)."""
        if msgid not in self.default_interval_s:
            return False
        if not math.isfinite(interval_us):
            return False
        if interval_us < 0:
            new = -1.0
        elif interval_us == 0:
            new = self.default_interval_s[msgid]
        else:
            new = max(interval_us * 1e-6, 0.001)
        self.interval_s[msgid] = new
        self.bridge.on_interval_change(self, msgid)
        return True

    def interval_us(self, msgid: int) -> int:
        iv = self.interval_s.get(msgid)
        if iv is None:
            return 0
        return -1 if iv < 0 else round(iv * 1e6)


class LinkProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: Link) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            self.link.bridge.on_datagram(self.link, data, addr)
        except Exception:  # a datagram must never take the bridge down
            log.exception(
                "error handling datagram on vehicle %d %s link",
                self.link.vehicle + 1,
                self.link.kind,
            )

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable etc.
        log.debug("link %s/%d: %s", self.link.kind, self.link.vehicle, exc)


Dispatch = Callable[[Link, Any], None]
