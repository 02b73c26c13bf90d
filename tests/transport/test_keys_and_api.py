"""Key space parsing, the memory hub's crash simulation, and the pinned public API."""

from __future__ import annotations

import asyncio
import logging
import subprocess
import sys

import pytest

import flockctl.transport as transport
from flockctl.errors import ConfigError, PayloadError
from flockctl.transport import (
    COMMAND_DEDUP_WINDOW_S,
    Command,
    CommandKind,
    KeySpace,
    MemberLeft,
    MemoryBus,
    MemoryHub,
    MessageKind,
)

from ._nets import DATUM, wait_for


def test_key_space():
    k = KeySpace("alpha")
    assert k.state(3) == "flock/alpha/state/3"
    assert k.init(3) == "flock/alpha/init/3" and k.init_all == "flock/alpha/init/*"
    assert k.epoch == "flock/alpha/epoch" and k.cmd == "flock/alpha/cmd"
    assert k.alive(3) == "flock/alpha/alive/3"
    assert k.parse("flock/alpha/state/12") == (MessageKind.STATE, 12)
    assert k.parse("flock/alpha/init/0") == (MessageKind.INITIAL, 0)
    assert k.parse("flock/alpha/epoch") == (MessageKind.EPOCH, None)
    assert k.parse("flock/alpha/cmd") == (MessageKind.COMMAND, None)
    for bad in ("flock/beta/state/1", "flock/alpha/state/x", "flock/alpha/state/01",
                "flock/alpha/state/65535", "flock/alpha/state/1/2", "flock/alpha/epoch/1",
                "flock/alpha/foo", "flock/alpha"):
        with pytest.raises(PayloadError):
            k.parse(bad)
    assert k.segment_kind("flock/alpha/state/x") is MessageKind.STATE
    assert k.segment_kind("flock/alpha/foo") is None
    assert k.parse_alive("flock/alpha/alive/4") == 4
    assert k.parse_alive("flock/alpha/alive/me") is None
    for bad in ("", "a/b", "a*", "x" * 65, "sp ace", "$x"):
        with pytest.raises(ConfigError):
            KeySpace(bad)


async def test_memory_hub_drop_simulates_a_crash():
    hub = MemoryHub()
    async with MemoryBus(hub, "alpha", 1, DATUM) as a, MemoryBus(hub, "alpha", 2, DATUM) as b:
        await wait_for(lambda: a.members() == {2})
        hub.drop(b)
        async with asyncio.timeout(2):
            while MemberLeft(2) not in a.poll_events():
                await asyncio.sleep(0)
        assert not b.publish_state(transport.AgentState(agent_id=2, seq=0, t_s=0.0, pos_enu_m=(0, 0, 0)))


def test_public_api_is_pinned():
    assert sorted(transport.__all__) == sorted([
        "AgentState", "BusCounters", "BusEvent", "COMMAND_DEDUP_WINDOW_S", "Codec", "Command", "CommandAck",
        "CommandKind", "DatumMismatch", "InitialPosition", "KeySpace", "Lifecycle", "MAX_AGENT_ID",
        "MemberJoined", "MemberLeft", "MemoryBus", "MemoryHub", "Message", "MessageKind",
        "NeighborBus", "PAYLOAD_VERSION", "StartEpoch", "StateDigest", "SwarmMismatch", "ZenohBus", "ZenohConfig",
        "new_command_id",
    ])
    for name in transport.__all__:
        assert getattr(transport, name) is not None


def test_zenoh_is_imported_only_by_its_adapter():
    code = (
        "import sys, flockctl.transport, flockctl.transport.memory_bus, flockctl.frames;"
        "assert 'zenoh' not in sys.modules, 'zenoh imported';"
        "flockctl.transport.ZenohBus; assert 'zenoh' in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


async def test_invalid_payload_log_is_rate_limited(caplog):
    clock = FakeClock()
    hub = MemoryHub()
    caplog.set_level(logging.WARNING, logger="flockctl.transport")
    async with MemoryBus(hub, "alpha", 1, DATUM, clock=clock) as a:
        for _ in range(100):
            hub.put("flock/alpha/state/3", b"junk")
        await wait_for(lambda: a.counters().invalid[MessageKind.STATE] == 100)
        lines = [r for r in caplog.records if "dropped invalid" in r.getMessage()]
        assert len(lines) == 1
        clock.t += 6.0
        hub.put("flock/alpha/state/3", b"junk")
        await wait_for(lambda: a.counters().invalid[MessageKind.STATE] == 101)
        lines = [r.getMessage() for r in caplog.records if "dropped invalid" in r.getMessage()]
        assert len(lines) == 2 and "99 similar suppressed" in lines[1]


async def test_command_dedup_window_expires():
    clock = FakeClock()
    hub = MemoryHub()
    cmd = Command(kind=CommandKind.HOLD, command_id=77)
    async with MemoryBus(hub, "alpha", None, DATUM) as gcs, MemoryBus(hub, "alpha", 1, DATUM, clock=clock) as a:
        gcs.publish_command(cmd)
        gcs.publish_command(cmd)
        await wait_for(lambda: a.counters().received[MessageKind.COMMAND] == 2)
        assert [e for e in a.poll_events() if isinstance(e, Command)] == [cmd]
        clock.t += COMMAND_DEDUP_WINDOW_S + 1.0
        gcs.publish_command(cmd)  # same id, long after: a new command (e.g. a restarted GCS)
        await wait_for(lambda: a.counters().received[MessageKind.COMMAND] == 3)
        assert [e for e in a.poll_events() if isinstance(e, Command)] == [cmd]
