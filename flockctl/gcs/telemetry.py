"""The vehicles' own telemetry on the ground station's MAVLink port (PX4's GCS link).

PX4 (and sim_bridge) send every vehicle's telemetry to a ground station on UDP 14550; a
telemetry radio does the same in the field. ``VehicleListener`` listens there (its own socket;
pymavlink's generated dialect as a codec only) and hands each vehicle's autopilot-reported
position (GLOBAL_POSITION_INT, converted into the swarm's ENU frame), flight mode, armed state,
landed state (EXTENDED_SYS_STATE), battery (SYS_STATUS, BATTERY_STATUS) and GNSS fix and
satellites (GPS_RAW_INT) to a callback, so a vehicle whose agent went silent is
still on the map. It also answers back on the same socket, to the address each vehicle's
telemetry came from (PX4's GCS link takes commands from its partner): ``send_command`` puts a
COMMAND_LONG to one system id (as a ground station: system 255, component 190), and each
COMMAND_ACK heard goes to ``on_ack``. That is how the operator lands a vehicle whose agent
died (PX4 holds it in the air until its battery ends). Optional: the flight never depends on it.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable

from flockctl.frames import Datum

log = logging.getLogger(__name__)

__all__ = ["GCS_COMPID", "GCS_SYSID", "GNSS_FIX_NAMES", "VehicleListener", "battery_from_status",
           "battery_from_sys_status", "enu_from_wgs84", "gnss_from_raw"]

#: The ground station's own MAVLink identity (QGroundControl's: system 255, MAV_COMP_ID_MISSIONPLANNER).
GCS_SYSID = 255
GCS_COMPID = 190
#: MAV_LANDED_STATE values in which the vehicle is off the ground (IN_AIR, TAKEOFF, LANDING).
IN_AIR_STATES = frozenset({2, 3, 4})
_LANDED_NAMES = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}


#: GPS_FIX_TYPE names, as a ground station shows them
GNSS_FIX_NAMES = {0: "NO_GPS", 1: "NO_FIX", 2: "2D", 3: "3D", 4: "DGPS", 5: "RTK_FLOAT",
                  6: "RTK_FIXED", 7: "STATIC", 8: "PPP"}
_U16_UNKNOWN = 65535


def battery_from_sys_status(voltage_mv: int, remaining_pct: int) -> dict:
    """SYS_STATUS's battery: volts (UINT16_MAX: unknown) and percent (-1: unknown), as
    ``battery_v`` / ``battery_pct`` (None when the autopilot does not know)."""
    v = int(voltage_mv)
    r = int(remaining_pct)
    return {"battery_v": None if v in (_U16_UNKNOWN, 0) else round(v / 1000.0, 2),
            "battery_pct": r if 0 <= r <= 100 else None}


def battery_from_status(voltages_mv, remaining_pct: int) -> dict:
    """BATTERY_STATUS's: the pack's volts from ``voltages`` - PX4 v1.16 puts the pack voltage in
    ``voltages[0]`` and UINT16_MAX in the rest when it knows no cell voltages (SIH does); with
    cells known, their sum - and percent (-1: unknown)."""
    cells = [int(x) for x in voltages_mv if int(x) not in (_U16_UNKNOWN, 0)]
    known = [int(x) for x in voltages_mv[1:] if int(x) != _U16_UNKNOWN]
    v = None
    if cells:
        v = round((sum(cells) if known else cells[0]) / 1000.0, 2)
    r = int(remaining_pct)
    return {"battery_v": v, "battery_pct": r if 0 <= r <= 100 else None}


def gnss_from_raw(fix_type: int, satellites: int) -> dict:
    """GPS_RAW_INT's fix type (a GPS_FIX_TYPE name) and satellites (255: unknown -> None)."""
    f, n = int(fix_type), int(satellites)
    return {"gnss_fix": GNSS_FIX_NAMES.get(f, str(f)), "gnss_fix_type": f,
            "satellites": None if n == 255 else n}


def enu_from_wgs84(datum: Datum) -> Callable[[float, float, float], tuple[float, float, float]]:
    """WGS84 (deg, deg, m) -> ENU about ``datum`` (m), linearised (under 1 cm within 400 m)."""
    a, e2 = 6378137.0, 6.69437999014e-3
    lat0 = math.radians(datum.lat_deg)
    s2 = math.sin(lat0) ** 2
    m_n = math.radians(1.0) * (a * (1 - e2) / (1 - e2 * s2) ** 1.5 + datum.alt_m)
    m_e = math.radians(1.0) * (a / math.sqrt(1 - e2 * s2) + datum.alt_m) * math.cos(lat0)

    def to(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        return (lon - datum.lon_deg) * m_e, (lat - datum.lat_deg) * m_n, alt - datum.alt_m

    return to


class VehicleListener(asyncio.DatagramProtocol):
    """MAVLink from any number of vehicles on one UDP port. ``on_vehicle(sysid, info)``."""

    def __init__(self, datum: Datum, on_vehicle: Callable[[int, dict], None],
                 on_fix: Callable[[int, float, float, float], None] | None = None,
                 on_ack: Callable[[int, int, int], None] | None = None,
                 signing_key: bytes | None = None):
        from pymavlink.dialects.v20 import common as mavlink

        from flockctl.autopilot import decode_px4_custom_mode

        self._mav = mavlink
        self._decode_mode = decode_px4_custom_mode
        self._parsers: dict[tuple, object] = {}
        self._to_enu = enu_from_wgs84(datum)
        self._on_vehicle = on_vehicle
        self._on_fix = on_fix
        self._last_fix: dict[int, float] = {}
        self._on_ack = on_ack
        #: where each vehicle's telemetry comes from (its GCS link): commands go back there
        self.addr: dict[int, tuple] = {}
        self._out = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        if signing_key is not None:  # vehicles that require MAVLink 2 signing (security.mavlink_signing)
            self._out.signing.secret_key = signing_key
            self._out.signing.link_id = 1
            self._out.signing.sign_outgoing = True
            # 10 us units since 2015-01-01 (MAVLink signing), moving forward
            self._out.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        self.transport: asyncio.DatagramTransport | None = None
        self.bad = 0

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        mav = self._parsers.get(addr)
        if mav is None:
            if len(self._parsers) > 1024:
                self._parsers.clear()
            mav = self._parsers[addr] = self._mav.MAVLink(None)
            mav.robust_parsing = True
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - garbage on the port
            self.bad += 1
            return
        for m in msgs:
            # only the autopilot (component 1) speaks for its vehicle: a companion computer's
            # messages forwarded on the same link (an agent's HEARTBEAT, its own SYS_STATUS)
            # would otherwise pass for the vehicle's mode, battery or a vehicle of its own
            if m.get_type() == "BAD_DATA" or m.get_srcComponent() != 1 or m.get_srcSystem() == GCS_SYSID:
                continue
            self.addr[m.get_srcSystem()] = addr  # the autopilot's GCS link
            self._handle(m)

    def send_command(self, sysid: int, command: int, params: tuple[float, ...] = (),
                     confirmation: int = 0) -> bool:
        """COMMAND_LONG ``command`` to system ``sysid`` (component 1, the autopilot), to the
        address its telemetry comes from. False if that vehicle was never heard here."""
        addr = self.addr.get(sysid)
        if addr is None or self.transport is None:
            return False
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if not all(math.isfinite(x) for x in p):
            raise ValueError("COMMAND_LONG params must be finite")
        msg = self._mav.MAVLink_command_long_message(sysid, 1, int(command), int(confirmation) & 0xFF, *p)
        self.transport.sendto(msg.pack(self._out), addr)
        return True

    def _handle(self, m) -> None:
        t = m.get_type()
        sysid = m.get_srcSystem()
        if t == "HEARTBEAT":
            if m.type == self._mav.MAV_TYPE_GCS:
                return
            mode = self._decode_mode(int(m.custom_mode))
            armed = bool(m.base_mode & self._mav.MAV_MODE_FLAG_SAFETY_ARMED)
            self._on_vehicle(sysid, {"mode": getattr(mode, "name", str(mode)), "armed": armed,
                                     "heartbeat": True})
        elif t == "EXTENDED_SYS_STATE":
            ls = int(m.landed_state)
            self._on_vehicle(sysid, {"landed_state": _LANDED_NAMES.get(ls, str(ls)),
                                     "in_air": ls in IN_AIR_STATES})
        elif t == "SYS_STATUS":
            self._on_vehicle(sysid, battery_from_sys_status(m.voltage_battery, m.battery_remaining))
        elif t == "BATTERY_STATUS":
            if int(m.id) == 0:  # the first battery (PX4 reports one per instance)
                # what SYS_STATUS does not say (it comes at 1 Hz, this at 0.5 Hz on PX4's link)
                got = battery_from_status(m.voltages, m.battery_remaining)
                self._on_vehicle(sysid, {k: v for k, v in got.items() if v is not None})
        elif t == "GPS_RAW_INT":
            self._on_vehicle(sysid, gnss_from_raw(m.fix_type, m.satellites_visible))
        elif t == "COMMAND_ACK":
            if self._on_ack is not None and m.target_system in (0, GCS_SYSID):
                self._on_ack(sysid, int(m.command), int(m.result))
        elif t == "GLOBAL_POSITION_INT":
            lat, lon, alt = m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3
            e, n, u = self._to_enu(lat, lon, alt)
            self._on_vehicle(sysid, {"pos_enu_m": [round(e, 3), round(n, 3), round(u, 3)],
                                     "vel_enu_m_s": [m.vy / 100.0, m.vx / 100.0, -m.vz / 100.0]})
            now = time.monotonic()
            if self._on_fix is not None and now - self._last_fix.get(sysid, 0.0) >= 0.2:
                self._last_fix[sysid] = now
                self._on_fix(sysid, lat, lon, alt)


async def open_listener(host: str, port: int, listener: VehicleListener) -> asyncio.DatagramTransport:
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(lambda: listener, local_addr=(host, port))
    return transport
