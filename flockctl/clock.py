"""One source of time for the whole stack: the running event loop's.

``monotonic()`` (seconds) and ``now()`` (UNIX seconds) read the running asyncio loop's clock when
that loop is a virtual one - a loop carrying ``unix_offset_s``, i.e. a lockstep run's
(flockctl/sitl/lockstep.py), whose time jumps to its next timer - and the wall's otherwise
(``time.monotonic``, which asyncio's own ``loop.time()`` is, and ``time.time``). Outside a loop
(a thread, a script) they are the wall's. Every default clock of the agent, its links and buses,
security and the ground station is one of these, so code run in a lockstep loop needs no clock
handed to it; a clock passed explicitly still wins.
"""

from __future__ import annotations

import time
from asyncio import events

__all__ = ["monotonic", "now", "now_ns"]

_running_loop = events._get_running_loop  # the C accessor: None outside a running loop


def monotonic() -> float:
    """Monotonic seconds: the virtual loop's time in a lockstep run, else ``time.monotonic()``."""
    loop = _running_loop()
    if loop is not None and getattr(loop, "unix_offset_s", None) is not None:
        return loop.time()
    return time.monotonic()


def now() -> float:
    """UNIX seconds: ``unix_offset_s + loop.time()`` in a lockstep run, else ``time.time()``."""
    loop = _running_loop()
    if loop is not None:
        off = getattr(loop, "unix_offset_s", None)
        if off is not None:
            return off + loop.time()
    return time.time()


def now_ns() -> int:
    """UNIX nanoseconds (as ``now``)."""
    loop = _running_loop()
    if loop is not None and getattr(loop, "unix_offset_s", None) is not None:
        return int(round(now() * 1e9))
    return time.time_ns()
