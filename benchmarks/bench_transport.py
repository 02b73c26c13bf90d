"""Neighbour-bus benchmark: payload sizes, codec speed, Zenoh loopback latency and fan-in.

    python benchmarks/bench_transport.py [--samples 2000] [--quick]

Baselines measured in the same run:
- codec: msgspec msgpack (array_like) of the very same Structs;
- latency: a raw zenoh put -> subscriber callback (no bus, no decode, no loop hand-off),
  and the in-memory bus on one loop.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import threading
import time
from collections.abc import Callable

import msgspec

from flockctl.frames import Datum
from flockctl.ports import free_tcp_port as free_port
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
    ZenohBus,
    ZenohConfig,
)

DATUM = Datum(47.397742, 8.545594, 488.0)


def samples(dims: int) -> dict[str, object]:
    p = (12.25, -7.5, 10.0)[:dims]
    return {
        "state": AgentState(agent_id=17, seq=123456, t_s=1.8e9, pos_enu_m=p, lifecycle=Lifecycle.FLOCKING),
        "state+ref": AgentState(agent_id=17, seq=123456, t_s=1.8e9, pos_enu_m=p, ref_enu_m=p,
                                lifecycle=Lifecycle.FLOCKING),
        "initial": InitialPosition(agent_id=17, epoch_id=3, pos0_enu_m=p),
        "epoch": StartEpoch(epoch_id=3, t0_unix_s=1.8e9),
        "epoch+vel": StartEpoch(epoch_id=3, t0_unix_s=1.8e9, migration_vel_enu_m_s=(1.0, 0.0, 0.0)[:dims]),
        "command": Command(kind=CommandKind.HOLD, command_id=4242),
        "migrate": Command(kind=CommandKind.MIGRATE, command_id=4242, vel_enu_m_s=(1.0, 0.0, 0.0)[:dims]),
    }


def rate(fn: Callable[[], object], min_time_s: float = 0.3) -> float:
    n, t0 = 0, time.perf_counter()
    while True:
        for _ in range(500):
            fn()
        n += 500
        dt = time.perf_counter() - t0
        if dt >= min_time_s:
            return n / dt


def bench_codec(quick: bool) -> None:
    t = 0.1 if quick else 0.3
    print("== payload size (bytes) and codec speed (messages/s) ==")
    print(f"{'kind':<12}{'dims':>5}{'size':>6}{'msgpack':>9}{'encode/s':>12}{'decode/s':>12}"
          f"{'msgpack enc/s':>15}{'msgpack dec/s':>15}{'dec ratio':>10}")
    for dims in (2, 3):
        codec = Codec("alpha", DATUM.tag, dims)
        for name, msg in samples(dims).items():
            data = codec.encode(msg)
            mp_enc = msgspec.msgpack.Encoder()
            mp_dec = msgspec.msgpack.Decoder(type(msg))
            mp = mp_enc.encode(msg)
            enc = rate(lambda: codec.encode(msg), t)
            dec = rate(lambda: codec.decode(data), t)
            menc = rate(lambda: mp_enc.encode(msg), t)
            mdec = rate(lambda: mp_dec.decode(mp), t)
            print(f"{name:<12}{dims:>5}{len(data):>6}{len(mp):>9}{enc:>12,.0f}{dec:>12,.0f}"
                  f"{menc:>15,.0f}{mdec:>15,.0f}{dec / mdec:>10.2f}")
    print("(msgpack = msgspec.msgpack of the same Struct, dict form, no validation: size/speed baseline)")


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def zcfg(listen: str, connect: tuple[str, ...] = ()) -> ZenohConfig:
    return ZenohConfig(listen=(listen,), connect=connect, multicast_scouting=False, gossip_scouting=False)


async def bus_latency(make_pair, n: int, period_s: float) -> list[float]:
    """publish_state -> next_event latency, seconds (t_s carries perf_counter at publish)."""
    a, b = make_pair()
    async with a, b:
        async with asyncio.timeout(10):
            while 2 not in a.members():
                await asyncio.sleep(0.01)
        lat: list[float] = []

        async def receive() -> None:
            while len(lat) < n:
                ev = await a.next_event()
                if isinstance(ev, AgentState):
                    lat.append(time.perf_counter() - ev.t_s)

        async with asyncio.timeout(60):
            rx = asyncio.create_task(receive())
            # warm-up until the first state arrives
            while not lat:
                b.publish_state(AgentState(agent_id=2, seq=0, t_s=time.perf_counter(), pos_enu_m=(0, 0, 0)))
                await asyncio.sleep(0.01)
            lat.clear()
            seq = 1
            while not rx.done():
                b.publish_state(AgentState(agent_id=2, seq=seq, t_s=time.perf_counter(), pos_enu_m=(1, 2, 3)))
                seq += 1
                await asyncio.sleep(period_s)
            await rx
        return lat


def raw_zenoh_latency(n: int, period_s: float) -> list[float]:
    import zenoh

    from flockctl.transport.zenoh_bus import zenoh_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    s1 = zenoh.open(zenoh_config(zcfg(ep)))
    s2 = zenoh.open(zenoh_config(zcfg(f"tcp/127.0.0.1:{free_port()}", (ep,))))
    lat: list[float] = []
    done = threading.Event()

    def cb(sample) -> None:
        t = float(sample.payload.to_bytes())
        if t > 0:
            lat.append(time.perf_counter() - t)
            if len(lat) >= n:
                done.set()

    sub = s1.declare_subscriber("bench/raw", cb)
    pub = s2.declare_publisher("bench/raw", congestion_control=zenoh.CongestionControl.DROP)
    deadline = time.monotonic() + 10
    while not lat and time.monotonic() < deadline:
        pub.put(repr(time.perf_counter()).encode())
        time.sleep(0.01)
    lat.clear()
    while not done.is_set() and time.monotonic() < deadline + 60:
        pub.put(repr(time.perf_counter()).encode())
        time.sleep(period_s)
    sub.undeclare()
    s1.close()
    s2.close()
    return lat[:n]


async def fan_in(rate_hz: float, duration_s: float, agents: int) -> tuple[int, int]:
    """One observer publishes states of ``agents`` ids at ``rate_hz`` total; one bus receives."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    rx = ZenohBus("alpha", 1, DATUM, config=zcfg(ep))
    tx = ZenohBus("alpha", None, DATUM, config=zcfg(f"tcp/127.0.0.1:{free_port()}", (ep,)))
    async with rx, tx:
        async with asyncio.timeout(10):
            while not tx.session.info.peers_zid():
                await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        sent = 0
        t0 = time.perf_counter()
        batch = max(1, int(rate_hz * 0.01))
        while time.perf_counter() - t0 < duration_s:
            for _ in range(batch):
                aid = 2 + sent % agents
                tx.publish_state(AgentState(agent_id=aid, seq=sent, t_s=0.0, pos_enu_m=(1, 2, 3)))
                sent += 1
            rx.poll_events()
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.3)
        rx.poll_events()
        got = rx.counters().received
        from flockctl.transport import MessageKind

        return sent, got[MessageKind.STATE]


async def bench_latency(n: int, quick: bool) -> None:
    period = 0.005
    print(f"\n== publish -> receive latency, {n} states at {1 / period:.0f} Hz, loopback ==")

    def zenoh_pair(window_s: float | None = None):
        ep = f"tcp/127.0.0.1:{free_port()}"
        kw = {} if window_s is None else {"handoff_window_s": window_s}
        return (ZenohBus("alpha", 1, DATUM, config=zcfg(ep), **kw),
                ZenohBus("alpha", 2, DATUM, config=zcfg(f"tcp/127.0.0.1:{free_port()}", (ep,))))

    def memory_pair():
        hub = MemoryHub()
        return MemoryBus(hub, "alpha", 1, DATUM), MemoryBus(hub, "alpha", 2, DATUM)

    raw = await asyncio.to_thread(raw_zenoh_latency, n, period)
    zb = await bus_latency(lambda: zenoh_pair(0.002), n, period)
    zb0 = await bus_latency(zenoh_pair, n, period)
    mem = await bus_latency(memory_pair, n, period)
    base50 = statistics.median(raw)
    print(f"{'path':<40}{'p50 us':>10}{'p99 us':>10}{'max us':>10}{'p50 ratio':>11}")
    for name, xs in (("raw zenoh put->callback (baseline)", raw),
                     ("ZenohBus publish->event (2 ms window)", zb),
                     ("ZenohBus publish->event (default)", zb0),
                     ("MemoryBus publish->event", mem)):
        print(f"{name:<40}{statistics.median(xs) * 1e6:>10.0f}{pct(xs, 0.99) * 1e6:>10.0f}"
              f"{max(xs) * 1e6:>10.0f}{statistics.median(xs) / base50:>11.2f}")

    print("\n== fan-in: states/s into one ZenohBus (one publisher session, many agent ids) ==")
    print(f"{'offered/s':>10}{'agents':>8}{'sent':>8}{'received':>10}{'loss %':>8}")
    for hz, agents in ((1000, 50), (4000, 200)) if not quick else ((1000, 50),):
        sent, got = await fan_in(hz, 1.0 if quick else 3.0, agents)
        print(f"{hz:>10}{agents:>8}{sent:>8}{got:>10}{100 * (1 - got / sent):>8.2f}")


SWARM_AGENT = r"""
import asyncio, json, sys, time
from flockctl.frames import Datum
from flockctl.transport import AgentState, ZenohBus, ZenohConfig
agent_id, n, duration_s, cfg = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), json.loads(sys.argv[4])
cfg["connect"], cfg["listen"] = tuple(cfg["connect"]), tuple(cfg["listen"])
source = cfg.pop("state_source", "direct")
async def main():
    async with ZenohBus("bench", agent_id, Datum(47.397742, 8.545594, 488.0), config=ZenohConfig(**cfg),
                        state_source=source) as bus:
        t_join = time.monotonic()
        async with asyncio.timeout(60):
            while len(bus.members()) < n - 1:
                bus.poll_events(); await asyncio.sleep(0.05)
        joined_s = time.monotonic() - t_join
        print("READY", flush=True)
        sys.stdin.readline()  # go
        import resource
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.monotonic(); seq = 0; got = 0
        while time.monotonic() - t0 < duration_s:
            bus.publish_state(AgentState(agent_id=agent_id, seq=seq, t_s=time.time(), pos_enu_m=(1.0 * agent_id, 0.0, 10.0)))
            seq += 1
            got += sum(isinstance(e, AgentState) for e in bus.poll_events())
            await asyncio.sleep(0.05)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu_run_s = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
        rss_kb = int([l for l in open("/proc/self/status") if l.startswith("VmRSS")][0].split()[1])
        print(json.dumps({"sent": seq, "got": got, "joined_s": joined_s, "rss_mb": rss_kb / 1024, "cpu_run_s": cpu_run_s}), flush=True)
asyncio.run(main())
"""


ROUTER = r"""
import asyncio, sys
from flockctl.frames import Datum
from flockctl.transport import ZenohBus, ZenohConfig
async def main():
    period = eval(sys.argv[2])
    cfg = ZenohConfig(mode="router", listen=(sys.argv[1],), multicast_scouting=False)
    async with ZenohBus("bench", None, Datum(47.397742, 8.545594, 488.0), config=cfg, relay_period_s=period) as bus:
        print("UP", flush=True)
        while True:
            bus.poll_events(); await asyncio.sleep(0.05)
asyncio.run(main())
"""


def swarm_run(n: int, topology: str, duration_s: float) -> dict[str, float]:
    """N agent processes at 20 Hz; topology "mesh" (peers, explicit endpoints), "router"
    (clients of a router) or "relay" (clients of a router whose bus relays digests at 20 Hz)."""
    import json
    import resource
    import subprocess
    import sys

    router = None
    relay_proc = None
    cfgs = []
    if topology in ("router", "relay"):
        ep = f"tcp/127.0.0.1:{free_port()}"
        relay_period = 0.05 if topology == "relay" else None
        # The router (and relay) runs in its own process, like flockctl swarm's recorder.
        relay_proc = subprocess.Popen([sys.executable, "-c", ROUTER, ep, repr(relay_period)],
                                      stdout=subprocess.PIPE, text=True)
        assert relay_proc.stdout is not None and relay_proc.stdout.readline().strip() == "UP"
        cfgs = [dict(mode="client", connect=[ep], listen=[], multicast_scouting=False,
                     state_source="digest" if topology == "relay" else "direct") for _ in range(n)]
    else:
        eps = [f"tcp/127.0.0.1:{free_port()}" for _ in range(n)]
        cfgs = [dict(mode="peer", connect=eps[:i], listen=[eps[i]], multicast_scouting=False,
                     gossip_scouting=False) for i in range(n)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t_start = time.monotonic()
    procs = [subprocess.Popen([sys.executable, "-c", SWARM_AGENT, str(i), str(n), str(duration_s),
                               json.dumps(cfgs[i])], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for i in range(n)]
    try:
        for p in procs:
            assert p.stdout is not None
            if p.stdout.readline().strip() != "READY":
                raise RuntimeError("agent process failed to join")
        ready_s = time.monotonic() - t_start
        mid = resource.getrusage(resource.RUSAGE_SELF)
        for p in procs:
            assert p.stdin is not None
            p.stdin.write("go\n")
            p.stdin.flush()
        results = [json.loads(p.stdout.readline()) for p in procs]  # type: ignore[union-attr]
        for p in procs:
            p.wait(timeout=30)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        if router is not None:
            router.close()
        if relay_proc is not None:
            relay_proc.kill()
            relay_proc.wait(timeout=10)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    del mid
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    sent = sum(r["sent"] for r in results)
    got = sum(r["got"] for r in results)
    return {
        "ready_s": ready_s,
        "cpu_s_per_agent": cpu_s / n,
        "delivery": got / max(1, sent * (n - 1)),
        "rss_mb": statistics.mean(r["rss_mb"] for r in results),
        "cpu_pct_per_agent": 100 * statistics.mean(r["cpu_run_s"] for r in results) / duration_s,
        "rate_hz": sent / n / duration_s,
    }


def bench_swarm(sizes: list[int], duration_s: float) -> None:
    print(f"\n== swarm: N agent processes at 20 Hz for {duration_s:g} s, loopback ==")
    print("(mesh: peers, explicit endpoints; router: clients of a router process (an observer bus);"
          "\n relay: the same router's bus relays a 20 Hz digest and agents use state_source='digest')")
    print("(ready = all processes started and saw N-1 members; cpu % = one agent's CPU during the run,"
          " 100 % = one core;\n delivery = states received / (sent x (N-1)); a relay forwards the newest"
          " state per agent per period,\n so a state superseded within one period is not counted as"
          " delivered; total cpu s/agent includes start-up and the router)")
    print(f"{'N':>4}{'topology':>10}{'ready s':>9}{'pub Hz':>8}{'delivery':>10}{'cpu %/agent':>13}"
          f"{'total cpu s/agent':>19}{'RSS MB':>8}")
    for n in sizes:
        for topo in ("mesh", "router", "relay"):
            r = swarm_run(n, topo, duration_s)
            print(f"{n:>4}{topo:>10}{r['ready_s']:>9.1f}{r['rate_hz']:>8.1f}{r['delivery']:>10.3f}"
                  f"{r['cpu_pct_per_agent']:>13.1f}{r['cpu_s_per_agent']:>19.2f}{r['rss_mb']:>8.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=2000, help="latency samples per path")
    ap.add_argument("--quick", action="store_true", help="shorter run")
    ap.add_argument("--swarm", type=int, nargs="*", default=None, metavar="N",
                    help="also run N agent processes (e.g. --swarm 10 50): mesh vs router topology")
    ap.add_argument("--swarm-duration", type=float, default=10.0)
    args = ap.parse_args()
    bench_codec(args.quick)
    asyncio.run(bench_latency(args.samples if not args.quick else 300, args.quick))
    if args.swarm:
        bench_swarm(args.swarm, args.swarm_duration)


if __name__ == "__main__":
    main()
