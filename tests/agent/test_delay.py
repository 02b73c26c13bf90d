"""Separation on aged positions (docs/agent.md, "Separation on aged positions"): the guard, the
breach rule and the orphans' keep-out account for how old each position is.

Pure tests of ``safety.check`` fed by a real ``NeighbourTable`` (two vehicles closing head-on,
late states, a burst), hypothesis properties (finite, bounded, monotone in the age), and the
closed loop of real agents on a simulated clock (tests/agent/delay_harness.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from delay_harness import DelayModel, run
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from flockctl.agent import safety
from flockctl.agent.config import SafetyParams
from flockctl.agent.orphans import OrphanParams, OrphanTracker, keep_out_radius_m
from flockctl.agent.table import LAW_MAX_AGE_S, NeighbourTable
from flockctl.transport import AgentState, Lifecycle

P = SafetyParams()
T_WALL = 1_766_400_000.0


def _state(i: int, seq: int, t_s: float, pos) -> AgentState:
    return AgentState(agent_id=i, seq=seq, t_s=t_s, pos_enu_m=tuple(map(float, pos)),
                      lifecycle=Lifecycle.FLOCKING, ref_enu_m=tuple(map(float, pos[:2])))


def closing_pair(age_s: float, *, aged: bool = True, gap_m: float = 6.0, speed_m_s: float = 1.0,
                 burst: tuple[float, float] | None = None, lag_s: float = 0.4,
                 duration_s: float = 8.0, bias_m_s: float = 0.0,
                 hold_gain_s: float | None = None) -> float:
    """Two vehicles on the x axis, ``gap_m`` apart, each commanded ``speed_m_s`` straight at the
    other; each hears the other's states ``age_s`` late (or, in ``burst`` (start, end), not
    before its end); 20 Hz ticks, a first-order lag vehicle. The smallest true distance (m).
    ``aged=False``: the guard as before (positions taken as current). ``bias_m_s``: each
    vehicle's velocity estimate is biased, so it flies its setpoint plus ``bias_m_s`` towards the
    other (PX4's drift on a biased estimate); ``hold_gain_s``: the guard's stop holds its stop
    point as the runner does (``None``: the stop is a zero velocity)."""
    dt, tick = 0.01, 5
    pos = np.array([[-gap_m / 2, 0.0, 10.0], [gap_m / 2, 0.0, 10.0]])
    vel = np.zeros((2, 3))
    law = np.array([[speed_m_s, 0.0, 0.0], [-speed_m_s, 0.0, 0.0]])
    prev = [np.zeros(3), np.zeros(3)]
    sp = [np.zeros(3), np.zeros(3)]
    tables = [NeighbourTable(1, 2, 1.5), NeighbourTable(2, 2, 1.5)]
    queue: list[tuple[float, int, AgentState]] = []  # (deliver at, to, state)
    seq = 0
    closest = math.inf
    stop: list = [None, None]
    drift = np.array([[bias_m_s, 0.0, 0.0], [-bias_m_s, 0.0, 0.0]])
    for step in range(int(duration_s / dt)):
        t = step * dt
        mono, wall = 50.0 + t, T_WALL + t
        for q in [q for q in queue if q[0] <= t + 1e-9]:
            tables[q[1]].update_state(q[2], mono)
        queue = [q for q in queue if q[0] > t + 1e-9]
        if step % tick == 0:
            seq += 1
            for k in (0, 1):
                at = t + age_s
                if burst is not None and burst[0] <= t < burst[1]:
                    at = max(at, burst[1])
                queue.append((at, 1 - k, _state(k + 1, seq, wall, pos[k])))
            for k in (0, 1):
                nb = tables[k].arrays(mono, now_wall_s=wall)
                kw = {"nbr_age_s": nb.pos_age_s, "nbr_vel_enu_m_s": nb.vel_m_s} if aged else {}
                if hold_gain_s is not None:
                    kw.update(hold_enu_m=stop[k], hold_gain_s=hold_gain_s)
                v = safety.check(law[k], pos[k], prev[k], nb.pos3_m, tick * dt, P, **kw)
                if not v.stopped:
                    stop[k] = None
                elif stop[k] is None:
                    stop[k] = pos[k].copy()
                assert v.action is safety.Action.CONTINUE
                assert np.isfinite(v.vel_enu_m_s).all()
                sp[k] = prev[k] = v.vel_enu_m_s
        vel += (np.array(sp) - vel) * (dt / lag_s)
        pos += (vel + drift) * dt
        closest = min(closest, float(np.linalg.norm(pos[0, :2] - pos[1, :2])))
    return closest


def test_the_stopping_room_acts_earlier_only_when_moving_towards_the_neighbour():
    own, nb = np.array([0.0, 0.0, 10.0]), np.array([[1.6, 0.0, 10.0]])
    z = np.zeros(1)
    toward = safety.check(np.array([1.0, 0, 0]), own, np.array([1.0, 0, 0]), nb, 0.05, P, nbr_age_s=z)
    assert toward.guard_active and toward.vel_enu_m_s[0] < 1.0
    away = safety.check(np.array([-1.0, 0, 0]), own, np.array([-1.0, 0, 0]), nb, 0.05, P, nbr_age_s=z)
    assert not away.guard_active
    assert not safety.check(np.array([1.0, 0, 0]), own, np.array([1.0, 0, 0]), nb, 0.05, P).guard_active


@pytest.mark.parametrize("age_s", [0.0, 0.3, 0.6, 1.0, 1.2, 1.4])
def test_two_vehicles_closing_at_1_m_s_each_keep_0_5_m_whatever_the_age(age_s):
    assert closing_pair(age_s) >= 0.5


def test_the_guard_that_trusts_old_positions_lets_them_collide():
    """The scenario is a real one: with positions taken as current (the guard before), the pair
    comes far closer than 0.5 m at 1.0-1.4 s of delay."""
    for age_s in (1.0, 1.4):
        assert closing_pair(age_s, aged=False) < 0.3


def test_a_burst_withheld_1_5_s_then_delivered_at_once_keeps_0_5_m():
    for start in (0.5, 1.0, 1.5, 2.0, 2.5):
        assert closing_pair(0.05, burst=(start, start + 1.5), gap_m=5.0) >= 0.5, start
    assert min(closing_pair(0.05, burst=(s, s + 1.5), gap_m=5.0, aged=False)
               for s in (0.5, 1.0, 1.5, 2.0, 2.5)) < 0.5


def _stopped_drift(hold_gain_s: float | None, *, bias=(0.0, 0.25), age_s: float = 1.4,
                   duration_s: float = 20.0) -> np.ndarray:
    """One vehicle 1.5 m from a hovering neighbour heard ``age_s`` late (the guard unsure of the
    separation: it stops), flying its setpoint plus the drift of a biased velocity estimate
    (``bias`` m/s); the runner's stop point kept as ``AgentRunner`` keeps it. Its positions (T, 3)."""
    dt, tick, lag = 0.01, 5, 0.4
    pos, vel, prev = np.array([0.0, 0.0, 10.0]), np.zeros(3), np.zeros(3)
    nb, stop, path = np.array([[1.5, 0.0, 10.0]]), None, []
    for step in range(int(duration_s / dt)):
        if step % tick == 0:
            kw = {} if hold_gain_s is None else {"hold_enu_m": stop, "hold_gain_s": hold_gain_s}
            v = safety.check(np.zeros(3), pos, prev, nb, tick * dt, P, nbr_age_s=np.array([age_s]),
                             nbr_vel_enu_m_s=np.zeros((1, 3)), **kw)
            assert v.action is safety.Action.CONTINUE and np.isfinite(v.vel_enu_m_s).all()
            if not v.stopped:
                stop = None
            elif stop is None:
                stop = pos.copy()
            prev = v.vel_enu_m_s
        vel += (prev - vel) * (dt / lag)
        pos = pos + (vel + np.r_[bias, 0.0]) * dt
        path.append(pos.copy())
    return np.array(path)


def test_a_stopped_vehicle_holds_its_stop_point_against_a_biased_velocity_estimate():
    """The guard's stop is not a zero velocity: PX4 holds zero on its velocity estimate, and a
    biased estimate drifts the vehicle sideways into others (the N = 50 / 1.4 s finding of
    docs/reliability.md). Held on its own fix the drift stays bounded, about bias / gain."""
    free = _stopped_drift(None)
    held = _stopped_drift(0.8)
    assert abs(free[-1, 1]) > 4.0  # 0.25 m/s for 20 s, with nothing to bring it back
    # held: a fifth of that sideways (the hold never pulls back towards the neighbour it is
    # unsure of, so part of the way back is refused and it edges away from that neighbour)
    assert np.abs(held[:, 1]).max() < 0.8
    assert np.linalg.norm(held[:, :2] - (1.5, 0.0), axis=1).min() > 1.45
    still = _stopped_drift(0.8, bias=(0.0, 0.0))
    assert np.abs(still[:, :2]).max() < 1e-9  # no drift: no motion


def test_the_stop_never_holds_towards_a_close_neighbour():
    """A stop point on the neighbour's side (we were pushed away from it since): the hold's
    component towards the close row is removed; away from it, it applies."""
    own, nb = np.array([0.0, 0.0, 10.0]), np.array([[1.0, 0.0, 10.0]])
    kw = dict(nbr_age_s=np.array([1.4]), nbr_vel_enu_m_s=np.zeros((1, 3)), hold_gain_s=0.8)
    toward = safety.check(np.zeros(3), own, np.zeros(3), nb, 0.05, P, hold_enu_m=np.array([0.5, 0.3, 10.0]), **kw)
    assert toward.stopped and toward.vel_enu_m_s[0] <= 1e-12 and toward.vel_enu_m_s[1] > 0
    away = safety.check(np.zeros(3), own, np.zeros(3), nb, 0.05, P, hold_enu_m=np.array([-0.5, 0.0, 10.0]), **kw)
    assert away.stopped and away.vel_enu_m_s[0] < 0
    assert math.hypot(*away.vel_enu_m_s[:2]) <= P.max_speed_m_s
    # without a hold point (the stop's first tick): as without the hold
    plain = safety.check(np.zeros(3), own, np.zeros(3), nb, 0.05, P, nbr_age_s=np.array([1.4]),
                         nbr_vel_enu_m_s=np.zeros((1, 3)))
    assert safety.check(np.zeros(3), own, np.zeros(3), nb, 0.05, P, **kw).vel_enu_m_s.tobytes() == \
        plain.vel_enu_m_s.tobytes()
    far = safety.check(np.zeros(3), own, np.zeros(3), nb + 10, 0.05, P, hold_enu_m=np.array([-0.5, 0, 10.0]), **kw)
    assert not far.stopped and not far.vel_enu_m_s[:2].any()


@pytest.mark.parametrize("age_s", [0.0, 0.6, 1.0, 1.4])
def test_two_drifting_vehicles_closing_keep_0_5_m_with_the_stop_held(age_s):
    """Both vehicles' estimates biased 0.25 m/s towards the other (their drift closes the gap),
    for 20 s: the pair keeps 0.5 m at every age."""
    assert closing_pair(age_s, bias_m_s=0.25, duration_s=20.0, hold_gain_s=0.8) >= 0.5


def test_fresh_positions_leave_the_guard_unchanged():
    """Ages of 0 and a vehicle not moving towards anyone: the guard's decisions as before, its
    verdict bit for bit when no neighbour is close; a close one: the setpoint never towards it."""
    rng = np.random.default_rng(5)
    n_close = 0
    for _ in range(300):
        cmd, own, prev = rng.normal(0, 1.5, 3), np.r_[rng.normal(0, 2, 2), 10.0], np.r_[0.0, 0.0, rng.normal()]
        nbrs = np.column_stack([rng.normal(0, 2, (4, 2)), np.full(4, 10.0)])
        a = safety.check(cmd, own, prev, nbrs, 0.05, P)
        b = safety.check(cmd, own, prev, nbrs, 0.05, P, nbr_age_s=np.zeros(4),
                         nbr_vel_enu_m_s=rng.normal(0, 1, (4, 3)))
        assert (a.guard_active, a.breach, a.reasons, a.action) == (b.guard_active, b.breach, b.reasons, b.action)
        if not a.guard_active:
            assert a.vel_enu_m_s.tobytes() == b.vel_enu_m_s.tobytes()
            continue
        n_close += 1
        away = own[:2] - nbrs[:, :2]
        close = np.linalg.norm(away, axis=1) < P.guard_distance_m
        assert (away[close] @ b.vel_enu_m_s[:2] >= -1e-9).all()
    assert n_close > 20


anyfloat = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=300, deadline=None)
@given(arrays(np.float64, 3, elements=st.floats(-50, 50)), arrays(np.float64, (4, 3), elements=anyfloat),
       arrays(np.float64, 4, elements=anyfloat), arrays(np.float64, (4, 3), elements=anyfloat),
       arrays(np.float64, 3, elements=anyfloat), st.floats(0, 1.0))
def test_aged_verdict_always_finite_and_bounded(cmd, nbrs, ages, vel, prev, fix_age):
    v = safety.check(cmd, np.array([0.0, 0.0, 10.0]), prev, nbrs, 0.05, P, fix_age_s=fix_age,
                     nbr_age_s=ages, nbr_vel_enu_m_s=vel)
    assert np.isfinite(v.vel_enu_m_s).all()
    assert math.hypot(*v.vel_enu_m_s[:2]) <= P.max_speed_m_s + 1e-9
    assert abs(v.vel_enu_m_s[2]) <= P.max_vertical_speed_m_s + 1e-9


def test_ages_or_velocities_that_do_not_match_the_rows_count_as_the_oldest():
    own, nb = np.array([0.0, 0.0, 10.0]), np.array([[2.0, 0.0, 10.0], [-9.0, 0.0, 10.0]])
    cmd = np.array([1.0, 0.0, 0.0])
    oldest = safety.check(cmd, own, cmd, nb, 0.05, P, nbr_age_s=np.full(2, np.nan))
    for ages, vel in ((np.zeros(3), None), (np.zeros(1), np.zeros((5, 3))), (np.full(2, np.nan), np.zeros(7))):
        v = safety.check(cmd, own, cmd, nb, 0.05, P, nbr_age_s=ages, nbr_vel_enu_m_s=vel)
        assert v.vel_enu_m_s.tobytes() == oldest.vel_enu_m_s.tobytes() and v.guard_active


@given(st.floats(-10, 10), st.floats(-10, 10), st.floats(0, 5), st.floats(0, 5),
       st.one_of(st.just(math.nan), st.floats(-5, 5)), st.floats(-5, 5))
def test_an_older_position_never_gives_a_smaller_keep_out(dx, dy, a1, a2, vx, vy):
    lo, hi = sorted((a1, a2))
    for prop in (False, True):
        assert safety.keep_out_growth_m(hi, P, propagated=prop) >= safety.keep_out_growth_m(lo, P, propagated=prop)
    assert safety.keep_out_growth_m(math.nan, P) == safety.keep_out_growth_m(P.max_position_age_s, P)
    # velocity unknown: the lower bound of the distance never grows with the age
    assert safety.aged_distance_m(dx, dy, hi, math.nan, math.nan, P)[0] <= \
        safety.aged_distance_m(dx, dy, lo, math.nan, math.nan, P)[0]
    # whatever the velocity: never above the measured distance less the speed bound's disc ...
    low, est, ux, uy = safety.aged_distance_m(dx, dy, hi, vx, vy, P)
    assert low <= est + 1e-12 and math.isfinite(low) and math.isfinite(est)
    assert math.hypot(ux, uy) == pytest.approx(1.0) or math.hypot(dx, dy) < 1e-3 or est < 1e-5
    # ... and with the velocity known the bound is at least the speed bound's
    assert low >= math.hypot(dx, dy) - safety.keep_out_growth_m(hi, P) - 1e-9


@given(st.floats(0, 20), st.floats(0, 20), st.floats(0, 5), st.floats(0, 5))
def test_orphan_keep_out_is_monotone_in_age_and_speed(a1, a2, s1, s2):
    p = OrphanParams()
    (alo, ahi), (slo, shi) = sorted((a1, a2)), sorted((s1, s2))
    assert keep_out_radius_m(ahi, 1.2, p, shi) >= keep_out_radius_m(alo, 1.2, p, slo)
    assert keep_out_radius_m(ahi, 1.2, p, shi) <= p.max_radius_m


def test_orphan_keep_out_grows_with_the_members_last_speed():
    tr = OrphanTracker(0)
    for k in range(11):  # flying east at 1 m/s, 20 Hz, then silent
        t = 0.05 * k
        tr.observe_state(_state(3, k + 1, T_WALL + t, (t, 0.0, 10.0)), t, T_WALL + t)
    ob = tr.obstacles(0.5 + 1.2, 1.2)  # 1.2 s later: stale, an orphan
    assert list(ob.ids) == [3]
    assert ob.radius_m[0] == pytest.approx(min(1.2 + 1.0 + 1.0 * 1.2, 3.0), abs=0.02)
    still = OrphanTracker(0)
    for k in range(11):
        t = 0.05 * k
        still.observe_state(_state(3, k + 1, T_WALL + t, (0.0, 0.0, 10.0)), t, T_WALL + t)
    assert still.obstacles(1.7, 1.2).radius_m[0] == pytest.approx(1.2 + 1.0 + 0.1 * 1.2)


def test_position_age_is_bounded_by_the_receipt_time_whatever_the_senders_clock():
    t = NeighbourTable(0, 2, 1.5)
    # sender 1's clock 2 s ahead of ours: its stamp says "from the future"; the age is the
    # time since we received it. Sender 2's clock 0.3 s behind: its stamps look 0.3 s old.
    t.update_state(_state(1, 1, T_WALL + 2.0, (1, 0, 10)), 10.0)
    t.update_state(_state(2, 1, T_WALL - 0.3, (2, 0, 10)), 10.0)
    nb = t.arrays(10.4, now_wall_s=T_WALL + 0.4)
    ages = dict(zip(nb.ids.tolist(), nb.pos_age_s.tolist()))
    assert ages[1] == pytest.approx(0.4) and ages[2] == pytest.approx(0.7)
    assert t.arrays(10.4).pos_age_s.tolist() == pytest.approx([0.4, 0.4])  # no swarm clock: receipt


def test_velocity_is_estimated_from_the_neighbours_own_positions():
    t = NeighbourTable(0, 2, 1.5)
    for k in range(10):  # 20 Hz, north at 0.8 m/s
        t.update_state(_state(4, k + 1, T_WALL + 0.05 * k, (0.0, 0.8 * 0.05 * k, 10.0)), 0.05 * k)
    v = t.arrays(0.5, now_wall_s=T_WALL + 0.5).vel_m_s[0]
    assert v == pytest.approx([0.0, 0.8, 0.0])
    t.update_state(_state(5, 1, T_WALL, (3, 3, 10)), 0.5)  # one sample: unknown
    assert np.isnan(t.arrays(0.5).vel_m_s[1]).all()


def test_the_law_drops_neighbours_too_old_to_use_and_the_guard_keeps_them():
    t = NeighbourTable(0, 2, 1.5)
    t.update_state(_state(1, 1, T_WALL, (1, 0, 10)), 10.0)
    t.update_state(_state(2, 1, T_WALL + 0.9, (2, 0, 10)), 10.9)
    nb = t.arrays(11.0, now_wall_s=T_WALL + 1.0)
    assert nb.ids.tolist() == [1, 2]
    law = nb.usable()
    assert law.ids.tolist() == [2] and law.pos_age_s.tolist() == pytest.approx([0.1])
    assert nb.pos_age_s[0] > LAW_MAX_AGE_S
    fresh = t.arrays(10.95, now_wall_s=T_WALL + 0.95)
    fresh2 = NeighbourTable(0, 2, 1.5)
    fresh2.update_state(_state(1, 1, T_WALL, (1, 0, 10)), 10.0)
    all_fresh = fresh2.arrays(10.1, now_wall_s=T_WALL + 0.1)
    assert all_fresh.usable() is all_fresh and len(fresh.usable().ids) == 1


# -- the closed loop: real agents, simulated clock, late states (tests/agent/delay_harness.py)

@pytest.mark.parametrize(("delay", "migrate"), [
    ({"delay_s": 0.3, "jitter_s": 0.1}, (0.0, 0.0)),
    ({"delay_s": 0.6, "jitter_s": 0.1}, (0.0, 0.0)),
    ({"delay_s": 0.1, "jitter_s": 0.2, "burst_every_s": 4.0}, (0.0, 0.0)),
    ({"delay_s": 0.6, "jitter_s": 0.1}, (1.0, 0.0)),
    ({"delay_s": 0.1, "jitter_s": 0.2, "burst_every_s": 4.0}, (1.0, 0.0)),
])
def test_closed_loop_a_disturbed_flock_on_late_states_keeps_0_5_m(delay, migrate):
    """10 agents, each starting on another's place (their paths cross at up to 1 m/s, the law's
    bound here), every state late: no pair under 0.5 m. (The guard that trusted old positions
    let pairs come to 0.13 m at 0.3 s and 0.02 m at 0.6 s, still, in this scenario.)"""
    r = run(10, 12.0, DelayModel(**delay), migrate_m_s=migrate, seed=3, swap=True, law_speed_m_s=1.0)
    assert r.pairs_under_0_5 == 0 and r.min_sep_m >= 0.5, r
    assert math.isfinite(r.dispersion_m_s)
