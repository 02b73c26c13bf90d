"""``[sitl]`` in the swarm file and what real PX4 refuses up front (no PX4 needed)."""

from __future__ import annotations

import pytest

from flockctl.agent import load_agent_config
from flockctl.errors import ConfigError
from flockctl.sitl.px4 import px4_failure
from flockctl.swarm import SwarmOptions, _refuse_on_px4
from flockctl.swarm_events import parse_fault_plan


def test_sitl_section_is_read_and_its_build_is_relative_to_the_file(tmp_path):
    f = tmp_path / "swarm.toml"
    f.write_text('[sitl]\nautopilot = "px4"\npx4_build = "px4/build"\n'
                 "px4_params = { COM_OF_LOSS_T = 1.0, MIS_TAKEOFF_ALT = 4 }\n")
    sitl = load_agent_config(f).sitl
    assert sitl.autopilot == "px4"
    assert sitl.px4_build == str(tmp_path / "px4" / "build")
    assert sitl.px4_params == {"COM_OF_LOSS_T": 1.0, "MIS_TAKEOFF_ALT": 4}
    assert load_agent_config(None).sitl.autopilot == "sim_bridge"


@pytest.mark.parametrize("body, key", [
    ('autopilot = "ardupilot"', "sitl.autopilot"),
    ('px4_params = { lower = 1 }', "sitl.px4_params"),
    ('px4_params = { COM_OF_LOSS_T = "one" }', "sitl.px4_params"),
    ('px4_params = { COM_OF_LOSS_T = nan }', "sitl.px4_params"),
    ("speed = 3", "sitl.speed"),
])
def test_bad_sitl_values_name_the_key_and_the_file(tmp_path, body, key):
    f = tmp_path / "swarm.toml"
    f.write_text(f"[sitl]\n{body}\n")
    with pytest.raises(ConfigError) as exc:
        load_agent_config(f)
    assert exc.value.key == key and str(f) in str(exc.value)


def test_px4_failure_maps_what_px4_can_inject_and_names_what_it_cannot():
    assert px4_failure({"gps": "lost"}) == [("gps", "off")]
    assert px4_failure({"gps": "ok", "motor_failure": True}) == [("gps", "ok"), ("motor", "off")]
    with pytest.raises(ValueError, match="gps = 'degraded'"):
        px4_failure({"gps": "degraded"})
    with pytest.raises(ValueError, match="api_loss"):
        px4_failure({"api_loss": 0.2})


def test_what_only_sim_bridge_does_is_refused_before_anything_starts():
    plan = parse_fault_plan({"event": [{"t_flock": 5.0, "vehicles": [1], "api_cut": True},
                                       {"t": 3.0, "vehicles": [0], "gps": "lost"}]}, 3)
    opts = SwarmOptions(vehicles=3, packet_loss=0.1, autopilot="px4")
    with pytest.raises(ValueError) as exc:
        _refuse_on_px4(opts, plan)
    text = str(exc.value)
    assert "--packet-loss" in text and "api_cut" in text and "timed by t" in text
    _refuse_on_px4(SwarmOptions(vehicles=3, autopilot="px4"),
                   parse_fault_plan({"event": [{"t_flock": 5.0, "gps": "lost"}]}, 3))
    with pytest.raises(ValueError, match="autopilot"):
        SwarmOptions(autopilot="gazebo")
