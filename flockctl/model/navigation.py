"""Steering the field-law flock: the commanded frame profile. Pure numpy (and math).

The field law's reference world is the paper's model in a *frame* that moves with the command.
This module computes that frame: its displacement ``X(t)`` from the epoch and its velocity
``V(t) = dX/dt``, the same numbers on every agent (a pure function of the command, the model
step and every agent's ``p(0)``). The field law (``flockctl.model.field``) moves each reference
with ``V`` (outside the model: the law sees relative positions only) and pins each agent's
reference to its **anchor** ``p_i(0) + X(t)`` with the navigation term
``a_nav = -k_x (p_ref - p_i(0) - X) - k_v v_ref`` (docs/model.md, section 3.5).

Commands (``SteerCommand.kind``):

- ``station`` (the default): the frame comes to rest; the flock keeps its station.
- ``migrate``: the frame flies at the commanded velocity ``vector`` (m/s).
- ``goto``: the frame carries the flock's anchor centroid ``mean_j p_j(0) + X`` to the point
  ``vector`` (shared frame, m) at ``cruise_speed_m_s`` and stops there.

Every change of the frame's velocity is a ramp of at most ``accel_m_s2``: a command is never a
step. Because ``V`` is common to every reference, a command moves the whole reference world
rigidly; it never pushes a pair together. A goto decelerates on ``v = sqrt(2 a d)`` so that it
stops at the goal without overshoot.

Shapes: ``(m,)`` vectors, metres, m/s, in the shared frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flockctl.errors import ParameterError

STEER_KINDS: tuple[str, ...] = ("station", "migrate", "goto")


@dataclass(frozen=True)
class NavParams:
    """How commands are flown (one set per swarm; every agent must use the same)."""

    #: goto: speed of the frame along the way (m/s)
    cruise_speed_m_s: float = 1.0
    #: bound on the frame's acceleration: every command is a ramp (m/s^2)
    accel_m_s2: float = 0.2

    def __post_init__(self) -> None:
        for name in ("cruise_speed_m_s", "accel_m_s2"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ParameterError(name, f"must be a finite number > 0, got {v!r}")


@dataclass(frozen=True)
class SteerCommand:
    """What the flock is told to do: ``kind`` and its ``vector`` (velocity m/s for migrate, goal
    point m for goto, ignored for station)."""

    kind: str = "station"
    vector: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.kind not in STEER_KINDS:
            raise ParameterError("kind", f"must be one of {', '.join(STEER_KINDS)}, got {self.kind!r}")
        if self.kind != "station":
            v = self.vector
            if v is None or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                    and math.isfinite(x) for x in v):
                raise ParameterError("vector", f"{self.kind} needs finite numbers, got {v!r}")

    @classmethod
    def migrate(cls, vel_m_s) -> "SteerCommand":
        v = tuple(float(x) for x in vel_m_s)
        return cls("migrate", v) if any(v) else cls()

    @classmethod
    def goto(cls, goal_m) -> "SteerCommand":
        return cls("goto", tuple(float(x) for x in goal_m))


@dataclass(frozen=True)
class FrameState:
    """The commanded frame: displacement ``disp_m`` X (m,) from the epoch, velocity ``vel_m_s`` V."""

    disp_m: np.ndarray
    vel_m_s: np.ndarray

    @classmethod
    def rest(cls, m: int) -> "FrameState":
        return cls(np.zeros(m), np.zeros(m))


def _norm(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.add.reduce(x * x, axis=-1))


def desired_velocity(frame: FrameState, cmd: SteerCommand, center0_m: np.ndarray | None,
                     nav: NavParams, dt_s: float) -> np.ndarray:
    """The velocity the frame ramps towards, (..., m): 0, the migration velocity, or the goto's
    ``min(cruise, sqrt(2 a d), d / dt)`` towards the goal (``d`` from ``center0 + X``; the
    square root in its discrete form, so that the ramped frame stops without overshoot).

    ``frame`` and ``center0_m`` may hold (..., m) rows (an ensemble of flocks)."""
    x = np.asarray(frame.disp_m, dtype=np.float64)
    m = x.shape[-1]
    if cmd.kind == "migrate":
        return np.broadcast_to(np.asarray(cmd.vector, dtype=np.float64).reshape(m), x.shape).copy()
    if cmd.kind == "goto" and center0_m is not None:
        e = np.asarray(cmd.vector, dtype=np.float64).reshape(m) - (np.asarray(center0_m) + x)
        e = np.where(np.isfinite(e), e, 0.0)
        d = _norm(e)
        # the largest speed from which braking at ``a`` in steps of dt stops within d:
        # v dt / 2 + v^2 / (2 a) <= d (the discrete form of sqrt(2 a d): no overshoot)
        h = 0.5 * nav.accel_m_s2 * dt_s
        brake = np.sqrt(h * h + 2.0 * nav.accel_m_s2 * d) - h
        speed = np.minimum(np.minimum(nav.cruise_speed_m_s, brake), d / dt_s)
        return e * np.divide(speed, d, out=np.zeros_like(d), where=d > 1e-9)[..., None]
    return np.zeros_like(x)


def frame_step(frame: FrameState, cmd: SteerCommand, center0_m: np.ndarray | None, nav: NavParams,
               dt_s: float) -> FrameState:
    """One step ``dt_s`` of the frame: ``V`` moves towards the desired velocity by at most
    ``accel dt``, then ``X <- X + V dt`` (the model's semi-implicit order). Pure; the same
    numbers on every agent that steps the same command from the same state. Rows (..., m)."""
    vd = desired_velocity(frame, cmd, center0_m, nav, dt_s)
    dv = vd - frame.vel_m_s
    n = _norm(dv)
    lim = nav.accel_m_s2 * dt_s
    dv = dv * np.minimum(1.0, np.divide(lim, n, out=np.ones_like(n), where=n > lim))[..., None]
    v = frame.vel_m_s + dv
    return FrameState(frame.disp_m + v * dt_s, v)


def anchor_centroid(pos0_m: np.ndarray) -> np.ndarray:
    """``mean_j p_j(0)`` over the finite rows of (N, m): what a goto brings to the goal."""
    p = np.asarray(pos0_m, dtype=np.float64)
    ok = np.isfinite(p).all(axis=1)
    return p[ok].mean(axis=0) if ok.any() else np.full(p.shape[1], np.nan)


def estimate_disp(nbr_ref_pos_m: np.ndarray, nbr_pos0_m: np.ndarray) -> np.ndarray | None:
    """A joiner's (or restarted agent's) estimate of the frame displacement X from the others:
    ``mean_j (p_ref_j - p_j(0))`` over the rows where both are finite; None without any.

    The others' references sit at ``p_j(0) + X + D_j`` (``D_j``: their offset from the anchor),
    so the estimate is off by the mean of ``D_j`` (docs/model.md: the centroid offset)."""
    d = np.asarray(nbr_ref_pos_m, dtype=np.float64) - np.asarray(nbr_pos0_m, dtype=np.float64)
    ok = np.isfinite(d).all(axis=1) if d.ndim == 2 and d.size else np.zeros(0, dtype=bool)
    if not ok.any():
        return None
    return d[ok].mean(axis=0)
