"""A whole bridge over real UDP, the old way and the new: the same bytes on every socket and the
same physics, tick for tick.

The bridge is ticked by the test (its loop task parked on a clock that never wakes it), and each
tick's client datagrams are delivered before the tick, so a run is deterministic; it runs once
with the reference hot paths of ``reference_impl.py`` patched in and once as it is. The clients
fly what an agent does (SET_MESSAGE_INTERVAL, OFFBOARD, ARM, 20 Hz velocity setpoints, 1 Hz
heartbeats) plus the rest of the receive path: global and body-frame setpoints, NaN fields, a
frame split over two datagrams, junk, a bad CRC, a PARAM request, REQUEST_MESSAGE, TIMESYNC,
and a lossy API link (the fault channel's RNG).
"""

from __future__ import annotations

import asyncio
import math
import random
import socket
from typing import Any

import numpy as np
import pytest
import reference_impl as ref
from sbtools import M, free_udp_ports

from sim_bridge import BridgeConfig, SimBridge
from sim_bridge import endpoint

N = 4
TICKS = 500  # 5 simulated seconds at the 100 Hz tick
AGENT_RATES_HZ = {"GLOBAL_POSITION_INT": 20.0, "EXTENDED_SYS_STATE": 5.0, "SYS_STATUS": 2.0,
                  "GPS_RAW_INT": 2.0, "ATTITUDE": 0.0, "LOCAL_POSITION_NED": 0.0,
                  "ESTIMATOR_STATUS": 1.0, "SYSTEM_TIME": 0.5, "HIGHRES_IMU": 0.0}


class _ParkedClock:
    """The test ticks the bridge: ``now`` is set by it, the loop task never wakes."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    async def sleep_until(self, t_s: float) -> None:
        await asyncio.Event().wait()


def _client_traffic(rng: random.Random, mavs: list[Any], k: int) -> list[tuple[int, bytes]]:
    """(vehicle, datagram) the clients send before tick ``k``."""
    out: list[tuple[int, bytes]] = []

    def send(i: int, msg: Any) -> None:
        out.append((i, msg.pack(mavs[i])))

    for i in range(N):
        sysid = i + 1
        if k == 0 or k % 100 == 0:
            send(i, M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        if k == 1 and i < 2:  # two vehicles at the agents' rates, two at PX4's defaults
            for name, hz in AGENT_RATES_HZ.items():
                msgid = getattr(M, f"MAVLINK_MSG_ID_{name}")
                interval_us = -1.0 if hz == 0 else 1e6 / hz
                send(i, M.MAVLink_command_long_message(sysid, 1, 511, 0, msgid, interval_us,
                                                       0, 0, 0, 0, 0))
        if k % 5 == (i % 5):  # 20 Hz, phases spread
            vz = -1.0 if k < 300 else 0.0
            t = k * 0.01
            if i == 3 and k % 50 == 3:  # a global-frame position setpoint
                send(i, M.MAVLink_set_position_target_global_int_message(
                    0, sysid, 1, 6, 0x0DF8, 473977420 + 300 * k, 85455940, 4.0,
                    0, 0, 0, 0, 0, 0, 0, 0))
            elif i == 2 and k % 40 == 2:  # body frame, yaw
                send(i, M.MAVLink_set_position_target_local_ned_message(
                    0, sysid, 1, 8, 0x09C7, 0, 0, 0, 0.5, 0.2, vz, 0, 0, 0, 0.3, 0))
            elif i == 1 and k % 70 == 1:  # a non-finite field: counted, not flown
                send(i, M.MAVLink_set_position_target_local_ned_message(
                    0, sysid, 1, 1, 0x0DC7, 0, 0, 0, math.nan, 0.2, vz, 0, 0, 0, 0, 0))
            else:
                send(i, M.MAVLink_set_position_target_local_ned_message(
                    int(t * 1000), sysid, 1, 1, 0x0DC7, 0, 0, 0,
                    math.cos(t + i), math.sin(t + i), vz, 0, 0, 0, 0, 0))
        if k == 100:
            send(i, M.MAVLink_command_long_message(sysid, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
        if k == 110:
            send(i, M.MAVLink_command_long_message(sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    if k == 150:  # PARAM_REQUEST_READ (a string field: pymavlink's parser), REQUEST_MESSAGE
        send(0, M.MAVLink_param_request_read_message(1, 1, b"MPC_XY_VEL_MAX", -1))
        send(1, M.MAVLink_command_long_message(2, 1, 512, 0, 24, 0, 0, 0, 0, 0, 0))
        send(2, M.MAVLink_timesync_message(0, 12345))
    if k == 160:  # junk, a bad CRC, a frame split over two datagrams (vehicle 0)
        out.append((1, b"\x00junk" + bytes(rng.randrange(256) for _ in range(20))))
        bad = bytearray(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mavs[1]))
        bad[-1] ^= 0x55
        out.append((1, bytes(bad)))
        split = M.MAVLink_command_long_message(1, 1, 510, 0, 33, 0, 0, 0, 0, 0, 0).pack(mavs[0])
        out.append((0, split[:9]))
        out.append((0, split[9:]))
    return out


async def _run(monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    rng = random.Random(11)
    base = free_udp_ports(N + 2)
    socks = []
    for port in range(base, base + N + 2):  # N API clients, the GCS, the ground truth
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        s.bind(("127.0.0.1", port))
        s.setblocking(False)
        socks.append(s)
    unix = [1_800_000_000.0]
    monkeypatch.setattr(endpoint.time, "time", lambda: unix[0])  # SYSTEM_TIME's clock
    cfg = BridgeConfig(vehicles=N, base_port=base, gcs_port=base + N, api_bind_base=0,
                       gcs_bind_base=0, truth_port=base + N + 1, truth_rate_hz=10.0, seed=7,
                       spawn="random")
    clock = _ParkedClock()
    bridge = SimBridge(cfg, clock=clock)
    mavs = [M.MAVLink(None, 250, 191) for _ in range(N)]
    got: list[list[tuple[int, bytes]]] = [[] for _ in socks]  # (sender port, datagram)
    states: list[bytes] = []

    def drain() -> int:
        n = 0
        for s, box in zip(socks, got):
            while True:
                try:
                    data, addr = s.recvfrom(65535)
                    box.append((addr[1], data))
                    n += 1
                except BlockingIOError:
                    break
        return n

    async def settle(cond: Any) -> None:
        async with asyncio.timeout(10):
            while not cond():
                drain()
                await asyncio.sleep(0.001)

    try:
        async with bridge:
            bridge.set_fault(3, api_loss=0.2)
            for k in range(TICKS):
                sent = [lk.rx_datagrams for lk in bridge.api_links]
                for i, data in _client_traffic(rng, mavs, k):
                    socks[i].sendto(data, ("127.0.0.1", bridge.api_port(i)))
                    sent[i] += 1
                await settle(lambda: [lk.rx_datagrams for lk in bridge.api_links] == sent)
                clock.t = (k + 1) * 0.01
                unix[0] += 0.01
                bridge._tick(clock.t, cfg.physics_dt_s)
                st = bridge.dyn.state
                states.append(b"".join(np.ascontiguousarray(a).tobytes() for a in (
                    st.pos_ned_m, st.vel_ned_m_s, st.acc_ned_m_s2, st.vel_int_m_s2, st.yaw_rad,
                    st.yaw_rate_rad_s, st.battery_frac, st.on_ground, bridge.gps_noise_m,
                    bridge.est_pos_err_m, bridge.dyn.setpoints.pos_sp_ned_m,
                    bridge.dyn.setpoints.vel_sp_ned_m_s)) + repr(
                    [(c.mode, c.armed, c.landed_state, c.last_pol_s) for c in bridge.commanders]
                ).encode())
            tx = sum(lk.tx_datagrams for lk in bridge.links)
            await settle(lambda: sum(len(b) for b in got[: N + 1]) >= tx)
            await asyncio.sleep(0.05)
            drain()
            # the GCS socket hears every vehicle's GCS link, flushed in a set's order (not
            # deterministic, old or new): compare each sender's sequence
            who = {lk.local_port: f"{lk.kind}{lk.vehicle}" for lk in bridge.links}
            who[bridge.truth_server.local_port] = "truth"
            per_sender: dict[str, list[bytes]] = {}
            for box in got:
                for port, data in box:
                    per_sender.setdefault(who[port], []).append(data)
            stats = [s.as_dict() for s in bridge.sp_stats]
            modes = [c.mode.value for c in bridge.commanders]
    finally:
        for s in socks:
            s.close()
    return {"got": per_sender, "states": states, "stats": stats, "modes": modes}


async def test_the_new_hot_paths_change_no_byte_and_no_state(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    with monkeypatch.context() as m:
        ref.install(m)
        old = await _run(m)
    new = await _run(monkeypatch)
    assert old["modes"] == new["modes"] and "OFFBOARD" in new["modes"]  # it flew
    assert old["stats"] == new["stats"]
    assert all(s["received"] > 50 for s in new["stats"])
    for k, (a, b) in enumerate(zip(old["states"], new["states"])):
        assert a == b, f"state differs after tick {k}"
    assert old["got"].keys() == new["got"].keys() and len(new["got"]) == 2 * N + 1
    for sender, a in old["got"].items():
        b = new["got"][sender]
        assert len(a) == len(b) and a == b, f"{sender}: {len(a)} vs {len(b)} datagrams"
    assert sum(len(b) for b in new["got"].values()) > 1000
