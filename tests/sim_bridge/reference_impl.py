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
from sim_bridge.vehicle import attitude_from_accel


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
    """``endpoint.make_snapshot`` before: vectorised conversion of the reported (noisy) state of every vehicle to wire units."""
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


def install(monkeypatch: Any) -> None:
    """Patch every reference above into the package (pytest's ``monkeypatch``)."""
    from sim_bridge import bridge, codec, endpoint, px4

    monkeypatch.setattr(codec.LinkCodec, "decode", decode)
    monkeypatch.setattr(endpoint, "make_snapshot", make_snapshot)
    monkeypatch.setattr(bridge, "make_snapshot", make_snapshot)
    monkeypatch.setattr(bridge.SimBridge, "_emit_telemetry", emit_telemetry)
    monkeypatch.setattr(px4.Commander, "handle_local_setpoint", handle_local_setpoint)
