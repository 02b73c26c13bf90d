"""In-memory NeighborBus: several buses on one asyncio loop, joined by a shared MemoryHub.

Same semantics as the Zenoh adapter (it runs the same contract suite): payloads are encoded
and decoded as on the wire, delivery is asynchronous (scheduled on the loop, never re-entrant),
a bus never hears itself, late joiners query the other buses' caches, and liveliness is a token
per agent that disappears when its bus closes (or when ``hub.drop(bus)`` simulates a crash).

    hub = MemoryHub()
    async with MemoryBus(hub, "alpha", 1, datum) as a, MemoryBus(hub, "alpha", 2, datum) as b:
        a.publish_state(AgentState(agent_id=1, seq=0, t_s=0.0, pos_enu_m=(0.0, 0.0, 10.0)))
        event = await b.next_event()
"""

from __future__ import annotations

import asyncio
import contextvars
from collections.abc import Callable
from typing import Any

from flockctl import clock as _clock
from flockctl.errors import BusError
from flockctl.frames import Datum
from flockctl.transport._base import BusBase

__all__ = ["MemoryHub", "MemoryBus"]


class MemoryHub:
    """The shared medium of MemoryBus instances (one per test / simulated network)."""

    def __init__(self) -> None:
        self._buses: list[MemoryBus] = []
        self._tokens: dict[str, MemoryBus] = {}

    def _others(self, sender: MemoryBus | None, key: str) -> list[MemoryBus]:
        return [b for b in self._buses if b is not sender and key.startswith(b.keys.root + "/")]

    def _subscribers(self, sender: MemoryBus | None, key: str) -> list[MemoryBus]:
        return [b for b in self._others(sender, key) if b._wants_key(key)]

    def _attach(self, bus: MemoryBus) -> None:
        self._buses.append(bus)
        # Liveliness history: the newcomer hears every existing token of its swarm.
        for key in list(self._tokens):
            if key.startswith(bus.keys.root + "/"):
                bus._schedule_alive(key, True)

    def _detach(self, bus: MemoryBus) -> None:
        if bus in self._buses:
            self._buses.remove(bus)
        for key, owner in list(self._tokens.items()):
            if owner is bus:
                self._undeclare_token(key)

    def _declare_token(self, key: str, owner: MemoryBus) -> None:
        self._tokens[key] = owner
        for b in self._others(owner, key):
            b._schedule_alive(key, True)

    def _undeclare_token(self, key: str) -> None:
        owner = self._tokens.pop(key, None)
        for b in self._others(owner, key):
            b._schedule_alive(key, False)

    def put(self, key: str, data: bytes, *, sender: MemoryBus | None = None) -> None:
        """Deliver raw bytes on ``key`` to every other bus whose key space contains it.

        Called by buses; call it directly to act as a foreign (e.g. garbage) publisher.
        """
        payload = bytes(data)
        for b in self._subscribers(sender, key):
            b._schedule_raw(key, payload)

    def query(self, selector_root: str, sender: MemoryBus) -> list[tuple[str, bytes]]:
        """Replies of every other bus's caches under ``selector_root`` (init or epoch)."""
        replies: list[tuple[str, bytes]] = []
        for b in self._others(sender, selector_root):
            replies.extend(b._serve(selector_root))
        return replies

    def drop(self, bus: MemoryBus) -> None:
        """Simulate a crash of ``bus``'s process: it vanishes from the hub (tokens included)."""
        self._detach(bus)


class MemoryBus(BusBase):
    """NeighborBus over a MemoryHub. Arguments as BusBase, plus the hub first."""

    def __init__(
        self,
        hub: MemoryHub,
        swarm: str,
        agent_id: int | None,
        datum: Datum | int,
        *,
        dims: int = 3,
        max_queued_states: int = 4096,
        clock: Callable[[], float] = _clock.monotonic,
        state_source: str = "direct",
        relay_period_s: float | None = None,
        **guards: Any,
    ) -> None:
        super().__init__(swarm, agent_id, datum, dims=dims, max_queued_states=max_queued_states,
                         clock=clock, state_source=state_source, relay_period_s=relay_period_s,
                         **guards)
        self._hub = hub

    async def _open_transport(self) -> None:
        # deliveries run in the context of the task that opened the bus (its owner's), not the
        # sender's: what they log is the receiver's (a lockstep run's per-agent logs)
        self._context = contextvars.copy_context()
        self._hub._attach(self)
        if self.agent_id is not None:
            self._hub._declare_token(self.keys.alive(self.agent_id), self)

    async def _close_transport(self) -> None:
        self._hub._detach(self)

    def _put(self, key: str, data: bytes, *, reliable: bool) -> None:
        if self not in self._hub._buses:
            raise BusError("memory bus is detached from its hub")
        self._hub.put(key, data, sender=self)

    async def _query(self, selector: str, timeout_s: float) -> list[tuple[str, bytes]]:
        await asyncio.sleep(0)  # a query is asynchronous, as on a network
        root = selector.removesuffix("/*")
        return self._hub.query(root, self)

    # hub -> bus, always through the loop (never re-entrant)
    def _schedule_raw(self, key: str, data: bytes) -> None:
        if self._loop is not None:
            self._loop.call_soon(self._handle_raw, key, data, context=self._context)

    def _schedule_alive(self, key: str, alive: bool) -> None:
        agent_id = self.keys.parse_alive(key)
        if agent_id is not None and self._loop is not None:
            self._loop.call_soon(self._handle_alive, agent_id, alive, context=self._context)

    def _serve(self, root: str) -> list[tuple[str, bytes]]:
        if root == self.keys.epoch:
            return [self._epoch_snapshot] if self._epoch_snapshot is not None else []
        if root == self.keys.cmd:
            return [self._cmd_snapshot] if self._cmd_snapshot is not None else []
        if root == self.keys.root + "/init":
            return list(self._init_snapshot)
        return []
