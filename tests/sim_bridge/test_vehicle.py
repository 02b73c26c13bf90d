"""Dynamics: PX4's measured velocity step response, altitude disturbance, gravity, ground, knobs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.vehicle import (
    Dynamics,
    DynamicsParams,
    attitude_from_accel,
    empty_setpoints,
    gps_noise_step,
    initial_state,
    step,
)

DT = 0.004


def _hovering(n: int = 1, z: float = -5.0, **params) -> Dynamics:
    st0 = initial_state(np.zeros((n, 3)))
    st0 = st0.replace(pos_ned_m=np.tile([0.0, 0.0, z], (n, 1)), on_ground=np.zeros(n, bool))
    d = Dynamics(st0, DynamicsParams(**params))
    d.setpoints.thrust_on[:] = True
    d.setpoints.armed[:] = True
    return d


def _run(d: Dynamics, seconds: float) -> np.ndarray:
    out = []
    for _ in range(round(seconds / DT)):
        d.step(DT)
        out.append(d.state.vel_ned_m_s[0, 0])
    return np.array(out)


# PX4 v1.16 SIH quad, measured (docs/px4_conformance.md): (time s, speed m/s)
STEP_UP = [(1.1, 0.63 * 2.0), (3.0, 1.57), (5.0, 1.65), (10.0, 1.81)]
STOP_TAIL = [(2.0, 0.46), (6.7, 0.2)]


def test_velocity_step_matches_px4_within_15_percent():
    """Vehicle 0: 0 -> 2 m/s step. Vehicle 1: steady at 2 m/s (integrator holding the drag) -> 0."""
    d = _hovering(n=2)
    drag = DynamicsParams().drag_1_s
    d.state = d.state.replace(
        vel_ned_m_s=np.array([[0.0, 0, 0], [2.0, 0, 0]]),
        vel_int_m_s2=np.array([[0.0, 0, 0], [2.0 * drag, 0, 0]]),
        acc_ned_m_s2=np.array([[0.0, 0, 0], [2.0 * drag, 0, 0]]),
    )
    d.setpoints.vel_sp_ned_m_s[:] = [[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    v = []
    for _ in range(round(10.0 / DT)):
        d.step(DT)
        v.append(d.state.vel_ned_m_s[:, 0].copy())
    v = np.array(v)
    for t, ref in STEP_UP:
        got = v[round(t / DT) - 1, 0]
        assert got == pytest.approx(ref, rel=0.15), (t, got, ref)
    assert v[int(0.9 / DT) - 1, 1] < 0.74
    for t, ref in STOP_TAIL:
        assert v[round(t / DT) - 1, 1] == pytest.approx(ref, rel=0.15), t
    # the steady state really was steady: a vehicle held at 2 m/s stays there
    d2 = _hovering()
    d2.state = d2.state.replace(
        vel_ned_m_s=np.array([[2.0, 0, 0]]),
        vel_int_m_s2=np.array([[2.0 * drag, 0, 0]]),
        acc_ned_m_s2=np.array([[2.0 * drag, 0, 0]]),
    )
    d2.setpoints.vel_sp_ned_m_s[0] = [2.0, 0.0, 0.0]
    _run(d2, 2.0)
    assert d2.state.vel_ned_m_s[0, 0] == pytest.approx(2.0, abs=0.01)


def test_altitude_disturbance_when_accelerating_with_vz_zero():
    d = _hovering()
    d.setpoints.vel_sp_ned_m_s[0] = [2.0, 0.0, 0.0]
    z = []
    for _ in range(int(5 / DT)):
        d.step(DT)
        z.append(d.state.pos_ned_m[0, 2] + 5.0)
    assert 0.3 <= max(np.abs(z)) <= 1.3


def test_position_hold_rejects_disturbance_and_converges():
    d = _hovering()
    d.setpoints.pos_sp_ned_m[0] = [10.0, -4.0, -5.0]
    _run(d, 25.0)
    assert np.allclose(d.state.pos_ned_m[0], [10.0, -4.0, -5.0], atol=0.1)
    assert np.linalg.norm(d.state.vel_ned_m_s[0]) < 0.05


def test_speed_and_accel_limits():
    d = _hovering(max_speed_xy_m_s=3.0)
    d.setpoints.pos_sp_ned_m[0] = [1000.0, 0.0, -5.0]
    v = _run(d, 15.0)
    assert v.max() <= 3.0 + 1e-6 and v.max() > 2.8
    acc = np.diff(v) / DT
    assert acc.max() <= 5.0 + 1e-6  # MPC_ACC_HOR_MAX


def test_motors_off_vehicle_falls_and_stops_on_ground():
    d = _hovering(z=-10.0)
    d.setpoints.thrust_on[:] = False
    for _ in range(int(0.5 / DT)):
        d.step(DT)
    assert d.state.vel_ned_m_s[0, 2] > 4.0  # free fall (with a little drag)
    for _ in range(int(5 / DT)):
        d.step(DT)
    assert d.state.pos_ned_m[0, 2] == 0.0 and d.state.on_ground[0]
    assert np.all(d.state.vel_ned_m_s[0] == 0.0)


def test_disarmed_on_ground_stays_put():
    d = Dynamics(initial_state(np.array([[3.0, 4.0, 0.0]])), DynamicsParams())
    for _ in range(500):
        d.step(DT)
    assert np.allclose(d.state.pos_ned_m, [[3.0, 4.0, 0.0]]) and d.state.on_ground[0]


def test_ideal_and_laggier_vehicles_side_by_side():
    n = 3
    ideal = np.array([True, False, False])
    p_acc = np.array([1.52, 1.52, 0.6])
    d = _hovering(n=n, ideal=ideal, vel_p_acc=p_acc, accel_tau_s=np.array([0.01, 0.01, 0.3]))
    d.setpoints.vel_sp_ned_m_s[:] = [2.0, 0.0, 0.0]
    for _ in range(int(1.1 / DT)):
        d.step(DT)
    v = d.state.vel_ned_m_s[:, 0]
    assert v[0] == pytest.approx(2.0)
    assert v[2] < v[1] < v[0]


def test_pure_step_and_wrapper_agree():
    """filterpy-style pin: the stateful wrapper is exactly the pure function."""
    d = _hovering(n=2)
    d.setpoints.vel_sp_ned_m_s[:] = [[1.0, 0.5, -0.2], [0.0, -2.0, 0.0]]
    state, sp, params = d.state, d.setpoints, d.params
    for _ in range(300):
        state = step(state, sp, params, DT)
        d.step(DT)
        assert np.array_equal(state.pos_ned_m, d.state.pos_ned_m)
        assert np.array_equal(state.vel_int_m_s2, d.state.vel_int_m_s2)


@settings(max_examples=25)
@given(
    vel=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=3, max_size=3),
    pos=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=3, max_size=3),
    yaw=st.floats(allow_nan=True, allow_infinity=True),
)
def test_garbage_setpoints_never_produce_nan_or_unbounded_motion(vel, pos, yaw):
    d = _hovering()
    d.setpoints.vel_sp_ned_m_s[0] = vel
    d.setpoints.pos_sp_ned_m[0] = pos
    d.setpoints.yaw_sp_rad[0] = yaw
    for _ in range(60):
        d.step(DT)
    s = d.state
    for arr in (s.pos_ned_m, s.vel_ned_m_s, s.acc_ned_m_s2, s.yaw_rad):
        assert np.all(np.isfinite(arr))
    assert np.hypot(*s.vel_ned_m_s[0, :2]) <= 12.0 + 1e-6


def test_gps_noise_is_seeded_and_has_the_configured_std():
    rng1, rng2 = np.random.default_rng(4), np.random.default_rng(4)
    n1 = n2 = np.zeros((200, 3))
    samples = []
    for _ in range(2000):
        n1 = gps_noise_step(n1, np.full(200, 0.5), 1.0, 0.02, rng1)
        n2 = gps_noise_step(n2, np.full(200, 0.5), 1.0, 0.02, rng2)
        samples.append(n1[:, 0].copy())
    assert np.array_equal(n1, n2)
    assert np.std(np.array(samples[500:])) == pytest.approx(0.5, rel=0.1)


def test_attitude_from_accel_signs():
    roll, pitch = attitude_from_accel(np.array([[2.0, 0.0, 0.0], [0.0, 2.0, 0.0]]), np.zeros(2))
    assert pitch[0] < 0 and abs(roll[0]) < 1e-12  # nose down to accelerate north
    assert roll[1] > 0 and abs(pitch[1]) < 1e-12  # roll right to accelerate east


def test_empty_setpoints_shapes():
    sp = empty_setpoints(4)
    assert sp.pos_sp_ned_m.shape == (4, 3) and not sp.thrust_on.any()
