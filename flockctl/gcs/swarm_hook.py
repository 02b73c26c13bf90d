"""The ground station inside a ``flockctl swarm`` run: recorder, monitor, optional web page.

Every run records all its swarm traffic (and sim_bridge's ground truth) to
``<out>/recording.mcap``; ``--monitor [HOST:]PORT`` also serves the live page for the run, and
the vehicles' own MAVLink telemetry is heard on a GCS port of the run's sim_bridge (and a
vehicle is landed or sent home over it: ``station.vehicle_command``). The swarm
runner owns the bus; it hands each event to ``station.feed`` from its drain, which the station
calls every 50 ms (``pull``), so the page stays live between the runner's own waits.
"""

from __future__ import annotations

import logging
from typing import Any

from flockctl.gcs.monitor import Monitor, MonitorParams
from flockctl.gcs.recorder import Recorder
from flockctl.gcs.station import GroundStation

log = logging.getLogger(__name__)

__all__ = ["SwarmGroundStation", "RECORDING_NAME"]

RECORDING_NAME = "recording.mcap"


class SwarmGroundStation:
    """``async with SwarmGroundStation(swarm):`` after the swarm's bus is open."""

    def __init__(self, swarm: Any):
        self.swarm = swarm
        opts = swarm.opts
        self.recorder: Recorder | None = None
        self.monitor = Monitor(MonitorParams.from_config(swarm.cfg))
        self.monitor.info.update(source="flockctl swarm", vehicles=swarm.n,
                                 law=swarm.cfg.agent.law)
        self.bind = getattr(opts, "monitor", None)
        self.web = None
        self.url: str | None = None
        self._listener = None
        self.station: GroundStation | None = None
        self.record = getattr(opts, "record", True)
        self._status = None

    async def __aenter__(self) -> "SwarmGroundStation":
        sw = self.swarm
        if self.record:
            self.recorder = Recorder(sw.out / RECORDING_NAME, sw.cfg.swarm.name, sw.cfg.swarm.datum,
                                     info={"source": "flockctl swarm", "vehicles": sw.n,
                                           "law": sw.cfg.agent.law, "duration_s": sw.opts.duration_s,
                                           "sample_period_s": sw.opts.sample_period_s,
                                           "seed": sw.opts.seed,
                                           "radius_m": sw.cfg.model_params.radius_m,
                                           **_gcs_key(sw.cfg)},
                                     clock_ns=lambda: int(round(sw.clock.time() * 1e9)))
            sw.bus.add_tap(self.recorder.tap)
            sw.truth.on_sample = self.recorder.truth
            await self.recorder.__aenter__()
            self.monitor.info["recording"] = str(self.recorder.path)
        self.station = GroundStation(sw.bus, self.monitor, recorder=self.recorder, own_pump=False,
                                     pull=self._pull, clock=sw.clock.time)
        sw.observers.append(self.station.feed)
        sw.note_hooks.append(self._on_note)
        await self.station.__aenter__()
        if self.bind:
            from flockctl.gcs.server import WebServer, parse_bind

            host, port = parse_bind(self.bind)
            self.web = WebServer(self.station, host, port)
            await self.web.__aenter__()
            self.url = self.web.url
            if getattr(sw, "gcs_port", 0):
                from flockctl.gcs.telemetry import VehicleListener, open_listener
                from flockctl.security.keys import load_mavlink_key

                lst = VehicleListener(sw.cfg.swarm.datum, self.station.on_vehicle,
                                      self.recorder.vehicle_fix if self.recorder else None,
                                      on_ack=self.station.on_vehicle_ack,
                                      signing_key=load_mavlink_key(sw.cfg.security))
                self._listener = await open_listener("127.0.0.1", sw.gcs_port, lst)
                self.station.vehicle_link = lst
            log.info("swarm monitor at %s", self.url)
        if getattr(sw.opts, "status", False):
            from flockctl.gcs.status import SwarmStatus

            self._status = SwarmStatus(sw, self.monitor, self.url,
                                       str(self.recorder.path) if self.recorder else None)
            await self._status.__aenter__()
        return self

    def _on_note(self, t_unix_s: float, text: str) -> None:
        """An event of the run (a fault, a kill, a join): on the timeline and in the recording
        (``/gcs/log``, name "swarm": a replay puts it back on the timeline)."""
        self.monitor.mark(t_unix_s, "run", text)
        if self.recorder is not None:
            self.recorder.log_event(text, name="swarm")

    def _pull(self) -> None:
        """Every station tick: the runner's drain (which feeds the station), and the epoch the
        runner announced itself (a bus does not hear its own publications)."""
        self.swarm._drain()
        if self.swarm.epoch is not None and self.monitor.epoch is not self.swarm.epoch:
            self.monitor.epoch = self.swarm.epoch

    async def __aexit__(self, *exc: Any) -> None:
        if self._on_note in self.swarm.note_hooks:
            self.swarm.note_hooks.remove(self._on_note)
        if self._status is not None:
            await self._status.__aexit__(None, None, None)
        if self._listener is not None:
            self._listener.close()
        if self.web is not None:
            await self.web.__aexit__(None, None, None)
        if self.station is not None:
            await self.station.__aexit__(None, None, None)
        if self.recorder is not None:
            self.swarm.truth.on_sample = None
            await self.recorder.__aexit__(None, None, None)


def _gcs_key(cfg) -> dict:
    """The ground station's public key for the recording's metadata (security on)."""
    from flockctl.security import gcs_public_hex

    pub = gcs_public_hex(cfg.security)
    return {"gcs_public_key": pub} if pub else {}
