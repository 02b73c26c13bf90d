"""The agent's pure pieces: safety layer, neighbour table, law adapters, configuration."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from flockctl.agent import safety
from flockctl.agent.config import AgentConfig, AgentParams, SafetyParams, load_agent_config
from flockctl.agent.law import FieldLaw, PaperLaw, substeps
from flockctl.agent.table import NeighbourTable
from flockctl.errors import ConfigError
from flockctl.model import ModelParams, accel_agent
from flockctl.transport import AgentState, InitialPosition, Lifecycle

P = SafetyParams()
finite = st.floats(-1e6, 1e6)
anyfloat = st.floats(allow_nan=True, allow_infinity=True)


def check(cmd, own=(0, 0, 10), prev=(0, 0, 0), nbrs=np.empty((0, 3)), dt=0.05, **kw):
    return safety.check(np.asarray(cmd, float), np.asarray(own, float), np.asarray(prev, float),
                        np.asarray(nbrs, float), dt, P, **kw)


@given(arrays(np.float64, 3, elements=anyfloat), arrays(np.float64, 3, elements=anyfloat),
       arrays(np.float64, 3, elements=anyfloat), arrays(np.float64, (4, 3), elements=anyfloat))
def test_verdict_always_finite_and_bounded(cmd, own, prev, nbrs):
    v = safety.check(cmd, own, prev, nbrs, 0.05, P)
    assert np.isfinite(v.vel_enu_m_s).all()
    assert math.hypot(*v.vel_enu_m_s[:2]) <= P.max_speed_m_s + 1e-9
    assert abs(v.vel_enu_m_s[2]) <= P.max_vertical_speed_m_s + 1e-9
    if v.action is not safety.Action.CONTINUE:
        assert np.all(v.vel_enu_m_s == 0)


def test_nan_command_or_position_holds():
    assert check([np.nan, 0, 0]).action is safety.Action.HOLD
    assert check([1, 0, 0], own=(np.nan, 0, 10)).action is safety.Action.HOLD


def test_stale_fix_brakes_then_holds():
    v = check([1, 0, 0], fix_age_s=1.5, fix_timeout_s=1.0, fix_lost_hold_s=3.0)
    assert v.action is safety.Action.BRAKE and "stale" in v.reasons[0]
    assert np.all(v.vel_enu_m_s == 0)
    v = check([1, 0, 0], fix_age_s=5.0, fix_timeout_s=1.0, fix_lost_hold_s=3.0)
    assert v.action is safety.Action.HOLD and "lost" in v.reasons[0]


def test_speed_and_accel_bounds():
    v = check([100, 0, 50], prev=(0, 0, 0), dt=0.05)
    # accel bound: |dv| <= 2.5 m/s^2 * 0.05 s
    assert np.linalg.norm(v.vel_enu_m_s) == pytest.approx(P.max_accel_m_s2 * 0.05)
    v = check([100, 0, 50], prev=(3, 0, 1), dt=0.05)
    assert math.hypot(*v.vel_enu_m_s[:2]) <= 3.0 + 1e-9


def test_hard_geofence_action_and_soft_braking():
    v = check([1, 0, 0], own=(P.geofence_radius_m + 1, 0, 10))
    assert v.action is safety.Action(P.geofence_action)
    edge = P.geofence_radius_m - 0.1 * P.geofence_margin_m
    v = check([2, 0, 0], own=(edge, 0, 10), prev=(2, 0, 0), dt=1.0)
    assert v.action is safety.Action.CONTINUE and v.vel_enu_m_s[0] < 0.5  # outward braked
    v = check([-2, 0, 0], own=(edge, 0, 10), prev=(-2, 0, 0), dt=1.0)
    assert v.vel_enu_m_s[0] == pytest.approx(-2)  # inward untouched


def test_separation_guard_and_breach():
    # neighbour 0.9 m east, command toward it: approaching component removed, pushed away
    v = check([1.0, 0.5, 0], prev=(1.0, 0.5, 0), nbrs=[[0.9, 0, 10]], dt=1.0)
    assert v.guard_active and not v.breach
    assert v.vel_enu_m_s[0] < 0 and v.vel_enu_m_s[1] == pytest.approx(0.5, abs=0.2)
    # breach: the law's command dropped, only repulsion
    v = check([1.0, 0.5, 0], prev=(0, 0, 0), nbrs=[[0.3, 0, 10]], dt=1.0)
    assert v.breach and v.vel_enu_m_s[0] < 0 and abs(v.vel_enu_m_s[1]) < 1e-9
    # far neighbour: untouched
    v = check([1.0, 0.0, 0], prev=(1.0, 0, 0), nbrs=[[5, 0, 10]])
    assert not v.guard_active and v.vel_enu_m_s[0] == pytest.approx(1.0)


def _state(i, seq, pos, lc=Lifecycle.FLOCKING, ref=None):
    return AgentState(agent_id=i, seq=seq, t_s=0.0, pos_enu_m=pos, lifecycle=lc, ref_enu_m=ref)


def test_table_expiry_order_and_lifecycle():
    t = NeighbourTable(own_id=0, dim=2, timeout_s=1.0)
    assert not t.update_state(_state(0, 1, (0.0, 0.0, 10.0)), 0.0)  # own state ignored
    assert t.update_state(_state(1, 5, (1.0, 2.0, 10.0), ref=(1.5, 2.5, 10.0)), 0.0)
    assert not t.update_state(_state(1, 4, (9.0, 9.0, 10.0)), 0.1)  # older sequence
    assert t.update_state(_state(2, 1, (3.0, 0.0, 10.0), lc=Lifecycle.LANDED), 0.1)
    t.update_initial(InitialPosition(agent_id=1, epoch_id=1, pos0_enu_m=(0.5, 0.5)))
    a = t.arrays(0.5)
    assert list(a.ids) == [1]  # landed agent 2 not part of the flock
    np.testing.assert_allclose(a.pos_m, [[1.0, 2.0]])
    np.testing.assert_allclose(a.ref_m, [[1.5, 2.5]])
    np.testing.assert_allclose(a.pos0_m, [[0.5, 0.5]])
    assert len(t.arrays(2.0).ids) == 0 and t.stale_dropped == 2
    # a restarted sender (sequence restarts) is accepted once the old entry is stale
    t.update_state(_state(1, 100, (1.0, 1.0, 10.0)), 3.0)
    assert t.update_state(_state(1, 1, (2.0, 2.0, 10.0)), 4.5)
    # sequence wrap-around
    t.update_state(_state(3, 0xFFFFFFFF, (0.0, 0.0, 10.0)), 5.0)
    assert t.update_state(_state(3, 2, (0.0, 1.0, 10.0)), 5.0)


def test_paper_law_adapter_equals_kernel():
    p = ModelParams()
    law = PaperLaw(p)
    own = np.array([0.0, 0.0])
    t = NeighbourTable(0, 2, 5.0)
    t.update_state(_state(1, 1, (3.0, 0.0, 10.0)), 0.0)
    t.update_initial(InitialPosition(agent_id=1, epoch_id=1, pos0_enu_m=(2.0, 1.0)))
    nb = t.arrays(0.0)
    law.reset(own, t_s=20.0)
    assert law.step(own, np.zeros(2), nb, 20.005, 0.01).n_neighbors == 0  # no whole step yet
    out = law.step(own, np.zeros(2), nb, 20.01, 0.01)  # one model step, taken at t = 20.0
    a, c = accel_agent(own, nb.pos_m, 20.0, p, own_pos0_m=np.zeros(2), nbr_pos0_m=nb.pos0_m)
    np.testing.assert_allclose(out.accel_m_s2, a)
    assert out.n_neighbors == c == 1
    np.testing.assert_allclose(law.vel, a * p.dt_s, rtol=1e-5)  # tanh constraint: ~1 - x^2/3
    # a late tick catches up in whole steps at the model step
    assert len(law.clock.steps_to(20.0555)) == 4
    assert substeps(0.05, 0.01) == 5 and substeps(0.001, 0.01) == 1


def test_field_law_adapter_bounded_with_garbage_table():
    law = FieldLaw(ModelParams(), AgentConfig().field_)
    t = NeighbourTable(0, 2, 5.0)
    t.update_state(_state(1, 1, (0.0, 0.0, 10.0)), 0.0)  # coincident with us
    out = law.step(np.array([0.0, 0.0]), np.zeros(2), t.arrays(0.0), 0.0, 0.05)
    assert np.isfinite(out.vel_cmd_m_s).all() and out.ref_pos_m is not None


def test_agent_config_defaults_and_errors(tmp_path):
    cfg = load_agent_config(None)
    assert cfg.agent.law == "field" and cfg.model_params.model == "position"
    assert cfg.link.max_horizontal_speed_m_s == cfg.safety.max_speed_m_s
    f = tmp_path / "s.toml"
    f.write_text("[safety]\nmax_speed_m_s = -2\n")
    with pytest.raises(ConfigError) as e:
        load_agent_config(f)
    assert e.value.key == "safety.max_speed_m_s" and str(f) in str(e.value)
    f.write_text("[zenoh]\nmode = 'mesh'\n")
    with pytest.raises(ConfigError) as e:
        load_agent_config(f)
    assert e.value.key == "zenoh.mode" and str(f) in str(e.value)
    f.write_text("[zenoh]\nconnect = 'tcp/10.0.0.1:7447'\n")  # a string where an array belongs
    with pytest.raises(ConfigError) as e:
        load_agent_config(f)
    assert e.value.key == "zenoh.connect"
    f.write_text("[zenoh]\nconnect = ['tcp/10.0.0.1:7447']\n")
    assert load_agent_config(f).zenoh.connect == ("tcp/10.0.0.1:7447",)
    f.write_text("[agent]\ncontrol_rate_hz = 50\n")  # the setpoint stream follows the loop
    assert load_agent_config(f).link.setpoint_rate_hz == 50
    f.write_text("[agent]\ncontrol_rate_hz = 50\n[link]\nsetpoint_rate_hz = 25\n")
    assert load_agent_config(f).link.setpoint_rate_hz == 25
    assert AgentConfig(agent=AgentParams(control_rate_hz=40)).link.setpoint_rate_hz == 40
    f.write_text("[link]\nsetpoint_timeout_s = 1.0\nclock = 3\n")  # not a config key
    with pytest.raises(ConfigError) as e:
        load_agent_config(f)
    assert e.value.key == "link.clock" and str(f) in str(e.value)
    f.write_text("[agent]\nlaw = 'boids'\n")
    with pytest.raises(ConfigError, match="agent.law"):
        load_agent_config(f)
    f.write_text("[swarm]\nname = 'a/b'\n")
    with pytest.raises(ConfigError, match="swarm.name"):
        load_agent_config(f)
    f.write_text("[telemetry]\n")
    with pytest.raises(ConfigError, match="telemetry"):
        load_agent_config(f)


def _same_verdict(a: safety.Verdict, b: safety.Verdict) -> None:
    assert (a.action, a.reasons, a.guard_active, a.breach) == (b.action, b.reasons, b.guard_active, b.breach)
    assert a.nearest_m == b.nearest_m
    assert a.vel_enu_m_s.shape == b.vel_enu_m_s.shape == (3,)
    assert a.vel_enu_m_s.tobytes() == b.vel_enu_m_s.tobytes()  # bit for bit


def _both(cmd, own, prev, nbrs, dt, params, **kw):
    from safety_reference import reference_check

    kw.setdefault("fix_age_s", 0.0)
    kw.setdefault("fix_timeout_s", 1.0)
    kw.setdefault("fix_lost_hold_s", 3.0)
    kw.setdefault("check_altitude", True)
    new = safety.check(cmd, own, prev, nbrs, dt, params, **kw)
    with np.errstate(over="ignore", invalid="ignore"):
        old = reference_check(cmd, own, prev, nbrs, dt, params, kw["fix_age_s"], kw["fix_timeout_s"],
                              kw["fix_lost_hold_s"], kw["check_altitude"],
                              kw.get("obstacle_pos_enu_m"), kw.get("obstacle_radius_m"))
    _same_verdict(new, old)
    return new


def test_scalar_check_equals_the_numpy_reference_seeded():
    """The scalar safety layer gives the verdicts of its numpy version before (same action,
    reasons, flags, nearest distance and setpoint bits) on flock-like inputs: neighbours around
    the guard and breach distances, orphans with radii (some NaN), near and past the geofence,
    low and high altitude, stale fixes, NaN rows, accelerations past the bound."""
    rng = np.random.default_rng(20261222)
    params = [P, SafetyParams(geofence_action="land", guard_distance_m=2.0, breach_distance_m=1.0,
                              max_speed_m_s=5.0, geofence_radius_m=50.0, geofence_margin_m=10.0)]
    seen = set()
    for i in range(4000):
        p = params[i % 2]
        own = np.array([*rng.normal(0, 5, 2) * rng.choice([1, 10, 60]), rng.uniform(1, 70)])
        k = int(rng.integers(0, 12))
        nbrs = own + rng.normal(0, rng.choice([0.5, 1.5, 5.0]), (k, 3))
        if k and rng.random() < 0.1:
            nbrs[rng.integers(k), rng.integers(3)] = rng.choice([np.nan, np.inf])
        cmd = rng.normal(0, rng.choice([0.5, 3.0, 20.0]), 3)
        prev = rng.normal(0, 2.0, 3)
        if rng.random() < 0.05:
            prev[0] = np.nan
        kw = {"fix_age_s": float(rng.choice([0.0, 0.2, 1.5, 5.0, np.inf], p=[.6, .3, .04, .03, .03])),
              "check_altitude": bool(rng.random() < 0.8)}
        if rng.random() < 0.3:
            o = int(rng.integers(1, 4))
            kw["obstacle_pos_enu_m"] = own[:2] + rng.normal(0, 2.0, (o, 2))
            kw["obstacle_radius_m"] = rng.choice([np.nan, 0.5, 1.5, 3.0], o)
        v = _both(cmd, own, prev, nbrs, float(rng.choice([0.05, 0.1])), p, **kw)
        seen.add((v.action, v.guard_active, v.breach, "geofence braking" in v.reasons,
                  "orphan" in v.reasons))
    # the cases the inputs were made for all occurred
    assert {(safety.Action.CONTINUE, True, True), (safety.Action.CONTINUE, True, False),
            (safety.Action.CONTINUE, False, False), (safety.Action.HOLD, False, False),
            (safety.Action.BRAKE, False, False)} <= {s[:3] for s in seen}
    assert any(s[3] for s in seen) and any(s[4] for s in seen)


@given(arrays(np.float64, 3, elements=anyfloat), arrays(np.float64, 3, elements=anyfloat),
       arrays(np.float64, 3, elements=anyfloat), arrays(np.float64, (4, 3), elements=anyfloat),
       arrays(np.float64, (2, 2), elements=anyfloat), arrays(np.float64, 2, elements=anyfloat))
def test_scalar_check_equals_the_numpy_reference_any_float(cmd, own, prev, nbrs, obst, radii):
    _both(cmd, own, prev, nbrs, 0.05, P)
    _both(cmd, own, prev, nbrs, 0.05, P, obstacle_pos_enu_m=obst, obstacle_radius_m=radii)
