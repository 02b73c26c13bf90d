"""The Zenoh fragments of `flockctl keys init`: mutual TLS and the key-space ACL, on real Zenoh.

A router with the router fragment (TLS listener on a free loopback port, client certificates
required, ACL by certificate common name), the ground station and agent 0 as clients with
theirs: agent 0 may publish only its own state; only the ground station may publish commands;
a client without a certificate of the swarm's CA cannot connect at all.
"""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from flockctl.ports import free_tcp_port as free_port
from flockctl.security.keys import init_keys

pytestmark = pytest.mark.timeout(60)


def config(keys, ident: str) -> zenoh.Config:
    c = json.loads((keys / f"zenoh-{ident}.json5").read_text())
    c["scouting"] = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    return zenoh.Config.from_json5(json.dumps(c))


def wait(pred, timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_mutual_tls_and_acl(tmp_path):
    ep = f"tls/127.0.0.1:{free_port()}"
    keys = tmp_path / "keys"
    init_keys(keys, swarm="alpha", agents=2, router_endpoint=ep)
    router = zenoh.open(config(keys, "router"))
    sessions = [router]
    try:
        gcs = zenoh.open(config(keys, "gcs"))
        sessions.append(gcs)
        a0 = zenoh.open(config(keys, "agent-0"))
        sessions.append(a0)
        at_gcs: list[tuple[str, bytes]] = []
        at_a0: list[tuple[str, bytes]] = []
        subs = [gcs.declare_subscriber("flock/alpha/**", lambda s: at_gcs.append((str(s.key_expr), s.payload.to_bytes())),
                                       allowed_origin=zenoh.Locality.REMOTE),
                a0.declare_subscriber("flock/alpha/**", lambda s: at_a0.append((str(s.key_expr), s.payload.to_bytes())),
                                      allowed_origin=zenoh.Locality.REMOTE)]
        time.sleep(0.5)
        for _ in range(3):
            a0.put("flock/alpha/state/0", b"own state")
            a0.put("flock/alpha/state/1", b"impersonation")
            a0.put("flock/alpha/cmd", b"agent command")
            gcs.put("flock/alpha/cmd", b"gcs command")
            time.sleep(0.2)
        assert wait(lambda: ("flock/alpha/state/0", b"own state") in at_gcs)
        assert wait(lambda: ("flock/alpha/cmd", b"gcs command") in at_a0)
        time.sleep(0.5)
        assert ("flock/alpha/state/1", b"impersonation") not in at_gcs
        assert ("flock/alpha/cmd", b"agent command") not in at_gcs
        for s in subs:
            s.undeclare()
        # no certificate of the swarm's CA: the TLS handshake fails, nothing gets through
        stranger_cfg = zenoh.Config.from_json5(json.dumps({
            "mode": "client", "connect": {"endpoints": [ep]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": str(keys / "tls" / "ca.pem")}}}}))
        with pytest.raises(zenoh.ZError):
            sessions.append(zenoh.open(stranger_cfg))
    finally:
        for s in reversed(sessions):
            s.close()


async def test_zenoh_bus_over_mutual_tls_through_the_acl_router(tmp_path):
    """Two buses (the ground station and agent 0) as TLS clients of the fragment's router:
    the agent's state reaches the ground station; its forged command does not."""
    import asyncio

    from flockctl.frames import Datum
    from flockctl.transport import AgentState, Command, CommandKind, ZenohBus, ZenohConfig

    ep = f"tls/127.0.0.1:{free_port()}"
    keys = tmp_path / "keys"
    init_keys(keys, swarm="alpha", agents=1, router_endpoint=ep)
    tls = keys / "tls"

    def zc(ident: str) -> ZenohConfig:
        return ZenohConfig(mode="client", connect=(ep,), multicast_scouting=False,
                           tls_root_ca_certificate=str(tls / "ca.pem"),
                           tls_certificate=str(tls / f"{ident}.pem"), tls_private_key=str(tls / f"{ident}.key"))

    datum = Datum(47.397742, 8.545594, 488.0)
    router = zenoh.open(config(keys, "router"))
    try:
        async with (ZenohBus("alpha", None, datum, config=zc("gcs")) as g,
                    ZenohBus("alpha", 0, datum, config=zc("agent-0")) as a):
            got = []
            async with asyncio.timeout(10):
                seq = 0
                while not any(isinstance(e, AgentState) for e in got):
                    seq += 1
                    a.publish_state(AgentState(agent_id=0, seq=seq, t_s=1.0, pos_enu_m=(1.0, 0.0, 5.0)))
                    a.publish_command(Command(kind=CommandKind.KILL, command_id=seq))  # the ACL drops it
                    await asyncio.sleep(0.1)
                    got += g.poll_events()
            await asyncio.sleep(0.3)
            got += g.poll_events()
            assert not any(isinstance(e, Command) for e in got)
    finally:
        router.close()
