"""Neighbour search agrees across methods; metrics match hand-computed values."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from flockctl.model import VerletList, find_pairs, flock_metrics
from flockctl.model.metrics import largest_component_share


def as_set(pairs):
    return set(zip(*(p.tolist() for p in pairs)))


@given(
    arrays(np.float64, st.tuples(st.integers(0, 80), st.sampled_from([2, 3])), elements=st.floats(-40, 40)),
    st.floats(0.5, 15),
)
def test_cells_equal_dense(pos, cutoff):
    assert as_set(find_pairs(pos, cutoff, "cells")) == as_set(find_pairs(pos, cutoff, "dense"))


def test_cells_equal_dense_large_with_nan_and_far_outlier():
    rng = np.random.default_rng(1)
    pos = rng.uniform(0, 150, (1500, 2))
    pos[7] = np.nan
    pos[8] = [1e7, -1e7]
    a, b = as_set(find_pairs(pos, 7.5, "cells")), as_set(find_pairs(pos, 7.5, "dense"))
    assert a == b and len(a) > 1000
    assert not any(7 in p for p in a)


def test_groups_never_pair_across():
    pos = np.zeros((6, 2))
    groups = np.array([0, 0, 1, 1, 2, 2])
    got = as_set(find_pairs(pos, 7.5, "cells", groups))
    assert got == {(0, 1), (2, 3), (4, 5)}


def test_verlet_list_is_exact_under_motion():
    rng = np.random.default_rng(2)
    pos = rng.uniform(0, 40, (200, 2))
    vl = VerletList(7.5, skin=1.0)
    for _ in range(60):
        pos = pos + rng.uniform(-0.2, 0.2, pos.shape)
        ps = vl.pairs(pos)
        d = np.linalg.norm(pos[ps.J] - pos[ps.I], axis=1)
        within = {(i, j) for i, j, dd in zip(ps.I, ps.J, d) if dd <= 7.5}
        assert within == as_set(find_pairs(pos, 7.5, "dense"))
    assert 1 < vl.rebuilds < 60


def test_metrics_hand_computed():
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [100.0, 0.0]])
    vel = np.array([[1.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]])
    m = flock_metrics(pos, vel, 7.5, collision_m=1.5)
    # agents 0,1,2 are mutual neighbours; 3 is alone (excluded from gamma)
    # gamma: agent0: (1 + -1)/2 = 0; agent1: (1 - 1)/2 = 0; agent2: (-1 - 1)/2 = -1 -> mean -1/3
    assert m.gamma == pytest.approx(-1 / 3)
    assert m.min_separation == pytest.approx(1.0)
    assert (m.neighbors_min, m.neighbors_max) == (0, 2)
    assert m.neighbors_mean == pytest.approx(1.5)
    assert m.union == pytest.approx(0.75)
    assert m.collisions == 1
    vmean = vel.mean(axis=0)
    assert m.velocity_dispersion == pytest.approx(np.linalg.norm(vel - vmean, axis=1).mean())
    centroid = pos.mean(axis=0)
    assert m.cohesion_radius == pytest.approx(np.linalg.norm(pos - centroid, axis=1).max())


def test_static_lattice_gamma_and_aligned_gamma():
    pos = np.array([[0.0, 0.0], [2.0, 0.0]])
    assert flock_metrics(pos, np.array([[1.0, 0.0], [2.0, 0.0]]), 7.5).gamma == pytest.approx(1.0)
    assert flock_metrics(pos, np.array([[1.0, 0.0], [-2.0, 0.0]]), 7.5).gamma == pytest.approx(-1.0)


def test_min_separation_when_no_pair_within_radius():
    pos = np.array([[0.0, 0.0], [30.0, 0.0], [0.0, 50.0]])
    assert flock_metrics(pos, np.zeros((3, 2)), 7.5).min_separation == pytest.approx(30.0)


def test_components():
    assert largest_component_share(np.array([0, 2, 3]), np.array([1, 3, 4]), 6) == pytest.approx(0.5)
    assert largest_component_share(np.array([], dtype=int), np.array([], dtype=int), 4) == pytest.approx(0.25)
