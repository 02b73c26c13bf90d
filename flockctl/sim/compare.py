"""``flockctl compare``: every law on the same seeds; the paper's Table 1 with measured numbers.

The columns are the paper's three models plus the field law (reference-model flocking), each on
every plant of ``plants`` (default for the CLI: the ideal agents of the paper and a first-order
lag, so that the table shows both the paper's claims and what a lagging autopilot does to them).
A column label is ``law`` or ``law [plant]``.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from flockctl.model.plant import PlantParams
from flockctl.sim.config import SimConfig
from flockctl.sim.result import SimResult
from flockctl.sim.runner import run_many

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
    ("Lowest separation over the whole run (m)", "min_separation_all_steps_m", "{:.2f}"),
    ("Collisions (max pairs < 0.5 m)", "collisions_max", "{:.0f}"),
)

# Rows added for the merge (late-join) scenario: figures from contact on (flockctl.sim.latejoin.merge_report).
MERGE_ROWS = (
    ("Late join: first contact of the halves (s)", "merge_contact_s", "{:.1f}"),
    ("Late join: joined (share of the last 10 s with one connected flock)", "merge_joined", "{:.2f}"),
    ("Late join: pairs across the halves within r (last 10 s)", "merge_cross_pairs", "{:.1f}"),
    ("Late join: gap between the halves' mean velocities (last 10 s, m/s)", "merge_half_velocity_gap_m_s",
     "{:.3f}"),
    ("Late join: mean gamma from contact + 20 s", "merge_gamma_after", "{:.3f}"),
    ("Late join: velocity dispersion from contact + 20 s (m/s)", "merge_dispersion_after_m_s", "{:.3f}"),
    ("Late join: drift apart of the pairs that met (m)", "merge_cross_drift_m", "{:.2f}"),
)


@dataclass(frozen=True)
class Variant:
    """One column of the comparison: a label and how to build its config from the base one."""

    label: str
    make: Callable[[SimConfig], SimConfig]


def paper_variants() -> list[Variant]:
    return [
        Variant("posvel", lambda c: c.with_(law="paper", model=c.model.with_(model="posvel"))),
        Variant("position", lambda c: c.with_(law="paper", model=c.model.with_(model="position"))),
        Variant("nothreshold", lambda c: c.with_(law="paper", model=c.model.with_(model="nothreshold"))),
    ]


def field_variant() -> Variant:
    return Variant("field", lambda c: c.with_(law="field", model=c.model.with_(model="position")))


def pair_variant() -> Variant:
    """The paper's position law with the ``pair`` reference (each pair's offset and time origin
    taken when it meets; issue 4's late-joiner variant)."""
    return Variant("position-pair", lambda c: c.with_(
        law="paper", model=c.model.with_(model="position", reference="pair")))


def all_variants() -> list[Variant]:
    """The paper's three models, the pair-reference variant and the field law."""
    return paper_variants() + [pair_variant(), field_variant()]


def compare_plants(base: SimConfig, lag_s: float = 1.0) -> list[Variant]:
    """The two plants of ``flockctl compare``: ideal agents, and a first-order lag ``lag_s``
    (the rest of ``base``'s vehicle model, noise and migration kept)."""
    return [
        Variant("ideal", lambda c: c.with_(plant=PlantParams())),
        Variant(f"lag {lag_s:g} s", lambda c, _l=lag_s: c.with_(plant=PlantParams(lag_s=_l))),
    ]


def run_comparison(
    base: SimConfig,
    seeds: Sequence[int],
    variants: Sequence[Variant] | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    plants: Sequence[Variant] | None = None,
) -> dict[str, list[SimResult]]:
    """Every variant (default: the paper's three; ``all_variants()`` adds the field law) on every
    plant, same seeds.

    Without ``plants`` the base config's own plant is used and labels are the variants' labels.
    Runs with a plant are all integrated on the vehicle-model path (per-step separation).
    In the merge scenario the field law is left out (``SimConfig`` rejects field + merge).
    """
    variants = list(variants or paper_variants())
    if base.scenario == "merge":  # the merge transit exists for the paper's law only
        variants = [v for v in variants if v.make(base.with_(scenario="paper")).law != "field"]
    out: dict[str, list[SimResult]] = {}
    for pl in plants or [None]:
        for v in variants:
            label = v.label if pl is None else f"{v.label} [{pl.label}]"
            cfgs = [v.make(base.with_(seed=s)) for s in seeds]
            if pl is not None:
                cfgs = [pl.make(c) for c in cfgs]
            cb = (lambda i, n, _l=label: progress(_l, i, n)) if progress else None
            out[label] = run_many(cfgs, cb, plant_path=pl is not None)
    return out


def _plant_of(label: str) -> str:
    return label.split(" [", 1)[1].rstrip("]") if " [" in label else ""


def table(results: dict[str, list[SimResult]]) -> dict[str, dict[str, dict[str, float]]]:
    """label -> summary key -> {median, min, max} over seeds."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for label, runs in results.items():
        sums = [r.summary() for r in runs]
        out[label] = {}
        for key in sums[0]:
            vals = np.array([s[key] for s in sums], dtype=float)
            vals = vals[~np.isnan(vals)]  # e.g. a late-join figure of a seed whose halves never met
            out[label][key] = {
                "median": float(np.median(vals)) if vals.size else float("nan"),
                "min": float(vals.min()) if vals.size else float("nan"),
                "max": float(vals.max()) if vals.size else float("nan"),
            }
    return out


def format_markdown(tab: dict, seeds: Sequence[int], title: str = "") -> str:
    """One table per plant (columns: the laws)."""
    plants = list(dict.fromkeys(_plant_of(lab) for lab in tab))
    parts = []
    for pl in plants:
        sub = {lab.split(" [", 1)[0]: tab[lab] for lab in tab if _plant_of(lab) == pl}
        head = " - ".join(x for x in (title, f"plant: {pl}" if pl else "") if x)
        parts.append(_format_one(sub, seeds, head))
    return "\n".join(parts)


def _format_one(tab: dict, seeds: Sequence[int], title: str = "") -> str:
    labels = list(tab)
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines.append(f"Median over {len(seeds)} seeds ({', '.join(map(str, seeds))}), [min, max] in brackets.")
    lines.append("")
    lines.append("| characteristic | " + " | ".join(labels) + " |")
    lines.append("|---|" + "---|" * len(labels))
    rows = TABLE_ROWS + tuple(r for r in MERGE_ROWS if all(r[1] in tab[lab] for lab in labels))
    for name, key, fmt in rows:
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
        for _, key, _ in TABLE_ROWS + MERGE_ROWS:
            if not all(key in tab[lab] for lab in tab):
                continue
            w.writerow([key, *(f"{tab[lab][key]['median']:.6g}" for lab in tab)])
    if plots:
        from flockctl.sim import plots as plotting

        plants = list(dict.fromkeys(_plant_of(lab) for lab in results))
        for metric, ylabel in OVERLAY_METRICS.items():
            panels = {
                (f"plant: {pl}" if pl else title): {
                    lab.split(" [", 1)[0]: [(r.t, r.metrics[metric]) for r in runs]
                    for lab, runs in results.items() if _plant_of(lab) == pl
                }
                for pl in plants
            }
            plotting.overlay_panels(panels, out / f"{metric}.png", ylabel=ylabel, title=title)
    return md
