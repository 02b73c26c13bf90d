"""The agent tick's small conversions, pinned to the numpy forms they replaced: the setpoint's
ENU -> NED (frames.enu_to_ned) and the published state's tuples (the bytes on the bus)."""

from __future__ import annotations

import asyncio
import math

import msgspec
import numpy as np

from flockctl.agent.config import load_agent_config
from flockctl.agent.lifecycle import State
from flockctl.agent.runner import Agent
from flockctl.frames import enu_to_ned
from flockctl.transport import Lifecycle, MemoryBus, MemoryHub, StartEpoch


class _Link:
    """The two calls the parts under test make of a link: a fresh fix, and the setpoint."""

    def __init__(self) -> None:
        self.sent: list[tuple[float, float, float]] = []

    def telemetry(self):
        class T:
            has_position = True
            position_monotonic_s = 0.0
        return T()

    async def set_velocity_ned(self, vn, ve, vd, yaw_rad=None):
        self.sent.append((vn, ve, vd))


class _Clock:
    def time(self) -> float:
        return 1_766_400_000.25

    def monotonic(self) -> float:
        return 0.05


def _cases(rng):
    edge = [0.0, -0.0, 1e-300, -3.0, 2.5, 1.0 / 3.0, math.pi]
    for _ in range(200):
        yield np.where(rng.random(3) < 0.2, rng.choice(edge, 3), rng.normal(0, 3, 3))


def test_send_is_enu_to_ned_in_floats():
    link = _Link()
    agent = Agent(1, load_agent_config(None), link, bus=None, clock=_Clock())
    rng = np.random.default_rng(7)
    for v in _cases(rng):
        asyncio.run(agent._send(v))
        ned = enu_to_ned(v)
        want = (float(ned[0]), float(ned[1]), float(ned[2]))
        got = link.sent[-1]
        assert all(type(x) is float for x in got)
        assert np.array(got).tobytes() == np.array(want).tobytes()  # -0.0 included


def test_published_state_is_the_tuples_of_before():
    """The state an agent publishes (with and without a reference): the same fields, and the
    same bytes on the bus, as ``tuple(float(x) for x in ...)`` of the numpy arrays gave."""
    async def main():
        cfg = load_agent_config(None)
        async with MemoryBus(MemoryHub(), cfg.swarm.name, 1, cfg.swarm.datum) as bus:
            agent = Agent(1, cfg, _Link(), bus, clock=_Clock())
            agent.s.epoch = StartEpoch(epoch_id=1, t0_unix_s=1_766_400_000.0)
            states, publish = [], bus.publish_state
            bus.publish_state = lambda st: states.append(st) or publish(st)
            rng = np.random.default_rng(11)
            for i, pos in enumerate(_cases(rng)):
                flocking = i % 2 == 0
                agent.s.own_pos_m = pos
                agent.state = State.FLOCKING if flocking else State.READY
                agent.s.lifecycle = Lifecycle.FLOCKING if flocking else Lifecycle.READY
                agent.s.ref_pos_m = rng.normal(0, 5, agent.dim) if flocking else None
                agent._publish()
                r = np.array(pos, dtype=float)
                if flocking:
                    r[: agent.s.ref_pos_m.size] = agent.s.ref_pos_m
                st = states[-1]
                want = msgspec.structs.replace(st, pos_enu_m=tuple(float(x) for x in pos),
                                           ref_enu_m=tuple(float(x) for x in r) if flocking else None)
                assert st == want and (st.ref_enu_m is not None) == flocking
                assert all(type(x) is float for x in (*st.pos_enu_m, *(st.ref_enu_m or ())))
                assert bus._codec.encode(st) == bus._codec.encode(want)
            assert len(states) == 200
    asyncio.run(main())


def test_record_row_neighbour_delay_is_np_mean(tmp_path):
    """The flight record's nbr_delay_s (a sum over the neighbours / K) is np.mean's text."""
    from flockctl.agent.record import read_record
    from flockctl.transport import AgentState

    cfg = load_agent_config(None, record_dir=str(tmp_path))
    agent = Agent(1, cfg, _Link(), bus=None, clock=_Clock())
    rng = np.random.default_rng(5)
    want = []
    for k in range(1, 40):
        agent.table.entries.clear()
        for i in range(2, k + 2):
            agent.table.update_state(AgentState(
                agent_id=i, seq=1, t_s=_Clock().time() - float(rng.uniform(0, 0.3)),
                pos_enu_m=(float(i), 0.0, 10.0), lifecycle=Lifecycle.FLOCKING), 0.0)
        nbrs = agent.table.arrays(0.05)
        agent._row = {"wall": _Clock().time(), "nbrs": nbrs}
        agent._write_record()
        want.append(f"{float(np.mean(_Clock().time() - nbrs.ref_t_s)):.6g}")
    agent.recorder.close()
    got = read_record(tmp_path / "agent_1.csv")["nbr_delay_s"]
    assert [f"{x:.6g}" for x in got] == want


def test_a_p0_heard_before_its_epoch_is_in_the_table_at_t0():
    """A neighbour's p(0) can reach the agent before the epoch it belongs to (the bus hands over
    what each key received in turn, p(0)s first). The event handler drops a p(0) of an epoch it
    does not know; on the epoch the agent takes the bus's own p(0)s of it. Before, a host of 25
    on a SITL rig knew 6-45 of its 49 neighbours' p(0)s at t0 where its bus held all 49."""
    from flockctl.transport import InitialPosition

    async def main():
        cfg = load_agent_config(None)
        name, datum = cfg.swarm.name, cfg.swarm.datum
        hub = MemoryHub()
        async with (MemoryBus(hub, name, 1, datum) as bus, MemoryBus(hub, name, 2, datum) as nb,
                    MemoryBus(hub, name, 3, datum) as nb3, MemoryBus(hub, name, None, datum) as gcs):
            agent = Agent(1, cfg, _Link(), bus, clock=_Clock())
            nb.publish_initial(InitialPosition(agent_id=2, epoch_id=1, pos0_enu_m=(3.0, 4.0, 5.0)))
            nb3.publish_initial(InitialPosition(agent_id=3, epoch_id=7, pos0_enu_m=(9.0, 9.0, 5.0)))
            async with asyncio.timeout(2.0):
                while len(bus.initials()) < 2:
                    await asyncio.sleep(0.01)
            agent._on_events(bus.poll_events())  # no epoch yet: the handler keeps no p(0)
            assert 2 not in agent.table.pos0
            gcs.publish_start(StartEpoch(epoch_id=1, t0_unix_s=1_766_400_001.0))
            async with asyncio.timeout(2.0):
                while agent.s.epoch is None:
                    agent._on_events(bus.poll_events())
                    await asyncio.sleep(0.01)
            assert agent.table.pos0[2].tolist() == [3.0, 4.0, 5.0][: agent.dim]
            assert set(bus.initials(1)) == {2} and 3 not in agent.table.pos0  # another epoch's: not
    asyncio.run(main())
