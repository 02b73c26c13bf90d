"""Onboard-agent benchmarks: control-tick latency (neighbour table -> setpoint) at 10/50/200
neighbours, p50/p99, for the field law (the agent's configuration: pair references) and the
paper's law, against baselines in the same run: the field law's fused tick with its model steps
in Python (``FieldLaw.kernel = "python"``, the agent's tick where the C extension is not built),
the field law's reference path (``FieldLaw.step_reference``, the composition of the model kernels
the agent ran before the fused tick) and the bare kernel call.

    python benchmarks/bench_agent.py [--ticks 400] [--neighbours 10 50 200]

The tick measured here is what the agent does per control period besides I/O: neighbour table
to arrays, the law's sub-steps (5 model steps at 20 Hz), the safety layer. The agent process's
CPU and memory: benchmarks/bench_agent_cpu.py.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from flockctl.agent import safety
from flockctl.agent.config import AgentConfig
from flockctl.agent.law import DEFAULT_KERNEL, make_law
from flockctl.agent.table import NeighbourTable
from flockctl.model import accel_agent
from flockctl.transport import AgentState, InitialPosition, Lifecycle


def build_table(k: int, rng: np.random.Generator) -> NeighbourTable:
    t = NeighbourTable(0, 2, 10.0)
    t.set_epoch(1)
    side = 2.0 * np.sqrt(k)  # ~2 m spacing: all within reach at k = 10, a dense flock at 200
    for j in range(1, k + 1):
        p = rng.uniform(-side, side, 2)
        for seq in (1, 2):
            t.update_state(AgentState(agent_id=j, seq=seq, t_s=100.0 + 0.05 * seq,
                                      pos_enu_m=(p[0], p[1], 10.0), lifecycle=Lifecycle.FLOCKING,
                                      ref_enu_m=(p[0] + 0.01 * seq, p[1], 10.0)), 0.0)
        t.update_initial(InitialPosition(agent_id=j, epoch_id=1, pos0_enu_m=(p[0], p[1], 10.0)))
    return t


def percentiles(xs: list[float]) -> tuple[float, float]:
    xs = sorted(xs)
    return xs[len(xs) // 2], xs[int(0.99 * (len(xs) - 1))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=400)
    ap.add_argument("--neighbours", type=int, nargs="+", default=[10, 50, 200])
    args = ap.parse_args()
    cfg = AgentConfig()
    rng = np.random.default_rng(0)
    print("agent control tick at 20 Hz (5 model sub-steps), microseconds:")
    print(f"  {'neighbours':>10} {'law':>17} {'p50':>8} {'p99':>8} {'CPU p50':>8} {'CPU p99':>8}"
          f" {'kernel call p50 (baseline)':>28}")
    summary = {}
    laws = ("field", "field-python", "field-reference", "position")
    for k in args.neighbours:
        table = build_table(k, rng)
        for law_name in laws:
            law = make_law(law_name.split("-")[0], cfg.model_params, cfg.field_,
                           pair_reference=cfg.agent.pair_reference)
            if law_name == "field-reference":
                law.fused = False
            elif law_name == "field-python":
                law.kernel = "python"
            own = np.zeros(2)
            law.reset(own, t_s=20.0)
            t_model = 20.0
            times, cpu = [], []
            for _ in range(args.ticks):
                c0 = time.thread_time()
                t0 = time.perf_counter()
                nb = table.arrays(0.0)
                t_model += 0.05
                out = law.step(own, own, nb, t_model, 0.05, None, t0_swarm_s=80.0)
                cmd = np.array([*out.vel_cmd_m_s, 0.0])
                safety.check(cmd, np.array([0.0, 0.0, 10.0]), np.zeros(3), nb.pos3_m, 0.05, cfg.safety)
                times.append((time.perf_counter() - t0) * 1e6)
                cpu.append((time.thread_time() - c0) * 1e6)
            nb = table.arrays(0.0)
            base = []
            for _ in range(args.ticks):
                t0 = time.perf_counter()
                accel_agent(own, nb.pos_m, 20.0, cfg.model_params, own_pos0_m=own, nbr_pos0_m=nb.pos0_m)
                base.append((time.perf_counter() - t0) * 1e6)
            p50, p99 = percentiles(times)
            c50, c99 = percentiles(cpu)
            summary[(k, law_name)] = (p50, p99, c50, c99)
            print(f"  {k:>10} {law_name:>17} {p50:8.0f} {p99:8.0f} {c50:8.0f} {c99:8.0f}"
                  f" {statistics.median(base):28.0f}")
    print("  (a tick's budget at 20 Hz is 50,000 us; p50 / p99: wall time (perf_counter), CPU: the")
    print("   thread's CPU time (thread_time: without the time other processes take the core);")
    print(f"   field: the agent's law, its fused tick's model steps in the {DEFAULT_KERNEL} kernel;")
    print("   field-python: the fused tick's model steps in Python;")
    print("   field-reference: the same law through FieldLaw.step_reference, the tick before the fused path)")
    for k in args.neighbours:
        a = summary[(k, "field")]
        for base in ("field-python", "field-reference"):
            b = summary[(k, base)]
            print(f"  {k:>3} neighbours: field / {base} p50 {a[0] / b[0]:.2f}, p99 {a[1] / b[1]:.2f}, "
                  f"CPU p50 {a[2] / b[2]:.2f}, CPU p99 {a[3] / b[3]:.2f}")


if __name__ == "__main__":
    main()
