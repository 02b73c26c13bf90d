"""How ``flockctl swarm`` hosts its agents on this machine, and whether the machine kept up
(flockctl/sitl/hosting.py)."""

from __future__ import annotations

import numpy as np
import pytest

from flockctl.agent.record import FlightRecorder
from flockctl.errors import ConfigError
from flockctl.sitl.hosting import REFUSE_SHARE, TARGET_SHARE, host_health, plan_hosting, predicted_cores
from flockctl.swarm import Swarm, SwarmOptions


def test_small_swarms_keep_one_agent_a_process_as_on_vehicles():
    plan = plan_hosting(10, cores=2)
    assert plan.agents_per_process == 1 and plan.verdict == "ok" and not plan.requested
    assert "10 agents, 1 a process" in plan.describe() and "chosen for this host" in plan.describe()


def test_a_swarm_too_large_for_one_a_process_gets_one_process_per_core():
    # docs/performance.md: N = 50 held real time at 25 a process (34 %), not at 1 (79 %)
    plan = plan_hosting(50, cores=2)
    assert plan.agents_per_process == 25 and plan.processes == 2 and plan.verdict == "ok"
    assert plan.predicted_share == pytest.approx(0.34, abs=0.03)
    assert plan_hosting(50, cores=8).agents_per_process == 1  # a bigger host: as on vehicles


def test_a_requested_layout_that_cannot_hold_real_time_is_refused_with_the_way_out():
    plan = plan_hosting(50, cores=2, requested=1)
    assert plan.verdict == "refuse" and plan.predicted_share > REFUSE_SHARE
    assert "--agents-per-process 25" in plan.reason and "--allow-overload" in plan.reason
    assert plan_hosting(50, cores=2, requested=1, allow_overload=True).verdict == "warn"
    with pytest.raises(ConfigError, match="cannot hold real time"):
        Swarm(SwarmOptions(vehicles=50, agents_per_process=1))
    assert Swarm(SwarmOptions(vehicles=50)).hosting.agents_per_process >= 2


def test_real_px4_vehicles_dominate_so_hosting_stays_one_a_process():
    plan = plan_hosting(6, cores=2, autopilot="px4")
    assert plan.agents_per_process == 1 and plan.verdict == "warn"  # 6 SIH instances: ~1 core
    assert predicted_cores(6, 1, "px4") > TARGET_SHARE * 2


@pytest.mark.parametrize("n", [1, 2, 7, 20, 50, 100, 200])
def test_the_cost_model_falls_with_hosting_and_rises_with_the_flock(n):
    assert predicted_cores(n, n) <= predicted_cores(n, 1)
    assert predicted_cores(n + 1, 1) > predicted_cores(n, 1)
    assert 1 <= plan_hosting(n, cores=2).agents_per_process <= n


def _record(path, rate_hz: float, delay_s: float, seconds: float = 5.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    with FlightRecorder(path) as rec:
        t = 1.0e9
        for k in range(int(seconds * rate_hz)):
            state = "READY" if k < 5 else "FLOCKING"
            rec.write(wall_s=t, state=state, nbr_delay_s=delay_s * (1 + 0.1 * rng.random()))
            t += 1.0 / rate_hz


def test_host_health_from_the_agents_records(tmp_path):
    _record(tmp_path / "agent_0.csv", 20.0, 0.05)
    _record(tmp_path / "agent_1.csv", 20.0, 0.06, seed=1)
    ok = host_health(tmp_path, 20.0)
    assert ok is not None and not ok.degraded and ok.findings == []
    assert ok.loop_rate_hz_min == pytest.approx(20.0, rel=0.01)
    _record(tmp_path / "agent_2.csv", 13.0, 1.2, seed=2)  # a starved agent, late states
    bad = host_health(tmp_path, 20.0)
    assert bad.degraded and bad.loop_rate_hz_min == pytest.approx(13.0, rel=0.01)
    assert any("13.0 Hz" in f for f in bad.findings) and any("99th" in f for f in bad.findings)
    assert host_health(tmp_path / "none", 20.0) is None
