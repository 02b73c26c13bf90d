"""The field law's fused tick (``FieldLaw._step_fused``) against its reference
(``FieldLaw.step_reference``: ``field_agent_step`` per model step, ``PairReference.update``,
``Steering.step``): the same setpoints, references, accelerations, neighbour counts and flags on
the same inputs, tick after tick, in every regime the fused path takes (global and pair
references, station / migrate / goto, the guard and the tether acting, neighbours entering and
leaving the radius, unknown p(0)s, stalls of several model steps, ticks without a model step)."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from flockctl.agent.law import FieldLaw, _fused_applies
from flockctl.agent.navigation import Steering
from flockctl.agent.table import NeighbourArrays
from flockctl.model import ModelParams
from flockctl.model.field import FieldParams
from flockctl.model.navigation import NavParams, SteerCommand

TOL = 1e-12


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


def pair_of_laws(model: str, pair: bool, fparams: FieldParams, nav: NavParams):
    params = ModelParams(model=model)
    a = FieldLaw(params, fparams, nav, pair_reference=pair)
    b = FieldLaw(params, fparams, nav, pair_reference=pair)
    b.fused = False
    return a, b


def assert_same(oa, ob, la: FieldLaw, lb: FieldLaw, sa: Steering, sb: Steering, where: str) -> None:
    np.testing.assert_allclose(oa.vel_cmd_m_s, ob.vel_cmd_m_s, rtol=0, atol=TOL, err_msg=where)
    np.testing.assert_allclose(oa.ref_pos_m, ob.ref_pos_m, rtol=0, atol=TOL, err_msg=where)
    np.testing.assert_allclose(oa.accel_m_s2, ob.accel_m_s2, rtol=0, atol=TOL, err_msg=where)
    assert oa.n_neighbors == ob.n_neighbors, where
    assert oa.flags == ob.flags, where
    np.testing.assert_allclose(la.ref.vel_m_s, lb.ref.vel_m_s, rtol=0, atol=TOL, err_msg=where)
    np.testing.assert_allclose(sa.frame.disp_m, sb.frame.disp_m, rtol=0, atol=TOL, err_msg=where)
    np.testing.assert_allclose(sa.frame.vel_m_s, sb.frame.vel_m_s, rtol=0, atol=TOL, err_msg=where)
    assert la.clock.t_s == lb.clock.t_s, where
    if la.pairs is not None:
        assert la.pairs.t0 == lb.pairs.t0 and la.pairs.last_in == lb.pairs.last_in, where
        assert la.pairs.d0.keys() == lb.pairs.d0.keys(), where
        for j in la.pairs.d0:
            np.testing.assert_allclose(la.pairs.d0[j], lb.pairs.d0[j], rtol=0, atol=TOL, err_msg=where)


CASES = [
    # model, pair reference, command, t0 given, neighbour spread (m)
    ("position", True, SteerCommand(), True, 6.0),
    ("position", True, SteerCommand.migrate((0.4, -0.2)), True, 9.0),
    ("position", False, SteerCommand.goto((30.0, 12.0)), True, 6.0),
    ("position", False, SteerCommand.migrate((0.0, 0.5)), False, 12.0),
    ("nothreshold", True, SteerCommand.goto((-8.0, 3.0)), True, 5.0),
    ("nothreshold", False, SteerCommand(), False, 3.0),
]


@pytest.mark.parametrize("model,pair,command,with_t0,spread", CASES)
def test_fused_tick_equals_the_reference(model, pair, command, with_t0, spread):
    rng = np.random.default_rng(zlib.crc32(repr((model, pair, command, with_t0, spread)).encode()))
    fparams = FieldParams()
    nav = NavParams()
    la, lb = pair_of_laws(model, pair, fparams, nav)
    sa, sb = Steering(nav, 2, command), Steering(nav, 2, command)
    own0 = np.array([1.0, -2.0])
    la.reset(own0, t_s=0.0)
    lb.reset(own0, t_s=0.0)
    sa.start(False)
    sb.start(False)
    t0_swarm = 1.7e9
    own = own0.copy()
    t = 0.0
    fused_ticks = guard_ticks = tether_ticks = 0
    counts = set()
    for tick in range(300):
        # mostly 50 ms ticks; sometimes a stall (several steps) or no model step at all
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
            own = la.ref.pos_m + np.array([4.0, -1.0])
        else:
            own = own + rng.normal(0.0, 0.05, 2)
        center0 = np.array([0.5, 0.5]) if tick % 5 else None
        t0 = t0_swarm if with_t0 else None
        fused_ticks += _fused_applies(la, own, own0, sa, None)
        oa = la.step(own, own0, nb, t, 0.05, None, t0_swarm_s=t0, steering=sa, center0_m=center0)
        ob = lb.step(own, own0, nb, t, 0.05, None, t0_swarm_s=t0, steering=sb, center0_m=center0)
        assert_same(oa, ob, la, lb, sa, sb, f"tick {tick} (k = {k})")
        guard_ticks += "law_guard" in oa.flags
        tether_ticks += "tether" in oa.flags
        counts.add(oa.n_neighbors)
    # the regimes were exercised, through the fused path
    assert fused_ticks == 300
    assert guard_ticks > 5 and tether_ticks > 5
    assert 0 in counts and max(counts) > 5


def test_pair_references_retaken_after_a_gap_match():
    """A neighbour leaving the radius for longer than the gap and coming back: a new pair
    reference, taken at the same model step by both paths."""
    fparams, nav = FieldParams(), NavParams()
    la, lb = pair_of_laws("position", True, fparams, nav)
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
