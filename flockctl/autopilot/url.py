"""MAVLink connection URLs (pure).

Accepted forms (both adapters):

    udpin:HOST:PORT            listen on HOST:PORT, talk to whoever sends first (PX4's API link
                               sends to 14540+i: ``udpin:0.0.0.0:14540``)
    udpout:HOST:PORT           send to HOST:PORT from an ephemeral port (PX4 latches us)
    serial:/dev/ttyX[:BAUD]    serial device, 8N1 raw; BAUD default 57600

The MAVSDK spellings ``udpin://``, ``udpout://``, ``serial://`` and the deprecated ``udp://``
(= udpin) are accepted too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from flockctl.errors import ConfigError

__all__ = ["MavlinkUrl", "parse_url"]

DEFAULT_BAUD = 57600
_BAUDS = (
    9600,
    19200,
    38400,
    57600,
    115200,
    230400,
    460800,
    500000,
    576000,
    921600,
    1000000,
    1500000,
    2000000,
    3000000,
)


@dataclass(frozen=True, slots=True)
class MavlinkUrl:
    scheme: Literal["udpin", "udpout", "serial"]
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.scheme == "serial":
            return f"serial:{self.device}:{self.baud}"
        return f"{self.scheme}:{self.host}:{self.port}"

    def mavsdk(self) -> str:
        """The same endpoint in MAVSDK's URL syntax."""
        if self.scheme == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.scheme}://{self.host}:{self.port}"


def _bad(url: str, why: str) -> ConfigError:
    return ConfigError(
        f"bad MAVLink URL {url!r}: {why} (expected udpin:HOST:PORT, udpout:HOST:PORT or serial:/dev/ttyX:BAUD)",
        key="mavlink",
    )


def parse_url(url: str) -> MavlinkUrl:
    """Parse a MAVLink URL; raises ConfigError (key 'mavlink') naming what is wrong."""
    if not isinstance(url, str) or not url.strip():
        raise _bad(str(url), "empty")
    u = url.strip()
    scheme, sep, rest = u.partition(":")
    if not sep:
        raise _bad(url, "no scheme")
    scheme = scheme.lower()
    rest = rest.removeprefix("//")
    if scheme == "udp":
        scheme = "udpin"
    if scheme in ("udpin", "udpout"):
        host, sep, port_s = rest.rpartition(":")
        if not sep:
            raise _bad(url, "missing :PORT")
        host = host.strip("[]")
        if not host:
            if scheme == "udpout":
                raise _bad(url, "udpout needs a host")
            host = "0.0.0.0"
        try:
            port = int(port_s)
        except ValueError:
            raise _bad(url, f"port {port_s!r} is not an integer") from None
        if not (0 if scheme == "udpin" else 1) <= port <= 65535:  # udpin port 0 = any free port
            raise _bad(url, f"port {port} out of range 1..65535")
        if any(c.isspace() or c in "/@" for c in host):
            raise _bad(url, f"bad host {host!r}")
        return MavlinkUrl(scheme, host=host, port=port)  # type: ignore[arg-type]
    if scheme == "serial":
        if rest.startswith("//"):
            rest = rest[1:]
        dev, sep, baud_s = rest.rpartition(":")
        if not sep:
            dev, baud = rest, DEFAULT_BAUD
        else:
            try:
                baud = int(baud_s)
            except ValueError:
                raise _bad(url, f"baud {baud_s!r} is not an integer") from None
        if not dev.startswith("/"):
            raise _bad(url, f"serial device {dev!r} must be an absolute path")
        if baud not in _BAUDS:
            raise _bad(url, f"unsupported baud {baud} (one of {', '.join(map(str, _BAUDS))})")
        return MavlinkUrl("serial", device=dev, baud=baud)
    raise _bad(url, f"unknown scheme {scheme!r}")
