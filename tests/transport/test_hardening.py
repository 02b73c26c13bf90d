"""Issue 11's findings, each as a regression test: what strangers on the bus could do.

A hostile node is a raw publisher on the swarm's key space (``net.inject_raw`` / the hub);
the buses are real (in-memory for the fast cases, real Zenoh where the adapter matters).
"""

from __future__ import annotations

import asyncio
import itertools
import time

import pytest

from flockctl.agent.table import NeighbourTable
from flockctl.transport import (
    AgentState,
    Codec,
    Command,
    CommandKind,
    InitialPosition,
    Lifecycle,
    MemoryBus,
    MemoryHub,
    StartEpoch,
)
from flockctl.transport._base import MAX_COMMAND_IDS, MAX_RAW_BYTES
from flockctl.transport.guard import BusLimits, StateGate, command_time_verdict, epoch_verdict

from ._nets import DATUM, ZenohNet, opened, wait_for

pytestmark = pytest.mark.timeout(60)

CODEC = Codec("alpha", DATUM.tag, 3)
NOW = 1.8e9


_STAMPS = itertools.count()


def st(agent_id: int, seq: int, pos=(1.0, 2.0, 10.0), t_s: float | None = None) -> AgentState:
    """A state; by default measured after every state made before it (1 ms apart)."""
    t_s = 100.0 + 0.001 * next(_STAMPS) if t_s is None else t_s
    return AgentState(agent_id=agent_id, seq=seq, t_s=t_s, pos_enu_m=pos, lifecycle=Lifecycle.FLOCKING)


def inject(hub: MemoryHub, key: str, msg) -> None:
    hub.put(key, CODEC.encode(msg))


async def settle() -> None:
    for _ in range(3):
        await asyncio.sleep(0)


# ---------------------------------------------------------------------- one id, two senders


async def test_far_ahead_sequence_cannot_take_a_real_agents_slot():
    """Finding: a forger with a real id and a far-ahead sequence number held the slot at
    1 message/s; the real agent became invisible. Now the real agent's states keep coming."""
    hub = MemoryHub()
    async with opened(MemoryBus(hub, "alpha", 1, DATUM), MemoryBus(hub, "alpha", 2, DATUM)) as (a, b):
        table = NeighbourTable(1, 2, timeout_s=1.5)
        real_pos = (5.0, 0.0, 10.0)
        for k in range(60):  # 3 s of the real agent at 20 Hz, a forgery every second
            b.publish_state(st(2, 100 + k, real_pos))
            if k % 20 == 10:
                inject(hub, "flock/alpha/state/2", st(2, 100 + k + 0x7FFF0000, (0.3, 0.0, 10.0)))
            await settle()
            for ev in a.poll_events():
                if isinstance(ev, AgentState):
                    table.update_state(ev, time.monotonic())
        assert tuple(table.entries[2].pos_m) == real_pos
        assert table.entries[2].seq == 159
        assert a.counters().rejected.get("sequence", 0) >= 3


def test_contested_slot_resynchronises_but_never_teleports():
    """The forger came first with a far-ahead sequence: the real agent's stream re-synchronises
    the slot, but its position 3 m away is a move the speed gate (5 m/s, 0.2 s of burst credit:
    at most 1 m at once) refuses; the slot passes to the real agent only once the forger's
    state is stale (1.5 s), never by a jump."""
    gate = StateGate(BusLimits(max_neighbor_speed_m_s=5.0, contest_limit=5, speed_credit_s=0.2))
    assert gate.admit(st(2, 0x7FFFFFF0, (0.3, 0.0, 10.0)), 0.0) is None
    verdicts = [gate.admit(st(2, 10 + k, (3.3, 0.0, 10.0)), 0.05 * (k + 1)) for k in range(40)]
    assert verdicts[4].startswith("contested")
    assert all(v is not None and v.startswith("moved") for v in verdicts[5:30])
    assert verdicts[30] is None  # t = 1.5 s + one period: the forger's slot is stale
    # and within a real stream, a move is paid by elapsed time: 1 m at once, then 0.25 m/period
    t, x = 2.0, 3.3
    for k in range(20):
        t += 0.05
        x += 0.25
        assert gate.admit(st(2, 50 + k, (x, 0.0, 10.0)), t) is None
    assert gate.admit(st(2, 70, (x + 1.5, 0.0, 10.0)), t + 0.05) is not None


# ---------------------------------------------------------------------- floods


async def test_flood_of_fake_ids_does_not_grow_any_table():
    """Finding: 10,000 fake ids grew every neighbour table to 10,005 entries."""
    hub = MemoryHub()
    lim = BusLimits(max_neighbors=64)
    async with opened(MemoryBus(hub, "alpha", 1, DATUM, limits=lim)) as (a,):
        table = NeighbourTable(1, 2, timeout_s=1.5, max_entries=64)
        for i in range(10_000):
            inject(hub, f"flock/alpha/state/{i + 2}", st(i + 2, 1))
            inject(hub, f"flock/alpha/init/{i + 2}", InitialPosition(agent_id=i + 2, epoch_id=1,
                                                                      pos0_enu_m=(1.0, 1.0, 0.0)))
            if i % 500 == 0:
                await settle()
                for ev in a.poll_events():
                    if isinstance(ev, AgentState):
                        table.update_state(ev, time.monotonic())
        await settle()
        for ev in a.poll_events():
            if isinstance(ev, AgentState):
                table.update_state(ev, time.monotonic())
        assert len(table) <= 64 and len(a._gate) <= 64
        assert len(a._initials) <= a.limits.max_cached_initials
        assert len(a._init_snapshot) <= a.limits.max_cached_initials
        assert a.counters().rejected["full"] >= 9000  # (a stale slot frees after 1.5 s)


async def test_flood_of_command_ids_is_bounded():
    hub = MemoryHub()
    async with opened(MemoryBus(hub, "alpha", 1, DATUM)) as (a,):
        for i in range(5 * MAX_COMMAND_IDS):
            inject(hub, "flock/alpha/cmd", Command(kind=CommandKind.HOLD, command_id=i))
        await settle()
        assert len(a._cmd_seen) <= MAX_COMMAND_IDS
        events = a.poll_events()
        assert len(events) <= a._max_queued_states + a.limits.max_queued_events


async def test_flood_from_one_real_id_cannot_move_it_faster_than_a_vehicle():
    """A flood of states of one id walking 1 m per message: the bus lets the neighbour move at
    most max_neighbor_speed x elapsed time (+ the burst credit)."""
    hub = MemoryHub()
    lim = BusLimits(max_neighbor_speed_m_s=5.0, speed_credit_s=0.2)
    async with opened(MemoryBus(hub, "alpha", 1, DATUM, limits=lim)) as (a,):
        t0 = time.monotonic()
        inject(hub, "flock/alpha/state/2", st(2, 1, (0.0, 0.0, 10.0)))
        for k in range(1, 2000):
            inject(hub, "flock/alpha/state/2", st(2, 1 + k % 900, (float(k), 0.0, 10.0)))
            if k % 100 == 0:
                await settle()
        await settle()
        elapsed = time.monotonic() - t0
        xs = [ev.pos_enu_m[0] for ev in a.poll_events() if isinstance(ev, AgentState)]
        assert max(xs) <= 5.0 * (elapsed + 0.2) + 1e-9
        assert a.counters().rejected["speed"] > 1000


async def test_event_iteration_yields_to_the_loop_under_a_backlog():
    """Finding: a flood starved the 20 Hz loop. The iterator now yields every few events."""
    hub = MemoryHub()
    async with opened(MemoryBus(hub, "alpha", 1, DATUM)) as (a,):
        for i in range(2000):
            inject(hub, f"flock/alpha/state/{2 + i % 200}", st(2 + i % 200, 1 + i // 200))
        await settle()
        ticks = 0
        consumed = 0

        async def tick() -> None:
            nonlocal ticks
            while True:
                ticks += 1
                await asyncio.sleep(0)

        t = asyncio.create_task(tick())
        async for _ in a.events():
            consumed += 1
            if consumed == 1500:
                break
        t.cancel()
        assert ticks >= 1500 // 64


# ---------------------------------------------------------------------- absurd values


async def test_absurd_positions_and_time_stamps_are_refused():
    """Finding: positions of +-99,999 m and time stamps 1e9 s away passed validation."""
    hub = MemoryHub()
    lim = BusLimits(max_distance_m=5000.0, state_window_s=5.0, max_command_speed_m_s=10.0)
    async with opened(MemoryBus(hub, "alpha", 1, DATUM, limits=lim, wall_clock=lambda: NOW)) as (a,):
        inject(hub, "flock/alpha/state/2", st(2, 1, (99_999.0, 0.0, 10.0), t_s=NOW))
        inject(hub, "flock/alpha/state/3", st(3, 1, (1.0, 0.0, 10.0), t_s=NOW + 1e9 / 2))
        inject(hub, "flock/alpha/state/4", AgentState(agent_id=4, seq=1, t_s=NOW, pos_enu_m=(1.0, -1.0, 10.0),
                                                      ref_enu_m=(0.0, -99_000.0, 10.0)))
        inject(hub, "flock/alpha/init/5", InitialPosition(agent_id=5, epoch_id=1,
                                                          pos0_enu_m=(-99_999.0, 0.0, 0.0)))
        inject(hub, "flock/alpha/cmd", Command(kind=CommandKind.MIGRATE, command_id=1,
                                               vel_enu_m_s=(49.0, 0.0, 0.0)))
        inject(hub, "flock/alpha/state/6", st(6, 1, (10.0, 0.0, 10.0), t_s=NOW + 1.0))  # fine
        await settle()
        got = a.poll_events()
        assert [type(e).__name__ for e in got] == ["AgentState"] and got[0].agent_id == 6
        assert a.counters().rejected["bounds"] == 5


# ---------------------------------------------------------------------- epochs


def E(eid: int, t0: float) -> StartEpoch:
    return StartEpoch(epoch_id=eid, t0_unix_s=t0)


async def test_epoch_id_ffffffff_cannot_block_later_epochs():
    """Finding: an epoch id of 0xFFFFFFFF would block every later real epoch."""
    hub = MemoryHub()
    async with opened(MemoryBus(hub, "alpha", 1, DATUM)) as (a,):
        inject(hub, "flock/alpha/epoch", E(0xFFFFFFFF, NOW))
        inject(hub, "flock/alpha/epoch", E(2, NOW + 30.0))
        await settle()
        epochs = [e for e in a.poll_events() if isinstance(e, StartEpoch)]
        assert epochs[-1] == E(2, NOW + 30.0)
        assert await a.query_epoch(timeout_s=0.1) == E(2, NOW + 30.0)


def test_epoch_rule_orders_by_t0_within_a_window():
    lim = BusLimits(epoch_max_lead_s=60.0, epoch_max_age_s=3600.0)
    assert epoch_verdict(None, E(1, NOW + 2), lim, NOW) is None
    assert epoch_verdict(E(1, NOW), E(2, NOW - 5), lim, NOW) == "not later than the held epoch"
    assert epoch_verdict(E(1, NOW), E(1, NOW + 5), lim, NOW).startswith("conflicting")
    assert epoch_verdict(E(1, NOW), E(1, NOW), lim, NOW) == "same"
    assert "future" in epoch_verdict(None, E(3, NOW + 61), lim, NOW)
    assert "past" in epoch_verdict(None, E(3, NOW - 3601), lim, NOW)
    assert epoch_verdict(E(0xFFFFFFFF, NOW), E(0, NOW + 1), lim, NOW) is None


# ---------------------------------------------------------------------- p(0) store


async def test_p0_store_is_pruned_on_a_new_epoch_and_capped():
    hub = MemoryHub()
    lim = BusLimits(max_cached_initials=20)
    async with opened(MemoryBus(hub, "alpha", None, DATUM, limits=lim)) as (g,):
        inject(hub, "flock/alpha/epoch", E(1, NOW))
        for i in range(10):
            inject(hub, f"flock/alpha/init/{i}", InitialPosition(agent_id=i, epoch_id=1, pos0_enu_m=(i, 0.0, 0.0)))
        await settle()
        assert len(g._initials) == 10
        inject(hub, "flock/alpha/epoch", E(2, NOW + 10))
        await settle()
        assert g._initials == {} and g._init_snapshot == ()
        for i in range(100):
            inject(hub, f"flock/alpha/init/{i}", InitialPosition(agent_id=i, epoch_id=2, pos0_enu_m=(i, 0.0, 0.0)))
        await settle()
        assert len(g._initials) == 20 and len(g._init_snapshot) == 20


# ---------------------------------------------------------------------- payload size


class _Payload:
    def __init__(self, n: int):
        self.n = n
        self.copied = False

    def __len__(self) -> int:
        return self.n

    def to_bytes(self) -> bytes:
        self.copied = True
        return b"\x00" * self.n


class _Sample:
    def __init__(self, key: str, payload: _Payload):
        import zenoh

        self.kind = zenoh.SampleKind.PUT
        self.key_expr = key
        self.payload = payload


async def test_huge_payload_is_refused_by_its_length_without_a_copy():
    """Finding: 1 MB payloads were copied whole before the size check."""
    net = ZenohNet()
    try:
        async with opened(net.make(1)) as (a,):
            big = _Payload(1 << 20)
            a._on_sample(_Sample("flock/alpha/state/2", big))
            await wait_for(lambda: sum(a.counters().invalid.values()) == 1)
            assert not big.copied
            small = _Payload(MAX_RAW_BYTES)
            a._on_sample(_Sample("flock/alpha/state/2", small))
            assert small.copied  # within the bound it is read (and then refused as garbage)
    finally:
        await net.aclose()


def test_command_time_verdict_lets_only_the_running_steering_command_age():
    """Trailer time of a signed command: within the 30 s window, any kind; older, only a MIGRATE
    / GOTO sent during the held epoch (the agents' re-publication of the running command); a
    KILL, a command of an earlier flight, one from the future, one with no epoch held: replays."""
    lim, now = BusLimits(), 1.8e9
    ep = StartEpoch(epoch_id=1, t0_unix_s=now - 600.0)
    mig = Command(kind=CommandKind.MIGRATE, command_id=1, vel_enu_m_s=(1.0, 0.0, 0.0))
    kill = Command(kind=CommandKind.KILL, command_id=2)
    assert command_time_verdict(kill, now - 29.0, None, lim, now) is None
    assert command_time_verdict(mig, now - 500.0, ep, lim, now) is None
    assert command_time_verdict(mig, now - 600.0 - 29.0, ep, lim, now) is None  # just before t0
    assert "off the local clock" in command_time_verdict(mig, now - 600.0 - 31.0, ep, lim, now)
    assert command_time_verdict(mig, now - 500.0, None, lim, now) is not None
    assert command_time_verdict(kill, now - 500.0, ep, lim, now) is not None
    assert command_time_verdict(mig, now + 31.0, ep, lim, now) is not None


async def test_command_dedup_keeps_an_id_while_it_is_resent_and_stays_bounded():
    """An id resent every 50 s is never forgotten (each sighting restarts its 60 s); one unseen
    for longer is; a flood of ids evicts the least recently seen first, within MAX_COMMAND_IDS."""
    hub = MemoryHub()
    now = [1000.0]
    hold = Command(kind=CommandKind.HOLD, command_id=7)
    async with opened(MemoryBus(hub, "alpha", 1, DATUM, clock=lambda: now[0])) as (a,):
        for _ in range(4):  # 150 s of resends
            inject(hub, "flock/alpha/cmd", hold)
            await settle()
            now[0] += 50.0
        assert [e for e in a.poll_events() if isinstance(e, Command)] == [hold]
        now[0] += 11.0  # 61 s since the last sighting: forgotten (a new command with that id)
        inject(hub, "flock/alpha/cmd", hold)
        await settle()
        assert [e for e in a.poll_events() if isinstance(e, Command)] == [hold]
        for i in range(100, 100 + 2 * MAX_COMMAND_IDS):
            if i % 64 == 0:
                inject(hub, "flock/alpha/cmd", hold)  # seen again: the most recently seen
            inject(hub, "flock/alpha/cmd", Command(kind=CommandKind.HOLD, command_id=i))
        await settle()
        assert len(a._cmd_seen) <= MAX_COMMAND_IDS and 7 in a._cmd_seen
        assert hold not in a.poll_events()
