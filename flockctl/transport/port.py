"""The NeighborBus port: what the agent loop needs from the neighbour bus.

Adapters: :class:`~flockctl.transport.zenoh_bus.ZenohBus` (real Zenoh) and
:class:`~flockctl.transport.memory_bus.MemoryBus` (in-process, for fast tests). Both pass the
contract suite in ``tests/transport/test_bus_contract.py``.

Semantics every adapter keeps:
- ``async with bus:`` opens and closes it (closing is bounded; it never hangs).
- A bus never delivers its own publications back to itself.
- Received messages are decoded and validated (see ``payloads``); invalid ones are dropped,
  counted per kind in :meth:`NeighborBus.counters` and logged (rate-limited); a message from
  another datum is logged as such.
- Events (messages and membership changes) arrive in one FIFO, consumed on the bus's event loop
  with :meth:`next_event`, ``async for ev in bus.events()`` or :meth:`poll_events`.
- Commands are delivered only if ``cmd.applies_to(bus.agent_id)``, and each ``command_id`` once
  while it keeps being resent (an id is forgotten :data:`COMMAND_DEDUP_WINDOW_S` after it was
  last seen). Steering commands (MIGRATE / GOTO) are ordered by id: each delivered once, an
  older one never after a newer one. A StartEpoch is delivered once per epoch id.
- Every bus keeps the running steering command as it received it (the ground station's
  signature included), serves it to late joiners (:meth:`query_command`) and re-publishes it
  unchanged on request (:meth:`repeat_command`): a bus never seals a command it did not issue.
- Every bus keeps the latest p(0) of every agent it has heard (its own included) and the latest
  epoch, and serves them to late joiners: :meth:`query_initial` / :meth:`query_epoch`.
- Membership: a bus with an ``agent_id`` announces itself with a liveliness token; every bus
  reports others' tokens as :class:`MemberJoined` / :class:`MemberLeft` events and in
  :meth:`members`.
- Large swarms (adapters' ``state_source="digest"`` / ``relay_period_s``): neighbours' states
  arrive from a relay's StateDigest instead of one sample each, as the same AgentState events.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Protocol, Self, TypeAlias, runtime_checkable

from flockctl.transport.payloads import (
    AgentState,
    Command,
    CommandAck,
    InitialPosition,
    MessageKind,
    StartEpoch,
)

__all__ = [
    "NeighborBus",
    "MemberJoined",
    "MemberLeft",
    "BusEvent",
    "BusCounters",
    "COMMAND_DEDUP_WINDOW_S",
]

#: A command id seen again within this time (bus clock) is a resend and is not delivered again.
COMMAND_DEDUP_WINDOW_S = 60.0


@dataclass(frozen=True, slots=True)
class MemberJoined:
    """Agent ``agent_id`` joined or came back: its liveliness token appeared (with security on,
    together with a state of it that the bus authenticated and admitted)."""

    agent_id: int


@dataclass(frozen=True, slots=True)
class MemberLeft:
    """Agent ``agent_id``'s liveliness token vanished (closed, crashed, or unreachable)."""

    agent_id: int


#: What a bus delivers. CommandAck only to an observer's bus (agent id None: a ground station).
BusEvent: TypeAlias = (AgentState | InitialPosition | StartEpoch | Command | CommandAck | MemberJoined
                       | MemberLeft)


def _zeros() -> dict[MessageKind, int]:
    return {k: 0 for k in MessageKind}


@dataclass(frozen=True, slots=True)
class BusCounters:
    """A snapshot of a bus's counters.

    Attributes:
        received: valid messages received, per kind (before de-duplication).
        invalid: payloads dropped as invalid, per kind of the key they arrived on (garbage,
            bad version/range/NaN, wrong dims, key/payload mismatch, another swarm or datum).
        datum_mismatch: of the invalid ones, those from another datum.
        duplicates: commands/epochs/p(0)s already delivered (resends), not delivered again.
        overflow: states dropped because the event queue was full (consumer too slow).
        published: messages this bus published, per kind.
        rejected: well-formed payloads refused after decoding, by reason: "auth" (no or bad
            trailer, security on), "replay" (trailer time off the window), "bounds" (a position,
            time stamp or velocity beyond ``BusLimits``), "sequence" (older / far-ahead sequence
            number: a second sender with that id), "speed" (a neighbour moving faster than a
            vehicle flies), "full" (table bounds), "epoch" (not a later, plausible epoch), "stale" (a MIGRATE / GOTO
            older than the running one).
    """

    received: Mapping[MessageKind, int] = field(default_factory=_zeros)
    invalid: Mapping[MessageKind, int] = field(default_factory=_zeros)
    datum_mismatch: int = 0
    duplicates: int = 0
    overflow: int = 0
    published: Mapping[MessageKind, int] = field(default_factory=_zeros)
    rejected: Mapping[str, int] = field(default_factory=dict)


@runtime_checkable
class NeighborBus(Protocol):
    """The neighbour bus of one agent (or of an observer: ``agent_id`` None)."""

    @property
    def swarm(self) -> str:
        """The swarm name (key space ``flock/<swarm>/...``)."""
        ...

    @property
    def agent_id(self) -> int | None:
        """This bus's agent id; None for an observer (ground station, recorder)."""
        ...

    async def __aenter__(self) -> Self:
        """Open: session, subscriptions, queryables, liveliness token. BusError on failure."""
        ...

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Close within a bounded time; never raises on close."""
        ...

    def publish_state(self, state: AgentState) -> bool:
        """Publish own state (best effort, never blocks, never raises).

        Returns False if the state was not sent: invalid (NaN, range, dims) or bus not open.
        """
        ...

    def publish_initial(self, initial: InitialPosition) -> None:
        """Publish a p(0) (reliable) and keep serving it. PayloadError / BusError."""
        ...

    def publish_start(self, epoch: StartEpoch) -> None:
        """Announce a start epoch (reliable) and keep serving it. PayloadError / BusError."""
        ...

    def publish_command(self, command: Command) -> None:
        """Send a ground-station command (reliable). PayloadError / BusError."""
        ...

    def repeat_command(self, command_id: int) -> bool:
        """Re-publish the running steering command ``command_id`` as this bus received it (its
        payload and trailer unchanged). False if it holds no such command (nothing sent)."""
        ...

    def held_command(self) -> Command | None:
        """The running steering command (the newest MIGRATE / GOTO this bus accepted), or None."""
        ...

    def acked_by(self, command_id: int) -> frozenset[int]:
        """The agents that acknowledged command ``command_id`` (an observer's bus; an agent's
        bus acknowledges the commands it receives and collects none)."""
        ...

    async def next_event(self) -> BusEvent:
        """Wait for the next event (wrap in asyncio.timeout to bound it).

        Raises BusError once the bus is closed (also in a task already waiting)."""
        ...

    def poll_events(self, max_events: int | None = None) -> list[BusEvent]:
        """Every event pending now (at most ``max_events``), without waiting."""
        ...

    def events(self) -> AsyncIterator[BusEvent]:
        """``async for event in bus.events():`` until the bus closes (or the task is cancelled)."""
        ...

    def members(self) -> frozenset[int]:
        """Agent ids whose liveliness token is currently seen (never this bus's own id)."""
        ...

    def initials(self, epoch_id: int | None = None) -> dict[int, InitialPosition]:
        """The p(0)s this bus has heard or been answered so far (no query), by id: the latest of
        each agent; ``epoch_id``: only that epoch's."""
        ...

    async def query_initial(
        self, timeout_s: float = 1.0, epoch_id: int | None = None
    ) -> dict[int, InitialPosition]:
        """Every agent's p(0) known on the bus (own included, as neighbours kept it), by id.

        ``epoch_id``: only that epoch's; default: the latest epoch of each agent. Bounded by
        ``timeout_s``. Results are also kept by this bus (and so served to others).
        """
        ...

    async def query_epoch(self, timeout_s: float = 1.0) -> StartEpoch | None:
        """The latest start epoch known on the bus (highest epoch id), or None."""
        ...

    async def query_command(self, timeout_s: float = 1.0) -> Command | None:
        """Ask the others for the running steering command (after :meth:`query_epoch`: a signed
        one sent before the window is believed only within the held epoch). Each answer is
        delivered as a received command would be; returns :meth:`held_command`."""
        ...

    def counters(self) -> BusCounters:
        """A snapshot of the counters."""
        ...
