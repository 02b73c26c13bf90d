"""AutopilotLink benchmark: both adapters against one sim_bridge vehicle (a subprocess).

    python benchmarks/bench_autopilot.py [--seconds 8] [--kinds pymavlink,mavsdk]

The vehicle talks to an in-process UDP relay that forwards to the link and time-stamps what
passes (same monotonic clock as the link). Figures per adapter:

- command round trip: ``arm``/``disarm`` COMMAND_ACK latency (the ACK alone) and the full
  confirmed ``arm()`` (ACK + HEARTBEAT showing armed);
- telemetry-to-notification latency: relay forward of a GLOBAL_POSITION_INT datagram ->
  the link's state update (``position_monotonic_s``) and -> a ``wait_position()`` waiter waking;
- setpoint stream: SET_POSITION_TARGET_LOCAL_NED rate seen by the relay while an agent updates
  at 20 Hz, and while it updates at 5 Hz (the link fills in);
- CPU of this process (link + relay) idle-connected and while streaming, in % of one core.

Baseline measured in the same run: a plain asyncio socket behind the same relay (no MAVLink
decoding at all): its wake-up latency and the relay's own CPU, so the ratios show what the
adapter itself costs.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flockctl.autopilot import open_link
from flockctl.ports import free_udp_ports as free_port
from sim_bridge.process import BridgeProcess


def frame_ids(data: bytes):
    """Message ids of the MAVLink 2 frames in one datagram."""
    i = 0
    n = len(data)
    while i + 12 <= n and data[i] == 0xFD:
        ln = data[i + 1]
        signed = data[i + 2] & 1
        yield data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        i += 12 + ln + (13 if signed else 0)


class Relay:
    """vehicle <-> relay <-> client, stamping GLOBAL_POSITION_INT and counting setpoints."""

    def __init__(self) -> None:
        self.vehicle_addr = None
        self.client_addr: tuple | None = None
        self.last_pos_fwd_s = float("nan")
        self.setpoints = 0
        self.datagrams = 0

    async def start(self, vehicle_side_port: int, client_port: int) -> None:
        loop = asyncio.get_running_loop()
        relay = self
        self.client_addr = ("127.0.0.1", client_port)

        class FromVehicle(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                relay.vehicle_addr = addr
                ids = list(frame_ids(data))
                relay.datagrams += len(
                    ids
                )  # frames, not datagrams (PX4 packs several per datagram)
                if 33 in ids:
                    relay.last_pos_fwd_s = time.monotonic()
                relay.to_client.sendto(data, relay.client_addr)

        class FromClient(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                relay.client_addr = addr
                if relay.vehicle_addr is None:
                    return
                relay.setpoints += sum(1 for m in frame_ids(data) if m == 84)
                relay.to_vehicle.sendto(data, relay.vehicle_addr)

        self.to_vehicle, _ = await loop.create_datagram_endpoint(
            FromVehicle, local_addr=("127.0.0.1", vehicle_side_port)
        )
        self.to_client, _ = await loop.create_datagram_endpoint(
            FromClient, local_addr=("127.0.0.1", 0)
        )

    def close(self) -> None:
        self.to_vehicle.close()
        self.to_client.close()


def pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


async def cpu_over(seconds: float) -> float:
    c0, w0 = time.process_time(), time.monotonic()
    await asyncio.sleep(seconds)
    return 100.0 * (time.process_time() - c0) / (time.monotonic() - w0)


async def bridge_proc(relay_port: int):
    return BridgeProcess(
        [
            "--vehicles",
            "1",
            "--base-port",
            str(relay_port),
            "--gcs-port",
            "0",
            "--api-bind-base",
            "0",
            "--param",
            "COM_DISARM_PRFLT=60",
        ]
    )


async def baseline(seconds: float) -> dict:
    """No MAVLink: a raw socket behind the relay; wake-up latency of position datagrams, CPU."""
    relay_port, client_port = free_port(), free_port()
    relay = Relay()
    lat: list[float] = []
    loop = asyncio.get_running_loop()

    class Raw(asyncio.DatagramProtocol):
        def connection_made(self, transport):
            self.t = transport

        def datagram_received(self, data, addr):
            if 33 in frame_ids(data):
                lat.append(time.monotonic() - relay.last_pos_fwd_s)
            # keep the vehicle's partner latched with a heartbeat-sized reply once a second
            if not hasattr(self, "sent") or time.monotonic() - self.sent > 1.0:
                self.sent = time.monotonic()
                self.t.sendto(
                    bytes.fromhex("fd09000000fabf00000000000000000608000403") + b"\x00\x00", addr
                )

    raw_t, _ = await loop.create_datagram_endpoint(Raw, local_addr=("127.0.0.1", client_port))
    await relay.start(relay_port, client_port)
    async with await bridge_proc(relay_port):
        await asyncio.sleep(1.0)
        lat.clear()
        d0 = relay.datagrams
        cpu = await cpu_over(seconds)
        rate = (relay.datagrams - d0) / seconds
    raw_t.close()
    relay.close()
    return {"latency_ms": [x * 1e3 for x in lat], "cpu_pct": cpu, "datagrams": rate}


async def bench(kind: str, seconds: float) -> dict:
    relay_port, client_port = free_port(), free_port()
    relay = Relay()
    await relay.start(relay_port, client_port)
    out: dict = {}
    try:
        async with (
            await bridge_proc(relay_port),
            open_link(f"udpin:127.0.0.1:{client_port}", kind, setpoint_timeout_s=5.0) as link,
        ):
            t0 = time.monotonic()
            await link.connect(timeout_s=15.0)
            out["connect_s"] = time.monotonic() - t0
            await link.wait_for(lambda t: t.has_position and t.home is not None, 10.0)
            await asyncio.sleep(2.0)  # stream setup settles

            # telemetry -> notification latency
            state_lat, wake_lat = [], []
            seq0 = link.telemetry().position_seq
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                t = await link.wait_position(2.0)
                now = time.monotonic()
                fwd = relay.last_pos_fwd_s
                state_lat.append((t.position_monotonic_s - fwd) * 1e3)
                wake_lat.append((now - fwd) * 1e3)
            out["pos_state_ms"] = state_lat
            out["pos_wake_ms"] = wake_lat
            out["pos_rate_hz"] = (
                link.telemetry().position_seq - seq0
            ) / seconds  # a waiter may skip some
            d0 = relay.datagrams
            out["cpu_idle_pct"] = await cpu_over(seconds)
            out["vehicle_datagrams_s"] = (relay.datagrams - d0) / seconds

            # command round trips (ACK only, then confirmed arm())
            ack_ms, arm_ms = [], []
            for _ in range(8):
                t0 = time.monotonic()
                if kind == "pymavlink":
                    await link._simple_command(400, (1, 0))
                else:
                    await link._call(link._action.arm)
                ack_ms.append((time.monotonic() - t0) * 1e3)
                await link.wait_for(lambda t: t.armed, 3.0)
                await link.disarm()
            for _ in range(4):
                t0 = time.monotonic()
                await link.arm()
                arm_ms.append((time.monotonic() - t0) * 1e3)
                await link.disarm()
            out["ack_ms"], out["arm_confirmed_ms"] = ack_ms, arm_ms

            # setpoint stream (no OFFBOARD needed to measure the stream itself)
            for agent_hz in (20.0, 5.0):
                n0 = relay.setpoints
                c0, w0 = time.process_time(), time.monotonic()
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    await link.set_velocity_ned(0.0, 0.0, 0.0)
                    await asyncio.sleep(1.0 / agent_hz)
                wall = time.monotonic() - w0
                out[f"sp_rate_{int(agent_hz)}hz_agent"] = (relay.setpoints - n0) / wall
                out[f"cpu_stream_{int(agent_hz)}hz_pct"] = 100.0 * (time.process_time() - c0) / wall
            await link.hold()
    finally:
        relay.close()
    return out


def summary(xs: list[float]) -> str:
    return (
        f"p50 {pct(xs, 0.5):6.2f}  p90 {pct(xs, 0.9):6.2f}  p99 {pct(xs, 0.99):6.2f}  (n={len(xs)})"
    )


async def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--kinds", default="pymavlink,mavsdk")
    a = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    base = await baseline(a.seconds)
    print(
        f"baseline (raw socket behind the relay, no MAVLink): wake latency ms {summary(base['latency_ms'])}; "
        f"CPU {base['cpu_pct']:.1f}% of a core; vehicle output {base['datagrams']:.0f} msgs/s (PX4 default streams)"
    )
    b50 = pct(base["latency_ms"], 0.5)
    for kind in a.kinds.split(","):
        r = await bench(kind, a.seconds)
        print(f"\n== {kind} ==")
        print(f"connect                  {r['connect_s']:.2f} s")
        print(f"arm COMMAND_ACK RTT ms   {summary(r['ack_ms'])}")
        print(
            f"arm() confirmed ms       {summary(r['arm_confirmed_ms'])}   (ACK + a HEARTBEAT showing armed)"
        )
        print(
            f"position -> state ms     {summary(r['pos_state_ms'])}   ({pct(r['pos_state_ms'], 0.5) / b50:.1f}x baseline p50)"
        )
        print(
            f"position -> waiter ms    {summary(r['pos_wake_ms'])}   rate {r['pos_rate_hz']:.1f} Hz"
        )
        print(
            f"setpoints on the wire    {r['sp_rate_20hz_agent']:.1f} Hz with a 20 Hz agent, "
            f"{r['sp_rate_5hz_agent']:.1f} Hz with a 5 Hz agent"
        )
        print(
            f"CPU (link+relay)         idle {r['cpu_idle_pct']:.1f}%  streaming {r['cpu_stream_20hz_pct']:.1f}% "
            f"of a core ({r['cpu_idle_pct'] / base['cpu_pct']:.2f}x the relay-only baseline); vehicle output "
            f"{r['vehicle_datagrams_s']:.0f} msgs/s ({r['vehicle_datagrams_s'] / base['datagrams']:.2f}x default)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main()))
