"""The field-law study: the paper's law and the field law on lagging, noisy vehicles.

One command (about 20-30 min on 2 cores with the defaults)::

    python benchmarks/study_field.py            # >= 20 seeds, n = 10, 50, 200
    python benchmarks/study_field.py --quick    # 4 seeds, shorter: a smoke run

Prints the tables and writes docs-ready markdown and figures to ``docs/study/`` (``--out``):
``tables.md``, ``results.json``, ``lag_sweep.png``, ``noise_sweep.png``, ``linear_check.png``,
``discretization.png``.

Every plant run uses a minimum-spacing initial placement (1 m; the paper's uniform square
otherwise, velocities unchanged): the paper's plain uniform square can spawn agents 0.2-0.4 m
apart at t = 0, which would make "no pair ever closer than 0.5 m" a property of the random
placement rather than of the law. Separation is measured at every model step (0.01 s), from t = 0.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from flockctl.model import ModelParams, accel_batch, find_pairs, saturate_speed
from flockctl.model.plant import NoiseParams, PlantParams, PlantState, plant_step
from flockctl.sim import SimConfig, run_many

ROOT = Path(__file__).resolve().parents[1]
LAWS = {"paper": "paper's position law", "field": "field law"}


def cfg_for(law: str, n: int, *, lag: float = 1.0, noise: float = 0.02, walk: float = 0.0,
            migrate: tuple | None = None, duration: float = 50.0, plant_kind: str = "lag",
            rate: float | None = None, threshold_k: float = 0.1) -> SimConfig:
    plant = PlantParams(kind=plant_kind, lag_s=lag)
    return SimConfig(agents=n, duration_s=duration, law=law, plant=plant,
                     model=ModelParams(threshold_k=threshold_k),
                     noise=NoiseParams(white_m=noise, walk_m=walk), migrate_m_s=migrate,
                     min_spacing_m=1.0, control_rate_hz=rate)


def ensemble(cfg: SimConfig, seeds: list[int]) -> dict:
    t0 = time.perf_counter()
    runs = run_many([cfg.with_(seed=s) for s in seeds], plant_path=True)
    sums = [r.summary() for r in runs]
    disp = np.array([s["velocity_dispersion_after_30s_m_s"] for s in sums])
    sep = np.array([s["min_separation_all_steps_m"] for s in sums])
    gam = np.array([s["gamma_mean_after_30s"] for s in sums])
    med_sep = np.array([s["min_separation_median_after_20s_m"] for s in sums])
    out = {
        "disp_median": float(np.median(disp)), "disp_p90": float(np.quantile(disp, 0.9)),
        "disp_max": float(disp.max()), "disp_ok_share": float(np.mean(disp <= 0.1)),
        "sep_min": float(sep.min()), "sep_median": float(np.median(sep)),
        "sep_med_after20_median": float(np.median(med_sep)),
        "gamma_median": float(np.median(gam)), "gamma_min": float(gam.min()),
        "wall_s": time.perf_counter() - t0, "seeds": len(seeds),
    }
    if "tracking_error_max_m" in sums[0]:
        out["track_max"] = float(max(s["tracking_error_max_m"] for s in sums))
        out["tether_samples"] = int(sum(s["tether_active_samples"] for s in sums))
    return out


def holds(r: dict, migrate: bool = False) -> bool:
    ok = r["disp_median"] <= 0.1 and r["sep_min"] >= 0.5
    return ok and (r["gamma_median"] >= 0.95 if migrate else True)


def fmt_row(label: str, r: dict, migrate: bool = False) -> str:
    return (f"| {label} | {r['disp_median']:.3f} ({r['disp_p90']:.3f} / {r['disp_max']:.3f}) "
            f"| {100 * r['disp_ok_share']:.0f}% | {r['sep_min']:.2f} ({r['sep_median']:.2f}) "
            f"| {r['sep_med_after20_median']:.2f} | {r['gamma_median']:.3f} ({r['gamma_min']:.3f}) "
            f"| {'yes' if holds(r, migrate) else 'NO'} |")


HEAD = ("| case | velocity dispersion after 30 s, m/s: median (p90 / max) | seeds <= 0.1 | "
        "lowest separation ever, m: min (median) | median min-separation after 20 s, m | "
        "gamma after 30 s: median (min) | holds |\n|---|---|---|---|---|---|---|")


# ----------------------------------------------------------------------------------------------
# Linearised checks (small, deterministic, no flock)


def tracking_poles(tau: float, kp: float) -> np.ndarray:
    return np.roots([tau, 1.0, kp])


def paper_lag_poles(tau: float, lam: float, c: float = 0.0) -> np.ndarray:
    return np.roots([tau, 1.0 + tau * c, c, lam])


def measure_tracking(tau: float, kp: float, dt: float = 0.01, T: float = 30.0):
    """One vehicle, first-order lag, reference at rest 1 m away: e(t) = p_ref - p."""
    pl = PlantParams(lag_s=tau)
    st = PlantState.start(np.zeros((1, 2)), np.zeros((1, 2)), pl, NoiseParams())
    ref = np.array([[1.0, 0.0]])
    ts, es = [], []
    for k in range(int(T / dt)):
        cmd = kp * (ref - st.pos_m)
        st = plant_step(st, cmd, dt, pl)
        ts.append((k + 1) * dt)
        es.append(ref[0, 0] - st.pos_m[0, 0])
    return np.array(ts), np.array(es)


def measure_paper_pair(tau: float, dt: float = 0.01, T: float = 16.0, amp: float = 1e-4):
    """Two agents of the paper's law (t >> 1/k, so w = k |N|), first-order lag, from rest at the
    equilibrium spacing with a small radial perturbation: the distance error over time."""
    p = ModelParams()
    w = p.threshold_k * 1.0
    # Equilibrium along x with d0 = 2 m: (1 + w) d - 1 - w d0 = 0  ->  d* = (1 + w d0) / (1 + w)
    d0 = 2.0
    dstar = (1 + w * d0) / (1 + w)
    pos0 = np.array([[0.0, 0.0], [d0, 0.0]])
    pos = np.array([[0.0, 0.0], [dstar + amp, 0.0]])
    pl = PlantParams(lag_s=tau)
    st = PlantState.start(pos, np.zeros((2, 2)), pl, NoiseParams())
    v_int = np.zeros((2, 2))
    ts, es = [], []
    for k in range(int(T / dt)):
        a = accel_batch(st.pos_m, 1e3, p, pos0_m=pos0).accel
        v_int = saturate_speed(v_int + a * dt, p.max_speed_m_s)
        st = plant_step(st, v_int, dt, pl)
        ts.append((k + 1) * dt)
        es.append(st.pos_m[1, 0] - st.pos_m[0, 0] - dstar)
    lam = 2.0 * (1.0 + w)  # relative radial coordinate: d'' = -2 (1 + w) (d - d*)
    return np.array(ts), np.array(es), lam


def envelope_rate(t: np.ndarray, e: np.ndarray, t_from: float, t_to: float) -> tuple[float, float]:
    """Growth rate (1/s) of the peak envelope and mean period (s) between zero crossings."""
    sel = (t >= t_from) & (t <= t_to)
    tt, ee = t[sel], e[sel]
    a = np.abs(ee)
    peaks = [i for i in range(1, len(a) - 1) if a[i] >= a[i - 1] and a[i] > a[i + 1]]
    zc = np.flatnonzero(np.sign(ee[1:]) != np.sign(ee[:-1]))
    period = float(2 * np.mean(np.diff(tt[zc]))) if zc.size > 2 else float("nan")
    if len(peaks) < 3:
        return float("nan"), period
    rate = float(np.polyfit(tt[peaks], np.log(a[peaks]), 1)[0])
    return rate, period


# ----------------------------------------------------------------------------------------------
# Discretization: per-step tanh (the paper) vs integrate unsaturated, saturate only the output


def run_discretization(seed: int, unsaturated: bool, T: float = 100.0):
    p = ModelParams()
    cfg = SimConfig(seed=seed)
    from flockctl.sim import initial_conditions

    pos, vel = initial_conditions(cfg, np.random.default_rng(seed))
    pos0 = pos.copy()
    u = vel.copy()
    v = vel.copy()
    steps = int(T / p.dt_s)
    t_s, msep = [], []
    for k in range(steps):
        a = accel_batch(pos, k * p.dt_s, p, pos0_m=pos0).accel
        if unsaturated:
            u = u + a * p.dt_s
            v = saturate_speed(u, p.max_speed_m_s)
        else:
            v = saturate_speed(v + a * p.dt_s, p.max_speed_m_s)
        pos = pos + v * p.dt_s
        if k % 10 == 9:
            I, J = find_pairs(pos, 7.5)
            d = np.linalg.norm(pos[J] - pos[I], axis=1)
            t_s.append((k + 1) * p.dt_s)
            msep.append(d.min() if d.size else np.nan)
    return np.array(t_s), np.array(msep)


# ----------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="4 seeds, n = 10 and 50 only, 40 s")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "study")
    ap.add_argument("--sizes", default="", help="comma list of flock sizes for the main table")
    ap.add_argument("--threshold-k", type=float, default=0.1, help="the paper's k (0.1 is its n = 50 value)")
    ap.add_argument("--skip", default="", help="comma list of sections to skip: main,ideal,lag,noise,px4,linear,disc")
    args = ap.parse_args(argv)
    seeds = list(range(4 if args.quick else args.seeds))
    sizes = [10, 50] if args.quick else [10, 50, 200]
    if args.sizes:
        sizes = [int(x) for x in args.sizes.split(",")]
    kk = args.threshold_k
    dur = 40.0 if args.quick else 50.0
    skip = set(filter(None, args.skip.split(",")))
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    res_path = out / "results.json"
    results = json.loads(res_path.read_text()) if res_path.exists() else {}
    md: list[str] = []

    def save():
        res_path.write_text(json.dumps(results, indent=1) + "\n")

    def say(line: str = "") -> None:
        print(line, flush=True)
        md.append(line)

    say(f"Seeds {seeds[0]}..{seeds[-1]} ({len(seeds)}), duration {dur:g} s, model step 0.01 s, "
        "minimum-spacing placement 1 m, separation checked at every model step from t = 0.")
    say("'holds': median dispersion <= 0.1 m/s, lowest separation over all seeds and steps >= 0.5 m"
        " (and, with migration, median gamma >= 0.95).")
    say()

    if "main" not in skip:
        say("#### Lag 1.0 s, position noise 0.02 m (the issue's acceptance case)"
            + (f", threshold k = {kk:g}" if kk != 0.1 else ""))
        say()
        say(HEAD)
        results.setdefault("main", {})
        for n in sizes:
            for mig in (None, (1.0, 0.0)):
                for law in ("paper", "field"):
                    key = f"{law} n={n} mig={mig}"
                    r = ensemble(cfg_for(law, n, migrate=mig, duration=dur, threshold_k=kk), seeds)
                    results["main"][key] = r
                    say(fmt_row(f"{LAWS[law]}, n = {n}{', migrate 1,0 m/s' if mig else ''}", r, bool(mig)))
                    save()
        say()

    if "ideal" not in skip:
        say("#### Ideal plant (the paper's agents), n = 50, 100 s: does the field law keep the paper's claims?")
        say()
        say("| law | gamma after 20 s: median | median min-separation after 20 s, m | formation rigidity, m | velocity dispersion after 30 s, m/s |")
        say("|---|---|---|---|---|")
        results.setdefault("ideal", {})
        for label, cfg in (
            ("posvel (paper eq. 1)", SimConfig(model=ModelParams(model="posvel"))),
            ("position (paper eq. 2)", SimConfig()),
            ("nothreshold", SimConfig(model=ModelParams(model="nothreshold"))),
            ("field (reference model, k_p = 1)", SimConfig(law="field")),
        ):
            if args.quick:
                cfg = cfg.with_(duration_s=60.0)
            runs = run_many([cfg.with_(seed=s) for s in seeds], plant_path=cfg.law == "field")
            sums = [r.summary() for r in runs]
            med = lambda k: float(np.median([s[k] for s in sums]))
            r = {k: med(k) for k in ("gamma_mean_after_20s", "min_separation_median_after_20s_m",
                                     "formation_rigidity_m", "velocity_dispersion_after_30s_m_s")}
            results["ideal"][label] = r
            say(f"| {label} | {r['gamma_mean_after_20s']:.3f} | {r['min_separation_median_after_20s_m']:.2f} "
                f"| {r['formation_rigidity_m']:.3f} | {r['velocity_dispersion_after_30s_m_s']:.3f} |")
            save()
        say()

    lags = [0.0, 0.3, 0.6, 1.0, 1.5]
    noises = [0.0, 0.02, 0.1, 0.5]
    if "lag" not in skip:
        say("#### Lag sweep (n = 50, noise 0.02 m)")
        say()
        say(HEAD)
        results.setdefault("lag", {})
        for lag in lags:
            for law in ("paper", "field"):
                r = ensemble(cfg_for(law, 50, lag=lag, duration=dur), seeds)
                results["lag"][f"{law} {lag}"] = r
                say(fmt_row(f"{LAWS[law]}, lag {lag:g} s", r))
                save()
        say()
    if "noise" not in skip:
        say("#### Noise sweep (n = 50, lag 1.0 s; the last rows add a GNSS-like wandering bias)")
        say()
        say(HEAD)
        results.setdefault("noise", {})
        for noise, walk in [(x, 0.0) for x in noises] + [(0.02, 0.5)]:
            for law in ("paper", "field"):
                r = ensemble(cfg_for(law, 50, noise=noise, walk=walk, duration=dur), seeds)
                results["noise"][f"{law} {noise} {walk}"] = r
                say(fmt_row(f"{LAWS[law]}, noise {noise:g} m" + (f" + walk {walk:g} m" if walk else ""), r))
                save()
        say()
    if "px4" not in skip:
        say("#### PX4-like velocity PI (fitted to SIH), control rate (n = 50, noise 0.02 m)")
        say()
        say(HEAD)
        results.setdefault("px4", {})
        for label, kw in (("px4 PI, every step", dict(plant_kind="px4")),
                          ("px4 PI, 20 Hz", dict(plant_kind="px4", rate=20.0)),
                          ("lag 1 s, 10 Hz", dict(rate=10.0))):
            for law in ("paper", "field"):
                r = ensemble(cfg_for(law, 50, duration=dur, **kw), seeds)
                results["px4"][f"{law} {label}"] = r
                say(fmt_row(f"{LAWS[law]}, {label}", r))
                save()
        say()

    if "linear" not in skip:
        say("#### Linearised predictions vs simulation")
        say()
        say("| system | predicted roots | predicted rate (1/s) / period (s) | measured rate / period |")
        say("|---|---|---|---|")
        lin = {}
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(12, 4))
        for tau, kp in ((1.0, 1.0), (1.0, 0.5), (0.5, 1.5), (1.0, 2.0)):
            roots = tracking_poles(tau, kp)
            dom = roots[np.argmax(roots.real)]
            t, e = measure_tracking(tau, kp)
            rate, period = envelope_rate(t, e, 0.5, 25.0)
            pred_period = 2 * math.pi / abs(dom.imag) if abs(dom.imag) > 1e-9 else float("nan")
            lin[f"track tau={tau} kp={kp}"] = dict(pred_rate=dom.real, pred_period=pred_period, rate=rate, period=period)
            say(f"| field tracking, tau {tau:g} s, k_p {kp:g}: tau s^2 + s + k_p | "
                f"{', '.join(f'{z.real:.3f}{z.imag:+.3f}j' for z in roots)} | {dom.real:.3f} / {pred_period:.2f} "
                f"| {rate:.3f} / {period:.2f} |")
            axes[0].plot(t, e, label=f"tau {tau:g}, k_p {kp:g}")
        axes[0].set_title("field law: tracking error after a 1 m reference offset")
        axes[0].set_xlabel("t (s)"); axes[0].set_ylabel("p_ref - p (m)"); axes[0].grid(alpha=.3); axes[0].legend()
        for tau in (0.3, 1.0):
            t, e, lam = measure_paper_pair(tau)
            roots = paper_lag_poles(tau, lam)
            dom = roots[np.argmax(roots.real)]
            rate, period = envelope_rate(t, e, 2.0, 16.0)
            lin[f"paper tau={tau}"] = dict(pred_rate=dom.real, pred_period=2 * math.pi / abs(dom.imag), rate=rate, period=period)
            say(f"| paper's law, 2 agents, tau {tau:g} s: tau s^3 + s^2 + lambda, lambda = {lam:.2f} | "
                f"{', '.join(f'{z.real:.3f}{z.imag:+.3f}j' for z in roots)} | {dom.real:.3f} / {2 * math.pi / abs(dom.imag):.2f} "
                f"| {rate:.3f} / {period:.2f} |")
            axes[1].semilogy(t, np.abs(e), label=f"paper's law, tau {tau:g} s")
        axes[1].set_title("paper's law with lag: |distance error| of a perturbed pair")
        axes[1].set_xlabel("t (s)"); axes[1].grid(alpha=.3); axes[1].legend()
        fig.tight_layout(); fig.savefig(out / "linear_check.png", dpi=110); plt.close(fig)
        results["linear"] = lin
        save()
        say()

    if "disc" not in skip:
        say("#### Discretization: per-step tanh (the paper's form) vs an unsaturated integrator saturated at the output")
        say()
        say("| form | min separation after 20 s, per seed (m) | median |")
        say("|---|---|---|")
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        disc = {}
        for uns, label in ((False, "per-step tanh (implemented)"), (True, "unsaturated state, saturated output")):
            mins = []
            for s in seeds[:5]:
                t, ms = run_discretization(s, uns)
                mins.append(float(np.nanmin(ms[t >= 20])))
                if s == 0:
                    ax.plot(t, ms, label=label)
            disc[label] = mins
            say(f"| {label} | {', '.join(f'{x:.2f}' for x in mins)} | {np.median(mins):.2f} |")
        ax.set_xlabel("t (s)"); ax.set_ylabel("minimum separation (m)"); ax.grid(alpha=.3); ax.legend()
        ax.set_title("position law, n = 50, seed 0"); fig.tight_layout()
        fig.savefig(out / "discretization.png", dpi=110); plt.close(fig)
        results["disc"] = disc
        save()
        say()

    # Where each law holds: figures from the sweeps.
    if "lag" in results or "noise" in results:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        for name, xs, keyf, xlabel in (
            ("lag", lags, lambda law, x: f"{law} {x}", "plant lag tau (s)"),
            ("noise", noises, lambda law, x: f"{law} {x} 0.0", "position noise (m, std)"),
        ):
            if name not in results:
                continue
            fig, axes = plt.subplots(1, 2, figsize=(12, 4))
            for law in ("paper", "field"):
                rows = [results[name].get(keyf(law, x)) for x in xs]
                ok = [r is not None for r in rows]
                xx = [x for x, o in zip(xs, ok) if o]
                rr = [r for r in rows if r is not None]
                axes[0].semilogy(xx, [max(r["disp_median"], 1e-4) for r in rr], "o-", label=LAWS[law])
                axes[0].fill_between(xx, [max(r["disp_median"], 1e-4) for r in rr],
                                     [max(r["disp_p90"], 1e-4) for r in rr], alpha=0.2)
                axes[1].plot(xx, [r["sep_min"] for r in rr], "o-", label=LAWS[law])
            axes[0].axhline(0.1, color="k", ls="--", lw=0.8, label="0.1 m/s")
            axes[1].axhline(0.5, color="k", ls="--", lw=0.8, label="0.5 m")
            axes[0].set_ylabel("velocity dispersion after 30 s (m/s), median-p90")
            axes[1].set_ylabel("lowest separation, all seeds and steps (m)")
            for ax in axes:
                ax.set_xlabel(xlabel); ax.grid(alpha=.3); ax.legend()
            fig.suptitle(f"where each law holds ({name} sweep, n = 50, {len(seeds)} seeds)")
            fig.tight_layout(); fig.savefig(out / f"{name}_sweep.png", dpi=110); plt.close(fig)

    (out / "tables.md").write_text("\n".join(md) + "\n")
    print(f"\nwrote {out}/tables.md, results.json and figures", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
