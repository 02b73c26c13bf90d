"""sim_bridge against real PX4 v1.16 SIH: the 6-vehicle scenario of docs/px4_conformance.md
("Measured in flight"), same orchestration: 2x3 spawn 4 m apart about the datum, field law,
20 Hz, agents as Zenoh clients of the runner's router, START, epoch (migration 1,0 m/s),
60 s of flocking, LAND. Prints each row of the PX4 table for sim_bridge with its defaults (and,
with --baseline, with every realism option off: the "sim_bridge before" column).

Run (real time, one at a time on a shared machine):
    python benchmarks/study_px4_match.py [--baseline] [--seeds 1]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flockctl.swarm import ON_GROUND, Swarm, SwarmOptions  # noqa: E402
from flockctl.transport import CommandKind, Lifecycle, StartEpoch  # noqa: E402

PX4 = {  # docs/px4_conformance.md, "Measured in flight"
    "velocity_dispersion_m_s": 0.085, "velocity_dispersion_max_m_s": 0.18,
    "relative_speed_rms_m_s": 0.096, "altitude_min_m": 9.7, "altitude_max_m": 11.1,
    "start_to_ready_s": 12.35, "land_to_landed_s": 21.5, "climb_start_s": 4.5, "climb_rate_m_s": 1.2,
}
SPAWN = tuple((float(x), float(y)) for y in (-2.0, 2.0) for x in (-4.0, 0.0, 4.0))


async def fly(sim_args: tuple[str, ...], seed: int, out: Path, duration_s: float = 60.0) -> dict:
    opts = SwarmOptions(vehicles=6, duration_s=duration_s, out_dir=out, seed=seed, plots=False,
                        migrate_m_s=(1.0, 0.0), spawn_enu_m=SPAWN, sim_args=sim_args, relay=False)
    async with Swarm(opts) as sw:
        await sw._wait("agents", lambda: len(sw.states) >= sw.n, opts.join_timeout_s)
        t_start = time.time()
        sw.command(CommandKind.START)
        ready = (Lifecycle.READY, Lifecycle.FLOCKING)
        await sw._wait("ready", lambda: sw.lifecycle_count(*ready) >= sw.n, opts.ready_timeout_s)
        t_ready = time.time()
        sw.epoch = StartEpoch(epoch_id=1, t0_unix_s=time.time() + opts.epoch_delay_s,
                              migration_vel_enu_m_s=(1.0, 0.0, 0.0))
        sw.bus.publish_start(sw.epoch)
        await asyncio.sleep(opts.epoch_delay_s)
        await sw.fly(duration_s)
        t_land = time.time()
        for _ in range(3):
            sw.command(CommandKind.LAND)
            await asyncio.sleep(0.3)

        def all_down() -> bool:
            t = sw.truth.latest()
            return t is not None and bool(np.all(~t["armed"] & (t["landed"] == ON_GROUND)))

        await sw._wait("landing", all_down, opts.land_timeout_s)
        t_landed = time.time()
    wall = np.asarray(sw.truth.wall)
    pos, vel = np.stack(sw.truth.pos), np.stack(sw.truth.vel)
    t = wall - sw.epoch.t0_unix_s
    w = (t >= 20.0) & (t <= duration_s)
    rel = vel[w, :, :2] - vel[w, :, :2].mean(axis=1, keepdims=True)
    speed = np.linalg.norm(rel, axis=2)
    disp = speed.mean(axis=1)
    alt = pos[w, :, 2]
    climb_start, rates = [], []
    ts = wall - t_start
    for i in range(6):
        z = pos[:, i, 2]
        up = np.flatnonzero((z > 0.2) & (ts > 0))
        a, b = np.flatnonzero((z > 2.0) & (ts > 0)), np.flatnonzero((z > 8.0) & (ts > 0))
        if up.size and a.size and b.size:
            climb_start.append(float(ts[up[0]]))
            rates.append(6.0 / float(ts[b[0]] - ts[a[0]]))
    return {
        "velocity_dispersion_m_s": float(disp.mean()), "velocity_dispersion_max_m_s": float(disp.max()),
        "relative_speed_rms_m_s": float(np.sqrt((speed ** 2).mean())),
        "altitude_min_m": float(alt.min()), "altitude_max_m": float(alt.max()),
        "start_to_ready_s": t_ready - t_start, "land_to_landed_s": t_landed - t_land,
        "climb_start_s": float(np.mean(climb_start)) if climb_start else float("nan"),
        "climb_rate_m_s": float(np.mean(rates)) if rates else float("nan"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", action="store_true", help="also fly with every realism option off")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--out", default="out/study_px4_match")
    a = ap.parse_args()
    columns = {"defaults": ()}
    if a.baseline:
        columns["all off"] = ("--no-estimator-error", "--no-vertical-dynamics", "--no-px4-timing")
    results: dict[str, list[dict]] = {}
    for name, args in columns.items():
        for seed in range(a.seeds):
            with tempfile.TemporaryDirectory() as tmp:
                r = asyncio.run(fly(args, seed, Path(tmp), a.duration))
            results.setdefault(name, []).append(r)
            print(name, seed, json.dumps({k: round(v, 3) for k, v in r.items()}), flush=True)
    print(f"\n| | real PX4 v1.16 SIH | {' | '.join(results)} |")
    print("|---|---|" + "---|" * len(results))
    for k, ref in PX4.items():
        cells = []
        for rs in results.values():
            v = float(np.mean([r[k] for r in rs]))
            cells.append(f"{v:.3f} ({100 * (v - ref) / ref:+.0f} %)")
        print(f"| {k} | {ref} | {' | '.join(cells)} |")
    Path(a.out).mkdir(parents=True, exist_ok=True)
    (Path(a.out) / "results.json").write_text(json.dumps({"px4": PX4, **results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
