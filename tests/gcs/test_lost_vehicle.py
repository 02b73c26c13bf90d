"""A dead agent's vehicle at the ground station, end to end (issue 24, finding 3): 3 sim_bridge
vehicles flown by 3 real agent processes over real Zenoh and MAVLink/UDP, the run's ground
station (``Swarm`` with ``monitor``) hearing the vehicles' GCS links. Agent 1 is killed in
flight (SIGKILL: no chance to land): its vehicle holds (PX4 Hold after the offboard loss), the
station lists it as LOST with its mode (not absent), ``flockctl gcs status`` says so, and
``flockctl gcs land --vehicle 2`` lands it over its own MAVLink link (COMMAND_LONG NAV_LAND,
PX4's COMMAND_ACK), judged on sim_bridge's ground truth: landed and disarmed, while the other
two fly on. Real time: about a minute.
"""

from __future__ import annotations

import pytest
from lost_vehicle import free_port, lose_and_land

from flockctl.swarm import SwarmOptions

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.mark.realtime
def test_killed_agents_vehicle_is_lost_and_landed_from_the_station(tmp_path):
    lose_and_land(SwarmOptions(vehicles=3, duration_s=40.0, out_dir=tmp_path / "swarm", plots=False,
                               monitor=f"127.0.0.1:{free_port()}", seed=11))
