"""AutopilotLink over the MAVSDK 4.x native binding (``mavsdk`` wheel, libcmavsdk via ctypes).

MAVSDK owns the socket, the GCS heartbeat, command retries and the 20 Hz offboard stream.
This adapter adds what the port promises on top:
- telemetry subscriptions (callbacks on MAVSDK's thread) decoded and handed to the loop with
  ``loop.call_soon_threadsafe``; blocking plugin calls run in the default executor;
- mode changes confirmed from HEARTBEAT.custom_mode (raw HEARTBEATs via the MavlinkDirect
  plugin, plus MAVSDK's ``flight_mode``), never from MAVSDK's own result (which returns on PX4's
  first, immediate ACK); after a state command a HEARTBEAT is requested (REQUEST_MESSAGE 0);
- heartbeat age and ``system_status`` from those HEARTBEATs (and the ``health`` subscription,
  which MAVSDK fires on each HEARTBEAT);
- the same setpoint validation/clamping and staleness guard as the pymavlink adapter;
- MAVSDK errors translated: TIMEOUT / NO_SYSTEM / CONNECTION_ERROR -> LinkError, other
  results -> CommandRejected(command, result name).

Differences from pymavlink (documented in ``docs/autopilot.md``): takeoff sets
``MIS_TAKEOFF_ALT`` then sends MAVSDK's all-NaN NAV_TAKEOFF (PX4: home + MIS_TAKEOFF_ALT);
MAVSDK's velocity setpoint always carries a yaw (type_mask 2503), so ``yaw_rad=None`` holds the
heading seen when the stream started; leaving OFFBOARD goes through ``offboard.stop()``, which
MAVSDK implements as stream stop + Hold.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
from collections.abc import Callable
from typing import Any

from mavsdk.asyncio import Configuration, Mavsdk
from mavsdk.asyncio.exceptions import MavsdkError
from mavsdk.plugins.action import Action, ActionError
from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkDirectError, MavlinkMessage
from mavsdk.plugins.offboard import Offboard, OffboardError, VelocityNedYaw
from mavsdk.plugins.param import Param, ParamError
from mavsdk.plugins.telemetry import FlightMode as MsFlightMode
from mavsdk.plugins.telemetry import Telemetry as MsTelemetry
from mavsdk.plugins.telemetry import TelemetryError

from flockctl.errors import CommandRejected, LinkError

from ._core import NAN, LinkCore
from .port import (
    ZERO_SETPOINT,
    FlightMode,
    HomePosition,
    LandedState,
    LinkOptions,
    VelocitySetpoint,
    decode_px4_custom_mode,
)
from .url import MavlinkUrl, parse_url

log = logging.getLogger(__name__)

__all__ = ["MavsdkLink"]

_MODES = {
    MsFlightMode.READY: FlightMode.READY,
    MsFlightMode.TAKEOFF: FlightMode.TAKEOFF,
    MsFlightMode.HOLD: FlightMode.HOLD,
    MsFlightMode.MISSION: FlightMode.MISSION,
    MsFlightMode.RETURN_TO_LAUNCH: FlightMode.RTL,
    MsFlightMode.LAND: FlightMode.LAND,
    MsFlightMode.OFFBOARD: FlightMode.OFFBOARD,
    MsFlightMode.FOLLOW_ME: FlightMode.FOLLOW_TARGET,
    MsFlightMode.MANUAL: FlightMode.MANUAL,
    MsFlightMode.ALTCTL: FlightMode.ALTCTL,
    MsFlightMode.POSCTL: FlightMode.POSCTL,
    MsFlightMode.ACRO: FlightMode.ACRO,
    MsFlightMode.STABILIZED: FlightMode.STABILIZED,
}
_LINK_RESULTS = {"TIMEOUT", "NO_SYSTEM", "CONNECTION_ERROR"}
# commands whose effect shows in HEARTBEAT (after their ACK we ask PX4 for one at once)
_STATE_COMMANDS = frozenset(
    {"ARM", "DISARM", "KILL", "NAV_TAKEOFF", "NAV_LAND", "DO_SET_MODE HOLD", "DO_SET_MODE RTL",
     "DO_SET_MODE OFFBOARD", "OFFBOARD_STOP"}
)  # fmt: skip
_lib_log = logging.getLogger(__name__ + ".libmavsdk")
_lib_log_routed = False


def _route_libmavsdk_logs() -> None:
    """Send libmavsdk's console output to Python logging (once per process: MAVSDK's log
    subscription is global). The callback runs on MAVSDK's thread; logging is thread-safe."""
    global _lib_log_routed
    if _lib_log_routed:
        return
    from mavsdk.logging import log_subscribe

    levels = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}

    def handler(level: Any, message: str, file: str | None, line: int) -> bool:
        _lib_log.log(levels.get(int(level), logging.INFO), "%s (%s:%s)", message, file, line)
        return True  # suppress libmavsdk's own printing

    log_subscribe(handler)
    _lib_log_routed = True


def _finite(x: float) -> float:
    return x if isinstance(x, (int, float)) and math.isfinite(x) else NAN


class MavsdkLink(LinkCore):
    """AutopilotLink on MAVSDK 4.x. ``MavsdkLink(url, options=None)``; see module docstring."""

    kind = "mavsdk"

    def __init__(self, url: str | MavlinkUrl, options: LinkOptions | None = None) -> None:
        super().__init__(options or LinkOptions())
        self.url = url if isinstance(url, MavlinkUrl) else parse_url(url)
        self._mavsdk: Mavsdk | None = None
        self._system = None  # mavsdk.asyncio.System
        self._telemetry: MsTelemetry | None = None
        self._action: Action | None = None
        self._offboard: Offboard | None = None
        self._param: Param | None = None
        self._direct: MavlinkDirect | None = None
        self._hb_request_s = -math.inf
        self._subs: list[tuple[Callable[[Any], None], Any]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._streaming = False
        self._yaw_hold_deg = 0.0
        self._mode_lock = asyncio.Lock()
        self._stream_started_s = NAN
        self._starting = False
        self.stream_restarts = 0  # how often MAVSDK's stream was restarted before OFFBOARD

    # ------------------------------------------------------------------ lifecycle
    async def _open(self) -> None:
        self._loop = asyncio.get_running_loop()
        _route_libmavsdk_logs()
        o = self.options
        cfg = Configuration.create_manual(o.source_system, o.source_component, True)
        self._mavsdk = Mavsdk(cfg)
        try:
            await self._mavsdk.add_any_connection(self.url.mavsdk())
        except MavsdkError as e:
            raise LinkError(f"{self.url}: MAVSDK could not open the connection: {e}") from e

    async def _close_transport(self) -> None:
        self._streaming = False
        loop = asyncio.get_running_loop()
        subs, self._subs = self._subs, []
        for unsubscribe, handle in subs:
            try:
                unsubscribe(handle)
            except Exception as e:  # noqa: BLE001  (teardown best effort)
                log.debug("mavsdk unsubscribe failed: %s", e)
        for plugin in (self._direct, self._offboard, self._action, self._param, self._telemetry):
            if plugin is not None:
                try:
                    plugin.destroy()
                except Exception as e:  # noqa: BLE001  (teardown best effort)
                    log.debug("mavsdk plugin destroy failed: %s", e)
        self._offboard = self._action = self._param = self._telemetry = self._direct = None
        if self._mavsdk is not None:
            m, self._mavsdk = self._mavsdk, None
            await loop.run_in_executor(None, m.destroy)

    async def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(None, fn, *args)

    def _from_thread(self, handler: Callable[[Any], None]) -> Callable[[Any, Any], None]:
        """A MAVSDK callback that only hands the decoded value to the loop."""
        loop = self._loop
        assert loop is not None

        def cb(data: Any, _user: Any = None) -> None:
            try:
                loop.call_soon_threadsafe(self._on_update, handler, data)
            except RuntimeError:  # loop closed during teardown
                pass

        return cb

    def _on_update(self, handler: Callable[[Any], None], data: Any) -> None:
        if self._closed:
            return
        try:
            handler(data)
        except Exception:
            log.exception("%s: telemetry handler failed", self.kind)
            return
        self._state.received_s = self._clock()
        self._notify()

    async def connect(self, timeout_s: float = 10.0) -> None:
        if self._mavsdk is None:
            raise LinkError("open the link first: 'async with link: await link.connect()'")
        want = self.options.target_system
        try:
            async with asyncio.timeout(timeout_s):
                system = None
                while system is None:
                    if want is None:
                        system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
                        if system is None:
                            raise TimeoutError
                    else:
                        for s in await self._mavsdk.get_systems():
                            if await s.get_system_id() == want and await s.has_autopilot():
                                system = s
                                break
                        else:
                            await asyncio.sleep(0.1)
                while not await system.is_connected():
                    await asyncio.sleep(0.05)
        except TimeoutError:
            raise LinkError(
                f"{self.url}: MAVSDK found no autopilot within {timeout_s:g} s"
            ) from None
        self._system = system
        raw = system._system
        self._state.system_id = await system.get_system_id()
        self._telemetry = MsTelemetry(raw)
        self._action = Action(raw)
        self._offboard = Offboard(raw)
        self._param = Param(raw)
        self._subscribe_all(raw)
        self._subscribe_heartbeat(raw)
        await self._poll_initial()
        self._connected = True
        self._heartbeat_seen()
        for setter, hz in (("set_rate_position", 20.0), ("set_rate_landed_state", 5.0)):
            try:
                await self._call(getattr(self._telemetry, setter), hz)
            except TelemetryError as e:
                log.info("%s: %s(%g) failed: %s", self.kind, setter, hz, e)
        log.info(
            "%s: connected to sysid %s via %s", self.kind, self._state.system_id, self.url.mavsdk()
        )

    async def _poll_initial(self) -> None:
        """MAVSDK subscriptions fire on change: read the cached values once after subscribing."""
        t = self._telemetry
        s = self._state
        for getter, apply in (
            (t.flight_mode, lambda m: setattr(s, "mode", _MODES.get(m, FlightMode.UNKNOWN))),
            (t.armed, lambda a: setattr(s, "armed", bool(a))),
            (t.landed_state, lambda ls: setattr(s, "landed_state", LandedState(int(ls)))),
            (
                t.gps_info,
                lambda g: (
                    setattr(s, "gps_fix_type", int(g.fix_type)),
                    setattr(s, "gps_satellites", int(g.num_satellites)),
                ),
            ),
        ):
            try:
                apply(await self._call(getter))
            except (TelemetryError, ValueError) as e:
                log.debug(
                    "%s: initial %s unavailable: %s",
                    self.kind,
                    getattr(getter, "__name__", getter),
                    e,
                )
        self._notify()

    def _subscribe_all(self, raw_system: Any) -> None:
        t = self._telemetry
        assert t is not None
        s = self._state

        def on_position(p: Any) -> None:
            s.lat_deg = _finite(p.latitude_deg)
            s.lon_deg = _finite(p.longitude_deg)
            s.alt_amsl_m = _finite(p.absolute_altitude_m)
            s.rel_alt_m = _finite(p.relative_altitude_m)
            self._notify_position()

        def on_velocity(v: Any) -> None:
            s.vel_ned_m_s = (_finite(v.north_m_s), _finite(v.east_m_s), _finite(v.down_m_s))

        def on_home(h: Any) -> None:
            if math.isfinite(h.latitude_deg) and math.isfinite(h.absolute_altitude_m):
                s.home = HomePosition(h.latitude_deg, h.longitude_deg, h.absolute_altitude_m)

        def on_armed(a: bool) -> None:
            s.armed = bool(a)

        def on_mode(m: Any) -> None:
            s.mode = _MODES.get(m, FlightMode.UNKNOWN)

        def on_landed(ls: Any) -> None:
            try:
                s.landed_state = LandedState(int(ls))
            except ValueError:
                s.landed_state = LandedState.UNDEFINED

        def on_heading(h: Any) -> None:
            s.heading_deg = _finite(h.heading_deg)

        def on_gps(g: Any) -> None:
            s.gps_fix_type = int(g.fix_type)
            s.gps_satellites = int(g.num_satellites)

        def on_battery(b: Any) -> None:
            r = _finite(b.remaining_percent)
            s.battery_remaining_frac = r / 100.0 if math.isfinite(r) else NAN

        def on_health(h: Any) -> None:
            s.armable = bool(h.is_armable)
            self._heartbeat_seen()  # MAVSDK fires health on every HEARTBEAT

        def on_text(st: Any) -> None:
            # StatusTextType DEBUG..EMERGENCY = 0..7 is MAV_SEVERITY 7..0
            self._log_statustext(7 - int(getattr(st.type, "value", 1)), str(st.text))

        def on_connected(c: bool) -> None:
            if not c:
                self._link_lost()

        subs = [
            ("position", on_position),
            ("velocity_ned", on_velocity),
            ("home", on_home),
            ("armed", on_armed),
            ("flight_mode", on_mode),
            ("landed_state", on_landed),
            ("heading", on_heading),
            ("gps_info", on_gps),
            ("battery", on_battery),
            ("health", on_health),
            ("status_text", on_text),
        ]
        for name, handler in subs:
            handle = getattr(t, f"subscribe_{name}")(self._from_thread(handler))
            self._subs.append((getattr(t, f"unsubscribe_{name}"), handle))
        cb = self._from_thread(on_connected)
        handle = raw_system.subscribe_is_connected(lambda c, _u=None: cb(c))
        self._subs.append((raw_system.unsubscribe_is_connected, handle))

    def _subscribe_heartbeat(self, raw_system: Any) -> None:
        """Raw HEARTBEATs via MavlinkDirect: system_status (MAVSDK does not expose it), armed and
        mode straight from custom_mode, and a way to ask for a HEARTBEAT after a command."""
        try:
            self._direct = MavlinkDirect(raw_system)
        except (RuntimeError, ValueError) as e:
            log.info("%s: MavlinkDirect unavailable (%s): heartbeat from health only", self.kind, e)
            return
        sysid = self._state.system_id
        compid = self.options.target_component
        s = self._state

        def on_heartbeat(msg: Any) -> None:
            if msg.system_id != sysid or msg.component_id != compid:
                return
            f = json.loads(msg.fields_json)
            base = int(f.get("base_mode", 0))
            s.armed = bool(base & 128)
            s.mode = (
                decode_px4_custom_mode(int(f.get("custom_mode", 0)))
                if base & 1
                else FlightMode.UNKNOWN
            )
            s.system_status = int(f.get("system_status", 0))
            self._heartbeat_seen()

        handle = self._direct.subscribe_message("HEARTBEAT", self._from_thread(on_heartbeat))
        self._subs.append((self._direct.unsubscribe_message, handle))

    def _request_heartbeat_soon(self) -> None:
        """REQUEST_MESSAGE(HEARTBEAT) now and 0.2 s later, as the pymavlink adapter does."""
        if self._direct is None:
            return
        self._send_heartbeat_request()
        asyncio.get_running_loop().call_later(0.2, self._send_heartbeat_request)

    def _send_heartbeat_request(self) -> None:
        now = asyncio.get_running_loop().time()
        if self._closed or self._direct is None or now - self._hb_request_s < 0.02:
            return
        self._hb_request_s = now
        sysid, o = self._state.system_id, self.options
        fields = {"target_system": sysid, "target_component": o.target_component, "command": 512,
                  "confirmation": 0, "param1": 0.0, "param2": 0.0, "param3": 0.0, "param4": 0.0,
                  "param5": 0.0, "param6": 0.0, "param7": 0.0}  # fmt: skip
        msg = MavlinkMessage("COMMAND_LONG", o.source_system, o.source_component, sysid,
                             o.target_component, json.dumps(fields))  # fmt: skip
        try:
            self._direct.send_message(msg)
        except MavlinkDirectError as e:
            log.debug("%s: heartbeat request not sent: %s", self.kind, e)

    # ------------------------------------------------------------------ error mapping
    async def _do(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        self._require_connected()
        try:
            result = await self._call(fn, *args)
        except (ActionError, OffboardError, ParamError, TelemetryError) as e:
            result = getattr(getattr(e, "result", None), "name", str(e))
            if result in _LINK_RESULTS:
                raise LinkError(f"{what}: {result}") from None
            if result == "DOES_NOT_EXIST":
                raise CommandRejected(what, "NO_SUCH_PARAM") from None
            raise CommandRejected(
                what, result, self._state.statustexts[-1] if self._state.statustexts else ""
            ) from None
        if what in _STATE_COMMANDS:
            self._request_heartbeat_soon()
        return result

    # ------------------------------------------------------------------ setpoints
    def _stream_active(self) -> bool:
        """Our stream is on and MAVSDK still sends it (its OffboardImpl stops it by itself)."""
        return self._streaming and self._mavsdk_streaming()

    def _mavsdk_streaming(self) -> bool:
        if self._offboard is None:
            return False
        try:
            return bool(self._offboard.is_active())
        except OffboardError as e:
            log.debug("%s: offboard.is_active failed: %s", self.kind, e)
            return False

    def _heartbeat_seen(self) -> None:
        super()._heartbeat_seen()
        if self._streaming and not self._offboard_wanted and not self._closed:
            # MAVSDK's own watchdog runs on this HEARTBEAT on its thread: look just after it
            asyncio.get_running_loop().call_later(0.05, self._keep_prestream)

    def _keep_prestream(self) -> None:
        """Keep the stream running until OFFBOARD is confirmed, as PX4 needs it before and
        through every OFFBOARD request (and the pymavlink adapter's stream runs until stopped).

        MAVSDK's OffboardImpl stops its 20 Hz stream at the first HEARTBEAT that does not show
        OFFBOARD more than 3 s after ``start()`` or the first setpoint; a refused or unconfirmed
        request (PX4's receiver ACKs ACCEPTED, its commander then refuses) is exactly that, and a
        retry on the stopped stream fails with MAVSDK's NO_SETPOINT_SET (issue 29). Once OFFBOARD
        is confirmed a stop is left alone: the vehicle left OFFBOARD (_check_offboard_exit)."""
        if self._closed or not self._streaming or self._offboard_wanted:
            return
        if self._mavsdk_streaming():
            return
        self.stream_restarts += 1
        log.info("%s: MAVSDK stopped its setpoint stream before OFFBOARD: restarting it", self.kind)
        self._resend_setpoint()

    def _resend_setpoint(self) -> None:
        try:  # a non-blocking store + one send; MAVSDK's 20 Hz stream (and its grace) restart
            self._offboard.set_velocity_ned(self._velocity(self._setpoint))
        except OffboardError as e:
            log.warning("%s: restarting the stream failed: %s", self.kind, e)

    def _velocity(self, sp: VelocitySetpoint) -> VelocityNedYaw:
        yaw_deg = self._yaw_hold_deg if sp.yaw_rad is None else math.degrees(sp.yaw_rad)
        return VelocityNedYaw(sp.vn_m_s, sp.ve_m_s, sp.vd_m_s, yaw_deg)

    async def _apply_setpoint(self, sp: VelocitySetpoint) -> None:
        if self._offboard is None:
            return
        if not self._streaming:
            h = self._state.heading_deg
            self._yaw_hold_deg = h if math.isfinite(h) else 0.0
        try:
            # a non-blocking store + one send in libmavsdk; MAVSDK then re-sends at 20 Hz
            self._offboard.set_velocity_ned(self._velocity(sp))
            self._streaming = True
        except OffboardError as e:
            log.warning("%s: set_velocity_ned failed: %s", self.kind, e)

    def _stream_stop_passive(self) -> None:
        """Zero the stream and forget it, without offboard.stop() (which commands Hold): MAVSDK
        stops streaming by itself once HEARTBEAT no longer shows OFFBOARD (3 s after start)."""
        self._stop_guard()
        if self._streaming and self._offboard is not None:
            try:
                self._offboard.set_velocity_ned(self._velocity(ZERO_SETPOINT))
            except OffboardError as e:
                log.warning("%s: zeroing the stream failed: %s", self.kind, e)
        self._streaming = False

    async def _stop_stream(self) -> None:
        """MAVSDK's offboard.stop(): stop streaming and command Hold."""
        self._stop_guard()
        if self._streaming:
            self._streaming = False
            await self._do("OFFBOARD_STOP", self._offboard.stop)

    # ------------------------------------------------------------------ commands
    async def _confirm_mode(self, what: str, mode: FlightMode) -> None:
        await self._confirm(what, lambda t: t.mode is mode)

    async def arm(self) -> None:
        self._require_connected()
        t = self.telemetry()
        if t.armed:
            return
        if t.mode not in (FlightMode.HOLD, FlightMode.TAKEOFF) and not (
            t.mode is FlightMode.OFFBOARD and self._streaming
        ):
            log.info("%s: switching %s -> HOLD before arming", self.kind, t.mode.value)
            await self.hold()
        await self._wait_armable()
        await self._do("ARM", self._action.arm)
        await self._confirm("ARM", lambda t: t.armed)

    async def disarm(self) -> None:
        wanted, self._offboard_wanted = self._offboard_wanted, False  # our own mode change
        try:
            await self._do("DISARM", self._action.disarm)
        except BaseException:
            self._offboard_wanted = wanted
            raise
        await self._confirm("DISARM", lambda t: not t.armed)
        if self._streaming:
            await self._stop_stream()

    async def kill(self) -> None:
        self._stop_guard()
        await self._do("KILL", self._action.kill)
        await self._confirm("KILL", lambda t: not t.armed)
        if self._streaming:
            try:
                await self._stop_stream()
            except (LinkError, CommandRejected) as e:
                log.info("%s: offboard stop after kill: %s", self.kind, e)

    async def takeoff(self, alt_m_above_home: float) -> None:
        self._require_connected()
        alt = float(alt_m_above_home)
        if not (math.isfinite(alt) and 0.0 < alt <= 1000.0):
            raise ValueError(
                f"takeoff altitude must be in (0, 1000] m above home, got {alt_m_above_home!r}"
            )
        await self._do("SET MIS_TAKEOFF_ALT", self._action.set_takeoff_altitude, alt)
        await self._do("NAV_TAKEOFF", self._action.takeoff)
        await self._confirm(
            "NAV_TAKEOFF",
            lambda t: (
                t.mode is FlightMode.TAKEOFF
                or t.landed_state in (LandedState.TAKEOFF, LandedState.IN_AIR)
            ),
        )

    async def start_offboard(self) -> None:
        self._require_connected()
        if self._state.mode is FlightMode.OFFBOARD and self._streaming:
            self._offboard_wanted = True
            return
        self._starting = True
        try:
            if not self._streaming:
                self._setpoint = ZERO_SETPOINT
                self._stream_started_s = self._clock()
                await self._apply_setpoint(ZERO_SETPOINT)
            elif not self._mavsdk_streaming():  # MAVSDK stopped it (a refused request before)
                self.stream_restarts += 1
                self._stream_started_s = self._clock()
                self._resend_setpoint()
            wait = self.options.offboard_prestream_s - (self._clock() - self._stream_started_s)
            if wait > 0:
                await asyncio.sleep(wait)
            async with self._mode_lock:
                await self._do("DO_SET_MODE OFFBOARD", self._offboard.start)
                await self._confirm_mode("DO_SET_MODE OFFBOARD", FlightMode.OFFBOARD)
            self._offboard_wanted = True
        finally:
            self._starting = False
        self._arm_stale_timer()

    def _setpoint_stale(self) -> None:
        if self._starting:
            self._arm_stale_timer()
            return
        super()._setpoint_stale()

    async def set_velocity_ned(self, vn_m_s, ve_m_s, vd_m_s, yaw_rad=None):
        if not self._stream_active():
            self._stream_started_s = self._clock()
        return await super().set_velocity_ned(vn_m_s, ve_m_s, vd_m_s, yaw_rad)

    async def hold(self) -> None:
        self._require_connected()
        self._offboard_wanted = False
        async with self._mode_lock:
            if self._streaming:
                await self._apply_setpoint(ZERO_SETPOINT)
                self._setpoint = ZERO_SETPOINT
                try:
                    await self._stop_stream()  # = stream stop + DO_SET_MODE Hold
                except CommandRejected:
                    await self._do("DO_SET_MODE HOLD", self._action.hold)
            else:
                await self._do("DO_SET_MODE HOLD", self._action.hold)
            await self._confirm_mode("DO_SET_MODE HOLD", FlightMode.HOLD)

    async def land(self) -> None:
        self._require_connected()
        self._offboard_wanted = False
        async with self._mode_lock:
            if self._streaming:
                await self._apply_setpoint(ZERO_SETPOINT)
                await self._stop_stream()
            await self._do("NAV_LAND", self._action.land)
            await self._confirm("NAV_LAND", lambda t: t.mode is FlightMode.LAND or not t.armed)

    async def return_to_launch(self) -> None:
        self._require_connected()
        self._offboard_wanted = False
        async with self._mode_lock:
            if self._streaming:
                await self._apply_setpoint(ZERO_SETPOINT)
                await self._stop_stream()
            await self._do("DO_SET_MODE RTL", self._action.return_to_launch)
            await self._confirm_mode("DO_SET_MODE RTL", FlightMode.RTL)

    async def autopilot_version(self, timeout_s: float = 2.0) -> str | None:
        """Not wired to MAVSDK's info plugin: preflight reports the version as unknown (WARN)."""
        return None

    # ------------------------------------------------------------------ parameters
    async def get_param(self, name: str) -> int | float:
        self._require_connected()
        if not isinstance(name, str) or not 1 <= len(name) <= 16:
            raise ValueError(f"parameter name must be 1..16 characters, got {name!r}")
        try:
            return float(await self._call(self._param.get_param_float, name))
        except ParamError as e:
            if e.result.name not in ("WRONG_TYPE", "TYPE_MISMATCH"):
                return await self._map_param_error(name, e)
        try:
            return int(await self._call(self._param.get_param_int, name))
        except ParamError as e:
            return await self._map_param_error(name, e)

    async def _map_param_error(self, name: str, e: ParamError):
        r = e.result.name
        if r in ("TIMEOUT", "NO_SYSTEM", "CONNECTION_ERROR") and not self.link_alive:
            raise LinkError(f"param {name}: {r}") from None
        if r in ("DOES_NOT_EXIST", "TIMEOUT"):
            raise CommandRejected(f"PARAM {name}", "NO_SUCH_PARAM", r) from None
        raise CommandRejected(f"PARAM {name}", r) from None

    async def set_param(self, name: str, value: float) -> int | float:
        self._require_connected()
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not math.isfinite(value)
        ):
            raise ValueError(f"parameter {name}: value must be a finite number, got {value!r}")
        current = await self.get_param(name)
        try:
            if isinstance(current, int):
                if not float(value).is_integer():
                    raise ValueError(
                        f"integer parameter {name} needs an integer value, got {value!r}"
                    )
                await self._call(self._param.set_param_int, name, int(value))
            else:
                await self._call(self._param.set_param_float, name, float(value))
        except ParamError as e:
            await self._map_param_error(name, e)
        return await self.get_param(name)
