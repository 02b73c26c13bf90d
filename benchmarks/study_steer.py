"""Issue 12, steering: station keeping, exact migration and goto with the field law's navigation term.

    python benchmarks/study_steer.py --out docs/study/steer    # 20 seeds, ~4 min on 2 cores
    python benchmarks/study_steer.py --quick                   # 3 seeds (smoke)

The issue's acceptance case: field law, n = 50, first-order lag 1 s, white position noise 2 cm,
spawns >= 1 m apart, 20 seeds (0-19), each command integrated as one ensemble (``run_many``) on
the vehicle-model path (separation checked at every model step); ground truth (the vehicles'
actual state). Three commands: none (station keeping), ``migrate 1,0`` (60 s) and
``goto 60,0`` (100 s); each with the navigation term (the default ``FieldParams``) and without it
(``nav_kx_s2 = nav_kv_s = 0``: the field law before issue 12, whose frame moves at the migration
velocity on top of the flock's own drift).

Also the linear check of the navigation term (docs/model.md section 3.5): one reference displaced
from its anchor, no neighbour: predicted ``s^2 + k_v s + k_x = 0``; measured decay and overshoot.

Prints markdown tables (the figures in docs/model.md) and writes ``tables.md``, ``results.json``
and figures to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from flockctl.model import ModelParams
from flockctl.model.field import FieldParams, ReferenceState, field_agent_step
from flockctl.model.plant import NoiseParams, PlantParams
from flockctl.sim import SimConfig, run_many

COMMANDS = {
    "none (station keeping)": dict(duration_s=60.0),
    "migrate 1,0": dict(migrate_m_s=(1.0, 0.0), duration_s=60.0),
    "goto 60,0": dict(goto_m=(60.0, 0.0), duration_s=100.0),
}
NAV_OFF = FieldParams(nav_kx_s2=0.0, nav_kv_s=0.0)


def per_seed(res) -> dict[str, float]:
    """The issue's figures of one run (ground truth)."""
    cfg = res.config
    t = res.t
    after30 = t >= 30.0 - 1e-9
    vc = res.vel.mean(axis=1)
    target = np.zeros(cfg.dim) if cfg.migration is None else cfg.migration
    disp = res.metrics["velocity_dispersion"]
    out = {
        "centroid_speed_max_after_30s_m_s": float(np.linalg.norm(vc[after30], axis=1).max()),
        "centroid_vel_error_max_after_30s_m_s": float(np.linalg.norm(vc[after30] - target, axis=1).max()),
        "centroid_speed_final_m_s": float(np.linalg.norm(vc[-1])),
        "dispersion_max_after_30s_m_s": float(disp[after30].max()),
        "dispersion_mean_after_30s_m_s": float(disp[after30].mean()),
        "min_separation_after_1s_m": float(res.metrics["min_separation"][t >= 1.0 - 1e-9].min()),
        "min_separation_all_steps_m": float(res.extra["min_separation_steps_m"]),
        "gamma_mean_after_30s": float(np.nanmean(res.metrics["gamma"][after30])),
        "centroid_travel_m": float(np.linalg.norm(res.pos[-1].mean(axis=0) - res.pos[0].mean(axis=0))),
    }
    if cfg.goto_m is not None:
        out["goto_error_final_m"] = float(np.linalg.norm(res.pos[-1].mean(axis=0) - np.asarray(cfg.goto_m)))
    return out


def run_case(base: SimConfig, seeds: list[int], label: str) -> dict:
    t0 = time.perf_counter()
    res = run_many([base.with_(seed=s) for s in seeds], plant_path=True)
    wall = time.perf_counter() - t0
    print(f"  {label}: {len(seeds)} seeds x {base.agents} agents x {base.duration_s:g} s, "
          f"{wall:.0f} s wall", file=sys.stderr, flush=True)
    rows = [per_seed(r) for r in res]
    series = {
        "t": res[0].t.tolist(),
        "centroid_speed": np.array([np.linalg.norm(r.vel.mean(axis=1), axis=1) for r in res]).tolist(),
        "dispersion": np.array([r.metrics["velocity_dispersion"] for r in res]).tolist(),
    }
    if base.goto_m is not None:
        series["goto_distance"] = np.array([np.linalg.norm(r.pos.mean(axis=1) - np.asarray(base.goto_m), axis=1)
                                            for r in res]).tolist()
    return {"seeds": seeds, "rows": rows, "series": series, "wall_s": wall}


def _stat(rows: list[dict], key: str, fmt: str = "{:.3f}") -> str:
    v = np.array([r[key] for r in rows if key in r], dtype=float)
    if v.size == 0:
        return "-"
    return f"{fmt.format(np.median(v))} [{fmt.format(v.min())}, {fmt.format(v.max())}]"


def _worst(rows: list[dict], key: str, how=max) -> float:
    return float(how(r[key] for r in rows))


def verdicts(cmd: str, rows: list[dict]) -> tuple[str, bool]:
    """The issue's criteria for one command over all seeds (every seed must hold)."""
    checks = [
        ("dispersion after 30 s <= 0.1", _worst(rows, "dispersion_max_after_30s_m_s") <= 0.1),
        ("no pair < 0.5 m after 1 s", _worst(rows, "min_separation_after_1s_m", min) >= 0.5),
    ]
    if cmd.startswith("none"):
        checks.append(("centroid speed after 30 s <= 0.05", _worst(rows, "centroid_speed_max_after_30s_m_s") <= 0.05))
    elif cmd.startswith("migrate"):
        checks.append(("centroid velocity within 0.05 of (1, 0)",
                       _worst(rows, "centroid_vel_error_max_after_30s_m_s") <= 0.05))
        checks.append(("gamma >= 0.95", _worst(rows, "gamma_mean_after_30s", min) >= 0.95))
    else:
        checks.append(("within 2 m of the goal", _worst(rows, "goto_error_final_m") <= 2.0))
        checks.append(("final speed < 0.1", _worst(rows, "centroid_speed_final_m_s") < 0.1))
    ok = all(c for _, c in checks)
    return "; ".join(f"{name}: {'yes' if c else 'NO'}" for name, c in checks), ok


def table(results: dict) -> str:
    lines = [
        "| command | law | centroid speed after 30 s, m/s (max over time) | centroid velocity error after 30 s, m/s | "
        "goto: final distance to goal, m / final speed, m/s | dispersion after 30 s, m/s (max over time) | "
        "lowest separation after 1 s, m | lowest separation ever (every step), m | gamma after 30 s | all 20 seeds hold |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for cmd, by_law in results.items():
        for law, res in by_law.items():
            rows = res["rows"]
            goto = (f"{_stat(rows, 'goto_error_final_m', '{:.2f}')} / {_stat(rows, 'centroid_speed_final_m_s')}"
                    if "goto_error_final_m" in rows[0] else "-")
            text, ok = verdicts(cmd, rows)
            lines.append(
                f"| {cmd} | {law} | {_stat(rows, 'centroid_speed_max_after_30s_m_s')} | "
                f"{_stat(rows, 'centroid_vel_error_max_after_30s_m_s') if not cmd.startswith('goto') else '-'} | "
                f"{goto} | {_stat(rows, 'dispersion_max_after_30s_m_s')} | "
                f"{_stat(rows, 'min_separation_after_1s_m', '{:.2f}')} | "
                f"{_stat(rows, 'min_separation_all_steps_m', '{:.2f}')} | "
                f"{_stat(rows, 'gamma_mean_after_30s')} | {'yes' if ok else 'NO'} ({text}) |")
    return "\n".join(lines)


def ideal_table(seeds: list[int], agents: int) -> str:
    """What the navigation term does to the paper's behaviour: ideal agents (the paper's), exact
    positions, 60 s; the paper's position law, the field law without and with navigation."""
    from flockctl.sim import summarize

    base = SimConfig(agents=agents, duration_s=60.0, min_spacing_m=1.0)
    cases = [
        ("paper's position law (eq. 2)", base.with_(law="paper")),
        ("field, navigation off", base.with_(law="field", field=NAV_OFF)),
        ("field + navigation, no command (station keeping)", base.with_(law="field")),
        ("field + navigation, migrate 1,0", base.with_(law="field", migrate_m_s=(1.0, 0.0))),
    ]
    lines = ["| law | centroid speed after 30 s, m/s | gamma after 20 s | median min-separation after 20 s, m | "
             "formation rigidity after 20 s, m | velocity dispersion after 30 s, m/s | lowest separation ever, m |",
             "|---|---|---|---|---|---|---|"]
    for label, cfg in cases:
        res = run_many([cfg.with_(seed=s) for s in seeds], plant_path=True)
        sm = [summarize(r) for r in res]
        print(f"  ideal: {label}", file=sys.stderr, flush=True)

        def q(key, fmt="{:.3f}"):
            v = np.array([x[key] for x in sm], dtype=float)
            return f"{fmt.format(np.median(v))} [{fmt.format(v.min())}, {fmt.format(v.max())}]"

        lines.append(f"| {label} | {q('centroid_speed_max_after_30s_m_s')} | {q('gamma_mean_after_20s')} | "
                     f"{q('min_separation_median_after_20s_m', '{:.2f}')} | {q('formation_rigidity_m')} | "
                     f"{q('velocity_dispersion_after_30s_m_s')} | {q('min_separation_all_steps_m', '{:.2f}')} |")
    return "\n".join(lines)


def linear_check(fp: FieldParams) -> dict:
    """One reference 1 cm from its anchor, no neighbour: the navigation term alone, D / D(0).

    Linearised: ``D'' + (k_v + c) D' + k_x D = 0`` with the per-step tanh drag ``c`` (section 1:
    ~ (|v| / v_max)^2 / dt, 5e-5 1/s at the few mm/s of a 1 cm displacement; 0.55 1/s at the
    0.37 m/s a 1 m displacement reaches, which slows that one by 5 % at 2 s); with the defaults
    (k_v = 2 sqrt(k_x)) a double root at ``-sqrt(k_x)``: ``D(t) = (1 + w t) e^{-w t}``, no
    overshoot. Returns predicted roots, the measured and predicted D at 1, 2, 4 s, the
    measured overshoot (relative)."""
    p = ModelParams()
    d0 = 0.01
    ref = ReferenceState(np.array([d0, 0.0]), np.zeros(2))
    D = [1.0]
    steps = 800
    for k in range(steps):
        ref, _, _ = field_agent_step(ref, ref.pos_m, np.zeros(2), np.empty((0, 2)), np.empty((0, 2)),
                                     k * p.dt_s, p, fp)
        D.append(float(ref.pos_m[0]) / d0)
    t = np.arange(steps + 1) * p.dt_s
    roots = np.roots([1.0, fp.nav_kv_s, fp.nav_kx_s2])
    w = float(np.sqrt(fp.nav_kx_s2))
    pred = (1 + w * t) * np.exp(-w * t) if abs(fp.nav_kv_s - 2 * w) < 1e-12 else None
    out = {"roots": [complex(r) for r in roots], "t": t.tolist(), "D": D}
    for tt in (1.0, 2.0, 4.0):
        i = int(round(tt / p.dt_s))
        out[f"D_{tt:g}s"] = D[i]
        out[f"D_pred_{tt:g}s"] = float(pred[i]) if pred is not None else None
    out["overshoot_m"] = float(max(0.0, -min(D)))
    return out


def figures(results: dict, lin: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for ax, (cmd, by_law) in zip(axes, results.items()):
        for law, res in by_law.items():
            s = res["series"]
            t = np.array(s["t"])
            y = np.array(s["goto_distance"] if "goto_distance" in s else s["centroid_speed"])
            med = np.median(y, axis=0)
            line, = ax.plot(t, med, label=f"{law} (median)")
            ax.fill_between(t, y.min(axis=0), y.max(axis=0), alpha=0.2, color=line.get_color())
        ax.set_title(cmd)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("centroid distance to the goal (m)" if cmd.startswith("goto") else "centroid speed (m/s)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("n = 50, lag 1 s, noise 2 cm, 20 seeds (band: min-max)")
    fig.tight_layout()
    fig.savefig(out / "centroid.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    for cmd, by_law in results.items():
        res = by_law["field + navigation"]
        s = res["series"]
        ax.plot(s["t"], np.max(np.array(s["dispersion"]), axis=0), label=cmd)
    ax.axhline(0.1, color="k", ls="--", lw=0.8)
    ax.set_ylim(0, 0.5)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("velocity dispersion, max over seeds (m/s)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "dispersion.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(lin["t"], lin["D"], label="measured (field_agent_step)")
    t = np.array(lin["t"])
    w = 1.0
    ax.plot(t, (1 + w * t) * np.exp(-w * t), "--", label="predicted (1 + t) exp(-t)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("(reference - anchor) / initial")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "linear_check.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/study_steer"))
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--agents", type=int, default=50)
    ap.add_argument("--quick", action="store_true", help="3 seeds")
    ap.add_argument("--skip-nav-off", action="store_true", help="only the field law with navigation")
    ap.add_argument("--skip-ideal", action="store_true", help="no ideal-agent table")
    args = ap.parse_args(argv)
    seeds = list(range(3 if args.quick else args.seeds))
    args.out.mkdir(parents=True, exist_ok=True)
    base = SimConfig(law="field", agents=args.agents, plant=PlantParams(lag_s=1.0),
                     noise=NoiseParams(white_m=0.02), min_spacing_m=1.0)
    results: dict = {}
    for cmd, kw in COMMANDS.items():
        results[cmd] = {}
        laws = [("field + navigation", FieldParams())]
        if not args.skip_nav_off and "goto_m" not in kw:
            laws.append(("field, navigation off (before)", NAV_OFF))
        for law, fp in laws:
            results[cmd][law] = run_case(base.with_(field=fp, **kw), seeds, f"{cmd}, {law}")
    lin = linear_check(FieldParams())
    ideal = None if args.skip_ideal else ideal_table(seeds, args.agents)
    md = [f"### Steering: n = {args.agents}, lag 1 s, noise 0.02 m, spawns >= 1 m apart, "
          f"{len(seeds)} seeds: median [min, max] over seeds", "", table(results), "",
          "### Linear check of the navigation term (one reference 1 cm from its anchor, no neighbour; D / D(0))", "",
          "| roots of s^2 + k_v s + k_x | D(1 s) measured / predicted | D(2 s) | D(4 s) | overshoot |",
          "|---|---|---|---|---|",
          f"| {', '.join(f'{r.real:.3f}{r.imag:+.3f}j' for r in lin['roots'])} | "
          f"{lin['D_1s']:.4f} / {lin['D_pred_1s']:.4f} | {lin['D_2s']:.4f} / {lin['D_pred_2s']:.4f} | "
          f"{lin['D_4s']:.4f} / {lin['D_pred_4s']:.4f} | {lin['overshoot_m']:.1e} |"]
    if ideal is not None:
        md += ["", f"### Ideal agents (the paper's), exact positions, n = {args.agents}, 60 s, {len(seeds)} seeds: "
               "median [min, max]", "", ideal]
    text = "\n".join(md)
    print(text)
    (args.out / "tables.md").write_text(text + "\n")
    js = {cmd: {law: {"seeds": r["seeds"], "rows": r["rows"], "wall_s": r["wall_s"]} for law, r in by.items()}
          for cmd, by in results.items()}
    js["linear_check"] = {k: v for k, v in lin.items() if k not in ("t", "D", "roots")}
    (args.out / "results.json").write_text(json.dumps(js, indent=1) + "\n")
    figures(results, lin, args.out)
    ok = all(verdicts(cmd, by["field + navigation"]["rows"])[1] for cmd, by in results.items())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
