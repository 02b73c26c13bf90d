"""Recording of all swarm traffic to MCAP, with receive times; and its tolerant reader.

One file per session (``flockctl swarm`` run, ``gcs serve``). MCAP (https://mcap.dev), written
unchunked: every record is appended as it comes and the file is flushed every
``FLUSH_PERIOD_S``, so a crash loses at most that last fraction of a second (and a partial last
record, which :func:`read_recording` skips); a clean close adds MCAP's summary and footer.
Channels (``log_time`` = receive time, UNIX ns: when the bus handed the payload over, which for
a polling bus, the swarm runner's, is when its loop took it; ``publish_time`` = the sender's time
stamp where the payload has one, else the receive time):

    flock/<swarm>/state/<id>, .../init/<id>, .../epoch, .../cmd, .../digest, and any other key
        the raw payload, byte for byte (encoding ``flockctl-v1``, no schema; the layout is in
        flockctl/transport/payloads.py and docs/zenoh.md); invalid payloads too
    /agents/<id>/fix       foxglove.LocationFix (JSON): an agent's valid states as WGS84, at most
                           5 a second (AGENT_FIX_PERIOD_S of its own clock)
    /vehicles/<sysid>/fix  foxglove.LocationFix: a vehicle's own autopilot position (GCS link)
    /vehicles/<sysid>/status  flockctl.VehicleStatus (JSON): what its autopilot reports - mode,
        armed, landed state, battery (percent, volts), GNSS fix and satellites - once a second
        and at every change of mode, armed or landed state, GNSS fix or battery percent (the
        ground station's MAVLink port)
    /gcs/log               foxglove.Log (JSON): membership, commands sent, alerts
    /sim/truth             flockctl.SimTruth (JSON): sim_bridge's ground truth (swarm runs)

The metadata record ``flockctl`` holds the swarm name and datum. Foxglove Studio, the ``mcap``
CLI and the ``mcap`` Python library read the file as it is.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flockctl import clock as _clock
from flockctl.errors import PayloadError
from flockctl.frames import Datum
from flockctl.transport import AgentState, Codec, MemberJoined, MemberLeft

log = logging.getLogger(__name__)

__all__ = ["Recorder", "RecordedMessage", "read_recording", "RAW_ENCODING"]

RAW_ENCODING = "flockctl-v1"
FLUSH_PERIOD_S = 0.05

_LOCATION_FIX = {
    "title": "foxglove.LocationFix", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                       "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "latitude": {"type": "number"}, "longitude": {"type": "number"},
        "altitude": {"type": "number"},
        "position_covariance": {"type": "array", "items": {"type": "number"}},
        "position_covariance_type": {"type": "integer"},
    },
}
_LOG = {
    "title": "foxglove.Log", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                       "nsec": {"type": "integer"}}},
        "level": {"type": "integer"}, "message": {"type": "string"}, "name": {"type": "string"},
        "file": {"type": "string"}, "line": {"type": "integer"},
    },
}
_TRUTH = {
    "title": "flockctl.SimTruth", "type": "object",
    "description": "sim_bridge ground truth: per vehicle pos_enu_m, vel_enu_m_s, armed, landed_state, "
                   "motor_failed, mode (docs/sim_bridge.md)",
    "properties": {"t_s": {"type": "number"}, "vehicles": {"type": "array"}},
}
_VEHICLE_STATUS = {
    "title": "flockctl.VehicleStatus", "type": "object",
    "description": "a vehicle's own autopilot telemetry as the ground station heard it (MAVLink "
                   "GCS link): mode, armed, landed_state, in_air, battery_pct, battery_v, "
                   "gnss_fix, gnss_fix_type, satellites, pos_enu_m (docs/ground_station.md)",
    "properties": {"sysid": {"type": "integer"}},
}
_LEVEL = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
#: An agent's LocationFix as ``json.dumps`` writes its dict (``_fix``), formatted directly: one
#: per received state, ~4x cheaper. Finite floats only (``%r`` is json's float repr).
_AGENT_FIX = ('{"timestamp": {"sec": %d, "nsec": %d}, "frame_id": "agent_%d", "latitude": %r, '
              '"longitude": %r, "altitude": %r, "position_covariance": [0.0, 0.0, 0.0, 0.0, 0.0, '
              '0.0, 0.0, 0.0, 0.0], "position_covariance_type": 0}')
_UNDECODED = object()  # tap() without the bus's decoded message
#: an agent's /agents/<id>/fix at most this often (5 Hz, as the vehicles' own fixes)
AGENT_FIX_PERIOD_S = 0.2
_AUTH_FLAG = 0x04  # security.auth.AUTH_FLAG (a wire constant; not imported: it needs cryptography)


def _local_geodetic(datum: Datum):
    """ENU (m) -> WGS84 (deg, deg, m) linearised at the datum (a swarm spans a few hundred
    metres: under 1 cm of error there; pymap3d's exact form costs 150 us a call)."""
    a, e2 = 6378137.0, 6.69437999014e-3
    lat0 = math.radians(datum.lat_deg)
    s2 = math.sin(lat0) ** 2
    m_per_rad_n = a * (1 - e2) / (1 - e2 * s2) ** 1.5 + datum.alt_m
    m_per_rad_e = (a / math.sqrt(1 - e2 * s2) + datum.alt_m) * math.cos(lat0)
    k_n, k_e = math.degrees(1.0 / m_per_rad_n), math.degrees(1.0 / m_per_rad_e)

    def to(p: list[float]) -> tuple[float, float, float]:
        return datum.lat_deg + p[1] * k_n, datum.lon_deg + p[0] * k_e, datum.alt_m + p[2]

    return to


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


class Recorder:
    """Writes one MCAP file. ``tap`` may be called from any thread; the rest from the loop.

    ``async with Recorder(path, swarm, datum):`` opens the file and runs the writer task;
    without a loop, call :meth:`flush` yourself and :meth:`close` at the end.
    """

    def __init__(self, path: Path | str, swarm: str, datum: Datum, *, dims: int = 3,
                 info: dict | None = None, clock_ns: Callable[[], int] = _clock.now_ns):
        from mcap.writer import Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.swarm = swarm
        self.datum = datum
        self._now_ns = clock_ns  # receive times (UNIX ns): the wall's, or a lockstep run's clock
        self._codec = Codec(swarm, datum.tag, dims)
        self._to_wgs84 = _local_geodetic(datum)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh, use_chunking=False, use_summary_offsets=True)
        self._w.start(profile="", library="flockctl")
        self._w.add_metadata("flockctl", {
            "swarm": swarm, "datum": json.dumps([datum.lat_deg, datum.lon_deg, datum.alt_m]),
            "raw_encoding": RAW_ENCODING, **{k: str(v) for k, v in (info or {}).items()}})
        self._schemas = {
            name: self._w.register_schema(name, "jsonschema", json.dumps(s).encode())
            for name, s in (("foxglove.LocationFix", _LOCATION_FIX), ("foxglove.Log", _LOG),
                            ("flockctl.SimTruth", _TRUTH),
                            ("flockctl.VehicleStatus", _VEHICLE_STATUS))
        }
        self._channels: dict[str, int] = {}
        self._fix_topics: dict[int, str] = {}
        self._fix_t: dict[int, float] = {}  # each agent's last fix (its t_s)
        self._seq: dict[int, int] = {}
        self._queue: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._task: asyncio.Task | None = None
        self._closed = False
        self.messages = 0

    # ------------------------------------------------------------------ inputs (any thread)
    def tap(self, key: str, data: bytes, sent: bool = False, msg: Any = _UNDECODED) -> None:
        """A raw bus payload (the NeighborBus tap): queued with its receive time. ``msg``: for a
        received payload, the message the bus decoded from ``data`` (None: invalid) with the
        recorder's swarm, datum and dims; without it (or for a sent one) the recorder decodes a
        state's payload itself."""
        if sent or msg is _UNDECODED:
            self._queue.append(("raw", key, bytes(data), self._now_ns()))
        else:
            self._queue.append(("decoded", key, (bytes(data), msg), self._now_ns()))

    def log_event(self, text: str, level: str = "info", name: str = "gcs") -> None:
        self._queue.append(("log", name, (text, level), self._now_ns()))

    def on_event(self, ev: Any) -> None:
        """A bus event the recorder keeps as a log line (membership)."""
        if isinstance(ev, MemberJoined):
            self.log_event(f"member {ev.agent_id} joined", name="membership")
        elif isinstance(ev, MemberLeft):
            self.log_event(f"member {ev.agent_id} left", name="membership")

    def truth(self, t_unix_s: float, msg: dict) -> None:
        """One ground-truth sample of sim_bridge (already assembled), received at ``t_unix_s``."""
        self._queue.append(("truth", "/sim/truth", msg, int(t_unix_s * 1e9)))

    def vehicle_fix(self, sysid: int, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        self._queue.append(("vfix", sysid, (lat_deg, lon_deg, alt_m), self._now_ns()))

    def vehicle_status(self, sysid: int, info: dict) -> None:
        """What vehicle ``sysid``'s autopilot reports (the monitor's picture of it, JSON-able)."""
        self._queue.append(("vstatus", int(sysid), dict(info), self._now_ns()))

    # ------------------------------------------------------------------ writing (loop)
    def _channel(self, topic: str, encoding: str, schema: str | None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._w.register_channel(topic, encoding, self._schemas[schema] if schema else 0)
            self._channels[topic] = cid
        return cid

    def _write(self, topic: str, encoding: str, schema: str | None, data: bytes, log_ns: int,
               pub_ns: int | None = None) -> None:
        cid = self._channel(topic, encoding, schema)
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._w.add_message(cid, log_time=log_ns, data=data,
                            publish_time=log_ns if pub_ns is None else pub_ns, sequence=seq)
        self.messages += 1

    def _fix(self, topic: str, t_ns: int, lat: float, lon: float, alt: float, frame: str) -> None:
        body = {"timestamp": _stamp(t_ns), "frame_id": frame, "latitude": lat, "longitude": lon,
                "altitude": alt, "position_covariance": [0.0] * 9, "position_covariance_type": 0}
        self._write(topic, "json", "foxglove.LocationFix", json.dumps(body).encode(), t_ns)

    def flush(self) -> None:
        """Write everything queued and flush the file."""
        with self._lock:
            if self._closed:
                self._queue.clear()
                return
            q = self._queue
            while q:
                kind, a, b, t_ns = q.popleft()
                try:
                    if kind == "decoded":
                        self._raw(a, *b, t_ns)
                    elif kind == "raw":
                        self._raw(a, b, _UNDECODED, t_ns)
                    elif kind == "log":
                        text, level = b
                        body = {"timestamp": _stamp(t_ns), "level": _LEVEL.get(level, 2),
                                "message": text, "name": a, "file": "", "line": 0}
                        self._write("/gcs/log", "json", "foxglove.Log", json.dumps(body).encode(), t_ns)
                    elif kind == "truth":
                        self._write("/sim/truth", "json", "flockctl.SimTruth",
                                    json.dumps(b).encode(), t_ns)
                    elif kind == "vfix":
                        self._fix(f"/vehicles/{a}/fix", t_ns, *b, frame=f"vehicle_{a}")
                    elif kind == "vstatus":
                        self._write(f"/vehicles/{a}/status", "json", "flockctl.VehicleStatus",
                                    json.dumps({"sysid": a, **b}).encode(), t_ns)
                except Exception:  # noqa: BLE001 - one bad record never stops the recording
                    log.exception("recorder: could not write a %s record", kind)
            self._fh.flush()

    def _raw(self, key: str, data: bytes, msg: Any, t_ns: int) -> None:
        if len(data) > 2 and data[2] & _AUTH_FLAG:
            msg = None  # a sealed payload: kept raw only (the recorder holds no keys)
        elif msg is _UNDECODED:
            msg = None
            if "/state/" in key:  # only a state makes a fix: nothing else is decoded
                try:
                    msg = self._codec.decode(data)
                except PayloadError:
                    pass
        if type(msg) is not AgentState or not key.endswith(f"/state/{msg.agent_id}"):
            self._write(key, RAW_ENCODING, None, data, t_ns)
            return
        t_s = msg.t_s
        self._write(key, RAW_ENCODING, None, data, t_ns,
                    int(t_s * 1e9) if math.isfinite(t_s) and t_s > 0 else None)
        aid = msg.agent_id
        # the fixes (for a map) at most AGENT_FIX_PERIOD_S apart per agent, on its own clock (the
        # raw payloads above keep every state): at 100 agents x 20 Hz they were ~15 % of the
        # station's CPU
        t_fix = t_s if math.isfinite(t_s) else t_ns * 1e-9
        last = self._fix_t.get(aid)
        if last is not None and 0.0 <= t_fix - last < AGENT_FIX_PERIOD_S - 1e-6:
            return
        self._fix_t[aid] = t_fix
        p = msg.pos_enu_m
        lat, lon, alt = self._to_wgs84(p if len(p) == 3 else [*p, 0.0, 0.0, 0.0][:3])
        topic = self._fix_topics.get(aid)
        if topic is None:
            topic = self._fix_topics[aid] = f"/agents/{aid}/fix"
        if math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt):
            body = (_AGENT_FIX % (t_ns // 1_000_000_000, t_ns % 1_000_000_000, aid,
                                  float(lat), float(lon), float(alt))).encode()
            self._write(topic, "json", "foxglove.LocationFix", body, t_ns)
        else:  # never from a decoded state (its positions are bounded): json's NaN spelling
            self._fix(topic, t_ns, lat, lon, alt, frame=f"agent_{aid}")

    async def _run(self) -> None:
        while True:
            await asyncio.sleep(FLUSH_PERIOD_S)
            if self._queue:
                self.flush()

    async def __aenter__(self) -> "Recorder":
        self._task = asyncio.create_task(self._run(), name="recorder")
        return self

    async def __aexit__(self, *exc: Any) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        self.close()

    def close(self) -> None:
        """Write what is queued, MCAP's summary and footer; close the file."""
        if self._closed:
            return
        self.flush()
        with self._lock:
            self._closed = True
            try:
                self._w.finish()
            finally:
                self._fh.close()
        log.info("recording %s closed: %d messages", self.path, self.messages)


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    topic: str
    encoding: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


def read_recording(path: Path | str) -> tuple[dict, Iterator[RecordedMessage]]:
    """(metadata, messages in file order). Reads finished and unfinished (crashed) files alike:
    the iteration stops at the first incomplete record."""
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    fh = open(path, "rb")
    meta: dict = {}
    channels: dict[int, Channel] = {}
    reader = StreamReader(fh, skip_magic=False)
    records = reader.records
    pending: list = []
    # Metadata is written first: read up to the first message to return it with the iterator.
    try:
        for rec in records:
            if isinstance(rec, Metadata) and rec.name == "flockctl":
                meta = dict(rec.metadata)
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            pending.append(rec)
            if isinstance(rec, Message):
                break
    except Exception:  # noqa: BLE001 - truncated before the first message
        pass

    def gen() -> Iterator[RecordedMessage]:
        def handle(rec):
            if isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is not None:
                    return RecordedMessage(ch.topic, ch.message_encoding, rec.log_time,
                                           rec.publish_time, bytes(rec.data))
            return None

        try:
            for rec in pending:
                m = handle(rec)
                if m is not None:
                    yield m
            try:
                for rec in records:
                    m = handle(rec)
                    if m is not None:
                        yield m
            except Exception as exc:  # noqa: BLE001 - a crash's partial last record
                log.info("recording %s ends in an incomplete record (%s): read up to it", path,
                         type(exc).__name__)
        finally:
            fh.close()

    return meta, gen()
