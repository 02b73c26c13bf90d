"""State, waiting and safety logic shared by both adapters (no MAVLink library here).

An adapter subclasses :class:`LinkCore`, updates the ``_state`` fields from its receive path
and calls :meth:`_notify` / :meth:`_notify_position` / :meth:`_heartbeat_seen`; it implements
the commands. The core owns: the latest-telemetry snapshot, waiters, the heartbeat-loss timer
and the setpoint-staleness guard (agent silent -> zero velocity + Hold).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

from flockctl.errors import CommandRejected, FlockctlError, LinkError

from .port import (
    ZERO_SETPOINT,
    FlightMode,
    HomePosition,
    LandedState,
    LinkOptions,
    SetpointVerdict,
    Telemetry,
    VelocitySetpoint,
    clamp_velocity_ned,
)

log = logging.getLogger(__name__)

NAN = float("nan")


@dataclass
class _State:
    """Mutable telemetry state (only the loop thread writes it)."""

    received_s: float = NAN
    heartbeat_s: float = NAN
    system_id: int | None = None
    armed: bool = False
    mode: FlightMode = FlightMode.UNKNOWN
    landed_state: LandedState = LandedState.UNDEFINED
    system_status: int | None = None
    position_seq: int = 0
    position_s: float = NAN
    lat_deg: float = NAN
    lon_deg: float = NAN
    alt_amsl_m: float = NAN
    rel_alt_m: float = NAN
    vel_ned_m_s: tuple[float, float, float] = (NAN, NAN, NAN)
    heading_deg: float = NAN
    gps_fix_type: int = 0
    gps_satellites: int = 0
    home: HomePosition | None = None
    battery_remaining_frac: float = NAN
    armable: bool | None = None
    autopilot_type: int | None = None
    gps_h_acc_m: float = NAN
    ekf_flags: int | None = None
    ekf_pos_horiz_accuracy_m: float = NAN
    sensors_health: int | None = None
    vehicle_unix_time_s: float = NAN
    vehicle_time_offset_s: float = NAN
    statustexts: list[str] = field(default_factory=list)


class _Pulse:
    """A level-free notification: ``wait()`` returns on the next ``fire()``."""

    def __init__(self) -> None:
        self._event = asyncio.Event()

    def fire(self) -> None:
        self._event.set()
        self._event = asyncio.Event()

    async def wait(self) -> None:
        await self._event.wait()


class LinkCore:
    """Shared machinery; see module docstring. Not a public class."""

    kind = "core"

    def __init__(self, options: LinkOptions) -> None:
        self.options = options
        self._clock = options.clock
        self._state = _State()
        self._changed = _Pulse()
        self._position = _Pulse()
        self._link_timer: asyncio.TimerHandle | None = None
        self._alive = False
        self._connected = False
        self._closed = False
        self._cmd_lock = asyncio.Lock()
        self._tasks: asyncio.TaskGroup | None = None
        self._exit_stack: contextlib.AsyncExitStack | None = None
        self._owned: set[asyncio.Task] = set()
        # setpoint guard
        self._setpoint: VelocitySetpoint = ZERO_SETPOINT
        self._setpoint_set_s = NAN
        self._stale_timer: asyncio.TimerHandle | None = None
        self._offboard_wanted = False
        self.stale_events = 0  # how often the staleness guard fired (for tests/monitoring)
        self.offboard_exits = 0  # how often the vehicle left OFFBOARD without our asking
        self.rejected_setpoints = 0

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self):
        self._exit_stack = contextlib.AsyncExitStack()
        await self._exit_stack.__aenter__()
        self._tasks = await self._exit_stack.enter_async_context(asyncio.TaskGroup())
        try:
            await self._open()
        except BaseException:
            await self.close()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        """Stop streaming, cancel background tasks, close the transport. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for h in (self._link_timer, self._stale_timer):
            if h is not None:
                h.cancel()
        try:
            await self._close_transport()
        finally:
            stack, self._exit_stack = self._exit_stack, None
            if self._tasks is not None:
                for t in list(self._owned):
                    t.cancel()
            if stack is not None:
                await stack.aclose()

    def _spawn(self, coro, name: str) -> asyncio.Task:
        if self._tasks is None or self._closed:
            coro.close()
            raise LinkError("link is not open (use 'async with link:')")
        t = self._tasks.create_task(coro, name=f"{self.kind}:{name}")
        self._owned.add(t)
        t.add_done_callback(self._owned.discard)
        return t

    # subclass hooks
    async def _open(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    async def _close_transport(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    # ------------------------------------------------------------------ telemetry
    def telemetry(self) -> Telemetry:
        s = self._state
        now = self._clock()
        hb_age = now - s.heartbeat_s if math.isfinite(s.heartbeat_s) else math.inf
        return Telemetry(
            snapshot_monotonic_s=now,
            received_monotonic_s=s.received_s,
            heartbeat_age_s=hb_age,
            link_alive=self.link_alive,
            system_id=s.system_id,
            armed=s.armed,
            mode=s.mode,
            landed_state=s.landed_state,
            system_status=s.system_status,
            position_seq=s.position_seq,
            position_monotonic_s=s.position_s,
            lat_deg=s.lat_deg,
            lon_deg=s.lon_deg,
            alt_amsl_m=s.alt_amsl_m,
            rel_alt_m=s.rel_alt_m,
            vel_ned_m_s=s.vel_ned_m_s,
            heading_deg=s.heading_deg,
            gps_fix_type=s.gps_fix_type,
            gps_satellites=s.gps_satellites,
            home=s.home,
            battery_remaining_frac=s.battery_remaining_frac,
            armable=s.armable,
            autopilot_type=s.autopilot_type,
            gps_h_acc_m=s.gps_h_acc_m,
            ekf_flags=s.ekf_flags,
            ekf_pos_horiz_accuracy_m=s.ekf_pos_horiz_accuracy_m,
            sensors_health=s.sensors_health,
            vehicle_unix_time_s=s.vehicle_unix_time_s,
            vehicle_time_offset_s=s.vehicle_time_offset_s,
        )

    @property
    def heartbeat_age_s(self) -> float:
        hb = self._state.heartbeat_s
        return self._clock() - hb if math.isfinite(hb) else math.inf

    @property
    def link_alive(self) -> bool:
        return self._alive and self.heartbeat_age_s < self.options.heartbeat_timeout_s

    @property
    def setpoint_streaming(self) -> bool:
        return self._stream_active()

    def _stream_active(self) -> bool:  # pragma: no cover - abstract
        raise NotImplementedError

    def _notify(self) -> None:
        self._changed.fire()

    def _notify_position(self) -> None:
        self._state.position_seq += 1
        self._state.position_s = self._clock()
        self._position.fire()
        self._changed.fire()

    def _heartbeat_seen(self) -> None:
        """Call on every HEARTBEAT from the target autopilot."""
        now = self._clock()
        self._state.heartbeat_s = now
        if not self._alive:
            self._alive = True
            log.info("%s: autopilot link up (sysid %s)", self.kind, self._state.system_id)
            if self._connected:
                self._link_restored()
        if self._link_timer is not None:
            self._link_timer.cancel()
        loop = asyncio.get_running_loop()
        self._link_timer = loop.call_later(self.options.heartbeat_timeout_s, self._link_lost)
        self._check_offboard_exit()
        self._changed.fire()

    def _check_offboard_exit(self) -> None:
        """The vehicle's HEARTBEAT left OFFBOARD although we did not ask (PX4 failsafe: offboard
        loss, geofence, battery; an RC pilot; another GCS). Never fight it: stop the setpoint
        stream (so no stale velocity is left for a later OFFBOARD) and command nothing."""
        mode = self._state.mode
        if not self._offboard_wanted or mode in (FlightMode.OFFBOARD, FlightMode.UNKNOWN):
            return
        self._offboard_wanted = False
        self.offboard_exits += 1
        texts = self._state.statustexts
        log.warning(
            "%s: vehicle %s left OFFBOARD on its own (now %s%s): setpoint stream stopped, "
            "no mode commanded",
            self.kind,
            self._state.system_id,
            mode.value,
            f'; last message "{texts[-1]}"' if texts else "",
        )
        self._setpoint = ZERO_SETPOINT
        if self._stale_timer is not None:
            self._stale_timer.cancel()
            self._stale_timer = None
        self._stream_stop_passive()

    def _stream_stop_passive(self) -> None:  # pragma: no cover - abstract
        """Stop (or zero) the setpoint stream without commanding a mode change."""
        raise NotImplementedError

    def _link_restored(self) -> None:
        """Hook: the HEARTBEAT came back after a loss (the vehicle may have rebooted)."""

    def _link_lost(self) -> None:
        self._link_timer = None
        if self._alive:
            self._alive = False
            log.warning(
                "%s: autopilot link lost (no HEARTBEAT for %.1f s)",
                self.kind,
                self.options.heartbeat_timeout_s,
            )
            self._changed.fire()

    async def wait_for(self, predicate: Callable[[Telemetry], bool], timeout_s: float) -> Telemetry:
        async with asyncio.timeout(timeout_s):
            while True:
                t = self.telemetry()
                if predicate(t):
                    return t
                await self._changed.wait()

    async def wait_position(self, timeout_s: float) -> Telemetry:
        async with asyncio.timeout(timeout_s):
            await self._position.wait()
        return self.telemetry()

    async def _confirm(
        self, what: str, predicate: Callable[[Telemetry], bool], timeout_s: float | None = None
    ) -> Telemetry:
        """Wait for the vehicle's state to show a command's effect, else raise."""
        try:
            return await self.wait_for(predicate, timeout_s or self.options.mode_confirm_timeout_s)
        except TimeoutError:
            if not self.link_alive:
                raise LinkError(f"{what}: link lost while waiting for confirmation") from None
            t = self.telemetry()
            raise CommandRejected(
                what,
                "NOT_CONFIRMED",
                f"vehicle still {t.mode.value}, armed={t.armed}, landed={t.landed_state.name}",
            ) from None

    async def _wait_armable(self) -> None:
        """Before ARM: give PX4's pre-arm checks (EKF settling after boot, home, GPS) up to
        ``arm_ready_timeout_s`` to pass, instead of collecting an avoidable refusal. Then arm
        anyway: PX4 decides, and its refusal carries the reason."""
        timeout = self.options.arm_ready_timeout_s
        if self.telemetry().armable is not False or timeout <= 0:
            return
        texts = self._state.statustexts
        log.info(
            "%s: PX4 pre-arm checks failing%s: waiting up to %g s",
            self.kind,
            f' (last message "{texts[-1]}")' if texts else "",
            timeout,
        )
        try:
            await self.wait_for(lambda t: t.armable is not False, timeout)
        except TimeoutError:
            log.warning(
                "%s: PX4 pre-arm checks still failing after %g s: sending ARM anyway",
                self.kind,
                timeout,
            )

    def _require_connected(self) -> None:
        if self._closed:
            raise LinkError("link is closed")
        if not self._connected:
            raise LinkError("not connected (call connect() first)")

    # ------------------------------------------------------------------ setpoints + guard
    async def set_velocity_ned(
        self, vn_m_s: float, ve_m_s: float, vd_m_s: float, yaw_rad: float | None = None
    ) -> SetpointVerdict:
        """Set the streamed velocity setpoint (NED, m/s). Never raises; never streams NaN.

        Starts the background stream if it is not running. Non-finite input switches the stream
        to zero velocity and returns REJECTED; oversized input is scaled down (CLAMPED).
        """
        o = self.options
        sp, verdict = clamp_velocity_ned(
            vn_m_s,
            ve_m_s,
            vd_m_s,
            yaw_rad,
            max_h_m_s=o.max_horizontal_speed_m_s,
            max_v_m_s=o.max_vertical_speed_m_s,
        )
        if verdict is SetpointVerdict.REJECTED:
            self.rejected_setpoints += 1
            log.warning(
                "%s: rejected non-finite setpoint (%r, %r, %r, yaw %r): streaming zero velocity",
                self.kind,
                vn_m_s,
                ve_m_s,
                vd_m_s,
                yaw_rad,
            )
        elif verdict is SetpointVerdict.CLAMPED and self.rejected_setpoints == 0:
            log.debug("%s: setpoint clamped to %s", self.kind, sp)
        if self._closed or not self._connected:
            return SetpointVerdict.REJECTED
        self._setpoint = sp
        self._setpoint_set_s = self._clock()
        self._arm_stale_timer()
        await self._apply_setpoint(sp)
        return verdict

    def _arm_stale_timer(self) -> None:
        if self._stale_timer is not None:
            self._stale_timer.cancel()
        loop = asyncio.get_running_loop()
        self._stale_timer = loop.call_later(self.options.setpoint_timeout_s, self._setpoint_stale)

    def _setpoint_stale(self) -> None:
        self._stale_timer = None
        if self._closed or not self._stream_active():
            return
        if self._setpoint == ZERO_SETPOINT and not self._offboard_wanted:
            return
        self.stale_events += 1
        log.warning(
            "%s: no setpoint from the agent for %.2f s: zero velocity%s",
            self.kind,
            self.options.setpoint_timeout_s,
            " + Hold" if self._offboard_wanted else "",
        )
        self._setpoint = ZERO_SETPOINT
        self._spawn(self._stale_response(), "stale-guard")

    async def _stale_response(self) -> None:
        try:
            await self._apply_setpoint(ZERO_SETPOINT)
            # Hold only if our setpoints are what the vehicle flies: a vehicle that left
            # OFFBOARD (failsafe, pilot, other GCS) is never switched to Hold by the link
            if self._state.mode is FlightMode.OFFBOARD:
                await self.hold()
        except FlockctlError as e:
            log.error("%s: staleness guard could not command Hold: %s", self.kind, e)

    async def _apply_setpoint(self, sp: VelocitySetpoint) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _stop_guard(self) -> None:
        self._offboard_wanted = False
        if self._stale_timer is not None:
            self._stale_timer.cancel()
            self._stale_timer = None

    # ------------------------------------------------------------------ helpers
    def _log_statustext(self, severity: int, text: str) -> None:
        st = self._state.statustexts
        st.append(text)
        if len(st) > 50:
            del st[:-50]
        level = logging.WARNING if severity <= 4 else logging.INFO
        log.log(level, "%s: vehicle %s says: %s", self.kind, self._state.system_id, text)
