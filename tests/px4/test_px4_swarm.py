"""``flockctl swarm --autopilot px4``: the agents, unchanged, fly real PX4 SITL vehicles (SIH),
judged on SIH's ground truth; a stopped run leaves no PX4 behind.

Real time (about 70-90 s a flight); needs FLOCKCTL_PX4_BUILD (``.ci/run`` sets it)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from proctree import alive, cmdline, stop_mid_flight
from secure_restart import restart_mid_migration_and_check

from flockctl.swarm import SwarmOptions

pytestmark = [pytest.mark.px4, pytest.mark.slow]


def test_three_vehicles_take_off_flock_migrate_and_land(px4_build, tmp_path):
    """The documented command with the default config (preflight on): exit 0, all landed."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "flockctl", "swarm", "--autopilot", "px4", "--px4-build",
           str(px4_build.root), "--vehicles", "3", "--duration", "35", "--migrate", "1,0",
           "--no-plots", "--no-status", "--out", str(out)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    x, r = summary["extra"], summary["results"]
    assert x["all_landed"] and x["landed"] == [0, 1, 2]
    assert all(codes == [0] for codes in x["agent_exit_codes"].values()), x["agent_exit_codes"]
    assert r["collisions_max"] == 0 and r["min_separation_m"] > 1.0
    # SIH truth: the flock flew the migration (PX4's velocity loop settles below the command)
    tr = np.load(out / "trajectory.npz")
    t, vel = tr["t"], tr["vel"]
    late = (t > 20.0) & (t < 33.0)
    v_centroid = vel[late].mean(axis=1).mean(axis=0)
    assert 0.75 < v_centroid[0] < 1.15 and abs(v_centroid[1]) < 0.2, v_centroid
    assert (out / "px4" / "0" / "out.log").read_bytes().count(b"Ready for takeoff!") == 1
    left = [p for p in _all_pids() if b"bin/px4" in cmdline(p) and _cwd(p).startswith(str(out))]
    assert not left, f"PX4 instances of the run were left: {left}"


def test_sigterm_mid_flight_lands_and_stops_every_px4(px4_build, tmp_path):
    out = tmp_path / "run"
    code, started, summary, took = stop_mid_flight(
        out, signal.SIGTERM, ["--autopilot", "px4", "--px4-build", str(px4_build.root)], 2, 150.0)
    px4 = [p for p, cmd in started.items() if b"bin/px4" in cmd]
    assert len(px4) == 2, "the run's PX4 instances were not found among its processes"
    assert code == 128 + signal.SIGTERM
    assert summary["stopped"] == "SIGTERM" and summary["extra"]["all_landed"]
    assert took < 120.0
    left = [p for p in started if alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left


@pytest.mark.timeout(400)
def test_secure_agent_restarted_mid_migration_keeps_its_slot_on_real_px4(px4_build, tmp_path):
    """Issue 24 on real PX4 (where it was found): with security on, an agent SIGKILLed during a
    `migrate 1,0` sent in flight (its vehicle goes to PX4 Hold) and restarted 3 s later flies the
    running command within 1 s of its bus opening and is back within 2 m of its place in the
    flock within 10 s, and no farther than 3 m from it for the rest of the flight (SIH truth: the
    3-vehicle formation itself breathes by ~1 m, a split is 25 m); no agent refuses a command
    (tests/secure_restart.py)."""
    opts = SwarmOptions(vehicles=3, duration_s=75.0, out_dir=tmp_path, plots=False, secure=True,
                        autopilot="px4", px4_build=px4_build.root)
    restart_mid_migration_and_check(opts, k=1)


def _all_pids() -> list[int]:
    return [int(e) for e in os.listdir("/proc") if e.isdigit()]


def _cwd(pid: int) -> str:
    try:
        return os.readlink(f"/proc/{pid}/cwd")
    except OSError:
        return ""
