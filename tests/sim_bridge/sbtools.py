"""Helpers for sim_bridge tests: free UDP ports and a raw pymavlink client over real UDP."""

from __future__ import annotations

import asyncio
import math
import os
import socket
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2

from flockctl.ports import free_udp_ports  # noqa: F401 - the tests import it from here

M = mavlink2


def bridge_config(base: int, n: int, *, time_scale: float, seed: int, params: dict, **kw: Any):
    """A BridgeConfig for tests: vehicle i's API link on ``base + i``, no GCS link, each API link
    bound to an ephemeral port, and an elastic clock (host stalls must not fire failsafes).
    These tests pin PX4's rules and altitudes on ground truth, so the altitude estimate error
    and the slow velocity bias (both calibrated on flock statistics over a minute of flight,
    tests/sim_bridge/test_realism.py, benchmarks/fidelity_px4.py; the bias would move a vehicle
    ~0.25 m/s off its setpoint for a whole short test) are off unless asked for; the fast
    horizontal estimator error and PX4's take-off/landing timing stay on (the defaults)."""
    from sim_bridge import BridgeConfig

    kw.setdefault("vertical_dynamics", False)
    kw.setdefault("estimator", {"vel_bias_sigma_m_s": 0.0})
    return BridgeConfig(max_lag_s=0.25, vehicles=n, base_port=base, gcs_port=0, api_bind_base=0,
                        time_scale=time_scale, seed=seed, params=params, **kw)


class RawClient:
    """A GCS/offboard client speaking raw MAVLink 2 over its own UDP socket (sysid 255/190)."""

    def __init__(
        self, port: int, sysid: int = 255, compid: int = 190, signing_key: bytes | None = None
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self._loop = asyncio.get_running_loop()
        self._event = asyncio.Event()
        self._loop.add_reader(self.sock.fileno(), self._on_readable)
        self.mav = M.MAVLink(None, sysid, compid)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            import time as _t

            self.mav.signing.timestamp = int((_t.time() - 1420070400) * 1e5)
        self.vehicle_addr: tuple[str, int] | None = None
        self.inbox: list[Any] = []
        self.statustexts: list[str] = []
        self._chunks: dict[int, list[str]] = {}
        self.received = 0

    def close(self) -> None:
        try:
            self._loop.remove_reader(self.sock.fileno())
        except (ValueError, RuntimeError):
            pass
        self.sock.close()

    def _on_readable(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if self.vehicle_addr is None:
                self.vehicle_addr = addr
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                self.received += 1
                if m.get_type() == "STATUSTEXT":
                    self._statustext(m)
                self.inbox.append(m)
        self._event.set()

    def _statustext(self, m: Any) -> None:
        """Reassemble MAVLink 2 STATUSTEXT chunks (id != 0)."""
        if m.id == 0:
            self.statustexts.append(m.text)
            return
        parts = self._chunks.setdefault(m.id, [])
        parts.append(m.text)
        if len(m.text) < 50:
            self.statustexts.append("".join(self._chunks.pop(m.id)))

    async def _recv_some(self, timeout_s: float) -> None:
        self._event.clear()
        if self.inbox:
            return
        try:
            async with asyncio.timeout(timeout_s):
                await self._event.wait()
        except TimeoutError:
            return

    async def wait(self, pred: Callable[[Any], bool], timeout_s: float = 5.0) -> Any:
        """Return the first (new) message satisfying ``pred``."""
        async with asyncio.timeout(timeout_s):
            while True:
                while self.inbox:
                    m = self.inbox.pop(0)
                    if pred(m):
                        return m
                await self._recv_some(0.2)

    async def wait_statustext(self, fragment: str, timeout_s: float = 5.0) -> str:
        """Wait until a STATUSTEXT containing ``fragment`` has been received (ever)."""
        async with asyncio.timeout(timeout_s):
            while True:
                for t in self.statustexts:
                    if fragment in t:
                        return t
                self._event.clear()  # keep the inbox: later waits may need those messages
                try:
                    async with asyncio.timeout(0.1):
                        await self._event.wait()
                except TimeoutError:
                    pass

    async def wait_type(self, name: str, timeout_s: float = 5.0, **fields: Any) -> Any:
        return await self.wait(
            lambda m: m.get_type() == name and all(getattr(m, k) == v for k, v in fields.items()),
            timeout_s,
        )

    async def drain(self, duration_s: float) -> list[Any]:
        """Collect every message for ``duration_s`` (wall) seconds."""
        self.inbox.clear()
        await asyncio.sleep(duration_s)
        self._on_readable()
        out = list(self.inbox)
        self.inbox.clear()
        return out

    def send(self, msg: Any, addr: tuple[str, int] | None = None) -> None:
        self.sock.sendto(msg.pack(self.mav), addr or self.vehicle_addr)

    def send_raw(self, data: bytes, addr: tuple[str, int] | None = None) -> None:
        self.sock.sendto(data, addr or self.vehicle_addr)

    async def command(self, target: int, cmd: int, *params: float, timeout_s: float = 3.0) -> Any:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(M.MAVLink_command_long_message(target, 1, cmd, 0, *p))
        return await self.wait(
            lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout_s
        )

    async def heartbeat_of(self, sysid: int, timeout_s: float = 5.0) -> Any:
        return await self.wait(
            lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid, timeout_s
        )

    async def wait_mode(self, sysid: int, custom_mode: int, timeout_s: float = 10.0) -> Any:
        return await self.wait(
            lambda m: (
                m.get_type() == "HEARTBEAT"
                and m.get_srcSystem() == sysid
                and m.custom_mode == custom_mode
            ),
            timeout_s,
        )

    def velocity_setpoint(
        self, target: int, vn: float, ve: float, vd: float, mask: int = 3527, frame: int = 1
    ) -> Any:
        return M.MAVLink_set_position_target_local_ned_message(
            0, target, 1, frame, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0
        )


HOLD = (4 << 16) | (3 << 24)
TAKEOFF = (4 << 16) | (2 << 24)
LAND = (4 << 16) | (6 << 24)
RTL = (4 << 16) | (5 << 24)
OFFBOARD = 6 << 16
NAN = math.nan


def sim_span_s(msgs: list[Any]) -> float:
    """Simulated time covered by ``msgs``, from their time_boot_ms / time_usec stamps (load-proof)."""
    ts = [m.time_boot_ms / 1000.0 for m in msgs if hasattr(m, "time_boot_ms")]
    ts += [
        m.time_usec / 1e6
        for m in msgs
        if hasattr(m, "time_usec") and m.get_type() != "SYSTEM_TIME" and m.get_type() != "PING"
    ]
    return (max(ts) - min(ts)) if len(ts) > 1 else 0.0


def rate_hz(msgs: list[Any], name: str) -> float:
    """Messages of type ``name`` per simulated second over ``msgs``."""
    span = sim_span_s(msgs)
    return sum(m.get_type() == name for m in msgs) / span if span > 0 else 0.0
