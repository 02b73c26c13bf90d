"""CLI commands of the flying side (``agent``, ``swarm``, ground station)."""

from __future__ import annotations

import argparse


def add_commands(sub: "argparse._SubParsersAction") -> None:
    """Register the flying-side subcommands on the ``flockctl`` parser."""
