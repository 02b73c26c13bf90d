"""``flockctl replay``: a recording's metrics, figures and summary; or played into the monitor.

What the metrics are computed from:
- a ``flockctl swarm`` recording holds sim_bridge's ground truth (``/sim/truth``) with the
  receive times the run used: the replay samples it exactly as the run did (same samples, same
  grid about the epoch's t0), so its ``metrics.csv`` equals the run's;
- any other recording (``gcs serve`` in the field) has only what the agents published: the
  positions are resampled on the grid (linear interpolation on the publishers' time stamps),
  the velocities are their finite differences (no velocity is exchanged), and an agent counts
  while its lifecycle is airborne. These differ from a ground truth by the position error of
  the vehicles and by the sampling (one grid step of interpolation).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from flockctl.errors import FlockctlError, PayloadError
from flockctl.frames import Datum
from flockctl.gcs.recorder import RAW_ENCODING, read_recording
from flockctl.security.auth import AuthError, Authenticator, open_payload
from flockctl.transport import AgentState, Codec, MemberJoined, MemberLeft, StartEpoch

log = logging.getLogger(__name__)

__all__ = ["load_recording", "replay_outputs", "serve_replay", "Recording"]

ON_GROUND = 1
SAMPLE_PERIOD_S = 0.1


@dataclasses.dataclass(frozen=True)
class VehicleStatus:
    """A vehicle's autopilot telemetry as recorded (``/vehicles/<sysid>/status``)."""

    sysid: int
    info: dict


@dataclasses.dataclass(frozen=True)
class TimelineMark:
    """A recorded log line that goes back on the timeline (a command, an event of the run)."""

    kind: str
    text: str


def _timeline_mark(name: str | None, text: str) -> TimelineMark | None:
    """``/gcs/log``'s "command <id> <what>" and "vehicle command <id> <what>" lines (the
    ground station's commands) and a swarm run's notes ("swarm"); alerts and lifecycle changes
    a replay's monitor raises again itself."""
    if name == "command":
        words = text.split(" ", 3 if text.startswith("vehicle command ") else 2)
        return TimelineMark("command", words[-1]) if len(words) >= 3 else None
    if name == "swarm" and text:
        return TimelineMark("run", text)
    return None


class Recording:
    """A recording decoded into arrays (what replay and the monitor playback need)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        meta, msgs = read_recording(self.path)
        if not meta:
            raise FlockctlError(f"{path}: not a flockctl recording (no 'flockctl' metadata record)")
        self.meta = meta
        self.swarm = meta["swarm"]
        self.datum = Datum(*json.loads(meta["datum"]))
        codec = Codec(self.swarm, self.datum.tag, 3)
        self.truth_t: list[float] = []
        self.truth: list[list[dict]] = []
        self.states: dict[int, list[tuple[float, AgentState]]] = {}
        self.epoch: StartEpoch | None = None
        self.events: list[tuple[float, Any]] = []  # (receive time, bus event or ("bad", kind))
        self.bad = 0
        root = f"flock/{self.swarm}/"
        from flockctl.transport import KeySpace

        keys = KeySpace(self.swarm)
        gcs_key = _gcs_public(meta)  # security on: the ground station's key
        #: start epochs refused: not signed by the recording's ground-station key
        self.forged_epochs = 0
        for m in msgs:
            t = m.log_time_ns * 1e-9
            if m.encoding == RAW_ENCODING and m.topic.startswith(root):
                kind = keys.segment_kind(m.topic)
                try:
                    k, key_id = keys.parse(m.topic)
                    # a secure swarm's payloads carry a trailer (MAC or signature): stripped
                    # here; a recording holds no secret, so only epochs are verified (below)
                    msg = codec.decode(open_payload(m.data, None).data)
                    if key_id is not None and getattr(msg, "agent_id", key_id) != key_id:
                        raise PayloadError("agent id does not match the key")
                except PayloadError:
                    if kind is not None:
                        self.bad += 1
                        self.events.append((t, ("bad", kind.name)))
                    continue
                if isinstance(msg, AgentState):
                    self.states.setdefault(msg.agent_id, []).append((t, msg))
                elif isinstance(msg, StartEpoch):
                    if gcs_key is not None and not _signed_by(m.data, gcs_key):
                        self.forged_epochs += 1  # a stranger's epoch: never believed
                        self.events.append((t, ("bad", "EPOCH")))
                        continue
                    if self.epoch is None or msg.epoch_id > self.epoch.epoch_id:
                        self.epoch = msg
                self.events.append((t, msg))
            elif m.topic == "/sim/truth":
                body = json.loads(m.data)
                self.truth_t.append(t)
                self.truth.append(body["vehicles"])
            elif m.topic.startswith("/vehicles/") and m.topic.endswith("/status"):
                try:
                    body = json.loads(m.data)
                    self.events.append((t, VehicleStatus(int(body.pop("sysid")), body)))
                except (ValueError, KeyError, TypeError, AttributeError):
                    self.bad += 1  # a damaged record: skipped, counted
            elif m.topic == "/gcs/log":
                body = json.loads(m.data)
                text = body.get("message", "")
                mark = _timeline_mark(body.get("name"), text)
                if mark is not None:
                    self.events.append((t, mark))
                if body.get("name") == "membership":
                    parts = text.split()
                    if len(parts) == 3 and parts[1].isdigit():
                        ev = MemberJoined(int(parts[1])) if parts[2] == "joined" else MemberLeft(int(parts[1]))
                        self.events.append((t, ev))
        self.events.sort(key=lambda e: e[0])

    @property
    def t_range(self) -> tuple[float, float]:
        if not self.events and not self.truth_t:
            raise FlockctlError(f"{self.path}: the recording holds no messages")
        ts = [e[0] for e in self.events[:1] + self.events[-1:]] + self.truth_t[:1] + self.truth_t[-1:]
        return min(ts), max(ts)


def _gcs_public(meta: dict):
    """The ground station's Ed25519 public key from the recording's metadata, or None (a
    recording of an open swarm: every well-formed epoch is believed, the highest id wins)."""
    text = meta.get("gcs_public_key")
    if not text:
        return None
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    try:
        return Ed25519PublicKey.from_public_bytes(bytes.fromhex(text))
    except ValueError as exc:
        raise FlockctlError(f"recording metadata: gcs_public_key is not an Ed25519 key: {exc}") from None


def _signed_by(data: bytes, key) -> bool:
    """Whether a payload carries a valid signature of ``key`` (a fresh verifier each time:
    replay reads a flood at once, the live rate limit must not drop the real epoch)."""
    try:
        return open_payload(data, Authenticator(gcs_public=key, required=False)).verified
    except (AuthError, PayloadError):  # a bad or missing signature, a malformed trailer
        return False


def load_recording(path: Path) -> Recording:
    return Recording(path)


def _model(config: Path | None, meta: dict):
    from flockctl.agent import load_agent_config

    cfg = load_agent_config(config)
    model = cfg.model_params
    if "radius_m" in meta and config is None:
        model = replace(model, radius_m=float(meta["radius_m"]))
    return cfg, model


def metrics_on_grid(t_all, pos_all, vel_all, air_all, grid, period_s, radius_m):
    """The swarm runner's sampling: the nearest sample at or after each grid time (within two
    periods), metrics over the airborne vehicles. Returns (grid, pos, vel, metric columns)."""
    from flockctl.model import flock_metrics
    from flockctl.model.metrics import METRIC_COLUMNS

    idx = np.clip(np.searchsorted(t_all, grid), 0, len(t_all) - 1)
    valid = np.abs(t_all[idx] - grid) <= 2 * period_s
    idx, grid = idx[valid], grid[valid]
    pos, vel, air = pos_all[idx], vel_all[idx], air_all[idx]
    cols = {c: np.full(len(grid), np.nan) for c in METRIC_COLUMNS}
    for s in range(len(grid)):
        a = air[s]
        if a.sum() < 2:
            continue
        fm = flock_metrics(pos[s][a, :2], vel[s][a, :2], radius_m)
        for k, v in fm.as_dict().items():
            cols[k][s] = v
    return grid, pos, vel, cols


def replay_outputs(path: Path, out: Path | None = None, *, plots: bool = True,
                   config: Path | None = None) -> dict:
    """Write metrics.csv, trajectory.npz, summary.json (and figures) from a recording."""
    from flockctl.sim import SimConfig, SimResult, write_outputs
    from flockctl.transport import Lifecycle

    from flockctl.gcs.monitor import AIRBORNE

    rec = Recording(path)
    out = Path(out) if out is not None else rec.path.parent / "replay"
    cfg, model = _model(config, rec.meta)
    period = float(rec.meta.get("sample_period_s", SAMPLE_PERIOD_S))
    t0 = rec.epoch.t0_unix_s if rec.epoch is not None else rec.t_range[0]
    if rec.truth:
        n = len(rec.truth[0])
        t_all = np.asarray(rec.truth_t) - t0
        pos_all = np.array([[v["pos_enu_m"] for v in vs] for vs in rec.truth], dtype=float)
        vel_all = np.array([[v["vel_enu_m_s"] for v in vs] for vs in rec.truth], dtype=float)
        air_all = np.array([[int(v["landed_state"]) != ON_GROUND and not v.get("motor_failed", False)
                             for v in vs] for vs in rec.truth])
        dur = float(rec.meta.get("duration_s", t_all[-1]))
        source = "ground truth (sim_bridge)"
    else:
        ids = sorted(rec.states)
        n = len(ids)
        if n < 1:
            raise FlockctlError(f"{path}: no agent states in the recording")
        t_end = max(s[-1][0] for s in rec.states.values()) - t0
        t_all = np.arange(0.0, t_end + 1e-9, period)
        pos_all = np.full((len(t_all), n, 3), np.nan)
        air_all = np.zeros((len(t_all), n), dtype=bool)
        for k, i in enumerate(ids):
            st = rec.states[i]
            ts = np.array([s.t_s for _, s in st]) - t0
            rx = np.array([t for t, _ in st]) - t0
            order = np.argsort(ts)
            ts, rx = ts[order], rx[order]
            p = np.array([list(s.pos_enu_m) + [0.0] * (3 - len(s.pos_enu_m)) for _, s in st])[order]
            life = np.array([int(s.lifecycle) for _, s in st])[order]
            inside = (t_all >= ts[0]) & (t_all <= ts[-1])
            for d in range(3):
                pos_all[inside, k, d] = np.interp(t_all[inside], ts, p[:, d])
            j = np.clip(np.searchsorted(ts, t_all, side="right") - 1, 0, len(ts) - 1)
            fresh = inside & (np.abs(t_all - ts[j]) <= 1.0)
            air_all[:, k] = fresh & np.isin(life[j], [int(x) for x in AIRBORNE])
        vel_all = np.gradient(np.nan_to_num(pos_all), period, axis=0)
        dur = float(t_all[-1]) if len(t_all) else 0.0
        source = "agents' published positions"
        del Lifecycle
    grid = np.arange(0.0, dur + 1e-9, period)
    grid, pos, vel, cols = metrics_on_grid(t_all, pos_all, vel_all, air_all, grid, period, model.radius_m)
    scfg = SimConfig(model=model, agents=max(n, 2), duration_s=dur, sample_period_s=period,
                     seed=int(rec.meta.get("seed", 0)))
    res = SimResult(scfg, grid, pos[:, :, :2], vel[:, :, :2], cols)
    law = rec.meta.get("law", cfg.agent.law)
    what = "SITL" if rec.truth else "recorded"
    res.extra = {"source": source, "recording": str(rec.path), "agents": n, "law": law,
                 "bad_payloads": rec.bad, "out_dir": str(out),
                 "epoch_t0_unix_s": t0 if rec.epoch is not None else None}
    summary = write_outputs(res, out, plots=plots, title=f"{law} law, {what} replay, N = {n}")
    return summary


# ---------------------------------------------------------------------------------- playback


class Player:
    """Feeds a recording into a Monitor at ``speed`` x real time; seek, pause."""

    def __init__(self, rec: Recording, monitor, speed: float = 1.0):
        self.rec = rec
        self.monitor = monitor
        self.speed = float(speed)
        self.paused = False
        self.t_start, self.t_end = rec.t_range
        self.pos_s = self.t_start  # recording time reached
        self._k = 0
        self._bad: dict[str, int] = {}
        self._changed = asyncio.Event()

    def _reset(self) -> None:
        self.monitor.reset()
        self._k = 0
        self._bad = {}

    def _feed_until(self, t: float) -> None:
        ev = self.rec.events
        m = self.monitor
        next_tick = m.now_s + 0.1
        while self._k < len(ev) and ev[self._k][0] <= t:
            te, e = ev[self._k]
            self._k += 1
            if isinstance(e, tuple):
                self._bad[e[1]] = self._bad.get(e[1], 0) + 1
                m.now_s = max(m.now_s, te)
                m.on_bad_payload(dict(self._bad))
            elif isinstance(e, TimelineMark):
                m.mark(te, e.kind, e.text)
            elif isinstance(e, VehicleStatus):
                info = dict(e.info)
                hb_age = info.pop("heartbeat_age_s", None)
                m.on_vehicle(e.sysid, info, te)
                if isinstance(hb_age, (int, float)) and math.isfinite(hb_age):
                    m.vehicles[e.sysid]["hb_s"] = te - hb_age
            else:
                m.on_event(e, te)
            if te >= next_tick:
                m.tick(te)
                next_tick = te + 0.1
        m.tick(t)
        self.pos_s = t

    def seek(self, t_rel_s: float) -> None:
        t = min(max(self.t_start + t_rel_s, self.t_start), self.t_end)
        if t < self.pos_s:
            self._reset()
        self._feed_until(t)
        self._changed.set()

    def control(self, body: dict) -> dict:
        if "speed" in body:
            sp = float(body["speed"])
            if not (0.05 <= sp <= 100 and math.isfinite(sp)):
                raise ValueError("speed must be within 0.05..100")
            self.speed = sp
        if "paused" in body:
            self.paused = bool(body["paused"])
        if "seek_s" in body:
            self.seek(float(body["seek_s"]))
        return self.status()

    def status(self) -> dict:
        return {"t_s": round(self.pos_s - self.t_start, 2), "duration_s": round(self.t_end - self.t_start, 2),
                "speed": self.speed, "paused": self.paused, "file": str(self.rec.path)}

    async def run(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(0.05)
            now = time.monotonic()
            if not self.paused and self.pos_s < self.t_end:
                self._feed_until(min(self.pos_s + (now - last) * self.speed, self.t_end))
            self.monitor.info["replay"] = self.status()
            self.monitor.version += 1
            last = now


async def serve_replay(path: Path, bind: str, *, speed: float = 1.0, config: Path | None = None) -> int:
    """``flockctl replay FILE --serve [HOST:]PORT``: the monitor page, fed from the recording."""
    import signal

    from flockctl.gcs.monitor import Monitor, MonitorParams
    from flockctl.gcs.server import WebServer, parse_bind
    from flockctl.gcs.station import GroundStation

    rec = Recording(path)
    cfg, model = _model(config, rec.meta)
    params = replace(MonitorParams.from_config(cfg), radius_m=model.radius_m, swarm=rec.swarm,
                     datum=(rec.datum.lat_deg, rec.datum.lon_deg, rec.datum.alt_m))
    monitor = Monitor(params)
    monitor.info.update(source="replay", recording=str(rec.path))
    player = Player(rec, monitor, speed)
    station = GroundStation(None, monitor, own_pump=False)
    station.replay = player
    host, port = parse_bind(bind)
    task = asyncio.current_task()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, task.cancel)
    try:
        async with WebServer(station, host, port) as web:
            print(f"flockctl replay: {path} ({player.t_end - player.t_start:.0f} s) at {speed:g}x, "
                  f"monitor at {web.url}", flush=True)
            await player.run()
    except asyncio.CancelledError:
        return 0
    return 0
