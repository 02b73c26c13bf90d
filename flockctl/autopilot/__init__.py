"""The autopilot link: one port (:class:`AutopilotLink`), two adapters.

    from flockctl.autopilot import open_link, LinkOptions
    async with open_link("udpin:0.0.0.0:14540", "pymavlink") as link:
        await link.connect(timeout_s=10)
        ...

Adapters (registry ``ADAPTERS``): ``"pymavlink"`` (default; pymavlink as codec over our own
asyncio I/O) and ``"mavsdk"`` (MAVSDK 4.x native binding). pymavlink and mavsdk are imported
only when their adapter is used. See ``docs/autopilot.md``.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

from flockctl.errors import ConfigError

from .port import (
    DEFAULT_MESSAGE_RATES_HZ,
    AutopilotLink,
    FlightMode,
    HomePosition,
    LandedState,
    LinkOptions,
    SetpointVerdict,
    Telemetry,
    VelocitySetpoint,
    clamp_velocity_ned,
    decode_px4_custom_mode,
    px4_main_sub_mode,
)
from .url import MavlinkUrl, parse_url

__all__ = [
    "ADAPTERS",
    "DEFAULT_MESSAGE_RATES_HZ",
    "AutopilotLink",
    "FlightMode",
    "HomePosition",
    "LandedState",
    "LinkOptions",
    "MavlinkUrl",
    "SetpointVerdict",
    "Telemetry",
    "VelocitySetpoint",
    "clamp_velocity_ned",
    "decode_px4_custom_mode",
    "open_link",
    "parse_url",
    "px4_main_sub_mode",
]

# kind -> (module, class); imported lazily so that heavy libraries stay in their adapter.
ADAPTERS: dict[str, tuple[str, str]] = {
    "pymavlink": ("flockctl.autopilot.pymavlink_link", "PymavlinkLink"),
    "mavsdk": ("flockctl.autopilot.mavsdk_link", "MavsdkLink"),
}

_OPTION_FIELDS = {f.name for f in dataclasses.fields(LinkOptions)}


def open_link(
    url: str, kind: str = "pymavlink", *, options: LinkOptions | None = None, **opts: Any
) -> AutopilotLink:
    """Build an (unopened) AutopilotLink for ``url``; use it as ``async with``.

    ``opts`` are :class:`LinkOptions` fields (e.g. ``setpoint_rate_hz=20``) and/or
    adapter-specific keywords (pymavlink: ``signing_key``, ``accept_unsigned``). Raises
    ConfigError for an unknown kind, a bad URL or a bad option.
    """
    if kind not in ADAPTERS:
        raise ConfigError(
            f"unknown autopilot link {kind!r} (one of: {', '.join(ADAPTERS)})", key="link"
        )
    parsed = parse_url(url)
    link_opts = {k: v for k, v in opts.items() if k in _OPTION_FIELDS}
    extra = {k: v for k, v in opts.items() if k not in _OPTION_FIELDS}
    if options is not None and link_opts:
        options = dataclasses.replace(options, **link_opts)
    elif options is None:
        options = LinkOptions(**link_opts)
    module, cls_name = ADAPTERS[kind]
    cls = getattr(importlib.import_module(module), cls_name)
    try:
        return cls(parsed, options, **extra)
    except TypeError as e:
        raise ConfigError(f"bad option for the {kind} link: {e}", key="link") from None
