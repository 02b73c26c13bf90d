"""The real agent flying sim_bridge (real UDP) under forged and real start epochs.

Finding of issue 11: a forged epoch (higher id, t0 = now) froze the flocking law in every
agent (the law's model clock took no step until the new model time passed the old one). Now
an epoch is believed only from the ground station's key on a secure bus, and a real new epoch
restarts the law at its t0: the model clock never stands still.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from test_contract import FAST_PX4, free_udp_ports

from flockctl import clock as _clock
from flockctl.agent.config import load_agent_config
from flockctl.agent.runner import Agent
from flockctl.autopilot import open_link
from flockctl.security import Authenticator
from flockctl.transport import (
    Codec,
    Command,
    CommandKind,
    InitialPosition,
    Lifecycle,
    MemoryBus,
    MemoryHub,
    StartEpoch,
)
from sim_bridge.bridge import SimBridge
from sim_bridge.config import BridgeConfig

pytestmark = [pytest.mark.timeout(120), pytest.mark.lockstep]

_ids = itertools.count(1)
SWARM_KEY = bytes(range(32))


@contextlib.asynccontextmanager
async def agent_on_bus(tmp_path, *, secure: bool):
    base = free_udp_ports(1)
    cfg = BridgeConfig(vehicles=1, base_port=base, api_bind_base=0, gcs_port=0, seed=5, params=FAST_PX4)
    acfg = load_agent_config(None, altitude_m=2.5, state_dir=str(tmp_path), connect_timeout_s=10.0)
    hub = MemoryHub()
    gcs_key = Ed25519PrivateKey.generate()
    a_kw, g_kw = {}, {}
    if secure:
        a_kw = {"auth": Authenticator(swarm_key=SWARM_KEY, gcs_public=gcs_key.public_key())}
        g_kw = {"auth": Authenticator(swarm_key=SWARM_KEY, gcs_private=gcs_key)}
    name, datum = acfg.swarm.name, acfg.swarm.datum
    async with SimBridge(cfg) as bridge:
        link = open_link(f"udpin:127.0.0.1:{base}", "pymavlink", options=acfg.link)
        async with (link, MemoryBus(hub, name, 1, datum, **a_kw) as bus,
                    MemoryBus(hub, name, None, datum, **g_kw) as gcs):
            agent = Agent(1, acfg, link, bus)
            async with asyncio.TaskGroup() as tg:
                run = tg.create_task(agent.run())
                yield hub, Codec(name, datum.tag, 3), agent, gcs, run
                if not run.done():
                    run.cancel()


async def until(pred, timeout_s: float) -> None:
    async with asyncio.timeout(timeout_s):
        while not pred():
            await asyncio.sleep(0.05)


async def start_to_ready(agent, gcs, run) -> None:
    async with asyncio.timeout(30.0):
        while agent.s.lifecycle is Lifecycle.IDLE and not run.done():
            gcs.publish_command(Command(kind=CommandKind.START, command_id=next(_ids)))
            await asyncio.sleep(0.5)
    await until(lambda: agent.s.lifecycle is Lifecycle.READY, 40.0)


async def fly_epoch_1(agent, gcs, run) -> None:
    await start_to_ready(agent, gcs, run)
    gcs.publish_start(StartEpoch(epoch_id=1, t0_unix_s=_clock.now() + 0.5))
    await until(lambda: agent.s.lifecycle is Lifecycle.FLOCKING, 5.0)
    await until(lambda: (agent.law.clock.t_s or 0.0) > 3.0, 10.0)


async def model_time_advance(agent, seconds: float) -> float:
    t_a = agent.law.clock.t_s
    await asyncio.sleep(seconds)
    return agent.law.clock.t_s - t_a


@pytest.mark.parametrize("secure", [False, True], ids=["open-bus", "secure-bus"])
async def test_a_new_epoch_never_freezes_the_law(tmp_path, secure):
    async with agent_on_bus(tmp_path, secure=secure) as (hub, codec, agent, gcs, run):
        await fly_epoch_1(agent, gcs, run)
        if secure:  # a forged epoch (no signature): not believed, the flock flies on
            hub.put("flock/demo/epoch", codec.encode(StartEpoch(epoch_id=2, t0_unix_s=_clock.now())))
            await asyncio.sleep(0.3)
            assert agent.s.epoch.epoch_id == 1
            assert agent.bus.counters().rejected["auth"] >= 1
        # the ground station's new epoch, t0 = now: the law restarts at the new t0 and runs
        gcs.publish_start(StartEpoch(epoch_id=3, t0_unix_s=_clock.now()))
        await until(lambda: agent.s.epoch.epoch_id == 3, 2.0)
        await asyncio.sleep(0.3)
        assert agent.s.lifecycle is Lifecycle.FLOCKING
        assert agent.law.clock.t_s < 1.5  # the new epoch's model time, not the old one's
        advance = await model_time_advance(agent, 1.5)
        assert advance > 1.0  # (today's code: 0, frozen until the new time passes the old)
        gcs.publish_command(Command(kind=CommandKind.LAND, command_id=next(_ids)))
        async with asyncio.timeout(40.0):
            await run


@pytest.mark.parametrize("neighbour", [False, True], ids=["p0-missed", "every-p0-known"])
async def test_a_member_slow_to_answer_the_p0_query_never_stops_the_setpoints(tmp_path, neighbour):
    """At t0 the agent asks the flock for the p(0)s it missed; the query waits for every
    member's answer, up to 1 s. A member that never answers (overloaded, or hostile) held the
    first flocking tick - and every setpoint - that long: the vehicle's guard commanded Hold at
    t0 (measured: a SITL swarm of 50, every vehicle). Where every live member's p(0) is known
    (a neighbour announced its own before t0), nothing is asked. Real Zenoh, real UDP."""
    import zenoh

    from flockctl.transport import ZenohBus, ZenohConfig
    from flockctl.transport.zenoh_bus import zenoh_config
    from tests.transport._nets import free_tcp_port

    base = free_udp_ports(1)
    cfg = BridgeConfig(vehicles=1, base_port=base, api_bind_base=0, gcs_port=0, seed=5, params=FAST_PX4)
    acfg = load_agent_config(None, altitude_m=2.5, state_dir=str(tmp_path), connect_timeout_s=10.0)
    name, datum = acfg.swarm.name, acfg.swarm.datum
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = ZenohConfig(mode="router", listen=(ep,), multicast_scouting=False)
    client = ZenohConfig(mode="client", connect=(ep,), multicast_scouting=False)
    held: list = []  # the queries the silent member keeps and never answers
    async with SimBridge(cfg):
        link = open_link(f"udpin:127.0.0.1:{base}", "pymavlink", options=acfg.link)
        async with (ZenohBus(name, None, datum, config=router) as gcs, link,
                    ZenohBus(name, 1, datum, config=client, dims=3) as bus,
                    contextlib.AsyncExitStack() as stack):
            other = await stack.enter_async_context(  # a neighbour, announcing its p(0)
                ZenohBus(name, 2, datum, config=client, dims=3)) if neighbour else None
            silent = await asyncio.to_thread(zenoh.open, zenoh_config(client))
            try:
                silent.declare_queryable(f"flock/{name}/init/*", held.append)
                agent = Agent(1, acfg, link, bus)
                async with asyncio.TaskGroup() as tg:
                    run = tg.create_task(agent.run())
                    await start_to_ready(agent, gcs, run)
                    await until(lambda: bus.members() == ({2} if neighbour else set()), 10.0)
                    gcs.publish_start(StartEpoch(epoch_id=1, t0_unix_s=_clock.now() + 1.0))
                    if neighbour:
                        other.publish_initial(InitialPosition(agent_id=2, epoch_id=1,
                                                              pos0_enu_m=(30.0, 30.0, 2.5)))
                    await until(lambda: agent.s.lifecycle is Lifecycle.FLOCKING, 5.0)
                    ticks0, t_a = agent.counters["ticks"], _clock.monotonic()
                    await asyncio.sleep(1.5)
                    rate = (agent.counters["ticks"] - ticks0) / (_clock.monotonic() - t_a)
                    if neighbour:
                        assert 2 in agent.table.pos0 and not held  # nothing missed: nothing asked
                    else:
                        assert held, "the agent did not ask for the p(0)s at t0"
                    assert rate > 0.8 * acfg.agent.control_rate_hz, rate  # (before the fix: 1.3/s)
                    assert agent.state.name == "FLOCKING"
                    assert all(e.name != "STREAM_GAP" for _, e, _ in agent.transitions)
                    assert agent.link.stale_events == 0  # the link's guard never saw a gap
                    run.cancel()
            finally:
                held.clear()
                await asyncio.to_thread(silent.close)
