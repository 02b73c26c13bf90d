"""The agent's receive path per neighbour state, this tree against a baseline tree, in one run.

    python benchmarks/bench_receive.py [--baseline REF] [--neighbours 10,50] [--repeats 3] [--hosted 25]

What an agent does with every state it receives, in-process and without the network: a bus
(``MemoryBus``, the same ``BusBase`` as the Zenoh adapter: decode, admission, time and range
checks, the event queue) fed the raw payloads as the wire carries them (a period's at once, as
the agent's drain hands them over, where the tree has ``_receive_batch``), then the agent's
handling of each event (the neighbour table and the orphan tracker, by the agent's own batch
call where the tree has one). Two sources:

- ``digest``: one relay digest of K states per 50 ms period (a relayed swarm: ``flockctl swarm``
  above 10 vehicles, its default), what each hosted agent of the SITL swarm decodes;
- ``direct``: K separate state payloads per period (a small flock, or a vehicle's agent);
- ``hosted``: the digest source for ``--hosted H`` buses in one interpreter (a process of
  ``flockctl swarm --agents-per-process H``: every bus receives its own copy of each digest),
  microseconds per state per bus.

Each tree runs in its own interpreter (``PYTHONPATH`` = the tree; the baseline is ``git archive``
of REF, with this build's C kernel where its source is the same), trees alternating, every
figure the best of ``--rounds`` timed rounds (the machine's speed varies, the best is the
steadiest). Printed: microseconds per state for each tree and the ratio current / baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
PERIOD_S = 0.05


def worker(source: str, k: int, periods: int, rounds: int, hosted: int = 1) -> dict:
    """In the tree on ``sys.path``: microseconds per state of the receive path, best of rounds
    (``hosted`` buses: per state and per bus)."""
    import asyncio
    import time

    from flockctl.agent.orphans import OrphanTracker
    from flockctl.agent.table import NeighbourTable
    from flockctl.frames import Datum
    from flockctl.transport import AgentState, Lifecycle, MemoryBus, MemoryHub
    from flockctl.transport.payloads import StateDigest

    async def run() -> dict:
        hub, datum = MemoryHub(), Datum(47.397742, 8.545594, 488.0)
        wall0 = 1.8e9
        clock = {"mono": 0.0, "wall": wall0}
        agents = []  # per hosted agent: its bus, table and orphan tracker (ids past the flock's)
        for j in range(hosted):
            bus = MemoryBus(hub, "alpha", 1000 + j, datum,
                            state_source="direct" if source == "direct" else "digest")
            await bus.__aenter__()
            bus._wall = lambda: clock["wall"]  # the swarm clock of the frames below
            bus._clock = lambda: clock["mono"]
            agents.append((bus, NeighbourTable(1000 + j, 2, 3.0), OrphanTracker(1000 + j)))
        try:
            codec, keys = agents[0][0].codec, agents[0][0].keys
            frames = []  # per period: the (key, payload) pairs the bus receives
            for r in range(periods):
                t = wall0 + r * PERIOD_S
                states = [AgentState(agent_id=i, seq=r + 1, t_s=t, lifecycle=Lifecycle.FLOCKING,
                                     pos_enu_m=(2.5 * (i % 8) + 0.02 * r, 2.5 * (i // 8), 10.0),
                                     ref_enu_m=(2.5 * (i % 8) + 0.02 * r, 2.5 * (i // 8), 10.0))
                          for i in range(1, k + 1)]
                if source != "direct":
                    frames.append([(keys.digest, codec.encode(StateDigest(seq=r, states=tuple(states))))])
                else:
                    frames.append([(keys.state(s.agent_id), codec.encode(s)) for s in states])

            def feed(lo: int, hi: int) -> int:
                n = 0
                for r in range(lo, hi):
                    clock["mono"], clock["wall"] = r * PERIOD_S, wall0 + r * PERIOD_S
                    for bus, table, orphans in agents:
                        # each bus its own bytes, as each Zenoh session hands over its own
                        got = frames[r] if hosted == 1 else [(key, bytes(bytearray(data))) for key, data in frames[r]]
                        batch = getattr(bus, "_receive_batch", None)  # what a drain hands over at once
                        if batch is not None:
                            batch(got)
                        else:
                            for key, data in got:
                                bus._handle_raw(key, data)
                        events = bus.poll_events()
                        now, wall = clock["mono"], clock["wall"]
                        for ev in events:
                            table.update_state(ev, now)
                            orphans.observe_state(ev, now, wall)
                        n += len(events)
                return n

            per = periods // (rounds + 1)
            feed(0, per)  # warm-up
            best = float("inf")
            for j in range(1, rounds + 1):
                t0 = time.perf_counter()
                n = feed(j * per, (j + 1) * per)
                best = min(best, (time.perf_counter() - t0) / max(n, 1))
            assert n == per * k * hosted, (n, per, k, hosted)  # every state admitted and handled
            return {"us_per_state": best * 1e6, "states": n}
        finally:
            for bus, _, _ in agents:
                await bus.__aexit__(None, None, None)

    return asyncio.run(run())


def run_tree(tree: Path, source: str, k: int, periods: int, rounds: int, hosted: int = 1) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", source, str(k),
                          str(periods), str(rounds), str(hosted)], env=env, capture_output=True, text=True,
                         timeout=600)
    if out.returncode != 0:
        raise RuntimeError(f"worker in {tree} failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--worker"]:
        source, k, periods, rounds, hosted = argv[1], int(argv[2]), int(argv[3]), int(argv[4]), int(argv[5])
        print(json.dumps(worker(source, k, periods, rounds, hosted)))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default="HEAD", help="git ref of the baseline (default HEAD: the "
                    "committed tree, against the working tree's changes)")
    ap.add_argument("--neighbours", default="10,50")
    ap.add_argument("--repeats", type=int, default=3, help="tree alternations")
    ap.add_argument("--rounds", type=int, default=5, help="timed rounds per worker (best kept)")
    ap.add_argument("--periods", type=int, default=1200, help="50 ms periods fed per worker "
                    "(the hosted source: a quarter of it, to each of its buses)")
    ap.add_argument("--hosted", type=int, default=25, help="buses of the hosted source (0: not run)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(HERE))
    from bench_agent_cpu import archive_tree

    with tempfile.TemporaryDirectory(prefix="bench_receive_") as tmp:
        commit = archive_tree(args.baseline, Path(tmp))
        trees = {"baseline": Path(tmp) / "tree", "current": REPO}
        print(f"receive path per neighbour state: baseline git archive {commit[:10]}, current {REPO.name} "
              f"working tree; {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
        res: dict[tuple[str, str, int], list[float]] = {}
        sources = ("digest", "direct") + (("hosted",) if args.hosted > 0 else ())
        for rep in range(args.repeats):
            for source in sources:
                hosted = args.hosted if source == "hosted" else 1
                periods = args.periods // 4 if source == "hosted" else args.periods
                for k in (int(x) for x in args.neighbours.split(",")):
                    # which tree goes first alternates: a worker's place in the sequence showed a
                    # bias of its own (the second worker of a run measured 1.6x slow, either tree)
                    for label, tree in (list(trees.items())[::-1] if rep % 2 else trees.items()):
                        r = run_tree(tree, source, k, periods, args.rounds, hosted)
                        res.setdefault((source, label, k), []).append(r["us_per_state"])
        print(f"  {'source':<8}{'K':>4}{'baseline us':>13}{'current us':>12}{'ratio':>8}   (best of each worker; "
              f"median over {args.repeats} alternations)")
        for source in sources:
            for k in (int(x) for x in args.neighbours.split(",")):
                b = sorted(res[(source, "baseline", k)])[len(res[(source, "baseline", k)]) // 2]
                c = sorted(res[(source, "current", k)])[len(res[(source, "current", k)]) // 2]
                print(f"  {source:<8}{k:>4}{b:13.2f}{c:12.2f}{c / b:8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
