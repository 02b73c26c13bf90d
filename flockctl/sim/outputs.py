"""The output files of a run: metrics.csv, trajectory.npz, summary.json and the figures."""

from __future__ import annotations

import csv
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from flockctl.model.metrics import METRIC_COLUMNS
from flockctl.sim.config import SimConfig
from flockctl.sim.result import SimResult
from flockctl.sim.summary import summarize

CSV_COLUMNS = ("t",) + METRIC_COLUMNS


def config_dict(cfg: SimConfig) -> dict:
    d = asdict(cfg)
    d["square_side_m"] = cfg.side_m
    return d


def write_outputs(result: SimResult, out_dir: Path, *, plots: bool = True,
                  title: str | None = None) -> dict:
    """Write metrics.csv, trajectory.npz, summary.json (and the figures). Returns the summary.

    ``title``: what was flown, for the figures (default "<law> law, batch, N = <n>")."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_metrics_csv(out / "metrics.csv", result.t, result.metrics)
    # stored, not deflated: float64 trajectories shrink ~5 % for ~30 ns per byte
    np.savez(out / "trajectory.npz", t=result.t, pos=result.pos, vel=result.vel)
    summary = {
        "config": config_dict(result.config),
        "seed": result.config.seed,
        "results": summarize(result),
        **({"extra": result.extra} if result.extra else {}),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
    if plots:
        from flockctl.sim import plots as plotting  # matplotlib only when figures are wanted

        if title is None:
            title = f"{result.config.label} law, batch, N = {result.config.agents}"
        plotting.paper_figures(result.t, result.pos, result.vel, result.metrics, out, title=title)
    return summary


def write_metrics_csv(path: Path, t: np.ndarray, metrics: dict[str, np.ndarray]) -> None:
    cols = [c for c in METRIC_COLUMNS if c in metrics] + [
        c for c in metrics if c not in METRIC_COLUMNS
    ]
    # the csv module's dialect (comma, CRLF; no field here needs quoting), one format per row:
    # "%.6g" prints nan as "nan"
    fmt = ",".join(["%.3f"] + ["%.6g"] * len(cols)) + "\r\n"
    columns = [np.asarray(t, dtype=np.float64).tolist()] + [
        np.asarray(metrics[c], dtype=np.float64).tolist() for c in cols]
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerow(("t", *cols))
        fh.write("".join(fmt % row for row in zip(*columns)))


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")
