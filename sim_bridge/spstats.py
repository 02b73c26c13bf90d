"""What a vehicle received as setpoints: the stream's gaps and anything non-finite or too fast.

PX4 has no such counter; a test bed needs one: sim_bridge sees every setpoint an agent sends, so
"no non-finite or out-of-bound setpoint was ever sent" is counted here, on the receiving side,
after the setpoint fault channel (a setpoint lost by an injected fault is a gap, not a setpoint).

Per vehicle (:class:`SetpointStats`): setpoints received; those with a non-finite value in a
field the type mask uses; those whose horizontal / vertical velocity exceeds the bound set by the
control request (``{"cmd": "setpoints", "bound": [h_m_s, v_m_s]}``, none until set); the largest
speeds seen; the largest gap between two setpoints (simulated s), its start time, and the largest
gap that started while the vehicle was in OFFBOARD; gaps longer than 0.5 s (PX4's default
COM_OF_LOSS_T is 1 s, the agent's setpoint period 0.05 s).

Pure: time arrives as arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SetpointStats", "GAP_COUNT_S"]

GAP_COUNT_S = 0.5


@dataclass
class SetpointStats:
    received: int = 0
    nonfinite: int = 0
    over_bound: int = 0
    max_h_m_s: float = 0.0
    max_v_m_s: float = 0.0
    max_gap_s: float = 0.0
    max_gap_at_s: float | None = None  # sim time the largest gap started
    max_gap_offboard_s: float = 0.0
    gaps_over_0_5_s: int = 0
    last_s: float | None = None
    last_offboard: bool = False

    def add(self, now_s: float, mask: int, xyz: tuple, vxyz: tuple, axyz: tuple, yaw: float,
            yaw_rate: float, offboard: bool, bound: tuple[float, float] | None) -> None:
        """One SET_POSITION_TARGET_* as received (its raw fields and type mask)."""
        self.received += 1
        # every field the mask uses, in wire order, up to the first non-finite one
        vals = (*xyz, *vxyz, *axyz)
        finite = True
        for bit in range(9):
            if not mask & (1 << bit) and not math.isfinite(float(vals[bit])):
                finite = False
                break
        else:
            if (not mask & (1 << 10) and not math.isfinite(float(yaw))) or (
                not mask & (1 << 11) and not math.isfinite(float(yaw_rate))
            ):
                finite = False
        if not finite:
            self.nonfinite += 1
        elif not mask & (0b111 << 3):  # a velocity setpoint: its speeds
            h, v = math.hypot(float(vxyz[0]), float(vxyz[1])), abs(float(vxyz[2]))
            self.max_h_m_s = max(self.max_h_m_s, h)
            self.max_v_m_s = max(self.max_v_m_s, v)
            # float32 on the wire: a bound met exactly may read 1e-7 above it
            if bound is not None and (h > bound[0] * (1 + 1e-5) or v > bound[1] * (1 + 1e-5)):
                self.over_bound += 1
        if self.last_s is not None:
            gap = now_s - self.last_s
            if gap > self.max_gap_s:
                self.max_gap_s, self.max_gap_at_s = gap, self.last_s
            if self.last_offboard:
                self.max_gap_offboard_s = max(self.max_gap_offboard_s, gap)
            if gap > GAP_COUNT_S:
                self.gaps_over_0_5_s += 1
        self.last_s, self.last_offboard = now_s, offboard

    def as_dict(self) -> dict:
        return {"received": self.received, "nonfinite": self.nonfinite,
                "over_bound": self.over_bound, "max_h_m_s": round(self.max_h_m_s, 4),
                "max_v_m_s": round(self.max_v_m_s, 4), "max_gap_s": round(self.max_gap_s, 3),
                "max_gap_at_s": None if self.max_gap_at_s is None else round(self.max_gap_at_s, 2),
                "max_gap_offboard_s": round(self.max_gap_offboard_s, 3),
                "gaps_over_0_5_s": self.gaps_over_0_5_s}
