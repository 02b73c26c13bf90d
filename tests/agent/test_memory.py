"""The heap trimmer that gives a flood's memory back (flockctl/agent/memory.py)."""

from __future__ import annotations

import sys

import pytest

from flockctl.agent.memory import MemoryKeeper, rss_bytes, trim

MB = 2**20


class Process:
    """A resident size that the test moves, and a trim that gives back what is free."""

    def __init__(self, rss: int) -> None:
        self.rss, self.free, self.trims = rss, 0, 0

    def read(self) -> int:
        return self.rss

    def trim(self) -> bool:
        self.trims += 1
        self.rss -= self.free
        self.free = 0
        return True


def test_trims_only_when_grown_and_returns_to_the_floor():
    p = Process(70 * MB)
    k = MemoryKeeper(grow=1.05, rss=p.read, trim=p.trim)
    assert k.step() is None and k.floor == 70 * MB  # the first look sets the floor
    p.rss += 3 * MB  # within 5 %: nothing to do
    assert k.step() is None and p.trims == 0
    p.rss, p.free = 82 * MB, 10 * MB  # a flood: 12 MB more, 10 of it free heap
    assert k.step() == 10 * MB and p.trims == 1 and p.rss == 72 * MB
    assert k.floor == 70 * MB  # back within 5 % of it: the floor holds
    assert k.step() is None and p.trims == 1


def test_the_floor_follows_growth_that_is_the_processs_own():
    """Memory the process uses (tables filled) is not trimmed every period for ever: after
    ``settle`` trims in a row that could not bring it back, the floor moves up to it."""
    p = Process(70 * MB)
    k = MemoryKeeper(grow=1.05, settle=3, rss=p.read, trim=p.trim)
    k.step()
    p.rss = 90 * MB
    for _ in range(3):
        k.step()
    assert p.trims == 3 and k.floor == 90 * MB
    k.step()
    assert p.trims == 3  # no more


def test_no_trim_where_the_platform_has_none():
    p = Process(70 * MB)
    k = MemoryKeeper(rss=p.read, trim=lambda: False)
    k.step()
    p.rss = 100 * MB
    assert k.step() is None and k.floor == 100 * MB
    with pytest.raises(ValueError):
        MemoryKeeper(grow=1.0)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and glibc's malloc_trim are Linux's")
def test_the_real_calls():
    before = rss_bytes()
    assert before is not None and 10 * MB < before < 4096 * MB
    blobs = [bytes(1000) for _ in range(50_000)]  # ~50 MB of small blocks, then freed
    del blobs
    assert trim() is True
    after = rss_bytes()
    assert after is not None and after < before + 40 * MB
