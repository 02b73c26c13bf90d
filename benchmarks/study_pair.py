"""Issue 4, "late joiners": the ``pair`` reference against the paper's global reference.

    python benchmarks/study_pair.py --out docs/study/pair   # 20 seeds, ~1 min
    python benchmarks/study_pair.py --quick         # 4 seeds, short runs (smoke)
    python benchmarks/study_pair.py --plant-lag 1   # the same on a lagging vehicle
    python benchmarks/study_pair.py --law field --plant-lag 1 --skip paper   # the field law's late join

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
import math
import sys
import time
from pathlib import Path

import numpy as np

from flockctl.model import ModelParams
from flockctl.model.plant import PlantParams
from flockctl.sim import SimConfig, merge_halves, merge_report, run_many

REFS = ("global", "pair")
HEAD = "| metric | global (the paper) | pair | pair better in (seeds; sign test) |"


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
                    "merge": [merge_report(r) for r in res] if base.scenario == "merge" else None,
                    "results": res}
        print(f"  {base.scenario:6s} {ref:6s} {len(seeds)} seeds x {base.agents} agents x "
              f"{base.duration_s:g} s: {wall:.1f} s wall", file=sys.stderr, flush=True)
    return out


def col(runs: dict, ref: str, key: str, src: str = "summaries") -> np.ndarray:
    return np.array([s[key] for s in runs[ref][src]], dtype=float)


def sign_test_p(k: int, n: int) -> float:
    """Two-sided sign test: probability of a split at least as uneven as k of n under 50/50."""
    if n == 0:
        return float("nan")
    tail = sum(math.comb(n, i) for i in range(min(k, n - k) + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def wins(runs: dict, key: str, src: str, better: str) -> str:
    """Seeds where pair beats global on ``key`` ('lower' / 'higher' is better) out of the seeds
    where they differ (ties, e.g. the same pre-contact minimum, left out), with the sign test's p."""
    g, p = col(runs, "global", key, src), col(runs, "pair", key, src)
    ok = np.isfinite(g) & np.isfinite(p)
    d = (p - g)[ok] if better == "higher" else (g - p)[ok]
    k, n = int(np.sum(d > 1e-9)), int(np.sum(np.abs(d) > 1e-9))
    return f"{k}/{n} (p = {sign_test_p(k, n):.2g})"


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
    lines = [HEAD, "|---|---|---|---|"]
    for name, key, fmt, better in rows:
        lines.append(f"| {name} | {_q(col(runs, 'global', key), fmt)} | {_q(col(runs, 'pair', key), fmt)} "
                     f"| {wins(runs, key, 'summaries', better)} |")
    lines += _sep_cells(runs)
    return "\n".join(lines)


def _sep_cells(runs: dict, src: str = "summaries", low_key: str = "min_separation_all_steps_m",
               coll_key: str = "collisions_max") -> list[str]:
    low = {r: col(runs, r, low_key, src) for r in REFS}
    coll = {r: col(runs, r, coll_key, src) for r in REFS}
    low_row = (
        f"| lowest separation ever (every model step), m: min over seeds (median) | "
        f"{np.nanmin(low['global']):.2f} ({np.nanmedian(low['global']):.2f}) | "
        f"{np.nanmin(low['pair']):.2f} ({np.nanmedian(low['pair']):.2f}) | "
        f"{wins(runs, low_key, src, 'higher')} |"
    )
    coll_row = (
        f"| collisions (pairs < 0.5 m): seeds with any / max pairs | "
        f"{int(np.sum(coll['global'] > 0))} / {int(np.nanmax(coll['global']))} | "
        f"{int(np.sum(coll['pair'] > 0))} / {int(np.nanmax(coll['pair']))} | |"
    )
    return [low_row, coll_row]


def table_merge(runs: dict) -> str:
    lines = [HEAD, "|---|---|---|---|"]
    tc = {r: col(runs, r, "contact_s", "merge") for r in REFS}

    def spread(v: np.ndarray) -> str:
        return f"{np.nanmedian(v):.1f} [{np.nanmin(v):.1f}, {np.nanmax(v):.1f}]"

    lines.append(f"| first contact of the halves, s: median [min, max] | {spread(tc['global'])} | "
                 f"{spread(tc['pair'])} | |")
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
        ("gap between the halves' mean velocities, last 10 s, m/s: median (IQR)",
         "half_velocity_gap_m_s", "{:.3f}", "lower"),
        ("pairs across the halves within r, last 10 s: median (IQR)", "cross_pairs", "{:.1f}", "higher"),
        ("drift apart of the pairs that met (distance at the end - on entry), m: median (IQR)",
         "cross_drift_m", "{:.2f}", "lower"),
        ("median min-separation from contact + 20 s, m: median (IQR)",
         "min_separation_median_after_m", "{:.2f}", "higher"),
        ("lowest separation from contact on (samples), m: median (IQR)", "min_separation_after_m",
         "{:.2f}", "higher"),
    ]
    for name, key, fmt, better in rows:
        lines.append(f"| {name} | {_q(col(runs, 'global', key, 'merge'), fmt)} | "
                     f"{_q(col(runs, 'pair', key, 'merge'), fmt)} | {wins(runs, key, 'merge', better)} |")
    lines += _sep_cells(runs)
    return "\n".join(lines)


def cross_pairs_series(res) -> np.ndarray:
    """(T,) pairs of agents of different halves within r, per sample."""
    half = merge_halves(res.config.agents)
    d = np.linalg.norm(res.pos[:, half][:, :, None] - res.pos[:, ~half][:, None], axis=-1)
    return (d <= res.config.model.radius_m).sum(axis=(1, 2))


def figures(paper: dict | None, merge: dict | None, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    colors = {"global": "tab:red", "pair": "tab:blue"}
    if merge is not None:
        fig, axes = plt.subplots(1, 3, figsize=(15, 4))
        grid = np.arange(-10.0, 55.0, 0.1)
        for ref in REFS:
            series = {"velocity_dispersion": [], "gamma": [], "cross": []}
            for res in merge[ref]["results"]:
                tc = res.extra["merge_contact_s"]
                if not np.isfinite(tc):
                    continue
                tt = res.t - tc
                for key in ("velocity_dispersion", "gamma"):
                    series[key].append(np.interp(grid, tt, res.metrics[key], left=np.nan, right=np.nan))
                series["cross"].append(np.interp(grid, tt, cross_pairs_series(res), left=np.nan,
                                                 right=np.nan))
            for ax, key in zip(axes, ("velocity_dispersion", "gamma", "cross")):
                arr = np.array(series[key])
                ok = np.isfinite(arr).sum(axis=0) >= max(1, arr.shape[0] // 2)
                med = np.full(grid.size, np.nan)
                lo, hi = med.copy(), med.copy()
                med[ok] = np.nanmedian(arr[:, ok], axis=0)
                lo[ok], hi[ok] = np.nanpercentile(arr[:, ok], [25, 75], axis=0)
                ax.plot(grid, med, color=colors[ref], label=f"{ref} (median)")
                ax.fill_between(grid, lo, hi, color=colors[ref], alpha=0.2, lw=0)
        for ax, lab in zip(axes, ("velocity dispersion (m/s)", r"alignment $\gamma$",
                                  "pairs across the halves within r")):
            ax.axvline(0, color="k", lw=0.8, ls=":")
            ax.set_xlabel("time since first contact (s)")
            ax.set_ylabel(lab)
            ax.legend()
        axes[0].set_ylim(0, 1.2)
        axes[1].set_ylim(-0.3, 1.05)
        fig.suptitle("late join (merge scenario), paper's position law, n = 50: median and IQR over seeds")
        fig.tight_layout()
        fig.savefig(out / "merge_timeseries.png", dpi=110)
        plt.close(fig)
        # the end of one seed under each reference
        fig, axes = plt.subplots(1, 2, figsize=(12, 5))
        for ax, ref in zip(axes, REFS):
            res = merge[ref]["results"][0]
            half = merge_halves(res.config.agents)
            for h, c in ((~half, "tab:green"), (half, "tab:purple")):
                tr = res.pos[:, h]
                ax.plot(tr[:, :, 0], tr[:, :, 1], color=c, lw=0.4, alpha=0.5)
                ax.plot(tr[-1, :, 0], tr[-1, :, 1], "o", color=c, ms=3)
            ax.set_title(f"{ref} reference, seed 0: trajectories, last positions (dots)")
            ax.set_aspect("equal")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
        fig.tight_layout()
        fig.savefig(out / "merge_seed0.png", dpi=110)
        plt.close(fig)
    if paper is not None:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for ref in REFS:
            for key, ax in zip(("velocity_dispersion", "gamma"), axes):
                arr = np.array([r.metrics[key] for r in paper[ref]["results"]])
                t = paper[ref]["results"][0].t
                ax.plot(t, np.nanmedian(arr, axis=0), color=colors[ref], label=f"{ref} (median)")
                lo, hi = np.nanpercentile(arr, [25, 75], axis=0)
                ax.fill_between(t, lo, hi, color=colors[ref], alpha=0.2, lw=0)
        axes[0].set_ylabel("velocity dispersion (m/s)")
        axes[1].set_ylabel(r"alignment $\gamma$")
        for ax in axes:
            ax.set_xlabel("t (s)")
            ax.legend()
        fig.suptitle("paper scenario, paper's position law, n = 50: median and IQR over seeds")
        fig.tight_layout()
        fig.savefig(out / "paper_timeseries.png", dpi=110)
        plt.close(fig)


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
    ap.add_argument("--merge-speed", type=float, default=None, help="transit speed per half, m/s (default 1)")
    ap.add_argument("--engage", type=float, default=None,
                    help="transit kept on this long after the first contact, s (default 2)")
    ap.add_argument("--law", choices=["position", "field"], default="position",
                    help="the paper's position law (default) or the field law (issue 10)")
    ap.add_argument("--out", type=Path, help="write the per-seed figures (JSON) and the figures here")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.paper_duration, args.merge_duration = 4, 30.0, 50.0
    seeds = list(range(args.seeds))
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    plant = PlantParams(lag_s=args.plant_lag) if args.plant_lag > 0 else PlantParams()
    extra = {}
    if args.law == "field":  # measured without issue 12's navigation term (it pins each half)
        from flockctl.model.field import FieldParams

        extra["field"] = FieldParams(nav_kx_s2=0.0, nav_kv_s=0.0)
    base = SimConfig(model=ModelParams(model="position"), agents=args.agents, plant=plant,
                     min_spacing_m=args.min_spacing or None, law=args.law, **extra)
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
        if args.merge_speed is not None:
            cfg = cfg.with_(merge_speed_m_s=args.merge_speed)
        if args.engage is not None:
            cfg = cfg.with_(merge_engage_s=args.engage)
        runs = run_set(cfg, seeds)
        out["merge"] = runs
        print(f"\n### Late-join scenario (merge): n = {args.agents}, {args.merge_duration:g} s, plant "
              f"{plant_txt}, gap {cfg.merge_gap_m:g} m, transit {cfg.merge_speed_m_s:g} m/s per half, "
              f"off {cfg.merge_engage_s:g} s after contact, {len(seeds)} seeds (0-{seeds[-1]})\n")
        print(table_merge(runs))
        print(f"\nwall: global {runs['global']['wall_s']:.1f} s, pair {runs['pair']['wall_s']:.1f} s "
              f"(pair/global {runs['pair']['wall_s'] / runs['global']['wall_s']:.2f})")
    print(f"\ntotal wall {time.perf_counter() - t_all:.1f} s")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        dump = {k: ({ref: {kk: vv for kk, vv in d.items() if kk != "results"} for ref, d in v.items()}
                    if k in ("paper", "merge") else v) for k, v in out.items()}
        (args.out / "study_pair.json").write_text(json.dumps(dump, indent=1, default=float) + "\n")
        figures(out.get("paper"), out.get("merge"), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
