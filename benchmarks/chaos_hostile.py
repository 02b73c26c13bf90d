"""A short chaos run end to end, one command (not in the test suite): `flockctl swarm --secure
--faults` with a `[[hostile]]` table - a keyless Zenoh client sending garbage, NaN states, an
impersonated id and forged (unsigned / wrongly signed) commands and epochs - on 3 real agents
flying sim_bridge; prints the chaos report's must-holds and exits 1 if one failed.

    python benchmarks/chaos_hostile.py [--out DIR]

Real time: 12 s of flocking, about 1 minute wall. It is the candidate SITL test of issue 11's
chaos section; it is a benchmark until it has been run green on the loaded CI machine.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
from pathlib import Path

from flockctl.swarm import SwarmOptions, run_swarm

FAULTS = """
[[hostile]]
t_flock = 2.0
duration_s = 6.0
rate_hz = 10.0
impersonate = 0
near = 1
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="chaos_hostile_"))
    out.mkdir(parents=True, exist_ok=True)
    faults = out / "hostile.toml"
    faults.write_text(FAULTS)
    opts = SwarmOptions(vehicles=3, duration_s=12.0, out_dir=out / "run", plots=False, secure=True,
                        record=False, faults=str(faults))
    summary = asyncio.run(run_swarm(opts))
    rep = json.loads((out / "run" / "report.json").read_text())
    print(f"hostile sent: {rep['hostile_sent']}")
    print(f"bad inputs refused by the agents: {rep['bad_inputs']['total']} "
          f"(invalid {rep['bad_inputs']['invalid']}, rejected {rep['bad_inputs']['rejected']})")
    print(f"min separation {rep['min_separation_m']} m, largest setpoint gap {rep['setpoints']['max_gap_s']} s, "
          f"wall {summary['wall_s']:.0f} s")
    for k, v in rep["must_hold"].items():
        print(f"  {v:<5} {k}")
    print(f"report: {out / 'run' / 'report.md'}")
    return 0 if rep["ok"] and rep["must_hold"]["a forged command changes nothing"] == "PASS" else 1


if __name__ == "__main__":
    sys.exit(main())
