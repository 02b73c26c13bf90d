"""``sim-bridge`` / ``python -m sim_bridge``: run N simulated PX4 vehicles until interrupted."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from pathlib import Path

from .config import BridgeConfig, ConfigError
from .faults import FaultError

__all__ = ["config_from_args", "main", "parse_args"]


def _home(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            "--home must be LAT,LON,ALT (degrees, degrees, metres AMSL)"
        ) from None
    return lat, lon, alt


def _key(text: str) -> bytes:
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise argparse.ArgumentTypeError("--signing-key must be 64 hex digits") from None
    if len(key) != 32:
        raise argparse.ArgumentTypeError("--signing-key must be 64 hex digits (32 bytes)")
    return key


def _param(text: str) -> tuple[str, float]:
    name, _, value = text.partition("=")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError("--param must be NAME=VALUE") from None


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="sim-bridge", description="N PX4-like simulated multicopters over MAVLink/UDP"
    )
    p.add_argument("--vehicles", "-n", type=int, default=1, help="number of vehicles (sysid 1..N)")
    p.add_argument(
        "--base-port", type=int, default=14540, help="vehicle i sends its API link to base+i"
    )
    p.add_argument(
        "--gcs-port", type=int, default=14550, help="GCS link destination port (0 = no GCS links)"
    )
    p.add_argument(
        "--first-id", type=int, default=0,
        help="swarm id of this bridge's first vehicle: its vehicles are ids K..K+N-1 (sysid "
        "K+1.., ports base+K..); several bridges serve one swarm (docs/sim_bridge.md)",
    )
    p.add_argument(
        "--swarm-vehicles", type=int, default=None,
        help="the whole swarm's size across bridges, for the grid/random spawn layout "
        "(default first-id + vehicles)",
    )
    p.add_argument(
        "--api-bind-base",
        type=int,
        default=14580,
        help="vehicle i binds its API link on this+i (0 = ephemeral)",
    )
    p.add_argument(
        "--gcs-bind-base",
        type=int,
        default=18570,
        help="vehicle i binds its GCS link on this+i (0 = ephemeral)",
    )
    p.add_argument(
        "--home", type=_home, default=None, help="world datum LAT,LON,ALT (default PX4's Zurich)"
    )
    p.add_argument(
        "--spawn", default="grid", help="grid | random | FILE (JSON/CSV rows of east,north metres)"
    )
    p.add_argument("--spacing", type=float, default=3.0, help="grid/random spacing, metres")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=250.0, help="physics rate, Hz")
    p.add_argument("--tick-rate", type=float, default=100.0, help="loop/telemetry resolution, Hz")
    p.add_argument(
        "--rate-scale",
        type=float,
        default=1.0,
        help="scale all default telemetry rates except HEARTBEAT",
    )
    p.add_argument(
        "--stream",
        action="append",
        default=[],
        metavar="NAME=HZ",
        help="override a stream rate, e.g. ATTITUDE=50",
    )
    p.add_argument(
        "--time-scale", type=float, default=1.0, help="simulated seconds per wall second"
    )
    p.add_argument("--faults", default=None, help="fault script (TOML or JSON)")
    p.add_argument(
        "--truth-port",
        type=int,
        default=0,
        help="send ground truth JSON datagrams to this UDP port",
    )
    p.add_argument(
        "--truth-bind-port",
        type=int,
        default=None,
        help="ground-truth control socket port (default ephemeral)",
    )
    p.add_argument("--truth-rate", type=float, default=50.0)
    p.add_argument("--bind", default="127.0.0.1", help="local bind address")
    p.add_argument(
        "--remote", default="127.0.0.1", help="address the links send to before latching"
    )
    p.add_argument(
        "--param",
        action="append",
        type=_param,
        default=[],
        metavar="NAME=VALUE",
        help="PX4 parameter override",
    )
    p.add_argument("--gps-noise", type=float, default=0.05, help="GPS position noise std, metres")
    p.add_argument("--gps-fix-type", type=int, default=3,
                   help="GPS_RAW_INT fix type of a healthy receiver (3 = 3D, 5/6 = RTK float/fixed)")
    g = p.add_argument_group("PX4 realism (docs/sim_bridge.md; each is on by default)")
    g.add_argument("--no-estimator-error", action="store_true",
                   help="the estimate is the truth (no EKF velocity/position error)")
    g.add_argument("--estimator", action="append", type=_param, default=[], metavar="NAME=VALUE",
                   help="an estimator error parameter (sim_bridge.vehicle.EstimatorParams), "
                        "e.g. vel_bias_sigma_m_s=0.1")
    g.add_argument("--no-vertical-dynamics", action="store_true",
                   help="altitude held perfectly (no altitude estimate error)")
    g.add_argument("--no-px4-timing", action="store_true",
                   help="take-off climbs at once, landing without crawl and land-detector delay")
    p.add_argument(
        "--signing-key", type=_key, default=None, help="MAVLink 2 signing key, 64 hex digits"
    )
    p.add_argument(
        "--signing-required", action="store_true", help="refuse unsigned messages (breaks MAVSDK)"
    )
    p.add_argument("--log-level", default="WARNING")
    return p.parse_args(argv)


def config_from_args(a: argparse.Namespace) -> BridgeConfig:
    streams = {}
    for item in a.stream:
        name, _, hz = item.partition("=")
        try:
            streams[name.strip().upper()] = float(hz)
        except ValueError:
            raise ConfigError(f"--stream {item!r}: must be NAME=HZ") from None
    kw = {
        "vehicles": a.vehicles,
        "first_id": a.first_id,
        "swarm_vehicles": a.swarm_vehicles,
        "base_port": a.base_port,
        "gcs_port": a.gcs_port,
        "api_bind_base": a.api_bind_base,
        "gcs_bind_base": a.gcs_bind_base,
        "spawn": a.spawn,
        "spacing_m": a.spacing,
        "seed": a.seed,
        "physics_rate_hz": a.rate,
        "tick_rate_hz": min(a.tick_rate, a.rate),
        "rate_scale": a.rate_scale,
        "stream_rates_hz": streams,
        "time_scale": a.time_scale,
        "faults_file": a.faults,
        "truth_port": a.truth_port,
        "truth_bind_port": a.truth_bind_port,
        "truth_rate_hz": a.truth_rate,
        "bind_addr": a.bind,
        "remote_addr": a.remote,
        "params": dict(a.param),
        "gps_noise_m": a.gps_noise,
        "gps_fix_type": a.gps_fix_type,
        "estimator_error": not a.no_estimator_error,
        "estimator": dict(a.estimator),
        "vertical_dynamics": not a.no_vertical_dynamics,
        "px4_timing": not a.no_px4_timing,
        "signing_key": a.signing_key,
        "signing_required": a.signing_required,
    }
    if a.home is not None:
        kw["home"] = a.home
    if a.spawn not in ("grid", "random"):
        kw["spawn"] = str(Path(a.spawn))
    return BridgeConfig(**kw)


async def _run(cfg: BridgeConfig) -> None:
    from .bridge import SimBridge

    async with SimBridge(cfg) as bridge:
        # one machine-readable line so a parent process knows we are up and where
        print(
            "sim-bridge ready " + json.dumps({"vehicles": cfg.vehicles, **bridge.ports()}),
            flush=True,
        )
        await bridge.run_forever()


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(a.log_level).upper(), logging.WARNING),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        cfg = config_from_args(a)
        asyncio.run(_run(cfg))
    except (ConfigError, FaultError, KeyError) as exc:
        print(f"sim-bridge: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
