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

import logging
import math
from dataclasses import dataclass

import numpy as np

from flockctl import ckernel
from flockctl.agent.navigation import Steering
from flockctl.agent.table import MAX_REF_HORIZON_S, NeighbourArrays
from flockctl.model import ModelParams, accel_agent, integrate
from flockctl.model.field import FieldParams, ReferenceState, field_agent_step, guard_push
from flockctl.model.flocking import COINCIDENT_M
from flockctl.model.navigation import FrameState
from flockctl.model.pairref import PairReference
from flockctl.model.navigation import NavParams, SteerCommand

log = logging.getLogger(__name__)

#: the fused tick's model steps: "c" (``flockctl._ckernel.field_steps``) where the optional
#: extension is built, else "python" (the loop in ``FieldLaw._step_fused``); the same numbers
KERNELS = ("c", "python")
DEFAULT_KERNEL = "c" if ckernel.available() else "python"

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
        #: False: always ``step_reference`` (the equivalence test runs both)
        self.fused = True
        self.kernel = DEFAULT_KERNEL

    @property
    def kernel(self) -> str:
        """Who runs the fused tick's model steps: "c" or "python" (``KERNELS``)."""
        return self._kernel

    @kernel.setter
    def kernel(self, name: str) -> None:
        if name not in KERNELS:
            raise ValueError(f"unknown law kernel {name!r}; one of {KERNELS}")
        if name == "c" and not ckernel.available():
            raise ValueError(ckernel.CKERNEL_ERROR)
        self._kernel = name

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
        flies ``migrate_m_s`` as a migrate command (station keeping when None).

        The computation is ``_step_fused`` where it applies (2D, the frame known, no join
        transit: the steady state), else ``step_reference``, the plain composition of the
        model's kernels; the two give the same numbers (tests/agent/test_law_fused.py)."""
        steering = self._prepare(own_pos_m, t_s, migrate_m_s, steering)
        if self.fused and _fused_applies(self, own_pos_m, own_pos0_m, steering, transit_m_s):
            return self._step_fused(own_pos_m, own_pos0_m, nbrs, t_s, t0_swarm_s, steering, center0_m)
        return self.step_reference(own_pos_m, own_pos0_m, nbrs, t_s, tick_dt_s, migrate_m_s, t0_swarm_s,
                                   steering, center0_m, transit_m_s)

    def _prepare(self, own_pos_m, t_s: float, migrate_m_s, steering: Steering | None) -> Steering:
        """The frame to fly (the agent's, or the law's own flying ``migrate_m_s``), and the
        reference (re-)seeded at the vehicle when it has none or a non-finite one."""
        if steering is None:
            if self._own_steering is None:
                self._own_steering = Steering(self._nav, np.asarray(own_pos_m).size)
            want = SteerCommand.migrate(migrate_m_s) if migrate_m_s is not None else SteerCommand()
            if want != self._own_steering.command:
                self._own_steering.command = want
            steering = self._own_steering
        if self.ref is None or not np.isfinite(self.ref.pos_m).all():
            self.reset(own_pos_m, t_s=t_s)
        return steering

    def step_reference(self, own_pos_m, own_pos0_m, nbrs: NeighbourArrays, t_s: float, tick_dt_s: float,
                       migrate_m_s: np.ndarray | None = None, t0_swarm_s: float | None = None,
                       steering: Steering | None = None, center0_m: np.ndarray | None = None,
                       transit_m_s: np.ndarray | None = None) -> LawOutput:
        """``step`` as the composition of the model's kernels (``field_agent_step`` per model
        step, ``PairReference.update``, ``Steering.step``): the reference of ``_step_fused``."""
        p = self.params
        steering = self._prepare(own_pos_m, t_s, migrate_m_s, steering)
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

    def _step_fused(self, own_pos_m, own_pos0_m, nbrs: NeighbourArrays, t_s: float,
                    t0_swarm_s: float | None, steering: Steering, center0_m) -> LawOutput:
        """``step_reference`` for the steady state, fused: the own vectors as Python floats (2D),
        the neighbour rows as a few numpy operations per model step, the separation guard once
        per tick (its inputs, measured positions, do not change within the tick), the pair
        references per tick as arrays. The same operations in the same order on every number,
        so the same results (to the last bit, or within rounding where numpy sums differently).

        With ``kernel == "c"`` the model steps run in ``flockctl._ckernel.field_steps``, the loop
        below in C; everything around it (the guard, the pair dictionaries, the outputs) is
        this method's either way."""
        p, fp, nav = self.params, self.fparams, steering.nav
        dt = p.dt_s
        r2 = p.radius_m ** 2
        pair = self.pairs is not None
        position = p.model == "position"
        k_thr = p.threshold_k
        mx, my = float(own_pos_m[0]), float(own_pos_m[1])
        o0 = np.asarray(own_pos0_m, dtype=np.float64).reshape(2)
        o0x, o0y = float(o0[0]), float(o0[1])
        rp, rv = self.ref.pos_m, self.ref.vel_m_s
        px, py, vx, vy = float(rp[0]), float(rp[1]), float(rv[0]), float(rv[1])
        ids = nbrs.ids
        k = len(ids)
        pos0_rel = None if pair else np.asarray(nbrs.pos0_m, dtype=np.float64).reshape(-1, 2) - o0
        # the guard: measured positions only, the same every model step of this tick
        gx = gy = 0.0
        guard = False
        if k:
            push, guard = guard_push(np.array((mx, my)), nbrs.pos_m, fp)
            gx, gy = float(push[0]), float(push[1])
        if pair:
            ps = self.pairs
            t0d, lastd, d0d = ps.t0, ps.last_in, ps.d0
            known = np.zeros(k, dtype=bool)
            seen = np.zeros(k, dtype=bool)
            pd0 = np.full((k, 2), np.nan)
            pt0 = np.zeros(k)
            plast = np.full(k, -math.inf)
            id_list = [int(j) for j in ids]
            for row, j in enumerate(id_list):
                t0j = t0d.get(j)
                if t0j is not None:
                    known[row] = True
                    pt0[row] = t0j
                    pd0[row] = d0d[j]
                lj = lastd.get(j)
                if lj is not None:
                    plast[row] = lj
            changed = np.zeros(k, dtype=bool)
        steer_cmd = steering.command
        fx, fy = float(steering.frame.disp_m[0]), float(steering.frame.disp_m[1])
        fvx, fvy = float(steering.frame.vel_m_s[0]), float(steering.frame.vel_m_s[1])
        ash = steering.anchor_shift
        ashx, ashy = float(ash[0]), float(ash[1])
        td = self._transit_disp
        tdx, tdy = (0.0, 0.0) if np.ndim(td) == 0 and float(td) == 0.0 else (float(td[0]), float(td[1]))
        lim_f = nav.accel_m_s2 * dt
        if steer_cmd.kind == "goto" and center0_m is not None:
            c0 = np.asarray(center0_m, dtype=np.float64).reshape(2)
            c0x, c0y = float(c0[0]), float(c0[1])
            gvx, gvy = float(steer_cmd.vector[0]), float(steer_cmd.vector[1])
        elif steer_cmd.kind == "migrate":
            mvx, mvy = float(steer_cmd.vector[0]), float(steer_cmd.vector[1])
        L, kp, kx, kv = fp.tether_m, fp.kp_s, fp.nav_kx_s2, fp.nav_kv_s
        vmax, amax, nmax, cmax = p.max_speed_m_s, p.accel_limit_m_s2, fp.nav_accel_max_m_s2, fp.max_cmd_speed_m_s
        tether_any = guard_any = False
        cx = cy = ax = ay = 0.0
        count = 0
        times = self.clock.steps_to(t_s)
        steps = len(times)
        if steps and self._kernel == "c":
            if steer_cmd.kind == "migrate":
                command = (1, mvx, mvy, 0.0, 0.0)
            elif steer_cmd.kind == "goto" and center0_m is not None:
                command = (2, gvx, gvy, c0x, c0y)
            else:
                command = (0, 0.0, 0.0, 0.0, 0.0)
            state = np.array((px, py, vx, vy, fx, fy, fvx, fvy))
            f64 = np.float64
            cx, cy, ax, ay, count, tether_any = ckernel.field_steps(
                state, np.array(times, dtype=f64), np.ascontiguousarray(nbrs.ref_m, dtype=f64),
                np.ascontiguousarray(nbrs.ref_t_s, dtype=f64),
                np.ascontiguousarray(nbrs.ref_vel_m_s, dtype=f64),
                pd0 if pair else pos0_rel, pt0 if pair else None, plast if pair else None,
                known if pair else None, seen if pair else None, changed if pair else None,
                (mx, my), (o0x, o0y), (ashx, ashy), (tdx, tdy), (gx, gy), command,
                t0_swarm_s is not None, 0.0 if t0_swarm_s is None else float(t0_swarm_s),
                MAX_REF_HORIZON_S,
                (dt, r2, k_thr, position, ps.gap_s if pair else 0.0, L, kp, kx, kv, vmax, amax,
                 nmax, cmax, nav.accel_m_s2, nav.cruise_speed_m_s))
            px, py, vx, vy, fx, fy, fvx, fvy = state.tolist()
            guard_any = guard
            times = ()  # done: not the loop below
        for tk in times:
            nbr_ref = nbrs.ref_m if t0_swarm_s is None else nbrs.ref_at(t0_swarm_s + tk)
            # --- the frame (Steering.step -> frame_step): X at the step's start, V over it
            x0x, x0y = fx - ashx, fy - ashy
            if steer_cmd.kind == "migrate":
                vdx, vdy = mvx, mvy
            elif steer_cmd.kind == "goto" and center0_m is not None:
                ex, ey = gvx - (c0x + fx), gvy - (c0y + fy)
                ex = ex if math.isfinite(ex) else 0.0
                ey = ey if math.isfinite(ey) else 0.0
                dd = math.sqrt(ex * ex + ey * ey)
                h = 0.5 * nav.accel_m_s2 * dt
                brake = math.sqrt(h * h + 2.0 * nav.accel_m_s2 * dd) - h
                speed = min(min(nav.cruise_speed_m_s, brake), dd / dt)
                sc = speed / dd if dd > 1e-9 else 0.0
                vdx, vdy = ex * sc, ey * sc
            else:
                vdx = vdy = 0.0
            dvx, dvy = vdx - fvx, vdy - fvy
            n = math.sqrt(dvx * dvx + dvy * dvy)
            sc = min(1.0, lim_f / n if n > lim_f else 1.0)
            fvx, fvy = fvx + dvx * sc, fvy + dvy * sc
            fx, fy = fx + fvx * dt, fy + fvy * dt
            dispx, dispy = x0x + tdx, x0y + tdy
            # --- the paper's acceleration at the reference (accel_agent), pair references first
            t_eff = math.inf if math.isnan(tk) else float(tk)
            if k:
                diff = nbr_ref - np.array((px, py))
                with np.errstate(invalid="ignore"):
                    d2 = np.einsum("ij,ij->i", diff, diff)
                    inr = d2 <= r2
                if pair:  # PairReference.update, for every row at once
                    retake = inr & (~known | (tk - plast > ps.gap_s + 1e-9))
                    if retake.any():
                        pd0[retake] = diff[retake]
                        pt0[retake] = tk
                        known |= retake
                    plast[inr] = tk
                    seen |= inr
                    changed |= retake
            if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(vx) and math.isfinite(vy)):
                # as field_agent_step: a non-finite reference is re-seeded at the measurement
                # (the pair references above saw it as it was, as PairReference.update does)
                px, py, vx, vy = mx, my, 0.0, 0.0
                if k:
                    diff = nbr_ref - np.array((px, py))
                    with np.errstate(invalid="ignore"):
                        d2 = np.einsum("ij,ij->i", diff, diff)
                        inr = d2 <= r2
            count = int(np.count_nonzero(inr)) if k else 0
            if count:
                dcmp = diff[inr]
                dist = np.sqrt(d2[inr])
                unit = dcmp / np.maximum(dist, COINCIDENT_M)[:, None]
                acc = dcmp.sum(axis=0) - count * unit.sum(axis=0)
                if pair:
                    err = dcmp - pd0[inr]
                    tp = tk - pt0[inr]
                else:
                    err = dcmp - pos0_rel[inr]
                    tp = None
                err[~np.isfinite(err).all(axis=1)] = 0.0
                if tp is None:
                    tt = max(t_eff, dt)
                    w = max(count / tt, k_thr * count) if position else count / tt
                    acc = acc + (w * err).sum(axis=0)
                else:
                    tt = np.maximum(tp, dt)
                    w = np.maximum(count / tt, k_thr * count) if position else count / tt
                    acc = acc + (w[:, None] * err).sum(axis=0)
                ax, ay = float(acc[0]), float(acc[1])
                ax = ax if math.isfinite(ax) else 0.0
                ay = ay if math.isfinite(ay) else 0.0
                nrm = math.sqrt(ax * ax + ay * ay)
                sc = min(1.0, amax / max(nrm, 1e-300))
                ax, ay = ax * sc, ay * sc
            else:
                ax = ay = 0.0
            # --- navigation term (_nav_accel)
            ex, ey = px - (o0x + (dispx if math.isfinite(dispx) else 0.0)), py - (o0y + (dispy if math.isfinite(dispy) else 0.0))
            ex = min(max(ex if math.isfinite(ex) else 0.0, -1e6), 1e6)
            ey = min(max(ey if math.isfinite(ey) else 0.0, -1e6), 1e6)
            nx = -kx * ex - kv * min(max(vx, -1e6), 1e6)
            ny = -kx * ey - kv * min(max(vy, -1e6), 1e6)
            nx = nx if math.isfinite(nx) else 0.0
            ny = ny if math.isfinite(ny) else 0.0
            nrm = math.sqrt(nx * nx + ny * ny)
            sc = min(1.0, nmax / max(nrm, 1e-300))
            nx, ny = nx * sc, ny * sc
            # --- the paper's speed constraint, the reference's position in the moving frame
            wx, wy = vx + (ax + nx) * dt, vy + (ay + ny) * dt
            wx = wx if math.isfinite(wx) else 0.0
            wy = wy if math.isfinite(wy) else 0.0
            speed = max(math.sqrt(wx * wx + wy * wy), 1e-12)
            sc = vmax * math.tanh(speed / vmax) / speed
            vx, vy = wx * sc, wy * sc
            migx = fvx if math.isfinite(fvx) else 0.0
            migy = fvy if math.isfinite(fvy) else 0.0
            px, py = px + (vx + migx) * dt, py + (vy + migy) * dt
            # --- tether and command (_tether_and_command)
            ex, ey = px - mx, py - my
            dist_t = math.sqrt(ex * ex + ey * ey)
            if dist_t > L:
                tether_any = True
                dm = max(dist_t, 1e-300)
                ux, uy = ex / dm, ey / dm
                px, py = mx + ux * L, my + uy * L
                outward = max(vx * ux + vy * uy, 0.0)
                vx, vy = vx - outward * ux, vy - outward * uy
                ex, ey = px - mx, py - my
            cx = vx + migx + kp * ex + gx
            cy = vy + migy + kp * ey + gy
            cx = cx if math.isfinite(cx) else 0.0
            cy = cy if math.isfinite(cy) else 0.0
            nrm = math.sqrt(cx * cx + cy * cy)
            sc = min(1.0, cmax / max(nrm, 1e-300))
            cx, cy = cx * sc, cy * sc
            guard_any = guard_any or guard
        if steps:
            steering.frame = FrameState(np.array((fx, fy)), np.array((fvx, fvy)))
            self.ref = ReferenceState(np.array((px, py)), np.array((vx, vy)))
            if pair:
                for row in np.flatnonzero(changed):
                    j = id_list[row]
                    d0d[j] = pd0[row].copy()
                    t0d[j] = float(pt0[row])
                for row in np.flatnonzero(seen):
                    lastd[id_list[row]] = float(plast[row])
            v_cmd = np.array((cx, cy))
            acc_out = np.array((ax, ay))
            n_in = count
        else:
            v_cmd = self._last_cmd
            if v_cmd is None:
                v_cmd = self.ref.vel_m_s + self.fparams.kp_s * (self.ref.pos_m - np.asarray(own_pos_m))
            acc_out = np.zeros_like(v_cmd)
            n_in = 0
        self._last_cmd = v_cmd
        flags = tuple(f for f, on in (("law_guard", guard_any), ("tether", tether_any)) if on)
        return LawOutput(np.asarray(v_cmd), self.ref.pos_m.copy(), acc_out, n_in, flags)


def _fused_applies(law: FieldLaw, own_pos_m, own_pos0_m, steering: Steering, transit_m_s) -> bool:
    """Where ``_step_fused`` computes ``step_reference``: 2D, a finite own measurement and p(0),
    the frame known (not joining), no join transit, a migrate / goto / station command of 2."""
    if transit_m_s is not None or steering.joining or law.ref is None:
        return False
    own = np.asarray(own_pos_m)
    if own.shape != (2,) or not np.isfinite(own).all():
        return False
    if np.shape(own_pos0_m) != (2,) or law.ref.pos_m.shape != (2,):
        return False
    if not np.isfinite(steering.frame.disp_m).all() or not np.isfinite(steering.frame.vel_m_s).all():
        return False
    cmd = steering.command
    return cmd.kind == "station" or (cmd.vector is not None and len(cmd.vector) == 2)


def make_law(name: str, params: ModelParams, fparams: FieldParams, nav: NavParams | None = None,
             pair_reference: bool = False):
    """The agent's law; ``pair_reference`` (field law only): per-pair alignment references."""
    if name == "field":
        law = FieldLaw(params.with_(model="position"), fparams, nav,
                       pair_reference=pair_reference or params.reference == "pair")
        log.info("field law: the fused tick's model steps run in the %s kernel", law.kernel)
        return law
    return PaperLaw(params.with_(model=name))
