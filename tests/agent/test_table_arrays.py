"""``NeighbourTable.arrays`` (columns built at once) against the row-by-row form it replaced,
and ``update_state``'s rate estimate: the same arrays on a table mixing every kind of entry."""

from __future__ import annotations

import numpy as np

from flockctl.agent.table import FLYING, NeighbourArrays, NeighbourTable
from flockctl.transport import AgentState, InitialPosition, Lifecycle


def rowwise(t: NeighbourTable, now_s: float, flying_only: bool = True) -> NeighbourArrays:
    """The row-by-row construction (the reference)."""
    t.expire(now_s)
    es = [e for e in t.entries.values() if not flying_only or e.lifecycle in FLYING]
    k, m = len(es), t.dim
    ids = np.fromiter((e.agent_id for e in es), dtype=np.int64, count=k)
    pos3, ref, pos0 = np.empty((k, 3)), np.empty((k, m)), np.full((k, m), np.nan)
    age, ref_t, ref_v = np.empty(k), np.empty(k), np.zeros((k, m))
    for r, e in enumerate(es):
        pos3[r] = e.pos_m
        ref[r] = e.ref_m if e.ref_m is not None else e.pos_m[:m]
        p0 = t.pos0.get(e.agent_id)
        if p0 is not None:
            pos0[r] = p0
        age[r] = now_s - e.received_s
        ref_t[r] = e.t_s
        if e.ref_vel_m_s is not None and e.ref_m is not None:
            ref_v[r] = e.ref_vel_m_s
    return NeighbourArrays(ids, pos3[:, :m].copy(), pos3, ref, pos0, age, ref_t, ref_v)


def filled(dim: int, rng: np.random.Generator) -> NeighbourTable:
    t = NeighbourTable(0, dim, 2.0)
    t.set_epoch(4)
    states = list(Lifecycle)
    for j in range(1, 40):
        p = rng.uniform(-20, 20, 3)
        with_ref = j % 4 != 0
        for seq in range(1, 1 + int(rng.integers(1, 4))):  # 1-3 samples: a rate or not
            ref = tuple(map(float, p + 0.03 * seq)) if with_ref else None
            t.update_state(AgentState(agent_id=j, seq=seq, t_s=50.0 + 0.05 * seq, pos_enu_m=tuple(map(float, p)),
                                      lifecycle=states[j % len(states)], ref_enu_m=ref), 0.1 * j / 40)
        if j % 3:
            t.update_initial(InitialPosition(agent_id=j, epoch_id=4, pos0_enu_m=tuple(map(float, p - 1.0))))
    return t


def test_arrays_equal_the_row_by_row_form():
    rng = np.random.default_rng(11)
    for dim in (2, 3):
        for flying_only in (True, False):
            t = filled(dim, rng)
            got, want = t.arrays(1.5, flying_only), rowwise(t, 1.5, flying_only)  # expiry: idempotent
            assert len(got.ids) > 5
            for name in NeighbourArrays.__dataclass_fields__:
                x, y = getattr(got, name), getattr(want, name)
                assert x.shape == y.shape and x.dtype == y.dtype, name
                np.testing.assert_array_equal(x, y, err_msg=name)
            assert np.isnan(got.pos0_m).any() and (got.ref_vel_m_s != 0).any()


def test_empty_and_expired_tables_give_empty_arrays_of_the_right_shapes():
    t = filled(2, np.random.default_rng(3))
    for nb in (NeighbourTable(0, 2, 1.0).arrays(0.0), t.arrays(100.0)):  # nobody / all expired
        ref = rowwise(NeighbourTable(0, 2, 1.0), 0.0)
        for name in NeighbourArrays.__dataclass_fields__:
            assert getattr(nb, name).shape == getattr(ref, name).shape, name
        assert nb.ref_at(5.0).shape == (0, 2)


def test_reference_rate_and_speed_gate():
    t = NeighbourTable(0, 2, 5.0, max_ref_speed_m_s=10.0)
    t.update_state(AgentState(agent_id=1, seq=1, t_s=0.0, pos_enu_m=(0.0, 0.0, 5.0), ref_enu_m=(0.0, 0.0, 5.0)), 0.0)
    t.update_state(AgentState(agent_id=1, seq=2, t_s=0.1, pos_enu_m=(0.0, 0.0, 5.0), ref_enu_m=(0.3, 0.4, 5.0)), 0.1)
    np.testing.assert_allclose(t.entries[1].ref_vel_m_s, [3.0, 4.0], atol=1e-12)
    t.update_state(AgentState(agent_id=1, seq=3, t_s=0.2, pos_enu_m=(0.0, 0.0, 5.0), ref_enu_m=(1.4, 0.4, 5.0)), 0.2)
    assert t.entries[1].ref_vel_m_s is None  # 11 m/s: above the gate
