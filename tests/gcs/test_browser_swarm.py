"""The ground station's page in a real headless Chromium against a real SITL swarm of 6.

sim_bridge vehicles, 6 real agent processes over real Zenoh and MAVLink/UDP (``Swarm`` with
``monitor``), the page served by the run's ground station, driven by Selenium. It checks what
the operator sees: 6 agents with their states, Hold -> every agent HOLD (with its
acknowledgement), Resume -> FLOCKING, hostile payloads counted and shown while the page keeps
updating, a killed agent's process flagged stale and then left within its expiry; a screenshot
is written next to the run (``<tmp>/swarm/gcs_page.png``). Then the run's recording is
replayed and gives the run's own metrics.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from flockctl.ports import free_tcp_port as free_port
from flockctl.swarm import Swarm, SwarmOptions
from flockctl.transport import Lifecycle

from .browser import browser_or_skip, close, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]

ROWS = "[...document.querySelectorAll('#agents tbody tr')]"


def states_js() -> str:
    return f"{ROWS}.map(r => [Number(r.dataset.id), r.querySelector('td.lifecycle').textContent, r.className])"


@pytest.mark.realtime
def test_page_against_sitl_swarm_of_6(tmp_path):
    drv = browser_or_skip()
    out = tmp_path / "swarm"
    opts = SwarmOptions(vehicles=6, duration_s=32.0, out_dir=out, plots=False,
                        monitor=f"127.0.0.1:{free_port()}", seed=3)
    seen: dict = {}

    def page(js: str, timeout_s: float, what: str):
        return asyncio.to_thread(wait_for, drv, js, timeout_s, what)

    async def main():
        async with Swarm(opts) as sw:
            assert sw.gcs is not None and sw.gcs.url
            await asyncio.to_thread(drv.get, sw.gcs.url)
            # 6 agents listed, with their lifecycle state as the logs spell it
            await page(f"{ROWS}.length === 6", 60, "6 agents in the table")
            assert await sw.start()
            await page(f"{ROWS}.filter(r => r.querySelector('td.lifecycle').textContent === 'FLOCKING').length === 6",
                       30, "6 agents FLOCKING")
            await sw.fly(4.0)
            # Hold: every agent reports HOLD, the page shows it and each agent's acknowledgement
            t_click = time.monotonic()
            await asyncio.to_thread(lambda: drv.find_element("id", "cmd-hold").click())
            await page(f"{ROWS}.every(r => r.querySelector('td.lifecycle').textContent === 'HOLD')", 15,
                       "every agent HOLD")
            seen["hold_s"] = time.monotonic() - t_click
            acks = await page("(() => { const li = document.querySelector('#cmdlog li');"
                              " return li && li.textContent.includes('HOLD') &&"
                              " li.querySelectorAll('.ack-acked').length === 6 && li.textContent; })()",
                              10, "6 acknowledgements of HOLD")
            assert "HOLD" in acks
            assert all(s.lifecycle is Lifecycle.HOLD for s in sw.states.values())
            # Resume: back to FLOCKING
            await asyncio.to_thread(lambda: drv.find_element("id", "cmd-resume").click())
            await page(f"{ROWS}.every(r => r.querySelector('td.lifecycle').textContent === 'FLOCKING')", 15,
                       "every agent FLOCKING again")
            # a hostile publisher on the swarm's key space: counted and shown, the page lives on
            updates0 = drv.execute_script("return window.__flock.updates")
            await asyncio.to_thread(hostile_puts, sw)
            bad = await page("(() => { const t = document.getElementById('bad-payloads').textContent;"
                             " const n = Number(t.split(' ').pop()); return n >= 4 && n; })()",
                             10, "bad payloads counted on the page")
            assert bad >= 4
            await page("document.querySelector('#alerts li.bad_payload') !== null", 5, "a bad-payload alert")
            await asyncio.sleep(1.0)
            assert drv.execute_script("return window.__flock.updates") > updates0 + 5
            assert drv.execute_script("return window.__flock.errors") == 0
            assert "<script>" not in drv.page_source.split("<body>")[1].split("<script src")[0]
            # the page updates at least 5 times a second
            rate = drv.execute_script("return window.__flock.rateTimes.length / 2")
            assert rate >= 5, rate
            # a killed agent's process: flagged stale, then listed as left, within its expiry
            expiry = sw.gcs.monitor.p.expiry_s
            victim = 2
            t_kill = time.monotonic()
            sw.kill_agent(victim, 9)
            await page(f"{ROWS}.find(r => r.dataset.id === '{victim}').className.includes('stale')", 5,
                       "the killed agent flagged stale")
            seen["stale_s"] = time.monotonic() - t_kill
            await page(f"{ROWS}.find(r => r.dataset.id === '{victim}').className.includes('left')", 5,
                       "the killed agent listed as left")
            seen["left_s"] = time.monotonic() - t_kill
            row = await page(f"{ROWS}.find(r => r.dataset.id === '{victim}').textContent", 1, "row")
            assert "left" in row
            await page("document.querySelector('#alerts li.left') !== null", 3, "an agent-left alert")
            await asyncio.sleep(1.0)
            shot = out / "gcs_page.png"
            await asyncio.to_thread(drv.save_screenshot, str(shot))
            seen["shot"] = shot
            # the others fly on until the run's duration (its metrics need 30 s), then land
            await sw.fly(max(0.0, sw.epoch.t0_unix_s + opts.duration_s - time.time()))
            await sw.land()
        return sw

    try:
        sw = asyncio.run(main())
    finally:
        close(drv)
    print(f"hold on the page in {seen.get('hold_s', float('nan')):.2f} s; killed agent stale after "
          f"{seen.get('stale_s', float('nan')):.2f} s, left after {seen.get('left_s', float('nan')):.2f} s")
    assert seen["stale_s"] < seen["left_s"]
    assert seen["left_s"] <= sw.gcs.monitor.p.expiry_s + 1.0  # expiry after the last state, + page update
    assert seen["shot"].stat().st_size > 10_000
    # the run's recording replays to the run's own metrics (same ground-truth samples)
    from flockctl.gcs.replay import replay_outputs
    from flockctl.sim import write_outputs

    res, _ = sw.result()
    write_outputs(res, out, plots=False)
    rec = out / "recording.mcap"
    assert rec.stat().st_size > 10_000
    summary = replay_outputs(rec, tmp_path / "replay", plots=False)
    assert summary["extra"]["source"] == "ground truth (sim_bridge)"
    got = np.genfromtxt(tmp_path / "replay" / "metrics.csv", delimiter=",", names=True)
    want = np.genfromtxt(out / "metrics.csv", delimiter=",", names=True)
    assert len(got) == len(want)
    for col in ("gamma", "min_separation", "velocity_dispersion"):
        np.testing.assert_allclose(got[col], want[col], rtol=1e-5, atol=1e-6, equal_nan=True)


def hostile_puts(sw) -> None:
    """Garbage, a wrong version, a lie about the agent id, a hostile key: raw Zenoh puts."""
    import zenoh

    zc = zenoh.Config()
    zc.insert_json5("mode", '"client"')
    zc.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{sw.zenoh_port}"]')
    zc.insert_json5("scouting/multicast/enabled", "false")
    root = f"flock/{sw.cfg.swarm.name}"
    with zenoh.open(zc) as s:
        good = sw.bus.codec.encode(sw.states[0])
        s.put(f"{root}/state/1", b"\x00garbage<script>alert(1)</script>")
        s.put(f"{root}/state/1", bytes([9]) + good[1:])  # unknown version
        s.put(f"{root}/state/4", good)  # agent 0's state on agent 4's key
        s.put(f"{root}/cmd", b"\xff" * 200)  # oversized command
        s.put(f"{root}/state/<script>", good)  # hostile key
        s.put(f"{root}/epoch", b"")
        time.sleep(0.5)
