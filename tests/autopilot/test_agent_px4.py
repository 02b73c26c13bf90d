"""The onboard agent when PX4 says no: refused arming, refused OFFBOARD, and PX4 leaving
OFFBOARD on its own. The real agent (flockctl.agent.runner) flies sim_bridge over real UDP
with the pymavlink link (the failsafe case with both links) and an in-memory bus; each case
must end in a safe state with a clear log line and no velocity stream left running.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging

import pytest
from test_contract import FAST_PX4, KINDS, free_udp_ports

from flockctl.agent.config import load_agent_config
from flockctl.agent.runner import Agent, ExitCode
from flockctl.autopilot import FlightMode, decode_px4_custom_mode, open_link
from flockctl.transport import Command, CommandKind, Lifecycle, MemoryBus, MemoryHub
from sim_bridge.bridge import SimBridge
from sim_bridge.config import BridgeConfig

pytestmark = [pytest.mark.timeout(90), pytest.mark.lockstep]

_ids = itertools.count(1)


def truth_mode(bridge) -> FlightMode:
    return decode_px4_custom_mode(bridge.truth().custom_mode[0])


@contextlib.asynccontextmanager
async def flying_agent(tmp_path, *, kind="pymavlink", params=None, faults=None, **link_opts):
    """sim_bridge (1 vehicle), an agent task, and a ground-station bus; yields them."""
    base = free_udp_ports(1)
    cfg = BridgeConfig(vehicles=1, base_port=base, api_bind_base=0, gcs_port=0, seed=11,
                       params={**FAST_PX4, **(params or {})})  # fmt: skip
    acfg = load_agent_config(None, altitude_m=2.5, state_dir=str(tmp_path), connect_timeout_s=10.0)
    hub = MemoryHub()
    datum = acfg.swarm.datum
    async with SimBridge(cfg) as bridge:
        if faults:
            bridge.set_fault(0, **faults)
        link = open_link(f"udpin:127.0.0.1:{base}", kind, options=acfg.link, **link_opts)
        async with (
            link,
            MemoryBus(hub, acfg.swarm.name, 1, datum) as bus,
            MemoryBus(hub, acfg.swarm.name, None, datum) as gcs,
        ):
            agent = Agent(1, acfg, link, bus)
            async with asyncio.TaskGroup() as tg:
                run = tg.create_task(agent.run())
                yield bridge, link, agent, gcs, run
                if not run.done():
                    run.cancel()


async def start(agent, gcs, run) -> None:
    """Send START until the agent leaves IDLE (it may not be listening yet)."""
    async with asyncio.timeout(20.0):
        while agent.s.lifecycle is Lifecycle.IDLE and not run.done():
            gcs.publish_command(Command(kind=CommandKind.START, command_id=next(_ids)))
            await asyncio.sleep(0.5)


async def until(pred, timeout_s: float) -> None:
    async with asyncio.timeout(timeout_s):
        while not pred():
            await asyncio.sleep(0.05)


async def test_px4_refuses_to_arm_agent_stays_on_ground_and_says_why(tmp_path, caplog):
    caplog.set_level(logging.INFO)
    faults = {"prearm_fail": "ekf2 not ready"}
    async with flying_agent(tmp_path, faults=faults, arm_ready_timeout_s=1.0) as (
        bridge, link, agent, gcs, run,
    ):  # fmt: skip
        await start(agent, gcs, run)
        async with asyncio.timeout(30.0):
            code = await run
        assert code is ExitCode.FAULT
        assert agent.s.lifecycle is Lifecycle.FAULT
        assert not bridge.truth().armed[0] and bridge.truth().pos_enu_m[0, 2] < 0.1
        assert not link.setpoint_streaming
    msgs = [r.getMessage() for r in caplog.records]
    refused = [m for m in msgs if "PX4 refused to arm" in m]
    assert len(refused) == 1 and "TEMPORARILY_REJECTED" in refused[0]
    assert "ekf2 not ready" in refused[0]  # PX4's own reason, from its STATUSTEXT


@pytest.mark.parametrize("kind", KINDS)
async def test_px4_refuses_offboard_agent_holds_passively_then_lands(tmp_path, caplog, kind):
    """Refused on every try: offboard_retries (3) retries with the stream running, then Hold."""
    caplog.set_level(logging.INFO)
    async with flying_agent(tmp_path, kind=kind, faults={"setpoint_loss": 1.0}) as (
        bridge, link, agent, gcs, run,
    ):  # fmt: skip
        await start(agent, gcs, run)
        await until(
            lambda: any("PX4 refused OFFBOARD" in r.getMessage() for r in caplog.records), 40
        )
        await until(lambda: agent.s.lifecycle is Lifecycle.HOLD, 5.0)
        # the lifecycle is published before the entry action (link.hold(): the mode change, then
        # the stream stops): no stream left running (stale or zero) once the hold is done
        await until(lambda: not link.setpoint_streaming, 5.0)
        tr = bridge.truth()
        assert tr.armed[0] and tr.pos_enu_m[0, 2] > 1.0 and truth_mode(bridge) is FlightMode.HOLD
        retried = [r for r in caplog.records if "offboard refused" in r.getMessage()]
        assert len(retried) == agent.cfg.agent.offboard_retries == 3  # bounded
        await asyncio.sleep(2.0)  # passive: no retry storm, no OFFBOARD attempt
        assert truth_mode(bridge) is FlightMode.HOLD and not link.setpoint_streaming
        gcs.publish_command(Command(kind=CommandKind.LAND, command_id=next(_ids)))
        async with asyncio.timeout(30.0):
            code = await run
        assert code is ExitCode.LANDED
        assert not bridge.truth().armed[0]


@pytest.mark.parametrize("kind", KINDS)
async def test_px4_refuses_the_first_offboard_request_agent_retries_with_its_stream(
    tmp_path, caplog, kind
):
    """Issue 29: PX4's commander refuses the first OFFBOARD request (its proof of life did not
    reach it in time; its receiver had ACKed ACCEPTED). The agent's zero stream keeps running
    through the refusal and the pause, so the retry enters OFFBOARD: the agent reaches READY
    (before the fix MAVSDK's retry failed with NO_SETPOINT_SET and the agent held)."""
    caplog.set_level(logging.INFO)
    async with flying_agent(tmp_path, kind=kind, faults={"setpoint_loss": 1.0}) as (
        bridge, _link, agent, gcs, run,
    ):  # fmt: skip
        await start(agent, gcs, run)
        await until(lambda: any("offboard refused" in r.getMessage() for r in caplog.records), 40)
        bridge.set_fault(0, setpoint_loss=0.0)  # the setpoints get through again
        settled = (Lifecycle.READY, Lifecycle.HOLD)  # HOLD: it gave up on OFFBOARD
        await until(lambda: agent.s.lifecycle in settled or run.done(), 40.0)
        assert agent.s.lifecycle is Lifecycle.READY, agent.transitions
        assert truth_mode(bridge) is FlightMode.OFFBOARD
        gcs.publish_command(Command(kind=CommandKind.LAND, command_id=next(_ids)))
        async with asyncio.timeout(30.0):
            code = await run
        assert code is ExitCode.LANDED
    msgs = [r.getMessage() for r in caplog.records]
    assert not any("NO_SETPOINT_SET" in m or "PX4 refused OFFBOARD" in m for m in msgs)


@pytest.mark.parametrize("kind", KINDS)
async def test_px4_failsafe_leaves_offboard_agent_does_not_fight(tmp_path, caplog, kind):
    """A PX4 failsafe (critical battery, COM_LOW_BAT_ACT = Land) ends OFFBOARD while the agent
    hovers in it: the agent goes passive, never re-enters OFFBOARD or commands Hold."""
    caplog.set_level(logging.INFO)
    async with flying_agent(tmp_path, kind=kind, params={"COM_LOW_BAT_ACT": 2}) as (
        bridge, link, agent, gcs, run,
    ):  # fmt: skip
        await start(agent, gcs, run)
        await until(lambda: agent.s.lifecycle is Lifecycle.READY, 40.0)  # hovering in OFFBOARD
        await until(lambda: truth_mode(bridge) is FlightMode.OFFBOARD, 5.0)
        bridge.set_fault(0, battery=0.06)  # below BAT_CRIT_THR
        await until(lambda: truth_mode(bridge) is FlightMode.LAND, 5.0)
        armed_modes = set()
        while bridge.truth().armed[0]:  # PX4 lands it; watch every mode until disarmed
            armed_modes.add(truth_mode(bridge))
            assert not run.done()
            await asyncio.sleep(0.05)
        assert armed_modes == {FlightMode.LAND}
        async with asyncio.timeout(10.0):
            code = await run
        assert code is ExitCode.FAULT  # the agent did not finish the flight itself
        assert link.stale_events == 0 and link.offboard_exits == 1
        assert agent.counters["auto_resumes"] == 0
    msgs = [r.getMessage() for r in caplog.records]
    assert any("left OFFBOARD on its own (now LAND" in m for m in msgs)
    assert any("vehicle left OFFBOARD (mode LAND): passive" in m for m in msgs)
