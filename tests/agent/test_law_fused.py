"""The field law's fused tick (``FieldLaw._step_fused``) against its reference
(``FieldLaw.step_reference``: ``field_agent_step`` per model step, ``PairReference.update``,
``Steering.step``): the same setpoints, references, accelerations, neighbour counts and flags on
the same inputs, tick after tick, in every regime the fused path takes (global and pair
references, station / migrate / goto, the guard and the tether acting, neighbours entering and
leaving the radius, unknown p(0)s, stalls of several model steps, ticks without a model step), for
both fused kernels (the model steps in Python or in ``flockctl._ckernel.field_steps``); and the two
kernels against each other on rows the reference path never sees (non-finite references and
p(0)s, coincident neighbours), and the C kernel's refusal of malformed buffers."""

from __future__ import annotations

import functools
import zlib
from dataclasses import dataclass

import numpy as np
import pytest

from flockctl import ckernel
from flockctl.agent.law import FieldLaw, _fused_applies
from flockctl.agent.navigation import Steering
from flockctl.agent.table import NeighbourArrays
from flockctl.model import ModelParams
from flockctl.model.field import FieldParams
from flockctl.model.navigation import NavParams, SteerCommand

TOL = 1e-12
KERNEL_TOL = 1e-14  # the C kernel against the Python fused loop: the same operations

NO_C = "the C extension flockctl._ckernel is not built (python setup.py build_ext --inplace)"
KERNELS = [pytest.param("c", marks=pytest.mark.skipif(not ckernel.available(), reason=NO_C)),
           "python"]


def arrays(rng: np.random.Generator, k: int, centre: np.ndarray, spread: float, t_swarm: float,
           pos0_nan: float = 0.1) -> NeighbourArrays:
    pos = centre + rng.uniform(-spread, spread, (k, 2))
    ref = pos + rng.normal(0.0, 0.3, (k, 2))
    pos0 = pos + rng.normal(0.0, 0.5, (k, 2))
    pos0[rng.random(k) < pos0_nan] = np.nan
    pos3 = np.column_stack([pos, np.full(k, 10.0)])
    return NeighbourArrays(
        ids=rng.permutation(np.arange(1, k + 1) * 3)[:k].astype(np.int64), pos_m=pos, pos3_m=pos3,
        ref_m=ref, pos0_m=pos0, age_s=rng.uniform(0, 0.1, k),
        ref_t_s=t_swarm - rng.uniform(0.0, 0.12, k), ref_vel_m_s=rng.normal(0.0, 0.3, (k, 2)))


def pair_of_laws(model: str, pair: bool, fparams: FieldParams, nav: NavParams, kernel: str = "python",
                 other: str | None = None):
    """Two laws on the same inputs: the fused one on ``kernel``, the other fused on ``other``
    (None: ``step_reference``)."""
    params = ModelParams(model=model)
    a = FieldLaw(params, fparams, nav, pair_reference=pair)
    b = FieldLaw(params, fparams, nav, pair_reference=pair)
    a.kernel = kernel
    if other is None:
        b.fused = False
    else:
        b.kernel = other
    return a, b


def assert_same(oa, ob, la: FieldLaw, lb: FieldLaw, sa: Steering, sb: Steering, where: str,
                tol: float = TOL) -> None:
    np.testing.assert_allclose(oa.vel_cmd_m_s, ob.vel_cmd_m_s, rtol=0, atol=tol, err_msg=where)
    np.testing.assert_allclose(oa.ref_pos_m, ob.ref_pos_m, rtol=0, atol=tol, err_msg=where)
    np.testing.assert_allclose(oa.accel_m_s2, ob.accel_m_s2, rtol=0, atol=tol, err_msg=where)
    assert oa.n_neighbors == ob.n_neighbors, where
    assert oa.flags == ob.flags, where
    np.testing.assert_allclose(la.ref.vel_m_s, lb.ref.vel_m_s, rtol=0, atol=tol, err_msg=where)
    np.testing.assert_allclose(sa.frame.disp_m, sb.frame.disp_m, rtol=0, atol=tol, err_msg=where)
    np.testing.assert_allclose(sa.frame.vel_m_s, sb.frame.vel_m_s, rtol=0, atol=tol, err_msg=where)
    assert la.clock.t_s == lb.clock.t_s, where
    if la.pairs is not None:
        assert la.pairs.t0 == lb.pairs.t0 and la.pairs.last_in == lb.pairs.last_in, where
        assert la.pairs.d0.keys() == lb.pairs.d0.keys(), where
        keys = sorted(la.pairs.d0)
        np.testing.assert_allclose(np.array([la.pairs.d0[j] for j in keys]).reshape(-1, 2),
                                   np.array([lb.pairs.d0[j] for j in keys]).reshape(-1, 2),
                                   rtol=0, atol=tol, err_msg=where)


CASES = [
    # model, pair reference, command, t0 given, neighbour spread (m)
    ("position", True, SteerCommand(), True, 6.0),
    ("position", True, SteerCommand.migrate((0.4, -0.2)), True, 9.0),
    ("position", False, SteerCommand.goto((30.0, 12.0)), True, 6.0),
    ("position", False, SteerCommand.migrate((0.0, 0.5)), False, 12.0),
    ("nothreshold", True, SteerCommand.goto((-8.0, 3.0)), True, 5.0),
    ("nothreshold", False, SteerCommand(), False, 3.0),
]


@dataclass(frozen=True)
class Tick:
    """One tick's inputs and the state ``step_reference`` left after it."""

    own: np.ndarray
    nb: NeighbourArrays
    t: float
    center0: np.ndarray | None
    t0: float | None
    out: object  # LawOutput
    ref_vel: np.ndarray
    frame_disp: np.ndarray
    frame_vel: np.ndarray
    clock_t: float
    pairs: tuple | None  # (t0, last_in, d0) copies


def snapshot(out, law: FieldLaw, st: Steering, own, nb, t, center0, t0) -> Tick:
    pairs = None
    if law.pairs is not None:
        ps = law.pairs
        pairs = (dict(ps.t0), dict(ps.last_in), {j: d.copy() for j, d in ps.d0.items()})
    return Tick(own, nb, t, center0, t0, out, law.ref.vel_m_s.copy(), st.frame.disp_m.copy(),
                st.frame.vel_m_s.copy(), law.clock.t_s, pairs)


def assert_snapshots(a: Tick, b: Tick, where: str, tol: float = TOL) -> None:
    oa, ob = a.out, b.out
    for x, y in ((oa.vel_cmd_m_s, ob.vel_cmd_m_s), (oa.ref_pos_m, ob.ref_pos_m),
                 (oa.accel_m_s2, ob.accel_m_s2), (a.ref_vel, b.ref_vel),
                 (a.frame_disp, b.frame_disp), (a.frame_vel, b.frame_vel)):
        np.testing.assert_allclose(x, y, rtol=0, atol=tol, err_msg=where)
    assert oa.n_neighbors == ob.n_neighbors and oa.flags == ob.flags, where
    assert a.clock_t == b.clock_t, where
    if a.pairs is not None:
        assert a.pairs[0] == b.pairs[0] and a.pairs[1] == b.pairs[1], where
        assert a.pairs[2].keys() == b.pairs[2].keys(), where
        keys = sorted(a.pairs[2])  # one comparison of all the offsets (one per pair is slow)
        np.testing.assert_allclose(np.array([a.pairs[2][j] for j in keys]).reshape(-1, 2),
                                   np.array([b.pairs[2][j] for j in keys]).reshape(-1, 2),
                                   rtol=0, atol=tol, err_msg=where)


OWN0 = np.array([1.0, -2.0])


def started_law(model: str, pair: bool, command) -> tuple[FieldLaw, Steering]:
    """A case's law and its steering, reset at OWN0 at t = 0 and started on the ground."""
    nav = NavParams()
    law = FieldLaw(ModelParams(model=model), FieldParams(), nav, pair_reference=pair)
    st = Steering(nav, 2, command)
    law.reset(OWN0, t_s=0.0)
    st.start(False)
    return law, st


@functools.cache
def reference_run(model, pair, command, with_t0, spread) -> tuple[Tick, ...]:
    """The case's 300 ticks through ``step_reference`` (once per case, for both kernels): mostly
    50 ms ticks, sometimes a stall (several steps) or no model step at all; the guard and the
    tether made to act."""
    rng = np.random.default_rng(zlib.crc32(repr((model, pair, command, with_t0, spread)).encode()))
    law, st = started_law(model, pair, command)
    law.fused = False
    t0_swarm = 1.7e9
    own = OWN0.copy()
    t = 0.0
    ticks = []
    for tick in range(300):
        r = rng.random()
        t += 0.05 if r < 0.85 else (0.0 if r < 0.92 else rng.uniform(0.1, 0.6))
        k = int(rng.integers(0, 60)) if tick % 7 else 0
        nb = arrays(rng, k, own, spread, t0_swarm + t)
        if tick % 11 == 3 and k:  # a neighbour measured inside the guard distance
            pos = nb.pos_m.copy()
            pos[0] = own + np.array([0.5, 0.3])
            nb = NeighbourArrays(nb.ids, pos, np.column_stack([pos, np.full(k, 10.0)]), nb.ref_m, nb.pos0_m,
                                 nb.age_s, nb.ref_t_s, nb.ref_vel_m_s)
        if tick % 13 == 5:  # the vehicle lags its reference by more than the tether
            own = law.ref.pos_m + np.array([4.0, -1.0])
        else:
            own = own + rng.normal(0.0, 0.05, 2)
        center0 = np.array([0.5, 0.5]) if tick % 5 else None
        t0 = t0_swarm if with_t0 else None
        out = law.step(own, OWN0, nb, t, 0.05, None, t0_swarm_s=t0, steering=st, center0_m=center0)
        ticks.append(snapshot(out, law, st, own, nb, t, center0, t0))
    return tuple(ticks)


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("model,pair,command,with_t0,spread", CASES)
def test_fused_tick_equals_the_reference(model, pair, command, with_t0, spread, kernel):
    law, st = started_law(model, pair, command)
    law.kernel = kernel
    fused_ticks = guard_ticks = tether_ticks = 0
    counts = set()
    for tick, ref in enumerate(reference_run(model, pair, command, with_t0, spread)):
        fused_ticks += _fused_applies(law, ref.own, OWN0, st, None)
        out = law.step(ref.own, OWN0, ref.nb, ref.t, 0.05, None, t0_swarm_s=ref.t0, steering=st,
                       center0_m=ref.center0)
        got = snapshot(out, law, st, ref.own, ref.nb, ref.t, ref.center0, ref.t0)
        assert_snapshots(got, ref, f"tick {tick} (k = {len(ref.nb.ids)})")
        guard_ticks += "law_guard" in out.flags
        tether_ticks += "tether" in out.flags
        counts.add(out.n_neighbors)
    # the regimes were exercised, through the fused path
    assert fused_ticks == 300
    assert guard_ticks > 5 and tether_ticks > 5
    assert 0 in counts and max(counts) > 5


@pytest.mark.parametrize("kernel", KERNELS)
def test_pair_references_retaken_after_a_gap_match(kernel):
    """A neighbour leaving the radius for longer than the gap and coming back: a new pair
    reference, taken at the same model step by both paths."""
    fparams, nav = FieldParams(), NavParams()
    la, lb = pair_of_laws("position", True, fparams, nav, kernel)
    sa, sb = Steering(nav, 2), Steering(nav, 2)
    own0 = np.zeros(2)
    for law, st in ((la, sa), (lb, sb)):
        law.reset(own0, t_s=0.0)
        st.start(False)
    t = 0.0
    for tick in range(200):
        t += 0.05
        inside = (tick // 40) % 2 == 0  # 2 s in, 2 s out (gap 1 s)
        d = 3.0 if inside else 20.0
        pos = np.array([[d, 0.5], [-2.0, 2.5]])
        nb = NeighbourArrays(np.array([7, 9]), pos, np.column_stack([pos, [10.0, 10.0]]), pos + 0.1,
                             pos.copy(), np.zeros(2), np.full(2, t), np.zeros((2, 2)))
        oa = la.step(own0, own0, nb, t, 0.05, None, t0_swarm_s=0.0, steering=sa)
        ob = lb.step(own0, own0, nb, t, 0.05, None, t0_swarm_s=0.0, steering=sb)
        assert_same(oa, ob, la, lb, sa, sb, f"tick {tick}")
    assert la.pairs.t0[7] > 7.0  # re-taken on the last return


def test_outside_the_steady_state_the_reference_runs():
    """Joining, a join transit, 3D: not fused (and so the reference's numbers by construction)."""
    nav = NavParams()
    law = FieldLaw(ModelParams(model="position"), FieldParams(), nav, pair_reference=True)
    own = np.zeros(2)
    law.reset(own, t_s=0.0)
    st = Steering(nav, 2)
    st.start(False)
    assert _fused_applies(law, own, own, st, None)
    assert not _fused_applies(law, own, own, st, np.array([0.5, 0.0]))
    st.start(True)
    assert not _fused_applies(law, own, own, st, None)
    law3 = FieldLaw(ModelParams(model="position"), FieldParams(), nav)
    law3.reset(np.zeros(3), t_s=0.0)
    assert not _fused_applies(law3, np.zeros(3), np.zeros(3), Steering(nav, 3), None)
    assert not _fused_applies(law, np.array([np.nan, 0.0]), own, Steering(nav, 2), None)


def hostile_arrays(rng: np.random.Generator, k: int, centre: np.ndarray,
                   t_swarm: float) -> NeighbourArrays:
    """Rows the reference path's own test never builds: NaN / inf references, p(0)s, stamps and
    rates, neighbours coincident with each other and with the own reference."""
    nb = arrays(rng, k, centre, 4.0, t_swarm, pos0_nan=0.2)
    ref, pos0, ref_t, ref_v = nb.ref_m.copy(), nb.pos0_m.copy(), nb.ref_t_s.copy(), nb.ref_vel_m_s.copy()
    bad = (np.nan, np.inf, -np.inf)
    for row in range(k):
        u = rng.random()
        if u < 0.08:
            ref[row, rng.integers(0, 2)] = bad[rng.integers(0, 3)]
        elif u < 0.14:
            pos0[row, rng.integers(0, 2)] = bad[rng.integers(0, 3)]
        elif u < 0.18:
            ref_t[row] = bad[rng.integers(0, 3)]
        elif u < 0.22:
            ref_v[row, rng.integers(0, 2)] = bad[rng.integers(0, 3)]
        elif u < 0.32:
            ref[row] = centre  # on the own reference (no t0: exactly; with: nearly)
            ref_v[row] = 0.0
        elif u < 0.40 and row:
            ref[row] = ref[row - 1]  # two coincident neighbours
    return NeighbourArrays(nb.ids, nb.pos_m, nb.pos3_m, ref, pos0, nb.age_s, ref_t, ref_v)


@pytest.mark.skipif(not ckernel.available(), reason=NO_C)
@pytest.mark.parametrize("model,pair,command,with_t0", [
    ("position", True, SteerCommand.goto((20.0, -5.0)), True),
    ("position", False, SteerCommand.migrate((0.3, 0.3)), True),
    ("nothreshold", True, SteerCommand(), False),
    ("position", False, SteerCommand.goto((-4.0, 9.0)), False),
])
def test_c_kernel_equals_the_python_fused_loop(model, pair, command, with_t0):
    """The C and the Python fused kernels tick by tick to 1e-14, on hostile rows, no rows, and a
    reference velocity gone non-finite (re-seeded inside the loop, after the pair update)."""
    rng = np.random.default_rng(zlib.crc32(repr((model, pair, command, with_t0)).encode()))
    nav = NavParams()
    la, lb = pair_of_laws(model, pair, FieldParams(), nav, "c", other="python")
    sa, sb = Steering(nav, 2, command), Steering(nav, 2, command)
    own0 = np.array([0.5, -1.0])
    for law, st in ((la, sa), (lb, sb)):
        law.reset(own0, t_s=0.0)
        st.start(False)
    t0_swarm = 5.0e8
    own, t = own0.copy(), 0.0
    reseeds = 0
    counts = set()
    for tick in range(150):
        t += 0.05 if tick % 9 else 0.3
        k = 0 if tick % 6 == 0 else int(rng.integers(1, 40))
        nb = hostile_arrays(rng, k, la.ref.pos_m.copy(), t0_swarm + t)
        own = own + rng.normal(0.0, 0.05, 2)
        if tick % 17 == 4:  # a non-finite reference velocity: _prepare keeps it, the loop re-seeds
            for law in (la, lb):
                law.ref = type(law.ref)(law.ref.pos_m.copy(), np.array([np.nan, 0.0]))
            reseeds += 1
        center0 = np.array([1.0, 0.0]) if tick % 4 else None
        t0 = t0_swarm if with_t0 else None
        assert _fused_applies(la, own, own0, sa, None)
        oa = la.step(own, own0, nb, t, 0.05, None, t0_swarm_s=t0, steering=sa, center0_m=center0)
        with np.errstate(invalid="ignore", over="ignore"):  # numpy on the inf rows (C: silent)
            ob = lb.step(own, own0, nb, t, 0.05, None, t0_swarm_s=t0, steering=sb, center0_m=center0)
        assert_same(oa, ob, la, lb, sa, sb, f"tick {tick} (k = {k})", tol=KERNEL_TOL)
        assert np.isfinite(oa.vel_cmd_m_s).all() and np.isfinite(la.ref.pos_m).all()
        counts.add(oa.n_neighbors)
    assert reseeds > 5 and 0 in counts and max(counts) > 5


def field_args(k: int, pair: bool) -> list:
    """A valid argument list of ``ckernel.field_steps`` (K rows, 3 model steps)."""
    ref = np.zeros((k, 2))
    d0 = np.zeros((k, 2))
    pair_arrays = ([np.zeros(k), np.full(k, -np.inf), np.zeros(k, bool), np.zeros(k, bool),
                    np.zeros(k, bool)] if pair else [None] * 5)
    return [np.zeros(8), np.array([0.0, 0.01, 0.02]), ref, np.zeros(k), np.zeros((k, 2)), d0,
            *pair_arrays, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0),
            (0, 0.0, 0.0, 0.0, 0.0), True, 0.0, 0.5,
            (0.01, 100.0, 0.5, True, 1.0, 3.0, 1.0, 0.1, 0.5, 5.0, 10.0, 2.0, 6.0, 1.0, 3.0)]


@pytest.mark.skipif(not ckernel.available(), reason=NO_C)
def test_c_kernel_refuses_malformed_buffers():
    for pair in (True, False):
        ckernel.field_steps(*field_args(4, pair))  # valid: runs
    k = 4
    bad = [  # (argument index, value, exception)
        (0, np.zeros(7), ValueError),  # state (8,)
        (0, np.zeros(8, dtype=np.float32), ValueError),
        (1, [0.0, 0.01], ValueError),  # times: not a buffer
        (2, np.zeros((k, 3)), ValueError),  # ref (K, 2)
        (2, np.zeros((k, 4))[:, ::2], ValueError),  # not contiguous
        (2, np.zeros((k, 2), dtype=np.int64), ValueError),
        (3, np.zeros(k + 1), ValueError),  # ref_t (K,)
        (4, np.zeros((k - 1, 2)), ValueError),  # ref_vel (K, 2)
        (6, np.zeros(k, dtype=np.float32), ValueError),  # pt0
        (8, np.zeros(k), ValueError),  # known: bool
        (9, np.zeros(k + 1, bool), ValueError),  # seen (K,)
        (16, (7, 0.0, 0.0, 0.0, 0.0), ValueError),  # command kind
        (16, (1, 0.0, 0.0), TypeError),
        (20, (0.0,) + (100.0, 0.5, True) + (1.0,) * 11, ValueError),  # dt = 0
        (11, (0.0,), TypeError),
    ]
    for i, value, exc in bad:
        args = field_args(k, True)
        args[i] = value
        with pytest.raises(exc):
            ckernel.field_steps(*args)
    ro = field_args(k, True)
    ro[0].setflags(write=False)  # state is written
    with pytest.raises(ValueError):
        ckernel.field_steps(*ro)
    ro = field_args(k, True)
    ro[5].setflags(write=False)  # the pair offsets are written
    with pytest.raises(ValueError):
        ckernel.field_steps(*ro)
    glob = field_args(k, False)
    glob[5].setflags(write=False)  # the global reference's p(0) offsets are only read
    ckernel.field_steps(*glob)
    glob[7] = np.zeros(k)  # a pair array without pt0
    with pytest.raises(TypeError):
        ckernel.field_steps(*glob)


@pytest.mark.skipif(not ckernel.available(), reason=NO_C)
def test_c_kernel_bounds_the_command_whatever_the_numbers():
    """NaN / inf in every input: a finite command within the law's cmax, no crash."""
    rng = np.random.default_rng(3)
    vals = np.array([np.nan, np.inf, -np.inf, 0.0, 1e308, -1e-300, 2.0])
    for trial in range(200):
        k = int(rng.integers(0, 6))
        args = field_args(k, bool(trial % 2))
        args[0][:] = rng.choice(vals, 8)
        args[1] = rng.choice(vals, 3)
        for i in (2, 3, 4, 5):
            args[i][...] = rng.choice(vals, args[i].shape)
        args[11:16] = [tuple(rng.choice(vals, 2)) for _ in range(5)]
        args[16] = (int(rng.integers(0, 3)), *rng.choice(vals, 4))
        cx, cy, ax, ay, count, tether = ckernel.field_steps(*args)
        assert np.isfinite([cx, cy, ax, ay]).all() and 0 <= count <= k
        assert np.hypot(cx, cy) <= 6.0 * (1 + 1e-12)
