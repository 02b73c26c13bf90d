"""A drain's batch (``BusBase._receive_batch``) against the payload-by-payload path
(``_handle_raw``), and a digest's states against the loop they went through before.

The batch decodes and checks the plain states of a drain in one pass (the clocks read once for
them). Pinned here: on seeded mixed streams (valid states, re-sends, teleports, far and
mistimed positions, own and foreign ids, garbage, other swarms and datums, signed-looking
payloads, p(0)s, epochs, commands, digests, a full table, a full queue), two buses, one fed each
way, hold the same events in the same order, the same counters and rejections, the same relay
pending set, after every period.
"""

from __future__ import annotations

import math
import random
import struct

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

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
from flockctl.security import Authenticator
from flockctl.transport.faults import BusFaults
from flockctl.transport.guard import BusLimits, StateGate, check_bounds
from flockctl.transport.payloads import MessageKind, StateDigest

from ._nets import DATUM, opened

pytestmark = pytest.mark.timeout(60)

WALL0 = 1.8e9
LIMITS = dict(max_neighbors=8, max_distance_m=1000.0, state_window_s=5.0, max_neighbor_speed_m_s=20.0,
              max_queued_events=64)


def bus_pair(hub: MemoryHub, agent_id: int | None = 1, auth=None, **kw) -> tuple[MemoryBus, MemoryBus]:
    """Two buses alike; ``auth``: a factory of each bus's own authenticator (its rate limit is its own)."""
    return tuple(MemoryBus(hub, "alpha", agent_id, DATUM, limits=BusLimits(**LIMITS),
                           auth=auth() if auth else None, **kw) for _ in range(2))


def _security_on() -> Authenticator:
    return Authenticator(swarm_key=bytes(range(32)), gcs_public=GCS_KEY.public_key())


GCS_KEY = Ed25519PrivateKey.generate()


def set_clocks(buses, clock: dict) -> None:
    for b in buses:
        b._wall = lambda: clock["wall"]
        b._clock = lambda: clock["mono"]


class Stream:
    """Seeded (key, payload) periods of what a hostile, lossy swarm puts on a state subscriber
    (and the other keys, as a wildcard subscriber would see them)."""

    def __init__(self, seed: int, codec: Codec, keys, own: int | None):
        self.rng = random.Random(seed)
        self.codec, self.keys, self.own = codec, keys, own
        self.other_swarm = Codec("beta", DATUM.tag, 3)
        self.other_datum = Codec("alpha", DATUM.tag ^ 0x5A5A, 3)
        self.seq = {i: 0 for i in range(2, 15)}
        self.pos = {i: (2.5 * i, -1.0 * i, 10.0) for i in self.seq}

    def state(self, aid: int, wall: float, *, seq=None, pos=None, t=None, ref=True) -> AgentState:
        p = pos if pos is not None else self.pos[aid]
        return AgentState(agent_id=aid, seq=self.seq[aid] if seq is None else seq,
                          t_s=wall if t is None else t, pos_enu_m=p, lifecycle=Lifecycle.FLOCKING,
                          ref_enu_m=p if ref else None)

    def period(self, wall: float) -> list[tuple[str, bytes]]:
        rng, enc, keys = self.rng, self.codec.encode, self.keys
        out: list[tuple[str, bytes]] = []
        for _ in range(rng.randint(0, 30)):
            aid = rng.choice(list(self.seq))
            roll = rng.random()
            if roll < 0.55:  # a valid next state, a small step
                self.seq[aid] += 1
                x, y, z = self.pos[aid]
                self.pos[aid] = (x + rng.uniform(-0.3, 0.3), y + rng.uniform(-0.3, 0.3), z)
                out.append((keys.state(aid), enc(self.state(aid, wall + rng.uniform(-0.2, 0.2),
                                                            ref=rng.random() < 0.8))))
            elif roll < 0.60:  # a re-send: the same sequence number
                out.append((keys.state(aid), enc(self.state(aid, wall))))
            elif roll < 0.63:  # a teleport
                self.seq[aid] += 1
                x, y, z = self.pos[aid]
                out.append((keys.state(aid), enc(self.state(aid, wall, pos=(x + 60.0, y, z)))))
            elif roll < 0.66:  # beyond the datum's range
                self.seq[aid] += 1
                out.append((keys.state(aid), enc(self.state(aid, wall, pos=(900.0, 900.0, 10.0)))))
            elif roll < 0.69:  # mistimed
                self.seq[aid] += 1
                out.append((keys.state(aid), enc(self.state(aid, wall, t=wall + rng.choice((-30.0, 30.0))))))
            elif roll < 0.71 and self.own is not None:  # this bus's own id, from another bus
                out.append((keys.state(self.own), enc(AgentState(
                    agent_id=self.own, seq=rng.randint(1, 99), t_s=wall, pos_enu_m=(0.0, 0.0, 10.0),
                    lifecycle=Lifecycle.FLOCKING))))
            elif roll < 0.73:  # on another agent's key
                self.seq[aid] += 1
                out.append((keys.state(aid + 1 if aid < 14 else 2), enc(self.state(aid, wall))))
            elif roll < 0.75:  # garbage, a truncated state, a NaN position, an auth flag
                good = bytearray(enc(self.state(aid, wall)))
                out.append((keys.state(aid), rng.choice([
                    bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 80))),
                    bytes(good[: rng.randint(0, len(good) - 1)]),
                    bytes(good[:-12]) + struct.pack("<3f", math.nan, 0.0, 10.0),
                    bytes(good[:2]) + bytes([good[2] | 0x04]) + bytes(good[3:]),
                ])))
            elif roll < 0.77:  # another swarm, another datum
                self.seq[aid] += 1
                codec = self.other_swarm if rng.random() < 0.5 else self.other_datum
                out.append((keys.state(aid), codec.encode(self.state(aid, wall))))
            elif roll < 0.79:  # a bytearray (not bytes): the checking path
                self.seq[aid] += 1
                out.append((keys.state(aid), bytearray(enc(self.state(aid, wall)))))
            elif roll < 0.82:
                out.append((keys.init(aid), enc(InitialPosition(agent_id=aid, epoch_id=7,
                                                                 pos0_enu_m=self.pos[aid]))))
            elif roll < 0.84:
                out.append((keys.epoch, enc(StartEpoch(epoch_id=rng.randint(1, 3), t0_unix_s=wall + 1.0))))
            elif roll < 0.86:
                out.append((keys.cmd, enc(Command(kind=CommandKind.HOLD, command_id=rng.randint(1, 5),
                                                  target=None))))
            elif roll < 0.88:
                states = tuple(self.state(i, wall) for i in rng.sample(list(self.seq), 3))
                out.append((keys.digest, enc(StateDigest(seq=rng.randint(0, 9), states=states))))
            elif roll < 0.90:
                out.append(("flock/alpha/unknown", b"\x01\x02\x03"))
            elif roll < 0.93:  # a new agent with a low sequence number (the table fills)
                out.append((keys.state(aid), enc(self.state(aid, wall, seq=rng.randint(1, 3)))))
            else:  # silence: an agent goes stale and frees its slot
                pass
        return out


def snapshot(bus: MemoryBus) -> dict:
    return {"received": dict(bus._received), "invalid": dict(bus._invalid), "rejected": dict(bus._rejected),
            "overflow": bus._overflow, "duplicates": bus._duplicates, "datum": bus._datum_mismatch,
            "relay": dict(bus._relay_pending), "initials": dict(bus._initials), "epoch": bus._epoch}


def slow_path_calls(bus: MemoryBus) -> list:
    """Count the payloads ``_receive_batch`` sends down the per-payload path (which still runs)."""
    calls, real = [], bus._handle_raw_guarded

    def counted(key, data):
        calls.append(key)
        real(key, data)

    bus._handle_raw_guarded = counted
    return calls


ROLES = {
    "agent": {"agent_id": 1, "max_queued_states": 12},
    "relay": {"agent_id": None, "relay_period_s": 0.05, "max_queued_states": 12},
    # security on: a plain payload is refused by the checking path, never by the batch
    "secure": {"agent_id": 1, "max_queued_states": 12, "auth": _security_on},
    # a bus fed by the relay's digests: a direct state goes the checking path
    "digest": {"agent_id": 1, "max_queued_states": 12, "state_source": "digest"},
}


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5, 6])
@pytest.mark.parametrize("role", list(ROLES))
async def test_a_drains_batch_is_the_payload_by_payload_path(seed, role):
    hub = MemoryHub()
    kw = ROLES[role]
    a, b = bus_pair(hub, **kw)
    async with opened(a, b):
        clock = {"mono": 0.0, "wall": WALL0}
        set_clocks((a, b), clock)
        slow = slow_path_calls(b)
        stream = Stream(seed, a.codec, a.keys, kw["agent_id"])
        rng = random.Random(seed + 100)
        events = total = 0
        for r in range(150):
            clock["mono"] += rng.choice((0.05, 0.05, 0.05, 0.3, 2.0))  # a gap: slots go stale
            clock["wall"] = WALL0 + clock["mono"]
            items = stream.period(clock["wall"])
            total += len(items)
            for key, data in items:
                a._handle_raw(key, data)
            cut = sorted(rng.sample(range(len(items) + 1), min(2, len(items) + 1)))  # drains of any size
            for lo, hi in zip([0, *cut], [*cut, len(items)]):
                b._receive_batch(items[lo:hi])
            if r % 3 == 0:  # not drained every period: the queue fills (overflow)
                ea, eb = a.poll_events(), b.poll_events()
                assert ea == eb, r
                events += len(ea)
            assert snapshot(a) == snapshot(b), r
        assert a.poll_events() == b.poll_events()
        s = snapshot(a)
        if role in ("agent", "relay"):  # the batch took the plain states itself; every branch reached
            assert 0.2 * total < len(slow) < 0.6 * total, (len(slow), total)
            assert events > 300 and s["overflow"] > 0
            assert {"bounds", "sequence", "speed", "full"} <= set(s["rejected"]), s["rejected"]
            assert sum(s["invalid"].values()) > 20 and s["datum"] > 0
        elif role == "secure":  # the unauthenticated and forged ones refused by the batch itself
            assert len(slow) < 0.2 * total and total - len(slow) > 500, (len(slow), total)
        else:  # a digest-fed bus: every payload through the checking path
            assert len(slow) == total
        if role == "secure":
            assert s["rejected"].get("auth", 0) > 500 and events == 0
        assert (len(s["relay"]) > 0) == (role == "relay")


@pytest.mark.parametrize("wrap", ["tap", "faults"])
async def test_taps_and_faults_take_the_payload_path(wrap):
    """With a tap (the recorder) or a fault wrapper set, every payload goes through _handle_raw:
    the tap sees each, in order; the faults (a seeded loss) drop the same ones."""
    hub = MemoryHub()
    a, b = bus_pair(hub)
    async with opened(a, b):
        clock = {"mono": 1.0, "wall": WALL0 + 1.0}
        set_clocks((a, b), clock)
        seen, slow = [], slow_path_calls(b)
        if wrap == "tap":
            a.add_tap(lambda key, data, sent, msg: None)
            b.add_tap(lambda key, data, sent, msg: seen.append((key, data)))
        else:
            a.set_faults(BusFaults(loss=0.3))
            b.set_faults(BusFaults(loss=0.3))
        stream = Stream(9, a.codec, a.keys, 1)
        items = []
        while len(items) < 40:
            items += stream.period(clock["wall"])
        for key, data in items:
            a._handle_raw(key, data)
        b._receive_batch(items)
        assert len(slow) == len(items)
        assert seen == (items if wrap == "tap" else [])
        ea, eb = a.poll_events(), b.poll_events()
        assert ea == eb and len(ea) > 5 and snapshot(a) == snapshot(b)


async def test_a_payload_that_breaks_the_decode_costs_only_itself(monkeypatch, caplog):
    hub = MemoryHub()
    a, _ = bus_pair(hub)
    async with opened(a):
        clock = {"mono": 1.0, "wall": WALL0 + 1.0}
        set_clocks((a,), clock)
        enc = a.codec.encode
        good = [(a.keys.state(i), enc(AgentState(agent_id=i, seq=1, t_s=clock["wall"], pos_enu_m=(i, 0.0, 10.0),
                                                 lifecycle=Lifecycle.FLOCKING))) for i in (2, 3)]
        real = a._decode_for_key

        def broken(key, data):
            if key == "flock/alpha/epoch":
                raise RuntimeError("a bug")
            return real(key, data)

        monkeypatch.setattr(a, "_decode_for_key", broken)
        a._receive_batch([good[0], ("flock/alpha/epoch", b"\x01"), good[1]])
        assert [e.agent_id for e in a.poll_events()] == [2, 3]
        assert "decode failed on a payload on flock/alpha/epoch" in caplog.text


def reference_digest(gate: StateGate, lim: BusLimits, states, own, wall, now, cap, queued):
    """The digest loop as it was (``_admit_state(st, wall)`` per state): events, rejections."""
    events, rejected, overflow = [], {}, 0
    for st in states:
        if st.agent_id == own:
            continue
        why = check_bounds(st, lim, wall)
        if why is not None:
            rejected["bounds"] = rejected.get("bounds", 0) + 1
            continue
        why = gate.admit(st, now)
        if why is not None:
            reason = "full" if why.startswith("neighbour table full") else (
                "speed" if why.startswith("moved") else "sequence")
            rejected[reason] = rejected.get(reason, 0) + 1
            continue
        if queued + len(events) >= cap:
            overflow += 1
            continue
        events.append(st)
    return events, rejected, overflow


@pytest.mark.parametrize("seed", [11, 12, 13])
async def test_a_digests_states_are_checked_as_before(seed):
    hub = MemoryHub()
    lim = BusLimits(**LIMITS)
    bus = MemoryBus(hub, "alpha", 1, DATUM, limits=lim, state_source="digest", max_queued_states=20)
    async with opened(bus):
        clock = {"mono": 0.0, "wall": WALL0}
        set_clocks((bus,), clock)
        stream = Stream(seed, bus.codec, bus.keys, 1)
        gate, rng = StateGate(lim), random.Random(seed)
        want_events, want_rejected, want_overflow = [], {}, 0
        for r in range(120):
            clock["mono"] += rng.choice((0.05, 0.05, 0.3, 2.0))
            clock["wall"] = WALL0 + clock["mono"]
            states = []
            for aid in rng.sample(list(stream.seq), rng.randint(0, 13)):
                roll = rng.random()
                stream.seq[aid] += roll > 0.1  # 10 %: a re-send
                x, y, z = stream.pos[aid]
                pos = ((x + 60.0, y, z) if roll > 0.95 else (900.0, 900.0, z) if roll > 0.92
                       else (x + rng.uniform(-0.3, 0.3), y, z))
                t = clock["wall"] + (30.0 if 0.88 < roll <= 0.92 else 0.0)
                states.append(stream.state(aid, clock["wall"], pos=pos, t=t))
            if rng.random() < 0.2:
                states.append(AgentState(agent_id=1, seq=r + 1, t_s=clock["wall"], pos_enu_m=(0.0, 0.0, 10.0),
                                         lifecycle=Lifecycle.FLOCKING))
            data = bus.codec.encode(StateDigest(seq=r, states=tuple(states)))
            bus._handle_raw(bus.keys.digest, data)
            states = bus.codec.decode(data).states  # as the wire carries them (float32 positions)
            ev, rej, ovf = reference_digest(gate, lim, states, 1, clock["wall"], clock["mono"], 20,
                                            len(want_events))
            want_events += ev
            want_overflow += ovf
            for k, v in rej.items():
                want_rejected[k] = want_rejected.get(k, 0) + v
            if r % 4 == 0:
                assert bus.poll_events() == want_events, r
                want_events = []
            assert bus._rejected == want_rejected and bus._overflow == want_overflow, r
            assert bus._received[MessageKind.DIGEST] == r + 1 and bus._received[MessageKind.STATE] == 0
        assert {"bounds", "sequence", "speed"} <= set(want_rejected) and want_overflow > 0
