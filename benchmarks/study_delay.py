"""Late, bursty and jittered states: the closest pair and the dispersion of a flock of real
agents on a simulated clock (tests/agent/delay_harness.py; docs/reliability.md, "Late data").

Each case flies the agents' own code - neighbour table, orphan tracker, flock-loss rule, field
law, safety layer (``Agent._on_flocking``) - on point-mass vehicles with a first-order velocity
lag of 0.4 s, every published state delivered late to every other agent:

* ``delay D``: D s + uniform(0, jitter) on every state;
* ``burst``: 0.1 s + uniform(0, 0.2) s, and every 4 s all states withheld for uniform(0.5,
  1.5) s, then delivered at once.

Two flocks: ``flock`` (the agents start at rest on their p(0)s, the spawn of ``flockctl
swarm``), and ``swap`` (each starts on another's p(0), the law's speed bounded to 1 m/s: their
paths cross, the guard's work). Still, and migrating at 1 m/s (``migrate 1,0``).

    python benchmarks/study_delay.py                 # N = 10, 20 s per case
    python benchmarks/study_delay.py --n 50 --duration 10 --scenario flock

Prints one row per case (Markdown). Deterministic for a seed.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "agent"))

from delay_harness import DelayModel, run

CASES = {
    "0.1 s": DelayModel(0.1, 0.05),
    "0.3 s": DelayModel(0.3, 0.1),
    "0.6 s": DelayModel(0.6, 0.1),
    "1.0 s": DelayModel(1.0, 0.2),
    "1.4 s": DelayModel(1.4, 0.2),
    "burst": DelayModel(0.1, 0.2, burst_every_s=4.0),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per case")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--scenario", choices=("flock", "swap", "both"), default="both")
    args = ap.parse_args(argv)
    logging.disable(logging.WARNING)  # flock-loss lines, per agent: the table says it
    scenarios = ("flock", "swap") if args.scenario == "both" else (args.scenario,)
    print(f"N = {args.n}, {args.duration:g} s simulated per case, seed {args.seed}")
    print("| flock | migrate | delay | min separation (m) | pairs < 0.5 m | dispersion (m/s) | centroid moved (m) "
          "| guard ticks | wall s |")
    print("|---|---|---|---|---|---|---|---|---|")
    worst = float("inf")
    for scen in scenarios:
        for mig in ((0.0, 0.0), (1.0, 0.0)):
            for name, d in CASES.items():
                t = time.perf_counter()
                r = run(args.n, args.duration, d, migrate_m_s=mig, seed=args.seed, swap=scen == "swap",
                        law_speed_m_s=1.0 if scen == "swap" else None)
                worst = min(worst, r.min_sep_m)
                print(f"| {scen} | {mig[0]:g},{mig[1]:g} | {name} | {r.min_sep_m:.2f} | {r.pairs_under_0_5} | "
                      f"{r.dispersion_m_s:.3f} | {r.travel_m:.1f} | {r.guard_ticks} | {time.perf_counter() - t:.1f} |", flush=True)
    print(f"closest pair over every case: {worst:.2f} m")
    return 0 if worst >= 0.5 else 1


if __name__ == "__main__":
    sys.exit(main())
