"""What sim_bridge counts of the setpoints it receives (sim_bridge/spstats.py): pure, no sockets."""

from __future__ import annotations

import math

from sim_bridge.spstats import SetpointStats

VEL = 0x0DC7  # velocity only (the agent's mask)
NAN3 = (math.nan, math.nan, math.nan)


def add(s, t, v, mask=VEL, offboard=True, bound=(3.0, 1.0), pos=NAN3):
    s.add(t, mask, pos, v, NAN3, math.nan, math.nan, offboard, bound)


def test_gaps_nonfinite_and_bounds():
    s = SetpointStats()
    for k in range(20):
        add(s, 0.05 * k, (1.0, 1.0, 0.0))
    add(s, 0.95 + 1.2, (3.0, 0.0, 0.0))  # a 1.2 s gap in OFFBOARD; a bound met exactly is fine
    add(s, 2.2, (3.0, 0.5, 0.0))  # over the horizontal bound
    add(s, 2.25, (0.0, 0.0, -1.5))  # over the vertical bound
    add(s, 2.3, (math.nan, 0.0, 0.0))  # a NaN in a used field
    add(s, 2.35, (math.inf, 0.0, 0.0))
    add(s, 4.35, (0.0, 0.0, 0.0), offboard=False)  # a 2 s gap begun in OFFBOARD
    add(s, 7.35, (0.0, 0.0, 0.0))  # a 3 s gap begun outside OFFBOARD
    d = s.as_dict()
    assert d["received"] == 27 and d["nonfinite"] == 2 and d["over_bound"] == 2
    assert abs(d["max_gap_s"] - 3.0) < 1e-9 and abs(d["max_gap_at_s"] - 4.35) < 1e-9
    assert abs(d["max_gap_offboard_s"] - 2.0) < 1e-9
    assert d["gaps_over_0_5_s"] == 3
    assert abs(d["max_h_m_s"] - math.hypot(3.0, 0.5)) < 1e-3 and d["max_v_m_s"] == 1.5


def test_masked_fields_are_not_checked_and_no_bound_counts_nothing():
    s = SetpointStats()
    add(s, 0.0, (9.0, 0.0, 0.0), bound=None)  # no bound set: not counted, max kept
    add(s, 0.1, NAN3, mask=0x0DF8, pos=(1.0, 2.0, -10.0))  # a position setpoint: NaN velocity masked
    d = s.as_dict()
    assert d["nonfinite"] == 0 and d["over_bound"] == 0 and d["max_h_m_s"] == 9.0
