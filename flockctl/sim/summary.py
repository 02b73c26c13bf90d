"""The headline figures of a run (``summarize``): alignment, separation, dispersion,
collisions, rigidity, where the flock went, and the late join's report."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from flockctl.model.metrics import formation_rigidity as pair_distance_std
from flockctl.sim.latejoin import merge_report

if TYPE_CHECKING:
    from flockctl.sim.result import SimResult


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
        "min_separation_median_after_20s_m": _nanmedian(mt["min_separation"][s20]),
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


def _nanmedian(x: np.ndarray) -> float:
    """``np.nanmedian`` (nan if all are nan, the same value), without importing ``numpy.ma``
    as ``np.median`` does on its first call (~15 ms of a small run's start-up)."""
    x = np.sort(np.asarray(x, dtype=np.float64)[~np.isnan(x)])
    k = x.size
    if k == 0:
        return float("nan")
    return float(x[k // 2]) if k % 2 else float((x[k // 2 - 1] + x[k // 2]) / 2.0)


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
