"""The one exception tree of flockctl.

    FlockctlError
    ├── ConfigError          a configuration file or value is invalid (names key and file)
    ├── ParameterError       a model/simulation parameter is out of range (names the parameter)
    ├── PayloadError         a message from the bus could not be decoded or validated
    ├── FrameError           a position is in another datum/frame than the swarm's
    ├── LinkError            the autopilot link failed (connect, timeout, lost)
    │   └── CommandRejected  the autopilot refused a command (carries the MAVLink result)
    └── BusError             the neighbour bus (Zenoh) failed

Code on the flight path does not raise these into the control loop: it returns a verdict.
They are raised at the edges (config loading, CLI, adapters' connect).
"""

from __future__ import annotations


class FlockctlError(Exception):
    """Base of every flockctl error."""


class ConfigError(FlockctlError, ValueError):
    """Invalid configuration. ``key`` and ``file`` say where."""

    def __init__(self, message: str, *, key: str | None = None, file: str | None = None):
        self.key = key
        self.file = file
        where = []
        if file:
            where.append(str(file))
        if key:
            where.append(f"key '{key}'")
        prefix = (": ".join(where) + ": ") if where else ""
        super().__init__(prefix + message)


class ParameterError(FlockctlError, ValueError):
    """A parameter is out of range. ``name`` is the parameter's name."""

    def __init__(self, name: str, message: str):
        self.name = name
        super().__init__(f"parameter '{name}': {message}")


class PayloadError(FlockctlError, ValueError):
    """A bus payload failed to decode or validate."""


class FrameError(FlockctlError, ValueError):
    """A position arrived in a frame/datum other than the swarm's."""


class LinkError(FlockctlError):
    """The autopilot link failed."""


class CommandRejected(LinkError):
    """The autopilot answered a command with a non-accepted result."""

    def __init__(self, command: int | str, result: int | str, message: str = ""):
        self.command = command
        self.result = result
        super().__init__(f"command {command} rejected (result {result}){': ' + message if message else ''}")


class BusError(FlockctlError):
    """The neighbour bus failed."""
