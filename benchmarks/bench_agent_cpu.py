"""CPU and memory of one real agent process at 20 Hz with 10 and 50 neighbours, before vs after.

    python benchmarks/bench_agent_cpu.py [--window 20] [--repeats 1] [--baseline REF | --no-baseline]
                                         [--tree DIR] [--profile DIR] [--out DIR]

Black box, on the real product: a ``sim_bridge`` vehicle (its own process, real UDP), a real
``flockctl agent`` process (pymavlink link, client of the Zenoh router that the ground-station
bus hosts) flying the field law in FLOCKING, and this process as the ground station
(``flockctl.swarm.Swarm``: START, the epoch) and as the neighbours: one Zenoh session
(``ZenohBus`` without an own id) publishing valid 20 Hz FLOCKING states (measured position =
reference) and their p(0)s, on a hexagonal lattice of 2.5 m around the agent's p(0), so that the
law and the guards see them (the nearest is 2.5 m away, outside every guard): 10 neighbours,
then 40 more (50). Each neighbour's states are spread over the 50 ms period.

Per phase, after a settle: the agent's CPU over ``--window`` seconds from
``/proc/<pid>/stat`` (utime + stime, % of one core), VmRSS / VmHWM from ``/proc/<pid>/status``,
and from its flight record over the same window: tick rate, neighbours known and in reach.

Baseline in the same run: the same session with the agent (and sim_bridge) run from another
source tree, by default ``git archive`` of the merge base of HEAD and ``main`` unpacked into a
temporary directory (``--baseline REF`` for another commit); the code measured is chosen with
``PYTHONPATH`` for the child processes only. Sessions alternate baseline / current
``--repeats`` times. Real time: run it under the machine's real-time lock.

``--profile DIR``: additionally attach ``py-spy record`` (a dev tool, not a dependency) to the
current tree's agent for one extra window per phase (not counted in the CPU figures).

``--breakdown``: the current tree's agent runs with thread-CPU counters around its event loop's
callbacks and the named parts of its tick and receive path (``agent_cpu_counters.py``, loaded
by a ``sitecustomize`` on the agent's path only); the report then lists, per phase, what each
costs (% of a core, calls/s, us per call). The counters cost ~1 us per wrapped call: that
session's CPU figures include them.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flockctl.agent.record import read_record
from flockctl.swarm import Swarm, SwarmOptions
from flockctl.transport import AgentState, InitialPosition, Lifecycle, ZenohBus, ZenohConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_latency import proc_cpu_s, proc_mem_mb, tail  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
FIRST_ID = 100
EPOCH_ID = 1  # flockctl.swarm.Swarm announces epoch 1
SPACING_M = 2.5
COUNTS = (10, 50)
PROFILE_RATE_HZ = 200  # --profile-rate


def lattice(k: int, spacing: float = SPACING_M) -> np.ndarray:
    """The ``k`` nearest points of a hexagonal lattice to its origin (origin excluded), (k, 2);
    nearest first, so the first 10 of 50 are the 10 of the 10-neighbour phase."""
    pts = []
    r = int(math.ceil(math.sqrt(k))) + 2
    for a in range(-r, r + 1):
        for b in range(-r, r + 1):
            x, y = spacing * (a + 0.5 * b), spacing * (math.sqrt(3) / 2) * b
            if a or b:
                pts.append((math.hypot(x, y), math.atan2(y, x), x, y))
    pts.sort()
    return np.array([(x, y) for _, _, x, y in pts[:k]])


class Neighbours:
    """K fake neighbours on one ZenohBus: valid 20 Hz FLOCKING states, spread over the period."""

    def __init__(self, bus: ZenohBus, centre_enu_m: np.ndarray, max_count: int):
        self.bus = bus
        c = np.asarray(centre_enu_m, dtype=float)
        xy = lattice(max_count)
        self.pos = [(float(c[0] + x), float(c[1] + y), float(c[2])) for x, y in xy]
        self.count = 0
        self.seq = 0
        self.published = 0

    def announce(self, upto: int) -> None:
        for j in range(upto):
            self.bus.publish_initial(InitialPosition(agent_id=FIRST_ID + j, epoch_id=EPOCH_ID,
                                                     pos0_enu_m=self.pos[j]))

    async def stream(self) -> None:
        slots = 10
        k = 0
        period = 0.05
        next_t = time.monotonic()
        while True:
            n = self.count
            if k == 0:
                self.seq += 1
            now = time.time()
            for j in range(k, n, slots):
                p = self.pos[j]
                if self.bus.publish_state(AgentState(agent_id=FIRST_ID + j, seq=self.seq, t_s=now, pos_enu_m=p,
                                                     ref_enu_m=p, lifecycle=Lifecycle.FLOCKING)):
                    self.published += 1
            k = (k + 1) % slots
            next_t += period / slots
            await asyncio.sleep(max(next_t - time.monotonic(), 0.0))


@dataclass
class Phase:
    tree: str
    neighbours: int
    window_s: float = math.nan
    cpu_pct: float = math.nan
    rss_mb: float = math.nan
    hwm_mb: float = math.nan
    bridge_pct: float = math.nan
    bench_pct: float = math.nan
    t0_wall: float = math.nan
    t1_wall: float = math.nan
    tick_hz: float = math.nan
    n_known: float = math.nan
    n_in: float = math.nan
    sent_hz: float = math.nan
    extra: dict = field(default_factory=dict)


def thread_cpu_s(pid: int) -> dict[tuple[int, str], float]:
    """(tid, name) -> utime + stime seconds of each thread of ``pid`` (/proc/<pid>/task)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError, ValueError):
            text = (task / "stat").read_text()
            name = text[text.index("(") + 1:text.rindex(")")]
            f = text[text.rindex(")") + 2:].split()
            out[(int(task.name), name)] = (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    return out


def write_config(path: Path) -> None:
    path.write_text("[swarm]\nname = \"cpubench\"\n"
                    "[agent]\ncontrol_rate_hz = 20.0\npublish_rate_hz = 20.0\n"
                    "[link]\nsetpoint_rate_hz = 20.0\n")


_SITECUSTOMIZE = """import sys
if "agent" in sys.argv and "--mavlink" in sys.argv:  # the agent process only (not sim_bridge)
    sys.path.insert(0, {bench!r})
    import agent_cpu_counters
    agent_cpu_counters.start()
"""


async def run_session(tree: Path, label: str, out: Path, window_s: float, settle_s: float, seed: int,
                      profile: Path | None, breakdown: bool = False) -> list[Phase]:
    out.mkdir(parents=True, exist_ok=True)
    counters = out / "counters.jsonl"
    pythonpath = str(tree)
    if breakdown:
        site = out / "sitecustomize"
        site.mkdir(exist_ok=True)
        (site / "sitecustomize.py").write_text(_SITECUSTOMIZE.format(bench=str(Path(__file__).resolve().parent)))
        pythonpath += os.pathsep + str(site)
        os.environ["BENCH_AGENT_CPU_COUNTERS"] = str(counters)
    cfg_path = out / "swarm.toml"
    write_config(cfg_path)
    opts = SwarmOptions(vehicles=1, duration_s=1.0, out_dir=out, config=cfg_path, seed=seed,
                        plots=False, join_timeout_s=60.0, ready_timeout_s=90.0, epoch_delay_s=1.0,
                        sample_period_s=0.5, law="field", link="pymavlink")
    old_pp, old_cwd = os.environ.get("PYTHONPATH"), os.getcwd()
    # The children (sim_bridge, agent: ``python -m``, which puts the working directory first on
    # sys.path) run this tree's code: both the path and the working directory are the tree.
    os.environ["PYTHONPATH"] = pythonpath
    os.chdir(tree)
    phases: list[Phase] = []
    sw = Swarm(opts)
    try:
        async with sw:
            router = f"tcp/127.0.0.1:{sw.zenoh_port}"
            zc = ZenohConfig(mode="client", connect=(router,), multicast_scouting=False, gossip_scouting=False)
            ok = await sw._wait("agent state", lambda: 0 in sw.states, 60.0)
            if not ok:
                raise RuntimeError(f"{label}: no agent state; log:\n{tail(out / 'logs' / 'agent_0.jsonl')}")
            p = np.array(sw.states[0].pos_enu_m, dtype=float)
            p[2] = sw.cfg.agent.altitude_m
            async with (ZenohBus(sw.cfg.swarm.name, None, sw.cfg.swarm.datum, config=zc, dims=3,
                                 state_source="digest") as nbus, asyncio.TaskGroup() as tg):
                nb = Neighbours(nbus, p, max(COUNTS))
                nb.announce(max(COUNTS))
                task = tg.create_task(nb.stream(), name="neighbours")
                if not await sw.start():
                    raise RuntimeError(f"{label}: the agent did not reach OFFBOARD (events "
                                       f"{sw.events_log[-3:]}); log:\n{tail(out / 'logs' / 'agent_0.jsonl')}")
                ok = await sw._wait("flocking", lambda: sw.states[0].lifecycle is Lifecycle.FLOCKING, 15.0)
                if not ok:
                    raise RuntimeError(f"{label}: not FLOCKING; log:\n{tail(out / 'logs' / 'agent_0.jsonl')}")
                pid, bpid = sw.procs[0].pid, sw.bridge.proc.pid
                env = dict(kv.split("=", 1) for kv in Path(f"/proc/{pid}/environ").read_text().split("\0") if "=" in kv)
                ran = (Path(os.readlink(f"/proc/{pid}/cwd")), env.get("PYTHONPATH"))
                if ran != (tree, pythonpath):
                    raise RuntimeError(f"{label}: the agent does not run {tree} (cwd, PYTHONPATH = {ran})")
                for k in COUNTS:
                    nb.count = k
                    await sw._wait("settle", lambda: False, settle_s)
                    ph = Phase(label, k)
                    th0 = thread_cpu_s(pid)
                    c0 = (time.monotonic(), proc_cpu_s(pid), proc_cpu_s(bpid), time.process_time())
                    ph.t0_wall = time.time()
                    await sw._wait("window", lambda: sw.procs[0].returncode is not None, window_s)
                    c1 = (time.monotonic(), proc_cpu_s(pid), proc_cpu_s(bpid), time.process_time())
                    th1 = thread_cpu_s(pid)
                    ph.t1_wall = time.time()
                    ph.extra["mono"] = (c0[0], c1[0])
                    if sw.procs[0].returncode is not None or sw.states[0].lifecycle is not Lifecycle.FLOCKING:
                        raise RuntimeError(f"{label}: the agent left FLOCKING ({sw.states[0].lifecycle}); "
                                           f"log:\n{tail(out / 'logs' / 'agent_0.jsonl')}")
                    dt = c1[0] - c0[0]
                    ph.window_s = dt
                    ph.cpu_pct = 100 * (c1[1] - c0[1]) / dt
                    ph.bridge_pct = 100 * (c1[2] - c0[2]) / dt
                    ph.bench_pct = 100 * (c1[3] - c0[3]) / dt
                    busy = sorted(((100 * (v - th0.get(k, 0.0)) / (c1[0] - c0[0]), k) for k, v in th1.items()),
                                  reverse=True)
                    ph.extra["threads"] = [(round(c, 2), k[0] - pid, k[1]) for c, k in busy if c > 0.05]
                    mem = proc_mem_mb(pid)
                    ph.rss_mb, ph.hwm_mb = mem.get("VmRSS", math.nan), mem.get("VmHWM", math.nan)
                    phases.append(ph)
                    if profile is not None:
                        profile.mkdir(parents=True, exist_ok=True)
                        dest = profile / f"{label}_{k}.txt"
                        cmd = [shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy"),
                               "record", "--pid", str(pid), "--duration", str(int(window_s)), "--rate", str(PROFILE_RATE_HZ),
                               "--format", "raw", "--output", str(dest), "--threads", "--nonblocking"]
                        proc = await asyncio.create_subprocess_exec(*cmd, stdout=subprocess.DEVNULL,
                                                                    stderr=subprocess.DEVNULL)
                        await sw._wait("profile", lambda: proc.returncode is not None, window_s + 15)
                        await proc.wait()
                        ph.extra["profile"] = str(dest)
                task.cancel()
    finally:
        os.environ.pop("BENCH_AGENT_CPU_COUNTERS", None)
        os.chdir(old_cwd)
        if old_pp is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old_pp
    if breakdown:
        for ph in phases:
            ph.extra["breakdown"] = counter_rows(counters, *ph.extra["mono"])
    rec = read_record(out / "records" / "agent_0.csv")
    wall = rec["wall_s"]
    for ph in phases:
        sel = (wall >= ph.t0_wall) & (wall < ph.t1_wall) & np.array([s == "FLOCKING" for s in rec["state"]])
        ph.tick_hz = float(sel.sum()) / ph.window_s
        ph.n_known = float(np.mean(rec["n_known"][sel])) if sel.any() else math.nan
        ph.n_in = float(np.mean(rec["n_neighbors"][sel])) if sel.any() else math.nan
    return phases


def counter_rows(path: Path, t0: float, t1: float) -> list[tuple[float, float, float, str]]:
    """(% of a core, calls/s, us per call, name) of each counter over [t0, t1], from the
    counters' snapshots nearest inside the window; biggest first."""
    snaps = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    inside = [s for s in snaps if t0 <= s["t"] <= t1]
    if len(inside) < 2:
        return []
    a, b = inside[0], inside[-1]
    dt = b["t"] - a["t"]
    rows = []
    for k, v in b["cpu"].items():
        d, n = v - a["cpu"].get(k, 0.0), b["calls"][k] - a["calls"].get(k, 0)
        if n:
            rows.append((100 * d / dt, n / dt, 1e6 * d / n, k))
    return sorted(rows, reverse=True)


def archive_tree(ref: str, dest: Path) -> str:
    """``git archive REF`` unpacked into ``dest``; returns the commit."""
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", ref], check=True, capture_output=True,
                            text=True).stdout.strip()
    tar = dest / "tree.tar"
    subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", "-o", str(tar), commit], check=True)
    with tarfile.open(tar) as tf:
        tf.extractall(dest / "tree", filter="data")
    tar.unlink()
    # The optional C kernel is built at install, not archived: give the baseline this tree's
    # build when its C source is the same (else it runs the Python forms, and says so).
    src, built = dest / "tree" / "flockctl" / "_ckernel.c", sorted((REPO / "flockctl").glob("_ckernel.*.so"))
    if src.exists():
        if built and src.read_bytes() == (REPO / "flockctl" / "_ckernel.c").read_bytes():
            shutil.copy2(built[0], src.parent / built[0].name)
        else:
            print(f"  (baseline {commit[:10]}: its C kernel differs from this build: it runs without it)")
    return commit


def report(phases: list[Phase], trees: dict[str, str], load: tuple, wall_s: float) -> None:
    print("one agent process (field law, pymavlink, Zenoh client) at 20 Hz, FLOCKING, with K neighbours")
    print(f"  machine: {os.cpu_count()} cores; load average before {load[0][0]:.2f}, after {load[1][0]:.2f}; "
          f"run {wall_s:.0f} s")
    for label, desc in trees.items():
        print(f"  {label}: {desc}")
    print()
    print(f"  {'tree':<9}{'K':>4}{'CPU % core':>11}{'VmRSS MB':>9}{'VmHWM MB':>9}{'tick Hz':>8}"
          f"{'known':>6}{'in reach':>9}{'bridge %':>9}{'bench %':>8}{'window s':>9}")
    for ph in phases:
        print(f"  {ph.tree:<9}{ph.neighbours:>4}{ph.cpu_pct:11.2f}{ph.rss_mb:9.1f}{ph.hwm_mb:9.1f}"
              f"{ph.tick_hz:8.1f}{ph.n_known:6.1f}{ph.n_in:9.1f}{ph.bridge_pct:9.1f}{ph.bench_pct:8.1f}"
              f"{ph.window_s:9.1f}")
    print()
    print("  per thread (% of one core; thread id - pid, name): ")
    for ph in phases:
        print(f"  {ph.tree:<9}{ph.neighbours:>4}  " + ", ".join(f"{c:.1f} {n}[{t}]" for c, t, n in ph.extra["threads"][:10]))
    for ph in phases:
        rows = ph.extra.get("breakdown")
        if rows:
            print()
            print(f"  {ph.tree} K = {ph.neighbours}: the agent's main thread by part (thread CPU, counters included;")
            print("  parts nest: a tick's parts are inside 'task _run_agent'; '_run_once (all)' is the whole loop)")
            for pct, rate, us, name in rows[:24]:
                print(f"    {pct:6.2f} %  {rate:7.1f}/s  {us:8.1f} us  {name}")
    labels = list(trees)
    if len(labels) == 2:
        print()
        for k in COUNTS:
            a = [ph.cpu_pct for ph in phases if ph.tree == labels[0] and ph.neighbours == k]
            b = [ph.cpu_pct for ph in phases if ph.tree == labels[1] and ph.neighbours == k]
            if a and b:
                print(f"  K = {k:>2}: {labels[1]} / {labels[0]} CPU = {np.median(b):.2f} / {np.median(a):.2f} % "
                      f"= {np.median(b) / np.median(a):.2f} (median of {len(a)})")
        # The machine's speed drifts within a run (other engineers' work): sim_bridge, the same
        # code and load beside both trees, is its gauge; each phase's CPU over its bridge's.
        for k in COUNTS:
            a = [ph.cpu_pct / ph.bridge_pct for ph in phases
                 if ph.tree == labels[0] and ph.neighbours == k and ph.bridge_pct > 0]
            b = [ph.cpu_pct / ph.bridge_pct for ph in phases
                 if ph.tree == labels[1] and ph.neighbours == k and ph.bridge_pct > 0]
            if a and b:
                print(f"  K = {k:>2}, each over its sim_bridge's CPU (the machine's speed): {labels[1]} / "
                      f"{labels[0]} = {np.median(b):.3f} / {np.median(a):.3f} = {np.median(b) / np.median(a):.2f}")
    print("  (CPU: /proc/<pid>/stat utime+stime over the window, % of one core; memory: /proc/<pid>/status")
    print("   at the end of the window; tick Hz, known, in reach: the agent's flight record over the window;")
    print("   bridge: sim_bridge; bench: this process (ground station and the neighbours' publisher))")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--window", type=float, default=20.0, help="measurement window per phase, s (default 20)")
    ap.add_argument("--settle", type=float, default=3.0, help="settle before each window, s (default 3)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--baseline", default=None, help="git ref of the baseline (default: merge-base HEAD main)")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--tree", type=Path, default=REPO, help="the tree measured as 'current' (default: this one)")
    ap.add_argument("--profile", type=Path, help="py-spy raw profiles of the current agent here")
    ap.add_argument("--profile-rate", type=int, default=200, help="py-spy samples per second (default 200)")
    ap.add_argument("--breakdown", action="store_true",
                    help="thread-CPU counters by part inside the current agent (their overhead included)")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    global PROFILE_RATE_HZ
    PROFILE_RATE_HZ = args.profile_rate
    load0 = os.getloadavg()
    t0 = time.monotonic()
    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench_agent_cpu_")))
        out = (args.out or tmp).resolve()
        trees: dict[str, Path] = {}
        desc: dict[str, str] = {}
        if not args.no_baseline:
            ref = args.baseline or subprocess.run(["git", "-C", str(REPO), "merge-base", "HEAD", "main"],
                                                  check=True, capture_output=True, text=True).stdout.strip()
            commit = archive_tree(ref, tmp)
            trees["baseline"], desc["baseline"] = (tmp / "tree").resolve(), f"git archive {commit[:10]}"
        head = subprocess.run(["git", "-C", str(args.tree), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(args.tree), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        trees["current"], desc["current"] = args.tree.resolve(), f"working tree at {head}" + (" (modified)" if dirty else "")
        phases: list[Phase] = []
        failed: list[BaseException] = []
        for r in range(args.repeats):
            for label, tree in trees.items():
                try:
                    phases += asyncio.run(run_session(tree, label, out / f"{label}_{r}", args.window, args.settle,
                                                      args.seed + r, args.profile if label == "current" else None,
                                                      args.breakdown and label == "current"))
                except* (RuntimeError, TimeoutError) as eg:
                    failed.extend(eg.exceptions)
                if failed:
                    print(f"bench_agent_cpu: {failed[0]!s}", file=sys.stderr)
                    return 1
        report(phases, desc, (load0, os.getloadavg()), time.monotonic() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
