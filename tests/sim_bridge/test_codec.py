"""The fast telemetry packer produces exactly pymavlink's bytes (plain and signed)."""

from __future__ import annotations

import math

import pytest

from sim_bridge.codec import LinkCodec, crc_mcrf4xx
from sim_bridge.codec import mavlink2 as M


def test_crc_matches_pymavlink_x25():
    from pymavlink.generator.mavcrc import x25crc

    for data in (b"", b"\x00", b"123456789", bytes(range(256)) * 3):
        assert crc_mcrf4xx(data) == x25crc(data).crc


CASES = [
    (M.MAVLink_heartbeat_message, [393216, 2, 12, 157, 4, 3]),
    (
        M.MAVLink_global_position_int_message,
        [1234, 473977420, 85455940, 490000, 2000, -12, 300, 0, 9000],
    ),
    (
        M.MAVLink_attitude_quaternion_message,
        [5, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0],
    ),
    (
        M.MAVLink_home_position_message,
        [1, 2, 3, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, 77],
    ),
    (M.MAVLink_extended_sys_state_message, [0, 0]),  # all-zero payload keeps one byte
]


def _ctor_args(cls, wire_values):
    """Wire-order values -> constructor arguments (arrays regrouped)."""
    vals = list(wire_values)
    by_name, k = {}, 0
    for name, alen in zip(
        cls.ordered_fieldnames,
        [cls.array_lengths[cls.fieldnames.index(f)] for f in cls.ordered_fieldnames],
    ):
        if alen:
            by_name[name] = vals[k : k + alen]
            k += alen
        else:
            by_name[name] = vals[k]
            k += 1
    return [by_name[f] for f in cls.fieldnames]


@pytest.mark.parametrize("cls,values", CASES)
@pytest.mark.parametrize("signed", [False, True])
def test_pack_fast_equals_pymavlink(cls, values, signed):
    key = bytes(range(32)) if signed else None
    clock = lambda: 1_800_000_000.0  # noqa: E731 - one instant for both packers
    fast, slow = LinkCodec(7, 1, key, clock=clock), LinkCodec(7, 1, key, clock=clock)
    for _ in range(3):  # sequence numbers advance identically
        a = fast.pack_fast(cls, values)
        b = slow.pack(cls(*_ctor_args(cls, values)))
        assert a == b
    # and it decodes back
    rx = LinkCodec(1, 1, key)
    msgs = rx.decode(a)
    assert len(msgs) == 1 and msgs[0].get_msgId() == cls.id


def test_decode_drops_garbage_and_bad_crc():
    c = LinkCodec(1, 1)
    good = LinkCodec(255, 190).pack(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    assert c.decode(b"\xfd\x09garbage" + bytes(100)) == []
    assert c.decode(bytes(bad)) == []
    assert [m.get_type() for m in c.decode(good)] == ["HEARTBEAT"]
    assert c.rx_bad >= 1


def test_signing_required_rejects_unsigned():
    key = bytes([7]) * 32
    strict = LinkCodec(1, 1, key, accept_unsigned=lambda _mid: False)
    unsigned = LinkCodec(255, 190).pack(
        M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    )
    assert strict.decode(unsigned) == []
    signer = LinkCodec(255, 190, key)
    signed = signer.pack(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    assert [m.get_type() for m in strict.decode(signed)] == ["COMMAND_LONG"]
    wrong = LinkCodec(255, 190, bytes([8]) * 32).pack(
        M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    )
    assert strict.decode(wrong) == []
    # exempt ids (RADIO_STATUS) pass unsigned even when required, like PX4
    radio = LinkCodec(255, 190).pack(M.MAVLink_radio_status_message(1, 1, 1, 1, 1, 1, 1))
    assert [m.get_type() for m in strict.decode(radio)] == ["RADIO_STATUS"]


def test_bad_key_length_is_an_error():
    with pytest.raises(ValueError):
        LinkCodec(1, 1, b"short")


def test_batch_packing_equals_per_message_packing():
    """The vectorised hot-stream packer is pinned to the per-message builder, byte for byte."""
    import numpy as np

    from sim_bridge import BridgeConfig, SimBridge
    from sim_bridge.endpoint import BATCH_MSGIDS, batch_payloads, build_message, make_snapshot

    bridge = SimBridge(BridgeConfig(vehicles=7, spawn="random", seed=4, gps_noise_m=0.3))
    rng = np.random.default_rng(1)
    st = bridge.dyn.state
    bridge.dyn.state = st.replace(
        vel_ned_m_s=rng.normal(0, 3, (7, 3)),
        acc_ned_m_s2=rng.normal(0, 2, (7, 3)),
        yaw_rad=rng.uniform(-3, 3, 7),
        yaw_rate_rad_s=rng.normal(0, 1, 7),
        pos_ned_m=st.pos_ned_m + rng.normal(0, 50, (7, 3)),
    )
    bridge.gps_noise_m = rng.normal(0, 0.3, (7, 3))
    bridge.sim_t_s = 12.345
    snap = make_snapshot(bridge)
    veh = np.array([0, 3, 6, 2])
    for msgid in BATCH_MSGIDS:
        cls, payloads = batch_payloads(msgid, snap, veh)
        for i, payload in zip(veh.tolist(), payloads):
            a, b = LinkCodec(i + 1, 1), LinkCodec(i + 1, 1)
            built = build_message(msgid, snap, i, bridge.commanders[i], bridge)
            assert a.frame(cls, payload) == b.pack_fast(*built), (msgid, i)


def test_signing_timestamp_follows_the_clock_so_a_late_client_accepts_it():
    """A vehicle that has sent for minutes still signs with the current time: a client that
    connects now (a restarted agent, a fresh pymavlink stream table) accepts its frames. One
    increment per message alone fell ~1 s behind per second at telemetry rates, and pymavlink
    refuses a new stream's frames more than a minute older than its own clock."""
    key = bytes([9]) * 32
    now = [1_800_000_000.0]
    vehicle = LinkCodec(1, 1, key, clock=lambda: now[0])
    hb = M.MAVLink_heartbeat_message(2, 12, 157, 4, 3, 3)
    for _ in range(200 * 60 * 3):  # three minutes at 200 frames/s
        vehicle.pack_fast(type(hb), [0, 2, 12, 157, 4, 3])
        now[0] += 0.005
    ts = vehicle.mav.signing.timestamp
    assert abs(ts - (now[0] - 0.005 - 1420070400.0) * 1e5) < 10  # the last frame's instant
    late = LinkCodec(255, 190, key)  # its own clock: the wall clock
    late.mav.signing.timestamp = int((now[0] - 1420070400.0) * 1e5)
    for frame in (vehicle.pack_fast(type(hb), [0, 2, 12, 157, 4, 3]), vehicle.pack(hb)):
        assert [m.get_type() for m in late.decode(frame)] == ["HEARTBEAT"]
    # monotonic when the clock steps back (never reuses a timestamp)
    now[0] -= 100.0
    a = vehicle.mav.signing.timestamp
    vehicle.pack(hb)
    assert vehicle.mav.signing.timestamp == a + 1
