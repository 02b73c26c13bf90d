"""The pair reference for one agent (per-agent form of ``flockctl.sim.plant._PairReference``). Pure.

The paper's alignment term compares each pair's offset with the global ``p_j(0) - p_i(0)`` and
weighs it with the flock's time ``t``. A pair that first meets long after ``t = 0`` - a late
joiner, a replacement vehicle, two groups merging - is then pulled towards the offset it had when
it was far apart, and never merges (docs/model.md section 4: 0/20 seeds joined). With the pair
reference each pair keeps its own offset ``d0_ij`` and time origin ``t0_ij``, taken when the pair
comes within ``r`` (at ``t = 0`` that is the initial offset with ``t0 = 0``: the paper's reference
for every pair in range at the start) and re-taken when it meets again after more than ``gap_s``
out of range; the weight uses the pair's own age ``t - t0_ij`` (20/20 joined).

``PairReference.update(ids, own, nbrs, t)`` is called once per model step with the neighbour rows
the law sees; it returns ``(d0 (K, m), age (K,))`` for ``accel_agent(nbr_d0_m=, nbr_t_s=)``.
Rows never in range have NaN offsets (no alignment term) and age ``t``.
"""

from __future__ import annotations

import math

import numpy as np


class PairReference:
    def __init__(self, radius_m: float, gap_s: float = 1.0):
        self.r2 = radius_m ** 2
        self.gap_s = gap_s
        self.d0: dict[int, np.ndarray] = {}
        self.t0: dict[int, float] = {}
        self.last_in: dict[int, float] = {}

    def reset(self) -> None:
        self.d0.clear()
        self.t0.clear()
        self.last_in.clear()

    def update(self, ids: np.ndarray, own_m: np.ndarray, nbr_m: np.ndarray,
               t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``ids`` (K,), own position (m,), neighbours' positions (K, m) (the law's, i.e. their
        references), model time ``t_s``: the offsets and ages of the pairs (K, m), (K,)."""
        own = np.asarray(own_m, dtype=np.float64)
        q = np.asarray(nbr_m, dtype=np.float64).reshape(-1, own.shape[0])
        d = q - own
        with np.errstate(invalid="ignore"):
            inr = np.einsum("ij,ij->i", d, d) <= self.r2
        k = q.shape[0]
        d0 = np.full((k, own.shape[0]), np.nan)
        age = np.full(k, float(t_s))
        for row in range(k):
            j = int(ids[row])
            if inr[row]:
                if j not in self.t0 or t_s - self.last_in.get(j, -math.inf) > self.gap_s + 1e-9:
                    self.d0[j] = d[row].copy()
                    self.t0[j] = float(t_s)
                self.last_in[j] = float(t_s)
            if j in self.t0:
                d0[row] = self.d0[j]
                age[row] = t_s - self.t0[j]
        return d0, age


def join_transit(own_m: np.ndarray, nbr_m: np.ndarray, radius_m: float, speed_m_s: float,
                 engage: float = 0.8) -> np.ndarray:
    """A velocity (m,) towards the nearest known member while none is within ``engage x r``;
    zero once one is (or with no member known). Added outside the model, as a migration is
    (docs/model.md section 4: the late-join study's transit), so that a vehicle that joins
    away from the flock - a reserve on its pad, a flock that drifted - meets it."""
    own = np.asarray(own_m, dtype=np.float64)
    q = np.asarray(nbr_m, dtype=np.float64).reshape(-1, own.shape[0])
    ok = np.isfinite(q).all(axis=1)
    if not ok.any() or not np.isfinite(own).all() or speed_m_s <= 0:
        return np.zeros_like(own)
    d = q[ok] - own
    dist = np.sqrt(np.einsum("ij,ij->i", d, d))
    k = int(np.argmin(dist))
    if dist[k] <= engage * radius_m or dist[k] < 1e-9:
        return np.zeros_like(own)
    return speed_m_s * d[k] / dist[k]
