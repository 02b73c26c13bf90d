"""`flockctl preflight` against a real PX4 v1.16 SITL vehicle (SIH): PASS on the ground at rest
with GNSS fused (EKF2 then reports ESTIMATOR_STATUS.flags 0x3ff, constant-position bit included),
FAIL with its GNSS lost (no horizontal aiding: 0xe5).

How the GNSS is lost: PX4's own failure injection (SYS_FAILURE_EN = 1, MAV_CMD_INJECT_FAILURE
FAILURE_UNIT_SENSOR_GPS / FAILURE_TYPE_OFF) is tried first, but the v1.16 SIH build has no
handler for it: no COMMAND_ACK on either link and the GNSS keeps being fused. What this SITL
offers instead is its simulated receiver's own parameter: SIM_GPS_USED below 4 makes
``sensor_gps_sim`` report no fix, and EKF2 drops the GNSS about 6 s later (docs/field.md).

Needs FLOCKCTL_PX4_BUILD (``.ci/run`` sets it from the shared build); skipped where unset.
Zenoh runs for real on loopback, without multicast."""

from __future__ import annotations

import asyncio
import time
from dataclasses import replace

import numpy as np
import pytest

from flockctl.agent import load_agent_config
from flockctl.autopilot import open_link
from flockctl.ports import free_tcp_port as _free_tcp_port
from flockctl.preflight import EKF_CONST_POS, EKF_PRED_POS_ABS, Level, run_preflight
from flockctl.sitl.px4 import Px4Error, Px4Fleet, Px4Truth, homes_from_spawn
from flockctl.transport import ZenohBus, ZenohConfig

pytestmark = [pytest.mark.px4, pytest.mark.timeout(180)]


def _cfg():
    cfg = load_agent_config(None)
    return cfg.with_(preflight=replace(cfg.preflight, listen_s=1.0, telemetry_timeout_s=10.0))


async def _preflight(cfg, link):
    zc = ZenohConfig(mode="peer", multicast_scouting=False, listen=(f"tcp/127.0.0.1:{_free_tcp_port()}",))
    return await run_preflight(
        cfg, link, 1, chrony=lambda: None,
        bus_factory=lambda: ZenohBus(cfg.swarm.name, None, cfg.swarm.datum, config=zc, dims=3))


def _items(report, level):
    return {c.item: c.detail for c in report.checks if c.level is level}


async def _wait_flags(link, pred, timeout_s: float) -> int:
    deadline = time.monotonic() + timeout_s
    while True:
        flags = link.telemetry().ekf_flags
        if flags is not None and pred(flags):
            return flags
        if time.monotonic() > deadline:
            raise AssertionError(f"ESTIMATOR_STATUS.flags {flags if flags is None else hex(flags)} "
                                 f"after {timeout_s:g} s")
        await asyncio.sleep(0.2)


async def _inject_gps_off(truth, link) -> str:
    """PX4's failure injection where the build has it, else SIM_GPS_USED = 0; says which."""
    try:
        if await truth.inject_failure(0, "gps", "off", timeout_s=2.0) == 0:
            return "MAV_CMD_INJECT_FAILURE"
    except Px4Error:  # v1.16 SIH: no handler, no COMMAND_ACK
        pass
    await link.set_param("SIM_GPS_USED", 0)
    return "SIM_GPS_USED = 0"


@pytest.fixture
async def px4_vehicle(px4_build, tmp_path):
    """One real PX4 SIH vehicle at the swarm datum, its SIH link and a connected pymavlink link."""
    cfg = _cfg()
    fleet = Px4Fleet(px4_build, homes_from_spawn(np.zeros((1, 2)), cfg.swarm.datum), tmp_path,
                     params={"SYS_FAILURE_EN": 1})
    async with fleet, Px4Truth(1, cfg.swarm.datum) as truth, \
            open_link(fleet.api_url(0), "pymavlink") as link:
        await link.connect(timeout_s=20.0)
        yield cfg, truth, link


async def test_px4_on_the_ground_at_rest_passes(px4_vehicle):
    """EKF2 sets CONST_POS_MODE at rest with GNSS fused (0x3ff): the EKF check passes."""
    cfg, _, link = px4_vehicle
    flags = await _wait_flags(link, lambda f: f & EKF_PRED_POS_ABS, 20.0)
    report = await _preflight(cfg, link)
    assert report.ok and report.exit_code() == 0, report.lines()
    assert flags & EKF_CONST_POS, hex(flags)  # the case that grounded every vehicle before
    passed = _items(report, Level.PASS)
    assert "at rest" in passed["ekf"] and "healthy" in passed["ekf"], report.lines()
    assert passed["autopilot"].startswith("PX4 v1.16")


async def test_px4_with_its_gnss_lost_fails(px4_vehicle):
    """GNSS lost at rest (SIM_GPS_USED = 0 on v1.16 SIH, see the module docstring): EKF2 falls
    back to its constant (fake) position, 0xe5, accuracy 0.01-0.02 m, 6-10 s later; the EKF
    check fails on the missing horizontal aiding, the GNSS checks on the missing fix."""
    cfg, truth, link = px4_vehicle
    await _wait_flags(link, lambda f: f & EKF_PRED_POS_ABS, 20.0)
    how = await _inject_gps_off(truth, link)
    flags = await _wait_flags(link, lambda f: not f & EKF_PRED_POS_ABS, 20.0)
    report = await _preflight(cfg, link)
    failed = _items(report, Level.FAIL)
    assert not report.ok and report.exit_code() == 8, (how, report.lines())
    assert "gnss fix" in failed, report.lines()
    # PX4 keeps sending GLOBAL_POSITION_INT (its fake position): the flags are what fail
    assert "constant-position mode, no horizontal aiding" in failed["ekf"], (how, hex(flags), report.lines())
    assert "datum" not in failed, report.lines()
