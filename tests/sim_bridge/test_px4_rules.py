"""PX4 command/offboard rules over real UDP (conformance checklist section 9)."""

from __future__ import annotations

import asyncio
import logging
import math

import numpy as np
import pytest
from sbtools import HOLD, NAN, OFFBOARD, RTL, TAKEOFF, M, bridge_config

from sim_bridge import BridgeConfig, SimBridge
from sim_bridge.px4 import Mode, custom_mode_of, mode_from_main_sub

pytestmark = pytest.mark.timeout(120)
HOME_ALT = 488.0


def _cfg(base: int, n: int = 1, scale: float = 5.0, **params) -> BridgeConfig:
    p = {"MIS_TAKEOFF_ALT": 2.0, "MPC_LAND_SPEED": 2.0, "COM_DISARM_LAND": 0.5}
    p.update(params)
    return bridge_config(base, n, time_scale=scale, seed=2, params=p, gps_noise_m=0.0)


def test_custom_mode_table():
    assert custom_mode_of(Mode.AUTO_LOITER) == 50593792
    assert custom_mode_of(Mode.OFFBOARD) == 393216
    assert custom_mode_of(Mode.AUTO_RTL) == 84148224
    assert mode_from_main_sub(4, 0) == Mode.AUTO_MISSION
    assert mode_from_main_sub(4, 99) is None


async def _stream(cl, sysid, make, stop):
    while not stop.is_set():
        cl.send(make())
        await asyncio.sleep(0.04)


async def test_arming_rules_and_takeoff_altitude_semantics(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base, COM_DISARM_PRFLT=2.0)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        assert (await cl.command(1, 400, 2)).result == 3  # p1 neither 0 nor 1: UNSUPPORTED
        assert (await cl.command(1, 400, 1)).result == 0
        # preflight auto-disarm after COM_DISARM_PRFLT without takeoff
        await cl.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & 128, timeout_s=5)
        await cl.wait_statustext("Disarmed by auto preflight disarming")
        # takeoff while disarmed switches the mode; arming then takes off; p7 is AMSL
        assert (await cl.command(1, 22, NAN, 0, 0, NAN, NAN, NAN, HOME_ALT + 4.0)).result == 0
        await cl.wait_mode(1, TAKEOFF, 3)
        assert (await cl.command(1, 400, 1)).result == 0
        await cl.wait_mode(1, HOLD, 20)
        assert bridge.truth().pos_enu_m[0, 2] == pytest.approx(4.0, abs=0.2)
        # disarm in the air without force: TEMPORARILY_REJECTED
        assert (await cl.command(1, 400, 0)).result == 1
        # "already higher than takeoff altitude"
        assert (await cl.command(1, 22, NAN, 0, 0, NAN, NAN, NAN, NAN)).result == 0
        await cl.wait_mode(1, HOLD, 10)
        await cl.wait_statustext("Already higher than takeoff altitude")
        # kill = forced disarm in flight: motors stop, vehicle falls
        assert (await cl.command(1, 400, 0, 21196)).result == 0
        # PX4's land detector says landed as soon as it is disarmed, still falling or not
        await cl.wait_type("EXTENDED_SYS_STATE", landed_state=1)
        assert bridge.truth().pos_enu_m[0, 2] > 1.0
        async with asyncio.timeout(5):
            while bridge.truth().pos_enu_m[0, 2] > 0.0:
                await asyncio.sleep(0.01)
        assert not bridge.truth().armed[0]


async def test_estimator_status_flags_as_px4_reports_them(ports, raw_client_factory):
    """ESTIMATOR_STATUS.flags as real PX4 v1.16 (SIH) reports them (docs/sim_bridge.md): 0x3ff on
    the ground at rest with GNSS fused (EKF2 sets CONST_POS_MODE at rest, GNSS or not), 0x37f in
    the air, 0x65 in the air without GNSS (no horizontal velocity, position or aiding), 0xe5 at
    rest without GNSS. (Before: 0x33f with GNSS anywhere, 0xa5 without it.)"""
    base = ports(1)
    async with SimBridge(_cfg(base)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        await cl.wait_type("ESTIMATOR_STATUS", flags=0x3FF)
        bridge.set_fault(0, gps="lost")
        await cl.wait_type("ESTIMATOR_STATUS", flags=0xE5)
        bridge.set_fault(0, gps="ok")
        await cl.wait_type("ESTIMATOR_STATUS", flags=0x3FF)
        assert (await cl.command(1, 22, NAN, 0, 0, NAN, NAN, NAN, HOME_ALT + 3.0)).result == 0
        assert (await cl.command(1, 400, 1)).result == 0
        await cl.wait_mode(1, HOLD, 20)
        await cl.wait_type("ESTIMATOR_STATUS", flags=0x37F)
        bridge.set_fault(0, gps="lost")
        await cl.wait_type("ESTIMATOR_STATUS", flags=0x65)


async def test_arm_in_offboard_needs_stream_and_flight_termination(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        assert (await cl.command(1, 185, 1)).result == 2  # DO_FLIGHTTERMINATION disarmed: DENIED
        stop = asyncio.Event()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(_stream(cl, 1, lambda: cl.velocity_setpoint(1, 0, 0, -0.5), stop))
            await asyncio.sleep(0.2)
            cl.send(M.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
            await cl.wait_mode(1, OFFBOARD, 3)
            stop.set()
        await asyncio.sleep(
            0.4
        )  # > COM_OF_LOSS_T simulated: stream gone, still OFFBOARD (disarmed)
        assert bridge.commanders[0].mode == Mode.OFFBOARD
        assert (await cl.command(1, 400, 1)).result == 1
        await cl.wait_statustext("Arming denied: Resolve system health failures first")
        # with a stream, arming in OFFBOARD works and the vehicle climbs at the commanded rate
        stop = asyncio.Event()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(_stream(cl, 1, lambda: cl.velocity_setpoint(1, 0, 0, -1.0), stop))
            await asyncio.sleep(0.2)
            assert (await cl.command(1, 400, 1)).result == 0
            await asyncio.sleep(0.6)
            assert bridge.truth().vel_enu_m_s[0, 2] == pytest.approx(1.0, abs=0.15)
            assert (await cl.command(1, 185, 1)).result == 0  # termination in flight
            stop.set()
        hb = await cl.heartbeat_of(1)
        assert hb.system_status == 8 and not hb.base_mode & 128
        async with asyncio.timeout(5):
            while bridge.truth().pos_enu_m[0, 2] > 0.0:
                await asyncio.sleep(0.01)


@pytest.mark.parametrize(
    "mask,frame,fields,expect",
    [
        (3527, 1, {"vx": 1.0}, "vel_n"),  # velocity only
        (2503, 1, {"vx": 1.0, "yaw": math.pi / 2}, "vel_n_yaw"),  # MAVSDK set_velocity_ned
        (1479, 8, {"vx": 1.0, "yaw_rate": 0.0}, "vel_body"),  # MAVSDK set_velocity_body
        (2552, 1, {"x": 3.0, "y": 0.0, "z": -2.0}, "pos"),  # MAVSDK set_position_ned
        (2496, 1, {"x": 3.0, "y": 0.0, "z": -2.0, "vx": 0.0}, "pos"),  # position + velocity
    ],
)
async def test_offboard_type_masks_and_frames(
    ports, raw_client_factory, mask, frame, fields, expect
):
    base = ports(1)
    async with SimBridge(_cfg(base)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        assert (await cl.command(1, 400, 1)).result == 0
        assert (await cl.command(1, 22, NAN, 0, 0, NAN, NAN, NAN, NAN)).result == 0
        await cl.wait_mode(1, HOLD, 10)
        c = bridge.commanders[0]
        yaw0 = float(bridge.dyn.state.yaw_rad[0])
        vals = {
            "x": 0.0,
            "y": 0.0,
            "z": 0.0,
            "vx": 0.0,
            "vy": 0.0,
            "vz": 0.0,
            "yaw": 0.0,
            "yaw_rate": 0.0,
        }
        vals.update(fields)

        def mk():
            return M.MAVLink_set_position_target_local_ned_message(
                0,
                1,
                1,
                frame,
                mask,
                vals["x"],
                vals["y"],
                vals["z"],
                vals["vx"],
                vals["vy"],
                vals["vz"],
                0,
                0,
                0,
                vals["yaw"],
                vals["yaw_rate"],
            )

        stop = asyncio.Event()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(_stream(cl, 1, mk, stop))
            await asyncio.sleep(0.2)
            cl.send(M.MAVLink_command_long_message(1, 1, 176, 0, 129, 6, 0, 0, 0, 0, 0))
            await cl.wait_mode(1, OFFBOARD, 3)
            await asyncio.sleep(2.0)  # ~10 s simulated
            t = bridge.truth()
            stop.set()
        lpn_n = t.pos_enu_m[0, 1] - c.geo.spawn_ned_m[0]
        if expect.startswith("vel"):
            assert t.vel_enu_m_s[0, 1] == pytest.approx(
                0.9, abs=0.15
            )  # north ~ 1 m/s (PX4-like lag)
        if expect == "vel_n_yaw":
            assert float(bridge.dyn.state.yaw_rad[0]) == pytest.approx(math.pi / 2, abs=0.05)
        if expect == "vel_body":
            assert yaw0 == pytest.approx(0.0, abs=1e-6)  # body x = north at yaw 0
        if expect == "pos":
            assert lpn_n == pytest.approx(3.0, abs=0.2) and t.pos_enu_m[0, 2] == pytest.approx(
                2.0, abs=0.2
            )


async def test_invalid_setpoints_are_not_proof_of_life(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        bad = [
            M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 7, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
            ),  # frame 7
            M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 0xFFF, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
            ),  # all ignored
            M.MAVLink_set_position_target_local_ned_message(
                0, 9, 1, 1, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
            ),  # other sys
            M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 0xE3F, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0
            ),  # FORCE+accel
        ]
        for _ in range(10):
            for m in bad:
                cl.send(m)
            await asyncio.sleep(0.02)
        assert not bridge.commanders[0].offboard_available(bridge.clock_now())
        cl.send(M.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
        await cl.wait_type("COMMAND_ACK", command=176, result=0)
        assert (await cl.wait_type("COMMAND_ACK", command=176)).result == 1


async def test_rtl_climbs_returns_lands_disarms(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base, scale=8.0, RTL_RETURN_ALT=5.0)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        assert (await cl.command(1, 400, 1)).result == 0
        assert (await cl.command(1, 22, NAN, 0, 0, NAN, NAN, NAN, NAN)).result == 0
        await cl.wait_mode(1, HOLD, 10)
        # DO_REPOSITION (COMMAND_INT, p2 bit 0) 20 m north of home at 3 m
        lat, lon = bridge.truth().lat_deg[0], bridge.truth().lon_deg[0]
        dlat = 20.0 / 111195.0
        cl.send(
            M.MAVLink_command_int_message(
                1,
                1,
                0,
                192,
                0,
                0,
                -1,
                1,
                0,
                NAN,
                int((lat + dlat) * 1e7),
                int(lon * 1e7),
                HOME_ALT + 3.0,
            )
        )
        assert (await cl.wait_type("COMMAND_ACK", command=192)).result == 0
        async with asyncio.timeout(10):
            while bridge.truth().pos_enu_m[0, 1] < 19.0:
                await asyncio.sleep(0.02)
        cl.send(
            M.MAVLink_command_int_message(1, 1, 0, 192, 0, 0, -1, 0, 0, NAN, 0, 0, 0)
        )  # no flag: UNSUPPORTED
        assert (await cl.wait_type("COMMAND_ACK", command=192)).result == 3
        max_alt = 0.0
        assert (await cl.command(1, 20)).result == 0
        await cl.wait_mode(1, RTL, 3)
        async with asyncio.timeout(20):
            while bridge.truth().armed[0]:
                max_alt = max(max_alt, bridge.truth().pos_enu_m[0, 2])
                await asyncio.sleep(0.01)
        t = bridge.truth()
        assert max_alt == pytest.approx(5.0, abs=0.4)
        assert np.hypot(*t.pos_enu_m[0, :2]) < 0.6 and t.pos_enu_m[0, 2] == 0.0
        await cl.wait_statustext("Disarmed by landing")


async def test_routing_malformed_and_out_of_order_never_crash(ports, raw_client_factory, caplog):
    base = ports(2)
    async with SimBridge(_cfg(base, n=2)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        # wrong target system / component and broadcast: silently ignored (no ACK)
        cl.send(M.MAVLink_command_long_message(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        cl.send(M.MAVLink_command_long_message(1, 5, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        cl.send(M.MAVLink_command_long_message(0, 0, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        msgs = await cl.drain(0.3)
        assert not [m for m in msgs if m.get_type() == "COMMAND_ACK"]
        assert not bridge.truth().armed.any()
        # 520 is accepted with target_system 0
        cl.send(M.MAVLink_command_long_message(0, 0, 520, 0, 1, 0, 0, 0, 0, 0, 0))
        assert (await cl.wait_type("COMMAND_ACK", command=520)).result == 0
        # unknown command addressed to us: UNSUPPORTED, never silent
        assert (await cl.command(1, 31337)).result == 3
        # garbage: random bytes, truncated frames, bad CRC, MAVLink 1 junk, empty
        rng = np.random.default_rng(0)
        good = M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(cl.mav)
        for k in range(200):
            cl.send_raw(rng.bytes(int(rng.integers(1, 300))))
        cl.send_raw(good[:7])
        cl.send_raw(b"")
        bad = bytearray(good)
        bad[12] ^= 0x55
        cl.send_raw(bytes(bad))
        cl.send_raw(b"\xfe\x09" + bytes(20))
        # NaN / inf everywhere in a command and a setpoint
        cl.send(M.MAVLink_command_long_message(1, 1, 22, 0, *([math.inf] * 7)))
        cl.send(M.MAVLink_command_long_message(1, 1, 176, 0, NAN, NAN, NAN, NAN, NAN, NAN, NAN))
        cl.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0, *([NAN] * 11)))
        # out of order: land / RTL / offboard before arming, disarm when disarmed
        assert (await cl.command(1, 21)).result == 0  # PX4 accepts the mode switch on the ground
        assert (await cl.command(1, 400, 0)).result == 0
        await asyncio.sleep(0.3)
        assert np.allclose(bridge.truth().pos_enu_m[:, 2], 0.0)
        # still fully alive and answering
        assert (await cl.command(1, 176, 1, 4, 3)).result == 0
        assert (await cl.command(1, 400, 1)).result == 0
        hb = await cl.wait(lambda m: m.get_type() == "HEARTBEAT" and m.base_mode & 128, timeout_s=3)
        assert hb.custom_mode == HOLD
        errors = [
            r
            for r in caplog.records
            if r.levelno >= logging.ERROR and r.name.startswith("sim_bridge")
        ]
        assert errors == []  # no handler blew up (they log.exception instead of crashing)
