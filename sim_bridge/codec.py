"""MAVLink 2 codec for one link: pymavlink's generated ``common`` dialect used as a codec only.

pymavlink's per-message ``pack`` computes the X.25 CRC in pure Python, which is too slow for
hundreds of telemetry messages per vehicle per second. :class:`LinkCodec.pack_fast` builds the
same bytes from the dialect's own struct layout and ``crc_extra``, with the CRC done in C
(``binascii.crc_hqx`` on bit-reversed bytes == CRC-16/MCRF4XX). A test pins both paths to
identical bytes. When signing is on, every message goes through pymavlink (which signs).

Receiving, :meth:`LinkCodec.decode` takes a datagram of whole, unsigned MAVLink 2 frames of
array- and string-free messages (an agent's setpoints, heartbeats, commands) without pymavlink's
byte-by-byte parser: the same message objects, built from the same bytes, with pymavlink's
parser state and counters updated as it would. Anything else (a partial or bad frame, a signed
link, MAVLink 1, junk) goes through pymavlink as before; a test pins both paths together.
"""

from __future__ import annotations

import binascii
import hashlib
import logging
import os
import re
import struct
import time
from collections.abc import Callable, Iterable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink2

log = logging.getLogger(__name__)

__all__ = ["UNSIGNED_EXEMPT_MSGIDS", "LinkCodec", "crc_mcrf4xx", "mavlink2", "numpy_dtype"]

_REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))
_HDR = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SIG = struct.Struct("<BQ")
_EXTRA: dict[int, bytes] = {}
# crc_hqx result r (bit-reflected domain) -> little-endian CRC bytes: low byte = rev8(r >> 8)
_CRC_REV = [bytes((_REV8[b],)) for b in range(256)]

# PX4 accepts these unsigned even when signing is required (mavlink_sign_control.cpp).
UNSIGNED_EXEMPT_MSGIDS = frozenset({109, 246, 247})

_V2_MAGIC = 0xFD
_V2_FRAME_MIN = 12  # header 10 + CRC 2: pymavlink's expected_length between v2 frames
_RX_LAYOUTS: dict[int, tuple[Any, struct.Struct, int, tuple[int, ...], int] | None] = {}


def _rx_layout(msgid: int) -> tuple[Any, struct.Struct, int, tuple[int, ...], int] | None:
    """(class, unpacker, payload size, field order, crc_extra) of a message the fast receive
    path decodes (numeric fields only, no arrays or strings), None if pymavlink must."""
    if msgid in _RX_LAYOUTS:
        return _RX_LAYOUTS[msgid]
    cls = mavlink2.mavlink_map.get(msgid)
    spec = None
    if cls is not None:
        fmt = cls.unpacker.format
        fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        if sum(cls.lengths) == len(cls.lengths) and not re.search(r"[csp\d]", fmt.lstrip("<")):
            spec = (cls, cls.unpacker, cls.unpacker.size, tuple(cls.orders), cls.crc_extra)
    _RX_LAYOUTS[msgid] = spec
    return spec


def crc_mcrf4xx(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25) computed in C via a bit-reflection identity."""
    r = binascii.crc_hqx(data.translate(_REV8), _rev16(crc))
    return _rev16(r)


def _rev16(x: int) -> int:
    return (_REV8[x & 0xFF] << 8) | _REV8[x >> 8]


class LinkCodec:
    """One MAVLink 2 protocol state (sequence numbers, signing) per link, as PX4 keeps."""

    def __init__(
        self,
        sysid: int,
        compid: int = 1,
        signing_key: bytes | None = None,
        accept_unsigned: Callable[[int], bool] | None = None,
        link_id: int = 0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.sysid = sysid
        self.compid = compid
        self.rx_bad = 0
        self._clock = clock
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("MAVLink signing key must be 32 bytes")
            self.mav.signing.secret_key = bytes(signing_key)
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id & 0xFF
            # 10 us units since 2015-01-01, as pymavlink/PX4 expect (replay protection)
            self.mav.signing.timestamp = int((time.time() - 1420070400.0) * 1e5)
            policy = accept_unsigned or (lambda _msgid: True)
            self.mav.signing.allow_unsigned_callback = lambda _mav, msgid: bool(
                policy(msgid) or msgid in UNSIGNED_EXEMPT_MSGIDS
            )

    @property
    def signing(self) -> bool:
        return self.mav.signing.sign_outgoing

    def _clock_timestamp(self) -> None:
        """The signing timestamp follows the clock (MAVLink 2 signing: the current time in
        10 us units since 2015-01-01 where the system has one, else last + 1 per message, as
        PX4 does). Incrementing by one per message alone fell behind real time by ~1 s per
        second at telemetry rates, and a client that connected later (a restarted agent)
        refused every frame as more than a minute old (pymavlink's replay check)."""
        now = int((self._clock() - 1420070400.0) * 1e5)
        if now > self.mav.signing.timestamp:
            self.mav.signing.timestamp = now

    def pack(self, msg: Any) -> bytes:
        """Encode a pymavlink message object (slow path; signs when configured)."""
        if self.mav.signing.sign_outgoing:
            self._clock_timestamp()
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def pack_fast(self, cls: Any, values: Iterable[Any]) -> bytes:
        """Encode message class ``cls`` from values in ``cls.ordered_fieldnames`` order."""
        return self.frame(cls, cls.unpacker.pack(*values))

    def frame(self, cls: Any, payload: bytes) -> bytes:
        """Frame (header, CRC, optional signature) an already packed full-length payload."""
        payload = payload.rstrip(b"\x00") or b"\x00"  # MAVLink 2 trailing-zero truncation
        plen = len(payload)
        seq = self.mav.seq
        self.mav.seq = (seq + 1) & 0xFF
        signing = self.mav.signing
        flags = 1 if signing.sign_outgoing else 0
        msgid = cls.id
        hdr = _HDR.pack(
            0xFD, plen, flags, 0, seq, self.sysid, self.compid, msgid & 0xFFFF, msgid >> 16
        )
        extra = _EXTRA.get(msgid)
        if extra is None:
            extra = _EXTRA[msgid] = bytes((cls.crc_extra,))
        body = hdr + payload
        crc = binascii.crc_hqx(memoryview((body + extra).translate(_REV8))[1:], 0xFFFF)
        frame = body + _CRC_REV[crc >> 8] + _CRC_REV[crc & 0xFF]
        if not flags:
            return frame
        self._clock_timestamp()
        frame += _SIG.pack(signing.link_id, signing.timestamp)[:7]
        signing.timestamp += 1
        return frame + hashlib.sha256(signing.secret_key + frame).digest()[:6]

    def decode(self, data: bytes) -> list[Any]:
        """Parse one datagram into messages; bad CRC, bad signature, junk are dropped."""
        fast = self._decode_fast(data)
        if fast is not None:
            return fast
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink raises on some malformed input even when robust
            log.debug("undecodable datagram dropped (%d bytes)", len(data))
            self.rx_bad += 1
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            return []
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.rx_bad += 1
                continue
            good.append(m)
        return good

    def _decode_fast(self, data: bytes) -> list[Any] | None:
        """The messages pymavlink's ``parse_buffer`` would return for ``data``, or None.

        Only when the parser holds no partial frame, the link does not verify signatures, no
        callback is set, and ``data`` is a sequence of complete unsigned MAVLink 2 frames with
        valid CRCs of messages :func:`_rx_layout` knows (else None: nothing was changed, and the
        caller runs pymavlink). The parser's state and counters end as pymavlink leaves them.
        """
        mav = self.mav
        if mav.buf_index or mav.buf or mav.signing.secret_key is not None or mav.callback:
            return None
        n = len(data)
        k = 0
        frames = []
        while k < n:
            if n - k < _V2_FRAME_MIN or data[k] != _V2_MAGIC or data[k + 2]:
                return None  # MAVLink 1, junk, a partial or signed frame, unknown flags
            end = k + _V2_FRAME_MIN + data[k + 1]
            if end > n:
                return None
            msgid = data[k + 7] | data[k + 8] << 8 | data[k + 9] << 16
            spec = _RX_LAYOUTS[msgid] if msgid in _RX_LAYOUTS else _rx_layout(msgid)
            if spec is None:
                return None
            crc = data[end - 2] | data[end - 1] << 8
            if crc_mcrf4xx(data[k + 1 : end - 2] + bytes((spec[4],))) != crc:
                return None  # pymavlink decides (BAD_DATA, or accepted under MAV_IGNORE_CRC)
            frames.append((k, end, msgid, crc, spec))
            k = end
        if not frames:
            return None
        out = []
        try:
            for k, end, msgid, crc, (cls, unpacker, size, orders, _extra) in frames:
                msgbuf = bytearray(data[k:end])
                payload = data[k + 10 : end - 2]
                if len(payload) < size:
                    payload += bytes(size - len(payload))  # MAVLink 2 trailing-zero truncation
                t = unpacker.unpack(payload[:size])
                m = cls(*[t[o] for o in orders])
                m._signed = False
                m._msgbuf = msgbuf
                m._payload = msgbuf[6:-2]  # sic: pymavlink's offset
                m._crc = crc
                m._header = mavlink2.MAVLink_header(
                    msgid, 0, data[k + 3], data[k + 1], data[k + 4], data[k + 5], data[k + 6]
                )
                out.append(m)
        except Exception:  # noqa: BLE001 - never expected; pymavlink then decides, as before
            return None
        mav.total_bytes_received += n
        mav.total_packets_received += len(out)
        mav.have_prefix_error = False
        mav.expected_length = _V2_FRAME_MIN
        return out


_NP_CODES = {
    "I": "<u4",
    "i": "<i4",
    "H": "<u2",
    "h": "<i2",
    "B": "u1",
    "b": "i1",
    "f": "<f4",
    "d": "<f8",
    "Q": "<u8",
    "q": "<i8",
    "c": "S1",
}
_DTYPES: dict[int, Any] = {}


def numpy_dtype(cls: Any) -> Any:
    """A packed numpy structured dtype with the wire layout of message class ``cls``.

    ``arr.tobytes()`` of such an array is the concatenation of full-length payloads, which
    :meth:`LinkCodec.frame` truncates and frames: this is how the bridge packs one stream for
    all vehicles at once. Field names are ``cls.ordered_fieldnames``.
    """
    dt = _DTYPES.get(cls.id)
    if dt is not None:
        return dt
    import numpy as np

    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    tokens = re.findall(r"(\d*)([a-zA-Z])", fmt.lstrip("<"))
    if len(tokens) != len(cls.ordered_fieldnames):
        raise ValueError(f"cannot map {cls.msgname} format {fmt!r} to its fields")
    fields = []
    for name, (count, code) in zip(cls.ordered_fieldnames, tokens):
        n = int(count) if count else 1
        if code == "s":
            fields.append((name, f"S{n}"))
        elif n > 1:
            fields.append((name, _NP_CODES[code], (n,)))
        else:
            fields.append((name, _NP_CODES[code]))
    dt = np.dtype(fields)
    if dt.itemsize != cls.unpacker.size:
        raise ValueError(
            f"{cls.msgname}: numpy layout {dt.itemsize} B != wire {cls.unpacker.size} B"
        )
    _DTYPES[cls.id] = dt
    return dt
