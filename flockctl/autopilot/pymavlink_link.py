"""AutopilotLink over pymavlink-as-a-codec and the project's own asyncio I/O (the default).

pymavlink is used only for its generated MAVLink 2 dialect (``pymavlink.dialects.v20.common``):
encoding and decoding frames. No ``mavutil``: sockets, serial, timing, target discovery,
retries and state are ours (``transport.py``, ``_core.py``). Importing the v20 dialect module
directly makes frames MAVLink 2 regardless of the ``MAVLINK20`` environment variable (which
only matters to ``mavutil``).

PX4 behaviour handled here (see ``docs/autopilot.md``):
- target = the first HEARTBEAT from compid 1 with a real autopilot (or ``target_system``);
- GCS-type HEARTBEAT at 1 Hz from (250, 191) by default;
- SET_MESSAGE_INTERVAL for the streams we use, others off;
- COMMAND_ACK matched on command id, sender (target sys/comp 1) and our ids; IN_PROGRESS
  extends the wait; retries like MAVSDK (0.5 s x 4);
- DO_SET_MODE: the first ACCEPTED is not trusted; success = HEARTBEAT.custom_mode shows the
  mode; a second, non-ACCEPTED ACK (PX4 commander) fails the command at once;
- takeoff p7 = home AMSL + altitude; reserved params NaN (PX4's "use default");
- Hold before arming unless in Hold/Takeoff (PX4 re-arms into the last mode: OFFBOARD
  without a stream is denied);
- OFFBOARD: stream >= ``offboard_prestream_s`` first, then DO_SET_MODE 1/6/0.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import struct
import time
from collections import defaultdict

from pymavlink.dialects.v20 import common as mavlink2

from flockctl.errors import CommandRejected, LinkError

from ._core import NAN, LinkCore
from .port import (
    ZERO_SETPOINT,
    FlightMode,
    HomePosition,
    LandedState,
    LinkOptions,
    VelocitySetpoint,
    decode_px4_custom_mode,
    px4_main_sub_mode,
)
from .transport import Transport, make_transport
from .url import MavlinkUrl, parse_url

log = logging.getLogger(__name__)

__all__ = ["PymavlinkLink"]

# MAVLink constants (numbers, so they are visible here and do not depend on dialect names)
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_ACTIVE = 4
MAV_FRAME_LOCAL_NED = 1
MAV_SYS_STATUS_PREARM = 0x10000000  # SYS_STATUS sensor bit MAV_SYS_STATUS_PREARM_CHECK
FORCE_DISARM_MAGIC = 21196
TYPE_MASK_VELOCITY = 0x0DC7  # 3527: velocity only, yaw and yaw rate ignored
TYPE_MASK_VELOCITY_YAW = 0x09C7  # 2503: velocity + absolute yaw (as MAVSDK)
_SP_MSG = mavlink2.MAVLink_set_position_target_local_ned_message
_SP_PAYLOAD = struct.Struct("<IfffffffffffHBBB")  # its wire order (the dialect's own format)
_V2_HEADER = struct.Struct("<BBBBBBBHB")  # MAVLink 2 header, pymavlink's MAVLink_header.pack
_SP_CRC_EXTRA = bytes((_SP_MSG.crc_extra,))


def pack_setpoint_frame(mav, time_boot_ms: int, target_system: int, target_component: int,
                        type_mask: int, vn_m_s: float, ve_m_s: float, vd_m_s: float,
                        yaw_rad: float) -> bytes:
    """One unsigned MAVLink 2 SET_POSITION_TARGET_LOCAL_NED frame (velocity and yaw fields, the
    rest zero) at ``mav``'s seq and ids: the bytes pymavlink's encode + pack make, without its
    message object (~3x faster; tests/autopilot/test_pymavlink_unit.py pins the bytes).
    Raises struct.error where pymavlink's pack would."""
    payload = _SP_PAYLOAD.pack(time_boot_ms, 0.0, 0.0, 0.0, vn_m_s, ve_m_s, vd_m_s, 0.0, 0.0, 0.0,
                               yaw_rad, 0.0, type_mask, target_system, target_component,
                               MAV_FRAME_LOCAL_NED)
    payload = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 trailing-zero truncation
    frame = _V2_HEADER.pack(253, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                            _SP_MSG.id & 0xFFFF, _SP_MSG.id >> 16) + payload
    crc = mavlink2.x25crc(frame[1:])
    crc.accumulate(_SP_CRC_EXTRA)
    return frame + struct.pack("<H", crc.crc)


_RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
    7: "COMMAND_LONG_ONLY",
    8: "COMMAND_INT_ONLY",
    9: "COMMAND_UNSUPPORTED_MAV_FRAME",
}
_COMMAND_NAMES = {
    MAV_CMD_NAV_LAND: "NAV_LAND",
    MAV_CMD_NAV_TAKEOFF: "NAV_TAKEOFF",
    MAV_CMD_DO_SET_MODE: "DO_SET_MODE",
    MAV_CMD_COMPONENT_ARM_DISARM: "COMPONENT_ARM_DISARM",
    MAV_CMD_SET_MESSAGE_INTERVAL: "SET_MESSAGE_INTERVAL",
    MAV_CMD_REQUEST_MESSAGE: "REQUEST_MESSAGE",
}
# commands whose effect shows in HEARTBEAT: after their ACK we ask for one at once
_STATE_COMMANDS = frozenset(
    {MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF, MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM}
)
# MAV_PARAM_TYPE -> struct format of the value carried bytewise in the float (PX4 style)
_PARAM_INT_FORMATS = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}
MAV_PARAM_TYPE_REAL32 = 9
MAV_PARAM_TYPE_INT32 = 6


def format_flight_sw_version(autopilot_type: int | None, sw: int) -> str:
    """AUTOPILOT_VERSION.flight_sw_version (major << 24 | minor << 16 | patch << 8 | type)."""
    name = {12: "PX4", 3: "ArduPilot"}.get(autopilot_type or -1, f"autopilot {autopilot_type}")
    major, minor, patch, kind = sw >> 24 & 0xFF, sw >> 16 & 0xFF, sw >> 8 & 0xFF, sw & 0xFF
    suffix = {255: "", 192: "-rc", 128: "-beta", 64: "-alpha"}.get(kind, "-dev")
    return f"{name} v{major}.{minor}.{patch}{suffix}"


def result_name(result: int) -> str:
    return _RESULT_NAMES.get(int(result), f"RESULT_{int(result)}")


def decode_param_value(value: float, param_type: int) -> int | float:
    """PARAM_VALUE.param_value -> Python value; integer types are bytewise in the float (PX4)."""
    fmt = _PARAM_INT_FORMATS.get(int(param_type))
    if fmt is None:
        return float(value)
    raw = struct.pack("<f", value)
    return struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0]


def encode_param_value(value: float, param_type: int) -> float:
    """Python value -> the float to put in PARAM_SET.param_value (bytewise for integer types)."""
    fmt = _PARAM_INT_FORMATS.get(int(param_type))
    if fmt is None:
        return float(value)
    if not float(value).is_integer():
        raise ValueError(f"integer parameter needs an integer value, got {value!r}")
    raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
    return struct.unpack("<f", raw)[0]


class PymavlinkLink(LinkCore):
    """AutopilotLink on pymavlink's codec and asyncio sockets/serial. See module docstring.

    ``PymavlinkLink(url, options=None, *, signing_key=None, accept_unsigned=True)``;
    ``signing_key`` (32 bytes) signs every outgoing frame (MAVLink 2 signing, link id 0) and
    checks incoming signatures; unsigned frames are accepted unless ``accept_unsigned=False``.
    """

    kind = "pymavlink"

    def __init__(
        self,
        url: str | MavlinkUrl,
        options: LinkOptions | None = None,
        *,
        signing_key: bytes | None = None,
        accept_unsigned: bool = True,
    ) -> None:
        super().__init__(options or LinkOptions())
        self.url = url if isinstance(url, MavlinkUrl) else parse_url(url)
        o = self.options
        self._mav = mavlink2.MAVLink(
            None, srcSystem=o.source_system, srcComponent=o.source_component
        )
        self._mav.robust_parsing = True
        if signing_key is not None:
            if not isinstance(signing_key, (bytes, bytearray)) or len(signing_key) != 32:
                raise ValueError("signing_key must be 32 bytes")
            self._mav.signing.secret_key = bytes(signing_key)
            self._mav.signing.sign_outgoing = True
            self._mav.signing.link_id = 0
            # 10 us units since 2015-01-01 (MAVLink signing epoch)
            self._mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
            if accept_unsigned:
                self._mav.signing.allow_unsigned_callback = lambda _mav, _msgid: True
        self._transport: Transport = make_transport(self.url, self._on_bytes)
        self._target_system: int | None = None
        self._ack_waiters: dict[int, list[asyncio.Queue[int]]] = defaultdict(list)
        self._param_waiters: dict[str, list[asyncio.Queue[tuple[float, int]]]] = defaultdict(list)
        self._param_types: dict[str, int] = {}
        self._locks: dict[int | str, asyncio.Lock] = defaultdict(asyncio.Lock)
        self._stream_on = asyncio.Event()
        self._stream_started_s = NAN
        self._last_sp_loop_s = -math.inf  # loop time of the last setpoint sent (any)
        self._last_new_sp_loop_s = -math.inf  # loop time of the last new value from the agent
        self._hb_request_s = -math.inf
        self._starting_offboard = False
        self._armed_at_s = NAN
        self._boot_s = self._clock()
        self._version_msg = None  # the last AUTOPILOT_VERSION
        # counters (monitoring and tests)
        self.rx_messages = 0
        self.rx_bad = 0
        self.rx_foreign = 0
        self.tx_messages = 0
        self.setpoints_sent = 0
        self.message_intervals_acked = 0

    # ------------------------------------------------------------------ lifecycle
    async def _open(self) -> None:
        await self._transport.open()
        self._spawn(self._heartbeat_loop(), "gcs-heartbeat")
        self._spawn(self._stream_loop(), "setpoint-stream")

    async def _close_transport(self) -> None:
        self._stream_on.clear()
        self._transport.close()

    @property
    def local_address(self) -> tuple | None:
        """The bound (host, port) of a UDP link (useful with ``udpin:...:0``)."""
        return getattr(self._transport, "local_address", None)

    async def connect(self, timeout_s: float = 10.0) -> None:
        if self._tasks is None:
            raise LinkError("open the link first: 'async with link: await link.connect()'")
        try:
            await self.wait_for(lambda t: t.link_alive, timeout_s)
        except TimeoutError:
            sig = self._mav.signing
            why = ""
            if sig.secret_key is not None and (sig.badsig_count or sig.reject_count):
                why = (f"; signing: {sig.badsig_count} bad signatures, {sig.reject_count} refused"
                       " (a wrong key, or the autopilot's signing clock more than 60 s behind ours)")
            raise LinkError(
                f"{self.url}: no HEARTBEAT from an autopilot (compid {self.options.target_component}"
                f"{', sysid ' + str(self.options.target_system) if self.options.target_system else ''})"
                f" within {timeout_s:g} s (received {self._transport.bytes_in} bytes, {self.rx_bad} bad,"
                f" {self.rx_foreign} frames from other systems{why})"
            ) from None
        self._connected = True
        self._send_gcs_heartbeat()
        self._spawn(self._setup_streams(), "stream-setup")
        log.info("%s: connected to sysid %d via %s", self.kind, self._target_system, self.url)

    def _link_restored(self) -> None:
        # a rebooted PX4 is back at its default stream rates: ask again
        if not self._closed:
            self._spawn(self._setup_streams(), "stream-setup")

    # ------------------------------------------------------------------ receive path
    def _reset_parser(self) -> None:
        m = self._mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _on_bytes(self, data: bytes, addr: tuple | None, is_datagram: bool) -> None:
        try:
            msgs = self._mav.parse_buffer(data)
        except Exception as e:  # noqa: BLE001 - malformed input must never break the link
            self.rx_bad += 1
            log.debug("%s: undecodable input dropped (%s)", self.kind, e)
            self._reset_parser()
            return
        if is_datagram and self._mav.buf_len() > 0:
            self.rx_bad += 1  # a truncated frame at the end of a datagram
            self._reset_parser()
        for m in msgs or ():
            try:
                self._handle(m, addr)
            except Exception:  # a decoding bug for one message must not kill the link
                self.rx_bad += 1
                log.exception("%s: error handling %s", self.kind, m.get_type())

    def _handle(self, m, addr: tuple | None) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            self.rx_bad += 1
            return
        if mtype == "UNKNOWN" or mtype.startswith("UNKNOWN_"):
            return
        src_sys = m.get_srcSystem()
        src_comp = m.get_srcComponent()
        o = self.options
        if self._target_system is None:
            if (
                mtype == "HEARTBEAT"
                and src_comp == o.target_component
                and m.autopilot != MAV_AUTOPILOT_INVALID
                and m.type != MAV_TYPE_GCS
                and (o.target_system is None or src_sys == o.target_system)
            ):
                self._target_system = src_sys
                self._state.system_id = src_sys
                self._transport.latch(addr)
                log.info("%s: autopilot found: sysid %d compid %d", self.kind, src_sys, src_comp)
            else:
                self.rx_foreign += 1
                return
        if src_sys != self._target_system or src_comp != o.target_component:
            self.rx_foreign += 1
            return
        if addr is not None and self._transport.peer is not None and addr != self._transport.peer:
            if self.link_alive:
                self.rx_foreign += 1
                return
            self._transport.latch(addr)  # the vehicle came back from another address
        self.rx_messages += 1
        s = self._state
        s.received_s = self._clock()
        if mtype == "HEARTBEAT":
            s.armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            s.mode = (
                decode_px4_custom_mode(m.custom_mode)
                if m.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                else FlightMode.UNKNOWN
            )
            s.system_status = int(m.system_status)
            s.autopilot_type = int(m.autopilot)
            if s.armed and not math.isfinite(self._armed_at_s):
                self._armed_at_s = self._clock()
            elif not s.armed:
                self._armed_at_s = NAN
            self._heartbeat_seen()
            return
        if mtype == "GLOBAL_POSITION_INT":
            s.lat_deg = m.lat * 1e-7
            s.lon_deg = m.lon * 1e-7
            s.alt_amsl_m = m.alt * 1e-3
            s.rel_alt_m = m.relative_alt * 1e-3
            s.vel_ned_m_s = (m.vx * 0.01, m.vy * 0.01, m.vz * 0.01)
            s.heading_deg = NAN if m.hdg == 65535 else m.hdg * 0.01
            self._notify_position()
            return
        if mtype == "EXTENDED_SYS_STATE":
            try:
                s.landed_state = LandedState(m.landed_state)
            except ValueError:
                s.landed_state = LandedState.UNDEFINED
        elif mtype == "COMMAND_ACK":
            ours = m.target_system in (0, o.source_system)
            if ours and m.target_component in (0, o.source_component):
                for q in self._ack_waiters.get(m.command, ()):
                    q.put_nowait(int(m.result))
                if m.result == MAV_RESULT_ACCEPTED and m.command in _STATE_COMMANDS:
                    self._request_heartbeat_soon()
        elif mtype == "PARAM_VALUE":
            name = (
                m.param_id.decode(errors="replace")
                if isinstance(m.param_id, bytes)
                else str(m.param_id)
            )
            name = name.rstrip("\x00")
            self._param_types[name] = int(m.param_type)
            for q in self._param_waiters.get(name, ()):
                q.put_nowait((float(m.param_value), int(m.param_type)))
        elif mtype == "HOME_POSITION":
            s.home = HomePosition(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
        elif mtype == "GPS_RAW_INT":
            s.gps_fix_type = int(m.fix_type)
            s.gps_satellites = 0 if m.satellites_visible == 255 else int(m.satellites_visible)
            h_acc = getattr(m, "h_acc", 0)  # MAVLink 2 extension, mm; 0 = unknown
            s.gps_h_acc_m = h_acc * 1e-3 if h_acc else NAN
        elif mtype == "ESTIMATOR_STATUS":
            s.ekf_flags = int(m.flags)
            s.ekf_pos_horiz_accuracy_m = float(m.pos_horiz_accuracy)
        elif mtype == "SYSTEM_TIME":
            if m.time_unix_usec > 0:
                s.vehicle_unix_time_s = m.time_unix_usec * 1e-6
                s.vehicle_time_offset_s = time.time() - s.vehicle_unix_time_s
        elif mtype == "AUTOPILOT_VERSION":
            self._version_msg = m
        elif mtype == "SYS_STATUS" or mtype == "BATTERY_STATUS":
            if mtype == "SYS_STATUS":
                s.sensors_health = int(m.onboard_control_sensors_health)
            if mtype == "SYS_STATUS" and m.onboard_control_sensors_present & MAV_SYS_STATUS_PREARM:
                s.armable = bool(m.onboard_control_sensors_health & MAV_SYS_STATUS_PREARM)
            if m.battery_remaining >= 0:
                s.battery_remaining_frac = m.battery_remaining / 100.0
        elif mtype == "STATUSTEXT":
            text = m.text.decode(errors="replace") if isinstance(m.text, bytes) else str(m.text)
            self._log_statustext(int(m.severity), text.rstrip("\x00"))
        else:
            return
        self._notify()

    # ------------------------------------------------------------------ send path
    def _send(self, msg) -> bool:
        try:
            buf = msg.pack(self._mav)
        except Exception as e:  # noqa: BLE001 - an unencodable field is a bug, never a crash
            log.error("%s: cannot encode %s: %s", self.kind, msg.get_type(), e)
            return False
        return self._send_frame(buf)

    def _send_frame(self, buf: bytes) -> bool:
        """A packed frame at the current seq on the wire; the seq moves on either way."""
        self._mav.seq = (self._mav.seq + 1) % 256
        ok = self._transport.send(buf)
        if ok:
            self.tx_messages += 1
        return ok

    def _send_gcs_heartbeat(self) -> None:
        self._send(
            self._mav.heartbeat_encode(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)
        )

    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self.options.gcs_heartbeat_rate_hz
        while True:
            if self._transport.sends_first or self._connected:
                self._send_gcs_heartbeat()
            await asyncio.sleep(period)

    def _request_heartbeat_soon(self) -> None:
        """REQUEST_MESSAGE(HEARTBEAT) now and 0.2 s later (fire and forget, >= 20 ms apart).

        PX4's receiver answers it by sending its HEARTBEAT stream once, so a command's effect
        is confirmed in milliseconds instead of waiting up to 1 s for the 1 Hz HEARTBEAT; the
        second request covers a commander that applies the change a moment after its ACK.
        If the vehicle does not support it, confirmation simply waits for the periodic one.
        """
        self._send_heartbeat_request()
        asyncio.get_running_loop().call_later(0.2, self._send_heartbeat_request)

    def _send_heartbeat_request(self) -> None:
        now = asyncio.get_running_loop().time()
        if self._closed or self._target_system is None or now - self._hb_request_s < 0.02:
            return
        self._hb_request_s = now
        hb = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
        msg = self._mav.command_long_encode(
            self._target_system, self.options.target_component, MAV_CMD_REQUEST_MESSAGE, 0,
            hb, 0, 0, 0, 0, 0, 0,
        )  # fmt: skip
        self._send(msg)

    def _time_boot_ms(self) -> int:
        return int((self._clock() - self._boot_s) * 1000) & 0xFFFFFFFF

    def _send_setpoint(self, sp: VelocitySetpoint) -> None:
        if self._target_system is None:
            return
        mask = TYPE_MASK_VELOCITY if sp.yaw_rad is None else TYPE_MASK_VELOCITY_YAW
        yaw = 0.0 if sp.yaw_rad is None else sp.yaw_rad
        if not self._mav.signing.sign_outgoing:  # the frame packed directly (same bytes)
            try:
                buf = pack_setpoint_frame(self._mav, self._time_boot_ms(), self._target_system,
                                          self.options.target_component, mask, sp.vn_m_s,
                                          sp.ve_m_s, sp.vd_m_s, yaw)
            except Exception as e:  # noqa: BLE001 - as _send: an unencodable field, never a crash
                log.error("%s: cannot encode SET_POSITION_TARGET_LOCAL_NED: %s", self.kind, e)
                buf = None
            if buf is not None and self._send_frame(buf):
                self.setpoints_sent += 1
            self._last_sp_loop_s = asyncio.get_running_loop().time()
            return
        msg = self._mav.set_position_target_local_ned_encode(
            self._time_boot_ms(),
            self._target_system,
            self.options.target_component,
            MAV_FRAME_LOCAL_NED,
            mask,
            0.0,
            0.0,
            0.0,
            sp.vn_m_s,
            sp.ve_m_s,
            sp.vd_m_s,
            0.0,
            0.0,
            0.0,
            yaw,
            0.0,
        )
        if self._send(msg):
            self.setpoints_sent += 1
        self._last_sp_loop_s = asyncio.get_running_loop().time()

    async def _stream_loop(self) -> None:
        """Keep the stream at its rate: re-send the latest setpoint when nothing went out for a
        period.

        While the agent sets values at about the stream rate its own sends are the stream, and
        a re-send goes out only if it is half a period late (so a tick a few ms late does not
        double the rate); while it is silent (pre-stream, staleness guard) the loop sends every
        period. Scheduling uses the event loop's clock.
        """
        loop = asyncio.get_running_loop()
        period = 1.0 / self.options.setpoint_rate_hz
        while True:
            await self._stream_on.wait()
            now = loop.time()
            agent_active = now - self._last_new_sp_loop_s < 2.0 * period
            due = self._last_sp_loop_s + period * (1.5 if agent_active else 1.0) - now
            if due > 0:
                await asyncio.sleep(due)
                continue
            self._send_setpoint(self._setpoint)

    def _stream_active(self) -> bool:
        return self._stream_on.is_set()

    async def _apply_setpoint(self, sp: VelocitySetpoint) -> None:
        """A new value goes on the wire at once, whatever the stream did just before (deferring
        it to the stream's cadence delayed it up to a period, or lost it to the next value)."""
        if not self._stream_on.is_set():
            self._stream_started_s = self._clock()
            self._stream_on.set()
        self._last_new_sp_loop_s = asyncio.get_running_loop().time()
        self._send_setpoint(sp)

    def _stop_stream(self) -> None:
        self._stream_on.clear()
        self._stop_guard()

    def _stream_stop_passive(self) -> None:
        if self._stream_active():
            self._send_setpoint(ZERO_SETPOINT)  # harmless outside OFFBOARD; no stale last value
        self._stop_stream()

    def _setpoint_stale(self) -> None:
        if self._starting_offboard:  # the link itself is pre-streaming: not the agent's silence
            self._arm_stale_timer()
            return
        super()._setpoint_stale()

    # ------------------------------------------------------------------ commands
    @contextlib.contextmanager
    def _ack_listener(self, command: int):
        q: asyncio.Queue[int] = asyncio.Queue()
        self._ack_waiters[command].append(q)
        try:
            yield q
        finally:
            self._ack_waiters[command].remove(q)

    def _last_text(self) -> str:
        st = self._state.statustexts
        return st[-1] if st else ""

    async def _command(
        self,
        command: int,
        params: tuple[float, ...],
        q: asyncio.Queue[int],
        *,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> int:
        """Send COMMAND_LONG until an ACK arrives; ACCEPTED -> returns, else CommandRejected."""
        if self._target_system is None:
            raise LinkError("no autopilot discovered yet")
        name = _COMMAND_NAMES.get(command, str(command))
        timeout_s = self.options.command_timeout_s if timeout_s is None else timeout_s
        retries = self.options.command_retries if retries is None else retries
        p = tuple(float(x) for x in params) + (NAN,) * (7 - len(params))
        loop = asyncio.get_running_loop()
        for attempt in range(1 + retries):
            self._send(
                self._mav.command_long_encode(
                    self._target_system,
                    self.options.target_component,
                    command,
                    min(attempt, 255),
                    *p,
                )
            )
            try:
                async with asyncio.timeout(timeout_s) as cm:
                    while True:
                        result = await q.get()
                        if result == MAV_RESULT_IN_PROGRESS:
                            cm.reschedule(loop.time() + 3.0)
                            continue
                        if result != MAV_RESULT_ACCEPTED:
                            raise CommandRejected(name, result_name(result), self._last_text())
                        return result
            except TimeoutError:
                continue
        raise LinkError(
            f"{name}: no COMMAND_ACK from sysid {self._target_system} after {1 + retries} tries"
        )

    async def _simple_command(self, command: int, params: tuple[float, ...]) -> None:
        self._require_connected()
        async with self._locks[command]:
            with self._ack_listener(command) as q:
                await self._command(command, params, q)

    async def _set_mode(self, mode: FlightMode) -> None:
        """DO_SET_MODE, confirmed by HEARTBEAT (PX4 sends ACCEPTED first, then the real result)."""
        self._require_connected()
        main, sub = px4_main_sub_mode(mode)
        what = f"DO_SET_MODE {mode.value}"
        async with self._locks[MAV_CMD_DO_SET_MODE]:
            with self._ack_listener(MAV_CMD_DO_SET_MODE) as q:
                try:
                    await self._command(
                        MAV_CMD_DO_SET_MODE,
                        (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0),
                        q,
                    )
                except CommandRejected as e:
                    raise CommandRejected(what, e.result, self._last_text()) from None
                try:
                    async with asyncio.timeout(self.options.mode_confirm_timeout_s):
                        while True:
                            while not q.empty():
                                r = q.get_nowait()
                                if r not in (MAV_RESULT_ACCEPTED, MAV_RESULT_IN_PROGRESS):
                                    raise CommandRejected(what, result_name(r), self._last_text())
                            if self._state.mode is mode:
                                return
                            await self._changed.wait()
                except TimeoutError:
                    pass
        await self._confirm(what, lambda t: t.mode is mode, timeout_s=1e-3)

    async def arm(self) -> None:
        self._require_connected()
        t = self.telemetry()
        if t.armed:
            return
        if t.mode not in (FlightMode.HOLD, FlightMode.TAKEOFF) and not (
            t.mode is FlightMode.OFFBOARD and self._stream_active()
        ):
            log.info("%s: switching %s -> HOLD before arming", self.kind, t.mode.value)
            await self._set_mode(FlightMode.HOLD)
        await self._wait_armable()
        await self._simple_command(MAV_CMD_COMPONENT_ARM_DISARM, (1, 0))
        await self._confirm("ARM", lambda t: t.armed)

    async def disarm(self) -> None:
        wanted, self._offboard_wanted = self._offboard_wanted, False  # our own mode change
        try:
            await self._simple_command(MAV_CMD_COMPONENT_ARM_DISARM, (0, 0))
        except BaseException:
            self._offboard_wanted = wanted
            raise
        self._stop_stream()
        await self._confirm("DISARM", lambda t: not t.armed)

    async def kill(self) -> None:
        """Forced disarm (motors stop, also in the air). Does not wait for other commands."""
        self._require_connected()
        self._stop_stream()
        with self._ack_listener(MAV_CMD_COMPONENT_ARM_DISARM) as q:
            await self._command(MAV_CMD_COMPONENT_ARM_DISARM, (0, FORCE_DISARM_MAGIC), q)
        await self._confirm("KILL", lambda t: not t.armed)

    async def _wait_home(self, timeout_s: float) -> HomePosition:
        if self._state.home is None:
            with contextlib.suppress(LinkError, CommandRejected):
                await self._simple_command(
                    MAV_CMD_REQUEST_MESSAGE, (mavlink2.MAVLINK_MSG_ID_HOME_POSITION,)
                )
            try:
                await self.wait_for(lambda t: t.home is not None, timeout_s)
            except TimeoutError:
                raise LinkError(
                    "no HOME_POSITION from the vehicle: cannot compute the AMSL takeoff altitude"
                ) from None
        assert self._state.home is not None
        return self._state.home

    async def takeoff(self, alt_m_above_home: float) -> None:
        """NAV_TAKEOFF to home AMSL + ``alt_m_above_home``; returns when climbing has begun.

        PX4 auto-disarms COM_DISARM_PRFLT (10 s) after arming without takeoff: call this
        right after :meth:`arm`. PX4 clamps the target to at least home + MIS_TAKEOFF_ALT.
        """
        self._require_connected()
        alt = float(alt_m_above_home)
        if not (math.isfinite(alt) and 0.0 < alt <= 1000.0):
            raise ValueError(
                f"takeoff altitude must be in (0, 1000] m above home, got {alt_m_above_home!r}"
            )
        home = await self._wait_home(2.0)
        if math.isfinite(self._armed_at_s) and self._clock() - self._armed_at_s > 8.0:
            log.warning(
                "%s: takeoff %.1f s after arming: PX4 may auto-disarm (COM_DISARM_PRFLT)",
                self.kind,
                self._clock() - self._armed_at_s,
            )
        await self._simple_command(
            MAV_CMD_NAV_TAKEOFF, (NAN, NAN, NAN, NAN, NAN, NAN, home.alt_amsl_m + alt)
        )
        await self._confirm(
            "NAV_TAKEOFF",
            lambda t: (
                t.mode is FlightMode.TAKEOFF
                or t.landed_state in (LandedState.TAKEOFF, LandedState.IN_AIR)
            ),
        )

    async def start_offboard(self) -> None:
        """Pre-stream the current setpoint (zero if none) for ``offboard_prestream_s``, then
        switch to OFFBOARD and confirm it from HEARTBEAT. The stream then runs until hold /
        land / RTL / disarm / kill / close, re-sending the latest setpoint at ``setpoint_rate_hz``.
        """
        self._require_connected()
        if self._state.mode is FlightMode.OFFBOARD and self._stream_active():
            self._offboard_wanted = True
            return
        self._starting_offboard = True
        try:
            if not self._stream_active():
                self._setpoint = ZERO_SETPOINT
                self._setpoint_set_s = self._clock()
                await self._apply_setpoint(ZERO_SETPOINT)
            wait = self.options.offboard_prestream_s - (self._clock() - self._stream_started_s)
            if wait > 0:
                await asyncio.sleep(wait)
            await self._set_mode(FlightMode.OFFBOARD)
            self._offboard_wanted = True
        finally:
            self._starting_offboard = False
        self._arm_stale_timer()

    async def _leave_offboard(self, mode: FlightMode) -> None:
        if self._stream_active():
            self._setpoint = ZERO_SETPOINT
            self._send_setpoint(ZERO_SETPOINT)
        self._offboard_wanted = False
        await self._set_mode(mode)
        self._stop_stream()

    async def hold(self) -> None:
        await self._leave_offboard(FlightMode.HOLD)

    async def return_to_launch(self) -> None:
        await self._leave_offboard(FlightMode.RTL)

    async def land(self) -> None:
        if self._stream_active():
            self._setpoint = ZERO_SETPOINT
            self._send_setpoint(ZERO_SETPOINT)
        self._offboard_wanted = False
        await self._simple_command(MAV_CMD_NAV_LAND, (NAN, NAN, NAN, NAN, NAN, NAN, NAN))
        await self._confirm("NAV_LAND", lambda t: t.mode is FlightMode.LAND or not t.armed)
        self._stop_stream()

    async def autopilot_version(self, timeout_s: float = 2.0) -> str | None:
        """REQUEST_MESSAGE AUTOPILOT_VERSION; ``"PX4 v1.16.0"`` (None if unanswered)."""
        self._require_connected()
        self._version_msg = None
        with contextlib.suppress(LinkError, CommandRejected):
            await self._simple_command(
                MAV_CMD_REQUEST_MESSAGE, (mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,)
            )
        with contextlib.suppress(TimeoutError):
            await self.wait_for(lambda _t: self._version_msg is not None, timeout_s)
        m = self._version_msg
        if m is None:
            return None
        return format_flight_sw_version(self._state.autopilot_type, int(m.flight_sw_version))

    # ------------------------------------------------------------------ parameters
    async def _param_exchange(self, name: str, send, what: str) -> tuple[float, int]:
        tries = 1 + self.options.command_retries
        q: asyncio.Queue[tuple[float, int]] = asyncio.Queue()
        self._param_waiters[name].append(q)
        try:
            for _ in range(tries):
                send()
                try:
                    async with asyncio.timeout(max(self.options.command_timeout_s, 0.5)):
                        return await q.get()
                except TimeoutError:
                    continue
        finally:
            self._param_waiters[name].remove(q)
        if not self.link_alive:
            raise LinkError(f"{what}: link lost")
        raise CommandRejected(
            what, "NO_SUCH_PARAM", f"no PARAM_VALUE for {name!r} after {tries} tries"
        )

    @staticmethod
    def _check_name(name: str) -> bytes:
        b = name.encode("ascii", errors="strict") if isinstance(name, str) else b""
        if not 1 <= len(b) <= 16:
            raise ValueError(f"parameter name must be 1..16 ASCII characters, got {name!r}")
        return b

    async def get_param(self, name: str) -> int | float:
        self._require_connected()
        b = self._check_name(name)
        async with self._locks["param:" + name]:
            value, ptype = await self._param_exchange(
                name,
                lambda: self._send(
                    self._mav.param_request_read_encode(
                        self._target_system, self.options.target_component, b, -1
                    )
                ),
                f"PARAM_REQUEST_READ {name}",
            )
        return decode_param_value(value, ptype)

    async def set_param(self, name: str, value: float) -> int | float:
        """Set a parameter; returns the value the vehicle echoed (CommandRejected if different)."""
        self._require_connected()
        b = self._check_name(name)
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not math.isfinite(value)
        ):
            raise ValueError(f"parameter {name}: value must be a finite number, got {value!r}")
        ptype = self._param_types.get(name)
        if ptype is None:
            await self.get_param(name)
            ptype = self._param_types.get(
                name, MAV_PARAM_TYPE_INT32 if isinstance(value, int) else MAV_PARAM_TYPE_REAL32
            )
        wire = encode_param_value(value, ptype)
        async with self._locks["param:" + name]:
            echoed, etype = await self._param_exchange(
                name,
                lambda: self._send(
                    self._mav.param_set_encode(
                        self._target_system, self.options.target_component, b, wire, ptype
                    )
                ),
                f"PARAM_SET {name}",
            )
        got = decode_param_value(echoed, etype)
        if not math.isclose(float(got), float(value), rel_tol=1e-6, abs_tol=1e-6):
            raise CommandRejected(
                f"PARAM_SET {name}", "VALUE_MISMATCH", f"vehicle kept {got!r}, wanted {value!r}"
            )
        return got

    # ------------------------------------------------------------------ streams
    async def _setup_streams(self) -> None:
        """SET_MESSAGE_INTERVAL for every configured stream (PX4: per link); best effort."""
        rates = dict(self.options.message_rates_hz)
        sent = 0
        with self._ack_listener(MAV_CMD_SET_MESSAGE_INTERVAL) as q:
            for name, hz in rates.items():
                msgid = getattr(mavlink2, f"MAVLINK_MSG_ID_{name}", None)
                if msgid is None:
                    log.warning("%s: unknown message %r in message_rates_hz", self.kind, name)
                    continue
                interval_us = -1.0 if hz == 0 else 1e6 / hz
                self._send(
                    self._mav.command_long_encode(
                        self._target_system,
                        self.options.target_component,
                        MAV_CMD_SET_MESSAGE_INTERVAL,
                        0,
                        msgid,
                        interval_us,
                        0,
                        0,
                        0,
                        0,
                        0,
                    )
                )
                sent += 1
            acked = refused = 0
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.5):
                    while acked + refused < sent:
                        if await q.get() == MAV_RESULT_ACCEPTED:
                            acked += 1
                        else:
                            refused += 1
        self.message_intervals_acked = acked
        log.info(
            "%s: message intervals: %d accepted, %d refused, %d unanswered",
            self.kind,
            acked,
            refused,
            sent - acked - refused,
        )
        if self._state.home is None:
            with contextlib.suppress(LinkError, CommandRejected):
                await self._simple_command(
                    MAV_CMD_REQUEST_MESSAGE, (mavlink2.MAVLINK_MSG_ID_HOME_POSITION,)
                )
