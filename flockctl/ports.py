"""Free loopback ports for a swarm's links, drawn where nothing else draws.

Binding port 0 asks the kernel for a port from its *ephemeral* range, the same range every
outgoing TCP connection and every unbound UDP socket draws its source port from. Such a port is
free the instant it is returned and may be some connection's source port a millisecond later, so
a listener told to bind it fails with "Address already in use" on a busy host (a Zenoh peer with
a dozen connections is enough). These helpers draw from below the ephemeral range instead, check
that the port binds, and never hand out the same port twice in one process.
"""

from __future__ import annotations

import contextlib
import random
import socket
import threading
from pathlib import Path

__all__ = ["free_tcp_port", "free_udp_ports"]

_LOWEST = 10000
_claimed: set[int] = set()
_lock = threading.Lock()
_rnd = random.Random()  # seeded from the OS: parallel processes draw apart


def _ephemeral_low() -> int:
    with contextlib.suppress(OSError, ValueError, IndexError):
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    return 32768


def _binds(kind: int, port: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a listener will
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _draw(count: int, kinds: tuple[int, ...]) -> int:
    hi = max(_ephemeral_low() - count, _LOWEST + count + 1)
    with _lock:
        for _ in range(500):
            base = _rnd.randrange(_LOWEST, hi)
            block = range(base, base + count)
            if _claimed.intersection(block):
                continue
            if all(_binds(k, p) for p in block for k in kinds):
                _claimed.update(block)
                return base
    raise RuntimeError(f"no block of {count} free loopback port(s) below {hi + count}")


def free_tcp_port() -> int:
    """A loopback TCP port that binds now, outside the ephemeral range, not handed out before."""
    return _draw(1, (socket.SOCK_STREAM,))


def free_udp_ports(count: int = 1) -> int:
    """The base ``p`` of ``count`` consecutive loopback UDP ports ``p .. p+count-1`` (as above)."""
    return _draw(count, (socket.SOCK_DGRAM,))
