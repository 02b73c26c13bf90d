"""Model-core benchmarks: the paper scenario vs a straightforward numpy O(n^2) baseline, and
agent-steps per second at growing n (paper density).

    python benchmarks/bench_model.py            # full run (~2-3 min)
    python benchmarks/bench_model.py --quick    # shorter runs, same figures

Prints figures and ratios measured in the same run; nothing here is asserted.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this tree, not an installed one

from flockctl.model import Flock, ModelParams  # noqa: E402
from flockctl.model.neighbors import find_pairs  # noqa: E402
from flockctl.sim import SimConfig, initial_conditions, run  # noqa: E402


def baseline_run(pos: np.ndarray, vel: np.ndarray, steps: int, p: ModelParams) -> tuple[np.ndarray, np.ndarray]:
    """The straightforward vectorised numpy O(n^2) implementation of paper eq. 2 (the baseline)."""
    pos0 = pos.copy()
    n = len(pos)
    r, vmax, s, k, dt = p.radius_m, p.max_speed_m_s, p.accel_limit_m_s2, p.threshold_k, p.dt_s
    eye = np.eye(n, dtype=bool)
    for step in range(steps):
        t = max(step * dt, dt)
        d = pos[None, :, :] - pos[:, None, :]  # d[i, j] = p_j - p_i
        dist = np.linalg.norm(d, axis=2)
        A = (dist <= r) & ~eye
        c = A.sum(1)
        with np.errstate(divide="ignore", invalid="ignore"):
            psi = np.where(A, 1 - c[:, None] / dist, 0.0)
        w = np.maximum(c / t, k * c)
        d0 = pos0[None, :, :] - pos0[:, None, :]
        a = ((psi + w[:, None] * A)[:, :, None] * d).sum(1) - (w[:, None, None] * A[:, :, None] * d0).sum(1)
        na = np.linalg.norm(a, axis=1, keepdims=True)
        a = np.where(na > s, a * s / np.maximum(na, 1e-300), a)
        v = vel + a * dt
        sp = np.linalg.norm(v, axis=1, keepdims=True)
        vel = np.where(sp > 0, vmax * np.tanh(sp / vmax) * v / np.maximum(sp, 1e-300), 0)
        pos = pos + vel * dt
    return pos, vel


def timed(fn, *args, repeat: int = 1):
    best = math.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*args)
        best = min(best, time.perf_counter() - t0)
    return best, out


def paper_scenario(quick: bool) -> None:
    p = ModelParams()
    cfg = SimConfig()
    steps = cfg.steps if not quick else 2000
    pos, vel = initial_conditions(cfg, np.random.default_rng(0))

    t_base, (pb, vb) = timed(baseline_run, pos, vel, steps, p)

    def ours():
        f = Flock(pos, vel, p)
        for _ in range(steps):
            f.step()
        return f

    def pair_kernel():
        f = Flock(pos, vel, p, step_method="pairs")
        for _ in range(steps):
            f.step()
        return f

    t_ours, f = timed(ours)
    t_pairs, fp = timed(pair_kernel)
    err = float(np.abs(f.pos - pb).max())
    print(f"paper scenario: n=50, {steps * p.dt_s:.0f} s simulated, dt {p.dt_s} s ({steps} steps)")
    print(f"  baseline numpy O(n^2):       {t_base:7.2f} s   ({t_base / steps * 1e6:6.1f} us/step)")
    print(f"  flockctl Flock (one run):    {t_ours:7.2f} s   ({t_ours / steps * 1e6:6.1f} us/step)"
          f"   speed-up x{t_base / t_ours:.1f}   max |pos diff| {err:.1e} m")
    print(f"  the same, pair kernel:       {t_pairs:7.2f} s   ({t_pairs / steps * 1e6:6.1f} us/step)"
          f"   speed-up x{t_base / t_pairs:.1f}   max |pos diff| {np.abs(fp.pos - pb).max():.1e} m"
          f"   (step_method='pairs', what n > DENSE_STEP_MAX_N runs)")
    for k in (10, 20, 40):
        cfgs = [cfg.with_(seed=s) for s in range(k)]
        inits = [initial_conditions(c, np.random.default_rng(c.seed)) for c in cfgs]
        P = np.concatenate([a for a, _ in inits])
        V = np.concatenate([b for _, b in inits])
        groups = np.repeat(np.arange(k), 50)

        def ens():
            f = Flock(P, V, p, groups=groups)
            for _ in range(steps):
                f.step()

        t_ens, _ = timed(ens)
        per_run = t_ens / k
        print(f"  flockctl ensemble of {k:2d} seeds: {t_ens:7.2f} s   ({per_run:7.3f} s per run)"
              f"   speed-up per run x{t_base / per_run:.1f}")
    # The whole CLI pipeline (metrics every 0.1 s included), for reference.
    t_sim, _ = timed(run, cfg.with_(duration_s=steps * p.dt_s))
    print(f"  flockctl sim.run incl. metrics at 10 Hz: {t_sim:.2f} s")


def scaling(quick: bool) -> None:
    p = ModelParams()
    print("scaling at the paper's density (initial square 25 m x sqrt(n/50)), steps after 2 s of flocking:")
    print(f"  {'n':>6} {'ms/step':>9} {'agent-steps/s':>14} {'pairs/agent':>12} {'x linear (vs n=500)':>20}")
    base_rate = None
    for n in (500, 5000, 10000):
        cfg = SimConfig(agents=n)
        pos, vel = initial_conditions(cfg, np.random.default_rng(0))
        f = Flock(pos, vel, p)
        for _ in range(200):  # let the flock form (denser than the initial square)
            f.step()
        steps = 100 if quick else 300
        t0 = time.perf_counter()
        for _ in range(steps):
            f.step()
        dt = (time.perf_counter() - t0) / steps
        rate = n / dt
        base_rate = base_rate or rate
        ppa = f.last.n_neighbors.mean()
        print(f"  {n:6d} {dt * 1e3:9.3f} {rate:14.3g} {ppa:12.1f} {rate / base_rate:20.2f}")
    # small flocks: the all-pairs step (DenseStep) against the pair kernel, per step
    print("small flocks, us per step: all pairs (DenseStep) vs the pair kernel (Verlet list), "
          "interleaved, best of 5:")
    for n in (20, 50, 96, 128, 200):
        cfg = SimConfig(agents=n)
        pos, vel = initial_conditions(cfg, np.random.default_rng(0))
        best = {"dense": math.inf, "pairs": math.inf}
        for _ in range(5):
            for method in best:
                f = Flock(pos, vel, p, step_method=method)
                t0 = time.perf_counter()
                f.advance(300)
                best[method] = min(best[method], (time.perf_counter() - t0) / 300)
        print(f"  n={n:4d}  dense {best['dense'] * 1e6:7.1f}  pairs {best['pairs'] * 1e6:7.1f}"
              f"  ratio {best['dense'] / best['pairs']:.2f}")
    # neighbour search alone: dense vs cells
    print("neighbour search (one call, pairs within 8.5 m):")
    for n in (50, 128, 400, 1000, 5000):
        cfg = SimConfig(agents=n)
        pos, _ = initial_conditions(cfg, np.random.default_rng(0))
        row = [f"  n={n:5d}"]
        for method in ("dense", "cells"):
            if method == "dense" and n > 2000:
                row.append("dense    -    ")
                continue
            t, _ = timed(find_pairs, pos, 8.5, method, repeat=5)
            row.append(f"{method} {t * 1e3:7.2f} ms")
        print("  ".join(row))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, numpy {np.__version__}, "
          f"python {platform.python_version()}")
    paper_scenario(args.quick)
    scaling(args.quick)


if __name__ == "__main__":
    main()
