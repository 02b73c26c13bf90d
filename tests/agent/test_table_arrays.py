"""``NeighbourTable.arrays`` (columns built at once) against the row-by-row form it replaced,
and ``update_state``'s rate estimate: the same arrays on a table mixing every kind of entry."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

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
    vel = np.empty((k, 3))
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
        vel[r] = e.vel_m_s if e.vel_m_s is not None else np.nan
    return NeighbourArrays(ids, pos3[:, :m].copy(), pos3, ref, pos0, age, ref_t, ref_v, age.copy(), vel)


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


def test_the_p0_columns_follow_every_change_of_the_p0s_and_of_the_neighbours():
    """The p(0) column is kept between ticks: a p(0) learnt or changed, a new epoch, a neighbour
    gone or new, a neighbour landed (flying only), or the caller writing into the array it got:
    each tick still the row-by-row form's values."""
    rng = np.random.default_rng(29)
    t = filled(2, rng)
    now = [1.5]

    def same() -> None:
        got, want = t.arrays(now[0]), rowwise(t, now[0])
        np.testing.assert_array_equal(got.ids, want.ids)
        np.testing.assert_array_equal(got.pos0_m, want.pos0_m)
        got.pos0_m[:] = 1e9  # the caller's copy: the next tick does not see it

    same()
    same()
    known = [i for i in t.entries if i in t.pos0]
    t.update_initial(InitialPosition(agent_id=3, epoch_id=4, pos0_enu_m=(7.0, 8.0)))  # learnt
    same()
    t.update_initial(InitialPosition(agent_id=known[0], epoch_id=4, pos0_enu_m=(-7.0, 1.0)))  # changed
    same()
    t.remove(known[1])  # gone
    same()
    e = t.entries[known[2]]
    t.update_state(AgentState(agent_id=known[2], seq=e.seq + 1, t_s=e.t_s + 0.05, pos_enu_m=e.pos_m,
                              lifecycle=Lifecycle.LANDED), 1.0)  # no longer flying
    same()
    t.update_state(AgentState(agent_id=77, seq=1, t_s=51.0, pos_enu_m=(1.0, 2.0, 3.0),
                              lifecycle=Lifecycle.FLOCKING), 1.0)  # new, no p(0) yet
    same()
    t.set_epoch(5)  # every p(0) forgotten
    assert np.isnan(t.arrays(now[0]).pos0_m).all()
    same()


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


def _numpy_update(t: NeighbourTable, st: AgentState, now_s: float, entries: dict) -> None:
    """``update_state``'s numpy form before the rows became tuples of floats (the reference):
    the rate as numpy's elementwise (ref - old) / gap, the gate on its norm."""
    old = entries.get(st.agent_id)
    if old is not None and not (0 < ((st.seq - old["seq"]) & 0xFFFFFFFF) < 0x80000000):
        if now_s - old["received_s"] < t.timeout_s:
            return
        old = None
    ref = None if st.ref_enu_m is None else np.array(st.ref_enu_m[: t.dim], dtype=np.float64)
    rate = None
    if ref is not None and old is not None and old["ref"] is not None:
        gap = st.t_s - old["t_s"]
        if gap < 0.005:
            rate = old["rate"]
        elif gap <= 1.0:
            rate = (ref - old["ref"]) / gap
            speed = float(np.linalg.norm(rate))
            if not np.isfinite(speed) or speed > t.max_ref_speed_m_s:
                rate = None
    entries[st.agent_id] = {"seq": st.seq, "t_s": st.t_s, "received_s": now_s, "ref": ref, "rate": rate,
                            "pos": np.array(st.pos_enu_m[:3], dtype=np.float64)}


def test_rows_of_floats_hold_the_numpy_forms_values():
    """Entries keep tuples of floats (no numpy object per received state): the same positions,
    references and reference rates as the numpy form, on random streams with gaps, re-sends,
    out-of-order and too-fast samples, 2D and 3D."""
    rng = np.random.default_rng(23)
    for dim in (2, 3):
        t = NeighbourTable(0, dim, 0.5, max_ref_speed_m_s=10.0)
        want: dict = {}
        now = 0.0
        seqs = dict.fromkeys(range(1, 9), 0)
        here = {a: rng.uniform(-50, 50, 3) for a in seqs}
        rates = 0
        for _ in range(3000):
            aid = int(rng.integers(1, 9))
            seqs[aid] += int(rng.choice([1, 1, 1, 0, -1, 2]))
            now += float(rng.choice([0.0, 0.01, 0.05, 0.3]))
            here[aid] = here[aid] + rng.normal(0, 0.2 if rng.random() < 0.9 else 3.0, 3)  # now and then a jump
            p = tuple(float(x) for x in np.float32(here[aid]))
            ref = None if rng.random() < 0.1 else tuple(
                float(x) for x in np.float32(np.array(p[:dim]) + rng.normal(0, 0.01, dim)))
            st = AgentState(agent_id=aid, seq=seqs[aid] & 0xFFFFFFFF, t_s=now - float(rng.choice([0.0, 0.002, 0.05])),
                            pos_enu_m=p, lifecycle=Lifecycle.FLOCKING, ref_enu_m=ref)
            t.update_state(st, now)
            _numpy_update(t, st, now, want)
            e, w = t.entries[aid], want[aid]
            assert type(e.pos_m) is tuple and (e.ref_m is None or type(e.ref_m) is tuple)
            np.testing.assert_array_equal(e.pos_m, w["pos"])
            assert (e.ref_m is None) == (w["ref"] is None) and (e.ref_vel_m_s is None) == (w["rate"] is None)
            if e.ref_m is not None:
                np.testing.assert_array_equal(e.ref_m, w["ref"])
            if e.ref_vel_m_s is not None:
                np.testing.assert_array_equal(e.ref_vel_m_s, w["rate"])
                rates += 1
        assert rates > 300  # the rate path ran, not only its refusals


@settings(max_examples=300, deadline=None)
@given(dim=st.sampled_from([2, 3]), a=st.lists(st.floats(-1e5, 1e5), min_size=3, max_size=3),
       b=st.lists(st.floats(-1e5, 1e5), min_size=3, max_size=3), gap=st.floats(0.005, 1.0),
       limit=st.floats(0.0, 1e6))
def test_the_rate_spelled_out_is_the_loops_to_the_bit(dim, a, b, gap, limit):
    """The reference rate and its gate, written out for 2 and 3 dims: what the loop over the
    axes gave (``(ref - old) / gap`` axis by axis, the speed as the left-to-right sum of squares)."""
    t = NeighbourTable(0, dim, 5.0, max_ref_speed_m_s=limit)
    old, new = tuple(a[:dim]), tuple(b[:dim])
    t.update_state(AgentState(agent_id=1, seq=1, t_s=10.0, pos_enu_m=(0.0, 0.0, 0.0), ref_enu_m=old), 0.0)
    t.update_state(AgentState(agent_id=1, seq=2, t_s=10.0 + gap, pos_enu_m=(0.0, 0.0, 0.0), ref_enu_m=new), 0.1)
    gap_seen = (10.0 + gap) - 10.0
    rate = tuple([(x - y) / gap_seen for x, y in zip(new, old)])
    speed = math.sqrt(sum([r * r for r in rate]))
    want = rate if math.isfinite(speed) and speed <= limit and gap_seen >= 0.005 else None
    assert t.entries[1].ref_vel_m_s == want
