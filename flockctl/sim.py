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
from flockctl.model import Flock, ModelParams, VerletList, accel_batch, flock_metrics, saturate_speed
from flockctl.model.field import FieldParams, check_field_model, extrapolate_references, field_batch_step
from flockctl.model.navigation import FrameState, NavParams, SteerCommand, anchor_centroid, frame_step
from flockctl.model.metrics import METRIC_COLUMNS, SERIES_DENSE_MAX_N, cross_pairs_within, flock_metrics_series
from flockctl.model.metrics import formation_rigidity as pair_distance_std
from flockctl.model.plant import NoiseParams, PlantParams, PlantState, advance_bias, measure, plant_step

PAPER_SQUARE_M = 25.0
PAPER_N = 50
CSV_COLUMNS = ("t",) + METRIC_COLUMNS
LAWS: tuple[str, ...] = ("paper", "field")
SCENARIOS: tuple[str, ...] = ("paper", "merge")
#: extra metric columns of plant runs (field law: reference tracking)
PLANT_COLUMNS = ("tracking_error_mean", "tracking_error_max", "tether_active", "guard_active")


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
    #: "paper": the law ``model.model`` flies the vehicle directly (its integrator state is the
    #: velocity setpoint); "field": reference-model flocking (flockctl.model.field)
    law: str = "paper"
    plant: PlantParams = field(default_factory=PlantParams)
    noise: NoiseParams = field(default_factory=NoiseParams)
    field: FieldParams = field(default_factory=FieldParams)
    #: rate of the control loop (Hz); None = every model step. Measurements are taken at each
    #: tick and held; the command is held between ticks; the model is sub-stepped at dt.
    control_rate_hz: float | None = None
    #: common migration velocity (m/s), one value per axis; None = no migration. Field law: the
    #: command ``migrate`` from t = 0 (the frame ramps to it at ``nav.accel_m_s2``)
    migrate_m_s: tuple[float, ...] | None = None
    #: field law: the command ``goto`` (a point of the frame, m) from t = 0; None = none
    goto_m: tuple[float, ...] | None = None
    #: field law: how commands are flown (cruise speed, ramps)
    nav: NavParams = NavParams()
    #: minimum spacing of the initial placement (m); None = the paper's plain uniform square
    min_spacing_m: float | None = None
    #: p(0) is the mean of the measurements over this hover before the start (s; plant path)
    p0_average_s: float = 1.0
    #: "paper": one flock in the square. "merge" (late join): two half-flocks (the first n // 2
    #: agents, then the rest), each in a square at the paper's density, ``merge_gap_m`` apart
    #: along x, every agent with its p(0) at t = 0; each half is sent towards the other half's
    #: centroid at ``merge_speed_m_s`` (``merge_transit``: added to the command outside the model,
    #: as a migration is) until ``merge_engage_s`` after the flock's first contact (the first
    #: control tick at which an agent of one half is within r of one of the other;
    #: ``SimResult.extra["merge_contact_s"]``), then switched off for the whole flock. Defaults:
    #: contact at about 16 s, long after t = 0 and after the paper's weight has reached its
    #: floor (t > 1/k = 10 s); 2 s of engagement carry the halves up to ~4 m into range.
    scenario: str = "paper"
    merge_gap_m: float = 40.0
    merge_speed_m_s: float = 1.0
    merge_engage_s: float = 2.0
    #: field law with a control loop slower than dt: between ticks, extrapolate the neighbours'
    #: published references linearly from their last two publications (positions only; see
    #: field.extrapolate_references) instead of holding them
    field_extrapolate: bool = True
    #: pair reference (``model.reference = "pair"``): a pair out of range longer than this
    #: re-takes its reference when it meets again (s)
    pair_gap_s: float = 1.0

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ParameterError("scenario", f"must be one of {', '.join(SCENARIOS)}, got {self.scenario!r}")
        for name in ("merge_gap_m", "merge_speed_m_s", "merge_engage_s", "pair_gap_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ParameterError(name, f"must be a finite number >= 0, got {v!r}")
        if self.law not in LAWS:
            raise ParameterError("law", f"must be one of {', '.join(LAWS)}, got {self.law!r}")
        if self.law == "field":
            check_field_model(self.model)
        if self.control_rate_hz is not None:
            r = self.control_rate_hz
            if isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r) or r <= 0:
                raise ParameterError("control_rate_hz", f"must be > 0, got {r!r}")
            if 1.0 / r < self.model.dt_s * (1 - 1e-9):
                raise ParameterError("control_rate_hz", f"must be <= 1 / dt = {1 / self.model.dt_s:g} Hz")
        if self.migrate_m_s is not None:
            mig = self.migrate_m_s
            if not isinstance(mig, tuple) or len(mig) != self.dim or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in mig
            ):
                raise ParameterError("migrate_m_s", f"must be {self.dim} finite numbers, got {mig!r}")
        if self.goto_m is not None:
            g = self.goto_m
            if not isinstance(g, tuple) or len(g) != self.dim or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in g
            ):
                raise ParameterError("goto_m", f"must be {self.dim} finite numbers, got {g!r}")
            if self.law != "field":
                raise ParameterError("goto_m", "goto is a command of the field law (--model field)")
            if self.migration is not None:
                raise ParameterError("goto_m", "give either a migration or a goto, not both")
        if not isinstance(self.p0_average_s, (int, float)) or not math.isfinite(self.p0_average_s) \
                or self.p0_average_s < 0:
            raise ParameterError("p0_average_s", f"must be >= 0, got {self.p0_average_s!r}")
        if self.min_spacing_m is not None:
            ms = self.min_spacing_m
            if isinstance(ms, bool) or not isinstance(ms, (int, float)) or not math.isfinite(ms) or ms < 0:
                raise ParameterError("min_spacing_m", f"must be >= 0, got {ms!r}")
            if ms > 0 and ms ** self.dim * self.agents > 0.5 * self.side_m ** self.dim:
                raise ParameterError("min_spacing_m", f"{ms} m is too large for {self.agents} agents "
                                     f"in a {self.side_m:g} m square")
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
    def uses_plant(self) -> bool:
        """True when the run needs the vehicle-model path (any non-ideal setting, or the field law)."""
        return (
            self.law == "field" or not self.plant.ideal or not self.noise.zero
            or self.control_rate_hz is not None or self.migration is not None
            or self.model.reference == "pair" or self.scenario != "paper" or self.goto_m is not None
        )

    @property
    def migration(self) -> np.ndarray | None:
        if self.migrate_m_s is None or not any(self.migrate_m_s):
            return None
        return np.asarray(self.migrate_m_s, dtype=np.float64)

    @property
    def steer(self) -> SteerCommand:
        """The field law's command: goto, migrate, or station keeping."""
        if self.goto_m is not None:
            return SteerCommand.goto(self.goto_m)
        if self.migration is not None:
            return SteerCommand.migrate(self.migrate_m_s)
        return SteerCommand()

    @property
    def substeps(self) -> int:
        """Model steps per control tick."""
        if self.control_rate_hz is None:
            return 1
        return max(1, int(round(1.0 / (self.control_rate_hz * self.model.dt_s))))

    @property
    def label(self) -> str:
        """Short name of the law: ``position``, ``field``, ..."""
        return "field" if self.law == "field" else self.model.model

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
    if cfg.scenario == "merge":
        return _merge_conditions(cfg, rng)
    pos = rng.uniform(0.0, cfg.side_m, size=(n, m))
    if cfg.min_spacing_m:
        pos = _spread(pos, cfg.min_spacing_m, cfg.side_m, np.random.default_rng([cfg.seed, 7]))
    speed = rng.uniform(0.0, cfg.init_speed_max_m_s, size=n)
    if m == 2:
        heading = rng.uniform(0.0, 2 * math.pi, size=n)
        direction = np.column_stack([np.cos(heading), np.sin(heading)])
    else:
        g = rng.normal(size=(n, 3))
        direction = g / np.linalg.norm(g, axis=1, keepdims=True)
    return pos, direction * speed[:, None]


def _merge_conditions(cfg: SimConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two half-flocks (first ``n // 2`` agents, then the rest), each placed as the paper's
    scenario in its own square at the paper's density; the second square starts ``merge_gap_m``
    beyond the first along x. Velocities: the paper's random ones (the transit that brings the
    halves together is added outside the model, ``merge_transit``)."""
    n = cfg.agents
    na = n // 2
    out_p, out_v = [], []
    x0 = 0.0
    for count in (na, n - na):
        side = PAPER_SQUARE_M * math.sqrt(count / PAPER_N)
        sub = replace(cfg, agents=max(count, 2), square_side_m=side, scenario="paper")
        p, v = initial_conditions(sub, rng)
        p, v = p[:count].copy(), v[:count]
        p[:, 0] += x0
        x0 += side + cfg.merge_gap_m
        out_p.append(p)
        out_v.append(v)
    return np.concatenate(out_p), np.concatenate(out_v)


def merge_halves(n: int) -> np.ndarray:
    """Half of each agent in the merge scenario: False for the first ``n // 2``, True after."""
    return np.arange(n) >= n // 2


def merge_transit(pos_m: np.ndarray, law_vel_m_s: np.ndarray, speed_m_s: float) -> np.ndarray:
    """The merge scenario's transit (..., n, m), m/s: what is added to each agent's command so
    that each half's mean velocity is ``speed_m_s`` straight towards the other half's centroid.

    ``pos_m`` (..., n, m) positions; ``law_vel_m_s`` (..., n, m) the law's own velocities (the
    paper's integrator state). The half's mean law velocity is cancelled: the paper's law makes
    a flock drift by itself at up to ~0.7 m/s in a direction of its own, which would turn the
    approach into a glancing one; the transit only moves each half as a whole (the same offset
    for all its agents), so the law, which sees relative positions only, is not disturbed.
    """
    pos = np.asarray(pos_m, dtype=np.float64)
    vel = np.asarray(law_vel_m_s, dtype=np.float64)
    n = pos.shape[-2]
    b = merge_halves(n)
    gap = pos[..., b, :].mean(axis=-2) - pos[..., ~b, :].mean(axis=-2)  # (..., m), A -> B
    norm = np.linalg.norm(gap, axis=-1, keepdims=True)
    u = np.divide(gap, norm, out=np.zeros_like(gap), where=norm > 1e-9)
    va = speed_m_s * u - vel[..., ~b, :].mean(axis=-2)
    vb = -speed_m_s * u - vel[..., b, :].mean(axis=-2)
    return np.where(b[:, None], vb[..., None, :], va[..., None, :])


def _spread(pos: np.ndarray, spacing_m: float, side_m: float, rng: np.random.Generator) -> np.ndarray:
    """Re-draw (uniformly in the square) agents closer than ``spacing_m`` to an earlier one, until
    none is: the paper's uniform placement, minus the spawns on top of each other. A separate rng
    keeps the velocities (and the untouched positions) those of the paper's placement."""
    from flockctl.model import find_pairs

    pos = pos.copy()
    for _ in range(10_000):
        I, J = find_pairs(pos, spacing_m)
        close = np.unique(J[np.linalg.norm(pos[J] - pos[I], axis=1) < spacing_m])
        if close.size == 0:
            return pos
        pos[close] = rng.uniform(0.0, side_m, size=(close.size, pos.shape[1]))
    raise ParameterError("min_spacing_m", f"could not place agents {spacing_m} m apart")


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


KERNELS: tuple[str, ...] = ("numpy", "numba")


def run(cfg: SimConfig, progress: ProgressFn | None = None, *, kernel: str = "numpy") -> SimResult:
    """Integrate one flock for ``cfg.duration_s``; sample every ``cfg.sample_period_s``."""
    return run_many([cfg], progress, kernel=kernel)[0]


def run_many(
    cfgs: Sequence[SimConfig], progress: ProgressFn | None = None, *, plant_path: bool = False,
    kernel: str = "numpy",
) -> list[SimResult]:
    """Integrate independent flocks (same law, size and duration) in one ensemble.

    Runs with an ideal plant, exact measurements, no migration and the paper's law take the
    ``Flock`` path; anything else (or ``plant_path=True``) the vehicle-model path, which also
    tracks the minimum separation at every model step (``extra["min_separation_steps_m"]``).
    ``kernel="numba"`` runs the ``Flock`` path compiled (``flockctl.fast``, the optional extra;
    pinned to numpy by tests); numpy is the default and the reference.
    """
    if not cfgs:
        return []
    base = cfgs[0]
    key = lambda c: (c.model, c.agents, c.dim, c.duration_s, c.sample_period_s, c.law, c.plant,
                     c.noise, c.field, c.control_rate_hz, c.migrate_m_s, c.scenario, c.merge_gap_m,
                     c.merge_speed_m_s, c.merge_engage_s, c.pair_gap_s, c.p0_average_s, c.field_extrapolate,
                     c.goto_m, c.nav)
    if any(key(c) != key(base) for c in cfgs[1:]):
        raise ValueError("run_many needs configs that differ only in seed / initial placement")
    if kernel not in KERNELS:
        raise ParameterError("kernel", f"must be one of {', '.join(KERNELS)}, got {kernel!r}")
    if base.uses_plant or plant_path:
        if kernel != "numpy":
            raise ParameterError("kernel", "the numba kernel runs the ideal path of the paper's laws "
                                 "only (no plant, noise, control rate, migration, pair reference)")
        return _run_plant(cfgs, progress)
    k, n, m = len(cfgs), base.agents, base.dim
    inits = [initial_conditions(c, np.random.default_rng(c.seed)) for c in cfgs]
    pos0 = np.concatenate([p for p, _ in inits])
    vel0 = np.concatenate([v for _, v in inits])
    if kernel == "numba":
        return _run_numba(cfgs, pos0, vel0, progress)
    groups = np.repeat(np.arange(k), n) if k > 1 else None
    flock = Flock(pos0, vel0, base.model, groups=groups)

    steps, every = base.steps, base.sample_every
    n_samples = steps // every + 1
    t = np.empty(n_samples)
    pos = np.empty((k, n_samples, n, m))
    vel = np.empty((k, n_samples, n, m))
    metrics = {c: np.empty((k, n_samples)) for c in METRIC_COLUMNS}
    after = n <= SERIES_DENSE_MAX_N  # small flocks: every sample's metrics at once, at the end

    def sample(s: int) -> None:
        t[s] = flock.t
        if after:
            pos[:, s], vel[:, s] = flock.pos.reshape(k, n, m), flock.vel.reshape(k, n, m)
            return
        split = _group_pairs(flock.current_pairs(), k, n)  # the kernel's candidates, if valid
        for g in range(k):
            sl = slice(g * n, (g + 1) * n)
            pos[g, s], vel[g, s] = flock.pos[sl], flock.vel[sl]
            fm = flock_metrics(flock.pos[sl], flock.vel[sl], base.model.radius_m,
                               collision_m=cfgs[g].collision_m,
                               pairs=split[g] if split is not None else None)
            for name, value in fm.as_dict().items():
                metrics[name][g, s] = value

    sample(0)
    for step in range(1, steps + 1):
        flock.step()
        if step % every == 0:
            sample(step // every)
            if progress is not None:
                progress(step, steps)
    if after:
        for g in range(k):
            for name, col in flock_metrics_series(pos[g], vel[g], base.model.radius_m,
                                                  collision_m=cfgs[g].collision_m).items():
                metrics[name][g] = col
    return [
        SimResult(c, t.copy(), pos[g], vel[g], {name: col[g] for name, col in metrics.items()})
        for g, c in enumerate(cfgs)
    ]


def _vec_rows(mig, n: int, m: int) -> np.ndarray:
    """A common migration (m,) (or None) as rows (n, m)."""
    out = np.zeros((n, m))
    if mig is not None:
        out += np.asarray(mig, dtype=np.float64).reshape(-1)[:m]
    return out


def _run_numba(cfgs: Sequence[SimConfig], pos0: np.ndarray, vel0: np.ndarray,
               progress: ProgressFn | None) -> list[SimResult]:
    """The ``Flock`` path compiled (flockctl.fast), then every sample's metrics."""
    from flockctl import fast

    if not fast.available():
        raise ParameterError("kernel", fast.NUMBA_ERROR or "numba is not available")
    base = cfgs[0]
    k, n, m = len(cfgs), base.agents, base.dim
    steps, every = base.steps, base.sample_every
    P, V = fast.run_flock(pos0, vel0, base.model, steps, every, n_group=n, progress=progress)
    t = (np.arange(P.shape[0]) * every) * base.model.dt_s  # as Flock.t: steps * dt
    out = []
    for g, c in enumerate(cfgs):
        pos = np.ascontiguousarray(P[:, g * n:(g + 1) * n])
        vel = np.ascontiguousarray(V[:, g * n:(g + 1) * n])
        mt = flock_metrics_series(pos, vel, base.model.radius_m, collision_m=c.collision_m)
        out.append(SimResult(c, t.copy(), pos, vel, mt))
    return out


def _group_pairs(ps, k: int, n: int) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """Candidate pairs of an ensemble (groups of n agents; no pair crosses groups) split into
    each group's local ``(I, J)``; None if ``ps`` is None."""
    if ps is None:
        return None
    if k == 1:
        return [(ps.I, ps.J)]
    g = ps.I // n
    order = np.argsort(g, kind="stable")
    bounds = np.searchsorted(g[order], np.arange(k + 1))
    I, J = ps.I[order], ps.J[order]
    return [(I[a:b] - q * n, J[a:b] - q * n) for q, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))]


class _PairReference:
    """The ``pair`` reference: each candidate pair's offset and time origin, taken when the pair
    comes within r (at t = 0: the initial offset, as the global reference), and re-taken when it
    meets again after more than ``gap_s`` out of range (or after it left the candidate list).

    ``update(pairs, pos, t)`` returns ``(pair_d0_m (P, m), pair_t_s (P,))`` for ``accel_batch``.
    """

    def __init__(self, radius_m: float, gap_s: float, n: int):
        self.r2 = radius_m ** 2
        self.gap_s = gap_s
        self.n = n
        self.version = None
        self.keys = np.empty(0, dtype=np.int64)
        self.d0 = np.empty((0, 0))
        self.t0 = np.empty(0)
        self.last_in = np.empty(0)

    def update(self, ps, pos: np.ndarray, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        m = pos.shape[1]
        keys = ps.I.astype(np.int64) * self.n + ps.J
        if self.keys.size == 0 or keys.size != self.keys.size or not np.array_equal(keys, self.keys):
            order = np.argsort(self.keys)
            sk = self.keys[order]
            idx = np.searchsorted(sk, keys)
            idx_c = np.minimum(idx, max(sk.size - 1, 0))
            found = (sk.size > 0) & (sk[idx_c] == keys) if sk.size else np.zeros(keys.size, dtype=bool)
            src = order[idx_c] if sk.size else idx_c
            d0 = np.full((keys.size, m), np.nan)
            t0 = np.full(keys.size, np.nan)
            last = np.full(keys.size, -np.inf)
            if sk.size:
                d0[found] = self.d0[src[found]]
                t0[found] = self.t0[src[found]]
                last[found] = self.last_in[src[found]]
            self.keys, self.d0, self.t0, self.last_in = keys, d0, t0, last
        d = pos[ps.J] - pos[ps.I]
        inr = np.einsum("ij,ij->i", d, d) <= self.r2
        enter = inr & (np.isnan(self.t0) | (t_s - self.last_in > self.gap_s + 1e-9))
        self.d0[enter] = d[enter]
        self.t0[enter] = t_s
        self.last_in[inr] = t_s
        tp = np.where(np.isnan(self.t0), t_s, t_s - self.t0)
        return self.d0, tp


def _run_plant(cfgs: Sequence[SimConfig], progress: ProgressFn | None) -> list[SimResult]:
    """The vehicle-model path: law -> (held) command -> plant -> actual state -> measurement.

    Per control tick (every ``substeps`` model steps), at time ``t``:
      1. every vehicle's position is measured (actual + GNSS-like bias + white noise);
      2. the law advances ``substeps`` model steps on the held measurements:
         - paper law: ``a`` from the measured positions (and, for posvel, the vehicles' actual
           velocities), the integrator ``v <- tanh-sat(v + a dt)`` per step; command ``v + v_mig``;
         - field law: ``field_batch_step`` per step, each agent seeing the others' references as
           published at the tick; the command is the last step's;
      3. the plant advances ``substeps`` model steps with that command held.
    Metrics, ``pos`` and ``vel`` are the vehicles' actual state. With the ideal plant, exact
    measurements, no migration and one step per tick, the paper's law gives exactly the ``Flock``
    path's numbers (a test pins it).
    """
    base = cfgs[0]
    k, n, m = len(cfgs), base.agents, base.dim
    dt = base.model.dt_s
    inits = [initial_conditions(c, np.random.default_rng(c.seed)) for c in cfgs]
    pos0 = np.concatenate([p for p, _ in inits])
    vel0 = np.concatenate([v for _, v in inits])
    N = k * n
    groups = np.repeat(np.arange(k), n) if k > 1 else None
    gidx = np.repeat(np.arange(k), n)
    noise_rngs = [np.random.default_rng([c.seed, 1]) for c in cfgs]
    noise = base.noise

    def draw(fn):
        return np.concatenate([fn(r) for r in noise_rngs]) if k > 1 else fn(noise_rngs[0])

    state = PlantState.start(pos0, vel0, base.plant, NoiseParams())
    if noise.walk_m > 0:
        state.bias_m = draw(lambda r: r.normal(0.0, noise.walk_m, size=(n, m)))

    def measure_all(st: PlantState, tick_s: float) -> np.ndarray:
        if noise.zero:
            return st.pos_m.copy()
        if noise.walk_m > 0 and tick_s > 0:
            st.bias_m = np.concatenate([
                advance_bias(st.bias_m[g * n:(g + 1) * n], tick_s, noise, noise_rngs[g]) for g in range(k)])
        return np.concatenate([
            measure(st.pos_m[g * n:(g + 1) * n], st.bias_m[g * n:(g + 1) * n], noise, noise_rngs[g])
            for g in range(k)])

    mig = base.migration
    mig_vec = np.zeros(m) if mig is None else mig
    sub = base.substeps
    tick_s = sub * dt
    law_field = base.law == "field"
    meas = measure_all(state, 0.0)
    # Each agent's p(0) (and its reference's start) is its position averaged over the hover that
    # precedes the start (DESIGN.md): ``p0_average_s`` of measurements at the control rate, so the
    # white noise is divided by sqrt(samples); the wandering bias is not averaged out.
    n_avg = max(1, int(round(base.p0_average_s / (base.substeps * dt))))
    p0 = state.pos_m + state.bias_m
    if noise.white_m > 0:
        p0 = p0 + draw(lambda rg: rg.normal(0.0, noise.white_m / math.sqrt(n_avg), size=(n, m)))
    # The law's state.
    v_int = vel0.copy()
    ref_pos, ref_vel = p0.copy(), vel0.copy()
    fp = base.field
    r = base.model.radius_m
    skin = 1.0 + 2.0 * (4.0 * noise.white_m + 2.0 * noise.walk_m)
    # held/extrapolated neighbours are within 2 (v_max + |v_mig|) T of the tick's references
    # Field law: the commanded frame (navigation), one per flock of the ensemble (rows (N, m)).
    steer = base.steer
    frame = FrameState.rest(m) if k == 1 else FrameState(np.zeros((k, m)), np.zeros((k, m)))
    center0 = np.stack([anchor_centroid(p0[g * n:(g + 1) * n]) for g in range(k)]) if k > 1 \
        else anchor_centroid(p0)
    frame_speed = max(float(np.linalg.norm(mig_vec)), base.nav.cruise_speed_m_s if base.goto_m else 0.0)
    vl_law = VerletList(r + 2.0 * (base.model.max_speed_m_s + frame_speed) * tick_s
                        if law_field else r, skin, "auto", groups)
    vl_guard = VerletList(max(fp.guard_distance_m, 1e-6), skin, "auto", groups)
    close_m = max(1.0, 2 * base.collision_m)
    vl_close = VerletList(close_m, 1.0, "auto", groups)
    min_sep_steps = np.full(k, np.inf)
    pair_ref = (_PairReference(r, base.pair_gap_s, N)
                if base.model.reference == "pair" and base.model.model != "posvel" else None)
    # Merge scenario: each half's transit, until the flock's first contact between the halves.
    merge = base.scenario == "merge"
    if merge:
        half = np.tile(merge_halves(n), k)
        transit = np.zeros((N, m))
        contact_s = np.full(k, np.nan)
        vl_meet = VerletList(r, 1.0, "auto", groups)

    def check_contact(time_s: float) -> None:
        ps = vl_meet.pairs(state.pos_m)
        cross = half[ps.I] != half[ps.J]
        I, J = ps.I[cross], ps.J[cross]
        d = state.pos_m[J] - state.pos_m[I]
        met = np.unique(gidx[I[np.einsum("ij,ij->i", d, d) <= r * r]])
        new = met[np.isnan(contact_s[met])]
        if new.size:
            contact_s[new] = time_s
        moving = ~(time_s >= contact_s + base.merge_engage_s - 1e-9)  # NaN (no contact yet): moving
        transit[:] = (merge_transit(state.pos_m.reshape(k, n, m), v_int.reshape(k, n, m),
                                    base.merge_speed_m_s) * moving[:, None, None]).reshape(N, m)

    steps, every = base.steps, base.sample_every
    n_samples = steps // every + 1
    t = np.empty(n_samples)
    pos = np.empty((k, n_samples, n, m))
    vel = np.empty((k, n_samples, n, m))
    metrics = {c: np.empty((k, n_samples)) for c in METRIC_COLUMNS + (PLANT_COLUMNS if law_field else ())}
    last_info = None

    def sample(s: int, time_s: float) -> None:
        t[s] = time_s
        for g in range(k):
            sl = slice(g * n, (g + 1) * n)
            pos[g, s], vel[g, s] = state.pos_m[sl], state.vel_m_s[sl]
            fm = flock_metrics(state.pos_m[sl], state.vel_m_s[sl], r, collision_m=cfgs[g].collision_m)
            for name, value in fm.as_dict().items():
                metrics[name][g, s] = value
            if law_field:
                if last_info is None:
                    err, teth, guard = np.zeros(n), np.zeros(n), np.zeros(n)
                else:
                    err = last_info.tracking_error_m[sl]
                    teth, guard = last_info.tether_active[sl], last_info.guard_active[sl]
                metrics["tracking_error_mean"][g, s] = float(err.mean())
                metrics["tracking_error_max"][g, s] = float(err.max())
                metrics["tether_active"][g, s] = float(np.count_nonzero(teth))
                metrics["guard_active"][g, s] = float(np.count_nonzero(guard))

    def track_close() -> None:
        ps = vl_close.pairs(state.pos_m)
        if ps.I.size:
            d = state.pos_m[ps.J] - state.pos_m[ps.I]
            d2 = np.einsum("ij,ij->i", d, d)
            np.minimum.at(min_sep_steps, gidx[ps.I], d2)

    sample(0, 0.0)
    track_close()
    prev_pub = None
    step = 0
    tick = 0
    while step < steps:
        t_tick = step * dt
        if tick > 0:
            meas = measure_all(state, tick_s)
        if law_field:
            held = ref_pos.copy()
            prev = prev_pub if (base.field_extrapolate and sub > 1 and prev_pub is not None) else None
            prev_pub = held

            def held_at(j: int, _h=held, _p=prev) -> np.ndarray:
                if _p is None or j == 0:
                    return _h
                return extrapolate_references(_h, _p, tick_s, j * dt)

            ps = vl_law.pairs(ref_pos)
            gps = vl_guard.pairs(meas) if fp.guard_distance_m > 0 else None
            d0 = tp = None
            if pair_ref is not None:  # the pair reference on the references, once per tick
                d0, tp = pair_ref.update(ps, ref_pos, t_tick)
            if merge:  # the transit moves each half's reference world, as a migration does
                v_int = ref_vel
                if np.isnan(contact_s).any() or transit.any():
                    check_contact(t_tick)
            for j in range(sub):
                # The reference moves with the frame's new velocity over the step, and is pinned
                # to the anchor at the step's start: X(t + dt) - X(t) = V(t + dt) dt exactly.
                disp_t = frame.disp_m
                frame = frame_step(frame, steer, center0, base.nav, dt)
                rows = (lambda x: x) if k == 1 else (lambda x: np.repeat(x, n, axis=0))
                ref_pos, ref_vel, cmd, last_info = field_batch_step(
                    ref_pos, ref_vel, meas, p0, t_tick + j * dt, base.model, fp,
                    migrate_m_s=rows(frame.vel_m_s) + (transit if merge else 0.0),
                    held_ref_pos_m=held_at(j), guard_pos_m=meas, pairs=ps, guard_pairs=gps,
                    frame_disp_m=rows(disp_t), pair_d0_m=d0,
                    pair_t_s=None if tp is None else tp + j * dt)
        else:
            if pair_ref is not None:
                ps = vl_law.pairs(meas)
                d0, tp = pair_ref.update(ps, meas, t_tick)
                res = accel_batch(meas, t_tick, base.model, pairs=ps, pair_d0_m=d0, pair_t_s=tp)
            else:
                res = accel_batch(meas, t_tick, base.model, pos0_m=p0, vel_m_s=state.vel_m_s,
                                  pairs=vl_law.pairs(meas))
            for j in range(sub):
                v_int = saturate_speed(v_int + res.accel * dt, base.model.max_speed_m_s)
            cmd = v_int + mig_vec
            if merge:
                if np.isnan(contact_s).any() or transit.any():
                    check_contact(t_tick)  # after the law's update: each half's mean is exact
                cmd = cmd + transit
        for j in range(min(sub, steps - step)):
            state = plant_step(state, cmd, dt, base.plant)
            step += 1
            track_close()
            if step % every == 0:
                sample(step // every, step * dt)
                if progress is not None:
                    progress(step, steps)
        tick += 1
    out = []
    for g, c in enumerate(cfgs):
        ms = float(np.sqrt(min_sep_steps[g])) if np.isfinite(min_sep_steps[g]) else float("nan")
        extra = {"min_separation_steps_m": ms}
        if merge:
            extra["merge_contact_s"] = float(contact_s[g])
        out.append(SimResult(c, t.copy(), pos[g], vel[g], {name: col[g] for name, col in metrics.items()},
                             extra))
    return out


# --------------------------------------------------------------------------------------------
# Headline figures


def _after(result: SimResult, t_from: float) -> np.ndarray:
    sel = result.t >= t_from - 1e-9
    return sel if sel.any() else np.ones_like(result.t, dtype=bool)


def formation_rigidity(result: SimResult, t_from: float = 20.0) -> float:
    """Mean over neighbour pairs (at ``t_from``) of the std of their distance afterwards (m).

    0 means a rigid formation; a flexible one reshapes and scores higher. O(n) (cell list).
    """
    sel = np.flatnonzero(_after(result, t_from))
    return pair_distance_std(result.pos[sel], result.config.model.radius_m)


def summarize(result: SimResult) -> dict:
    """Headline figures: alignment, separation, dispersion, collisions (after convergence)."""
    mt = result.metrics
    s20, s30 = _after(result, 20.0), _after(result, 30.0)
    return {
        "gamma_mean_after_20s": float(np.nanmean(mt["gamma"][s20])),
        "gamma_mean_after_30s": float(np.nanmean(mt["gamma"][s30])),
        "gamma_final": float(mt["gamma"][-1]),
        "min_separation_m": float(np.nanmin(mt["min_separation"])),
        # at every model step (plant path), else the sampled minimum
        "min_separation_all_steps_m": float(np.nanmin([
            np.nanmin(mt["min_separation"]),
            result.extra.get("min_separation_steps_m", np.nan)])),
        "min_separation_after_5s_m": float(np.nanmin(mt["min_separation"][_after(result, 5.0)])),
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
        **({"tracking_error_max_m": float(np.nanmax(mt["tracking_error_max"])),
            "tracking_error_mean_after_30s_m": float(np.nanmean(mt["tracking_error_mean"][s30])),
            "tether_active_samples": int(np.count_nonzero(mt["tether_active"] > 0)),
            "guard_active_samples": int(np.count_nonzero(mt["guard_active"] > 0))}
           if "tracking_error_max" in mt else {}),
        **({f"merge_{k}": v for k, v in merge_report(result).items()}
           if result.config.scenario == "merge" else {}),
        **steering_report(result),
    }


def steering_report(result: SimResult, t_from: float = 30.0) -> dict:
    """Where the flock went (ground truth, the vehicles' actual state): the centroid's speed
    and, after ``t_from``, its largest speed and its largest deviation from the commanded
    velocity (the migration, or 0; not for a goto, which decelerates) and that of its mean
    velocity over the window (``centroid_drift``); for a goto, the final distance of the
    centroid to the goal."""
    cfg = result.config
    vc = result.vel.mean(axis=1)  # (T, m)
    sel = _after(result, t_from)
    speed = np.linalg.norm(vc, axis=1)
    out = {
        "centroid_speed_final_m_s": float(speed[-1]),
        "centroid_speed_max_after_30s_m_s": float(speed[sel].max()),
    }
    if cfg.goto_m is None:
        target = np.zeros(cfg.dim) if cfg.migration is None else cfg.migration
        out["centroid_vel_error_max_after_30s_m_s"] = float(np.linalg.norm(vc[sel] - target, axis=1).max())
        # the mean velocity over the window (its displacement / time) against the command
        out["centroid_drift_after_30s_m_s"] = float(np.linalg.norm(vc[sel].mean(axis=0) - target))
    else:
        out["goto_error_final_m"] = float(np.linalg.norm(result.pos[-1].mean(axis=0) - np.asarray(cfg.goto_m)))
    return out


def _finite(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    return x[np.isfinite(x)]


def _nanmean(x: np.ndarray) -> float:
    v = _finite(x)
    return float(v.mean()) if v.size else float("nan")


def _nanmedian(x: np.ndarray) -> float:
    v = _finite(x)
    return float(np.median(v)) if v.size else float("nan")


def _nanmin(x: np.ndarray) -> float:
    v = _finite(x)
    return float(v.min()) if v.size else float("nan")


def merge_report(result: SimResult, settle_s: float = 20.0, tail_s: float = 10.0) -> dict:
    """What the late join did (merge scenario): figures of the run's samples around the contact.

    ``contact_s``: first contact (NaN: the halves never met; every other figure is then NaN).
    Over ``[contact + settle_s, end]``: ``gamma_after``, ``dispersion_after_m_s`` (whole flock).
    Over the last ``tail_s``: ``joined`` (share of samples with one connected neighbour graph),
    ``cross_pairs`` (mean number of pairs of agents of different halves within r) and
    ``half_velocity_gap_m_s`` (|mean velocity of one half - of the other|: 0 when they fly as one).
    ``align_time_s``: from contact until the velocity dispersion stays <= 0.1 m/s to the end.
    ``cross_drift_m``: the pairs that met (halves' pairs within r at some sample in the first
    ``max(merge_engage_s, 1 s)`` after contact), mean of (distance at the end - distance when
    first within r): how far the pairs that met are pushed apart (towards their stale global
    offsets, for the global reference) or pulled together.
    ``min_separation_median_after_m``: median of the minimum separation over ``[contact +
    settle_s, end]``; ``min_separation_after_m`` and ``collisions_after`` (max pairs <
    collision_m) from contact on (samples).
    """
    cfg = result.config
    nan = float("nan")
    tc = float(result.extra.get("merge_contact_s", nan))
    keys = ("gamma_after", "dispersion_after_m_s", "joined", "cross_pairs", "half_velocity_gap_m_s",
            "align_time_s", "cross_drift_m", "min_separation_median_after_m", "min_separation_after_m",
            "collisions_after")
    if not math.isfinite(tc):
        return {"contact_s": nan, **{k: nan for k in keys}}
    t, mt = result.t, result.metrics
    r = cfg.model.radius_m
    half = merge_halves(cfg.agents)
    after = t >= tc + settle_s - 1e-9
    if not after.any():
        after = t >= tc - 1e-9
    tail = t >= t[-1] - tail_s - 1e-9
    # pairs across the halves within r, per sample, from the cell list (O(n), never T x A x B)
    cross_at = lambda s: cross_pairs_within(result.pos[s], half, r)  # noqa: E731
    vgap = np.linalg.norm(result.vel[:, half].mean(axis=1) - result.vel[:, ~half].mean(axis=1), axis=1)
    disp = mt["velocity_dispersion"]
    from_c = np.flatnonzero(t >= tc - 1e-9)
    bad = from_c[disp[from_c] > 0.1]
    if bad.size == 0:
        align = 0.0
    elif bad[-1] + 1 < t.size:
        align = float(t[bad[-1] + 1] - tc)
    else:
        align = nan
    win = np.flatnonzero((t >= tc - 1e-9) & (t <= tc + max(cfg.merge_engage_s, 1.0) + 1e-9))
    nb = int(half.sum())
    met = [cross_at(s) for s in win]  # in sample order: a pair's first row is its entry
    keys = np.concatenate([a * nb + b for a, b, _ in met]) if met else np.empty(0, np.int64)
    if keys.size:
        keys, first = np.unique(keys, return_index=True)  # sorted by (a, b)
        d_entry = np.concatenate([d for _, _, d in met])[first]
        a_idx, b_idx = keys // nb, keys % nb
        last = result.pos[-1]
        d_last = np.linalg.norm(last[half][b_idx] - last[~half][a_idx], axis=-1)
        drift = float((d_last - d_entry).mean())
    else:
        drift = nan
    sel_c = t >= tc - 1e-9
    return {
        "contact_s": tc,
        "gamma_after": _nanmean(mt["gamma"][after]),
        "dispersion_after_m_s": _nanmean(disp[after]),
        "joined": float(np.mean(mt["union"][tail] >= 1.0 - 1e-9)),
        "cross_pairs": float(np.mean([cross_at(s)[0].size for s in np.flatnonzero(tail)])),
        "half_velocity_gap_m_s": float(vgap[tail].mean()),
        "align_time_s": align,
        "cross_drift_m": drift,
        "min_separation_median_after_m": _nanmedian(mt["min_separation"][after]),
        "min_separation_after_m": _nanmin(mt["min_separation"][sel_c]),
        "collisions_after": int(np.nanmax(mt["collisions"][sel_c])),
    }


# --------------------------------------------------------------------------------------------
# Output files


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
        from flockctl import plots as plotting  # matplotlib only when figures are wanted

        if title is None:
            title = f"{result.config.label} law, batch, N = {result.config.agents}"
        plotting.paper_figures(result.t, result.pos, result.vel, result.metrics, out, title=title)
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
