"""Vehicle models: ideal and lagged tracking, the PX4-like PI against PX4's measured response, noise."""

import math

import numpy as np
import pytest

from flockctl.errors import ParameterError
from flockctl.model.plant import (
    NoiseParams, PlantParams, PlantState, advance_bias, measure, plant_step, step_response,
)


def test_ideal_plant_velocity_is_the_command():
    st = PlantState.start(np.zeros((3, 2)), np.ones((3, 2)), PlantParams(), NoiseParams())
    cmd = np.array([[1.0, 2.0], [-3.0, 0.5], [0.0, 0.0]])
    new = plant_step(st, cmd, 0.01, PlantParams())
    np.testing.assert_array_equal(new.vel_m_s, cmd)
    np.testing.assert_allclose(new.pos_m, cmd * 0.01)


@pytest.mark.parametrize("tau", [0.3, 1.0, 1.5])
def test_first_order_lag_reaches_63_percent_at_tau(tau):
    t, v = step_response(PlantParams(lag_s=tau), 0.0, 2.0, 3 * tau)
    assert np.interp(tau, t, v) == pytest.approx(2.0 * (1 - math.exp(-1)), rel=1e-3)
    assert np.all(np.diff(v) >= 0) and v[-1] < 2.0


def test_px4_plant_matches_measured_sih_step_response():
    """docs/px4_conformance.md: 0 -> 2 m/s: 63 % at 1.1 s, 1.57 @ 3 s, 1.65 @ 5 s, 1.81 @ 10 s."""
    t, v = step_response(PlantParams(kind="px4"), 0.0, 2.0, 10.0)
    for ts, measured, tol in ((1.1, 1.26, 0.07), (3.0, 1.57, 0.05), (5.0, 1.65, 0.06), (10.0, 1.81, 0.06)):
        assert abs(np.interp(ts, t, v) - measured) <= tol, (ts, np.interp(ts, t, v))
    # the 2 -> 0 step: below ~0.74 m/s after 0.9 s, then a slow tail (0.46 @ 2 s, 0.13 @ 10 s)
    t, v = step_response(PlantParams(kind="px4"), 2.0, 0.0, 10.0)
    assert np.interp(2.0, t, v) == pytest.approx(0.46, abs=0.06)
    assert np.interp(10.0, t, v) == pytest.approx(0.13, abs=0.05)


def test_px4_plant_respects_acceleration_limit():
    p = PlantParams(kind="px4", accel_limit_m_s2=2.0)
    st = PlantState.start(np.zeros((1, 2)), np.zeros((1, 2)), p, NoiseParams())
    cmd = np.array([[10.0, 0.0]])
    for _ in range(100):
        new = plant_step(st, cmd, 0.01, p)
        accel = (new.vel_m_s - st.vel_m_s) / 0.01
        assert np.linalg.norm(accel) <= 2.0 + 1e-9
        st = new


def test_non_finite_command_is_a_hold():
    for p in (PlantParams(), PlantParams(lag_s=1.0), PlantParams(kind="px4")):
        st = PlantState.start(np.zeros((2, 2)), np.ones((2, 2)), p, NoiseParams())
        new = plant_step(st, np.array([[np.nan, 1.0], [np.inf, 0.0]]), 0.01, p)
        assert np.isfinite(new.vel_m_s).all() and np.isfinite(new.pos_m).all()


def test_noise_statistics_and_exact_measurement():
    rng = np.random.default_rng(0)
    pos = np.zeros((20000, 2))
    assert np.array_equal(measure(pos, np.zeros_like(pos), NoiseParams(), rng), pos)
    m = measure(pos, np.zeros_like(pos), NoiseParams(white_m=0.5), rng)
    assert m.std() == pytest.approx(0.5, rel=0.03)
    # Gauss-Markov bias: stationary std walk_m, correlation exp(-dt / tau)
    noise = NoiseParams(walk_m=0.3, walk_tau_s=10.0)
    b0 = rng.normal(0, 0.3, size=(20000, 2))
    b1 = advance_bias(b0, 1.0, noise, rng)
    assert b1.std() == pytest.approx(0.3, rel=0.03)
    corr = np.corrcoef(b0.ravel(), b1.ravel())[0, 1]
    assert corr == pytest.approx(math.exp(-0.1), abs=0.02)


@pytest.mark.parametrize("kw,name", [
    (dict(kind="boat"), "kind"), (dict(lag_s=-1.0), "lag_s"), (dict(lag_s=float("nan")), "lag_s"),
    (dict(accel_limit_m_s2=0.0), "accel_limit_m_s2"), (dict(kind="px4", vel_p_1_s=0.0), "vel_p_1_s"),
])
def test_plant_params_rejected_by_name(kw, name):
    with pytest.raises(ParameterError) as exc:
        PlantParams(**kw)
    assert exc.value.name == name


def test_noise_params_rejected_by_name():
    with pytest.raises(ParameterError) as exc:
        NoiseParams(white_m=-0.1)
    assert exc.value.name == "white_m"
    with pytest.raises(ParameterError) as exc:
        NoiseParams(walk_tau_s=0.0)
    assert exc.value.name == "walk_tau_s"
