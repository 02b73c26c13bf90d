"""A dead agent's vehicle at the ground station on real PX4 v1.16 SITL (issue 24, finding 3):
the sim_bridge test (tests/gcs/test_lost_vehicle.py) on 3 real PX4 instances (SIH), the run's
ground station hearing their GCS links on UDP 14550 (PX4's, machine-wide: skipped while another
program holds it). Needs FLOCKCTL_PX4_BUILD. Agent 1 is killed in
flight (SIGKILL: no chance to land): its vehicle holds (PX4 Hold after the offboard loss), the
station lists it as LOST with its mode (not absent), ``flockctl gcs status`` says so, and
``flockctl gcs land --vehicle 2`` lands it over its own MAVLink link (COMMAND_LONG NAV_LAND,
PX4's COMMAND_ACK), judged on sim_bridge's ground truth: landed and disarmed, while the other
two fly on; judged on SIH's truth. Real time: about a minute and a half.
"""

from __future__ import annotations

import socket

import pytest
from lost_vehicle import free_port, lose_and_land

from flockctl.sitl.px4 import GCS_REMOTE
from flockctl.swarm import SwarmOptions

pytestmark = [pytest.mark.slow, pytest.mark.px4, pytest.mark.timeout(360)]


def test_on_px4_killed_agents_vehicle_is_lost_and_landed_from_the_station(px4_build, tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", GCS_REMOTE))
        except OSError as exc:
            pytest.skip(f"UDP {GCS_REMOTE} (PX4's GCS port) is held by another program: {exc}")
    lose_and_land(SwarmOptions(vehicles=3, duration_s=40.0, out_dir=tmp_path / "swarm",
                               plots=False, monitor=f"127.0.0.1:{free_port()}", seed=11,
                               autopilot="px4", px4_build=px4_build.root))
