"""``run`` and ``run_many``: check an ensemble, then integrate it on the ideal path
(``flockctl.sim.ideal``) or the vehicle-model path (``flockctl.sim.plant``)."""

from __future__ import annotations

from typing import Sequence

from flockctl.errors import ParameterError
from flockctl.sim.config import SimConfig
from flockctl.sim.ideal import KERNELS, kernel_error, run_ideal
from flockctl.sim.plant import run_plant
from flockctl.sim.result import ProgressFn, SimResult

__all__ = ["KERNELS", "kernel_error", "kernel_for", "run", "run_many"]


def kernel_for(cfg: SimConfig, kernel: str, *, plant_path: bool = False) -> str:
    """The kernel that runs ``cfg`` when ``kernel`` is asked for: a compiled one runs the ideal
    path of the paper's laws only, so a config of the vehicle-model path (``cfg.uses_plant``, or
    ``plant_path``) runs on numpy (what a sweep or a comparison of mixed cases does)."""
    return "numpy" if cfg.uses_plant or plant_path else kernel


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
    ``kernel="numba"`` runs the ``Flock`` path compiled (``flockctl.fast``, the optional extra),
    ``kernel="c"`` the same kernel compiled at install (``flockctl.ckernel``, an optional
    extension); both pinned to numpy by tests. numpy is the default and the reference.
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
        raise ParameterError("kernel", kernel_error(kernel) or kernel)
    if base.uses_plant or plant_path:
        if kernel != "numpy":
            raise ParameterError("kernel", f"the {kernel} kernel runs the ideal path of the paper's "
                                 "laws only (no plant, noise, control rate, migration, pair reference)")
        return run_plant(cfgs, progress)
    return run_ideal(cfgs, progress, kernel=kernel)
