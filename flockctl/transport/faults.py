"""Faults of a bus's receive path: loss, delay, jitter, stalls and a partition, as one wrapper.

:class:`BusFaults` is what is applied; :class:`FaultyInbox` wraps a bus's delivery of received
payloads (``deliver(key, kind, result)``, the loop thread's ``_handle_decoded``): a payload is
dropped with probability ``loss``, dropped if it comes from an agent id outside the bus's
partition group (``blocked``), else delivered after ``delay_s`` plus a uniform jitter, or when
the current stall (a burst) ends. There is no second code path:
a healthy :class:`BusFaults` delivers at once, and the wrapper is the same object either way.

Only what the bus *receives* is affected (every hop of a swarm's traffic enters one bus, so a
loss of 0.3 here is a 30 % loss on each link, not twice that); the ground station's own
commands (``cmd``, no agent id) are lost and delayed like the rest but never blocked by a
partition (the operator still reaches both halves).

Used by ``flockctl agent --bus-faults FILE`` (a test hook; ``flockctl swarm`` writes the file
and sends SIGHUP at the times of its ``[[agent_event]]`` tables, docs/reliability.md).
"""

from __future__ import annotations

import hashlib
import heapq
import itertools
import json
import math
import random
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flockctl.errors import ConfigError

__all__ = ["BusFaults", "FaultyInbox", "load_bus_faults"]


@dataclass(frozen=True, slots=True)
class BusFaults:
    """Faults of one bus's receive path. Defaults = healthy.

    Attributes:
        loss: fraction of received payloads dropped, 0-1.
        delay_s: constant delay of every received payload, 0-10 s.
        blocked: agent ids whose payloads (states, p(0)) are dropped: the other side of a
            partition.
        jitter_s: each payload delayed a further uniform(0, jitter_s), 0-10 s (payloads may
            then arrive out of order, as on a radio mesh).
        burst_every_s / burst_min_s / burst_max_s: every ``burst_every_s`` (0: never) the
            path stalls for uniform(min, max) s: everything received meanwhile is withheld,
            then delivered at once when the stall ends.
    """

    loss: float = 0.0
    delay_s: float = 0.0
    blocked: frozenset[int] = frozenset()
    jitter_s: float = 0.0
    burst_every_s: float = 0.0
    burst_min_s: float = 0.0
    burst_max_s: float = 0.0

    def __post_init__(self) -> None:
        for name, hi in (("loss", 1.0), ("delay_s", 10.0), ("jitter_s", 10.0), ("burst_every_s", 3600.0),
                         ("burst_min_s", 60.0), ("burst_max_s", 60.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or not 0.0 <= v <= hi:
                raise ConfigError(f"must be a number in [0, {hi:g}], got {v!r}", key=name)
        if self.burst_every_s and not 0.0 < self.burst_max_s < self.burst_every_s:
            raise ConfigError("a burst lasts (0, burst_every_s) s: give burst_max_s", key="burst_max_s")
        if self.burst_min_s > self.burst_max_s:
            raise ConfigError("burst_min_s must not exceed burst_max_s", key="burst_min_s")

    @property
    def healthy(self) -> bool:
        return (self.loss == 0.0 and self.delay_s == 0.0 and not self.blocked and self.jitter_s == 0.0
                and self.burst_every_s == 0.0)

    _KEYS = ("loss", "delay_s", "blocked", "jitter_s", "burst_every_s", "burst_min_s", "burst_max_s")

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "bus faults") -> "BusFaults":
        extra = set(d) - set(cls._KEYS)
        if extra:
            raise ConfigError(f"{where}: unknown keys {sorted(extra)} (expected {', '.join(cls._KEYS)})")
        blocked = d.get("blocked", [])
        if not isinstance(blocked, list) or not all(
                isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in blocked):
            raise ConfigError(f"{where}: blocked must be a list of agent ids, got {blocked!r}")
        try:
            nums = {k: float(d.get(k, 0.0)) for k in cls._KEYS if k != "blocked"}
            return cls(blocked=frozenset(blocked), **nums)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from None

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"loss": self.loss, "delay_s": self.delay_s, "blocked": sorted(self.blocked)}
        for k in ("jitter_s", "burst_every_s", "burst_min_s", "burst_max_s"):
            if getattr(self, k):
                out[k] = getattr(self, k)
        return out


def load_bus_faults(path: str | Path) -> BusFaults:
    """The JSON file ``{"loss": .., "delay_s": .., "blocked": [..]}``; a missing file = healthy."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        return BusFaults()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read bus faults: {exc}") from exc
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"{p}: not JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be an object")
    return BusFaults.from_dict(data, str(p))


class FaultyInbox:
    """``deliver(key, kind, result)`` through :class:`BusFaults` (loop thread only).

    ``source_of(key, result)`` gives the agent id a payload comes from (None: no agent, e.g. a
    command); ``call_later(delay_s, fn, *args)`` schedules a delayed delivery (the loop's).

    Randomness: each payload's draws (lost? how late?) are a keyed hash of the seed, the key,
    the payload's bytes and how many times the same bytes came before, not the next numbers of
    one stream. So a payload's fate does not depend on the order payloads arrive in: two
    senders publishing at one instant may be heard in either order (a lockstep run's order of
    same-instant events is not fixed across processes), and the run is still the same. The
    stalls' lengths come from a stream of their own, drawn in time order.
    """

    def __init__(self, deliver: Callable[..., None], source_of: Callable[[str, Any], int | None],
                 call_later: Callable[..., Any], seed: int = 0,
                 now: Callable[[], float] | None = None):
        self.deliver = deliver
        self.source_of = source_of
        self.call_later = call_later
        self.now = now
        self._faults = BusFaults()
        self.seed = seed
        self.rng = random.Random(seed)  # the stalls' lengths (in time order)
        self._seen: dict[bytes, int] = {}  # digest -> times seen (bounded: the oldest forgotten)
        self._pending: list[tuple] = []  # (due, key, digest, n, kind, result): a heap
        self._order = itertools.count()
        self._timer: Any = None
        self._timer_due: float | None = None
        self.dropped = 0
        self.blocked = 0
        self.withheld = 0  # payloads held back by a stall (delivered when it ended)
        self._next_burst: float | None = None
        self._burst_until = -math.inf

    @property
    def faults(self) -> BusFaults:
        return self._faults

    @faults.setter
    def faults(self, f: BusFaults) -> None:
        self._faults = f
        self._next_burst, self._burst_until = None, -math.inf  # stalls counted from now

    def __call__(self, key: str, kind: Any, result: Any) -> None:
        f = self._faults
        if f.healthy:
            self.deliver(key, kind, result)
            return
        if f.blocked:
            src = self.source_of(key, result)
            if src is not None and src in f.blocked:
                self.blocked += 1
                return
        h = self._digest(key, result)
        u_loss, u_jitter = self._draws(h)
        if f.loss > 0.0 and u_loss < f.loss:
            self.dropped += 1
            return
        delay = f.delay_s + (u_jitter * f.jitter_s if f.jitter_s > 0.0 else 0.0)
        if f.burst_every_s > 0.0 and self.now is not None:
            now = self.now()
            if self._next_burst is None:
                self._next_burst = now + f.burst_every_s
            while now >= self._next_burst:
                self._burst_until = self._next_burst + self.rng.uniform(f.burst_min_s, f.burst_max_s)
                self._next_burst += f.burst_every_s
            if now < self._burst_until:
                self.withheld += 1
                delay = max(delay, self._burst_until - now)
        if delay <= 0.0:
            self.deliver(key, kind, result)
        elif self.now is None:
            self.call_later(delay, self.deliver, key, kind, result)
        else:
            self._hold(self.now() + delay, key, h, kind, result)

    def _hold(self, due: float, key: str, h: bytes, kind: Any, result: Any) -> None:
        """Deliver at ``due``. Payloads due at one instant (a stall's end, one constant delay) go
        in the order (due, key, digest), not in the order they came: one timer for the earliest."""
        heapq.heappush(self._pending, (due, key, h, next(self._order), kind, result))
        if self._timer_due is None or due < self._timer_due:
            if self._timer is not None:
                self._timer.cancel()
            self._timer_due = due
            self._timer = self.call_later(max(due - self.now(), 0.0), self._release)

    def _release(self) -> None:
        self._timer = self._timer_due = None
        now = self.now()
        while self._pending and self._pending[0][0] <= now + 1e-7:
            _, key, _, _, kind, result = heapq.heappop(self._pending)
            self.deliver(key, kind, result)
        if self._pending:
            due = self._pending[0][0]
            self._timer_due = due
            self._timer = self.call_later(max(due - now, 0.0), self._release)

    @property
    def pending(self) -> int:
        """Payloads held back, not delivered yet."""
        return len(self._pending)

    _SEEN_CAP = 8192

    def _digest(self, key: str, result: Any) -> bytes:
        """A payload's identity: a keyed hash of (seed, key, bytes, how many times the same came
        before); its draws and its place among payloads due at one instant."""
        raw = getattr(result, "raw", None)
        body = bytes(raw) if raw is not None else repr(result).encode()
        h = hashlib.blake2b(key.encode() + b"\0" + body, digest_size=16,
                            key=struct.pack("<q", self.seed)).digest()
        n = self._seen.pop(h, 0)
        self._seen[h] = n + 1
        if len(self._seen) > self._SEEN_CAP:
            del self._seen[next(iter(self._seen))]
        if n:
            h = hashlib.blake2b(struct.pack("<q", n), digest_size=16, key=h).digest()
        return h

    @staticmethod
    def _draws(h: bytes) -> tuple[float, float]:
        """Two uniforms in [0, 1) from a payload's digest (loss, jitter)."""
        a, b = struct.unpack("<QQ", h)
        return a / 2.0**64, b / 2.0**64
