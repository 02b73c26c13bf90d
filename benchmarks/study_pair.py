"""Issue 4, "late joiners": the ``pair`` reference against the paper's global reference.

    /work/venv/bin/python benchmarks/study_pair.py                 # 20 seeds, ~3-4 min on 2 cores
    /work/venv/bin/python benchmarks/study_pair.py --quick         # 4 seeds, short runs (smoke)
    /work/venv/bin/python benchmarks/study_pair.py --plant-lag 1   # the same on a lagging vehicle

The paper's position law (eq. 2), n = 50, ideal plant (the paper's agents) unless ``--plant-lag``,
initial placement with spawns >= 1 m apart (docs/model.md section 4), both references on the same
seeds, each set integrated as one ensemble (``run_many``) on the vehicle-model path (separation
checked at every model step):

(a) the paper scenario (one flock in the 25 m square), 60 s;
(b) the late-join scenario (``SimConfig(scenario="merge")``: two half-flocks 40 m apart, each sent
    towards the other at 1 m/s, transit off 2 s after their first contact at ~16 s), 80 s.

Prints markdown tables (the figures in docs/model.md), the per-seed wins of pair over global, and
the wall time of each ensemble with the pair/global ratio (same run).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from flockctl.model import ModelParams
from flockctl.model.plant import PlantParams
from flockctl.sim import SimConfig, merge_report, run_many

REFS = ("global", "pair")


def _q(vals: np.ndarray, fmt: str) -> str:
    """median (IQR p25-p75)."""
    v = np.asarray(vals, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "-"
    p25, p50, p75 = np.percentile(v, [25, 50, 75])
    return f"{fmt.format(p50)} ({fmt.format(p25)}-{fmt.format(p75)})"


def run_set(base: SimConfig, seeds: list[int]) -> dict[str, dict]:
    out = {}
    for ref in REFS:
        cfgs = [base.with_(seed=s, model=base.model.with_(reference=ref)) for s in seeds]
        t0 = time.perf_counter()
        res = run_many(cfgs, plant_path=True)
        wall = time.perf_counter() - t0
        out[ref] = {"wall_s": wall, "summaries": [r.summary() for r in res],
                    "merge": [merge_report(r) for r in res] if base.scenario == "merge" else None}
        print(f"  {base.scenario:6s} {ref:6s} {len(seeds)} seeds x {base.agents} agents x "
              f"{base.duration_s:g} s: {wall:.1f} s wall", file=sys.stderr, flush=True)
    return out


def col(runs: dict, ref: str, key: str, src: str = "summaries") -> np.ndarray:
    return np.array([s[key] for s in runs[ref][src]], dtype=float)


def wins(runs: dict, key: str, src: str, better: str) -> str:
    """Seeds where pair beats global on ``key`` ('lower' / 'higher' is better), ties left out."""
    g, p = col(runs, "global", key, src), col(runs, "pair", key, src)
    ok = np.isfinite(g) & np.isfinite(p)
    d = (p - g)[ok] if better == "higher" else (g - p)[ok]
    return f"{int(np.sum(d > 1e-9))}/{int(ok.sum())}"


def table_paper(runs: dict) -> str:
    rows = [
        ("gamma after 30 s: median (IQR)", "gamma_mean_after_30s", "{:.3f}", "higher"),
        ("velocity dispersion after 30 s, m/s: median (IQR)", "velocity_dispersion_after_30s_m_s",
         "{:.3f}", "lower"),
        ("median min-separation after 20 s, m: median (IQR)", "min_separation_median_after_20s_m",
         "{:.2f}", "higher"),
        ("lowest min-separation after 20 s, m: median (IQR)", "min_separation_after_20s_m", "{:.2f}",
         "higher"),
        ("formation rigidity after 20 s, m: median (IQR)", "formation_rigidity_m", "{:.3f}", "lower"),
    ]
    lines = ["| metric | global (the paper) | pair | pair better in (seeds) |", "|---|---|---|---|"]
    for name, key, fmt, better in rows:
        lines.append(f"| {name} | {_q(col(runs, 'global', key), fmt)} | {_q(col(runs, 'pair', key), fmt)} "
                     f"| {wins(runs, key, 'summaries', better)} |")
    lines += _sep_cells(runs)
    return "\n".join(lines)


def _sep_cells(runs: dict, src: str = "summaries", low_key: str = "min_separation_all_steps_m",
               coll_key: str = "collisions_max") -> list[str]:
    low = {r: col(runs, r, low_key, src) for r in REFS}
    coll = {r: col(runs, r, coll_key, src) for r in REFS}
    return [
        f"| lowest separation ever (every model step), m: min over seeds (median) | "
        f"{np.nanmin(low['global']):.2f} ({np.nanmedian(low['global']):.2f}) | "
        f"{np.nanmin(low['pair']):.2f} ({np.nanmedian(low['pair']):.2f}) | "
        f"{wins(runs, low_key, src, 'higher')} |",
        f"| collisions (pairs < 0.5 m): seeds with any / max pairs | "
        f"{int(np.sum(coll['global'] > 0))} / {int(np.nanmax(coll['global']))} | "
        f"{int(np.sum(coll['pair'] > 0))} / {int(np.nanmax(coll['pair']))} | |",
    ]


def table_merge(runs: dict) -> str:
    lines = ["| metric | global (the paper) | pair | pair better in (seeds) |", "|---|---|---|---|"]
    tc = {r: col(runs, r, "contact_s", "merge") for r in REFS}
    lines.append(f"| first contact of the halves, s: median [min, max] | "
                 f"{np.nanmedian(tc['global']):.1f} [{np.nanmin(tc['global']):.1f}, {np.nanmax(tc['global']):.1f}] | "
                 f"{np.nanmedian(tc['pair']):.1f} [{np.nanmin(tc['pair']):.1f}, {np.nanmax(tc['pair']):.1f}] | |")
    lines.append(f"| seeds where the halves never met | {int(np.sum(~np.isfinite(tc['global'])))} | "
                 f"{int(np.sum(~np.isfinite(tc['pair'])))} | |")
    joined = {r: col(runs, r, "joined", "merge") for r in REFS}
    lines.append(f"| seeds joined (one connected flock over all of the last 10 s) | "
                 f"{int(np.sum(joined['global'] >= 1.0))}/{joined['global'].size} | "
                 f"{int(np.sum(joined['pair'] >= 1.0))}/{joined['pair'].size} | |")
    align = {r: col(runs, r, "align_time_s", "merge") for r in REFS}
    lines.append(f"| seeds aligned (dispersion <= 0.1 m/s from some time after contact to the end) | "
                 f"{int(np.sum(np.isfinite(align['global'])))}/{align['global'].size} | "
                 f"{int(np.sum(np.isfinite(align['pair'])))}/{align['pair'].size} | |")
    lines.append(f"| time from contact to that alignment, s: median (IQR) of the aligned seeds | "
                 f"{_q(align['global'], '{:.1f}')} | {_q(align['pair'], '{:.1f}')} | |")
    rows = [
        ("gamma from contact + 20 s: median (IQR)", "gamma_after", "{:.3f}", "higher"),
        ("velocity dispersion from contact + 20 s, m/s: median (IQR)", "dispersion_after_m_s", "{:.3f}",
         "lower"),
        ("gap between the halves' mean velocities, last 10 s, m/s: median (IQR)", "half_velocity_gap_m_s",
         "{:.3f}", "lower"),
        ("pairs across the halves within r, last 10 s: median (IQR)", "cross_pairs", "{:.1f}", "higher"),
        ("drift apart of the pairs that met (distance at the end - on entry), m: "
         "median (IQR)", "cross_drift_m", "{:.2f}", "lower"),
        ("median min-separation from contact + 20 s, m: median (IQR)", "min_separation_median_after_m",
         "{:.2f}", "higher"),
        ("lowest separation from contact on (samples), m: median (IQR)", "min_separation_after_m", "{:.2f}",
         "higher"),
    ]
    for name, key, fmt, better in rows:
        lines.append(f"| {name} | {_q(col(runs, 'global', key, 'merge'), fmt)} | "
                     f"{_q(col(runs, 'pair', key, 'merge'), fmt)} | {wins(runs, key, 'merge', better)} |")
    lines += _sep_cells(runs)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--agents", type=int, default=50)
    ap.add_argument("--paper-duration", type=float, default=60.0)
    ap.add_argument("--merge-duration", type=float, default=80.0)
    ap.add_argument("--min-spacing", type=float, default=1.0)
    ap.add_argument("--plant-lag", type=float, default=0.0, help="first-order lag, s (0: ideal agents)")
    ap.add_argument("--skip", default="", help="comma list of: paper, merge")
    ap.add_argument("--quick", action="store_true", help="4 seeds, 30 s / 50 s (smoke run)")
    ap.add_argument("--json", type=Path, help="also write the per-seed figures here")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.paper_duration, args.merge_duration = 4, 30.0, 50.0
    seeds = list(range(args.seeds))
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    plant = PlantParams(lag_s=args.plant_lag) if args.plant_lag > 0 else PlantParams()
    base = SimConfig(model=ModelParams(model="position"), agents=args.agents, plant=plant,
                     min_spacing_m=args.min_spacing or None)
    plant_txt = f"lag {args.plant_lag:g} s" if args.plant_lag > 0 else "ideal"
    out: dict = {"seeds": seeds, "plant": plant_txt}
    t_all = time.perf_counter()
    if "paper" not in skip:
        cfg = base.with_(duration_s=args.paper_duration)
        runs = run_set(cfg, seeds)
        out["paper"] = runs
        print(f"\n### Paper scenario: n = {args.agents}, {args.paper_duration:g} s, plant {plant_txt}, "
              f"{len(seeds)} seeds (0-{seeds[-1]})\n")
        print(table_paper(runs))
        print(f"\nwall: global {runs['global']['wall_s']:.1f} s, pair {runs['pair']['wall_s']:.1f} s "
              f"(pair/global {runs['pair']['wall_s'] / runs['global']['wall_s']:.2f})")
    if "merge" not in skip:
        cfg = base.with_(duration_s=args.merge_duration, scenario="merge")
        runs = run_set(cfg, seeds)
        out["merge"] = runs
        print(f"\n### Late-join scenario (merge): n = {args.agents}, {args.merge_duration:g} s, plant "
              f"{plant_txt}, gap {cfg.merge_gap_m:g} m, transit {cfg.merge_speed_m_s:g} m/s per half, "
              f"off {cfg.merge_engage_s:g} s after contact, {len(seeds)} seeds (0-{seeds[-1]})\n")
        print(table_merge(runs))
        print(f"\nwall: global {runs['global']['wall_s']:.1f} s, pair {runs['pair']['wall_s']:.1f} s "
              f"(pair/global {runs['pair']['wall_s'] / runs['global']['wall_s']:.2f})")
    print(f"\ntotal wall {time.perf_counter() - t_all:.1f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
