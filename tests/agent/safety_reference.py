"""The safety layer's numpy implementation as it was before the scalar rewrite (flockctl/agent/
safety.py at 3403078), kept as the reference the current one is pinned to
(test_safety_table.py: the same verdicts, bit for bit)."""

from __future__ import annotations

import math

import numpy as np

from flockctl.agent.config import SafetyParams
from flockctl.agent.safety import Action, Verdict


def _zero() -> np.ndarray:
    return np.zeros(3)


def _bound(v: np.ndarray, params: SafetyParams) -> np.ndarray:
    """Horizontal speed and vertical speed bounds (direction kept)."""
    out = v.copy()
    h = math.hypot(out[0], out[1])
    if h > params.max_speed_m_s:
        out[:2] *= params.max_speed_m_s / h
    out[2] = min(max(out[2], -params.max_vertical_speed_m_s), params.max_vertical_speed_m_s)
    return out


def _guard_rows(nbr_pos_enu_m, obstacle_pos_enu_m, obstacle_radius_m, params: SafetyParams):
    """Positions (R, 2) to keep away from, their guard and breach distances (R,), and whether
    each row is an obstacle (R,) bool."""
    rows, guard, breach, obst = [], [], [], []
    nbr = np.asarray(nbr_pos_enu_m, dtype=np.float64)
    if nbr.size:
        nbr = nbr.reshape(nbr.shape[0], -1)[:, :2]
        rows.append(nbr)
        guard.append(np.full(len(nbr), params.guard_distance_m))
        breach.append(np.full(len(nbr), params.breach_distance_m))
        obst.append(np.zeros(len(nbr), dtype=bool))
    if obstacle_pos_enu_m is not None and np.size(obstacle_pos_enu_m):
        ob = np.asarray(obstacle_pos_enu_m, dtype=np.float64)
        ob = ob.reshape(ob.shape[0], -1)[:, :2]
        r = np.asarray(obstacle_radius_m, dtype=np.float64).reshape(len(ob))
        r = np.where(np.isfinite(r), np.maximum(r, params.guard_distance_m), params.guard_distance_m)
        rows.append(ob)
        guard.append(r)
        breach.append(r - (params.guard_distance_m - params.breach_distance_m))
        obst.append(np.ones(len(ob), dtype=bool))
    if not rows:
        z = np.empty(0)
        return np.empty((0, 2)), z, z, np.empty(0, dtype=bool)
    return np.concatenate(rows), np.concatenate(guard), np.concatenate(breach), np.concatenate(obst)


def reference_check(cmd_enu_m_s, own_pos_enu_m, prev_cmd_enu_m_s, nbr_pos_enu_m, dt_s, params,
           fix_age_s, fix_timeout_s, fix_lost_hold_s, check_altitude,
           obstacle_pos_enu_m=None, obstacle_radius_m=None) -> Verdict:
    cmd = np.asarray(cmd_enu_m_s, dtype=np.float64).reshape(3)
    own = np.asarray(own_pos_enu_m, dtype=np.float64).reshape(3)
    prev = np.asarray(prev_cmd_enu_m_s, dtype=np.float64).reshape(3)
    if not np.isfinite(prev).all():
        prev = _zero()
    if not np.isfinite(own).all():
        return Verdict(Action.HOLD, _zero(), ("own position not finite",))
    if not math.isfinite(fix_age_s) or fix_age_s > fix_lost_hold_s:
        return Verdict(Action.HOLD, _zero(), (f"own fix lost ({fix_age_s:.1f} s)",))
    if fix_age_s > fix_timeout_s:
        return Verdict(Action.BRAKE, _zero(), (f"own fix stale ({fix_age_s:.1f} s)",))
    if not np.isfinite(cmd).all() or np.abs(cmd).max() > 1e3:
        return Verdict(Action.HOLD, _zero(), ("law command not finite or absurd",))
    if np.abs(own).max() > 1e7:
        return Verdict(Action.HOLD, _zero(), ("own position absurd",))

    # 3. hard geofence
    r = math.hypot(own[0], own[1])
    if r > params.geofence_radius_m:
        return Verdict(Action(params.geofence_action), _zero(),
                       (f"outside geofence ({r:.0f} m > {params.geofence_radius_m:.0f} m)",))
    if check_altitude and own[2] > params.max_altitude_m:
        return Verdict(Action.HOLD, _zero(), (f"above max altitude ({own[2]:.1f} m)",))

    reasons: list[str] = []
    v = cmd.copy()
    # 4. separation guard (horizontal distances; vehicles fly at one altitude), obstacles too
    pts, g_dist, b_dist, is_obst = _guard_rows(nbr_pos_enu_m, obstacle_pos_enu_m, obstacle_radius_m, params)
    guard = breach = False
    nearest = math.inf
    if len(pts):
        ok = np.isfinite(pts).all(axis=1)
        d = own[None, :2] - pts[ok]  # from neighbour to me
        g_dist, b_dist, is_obst = g_dist[ok], b_dist[ok], is_obst[ok]
        dist = np.linalg.norm(d, axis=1)
        if dist.size and (~is_obst).any():
            nearest = float(dist[~is_obst].min())
        close = dist < g_dist
        if close.any():
            guard = True
            away = d[close] / np.maximum(dist[close], 1e-6)[:, None]
            inside = dist[close] < b_dist[close]
            if bool(inside.any()):
                breach = True
                v[:2] = 0.0
                if (inside & ~is_obst[close]).any():
                    reasons.append(f"separation breached ({nearest:.2f} m)")
                if (inside & is_obst[close]).any():
                    reasons.append("orphan keep-out breached")
            else:
                for u in away:  # remove the component toward each close neighbour / obstacle
                    toward = -float(v[:2] @ u)
                    if toward > 0:
                        v[:2] += toward * u
            if is_obst[close].any():
                reasons.append("orphan")
            push = (g_dist[close] - dist[close])[:, None] * away
            v[:2] += params.guard_gain_s * push.sum(axis=0)
    # 5. soft geofence
    inner = params.geofence_radius_m - params.geofence_margin_m
    if r > inner and r > 0:
        out = own[:2] / r
        radial = float(v[:2] @ out)
        if radial > 0:
            scale = max(0.0, (params.geofence_radius_m - r) / max(params.geofence_margin_m, 1e-9))
            v[:2] -= (1.0 - scale) * radial * out
            reasons.append("geofence braking")
    if check_altitude and own[2] < params.min_altitude_m and v[2] < 0:
        v[2] = 0.0
        reasons.append("at min altitude")
    # 6. bounds; the acceleration bound moves from the previous (bounded) setpoint
    v = _bound(v, params)
    dv = v - _bound(prev, params)
    step = params.max_accel_m_s2 * dt_s
    n = float(np.linalg.norm(dv))
    if n > step:
        v = _bound(_bound(prev, params) + dv * (step / n), params)
    return Verdict(Action.CONTINUE, v, tuple(reasons), guard, breach, nearest)
