"""A hostile flood against real agents: 10^4 fake agent ids at 10^4 messages/s; tick deadline.

    python benchmarks/bench_flood.py [--vehicles 3] [--rate 10000]
        [--ids 10000] [--flood-s 20] [--secure] [--out out/bench_flood]
        [--forge none|mac|command] [--payload-bytes N] [--after-s 3]

    # issue 27's attacks on a secure swarm of 6 (docs/security.md, "Floods"):
    python benchmarks/bench_flood.py --vehicles 6 --secure --forge mac --rate 7000 --flood-s 10 --after-s 12
    python benchmarks/bench_flood.py --vehicles 6 --secure --payload-bytes 1000000 --rate 100 --flood-s 10 --after-s 12
    python benchmarks/bench_flood.py --vehicles 6 --secure --forge command --rate 970 --flood-s 6

A SITL swarm (``flockctl.swarm.Swarm``: sim_bridge + real agent processes + the router) takes
off and flocks; after a quiet baseline a separate flooder process, a plain Zenoh client of the
router, publishes valid states of ``--ids`` fake agents (positions inside the flock's area,
current time stamps) at ``--rate`` messages/s. From the agents' flight records: the control
tick interval (p50 / p99 / max; the deadline is one period, 50 ms at 20 Hz), ticks late by more
than a period, neighbours known (must stay the real ones), and whether any agent lost its
autopilot link or left the flock; each agent's loop rate and resident memory before the flood,
at its end and ``--after-s`` later; with ``--forge command``, when each agent received the
operator's command sent halfway. Baseline and flood phases are measured in the same run (the
machine is shared: compare the two, not absolute figures).
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

FLOODER = r"""
import os, sys, time, zenoh
from flockctl.transport import AgentState, Codec, Lifecycle
from flockctl.frames import Datum
endpoint, swarm, lat, lon, alt, rate, ids, seconds, forge, size = sys.argv[1:11]
rate, ids, seconds, size = float(rate), int(ids), float(seconds), int(size)
codec = Codec(swarm, Datum(float(lat), float(lon), float(alt)).tag, 3)
seal = lambda b: b
if forge == "mac":  # sealed as a swarm member would, with a key that is not the swarm's
    import os
    from flockctl.security.auth import Authenticator
    seal = Authenticator(swarm_key=os.urandom(32), required=False).seal
junk = os.urandom(size) if size else None
if forge == "command":  # signed-looking commands: a key pair of its own, half with a swarm key of its own
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from flockctl.security.auth import Authenticator
    from flockctl.transport import Command, CommandKind
    keys = [Authenticator(swarm_key=os.urandom(32) if k else None, gcs_private=Ed25519PrivateKey.generate(),
                          required=False) for k in (0, 1)]
cfg = zenoh.Config()
cfg.insert_json5("mode", '"client"')
cfg.insert_json5("connect/endpoints", f'["{endpoint}"]')
cfg.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(cfg)
pubs = {}
sent, seq, t0 = 0, 0, time.monotonic()
batch = max(1, int(rate / 200))
while time.monotonic() - t0 < seconds:
    for _ in range(batch):
        i = 1000 + sent % ids
        seq += 1
        st = AgentState(agent_id=i, seq=seq, t_s=time.time(), lifecycle=Lifecycle.FLOCKING,
                        pos_enu_m=((i % 100) * 0.3 - 15.0, (i // 100 % 100) * 0.3 - 15.0, 10.0))
        if forge == "command":
            s.put(f"flock/{swarm}/cmd", keys[sent % 2].seal(codec.encode(
                Command(kind=CommandKind.KILL, command_id=(1 << 31) + sent))))
        else:
            s.put(f"flock/{swarm}/state/{i}", junk if junk is not None else seal(codec.encode(st)))
        sent += 1
    lag = sent / rate - (time.monotonic() - t0)
    if lag > 0:
        time.sleep(lag)
print(sent, time.monotonic() - t0, flush=True)
s.close()
"""


def cpu_s(pids) -> float:
    """User + system CPU seconds of these processes so far (Linux /proc)."""
    import os

    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(f[11]) + int(f[12])) / tick
        except (OSError, IndexError, ValueError):
            pass
    return total


def rss_mb(pids) -> list[float]:
    """Resident memory of each process, MB (Linux /proc; nan if it has gone)."""
    out = []
    for pid in pids:
        try:
            line = next(x for x in Path(f"/proc/{pid}/status").read_text().splitlines()
                        if x.startswith("VmRSS:"))
            out.append(int(line.split()[1]) / 1024.0)
        except (OSError, StopIteration, ValueError):
            out.append(float("nan"))
    return out


def read_record(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    cols = {k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows])
            for k in ("wall_s", "n_known")}
    cols["state"] = np.array([r["state"] for r in rows])
    return cols


def phase_stats(recs, lo: float, hi: float, period: float) -> dict:
    dts, known, states = [], [], set()
    for r in recs:
        m = (r["wall_s"] >= lo) & (r["wall_s"] < hi)
        w = r["wall_s"][m]
        dts.append(np.diff(w))
        known.append(r["n_known"][m])
        states |= {str(x) for x in r["state"][m]}
    rates = [(np.sum((r["wall_s"] >= lo) & (r["wall_s"] < hi))) / (hi - lo) for r in recs]
    dt = np.concatenate(dts) if dts else np.array([])
    kn = np.concatenate(known) if known else np.array([])
    if dt.size == 0:
        return {"ticks": 0}
    return {"ticks": int(dt.size + len(recs)), "tick_p50_ms": float(np.median(dt) * 1e3),
            "loop_hz_min": float(min(rates)), "loop_hz_mean": float(np.mean(rates)),
            "tick_p99_ms": float(np.percentile(dt, 99) * 1e3), "tick_max_ms": float(dt.max() * 1e3),
            "late_ticks": int((dt > 2 * period).sum()), "late_pct": float((dt > 2 * period).mean() * 100),
            "neighbours_known_max": int(np.nanmax(kn)) if kn.size else 0, "states": sorted(states)}


async def main_async(args) -> int:
    from flockctl.swarm import Swarm, SwarmOptions

    opts = SwarmOptions(vehicles=args.vehicles, duration_s=args.flood_s, out_dir=Path(args.out),
                        plots=False, secure=args.secure, relay=False)
    async with Swarm(opts) as sw:
        print(f"zenoh: {sw.zenoh_endpoint}", flush=True)
        if not await sw.start():
            print("swarm did not start", file=sys.stderr)
            return 1
        pids = [p.pid for p in sw.procs.values()]
        c0, w0 = cpu_s(pids), time.monotonic()
        await sw.fly(args.baseline_s)
        c1, w1 = cpu_s(pids), time.monotonic()
        rss0 = rss_mb(pids)
        t_flood = time.time()
        sw_cfg = sw.cfg.swarm
        proc = subprocess.Popen(
            [sys.executable, "-c", FLOODER, sw.zenoh_endpoint, sw_cfg.name, str(sw_cfg.datum_lat_deg),
             str(sw_cfg.datum_lon_deg), str(sw_cfg.datum_alt_m), str(args.rate), str(args.ids),
             str(args.flood_s), args.forge, str(args.payload_bytes)], stdout=subprocess.PIPE, text=True)
        t_cmd = None
        if args.forge == "command":  # the operator's command in the middle of the flood
            from flockctl.transport import CommandKind

            await sw.fly(args.flood_s / 2)
            t_cmd = time.time()
            sw.command(CommandKind.MIGRATE, vel=(0.0, 0.0, 0.0))
            await sw.fly(args.flood_s / 2)
        else:
            await sw.fly(args.flood_s)
        c2, w2 = cpu_s(pids), time.monotonic()
        rss1 = rss_mb(pids)
        out, _ = await asyncio.to_thread(proc.communicate, timeout=30)
        t_end = time.time()
        sent, flood_wall = out.split()
        await sw.fly(max(3.0, args.after_s))
        rss2 = rss_mb(pids)
        counters = sw.bus.counters()
        landed = await sw.land()
    period = 1.0 / sw.cfg.agent.control_rate_hz
    wall = np.asarray(sw.truth.wall)

    def min_sep(lo: float, hi: float) -> float:  # true 3D distances of the airborne vehicles
        out = np.inf
        for k in np.flatnonzero((wall >= lo) & (wall < hi)):
            p = sw.truth.pos[k]
            d = np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(len(p), 1)]
            out = min(out, float(d.min()))
        return out

    recs = [read_record(p) for p in sorted((sw.out / "records").glob("agent_*.csv"))]
    base = phase_stats(recs, t_flood - args.baseline_s + 1.0, t_flood, period)
    flood = phase_stats(recs, t_flood + 1.0, t_end, period)
    n = max(len(pids), 1)
    base["agent_cpu_pct"] = (c1 - c0) / (w1 - w0) / n * 100.0  # of one core, per agent
    flood["agent_cpu_pct"] = (c2 - c1) / (w2 - w1) / n * 100.0
    base["min_separation_m"] = min_sep(t_flood - args.baseline_s + 1.0, t_flood)
    flood["min_separation_m"] = min_sep(t_flood + 1.0, t_end)
    lost = []
    for p in sorted((sw.out / "logs").glob("agent_*.jsonl")):
        lost += [p.stem for line in p.read_text().splitlines() if "autopilot link lost" in line]
    rej = {}
    for p in sorted((sw.out / "logs").glob("agent_*.jsonl")):
        for line in p.read_text().splitlines():
            if "REJECTED state (full)" in line:
                rej[p.stem] = rej.get(p.stem, 0) + 1
    got = {}
    if t_cmd is not None:  # when each agent's bus delivered the operator's MIGRATE
        for p in sorted((sw.out / "logs").glob("agent_*.jsonl")):
            for line in p.read_text().splitlines():
                if "command MIGRATE (id" in line and "received" in line:
                    t = json.loads(line)["t"]
                    if t >= t_cmd:
                        got.setdefault(p.stem, round(t - t_cmd, 3))
    result = {"vehicles": args.vehicles, "command_latency_s": got if t_cmd is not None else None, "secure": args.secure, "rate_msgs_s": int(sent) / float(flood_wall),
              "fake_ids": args.ids, "baseline": base, "flood": flood, "link_lost": sorted(set(lost)),
              "rss_mb": {"before": rss0, "flood_end": rss1, "after": rss2},
              "landed": landed, "gcs_rejected": dict(counters.rejected), "gcs_overflow": counters.overflow}
    (sw.out / "flood.json").write_text(json.dumps(result, indent=2) + "\n")
    print("| phase | ticks | p50 ms | p99 ms | max ms | late (> 2 periods) | neighbours known max "
          "| min separation m | agent CPU % of a core |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, s in (("baseline", base), ("flood", flood)):
        if s.get("ticks"):
            print(f"| {name} | {s['ticks']} | {s['tick_p50_ms']:.1f} | {s['tick_p99_ms']:.1f} | "
                  f"{s['tick_max_ms']:.0f} | {s['late_ticks']} ({s['late_pct']:.2f} %) | {s['neighbours_known_max']} | "
                  f"{s['min_separation_m']:.2f} | {s['agent_cpu_pct']:.0f} |")
    print(f"loop rate per agent, Hz (min / mean): baseline {base.get('loop_hz_min', 0):.1f} / "
          f"{base.get('loop_hz_mean', 0):.1f}, flood {flood.get('loop_hz_min', 0):.1f} / {flood.get('loop_hz_mean', 0):.1f}")
    print("agent RSS MB, before / end of flood / after: "
          + ", ".join(f"{a:.0f}/{b:.0f}/{c:.0f}" for a, b, c in zip(rss0, rss1, rss2)))
    if t_cmd is not None:
        print(f"operator's MIGRATE during the flood reached {len(got)} of {args.vehicles} agents, "
              f"latency s: {sorted(got.values())}")
    print(f"flood: {int(sent)} states of {args.ids} fake ids in {float(flood_wall):.1f} s "
          f"({result['rate_msgs_s']:.0f}/s); autopilot link lost: {result['link_lost'] or 'none'}; "
          f"landed: {landed}; lifecycle during the flood: {flood.get('states')}")
    # secure: no fake id gets in; open bus: at most security.max_neighbors ids (bounded, not
    # prevented: an open bus cannot tell a fake id from a real one)
    cap = args.vehicles - 1 if args.secure else sw.cfg.security.max_neighbors
    if t_cmd is not None and len(got) < args.vehicles:
        return 1
    ok = (landed and not result["link_lost"] and flood.get("neighbours_known_max", 10**6) <= cap
          and flood.get("states") == ["FLOCKING"])
    return 0 if ok else 1


def main() -> int:
    import logging

    logging.getLogger("flockctl.transport").setLevel(logging.ERROR)  # the runner's own bus
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicles", type=int, default=3)
    ap.add_argument("--rate", type=float, default=10_000.0)
    ap.add_argument("--ids", type=int, default=10_000)
    ap.add_argument("--baseline-s", type=float, default=10.0)
    ap.add_argument("--flood-s", type=float, default=20.0)
    ap.add_argument("--secure", action="store_true")
    ap.add_argument("--forge", choices=("none", "mac", "command"), default="none",
                    help="mac: states sealed with a key that is not the swarm's (forged MACs); "
                         "command: signed-looking commands of a stranger's key pair, and the "
                         "operator's MIGRATE 0,0 halfway (when each agent got it)")
    ap.add_argument("--payload-bytes", type=int, default=0,
                    help="send random payloads of this size instead of states")
    ap.add_argument("--after-s", type=float, default=3.0, help="quiet flight after the flood")
    ap.add_argument("--out", default="out/bench_flood")
    return asyncio.run(main_async(ap.parse_args()))


if __name__ == "__main__":
    raise SystemExit(main())
