"""ZenohConfig: the Zenoh session settings of a bus, validated once (no zenoh import here).

Topologies (see docs/zenoh.md):
    ZenohConfig()                                   peer, multicast scouting (one LAN)
    ZenohConfig(multicast_scouting=False,
                listen=("tcp/0.0.0.0:7447",),
                connect=("tcp/10.0.0.2:7447",))     peer, explicit unicast (isolated Wi-Fi, mesh)
    ZenohConfig(mode="client",
                connect=("tcp/10.0.0.1:7447",))     client of a zenohd / router
    ZenohConfig(mode="router", listen=(...,))        this process is a router (ground station)
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Literal

from flockctl.errors import ConfigError

__all__ = ["MAX_MESSAGE_BYTES", "ZenohConfig", "size_filter"]

#: Received Zenoh messages above this size are dropped by Zenoh (ZenohConfig.max_message_bytes):
#: over 3x the largest payload of the swarm (a full digest plus its trailer, ~20 kB).
MAX_MESSAGE_BYTES = 65_536


def size_filter(limit: int) -> list[dict[str, Any]]:
    """Zenoh's ``low_pass_filter`` setting that drops every received message above ``limit``."""
    return [{"id": "flockctl-size", "flows": ["ingress"], "messages": ["put", "delete", "query", "reply"],
             "key_exprs": ["**"], "size_limit": int(limit)}]

Mode = Literal["peer", "client", "router"]
_MODES = ("peer", "client", "router")
# A Zenoh locator: "<protocol>/<address>", optionally "#<metadata>" (e.g. "tcp/10.0.0.2:7447").
_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/[^\s/][^\s]*$")


@dataclass(frozen=True, slots=True)
class ZenohConfig:
    """Zenoh session settings of a bus.

    Attributes:
        mode: "peer" (default), "client" (all traffic through a router) or "router".
        connect: endpoints to connect to, e.g. ("tcp/192.168.1.10:7447",).
        listen: endpoints to listen on; empty = Zenoh's default (peer/router: any port).
        multicast_scouting: discover peers/routers by UDP multicast (breaks on isolated Wi-Fi).
        gossip_scouting: learn further peers from the ones already connected.
        multicast_interface: interface for multicast scouting ("auto" = Zenoh's choice).
        lease_ms: transport lease; a vanished peer is detected within about this time.
        open_timeout_s: bound on opening the session.
        close_timeout_s: bound on closing the session (never hang at exit).
        tls_root_ca_certificate: the swarm CA (PEM) that TLS peers' certificates must chain to;
            set, TLS links are mutually authenticated (``flockctl keys init`` writes
            ``keys/tls/ca.pem`` and one certificate per identity; docs/security.md).
        tls_certificate / tls_private_key: this identity's certificate and key (PEM), used both
            to connect and to listen on ``tls/...`` endpoints.
        max_message_bytes: a received put, delete, query or reply larger than this is dropped
            by Zenoh's own ingress filter (``low_pass_filter``), before any copy reaches Python
            and, on a router, before it is forwarded to any agent. A payload of the swarm is at
            most a digest (~20 kB). 0: no filter. Measured (docs/security.md, "Floods"): Zenoh
            keeps ~20 MB of a link's receive memory after large messages crossed it, whether or
            not anything subscribed; the router's filter keeps them off the agents' links.
    """

    mode: Mode = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = True
    gossip_scouting: bool = True
    multicast_interface: str = "auto"
    lease_ms: int = 10_000
    open_timeout_s: float = 10.0
    close_timeout_s: float = 3.0
    tls_root_ca_certificate: str = ""
    tls_certificate: str = ""
    tls_private_key: str = ""
    max_message_bytes: int = MAX_MESSAGE_BYTES

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise ConfigError(f"mode must be one of {_MODES}, got {self.mode!r}", key="mode")
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if isinstance(value, str):
                value = (value,)
            try:
                value = tuple(value)
            except TypeError:
                raise ConfigError(f"must be a list of endpoints, got {value!r}", key=name) from None
            for ep in value:
                if not isinstance(ep, str) or not _ENDPOINT.match(ep):
                    raise ConfigError(
                        f"endpoint {ep!r} is not '<protocol>/<address>' (e.g. 'tcp/10.0.0.2:7447')",
                        key=name,
                    )
            object.__setattr__(self, name, value)
        for name in ("multicast_scouting", "gossip_scouting"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"must be true or false, got {getattr(self, name)!r}", key=name)
        if not isinstance(self.multicast_interface, str) or not self.multicast_interface:
            raise ConfigError("must be an interface name or 'auto'", key="multicast_interface")
        if isinstance(self.lease_ms, bool) or not isinstance(self.lease_ms, int) or not (
            100 <= self.lease_ms <= 600_000
        ):
            raise ConfigError(f"must be an integer in [100, 600000], got {self.lease_ms!r}", key="lease_ms")
        if isinstance(self.max_message_bytes, bool) or not isinstance(self.max_message_bytes, int) or not (
            self.max_message_bytes == 0 or 32_768 <= self.max_message_bytes <= 1 << 30
        ):
            raise ConfigError(f"must be 0 (no filter) or an integer in [32768, 2^30], got "
                              f"{self.max_message_bytes!r}", key="max_message_bytes")
        for name in ("open_timeout_s", "close_timeout_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < v <= 600.0:
                raise ConfigError(f"must be a number of seconds in (0, 600], got {v!r}", key=name)
        for name in ("tls_root_ca_certificate", "tls_certificate", "tls_private_key"):
            if not isinstance(getattr(self, name), str):
                raise ConfigError(f"must be a file path, got {getattr(self, name)!r}", key=name)
        if bool(self.tls_certificate) != bool(self.tls_private_key):
            raise ConfigError("give both tls_certificate and tls_private_key, or neither",
                              key="tls_private_key" if self.tls_certificate else "tls_certificate")
        if self.tls_certificate and not self.tls_root_ca_certificate:
            raise ConfigError("a TLS identity needs the swarm CA (mutual authentication)",
                              key="tls_root_ca_certificate")
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            raise ConfigError(
                "client mode needs a router: give 'connect' endpoints or enable multicast_scouting",
                key="connect",
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, file: str | None = None,
                     prefix: str = "zenoh") -> ZenohConfig:
        """Build from a TOML table (e.g. ``[zenoh]``); errors name ``prefix.key`` and ``file``."""
        if not isinstance(data, Mapping):
            raise ConfigError("must be a table", key=prefix, file=file)
        known = {f.name for f in fields(cls)}
        for key in data:
            if key not in known:
                raise ConfigError(f"unknown key (known: {sorted(known)})", key=f"{prefix}.{key}", file=file)
        try:
            return cls(**dict(data))
        except ConfigError as exc:
            raise ConfigError(str(exc).split(": ", 1)[-1], key=f"{prefix}.{exc.key}", file=file) from None
        except TypeError as exc:
            raise ConfigError(str(exc), key=prefix, file=file) from None

    def json5_items(self) -> list[tuple[str, str]]:
        """(key, JSON value) pairs for ``zenoh.Config.insert_json5``, in order."""
        items = [
            ("mode", json.dumps(self.mode)),
            ("scouting/multicast/enabled", json.dumps(self.multicast_scouting)),
            ("scouting/multicast/interface", json.dumps(self.multicast_interface)),
            ("scouting/gossip/enabled", json.dumps(self.gossip_scouting)),
            ("transport/link/tx/lease", json.dumps(self.lease_ms)),
            ("connect/endpoints", json.dumps(list(self.connect))),
        ]
        if self.max_message_bytes:
            items.append(("low_pass_filter", json.dumps(size_filter(self.max_message_bytes))))
        if self.listen:
            items.append(("listen/endpoints", json.dumps(list(self.listen))))
        if self.tls_root_ca_certificate:
            items.append(("transport/link/tls/root_ca_certificate", json.dumps(self.tls_root_ca_certificate)))
        if self.tls_certificate:
            for k, v in (("connect_certificate", self.tls_certificate),
                         ("connect_private_key", self.tls_private_key),
                         ("listen_certificate", self.tls_certificate),
                         ("listen_private_key", self.tls_private_key)):
                items.append((f"transport/link/tls/{k}", json.dumps(v)))
            items.append(("transport/link/tls/enable_mtls", "true"))
        return items
