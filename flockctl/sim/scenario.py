"""The scenarios' initial state (the paper's square; the late join's two half-flocks) and the
late join's transit, which brings the halves together (added to the command outside the model)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from flockctl.errors import ParameterError
from flockctl.sim.config import PAPER_N, PAPER_SQUARE_M, SimConfig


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
