"""A raw pymavlink client flies vehicle k of N over real UDP, PX4 conformance checklist style."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from sbtools import HOLD, LAND, NAN, OFFBOARD, TAKEOFF, M, bridge_config, rate_hz

from sim_bridge import BridgeConfig, SimBridge

pytestmark = pytest.mark.timeout(120)

SCALE = 4.0  # simulated seconds per wall second


def _cfg(base: int, n: int = 3, **kw) -> BridgeConfig:
    params = {
        "MIS_TAKEOFF_ALT": 2.0,
        "MPC_LAND_SPEED": 1.5,
        "COM_DISARM_LAND": 1.0,
        "COM_OBL_RC_ACT": 0,
    }
    params.update(kw.pop("params", {}))
    return bridge_config(base, n, time_scale=kw.pop("time_scale", SCALE), seed=3, params=params, **kw)


async def _stream(
    client, sysid, vel, stop: asyncio.Event, period_s: float = 0.05, sent_at=None, clock=None
):
    while not stop.is_set():
        client.send(client.velocity_setpoint(sysid, *vel))
        if sent_at is not None:
            sent_at.append(clock())
        await asyncio.sleep(period_s)


async def test_full_flight_with_raw_messages(ports, raw_client_factory):
    base = ports(3)
    k = 1
    sysid = k + 1
    async with SimBridge(_cfg(base)) as bridge:
        cl = raw_client_factory(base + k)
        hb = await cl.heartbeat_of(sysid)
        # identity and PX4 HEARTBEAT encoding (conformance 1)
        assert hb.type == 2 and hb.autopilot == 12 and hb.base_mode & 1
        assert hb.custom_mode == HOLD and hb.system_status == 3 and not hb.base_mode & 128
        assert hb.get_srcComponent() == 1
        st = await cl.wait_type("SYS_STATUS")
        assert (
            st.onboard_control_sensors_health & 0x20 and st.onboard_control_sensors_present & 0x20
        )
        assert st.onboard_control_sensors_health & 0x10000000  # PREARM_CHECK: armable
        assert (await cl.wait_type("EXTENDED_SYS_STATE")).landed_state == 1
        gpi = await cl.wait_type("GLOBAL_POSITION_INT")
        lpn = await cl.wait_type("LOCAL_POSITION_NED")
        assert abs(lpn.x) < 0.5 and abs(lpn.y) < 0.5  # own origin = spawn
        home = await cl.wait_type("HOME_POSITION", timeout_s=8)
        assert abs(home.latitude - gpi.lat) < 100 and abs(home.longitude - gpi.lon) < 100

        # OFFBOARD with no setpoint stream: receiver ACCEPTED, then the commander's TEMPORARILY_REJECTED
        cl.send(M.MAVLink_command_long_message(sysid, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
        a1 = await cl.wait_type("COMMAND_ACK", command=176)
        a2 = await cl.wait_type("COMMAND_ACK", command=176)
        assert (a1.result, a2.result) == (0, 1)
        assert a2.target_system == 255 and a2.target_component == 190
        await cl.wait_statustext("Switching to Offboard is currently not available")
        assert bridge.commanders[k].mode.value == "AUTO_LOITER"

        ack = await cl.command(sysid, 400, 1)
        assert ack.result == 0
        await cl.wait(
            lambda m: (
                m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid and m.base_mode & 128
            )
        )

        ack = await cl.command(
            sysid, 22, 0, 0, 0, NAN, 0, 0, 0
        )  # p7 = 0: clamped to home + MIS_TAKEOFF_ALT
        assert ack.result == 0
        await cl.wait_statustext("Using minimum takeoff altitude: 2.00 m")
        await cl.wait_mode(sysid, TAKEOFF, 5)
        await cl.wait_mode(sysid, HOLD, 15)
        assert bridge.truth().pos_enu_m[k, 2] == pytest.approx(2.0, abs=0.25)
        ext = await cl.wait_type("EXTENDED_SYS_STATE")
        assert ext.landed_state == 2

        # stream velocity setpoints, then OFFBOARD is accepted
        stop = asyncio.Event()
        sent_at: list[float] = []
        async with asyncio.TaskGroup() as tg:
            tg.create_task(
                _stream(cl, sysid, (1.0, 0.0, 0.0), stop, sent_at=sent_at, clock=bridge.clock_now)
            )
            await asyncio.sleep(0.5)
            cl.send(M.MAVLink_command_long_message(sysid, 1, 176, 0, 129, 6, 0, 0, 0, 0, 0))
            await cl.wait_mode(sysid, OFFBOARD, 5)
            n0 = bridge.truth().pos_enu_m[k, 1]
            await asyncio.sleep(1.0)  # ~4 s simulated at 1 m/s north
            assert bridge.truth().pos_enu_m[k, 1] - n0 > 1.5
            assert bridge.truth().vel_enu_m_s[k, 1] > 0.5
            stop.set()
        t_last = sent_at[-1]
        # offboard loss after COM_OF_LOSS_T with the stock COM_OBL_RC_ACT 0 and no RC: as
        # measured on PX4 v1.16 SITL, POSCTL and a ~1 m/s descent (not Hold) down to the ground
        async with asyncio.timeout(5):
            while bridge.commanders[k].mode.value != "POSCTL":
                await asyncio.sleep(0.005)
        dt = bridge.clock_now() - t_last
        assert 0.95 <= dt <= 1.25, dt
        z0 = bridge.truth().pos_enu_m[k, 2]
        assert z0 > 1.5
        assert bridge.commanders[k].system_status == 5  # CRITICAL while the failsafe is active
        await asyncio.sleep(0.15)  # 0.6 s simulated
        assert bridge.truth().vel_enu_m_s[k, 2] < -0.3
        assert bridge.truth().pos_enu_m[k, 2] < z0 - 0.2
        await cl.wait_mode(sysid, 3 << 16, 5)
        await cl.wait_statustext("Failsafe activated")
        await cl.wait(
            lambda m: (
                m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid and not m.base_mode & 128
            ),
            timeout_s=20,
        )
        await cl.wait_statustext("Disarmed by landing")
        assert bridge.truth().pos_enu_m[k, 2] == pytest.approx(0.0, abs=0.01)
        # the other vehicles never moved
        t = bridge.truth()
        assert np.allclose(t.pos_enu_m[[0, 2], 2], 0.0) and not t.armed[[0, 2]].any()


async def test_set_mode_message_and_params(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base, n=1)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        # legacy SET_MODE (QGC): one ACK for DO_SET_MODE from Commander
        cl.send(M.MAVLink_set_mode_message(1, 1, (4 << 16) | (6 << 24)))
        ack = await cl.wait_type("COMMAND_ACK", command=176)
        assert ack.result == 0
        await cl.wait_mode(1, LAND, 5)
        # unknown AUTO sub mode
        cl.send(M.MAVLink_command_long_message(1, 1, 176, 0, 1, 4, 15, 0, 0, 0, 0))
        await cl.wait_type("COMMAND_ACK", command=176, result=0)
        assert (await cl.wait_type("COMMAND_ACK", command=176)).result == 1
        # manual mode without RC
        cl.send(M.MAVLink_command_long_message(1, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0))
        await cl.wait_type("COMMAND_ACK", command=176, result=0)
        assert (await cl.wait_type("COMMAND_ACK", command=176)).result == 1
        await cl.wait_statustext("No manual control input")

        # PARAM protocol: REAL32 by name, INT32 bytewise, set echo, list
        cl.send(M.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
        pv = await cl.wait_type("PARAM_VALUE")
        assert (
            pv.param_id == "MIS_TAKEOFF_ALT"
            and pv.param_value == pytest.approx(2.0)
            and pv.param_type == 9
        )
        cl.send(M.MAVLink_param_request_read_message(1, 1, b"COM_OBL_RC_ACT", -1))
        pv = await cl.wait_type("PARAM_VALUE")
        import struct

        assert pv.param_type == 6 and struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 0
        wire5 = struct.unpack("<f", struct.pack("<i", 5))[0]
        cl.send(M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", wire5, 6))
        pv = await cl.wait_type("PARAM_VALUE")
        assert (
            pv.param_id == "COM_OBL_RC_ACT" and bridge.commanders[0].params["COM_OBL_RC_ACT"] == 5
        )
        cl.send(M.MAVLink_param_request_list_message(1, 1))
        names = set()
        for _ in range(len(bridge.commanders[0].params)):
            pv = await cl.wait_type("PARAM_VALUE")
            names.add(pv.param_id)
            assert pv.param_count == len(bridge.commanders[0].params)
        assert {
            "MIS_TAKEOFF_ALT",
            "COM_OF_LOSS_T",
            "COM_OBL_RC_ACT",
            "NAV_DLL_ACT",
            "MAV_SYS_ID",
        } <= names
        # unknown name: no reply at all (PX4)
        cl.send(M.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))
        got = await cl.drain(0.4)
        assert not [m for m in got if m.get_type() == "PARAM_VALUE"]

        # MISSION_REQUEST_LIST -> MISSION_COUNT 0 per type; PING; TIMESYNC
        for mt in (0, 1, 2):
            cl.send(M.MAVLink_mission_request_list_message(1, 1, mt))
            mc = await cl.wait_type("MISSION_COUNT")
            assert mc.count == 0 and mc.mission_type == mt and mc.target_system == 255
        cl.send(M.MAVLink_ping_message(123456, 7, 0, 0))
        ping = await cl.wait_type("PING")
        assert (ping.time_usec, ping.seq, ping.target_system, ping.target_component) == (
            123456,
            7,
            255,
            190,
        )
        cl.send(M.MAVLink_timesync_message(0, 987654321))
        ts = await cl.wait(lambda m: m.get_type() == "TIMESYNC" and m.ts1 == 987654321)
        assert ts.tc1 > 0


async def test_request_message_and_intervals_per_link(ports, raw_client_factory):
    base = ports(1)
    gcs = ports(1)
    cfg = _cfg(base, n=1, time_scale=1.0)
    cfg = BridgeConfig(**{**cfg.__dict__, "gcs_port": gcs, "gcs_bind_base": 0})
    async with SimBridge(cfg):
        cl = raw_client_factory(base)
        g = raw_client_factory(gcs)
        await cl.heartbeat_of(1)
        await g.heartbeat_of(1)
        cl.send(M.MAVLink_command_long_message(1, 1, 512, 0, 148, NAN, NAN, NAN, NAN, NAN, NAN))
        av = await cl.wait_type("AUTOPILOT_VERSION")  # PX4: the message first, then the ACK
        ack = await cl.wait_type("COMMAND_ACK", command=512)
        assert (
            ack.result == 0 and av.capabilities & (1 << 4) and not av.capabilities & (1 << 5)
        )  # bytewise, no FTP
        assert (await cl.command(1, 512, 242)).result == 0
        assert (await cl.command(1, 512, 397)).result == 2  # COMPONENT_METADATA: DENIED
        assert (await cl.command(1, 520, 1)).result == 0  # legacy capabilities request
        # SET_MESSAGE_INTERVAL on the API link only: GLOBAL_POSITION_INT to 5 Hz, ATTITUDE off
        assert (await cl.command(1, 511, 33, 200000)).result == 0
        assert (await cl.command(1, 511, 30, -1)).result == 0
        assert (await cl.command(1, 511, 9999, 1000)).result == 4  # unknown stream: FAILED
        msgs = await cl.drain(2.0)
        gmsgs = await g.drain(0.1)
        assert rate_hz(msgs, "GLOBAL_POSITION_INT") == pytest.approx(5.0, rel=0.25)
        assert rate_hz(msgs, "ATTITUDE") == 0
        gmsgs = await g.drain(2.0)
        assert rate_hz(gmsgs, "ATTITUDE") == pytest.approx(
            15.0, rel=0.25
        )  # GCS link untouched (NORMAL)
        cl.send(M.MAVLink_command_long_message(1, 1, 510, 0, 33, 0, 0, 0, 0, 0, 0))
        mi = await cl.wait_type("MESSAGE_INTERVAL")
        assert mi.message_id == 33 and mi.interval_us == 200000
        assert (await cl.command(1, 511, 33, 0)).result == 0  # back to default 50 Hz
        msgs = await cl.drain(2.0)
        assert rate_hz(msgs, "GLOBAL_POSITION_INT") == pytest.approx(
            50.0, rel=0.3
        )  # loose: a loaded host drops late ticks


async def test_default_onboard_rates(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base, n=1, time_scale=1.0)):
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        msgs = await cl.drain(4.0)
        for name, hz in {
            "HEARTBEAT": 1,
            "SYS_STATUS": 5,
            "EXTENDED_SYS_STATE": 5,
            "GLOBAL_POSITION_INT": 50,
            "LOCAL_POSITION_NED": 30,
            "ATTITUDE": 100,
            "ATTITUDE_QUATERNION": 50,
            "ALTITUDE": 10,
        }.items():
            got = rate_hz(msgs, name)
            assert got == pytest.approx(hz, rel=0.2, abs=0.6), (name, got)
