"""An unmodified MAVSDK 4.x client flies vehicle k of N: the same script that works on PX4."""

from __future__ import annotations

import asyncio

import pytest
from sbtools import bridge_config

from sim_bridge import SimBridge

pytestmark = [pytest.mark.timeout(120), pytest.mark.realtime]  # mavsdk_server: wall-clock threads

mavsdk = pytest.importorskip("mavsdk.asyncio")


async def _first(gen, pred=lambda _v: True, timeout_s: float = 15.0):
    async with asyncio.timeout(timeout_s):
        async for value in gen:
            if pred(value):
                return value


async def test_mavsdk_connect_arm_takeoff_offboard_hold_land(ports):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import VelocityNedYaw
    from mavsdk.plugins.telemetry import FlightMode, LandedState

    n, k = 3, 2
    base = ports(n)
    cfg = bridge_config(base, n, time_scale=1.5, seed=5,
                      params={"MIS_TAKEOFF_ALT": 2.5, "MPC_LAND_SPEED": 1.0, "COM_DISARM_LAND": 0.5})
    async with SimBridge(cfg) as bridge:
        mav = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await mav.add_any_connection(f"udpin://127.0.0.1:{base + k}")
            system = await mav.first_autopilot(10.0)
            assert system is not None
            async with asyncio.timeout(10):
                while not await system.is_connected():
                    await asyncio.sleep(0.05)
            assert await system.get_system_id() == k + 1
            tel, action, offboard = (
                TelemetryAsync(system),
                ActionAsync(system),
                OffboardAsync(system),
            )

            health = await _first(
                tel.subscribe_health(), lambda h: h.is_global_position_ok and h.is_armable
            )
            assert health.is_local_position_ok
            pos = await _first(tel.subscribe_position())
            truth = bridge.truth()
            assert pos.latitude_deg == pytest.approx(truth.lat_deg[k], abs=2e-6)
            assert pos.longitude_deg == pytest.approx(truth.lon_deg[k], abs=2e-6)
            assert await _first(tel.subscribe_flight_mode()) == FlightMode.HOLD

            await action.arm()
            assert await _first(tel.subscribe_armed(), bool)
            await action.takeoff()
            await _first(tel.subscribe_in_air(), bool)
            await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 20)
            assert bridge.truth().pos_enu_m[k, 2] == pytest.approx(2.5, abs=0.3)

            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await offboard.start()
            await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5)
            e0 = bridge.truth().pos_enu_m[k, 0]
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.5, 0.0, 90.0))  # east
            await asyncio.sleep(2.0)
            t = bridge.truth()
            assert t.pos_enu_m[k, 0] - e0 > 1.5 and t.vel_enu_m_s[k, 0] > 0.8
            pv = await _first(tel.subscribe_position_velocity_ned())
            assert pv.velocity.east_m_s > 0.8
            await offboard.stop()
            await action.hold()
            await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5)

            await action.land()
            await _first(tel.subscribe_landed_state(), lambda s: s == LandedState.LANDING, 5)
            await _first(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 20)
            await _first(tel.subscribe_armed(), lambda a: not a, 30)
            assert bridge.truth().pos_enu_m[k, 2] == pytest.approx(0.0, abs=0.01)
            assert not bridge.truth().armed.any()
        finally:
            mav.destroy()
