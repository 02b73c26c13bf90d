"""The agent's state machine (flockctl/agent/lifecycle.py): the table itself, and a walk of
every transition by the real agent flying sim_bridge over real UDP, with both autopilot adapters.

The walk runs one scenario per simulated vehicle, concurrently on one in-process sim_bridge;
each scenario is a chain of agents (an agent that ends with its vehicle in the air or on the
ground is followed by a fresh one on the same vehicle). Every agent's transition history is
collected, and the union must be the whole table: a transition added without a way to reach it
in this test fails here. "Someone else" (an RC pilot, another ground station) is sim_bridge's
commander changing the mode or disarming; a lost link is sim_bridge's link cut; a stalled agent
is one whose control loop sleeps.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import sys
import traceback
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "autopilot"))
from test_contract import FAST_PX4, free_udp_ports  # noqa: E402

from flockctl import clock as _clock  # noqa: E402
from flockctl.agent.config import load_agent_config  # noqa: E402
from flockctl.agent.lifecycle import (  # noqa: E402
    TERMINAL,
    TRANSITIONS,
    Event,
    State,
    edges,
    next_state,
    published,
)
from flockctl.agent.record import read_record  # noqa: E402
from flockctl.agent.runner import Agent, ExitCode  # noqa: E402
from flockctl.autopilot import open_link  # noqa: E402
from flockctl.transport import (  # noqa: E402
    Command,
    CommandKind,
    Lifecycle,
    MemoryBus,
    MemoryHub,
    StartEpoch,
)

S, E = State, Event
_ids = itertools.count(1)


# ---------------------------------------------------------------------------- the table (pure)
def test_table_is_closed_and_every_state_reachable_and_can_end():
    assert set(TRANSITIONS) == set(State)
    assert TERMINAL == {S.LANDED, S.KILLED, S.LOST, S.FAULT}
    reach, todo = {S.CONNECTING}, [S.CONNECTING]
    while todo:
        for t in TRANSITIONS[todo.pop()].values():
            if t not in reach:
                reach.add(t)
                todo.append(t)
    assert reach == set(State)
    for s in State:  # from every state some path ends in a terminal state
        seen, todo = {s}, [s]
        while todo and not (seen & TERMINAL):
            for t in TRANSITIONS[todo.pop()].values():
                if t not in seen:
                    seen.add(t)
                    todo.append(t)
        assert seen & TERMINAL, s
    with pytest.raises(ValueError, match="no transition from HOLD on T0"):
        next_state(S.HOLD, E.T0)


def test_published_lifecycle():
    assert published(S.LINK_LOST, Lifecycle.FLOCKING) is Lifecycle.FAULT
    assert published(S.PASSIVE, Lifecycle.FLOCKING) is Lifecycle.HOLD
    assert published(S.ENTERING, Lifecycle.HOLD) is Lifecycle.HOLD  # a resume
    assert published(S.ENTERING, Lifecycle.TAKEOFF) is Lifecycle.TAKEOFF
    assert published(S.CONNECTING, Lifecycle.IDLE) is Lifecycle.IDLE


# ---------------------------------------------------------------------------- the walk
class Vehicle:
    """One sim_bridge vehicle, its scenario's ground station bus and the agents flown on it."""

    def __init__(self, walk: "Walk", index: int):
        self.walk, self.i = walk, index
        self.hub = MemoryHub()
        self.agents: list[Agent] = []
        self.codes: list[ExitCode] = []

    @property
    def bridge(self):
        return self.walk.bridge

    def truth(self):
        t = self.bridge.truth()
        return {"armed": bool(t.armed[self.i]), "z": float(t.pos_enu_m[self.i, 2]),
                "mode": t.mode[self.i]}

    def fault(self, **changes) -> None:
        self.bridge.set_fault(self.i, **changes)

    def pilot_mode(self, mode_name: str = "AUTO_LOITER") -> None:
        """Someone else (RC, QGC) switches the vehicle's mode."""
        from sim_bridge.px4 import Mode

        c = self.bridge.commanders[self.i]
        c.set_mode(Mode[mode_name], self.bridge.sim_t_s, None)

    def pilot_disarm(self) -> None:
        from sim_bridge.bridge import _VehicleOutbox

        self.bridge.commanders[self.i].disarm("Disarmed by pilot", _VehicleOutbox(self.bridge, self.i))

    @contextlib.asynccontextmanager
    async def agent(self, *, hub: MemoryHub | None = None, epoch: StartEpoch | None = None,
                    **overrides):
        """A fresh agent on this vehicle (its own link) and a ground-station bus on its hub."""
        w = self.walk
        opts = dict(altitude_m=3.0, control_rate_hz=10.0, state_dir=str(w.tmp / f"v{self.i}"),
                    record_dir=str(w.tmp / f"rec{self.i}_{len(self.agents)}"),
                    connect_timeout_s=15.0, link_timeout_s=1.5, link_lost_exit_s=30.0)
        opts.update(overrides)
        acfg = load_agent_config(None, **opts)
        hub = hub or self.hub
        link = open_link(f"udpin:127.0.0.1:{w.base + self.i}", w.kind, options=acfg.link)
        datum = acfg.swarm.datum
        async with (link, MemoryBus(hub, acfg.swarm.name, self.i, datum) as bus,
                    MemoryBus(hub, acfg.swarm.name, None, datum) as gcs):
            if epoch is not None:  # the ground station (re)announces a running flock's epoch
                gcs.publish_start(epoch)
            agent = Agent(self.i, acfg, link, bus)
            self.agents.append(agent)
            task = asyncio.create_task(agent.run())
            try:
                yield Flight(self, agent, gcs, task, link)
            finally:
                if not task.done():
                    task.cancel()
                with contextlib.suppress(BaseException):
                    code = await task
                    self.codes.append(code)


class Flight:
    def __init__(self, vehicle: Vehicle, agent: Agent, gcs, task, link):
        self.v, self.agent, self.gcs, self.task, self.link = vehicle, agent, gcs, task, link

    def send(self, kind: CommandKind) -> None:
        self.gcs.publish_command(Command(kind=kind, command_id=next(_ids)))

    async def state(self, state: State, timeout_s: float = 40.0) -> None:
        async with asyncio.timeout(timeout_s):
            while self.agent.state is not state:
                if self.task.done():
                    raise AssertionError(f"agent ended in {self.agent.state} waiting for {state}:"
                                         f" {self.agent.transitions}")
                await asyncio.sleep(0.05)

    async def command(self, kind: CommandKind, state: State, timeout_s: float = 30.0) -> None:
        """Send ``kind`` until the agent is in ``state`` (a command may come before it listens)."""
        async with asyncio.timeout(timeout_s):
            while self.agent.state is not state:
                self.send(kind)
                for _ in range(10):
                    if self.agent.state is state or self.task.done():
                        break
                    await asyncio.sleep(0.05)
                if self.task.done() and self.agent.state is not state:
                    raise AssertionError(f"agent ended in {self.agent.state} waiting for {state}")

    async def start(self) -> None:
        await self.state(S.IDLE, 20.0)
        await self.command(CommandKind.START, S.READY, 60.0)

    def epoch(self, delay_s: float = 0.5) -> StartEpoch:
        ep = StartEpoch(epoch_id=1, t0_unix_s=_clock.now() + delay_s)
        self.gcs.publish_start(ep)
        return ep

    async def end(self, timeout_s: float = 40.0) -> ExitCode:
        async with asyncio.timeout(timeout_s):
            return await asyncio.shield(self.task)

    async def stall(self, seconds: float) -> None:
        """The agent's control loop stalls once, before a setpoint (a saturated companion
        computer): the link's staleness guard stops the stream and commands Hold."""
        agent = self.agent
        send = agent._send

        async def stalled(v):
            del agent._send  # once
            await asyncio.sleep(seconds)
            await send(v)

        agent._send = stalled


class Walk:
    def __init__(self, bridge, base: int, kind: str, tmp: Path):
        self.bridge, self.base, self.kind, self.tmp = bridge, base, kind, tmp


async def until(pred, timeout_s: float) -> None:
    async with asyncio.timeout(timeout_s):
        while not pred():
            await asyncio.sleep(0.05)


# Scenarios: each flies one vehicle through a chain of agents.
async def operator_path(v: Vehicle) -> None:
    """START, HOLD / RESUME before and after t0 (no automatic re-entry spent: the HOLD/RESUME
    bug), someone else's mode, a stalled loop, LAND; then a late joiner on the ground, RTL."""
    async with v.agent() as f:
        await f.start()
        await f.command(CommandKind.HOLD, S.HOLD)
        await asyncio.sleep(1.5)  # hold rows in the flight record
        await f.command(CommandKind.RESUME, S.READY)
        running = f.epoch(1.0)
        await f.state(S.FLOCKING, 10.0)
        await asyncio.sleep(1.0)
        await f.command(CommandKind.HOLD, S.HOLD)
        await asyncio.sleep(1.5)
        await f.command(CommandKind.RESUME, S.FLOCKING)
        assert f.agent.counters["auto_resumes"] == 0  # operator HOLD is not "left OFFBOARD"
        await asyncio.sleep(1.0)
        v.pilot_mode()
        await f.state(S.PASSIVE, 10.0)
        await f.command(CommandKind.RESUME, S.FLOCKING)
        await asyncio.sleep(1.0)
        await f.stall(1.5)
        await until(lambda: (S.FLOCKING, E.STREAM_GAP, S.ENTERING) in f.agent.transitions, 15.0)
        await f.state(S.FLOCKING, 15.0)
        assert f.agent.counters["auto_resumes"] == 1
        await asyncio.sleep(0.5)
        v.pilot_mode()
        await f.state(S.PASSIVE, 10.0)
        await f.command(CommandKind.LAND, S.LANDING)
        assert await f.end(40.0) is ExitCode.LANDED
        rec = read_record(Path(f.agent.cfg.agent.record_dir) / f"agent_{v.i}.csv")
        states = rec["state"]
        assert states.count("HOLD") >= 20  # rows while holding (3 s at 10 Hz), no hole
        assert "LANDING" in states and "FLOCKING" in states
    async with v.agent(epoch=running) as f:  # the flock is running: a late joiner on the ground
        await f.state(S.FLOCKING, 60.0)
        assert f.agent.transitions[0] == (S.CONNECTING, E.JOIN, S.ARMING)
        await f.command(CommandKind.LAND, S.LANDING)
        assert await f.end(40.0) is ExitCode.LANDED


async def link_path(v: Vehicle) -> None:
    """Link lost in READY (back: re-enter), in FLOCKING (never back: LOST); the agent restarted
    over its vehicle in the air while the flock runs (JOIN_IN_AIR); a new agent over the
    holding vehicle with no flock (IDLE -> START_IN_AIR); link lost while landing and in RTL."""
    async with v.agent(link_lost_exit_s=4.0) as f:
        await f.start()
        v.fault(api_cut=True)
        await f.state(S.LINK_LOST, 10.0)
        await asyncio.sleep(1.0)
        v.fault(api_cut=False)
        await f.state(S.READY, 20.0)
        running = f.epoch(0.5)
        await f.state(S.FLOCKING, 10.0)
        v.fault(api_cut=True)
        await f.state(S.LINK_LOST, 10.0)
        assert await f.end(20.0) is ExitCode.LINK_LOST
    v.fault(api_cut=False)
    assert v.truth()["armed"] and v.truth()["z"] > 1.0  # PX4 holds it
    # The agent restarted over its vehicle, still in the air, while the flock runs: it rejoins.
    async with v.agent(epoch=running, link_lost_exit_s=4.0) as f:
        await f.state(S.FLOCKING, 30.0)
        assert f.agent.transitions[0] == (S.CONNECTING, E.JOIN_IN_AIR, S.ENTERING)
        v.fault(api_cut=True)
        assert await f.end(20.0) is ExitCode.LINK_LOST
    v.fault(api_cut=False)
    assert v.truth()["armed"] and v.truth()["z"] > 1.0
    hub = MemoryHub()  # no flock running
    async with v.agent(hub=hub, link_lost_exit_s=3.0) as f:
        await f.state(S.IDLE, 20.0)
        await f.command(CommandKind.START, S.READY, 30.0)
        assert (S.IDLE, E.START_IN_AIR, S.ENTERING) in f.agent.transitions
        await f.command(CommandKind.LAND, S.LANDING)
        # LANDING is entered, then its first tick sends LAND: cut the link once the vehicle has
        # it (on a loaded machine the cut otherwise came first and nothing landed the vehicle)
        await until(lambda: v.truth()["mode"] == "AUTO_LAND", 10.0)
        v.fault(api_cut=True)
        assert await f.end(20.0) is ExitCode.LINK_LOST
    v.fault(api_cut=False)
    await until(lambda: not v.truth()["armed"], 30.0)  # PX4 landed it by itself
    async with v.agent(hub=hub, link_lost_exit_s=3.0) as f:
        await f.start()
        await f.command(CommandKind.RTL, S.RTL)
        await until(lambda: v.truth()["mode"] in ("AUTO_RTL", "AUTO_LAND"), 10.0)
        v.fault(api_cut=True)
        assert await f.end(20.0) is ExitCode.LINK_LOST
    v.fault(api_cut=False)


async def hold_link_path(v: Vehicle) -> None:
    """Link lost while holding (back: still holding), LAND, KILL while landing; then someone
    else's mode, link lost (back: still passive), RTL, KILL during the RTL."""
    async with v.agent() as f:
        await f.start()
        await f.command(CommandKind.HOLD, S.HOLD)
        v.fault(api_cut=True)
        await f.state(S.LINK_LOST, 10.0)
        v.fault(api_cut=False)
        await f.state(S.HOLD, 10.0)
        await f.command(CommandKind.LAND, S.LANDING)
        await f.command(CommandKind.KILL, S.KILLED)
        assert await f.end(10.0) is ExitCode.KILLED
    await until(lambda: v.truth()["z"] < 0.2, 20.0)
    async with v.agent() as f:
        await f.start()
        v.pilot_mode()
        await f.state(S.PASSIVE, 10.0)
        v.fault(api_cut=True)
        await f.state(S.LINK_LOST, 10.0)
        v.fault(api_cut=False)
        await f.state(S.PASSIVE, 10.0)
        await f.command(CommandKind.RTL, S.RTL)
        await f.command(CommandKind.KILL, S.KILLED)
        assert await f.end(10.0) is ExitCode.KILLED


async def kill_path(v: Vehicle) -> None:
    """KILL in IDLE, in READY, in FLOCKING."""
    async with v.agent() as f:
        await f.state(S.IDLE, 20.0)
        await f.command(CommandKind.KILL, S.KILLED)
        assert await f.end(10.0) is ExitCode.KILLED
    async with v.agent() as f:
        await f.start()
        await f.command(CommandKind.KILL, S.KILLED)
        assert await f.end(10.0) is ExitCode.KILLED
    await until(lambda: v.truth()["z"] < 0.2, 20.0)
    async with v.agent(hub=MemoryHub()) as f:
        await f.start()
        f.epoch(0.5)
        await f.state(S.FLOCKING, 10.0)
        await f.command(CommandKind.KILL, S.KILLED)
        assert await f.end(10.0) is ExitCode.KILLED


async def hold_exits_path(v: Vehicle) -> None:
    """KILL while holding; KILL while passive; from HOLD to RTL (and landed)."""
    async with v.agent() as f:
        await f.start()
        await f.command(CommandKind.HOLD, S.HOLD)
        await f.command(CommandKind.KILL, S.KILLED)
        assert await f.end(10.0) is ExitCode.KILLED
    await until(lambda: v.truth()["z"] < 0.2, 20.0)
    async with v.agent() as f:
        await f.start()
        v.pilot_mode()
        await f.state(S.PASSIVE, 10.0)
        await f.command(CommandKind.KILL, S.KILLED)
        assert await f.end(10.0) is ExitCode.KILLED
    await until(lambda: v.truth()["z"] < 0.2, 20.0)
    async with v.agent() as f:
        await f.start()
        await f.command(CommandKind.HOLD, S.HOLD)
        await f.command(CommandKind.RTL, S.RTL)
        assert await f.end(60.0) is ExitCode.LANDED


async def disarmed_path(v: Vehicle) -> None:
    """Disarmed by someone else in READY, FLOCKING, HOLD, PASSIVE: FAULT."""
    hub = MemoryHub()
    for where in ("ready", "flocking", "hold", "passive"):
        async with v.agent(hub=hub if where == "flocking" else None) as f:
            await f.start()
            if where == "flocking":
                f.epoch(0.5)
                await f.state(S.FLOCKING, 10.0)
            elif where == "hold":
                await f.command(CommandKind.HOLD, S.HOLD)
            elif where == "passive":
                v.pilot_mode()
                await f.state(S.PASSIVE, 10.0)
            v.pilot_disarm()
            assert await f.end(10.0) is ExitCode.FAULT
        await until(lambda: v.truth()["z"] < 0.2, 20.0)


async def refusal_path(v: Vehicle) -> None:
    """PX4 refuses to arm; refuses the take-off; refuses OFFBOARD (-> HOLD, then LAND)."""
    v.fault(prearm_fail="ekf2 not ready")
    async with v.agent() as f:
        await f.state(S.IDLE, 20.0)
        f.send(CommandKind.START)
        await f.command(CommandKind.START, S.ARMING, 20.0)
        assert await f.end(120.0) is ExitCode.FAULT  # 3 tries, each after arm_ready_timeout_s
        assert f.agent.transitions[-1] == (S.ARMING, E.REFUSED, S.FAULT)
    v.fault(prearm_fail="")
    async with v.agent() as f:
        takeoff = f.link.takeoff

        async def takeoff_without_fix(alt_m: float) -> None:
            # Armed, and the fix lost just before the take-off goes out (deterministic: polling
            # the vehicle for "armed" raced the agent's own take-off): PX4 cannot take off.
            v.fault(gps="lost")
            await takeoff(alt_m)

        f.link.takeoff = takeoff_without_fix
        await f.state(S.IDLE, 20.0)
        f.send(CommandKind.START)  # it listens in IDLE; ARMING may be over before we look
        assert await f.end(30.0) is ExitCode.FAULT
        assert f.agent.transitions[-1] == (S.TAKEOFF, E.REFUSED, S.FAULT)
    v.fault(gps="ok")
    await asyncio.sleep(2.0)
    v.fault(setpoint_loss=1.0)
    async with v.agent() as f:
        await f.state(S.IDLE, 20.0)
        await f.command(CommandKind.START, S.HOLD, 60.0)
        assert (S.ENTERING, E.REFUSED, S.HOLD) in f.agent.transitions
        await f.command(CommandKind.LAND, S.LANDING)
        assert await f.end(40.0) is ExitCode.LANDED
    v.fault(setpoint_loss=0.0)


async def ready_exits_path(v: Vehicle) -> None:
    """From READY: a stalled loop (re-entry), LAND, RTL (and landed), someone else's mode -> LAND."""
    async with v.agent() as f:
        await f.start()
        await asyncio.sleep(1.0)
        await f.stall(1.5)
        await until(lambda: (S.READY, E.STREAM_GAP, S.ENTERING) in f.agent.transitions, 15.0)
        await f.state(S.READY, 15.0)
        await f.command(CommandKind.LAND, S.LANDING)
        assert await f.end(40.0) is ExitCode.LANDED
    async with v.agent() as f:
        await f.start()
        v.pilot_mode()
        await f.state(S.PASSIVE, 10.0)
        await f.command(CommandKind.LAND, S.LANDING)
        assert await f.end(40.0) is ExitCode.LANDED
    async with v.agent() as f:
        await f.start()
        await f.command(CommandKind.RTL, S.RTL)
        assert await f.end(60.0) is ExitCode.LANDED
    async with v.agent(hub=MemoryHub()) as f:
        await f.start()
        f.epoch(0.5)
        await f.state(S.FLOCKING, 10.0)
        await f.command(CommandKind.RTL, S.RTL)
        assert await f.end(60.0) is ExitCode.LANDED


async def _run(scenario, v: Vehicle) -> str | None:
    """None, or what failed where: the scenario's line and the last agent's transitions."""
    try:
        await scenario(v)
    except Exception as exc:  # noqa: BLE001 - reported by the test
        tb = traceback.extract_tb(exc.__traceback__)
        here = [f"{fr.name}:{fr.lineno}" for fr in tb if fr.name == scenario.__name__]
        last = v.agents[-1] if v.agents else None
        hist = [f"{a.name}-{e.name}->{b.name}" for a, e, b in last.transitions] if last else []
        return f"{scenario.__name__} at {here}: {exc!r}; agent {len(v.agents)}: {hist}"
    return None


SCENARIOS = (operator_path, link_path, hold_link_path, kill_path, hold_exits_path, disarmed_path,
             refusal_path, ready_exits_path)


async def _walk(tmp_path: Path, kind: str) -> list:
    """Every scenario at once, one vehicle each, on one SimBridge; the vehicles walked."""
    from sim_bridge.bridge import SimBridge
    from sim_bridge.config import BridgeConfig

    n = len(SCENARIOS)
    base = free_udp_ports(n)
    cfg = BridgeConfig(vehicles=n, base_port=base, api_bind_base=0, gcs_port=0, seed=3,
                       params={**FAST_PX4, "RTL_RETURN_ALT": 4.0, "COM_OF_LOSS_T": 1.0},
                       spacing_m=6.0)
    async with SimBridge(cfg) as bridge:
        walk = Walk(bridge, base, kind, tmp_path)
        vehicles = [Vehicle(walk, k) for k in range(n)]
        results = await asyncio.gather(*(_run(sc, v) for sc, v in zip(SCENARIOS, vehicles, strict=True)))
    failed = [r for r in results if r is not None]
    assert not failed, failed
    return vehicles


def _check_walk(vehicles: list, caplog) -> None:
    walked = {t for v in vehicles for a in v.agents for t in a.transitions}
    missing = sorted(f"{s.name} -{e.name}-> {t.name}" for s, e, t in set(edges()) - walked)
    assert not missing, missing
    msgs = [r.getMessage() for r in caplog.records]
    # operator HOLD / RESUME never reads as "the vehicle left OFFBOARD" (only the pilot's modes)
    left = [m for m in msgs if "agent 0: vehicle left OFFBOARD" in m]
    assert len(left) == 2, left
    assert math.isfinite(np.sum([len(v.agents) for v in vehicles]))


@pytest.mark.timeout(300)
def test_walk_every_transition_on_the_lockstep_clock(tmp_path, caplog):
    """The walk of every transition with the pymavlink adapter, sim_bridge and the agents on one
    virtual clock (flockctl/sitl/lockstep.py: MAVLink bytes in process, the stalls and time-outs
    of the scenarios on that clock): the same assertions as in real time, in a few seconds."""
    from flockctl.sitl import lockstep

    caplog.set_level(logging.INFO)
    _check_walk(lockstep.run(_walk(tmp_path, "pymavlink")), caplog)


@pytest.mark.realtime
@pytest.mark.timeout(420)
@pytest.mark.parametrize("kind", ["mavsdk"])
async def test_walk_every_transition(tmp_path, kind, caplog):
    """The same walk in real time over real UDP, with the MAVSDK adapter (its own threads: it
    has no virtual clock)."""
    caplog.set_level(logging.INFO)
    _check_walk(await _walk(tmp_path, kind), caplog)


def test_docs_state_diagram_is_the_table():
    doc = (Path(__file__).resolve().parents[2] / "docs" / "agent.md").read_text()
    from flockctl.agent.lifecycle import mermaid

    assert "```mermaid\n" + mermaid() + "\n```" in doc
