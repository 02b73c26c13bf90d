"""The CPU cuts in sim_bridge's hot paths change no value: each new path against its reference
(``reference_impl.py``, the code before), on seeded random inputs, NaN and infinities included."""

from __future__ import annotations

import copy
import math
import random

import numpy as np
import pytest
import reference_impl as ref

from sim_bridge import BridgeConfig, SimBridge


def _bits(x: object) -> bytes:
    return np.asarray(x, dtype=float).tobytes()


def _field(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.08:
        return math.nan
    if r < 0.12:
        return rng.choice([math.inf, -math.inf])
    if r < 0.3:
        return 0.0
    return rng.uniform(-50.0, 50.0)


@pytest.mark.parametrize("seed", range(4))
def test_local_setpoint_equals_numpy_form(seed: int) -> None:
    rng = random.Random(seed)
    bridge = SimBridge(BridgeConfig(vehicles=3, spawn="random", seed=seed))
    bridge.dyn.state = bridge.dyn.state.replace(yaw_rad=np.array([0.3, -2.0, 3.1]))
    masks = [0x0DC7, 0x09C7, 0x0DF8, 0x0FFF, 0x0E38, 0x0200, 0x0000, 0x01C0, 0x0C00]
    for k in range(3000):
        c = bridge.commanders[k % 3]
        frame = rng.choice([1, 1, 1, 8, 8, 0, 9])
        mask = rng.choice(masks) if rng.random() < 0.8 else rng.randrange(1 << 16)
        args = (frame, mask, tuple(_field(rng) for _ in range(3)),
                tuple(_field(rng) for _ in range(3)), tuple(_field(rng) for _ in range(3)),
                _field(rng), _field(rng), k * 0.05)
        new, old = copy.deepcopy(c), copy.deepcopy(c)
        got, want = new.handle_local_setpoint(*args), ref.handle_local_setpoint(old, *args)
        assert got == want, args
        for name in ("ob_pos_ned_m", "ob_vel_ned_m_s", "ob_yaw_rad", "ob_yaw_rate_rad_s",
                     "last_pol_s"):
            a, b = getattr(new, name), getattr(old, name)
            assert type(a) is type(b) and _bits(a) == _bits(b), (name, args)
        ref.handle_local_setpoint(c, *args)  # the vehicle's state moves on
