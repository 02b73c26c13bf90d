"""The short CI pass of the fuzzers (benchmarks/fuzz_*.py run >= 10^5 cases per target).

Same targets and inputs (benchmarks/fuzz_targets.py), a few hundred derandomized cases each.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import fuzz_targets as ft  # noqa: E402

pytestmark = pytest.mark.timeout(120)

CI = settings(max_examples=300, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module")
def harness(request):
    h = request.param()
    yield h
    h.close()


@CI
@given(ft.payloads())
def test_fuzz_codec_and_trailer(data):
    ft.target_codec(data)


@pytest.mark.parametrize("harness", [ft.BusHarness], indirect=True)
def test_fuzz_bus_receive_path(harness):
    @CI
    @given(st.tuples(ft.keys(), ft.payloads()))
    def case(kd):
        harness.feed(*kd)

    case()


@pytest.mark.parametrize("harness", [ft.ConfigHarness], indirect=True)
def test_fuzz_config_files(harness):
    @settings(CI, max_examples=100)
    @given(ft.config_documents())
    def case(doc):
        harness.feed(doc)

    case()


@pytest.mark.parametrize("harness", [ft.AgentLinkHarness, ft.BridgeHarness], indirect=True,
                         ids=["agent-link", "sim-bridge"])
def test_fuzz_mavlink_inputs(harness):
    @CI
    @given(ft.mavlink_datagrams())
    def case(data):
        harness.feed(data)

    case()


def test_the_seeds_are_valid_and_secure_bus_obeys_an_unmodified_signed_command():
    h = ft.BusHarness()
    try:
        sealed_kill = next(s for s in ft.SEEDS if s[1] == 4 and s[2] & 0x04 and s[2] & 0x01)
        h.buses[2]._handle_raw("flock/alpha/cmd", sealed_kill)
        assert [type(e).__name__ for e in h.buses[2].poll_events()] == ["Command"]
    finally:
        h.close()
