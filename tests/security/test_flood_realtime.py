"""A forged-state flood against a secure SITL swarm, in real time (issue 27, item 6).

Six real agent processes fly sim_bridge through the runner's Zenoh router; a stranger's client
puts 7,000 states a second for 8 s, each sealed with a swarm key that is not the swarm's
(``benchmarks/bench_flood.py --secure --forge mac``). Before this work the same attack slowed
every agent's loop to 12.3-15.3 Hz and its memory grew ~30 MB for good. Must hold: every agent's
loop >= 19 Hz through the flood, no fake neighbour known, every agent back within 10 % of its
resident memory before the flood, the flock landed. Real time only shows it (about 50 s).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.realtime, pytest.mark.timeout(240)]

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_flood.py"


def test_a_forged_state_flood_neither_slows_the_loop_nor_keeps_memory(tmp_path):
    out = tmp_path / "flood"
    r = subprocess.run([sys.executable, str(BENCH), "--vehicles", "6", "--secure", "--forge", "mac",
                        "--rate", "7000", "--baseline-s", "5", "--flood-s", "8", "--after-s", "8",
                        "--out", str(out)], capture_output=True, text=True, timeout=220)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads((out / "flood.json").read_text())
    assert res["rate_msgs_s"] > 6000, res  # the flooder kept its rate
    assert res["flood"]["loop_hz_min"] >= 19.0, res["flood"]
    assert res["flood"]["neighbours_known_max"] <= 5, res["flood"]
    rss = res["rss_mb"]
    for before, after in zip(rss["before"], rss["after"]):
        assert after <= 1.10 * before, rss
