"""The swarm's shared frame: a local ENU tangent plane about a geodetic datum.

Every agent converts its own WGS84 fix into one local frame so that positions exchanged on the
bus are comparable. The chosen frame is **ENU** (x east, y north, z up, metres) about the
swarm's :class:`Datum` (WGS84 latitude/longitude in degrees, ellipsoidal altitude in metres).
PX4's own LOCAL_POSITION_NED origin differs per vehicle and must never be mixed across vehicles;
only positions in this frame go on the bus.

Geodesy is done by ``pymap3d`` (``geodetic2enu`` / ``enu2geodetic``, WGS84 ellipsoid); the
flight loop's one-point ``fix_to_enu`` uses the same formulas in scalar floats.

Every message on the bus carries :attr:`Datum.tag`, a stable 32-bit hash of the datum, so that a
message produced about another datum is rejected (see ``flockctl.transport.payloads``).

Functions:
    geodetic_to_enu(lat_deg, lon_deg, alt_m, datum) -> ndarray (..., 3)   raises FrameError
    enu_to_geodetic(pos_enu_m, datum) -> (lat_deg, lon_deg, alt_m)        raises FrameError
    fix_to_enu(lat_deg, lon_deg, alt_m, datum) -> ndarray (3,) | None     NaN-safe, never raises
    enu_to_ned(vec_enu) / ned_to_enu(vec_ned) -> ndarray, same shape      (velocities, positions)
"""

from __future__ import annotations

import functools
import math
import zlib
from dataclasses import dataclass

import numpy as np
import pymap3d

from flockctl.errors import FrameError

__all__ = [
    "Datum",
    "geodetic_to_enu",
    "enu_to_geodetic",
    "fix_to_enu",
    "enu_to_ned",
    "ned_to_enu",
]

#: Altitudes outside this range (m, WGS84 ellipsoid) are not a drone's.
_ALT_RANGE_M = (-1_000.0, 20_000.0)


@dataclass(frozen=True, slots=True)
class Datum:
    """Origin of the swarm's shared ENU frame.

    Attributes:
        lat_deg: WGS84 geodetic latitude, degrees, in [-90, 90].
        lon_deg: WGS84 longitude, degrees, in [-180, 180].
        alt_m: ellipsoidal altitude of the origin, metres.

    Raises FrameError on a non-finite or out-of-range value.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise FrameError(f"datum {name} must be a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise FrameError(f"datum {name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not -90.0 <= self.lat_deg <= 90.0:
            raise FrameError(f"datum lat_deg {self.lat_deg} outside [-90, 90]")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise FrameError(f"datum lon_deg {self.lon_deg} outside [-180, 180]")
        if not _ALT_RANGE_M[0] <= self.alt_m <= _ALT_RANGE_M[1]:
            raise FrameError(f"datum alt_m {self.alt_m} outside {_ALT_RANGE_M}")

    @property
    def tag(self) -> int:
        """Stable unsigned 32-bit tag of this datum (CRC-32 of its canonical text).

        Equal for datums equal to 1e-9 degree (~0.1 mm) and 1 mm of altitude; the same on
        every machine and Python version (it does not use ``hash()``).
        """
        return zlib.crc32(self.canonical().encode("ascii")) & 0xFFFFFFFF

    def canonical(self) -> str:
        """Canonical text of the datum, the input of :attr:`tag`."""
        # "+0.0" normalises -0.0 so that both signs of zero give the same tag.
        return "wgs84:{:.9f},{:.9f},{:.3f}".format(
            round(self.lat_deg, 9) + 0.0, round(self.lon_deg, 9) + 0.0, round(self.alt_m, 3) + 0.0
        )


def _finite_array(name: str, value: object) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FrameError(f"{name} is not numeric: {value!r}") from exc
    if not np.all(np.isfinite(arr)):
        raise FrameError(f"{name} contains a non-finite value")
    return arr


def geodetic_to_enu(lat_deg, lon_deg, alt_m, datum: Datum) -> np.ndarray:
    """WGS84 fixes -> positions in the swarm's ENU frame.

    Args:
        lat_deg, lon_deg: degrees; scalars or arrays of one broadcastable shape S.
        alt_m: ellipsoidal altitude, metres, same shape rules.
        datum: the swarm's datum.

    Returns:
        array of shape S + (3,): east, north, up in metres.

    Raises:
        FrameError: a non-finite input, or a latitude outside [-90, 90].
    """
    lat = _finite_array("lat_deg", lat_deg)
    lon = _finite_array("lon_deg", lon_deg)
    alt = _finite_array("alt_m", alt_m)
    if np.any(np.abs(lat) > 90.0):
        raise FrameError("lat_deg outside [-90, 90]")
    lat, lon, alt = np.broadcast_arrays(lat, lon, alt)
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, datum.lat_deg, datum.lon_deg, datum.alt_m)
    return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1).astype(np.float64)


def enu_to_geodetic(pos_enu_m, datum: Datum) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions in the swarm's ENU frame -> WGS84 (lat_deg, lon_deg, alt_m).

    Args:
        pos_enu_m: array (..., 3) (east, north, up, metres) or (..., 2) (up taken as 0).

    Returns:
        three arrays of shape ``pos_enu_m.shape[:-1]`` (0-d arrays for a single position).

    Raises FrameError on a non-finite input or a last dimension other than 2 or 3.
    """
    pos = _finite_array("pos_enu_m", pos_enu_m)
    if pos.ndim == 0 or pos.shape[-1] not in (2, 3):
        raise FrameError(f"pos_enu_m must have shape (..., 2|3), got {pos.shape}")
    up = pos[..., 2] if pos.shape[-1] == 3 else np.zeros(pos.shape[:-1])
    lat, lon, alt = pymap3d.enu2geodetic(
        pos[..., 0], pos[..., 1], up, datum.lat_deg, datum.lon_deg, datum.alt_m
    )
    return np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64), np.asarray(
        alt, dtype=np.float64
    )


# WGS84 (pymap3d's Ellipsoid "wgs84"): semi-major and semi-minor axes, metres
_WGS84_A = 6378137.0
_WGS84_B = 6356752.31424518


def _ecef(lat_rad: float, lon_rad: float, alt_m: float) -> tuple[float, float, float]:
    """pymap3d.geodetic2ecef on one point, in Python floats (the same formulas)."""
    a, b = _WGS84_A, _WGS84_B
    c, s = math.cos(lat_rad), math.sin(lat_rad)
    n = a * a / math.hypot(a * c, b * s)  # radius of curvature of the prime vertical
    return ((n + alt_m) * c * math.cos(lon_rad), (n + alt_m) * c * math.sin(lon_rad),
            (n * (b / a) ** 2 + alt_m) * s)


@functools.lru_cache(maxsize=16)
def _datum_frame(datum: Datum) -> tuple[float, ...]:
    """The datum's ECEF point and the sines / cosines of its latitude and longitude."""
    lat0, lon0 = math.radians(datum.lat_deg), math.radians(datum.lon_deg)
    return (*_ecef(lat0, lon0, datum.alt_m), math.sin(lat0), math.cos(lat0), math.sin(lon0),
            math.cos(lon0))


def fix_to_enu(lat_deg: float, lon_deg: float, alt_m: float, datum: Datum) -> np.ndarray | None:
    """One own WGS84 fix -> ENU position (3,) in metres, or ``None`` if the fix is unusable.

    For the flight path: never raises. ``None`` means "no fix" (non-finite or out-of-range
    input), on which the agent holds. The same geodesy as :func:`geodetic_to_enu` (pymap3d's
    formulas, WGS84) in scalar floats: the agent converts its fix every tick, and pymap3d's
    numpy path costs ~10x more for one point (equal to 1e-8 m, ECEF round-off:
    ``tests/transport/test_frames.py``).
    """
    try:
        lat, lon, alt = float(lat_deg), float(lon_deg), float(alt_m)
    except (TypeError, ValueError):
        return None
    if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt)) or abs(lat) > 90.0:
        return None
    x0, y0, z0, slat0, clat0, slon0, clon0 = _datum_frame(datum)
    x, y, z = _ecef(math.radians(lat), math.radians(lon), alt)
    u, v, w = x - x0, y - y0, z - z0
    t = clon0 * u + slon0 * v
    pos = np.array((-slon0 * u + clon0 * v, -slat0 * t + clat0 * w, clat0 * t + slat0 * w))
    if not np.isfinite(pos).all():
        return None
    return pos


def enu_to_ned(vec_enu) -> np.ndarray:
    """ENU vector(s) (..., 3) -> NED (north, east, down); e.g. a velocity setpoint for PX4.

    A (..., 2) input (east, north) gives (..., 2) (north, east). Same unit as the input.
    """
    v = np.asarray(vec_enu, dtype=np.float64)
    if v.ndim == 0 or v.shape[-1] not in (2, 3):
        raise FrameError(f"vector must have shape (..., 2|3), got {v.shape}")
    if v.shape[-1] == 2:
        return np.stack([v[..., 1], v[..., 0]], axis=-1)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(vec_ned) -> np.ndarray:
    """NED vector(s) (..., 3) -> ENU; the inverse of :func:`enu_to_ned` (the map is an involution
    up to the sign of the vertical axis)."""
    v = np.asarray(vec_ned, dtype=np.float64)
    if v.ndim == 0 or v.shape[-1] not in (2, 3):
        raise FrameError(f"vector must have shape (..., 2|3), got {v.shape}")
    if v.shape[-1] == 2:
        return np.stack([v[..., 1], v[..., 0]], axis=-1)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)
