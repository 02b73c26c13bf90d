"""The MAVSDK backend on real PX4 (issue 29): ``flockctl swarm --autopilot px4 --link mavsdk``,
every agent enters OFFBOARD and the flock lands. (The pymavlink backend flies the same swarm in
test_px4_swarm.py: the real-PX4 lane flies each backend once.)

Real time (about 60-80 s); needs FLOCKCTL_PX4_BUILD (``.ci/run`` sets it)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.px4, pytest.mark.slow]


def _messages(path) -> list[str]:
    out = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            out.append(json.loads(line).get("msg", ""))
        except ValueError:
            continue
    return out


def test_mavsdk_agents_all_enter_offboard_on_real_px4(px4_build, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "flockctl", "swarm", "--autopilot", "px4", "--px4-build",
           str(px4_build.root), "--vehicles", "3", "--link", "mavsdk", "--duration", "20",
           "--no-plots", "--no-status", "--out", str(out)]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    logs = {i: _messages(out / "logs" / f"agent_{i}.jsonl") for i in range(3)}
    entered = [i for i, msgs in logs.items()
               if any("ENTERING -> READY on OFFBOARD" in m for m in msgs)]  # fmt: skip
    assert entered == [0, 1, 2], {i: [m for m in msgs if " -> " in m] for i, msgs in logs.items()}
    assert not any("NO_SETPOINT_SET" in m for msgs in logs.values() for m in msgs)
    x = json.loads((out / "summary.json").read_text())["extra"]
    assert x["all_landed"] and x["landed"] == [0, 1, 2]
    assert all(codes == [0] for codes in x["agent_exit_codes"].values()), x["agent_exit_codes"]
