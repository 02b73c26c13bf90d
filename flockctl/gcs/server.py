"""The ground station's web server (aiohttp): the page, the JSON API, the live stream.

    GET  /                    the monitor page (plain JS + canvas, served from flockctl/gcs/page/)
    GET  /static/<file>       its script and style sheet
    GET  /api/state           the swarm's state as JSON (?history=1 adds the metric history)
    GET  /api/ws              WebSocket: the same JSON pushed on every change, at most MAX_RATE_HZ
    POST /api/command         {"kind": ..., "targets": [ids] (omit = all), "velocity": [vx, vy],
                              "id": "optional-client-id"} -> {"id": ..., "command": {...}}
    GET  /api/command/<id>    a command's record: each target's acknowledgement
    POST /api/vehicle/command {"kind": "land"|"rtl", "sysid": n} (or "agent": i): COMMAND_LONG
                              to that vehicle over its own MAVLink link -> {"id": ..., "command": {...}}
    GET  /api/vehicle/command/<id>  its record: PX4's COMMAND_ACK result
    POST /api/alerts/ack      {"ids": [alert ids]} or {} for all -> {"acknowledged": n}
    GET|POST /api/replay      replay only: {"seek_s": s, "speed": x, "paused": bool} -> position

Bound to loopback by default. On any other interface every request but the static files needs
the token (``Authorization: Bearer <token>``, or ``?token=<token>`` in the URL, which the page
passes on to its own requests).
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import secrets
from importlib import resources
from typing import Any

from aiohttp import WSMsgType, web

from flockctl.gcs.station import CommandError, GroundStation, parse_command, parse_vehicle_command

log = logging.getLogger(__name__)

__all__ = ["make_app", "WebServer", "is_loopback", "parse_bind"]

#: the page's updates: at 100 agents a push costs ~2 ms of the station's core (the snapshot and
#: its JSON), and the page needs 10 a second (benchmarks/bench_gcs.py)
MAX_RATE_HZ = 12.5
DEFAULT_PORT = 8470
_STATIC = {"app.js": "application/javascript", "style.css": "text/css"}


def is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return host == "localhost"
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_bind(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port). ValueError on anything else."""
    host, _, port = text.rpartition(":")
    p = int(port)
    if not 0 <= p <= 65535:
        raise ValueError(f"port {p} out of range")
    return (host.strip("[]") or default_host), p


def _page(name: str) -> bytes:
    return resources.files("flockctl.gcs").joinpath("page", name).read_bytes()


def make_app(station: GroundStation, *, token: str | None = None) -> web.Application:
    """The aiohttp application. ``token``: required on every API request and the page."""

    def authorised(request: web.Request) -> bool:
        if token is None:
            return True
        got = request.query.get("token", "")
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            got = auth[7:]
        return hmac.compare_digest(got.encode(), token.encode())

    @web.middleware
    async def guard(request: web.Request, handler):
        if request.path.startswith("/static/") or request.path == "/favicon.ico" or authorised(request):
            resp = await handler(request)
        else:
            resp = web.json_response({"error": "token required (?token=... or Authorization: Bearer ...)"},
                                     status=401)
        resp.headers["Cache-Control"] = "no-store"
        resp.headers["X-Content-Type-Options"] = "nosniff"
        return resp

    async def index(request: web.Request) -> web.Response:
        return web.Response(body=_page("index.html"), content_type="text/html",
                            headers={"Content-Security-Policy":
                                     "default-src 'self'; connect-src 'self' ws: wss:; img-src 'self' data:"})

    async def static(request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in _STATIC:
            raise web.HTTPNotFound()
        return web.Response(body=_page(name), content_type=_STATIC[name])

    async def state(request: web.Request) -> web.Response:
        hist = request.query.get("history") in ("1", "true")
        return web.Response(body=station.state_json(history=hist), content_type="application/json")

    async def command(request: web.Request) -> web.Response:
        try:
            body = await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError):
            return web.json_response({"error": "body must be JSON"}, status=400)
        try:
            kind, targets, vel, cid, goal = parse_command(body)
            rec = station.command(kind, targets, vel, cid, goal=goal)
        except CommandError as exc:
            return web.json_response({"error": str(exc)}, status=400)
        except Exception as exc:  # noqa: BLE001 - the bus refused it
            log.warning("command not sent: %s", exc)
            return web.json_response({"error": f"not sent: {exc}"}, status=503)
        return web.json_response({"id": rec.id, "command": rec.as_dict()})

    async def timeline(request: web.Request) -> web.Response:
        try:
            after = int(request.query.get("after", "0"))
        except ValueError:
            return web.json_response({"error": "after must be a mark id (an integer)"}, status=400)
        return web.json_response({"marks": station.monitor.timeline_since(after)})

    async def command_status(request: web.Request) -> web.Response:
        rec = station.monitor.commands.get(request.match_info["id"])
        if rec is None:
            raise web.HTTPNotFound()
        return web.json_response(rec.as_dict())

    async def vehicle_command(request: web.Request) -> web.Response:
        try:
            body = await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError):
            return web.json_response({"error": "body must be JSON"}, status=400)
        try:
            kind, sysid = parse_vehicle_command(body)
            if station.replay is not None:
                raise CommandError("this ground station replays a recording: commands are off")
            rec = station.vehicle_command(kind, sysid)
        except CommandError as exc:
            return web.json_response({"error": str(exc)}, status=400)
        except OSError as exc:
            log.warning("vehicle command not sent: %s", exc)
            return web.json_response({"error": f"not sent: {exc}"}, status=503)
        return web.json_response({"id": rec.id, "command": rec.as_dict()})

    async def vehicle_command_status(request: web.Request) -> web.Response:
        for rec in station.monitor.vehicle_commands:
            if rec.id == request.match_info["id"]:
                return web.json_response(rec.as_dict())
        raise web.HTTPNotFound()

    async def ack(request: web.Request) -> web.Response:
        try:
            body = await request.json() if request.can_read_body else {}
        except (json.JSONDecodeError, UnicodeDecodeError):
            return web.json_response({"error": "body must be JSON"}, status=400)
        ids = body.get("ids") if isinstance(body, dict) else None
        if ids is not None and not (isinstance(ids, list) and all(isinstance(i, int) for i in ids)):
            return web.json_response({"error": "ids must be a list of alert ids"}, status=400)
        return web.json_response({"acknowledged": station.monitor.acknowledge(ids)})

    async def ws(request: web.Request) -> web.WebSocketResponse:
        # uncompressed: per-message deflate of each push cost the station more CPU than the
        # snapshot's JSON at 100 agents (py-spy); ~25 kB x 12.5 Hz is nothing on a LAN
        sock = web.WebSocketResponse(heartbeat=10.0, compress=False)
        await sock.prepare(request)
        sender = asyncio.create_task(_push(sock))
        try:
            async for msg in sock:  # the page sends nothing we need; this notices the close
                if msg.type in (WSMsgType.ERROR, WSMsgType.CLOSE):
                    break
        finally:
            sender.cancel()
        return sock

    async def _push(sock: web.WebSocketResponse) -> None:
        last = -1
        period = 1.0 / MAX_RATE_HZ
        try:
            while not sock.closed:
                v = station.monitor.version
                if v != last:
                    last = v
                    await sock.send_bytes(station.state_json())
                await asyncio.sleep(period)
        except (ConnectionError, RuntimeError):
            pass

    async def no_content(request: web.Request) -> web.Response:
        return web.Response(status=204)

    async def replay(request: web.Request) -> web.Response:
        player = station.replay
        if player is None:
            raise web.HTTPNotFound()
        if request.method == "GET":
            return web.json_response(player.status())
        try:
            body = await request.json()
            if not isinstance(body, dict):
                raise ValueError("expected a JSON object")
            return web.json_response(player.control(body))
        except (ValueError, TypeError) as exc:
            return web.json_response({"error": str(exc)}, status=400)

    app = web.Application(middlewares=[guard], client_max_size=64 * 1024)
    app.router.add_get("/api/replay", replay)
    app.router.add_post("/api/replay", replay)
    app.router.add_get("/", index)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/favicon.ico", no_content)
    app.router.add_get("/api/state", state)
    app.router.add_get("/api/ws", ws)
    app.router.add_get("/api/timeline", timeline)
    app.router.add_post("/api/command", command)
    app.router.add_get("/api/command/{id}", command_status)
    app.router.add_post("/api/alerts/ack", ack)
    app.router.add_post("/api/vehicle/command", vehicle_command)
    app.router.add_get("/api/vehicle/command/{id}", vehicle_command_status)
    return app


class WebServer:
    """``async with WebServer(station, host, port, token) as srv: print(srv.url)``.

    Binding anything but loopback needs a token: the one given, else a fresh random one.
    """

    def __init__(self, station: GroundStation, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 token: str | None = None):
        self.station = station
        self.host = host
        self.port = port
        if token is None and not is_loopback(host):
            token = secrets.token_urlsafe(16)
        self.token = token
        self._runner: web.AppRunner | None = None

    @property
    def url(self) -> str:
        host = self.host if self.host not in ("0.0.0.0", "::", "") else "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    async def __aenter__(self) -> "WebServer":
        self._runner = web.AppRunner(make_app(self.station, token=self.token), access_log=None,
                                     handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port, reuse_address=True)
        await site.start()
        if self.port == 0:
            self.port = self._runner.addresses[0][1]
        log.info("ground station at %s", self.url)
        return self

    async def __aexit__(self, *exc: Any) -> None:
        if self._runner is not None:
            await self._runner.cleanup()
