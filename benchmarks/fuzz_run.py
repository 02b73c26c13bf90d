"""Shared driver of the benchmark-style fuzz runs: N hypothesis cases per target, timed.

Each ``benchmarks/fuzz_*.py`` calls :func:`run` with its targets; a crash stops with the
failing input (hypothesis shrinks it) and exit code 1.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from hypothesis import HealthCheck, given, settings

sys.path.insert(0, str(Path(__file__).resolve().parent))


def run(doc: str, targets: dict, default_n: int = 100_000) -> int:
    """``targets``: name -> (strategy, harness factory or None, fn(harness, value))."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--n", type=int, default=default_n, help="cases per target (default 10^5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", help="one target")
    args = ap.parse_args()
    failed = 0
    print("| target | cases | crashes | wall s | cases/s |")
    print("|---|---|---|---|---|")
    for name, (strategy, factory, fn) in targets.items():
        if args.only and name != args.only:
            continue
        harness = factory() if factory is not None else None
        count = [0]

        @settings(max_examples=args.n, deadline=None, database=None, derandomize=False,
                  suppress_health_check=list(HealthCheck), phases=("generate", "shrink"))
        @given(strategy)
        def case(value):
            count[0] += 1
            fn(harness, value)

        t = time.perf_counter()
        crash = ""
        try:
            import random

            random.seed(args.seed)
            case()
        except Exception as exc:  # noqa: BLE001 - report the crash
            crash = repr(exc)
            failed += 1
        finally:
            if harness is not None:
                harness.close()
        wall = time.perf_counter() - t
        print(f"| {name} | {count[0]} | {0 if not crash else 1} | {wall:.0f} | {count[0] / wall:.0f} |",
              flush=True)
        if crash:
            print(f"CRASH in {name}: {crash}", file=sys.stderr)
    return 1 if failed else 0
