"""The dense O(N^2) forms of the metrics, as they were before the cell-list forms replaced them.

Not used by the simulator: they are the reference that ``tests/model/test_metrics_linear.py``
pins the O(N) forms of ``flockctl.model.metrics`` to, and the baseline of
``benchmarks/bench_sim.py``. At N = 10,000 ``formation_rigidity_dense`` allocates N x N x m
float64 (1.6 GB in 2D). Pure numpy.
"""

from __future__ import annotations

import numpy as np


def formation_rigidity_dense(pos_T: np.ndarray, radius_m: float) -> float:
    """``metrics.formation_rigidity`` from the N x N distance matrix of the first sample."""
    if pos_T.shape[0] < 2:
        return float("nan")
    first = pos_T[0]
    d = np.linalg.norm(first[:, None] - first[None], axis=-1)
    ii, jj = np.nonzero(np.triu(d <= radius_m, 1))
    if ii.size == 0:
        return float("nan")
    dist = np.linalg.norm(pos_T[:, jj] - pos_T[:, ii], axis=-1)  # (T, P)
    return float(dist.std(axis=0).mean())


def largest_component_share_dense(I: np.ndarray, J: np.ndarray, n: int) -> float:
    """``metrics.largest_component_share`` by ``np.minimum.at`` (unbuffered scatter) rounds."""
    if n == 0:
        return float("nan")
    label = np.arange(n)
    if I.size:
        while True:
            new = label.copy()
            np.minimum.at(new, I, label[J])
            np.minimum.at(new, J, label[I])
            new = new[new]
            if np.array_equal(new, label):
                break
            label = new
    return float(np.bincount(label).max() / n)


def cross_distances_dense(pos_T: np.ndarray, group_b: np.ndarray) -> np.ndarray:
    """(T, A, B) distances between the agents of group A (``~group_b``) and of group B."""
    pa, pb = pos_T[:, ~group_b], pos_T[:, group_b]
    return np.sqrt(sum((pb[:, None, :, c] - pa[:, :, None, c]) ** 2 for c in range(pa.shape[-1])))
