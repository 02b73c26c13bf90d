"""One swarm served by two sim_bridges (--first-id ranges): agents fly vehicles of both bridges,
as a swarm split across machines (in lockstep: the two bridges built from the command lines their
processes would get, on the run's virtual clock)."""

import json

import numpy as np
import pytest

from flockctl.swarm import Swarm, SwarmOptions, run_flight, run_swarm

pytestmark = pytest.mark.timeout(240)


def test_two_bridges_one_swarm(tmp_path):
    opts = SwarmOptions(vehicles=4, bridges=2, duration_s=20.0, out_dir=tmp_path, plots=False,
                        lockstep=True)
    summary = run_flight(opts, run_swarm(opts))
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


def _dgram(seq, t, ids, part=0, parts=1):
    vs = [{"id": i, "sysid": i + 1, "pos_enu_m": [float(i), t, 0.0], "vel_enu_m_s": [0.0, 0.0, 0.0],
           "armed": False, "landed_state": 1, "mode": "HOLD"} for i in ids]
    return json.dumps({"type": "truth", "seq": seq, "t_s": t, "part": part, "parts": parts,
                       "vehicles": vs}).encode()


def test_truth_recorder_combines_the_latest_of_each_bridge():
    from flockctl.swarm import TruthRecorder

    rec = TruthRecorder(4)
    a, b = ("127.0.0.1", 1), ("127.0.0.1", 2)
    rec.datagram_received(_dgram(7, 1.0, [0, 1]), a)
    assert rec.wall == []  # bridge b not heard yet: no full sample
    rec.datagram_received(_dgram(3, 0.98, [2], part=0, parts=2), b)  # b: a snapshot in two parts
    assert rec.wall == []
    rec.datagram_received(_dgram(3, 0.98, [3], part=1, parts=2), b)
    assert len(rec.wall) == 1 and rec.sim_t == [1.0]  # the first bridge's clock
    np.testing.assert_array_equal(rec.pos[-1][:, 0], [0, 1, 2, 3])
    rec.datagram_received(_dgram(8, 1.02, [0, 1]), a)  # a moves on: combined with b's latest
    assert len(rec.wall) == 2 and rec.pos[-1][0, 1] == 1.02 and rec.pos[-1][3, 1] == 0.98


def test_truth_recorder_one_bridge_as_before():
    from flockctl.swarm import TruthRecorder

    rec = TruthRecorder(3)
    a = ("127.0.0.1", 1)
    rec.datagram_received(_dgram(1, 0.5, [0, 1], part=0, parts=2), a)
    assert rec.wall == []
    rec.datagram_received(_dgram(1, 0.5, [2], part=1, parts=2), a)
    assert len(rec.wall) == 1 and rec.sim_t == [0.5]
