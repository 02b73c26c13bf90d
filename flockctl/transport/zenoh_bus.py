"""Zenoh adapter of the NeighborBus port (eclipse-zenoh 1.x). The only module importing zenoh.

One Zenoh session per bus, declaring:
    subscriber   flock/<swarm>/**          (remote origin only: a bus never hears itself)
    queryables   flock/<swarm>/init/*, flock/<swarm>/epoch, flock/<swarm>/cmd   served from
                 immutable snapshots (the p(0)s, the epoch, the running steering command)
    liveliness   token flock/<swarm>/alive/<id>; subscriber flock/<swarm>/alive/* with history
    publisher    flock/<swarm>/state/<id>  best effort, congestion DROP, batched (not express:
                 express = one write per sample; measured to drop 60 % at N = 30 via a router)

Threading: Zenoh runs callbacks on its own threads. They only decode (pure) and hand off to the
bus's event loop with ``loop.call_soon_threadsafe``; queryables reply from a snapshot tuple that
the loop replaces atomically. No callback blocks or touches loop state; the only Zenoh call made
in a callback is a queryable answering its own query.

Polled receive (``receive_poll_s``, what the agent uses): the data subscribers queue samples in
a Zenoh ring channel instead (bounded, the oldest dropped first) and the loop thread takes them
out, decodes and delivers them: in ``drain()`` (the agent calls it at the start of every control
tick, so the tick sees everything received before it) and from the bus's own poll, a loop timer
due ``receive_poll_s`` after the last drain. A consumer that drains on its own schedule (the
agent's control tick) pushes that poll back with ``defer_poll(s)``: the poll then runs only if
the consumer falls silent for ``s``, not between its drains. No Python thread per sample and no
loop wake-up per sample: measured, this is most of the agent's receive cost
(docs/performance.md, "Agent process CPU").
Opening and closing run in a worker thread, bounded by ``ZenohConfig.open_timeout_s`` /
``close_timeout_s``.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import os
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from flockctl import clock as _clock
from flockctl.errors import BusError, PayloadError
from flockctl.frames import Datum
from flockctl.transport._base import MAX_RAW_BYTES, BusBase
from flockctl.transport.config import ZenohConfig

__all__ = ["AGENT_POLL_S", "AGENT_RUNTIME", "ZenohBus", "use_runtime", "zenoh_config"]

logger = logging.getLogger(__name__)

#: Payloads waiting for the loop beyond this many are dropped in the receiving thread.
_MAX_INBOX = 8192
#: Payloads handled per loop turn.
_FLUSH_BATCH = 256
#: Polled receive (receive_poll_s): samples taken per subscriber (key) and drain() call at most
#: (the rest wait for the next, so a flood never holds one control tick long, and a flood on one
#: key never starves another: commands); each ring channel holds _MAX_INBOX.
_DRAIN_BATCH = 1024
#: The poll period of an agent's bus ("auto"): well under a 20 Hz control period; the agent
#: drains at every tick anyway, this serves the states without a tick (IDLE, CONNECTING).
AGENT_POLL_S = 0.02
#: Replies kept per query (p(0)s of a large swarm, from several caches).
_MAX_REPLIES = 8192
#: Zenoh's runtime layout for a process that hosts one agent (``flockctl agent``): the network
#: receive and transmit work handed over to the app runtime, so one Zenoh worker thread does it
#: all instead of four (rx-0, rx-1, tx-0, app-0). Measured on a quiet machine: the agent process
#: ~1 point of a core less (~20 %; within the noise on a loaded one: docs/performance.md, "Agent
#: process CPU"); one agent's session carries ~1000 samples/s, far below one thread's capacity.
#: Observers (ground station, router, relay) keep Zenoh's defaults.
AGENT_RUNTIME = "(rx: (handover: app), tx: (handover: app))"
_sessions_opened = False  # whether this process opened a Zenoh session (its runtime is fixed)
_PUT = zenoh.SampleKind.PUT  # looked up once, not twice per received sample


def use_runtime(spec: str) -> bool:
    """Set Zenoh's runtime layout (the ``ZENOH_RUNTIME`` environment variable, read when the
    process opens its first session) for this process. An operator's own ``ZENOH_RUNTIME`` wins;
    after a session was opened it is too late. Returns whether ``spec`` is now in force."""
    current = os.environ.get("ZENOH_RUNTIME")
    if current is not None:
        return current == spec
    if _sessions_opened:
        return False
    os.environ["ZENOH_RUNTIME"] = spec
    return True


def zenoh_config(config: ZenohConfig) -> zenoh.Config:
    """ZenohConfig -> zenoh.Config. Raises BusError if Zenoh refuses a setting."""
    zc = zenoh.Config()
    for key, value in config.json5_items():
        try:
            zc.insert_json5(key, value)
        except zenoh.ZError as exc:
            raise BusError(f"zenoh rejected setting {key}={value}: {exc}") from None
    return zc


class ZenohBus(BusBase):
    """NeighborBus over Zenoh.

    Args:
        swarm, agent_id, datum, dims, max_queued_states, clock: as :class:`BusBase`.
        config: the Zenoh session settings (peer + multicast scouting by default).
        handoff_window_s: received samples are handed to the loop in batches: one loop wake-up
            per burst (default 0), or at most one per this window (fewer wake-ups under heavy
            fan-in, at most this much added latency; measured: 5 ms cut receive CPU ~20 %).
        receive_poll_s: None: data samples arrive by callbacks (above); a period in
            [0.001, 0.1] s: polled receive, at least this often and on every ``drain()``;
            "auto" (default): polled every AGENT_POLL_S for a bus with its own agent id (an
            agent's), callbacks for an observer (ground station, relay, recorder).
    """

    def __init__(
        self,
        swarm: str,
        agent_id: int | None,
        datum: Datum | int,
        *,
        config: ZenohConfig | None = None,
        handoff_window_s: float = 0.0,
        dims: int = 3,
        max_queued_states: int = 4096,
        clock: Callable[[], float] = _clock.monotonic,
        state_source: str = "direct",
        relay_period_s: float | None = None,
        receive_poll_s: float | str | None = "auto",
        **guards: Any,
    ) -> None:
        super().__init__(swarm, agent_id, datum, dims=dims, max_queued_states=max_queued_states,
                         clock=clock, state_source=state_source, relay_period_s=relay_period_s,
                         **guards)
        self._config = config if config is not None else ZenohConfig()
        if not isinstance(handoff_window_s, (int, float)) or not 0.0 <= handoff_window_s <= 0.1:
            raise BusError(f"handoff_window_s must be in [0, 0.1] s, got {handoff_window_s!r}")
        self._handoff_window_s = float(handoff_window_s)
        if receive_poll_s == "auto":
            receive_poll_s = AGENT_POLL_S if agent_id is not None else None
        if receive_poll_s is not None and (isinstance(receive_poll_s, bool)
                                           or not isinstance(receive_poll_s, (int, float))
                                           or not 0.001 <= receive_poll_s <= 0.1):
            raise BusError(f"receive_poll_s must be None or in [0.001, 0.1] s, got {receive_poll_s!r}")
        self._receive_poll_s = None if receive_poll_s is None else float(receive_poll_s)
        self._polled: list[Any] = []  # the data subscribers with a ring channel (polled receive)
        self._poll_timer: asyncio.TimerHandle | None = None  # the bus's own poll, when due
        self._session: zenoh.Session | None = None
        self._state_pub: zenoh.Publisher | None = None
        self._declared: list[Any] = []
        # Hand-off from Zenoh's threads to the loop: decoded samples queue here, and one
        # call_soon_threadsafe per burst (not per sample) wakes the loop to handle them.
        self._inbox: collections.deque[tuple[str, Any, Any]] = collections.deque()
        self._inbox_lock = threading.Lock()
        self._flush_scheduled = False
        self._inbox_dropped = 0

    @property
    def config(self) -> ZenohConfig:
        return self._config

    @property
    def session(self) -> zenoh.Session | None:
        """The underlying session (for diagnostics only)."""
        return self._session

    # ------------------------------------------------------------------ open / close
    async def _open_transport(self) -> None:
        with self._inbox_lock:  # nothing left over from a previous session of this object
            self._inbox.clear()
            self._flush_scheduled = False
        zc = zenoh_config(self._config)
        global _sessions_opened
        _sessions_opened = True
        try:
            async with asyncio.timeout(self._config.open_timeout_s):
                session = await asyncio.to_thread(zenoh.open, zc)
        except TimeoutError:
            raise BusError(f"zenoh session did not open within {self._config.open_timeout_s} s") from None
        except zenoh.ZError as exc:
            raise BusError(f"zenoh session failed to open ({self._config.mode}): {exc}") from None
        self._session = session
        try:
            self._declare(session)
        except zenoh.ZError as exc:
            await self._close_transport()
            raise BusError(f"zenoh declarations failed: {exc}") from None
        if self._polled:
            self._arm_poll(self._receive_poll_s or 0.0)

    def _declare(self, s: zenoh.Session) -> None:
        keys = self.keys
        remote = zenoh.Locality.REMOTE
        if self.state_source == "direct":
            data_keys = [keys.all]  # state/*, init/*, epoch, cmd (digests are ignored)
        else:  # neighbours' states come from the relay's digest only
            data_keys = [keys.init_all, keys.epoch, keys.cmd, keys.digest]
        for key in data_keys:
            if self._receive_poll_s is not None:
                sub = s.declare_subscriber(key, zenoh.handlers.RingChannel(_MAX_INBOX), allowed_origin=remote)
                self._polled.append(sub)
            else:
                sub = s.declare_subscriber(key, zenoh.handlers.Callback(self._on_sample), allowed_origin=remote)
            self._declared.append(sub)
        self._declared.append(
            s.declare_queryable(keys.init_all, zenoh.handlers.Callback(self._on_query_init), allowed_origin=remote)
        )
        self._declared.append(
            s.declare_queryable(keys.epoch, zenoh.handlers.Callback(self._on_query_epoch), allowed_origin=remote)
        )
        self._declared.append(
            s.declare_queryable(keys.cmd, zenoh.handlers.Callback(self._on_query_cmd), allowed_origin=remote)
        )
        liveliness = s.liveliness()
        self._declared.append(
            liveliness.declare_subscriber(keys.alive_all, zenoh.handlers.Callback(self._on_alive), history=True)
        )
        if self.agent_id is not None:
            self._declared.append(liveliness.declare_token(keys.alive(self.agent_id)))
            self._state_pub = s.declare_publisher(
                keys.state(self.agent_id),
                congestion_control=zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.BEST_EFFORT,
            )
            self._declared.append(self._state_pub)

    async def _close_transport(self) -> None:
        timer, self._poll_timer = self._poll_timer, None
        if timer is not None:
            timer.cancel()
        session, self._session = self._session, None
        declared, self._declared = self._declared, []
        self._polled = []
        self._state_pub = None
        if session is None:
            return

        def close() -> None:
            for obj in reversed(declared):  # token first: peers see us leave at once
                try:
                    obj.undeclare()
                except Exception:  # noqa: BLE001 - best effort
                    pass
            session.close()

        try:
            async with asyncio.timeout(self._config.close_timeout_s):
                await asyncio.to_thread(close)
        except TimeoutError:
            logger.warning("zenoh session did not close within %s s; abandoned", self._config.close_timeout_s)

    # ------------------------------------------------------------------ send
    def _put(self, key: str, data: bytes, *, reliable: bool) -> None:
        session = self._session
        if session is None:
            raise BusError("zenoh session is closed")
        try:
            if not reliable and self._state_pub is not None and key == self.keys.state(self.agent_id):
                self._state_pub.put(data)
            elif reliable:
                session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
            else:
                session.put(key, data, congestion_control=zenoh.CongestionControl.DROP)
        except zenoh.ZError as exc:
            raise BusError(f"zenoh put on {key} failed: {exc}") from None

    async def _query(self, selector: str, timeout_s: float) -> list[tuple[str, bytes]]:
        session = self._session
        if session is None:
            raise BusError("zenoh session is closed")
        loop = asyncio.get_running_loop()
        done: asyncio.Future[None] = loop.create_future()
        replies: list[tuple[str, bytes]] = []

        def on_reply(reply: zenoh.Reply) -> None:  # foreign thread: copy out, hand off
            sample = reply.ok
            if sample is None or len(replies) >= _MAX_REPLIES or len(sample.payload) > MAX_RAW_BYTES:
                return  # bounded: a stranger answering with a flood cannot grow it
            item = (str(sample.key_expr), sample.payload.to_bytes())
            _call_soon(loop, replies.append, item)

        def on_done() -> None:  # foreign thread
            _call_soon(loop, _resolve, done)

        try:
            session.get(
                selector,
                zenoh.handlers.Callback(on_reply, on_done),
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout_s,
            )
        except zenoh.ZError as exc:
            raise BusError(f"zenoh query {selector} failed: {exc}") from None
        try:
            async with asyncio.timeout(timeout_s + 1.0):
                await done
        except TimeoutError:
            logger.warning("query %s did not finish within %.1f s; using %d replies", selector,
                           timeout_s + 1.0, len(replies))
        return list(replies)

    # ------------------------------------------------------------------ callbacks (foreign threads)
    def _on_sample(self, sample: zenoh.Sample) -> None:
        loop = self._loop
        if loop is None or (got := self._decode_sample(sample)) is None:
            return
        key, kind, result = got
        if len(self._inbox) >= _MAX_INBOX:  # the loop is behind: drop here, not in memory
            self._inbox_dropped += 1
            return
        self._inbox.append((key, kind, result))  # deque.append is atomic
        with self._inbox_lock:
            if self._flush_scheduled:
                return  # a flush is already on its way: one loop wake-up serves a burst
            self._flush_scheduled = True
        if self._handoff_window_s > 0.0:
            _call_soon(loop, loop.call_later, self._handoff_window_s, self._flush_inbox)
        else:
            _call_soon(loop, self._flush_inbox)

    # ------------------------------------------------------------------ polled receive (loop thread)
    @property
    def receive_poll_s(self) -> float | None:
        """The polled receive's period (None: callbacks)."""
        return self._receive_poll_s

    def drain(self) -> int:
        """Loop thread: take the samples the polled subscribers hold now (at most _DRAIN_BATCH each),
        decode and deliver them as the callbacks would. Returns how many; 0 without polling. The
        bus's own poll is then due ``receive_poll_s`` later (at once if a batch was full)."""
        n = 0
        full = False
        receive = self._receive_batch
        for sub in self._polled:  # a budget per key: a flood of states never starves commands
            k = 0
            batch: list[tuple[str, bytes]] = []  # in order; handed over at once (_receive_batch)
            while k < _DRAIN_BATCH:
                try:
                    sample = sub.try_recv()
                except zenoh.ZError:  # undeclared meanwhile (closing)
                    break
                if sample is None:
                    break
                k += 1
                if sample.kind != _PUT:
                    continue
                try:
                    key, payload = str(sample.key_expr), sample.payload
                    size = len(payload)
                    data = payload.to_bytes() if size <= MAX_RAW_BYTES else None  # never copy a huge one
                except Exception:  # noqa: BLE001 - a malformed sample never breaks the loop
                    continue
                if data is None:  # refused by its length, in its place in the order
                    receive(batch)
                    batch = []
                    self._handle_decoded(key, self.keys.segment_kind(key), PayloadError(
                        f"payload of {size} bytes exceeds {MAX_RAW_BYTES}"))
                    continue
                batch.append((key, data))
            receive(batch)
            n += k
            full = full or k >= _DRAIN_BATCH
        if self._polled and self._session is not None:
            self._arm_poll(0.0 if full else self._receive_poll_s or 0.0)  # a full batch: the rest next turn
        return n

    def defer_poll(self, within_s: float) -> None:
        """Loop thread: the caller drains again within ``within_s`` (an agent's control tick): the
        bus's own poll waits until then (never less than ``receive_poll_s``), so it runs only if
        the caller falls silent. Without polled receive: nothing."""
        if self._poll_timer is not None and self._receive_poll_s is not None:
            self._arm_poll(max(float(within_s), self._receive_poll_s))

    def _arm_poll(self, delay_s: float) -> None:
        loop = self._loop
        if loop is None:
            return
        if self._poll_timer is not None:
            self._poll_timer.cancel()  # a cancelled timer never wakes the loop
        self._poll_timer = loop.call_later(delay_s, self._poll)

    def _poll(self) -> None:
        """The bus's own poll (a loop timer): drain, which arms the next one."""
        self._poll_timer = None
        if self._session is None:
            return
        try:
            self.drain()
        except Exception:  # noqa: BLE001 - the poller never dies of one bad sample
            logger.exception("bus poll failed")
            self._arm_poll(self._receive_poll_s or 0.0)

    def _decode_sample(self, sample: zenoh.Sample) -> tuple[str, Any, Any] | None:
        """Any thread: a PUT sample decoded for its key, ``(key, kind, message or error)``, and
        its raw bytes (and that message) handed to the taps (the recorder); None for anything else. Never raises
        (into Zenoh's thread or the loop)."""
        if sample.kind != _PUT:
            return None
        try:
            key = str(sample.key_expr)
            payload = sample.payload
            size = len(payload)
            data = None
            if size > MAX_RAW_BYTES:  # never copy a huge payload: refuse it by its length
                kind, result = self.keys.segment_kind(key), PayloadError(
                    f"payload of {size} bytes exceeds {MAX_RAW_BYTES}")
            else:
                data = payload.to_bytes()
                kind, result = self._decode_for_key(key, data)
        except Exception:  # noqa: BLE001 - a malformed sample never breaks a thread or the loop
            return None
        if self._taps and data is not None:  # the recorder: raw bytes as received, decoded once
            self._tap(key, data, False, getattr(result, "msg", None))
        return key, kind, result

    def _flush_inbox(self) -> None:
        """Loop thread: handle what the callbacks handed off since the last flush, at most
        _FLUSH_BATCH per loop turn (a flood never holds the loop: the rest waits a turn)."""
        with self._inbox_lock:
            self._flush_scheduled = False
        inbox = self._inbox
        if self._inbox_dropped:
            n, self._inbox_dropped = self._inbox_dropped, 0
            self._overflow += n
            self._rlog.warning("inbox", "receive backlog full: dropped %d payloads", n)
        for _ in range(_FLUSH_BATCH):
            if not inbox:
                return
            self._handle_decoded(*inbox.popleft())
        with self._inbox_lock:
            if self._flush_scheduled:
                return
            self._flush_scheduled = True
        loop = self._loop
        if loop is not None:
            loop.call_soon(self._flush_inbox)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        loop = self._loop
        if loop is None:
            return
        agent_id = self.keys.parse_alive(str(sample.key_expr))
        if agent_id is not None:
            _call_soon(loop, self._handle_alive, agent_id, sample.kind == zenoh.SampleKind.PUT)

    def _reply_from(self, query: zenoh.Query, items: tuple[tuple[str, bytes], ...]) -> None:
        try:
            with query:
                wanted = query.key_expr
                for key, data in items:
                    if wanted.intersects(key):
                        query.reply(key, data)
        except Exception:  # noqa: BLE001 - never raise into zenoh
            logger.debug("reply to %s failed", query, exc_info=True)

    def _on_query_init(self, query: zenoh.Query) -> None:
        self._reply_from(query, self._init_snapshot)

    def _on_query_epoch(self, query: zenoh.Query) -> None:
        snap = self._epoch_snapshot
        self._reply_from(query, (snap,) if snap is not None else ())

    def _on_query_cmd(self, query: zenoh.Query) -> None:
        snap = self._cmd_snapshot
        self._reply_from(query, (snap,) if snap is not None else ())


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


def _call_soon(loop: asyncio.AbstractEventLoop, fn: Callable[..., Any], *args: Any) -> None:
    """Hand off to the loop from a foreign thread; a closed loop is ignored (shutdown)."""
    try:
        loop.call_soon_threadsafe(fn, *args)
    except RuntimeError:
        pass
