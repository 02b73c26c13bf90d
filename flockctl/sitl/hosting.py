"""How a SITL swarm is hosted on the machine it runs on, and whether the machine kept up.

``plan_hosting`` chooses how many agents each agent process hosts (``flockctl swarm
--agents-per-process``) from the machine's cores and a cost model fitted to measurements
(docs/performance.md, "Sizing a SITL swarm to its host"):

    cpu_cores = n * (AGENT_CORE + AGENT_PAIR_CORE * n) + processes * PROCESS_CORE + vehicles

plus ``n * PX4_CORE`` on real PX4 SITL (SIH paces itself to wall time; sim_bridge's own cost is
in the agent terms, as measured). One agent a process (as on vehicles) is kept while the
prediction stays within ``TARGET_SHARE`` of the machine; beyond it, one process per core (the
agents of a process share one event loop and one core: more processes than cores only add
process costs), unless that saves less than ``MIN_SAVING`` (real PX4: the vehicles dominate).
A requested layout predicted above ``REFUSE_SHARE`` is refused (unless overridden); a layout
above ``TARGET_SHARE`` is flown with a warning.

``host_health`` reads the agents' flight records after a run: the control loop's rate and the
neighbours' delays while flocking, and says when the host could not keep up.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: cores per hosted agent (its tick, publishing, its vehicle's share of sim_bridge), and per
#: agent per flock member (the table, the receive path); fitted to the quiet-hour figures of
#: docs/performance.md: N = 50 at 25 a process 34 % of 2 cores, 1 a process 79 %; N = 100 at
#: 50 a process 83 %
AGENT_CORE = 0.0095
AGENT_PAIR_CORE = 0.000067
#: cores per agent process beyond its agents (an interpreter, a Zenoh session's threads)
PROCESS_CORE = 0.019
PX4_CORE = 0.16  # one idle PX4 SIH instance (docs/px4_sitl.md)
TARGET_SHARE = 0.40
REFUSE_SHARE = 0.75
MIN_SAVING = 0.2
#: what "kept up" means (docs/agent.md): the loop at >= this share of its rate, neighbours'
#: states no later than this at the 99th percentile
LOOP_RATE_SHARE = 0.9
DELAY_P99_S = 0.3


@dataclass(frozen=True)
class HostingPlan:
    vehicles: int
    agents_per_process: int
    processes: int
    cores: int
    predicted_cores: float
    requested: bool
    verdict: str  # "ok" | "warn" | "refuse"
    reason: str = ""

    @property
    def predicted_share(self) -> float:
        return self.predicted_cores / self.cores

    def describe(self) -> str:
        how = "as asked" if self.requested else "chosen for this host"
        text = (f"hosting: {self.vehicles} agents, {self.agents_per_process} a process "
                f"({self.processes} process{'es' if self.processes != 1 else ''}, {how}); "
                f"predicted {100 * self.predicted_share:.0f} % of {self.cores} cores")
        return text + (f": {self.reason}" if self.reason else "")


def predicted_cores(n: int, per_process: int, autopilot: str = "sim_bridge") -> float:
    """The cost model above, in cores."""
    processes = math.ceil(n / per_process)
    vehicles = n * PX4_CORE if autopilot == "px4" else 0.0
    return n * (AGENT_CORE + AGENT_PAIR_CORE * n) + processes * PROCESS_CORE + vehicles


def plan_hosting(n: int, *, cores: int | None = None, requested: int | None = None,
                 autopilot: str = "sim_bridge", allow_overload: bool = False) -> HostingPlan:
    """How to host ``n`` agents on ``cores`` (default: the cores this process may run on)."""
    cores = cores or len(os.sched_getaffinity(0))
    budget, refuse = TARGET_SHARE * cores, REFUSE_SHARE * cores
    if requested is not None:
        k = requested
        cost = predicted_cores(n, k, autopilot)
        if cost > refuse and not allow_overload:
            best = _best(n, cores, autopilot)
            return HostingPlan(n, k, math.ceil(n / k), cores, cost, True, "refuse",
                               f"it cannot hold real time here (the agents' states would arrive "
                               f"late, docs/performance.md); use --agents-per-process {best} "
                               f"({100 * predicted_cores(n, best, autopilot) / cores:.0f} %), or "
                               "--allow-overload to fly it anyway")
        verdict = "warn" if cost > budget else "ok"
        reason = "above the share that holds real time: states may arrive late" if cost > budget else ""
        return HostingPlan(n, k, math.ceil(n / k), cores, cost, True, verdict, reason)
    k = _best(n, cores, autopilot)
    cost = predicted_cores(n, k, autopilot)
    reason = ""
    verdict = "ok"
    if cost > budget:
        verdict = "warn"
        reason = ("more than the share of this host that holds real time; states may arrive "
                  "late (the summary says whether they did)")
    return HostingPlan(n, k, math.ceil(n / k), cores, cost, False, verdict, reason)


def _best(n: int, cores: int, autopilot: str) -> int:
    """One agent a process if that fits the budget, else one process per core if that saves
    enough, else one agent a process."""
    one = predicted_cores(n, 1, autopilot)
    if one <= TARGET_SHARE * cores:
        return 1
    k = math.ceil(n / cores)
    return k if predicted_cores(n, k, autopilot) <= (1.0 - MIN_SAVING) * one else 1


@dataclass(frozen=True)
class HostHealth:
    """What the agents' own records say about the host (flocking rows only)."""

    loop_rate_hz_min: float
    loop_rate_hz_median: float
    nbr_delay_median_s: float
    nbr_delay_p99_s: float
    control_rate_hz: float
    degraded: bool
    findings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"loop_rate_hz_min": self.loop_rate_hz_min,
                "loop_rate_hz_median": self.loop_rate_hz_median,
                "nbr_delay_median_s": self.nbr_delay_median_s,
                "nbr_delay_p99_s": self.nbr_delay_p99_s, "control_rate_hz": self.control_rate_hz,
                "degraded": self.degraded, "findings": list(self.findings)}


def host_health(records_dir: Path, control_rate_hz: float) -> HostHealth | None:
    """The loop rates and neighbour delays in ``records_dir``'s flight records (``agent_*.csv``)
    while flocking; None when no record has a flocking row."""
    from flockctl.agent.record import read_record

    rates, delays = [], []
    for path in sorted(Path(records_dir).glob("agent_*.csv")):
        try:
            rec = read_record(path)
        except (OSError, ValueError, KeyError):
            continue
        flocking = np.array([s == "FLOCKING" for s in rec["state"]], dtype=bool)
        wall = rec["wall_s"][flocking]
        if wall.size < 10:
            continue
        span = float(wall[-1] - wall[0])
        if span > 0:
            rates.append((wall.size - 1) / span)
        d = rec["nbr_delay_s"][flocking]
        delays.append(d[np.isfinite(d)])
    if not rates:
        return None
    d = np.concatenate(delays) if delays else np.zeros(0)
    med, p99 = (float(np.median(d)), float(np.quantile(d, 0.99))) if d.size else (math.nan, math.nan)
    findings = []
    if min(rates) < LOOP_RATE_SHARE * control_rate_hz:
        findings.append(f"agent loops at {min(rates):.1f} Hz (slowest; median "
                        f"{float(np.median(rates)):.1f}) of {control_rate_hz:g} Hz")
    if d.size and p99 > DELAY_P99_S:
        findings.append(f"neighbours' states {1000 * med:.0f} ms late (median), "
                        f"{1000 * p99:.0f} ms at the 99th percentile")
    return HostHealth(min(rates), float(np.median(rates)), med, p99, control_rate_hz,
                      bool(findings), findings)
