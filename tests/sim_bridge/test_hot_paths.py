"""The CPU cuts in sim_bridge's hot paths change no value: each new path against its reference
(``reference_impl.py``, the code before), on seeded random inputs, NaN and infinities included."""

from __future__ import annotations

import copy
import math
import random
import time

import numpy as np
import pytest
import reference_impl as ref

from sim_bridge import BridgeConfig, SimBridge


def _bits(x: object) -> bytes:
    return np.asarray(x, dtype=float).tobytes()


def _same(a: object, b: object) -> bool:
    """Equal values of equal types, NaN included (lists of ints, floats or lists)."""
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return _bits(a) == _bits(b)
    return type(a) is type(b) and a == b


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


def _random_bridge(seed: int, n: int = 7) -> SimBridge:
    bridge = SimBridge(BridgeConfig(vehicles=n, spawn="random", seed=seed, gps_noise_m=0.3))
    rng = np.random.default_rng(seed)
    st = bridge.dyn.state
    bridge.dyn.state = st.replace(
        vel_ned_m_s=rng.normal(0, 3, (n, 3)) * (rng.random((n, 1)) > 0.2),  # some at rest
        acc_ned_m_s2=rng.normal(0, 2, (n, 3)),
        yaw_rad=rng.uniform(-3.2, 3.2, n),
        yaw_rate_rad_s=rng.normal(0, 1, n),
        pos_ned_m=st.pos_ned_m + rng.normal(0, 50, (n, 3)),
        battery_frac=rng.uniform(0, 1, n),
    )
    bridge.gps_noise_m = rng.normal(0, 0.3, (n, 3))
    bridge.est_pos_err_m = rng.normal(0, 0.1, (n, 3))
    bridge.est_vel_err_m_s = rng.normal(0, 0.1, (n, 3))
    bridge.dyn.setpoints.pos_sp_ned_m[: n // 2] = rng.normal(0, 20, (n // 2, 3))
    bridge.home_z_m = float(rng.normal(0, 1))
    bridge.sim_t_s = float(rng.uniform(0, 5000))
    return bridge


_LISTS = ("lat_e7", "lon_e7", "alt_mm", "rel_alt_mm", "local", "vel_cm", "hdg_cdeg", "att",
          "quat", "groundspeed", "cog_cdeg", "alt_amsl_m", "battery_frac", "sp_local")


@pytest.mark.parametrize("seed", range(5))
def test_lazy_snapshot_equals_eager_snapshot(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    from sim_bridge import endpoint

    bridge = _random_bridge(seed)
    monkeypatch.setattr(endpoint.time, "time", lambda: 1_800_000_000.123456)
    monkeypatch.setattr(time, "time", lambda: 1_800_000_000.123456)
    lazy, eager = endpoint.make_snapshot(bridge), ref.make_snapshot(bridge)
    for name in ("t_s", "time_boot_ms", "time_usec", "unix_usec"):
        assert getattr(lazy, name) == getattr(eager, name)
    order = list(_LISTS)
    random.Random(seed).shuffle(order)  # whatever is asked first, the values are the same
    for name in order:
        a, b = getattr(lazy, name), getattr(eager, name)
        assert type(a) is list and _same(a, b), name
    for key in eager.arrays:
        a, b = lazy.arrays[key], eager.arrays[key]
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), key


@pytest.mark.parametrize("seed", range(3))
def test_every_stream_message_equals_the_eager_snapshots(seed: int) -> None:
    """Every stream's message of every vehicle, from the lazy snapshot, is the eager one's."""
    from sim_bridge.endpoint import (BATCH_MSGIDS, STREAM_IDS, batch_payloads, build_message,
                                     make_snapshot)

    bridge = _random_bridge(seed)
    bridge.commanders[1].gps_ok = False
    for msgid in STREAM_IDS.values():
        lazy, eager = make_snapshot(bridge), ref.make_snapshot(bridge)
        unix = eager.unix_usec
        lazy.unix_usec = unix  # the wall clock at the two instants
        for i in range(bridge.n):
            a = build_message(msgid, lazy, i, bridge.commanders[i], bridge)
            b = build_message(msgid, eager, i, bridge.commanders[i], bridge)
            assert (a is None) == (b is None), (msgid, i)
            if a is not None:
                assert a[0] is b[0] and _same(a[1], b[1]), (msgid, i)
        if msgid in BATCH_MSGIDS:
            veh = np.arange(bridge.n)
            assert batch_payloads(msgid, lazy, veh) == batch_payloads(msgid, eager, veh)
