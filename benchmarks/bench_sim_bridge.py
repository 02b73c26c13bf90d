"""sim_bridge benchmarks: vehicles vs CPU, real-time factor, message latency, start-up, codec.

Run:  python benchmarks/bench_sim_bridge.py [--quick] [--max-vehicles 200] [--compare-realism]
      python benchmarks/bench_sim_bridge.py --swarm-load [--vehicles 50] [--baseline REV]
          [--rounds 2] [--window 20] [--profile FILE]

``--swarm-load`` is the SITL swarm's load without the agents: ``python -m sim_bridge`` with N
vehicles (API links only, ground truth at 10 Hz, as ``flockctl swarm`` runs it) and N MAVLink
clients in this process that do what an agent's pymavlink link does: a GCS HEARTBEAT at 1 Hz,
SET_MESSAGE_INTERVAL for ``DEFAULT_MESSAGE_RATES_HZ``, OFFBOARD and ARM, then velocity
SET_POSITION_TARGET_LOCAL_NED at 20 Hz each (the clients' phases spread over the period).
It prints the bridge's CPU % of one core over the window (user and system, /proc), its
real-time factor and what the clients received per message id. With ``--baseline REV`` the
bridge of that commit (``git archive`` into a temporary directory) runs alternately with this
tree's, ``--rounds`` times each, and the ratio of the medians is printed: only ratios within
one run mean anything on a shared machine.

Every figure is measured in this run; ratios are against the 1-vehicle bridge and against
pymavlink's own encoder measured here. The per-instance cost of a real PX4 SITL (7-20 % of a
core, docs/px4_conformance.md) is quoted for context, not re-measured. The machine may be shared:
the load average is printed with the results.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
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


# ---------------------------------------------------------------------------- --swarm-load
SWARM_HZ = 20.0  # the agents' control (setpoint) rate
CLIENT_IDS = (250, 191)  # the agents' MAVLink source ids (LinkOptions)


class _LoadClient(asyncio.DatagramProtocol):
    """One agent's MAVLink traffic to its vehicle (pymavlink_link's, without the agent)."""

    def __init__(self, sysid: int) -> None:
        from flockctl.autopilot.pymavlink_link import pack_setpoint_frame

        self.sysid = sysid  # the vehicle's
        self.mav = M.MAVLink(None, *CLIENT_IDS)
        self.pack_setpoint = pack_setpoint_frame
        self.transport: asyncio.DatagramTransport | None = None
        self.peer: tuple[str, int] | None = None
        self.rx_datagrams = 0
        self.rx_bytes = 0
        self.rx_by_msgid: dict[int, int] = {}
        self.count = False

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.peer = addr
        if not self.count:
            return
        self.rx_datagrams += 1
        self.rx_bytes += len(data)
        k, n, by_id = 0, len(data), self.rx_by_msgid
        while k + 12 <= n and data[k] == 0xFD:  # walk the MAVLink 2 frames (no decoding)
            mid = data[k + 7] | data[k + 8] << 8 | data[k + 9] << 16
            by_id[mid] = by_id.get(mid, 0) + 1
            k += 12 + data[k + 1] + (13 if data[k + 2] & 1 else 0)

    def send(self, buf: bytes) -> None:
        if self.transport is not None and self.peer is not None:
            self.transport.sendto(buf, self.peer)

    def send_msg(self, msg: object) -> None:
        self.send(msg.pack(self.mav))  # type: ignore[attr-defined]
        self.mav.seq = (self.mav.seq + 1) % 256

    def command(self, cmd: int, *p: float) -> None:
        p7 = list(p) + [0.0] * (7 - len(p))
        self.send_msg(M.MAVLink_command_long_message(self.sysid, 1, cmd, 0, *p7))

    def heartbeat(self) -> None:
        self.send_msg(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))  # GCS, INVALID autopilot

    def set_intervals(self) -> None:
        """pymavlink_link._setup_streams: one SET_MESSAGE_INTERVAL per configured stream."""
        from flockctl.autopilot.port import DEFAULT_MESSAGE_RATES_HZ

        for name, hz in DEFAULT_MESSAGE_RATES_HZ.items():
            msgid = getattr(M, f"MAVLINK_MSG_ID_{name}", None)
            if msgid is not None:
                self.command(511, msgid, -1.0 if hz == 0 else 1e6 / hz)

    def setpoint(self, t_s: float, phase: float) -> None:
        climb = -1.0 if t_s < 6.0 else 0.0  # up to ~4 m, then a slow circle
        w = 2 * math.pi / 20.0
        buf = self.pack_setpoint(self.mav, int(t_s * 1000) & 0xFFFFFFFF, self.sysid, 1, 0x0DC7,
                                 math.cos(w * t_s + phase), math.sin(w * t_s + phase), climb, 0.0)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.send(buf)


async def _drive_clients(clients: list[_LoadClient], stop: asyncio.Event) -> None:
    """The agents' schedule: intervals + heartbeat, setpoints at 20 Hz (phases spread over the
    period), OFFBOARD at 1 s, ARM at 1.5 s; HEARTBEAT at 1 Hz throughout."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    n = len(clients)
    period = 1.0 / SWARM_HZ
    for c in clients:
        c.heartbeat()
        c.set_intervals()
    k, next_hb, modes_sent, armed_sent = 0, t0 + 1.0, False, False
    while not stop.is_set():
        due = t0 + (k // n) * period + (k % n) * period / n
        delay = due - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        now = loop.time()
        t = now - t0
        c = clients[k % n]
        c.setpoint(t, 2 * math.pi * (k % n) / n)
        k += 1
        if k % n == 0:
            if now >= next_hb:
                next_hb += 1.0
                for c in clients:
                    c.heartbeat()
            if t >= 1.0 and not modes_sent:
                modes_sent = True
                for c in clients:
                    c.command(176, 1, 6, 0)  # DO_SET_MODE: custom, OFFBOARD
            if t >= 1.5 and not armed_sent:
                armed_sent = True
                for c in clients:
                    c.command(400, 1)


def _cpu_ticks(pid: int) -> tuple[int, int]:
    """(utime, stime) of the process, clock ticks (all its threads)."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(f[11]), int(f[12])


async def _truth_request(port: int, req: dict) -> dict:
    loop = asyncio.get_running_loop()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    try:
        await loop.sock_sendto(s, json.dumps(req).encode(), ("127.0.0.1", port))
        async with asyncio.timeout(10):
            return json.loads(await loop.sock_recv(s, 1 << 20))
    finally:
        s.close()


async def swarm_load_run(tree: Path, n: int, warmup_s: float, window_s: float,
                         profile: Path | None = None) -> dict:
    """One bridge (the sources in ``tree``) under the load of ``n`` agents; see the docstring."""
    loop = asyncio.get_running_loop()
    base = free_base(n)
    clients = [_LoadClient(i + 1) for i in range(n)]
    for i, c in enumerate(clients):
        await loop.create_datagram_endpoint(lambda c=c: c, local_addr=("127.0.0.1", base + i))
    truth_rx = [0]

    class _Truth(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
            truth_rx[0] += 1

    truth_t, _ = await loop.create_datagram_endpoint(_Truth, local_addr=("127.0.0.1", 0))
    args = ["--vehicles", str(n), "--base-port", str(base), "--api-bind-base", "0",
            "--gcs-port", "0", "--truth-port", str(truth_t.get_extra_info("sockname")[1]),
            "--truth-rate", "10", "--seed", "1", "--log-level", "WARNING"]
    prof = ["-m", "cProfile", "-o", str(profile)] if profile else []
    env = dict(os.environ, PYTHONPATH=str(tree))
    proc = await asyncio.create_subprocess_exec(
        sys.executable, *prof, "-m", "sim_bridge", *args, cwd=str(tree), env=env,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    stop = asyncio.Event()
    driver = None
    try:
        async with asyncio.timeout(60):
            line = (await proc.stdout.readline()).decode()
        if not line.startswith("sim-bridge ready "):
            err = (await proc.stderr.read()).decode()[-500:]
            raise RuntimeError(f"bridge failed: {line} {err}")
        ready = json.loads(line[len("sim-bridge ready "):])
        for c, port in zip(clients, ready["api_local"]):
            c.peer = ("127.0.0.1", port)
        control = ready["truth"]["control"]
        driver = asyncio.create_task(_drive_clients(clients, stop))
        await asyncio.sleep(warmup_s)
        for c in clients:
            c.count = True
        tr0 = truth_rx[0]
        (u0, k0), w0 = _cpu_ticks(proc.pid), time.perf_counter()
        s0 = (await _truth_request(control, {"cmd": "truth"}))["t_s"]
        await asyncio.sleep(window_s)
        (u1, k1), w1 = _cpu_ticks(proc.pid), time.perf_counter()
        truth = await _truth_request(control, {"cmd": "truth"})
        for c in clients:
            c.count = False
        wall = w1 - w0
        by_id: dict[int, int] = {}
        for c in clients:
            for mid, k in c.rx_by_msgid.items():
                by_id[mid] = by_id.get(mid, 0) + k
        return {
            "cpu_pct": 100.0 * (u1 - u0 + k1 - k0) / TICKS / wall,
            "user_pct": 100.0 * (u1 - u0) / TICKS / wall,
            "sys_pct": 100.0 * (k1 - k0) / TICKS / wall,
            "rt_factor": (truth["t_s"] - s0) / wall,
            "offboard_armed": sum(
                1 for v in truth["truth"] if v["armed"] and v["mode"] == "OFFBOARD"
            ),
            "rx_datagrams_s": sum(c.rx_datagrams for c in clients) / wall,
            "rx_msgs_s": sum(by_id.values()) / wall,
            "rx_by_msgid_s": {mid: k / wall for mid, k in sorted(by_id.items())},
            "truth_datagrams_s": (truth_rx[0] - tr0) / wall,
            "load_avg": os.getloadavg()[0],
        }
    finally:
        stop.set()
        if driver is not None:
            await driver
        if proc.returncode is None:
            proc.send_signal(signal.SIGINT if profile else signal.SIGTERM)
            try:
                async with asyncio.timeout(30):
                    await proc.wait()
            except TimeoutError:
                proc.kill()
                await proc.wait()
        for c in clients:
            if c.transport is not None:
                c.transport.close()
        truth_t.close()


def _archive(rev: str, root: Path) -> Path:
    """``git archive rev`` of this repository into ``root`` (the baseline tree)."""
    repo = Path(__file__).resolve().parents[1]
    commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", rev], check=True,
                            capture_output=True, text=True).stdout.strip()
    dest = root / f"base_{commit}"
    dest.mkdir()
    tar = subprocess.run(["git", "-C", str(repo), "archive", commit], check=True,
                         capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=tar, check=True)
    return dest


async def swarm_load(a: argparse.Namespace) -> None:
    """``--swarm-load``: the bridge's CPU under N agents' traffic, current tree vs a baseline."""
    here = Path(__file__).resolve().parents[1]
    print(f"sim_bridge under the load of {a.vehicles} agents (20 Hz setpoints, the agents' "
          f"stream rates), {a.window:g} s windows after {a.warmup:g} s")
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if a.profile:
        r = await swarm_load_run(here, a.vehicles, a.warmup, a.window, Path(a.profile))
        print(f"profiled run: CPU {r['cpu_pct']:.1f} % (under cProfile), profile in {a.profile}")
        return
    with tempfile.TemporaryDirectory(prefix="bench_sim_bridge_") as tmp:
        trees = [("current", here)]
        if a.baseline:
            trees.insert(0, ("base " + a.baseline, _archive(a.baseline, Path(tmp))))
        cpu: dict[str, list[float]] = {name: [] for name, _ in trees}
        print(f"{'tree':>16} {'round':>5} {'bridge CPU %':>12} {'user %':>7} {'sys %':>6} "
              f"{'RTF':>6} {'offboard':>8} {'rx dgram/s':>10} "
              f"{'rx msg/s':>9} {'truth/s':>7} {'load':>5}")
        for rnd in range(1, a.rounds + 1):
            # ABBA: every other round starts with the other tree, so that a drift of the
            # machine's speed during the run does not favour the tree that runs second
            for name, tree in trees if rnd % 2 else trees[::-1]:
                r = await swarm_load_run(tree, a.vehicles, a.warmup, a.window)
                cpu[name].append(r["cpu_pct"])
                print(f"{name:>16} {rnd:>5} {r['cpu_pct']:>12.1f} {r['user_pct']:>7.1f} "
                      f"{r['sys_pct']:>6.1f} {r['rt_factor']:>6.3f} "
                      f"{r['offboard_armed']:>5}/{a.vehicles:<2} {r['rx_datagrams_s']:>10.0f} "
                      f"{r['rx_msgs_s']:>9.0f} {r['truth_datagrams_s']:>7.1f} "
                      f"{r['load_avg']:>5.1f}",
                      flush=True)
                if a.verbose:
                    by_id = {k: round(v, 1) for k, v in r["rx_by_msgid_s"].items()}
                    print("    msg/s by id:", by_id)
        if a.baseline:
            b, c = statistics.median(cpu[trees[0][0]]), statistics.median(cpu["current"])
            print(f"\nmedians: base {b:.1f} %, current {c:.1f} %: "
                  f"ratio current / base = {c / b:.2f}")
            ratios = [x / y for x, y in zip(cpu["current"], cpu[trees[0][0]])]
            print("per round (current / base, same round):", ", ".join(f"{x:.2f}" for x in ratios))
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


async def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="shorter windows, fewer sizes")
    ap.add_argument("--max-vehicles", type=int, default=200)
    ap.add_argument("--compare-realism", action="store_true",
                    help="only: lockstep cost with the PX4 realism models on vs off (ratio)")
    ap.add_argument("--swarm-load", action="store_true",
                    help="only: the bridge's CPU under N agents' MAVLink traffic (docstring)")
    ap.add_argument("--vehicles", type=int, default=50, help="--swarm-load: vehicles and clients")
    ap.add_argument("--baseline",
                    help="--swarm-load: also run the bridge of this commit, alternately")
    ap.add_argument("--rounds", type=int, default=2, help="--swarm-load: runs of each tree")
    ap.add_argument("--window", type=float, default=20.0, help="--swarm-load: measured seconds")
    ap.add_argument("--warmup", type=float, default=8.0, help="--swarm-load: seconds before it")
    ap.add_argument("--profile", help="--swarm-load: one run of this tree under cProfile, to FILE")
    ap.add_argument("--verbose", action="store_true", help="--swarm-load: messages/s by id")
    a = ap.parse_args()
    if a.swarm_load:
        await swarm_load(a)
        return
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
