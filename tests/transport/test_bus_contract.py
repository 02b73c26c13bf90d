"""The NeighborBus contract: every adapter (memory, zenoh) must pass every test here.

Real Zenoh: peer sessions on explicit tcp/127.0.0.1 endpoints, multicast scouting off.
Every wait is bounded (``wait_for`` / ``asyncio.timeout``).
"""

from __future__ import annotations

import asyncio
import logging

import pytest

from flockctl.errors import BusError, PayloadError
from flockctl.frames import Datum
from flockctl.transport import (
    AgentState,
    Codec,
    Command,
    CommandKind,
    InitialPosition,
    Lifecycle,
    MemberJoined,
    MemberLeft,
    MessageKind,
    NeighborBus,
    StartEpoch,
)

from ._nets import DATUM, opened, wait_for

pytestmark = pytest.mark.timeout(60)


def state(agent_id: int, seq: int = 0, pos=(1.0, 2.0, 10.0), **kw) -> AgentState:
    return AgentState(agent_id=agent_id, seq=seq, t_s=100.0 + seq, pos_enu_m=pos,
                      lifecycle=Lifecycle.FLOCKING, **kw)


async def wait_members(bus, ids: set[int], timeout_s: float = 5.0) -> None:
    await wait_for(lambda: ids <= bus.members(), timeout_s)


class Inbox:
    """Collects a bus's events as they are polled."""

    def __init__(self, bus) -> None:
        self.bus = bus
        self.events: list = []

    def pull(self) -> list:
        self.events.extend(self.bus.poll_events())
        return self.events

    def of(self, cls) -> list:
        return [e for e in self.pull() if isinstance(e, cls)]


async def publish_until(bus, inbox: Inbox, make, cond, timeout_s: float = 5.0) -> None:
    """Publish states repeatedly (as the agent does at its rate) until ``cond(inbox)``."""
    async with asyncio.timeout(timeout_s):
        seq = 0
        while not cond(inbox):
            bus.publish_state(make(seq))
            seq += 1
            await asyncio.sleep(0.02)


async def test_buses_satisfy_the_protocol(net):
    bus = net.make(1)
    assert isinstance(bus, NeighborBus)
    assert bus.swarm == "alpha" and bus.agent_id == 1
    assert not bus.publish_state(state(1))  # not open: a verdict, not an exception
    with pytest.raises(BusError):
        bus.publish_command(Command(kind=CommandKind.HOLD, command_id=1))


async def test_state_between_three_buses(net):
    a, b, c = net.make(1), net.make(2), net.make(3)
    async with opened(a, b, c):
        for bus, others in ((a, {2, 3}), (b, {1, 3}), (c, {1, 2})):
            await wait_members(bus, others)
        ia, ib, ic = Inbox(a), Inbox(b), Inbox(c)

        def got_all(_):
            return all(
                {s.agent_id for s in box.of(AgentState)} == want
                for box, want in ((ia, {2, 3}), (ib, {1, 3}), (ic, {1, 2}))
            )

        async with asyncio.timeout(5):
            seq = 0
            while not got_all(None):
                for bus in (a, b, c):
                    assert bus.publish_state(
                        state(bus.agent_id, seq, pos=(float(bus.agent_id), -2.5, 10.0), ref_enu_m=(0.5, 0.25, 10.0))
                    )
                seq += 1
                await asyncio.sleep(0.02)
        s = ib.of(AgentState)[0]
        assert s.agent_id in (1, 3)
        assert s.pos_enu_m == (float(s.agent_id), -2.5, 10.0)
        assert s.ref_enu_m == (0.5, 0.25, 10.0)
        assert s.lifecycle is Lifecycle.FLOCKING
        # Never hears itself.
        assert all(e.agent_id != 1 for e in ia.of(AgentState))
        ca = a.counters()
        assert ca.received[MessageKind.STATE] >= 2 and ca.invalid[MessageKind.STATE] == 0
        assert ca.published[MessageKind.STATE] >= 1


async def test_invalid_own_state_is_not_published(net):
    a, b = net.make(1), net.make(2)
    async with opened(a, b):
        assert not a.publish_state(state(1, pos=(float("nan"), 0.0, 0.0)))
        assert not a.publish_state(state(1, pos=(0.0, 0.0)))  # 2D on a 3D swarm
        assert not a.publish_state(state(7))  # someone else's id
        assert a.counters().published[MessageKind.STATE] == 0
        with pytest.raises(PayloadError):
            a.publish_initial(InitialPosition(agent_id=1, epoch_id=1, pos0_enu_m=(0.0, float("inf"), 0.0)))


async def test_initial_positions_and_late_joiner(net):
    gcs, a, b, c = net.make(None), net.make(1), net.make(2), net.make(3)
    async with opened(gcs, a, b, c):
        for bus in (gcs, a, b, c):
            await wait_members(bus, {1, 2, 3} - {bus.agent_id})
        epoch = StartEpoch(epoch_id=7, t0_unix_s=1.8e9, migration_vel_enu_m_s=(1.0, 0.0, 0.0))
        gcs.publish_start(epoch)
        boxes = {bus.agent_id: Inbox(bus) for bus in (a, b, c)}
        await wait_for(lambda: all(box.of(StartEpoch) for box in boxes.values()))
        assert boxes[1].of(StartEpoch) == [epoch]
        p0 = {i: InitialPosition(agent_id=i, epoch_id=7, pos0_enu_m=(2.0 * i, -1.0, 10.0)) for i in (1, 2, 3)}
        for bus in (a, b, c):
            bus.publish_initial(p0[bus.agent_id])
        await wait_for(
            lambda: all(
                {p.agent_id for p in box.of(InitialPosition)} == {1, 2, 3} - {aid}
                for aid, box in boxes.items()
            )
        )
        # A resend of the same epoch is not delivered twice.
        gcs.publish_start(epoch)
        await asyncio.sleep(0.1)
        assert len(boxes[2].of(StartEpoch)) == 1

        # A late joiner (agent 4) obtains every p(0) and the epoch.
        late = net.make(4)
        async with late:
            await wait_members(late, {1, 2, 3})
            async with asyncio.timeout(5):
                while (got := await late.query_initial(timeout_s=0.5)) != p0:
                    await asyncio.sleep(0.05)
            assert await late.query_epoch(timeout_s=0.5) == epoch
            # What it learned by query also arrives as events, once.
            ev = Inbox(late)
            assert {p.agent_id for p in ev.of(InitialPosition)} == {1, 2, 3}
            assert ev.of(StartEpoch) == [epoch]
            assert got[2].pos0_enu_m == (4.0, -1.0, 10.0)


async def test_restarted_agent_gets_its_own_p0_back(net):
    a, b, c = net.make(1), net.make(2), net.make(3)
    p0 = {i: InitialPosition(agent_id=i, epoch_id=1, pos0_enu_m=(1.0 * i, 0.0, 5.0)) for i in (1, 2, 3)}
    async with opened(a, b):
        async with c:
            for bus in (a, b, c):
                await wait_members(bus, {1, 2, 3} - {bus.agent_id})
            for bus in (a, b, c):
                bus.publish_initial(p0[bus.agent_id])
            await wait_for(lambda: len(a._initials) == 3 and len(b._initials) == 3)
        await wait_for(lambda: 3 not in a.members() and 3 not in b.members())
        again = net.make(3)
        async with again:
            await wait_members(again, {1, 2})
            async with asyncio.timeout(5):
                while (got := await again.query_initial(timeout_s=0.5, epoch_id=1)) != p0:
                    await asyncio.sleep(0.05)
            assert got[3] == p0[3]
            assert await again.query_initial(timeout_s=0.2, epoch_id=2) == {}


async def test_liveliness_join_and_leave(net):
    a, b = net.make(1), net.make(2)
    async with opened(a, b):
        await wait_members(a, {2})
        ia = Inbox(a)
        assert MemberJoined(2) in ia.pull()
        c = net.make(3)
        async with c:
            await wait_members(a, {2, 3})
            await wait_members(c, {1, 2})  # history: c sees tokens declared before it
            assert MemberJoined(3) in ia.pull()
        # A closed bus is seen leaving within a bounded time.
        async with asyncio.timeout(3):
            while MemberLeft(3) not in ia.pull():
                await asyncio.sleep(0.01)
        assert a.members() == frozenset({2})
        assert 1 not in a.members()  # never itself


async def test_command_delivery_targets_and_dedup(net):
    gcs, a, b = net.make(None), net.make(1), net.make(2)
    async with opened(gcs, a, b):
        await wait_members(gcs, {1, 2})
        await wait_members(a, {2})
        await wait_members(b, {1})
        ia, ib = Inbox(a), Inbox(b)
        hold_all = Command(kind=CommandKind.HOLD, command_id=100)
        land_2 = Command(kind=CommandKind.LAND, command_id=101, target=2)
        migrate = Command(kind=CommandKind.MIGRATE, command_id=102, vel_enu_m_s=(1.0, 0.5, 0.0))
        for cmd in (hold_all, land_2, hold_all, migrate, migrate):  # resends reuse the id
            gcs.publish_command(cmd)
        await wait_for(lambda: len(ib.of(Command)) >= 3 and len(ia.of(Command)) >= 2)
        await asyncio.sleep(0.1)
        assert ia.of(Command) == [hold_all, migrate]
        assert ib.of(Command) == [hold_all, land_2, migrate]
        assert a.counters().duplicates >= 2
        # A bus never hears its own publications (the observer sees all commands, but not its own).
        assert not Inbox(gcs).of(Command)
        assert gcs.counters().received[MessageKind.COMMAND] == 0
        with pytest.raises(PayloadError):
            gcs.publish_command(Command(kind=CommandKind.MIGRATE, command_id=103))


async def test_running_command_is_held_served_and_repeated_as_received(net):
    """Every bus keeps the newest MIGRATE / GOTO as it arrived, answers ``query_command`` with
    it and re-publishes it unchanged (``repeat_command``); each is delivered once, an older one
    never after a newer one, and a bus that holds nothing else repeats nothing."""
    gcs, a, b = net.make(None), net.make(1), net.make(2)
    migrate = Command(kind=CommandKind.MIGRATE, command_id=200, vel_enu_m_s=(1.0, 0.0, 0.0))
    goto = Command(kind=CommandKind.GOTO, command_id=201, goal_enu_m=(30.0, 0.0, 0.0))
    async with opened(gcs, a, b):
        await wait_members(gcs, {1, 2})
        await wait_members(a, {2})
        ia, ib = Inbox(a), Inbox(b)
        gcs.publish_command(Command(kind=CommandKind.HOLD, command_id=199))  # not a steering one
        gcs.publish_command(migrate)
        await wait_for(lambda: ia.of(Command)[-1:] == [migrate] and ib.of(Command)[-1:] == [migrate])
        assert a.held_command() == migrate and gcs.held_command() == migrate
        assert not a.repeat_command(199) and not a.repeat_command(201)
        gcs.publish_command(goto)
        await wait_for(lambda: a.held_command() == goto and b.held_command() == goto)
        assert b.repeat_command(goto.command_id)
        await wait_for(lambda: a.counters().duplicates >= 1)
        assert [c.command_id for c in ia.of(Command)] == [199, 200, 201]
        late = net.make(3)
        async with late:
            await wait_members(late, {1, 2})
            assert await late.query_command(timeout_s=0.5) == goto
            assert Inbox(late).of(Command) == [goto]  # three answers, delivered once
            assert late.counters().received[MessageKind.COMMAND] == 3


@pytest.mark.parametrize(
    "key, data",
    [
        ("flock/alpha/state/x", b"\x00garbage\xff" * 3),
        ("flock/alpha/state/5", b""),
        ("flock/alpha/state/5", bytes(200)),
        ("flock/alpha/init/5", b"\x01\x02\x03"),
        ("flock/alpha/epoch", b"\x01" * 24),
        ("flock/alpha/cmd", b"\xff" * 18),
        ("flock/alpha/digest", b"\x01\x05\x01\x00" + bytes(8) + b"\x01\x00\x00\x00\x05\x00"),
    ],
)
async def test_garbage_is_dropped_and_counted(net, key, data, caplog):
    a, b = net.make(1), net.make(2)
    kind = {"state": MessageKind.STATE, "init": MessageKind.INITIAL, "epoch": MessageKind.EPOCH,
            "cmd": MessageKind.COMMAND, "digest": MessageKind.DIGEST}[key.split("/")[2]]
    async with opened(a, b):
        await wait_members(a, {2})
        caplog.set_level(logging.WARNING, logger="flockctl.transport")
        async with asyncio.timeout(5):
            while a.counters().invalid[kind] == 0:
                await net.inject_raw(key, data)
                await asyncio.sleep(0.02)
        assert "dropped invalid" in caplog.text
        # The bus still works, and nothing bogus reached the consumer.
        ia = Inbox(a)
        await publish_until(b, ia, lambda s: state(2, s), lambda box: box.of(AgentState))
        assert all(isinstance(e, (AgentState, MemberJoined)) for e in ia.pull())


async def test_payload_on_another_agents_key_is_rejected(net):
    a, b = net.make(1), net.make(2)
    async with opened(a, b):
        await wait_members(a, {2})
        forged = a.codec.encode(state(9))
        async with asyncio.timeout(5):
            while a.counters().invalid[MessageKind.STATE] == 0:
                await net.inject_raw("flock/alpha/state/2", forged)
                await asyncio.sleep(0.02)
        assert not Inbox(a).of(AgentState)


async def test_datum_mismatch_is_rejected_loudly(net, caplog):
    other = Datum(DATUM.lat_deg + 0.01, DATUM.lon_deg, DATUM.alt_m)
    a, stranger = net.make(1), net.make(2, datum=other)
    caplog.set_level(logging.WARNING, logger="flockctl.transport")
    async with opened(a, stranger):
        await wait_members(a, {2})
        async with asyncio.timeout(5):
            while a.counters().datum_mismatch == 0:
                stranger.publish_state(state(2))
                await asyncio.sleep(0.02)
        assert not Inbox(a).of(AgentState)
        assert a.counters().invalid[MessageKind.STATE] >= 1
        assert "REJECTED state" in caplog.text and "datum" in caplog.text
        assert f"0x{other.tag:08x}" in caplog.text


async def test_swarm_isolation(net):
    a1, a2 = net.make(1, swarm="alpha"), net.make(2, swarm="alpha")
    b3, b4 = net.make(3, swarm="beta"), net.make(4, swarm="beta")
    async with opened(a1, a2, b3, b4):
        await wait_members(a1, {2})
        await wait_members(b3, {4})
        ia, ib = Inbox(a1), Inbox(b3)
        b4.publish_initial(InitialPosition(agent_id=4, epoch_id=1, pos0_enu_m=(0.0, 0.0, 0.0)))
        # Positive control on each swarm, published after the other swarm's traffic.
        async with asyncio.timeout(5):
            while not (ia.of(AgentState) and ib.of(AgentState)):
                b4.publish_state(state(4))
                a2.publish_state(state(2))
                await asyncio.sleep(0.02)
        await asyncio.sleep(0.1)
        assert {s.agent_id for s in ia.of(AgentState)} == {2}
        assert {s.agent_id for s in ib.of(AgentState)} == {4}
        assert a1.members() == frozenset({2}) and b3.members() == frozenset({4})
        assert await a1.query_initial(timeout_s=0.3) == {}
        assert sum(a1.counters().invalid.values()) == 0


async def test_dims_mismatch_rejected(net):
    a, flat = net.make(1, dims=3), net.make(2, dims=2)
    async with opened(a, flat):
        await wait_members(a, {2})
        async with asyncio.timeout(5):
            while a.counters().invalid[MessageKind.STATE] == 0:
                assert flat.publish_state(state(2, pos=(1.0, 2.0)))
                await asyncio.sleep(0.02)
        assert not Inbox(a).of(AgentState)


async def test_slow_consumer_overflow_drops_states_not_commands(net):
    gcs, a, b = net.make(None), net.make(1, max_queued_states=5), net.make(2)
    async with opened(gcs, a, b):
        await wait_members(a, {2})
        await wait_members(gcs, {1})
        async with asyncio.timeout(5):
            seq = 0
            while a.counters().overflow == 0:
                b.publish_state(state(2, seq))
                seq += 1
                await asyncio.sleep(0.005)
        gcs.publish_command(Command(kind=CommandKind.LAND, command_id=5))
        await wait_for(lambda: a.counters().received[MessageKind.COMMAND] == 1)
        events = a.poll_events()
        assert Command(kind=CommandKind.LAND, command_id=5) in events
        assert sum(isinstance(e, AgentState) for e in events) <= 5


async def test_events_iterator_and_next_event(net):
    a, b = net.make(1), net.make(2)
    async with opened(a, b):
        async with asyncio.timeout(5):
            first = await a.next_event()
        assert first == MemberJoined(2)

        async def first_state():
            async for ev in a.events():
                if isinstance(ev, AgentState):
                    return ev

        task = asyncio.create_task(first_state())
        async with asyncio.timeout(5):
            while not task.done():
                b.publish_state(state(2))
                await asyncio.sleep(0.02)
        assert (await task).agent_id == 2


async def test_states_through_a_relay_digest(net):
    """Large-swarm mode: agents receive neighbours' states only as the relay's digests."""
    relay = net.make(None, relay_period_s=0.02)
    a, b, c = (net.make(i, state_source="digest") for i in (1, 2, 3))
    direct = net.make(4)  # a directly fed bus alongside: ignores the digests
    async with opened(relay, a, b, c, direct):
        for bus in (a, b, c, direct):
            await wait_members(bus, {1, 2, 3, 4} - {bus.agent_id})
        boxes = {bus.agent_id: Inbox(bus) for bus in (a, b, c, direct)}
        async with asyncio.timeout(5):
            seq = 0
            while not all({s.agent_id for s in box.of(AgentState)} >= {1, 2, 3} - {aid}
                          for aid, box in boxes.items()):
                for bus in (a, b, c):
                    bus.publish_state(state(bus.agent_id, seq, ref_enu_m=(0.5, 0.5, 10.0)))
                seq += 1
                await asyncio.sleep(0.01)
        assert relay.counters().published[MessageKind.DIGEST] >= 1
        assert a.counters().received[MessageKind.DIGEST] >= 1
        assert a.counters().received[MessageKind.STATE] == 0  # never subscribed to state/*
        assert all(s.agent_id != 1 for s in boxes[1].of(AgentState))  # own state not relayed back
        got = boxes[1].of(AgentState)[-1]
        assert got.ref_enu_m == (0.5, 0.5, 10.0) and got.lifecycle is Lifecycle.FLOCKING
        # The direct bus sees each state once (from state/<id>), not again from digests.
        seqs_from_2 = [s.seq for s in boxes[4].of(AgentState) if s.agent_id == 2]
        assert len(seqs_from_2) == len(set(seqs_from_2))
        # the digest that completed the others' inboxes may still be on its way to this bus
        async with asyncio.timeout(2):
            while direct.counters().received[MessageKind.DIGEST] < 1:
                boxes[4].pull()
                await asyncio.sleep(0.01)
        assert direct.counters().received[MessageKind.DIGEST] >= 1
        # A relay re-sends nothing: once b goes quiet, its states stop arriving.
        await asyncio.sleep(0.1)
        boxes[1].pull()
        n_before = len([s for s in boxes[1].events if isinstance(s, AgentState) and s.agent_id == 2])
        for k in range(10):  # (a sequence continuing c's: a far-ahead one would be refused)
            c.publish_state(state(3, seq + 1 + k))
            await asyncio.sleep(0.02)
        n_after = len([s for s in boxes[1].of(AgentState) if s.agent_id == 2])
        assert n_after == n_before
        assert any(s.agent_id == 3 and s.seq > seq for s in boxes[1].of(AgentState))


async def test_closing_ends_event_iteration(net):
    a, b = net.make(1), net.make(2)
    seen: list = []

    async def pump():
        async for ev in a.events():
            seen.append(ev)

    async with b:
        async with a:
            task = asyncio.create_task(pump())
            await wait_for(lambda: MemberJoined(2) in seen)
        async with asyncio.timeout(5):
            await task  # the iteration ended by itself when the bus closed
        with pytest.raises(BusError):
            await a.next_event()


async def test_a_bus_can_be_reopened(net):
    a, b = net.make(1), net.make(2)
    async with b:
        for _ in range(2):
            async with a:
                await wait_members(a, {2}, timeout_s=15)  # Zenoh re-connects with back-off
                box = Inbox(a)
                await publish_until(b, box, lambda s: state(2, s), lambda bx: bx.of(AgentState))


async def test_close_is_bounded_and_idempotent(net):
    a = net.make(1)
    async with asyncio.timeout(10):
        async with a:
            assert a.is_open
        await a.__aexit__(None, None, None)
    assert not a.is_open
    with pytest.raises(BusError):
        await a.query_epoch()


def test_codec_is_shared_semantics():
    # The contract relies on one codec; this pins that both adapters use the swarm's datum tag.
    from ._nets import MemoryNet

    bus = MemoryNet().make(1)
    assert bus.codec == Codec("alpha", DATUM.tag, 3)
