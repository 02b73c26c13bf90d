"""Properties of the flocking kernels: invariances, bounds, guards, batch == per-agent."""

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from flockctl.errors import ParameterError
from flockctl.model import Flock, ModelParams, PairSet, accel_agent, accel_batch, find_pairs, integrate

MODELS = ["position", "nothreshold", "posvel"]
coord = st.floats(-30, 30, allow_nan=False, allow_infinity=False)


@st.composite
def flock_state(draw, min_n=2, max_n=14):
    n = draw(st.integers(min_n, max_n))
    m = draw(st.sampled_from([2, 3]))
    pos = draw(arrays(np.float64, (n, m), elements=st.floats(-12, 12)))
    pos0 = draw(arrays(np.float64, (n, m), elements=st.floats(-12, 12)))
    vel = draw(arrays(np.float64, (n, m), elements=st.floats(-5, 5)))
    t = draw(st.floats(0, 500))
    model = draw(st.sampled_from(MODELS))
    return pos, pos0, vel, t, ModelParams(model=model)


def well_separated(pos, r):
    """No pair sits within 1e-6 of the radius boundary (where rounding flips membership)."""
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    iu = np.triu_indices(len(pos), 1)
    return np.all(np.abs(d[iu] - r) > 1e-6) and np.all(d[iu] > 1e-6)


def random_rotation(rng, m):
    q, r = np.linalg.qr(rng.normal(size=(m, m)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def batch(pos, pos0, vel, t, p):
    return accel_batch(pos, t, p, pos0_m=pos0, vel_m_s=vel)


@given(flock_state(), st.integers(0, 2**31 - 1))
def test_translation_and_rotation_invariance(state, seed):
    pos, pos0, vel, t, p = state
    assume(well_separated(pos, p.radius_m))
    rng = np.random.default_rng(seed)
    m = pos.shape[1]
    shift = rng.uniform(-100, 100, m)
    R = random_rotation(rng, m)
    a = batch(pos, pos0, vel, t, p).accel
    a_shift = batch(pos + shift, pos0 + rng.uniform(-50, 50, m), vel, t, p).accel
    a_rot = batch(pos @ R.T, pos0 @ R.T, vel @ R.T, t, p).accel
    np.testing.assert_allclose(a_shift, a, atol=1e-7)
    np.testing.assert_allclose(a_rot, a @ R.T, atol=1e-7)


@given(flock_state(), st.integers(0, 2**31 - 1))
def test_permutation_equivariance(state, seed):
    pos, pos0, vel, t, p = state
    perm = np.random.default_rng(seed).permutation(len(pos))
    a = batch(pos, pos0, vel, t, p)
    b = batch(pos[perm], pos0[perm], vel[perm], t, p)
    np.testing.assert_allclose(b.accel, a.accel[perm], atol=1e-9)
    np.testing.assert_array_equal(b.n_neighbors, a.n_neighbors[perm])


@given(flock_state())
def test_per_agent_equals_batch(state):
    pos, pos0, vel, t, p = state
    res = batch(pos, pos0, vel, t, p)
    for i in range(len(pos)):
        others = np.arange(len(pos)) != i
        a_i, c_i = accel_agent(
            pos[i], pos[others], t, p,
            own_pos0_m=pos0[i], nbr_pos0_m=pos0[others],
            own_vel_m_s=vel[i], nbr_vel_m_s=vel[others],
        )
        assert c_i == res.n_neighbors[i]
        np.testing.assert_allclose(a_i, res.accel[i], atol=1e-9)


@given(flock_state(), st.integers(1, 30))
def test_bounds_hold_along_a_trajectory(state, steps):
    pos, pos0, vel, t, p = state
    vel = vel * 0.9  # a valid state: |v| < v_max
    for _ in range(steps):
        res = batch(pos, pos0, vel, t, p)
        assert np.all(np.linalg.norm(res.accel, axis=1) <= p.accel_limit_m_s2 * (1 + 1e-12))
        pos, vel = integrate(pos, vel, res.accel, p)
        assert np.all(np.linalg.norm(vel, axis=1) <= p.max_speed_m_s)
        assert np.isfinite(pos).all() and np.isfinite(vel).all()
        t += p.dt_s


@given(
    arrays(np.float64, st.tuples(st.integers(2, 10), st.sampled_from([2, 3])),
           elements=st.floats(-1e6, 1e6)),
    st.floats(0, 1e9),
    st.sampled_from(MODELS),
)
def test_finite_output_for_any_finite_input(pos, t, model):
    p = ModelParams(model=model)
    # Coincident agents included: duplicate a row on purpose.
    pos = np.vstack([pos, pos[:1]])
    res = accel_batch(pos, t, p, pos0_m=pos[::-1].copy(), vel_m_s=pos * 0.001)
    assert np.isfinite(res.accel).all()
    assert np.all(np.linalg.norm(res.accel, axis=1) <= p.accel_limit_m_s2 * (1 + 1e-12))


def test_coincident_agents_finite_and_bounded():
    p = ModelParams()
    pos = np.zeros((3, 2))
    res = accel_batch(pos, 0.0, p, pos0_m=pos, vel_m_s=pos)
    assert np.isfinite(res.accel).all()
    assert list(res.n_neighbors) == [2, 2, 2]


def test_no_neighbours_zero_accel_and_t0_bounded():
    p = ModelParams()
    pos = np.array([[0.0, 0.0], [100.0, 0.0]])
    res = accel_batch(pos, 0.0, p, pos0_m=pos)
    np.testing.assert_array_equal(res.accel, 0.0)
    assert list(res.n_neighbors) == [0, 0]
    a, c = accel_agent(pos[0], np.empty((0, 2)), 0.0, p, own_pos0_m=pos[0], nbr_pos0_m=np.empty((0, 2)))
    assert c == 0 and np.all(a == 0)


def test_non_finite_agent_is_isolated_and_gets_zero():
    p = ModelParams()
    pos = np.array([[0.0, 0.0], [2.0, 0.0], [np.nan, 1.0]])
    res = accel_batch(pos, 5.0, p, pos0_m=np.zeros((3, 2)), pairs=(np.array([0, 0, 1]), np.array([1, 2, 2])))
    assert np.isfinite(res.accel).all()
    assert list(res.n_neighbors) == [1, 1, 0]
    np.testing.assert_array_equal(res.accel[2], 0.0)
    # per-agent: a NaN neighbour in the table is ignored
    a, c = accel_agent(pos[0], pos[1:], 5.0, p, own_pos0_m=np.zeros(2), nbr_pos0_m=np.zeros((2, 2)))
    assert c == 1 and np.allclose(a, res.accel[0])


def test_unknown_reference_contributes_no_alignment():
    p = ModelParams()
    pos = np.array([[0.0, 0.0], [3.0, 0.0]])
    known = accel_agent(pos[0], pos[1:], 50.0, p, own_pos0_m=np.zeros(2), nbr_pos0_m=np.array([[3.0, 0.0]]))[0]
    unknown = accel_agent(pos[0], pos[1:], 50.0, p, own_pos0_m=np.zeros(2), nbr_pos0_m=np.array([[np.nan, np.nan]]))[0]
    np.testing.assert_allclose(known, unknown)  # reference equals current offset: no error term
    moved = accel_agent(pos[0], pos[1:], 50.0, p, own_pos0_m=np.zeros(2), nbr_pos0_m=np.array([[5.0, 0.0]]))[0]
    assert not np.allclose(moved, known)


def test_hand_computed_pair():
    """Two agents 3 m apart, t = 20 s: a_0 = (psi + w) d - w d0 with psi = 1 - 1/3, w = max(1/20, 0.1)."""
    p = ModelParams()
    pos = np.array([[0.0, 0.0], [3.0, 0.0]])
    pos0 = np.array([[0.0, 0.0], [2.0, 1.0]])
    a = accel_batch(pos, 20.0, p, pos0_m=pos0).accel
    psi, w = 1 - 1 / 3, 0.1
    expected0 = (psi + w) * np.array([3.0, 0.0]) - w * np.array([2.0, 1.0])
    np.testing.assert_allclose(a[0], expected0)
    np.testing.assert_allclose(a[1], -expected0)


def test_flock_step_matches_pure_functions_step_by_step():
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 25, (40, 2))
    vel = rng.uniform(-1, 1, (40, 2))
    for model in MODELS:
        p = ModelParams(model=model)
        flock = Flock(pos, vel, p)
        x, v, t = pos.copy(), vel.copy(), 0.0
        for _ in range(150):
            flock.step()
            res = accel_batch(x, t, p, pos0_m=pos, vel_m_s=v, pairs=find_pairs(x, p.radius_m))
            x, v = integrate(x, v, res.accel, p)
            t += p.dt_s
        np.testing.assert_allclose(flock.pos, x, atol=1e-9)
        np.testing.assert_allclose(flock.vel, v, atol=1e-9)
        assert math.isclose(flock.t, t)


def test_ensemble_groups_do_not_interact():
    rng = np.random.default_rng(4)
    a_pos, b_pos = rng.uniform(0, 25, (30, 2)), rng.uniform(0, 25, (30, 2))
    a_vel, b_vel = rng.uniform(-1, 1, (30, 2)), rng.uniform(-1, 1, (30, 2))
    p = ModelParams()
    alone = Flock(a_pos, a_vel, p)
    both = Flock(np.vstack([a_pos, b_pos]), np.vstack([a_vel, b_vel]), p, groups=np.repeat([0, 1], 30))
    for _ in range(200):
        alone.step()
        both.step()
    np.testing.assert_allclose(both.pos[:30], alone.pos, atol=1e-9)


@pytest.mark.parametrize(
    "field,value",
    [("radius_m", 0), ("radius_m", float("nan")), ("max_speed_m_s", -1), ("threshold_k", 0),
     ("dt_s", 0.5), ("time_to_max_speed_s", float("inf")), ("model", "bogus"), ("radius_m", "7")],
)
def test_invalid_parameters_named(field, value):
    with pytest.raises(ParameterError, match=field if field != "model" else "model"):
        ModelParams(**{field: value})


def test_near_coincident_pair_batch_equals_per_agent():
    """Regression (hypothesis found it): agents 1e-12 m apart, both forms agree and stay bounded."""
    p = ModelParams()
    pos = np.array([[0.0, 1e-12], [1e-12, 1e-12]])
    res = accel_batch(pos, 0.0, p, pos0_m=np.zeros((2, 2)))
    a0, c0 = accel_agent(pos[0], pos[1:], 0.0, p, own_pos0_m=np.zeros(2), nbr_pos0_m=np.zeros((1, 2)))
    assert c0 == 1
    np.testing.assert_allclose(a0, res.accel[0], atol=1e-12)
    assert np.isfinite(res.accel).all()


# --- the all-pairs step of small flocks (DenseStep) against the pair kernel ----------------------

def _paper_start(n, m, seed):
    from flockctl.sim import SimConfig, initial_conditions

    return initial_conditions(SimConfig(agents=n, dim=m), np.random.default_rng(seed))


# steps: as many as the law keeps rounding differences below 1e-9 m (the unstable laws amplify
# them exponentially, whichever form computes the sums: ~1e-12 m after 1,000 steps of posvel)
@pytest.mark.parametrize("model,steps", [("position", 4000), ("nothreshold", 1500), ("posvel", 800)])
@pytest.mark.parametrize("n,m", [(50, 2), (40, 3)])
def test_dense_step_same_trajectories_as_pair_kernel(model, steps, n, m):
    p = ModelParams(model=model)
    pos, vel = _paper_start(n, m, n + m)
    dense = Flock(pos, vel, p, step_method="dense")
    pairs = Flock(pos, vel, p, step_method="pairs")
    assert dense._dense is not None and pairs._dense is None
    worst, clipped, changed = 0.0, 0, set()
    for _ in range(steps):
        a, b = dense.step(), pairs.step()
        np.testing.assert_array_equal(a.n_neighbors, b.n_neighbors)  # the same neighbour sets
        worst = max(worst, float(np.abs(dense.pos - pairs.pos).max()))
        clipped += bool(np.linalg.norm(b.accel, axis=1).max() >= p.accel_limit_m_s2 * (1 - 1e-12))
        changed.add(tuple(b.n_neighbors))
    assert worst <= 1e-9, worst
    np.testing.assert_allclose(dense.vel, pairs.vel, rtol=0, atol=1e-9)
    np.testing.assert_allclose(dense.last.accel, pairs.last.accel, rtol=0, atol=1e-8)
    assert dense.t == pairs.t and dense.steps == pairs.steps == steps
    # the run exercised the law: the limit bit, neighbourhoods changed, the flock moved
    assert clipped > 0 and len(changed) > 10
    assert np.abs(pairs.pos - pos).max() > 1.0


def test_dense_step_ensemble_and_coincident_agents():
    p = ModelParams()
    pos, vel = _paper_start(20, 2, 3)
    pos[1] = pos[0]  # a coincident pair: the bounded direction, never NaN
    both_p, both_v = np.concatenate([pos, pos]), np.concatenate([vel, vel])  # overlapping flocks
    groups = np.repeat([0, 1], 20)
    dense = Flock(both_p, both_v, p, groups=groups, step_method="dense")
    pairs = Flock(both_p, both_v, p, groups=groups, step_method="pairs")
    alone = Flock(pos, vel, p, step_method="dense")
    for _ in range(600):
        dense.step(), pairs.step(), alone.step()
    assert np.isfinite(dense.pos).all()
    np.testing.assert_allclose(dense.pos, pairs.pos, rtol=0, atol=1e-11)
    # no pair across the groups (sums over 40 columns instead of 20: the same up to rounding)
    np.testing.assert_allclose(dense.pos[:20], alone.pos, rtol=0, atol=1e-11)
    np.testing.assert_allclose(dense.pos[20:], alone.pos, rtol=0, atol=1e-11)


def test_dense_step_advance_and_outside_assignment():
    p = ModelParams()
    pos, vel = _paper_start(30, 2, 5)
    one, many = Flock(pos, vel, p), Flock(pos, vel, p)
    assert one._dense is not None  # n = 30: the all-pairs path by default
    for _ in range(37):
        one.step()
    many.advance(30)
    many.advance(7)
    np.testing.assert_array_equal(one.pos, many.pos)
    np.testing.assert_array_equal(one.last.accel, many.last.accel)
    assert one.t == many.t and many.steps == 37
    # a state set from outside is taken up; a non-finite agent goes through the pair kernel's
    # guards (no neighbour, zero acceleration) exactly as there
    ref = Flock(pos, vel, p, step_method="pairs")
    for f in (one, ref):
        f.pos = np.array(many.pos)
        f.vel = np.array(many.vel)
        f.pos[4] = np.nan
        f.steps, f.t = many.steps, many.t
        f.step()
    assert one.last.n_neighbors[4] == 0 and np.isfinite(one.pos[np.arange(30) != 4]).all()
    np.testing.assert_allclose(one.pos, ref.pos, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="step method"):
        Flock(pos, vel, p, step_method="fast")


def test_pair_kernel_scratch_reused_never_in_results():
    """The P-element scratch arrays live with the PairSet: a second call on the same pairs gives
    the same numbers bit for bit, and no result is a view of a scratch array."""
    rng = np.random.default_rng(8)
    pos = rng.uniform(0, 40, (300, 3))
    pos0 = pos + rng.uniform(-1, 1, pos.shape)
    vel = rng.uniform(-2, 2, pos.shape)
    for model in MODELS:
        p = ModelParams(model=model)
        ps = PairSet(*find_pairs(pos, p.radius_m + 1.0), 300)
        d0 = (pos0[ps.J] - pos0[ps.I])
        first = accel_batch(pos, 3.0, p, vel_m_s=vel, pairs=ps, pair_d0_m=d0)
        kept = first.accel.copy(), first.n_neighbors.copy()
        assert ps._ws  # scratch kept
        again = accel_batch(pos * 1.01, 3.0, p, vel_m_s=vel, pairs=ps, pair_d0_m=d0)  # overwrites it
        np.testing.assert_array_equal(first.accel, kept[0])
        np.testing.assert_array_equal(first.n_neighbors, kept[1])
        for a in ps._ws.values():
            assert not np.shares_memory(a, again.accel) and not np.shares_memory(a, again.n_neighbors)
        fresh = accel_batch(pos, 3.0, p, vel_m_s=vel, pairs=(ps.I, ps.J), pair_d0_m=d0)
        np.testing.assert_array_equal(accel_batch(pos, 3.0, p, vel_m_s=vel, pairs=ps, pair_d0_m=d0).accel,
                                      fresh.accel)


def test_sample_pairs_cover_every_pair_and_leave_the_rebuilds_unchanged():
    p = ModelParams()
    pos, vel = _paper_start(200, 2, 9)  # n > DENSE_STEP_MAX_N: the pair kernel
    sampled, plain = Flock(pos, vel, p), Flock(pos, vel, p)
    assert sampled._dense is None
    for k in range(300):
        sampled.step(), plain.step()
        if k % 7 == 0:
            ps = sampled.sample_pairs()
            d = np.linalg.norm(sampled.pos[ps.J] - sampled.pos[ps.I], axis=1)
            within = {(i, j) for i, j, dd in zip(ps.I, ps.J, d) if dd <= p.radius_m}
            I, J = find_pairs(sampled.pos, p.radius_m, "dense")
            assert within == set(zip(I.tolist(), J.tolist()))
    np.testing.assert_array_equal(sampled.pos, plain.pos)  # the same list at every step
    assert sampled.verlet.rebuilds == plain.verlet.rebuilds > 3
    assert Flock(pos[:30], vel[:30], p).sample_pairs() is None  # all pairs: no list
