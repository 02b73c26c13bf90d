"""The safety layer between the flocking law and the autopilot. Pure: arrays in, a verdict out.

Order of the checks (each sees the output of the previous):

1. Non-finite command or own position -> HOLD (never a NaN setpoint).
2. Own fix stale -> BRAKE (zero velocity); stale for longer than ``fix_lost_hold_s`` -> HOLD.
3. Hard geofence (outside the circle or the altitude band) -> the configured action.
4. Separation guard on measured positions: inside ``guard_distance_m`` of a neighbour the
   command's approaching component is removed and a repulsion added; inside
   ``breach_distance_m`` the law's command is dropped and only the repulsion remains.
   Obstacles (orphans: vehicles out of the flock at their last known position, ``orphans.py``)
   get the same treatment with their own keep-out radius ``r`` in place of the guard distance
   (breach at ``r - (guard_distance_m - breach_distance_m)``).
5. Soft geofence: within ``geofence_margin_m`` of the edge the outward component is braked,
   linearly to zero at the edge.
6. Speed bounds (horizontal, vertical), then an acceleration bound on the setpoint change.

Frames: ENU metres about the datum, velocities ENU m/s; the altitude is ENU z.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from flockctl.agent.config import SafetyParams


class Action(enum.Enum):
    CONTINUE = "continue"  # send the (possibly modified) setpoint
    BRAKE = "brake"  # send zero velocity, stay in OFFBOARD (a short telemetry gap)
    HOLD = "hold"
    LAND = "land"
    RTL = "rtl"


@dataclass(frozen=True)
class Verdict:
    action: Action
    vel_enu_m_s: np.ndarray  # (3,), finite, bounded; zeros unless CONTINUE
    reasons: tuple[str, ...] = ()
    guard_active: bool = False
    breach: bool = False
    nearest_m: float = math.inf


def _zero() -> np.ndarray:
    return np.zeros(3)


def check(
    cmd_enu_m_s: np.ndarray,
    own_pos_enu_m: np.ndarray,
    prev_cmd_enu_m_s: np.ndarray,
    nbr_pos_enu_m: np.ndarray,
    dt_s: float,
    params: SafetyParams,
    *,
    fix_age_s: float = 0.0,
    fix_timeout_s: float = 1.0,
    fix_lost_hold_s: float = 3.0,
    check_altitude: bool = True,
    obstacle_pos_enu_m: np.ndarray | None = None,
    obstacle_radius_m: np.ndarray | None = None,
) -> Verdict:
    """Bound and guard one velocity command (3,) given own position (3,), neighbours (K, 2|3)
    and obstacles (O, 2|3) with their keep-out radii (O,) m."""
    return _check(cmd_enu_m_s, own_pos_enu_m, prev_cmd_enu_m_s, nbr_pos_enu_m, dt_s, params,
                  fix_age_s, fix_timeout_s, fix_lost_hold_s, check_altitude,
                  obstacle_pos_enu_m, obstacle_radius_m)


def _bound(x: float, y: float, z: float, params: SafetyParams) -> tuple[float, float, float]:
    """Horizontal speed and vertical speed bounds (direction kept)."""
    h = math.hypot(x, y)
    if h > params.max_speed_m_s:
        f = params.max_speed_m_s / h
        x, y = x * f, y * f
    return x, y, min(max(z, -params.max_vertical_speed_m_s), params.max_vertical_speed_m_s)


def _xy_rows(pos) -> list:
    """Rows (R, 2|3) as a list of [x, y, ...] floats; [] for none."""
    a = np.asarray(pos, dtype=np.float64)
    return a.reshape(a.shape[0], -1).tolist() if a.size else []


def _guard_rows(nbr_pos_enu_m, obstacle_pos_enu_m, obstacle_radius_m,
                params: SafetyParams) -> list[tuple[float, float, float, float, bool]]:
    """Finite positions to keep away from: (x, y, guard distance, breach distance, is an
    obstacle) per row, neighbours first."""
    g, b = params.guard_distance_m, params.breach_distance_m
    out = [(p[0], p[1], g, b, False) for p in _xy_rows(nbr_pos_enu_m)]
    if obstacle_pos_enu_m is not None and np.size(obstacle_pos_enu_m):
        obs = _xy_rows(obstacle_pos_enu_m)
        radii = np.asarray(obstacle_radius_m, dtype=np.float64).reshape(len(obs)).tolist()
        for p, r in zip(obs, radii):
            r = max(r, g) if math.isfinite(r) else g
            out.append((p[0], p[1], r, r - (g - b), True))
    return [row for row in out if math.isfinite(row[0]) and math.isfinite(row[1])]


def _vec3(v) -> list[float]:
    return np.asarray(v, dtype=np.float64).reshape(3).tolist()


def _finite3(v: list[float]) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


def _check(cmd_enu_m_s, own_pos_enu_m, prev_cmd_enu_m_s, nbr_pos_enu_m, dt_s, params,
           fix_age_s, fix_timeout_s, fix_lost_hold_s, check_altitude,
           obstacle_pos_enu_m=None, obstacle_radius_m=None) -> Verdict:
    # Plain floats: numpy on 3-vectors costs more than the arithmetic. The operations (and their
    # order) are those of the numpy version before (tests/agent/safety_reference.py), bit for bit.
    cmd, own, prev = _vec3(cmd_enu_m_s), _vec3(own_pos_enu_m), _vec3(prev_cmd_enu_m_s)
    if not _finite3(prev):
        prev = [0.0, 0.0, 0.0]
    if not _finite3(own):
        return Verdict(Action.HOLD, _zero(), ("own position not finite",))
    if not math.isfinite(fix_age_s) or fix_age_s > fix_lost_hold_s:
        return Verdict(Action.HOLD, _zero(), (f"own fix lost ({fix_age_s:.1f} s)",))
    if fix_age_s > fix_timeout_s:
        return Verdict(Action.BRAKE, _zero(), (f"own fix stale ({fix_age_s:.1f} s)",))
    if not _finite3(cmd) or max(abs(cmd[0]), abs(cmd[1]), abs(cmd[2])) > 1e3:
        return Verdict(Action.HOLD, _zero(), ("law command not finite or absurd",))
    if max(abs(own[0]), abs(own[1]), abs(own[2])) > 1e7:
        return Verdict(Action.HOLD, _zero(), ("own position absurd",))

    # 3. hard geofence
    ox, oy, oz = own
    r = math.hypot(ox, oy)
    if r > params.geofence_radius_m:
        return Verdict(Action(params.geofence_action), _zero(),
                       (f"outside geofence ({r:.0f} m > {params.geofence_radius_m:.0f} m)",))
    if check_altitude and oz > params.max_altitude_m:
        return Verdict(Action.HOLD, _zero(), (f"above max altitude ({oz:.1f} m)",))

    reasons: list[str] = []
    vx, vy, vz = cmd
    # 4. separation guard (horizontal distances; vehicles fly at one altitude), obstacles too
    guard = breach = False
    nearest = math.inf
    close = []  # (away x, away y, guard distance - distance, inside breach, is an obstacle)
    for px, py, g_d, b_d, obst in _guard_rows(nbr_pos_enu_m, obstacle_pos_enu_m,
                                               obstacle_radius_m, params):
        dx, dy = ox - px, oy - py  # from neighbour to me
        dist = math.sqrt(dx * dx + dy * dy)  # np.linalg.norm's own computation
        if not obst and dist < nearest:
            nearest = dist
        if dist < g_d:
            m = max(dist, 1e-6)
            close.append((dx / m, dy / m, g_d - dist, dist < b_d, obst))
    if close:
        guard = True
        if any(c[3] for c in close):
            breach = True
            vx = vy = 0.0
            if any(c[3] and not c[4] for c in close):
                reasons.append(f"separation breached ({nearest:.2f} m)")
            if any(c[3] and c[4] for c in close):
                reasons.append("orphan keep-out breached")
        else:
            for ux, uy, _, _, _ in close:  # remove the component toward each close row
                toward = -(vx * ux + vy * uy)
                if toward > 0:
                    vx, vy = vx + toward * ux, vy + toward * uy
        if any(c[4] for c in close):
            reasons.append("orphan")
        # numpy's sum over the rows (its summation order, for the same bits)
        sx, sy = np.array([(c[2] * c[0], c[2] * c[1]) for c in close]).sum(axis=0).tolist()
        vx, vy = vx + params.guard_gain_s * sx, vy + params.guard_gain_s * sy
    # 5. soft geofence
    inner = params.geofence_radius_m - params.geofence_margin_m
    if r > inner and r > 0:
        outx, outy = ox / r, oy / r
        radial = vx * outx + vy * outy
        if radial > 0:
            scale = max(0.0, (params.geofence_radius_m - r) / max(params.geofence_margin_m, 1e-9))
            k = (1.0 - scale) * radial
            vx, vy = vx - k * outx, vy - k * outy
            reasons.append("geofence braking")
    if check_altitude and oz < params.min_altitude_m and vz < 0:
        vz = 0.0
        reasons.append("at min altitude")
    # 6. bounds; the acceleration bound moves from the previous (bounded) setpoint
    vx, vy, vz = _bound(vx, vy, vz, params)
    bx, by, bz = _bound(prev[0], prev[1], prev[2], params)
    dx, dy, dz = vx - bx, vy - by, vz - bz
    step = params.max_accel_m_s2 * dt_s
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    if n > step and n > 0.0:
        f = step / n
        vx, vy, vz = _bound(bx + dx * f, by + dy * f, bz + dz * f, params)
    return Verdict(Action.CONTINUE, np.array((vx, vy, vz)), tuple(reasons), guard, breach, nearest)
