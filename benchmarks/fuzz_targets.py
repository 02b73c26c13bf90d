"""Fuzz targets of every decoder that takes bytes from outside, with their hypothesis inputs.

Used by the benchmark-style runs (``benchmarks/fuzz_*.py``, >= 10^5 cases each) and by the
short CI pass (``tests/test_fuzz.py``). A target returns normally for any input; anything else
(an exception other than the decoder's documented error, an error logged by a handler that
should have refused the input quietly, an invalid message delivered) is a crash.

Inputs: valid payloads of every kind (plain and sealed), mutated byte-wise, truncated, extended,
spliced, or pure random bytes; random keys in and out of the key space; random TOML documents
built from the config's real section and key names; MAVLink 2 frames of the messages the links
handle, mutated.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
import tempfile
from pathlib import Path
from typing import Any

from hypothesis import strategies as st

from flockctl.errors import ConfigError, PayloadError
from flockctl.frames import Datum
from flockctl.transport import (
    AgentState,
    Codec,
    Command,
    CommandKind,
    InitialPosition,
    Lifecycle,
    StartEpoch,
    StateDigest,
)

DATUM = Datum(47.397742, 8.545594, 488.0)
CODECS = {d: Codec("alpha", DATUM.tag, d) for d in (2, 3)}


class Crash(AssertionError):
    """The target misbehaved on this input."""


# ---------------------------------------------------------------------------------- payloads


def _seed_messages(d: int) -> list[Any]:
    z = (0.0,) * d
    v = tuple(float(k + 1) for k in range(d))
    st_ = AgentState(agent_id=3, seq=7, t_s=1.8e9, pos_enu_m=v, lifecycle=Lifecycle.FLOCKING, ref_enu_m=z)
    return [
        st_,
        AgentState(agent_id=0, seq=0, t_s=0.0, pos_enu_m=z),
        InitialPosition(agent_id=9, epoch_id=1, pos0_enu_m=v),
        StartEpoch(epoch_id=2, t0_unix_s=1.8e9),
        StartEpoch(epoch_id=2, t0_unix_s=1.8e9, migration_vel_enu_m_s=v),
        Command(kind=CommandKind.KILL, command_id=1),
        Command(kind=CommandKind.MIGRATE, command_id=2, target=4, vel_enu_m_s=v),
        StateDigest(seq=1, states=(st_, AgentState(agent_id=5, seq=1, t_s=1.0, pos_enu_m=v))),
    ]


def _auths():
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from flockctl.security import Authenticator

    gcs = Ed25519PrivateKey.generate()
    key = bytes(range(32))
    sender = Authenticator(swarm_key=key, gcs_private=gcs, clock=lambda: 1.8e9)
    receiver = Authenticator(swarm_key=key, gcs_public=gcs.public_key(), clock=lambda: 1.8e9)
    receiver._verify_budget._rate = 1e12  # fuzz the checks, not the rate limit
    receiver._verify_budget._tokens = 1e12
    return sender, receiver


SENDER, RECEIVER = _auths()
SEEDS: list[bytes] = []
for _d, _c in CODECS.items():
    for _m in _seed_messages(_d):
        _b = _c.encode(_m)
        SEEDS += [_b, SENDER.seal(_b)]


@st.composite
def payloads(draw) -> bytes:
    """Mutated valid payloads of every kind (plain and sealed), or random bytes."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=300))
    buf = bytearray(draw(st.sampled_from(SEEDS)))
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.integers(0, 5))
        if op == 0 and buf:  # flip a byte
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] = draw(st.integers(0, 255))
        elif op == 1 and buf:  # truncate
            del buf[draw(st.integers(0, len(buf) - 1)):]
        elif op == 2:  # extend
            buf += draw(st.binary(max_size=40))
        elif op == 3 and len(buf) >= 8:  # a special float somewhere
            i = draw(st.integers(0, len(buf) - 8))
            x = draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -0.0, 1e10, 2.0**31]))
            buf[i:i + 8] = struct.pack("<d", x)
        elif op == 4 and len(buf) >= 4:  # a special float32
            i = draw(st.integers(0, len(buf) - 4))
            x = draw(st.sampled_from([math.nan, math.inf, 3.0e38, 99_999.0, -1e5]))
            buf[i:i + 4] = struct.pack("<f", x)
        elif op == 5 and buf:  # header fields: version, kind, flags, aux
            i = draw(st.integers(0, min(3, len(buf) - 1)))
            buf[i] = draw(st.integers(0, 255))
    return bytes(buf)


def target_codec(data: bytes) -> None:
    """Codec.decode (2D and 3D) and the trailer: PayloadError or a valid message, nothing else."""
    for codec in CODECS.values():
        for opened in (data, _open_quiet(data)):
            if opened is None:
                continue
            try:
                msg = codec.decode(opened)
            except PayloadError:
                continue
            except Exception as exc:  # noqa: BLE001
                raise Crash(f"decode raised {exc!r}") from exc
            # a decoded message re-encodes, and decodes to itself (the codec is consistent)
            again = codec.decode(codec.encode(msg))
            if again != msg:
                raise Crash(f"re-encoding changed {msg!r} into {again!r}")


def _open_quiet(data: bytes) -> bytes | None:
    try:
        return RECEIVER.open(data).data
    except PayloadError:
        return None
    except Exception as exc:  # noqa: BLE001
        raise Crash(f"Authenticator.open raised {exc!r}") from exc


KEYS = ["flock/alpha/state/3", "flock/alpha/state/0", "flock/alpha/init/9", "flock/alpha/epoch",
        "flock/alpha/cmd", "flock/alpha/digest", "flock/alpha/state/65535", "flock/alpha/state/03",
        "flock/alpha/foo", "flock/beta/state/1", "flock/alpha/state/1/x", "flock/alpha/init/",
        "flock/alpha/alive/2"]


@st.composite
def keys(draw) -> str:
    if draw(st.integers(0, 7)) == 0:
        return "flock/alpha/" + draw(st.text(max_size=20))
    return draw(st.sampled_from(KEYS))


class BusHarness:
    """Open in-memory buses (open and secure) fed directly through their receive path."""

    def __init__(self) -> None:
        from flockctl.transport import MemoryBus, MemoryHub
        from flockctl.transport.guard import BusLimits

        self.loop = asyncio.new_event_loop()
        hub = MemoryHub()
        lim = BusLimits(max_distance_m=5000.0, state_window_s=5.0, max_neighbor_speed_m_s=15.0,
                        epoch_max_lead_s=300.0, epoch_max_age_s=86400.0)
        self.buses = [
            MemoryBus(hub, "alpha", 1, DATUM),
            MemoryBus(hub, "alpha", 1, DATUM, limits=lim, wall_clock=lambda: 1.8e9),
            MemoryBus(hub, "alpha", 1, DATUM, limits=lim, auth=RECEIVER, wall_clock=lambda: 1.8e9),
            MemoryBus(hub, "alpha", None, DATUM, state_source="digest"),
        ]
        for b in self.buses:
            self.loop.run_until_complete(b.__aenter__())
        self.errors: list[str] = []
        handler = logging.Handler(level=logging.ERROR)
        handler.emit = lambda rec: self.errors.append(rec.getMessage())  # type: ignore[method-assign]
        logging.getLogger("flockctl").addHandler(handler)

    def feed(self, key: str, data: bytes) -> None:
        for k, bus in enumerate(self.buses):
            try:
                bus._handle_raw(key, data)
                events = bus.poll_events()
            except Exception as exc:  # noqa: BLE001
                raise Crash(f"bus {k} raised {exc!r} on {key}") from exc
            for ev in events:
                if k == 2 and isinstance(ev, (Command, StartEpoch)):
                    # only sealed seeds carry a valid signature: must be an unmodified seed
                    if data not in SEEDS:
                        raise Crash(f"secure bus delivered a forged {type(ev).__name__}")
                if isinstance(ev, AgentState) and not all(math.isfinite(x) for x in ev.pos_enu_m):
                    raise Crash(f"non-finite position delivered: {ev!r}")
        if self.errors:
            raise Crash(f"error logged: {self.errors[0]}")

    def close(self) -> None:
        for b in self.buses:
            self.loop.run_until_complete(b.__aexit__(None, None, None))
        self.loop.close()


# ---------------------------------------------------------------------------------- config

_SECTION_KEYS: dict[str, list[str]] = {}


def _section_keys() -> dict[str, list[str]]:
    if not _SECTION_KEYS:
        import dataclasses

        from flockctl.agent.config import AgentParams, SafetyParams, SwarmParams
        from flockctl.autopilot import LinkOptions
        from flockctl.model import ModelParams
        from flockctl.model.field import FieldParams
        from flockctl.security import SecurityParams
        from flockctl.transport import ZenohConfig

        for name, cls in (("swarm", SwarmParams), ("agent", AgentParams), ("model", ModelParams),
                          ("field", FieldParams), ("safety", SafetyParams), ("zenoh", ZenohConfig),
                          ("link", LinkOptions), ("security", SecurityParams)):
            _SECTION_KEYS[name] = [f.name for f in dataclasses.fields(cls)]
        _SECTION_KEYS["sim"] = ["agents", "duration_s", "min_spacing_m", "migrate_m_s", "seed"]
        _SECTION_KEYS["plant"] = ["kind", "lag_s"]
        _SECTION_KEYS["noise"] = ["white_m", "walk_m"]
    return _SECTION_KEYS


_VALUES = st.one_of(
    st.integers(-2**63, 2**63 - 1), st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 1e300, -1e300, 0.5, 2, 20.0, 1e-300]), st.booleans(),
    st.text(max_size=12), st.lists(st.one_of(st.floats(-10, 10), st.integers(-5, 5)), max_size=4),
)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').encode("unicode_escape").decode("ascii") + '"'
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


@st.composite
def config_documents(draw) -> bytes:
    """TOML documents of real sections and keys with random values; some byte-mutated."""
    sk = _section_keys()
    lines: list[str] = []
    for _ in range(draw(st.integers(0, 5))):
        sec = draw(st.one_of(st.sampled_from(sorted(sk)), st.text("abcxyz_", min_size=1, max_size=6)))
        if draw(st.integers(0, 9)) == 0:  # a section given as a scalar
            lines.append(f"{sec} = {_toml_value(draw(_VALUES))}")
            continue
        lines.append(f"[{sec}]")
        names = sk.get(sec, ["x"])
        for _ in range(draw(st.integers(0, 4))):
            key = draw(st.one_of(st.sampled_from(names), st.text("abcdefgh_", min_size=1, max_size=8)))
            lines.append(f"{key} = {_toml_value(draw(_VALUES))}")
    doc = bytearray("\n".join(lines).encode())
    for _ in range(draw(st.integers(0, 2)) if draw(st.booleans()) else 0):
        if doc:
            i = draw(st.integers(0, len(doc) - 1))
            doc[i] = draw(st.integers(0, 255))
    return bytes(doc)


class ConfigHarness:
    def __init__(self) -> None:
        self._dir = tempfile.TemporaryDirectory()
        self.path = Path(self._dir.name) / "fuzz.toml"

    def feed(self, doc: bytes) -> None:
        from flockctl.agent.config import load_agent_config
        from flockctl.config import load_sim_config

        self.path.write_bytes(doc)
        for loader in (load_agent_config, load_sim_config):
            try:
                loader(self.path)
            except ConfigError as exc:
                text = str(exc)
                if str(self.path) not in text or "\n" in text.strip():
                    raise Crash(f"{loader.__name__}: error without the file or not one line: {text!r}")
            except Exception as exc:  # noqa: BLE001
                raise Crash(f"{loader.__name__} raised {exc!r} on {doc[:200]!r}") from exc

    def close(self) -> None:
        self._dir.cleanup()


# ---------------------------------------------------------------------------------- MAVLink


def _mav_seeds() -> list[bytes]:
    from pymavlink.dialects.v20 import common as mavlink2

    out = []
    for sysid, signed in ((1, False), (1, True), (7, False)):
        mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        if signed:
            mav.signing.secret_key = bytes(32)
            mav.signing.sign_outgoing = True
        msgs = [
            mav.heartbeat_encode(2, 12, 0x81 | 0x08, (6 << 16) | (4 << 24), 4),
            mav.heartbeat_encode(6, 8, 0, 0, 4),  # a GCS
            mav.global_position_int_encode(1000, 473977420, 85455940, 498000, 10000, 10, -20, 5, 9000),
            mav.local_position_ned_encode(1000, 1.0, 2.0, -10.0, 0.1, 0.2, 0.0),
            mav.extended_sys_state_encode(0, 2),
            mav.command_ack_encode(400, 0),
            mav.command_ack_encode(176, 1),
            mav.param_value_encode(b"COM_OBL_RC_ACT", 5.0, 6, 100, 3),
            mav.home_position_encode(473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
            mav.gps_raw_int_encode(1000, 3, 473977420, 85455940, 488000, 100, 100, 0, 0, 12),
            mav.sys_status_encode(0x10000000, 0x10000000, 0x10000000, 500, 12000, 500, 80, 0, 0, 0, 0, 0, 0),
            mav.battery_status_encode(0, 0, 0, 2500, [4000] * 10, 1000, 0, 0, 80),
            mav.statustext_encode(4, b"Preflight Fail: ekf2 not ready"),
            mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
            mav.command_long_encode(1, 1, 176, 0, 1, 6 << 16, 0, 0, 0, 0, 0),
            mav.command_long_encode(1, 1, 511, 0, 33, 100000, 0, 0, 0, 0, 0),
            mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0xDC7, 0, 0, 0, 1.0, 0.5, 0.0, 0, 0, 0, 0, 0),
            mav.set_position_target_global_int_encode(0, 1, 1, 6, 0xDC7, 0, 0, 0, 1.0, 0.5, 0.0, 0, 0, 0, 0, 0),
            mav.param_request_read_encode(1, 1, b"COM_OBL_RC_ACT", -1),
            mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", 5.0, 6),
            mav.set_mode_encode(1, 1, 6 << 16),
            mav.request_data_stream_encode(1, 1, 0, 10, 1),
        ]
        out += [m.pack(mav) for m in msgs]
    return out


MAV_SEEDS = _mav_seeds()


@st.composite
def mavlink_datagrams(draw) -> bytes:
    """One to three MAVLink frames (mutated) per datagram, or random bytes."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=300))
    parts = []
    for _ in range(draw(st.integers(1, 3))):
        buf = bytearray(draw(st.sampled_from(MAV_SEEDS)))
        for _ in range(draw(st.integers(0, 3))):
            op = draw(st.integers(0, 3))
            if op == 0 and buf:
                i = draw(st.integers(0, len(buf) - 1))
                buf[i] = draw(st.integers(0, 255))
            elif op == 1 and buf:
                del buf[draw(st.integers(0, len(buf) - 1)):]
            elif op == 2 and len(buf) > 14:  # a payload float (special values), CRC then wrong
                i = draw(st.integers(10, len(buf) - 4))
                buf[i:i + 4] = struct.pack("<f", draw(st.sampled_from([math.nan, math.inf, -3e38])))
            else:
                buf += draw(st.binary(max_size=20))
        parts.append(bytes(buf))
    return b"".join(parts)


class AgentLinkHarness:
    """The pymavlink link's receive path (what the agent reads from its autopilot)."""

    def __init__(self) -> None:
        from flockctl.autopilot import open_link

        self.loop = asyncio.new_event_loop()
        asyncio.set_event_loop(self.loop)
        self.links = [open_link("udpin:127.0.0.1:0", "pymavlink"),
                      open_link("udpin:127.0.0.1:0", "pymavlink", signing_key=bytes(32),
                                accept_unsigned=False)]
        self.errors: list[str] = []
        handler = logging.Handler(level=logging.ERROR)
        handler.emit = lambda rec: self.errors.append(rec.getMessage())  # type: ignore[method-assign]
        logging.getLogger("flockctl").addHandler(handler)

    def feed(self, data: bytes) -> None:
        self.loop.run_until_complete(self._feed(data))

    async def _feed(self, data: bytes) -> None:  # on the loop, as the link's datagram callback
        for link in self.links:
            try:
                link._on_bytes(data, ("127.0.0.1", 14540), True)
                tel = link.telemetry()
            except Exception as exc:  # noqa: BLE001
                raise Crash(f"link raised {exc!r}") from exc
            if self.errors:
                raise Crash(f"link logged an error: {self.errors[0]}")
            if tel.has_position and not (math.isfinite(tel.lat_deg) and math.isfinite(tel.lon_deg)):
                raise Crash(f"non-finite fix accepted: {tel.lat_deg}, {tel.lon_deg}")

    def close(self) -> None:
        self.loop.close()


class BridgeHarness:
    """sim_bridge's MAVLink input path (one vehicle), fed in-process, setpoints dispatched."""

    def __init__(self) -> None:
        from sim_bridge.bridge import SimBridge
        from sim_bridge.config import BridgeConfig

        self.loop = asyncio.new_event_loop()
        asyncio.set_event_loop(self.loop)
        from flockctl.ports import free_udp_ports

        cfg = BridgeConfig(vehicles=1, base_port=free_udp_ports(1), api_bind_base=0, gcs_port=0, seed=1)
        self.bridge = SimBridge(cfg)
        self.loop.run_until_complete(self.bridge.__aenter__())
        self.errors: list[str] = []
        handler = logging.Handler(level=logging.ERROR)
        handler.emit = lambda rec: self.errors.append(rec.getMessage())  # type: ignore[method-assign]
        logging.getLogger("sim_bridge").addHandler(handler)

    def feed(self, data: bytes) -> None:
        self.loop.run_until_complete(self._feed(data))

    async def _feed(self, data: bytes) -> None:  # on the loop, as the datagram callback
        b = self.bridge
        for link in b.links:
            try:
                b.on_datagram(link, data, ("127.0.0.1", 40000))
                await asyncio.sleep(0)
            except Exception as exc:  # noqa: BLE001
                raise Crash(f"sim_bridge raised {exc!r}") from exc
        if self.errors:
            raise Crash(f"sim_bridge logged an error: {self.errors[0]}")

    def close(self) -> None:
        self.loop.run_until_complete(self.bridge.__aexit__(None, None, None))
        self.loop.close()
