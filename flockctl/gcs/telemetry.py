"""The vehicles' own telemetry on the ground station's MAVLink port (PX4's GCS link).

PX4 (and sim_bridge) send every vehicle's telemetry to a ground station on UDP 14550; a
telemetry radio does the same in the field. ``VehicleListener`` listens there (its own socket;
pymavlink's generated dialect as a codec only) and hands each vehicle's autopilot-reported
position (GLOBAL_POSITION_INT, converted into the swarm's ENU frame), flight mode and armed
state to a callback, so a vehicle whose agent went silent is still on the map. Optional: the
flight never depends on it.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable

from flockctl.frames import Datum

log = logging.getLogger(__name__)

__all__ = ["VehicleListener", "enu_from_wgs84"]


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
                 on_fix: Callable[[int, float, float, float], None] | None = None):
        from pymavlink.dialects.v20 import common as mavlink

        from flockctl.autopilot import decode_px4_custom_mode

        self._mav = mavlink
        self._decode_mode = decode_px4_custom_mode
        self._parsers: dict[tuple, object] = {}
        self._to_enu = enu_from_wgs84(datum)
        self._on_vehicle = on_vehicle
        self._on_fix = on_fix
        self._last_fix: dict[int, float] = {}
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
            self._handle(m)

    def _handle(self, m) -> None:
        t = m.get_type()
        sysid = m.get_srcSystem()
        if t == "HEARTBEAT":
            if m.type == self._mav.MAV_TYPE_GCS:
                return
            mode = self._decode_mode(int(m.custom_mode))
            armed = bool(m.base_mode & self._mav.MAV_MODE_FLAG_SAFETY_ARMED)
            self._on_vehicle(sysid, {"mode": getattr(mode, "name", str(mode)), "armed": armed})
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
