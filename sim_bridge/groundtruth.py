"""Ground-truth side channel (not MAVLink): true state of every vehicle as JSON over UDP.

Datagrams (UTF-8 JSON objects, one per datagram, at ``truth_rate_hz`` simulated Hz) are sent
to ``truth_addr:truth_port`` (if configured) and to every address that subscribed. A large
swarm is split into several datagrams (``part``/``parts``), each with up to 64 vehicles::

    {"type": "truth", "seq": 12, "t_s": 3.52, "part": 0, "parts": 1,
     "home": [47.397742, 8.545594, 488.0],
     "vehicles": [{"id": 0, "sysid": 1, "pos_enu_m": [e, n, u], "vel_enu_m_s": [ve, vn, vu],
                   "lat_deg": .., "lon_deg": .., "alt_amsl_m": .., "yaw_rad": ..,
                   "armed": true, "mode": "OFFBOARD", "custom_mode": 393216,
                   "landed_state": 2, "battery_frac": 0.98, "motor_failed": false}, ...]}

``pos_enu_m`` is east/north/up metres about the shared home datum (``home``), i.e. the frame
explicit spawn positions are given in; ``t_s`` is simulated time since bridge start.

The same UDP socket (bound on ``truth_bind_port``, ephemeral if unset) takes JSON requests
and answers each with ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``:

* ``{"cmd": "subscribe"}``: stream truth to the sender's address from now on;
* ``{"cmd": "unsubscribe"}``;
* ``{"cmd": "fault", "vehicles": [0, 3] | "all", "set": {"api_loss": 0.2, ...}}``;
* ``{"cmd": "truth"}``: one snapshot in the reply (``"truth": [...]`` of vehicle objects);
* ``{"cmd": "setpoints", "bound": [h_m_s, v_m_s]}``: what each vehicle received as setpoints
  (``spstats.py``; ``"setpoints": [...]`` per vehicle); ``bound``, optional, sets the speeds above
  which a setpoint is counted ``over_bound`` from now on.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from dataclasses import dataclass
from typing import Any

import msgspec
import numpy as np

log = logging.getLogger(__name__)

__all__ = ["VEHICLES_PER_DATAGRAM", "Truth", "TruthServer"]

VEHICLES_PER_DATAGRAM = 64


@dataclass(frozen=True)
class Truth:
    """True state of all vehicles. Arrays (N, 3) or (N,); ENU metres about the home datum."""

    t_s: float
    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_amsl_m: np.ndarray
    yaw_rad: np.ndarray
    armed: np.ndarray
    mode: list[str]
    custom_mode: list[int]
    landed_state: list[int]
    battery_frac: np.ndarray
    motor_failed: np.ndarray
    first_id: int = 0  # the swarm's id of vehicle 0 here (BridgeConfig.first_id)

    def records(self, start: int = 0, stop: int | None = None) -> list[dict[str, Any]]:
        """JSON-ready per-vehicle dicts (the datagram ``vehicles`` entries)."""
        n = len(self.mode)
        stop = n if stop is None else min(stop, n)
        pos, vel = self.pos_enu_m.tolist(), self.vel_enu_m_s.tolist()
        out = []
        for i in range(start, stop):
            out.append(
                {
                    "id": self.first_id + i,
                    "sysid": self.first_id + i + 1,
                    "pos_enu_m": pos[i],
                    "vel_enu_m_s": vel[i],
                    "lat_deg": float(self.lat_deg[i]),
                    "lon_deg": float(self.lon_deg[i]),
                    "alt_amsl_m": float(self.alt_amsl_m[i]),
                    "yaw_rad": float(self.yaw_rad[i]),
                    "armed": bool(self.armed[i]),
                    "mode": self.mode[i],
                    "custom_mode": int(self.custom_mode[i]),
                    "landed_state": int(self.landed_state[i]),
                    "battery_frac": float(self.battery_frac[i]),
                    "motor_failed": bool(self.motor_failed[i]),
                }
            )
        return out


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, server: TruthServer) -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            reply = self.server.handle_request(data, addr)
        except Exception as exc:  # never crash on a bad request
            log.exception("truth request failed")
            reply = {"ok": False, "error": f"internal error: {exc}"}
        self.server.send_to(reply, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("truth socket: %s", exc)


class TruthServer:
    """Streams :class:`Truth` as JSON datagrams and serves the small control protocol."""

    def __init__(self, bridge: Any) -> None:
        self.bridge = bridge
        cfg = bridge.cfg
        self.destinations: set[tuple[str, int]] = set()
        if cfg.truth_port:
            self.destinations.add((cfg.truth_addr, cfg.truth_port))
        self.period_s = 1.0 / cfg.truth_rate_hz
        self.next_s = 0.0
        self.seq = 0
        self.transport: asyncio.DatagramTransport | None = None
        self.local_port = 0
        self._enc = msgspec.json.Encoder()

    async def start(self, loop: asyncio.AbstractEventLoop) -> None:
        cfg = self.bridge.cfg
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((cfg.bind_addr, cfg.truth_bind_port or 0))
        self.transport, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), sock=sock)
        self.local_port = sock.getsockname()[1]

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    def ports(self) -> dict[str, Any]:
        return {
            "control": self.local_port,
            "destinations": sorted(f"{a}:{p}" for a, p in self.destinations),
        }

    def send_to(self, obj: dict[str, Any], addr: tuple[str, int]) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        try:
            self.transport.sendto(self._enc.encode(obj), addr)
        except OSError as exc:
            log.debug("truth send to %s failed: %s", addr, exc)

    def maybe_send(self, now_s: float) -> None:
        if not self.destinations or now_s < self.next_s:
            return
        self.next_s = max(self.next_s + self.period_s, now_s - self.period_s)
        truth = self.bridge.truth()
        n = len(truth.mode)
        parts = (n + VEHICLES_PER_DATAGRAM - 1) // VEHICLES_PER_DATAGRAM
        home = list(self.bridge.cfg.home)
        for part in range(parts):
            msg = {
                "type": "truth",
                "seq": self.seq,
                "t_s": truth.t_s,
                "part": part,
                "parts": parts,
                "home": home,
                "vehicles": truth.records(
                    part * VEHICLES_PER_DATAGRAM, (part + 1) * VEHICLES_PER_DATAGRAM
                ),
            }
            for dest in list(self.destinations):
                self.send_to(msg, dest)
        self.seq += 1

    def handle_request(self, data: bytes, addr: tuple[str, int]) -> dict[str, Any]:
        try:
            req = msgspec.json.decode(data)
        except msgspec.DecodeError as exc:
            return {"ok": False, "error": f"not JSON: {exc}"}
        if not isinstance(req, dict):
            return {"ok": False, "error": "request must be a JSON object"}
        cmd = req.get("cmd")
        if cmd == "subscribe":
            self.destinations.add((addr[0], addr[1]))
            return {"ok": True, "cmd": cmd}
        if cmd == "unsubscribe":
            self.destinations.discard((addr[0], addr[1]))
            return {"ok": True, "cmd": cmd}
        if cmd == "truth":
            t = self.bridge.truth()
            return {"ok": True, "cmd": cmd, "t_s": t.t_s, "truth": t.records()}
        if cmd == "setpoints":
            bound = req.get("bound")
            if bound is not None:
                ok = (isinstance(bound, list) and len(bound) == 2 and all(
                    isinstance(b, (int, float)) and not isinstance(b, bool) and b > 0 for b in bound))
                if not ok:
                    return {"ok": False, "error": "bound must be [h_m_s, v_m_s], both > 0"}
                self.bridge.sp_bound = (float(bound[0]), float(bound[1]))
            return {"ok": True, "cmd": cmd, "bound": self.bridge.sp_bound,
                    "setpoints": [dict(s.as_dict(), id=self.bridge.cfg.first_id + i)
                                  for i, s in enumerate(self.bridge.sp_stats)]}
        if cmd == "fault":
            veh = req.get("vehicles", "all")
            n = self.bridge.n
            if veh == "all":
                targets = list(range(n))
            elif isinstance(veh, list) and all(
                isinstance(v, int) and not isinstance(v, bool) and 0 <= v < n for v in veh
            ):
                targets = veh
            else:
                return {"ok": False, "error": f'vehicles must be "all" or indices 0..{n - 1}'}
            changes = req.get("set", {})
            if not isinstance(changes, dict):
                return {"ok": False, "error": "set must be an object"}
            try:
                for i in targets:
                    self.bridge.set_fault(i, **changes)
            except ValueError as exc:
                return {"ok": False, "error": str(exc)}
            return {"ok": True, "cmd": cmd, "vehicles": targets}
        return {"ok": False, "error": f"unknown cmd {cmd!r}"}
