"""Research sweeps: a crossed grid of batch simulations, run locally or on a Dask cluster.

    flockctl sweep GRID.toml --out DIR [--dask local|SCHEDULER_ADDRESS] [--workers N] [--kernel c]

The grid file has one table, ``[sweep]``; every list is crossed with the others (a scalar is a
one-value list), and ``seeds`` gives the seeds every case runs::

    [sweep]
    law = ["position", "field"]      # position | nothreshold | posvel | field (as --model)
    agents = [20]                    # any [sim] key (SimConfig field), bare or as "sim.KEY"
    duration_s = [20.0]
    "model.radius_m" = [6.0, 7.5]    # [model] / [plant] / [noise] / [field] keys, dotted
    seeds = [5101, 5102]             # or an integer N: seeds 0 .. N-1
    config = "paper.toml"            # optional base configuration, relative to the grid file

``level = "agents"`` makes every case a SITL flight of the real agents instead, flown in
lockstep (``flockctl swarm --lockstep``: sim_bridge and the agents on one virtual clock,
docs/lockstep.md), one flight per seed; its keys are the flight's (``vehicles``, ``duration_s``,
``law``, ``migrate_m_s``, ``goto_m``, ``packet_loss``, ``secure``) and the agent config's, dotted
(``"field.k_ref"``, ``"safety.guard_distance_m"``), ``config`` naming a base agent config::

    [sweep]
    level = "agents"
    vehicles = [6, 10]
    "safety.guard_distance_m" = [1.0, 1.5]
    seeds = 2

A case is one point of the grid; its seeds run together in one ensemble kernel call per step
(``flockctl.sim.run_many``: independent flocks, no pair crosses them); ``--kernel numba|c`` runs
the cases of the paper's ideal path compiled (``flockctl.sim.kernel_for``; a case of the
vehicle-model path, e.g. the field law, stays on numpy; ``sweep.json`` names each case's
kernel). One case is one task:
locally the cases run one after the other in this process; with ``--dask`` each is a task of
Dask's ``distributed`` scheduler (``local``: a ``LocalCluster`` of ``--workers`` processes on
this machine; else the address of a running scheduler, whose workers need flockctl installed).
A case's numbers do not depend on where it ran, so ``DIR/results.csv`` is byte-identical
locally and on Dask for one kernel (a compiled kernel's figures equal numpy's within rounding,
which a chaotic run can grow): one row per case and seed, the case's grid values, then the headline
figures of ``flockctl.sim.summarize`` (floats written round-trip exact). Also written:
``DIR/sweep.json`` (grid, cases, backend, timings) and ``DIR/sweep.png`` (each headline metric
per case, every seed and the mean).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from flockctl.config import build, load_sim_config, load_toml
from flockctl.errors import ConfigError, FlockctlError

LAWS = ("position", "nothreshold", "posvel", "field")
SECTION_KEYS = ("model", "plant", "noise", "field")
#: the figures of sweep.png (keys of flockctl.sim.summarize)
FIGURE_METRICS = (
    ("gamma_mean_after_20s", "alignment gamma, mean after 20 s"),
    ("min_separation_all_steps_m", "min separation (m)"),
    ("velocity_dispersion_after_30s_m_s", "velocity dispersion after 30 s (m/s)"),
    ("formation_rigidity_m", "formation rigidity (m)"),
)


@dataclass(frozen=True)
class Case:
    """One point of the grid: ``values`` (grid key -> value) and its configs, one per seed."""

    index: int
    values: tuple[tuple[str, Any], ...]
    configs: tuple[Any, ...]  # flockctl.sim.SimConfig, one per seed

    @property
    def label(self) -> str:
        return ", ".join(f"{k}={_short(v)}" for k, v in self.values)


@dataclass(frozen=True)
class Grid:
    keys: tuple[str, ...]
    seeds: tuple[int, ...]
    cases: tuple[Case, ...]
    file: str | None = None


#: the keys of an agent-level case that are the flight's (SwarmOptions), not the agent config's
FLIGHT_KEYS = ("vehicles", "duration_s", "law", "migrate_m_s", "goto_m", "packet_loss", "secure")


@dataclass(frozen=True)
class AgentRun:
    """One agent-level flight of a case (``level = "agents"``): SwarmOptions values and the
    agent config's TOML text (picklable: what a Dask worker gets)."""

    seed: int
    flight: tuple[tuple[str, Any], ...]
    config_toml: str


def load_grid(path: str | Path) -> Grid:
    """Read and validate a grid file: every case's config is built (and checked) here."""
    path = Path(path)
    file = str(path)
    data = load_toml(path)
    unknown = sorted(set(data) - {"sweep"})
    if unknown or "sweep" not in data:
        raise ConfigError("a grid file has one table, [sweep]", key=(unknown or ["sweep"])[0], file=file)
    table = dict(data["sweep"])
    level = table.pop("level", "model")
    if level not in ("model", "agents"):
        raise ConfigError(f"must be model or agents, got {level!r}", key="sweep.level", file=file)
    base_path = table.pop("config", None)
    if base_path is not None:
        if not isinstance(base_path, str):
            raise ConfigError("expected a file name", key="sweep.config", file=file)
        base_path = (path.parent / base_path) if not Path(base_path).is_absolute() else Path(base_path)
    seeds = table.pop("seeds", [0])
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ConfigError("expected >= 1 seeds", key="sweep.seeds", file=file)
        seeds = list(range(seeds))
    if (not isinstance(seeds, list) or not seeds
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)):
        raise ConfigError("expected a list of integers >= 0 or a count", key="sweep.seeds", file=file)
    if len(set(seeds)) != len(seeds):
        raise ConfigError("seeds repeat", key="sweep.seeds", file=file)
    keys = tuple(table)
    lists = []
    for k in keys:
        v = table[k]
        v = v if isinstance(v, list) else [v]
        if not v:
            raise ConfigError("empty list", key=f"sweep.{k}", file=file)
        lists.append(v)
    cases = []
    for i, combo in enumerate(itertools.product(*lists)):
        values = tuple(zip(keys, combo))
        if level == "agents":
            flight, toml = agent_case(base_path, values, file)
            cases.append(Case(i, values, tuple(AgentRun(sd, flight, toml) for sd in seeds)))
            continue
        cfg = case_config(base_path, values, file)
        cases.append(Case(i, values, tuple(cfg.with_(seed=s) for s in seeds)))
    return Grid(keys, tuple(seeds), tuple(cases), file)


def agent_case(base_path: Path | None, values: Sequence[tuple[str, Any]], file: str | None,
               ) -> tuple[tuple[tuple[str, Any], ...], str]:
    """An agent-level case: (the flight's SwarmOptions values, the agent config as TOML text),
    the config checked here (a bad key or value is a ConfigError naming the grid's key)."""
    import tempfile

    from flockctl.agent.config import load_agent_config

    data: dict[str, dict[str, Any]] = {}
    if base_path is not None:
        data = {k: dict(v) for k, v in load_toml(base_path).items() if isinstance(v, dict)}
    flight = []
    for key, v in values:
        if key in FLIGHT_KEYS:
            flight.append((key, tuple(v) if isinstance(v, list) else v))
            continue
        sec, _, name = key.partition(".")
        if not name:
            raise ConfigError(f"an agent-level key is one of {', '.join(FLIGHT_KEYS)} or an agent "
                              "config key as SECTION.KEY", key=f"sweep.{key}", file=file)
        data.setdefault(sec, {})[name] = v
    toml = _toml(data)
    with tempfile.TemporaryDirectory(prefix="flockctl-sweep-") as tmp:
        cfg_path = Path(tmp) / "agent.toml"
        cfg_path.write_text(toml)
        try:
            load_agent_config(cfg_path)
        except ConfigError as exc:  # said of the grid's key, not of the temporary file
            msg = str(exc)
            for part in (f"{exc.file}: " if exc.file else "", f"key '{exc.key}': " if exc.key else ""):
                msg = msg.replace(part, "", 1)
            raise ConfigError(msg, key=f"sweep.{exc.key}" if exc.key else "sweep", file=file) from None
    try:
        from flockctl.swarm import SwarmOptions

        SwarmOptions(**dict(flight))
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc), key="sweep", file=file) from None
    return tuple(flight), toml


def _toml(data: dict[str, dict[str, Any]]) -> str:
    """Tables of scalars and lists as TOML text (what an agent config holds)."""
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(float(v)) if isinstance(v, float) else str(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise ConfigError(f"cannot write {v!r} to a config")

    out = []
    for sec, table in data.items():
        out.append(f"[{sec}]")
        out += [f"{k} = {val(v)}" for k, v in table.items()]
        out.append("")
    return "\n".join(out)


def case_config(base_path: Path | None, values: Sequence[tuple[str, Any]], file: str | None):
    """The SimConfig of one case: the base file (or the defaults), then the grid's values."""
    from flockctl.sim import SimConfig

    vals = dict(values)
    law = vals.pop("law", None)
    if law is not None and law not in LAWS:
        raise ConfigError(f"must be one of {', '.join(LAWS)}, got {law!r}", key="sweep.law", file=file)
    cfg = load_sim_config(base_path, model_name=law)
    sim_fields = {f.name for f in dataclasses.fields(SimConfig)} - set(SECTION_KEYS) - {"seed"}
    model_fields = {f.name for f in dataclasses.fields(type(cfg.model))}
    by_section: dict[str, dict[str, Any]] = {s: {} for s in SECTION_KEYS + ("sim",)}
    for key, v in vals.items():
        sec, _, name = key.rpartition(".")
        if not sec:
            sec = "sim" if name in sim_fields else ("model" if name in model_fields else "")
        if sec not in by_section:
            raise ConfigError("unknown key (expected a [sim] key, or model./plant./noise./field.KEY, "
                              "or law, seeds, config)", key=f"sweep.{key}", file=file)
        if isinstance(v, list):  # a vector value (migrate_m_s = [[1, 0], [0, 1]]): a tuple
            v = tuple(v)
        by_section[sec][name] = v
    try:
        changes = {}
        for sec in SECTION_KEYS:
            if by_section[sec]:
                changes[sec] = build(type(getattr(cfg, sec)), by_section[sec], section=f"sweep.{sec}",
                                     file=file, base=getattr(cfg, sec))
        if changes:
            cfg = dataclasses.replace(cfg, **changes)
        if by_section["sim"]:
            cfg = build(SimConfig, by_section["sim"], section="sweep", file=file, base=cfg,
                        skip=SECTION_KEYS + ("seed",))
    except ConfigError:
        raise
    except FlockctlError as exc:
        raise ConfigError(str(exc), file=file) from None
    return cfg


def case_kernel(case: Case, kernel: str) -> str:
    """The kernel that runs ``case`` when the sweep asks for ``kernel`` (numpy off the ideal path;
    ``lockstep`` for an agent-level case)."""
    from flockctl.sim import kernel_for

    if isinstance(case.configs[0], AgentRun):
        return "lockstep"
    return kernel_for(case.configs[0], kernel)


def run_agent_case(case: Case) -> list[dict[str, Any]]:
    """Fly an agent-level case, one lockstep flight per seed -> one row per seed: the grid's
    values, ok, then the flight's figures (summary.json's results)."""
    import tempfile

    from flockctl.swarm import SwarmOptions, run_flight, run_swarm

    rows = []
    for run in case.configs:
        with tempfile.TemporaryDirectory(prefix="flockctl-sweep-") as tmp:
            cfg = Path(tmp) / "agent.toml"
            cfg.write_text(run.config_toml)
            opts = SwarmOptions(out_dir=Path(tmp) / "run", config=cfg, seed=run.seed, plots=False,
                                record=False, lockstep=True, **dict(run.flight))
            summary = run_flight(opts, run_swarm(opts))
        row: dict[str, Any] = {"case": case.index, "seed": run.seed}
        row.update(case.values)
        row["ok"] = bool(summary.get("ok"))
        row.update(summary.get("results", {}))
        rows.append(row)
    return rows


def run_case(case: Case, kernel: str = "numpy") -> list[dict[str, Any]]:
    """Run one case (its seeds in one ensemble) -> one row per seed: grid values, then figures.

    A module-level function of picklable arguments: what a Dask worker runs."""
    from flockctl.sim import run_many, summarize

    if isinstance(case.configs[0], AgentRun):
        return run_agent_case(case)

    results = run_many(list(case.configs), kernel=case_kernel(case, kernel))
    rows = []
    for cfg, res in zip(case.configs, results):
        row: dict[str, Any] = {"case": case.index, "seed": cfg.seed}
        row.update(case.values)
        row.update(summarize(res))
        rows.append(row)
    return rows


ProgressFn = Callable[[int, int], None]


def run_grid(grid: Grid, *, dask: str | None = None, workers: int | None = None,
             progress: ProgressFn | None = None, kernel: str = "numpy",
             ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run every case; returns (rows sorted by case and seed, run info). ``dask``: None (in this
    process), ``"local"`` (a LocalCluster of ``workers`` processes) or a scheduler address.
    ``kernel``: numpy (default), numba or c for the cases of the ideal path (``case_kernel``);
    checked here before any case runs when the cases run on this machine (a remote cluster's
    workers report their own)."""
    from flockctl.errors import ParameterError
    from flockctl.sim import KERNELS, kernel_error

    compiled = [c for c in grid.cases if case_kernel(c, kernel) not in ("numpy", "lockstep")]
    error = kernel_error(kernel)
    if error is not None and (kernel not in KERNELS or (compiled and dask in (None, "local"))):
        raise ParameterError("kernel", error)
    t0 = time.perf_counter()
    n = len(grid.cases)
    by_case: dict[int, list[dict[str, Any]]] = {}
    if dask is None:
        for i, case in enumerate(grid.cases):
            by_case[case.index] = run_case(case, kernel)
            if progress:
                progress(i + 1, n)
        info = {"backend": "local", "workers": 1}
    else:
        with _dask_client(dask, workers) as (client, desc):
            desc["cluster_start_s"] = time.perf_counter() - t0
            futures = client.map(run_case, list(grid.cases), kernel=kernel,
                                 key=[f"flockctl-case-{c.index}-{_token(c, kernel)}" for c in grid.cases])
            from distributed import as_completed

            for i, fut in enumerate(as_completed(futures)):
                rows = fut.result()
                by_case[rows[0]["case"]] = rows
                if progress:
                    progress(i + 1, n)
            info = {"backend": "dask", **desc}
            info["cases_s"] = time.perf_counter() - t0 - desc["cluster_start_s"]
    rows = [r for c in sorted(by_case) for r in by_case[c]]
    info["kernel"] = kernel
    info["compiled_cases"] = len(compiled)
    info["wall_s"] = time.perf_counter() - t0
    return rows, info


def _token(case: Case, kernel: str = "numpy") -> str:
    import hashlib

    return hashlib.sha1(repr((case.values, case.configs, kernel)).encode()).hexdigest()[:12]


class _dask_client:
    """Context manager: a distributed.Client on a LocalCluster (``local``) or an address."""

    def __init__(self, target: str, workers: int | None):
        self.target, self.workers = target, workers
        self.cluster = self.client = None

    def __enter__(self):
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise FlockctlError("--dask needs Dask's distributed: pip install 'flockctl[sweep]'") from None
        import logging

        for name in ("distributed", "tornado"):  # their INFO lines drown the sweep's own
            lg = logging.getLogger(name)
            if lg.level == logging.NOTSET:
                lg.setLevel(logging.WARNING)
        if self.target == "local":
            import os

            w = self.workers or max(1, os.cpu_count() or 1)
            # one thread per worker: the kernel is numpy-bound, processes give real parallelism
            self.cluster = LocalCluster(n_workers=w, threads_per_worker=1, processes=True,
                                        dashboard_address=None)
            self.client = Client(self.cluster)
            desc = {"scheduler": "LocalCluster", "workers": w}
        else:
            self.client = Client(self.target, timeout=30)
            desc = {"scheduler": self.target,
                    "workers": len(self.client.scheduler_info().get("workers", {}))}
        return self.client, desc

    def __exit__(self, *exc):
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        return False


def columns(grid: Grid, rows: Sequence[dict[str, Any]]) -> list[str]:
    """case, seed, the grid's keys, then every figure in order of first appearance."""
    cols = ["case", "seed", *grid.keys]
    for r in rows:
        cols.extend(k for k in r if k not in cols)
    return cols


def results_csv(grid: Grid, rows: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = columns(grid, rows)
    w.writerow(cols)
    for r in rows:
        w.writerow([_cell(r.get(c, "")) for c in cols])
    return buf.getvalue()


def _cell(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)  # round-trip exact
    if isinstance(v, (list, tuple)):
        return ";".join(_cell(x) for x in v)
    return str(v)


def _short(v: Any) -> str:
    return _cell(v) if not isinstance(v, float) else f"{v:g}"


def write_sweep(grid: Grid, rows: Sequence[dict[str, Any]], info: dict[str, Any], out_dir: Path,
                *, plots: bool = True) -> Path:
    """DIR/results.csv, DIR/sweep.json and (``plots``) DIR/sweep.png; returns the csv path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.csv"
    path.write_text(results_csv(grid, rows))
    meta = {
        "grid": grid.file, "keys": list(grid.keys), "seeds": list(grid.seeds),
        "cases": [{"case": c.index, **{k: v for k, v in c.values},
                   "kernel": case_kernel(c, info.get("kernel", "numpy"))} for c in grid.cases],
        "rows": len(rows), **info,
    }
    (out / "sweep.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    if plots:
        plot_sweep(grid, rows, out / "sweep.png")
    return path


def plot_sweep(grid: Grid, rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """One panel per headline metric: every seed (dots) and the case's mean (bar), per case."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, len(FIGURE_METRICS), figsize=(4.2 * len(FIGURE_METRICS),
                                                              3.2 + 0.18 * len(grid.cases)))
    labels = [c.label or f"case {c.index}" for c in grid.cases]
    for ax, (key, title) in zip(axes, FIGURE_METRICS):
        for c in grid.cases:
            vals = np.array([r.get(key, np.nan) for r in rows if r["case"] == c.index], dtype=float)
            fin = vals[np.isfinite(vals)]
            if fin.size:
                ax.barh(c.index, fin.mean(), color="#9ecae1", height=0.6)
            ax.plot(vals, np.full(vals.size, c.index), "k.", ms=5)
        ax.set_yticks(range(len(labels)), labels if ax is axes[0] else [""] * len(labels), fontsize=8)
        ax.invert_yaxis()
        ax.set_title(title, fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle(f"flockctl sweep: {len(grid.cases)} cases x {len(grid.seeds)} seeds", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
