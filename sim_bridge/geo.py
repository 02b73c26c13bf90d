"""Local tangent plane <-> geodetic, PX4 ``MapProjection`` (azimuthal equidistant), vectorised."""

from __future__ import annotations

import numpy as np

EARTH_RADIUS_M = 6371000.0  # PX4 CONSTANTS_RADIUS_OF_EARTH

__all__ = ["EARTH_RADIUS_M", "geodetic_to_ned", "ned_to_geodetic"]


def ned_to_geodetic(
    north_m: np.ndarray, east_m: np.ndarray, lat0_deg: float, lon0_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """PX4 MapProjection::reproject: local north/east (m) about (lat0, lon0) -> lat, lon (deg)."""
    lat0, lon0 = np.deg2rad(lat0_deg), np.deg2rad(lon0_deg)
    x = np.asarray(north_m, float) / EARTH_RADIUS_M
    y = np.asarray(east_m, float) / EARTH_RADIUS_M
    c = np.hypot(x, y)
    sin_c, cos_c = np.sin(c), np.cos(c)
    safe = np.where(c > 0.0, c, 1.0)
    lat = np.where(
        c > 0.0,
        np.arcsin(np.clip(cos_c * np.sin(lat0) + (x * sin_c * np.cos(lat0)) / safe, -1.0, 1.0)),
        lat0,
    )
    lon = np.where(
        c > 0.0,
        lon0 + np.arctan2(y * sin_c, c * np.cos(lat0) * cos_c - x * np.sin(lat0) * sin_c),
        lon0,
    )
    return np.rad2deg(lat), np.rad2deg(lon)


def geodetic_to_ned(
    lat_deg: np.ndarray, lon_deg: np.ndarray, lat0_deg: float, lon0_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """PX4 MapProjection::project: lat, lon (deg) -> local north/east (m) about (lat0, lon0)."""
    lat0, lon0 = np.deg2rad(lat0_deg), np.deg2rad(lon0_deg)
    lat, lon = np.deg2rad(np.asarray(lat_deg, float)), np.deg2rad(np.asarray(lon_deg, float))
    cos_d_lon = np.cos(lon - lon0)
    arg = np.clip(np.sin(lat0) * np.sin(lat) + np.cos(lat0) * np.cos(lat) * cos_d_lon, -1.0, 1.0)
    c = np.arccos(arg)
    k = np.where(np.abs(c) > 0.0, c / np.where(np.sin(c) == 0.0, 1.0, np.sin(c)), 1.0)
    north = (
        k * (np.cos(lat0) * np.sin(lat) - np.sin(lat0) * np.cos(lat) * cos_d_lon) * EARTH_RADIUS_M
    )
    east = k * np.cos(lat) * np.sin(lon - lon0) * EARTH_RADIUS_M
    return north, east
