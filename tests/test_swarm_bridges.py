"""One swarm served by two sim_bridge processes (--first-id ranges): agents fly vehicles of both
bridges over real MAVLink/UDP and real Zenoh on loopback, as a swarm split across machines."""

import asyncio
import json

import numpy as np
import pytest

from flockctl.swarm import Swarm, SwarmOptions, run_swarm

pytestmark = pytest.mark.timeout(240)


def test_two_bridges_one_swarm(tmp_path):
    opts = SwarmOptions(vehicles=4, bridges=2, duration_s=20.0, out_dir=tmp_path, plots=False)
    summary = asyncio.run(run_swarm(opts))
    assert summary["ok"], summary["extra"]
    # each bridge served its own range of the swarm's ids, spawned where one bridge would have
    spawn = np.array(json.loads((tmp_path / "spawn.json").read_text()))
    parts = [np.array(json.loads((tmp_path / f"spawn_{k}.json").read_text())) for k in (0, 1)]
    np.testing.assert_array_equal(np.concatenate(parts), spawn)
    r = summary["results"]
    assert r["min_separation_m"] >= 0.5
    assert r["gamma_final"] > 0.5  # the four flocked together across the two bridges


def test_bridges_option_checked():
    with pytest.raises(ValueError):
        SwarmOptions(vehicles=2, bridges=3)
    with pytest.raises(ValueError):
        SwarmOptions(vehicles=4, bridges=2, faults="f.toml")
    assert Swarm  # the class the CLI's --bridges reaches
