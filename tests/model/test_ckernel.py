"""The C kernel (flockctl._ckernel, built at install, optional) is pinned to the numpy Flock on the
same trajectories as the numba kernel is (the cases and tolerances of test_fast.py), to the numba
kernel number for number, and refuses bad input (the trajectories against numpy: test_fast.py's
``test_same_trajectories_as_numpy``, parametrized over both kernels) with a clear error. numpy stays the reference.
Skipped where the extension is not built."""

import subprocess
import sys

import numpy as np
import pytest
from flock_samples import numpy_samples

from flockctl import ckernel, fast
from flockctl.errors import ParameterError
from flockctl.model import Flock, ModelParams
from flockctl.sim import SimConfig, initial_conditions, run

needs_c = pytest.mark.skipif(not ckernel.available(), reason=ckernel.CKERNEL_ERROR or "")
needs_numba = pytest.mark.skipif(not fast.available(), reason=fast.NUMBA_ERROR or "")


@needs_c
@needs_numba
@pytest.mark.parametrize("model", ["position", "posvel"])
@pytest.mark.parametrize("n,m,n_group", [(30, 2, 30), (150, 2, 150), (120, 3, 40), (400, 3, 200)])
def test_same_numbers_as_the_numba_kernel(model, n, m, n_group):
    """The same operations in the same order (no fused multiply-adds, no fast-math): equal."""
    p = ModelParams(model=model)
    pos, vel = initial_conditions(SimConfig(agents=n, dim=m), np.random.default_rng(n + m))
    P, V = ckernel.run_flock(pos, vel, p, 300, 30, n_group=n_group)
    Pf, Vf = fast.run_flock(pos, vel, p, 300, 30, n_group=n_group)
    np.testing.assert_array_equal(P, Pf)
    np.testing.assert_array_equal(V, Vf)


@needs_c
@pytest.mark.parametrize("case", ["crowded", "sparse"])
def test_work_arrays_grow_and_still_match_numpy(case):
    """More than 32 neighbours per agent (the rows widen, the step is redone), and a cloud so
    sparse that the cell table would be huge (the kernel falls back to all pairs)."""
    p = ModelParams()
    rng = np.random.default_rng(7)
    if case == "crowded":
        pos = rng.uniform(0, 6.0, (150, 2))
    else:
        pos = rng.uniform(0, 1e9, (100, 2))
        pos[1] = pos[0] + [3.0, 0.0]  # one real pair among them
    vel = rng.normal(0, 1, pos.shape)
    P, V = ckernel.run_flock(pos, vel, p, 120, 10)
    Pn, Vn = numpy_samples(pos, vel, p, 120, 10)
    # crowded: |N_i| ~ 150 multiplies the rounding (the numba kernel differs from numpy alike)
    np.testing.assert_allclose(P, Pn, rtol=0, atol=1e-6 if case == "sparse" else 1e-9)
    np.testing.assert_allclose(V, Vn, rtol=0, atol=1e-9)
    assert np.abs(P[-1] - P[0]).max() > 0.1


@needs_c
def test_progress_chunks_give_the_same_numbers():
    p = ModelParams()
    pos, vel = initial_conditions(SimConfig(agents=50), np.random.default_rng(5))
    seen = []
    P, V = ckernel.run_flock(pos, vel, p, 9_000, 10, progress=lambda k, n: seen.append((k, n)))
    P1, V1 = ckernel.run_flock(pos, vel, p, 9_000, 10)
    assert len(seen) > 1 and seen[-1] == (9_000, 9_000)
    np.testing.assert_array_equal(P, P1)
    np.testing.assert_array_equal(V, V1)


def test_c_kernel_refuses_what_it_does_not_cover():
    from flockctl.model.plant import NoiseParams, PlantParams

    for extra in ({"law": "field"}, {"plant": PlantParams(lag_s=0.5)},
                  {"noise": NoiseParams(white_m=0.1)}, {"control_rate_hz": 10.0},
                  {"migrate_m_s": (1.0, 0.0)}, {"model": ModelParams(reference="pair")}):
        with pytest.raises(ParameterError) as exc:
            run(SimConfig(agents=5, duration_s=1.0, **extra), kernel="c")
        assert exc.value.name == "kernel" and "c kernel" in str(exc.value), extra


def test_absent_extension_gives_a_clear_error():
    """Where the extension was not built, --kernel c says how to get it (and nothing else
    breaks: the module imports, numpy runs)."""
    code = ("import sys; sys.modules['flockctl._ckernel'] = None\n"
            "from flockctl.sim import SimConfig, run\n"
            "from flockctl import ckernel\n"
            "assert not ckernel.available()\n"
            "run(SimConfig(agents=5, duration_s=0.1))\n"
            "try:\n"
            "    run(SimConfig(agents=5, duration_s=0.1), kernel='c')\n"
            "except ValueError as e:\n"
            "    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "parameter 'kernel'" in out.stdout and "not built" in out.stdout
    assert "pip install -e ." in out.stdout and "build_ext --inplace" in out.stdout


@pytest.mark.parametrize("what", ["pos", "vel"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_initial_state_is_refused_as_numpy_refuses_it(what, bad):
    p = ModelParams()
    pos, vel = initial_conditions(SimConfig(agents=20), np.random.default_rng(1))
    (pos if what == "pos" else vel)[3, 1] = bad
    runners = [lambda: Flock(pos, vel, p)]
    if ckernel.available():
        runners.append(lambda: ckernel.run_flock(pos, vel, p, 10, 5))
    if fast.available():
        runners.append(lambda: fast.run_flock(pos, vel, p, 10, 5))
    for go in runners:
        with pytest.raises(ValueError, match="must be finite"):
            go()


@needs_c
@pytest.mark.parametrize("n", [30, 150])  # all pairs / cell list
def test_the_c_core_given_a_nan_agent_isolates_it_and_stays_in_bounds(n):
    """Called directly (past the wrapper's check), a NaN position takes part in no pair (as in
    accel_batch's mask): the others fly exactly as the flock without it does."""
    from flockctl import _ckernel

    p = ModelParams()
    pos, vel = initial_conditions(SimConfig(agents=n), np.random.default_rng(n))
    for bad in (0, n // 2):  # the first agent of the group (the cell grid's origin) or another
        q = pos.copy()
        q[bad] = np.nan
        v = vel.copy()
        out_p, out_v = np.zeros((3, n, 2)), np.zeros((3, n, 2))
        s = _ckernel.run(q, v, q.copy(), out_p, out_v, 0, 200, 100, 1, n, p.radius_m,
                         p.max_speed_m_s, p.accel_limit_m_s2, p.threshold_k, p.dt_s, 0, n <= 64)
        assert s == 3
        keep = np.arange(n) != bad
        ref, _ = ckernel.run_flock(pos[keep], vel[keep], p, 200, 100)
        assert np.isfinite(out_p[1:, keep]).all() and np.isnan(out_p[1:, bad]).all()
        np.testing.assert_allclose(out_p[1:, keep], ref[1:], rtol=0, atol=1e-11)


@needs_c
def test_wrong_buffers_raise_a_clear_error():
    from flockctl import _ckernel

    p = ModelParams()
    n = 10

    def call(**kw):
        a = dict(p=np.zeros((n, 2)), v=np.zeros((n, 2)), p0=np.zeros((n, 2)),
                 out_p=np.zeros((3, n, 2)), out_v=np.zeros((3, n, 2)), step0=0, steps=20, every=10,
                 s0=1, n_group=n, r=p.radius_m, vmax=p.max_speed_m_s, s_lim=p.accel_limit_m_s2,
                 k_thr=p.threshold_k, dt=p.dt_s, model=0, dense=True)
        a.update(kw)
        return _ckernel.run(*a.values())

    assert call() == 3  # the good call writes samples 1 and 2
    ro = np.zeros((n, 2))
    ro.flags.writeable = False
    cases = {
        "float64": dict(p=np.zeros((n, 2), dtype=np.float32)),
        "float64, got format l": dict(v=np.zeros((n, 2), dtype=np.int64)),
        "C-contiguous": dict(p=np.zeros((2, n)).T),
        "writable": dict(v=ro),
        "dimensions": dict(p0=np.zeros(2 * n)),
        "(N, 2) or (N, 3)": dict(p=np.zeros((n, 4)), v=np.zeros((n, 4)), p0=np.zeros((n, 4))),
        "same shape": dict(v=np.zeros((n + 1, 2))),
        "(S, N, m)": dict(out_v=np.zeros((3, n, 3))),
        "this run writes 2 from 2": dict(s0=2),
        "this run writes 3 from 1": dict(steps=30),
        "multiple of n_group": dict(n_group=3),
        "every must be": dict(every=0),
        "unknown model": dict(model=3),
        "must be finite and > 0": dict(r=float("nan")),
    }
    for msg, kw in cases.items():
        with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)")):
            call(**kw)
    with pytest.raises(ValueError, match="p must be a writable C-contiguous float64 array"):
        call(p=[[0.0, 0.0]] * n)  # a list exports no buffer
    with pytest.raises(ValueError):
        ckernel.run_flock(np.zeros((n, 4)), np.zeros((n, 4)), p, 10, 5)


@needs_c
def test_flockctl_sim_kernel_c_writes_numpys_outputs(tmp_path):
    """The command a user types: the same files as the default kernel, to rounding."""
    def sim(tag, *extra):
        out = subprocess.run([sys.executable, "-m", "flockctl", "sim", "--agents", "20",
                              "--duration", "3", "--no-plots", "--no-progress",
                              "--out", str(tmp_path / tag), *extra],
                             capture_output=True, text=True, timeout=120)
        return out

    assert sim("c", "--kernel", "c").returncode == 0
    assert sim("numpy").returncode == 0
    a, b = np.load(tmp_path / "c" / "trajectory.npz"), np.load(tmp_path / "numpy" / "trajectory.npz")
    assert a["pos"].shape == b["pos"].shape == (31, 20, 2)
    np.testing.assert_allclose(a["pos"], b["pos"], rtol=0, atol=1e-11)
    mc = np.genfromtxt(tmp_path / "c" / "metrics.csv", delimiter=",", names=True)
    mn = np.genfromtxt(tmp_path / "numpy" / "metrics.csv", delimiter=",", names=True)
    assert mc.dtype.names == mn.dtype.names and mc.shape == mn.shape == (31,)
    for name in mc.dtype.names:  # the metrics compiled too: the numpy form's, to rounding
        np.testing.assert_allclose(mc[name], mn[name], rtol=0, atol=1e-9, err_msg=name)
    refused = sim("field", "--kernel", "c", "--model", "field")
    assert refused.returncode != 0 and "the c kernel runs the ideal path" in refused.stderr


# ---- every sample's metrics compiled (ckernel.flock_metrics_series, the --kernel c path) ----

EXACT = ("min_separation", "neighbors_mean", "neighbors_min", "neighbors_max", "union", "collisions")


def compiled_metrics(P, V, r, collision_m=0.5):
    """The C function called directly (so a wrapper that fell back to numpy cannot pass for it),
    and the wrapper checked to return its numbers."""
    from flockctl import _ckernel
    from flockctl.model.metrics import METRIC_COLUMNS

    out = np.full((P.shape[0], len(METRIC_COLUMNS)), -7.0)
    _ckernel.metrics_series(np.ascontiguousarray(P, dtype=float), np.ascontiguousarray(V, dtype=float),
                            out, r ** 2, collision_m ** 2)
    direct = {name: out[:, k] for k, name in enumerate(METRIC_COLUMNS)}
    wrapped = ckernel.flock_metrics_series(P, V, r, collision_m=collision_m)
    for name in METRIC_COLUMNS:
        np.testing.assert_array_equal(wrapped[name], direct[name], err_msg=name)
    return direct


def assert_same_metrics(got, want):
    """The same pairs, so the counts, the union, the collisions and the minimum separation are
    equal; the sums (gamma, the means) are taken in another order: equal to rounding."""
    from flockctl.model.metrics import METRIC_COLUMNS

    assert tuple(got) == METRIC_COLUMNS == tuple(want)
    for name in METRIC_COLUMNS:
        assert got[name].shape == want[name].shape, name
        if name in EXACT:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
        else:
            np.testing.assert_allclose(got[name], want[name], rtol=0, atol=1e-12, err_msg=name)


@needs_c
@pytest.mark.parametrize("model", ["position", "posvel"])
@pytest.mark.parametrize("n,m", [(2, 2), (50, 2), (30, 3), (128, 2)])
def test_the_compiled_metrics_are_the_numpy_forms(model, n, m):
    """On the kernel's own trajectories (a flock forming from its random start), sample by
    sample, against ``flock_metrics_series`` (the numpy form the default path writes)."""
    from flockctl.model.metrics import flock_metrics_series

    p = ModelParams(model=model)
    pos, vel = initial_conditions(SimConfig(agents=n, dim=m), np.random.default_rng(100 + n + m))
    P, V = ckernel.run_flock(pos, vel, p, 2000, 20)
    got = compiled_metrics(P, V, p.radius_m, collision_m=0.5)
    want = flock_metrics_series(P, V, p.radius_m, collision_m=0.5)
    assert_same_metrics(got, want)
    if n > 2:  # the samples exercise what they should: neighbours, and a flock that changes
        assert want["neighbors_max"].max() > 1 and np.ptp(want["gamma"][np.isfinite(want["gamma"])]) > 0.01


@needs_c
@pytest.mark.parametrize("m", [2, 3])
def test_the_compiled_metrics_at_the_edges(m):
    """Zero velocities (cosine 0), an agent alone, every agent alone (gamma NaN), coincident
    agents (a collision, separation 0), a pair exactly at the radius (a neighbour: <=), a
    pair exactly at the collision distance (not a collision: <), two components."""
    from flockctl.model.metrics import flock_metrics_series

    r = 2.5
    rng = np.random.default_rng(11 + m)
    samples = []
    base = np.zeros((8, m))
    base[:, 0] = [0.0, 2.5, 5.0, 5.0, 20.0, 20.5, 40.0, 80.0]  # 0-1, 1-2 at r; 2-3 coincident; 4-5 at 0.5
    vel = rng.normal(0, 1, (8, m))
    vel[1] = 0.0  # a zero velocity among neighbours
    samples.append((base, vel))
    lone = np.zeros((8, m))
    lone[:, 0] = np.arange(8) * 10.0  # nobody within r
    samples.append((lone, rng.normal(0, 1, (8, m))))
    still = rng.uniform(0, 4, (8, m))
    samples.append((still, np.zeros((8, m))))  # every velocity zero
    P = np.stack([s[0] for s in samples])
    V = np.stack([s[1] for s in samples])
    got = compiled_metrics(P, V, r, collision_m=0.5)
    want = flock_metrics_series(P, V, r, collision_m=0.5)
    assert_same_metrics(got, want)
    assert got["neighbors_max"][0] == 3 and got["collisions"][0] == 1 and got["min_separation"][0] == 0
    assert got["union"][0] == 4 / 8  # {0, 1, 2, 3} of 8
    assert np.isnan(got["gamma"][1]) and got["union"][1] == 1 / 8
    assert got["gamma"][2] == 0.0 and got["speed_mean"][2] == 0.0


@needs_c
def test_the_compiled_metrics_hand_what_they_do_not_cover_to_numpy(monkeypatch):
    """One agent, more agents than every-pair pays for, a NaN anywhere, a radius or collision
    distance whose square is not finite: the numpy form's numbers exactly (it is the numpy form
    that computes them: the C function is not called)."""
    from flockctl.model.metrics import SERIES_DENSE_MAX_N, flock_metrics_series

    def boom(*a):
        raise AssertionError("the C metrics were called")

    monkeypatch.setattr(ckernel._ckernel, "metrics_series", boom)
    rng = np.random.default_rng(5)
    P, V = rng.uniform(0, 10, (3, 6, 2)), rng.normal(0, 1, (3, 6, 2))
    for r, c in ((np.inf, 0.5), (2.5, np.nan), (np.float64(1e200), 0.5)):
        with np.errstate(over="ignore"):
            got, want = ckernel.flock_metrics_series(P, V, r, collision_m=c), flock_metrics_series(P, V, r, collision_m=c)
        for name in want:
            np.testing.assert_array_equal(got[name], want[name], err_msg=f"{name} r={r} c={c}")
    for n in (1, SERIES_DENSE_MAX_N + 1):
        P, V = rng.uniform(0, 3 * np.sqrt(n), (4, n, 2)), rng.normal(0, 1, (4, n, 2))
        got, want = ckernel.flock_metrics_series(P, V, 2.5), flock_metrics_series(P, V, 2.5)
        for name in want:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    P, V = rng.uniform(0, 10, (4, 20, 3)), rng.normal(0, 1, (4, 20, 3))
    P[2, 7, 1] = np.nan
    got, want = ckernel.flock_metrics_series(P, V, 2.5), flock_metrics_series(P, V, 2.5)
    for name in want:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)


@needs_c
def test_the_compiled_metrics_refuse_wrong_buffers():
    from flockctl import _ckernel

    T, n = 3, 6

    def call(**kw):
        a = dict(pos=np.zeros((T, n, 2)), vel=np.zeros((T, n, 2)), out=np.zeros((T, 10)),
                 r2=6.25, c2=0.25)
        a.update(kw)
        return _ckernel.metrics_series(*a.values())

    out = np.full((T, 10), -1.0)
    assert call(out=out) is None and np.isfinite(out[:, 1]).all()  # the good call writes
    ro = np.zeros((T, 10))
    ro.flags.writeable = False
    cases = {
        "pos must be float64": dict(pos=np.zeros((T, n, 2), dtype=np.float32)),
        "C-contiguous": dict(vel=np.zeros((T, 2, n)).transpose(0, 2, 1)),
        "writable": dict(out=ro),
        "dimensions": dict(pos=np.zeros((T, n * 2))),
        "N >= 2": dict(pos=np.zeros((T, 1, 2)), vel=np.zeros((T, 1, 2))),
        "(T, N, 2) or (T, N, 3)": dict(pos=np.zeros((T, n, 4)), vel=np.zeros((T, n, 4))),
        "same shape": dict(vel=np.zeros((T + 1, n, 2))),
        "out must be (T, 10)": dict(out=np.zeros((T, 9))),
        "r2 and c2": dict(r2=float("nan")),
    }
    for msg, kw in cases.items():
        with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)")):
            call(**kw)


@needs_c
def test_the_compiled_metrics_square_the_radius_as_numpy_does():
    """A float32 radius squares in float32 in the numpy form: a pair at a distance between the
    float32 and the float64 square is a neighbour there, and in C too."""
    from flockctl.model.metrics import flock_metrics_series

    r = np.float32(0.1)
    P = np.zeros((1, 3, 2))
    P[0, 1, 0] = np.sqrt(float(r * r))  # at the float32 square
    P[0, 2, 0] = 50.0
    V = np.ones((1, 3, 2))
    got, want = compiled_metrics(P, V, r), flock_metrics_series(P, V, r)
    assert_same_metrics(got, want)
    assert got["neighbors_max"][0] == 1 and got["union"][0] == 2 / 3


@needs_c
def test_the_compiled_metrics_of_no_sample():
    from flockctl import _ckernel
    from flockctl.model.metrics import METRIC_COLUMNS

    got = ckernel.flock_metrics_series(np.zeros((0, 5, 2)), np.zeros((0, 5, 2)), 2.5)
    assert tuple(got) == METRIC_COLUMNS and all(col.shape == (0,) for col in got.values())
    assert _ckernel.metrics_series(np.zeros((0, 5, 3)), np.zeros((0, 5, 3)), np.zeros((0, 10)), 1.0, 0.25) is None
    with pytest.raises(ValueError, match=r"out must be \(T, 10\)"):
        _ckernel.metrics_series(np.zeros((2, 5, 3)), np.zeros((2, 5, 3)), np.zeros((3, 10)), 1.0, 0.25)
