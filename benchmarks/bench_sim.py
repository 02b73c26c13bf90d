"""End-to-end batch simulator: the `flockctl sim` command as a user runs it, against baselines
measured in the same run (ratios: the machine may be shared).

    python benchmarks/bench_sim.py                  # everything (~3-5 min)
    python benchmarks/bench_sim.py --only scale     # n = 10,000 and 100,000 end to end
    python benchmarks/bench_sim.py --only metrics   # O(n) metrics vs their dense forms
    python benchmarks/bench_sim.py --only paper     # n = 50, 100 s vs a numpy O(n^2) baseline
    python benchmarks/bench_sim.py --only kernel    # --kernel c and numba vs numpy, per model step
    python benchmarks/bench_sim.py --only sweep     # flockctl sweep --kernel c vs numpy (2 grids)
    python benchmarks/bench_sim.py --baseline-src DIR   # also time the command from another
                                                    # source tree (e.g. `git archive` of main;
                                                    # --only scale and --only paper)

Every command runs as a child process (start-up, imports and output files included), once
untimed first (the children share a bytecode cache, as an installed package has one); wall time
from this process, peak RSS from the child's rusage (ru_maxrss). Nothing here is asserted.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the in-process parts (--only metrics, kernel) time this tree too

# The paper scenario written the straightforward way: dense O(n^2) numpy, the same initial
# conditions as flockctl.sim.initial_conditions(seed 0), saves the final positions.
BASELINE = r"""
import math, sys
import numpy as np
n, steps, out = 50, int(sys.argv[1]), sys.argv[2]
r, vmax, s, k, dt = 7.5, 5.0, 5.0, 0.1, 0.01
rng = np.random.default_rng(0)
pos = rng.uniform(0.0, 25.0, size=(n, 2))
speed = rng.uniform(0.0, 1.0, size=n)
heading = rng.uniform(0.0, 2 * math.pi, size=n)
vel = np.column_stack([np.cos(heading), np.sin(heading)]) * speed[:, None]
pos0 = pos.copy()
eye = np.eye(n, dtype=bool)
d0 = pos0[None, :, :] - pos0[:, None, :]
for step in range(steps):
    t = max(step * dt, dt)
    d = pos[None, :, :] - pos[:, None, :]
    dist = np.linalg.norm(d, axis=2)
    A = (dist <= r) & ~eye
    c = A.sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        psi = np.where(A, 1 - c[:, None] / dist, 0.0)
    w = np.maximum(c / t, k * c)
    a = ((psi + w[:, None] * A)[:, :, None] * d).sum(1) - (w[:, None, None] * A[:, :, None] * d0).sum(1)
    na = np.linalg.norm(a, axis=1, keepdims=True)
    a = np.where(na > s, a * s / np.maximum(na, 1e-300), a)
    v = vel + a * dt
    sp = np.linalg.norm(v, axis=1, keepdims=True)
    vel = np.where(sp > 0, vmax * np.tanh(sp / vmax) * v / np.maximum(sp, 1e-300), 0)
    pos = pos + vel * dt
np.save(out, pos)
"""


def child(cmd: list[str], env: dict | None = None) -> tuple[float, float, int]:
    """Run ``cmd``; returns (wall s, peak RSS MB, exit code)."""
    t0 = time.perf_counter()
    # cwd: the source tree itself (`python -m` puts the working directory first on sys.path)
    src = (env or {}).get("PYTHONPATH", str(REPO))
    proc = subprocess.Popen(cmd, env=env, cwd=src, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        sys.stderr.write(proc.stderr.read().decode()[-2000:])
    return wall, ru.ru_maxrss / 1024.0, proc.returncode


PYCACHE: Path | None = None  # set by main: the children's bytecode cache (a temporary dir)


def env_for(src: Path | None) -> dict:
    """The child's environment: ``src`` (default: this tree) first on the path, and bytecode
    cached as an installed package has it (PYTHONDONTWRITEBYTECODE, if set here, would make every
    child recompile every flockctl module: ~0.1 s of a small run)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(src if src is not None else REPO)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    if PYCACHE is not None:
        env["PYTHONPYCACHEPREFIX"] = str(PYCACHE)
    return env


def sim_cmd(out: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "flockctl", "sim", "--no-plots", "--no-progress", "--out", str(out), *args]


def have_numba() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def have_c() -> bool:
    """The C kernel is built in this tree (setup.py build_ext --inplace, or pip install -e .)."""
    from flockctl import ckernel

    return ckernel.available()


def scale(tmp: Path, repeat: int, baseline_src: Path | None) -> None:
    print("end to end: flockctl sim --agents N --duration 2 --no-plots (200 steps, 21 samples; "
          "start-up and outputs included)")
    print(f"  {'N':>7} {'kernel':>7} {'source':>9} {'wall s':>8} {'agent-steps/s':>14} {'peak RSS MB':>12}")
    rows = [(10_000, "numpy", None), (10_000, "numba", None), (100_000, "numpy", None)]
    if baseline_src is not None:
        rows.insert(1, (10_000, "numpy", baseline_src))
    for n, kernel, src in rows:
        if kernel == "numba" and not have_numba():
            continue
        args = ["--agents", str(n), "--duration", "2"] + (["--kernel", kernel] if kernel != "numpy" else [])
        if kernel == "numba":  # compile (or load the cache) once outside the timing
            child(sim_cmd(tmp / "warm", "--agents", "60", "--duration", "0.1", "--kernel", "numba"), env_for(src))
        child(sim_cmd(tmp / "warm", "--agents", "60", "--duration", "0.1"), env_for(src))  # bytecode
        reps = repeat if n <= 10_000 else 1
        res = [child(sim_cmd(tmp / f"s{n}", *args), env_for(src)) for _ in range(reps)]
        wall = statistics.median(r[0] for r in res)
        rss = max(r[1] for r in res)
        print(f"  {n:>7} {kernel:>7} {'baseline' if src else 'this':>9} {wall:>8.2f} "
              f"{n * 200 / wall:>14,.0f} {rss:>12.0f}")


def metrics(tmp: Path) -> None:
    from flockctl.model import find_pairs
    from flockctl.model.metrics import formation_rigidity, largest_component_share
    from flockctl.model.metrics_dense import formation_rigidity_dense, largest_component_share_dense
    from flockctl.sim import SimConfig, run

    print("metrics, O(n) (cell list) vs the dense forms they replaced, on one run's samples "
          "(2 s, 21 samples):")
    print(f"  {'N':>6} {'rigidity dense s':>17} {'O(n) s':>8} {'ratio':>7} {'dense n x n MB':>15}"
          f" {'union dense ms':>15} {'O(n) ms':>8} {'ratio':>6}")
    for n in (1_000, 4_000, 10_000):
        res = run(SimConfig(agents=n, duration_s=2.0))
        t0 = time.perf_counter()
        a = formation_rigidity(res.pos, 7.5)
        t_lin = time.perf_counter() - t0
        t0 = time.perf_counter()
        b = formation_rigidity_dense(res.pos, 7.5)
        t_dense = time.perf_counter() - t0
        assert abs(a - b) <= 1e-12 * abs(b)
        I, J = find_pairs(res.pos[-1], 7.5)
        t0 = time.perf_counter()
        for _ in range(5):
            u1 = largest_component_share(I, J, n)
        t_u = (time.perf_counter() - t0) / 5
        t0 = time.perf_counter()
        for _ in range(5):
            u2 = largest_component_share_dense(I, J, n)
        t_ud = (time.perf_counter() - t0) / 5
        assert u1 == u2
        mb = n * n * 2 * 8 / 1e6  # the (n, n, 2) float64 difference array of the dense form
        print(f"  {n:>6} {t_dense:>17.3f} {t_lin:>8.3f} {t_dense / t_lin:>6.0f}x {mb:>15.0f}"
              f" {t_ud * 1e3:>15.1f} {t_u * 1e3:>8.1f} {t_ud / t_u:>5.1f}x")


def paper(tmp: Path, repeat: int, baseline_src: Path | None) -> None:
    print("paper scenario (n = 50, 100 s, 10,000 steps) as one command, against the numpy O(n^2) "
          "baseline run alongside (each a fresh process; runs interleaved, medians):")
    base_cmd = [sys.executable, "-c", BASELINE, "10000", str(tmp / "base_final.npy")]
    variants = [("baseline numpy O(n^2)", base_cmd, None),
                ("flockctl sim", sim_cmd(tmp / "p_numpy"), None)]
    if baseline_src is not None:
        variants.append(("flockctl sim, --baseline-src", sim_cmd(tmp / "p_before"), baseline_src))
    if have_numba():
        child(sim_cmd(tmp / "warm", "--agents", "50", "--duration", "0.1", "--kernel", "numba"), env_for(None))
        variants.append(("flockctl sim --kernel numba", sim_cmd(tmp / "p_numba", "--kernel", "numba"), None))
    if have_c():
        variants.append(("flockctl sim --kernel c", sim_cmd(tmp / "p_c", "--kernel", "c"), None))
        if baseline_src is not None and any((baseline_src / "flockctl").glob("_ckernel*.so")):
            variants.append(("--kernel c, --baseline-src", sim_cmd(tmp / "p_c_before", "--kernel", "c"),
                             baseline_src))
    else:
        print("  (the C kernel is not built: python setup.py build_ext --inplace; its row skipped)")
    for name, cmd, src in variants:  # once untimed: the bytecode cache, the page cache
        child(cmd, env_for(src))
    times: dict[str, list[float]] = {name: [] for name, _, _ in variants}
    ratios: dict[str, list[float]] = {name: [] for name, _, _ in variants}  # within each round
    for _ in range(repeat):
        walls = {}
        for name, cmd, src in variants:
            wall, _, rc = child(cmd, env_for(src))
            if rc == 0:
                times[name].append(wall)
                walls[name] = wall
        if variants[0][0] in walls:
            for name, wall in walls.items():
                ratios[name].append(wall / walls[variants[0][0]])
    base = statistics.median(times[variants[0][0]])
    for name, _, _ in variants:
        w = statistics.median(times[name])
        print(f"  {name:<30} {w:6.2f} s  (runs {', '.join(f'{x:.2f}' for x in times[name])})"
              f"   {w / base:.3f}x the baseline; per round {statistics.median(ratios[name]):.3f}x")
    final = np.load(tmp / "base_final.npy")
    for tag in ("p_numpy", "p_before", "p_numba", "p_c", "p_c_before"):
        f = tmp / tag / "trajectory.npz"
        if f.exists():
            print(f"  {tag[2:]}: final positions vs the baseline's: max |diff| "
                  f"{np.abs(np.load(f)['pos'][-1] - final).max():.1e} m")


# Two grids: the paper's three laws only (every case on the ideal path, so every case compiled),
# and the shipped example (position and field: the field cases stay on numpy).
SWEEP_IDEAL = """[sweep]
law = ["position", "nothreshold", "posvel"]
agents = [20, 50]
duration_s = [30.0]
seeds = [5101, 5102, 5103, 5104]
"""


def sweep(tmp: Path, repeat: int) -> None:
    print("flockctl sweep GRID --no-plots, numpy (the reference) against --kernel c, each a fresh "
          "process, interleaved, medians:")
    if not have_c():
        print("  (the C kernel is not built: pip install -e .; skipped)")
        return
    ideal = tmp / "sweep_ideal.toml"
    ideal.write_text(SWEEP_IDEAL)
    grids = [("3 laws x n 20, 50 x 4 seeds, 30 s (24 runs, all ideal)", ideal),
             ("configs/sweep_example.toml (32 runs, half field)", REPO / "configs" / "sweep_example.toml")]
    for label, grid in grids:
        cmds = {k: [sys.executable, "-m", "flockctl", "sweep", str(grid), "--no-plots", "--no-progress",
                    "--out", str(tmp / f"sw_{grid.stem}_{k}"), "--kernel", k] for k in ("numpy", "c")}
        for cmd in cmds.values():
            child(cmd, env_for(None))
        times: dict[str, list[float]] = {k: [] for k in cmds}
        for _ in range(repeat):
            for k, cmd in cmds.items():
                wall, _, rc = child(cmd, env_for(None))
                if rc == 0:
                    times[k].append(wall)
        a, b = statistics.median(times["numpy"]), statistics.median(times["c"])
        print(f"  {label}: numpy {a:.2f} s, --kernel c {b:.2f} s = {b / a:.3f}x "
              f"(runs {', '.join(f'{x:.2f}' for x in times['numpy'])} / {', '.join(f'{x:.2f}' for x in times['c'])})")
        import csv

        rows = {k: list(csv.DictReader(open(tmp / f"sw_{grid.stem}_{k}" / "results.csv"))) for k in cmds}
        worst = 0.0
        for x, y in zip(rows["numpy"], rows["c"]):
            fx, fy = float(x["gamma_mean_after_20s"]), float(y["gamma_mean_after_20s"])
            if np.isfinite(fx) and np.isfinite(fy):
                worst = max(worst, abs(fx - fy))
        print(f"    {len(rows['c'])} rows each; gamma after 20 s, largest |c - numpy| over the rows: {worst:.1e}")


def kernel() -> None:
    """The compiled kernels (C, numba) against the numpy Flock, per model step, in this process."""
    from flockctl import ckernel, fast
    from flockctl.model import Flock, ModelParams
    from flockctl.sim import SimConfig, initial_conditions

    kernels = [(name, mod.run_flock) for name, mod, ok in
               (("c", ckernel, ckernel.available()), ("numba", fast, have_numba())) if ok]
    if not kernels:
        print("kernel: neither the C kernel (python setup.py build_ext --inplace) nor numba "
              "(pip install 'flockctl[fast]') is available: skipped")
        return
    p = ModelParams()
    print("kernel per model step, in process (numba compiled once before; best of 3): "
          + ", ".join(f"--kernel {name}" for name, _ in kernels) + " vs numpy Flock")
    print(f"  {'n':>6} " + "".join(f"{name + ' us/step':>14} " for name, _ in kernels)
          + f"{'numpy us/step':>14} " + "".join(f"{name + ' ratio':>12}" for name, _ in kernels))
    for n in (50, 200, 2_000, 10_000):
        pos, vel = initial_conditions(SimConfig(agents=n), np.random.default_rng(0))
        steps = max(200, int(2e6 / n))
        for _, fn in kernels:
            fn(pos, vel, p, 2, 1)
        per = [float("inf")] * len(kernels)
        for _ in range(3):  # interleaved, the best of 3 (a shared machine: one run is noisy)
            for q, (_, fn) in enumerate(kernels):
                t0 = time.perf_counter()
                fn(pos, vel, p, steps, 10)
                per[q] = min(per[q], (time.perf_counter() - t0) / steps)
        f = Flock(pos, vel, p)
        ns = min(steps, 2000)
        t0 = time.perf_counter()
        for _ in range(ns):
            f.step()
        b = (time.perf_counter() - t0) / ns
        print(f"  {n:>6} " + "".join(f"{a * 1e6:>14.1f} " for a in per) + f"{b * 1e6:>14.1f} "
              + "".join(f"{a / b:>12.2f}" for a in per))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=["scale", "metrics", "paper", "kernel", "sweep"])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline-src", type=Path, help="another source tree to time the command from")
    args = ap.parse_args()
    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} "
          f"(shared: compare ratios, not absolute times)")
    global PYCACHE
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        PYCACHE = tmp / "pycache"
        if args.only in (None, "metrics"):
            metrics(tmp)
        if args.only in (None, "scale"):
            scale(tmp, args.repeat, args.baseline_src)
        if args.only in (None, "paper"):
            paper(tmp, args.repeat, args.baseline_src)
        if args.only in (None, "kernel"):
            kernel()
        if args.only in (None, "sweep"):
            sweep(tmp, args.repeat)
    load = os.getloadavg()
    print(f"load average after {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
