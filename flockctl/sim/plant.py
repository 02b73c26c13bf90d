"""The vehicle-model (plant) path: law -> held command -> plant -> actual state -> measurement,
with the pair reference and the late join's transit."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from flockctl.model import VerletList, accel_batch, flock_metrics, saturate_speed
from flockctl.model.field import extrapolate_references, field_batch_step
from flockctl.model.metrics import METRIC_COLUMNS
from flockctl.model.navigation import FrameState, anchor_centroid, frame_step
from flockctl.model.plant import NoiseParams, PlantState, advance_bias, measure, plant_step
from flockctl.sim.config import SimConfig
from flockctl.sim.result import ProgressFn, SimResult
from flockctl.sim.scenario import initial_conditions, merge_halves, merge_transit

#: extra metric columns of plant runs (field law: reference tracking)
PLANT_COLUMNS = ("tracking_error_mean", "tracking_error_max", "tether_active", "guard_active")


class _PairReference:
    """The ``pair`` reference: each candidate pair's offset and time origin, taken when the pair
    comes within r (at t = 0: the initial offset, as the global reference), and re-taken when it
    meets again after more than ``gap_s`` out of range (or after it left the candidate list).

    ``update(pairs, pos, t)`` returns ``(pair_d0_m (P, m), pair_t_s (P,))`` for ``accel_batch``.
    """

    def __init__(self, radius_m: float, gap_s: float, n: int):
        self.r2 = radius_m ** 2
        self.gap_s = gap_s
        self.n = n
        self.version = None
        self.keys = np.empty(0, dtype=np.int64)
        self.d0 = np.empty((0, 0))
        self.t0 = np.empty(0)
        self.last_in = np.empty(0)

    def update(self, ps, pos: np.ndarray, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        m = pos.shape[1]
        keys = ps.I.astype(np.int64) * self.n + ps.J
        if self.keys.size == 0 or keys.size != self.keys.size or not np.array_equal(keys, self.keys):
            order = np.argsort(self.keys)
            sk = self.keys[order]
            idx = np.searchsorted(sk, keys)
            idx_c = np.minimum(idx, max(sk.size - 1, 0))
            found = (sk.size > 0) & (sk[idx_c] == keys) if sk.size else np.zeros(keys.size, dtype=bool)
            src = order[idx_c] if sk.size else idx_c
            d0 = np.full((keys.size, m), np.nan)
            t0 = np.full(keys.size, np.nan)
            last = np.full(keys.size, -np.inf)
            if sk.size:
                d0[found] = self.d0[src[found]]
                t0[found] = self.t0[src[found]]
                last[found] = self.last_in[src[found]]
            self.keys, self.d0, self.t0, self.last_in = keys, d0, t0, last
        d = pos[ps.J] - pos[ps.I]
        inr = np.einsum("ij,ij->i", d, d) <= self.r2
        enter = inr & (np.isnan(self.t0) | (t_s - self.last_in > self.gap_s + 1e-9))
        self.d0[enter] = d[enter]
        self.t0[enter] = t_s
        self.last_in[inr] = t_s
        tp = np.where(np.isnan(self.t0), t_s, t_s - self.t0)
        return self.d0, tp


def run_plant(cfgs: Sequence[SimConfig], progress: ProgressFn | None) -> list[SimResult]:
    """The vehicle-model path: law -> (held) command -> plant -> actual state -> measurement.

    Per control tick (every ``substeps`` model steps), at time ``t``:
      1. every vehicle's position is measured (actual + GNSS-like bias + white noise);
      2. the law advances ``substeps`` model steps on the held measurements:
         - paper law: ``a`` from the measured positions (and, for posvel, the vehicles' actual
           velocities), the integrator ``v <- tanh-sat(v + a dt)`` per step; command ``v + v_mig``;
         - field law: ``field_batch_step`` per step, each agent seeing the others' references as
           published at the tick; the command is the last step's;
      3. the plant advances ``substeps`` model steps with that command held.
    Metrics, ``pos`` and ``vel`` are the vehicles' actual state. With the ideal plant, exact
    measurements, no migration and one step per tick, the paper's law gives exactly the ``Flock``
    path's numbers (a test pins it).
    """
    base = cfgs[0]
    k, n, m = len(cfgs), base.agents, base.dim
    dt = base.model.dt_s
    inits = [initial_conditions(c, np.random.default_rng(c.seed)) for c in cfgs]
    pos0 = np.concatenate([p for p, _ in inits])
    vel0 = np.concatenate([v for _, v in inits])
    N = k * n
    groups = np.repeat(np.arange(k), n) if k > 1 else None
    gidx = np.repeat(np.arange(k), n)
    noise_rngs = [np.random.default_rng([c.seed, 1]) for c in cfgs]
    noise = base.noise

    def draw(fn):
        return np.concatenate([fn(r) for r in noise_rngs]) if k > 1 else fn(noise_rngs[0])

    state = PlantState.start(pos0, vel0, base.plant, NoiseParams())
    if noise.walk_m > 0:
        state.bias_m = draw(lambda r: r.normal(0.0, noise.walk_m, size=(n, m)))

    def measure_all(st: PlantState, tick_s: float) -> np.ndarray:
        if noise.zero:
            return st.pos_m.copy()
        if noise.walk_m > 0 and tick_s > 0:
            st.bias_m = np.concatenate([
                advance_bias(st.bias_m[g * n:(g + 1) * n], tick_s, noise, noise_rngs[g]) for g in range(k)])
        return np.concatenate([
            measure(st.pos_m[g * n:(g + 1) * n], st.bias_m[g * n:(g + 1) * n], noise, noise_rngs[g])
            for g in range(k)])

    mig = base.migration
    mig_vec = np.zeros(m) if mig is None else mig
    sub = base.substeps
    tick_s = sub * dt
    law_field = base.law == "field"
    meas = measure_all(state, 0.0)
    # Each agent's p(0) (and its reference's start) is its position averaged over the hover that
    # precedes the start (DESIGN.md): ``p0_average_s`` of measurements at the control rate, so the
    # white noise is divided by sqrt(samples); the wandering bias is not averaged out.
    n_avg = max(1, int(round(base.p0_average_s / (base.substeps * dt))))
    p0 = state.pos_m + state.bias_m
    if noise.white_m > 0:
        p0 = p0 + draw(lambda rg: rg.normal(0.0, noise.white_m / math.sqrt(n_avg), size=(n, m)))
    # The law's state.
    v_int = vel0.copy()
    ref_pos, ref_vel = p0.copy(), vel0.copy()
    fp = base.field
    r = base.model.radius_m
    skin = 1.0 + 2.0 * (4.0 * noise.white_m + 2.0 * noise.walk_m)
    # held/extrapolated neighbours are within 2 (v_max + |v_mig|) T of the tick's references
    # Field law: the commanded frame (navigation), one per flock of the ensemble (rows (N, m)).
    steer = base.steer
    frame = FrameState.rest(m) if k == 1 else FrameState(np.zeros((k, m)), np.zeros((k, m)))
    center0 = np.stack([anchor_centroid(p0[g * n:(g + 1) * n]) for g in range(k)]) if k > 1 \
        else anchor_centroid(p0)
    frame_speed = max(float(np.linalg.norm(mig_vec)), base.nav.cruise_speed_m_s if base.goto_m else 0.0)
    vl_law = VerletList(r + 2.0 * (base.model.max_speed_m_s + frame_speed) * tick_s
                        if law_field else r, skin, "auto", groups)
    vl_guard = VerletList(max(fp.guard_distance_m, 1e-6), skin, "auto", groups)
    close_m = max(1.0, 2 * base.collision_m)
    vl_close = VerletList(close_m, 1.0, "auto", groups)
    min_sep_steps = np.full(k, np.inf)
    pair_ref = (_PairReference(r, base.pair_gap_s, N)
                if base.model.reference == "pair" and base.model.model != "posvel" else None)
    # Merge scenario: each half's transit, until the flock's first contact between the halves.
    merge = base.scenario == "merge"
    if merge:
        half = np.tile(merge_halves(n), k)
        transit = np.zeros((N, m))
        contact_s = np.full(k, np.nan)
        vl_meet = VerletList(r, 1.0, "auto", groups)

    def check_contact(time_s: float) -> None:
        ps = vl_meet.pairs(state.pos_m)
        cross = half[ps.I] != half[ps.J]
        I, J = ps.I[cross], ps.J[cross]
        d = state.pos_m[J] - state.pos_m[I]
        met = np.unique(gidx[I[np.einsum("ij,ij->i", d, d) <= r * r]])
        new = met[np.isnan(contact_s[met])]
        if new.size:
            contact_s[new] = time_s
        moving = ~(time_s >= contact_s + base.merge_engage_s - 1e-9)  # NaN (no contact yet): moving
        transit[:] = (merge_transit(state.pos_m.reshape(k, n, m), v_int.reshape(k, n, m),
                                    base.merge_speed_m_s) * moving[:, None, None]).reshape(N, m)

    steps, every = base.steps, base.sample_every
    n_samples = steps // every + 1
    t = np.empty(n_samples)
    pos = np.empty((k, n_samples, n, m))
    vel = np.empty((k, n_samples, n, m))
    metrics = {c: np.empty((k, n_samples)) for c in METRIC_COLUMNS + (PLANT_COLUMNS if law_field else ())}
    last_info = None

    def sample(s: int, time_s: float) -> None:
        t[s] = time_s
        for g in range(k):
            sl = slice(g * n, (g + 1) * n)
            pos[g, s], vel[g, s] = state.pos_m[sl], state.vel_m_s[sl]
            fm = flock_metrics(state.pos_m[sl], state.vel_m_s[sl], r, collision_m=cfgs[g].collision_m)
            for name, value in fm.as_dict().items():
                metrics[name][g, s] = value
            if law_field:
                if last_info is None:
                    err, teth, guard = np.zeros(n), np.zeros(n), np.zeros(n)
                else:
                    err = last_info.tracking_error_m[sl]
                    teth, guard = last_info.tether_active[sl], last_info.guard_active[sl]
                metrics["tracking_error_mean"][g, s] = float(err.mean())
                metrics["tracking_error_max"][g, s] = float(err.max())
                metrics["tether_active"][g, s] = float(np.count_nonzero(teth))
                metrics["guard_active"][g, s] = float(np.count_nonzero(guard))

    def track_close() -> None:
        ps = vl_close.pairs(state.pos_m)
        if ps.I.size:
            d = state.pos_m[ps.J] - state.pos_m[ps.I]
            d2 = np.einsum("ij,ij->i", d, d)
            np.minimum.at(min_sep_steps, gidx[ps.I], d2)

    sample(0, 0.0)
    track_close()
    prev_pub = None
    step = 0
    tick = 0
    while step < steps:
        t_tick = step * dt
        if tick > 0:
            meas = measure_all(state, tick_s)
        if law_field:
            held = ref_pos.copy()
            prev = prev_pub if (base.field_extrapolate and sub > 1 and prev_pub is not None) else None
            prev_pub = held

            def held_at(j: int, _h=held, _p=prev) -> np.ndarray:
                if _p is None or j == 0:
                    return _h
                return extrapolate_references(_h, _p, tick_s, j * dt)

            ps = vl_law.pairs(ref_pos)
            gps = vl_guard.pairs(meas) if fp.guard_distance_m > 0 else None
            d0 = tp = None
            if pair_ref is not None:  # the pair reference on the references, once per tick
                d0, tp = pair_ref.update(ps, ref_pos, t_tick)
            if merge:  # the transit moves each half's reference world, as a migration does
                v_int = ref_vel
                if np.isnan(contact_s).any() or transit.any():
                    check_contact(t_tick)
            for j in range(sub):
                # The reference moves with the frame's new velocity over the step, and is pinned
                # to the anchor at the step's start: X(t + dt) - X(t) = V(t + dt) dt exactly.
                disp_t = frame.disp_m
                frame = frame_step(frame, steer, center0, base.nav, dt)
                rows = (lambda x: x) if k == 1 else (lambda x: np.repeat(x, n, axis=0))
                ref_pos, ref_vel, cmd, last_info = field_batch_step(
                    ref_pos, ref_vel, meas, p0, t_tick + j * dt, base.model, fp,
                    migrate_m_s=rows(frame.vel_m_s) + (transit if merge else 0.0),
                    held_ref_pos_m=held_at(j), guard_pos_m=meas, pairs=ps, guard_pairs=gps,
                    frame_disp_m=rows(disp_t), pair_d0_m=d0,
                    pair_t_s=None if tp is None else tp + j * dt)
        else:
            if pair_ref is not None:
                ps = vl_law.pairs(meas)
                d0, tp = pair_ref.update(ps, meas, t_tick)
                res = accel_batch(meas, t_tick, base.model, pairs=ps, pair_d0_m=d0, pair_t_s=tp)
            else:
                res = accel_batch(meas, t_tick, base.model, pos0_m=p0, vel_m_s=state.vel_m_s,
                                  pairs=vl_law.pairs(meas))
            for j in range(sub):
                v_int = saturate_speed(v_int + res.accel * dt, base.model.max_speed_m_s)
            cmd = v_int + mig_vec
            if merge:
                if np.isnan(contact_s).any() or transit.any():
                    check_contact(t_tick)  # after the law's update: each half's mean is exact
                cmd = cmd + transit
        for j in range(min(sub, steps - step)):
            state = plant_step(state, cmd, dt, base.plant)
            step += 1
            track_close()
            if step % every == 0:
                sample(step // every, step * dt)
                if progress is not None:
                    progress(step, steps)
        tick += 1
    out = []
    for g, c in enumerate(cfgs):
        ms = float(np.sqrt(min_sep_steps[g])) if np.isfinite(min_sep_steps[g]) else float("nan")
        extra = {"min_separation_steps_m": ms}
        if merge:
            extra["merge_contact_s"] = float(contact_s[g])
        out.append(SimResult(c, t.copy(), pos[g], vel[g], {name: col[g] for name, col in metrics.items()},
                             extra))
    return out

