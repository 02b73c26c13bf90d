"""Application-level integrity of bus payloads: a trailer that authenticates every message.

Who signs what:
    COMMAND, EPOCH          Ed25519 by the ground station (agents hold only its public key:
                            a compromised agent cannot command the swarm)
    STATE, INITIAL, DIGEST  HMAC-SHA256 (truncated to 128 bits) with the swarm key, shared by
                            the swarm's agents, relay and ground station

Why a per-swarm key for states and not a signature per agent: an agent verifies every
neighbour's state at 20 Hz, and a flood of forged states must be cheap to refuse. Measured on
this machine (``python benchmarks/bench_auth.py``): HMAC seal+check ~2 us per message, an
Ed25519 verification ~50-100 us, i.e. 10^4 forged states/s would cost a whole core with
signatures and ~2 % with the MAC. The price: whoever extracts the swarm key from one companion
computer can forge any agent's state (docs/security.md).

Wire (an optional trailer; header flags bit 2 says it is there, so the payload layout of
version 1 is unchanged and unauthenticated buses still read the message)::

    message bytes (flags bit 2 set) | tag | u8 key_id | f64 sent_unix_s | u8 scheme

    scheme 1  HMAC-SHA256/128 with the swarm key             tag 16 B (states, p(0), digests, acks)
    scheme 2  Ed25519 by the ground station                   tag 64 B (commands, epochs; read only)
    scheme 3  Ed25519 by the ground station, then the MAC      tag 64 + 16 B (what a ground station
              of the same bytes with the swarm key                        holding the swarm key sends)

The tag covers everything but itself (the message with the flag set, key id, time, scheme).
Scheme 3 is what keeps a flood of signed-looking commands from crowding out the ground
station's: the MAC (~3 us) is checked first, so a stranger's commands (no swarm key) never
reach the Ed25519 check (~110 us) nor its rate limit, and a verified payload seen again (a
replay, a peer's repeat) is known by its MAC and not verified again. With security on a bus
refuses scheme 2: every ground station holds the swarm key (``flockctl keys init``).
``sent_unix_s`` gives replay protection with the receiver's window (commands; states also carry
their own time stamp); a command id is delivered once within its de-duplication window, which
is longer than twice the time window.
"""

from __future__ import annotations

import collections
import hmac
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from flockctl import clock as _clock
from flockctl.errors import PayloadError

__all__ = [
    "AUTH_FLAG",
    "SCHEME_HMAC",
    "SCHEME_ED25519",
    "SCHEME_ED25519_MAC",
    "Authenticator",
    "AuthError",
    "Opened",
    "SIGNED_BY_GCS",
]

AUTH_FLAG: Final = 0x04  # header byte 2 (flags), bit 2
SCHEME_HMAC: Final = 1
SCHEME_ED25519: Final = 2
SCHEME_ED25519_MAC: Final = 3
_TAG_LEN = {SCHEME_HMAC: 16, SCHEME_ED25519: 64, SCHEME_ED25519_MAC: 80}
_GCS_SCHEMES = frozenset({SCHEME_ED25519, SCHEME_ED25519_MAC})
#: Ground-station payloads verified lately, by their MAC: not verified again (bounded).
_VERIFIED_MAX = 512
_FOOTER = struct.Struct("<BdB")  # key_id, sent_unix_s, scheme
#: Message kinds (payload kind byte) signed by the ground station: command 4, epoch 3.
SIGNED_BY_GCS: Final = frozenset({3, 4})
#: Most Ed25519 verifications per second (a flood of forged commands must not eat the CPU).
MAX_VERIFY_PER_S: Final = 200.0


class AuthError(PayloadError):
    """A payload failed authentication (missing, bad or unverifiable tag)."""

    auth = True  # the bus counts these as rejected for "auth"


@dataclass(frozen=True, slots=True)
class Opened:
    """A payload with its trailer removed: ``data`` is the plain message (flag cleared)."""

    data: bytes
    sent_unix_s: float | None  # None: the payload carried no trailer
    verified: bool  # the tag was checked against a key this bus holds


class _Bucket:
    """Token bucket, thread-safe: at most ``rate`` takes per second, bursts of ``rate``."""

    def __init__(self, rate: float, clock: Callable[[], float] = _clock.monotonic):
        self._rate = rate
        self._tokens = rate
        self._clock = clock
        self._last = clock()
        self._lock = threading.Lock()

    def take(self) -> bool:
        with self._lock:
            now = self._clock()
            self._tokens = min(self._rate, self._tokens + (now - self._last) * self._rate)
            self._last = now
            if self._tokens < 1.0:
                return False
            self._tokens -= 1.0
            return True


class Authenticator:
    """Seals outgoing payloads and opens incoming ones. Pure apart from the verify rate limit.

    Args:
        swarm_key: 32-byte secret of the swarm (MAC of states, p(0), digests), or None.
        gcs_public: the ground station's Ed25519 public key (verifies commands and epochs).
        gcs_private: the ground station's private key (only the ground station holds it).
        required: reject every payload without a valid trailer (security on). False: read
            trailers if present and verify what the held keys can, accept plain payloads.
        key_id: key generation number put in every trailer (rotation).
        clock: UNIX seconds (the time put in trailers).
        monotonic: monotonic seconds (the verify rate limit's).
    """

    def __init__(
        self,
        *,
        swarm_key: bytes | None = None,
        gcs_public: Ed25519PublicKey | None = None,
        gcs_private: Ed25519PrivateKey | None = None,
        required: bool = True,
        key_id: int = 0,
        clock: Callable[[], float] = _clock.now,
        monotonic: Callable[[], float] = _clock.monotonic,
    ) -> None:
        if swarm_key is not None and (not isinstance(swarm_key, bytes) or len(swarm_key) < 16):
            raise ValueError("swarm_key must be at least 16 bytes")
        if gcs_private is not None and gcs_public is None:
            gcs_public = gcs_private.public_key()
        if required and (swarm_key is None or gcs_public is None):
            raise ValueError("security on needs the swarm key and the ground station's public key")
        if not 0 <= key_id <= 255:
            raise ValueError("key_id must be 0..255")
        self._swarm_key = swarm_key
        self._gcs_public = gcs_public
        self._gcs_private = gcs_private
        self.required = required
        self._key_id = key_id
        self._clock = clock
        self._verify_budget = _Bucket(MAX_VERIFY_PER_S, monotonic)
        self._verified: collections.OrderedDict[bytes, None] = collections.OrderedDict()
        self._verified_lock = threading.Lock()

    @property
    def can_sign_commands(self) -> bool:
        return self._gcs_private is not None

    # ------------------------------------------------------------------ seal
    def seal(self, data: bytes) -> bytes:
        """Plain encoded message -> message with the trailer (unchanged if no key applies)."""
        kind = data[1]
        if kind in SIGNED_BY_GCS:
            if self._gcs_private is None:
                return data  # not ours to sign (an agent never sends commands or epochs)
            scheme = SCHEME_ED25519_MAC if self._swarm_key is not None else SCHEME_ED25519
        else:
            if self._swarm_key is None:
                return data
            scheme = SCHEME_HMAC
        head = bytes((data[0], data[1], data[2] | AUTH_FLAG)) + data[3:]
        footer = _FOOTER.pack(self._key_id, float(self._clock()), scheme)
        signed = head + footer
        if scheme == SCHEME_HMAC:
            tag = hmac.digest(self._swarm_key, signed, "sha256")[:16]  # type: ignore[arg-type]
        else:
            tag = self._gcs_private.sign(signed)  # type: ignore[union-attr]
            if scheme == SCHEME_ED25519_MAC:
                tag += hmac.digest(self._swarm_key, signed, "sha256")[:16]  # type: ignore[arg-type]
        return head + tag + footer

    def _seen_verified(self, mac: bytes) -> bool:
        with self._verified_lock:
            if mac in self._verified:
                self._verified.move_to_end(mac)
                return True
            return False

    def _mark_verified(self, mac: bytes) -> None:
        with self._verified_lock:
            self._verified[mac] = None
            while len(self._verified) > _VERIFIED_MAX:
                self._verified.popitem(last=False)

    def mac_refusal(self, data: bytes) -> str | None:
        """Why ``data`` fails this bus's swarm-key check, found without raising: no trailer
        (security on), or a MAC (scheme 1, or scheme 3's second tag) that is not the swarm
        key's; the text :meth:`open` would raise. None: it passes, or its fate is for
        :meth:`open` to decide (a malformed trailer, a signature).

        The receive path refuses a flood of forged payloads with it: an exception per refused
        payload, its traceback and frames, cost ~50 bytes of the process's memory each, for
        good, at 7,000 payloads/s under Zenoh (docs/security.md, "Floods")."""
        key = self._swarm_key
        if not self.required or key is None or len(data) < 3:
            return None
        if not data[2] & AUTH_FLAG:
            return "payload is not authenticated (security is on)"
        n = len(data)
        if n < _FOOTER.size + 12:
            return None
        _key_id, sent, scheme = _FOOTER.unpack_from(data, n - _FOOTER.size)
        if scheme == SCHEME_HMAC:
            tag_len = 16
        elif scheme == SCHEME_ED25519_MAC:
            tag_len = 80
        else:
            return None
        end = n - _FOOTER.size - tag_len
        if end < 12 or (scheme == SCHEME_HMAC) == (data[1] in SIGNED_BY_GCS) \
                or not sent == sent or abs(sent) > 1e10:
            return None
        mac = data[end + tag_len - 16:n - _FOOTER.size]
        if hmac.compare_digest(hmac.digest(key, data[:end] + data[n - _FOOTER.size:], "sha256")[:16], mac):
            return None
        if scheme == SCHEME_HMAC:
            return "bad MAC (not from a holder of the swarm key)"
        return "bad MAC on a ground-station payload (not from a holder of the swarm key)"

    # ------------------------------------------------------------------ open
    def open(self, data: bytes) -> Opened:
        """Strip and check the trailer. Raises AuthError (a PayloadError) on anything wrong."""
        return open_payload(data, self)


def open_payload(data: bytes, auth: Authenticator | None) -> Opened:
    """Strip and check a payload's trailer with ``auth`` (None: strip without verifying)."""
    if len(data) < 3 or not data[2] & AUTH_FLAG:
        if auth is not None and auth.required:
            raise AuthError("payload is not authenticated (security is on)")
        return Opened(data, None, False)
    n = len(data)
    if n < _FOOTER.size + 12:
        raise PayloadError("authenticated payload too short for its trailer")
    key_id, sent, scheme = _FOOTER.unpack_from(data, n - _FOOTER.size)
    tag_len = _TAG_LEN.get(scheme)
    if tag_len is None:
        raise PayloadError(f"unknown authentication scheme {scheme}")
    end = n - _FOOTER.size - tag_len
    if end < 12:
        raise PayloadError("authenticated payload too short for its tag")
    kind = data[1]
    gcs_kind = kind in SIGNED_BY_GCS
    if (scheme in _GCS_SCHEMES) != gcs_kind:
        raise PayloadError(f"scheme {scheme} is not the one of a kind-{kind} payload")
    if not sent == sent or abs(sent) > 1e10:  # NaN or absurd
        raise PayloadError("trailer time is not a valid UNIX time")
    msg = data[:end]
    plain = bytes((data[0], data[1], data[2] & ~AUTH_FLAG)) + data[3:end]
    if auth is None:
        return Opened(plain, sent, False)
    tag = data[end:n - _FOOTER.size]
    signed = msg + data[n - _FOOTER.size:]
    key = auth._swarm_key
    if scheme == SCHEME_HMAC:
        if key is None:
            if auth.required:
                raise AuthError("no swarm key to check this payload")
            return Opened(plain, sent, False)
        if not hmac.compare_digest(hmac.digest(key, signed, "sha256")[:16], tag):
            raise AuthError("bad MAC (not from a holder of the swarm key)")
        return Opened(plain, sent, True)
    pub = auth._gcs_public
    if pub is None:
        if auth.required:
            raise AuthError("no ground-station key to check this payload")
        return Opened(plain, sent, False)
    mac = None
    if scheme == SCHEME_ED25519_MAC:
        if key is not None:
            # the cheap check first: a stranger's volume never reaches the signature check
            mac = tag[64:]
            if not hmac.compare_digest(hmac.digest(key, signed, "sha256")[:16], mac):
                raise AuthError("bad MAC on a ground-station payload (not from a holder of the swarm key)")
            if auth._seen_verified(mac):
                return Opened(plain, sent, True)  # these very bytes were verified already
        tag = tag[:64]
    elif auth.required and key is not None:
        raise AuthError("ground-station payload without the swarm key's MAC (security is on)")
    if not auth._verify_budget.take():
        raise AuthError("signature checks over their rate limit (flood of signed payloads?)")
    try:
        pub.verify(tag, signed)
    except InvalidSignature:
        raise AuthError("bad signature (not from the ground station's key)") from None
    if mac is not None:
        auth._mark_verified(mac)
    return Opened(plain, sent, True)
