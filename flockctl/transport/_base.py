"""Semantics shared by every NeighborBus adapter (validation, caches, de-duplication, events).

An adapter subclasses :class:`BusBase` and supplies four transport primitives:
``_open_transport``, ``_close_transport``, ``_put`` and ``_query``; it hands every received
payload to ``_decode_for_key`` (pure, any thread) and then ``_handle_decoded`` (loop thread), and
liveliness changes to ``_handle_alive`` (loop thread). Everything else lives here, once, so that
both adapters behave alike.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
from collections.abc import AsyncIterator, Callable, Sequence
from types import TracebackType
from typing import Any, Self

from flockctl import clock as _clock
from flockctl.errors import BusError, PayloadError
from flockctl.frames import Datum
from flockctl.transport.faults import BusFaults, FaultyInbox
from flockctl.transport.guard import (
    STEER_KINDS,
    BusLimits,
    StateGate,
    check_bounds,
    command_newer,
    command_time_verdict,
    epoch_verdict,
)
from flockctl.transport.keys import KeySpace
from flockctl.transport.payloads import (
    MAX_AGENT_ID,
    MAX_DIGEST_BYTES,
    AgentState,
    Codec,
    Command,
    CommandAck,
    DatumMismatch,
    InitialPosition,
    Message,
    MessageKind,
    StartEpoch,
    StateDigest,
    kind_of,
)
from flockctl.transport.port import (
    COMMAND_DEDUP_WINDOW_S,
    BusCounters,
    BusEvent,
    MemberJoined,
    MemberLeft,
)

logger = logging.getLogger(__name__)

#: Parsed keys remembered (one per agent and kind in practice).
_KEY_CACHE_SIZE = 4096
#: Interval of the rate-limited log lines (per reason), seconds of the bus clock.
LOG_INTERVAL_S = 5.0
#: Largest payload looked at (a digest plus the longest trailer); longer ones are not copied.
MAX_RAW_BYTES = MAX_DIGEST_BYTES + 96
#: The event iterator yields to the loop after this many events in a row (a flood never
#: starves the control tick or the MAVLink reader sharing the loop).
EVENTS_PER_YIELD = 32
#: Command ids remembered for de-duplication (the least recently seen forgotten first).
MAX_COMMAND_IDS = 1024
#: Commands whose acknowledgement this bus remembers (the newest transmission it answered).
MAX_ACKED = 256
#: Without a trailer time (security off), a known command is acknowledged again at most this
#: often (a peer's repeat and a ground station's resend look alike then).
ACK_REPEAT_S = 0.5


#: The trailer flag of a payload's flags byte (security/auth.py's AUTH_FLAG, a wire constant:
#: ``tests/transport`` pins the two equal).
_AUTH_FLAG = 0x04


def _open_payload() -> Callable[..., Any]:
    """security.auth.open_payload, imported on first use (it imports ``cryptography``)."""
    global _OPEN_PAYLOAD
    if _OPEN_PAYLOAD is None:
        from flockctl.security.auth import open_payload

        _OPEN_PAYLOAD = open_payload
    return _OPEN_PAYLOAD


_OPEN_PAYLOAD: Callable[..., Any] | None = None


class _Rx:
    """A decoded payload on its way to the loop: the message, its trailer time, the raw bytes."""

    __slots__ = ("msg", "sent_unix_s", "verified", "raw")

    def __init__(self, msg: Message, sent_unix_s: float | None, verified: bool, raw: bytes):
        self.msg = msg
        self.sent_unix_s = sent_unix_s
        self.verified = verified
        self.raw = raw


def _source_of(key: str, result: object) -> int | None:
    """The agent id a received payload comes from (None: a command, an epoch, a digest)."""
    msg = getattr(result, "msg", None)
    if isinstance(msg, (AgentState, InitialPosition)):
        return msg.agent_id
    return None


def _gate_reason(why: str) -> str:
    """The counter a refusal of the per-id gate (guard.StateGate.admit) is counted under."""
    if why.startswith("neighbour table full"):
        return "full"
    if why.startswith("moved"):
        return "speed"
    if why.startswith("measured before"):
        return "stale"
    return "replay" if why.startswith("not newer") else "sequence"


_CLOSED = object()  # sentinel put in the event queue when the bus closes


class _EventQueue:
    """The bus's pending events, first in first out: ``asyncio.Queue``'s methods the bus uses
    (``put_nowait``, ``get_nowait``, ``get``, ``qsize``, ``empty``), without its task
    accounting (``join``/``task_done``: unused) and its getter bookkeeping on every put. A
    state passes through it once per neighbour and sample (1000/s at 50 neighbours):
    ``asyncio.Queue`` cost ~2.5 us of it, this ~0.5 us. Loop thread only; unbounded (the bus
    bounds what it puts)."""

    __slots__ = ("_items", "_waiters")

    def __init__(self) -> None:
        self._items: collections.deque[Any] = collections.deque()
        self._waiters: collections.deque[asyncio.Future[None]] = collections.deque()

    def qsize(self) -> int:
        return len(self._items)

    def empty(self) -> bool:
        return not self._items

    def put_nowait(self, item: Any) -> None:
        self._items.append(item)
        if self._waiters:
            self._wake_one()

    def _wake_one(self) -> None:
        while self._waiters:
            waiter = self._waiters.popleft()
            if not waiter.done():
                waiter.set_result(None)
                return

    def get_nowait(self) -> Any:
        """The oldest item; ``asyncio.QueueEmpty`` if there is none."""
        if not self._items:
            raise asyncio.QueueEmpty
        return self._items.popleft()

    async def get(self) -> Any:
        """The oldest item, waiting for one."""
        while not self._items:
            waiter = asyncio.get_running_loop().create_future()
            self._waiters.append(waiter)
            try:
                await waiter
            except BaseException:
                waiter.cancel()
                with contextlib.suppress(ValueError):
                    self._waiters.remove(waiter)
                if self._items:  # this waiter may have been the one woken: pass it on
                    self._wake_one()
                raise
        return self._items.popleft()


class _RateLimitedLog:
    """At most one line per reason per interval; the next line says how many were suppressed."""

    def __init__(self, log: logging.Logger, clock: Callable[[], float], interval_s: float):
        self._log = log
        self._clock = clock
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, reason: str, msg: str, *args: object) -> None:
        now = self._clock()
        last = self._last.get(reason)
        if last is not None and now - last < self._interval_s:
            self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
            return
        self._last[reason] = now
        n = self._suppressed.pop(reason, 0)
        suffix = f" ({n} similar suppressed in the last {self._interval_s:g} s)" if n else ""
        self._log.warning(msg + suffix, *args)


class BusBase:
    """Common part of NeighborBus adapters. Not used directly.

    Args:
        swarm: swarm name, [A-Za-z0-9_-]{1,64}.
        agent_id: this agent's id (0..65534), or None for an observer (ground station).
        datum: the swarm's Datum (or its u32 tag).
        dims: 2 or 3, dimension of positions on this swarm's bus.
        max_queued_states: states beyond this many pending events are dropped (counted).
        clock: monotonic seconds, for de-duplication windows and log rate limits.
        state_source: "direct" (default): receive every agent's ``state/<id>``; "digest":
            receive neighbours' states only from a relay's ``digest`` (large swarms: one sample
            per relay period instead of one per neighbour state).
        relay_period_s: if set, this bus (an observer, state_source "direct") is the relay:
            every period it publishes the states it received during it as one StateDigest.
        limits: :class:`~flockctl.transport.guard.BusLimits` (default: bounded memory only).
        auth: a :class:`~flockctl.security.Authenticator`: seals what this bus sends (states and
            p(0) with the swarm key; commands and epochs if it holds the ground station's key)
            and, if ``auth.required``, refuses every payload without a valid trailer.
        wall_clock: the swarm clock (UNIX seconds) for time windows.
    """

    def __init__(
        self,
        swarm: str,
        agent_id: int | None,
        datum: Datum | int,
        *,
        dims: int = 3,
        max_queued_states: int = 4096,
        clock: Callable[[], float] = _clock.monotonic,
        state_source: str = "direct",
        relay_period_s: float | None = None,
        limits: BusLimits | None = None,
        auth: object | None = None,
        wall_clock: Callable[[], float] = _clock.now,
    ) -> None:
        self._keys = KeySpace(swarm)
        self._limits = limits if limits is not None else BusLimits()
        self._auth = auth
        self._wall = wall_clock
        self._gate = StateGate(self._limits)
        self._rejected: dict[str, int] = {}
        if state_source not in ("direct", "digest"):
            raise BusError(f"state_source must be 'direct' or 'digest', got {state_source!r}")
        if relay_period_s is not None:
            if state_source != "direct":
                raise BusError("a relay bus must receive states directly (state_source='direct')")
            if not isinstance(relay_period_s, (int, float)) or not 0.005 <= relay_period_s <= 1.0:
                raise BusError(f"relay_period_s must be in [0.005, 1] s, got {relay_period_s!r}")
        self._state_source = state_source
        self._relay_period_s = relay_period_s
        self._relay_pending: dict[int, AgentState] = {}
        self._relay_task: asyncio.Task[None] | None = None
        self._digest_seq = 0
        if agent_id is not None and (
            isinstance(agent_id, bool) or not isinstance(agent_id, int) or not 0 <= agent_id <= MAX_AGENT_ID
        ):
            raise BusError(f"agent_id must be None or an integer in [0, {MAX_AGENT_ID}], got {agent_id!r}")
        self._agent_id = agent_id
        tag = datum.tag if isinstance(datum, Datum) else datum
        self._codec = Codec(swarm, tag, dims)
        self._max_queued_states = max_queued_states
        self._clock = clock
        self._rlog = _RateLimitedLog(logger, clock, LOG_INTERVAL_S)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._events: _EventQueue | None = None
        self._open = False
        self._members: set[int] = set()
        #: Ids whose liveliness token is up but from which no state has been admitted yet: a
        #: token carries no MAC (Zenoh's liveliness has no payload), so it alone never makes a
        #: member. Bounded by the id space (0..MAX_AGENT_ID), not by max_neighbors, so fake
        #: tokens can neither fill the members nor keep a real agent's token out.
        self._tokens: set[int] = set()
        self._initials: dict[int, InitialPosition] = {}
        self._epoch: StartEpoch | None = None
        # Immutable snapshots, replaced (never mutated) on the loop thread, read by queryables
        # on foreign threads.
        self._init_snapshot: tuple[tuple[str, bytes], ...] = ()
        self._epoch_snapshot: tuple[str, bytes] | None = None
        self._initial_raw: dict[int, bytes] = {}
        self._cmd_seen: collections.OrderedDict[int, float] = collections.OrderedDict()
        #: command id -> (trailer time, bus time) of the transmission last acknowledged
        self._acked: collections.OrderedDict[int, tuple[float, float]] = collections.OrderedDict()
        #: an observer's: command id -> the agents that acknowledged it (the newest MAX_ACKED ids)
        self._acks_of: collections.OrderedDict[int, set[int]] = collections.OrderedDict()
        # The running steering command (MIGRATE / GOTO) this bus holds: (command, trailer time,
        # the payload as the ground station sealed it), served to queries and re-published
        # as is (repeat_command); replaced, never mutated, on the loop thread.
        self._steer_held: tuple[Command, float | None, bytes] | None = None
        self._cmd_snapshot: tuple[str, bytes] | None = None
        self._key_cache: dict[str, tuple[MessageKind, int | None]] = {}
        self._received = {k: 0 for k in MessageKind}
        self._invalid = {k: 0 for k in MessageKind}
        self._published = {k: 0 for k in MessageKind}
        self._datum_mismatch = 0
        self._duplicates = 0
        self._overflow = 0
        self._taps: tuple[Callable[[str, bytes, bool, Message | None], None], ...] = ()
        self._faulty: FaultyInbox | None = None  # set_faults

    # ------------------------------------------------------------------ adapter hooks
    async def _open_transport(self) -> None:
        raise NotImplementedError

    async def _close_transport(self) -> None:
        raise NotImplementedError

    def _put(self, key: str, data: bytes, *, reliable: bool) -> None:
        """Send ``data`` on ``key``. Raise BusError on failure."""
        raise NotImplementedError

    async def _query(self, selector: str, timeout_s: float) -> list[tuple[str, bytes]]:
        """Ask every other bus of the swarm; return raw (key, payload) replies."""
        raise NotImplementedError

    # ------------------------------------------------------------------ properties
    @property
    def swarm(self) -> str:
        return self._keys.swarm

    @property
    def agent_id(self) -> int | None:
        return self._agent_id

    @property
    def keys(self) -> KeySpace:
        return self._keys

    @property
    def codec(self) -> Codec:
        return self._codec

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def state_source(self) -> str:
        return self._state_source

    @property
    def limits(self) -> BusLimits:
        return self._limits

    @property
    def secure(self) -> bool:
        """Whether this bus refuses unauthenticated payloads."""
        return bool(getattr(self._auth, "required", False))

    def _seal(self, data: bytes) -> bytes:
        return self._auth.seal(data) if self._auth is not None else data  # type: ignore[attr-defined]

    def _wants_key(self, key: str) -> bool:
        """Whether this bus subscribes to ``key`` (a data key of its swarm)."""
        # direct: everything (digests are counted and ignored); digest: everything but state/*
        return self._state_source == "direct" or self._keys.segment_kind(key) is not MessageKind.STATE

    def add_tap(self, tap: Callable[[str, bytes, bool, Message | None], None]) -> None:
        """Also hand every raw payload to ``tap(key, data, sent, msg)``: each one received (valid
        or not; on the transport's thread or, polled, the loop's: it must only queue) and each
        one this bus sends (``sent`` True). ``msg``: for a received payload, the message this
        bus decoded from ``data`` (None: invalid for it), so a tap need not decode it again;
        None for a sent one (the message it was encoded from is not what the wire holds: float32
        positions). The ground station's recorder uses it."""
        self._taps = (*self._taps, tap)

    def _tap(self, key: str, data: bytes, sent: bool, msg: Message | None) -> None:
        for tap in self._taps:
            try:
                tap(key, data, sent, msg)
            except Exception:  # noqa: BLE001 - a recorder never breaks the bus
                logger.exception("bus tap failed")

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> Self:
        if self._open:
            raise BusError("bus is already open")
        self._loop = asyncio.get_running_loop()
        self._events = _EventQueue()
        await self._open_transport()
        self._open = True
        if self._relay_period_s is not None:
            self._relay_task = asyncio.create_task(self._relay(self._relay_period_s), name="bus-relay")
        logger.info(
            "bus open: swarm=%s agent_id=%s datum_tag=0x%08x dims=%d adapter=%s",
            self.swarm, self._agent_id, self._codec.datum_tag, self._codec.dims, type(self).__name__,
        )
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if not self._open:
            return
        self._open = False
        if self._events is not None:
            self._events.put_nowait(_CLOSED)  # type: ignore[arg-type]  # wakes next_event()
        task, self._relay_task = self._relay_task, None
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
        try:
            await self._close_transport()
        except Exception:  # noqa: BLE001 - closing never raises
            logger.exception("bus close failed (swarm=%s agent_id=%s)", self.swarm, self._agent_id)
        logger.info("bus closed: swarm=%s agent_id=%s", self.swarm, self._agent_id)

    def _require_open(self) -> None:
        if not self._open:
            raise BusError("bus is not open (use 'async with bus:')")

    # ------------------------------------------------------------------ publish
    def publish_state(self, state: AgentState) -> bool:
        if not self._open:
            self._rlog.warning("state-closed", "state not published: bus is not open")
            return False
        try:
            if not isinstance(state, AgentState):
                raise PayloadError(f"publish_state needs an AgentState, got {type(state).__name__}")
            if self._agent_id is not None and state.agent_id != self._agent_id:
                raise PayloadError(f"state of agent {state.agent_id} published by agent {self._agent_id}")
            data = self._seal(self._codec.encode(state))
            self._put(self._keys.state(state.agent_id), data, reliable=False)
            if self._taps:
                self._tap(self._keys.state(state.agent_id), data, True, None)
        except (PayloadError, BusError) as exc:
            self._rlog.warning("state-publish", "state not published: %s", exc)
            return False
        self._published[MessageKind.STATE] += 1
        if self._relay_period_s is not None:
            self._relay_pending[state.agent_id] = state  # a relay relays its own state too
        return True

    def _publish(self, msg: Message, key: str) -> bytes:
        self._require_open()
        data = self._seal(self._codec.encode(msg))
        self._put(key, data, reliable=True)
        self._published[kind_of(msg)] += 1
        if self._taps:
            self._tap(key, data, True, None)
        return data

    def publish_initial(self, initial: InitialPosition) -> None:
        if not isinstance(initial, InitialPosition):
            raise PayloadError(f"publish_initial needs an InitialPosition, got {type(initial).__name__}")
        data = self._publish(initial, self._keys.init(initial.agent_id))
        self._store_initial(initial, data)

    def publish_start(self, epoch: StartEpoch) -> None:
        if not isinstance(epoch, StartEpoch):
            raise PayloadError(f"publish_start needs a StartEpoch, got {type(epoch).__name__}")
        data = self._publish(epoch, self._keys.epoch)
        if epoch_verdict(self._epoch, epoch, self._limits, None) is None:
            self._store_epoch(epoch, data)

    def publish_digest(self, digest: StateDigest) -> bool:
        """Publish a StateDigest (best effort; what a relay does). Returns False if not sent."""
        if not self._open:
            return False
        try:
            data = self._seal(self._codec.encode(digest))
            self._put(self._keys.digest, data, reliable=False)
            if self._taps:
                self._tap(self._keys.digest, data, True, None)
        except (PayloadError, BusError) as exc:
            self._rlog.warning("digest-publish", "digest not published: %s", exc)
            return False
        self._published[MessageKind.DIGEST] += 1
        return True

    async def _relay(self, period_s: float) -> None:
        """Owned by the bus: every period, the states received during it as one digest."""
        from flockctl.transport.payloads import MAX_DIGEST_STATES

        while True:
            await asyncio.sleep(period_s)
            self.drain()  # a polled receive: every state received so far goes in this digest
            if not self._relay_pending:
                continue
            states = list(self._relay_pending.values())
            self._relay_pending.clear()
            for k in range(0, len(states), MAX_DIGEST_STATES):
                self._digest_seq = (self._digest_seq + 1) & 0xFFFFFFFF
                self.publish_digest(StateDigest(seq=self._digest_seq,
                                                states=tuple(states[k:k + MAX_DIGEST_STATES])))

    def publish_command(self, command: Command) -> None:
        if not isinstance(command, Command):
            raise PayloadError(f"publish_command needs a Command, got {type(command).__name__}")
        data = self._publish(command, self._keys.cmd)
        # What this bus sent is never delivered back to it, whoever re-publishes it.
        self._remember_command_id(command.command_id, self._clock())
        if command.kind in STEER_KINDS and command_newer(command.command_id, self._held_steer_id()):
            self._store_command(command, None, data)

    def repeat_command(self, command_id: int) -> bool:
        """Re-publish the running steering command ``command_id`` exactly as this bus received
        (or sent) it: the ground station's payload and signature, not re-encoded, not sealed
        here. False (nothing sent) if this bus holds no such command or is closed."""
        held = self._steer_held
        if held is None or held[0].command_id != command_id or not self._open:
            return False
        try:
            self._put(self._keys.cmd, held[2], reliable=True)
        except BusError as exc:
            self._rlog.warning("cmd-repeat", "command repeat not sent: %s", exc)
            return False
        self._published[MessageKind.COMMAND] += 1
        if self._taps:
            self._tap(self._keys.cmd, held[2], True, None)
        return True

    def held_command(self) -> Command | None:
        """The running steering command this bus holds (the newest MIGRATE / GOTO it accepted)."""
        held = self._steer_held
        return held[0] if held is not None else None

    def _held_steer_id(self) -> int | None:
        held = self._steer_held
        return held[0].command_id if held is not None else None

    def _store_command(self, command: Command, sent_unix_s: float | None, raw: bytes) -> None:
        self._steer_held = (command, sent_unix_s, raw)
        self._cmd_snapshot = (self._keys.cmd, raw)

    def _remember_command_id(self, command_id: int, now: float) -> bool:
        """De-duplication of command ids: True if ``command_id`` is new. A known id is seen
        again (its window restarts), so a command still resent is never forgotten; bounded:
        ids unseen for COMMAND_DEDUP_WINDOW_S, and beyond MAX_COMMAND_IDS the least recently
        seen, are forgotten."""
        seen = self._cmd_seen
        last = seen.get(command_id)
        if last is not None and now - last <= COMMAND_DEDUP_WINDOW_S:
            seen[command_id] = now
            seen.move_to_end(command_id)
            return False
        seen.pop(command_id, None)
        while seen and (now - next(iter(seen.values())) > COMMAND_DEDUP_WINDOW_S
                        or len(seen) >= MAX_COMMAND_IDS):
            seen.popitem(last=False)  # least recently seen first; bounded whatever strangers send
        seen[command_id] = now
        return True

    # ------------------------------------------------------------------ caches
    def _store_initial(self, initial: InitialPosition, raw: bytes) -> bool:
        """Keep a p(0) and serve it as received (its trailer included). Bounded: when full, a
        p(0) of another epoch than the current one makes room, else the new one is refused."""
        if initial.agent_id not in self._initials and len(self._initials) >= self._limits.max_cached_initials:
            current = self._epoch.epoch_id if self._epoch is not None else None
            old = next((i for i, p in self._initials.items() if p.epoch_id != current), None)
            if old is None:
                self._reject("initial", "full", f"p(0) store full ({len(self._initials)})")
                return False
            del self._initials[old]
            self._initial_raw.pop(old, None)
        self._initials[initial.agent_id] = initial
        self._initial_raw[initial.agent_id] = raw
        self._init_snapshot = tuple(
            (self._keys.init(aid), self._initial_raw[aid]) for aid in sorted(self._initials)
        )
        return True

    def _store_epoch(self, epoch: StartEpoch, raw: bytes) -> None:
        old = self._epoch
        self._epoch = epoch
        self._epoch_snapshot = (self._keys.epoch, raw)
        if old is not None and old.epoch_id != epoch.epoch_id:  # the replaced epoch's p(0)s go
            for aid in [a for a, p in self._initials.items() if p.epoch_id == old.epoch_id]:
                del self._initials[aid]
                self._initial_raw.pop(aid, None)
            self._init_snapshot = tuple(
                (self._keys.init(aid), self._initial_raw[aid]) for aid in sorted(self._initials)
            )

    def _reject(self, kind: str, reason: str, detail: str) -> None:
        """Count and log (rate-limited) a payload refused after decoding; a "stale" one (older
        than what the bus holds, from a genuine sender's crossing publishes) is counted only."""
        self._rejected[reason] = self._rejected.get(reason, 0) + 1
        if reason == "stale":
            logger.debug("refused %s: %s", kind, detail)
            return
        self._rlog.warning(f"reject-{reason}", "REJECTED %s (%s): %s", kind, reason, detail)

    # ------------------------------------------------------------------ receive path
    def _decode_for_key(self, key: str, data: bytes) -> tuple[MessageKind | None, _Rx | PayloadError]:
        """Pure and thread-safe: (kind from the key, decoded message or the error)."""
        parsed = self._key_cache.get(key)
        if parsed is None:
            try:
                parsed = self._keys.parse(key)
            except PayloadError as exc:
                return self._keys.segment_kind(key), exc
            if len(self._key_cache) < _KEY_CACHE_SIZE:  # bounded: garbage keys cannot grow it
                self._key_cache[key] = parsed
        kind, key_id = parsed
        try:
            if len(data) > MAX_RAW_BYTES:
                raise PayloadError(f"payload of {len(data)} bytes exceeds {MAX_RAW_BYTES}")
            auth = self._auth
            held = self._steer_held
            if kind is MessageKind.COMMAND and held is not None and data == held[2]:
                # the running command re-published by a peer, byte for byte what this bus
                # checked (or signed) already: not verified again (an Ed25519 check each)
                return kind, _Rx(held[0], held[1], auth is not None and bool(data[2] & _AUTH_FLAG), held[2])
            if len(data) >= 3 and not data[2] & _AUTH_FLAG and not (auth is not None and auth.required):
                # no trailer and none required: what open_payload returns, without its object
                msg, sent_unix_s, verified = self._codec.decode(data), None, False
            else:
                opened = _open_payload()(data, auth)
                msg, sent_unix_s, verified = self._codec.decode(opened.data), opened.sent_unix_s, opened.verified
            if kind_of(msg) is not kind:
                raise PayloadError(f"a {kind_of(msg).name.lower()} payload on a {kind.name.lower()} key")
            if key_id is not None and msg.agent_id != key_id:  # type: ignore[union-attr]
                raise PayloadError(f"payload of agent {msg.agent_id} on the key of agent {key_id}")  # type: ignore[union-attr]
        except PayloadError as exc:
            # counted and logged, never re-raised: its traceback (the frames, the payload) is
            # dropped now, not held in a reference cycle until the collector runs (under a flood
            # of refused payloads that cost the process memory it never got back)
            exc.__traceback__ = None
            return kind, exc
        return kind, _Rx(msg, sent_unix_s, verified, bytes(data))

    def _handle_raw(self, key: str, data: bytes) -> None:
        kind, result = self._decode_for_key(key, data)
        if self._taps:
            self._tap(key, data, False, getattr(result, "msg", None))
        self._handle_decoded(key, kind, result)

    def _handle_raw_guarded(self, key: str, data: bytes) -> None:
        """``_handle_raw`` as a drain ran it: a payload that breaks the decode (a bug, not a bad
        payload: those are PayloadErrors, counted and dropped by the handling) is dropped and
        logged, rate-limited, and the drain goes on; the handling itself raises as it always did."""
        try:
            kind, result = self._decode_for_key(key, data)
        except Exception as exc:  # noqa: BLE001 - one payload never costs the others
            self._rlog.warning("decode-error", "decode failed on a payload on %s: %r", key, exc)
            return
        if self._taps:
            self._tap(key, data, False, getattr(result, "msg", None))
        self._handle_decoded(key, kind, result)

    def _receive_batch(self, items: list[tuple[str, bytes]]) -> None:
        """Loop thread: ``_handle_raw`` of each ``(key, payload)`` in order, what a drain took at
        once. A plain valid state on its own state key, the bulk of any drain (1000/s at 50
        neighbours), is decoded here and checked and queued with the states next to it by
        ``_queue_states`` (the clocks read once for them: the drain's instant): the same checks
        in the same order, the same counters, rejections and events as ``_handle_raw``
        (``tests/transport/test_receive_batch.py`` pins the two on mixed streams). Anything else
        (another kind, a signed or malformed payload, a state with this bus's own id, a tap or a
        fault wrapper set) goes through ``_handle_raw`` itself, in its place in the order; with
        security on, a payload without a trailer or with a MAC that is not the swarm key's is
        refused here first (``Authenticator.mac_refusal``), counted and logged as there, without
        raising."""
        slow = self._handle_raw_guarded
        if self._taps or self._faulty is not None or not self._open or self._events is None:
            for key, data in items:
                slow(key, data)
            return
        cache, decode_fast, own = self._key_cache, self._codec._decode_state_fast, self._agent_id
        fast = (self._state_source == "direct" and not (self._auth is not None and self._auth.required))
        relay = self._relay_pending if self._relay_period_s is not None else None
        auth = self._auth
        refuse = auth.mac_refusal if auth is not None and getattr(auth, "required", False) else None
        STATE = MessageKind.STATE
        run: list[AgentState] = []
        for key, data in items:
            parsed = cache.get(key)
            msg = None
            if refuse is not None and type(data) is bytes and 3 <= len(data) <= MAX_RAW_BYTES:
                why = refuse(data)
                if why is not None:  # forged or unauthenticated: refused as _handle_raw would, no exception
                    if parsed is None:  # a key not cached (a flood of ids fills the cache)
                        try:
                            parsed = self._keys.parse(key)
                        except PayloadError:
                            slow(key, data)  # a bad key: the checking path says so
                            continue
                    self._refused_auth(parsed[0], key, why)
                    continue
            if (fast and parsed is not None and parsed[0] is STATE and type(data) is bytes
                    and 3 <= len(data) <= MAX_RAW_BYTES and not data[2] & _AUTH_FLAG):
                msg = decode_fast(data)
            if msg is None or (parsed[1] is not None and msg.agent_id != parsed[1]) or msg.agent_id == own:
                if run:
                    self._queue_states(run, self._wall(), relay, False)
                    run = []
                slow(key, data)  # the checking path: it explains (or delivers) this one
                continue
            run.append(msg)
        if run:
            self._queue_states(run, self._wall(), relay, False)

    def _queue_states(self, states: Sequence[AgentState], wall: float | None,
                      relay: dict[int, AgentState] | None, relayed: bool) -> None:
        """Loop thread: decoded states of others, in order, counted (``relayed``: a digest's,
        counted as the digest) and each checked as ``_deliver_decoded`` and ``_admit_state`` do
        (range and time stamp, ``check_bounds``' state branch inlined; the per-id gate at one
        ``now``), then queued (beyond ``max_queued_states``: dropped, counted); ``relay``: the
        relay's pending states, updated with each admitted one."""
        events, gate, lim = self._events, self._gate, self._limits
        assert events is not None
        cap, window, far = self._max_queued_states, lim.state_window_s, lim.max_distance_m
        queued, hypot, now, tokens = events._items, math.hypot, self._clock(), self._tokens
        if not relayed:
            self._received[MessageKind.STATE] += len(states)
        for st in states:
            pos, ref = st.pos_enu_m, st.ref_enu_m
            if (hypot(*pos[:2]) > far or (len(pos) > 2 and abs(pos[2]) > far)
                    or (ref is not None and (hypot(*ref[:2]) > far or (len(ref) > 2 and abs(ref[2]) > far)))
                    or (window is not None and wall is not None and abs(st.t_s - wall) > window)):
                why = check_bounds(st, lim, wall) or "implausible"
                self._reject("state", "bounds", f"agent {st.agent_id}: {why}" if relayed else why)
                continue
            why = gate.admit(st, now)
            if why is not None:
                self._reject("state", _gate_reason(why), f"agent {st.agent_id}: {why}")
                continue
            if tokens and st.agent_id in tokens:
                self._join(st.agent_id)
            if relay is not None:
                relay[st.agent_id] = st
            if len(queued) >= cap:
                self._overflow += 1
                self._rlog.warning("overflow", "event queue full: dropped a state of agent %d", st.agent_id)
                continue
            events.put_nowait(st)

    def set_faults(self, faults: BusFaults) -> None:
        """Apply receive-path faults (loss, delay, a partition: transport/faults.py) from now on;
        ``BusFaults()`` heals. A chaos-test hook (``flockctl agent --bus-faults``)."""
        from flockctl.transport.faults import FaultyInbox

        if self._faulty is None:
            loop = self._loop or asyncio.get_event_loop()
            self._faulty = FaultyInbox(self._deliver_decoded, _source_of, loop.call_later,
                                       seed=self._agent_id or 0, now=loop.time)
        self._faulty.faults = faults
        logger.warning("bus faults now %s", faults.as_dict())

    def _refused_auth(self, kind: MessageKind, key: str, why: object) -> None:
        """A payload refused by authentication: counted (invalid, and rejected "auth"), logged."""
        self._invalid[kind] += 1
        self._rejected["auth"] = self._rejected.get("auth", 0) + 1
        self._rlog.warning(f"auth-{kind.name}", "REJECTED %s on %s: %s", kind.name.lower(), key, why)

    def _handle_decoded(self, key: str, kind: MessageKind | None, result: _Rx | PayloadError) -> None:
        """Loop thread: through the fault wrapper if one is set, then :meth:`_deliver_decoded`."""
        if self._faulty is not None:
            self._faulty(key, kind, result)
        else:
            self._deliver_decoded(key, kind, result)

    def _deliver_decoded(self, key: str, kind: MessageKind | None, result: _Rx | PayloadError) -> None:
        """Loop thread: count, validate against state, de-duplicate, deliver."""
        if not self._open or self._events is None:
            return
        if isinstance(result, PayloadError):
            if kind is None:
                # Not a data key (e.g. flock/<swarm>/foo): nothing of ours, not counted.
                logger.debug("ignored key %s: %s", key, result)
                return
            if getattr(result, "auth", False):
                self._refused_auth(kind, key, result)
                return
            self._invalid[kind] += 1
            if isinstance(result, DatumMismatch):
                self._datum_mismatch += 1
                self._rlog.warning(
                    "datum", "REJECTED %s on %s: %s", kind.name.lower(), key, result
                )
            else:
                self._rlog.warning(
                    f"invalid-{kind.name}", "dropped invalid %s payload on %s: %s",
                    kind.name.lower(), key, result,
                )
            return
        self._received[kind] += 1
        msg = result.msg
        lim = self._limits
        wall = self._wall()
        if result.sent_unix_s is not None:
            if kind is MessageKind.COMMAND:
                why = command_time_verdict(msg, result.sent_unix_s, self._epoch, lim, wall)  # type: ignore[arg-type]
                if why is not None:
                    self._reject("command", "replay", why)
                    return
            elif (kind in (MessageKind.STATE, MessageKind.DIGEST)
                  and abs(result.sent_unix_s - wall) > (lim.state_window_s or lim.command_window_s)):
                self._reject(kind.name.lower(), "replay", f"sent {result.sent_unix_s - wall:+.1f} s off the local clock")
                return
        why = check_bounds(msg, lim, wall)
        if why is not None:
            self._reject(kind.name.lower(), "bounds", why)
            return
        if isinstance(msg, StateDigest):
            if self._state_source != "digest":
                return  # a bus fed directly ignores digests (it has the states already)
            own = self._agent_id  # our own state, relayed back: skipped
            self._queue_states([st for st in msg.states if st.agent_id != own], wall, None, True)
            return
        if isinstance(msg, AgentState):
            if msg.agent_id == self._agent_id:
                self._rlog.warning(
                    "own-id", "state with this agent's own id %d from another bus on %s: "
                    "duplicate agent id in the swarm?", msg.agent_id, key,
                )
                return
            if not self._admit_state(msg):
                return
            if self._relay_period_s is not None:
                self._relay_pending[msg.agent_id] = msg
            if self._events.qsize() >= self._max_queued_states:
                self._overflow += 1
                self._rlog.warning("overflow", "event queue full: dropped a state of agent %d", msg.agent_id)
                return
            self._events.put_nowait(msg)
        elif isinstance(msg, InitialPosition):
            self._accept_initial(msg, result.raw)
        elif isinstance(msg, StartEpoch):
            self._accept_epoch(msg, result.raw)
        elif isinstance(msg, Command):
            if not msg.applies_to(self._agent_id):
                return
            sent = result.sent_unix_s
            if msg.kind in STEER_KINDS:
                # Steering commands stay in force until replaced and are re-published for late
                # joiners: ordered by id, each delivered once however long it is repeated, and
                # an older one (a replay) never replaces the one held.
                held = self._held_steer_id()
                if not command_newer(msg.command_id, held):
                    if msg.command_id == held:
                        self._duplicates += 1
                    else:  # counted, not a warning: a peer's repeat crossing a newer command is normal
                        self._rejected["stale"] = self._rejected.get("stale", 0) + 1
                        logger.debug("refused command %s id %d: older than the running command (id %s)",
                                     msg.kind.name, msg.command_id, held)
                    self._ack(msg.command_id, sent, new=False)
                    return
                if not self._remember_command_id(msg.command_id, self._clock()):
                    self._duplicates += 1
                    self._ack(msg.command_id, sent, new=False)
                    return
                self._store_command(msg, sent, result.raw)
            elif not self._remember_command_id(msg.command_id, self._clock()):
                self._duplicates += 1
                self._ack(msg.command_id, sent, new=False)
                return
            logger.info("command %s (id %d, target %s) received", msg.kind.name, msg.command_id, msg.target)
            if self._put_event(msg):
                self._ack(msg.command_id, sent, new=True)
        elif isinstance(msg, CommandAck):
            if self._agent_id is None:  # a ground station's (an observer's) bus: its acks
                acks = self._acks_of.get(msg.command_id)
                if acks is None:
                    acks = self._acks_of[msg.command_id] = set()
                    while len(self._acks_of) > MAX_ACKED:
                        self._acks_of.popitem(last=False)
                if msg.agent_id not in acks:
                    acks.add(msg.agent_id)
                    self._put_event(msg)

    def acked_by(self, command_id: int) -> frozenset[int]:
        """The agents whose bus acknowledged command ``command_id`` (CommandAck), as heard by
        this observer's bus (empty on an agent's: agents do not collect acks)."""
        return frozenset(self._acks_of.get(command_id, ()))

    def _ack(self, command_id: int, sent_unix_s: float | None, *, new: bool) -> None:
        """Tell the ground station this agent has command ``command_id`` (a CommandAck on
        ``ack/<own id>``): for a new command, and for every transmission of a known one sent
        later than the one acknowledged last (the ground station resends until each target has
        acknowledged; a peer's repeat and a replay carry the original, older trailer time and
        are not answered: no ack storm from the flock's own repeats). Observers never ack."""
        if self._agent_id is None or not self._open:
            return
        now = self._clock()
        last = self._acked.get(command_id)
        if not new and last is not None:
            if sent_unix_s is not None and sent_unix_s <= last[0]:
                return
            if sent_unix_s is None and now - last[1] < ACK_REPEAT_S:
                return
        self._acked[command_id] = (sent_unix_s if sent_unix_s is not None else -math.inf, now)
        self._acked.move_to_end(command_id)
        while len(self._acked) > MAX_ACKED:
            self._acked.popitem(last=False)
        try:
            self._publish(CommandAck(agent_id=self._agent_id, command_id=command_id),
                          self._keys.ack(self._agent_id))
        except (PayloadError, BusError) as exc:
            self._rlog.warning("ack", "acknowledgement of command %d not sent: %s", command_id, exc)

    def _put_event(self, ev: BusEvent) -> bool:
        """Queue a non-state event; beyond ``limits.max_queued_events`` it is dropped (counted)."""
        assert self._events is not None
        if self._events.qsize() >= self._max_queued_states + self._limits.max_queued_events:
            self._overflow += 1
            self._rlog.warning("overflow-event", "event queue full: dropped a %s", type(ev).__name__)
            return False
        self._events.put_nowait(ev)
        return True

    def _admit_state(self, st: AgentState) -> bool:
        """The per-id gate (guard.StateGate) for one state (a batch's: ``_queue_states``)."""
        why = self._gate.admit(st, self._clock())
        if why is None:
            if self._tokens and st.agent_id in self._tokens:
                self._join(st.agent_id)
            return True
        self._reject("state", _gate_reason(why), f"agent {st.agent_id}: {why}")
        return False

    def _accept_initial(self, msg: InitialPosition, raw: bytes) -> bool:
        known = self._initials.get(msg.agent_id)
        if known is not None and (known == msg or known.epoch_id > msg.epoch_id):
            self._duplicates += 1
            return False
        if not self._store_initial(msg, raw):
            return False
        if self._events is not None:
            self._put_event(msg)
        return True

    def _accept_epoch(self, msg: StartEpoch, raw: bytes) -> bool:
        known = self._epoch
        why = epoch_verdict(known, msg, self._limits, self._wall())
        if why is not None:
            if why == "same":
                self._duplicates += 1
            else:
                self._reject("epoch", "epoch", f"epoch {msg.epoch_id} t0={msg.t0_unix_s:.3f}: {why}"
                             + (f" (held: epoch {known.epoch_id} t0={known.t0_unix_s:.3f})" if known else ""))
            return False
        self._store_epoch(msg, raw)
        logger.info("start epoch %d at t0=%.3f", msg.epoch_id, msg.t0_unix_s)
        if self._events is not None:
            self._put_event(msg)
        return True

    def _handle_alive(self, agent_id: int, alive: bool) -> None:
        """Loop thread: a liveliness token appeared (alive) or vanished.

        With security on, a token makes its id a member only together with a state this bus
        admitted from it (its MAC, the bounds and the per-id gate passed), now or when the first
        one comes: anyone on the network can declare a token, and Zenoh's liveliness carries no
        payload to authenticate. An open bus believes the token (it cannot tell a fake state
        from a real one either: docs/security.md)."""
        if not self._open or self._events is None or agent_id == self._agent_id:
            return
        if alive:
            if agent_id in self._members:
                return
            if not self.secure or agent_id in self._gate:
                self._join(agent_id)
            else:
                self._tokens.add(agent_id)
        else:
            self._tokens.discard(agent_id)
            if agent_id in self._members:
                self._members.discard(agent_id)
                self._gate.forget(agent_id)
                logger.info("member %d left swarm %s", agent_id, self.swarm)
                self._put_event(MemberLeft(agent_id))

    def _join(self, agent_id: int) -> None:
        self._tokens.discard(agent_id)
        if len(self._members) >= self._limits.max_neighbors:
            self._reject("liveliness", "full", f"member {agent_id}: {len(self._members)} members already")
            return
        self._members.add(agent_id)
        logger.info("member %d joined swarm %s", agent_id, self.swarm)
        self._put_event(MemberJoined(agent_id))

    # ------------------------------------------------------------------ consume
    async def next_event(self) -> BusEvent:
        """The next event; BusError if the bus is (or gets) closed."""
        if self._events is None:
            raise BusError("bus is not open (use 'async with bus:')")
        ev = await self._events.get()
        if ev is _CLOSED:
            self._events.put_nowait(ev)  # every other waiter sees it too
            raise BusError("bus closed")
        return ev

    def drain(self) -> int:
        """Deliver what the transport holds received but not yet handed to the event queue
        (a polled receive, ``ZenohBus(receive_poll_s=...)``); returns how many samples. Loop
        thread only. Adapters that deliver at once have nothing to drain: 0."""
        return 0

    def defer_poll(self, within_s: float) -> None:
        """The caller drains again within ``within_s`` (an agent's control tick): a polled
        receive need not poll on its own until then. Adapters that deliver at once: nothing."""

    def poll_events(self, max_events: int | None = None) -> list[BusEvent]:
        out: list[BusEvent] = []
        q = self._events
        if q is None:
            return out
        items = q._items
        if max_events is None and _CLOSED not in items:  # all of them at once (a drain's states)
            out.extend(items)
            items.clear()
            return out
        while not q.empty() and (max_events is None or len(out) < max_events):
            ev = q.get_nowait()
            if ev is _CLOSED:
                q.put_nowait(ev)
                break
            out.append(ev)
        return out

    async def events(self) -> AsyncIterator[BusEvent]:
        """Every event until the bus closes (then the iteration ends). Yields to the loop every
        EVENTS_PER_YIELD events, so a backlog never starves the loop's other tasks."""
        n = 0
        while True:
            try:
                ev = await self.next_event()
            except BusError:
                return
            yield ev
            n += 1
            if n >= EVENTS_PER_YIELD:
                n = 0
                await asyncio.sleep(0)

    @property
    def clocks(self) -> tuple[Callable[[], float], Callable[[], float]]:
        """The bus's (monotonic, swarm) clocks: what its windows and stamps are measured on."""
        return self._clock, self._wall

    def members(self) -> frozenset[int]:
        return frozenset(self._members)

    # ------------------------------------------------------------------ late joiners
    async def query_initial(
        self, timeout_s: float = 1.0, epoch_id: int | None = None
    ) -> dict[int, InitialPosition]:
        self._require_open()
        for key, data in await self._query(self._keys.init_all, timeout_s):
            kind, result = self._decode_for_key(key, data)
            self._handle_decoded(key, kind, result)
        return self.initials(epoch_id)

    def initials(self, epoch_id: int | None = None) -> dict[int, InitialPosition]:
        if epoch_id is None:
            return dict(self._initials)
        return {aid: p for aid, p in self._initials.items() if p.epoch_id == epoch_id}

    async def query_epoch(self, timeout_s: float = 1.0) -> StartEpoch | None:
        self._require_open()
        for key, data in await self._query(self._keys.epoch, timeout_s):
            kind, result = self._decode_for_key(key, data)
            self._handle_decoded(key, kind, result)
        return self._epoch

    async def query_command(self, timeout_s: float = 1.0) -> Command | None:
        self._require_open()
        for key, data in await self._query(self._keys.cmd, timeout_s):
            kind, result = self._decode_for_key(key, data)
            self._handle_decoded(key, kind, result)
        return self.held_command()

    # ------------------------------------------------------------------ counters
    def counters(self) -> BusCounters:
        return BusCounters(
            received=dict(self._received),
            invalid=dict(self._invalid),
            datum_mismatch=self._datum_mismatch,
            duplicates=self._duplicates,
            overflow=self._overflow,
            published=dict(self._published),
            rejected=dict(self._rejected),
        )
