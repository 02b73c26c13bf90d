"""SimBridge: N PX4-like vehicles in one asyncio process (the public Python API).

    async with SimBridge(BridgeConfig(vehicles=4, base_port=24540, gcs_port=0)) as bridge:
        truth = bridge.truth()          # true state of every vehicle (ENU about home)
        bridge.set_fault(2, api_loss=0.3)

One loop task, driven by an injectable clock (real time by default, ``time_scale`` faster
or slower), wakes ``tick_rate_hz`` times per simulated second: it steps the vectorised
dynamics at ``physics_rate_hz``, runs every vehicle's commander at ``commander_rate_hz``,
emits due telemetry on every link and the ground-truth stream. Incoming datagrams are
handled as they arrive (replies are flushed at once).
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
from dataclasses import fields as dc_fields
from dataclasses import replace
from typing import Any, Protocol

import numpy as np

from .codec import LinkCodec, mavlink2
from .config import BridgeConfig, ConfigError, spawn_positions_enu
from .endpoint import (
    BATCH_MSGIDS,
    NORMAL_RATES_HZ,
    ONBOARD_RATES_HZ,
    STREAM_IDS,
    Link,
    LinkProtocol,
    batch_payloads,
    build_message,
    make_snapshot,
)
from .faults import (
    FaultScript,
    FaultyChannel,
    VehicleFaults,
    load_fault_script,
    validate_fault_fields,
)
from .geo import geodetic_to_ned, ned_to_geodetic
from .groundtruth import Truth, TruthServer
from .spstats import SetpointStats
from .px4 import MAV_RESULT, Commander, Mode, ParamStore, VehicleGeo, statustext_chunks
from .vehicle import (
    Dynamics,
    DynamicsParams,
    EstimatorParams,
    estimator_step,
    gps_noise_step,
    initial_state,
    velocity_bias_step,
)

log = logging.getLogger(__name__)

__all__ = ["AutojumpClock", "Clock", "ScaledClock", "SimBridge"]

M = mavlink2
_LINK_LEVEL_CMDS = {510, 511, 512, 519, 520, 410}
_INT32_MAX = 2**31 - 1


class Clock(Protocol):
    """Simulated time source. ``now()`` in simulated seconds; ``sleep_until`` waits for it."""

    def now(self) -> float: ...
    async def sleep_until(self, t_s: float) -> None: ...


class ScaledClock:
    """Wall clock (asyncio loop time) scaled by ``time_scale``; starts at 0 when created.

    Elastic: when the host stalls the process (overload), :meth:`skip` takes the lost wall
    time out of simulated time instead of letting it jump, so a starved bridge slows down
    rather than firing spurious timeouts (offboard loss, auto-disarm).
    """

    def __init__(self, time_scale: float = 1.0) -> None:
        self.scale = float(time_scale)
        self._loop = asyncio.get_running_loop()
        self._t0 = self._loop.time()
        self.skipped_s = 0.0

    def now(self) -> float:
        return (self._loop.time() - self._t0) * self.scale

    def skip(self, sim_s: float) -> None:
        """Remove ``sim_s`` simulated seconds (the stall) from the timeline."""
        self._t0 += sim_s / self.scale
        self.skipped_s += sim_s

    async def sleep_until(self, t_s: float) -> None:
        dt = (t_s - self.now()) / self.scale
        await asyncio.sleep(max(dt, 0.0))


class AutojumpClock:
    """Virtual clock that jumps straight to the next wake-up (trio's autojump idea).

    The bridge then runs as fast as the CPU allows, doing every tick's full work: use it for
    benchmarks (CPU per simulated second) and for tests without a wall-clock peer.
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self.t = float(start_s)

    def now(self) -> float:
        return self.t

    async def sleep_until(self, t_s: float) -> None:
        self.t = max(self.t, t_s)
        await asyncio.sleep(0)


class _VehicleOutbox:
    """Outbox of one vehicle: ``reply`` goes to the requesting link (if any), else everywhere."""

    def __init__(
        self, bridge: SimBridge, i: int, link: Link | None = None, src: tuple[int, int] = (0, 0)
    ) -> None:
        self.bridge, self.i, self.link, self.src = bridge, i, link, src

    def reply(self, msg: Any) -> None:
        if msg.get_type() == "COMMAND_ACK":
            msg.target_system, msg.target_component = self.src
        if self.link is None:
            self.broadcast(msg)
        elif not self.bridge.silent(self.i):
            self.link.send_msg(msg)

    def broadcast(self, msg: Any) -> None:
        if self.bridge.silent(self.i):
            return
        msgs = statustext_chunks(msg) if msg.get_msgId() == 253 else [msg]
        for link in self.bridge.vehicle_links[self.i]:
            for m in msgs:
                link.send_msg(m)


class SimBridge:
    """N simulated PX4 multicopters over MAVLink/UDP. Use as an async context manager."""

    def __init__(
        self, config: BridgeConfig | None = None, clock: Clock | None = None, **overrides: Any
    ) -> None:
        cfg = config or BridgeConfig()
        if overrides:
            cfg = replace(cfg, **overrides)
        self.cfg = cfg
        self._clock = clock
        n = cfg.vehicles
        self.n = n
        self.rng = np.random.default_rng(cfg.seed)
        spawn_enu = spawn_positions_enu(cfg)
        self.spawn_ned_m = np.stack([spawn_enu[:, 1], spawn_enu[:, 0], np.zeros(n)], axis=1)
        self.home_z_m = 0.0
        dyn_params = self._dynamics_params(cfg)
        self.dyn = Dynamics(initial_state(self.spawn_ned_m), dyn_params)
        self.gps_noise_m = np.zeros((n, 3))
        self.gps_sigma_m = np.full(n, cfg.gps_noise_m)
        self._gps_rng = np.random.default_rng([cfg.seed, 1])
        self._gps_noise_on = cfg.gps_noise_m > 0
        self.est_params = self._estimator_params(cfg)
        self._est_on = self.est_params.vel_sigma_m_s > 0 or self.est_params.alt_sigma_m > 0 \
            or self.est_params.alt_bias_m != 0 or self.est_params.vel_bias_sigma_m_s > 0
        self.est_pos_err_m = np.zeros((n, 3))  # estimate - truth, NED
        self.est_vel_err_m_s = np.zeros((n, 3))  # the whole velocity error: fast + slow bias
        self._est_vel_fast_m_s = np.zeros((n, 3))  # its fast part (consistent with the position)
        self.est_vel_bias_m_s = np.zeros((n, 3))  # its slow bias
        self._est_rng = np.random.default_rng([cfg.seed, 2])
        self._bias_rng = np.random.default_rng([cfg.seed, 3])  # own stream: the others unchanged
        if self._est_on:  # start the slow errors in their stationary distribution
            e = self.est_params
            self.est_pos_err_m[:, 2] = e.alt_bias_m + e.alt_sigma_m * self._est_rng.standard_normal(n)
            self.est_vel_bias_m_s[:, :2] = e.vel_bias_sigma_m_s * self._bias_rng.standard_normal((n, 2))
            self.est_vel_err_m_s = self.est_vel_bias_m_s.copy()
        self.faults = [VehicleFaults() for _ in range(n)]
        lat0, lon0, alt0 = cfg.home
        self.spawn_lat, self.spawn_lon = ned_to_geodetic(
            self.spawn_ned_m[:, 0], self.spawn_ned_m[:, 1], lat0, lon0
        )
        self.commanders: list[Commander] = []
        k0 = cfg.first_id  # this bridge's vehicle i is the swarm's vehicle k0 + i
        for i in range(n):
            params = ParamStore(cfg.params, sysid=k0 + i + 1)
            c = Commander(i, k0 + i + 1, self.dyn, VehicleGeo(self.spawn_ned_m[i].copy(), alt0), params)
            c.world_lat0, c.world_lon0 = lat0, lon0
            c.px4_timing = cfg.px4_timing
            self.commanders.append(c)
        self.script: FaultScript | None = (
            load_fault_script(cfg.faults_file, n) if cfg.faults_file else None
        )
        self.links: list[Link] = []
        self.vehicle_links: list[list[Link]] = [[] for _ in range(n)]
        self.api_links: list[Link] = []
        self.gcs_links: list[Link | None] = []
        self.sp_channels: list[FaultyChannel] = []
        self.sp_stats = [SetpointStats() for _ in range(n)]  # spstats.py: what each received
        self.sp_bound: tuple[float, float] | None = None  # set by the "setpoints" request
        self.dirty_links: set[Link] = set()
        # telemetry schedule: per stream id, arrays over all links (interval s, -1 = off; next due)
        self._iv: dict[int, np.ndarray] = {}
        self._due: dict[int, np.ndarray] = {}
        # per stream id, a lower bound of its next due time over the links that send it (the
        # earliest due, or earlier): a tick before it has nothing of that stream to send
        self._next_due: dict[int, float] = {}
        self._link_vehicle = np.zeros(0, dtype=np.int64)
        self._silent = np.zeros(n, dtype=bool)
        self._gps_ok = np.ones(n, dtype=bool)
        self._delayed: set[FaultyChannel] = set()
        self.sim_t_s = 0.0
        self._tg: asyncio.TaskGroup | None = None
        self._task: asyncio.Task | None = None
        self._next_cmdr_s = 0.0
        self.truth_server: TruthServer | None = None
        self.ticks = 0
        self.overruns = 0
        self._started = False

    @staticmethod
    def _estimator_params(cfg: BridgeConfig) -> EstimatorParams:
        names = {f.name for f in dc_fields(EstimatorParams)}
        for key in cfg.estimator:
            if key not in names:
                raise ConfigError(f"estimator.{key}: unknown (known: {sorted(names)})")
        p = EstimatorParams(**{k: float(v) for k, v in cfg.estimator.items()})
        # The estimate is only as good as the GNSS it fuses: the error scales with gps_noise_m
        # (0 = a perfect position source, estimate = truth; the calibration is at 0.05 m).
        scale = cfg.gps_noise_m / 0.05
        p = replace(p, vel_sigma_m_s=p.vel_sigma_m_s * scale, alt_sigma_m=p.alt_sigma_m * scale,
                    alt_bias_m=p.alt_bias_m * scale,
                    vel_bias_sigma_m_s=p.vel_bias_sigma_m_s * scale)
        if not cfg.estimator_error:
            p = replace(p, vel_sigma_m_s=0.0, vel_bias_sigma_m_s=0.0)
        if not cfg.vertical_dynamics:
            p = replace(p, alt_sigma_m=0.0, alt_bias_m=0.0)
        return p

    @staticmethod
    def _dynamics_params(cfg: BridgeConfig) -> DynamicsParams:
        names = {f.name for f in dc_fields(DynamicsParams)}
        for key in list(cfg.dynamics) + [k for d in cfg.vehicle_dynamics.values() for k in d]:
            if key not in names:
                raise ConfigError(f"dynamics.{key}: unknown (known: {sorted(names)})")
        base = DynamicsParams(**cfg.dynamics)
        if not cfg.vehicle_dynamics:
            return base
        cols = {}
        for name in names:
            arr = np.array(np.broadcast_to(np.asarray(getattr(base, name)), (cfg.vehicles,)))
            for i, over in cfg.vehicle_dynamics.items():
                if not 0 <= int(i) < cfg.vehicles:
                    raise ConfigError(f"vehicle_dynamics: vehicle {i} out of range")
                if name in over:
                    arr[int(i)] = over[name]
            cols[name] = arr
        return DynamicsParams(**cols)

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> SimBridge:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def start(self) -> None:
        if self._started:
            raise RuntimeError("SimBridge already started")
        self._started = True
        loop = asyncio.get_running_loop()
        if self._clock is None:
            self._clock = ScaledClock(self.cfg.time_scale)
        cfg = self.cfg
        try:
            for i in range(self.n):
                codec_args = self._codec_args(i)
                g = cfg.first_id + i  # the vehicle's id in the swarm: its sysid and ports
                remote = (cfg.remote_addr, cfg.base_port + g)
                api = Link(
                    self,
                    i,
                    "api",
                    remote,
                    self._rates(ONBOARD_RATES_HZ),
                    self._link_rng(i, 0),
                    LinkCodec(g + 1, 1, *codec_args, link_id=0),
                )
                await self._open(loop, api, cfg.api_bind_base + g if cfg.api_bind_base else 0)
                self.api_links.append(api)
                self.vehicle_links[i].append(api)
                gcs: Link | None = None
                if cfg.gcs_link and cfg.gcs_port:
                    gcs = Link(
                        self,
                        i,
                        "gcs",
                        (cfg.remote_addr, cfg.gcs_port),
                        self._rates(NORMAL_RATES_HZ),
                        self._link_rng(i, 1),
                        LinkCodec(g + 1, 1, *codec_args, link_id=1),
                    )
                    await self._open(loop, gcs, cfg.gcs_bind_base + g if cfg.gcs_bind_base else 0)
                    self.vehicle_links[i].append(gcs)
                self.gcs_links.append(gcs)
                self.sp_channels.append(
                    FaultyChannel(self._setpoint_item, self._link_rng(i, 2), self.clock_now)
                )
            now = self.clock_now()
            self.sim_t_s = now
            phase_rng = np.random.default_rng([cfg.seed, 3])
            self._link_vehicle = np.array([lk.vehicle for lk in self.links], dtype=np.int64)
            for msgid in STREAM_IDS.values():
                iv = np.array([lk.interval_s[msgid] for lk in self.links])
                self._iv[msgid] = iv
                # stagger the phase per vehicle (ATTITUDE at 100 Hz etc. stay evenly spaced)
                self._due[msgid] = now + phase_rng.uniform(0.0, 1.0, len(self.links)) * np.clip(
                    iv, 0.0, 1.0
                )
                self._next_due[msgid] = _earliest_due(iv, self._due[msgid])
            self.truth_server = TruthServer(self)
            await self.truth_server.start(loop)
            self._tg = asyncio.TaskGroup()
            await self._tg.__aenter__()
            self._task = self._tg.create_task(self._run(), name="sim_bridge.loop")
        except BaseException:
            self._close_transports()
            raise
        log.info(
            "sim_bridge: %d vehicles, API ports %d.., GCS %s",
            self.n,
            cfg.base_port,
            cfg.gcs_port if cfg.gcs_link and cfg.gcs_port else "off",
        )

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        if self._tg is not None:
            tg, self._tg = self._tg, None
            try:
                await tg.__aexit__(None, None, None)
            except BaseExceptionGroup as eg:  # pragma: no cover - loop crash surfaces here
                log.error("sim_bridge loop failed: %r", eg)
                raise
        self._close_transports()

    def _close_transports(self) -> None:
        for link in self.links:
            if link.transport is not None:
                link.transport.close()
        if self.truth_server is not None:
            self.truth_server.close()

    async def run_forever(self) -> None:
        """Run until cancelled (CLI)."""
        assert self._task is not None
        await asyncio.shield(self._task)

    def _codec_args(self, i: int) -> tuple[Any, Any]:
        if self.cfg.signing_key is None:
            return (None, None)
        required = self.cfg.signing_required
        return (self.cfg.signing_key, (lambda _msgid: not required))

    def _rates(self, table: dict[str, float]) -> dict[str, float]:
        out = {}
        for name, hz in table.items():
            out[name] = hz if name == "HEARTBEAT" else hz * self.cfg.rate_scale
        for name, hz in self.cfg.stream_rates_hz.items():
            if name not in STREAM_IDS:
                raise ConfigError(
                    f"stream_rates_hz.{name}: not a stream (known: {sorted(STREAM_IDS)})"
                )
            out[name] = float(hz)
        return out

    def _link_rng(self, i: int, k: int) -> np.random.Generator:
        return np.random.default_rng([self.cfg.seed, 100 + i, k])

    async def _open(self, loop: asyncio.AbstractEventLoop, link: Link, port: int) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind((self.cfg.bind_addr, port))
        except OSError as exc:
            sock.close()
            raise ConfigError(
                f"cannot bind {self.cfg.bind_addr}:{port} for vehicle {link.vehicle + 1} "
                f"{link.kind} link: {exc}"
            ) from exc
        transport, _ = await loop.create_datagram_endpoint(lambda: LinkProtocol(link), sock=sock)
        link.transport = transport
        link.local_port = sock.getsockname()[1]
        self.links.append(link)
        link.index = len(self.links) - 1

    # ------------------------------------------------------------------ time
    def clock_now(self) -> float:
        return self._clock.now() if self._clock is not None else self.sim_t_s

    async def _run(self) -> None:
        cfg = self.cfg
        dt = cfg.physics_dt_s
        tick = 1.0 / cfg.tick_rate_hz
        next_tick = self.sim_t_s
        elastic = cfg.max_lag_s is not None
        max_lag = max(cfg.max_lag_s, 2 * tick) if elastic else 0.5
        while True:
            next_tick += tick
            await self._clock.sleep_until(next_tick)
            now = self._clock.now()
            lag = now - next_tick
            if lag > max_lag:  # the host stalled us
                self.overruns += 1
                skip = getattr(self._clock, "skip", None)
                if elastic and skip is not None:  # stretch simulated time (elastic clock)
                    skip(lag)
                    now = self._clock.now()
                else:  # stay on the wall clock: re-sync the ticks, physics catches up (capped)
                    next_tick = now
            try:
                self._tick(now, dt)
            except Exception:  # never let one bad tick kill all vehicles
                log.exception("sim_bridge tick failed")

    def _tick(self, now: float, dt: float) -> None:
        self.ticks += 1
        steps = 0
        while self.sim_t_s + dt <= now + 1e-9 and steps < 100:
            self.dyn.step(dt)
            self.sim_t_s += dt
            steps += 1
        if steps == 100:  # cannot keep up: let simulated time jump rather than spiral
            self.overruns += 1
            self.sim_t_s = now
        if steps and self._gps_noise_on:
            self.gps_noise_m = gps_noise_step(
                self.gps_noise_m,
                self.gps_sigma_m,
                self.cfg.gps_noise_corr_s,
                steps * dt,
                self._gps_rng,
            )
        if steps and self._est_on:
            self.est_pos_err_m, self._est_vel_fast_m_s = estimator_step(
                self.est_pos_err_m, self._est_vel_fast_m_s, self.est_params, steps * dt,
                self._est_rng)
            if self.est_params.vel_bias_sigma_m_s > 0:
                self.est_vel_bias_m_s = velocity_bias_step(
                    self.est_vel_bias_m_s, self.est_params, steps * dt, self._bias_rng)
                self.est_vel_err_m_s = self._est_vel_fast_m_s + self.est_vel_bias_m_s
            else:
                self.est_vel_err_m_s = self._est_vel_fast_m_s
            sense = self.est_pos_err_m.copy()
            # on the ground the vehicle rests on it: an altitude error must not lift it (PX4's
            # land detector and its height reset at arming); in the air the loops hold the estimate
            sense[self.dyn.state.on_ground, 2] = 0.0
            self.dyn.sense_pos_m, self.dyn.sense_vel_m_s = sense, self.est_vel_err_m_s
        if self.script is not None:
            for ev in self.script.due(now):
                for i in range(self.n) if ev.vehicles is None else ev.vehicles:
                    self.set_fault(i, **ev.changes)
        if self._delayed:
            for ch in list(self._delayed):
                ch.pump(now)
                if ch.delay_s <= 0 and not ch._queue:
                    self._delayed.discard(ch)
        if now >= self._next_cmdr_s:
            self._next_cmdr_s = max(self._next_cmdr_s + 1.0 / self.cfg.commander_rate_hz, now - 0.1)
            for i, c in enumerate(self.commanders):
                try:
                    c.update(now, _VehicleOutbox(self, i))
                except Exception:
                    log.exception("vehicle %d commander update failed", i + 1)
        self._emit_telemetry(now)
        if self.truth_server is not None:
            self.truth_server.maybe_send(now)
        self.flush()

    def flush(self) -> None:
        if self.dirty_links:
            links = list(self.dirty_links)
            self.dirty_links.clear()
            for link in links:
                link.flush()

    # ------------------------------------------------------------------ telemetry
    def on_interval_change(self, link: Link, msgid: int) -> None:
        """SET_MESSAGE_INTERVAL took effect on ``link``: reschedule that stream (send soon)."""
        if msgid in self._iv:
            self._iv[msgid][link.index] = link.interval_s[msgid]
            self._due[msgid][link.index] = self.sim_t_s
            self._next_due[msgid] = min(self._next_due.get(msgid, math.inf), self.sim_t_s)

    def _emit_telemetry(self, now: float) -> None:
        """Send every due stream message; the schedule and the hot streams are vectorised."""
        snap = None
        links = self.links
        next_due = self._next_due
        for msgid, iv in self._iv.items():
            if now < next_due[msgid]:
                continue  # no link due: what the test below finds, without its numpy calls
            due = self._due[msgid]
            hit = np.flatnonzero((iv > 0.0) & (due <= now))
            if hit.size == 0:  # the bound was stale (an interval changed): make it exact
                next_due[msgid] = _earliest_due(iv, due)
                continue
            step = iv[hit]
            nxt = due[hit] + step
            # keep the phase through tick jitter (at most one message per tick); only a stream
            # more than a whole interval behind (rate above the tick rate, or a stall) re-phases
            late = nxt <= now - step
            if late.any():
                nxt[late] = now
            due[hit] = nxt
            next_due[msgid] = _earliest_due(iv, due)
            veh = self._link_vehicle[hit]
            keep = ~self._silent[veh]
            if msgid in (32, 33):
                keep &= self._gps_ok[veh]
            if not keep.all():
                hit, veh = hit[keep], veh[keep]
                if hit.size == 0:
                    continue
            if snap is None:
                snap = make_snapshot(self)
            if msgid in BATCH_MSGIDS:
                cls, payloads = batch_payloads(msgid, snap, veh)
                for li, payload in zip(hit.tolist(), payloads):
                    link = links[li]
                    link.tx.send(link.codec.frame(cls, payload))
            else:
                commanders = self.commanders
                for li, i in zip(hit.tolist(), veh.tolist()):
                    built = build_message(msgid, snap, i, commanders[i], self)
                    if built is not None:
                        links[li].send_fast(built[0], built[1])

    def send_stream_now(self, link: Link, msgid: int) -> bool:
        """REQUEST_MESSAGE for a stream id: send it once. False if not available."""
        if msgid not in STREAM_IDS.values():
            return False
        built = build_message(
            msgid, make_snapshot(self), link.vehicle, self.commanders[link.vehicle], self
        )
        if built is None:
            return False
        link.send_fast(built[0], built[1])
        return True

    # wire helpers used by endpoint.build_message
    def battery_wire(self, i: int) -> tuple[int, int, int]:
        frac = float(self.dyn.state.battery_frac[i])
        v = 4 * (3.5 + 0.7 * frac)
        cur = 1500 if self.commanders[i].armed else 50
        return int(v * 1000), cur, round(frac * 100)

    def home_wire(self, i: int) -> tuple[int, int, int, float, float, float]:
        c = self.commanders[i]
        lat0, lon0, alt0 = self.cfg.home
        lat, lon = ned_to_geodetic(c.home_ned_m[0], c.home_ned_m[1], lat0, lon0)
        loc = c.home_ned_m - self.spawn_ned_m[i]
        return (
            round(float(lat) * 1e7),
            round(float(lon) * 1e7),
            round((alt0 - c.home_ned_m[2]) * 1000),
            float(loc[0]),
            float(loc[1]),
            float(loc[2]),
        )

    def origin_wire(self, i: int) -> tuple[int, int, int]:
        return (
            round(float(self.spawn_lat[i]) * 1e7),
            round(float(self.spawn_lon[i]) * 1e7),
            round(self.cfg.home[2] * 1000),
        )

    def estimator_accuracy_m(self, i: int) -> float:
        """ESTIMATOR_STATUS.pos_horiz_accuracy: the EKF's own 1-sigma figure (10 m without GNSS)."""
        if not self.commanders[i].gps_ok:
            return 10.0
        e = self.est_params
        est = e.vel_sigma_m_s * e.pos_pull_s * math.sqrt(e.vel_corr_s / (e.vel_corr_s + e.pos_pull_s))
        return float(max(math.hypot(self.gps_sigma_m[i], est), 0.02))

    def gps_mode(self, i: int) -> str:
        return self.faults[i].gps

    def silent(self, i: int) -> bool:
        return self.faults[i].motor_failure

    # ------------------------------------------------------------------ receiving
    def on_datagram(self, link: Link, data: bytes, addr: tuple[str, int]) -> None:
        if self.silent(link.vehicle):
            return
        link.datagram_received(data, addr)
        self.flush()

    def dispatch_item(self, item: tuple[Link, Any]) -> None:
        link, msg = item
        try:
            self._dispatch(link, msg)
        except Exception:
            log.exception("vehicle %d: error handling %s", link.vehicle + 1, msg.get_type())

    def _dispatch(self, link: Link, msg: Any) -> None:
        i = link.vehicle
        c = self.commanders[i]
        mid = msg.get_msgId()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (c.sysid, 1):
            return  # PX4 ignores its own echo
        if mid in (76, 75):  # COMMAND_LONG, COMMAND_INT
            self._command(link, c, msg, src, mid == 75)
        elif mid in (84, 86):
            self.sp_channels[i].send((link, msg))
        elif mid == 11:  # SET_MODE (legacy): commander answers with an ACK for DO_SET_MODE
            if msg.target_system != c.sysid:
                return
            cm = int(msg.custom_mode)
            out = _VehicleOutbox(self, i, link, src)
            res = c.do_set_mode(
                float(msg.base_mode),
                float((cm >> 16) & 0xFF),
                float((cm >> 24) & 0xFF),
                self.clock_now(),
                out,
            )
            out.reply(M.MAVLink_command_ack_message(176, res, 0, 0, 0, 0))
        elif mid == 20:  # PARAM_REQUEST_READ
            if not self._targets_me(msg, c):
                return
            name = (
                c.params.name_at(msg.param_index)
                if msg.param_index >= 0
                else _param_name(msg.param_id)
            )
            if name is not None and name in c.params:
                link.send_msg(c.params.value_msg(name))
        elif mid == 21:  # PARAM_REQUEST_LIST
            if self._targets_me(msg, c):
                for k in range(len(c.params)):
                    link.send_msg(c.params.value_msg(c.params.name_at(k)))
        elif mid == 23:  # PARAM_SET
            if not self._targets_me(msg, c):
                return
            name = _param_name(msg.param_id)
            if c.params.set_from_wire(name, msg.param_value, msg.param_type):
                _VehicleOutbox(self, i).broadcast(c.params.value_msg(name))
        elif mid == 43:  # MISSION_REQUEST_LIST
            if self._targets_me(msg, c):
                link.send_msg(
                    M.MAVLink_mission_count_message(
                        src[0], src[1], 0, getattr(msg, "mission_type", 0)
                    )
                )
        elif mid == 4:  # PING request
            if msg.target_system == 0:
                link.send_msg(M.MAVLink_ping_message(msg.time_usec, msg.seq, src[0], src[1]))
        elif mid == 111:  # TIMESYNC
            if msg.tc1 == 0:
                link.send_msg(M.MAVLink_timesync_message(int(self.clock_now() * 1e9), msg.ts1))
        elif mid == 256:  # SETUP_SIGNING
            self._setup_signing(link, c, msg)

    @staticmethod
    def _targets_me(msg: Any, c: Commander) -> bool:
        return msg.target_system == c.sysid and msg.target_component in (0, 1)

    def _command(
        self, link: Link, c: Commander, msg: Any, src: tuple[int, int], is_int: bool
    ) -> None:
        cmd = int(msg.command)
        if not (msg.target_system == c.sysid or (msg.target_system == 0 and cmd in (519, 520))):
            log.debug(
                "vehicle %d: ignore command %d for %d/%d",
                c.sysid,
                cmd,
                msg.target_system,
                msg.target_component,
            )
            return
        if msg.target_component not in (0, 1):
            return
        if is_int:
            p = [
                msg.param1,
                msg.param2,
                msg.param3,
                msg.param4,
                math.nan if msg.x == _INT32_MAX else msg.x * 1e-7,
                math.nan if msg.y == _INT32_MAX else msg.y * 1e-7,
                msg.z,
            ]
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        p = [float(v) for v in p]
        out = _VehicleOutbox(self, link.vehicle, link, src)
        if cmd in _LINK_LEVEL_CMDS:
            result = self._link_command(link, c, cmd, p)
        else:
            result = c.handle_command(cmd, p, self.clock_now(), out)
        if result is not None:
            out.reply(M.MAVLink_command_ack_message(cmd, result, 0, 0, 0, 0))

    def _link_command(self, link: Link, c: Commander, cmd: int, p: list[float]) -> int:
        if cmd == 511:  # SET_MESSAGE_INTERVAL
            if not math.isfinite(p[0]):
                return MAV_RESULT.DENIED
            return MAV_RESULT.ACCEPTED if link.set_interval(int(p[0]), p[1]) else MAV_RESULT.FAILED
        if cmd == 510:  # GET_MESSAGE_INTERVAL
            if not math.isfinite(p[0]):
                return MAV_RESULT.DENIED
            link.send_msg(
                M.MAVLink_message_interval_message(int(p[0]), link.interval_us(int(p[0])))
            )
            return MAV_RESULT.ACCEPTED
        if cmd == 520:  # REQUEST_AUTOPILOT_CAPABILITIES
            link.send_msg(self._autopilot_version(c))
            return MAV_RESULT.ACCEPTED
        if cmd == 519:  # REQUEST_PROTOCOL_VERSION: PROTOCOL_VERSION not in this dialect build
            return MAV_RESULT.UNSUPPORTED
        if cmd == 410:  # GET_HOME_POSITION
            return MAV_RESULT.ACCEPTED if self.send_stream_now(link, 242) else MAV_RESULT.DENIED
        # 512 REQUEST_MESSAGE
        if not math.isfinite(p[0]):
            return MAV_RESULT.DENIED
        msgid = int(p[0])
        if msgid == 148:
            link.send_msg(self._autopilot_version(c))
            return MAV_RESULT.ACCEPTED
        if msgid == 22 and math.isfinite(p[1]):  # PARAM_VALUE by index
            name = c.params.name_at(int(p[1]))
            if name is None:
                return MAV_RESULT.DENIED
            link.send_msg(c.params.value_msg(name))
            return MAV_RESULT.ACCEPTED
        return MAV_RESULT.ACCEPTED if self.send_stream_now(link, msgid) else MAV_RESULT.DENIED

    def _autopilot_version(self, c: Commander) -> Any:
        caps = (
            (1 << 0)  # MISSION_FLOAT
            | (1 << 1)  # PARAM_FLOAT
            | (1 << 2)  # MISSION_INT
            | (1 << 3)  # COMMAND_INT
            | (1 << 4)  # PARAM_ENCODE_BYTEWISE
            | (1 << 6)  # SET_ATTITUDE_TARGET
            | (1 << 7)  # SET_POSITION_TARGET_LOCAL_NED
            | (1 << 9)  # SET_ACTUATOR_TARGET
            | (1 << 10)  # FLIGHT_TERMINATION
            | (1 << 13)  # MAVLINK2
            | (1 << 14)  # MISSION_FENCE
            | (1 << 15)  # MISSION_RALLY
        )  # no FTP (bit 5): not implemented
        version = (1 << 24) | (16 << 16) | (0 << 8) | 255
        return M.MAVLink_autopilot_version_message(
            caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5B1B0000 + c.sysid
        )

    def _setpoint_item(self, item: tuple[Link, Any]) -> None:
        link, msg = item
        c = self.commanders[link.vehicle]
        if msg.target_system not in (c.sysid, 0) or msg.target_component not in (1, 0):
            return
        now = self.clock_now()
        self.sp_stats[link.vehicle].add(
            now, msg.type_mask, (msg.x, msg.y, msg.z) if msg.get_msgId() == 84 else
            (msg.lat_int, msg.lon_int, msg.alt), (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz),
            msg.yaw, msg.yaw_rate, c.mode == Mode.OFFBOARD, self.sp_bound)
        if msg.get_msgId() == 84:
            c.handle_local_setpoint(
                msg.coordinate_frame,
                msg.type_mask,
                (msg.x, msg.y, msg.z),
                (msg.vx, msg.vy, msg.vz),
                (msg.afx, msg.afy, msg.afz),
                msg.yaw,
                msg.yaw_rate,
                now,
            )
            return
        # SET_POSITION_TARGET_GLOBAL_INT: project with the vehicle origin
        frame = msg.coordinate_frame
        if frame not in (5, 6, 11):
            return
        lat0, lon0, alt0 = self.cfg.home
        mask = msg.type_mask
        north, east = geodetic_to_ned(msg.lat_int * 1e-7, msg.lon_int * 1e-7, lat0, lon0)
        z_world = (alt0 - msg.alt) if frame == 5 else (c.home_ned_m[2] - msg.alt)
        local = (
            float(north) - c.geo.spawn_ned_m[0],
            float(east) - c.geo.spawn_ned_m[1],
            z_world - c.geo.spawn_ned_m[2],
        )
        c.handle_local_setpoint(
            1,
            mask,
            local,
            (msg.vx, msg.vy, msg.vz),
            (msg.afx, msg.afy, msg.afz),
            msg.yaw,
            msg.yaw_rate,
            now,
        )

    def _setup_signing(self, link: Link, c: Commander, msg: Any) -> None:
        if msg.target_system != c.sysid or c.armed:
            return
        key = bytes(msg.secret_key)
        for lk in self.vehicle_links[link.vehicle]:
            sig = lk.codec.mav.signing
            if key == bytes(32):
                sig.secret_key = None
                sig.sign_outgoing = False
            else:
                sig.secret_key = key
                sig.sign_outgoing = True
                sig.timestamp = max(int(msg.initial_timestamp), sig.timestamp)
                required = self.cfg.signing_required
                sig.allow_unsigned_callback = lambda _m, mid, required=required: (
                    (not required) or mid in (109, 246, 247)
                )

    # ------------------------------------------------------------------ faults
    def set_fault(self, vehicle: int, **changes: Any) -> None:
        """Apply fault changes to vehicle ``vehicle`` (0-based) at run time; see faults.VehicleFaults."""
        if not 0 <= vehicle < self.n:
            raise ValueError(f"vehicle {vehicle} out of range 0..{self.n - 1}")
        norm = validate_fault_fields(changes, f"set_fault(vehicle={vehicle})")
        f = self.faults[vehicle]
        for k, v in norm.items():
            setattr(f, k, v)
        links = self.vehicle_links[vehicle]
        api = links[0] if links else None
        gcs = links[1] if len(links) > 1 else None
        for link, loss, delay, cut in (
            (api, f.api_loss, f.api_delay_s, f.api_cut),
            (gcs, f.gcs_loss, f.gcs_delay_s, f.gcs_cut),
        ):
            if link is None:
                continue
            for ch in (link.tx, link.rx):
                ch.loss, ch.delay_s, ch.cut = loss, delay, cut
                if delay > 0:
                    self._delayed.add(ch)
        if self.sp_channels:
            ch = self.sp_channels[vehicle]
            ch.loss, ch.delay_s = f.setpoint_loss, f.setpoint_delay_s
            if ch.delay_s > 0:
                self._delayed.add(ch)
        c = self.commanders[vehicle]
        c.gps_ok = f.gps != "lost"
        c.prearm_fail = f.prearm_fail
        self._gps_ok[vehicle] = c.gps_ok
        self._silent[vehicle] = f.motor_failure
        base = self.cfg.gps_noise_m if f.gps_noise_m is None else f.gps_noise_m
        self.gps_sigma_m[vehicle] = base * (10.0 if f.gps == "degraded" else 1.0)
        self._gps_noise_on = bool(np.any(self.gps_sigma_m > 0))
        if f.battery is not None and "battery" in norm:
            self.dyn.state.battery_frac[vehicle] = f.battery
        if f.motor_failure and not c.motor_failed:
            c.motor_failed = True
            log.warning("vehicle %d: motor failure injected", vehicle + 1)
        elif not f.motor_failure and c.motor_failed:
            c.motor_failed = False
        log.info("vehicle %d faults: %s", vehicle + 1, norm)

    # ------------------------------------------------------------------ ground truth
    def truth(self) -> Truth:
        """True state of every vehicle now (copies), ENU metres about the home datum."""
        st = self.dyn.state
        lat0, lon0, alt0 = self.cfg.home
        lat, lon = ned_to_geodetic(st.pos_ned_m[:, 0], st.pos_ned_m[:, 1], lat0, lon0)
        return Truth(
            t_s=self.sim_t_s,
            pos_enu_m=np.stack(
                [st.pos_ned_m[:, 1], st.pos_ned_m[:, 0], -st.pos_ned_m[:, 2]], axis=1
            ),
            vel_enu_m_s=np.stack(
                [st.vel_ned_m_s[:, 1], st.vel_ned_m_s[:, 0], -st.vel_ned_m_s[:, 2]], axis=1
            ),
            lat_deg=lat,
            lon_deg=lon,
            alt_amsl_m=alt0 - st.pos_ned_m[:, 2],
            yaw_rad=st.yaw_rad.copy(),
            armed=np.array([c.armed for c in self.commanders]),
            mode=[c.mode.value for c in self.commanders],
            custom_mode=[c.custom_mode for c in self.commanders],
            landed_state=[c.landed_state for c in self.commanders],
            battery_frac=st.battery_frac.copy(),
            motor_failed=np.array([c.motor_failed for c in self.commanders]),
            first_id=self.cfg.first_id,
        )

    # ------------------------------------------------------------------ info
    def api_port(self, i: int) -> int:
        """Local UDP port the API link of vehicle ``i`` is bound to."""
        return self.api_links[i].local_port

    def ports(self) -> dict[str, Any]:
        return {
            "first_id": self.cfg.first_id,
            "api_remote": [link.remote[1] for link in self.api_links],
            "api_local": [link.local_port for link in self.api_links],
            "gcs_local": [lk.local_port if lk else None for lk in self.gcs_links],
            "gcs_remote": self.cfg.gcs_port if self.cfg.gcs_link and self.cfg.gcs_port else None,
            "truth": self.truth_server.ports() if self.truth_server else None,
        }


def _earliest_due(iv: np.ndarray, due: np.ndarray) -> float:
    """The earliest due time of a stream over the links that send it (``iv > 0``), inf if none."""
    on = iv > 0.0
    return float(due[on].min()) if on.any() else math.inf


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]
