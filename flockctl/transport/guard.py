"""What a bus believes from strangers: sanity bounds, the per-id state gate, the epoch rule.

Decoding (``payloads``) checks that a payload is well formed; this module checks that it is
*plausible* before it reaches the neighbour table, the law or the safety layer:

- every position within ``max_distance_m`` of the datum, every state time stamp within
  ``state_window_s`` of the local clock, every velocity within ``max_command_speed_m_s``;
- :class:`StateGate`: at most ``max_neighbors`` ids tracked (a flood of fake ids cannot grow any
  table); per id, a state is newer only if measured after the held one (a replayed state is
  never newer, however often it is sent) and within ``max_seq_gap`` of its sequence number (a
  far-ahead sequence number cannot hold a slot), an id whose slot keeps being contested by
  newer-stamped states loses it (an agent restarted with a new sequence), and a
  neighbour never moves faster than ``max_neighbor_speed_m_s`` however many states arrive
  (a time credit, refilled at real time, pays for each move);
- :func:`epoch_verdict`: an epoch is newer only if its ``t0`` is later than the held one's (the id
  is a name, not an order: 0xFFFFFFFF cannot block later epochs), and only with ``t0`` in
  ``[now - epoch_max_age_s, now + epoch_max_lead_s]``.
- :func:`command_time_verdict`: a signed command sent more than ``command_window_s`` from the
  local clock is a replay, except the *running* steering command (MIGRATE / GOTO) that the
  agents re-publish with the ground station's signature for late joiners: it may be older, but
  not sent before the held epoch's ``t0 - command_window_s`` (a command of an earlier flight),
  and the bus orders steering commands by id (:func:`command_newer`), so an older one replayed
  never replaces a newer one.

Pure: time arrives as arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from flockctl.errors import ConfigError
from flockctl.transport.payloads import (
    AgentState,
    Command,
    CommandKind,
    InitialPosition,
    StartEpoch,
)

__all__ = [
    "STEER_KINDS",
    "BusLimits",
    "StateGate",
    "check_bounds",
    "command_newer",
    "command_time_verdict",
    "epoch_verdict",
]

#: The commands that stay in force until replaced (the flock's steering): the agents re-publish
#: the running one, and a bus orders them by id.
STEER_KINDS: Final = frozenset({CommandKind.MIGRATE, CommandKind.GOTO})

_U32: Final = 0xFFFFFFFF


@dataclass(frozen=True, slots=True)
class BusLimits:
    """Bounds on what a bus accepts and keeps. The defaults bound memory only; an agent's
    config (``[security]``) turns on the plausibility checks.

    Attributes:
        max_neighbors: distinct agent ids tracked (states, p(0), members); more are refused.
        max_distance_m: positions (state, reference, p(0)) farther from the datum are refused.
        state_window_s: |state time stamp - local swarm clock| above this is refused (None: off).
        max_neighbor_speed_m_s: a neighbour's position may not move faster (None: off).
        speed_credit_s: burst allowance of the speed gate, seconds of travel.
        max_seq_gap: a sequence number further ahead than this is not "newer" (u32 steps).
        contest_limit: refused states of a fresh slot before the slot is released.
        stale_s: a slot not refreshed for this long is free (the neighbour timeout).
        max_command_speed_m_s: migration velocities above this are refused.
        epoch_max_lead_s / epoch_max_age_s: accepted t0 range about the local clock (None: off).
        command_window_s: |trailer time - local clock| of a signed command above this is a replay.
        max_queued_events: events other than states pending beyond this are dropped (counted).
        max_cached_initials: p(0)s kept and served (the latest epoch's first).
    """

    max_neighbors: int = 256
    max_distance_m: float = 100_000.0
    state_window_s: float | None = None
    max_neighbor_speed_m_s: float | None = None
    speed_credit_s: float = 0.5
    max_seq_gap: int = 1000
    contest_limit: int = 10
    stale_s: float = 1.5
    max_command_speed_m_s: float = 50.0
    epoch_max_lead_s: float | None = None
    epoch_max_age_s: float | None = None
    command_window_s: float = 30.0
    max_queued_events: int = 1024
    max_cached_initials: int = 512

    def __post_init__(self) -> None:
        def num(name: str, lo: float, hi: float, optional: bool = False) -> None:
            v = getattr(self, name)
            if v is None and optional:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or not lo <= v <= hi:
                raise ConfigError(f"must be a number in [{lo:g}, {hi:g}], got {v!r}", key=name)

        for name, lo, hi in (("max_neighbors", 1, 65535), ("max_seq_gap", 1, 1 << 30),
                             ("contest_limit", 1, 10_000), ("max_queued_events", 16, 1 << 20),
                             ("max_cached_initials", 1, 65535)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ConfigError(f"must be an integer in [{lo}, {hi}], got {v!r}", key=name)
        num("max_distance_m", 1.0, 1e6)
        num("state_window_s", 0.01, 86400.0, optional=True)
        num("max_neighbor_speed_m_s", 0.1, 1000.0, optional=True)
        num("speed_credit_s", 0.0, 60.0)
        num("stale_s", 0.01, 3600.0)
        num("max_command_speed_m_s", 0.0, 1000.0)
        num("epoch_max_lead_s", 0.0, 86400.0, optional=True)
        num("epoch_max_age_s", 1.0, 365 * 86400.0, optional=True)
        num("command_window_s", 0.1, 3600.0)


def _far(vec: tuple[float, ...] | None, limit: float) -> bool:
    if vec is None:
        return False
    return math.hypot(*vec[:2]) > limit or (len(vec) > 2 and abs(vec[2]) > limit)


def _fast(vec: tuple[float, ...] | None, limit: float) -> bool:
    return vec is not None and math.hypot(*vec) > limit


def check_bounds(msg: object, limits: BusLimits, now_unix_s: float | None) -> str | None:
    """Why ``msg`` is implausible (a short reason), or None. ``now_unix_s``: the local swarm
    clock (None: time stamps are not checked)."""
    if isinstance(msg, AgentState):  # per received state: _far inlined, the same tests
        lim, pos, ref = limits.max_distance_m, msg.pos_enu_m, msg.ref_enu_m
        if (math.hypot(*pos[:2]) > lim or (len(pos) > 2 and abs(pos[2]) > lim)
                or (ref is not None and (math.hypot(*ref[:2]) > lim
                                         or (len(ref) > 2 and abs(ref[2]) > lim)))):
            return f"position beyond {limits.max_distance_m:g} m of the datum"
        if (limits.state_window_s is not None and now_unix_s is not None
                and abs(msg.t_s - now_unix_s) > limits.state_window_s):
            return f"time stamp {msg.t_s - now_unix_s:+.1f} s off the local clock"
    elif isinstance(msg, InitialPosition):
        if _far(msg.pos0_enu_m, limits.max_distance_m):
            return f"p(0) beyond {limits.max_distance_m:g} m of the datum"
    elif isinstance(msg, StartEpoch):
        if _fast(msg.migration_vel_enu_m_s, limits.max_command_speed_m_s):
            return f"migration velocity above {limits.max_command_speed_m_s:g} m/s"
    elif isinstance(msg, Command):
        if _fast(msg.vel_enu_m_s, limits.max_command_speed_m_s):
            return f"command velocity above {limits.max_command_speed_m_s:g} m/s"
        if _far(getattr(msg, "goal_enu_m", None), limits.max_distance_m):  # GOTO (issue 12)
            return f"goal beyond {limits.max_distance_m:g} m of the datum"
    return None


def epoch_verdict(known: StartEpoch | None, new: StartEpoch, limits: BusLimits,
                  now_unix_s: float | None) -> str | None:
    """None if ``new`` replaces ``known`` as the swarm's epoch, else why not ("same" for a
    resend of the held one)."""
    if known is not None and new == known:
        return "same"
    if now_unix_s is not None:
        lead, age = limits.epoch_max_lead_s, limits.epoch_max_age_s
        if lead is not None and new.t0_unix_s > now_unix_s + lead:
            return f"t0 {new.t0_unix_s - now_unix_s:.0f} s in the future"
        if age is not None and new.t0_unix_s < now_unix_s - age:
            return f"t0 {now_unix_s - new.t0_unix_s:.0f} s in the past"
    if known is None:
        return None
    if new.epoch_id == known.epoch_id:
        return "conflicting announcement of the held epoch id"
    if new.t0_unix_s <= known.t0_unix_s:
        return "not later than the held epoch"
    return None


def command_newer(a: int, b: int | None) -> bool:
    """True if command id ``a`` is newer than ``b``: ids are milliseconds of UNIX time mod 2^32
    (``new_command_id``), compared modulo 2^32 (newer within half the range); None: nothing held."""
    return b is None or (a != b and ((a - b) & _U32) < 0x80000000)


def command_time_verdict(cmd: Command, sent_unix_s: float, epoch: StartEpoch | None,
                         limits: BusLimits, now_unix_s: float) -> str | None:
    """None if a signed command's trailer time ``sent_unix_s`` is acceptable, else why not.

    Within ``command_window_s`` of the local clock: yes. Older: only a steering command
    (MIGRATE / GOTO, the one in force, re-published by the agents with the ground station's
    signature) sent after the held ``epoch``'s ``t0 - command_window_s``, i.e. during this
    flight; the bus then orders it by id against the one it holds."""
    off = sent_unix_s - now_unix_s
    window = limits.command_window_s
    if abs(off) <= window:
        return None
    if (off < 0 and cmd.kind in STEER_KINDS and epoch is not None
            and sent_unix_s >= epoch.t0_unix_s - window):
        return None
    return f"sent {off:+.1f} s off the local clock"


@dataclass(slots=True)
class _Slot:
    seq: int
    t_s: float
    pos: tuple[float, ...]
    recv_s: float
    credit_s: float
    contested: int = 0


class StateGate:
    """Per-id admission of states (the bus's; the neighbour table behind it stays small).

    ``admit(state, now_s)`` returns None (accepted) or a short reason. ``now_s`` is the bus's
    monotonic clock.
    """

    def __init__(self, limits: BusLimits):
        self.limits = limits
        self._slots: dict[int, _Slot] = {}

    def __len__(self) -> int:
        return len(self._slots)

    def __contains__(self, agent_id: object) -> bool:
        return agent_id in self._slots

    def ids(self) -> frozenset[int]:
        return frozenset(self._slots)

    def forget(self, agent_id: int) -> None:
        self._slots.pop(agent_id, None)

    def _make_room(self, now_s: float) -> bool:
        lim = self.limits
        if len(self._slots) < lim.max_neighbors:
            return True
        stale = [i for i, s in self._slots.items() if now_s - s.recv_s > lim.stale_s]
        for i in stale:
            del self._slots[i]
        return len(self._slots) < lim.max_neighbors

    def admit(self, st: AgentState, now_s: float) -> str | None:
        lim = self.limits
        slot = self._slots.get(st.agent_id)
        credit0 = lim.speed_credit_s
        if slot is not None and now_s - slot.recv_s > lim.stale_s:
            slot = None  # stale: the id is free again (a restarted agent starts a new stream)
            del self._slots[st.agent_id]
        if slot is None:
            if not self._make_room(now_s):
                return f"neighbour table full ({lim.max_neighbors} ids)"
            self._slots[st.agent_id] = _Slot(st.seq, st.t_s, st.pos_enu_m, now_s, credit0)
            return None
        gap = (st.seq - slot.seq) & _U32
        if st.t_s < slot.t_s or (st.t_s == slot.t_s and not 0 < gap <= lim.max_seq_gap):
            # Measured before the held state (or at the same instant and not a later publish of
            # it: an agent re-publishes a measurement with its new lifecycle): a replay or a
            # duplicate, whatever its sequence number says. It never counts towards
            # re-synchronising the slot, so a recorded stream replayed at any rate cannot take
            # it over (the time stamp is under the MAC with security on).
            if st.t_s < slot.t_s and 0 < gap <= lim.max_seq_gap:
                # a later publish of an older measurement (the sender's publishers crossed):
                # the held state is the newer one; refused, not a replay
                return "measured before the held state (out of order)"
            return "not newer than the held state (a replay?)"
        if gap == 0 or gap > lim.max_seq_gap:
            slot.contested += 1
            if slot.contested >= lim.contest_limit:
                # Two streams claim this id: release the slot's sequence (keep its position for
                # the speed gate), so a far-ahead forger cannot hold it against the real agent.
                slot.seq, slot.t_s = st.seq, st.t_s
                slot.contested = 0
                return "contested id: slot re-synchronised"
            return "older or far-ahead sequence number (a second sender with this id?)"
        if lim.max_neighbor_speed_m_s is not None:
            # Never a teleport, however many states say so: the slot frees only when stale.
            credit = min(slot.credit_s + (now_s - slot.recv_s), credit0)
            d = math.dist(st.pos_enu_m, slot.pos) if len(st.pos_enu_m) == len(slot.pos) else math.inf
            need = d / lim.max_neighbor_speed_m_s
            if need > credit:
                return f"moved {d:.2f} m faster than {lim.max_neighbor_speed_m_s:g} m/s"
            slot.credit_s = credit - need
        slot.seq, slot.t_s, slot.pos, slot.recv_s = st.seq, st.t_s, st.pos_enu_m, now_s
        slot.contested = 0
        return None
