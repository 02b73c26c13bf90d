"""Byte transports for the pymavlink adapter, on asyncio's own I/O (no threads, no polling).

A transport delivers whole chunks to ``on_bytes(data, boundary)``; ``boundary`` is True when a
chunk is a complete datagram (UDP), so the parser can drop a partial frame at its end instead of
letting garbage swallow the next datagram. ``send(data)`` never blocks; it returns False when
there is nowhere to send yet (udpin before the partner is latched).

- ``udpin``: bind HOST:PORT; the partner is latched from the first datagram that carries a
  valid MAVLink frame from the target (the adapter calls :meth:`latch`), like PX4.
- ``udpout``: send to HOST:PORT from an ephemeral port; datagrams from other addresses are dropped.
- ``serial``: raw 8N1 via termios on a non-blocking fd with ``loop.add_reader`` (pyserial is not
  a dependency); writes that would block are queued and flushed with ``loop.add_writer``.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import socket
import termios
import tty
from collections.abc import Callable

from flockctl.errors import LinkError

from .url import MavlinkUrl

log = logging.getLogger(__name__)

OnBytes = Callable[[bytes, tuple | None, bool], None]


class Transport:
    """Base: ``open()``, ``send()``, ``close()``; calls ``on_bytes(data, addr, is_datagram)``."""

    description = "transport"
    sends_first = True  # may send before anything was received (udpout, serial)

    def __init__(self, on_bytes: OnBytes) -> None:
        self._on_bytes = on_bytes
        self.bytes_in = 0
        self.bytes_out = 0
        self.send_errors = 0

    async def open(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def send(self, data: bytes) -> bool:  # pragma: no cover - abstract
        raise NotImplementedError

    def latch(self, addr: tuple | None) -> None:
        """Record the peer a valid frame came from (UDP in only)."""

    @property
    def peer(self) -> tuple | None:
        return None

    def close(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


class _Udp(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr) -> None:
        self.owner._received(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable etc. (the vehicle is not there yet): not fatal.
        self.owner.send_errors += 1
        if self.owner.send_errors in (1, 10, 100) or self.owner.send_errors % 1000 == 0:
            log.debug(
                "%s: socket error %s (%d so far)",
                self.owner.description,
                exc,
                self.owner.send_errors,
            )


class UdpTransport(Transport):
    def __init__(self, url: MavlinkUrl, on_bytes: OnBytes) -> None:
        super().__init__(on_bytes)
        self.url = url
        self.description = str(url)
        self.sends_first = url.scheme == "udpout"
        self._transport: asyncio.DatagramTransport | None = None
        self._peer: tuple | None = None
        self._remote: tuple | None = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            if self.url.scheme == "udpin":
                self._transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Udp(self),
                    local_addr=(self.url.host, self.url.port),
                    family=socket.AF_INET,
                )
            else:
                infos = await loop.getaddrinfo(
                    self.url.host, self.url.port, family=socket.AF_INET, type=socket.SOCK_DGRAM
                )
                if not infos:
                    raise OSError(f"cannot resolve {self.url.host}")
                self._remote = infos[0][4]
                self._transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Udp(self), local_addr=("0.0.0.0", 0), family=socket.AF_INET
                )
                self._peer = self._remote
        except OSError as e:
            raise LinkError(f"{self.description}: cannot open UDP socket: {e}") from e

    @property
    def local_address(self) -> tuple | None:
        return None if self._transport is None else self._transport.get_extra_info("sockname")

    def _received(self, data: bytes, addr) -> None:
        if self._remote is not None and (addr[0], addr[1]) != (self._remote[0], self._remote[1]):
            return  # udpout: only the vehicle we send to
        self.bytes_in += len(data)
        self._on_bytes(data, addr, True)

    def latch(self, addr: tuple | None) -> None:
        if self.url.scheme == "udpin" and addr is not None and addr != self._peer:
            if self._peer is not None:
                log.info("%s: partner changed %s -> %s", self.description, self._peer, addr)
            else:
                log.info("%s: partner latched: %s:%s", self.description, addr[0], addr[1])
            self._peer = addr

    @property
    def peer(self) -> tuple | None:
        return self._peer

    def send(self, data: bytes) -> bool:
        if self._transport is None or self._peer is None or self._transport.is_closing():
            return False
        self._transport.sendto(data, self._peer)
        self.bytes_out += len(data)
        return True

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class SerialTransport(Transport):
    """Raw serial port on a non-blocking fd (also works on a pty)."""

    def __init__(self, url: MavlinkUrl, on_bytes: OnBytes) -> None:
        super().__init__(on_bytes)
        self.url = url
        self.description = str(url)
        self._fd: int | None = None
        self._out = bytearray()
        self._writer_on = False
        self.max_queue_bytes = 64 * 1024

    async def open(self) -> None:
        try:
            fd = os.open(self.url.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as e:
            raise LinkError(f"{self.description}: cannot open serial device: {e}") from e
        try:
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            speed = getattr(termios, f"B{self.url.baud}", None)
            if speed is None:
                raise LinkError(
                    f"{self.description}: baud {self.url.baud} not supported by this OS"
                )
            attrs[4] = attrs[5] = speed  # ispeed, ospeed
            attrs[2] |= termios.CLOCAL | termios.CREAD
            attrs[2] &= ~(termios.CSTOPB | termios.PARENB | getattr(termios, "CRTSCTS", 0))
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except termios.error as e:
            os.close(fd)
            raise LinkError(f"{self.description}: cannot configure serial device: {e}") from e
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        asyncio.get_running_loop().add_reader(fd, self._readable)

    def _readable(self) -> None:
        if self._fd is None:
            return
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as e:
            if e.errno == errno.EIO:  # pty peer closed: wait for it to reopen
                return
            log.warning("%s: read error: %s", self.description, e)
            return
        if data:
            self.bytes_in += len(data)
            self._on_bytes(data, None, False)

    def send(self, data: bytes) -> bool:
        if self._fd is None:
            return False
        if self._out:
            self._queue(data)
            return True
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError as e:
            self.send_errors += 1
            log.debug("%s: write error: %s", self.description, e)
            return False
        self.bytes_out += n
        if n < len(data):
            self._queue(data[n:])
        return True

    def _queue(self, data: bytes) -> None:
        if len(self._out) + len(data) > self.max_queue_bytes:
            self.send_errors += 1  # the port is slower than we write: drop, never grow unbounded
            return
        self._out += data
        if not self._writer_on and self._fd is not None:
            asyncio.get_running_loop().add_writer(self._fd, self._writable)
            self._writer_on = True

    def _writable(self) -> None:
        if self._fd is None:
            return
        try:
            n = os.write(self._fd, self._out)
        except BlockingIOError:
            return
        except OSError as e:
            self.send_errors += 1
            log.debug("%s: write error: %s", self.description, e)
            n = len(self._out)
        self.bytes_out += n
        del self._out[:n]
        if not self._out:
            asyncio.get_running_loop().remove_writer(self._fd)
            self._writer_on = False

    def close(self) -> None:
        if self._fd is None:
            return
        loop = asyncio.get_running_loop()
        loop.remove_reader(self._fd)
        if self._writer_on:
            loop.remove_writer(self._fd)
        os.close(self._fd)
        self._fd = None


def make_transport(url: MavlinkUrl, on_bytes: OnBytes) -> Transport:
    if url.scheme == "serial":
        return SerialTransport(url, on_bytes)
    return UdpTransport(url, on_bytes)
