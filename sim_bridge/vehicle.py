"""Vectorised multicopter dynamics for every simulated vehicle (pure numpy, no I/O).

Frames and units: positions are world NED metres about the shared home datum
(``pos_ned_m[:, 2]`` is negative above the ground, the ground is the plane ``z = 0``),
velocities NED m/s, accelerations NED m/s^2, yaw radians (0 = north, clockwise positive).
All arrays have a leading vehicle axis ``N``.

Model (PX4-like, fitted to a real PX4 v1.16 SIH quadrotor, see docs/sim_bridge.md):

* a position P loop (``MPC_XY_P``/``MPC_Z_P``) turns a position setpoint into a velocity
  setpoint (plus feed-forward), clamped to the speed limits;
* a velocity PI loop (effective gains fitted to PX4's measured step response) gives an
  acceleration command, clamped to the acceleration limit, followed by a first-order lag
  (attitude/thrust response);
* linear aerodynamic drag works against the integrator, which is what produces PX4's slow
  creep to the setpoint and the slow tail when stopping;
* a vertical disturbance proportional to the horizontal acceleration (tilt/thrust coupling)
  moves the altitude 0.3-1.3 m when a horizontal acceleration starts;
* gravity acts when the motors are off (disarmed, killed, failed motor); the ground stops
  the fall and friction stops sliding;
* the controllers act on the *estimate*: ``sense_pos_m`` / ``sense_vel_m_s`` (the estimator's
  error, :func:`estimator_step`) are added to the true state before the loops, so a vehicle
  holds its estimated position and tracks its estimated velocity, as PX4 does.

``step`` is a pure function (returns a new state); ``Dynamics`` is a thin stateful wrapper
used by the bridge. A test pins the two together.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

try:  # the ufunc np.clip calls for float arrays, without its Python wrappers (hot loop)
    from numpy._core.umath import clip as _clip
except ImportError:  # numpy < 2
    from numpy.core.umath import clip as _clip

GRAVITY_M_S2 = 9.80665

__all__ = [
    "GRAVITY_M_S2",
    "Dynamics",
    "DynamicsParams",
    "Setpoints",
    "VehicleState",
    "empty_setpoints",
    "estimator_step",
    "gps_noise_step",
    "initial_state",
    "prepare",
    "step",
    "velocity_bias_step",
    "wrap_pi",
]


def wrap_pi(angle_rad: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (angle_rad + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class DynamicsParams:
    """Per-vehicle dynamics parameters; every field is a scalar or an (N,) array.

    The defaults reproduce PX4's measured velocity step response (see module docstring).
    ``ideal`` makes a vehicle track its velocity setpoint instantly; lower ``vel_p_acc`` /
    ``vel_i_acc`` and a longer ``accel_tau_s`` make it laggier.
    """

    vel_p_acc: float | np.ndarray = 1.52  # horizontal velocity P gain, (m/s^2)/(m/s)
    vel_i_acc: float | np.ndarray = 0.325  # horizontal velocity I gain, (m/s^2)/m
    drag_1_s: float | np.ndarray = 0.734  # linear drag, (m/s^2)/(m/s)
    accel_tau_s: float | np.ndarray = 0.01  # attitude/thrust lag
    z_vel_p_acc: float | np.ndarray = 4.0  # MPC_Z_VEL_P_ACC
    z_vel_i_acc: float | np.ndarray = 2.0  # MPC_Z_VEL_I_ACC
    xy_pos_p: float | np.ndarray = 0.95  # MPC_XY_P, (m/s)/m
    z_pos_p: float | np.ndarray = 1.0  # MPC_Z_P
    max_speed_xy_m_s: float | np.ndarray = 12.0  # MPC_XY_VEL_MAX
    max_speed_up_m_s: float | np.ndarray = 3.0  # MPC_Z_VEL_MAX_UP
    max_speed_down_m_s: float | np.ndarray = 1.5  # MPC_Z_VEL_MAX_DN
    accel_limit_xy_m_s2: float | np.ndarray = 5.0  # MPC_ACC_HOR_MAX
    accel_limit_z_m_s2: float | np.ndarray = 4.0  # MPC_ACC_UP_MAX-like
    tilt_coupling: float | np.ndarray = (
        1.0  # vertical accel (down) per horizontal accel; effective, fitted
    )
    yaw_p: float | np.ndarray = 2.8  # MC_YAW_P-like, (rad/s)/rad
    max_yaw_rate_rad_s: float | np.ndarray = 1.0471975511965976  # 60 deg/s
    ideal: bool | np.ndarray = False
    battery_drain_armed_1_s: float | np.ndarray = 1.0 / 1200.0  # 20 min endurance
    battery_drain_idle_1_s: float | np.ndarray = 1.0 / 36000.0


@dataclass(frozen=True)
class VehicleState:
    """True state of N vehicles. Shapes: (N,3) vectors, (N,) scalars."""

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    acc_ned_m_s2: np.ndarray  # actual (lagged) acceleration produced by thrust, gravity excluded
    vel_int_m_s2: np.ndarray  # velocity-loop integrator (acceleration units)
    yaw_rad: np.ndarray
    yaw_rate_rad_s: np.ndarray
    battery_frac: np.ndarray
    on_ground: np.ndarray  # bool

    def replace(self, **changes: np.ndarray) -> VehicleState:
        return dataclasses.replace(self, **changes)


@dataclass
class Setpoints:
    """What the flight controller asks of each vehicle (mutable, written by the commanders).

    NaN in ``pos_sp_ned_m`` means "that axis is not position-controlled"; NaN in
    ``vel_sp_ned_m_s`` means zero velocity feed-forward. ``thrust_on`` is False when the
    motors are off (disarmed, killed, failed). ``yaw_sp_rad`` NaN: use ``yaw_rate_sp_rad_s``
    (NaN = hold heading).
    """

    pos_sp_ned_m: np.ndarray
    vel_sp_ned_m_s: np.ndarray
    yaw_sp_rad: np.ndarray
    yaw_rate_sp_rad_s: np.ndarray
    thrust_on: np.ndarray
    armed: np.ndarray
    max_speed_xy_m_s: np.ndarray  # per-vehicle cruise limit (DO_CHANGE_SPEED / auto modes)


def initial_state(spawn_ned_m: np.ndarray, yaw_rad: np.ndarray | None = None) -> VehicleState:
    """Vehicles at rest on the ground at ``spawn_ned_m`` (N,3); z is forced to 0."""
    pos = np.array(spawn_ned_m, dtype=float).reshape(-1, 3).copy()
    n = pos.shape[0]
    pos[:, 2] = 0.0
    zeros = np.zeros((n, 3))
    return VehicleState(
        pos_ned_m=pos,
        vel_ned_m_s=zeros.copy(),
        acc_ned_m_s2=zeros.copy(),
        vel_int_m_s2=zeros.copy(),
        yaw_rad=np.zeros(n) if yaw_rad is None else np.asarray(yaw_rad, float).copy(),
        yaw_rate_rad_s=np.zeros(n),
        battery_frac=np.ones(n),
        on_ground=np.ones(n, dtype=bool),
    )


def empty_setpoints(n: int) -> Setpoints:
    nan3 = np.full((n, 3), np.nan)
    return Setpoints(
        pos_sp_ned_m=nan3.copy(),
        vel_sp_ned_m_s=nan3.copy(),
        yaw_sp_rad=np.full(n, np.nan),
        yaw_rate_sp_rad_s=np.full(n, np.nan),
        thrust_on=np.zeros(n, dtype=bool),
        armed=np.zeros(n, dtype=bool),
        max_speed_xy_m_s=np.full(n, np.inf),
    )


def _clamp_norm_xy(v: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """Scale the horizontal part of (N,3) ``v`` down to norm <= ``limit`` (N,); in place."""
    norm = np.hypot(v[:, 0], v[:, 1])
    over = norm > limit
    if over.any():
        scale = np.where(over, limit / np.maximum(norm, 1e-12), 1.0)
        v[:, 0] *= scale
        v[:, 1] *= scale
    return v


def _finite_or(x: np.ndarray, fill: float = 0.0) -> np.ndarray:
    return np.where(np.isfinite(x), x, fill)


@dataclass(frozen=True)
class _Cols:
    """DynamicsParams broadcast to arrays once (the hot loop must not re-broadcast)."""

    kpv: np.ndarray  # (N,3) velocity P gains
    kiv: np.ndarray  # (N,3) velocity I gains
    pos_p: np.ndarray  # (N,3) position P gains
    drag: np.ndarray
    tau: np.ndarray
    tau_floor: np.ndarray  # max(tau, 1e-6), the lag's divisor
    vmax_xy: np.ndarray
    vmax_up: np.ndarray
    vmax_dn: np.ndarray
    a_lim_xy: np.ndarray
    a_lim_z: np.ndarray
    tilt: np.ndarray
    yaw_p: np.ndarray
    max_yaw_rate: np.ndarray
    ideal: np.ndarray
    any_ideal: bool
    drain_armed: np.ndarray
    drain_idle: np.ndarray


def prepare(params: DynamicsParams, n: int) -> _Cols:
    """Broadcast ``params`` to per-vehicle arrays for :func:`step`."""

    def col(x: float | np.ndarray) -> np.ndarray:
        return np.array(np.broadcast_to(np.asarray(x, dtype=float), (n,)))

    kp, ki = col(params.vel_p_acc), col(params.vel_i_acc)
    tau = col(params.accel_tau_s)
    ideal = np.array(np.broadcast_to(np.asarray(params.ideal, dtype=bool), (n,)))
    return _Cols(
        kpv=np.stack([kp, kp, col(params.z_vel_p_acc)], 1),
        kiv=np.stack([ki, ki, col(params.z_vel_i_acc)], 1),
        pos_p=np.stack([col(params.xy_pos_p), col(params.xy_pos_p), col(params.z_pos_p)], 1),
        drag=col(params.drag_1_s),
        tau=tau,
        tau_floor=np.maximum(tau, 1e-6),
        vmax_xy=col(params.max_speed_xy_m_s),
        vmax_up=col(params.max_speed_up_m_s),
        vmax_dn=col(params.max_speed_down_m_s),
        a_lim_xy=col(params.accel_limit_xy_m_s2),
        a_lim_z=col(params.accel_limit_z_m_s2),
        tilt=col(params.tilt_coupling),
        yaw_p=col(params.yaw_p),
        max_yaw_rate=col(params.max_yaw_rate_rad_s),
        ideal=ideal,
        any_ideal=bool(ideal.any()),
        drain_armed=col(params.battery_drain_armed_1_s),
        drain_idle=col(params.battery_drain_idle_1_s),
    )


def step(
    state: VehicleState,
    sp: Setpoints,
    params: DynamicsParams | _Cols,
    dt_s: float,
    sense_pos_m: np.ndarray | None = None,
    sense_vel_m_s: np.ndarray | None = None,
) -> VehicleState:
    """Advance every vehicle by ``dt_s`` seconds. Pure: returns a new state.

    ``params`` may be a :class:`DynamicsParams` or its :func:`prepare`-d form (faster).
    Non-finite setpoints never reach the dynamics (treated as "not set"). ``sense_pos_m`` /
    ``sense_vel_m_s`` (N,3): the estimator's errors (estimate - truth) the loops see; None = 0.
    """
    n = state.pos_ned_m.shape[0]
    c = params if isinstance(params, _Cols) else prepare(params, n)
    pos, vel = state.pos_ned_m, state.vel_ned_m_s
    thrust = sp.thrust_on
    # The operations are numpy's element-wise ones on every vehicle; where a branch of an
    # np.where cannot be taken by any vehicle it is not computed, np.clip is its ufunc and a
    # masked assignment is np.copyto (the same values; tests/sim_bridge/test_hot_paths.py).

    # --- position loop -> velocity setpoint (clamped to the speed limits)
    ff = _finite_or(sp.vel_sp_ned_m_s)
    pos_err = sp.pos_sp_ned_m - pos
    if sense_pos_m is not None:  # the loop sees the estimate: truth + error
        pos_err -= sense_pos_m
    fin = np.isfinite(pos_err)
    if fin.any():
        vel_sp = np.where(fin, c.pos_p * np.where(fin, pos_err, 0.0) + ff, ff)
    else:  # no axis of any vehicle position-controlled (velocity setpoints)
        vel_sp = ff
    _clamp_norm_xy(vel_sp, np.minimum(c.vmax_xy, sp.max_speed_xy_m_s))
    _clip(vel_sp[:, 2], -c.vmax_up, c.vmax_dn, out=vel_sp[:, 2])

    # --- velocity PI loop -> acceleration command (clamped), anti-windup on the integrator
    err = vel_sp - vel
    if sense_vel_m_s is not None:
        err -= sense_vel_m_s
    vel_int = state.vel_int_m_s2 + c.kiv * err * dt_s
    _clamp_norm_xy(vel_int, c.a_lim_xy)
    _clip(vel_int[:, 2], -c.a_lim_z, GRAVITY_M_S2, out=vel_int[:, 2])
    a_cmd = c.kpv * err + vel_int
    _clamp_norm_xy(a_cmd, c.a_lim_xy)
    _clip(a_cmd[:, 2], -c.a_lim_z, GRAVITY_M_S2, out=a_cmd[:, 2])

    # --- thrust/attitude lag; motors off -> no thrust acceleration
    k = np.minimum(dt_s / c.tau_floor, 1.0)[:, None]
    acc = state.acc_ned_m_s2 + (a_cmd - state.acc_ned_m_s2) * k
    np.copyto(acc, 0.0, where=~thrust[:, None])

    # --- forces: drag, tilt coupling (horizontal acceleration costs lift), gravity when off
    total = acc.copy()
    total[:, 0] -= c.drag * vel[:, 0]
    total[:, 1] -= c.drag * vel[:, 1]
    total[:, 2] += np.where(
        thrust, c.tilt * np.hypot(acc[:, 0], acc[:, 1]), GRAVITY_M_S2 - 0.3 * vel[:, 2]
    )
    new_vel = vel + total * dt_s
    if c.any_ideal:
        ideal = c.ideal & thrust
        if ideal.any():
            new_vel[ideal] = vel_sp[ideal]
    new_pos = pos + 0.5 * (vel + new_vel) * dt_s

    # --- ground contact and friction
    below = new_pos[:, 2] >= 0.0
    np.minimum(new_pos[:, 2], 0.0, out=new_pos[:, 2])
    landed = below & (new_vel[:, 2] >= 0.0)
    np.copyto(new_vel[:, 2], 0.0, where=landed)
    grounded = landed & ~(thrust & (vel_sp[:, 2] < -0.05))
    np.copyto(new_vel[:, :2], 0.0, where=grounded[:, None])
    np.copyto(vel_int, 0.0, where=(grounded | ~thrust)[:, None])
    np.copyto(acc, 0.0, where=grounded[:, None])

    # --- yaw
    yaw_sp = sp.yaw_sp_rad
    has_yaw = np.isfinite(yaw_sp)
    if has_yaw.any():
        rate_cmd = np.where(
            has_yaw,
            c.yaw_p * wrap_pi(np.where(has_yaw, yaw_sp, 0.0) - state.yaw_rad),
            _finite_or(sp.yaw_rate_sp_rad_s),
        )
    else:  # no vehicle holds a yaw setpoint
        rate_cmd = _finite_or(sp.yaw_rate_sp_rad_s)
    yaw_rate = np.where(
        thrust & ~grounded, _clip(rate_cmd, -c.max_yaw_rate, c.max_yaw_rate), 0.0
    )
    yaw = wrap_pi(state.yaw_rad + yaw_rate * dt_s)

    drain = np.where(sp.armed, c.drain_armed, c.drain_idle)
    battery = np.maximum(state.battery_frac - drain * dt_s, 0.0)

    return VehicleState(
        pos_ned_m=new_pos,
        vel_ned_m_s=new_vel,
        acc_ned_m_s2=acc,
        vel_int_m_s2=vel_int,
        yaw_rad=yaw,
        yaw_rate_rad_s=yaw_rate,
        battery_frac=battery,
        on_ground=grounded,
    )


def gps_noise_step(
    noise_m: np.ndarray,
    sigma_m: np.ndarray,
    corr_time_s: float,
    dt_s: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """First-order Gauss-Markov GPS position error, (N,3) metres; stationary std = sigma_m (N,)."""
    a = np.exp(-dt_s / corr_time_s)
    drive = np.sqrt(1.0 - a * a) * np.asarray(sigma_m, float).reshape(-1, 1)
    return a * noise_m + drive * rng.standard_normal(noise_m.shape)


@dataclass(frozen=True)
class EstimatorParams:
    """PX4-like estimator error (EKF2 on a 3D GNSS fix), fitted to PX4 v1.16 SIH in flight.

    Horizontal: the velocity error is a Gauss-Markov process (``vel_sigma_m_s``,
    ``vel_corr_s``); the position error integrates it and GNSS fusion pulls it back with time
    constant ``pos_pull_s`` (so position and velocity errors are consistent, as in an EKF).
    Vertical: a slow Gauss-Markov altitude error (baro/GNSS, ``alt_sigma_m``, ``alt_corr_s``)
    about ``alt_bias_m`` (estimate - truth, NED down: positive = the estimate reads low, so the
    vehicle flies higher than it believes).
    Slow horizontal velocity bias (:func:`velocity_bias_step`): a second Gauss-Markov velocity
    error (``vel_bias_sigma_m_s``, ``vel_bias_corr_s``) that GNSS position fusion keeps out of
    the position estimate (PX4 v1.16 SIH: the velocity estimate off truth by up to 0.3 m/s with
    a 16-20 s wander while the position estimate stays within 0.10-0.17 m): the velocity loop
    tracks it, the vehicle drifts, and whoever holds its position (the agent, the position loop)
    pulls it back: the slow wander of each PX4 vehicle. Off by default (tests of PX4's rules on
    ground truth over a few seconds must not carry one draw of it); ``flockctl swarm`` turns it
    on at the fitted 0.25 m/s (``--estimator vel_bias_sigma_m_s=0.25``).
    """

    vel_sigma_m_s: float = 0.08
    vel_corr_s: float = 1.5
    pos_pull_s: float = 2.0
    vel_bias_sigma_m_s: float = 0.0  # 0.25 fits PX4 (flockctl swarm sets it; docs/sim_bridge.md)
    vel_bias_corr_s: float = 18.0
    alt_sigma_m: float = 0.25
    alt_corr_s: float = 15.0
    alt_bias_m: float = 0.4


def estimator_step(
    pos_err_m: np.ndarray,
    vel_err_m_s: np.ndarray,
    p: EstimatorParams,
    dt_s: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Advance the estimator errors (N,3) NED by ``dt_s``; returns new (pos_err, vel_err)."""
    n = pos_err_m.shape[0]
    av = math.exp(-dt_s / p.vel_corr_s)
    xi = rng.standard_normal((n, 3))
    vel = vel_err_m_s.copy()
    vel[:, :2] = av * vel[:, :2] + math.sqrt(1.0 - av * av) * p.vel_sigma_m_s * xi[:, :2]
    pos = pos_err_m.copy()
    pos[:, :2] += (vel[:, :2] - pos[:, :2] / p.pos_pull_s) * dt_s
    az = math.exp(-dt_s / p.alt_corr_s)
    dz = pos[:, 2] - p.alt_bias_m
    pos[:, 2] = p.alt_bias_m + az * dz + math.sqrt(1.0 - az * az) * p.alt_sigma_m * xi[:, 2]
    return pos, vel


def velocity_bias_step(
    bias_m_s: np.ndarray, p: EstimatorParams, dt_s: float, rng: np.random.Generator
) -> np.ndarray:
    """Advance the slow horizontal velocity bias (N,3) NED by ``dt_s`` (z stays 0)."""
    a = math.exp(-dt_s / p.vel_bias_corr_s)
    out = bias_m_s.copy()
    xi = rng.standard_normal((bias_m_s.shape[0], 2))
    out[:, :2] = a * out[:, :2] + math.sqrt(1.0 - a * a) * p.vel_bias_sigma_m_s * xi
    return out


def attitude_from_accel(
    acc_ned_m_s2: np.ndarray, yaw_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch (rad) a multicopter needs to produce a horizontal acceleration."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    a_fwd = c * acc_ned_m_s2[:, 0] + s * acc_ned_m_s2[:, 1]
    a_right = -s * acc_ned_m_s2[:, 0] + c * acc_ned_m_s2[:, 1]
    pitch = np.arctan2(-a_fwd, GRAVITY_M_S2)
    roll = np.arctan2(a_right, GRAVITY_M_S2)
    return roll, pitch


class Dynamics:
    """Thin stateful wrapper over :func:`step` (the bridge owns one for all vehicles)."""

    def __init__(self, state: VehicleState, params: DynamicsParams) -> None:
        self.state = state
        self.params = params
        self.setpoints = empty_setpoints(state.pos_ned_m.shape[0])
        self._cols = prepare(params, state.pos_ned_m.shape[0])
        self.sense_pos_m: np.ndarray | None = None  # estimator error the loops see (N,3) or None
        self.sense_vel_m_s: np.ndarray | None = None

    @property
    def n(self) -> int:
        return self.state.pos_ned_m.shape[0]

    def step(self, dt_s: float) -> None:
        self.state = step(self.state, self.setpoints, self._cols, dt_s, self.sense_pos_m,
                          self.sense_vel_m_s)
