"""Bus payloads: typed messages (msgspec Structs) and their versioned, fixed binary layout.

The messages are frozen ``msgspec.Struct`` types. On the wire each is a fixed little-endian
layout (``struct``), chosen over msgpack because msgpack spends 9 bytes on every float: a 3D
state with its reference position is 50 bytes here instead of 120 (msgspec msgpack of the same
Struct). Layout (version 1)::

    header, 12 bytes, every message:
        u8  version      = 1 (PAYLOAD_VERSION)
        u8  kind         MessageKind: 1 state, 2 initial, 3 epoch, 4 command, 5 digest, 6 ack
        u8  flags        bit0: 3D (else 2D); bit1: optional vector present; other bits 0
        u8  aux          state: Lifecycle; command: CommandKind; else 0
        u32 swarm_tag    CRC-32 of the swarm name (swarm_tag())
        u32 datum_tag    Datum.tag of the shared frame's datum
    STATE    u16 agent_id, u32 seq, f64 t_s, f32 pos_enu_m[d], (f32 ref_enu_m[d])
    INITIAL  u16 agent_id, u32 epoch_id, f64 pos0_enu_m[d]
    EPOCH    u32 epoch_id, f64 t0_unix_s, (f32 migration_vel_enu_m_s[d])
    COMMAND  u16 target (0xFFFF = all), u32 command_id, (f32 vel_enu_m_s[d]; GOTO: f32 goal_enu_m[d])
    ACK      u16 agent_id, u32 command_id
    DIGEST   u32 seq, u16 count, count x (u16 agent_id, u32 seq, f64 t_s, u8 lifecycle,
             u8 has_ref, f32 pos_enu_m[d], f32 ref_enu_m[d] (zeros without a reference))

Sizes (bytes): state 34 (2D) / 38 (3D), with reference 42 / 50; initial 34 / 42;
epoch 24, with velocity 32 / 36; command 18, with velocity 26 / 30; ack 18; digest 18 + 32 n / 40 n.
Every payload is at most MAX_PAYLOAD_BYTES (128) except a digest (MAX_DIGEST_BYTES).

Positions in a state are float32 (resolution under 8 mm anywhere within the 100 km range
allowed, ~0.06 mm within 1 km); ``p(0)`` and time stamps are float64. A decoded state is thus
equal to the sent one up to float32 rounding.

Decoding (:meth:`Codec.decode`) validates everything and raises
:class:`~flockctl.errors.PayloadError` on anything else: garbage, wrong version or length,
unknown kind/flag/enum, wrong dimension, non-finite or out-of-range numbers, another swarm
(:class:`SwarmMismatch`) or another datum (:class:`DatumMismatch`, also a ``FrameError``). It
never raises any other exception. Velocity is never part of an agent's state.
"""

from __future__ import annotations

import enum
import math
import operator
import struct
import zlib
from dataclasses import dataclass, field
from typing import Final, TypeAlias

import msgspec

from flockctl.errors import FrameError, PayloadError

__all__ = [
    "PAYLOAD_VERSION",
    "MAX_PAYLOAD_BYTES",
    "MAX_ABS_POS_M",
    "MAX_ABS_VEL_M_S",
    "MAX_AGENT_ID",
    "MessageKind",
    "Lifecycle",
    "CommandKind",
    "AgentState",
    "InitialPosition",
    "StartEpoch",
    "Command",
    "CommandAck",
    "StateDigest",
    "MAX_DIGEST_STATES",
    "MAX_DIGEST_BYTES",
    "Message",
    "Codec",
    "DatumMismatch",
    "SwarmMismatch",
    "swarm_tag",
    "kind_of",
    "new_command_id",
]

PAYLOAD_VERSION: Final = 1
#: Anything longer is rejected before parsing (a digest: MAX_DIGEST_BYTES).
MAX_PAYLOAD_BYTES: Final = 128
#: Most states in one StateDigest.
MAX_DIGEST_STATES: Final = 512
#: Largest coordinate accepted in the shared frame, metres (a swarm spans far less).
MAX_ABS_POS_M: Final = 100_000.0
#: Largest velocity component accepted (migration velocities), m/s.
MAX_ABS_VEL_M_S: Final = 50.0
#: Largest agent id; 0xFFFF is reserved for "all" in a command's target.
MAX_AGENT_ID: Final = 0xFFFE
#: Largest |time stamp| accepted, seconds (UNIX time is ~1.8e9 in 2027).
MAX_ABS_TIME_S: Final = 1e10

_TARGET_ALL: Final = 0xFFFF
_FLAG_3D: Final = 0x01
_FLAG_VEC: Final = 0x02

_HEADER = struct.Struct("<BBBBII")
# Whole-message layouts of a state, for the fast path: dims -> total length -> (Struct, has_ref).
_STATE_FAST: dict[int, dict[int, tuple[struct.Struct, bool]]] = {
    d: {
        s.size: (s, has_ref)
        for has_ref in (False, True)
        for s in [struct.Struct(f"<BBBBIIHId{d * (2 if has_ref else 1)}f")]
    }
    for d in (2, 3)
}
_STATE = struct.Struct("<HId")
_INITIAL = struct.Struct("<HI")
_EPOCH = struct.Struct("<Id")
_COMMAND = struct.Struct("<HI")
_ACK = struct.Struct("<HI")
_DIGEST = struct.Struct("<IH")
_DIGEST_ENTRY = {d: struct.Struct(f"<HIdBB{2 * d}f") for d in (2, 3)}
MAX_DIGEST_BYTES: Final = _HEADER.size + _DIGEST.size + MAX_DIGEST_STATES * _DIGEST_ENTRY[3].size


class MessageKind(enum.IntEnum):
    """Kind byte of a payload."""

    STATE = 1
    INITIAL = 2
    EPOCH = 3
    COMMAND = 4
    DIGEST = 5
    ACK = 6


class Lifecycle(enum.IntEnum):
    """An agent's lifecycle state, as published in its AgentState."""

    IDLE = 0
    ARMING = 1
    TAKEOFF = 2
    READY = 3
    FLOCKING = 4
    HOLD = 5
    LANDING = 6
    LANDED = 7
    FAULT = 8
    RTL = 9


class CommandKind(enum.IntEnum):
    """Ground-station command kinds."""

    START = 1
    HOLD = 2
    LAND = 3
    RTL = 4
    KILL = 5
    RESUME = 6
    MIGRATE = 7
    GOTO = 8  # bring the flock's centroid to goal_enu_m and stop there


Vec: TypeAlias = tuple[float, ...]


class AgentState(msgspec.Struct, frozen=True, kw_only=True):
    """One agent's published state. Never carries a velocity.

    Attributes:
        agent_id: 0..MAX_AGENT_ID.
        seq: sequence number, u32, incremented per publish (wraps).
        t_s: time stamp, seconds of the swarm clock (float64).
        pos_enu_m: measured position in the shared ENU frame, (2,) or (3,), metres.
        lifecycle: the agent's lifecycle state.
        ref_enu_m: the law's reference position (same frame and dims), if it has one.
    """

    agent_id: int
    seq: int
    t_s: float
    pos_enu_m: Vec
    lifecycle: Lifecycle = Lifecycle.IDLE
    ref_enu_m: Vec | None = None


class InitialPosition(msgspec.Struct, frozen=True, kw_only=True):
    """Agent ``agent_id``'s position ``p(0)`` at the start of epoch ``epoch_id`` (ENU, m)."""

    agent_id: int
    epoch_id: int
    pos0_enu_m: Vec


class StartEpoch(msgspec.Struct, frozen=True, kw_only=True):
    """The flock's common ``t = 0``: epoch ``epoch_id`` starts at UNIX time ``t0_unix_s``.

    ``migration_vel_enu_m_s``: optional common velocity of the flock's frame, m/s.
    """

    epoch_id: int
    t0_unix_s: float
    migration_vel_enu_m_s: Vec | None = None


class Command(msgspec.Struct, frozen=True, kw_only=True):
    """A ground-station command.

    Attributes:
        kind: what to do.
        command_id: u32 chosen by the issuer; a bus delivers each id once (resends are de-duplicated).
        target: an agent id, or None for every agent.
        vel_enu_m_s: argument of MIGRATE (required there) and optionally of START, m/s.
        goal_enu_m: argument of GOTO (required there, and only there): a point of the shared
            frame, m (on the wire in the optional vector, float32).
    """

    kind: CommandKind
    command_id: int
    target: int | None = None
    vel_enu_m_s: Vec | None = None
    goal_enu_m: Vec | None = None

    def applies_to(self, agent_id: int | None) -> bool:
        """True if this command is meant for ``agent_id`` (an observer, None, sees all)."""
        return self.target is None or agent_id is None or self.target == agent_id


class CommandAck(msgspec.Struct, frozen=True, kw_only=True):
    """Agent ``agent_id`` received command ``command_id`` (checked, addressed to it): what the
    ground station re-sends a command until it has from every target. Sent by the agent's bus
    for a new command and for each fresh transmission of a known one (not for a peer's repeat
    or a replay: their trailer time is not newer than the one acknowledged)."""

    agent_id: int
    command_id: int


class StateDigest(msgspec.Struct, frozen=True, kw_only=True):
    """The states a relay received during one period, in one payload (large swarms).

    Attributes:
        seq: the relay's digest sequence number, u32.
        states: at most MAX_DIGEST_STATES states, one per agent id, each as its agent sent it.
    """

    seq: int
    states: tuple[AgentState, ...]


Message: TypeAlias = AgentState | InitialPosition | StartEpoch | Command | StateDigest | CommandAck

_LIFECYCLE_BY_VALUE: dict[int, Lifecycle] = {int(v): v for v in Lifecycle}
#: Digests decoded lately, by their bytes (valid ones only): the decode's work is done once per
#: process however many of its buses receive the same digest. A few periods' worth.
_DIGEST_MEMO: dict[bytes, StateDigest] = {}
_DIGEST_MEMO_SIZE: Final = 8
_NUMBER_TYPES = (int, float)

_KIND_OF: dict[type, MessageKind] = {
    AgentState: MessageKind.STATE,
    InitialPosition: MessageKind.INITIAL,
    StartEpoch: MessageKind.EPOCH,
    Command: MessageKind.COMMAND,
    StateDigest: MessageKind.DIGEST,
    CommandAck: MessageKind.ACK,
}


def kind_of(msg: Message) -> MessageKind:
    """The MessageKind of a message object (raises PayloadError for anything else)."""
    try:
        return _KIND_OF[type(msg)]
    except KeyError:
        raise PayloadError(f"not a bus message: {type(msg).__name__}") from None


class DatumMismatch(PayloadError, FrameError):
    """A payload was produced about another datum than ours."""

    def __init__(self, expected: int, got: int):
        self.expected = expected
        self.got = got
        super().__init__(
            f"datum tag 0x{got:08x} differs from this swarm's 0x{expected:08x}: "
            "the sender uses another geodetic datum (check the swarm config's datum)"
        )


class SwarmMismatch(PayloadError):
    """A payload names another swarm than ours."""

    def __init__(self, expected: int, got: int):
        self.expected = expected
        self.got = got
        super().__init__(f"swarm tag 0x{got:08x} differs from this swarm's 0x{expected:08x}")


def new_command_id() -> int:
    """A fresh u32 command id for a ground station: milliseconds of UNIX time, mod 2**32.

    Unique across restarts of the issuer (it wraps after ~49 days, far beyond the
    de-duplication window); resending a command must reuse its id.
    """
    from flockctl import clock

    return int(clock.now() * 1000.0) & 0xFFFFFFFF  # the swarm clock: a lockstep run's is virtual


def swarm_tag(swarm: str) -> int:
    """Stable u32 tag of a swarm name (CRC-32 of its UTF-8 bytes)."""
    return zlib.crc32(swarm.encode("utf-8")) & 0xFFFFFFFF


def _check_real(name: str, value: object, limit: float) -> float:
    if isinstance(value, bool):
        raise PayloadError(f"{name} must be a number, got a bool")
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise PayloadError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise PayloadError(f"{name} is not finite ({x})")
    if abs(x) > limit:
        raise PayloadError(f"{name} = {x} is out of range (|x| <= {limit:g})")
    return x


def _check_int(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool):
        raise PayloadError(f"{name} must be an integer, got a bool")
    try:
        v = operator.index(value)  # int, IntEnum, numpy integers; not floats
    except TypeError:
        raise PayloadError(f"{name} must be an integer, got {value!r}") from None
    if not lo <= v <= hi:
        raise PayloadError(f"{name} = {v} is out of range [{lo}, {hi}]")
    return v


def _check_vec(name: str, value: object, dims: int, limit: float) -> tuple[float, ...]:
    try:
        items = list(value)  # type: ignore[call-overload]
    except TypeError:
        raise PayloadError(f"{name} must be a sequence of {dims} numbers") from None
    if len(items) != dims:
        raise PayloadError(f"{name} has {len(items)} components, this swarm uses {dims}")
    return tuple(_check_real(f"{name}[{k}]", v, limit) for k, v in enumerate(items))


def _all_within(xs: tuple[float, ...], lim: float) -> bool:
    """Every value finite and within +-lim: ``all(-lim <= x <= lim for x in xs)`` in three C
    calls (a decoded value per state and digest entry). A NaN makes the sum NaN (min and max
    may skip it); an infinity fails the range."""
    total = sum(xs)
    return -lim <= min(xs) and max(xs) <= lim and total == total


@dataclass(frozen=True, slots=True)
class Codec:
    """Encoder/decoder bound to one swarm, one datum and one dimension.

    Args:
        swarm: swarm name (its tag goes in every header).
        datum_tag: ``Datum.tag`` of the swarm's datum.
        dims: 2 or 3, the dimension of every position and velocity on this swarm's bus.

    ``encode`` raises PayloadError on an invalid message (NaN, range, dims); ``decode`` raises
    PayloadError (or its subclasses DatumMismatch / SwarmMismatch) on any bad payload and
    nothing else. Both are pure and thread-safe.
    """

    swarm: str
    datum_tag: int
    dims: int = 3
    _swarm_tag: int = field(init=False, repr=False, compare=False, default=0)

    def __post_init__(self) -> None:
        if self.dims not in (2, 3):
            raise PayloadError(f"dims must be 2 or 3, got {self.dims!r}")
        if not isinstance(self.datum_tag, int) or not 0 <= self.datum_tag <= 0xFFFFFFFF:
            raise PayloadError(f"datum_tag must be a u32, got {self.datum_tag!r}")
        if not isinstance(self.swarm, str):
            raise PayloadError(f"swarm must be a string, got {self.swarm!r}")
        object.__setattr__(self, "_swarm_tag", swarm_tag(self.swarm))

    @property
    def swarm_tag(self) -> int:
        return self._swarm_tag

    # ------------------------------------------------------------------ encode
    def _header(self, kind: MessageKind, has_vec: bool, aux: int) -> bytes:
        flags = (_FLAG_3D if self.dims == 3 else 0) | (_FLAG_VEC if has_vec else 0)
        return _HEADER.pack(PAYLOAD_VERSION, kind, flags, aux, self.swarm_tag, self.datum_tag)

    def encode(self, msg: Message) -> bytes:
        """Message -> bytes. Raises PayloadError if the message is invalid."""
        d = self.dims
        if type(msg) is AgentState:
            fast = self._encode_state_fast(msg)
            if fast is not None:
                return fast
        if isinstance(msg, AgentState):
            aid = _check_int("agent_id", msg.agent_id, 0, MAX_AGENT_ID)
            seq = _check_int("seq", msg.seq, 0, 0xFFFFFFFF)
            t = _check_real("t_s", msg.t_s, MAX_ABS_TIME_S)
            life = _check_int("lifecycle", msg.lifecycle, 0, 255)
            if life not in Lifecycle._value2member_map_:
                raise PayloadError(f"unknown lifecycle {life}")
            pos = _check_vec("pos_enu_m", msg.pos_enu_m, d, MAX_ABS_POS_M)
            has_ref = msg.ref_enu_m is not None
            ref = _check_vec("ref_enu_m", msg.ref_enu_m, d, MAX_ABS_POS_M) if has_ref else ()
            fmt = f"<{d * (2 if has_ref else 1)}f"
            return (
                self._header(MessageKind.STATE, has_ref, life)
                + _STATE.pack(aid, seq, t)
                + struct.pack(fmt, *pos, *ref)
            )
        if isinstance(msg, InitialPosition):
            aid = _check_int("agent_id", msg.agent_id, 0, MAX_AGENT_ID)
            epoch = _check_int("epoch_id", msg.epoch_id, 0, 0xFFFFFFFF)
            pos0 = _check_vec("pos0_enu_m", msg.pos0_enu_m, d, MAX_ABS_POS_M)
            return (
                self._header(MessageKind.INITIAL, False, 0)
                + _INITIAL.pack(aid, epoch)
                + struct.pack(f"<{d}d", *pos0)
            )
        if isinstance(msg, StartEpoch):
            epoch = _check_int("epoch_id", msg.epoch_id, 0, 0xFFFFFFFF)
            t0 = _check_real("t0_unix_s", msg.t0_unix_s, MAX_ABS_TIME_S)
            if t0 <= 0.0:
                raise PayloadError(f"t0_unix_s must be a positive UNIX time, got {t0}")
            vel = msg.migration_vel_enu_m_s
            has_vel = vel is not None
            v = _check_vec("migration_vel_enu_m_s", vel, d, MAX_ABS_VEL_M_S) if has_vel else ()
            return (
                self._header(MessageKind.EPOCH, has_vel, 0)
                + _EPOCH.pack(epoch, t0)
                + struct.pack(f"<{len(v)}f", *v)
            )
        if isinstance(msg, Command):
            kind = _check_int("kind", msg.kind, 0, 255)
            if kind not in CommandKind._value2member_map_:
                raise PayloadError(f"unknown command kind {kind}")
            cid = _check_int("command_id", msg.command_id, 0, 0xFFFFFFFF)
            target = (
                _TARGET_ALL
                if msg.target is None
                else _check_int("target", msg.target, 0, MAX_AGENT_ID)
            )
            vel = msg.vel_enu_m_s
            has_vel = vel is not None
            if kind == CommandKind.MIGRATE and not has_vel:
                raise PayloadError("a MIGRATE command needs vel_enu_m_s")
            if (kind == CommandKind.GOTO) != (msg.goal_enu_m is not None):
                raise PayloadError("goal_enu_m is the argument of a GOTO command (required there, only there)")
            if kind == CommandKind.GOTO:
                if has_vel:
                    raise PayloadError("a GOTO command takes goal_enu_m, not vel_enu_m_s")
                has_vel = True
                v = _check_vec("goal_enu_m", msg.goal_enu_m, d, MAX_ABS_POS_M)
            else:
                v = _check_vec("vel_enu_m_s", vel, d, MAX_ABS_VEL_M_S) if has_vel else ()
            return (
                self._header(MessageKind.COMMAND, has_vel, kind)
                + _COMMAND.pack(target, cid)
                + struct.pack(f"<{len(v)}f", *v)
            )
        if isinstance(msg, CommandAck):
            aid = _check_int("agent_id", msg.agent_id, 0, MAX_AGENT_ID)
            cid = _check_int("command_id", msg.command_id, 0, 0xFFFFFFFF)
            return self._header(MessageKind.ACK, False, 0) + _ACK.pack(aid, cid)
        if isinstance(msg, StateDigest):
            seq = _check_int("seq", msg.seq, 0, 0xFFFFFFFF)
            try:
                states = tuple(msg.states)
            except TypeError:
                raise PayloadError("digest states must be a sequence of AgentState") from None
            if len(states) > MAX_DIGEST_STATES:
                raise PayloadError(f"digest of {len(states)} states exceeds {MAX_DIGEST_STATES}")
            entry = _DIGEST_ENTRY[d]
            parts = [self._header(MessageKind.DIGEST, False, 0), _DIGEST.pack(seq, len(states))]
            seen: set[int] = set()
            head, vals = _HEADER.size, _HEADER.size + _STATE.size
            no_ref = bytes(4 * d)
            for k, st in enumerate(states):
                if not isinstance(st, AgentState):
                    raise PayloadError(f"digest entry {k} is not an AgentState")
                wire = self._encode_state_fast(st) if type(st) is AgentState else None
                if wire is not None:  # valid: the entry is the state's own wire fields, as packed
                    if st.agent_id in seen:
                        raise PayloadError(f"digest has two states of agent {st.agent_id}")
                    seen.add(st.agent_id)  # id, seq, t | lifecycle | ref flag | pos | ref or zeros
                    parts.append(wire[head:vals] + wire[3:4] + (b"\x01" + wire[vals:] if st.ref_enu_m is not None
                                                               else b"\x00" + wire[vals:] + no_ref))
                    continue
                one = self.decode(self.encode(st))  # validates, and rounds like the wire
                assert isinstance(one, AgentState)
                if one.agent_id in seen:
                    raise PayloadError(f"digest has two states of agent {one.agent_id}")
                seen.add(one.agent_id)
                ref = one.ref_enu_m
                parts.append(entry.pack(
                    one.agent_id, one.seq, one.t_s, one.lifecycle, ref is not None,
                    *one.pos_enu_m, *(ref if ref is not None else (0.0,) * d),
                ))
            return b"".join(parts)
        raise PayloadError(f"not a bus message: {type(msg).__name__}")

    def _encode_state_fast(self, msg: AgentState) -> bytes | None:
        """Plain-Python-typed valid state -> bytes; None sends it down the checking path."""
        pos, ref, aid, seq, t = msg.pos_enu_m, msg.ref_enu_m, msg.agent_id, msg.seq, msg.t_s
        d, lim = self.dims, MAX_ABS_POS_M
        if not (
            type(aid) is int and 0 <= aid <= MAX_AGENT_ID
            and type(seq) is int and 0 <= seq <= 0xFFFFFFFF
            and type(t) is float and -MAX_ABS_TIME_S <= t <= MAX_ABS_TIME_S
            and msg.lifecycle in _LIFECYCLE_BY_VALUE
            and type(pos) is tuple and len(pos) == d
            and all(type(x) in _NUMBER_TYPES and -lim <= x <= lim for x in pos)
        ):
            return None
        has_ref = ref is not None
        if has_ref and not (
            type(ref) is tuple and len(ref) == d
            and all(type(x) in _NUMBER_TYPES and -lim <= x <= lim for x in ref)
        ):
            return None
        layout = _STATE_FAST[d][_HEADER.size + _STATE.size + 4 * d * (2 if has_ref else 1)][0]
        flags = (_FLAG_3D if d == 3 else 0) | (_FLAG_VEC if has_ref else 0)
        return layout.pack(
            PAYLOAD_VERSION, MessageKind.STATE, flags, msg.lifecycle, self._swarm_tag,
            self.datum_tag, aid, seq, t, *pos, *(ref if has_ref else ()),
        )

    def _decode_state_fast(self, buf: bytes) -> AgentState | None:
        """A valid state of this swarm -> AgentState; None: let the checking path explain."""
        entry = _STATE_FAST[self.dims].get(len(buf))
        if entry is None or buf[0] != PAYLOAD_VERSION or buf[1] != MessageKind.STATE:
            return None
        layout, has_ref = entry
        _, _, flags, aux, s_tag, d_tag, aid, seq, t, *xs = layout.unpack(buf)
        lim = MAX_ABS_POS_M
        want_flags = (_FLAG_3D if self.dims == 3 else 0) | (_FLAG_VEC if has_ref else 0)
        life = _LIFECYCLE_BY_VALUE.get(aux)
        if (
            flags != want_flags or life is None or s_tag != self._swarm_tag
            or d_tag != self.datum_tag or aid > MAX_AGENT_ID
            or not -MAX_ABS_TIME_S <= t <= MAX_ABS_TIME_S  # also false for NaN
            or not _all_within(xs, lim)
        ):
            return None
        d = self.dims
        return AgentState(
            agent_id=aid, seq=seq, t_s=t, pos_enu_m=tuple(xs[:d]), lifecycle=life,
            ref_enu_m=tuple(xs[d:]) if has_ref else None,
        )

    def _decode_digest(self, body: memoryview, d: int, has_vec: bool) -> StateDigest:
        if has_vec:
            raise PayloadError("digest payload with the vector flag set")
        if len(body) < _DIGEST.size:
            raise PayloadError("digest payload shorter than its count")
        seq, count = _DIGEST.unpack_from(body, 0)
        entry = _DIGEST_ENTRY[d]
        if count > MAX_DIGEST_STATES:
            raise PayloadError(f"digest of {count} states exceeds {MAX_DIGEST_STATES}")
        if len(body) != _DIGEST.size + count * entry.size:
            raise PayloadError(
                f"digest body is {len(body)} bytes, expected {_DIGEST.size + count * entry.size} "
                f"for {count} states"
            )
        lim = MAX_ABS_POS_M
        states = []
        seen: set[int] = set()
        no_ref, size = bytes(4 * d), entry.size
        for k, (aid, sseq, t, life, has_ref, *xs) in enumerate(
            entry.iter_unpack(body[_DIGEST.size:])
        ):
            lifecycle = _LIFECYCLE_BY_VALUE.get(life)
            if lifecycle is None:
                raise PayloadError(f"digest entry {k}: unknown lifecycle {life}")
            if aid > MAX_AGENT_ID or aid in seen:
                raise PayloadError(f"digest entry {k}: bad or repeated agent id {aid}")
            seen.add(aid)
            if has_ref not in (0, 1):
                raise PayloadError(f"digest entry {k}: reference flag {has_ref}")
            if not -MAX_ABS_TIME_S <= t <= MAX_ABS_TIME_S:
                raise PayloadError(f"digest entry {k}: t_s = {t} is not finite or out of range")
            if not _all_within(xs, lim):
                raise PayloadError(f"digest entry {k}: a position is not finite or out of range")
            end = _DIGEST.size + (k + 1) * size
            if not has_ref and body[end - 4 * d:end] != no_ref:  # bytewise: -0.0 is not the encoder's zeros
                raise PayloadError(f"digest entry {k}: reference values without the reference flag")
            states.append(AgentState(
                agent_id=aid, seq=sseq, t_s=t, pos_enu_m=tuple(xs[:d]), lifecycle=lifecycle,
                ref_enu_m=tuple(xs[d:]) if has_ref else None,
            ))
        return StateDigest(seq=seq, states=tuple(states))

    # ------------------------------------------------------------------ decode
    def decode(self, data: bytes | bytearray | memoryview) -> Message:
        """bytes -> validated Message. Raises PayloadError (only) on anything invalid."""
        if type(data) is bytes:
            buf = data
            fast = self._decode_state_fast(buf)
            if fast is not None:
                return fast
        else:
            try:
                buf = bytes(data)
            except Exception:  # noqa: BLE001 - anything not bytes-like is a bad payload
                raise PayloadError(f"payload is not bytes: {type(data).__name__}") from None
        n = len(buf)
        limit = MAX_DIGEST_BYTES if n > 1 and buf[1] == MessageKind.DIGEST else MAX_PAYLOAD_BYTES
        if n > limit:
            raise PayloadError(f"payload of {n} bytes exceeds {limit}")
        if n < _HEADER.size:
            raise PayloadError(f"payload of {n} bytes is shorter than the {_HEADER.size}-byte header")
        version, kind, flags, aux, s_tag, d_tag = _HEADER.unpack_from(buf, 0)
        if version != PAYLOAD_VERSION:
            raise PayloadError(f"payload version {version}, this build speaks {PAYLOAD_VERSION}")
        if kind not in MessageKind._value2member_map_:
            raise PayloadError(f"unknown message kind {kind}")
        if flags & ~(_FLAG_3D | _FLAG_VEC):
            raise PayloadError(f"unknown flags 0x{flags:02x}")
        d = 3 if flags & _FLAG_3D else 2
        has_vec = bool(flags & _FLAG_VEC)
        if s_tag != self.swarm_tag:
            raise SwarmMismatch(self.swarm_tag, s_tag)
        if d_tag != self.datum_tag:
            raise DatumMismatch(self.datum_tag, d_tag)
        if d != self.dims:
            raise PayloadError(f"{d}D payload on a {self.dims}D swarm")
        body = memoryview(buf)[_HEADER.size :]
        kind = MessageKind(kind)

        def expect(size: int) -> None:
            if len(body) != size:
                raise PayloadError(
                    f"{kind.name.lower()} payload body is {len(body)} bytes, expected {size}"
                )

        if kind is MessageKind.STATE:
            if aux not in Lifecycle._value2member_map_:
                raise PayloadError(f"unknown lifecycle {aux}")
            nvec = 2 if has_vec else 1
            expect(_STATE.size + 4 * d * nvec)
            aid, seq, t = _STATE.unpack_from(body, 0)
            vals = struct.unpack_from(f"<{d * nvec}f", body, _STATE.size)
            pos = _check_vec("pos_enu_m", vals[:d], d, MAX_ABS_POS_M)
            ref = _check_vec("ref_enu_m", vals[d:], d, MAX_ABS_POS_M) if has_vec else None
            return AgentState(
                agent_id=_check_int("agent_id", aid, 0, MAX_AGENT_ID),
                seq=seq,
                t_s=_check_real("t_s", t, MAX_ABS_TIME_S),
                pos_enu_m=pos,
                lifecycle=Lifecycle(aux),
                ref_enu_m=ref,
            )
        if aux != 0 and kind is not MessageKind.COMMAND:
            raise PayloadError(f"non-zero aux byte {aux} in a {kind.name.lower()} payload")
        if kind is MessageKind.DIGEST:
            # The same digest bytes reach every bus of a process that hosts several agents
            # (flockctl swarm --agents-per-process): decoded once. The header checks above are
            # this codec's, so what follows depends on the bytes alone; a digest is immutable.
            got = _DIGEST_MEMO.get(buf)
            if got is None:
                got = self._decode_digest(body, d, has_vec)
                if len(_DIGEST_MEMO) >= _DIGEST_MEMO_SIZE:
                    _DIGEST_MEMO.clear()  # bounded whatever arrives; atomic across threads
                _DIGEST_MEMO[buf] = got
            return got
        if kind is MessageKind.INITIAL:
            if has_vec:
                raise PayloadError("initial payload with the vector flag set")
            expect(_INITIAL.size + 8 * d)
            aid, epoch = _INITIAL.unpack_from(body, 0)
            pos0 = struct.unpack_from(f"<{d}d", body, _INITIAL.size)
            return InitialPosition(
                agent_id=_check_int("agent_id", aid, 0, MAX_AGENT_ID),
                epoch_id=epoch,
                pos0_enu_m=_check_vec("pos0_enu_m", pos0, d, MAX_ABS_POS_M),
            )
        if kind is MessageKind.ACK:
            if has_vec:
                raise PayloadError("ack payload with the vector flag set")
            expect(_ACK.size)
            aid, cid = _ACK.unpack_from(body, 0)
            return CommandAck(agent_id=_check_int("agent_id", aid, 0, MAX_AGENT_ID), command_id=cid)
        nv = d if has_vec else 0
        if kind is MessageKind.EPOCH:
            expect(_EPOCH.size + 4 * nv)
            epoch, t0 = _EPOCH.unpack_from(body, 0)
            t0 = _check_real("t0_unix_s", t0, MAX_ABS_TIME_S)
            if t0 <= 0.0:
                raise PayloadError(f"t0_unix_s must be a positive UNIX time, got {t0}")
            vel = struct.unpack_from(f"<{nv}f", body, _EPOCH.size)
            return StartEpoch(
                epoch_id=epoch,
                t0_unix_s=t0,
                migration_vel_enu_m_s=(
                    _check_vec("migration_vel_enu_m_s", vel, d, MAX_ABS_VEL_M_S) if has_vec else None
                ),
            )
        # COMMAND
        if aux not in CommandKind._value2member_map_:
            raise PayloadError(f"unknown command kind {aux}")
        expect(_COMMAND.size + 4 * nv)
        target, cid = _COMMAND.unpack_from(body, 0)
        vel = struct.unpack_from(f"<{nv}f", body, _COMMAND.size)
        ckind = CommandKind(aux)
        if ckind is CommandKind.MIGRATE and not has_vec:
            raise PayloadError("a MIGRATE command without a velocity")
        if ckind is CommandKind.GOTO:
            if not has_vec:
                raise PayloadError("a GOTO command without a goal")
            return Command(kind=ckind, command_id=cid, target=None if target == _TARGET_ALL else target,
                           goal_enu_m=_check_vec("goal_enu_m", vel, d, MAX_ABS_POS_M))
        return Command(
            kind=ckind,
            command_id=cid,
            target=None if target == _TARGET_ALL else target,
            vel_enu_m_s=_check_vec("vel_enu_m_s", vel, d, MAX_ABS_VEL_M_S) if has_vec else None,
        )
