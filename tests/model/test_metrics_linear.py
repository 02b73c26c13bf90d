"""The O(n) metrics (cell lists) equal their dense O(n^2) forms (flockctl.model.metrics_dense)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from flockctl.model import find_pairs, flock_metrics
from flockctl.model.metrics import (
    component_labels,
    cross_pairs_within,
    formation_rigidity,
    largest_component_share,
)
from flockctl.model.metrics_dense import (
    cross_distances_dense,
    formation_rigidity_dense,
    largest_component_share_dense,
)
from flockctl.sim import SimConfig, merge_halves, merge_report, run


def _walk(n, T, m, seed, side):
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, side, (n, m))
    steps = rng.normal(0, 0.3, (T, n, m))
    steps[0] = 0
    return p + np.cumsum(steps, axis=0)


@pytest.mark.parametrize("n,m,side", [(2, 2, 3.0), (40, 2, 25.0), (300, 2, 60.0), (150, 3, 25.0)])
def test_formation_rigidity_equals_dense(n, m, side):
    pos_T = _walk(n, 30, m, n, side)
    got, want = formation_rigidity(pos_T, 7.5), formation_rigidity_dense(pos_T, 7.5)
    assert np.isfinite(want)
    assert got == pytest.approx(want, rel=1e-12)
    # the chunked form (tiny chunks) is the same number
    assert formation_rigidity(pos_T, 7.5, chunk_elems=7) == pytest.approx(want, rel=1e-12)


def test_formation_rigidity_edge_cases():
    far = np.array([[[0.0, 0.0], [100.0, 0.0]]] * 3)
    assert np.isnan(formation_rigidity(far, 7.5)) and np.isnan(formation_rigidity_dense(far, 7.5))
    assert np.isnan(formation_rigidity(far[:1], 7.5))
    rigid = np.array([[[0.0, 0.0], [1.0, 0.0]]] * 5) + np.arange(5)[:, None, None]  # translating
    assert formation_rigidity(rigid, 7.5) == pytest.approx(0.0, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 120), st.just(2)), elements=st.floats(0, 60)),
       st.floats(0.5, 12))
def test_components_equal_dense(pos, r):
    n = pos.shape[0]
    I, J = find_pairs(pos, r)
    assert largest_component_share(I, J, n) == largest_component_share_dense(I, J, n)
    lab = component_labels(I, J, n)
    assert np.array_equal(lab[I], lab[J])  # constant on components
    assert np.all(lab <= np.arange(n)) and np.array_equal(lab[lab], lab)


def test_components_of_a_long_chain():
    n = 5000  # a path 0-1-...-n-1 given in shuffled order, plus an isolated tail
    rng = np.random.default_rng(3)
    I = np.arange(n - 101)
    perm = rng.permutation(I.size)
    lab = component_labels(I[perm], I[perm] + 1, n)
    assert np.all(lab[: n - 100] == 0) and np.array_equal(lab[n - 100:], np.arange(n - 100, n))
    assert largest_component_share(I, I + 1, n) == pytest.approx((n - 100) / n)


@pytest.mark.parametrize("seed", [0, 1])
def test_cross_pairs_equal_dense(seed):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 40, (90, 2))
    half = merge_halves(90)
    a, b, d = cross_pairs_within(pos, half, 7.5)
    dense = cross_distances_dense(pos[None], half)[0]
    aa, bb = np.nonzero(dense <= 7.5)
    assert a.size > 20
    assert np.array_equal(a, aa) and np.array_equal(b, bb)
    np.testing.assert_array_equal(d, dense[aa, bb])


def test_flock_metrics_with_candidate_pairs_equal_the_search():
    rng = np.random.default_rng(4)
    pos, vel = rng.uniform(0, 40, (400, 2)), rng.normal(size=(400, 2))
    want = flock_metrics(pos, vel, 7.5)
    got = flock_metrics(pos, vel, 7.5, pairs=find_pairs(pos, 8.5))  # a superset, as the Verlet list's
    for k, v in want.as_dict().items():
        assert getattr(got, k) == pytest.approx(v, rel=1e-12), k


def _merge_report_dense(result, settle_s=20.0, tail_s=10.0):
    """The figures of merge_report that used the (T, A, B) distances, computed that way."""
    cfg, t = result.config, result.t
    tc = result.extra["merge_contact_s"]
    r = cfg.model.radius_m
    dist = cross_distances_dense(result.pos, merge_halves(cfg.agents))
    tail = t >= t[-1] - tail_s - 1e-9
    win = np.flatnonzero((t >= tc - 1e-9) & (t <= tc + max(cfg.merge_engage_s, 1.0) + 1e-9))
    inr = dist[win] <= r
    met = inr.any(axis=0)
    first = win[np.argmax(inr, axis=0)]
    a, b = np.nonzero(met)
    drift = float((dist[-1, a, b] - dist[first[a, b], a, b]).mean())
    return float((dist <= r).sum(axis=(1, 2))[tail].mean()), drift


def test_merge_report_equals_the_dense_form():
    res = run(SimConfig(scenario="merge", agents=16, duration_s=12.0, merge_gap_m=6.0))
    rep = merge_report(res, settle_s=2.0, tail_s=3.0)
    cross, drift = _merge_report_dense(res, settle_s=2.0, tail_s=3.0)
    assert np.isfinite(rep["contact_s"]) and cross > 0
    assert rep["cross_pairs"] == pytest.approx(cross, rel=1e-12)
    assert rep["cross_drift_m"] == pytest.approx(drift, rel=1e-12, abs=1e-12)


def test_summary_rigidity_is_the_dense_one():
    res = run(SimConfig(agents=30, duration_s=4.0))
    sel = res.t >= 20.0 - 1e-9
    sel = sel if sel.any() else np.ones_like(sel)
    assert res.summary()["formation_rigidity_m"] == pytest.approx(
        formation_rigidity_dense(res.pos[sel], 7.5), rel=1e-12)
