"""The live terminal status of ``flockctl swarm``: one screen (rich) on a TTY, plain lines else.

It reads the run's Monitor (the same picture the web page shows): the phase (spawning,
take-off, flocking t / T, landing), each agent's lifecycle state (a dead agent's vehicle still in
the air: LOST with its PX4 mode), live gamma, minimum
separation and dispersion, the monitor's URL and the recording. On a TTY it redraws twice a
second on stderr (the summary still goes to stdout); otherwise it prints one line every
``PLAIN_PERIOD_S`` and at each phase change.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import sys
import time
from typing import Any, TextIO

__all__ = ["SwarmStatus", "status_line"]

PLAIN_PERIOD_S = 10.0
TTY_PERIOD_S = 0.5


def _phase(sw: Any, now_unix_s: float | None = None) -> str:
    if sw.phase == "flocking" and sw.epoch is not None:
        t = (time.time() if now_unix_s is None else now_unix_s) - sw.epoch.t0_unix_s
        return f"flocking {max(t, 0.0):5.1f} / {sw.opts.duration_s:g} s"
    return sw.phase


def _fmt(x: Any, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def status_line(sw: Any, snap: dict, now_unix_s: float | None = None) -> str:
    """One plain line: phase, states by count, metrics (the flight time at ``now_unix_s``, default now)."""
    counts = collections.Counter(a["lifecycle"] for a in snap["agents"] if not a["left"])
    left = sum(1 for a in snap["agents"] if a["left"])
    lost = [f"{v['sysid']} {v.get('mode', '?')}" for v in snap.get("vehicles", []) if v.get("lost")]
    m = snap["metrics"]
    states = " ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    return (f"swarm: {_phase(sw, now_unix_s)} | agents {states or '-'}" + (f" | left {left}" if left else "")
            + (f" | LOST vehicle {', '.join(lost)}" if lost else "")
            + f" | gamma {_fmt(m.get('gamma'), '.3f')} | min sep {_fmt(m.get('min_separation_m'), '.2f')} m"
            f" | dispersion {_fmt(m.get('velocity_dispersion_m_s'), '.3f')} m/s")


class SwarmStatus:
    """``async with SwarmStatus(swarm, monitor, url):`` while the run goes on."""

    def __init__(self, sw: Any, monitor: Any, url: str | None = None, recording: str | None = None,
                 stream: TextIO | None = None, tty: bool | None = None):
        self.sw = sw
        self.monitor = monitor
        self.url = url
        self.recording = recording
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self._task: asyncio.Task | None = None
        self.lines = 0

    def render(self):
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        snap = self.monitor.snapshot()
        m = snap["metrics"]
        head = Text.assemble(("flockctl swarm  ", "bold"), (f"{self.sw.n} vehicles, {self.sw.cfg.agent.law} law  ", ""),
                             (_phase(self.sw), "bold cyan"))
        metrics = Text(f"gamma {_fmt(m.get('gamma'), '.3f')}   min separation "
                       f"{_fmt(m.get('min_separation_m'), '.2f')} m   dispersion "
                       f"{_fmt(m.get('velocity_dispersion_m_s'), '.3f')} m/s   neighbours "
                       f"{_fmt(m.get('neighbors_mean'), '.1f')}")
        agents = snap["agents"]
        cols = 4 if len(agents) > 12 else 2
        tab = Table(box=None, padding=(0, 2), show_header=False)
        for _ in range(cols):
            tab.add_column()
        cells = []
        style = {"FLOCKING": "green", "HOLD": "yellow", "FAULT": "bold red", "LANDING": "magenta",
                 "LANDED": "dim", "RTL": "magenta", "READY": "cyan"}
        for a in agents:
            flag = (f" LOST {a['vehicle_mode']}" if a.get("lost") else "") + (
                " left" if a["left"] else (" STALE" if a["stale"] else ""))
            cells.append(Text(f"{a['id']:3d} {a['lifecycle']:<9s} {a['alt_m']:5.1f} m{flag}",
                              style="bold red" if a.get("lost") else "dim" if a["left"]
                              else style.get(a["lifecycle"], "")))
        for k in range(0, len(cells), cols):
            tab.add_row(*cells[k:k + cols])
        parts = [head, metrics, tab]
        alerts = [al for al in snap["alerts"] if al["active"]][-3:]
        for al in alerts:
            parts.append(Text(f"! {al['text']}", style="yellow"))
        if self.url:
            parts.append(Text(f"monitor {self.url}", style="bold"))
        if self.recording:
            parts.append(Text(f"recording {self.recording}", style="dim"))
        return Group(*parts)

    async def _run_tty(self) -> None:
        from rich.console import Console
        from rich.live import Live

        console = Console(file=self.stream)
        with Live(self.render(), console=console, refresh_per_second=4, transient=True) as live:
            while True:
                await asyncio.sleep(TTY_PERIOD_S)
                live.update(self.render())

    async def _run_plain(self) -> None:
        last_phase = None
        last_t = 0.0
        if self.url:
            print(f"swarm: monitor at {self.url}", file=self.stream, flush=True)
        while True:
            now = time.monotonic()
            if self.sw.phase != last_phase or now - last_t >= PLAIN_PERIOD_S:
                last_phase, last_t = self.sw.phase, now
                print(status_line(self.sw, self.monitor.snapshot()), file=self.stream, flush=True)
                self.lines += 1
            await asyncio.sleep(0.5)

    async def __aenter__(self) -> "SwarmStatus":
        self._task = asyncio.create_task(self._run_tty() if self.tty else self._run_plain(),
                                         name="swarm-status")
        return self

    async def __aexit__(self, *exc: Any) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
