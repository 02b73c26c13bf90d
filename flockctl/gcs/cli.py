"""``flockctl gcs`` and ``flockctl replay``: the ground station's command line.

    flockctl gcs serve [--bind [HOST:]PORT] [--router ENDPOINT] [--mavlink-port 14550] [--record FILE]
    flockctl gcs status|start|hold|resume|land|rtl|kill|migrate VX,VY|goto E,N|station|epoch [--target ID] [--via URL]
    flockctl replay FILE [--out DIR] [--serve [HOST:]PORT] [--speed X]

The one-shot commands talk to a running ``gcs serve`` when there is one (``--via``, default:
the loopback ground station on port 8470 if it answers within 0.3 s): a command then takes
milliseconds instead of a process start and a new Zenoh session. Otherwise they open their
own session, as before.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

log = logging.getLogger("flockctl")

DEFAULT_BIND = "127.0.0.1:8470"
ACTIONS = ["serve", "status", "start", "hold", "resume", "land", "rtl", "kill", "migrate", "goto",
           "station", "epoch"]
#: actions a running ``gcs serve`` takes (POST /api/command); the others open their own session
VIA_SERVER = ("status", "start", "hold", "resume", "land", "rtl", "kill", "migrate")


def _cfg(args):
    from flockctl.agent import load_agent_config
    from flockctl.cli_fleet import _security_overrides, _zenoh_overrides

    return _security_overrides(_zenoh_overrides(load_agent_config(args.config), args), args)


def cmd_gcs(args: argparse.Namespace) -> int:
    import asyncio
    cfg = _cfg(args)
    if args.action == "serve":
        return asyncio.run(_serve(cfg, args))
    if args.action in VIA_SERVER:
        url = _find_server(args, cfg.swarm.name)
        if url is not None:
            return _via_server(url, args)
    return asyncio.run(_gcs(cfg, args))


# ---------------------------------------------------------------------------------- serve


def default_recording(folder: Path) -> Path:
    return folder / time.strftime("gcs-%Y%m%dT%H%M%SZ.mcap", time.gmtime())


async def _serve(cfg, args) -> int:
    import asyncio
    import signal
    from dataclasses import replace

    from flockctl.gcs.monitor import Monitor, MonitorParams
    from flockctl.gcs.recorder import Recorder
    from flockctl.gcs.server import WebServer, parse_bind
    from flockctl.gcs.station import GroundStation
    from flockctl.gcs.telemetry import VehicleListener, open_listener
    from flockctl.transport import ZenohBus

    task = asyncio.current_task()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, task.cancel)
    host, port = parse_bind(args.bind)
    zc = cfg.zenoh
    if args.router:
        zc = replace(zc, mode="router", listen=tuple(args.router))
    from flockctl.security import bus_options

    bus = ZenohBus(cfg.swarm.name, None, cfg.swarm.datum, config=zc, dims=3,
                   **bus_options(cfg, ground_station=True))
    recorder = None
    if not args.no_record:
        path = Path(args.record) if args.record else default_recording(Path("out/gcs"))
        from flockctl.security import gcs_public_hex

        pub = gcs_public_hex(cfg.security)  # replay believes only the epochs this key signed
        recorder = Recorder(path, cfg.swarm.name, cfg.swarm.datum,
                            info={"source": "gcs serve", **({"gcs_public_key": pub} if pub else {})})
        bus.add_tap(recorder.tap)
    monitor = Monitor(MonitorParams.from_config(cfg))
    token = args.token or os.environ.get("FLOCKCTL_GCS_TOKEN") or None
    try:
        async with bus:
            station = GroundStation(bus, monitor, recorder=recorder)
            async with station, WebServer(station, host, port, token) as web:
                if recorder is not None:
                    await recorder.__aenter__()
                monitor.info.update(recording=str(recorder.path) if recorder else None,
                                    router=list(args.router or []), source="gcs serve")
                transport = None
                if args.mavlink_port:
                    lst = VehicleListener(cfg.swarm.datum, station.on_vehicle,
                                          recorder.vehicle_fix if recorder else None)
                    try:
                        transport = await open_listener("0.0.0.0", args.mavlink_port, lst)
                    except OSError as exc:
                        print(f"flockctl gcs: vehicle telemetry port {args.mavlink_port} not opened ({exc})",
                              file=sys.stderr)
                print(f"flockctl gcs: swarm {cfg.swarm.name}, monitor at {web.url}", flush=True)
                if args.router:
                    print(f"  Zenoh router listening on {', '.join(args.router)}", flush=True)
                if recorder is not None:
                    print(f"  recording to {recorder.path}", flush=True)
                if transport is not None:
                    print(f"  vehicle telemetry (MAVLink) on udp {args.mavlink_port}", flush=True)
                try:
                    await asyncio.Event().wait()
                finally:
                    if transport is not None:
                        transport.close()
                    if recorder is not None:
                        await recorder.__aexit__(None, None, None)
    except asyncio.CancelledError:
        print("flockctl gcs: stopped", file=sys.stderr)
        return 0
    return 0


# ---------------------------------------------------------------------------------- via a server


def _find_server(args, swarm: str) -> str | None:
    via = args.via or os.environ.get("FLOCKCTL_GCS_URL") or "auto"
    if via == "off":
        return None
    url = f"http://{DEFAULT_BIND}/" if via == "auto" else via.rstrip("/") + "/"
    try:
        st = _http(url, "api/state", None, args, timeout=0.3 if via == "auto" else 3.0)
    except (OSError, ValueError) as exc:
        if via != "auto":
            raise SystemExit(f"flockctl: error: no ground station at {url} ({exc})") from None
        return None
    if st.get("swarm") != swarm:
        if via != "auto":
            raise SystemExit(f"flockctl: error: the ground station at {url} serves swarm "
                             f"{st.get('swarm')!r}, not {swarm!r}")
        return None
    return url


def _http(url: str, path: str, body: dict | None, args, timeout: float = 3.0) -> dict:
    import urllib.error
    import urllib.request
    token = args.token or os.environ.get("FLOCKCTL_GCS_TOKEN")
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url + path, data=None if body is None else json.dumps(body).encode(),
                                 headers=headers, method="GET" if body is None else "POST")
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return json.loads(r.read())
    except urllib.error.HTTPError as exc:
        try:
            msg = json.loads(exc.read()).get("error", str(exc))
        except ValueError:
            msg = str(exc)
        raise SystemExit(f"flockctl: error: ground station refused: {msg}") from None


def _via_server(url: str, args) -> int:
    if args.action == "status":
        st = _http(url, "api/state", None, args)
        live = [a for a in st["agents"] if not a["left"]]
        ep = st.get("epoch")
        print(f"swarm {st['swarm']}: {len(live)} agents heard (via {url}), "
              f"epoch {ep['id'] if ep else '-'}")
        for a in st["agents"]:
            p = ", ".join(f"{x:7.1f}" for x in a["pos_enu_m"])
            flags = " LEFT" if a["left"] else (" STALE" if a["stale"] else "")
            print(f"  agent {a['id']:3d}  {a['lifecycle']:9s}  pos ENU [{p}] m  age {a['age_s']} s{flags}")
        return 0
    body: dict = {"kind": args.action}
    if args.target is not None:
        body["targets"] = [args.target]
    if args.action == "migrate":
        if args.velocity is None:
            raise SystemExit("flockctl: error: migrate needs VX,VY (m/s, east and north)")
        body["velocity"] = list(args.velocity)
    res = _http(url, "api/command", body, args)
    print(f"sent {args.action.upper()} to {'all' if args.target is None else f'agent {args.target}'} "
          f"via {url} (command {res['id']})")
    return 0


# ---------------------------------------------------------------------------------- own session


async def _gcs(cfg, args) -> int:
    import asyncio
    from flockctl.security import bus_options
    from flockctl.transport import AgentState, Command, CommandKind, StartEpoch, ZenohBus, new_command_id

    async with ZenohBus(cfg.swarm.name, None, cfg.swarm.datum, config=cfg.zenoh, dims=3,
                        **bus_options(cfg, ground_station=True)) as bus:
        if args.action == "status":
            seen: dict[int, AgentState] = {}
            end = time.monotonic() + args.wait
            while time.monotonic() < end:
                for ev in bus.poll_events():
                    if isinstance(ev, AgentState):
                        seen[ev.agent_id] = ev
                await asyncio.sleep(0.1)
            epoch = await bus.query_epoch(timeout_s=1.0)
            print(f"swarm {cfg.swarm.name}: {len(seen)} agents heard, members {sorted(bus.members())}, "
                  f"epoch {epoch.epoch_id if epoch else '-'}")
            for i, st in sorted(seen.items()):
                p = ", ".join(f"{x:7.1f}" for x in st.pos_enu_m)
                print(f"  agent {i:3d}  {st.lifecycle.name:9s}  pos ENU [{p}] m")
            return 0
        if args.action == "epoch":
            ep = StartEpoch(epoch_id=args.epoch_id, t0_unix_s=time.time() + args.delay)
            bus.publish_start(ep)
            print(f"announced epoch {ep.epoch_id} at t0 = {ep.t0_unix_s:.3f}")
        else:
            # station = keep station where the flock is (a migration at 0 m/s: the frame ramps to rest)
            kind = CommandKind.MIGRATE if args.action == "station" else CommandKind[args.action.upper()]
            vel = goal = None
            if kind is CommandKind.MIGRATE:
                if args.velocity is None and args.action != "station":
                    raise SystemExit("flockctl: error: migrate needs VX,VY (m/s, east and north)")
                v = args.velocity or (0.0, 0.0)
                vel = (float(v[0]), float(v[1]), 0.0)
            if kind is CommandKind.GOTO:
                if args.velocity is None:
                    raise SystemExit("flockctl: error: goto needs E,N (m, in the swarm's ENU frame)")
                goal = (float(args.velocity[0]), float(args.velocity[1]), 0.0)
            target = args.target if args.target is not None else None
            cmd = Command(kind=kind, command_id=new_command_id(), target=target, vel_enu_m_s=vel,
                          goal_enu_m=goal)
            for _ in range(3):  # reliable put, resent: agents de-duplicate by command id
                bus.publish_command(cmd)
                await asyncio.sleep(0.2)
            print(f"sent {kind.name} to {'all' if target is None else f'agent {target}'}")
        await asyncio.sleep(0.5)
    return 0


# ---------------------------------------------------------------------------------- replay


def cmd_replay(args: argparse.Namespace) -> int:
    import asyncio
    from flockctl.gcs.replay import replay_outputs, serve_replay

    if args.serve:
        return asyncio.run(serve_replay(Path(args.file), args.serve, speed=args.speed,
                                        config=args.config))
    summary = replay_outputs(Path(args.file), Path(args.out) if args.out else None,
                             plots=not args.no_plots, config=args.config)
    r = summary["results"]
    print(f"flockctl replay: {args.file}: {summary['extra']['source']}, "
          f"{summary['extra']['agents']} agents, {summary['config']['duration_s']:.1f} s")
    print(f"  alignment gamma (mean after 30 s)   {r['gamma_mean_after_30s']:.3f}")
    print(f"  velocity dispersion after 30 s      {r['velocity_dispersion_after_30s_m_s']:.3f} m/s")
    print(f"  min separation                      {r['min_separation_m']:.2f} m")
    print(f"  outputs in {summary['extra']['out_dir']}/")
    return 0


# ---------------------------------------------------------------------------------- parser


def add_commands(sub: "argparse._SubParsersAction") -> None:
    from flockctl.cli_fleet import _add_zenoh_args, _vec2

    p = sub.add_parser("gcs", help="ground station: serve the live monitor, or watch and command a swarm")
    p.add_argument("action", choices=ACTIONS)
    p.add_argument("velocity", nargs="?", type=_vec2,
                   help="for migrate: VX,VY m/s; for goto: E,N m (ENU about the swarm's datum)")
    p.add_argument("--config", type=Path)
    p.add_argument("--target", type=int, help="one agent id (default: all)")
    p.add_argument("--wait", type=float, default=2.0, help="status: listen this long, s")
    p.add_argument("--epoch-id", type=int, default=1)
    p.add_argument("--delay", type=float, default=2.0, help="epoch: t0 = now + delay")
    p.add_argument("--via", help="a running 'gcs serve' URL (auto: the loopback one if it answers; off)")
    p.add_argument("--token", help="the ground station's token (else $FLOCKCTL_GCS_TOKEN)")
    g = p.add_argument_group("serve")
    g.add_argument("--bind", default=DEFAULT_BIND, metavar="[HOST:]PORT",
                   help=f"web monitor address (default {DEFAULT_BIND}; another interface needs the token)")
    g.add_argument("--router", action="append", metavar="ENDPOINT",
                   help="also be the swarm's Zenoh router, listening here, e.g. tcp/0.0.0.0:7447")
    g.add_argument("--mavlink-port", type=int, default=14550,
                   help="hear the vehicles' own telemetry (PX4 GCS link) on this UDP port (0 = off)")
    g.add_argument("--record", help="recording file (default out/gcs/gcs-<UTC time>.mcap)")
    g.add_argument("--no-record", action="store_true")
    _add_zenoh_args(p)
    p.set_defaults(func=cmd_gcs)

    p = sub.add_parser("replay", help="metrics, figures and summary from a recording; or play it into the monitor")
    p.add_argument("file", help="an MCAP recording (flockctl swarm, gcs serve)")
    p.add_argument("--out", help="output directory (default: <file's folder>/replay)")
    p.add_argument("--config", type=Path, help="swarm TOML (radius, guard; default: embedded)")
    p.add_argument("--serve", metavar="[HOST:]PORT", help="play it into the monitor page, with a time slider")
    p.add_argument("--speed", type=float, default=1.0, help="--serve: playback speed (default 1x)")
    p.add_argument("--no-plots", action="store_true")
    p.set_defaults(func=cmd_replay)
