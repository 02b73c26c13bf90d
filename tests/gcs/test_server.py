"""The ground station's JSON API and page over real HTTP on loopback, fed by in-memory agents.

The agents here are MemoryBus publishers that answer commands the way the real agent's
lifecycle does (HOLD -> HOLD, RESUME -> FLOCKING, ...); the real agents are in
test_browser_swarm.py. One test drives the page in headless Chromium (skips without it).
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time

import aiohttp
import pytest

from flockctl.frames import Datum
from flockctl.gcs.monitor import Monitor, MonitorParams
from flockctl.gcs.server import WebServer, is_loopback, parse_bind
from flockctl.gcs.station import GroundStation
from flockctl.transport import AgentState, Codec, Command, CommandKind, Lifecycle, MemoryBus, MemoryHub

DATUM = Datum(47.397742, 8.545594, 488.0)
SWARM = "demo"
REACT = {CommandKind.HOLD: Lifecycle.HOLD, CommandKind.RESUME: Lifecycle.FLOCKING,
         CommandKind.LAND: Lifecycle.LANDING, CommandKind.RTL: Lifecycle.RTL,
         CommandKind.KILL: Lifecycle.FAULT, CommandKind.START: Lifecycle.ARMING}


class FakeAgents:
    """n agents on a MemoryHub publishing at rate_hz; they obey commands (lifecycle only)."""

    def __init__(self, hub: MemoryHub, n: int, rate_hz: float = 20.0):
        self.hub, self.n, self.rate_hz = hub, n, rate_hz
        self.life = {i: Lifecycle.FLOCKING for i in range(n)}
        self.got: dict[int, list[Command]] = {i: [] for i in range(n)}
        self.silent: set[int] = set()

    async def run(self) -> None:
        async with contextlib_stack(MemoryBus(self.hub, SWARM, i, DATUM) for i in range(self.n)) as buses:
            seq = 0
            while True:
                seq += 1
                t = time.time()
                for i, b in enumerate(buses):
                    for ev in b.poll_events():
                        if isinstance(ev, Command):
                            self.got[i].append(ev)
                            if ev.kind in REACT:
                                self.life[i] = REACT[ev.kind]
                    if i not in self.silent:
                        b.publish_state(AgentState(agent_id=i, seq=seq, t_s=t,
                                                   pos_enu_m=(3.0 * i + 0.5 * seq / self.rate_hz, 0.0, 10.0),
                                                   lifecycle=self.life[i]))
                await asyncio.sleep(1.0 / self.rate_hz)


class contextlib_stack:
    def __init__(self, cms):
        import contextlib

        self._cms = list(cms)
        self._stack = contextlib.AsyncExitStack()

    async def __aenter__(self):
        return [await self._stack.enter_async_context(c) for c in self._cms]

    async def __aexit__(self, *exc):
        await self._stack.aclose()


async def started(n: int = 4, token: str | None = None):
    hub = MemoryHub()
    agents = FakeAgents(hub, n)
    bus = MemoryBus(hub, SWARM, None, DATUM)
    await bus.__aenter__()
    station = GroundStation(bus, Monitor(MonitorParams(swarm=SWARM, datum=(47.397742, 8.545594, 488.0))))
    await station.__aenter__()
    web = WebServer(station, "127.0.0.1", 0, token)
    await web.__aenter__()
    task = asyncio.create_task(agents.run())

    async def stop():
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await web.__aexit__(None, None, None)
        await station.__aexit__(None, None, None)
        await bus.__aexit__(None, None, None)

    return hub, agents, station, web, stop


async def wait_until(pred, timeout_s=5.0, what="condition"):
    async with asyncio.timeout(timeout_s):
        while not await pred():
            await asyncio.sleep(0.05)


async def test_state_and_commands_over_http():
    hub, agents, station, web, stop = await started(4)
    base = f"http://127.0.0.1:{web.port}"
    try:
        async with aiohttp.ClientSession() as http:
            async def state():
                async with http.get(base + "/api/state") as r:
                    assert r.status == 200
                    return await r.json()

            async def four():
                return len((await state())["agents"]) == 4
            await wait_until(four)
            st = await state()
            a = st["agents"][0]
            assert a["id"] == 0 and a["lifecycle"] == "FLOCKING" and len(a["pos_enu_m"]) == 3
            assert 0 <= a["age_s"] < 1.0 and {"metrics", "alerts"} <= set(st)
            # hold all: one wire command, de-duplicated resends, acknowledged by every agent
            async with http.post(base + "/api/command", json={"kind": "hold"}) as r:
                assert r.status == 200
                cid = (await r.json())["id"]

            async def acked():
                async with http.get(f"{base}/api/command/{cid}") as r:
                    rec = await r.json()
                return [v["state"] for v in rec["acks"].values()] == ["acked"] * 4
            await wait_until(acked)
            await asyncio.sleep(0.6)  # the resends have gone out
            assert all(len(agents.got[i]) == 1 for i in range(4)), agents.got  # de-duplicated
            # a repeat with the client's id does no harm: same id, no second delivery
            body = {"kind": "resume", "targets": [1, 2], "id": "op-7"}
            async with http.post(base + "/api/command", json=body) as r:
                first = await r.json()
            async with http.post(base + "/api/command", json=body) as r:
                again = await r.json()
            assert first["id"] == again["id"] == "op-7"
            assert first["command"]["wire_ids"] == again["command"]["wire_ids"]
            await asyncio.sleep(0.8)
            assert [len(agents.got[i]) for i in range(4)] == [1, 2, 2, 1]
            assert agents.life == {0: Lifecycle.HOLD, 1: Lifecycle.FLOCKING, 2: Lifecycle.FLOCKING,
                                   3: Lifecycle.HOLD}
            # migrate carries its velocity
            async with http.post(base + "/api/command", json={"kind": "migrate", "velocity": [1, -0.5]}) as r:
                assert r.status == 200
            await asyncio.sleep(0.3)
            mig = agents.got[0][-1]
            assert mig.kind is CommandKind.MIGRATE and mig.vel_enu_m_s[:2] == (1.0, -0.5)
            # goto carries its goal; station is a migration at 0 m/s; both in the state's steering
            async with http.post(base + "/api/command", json={"kind": "goto", "goal": [30, -12.5]}) as r:
                assert r.status == 200
                assert (await r.json())["command"]["goal"] == [30.0, -12.5]
            await asyncio.sleep(0.3)
            go = agents.got[0][-1]
            assert go.kind is CommandKind.GOTO and go.goal_enu_m[:2] == (30.0, -12.5)
            steer = (await state())["steering"]
            assert steer["kind"] == "goto" and steer["goal_enu_m"] == [30.0, -12.5]
            c = steer["centroid_enu_m"]
            assert steer["distance_m"] == pytest.approx(((c[0] - 30) ** 2 + (c[1] + 12.5) ** 2) ** 0.5, abs=0.02)
            async with http.post(base + "/api/command", json={"kind": "station"}) as r:
                assert r.status == 200
            await asyncio.sleep(0.3)
            st_cmd = agents.got[0][-1]
            assert st_cmd.kind is CommandKind.MIGRATE and st_cmd.vel_enu_m_s == (0.0, 0.0, 0.0)
            assert (await state())["steering"]["kind"] == "station"
            # bad requests: 400 with a reason, nothing sent
            sent = sum(len(v) for v in agents.got.values())
            for bad in ({"kind": "explode"}, {"kind": "migrate"}, {"kind": "hold", "targets": []},
                        {"kind": "hold", "targets": [70000]}, {"kind": "migrate", "velocity": [1e9, 0]},
                        [1, 2], {"kind": "hold", "id": "<script>"}, {"kind": "goto"},
                        {"kind": "goto", "goal": [1e6, 0]}, {"kind": "goto", "goal": [float("nan"), 0]},
                        {"kind": "goto", "goal": [1, 2, 3]}, {"kind": "hold", "goal": [1, 2]},
                        {"kind": "station", "velocity": [1, 0]}, {"kind": "station", "goal": [1, 0]}):
                async with http.post(base + "/api/command", json=bad) as r:
                    assert r.status == 400, bad
                    assert "error" in await r.json()
            async with http.post(base + "/api/command", data=b"{not json") as r:
                assert r.status == 400
            await asyncio.sleep(0.3)
            assert sum(len(v) for v in agents.got.values()) == sent
            # alerts: acknowledge all
            agents.silent.add(3)
            async def has_alert():
                return any(al["agent"] == 3 for al in (await state())["alerts"])
            await wait_until(has_alert, 5.0)
            async with http.post(base + "/api/alerts/ack", json={}) as r:
                assert (await r.json())["acknowledged"] >= 1
            assert not [al for al in (await state())["alerts"] if al["agent"] == 3 and al["kind"] == "stale"]
            # the WebSocket pushes the same JSON, at least 5 times a second
            async with http.ws_connect(base + "/api/ws") as ws:
                t0 = time.monotonic()
                n = 0
                while time.monotonic() - t0 < 1.0:
                    msg = await ws.receive(timeout=1.0)
                    json.loads(msg.data)
                    n += 1
                assert n >= 5
    finally:
        await stop()


async def test_token_required_off_loopback_and_when_set():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5") and not is_loopback("")
    assert parse_bind("8470") == ("127.0.0.1", 8470) and parse_bind("0.0.0.0:1") == ("0.0.0.0", 1)
    assert WebServer(None, "0.0.0.0", 1).token  # another interface: a token is made up
    assert WebServer(None, "127.0.0.1", 1).token is None
    hub, agents, station, web, stop = await started(1, token="s3cret")
    base = f"http://127.0.0.1:{web.port}"
    try:
        async with aiohttp.ClientSession() as http:
            for path in ("/", "/api/state"):
                async with http.get(base + path) as r:
                    assert r.status == 401
            async with http.post(base + "/api/command", json={"kind": "kill"}) as r:
                assert r.status == 401
            async with http.get(base + "/api/state?token=wrong") as r:
                assert r.status == 401
            async with http.get(base + "/api/state", headers={"Authorization": "Bearer s3cret"}) as r:
                assert r.status == 200
            async with http.get(base + "/?token=s3cret") as r:
                assert r.status == 200 and "flockctl ground station" in await r.text()
            async with http.get(base + "/static/app.js") as r:  # no data in it: served freely
                assert r.status == 200
            await asyncio.sleep(0.3)
            assert agents.got[0] == []  # the unauthorised kill never went out
            assert web.url.endswith("?token=s3cret")
    finally:
        await stop()


async def test_cli_commands_go_through_a_running_ground_station(tmp_path):
    hub, agents, station, web, stop = await started(2)
    base = f"http://127.0.0.1:{web.port}"
    try:
        await asyncio.sleep(0.5)
        # the config's swarm name must match the station's: write a config for "demo"
        cfg = str(tmp_path / "demo.toml")
        with open(cfg, "w") as fh:
            fh.write('[swarm]\nname = "demo"\n')
        t0 = time.monotonic()
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "flockctl", "gcs", "land", "--target", "1", "--via", base,
            "--config", cfg, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT)
        out, _ = await proc.communicate()
        assert proc.returncode == 0, out
        assert b"via" in out and b"LAND" in out
        await asyncio.sleep(0.3)
        assert [c.kind for c in agents.got[1]] == [CommandKind.LAND] and agents.got[0] == []
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "flockctl", "gcs", "status", "--via", base, "--config", cfg,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT)
        out, _ = await proc.communicate()
        assert proc.returncode == 0 and b"agent   1  LANDING" in out, out
        del t0
    finally:
        await stop()


def test_page_in_headless_chromium(tmp_path):
    """The page with fake agents: table, map, selection, kill confirmation, hostile payloads."""
    from .browser import browser_or_skip, run_page_test, wait_for

    drv = browser_or_skip()
    rows = "[...document.querySelectorAll('#agents tbody tr')]"

    async def main():
        hub, agents, station, web, stop = await started(5)
        try:
            await asyncio.to_thread(drv.get, web.url)
            await asyncio.to_thread(wait_for, drv, f"{rows}.length === 5", 10, "5 rows")
            # select agents 1 and 3, then Kill: nothing happens before the confirmation
            for i in (1, 3):
                await asyncio.to_thread(lambda i=i: drv.find_element(
                    "css selector", f"#agents tbody tr[data-id='{i}'] input.sel").click())
            assert "1, 3" in drv.find_element("id", "target-label").text
            await asyncio.to_thread(lambda: drv.find_element("id", "cmd-kill").click())
            await asyncio.sleep(0.5)
            assert all(v == [] for v in agents.got.values())
            assert "agents 1, 3" in drv.find_element("id", "confirm-text").text
            await asyncio.to_thread(lambda: drv.find_element("id", "confirm-yes").click())
            await asyncio.to_thread(
                wait_for, drv, f"{rows}.filter(r => r.className.includes('fault')).length === 2", 5, "2 FAULT")
            assert [len(agents.got[i]) for i in range(5)] == [0, 1, 0, 1, 0]
            # one agent's own actions on its row, each asked first, to that agent only (the
            # selection of 1 and 3 does not matter): Leave = LAND, Home = RTL
            for aid, kind, want, words in ((4, "land", CommandKind.LAND, "LEAVE the flock: agent 4"),
                                           (0, "rtl", CommandKind.RTL, "HOME: agent 0")):
                await asyncio.to_thread(lambda aid=aid, kind=kind: drv.find_element(
                    "css selector", f"#agents tbody tr[data-id='{aid}'] button[data-akind='{kind}']").click())
                await asyncio.sleep(0.5)
                assert len(agents.got[aid]) == 0
                assert drv.find_element("id", "confirm-text").text.startswith(words)
                await asyncio.to_thread(lambda: drv.find_element("id", "confirm-yes").click())
                life = {CommandKind.LAND: "LANDING", CommandKind.RTL: "RTL"}[want]
                await asyncio.to_thread(
                    wait_for, drv, f"{rows}.find(r => r.dataset.id === '{aid}').children[2].textContent"
                    f" === '{life}'", 5, f"agent {aid} {life}")
                assert [c.kind for c in agents.got[aid]] == [want]
                assert agents.got[aid][0].target == aid
            assert [len(agents.got[i]) for i in range(5)] == [1, 1, 0, 1, 1]
            # hostile payloads on the key space: counted, shown, the page keeps updating
            u0 = drv.execute_script("return window.__flock.updates")
            for data in (b"", b"\x00" * 300, b"<img src=x onerror=alert(1)>", bytes(range(40))):
                hub.put(f"flock/{SWARM}/state/2", data)
            hub.put(f"flock/{SWARM}/state/<b>x</b>", b"garbage")
            hub.put(f"flock/{SWARM}/cmd", b"\x01\x04\x00\x01")
            await asyncio.to_thread(wait_for, drv,
                                    "document.getElementById('bad-payloads').textContent === 'bad payloads 6'",
                                    5, "6 bad payloads shown")
            # well-formed, but a second sender on agent 2's id (a sequence number far ahead of
            # the live one's): refused, not bad
            forged = Codec(SWARM, DATUM.tag, 3).encode(AgentState(
                agent_id=2, seq=10**6, t_s=time.time(), pos_enu_m=(1.0, 0.0, 10.0),
                lifecycle=Lifecycle.FLOCKING))
            hub.put(f"flock/{SWARM}/state/2", forged)
            await asyncio.to_thread(wait_for, drv,
                                    "document.getElementById('refused').textContent === 'refused 1'",
                                    5, "1 refused shown")
            assert "sequence: 1" in drv.find_element("id", "refused").get_attribute("title")
            await asyncio.sleep(1.0)
            assert drv.execute_script("return window.__flock.updates") > u0 + 5
            assert drv.execute_script("return window.__flock.errors") == 0
            assert not drv.find_elements("css selector", "#alerts b, #alerts img")
            drv.save_screenshot(str(tmp_path / "gcs_page_fake.png"))
        finally:
            await stop()

    run_page_test(drv, main)
    assert (tmp_path / "gcs_page_fake.png").stat().st_size > 10_000


def test_page_goto_picked_on_the_map_station_and_migrate_drawn(tmp_path):
    """Go to: the operator picks the goal on the map, the page draws it and asks first (a
    cancel sends nothing), then every agent gets the GOTO with that goal and acknowledges it on
    the page; the goal is drawn with the flock's distance to it. Station and a migration arrow
    the same way."""
    from selenium.webdriver.common.action_chains import ActionChains

    from .browser import browser_or_skip, run_page_test, wait_for

    drv = browser_or_skip()

    def click_map_at(e: float, n: float) -> None:
        cv = drv.find_element("id", "map")
        x, y, w, h = drv.execute_script(
            # a fixed view that shows the flock and the goal (the page's own follow is off)
            f"view.auto = false; view.cx = 15; view.cy = 10; view.scale = 8; draw();"
            f" const p = toPx({e}, {n}); const r = arguments[0].getBoundingClientRect();"
            " return [p[0], p[1], r.width, r.height];", cv)
        ActionChains(drv).move_to_element_with_offset(cv, round(x - w / 2), round(y - h / 2)) \
            .click().perform()

    def gotos() -> list:
        return [c for i in agents_ref[0].got for c in agents_ref[0].got[i] if c.kind is CommandKind.GOTO]

    agents_ref: list = []

    def yellow_near(e: float, n: float) -> bool:
        return drv.execute_script(
            f"const p = toPx({e}, {n}); const g = document.getElementById('map').getContext('2d');"
            " const d = window.devicePixelRatio || 1;"
            " const px = g.getImageData(Math.round(p[0] * d) - 3, Math.round(p[1] * d) - 3, 7, 7).data;"
            " for (let k = 0; k < px.length; k += 4) if (px[k] > 200 && px[k + 1] > 150 && px[k + 2] < 120) return true;"
            " return false;")

    async def main():
        _hub, agents, _station, web, stop = await started(3)
        agents_ref.append(agents)
        try:
            await asyncio.to_thread(drv.get, web.url)
            await asyncio.to_thread(wait_for, drv, "document.querySelectorAll('#agents tbody tr').length === 3",
                                    10, "3 rows")
            # pick, then cancel: nothing is sent, the dashed goal goes
            await asyncio.to_thread(lambda: drv.find_element("id", "cmd-goto-pick").click())
            assert "click the map" in drv.find_element("id", "maphelp").text
            await asyncio.to_thread(click_map_at, 30.0, 20.0)
            goal = drv.execute_script("return window.__flock.pendingGoal")
            assert goal[0] == pytest.approx(30.0, abs=0.5) and goal[1] == pytest.approx(20.0, abs=0.5), goal
            text = drv.find_element("id", "confirm-text").text
            assert text.startswith("GO TO ") and "ALL agents" in text and "m from the flock" in text, text
            await asyncio.to_thread(lambda: drv.find_element("id", "confirm-no").click())
            await asyncio.sleep(0.5)
            assert gotos() == [] and drv.execute_script("return window.__flock.pendingGoal") is None
            # pick again and confirm: one GOTO to all, with the goal picked
            await asyncio.to_thread(lambda: drv.find_element("id", "cmd-goto-pick").click())
            await asyncio.to_thread(click_map_at, 30.0, 20.0)
            goal = drv.execute_script("return window.__flock.pendingGoal")
            await asyncio.to_thread(lambda: drv.find_element("id", "confirm-yes").click())
            li = await asyncio.to_thread(
                wait_for, drv, "(() => { const li = document.querySelector('#cmdlog li');"
                " return li && li.querySelectorAll('.ack-received').length === 3 && li.textContent; })()",
                5, "GOTO acknowledged by 3 agents on the page")
            assert "GOTO to " in li and " N #" in li, li
            got = gotos()
            assert len({c.command_id for c in got}) == 1 and len(got) == 3
            assert got[0].target is None
            assert got[0].goal_enu_m[:2] == pytest.approx(tuple(goal), abs=1e-3)
            steer = await asyncio.to_thread(wait_for, drv, "window.__flock.state.steering", 3, "steering")
            assert steer["kind"] == "goto" and steer["distance_m"] > 10.0
            await asyncio.sleep(0.3)
            assert await asyncio.to_thread(yellow_near, goal[0], goal[1]), "the goal is drawn on the map"
            # station: a 0 m/s migration to all, acknowledged, shown as the steering
            await asyncio.to_thread(lambda: drv.find_element("id", "cmd-station").click())
            await asyncio.to_thread(wait_for, drv, "window.__flock.state.steering.kind === 'station'", 3, "station")

            async def stationed():  # the agents take it on their next poll (20 Hz)
                return all(agents.got[i] and agents.got[i][-1].kind is CommandKind.MIGRATE
                           and agents.got[i][-1].vel_enu_m_s == (0.0, 0.0, 0.0) for i in range(3))
            await wait_until(stationed, 3.0, "every agent got the station command")
            # a migration: drawn as an arrow from the centroid (10 s of its velocity)
            drv.execute_script("document.getElementById('mig-vx').value = '1';"
                               "document.getElementById('mig-vy').value = '0.5';")
            await asyncio.to_thread(lambda: drv.find_element("id", "cmd-migrate").click())
            steer = await asyncio.to_thread(wait_for, drv, "window.__flock.state.steering.kind === 'migrate'"
                                            " && window.__flock.state.steering", 3, "migrate")
            assert steer["velocity"] == [1.0, 0.5]
            await asyncio.sleep(0.3)
            c = drv.execute_script("return window.__flock.state.steering.centroid_enu_m")
            assert await asyncio.to_thread(yellow_near, c[0] + 9.0, c[1] + 4.5), "the arrow's head is drawn"
            # the timeline under the map marks the three commands, in order
            marks = await asyncio.to_thread(
                wait_for, drv, "(() => { const m = [...window.__flock.timeline.values()]"
                ".filter(x => x.kind === 'command').map(x => x.text); return m.length === 3 && m; })()",
                3, "3 commands on the timeline")
            assert marks[0] == f"GOTO [{round(goal[0], 2)}, {round(goal[1], 2)}] -> all", (marks, goal)
            assert marks[1] == "STATION -> all", marks
            assert marks[2] == "MIGRATE [1.0, 0.5] -> all", marks
            assert drv.execute_script("return window.__flock.errors") == 0
            await asyncio.to_thread(drv.save_screenshot, str(tmp_path / "gcs_goto.png"))
        finally:
            await stop()

    run_page_test(drv, main)


@pytest.mark.timeout(60)
def test_gcs_serve_process_starts_and_stops(tmp_path):
    """``flockctl gcs serve`` as a process: prints its URL, answers, records, stops on SIGTERM."""
    import signal
    import socket
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rec = tmp_path / "gcs.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "flockctl", "gcs", "serve", "--bind", f"127.0.0.1:{port}",
                             "--no-multicast", "--zenoh-mode", "peer", "--mavlink-port", "0",
                             "--record", str(rec)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        assert f"http://127.0.0.1:{port}/" in line, line
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/state", timeout=5) as r:
            st = json.loads(r.read())
        assert st["agents"] == [] and st["info"]["recording"] == str(rec)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
    assert proc.returncode == 0
    from flockctl.gcs.recorder import read_recording

    meta, msgs = read_recording(rec)
    assert meta["swarm"] == "demo"


async def test_a_pulled_station_drains_at_20_hz_and_judges_at_10_hz():
    """With ``pull`` (the swarm runner's polled bus) the station pulls every PULL_PERIOD_S and
    ticks the monitor every second pull (its own TICK_PERIOD_S), the first pull ticking."""
    from flockctl.gcs import station as st

    hub = MemoryHub()
    async with MemoryBus(hub, SWARM, None, DATUM) as bus:
        monitor = Monitor(MonitorParams(swarm=SWARM, datum=(47.397742, 8.545594, 488.0)))
        ticks: list[int] = []
        pulls: list[int] = []
        real_tick = monitor.tick
        monitor.tick = lambda now_s: (ticks.append(len(pulls)), real_tick(now_s))  # type: ignore[method-assign]
        station = GroundStation(bus, monitor, own_pump=False, pull=lambda: pulls.append(1))
        async with station:
            await asyncio.sleep(0.6)
        assert len(pulls) >= 6  # ~12 at 20 Hz; bounded below for a slow machine
        assert ticks[0] == 1  # the first pull ticks
        assert ticks == list(range(1, len(pulls) + 1, st.PULLS_PER_TICK))[: len(ticks)]
        assert len(ticks) in (len(pulls) // 2, (len(pulls) + 1) // 2)
