"""The safety layer between the flocking law and the autopilot. Pure: arrays in, a verdict out.

Order of the checks (each sees the output of the previous):

1. Non-finite command or own position -> HOLD (never a NaN setpoint).
2. Own fix stale -> BRAKE (zero velocity); stale for longer than ``fix_lost_hold_s`` -> HOLD.
3. Hard geofence (outside the circle or the altitude band) -> the configured action.
4. Separation guard on measured positions: inside ``guard_distance_m`` of a neighbour the
   command's approaching component is removed and a repulsion added; inside
   ``breach_distance_m`` the law's command is dropped and only the repulsion remains.
   Given the positions' ages (``nbr_age_s``), the distance these act on is a lower bound of
   the *true* distance now (``aged_distance_m``): the measured distance less how far the
   neighbour can have moved since (at most ``max_speed_m_s`` x age), or the distance to the
   position its own recent velocity takes it to less how far it can have deviated from that
   (``nbr_speed_error_m_s`` x age + ``nbr_accel_m_s2`` x age^2 / 2), whichever bound is larger;
   less our own motion since our own fix. docs/agent.md gives the argument.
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
    # the guard dropped the law's command (a breach, or squeezed between rows): the vehicle holds
    # the point it stopped at (``hold_enu_m`` of the next call) on its own fix
    stopped: bool = False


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
    nbr_age_s: np.ndarray | None = None,
    nbr_vel_enu_m_s: np.ndarray | None = None,
    hold_enu_m: np.ndarray | None = None,
    hold_gain_s: float = 0.0,
) -> Verdict:
    """Bound and guard one velocity command (3,) given own position (3,), neighbours (K, 2|3)
    and obstacles (O, 2|3) with their keep-out radii (O,) m.

    ``nbr_age_s`` (K,) s: how old each neighbour's position is (now - min(its stamp, its
    receipt)); NaN counts as ``params.max_position_age_s``. ``nbr_vel_enu_m_s`` (K, 2|3) m/s:
    each neighbour's velocity estimated from its own positions, NaN where unknown. Without
    ages the positions are taken as current (the guard as before).

    Where the guard drops the law's command (``Verdict.stopped``), the vehicle does not just
    command zero velocity: an autopilot holds a zero velocity on its *estimate* of velocity,
    and a biased estimate drifts the vehicle (PX4 does, by tenths of m/s) with nothing to
    bring it back. It holds ``hold_enu_m`` (the point where it stopped; the caller keeps it
    while the verdicts say stopped) at ``hold_gain_s x (hold - own)`` on its own fresh fix,
    never towards a close row: the component towards any is removed, and squeezed between
    rows it stops. Without ``hold_enu_m`` (or a zero gain) the stop is a zero velocity."""
    return _check(cmd_enu_m_s, own_pos_enu_m, prev_cmd_enu_m_s, nbr_pos_enu_m, dt_s, params,
                  fix_age_s, fix_timeout_s, fix_lost_hold_s, check_altitude,
                  obstacle_pos_enu_m, obstacle_radius_m, nbr_age_s, nbr_vel_enu_m_s,
                  hold_enu_m, hold_gain_s)


def clip_age_s(age_s: float, params: SafetyParams) -> float:
    """An age in [0, ``max_position_age_s``]; NaN counts as the oldest (monotone, never NaN)."""
    if not age_s > 0.0:
        return params.max_position_age_s if math.isnan(age_s) else 0.0
    return min(age_s, params.max_position_age_s)


def keep_out_growth_m(age_s: float, params: SafetyParams, *, propagated: bool = False) -> float:
    """How far a neighbour can be, now, from where a position ``age_s`` old puts it (m):
    ``max_speed_m_s x a`` from the position itself, or (``propagated``) ``nbr_speed_error_m_s
    x a + nbr_accel_m_s2 x a^2 / 2`` from the position moved on along its own recent velocity
    (never more than the first). Non-decreasing in the age; finite for any input."""
    a = clip_age_s(age_s, params)
    bound = params.max_speed_m_s * a
    if not propagated:
        return bound
    return min(params.nbr_speed_error_m_s * a + 0.5 * params.nbr_accel_m_s2 * a * a, bound)


def aged_distance_m(dx: float, dy: float, age_s: float, vx: float, vy: float,
                    params: SafetyParams) -> tuple[float, float, float, float]:
    """A neighbour whose position, ``age_s`` old, is ``(dx, dy)`` from us (ENU m, neighbour to
    us), ``(vx, vy)`` its velocity estimated from its positions (m/s; NaN: unknown; clipped to
    ``max_speed_m_s``): ``(low, est, ux, uy)`` - a lower bound of the true horizontal distance
    now (``low``, m), the best estimate of it (``est``: to the position moved on along its
    velocity, or to the position itself where that is unknown), and the unit vector from that
    estimate to us (the direction to push along). Pure; finite for finite ``dx, dy``."""
    a = clip_age_s(age_s, params)
    d = math.sqrt(dx * dx + dy * dy)
    low, est, bx, by = d - keep_out_growth_m(a, params), d, dx, dy
    if a > 0.0 and math.isfinite(vx) and math.isfinite(vy):
        s = math.hypot(vx, vy)
        if s > params.max_speed_m_s:  # (s may overflow to inf: then a zero velocity)
            f = params.max_speed_m_s / s
            vx, vy = vx * f, vy * f
        px, py = dx - vx * a, dy - vy * a  # from where its velocity took it, to us
        est = math.sqrt(px * px + py * py)
        low = max(low, est - keep_out_growth_m(a, params, propagated=True))
        bx, by = px, py
    m = max(est, 1e-6)
    return low, est, bx / m, by / m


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


_FRESH = (0.0, math.nan, math.nan)  # (age, vx, vy) of a position taken as current


def _guard_rows(nbr_pos_enu_m, obstacle_pos_enu_m, obstacle_radius_m, params: SafetyParams,
                nbr_age_s=None, nbr_vel_enu_m_s=None) -> list[tuple]:
    """Finite positions to keep away from: (x, y, guard distance, breach distance, is an
    obstacle, (age, vx, vy)) per row, neighbours first. Obstacles' ages are in their radii."""
    g, b = params.guard_distance_m, params.breach_distance_m
    rows = _xy_rows(nbr_pos_enu_m)
    if nbr_age_s is None or not rows:
        out = [(p[0], p[1], g, b, False, _FRESH) for p in rows]
    else:
        # (never raises: ages or velocities that do not match the rows count as the oldest,
        # as unknown)
        ages = np.asarray(nbr_age_s, dtype=np.float64).ravel()
        ages = ages.tolist() if ages.size == len(rows) else [math.nan] * len(rows)
        vel = _xy_rows(nbr_vel_enu_m_s) if nbr_vel_enu_m_s is not None else []
        if len(vel) != len(rows) or (vel and len(vel[0]) < 2):
            vel = [(math.nan, math.nan)] * len(rows)
        out = [(p[0], p[1], g, b, False, (a, v[0], v[1])) for p, a, v in zip(rows, ages, vel)]
    if obstacle_pos_enu_m is not None and np.size(obstacle_pos_enu_m):
        obs = _xy_rows(obstacle_pos_enu_m)
        radii = np.asarray(obstacle_radius_m, dtype=np.float64).reshape(len(obs)).tolist()
        for p, r in zip(obs, radii):
            r = max(r, g) if math.isfinite(r) else g
            out.append((p[0], p[1], r, r - (g - b), True, _FRESH))
    return [row for row in out if math.isfinite(row[0]) and math.isfinite(row[1])]


def _vec3(v) -> list[float]:
    return np.asarray(v, dtype=np.float64).reshape(3).tolist()


def _finite3(v: list[float]) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


def _check(cmd_enu_m_s, own_pos_enu_m, prev_cmd_enu_m_s, nbr_pos_enu_m, dt_s, params,
           fix_age_s, fix_timeout_s, fix_lost_hold_s, check_altitude,
           obstacle_pos_enu_m=None, obstacle_radius_m=None, nbr_age_s=None,
           nbr_vel_enu_m_s=None, hold_enu_m=None, hold_gain_s=0.0) -> Verdict:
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
    guard = breach = stopped = False
    nearest = math.inf
    # rows to act on: (away x, away y, intrusion to push against, drop the law's command,
    # is an obstacle, breached on the best estimate)
    close = []
    # our own motion since our own fix (only with aged positions: the guard as before without)
    own_m = 0.0
    if nbr_age_s is not None and fix_age_s > 0.0:
        own_m = min(math.hypot(prev[0], prev[1]), params.max_speed_m_s) * fix_age_s
    unsure = False
    # a row is farther than this from any guard action (the lower bound is never below the
    # measured distance less the speed bound's growth, our own motion and the stopping room)
    w = min(math.hypot(prev[0], prev[1]), params.max_speed_m_s)
    reach = own_m + w * (params.stop_lag_s + dt_s) + 0.5 * w * w / params.max_accel_m_s2
    cap, vmax = params.max_position_age_s, params.max_speed_m_s
    for px, py, g_d, b_d, obst, (age, nvx, nvy) in _guard_rows(
            nbr_pos_enu_m, obstacle_pos_enu_m, obstacle_radius_m, params, nbr_age_s, nbr_vel_enu_m_s):
        dx, dy = ox - px, oy - py  # from neighbour to me
        dist = math.sqrt(dx * dx + dy * dy)  # np.linalg.norm's own computation
        if not obst and dist < nearest:
            nearest = dist
        if nbr_age_s is not None and not obst:
            # keep_out_growth_m(age) inline (per row and tick; NaN: the cap)
            a_c = age if 0.0 < age < cap else (0.0 if age <= 0.0 else cap)
            if dist - vmax * a_c - reach >= g_d:
                continue  # far whatever the age: no action (the cheap test first)
            # Aged: no approach, and no law command, on the worst case (the lower bound); the
            # push on the best estimate (a push on the worst case would move the flock on old
            # data, and so age every neighbour's picture of it: docs/agent.md).
            low, est, ux, uy = aged_distance_m(dx, dy, age, nvx, nvy, params)
            # room to stop our own approach (the setpoint's component towards it)
            u = min(-(prev[0] * ux + prev[1] * uy), params.max_speed_m_s)
            low -= own_m + (u * (params.stop_lag_s + dt_s) + 0.5 * u * u / params.max_accel_m_s2
                            if u > 0.0 else 0.0)
            if low < g_d:
                close.append((ux, uy, max(g_d - est, 0.0), low < b_d, obst, est < b_d))
                unsure = unsure or (low < b_d and not est < b_d)
        elif dist - own_m < g_d:
            m = max(dist, 1e-6)
            inside = dist - own_m < b_d
            close.append((dx / m, dy / m, g_d - dist + own_m, inside, obst, inside))
    if close:
        guard = True
        if any(c[3] for c in close):
            breach, stopped = any(c[5] for c in close), True
            vx, vy = _hold_xy(hold_enu_m, ox, oy, hold_gain_s, params)
            if any(c[5] and not c[4] for c in close):
                reasons.append(f"separation breached ({nearest:.2f} m)")
            if any(c[5] and c[4] for c in close):
                reasons.append("orphan keep-out breached")
            if unsure:
                reasons.append("separation unsure (aged positions)")
        else:
            for ux, uy, _, _, _, _ in close:  # remove the component toward each close row
                toward = -(vx * ux + vy * uy)
                if toward > 0:
                    vx, vy = vx + toward * ux, vy + toward * uy
        if any(c[4] for c in close):
            reasons.append("orphan")
        # numpy's sum over the rows (its summation order, for the same bits)
        sx, sy = np.array([(c[2] * c[0], c[2] * c[1]) for c in close]).sum(axis=0).tolist()
        vx, vy = vx + params.guard_gain_s * sx, vy + params.guard_gain_s * sy
        if nbr_age_s is not None or (stopped and hold_enu_m is not None):
            # never towards any close row, the pushes away from the others included (a vehicle
            # between two neighbours is pushed into neither), nor the stop's hold
            vx, vy = _not_towards(vx, vy, close)
            if vx is None:  # squeezed (rows on opposite sides): hold, or stop: approach none
                stopped = True
                vx, vy = _not_towards(*_hold_xy(hold_enu_m, ox, oy, hold_gain_s, params), close)
                if vx is None:
                    vx = vy = 0.0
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
    return Verdict(Action.CONTINUE, np.array((vx, vy, vz)), tuple(reasons), guard, breach, nearest,
                   stopped)


def _not_towards(vx: float, vy: float, close: list) -> tuple:
    """``(vx, vy)`` less its component towards each close row, in passes until none approaches;
    ``(None, None)`` where no pass settles (squeezed: rows on opposite sides)."""
    for _ in range(4):
        moved = False
        for ux, uy, _, _, _, _ in close:
            toward = -(vx * ux + vy * uy)
            if toward > 1e-12:
                vx, vy, moved = vx + toward * ux, vy + toward * uy, True
        if not moved:
            return vx, vy
    if any(vx * ux + vy * uy < -1e-12 for ux, uy, _, _, _, _ in close):
        return None, None
    return vx, vy


def _hold_xy(hold, ox: float, oy: float, gain_s: float, params: SafetyParams) -> tuple[float, float]:
    """The stop's velocity: back to the hold point on our own fix (m/s), bounded by the speed
    bound; (0, 0) without a finite hold point or gain."""
    if hold is None or not gain_s > 0.0:
        return 0.0, 0.0
    hx, hy = float(hold[0]), float(hold[1])
    if not (math.isfinite(hx) and math.isfinite(hy) and math.isfinite(gain_s)):
        return 0.0, 0.0
    vx, vy = gain_s * (hx - ox), gain_s * (hy - oy)
    s = math.hypot(vx, vy)
    if s > params.max_speed_m_s:
        f = params.max_speed_m_s / s
        vx, vy = vx * f, vy * f
    return vx, vy
