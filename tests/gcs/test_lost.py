"""A dead agent's vehicle at the ground station: the "lost" rule (pure, and in the Monitor in
simulated time), vehicle commands over real UDP against a MAVLink-speaking fake autopilot
(COMMAND_LONG in, COMMAND_ACK out), the JSON API, and the page in headless Chromium (Land
behind a confirmation). The same against sim_bridge and real agents: test_lost_vehicle.py.
"""

from __future__ import annotations

import asyncio
import time

import aiohttp
import pytest
from pymavlink.dialects.v20 import common as mavlink

from flockctl.gcs.monitor import Monitor, MonitorParams, vehicle_status
from flockctl.gcs.station import CommandError, GroundStation, parse_vehicle_command
from flockctl.gcs.telemetry import (
    GCS_COMPID,
    GCS_SYSID,
    VehicleListener,
    battery_from_status,
    battery_from_sys_status,
    gnss_from_raw,
    open_listener,
)
from flockctl.transport import AgentState, Lifecycle, MemberJoined, MemberLeft

from .test_server import DATUM, started, wait_until

T0 = 1_800_000_000.0
HOLD = (4 << 16) | (3 << 24)  # PX4 AUTO.LOITER
OFFBOARD = 6 << 16
LAND = (4 << 16) | (6 << 24)  # PX4 AUTO.LAND


# ------------------------------------------------------------------------------ the rule

@pytest.mark.parametrize("kw, want", [
    # the killed agent's vehicle, hovering in Hold: lost
    ({"agent_heard": True, "agent_left": True, "heartbeat_age_s": 0.4, "armed": True, "in_air": True}, "lost"),
    # armed but no EXTENDED_SYS_STATE heard: armed decides
    ({"agent_heard": True, "agent_left": True, "heartbeat_age_s": 0.4, "armed": True, "in_air": None}, "lost"),
    # disarmed but still reported in the air (a free fall, a wrong land detector): lost
    ({"agent_heard": True, "agent_left": True, "heartbeat_age_s": 0.4, "armed": False, "in_air": True}, "lost"),
    # landed and exited cleanly: its vehicle disarmed on the ground
    ({"agent_heard": True, "agent_left": True, "heartbeat_age_s": 0.4, "armed": False, "in_air": False}, "down"),
    # its agent flies it
    ({"agent_heard": True, "agent_left": False, "heartbeat_age_s": 0.4, "armed": True, "in_air": True}, "agent"),
    # an agent that never started (or that this station never heard): not a member
    ({"agent_heard": False, "agent_left": False, "heartbeat_age_s": 0.4, "armed": True, "in_air": True}, "no agent"),
    # the vehicle itself silent: nothing to command
    ({"agent_heard": True, "agent_left": True, "heartbeat_age_s": 3.5, "armed": True, "in_air": True}, "silent"),
    ({"agent_heard": True, "agent_left": True, "heartbeat_age_s": None, "armed": True, "in_air": True}, "silent"),
])
def test_lost_rule(kw, want):
    assert vehicle_status(timeout_s=3.0, **kw) == want


def hb(mode: int, armed: bool) -> dict:
    from flockctl.autopilot import decode_px4_custom_mode

    return {"mode": decode_px4_custom_mode(mode).name, "armed": armed, "heartbeat": True}


def run(m: Monitor, t_from: float, t_to: float, agents: dict, vehicles: dict) -> float:
    """agents: id -> lifecycle (None = silent); vehicles: sysid -> (custom_mode, armed, in_air).
    Agents publish at 20 Hz, vehicles beat at 1 Hz (EXTENDED_SYS_STATE with it), tick at 10 Hz."""
    t, k = t_from, 0
    while t < t_to:
        for i, life in agents.items():
            if life is not None:
                m.on_event(AgentState(agent_id=i, seq=k, t_s=t, pos_enu_m=(3.0 * i, 0.0, 10.0),
                                      lifecycle=life), t)
        if k % 20 == 0:
            for s, (mode, armed, air) in vehicles.items():
                m.on_vehicle(s, hb(mode, armed), t)
                m.on_vehicle(s, {"in_air": air, "landed_state": "IN_AIR" if air else "ON_GROUND"}, t)
        if k % 2 == 0:
            m.tick(t)
        k += 1
        t += 0.05
    return t


def test_killed_agent_is_lost_with_its_mode_until_its_vehicle_is_down():
    m = Monitor(MonitorParams(stale_s=0.5, expiry_s=1.5))
    for i in range(3):
        m.on_event(MemberJoined(i), T0)
    fly = {0: Lifecycle.FLOCKING, 1: Lifecycle.FLOCKING, 2: Lifecycle.FLOCKING}
    veh = {1: (OFFBOARD, True, True), 2: (OFFBOARD, True, True), 3: (OFFBOARD, True, True)}
    t = run(m, T0, T0 + 3.0, fly, veh)
    assert [m.vehicle_view(s)["status"] for s in (1, 2, 3)] == ["agent"] * 3
    # agent 1 killed: its token goes, its states stop; PX4 holds its vehicle
    m.on_event(MemberLeft(1), t)
    t = run(m, t, t + 1.0, {**fly, 1: None}, {**veh, 2: (HOLD, True, True)})
    assert m.vehicle_view(2)["status"] == "agent"  # stale, not yet left: not lost
    t = run(m, t, t + 10.0, {**fly, 1: None}, {**veh, 2: (HOLD, True, True)})
    snap = m.snapshot()
    v2 = next(v for v in snap["vehicles"] if v["sysid"] == 2)
    assert (v2["status"], v2["lost"], v2["agent"], v2["mode"], v2["armed"], v2["in_air"]) == \
        ("lost", True, 1, "HOLD", True, True)
    assert v2["agent_last_heard_s"] == pytest.approx(11.0, abs=0.2)
    a1 = next(a for a in snap["agents"] if a["id"] == 1)
    assert a1["left"] and a1["lost"] and a1["vehicle_mode"] == "HOLD" and a1["vehicle_in_air"]
    assert not any(a["lost"] for a in snap["agents"] if a["id"] != 1)
    lost = [al for al in snap["alerts"] if al["kind"] == "lost"]
    assert len(lost) == 1 and lost[0]["agent"] == 1 and lost[0]["active"]
    assert "vehicle 2 (agent 1) lost" in lost[0]["text"] and "HOLD" in lost[0]["text"]
    # landed by the operator: down and disarmed -> no longer lost, the alert cleared
    t = run(m, t, t + 3.0, {**fly, 1: None}, {**veh, 2: (LAND, False, False)})
    assert m.vehicle_view(2)["status"] == "down"
    assert not [al for al in m.snapshot()["alerts"] if al["kind"] == "lost" and al["active"]]


def test_clean_landing_and_exit_is_not_lost_and_a_vehicle_without_agent_is_not_a_member():
    m = Monitor(MonitorParams(stale_s=0.5, expiry_s=1.5))
    veh = {1: (OFFBOARD, True, True), 5: (HOLD, True, True)}  # system 5: its agent never started
    t = run(m, T0, T0 + 2.0, {0: Lifecycle.FLOCKING}, veh)
    t = run(m, t, t + 3.0, {0: Lifecycle.LANDED}, {1: (LAND, False, False), 5: veh[5]})
    run(m, t, t + 5.0, {0: None}, {1: (LAND, False, False), 5: veh[5]})  # it exited
    snap = m.snapshot()
    assert snap["agents"][0]["left"] and not snap["agents"][0]["lost"]
    views = {v["sysid"]: v for v in snap["vehicles"]}
    assert views[1]["status"] == "down" and not views[1]["lost"]
    assert views[5]["status"] == "no agent" and not views[5]["lost"] and views[5]["agent"] == 4
    assert [a["id"] for a in snap["agents"]] == [0]  # system 5's agent is not listed as a member
    assert not [al for al in snap["alerts"] if al["kind"] == "lost"]


def test_vehicle_heartbeat_stopping_is_silent_not_lost():
    m = Monitor(MonitorParams(stale_s=0.5, expiry_s=1.5))
    t = run(m, T0, T0 + 2.0, {0: Lifecycle.FLOCKING}, {1: (OFFBOARD, True, True)})
    t = run(m, t, t + 3.0, {0: None}, {1: (HOLD, True, True)})
    assert m.vehicle_view(1)["status"] == "lost"
    m.tick(t + 3.5)  # no heartbeat for > 3 s
    assert m.vehicle_view(1)["status"] == "silent"
    # position telemetry alone is no heartbeat
    m.on_vehicle(1, {"pos_enu_m": [0.0, 0.0, 9.0]}, t + 3.6)
    m.tick(t + 3.7)
    assert m.vehicle_view(1)["status"] == "silent"


@pytest.mark.parametrize("body, ok", [
    ({"kind": "land", "sysid": 2}, ("land", 2)),
    ({"kind": "rtl", "agent": 1}, ("rtl", -2)),
    ({"kind": "hold", "sysid": 2}, None),
    ({"kind": "land"}, None),
    ({"kind": "land", "sysid": 2, "agent": 1}, None),
    ({"kind": "land", "sysid": 0}, None),
    ({"kind": "land", "sysid": 256}, None),
    ({"kind": "land", "sysid": True}, None),
    ({"kind": "land", "sysid": "2"}, None),
    ([], None),
])
def test_parse_vehicle_command(body, ok):
    if ok is None:
        with pytest.raises(CommandError):
            parse_vehicle_command(body)
    else:
        assert parse_vehicle_command(body) == ok


# ------------------------------------------------------------------------------ battery, GNSS

@pytest.mark.parametrize("mv, pct, want", [
    (16200, 100, {"battery_v": 16.2, "battery_pct": 100}),  # PX4 SIH
    (65535, -1, {"battery_v": None, "battery_pct": None}),  # the autopilot knows no battery
    (0, 150, {"battery_v": None, "battery_pct": None}),
])
def test_battery_from_sys_status(mv, pct, want):
    assert battery_from_sys_status(mv, pct) == want


@pytest.mark.parametrize("cells, want_v", [
    ([16200] + [65535] * 9, 16.2),  # PX4 v1.16 SIH: the pack in voltages[0]
    ([4050] * 4 + [65535] * 6, 16.2),  # cell voltages known: their sum
    ([65535] * 10, None),
])
def test_battery_from_status(cells, want_v):
    assert battery_from_status(cells, 42) == {"battery_v": want_v, "battery_pct": 42}


def test_gnss_from_raw():
    assert gnss_from_raw(3, 10) == {"gnss_fix": "3D", "gnss_fix_type": 3, "satellites": 10}
    assert gnss_from_raw(6, 255) == {"gnss_fix": "RTK_FIXED", "gnss_fix_type": 6, "satellites": None}
    assert gnss_from_raw(1, 0)["gnss_fix"] == "NO_FIX"


async def test_battery_gnss_and_link_age_per_vehicle_with_a_low_battery_alert(tmp_path):
    """Two autopilots on real UDP, one at 18 %: the station shows each one's battery, GNSS and
    link age in /api/state's vehicles and agents; the low one raises a "battery" alert (25 %),
    which clears when a fresh battery reports; the recording holds it all and a replay shows it."""
    from flockctl.gcs.recorder import Recorder
    from flockctl.gcs.replay import Player, Recording

    m = Monitor(MonitorParams(low_battery_pct=25.0))
    rec = Recorder(tmp_path / "r.mcap", "flock", DATUM)
    station = GroundStation(None, m, recorder=rec, own_pump=False)
    _, transport, port = await listen(station)
    ok, t1 = await autopilot(1, port)
    low, t2 = await autopilot(2, port, battery=(18, 14800), gnss=(2, 5))
    try:
        for i in (0, 1):
            m.on_event(AgentState(agent_id=i, seq=0, t_s=time.time(), pos_enu_m=(3.0 * i, 0, 10.0),
                                  lifecycle=Lifecycle.FLOCKING), time.time())

        def heard():
            v = m.vehicles
            return all(v.get(s, {}).get("satellites") is not None and "battery_v" in v.get(s, {})
                       for s in (1, 2))
        await wait_until(_true(heard), 3.0, "battery and GNSS of both")
        m.tick(time.time())
        snap = m.snapshot()
        views = {v["sysid"]: v for v in snap["vehicles"]}
        assert (views[1]["battery_pct"], views[1]["battery_v"], views[1]["gnss_fix"],
                views[1]["satellites"]) == (81, 15.9, "3D", 10)
        assert (views[2]["battery_pct"], views[2]["battery_v"], views[2]["gnss_fix"],
                views[2]["satellites"]) == (18, 14.8, "2D", 5)
        assert 0.0 <= views[2]["age_s"] < 1.0 and views[2]["mode"] == "HOLD"
        a1 = next(a for a in snap["agents"] if a["id"] == 1)
        assert (a1["vehicle_battery_pct"], a1["vehicle_gnss_fix"], a1["vehicle_satellites"]) == (18, "2D", 5)
        assert 0.0 <= a1["vehicle_link_age_s"] < 1.0
        assert snap["frame"]["low_battery_pct"] == 25.0
        (al,) = [al for al in snap["alerts"] if al["kind"] == "battery"]
        assert al["agent"] == 1 and al["active"]
        assert "vehicle 2 (agent 1) battery 18 % (14.8 V)" in al["text"]
        # a companion computer on vehicle 2's link (component 191, forwarded by the autopilot):
        # its HEARTBEAT and SYS_STATUS are not the vehicle's, nor a vehicle of their own
        t2.cancel()  # the autopilot silent meanwhile: nothing it says could hide what the other does
        await asyncio.sleep(0.3)
        companion = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
        for msg in (mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3),
                    mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 65535, -1, -1, 0, 0, 0, 0, 0, 0)):
            for _ in range(3):
                low.transport.sendto(msg.pack(companion), ("127.0.0.1", port))
        await asyncio.sleep(0.5)
        assert (m.vehicles[2]["mode"], m.vehicles[2]["battery_pct"]) == ("HOLD", 18), m.vehicles[2]
        assert set(m.vehicles) == {1, 2}
        t2 = asyncio.create_task(low.beat())
        # a fresh battery: the alert clears (and no alert for vehicle 1 at 81 %)
        low.battery = (96, 16700)
        await wait_until(_true(lambda: m.vehicles[2]["battery_pct"] == 96), 3.0, "the new battery")
        m.tick(time.time())
        assert not [a for a in m.snapshot()["alerts"] if a["kind"] == "battery" and a["active"]]
    finally:
        for t in (t1, t2):
            t.cancel()
        transport.close()
        ok.transport.close()
        low.transport.close()
        rec.flush()
        rec.close()
    recording = Recording(tmp_path / "r.mcap")
    statuses = [e for _, e in recording.events if type(e).__name__ == "VehicleStatus"]
    assert {e.sysid for e in statuses} == {1, 2}
    pcts = [e.info.get("battery_pct") for e in statuses if e.sysid == 2]
    assert 18 in pcts and pcts[-1] == 96  # the swap is in the recording, in order
    # a replay into a fresh monitor: the page's vehicles show the same telemetry, the alert too
    m2 = Monitor(MonitorParams(low_battery_pct=25.0))
    player = Player(recording, m2)
    first_96 = next(t for t, e in recording.events if type(e).__name__ == "VehicleStatus"
                    and e.sysid == 2 and e.info.get("battery_pct") == 96)
    player.seek(first_96 - player.t_start - 0.01)
    v2 = {v["sysid"]: v for v in m2.snapshot()["vehicles"]}[2]
    assert (v2["battery_pct"], v2["battery_v"], v2["gnss_fix"], v2["satellites"]) == (18, 14.8, "2D", 5)
    assert v2["status"] != "silent"  # its heartbeat's age came with it
    assert [a for a in m2.snapshot()["alerts"] if a["kind"] == "battery" and a["active"]]


# ------------------------------------------------------------------------------ over UDP

class FakeAutopilot(asyncio.DatagramProtocol):
    """A MAVLink system on real UDP: beats 1 Hz (HEARTBEAT + EXTENDED_SYS_STATE) to the ground
    station's port, records every COMMAND_LONG for it, and answers with ``result`` (None: no
    answer). NAV_LAND accepted -> mode LAND (PX4's)."""

    def __init__(self, sysid: int, gcs_port: int, mode: int = HOLD, result: int | None = 0,
                 battery: tuple[int, int] = (81, 15900), gnss: tuple[int, int] = (3, 10)):
        self.sysid, self.gcs = sysid, ("127.0.0.1", gcs_port)
        self.mode, self.result = mode, result
        self.battery, self.gnss = battery, gnss  # (percent, pack mV), (GPS_FIX_TYPE, satellites)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.rx = mavlink.MAVLink(None)
        self.got: list = []
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def send(self, msg, addr=None):
        self.transport.sendto(msg.pack(self.mav), addr or self.gcs)
        self.mav.seq = (self.mav.seq + 1) % 256

    def datagram_received(self, data, addr):
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_LONG" and m.target_system == self.sysid:
                self.got.append(m)
                if self.result is not None:
                    self.send(mavlink.MAVLink_command_ack_message(
                        m.command, self.result, 0, 0, m.get_srcSystem(), m.get_srcComponent()), addr)
                    if m.command == 21 and self.result == 0:
                        self.mode = LAND

    async def beat(self):
        while True:
            self.send(mavlink.MAVLink_heartbeat_message(2, 12, 129, self.mode, 4, 3))
            self.send(mavlink.MAVLink_extended_sys_state_message(0, 2))
            pct, mv = self.battery
            # PX4 v1.16's layout (SIH, measured): SYS_STATUS's pack voltage and charge;
            # BATTERY_STATUS with the pack voltage in voltages[0], UINT16_MAX elsewhere
            self.send(mavlink.MAVLink_sys_status_message(0, 0, 0, 250, mv, -1, pct, 0, 0, 0, 0, 0, 0))
            self.send(mavlink.MAVLink_battery_status_message(
                0, 1, 1, 32767, [mv] + [65535] * 9, -1, -1, -1, pct))
            fix, sats = self.gnss
            self.send(mavlink.MAVLink_gps_raw_int_message(0, fix, 473977420, 85455940, 488000,
                                                          70, 110, 0, 0, sats))
            await asyncio.sleep(0.2)


async def autopilot(sysid: int, gcs_port: int, **kw):
    loop = asyncio.get_running_loop()
    fake = FakeAutopilot(sysid, gcs_port, **kw)
    await loop.create_datagram_endpoint(lambda: fake, local_addr=("127.0.0.1", 0))
    task = asyncio.create_task(fake.beat())
    return fake, task


async def listen(station: GroundStation):
    lst = VehicleListener(DATUM, station.on_vehicle, on_ack=station.on_vehicle_ack)
    transport = await open_listener("127.0.0.1", 0, lst)
    station.vehicle_link = lst
    return lst, transport, transport.get_extra_info("sockname")[1]


async def test_vehicle_command_over_udp_acked_and_unanswered():
    station = GroundStation(None, Monitor(MonitorParams()), own_pump=False)
    lst, transport, port = await listen(station)
    good, t1 = await autopilot(2, port)
    mute, t2 = await autopilot(3, port, result=None)
    try:
        with pytest.raises(CommandError, match="never heard"):
            station.vehicle_command("land", 9)
        await wait_until(_true(lambda: {2, 3} <= set(lst.addr)), 3.0)
        assert station.monitor.vehicles[2]["mode"] == "HOLD" and station.monitor.vehicles[2]["in_air"]
        t0 = time.monotonic()
        rec = station.vehicle_command("land", 2)
        await wait_until(_true(lambda: rec.state != "pending"), 2.0)
        assert (rec.state, rec.result, rec.attempts) == ("ACCEPTED", 0, 1)
        assert time.monotonic() - t0 < 0.5
        (cmd,) = good.got
        assert (cmd.command, cmd.target_system, cmd.target_component, cmd.confirmation) == (21, 2, 1, 0)
        assert (cmd.get_srcSystem(), cmd.get_srcComponent()) == (GCS_SYSID, GCS_COMPID)
        await wait_until(_true(lambda: station.monitor.vehicles[2]["mode"] == "LAND"), 2.0)
        # RTL by agent id (agent 2 flies system 3), never answered: resent, then "no ack"
        rec = station.vehicle_command("rtl", -1 - 2)
        assert rec.sysid == 3 and rec.agent == 2
        await wait_until(_true(lambda: rec.state != "pending"), 5.0)
        assert (rec.state, rec.attempts) == ("no ack", 3)
        assert [(m.command, m.confirmation) for m in mute.got] == [(20, 0), (20, 1), (20, 2)]
        assert [r["state"] for r in station.monitor.snapshot()["vehicle_commands"]] == ["no ack", "ACCEPTED", "not sent"]
    finally:
        for t in (t1, t2):
            t.cancel()
        await station.__aexit__(None, None, None)
        transport.close()
        good.transport.close()
        mute.transport.close()


def _true(f):
    async def p():
        return f()
    return p


async def test_vehicle_command_api():
    _hub, _agents, station, web, stop = await started(2)
    base = f"http://127.0.0.1:{web.port}"
    _, transport, port = await listen(station)
    fake, task = await autopilot(2, port, result=1)  # TEMPORARILY_REJECTED
    try:
        async with aiohttp.ClientSession() as http:
            async def post(body):
                async with http.post(base + "/api/vehicle/command", json=body) as r:
                    return r.status, await r.json()
            assert (await post({"kind": "hold", "sysid": 2}))[0] == 400
            st, j = await post({"kind": "land", "sysid": 7})
            assert st == 400 and "never heard" in j["error"]
            await wait_until(_true(lambda: 2 in station.monitor.vehicles), 3.0)
            st, j = await post({"kind": "land", "agent": 1})
            assert st == 200 and j["command"]["sysid"] == 2

            async def answered():
                async with http.get(base + f"/api/vehicle/command/{j['id']}") as r:
                    return (await r.json())["state"] != "pending"
            await wait_until(answered, 3.0)
            async with http.get(base + f"/api/vehicle/command/{j['id']}") as r:
                rec = await r.json()
            assert rec["state"] == "TEMPORARILY_REJECTED" and rec["result"] == 1
            async with http.get(base + "/api/vehicle/command/nope") as r:
                assert r.status == 404
    finally:
        task.cancel()
        transport.close()
        fake.transport.close()
        await stop()


def test_page_shows_lost_vehicle_and_lands_it_after_confirmation(tmp_path):
    """Agent 1 silent (killed), its vehicle (system 2) holding in the air: the page lists it
    LOST with its mode; Land asks first, then sends NAV_LAND to system 2 and shows PX4's ACK.
    Every vehicle's battery and GNSS are on the page; system 3's 18 % is flagged and alerted."""
    from .browser import browser_or_skip, run_page_test, wait_for

    drv = browser_or_skip()
    vrows = "[...document.querySelectorAll('#vehicles tbody tr')]"

    async def main():
        _hub, agents, station, web, stop = await started(3)
        _, transport, port = await listen(station)
        fakes = [await autopilot(s, port, mode=OFFBOARD if s != 2 else HOLD,
                                 battery=(18, 14800) if s == 3 else (81, 15900)) for s in (1, 2, 3)]
        try:
            await asyncio.to_thread(drv.get, web.url)
            await asyncio.sleep(1.0)
            agents.silent.add(1)  # its process killed: no more states
            row2 = f"{vrows}.find(r => r.dataset.sysid === '2')"
            got = await asyncio.to_thread(
                wait_for, drv, f"(() => {{ const r = {row2}; return r && r.className === 'veh-lost'"
                " && r.textContent; })()", 10, "vehicle 2 LOST")
            assert "LOST" in got and "HOLD" in got and "armed" in got
            assert await asyncio.to_thread(wait_for, drv, "[...document.querySelectorAll('#agents tbody tr')]"
                                           ".find(r => r.dataset.id === '1').textContent.includes('LOST')",
                                           3, "agent 1 flagged LOST")
            others = drv.execute_script(f"return {vrows}.filter(r => r.dataset.sysid !== '2')"
                                        ".map(r => r.className)")
            assert others == ["veh-agent", "veh-agent"], others
            # each vehicle's battery and GNSS from its own telemetry; vehicle 3 (agent 2) low
            cells = drv.execute_script(f"return {vrows}.map(r => [r.dataset.sysid, "
                                       "r.querySelector('td.battery').textContent, "
                                       "r.querySelector('td.battery').classList.contains('low'), "
                                       "r.querySelector('td.gnss').textContent])")
            assert sorted(cells) == [["1", "81 % 15.9 V", False, "3D 10 sats"],
                                     ["2", "81 % 15.9 V", False, "3D 10 sats"],
                                     ["3", "18 % 14.8 V", True, "3D 10 sats"]], cells
            flag = drv.execute_script("return [...document.querySelectorAll('#agents tbody tr')]"
                                      ".find(r => r.dataset.id === '2').querySelector('.flag.battery')"
                                      "?.textContent")
            assert flag == "BATTERY 18 %"
            alerts = drv.find_element("id", "alerts").text
            assert "vehicle 3 (agent 2) battery 18 % (14.8 V)" in alerts, alerts
            # Land: nothing is sent before the confirmation
            await asyncio.to_thread(lambda: drv.find_element(
                "css selector", "#vehicles tr[data-sysid='2'] button[data-vkind='land']").click())
            await asyncio.sleep(0.5)
            assert fakes[1][0].got == []
            text = drv.find_element("id", "vconfirm-text").text
            assert "LAND" in text and "vehicle 2" in text and "agent 1" in text and "HOLD" in text
            await asyncio.to_thread(lambda: drv.find_element("id", "vconfirm-yes").click())
            li = await asyncio.to_thread(wait_for, drv, "(() => { const li = document.querySelector('#vcmdlog li');"
                                         " return li && li.className === 'vack-accepted' && li.textContent; })()",
                                         5, "ACCEPTED on the page")
            assert "LAND" in li and "vehicle 2" in li
            assert [(m.command, m.target_system) for m in fakes[1][0].got] == [(21, 2)]
            assert all(f.got == [] for f, _ in (fakes[0], fakes[2]))
            assert drv.execute_script("return window.__flock.errors") == 0
            await asyncio.to_thread(drv.save_screenshot, str(tmp_path / "gcs_lost.png"))
        finally:
            for f, t in fakes:
                t.cancel()
                f.transport.close()
            transport.close()
            await stop()

    run_page_test(drv, main)


async def test_cli_land_vehicle_without_a_station_on_its_own_mavlink_port():
    """``gcs land --vehicle 2 --via off``: the CLI opens the MAVLink port itself, hears the
    vehicle, sends NAV_LAND to it, prints PX4's answer; exit 0 only for ACCEPTED."""
    import socket
    import sys

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    fakes = [await autopilot(2, port), await autopilot(3, port, result=2)]  # 3 DENIES
    try:
        outs = []
        for sysid in (2, 3):
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "flockctl", "gcs", "land", "--vehicle", str(sysid), "--via", "off",
                "--mavlink-port", str(port), "--wait", "5", stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.STDOUT)
            async with asyncio.timeout(60):
                out, _ = await proc.communicate()
            outs.append((proc.returncode, out.decode()))
        (rc2, out2), (rc3, out3) = outs
        assert rc2 == 0 and "LAND to vehicle 2 (agent 1)" in out2 and "ACCEPTED" in out2, out2
        assert rc3 == 1 and "DENIED" in out3, out3
        assert [(m.command, m.target_system) for m in fakes[0][0].got] == [(21, 2)]
        assert [(m.command, m.target_system) for m in fakes[1][0].got] == [(21, 3)]
    finally:
        for f, t in fakes:
            t.cancel()
            f.transport.close()
