"""The sim_bridge hot paths as they were before the CPU cuts (docs/performance.md, "sim_bridge
under the swarm's load"), kept verbatim as the references the new paths are pinned to.

Tests compare the current code with these, value for value and byte for byte; :func:`install`
patches them into the package so that a whole bridge runs the old way.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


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


def install(monkeypatch: Any) -> None:
    """Patch every reference above into the package (pytest's ``monkeypatch``)."""
    from sim_bridge import codec, px4

    monkeypatch.setattr(codec.LinkCodec, "decode", decode)
    monkeypatch.setattr(px4.Commander, "handle_local_setpoint", handle_local_setpoint)
