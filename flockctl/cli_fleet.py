"""CLI commands of the flying side.

    flockctl agent --id ID [--config FILE] [--mavlink URL] [--link pymavlink|mavsdk]
    flockctl swarm [--vehicles N] [--config FILE] [--duration S] [--out DIR] [--link ...]

The ground station's commands (``flockctl gcs ...``, ``flockctl replay``) are in flockctl/gcs/cli.py.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
from pathlib import Path

log = logging.getLogger("flockctl")


def _vec2(text: str) -> tuple[float, float]:
    try:
        vx, vy = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError("expected two numbers: VX,VY (m/s) or E,N (m), east and north") from None
    return vx, vy


def _zenoh_overrides(cfg, args):
    """Apply --zenoh-* command line overrides to the config's ZenohConfig."""
    from dataclasses import replace

    z = cfg.zenoh
    changes = {}
    if getattr(args, "zenoh_mode", None):
        changes["mode"] = args.zenoh_mode
    if getattr(args, "zenoh_connect", None):
        changes["connect"] = tuple(args.zenoh_connect)
    if getattr(args, "zenoh_listen", None):
        changes["listen"] = tuple(args.zenoh_listen)
    if getattr(args, "no_multicast", False):
        changes["multicast_scouting"] = False
    return cfg.with_(zenoh=replace(z, **changes)) if changes else cfg


def _add_zenoh_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh-mode", choices=["peer", "client", "router"])
    p.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.1:7447 (repeatable)")
    p.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT")
    p.add_argument("--no-multicast", action="store_true", help="disable Zenoh multicast scouting")


# ---------------------------------------------------------------------------------- agent


def cmd_agent(args: argparse.Namespace) -> int:
    from flockctl.agent import load_agent_config

    cfg = load_agent_config(args.config, law=args.law, record_dir=args.record_dir,
                            state_dir=args.state_dir)
    cfg = _zenoh_overrides(cfg, args)
    return asyncio.run(_run_agent(args.id, cfg, args.mavlink, args.link,
                                  "digest" if args.zenoh_digest else "direct"))


async def _run_agent(agent_id: int, cfg, url: str, kind: str, state_source: str = "direct") -> int:
    from flockctl.agent import Agent
    from flockctl.autopilot import open_link
    from flockctl.transport import ZenohBus

    task = asyncio.current_task()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, task.cancel)
    link = open_link(url, kind, options=cfg.link)
    bus = ZenohBus(cfg.swarm.name, agent_id, cfg.swarm.datum, config=cfg.zenoh, dims=3,
                   state_source=state_source)
    try:
        async with link, bus:
            agent = Agent(agent_id, cfg, link, bus)
            # SIGUSR1 / SIGUSR2: mute / unmute the agent's bus traffic (a lost network, for tests)
            loop.add_signal_handler(signal.SIGUSR1, agent.set_muted, True)
            loop.add_signal_handler(signal.SIGUSR2, agent.set_muted, False)
            code = await agent.run()
    except asyncio.CancelledError:
        log.warning("agent %d: stopped by signal", agent_id)
        return 130
    log.info("agent %d: exit %s", agent_id, code.name)
    return int(code)


# ---------------------------------------------------------------------------------- swarm


def cmd_swarm(args: argparse.Namespace) -> int:
    from flockctl.swarm import SwarmOptions, print_summary, run_swarm

    opts = SwarmOptions(
        vehicles=args.vehicles, reserve=args.reserve, duration_s=args.duration,
        out_dir=Path(args.out), link=args.link,
        config=args.config, law=args.law, migrate_m_s=args.migrate, goto_m=args.goto, seed=args.seed,
        faults=args.faults, plots=not args.no_plots, packet_loss=args.packet_loss,
        relay={"auto": None, "on": True, "off": False}[args.relay],
        monitor=args.monitor, record=not args.no_record, status=not args.no_status,
        bridges=args.bridges,
    )
    summary = asyncio.run(run_swarm(opts))
    print_summary(summary)
    return 0 if summary["ok"] else 1


def add_commands(sub: "argparse._SubParsersAction") -> None:
    """Register the flying-side subcommands on the ``flockctl`` parser."""
    p = sub.add_parser("agent", help="the onboard agent: fly one drone in the flock")
    p.add_argument("--id", type=int, required=True, help="agent id (0..65534), unique in the swarm")
    p.add_argument("--config", type=Path, help="swarm TOML (default: embedded defaults)")
    p.add_argument("--mavlink", default="udpin:0.0.0.0:14540",
                   help="autopilot URL: udpin:HOST:PORT, udpout:HOST:PORT, serial:/dev/ttyX:BAUD")
    p.add_argument("--link", choices=["pymavlink", "mavsdk"], default="pymavlink")
    p.add_argument("--law", choices=["field", "position", "nothreshold"],
                   help="flocking law (default: the config's, else field)")
    p.add_argument("--record-dir", help="write the flight record here")
    p.add_argument("--state-dir", help="where p(0) is persisted for restarts")
    p.add_argument("--zenoh-digest", action="store_true",
                   help="take neighbours' states from the router's relay digest (large swarms)")
    _add_zenoh_args(p)
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("swarm", help="SITL swarm: sim_bridge vehicles flown by real agent processes")
    p.add_argument("--vehicles", "-n", type=int, default=10)
    p.add_argument("--config", type=Path, help="swarm TOML (default: embedded defaults)")
    p.add_argument("--duration", type=float, default=100.0, help="flocking time, s (default 100)")
    p.add_argument("--out", default="out/swarm")
    p.add_argument("--link", choices=["pymavlink", "mavsdk"], default="pymavlink")
    p.add_argument("--law", choices=["field", "position", "nothreshold"])
    p.add_argument("--migrate", type=_vec2, help="migration velocity VX,VY (m/s, east, north)")
    p.add_argument("--goto", type=_vec2,
                   help="at t0, send GOTO E,N (m, ENU about the datum; the spawn is centred on 0,0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reserve", type=int, default=0, metavar="K",
                   help="K more vehicles on the ground (ids N..N+K-1), agents started by a join event")
    p.add_argument("--faults", help="fault file (TOML/JSON): sim_bridge's [[event]] tables and"
                   " agent-side [[agent_event]] tables (docs/agent.md)")
    p.add_argument("--packet-loss", type=float, default=0.0,
                   help="loss ratio on every MAVLink link, both ways (0..1)")
    p.add_argument("--bridges", type=int, default=1,
                   help="sim_bridge processes to split the vehicles over (--first-id ranges; "
                        "docs/sim_bridge.md)")
    p.add_argument("--relay", choices=["auto", "on", "off"], default="auto",
                   help="Zenoh state relay (one digest per 50 ms instead of N states): auto = N > 20")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--monitor", metavar="[HOST:]PORT",
                   help="serve the ground station's live page for the run (e.g. 8470: loopback)")
    p.add_argument("--no-record", action="store_true",
                   help="do not record the swarm traffic to <out>/recording.mcap")
    p.add_argument("--no-status", action="store_true", help="no live status on stderr while it runs")
    p.set_defaults(func=cmd_swarm)
