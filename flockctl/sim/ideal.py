"""The ideal path: the paper's laws flying ideal agents on exact positions (``Flock``, or its
compiled forms ``flockctl.fast`` (numba) and ``flockctl.ckernel`` (C)), every flock of an ensemble
in one kernel call per step."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from flockctl.errors import ParameterError
from flockctl.model import Flock, flock_metrics
from flockctl.model.metrics import METRIC_COLUMNS, SERIES_DENSE_MAX_N, flock_metrics_series
from flockctl.sim.config import SimConfig
from flockctl.sim.result import ProgressFn, SimResult
from flockctl.sim.scenario import initial_conditions

#: the batch simulator's kernels: numpy (the default and the reference), numba, c
KERNELS: tuple[str, ...] = ("numpy", "numba", "c")


def run_ideal(cfgs: Sequence[SimConfig], progress: ProgressFn | None, *,
              kernel: str = "numpy") -> list[SimResult]:
    """Integrate an ensemble (checked by ``run_many``) on the ``Flock`` path: numpy, numba or c."""
    base = cfgs[0]
    k, n, m = len(cfgs), base.agents, base.dim
    inits = [initial_conditions(c, np.random.default_rng(c.seed)) for c in cfgs]
    pos0 = np.concatenate([p for p, _ in inits])
    vel0 = np.concatenate([v for _, v in inits])
    if kernel != "numpy":
        return run_compiled(cfgs, pos0, vel0, progress, kernel)
    groups = np.repeat(np.arange(k), n) if k > 1 else None
    # one small flock: all pairs at once (DenseStep, the same to ~1e-13 m); an ensemble stays on
    # the pair kernel the vehicle-model path uses, which an ideal plant then reproduces bit for
    # bit (tests/test_field_sim.py)
    flock = Flock(pos0, vel0, base.model, groups=groups, step_method="auto" if k == 1 else "pairs")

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
        split = _group_pairs(flock.sample_pairs(), k, n)  # the kernel's candidates
        for g in range(k):
            sl = slice(g * n, (g + 1) * n)
            pos[g, s], vel[g, s] = flock.pos[sl], flock.vel[sl]
            fm = flock_metrics(flock.pos[sl], flock.vel[sl], base.model.radius_m,
                               collision_m=cfgs[g].collision_m,
                               pairs=split[g] if split is not None else None)
            for name, value in fm.as_dict().items():
                metrics[name][g, s] = value

    sample(0)
    for s in range(1, n_samples):
        flock.advance(every)
        sample(s)
        if progress is not None:
            progress(s * every, steps)
    flock.advance(steps - (n_samples - 1) * every)  # the steps after the last sample, if any
    if after:
        for g in range(k):
            for name, col in flock_metrics_series(pos[g], vel[g], base.model.radius_m,
                                                  collision_m=cfgs[g].collision_m).items():
                metrics[name][g] = col
    return [
        SimResult(c, t.copy(), pos[g], vel[g], {name: col[g] for name, col in metrics.items()})
        for g, c in enumerate(cfgs)
    ]


def _compiled(kernel: str):
    if kernel == "numba":
        from flockctl import fast

        return fast
    from flockctl import ckernel

    return ckernel


def kernel_error(kernel: str) -> str | None:
    """None if ``kernel`` runs in this interpreter; else why not (an unknown name, numba not
    installed, the C extension not built)."""
    if kernel not in KERNELS:
        return f"must be one of {', '.join(KERNELS)}, got {kernel!r}"
    if kernel == "numpy":
        return None
    compiled = _compiled(kernel)
    if compiled.available():
        return None
    error = compiled.NUMBA_ERROR if kernel == "numba" else compiled.CKERNEL_ERROR
    return error or f"the {kernel} kernel is not available"


def run_compiled(cfgs: Sequence[SimConfig], pos0: np.ndarray, vel0: np.ndarray,
                 progress: ProgressFn | None, kernel: str) -> list[SimResult]:
    """The ``Flock`` path compiled (``numba``: flockctl.fast; ``c``: flockctl.ckernel, the same
    kernel built at install), then every sample's metrics (``c``: compiled as well,
    ``ckernel.flock_metrics_series``; ``numba``: the numpy form)."""
    error = kernel_error(kernel)
    if error is not None:
        raise ParameterError("kernel", error)
    compiled = _compiled(kernel)
    series = compiled.flock_metrics_series if kernel == "c" else flock_metrics_series
    base = cfgs[0]
    n = base.agents
    steps, every = base.steps, base.sample_every
    P, V = compiled.run_flock(pos0, vel0, base.model, steps, every, n_group=n, progress=progress)
    t = (np.arange(P.shape[0]) * every) * base.model.dt_s  # as Flock.t: steps * dt
    out = []
    for g, c in enumerate(cfgs):
        pos = np.ascontiguousarray(P[:, g * n:(g + 1) * n])
        vel = np.ascontiguousarray(V[:, g * n:(g + 1) * n])
        mt = series(pos, vel, base.model.radius_m, collision_m=c.collision_m)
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

