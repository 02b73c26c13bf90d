"""A scripted MAVLink peer for the pymavlink adapter's unit tests.

Not a vehicle simulator (that is sim_bridge): it only sends the frames a test tells it to and
records what it receives, over a real UDP socket (or a pty), encoded with pymavlink's codec.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink2

HOLD = 50593792
OFFBOARD = 393216
TAKEOFF = 33816576
LAND = 100925440


class Peer(asyncio.DatagramProtocol):
    def __init__(self, sysid: int = 1, compid: int = 1) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        self.received: list = []
        self.addr: tuple | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self.on_command: Callable[[object], None] | None = None
        self._changed = asyncio.Event()
        self.custom_mode = HOLD
        self.armed = False
        self._beat: asyncio.Task | None = None

    def start_heartbeat(self, period_s: float = 0.1) -> None:
        """Send HEARTBEAT (with ``custom_mode``/``armed``) every ``period_s`` until stopped."""

        async def beat():
            while True:
                if self.addr is not None:
                    self.send(self.heartbeat(self.custom_mode, self.armed))
                await asyncio.sleep(period_s)

        self._beat = asyncio.get_running_loop().create_task(beat())

    def stop_heartbeat(self) -> None:
        if self._beat is not None:
            self._beat.cancel()
            self._beat = None

    # -- socket
    @classmethod
    async def bind(cls, sysid: int = 1, compid: int = 1) -> Peer:
        loop = asyncio.get_running_loop()
        peer = cls(sysid, compid)
        await loop.create_datagram_endpoint(lambda: peer, local_addr=("127.0.0.1", 0))
        return peer

    @property
    def port(self) -> int:
        return self.transport.get_extra_info("sockname")[1]

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.addr = addr
        for m in self.rx.parse_buffer(data) or ():
            if m.get_type() == "BAD_DATA":
                continue
            self.received.append(m)
            if (
                m.get_type() in ("COMMAND_LONG", "PARAM_REQUEST_READ", "PARAM_SET")
                and self.on_command
            ):
                self.on_command(m)
        self._changed.set()
        self._changed = asyncio.Event()

    def close(self) -> None:
        self.stop_heartbeat()
        if self.transport is not None:
            self.transport.close()

    # -- sending
    def send_raw(self, data: bytes, addr: tuple | None = None) -> None:
        self.transport.sendto(data, addr or self.addr)

    def pack(self, msg, mav=None) -> bytes:
        mav = mav or self.mav
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return buf

    def send(self, msg, addr: tuple | None = None) -> None:
        self.send_raw(self.pack(msg), addr)

    def heartbeat(self, custom_mode: int = HOLD, armed: bool = False, status: int = 3) -> object:
        return self.mav.heartbeat_encode(2, 12, 1 | (128 if armed else 0), custom_mode, status)

    def position(
        self, lat=47.3977419, lon=8.5455938, alt_m=488.0, rel_m=0.0, v=(0.0, 0.0, 0.0), hdg=9000
    ):
        return self.mav.global_position_int_encode(
            1000,
            int(lat * 1e7),
            int(lon * 1e7),
            int(alt_m * 1000),
            int(rel_m * 1000),
            int(v[0] * 100),
            int(v[1] * 100),
            int(v[2] * 100),
            hdg,
        )

    def ack(self, command: int, result: int, target=(250, 191)):
        return self.mav.command_ack_encode(command, result, 0, 0, target[0], target[1])

    # -- inspection
    def of_type(self, mtype: str) -> list:
        return [m for m in self.received if m.get_type() == mtype]

    async def wait_for(self, pred: Callable[[], bool], timeout_s: float = 3.0) -> None:
        async with asyncio.timeout(timeout_s):
            while not pred():
                await self._changed.wait()
