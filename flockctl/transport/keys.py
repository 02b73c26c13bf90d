"""The swarm's key space on the bus (the same for every adapter).

    flock/<swarm>/state/<id>    AgentState of agent <id>            put, best effort, express
    flock/<swarm>/init/<id>     InitialPosition p(0) of agent <id>  put, reliable; queryable
    flock/<swarm>/epoch         StartEpoch                          put, reliable; queryable
    flock/<swarm>/cmd           Command from a ground station       put, reliable
    flock/<swarm>/ack/<id>      CommandAck of agent <id>            put, reliable
    flock/<swarm>/digest        StateDigest from a relay            put, best effort
    flock/<swarm>/alive/<id>    liveliness token of agent <id>      (no payload)

``<id>`` is the decimal agent id (0..65534); ``<swarm>`` is [A-Za-z0-9_-]{1,64}.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from flockctl.errors import ConfigError, PayloadError
from flockctl.transport.payloads import MAX_AGENT_ID, MessageKind

__all__ = ["KeySpace"]

_SWARM = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_ID = re.compile(r"^(0|[1-9][0-9]{0,4})$")

_SEGMENT = {
    MessageKind.STATE: "state",
    MessageKind.INITIAL: "init",
    MessageKind.EPOCH: "epoch",
    MessageKind.COMMAND: "cmd",
    MessageKind.DIGEST: "digest",
    MessageKind.ACK: "ack",
}
_PER_AGENT = (MessageKind.STATE, MessageKind.INITIAL, MessageKind.ACK)
_KIND_OF_SEGMENT = {v: k for k, v in _SEGMENT.items()}


@dataclass(frozen=True, slots=True)
class KeySpace:
    """Keys of one swarm. Raises ConfigError on an invalid swarm name."""

    swarm: str

    def __post_init__(self) -> None:
        if not isinstance(self.swarm, str) or not _SWARM.match(self.swarm):
            raise ConfigError(
                f"swarm name {self.swarm!r} must be 1-64 characters of [A-Za-z0-9_-]", key="swarm"
            )

    @property
    def root(self) -> str:
        return f"flock/{self.swarm}"

    @property
    def all(self) -> str:
        """Every data key of the swarm (state, init, epoch, cmd)."""
        return f"flock/{self.swarm}/**"

    def state(self, agent_id: int) -> str:
        return f"flock/{self.swarm}/state/{agent_id}"

    def init(self, agent_id: int) -> str:
        return f"flock/{self.swarm}/init/{agent_id}"

    @property
    def init_all(self) -> str:
        return f"flock/{self.swarm}/init/*"

    @property
    def epoch(self) -> str:
        return f"flock/{self.swarm}/epoch"

    @property
    def cmd(self) -> str:
        return f"flock/{self.swarm}/cmd"

    @property
    def digest(self) -> str:
        return f"flock/{self.swarm}/digest"

    def ack(self, agent_id: int) -> str:
        return f"flock/{self.swarm}/ack/{agent_id}"

    def alive(self, agent_id: int) -> str:
        return f"flock/{self.swarm}/alive/{agent_id}"

    @property
    def alive_all(self) -> str:
        return f"flock/{self.swarm}/alive/*"

    def key_for(self, kind: MessageKind, agent_id: int | None = None) -> str:
        if kind in _PER_AGENT:
            return f"flock/{self.swarm}/{_SEGMENT[kind]}/{agent_id}"
        return f"flock/{self.swarm}/{_SEGMENT[kind]}"

    def segment_kind(self, key: str) -> MessageKind | None:
        """The kind named by a key's first segment under the root (even if the rest is bad)."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            return None
        return _KIND_OF_SEGMENT.get(key[len(prefix):].split("/", 1)[0])

    def parse(self, key: str) -> tuple[MessageKind, int | None]:
        """A data key -> (kind, agent id or None). Raises PayloadError on any other key."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            raise PayloadError(f"key {key!r} is outside {self.root}")
        parts = key[len(prefix):].split("/")
        kind = _KIND_OF_SEGMENT.get(parts[0])
        if kind is None:
            raise PayloadError(f"key {key!r} is not a data key of the swarm")
        if kind in _PER_AGENT:
            if len(parts) != 2 or not _ID.match(parts[1]) or int(parts[1]) > MAX_AGENT_ID:
                raise PayloadError(f"key {key!r}: expected {self.root}/{parts[0]}/<agent id>")
            return kind, int(parts[1])
        if len(parts) != 1:
            raise PayloadError(f"key {key!r}: expected {self.root}/{parts[0]}")
        return kind, None

    def parse_alive(self, key: str) -> int | None:
        """A liveliness key -> agent id, or None if it is not one of ours."""
        prefix = self.root + "/alive/"
        if not key.startswith(prefix):
            return None
        rest = key[len(prefix):]
        if not _ID.match(rest) or int(rest) > MAX_AGENT_ID:
            return None
        return int(rest)
