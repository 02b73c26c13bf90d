"""The PX4 realism models of sim_bridge (docs/sim_bridge.md, "Calibrated against PX4 in flight"):
the estimator error's statistics, controllers acting on the estimate, and PX4's take-off and
landing timing - each on by default, each with a switch that restores the old behaviour.
Deterministic: seeded generators, the commander and the dynamics stepped in simulated time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge import BridgeConfig
from sim_bridge.px4 import Commander, Mode, ParamStore, VehicleGeo
from sim_bridge.vehicle import (
    Dynamics,
    DynamicsParams,
    EstimatorParams,
    estimator_step,
    initial_state,
    velocity_bias_step,
)


def test_estimator_error_statistics():
    p = EstimatorParams()
    rng = np.random.default_rng(1)
    pos, vel = np.zeros((3000, 3)), np.zeros((3000, 3))
    pos[:, 2] = p.alt_bias_m
    for _ in range(3000):  # 30 s at 10 ms: well past every correlation time
        pos, vel = estimator_step(pos, vel, p, 0.01, rng)
    assert vel[:, :2].std() == pytest.approx(p.vel_sigma_m_s, rel=0.08)
    expect = p.vel_sigma_m_s * p.pos_pull_s * math.sqrt(p.vel_corr_s / (p.vel_corr_s + p.pos_pull_s))
    assert pos[:, :2].std() == pytest.approx(expect, rel=0.12)
    assert np.hypot(pos[:, 0], pos[:, 1]).mean() < 0.17  # PX4: within 0.10-0.17 m of truth
    assert pos[:, 2].mean() == pytest.approx(p.alt_bias_m, abs=0.03)
    assert pos[:, 2].std() == pytest.approx(p.alt_sigma_m, rel=0.12)
    assert np.all(vel[:, 2] == 0.0)


def test_velocity_bias_statistics():
    """The slow velocity bias: stationary std vel_bias_sigma_m_s, correlation e^-1 after
    vel_bias_corr_s (PX4's 16-20 s wander), horizontal only."""
    p = EstimatorParams(vel_bias_sigma_m_s=0.1, vel_bias_corr_s=18.0)
    rng = np.random.default_rng(3)
    b = np.zeros((4000, 3))
    for _ in range(900):  # 90 s at 0.1 s: five correlation times
        b = velocity_bias_step(b, p, 0.1, rng)
    b0 = b.copy()
    for _ in range(180):  # one correlation time later
        b = velocity_bias_step(b, p, 0.1, rng)
    assert b[:, :2].std() == pytest.approx(0.1, rel=0.06)
    corr = float((b0[:, :2] * b[:, :2]).mean() / (b0[:, :2].std() * b[:, :2].std()))
    assert corr == pytest.approx(math.exp(-1.0), abs=0.05)
    assert np.all(b[:, 2] == 0.0)


def test_velocity_bias_reaches_the_loops_not_the_position_estimate():
    """The bias is a velocity error only (GNSS keeps it out of the position estimate), drawn from
    its own seeded stream: the position error is the same with it as without it, and a seed
    gives the same bias again."""
    from sim_bridge.bridge import SimBridge

    def run(**est: float) -> SimBridge:
        b = SimBridge(BridgeConfig(vehicles=3, seed=5, estimator=est))
        for k in range(1, 2001):  # 8 s of ticks at 250 Hz, vehicles on the ground
            b._tick(k * 0.004, 0.004)
        return b

    plain = run(vel_bias_sigma_m_s=0.0)
    biased, again = run(vel_bias_sigma_m_s=0.1), run(vel_bias_sigma_m_s=0.1)
    assert np.array_equal(plain.est_pos_err_m, biased.est_pos_err_m)
    assert np.abs(biased.est_vel_bias_m_s[:, :2]).max() > 0.01
    assert np.array_equal(biased.est_vel_err_m_s,
                          plain.est_vel_err_m_s + biased.est_vel_bias_m_s)
    assert np.array_equal(biased.dyn.sense_vel_m_s, biased.est_vel_err_m_s)
    assert np.array_equal(again.est_vel_err_m_s, biased.est_vel_err_m_s)


def test_controllers_hold_the_estimate_not_the_truth():
    dyn = Dynamics(initial_state(np.zeros((1, 3))), DynamicsParams())
    dyn.state = dyn.state.replace(pos_ned_m=np.array([[0.0, 0.0, -10.0]]),
                                  on_ground=np.array([False]))
    sp = dyn.setpoints
    sp.thrust_on[:] = sp.armed[:] = True
    sp.pos_sp_ned_m[:] = [[0.0, 0.0, -10.0]]
    dyn.sense_pos_m = np.array([[0.5, 0.0, -0.4]])  # the estimate reads 0.5 m north, 0.4 m high
    for _ in range(5000):
        dyn.step(0.004)
    assert dyn.state.pos_ned_m[0] == pytest.approx([-0.5, 0.0, -9.6], abs=0.02)


class _Outbox:
    def __init__(self) -> None:
        self.texts: list[str] = []

    def reply(self, msg) -> None:
        self.broadcast(msg)

    def broadcast(self, msg) -> None:
        if msg.get_type() == "STATUSTEXT":
            self.texts.append(msg.text if isinstance(msg.text, str) else msg.text.decode())


def _fly(px4_timing: bool) -> dict:
    """Arm, take off to 10 m, hold, land: times from the commander and the dynamics."""
    dyn = Dynamics(initial_state(np.zeros((1, 3))), DynamicsParams())
    c = Commander(0, 1, dyn, VehicleGeo(np.zeros(3), 488.0), ParamStore())
    c.px4_timing = px4_timing
    out = _Outbox()
    t, dt, out_t = 0.0, 0.004, {}
    c.update(t, out)
    assert c.handle_command(400, [1.0] + [math.nan] * 6, t, out) == 0
    assert c.handle_command(22, [math.nan] * 6 + [498.0], t, out) == 0
    z = []
    while t < 120.0:
        for _ in range(12):  # commander at ~20 Hz, physics at 250 Hz
            dyn.step(dt)
            t += dt
        c.update(t, out)
        z.append((t, -float(dyn.state.pos_ned_m[0, 2])))
        if "climb" not in out_t and z[-1][1] > 0.2:
            out_t["climb"] = t
        if "z2" not in out_t and z[-1][1] > 2.0:
            out_t["z2"] = t
        if "z8" not in out_t and z[-1][1] > 8.0:
            out_t["z8"] = t
        if "land_cmd" not in out_t and c.mode is Mode.AUTO_LOITER and z[-1][1] > 9.9:
            out_t["land_cmd"] = t
            assert c.handle_command(21, [math.nan] * 7, t, out) == 0
        if "land_cmd" in out_t and not c.armed:
            out_t["disarmed"] = t
            break
    return {"climb_start_s": out_t["climb"], "climb_rate_m_s": 6.0 / (out_t["z8"] - out_t["z2"]),
            "land_s": out_t["disarmed"] - out_t["land_cmd"], "texts": out.texts}


def test_px4_takeoff_and_landing_timing_and_the_switch():
    px4 = _fly(True)
    old = _fly(False)
    # PX4 v1.16 SIH: climb ~4.5 s after START (arm + take-off ~0.5-1 s after it), then ~1.2 m/s
    assert 3.5 < px4["climb_start_s"] < 4.6 and old["climb_start_s"] < 0.8
    assert px4["climb_rate_m_s"] == pytest.approx(1.2, rel=0.15) and old["climb_rate_m_s"] > 1.4
    # LAND -> disarmed 19-24 s on PX4 (from ~10.4 m); the old model was <= 16.3 s
    assert 18.0 < px4["land_s"] < 23.0 and old["land_s"] < 16.5
    assert "Landing detected" in px4["texts"] and "Disarmed by landing" in px4["texts"]


def test_realism_switches_and_config():
    from sim_bridge.bridge import SimBridge

    on = SimBridge(BridgeConfig())
    assert on.est_params.vel_sigma_m_s > 0 and on.est_params.alt_sigma_m > 0
    assert on.est_params.vel_bias_sigma_m_s == 0.0 and on.est_params.vel_bias_corr_s == 18.0
    assert all(c.px4_timing for c in on.commanders)
    off = SimBridge(BridgeConfig(estimator_error=False, vertical_dynamics=False, px4_timing=False))
    assert not off._est_on and not any(c.px4_timing for c in off.commanders)
    assert off.est_params.vel_bias_sigma_m_s == 0.0
    tuned = SimBridge(BridgeConfig(estimator={"vel_sigma_m_s": 0.2}))
    assert tuned.est_params.vel_sigma_m_s == 0.2
    from sim_bridge.cli import config_from_args, parse_args

    cli = config_from_args(parse_args(["--estimator", "vel_bias_sigma_m_s=0.2"]))
    assert cli.estimator == {"vel_bias_sigma_m_s": 0.2}
    with pytest.raises(ValueError, match="estimator.nope"):
        SimBridge(BridgeConfig(estimator={"nope": 1.0}))
