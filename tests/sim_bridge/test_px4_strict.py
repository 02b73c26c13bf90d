"""sim_bridge as strict as PX4 v1.16 where the agent depends on it (raw MAVLink over real UDP).

Each test pins a behaviour where the bridge used to be more lenient than real PX4: a failing
pre-arm check, PX4's geofence failsafe (a mode change nobody on the link asked for) and the
measured descent defaults (see docs/autopilot.md, "Conformance to real PX4 v1.16").
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from sbtools import HOLD, LAND, NAN, OFFBOARD, M, bridge_config

from sim_bridge import BridgeConfig, SimBridge
from sim_bridge.px4 import DEFAULT_PARAMS

pytestmark = pytest.mark.timeout(60)

PREARM = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK
SCALE = 4.0


def _cfg(base: int, **params: float) -> BridgeConfig:
    return bridge_config(base, 1, time_scale=SCALE, seed=5,
                       params={"MIS_TAKEOFF_ALT": 2.0, "COM_DISARM_LAND": 1.0, **params})


async def _stream(cl, vel, stop: asyncio.Event) -> None:
    while not stop.is_set():
        cl.send(cl.velocity_setpoint(1, *vel))
        await asyncio.sleep(0.05 / SCALE * 2)


def test_px4_v116_defaults():
    assert DEFAULT_PARAMS["MPC_Z_VEL_MAX_DN"][0] == 1.0  # PX4 docs: 1 m/s (was 1.5 here)
    assert DEFAULT_PARAMS["GF_ACTION"][0] == 2  # Hold
    assert DEFAULT_PARAMS["GF_MAX_HOR_DIST"][0] == 0.0  # geofence off by default


async def test_failing_prearm_check_clears_prearm_bit_and_refuses_arm(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        st = await cl.wait_type("SYS_STATUS")
        assert st.onboard_control_sensors_health & PREARM
        bridge.set_fault(0, prearm_fail="ekf2 not ready")
        await cl.wait(
            lambda m: (
                m.get_type() == "SYS_STATUS"
                and m.onboard_control_sensors_present & PREARM
                and not m.onboard_control_sensors_health & PREARM
            )
        )
        ack = await cl.command(1, 400, 1, 0)
        assert ack.result == 1  # TEMPORARILY_REJECTED, as PX4 answers failed arming checks
        await cl.wait_statustext("Resolve system health failures first")
        await cl.wait_statustext("ekf2 not ready")
        assert not bridge.truth().armed[0]
        bridge.set_fault(0, prearm_fail="")
        await cl.wait(
            lambda m: m.get_type() == "SYS_STATUS" and m.onboard_control_sensors_health & PREARM
        )
        ack = await cl.command(1, 400, 1, 0)
        assert ack.result == 0 and bridge.truth().armed[0]


@pytest.mark.parametrize("action, mode", [(2, HOLD), (5, LAND)])
async def test_geofence_breach_in_offboard_switches_mode_itself(
    ports, raw_client_factory, action, mode
):
    """GF_MAX_HOR_DIST crossed in OFFBOARD: PX4 leaves OFFBOARD on its own (GF_ACTION)."""
    base = ports(1)
    cfg = _cfg(base, GF_MAX_HOR_DIST=4.0, GF_ACTION=action, COM_OBL_RC_ACT=5)
    async with SimBridge(cfg) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        assert (await cl.command(1, 400, 1, 0)).result == 0
        assert (await cl.command(1, 22, NAN, NAN, NAN, NAN, NAN, NAN, NAN)).result == 0
        await cl.wait_mode(1, HOLD, 10)
        stop = asyncio.Event()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(_stream(cl, (2.0, 0.0, 0.0), stop))
            await asyncio.sleep(0.3)
            cl.send(M.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
            await cl.wait_mode(1, OFFBOARD, 5)
            # the setpoints keep coming: PX4 (not the client) ends OFFBOARD at the fence
            await cl.wait_statustext("Geofence violation", timeout_s=10)
            await cl.wait_mode(1, mode, 5)
            home = bridge.commanders[0].home_ned_m
            p = bridge.truth().pos_enu_m[0]
            d_hor = float(np.hypot(p[1] - home[0], p[0] - home[1]))
            assert 4.0 < d_hor < 6.0
            await asyncio.sleep(0.75)  # 3 s simulated
            c = bridge.commanders[0]
            assert c.mode.value == ("AUTO_LOITER" if action == 2 else "AUTO_LAND") or not c.armed
            # PX4 stops and loiters there: it does not fly back to where the take-off ended
            p = bridge.truth().pos_enu_m[0]
            assert 4.0 < float(np.hypot(p[1] - home[0], p[0] - home[1])) < 7.0
            assert float(np.hypot(*bridge.truth().vel_enu_m_s[0, :2])) < 0.5
            stop.set()
