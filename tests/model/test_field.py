"""The field law: per-agent == batch, tether, guard, migration, guards against bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from flockctl.errors import ParameterError
from flockctl.model import ModelParams, accel_agent
from flockctl.model.field import (
    FieldInfo, FieldParams, ReferenceState, extrapolate_references, field_agent_step, field_batch_step,
)
from flockctl.model.navigation import FrameState, SteerCommand, anchor_centroid, frame_step
from flockctl.model.plant import NoiseParams, PlantParams, PlantState, plant_step
from flockctl.sim import SimConfig, run

P = ModelParams()
FP = FieldParams()


@st.composite
def field_state(draw):
    n = draw(st.integers(2, 10))
    m = draw(st.sampled_from([2, 3]))
    el = st.floats(-8, 8)
    ref = draw(arrays(np.float64, (n, m), elements=el))
    vel = draw(arrays(np.float64, (n, m), elements=st.floats(-4, 4)))
    meas = ref + draw(arrays(np.float64, (n, m), elements=st.floats(-4, 4)))
    held = ref + draw(arrays(np.float64, (n, m), elements=st.floats(-0.2, 0.2)))
    p0 = draw(arrays(np.float64, (n, m), elements=el))
    t = draw(st.floats(0, 300))
    mig = draw(arrays(np.float64, (m,), elements=st.floats(-2, 2)))
    if draw(st.booleans()):
        meas[draw(st.integers(0, n - 1))] = np.nan
    return ref, vel, meas, held, p0, t, mig


def agent(i, ref, vel, meas, held, p0, t, mig, fp=FP, disp=None):
    o = np.arange(len(ref)) != i
    return field_agent_step(ReferenceState(ref[i], vel[i]), meas[i], p0[i], held[o], p0[o], t, P, fp,
                            migrate_m_s=mig, nbr_meas_pos_m=meas[o], frame_disp_m=disp)


def test_near_coincident_references_agree_per_agent_and_batch():
    """Hypothesis-found: references 5e-11 m apart (below COINCIDENT_M) took a zero direction in
    the batch form and a bounded one per agent (5e-6 m apart after one step)."""
    z = np.zeros((2, 2))
    held = np.full((2, 2), 5.13814976e-11)
    state = (z, z, z.copy(), held, z, 0.0, np.zeros(2))
    P_, V_, C_, _ = field_batch_step(z, z, z, z, 0.0, P, FP, migrate_m_s=np.zeros(2), held_ref_pos_m=held)
    for i in range(2):
        r, cmd, _ = agent(i, *state)
        np.testing.assert_allclose(r.pos_m, P_[i], atol=1e-12)
        np.testing.assert_allclose(cmd, C_[i], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(field_state())
def test_per_agent_equals_batch(state):
    ref, vel, meas, held, p0, t, mig = state
    disp = 0.7 * mig  # the frame's displacement: anchors p(0) + X (navigation term)
    P_, V_, C_, info = field_batch_step(ref, vel, meas, p0, t, P, FP, migrate_m_s=mig, held_ref_pos_m=held,
                                        frame_disp_m=disp)
    for i in range(len(ref)):
        r, cmd, fi = agent(i, ref, vel, meas, held, p0, t, mig, disp=disp)
        np.testing.assert_allclose(r.pos_m, P_[i], atol=1e-9)
        np.testing.assert_allclose(r.vel_m_s, V_[i], atol=1e-9)
        np.testing.assert_allclose(cmd, C_[i], atol=1e-9)
        assert fi.n_neighbors == info.n_neighbors[i]
        assert (fi.tether_active, fi.guard_active, fi.holding) == (
            info.tether_active[i], info.guard_active[i], info.holding[i])
        assert fi.tracking_error_m == pytest.approx(info.tracking_error_m[i], abs=1e-9)
        assert np.isfinite(cmd).all() and np.linalg.norm(cmd) <= FP.max_cmd_speed_m_s * (1 + 1e-12)
        assert np.linalg.norm(r.pos_m - meas[i]) <= FP.tether_m + 1e-9 or fi.holding


def test_reference_runs_the_paper_model_on_references():
    """Without tether/guard activity: v_ref' = paper's update at p_ref from the references."""
    rng = np.random.default_rng(0)
    ref = rng.uniform(0, 10, (6, 2))
    vel = rng.uniform(-1, 1, (6, 2))
    p0 = rng.uniform(0, 10, (6, 2))
    r, cmd, info = agent(0, ref, vel, ref + 0.1, ref, p0, 12.0, np.zeros(2))
    a, c = accel_agent(ref[0], ref[1:], 12.0, P, own_pos0_m=p0[0], nbr_pos0_m=p0[1:])
    np.testing.assert_allclose(info.accel, a)
    assert info.n_neighbors == c and not info.tether_active
    # v_cmd = v_ref + k_p (p_ref - p_meas)
    np.testing.assert_allclose(cmd, r.vel_m_s + FP.kp_s * (r.pos_m - (ref[0] + 0.1)))


def test_migration_moves_the_frame_not_the_model():
    """Alone, at rest: the reference moves at v_mig, its model velocity stays zero (the frame's
    displacement X = v_mig t moves its anchor along: the navigation term stays zero)."""
    ref = ReferenceState(np.zeros(2), np.zeros(2))
    mig = np.array([1.0, 0.0])
    for k in range(100):
        meas = ref.pos_m.copy()
        ref, cmd, info = field_agent_step(ref, meas, np.zeros(2), np.empty((0, 2)), np.empty((0, 2)),
                                          k * P.dt_s, P, FP, migrate_m_s=mig,
                                          frame_disp_m=mig * k * P.dt_s)
    np.testing.assert_allclose(ref.pos_m, [1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(ref.vel_m_s, 0.0, atol=1e-12)
    np.testing.assert_allclose(cmd, mig + FP.kp_s * (ref.pos_m - meas))


def test_tether_clamps_reference_and_removes_outward_velocity():
    ref = ReferenceState(np.array([10.0, 0.0]), np.array([2.0, 1.0]))
    r, cmd, info = field_agent_step(ref, np.zeros(2), np.zeros(2), np.empty((0, 2)), np.empty((0, 2)),
                                    50.0, P, FP)
    assert info.tether_active
    assert np.linalg.norm(r.pos_m) == pytest.approx(FP.tether_m)
    unit = r.pos_m / np.linalg.norm(r.pos_m)
    assert r.vel_m_s @ unit == pytest.approx(0.0, abs=1e-12)  # outward part removed
    assert 0.9 < np.linalg.norm(r.vel_m_s) <= 1.0  # tangential kept (less the per-step tanh drag)
    assert info.tracking_error_m == pytest.approx(FP.tether_m)


def test_guard_pushes_apart_on_measured_positions():
    ref = ReferenceState(np.zeros(2), np.zeros(2))
    common = dict(own_pos0_m=np.zeros(2), nbr_ref_pos_m=np.empty((0, 2)), nbr_pos0_m=np.empty((0, 2)),
                  t_s=50.0, params=P, fparams=FP)
    _, free, i0 = field_agent_step(ref, np.zeros(2), **common)
    _, pushed, i1 = field_agent_step(ref, np.zeros(2), nbr_meas_pos_m=np.array([[0.5, 0.0]]), **common)
    assert not i0.guard_active and i1.guard_active
    assert pushed[0] == pytest.approx(-FP.guard_gain_s * (FP.guard_distance_m - 0.5))
    _, far, i2 = field_agent_step(ref, np.zeros(2), nbr_meas_pos_m=np.array([[2.0, 0.0]]), **common)
    assert not i2.guard_active and np.allclose(far, free)


def test_nan_measurement_holds_reference_and_commands_zero():
    ref = ReferenceState(np.array([1.0, 2.0]), np.array([0.5, 0.0]))
    r, cmd, info = field_agent_step(ref, np.array([np.nan, 0.0]), np.zeros(2), np.ones((2, 2)),
                                    np.zeros((2, 2)), 5.0, P, FP, migrate_m_s=np.array([1.0, 0.0]))
    assert info.holding and np.array_equal(cmd, np.zeros(2))
    np.testing.assert_array_equal(r.pos_m, ref.pos_m)
    np.testing.assert_array_equal(r.vel_m_s, ref.vel_m_s)


@given(
    arrays(np.float64, (2,), elements=st.sampled_from([np.nan, np.inf, -np.inf, 1.0, 1e300])),
    arrays(np.float64, (2,), elements=st.sampled_from([np.nan, np.inf, 0.0, -1e300])),
    arrays(np.float64, (3, 2), elements=st.sampled_from([np.nan, np.inf, 0.5, 3.0, -1e300])),
    st.sampled_from([np.nan, np.inf, -np.inf, 0.0, 1e12]),
)
def test_any_non_finite_input_gives_finite_bounded_output(meas, refp, nbr, t):
    ref = ReferenceState(refp, np.array([np.nan, 1.0]))
    r, cmd, info = field_agent_step(ref, meas, np.array([np.nan, 0.0]), nbr, nbr[::-1].copy(), t, P, FP,
                                    migrate_m_s=np.array([np.inf, 1.0]), nbr_meas_pos_m=nbr)
    assert np.isfinite(cmd).all() and np.linalg.norm(cmd) <= FP.max_cmd_speed_m_s * (1 + 1e-12)
    assert np.isfinite(info.accel).all() and np.isfinite(info.tracking_error_m)
    assert np.isfinite(r.vel_m_s).all()


@pytest.mark.parametrize("kw,name", [
    (dict(kp_s=0.0), "kp_s"), (dict(tether_m=-1.0), "tether_m"), (dict(guard_gain_s=float("inf")), "guard_gain_s"),
    (dict(max_cmd_speed_m_s=0.0), "max_cmd_speed_m_s"), (dict(guard_distance_m="1"), "guard_distance_m"),
])
def test_field_params_rejected_by_name(kw, name):
    with pytest.raises(ParameterError) as exc:
        FieldParams(**kw)
    assert exc.value.name == name


def test_field_law_needs_a_position_model():
    with pytest.raises(ParameterError) as exc:
        field_agent_step(ReferenceState(np.zeros(2), np.zeros(2)), np.zeros(2), np.zeros(2),
                         np.empty((0, 2)), np.empty((0, 2)), 1.0, ModelParams(model="posvel"), FP)
    assert exc.value.name == "model"


@pytest.mark.parametrize("rate", [None, 20.0])
def test_agents_stepped_one_by_one_reproduce_the_batch_simulator(rate):
    """Six agents, each with its own field_agent_step and a lagged vehicle, the control loop at
    ``rate`` (neighbours' references as published at the tick): the simulator's trajectory."""
    cfg = SimConfig(agents=6, duration_s=2.0, law="field", plant=PlantParams(lag_s=1.0),
                    square_side_m=6.0, sample_period_s=0.1, control_rate_hz=rate,
                    migrate_m_s=(0.5, 0.0), seed=2)
    res = run(cfg)
    from flockctl.sim import initial_conditions

    pos0, vel0 = initial_conditions(cfg, np.random.default_rng(cfg.seed))
    plant = PlantState.start(pos0, vel0, cfg.plant, NoiseParams())
    refs = [ReferenceState(pos0[i].copy(), vel0[i].copy()) for i in range(6)]
    # Each agent steps its own copy of the commanded frame (the same numbers on every agent).
    frames = [FrameState.rest(2) for _ in range(6)]
    steer = SteerCommand.migrate((0.5, 0.0))
    sub = cfg.substeps
    dt = P.dt_s
    cmd = np.zeros((6, 2))
    previous = None
    for tick in range(cfg.steps // sub):
        meas = plant.pos_m.copy()
        published = np.array([r.pos_m for r in refs])
        for i in range(6):
            o = np.arange(6) != i
            for j in range(sub):
                seen = published if previous is None or j == 0 else extrapolate_references(
                    published, previous, sub * dt, j * dt)
                disp_t = frames[i].disp_m
                frames[i] = frame_step(frames[i], steer, anchor_centroid(pos0), cfg.nav, dt)
                refs[i], cmd[i], _ = field_agent_step(
                    refs[i], meas[i], pos0[i], seen[o], pos0[o], (tick * sub + j) * dt, P,
                    cfg.field, migrate_m_s=frames[i].vel_m_s, nbr_meas_pos_m=meas[o],
                    frame_disp_m=disp_t)
        previous = published
        for j in range(sub):
            plant = plant_step(plant, cmd, dt, cfg.plant)
    np.testing.assert_allclose(res.pos[-1], plant.pos_m, atol=1e-8)
    np.testing.assert_allclose(res.vel[-1], plant.vel_m_s, atol=1e-8)


def test_extrapolate_references_positions_only_and_safe():
    last = np.array([[1.0, 0.0], [5.0, 5.0], [2.0, 2.0]])
    prev = np.array([[0.0, 0.0], [np.nan, 5.0], [2.0, 2.0]])
    out = extrapolate_references(last, prev, 0.1, 0.05)
    np.testing.assert_allclose(out[0], [1.5, 0.0])  # half an interval ahead
    np.testing.assert_array_equal(out[1], last[1])  # unknown previous: held
    np.testing.assert_array_equal(out[2], last[2])
    np.testing.assert_allclose(extrapolate_references(last, prev, 0.1, 10.0)[0], [3.0, 0.0])  # clamped
    np.testing.assert_array_equal(extrapolate_references(last, prev, 0.0, 0.05), last)
