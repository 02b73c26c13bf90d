"""The running steering command, re-published for late joiners, on real Zenoh (loopback peers).

Issue 24: each agent used to re-encode and seal its copy of the current command itself, without
the ground station's signature, so with security on every other agent refused it and an agent
restarted during a migration never learnt it (the flock split). The repeat now carries the
ground station's own signed payload, byte for byte, as the p(0) and epoch caches do; and a
command repeated for longer than the de-duplication window is still delivered once.

Clocks are injected: the swarm clock (trailer times, the command window) and the bus clock
(de-duplication) are advanced by hand, so "45 s later" and "70 s of repeats" take no time.
"""

from __future__ import annotations

import asyncio

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from flockctl.security import Authenticator
from flockctl.transport import Codec, Command, CommandKind, MessageKind, StartEpoch
from flockctl.transport.port import COMMAND_DEDUP_WINDOW_S
from tests.transport._nets import DATUM, ZenohNet, opened, wait_for, wait_heard

pytestmark = pytest.mark.timeout(90)

CODEC = Codec("alpha", DATUM.tag, 3)
SWARM_KEY = bytes(range(32, 64))
GCS = Ed25519PrivateKey.generate()


class Clock:
    """One hand-moved clock: UNIX seconds for the swarm clock, the same for the bus clock."""

    def __init__(self, t: float = 1.8e9) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def agent_auth(clock: Clock) -> Authenticator:
    return Authenticator(swarm_key=SWARM_KEY, gcs_public=GCS.public_key(), clock=clock)


def gcs_auth(clock: Clock) -> Authenticator:
    return Authenticator(swarm_key=SWARM_KEY, gcs_private=GCS, clock=clock)


def commands(bus) -> list[Command]:
    bus.drain()
    return [e for e in bus.poll_events() if isinstance(e, Command)]


async def collect(bus, n: int, timeout_s: float = 5.0) -> list[Command]:
    got: list[Command] = []
    async with asyncio.timeout(timeout_s):
        while len(got) < n:
            got += commands(bus)
            await asyncio.sleep(0.01)
    return got


async def test_a_late_agent_learns_the_running_command_from_a_peer_with_security_on():
    """The ground station migrates the flock and goes away; 45 s later (past the 30 s command
    window) an agent joins: a peer's repeat of the command reaches it and is believed, and so is
    a peer's answer to its query; an agent's own sealing of a command is refused; an older
    signed command replayed never replaces the running one; one of an earlier flight is refused."""
    clock = Clock()
    net = ZenohNet()
    t0 = clock.t + 2.0
    migrate = Command(kind=CommandKind.MIGRATE, command_id=1_000, vel_enu_m_s=(1.0, 0.0, 0.0))
    older = Command(kind=CommandKind.GOTO, command_id=900, goal_enu_m=(-50.0, 0.0, 0.0))
    try:
        older_sealed = gcs_auth(clock).seal(CODEC.encode(older))  # signed in this flight, earlier
        earlier_flight = Clock(t0 - 120.0)
        before = gcs_auth(earlier_flight).seal(CODEC.encode(
            Command(kind=CommandKind.MIGRATE, command_id=5, vel_enu_m_s=(0.0, -2.0, 0.0))))
        async with opened(net.make(1, auth=agent_auth(clock), wall_clock=clock, clock=clock),
                          net.make(2, auth=agent_auth(clock), wall_clock=clock, clock=clock)) as (a, b):
            async with opened(net.make(None, auth=gcs_auth(clock), wall_clock=clock, clock=clock)) as (g,):
                await wait_heard(g, (a, b))
                g.publish_start(StartEpoch(epoch_id=1, t0_unix_s=t0))
                g.publish_command(migrate)
                got_a, got_b = await collect(a, 1), await collect(b, 1)
                assert got_a == got_b == [migrate]
            clock.t += 45.0  # the ground station is gone; the flock flies on, migrating
            async with opened(net.make(3, auth=agent_auth(clock), wall_clock=clock, clock=clock)) as (late,):
                await wait_heard(late, (a, b))
                assert (await late.query_epoch(timeout_s=1.0)).epoch_id == 1
                assert late.held_command() is None
                # what agents did before: re-encode and seal the command themselves (they
                # cannot sign it: refused, as every such repeat was)
                b.publish_command(migrate)
                await wait_for(lambda: late.counters().rejected.get("auth", 0) == 1)
                assert commands(late) == []
                # the repeat: the ground station's payload as agent 1 received it
                assert a.repeat_command(migrate.command_id)
                assert await collect(late, 1) == [migrate]
                assert late.held_command() == migrate
                assert late.counters().rejected.get("auth", 0) == 1  # the repeat was believed
                # a replay (by a compromised agent, whose session puts what it likes): an older
                # signed command of this flight, and one of an earlier flight
                b._put("flock/alpha/cmd", older_sealed, reliable=True)
                b._put("flock/alpha/cmd", before, reliable=True)
                await wait_for(lambda: late.counters().received[MessageKind.COMMAND] >= 3
                               and late.counters().rejected.get("replay", 0) >= 1)
                await asyncio.sleep(0.2)
                assert commands(late) == []
                assert late.counters().rejected["stale"] == 1  # older than the running one
                assert late.held_command() == migrate
                assert late.repeat_command(migrate.command_id)  # and it passes it on, unchanged
                await wait_for(lambda: a.counters().duplicates >= 1)
                assert commands(a) == []
            async with opened(net.make(4, auth=agent_auth(clock), wall_clock=clock, clock=clock)) as (late2,):
                await wait_heard(late2, (a, b))
                await late2.query_epoch(timeout_s=1.0)
                assert await late2.query_command(timeout_s=1.0) == migrate  # asked, answered
                assert commands(late2) == [migrate]  # delivered once, from two answers
                assert late2.counters().rejected.get("auth", 0) == 0
    finally:
        await net.aclose()


async def test_a_command_repeated_past_the_dedup_window_is_delivered_once():
    """The ground station's MIGRATE re-published by a peer every 2 s and its HOLD resent every
    2 s, for 70 s of the bus clock (past the 60 s window): each delivered once. Before, both
    came back at 60 s (every agent logged ``command GOTO`` a second time at 60.8 s)."""
    clock = Clock()
    net = ZenohNet()
    migrate = Command(kind=CommandKind.MIGRATE, command_id=2_000, vel_enu_m_s=(0.5, 0.0, 0.0))
    hold = Command(kind=CommandKind.HOLD, command_id=2_001, target=1)
    try:
        async with opened(net.make(1, wall_clock=clock, clock=clock), net.make(2, wall_clock=clock, clock=clock),
                          net.make(None, wall_clock=clock, clock=clock)) as (a, b, g):
            await wait_for(lambda: {1, 2} <= g.members() and {2} <= a.members())
            g.publish_start(StartEpoch(epoch_id=1, t0_unix_s=clock.t))
            g.publish_command(migrate)
            assert await collect(a, 1) == [migrate] and await collect(b, 1) == [migrate]
            g.publish_command(hold)
            assert await collect(a, 1) == [hold]
            steps = int((COMMAND_DEDUP_WINDOW_S + 10.0) / 2.0)
            for k in range(steps):
                clock.t += 2.0
                assert b.repeat_command(migrate.command_id)
                g.publish_command(hold)
                await wait_for(lambda k=k: a.counters().duplicates >= 2 * (k + 1))
            assert commands(a) == []
            assert a.counters().received[MessageKind.COMMAND] == 2 + 2 * steps
            assert a.held_command() == migrate
    finally:
        await net.aclose()
