"""Fault injection changes what a client sees, deterministically."""

from __future__ import annotations

import asyncio
import json
import socket

import numpy as np
import pytest
from sbtools import HOLD, LAND, NAN, OFFBOARD, M, bridge_config, rate_hz

from sim_bridge import BridgeConfig, FaultError, SimBridge
from sim_bridge.faults import FaultyChannel, load_fault_script

pytestmark = pytest.mark.timeout(120)


def _cfg(base: int, n: int = 2, scale: float = 1.0, **kw) -> BridgeConfig:
    params = {"MIS_TAKEOFF_ALT": 3.0}
    params.update(kw.pop("params", {}))
    return bridge_config(base, n, time_scale=scale, seed=11, params=params, **kw)


# ---------------------------------------------------------------------------- the wrapper itself
def test_faulty_channel_loss_ratio_is_seeded_and_within_tolerance():
    def run(seed):
        got = []
        ch = FaultyChannel(got.append, np.random.default_rng(seed), lambda: 0.0)
        ch.loss = 0.3
        for k in range(20000):
            ch.send(k)
        return got, ch

    a, ch = run(1)
    b, _ = run(1)
    c, _ = run(2)
    assert a == b and a != c
    assert 1 - len(a) / 20000 == pytest.approx(0.3, abs=0.015)
    assert ch.dropped + ch.sent == 20000


def test_faulty_channel_delay_and_cut():
    now = [0.0]
    got = []
    ch = FaultyChannel(got.append, np.random.default_rng(0), lambda: now[0])
    ch.delay_s = 0.5
    ch.send("a")
    now[0] = 0.2
    ch.send("b")
    ch.pump(0.49)
    assert got == []
    ch.pump(0.5)
    assert got == ["a"]
    ch.pump(0.7)
    assert got == ["a", "b"]
    ch.cut = True
    ch.send("c")
    ch.pump(10.0)
    assert got == ["a", "b"]


# ---------------------------------------------------------------------------- over UDP
async def test_api_loss_ratio_seen_by_client_and_other_vehicle_unaffected(
    ports, raw_client_factory
):
    base = ports(2)
    async with SimBridge(_cfg(base)) as bridge:
        c0, c1 = raw_client_factory(base), raw_client_factory(base + 1)
        await c0.heartbeat_of(1)
        await c1.heartbeat_of(2)
        bridge.set_fault(0, api_loss=0.5)
        await asyncio.gather(c0.drain(0.05), c1.drain(0.05))
        m0, m1 = await asyncio.gather(c0.drain(3.0), c1.drain(3.0))  # same window for both

        def gpi(msgs):
            return sum(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs)

        # vehicle 1 (no fault) is the reference: same streams, same ticks, same host load
        assert gpi(m1) > 60
        assert gpi(m0) / gpi(m1) == pytest.approx(0.5, abs=0.12)
        assert rate_hz(m1, "GLOBAL_POSITION_INT") == pytest.approx(50.0, rel=0.3)
        assert bridge.api_links[0].tx.dropped > 0 and bridge.api_links[1].tx.dropped == 0
        bridge.set_fault(0, api_loss=0.0)
        await asyncio.gather(c0.drain(0.05), c1.drain(0.05))
        m0, m1 = await asyncio.gather(c0.drain(1.0), c1.drain(1.0))
        assert gpi(m0) / gpi(m1) == pytest.approx(1.0, abs=0.1)


async def _ping_rtt(cl, seq: int, clock) -> float:
    """Round trip in simulated seconds (the delay fault is in simulated time)."""
    t0 = clock()
    cl.send(M.MAVLink_ping_message(seq, seq, 0, 0))
    await cl.wait(lambda m: m.get_type() == "PING" and m.seq == seq, timeout_s=5)
    return clock() - t0


async def test_api_delay_shows_in_round_trip(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base, n=1)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        assert await _ping_rtt(cl, 1, bridge.clock_now) < 0.1
        bridge.set_fault(0, api_delay_s=0.25)  # each direction
        rtt = await _ping_rtt(cl, 2, bridge.clock_now)
        assert 0.49 <= rtt <= 0.65
        bridge.set_fault(0, api_delay_s=0.0)
        await asyncio.sleep(0.3)
        assert await _ping_rtt(cl, 3, bridge.clock_now) < 0.1


async def _airborne(cl, sysid: int = 1):
    assert (await cl.command(sysid, 400, 1)).result == 0
    assert (await cl.command(sysid, 22, NAN, 0, 0, NAN, NAN, NAN, NAN)).result == 0
    await cl.wait_mode(sysid, HOLD, 20)


async def test_setpoint_only_loss_triggers_offboard_failsafe_while_link_is_fine(
    ports, raw_client_factory
):
    base = ports(1)
    async with SimBridge(
        _cfg(base, n=1, scale=4.0, params={"COM_OBL_RC_ACT": 4})
    ) as bridge:  # 4 = Land
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        await _airborne(cl)
        stop = asyncio.Event()

        async def stream():
            while not stop.is_set():
                cl.send(cl.velocity_setpoint(1, 0, 0, 0))
                await asyncio.sleep(0.05)

        async with asyncio.TaskGroup() as tg:
            tg.create_task(stream())
            await asyncio.sleep(0.4)
            cl.send(M.MAVLink_command_long_message(1, 1, 176, 0, 129, 6, 0, 0, 0, 0, 0))
            await cl.wait_mode(1, OFFBOARD, 5)
            bridge.set_fault(0, setpoint_loss=1.0)
            await cl.wait_mode(1, LAND, 5)  # COM_OBL_RC_ACT = 4
            assert (await cl.command(1, 511, 33, 100000)).result == 0  # commands still pass
            stop.set()
        await cl.wait_statustext("Failsafe activated")


async def test_gps_loss_and_degradation(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base, n=1, scale=2.0)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        bridge.set_fault(0, gps="degraded")
        raw = await cl.wait(lambda m: m.get_type() == "GPS_RAW_INT" and m.fix_type != 3)
        assert raw.fix_type == 2 and raw.eph > 100
        bridge.set_fault(0, gps="lost")
        st = await cl.wait(
            lambda m: m.get_type() == "SYS_STATUS" and not m.onboard_control_sensors_health & 0x20
        )
        assert not st.onboard_control_sensors_health & 0x10000000  # not armable
        assert st.onboard_control_sensors_present & 0x20
        raw = await cl.wait(lambda m: m.get_type() == "GPS_RAW_INT" and m.fix_type < 2)
        assert raw.fix_type == 0
        await cl.drain(0.1)
        msgs = await cl.drain(0.5)
        assert not [
            m for m in msgs if m.get_type() in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED")
        ]
        ack = await cl.command(1, 400, 1)
        assert ack.result == 1  # TEMPORARILY_REJECTED
        await cl.wait_statustext("Preflight Fail")
        bridge.set_fault(0, gps="ok")
        await cl.wait_type("GLOBAL_POSITION_INT")
        await _airborne(cl)
        bridge.set_fault(0, gps="lost")  # in the air: position failsafe -> descend (AUTO.LAND)
        await cl.wait_mode(1, LAND, 5)


async def test_motor_failure_falls_and_goes_silent(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base, n=1, scale=3.0)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        await _airborne(cl)
        assert bridge.truth().pos_enu_m[0, 2] > 2.5
        bridge.set_fault(0, motor_failure=True)
        await cl.drain(0.1)
        async with asyncio.timeout(5):
            while bridge.truth().pos_enu_m[0, 2] > 0.0:
                await asyncio.sleep(0.02)
        cl.send(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        msgs = await cl.drain(0.5)
        assert msgs == []
        assert bridge.truth().motor_failed[0]


async def test_link_cut_and_restore(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base, n=1)) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        bridge.set_fault(0, link_cut=True)
        await cl.drain(0.1)
        cl.send(M.MAVLink_ping_message(5, 5, 0, 0))
        assert await cl.drain(0.6) == []
        bridge.set_fault(0, link_cut=False)
        await cl.heartbeat_of(1, timeout_s=3)


async def test_battery_failsafe(ports, raw_client_factory):
    base = ports(1)
    async with SimBridge(_cfg(base, n=1, scale=3.0, params={"COM_LOW_BAT_ACT": 2})) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        await _airborne(cl)
        bridge.set_fault(0, battery=0.06)  # below BAT_CRIT_THR
        await cl.wait_mode(1, LAND, 5)
        bat = await cl.wait_type("BATTERY_STATUS", timeout_s=5)
        assert bat.battery_remaining <= 6
        await cl.wait_statustext("Critical battery")


async def test_fault_script_file_drives_faults_by_time(ports, raw_client_factory, tmp_path):
    f = tmp_path / "faults.toml"
    f.write_text(
        "[[event]]\nt = 1.5\nvehicles = [0]\nlink_cut = true\n\n"
        '[[event]]\nt = 3.0\nvehicles = "all"\nlink_cut = false\ngps = "degraded"\n'
    )
    base = ports(1)
    async with SimBridge(_cfg(base, n=1, faults_file=str(f))) as bridge:
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        async with asyncio.timeout(3):
            while bridge.clock_now() < 1.6:
                await asyncio.sleep(0.02)
        await cl.drain(0.05)
        assert await cl.drain(0.5) == []  # cut from t = 1.5 to 3.0
        raw = await cl.wait_type("GPS_RAW_INT", timeout_s=3)
        assert raw.fix_type == 2 and bridge.clock_now() >= 3.0


def test_fault_file_errors_name_file_and_key(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"event": [{"t": 1, "vehicles": [0], "api_los": 0.3}]}))
    with pytest.raises(FaultError, match=r"bad\.json.*api_los"):
        load_fault_script(bad, 2)
    bad.write_text(json.dumps({"event": [{"t": 1, "vehicles": [5], "api_loss": 0.3}]}))
    with pytest.raises(FaultError, match="out of range"):
        load_fault_script(bad, 2)
    bad.write_text(json.dumps({"event": [{"t": 1, "api_loss": 1.5}]}))
    with pytest.raises(FaultError, match=r"api_loss must be in \[0, 1\]"):
        load_fault_script(bad, 2)
    with pytest.raises(FaultError, match="cannot read"):
        load_fault_script(tmp_path / "missing.toml", 2)
    (tmp_path / "x.toml").write_text("[[event]\n")
    with pytest.raises(FaultError, match="cannot parse"):
        load_fault_script(tmp_path / "x.toml", 2)


async def _udp_json(sock: socket.socket, port: int, payload: bytes) -> dict:
    loop = asyncio.get_running_loop()
    await loop.sock_sendto(sock, payload, ("127.0.0.1", port))
    async with asyncio.timeout(3):
        return json.loads(await loop.sock_recv(sock, 65535))


async def test_runtime_fault_control_over_truth_socket(ports):
    base = ports(2)
    async with SimBridge(_cfg(base, n=2)) as bridge:
        port = bridge.truth_server.local_port
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        try:
            reply = await _udp_json(
                s,
                port,
                json.dumps({"cmd": "fault", "vehicles": [1], "set": {"gps": "lost"}}).encode(),
            )
            assert reply["ok"] and bridge.faults[1].gps == "lost" and bridge.faults[0].gps == "ok"
            reply = await _udp_json(
                s,
                port,
                json.dumps({"cmd": "fault", "vehicles": "all", "set": {"nonsense": 1}}).encode(),
            )
            assert not reply["ok"] and "nonsense" in reply["error"]
            assert not (await _udp_json(s, port, b"\xff not json"))["ok"]
            assert not (await _udp_json(s, port, b'{"cmd": "fault", "vehicles": [7]}'))["ok"]
        finally:
            s.close()
