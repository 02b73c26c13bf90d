"""Giving a flood's memory back to the companion computer.

A flood of refused payloads (forged MACs, 1 MB garbage) allocates and frees millions of short
buffers, in Python and in Zenoh's threads. glibc's allocator keeps the freed pages mapped for
reuse (one heap per thread, never shrunk below its highest allocation in use), so the agent's
resident memory stayed ~10-30 MB above its baseline after the flood ended, for good: on a
companion computer shared with the vision stack, a few floods are an out-of-memory kill.

:class:`MemoryKeeper` watches the process's resident size (``/proc/self/statm``, ~20 us) every
``period_s`` and, when it has grown more than ``grow`` over the size after the last trim, asks
glibc to return the free pages of every heap (``malloc_trim(0)``, a few ms). Nothing is trimmed
while the size holds, and the keeper does nothing where there is no glibc (musl, macOS) or no
``/proc``. Measured with ``benchmarks/bench_flood.py`` (docs/security.md, "Floods").
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import logging
import os
from collections.abc import Callable

__all__ = ["MemoryKeeper", "rss_bytes", "trim"]

log = logging.getLogger(__name__)

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
_TRIM: Callable[[int], int] | None | bool = False  # False: not looked up yet; None: none here


def rss_bytes() -> int | None:
    """This process's resident set size, bytes (None without ``/proc``)."""
    try:
        with open("/proc/self/statm", "rb") as fh:
            return int(fh.read().split()[1]) * _PAGE
    except (OSError, ValueError, IndexError):
        return None


def trim() -> bool:
    """Return the allocator's free pages to the OS (glibc ``malloc_trim(0)``); False where
    there is no such call."""
    global _TRIM
    if _TRIM is False:
        _TRIM = None
        name = ctypes.util.find_library("c")
        try:
            fn = getattr(ctypes.CDLL(name), "malloc_trim") if name else None
        except (OSError, AttributeError):
            fn = None
        if fn is not None:
            fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
            _TRIM = fn
    if _TRIM is None:
        return False
    _TRIM(0)  # type: ignore[operator]
    return True


class MemoryKeeper:
    """Trim the heap when the resident size has grown ``grow`` times over the last trim's.

    ``step()`` is the whole policy (tests call it); ``run()`` calls it every ``period_s``.
    """

    def __init__(self, *, grow: float = 1.05, period_s: float = 5.0, settle: int = 6,
                 rss: Callable[[], int | None] = rss_bytes, trim: Callable[[], bool] = trim) -> None:
        if not grow > 1.0 or not period_s > 0.0 or settle < 1:
            raise ValueError("grow must be > 1, period_s > 0 and settle >= 1")
        self.grow, self.period_s, self.settle = grow, period_s, settle
        self._rss, self._trim = rss, trim
        #: Resident bytes the process returns to (the least seen after a look or a trim).
        self.floor: int | None = None
        self.trims = 0
        self.released = 0  # bytes given back, in all
        self._stuck = 0  # trims in a row that left the process above floor * grow

    def step(self) -> int | None:
        """One look: trims if the process has grown; returns the bytes released (None: no trim).

        The floor only falls, except after ``settle`` trims in a row that could not bring the
        process back under it: that growth is the process's own (tables filled, a larger
        swarm), and the floor moves up to it instead of trimming every period for ever."""
        now = self._rss()
        if now is None:
            return None
        if self.floor is None or now < self.floor:
            self.floor = now
            self._stuck = 0
            return None
        if now <= self.floor * self.grow:
            self._stuck = 0
            return None
        if not self._trim():
            self.floor = now  # nothing to call here: follow the size
            return None
        after = self._rss() or now
        freed = max(0, now - after)
        self.trims += 1
        self.released += freed
        log.info("memory: %.1f MB resident, %.1f MB given back to the OS (floor %.1f MB)",
                 now / 2**20, freed / 2**20, self.floor / 2**20)
        if after > self.floor * self.grow:
            self._stuck += 1
            if self._stuck >= self.settle:
                self.floor, self._stuck = after, 0
        else:
            self._stuck = 0
        return freed

    async def run(self) -> None:
        while True:
            await asyncio.sleep(self.period_s)
            self.step()
