"""The AutopilotLink contract: every adapter flies sim_bridge over real UDP on free ports.

One suite, parametrised over the adapters (``ADAPTERS``). The bridge runs in-process (its
ground truth is read directly), on ephemeral ports; PX4 parameters are lowered so that a whole
flight takes ~10 s.
"""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np
import pytest

from flockctl import clock as _clock
from flockctl.autopilot import (
    ADAPTERS,
    FlightMode,
    LandedState,
    SetpointVerdict,
    decode_px4_custom_mode,
    open_link,
)
from flockctl.errors import CommandRejected, LinkError
from flockctl.ports import free_udp_ports
from sim_bridge.bridge import SimBridge
from sim_bridge.config import BridgeConfig

pytestmark = [pytest.mark.timeout(120), pytest.mark.lockstep]

TIME_SCALE = 1.0  # real time: PX4's 1 Hz HEARTBEAT paces every confirmation (2.0 saved < 2%)
FAST_PX4 = {
    "MIS_TAKEOFF_ALT": 1.0,
    "MPC_TKO_SPEED": 3.0,
    "MPC_LAND_SPEED": 2.0,
    "COM_DISARM_LAND": 0.5,
}
LINK_OPTS = dict(heartbeat_timeout_s=3.0, setpoint_timeout_s=0.5, max_horizontal_speed_m_s=3.0)


def truth_mode(bridge, i: int = 0) -> FlightMode:
    return decode_px4_custom_mode(bridge.truth().custom_mode[i])


#: the adapters; MAVSDK's in the realtime lane: its mavsdk_server runs its own threads on the
#: wall clock, so only real time shows it
KINDS = [pytest.param(k, marks=pytest.mark.realtime) if k == "mavsdk" else k for k in sorted(ADAPTERS)]


@pytest.fixture(params=KINDS)
def kind(request) -> str:
    return request.param


@contextlib.asynccontextmanager
async def vehicle(kind: str, *, n: int = 1, params: dict | None = None, **opts):
    base = free_udp_ports(n)
    cfg = BridgeConfig(
        vehicles=n,
        base_port=base,
        api_bind_base=0,
        gcs_port=0,
        seed=7,
        time_scale=TIME_SCALE,
        params={**FAST_PX4, **(params or {})},
    )
    async with SimBridge(cfg) as bridge:
        async with open_link(f"udpin:127.0.0.1:{base}", kind, **{**LINK_OPTS, **opts}) as link:
            await link.connect(timeout_s=10.0)
            await link.wait_for(lambda t: t.has_position and t.home is not None, 10.0)
            yield bridge, link


async def airborne(link, alt_m: float = 2.0) -> None:
    await link.arm()
    await link.takeoff(alt_m)
    await link.wait_for(lambda t: t.rel_alt_m > alt_m - 0.3 and t.mode is FlightMode.HOLD, 15.0)


async def fly(link, vn: float, ve: float, vd: float, seconds: float, rate_hz: float = 20.0) -> None:
    for _ in range(int(seconds * rate_hz)):
        await link.set_velocity_ned(vn, ve, vd)
        await asyncio.sleep(1.0 / rate_hz)


async def test_full_flight(kind):
    """connect -> telemetry -> arm -> takeoff -> offboard -> velocity -> hold -> land -> auto-disarm."""
    async with vehicle(kind) as (bridge, link):
        t = link.telemetry()
        assert t.link_alive and t.system_id == 1 and not t.armed
        assert t.mode is FlightMode.HOLD
        truth = bridge.truth()
        assert t.lat_deg == pytest.approx(truth.lat_deg[0], abs=2e-6)  # ~0.2 m (GPS noise 5 cm)
        assert t.home.alt_amsl_m == pytest.approx(488.0, abs=0.5)
        await link.wait_for(
            lambda t: t.landed_state is LandedState.ON_GROUND and t.gps_fix_type >= 3, 5.0
        )
        hb_ages = []

        async def watch():
            while True:
                hb_ages.append(link.heartbeat_age_s)
                await asyncio.sleep(0.1)

        async with asyncio.TaskGroup() as tg:
            w = tg.create_task(watch())
            await link.arm()
            assert link.telemetry().armed and bridge.truth().armed[0]
            await link.wait_for(lambda t: t.system_status == 4, 2.0)  # MAV_STATE_ACTIVE (HEARTBEAT)
            await link.takeoff(2.0)
            t = await link.wait_for(lambda t: t.rel_alt_m > 1.7 and t.mode is FlightMode.HOLD, 15.0)
            assert t.in_air and bridge.truth().pos_enu_m[0, 2] > 1.5
            # a refused command carries the vehicle's result (PX4: "Disarming denied: not landed")
            with pytest.raises(CommandRejected) as e:
                await link.disarm()
            assert e.value.result in ("TEMPORARILY_REJECTED", "COMMAND_DENIED")
            assert bridge.truth().armed[0]
            await link.set_velocity_ned(0.0, 0.0, 0.0)
            await link.start_offboard()
            assert (
                link.telemetry().mode is FlightMode.OFFBOARD
                and truth_mode(bridge) is FlightMode.OFFBOARD
            )
            p0 = bridge.truth().pos_enu_m[0].copy()
            await fly(link, 1.5, -1.0, 0.0, 2.5)  # north-west
            d = bridge.truth().pos_enu_m[0] - p0
            d_ne = np.array([d[1], d[0]])
            cmd = np.array([1.5, -1.0])
            assert np.linalg.norm(d_ne) > 1.5
            assert d_ne @ cmd / (np.linalg.norm(d_ne) * np.linalg.norm(cmd)) > 0.95
            # the link's own velocity estimate points the same way
            v = np.array(link.telemetry().vel_ned_m_s[:2])
            assert v @ cmd > 0.5 * (cmd @ cmd)
            await link.hold()
            assert (
                link.telemetry().mode is FlightMode.HOLD and truth_mode(bridge) is FlightMode.HOLD
            )
            assert not link.setpoint_streaming
            await link.land()  # returns once HEARTBEAT shows LAND (or the vehicle already disarmed)
            t = link.telemetry()
            assert (
                t.mode is FlightMode.LAND or not t.armed or truth_mode(bridge) is FlightMode.LAND
            ), t
            t = await link.wait_for(lambda t: not t.armed, 20.0)  # PX4 auto-disarm after landing
            assert t.landed_state is LandedState.ON_GROUND
            assert not bridge.truth().armed[0] and bridge.truth().pos_enu_m[0, 2] < 0.2
            w.cancel()
        assert (
            max(hb_ages) < 2.5
        )  # 1 Hz HEARTBEAT seen throughout (slack for a loaded 2-core CI box)


async def test_rearm_after_offboard_switches_to_hold_first(kind):
    """PX4 re-arms into its last mode; OFFBOARD without a stream is denied -> Hold first."""
    async with vehicle(kind) as (bridge, link):
        await link.arm()
        await link.set_velocity_ned(0.0, 0.0, 0.0)
        await link.start_offboard()  # on the ground, armed
        assert truth_mode(bridge) is FlightMode.OFFBOARD
        await link.disarm()
        await link.wait_for(lambda t: not t.armed, 5.0)
        assert not link.setpoint_streaming
        await link.wait_for(lambda t: t.mode is FlightMode.HOLD, 3.0)  # PX4: the armed-in mode
        assert link.offboard_exits == 0  # our own disarm, not PX4 leaving OFFBOARD by itself
        await asyncio.sleep(1.2)  # > COM_OF_LOSS_T: the vehicle no longer sees a stream
        await link.arm()
        t = link.telemetry()
        assert t.armed and t.mode is FlightMode.HOLD
        await link.disarm()


async def test_setpoint_staleness_guard_commands_hold(kind):
    # PX4's own offboard-loss failsafe pushed out of the way: only the link can cause the Hold
    async with vehicle(kind, params={"COM_OF_LOSS_T": 10.0}) as (bridge, link):
        await airborne(link)
        await link.set_velocity_ned(0.0, 0.0, 0.0)
        await link.start_offboard()
        await fly(link, 2.0, 0.0, 0.0, 1.0)
        assert np.hypot(*bridge.truth().vel_enu_m_s[0, :2]) > 0.8
        t0 = _clock.monotonic()
        # the "agent" goes silent
        await link.wait_for(lambda t: t.mode is FlightMode.HOLD, 5.0)
        assert _clock.monotonic() - t0 < 3.0
        assert link.stale_events == 1
        assert truth_mode(bridge) is FlightMode.HOLD
        await asyncio.sleep(1.5)
        v_enu = bridge.truth().vel_enu_m_s[0]
        assert (
            v_enu[1] < 0.5
        )  # Hold (brakes and returns to the Hold point), not a stale 2 m/s north


async def test_nan_and_oversized_setpoints_never_reach_the_vehicle(kind):
    async with vehicle(kind) as (bridge, link):
        await airborne(link)
        await link.set_velocity_ned(0.0, 0.0, 0.0)
        await link.start_offboard()
        assert await link.set_velocity_ned(float("nan"), 1.0, 0.0) is SetpointVerdict.REJECTED
        assert await link.set_velocity_ned(1.0, float("inf"), 0.0) is SetpointVerdict.REJECTED
        assert (
            await link.set_velocity_ned(0.0, 0.0, 0.0, yaw_rad=float("nan"))
            is SetpointVerdict.REJECTED
        )
        peak = 0.0
        for _ in range(50):  # 2.5 s of a 50 m/s request
            assert await link.set_velocity_ned(50.0, 0.0, -20.0) is SetpointVerdict.CLAMPED
            await asyncio.sleep(0.05)
            tr = bridge.truth()
            assert np.all(np.isfinite(tr.vel_enu_m_s[0]))
            peak = max(peak, float(np.hypot(*tr.vel_enu_m_s[0, :2])))
        assert 1.5 < peak <= 3.0 + 0.3  # the configured 3 m/s bound (plus tracking overshoot)
        assert link.rejected_setpoints == 3
        await link.hold()  # (landing is test_full_flight's business)


async def test_link_loss_detected_and_recovered(kind):
    async with vehicle(kind, heartbeat_timeout_s=2.0) as (bridge, link):
        assert link.link_alive
        bridge.set_fault(0, api_cut=True)
        t0 = _clock.monotonic()
        t = await link.wait_for(lambda t: not t.link_alive, 5.0)
        lost_after = _clock.monotonic() - t0
        timeout_s = 2.0 if kind == "pymavlink" else 3.0  # MAVSDK's own is fixed at 3 s
        assert lost_after < timeout_s + 1.0 + 1.0  # timeout + one HEARTBEAT period + slack
        assert t.heartbeat_age_s >= 1.0 and link.heartbeat_age_s >= 1.0
        with pytest.raises((LinkError, CommandRejected)):
            await link.arm()
        assert not bridge.truth().armed[0]
        bridge.set_fault(0, api_cut=False)
        t = await link.wait_for(lambda t: t.link_alive, 5.0)
        assert t.heartbeat_age_s < 1.5


async def test_params_check_and_set_offboard_loss_action(kind):
    async with vehicle(kind) as (bridge, link):
        assert await link.get_param("COM_OBL_RC_ACT") == 0  # PX4 default
        assert await link.set_param("COM_OBL_RC_ACT", 5) == 5  # Hold on offboard loss
        assert bridge.commanders[0].params["COM_OBL_RC_ACT"] == 5
        assert await link.get_param("COM_OF_LOSS_T") == pytest.approx(1.0)
        assert await link.set_param("COM_OF_LOSS_T", 0.5) == pytest.approx(0.5)
        assert bridge.commanders[0].params["COM_OF_LOSS_T"] == pytest.approx(0.5)
        assert isinstance(await link.get_param("MAV_SYS_ID"), int)
        with pytest.raises(CommandRejected) as e:  # PX4 does not answer unknown names
            await link.get_param("NO_SUCH_PRM")
        assert e.value.result == "NO_SUCH_PARAM"


async def test_two_vehicles_two_links(kind):
    base = free_udp_ports(2)
    cfg = BridgeConfig(vehicles=2, base_port=base, api_bind_base=0, gcs_port=0, params=FAST_PX4)
    async with SimBridge(cfg) as bridge:
        async with (
            open_link(f"udpin:127.0.0.1:{base}", kind, target_system=1, **LINK_OPTS) as l1,
            open_link(f"udpin:127.0.0.1:{base + 1}", kind, target_system=2, **LINK_OPTS) as l2,
        ):
            await asyncio.gather(l1.connect(10.0), l2.connect(10.0))
            t1, t2 = await asyncio.gather(
                *(lk.wait_for(lambda t: t.has_position, 5.0) for lk in (l1, l2))
            )
            assert (t1.system_id, t2.system_id) == (1, 2)
            await l2.arm()
            assert bridge.truth().armed.tolist() == [False, True]
            await l2.disarm()


# ---------------------------------------------------------------- PX4 refusals and self-exits
async def test_px4_leaving_offboard_by_itself_is_not_fought(kind):
    """PX4 ends OFFBOARD on its own (here its geofence, GF_ACTION = Land; likewise a failsafe,
    an RC pilot, another GCS): the link stops the stream, commands nothing, and leaves no stale
    velocity behind for a later OFFBOARD."""
    params = {"GF_MAX_HOR_DIST": 3.0, "GF_ACTION": 5, "COM_OBL_RC_ACT": 5}
    async with vehicle(kind, params=params) as (bridge, link):
        await airborne(link)
        await link.set_velocity_ned(0.0, 0.0, 0.0)
        await link.start_offboard()
        async with asyncio.timeout(10.0):  # fly north as the agent does until PX4 takes over
            while link.telemetry().mode is FlightMode.OFFBOARD:
                await link.set_velocity_ned(2.0, 0.0, 0.0)
                await asyncio.sleep(0.05)
        assert link.telemetry().mode is FlightMode.LAND
        assert link.offboard_exits == 1 and not link.setpoint_streaming
        armed_modes = set()
        for _ in range(70):  # 3.5 s: the agent is passive now, it sends nothing
            tr = bridge.truth()
            if tr.armed[0]:
                armed_modes.add(truth_mode(bridge))
            await asyncio.sleep(0.05)
        assert armed_modes == {FlightMode.LAND}  # landing, never turned into a Hold by the link
        assert link.stale_events == 0  # (the agent reads a stale event as "resume OFFBOARD")
        c = bridge.commanders[0]
        # no stream left running: pymavlink's stops at once; MAVSDK's own 20 Hz stream stops at
        # its first HEARTBEAT out of OFFBOARD but never within 3 s of the start (OffboardImpl),
        # then PX4 counts COM_OF_LOSS_T: seconds after the exit on a loaded machine, bounded here
        async with asyncio.timeout(6.0):
            while c.offboard_available(bridge.clock_now()):
                assert truth_mode(bridge) is FlightMode.LAND or not bridge.truth().armed[0]
                await asyncio.sleep(0.05)
        assert np.allclose(c.ob_vel_ned_m_s, 0.0)  # and its last setpoint was zero


async def test_arm_waits_for_px4_prearm_checks(kind):
    async with vehicle(kind, arm_ready_timeout_s=6.0) as (bridge, link):
        bridge.set_fault(0, prearm_fail="ekf2 not ready")
        await link.wait_for(lambda t: t.armable is False, 3.0)

        async def checks_pass_later():
            await asyncio.sleep(1.5)
            bridge.set_fault(0, prearm_fail="")

        t0 = _clock.monotonic()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(checks_pass_later())
            await link.arm()
        assert _clock.monotonic() - t0 > 1.4  # waited instead of collecting a refusal
        assert link.telemetry().armed and bridge.truth().armed[0]
        await link.disarm()


async def test_arm_refused_by_prearm_check_raises_with_px4_result(kind):
    async with vehicle(kind, arm_ready_timeout_s=0.5) as (bridge, link):
        bridge.set_fault(0, prearm_fail="ekf2 not ready")
        await link.wait_for(lambda t: t.armable is False, 3.0)
        with pytest.raises(CommandRejected) as e:
            await link.arm()
        assert e.value.result in ("TEMPORARILY_REJECTED", "COMMAND_DENIED")
        if kind == "pymavlink":  # PX4's STATUSTEXT precedes its ACK in the same datagram
            assert "ekf2 not ready" in str(e.value)
        assert not bridge.truth().armed[0] and not link.telemetry().armed


async def test_offboard_refused_without_setpoints_reaching_px4(kind):
    async with vehicle(kind) as (bridge, link):
        await airborne(link)
        bridge.set_fault(0, setpoint_loss=1.0)  # PX4 sees no proof of life
        await link.set_velocity_ned(0.0, 0.0, 0.0)
        with pytest.raises(CommandRejected) as e:
            await link.start_offboard()
        assert e.value.result in ("TEMPORARILY_REJECTED", "COMMAND_DENIED", "NOT_CONFIRMED")
        assert truth_mode(bridge) is FlightMode.HOLD
        await link.hold()
        assert not link.setpoint_streaming and truth_mode(bridge) is FlightMode.HOLD


async def test_offboard_refused_then_retried_with_the_stream_still_running(kind):
    """PX4's commander refuses the first OFFBOARD request (its proof of life, the setpoint
    stream, did not reach it: here dropped on the way; a loaded machine does the same) after its
    MAVLink receiver already ACKed ACCEPTED. The stream keeps running through the refusal and
    the pause before a retry (PX4 needs it within COM_OF_LOSS_T of every request), so once the
    setpoints get through again the retry succeeds without the caller setting one (issue 29:
    MAVSDK had stopped its own stream 3 s after the refused start(), the retry then failed with
    NO_SETPOINT_SET)."""
    async with vehicle(kind) as (bridge, link):
        await airborne(link)
        bridge.set_fault(0, setpoint_loss=1.0)
        await link.set_velocity_ned(0.0, 0.0, 0.0)
        with pytest.raises(CommandRejected) as e:
            await link.start_offboard()
        assert e.value.result in ("TEMPORARILY_REJECTED", "NOT_CONFIRMED")
        assert truth_mode(bridge) is FlightMode.HOLD
        bridge.set_fault(0, setpoint_loss=0.0)
        await asyncio.sleep(1.5)  # the pause before a retry: nobody calls set_velocity_ned
        c = bridge.commanders[0]
        assert link.setpoint_streaming
        assert c.offboard_available(bridge.clock_now()), "the stream stopped after the refusal"
        await link.start_offboard()
        assert truth_mode(bridge) is FlightMode.OFFBOARD
        await fly(link, 0.0, 0.0, 0.0, 1.0)
        await link.hold()
        assert not link.setpoint_streaming and truth_mode(bridge) is FlightMode.HOLD
