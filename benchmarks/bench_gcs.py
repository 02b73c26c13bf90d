"""The ground station under load: monitor CPU, publish -> browser latency, command latency.

    python benchmarks/bench_gcs.py [--agents 50,100] [--rate 20] [--seconds 15] [--commands 20]
                                   [--cli 8] [--no-browser]

Black box, on the product: a real ``flockctl gcs serve`` process (the swarm's Zenoh router,
recording to MCAP, the live page served), a fake swarm in a second process (one Zenoh session,
client of that router, publishing N agents' AgentStates at ``--rate`` with ``t_s`` = its
``time.time()`` at publish, and answering HOLD/RESUME with the lifecycle state at once), and a
real headless Chromium showing the page (Debian's chromium + chromedriver, via Selenium).

- Monitor CPU: the ``gcs serve`` process's user + system time over ``--seconds`` (from
  /proc/<pid>/stat), as % of one core, with the page connected; the fake swarm's own CPU and an
  idle ``gcs serve`` (no agents) in the same run as baselines (the machine is shared: compare
  ratios, not absolute figures).
- Publish -> browser: each agent state's ``t_s`` against the page's ``Date.now()`` when the
  WebSocket message carrying it is applied (one clock: same machine), p50 / p99.
- Command latency, POST -> acknowledged: ``POST /api/command`` (HOLD, then RESUME, alternately)
  until ``GET /api/command/<id>`` reports every agent acknowledged (polled every 5 ms), p50 / p99;
  and the server's own issue -> last acknowledgement.
- Today's CLI (``flockctl gcs hold --via off``: a new process and a new Zenoh session) from its
  start until the fake swarm receives the command, and until the command returns (it resends
  for 0.6 s and lingers 0.5 s), p50 / p99, with the same swarm.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FAKE = textwrap.dedent("""
    import sys, time, math, json, threading
    import zenoh
    from flockctl.agent import load_agent_config
    from flockctl.transport import AgentState, Codec, Command, CommandKind, Lifecycle
    port, n, rate = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
    cfg = load_agent_config(None)
    codec = Codec(cfg.swarm.name, cfg.swarm.datum.tag, 3)
    zc = zenoh.Config()
    zc.insert_json5("mode", '"client"')
    zc.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    zc.insert_json5("scouting/multicast/enabled", "false")
    s = zenoh.open(zc)
    life = [Lifecycle.FLOCKING] * n
    seq = [0] * n
    lock = threading.Lock()
    root = f"flock/{cfg.swarm.name}"
    pubs = [s.declare_publisher(f"{root}/state/{i}") for i in range(n)]
    tokens = [s.liveliness().declare_token(f"{root}/alive/{i}") for i in range(n)]
    def publish(i):
        seq[i] += 1
        a = 2 * math.pi * i / n
        r = 2.0 * math.sqrt(n)
        st = AgentState(agent_id=i, seq=seq[i], t_s=time.time(),
                        pos_enu_m=(r * math.cos(a), r * math.sin(a), 10.0), lifecycle=life[i])
        pubs[i].put(codec.encode(st))
    def on_cmd(sample):
        t = time.time()
        try:
            c = codec.decode(sample.payload.to_bytes())
        except Exception:
            return
        new = {CommandKind.HOLD: Lifecycle.HOLD, CommandKind.RESUME: Lifecycle.FLOCKING}.get(c.kind)
        print(json.dumps({"cmd": c.command_id, "kind": c.kind.name, "t": t}), flush=True)
        if new is None:
            return
        with lock:
            for i in range(n):
                if c.target is None or c.target == i:
                    life[i] = new
                    publish(i)
    sub = s.declare_subscriber(f"{root}/cmd", on_cmd)
    print("ready", flush=True)
    period = 1.0 / rate
    nxt = time.monotonic()
    while True:
        with lock:
            for i in range(n):
                publish(i)
        nxt += period
        time.sleep(max(0.0, nxt - time.monotonic()))
""")


def free_tcp() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def pct(xs, q):
    xs = sorted(xs)
    if not xs:
        return float("nan")
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


def http(url, body=None):
    req = urllib.request.Request(url, data=None if body is None else json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json"},
                                 method="GET" if body is None else "POST")
    with urllib.request.urlopen(req, timeout=5) as r:
        return json.loads(r.read())


class Serve:
    def __init__(self, tmp: Path):
        self.zport, self.wport = free_tcp(), free_tcp()
        self.url = f"http://127.0.0.1:{self.wport}/"
        self.p = subprocess.Popen(
            [sys.executable, "-m", "flockctl", "gcs", "serve", "--bind", f"127.0.0.1:{self.wport}",
             "--router", f"tcp/127.0.0.1:{self.zport}", "--no-multicast", "--mavlink-port", "0",
             "--record", str(tmp / f"bench-{self.wport}.mcap")],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        line = self.p.stdout.readline()
        assert "monitor at" in line, line

    def stop(self):
        self.p.send_signal(signal.SIGTERM)
        self.p.wait(timeout=20)


def start_fake(zport: int, n: int, rate: float) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", FAKE, str(zport), str(n), str(rate)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    assert p.stdout.readline().strip() == "ready"
    return p


def browser():
    try:
        sys.path.insert(0, str(ROOT / "tests"))
        from gcs.browser import browser_or_skip  # noqa: PLC0415
        return browser_or_skip()
    except BaseException as exc:  # pytest.skip raises a BaseException
        print(f"  (no browser: {exc})")
        return None


def measure_load(n: int, rate: float, seconds: float, use_browser: bool, tmp: Path) -> dict:
    srv = Serve(tmp)
    fake = start_fake(srv.zport, n, rate) if n else None
    drv = browser() if use_browser else None
    try:
        if drv is not None:
            drv.get(srv.url)
        time.sleep(3.0)  # warm-up: every agent heard, the page connected
        st = http(srv.url + "api/state")
        assert len(st["agents"]) == n, (len(st["agents"]), n)
        if drv is not None:
            drv.execute_script("window.__flock.latencies.length = 0; window.__flock.updates = 0")
        c0, f0, t0 = cpu_s(srv.p.pid), cpu_s(fake.pid) if fake else 0.0, time.monotonic()
        time.sleep(seconds)
        c1, f1, t1 = cpu_s(srv.p.pid), cpu_s(fake.pid) if fake else 0.0, time.monotonic()
        out = {"agents": n, "rate_hz": rate, "cpu_pct": 100 * (c1 - c0) / (t1 - t0),
               "fake_cpu_pct": 100 * (f1 - f0) / (t1 - t0)}
        if drv is not None:
            lat = drv.execute_script("return window.__flock.latencies.slice()")
            ups = drv.execute_script("return window.__flock.updates")
            out.update(page_updates_per_s=ups / (t1 - t0), latency_samples=len(lat),
                       latency_p50_ms=1000 * pct(lat, 50), latency_p99_ms=1000 * pct(lat, 99))
        return out
    finally:
        if drv is not None:
            from gcs.browser import close
            close(drv)
        if fake is not None:
            fake.kill()
        srv.stop()


def measure_commands(n: int, trials: int, cli_trials: int, tmp: Path) -> dict:
    srv = Serve(tmp)
    fake = start_fake(srv.zport, n, 20.0)
    import queue
    import threading

    heard: queue.Queue = queue.Queue()

    def reader():
        for line in fake.stdout:
            try:
                heard.put(json.loads(line))
            except ValueError:
                pass

    threading.Thread(target=reader, daemon=True).start()
    try:
        time.sleep(2.0)
        api, server_side = [], []
        for k in range(trials):
            kind = "hold" if k % 2 == 0 else "resume"
            t0 = time.perf_counter()
            cid = http(srv.url + "api/command", {"kind": kind})["id"]
            while True:
                rec = http(srv.url + f"api/command/{cid}")
                if all(a["state"] == "acked" for a in rec["acks"].values()) and rec["acks"]:
                    break
                if time.perf_counter() - t0 > 5:
                    raise RuntimeError(f"command {cid} not acknowledged: {rec}")
                time.sleep(0.005)
            api.append(time.perf_counter() - t0)
            server_side.append(max(a["latency_s"] for a in rec["acks"].values()))
            time.sleep(0.6)  # the resends are done
        while not heard.empty():
            heard.get()
        cli, cli_total = [], []
        for k in range(cli_trials):
            t0 = time.time()
            subprocess.run([sys.executable, "-m", "flockctl", "gcs", "hold" if k % 2 == 0 else "resume",
                            "--via", "off", "--zenoh-mode", "client", "--no-multicast",
                            "--zenoh-connect", f"tcp/127.0.0.1:{srv.zport}"],
                           check=True, capture_output=True, cwd=ROOT)
            cli_total.append(time.time() - t0)
            first = None
            while True:
                try:
                    ev = heard.get(timeout=0.5)
                except queue.Empty:
                    break
                if ev["t"] >= t0 and first is None:
                    first = ev["t"] - t0
            if first is not None:
                cli.append(first)
        return {"agents": n, "api_p50_ms": 1000 * pct(api, 50), "api_p99_ms": 1000 * pct(api, 99),
                "server_ack_p50_ms": 1000 * pct(server_side, 50),
                "server_ack_p99_ms": 1000 * pct(server_side, 99),
                "cli_p50_ms": 1000 * pct(cli, 50), "cli_p99_ms": 1000 * pct(cli, 99),
                "cli_total_p50_ms": 1000 * pct(cli_total, 50), "cli_total_p99_ms": 1000 * pct(cli_total, 99),
                "trials": trials, "cli_trials": len(cli)}
    finally:
        fake.kill()
        srv.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", default="50,100")
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--commands", type=int, default=20)
    ap.add_argument("--cli", type=int, default=8)
    ap.add_argument("--no-browser", action="store_true")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-gcs-") as d:
        tmp = Path(d)
        print(f"bench_gcs: ({os.cpu_count()} cores, shared machine)")
        base = measure_load(0, a.rate, a.seconds, not a.no_browser, tmp)
        print(f"  idle gcs serve (no agents, page open): {base['cpu_pct']:.1f} % of a core")
        for n in [int(x) for x in a.agents.split(",")]:
            r = measure_load(n, a.rate, a.seconds, not a.no_browser, tmp)
            line = (f"  {n:4d} agents at {a.rate:g} Hz: gcs serve {r['cpu_pct']:.1f} % of a core "
                    f"(fake swarm {r['fake_cpu_pct']:.1f} %)")
            if "latency_p50_ms" in r:
                line += (f"; page {r['page_updates_per_s']:.1f} updates/s, publish -> browser p50 "
                         f"{r['latency_p50_ms']:.0f} ms, p99 {r['latency_p99_ms']:.0f} ms "
                         f"({r['latency_samples']} samples)")
            print(line, flush=True)
        c = measure_commands(6, a.commands, a.cli, tmp)
        print(f"  command, 6 agents: POST /api/command -> all acknowledged p50 {c['api_p50_ms']:.0f} ms, "
              f"p99 {c['api_p99_ms']:.0f} ms (server: issue -> last ack p50 {c['server_ack_p50_ms']:.0f} ms, "
              f"p99 {c['server_ack_p99_ms']:.0f} ms; {c['trials']} trials)")
        print(f"  today's CLI (flockctl gcs hold --via off): start -> agents receive p50 "
              f"{c['cli_p50_ms']:.0f} ms, p99 {c['cli_p99_ms']:.0f} ms; the command's whole run (until the "
              f"prompt returns) p50 {c['cli_total_p50_ms']:.0f} ms, p99 {c['cli_total_p99_ms']:.0f} ms "
              f"({c['cli_trials']} trials)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
