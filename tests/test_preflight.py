"""`flockctl preflight` against sim_bridge over real UDP (pymavlink link) and real Zenoh on
loopback: PASS on a healthy vehicle, FAIL with the reason for a lost GNSS, a wrong parameter the
agent may not set, a far datum and a taken id; the CLI against a lone ``sim-bridge`` with the
embedded defaults; the agent refusing to take off on a FAIL; the exit codes."""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import subprocess
import sys
import time
from dataclasses import replace

import pytest

from flockctl.agent import load_agent_config
from flockctl.autopilot import open_link
from flockctl.exitcodes import EXIT, NO_RESTART
from flockctl.ports import free_tcp_port, free_udp_ports
from flockctl.preflight import (
    Level,
    PreflightParams,
    judge_clock,
    judge_datum,
    judge_ekf,
    judge_gnss,
    judge_params,
    run_preflight,
)
from flockctl.transport import AgentState, Lifecycle, ZenohBus, ZenohConfig
from sim_bridge.bridge import SimBridge
from sim_bridge.config import BridgeConfig
from sim_bridge.geo import ned_to_geodetic

pytestmark = pytest.mark.timeout(120)


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    return free_udp_ports(1) if kind == socket.SOCK_DGRAM else free_tcp_port()


def zenoh_peer(listen: int | None = None, connect: int | None = None) -> ZenohConfig:
    return ZenohConfig(mode="peer", multicast_scouting=False,
                       listen=(f"tcp/127.0.0.1:{listen}",) if listen else (),
                       connect=(f"tcp/127.0.0.1:{connect}",) if connect else ())


def agent_cfg(**agent):
    cfg = load_agent_config(None, **agent)
    return cfg.with_(preflight=replace(cfg.preflight, listen_s=1.0, telemetry_timeout_s=5.0))


@contextlib.asynccontextmanager
async def vehicle(*, params=None, faults=None, home=None):
    """One sim_bridge vehicle over real UDP and a connected pymavlink link to it."""
    base = free_port(socket.SOCK_DGRAM)
    kw = {"home": home} if home else {}
    cfg = BridgeConfig(vehicles=1, base_port=base, api_bind_base=0, gcs_port=0, seed=3,
                       params=params or {}, **kw)
    async with SimBridge(cfg) as bridge:
        if faults:
            bridge.set_fault(0, **faults)
        async with open_link(f"udpin:127.0.0.1:{base}", "pymavlink") as link:
            await link.connect(timeout_s=10.0)
            yield bridge, link


def items(report, level):
    return {c.item: c.detail for c in report.checks if c.level is level}


async def preflight(cfg, link, agent_id=1, zenoh=None, early_listen=False):
    zc = zenoh or zenoh_peer(listen=free_port())
    return await run_preflight(
        cfg, link, agent_id, chrony=lambda: None, early_listen=early_listen,
        bus_factory=lambda: ZenohBus(cfg.swarm.name, None, cfg.swarm.datum, config=zc, dims=3))


# ------------------------------------------------------------------ over UDP and Zenoh


async def test_healthy_vehicle_passes_and_reports_the_parameter_the_agent_will_set():
    cfg = agent_cfg()
    async with vehicle() as (_, link):
        report = await preflight(cfg, link)
        flags = link.telemetry().ekf_flags
    assert report.ok and report.exit_code() == 0, report.lines()
    passed = items(report, Level.PASS)
    assert passed["autopilot"] == "PX4 v1.16.0"
    assert "healthy" in passed["ekf"] and "m from the datum" in passed["datum"]
    # on the ground at rest, as PX4 v1.16: the constant-position bit with GNSS fused passes
    assert flags & 0x80 and flags & 0x200, hex(flags)
    assert "at rest" in passed["ekf"]
    assert passed["zenoh id"].startswith("agent id 1 free")
    # stock PX4 COM_OBL_RC_ACT = 0: reported first, with the value the agent will set and why
    warn = items(report, Level.WARN)
    assert "the agent will set 5" in warn["param COM_OBL_RC_ACT"]
    assert "Hold" in warn["param COM_OBL_RC_ACT"]
    assert {"gnss fix"} <= set(warn)  # a 3D fix, not RTK: fine for one vehicle


async def test_gnss_lost_fails_with_the_reason():
    async with vehicle(faults={"gps": "lost"}) as (_, link):
        report = await preflight(agent_cfg(), link)
    failed = items(report, Level.FAIL)
    assert not report.ok and report.exit_code() == EXIT.PREFLIGHT
    assert "no fix" in failed["gnss fix"] or "no GPS" in failed["gnss fix"]
    assert "gnss satellites" in failed and "no global position" in failed["ekf"]
    assert "unknown" in failed["datum"]


async def test_a_wrong_parameter_the_agent_may_not_set_fails():
    cfg = agent_cfg(set_px4_params=False)
    async with vehicle(params={"COM_DISARM_LAND": 0.0}) as (bridge, link):
        report = await preflight(cfg, link)
        assert bridge.commanders[0].params["COM_OBL_RC_ACT"] == 0  # reported, not changed
    failed = items(report, Level.FAIL)
    assert "agent.set_px4_params = false" in failed["param COM_OBL_RC_ACT"]
    assert "auto-disarm after landing is off" in failed["param COM_DISARM_LAND"]
    assert not report.ok


async def test_a_vehicle_5_km_from_the_datum_fails():
    lat0, lon0, alt0 = load_agent_config(None).swarm.datum_lat_deg, 8.545594, 488.0
    lat, lon = ned_to_geodetic(5000.0, 0.0, lat0, lon0)
    async with vehicle(home=(float(lat), float(lon), alt0)) as (_, link):
        report = await preflight(agent_cfg(), link)
    failed = items(report, Level.FAIL)
    assert set(failed) == {"datum"}, report.lines()
    assert "5.00 km from the swarm datum" in failed["datum"] and "wrong datum" in failed["datum"]


async def test_an_id_taken_by_a_live_member_fails_and_a_free_one_passes():
    cfg = agent_cfg()
    port = free_port()
    async with (
        vehicle() as (_, link),
        ZenohBus(cfg.swarm.name, 4, cfg.swarm.datum, config=zenoh_peer(listen=port), dims=3) as other,
    ):
        stop = asyncio.Event()

        async def publish():
            seq = 0
            while not stop.is_set():
                seq += 1
                other.publish_state(AgentState(agent_id=4, seq=seq, t_s=__import__("time").time(),
                                               pos_enu_m=(0.0, 0.0, 10.0), lifecycle=Lifecycle.IDLE))
                await asyncio.sleep(0.05)

        pub = asyncio.create_task(publish())
        try:
            taken = await preflight(cfg, link, agent_id=4, zenoh=zenoh_peer(connect=port))
            free = await preflight(cfg, link, agent_id=5, zenoh=zenoh_peer(connect=port))
            # the agent's start-up listen ends once every live member was heard, not after
            # listen_s (here 20 s); the taken id still shows (its liveliness token)
            long = cfg.with_(preflight=replace(cfg.preflight, listen_s=20.0))
            t = time.monotonic()
            early_free = await preflight(long, link, agent_id=5, zenoh=zenoh_peer(connect=port),
                                         early_listen=True)
            early_s = time.monotonic() - t
            early_taken = await preflight(long, link, agent_id=4, zenoh=zenoh_peer(connect=port),
                                          early_listen=True)
        finally:
            stop.set()
            await pub
    assert "agent id 4 is taken" in items(taken, Level.FAIL)["zenoh id"], taken.lines()
    assert not taken.ok
    assert items(free, Level.PASS)["zenoh id"] == "agent id 5 free (1 live members: 4)"
    assert "1 peers" in items(free, Level.PASS)["zenoh"]
    clock = {c.item: c for c in free.checks}["clock"]
    assert "against 1 neighbours" in clock.detail and clock.level is Level.PASS
    assert early_s < 15.0, early_s  # a full listen alone would take 20 s
    assert items(early_free, Level.PASS)["zenoh id"] == "agent id 5 free (1 live members: 4)"
    assert "against 1 neighbours" in {c.item: c for c in early_free.checks}["clock"].detail
    assert "agent id 4 is taken" in items(early_taken, Level.FAIL)["zenoh id"]


# ------------------------------------------------------------------ the CLI and the agent


async def _run(*args: str, timeout_s: float = 60.0) -> tuple[int, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "flockctl", *args, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT)
    async with asyncio.timeout(timeout_s):
        out, _ = await proc.communicate()
    return proc.returncode, out.decode()


async def test_cli_against_a_lone_sim_bridge_with_embedded_defaults():
    """`sim-bridge --vehicles 1` and `flockctl preflight --mavlink URL`, no config file (Zenoh
    kept off multicast so that other swarms on this machine do not answer)."""
    from sim_bridge.process import BridgeProcess

    zen = ["--no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--listen", "0.5"]
    for home, expect in ((None, 0), ((47.442708, 8.545594, 488.0), 8)):  # the second 5 km north
        base = free_port(socket.SOCK_DGRAM)
        args = ["--vehicles", "1", "--base-port", str(base), "--api-bind-base", "0", "--gcs-port", "0"]
        if home:
            args += ["--home", ",".join(map(str, home))]
        async with BridgeProcess(args):
            rc, out = await _run("preflight", "--mavlink", f"udpin:127.0.0.1:{base}", "--id", "0", *zen)
        assert rc == expect, out
        lines = out.strip().splitlines()
        assert all(ln.split()[0] in ("PASS", "WARN", "FAIL") for ln in lines[:-1]), out
        if expect:
            assert any(ln.startswith("FAIL  datum") and "5.00 km" in ln for ln in lines), out
            assert lines[-1].startswith("preflight: FAIL")
        else:
            assert lines[-1].startswith("preflight: PASS") and "FAIL" not in out


async def test_agent_refuses_to_take_off_on_a_preflight_fail():
    base = free_port(socket.SOCK_DGRAM)
    cfg = BridgeConfig(vehicles=1, base_port=base, api_bind_base=0, gcs_port=0, seed=4)
    async with SimBridge(cfg) as bridge:
        bridge.set_fault(0, gps="lost")
        rc, out = await _run("--log-format", "json", "agent", "--id", "2", "--mavlink",
                             f"udpin:127.0.0.1:{base}", "--no-multicast", "--zenoh-listen",
                             f"tcp/127.0.0.1:{free_port()}")
        assert not bridge.truth().armed[0]
        assert bridge.commanders[0].params["COM_OBL_RC_ACT"] == 0  # not changed either
    assert rc == EXIT.PREFLIGHT, out
    assert '"preflight_level": "FAIL"' in out and "gnss fix" in out
    assert "not taking off" in out


def test_exit_codes_bad_config_is_not_retried_unreachable_zenoh_is(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[agent]\naltitude_m = -3\n")
    r = subprocess.run([sys.executable, "-m", "flockctl", "agent", "--id", "1", "--config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == EXIT.CONFIG == 2 and "altitude_m" in r.stderr
    assert EXIT.CONFIG in NO_RESTART and EXIT.BUS_UNREACHABLE not in NO_RESTART
    from flockctl.agent.runner import ExitCode

    for code in ExitCode:  # the agent's own codes are the table's
        assert EXIT[code.name] == code


async def test_unreachable_zenoh_router_exits_7():
    base = free_port(socket.SOCK_DGRAM)
    cfg = BridgeConfig(vehicles=1, base_port=base, api_bind_base=0, gcs_port=0, seed=5)
    async with SimBridge(cfg):
        rc, out = await _run("agent", "--id", "1", "--mavlink", f"udpin:127.0.0.1:{base}",
                             "--zenoh-mode", "client", "--zenoh-connect", f"tcp/127.0.0.1:{free_port()}",
                             "--no-multicast")
    assert rc == EXIT.BUS_UNREACHABLE == 7, out
    assert "FAIL zenoh" in out


# ------------------------------------------------------------------ the judges (pure)


def test_gnss_needs_rtk_when_required():
    p = PreflightParams(require_rtk=True)
    assert judge_gnss(6, 20, 0.02, p)[0].level is Level.PASS
    fix = judge_gnss(3, 20, 1.0, p)[0]
    assert fix.level is Level.FAIL and "centimetres" in fix.detail
    assert judge_gnss(3, 20, 1.0, PreflightParams())[0].level is Level.WARN
    assert [c.level for c in judge_gnss(6, 7, math.nan, p)] == [Level.PASS, Level.WARN]


def test_ekf_flags_and_accuracy():
    p = PreflightParams()
    ok = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512  # PX4 sets PRED_POS_HORIZ_REL/ABS while GNSS is fused
    assert judge_ekf(ok, 0.1, None, True, p).level is Level.PASS
    assert judge_ekf(ok, 0.9, None, True, p).level is Level.WARN
    assert judge_ekf(ok, 3.0, None, True, p).level is Level.FAIL
    glitch = judge_ekf(ok | 1024, 0.1, None, True, p)
    assert glitch.level is Level.FAIL and "GPS glitch" in glitch.detail
    assert "absolute position" in judge_ekf(ok & ~16, 0.1, None, True, p).detail


def test_ekf_flags_as_real_px4_v116_reports_them():
    """Flags measured on PX4 v1.16.0 SIH (docs/field.md): EKF2 sets CONST_POS_MODE (0x80)
    whenever it is at rest on the ground, GNSS fused or not; what tells the two apart is
    PRED_POS_HORIZ_ABS (0x200, an absolute horizontal source such as GNSS fused now)."""
    p = PreflightParams()
    at_rest = judge_ekf(0x3FF, 0.29, None, True, p)  # on the ground, 3D fix, 10 satellites
    assert at_rest.level is Level.PASS, at_rest.detail
    assert "at rest" in at_rest.detail
    flying = judge_ekf(0x37F, 0.28, None, True, p)  # hovering at 5 m
    assert flying.level is Level.PASS and "at rest" not in flying.detail
    # GNSS lost at rest: the fake position makes the accuracy 0.01-0.02 m, the flags still fail
    lost = judge_ekf(0xE5, 0.02, None, True, p)
    assert lost.level is Level.FAIL
    assert "constant-position mode, no horizontal aiding (GNSS not fused)" in lost.detail
    assert "no horizontal velocity" in lost.detail and "0xe5" in lost.detail
    for flags in (0x3E5, 0x365, 0x65, 0x25, 0x4E5):  # GNSS lost in flight, landing, GNSS back
        assert judge_ekf(flags, 0.5, None, True, p).level is Level.FAIL, hex(flags)
    # no GNSS fused but every other bit set (dead reckoning): no horizontal aiding
    dead = judge_ekf(0x37F & ~0x300, 0.5, None, True, p)
    assert dead.level is Level.FAIL and "dead reckoning" in dead.detail


def test_datum_and_clock_thresholds():
    cfg = load_agent_config(None)
    p = cfg.preflight
    assert judge_datum(20.0, 1.0, cfg, p).level is Level.PASS
    assert judge_datum(290.0, 1.0, cfg, p).level is Level.WARN
    assert judge_datum(5000.0, 1.0, cfg, p).level is Level.FAIL
    assert judge_datum(20.0, 400.0, cfg, p).level is Level.WARN
    assert judge_clock({1: 0.01, 2: 0.02}, None, math.nan, p).level is Level.PASS
    assert judge_clock({1: 0.2}, None, math.nan, p).level is Level.WARN
    assert judge_clock({1: 2.0, 2: 2.1}, None, math.nan, p).level is Level.FAIL
    assert judge_clock({}, None, math.nan, p).level is Level.WARN  # nothing verified it
    assert judge_clock({}, {"synchronised": False, "offset_s": 0.3}, math.nan, p).level is Level.WARN


def test_params_against_the_swarm():
    cfg = load_agent_config(None)
    good = {"COM_OBL_RC_ACT": 5, "COM_OF_LOSS_T": 1.0, "NAV_DLL_ACT": 0, "GF_ACTION": 2,
            "GF_MAX_HOR_DIST": 0.0, "GF_MAX_VER_DIST": 0.0, "MIS_TAKEOFF_ALT": 2.5, "COM_DISARM_LAND": 2.0}
    home = cfg.swarm.datum_alt_m
    assert all(c.level is Level.PASS for c in judge_params(good, cfg, home, 10.0))
    lv = {c.item: c.level for c in judge_params(
        {**good, "GF_MAX_HOR_DIST": 100.0, "GF_MAX_VER_DIST": 5.0, "COM_OF_LOSS_T": 10.0,
         "MIS_TAKEOFF_ALT": 20.0, "NAV_DLL_ACT": 2}, cfg, home, 10.0)}
    assert lv["param GF_MAX_HOR_DIST"] is Level.WARN  # inside the swarm's fence
    assert lv["param GF_MAX_VER_DIST"] is Level.FAIL  # below the flocking altitude
    assert lv["param COM_OF_LOSS_T"] is Level.FAIL
    assert lv["param MIS_TAKEOFF_ALT"] is Level.WARN and lv["param NAV_DLL_ACT"] is Level.WARN
    unread = judge_params({**good, "COM_OBL_RC_ACT": None}, cfg, home, 10.0)
    assert unread[0].level is Level.WARN and "not readable" in unread[0].detail


def test_autopilot_type_unknown_is_a_warning_not_a_failure():
    """A MAVSDK link does not report HEARTBEAT.autopilot: that is unverified (WARN), whereas a
    HEARTBEAT that names another autopilot is a FAIL."""
    from flockctl.preflight import Level, judge_autopilot

    assert judge_autopilot(None, None).level is Level.WARN
    assert judge_autopilot(3, "v4.5.0").level is Level.FAIL  # ArduPilot
    assert judge_autopilot(12, "v1.16.0").level is Level.PASS
