"""The late-join report (merge scenario): ``merge_report``, figures from the halves' contact on."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from flockctl.model.metrics import cross_pairs_within
from flockctl.sim.scenario import merge_halves

if TYPE_CHECKING:
    from flockctl.sim.result import SimResult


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
