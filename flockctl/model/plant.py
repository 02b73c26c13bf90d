"""Vehicle models between a flocking law and the positions: what a real autopilot does with a
velocity setpoint, and what its position estimate looks like. Pure numpy.

Velocity tracking (``PlantParams.kind``):

- ``lag`` -- first-order tracking, ``dv/dt = (v_cmd - v) / tau`` (``lag_s`` = tau). ``lag_s = 0`` is
  the paper's ideal agent: the velocity *is* the command. Discretised exactly for a command held
  over the step (zero-order hold): ``v <- v_cmd + (v - v_cmd) exp(-dt / tau)``.
- ``px4`` -- a PX4-like horizontal velocity loop: a PI controller on the velocity error whose output
  (the acceleration demand) is limited to ``accel_limit_m_s2`` (with anti-windup: the integrator is
  frozen while the demand saturates), acting against linear drag::

      a = clip(K_p (v_cmd - v) + K_i z, a_max),   z' = v_cmd - v (unless saturated),
      v' = a - c_drag v

  The defaults (K_p 1.42 1/s, K_i 0.284 1/s^2, c_drag 0.73 1/s) are a least-squares fit to the
  step responses measured on PX4 v1.16 SIH (docs/px4_conformance.md): 0 -> 2 m/s reaches 1.31 m/s at
  1.1 s (measured 63 % = 1.26), 1.58 at 3 s (1.57), 1.69 at 5 s (1.65), 1.85 at 10 s (1.81); the
  2 -> 0 step gives 0.78 m/s at 0.9 s (< 0.74), 0.50 at 2 s (0.46), 0.24 at 6.7 s (0.2), 0.15 at
  10 s (0.13): a fast first response, then the integrator slowly winning against drag.

Position measurement (``NoiseParams``): white Gaussian noise of ``white_m`` per axis at each
measurement, plus an optional GNSS-like slowly wandering bias: a first-order Gauss-Markov process
per vehicle and axis with stationary standard deviation ``walk_m`` and correlation time
``walk_tau_s``. Randomness comes in as an ``np.random.Generator``.

Arrays are ``(N, m)`` in a common frame; speeds m/s, positions m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flockctl.errors import ParameterError

PLANT_KINDS: tuple[str, ...] = ("lag", "px4")


def _check_number(obj: object, name: str, *, positive: bool = False, allow_zero: bool = True) -> None:
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(name, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ParameterError(name, f"must be finite, got {value!r}")
    if value < 0 or (value == 0 and not allow_zero) or (positive and value <= 0):
        raise ParameterError(name, f"must be {'> 0' if positive or not allow_zero else '>= 0'}, got {value!r}")


@dataclass(frozen=True)
class PlantParams:
    """How the vehicle tracks a velocity setpoint. The default is the paper's ideal agent."""

    kind: str = "lag"
    #: first-order time constant tau (s) of ``lag``; 0 = ideal (velocity = command)
    lag_s: float = 0.0
    #: ``px4``: PI gains on the velocity error, drag, acceleration limit
    vel_p_1_s: float = 1.42
    vel_i_1_s2: float = 0.284
    drag_1_s: float = 0.73
    accel_limit_m_s2: float = 3.0

    def __post_init__(self) -> None:
        if self.kind not in PLANT_KINDS:
            raise ParameterError("kind", f"must be one of {', '.join(PLANT_KINDS)}, got {self.kind!r}")
        for name in ("lag_s", "vel_p_1_s", "vel_i_1_s2", "drag_1_s"):
            _check_number(self, name)
        _check_number(self, "accel_limit_m_s2", positive=True)
        if self.kind == "px4" and self.vel_p_1_s <= 0:
            raise ParameterError("vel_p_1_s", "must be > 0 for the px4 plant")

    @property
    def ideal(self) -> bool:
        return self.kind == "lag" and self.lag_s == 0.0


@dataclass(frozen=True)
class NoiseParams:
    """Position measurement noise (m). All zero: exact measurements."""

    white_m: float = 0.0
    walk_m: float = 0.0
    walk_tau_s: float = 30.0

    def __post_init__(self) -> None:
        _check_number(self, "white_m")
        _check_number(self, "walk_m")
        _check_number(self, "walk_tau_s", positive=True)

    @property
    def zero(self) -> bool:
        return self.white_m == 0.0 and self.walk_m == 0.0


@dataclass
class PlantState:
    """Vehicle state of every agent: actual position and velocity, PI integrator, GNSS bias."""

    pos_m: np.ndarray
    vel_m_s: np.ndarray
    integ_m_s: np.ndarray
    bias_m: np.ndarray

    @classmethod
    def start(cls, pos_m: np.ndarray, vel_m_s: np.ndarray, params: PlantParams,
              noise: NoiseParams, rng: np.random.Generator | None = None) -> "PlantState":
        """Initial state; the PI integrator starts in equilibrium with the initial velocity."""
        pos = np.array(pos_m, dtype=np.float64)
        vel = np.array(vel_m_s, dtype=np.float64)
        integ = np.zeros_like(vel)
        if params.kind == "px4" and params.vel_i_1_s2 > 0:
            integ = vel * (params.drag_1_s / params.vel_i_1_s2)
        bias = np.zeros_like(pos)
        if noise.walk_m > 0:
            if rng is None:
                raise ValueError("a random-walk noise needs an rng")
            bias = rng.normal(0.0, noise.walk_m, size=pos.shape)
        return cls(pos, vel, integ, bias)


def plant_step(state: PlantState, cmd_m_s: np.ndarray, dt_s: float, params: PlantParams) -> PlantState:
    """Advance every vehicle by ``dt_s`` with the velocity command held. Returns a new state.

    A non-finite command row is treated as a zero-velocity command (the autopilot holds).
    Position is advanced with the new velocity (the same semi-implicit order as the paper's update,
    so that the ideal plant reproduces ``integrate`` exactly).
    """
    cmd = np.where(np.isfinite(cmd_m_s), cmd_m_s, 0.0)
    if params.kind == "lag":
        if params.lag_s == 0.0:
            vel = cmd.copy()
        else:
            decay = math.exp(-dt_s / params.lag_s)
            vel = cmd + (state.vel_m_s - cmd) * decay
        integ = state.integ_m_s
    else:
        err = cmd - state.vel_m_s
        demand = params.vel_p_1_s * err + params.vel_i_1_s2 * state.integ_m_s
        norm = np.sqrt(np.einsum("ij,ij->i", demand, demand))
        sat = norm > params.accel_limit_m_s2
        scale = np.where(sat, params.accel_limit_m_s2 / np.maximum(norm, 1e-300), 1.0)
        accel = demand * scale[:, None]
        integ = state.integ_m_s + np.where(sat[:, None], 0.0, err * dt_s)
        vel = state.vel_m_s + (accel - params.drag_1_s * state.vel_m_s) * dt_s
    return PlantState(state.pos_m + vel * dt_s, vel, integ, state.bias_m)


def advance_bias(bias_m: np.ndarray, dt_s: float, noise: NoiseParams,
                 rng: np.random.Generator) -> np.ndarray:
    """The Gauss-Markov bias after ``dt_s`` (exact discretisation; stationary std ``walk_m``)."""
    if noise.walk_m == 0.0:
        return bias_m
    phi = math.exp(-dt_s / noise.walk_tau_s)
    return bias_m * phi + rng.normal(0.0, noise.walk_m * math.sqrt(1.0 - phi * phi), size=bias_m.shape)


def measure(pos_m: np.ndarray, bias_m: np.ndarray, noise: NoiseParams,
            rng: np.random.Generator) -> np.ndarray:
    """Measured positions: actual + bias + white noise."""
    if noise.zero:
        return pos_m.copy()
    out = pos_m + bias_m
    if noise.white_m > 0:
        out = out + rng.normal(0.0, noise.white_m, size=pos_m.shape)
    return out


def step_response(params: PlantParams, v0_m_s: float, v1_m_s: float, duration_s: float,
                  dt_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Speed along x after a setpoint step ``v0 -> v1`` (started in equilibrium at v0).

    Returns ``(t (T,), v (T,))``; used to check the plant against PX4's measured response.
    """
    state = PlantState.start(np.zeros((1, 2)), np.array([[v0_m_s, 0.0]]), params, NoiseParams())
    cmd = np.array([[v1_m_s, 0.0]])
    steps = int(round(duration_s / dt_s))
    t = np.arange(steps + 1) * dt_s
    v = np.empty(steps + 1)
    v[0] = v0_m_s
    for k in range(1, steps + 1):
        state = plant_step(state, cmd, dt_s, params)
        v[k] = state.vel_m_s[0, 0]
    return t, v
