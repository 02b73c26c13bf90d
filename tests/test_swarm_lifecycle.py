"""Vehicles that leave and join mid-flight, end to end (issue 10): the real agents flying
sim_bridge in lockstep (flockctl/sitl/lockstep.py: one virtual clock, the same every run), driven
by a `--faults` file's agent events; every figure from sim_bridge's ground truth.
"""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from flockctl.swarm import Swarm, SwarmOptions, make_swarm, run_flight
from flockctl.transport import CommandKind, Lifecycle

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]

GUARD_M = 1.2  # SafetyParams.guard_distance_m
R_M = 7.5  # ModelParams.radius_m


def fault_file(tmp_path, text: str):
    p = tmp_path / "faults.toml"
    p.write_text(text)
    return p


def truth_arrays(sw: Swarm):
    t = np.asarray(sw.truth.wall) - sw.epoch.t0_unix_s
    pos = np.stack(sw.truth.pos)
    air = (np.stack(sw.truth.landed) != 1) & ~np.stack(sw.truth.failed)
    return t, pos, air


def connected(points: np.ndarray, r: float) -> bool:
    n = len(points)
    if n < 2:
        return True
    d = np.linalg.norm(points[:, None, :2] - points[None, :, :2], axis=-1)
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for j in np.flatnonzero(d[i] <= r):
            if int(j) not in seen:
                seen.add(int(j))
                todo.append(int(j))
    return len(seen) == n


async def fly_and_watch(sw: Swarm, seconds: float, agent: int) -> list[tuple[float, Lifecycle]]:
    """Fly ``seconds``; every change of ``agent``'s published lifecycle, as (flock time, new)."""
    changes: list[tuple[float, Lifecycle]] = []
    end = sw.clock.monotonic() + seconds
    while sw.clock.monotonic() < end:
        sw._drain()
        sw._collect_exits()
        st = sw.states.get(agent)
        if st is not None and (not changes or changes[-1][1] is not st.lifecycle):
            changes.append((sw.clock.time() - sw.epoch.t0_unix_s, st.lifecycle))
        await asyncio.sleep(0.1)
    return changes


def first(changes, lc: Lifecycle, after_s: float = -np.inf) -> float:
    """The first flock time ``lc`` was entered after ``after_s`` (inf: never)."""
    return next((t for t, c in changes if c is lc and t > after_s), np.inf)


def orphan_run(tmp_path, faults: str, orphan: int = 4, n: int = 6, duration_s: float = 75.0):
    opts = SwarmOptions(lockstep=True, vehicles=n, duration_s=duration_s, out_dir=tmp_path, plots=False,
                        faults=str(fault_file(tmp_path, faults)))

    async def scenario():
        async with make_swarm(opts) as sw:
            assert await sw.start()
            before = await fly_and_watch(sw, 30.0, orphan)  # before the fault
            changes = await fly_and_watch(sw, duration_s - 30.0, orphan)
            assert await sw.land()
            return sw, before, changes

    return run_flight(opts, scenario())


def check_orphan(sw: Swarm, orphan: int, t_fault: float, t_back: float):
    """The closest any other airborne vehicle came to the orphan between the fault and its
    return (ground truth, horizontal), the run's results."""
    t, pos, air = truth_arrays(sw)
    others = [i for i in range(sw.n) if i != orphan]
    sel = (t >= t_fault) & (t <= min(t_back, t[-1])) & air[:, orphan]
    d = np.linalg.norm(pos[sel][:, others, :2] - pos[sel][:, [orphan], :2], axis=-1)
    d = np.where(air[sel][:, others], d, np.inf)
    closest = float(d.min())
    res, extra = sw.result()
    return closest, res, extra


def test_killed_agent_is_an_obstacle_then_rejoins(tmp_path):
    """Agent 4 SIGKILLed at t = 30 s while flocking, restarted at 45 s: PX4 holds its vehicle;
    no other vehicle comes within the guard distance of it; it rejoins; every vehicle lands."""
    sw, _, after = orphan_run(tmp_path, """
[[agent_event]]
t_flock = 30.0
agents = [4]
action = "kill"

[[agent_event]]
t_flock = 45.0
agents = [4]
action = "restart"
""")
    rejoined = first(after, Lifecycle.FLOCKING, 45.0)
    closest, res, extra = check_orphan(sw, 4, 30.0, rejoined)
    summary = {"closest_to_orphan_m": closest, "rejoined_s": rejoined, "changes": after,
               "min_sep_m": float(np.nanmin(res.metrics["min_separation"]))}
    (tmp_path / "orphan_kill.json").write_text(json.dumps(summary, default=str))
    print("kill:", summary)
    assert closest >= GUARD_M, summary
    assert rejoined < 65.0, summary  # the restarted agent flocks again
    assert extra["all_landed"], extra
    assert extra["agent_exit_codes"]["4"] == [-9, 0], extra["agent_exit_codes"]
    assert all(c == [0] for k, c in extra["agent_exit_codes"].items() if k != "4")


def test_link_lost_vehicle_is_an_obstacle_then_rejoins(tmp_path):
    """Vehicle 4's MAVLink link cut at t = 30 s, back at 45 s: its agent publishes FAULT with
    its last (ageing) position, the others keep clear of it, it re-enters OFFBOARD and rejoins."""
    sw, _, after = orphan_run(tmp_path, """
[[event]]
t_flock = 30.0
vehicles = [4]
api_cut = true

[[event]]
t_flock = 45.0
vehicles = [4]
api_cut = false
""")
    rejoined = first(after, Lifecycle.FLOCKING, 45.0)
    closest, res, extra = check_orphan(sw, 4, 30.0, rejoined)
    summary = {"closest_to_orphan_m": closest, "fault_s": first(after, Lifecycle.FAULT, 30.0),
               "rejoined_s": rejoined, "changes": after,
               "min_sep_m": float(np.nanmin(res.metrics["min_separation"]))}
    (tmp_path / "orphan_link.json").write_text(json.dumps(summary, default=str))
    print("link:", summary)
    assert summary["fault_s"] < 40.0, summary  # published while its link was lost
    assert closest >= GUARD_M, summary
    assert rejoined < 65.0, summary
    assert extra["all_landed"], extra
    assert all(c == [0] for c in extra["agent_exit_codes"].values()), extra["agent_exit_codes"]


def test_battery_swap_reserve_joins(tmp_path):
    """Vehicle 2 lands at t = 25 s; reserve vehicle 6 (on its pad beside the flock) joins: within
    20 s of flocking it is within r of a neighbour, the flock ends as one connected group, no
    pair under 0.5 m, every vehicle lands."""
    n, joiner = 6, 6
    faults = fault_file(tmp_path, """
[[agent_event]]
t_flock = 25.0
agents = [2]
action = "land"

[[agent_event]]
t_flock = 25.0
agents = [6]
action = "join"
""")
    opts = SwarmOptions(lockstep=True, vehicles=n, reserve=1, duration_s=90.0, out_dir=tmp_path, plots=False,
                        faults=str(faults))

    async def scenario():
        async with make_swarm(opts) as sw:
            assert await sw.start()
            seen = await fly_and_watch(sw, 90.0, joiner)
            assert await sw.land()
            return sw, seen

    sw, seen = run_flight(opts, scenario())
    t, pos, air = truth_arrays(sw)
    t_flock = first(seen, Lifecycle.FLOCKING)
    assert np.isfinite(t_flock), seen
    sel = (t >= t_flock) & (t <= t_flock + 20.0)
    others = [i for i in range(sw.n) if i != joiner]
    d = np.linalg.norm(pos[sel][:, others, :2] - pos[sel][:, [joiner], :2], axis=-1)
    d = np.where(air[sel][:, others], d, np.inf)
    first_in = np.flatnonzero(d.min(axis=1) <= R_M)
    t_in = float(t[sel][first_in[0]] - t_flock) if first_in.size else np.inf
    tail = (t >= 80.0) & (t <= 90.0)
    groups = [connected(pos[s][air[s]], R_M) for s in np.flatnonzero(tail)]
    flying = (t >= 0) & (t <= 90.0)
    min_sep = np.inf
    for s in np.flatnonzero(flying)[::2]:
        p = pos[s][air[s]]
        if len(p) >= 2:
            dd = np.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=-1)
            min_sep = min(min_sep, float(dd[np.triu_indices(len(p), 1)].min()))
    res, extra = sw.result()
    summary = {"joiner_flocking_s": t_flock, "joiner_in_range_after_s": t_in,
               "joiner_changes": [(round(a, 1), b.name) for a, b in seen],
               "connected_last_10s": float(np.mean(groups)) if groups else 0.0, "min_sep_m": min_sep}
    (tmp_path / "swap.json").write_text(json.dumps(summary, default=str))
    print("swap:", summary)
    assert t_in <= 20.0, summary
    assert groups and all(groups), summary
    assert min_sep >= 0.5, summary
    assert extra["all_landed"], extra
    assert not bool(air[-1].any())


def test_partition_brakes_both_halves_then_heals(tmp_path):
    """A migrating flock of 4 split in two at t = 15 s (each half drops the other's states),
    healed at 30 s: every agent sees half the flock fall silent at once and brakes where it is
    (orphans.py, flock loss), the halves stand still instead of flying into each other, and fly
    on once healed; no pair under 1 m, every vehicle lands."""
    n = 4
    faults = fault_file(tmp_path, """
[[agent_event]]
t_flock = 15.0
action = "partition"
groups = [[0, 1], [2, 3]]

[[agent_event]]
t_flock = 30.0
action = "heal"
""")
    opts = SwarmOptions(lockstep=True, vehicles=n, duration_s=45.0, out_dir=tmp_path, plots=False,
                        migrate_m_s=(0.5, 0.0), faults=str(faults))

    async def scenario():
        async with make_swarm(opts) as sw:
            assert await sw.start()
            await fly_and_watch(sw, 45.0, 0)
            assert await sw.land()
            return sw

    sw = run_flight(opts, scenario())
    t, pos, air = truth_arrays(sw)
    dt = np.diff(t)
    vel = np.diff(pos[:, :, :2], axis=0) / np.maximum(dt, 1e-3)[:, None, None]
    speed = np.linalg.norm(vel, axis=-1).mean(axis=1)  # the flock's mean horizontal speed
    tm = t[1:]
    before = float(np.median(speed[(tm > 8.0) & (tm < 15.0)]))
    after = float(np.median(speed[(tm > 38.0) & (tm < 45.0)]))
    # while split the centroid stands (each half is also pushed away from the other's discs)
    c = pos[:, :, :2].mean(axis=1)
    i20, i30 = np.searchsorted(t, 20.0), np.searchsorted(t, 30.0)
    braked = float(np.linalg.norm(c[i30] - c[i20]))  # migrating, it would move 5 m
    flying = np.flatnonzero((t >= 0) & (t <= 45.0))
    d = np.linalg.norm(pos[flying][:, :, None, :2] - pos[flying][:, None, :, :2], axis=-1)
    iu = np.triu_indices(n, 1)
    min_sep = float(d[:, iu[0], iu[1]].min())
    logs = {i: (tmp_path / "logs" / f"agent_{i}.jsonl").read_text() for i in range(n)}
    braking = {i: "flock loss: 2 of 3 flying members silent at once" in s for i, s in logs.items()}
    over = {i: "flock loss over" in s for i, s in logs.items()}
    res, extra = sw.result()
    summary = {"speed_before": before, "centroid_moved_20_30_m": braked, "speed_after": after,
               "min_sep_m": min_sep, "braking": braking, "over": over}
    (tmp_path / "partition.json").write_text(json.dumps(summary, default=str))
    print("partition:", summary)
    assert all(braking.values()) and all(over.values()), summary
    assert before > 0.35 and after > 0.35, summary  # migrating at 0.5 m/s, before and after
    assert braked < 1.0, summary  # both halves stood still while split
    assert min_sep >= 1.0, summary
    assert extra["all_landed"], extra
    assert all(c == [0] for c in extra["agent_exit_codes"].values()), extra["agent_exit_codes"]


def test_flock_starts_without_an_agent_px4_refused_offboard_then_resumes_it(tmp_path):
    """Issue 29: vehicle 2's setpoints never reach its PX4 (sim_bridge drops them from t = 0), so
    PX4 refuses OFFBOARD on every try: agent 2 retries (bounded), then holds, published HOLD. The
    runner does not wait ready_timeout_s for it: the flock starts without it (a note names it);
    once its setpoints get through, RESUME brings it into the running flock."""
    faults = fault_file(tmp_path, """
[[event]]
t = 0.0
vehicles = [2]
setpoint_loss = 1.0
""")
    opts = SwarmOptions(lockstep=True, vehicles=3, duration_s=10.0, out_dir=tmp_path, plots=False,
                        faults=str(faults), ready_timeout_s=120.0)

    async def scenario():
        async with make_swarm(opts) as sw:
            t0 = sw.clock.monotonic()
            assert not await sw.start()  # not every agent is flying
            started_s = sw.clock.monotonic() - t0
            held = {i: sw.states[i].lifecycle for i in range(3)}
            await sw.bridge_request({"cmd": "fault", "vehicles": [2], "set": {"setpoint_loss": 0.0}})
            sw.command(CommandKind.RESUME, target=2)
            seen = await fly_and_watch(sw, 20.0, 2)
            assert await sw.land()
            return sw, started_s, held, seen

    sw, started_s, held, seen = run_flight(opts, scenario())
    assert started_s < 60.0, started_s  # not the 120 s ready timeout
    assert held[2] is Lifecycle.HOLD and held[0] is not Lifecycle.HOLD, held
    assert any("agents [2] gave up" in text for _, text in sw.events_log), sw.events_log
    assert np.isfinite(first(seen, Lifecycle.FLOCKING)), seen  # resumed into the running flock
    assert sw.result()[1]["all_landed"]
