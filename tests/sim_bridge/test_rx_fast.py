"""The fast receive path (``LinkCodec.decode`` without pymavlink's parser) returns exactly what
pymavlink's parser returns, and leaves the parser in the same state, for valid, malformed, split,
signed and unknown input (seeded, deterministic)."""

from __future__ import annotations

import math
import random
import struct
from typing import Any

import pytest
import reference_impl as ref

from sim_bridge.codec import LinkCodec, crc_mcrf4xx
from sim_bridge.codec import mavlink2 as M

_STATE = ("buf", "buf_index", "expected_length", "total_bytes_received",
          "total_packets_received", "total_receive_errors", "have_prefix_error")


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return struct.pack("<d", a) == struct.pack("<d", b)  # NaN payloads too
    if isinstance(a, M.MAVLink_header):
        return type(b) is M.MAVLink_header and vars(a) == vars(b)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def _assert_same_messages(got: list, want: list) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert type(g) is type(w)
        vg, vw = vars(g), vars(w)
        assert vg.keys() == vw.keys()
        for key in vw:
            assert _same(vg[key], vw[key]), (w.get_type(), key, vg[key], vw[key])


def _floats(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.05:
        return math.nan
    if r < 0.08:
        return rng.choice([math.inf, -math.inf])
    if r < 0.3:
        return 0.0
    return rng.uniform(-1e3, 1e3)


def _message(rng: random.Random) -> Any:
    f = lambda: _floats(rng)  # noqa: E731
    kind = rng.randrange(9)
    if kind <= 2:
        return M.MAVLink_set_position_target_local_ned_message(
            rng.randrange(2**32), rng.choice([1, 0, 7]), rng.choice([1, 0, 2]),
            rng.choice([1, 8, 9]),
            rng.choice([0x0DC7, 0x09C7, 0x0DF8, 0, 0xFFFF, rng.randrange(2**16)]),
            f(), f(), f(), f(), f(), f(), f(), f(), f(), f(), f())
    if kind == 3:
        return M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    if kind == 4:
        return M.MAVLink_command_long_message(1, 1, rng.choice([511, 400, 176, 22]), 0,
                                              f(), f(), f(), f(), f(), f(), f())
    if kind == 5:
        return M.MAVLink_set_position_target_global_int_message(
            rng.randrange(2**32), 1, 1, rng.choice([5, 6, 11]), 0x0DF8,
            rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31), f(), f(), f(), f(),
            f(), f(), f(), f(), f())
    if kind == 6:  # an array/string field: always pymavlink's path
        return M.MAVLink_param_request_read_message(1, 1, b"MPC_XY_VEL_MAX", -1)
    if kind == 7:  # an extension field (mission_type)
        return M.MAVLink_mission_request_list_message(1, 1, rng.randrange(3))
    return M.MAVLink_timesync_message(rng.randrange(2**40), rng.randrange(2**40))


def _datagram(rng: random.Random, sender: LinkCodec, signer: LinkCodec, v1: Any) -> bytes:
    frames = []
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        r = rng.random()
        if r < 0.05:
            frames.append(signer.pack(_message(rng)))
        elif r < 0.08:
            frames.append(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(v1))
        else:
            frames.append(sender.pack(_message(rng)))
    data = bytearray(b"".join(frames))
    r = rng.random()
    if r < 0.06:
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)  # a bit error
    elif r < 0.09:
        data = data[: rng.randrange(len(data))]  # truncated
    elif r < 0.11:
        data = bytearray(b"junk") + data
    elif r < 0.13:  # an unknown message id with a plausible frame
        data = bytearray(data[:7]) + bytes([0x60, 0xEA, 0]) + data[10:]
    elif r < 0.15:
        data[2] = 0x02  # unknown incompat flag
    elif r < 0.17 and len(frames) == 1 and data[0] == 0xFD and not data[2]:
        data[3] = 0x01  # a compat flag (kept in the header), the CRC made valid again
        extra = M.mavlink_map[data[7] | data[8] << 8 | data[9] << 16].crc_extra
        data[-2:] = struct.pack("<H", crc_mcrf4xx(bytes(data[1:-2]) + bytes((extra,))))
    return bytes(data)


@pytest.mark.parametrize("seed", range(6))
def test_fast_decode_equals_pymavlink_parser(seed: int) -> None:
    rng = random.Random(seed)
    sender = LinkCodec(250, 191)
    signer = LinkCodec(250, 191, bytes(range(32)))
    v1 = M.MAVLink(None, 250, 191)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    fast, slow = LinkCodec(1, 1), LinkCodec(1, 1)
    pending = b""
    for _ in range(1500):
        data = _datagram(rng, sender, signer, v1)
        if rng.random() < 0.05:  # a frame split over two datagrams
            cut = rng.randrange(1, max(len(data), 2))
            data, pending = pending + data[:cut], data[cut:]
        elif pending:
            data, pending = pending + data, b""
        got, want = fast.decode(data), ref.decode(slow, data)
        _assert_same_messages(got, want)
        assert fast.rx_bad == slow.rx_bad
        for name in _STATE:
            assert getattr(fast.mav, name) == getattr(slow.mav, name), name


def test_fast_path_takes_the_agents_traffic() -> None:
    """The hot frames never reach pymavlink's parser (the point of the fast path)."""
    sender = LinkCodec(250, 191)
    rx = LinkCodec(1, 1)
    sp = M.MAVLink_set_position_target_local_ned_message(
        10, 1, 1, 1, 0x0DC7, 0, 0, 0, 0.5, -0.2, 0.0, 0, 0, 0, 0, 0)
    hb = M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    for msg in (sp, hb):
        assert rx._decode_fast(sender.pack(msg)) is not None
    assert rx._decode_fast(sender.pack(sp) + sender.pack(hb)) is not None
    assert rx._decode_fast(sender.pack(sp)[:-1]) is None  # partial: pymavlink's
    signed = LinkCodec(1, 1, bytes(32))
    assert signed._decode_fast(sender.pack(sp)) is None  # a verifying link: pymavlink's
