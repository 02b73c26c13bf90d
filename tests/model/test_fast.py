"""The compiled integrator (flockctl.fast, the [fast] extra) is pinned to the numpy Flock on the
same trajectories (and the C kernel beside it, where a test names both); numpy stays the
reference. Skipped where a kernel is absent."""

import numpy as np
import pytest

from flock_samples import numpy_samples

from flockctl import ckernel, fast
from flockctl.errors import ParameterError
from flockctl.model import ModelParams
from flockctl.model.metrics import flock_metrics, flock_metrics_series
from flockctl.sim import SimConfig, initial_conditions, run, run_many

needs_numba = pytest.mark.skipif(not fast.available(), reason=fast.NUMBA_ERROR or "")
needs_c = pytest.mark.skipif(not ckernel.available(), reason=ckernel.CKERNEL_ERROR or "")
#: the compiled kernels, each pinned to numpy on the same cases
KERNELS = [pytest.param(fast, marks=needs_numba, id="numba"),
           pytest.param(ckernel, marks=needs_c, id="c")]


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("model", ["position", "nothreshold", "posvel"])
@pytest.mark.parametrize("n,m", [(30, 2), (150, 2), (40, 3)])  # all pairs / cell list; 2D, 3D
def test_same_trajectories_as_numpy(kernel, model, n, m):
    p = ModelParams(model=model)
    pos, vel = initial_conditions(SimConfig(agents=n, dim=m), np.random.default_rng(n))
    P, V = kernel.run_flock(pos, vel, p, 600, 20)
    Pn, Vn = numpy_samples(pos, vel, p, 600, 20)
    assert P.shape == Pn.shape == (31, n, m)
    tol = 1e-8 if model == "posvel" else 1e-11  # posvel amplifies rounding faster
    np.testing.assert_allclose(P, Pn, rtol=0, atol=tol)
    np.testing.assert_allclose(V, Vn, rtol=0, atol=tol)
    assert np.abs(Pn[-1] - Pn[0]).max() > 0.5  # the flock did move


@pytest.mark.parametrize("kernel", KERNELS)
def test_ensemble_groups_do_not_interact_and_coincident_agents_stay_finite(kernel):
    p = ModelParams()
    pos, vel = initial_conditions(SimConfig(agents=20), np.random.default_rng(3))
    pos[1] = pos[0]  # a coincident pair: the bounded direction guard, never NaN
    both_p = np.concatenate([pos, pos + 0.0])  # two identical flocks, overlapping in space
    both_v = np.concatenate([vel, vel])
    P, _ = kernel.run_flock(both_p, both_v, p, 300, 50, n_group=20)
    one, _ = kernel.run_flock(pos, vel, p, 300, 50)
    assert np.isfinite(P).all()
    np.testing.assert_array_equal(P[:, :20], one)
    np.testing.assert_array_equal(P[:, 20:], one)
    Pn, _ = numpy_samples(both_p, both_v, p, 300, 50, groups=np.repeat([0, 1], 20))
    np.testing.assert_allclose(P, Pn, atol=1e-11)


@pytest.mark.parametrize("name", [pytest.param("numba", marks=needs_numba),
                                  pytest.param("c", marks=needs_c)])
def test_sim_kernel_equals_numpy(name):
    cfgs = [SimConfig(agents=24, duration_s=8.0, seed=s) for s in (1, 2)]
    a = run_many(cfgs, kernel=name)
    b = run_many(cfgs)
    for ra, rb in zip(a, b):
        np.testing.assert_array_equal(ra.t, rb.t)
        np.testing.assert_allclose(ra.pos, rb.pos, atol=1e-11)
        for k, v in rb.summary().items():
            assert ra.summary()[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k


def test_numba_kernel_refuses_the_plant_path_and_unknown_kernels():
    with pytest.raises(ParameterError) as exc:
        run(SimConfig(agents=5, duration_s=1.0, law="field"), kernel="numba")
    assert exc.value.name == "kernel"
    with pytest.raises(ParameterError):
        run(SimConfig(agents=5, duration_s=1.0), kernel="cuda")


@pytest.mark.parametrize("n", [2, 50, 200])
def test_metrics_series_equal_per_sample_metrics(n):
    rng = np.random.default_rng(n)
    P = rng.uniform(0, 25 * np.sqrt(n / 50), (7, n, 2)) + np.arange(7)[:, None, None]
    V = rng.normal(0, 1, (7, n, 2))
    V[3, 0] = 0.0  # a zero velocity: cosine 0
    P[5] = P[5] * 30  # a dispersed sample: few pairs
    series = flock_metrics_series(P, V, 7.5, collision_m=0.8, chunk_elems=3 * n * n)
    for s in range(7):
        want = flock_metrics(P[s], V[s], 7.5, collision_m=0.8).as_dict()
        for k, v in want.items():
            got = series[k][s]
            assert (np.isnan(v) and np.isnan(got)) or got == pytest.approx(v, rel=1e-12, abs=1e-12), (s, k)
