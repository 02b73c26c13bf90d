"""Ports, partner latching, GCS link, ground truth, signing, CLI/subprocess, configuration."""

from __future__ import annotations

import asyncio
import json
import socket
import sys

import numpy as np
import pytest
from sbtools import HOLD, M, free_udp_ports

from sim_bridge import (
    AutojumpClock,
    BridgeConfig,
    BridgeProcess,
    ConfigError,
    SimBridge,
    spawn_positions_enu,
)
from sim_bridge.geo import geodetic_to_ned, ned_to_geodetic

pytestmark = pytest.mark.timeout(120)


async def test_each_vehicle_own_port_and_gcs_link_shared(ports, raw_client_factory):
    n = 4
    base, gcs = ports(n), ports(1)
    spawn = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]]  # ENU about home
    cfg = BridgeConfig(
        vehicles=n,
        base_port=base,
        gcs_port=gcs,
        api_bind_base=0,
        gcs_bind_base=0,
        spawn=spawn,
        gps_noise_m=0.0,
    )
    async with SimBridge(cfg) as bridge:
        clients = [raw_client_factory(base + i) for i in range(n)]
        g = raw_client_factory(gcs)
        for i, cl in enumerate(clients):
            hb = await cl.heartbeat_of(i + 1)
            assert hb.get_srcSystem() == i + 1
            lpn = await cl.wait_type("LOCAL_POSITION_NED")
            assert abs(lpn.x) < 0.01 and abs(lpn.y) < 0.01  # each vehicle's own origin
        seen = set()
        async with asyncio.timeout(5):
            while len(seen) < n:
                m = await g.wait_type("HEARTBEAT")
                seen.add(m.get_srcSystem())
        assert seen == {1, 2, 3, 4}
        # GLOBAL_POSITION_INT in one shared world frame: vehicle 4 is 10 m east, 10 m north of vehicle 1
        g1 = await clients[0].wait_type("GLOBAL_POSITION_INT")
        g4 = await clients[3].wait_type("GLOBAL_POSITION_INT")
        n4, e4 = geodetic_to_ned(g4.lat * 1e-7, g4.lon * 1e-7, g1.lat * 1e-7, g1.lon * 1e-7)
        assert float(n4) == pytest.approx(10.0, abs=0.05) and float(e4) == pytest.approx(
            10.0, abs=0.05
        )
        assert np.allclose(bridge.truth().pos_enu_m[:, :2], spawn)
        # the partner is latched from the first datagram: replies go to the client's actual port
        other = raw_client_factory(free_udp_ports(1))
        other.send(M.MAVLink_ping_message(1, 1, 0, 0), ("127.0.0.1", bridge.api_port(2)))
        assert bridge.api_links[2].remote[1] == base + 2  # latched on the first datagram only
        clients[1].send(M.MAVLink_ping_message(1, 1, 0, 0))
        assert (await clients[1].wait_type("PING")).target_system == 255
        # MAVLink 1 input is accepted too
        v1 = M.MAVLink_command_long_message(2, 1, 512, 0, 242, 0, 0, 0, 0, 0, 0).pack(
            clients[1].mav, force_mavlink1=True
        )
        assert v1[0] == 0xFE
        clients[1].send_raw(v1)
        assert (await clients[1].wait_type("COMMAND_ACK", command=512)).result == 0


async def test_ground_truth_stream_and_subscribe(ports):
    truth_port = free_udp_ports(1)
    base = ports(2)
    cfg = BridgeConfig(
        vehicles=2,
        base_port=base,
        gcs_port=0,
        api_bind_base=0,
        truth_port=truth_port,
        truth_rate_hz=20.0,
    )
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", truth_port))
    rx.setblocking(False)
    loop = asyncio.get_running_loop()
    try:
        async with SimBridge(cfg) as bridge:
            async with asyncio.timeout(5):
                msgs = [json.loads(await loop.sock_recv(rx, 65535)) for _ in range(5)]
            assert [m["seq"] for m in msgs] == sorted(m["seq"] for m in msgs)
            m = msgs[-1]
            assert m["type"] == "truth" and m["parts"] == 1 and len(m["vehicles"]) == 2
            v = m["vehicles"][1]
            assert v["sysid"] == 2 and v["pos_enu_m"] == pytest.approx([3.0, 0.0, 0.0], abs=1e-6)
            assert v["mode"] == "AUTO_LOITER" and v["armed"] is False and v["landed_state"] == 1
            dt = msgs[-1]["t_s"] - msgs[0]["t_s"]
            assert dt == pytest.approx(4 / 20.0, abs=0.03)
            # a recorder can subscribe from any port
            sub = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sub.bind(("127.0.0.1", 0))
            sub.setblocking(False)
            try:
                await loop.sock_sendto(
                    sub, b'{"cmd": "subscribe"}', ("127.0.0.1", bridge.truth_server.local_port)
                )
                async with asyncio.timeout(5):
                    assert json.loads(await loop.sock_recv(sub, 65535))["ok"]
                    got = json.loads(await loop.sock_recv(sub, 65535))
                assert got["type"] == "truth"
                await loop.sock_sendto(
                    sub, b'{"cmd": "truth"}', ("127.0.0.1", bridge.truth_server.local_port)
                )
                async with asyncio.timeout(5):
                    while True:
                        r = json.loads(await loop.sock_recv(sub, 65535))
                        if r.get("cmd") == "truth":
                            break
                assert len(r["truth"]) == 2
            finally:
                sub.close()
    finally:
        rx.close()


async def test_signing_required_refuses_unsigned_and_accepts_signed(ports, raw_client_factory):
    key = bytes(range(1, 33))
    base = ports(1)
    cfg = BridgeConfig(
        vehicles=1,
        base_port=base,
        gcs_port=0,
        api_bind_base=0,
        signing_key=key,
        signing_required=True,
    )
    async with SimBridge(cfg) as bridge:
        plain = raw_client_factory(base)
        hb = await plain.heartbeat_of(1)  # outgoing frames are signed (still parseable)
        assert hb.get_header().incompat_flags & 1  # MAVLINK_IFLAG_SIGNED
        plain.send(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        msgs = await plain.drain(0.5)
        assert (
            not [m for m in msgs if m.get_type() == "COMMAND_ACK"] and not bridge.truth().armed[0]
        )
        plain.close()
        signed = raw_client_factory(base, signing_key=key)
        await signed.heartbeat_of(1)
        ack = await signed.command(1, 400, 1)
        assert ack.result == 0 and bridge.truth().armed[0]


async def test_default_accepts_unsigned_with_key(ports, raw_client_factory):
    key = bytes(range(1, 33))
    base = ports(1)
    async with SimBridge(
        BridgeConfig(vehicles=1, base_port=base, gcs_port=0, api_bind_base=0, signing_key=key)
    ):
        cl = raw_client_factory(base)
        await cl.heartbeat_of(1)
        assert (
            await cl.command(1, 400, 1)
        ).result == 0  # MAV_SIGN_CFG 0 behaviour (MAVSDK cannot sign)


async def test_cli_subprocess_starts_and_serves(ports, raw_client_factory, tmp_path):
    base = ports(2)
    spawn = tmp_path / "spawn.csv"
    spawn.write_text("# east,north\n0,0\n4,4\n")
    args = [
        "--vehicles",
        "2",
        "--base-port",
        str(base),
        "--gcs-port",
        "0",
        "--api-bind-base",
        "0",
        "--spawn",
        str(spawn),
        "--param",
        "MIS_TAKEOFF_ALT=1.5",
        "--rate-scale",
        "0.5",
    ]
    async with BridgeProcess(args) as proc:
        assert proc.ready["vehicles"] == 2 and len(proc.ready["api_local"]) == 2
        cl = raw_client_factory(base + 1)
        hb = await cl.heartbeat_of(2, timeout_s=10)
        assert hb.custom_mode == HOLD
        cl.send(M.MAVLink_param_request_read_message(2, 1, b"MIS_TAKEOFF_ALT", -1))
        assert (await cl.wait_type("PARAM_VALUE")).param_value == pytest.approx(1.5)


async def test_cli_rejects_bad_arguments():
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "sim_bridge",
        "--vehicles",
        "0",
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    async with asyncio.timeout(30):
        _, err = await proc.communicate()
    assert proc.returncode == 2 and b"vehicles" in err


def test_config_validation_names_the_key(tmp_path):
    with pytest.raises(ConfigError, match="vehicles"):
        BridgeConfig(vehicles=0)
    with pytest.raises(ConfigError, match="home"):
        BridgeConfig(home=(95.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="signing_key"):
        BridgeConfig(signing_key=b"x")
    with pytest.raises(ConfigError, match="spawn"):
        spawn_positions_enu(BridgeConfig(vehicles=3, spawn=[[0, 0]]))
    with pytest.raises(ConfigError, match="dynamics.nonsense"):
        SimBridge(BridgeConfig(dynamics={"nonsense": 1}))
    with pytest.raises(ConfigError, match="stream_rates_hz"):
        BridgeConfig(stream_rates_hz={"ATTITUDE": -1})
    bad = tmp_path / "s.json"
    bad.write_text('[[0, 0], [1, "x"]]')
    with pytest.raises(ConfigError, match="spawn"):
        spawn_positions_enu(BridgeConfig(vehicles=2, spawn=str(bad)))


def test_spawn_layouts():
    grid = spawn_positions_enu(BridgeConfig(vehicles=5, spacing_m=2.0))
    assert grid.tolist() == [[0, 0, 0], [2, 0, 0], [4, 0, 0], [0, 2, 0], [2, 2, 0]]
    r1 = spawn_positions_enu(BridgeConfig(vehicles=5, spawn="random", seed=3))
    r2 = spawn_positions_enu(BridgeConfig(vehicles=5, spawn="random", seed=3))
    assert np.array_equal(r1, r2)


def test_geo_roundtrip():
    lat, lon = ned_to_geodetic(np.array([100.0, -2000.0]), np.array([-50.0, 3000.0]), 47.4, 8.5)
    n, e = geodetic_to_ned(lat, lon, 47.4, 8.5)
    assert np.allclose(n, [100.0, -2000.0], atol=1e-6) and np.allclose(
        e, [-50.0, 3000.0], atol=1e-6
    )


def test_public_api_is_pinned():
    import sim_bridge

    assert sorted(sim_bridge.__all__) == sorted(
        [
            "SimBridge",
            "BridgeConfig",
            "ConfigError",
            "FaultError",
            "VehicleFaults",
            "Truth",
            "ScaledClock",
            "AutojumpClock",
            "BridgeProcess",
            "spawn_positions_enu",
        ]
    )


def test_sim_bridge_never_imports_flockctl():
    import pathlib

    root = pathlib.Path(__import__("sim_bridge").__file__).parent
    for f in root.glob("*.py"):
        text = f.read_text()
        assert "import flockctl" not in text and "from flockctl" not in text, f


async def test_autojump_clock_runs_faster_than_real_time_with_full_work(ports):
    """Simulated time runs as fast as the CPU allows; every tick still does its work."""
    base = ports(2)
    cfg = BridgeConfig(
        vehicles=2, base_port=base, gcs_port=0, api_bind_base=0, params={"COM_DISARM_PRFLT": 3.0}
    )
    bridge = SimBridge(cfg, clock=AutojumpClock())
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    async with bridge:
        from sim_bridge.bridge import _VehicleOutbox

        c = bridge.commanders[0]
        c.arm(bridge.clock_now(), _VehicleOutbox(bridge, 0))
        async with asyncio.timeout(20):
            while bridge.clock_now() < 20.0:
                await asyncio.sleep(0)
    assert loop.time() - t0 < 15.0
    assert bridge.ticks >= 20.0 * cfg.tick_rate_hz * 0.99
    assert not c.armed  # preflight auto-disarm fired on simulated time
    assert bridge.api_links[0].tx_datagrams >= bridge.ticks * 0.9  # telemetry every tick


class _StallingClock(AutojumpClock):
    """Autojump clock whose 'host' stalls once for 2 s at t = 1 s (supports the elastic skip)."""

    def __init__(self) -> None:
        super().__init__()
        self.stalled = False
        self.offset = 0.0

    def now(self) -> float:
        return self.t - self.offset

    async def sleep_until(self, t_s: float) -> None:
        self.t = max(self.t, t_s + self.offset)
        if not self.stalled and self.t >= 1.0:
            self.stalled = True
            self.t += 2.0
        await asyncio.sleep(0)

    def skip(self, sim_s: float) -> None:
        self.offset += sim_s


@pytest.mark.parametrize("max_lag_s", [None, 0.25])
async def test_host_stall_wall_aligned_by_default_elastic_on_request(ports, max_lag_s):
    base = ports(1)
    cfg = BridgeConfig(vehicles=1, base_port=base, gcs_port=0, api_bind_base=0, max_lag_s=max_lag_s)
    clock = _StallingClock()
    async with SimBridge(cfg, clock=clock) as bridge:
        async with asyncio.timeout(20):
            while clock.t < 4.0:
                await asyncio.sleep(0)
        sim = bridge.clock_now()
    assert bridge.overruns >= 1
    if max_lag_s is None:
        assert sim == pytest.approx(clock.t, abs=0.05)  # simulated time stayed on the wall clock
    else:
        assert sim == pytest.approx(clock.t - 2.0, abs=0.05)  # the stall was taken out of sim time
