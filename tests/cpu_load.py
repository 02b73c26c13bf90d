"""Run a command while busy processes keep every core of this machine at 100 % (CI's proof that
the default lane's verdicts do not depend on the host's speed).

    python tests/cpu_load.py [--procs N] -- COMMAND ...

The load is one pure-Python spinning process per core (``os.cpu_count()``, or ``--procs``),
started before the command and stopped by its PID after it, on any exit; the command's exit code
is this script's. It prints how busy the load kept the cores (its CPU seconds over wall seconds).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time


def _spin(stop_at: float) -> None:
    x = 0
    while time.monotonic() < stop_at:
        for _ in range(100_000):
            x = (x * 1103515245 + 12345) & 0x7FFFFFFF


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--procs", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--max-s", type=float, default=3600.0, help="the load stops by itself after this")
    ap.add_argument("command", nargs=argparse.REMAINDER)
    a = ap.parse_args(argv)
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    if not cmd:
        ap.error("no command")
    ctx = mp.get_context("spawn")
    load = [ctx.Process(target=_spin, args=(time.monotonic() + a.max_s,), daemon=True)
            for _ in range(a.procs)]
    for p in load:
        p.start()
    t0 = time.monotonic()
    proc = None
    try:
        proc = subprocess.Popen(cmd)
        code = proc.wait()
    except KeyboardInterrupt:
        if proc is not None:
            proc.send_signal(signal.SIGINT)
            code = proc.wait()
        else:
            code = 130
    finally:
        busy = []
        for p in load:
            try:
                with open(f"/proc/{p.pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                busy.append((int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"))
            except (OSError, IndexError, ValueError):
                pass
            p.terminate()
        for p in load:
            p.join(5.0)
            if p.is_alive():
                p.kill()
        wall = time.monotonic() - t0
    share = sum(busy) / (wall * a.procs) if busy and wall > 0 else float("nan")
    print(f"cpu_load: {a.procs} spinning processes kept {share:.0%} of {a.procs} cores busy for "
          f"{wall:.0f} s; the command exited {code}", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
