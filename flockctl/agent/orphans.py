"""Orphans: vehicles that left the flock without being known to be on the ground. Pure.

A member stops being a flocking neighbour when its agent dies (liveliness gone), falls silent
(expired from the table), loses its autopilot link (it publishes FAULT), or publishes a stale
position. Its vehicle is then most likely still in the air - PX4 holds it after the offboard-loss
failsafe - but the flocking law no longer sees it. Every agent keeps such a member as an
**obstacle for its safety layer** (never for the flocking law, which would be pulled towards a
ghost): at its last known position, with a keep-out radius

    r(age) = guard_distance + margin + max(drift, speed) * age         (capped at max_radius_m)

where ``speed`` is its horizontal speed when last seen (from its own last positions; 0 when
not known), since it may still be flying - its agent silenced by a slow network, or its
vehicle flying on its last setpoint until PX4's offboard-loss failsafe holds it -, ``age`` is
the age of that position (the sender stamps a position with the time it was
measured, so a vehicle whose agent lost its autopilot link ages although its FAULT states keep
arriving) and ``drift`` a bound on how fast a multicopter holding
position (PX4 Hold on GNSS) wanders. It stays an obstacle until the member is *seen on the ground*
(it publishes LANDED, or an on-ground lifecycle at ground height) or *comes back* (a fresh flying
state: it is a neighbour again, which the separation guard sees at its true position).

Limits (docs/agent.md): the rule assumes the orphan holds. A vehicle that flies away (RTL on
its own, a pilot) faster than ``drift`` leaves its keep-out disc: the flock avoids an empty
region, and the vehicle is invisible where it really is; a vehicle that fell (motor failure) is
an obstacle at the height it was last seen until its agent reports it landed. The disc is
horizontal (the flock flies at one altitude) and capped, so an old orphan keeps at most a
``max_radius_m`` region clear.

**Flock loss** (``FlockLoss``): one member falling silent is an agent that died (its vehicle
holds), but when at least ``loss_fraction`` of the flock's flying members fall silent at once
(within ``loss_window_s`` of each other; two at least) the likeliest cause is a network
partition, and the members on the other side are not holding: they fly on, on their own
flocking, and no disc at their last position bounds them. Then the agent brakes (the runner
hovers where it is, the law keeps stepping) until enough of them are back, or seen landed, or
for at most ``agent.flock_loss_hold_s`` (then PX4 Hold). Why this is enough: split a flock of
``n`` into two sides of ``a`` and ``b`` members; a member of the first side sees ``b`` silent of
``n - 1``; if neither side brakes then ``a < (n - 1)/2`` and ``b < (n - 1)/2``, which cannot be
(``a + b = n``) - so at least one side brakes (a lone member always does), and a side that flies
on sees the braking side exactly where its keep-out discs assume: holding at its last position.
Both sides brake in an even split. The same argument holds for more sides: a side flies on only
if fewer than half of the others vanished from it.

Time: ``now_s`` is the caller's monotonic clock; a position's time is its receipt time minus its
age at receipt (``pos_age_s``, from the sender's stamp; the swarm clocks are synchronised).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flockctl.agent.table import FLYING  # the flock's lifecycles (the law's neighbours)
from flockctl.transport import AgentState, Lifecycle

#: lifecycles that, at ground height, mean "on the ground"
GROUNDED = (Lifecycle.IDLE, Lifecycle.ARMING, Lifecycle.LANDED, Lifecycle.FAULT, Lifecycle.LANDING)
_FLYING = frozenset(FLYING)  # disjoint from GROUNDED: a member in it is never ``on_ground``


@dataclass(frozen=True)
class OrphanParams:
    """The keep-out rule (metres, seconds)."""

    #: added to the guard distance at age 0 (room for the guard's reaction and the vehicle's lag)
    margin_m: float = 1.0
    #: bound on a holding multicopter's drift (PX4 Hold on GNSS: well under 0.1 m/s)
    drift_m_s: float = 0.1
    #: the keep-out radius never grows beyond this
    max_radius_m: float = 3.0
    #: a flying member's position older than this is stale: it becomes an obstacle
    stale_s: float = 1.0
    #: at or below this height (ENU z above the datum) a non-flying member is on the ground
    ground_height_m: float = 0.5
    #: flock loss: this share of the flying members silent at once -> brake (0: never)
    loss_fraction: float = 0.5
    #: flock loss: members count as lost "at once" if they fell silent within this window
    loss_window_s: float = 3.0


#: the speed of a member is estimated from its positions at least this far apart (s), at most
#: ``_SPEED_MAX_GAP_S`` apart (else: not known)
_SPEED_BASELINE_S = 0.2
_SPEED_MAX_GAP_S = 1.0


@dataclass(slots=True)
class _Last:
    pos_m: tuple[float, float, float]  # ENU, last known
    seen_s: float  # monotonic time that position was measured (receipt minus its age)
    lifecycle: Lifecycle
    speed_m_s: float = 0.0  # horizontal, from its own positions (0: not known)
    base_pos_m: tuple[float, float, float] | None = None  # the sample the speed is taken from
    base_s: float = math.nan


@dataclass(frozen=True)
class Obstacles:
    """The orphans now: ids (K,), last known positions (K, 3) ENU m, keep-out radii (K,) m,
    ages (K,) s."""

    ids: np.ndarray
    pos_m: np.ndarray
    radius_m: np.ndarray
    age_s: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.size)


@dataclass(frozen=True)
class FlockLoss:
    """A flock loss in progress: since when (monotonic s), the members lost (ids) and how many
    flying members are still live."""

    since_s: float
    lost: tuple[int, ...]
    n_live: int


def keep_out_radius_m(age_s: float, guard_distance_m: float, p: OrphanParams,
                      speed_m_s: float = 0.0) -> float:
    """``r(age)``: guard distance + margin + max(drift, speed) x age, capped at
    ``max_radius_m`` (a NaN or negative speed counts as 0, a NaN age as the cap). Non-decreasing
    in the age and in the speed."""
    base = guard_distance_m + p.margin_m
    cap = max(p.max_radius_m, base)
    if math.isnan(age_s):
        return cap
    if not age_s > 0:  # negative
        return base
    rate = max(p.drift_m_s, speed_m_s) if not math.isnan(speed_m_s) else p.drift_m_s
    return min(base + rate * age_s, cap)


class OrphanTracker:
    """Remembers every member's last known state and says which ones are orphans now.

    ``observe_state`` on every received state, ``obstacles`` once per tick. A member that falls
    silent (liveliness gone, expired from the table) is kept at its last known position."""

    def __init__(self, own_id: int, params: OrphanParams | None = None):
        self.own_id = own_id
        self.params = params or OrphanParams()
        self.last: dict[int, _Last] = {}
        self._loss: FlockLoss | None = None

    def observe_state(self, st: AgentState, now_s: float, now_wall_s: float) -> None:
        """A received state: ``now_s`` our monotonic clock, ``now_wall_s`` the swarm clock. The
        sender stamps a position outside flocking with the time it was measured, while flocking
        with its reference's model time (about now)."""
        if st.agent_id == self.own_id:
            return
        pos = st.pos_enu_m  # a decoded payload's tuple of floats (Python: called per state)
        if type(pos) is not tuple:
            pos = tuple(np.asarray(pos, dtype=np.float64).reshape(-1).tolist())
        if len(pos) != 3 or not (math.isfinite(pos[0]) and math.isfinite(pos[1]) and math.isfinite(pos[2])):
            return
        age = now_wall_s - st.t_s
        seen = now_s - (min(age, 1e6) if age > 0 else 0.0)  # NaN compares False: age 0
        old = self.last.get(st.agent_id)
        if old is not None and seen < old.seen_s and st.lifecycle is old.lifecycle:
            return  # not newer than the position held
        speed, base, base_s = 0.0, pos, seen
        if old is not None and old.base_pos_m is not None:
            gap = seen - old.base_s
            if 0.0 <= gap < _SPEED_BASELINE_S:
                speed, base, base_s = old.speed_m_s, old.base_pos_m, old.base_s
            elif _SPEED_BASELINE_S <= gap <= _SPEED_MAX_GAP_S:
                b = old.base_pos_m
                speed = math.hypot(pos[0] - b[0], pos[1] - b[1]) / gap
        self.last[st.agent_id] = _Last(pos, seen, st.lifecycle, speed, base, base_s)

    def on_ground(self, last: _Last) -> bool:
        return last.lifecycle is Lifecycle.LANDED or (
            last.lifecycle in GROUNDED and last.pos_m[2] <= self.params.ground_height_m)

    def obstacles(self, now_s: float, guard_distance_m: float) -> Obstacles:
        """Every member not live in the flock and not known on the ground, at its last known
        position, with the keep-out radius for that position's age."""
        p = self.params
        stale_s = p.stale_s
        ids, pos, rad, ages = [], [], [], []
        for i, last in self.last.items():  # once a tick over every member: the cheap test first
            if last.lifecycle in _FLYING:  # never on the ground (FLYING and GROUNDED are disjoint)
                if now_s - last.seen_s <= stale_s:
                    continue  # a live neighbour: the guard sees it at its true position
            elif self.on_ground(last):
                continue
            age = max(now_s - last.seen_s, 0.0)
            ids.append(i)
            pos.append(last.pos_m)
            ages.append(age)
            rad.append(keep_out_radius_m(age, guard_distance_m, p, last.speed_m_s))
        k = len(ids)
        return Obstacles(np.asarray(ids, dtype=np.int64), np.asarray(pos, dtype=np.float64).reshape(k, 3),
                         np.asarray(rad, dtype=np.float64), np.asarray(ages, dtype=np.float64))

    def flock_loss(self, now_s: float) -> FlockLoss | None:
        """The flock loss in progress, or None (module docstring). Call once per tick.

        Lost: a member last seen flying whose position went stale (silent) and is not on the
        ground. A loss starts when at least two members, and at least ``loss_fraction`` of the
        flying members (lost + live), fell silent within ``loss_window_s`` of now; it lasts,
        with the members it counts, while that share still holds - a member lost later joins
        it, one that is back (a fresh flying state) or seen on the ground leaves it."""
        p = self.params
        if not p.loss_fraction > 0:
            return None
        live, silent, recent = 0, set(), set()
        for i, last in self.last.items():
            if last.lifecycle not in _FLYING:  # (a flying lifecycle is never on the ground)
                continue
            age = now_s - last.seen_s
            if age <= p.stale_s:
                live += 1
                continue
            silent.add(i)
            if age - p.stale_s <= p.loss_window_s:  # fell silent within the window
                recent.add(i)
        held = set(self._loss.lost) & silent if self._loss is not None else set()
        lost = held | recent
        if len(lost) >= 2 and len(lost) >= p.loss_fraction * (len(lost) + live):
            since = self._loss.since_s if self._loss is not None else now_s
            self._loss = FlockLoss(since, tuple(sorted(lost)), live)
        else:
            self._loss = None
        return self._loss
