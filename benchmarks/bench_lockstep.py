"""Lockstep against the wall clock: how fast, how alike (issue 25).

Three measurements, one table each, all in this invocation:

* ``speed``: the default flight (10 vehicles, 100 s of flocking, take-off and landing around it)
  in lockstep: the wall time, the flight's virtual time, their ratio; its peak memory;
* ``large``: 100 vehicles for 600 s of flocking in lockstep (the same figures);
* ``compare``: the default flight (``--compare-seconds`` of flocking) in real time and in
  lockstep, one seed: dispersion, minimum separation, centroid velocity and gamma from the
  ground truth of each, and lockstep's difference from real time in percent of real time's value
  (for the two whose value keeping station is near zero - the centroid velocity and gamma - in
  percent of their full scale, 1 m/s and 1); the real-time flight's wall time is the baseline of
  the speed ratio.

    python benchmarks/bench_lockstep.py                     # all three (~10 min on 2 cores)
    python benchmarks/bench_lockstep.py --only speed,compare
    python benchmarks/bench_lockstep.py --only large --large-vehicles 50 --large-seconds 120
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flockctl.swarm import SwarmOptions, run_flight, run_swarm

FIGURES = (("velocity_dispersion_after_30s_m_s", "dispersion after 30 s (m/s)"),
           ("min_separation_m", "min separation (m)"),
           ("centroid_drift_after_30s_m_s", "centroid velocity after 30 s (m/s)"),
           ("gamma_mean_after_30s", "gamma after 30 s"))
#: figures near zero in the default (station-keeping) flight: differences in percent of these
FULL_SCALE = {"centroid_drift_after_30s_m_s": 1.0, "gamma_mean_after_30s": 1.0}


def lockstep_flight(vehicles: int, seconds: float, out: Path, seed: int) -> dict:
    """One lockstep flight in a child process (its own peak memory): its summary and figures."""
    code = (
        "import json, resource, sys, time\n"
        "from pathlib import Path\n"
        "from flockctl.swarm import SwarmOptions, run_flight, run_swarm\n"
        f"o = SwarmOptions(vehicles={vehicles}, duration_s={seconds}, out_dir=Path({str(out)!r}),"
        f" plots=False, seed={seed}, lockstep=True)\n"
        "t0 = time.perf_counter()\n"
        "s = run_flight(o, run_swarm(o))\n"
        "wall = time.perf_counter() - t0\n"
        "rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0\n"
        "print(json.dumps({'wall_s': wall, 'rss_mb': rss, 'ok': s['ok'],"
        " 'results': s.get('results', {}), 'flight_s': s.get('extra', {}).get('flight_s')}))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"lockstep flight failed: {proc.stderr[-3000:]}")
    import json

    out_line = proc.stdout.strip().splitlines()[-1]
    rec = json.loads(out_line)
    rec["virtual_s"] = _virtual_seconds(out)
    return rec


def _virtual_seconds(out: Path) -> float:
    """The flight's virtual time: from the first to the last ground-truth sample."""
    import numpy as np

    t = np.load(out / "trajectory.npz")["t"]
    return float(t[-1] - t[0]) if len(t) else float("nan")


def realtime_flight(vehicles: int, seconds: float, out: Path, seed: int) -> dict:
    opts = SwarmOptions(vehicles=vehicles, duration_s=seconds, out_dir=out, plots=False, seed=seed)
    t0 = time.perf_counter()
    s = run_flight(opts, run_swarm(opts))
    return {"wall_s": time.perf_counter() - t0, "ok": s["ok"], "results": s.get("results", {}),
            "virtual_s": _virtual_seconds(out), "rss_mb": float("nan")}


def speed_row(name: str, r: dict) -> str:
    ratio = r["virtual_s"] / r["wall_s"]
    return (f"| {name} | {r['virtual_s']:.0f} | {r['wall_s']:.1f} | {ratio:.1f}x | "
            f"{r['rss_mb']:.0f} | {'yes' if r['ok'] else 'NO'} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="speed,large,compare")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--large-vehicles", type=int, default=100)
    ap.add_argument("--large-seconds", type=float, default=600.0)
    ap.add_argument("--compare-seconds", type=float, default=100.0)
    a = ap.parse_args()
    only = set(a.only.split(","))
    print(f"# bench_lockstep: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at the start")
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as tmp:
        tmp = Path(tmp)
        rows = []
        if "speed" in only:
            rows.append(speed_row("10 vehicles, 100 s (the default)",
                                  lockstep_flight(10, 100.0, tmp / "speed", a.seed)))
        if "large" in only:
            rows.append(speed_row(f"{a.large_vehicles} vehicles, {a.large_seconds:.0f} s",
                                  lockstep_flight(a.large_vehicles, a.large_seconds, tmp / "large",
                                                  a.seed)))
        if rows:
            print("\n| lockstep flight | virtual s | wall s | virtual / wall | peak MB | ok |")
            print("|---|---|---|---|---|---|")
            print("\n".join(rows))
        if "compare" in only:
            rt = realtime_flight(10, a.compare_seconds, tmp / "rt", a.seed)
            ls = lockstep_flight(10, a.compare_seconds, tmp / "ls", a.seed)
            print(f"\n| 10 vehicles, {a.compare_seconds:.0f} s, seed {a.seed} | real time | lockstep | difference |")
            print("|---|---|---|---|")
            for key, label in FIGURES:
                x, y = rt["results"].get(key, float("nan")), ls["results"].get(key, float("nan"))
                scale = FULL_SCALE.get(key, abs(x))
                print(f"| {label} | {x:.3f} | {y:.3f} | {100.0 * (y - x) / scale:+.1f} % |")
            print(f"| wall s (virtual {rt['virtual_s']:.0f} s) | {rt['wall_s']:.1f} | {ls['wall_s']:.1f} | "
                  f"lockstep {rt['wall_s'] / ls['wall_s']:.1f}x faster |")
            print(f"| ok | {rt['ok']} | {ls['ok']} | |")
    print(f"\n# load average {os.getloadavg()[0]:.2f} at the end; peak MB of this process "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
