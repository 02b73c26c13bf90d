"""Steering on board (flockctl/agent/navigation.py) and the commanded frame it steps
(flockctl/model/navigation.py): command order, agreement between agents, goto profile, late join."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from flockctl.agent.law import FieldLaw
from flockctl.agent.navigation import REPEAT_S, Steering, newer
from flockctl.agent.table import NeighbourArrays
from flockctl.errors import ParameterError
from flockctl.model import ModelParams
from flockctl.model.field import FieldParams
from flockctl.model.navigation import FrameState, NavParams, SteerCommand, frame_step
from flockctl.transport import Command, CommandKind, MemoryBus, MemoryHub, MessageKind

NAV = NavParams()
DT = 0.01


def migrate(cid: int, v=(1.0, 0.0, 0.0)) -> Command:
    return Command(kind=CommandKind.MIGRATE, command_id=cid, vel_enu_m_s=v)


def goto(cid: int, g=(60.0, 0.0, 0.0)) -> Command:
    return Command(kind=CommandKind.GOTO, command_id=cid, goal_enu_m=g)


def test_command_ids_are_ordered_modulo_2_32():
    assert newer(5, None) and newer(6, 5) and not newer(5, 6) and not newer(5, 5)
    assert newer(3, 0xFFFFFFF0)  # wrapped: 3 comes after 0xFFFFFFF0
    assert not newer(0xFFFFFFF0, 3)


def test_older_or_same_command_never_replaces_the_current_one():
    s = Steering(NAV, 2)
    assert s.command == SteerCommand()  # station keeping by default
    assert s.on_command(migrate(10))
    assert s.command == SteerCommand("migrate", (1.0, 0.0))
    assert not s.on_command(migrate(10, (0.0, 1.0, 0.0)))  # a resend: applied once
    assert not s.on_command(goto(9))  # a late re-publication of an older command
    assert s.on_command(goto(11, (5.0, -3.0, 0.0)))
    assert s.command == SteerCommand("goto", (5.0, -3.0))
    assert not s.on_command(Command(kind=CommandKind.HOLD, command_id=12))  # not steering
    s.set_initial(SteerCommand.migrate((2.0, 0.0)))  # the epoch's migration: a bus command won
    assert s.command.kind == "goto"


def test_repeat_every_period_only_with_a_bus_command():
    s = Steering(NAV, 2, SteerCommand.migrate((1.0, 0.0)))
    assert s.repeat(0.0) is None  # the config's migration: every agent has it already
    s.on_command(migrate(3))
    assert s.repeat(100.0).command_id == 3
    assert s.repeat(100.0 + REPEAT_S / 2) is None
    assert s.repeat(100.0 + REPEAT_S).command_id == 3


def test_two_agents_fly_the_same_frame_bit_for_bit():
    """The frame is a pure function of the command, the step and the p(0) centroid: agents that
    got the same commands at the same steps agree exactly (no exchanged state needed)."""
    a, b = Steering(NAV, 2), Steering(NAV, 2)
    c0 = np.array([1.5, -2.0])
    for s in (a, b):
        s.start(late=False)
    for k in range(6000):
        if k == 100:
            a.on_command(migrate(1, (0.7, 0.2, 0.0)))
            b.on_command(migrate(1, (0.7, 0.2, 0.0)))
        if k == 2000:
            a.on_command(goto(2, (30.0, 10.0, 0.0)))
            b.on_command(goto(2, (30.0, 10.0, 0.0)))
        xa, va = a.step(c0, DT)
        xb, vb = b.step(c0, DT)
        assert np.array_equal(xa, xb) and np.array_equal(va, vb)


def test_goto_profile_ramps_cruises_and_stops_on_the_goal():
    goal = np.array([60.0, 0.0])
    c0 = np.array([12.0, 13.0])
    f = FrameState.rest(2)
    cmd = SteerCommand.goto(goal)
    v_prev = f.vel_m_s
    speeds, dist = [], []
    for _ in range(int(120 / DT)):
        f = frame_step(f, cmd, c0, NAV, DT)
        assert np.linalg.norm(f.vel_m_s - v_prev) <= NAV.accel_m_s2 * DT * (1 + 1e-9)  # a ramp
        v_prev = f.vel_m_s
        speeds.append(np.linalg.norm(f.vel_m_s))
        dist.append(np.linalg.norm(goal - (c0 + f.disp_m)))
    assert max(speeds) <= NAV.cruise_speed_m_s + 1e-12
    assert max(speeds) == pytest.approx(NAV.cruise_speed_m_s)
    assert dist[-1] < 1e-6 and speeds[-1] < 1e-6  # arrived, stopped
    assert np.all(np.diff(dist) <= 1e-12)  # never overshoots (the distance only decreases)


def test_nav_params_validated():
    with pytest.raises(ParameterError):
        NavParams(cruise_speed_m_s=0.0)
    with pytest.raises(ParameterError):
        SteerCommand("goto", None)


def test_join_estimates_the_frame_from_the_others():
    """A restarted agent (its p(0) kept) takes X from the others' references and p(0): they sit
    at p(0) + X + D_j, so the estimate is X + mean D_j; a fresh joiner (p(0) taken now) is
    anchored where it joined (its anchor shift is that X)."""
    rng = np.random.default_rng(0)
    p0 = rng.uniform(0, 20, (8, 2))
    x = np.array([35.0, -4.0])
    d = rng.normal(0, 0.3, (8, 2))
    ref = p0 + x + d
    s = Steering(NAV, 2)
    s.on_command(migrate(4))
    s.start(late=True)
    assert s.joining
    s.join(ref, p0, None, DT)
    assert not s.joining
    np.testing.assert_allclose(s.frame.disp_m, x + d.mean(axis=0))
    np.testing.assert_allclose(s.frame.vel_m_s, [1.0, 0.0])  # what the command asks there
    disp, v = s.step(None, DT)
    np.testing.assert_allclose(disp, x + d.mean(axis=0))
    fresh = Steering(NAV, 2)
    fresh.start(late=True, fresh_pos0=True)
    fresh.join(ref, p0, None, DT)
    disp, _ = fresh.step(None, DT)
    np.testing.assert_allclose(disp, 0.0, atol=1e-12)  # anchored at its own (new) p(0)
    nobody = Steering(NAV, 2)
    nobody.start(late=True)
    nobody.on_command(migrate(4))
    nobody.join(np.full((2, 2), np.nan), p0[:2], None, DT)
    assert nobody.joining  # nobody to learn from: keeps trying
    disp, v = nobody.step(None, DT)
    assert disp is None  # X unknown: the law anchors the reference where it is
    assert 0 < v[0] <= NAV.accel_m_s2 * DT + 1e-12  # ramping to the migration it knows


def test_late_joiner_learns_the_current_command_over_the_bus():
    """A flocking agent re-publishes its current command (same id, the payload it received); a
    joiner's bus delivers it once and its Steering takes it; an older command it may also hear
    (a lagging or hostile sender) is refused by the bus and would not replace it either."""

    async def main():
        hub = MemoryHub()
        async with (MemoryBus(hub, "s", 1, 0x1234) as old, MemoryBus(hub, "s", 2, 0x1234) as new):
            flying = Steering(NAV, 2)
            flying.on_command(goto(50, (10.0, 5.0, 0.0)))
            joiner = Steering(NAV, 2)
            rep = flying.repeat(0.0)
            old.publish_command(rep)
            old.publish_command(migrate(40))  # an older one, re-published by a lagging agent
            assert old.repeat_command(rep.command_id)  # a resend: de-duplicated by the bus
            assert not old.repeat_command(40)  # not the command it holds: nothing sent
            got = []
            async with asyncio.timeout(2.0):
                while new.counters().received[MessageKind.COMMAND] < 3:
                    got += [e for e in new.poll_events() if isinstance(e, Command)]
                    await asyncio.sleep(0.01)
            await asyncio.sleep(0.05)
            got += [e for e in new.poll_events() if isinstance(e, Command)]
            assert [c.command_id for c in got] == [50]
            assert new.counters().rejected["stale"] == 1 and new.counters().duplicates == 1
            joiner.on_command(migrate(40))
            for c in got:
                joiner.on_command(c)
            assert joiner.command == SteerCommand("goto", (10.0, 5.0))
            assert not joiner.on_command(migrate(40))

    asyncio.run(main())


def _arrays(k: int, m: int = 2) -> NeighbourArrays:
    z = np.zeros((k, m))
    return NeighbourArrays(np.arange(k), z, np.zeros((k, 3)), z, z, np.zeros(k), np.zeros(k), z)


def test_field_law_flies_exactly_the_commanded_velocity():
    """The agent's law alone (no neighbour), its vehicle ideal: after the ramp (1 m/s at
    0.2 m/s^2: 5 s) the command is exactly the migration; no command: zero."""
    law = FieldLaw(ModelParams().with_(model="position"), FieldParams())
    pos = np.zeros(2)
    law.reset(pos, t_s=0.0)
    s = Steering(NAV, 2)
    s.on_command(migrate(1))
    s.start(late=False)
    nb = _arrays(0)
    for k in range(1, 201):  # 10 s at 20 Hz
        out = law.step(pos, np.zeros(2), nb, k * 0.05, 0.05, steering=s)
        pos = pos + out.vel_cmd_m_s * 0.05
    np.testing.assert_allclose(out.vel_cmd_m_s, [1.0, 0.0], atol=1e-3)  # tracking residue only
    still = FieldLaw(ModelParams().with_(model="position"), FieldParams())
    still.reset(np.zeros(2), t_s=0.0)
    out = still.step(np.zeros(2), np.zeros(2), nb, 5.0, 0.05)
    np.testing.assert_allclose(out.vel_cmd_m_s, 0.0, atol=1e-12)


def test_agent_config_nav_section(tmp_path):
    from flockctl.agent.config import load_agent_config
    from flockctl.errors import ConfigError

    assert load_agent_config(None).nav == NavParams()
    f = tmp_path / "swarm.toml"
    f.write_text("[nav]\ncruise_speed_m_s = 2.0\n")
    assert load_agent_config(f).nav == NavParams(cruise_speed_m_s=2.0)
    f.write_text("[nav]\ncruise = 2.0\n")
    with pytest.raises(ConfigError) as exc:
        load_agent_config(f)
    assert exc.value.key == "nav.cruise" and str(f) in str(exc.value)
