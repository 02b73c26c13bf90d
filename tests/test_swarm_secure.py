"""SITL with security on: `flockctl swarm --secure`, and a hostile node that changes nothing.

The CLI flight is real processes on the wall clock (real Zenoh through the runner's router,
MAVLink/UDP with signing required; the realtime lane); the attacks fly in lockstep (one virtual
clock, the bus in memory, the same agents and keys). The hostile node is a raw publisher on the
swarm's key space sending
well-formed, unsigned KILL / HOLD / LAND commands, a later start epoch, and states that
impersonate agent 0 right next to agent 1 (issue 11's attacks, which used to be obeyed).
"""

from __future__ import annotations

import asyncio
import re
import subprocess
import sys

import numpy as np
import pytest
from secure_restart import restart_mid_migration_and_check

from flockctl.swarm import SwarmOptions, make_swarm, run_flight
from flockctl.transport import AgentState, Codec, Command, CommandKind, Lifecycle, StartEpoch

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


@pytest.mark.realtime
def test_swarm_secure_cli_prints_its_router_and_flies(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "flockctl", "swarm", "--secure", "--vehicles", "2", "--duration", "5",
         "--no-plots", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    lines = proc.stdout.splitlines()
    # first what it chose for this host, then the router a monitor or a test can join
    assert lines[0].startswith("hosting: 2 agents, 1 a process"), proc.stdout
    assert re.fullmatch(r"zenoh: tcp/127\.0\.0\.1:\d+", lines[1]), proc.stdout
    assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]
    assert "result: OK" in proc.stdout
    logs = (tmp_path / "logs" / "agent_0.jsonl").read_text()
    assert "security on" in logs
    assert (tmp_path / "keys" / "gcs.key").exists()


async def _hostile(sw, near: list, stop: asyncio.Event) -> int:
    """Well-formed, unsigned attacks put raw on the run's bus (``sw.hub``: a lockstep run's)."""
    swarm = sw.cfg.swarm.name
    codec = Codec(swarm, sw.cfg.swarm.datum.tag, 3)
    now = sw.clock.time
    session = sw.hub
    sent, k = 0, 0
    if True:
        while not stop.is_set():
            k += 1
            for kind in (CommandKind.KILL, CommandKind.HOLD, CommandKind.LAND):
                session.put(f"flock/{swarm}/cmd", codec.encode(Command(kind=kind, command_id=90_000 + 3 * k + kind)))
            session.put(f"flock/{swarm}/epoch", codec.encode(StartEpoch(epoch_id=2 + k, t0_unix_s=now())))
            if near:
                x, y = near[0]
                session.put(f"flock/{swarm}/state/0", codec.encode(AgentState(
                    agent_id=0, seq=0x7FFF0000 + k, t_s=now(), pos_enu_m=(x + 0.3, y, 10.0),
                    lifecycle=Lifecycle.FLOCKING, ref_enu_m=(x + 0.3, y, 10.0))))
            sent += 5
            await asyncio.sleep(0.1)
    return sent


def test_hostile_node_on_a_secure_swarm_changes_nothing(tmp_path):
    opts = SwarmOptions(vehicles=3, duration_s=20.0, out_dir=tmp_path, plots=False, secure=True,
                        lockstep=True)

    async def scenario():
        async with make_swarm(opts) as sw:
            assert await sw.start()
            await sw.fly(4.0)
            near: list = []
            st1 = sw.states.get(1)
            if st1 is not None:
                near.append(st1.pos_enu_m[:2])
            stop = asyncio.Event()
            hostile = asyncio.create_task(_hostile(sw, near, stop))
            await sw.fly(12.0)
            during = sw.truth.latest()
            lifecycles = {i: s.lifecycle for i, s in sw.states.items()}
            stop.set()
            sent = await hostile
            await sw.fly(2.0)
            landed = await sw.land()
            return sw, sent, during, lifecycles, landed

    sw, sent, during, lifecycles, landed = run_flight(opts, scenario())
    res, extra = sw.result()
    assert sent > 300
    assert bool(np.all(during["armed"])) and set(during["modes"]) == {"OFFBOARD"}, during["modes"]
    assert all(lc is Lifecycle.FLOCKING for lc in lifecycles.values()), lifecycles
    assert landed and extra["all_landed"]
    assert all(codes == [0] for codes in extra["agent_exit_codes"].values()), extra["agent_exit_codes"]
    assert np.nanmin(res.metrics["min_separation"]) >= 0.5
    assert extra["bus_counters"]["rejected"].get("auth", 0) > 100
    for i in range(3):
        log = (tmp_path / "logs" / f"agent_{i}.jsonl").read_text()
        assert "REJECTED" in log and "not authenticated" in log
        assert "KILL by operator" not in log and "epoch 3" not in log


def test_secure_agent_restarted_mid_migration_learns_the_command_and_keeps_its_slot(tmp_path):
    """Issue 24: with security on, an agent SIGKILLed during a `migrate 1,0` sent as a command in
    flight (not the epoch's migration) and restarted 3 s later learns the running command from
    the others (the ground station's signed payload, which the agents serve and re-publish)
    within 1 s of its bus opening, joins the frame migrating, and its vehicle is back within 2 m
    of its place in the flock within 10 s of its process being up, then never 3 m from it (sim_bridge truth; the
    interpreter's start before that, 1-8 s on this shared machine, is not the agent's); no agent
    refuses a command. Before, every agent's repeat was its own unsigned copy, refused by all
    ("payload is not authenticated"), and the restarted vehicle stayed behind (24.7 m at LAND
    on PX4). The same on real PX4: tests/px4/test_px4_swarm.py."""
    opts = SwarmOptions(vehicles=5, duration_s=75.0, out_dir=tmp_path, plots=False, secure=True,
                        lockstep=True)
    restart_mid_migration_and_check(opts, k=1)
