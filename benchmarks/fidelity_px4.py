"""sim_bridge against real PX4 SITL, the same flight on both, one table (issue 24, item 4).

The scenario: N vehicles (default 6) on a 2x3-like grid 4 m apart about the datum, field law,
START, epoch, station keeping for ``--station`` s, then ``migrate 1,0`` sent as a command in
flight (Swarm.command(MIGRATE), as the ground station does) for ``--migrate`` s, LAND. Every
figure is from ground truth (sim_bridge's truth channel, SIH's own state stream on PX4):

* take-off: START -> all agents READY (s);
* velocity dispersion (mean |v_i - v_centroid|, horizontal) keeping station and migrating, each
  from ``--settle`` s after its start to its end;
* minimum horizontal separation over the flocking time;
* the centroid velocity migrating (east, north);
* the altitude band while flocking (min, max);
* land: LAND -> all disarmed and on the ground (s);
* the velocity wander: the share of each vehicle's horizontal velocity power (relative to the
  centroid, its mean removed, Hann window) below 0.1 Hz over the flocking time after the first
  settle, and that part's rms (m/s), both averaged over the vehicles.

Runs sim_bridge then PX4 in the same invocation and prints both with their ratio (sim_bridge /
PX4) and the machine's load beside them. PX4 needs a PX4 SITL build (``FLOCKCTL_PX4_BUILD`` or
``--px4-build``); real PX4 instances wait their turn for the machine-wide instance locks.

    python benchmarks/fidelity_px4.py                       # 6 vehicles, 30 s + 30 s
    python benchmarks/fidelity_px4.py --vehicles 3 --station 15 --migrate 15 --settle 5  # quick
    python benchmarks/fidelity_px4.py --only sim_bridge --seed 1
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flockctl.swarm import ON_GROUND, Swarm, SwarmOptions
from flockctl.transport import CommandKind, Lifecycle, StartEpoch

WANDER_HZ = 0.1
#: figures about zero (the cross-track centroid velocity): the difference, within 20 % of PX4's speed
CROSS = ("centroid_north_m_s",)
ROWS = (  # key, label, unit
    ("takeoff_s", "take-off: START -> all READY", "s"),
    ("dispersion_station_m_s", "velocity dispersion, station", "m/s"),
    ("dispersion_migrate_m_s", "velocity dispersion, migrating", "m/s"),
    ("min_separation_m", "minimum separation, flocking", "m"),
    ("centroid_east_m_s", "centroid velocity migrating, east", "m/s"),
    ("centroid_north_m_s", "centroid velocity migrating, north", "m/s"),
    ("altitude_min_m", "altitude band flocking, min", "m"),
    ("altitude_max_m", "altitude band flocking, max", "m"),
    ("land_s", "land: LAND -> all landed", "s"),
    ("wander_share", "velocity power below 0.1 Hz, share", ""),
    ("wander_rms_m_s", "velocity below 0.1 Hz, rms", "m/s"),
)


def grid_spawn(n: int, spacing_m: float = 4.0) -> tuple[tuple[float, float], ...]:
    """n points (east, north) on rows of 3, ``spacing_m`` apart, centred on the datum."""
    pts = [((k % 3) * spacing_m, (k // 3) * spacing_m) for k in range(n)]
    ce, cn = np.mean([p[0] for p in pts]), np.mean([p[1] for p in pts])
    return tuple((float(e - ce), float(n_ - cn)) for e, n_ in pts)


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def low_share(v: np.ndarray, dt_s: float, cut_hz: float = WANDER_HZ) -> tuple[float, float]:
    """(share of the power below ``cut_hz``, rms of that part) of a (T, 2) velocity series."""
    x = v - v.mean(axis=0)
    w = np.hanning(len(x))[:, None]
    spec = np.abs(np.fft.rfft(x * w, axis=0)) ** 2
    f = np.fft.rfftfreq(len(x), dt_s)
    power = spec[1:].sum()
    low = spec[(f > 0) & (f < cut_hz)].sum()
    share = float(low / power) if power > 0 else math.nan
    return share, float(np.sqrt(share * (x ** 2).sum(axis=1).mean()))


def figures(t: np.ndarray, pos: np.ndarray, vel: np.ndarray, station_s: float, migrate_s: float,
            settle_s: float, dt_s: float) -> dict[str, float]:
    """The table's flight figures from ground truth on a regular grid (flock time ``t``)."""
    def win(a: float, b: float) -> np.ndarray:
        return (t >= a) & (t <= b)

    def dispersion(w: np.ndarray) -> float:
        v = vel[w, :, :2]
        return float(np.linalg.norm(v - v.mean(axis=1, keepdims=True), axis=2).mean())

    end = station_s + migrate_s
    st, mg, fl = win(settle_s, station_s), win(station_s + settle_s, end), win(0.0, end)
    p = pos[fl, :, :2]
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
    iu = np.triu_indices(pos.shape[1], 1)
    c = vel[mg, :, :2].mean(axis=1).mean(axis=0)
    wf = win(settle_s, end)
    rel = vel[wf, :, :2] - vel[wf, :, :2].mean(axis=1, keepdims=True)
    shares = [low_share(rel[:, i], dt_s) for i in range(pos.shape[1])]
    return {
        "dispersion_station_m_s": dispersion(st), "dispersion_migrate_m_s": dispersion(mg),
        "min_separation_m": float(d[:, iu[0], iu[1]].min()),
        "centroid_east_m_s": float(c[0]), "centroid_north_m_s": float(c[1]),
        "altitude_min_m": float(pos[fl, :, 2].min()), "altitude_max_m": float(pos[fl, :, 2].max()),
        "wander_share": float(np.mean([s for s, _ in shares])),
        "wander_rms_m_s": float(np.mean([r for _, r in shares])),
    }


async def fly(autopilot: str, a: argparse.Namespace, out: Path) -> dict[str, float]:
    opts = SwarmOptions(vehicles=a.vehicles, duration_s=a.station + a.migrate, out_dir=out,
                        seed=a.seed, plots=False, record=False, spawn_enu_m=grid_spawn(a.vehicles),
                        relay=False, autopilot=autopilot, join_timeout_s=180.0,
                        px4_build=Path(a.px4_build) if a.px4_build else None,
                        sim_args=tuple(a.sim_arg) if autopilot == "sim_bridge" else ())
    ready = (Lifecycle.READY, Lifecycle.FLOCKING)
    async with Swarm(opts) as sw:
        if not await sw._wait("agents", lambda: len(sw.states) >= sw.n, opts.join_timeout_s):
            raise RuntimeError("the agents did not all join")
        load_start = load()
        t_start = time.time()
        sw.command(CommandKind.START)
        if not await sw._wait("ready", lambda: sw.lifecycle_count(*ready) >= sw.n,
                              opts.ready_timeout_s):
            raise RuntimeError("the vehicles did not all take off")
        t_ready = time.time()
        sw.epoch = StartEpoch(epoch_id=1, t0_unix_s=time.time() + opts.epoch_delay_s)
        sw.bus.publish_start(sw.epoch)  # as Swarm.start() does, without a migration
        await asyncio.sleep(opts.epoch_delay_s)
        sw.phase = "flocking"
        await sw.fly(a.station)
        sw.command(CommandKind.MIGRATE, vel=(1.0, 0.0, 0.0))
        sw.note("migrate 1,0")
        await sw.fly(a.migrate)
        load_flight = load()
        t_land = time.time()
        for _ in range(3):
            sw.command(CommandKind.LAND)
            await asyncio.sleep(0.3)

        def all_down() -> bool:
            last = sw.truth.latest()
            return last is not None and bool(np.all(~last["armed"] & (last["landed"] == ON_GROUND)))

        if not await sw._wait("landing", all_down, opts.land_timeout_s, stoppable=False):
            raise RuntimeError("the vehicles did not all land")
        t_landed = time.time()
        await sw._wait("agents exit", lambda: all(p.returncode is not None
                                                  for p in sw.procs.values()), 15.0, stoppable=False)
    wall = np.asarray(sw.truth.wall)
    tf = wall - sw.epoch.t0_unix_s
    grid = np.arange(0.0, a.station + a.migrate + 1e-9, a.dt)
    pos, vel = np.stack(sw.truth.pos), np.stack(sw.truth.vel)
    # truth resampled onto a regular grid (linear), per vehicle and axis
    rs = [np.stack([np.stack([np.interp(grid, tf, x[:, i, k]) for k in range(3)], 1)
                    for i in range(sw.n)], 1) for x in (pos, vel)]
    r = figures(grid, rs[0], rs[1], a.station, a.migrate, a.settle, a.dt)
    if a.out:  # the resampled truth, for a closer look (flock time, ENU)
        Path(a.out).mkdir(parents=True, exist_ok=True)
        np.savez(Path(a.out) / f"{autopilot}_truth.npz", t=grid, pos=rs[0], vel=rs[1])
    r.update(takeoff_s=t_ready - t_start, land_s=t_landed - t_land)
    r["load_start"], r["load_flight"] = load_start, load_flight  # type: ignore[assignment]
    return r


def table(results: dict[str, dict], tol: float = 0.2) -> str:
    have = list(results)
    head = "| figure | " + " | ".join(have)
    both = "sim_bridge" in results and "px4" in results
    head += " | sim_bridge / PX4 | within 20 % |" if both else " |"
    lines = [head, "|---|" + "---|" * (len(have) + (2 if both else 0))]
    for key, label, unit in ROWS:
        cells = [f"{results[h][key]:.3f}" for h in have]
        row = f"| {label}{f' ({unit})' if unit else ''} | " + " | ".join(cells)
        if both:
            s, p = results["sim_bridge"][key], results["px4"][key]
            if key in CROSS:  # about zero: judged against PX4's speed, not by a ratio
                speed = math.hypot(results["px4"]["centroid_east_m_s"],
                                   results["px4"]["centroid_north_m_s"])
                ok = abs(s - p) <= tol * speed
                row += f" | {s - p:+.3f} m/s | {'yes' if ok else 'NO'} |"
            else:
                ratio = s / p if p else math.nan
                ok = abs(ratio - 1.0) <= tol if math.isfinite(ratio) else False
                row += f" | {ratio:.2f} | {'yes' if ok else 'NO'} |"
        else:
            row += " |"
        lines.append(row)
    for k in ("load_start", "load_flight"):
        lines.append(f"| load average at {k[5:]} | " + " | ".join(str(results[h][k]) for h in have)
                     + (" | | |" if both else " |"))
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicles", type=int, default=6)
    ap.add_argument("--station", type=float, default=30.0, help="s of station keeping")
    ap.add_argument("--migrate", type=float, default=30.0, help="s of migrate 1,0")
    ap.add_argument("--settle", type=float, default=10.0,
                    help="s skipped at the start of each phase for the dispersion")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dt", type=float, default=0.1, help="resampling period of the truth, s")
    ap.add_argument("--only", choices=("sim_bridge", "px4"), help="fly one of the two")
    ap.add_argument("--px4-build", help="PX4 SITL build folder (default: FLOCKCTL_PX4_BUILD)")
    ap.add_argument("--sim-arg", action="append", default=[],
                    help="an extra sim_bridge argument (repeat), e.g. --sim-arg=--no-px4-timing")
    ap.add_argument("--json", help="also write the figures to this file")
    ap.add_argument("--out", default="out/fidelity_px4",
                    help="folder for each flight (<autopilot>/: logs, PX4 working folders) and its "
                         "resampled truth (<autopilot>_truth.npz); '' = a temporary folder")
    a = ap.parse_args()
    if a.settle >= min(a.station, a.migrate):
        ap.error("--settle must be shorter than --station and --migrate")
    results: dict[str, dict] = {}
    for autopilot in ("sim_bridge", "px4"):
        if a.only and a.only != autopilot:
            continue
        print(f"flying {a.vehicles} vehicles on {autopilot} (load {load()})", flush=True)
        if a.out:  # the run's logs and PX4 working folders kept beside the truth
            run = Path(a.out) / autopilot
            shutil.rmtree(run, ignore_errors=True)
            results[autopilot] = asyncio.run(fly(autopilot, a, run))
        else:
            with tempfile.TemporaryDirectory() as tmp:
                results[autopilot] = asyncio.run(fly(autopilot, a, Path(tmp)))
        print(autopilot, json.dumps({k: round(v, 4) if isinstance(v, float) else v
                                     for k, v in results[autopilot].items()}), flush=True)
    print(f"\n{a.vehicles} vehicles, {a.station:g} s station + {a.migrate:g} s migrate 1,0, "
          f"settle {a.settle:g} s, seed {a.seed}\n")
    print(table(results))
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
