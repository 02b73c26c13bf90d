"""Shared test configuration: hypothesis profiles (deterministic, CI-sized)."""

import os

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("dev", max_examples=200, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def px4_build():
    """The real PX4 SITL build named by ``FLOCKCTL_PX4_BUILD`` (``.ci/run`` unpacks one and sets
    it); the test is skipped, with the reason, where there is none."""
    from flockctl.errors import ConfigError
    from flockctl.sitl.px4 import Px4Build

    try:
        return Px4Build.from_env()
    except ConfigError as exc:
        pytest.skip(f"real PX4 SITL not available: {exc}")


# ---------------------------------------------------------------- the lockstep clock for tests
#
# ``@pytest.mark.lockstep`` runs an async test on flockctl's virtual clock (LockstepLoop,
# flockctl/sitl/lockstep.py): sim_bridge, the links' UDP and the agents as in real time, but the
# clock jumps to the next timer, so a 20 s flight takes the CPU time it needs and a busy host
# changes nothing. A parameter marked ``realtime`` (the MAVSDK adapter: its own threads, no
# virtual clock) stays on the wall clock. pytest-asyncio creates the test's loop from the factory
# below during the test's setup, after ``pytest_runtest_setup`` has named the test.

_RUNNING: dict[str, pytest.Item] = {}


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    _RUNNING["item"] = item


def _test_loop():
    import asyncio

    item = _RUNNING.get("item")
    if item is not None and item.get_closest_marker("lockstep") and not item.get_closest_marker("realtime"):
        from flockctl.sitl.lockstep import LockstepLoop

        return LockstepLoop()
    return asyncio.new_event_loop()


def pytest_asyncio_loop_factories(config, item):
    return {"loop": _test_loop}


# ---------------------------------------------------------------- two workers (pytest-xdist)
#
# The lanes may run on pytest-xdist workers (``-n 2 --dist loadgroup``). Real PX4 SITL instances
# bind fixed, machine-wide ports (14540+i offboard, 18570+i and 14550 for the ground station:
# flockctl/sitl/px4.py), so every real-PX4 test is in one group and runs on one worker, one at a
# time; everything else picks free ports and its own Zenoh router.


#: realtime tests whose verdict is a timing on the wall clock (a loop's rate, a latency, the
#: MAVSDK server's threads keeping its stream): ``exclusive``, which ``.ci/run`` runs alone, in
#: one process, after the rest of the realtime lane (on two workers they failed beside a PX4 or a
#: browser flight on the other worker)
_EXCLUSIVE = ("mavsdk", "test_flood_realtime.py", "test_bench_latency.py", "test_logs.py")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("px4"):
            item.add_marker(pytest.mark.xdist_group("px4"))
        if (item.get_closest_marker("realtime") or item.get_closest_marker("px4")) \
                and any(k in item.nodeid for k in _EXCLUSIVE):
            item.add_marker(pytest.mark.exclusive)
