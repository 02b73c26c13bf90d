"""Application-level integrity: signed commands and epochs, authenticated states and p(0),
replay protection, on real buses (in-memory, and real Zenoh for the forged-KILL case)."""

from __future__ import annotations

import asyncio
import os
import stat

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from flockctl.agent.config import load_agent_config
from flockctl.errors import ConfigError, PayloadError
from flockctl.security import AuthError, Authenticator, init_keys, load_authenticator, open_payload
from flockctl.security.keys import zenoh_fragments
from flockctl.transport import (
    AgentState,
    Codec,
    Command,
    CommandKind,
    InitialPosition,
    Lifecycle,
    MemoryBus,
    MemoryHub,
    StartEpoch,
)
from flockctl.transport.guard import BusLimits

from tests.transport._nets import DATUM, ZenohNet, opened

pytestmark = pytest.mark.timeout(60)

CODEC = Codec("alpha", DATUM.tag, 3)
SWARM_KEY = bytes(range(32))
GCS = Ed25519PrivateKey.generate()
NOW = [1.8e9]


def clock() -> float:
    return NOW[0]


def agent_auth() -> Authenticator:
    return Authenticator(swarm_key=SWARM_KEY, gcs_public=GCS.public_key(), clock=clock)


def gcs_auth(key=GCS) -> Authenticator:
    return Authenticator(swarm_key=SWARM_KEY, gcs_private=key, clock=clock)


def state(i: int, seq: int) -> AgentState:
    return AgentState(agent_id=i, seq=seq, t_s=NOW[0], pos_enu_m=(1.0, 2.0, 10.0),
                      lifecycle=Lifecycle.FLOCKING)


async def settle(n: int = 3) -> None:
    for _ in range(n):
        await asyncio.sleep(0)


# ---------------------------------------------------------------------- the trailer


def test_seal_open_roundtrip_and_tampering():
    a = gcs_auth()
    for msg in (Command(kind=CommandKind.KILL, command_id=7), StartEpoch(epoch_id=1, t0_unix_s=NOW[0]),
                state(2, 1), InitialPosition(agent_id=2, epoch_id=1, pos0_enu_m=(1.0, 2.0, 3.0))):
        plain = CODEC.encode(msg)
        sealed = a.seal(plain)
        assert len(sealed) - len(plain) in (16 + 10, 64 + 16 + 10)  # MAC; signature and MAC
        opened_ = agent_auth().open(sealed)
        assert opened_.verified and opened_.data == plain and opened_.sent_unix_s == NOW[0]
        assert CODEC.decode(opened_.data) == CODEC.decode(plain)
        for k in range(len(sealed)):  # every single-byte change is refused
            bad = bytearray(sealed)
            bad[k] ^= 0x01
            with pytest.raises(PayloadError):
                CODEC.decode(agent_auth().open(bytes(bad)).data)


def test_the_bus_skips_open_payload_only_for_plain_payloads_it_may_accept():
    """The receive path's shortcut (no trailer, none required: decode directly) gives what
    open_payload gives; a sealed payload still goes through it (trailer stripped, its time
    kept), and a bus that requires authentication still refuses a plain one."""
    from flockctl.security.auth import AUTH_FLAG
    from flockctl.transport import _base

    assert _base._AUTH_FLAG == AUTH_FLAG  # the wire constant, defined twice (lazy import)
    key = "flock/alpha/state/2"
    plain = CODEC.encode(state(2, 1))
    sealed = agent_auth().seal(plain)
    for auth in (None, Authenticator(swarm_key=SWARM_KEY, clock=clock, required=False)):
        bus = MemoryBus(MemoryHub(), "alpha", 1, DATUM, auth=auth)
        kind, rx = bus._decode_for_key(key, plain)
        ref = open_payload(plain, auth)
        assert (rx.msg, rx.sent_unix_s, rx.verified) == (CODEC.decode(ref.data), ref.sent_unix_s, ref.verified)
        kind, rx = bus._decode_for_key(key, sealed)
        assert rx.msg == state(2, 1) and rx.sent_unix_s == NOW[0] and rx.verified is (auth is not None)
    strict = MemoryBus(MemoryHub(), "alpha", 1, DATUM, auth=agent_auth())
    assert agent_auth().required
    kind, err = strict._decode_for_key(key, plain)
    assert isinstance(err, PayloadError)


def test_agents_cannot_sign_commands_and_strangers_cannot_forge():
    cmd = CODEC.encode(Command(kind=CommandKind.KILL, command_id=1))
    assert agent_auth().seal(cmd) == cmd  # an agent holds no signing key for commands
    with pytest.raises(AuthError, match="not authenticated"):
        agent_auth().open(cmd)
    other = gcs_auth(Ed25519PrivateKey.generate())
    with pytest.raises(AuthError, match="bad signature"):
        agent_auth().open(other.seal(cmd))
    wrong_mac = Authenticator(swarm_key=b"x" * 32, gcs_private=GCS, clock=clock)
    with pytest.raises(AuthError, match="bad MAC"):
        agent_auth().open(wrong_mac.seal(CODEC.encode(state(2, 1))))
    # an open bus reads sealed payloads without verifying
    assert open_payload(gcs_auth().seal(cmd), None).data == cmd


# ---------------------------------------------------------------------- on a secure bus


def secure_net():
    hub = MemoryHub()
    lim = BusLimits(command_window_s=30.0, state_window_s=5.0)

    def agent(i: int) -> MemoryBus:
        return MemoryBus(hub, "alpha", i, DATUM, auth=agent_auth(), limits=lim, wall_clock=clock)

    def gcs() -> MemoryBus:
        return MemoryBus(hub, "alpha", None, DATUM, auth=gcs_auth(), limits=lim, wall_clock=clock)

    return hub, agent, gcs


async def test_forged_kill_hold_resume_are_rejected_signed_ones_obeyed():
    """Finding: a forged KILL was obeyed in 50 ms; forged HOLD and RESUME too."""
    hub, agent, gcs = secure_net()
    async with opened(agent(1), gcs()) as (a, g):
        for k, kind in enumerate((CommandKind.KILL, CommandKind.HOLD, CommandKind.RESUME)):
            hub.put("flock/alpha/cmd", CODEC.encode(Command(kind=kind, command_id=100 + k)))
            hub.put("flock/alpha/cmd", gcs_auth(Ed25519PrivateKey.generate()).seal(
                CODEC.encode(Command(kind=kind, command_id=200 + k))))
        await settle()
        assert a.poll_events() == []
        assert a.counters().rejected["auth"] == 6
        g.publish_command(Command(kind=CommandKind.HOLD, command_id=300))
        await settle()
        assert a.poll_events() == [Command(kind=CommandKind.HOLD, command_id=300)]


async def test_replayed_signed_command_is_rejected():
    hub, agent, gcs = secure_net()
    async with opened(agent(1)) as (a,):
        sealed = gcs_auth().seal(CODEC.encode(Command(kind=CommandKind.KILL, command_id=5)))
        hub.put("flock/alpha/cmd", sealed)
        hub.put("flock/alpha/cmd", sealed)  # within the window: a resend, delivered once
        await settle()
        assert len(a.poll_events()) == 1 and a.counters().duplicates == 1
        NOW[0] += 31.0  # the recorded KILL, replayed later (past the de-dup window too)
        try:
            a._cmd_seen.clear()
            hub.put("flock/alpha/cmd", sealed)
            await settle()
            assert a.poll_events() == [] and a.counters().rejected["replay"] == 1
        finally:
            NOW[0] -= 31.0


async def test_forged_epoch_is_not_believed_signed_one_is():
    """Finding: a forged start epoch (higher id, t0 = now) froze the law in every agent."""
    hub, agent, gcs = secure_net()
    async with opened(agent(1), gcs()) as (a, g):
        hub.put("flock/alpha/epoch", CODEC.encode(StartEpoch(epoch_id=9, t0_unix_s=NOW[0])))
        await settle()
        assert a.poll_events() == [] and await a.query_epoch(timeout_s=0.1) is None
        ep = StartEpoch(epoch_id=1, t0_unix_s=NOW[0] + 2.0)
        g.publish_start(ep)
        await settle()
        assert a.poll_events() == [ep]


async def test_states_and_p0_need_the_swarm_key_and_late_joiners_can_check_them():
    hub, agent, gcs = secure_net()
    async with opened(agent(1), agent(2), gcs()) as (a, b, g):
        hub.put("flock/alpha/state/3", CODEC.encode(state(3, 1)))  # a stranger's state
        b.publish_state(state(2, 1))
        await settle()
        got = [e for e in a.poll_events() if isinstance(e, AgentState)]
        assert [e.agent_id for e in got] == [2]
        assert a.counters().rejected["auth"] == 1
        g.publish_start(StartEpoch(epoch_id=1, t0_unix_s=NOW[0]))
        b.publish_initial(InitialPosition(agent_id=2, epoch_id=1, pos0_enu_m=(1.0, 2.0, 3.0)))
        await settle()
        async with opened(agent(4)) as (late,):  # served from caches with their trailers
            assert (await late.query_epoch(timeout_s=0.1)).epoch_id == 1
            got0 = await late.query_initial(timeout_s=0.1)
            assert got0[2].pos0_enu_m == (1.0, 2.0, 3.0)
            assert late.counters().rejected.get("auth", 0) == 0


async def test_relay_digest_on_a_secure_swarm():
    hub = MemoryHub()
    relay = MemoryBus(hub, "alpha", None, DATUM, auth=gcs_auth(), relay_period_s=0.01, wall_clock=clock)
    a = MemoryBus(hub, "alpha", 1, DATUM, auth=agent_auth(), state_source="digest", wall_clock=clock)
    b = MemoryBus(hub, "alpha", 2, DATUM, auth=agent_auth(), wall_clock=clock)
    async with opened(relay, a, b):
        async with asyncio.timeout(5):
            seq = 0
            while not any(isinstance(e, AgentState) for e in a.poll_events()):
                seq += 1
                b.publish_state(state(2, seq))
                await asyncio.sleep(0.01)


async def test_forged_kill_over_real_zenoh_is_rejected():
    net = ZenohNet()
    try:
        async with opened(net.make(1, auth=agent_auth(), wall_clock=clock),
                          net.make(None, auth=gcs_auth(), wall_clock=clock)) as (a, g):
            async with asyncio.timeout(10):
                while a.counters().rejected.get("auth", 0) == 0:
                    await net.inject_raw("flock/alpha/cmd", CODEC.encode(Command(kind=CommandKind.KILL,
                                                                                 command_id=1)))
                    await asyncio.sleep(0.05)
            async with asyncio.timeout(10):
                k = 10
                while not any(isinstance(e, Command) for e in a.poll_events()):
                    g.publish_command(Command(kind=CommandKind.HOLD, command_id=k))
                    k += 1
                    await asyncio.sleep(0.1)
    finally:
        await net.aclose()


# ---------------------------------------------------------------------- keys on disk


def test_keys_init_writes_private_keys_0600_and_configs_load_them(tmp_path):
    files = init_keys(tmp_path / "keys", swarm="alpha", agents=3)
    names = {p.name for p in files}
    assert {"gcs.key", "gcs.pub", "swarm.key", "mavlink.key", "ca.pem", "agent-2.pem",
            "zenoh-router.json5", "zenoh-agent-0.json5"} <= names
    for p in files:
        if p.suffix == ".key":
            assert stat.S_IMODE(os.stat(p).st_mode) == 0o600, p
    with pytest.raises(ConfigError, match="exist already"):
        init_keys(tmp_path / "keys")
    cfg_file = tmp_path / "swarm.toml"
    cfg_file.write_text('[swarm]\nname = "alpha"\n[security]\nenabled = true\nkeys_dir = "keys"\n')
    cfg = load_agent_config(cfg_file)
    a = load_authenticator(cfg.security)
    g = load_authenticator(cfg.security, ground_station=True)
    cmd = CODEC.encode(Command(kind=CommandKind.LAND, command_id=3))
    assert a.open(g.seal(cmd)).verified
    (tmp_path / "keys" / "gcs.pub").unlink()
    with pytest.raises(ConfigError, match="gcs.pub.*not found"):
        load_authenticator(cfg.security)


def test_zenoh_fragments_are_accepted_by_zenoh(tmp_path):
    import json

    import zenoh

    frags = zenoh_fragments("alpha", 2, "tls/127.0.0.1:7447", str(tmp_path))
    for ident, frag in frags.items():
        zenoh.Config.from_json5(json.dumps(frag))  # raises on an unknown key or bad value
    acl = frags["router"]["access_control"]
    own = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    assert own["own-1"] == ["flock/alpha/state/1", "flock/alpha/init/1", "flock/alpha/ack/1",
                            "flock/alpha/alive/1"]
    assert "flock/alpha/cmd" in own["gcs-commands"]
    # the router drops large messages on the way in (they held ~20 MB of a link's memory)
    assert frags["router"]["low_pass_filter"][0]["size_limit"] == 65_536


def test_a_flood_of_signed_looking_commands_costs_bounded_cpu():
    """Ed25519 checks are rate-limited (200/s per bus): 2000 forged commands are refused, most
    without the ~100 us check; a real command later in the flood's second may be refused too
    (the ground station resends)."""
    forger = gcs_auth(Ed25519PrivateKey.generate())
    forged = [forger.seal(CODEC.encode(Command(kind=CommandKind.KILL, command_id=i))) for i in range(2000)]
    rx = agent_auth()
    reasons: dict[str, int] = {}
    for data in forged:
        try:
            rx.open(data)
        except AuthError as exc:
            key = "rate" if "rate limit" in str(exc) else "sig"
            reasons[key] = reasons.get(key, 0) + 1
    assert reasons["sig"] <= 400 and reasons["rate"] >= 1600
