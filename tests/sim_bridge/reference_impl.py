"""The sim_bridge hot paths as they were before the CPU cuts (docs/performance.md, "sim_bridge
under the swarm's load"), kept verbatim as the references the new paths are pinned to.

Tests compare the current code with these, value for value and byte for byte; :func:`install`
patches them into the package so that a whole bridge runs the old way.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim_bridge.geo import ned_to_geodetic
from sim_bridge.vehicle import (
    GRAVITY_M_S2,
    DynamicsParams,
    Setpoints,
    VehicleState,
    _clamp_norm_xy,
    _Cols,
    _finite_or,
    attitude_from_accel,
    prepare,
    wrap_pi,
)


def decode(codec: Any, data: bytes) -> list[Any]:
    """``LinkCodec.decode`` before the fast receive path: pymavlink's parser for everything."""
    try:
        msgs = codec.mav.parse_buffer(data) or []
    except Exception:  # noqa: BLE001
        codec.rx_bad += 1
        codec.mav.buf = bytearray()
        codec.mav.buf_index = 0
        return []
    good = []
    for m in msgs:
        if m.get_type() == "BAD_DATA":
            codec.rx_bad += 1
            continue
        good.append(m)
    return good


def handle_local_setpoint(
    self: Any,
    frame: int,
    mask: int,
    xyz: tuple,
    vxyz: tuple,
    axyz: tuple,
    yaw: float,
    yaw_rate: float,
    now_s: float,
) -> bool:
    """``Commander.handle_local_setpoint`` before: 3-element numpy arrays."""
    if frame not in (1, 8):
        return False

    def pick(vals: tuple, bit0: int) -> np.ndarray:
        return np.array(
            [np.nan if mask & (1 << (bit0 + k)) else float(vals[k]) for k in range(3)]
        )

    pos = pick(xyz, 0)
    vel = pick(vxyz, 3)
    acc = pick(axyz, 6)
    if mask & (1 << 9) and np.any(np.isfinite(acc)):
        return False  # FORCE setpoints are rejected
    pos[~np.isfinite(pos)] = np.nan
    vel[~np.isfinite(vel)] = np.nan
    acc[~np.isfinite(acc)] = np.nan
    if not (np.any(np.isfinite(pos)) or np.any(np.isfinite(vel)) or np.any(np.isfinite(acc))):
        return False
    yaw_v = math.nan if mask & (1 << 10) else float(yaw)
    rate_v = math.nan if mask & (1 << 11) else float(yaw_rate)
    if frame == 8:  # BODY_NED: rotate by yaw only; position ignored
        psi = float(self.dyn.state.yaw_rad[self.i])
        c, s = math.cos(psi), math.sin(psi)
        vel = np.array([c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]])
        pos = np.full(3, np.nan)
    self.last_pol_s = now_s
    self.ob_pos_ned_m = pos + self.geo.spawn_ned_m  # local frame origin = spawn
    self.ob_vel_ned_m_s = vel
    self.ob_yaw_rad = yaw_v if math.isfinite(yaw_v) else math.nan
    self.ob_yaw_rate_rad_s = rate_v if math.isfinite(rate_v) else math.nan
    return True


@dataclass
class Snapshot:
    """``endpoint.Snapshot`` before: every quantity converted eagerly."""

    t_s: float
    time_boot_ms: int
    time_usec: int
    unix_usec: int
    lat_e7: list[int]
    lon_e7: list[int]
    alt_mm: list[int]
    rel_alt_mm: list[int]
    local: list[list[float]]
    vel_cm: list[list[int]]
    hdg_cdeg: list[int]
    att: list[list[float]]
    quat: list[list[float]]
    groundspeed: list[float]
    cog_cdeg: list[int]
    alt_amsl_m: list[float]
    battery_frac: list[float]
    sp_local: list[list[float]]
    arrays: dict[str, np.ndarray]


def make_snapshot(bridge: Any) -> Snapshot:
    """``endpoint.make_snapshot`` before: every vehicle's reported state to wire units."""
    st = bridge.dyn.state
    lat0, lon0, alt0 = bridge.cfg.home
    pos = st.pos_ned_m + bridge.gps_noise_m + bridge.est_pos_err_m  # the estimate PX4 reports
    vel = st.vel_ned_m_s + bridge.est_vel_err_m_s
    lat, lon = ned_to_geodetic(pos[:, 0], pos[:, 1], lat0, lon0)
    alt = alt0 - pos[:, 2]
    rel = -(pos[:, 2] - bridge.home_z_m)
    local = np.concatenate([pos - bridge.spawn_ned_m, vel], axis=1)
    roll, pitch = attitude_from_accel(st.acc_ned_m_s2, st.yaw_rad)
    yaw = st.yaw_rad
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    quat = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=1,
    )
    gs = np.hypot(vel[:, 0], vel[:, 1])
    cog = np.where(gs > 0.1, np.rad2deg(np.arctan2(vel[:, 1], vel[:, 0])) % 360.0, 0.0)
    hdg = np.rad2deg(yaw) % 360.0
    sp_local = bridge.dyn.setpoints.pos_sp_ned_m - bridge.spawn_ned_m
    t = bridge.sim_t_s
    lat_e7 = np.round(lat * 1e7).astype(np.int64)
    lon_e7 = np.round(lon * 1e7).astype(np.int64)
    alt_mm = np.round(alt * 1000.0).astype(np.int64)
    rel_mm = np.round(rel * 1000.0).astype(np.int64)
    vel_cm = np.clip(np.round(vel * 100.0), -32767, 32767).astype(np.int64)
    hdg_cdeg = np.round(hdg * 100.0).astype(np.int64) % 36000
    att = np.stack([roll, pitch, yaw, st.yaw_rate_rad_s], axis=1)
    arrays = {
        "lat_e7": lat_e7,
        "lon_e7": lon_e7,
        "alt_mm": alt_mm,
        "rel_alt_mm": rel_mm,
        "vel_cm": vel_cm,
        "hdg_cdeg": hdg_cdeg,
        "local": local,
        "att": att,
        "quat": quat,
    }
    return Snapshot(
        t_s=t,
        time_boot_ms=int(t * 1000.0) & 0xFFFFFFFF,
        time_usec=int(t * 1e6),
        unix_usec=int(time.time() * 1e6),
        lat_e7=lat_e7.tolist(),
        lon_e7=lon_e7.tolist(),
        alt_mm=alt_mm.tolist(),
        rel_alt_mm=rel_mm.tolist(),
        local=local.tolist(),
        vel_cm=vel_cm.tolist(),
        hdg_cdeg=hdg_cdeg.tolist(),
        att=att.tolist(),
        quat=quat.tolist(),
        groundspeed=gs.tolist(),
        cog_cdeg=(np.round(cog * 100.0).astype(np.int64) % 36000).tolist(),
        alt_amsl_m=alt.tolist(),
        battery_frac=st.battery_frac.tolist(),
        sp_local=sp_local.tolist(),
        arrays=arrays,
    )



def emit_telemetry(self: Any, now: float) -> None:
    """``SimBridge._emit_telemetry`` before: every stream's schedule tested every tick."""
    from sim_bridge.bridge import BATCH_MSGIDS, batch_payloads, build_message, make_snapshot

    snap = None
    links = self.links
    for msgid, iv in self._iv.items():
        due = self._due[msgid]
        hit = np.flatnonzero((iv > 0.0) & (due <= now))
        if hit.size == 0:
            continue
        step = iv[hit]
        nxt = due[hit] + step
        late = nxt <= now - step
        if late.any():
            nxt[late] = now
        due[hit] = nxt
        veh = self._link_vehicle[hit]
        keep = ~self._silent[veh]
        if msgid in (32, 33):
            keep &= self._gps_ok[veh]
        if not keep.all():
            hit, veh = hit[keep], veh[keep]
            if hit.size == 0:
                continue
        if snap is None:
            snap = make_snapshot(self)
        if msgid in BATCH_MSGIDS:
            cls, payloads = batch_payloads(msgid, snap, veh)
            for li, payload in zip(hit.tolist(), payloads):
                link = links[li]
                link.tx.send(link.codec.frame(cls, payload))
        else:
            commanders = self.commanders
            for li, i in zip(hit.tolist(), veh.tolist()):
                built = build_message(msgid, snap, i, commanders[i], self)
                if built is not None:
                    links[li].send_fast(built[0], built[1])


def step(
    state: VehicleState,
    sp: Setpoints,
    params: DynamicsParams | _Cols,
    dt_s: float,
    sense_pos_m: np.ndarray | None = None,
    sense_vel_m_s: np.ndarray | None = None,
) -> VehicleState:
    """``vehicle.step`` before (np.clip, boolean-mask assignment, every branch computed).

    ``params`` may be a :class:`DynamicsParams` or its :func:`prepare`-d form (faster).
    Non-finite setpoints never reach the dynamics (treated as "not set"). ``sense_pos_m`` /
    ``sense_vel_m_s`` (N,3): the estimator's errors (estimate - truth) the loops see; None = 0.
    """
    n = state.pos_ned_m.shape[0]
    c = params if isinstance(params, _Cols) else prepare(params, n)
    pos, vel = state.pos_ned_m, state.vel_ned_m_s
    thrust = sp.thrust_on

    # --- position loop -> velocity setpoint (clamped to the speed limits)
    ff = _finite_or(sp.vel_sp_ned_m_s)
    pos_err = sp.pos_sp_ned_m - pos
    if sense_pos_m is not None:  # the loop sees the estimate: truth + error
        pos_err -= sense_pos_m
    fin = np.isfinite(pos_err)
    vel_sp = np.where(fin, c.pos_p * np.where(fin, pos_err, 0.0) + ff, ff)
    _clamp_norm_xy(vel_sp, np.minimum(c.vmax_xy, sp.max_speed_xy_m_s))
    np.clip(vel_sp[:, 2], -c.vmax_up, c.vmax_dn, out=vel_sp[:, 2])

    # --- velocity PI loop -> acceleration command (clamped), anti-windup on the integrator
    err = vel_sp - vel
    if sense_vel_m_s is not None:
        err -= sense_vel_m_s
    vel_int = state.vel_int_m_s2 + c.kiv * err * dt_s
    _clamp_norm_xy(vel_int, c.a_lim_xy)
    np.clip(vel_int[:, 2], -c.a_lim_z, GRAVITY_M_S2, out=vel_int[:, 2])
    a_cmd = c.kpv * err + vel_int
    _clamp_norm_xy(a_cmd, c.a_lim_xy)
    np.clip(a_cmd[:, 2], -c.a_lim_z, GRAVITY_M_S2, out=a_cmd[:, 2])

    # --- thrust/attitude lag; motors off -> no thrust acceleration
    k = np.minimum(dt_s / np.maximum(c.tau, 1e-6), 1.0)[:, None]
    acc = state.acc_ned_m_s2 + (a_cmd - state.acc_ned_m_s2) * k
    acc[~thrust] = 0.0

    # --- forces: drag, tilt coupling (horizontal acceleration costs lift), gravity when off
    total = acc.copy()
    total[:, 0] -= c.drag * vel[:, 0]
    total[:, 1] -= c.drag * vel[:, 1]
    total[:, 2] += np.where(
        thrust, c.tilt * np.hypot(acc[:, 0], acc[:, 1]), GRAVITY_M_S2 - 0.3 * vel[:, 2]
    )
    new_vel = vel + total * dt_s
    ideal = c.ideal & thrust
    if ideal.any():
        new_vel[ideal] = vel_sp[ideal]
    new_pos = pos + 0.5 * (vel + new_vel) * dt_s

    # --- ground contact and friction
    below = new_pos[:, 2] >= 0.0
    np.minimum(new_pos[:, 2], 0.0, out=new_pos[:, 2])
    landed = below & (new_vel[:, 2] >= 0.0)
    new_vel[landed, 2] = 0.0
    grounded = landed & ~(thrust & (vel_sp[:, 2] < -0.05))
    new_vel[grounded, :2] = 0.0
    vel_int[grounded | ~thrust] = 0.0
    acc[grounded] = 0.0

    # --- yaw
    yaw_sp = sp.yaw_sp_rad
    has_yaw = np.isfinite(yaw_sp)
    rate_cmd = np.where(
        has_yaw,
        c.yaw_p * wrap_pi(np.where(has_yaw, yaw_sp, 0.0) - state.yaw_rad),
        _finite_or(sp.yaw_rate_sp_rad_s),
    )
    yaw_rate = np.where(thrust & ~grounded, np.clip(rate_cmd, -c.max_yaw_rate, c.max_yaw_rate), 0.0)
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



def setpoint_stats_add(self: Any, now_s: float, mask: int, xyz: tuple, vxyz: tuple, axyz: tuple,
                       yaw: float, yaw_rate: float, offboard: bool,
                       bound: tuple[float, float] | None) -> None:
    """``SetpointStats.add`` before."""
    self.received += 1
    used = [v for bit, v in zip(range(9), (*xyz, *vxyz, *axyz)) if not mask & (1 << bit)]
    if not mask & (1 << 10):
        used.append(yaw)
    if not mask & (1 << 11):
        used.append(yaw_rate)
    if not all(math.isfinite(float(v)) for v in used):
        self.nonfinite += 1
    elif not mask & (0b111 << 3):  # a velocity setpoint: its speeds
        h, v = math.hypot(float(vxyz[0]), float(vxyz[1])), abs(float(vxyz[2]))
        self.max_h_m_s = max(self.max_h_m_s, h)
        self.max_v_m_s = max(self.max_v_m_s, v)
        if bound is not None and (h > bound[0] * (1 + 1e-5) or v > bound[1] * (1 + 1e-5)):
            self.over_bound += 1
    if self.last_s is not None:
        gap = now_s - self.last_s
        if gap > self.max_gap_s:
            self.max_gap_s, self.max_gap_at_s = gap, self.last_s
        if self.last_offboard:
            self.max_gap_offboard_s = max(self.max_gap_offboard_s, gap)
        if gap > 0.5:
            self.gaps_over_0_5_s += 1
    self.last_s, self.last_offboard = now_s, offboard


def install(monkeypatch: Any) -> None:
    """Patch every reference above into the package (pytest's ``monkeypatch``)."""
    from sim_bridge import bridge, codec, endpoint, px4, spstats, vehicle

    monkeypatch.setattr(codec.LinkCodec, "decode", decode)
    monkeypatch.setattr(endpoint, "make_snapshot", make_snapshot)
    monkeypatch.setattr(bridge, "make_snapshot", make_snapshot)
    monkeypatch.setattr(bridge.SimBridge, "_emit_telemetry", emit_telemetry)
    monkeypatch.setattr(vehicle, "step", step)
    monkeypatch.setattr(spstats.SetpointStats, "add", setpoint_stats_add)
    monkeypatch.setattr(px4.Commander, "handle_local_setpoint", handle_local_setpoint)
