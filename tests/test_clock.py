"""One source of time (flockctl/clock.py): the running loop's - the wall's in asyncio's loop and
outside any loop, the virtual one in a lockstep loop - and no wall read inside the law."""

from __future__ import annotations

import ast
import asyncio
import time
from pathlib import Path

import pytest

from flockctl import clock
from flockctl.sitl import lockstep

ROOT = Path(__file__).resolve().parents[1]


def test_outside_a_loop_and_in_asyncios_loop_it_is_the_wall():
    assert abs(clock.now() - time.time()) < 1.0
    assert abs(clock.now_ns() / 1e9 - time.time()) < 1.0

    async def main():
        loop = asyncio.get_running_loop()
        return clock.monotonic() - loop.time(), clock.now() - time.time()

    d_mono, d_wall = asyncio.run(main())
    assert abs(d_mono) < 0.5 and abs(d_wall) < 0.5  # asyncio's loop.time() is time.monotonic()


def test_in_a_lockstep_loop_it_is_the_virtual_clock():
    async def main():
        loop = asyncio.get_running_loop()
        t0 = (clock.monotonic(), clock.now(), clock.now_ns())
        await asyncio.sleep(250.0)  # no wall time spent
        return loop.time(), t0, (clock.monotonic(), clock.now(), clock.now_ns())

    loop_t, (m0, w0, n0), (m1, w1, n1) = lockstep.run(main())
    assert m0 == 0.0 and w0 == lockstep.T0_UNIX_S and n0 == int(lockstep.T0_UNIX_S * 1e9)
    assert m1 == loop_t == pytest.approx(250.0) and w1 == pytest.approx(lockstep.T0_UNIX_S + 250.0)
    assert n1 == pytest.approx((lockstep.T0_UNIX_S + 250.0) * 1e9, abs=1e3)


def test_the_defaults_of_agent_link_bus_and_security_follow_the_loop():
    from flockctl.agent.runner import SystemClock
    from flockctl.autopilot import LinkOptions
    from flockctl.frames import Datum
    from flockctl.transport import MemoryBus, MemoryHub

    async def main():
        await asyncio.sleep(42.0)
        bus = MemoryBus(MemoryHub(), "s", 1, Datum(47.0, 8.0, 400.0))
        mono, wall = bus.clocks
        return SystemClock().monotonic(), SystemClock().time(), LinkOptions().clock(), mono(), wall()

    got = lockstep.run(main())
    assert got[0] == got[2] == got[3] == pytest.approx(42.0)
    assert got[1] == got[4] == pytest.approx(lockstep.T0_UNIX_S + 42.0)


#: the law and what it is made of: decisions are pure functions of the time they are handed
PURE = ["flockctl/agent/law.py", "flockctl/agent/navigation.py", "flockctl/agent/safety.py",
        "flockctl/agent/orphans.py", "flockctl/agent/table.py", "flockctl/agent/lifecycle.py",
        *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "flockctl" / "model").glob("*.py"))]
WALL = {"time", "monotonic", "perf_counter", "time_ns", "monotonic_ns"}


@pytest.mark.parametrize("path", PURE)
def test_no_wall_clock_read_inside_the_law(path):
    tree = ast.parse((ROOT / path).read_text())
    reads = [f"{path}:{n.lineno}" for n in ast.walk(tree)
             if isinstance(n, ast.Attribute) and n.attr in WALL
             and isinstance(n.value, ast.Name) and n.value.id == "time"]
    assert not reads, reads
