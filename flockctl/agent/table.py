"""The neighbour table: last-known positions of the other agents, with ages; p(0)s by id.

Fed from bus events (decoded, validated payloads); read by the control step as arrays. Time is
the caller's monotonic clock (seconds). A neighbour not heard of for ``timeout_s`` is expired; a
state older than the one held (lower sequence number from the same agent, wrap-aware) is ignored.
Pure Python + numpy; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import chain

import numpy as np

from flockctl.transport import AgentState, InitialPosition, Lifecycle

_chain = chain.from_iterable
FLYING = (Lifecycle.FLOCKING, Lifecycle.READY, Lifecycle.HOLD, Lifecycle.TAKEOFF, Lifecycle.RTL)
MAX_REF_HORIZON_S = 0.5  # how far ``NeighbourArrays.ref_at`` extrapolates a reference, at most
#: a neighbour's position older than this is not used by the flocking law (its reference cannot
#: be extrapolated that far); the separation guard still keeps away from it (docs/agent.md)
LAW_MAX_AGE_S = MAX_REF_HORIZON_S
VEL_BASELINE_S = 0.2  # a velocity is estimated from positions at least this far apart (s)
VEL_MAX_GAP_S = 1.0  # ... and at most this far apart (else unknown)


@dataclass(slots=True)
class Entry:
    agent_id: int
    seq: int
    t_s: float  # sender's swarm-clock stamp
    pos_m: tuple[float, ...]  # measured, shared ENU frame, (3,) (z = 0 if the sender is 2D)
    ref_m: tuple[float, ...] | None  # the law's reference position (dim,), if the sender has one
    lifecycle: Lifecycle
    received_s: float  # our monotonic clock
    ref_vel_m_s: tuple[float, ...] | None = None  # rate of the reference, from its last two samples
    vel_m_s: tuple[float, float, float] | None = None  # of the measured position, from its samples
    base_pos_m: tuple[float, ...] | None = None  # the sample the velocity is estimated from...
    base_t_s: float = math.nan  # ... and its stamp


@dataclass(frozen=True)
class NeighbourArrays:
    """Arrays for the control step; K = number of live neighbours. Dimension m."""

    ids: np.ndarray  # (K,)
    pos_m: np.ndarray  # (K, m) measured
    pos3_m: np.ndarray  # (K, 3) measured, full 3D (for the separation guard)
    ref_m: np.ndarray  # (K, m) reference (measured where none)
    pos0_m: np.ndarray  # (K, m) p(0); NaN where unknown
    age_s: np.ndarray  # (K,)
    ref_t_s: np.ndarray  # (K,) swarm-clock time of each reference sample
    ref_vel_m_s: np.ndarray  # (K, m) rate of each reference (0 where unknown)
    #: (K,) s, how old each measured position is: now - min(its stamp, its receipt) (the larger
    #: of the two ages: a sender's clock ahead of ours cannot make a position look fresh)
    pos_age_s: np.ndarray | None = None
    #: (K, 3) m/s, each measured position's velocity from its own samples; NaN where unknown
    vel_m_s: np.ndarray | None = None

    def ref_at(self, t_swarm_s: float, max_horizon_s: float = MAX_REF_HORIZON_S) -> np.ndarray:
        """References extrapolated to swarm time ``t_swarm_s`` (delay compensation).

        The bus delivers a reference some tens of ms after its time stamp and the agent uses it
        until the next one arrives; the paper's law has no damping, so that delay alone makes a
        reference flock oscillate (docs/agent.md). Extrapolating each reference along its own
        recent rate (a difference of two published *positions*; no velocity is exchanged)
        removes the first-order effect. The horizon is bounded.
        """
        dt = np.clip(t_swarm_s - self.ref_t_s, 0.0, max_horizon_s)
        return self.ref_m + self.ref_vel_m_s * dt[:, None]

    def usable(self, max_age_s: float = LAW_MAX_AGE_S) -> NeighbourArrays:
        """The neighbours whose positions are at most ``max_age_s`` old (all of them, ``self``,
        when none is older or the ages are unknown): the flocking law's neighbours."""
        if self.pos_age_s is None or not len(self.ids):
            return self
        keep = self.pos_age_s <= max_age_s
        if keep.all():
            return self
        vel = None if self.vel_m_s is None else self.vel_m_s[keep]
        return NeighbourArrays(self.ids[keep], self.pos_m[keep], self.pos3_m[keep], self.ref_m[keep],
                               self.pos0_m[keep], self.age_s[keep], self.ref_t_s[keep],
                               self.ref_vel_m_s[keep], self.pos_age_s[keep], vel)


def _seq_newer(new: int, old: int) -> bool:
    """u32 sequence comparison with wrap-around."""
    return 0 < ((new - old) & 0xFFFFFFFF) < 0x80000000


class NeighbourTable:
    def __init__(self, own_id: int, dim: int, timeout_s: float, max_ref_speed_m_s: float = 10.0,
                 max_entries: int = 256):
        self.own_id = own_id
        self.max_entries = max_entries  # bounded whatever the bus delivers (expired ones first)
        self.full_refused = 0
        self.max_ref_speed_m_s = max_ref_speed_m_s
        self.dim = dim
        self.timeout_s = timeout_s
        self.entries: dict[int, Entry] = {}
        self.pos0: dict[int, np.ndarray] = {}
        self.pos0_version = 0  # changes whenever ``pos0`` does (set it through the methods)
        self._pos0_cache: tuple[tuple[int, bytes], np.ndarray] | None = None
        self.epoch_id: int | None = None
        self.stale_dropped = 0
        self.out_of_order = 0

    def _vec(self, v, dim: int | None = None) -> np.ndarray:
        """``v`` as a float64 vector of ``dim`` (the first ``dim`` values; zeros appended)."""
        dim = self.dim if dim is None else dim
        if type(v) is tuple and len(v) >= dim:  # a decoded payload's tuple: one conversion
            return np.array(v[:dim], dtype=np.float64)
        a = np.asarray(v, dtype=np.float64)
        if a.shape[0] >= dim:
            return a[:dim].copy()
        out = np.zeros(dim)
        out[: a.shape[0]] = a
        return out

    def _row(self, v, dim: int) -> tuple[float, ...]:
        """``v`` as a tuple of ``dim`` Python floats: the values of ``_vec(v, dim)`` (per received
        state: no numpy object, which costs more than the arithmetic on it)."""
        if type(v) is tuple and len(v) >= dim:  # a decoded payload's tuple: its own floats
            return v if len(v) == dim else v[:dim]
        return tuple(self._vec(v, dim).tolist())

    def update_state(self, st: AgentState, now_s: float) -> bool:
        if st.agent_id == self.own_id:
            return False
        old = self.entries.get(st.agent_id)
        if old is None and len(self.entries) >= self.max_entries:
            self.expire(now_s)
            if len(self.entries) >= self.max_entries:
                self.full_refused += 1
                return False
        if old is not None and not _seq_newer(st.seq, old.seq):
            # A restarted sender starts again from a low sequence: accept if the old one is stale.
            if now_s - old.received_s < self.timeout_s:
                self.out_of_order += 1
                return False
            old = None
        ref = None if st.ref_enu_m is None else self._row(st.ref_enu_m, self.dim)
        rate = None
        if ref is not None and old is not None and old.ref_m is not None:
            gap = st.t_s - old.t_s
            if gap < 0.005:  # a re-send of the same reference sample: keep the estimate
                rate = old.ref_vel_m_s
            elif gap <= 1.0:
                # in floats, elementwise as numpy's (ref - old) / gap; the speed as the norm's
                # sum of squares by the builtin sum (numpy's dot may fuse it: at most the last bit
                # at the gate; from Python 3.12 sum compensates, which two terms never need).
                # Spelled out for 2 and 3 dims: per state, ~1 us less than the loops.
                o = old.ref_m
                if len(ref) == 2 and len(o) == 2:
                    rx, ry = (ref[0] - o[0]) / gap, (ref[1] - o[1]) / gap
                    rate, speed = (rx, ry), math.sqrt(rx * rx + ry * ry)
                elif len(ref) == 3 and len(o) == 3:
                    rx, ry, rz = (ref[0] - o[0]) / gap, (ref[1] - o[1]) / gap, (ref[2] - o[2]) / gap
                    rate, speed = (rx, ry, rz), math.sqrt(sum((rx * rx, ry * ry, rz * rz)))
                else:
                    rate = tuple([(a - b) / gap for a, b in zip(ref, o)])
                    speed = math.sqrt(sum([r * r for r in rate]))
                if not math.isfinite(speed) or speed > self.max_ref_speed_m_s:
                    rate = None
        pos = self._row(st.pos_enu_m, 3)
        vel, base, base_t = None, pos, st.t_s
        if old is not None and old.base_pos_m is not None:
            gap = st.t_s - old.base_t_s
            if 0.0 <= gap < VEL_BASELINE_S:  # too close to the base: keep the estimate and the base
                vel, base, base_t = old.vel_m_s, old.base_pos_m, old.base_t_s
            elif VEL_BASELINE_S <= gap <= VEL_MAX_GAP_S:
                b = old.base_pos_m
                vel = ((pos[0] - b[0]) / gap, (pos[1] - b[1]) / gap, (pos[2] - b[2]) / gap)
                if not math.isfinite(vel[0] + vel[1] + vel[2]) or \
                        vel[0] * vel[0] + vel[1] * vel[1] > self.max_ref_speed_m_s ** 2:
                    vel = None
        self.entries[st.agent_id] = Entry(
            st.agent_id, st.seq, st.t_s, pos, ref, st.lifecycle, now_s, rate, vel, base, base_t,
        )
        return True

    def update_initial(self, init: InitialPosition) -> bool:
        if self.epoch_id is not None and init.epoch_id != self.epoch_id:
            return False
        if init.agent_id not in self.pos0 and len(self.pos0) >= self.max_entries:
            self.full_refused += 1
            return False
        self.set_pos0(init.agent_id, self._vec(init.pos0_enu_m))
        return True

    def set_pos0(self, agent_id: int, pos0_m: np.ndarray) -> None:
        """p(0) of ``agent_id`` (own included), shape (dim,)."""
        self.pos0[agent_id] = pos0_m
        self.pos0_version += 1

    def set_epoch(self, epoch_id: int) -> None:
        if epoch_id != self.epoch_id:
            self.epoch_id = epoch_id
            self.pos0.clear()
            self.pos0_version += 1

    def remove(self, agent_id: int) -> None:
        self.entries.pop(agent_id, None)

    def expire(self, now_s: float) -> list[int]:
        gone = [i for i, e in self.entries.items() if now_s - e.received_s > self.timeout_s]
        for i in gone:
            del self.entries[i]
        self.stale_dropped += len(gone)
        return gone

    def arrays(self, now_s: float, flying_only: bool = True, now_wall_s: float | None = None) -> NeighbourArrays:
        """Live neighbours (expired ones dropped first). ``flying_only``: only agents in the air
        (a landed or faulted agent is not part of the flock). ``now_wall_s``: the swarm clock now
        (the stamps' clock), for the positions' ages (without it: their receipt ages)."""
        self.expire(now_s)
        es = [e for e in self.entries.values() if not flying_only or e.lifecycle in FLYING]
        k, m = len(es), self.dim
        ids = np.fromiter((e.agent_id for e in es), dtype=np.int64, count=k)
        if k == 0:
            z = np.empty(0)
            return NeighbourArrays(ids, np.empty((0, m)), np.empty((0, 3)), np.empty((0, m)),
                                   np.empty((0, m)), z, z.copy(), np.zeros((0, m)), z.copy(),
                                   np.empty((0, 3)))
        # one array per column from the rows (a row assignment per entry and column cost
        # ~K x 6 numpy calls per tick), each from the rows' floats in one run (np.array of a
        # list of tuples costs ~1.7x as much); the same values. The rows' lengths are fixed by
        # update_state (3; m for a reference and its rate).
        zero_m = (0.0,) * m
        pos3 = np.fromiter(_chain([e.pos_m for e in es]), np.float64, 3 * k).reshape(k, 3)
        ref = np.fromiter(_chain([e.ref_m if e.ref_m is not None else e.pos_m[:m] for e in es]),
                          np.float64, m * k).reshape(k, m)
        age = now_s - np.fromiter((e.received_s for e in es), dtype=np.float64, count=k)
        ref_t = np.fromiter((e.t_s for e in es), dtype=np.float64, count=k)
        ref_v = np.fromiter(_chain([e.ref_vel_m_s if e.ref_vel_m_s is not None and e.ref_m is not None
                                    else zero_m for e in es]), np.float64, m * k).reshape(k, m)
        pos_age = age if now_wall_s is None else np.maximum(age, now_wall_s - ref_t)
        nan3 = (math.nan,) * 3
        vel = np.fromiter(_chain([e.vel_m_s if e.vel_m_s is not None else nan3 for e in es]),
                          np.float64, 3 * k).reshape(k, 3)
        return NeighbourArrays(ids, pos3[:, :m].copy(), pos3, ref, self._pos0_of(ids), age, ref_t, ref_v,
                               pos_age, vel)

    def _pos0_of(self, ids: np.ndarray) -> np.ndarray:
        """(K, m) p(0)s of ``ids``, NaN where unknown: built again only when the p(0)s or the
        ids change (a tick's neighbours are mostly the last tick's); a fresh copy each call."""
        key = (self.pos0_version, ids.tobytes())
        if self._pos0_cache is None or self._pos0_cache[0] != key:
            nan_m, get0 = np.full(self.dim, np.nan), self.pos0.get
            self._pos0_cache = (key, np.array([get0(int(i), nan_m) for i in ids], dtype=np.float64)
                                .reshape(len(ids), self.dim))
        return self._pos0_cache[1].copy()

    def __len__(self) -> int:
        return len(self.entries)
