"""A process's descendants, read from /proc (Linux): what a run started, to check it stopped;
``stop_mid_flight``: a ``flockctl swarm`` stopped by a signal while it flocks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path


def _ppid_state(pid: int) -> tuple[int, str] | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = stat.rsplit(") ", 1)[1].split()
    return int(rest[1]), rest[0]


def descendants(root: int) -> set[int]:
    """Every live (not zombie) process below ``root``."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            ps = _ppid_state(int(entry))
            if ps is not None and ps[1] != "Z":
                children.setdefault(ps[0], []).append(int(entry))
    out: set[int] = set()
    todo = [root]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def cmdline(pid: int) -> bytes:
    """The process's command line, NUL-separated (empty once it has ended)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def alive(pid: int) -> bool:
    ps = _ppid_state(pid)
    return ps is not None and ps[1] != "Z"


def _wait_for(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out ({timeout_s:g} s) waiting for {what}")


def _flocking(out: Path, n: int) -> bool:
    logs = list((out / "logs").glob("agent_*.jsonl"))
    return len(logs) == n and all(b"-> FLOCKING" in p.read_bytes() for p in logs)


def stop_mid_flight(out: Path, sig: int, extra: list[str], n: int, timeout_s: float):
    """Start ``flockctl swarm``, wait until every agent flocks, send ``sig``; returns (exit code,
    the run's processes before the signal (pid -> command line), summary, seconds from the signal to the exit)."""
    cmd = [sys.executable, "-m", "flockctl", "swarm", "--vehicles", str(n), "--duration", "300",
           "--no-plots", "--no-status", "--out", str(out), *extra]
    with open(out.parent / f"{out.name}.log", "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        _wait_for(lambda: _flocking(out, n) or proc.poll() is not None, timeout_s, "flocking")
        assert proc.poll() is None, (out.parent / f"{out.name}.log").read_text()[-3000:]
        started = {p: cmdline(p) for p in descendants(proc.pid)}
        t_sig = time.monotonic()
        proc.send_signal(sig)
        code = proc.wait(timeout=120)
        took = time.monotonic() - t_sig
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    _wait_for(lambda: not any(alive(p) for p in started), 10.0, "the run's processes to end")
    summary = json.loads((out / "summary.json").read_text())
    return code, started, summary, took
