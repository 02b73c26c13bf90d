"""Real PX4 SITL instances from a build folder (flockctl/sitl/px4.py): start, truth, stop.

Needs FLOCKCTL_PX4_BUILD (``.ci/run`` sets it from the shared build); skipped where unset."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from flockctl.errors import ConfigError
from flockctl.frames import Datum
from flockctl.sitl.px4 import MAX_INSTANCES, Px4Build, Px4Fleet, Px4Truth, homes_from_spawn

DATUM = Datum(47.397742, 8.545594, 488.0)
pytestmark = pytest.mark.px4


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purposes (its parent has not reaped it yet)
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(") ", 1)[1][0] != "Z"


def test_not_a_build_folder_is_refused_with_what_is_missing(tmp_path):
    with pytest.raises(ConfigError, match="no executable bin/px4"):
        Px4Build.at(tmp_path)
    with pytest.raises(ConfigError, match="does not exist"):
        Px4Build.at(tmp_path / "nope")


def test_more_instances_than_px4_can_tell_apart_are_refused(px4_build, tmp_path):
    homes = homes_from_spawn(np.zeros((MAX_INSTANCES + 1, 2)), DATUM)
    with pytest.raises(ConfigError, match="14549"):
        Px4Fleet(px4_build, homes, tmp_path)


async def test_two_instances_start_at_their_homes_and_stop_by_pid(px4_build, tmp_path):
    spawn = np.array([[0.0, 0.0], [4.0, 0.0]])
    fleet = Px4Fleet(px4_build, homes_from_spawn(spawn, DATUM), tmp_path,
                     params={"MIS_TAKEOFF_ALT": 4.0})
    async with fleet:
        pids = fleet.pids
        assert all(_alive(p) for p in pids)
        assert (tmp_path / "0" / "out.log").read_bytes().count(b"Ready for takeoff!") == 1
        async with Px4Truth(2, DATUM) as truth:
            snap = None
            for _ in range(50):
                snap = truth.snapshot()
                if snap is not None:
                    break
                await asyncio.sleep(0.1)
            assert snap is not None, "no SIH ground truth within 5 s"
            # vehicle faults over the runner's own link (the SIH display link), with answers
            assert "accepted" in await truth.vehicle_fault(1, "motor", "off")
            assert truth.snapshot()[1]["motor_failed"] and not truth.snapshot()[0]["motor_failed"]
            gps = await truth.vehicle_fault(0, "gps", "off")
            assert "SIM_GPS_USED = 0" in gps or "accepted" in gps, gps
            assert await truth.set_param(0, "MIS_TAKEOFF_ALT", 3.5) == pytest.approx(3.5)
    assert not any(_alive(p) for p in pids)
    pos = np.array([v["pos_enu_m"] for v in snap])
    # SIH's home is a float32 parameter: ~0.15 m from the given one, the same for both
    assert np.all(np.abs(pos[:, :2] - spawn) < 0.3)
    assert abs(np.linalg.norm(pos[1, :2] - pos[0, :2]) - 4.0) < 0.05
    assert [v["landed_state"] for v in snap] == [1, 1]
    assert [v["armed"] for v in snap] == [False, False]
    assert all(v["mode"] != "UNKNOWN" for v in snap)


def test_a_killed_owner_takes_its_instances_with_it(px4_build, tmp_path):
    """SIGKILL of the process that started PX4 (no handler can run): the parent-death signal
    stops every instance."""
    code = textwrap.dedent(f"""
        import asyncio, sys
        import numpy as np
        from flockctl.frames import Datum
        from flockctl.sitl.px4 import Px4Build, Px4Fleet, homes_from_spawn
        async def main():
            homes = homes_from_spawn(np.array([[0.0, 0.0], [4.0, 0.0]]), Datum(47.397742, 8.545594, 488.0))
            async with Px4Fleet(Px4Build.at({str(px4_build.root)!r}), homes, {str(tmp_path)!r}) as f:
                print(" ".join(map(str, f.pids)), flush=True)
                await asyncio.sleep(60)
        asyncio.run(main())
    """)
    owner = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        line = owner.stdout.readline()
        pids = [int(p) for p in line.split()]
        assert len(pids) == 2 and all(_alive(p) for p in pids), line
    finally:
        owner.send_signal(signal.SIGKILL)
        owner.wait(10)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.2)
    left = [p for p in pids if _alive(p)]
    for p in left:  # never leave one flying: stop it by its PID, then fail
        os.kill(p, signal.SIGKILL)
    assert not left, f"PX4 instances outlived their owner: {left}"
