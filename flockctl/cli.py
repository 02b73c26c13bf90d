"""The ``flockctl`` command line: a thin layer over the library.

    flockctl sim       batch simulation of the paper's scenario (or a config)
    flockctl compare   every law on the same seeds: the paper's Table 1, measured
    flockctl sweep     a crossed grid of batch runs, locally or on a Dask cluster
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Sequence

from flockctl.errors import FlockctlError
from flockctl.logs import configure as configure_logs

log = logging.getLogger("flockctl")


def _progress(enabled: bool, description: str):
    """A rich progress bar (stderr) or a no-op; returns (callback, context manager)."""
    import contextlib

    if not enabled:
        return (lambda *a: None), contextlib.nullcontext()
    from rich.progress import BarColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

    prog = Progress(
        "[progress.description]{task.description}", BarColumn(),
        "[progress.percentage]{task.percentage:>3.0f}%", TimeElapsedColumn(), TimeRemainingColumn(),
        transient=True,
    )
    task = prog.add_task(description, total=1.0)

    def cb(done: int, total: int, label: str | None = None) -> None:
        if label:
            prog.update(task, description=f"{description} [{label}]")
        prog.update(task, completed=done / max(total, 1))

    return cb, prog


def _add_sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="TOML file ([model], [sim]); see configs/paper.toml")
    p.add_argument("--model", dest="model_name", choices=["position", "posvel", "nothreshold", "field"],
                   help="flocking law (default: the config's, else position); field = reference-model "
                        "flocking around the position model (the law for real vehicles)")
    p.add_argument("--agents", type=int, help="number of agents (default 50)")
    p.add_argument("--dim", type=int, choices=[2, 3], help="space dimension (default 2)")
    p.add_argument("--duration", dest="duration_s", type=float, help="seconds (default 100)")
    p.add_argument("--dt", dest="dt_s", type=float, help="model step, s (default 0.01)")
    p.add_argument("--sample", dest="sample_period_s", type=float,
                   help="sampling period of the outputs, s (default 0.1)")
    p.add_argument("--square", dest="square_side_m", type=float,
                   help="side of the initial square, m (default 25 x sqrt(N/50))")
    g = p.add_argument_group("vehicle model and field law")
    g.add_argument("--plant-lag", dest="plant_lag_s", type=float,
                   help="first-order velocity tracking time constant, s (0 = ideal agents, default)")
    g.add_argument("--plant", dest="plant_kind", choices=["lag", "px4"],
                   help="velocity tracking: lag (first order) or px4 (PI + accel limit fitted to PX4 SIH)")
    g.add_argument("--position-noise", dest="noise_white_m", type=float,
                   help="white position measurement noise, m (std per axis)")
    g.add_argument("--noise-walk", dest="noise_walk_m", type=float,
                   help="GNSS-like wandering bias, m (stationary std; correlation time [noise] walk_tau_s)")
    g.add_argument("--control-rate", dest="control_rate_hz", type=float,
                   help="control loop rate, Hz (default: every model step)")
    g.add_argument("--migrate", dest="migrate", type=_vector,
                   help="common migration velocity VX,VY[,VZ], m/s (default 0: the field law keeps "
                        "station)")
    g.add_argument("--goto", dest="goto", type=_vector,
                   help="field law: bring the flock's centroid to the point E,N[,U] (m) and stop there")
    g.add_argument("--cruise-speed", dest="nav_cruise_speed_m_s", type=float,
                   help="field law: cruise speed of a goto, m/s (default [nav] cruise_speed_m_s, 1)")
    g.add_argument("--min-spacing", dest="min_spacing_m", type=float,
                   help="minimum spacing of the initial placement, m (default: the paper's uniform)")
    g.add_argument("--reference", dest="model_reference", choices=["global", "pair"],
                   help="alignment reference: global p(0) (the paper) or per pair, taken on entry")
    g.add_argument("--scenario", dest="scenario", choices=["paper", "merge"],
                   help="paper (one square) or merge: a late join, two half-flocks sent towards each other, "
                        "transit off 2 s after their first contact (docs/model.md)")
    g.add_argument("--kp", dest="field_kp_s", type=float, help="field law tracking gain, 1/s (default 1)")
    g.add_argument("--tether", dest="field_tether_m", type=float, help="field law tether, m (default 3)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _vector(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers like 1,0 got {text!r}") from None
    if len(vals) not in (2, 3):
        raise argparse.ArgumentTypeError(f"expected 2 or 3 components, got {text!r}")
    return vals


def _plant_overrides(args: argparse.Namespace) -> dict:
    return dict(
        plant_lag_s=args.plant_lag_s, plant_kind=args.plant_kind, noise_white_m=args.noise_white_m,
        noise_walk_m=args.noise_walk_m, control_rate_hz=args.control_rate_hz,
        migrate_m_s=args.migrate, min_spacing_m=args.min_spacing_m, field_kp_s=args.field_kp_s,
        field_tether_m=args.field_tether_m, model_reference=args.model_reference,
        scenario=args.scenario, goto_m=args.goto, nav_cruise_speed_m_s=args.nav_cruise_speed_m_s,
    )


def cmd_sim(args: argparse.Namespace) -> int:
    from flockctl.config import load_sim_config
    from flockctl.sim import run, write_outputs

    cfg = load_sim_config(
        args.config, model_name=args.model_name, agents=args.agents, dim=args.dim,
        duration_s=args.duration_s, dt_s=args.dt_s, sample_period_s=args.sample_period_s,
        square_side_m=args.square_side_m, seed=args.seed, **_plant_overrides(args),
    )
    out = Path(args.out)
    t0 = time.perf_counter()
    show = not args.no_progress and cfg.agents * cfg.steps > 2_000_000
    cb, ctx = _progress(show, f"sim {cfg.label} n={cfg.agents}")
    with ctx:
        result = run(cfg, progress=cb, kernel=args.kernel)
    summary = write_outputs(result, out, plots=not args.no_plots)
    r = summary["results"]
    print(f"flockctl sim: {cfg.label} law, {cfg.agents} agents, {cfg.duration_s:g} s, "
          f"seed {cfg.seed} ({time.perf_counter() - t0:.1f} s wall)")
    if cfg.uses_plant:
        print(f"  plant: {_plant_text(cfg)}")
    print(f"  alignment gamma (mean after 20 s) {r['gamma_mean_after_20s']:.3f}   "
          f"final {r['gamma_final']:.3f}")
    print(f"  min separation {r['min_separation_all_steps_m']:.2f} m (after 20 s: "
          f"{r['min_separation_after_20s_m']:.2f} m, median {r['min_separation_median_after_20s_m']:.2f} m)")
    print(f"  velocity dispersion after 30 s {r['velocity_dispersion_after_30s_m_s']:.3f} m/s   "
          f"collisions (max pairs < {cfg.collision_m} m) {r['collisions_max']}")
    if "goto_error_final_m" in r:
        print(f"  goto: centroid {r['goto_error_final_m']:.2f} m from the goal at the end, "
              f"speed {r['centroid_speed_final_m_s']:.3f} m/s")
    else:
        print(f"  centroid velocity after 30 s within {r['centroid_vel_error_max_after_30s_m_s']:.3f} m/s "
              f"of the command")
    print(f"  outputs in {out}/ (metrics.csv, trajectory.npz, summary.json"
          f"{', figures' if not args.no_plots else ''})")
    return 0


def _plant_text(cfg) -> str:
    pl = cfg.plant
    txt = "ideal" if pl.ideal else (f"lag {pl.lag_s:g} s" if pl.kind == "lag" else "px4 velocity PI")
    if not cfg.noise.zero:
        txt += f", noise {cfg.noise.white_m:g} m (+ walk {cfg.noise.walk_m:g} m)"
    if cfg.control_rate_hz:
        txt += f", control {cfg.control_rate_hz:g} Hz"
    if cfg.migration is not None:
        txt += f", migrate {','.join(f'{v:g}' for v in cfg.migrate_m_s)} m/s"
    if cfg.goto_m is not None:
        txt += f", goto {','.join(f'{v:g}' for v in cfg.goto_m)} m"
    return txt


def cmd_compare(args: argparse.Namespace) -> int:
    from flockctl.sim.compare import all_variants, compare_plants, run_comparison, write_comparison
    from flockctl.config import load_sim_config

    base = load_sim_config(
        args.config, agents=args.agents, dim=args.dim, duration_s=args.duration_s, dt_s=args.dt_s,
        sample_period_s=args.sample_period_s, square_side_m=args.square_side_m,
        **_plant_overrides(args),
    )
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    show = not args.no_progress
    cb, ctx = _progress(show, "compare")
    lag = args.compare_lag_s if args.compare_lag_s is not None else (base.plant.lag_s or 1.0)
    with ctx:
        results = run_comparison(base, seeds, all_variants(), lambda lab, i, n: cb(i, n, lab),
                                 plants=compare_plants(base, lag))
    md = write_comparison(results, seeds, Path(args.out), plots=not args.no_plots,
                          title=f"n = {base.agents}, {base.duration_s:g} s")
    print(md)
    print(f"outputs in {args.out}/ (table.md, table.csv, table.json, overlay figures)")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from flockctl.sweep import load_grid, run_grid, write_sweep

    grid = load_grid(args.grid)
    runs = len(grid.cases) * len(grid.seeds)
    where = "this process" if args.dask is None else (
        f"a Dask LocalCluster of {args.workers or 'cpu-count'} workers" if args.dask == "local"
        else f"the Dask scheduler at {args.dask}")
    print(f"flockctl sweep: {len(grid.cases)} cases x {len(grid.seeds)} seeds = {runs} runs on {where}")
    if args.kernel != "numpy":
        from flockctl.sweep import case_kernel

        k = sum(case_kernel(c, args.kernel) != "numpy" for c in grid.cases)
        print(f"  kernel {args.kernel}: {k} of {len(grid.cases)} cases (the others, of the vehicle-model "
              "path, on numpy)" if k < len(grid.cases) else f"  kernel {args.kernel}: every case")
    cb, ctx = _progress(not args.no_progress, "sweep")
    with ctx:
        rows, info = run_grid(grid, dask=args.dask, workers=args.workers, progress=cb, kernel=args.kernel)
    path = write_sweep(grid, rows, info, Path(args.out), plots=not args.no_plots)
    if "cases_s" in info:
        print(f"  Dask: cluster ready in {info['cluster_start_s']:.1f} s, cases run in {info['cases_s']:.1f} s")
    print(f"  {len(rows)} rows in {path} ({info['wall_s']:.1f} s wall; sweep.json"
          f"{', sweep.png' if not args.no_plots else ''})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from flockctl import __version__

    parser = argparse.ArgumentParser(prog="flockctl", description=__doc__.split("\n")[0])
    parser.add_argument("--version", action="version", version=f"flockctl {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    parser.add_argument("--log-format", choices=("text", "json"), default="text",
                        help="log lines as text, or as one JSON object per line (structured)")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("sim", help="batch simulation (the paper's scenario by default)")
    _add_sim_args(p)
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--out", default="out/sim", help="output directory (default out/sim)")
    p.add_argument("--kernel", choices=["numpy", "numba", "c"], default="numpy",
                   help="numpy (default, the reference); numba: the ideal path of the paper's laws "
                        "compiled, pip install 'flockctl[fast]'; c: the same compiled at install "
                        "(optional, needs a C compiler then) (docs/performance.md)")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("compare", help="all laws on the same seeds: the paper's Table 1, measured")
    _add_sim_args(p)
    p.add_argument("--seeds", type=int, default=5, help="number of seeds (default 5)")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--compare-lag", dest="compare_lag_s", type=float,
                   help="lag of the lagged plant column, s (default: --plant-lag, else 1.0)")
    p.add_argument("--out", default="out/compare", help="output directory (default out/compare)")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("sweep", help="a crossed grid of batch runs (GRID.toml), locally or on Dask")
    p.add_argument("grid", type=Path, help="grid file with a [sweep] table (see flockctl/sweep.py)")
    p.add_argument("--out", default="out/sweep", help="output directory (default out/sweep)")
    p.add_argument("--dask", metavar="local|ADDRESS",
                   help="run the cases on Dask: 'local' (a LocalCluster) or a scheduler address "
                        "(tcp://host:8786); needs pip install 'flockctl[sweep]'")
    p.add_argument("--workers", type=int, help="workers of --dask local (default: the CPU count)")
    p.add_argument("--kernel", choices=["numpy", "numba", "c"], default="numpy",
                   help="numpy (default, the reference); numba or c: the cases of the paper's ideal "
                        "path compiled, as flockctl sim --kernel (the others stay on numpy)")
    p.add_argument("--no-plots", action="store_true", help="skip sweep.png")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)

    from flockctl import cli_fleet  # agent, swarm, ground station: the flying side

    cli_fleet.add_commands(sub)
    from flockctl.gcs import cli as gcs_cli  # ground station: gcs serve / commands, replay

    gcs_cli.add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logs(logging.WARNING - 10 * min(args.verbose, 2), args.log_format)
    try:
        return int(args.func(args) or 0)
    except FlockctlError as exc:  # exit codes for a supervisor: flockctl/exitcodes.py
        from flockctl.exitcodes import exit_code_for

        print(f"flockctl: error: {exc}", file=sys.stderr)
        return int(exit_code_for(exc))
    except KeyboardInterrupt:
        print("flockctl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
