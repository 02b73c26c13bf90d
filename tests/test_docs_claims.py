"""Documented claims, checked: the README's Quick start holds exactly its two commands; the
relay threshold in `flockctl swarm --help` is the code's; the agent publishes p(0) when the epoch
is announced, before t0 (docs/agent.md)."""

from __future__ import annotations

import asyncio
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from flockctl import clock as _clock
from flockctl.agent.config import load_agent_config
from flockctl.agent.runner import Agent
from flockctl.autopilot import open_link
from flockctl.swarm import RELAY_AUTO_N
from flockctl.transport import (
    Command,
    CommandKind,
    InitialPosition,
    Lifecycle,
    MemoryBus,
    MemoryHub,
    StartEpoch,
)
from sim_bridge.bridge import SimBridge
from sim_bridge.config import BridgeConfig

ROOT = Path(__file__).resolve().parents[1]


def test_readme_quick_start_holds_exactly_two_commands():
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```sh\n(.*?)```", section, re.S)
    assert len(blocks) == 1
    lines = [ln for ln in blocks[0].splitlines() if ln.strip()]
    assert lines == ["python3 -m pip install -e '.[test]' && flockctl swarm", "python3 -m pytest"]


def test_swarm_help_states_the_relay_threshold_of_the_code():
    out = subprocess.run([sys.executable, "-m", "flockctl", "swarm", "--help"], capture_output=True,
                         text=True, timeout=60).stdout
    m = re.search(r"auto = on\s+above\s+(\d+)\s+vehicles", " ".join(out.split()))
    assert m and int(m.group(1)) == RELAY_AUTO_N == 10


@pytest.mark.timeout(120)
@pytest.mark.lockstep
async def test_agent_publishes_p0_when_the_epoch_is_announced_before_t0(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        base = s.getsockname()[1]
    bcfg = BridgeConfig(vehicles=1, base_port=base, api_bind_base=0, gcs_port=0, seed=8,
                        params={"MIS_TAKEOFF_ALT": 1.0, "MPC_TKO_SPEED": 3.0, "MPC_LAND_SPEED": 2.0,
                                "COM_DISARM_LAND": 0.5})
    acfg = load_agent_config(None, altitude_m=2.5, state_dir=str(tmp_path))
    hub = MemoryHub()
    async with SimBridge(bcfg):
        link = open_link(f"udpin:127.0.0.1:{base}", "pymavlink", options=acfg.link)
        async with (link, MemoryBus(hub, acfg.swarm.name, 1, acfg.swarm.datum) as bus,
                    MemoryBus(hub, acfg.swarm.name, None, acfg.swarm.datum) as gcs):
            agent = Agent(1, acfg, link, bus)
            run = asyncio.create_task(agent.run())
            try:
                async with asyncio.timeout(60):
                    while agent.s.lifecycle is not Lifecycle.READY:
                        if agent.s.lifecycle is Lifecycle.IDLE:
                            gcs.publish_command(Command(kind=CommandKind.START, command_id=1))
                        await asyncio.sleep(0.3)
                    gcs.poll_events()
                    t0 = _clock.now() + 3.0
                    announced = _clock.now()
                    gcs.publish_start(StartEpoch(epoch_id=1, t0_unix_s=t0))
                    while True:
                        ev = await gcs.next_event()
                        if isinstance(ev, InitialPosition) and ev.agent_id == 1:
                            got = _clock.now()
                            break
                assert got - announced < 0.5 and got < t0 - 2.0  # at the announcement, not at t0
                assert agent.s.lifecycle is Lifecycle.READY  # still hovering
            finally:
                gcs.publish_command(Command(kind=CommandKind.LAND, command_id=2))
                async with asyncio.timeout(40):
                    await run
