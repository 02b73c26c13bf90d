"""Late, jittered and bursty states in a whole SITL swarm on the lockstep clock: the closest
pair, the dispersion, the centroid's travel (docs/reliability.md, "Late data").

The study of ``benchmarks/study_delay.py`` flies the agents' flocking step on point-mass
vehicles; this one flies all of it: ``flockctl swarm --lockstep`` (sim_bridge's PX4-like
vehicles, the real agents from take-off to landing, MAVLink bytes in process), with every
agent's receive path faulted from the epoch's t0 (``[[agent_event]] action = "zenoh"``,
transport/faults.py): every state, p(0) and command delivered late to every agent,

* ``D s``: D s plus uniform(0, jitter) on every payload;
* ``burst``: 0.1 s + uniform(0, 0.2) s, and every 4 s the path stalls for uniform(0.5, 1.5) s,
  then delivers everything it held at once.

Still (station) and migrating at 1 m/s east (``migrate 1,0`` at t0). Figures from the ground
truth while flocking (the vehicles' simulated positions, not what the agents believed): the
closest pair (2D while flocking; 3D over the whole flight), pairs under 0.5 m, the mean velocity
dispersion over the last quarter, the centroid's travel. The same run twice, in any process (tests/sitl/test_lockstep.py).

    python benchmarks/study_delay_lockstep.py                        # N = 10, 30 s each
    python benchmarks/study_delay_lockstep.py --n 50 --duration 20   # N = 50
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from flockctl.swarm import SwarmOptions, run_flight, run_swarm

CASES = {  # name: (delay_s, jitter_s, bursts)
    "none": (0.0, 0.0, False),
    "0.1 s": (0.1, 0.05, False),
    "0.3 s": (0.3, 0.1, False),
    "0.6 s": (0.6, 0.1, False),
    "1.0 s": (1.0, 0.2, False),
    "1.4 s": (1.4, 0.2, False),
    "burst": (0.1, 0.2, True),
}


def fault_file(path: Path, delay: float, jitter: float, bursts: bool) -> Path | None:
    if not delay and not jitter and not bursts:
        return None
    lines = ["[[agent_event]]", "t_flock = 0.0", 'agents = "all"', 'action = "zenoh"',
             f"zenoh_delay_s = {delay}", f"zenoh_jitter_s = {jitter}"]
    if bursts:
        lines += ["zenoh_burst_every_s = 4.0", "zenoh_burst_min_s = 0.5", "zenoh_burst_max_s = 1.5"]
    path.write_text("\n".join(lines) + "\n")
    return path


def figures(out: Path, summary: dict) -> dict:
    """The case's figures from the run's ground truth (trajectory.npz: the flocking phase)."""
    tr = np.load(out / "trajectory.npz")
    pos, vel = tr["pos"], tr["vel"]
    n = pos.shape[1]
    iu = np.triu_indices(n, 1)
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)[:, iu[0], iu[1]]
    last = slice(3 * len(pos) // 4, None)
    disp = np.linalg.norm(vel[last] - vel[last].mean(axis=1, keepdims=True), axis=-1).mean()
    cen = pos.mean(axis=1)
    return {"min_sep_m": float(d.min()), "pairs_under_0_5": int((d.min(axis=0) < 0.5).sum()),
            "min_sep_3d_m": summary["extra"].get("min_separation_3d_whole_flight_m", float("nan")),
            "dispersion_m_s": float(disp), "centroid_moved_m": float(np.linalg.norm(cen[-1] - cen[0])),
            "ok": bool(summary.get("ok"))}


def run_case(n: int, duration: float, seed: int, case: str, migrate: bool, root: Path) -> dict:
    delay, jitter, bursts = CASES[case]
    out = root / f"n{n}-{'mig' if migrate else 'still'}-{case.replace(' ', '')}"
    out.mkdir(parents=True, exist_ok=True)
    faults = fault_file(out / "faults.toml", delay, jitter, bursts)
    opts = SwarmOptions(vehicles=n, duration_s=duration, out_dir=out / "run", plots=False,
                        record=False, seed=seed, lockstep=True,
                        migrate_m_s=(1.0, 0.0) if migrate else None,
                        faults=str(faults) if faults else None)
    t0 = time.monotonic()
    summary = run_flight(opts, run_swarm(opts))
    return {"case": case, "migrate": migrate, **figures(Path(summary["out_dir"]), summary),
            "wall_s": time.monotonic() - t0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of flocking per case")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated of {', '.join(CASES)}")
    ap.add_argument("--migrate", choices=("both", "still", "migrate"), default="both")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    root = args.out or Path(tempfile.mkdtemp(prefix="study_delay_lockstep_"))
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    bad = [c for c in cases if c not in CASES]
    if bad:
        ap.error(f"unknown cases {bad}")
    migs = {"both": (False, True), "still": (False,), "migrate": (True,)}[args.migrate]
    print(f"N = {args.n}, {args.duration:g} s of flocking, seed {args.seed}, lockstep; outputs in {root}")
    print("| migrate | delay | min separation, m (3D) | pairs < 0.5 m | dispersion, m/s | centroid moved, m | run ok | wall s |")
    print("|---|---|---|---|---|---|---|---|")
    worst = 0
    for mig in migs:
        for case in cases:
            r = run_case(args.n, args.duration, args.seed, case, mig, root)
            worst = max(worst, r["pairs_under_0_5"])
            print(f"| {'1,0' if mig else '0,0'} | {case} | {r['min_sep_m']:.2f} ({r['min_sep_3d_m']:.2f}) | "
                  f"{r['pairs_under_0_5']} | {r['dispersion_m_s']:.3f} | {r['centroid_moved_m']:.1f} | "
                  f"{'yes' if r['ok'] else 'no'} | {r['wall_s']:.0f} |", flush=True)
    return 1 if worst else 0


if __name__ == "__main__":
    sys.exit(main())
