"""`flockctl gcs`: the ground-station commands reach agents over real Zenoh."""

import asyncio
import sys
import time

import pytest
from lost_vehicle import free_port, gcs

from flockctl.agent import load_agent_config
from flockctl.transport import AgentState, Command, CommandKind, Lifecycle, ZenohBus, ZenohConfig


@pytest.mark.realtime  # the gcs CLI's processes over real Zenoh
@pytest.mark.timeout(180)
def test_gcs_commands_and_status():
    cfg = load_agent_config(None)
    port = free_port()
    zc = ZenohConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    client = ["--zenoh-mode", "peer", "--no-multicast", "--zenoh-connect", f"tcp/127.0.0.1:{port}"]

    async def main():
        async with ZenohBus(cfg.swarm.name, 5, cfg.swarm.datum, config=zc, dims=3) as bus:
            stop = asyncio.Event()

            async def publish():
                seq = 0
                while not stop.is_set():
                    seq += 1
                    bus.publish_state(AgentState(agent_id=5, seq=seq, t_s=time.time(),
                                                 pos_enu_m=(1.0, 2.0, 10.0),
                                                 lifecycle=Lifecycle.FLOCKING))
                    await asyncio.sleep(0.1)

            pub = asyncio.create_task(publish())
            rc, out = await gcs("status", "--wait", "3", *client)
            assert rc == 0, out
            assert "agent   5" in out and "FLOCKING" in out
            got: list[Command] = []
            for action, extra in (("hold", []), ("migrate", ["1,0.5"]), ("goto", ["60,-5"]), ("station", []),
                                  ("land", ["--target", "5"])):
                rc, out = await gcs(action, *extra, *client)
                assert rc == 0 and "acknowledged by 1 agent(s) [5]" in out, out  # agent 5's bus acked it
            # no agent 6: re-sent for 5 s, then exit 1 naming who never acknowledged
            rc, out = await gcs("kill", "--target", "6", *client)
            assert rc == 1 and "no acknowledgement from [6]" in out, out
            async with asyncio.timeout(10):
                while len(got) < 5:
                    ev = await bus.next_event()
                    if isinstance(ev, Command):
                        got.append(ev)
            await asyncio.sleep(1.0)
            assert not [e for e in bus.poll_events() if isinstance(e, Command)]  # no KILL for 6
            stop.set()
            await pub
            return got

    got = asyncio.run(main())
    assert [c.kind for c in got] == [CommandKind.HOLD, CommandKind.MIGRATE, CommandKind.GOTO,
                                     CommandKind.MIGRATE, CommandKind.LAND]
    assert got[1].vel_enu_m_s[:2] == (1.0, 0.5)
    assert got[2].goal_enu_m[:2] == (60.0, -5.0) and got[2].vel_enu_m_s is None
    assert got[3].vel_enu_m_s == (0.0, 0.0, 0.0)  # station: the frame ramps to rest
    # the KILL for agent 6 never reached agent 5; the re-sends of each command were de-duplicated


def test_gcs_bad_input_is_a_clear_error():
    import subprocess

    r = subprocess.run([sys.executable, "-m", "flockctl", "gcs", "migrate", "fast"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "VX,VY" in r.stderr
