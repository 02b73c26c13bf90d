"""Payloads: sizes, round trips, validation, and fuzzing (any bytes -> message or PayloadError)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flockctl.errors import FrameError, PayloadError
from flockctl.transport.payloads import (
    MAX_PAYLOAD_BYTES,
    AgentState,
    Codec,
    Command,
    CommandKind,
    DatumMismatch,
    InitialPosition,
    Lifecycle,
    StartEpoch,
    StateDigest,
    SwarmMismatch,
)

TAG = 0x67426EA3
C3 = Codec("alpha", TAG, 3)
C2 = Codec("alpha", TAG, 2)

coord = st.floats(-99_000, 99_000, allow_nan=False)
vel = st.floats(-49, 49, allow_nan=False)


def flipped(data: bytes, flips) -> bytearray:
    """A copy of ``data`` with each (position, value) of ``flips`` written in (positions wrap)."""
    out = bytearray(data)
    for pos, value in flips:
        out[pos % len(out)] = value
    return out


def vec(dims, elem=coord):
    return st.tuples(*([elem] * dims))


def states(dims):
    return st.builds(
        AgentState,
        agent_id=st.integers(0, 0xFFFE),
        seq=st.integers(0, 2**32 - 1),
        t_s=st.floats(-1e9, 1e10, allow_nan=False),
        pos_enu_m=vec(dims),
        lifecycle=st.sampled_from(Lifecycle),
        ref_enu_m=st.none() | vec(dims),
    )


def messages(dims):
    return st.one_of(
        states(dims),
        st.builds(
            InitialPosition,
            agent_id=st.integers(0, 0xFFFE),
            epoch_id=st.integers(0, 2**32 - 1),
            pos0_enu_m=vec(dims),
        ),
        st.builds(
            StartEpoch,
            epoch_id=st.integers(0, 2**32 - 1),
            t0_unix_s=st.floats(1.0, 1e10),
            migration_vel_enu_m_s=st.none() | vec(dims, vel),
        ),
        st.builds(
            Command,
            kind=st.sampled_from([k for k in CommandKind if k not in (CommandKind.MIGRATE, CommandKind.GOTO)]),
            command_id=st.integers(0, 2**32 - 1),
            target=st.none() | st.integers(0, 0xFFFE),
            vel_enu_m_s=st.none() | vec(dims, vel),
        ),
        st.builds(
            Command,
            kind=st.just(CommandKind.MIGRATE),
            command_id=st.integers(0, 2**32 - 1),
            target=st.none() | st.integers(0, 0xFFFE),
            vel_enu_m_s=vec(dims, vel),
        ),
        st.builds(
            Command,
            kind=st.just(CommandKind.GOTO),
            command_id=st.integers(0, 2**32 - 1),
            target=st.none() | st.integers(0, 0xFFFE),
            goal_enu_m=vec(dims),
        ),
    )


def f32(values):
    return None if values is None else tuple(float(np.float32(v)) for v in values)


def assert_same(sent, got):
    """Equal up to the documented float32 rounding of state positions and velocities."""
    assert type(got) is type(sent)
    if isinstance(sent, AgentState):
        expect = AgentState(
            agent_id=sent.agent_id, seq=sent.seq, t_s=sent.t_s, pos_enu_m=f32(sent.pos_enu_m),
            lifecycle=sent.lifecycle, ref_enu_m=f32(sent.ref_enu_m),
        )
    elif isinstance(sent, StartEpoch):
        expect = StartEpoch(
            epoch_id=sent.epoch_id, t0_unix_s=sent.t0_unix_s,
            migration_vel_enu_m_s=f32(sent.migration_vel_enu_m_s),
        )
    elif isinstance(sent, Command):
        expect = Command(
            kind=sent.kind, command_id=sent.command_id, target=sent.target,
            vel_enu_m_s=f32(sent.vel_enu_m_s), goal_enu_m=f32(sent.goal_enu_m),
        )
    else:
        expect = sent
    assert got == expect


@settings(max_examples=300, deadline=None)
@given(msg=messages(3))
def test_round_trip_3d(msg):
    data = C3.encode(msg)
    assert len(data) <= 50
    assert_same(msg, C3.decode(data))


@settings(max_examples=150, deadline=None)
@given(msg=messages(2))
def test_round_trip_2d(msg):
    assert_same(msg, C2.decode(C2.encode(msg)))


def test_sizes_are_compact():
    s = AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(1, 2, 3), ref_enu_m=(1, 2, 3))
    assert len(C3.encode(s)) == 50 < 64
    assert len(C3.encode(AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(1, 2, 3)))) == 38
    assert len(C2.encode(AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(1, 2)))) == 34
    assert len(C3.encode(InitialPosition(agent_id=1, epoch_id=1, pos0_enu_m=(1, 2, 3)))) == 42
    assert len(C3.encode(StartEpoch(epoch_id=1, t0_unix_s=1e9))) == 24
    assert len(C3.encode(Command(kind=CommandKind.LAND, command_id=1))) == 18


def test_numpy_inputs_are_accepted():
    s = AgentState(agent_id=np.int64(4), seq=9, t_s=np.float64(2.5), pos_enu_m=np.array([1.0, 2.0, 3.0]))
    got = C3.decode(C3.encode(s))
    assert got.agent_id == 4 and got.pos_enu_m == (1.0, 2.0, 3.0)


@pytest.mark.parametrize(
    "bad",
    [
        AgentState(agent_id=1, seq=1, t_s=math.nan, pos_enu_m=(0, 0, 0)),
        AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(0, math.nan, 0)),
        AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(0, math.inf, 0)),
        AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(0, 0)),  # 2D on a 3D swarm
        AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(0, 2e5, 0)),  # out of range
        AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(0, 0, 0), ref_enu_m=(0, 0, math.nan)),
        AgentState(agent_id=0xFFFF, seq=1, t_s=1.0, pos_enu_m=(0, 0, 0)),
        AgentState(agent_id=-1, seq=1, t_s=1.0, pos_enu_m=(0, 0, 0)),
        AgentState(agent_id=1.5, seq=1, t_s=1.0, pos_enu_m=(0, 0, 0)),
        AgentState(agent_id=1, seq=2**32, t_s=1.0, pos_enu_m=(0, 0, 0)),
        AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(0, 0, 0), lifecycle=42),
        AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m="abc"),
        InitialPosition(agent_id=1, epoch_id=1, pos0_enu_m=(0, 0, math.nan)),
        StartEpoch(epoch_id=1, t0_unix_s=-5.0),
        StartEpoch(epoch_id=1, t0_unix_s=1e9, migration_vel_enu_m_s=(100.0, 0, 0)),
        Command(kind=CommandKind.MIGRATE, command_id=1),  # no velocity
        Command(kind=CommandKind.GOTO, command_id=1),  # no goal
        Command(kind=CommandKind.GOTO, command_id=1, goal_enu_m=(1, 2, 0), vel_enu_m_s=(1, 0, 0)),
        Command(kind=CommandKind.MIGRATE, command_id=1, vel_enu_m_s=(1, 0, 0), goal_enu_m=(1, 2, 0)),
        Command(kind=CommandKind.GOTO, command_id=1, goal_enu_m=(2e5, 0, 0)),  # out of range
        Command(kind=99, command_id=1),
        Command(kind=CommandKind.HOLD, command_id=1, target=0xFFFF),
        "not a message",
    ],
)
def test_encode_rejects_invalid_messages(bad):
    with pytest.raises(PayloadError):
        C3.encode(bad)


def _state_bytes(**over):
    s = AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(1, 2, 3))
    return bytearray(C3.encode(s))


def test_decode_rejects_wrong_version_kind_flags_length():
    good = _state_bytes()
    for offset, value in [(0, 2), (1, 9), (2, 0x81), (3, 200)]:
        bad = bytearray(good)
        bad[offset] = value
        with pytest.raises(PayloadError):
            C3.decode(bytes(bad))
    with pytest.raises(PayloadError, match="expected"):
        C3.decode(bytes(good) + b"\0")
    with pytest.raises(PayloadError, match="shorter"):
        C3.decode(bytes(good[:5]))
    with pytest.raises(PayloadError, match="exceeds"):
        C3.decode(bytes(MAX_PAYLOAD_BYTES + 1))
    with pytest.raises(PayloadError, match="2D payload on a 3D"):
        C3.decode(C2.encode(AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(1, 2))))


def test_decode_rejects_nan_written_on_the_wire():
    good = _state_bytes()
    bad = bytearray(good)
    struct.pack_into("<f", bad, 12 + 14, math.nan)  # pos x
    with pytest.raises(PayloadError, match="not finite"):
        C3.decode(bytes(bad))
    bad = bytearray(good)
    struct.pack_into("<d", bad, 12 + 6, math.inf)  # t_s
    with pytest.raises(PayloadError, match="t_s"):
        C3.decode(bytes(bad))


def test_datum_and_swarm_mismatch_are_named():
    data = Codec("alpha", TAG ^ 1, 3).encode(AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(1, 2, 3)))
    with pytest.raises(DatumMismatch) as info:
        C3.decode(data)
    assert isinstance(info.value, PayloadError) and isinstance(info.value, FrameError)
    assert info.value.expected == TAG and info.value.got == TAG ^ 1
    assert "datum" in str(info.value)
    data = Codec("beta", TAG, 3).encode(AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(1, 2, 3)))
    with pytest.raises(SwarmMismatch):
        C3.decode(data)


def test_bad_codec_config():
    with pytest.raises(PayloadError):
        Codec("a", TAG, 4)
    with pytest.raises(PayloadError):
        Codec("a", -1, 3)


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=200))
def test_fuzz_any_bytes_decode_or_payload_error(data):
    try:
        msg = C3.decode(data)
    except PayloadError:
        return
    # Whatever decodes is a valid message: it re-encodes to the very same bytes.
    assert C3.encode(msg) == data


@settings(max_examples=1500, deadline=None)
@given(msg=messages(3), flips=st.lists(st.tuples(st.integers(0, 63), st.integers(0, 255)), min_size=1, max_size=4))
def test_fuzz_mutated_valid_payloads(msg, flips):
    data = flipped(C3.encode(msg), flips)
    try:
        got = C3.decode(bytes(data))
    except PayloadError:
        return
    assert C3.encode(got) == bytes(data)


@settings(max_examples=300, deadline=None)
@given(prefix=st.binary(min_size=0, max_size=12), rest=st.binary(max_size=60))
def test_fuzz_valid_header_garbage_body(prefix, rest):
    header = bytearray(C3.encode(Command(kind=CommandKind.LAND, command_id=1))[:12])
    header[: len(prefix)] = prefix
    try:
        C3.decode(bytes(header[:12]) + rest)
    except PayloadError:
        pass


def test_decode_non_bytes_is_payload_error():
    for junk in (None, 12, object()):
        with pytest.raises(PayloadError):
            C3.decode(junk)  # type: ignore[arg-type]


@settings(max_examples=300, deadline=None)
@given(msg=states(3), flips=st.lists(st.tuples(st.integers(0, 63), st.integers(0, 255)), max_size=3))
def test_state_fast_path_agrees_with_checking_path(msg, flips):
    """bytes take a fast path; bytearray and list-typed fields take the checking path."""
    fast = C3.encode(msg)
    slow = C3.encode(AgentState(
        agent_id=msg.agent_id, seq=msg.seq, t_s=msg.t_s, pos_enu_m=list(msg.pos_enu_m),
        lifecycle=msg.lifecycle, ref_enu_m=None if msg.ref_enu_m is None else list(msg.ref_enu_m),
    ))
    assert fast == slow
    data = flipped(fast, flips)
    try:
        via_slow = C3.decode(bytearray(data))
    except PayloadError:
        via_slow = None
    try:
        via_fast = C3.decode(bytes(data))
    except PayloadError:
        via_fast = None
    assert via_fast == via_slow


def digests(dims):
    return st.builds(
        StateDigest,
        seq=st.integers(0, 2**32 - 1),
        states=st.lists(states(dims), max_size=20, unique_by=lambda s: s.agent_id).map(tuple),
    )


@settings(max_examples=200, deadline=None)
@given(d=digests(3), flips=st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 255)), max_size=3))
def test_digest_round_trip_and_mutations(d, flips):
    data = C3.encode(d)
    got = C3.decode(data)
    assert isinstance(got, StateDigest) and got.seq == d.seq and len(got.states) == len(d.states)
    for sent, back in zip(d.states, got.states):
        assert_same(sent, back)
    assert C3.encode(got) == data
    bad = flipped(data, flips)
    try:
        again = C3.decode(bytes(bad))
    except PayloadError:
        return
    assert C3.encode(again) == bytes(bad)


@settings(max_examples=200, deadline=None)
@given(d3=digests(3), d2=digests(2))
def test_digest_of_plain_states_packs_their_wire_fields_as_the_checking_path_does(d3, d2):
    """A digest entry of a plain-typed state is sliced from the state's own wire bytes; the same
    states with numpy coordinates go through encode, decode and pack: the same bytes."""
    for codec, d in ((C3, d3), (C2, d2)):
        slow = StateDigest(seq=d.seq, states=tuple(
            AgentState(agent_id=s.agent_id, seq=s.seq, t_s=s.t_s, lifecycle=s.lifecycle,
                       pos_enu_m=tuple(np.float64(x) for x in s.pos_enu_m),
                       ref_enu_m=None if s.ref_enu_m is None else tuple(np.float64(x) for x in s.ref_enu_m))
            for s in d.states))
        assert codec.encode(d) == codec.encode(slow)


@settings(max_examples=100, deadline=None)
@given(d=digests(3), flips=st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 255)), min_size=1, max_size=3))
def test_a_digest_decoded_again_from_other_bytes_objects_is_the_same_digest(d, flips):
    """The digest memo (several hosted buses receive the same digest): each bus's own copy of the
    bytes decodes to what a fresh decode gives, another swarm's or datum's codec still refuses the
    bytes, a mutated copy is decoded (or refused) on its own, and the memo stays bounded."""
    data = C3.encode(d)
    first = C3.decode(bytes(bytearray(data)))
    fresh = C3._decode_digest(memoryview(data)[12:], 3, False)
    for copy in (bytes(bytearray(data)), memoryview(data), bytearray(data)):
        again = C3.decode(copy)
        assert again == first == fresh
    with pytest.raises(SwarmMismatch):
        Codec("beta", TAG, 3).decode(bytes(bytearray(data)))
    with pytest.raises(DatumMismatch):
        Codec("alpha", TAG ^ 1, 3).decode(bytes(bytearray(data)))
    bad = flipped(data, flips)
    try:
        other = C3.decode(bytes(bad))
    except PayloadError:
        with pytest.raises(PayloadError):
            C3.decode(bytes(bad))  # a refused digest is refused again, never remembered
        return
    assert C3.encode(other) == bytes(bad)
    assert (repr(other) == repr(first)) == (bytes(bad) == data)  # repr: -0.0 == 0.0, yet its own bytes


def test_a_digest_entry_without_a_reference_has_zero_bytes_there():
    """The unused reference slot of an entry is the encoder's zeros, byte for byte: a -0.0 there
    (equal to 0.0 as a float) is refused, so every accepted digest re-encodes to its own bytes."""
    d = StateDigest(seq=1, states=(AgentState(agent_id=2, seq=3, t_s=1.0, pos_enu_m=(0.0, 1.0, 2.0),
                                              lifecycle=Lifecycle.FLOCKING),))
    data = C3.encode(d)
    assert C3.decode(data) == d
    bad = bytearray(data)
    bad[-1] = 0x80  # the last reference float: -0.0
    with pytest.raises(PayloadError, match="reference values without the reference flag"):
        C3.decode(bytes(bad))
    bad = bytearray(data)
    bad[-21] = 0x80  # the first position float's sign: -0.0 is a position like any other
    assert C3.encode(C3.decode(bytes(bad))) == bytes(bad)


def test_the_digest_memo_is_bounded():
    from flockctl.transport import payloads

    one = AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(1.0, 2.0, 3.0))
    for seq in range(200):
        C3.decode(C3.encode(StateDigest(seq=seq, states=(one,))))
        assert len(payloads._DIGEST_MEMO) <= payloads._DIGEST_MEMO_SIZE
    assert C3.decode(C3.encode(StateDigest(seq=5, states=(one,)))).seq == 5


def test_digest_limits():
    one = AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(1, 2, 3))
    with pytest.raises(PayloadError, match="two states"):
        C3.encode(StateDigest(seq=1, states=(one, one)))
    with pytest.raises(PayloadError):
        C3.encode(StateDigest(seq=1, states=(AgentState(agent_id=1, seq=1, t_s=1.0, pos_enu_m=(1, 2)),)))
    big = StateDigest(seq=1, states=tuple(
        AgentState(agent_id=i, seq=1, t_s=1.0, pos_enu_m=(1, 2, 3), ref_enu_m=(1, 2, 3)) for i in range(512)))
    data = C3.encode(big)
    assert len(C3.decode(data).states) == 512
    assert len(C3.encode(StateDigest(seq=1, states=tuple(big.states[:50])))) == 18 + 50 * 40
    with pytest.raises(PayloadError):
        C3.encode(StateDigest(seq=1, states=big.states + (AgentState(agent_id=600, seq=1, t_s=1.0, pos_enu_m=(1, 2, 3)),)))
    with pytest.raises(PayloadError, match="exceeds"):
        C3.decode(data + bytes(40))


def test_goto_carries_a_far_goal_and_needs_it_on_decode():
    """GOTO's goal is a position (range MAX_ABS_POS_M, not a velocity's 50 m/s) in the vector
    slot; a GOTO payload without the vector is rejected."""
    cmd = Command(kind=CommandKind.GOTO, command_id=7, goal_enu_m=(60.0, -1234.5, 0.0))
    got = C3.decode(C3.encode(cmd))
    assert got.goal_enu_m == (60.0, -1234.5, 0.0) and got.vel_enu_m_s is None
    hold = bytearray(C3.encode(Command(kind=CommandKind.HOLD, command_id=7)))
    hold[3] = int(CommandKind.GOTO)  # the aux byte: a GOTO without its vector
    with pytest.raises(PayloadError):
        C3.decode(bytes(hold))


# Values a position slot can hold on the wire (float32): any float, the range's edges, NaN, inf.
def _wire_float(lim: float):
    edge = float(np.float32(lim))
    return st.one_of(
        st.floats(width=32, allow_nan=True, allow_infinity=True),
        st.sampled_from([edge, -edge, float(np.nextafter(np.float32(edge), np.float32(np.inf))),
                         math.nan, math.inf, -math.inf, 0.0, -0.0]),
    )


def _in_range(xs, lim):
    """The per-value rule the decoders implement (the generator they used before min/max/sum)."""
    return all(-lim <= x <= lim for x in xs)


@settings(max_examples=400, deadline=None)
@given(data=st.data())
def test_position_range_rule_of_both_decoders_is_the_per_value_rule(data):
    """The state's fast path and the digest's entries check all values with min / max / sum (a
    NaN anywhere makes the sum NaN); accepted exactly when every value is finite and within
    MAX_ABS_POS_M, wherever the NaN, the infinity or the edge value sits."""
    from flockctl.transport.payloads import MAX_ABS_POS_M as lim

    xs = data.draw(st.lists(_wire_float(lim), min_size=6, max_size=6))
    good = AgentState(agent_id=3, seq=9, t_s=1.0, pos_enu_m=(1.0, 2.0, 3.0), ref_enu_m=(4.0, 5.0, 6.0))
    wire = bytearray(C3.encode(good))
    struct.pack_into("<6f", wire, 12 + 14, *xs)  # header, then agent id, seq, t_s
    back = [float(x) for x in struct.unpack_from("<6f", wire, 12 + 14)]
    try:
        st_ok = C3.decode(bytes(wire)).pos_enu_m == tuple(back[:3])
    except PayloadError:
        st_ok = False
    assert st_ok == _in_range(back, lim)

    digest = bytearray(C3.encode(StateDigest(seq=1, states=(good,))))
    struct.pack_into("<6f", digest, 18 + 16, *xs)  # header + digest head; entry's id .. flags
    try:
        dg_ok = C3.decode(bytes(digest)).states[0].ref_enu_m == tuple(back[3:])
    except PayloadError:
        dg_ok = False
    assert dg_ok == _in_range(back, lim)
    digest[18 + 15] = 0  # no reference flag: the reference slots must then be zeros (+0.0, bytewise)
    try:
        C3.decode(bytes(digest))
        no_ref_ok = True
    except PayloadError:
        no_ref_ok = False
    assert no_ref_ok == (_in_range(back, lim) and all(x == 0.0 and math.copysign(1.0, x) > 0 for x in back[3:]))
