"""sim_bridge test fixtures.

``tests/sim_bridge`` has the same basename as the ``sim_bridge`` package; with pytest's default
import mode ``tests/`` lands on sys.path and would shadow the package with a namespace
package. Put the repository root first so ``import sim_bridge`` is always the real package.
"""

from __future__ import annotations

import pathlib
import sys
from collections.abc import Callable
from typing import Any

_ROOT = str(pathlib.Path(__file__).resolve().parents[2])
_mod = sys.modules.get("sim_bridge")
if _mod is not None and getattr(_mod, "__file__", None) is None:
    del sys.modules["sim_bridge"]
if sys.path[:1] != [_ROOT]:
    sys.path.insert(0, _ROOT)

import pytest
from sbtools import RawClient, free_udp_ports


@pytest.fixture
def ports() -> Callable[[int], int]:
    return free_udp_ports


@pytest.fixture
def raw_client_factory():
    clients: list[RawClient] = []

    def make(port: int, **kw: Any) -> RawClient:
        c = RawClient(port, **kw)
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()
