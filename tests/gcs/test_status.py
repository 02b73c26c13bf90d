"""The live terminal status of ``flockctl swarm`` (rich on a TTY, plain lines otherwise)."""

from __future__ import annotations

import asyncio
import io
import time
from types import SimpleNamespace

from rich.console import Console

from flockctl.gcs.monitor import Monitor
from flockctl.gcs.status import SwarmStatus, status_line
from flockctl.transport import AgentState, Lifecycle, StartEpoch


def fake_swarm(phase="flocking"):
    now = time.time()
    return SimpleNamespace(phase=phase, epoch=StartEpoch(epoch_id=1, t0_unix_s=now - 12.0), n=3,
                           opts=SimpleNamespace(duration_s=100.0),
                           cfg=SimpleNamespace(agent=SimpleNamespace(law="field"))), now


def fed_monitor(now):
    m = Monitor()
    for k in range(10):
        for i in range(3):
            life = Lifecycle.HOLD if i == 2 else Lifecycle.FLOCKING
            m.on_event(AgentState(agent_id=i, seq=k, t_s=now - 1 + 0.1 * k,
                                  pos_enu_m=(3.0 * i + 0.1 * k, 0.0, 10.0), lifecycle=life), now - 1 + 0.1 * k)
        m.tick(now - 1 + 0.1 * k)
    return m


def test_plain_line_names_phase_states_and_metrics():
    sw, now = fake_swarm()
    line = status_line(sw, fed_monitor(now).snapshot(), now_unix_s=now)
    assert "flocking  12.0 / 100 s" in line or "flocking 12.0 / 100 s" in line
    # the flight time is read at now_unix_s: three seconds on, 15 s
    assert "flocking  15.0 / 100 s" in status_line(sw, fed_monitor(now).snapshot(), now_unix_s=now + 3.0)
    assert "FLOCKING 2" in line and "HOLD 1" in line
    assert "gamma 1.000" in line and "min sep 3.00 m" in line and "dispersion 0.000" in line


def test_rich_screen_lists_every_agent_and_the_url():
    sw, now = fake_swarm()
    st = SwarmStatus(sw, fed_monitor(now), url="http://127.0.0.1:8470/", recording="out/x.mcap",
                     stream=io.StringIO(), tty=True)
    buf = io.StringIO()
    Console(file=buf, width=110, color_system=None).print(st.render())
    text = buf.getvalue()
    assert "3 vehicles, field law" in text and "flocking" in text
    assert text.count("FLOCKING") == 2 and "HOLD" in text
    assert "monitor http://127.0.0.1:8470/" in text and "recording out/x.mcap" in text


async def test_not_a_tty_prints_plain_lines_at_phase_changes():
    sw, now = fake_swarm("take-off")
    out = io.StringIO()
    async with SwarmStatus(sw, fed_monitor(now), url="http://h:1/", stream=out, tty=False) as st:
        await asyncio.sleep(0.1)
        sw.phase = "flocking"
        await asyncio.sleep(0.7)
    lines = out.getvalue().splitlines()
    assert lines[0] == "swarm: monitor at http://h:1/"
    assert "take-off" in lines[1] and "flocking" in lines[2] and st.lines == 2


def test_a_lost_vehicle_is_named_in_the_line_and_on_the_screen():
    sw, now = fake_swarm()
    m = fed_monitor(now)
    hold = {"mode": "HOLD", "armed": True, "heartbeat": True}
    for k in range(40):  # agent 1 silent for 4 s while its vehicle (system 2) holds in the air
        t = now + 0.1 * k
        for i in (0, 2):
            m.on_event(AgentState(agent_id=i, seq=20 + k, t_s=t, pos_enu_m=(3.0 * i, 0.0, 10.0),
                                  lifecycle=Lifecycle.FLOCKING), t)
        m.on_vehicle(2, {**hold, "in_air": True}, t)
        m.tick(t)
    line = status_line(sw, m.snapshot(), now_unix_s=now + 4.0)
    assert "LOST vehicle 2 HOLD" in line, line
    buf = io.StringIO()
    Console(file=buf, width=110, color_system=None).print(
        SwarmStatus(sw, m, stream=io.StringIO(), tty=True).render())
    assert "LOST HOLD left" in buf.getvalue()
