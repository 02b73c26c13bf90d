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
