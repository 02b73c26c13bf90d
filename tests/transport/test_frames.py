"""The shared ENU frame: known values, round trips, NaN safety, the datum tag."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flockctl.errors import FrameError
from flockctl.frames import (
    Datum,
    enu_to_geodetic,
    enu_to_ned,
    fix_to_enu,
    geodetic_to_enu,
    ned_to_enu,
)

DATUM = Datum(47.397742, 8.545594, 488.0)  # PX4's default SITL home (Zurich)


def test_millidegree_of_latitude_is_about_111_m_north():
    pos = geodetic_to_enu(DATUM.lat_deg + 0.001, DATUM.lon_deg, DATUM.alt_m, DATUM)
    assert pos.shape == (3,)
    assert 111.0 < pos[1] < 111.4  # WGS84 meridian arc at 47.4 deg: ~111.2 m per mdeg
    assert abs(pos[0]) < 1e-6
    assert abs(pos[2]) < 0.01  # curvature drop over 111 m is ~1 mm


def test_millidegree_of_longitude_shrinks_with_cos_latitude():
    pos = geodetic_to_enu(DATUM.lat_deg, DATUM.lon_deg + 0.001, DATUM.alt_m, DATUM)
    expected = 111.32 * math.cos(math.radians(DATUM.lat_deg))  # ~75.4 m
    assert pos[0] == pytest.approx(expected, rel=3e-3)
    assert abs(pos[1]) < 0.01


def test_altitude_is_up():
    pos = geodetic_to_enu(DATUM.lat_deg, DATUM.lon_deg, DATUM.alt_m + 10.0, DATUM)
    np.testing.assert_allclose(pos, [0.0, 0.0, 10.0], atol=1e-6)


def test_vectorised_shape_and_consistency():
    lat = DATUM.lat_deg + np.array([0.0, 0.001, -0.002])
    lon = DATUM.lon_deg + np.array([0.0, 0.0, 0.003])
    pos = geodetic_to_enu(lat, lon, DATUM.alt_m + 5.0, DATUM)  # scalar altitude broadcasts
    assert pos.shape == (3, 3)
    for k in range(3):
        np.testing.assert_allclose(pos[k], geodetic_to_enu(lat[k], lon[k], DATUM.alt_m + 5.0, DATUM))


@settings(max_examples=60, deadline=None)
@given(
    e=st.floats(-5000, 5000), n=st.floats(-5000, 5000), u=st.floats(-100, 500),
)
def test_round_trip_enu_geodetic_enu(e, n, u):
    lat, lon, alt = enu_to_geodetic([e, n, u], DATUM)
    back = geodetic_to_enu(lat, lon, alt, DATUM)
    np.testing.assert_allclose(back, [e, n, u], atol=1e-6)


def test_round_trip_2d_input_means_zero_up():
    lat, lon, alt = enu_to_geodetic(np.array([[10.0, -20.0], [0.0, 0.0]]), DATUM)
    assert lat.shape == (2,)
    back = geodetic_to_enu(lat, lon, alt, DATUM)
    np.testing.assert_allclose(back, [[10.0, -20.0, 0.0], [0.0, 0.0, 0.0]], atol=1e-6)


@pytest.mark.parametrize(
    "fix",
    [
        (math.nan, 8.5, 488.0),
        (47.0, math.inf, 488.0),
        (47.0, 8.5, -math.inf),
        (91.0, 8.5, 488.0),
        ("north", 8.5, 0.0),
    ],
)
def test_bad_fix_gives_none_and_frame_error(fix):
    assert fix_to_enu(*fix, DATUM) is None
    with pytest.raises(FrameError):
        geodetic_to_enu(*fix, DATUM)


def test_good_fix_gives_a_finite_position():
    pos = fix_to_enu(DATUM.lat_deg, DATUM.lon_deg + 0.0001, DATUM.alt_m + 2.0, DATUM)
    assert pos is not None and pos.shape == (3,) and np.all(np.isfinite(pos))
    assert pos[0] == pytest.approx(7.54, abs=0.05)


def test_fix_to_enu_equals_geodetic_to_enu():
    """The flight loop's scalar path is pymap3d's geodesy: the same to 1e-8 m (ECEF round-off)
    within 10 km, at several datums (near a pole and the antimeridian too)."""
    rng = np.random.default_rng(5)
    datums = (DATUM, Datum(-33.9, 151.2, 30.0), Datum(89.9, -179.9, 0.0), Datum(0.0, 0.0, -10.0))
    for datum in datums:
        for _ in range(200):
            lat = float(np.clip(datum.lat_deg + rng.uniform(-0.1, 0.1), -90.0, 90.0))
            lon = datum.lon_deg + rng.uniform(-0.1, 0.1)
            alt = datum.alt_m + rng.uniform(-50.0, 500.0)
            fast = fix_to_enu(lat, lon, alt, datum)
            ref = geodetic_to_enu(lat, lon, alt, datum)
            assert fast is not None and fast.shape == (3,) and fast.dtype == np.float64
            np.testing.assert_allclose(fast, ref, rtol=0.0, atol=1e-8)


def test_enu_to_geodetic_rejects_nan_and_bad_shape():
    with pytest.raises(FrameError):
        enu_to_geodetic([1.0, math.nan, 0.0], DATUM)
    with pytest.raises(FrameError):
        enu_to_geodetic([1.0, 2.0, 3.0, 4.0], DATUM)


def test_enu_to_ned_and_back():
    v_enu = np.array([[1.0, 2.0, 3.0], [-0.5, 0.0, -1.0]])
    v_ned = enu_to_ned(v_enu)
    np.testing.assert_array_equal(v_ned, [[2.0, 1.0, -3.0], [0.0, -0.5, 1.0]])
    np.testing.assert_array_equal(ned_to_enu(v_ned), v_enu)
    np.testing.assert_array_equal(enu_to_ned([3.0, 4.0]), [4.0, 3.0])
    with pytest.raises(FrameError):
        enu_to_ned([1.0])


def test_datum_tag_is_stable_and_discriminating():
    # Pinned value: the tag is part of the wire format and must not change between releases.
    assert Datum(47.397742, 8.545594, 488.0).tag == DATUM.tag
    assert DATUM.tag == 0x67426EA3
    assert Datum(-0.0, 0.0, 0.0).tag == Datum(0.0, 0.0, 0.0).tag
    assert Datum(47.397743, 8.545594, 488.0).tag != DATUM.tag  # ~0.1 m away
    assert Datum(47.397742, 8.545594, 489.0).tag != DATUM.tag
    assert 0 <= DATUM.tag < 2**32


@pytest.mark.parametrize(
    "args", [(math.nan, 8.0, 0.0), (95.0, 8.0, 0.0), (47.0, 181.0, 0.0), (47.0, 8.0, 1e6), ("a", 0, 0)]
)
def test_bad_datum_raises_frame_error(args):
    with pytest.raises(FrameError):
        Datum(*args)
