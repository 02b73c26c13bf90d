"""The flocking law as the onboard agent runs it: a thin stateful layer over the pure kernels.

Both laws take, per control tick, the own measured position and the neighbour table, sub-step
the model at its own step ``dt`` (so the behaviour does not change with the control rate), and
return a horizontal (or 3D) velocity command in the shared ENU frame.

- ``FieldLaw`` (default): reference-model flocking (``flockctl.model.field``): the paper's model
  on a reference state driven by the neighbours' *reference* positions, tracked by the vehicle,
  tethered to it. It publishes its reference position.
- ``PaperLaw`` (research): the paper's law on measured positions; its velocity integrator is the
  setpoint (DESIGN.md: oscillates on real PX4 - kept to study exactly that).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flockctl.agent.navigation import Steering
from flockctl.agent.table import NeighbourArrays
from flockctl.model import ModelParams, accel_agent, integrate
from flockctl.model.field import FieldParams, ReferenceState, field_agent_step
from flockctl.model.pairref import PairReference
from flockctl.model.navigation import NavParams, SteerCommand


@dataclass(frozen=True)
class LawOutput:
    vel_cmd_m_s: np.ndarray  # (m,), finite (the safety layer bounds it)
    ref_pos_m: np.ndarray | None  # (m,), the reference to publish (field law)
    accel_m_s2: np.ndarray  # (m,)
    n_neighbors: int
    flags: tuple[str, ...] = ()


MAX_STEPS_PER_TICK = 100  # a stalled process catches up at most 1 s of model time per tick


def substeps(tick_dt_s: float, model_dt_s: float) -> int:
    return max(1, int(round(tick_dt_s / model_dt_s)))


class ModelClock:
    """Advances the law's state to the flock's model time in whole model steps.

    Every agent integrates its state at the same model step and to the same model time
    (``t = now - t0`` on the swarm clock), whatever its control rate and however late a tick
    runs; so two agents' states stay comparable, which the coupling needs.
    """

    def __init__(self, dt_s: float):
        self.dt_s = dt_s
        self.t_s: float | None = None

    def reset(self, t_s: float) -> None:
        self.t_s = t_s

    def steps_to(self, t_s: float) -> list[float]:
        """Model times of the steps to take to reach ``t_s`` (possibly none)."""
        if self.t_s is None:
            self.t_s = t_s
        n = int((t_s - self.t_s) / self.dt_s + 1e-9)
        if n <= 0:
            return []
        if n > MAX_STEPS_PER_TICK:  # stalled: skip ahead rather than burn CPU catching up
            self.t_s = t_s - MAX_STEPS_PER_TICK * self.dt_s
            n = MAX_STEPS_PER_TICK
        times = [self.t_s + k * self.dt_s for k in range(n)]
        self.t_s += n * self.dt_s
        return times


class PaperLaw:
    """The paper's law on measured positions (velocity integrator = setpoint)."""

    publishes_reference = False

    def __init__(self, params: ModelParams):
        self.params = params
        self.vel: np.ndarray | None = None
        self.clock = ModelClock(params.dt_s)

    def reset(self, own_pos_m: np.ndarray, vel_m_s: np.ndarray | None = None,
              t_s: float | None = None) -> None:
        self.vel = np.zeros_like(own_pos_m) if vel_m_s is None else np.array(vel_m_s, dtype=float)
        self.clock.t_s = t_s

    def step(self, own_pos_m, own_pos0_m, nbrs: NeighbourArrays, t_s: float, tick_dt_s: float,
             migrate_m_s: np.ndarray | None = None, t0_swarm_s: float | None = None,
             steering: Steering | None = None, center0_m: np.ndarray | None = None,
             transit_m_s: np.ndarray | None = None) -> LawOutput:
        """``steering``: the commanded frame (its velocity is added, as a migration; the paper's
        law has no navigation term); without it, ``migrate_m_s`` as a constant frame velocity."""
        p = self.params
        if self.vel is None:
            self.reset(own_pos_m, t_s=t_s)
        pos = np.array(own_pos_m, dtype=float)
        acc = np.zeros_like(pos)
        c = 0
        for tk in self.clock.steps_to(t_s):
            acc, c = accel_agent(pos, nbrs.pos_m, tk, p, own_pos0_m=own_pos0_m,
                                 nbr_pos0_m=nbrs.pos0_m)
            pos, self.vel = integrate(pos, self.vel, acc, p)
            if steering is not None:
                steering.step(center0_m, p.dt_s)
        if steering is not None:
            frame_v = steering.frame.vel_m_s
        else:
            frame_v = migrate_m_s if migrate_m_s is not None else 0.0
        v = self.vel + frame_v
        return LawOutput(v, None, acc, c)


class FieldLaw:
    """Reference-model flocking (the field-stable law)."""

    publishes_reference = True

    def __init__(self, params: ModelParams, fparams: FieldParams, nav: NavParams | None = None,
                 pair_reference: bool = False):
        self.params = params
        self.fparams = fparams
        self.ref: ReferenceState | None = None
        self.clock = ModelClock(params.dt_s)
        self._last_cmd: np.ndarray | None = None
        #: the pair reference (flockctl.model.pairref) instead of the paper's global p(0)
        self.pairs = PairReference(params.radius_m) if pair_reference else None
        self._transit_disp = 0.0  # how far a late joiner's transit moved its frame (m,)
        # Without a Steering from the agent: its own, flying ``migrate_m_s`` as a command.
        self._own_steering: Steering | None = None
        self._nav = nav or NavParams()

    def reset(self, own_pos_m: np.ndarray, vel_m_s: np.ndarray | None = None,
              t_s: float | None = None) -> None:
        pos = np.array(own_pos_m, dtype=float)
        vel = np.zeros_like(pos) if vel_m_s is None else np.array(vel_m_s, dtype=float)
        self.ref = ReferenceState(pos_m=pos, vel_m_s=vel)
        self.clock.t_s = t_s
        self._last_cmd = None
        if self.pairs is not None:
            self.pairs.reset()

    def step(self, own_pos_m, own_pos0_m, nbrs: NeighbourArrays, t_s: float, tick_dt_s: float,
             migrate_m_s: np.ndarray | None = None, t0_swarm_s: float | None = None,
             steering: Steering | None = None, center0_m: np.ndarray | None = None,
             transit_m_s: np.ndarray | None = None) -> LawOutput:
        """``t0_swarm_s``: the epoch's swarm-clock time; given, neighbours' references are
        extrapolated to each model step's time (``NeighbourArrays.ref_at``).

        ``steering``: the agent's commanded frame, stepped here with every model step (its
        velocity moves the reference, its displacement places the anchor); ``center0_m``: the
        centroid of every agent's p(0) (a goto's reference point). Without ``steering`` the law
        flies ``migrate_m_s`` as a migrate command (station keeping when None)."""
        p = self.params
        if steering is None:
            if self._own_steering is None:
                self._own_steering = Steering(self._nav, np.asarray(own_pos_m).size)
            want = SteerCommand.migrate(migrate_m_s) if migrate_m_s is not None else SteerCommand()
            if want != self._own_steering.command:
                self._own_steering.command = want
            steering = self._own_steering
        if self.ref is None or not np.isfinite(self.ref.pos_m).all():
            self.reset(own_pos_m, t_s=t_s)
        flags: set[str] = set()
        info = None
        v_cmd = self._last_cmd
        for tk in self.clock.steps_to(t_s):
            nbr_ref = nbrs.ref_m if t0_swarm_s is None else nbrs.ref_at(t0_swarm_s + tk)
            if steering.joining:
                steering.join(nbr_ref, nbrs.pos0_m, center0_m, p.dt_s)
            disp, frame_v = steering.step(center0_m, p.dt_s)
            if disp is None:  # the frame is not known yet (a joiner alone): anchor where it is
                disp = self.ref.pos_m - np.asarray(own_pos0_m, dtype=float)
            if transit_m_s is not None:  # a late joiner's transit to the flock (pairref.py):
                frame_v = frame_v + transit_m_s  # its frame moves, anchor included
                self._transit_disp = self._transit_disp + transit_m_s * p.dt_s
            disp = disp + self._transit_disp
            d0 = age = None
            if self.pairs is not None:
                d0, age = self.pairs.update(nbrs.ids, self.ref.pos_m, nbr_ref, tk)
            self.ref, v_cmd, info = field_agent_step(
                self.ref, own_pos_m, own_pos0_m, nbr_ref, nbrs.pos0_m, tk, p,
                self.fparams, migrate_m_s=frame_v, nbr_meas_pos_m=nbrs.pos_m, frame_disp_m=disp,
                nbr_d0_m=d0, nbr_t_s=age,
            )
            if info.tether_active:
                flags.add("tether")
            if info.guard_active:
                flags.add("law_guard")
        if v_cmd is None:  # no model step yet this epoch: track the reference as it is
            v_cmd = self.ref.vel_m_s + self.fparams.kp_s * (self.ref.pos_m - np.asarray(own_pos_m))
        self._last_cmd = v_cmd
        acc = np.asarray(info.accel) if info is not None else np.zeros_like(v_cmd)
        n_in = int(info.n_neighbors) if info is not None else 0
        return LawOutput(np.asarray(v_cmd), self.ref.pos_m.copy(), acc, n_in, tuple(sorted(flags)))


def make_law(name: str, params: ModelParams, fparams: FieldParams, nav: NavParams | None = None,
             pair_reference: bool = False):
    """The agent's law; ``pair_reference`` (field law only): per-pair alignment references."""
    if name == "field":
        return FieldLaw(params.with_(model="position"), fparams, nav,
                        pair_reference=pair_reference or params.reference == "pair")
    return PaperLaw(params.with_(model=name))
