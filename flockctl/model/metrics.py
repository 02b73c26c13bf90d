"""Flock metrics at one instant. Pure numpy; positions (N, m) in metres, velocities (N, m) in m/s.

- ``gamma``: the paper's alignment metric, mean over agents (with >= 1 neighbour) of the mean cosine
  between the agent's velocity and each neighbour's; a zero velocity contributes cosine 0.
- ``min_separation``: smallest pairwise distance (m).
- ``neighbors_mean/min/max``: neighbourhood size |N_i|.
- ``union``: share of agents in the largest connected component of the neighbour graph.
- ``collisions``: number of pairs closer than ``collision_m`` (default 0.5 m).
- ``cohesion_radius``: largest distance of an agent from the flock's centroid (m).
- ``velocity_dispersion``: mean |v_i - v_mean| (m/s), speed relative to the flock's centre velocity.
  It reveals oscillation that gamma can hide.

Over a sampled run (``pos_T`` (T, N, m)):

- ``formation_rigidity``: mean over the neighbour pairs at the first sample of the standard
  deviation of their distance over the samples (m).
- ``cross_pairs_within``: the pairs of agents of two groups within a radius at one instant.

Every function is O(N) in time and memory at constant density (O(N T) over T samples): the pairs
come from the cell list of ``neighbors.find_pairs``, never from an N x N matrix, and the results
equal the dense forms (``flockctl.model.metrics_dense``, the reference the tests pin them to).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from flockctl.model.neighbors import find_pairs

METRIC_COLUMNS = (
    "gamma",
    "min_separation",
    "neighbors_mean",
    "neighbors_min",
    "neighbors_max",
    "velocity_dispersion",
    "union",
    "collisions",
    "cohesion_radius",
    "speed_mean",
)


@dataclass(frozen=True)
class FlockMetrics:
    gamma: float
    min_separation: float
    neighbors_mean: float
    neighbors_min: int
    neighbors_max: int
    velocity_dispersion: float
    union: float
    collisions: int
    cohesion_radius: float
    speed_mean: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def gamma_alignment(vel: np.ndarray, I: np.ndarray, J: np.ndarray, n: int,
                    counts: np.ndarray | None = None) -> float:
    """The paper's gamma over the neighbour pairs ``(I, J)`` (unordered); ``counts``: each
    agent's number of pairs, if known."""
    if I.size == 0:
        return float("nan")
    speed = np.linalg.norm(vel, axis=1)
    unitT = np.ascontiguousarray((vel / np.where(speed > 1e-12, speed, np.inf)[:, None]).T)
    cos = unitT[0].take(I) * unitT[0].take(J)
    for c in range(1, unitT.shape[0]):
        cos += unitT[c].take(I) * unitT[c].take(J)
    if counts is None:
        counts = np.bincount(I, minlength=n) + np.bincount(J, minlength=n)
    per_agent = np.bincount(I, cos, minlength=n) + np.bincount(J, cos, minlength=n)
    has = counts > 0
    return float(np.mean(per_agent[has] / counts[has]))


def component_labels(I: np.ndarray, J: np.ndarray, n: int) -> np.ndarray:
    """Connected components of the graph with edges (I, J) on n nodes: (n,) labels, each the
    smallest node index of its component.

    Shiloach-Vishkin style: each round hooks every edge's root label and every node's label to
    the other end's label (``np.minimum.at`` on the n labels), then compresses the label chains
    by pointer jumping; labels only decrease and stay inside their component, so at the fixed
    point they are constant on components and equal to the smallest index. O(E) per round, a few
    rounds (6 at n = 10,000 at the paper's density)."""
    f = np.arange(n)
    if I.size == 0:
        return f
    src = np.concatenate([I, J])
    dst = np.concatenate([J, I])
    while True:
        fd = f[dst]
        g = f.copy()
        np.minimum.at(g, f[src], fd)  # hook the roots
        np.minimum.at(g, src, fd)
        while True:  # pointer jumping: g[x] <= x, so chains end
            h = g[g]
            if np.array_equal(h, g):
                break
            g = h
        if np.array_equal(g, f):
            return f
        f = g


def largest_component_share(I: np.ndarray, J: np.ndarray, n: int) -> float:
    """Share of agents in the largest connected component of the graph with edges (I, J)."""
    if n == 0:
        return float("nan")
    return float(np.bincount(component_labels(I, J, n)).max() / n)


def min_separation(pos: np.ndarray, I: np.ndarray, J: np.ndarray) -> float:
    """Smallest distance over pairs (I, J); exact if (I, J) contains every close pair."""
    n = pos.shape[0]
    if n < 2:
        return float("nan")
    if I.size:
        d = pos[J] - pos[I]
        return float(np.sqrt(np.einsum("ij,ij->i", d, d).min()))
    # No pair within the search radius: widen until one is found (rare: a dispersed flock).
    cutoff = 1.0
    span = float(np.ptp(pos, axis=0).max()) + 1.0
    while True:
        cutoff *= 4.0
        I2, J2 = find_pairs(pos, cutoff)
        if I2.size or cutoff > 4 * span:
            break
    if not I2.size:
        return float("nan")
    d = pos[J2] - pos[I2]
    return float(np.sqrt(np.einsum("ij,ij->i", d, d).min()))


def flock_metrics(
    pos: np.ndarray,
    vel: np.ndarray,
    radius_m: float,
    *,
    collision_m: float = 0.5,
    pairs: tuple[np.ndarray, np.ndarray] | None = None,
) -> FlockMetrics:
    """All metrics at one instant. ``pairs`` may be a candidate superset within >= radius."""
    pos = np.asarray(pos, dtype=np.float64)
    vel = np.asarray(vel, dtype=np.float64)
    n = pos.shape[0]
    I, J = pairs if pairs is not None else find_pairs(pos, radius_m)
    posT = np.ascontiguousarray(pos.T)  # one contiguous row per component: fast gathers
    d2 = np.zeros(I.size)
    for x in posT:
        dx = x.take(J) - x.take(I)
        d2 += dx * dx
    inr = d2 <= radius_m**2
    I, J, d2 = I[inr], J[inr], d2[inr]
    counts = np.bincount(I, minlength=n) + np.bincount(J, minlength=n)
    vmean = vel.mean(axis=0)
    speed = np.linalg.norm(vel, axis=1)
    centroid = pos.mean(axis=0)
    return FlockMetrics(
        gamma=gamma_alignment(vel, I, J, n, counts),
        min_separation=float(np.sqrt(d2.min())) if d2.size else min_separation(pos, I, J),
        neighbors_mean=float(counts.mean()) if n else float("nan"),
        neighbors_min=int(counts.min()) if n else 0,
        neighbors_max=int(counts.max()) if n else 0,
        velocity_dispersion=float(np.linalg.norm(vel - vmean, axis=1).mean()),
        union=largest_component_share(I, J, n),
        collisions=int(np.count_nonzero(d2 < collision_m**2)),
        cohesion_radius=float(np.linalg.norm(pos - centroid, axis=1).max()),
        speed_mean=float(speed.mean()),
    )


def _norm_last(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` with the same arithmetic (sum of the squared components in
    order, then sqrt), one component at a time: a reduction over a last axis of 2 or 3 is slow."""
    acc = x[..., 0] * x[..., 0]
    for c in range(1, x.shape[-1]):
        acc += x[..., c] * x[..., c]
    return np.sqrt(acc)


def _pairs_within(pos: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs ``I < J`` with ``|p_J - p_I| <= radius_m`` in lexicographic order, and their
    distances. Candidates from the cell list at a slightly larger cutoff, then the exact test on
    ``np.linalg.norm`` of the difference (the dense forms' arithmetic, so the same pairs)."""
    I, J = find_pairs(pos, radius_m * (1 + 1e-9) + 1e-12)
    dist = _norm_last(pos[J] - pos[I])
    keep = dist <= radius_m
    I, J, dist = I[keep], J[keep], dist[keep]
    order = np.lexsort((J, I))
    return I[order], J[order], dist[order]


def formation_rigidity(pos_T: np.ndarray, radius_m: float, *, chunk_elems: int = 1 << 22) -> float:
    """Mean over the pairs within ``radius_m`` at the first sample of the std of their distance
    over the samples (m); ``pos_T`` (T, N, m). NaN with fewer than 2 samples or no pair.

    O(N) pairs (cell list) and O(T x chunk) working memory: the pairs are taken a chunk at a time
    (``chunk_elems`` distances per chunk), each pair's std over T exactly as ``np.std(axis=0)``."""
    pos_T = np.asarray(pos_T, dtype=np.float64)
    T = pos_T.shape[0]
    if T < 2:
        return float("nan")
    I, J, _ = _pairs_within(pos_T[0], radius_m)
    if I.size == 0:
        return float("nan")
    std = np.empty(I.size)
    step = max(1, chunk_elems // T)
    comps = [np.ascontiguousarray(pos_T[:, :, c]) for c in range(pos_T.shape[2])]  # (T, N) each
    for lo in range(0, I.size, step):
        ii, jj = I[lo:lo + step], J[lo:lo + step]
        d2 = None
        for x in comps:  # the sum of squares in component order, as np.linalg.norm
            dx = x[:, jj] - x[:, ii]
            dx *= dx
            d2 = dx if d2 is None else np.add(d2, dx, out=d2)
        std[lo:lo + step] = np.sqrt(d2).std(axis=0)
    return float(std.mean())


def cross_pairs_within(
    pos: np.ndarray, group_b: np.ndarray, radius_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (a, b) of an agent of group A (``~group_b``) and one of group B within
    ``radius_m`` at one instant: ``(a, b, dist)`` with ``a``, ``b`` indices *within* each group
    (the positions of ``pos[~group_b]`` and ``pos[group_b]``), ordered by (a, b). O(N)."""
    group_b = np.asarray(group_b, dtype=bool)
    I, J, dist = _pairs_within(np.asarray(pos, dtype=np.float64), radius_m)
    cross = group_b[I] != group_b[J]
    I, J, dist = I[cross], J[cross], dist[cross]
    a_glob = np.where(group_b[I], J, I)
    b_glob = np.where(group_b[I], I, J)
    rank = np.cumsum(group_b) - 1, np.cumsum(~group_b) - 1  # index within B, within A
    a, b = rank[1][a_glob], rank[0][b_glob]
    order = np.lexsort((b, a))
    return a[order], b[order], dist[order]


SERIES_DENSE_MAX_N = 128  # at or below, flock_metrics_series works on all pairs of a chunk of samples


def flock_metrics_series(
    pos_T: np.ndarray, vel_T: np.ndarray, radius_m: float, *, collision_m: float = 0.5,
    chunk_elems: int = 1 << 17,
) -> dict[str, np.ndarray]:
    """``flock_metrics`` at every sample of (T, N, m) positions and velocities: column -> (T,).

    Up to ``SERIES_DENSE_MAX_N`` agents every pair of a chunk of samples at once (a (C, N, N)
    array of ``chunk_elems`` elements at most: one vectorised pass instead of T small calls);
    above, ``flock_metrics`` per sample (cell lists, O(N)). The same numbers either way (a test
    pins them; sums may differ in the last bits)."""
    pos_T = np.asarray(pos_T, dtype=np.float64)
    vel_T = np.asarray(vel_T, dtype=np.float64)
    T, n, m = pos_T.shape
    out = {c: np.empty(T) for c in METRIC_COLUMNS}
    if n > SERIES_DENSE_MAX_N or n < 2:
        for s in range(T):
            for k, v in flock_metrics(pos_T[s], vel_T[s], radius_m, collision_m=collision_m).as_dict().items():
                out[k][s] = v
        return out
    C = max(1, chunk_elems // (n * n))
    diag = np.arange(n)
    for lo in range(0, T, C):
        p, v = pos_T[lo:lo + C], vel_T[lo:lo + C]
        sl = slice(lo, lo + p.shape[0])
        # all ordered pairs, component rows: D[t, k, i, j] = p_j - p_i (the i < j half are
        # find_pairs' differences; the other half their exact negatives, so d2 is symmetric)
        pT = np.ascontiguousarray(p.transpose(0, 2, 1))
        D = pT[:, :, None, :] - pT[:, :, :, None]
        d2 = D[:, 0] * D[:, 0]
        for c in range(1, m):
            d2 += D[:, c] * D[:, c]
        del D
        d2[:, diag, diag] = np.inf  # no self pair
        A = d2 <= radius_m ** 2
        counts = A.sum(axis=2)
        speed = np.sqrt(np.einsum("tij,tij->ti", v, v))
        unit = v / np.where(speed > 1e-12, speed, np.inf)[..., None]
        cos = np.matmul(unit, unit.transpose(0, 2, 1))
        cos *= A
        per = cos.sum(axis=2)
        has = counts > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            g = np.where(has, per / np.where(has, counts, 1), 0.0).sum(axis=1) / has.sum(axis=1)
        out["gamma"][sl] = np.where(has.any(axis=1), g, np.nan)
        flat = d2.reshape(d2.shape[0], -1)
        out["min_separation"][sl] = np.sqrt(flat.min(axis=1))
        out["neighbors_mean"][sl] = counts.mean(axis=1)
        out["neighbors_min"][sl] = counts.min(axis=1)
        out["neighbors_max"][sl] = counts.max(axis=1)
        out["velocity_dispersion"][sl] = np.linalg.norm(v - v.mean(axis=1, keepdims=True), axis=2).mean(axis=1)
        out["collisions"][sl] = np.count_nonzero(flat < collision_m ** 2, axis=1) // 2
        out["cohesion_radius"][sl] = np.linalg.norm(p - p.mean(axis=1, keepdims=True), axis=2).max(axis=1)
        out["speed_mean"][sl] = speed.mean(axis=1)
        # largest component: min-label propagation over the adjacency, with pointer jumping
        lt = np.uint8 if n < 255 else np.int64  # small labels: 8x less memory per round
        label = np.broadcast_to(np.arange(n, dtype=lt), (p.shape[0], n)).copy()
        big = lt(n)
        while True:
            new = np.minimum(label, np.where(A, label[:, None, :], big).min(axis=2))
            new = np.take_along_axis(new, new, axis=1)
            if np.array_equal(new, label):
                break
            label = new
        sizes = np.zeros((p.shape[0], n), dtype=np.int64)
        np.add.at(sizes, (np.arange(p.shape[0])[:, None], label), 1)
        out["union"][sl] = sizes.max(axis=1) / n
    return out
