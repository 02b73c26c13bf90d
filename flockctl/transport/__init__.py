"""The neighbour bus: payloads, key space, the NeighborBus port and its adapters.

    from flockctl.transport import ZenohBus, ZenohConfig, MemoryBus, MemoryHub, AgentState, ...

``ZenohBus`` is imported lazily so that ``import flockctl.transport`` does not load zenoh;
``zenoh`` is imported only by ``flockctl.transport.zenoh_bus``. See docs/zenoh.md.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from flockctl.transport.config import ZenohConfig
from flockctl.transport.keys import KeySpace
from flockctl.transport.memory_bus import MemoryBus, MemoryHub
from flockctl.transport.payloads import (
    MAX_AGENT_ID,
    PAYLOAD_VERSION,
    AgentState,
    Codec,
    Command,
    CommandAck,
    CommandKind,
    DatumMismatch,
    InitialPosition,
    Lifecycle,
    Message,
    MessageKind,
    StartEpoch,
    StateDigest,
    SwarmMismatch,
    new_command_id,
)
from flockctl.transport.port import (
    COMMAND_DEDUP_WINDOW_S,
    BusCounters,
    BusEvent,
    MemberJoined,
    MemberLeft,
    NeighborBus,
)

if TYPE_CHECKING:
    from flockctl.transport.zenoh_bus import ZenohBus

__all__ = [
    "AgentState",
    "BusCounters",
    "BusEvent",
    "COMMAND_DEDUP_WINDOW_S",
    "Codec",
    "Command",
    "CommandAck",
    "CommandKind",
    "DatumMismatch",
    "InitialPosition",
    "KeySpace",
    "Lifecycle",
    "MAX_AGENT_ID",
    "MemberJoined",
    "MemberLeft",
    "MemoryBus",
    "MemoryHub",
    "Message",
    "MessageKind",
    "NeighborBus",
    "PAYLOAD_VERSION",
    "StartEpoch",
    "StateDigest",
    "SwarmMismatch",
    "ZenohBus",
    "ZenohConfig",
    "new_command_id",
]


def __getattr__(name: str) -> Any:
    if name == "ZenohBus":
        from flockctl.transport.zenoh_bus import ZenohBus

        return ZenohBus
    raise AttributeError(f"module 'flockctl.transport' has no attribute {name!r}")
