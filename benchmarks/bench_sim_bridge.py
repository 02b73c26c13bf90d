"""sim_bridge benchmarks: vehicles vs CPU, real-time factor, message latency, start-up, codec.

Run:  python benchmarks/bench_sim_bridge.py [--quick] [--max-vehicles 200] [--compare-realism]

Every figure is measured in this run; ratios are against the 1-vehicle bridge and against
pymavlink's own encoder measured here. The per-instance cost of a real PX4 SITL (7-20 % of a
core, docs/px4_conformance.md) is quoted for context, not re-measured. The machine may be shared:
the load average is printed with the results.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pymavlink.dialects.v20 import common as M

from sim_bridge import AutojumpClock, BridgeConfig, SimBridge
from sim_bridge.codec import LinkCodec

TICKS = os.sysconf("SC_CLK_TCK")


def free_base(count: int) -> int:
    for _ in range(100):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        base = s.getsockname()[1]
        s.close()
        if base + count < 65000:
            return base
    raise RuntimeError("no port range")


def proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


async def truth_time(port: int) -> float:
    loop = asyncio.get_running_loop()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    try:
        await loop.sock_sendto(s, b'{"cmd": "truth"}', ("127.0.0.1", port))
        async with asyncio.timeout(10):
            return json.loads(await loop.sock_recv(s, 1 << 20))["t_s"]
    finally:
        s.close()


async def bench_scale(n: int, seconds: float, extra: list[str]) -> dict:
    """Run ``python -m sim_bridge`` with N vehicles; CPU % of one core and real-time factor."""
    base = free_base(n)
    args = [
        sys.executable,
        "-m",
        "sim_bridge",
        "--vehicles",
        str(n),
        "--base-port",
        str(base),
        "--api-bind-base",
        "0",
        "--gcs-bind-base",
        "0",
        *extra,
    ]
    t0 = time.perf_counter()
    proc = await asyncio.create_subprocess_exec(
        *args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    try:
        async with asyncio.timeout(60):
            line = (await proc.stdout.readline()).decode()
        if not line.startswith("sim-bridge ready "):
            raise RuntimeError(
                f"bridge failed: {line} {(await proc.stderr.read()).decode()[-500:]}"
            )
        startup = time.perf_counter() - t0
        ready = json.loads(line[len("sim-bridge ready ") :])
        port = ready["truth"]["control"]
        await asyncio.sleep(1.0)  # warm up
        c0, w0, s0 = proc_cpu_s(proc.pid), time.perf_counter(), await truth_time(port)
        await asyncio.sleep(seconds)
        c1, w1, s1 = proc_cpu_s(proc.pid), time.perf_counter(), await truth_time(port)
        return {
            "n": n,
            "cpu_pct": 100.0 * (c1 - c0) / (w1 - w0),
            "rt_factor": (s1 - s0) / (w1 - w0),
            "core_per_sim_s": (c1 - c0) / max(s1 - s0, 1e-9),
            "startup_s": startup,
        }
    finally:
        proc.terminate()
        await proc.wait()


async def bench_lockstep(n: int, sim_s: float, rate_scale: float, gcs: bool, **cfg_kw) -> dict:
    """CPU per simulated second with every tick's full work (autojump clock): load-independent."""
    base = free_base(n + 1)
    cfg = BridgeConfig(
        vehicles=n,
        base_port=base,
        gcs_port=(base + n) if gcs else 0,
        api_bind_base=0,
        gcs_bind_base=0,
        rate_scale=rate_scale,
        **cfg_kw,
    )
    bridge = SimBridge(cfg, clock=AutojumpClock())
    async with bridge:
        while bridge.clock_now() < 0.5:
            await asyncio.sleep(0)
        c0, s0, m0 = time.process_time(), bridge.clock_now(), sum(l.tx.sent for l in bridge.links)
        while bridge.clock_now() < 0.5 + sim_s:
            await asyncio.sleep(0)
        c1, s1, m1 = time.process_time(), bridge.clock_now(), sum(l.tx.sent for l in bridge.links)
    return {
        "n": n,
        "core_per_sim_s": (c1 - c0) / (s1 - s0),
        "msgs_per_sim_s": (m1 - m0) / (s1 - s0),
    }


async def bench_latency(n: int, samples: int, rate_scale: float = 1.0) -> dict:
    """PING round trip through the bridge (client -> vehicle 0 -> client), wall ms, with N vehicles running."""
    base = free_base(n)
    cfg = BridgeConfig(
        vehicles=n, base_port=base, gcs_port=0, api_bind_base=0, rate_scale=rate_scale
    )
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", base))
    sock.setblocking(False)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    mav = M.MAVLink(None, 255, 190)
    mav.robust_parsing = True
    rtts = []
    try:
        async with SimBridge(cfg) as bridge:
            addr = ("127.0.0.1", bridge.api_port(0))
            # quiet the API link of vehicle 0 so only the PING reply comes back
            for msgid in range(400):
                if msgid in bridge.api_links[0].interval_s:
                    bridge.api_links[0].set_interval(msgid, -1)
            await asyncio.sleep(0.3)
            for k in range(samples):
                t0 = time.perf_counter()
                sock.sendto(M.MAVLink_ping_message(k, k, 0, 0).pack(mav), addr)
                async with asyncio.timeout(5):
                    while True:
                        data = await loop.sock_recv(sock, 65535)
                        if any(
                            m.get_type() == "PING" and m.seq == k
                            for m in (mav.parse_buffer(data) or [])
                        ):
                            break
                rtts.append((time.perf_counter() - t0) * 1000.0)
                await asyncio.sleep(0.005)
    finally:
        sock.close()
    rtts.sort()
    return {
        "n": n,
        "median_ms": statistics.median(rtts),
        "p99_ms": rtts[int(0.99 * (len(rtts) - 1))],
    }


async def bench_startup(n: int) -> dict:
    base = free_base(n)
    t0 = time.perf_counter()
    bridge = SimBridge(
        BridgeConfig(
            vehicles=n, base_port=base, gcs_port=base + n + 10, api_bind_base=0, gcs_bind_base=0
        )
    )
    t1 = time.perf_counter()
    await bridge.start()
    t2 = time.perf_counter()
    await bridge.close()
    return {"n": n, "construct_s": t1 - t0, "sockets_and_start_s": t2 - t1, "total_s": t2 - t0}


def bench_codec(count: int = 20000) -> dict:
    fast, slow = LinkCodec(1, 1), LinkCodec(1, 1)
    vals = [1234, 473977420, 85455940, 490000, 2000, -12, 300, 0, 9000]
    cls = M.MAVLink_global_position_int_message
    t0 = time.perf_counter()
    for _ in range(count):
        fast.pack_fast(cls, vals)
    t1 = time.perf_counter()
    for _ in range(count):
        slow.pack(cls(*vals))
    t2 = time.perf_counter()
    return {"fast_us": (t1 - t0) / count * 1e6, "pymavlink_us": (t2 - t1) / count * 1e6}


REALISM_OFF = {"estimator_error": False, "vertical_dynamics": False, "px4_timing": False}


async def compare_realism(sizes: list[int], sim_s: float, rounds: int) -> None:
    """Cost of the PX4 realism models: lockstep CPU with the defaults vs all of them off,
    interleaved in this run (a ratio, so that other load on the machine cancels)."""
    for n in sizes:
        on, off = [], []
        for _ in range(rounds):
            off.append((await bench_lockstep(n, sim_s, 1.0, False, **REALISM_OFF))["core_per_sim_s"])
            on.append((await bench_lockstep(n, sim_s, 1.0, False))["core_per_sim_s"])
        a, b = statistics.median(on), statistics.median(off)
        print(f"N={n:4d}  core-s per sim-s: defaults {a:.3f}  realism off {b:.3f}  ratio {a / b:.3f}"
              f"  (per vehicle {1000 * a / n:.2f} vs {1000 * b / n:.2f} ms/sim-s)", flush=True)


async def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="shorter windows, fewer sizes")
    ap.add_argument("--max-vehicles", type=int, default=200)
    ap.add_argument("--compare-realism", action="store_true",
                    help="only: lockstep cost with the PX4 realism models on vs off (ratio)")
    a = ap.parse_args()
    if a.compare_realism:
        sizes = [n for n in (1, 50, 200) if n <= a.max_vehicles]
        print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        await compare_realism(sizes, 3.0, 5)
        return
    secs = 3.0 if a.quick else 5.0
    sizes = [n for n in ([1, 50, 200] if a.quick else [1, 10, 50, 100, 200]) if n <= a.max_vehicles]
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    c = bench_codec()
    print(
        f"\ncodec: fast pack {c['fast_us']:.2f} us/msg, pymavlink pack {c['pymavlink_us']:.2f} us/msg "
        f"(x{c['pymavlink_us'] / c['fast_us']:.1f} faster)"
    )

    s = await bench_startup(100)
    print(
        f"\nstart-up N=100 (API + GCS links, 200 sockets): construct {s['construct_s'] * 1000:.0f} ms, "
        f"bind+start {s['sockets_and_start_s'] * 1000:.0f} ms, total {s['total_s'] * 1000:.0f} ms"
    )

    print(
        "\ncapacity, lockstep (autojump clock: every tick fully worked; CPU per simulated second)"
    )
    print(
        f"{'N':>5} {'streams':>30} {'core-s/sim-s':>13} {'msgs/sim-s':>11} {'us/msg':>7} {'x N=1':>6} "
        f"{'N at real time on 1 core':>25}"
    )
    for title, scale, gcs in (
        ("ONBOARD rates, API only", 1.0, False),
        ("rate-scale 0.2, API only", 0.2, False),
        ("ONBOARD + GCS NORMAL", 1.0, True),
    ):
        one = None
        for n in sizes:
            r = await bench_lockstep(n, 2.0 if a.quick else 4.0, scale, gcs)
            one = one or r["core_per_sim_s"]
            per_msg = 1e6 * r["core_per_sim_s"] / max(r["msgs_per_sim_s"], 1)
            fit = n / r["core_per_sim_s"]
            print(
                f"{n:>5} {title:>30} {r['core_per_sim_s']:>13.3f} {r['msgs_per_sim_s']:>11.0f} {per_msg:>7.1f} "
                f"{r['core_per_sim_s'] / one:>6.1f} {fit:>25.0f}"
            )

    configs = [
        ("PX4 ONBOARD rates, API link only", ["--gcs-port", "0"]),
        (
            "rate-scale 0.2 (client-like rates), API link only",
            ["--gcs-port", "0", "--rate-scale", "0.2"],
        ),
    ]
    for title, extra in configs:
        print(
            f"\nreal time, subprocess: {title} ({secs:.0f} s windows; a loaded host lowers the RT factor)"
        )
        print(
            f"{'N':>5} {'CPU % core':>11} {'real-time factor':>17} {'core-s per sim-s':>17} "
            f"{'per vehicle %':>14} {'x 1-vehicle':>12} {'proc start s':>13}"
        )
        base_cost = None
        for n in sizes:
            r = await bench_scale(n, secs, extra)
            cost = r["core_per_sim_s"]  # load-independent: CPU needed per simulated second
            base_cost = base_cost or cost
            print(
                f"{n:>5} {r['cpu_pct']:>11.1f} {r['rt_factor']:>17.2f} {cost:>17.3f} "
                f"{100.0 * cost / n:>14.3f} {cost / base_cost:>12.1f} {r['startup_s']:>13.2f}"
            )
        print("  (core-s per sim-s < 1.0 means that N runs at real time on one free core)")
    print("(real PX4 SITL: 7-20 % of a core per instance, docs/px4_conformance.md)")

    print("\nPING round trip through the bridge (wall ms; client in the same process and loop)")
    for n, scale in [(1, 1.0), (min(200, a.max_vehicles), 0.2), (min(200, a.max_vehicles), 1.0)]:
        r = await bench_latency(n, 100 if a.quick else 300, scale)
        print(
            f"  N={n:>3}, rate-scale {scale}: median {r['median_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms"
        )
    print(f"\nload average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    asyncio.run(main())
