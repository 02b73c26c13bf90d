"""The CPU cuts in sim_bridge's hot paths change no value: each new path against its reference
(``reference_impl.py``, the code before), on seeded random inputs, NaN and infinities included."""

from __future__ import annotations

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


_SETPOINT_STATE = ("ob_pos_ned_m", "ob_vel_ned_m_s", "ob_yaw_rad", "ob_yaw_rate_rad_s",
                   "last_pol_s")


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
        before = {name: getattr(c, name) for name in _SETPOINT_STATE}
        got = c.handle_local_setpoint(*args)
        new = {name: getattr(c, name) for name in _SETPOINT_STATE}
        for name, value in before.items():  # the same start for the reference
            setattr(c, name, value)
        want = ref.handle_local_setpoint(c, *args)  # and the vehicle's state moves on from it
        assert got == want, args
        for name in _SETPOINT_STATE:
            a, b = new[name], getattr(c, name)
            assert type(a) is type(b) and _bits(a) == _bits(b), (name, args)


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


@pytest.mark.parametrize("seed", range(6))
def test_dynamics_step_equals_reference_step(seed: int) -> None:
    """Random states and setpoints (NaN axes, no position or yaw control anywhere, on the
    ground, motors off, ideal vehicles, estimator offsets): the same arrays, bit for bit."""
    from sim_bridge.vehicle import DynamicsParams, empty_setpoints, initial_state, prepare, step

    rng = np.random.default_rng(seed)
    n = 9
    params = DynamicsParams(ideal=rng.random(n) < 0.2) if seed % 2 else DynamicsParams()
    cols = prepare(params, n)
    state = initial_state(rng.normal(0, 10, (n, 3)))
    for k in range(400):
        sp = empty_setpoints(n)
        mode = k % 4  # 0: velocity only, 1: positions, 2: mixed axes, 3: anything
        if mode != 1:
            sp.vel_sp_ned_m_s[:] = rng.normal(0, 3, (n, 3))
        if mode in (1, 2, 3):
            sp.pos_sp_ned_m[:] = rng.normal(0, 20, (n, 3))
            sp.pos_sp_ned_m[rng.random((n, 3)) < (0.3 if mode > 1 else 0.0)] = np.nan
        if mode == 3:
            sp.vel_sp_ned_m_s[rng.random((n, 3)) < 0.3] = np.nan
            sp.yaw_sp_rad[:] = np.where(rng.random(n) < 0.5, rng.uniform(-4, 4, n), np.nan)
            sp.yaw_rate_sp_rad_s[:] = np.where(rng.random(n) < 0.5, rng.normal(0, 1, n), np.nan)
        elif k % 8 == 1:
            sp.yaw_rate_sp_rad_s[:] = rng.normal(0, 1, n)
        sp.thrust_on[:] = rng.random(n) < 0.8
        sp.armed[:] = sp.thrust_on | (rng.random(n) < 0.1)
        sp.max_speed_xy_m_s[:] = np.where(rng.random(n) < 0.5, 5.0, np.inf)
        sense = (rng.normal(0, 0.1, (n, 3)), rng.normal(0, 0.1, (n, 3))) if k % 3 else (None, None)
        if k % 50 == 0:  # some back on the ground, falling or at rest
            state = state.replace(pos_ned_m=state.pos_ned_m * [1, 1, 0] + [0, 0, 0.01])
        dt = 0.004 if k % 7 else 0.002
        for p in (params, cols):
            got = step(state, sp, p, dt, *sense)
            want = ref.step(state, sp, p, dt, *sense)
            for name in ("pos_ned_m", "vel_ned_m_s", "acc_ned_m_s2", "vel_int_m_s2", "yaw_rad",
                         "yaw_rate_rad_s", "battery_frac", "on_ground"):
                a, b = getattr(got, name), getattr(want, name)
                assert a.dtype == b.dtype and a.shape == b.shape, name
                assert a.tobytes() == b.tobytes(), (name, k)
        state = got
    assert not np.all(state.on_ground) and np.any(state.on_ground)


@pytest.mark.parametrize("seed", range(3))
def test_setpoint_stats_equal_reference(seed: int) -> None:
    from sim_bridge.spstats import SetpointStats

    rng = random.Random(seed)
    new, old = SetpointStats(), SetpointStats()
    t = 0.0
    for _ in range(4000):
        t += rng.choice([0.05, 0.05, 0.04, 0.7, 0.0])
        mask = rng.choice([0x0DC7, 0x09C7, 0x0DF8, 0x0000, 0x05FF, 0x0BFF]) \
            if rng.random() < 0.8 else rng.randrange(1 << 16)
        args = (t, mask, tuple(_field(rng) for _ in range(3)), tuple(_field(rng) for _ in range(3)),
                tuple(_field(rng) for _ in range(3)), _field(rng), _field(rng), rng.random() < 0.7,
                None if rng.random() < 0.3 else (rng.uniform(0.5, 40), rng.uniform(0.5, 40)))
        new.add(*args)
        ref.setpoint_stats_add(old, *args)
        assert vars(new) == vars(old)
    assert new.nonfinite > 0 and new.over_bound > 0 and new.gaps_over_0_5_s > 0
