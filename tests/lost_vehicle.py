"""A dead agent's vehicle at the ground station, end to end (issue 24, finding 3): the scenario
and its checks, for sim_bridge (tests/gcs/test_lost_vehicle.py) and real PX4
(tests/px4/test_px4_lost.py) alike. ``gcs`` and ``free_port`` serve the other gcs tests too."""

from __future__ import annotations

import asyncio
import sys
import time

import numpy as np

from flockctl.autopilot import LandedState
from flockctl.ports import free_tcp_port as free_port  # noqa: F401 - the tests import it from here
from flockctl.swarm import Swarm, SwarmOptions

VICTIM = 1  # agent 1 flies MAVLink system 2


async def gcs(*args: str) -> tuple[int, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "flockctl", "gcs", *args, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT)
    async with asyncio.timeout(60):
        out, _ = await proc.communicate()
    return proc.returncode, out.decode()


def lose_and_land(opts: SwarmOptions) -> None:
    """Fly ``opts`` (3 vehicles, a monitor), kill agent VICTIM in flight, and check what must hold:
    LOST in HOLD at the station and in ``gcs status``, landed by ``gcs land --vehicle`` over its
    own MAVLink link (ground truth: landed, disarmed) while the others fly on."""
    seen: dict = {}

    async def main():
        async with Swarm(opts) as sw:
            assert sw.gcs is not None and sw.gcs.url and sw.gcs.station.vehicle_link is not None
            mon = sw.gcs.monitor
            sysid = VICTIM + mon.p.sysid_offset
            via = ["--via", sw.gcs.url]
            assert await sw.start()
            await sw.fly(3.0)
            # every vehicle is flown by its agent: nothing lost
            views = {s: mon.vehicle_view(s) for s in mon.vehicles}
            assert sorted(views) == [1, 2, 3], views
            assert all(v["status"] == "agent" for v in views.values()), views
            # each vehicle's own battery and GNSS, as its autopilot reports them (sim_bridge's
            # model; real PX4 SIH: 16.2 V, 100 %, a 3D fix of 10 satellites)
            for veh in mon.vehicles.values():
                assert 0 <= veh.get("battery_pct", -1) <= 100 and 12.0 < veh.get("battery_v", 0) < 17.5, veh
                assert veh.get("gnss_fix") == "3D" and veh.get("satellites", 0) >= 6, veh
            t_kill = time.monotonic()
            sw.kill_agent(VICTIM)
            ok = await sw._wait("lost", lambda: mon.vehicle_view(sysid)["lost"]
                                and mon.vehicles[sysid].get("mode") == "HOLD", 15.0)
            assert ok, (mon.vehicle_view(sysid), mon.vehicles.get(sysid))
            seen["lost_s"] = time.monotonic() - t_kill
            snap = mon.snapshot()
            veh = next(v for v in snap["vehicles"] if v["sysid"] == sysid)
            assert veh["status"] == "lost" and veh["agent"] == VICTIM
            assert veh["mode"] == "HOLD" and veh["armed"] and veh["in_air"]
            assert veh["agent_last_heard_s"] > mon.p.expiry_s
            agent = next(a for a in snap["agents"] if a["id"] == VICTIM)
            assert agent["left"] and agent["lost"] and agent["vehicle_mode"] == "HOLD"
            assert [al for al in snap["alerts"] if al["kind"] == "lost" and al["agent"] == VICTIM]
            others = [v for v in snap["vehicles"] if v["sysid"] != sysid]
            assert all(v["status"] == "agent" and not v["lost"] for v in others), others
            # the operator's view from a terminal
            rc, out = await gcs("status", *via)
            assert rc == 0, out
            seen["status"] = out
            assert "1 vehicle(s) LOST" in out, out
            line = next(x for x in out.splitlines()
                        if x.split()[:2] == ["vehicle", str(sysid)])
            assert "LOST" in line and "HOLD" in line and "armed" in line and "in air" in line, line
            assert " V  GNSS 3D " in line and " sats" in line, line
            # it holds: still in the air some seconds later (PX4 does not land it)
            await sw.fly(3.0)
            last = sw.truth.latest()
            assert last["armed"][VICTIM] and last["landed"][VICTIM] != int(LandedState.ON_GROUND)
            # Land from the station, over that vehicle's own MAVLink link
            t_land = time.monotonic()
            rc, out = await gcs("land", "--vehicle", str(sysid), *via)
            assert rc == 0, out
            assert "ACCEPTED" in out and f"vehicle {sysid}" in out, out
            seen["land"] = out
            rec = mon.vehicle_commands[-1]
            assert (rec.sysid, rec.command, rec.state) == (sysid, 21, "ACCEPTED")

            def victim_down() -> bool:
                t = sw.truth.latest()
                return bool(not t["armed"][VICTIM] and t["landed"][VICTIM] == int(LandedState.ON_GROUND))

            assert await sw._wait("the lost vehicle landed", victim_down, 60.0)
            seen["landed_s"] = time.monotonic() - t_land
            last = sw.truth.latest()
            # the others flew on, untouched by it
            assert all(last["armed"][i] and last["landed"][i] != int(LandedState.ON_GROUND)
                       for i in (0, 2))
            # once down and disarmed, no longer lost
            def not_lost() -> bool:  # the alert is cleared at the monitor's next tick (0.1 s)
                return mon.vehicle_view(sysid)["status"] == "down" and not [
                    al for al in mon.snapshot()["alerts"] if al["kind"] == "lost" and al["active"]]

            assert await sw._wait("not lost", not_lost, 5.0)
            assert await sw.land()
            pos = np.stack(sw.truth.pos)
            assert np.isfinite(pos).all()

    asyncio.run(main())
    print(f"lost at the station {seen['lost_s']:.2f} s after the kill; landed and disarmed "
          f"{seen['landed_s']:.1f} s after 'gcs land --vehicle'\n{seen['status']}{seen['land']}")
