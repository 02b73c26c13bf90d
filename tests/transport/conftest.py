"""Fixtures of the transport tests: ``net`` runs each contract test once per adapter."""

from __future__ import annotations

from collections.abc import AsyncIterator

import pytest

from ._nets import MemoryNet, ZenohNet


@pytest.fixture(params=["memory", "zenoh"])
async def net(request) -> AsyncIterator[MemoryNet | ZenohNet]:
    n: MemoryNet | ZenohNet = MemoryNet() if request.param == "memory" else ZenohNet()
    try:
        yield n
    finally:
        await n.aclose()
