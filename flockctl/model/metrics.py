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


def gamma_alignment(vel: np.ndarray, I: np.ndarray, J: np.ndarray, n: int) -> float:
    """The paper's gamma over the neighbour pairs ``(I, J)`` (unordered)."""
    if I.size == 0:
        return float("nan")
    speed = np.linalg.norm(vel, axis=1)
    unit = vel / np.where(speed > 1e-12, speed, np.inf)[:, None]
    cos = np.einsum("ij,ij->i", unit[I], unit[J])
    counts = np.bincount(I, minlength=n) + np.bincount(J, minlength=n)
    per_agent = np.bincount(I, cos, minlength=n) + np.bincount(J, cos, minlength=n)
    has = counts > 0
    return float(np.mean(per_agent[has] / counts[has]))


def largest_component_share(I: np.ndarray, J: np.ndarray, n: int) -> float:
    """Share of agents in the largest connected component of the graph with edges (I, J)."""
    if n == 0:
        return float("nan")
    label = np.arange(n)
    if I.size:
        while True:
            new = label.copy()
            np.minimum.at(new, I, label[J])
            np.minimum.at(new, J, label[I])
            new = new[new]  # pointer jumping
            if np.array_equal(new, label):
                break
            label = new
    return float(np.bincount(label).max() / n)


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
    d = pos[J] - pos[I]
    d2 = np.einsum("ij,ij->i", d, d)
    inr = d2 <= radius_m**2
    I, J, d2 = I[inr], J[inr], d2[inr]
    counts = np.bincount(I, minlength=n) + np.bincount(J, minlength=n)
    vmean = vel.mean(axis=0)
    speed = np.linalg.norm(vel, axis=1)
    centroid = pos.mean(axis=0)
    return FlockMetrics(
        gamma=gamma_alignment(vel, I, J, n),
        min_separation=min_separation(pos, I, J),
        neighbors_mean=float(counts.mean()) if n else float("nan"),
        neighbors_min=int(counts.min()) if n else 0,
        neighbors_max=int(counts.max()) if n else 0,
        velocity_dispersion=float(np.linalg.norm(vel - vmean, axis=1).mean()),
        union=largest_component_share(I, J, n),
        collisions=int(np.count_nonzero(d2 < collision_m**2)),
        cohesion_radius=float(np.linalg.norm(pos - centroid, axis=1).max()),
        speed_mean=float(speed.mean()),
    )
