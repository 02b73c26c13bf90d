"""SITL swarm scaling: CPU and memory per agent process, and the largest N that `flockctl swarm`
holds at real time on this machine.

    python benchmarks/bench_swarm.py [--sizes 10,20,30,40,50] [--duration 30] [--out DIR]

For each N it flies the real thing (``flockctl.swarm.Swarm``: sim_bridge, N ``flockctl agent``
processes over Zenoh and MAVLink, the field law), samples every process's CPU time and resident
memory from ``/proc`` over the flocking window, and reads the agents' flight records afterwards.

"Holds real time" means, over the flocking window, all of:

- every agent ticks at >= 95 % of its control rate (20 Hz by default);
- the 99th percentile of the gaps between an agent's ticks is <= 2 control periods, and no gap
  reaches 0.5 s (half of PX4's default offboard-loss timeout COM_OF_LOSS_T = 1 s);
- the neighbours' references an agent flies on are <= 0.25 s old at the 99th percentile;
- every agent stays FLOCKING throughout, and every vehicle lands at the end;
- sim_bridge's physics keeps wall-clock time (ground-truth time / wall time >= 0.98).

The baseline is the first case of the same run: per-agent CPU and memory are quoted as ratios
to it. ``--agents-per-process K`` hosts K agents in each agent process (each its own link and Zenoh
session, one event loop): per-agent CPU and memory are then the process's divided by K.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import logging
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flockctl.agent.record import read_record
from flockctl.swarm import Swarm, SwarmOptions

CLK_TCK = os.sysconf("SC_CLK_TCK")
GAP_LIMIT_S = 0.5
DELAY_LIMIT_S = 0.25


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a process, in seconds (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15 of stat(5)


def proc_mem_mb(pid: int) -> tuple[float, float] | None:
    """(VmRSS, VmHWM) in MB."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            kv = dict(line.split(":", 1) for line in fh if ":" in line)
    except OSError:
        return None
    return int(kv["VmRSS"].split()[0]) / 1024, int(kv["VmHWM"].split()[0]) / 1024


def machine_busy_s() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine, all cores, from /proc/stat."""
    with open("/proc/stat") as fh:
        vals = [int(v) for v in fh.readline().split()[1:]]
    idle = vals[3] + vals[4]  # idle + iowait
    return (sum(vals) - idle) / CLK_TCK, sum(vals) / CLK_TCK


@dataclass
class Window:
    """CPU and memory over the flocking window."""

    pids: dict[str, int]
    cpu0: dict[str, float] = field(default_factory=dict)
    cpu1: dict[str, float] = field(default_factory=dict)
    rss_mb: dict[str, float] = field(default_factory=dict)
    hwm_mb: dict[str, float] = field(default_factory=dict)
    wall0: float = 0.0
    wall1: float = 0.0
    machine0: tuple[float, float] = (0.0, 0.0)
    machine1: tuple[float, float] = (0.0, 0.0)

    def open(self) -> None:
        self.wall0 = time.monotonic()
        self.machine0 = machine_busy_s()
        self.cpu0 = {k: c for k, p in self.pids.items() if (c := proc_cpu_s(p)) is not None}

    def close(self) -> None:
        self.wall1 = time.monotonic()
        self.machine1 = machine_busy_s()
        self.cpu1 = {k: c for k, p in self.pids.items() if (c := proc_cpu_s(p)) is not None}
        for k, p in self.pids.items():
            if (m := proc_mem_mb(p)) is not None:
                self.rss_mb[k], self.hwm_mb[k] = m

    def cpu_pct(self, key: str) -> float:
        if key not in self.cpu0 or key not in self.cpu1:
            return math.nan
        return 100.0 * (self.cpu1[key] - self.cpu0[key]) / (self.wall1 - self.wall0)

    def machine_pct(self) -> float:
        """Whole machine, percent of all cores."""
        busy = self.machine1[0] - self.machine0[0]
        total = self.machine1[1] - self.machine0[1]
        return 100.0 * busy / total if total > 0 else math.nan


def record_figures(records_dir: Path, n: int, t_from_s: float, t_to_s: float, rate_hz: float) -> dict:
    """Tick rate, tick gaps and neighbour-reference age per agent, over model time [t_from, t_to]."""
    rates, gaps, delays, left = [], [], [], 0
    for i in range(n):
        files = sorted(records_dir.glob(f"agent_{i}*.csv"))
        if not files:
            rates.append(0.0)
            left += 1
            continue
        rec = read_record(files[-1])
        t = rec["t_model_s"]
        sel = np.isfinite(t) & (t >= t_from_s) & (t <= t_to_s)
        states = [s for s, k in zip(rec["state"], sel) if k]
        if not states or any(s != "FLOCKING" for s in states):
            left += 1
        wall = rec["wall_s"][sel]
        if len(wall) < 2:
            rates.append(0.0)
            continue
        rates.append((len(wall) - 1) / (t_to_s - t_from_s))
        gaps.append(np.diff(wall))
        d = rec["nbr_delay_s"][sel]
        delays.append(d[np.isfinite(d)])
    g = np.concatenate(gaps) if gaps else np.array([math.inf])
    d = np.concatenate(delays) if delays else np.array([math.inf])
    return {
        "tick_rate_min_hz": float(min(rates)),
        "tick_rate_median_hz": float(np.median(rates)),
        "tick_gap_p99_s": float(np.percentile(g, 99)),
        "tick_gap_max_s": float(g.max()),
        "nbr_delay_p50_s": float(np.percentile(d, 50)) if d.size else math.nan,
        "nbr_delay_p99_s": float(np.percentile(d, 99)) if d.size else math.nan,
        "agents_left_flocking": left,
        "target_rate_hz": rate_hz,
    }


async def fly_one(n: int, duration_s: float, out: Path, seed: int, relay: bool | None = None,
                  per_process: int = 1) -> dict:
    opts = SwarmOptions(vehicles=n, duration_s=duration_s, out_dir=out, seed=seed, plots=False,
                        relay=relay, agents_per_process=per_process,
                        allow_overload=True)
    t_wall = time.monotonic()
    async with Swarm(opts) as sw:
        started = await sw.start()
        hosted = {p.pid: [i for i, q in sw.procs.items() if q is p] for p in sw.processes()}
        pids = {f"proc_{pid}": pid for pid in hosted}
        pids["sim_bridge"] = sw.bridge.proc.pid
        pids["runner"] = os.getpid()
        win = Window(pids)
        await asyncio.sleep(2.0)  # past t0, into steady flocking
        win.open()
        await sw.fly(duration_s - 2.0)
        win.close()
        landed = await sw.land()
    res, extra = sw.result()
    rate = sw.cfg.agent.control_rate_hz
    rec = record_figures(out / "records", n, 2.0, duration_s - 0.5, rate)
    truth_wall = np.asarray(sw.truth.wall)
    truth_t = np.asarray(sw.truth.sim_t)
    rtf = math.nan
    if len(truth_t) > 10:
        rtf = float((truth_t[-1] - truth_t[0]) / (truth_wall[-1] - truth_wall[0]))
    # per agent: its process's figure shared by the agents it hosts
    agent_cpu = [win.cpu_pct(f"proc_{pid}") / len(ids) for pid, ids in hosted.items() for _ in ids]
    agent_rss = [win.rss_mb.get(f"proc_{pid}", math.nan) / len(ids)
                 for pid, ids in hosted.items() for _ in ids]
    agent_hwm = [win.hwm_mb.get(f"proc_{pid}", math.nan) / len(ids)
                 for pid, ids in hosted.items() for _ in ids]
    t = res.t
    late = t >= max(0.0, duration_s - 10.0)
    disp = res.metrics["velocity_dispersion"][late]
    fig = {
        "vehicles": n,
        "relay": opts.use_relay,
        "agents_per_process": per_process,
        "agent_processes": len(hosted),
        "started": bool(started),
        "all_landed": bool(landed and extra["all_landed"]),
        "crashed_agents": sorted(k for k, v in sw.exit_codes.items() if any(c != 0 for c in v)),
        "agent_cpu_pct_median": float(np.nanmedian(agent_cpu)),
        "agent_cpu_pct_max": float(np.nanmax(agent_cpu)),
        "agent_rss_mb_median": float(np.nanmedian(agent_rss)),
        "agent_hwm_mb_max": float(np.nanmax(agent_hwm)),
        "bridge_cpu_pct": win.cpu_pct("sim_bridge"),
        "bridge_rss_mb": win.rss_mb.get("sim_bridge", math.nan),
        "runner_cpu_pct": win.cpu_pct("runner"),
        "machine_cpu_pct": win.machine_pct(),
        "bridge_realtime_factor": rtf,
        "dispersion_last10s_median_m_s": float(np.nanmedian(disp)) if disp.size else math.nan,
        "min_separation_m": float(np.nanmin(res.metrics["min_separation"])),
        "wall_s": time.monotonic() - t_wall,
        **rec,
    }
    fig["holds_realtime"], fig["why_not"] = verdict(fig)
    return fig


def verdict(f: dict) -> tuple[bool, list[str]]:
    why = []
    rate = f["target_rate_hz"]
    if f["tick_rate_min_hz"] < 0.95 * rate:
        why.append(f"slowest agent {f['tick_rate_min_hz']:.1f} Hz < {0.95 * rate:.1f}")
    if f["tick_gap_p99_s"] > 2.0 / rate:
        why.append(f"tick gap p99 {f['tick_gap_p99_s'] * 1e3:.0f} ms > {2e3 / rate:.0f}")
    if f["tick_gap_max_s"] >= GAP_LIMIT_S:
        why.append(f"tick gap max {f['tick_gap_max_s']:.2f} s")
    if not f["nbr_delay_p99_s"] <= DELAY_LIMIT_S:
        why.append(f"neighbour reference age p99 {f['nbr_delay_p99_s'] * 1e3:.0f} ms")
    if f["agents_left_flocking"]:
        why.append(f"{f['agents_left_flocking']} agents left FLOCKING")
    if not f["all_landed"] or f["crashed_agents"]:
        why.append("not all landed / an agent crashed")
    if not f["bridge_realtime_factor"] >= 0.98:
        why.append(f"sim_bridge at {f['bridge_realtime_factor']:.3f} x real time")
    return not why, why


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="10,20,30,40,50")
    ap.add_argument("--duration", type=float, default=30.0, help="flocking seconds per size")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temp dir)")
    ap.add_argument("--relay", choices=("auto", "on", "off"), default="auto",
                    help="the Zenoh state relay (auto: flockctl swarm's choice, on above 10 vehicles)")
    ap.add_argument("--agents-per-process", default="1", metavar="K[,K...]",
                    help="agents hosted per process (flockctl swarm --agents-per-process); a list "
                         "is crossed with --sizes, each size flown with each K")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    sizes = [int(s) for s in args.sizes.split(",")]
    root = args.out or Path(tempfile.mkdtemp(prefix="bench_swarm_"))
    cores = os.cpu_count()
    print(f"SITL swarm scaling, field law, pymavlink, {args.duration:g} s flocking per size, "
          f"{cores} cores, load before {os.getloadavg()[0]:.2f}")
    figures = []
    per_process = [int(x) for x in args.agents_per_process.split(",")]
    relay = {"auto": None, "on": True, "off": False}[args.relay]
    for n, k in itertools.product(sizes, per_process):
        f = asyncio.run(fly_one(n, args.duration, root / f"n{n}_k{k}", args.seed, relay, k))
        figures.append(f)
        print(f"  N = {n}, {k} per process{' (relay)' if f['relay'] else ''}: "
              f"{'holds' if f['holds_realtime'] else 'FAILS'} real time "
              f"({f['wall_s']:.0f} s wall){'; ' + '; '.join(f['why_not']) if f['why_not'] else ''}",
              flush=True)
    base = figures[0]
    print()
    print(f"{'N':>4} {'K':>3} {'relay':>5} {'agent CPU % p50/max':>20} {'x base':>7} {'RSS MB':>7} {'HWM MB':>7} "
          f"{'bridge %':>8} {'runner %':>8} {'machine %':>9} {'tick Hz min':>11} {'gap p99 ms':>10} {'gap max s':>9} "
          f"{'ref age p50/p99 ms':>18} {'RTF':>6} {'disp m/s':>8} {'min sep m':>9} {'real time':>9}")
    for f in figures:
        print(f"{f['vehicles']:>4} {f['agents_per_process']:>3} {'on' if f['relay'] else 'off':>5} {f['agent_cpu_pct_median']:>12.1f} / {f['agent_cpu_pct_max']:<5.1f}"
              f" {f['agent_cpu_pct_median'] / base['agent_cpu_pct_median']:>7.2f}"
              f" {f['agent_rss_mb_median']:>7.1f} {f['agent_hwm_mb_max']:>7.1f}"
              f" {f['bridge_cpu_pct']:>8.1f} {f['runner_cpu_pct']:>8.1f} {f['machine_cpu_pct']:>9.1f}"
              f" {f['tick_rate_min_hz']:>11.1f} {f['tick_gap_p99_s'] * 1e3:>10.0f} {f['tick_gap_max_s']:>9.2f}"
              f" {f['nbr_delay_p50_s'] * 1e3:>9.0f} / {f['nbr_delay_p99_s'] * 1e3:<6.0f}"
              f" {f['bridge_realtime_factor']:>6.3f} {f['dispersion_last10s_median_m_s']:>8.3f}"
              f" {f['min_separation_m']:>9.2f} {'yes' if f['holds_realtime'] else 'no':>9}")
    print()
    for k in sorted({f["agents_per_process"] for f in figures}):
        held = [f["vehicles"] for f in figures if f["holds_realtime"] and f["agents_per_process"] == k]
        print(f"largest N holding real time, {k} agent(s) per process: "
              f"{max(held) if held else 'none'} (of {sizes})")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
