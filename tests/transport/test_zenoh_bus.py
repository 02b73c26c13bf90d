"""Zenoh-specific behaviour: topologies (client to a router), config, failures, crashes."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from flockctl.errors import BusError, ConfigError
from flockctl.transport import (
    AgentState,
    Command,
    CommandKind,
    InitialPosition,
    MemberLeft,
    StartEpoch,
    ZenohBus,
    ZenohConfig,
)
from flockctl.transport.zenoh_bus import zenoh_config

from ._nets import DATUM, free_tcp_port, opened, wait_for

pytestmark = pytest.mark.timeout(60)


def st(agent_id: int, seq: int = 0) -> AgentState:
    return AgentState(agent_id=agent_id, seq=seq, t_s=float(seq), pos_enu_m=(float(agent_id), 0.0, 5.0))


async def test_clients_through_an_in_process_router():
    """Ground station = a bus in router mode; agents are clients of it and of nothing else."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router_cfg = ZenohConfig(mode="router", listen=(ep,), multicast_scouting=False)
    client_cfg = ZenohConfig(mode="client", connect=(ep,), multicast_scouting=False)
    gcs = ZenohBus("alpha", None, DATUM, config=router_cfg)
    a = ZenohBus("alpha", 1, DATUM, config=client_cfg)
    b = ZenohBus("alpha", 2, DATUM, config=client_cfg)
    async with opened(gcs, a, b):
        await wait_for(lambda: {1, 2} <= gcs.members() and a.members() == {2} and b.members() == {1})
        # client -> router -> client
        got: list = []
        async with asyncio.timeout(5):
            seq = 0
            while not got:
                a.publish_state(st(1, seq))
                seq += 1
                got = [e for e in b.poll_events() if isinstance(e, AgentState)]
                await asyncio.sleep(0.02)
        assert got[0].agent_id == 1
        # router's own publications reach clients; clients' p(0) is served to a late client
        gcs.publish_start(StartEpoch(epoch_id=1, t0_unix_s=1.8e9))
        a.publish_initial(InitialPosition(agent_id=1, epoch_id=1, pos0_enu_m=(1.0, 0.0, 5.0)))
        gcs.publish_command(Command(kind=CommandKind.HOLD, command_id=9))
        await wait_for(lambda: any(isinstance(e, Command) for e in a.poll_events()))
        late = ZenohBus("alpha", 3, DATUM, config=client_cfg)
        async with late:
            async with asyncio.timeout(5):
                while 1 not in await late.query_initial(timeout_s=0.5):
                    await asyncio.sleep(0.05)
            assert (await late.query_epoch(timeout_s=0.5)).epoch_id == 1
    assert gcs.session is None and a.session is None


async def test_client_without_router_fails_with_bus_error():
    cfg = ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{free_tcp_port()}",), multicast_scouting=False)
    bus = ZenohBus("alpha", 1, DATUM, config=cfg)
    with pytest.raises(BusError, match="failed to open"):
        async with asyncio.timeout(15):
            await bus.__aenter__()
    assert not bus.is_open


CRASHER = textwrap.dedent(
    """
    import asyncio, sys
    from flockctl.frames import Datum
    from flockctl.transport import ZenohBus, ZenohConfig
    async def main():
        cfg = ZenohConfig(connect=(sys.argv[1],), listen=(sys.argv[2],), multicast_scouting=False,
                          gossip_scouting=False, lease_ms=1000)
        async with ZenohBus("alpha", 7, Datum(47.397742, 8.545594, 488.0), config=cfg):
            print("up", flush=True)
            await asyncio.sleep(60)
    asyncio.run(main())
    """
)


async def test_killed_process_is_seen_leaving():
    """SIGKILL (no clean undeclare): the others see the member leave within the lease."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = ZenohConfig(listen=(ep,), multicast_scouting=False, gossip_scouting=False, lease_ms=1000)
    async with ZenohBus("alpha", 1, DATUM, config=cfg) as a:
        proc = subprocess.Popen(
            [sys.executable, "-c", CRASHER, ep, f"tcp/127.0.0.1:{free_tcp_port()}"],
            stdout=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        try:
            await wait_for(lambda: 7 in a.members(), timeout_s=20)
            t_kill = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            async with asyncio.timeout(5):
                while MemberLeft(7) not in a.poll_events():
                    await asyncio.sleep(0.01)
            assert time.monotonic() - t_kill < 3.0
            assert 7 not in a.members()
        finally:
            proc.kill()
            proc.wait(timeout=10)


def test_config_is_accepted_by_zenoh():
    for cfg in (
        ZenohConfig(),
        ZenohConfig(multicast_scouting=False, listen=("tcp/0.0.0.0:7447",), connect=("tcp/10.0.0.2:7447",)),
        ZenohConfig(mode="client", connect=("tcp/10.0.0.1:7447",)),
        ZenohConfig(mode="router", listen=("tcp/0.0.0.0:7447",), lease_ms=3000),
    ):
        zc = zenoh_config(cfg)
        assert json.loads(zc.get_json("mode")) == cfg.mode
        assert json.loads(zc.get_json("scouting/multicast/enabled")) == cfg.multicast_scouting
        assert json.loads(zc.get_json("connect/endpoints")) == list(cfg.connect)
        assert json.loads(zc.get_json("transport/link/tx/lease")) == cfg.lease_ms


@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"mode": "mesh"}, "mode"),
        ({"connect": ("10.0.0.1:7447",)}, "connect"),
        ({"listen": ("tcp/ 1",)}, "listen"),
        ({"multicast_scouting": "yes"}, "multicast_scouting"),
        ({"lease_ms": 0}, "lease_ms"),
        ({"close_timeout_s": -1}, "close_timeout_s"),
        ({"mode": "client", "multicast_scouting": False}, "connect"),
    ],
)
def test_bad_config_names_the_key(kwargs, key):
    with pytest.raises(ConfigError) as info:
        ZenohConfig(**kwargs)
    assert info.value.key == key


def test_config_from_mapping():
    cfg = ZenohConfig.from_mapping(
        {"mode": "peer", "connect": ["tcp/10.0.0.2:7447"], "multicast_scouting": False}, file="swarm.toml"
    )
    assert cfg.connect == ("tcp/10.0.0.2:7447",) and not cfg.multicast_scouting
    with pytest.raises(ConfigError) as info:
        ZenohConfig.from_mapping({"mode": "peer", "conect": []}, file="swarm.toml")
    assert info.value.key == "zenoh.conect" and "swarm.toml" in str(info.value)
    with pytest.raises(ConfigError) as info:
        ZenohConfig.from_mapping({"lease_ms": "long"}, file="swarm.toml")
    assert info.value.key == "zenoh.lease_ms"


def test_receive_mode_follows_the_bus_role_and_is_validated():
    """An agent's bus (own id) polls by default, an observer's takes callbacks; bad periods refused."""
    from flockctl.transport.zenoh_bus import AGENT_POLL_S

    assert ZenohBus("alpha", 3, DATUM).receive_poll_s == AGENT_POLL_S
    assert ZenohBus("alpha", None, DATUM).receive_poll_s is None
    assert ZenohBus("alpha", 3, DATUM, receive_poll_s=None).receive_poll_s is None
    assert ZenohBus("alpha", None, DATUM, receive_poll_s=0.005).receive_poll_s == 0.005
    for bad in (0.0, 0.5, True, "fast", -1.0):
        with pytest.raises(BusError):
            ZenohBus("alpha", 3, DATUM, receive_poll_s=bad)


async def test_polled_receive_holds_samples_until_drained_and_delivers_them_in_order():
    """With a long poll period, nothing reaches the event queue until ``drain()`` (the agent's
    tick), which then delivers every sample held, in the order sent; the poller delivers the
    rest on its own."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = ZenohBus("alpha", None, DATUM, config=ZenohConfig(mode="router", listen=(ep,), multicast_scouting=False))
    client = ZenohConfig(mode="client", connect=(ep,), multicast_scouting=False)
    rx = ZenohBus("alpha", 1, DATUM, config=client, receive_poll_s=0.1)
    tx = ZenohBus("alpha", 2, DATUM, config=client)
    async with opened(router, rx, tx):
        await wait_for(lambda: 2 in rx.members() and 1 in tx.members())
        await asyncio.sleep(0.3)  # the subscriptions are known to the router
        rx.drain()
        rx.poll_events()
        # wait right after a poll, so that the poller stays asleep while we look
        drained = 0
        async with asyncio.timeout(10):
            while drained == 0:
                for seq in range(1, 6):
                    tx.publish_state(st(2, seq))
                t_sent = time.monotonic()
                await asyncio.sleep(0.02)
                if time.monotonic() - t_sent > 0.05:
                    continue
                queued = [e for e in rx.poll_events() if isinstance(e, AgentState)]
                drained = rx.drain()
                got = [e for e in rx.poll_events() if isinstance(e, AgentState)]
        assert drained >= 1 and got  # held in the ring until drain(), delivered by it
        assert [e.seq for e in got] == sorted(e.seq for e in got) and got[-1].seq <= 5
        assert len(queued) <= 5  # at most what the poller took before we looked
        # the poller alone delivers too (no drain() calls)
        tx.publish_state(st(2, 100))
        await wait_for(lambda: any(isinstance(e, AgentState) and e.seq == 100 for e in rx.poll_events()), 5.0)
        assert rx.drain() == 0  # nothing left


async def test_a_drain_delivers_the_states_around_a_huge_garbage_and_a_deleted_sample_in_order():
    """Over real Zenoh: a drain hands the states it took to the bus at once (_receive_batch);
    a payload beyond MAX_RAW_BYTES is refused by its length in its place, garbage is counted
    invalid, a DELETE sample is nothing, and the states around them arrive in the order sent."""
    import zenoh

    from flockctl.transport._base import MAX_RAW_BYTES

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = ZenohBus("alpha", None, DATUM, config=ZenohConfig(mode="router", listen=(ep,), multicast_scouting=False))
    client = ZenohConfig(mode="client", connect=(ep,), multicast_scouting=False)
    rx = ZenohBus("alpha", 1, DATUM, config=client, receive_poll_s=0.1)  # drained (by us or its poll)
    async with opened(router, rx):
        raw = await asyncio.to_thread(zenoh.open, zenoh_config(client))
        try:
            await asyncio.sleep(0.3)  # the subscriptions are known to the router
            rx.drain()
            rx.poll_events()
            invalid0 = sum(rx.counters().invalid.values())
            enc = rx.codec.encode
            raw.put("flock/alpha/state/2", enc(st(2, 1)))
            raw.put("flock/alpha/state/3", bytes(MAX_RAW_BYTES + 1000))
            raw.put("flock/alpha/state/4", b"\x01\x01garbage")
            raw.delete("flock/alpha/state/5")
            raw.put("flock/alpha/state/2", enc(st(2, 2)))
            raw.put("flock/alpha/state/6", enc(st(6, 1)))
            got: list = []
            async with asyncio.timeout(10):
                while len(got) < 3:
                    await asyncio.sleep(0.05)
                    rx.drain()
                    got += [e for e in rx.poll_events() if isinstance(e, AgentState)]
            assert [(e.agent_id, e.seq) for e in got] == [(2, 1), (2, 2), (6, 1)]
            assert sum(rx.counters().invalid.values()) - invalid0 == 2  # the huge one and the garbage
        finally:
            await asyncio.to_thread(raw.close)


async def test_a_polled_relay_relays():
    """The swarm runner's bus: a relay with polled receive (it drains before each digest). Its
    digests carry the states on to a digest reader, in order, within a fraction of its poll."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    relay = ZenohBus("alpha", None, DATUM, receive_poll_s=0.1, relay_period_s=0.02,
                     config=ZenohConfig(mode="router", listen=(ep,), multicast_scouting=False))
    client = ZenohConfig(mode="client", connect=(ep,), multicast_scouting=False)
    rx = ZenohBus("alpha", 1, DATUM, config=client, state_source="digest")
    tx = ZenohBus("alpha", 2, DATUM, config=client)
    async with opened(relay, rx, tx):
        await wait_for(lambda: {1, 2} <= relay.members() and 2 in rx.members())
        await asyncio.sleep(0.3)  # the subscriptions are known to the router
        delays: list[float] = []
        seqs: list[int] = []
        async with asyncio.timeout(20):
            seq = 0
            while len(delays) < 40:
                seq += 1
                tx.publish_state(AgentState(agent_id=2, seq=seq, t_s=time.time(), pos_enu_m=(2.0, 0.0, 5.0)))
                await asyncio.sleep(0.013)
                rx.drain()
                now = time.time()
                got = [e for e in rx.poll_events() if isinstance(e, AgentState)]
                seqs += [e.seq for e in got]
                delays += [now - e.t_s for e in got]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        delays.sort()
        assert delays[len(delays) // 2] < 0.1 and delays[-1] < 1.0, [round(d, 3) for d in delays]


async def test_defer_poll_holds_the_bus_poll_until_the_consumer_falls_silent():
    """After ``defer_poll(s)`` (what the agent's tick does) the bus's own poll does not run for
    ``s`` even though its period is shorter: samples wait for the consumer's next drain; if that
    never comes, the poll delivers them once ``s`` is over."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = ZenohBus("alpha", None, DATUM, config=ZenohConfig(mode="router", listen=(ep,), multicast_scouting=False))
    client = ZenohConfig(mode="client", connect=(ep,), multicast_scouting=False)
    rx = ZenohBus("alpha", 1, DATUM, config=client, receive_poll_s=0.02)
    tx = ZenohBus("alpha", 2, DATUM, config=client)
    async with opened(router, rx, tx):
        await wait_for(lambda: 2 in rx.members() and 1 in tx.members())
        await asyncio.sleep(0.3)  # the subscriptions are known to the router
        held = None
        seq = 0
        async with asyncio.timeout(10):
            while held is None:  # a loaded machine may oversleep the deferral: try again
                rx.drain()
                rx.poll_events()
                rx.defer_poll(0.5)
                t0 = time.monotonic()
                seq += 1
                tx.publish_state(st(2, seq))
                await asyncio.sleep(0.15)  # several poll periods, well inside the deferral
                queued = [e for e in rx.poll_events() if isinstance(e, AgentState)]
                if time.monotonic() - t0 < 0.4:
                    held = queued
        assert held == []  # the poll stayed asleep: the sample waits in the ring
        t1 = time.monotonic()
        await wait_for(lambda: any(isinstance(e, AgentState) and e.seq == seq for e in rx.poll_events()), 5.0)
        assert time.monotonic() - t1 < 4.0  # the poll ran on its own once the deferral ended
        rx.defer_poll(0.001)  # never below the poll period: no busy loop
        assert rx.drain() == 0


_RUNTIME_PROBE = """
import asyncio, os, sys
from flockctl.frames import Datum
from flockctl.transport import ZenohConfig
from flockctl.transport.zenoh_bus import AGENT_RUNTIME, ZenohBus, use_runtime

preset = os.environ.get("ZENOH_RUNTIME")
ok = use_runtime(AGENT_RUNTIME)

async def main():
    ep = sys.argv[1]
    router = ZenohConfig(mode="router", listen=(ep,), multicast_scouting=False)
    client = ZenohConfig(mode="client", connect=(ep,), multicast_scouting=False)
    datum = Datum(47.4, 8.5, 488.0)
    async with ZenohBus("alpha", None, datum, config=router), ZenohBus("alpha", 1, datum, config=client):
        await asyncio.sleep(0.5)  # a link up: Zenoh's receive and transmit tasks running
        names = sorted(open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task"))
    os.environ.pop("ZENOH_RUNTIME", None)
    late = use_runtime(AGENT_RUNTIME)  # a session is open: too late, and nothing set
    print(ok, late and "ZENOH_RUNTIME" in os.environ, " ".join(names))

asyncio.run(main())
"""


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="thread names from /proc")
@pytest.mark.parametrize("preset", [None, "(app: (worker_threads: 1))"])
def test_use_runtime_gives_an_agent_process_one_zenoh_worker_thread(preset):
    """``use_runtime(AGENT_RUNTIME)`` before the first session: Zenoh's receive and transmit run
    on its app thread (no rx-*/tx-* threads); an operator's ZENOH_RUNTIME wins (the default
    threads then); once a session is open it is too late (False). In a fresh process: a
    process's Zenoh runtime is fixed by its first session."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if preset is not None:
        env["ZENOH_RUNTIME"] = preset
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = subprocess.run([sys.executable, "-c", _RUNTIME_PROBE, ep], env=env, capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    ok, after, threads = out[0], out[1], out[2:]
    assert "app-0" in threads
    if preset is None:
        assert (ok, after) == ("True", "False")
        assert not [t for t in threads if t.startswith(("rx-", "tx-"))], threads
    else:
        assert (ok, after) == ("False", "False") and any(t.startswith("rx-") for t in threads), threads
