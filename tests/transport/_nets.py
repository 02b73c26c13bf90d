"""Networks for the NeighborBus contract suite: one per adapter, same interface.

A ``Net`` makes buses that can all reach each other and can inject raw bytes on a key (a foreign,
possibly hostile, publisher). The Zenoh net runs real sessions: peer mode, multicast scouting
off, each bus listening on its own free tcp/127.0.0.1 port and connecting explicitly to every
bus made before it.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from typing import Any

from flockctl.frames import Datum
from flockctl.ports import free_tcp_port
from flockctl.transport import AgentState, Lifecycle, MemoryBus, MemoryHub, ZenohConfig
from flockctl.transport._base import BusBase

DATUM = Datum(47.397742, 8.545594, 488.0)


async def wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0, poll_s: float = 0.01) -> None:
    """Wait until ``predicate()`` is true; fail the test after ``timeout_s``."""
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(poll_s)


async def wait_heard(bus: BusBase, peers: tuple[BusBase, ...], timeout_s: float = 5.0) -> None:
    """Wait until every agent of ``peers`` is a member of ``bus``, each publishing a state (at
    rest at (id, 0, 10), its own clock's time) every 10 ms meanwhile: with security on, a
    liveliness token alone never makes a member (an authenticated state must come with it)."""
    want = {p.agent_id for p in peers}
    seq = 0
    async with asyncio.timeout(timeout_s):
        while not want <= bus.members():
            seq += 1
            for p in peers:
                wall = p.clocks[1]
                p.publish_state(AgentState(agent_id=p.agent_id, seq=seq, t_s=wall(),
                                           pos_enu_m=(float(p.agent_id), 0.0, 10.0),
                                           lifecycle=Lifecycle.FLOCKING))
            bus.drain()
            await asyncio.sleep(0.01)


class MemoryNet:
    name = "memory"

    def __init__(self) -> None:
        self.hub = MemoryHub()

    def make(self, agent_id: int | None, *, swarm: str = "alpha", datum: Datum | int = DATUM,
             dims: int = 3, **kw: Any) -> BusBase:
        return MemoryBus(self.hub, swarm, agent_id, datum, dims=dims, **kw)

    async def inject_raw(self, key: str, data: bytes) -> None:
        self.hub.put(key, data)

    async def aclose(self) -> None:
        pass


class ZenohNet:
    name = "zenoh"

    def __init__(self) -> None:
        self.endpoints: list[str] = []
        self._raw: Any = None

    def config(self, **over: Any) -> ZenohConfig:
        port = free_tcp_port()
        cfg = ZenohConfig(
            mode="peer",
            listen=(f"tcp/127.0.0.1:{port}",),
            connect=tuple(self.endpoints),
            multicast_scouting=False,
            gossip_scouting=False,
            lease_ms=2000,
            **over,
        )
        self.endpoints.append(f"tcp/127.0.0.1:{port}")
        return cfg

    def make(self, agent_id: int | None, *, swarm: str = "alpha", datum: Datum | int = DATUM,
             dims: int = 3, **kw: Any) -> BusBase:
        from flockctl.transport import ZenohBus

        return ZenohBus(swarm, agent_id, datum, dims=dims, config=self.config(), **kw)

    async def inject_raw(self, key: str, data: bytes) -> None:
        """Publish raw bytes from a plain zenoh session (not a bus), connected to every bus."""
        import zenoh

        from flockctl.transport.zenoh_bus import zenoh_config

        if self._raw is None:
            cfg = ZenohConfig(mode="peer", connect=tuple(self.endpoints), multicast_scouting=False,
                              gossip_scouting=False, listen=(f"tcp/127.0.0.1:{free_tcp_port()}",))
            self._raw = await asyncio.to_thread(zenoh.open, zenoh_config(cfg))
            await wait_for(lambda: len(self._raw.info.peers_zid()) >= len(self.endpoints))
        self._raw.put(key, data)

    async def aclose(self) -> None:
        if self._raw is not None:
            await asyncio.to_thread(self._raw.close)


@contextlib.asynccontextmanager
async def opened(*buses: BusBase) -> AsyncIterator[tuple[BusBase, ...]]:
    async with contextlib.AsyncExitStack() as stack:
        for b in buses:
            await stack.enter_async_context(b)
        yield buses
