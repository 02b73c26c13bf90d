"""The end-to-end latency benchmark runs and measures something sane (benchmarks/bench_latency.py).

Real processes: sim_bridge, one `flockctl agent`, Zenoh over tcp/127.0.0.1 (router in the test,
no multicast), MAVLink over loopback UDP through the benchmark's tap. Five trials at 20 Hz, no
baseline session, no background: about 15 s here. Bounds are loose on purpose (a loaded 2-core
machine): the figures themselves belong to docs/performance.md, not to a timed test.
"""

from __future__ import annotations

import asyncio
import importlib.util
import math
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180), pytest.mark.realtime]  # real processes, real time

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_latency.py"


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_latency", BENCH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses resolve their module by name
    spec.loader.exec_module(mod)
    return mod


async def test_bench_latency_five_trials(tmp_path):
    bench = load_bench()
    async with asyncio.timeout(150):
        phases = await bench.run(trials=5, seed=3, baseline=False, background=False, out=tmp_path)
    assert [ph.name for ph in phases] == ["20 Hz"]
    ph = phases[0]
    assert len(ph.trials) == 5
    lat = [t.latency_s for t in ph.trials]
    assert all(math.isfinite(x) for x in lat), lat  # every trial detected
    assert all(0.0 < x < 0.5 for x in lat), lat
    # every detection is explained by the flight record: the detected setpoint is the command
    # of the agent's first guard tick, or (rarely, on a loaded machine) that command was
    # superseded in the link before it was sent and the next guard tick's is
    rc = ph.record_checks
    assert rc["unexplained"] == 0, rc
    assert rc["setpoint_matches_tick"] + rc["superseded_in_link"] == 5, rc
    assert rc["setpoint_matches_tick"] >= 3, rc
    # the first change is the safety layer's acceleration bound, not noise
    jumps = [t.jump_m_s for t in ph.trials]
    assert all(abs(j - ph.expected_step_m_s) < 0.02 for j in jumps), jumps
    assert ph.threshold_m_s < ph.expected_step_m_s
    d = ph.decomposition
    assert len(d["publish_to_tick_start_s"]) == 5
    for pub_tick, tick_wire, total in zip(d["publish_to_tick_start_s"], d["tick_start_to_wire_s"], lat):
        assert pub_tick > 0 and tick_wire > -0.001 and abs(pub_tick + tick_wire - total) < 1e-6
    assert ph.transport_s and 0 < min(ph.transport_s) < 0.1
    assert 18.0 < ph.wire_rate_hz < 22.0
    mem = ph.agent_mem_mb
    assert ph.agent_cpu_pct > 0 and mem["VmRSS"] > 10 and mem["VmHWM"] >= mem["VmRSS"]
    assert (tmp_path / "rate20" / "trials.json").exists()
