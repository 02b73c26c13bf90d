"""``flockctl compare``: every law on the same seeds; the paper's Table 1 with measured numbers."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from flockctl.sim import SimConfig, SimResult, run_many

OVERLAY_METRICS = {
    "gamma": r"alignment $\gamma$",
    "min_separation": "minimum separation (m)",
    "velocity_dispersion": "velocity dispersion (m/s)",
    "neighbors_mean": r"mean neighbourhood size $|N_i|$",
}

# (row label, summary key, format, what it means)
TABLE_ROWS = (
    ("Alignment (mean gamma after 20 s)", "gamma_mean_after_20s", "{:.3f}"),
    ("Formation rigidity (std of neighbour distances after 20 s, m)", "formation_rigidity_m", "{:.3f}"),
    ("Velocity dispersion after 30 s (m/s)", "velocity_dispersion_after_30s_m_s", "{:.3f}"),
    ("Separation (median min separation after 20 s, m)", "min_separation_median_after_20s_m", "{:.2f}"),
    ("Separation (lowest min separation after 20 s, m)", "min_separation_after_20s_m", "{:.2f}"),
    ("Collisions (max pairs < 0.5 m)", "collisions_max", "{:.0f}"),
)


@dataclass(frozen=True)
class Variant:
    """One column of the comparison: a label and how to build its config from the base one."""

    label: str
    make: Callable[[SimConfig], SimConfig]


def paper_variants() -> list[Variant]:
    return [
        Variant("posvel", lambda c: c.with_(model=c.model.with_(model="posvel"))),
        Variant("position", lambda c: c.with_(model=c.model.with_(model="position"))),
        Variant("nothreshold", lambda c: c.with_(model=c.model.with_(model="nothreshold"))),
    ]


def run_comparison(
    base: SimConfig,
    seeds: Sequence[int],
    variants: Sequence[Variant] | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, list[SimResult]]:
    variants = list(variants or paper_variants())
    out: dict[str, list[SimResult]] = {}
    for v in variants:
        cfgs = [v.make(base.with_(seed=s)) for s in seeds]
        cb = (lambda i, n, _l=v.label: progress(_l, i, n)) if progress else None
        out[v.label] = run_many(cfgs, cb)
    return out


def table(results: dict[str, list[SimResult]]) -> dict[str, dict[str, dict[str, float]]]:
    """label -> summary key -> {median, min, max} over seeds."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for label, runs in results.items():
        sums = [r.summary() for r in runs]
        out[label] = {}
        for key in sums[0]:
            vals = np.array([s[key] for s in sums], dtype=float)
            out[label][key] = {
                "median": float(np.nanmedian(vals)),
                "min": float(np.nanmin(vals)),
                "max": float(np.nanmax(vals)),
            }
    return out


def format_markdown(tab: dict, seeds: Sequence[int], title: str = "") -> str:
    labels = list(tab)
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines.append(f"Median over {len(seeds)} seeds ({', '.join(map(str, seeds))}), [min, max] below.")
    lines.append("")
    lines.append("| characteristic | " + " | ".join(labels) + " |")
    lines.append("|---|" + "---|" * len(labels))
    for name, key, fmt in TABLE_ROWS:
        cells = []
        for label in labels:
            s = tab[label][key]
            cells.append(f"{fmt.format(s['median'])} [{fmt.format(s['min'])}, {fmt.format(s['max'])}]")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_comparison(
    results: dict[str, list[SimResult]], seeds: Sequence[int], out_dir: Path, *, plots: bool = True,
    title: str = "",
) -> str:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tab = table(results)
    md = format_markdown(tab, seeds, title)
    (out / "table.md").write_text(md)
    (out / "table.json").write_text(json.dumps({"seeds": list(seeds), "table": tab}, indent=2) + "\n")
    with open(out / "table.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["metric", *tab.keys()])
        for _, key, _ in TABLE_ROWS:
            w.writerow([key, *(f"{tab[lab][key]['median']:.6g}" for lab in tab)])
    if plots:
        from flockctl import plots as plotting

        for metric, ylabel in OVERLAY_METRICS.items():
            series = {lab: [(r.t, r.metrics[metric]) for r in runs] for lab, runs in results.items()}
            plotting.overlay(series, out / f"{metric}.png", ylabel=ylabel, title=title)
    return md
