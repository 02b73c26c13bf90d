"""A secure swarm under a stranger's floods (issue 27, item 6).

The attacks, as a node holding no swarm key (its own key pair only) made them:

- stranger-signed commands at ~970/s stopped a genuine command from reaching 5 of 6 agents:
  the signature checks' rate limit (200/s) was spent on the stranger's commands;
- states replayed 4 s old at 400 Hz passed the bus's per-id gate through its contested-id
  resync;
- 200 fake liveliness tokens filled the member list (cap 128).

The buses here are the real ones (MemoryBus on one hub, with the agents' security guards) on
the lockstep loop's virtual clock: rates are per virtual second, so the verdicts do not depend
on how fast this machine is. The liveliness attack runs on real Zenoh (tokens are Zenoh's).
"""

from __future__ import annotations

import asyncio
import os

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from flockctl.gcs.monitor import Monitor, MonitorParams
from flockctl.gcs.station import GroundStation
from flockctl.security import Authenticator, AuthError
from flockctl.security.auth import MAX_VERIFY_PER_S
from flockctl.sitl.lockstep import run
from flockctl.transport import (
    AgentState,
    Codec,
    Command,
    CommandAck,
    CommandKind,
    Lifecycle,
    MemoryBus,
    MemoryHub,
    ZenohBus,
)
from flockctl.transport.guard import BusLimits
from tests.transport._nets import DATUM, ZenohNet, opened, wait_for, wait_heard

pytestmark = pytest.mark.timeout(120)

CODEC = Codec("alpha", DATUM.tag, 3)
SWARM_KEY = bytes(range(32))
GCS = Ed25519PrivateKey.generate()
LIMITS = BusLimits(max_neighbors=128, state_window_s=5.0, max_neighbor_speed_m_s=15.0,
                   command_window_s=30.0)


def agent_auth(**kw) -> Authenticator:
    return Authenticator(swarm_key=SWARM_KEY, gcs_public=GCS.public_key(), **kw)


def gcs_auth(**kw) -> Authenticator:
    return Authenticator(swarm_key=SWARM_KEY, gcs_private=GCS, **kw)


def stranger_auth(with_swarm_key: bool) -> Authenticator:
    """A node with its own key pair (and, in one variant, a swarm key of its own)."""
    return Authenticator(swarm_key=os.urandom(32) if with_swarm_key else None,
                         gcs_private=Ed25519PrivateKey.generate(), required=False)


def stranger_commands(n: int) -> list[bytes]:
    out = []
    for k in range(n):
        auth = STRANGERS[k % 2]
        out.append(auth.seal(CODEC.encode(Command(kind=CommandKind.KILL, command_id=10_000 + k))))
    return out


STRANGERS = (stranger_auth(True), stranger_auth(False))


def test_a_strangers_commands_never_reach_the_signature_check():
    """5,000 stranger-signed commands at once (a frozen clock: the rate limit refills nothing)
    are all refused, and the ground station's command that follows is verified: the stranger's
    fail the swarm key's MAC (or carry none) before any Ed25519 check. A genuine command
    replayed 1,000 times costs one signature check (the rest are known by their MAC)."""
    frozen = [100.0]
    agent = agent_auth(monotonic=lambda: frozen[0])
    reasons: dict[str, int] = {}
    for data in stranger_commands(5000):
        with pytest.raises(AuthError) as exc:
            agent.open(data)
        reasons[str(exc.value).split(" (")[0]] = reasons.get(str(exc.value).split(" (")[0], 0) + 1
    assert reasons == {"bad MAC on a ground-station payload": 2500,
                       "ground-station payload without the swarm key's MAC": 2500}
    genuine = gcs_auth().seal(CODEC.encode(Command(kind=CommandKind.MIGRATE, command_id=7,
                                                   vel_enu_m_s=(0.0, 0.0, 0.0))))
    for _ in range(1000):
        assert agent.open(genuine).verified
    assert agent._verify_budget._tokens == MAX_VERIFY_PER_S - 1  # one Ed25519 check in all


def _state(agent_id: int, seq: int, t_s: float, x: float) -> AgentState:
    return AgentState(agent_id=agent_id, seq=seq, t_s=t_s, pos_enu_m=(x, 0.0, 10.0),
                      lifecycle=Lifecycle.FLOCKING)


async def publish_states(buses) -> None:
    """Each agent bus publishes its state at 20 Hz (at rest at (id, 0, 10)) until cancelled:
    the ground station counts an agent silent for 1.5 s as gone, and waits for no ack of it."""
    seq = 0
    while True:
        seq += 1
        for b in buses:
            b.publish_state(_state(b.agent_id, seq, b.clocks[1](), float(b.agent_id)))
        await asyncio.sleep(0.05)


def test_a_genuine_command_reaches_every_agent_through_a_strangers_flood():
    """Six secure agent buses and a ground station on one hub; a stranger puts 970 signed
    commands a second on ``cmd`` for 6 s (half with a swarm key of its own, half with none).
    2 s in, the ground station sends ``station`` (MIGRATE 0,0): every agent has it within 1 s
    and the ground station records every agent's acknowledgement; none of the stranger's
    commands is delivered, each refused for "auth"."""

    async def main():
        hub = MemoryHub()
        agents = [MemoryBus(hub, "alpha", i, DATUM, limits=LIMITS, auth=agent_auth()) for i in range(6)]
        g = MemoryBus(hub, "alpha", None, DATUM, limits=LIMITS, auth=gcs_auth())
        loop = asyncio.get_running_loop()
        got: dict[int, float] = {}
        async with opened(*agents, g):
            monitor = Monitor(MonitorParams())
            async with GroundStation(g, monitor) as station:
                for k, b in enumerate(agents):  # the flock as the ground station hears it
                    b.publish_state(_state(k, 1, b.clocks[1](), float(k)))
                await asyncio.sleep(0.1)
                flood = stranger_commands(970 * 6)

                async def stranger():
                    for j in range(0, len(flood), 97):  # 97 every 0.1 s
                        for data in flood[j:j + 97]:
                            hub.put("flock/alpha/cmd", data)
                        await asyncio.sleep(0.1)

                attack = asyncio.create_task(stranger())
                await asyncio.sleep(2.0)
                t_sent = loop.time()
                rec = station.command(CommandKind.MIGRATE, velocity=(0.0, 0.0))
                while loop.time() - t_sent < 1.0 and len(got) < 6:
                    for b in agents:
                        for ev in b.poll_events():
                            if isinstance(ev, Command):
                                got.setdefault(b.agent_id, loop.time() - t_sent)
                                assert ev.command_id == rec.wire[0].command_id
                    await asyncio.sleep(0.01)
                await attack
                acks = {i: a["state"] for i, a in rec.acks.items()}
                assert g.acked_by(rec.wire[0].command_id) == frozenset(range(6))
                return got, acks, [b.counters() for b in agents]

    got, acks, counters = run(main())
    assert sorted(got) == list(range(6)) and max(got.values()) < 1.0, got
    assert acks == {i: "received" for i in range(6)}
    for c in counters:
        assert c.rejected.get("auth", 0) == 970 * 6  # every stranger's command refused, none lost


def test_the_ground_station_resends_until_every_agent_acknowledged():
    """One agent's bus drops everything for 1.5 s (a radio gap): the ground station keeps
    re-sending until that agent acknowledges (after the gap), then stops; the agents that had
    it do not acknowledge the flock's own repeats, only the ground station's transmissions."""

    async def main():
        from flockctl.transport.faults import BusFaults

        hub = MemoryHub()
        agents = [MemoryBus(hub, "alpha", i, DATUM, limits=LIMITS, auth=agent_auth()) for i in range(3)]
        g = MemoryBus(hub, "alpha", None, DATUM, limits=LIMITS, auth=gcs_auth())
        loop = asyncio.get_running_loop()
        async with opened(*agents, g):
            async with GroundStation(g, Monitor(MonitorParams())) as station:
                pub = asyncio.create_task(publish_states(agents))  # the flock, alive at 20 Hz
                await asyncio.sleep(0.1)
                agents[2].set_faults(BusFaults(loss=1.0))
                t0 = loop.time()
                rec = station.command(CommandKind.MIGRATE, velocity=(0.5, 0.0))
                cid = rec.wire[0].command_id
                await asyncio.sleep(1.5)
                early = (g.acked_by(cid), g.counters().published)
                agents[2].set_faults(BusFaults())
                await wait_for(lambda: g.acked_by(cid) == frozenset(range(3)), timeout_s=2.0)
                t_all = loop.time() - t0
                await asyncio.sleep(1.0)
                sent = g.counters().published
                acks0 = [b.counters().published.get(6, 0) for b in agents]
                assert agents[0].repeat_command(cid)  # the flock's own repeat of the command
                await asyncio.sleep(0.5)
                acks1 = [b.counters().published.get(6, 0) for b in agents]
                await asyncio.sleep(1.0)
                pub.cancel()
                return early, t_all, sent, g.counters().published, acks0, acks1

    (acked_early, sent_early), t_all, sent, sent_later, acks0, acks1 = run(main())
    assert acked_early == frozenset({0, 1})
    assert sent_early[4] >= 6  # re-sent every 0.2 s while agent 2 was silent
    assert 1.5 <= t_all < 1.8
    assert sent_later[4] == sent[4]  # delivered: no more re-sends
    assert acks1 == acks0  # a peer's repeat is not acknowledged (no ack storm)


def test_replayed_states_never_pass_the_bus_gate():
    """Agent 2's sealed states recorded for 1 s, replayed 4 s later at 400 Hz for 2 s while it
    keeps publishing: the bus delivers none of the replayed states (each refused as a replay,
    however often it comes: the contested-id resync never fires on them) and every live one."""

    async def main():
        hub = MemoryHub()
        a = MemoryBus(hub, "alpha", 1, DATUM, limits=LIMITS, auth=agent_auth())
        b = MemoryBus(hub, "alpha", 2, DATUM, limits=LIMITS, auth=agent_auth())
        recorded: list[bytes] = []
        b.add_tap(lambda key, data, sent, msg: recorded.append(data) if sent and "/state/" in key else None)
        loop = asyncio.get_running_loop()
        delivered: list[AgentState] = []
        live_seqs: set[int] = set()
        async with opened(a, b):
            seq = 0

            async def publish(until: float) -> None:
                nonlocal seq
                while loop.time() < until:
                    seq += 1
                    b.publish_state(_state(2, seq, b.clocks[1](), 3.0))
                    live_seqs.add(seq)
                    await asyncio.sleep(0.05)

            await publish(loop.time() + 1.0)
            tape = list(recorded)
            await publish(loop.time() + 3.0)

            async def replay() -> None:
                end = loop.time() + 2.0
                k = 0
                while loop.time() < end:
                    hub.put("flock/alpha/state/2", tape[k % len(tape)])
                    k += 1
                    await asyncio.sleep(1 / 400)

            task = asyncio.create_task(replay())
            await publish(loop.time() + 2.0)
            await task
            for ev in a.poll_events():
                if isinstance(ev, AgentState):
                    delivered.append(ev)
            return tape, delivered, live_seqs, a.counters()

    tape, delivered, live, counters = run(main())
    assert len(tape) == 20
    t = [s.t_s for s in delivered]
    assert t == sorted(t) and len(set(t)) == len(t)  # never an old one again
    assert {s.seq for s in delivered} == live  # every live state, and only those
    assert counters.rejected.get("replay", 0) >= 700  # 2 s x 400 Hz, every one refused
    assert counters.rejected.get("sequence", 0) == 0


async def test_fake_liveliness_neither_fills_the_members_nor_keeps_a_real_agent_out():
    """Real Zenoh. A stranger declares 200 liveliness tokens (ids 100-299) and the token of
    agent 3 before agent 3 exists: a secure bus makes none of them a member (a token carries
    nothing to authenticate); the real agents 2 and 3 join as soon as their states come."""
    import zenoh

    from flockctl.transport.zenoh_bus import zenoh_config

    net = ZenohNet()
    a = net.make(1, auth=agent_auth(), limits=LIMITS)
    try:
        async with opened(a):
            raw = await asyncio.to_thread(zenoh.open, zenoh_config(net.config()))
            try:
                tokens = [raw.liveliness().declare_token(f"flock/alpha/alive/{i}")
                          for i in [*range(100, 300), 3]]
                await asyncio.sleep(1.0)
                assert a.members() == frozenset()
                assert len(a._tokens) == 201
                b, c = net.make(2, auth=agent_auth(), limits=LIMITS), net.make(3, auth=agent_auth(), limits=LIMITS)
                async with opened(b, c):
                    await wait_heard(a, (b, c), timeout_s=10.0)
                    assert a.members() == frozenset({2, 3})
                for t in tokens:
                    t.undeclare()
            finally:
                await asyncio.to_thread(raw.close)
    finally:
        await net.aclose()


def test_an_open_bus_believes_a_token():
    """Security off: the token is the membership (an open bus cannot authenticate a state
    either); the ack kind round-trips the codec."""
    assert CODEC.decode(CODEC.encode(CommandAck(agent_id=4, command_id=99))) == CommandAck(agent_id=4, command_id=99)

    async def main():
        hub = MemoryHub()
        a, b = MemoryBus(hub, "alpha", 1, DATUM), MemoryBus(hub, "alpha", 2, DATUM)
        async with opened(a, b):
            await asyncio.sleep(0.01)
            return a.members()

    assert run(main()) == frozenset({2})


def test_every_zenoh_session_drops_large_messages():
    """Every Zenoh session of the swarm drops received messages above 64 KiB in Zenoh itself."""
    from flockctl.transport import ZenohConfig
    from flockctl.transport.payloads import MAX_DIGEST_BYTES
    from flockctl.transport.zenoh_bus import zenoh_config

    items = dict(ZenohConfig().json5_items())
    assert '"size_limit": 65536' in items["low_pass_filter"]
    assert MAX_DIGEST_BYTES + 96 < 65536  # the largest payload of the swarm passes
    zenoh_config(ZenohConfig())  # Zenoh accepts it
    assert ZenohBus  # the adapter the setting is for
