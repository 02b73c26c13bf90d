"""``flockctl gcs`` and ``flockctl replay``: the ground station's command line.

    flockctl gcs serve [--bind [HOST:]PORT] [--router ENDPOINT] [--mavlink-port 14550] [--low-battery PCT]
                       [--record FILE]
    flockctl gcs status|start|hold|resume|land|rtl|kill|migrate VX,VY|goto E,N|station|epoch [--target ID] [--via URL]
    flockctl gcs land|rtl --vehicle SYSID [--via URL] [--mavlink-port 14550]
    flockctl replay FILE [--out DIR] [--serve [HOST:]PORT] [--speed X]

The one-shot commands talk to a running ``gcs serve`` when there is one (``--via``, default:
the loopback ground station on port 8470 if it answers within 0.3 s): a command then takes
milliseconds instead of a process start and a new Zenoh session. Otherwise they open their
own session, as before.

``land`` / ``rtl`` with ``--vehicle SYSID`` go to that vehicle's autopilot itself over MAVLink
(COMMAND_LONG NAV_LAND / NAV_RETURN_TO_LAUNCH on the ground station's MAVLink port, PX4's
COMMAND_ACK printed), not to its agent: the way to bring down the vehicle of a dead agent,
which PX4 otherwise holds in the air until its battery ends (``status`` lists it as LOST).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

log = logging.getLogger("flockctl")

DEFAULT_BIND = "127.0.0.1:8470"
#: ``flockctl gcs <command>`` waits this long for every target's acknowledgement (exit 1 without).
CLI_ACK_WAIT_S = 5.0
ACTIONS = ["serve", "status", "start", "hold", "resume", "land", "rtl", "kill", "migrate", "goto",
           "station", "epoch"]
#: actions a running ``gcs serve`` takes (POST /api/command); the others open their own session
VIA_SERVER = ("status", "start", "hold", "resume", "land", "rtl", "kill", "migrate", "goto", "station")


def _cfg(args):
    from flockctl.agent import load_agent_config
    from flockctl.cli_fleet import _security_overrides, _zenoh_overrides

    return _security_overrides(_zenoh_overrides(load_agent_config(args.config), args), args)


def cmd_gcs(args: argparse.Namespace) -> int:
    import asyncio
    cfg = _cfg(args)
    if args.action == "serve":
        return asyncio.run(_serve(cfg, args))
    if args.vehicle is not None:
        if args.action not in ("land", "rtl"):
            raise SystemExit("flockctl: error: --vehicle takes land or rtl (to the vehicle's autopilot)")
        if args.target is not None:
            raise SystemExit("flockctl: error: --vehicle (a MAVLink system id) or --target (an agent id), not both")
        url = _find_server(args, cfg.swarm.name)
        if url is not None:
            return _vehicle_via_server(url, args)
        return asyncio.run(_vehicle_own(cfg, args))
    if args.action in VIA_SERVER:
        url = _find_server(args, cfg.swarm.name)
        if url is not None:
            return _via_server(url, args)
    return asyncio.run(_gcs(cfg, args))


# ---------------------------------------------------------------------------------- serve


def _percent(text: str) -> float:
    """argparse type: a percentage, 0..100."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and 0.0 <= v <= 100.0):
        raise argparse.ArgumentTypeError(f"{text!r} is not a percentage in 0..100")
    return v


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
    monitor = Monitor(replace(MonitorParams.from_config(cfg), low_battery_pct=args.low_battery))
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
                                          recorder.vehicle_fix if recorder else None,
                                          on_ack=station.on_vehicle_ack, signing_key=_mavlink_key(cfg))
                    try:
                        transport = await open_listener("0.0.0.0", args.mavlink_port, lst)
                        station.vehicle_link = lst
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


def _mavlink_key(cfg) -> bytes | None:
    """The vehicles' MAVLink signing key (``security.mavlink_signing``): the station signs its
    commands with it, as the agents do (a vehicle that requires signing drops unsigned ones)."""
    from flockctl.security.keys import load_mavlink_key

    return load_mavlink_key(cfg.security)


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


def vehicle_line(v: dict) -> str:
    """One vehicle of ``GET /api/state`` as ``gcs status`` prints it: status, PX4 mode, armed,
    in the air, battery and GNSS (what its autopilot reports; "?" where it said nothing)."""
    air = {True: "in air", False: "on ground", None: "air ?"}[v.get("in_air")]
    pct, volts = v.get("battery_pct"), v.get("battery_v")
    battery = (f"{'?' if pct is None else pct} % {'?' if volts is None else f'{volts:.1f}'} V"
               if pct is not None or volts is not None else "battery ?")
    sats = v.get("satellites")
    gnss = f"GNSS {v.get('gnss_fix') or '?'}" + (f" {sats} sats" if sats is not None else "")
    return (f"  vehicle {v['sysid']:3d}  agent {v.get('agent')}  {v.get('status', '?').upper():8s}  "
            f"{v.get('mode') or '?':9s}  {'armed' if v.get('armed') else 'disarmed'}  {air}  "
            f"{battery}  {gnss}")


def print_state(st: dict, source: str) -> None:
    """``gcs status``'s report from a ``GET /api/state`` snapshot: agents, then the vehicles
    heard on the MAVLink port with their PX4 mode (a dead agent's vehicle: LOST)."""
    live = [a for a in st["agents"] if not a["left"]]
    lost = [v for v in st.get("vehicles", []) if v.get("lost")]
    ep = st.get("epoch")
    print(f"swarm {st['swarm']}: {len(live)} agents heard ({source}), "
          f"epoch {ep['id'] if ep else '-'}" + (f", {len(lost)} vehicle(s) LOST" if lost else ""))
    for a in st["agents"]:
        p = ", ".join(f"{x:7.1f}" for x in a["pos_enu_m"])
        flags = (" LOST" if a.get("lost") else "") + (" LEFT" if a["left"] else (" STALE" if a["stale"] else ""))
        print(f"  agent {a['id']:3d}  {a['lifecycle']:9s}  pos ENU [{p}] m  age {a['age_s']} s{flags}")
    for v in st.get("vehicles", []):
        last = v.get("agent_last_heard_s")
        print(vehicle_line(v) + f"  agent last heard {'-' if last is None else f'{last:.1f} s'} ago"
              f"  heard {v['age_s']:.1f} s ago")
    for v in lost:
        print(f"LOST: vehicle {v['sysid']} (agent {v['agent']}) flies with no agent, PX4 {v.get('mode')}: "
              f"flockctl gcs land --vehicle {v['sysid']} (or rtl) brings it down")


def _via_server(url: str, args) -> int:
    if args.action == "status":
        print_state(_http(url, "api/state", None, args), f"via {url}")
        return 0
    body: dict = {"kind": args.action}
    if args.target is not None:
        body["targets"] = [args.target]
    if args.action == "migrate":
        if args.velocity is None:
            raise SystemExit("flockctl: error: migrate needs VX,VY (m/s, east and north)")
        body["velocity"] = list(args.velocity)
    if args.action == "goto":
        if args.velocity is None:
            raise SystemExit("flockctl: error: goto needs E,N (m, in the swarm's ENU frame)")
        body["goal"] = list(args.velocity)
    res = _http(url, "api/command", body, args)
    print(f"sent {args.action.upper()} to {'all' if args.target is None else f'agent {args.target}'} "
          f"via {url} (command {res['id']})")
    return 0


def _print_vehicle_record(r: dict, where: str) -> int:
    lat = f" in {r['latency_s']} s" if r.get("latency_s") is not None else ""
    print(f"{r['kind'].upper()} to vehicle {r['sysid']} (agent {r['agent']}) {where}: "
          f"{r['state']}{lat} (command {r['id']}, {r['attempts']} attempt(s))")
    return 0 if r["state"] == "ACCEPTED" else 1


def _vehicle_via_server(url: str, args) -> int:
    from flockctl.gcs.station import VEHICLE_ATTEMPTS, VEHICLE_RETRY_S

    res = _http(url, "api/vehicle/command", {"kind": args.action, "sysid": args.vehicle}, args)
    rec = res["command"]
    end = time.monotonic() + VEHICLE_ATTEMPTS * VEHICLE_RETRY_S + 2.0
    while rec["state"] in ("pending", "in progress") and time.monotonic() < end:
        time.sleep(0.05)
        rec = _http(url, f"api/vehicle/command/{res['id']}", None, args)
    return _print_vehicle_record(rec, f"via {url}")


async def _vehicle_own(cfg, args) -> int:
    """No station running: our own socket on the MAVLink port; wait to hear the vehicle (its
    address), send, wait for its COMMAND_ACK (with the station's resends)."""
    import asyncio

    from flockctl.gcs.monitor import Monitor, MonitorParams
    from flockctl.gcs.station import VEHICLE_ATTEMPTS, VEHICLE_RETRY_S, CommandError, GroundStation
    from flockctl.gcs.telemetry import VehicleListener, open_listener

    monitor = Monitor(MonitorParams.from_config(cfg))
    station = GroundStation(None, monitor, own_pump=False)
    lst = VehicleListener(cfg.swarm.datum, station.on_vehicle, on_ack=station.on_vehicle_ack,
                          signing_key=_mavlink_key(cfg))
    try:
        transport = await open_listener("0.0.0.0", args.mavlink_port, lst)
    except OSError as exc:
        raise SystemExit(f"flockctl: error: MAVLink port {args.mavlink_port} not opened ({exc}); "
                         "is a ground station running? (--via URL)") from None
    station.vehicle_link = lst
    try:
        end = time.monotonic() + args.wait
        while args.vehicle not in lst.addr and time.monotonic() < end:
            await asyncio.sleep(0.05)
        if args.vehicle not in lst.addr:
            raise SystemExit(f"flockctl: error: vehicle {args.vehicle} not heard on udp {args.mavlink_port} "
                             f"within {args.wait:g} s")
        try:
            rec = station.vehicle_command(args.action, args.vehicle)
        except CommandError as exc:
            raise SystemExit(f"flockctl: error: {exc}") from None
        end = time.monotonic() + VEHICLE_ATTEMPTS * VEHICLE_RETRY_S + 1.0
        while rec.state in ("pending", "in progress") and time.monotonic() < end:
            await asyncio.sleep(0.05)
        return _print_vehicle_record(rec.as_dict(), f"on udp {args.mavlink_port}")
    finally:
        await station.__aexit__(None, None, None)
        transport.close()


# ---------------------------------------------------------------------------------- own session


async def _gcs(cfg, args) -> int:
    import asyncio
    from flockctl.security import bus_options
    from flockctl.gcs.delivery import deliver
    from flockctl.transport import AgentState, Command, CommandKind, StartEpoch, ZenohBus, new_command_id

    async with ZenohBus(cfg.swarm.name, None, cfg.swarm.datum, config=cfg.zenoh, dims=3,
                        **bus_options(cfg, ground_station=True)) as bus:
        if args.action == "status":
            from flockctl.gcs.monitor import Monitor, MonitorParams
            from flockctl.gcs.telemetry import VehicleListener, open_listener

            # the vehicles on the MAVLink port too, when it is free (no station holds it):
            # this listener is new, so a vehicle whose agent it never heard is "no agent"
            monitor = Monitor(MonitorParams.from_config(cfg))
            transport = None
            if args.mavlink_port:
                lst = VehicleListener(cfg.swarm.datum, lambda s, i: monitor.on_vehicle(s, i, time.time()))
                try:
                    transport = await open_listener("0.0.0.0", args.mavlink_port, lst)
                except OSError:
                    transport = None
            seen: dict[int, AgentState] = {}
            end = time.monotonic() + args.wait
            try:
                while time.monotonic() < end:
                    for ev in bus.poll_events():
                        if isinstance(ev, AgentState):
                            seen[ev.agent_id] = ev
                        monitor.on_event(ev, time.time())
                    await asyncio.sleep(0.1)
            finally:
                if transport is not None:
                    transport.close()
            epoch = await bus.query_epoch(timeout_s=1.0)
            monitor.tick(time.time())
            print(f"swarm {cfg.swarm.name}: {len(seen)} agents heard, members {sorted(bus.members())}, "
                  f"epoch {epoch.epoch_id if epoch else '-'}")
            for i, st in sorted(seen.items()):
                p = ", ".join(f"{x:7.1f}" for x in st.pos_enu_m)
                print(f"  agent {i:3d}  {st.lifecycle.name:9s}  pos ENU [{p}] m")
            for v in monitor.snapshot()["vehicles"]:
                print(vehicle_line(v))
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
            heard: set[int] = set()

            def live() -> set[int]:  # the agents this bus has heard so far (a command to all)
                for ev in bus.poll_events():
                    if isinstance(ev, AgentState):
                        heard.add(ev.agent_id)
                return heard | set(bus.members())

            # re-sent until every target acknowledged (gcs/delivery.py); agents de-duplicate
            left = (await deliver(bus, [cmd], live, timeout_s=CLI_ACK_WAIT_S))[cmd.command_id]
            to = "all" if target is None else f"agent {target}"
            acked = sorted(bus.acked_by(cmd.command_id))
            if left or not acked:
                why = f"no acknowledgement from {sorted(left)}" if left else "no agent heard on the bus"
                print(f"sent {kind.name} to {to}: acknowledged by {acked or 'none'}; {why} "
                      f"after {CLI_ACK_WAIT_S:.0f} s", file=sys.stderr)
                return 1
            print(f"sent {kind.name} to {to}: acknowledged by {len(acked)} agent(s) {acked}")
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
    p.add_argument("--vehicle", type=int, metavar="SYSID",
                   help="land/rtl: that vehicle's autopilot itself, over MAVLink (its system id: agent i "
                        "flies system i + 1), not its agent: a LOST vehicle's only way down")
    g = p.add_argument_group("serve")
    g.add_argument("--bind", default=DEFAULT_BIND, metavar="[HOST:]PORT",
                   help=f"web monitor address (default {DEFAULT_BIND}; another interface needs the token)")
    g.add_argument("--router", action="append", metavar="ENDPOINT",
                   help="also be the swarm's Zenoh router, listening here, e.g. tcp/0.0.0.0:7447")
    g.add_argument("--mavlink-port", type=int, default=14550,
                   help="hear the vehicles' own telemetry (PX4 GCS link) on this UDP port and "
                        "command them there (0 = off)")
    g.add_argument("--low-battery", type=_percent, default=25.0, metavar="PCT",
                   help="alert on a vehicle whose autopilot reports this much charge or less "
                        "(default 25; PX4 itself warns at BAT_LOW_THR, 15)")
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
