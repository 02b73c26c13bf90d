"""pymavlink adapter: URL parsing, decoding and protocol logic against a scripted peer over real
UDP sockets (and a pty for serial). The vehicle-level behaviour is in test_contract.py."""

from __future__ import annotations

import asyncio
import math
import os
import struct
import time

import pytest
from autopilot_peer import HOLD, OFFBOARD, TAKEOFF, Peer
from hypothesis import given, settings
from hypothesis import strategies as st

from flockctl.autopilot import (
    FlightMode,
    LandedState,
    LinkOptions,
    SetpointVerdict,
    clamp_velocity_ned,
    decode_px4_custom_mode,
    open_link,
    parse_url,
    px4_main_sub_mode,
)
from flockctl.autopilot.pymavlink_link import (
    TYPE_MASK_VELOCITY,
    TYPE_MASK_VELOCITY_YAW,
    PymavlinkLink,
    decode_param_value,
    encode_param_value,
    pack_setpoint_frame,
)
from flockctl.errors import CommandRejected, ConfigError, LinkError

FAST = dict(
    command_timeout_s=0.1, command_retries=1, mode_confirm_timeout_s=0.6, heartbeat_timeout_s=0.6
)


# ---------------------------------------------------------------- pure parts
@pytest.mark.parametrize(
    "url, scheme, host, port, mavsdk",
    [
        ("udpin:0.0.0.0:14540", "udpin", "0.0.0.0", 14540, "udpin://0.0.0.0:14540"),
        ("udpin://127.0.0.1:14541", "udpin", "127.0.0.1", 14541, "udpin://127.0.0.1:14541"),
        ("udp://:14540", "udpin", "0.0.0.0", 14540, "udpin://0.0.0.0:14540"),
        ("udpout:10.0.0.2:14580", "udpout", "10.0.0.2", 14580, "udpout://10.0.0.2:14580"),
        (" UDPOUT://localhost:14580 ", "udpout", "localhost", 14580, "udpout://localhost:14580"),
    ],
)
def test_parse_udp_urls(url, scheme, host, port, mavsdk):
    u = parse_url(url)
    assert (u.scheme, u.host, u.port) == (scheme, host, port)
    assert u.mavsdk() == mavsdk


def _pymavlink_setpoint(mav, t_ms, sysid, compid, mask, vn, ve, vd, yaw):
    from pymavlink.dialects.v20 import common as mavlink2

    msg = mavlink2.MAVLink_set_position_target_local_ned_message(
        t_ms, sysid, compid, 1, mask, 0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, yaw, 0.0
    )
    return msg.pack(mav)


_EDGE = [0.0, -0.0, 1e-45, -1e-45, 1e-38, 3.4e38, -3.4e38, 12.0, -12.0, 0.1, math.pi, 1.0 / 3.0]


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    vel=st.tuples(*[st.one_of(st.sampled_from(_EDGE), st.floats(-50, 50)) for _ in range(3)]),
    yaw=st.one_of(st.none(), st.sampled_from(_EDGE), st.floats(-4, 4)),
    t_ms=st.one_of(st.sampled_from([0, 1, 255, 256, 2**32 - 1]), st.integers(0, 2**32 - 1)),
    seq=st.integers(0, 255),
    ids=st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255), st.integers(0, 255)),
)
def test_setpoint_frame_is_pymavlinks_bytes(vel, yaw, t_ms, seq, ids):
    """The directly packed SET_POSITION_TARGET_LOCAL_NED is byte for byte pymavlink's encode +
    pack (payload truncation, header, CRC extra), and it decodes back to the same fields."""
    from pymavlink.dialects.v20 import common as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=ids[0], srcComponent=ids[1])
    mav.seq = seq
    mask = TYPE_MASK_VELOCITY if yaw is None else TYPE_MASK_VELOCITY_YAW
    y = 0.0 if yaw is None else yaw
    ours = pack_setpoint_frame(mav, t_ms, ids[2], ids[3], mask, *vel, y)
    assert ours == _pymavlink_setpoint(mav, t_ms, ids[2], ids[3], mask, *vel, y)
    back = mavlink2.MAVLink(None).parse_char(ours)
    assert back is not None and back.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (back.vx, back.vy, back.vz) == struct.unpack("<fff", struct.pack("<fff", *vel))


def test_setpoint_frame_zero_fields_and_overflow():
    """Zero ids, time and mask (the coordinate frame is the last wire byte, never truncated); a
    float beyond float32 raises as pymavlink's pack does (the link logs it, sends nothing)."""
    from pymavlink.dialects.v20 import common as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=0, srcComponent=0)
    ours = pack_setpoint_frame(mav, 0, 0, 0, 0, 0.0, 0.0, 0.0, 0.0)
    assert ours == _pymavlink_setpoint(mav, 0, 0, 0, 0, 0.0, 0.0, 0.0, 0.0)
    assert ours[1] == 53  # full payload length
    with pytest.raises((struct.error, OverflowError)):
        pack_setpoint_frame(mav, 0, 1, 1, TYPE_MASK_VELOCITY, 1e39, 0.0, 0.0, 0.0)
    with pytest.raises((struct.error, OverflowError)):
        _pymavlink_setpoint(mav, 0, 1, 1, TYPE_MASK_VELOCITY, 1e39, 0.0, 0.0, 0.0)


def test_parse_serial_urls():
    u = parse_url("serial:/dev/ttyAMA0:921600")
    assert (u.scheme, u.device, u.baud) == ("serial", "/dev/ttyAMA0", 921600)
    assert u.mavsdk() == "serial:///dev/ttyAMA0:921600"
    assert parse_url("serial:///dev/ttyUSB0:57600").device == "/dev/ttyUSB0"
    assert parse_url("serial:/dev/ttyS1").baud == 57600


@pytest.mark.parametrize(
    "url, words",
    [
        ("", "empty"),
        ("14540", "no scheme"),
        ("tcp:1.2.3.4:5760", "unknown scheme"),
        ("udpin:0.0.0.0", "missing :PORT"),
        ("udpin:0.0.0.0:99999", "out of range"),
        ("udpout::14540", "needs a host"),
        ("udpout:1.2.3.4:0", "out of range"),
        ("udpin:0.0.0.0:port", "not an integer"),
        ("serial:ttyUSB0:57600", "absolute path"),
        ("serial:/dev/ttyUSB0:12345", "unsupported baud"),
        ("serial:/dev/ttyUSB0:fast", "not an integer"),
    ],
)
def test_bad_urls_name_the_problem(url, words):
    with pytest.raises(ConfigError) as e:
        parse_url(url)
    assert words in str(e.value)
    assert e.value.key == "mavlink"


def test_open_link_rejects_bad_kind_and_options():
    with pytest.raises(ConfigError, match="unknown autopilot link"):
        open_link("udpin:0.0.0.0:14540", "ardupilot")
    with pytest.raises(ConfigError, match="setpoint_rate_hz"):
        open_link("udpin:0.0.0.0:14540", "pymavlink", setpoint_rate_hz=0.5)
    with pytest.raises(ConfigError, match="bad option"):
        open_link("udpin:0.0.0.0:14540", "pymavlink", no_such_option=1)
    with pytest.raises(ConfigError, match="source_system"):
        LinkOptions(source_system=0)
    with pytest.raises(ConfigError, match="max_horizontal_speed_m_s"):
        LinkOptions(max_horizontal_speed_m_s=float("nan"))


def test_px4_mode_table_round_trips():
    # values from docs/px4_conformance.md §1
    table = {
        65536: FlightMode.MANUAL,
        196608: FlightMode.POSCTL,
        33816576: FlightMode.TAKEOFF,
        50593792: FlightMode.HOLD,
        84148224: FlightMode.RTL,
        100925440: FlightMode.LAND,
        393216: FlightMode.OFFBOARD,
        458752: FlightMode.STABILIZED,
        67371008: FlightMode.MISSION,
    }
    for cm, mode in table.items():
        assert decode_px4_custom_mode(cm) is mode
        main, sub = px4_main_sub_mode(mode)
        assert (main << 16) | (sub << 24) == cm
    assert decode_px4_custom_mode(4 << 16) is FlightMode.MISSION  # AUTO, sub 0
    assert decode_px4_custom_mode(99 << 16) is FlightMode.UNKNOWN
    with pytest.raises(ValueError):
        px4_main_sub_mode(FlightMode.UNKNOWN)


def test_param_bytewise_encoding_matches_px4():
    # PX4 sends INT32 5 as the float whose bytes are 05 00 00 00
    wire = encode_param_value(5, 6)
    assert struct.pack("<f", wire) == b"\x05\x00\x00\x00"
    assert decode_param_value(wire, 6) == 5
    assert decode_param_value(encode_param_value(-3, 6), 6) == -3
    assert decode_param_value(2.5, 9) == 2.5
    with pytest.raises(ValueError):
        encode_param_value(1.5, 6)


@settings(max_examples=300, deadline=None)
@given(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)),
)
def test_clamp_never_outputs_nan_or_oversize(vn, ve, vd, yaw):
    sp, verdict = clamp_velocity_ned(vn, ve, vd, yaw, max_h_m_s=5.0, max_v_m_s=1.5)
    vals = (sp.vn_m_s, sp.ve_m_s, sp.vd_m_s) + (() if sp.yaw_rad is None else (sp.yaw_rad,))
    assert all(math.isfinite(x) for x in vals)
    assert math.hypot(sp.vn_m_s, sp.ve_m_s) <= 5.0 * (1 + 1e-12)
    assert abs(sp.vd_m_s) <= 1.5
    finite_in = all(math.isfinite(x) for x in (vn, ve, vd)) and (yaw is None or math.isfinite(yaw))
    assert (verdict is SetpointVerdict.REJECTED) == (not finite_in)
    if verdict is SetpointVerdict.ACCEPTED:
        assert (sp.vn_m_s, sp.ve_m_s, sp.vd_m_s) == (vn, ve, vd)


def test_clamp_keeps_direction():
    sp, verdict = clamp_velocity_ned(30.0, 40.0, -9.0, None, max_h_m_s=5.0, max_v_m_s=1.5)
    assert verdict is SetpointVerdict.CLAMPED
    assert sp.vn_m_s == pytest.approx(3.0) and sp.ve_m_s == pytest.approx(4.0) and sp.vd_m_s == -1.5


# ---------------------------------------------------------------- against a scripted peer
async def _connected(peer: Peer, **opts) -> PymavlinkLink:
    link = PymavlinkLink("udpin:127.0.0.1:0", LinkOptions(**{**FAST, **opts}))
    await link.__aenter__()
    peer.addr = ("127.0.0.1", link.local_address[1])
    peer.start_heartbeat(0.1)
    await link.connect(timeout_s=2.0)
    return link


@pytest.fixture
async def peer():
    p = await Peer.bind()
    yield p
    p.close()


async def test_connect_times_out_with_link_error():
    async with PymavlinkLink("udpin:127.0.0.1:0", LinkOptions(**FAST)) as link:
        t0 = time.monotonic()
        with pytest.raises(LinkError, match="no HEARTBEAT"):
            await link.connect(timeout_s=0.3)
        assert 0.25 < time.monotonic() - t0 < 1.0
        with pytest.raises(LinkError, match="not connected"):
            await link.arm()


async def test_decodes_telemetry_and_latches_partner(peer):
    link = await _connected(peer)
    try:
        await peer.wait_for(
            lambda: peer.of_type("HEARTBEAT")
        )  # GCS heartbeat back to the latched peer
        hb = peer.of_type("HEARTBEAT")[0]
        assert (hb.type, hb.autopilot) == (6, 8)
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (250, 191)
        peer.stop_heartbeat()
        peer.send(peer.heartbeat(OFFBOARD, armed=True, status=4))
        peer.send(peer.position(rel_m=3.25, v=(1.5, -0.5, 0.25), hdg=18000))
        peer.send(peer.mav.extended_sys_state_encode(0, 2))
        peer.send(
            peer.mav.home_position_encode(
                int(47.39 * 1e7), int(8.54 * 1e7), 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0
            )
        )
        peer.send(peer.mav.gps_raw_int_encode(0, 3, 0, 0, 0, 100, 100, 0, 0, 12))
        peer.send(peer.mav.sys_status_encode(0, 0, 0, 0, 12000, 100, 73, 0, 0, 0, 0, 0, 0))
        t = await link.wait_for(
            lambda t: (
                t.home is not None
                and t.gps_satellites == 12
                and t.has_position
                and t.landed_state is LandedState.IN_AIR
                and t.battery_remaining_frac > 0
            ),
            2.0,
        )
        assert (
            t.armed and t.mode is FlightMode.OFFBOARD and t.system_status == 4 and t.system_id == 1
        )
        assert t.lat_deg == pytest.approx(47.3977419) and t.rel_alt_m == pytest.approx(3.25)
        assert t.vel_ned_m_s == pytest.approx((1.5, -0.5, 0.25))
        assert t.heading_deg == pytest.approx(180.0)
        assert t.home.alt_amsl_m == pytest.approx(488.0) and t.gps_fix_type == 3
        assert t.battery_remaining_frac == pytest.approx(0.73)
        assert t.link_alive and t.heartbeat_age_s < 0.5 and t.in_air
        # stream setup: SET_MESSAGE_INTERVAL for GLOBAL_POSITION_INT at 20 Hz (50 000 us); what the
        # link does not decode off (ATTITUDE_QUATERNION, ATTITUDE, LOCAL_POSITION_NED)
        n_rates = len(link.options.message_rates_hz)
        await peer.wait_for(
            lambda: len([c for c in peer.of_type("COMMAND_LONG") if c.command == 511]) >= n_rates
        )
        cmds = [(int(c.param1), c.param2) for c in peer.of_type("COMMAND_LONG") if c.command == 511]
        assert (33, 50000.0) in cmds and {(31, -1.0), (30, -1.0), (32, -1.0)} <= set(cmds)
        # this peer never answers them (an autopilot ignoring SET_MESSAGE_INTERVAL): the setup
        # gives up after its wait, the link stays up and telemetry keeps flowing
        await asyncio.sleep(1.7)
        assert link.message_intervals_acked == 0
        peer.send(peer.heartbeat(OFFBOARD, armed=True, status=4))
        peer.send(peer.position(rel_m=4.5))
        t = await link.wait_for(lambda t: t.rel_alt_m == pytest.approx(4.5), 2.0)
        assert t.link_alive and link.rx_bad == 0
    finally:
        await link.close()


async def test_bad_datagrams_and_foreign_systems_are_ignored(peer):
    link = await _connected(peer)
    try:
        bad_before = link.rx_bad
        good = peer.pack(peer.position(rel_m=7.0))
        corrupt = bytearray(good)
        corrupt[12] ^= 0xFF  # payload byte: CRC now wrong
        other = Peer(sysid=7)
        peer.send_raw(b"\x00\x01garbage\xff" * 3)
        peer.send_raw(bytes(corrupt))
        peer.send_raw(good[:9])  # truncated frame
        peer.send_raw(b"\xfd\xff" + b"\x00" * 40)  # header claims more than the datagram has
        peer.send_raw(other.pack(other.position(rel_m=99.0)))  # another vehicle
        peer.send_raw(os.urandom(200))
        peer.send_raw(good)
        t = await link.wait_for(lambda t: t.position_seq >= 1, 2.0)
        assert t.rel_alt_m == pytest.approx(7.0)  # only the good frame got through
        assert link.rx_bad - bad_before >= 3
        assert link.rx_foreign >= 1
        assert link.link_alive
    finally:
        await link.close()


async def test_set_mode_waits_for_heartbeat_and_sees_the_second_ack(peer):
    link = await _connected(peer)
    mode = {"cm": HOLD, "second": None}

    def on_command(m):
        if m.get_type() == "COMMAND_LONG" and m.command == 176:
            peer.send(peer.ack(176, 0))  # MAVLink receiver: immediate ACCEPTED
            if mode["second"] is not None:
                peer.send(peer.ack(176, mode["second"]))  # the commander's real answer
            elif mode.get("follow"):
                peer.custom_mode = (int(m.param2) << 16) | (int(m.param3) << 24)

    peer.on_command = on_command
    try:
        # 1) ACCEPTED, then TEMPORARILY_REJECTED: the command fails, with the real result
        peer.send(
            peer.mav.statustext_encode(4, b"Switching to Offboard is currently not available")
        )
        mode["second"] = 1
        with pytest.raises(CommandRejected) as e:
            await link._set_mode(FlightMode.OFFBOARD)
        assert e.value.result == "TEMPORARILY_REJECTED" and "not available" in str(e.value)
        # 2) ACCEPTED but the heartbeat never shows it: NOT_CONFIRMED (never trust the first ACK)
        mode["second"] = None
        mode["follow"] = False
        t0 = time.monotonic()
        with pytest.raises(CommandRejected) as e:
            await link._set_mode(FlightMode.OFFBOARD)
        assert e.value.result == "NOT_CONFIRMED"
        assert time.monotonic() - t0 >= 0.55
        # 3) ACCEPTED and the heartbeat follows: success as soon as it shows
        mode["follow"] = True
        await link._set_mode(FlightMode.OFFBOARD)
        assert link.telemetry().mode is FlightMode.OFFBOARD
        sm = [c for c in peer.of_type("COMMAND_LONG") if c.command == 176][-1]
        assert (sm.param1, sm.param2, sm.param3) == (1.0, 6.0, 0.0)
    finally:
        await link.close()


async def test_command_retries_then_link_error(peer):
    link = await _connected(peer, command_timeout_s=0.1, command_retries=2)
    try:
        t0 = time.monotonic()
        with pytest.raises(LinkError, match="no COMMAND_ACK"):
            await link._simple_command(400, (1, 0))
        assert 0.28 < time.monotonic() - t0 < 0.8
        arms = [c for c in peer.of_type("COMMAND_LONG") if c.command == 400]
        assert [c.confirmation for c in arms] == [0, 1, 2]
        # an ACK for another sysid is not ours
        peer.on_command = lambda m: (
            m.get_type() == "COMMAND_LONG"
            and m.command == 400
            and (peer.send(peer.ack(400, 0, target=(255, 190))))
        )
        with pytest.raises(LinkError):
            await link._simple_command(400, (1, 0))
        peer.on_command = lambda m: (
            m.get_type() == "COMMAND_LONG" and m.command == 400 and peer.send(peer.ack(400, 4))
        )
        with pytest.raises(CommandRejected) as e:
            await link._simple_command(400, (1, 0))
        assert e.value.result == "FAILED"
    finally:
        await link.close()


async def test_params_bytewise_int_and_float(peer):
    link = await _connected(peer)
    store = {"COM_OBL_RC_ACT": (0, 6), "MIS_TAKEOFF_ALT": (2.5, 9)}

    def on_command(m):
        t = m.get_type()
        if t == "PARAM_REQUEST_READ":
            name = m.param_id
            if name in store:
                v, ty = store[name]
                peer.send(
                    peer.mav.param_value_encode(name.encode(), encode_param_value(v, ty), ty, 2, 0)
                )
        elif t == "PARAM_SET":
            v = decode_param_value(m.param_value, m.param_type)
            store[m.param_id] = (v, m.param_type)
            peer.send(
                peer.mav.param_value_encode(m.param_id.encode(), m.param_value, m.param_type, 2, 0)
            )

    peer.on_command = on_command
    try:
        assert await link.get_param("COM_OBL_RC_ACT") == 0
        assert await link.set_param("COM_OBL_RC_ACT", 5) == 5
        assert store["COM_OBL_RC_ACT"] == (5, 6)
        assert await link.get_param("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
        assert await link.set_param("MIS_TAKEOFF_ALT", 1.25) == pytest.approx(1.25)
        with pytest.raises(CommandRejected) as e:
            await link.get_param("NO_SUCH")
        assert e.value.result == "NO_SUCH_PARAM"
        with pytest.raises(ValueError):
            await link.set_param("COM_OBL_RC_ACT", float("nan"))
        with pytest.raises(ValueError):
            await link.get_param("X" * 17)
    finally:
        await link.close()


async def test_link_loss_and_recovery(peer):
    link = await _connected(peer, heartbeat_timeout_s=0.4)
    try:
        peer.stop_heartbeat()
        t0 = time.monotonic()
        await link.wait_for(lambda t: not t.link_alive, 1.0)
        assert 0.35 < time.monotonic() - t0 < 0.7
        assert link.heartbeat_age_s >= 0.4
        n511 = len([c for c in peer.of_type("COMMAND_LONG") if c.command == 511])
        peer.send(peer.heartbeat())
        t = await link.wait_for(lambda t: t.link_alive, 1.0)
        assert t.heartbeat_age_s < 0.2
        # a vehicle that comes back may have rebooted: the stream rates are requested again
        await peer.wait_for(
            lambda: len([c for c in peer.of_type("COMMAND_LONG") if c.command == 511]) >= 2 * n511
        )
    finally:
        await link.close()


async def test_setpoint_stream_rate_nan_rejection_and_staleness_guard(peer):
    link = await _connected(peer, setpoint_rate_hz=20.0, setpoint_timeout_s=0.3)
    try:
        assert await link.set_velocity_ned(1.0, 2.0, float("nan")) is SetpointVerdict.REJECTED
        assert await link.set_velocity_ned(30.0, 40.0, 0.0) is SetpointVerdict.CLAMPED
        assert link.setpoint_streaming
        await asyncio.sleep(0.25)
        sps = peer.of_type("SET_POSITION_TARGET_LOCAL_NED")
        assert all(math.isfinite(s.vx) and math.isfinite(s.vy) and math.isfinite(s.vz) for s in sps)
        last = sps[-1]
        assert (last.vx, last.vy) == pytest.approx((3.0, 4.0)) and last.type_mask == 3527
        assert (last.target_system, last.target_component, last.coordinate_frame) == (1, 1, 1)
        # no update from the "agent" for > 0.3 s: the link itself streams zero velocity
        await asyncio.sleep(0.4)
        assert link.stale_events == 1
        sps = peer.of_type("SET_POSITION_TARGET_LOCAL_NED")
        assert (sps[-1].vx, sps[-1].vy, sps[-1].vz) == (0.0, 0.0, 0.0)
        # rate: ~20 Hz over one second of streaming
        n0 = len(sps)
        await asyncio.sleep(1.0)
        n = len(peer.of_type("SET_POSITION_TARGET_LOCAL_NED")) - n0
        assert 16 <= n <= 23
        # an agent that updates at 20 Hz does not double the rate
        n0 = len(peer.of_type("SET_POSITION_TARGET_LOCAL_NED"))
        for _ in range(20):
            await link.set_velocity_ned(0.5, 0.0, 0.0, yaw_rad=1.0)
            await asyncio.sleep(0.05)
        n = len(peer.of_type("SET_POSITION_TARGET_LOCAL_NED")) - n0
        assert 18 <= n <= 26
        last = peer.of_type("SET_POSITION_TARGET_LOCAL_NED")[-1]
        assert last.type_mask == 2503 and last.yaw == pytest.approx(1.0)
    finally:
        await link.close()


async def test_every_new_setpoint_goes_on_the_wire_at_once(peer):
    """A new value is sent when it is set, even right after a stream re-send or another value
    (bench_latency found the old half-period rule delaying a tick's setpoint by a period, or
    losing it to the next tick's)."""
    link = await _connected(peer, setpoint_rate_hz=20.0, setpoint_timeout_s=1.0)
    try:
        await link.set_velocity_ned(0.1, 0.0, 0.0)
        await asyncio.sleep(0.01)
        await link.set_velocity_ned(0.2, 0.0, 0.0)  # 10 ms after the last send
        await link.set_velocity_ned(0.3, 0.0, 0.0)  # at once after that
        await peer.wait_for(lambda: any(s.vx == pytest.approx(0.3) for s in
                                        peer.of_type("SET_POSITION_TARGET_LOCAL_NED")), 1.0)
        vx = [round(s.vx, 3) for s in peer.of_type("SET_POSITION_TARGET_LOCAL_NED")]
        assert vx[:3] == [0.1, 0.2, 0.3], vx
        # the agent silent: the link keeps the stream at its rate with the last value
        n0 = len(vx)
        await asyncio.sleep(0.5)
        sps = peer.of_type("SET_POSITION_TARGET_LOCAL_NED")[n0:]
        assert 7 <= len(sps) <= 12 and all(s.vx == pytest.approx(0.3) for s in sps)
    finally:
        await link.close()


async def test_udpout_sends_first(peer):
    async with PymavlinkLink(f"udpout:127.0.0.1:{peer.port}", LinkOptions(**FAST)) as link:
        await peer.wait_for(lambda: peer.of_type("HEARTBEAT"), 2.5)  # PX4 latches us from this
        peer.send(peer.heartbeat(TAKEOFF, armed=True))
        await link.connect(timeout_s=2.0)
        assert link.telemetry().mode is FlightMode.TAKEOFF


async def test_serial_over_a_pty():
    master, slave = os.openpty()
    os.set_blocking(master, False)
    loop = asyncio.get_running_loop()
    vehicle = Peer()
    got: list = []

    def readable():
        try:
            data = os.read(master, 4096)
        except OSError:
            return
        got.extend(m for m in vehicle.rx.parse_buffer(data) or () if m.get_type() != "BAD_DATA")

    loop.add_reader(master, readable)
    try:
        async with PymavlinkLink(f"serial:{os.ttyname(slave)}:921600", LinkOptions(**FAST)) as link:
            # byte stream: frames split at arbitrary points must still decode
            stream = vehicle.pack(vehicle.heartbeat()) + vehicle.pack(vehicle.position(rel_m=4.5))
            for i in range(0, len(stream), 7):
                os.write(master, stream[i : i + 7])
                await asyncio.sleep(0.001)
            await link.connect(timeout_s=2.0)
            t = await link.wait_for(lambda t: t.position_seq >= 1, 2.0)
            assert t.rel_alt_m == pytest.approx(4.5)
            async with asyncio.timeout(3.0):
                while not any(m.get_type() == "HEARTBEAT" for m in got):
                    await asyncio.sleep(0.05)
    finally:
        loop.remove_reader(master)
        os.close(master)
        os.close(slave)


# ---------------------------------------------------------------- package surface
def test_public_names_are_pinned():
    import flockctl.autopilot as ap

    assert sorted(ap.__all__) == sorted(
        [
            "ADAPTERS",
            "DEFAULT_MESSAGE_RATES_HZ",
            "AutopilotLink",
            "FlightMode",
            "HomePosition",
            "LandedState",
            "LinkOptions",
            "MavlinkUrl",
            "SetpointVerdict",
            "Telemetry",
            "VelocitySetpoint",
            "clamp_velocity_ned",
            "decode_px4_custom_mode",
            "open_link",
            "parse_url",
            "px4_main_sub_mode",
        ]
    )
    assert all(hasattr(ap, n) for n in ap.__all__)
    assert set(ap.ADAPTERS) == {"pymavlink", "mavsdk"}


def test_heavy_libraries_stay_in_their_adapter():
    import subprocess
    import sys

    code = (
        "import sys, flockctl.autopilot; "
        "print(any(m.startswith(('pymavlink', 'mavsdk')) for m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=60
    )
    assert out.stdout.strip() == "False", out.stderr


def test_both_adapters_satisfy_the_protocol():
    from flockctl.autopilot import AutopilotLink

    for kind in ("pymavlink", "mavsdk"):
        assert isinstance(open_link("udpin:127.0.0.1:0", kind), AutopilotLink)


async def test_confirmation_asks_for_a_heartbeat_instead_of_waiting_a_second(peer):
    link = await _connected(peer)
    peer.stop_heartbeat()
    peer.start_heartbeat(1.0)  # PX4's rate

    def on_command(m):
        if m.get_type() != "COMMAND_LONG":
            return
        if m.command == 176:
            peer.custom_mode = (int(m.param2) << 16) | (int(m.param3) << 24)
            peer.send(peer.ack(176, 0))
        elif m.command == 512 and int(m.param1) == 0:  # REQUEST_MESSAGE(HEARTBEAT)
            peer.send(peer.heartbeat(peer.custom_mode))
            peer.send(peer.ack(512, 0))

    peer.on_command = on_command
    try:
        await asyncio.sleep(0.3)  # away from the periodic heartbeat
        t0 = time.monotonic()
        await link._set_mode(FlightMode.OFFBOARD)
        assert time.monotonic() - t0 < 0.3
        assert link.telemetry().mode is FlightMode.OFFBOARD
    finally:
        await link.close()
