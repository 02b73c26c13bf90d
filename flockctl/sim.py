"""Batch simulator: the paper's scenario (and others) on the pure model core.

``run(cfg)`` integrates one flock; ``run_many(cfgs)`` integrates several independent flocks of the
same size and law together in one kernel call per step (an ensemble: seeds of a study), which is
how ``flockctl compare`` and the studies run. Both return ``SimResult`` objects holding the
sampled trajectory (``t``, ``pos``, ``vel``), the metrics time series and a headline summary.

Nothing here does I/O except ``write_outputs``; randomness comes from ``np.random.default_rng(seed)``.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from flockctl.errors import ParameterError
from flockctl.model import Flock, ModelParams, flock_metrics
from flockctl.model.metrics import METRIC_COLUMNS

PAPER_SQUARE_M = 25.0
PAPER_N = 50
CSV_COLUMNS = ("t",) + METRIC_COLUMNS


@dataclass(frozen=True)
class SimConfig:
    """One batch run. Defaults: the paper's scenario (n = 50, 2D, 100 s)."""

    model: ModelParams = field(default_factory=ModelParams)
    agents: int = PAPER_N
    dim: int = 2
    duration_s: float = 100.0
    sample_period_s: float = 0.1
    seed: int = 0
    #: side of the initial square; None = 25 m x sqrt(N / 50) (the paper's density)
    square_side_m: float | None = None
    init_speed_max_m_s: float = 1.0
    collision_m: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.agents, bool) or not isinstance(self.agents, int) or self.agents < 2:
            raise ParameterError("agents", f"must be an integer >= 2, got {self.agents!r}")
        if self.dim not in (2, 3):
            raise ParameterError("dim", f"must be 2 or 3, got {self.dim!r}")
        for name in ("duration_s", "sample_period_s", "init_speed_max_m_s", "collision_m"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                raise ParameterError(name, f"must be a finite number >= 0, got {v!r}")
        if self.duration_s <= 0:
            raise ParameterError("duration_s", "must be > 0")
        if self.sample_period_s < self.model.dt_s:
            raise ParameterError(
                "sample_period_s", f"must be >= the model step {self.model.dt_s} s"
            )
        if self.square_side_m is not None and not (
            isinstance(self.square_side_m, (int, float)) and self.square_side_m > 0
        ):
            raise ParameterError("square_side_m", f"must be > 0, got {self.square_side_m!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ParameterError("seed", f"must be an integer >= 0, got {self.seed!r}")

    @property
    def side_m(self) -> float:
        if self.square_side_m is not None:
            return float(self.square_side_m)
        return PAPER_SQUARE_M * math.sqrt(self.agents / PAPER_N)

    @property
    def steps(self) -> int:
        return int(round(self.duration_s / self.model.dt_s))

    @property
    def sample_every(self) -> int:
        return max(1, int(round(self.sample_period_s / self.model.dt_s)))

    def with_(self, **changes) -> "SimConfig":
        return replace(self, **changes)


def initial_conditions(cfg: SimConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Paper's initial state: positions uniform in the square (cube in 3D), speeds uniform in
    [0, init_speed_max] with uniformly random headings (directions on the sphere in 3D)."""
    n, m = cfg.agents, cfg.dim
    pos = rng.uniform(0.0, cfg.side_m, size=(n, m))
    speed = rng.uniform(0.0, cfg.init_speed_max_m_s, size=n)
    if m == 2:
        heading = rng.uniform(0.0, 2 * math.pi, size=n)
        direction = np.column_stack([np.cos(heading), np.sin(heading)])
    else:
        g = rng.normal(size=(n, 3))
        direction = g / np.linalg.norm(g, axis=1, keepdims=True)
    return pos, direction * speed[:, None]


@dataclass
class SimResult:
    """Sampled output of one run. ``pos``/``vel`` are (T, N, m); ``metrics`` column -> (T,)."""

    config: SimConfig
    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    metrics: dict[str, np.ndarray]
    extra: dict[str, object] = field(default_factory=dict)

    def summary(self) -> dict:
        return summarize(self)


ProgressFn = Callable[[int, int], None]


def run(cfg: SimConfig, progress: ProgressFn | None = None) -> SimResult:
    """Integrate one flock for ``cfg.duration_s``; sample every ``cfg.sample_period_s``."""
    return run_many([cfg], progress)[0]


def run_many(cfgs: Sequence[SimConfig], progress: ProgressFn | None = None) -> list[SimResult]:
    """Integrate independent flocks (same law, size and duration) in one ensemble."""
    if not cfgs:
        return []
    base = cfgs[0]
    for c in cfgs[1:]:
        if (c.model, c.agents, c.dim, c.duration_s, c.sample_period_s) != (
            base.model, base.agents, base.dim, base.duration_s, base.sample_period_s
        ):
            raise ValueError("run_many needs configs that differ only in seed / initial square")
    k, n, m = len(cfgs), base.agents, base.dim
    inits = [initial_conditions(c, np.random.default_rng(c.seed)) for c in cfgs]
    pos0 = np.concatenate([p for p, _ in inits])
    vel0 = np.concatenate([v for _, v in inits])
    groups = np.repeat(np.arange(k), n) if k > 1 else None
    flock = Flock(pos0, vel0, base.model, groups=groups)

    steps, every = base.steps, base.sample_every
    n_samples = steps // every + 1
    t = np.empty(n_samples)
    pos = np.empty((k, n_samples, n, m))
    vel = np.empty((k, n_samples, n, m))
    metrics = {c: np.empty((k, n_samples)) for c in METRIC_COLUMNS}

    def sample(s: int) -> None:
        t[s] = flock.t
        for g in range(k):
            sl = slice(g * n, (g + 1) * n)
            pos[g, s], vel[g, s] = flock.pos[sl], flock.vel[sl]
            fm = flock_metrics(flock.pos[sl], flock.vel[sl], base.model.radius_m,
                               collision_m=cfgs[g].collision_m)
            for name, value in fm.as_dict().items():
                metrics[name][g, s] = value

    sample(0)
    for step in range(1, steps + 1):
        flock.step()
        if step % every == 0:
            sample(step // every)
            if progress is not None:
                progress(step, steps)
    return [
        SimResult(c, t.copy(), pos[g], vel[g], {name: col[g] for name, col in metrics.items()})
        for g, c in enumerate(cfgs)
    ]


# --------------------------------------------------------------------------------------------
# Headline figures


def _after(result: SimResult, t_from: float) -> np.ndarray:
    sel = result.t >= t_from - 1e-9
    return sel if sel.any() else np.ones_like(result.t, dtype=bool)


def formation_rigidity(result: SimResult, t_from: float = 20.0) -> float:
    """Mean over neighbour pairs (at ``t_from``) of the std of their distance afterwards (m).

    0 means a rigid formation; a flexible one reshapes and scores higher.
    """
    sel = np.flatnonzero(_after(result, t_from))
    if sel.size < 2:
        return float("nan")
    p = result.pos[sel]
    first = p[0]
    d = np.linalg.norm(first[:, None] - first[None], axis=-1)
    ii, jj = np.nonzero(np.triu(d <= result.config.model.radius_m, 1))
    if ii.size == 0:
        return float("nan")
    dist = np.linalg.norm(p[:, jj] - p[:, ii], axis=-1)  # (T, P)
    return float(dist.std(axis=0).mean())


def summarize(result: SimResult) -> dict:
    """Headline figures: alignment, separation, dispersion, collisions (after convergence)."""
    mt = result.metrics
    s20, s30 = _after(result, 20.0), _after(result, 30.0)
    return {
        "gamma_mean_after_20s": float(np.nanmean(mt["gamma"][s20])),
        "gamma_mean_after_30s": float(np.nanmean(mt["gamma"][s30])),
        "gamma_final": float(mt["gamma"][-1]),
        "min_separation_m": float(np.nanmin(mt["min_separation"])),
        "min_separation_after_20s_m": float(np.nanmin(mt["min_separation"][s20])),
        "min_separation_median_after_20s_m": float(np.nanmedian(mt["min_separation"][s20])),
        "velocity_dispersion_after_30s_m_s": float(np.nanmean(mt["velocity_dispersion"][s30])),
        "velocity_dispersion_max_after_30s_m_s": float(np.nanmax(mt["velocity_dispersion"][s30])),
        "collisions_max": int(np.nanmax(mt["collisions"])),
        "neighbors_mean_final": float(mt["neighbors_mean"][-1]),
        "union_final": float(mt["union"][-1]),
        "cohesion_radius_final_m": float(mt["cohesion_radius"][-1]),
        "speed_mean_final_m_s": float(mt["speed_mean"][-1]),
        "formation_rigidity_m": formation_rigidity(result),
    }


# --------------------------------------------------------------------------------------------
# Output files


def config_dict(cfg: SimConfig) -> dict:
    d = asdict(cfg)
    d["square_side_m"] = cfg.side_m
    return d


def write_outputs(result: SimResult, out_dir: Path, *, plots: bool = True) -> dict:
    """Write metrics.csv, trajectory.npz, summary.json (and the figures). Returns the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_metrics_csv(out / "metrics.csv", result.t, result.metrics)
    np.savez_compressed(out / "trajectory.npz", t=result.t, pos=result.pos, vel=result.vel)
    summary = {
        "config": config_dict(result.config),
        "seed": result.config.seed,
        "results": summarize(result),
        **({"extra": result.extra} if result.extra else {}),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
    if plots:
        from flockctl import plots as plotting  # matplotlib only when figures are wanted

        plotting.paper_figures(result.t, result.pos, result.vel, result.metrics, out,
                               title=result.config.model.model)
    return summary


def write_metrics_csv(path: Path, t: np.ndarray, metrics: dict[str, np.ndarray]) -> None:
    cols = [c for c in METRIC_COLUMNS if c in metrics] + [
        c for c in metrics if c not in METRIC_COLUMNS
    ]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("t", *cols))
        for s in range(len(t)):
            w.writerow([f"{t[s]:.3f}"] + [_fmt(metrics[c][s]) for c in cols])


def _fmt(x: float) -> str:
    x = float(x)
    if math.isnan(x):
        return "nan"
    return f"{x:.6g}"


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")
