"""One short chaos run end to end (issue 11, "Chaos, with figures"): `flockctl swarm --secure
--faults` with a `[[hostile]]` table - a keyless Zenoh client sending garbage, NaN states, an
impersonated id and forged (unsigned / wrongly signed) commands and epochs - on 3 real agents
flying sim_bridge. The run writes its chaos report; the forged commands change nothing.
Real time: 12 s of flocking, about 45-70 s wall on a loaded 2-core machine; margins generous.
"""

from __future__ import annotations

import asyncio
import json

import pytest

from flockctl.swarm import SwarmOptions, run_swarm

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

FAULTS = """
[[hostile]]
t_flock = 2.0
duration_s = 6.0
rate_hz = 10.0
impersonate = 0
near = 1
"""


def test_hostile_node_changes_nothing_and_the_report_is_written(tmp_path):
    faults = tmp_path / "hostile.toml"
    faults.write_text(FAULTS)
    out = tmp_path / "run"
    opts = SwarmOptions(vehicles=3, duration_s=12.0, out_dir=out, plots=False, secure=True,
                        record=False, faults=str(faults))
    summary = asyncio.run(run_swarm(opts))
    rep = json.loads((out / "report.json").read_text())
    assert (out / "report.md").read_text().startswith("# chaos report")
    sent = rep["hostile_sent"][0]
    assert sent["forged_command"] >= 30 and sent["wrong_key"] >= 30 and sent["nan"] >= 10, sent
    must = rep["must_hold"]
    assert must["a forged command changes nothing"] == "PASS", rep["forged"]
    assert must["zero pairs under 0.5 m"] == "PASS", rep["close_pairs"]
    assert must["no non-finite or over-bound setpoint received"] == "PASS", rep["setpoints"]
    assert must["every surviving vehicle landed"] == "PASS", rep["landing"]
    assert must["a restarted agent rejoins within 5 s"] == "n/a"
    bad = rep["bad_inputs"]
    assert bad["agents_reporting"] == 3
    assert bad["rejected"].get("auth", 0) > 50 and sum(bad["invalid"].values()) > 50, bad
    assert rep["setpoints"]["per_vehicle"].keys() == {"0", "1", "2"}
    assert summary["ok"], summary.get("extra", {}).get("chaos")
