"""Orphans as obstacles (flockctl/agent/orphans.py) and the safety layer's keep-out, the pair
reference (flockctl/model/pairref.py), the swarm's fault file (flockctl/swarm_events.py)."""

import math

import numpy as np
import pytest

from flockctl.agent import safety
from flockctl.agent.config import SafetyParams
from flockctl.agent.orphans import OrphanParams, OrphanTracker, keep_out_radius_m
from flockctl.model import ModelParams, accel_agent
from flockctl.model.pairref import PairReference, join_transit
from flockctl.swarm_events import FaultFileError, parse_fault_plan
from flockctl.transport import AgentState, Lifecycle

P = SafetyParams()


def state(i, pos, lc, t_s, seq=1):
    return AgentState(agent_id=i, seq=seq, t_s=t_s, pos_enu_m=tuple(pos), lifecycle=lc)


def test_keep_out_radius_grows_with_age_at_the_drift_bound_and_is_capped():
    p = OrphanParams(margin_m=1.0, drift_m_s=0.1, max_radius_m=5.0)
    assert OrphanParams().max_radius_m == 3.0
    assert keep_out_radius_m(0.0, 1.2, p) == pytest.approx(2.2)
    assert keep_out_radius_m(10.0, 1.2, p) == pytest.approx(3.2)
    assert keep_out_radius_m(1e6, 1.2, p) == 5.0
    assert keep_out_radius_m(math.nan, 1.2, p) == 5.0  # an unknown age: the oldest
    assert keep_out_radius_m(-1.0, 1.2, p) == pytest.approx(2.2)


def test_member_that_vanishes_or_faults_is_an_obstacle_until_seen_landed_or_back():
    tr = OrphanTracker(0, OrphanParams(max_radius_m=5.0))
    wall = 1000.0
    tr.observe_state(state(1, (5, 0, 10), Lifecycle.FLOCKING, wall), 0.0, wall)
    tr.observe_state(state(2, (0, 5, 10), Lifecycle.FLOCKING, wall), 0.0, wall)
    tr.observe_state(state(3, (0, 0, 0), Lifecycle.IDLE, wall), 0.0, wall)  # on the ground
    assert len(tr.obstacles(0.1, 1.2)) == 0  # live members are neighbours, not obstacles
    ob = tr.obstacles(10.0, 1.2)  # 1 and 2 silent for 10 s (killed): obstacles, aged 10 s
    assert sorted(ob.ids.tolist()) == [1, 2]
    assert np.allclose(ob.radius_m, 1.2 + 1.0 + 0.1 * 10.0)
    # 2's autopilot link is lost: it keeps publishing FAULT with its last fix's time stamp
    tr.observe_state(state(2, (0, 5, 10), Lifecycle.FAULT, wall - 0.0, seq=2), 10.0, wall + 10.0)
    ob = tr.obstacles(10.0, 1.2)
    assert ob.age_s[ob.ids.tolist().index(2)] == pytest.approx(10.0)  # the position's age
    tr.observe_state(state(1, (5, 0, 10), Lifecycle.FLOCKING, wall + 11, seq=3), 11.0, wall + 11)
    tr.observe_state(state(2, (0, 5, 0.1), Lifecycle.LANDED, wall + 11, seq=3), 11.0, wall + 11)
    assert len(tr.obstacles(11.1, 1.2)) == 0  # 1 is back, 2 was seen landed


def test_stale_flying_member_is_an_obstacle():
    tr = OrphanTracker(0)
    tr.observe_state(state(1, (3, 0, 10), Lifecycle.FLOCKING, 100.0), 5.0, 100.0)
    assert len(tr.obstacles(5.9, 1.2)) == 0
    assert tr.obstacles(6.1, 1.2).ids.tolist() == [1]


def test_safety_layer_keeps_out_of_an_obstacle_not_of_the_law():
    own = np.array([0.0, 0.0, 10.0])
    cmd = np.array([1.0, 0.0, 0.0])  # towards the orphan at (2, 0)
    free = safety.check(cmd, own, cmd, np.empty((0, 3)), 0.05, P)
    assert free.vel_enu_m_s[0] == pytest.approx(1.0)
    v = safety.check(cmd, own, cmd, np.empty((0, 3)), 0.05, P,
                     obstacle_pos_enu_m=np.array([[2.0, 0.0, 10.0]]), obstacle_radius_m=np.array([2.5]))
    assert v.guard_active and v.vel_enu_m_s[0] < 1.0 - 1e-9 and "orphan" in v.reasons
    far = safety.check(cmd, own, cmd, np.empty((0, 3)), 0.05, P,
                       obstacle_pos_enu_m=np.array([[4.0, 0.0, 10.0]]), obstacle_radius_m=np.array([2.5]))
    assert not far.guard_active and far.vel_enu_m_s[0] == pytest.approx(1.0)
    inner = safety.check(cmd, own, cmd, np.empty((0, 3)), 0.05, P,
                         obstacle_pos_enu_m=np.array([[1.0, 0.0, 10.0]]), obstacle_radius_m=np.array([2.5]))
    assert inner.breach and "orphan keep-out breached" in inner.reasons
    assert math.isinf(inner.nearest_m)  # nearest counts neighbours only


def test_pair_reference_equals_global_while_no_pair_enters_and_takes_offsets_on_entry():
    params = ModelParams()
    rng = np.random.default_rng(1)
    own0 = np.zeros(2)
    nbr0 = rng.uniform(-3, 3, (4, 2))
    pr = PairReference(params.radius_m, gap_s=100.0)  # updates 2 s apart here, not per step
    ids = np.arange(1, 5)
    d0, age = pr.update(ids, own0, nbr0, 0.0)
    assert np.allclose(d0, nbr0 - own0) and np.all(age == 0.0)
    own, nbr = own0 + 0.3, nbr0 + rng.normal(0, 0.2, (4, 2))
    d0, age = pr.update(ids, own, nbr, 2.0)
    a_pair, _ = accel_agent(own, nbr, 2.0, params, nbr_d0_m=d0, nbr_t_s=age)
    a_glob, _ = accel_agent(own, nbr, 2.0, params, own_pos0_m=own0, nbr_pos0_m=nbr0)
    assert np.allclose(a_pair, a_glob)
    # a late joiner (id 9) comes into range at t = 30 s: its offset is the one it has then
    ids2 = np.append(ids, 9)
    nbr2 = np.vstack([nbr, [[6.0, 0.0]]])
    d0, age = pr.update(ids2, own, nbr2, 30.0)
    assert np.allclose(d0[:4], nbr0 - own0)  # the others keep theirs
    assert np.allclose(d0[-1], nbr2[-1] - own) and age[-1] == 0.0


def test_join_transit_flies_to_the_nearest_member_until_within_reach():
    v = join_transit(np.zeros(2), np.array([[30.0, 0.0], [0.0, -40.0]]), 7.5, 1.5)
    assert np.allclose(v, [1.5, 0.0])
    assert not join_transit(np.zeros(2), np.array([[5.0, 0.0]]), 7.5, 1.5).any()
    assert not join_transit(np.zeros(2), np.empty((0, 2)), 7.5, 1.5).any()


def test_fault_plan_splits_bridge_and_agent_events_and_names_bad_keys():
    plan = parse_fault_plan({
        "event": [{"t": 5.0, "vehicles": [1], "api_loss": 0.2},
                  {"t_flock": 30.0, "vehicles": [4], "api_cut": True}],
        "agent_event": [{"t_flock": 45.0, "agents": [4], "action": "restart"},
                        {"t_flock": 30.0, "agents": "all", "action": "mute"}],
    }, 7, "f.toml")
    assert plan.bridge == {"event": [{"t": 5.0, "vehicles": [1], "api_loss": 0.2}]}
    assert plan.vehicle_events[0].changes == {"api_cut": True}
    assert [e.action for e in plan.agent_events] == ["mute", "restart"]
    assert plan.agent_events[0].agents is None
    with pytest.raises(FaultFileError, match=r"f.toml: agent_event\[0\]: action must be one of"):
        parse_fault_plan({"agent_event": [{"t_flock": 1.0, "action": "explode"}]}, 3, "f.toml")
    with pytest.raises(FaultFileError, match=r"agents \[9\] out of range"):
        parse_fault_plan({"agent_event": [{"t_flock": 1.0, "agents": [9], "action": "kill"}]}, 3, "f")
    with pytest.raises(FaultFileError, match="t_flock"):
        parse_fault_plan({"agent_event": [{"agents": [1], "action": "kill"}]}, 3, "f")
    with pytest.raises(FaultFileError, match="unknown top-level"):
        parse_fault_plan({"agent_events": []}, 3, "f")


def test_example_fault_files_parse():
    from pathlib import Path

    from flockctl.swarm_events import load_fault_plan

    root = Path(__file__).resolve().parents[2] / "configs"
    swap = load_fault_plan(root / "faults_swap.toml", 7)
    assert [(e.action, e.agents) for e in swap.agent_events] == [("land", (2,)), ("join", (6,))]
    orphans = load_fault_plan(root / "faults_orphans.toml", 6)
    assert [e.changes for e in orphans.vehicle_events] == [{"api_cut": True}, {"api_cut": False}]
    with pytest.raises(FaultFileError, match="event"):
        parse_fault_plan({"event": [{"t_flock": 1.0, "vehicles": [0], "no_such_fault": 1}]}, 3, "f")


def _flock(tr, ids, t_mono, wall, lc=Lifecycle.FLOCKING, seq=1):
    for i in ids:
        tr.observe_state(state(i, (3.0 * i, 0, 10), lc, wall, seq=seq), t_mono, wall)


def test_flock_loss_half_silent_at_once_brakes_until_they_are_back():
    tr = OrphanTracker(0)  # a flock of 6: members 1..5
    _flock(tr, range(1, 6), 0.0, 1000.0)
    assert tr.flock_loss(0.5) is None
    # a partition: 3, 4, 5 fall silent together; 1 and 2 keep publishing
    for k in range(1, 40):
        _flock(tr, (1, 2), 0.1 * k, 1000.0 + 0.1 * k, seq=1 + k)
    loss = tr.flock_loss(3.9)
    assert loss is not None and loss.lost == (3, 4, 5) and loss.n_live == 2 and loss.since_s == 3.9
    # it lasts while they stay silent, long after the window, with the time it began
    _flock(tr, (1, 2), 30.0, 1030.0, seq=100)
    later = tr.flock_loss(30.0)
    assert later is not None and later.since_s == 3.9 and later.lost == (3, 4, 5)
    # healed: 4 and 5 back, only 3 still silent: 1 of 5 is not a flock loss
    _flock(tr, (4, 5), 30.1, 1030.1, seq=100)
    assert tr.flock_loss(30.1) is None
    assert tr.obstacles(30.1, 1.2).ids.tolist() == [3]  # 3 stays an obstacle at its last position


def test_flock_loss_not_for_one_member_nor_for_losses_spread_in_time():
    tr = OrphanTracker(0)
    _flock(tr, range(1, 6), 0.0, 1000.0)
    # 5 dies at 0 s (silent from 1 s): one of five
    for k in range(1, 60):
        _flock(tr, (1, 2, 3, 4), 0.1 * k, 1000.0 + 0.1 * k, seq=1 + k)
        assert tr.flock_loss(0.1 * k) is None
    # 4 and 3 die at 6 s: with 5 long gone, 2 of 4 fell silent at once: a loss (2 >= 0.5 x 4)
    for k in range(60, 100):
        _flock(tr, (1, 2), 0.1 * k, 1000.0 + 0.1 * k, seq=1 + k)
    loss = tr.flock_loss(9.9)
    assert loss is not None and loss.lost == (3, 4) and loss.n_live == 2  # 5 counts in neither
    # a member seen landed leaves it
    tr.observe_state(state(4, (0, 0, 0.1), Lifecycle.LANDED, 1010.0, seq=200), 10.0, 1010.0)
    _flock(tr, (1, 2), 10.0, 1010.0, seq=200)
    assert tr.flock_loss(10.0) is None


def test_flock_loss_off_and_on_the_ground_members_do_not_count():
    tr = OrphanTracker(0, OrphanParams(loss_fraction=0.0))
    _flock(tr, (1, 2, 3), 0.0, 1000.0)
    assert tr.flock_loss(3.0) is None  # all silent, but the rule is off
    tr = OrphanTracker(0)
    _flock(tr, (1, 2), 0.0, 1000.0, lc=Lifecycle.IDLE)  # reserves on the ground
    for i in (1, 2):
        tr.observe_state(state(i, (3.0 * i, 0, 0.0), Lifecycle.IDLE, 1000.0), 0.0, 1000.0)
    _flock(tr, (3, 4), 0.0, 1000.0)
    assert tr.flock_loss(3.0) is not None  # 3 and 4 (flying) silent: 2 of 2
    assert tr.flock_loss(3.0).lost == (3, 4)


@pytest.mark.parametrize("n, a", [(n, a) for n in range(3, 13) for a in range(1, n)])
def test_flock_loss_in_any_two_way_split_one_side_brakes(n, a):
    """The module's argument, checked: split n members (ids 0..n-1) into a side of a and one of
    n - a; at least one side brakes, and a lone member always does."""
    brakes = []
    for side, other in ((range(a), range(a, n)), (range(a, n), range(a))):
        me = side[0]
        tr = OrphanTracker(me)
        _flock(tr, [i for i in range(n) if i != me], 0.0, 1000.0)
        _flock(tr, [i for i in side if i != me], 2.0, 1002.0, seq=2)  # the other side silent
        brakes.append(tr.flock_loss(2.0) is not None)
        if len(side) == 1 and n - 1 >= 2:
            assert brakes[-1]
    assert any(brakes), (n, a)


def _obstacles_reference(tr: OrphanTracker, now_s: float, guard_m: float):
    """``obstacles`` as it was written before its loop tested the flying lifecycles first."""
    from flockctl.agent.table import FLYING

    p = tr.params
    out = []
    for i, last in tr.last.items():
        if tr.on_ground(last):
            continue
        age = max(now_s - last.seen_s, 0.0)
        if last.lifecycle in FLYING and age <= p.stale_s:
            continue
        out.append((i, last.pos_m, keep_out_radius_m(age, guard_m, p), age))
    return out


def test_obstacles_and_flock_loss_equal_their_plain_forms_on_random_members():
    """The per-tick loops over every member skip a live flying one first (FLYING and GROUNDED
    are disjoint, so it is never on the ground): the same obstacles as the plain form, in the
    same order, for every lifecycle, height, age (NaN included) and time."""
    from flockctl.agent.orphans import GROUNDED
    from flockctl.agent.table import FLYING

    assert not set(FLYING) & set(GROUNDED)
    rng = np.random.default_rng(41)
    lcs = list(Lifecycle)
    for _ in range(200):
        tr = OrphanTracker(0, OrphanParams(loss_fraction=0.5))
        for i in range(1, int(rng.integers(2, 30))):
            z = float(rng.choice([0.0, 0.2, 5.0]))
            t_s = float(rng.choice([100.0, 99.0, 90.0, math.nan]))
            tr.observe_state(state(i, (float(rng.uniform(-9, 9)), 1.0, z), lcs[int(rng.integers(len(lcs)))], t_s),
                             now_s=float(rng.uniform(0, 5)), now_wall_s=100.0)
        now = float(rng.uniform(0, 12))
        obs = tr.obstacles(now, 1.5)
        want = _obstacles_reference(tr, now, 1.5)
        assert obs.ids.tolist() == [w[0] for w in want]
        np.testing.assert_array_equal(obs.pos_m, np.asarray([w[1] for w in want]).reshape(-1, 3))
        np.testing.assert_array_equal(obs.radius_m, [w[2] for w in want])
        live = sum(1 for la in tr.last.values() if la.lifecycle in FLYING and not tr.on_ground(la)
                   and now - la.seen_s <= tr.params.stale_s)
        loss = tr.flock_loss(now)
        assert loss is None or loss.n_live == live
