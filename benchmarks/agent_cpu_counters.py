"""Thread-CPU counters inside an agent process (``bench_agent_cpu.py --breakdown``).

Loaded at start-up by a ``sitecustomize`` that the benchmark puts on the agent's ``PYTHONPATH``
(never by the product). Wraps, with ``time.thread_time`` around each call on the main thread:
every event-loop callback (keyed by the task's coroutine or the callback's name), the selector's
``select`` and the loop's ``_run_once`` (their difference with the callbacks is the loop's own
work), and the parts of the control tick and the receive path listed in ``PARTS``. Every second
it appends the cumulative seconds and call counts to ``$BENCH_AGENT_CPU_COUNTERS`` (JSON lines,
with ``time.monotonic()``, which is the same clock in every process of the machine).

Not a profiler: it says what each named part costs, counters' overhead included (~1 us per
wrapped call), not where inside it.
"""

from __future__ import annotations

import asyncio
import asyncio.base_events
import asyncio.events
import collections
import importlib
import itertools
import json
import os
import selectors
import sys
import threading
import time

OUT = os.environ.get("BENCH_AGENT_CPU_COUNTERS")
#: (module, class or None, function): wrapped on the main thread once the module is imported
PARTS = (
    ("flockctl.agent.runner", "Agent", "_take_bus_events"),
    ("flockctl.agent.runner", "Agent", "_on_event"),
    ("flockctl.agent.runner", "Agent", "_update_own"),
    ("flockctl.agent.runner", "Agent", "_in_flight_checks"),
    ("flockctl.agent.runner", "Agent", "_publish"),
    ("flockctl.agent.runner", "Agent", "_write_record"),
    ("flockctl.agent.safety", None, "check"),
    ("flockctl.agent.law", "FieldLaw", "step"),
    ("flockctl.agent.table", "NeighbourTable", "arrays"),
    ("flockctl.agent.table", "NeighbourTable", "update_state"),
    ("flockctl.agent.orphans", "OrphanTracker", "observe_state"),
    ("flockctl.autopilot.pymavlink_link", "PymavlinkLink", "_handle"),
    ("flockctl.autopilot.pymavlink_link", "PymavlinkLink", "_send_setpoint"),
    ("flockctl.autopilot._core", "LinkCore", "telemetry"),
    ("flockctl.transport.zenoh_bus", "ZenohBus", "drain"),
    ("flockctl.transport.zenoh_bus", "ZenohBus", "_decode_sample"),
    ("flockctl.transport.zenoh_bus", "ZenohBus", "_put"),
    ("flockctl.transport._base", "BusBase", "_handle_decoded"),
)

_cpu: collections.Counter[str] = collections.Counter()
_calls: collections.Counter[str] = collections.Counter()
_main = threading.get_ident()
_tt = time.thread_time


def _count(label: str, fn):
    def wrapped(*a, **k):
        if threading.get_ident() != _main:
            return fn(*a, **k)
        t0 = _tt()
        try:
            return fn(*a, **k)
        finally:
            _cpu[label] += _tt() - t0
            _calls[label] += 1

    return wrapped


def _key(handle) -> str:
    cb = handle._callback
    owner = getattr(cb, "__self__", None)
    if isinstance(owner, asyncio.Task):
        coro = owner.get_coro()
        return "task " + getattr(coro, "__qualname__", type(coro).__name__)
    return "callback " + (getattr(cb, "__qualname__", None) or type(cb).__name__)


def _install_loop() -> None:
    run = asyncio.events.Handle._run

    def handle_run(self):
        t0 = _tt()
        try:
            return run(self)
        finally:
            k = _key(self)
            _cpu[k] += _tt() - t0
            _calls[k] += 1

    asyncio.events.Handle._run = handle_run
    selectors.EpollSelector.select = _count("loop: select", selectors.EpollSelector.select)
    be = asyncio.base_events.BaseEventLoop
    be._run_once = _count("loop: _run_once (all)", be._run_once)


def _install_parts(pending: list) -> list:
    """Wrap the parts whose module is imported (completely: its class or function is there);
    returns the others."""
    left = []
    for mod, cls, fn in pending:
        m = sys.modules.get(mod)
        owner = None if m is None else (getattr(m, cls, None) if cls else m)
        if owner is None or not hasattr(owner, fn):
            left.append((mod, cls, fn))
            continue
        setattr(owner, fn, _count(f"{cls or mod.rsplit('.', 1)[-1]}.{fn}", getattr(owner, fn)))
    return left


def _run() -> None:
    pending = list(PARTS)
    for n in itertools.count(1):
        time.sleep(0.2)
        if pending and n <= 100:  # what is still missing after 20 s does not exist here
            pending = _install_parts(pending)
        if n % 5 == 0:
            with open(OUT, "a") as fh:  # noqa: PTH123 - a dev tool
                fh.write(json.dumps({"t": time.monotonic(), "cpu": dict(_cpu), "calls": dict(_calls)}) + "\n")


def start() -> None:
    if not OUT:
        return
    importlib.import_module("asyncio.base_events")
    _install_loop()
    threading.Thread(target=_run, name="cpu-counters", daemon=True).start()
