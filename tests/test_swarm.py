"""End to end: the real agents flying sim_bridge, judged on its ground truth.

These are the product's acceptance runs (issue 4). Most fly in lockstep (flockctl/sitl/lockstep.py:
the same agents, sim_bridge and runner on one virtual clock, a few seconds each, the same every
run); the default ``flockctl swarm`` and the MAVSDK backend fly in real time - sim_bridge and
agent processes over real Zenoh and MAVLink/UDP - in the ``realtime`` lane.
"""

from __future__ import annotations

import asyncio
import json
import signal

import numpy as np
import pytest

from flockctl.swarm import SwarmOptions, make_swarm, run_flight, run_swarm
from flockctl.transport import Lifecycle

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def metrics_after(res, t_from: float, t_to: float = np.inf) -> dict[str, np.ndarray]:
    sel = (res.t >= t_from) & (res.t <= t_to)
    return {k: v[sel] for k, v in res.metrics.items()}


@pytest.mark.realtime
def test_field_law_n10_100s(tmp_path):
    """The main job on its defaults: N = 10, 100 s, field law (issue 4's figures)."""
    summary = asyncio.run(run_swarm(SwarmOptions(vehicles=10, duration_s=100.0, out_dir=tmp_path,
                                                 plots=True)))
    r, x = summary["results"], summary["extra"]
    assert summary["ok"], summary
    assert r["velocity_dispersion_after_30s_m_s"] <= 0.15
    assert r["centroid_drift_after_30s_m_s"] <= 0.05  # station keeping (issue 12)
    assert r["min_separation_m"] >= 0.5
    assert x["min_separation_3d_whole_flight_m"] >= 0.5
    assert x["all_landed"] and r["collisions_max"] == 0
    assert all(codes == [0] for codes in x["agent_exit_codes"].values()), x["agent_exit_codes"]
    # outputs as flockctl sim writes them, from ground truth
    npz = np.load(tmp_path / "trajectory.npz")
    assert npz["pos"].shape[1:] == (10, 2) and len(npz["t"]) >= 900
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0]
    assert "velocity_dispersion" in header and "gamma" in header
    for png in ("snapshots.png", "gamma.png", "separation.png"):
        assert (tmp_path / png).exists()
    assert len(list((tmp_path / "records").glob("agent_*.csv"))) == 10
    # structured logs: every line of every agent's log is a JSON object; the lifecycle is in them
    for i in range(10):
        lines = [json.loads(line) for line in (tmp_path / "logs" / f"agent_{i}.jsonl").read_text().splitlines()]
        msgs = [e["msg"] for e in lines]
        assert any("READY -> FLOCKING" in m for m in msgs), msgs[:20]
        assert all({"t", "level", "logger", "msg"} <= set(e) for e in lines)


def test_migration_aligns(tmp_path):
    opts = SwarmOptions(vehicles=10, duration_s=60.0, out_dir=tmp_path, migrate_m_s=(1.0, 0.0),
                        plots=False, lockstep=True)
    summary = run_flight(opts, run_swarm(opts))
    r = summary["results"]
    assert summary["ok"]
    assert r["gamma_mean_after_30s"] >= 0.9
    assert r["min_separation_m"] >= 0.5
    # the flock really went east (ground truth), at the commanded 1 m/s: the drift the paper's
    # model develops by itself (~0.57 m/s before issue 12) is gone
    npz = np.load(tmp_path / "trajectory.npz")
    c = npz["pos"].mean(axis=1)
    t = npz["t"]
    v_east = (c[-1, 0] - c[t >= 10][0, 0]) / (t[-1] - t[t >= 10][0])
    assert 0.95 <= v_east <= 1.05, v_east
    assert r["centroid_drift_after_30s_m_s"] <= 0.05


def test_paper_law_oscillates_on_px4_like_vehicles(tmp_path):
    """Fidelity check of sim_bridge: the paper's law shows the oscillation measured on real PX4."""
    opts = SwarmOptions(vehicles=10, duration_s=60.0, out_dir=tmp_path, law="position",
                        plots=False, lockstep=True)
    summary = run_flight(opts, run_swarm(opts))
    r = summary["results"]
    # real PX4 (6 vehicles): speed relative to the group 0.61-0.65 m/s; the field law: <= 0.15
    assert r["velocity_dispersion_after_30s_m_s"] >= 0.3, r


async def _garbage(hub, swarm: str, stop: asyncio.Event) -> int:
    """A garbage publisher on the swarm's key space (raw bytes on the lockstep run's bus; over
    real Zenoh: tests/transport/test_bus_contract.py)."""
    rng = np.random.default_rng(7)
    sent = 0
    keys = [f"flock/{swarm}/state/3", f"flock/{swarm}/state/x", f"flock/{swarm}/init/1",
            f"flock/{swarm}/cmd", f"flock/{swarm}/epoch"]
    while not stop.is_set():
        for k in keys:
            hub.put(k, bytes(rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8)))
            sent += 1
        await asyncio.sleep(0.05)
    return sent


def test_faults_restart_dead_vehicle_garbage(tmp_path):
    """An agent killed (SIGKILL) and restarted mid-flight rejoins; a vehicle whose motors fail
    drops out and the rest flock on; a garbage publisher on the key space changes nothing."""
    opts = SwarmOptions(vehicles=8, duration_s=75.0, out_dir=tmp_path, plots=False, lockstep=True)

    async def scenario():
        async with make_swarm(opts) as sw:
            stop = asyncio.Event()
            garbage = asyncio.create_task(_garbage(sw.hub, sw.cfg.swarm.name, stop))
            assert await sw.start()
            await sw.fly(12.0)
            sw.kill_agent(1, signal.SIGKILL)
            await sw.fly(4.0)
            await sw.start_agent_after_exit(1)
            ok = await sw._wait("agent 1 rejoins",
                                lambda: sw.states.get(1) is not None
                                and sw.states[1].lifecycle is Lifecycle.FLOCKING
                                and sw.procs[1].returncode is None, 60.0)
            assert ok, "restarted agent did not rejoin"
            sw.note("agent 1 rejoined")
            await sw.fly(5.0)
            reply = await sw.bridge_request({"cmd": "fault", "vehicles": [2],
                                             "set": {"motor_failure": True}})
            assert reply["ok"], reply
            sw.note("vehicle 2 motor failure")
            await sw.fly(max(opts.duration_s - (sw.clock.time() - sw.epoch.t0_unix_s), 5.0))
            stop.set()
            sent = await garbage
            await sw.land()
            return sw, sent

    sw, sent = run_flight(opts, scenario())
    res, extra = sw.result()
    assert sent > 100
    assert extra["bus_counters"]["invalid"]["STATE"] > 0  # garbage seen, dropped, counted
    events = dict((e, t) for t, e in extra["events"] if t is not None)
    t_fail = events["vehicle 2 motor failure"]
    late = metrics_after(res, t_fail + 15.0)
    assert np.nanmax(late["velocity_dispersion"]) <= 0.3
    assert np.nanmean(late["velocity_dispersion"]) <= 0.15
    assert np.nanmin(res.metrics["min_separation"]) >= 0.5
    assert 2 in extra["motor_failed"]
    assert sorted(extra["landed"]) == [0, 1, 3, 4, 5, 6, 7]
    codes = extra["agent_exit_codes"]
    assert codes["1"] == [-signal.SIGKILL, 0]  # killed, then the restarted agent landed
    for i in (0, 3, 4, 5, 6, 7):
        assert codes[str(i)] == [0], codes


def test_packet_loss_20_percent(tmp_path):
    opts = SwarmOptions(vehicles=6, duration_s=60.0, out_dir=tmp_path, packet_loss=0.2,
                        plots=False, lockstep=True)
    summary = run_flight(opts, run_swarm(opts))
    r, x = summary["results"], summary["extra"]
    assert summary["ok"], x
    assert r["velocity_dispersion_after_30s_m_s"] <= 0.15
    assert r["min_separation_m"] >= 0.5


@pytest.mark.realtime
def test_mavsdk_backend_flies(tmp_path):
    summary = asyncio.run(run_swarm(SwarmOptions(vehicles=3, duration_s=25.0, out_dir=tmp_path,
                                                 link="mavsdk", plots=False)))
    assert summary["ok"], summary["extra"]
    assert summary["results"]["min_separation_m"] >= 0.5


def test_operator_commands_from_the_ground_station(tmp_path):
    """HOLD, RESUME, MIGRATE, KILL (one agent) and RTL, as a ground station sends them."""
    from flockctl.transport import CommandKind

    opts = SwarmOptions(vehicles=3, duration_s=40.0, out_dir=tmp_path, plots=False,
                        px4_params=(("RTL_RETURN_ALT", 12.0), ("MPC_LAND_SPEED", 1.5)),
                        lockstep=True)

    async def scenario():
        async with make_swarm(opts) as sw:
            assert await sw.start()
            await sw.fly(6.0)
            sw.command(CommandKind.HOLD)
            assert await sw._wait("hold", lambda: sw.lifecycle_count(Lifecycle.HOLD) == 3, 15.0)
            await sw.fly(2.0)
            truth = sw.truth.latest()
            assert all(m in ("AUTO_LOITER", "HOLD") or "LOITER" in m for m in truth["modes"]), truth["modes"]
            sw.command(CommandKind.RESUME)
            assert await sw._wait("resume", lambda: sw.lifecycle_count(Lifecycle.FLOCKING) == 3, 15.0)
            sw.command(CommandKind.MIGRATE, vel=(0.0, 1.0, 0.0))
            await sw.fly(10.0)
            n0 = np.stack(sw.truth.pos[-20:])[:, :, 1].mean()
            await sw.fly(5.0)
            n1 = np.stack(sw.truth.pos[-20:])[:, :, 1].mean()
            sw.command(CommandKind.KILL, target=2)
            assert await sw._wait("kill", lambda: not sw.truth.latest()["armed"][2], 10.0)
            sw.command(CommandKind.RTL)
            ok = await sw._wait("rtl", lambda: not sw.truth.latest()["armed"][:2].any(), 90.0)
            await sw._wait("exit", lambda: all(p.returncode is not None for p in sw.procs.values()), 15.0)
            return sw, ok, n1 - n0

    sw, ok, north = run_flight(opts, scenario())
    assert ok, "RTL did not end disarmed on the ground"
    assert north > 2.0, north  # ~5 s at 1 m/s north on top of the flock's own drift
    codes = sw.exit_codes
    assert codes[2] == [3]  # KILLED
    assert codes[0] == [0] and codes[1] == [0]
    # RTL brought vehicles 0 and 1 home: within a few metres of their spawn points
    spawn = np.array(json.loads((tmp_path / "spawn.json").read_text()))
    final = sw.truth.latest()["pos"]
    assert np.all(np.linalg.norm(final[:2, :2] - spawn[:2], axis=1) < 3.0)


def test_steering_station_migrate_restart_goto(tmp_path):
    """Issue 12 in SITL: station keeping, a MIGRATE from the ground station, an agent killed and
    restarted while migrating learns the current command from the others (their re-publication)
    and flies with them, then a GOTO brings the centroid to the goal and the flock stops there."""
    from flockctl.transport import CommandKind

    opts = SwarmOptions(vehicles=6, duration_s=110.0, out_dir=tmp_path, plots=False, lockstep=True)

    async def scenario():
        async with make_swarm(opts) as sw:
            assert await sw.start()
            await sw.fly(20.0)
            c0 = sw.truth.latest()["pos"][:, :2].mean(axis=0)
            sw.command(CommandKind.MIGRATE, vel=(0.5, 0.0, 0.0))
            await sw.fly(10.0)
            sw.kill_agent(1, signal.SIGKILL)
            await sw.fly(3.0)
            await sw.start_agent_after_exit(1)
            ok = await sw._wait("agent 1 rejoins",
                                lambda: sw.states.get(1) is not None
                                and sw.states[1].lifecycle is Lifecycle.FLOCKING, 60.0)
            assert ok, "restarted agent did not rejoin"
            sw.note("agent 1 rejoined")
            await sw.fly(20.0)
            goal = (float(c0[0]) + 5.0, float(c0[1]) + 10.0)
            sw.command(CommandKind.GOTO, goal=(goal[0], goal[1], 0.0))
            sw.note("goto")
            await sw.fly(max(opts.duration_s - (sw.clock.time() - sw.epoch.t0_unix_s), 5.0))
            await sw.land()
            return sw, c0, goal

    sw, c0, goal = run_flight(opts, scenario())
    res, extra = sw.result()
    events = dict((e, t) for t, e in extra["events"] if t is not None)
    c = res.pos.mean(axis=1)
    vc = res.vel.mean(axis=1)
    t = res.t
    # station keeping before the command (after the formation settled)
    still = (t >= 14.0) & (t <= 20.0)
    assert np.linalg.norm(c[still][-1] - c[still][0]) / (t[still][-1] - t[still][0]) <= 0.05
    # the restarted agent learnt the migration: the flock flies it, agent 1 with it (after the
    # rejoin transient: its vehicle held for ~5 s, 2-3 m behind; measured ~10 s at N = 6)
    rejoined = events["agent 1 rejoined"]
    mig = (t >= rejoined + 10.0) & (t <= events["goto"])
    assert np.linalg.norm(vc[mig].mean(axis=0) - (0.5, 0.0)) <= 0.05
    assert np.linalg.norm(res.vel[mig][:, 1].mean(axis=0) - (0.5, 0.0)) <= 0.08
    log = (tmp_path / "logs" / "agent_1.jsonl").read_text()
    assert log.count("steering: migrate") >= 1
    # the goto arrives and stops
    assert np.linalg.norm(c[-1] - goal) <= 2.0, (c[-1], goal)
    assert np.linalg.norm(vc[t >= t[-1] - 5.0].mean(axis=0)) < 0.1
    assert np.nanmin(res.metrics["min_separation"]) >= 0.5
