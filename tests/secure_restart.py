"""A secure swarm's agent killed and restarted mid-migration, and what must hold after (issue 24):
the scenario and its checks, for ``sim_bridge`` (tests/test_swarm_secure.py) and real PX4
(tests/px4/test_px4_swarm.py) alike."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from flockctl.swarm import SwarmOptions, make_swarm, run_flight
from flockctl.transport import CommandKind


def _slot_error(sw, agent: int, t_ref: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth (sim_bridge's or SIH's): per truth sample, flock time and how far ``agent`` is from its
    place in the flock, m: its offset from the others' centroid against the mean offset over
    the flock-time interval ``t_ref`` (before it was killed)."""
    t = np.asarray(sw.truth.wall) - sw.epoch.t0_unix_s
    pos = np.stack(sw.truth.pos)[:, :, :2]
    others = [j for j in range(pos.shape[1]) if j != agent]
    off = pos[:, agent] - pos[:, others].mean(axis=1)
    ref = (t >= t_ref[0]) & (t <= t_ref[1])
    return t, np.linalg.norm(off - off[ref].mean(axis=0), axis=1)


def _log_lines(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.startswith("{")]


def restart_mid_migration_and_check(opts: SwarmOptions, k: int) -> None:
    """Fly ``opts`` (secure), send ``migrate 1,0`` as a command in flight, SIGKILL agent ``k`` and
    restart it 3 s later; assert what must hold (the test's docstring)."""
    out = Path(opts.out_dir)


    async def scenario():
        async with make_swarm(opts) as sw:
            assert await sw.start()
            await sw.fly(12.0)
            sw.command(CommandKind.MIGRATE, vel=(1.0, 0.0, 0.0))
            await sw.fly(12.0)  # the ramp (5 s) done: migrating at 1 m/s
            t_kill = sw.clock.time() - sw.epoch.t0_unix_s
            sw.kill_agent(k)
            await sw.fly(3.0)
            await sw.start_agent_after_exit(k)
            t_restart = sw.clock.time() - sw.epoch.t0_unix_s
            sw.note(f"agent {k} restarted")
            await sw.fly(30.0)
            landed = await sw.land()
            return sw, t_kill, t_restart, landed

    sw, t_kill, t_restart, landed = run_flight(opts, scenario())
    t0 = sw.epoch.t0_unix_s
    lines = _log_lines(out / "logs" / f"agent_{k}.jsonl")
    restarted = [r for r in lines if r["t"] >= t0 + t_restart - 0.5]
    t_up = restarted[0]["t"] - t0  # the restarted process's first line: its interpreter is up
    bus_open = next(r["t"] for r in restarted if f"bus open: swarm=demo agent_id={k} " in r["msg"])
    has_cmd = next((r["t"] for r in restarted if "steering: migrate" in r["msg"]), math.inf)
    joined = next((r for r in restarted if "joined the frame" in r["msg"]), {"t": math.nan, "msg": "never joined"})
    t, err = _slot_error(sw, k, (t_kill - 4.0, t_kill))
    back = (t >= t_up + 10.0) & (t <= t_restart + 30.0)
    within = t[(t >= t_up) & (err <= 2.0)]
    print(f"agent {k}: process up {t_up - t_restart:.2f} s after its restart; the command "
          f"{has_cmd - bus_open:.2f} s after its bus opened ({has_cmd - t0 - t_restart:.2f} s after "
          f"the restart); {joined['msg']}; slot error at the restart {np.interp(t_restart, t, err):.2f} m, "
          f"largest {err[t >= t_restart].max():.2f} m, back within 2 m "
          f"{(within[0] - t_up) if within.size else math.nan:.1f} s after the process was up, "
          f"then at most {err[back].max():.2f} m")
    assert has_cmd - bus_open <= 1.0 and has_cmd <= joined["t"]
    v = [float(x) for x in re.search(r"V = \[([^\]]*)\]", joined["msg"]).group(1).split()]
    assert np.linalg.norm(np.subtract(v, (1.0, 0.0))) <= 0.05, joined["msg"]  # joined migrating
    # The bar: back within 2 m of its place within 10 s of its process being up.
    assert within.size and within[0] - t_up <= 10.0, (within[:1] - t_up, err[t >= t_up].min())
    # And it keeps that place: the flock's own shape breathes on real PX4 (a 3-vehicle formation's
    # offsets wander by up to ~1 m in 30 s of migration: 2.23 m once in CI), a split is 25 m.
    assert back.sum() > 20 and err[back].max() <= 3.0, err[back].max()
    for i in range(opts.vehicles):
        recs = _log_lines(out / "logs" / f"agent_{i}.jsonl")
        refused = [r["msg"] for r in recs if "REJECTED command" in r["msg"]]
        assert not refused, (i, refused[:3])
        applied = [r for r in recs if r["msg"] == f"agent {i}: command MIGRATE"]
        assert len(applied) == (2 if i == k else 1), (i, len(applied))  # once per process
    assert landed
