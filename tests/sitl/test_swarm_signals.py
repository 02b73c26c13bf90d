"""Stopping a swarm stops all of it: SIGTERM / SIGHUP mid-flight land the flock, stop every
process the run started, and exit with 128 + the signal (flockctl/cli_fleet.py)."""

from __future__ import annotations

import os
import signal

import pytest
from proctree import alive, stop_mid_flight

pytestmark = pytest.mark.slow


@pytest.mark.realtime
def test_sigterm_mid_flight_lands_and_stops_everything(tmp_path):
    out = tmp_path / "run"
    code, started, summary, took = stop_mid_flight(out, signal.SIGTERM, [], 3, 120.0)
    assert len(started) >= 4  # sim_bridge and three agents
    assert code == 128 + signal.SIGTERM
    assert summary["stopped"] == "SIGTERM" and summary["ok"] is False
    assert summary["extra"]["all_landed"], summary["extra"]["landed"]
    assert took < 90.0
    left = [p for p in started if alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left
