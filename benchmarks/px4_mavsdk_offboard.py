"""How many MAVSDK agents of a real-PX4 swarm enter OFFBOARD (issue 29), flight after flight.

Each flight is ``flockctl swarm --autopilot px4 --link mavsdk`` (real PX4 v1.16 SITL, SIH);
the agents' own logs (``logs/agent_<i>.jsonl``) say who entered OFFBOARD ("ENTERING -> READY
on OFFBOARD"), how often PX4 refused a request and it was retried ("offboard refused"), who
gave up and held ("ENTERING -> HOLD on REFUSED") and how often the MAVSDK link restarted its
stream before OFFBOARD ("restarting it"). Prints one line a flight and the total.

Needs a PX4 SITL build folder (``--px4-build`` or ``FLOCKCTL_PX4_BUILD``, docs/px4_sitl.md).
Real time, about 1.5-2 min a 6-vehicle flight; run one at a time on a shared machine:
    python benchmarks/px4_mavsdk_offboard.py [--flights 5] [--vehicles 6] [--link mavsdk]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

MARKS = {
    "entered": "ENTERING -> READY on OFFBOARD",
    "refused": "offboard refused",
    "held": "ENTERING -> HOLD on REFUSED",
    "restarts": "MAVSDK stopped its setpoint stream before OFFBOARD",
}


def count_agents(logs: Path) -> dict[str, int]:
    """Agents with at least one 'entered' / 'held' line; totals of the other marks."""
    out = dict.fromkeys(MARKS, 0)
    for f in sorted(logs.glob("agent_*.jsonl")):
        seen = dict.fromkeys(MARKS, 0)
        for line in f.read_text(errors="replace").splitlines():
            try:
                msg = json.loads(line).get("msg", "")
            except ValueError:
                continue
            for k, mark in MARKS.items():
                if mark in msg:
                    seen[k] += 1
        for k in MARKS:
            out[k] += min(seen[k], 1) if k in ("entered", "held") else seen[k]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=5)
    ap.add_argument("--vehicles", type=int, default=6)
    ap.add_argument("--link", default="mavsdk", choices=("mavsdk", "pymavlink"))
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--px4-build", default=os.environ.get("FLOCKCTL_PX4_BUILD", ""))
    ap.add_argument("--keep", default="", help="keep each flight's output under this folder")
    args = ap.parse_args()
    if not args.px4_build:
        raise SystemExit("no PX4 build: --px4-build DIR or FLOCKCTL_PX4_BUILD (docs/px4_sitl.md)")
    total = 0
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.keep or tmp)
        for k in range(args.flights):
            out = root / f"flight_{k}"
            cmd = [sys.executable, "-m", "flockctl", "swarm", "--autopilot", "px4",
                   "--px4-build", args.px4_build, "--vehicles", str(args.vehicles),
                   "--link", args.link, "--duration", str(args.duration), "--seed", str(k),
                   "--no-plots", "--no-status", "--out", str(out)]  # fmt: skip
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=900, check=False)
            c = count_agents(out / "logs")
            total += c["entered"] == args.vehicles
            print(f"flight {k + 1}: {c['entered']} of {args.vehicles} entered OFFBOARD "
                  f"(refusals retried {c['refused']}, held {c['held']}, MAVSDK stream restarts "
                  f"{c['restarts']}; swarm exit {run.returncode})", flush=True)  # fmt: skip
    print(f"{total} of {args.flights} flights: every vehicle entered OFFBOARD ({args.link})")
    return 0 if total == args.flights else 1


if __name__ == "__main__":
    sys.exit(main())
