"""Fuzz the MAVLink input paths: the agent's pymavlink link (plain and signing) and sim_bridge.

    python benchmarks/fuzz_mavlink.py [--n 100000] [--only link|bridge]

Datagrams of one to three frames of the messages each side handles (heartbeats, positions,
ACKs, parameters, status texts, commands, setpoints; plain and signed), mutated, or random
bytes. Never raises, never logs an error, never accepts a non-finite fix. The MAVSDK link's
input is parsed by mavsdk_server (C++), outside this project: not fuzzed here.
"""

from __future__ import annotations

import sys

from fuzz_run import run
from fuzz_targets import AgentLinkHarness, BridgeHarness, mavlink_datagrams

if __name__ == "__main__":
    sys.exit(run(__doc__, {
        "link": (mavlink_datagrams(), AgentLinkHarness, lambda h, d: h.feed(d)),
        "bridge": (mavlink_datagrams(), BridgeHarness, lambda h, d: h.feed(d)),
    }))
