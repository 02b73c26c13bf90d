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


class _Sensors:
    """The position measurements of an ensemble (actual + GNSS-like bias + white noise), one
    generator per flock (seeded ``[seed, 1]``), drawn flock by flock."""

    def __init__(self, cfgs: Sequence[SimConfig]):
        self.noise = cfgs[0].noise
        self.k, self.n, self.m = len(cfgs), cfgs[0].agents, cfgs[0].dim
        self.rngs = [np.random.default_rng([c.seed, 1]) for c in cfgs]

    def draw(self, fn) -> np.ndarray:
        """``fn(rng)`` of every flock's generator, stacked (N, ...)."""
        return np.concatenate([fn(r) for r in self.rngs]) if self.k > 1 else fn(self.rngs[0])

    def start(self, state: PlantState) -> None:
        """Draw each vehicle's initial bias (the wandering bias' stationary law)."""
        noise, n, m = self.noise, self.n, self.m
        if noise.walk_m > 0:
            state.bias_m = self.draw(lambda r: r.normal(0.0, noise.walk_m, size=(n, m)))

    def measure(self, st: PlantState, tick_s: float) -> np.ndarray:
        """Every vehicle's measured position (N, m), m; the bias wanders ``tick_s`` first."""
        noise, n = self.noise, self.n
        if noise.zero:
            return st.pos_m.copy()
        rows = [slice(g * n, (g + 1) * n) for g in range(self.k)]
        if noise.walk_m > 0 and tick_s > 0:
            st.bias_m = np.concatenate([advance_bias(st.bias_m[sl], tick_s, noise, rng)
                                        for sl, rng in zip(rows, self.rngs)])
        return np.concatenate([measure(st.pos_m[sl], st.bias_m[sl], noise, rng)
                               for sl, rng in zip(rows, self.rngs)])

    def averaged_p0(self, state: PlantState, samples: int) -> np.ndarray:
        """Each agent's p(0) (N, m), m: its position averaged over ``samples`` measurements of the
        hover before the start (the white noise divided by sqrt(samples), the bias kept)."""
        noise, n, m = self.noise, self.n, self.m
        p0 = state.pos_m + state.bias_m
        if noise.white_m > 0:
            std = noise.white_m / math.sqrt(samples)
            p0 = p0 + self.draw(lambda rg: rg.normal(0.0, std, size=(n, m)))
        return p0


class _MergeTransit:
    """The merge scenario's transit (N, m), m/s, added to every agent's command: each half towards
    the other until ``merge_engage_s`` after its flock's first contact between the halves
    (``contact_s`` (k,), NaN until then)."""

    def __init__(self, cfg: SimConfig, k: int, groups: np.ndarray | None):
        n, m = cfg.agents, cfg.dim
        self.cfg, self.k = cfg, k
        self.r = cfg.model.radius_m
        self.gidx = np.repeat(np.arange(k), n)
        self.half = np.tile(merge_halves(n), k)
        self.transit = np.zeros((k * n, m))
        self.contact_s = np.full(k, np.nan)
        self.vl_meet = VerletList(self.r, 1.0, "auto", groups)

    def update(self, time_s: float, pos_m: np.ndarray, law_vel_m_s: np.ndarray) -> None:
        """Record new contacts at ``time_s`` and set the transit from the actual positions and the
        law's velocities (N, m); nothing once every flock has met and stopped its transit."""
        if not (np.isnan(self.contact_s).any() or self.transit.any()):
            return
        cfg, k, r = self.cfg, self.k, self.r
        n, m = cfg.agents, cfg.dim
        ps = self.vl_meet.pairs(pos_m)
        cross = self.half[ps.I] != self.half[ps.J]
        I, J = ps.I[cross], ps.J[cross]
        d = pos_m[J] - pos_m[I]
        met = np.unique(self.gidx[I[np.einsum("ij,ij->i", d, d) <= r * r]])
        new = met[np.isnan(self.contact_s[met])]
        if new.size:
            self.contact_s[new] = time_s
        # NaN (no contact yet): moving
        moving = ~(time_s >= self.contact_s + cfg.merge_engage_s - 1e-9)
        v = merge_transit(pos_m.reshape(k, n, m), law_vel_m_s.reshape(k, n, m), cfg.merge_speed_m_s)
        self.transit[:] = (v * moving[:, None, None]).reshape(k * n, m)


class _Recorder:
    """The samples of an ensemble (the vehicles' actual state, the metrics; the field law's
    tracking columns) and each flock's minimum separation at every model step."""

    def __init__(self, cfgs: Sequence[SimConfig], groups: np.ndarray | None):
        base = cfgs[0]
        self.cfgs = cfgs
        self.k, self.n, m = len(cfgs), base.agents, base.dim
        self.law_field = base.law == "field"
        n_samples = base.steps // base.sample_every + 1
        self.t = np.empty(n_samples)
        self.pos = np.empty((self.k, n_samples, self.n, m))
        self.vel = np.empty((self.k, n_samples, self.n, m))
        self.metrics = {c: np.empty((self.k, n_samples))
                        for c in METRIC_COLUMNS + (PLANT_COLUMNS if self.law_field else ())}
        self.gidx = np.repeat(np.arange(self.k), self.n)
        self.vl_close = VerletList(max(1.0, 2 * base.collision_m), 1.0, "auto", groups)
        self.min_sep2 = np.full(self.k, np.inf)  # m^2

    def sample(self, s: int, time_s: float, state: PlantState, info) -> None:
        """Sample ``s`` at ``time_s``; ``info``: the field law's last step (None before one)."""
        k, n, metrics = self.k, self.n, self.metrics
        r = self.cfgs[0].model.radius_m
        self.t[s] = time_s
        for g in range(k):
            sl = slice(g * n, (g + 1) * n)
            self.pos[g, s], self.vel[g, s] = state.pos_m[sl], state.vel_m_s[sl]
            fm = flock_metrics(state.pos_m[sl], state.vel_m_s[sl], r,
                               collision_m=self.cfgs[g].collision_m)
            for name, value in fm.as_dict().items():
                metrics[name][g, s] = value
            if self.law_field:
                if info is None:
                    err, teth, guard = np.zeros(n), np.zeros(n), np.zeros(n)
                else:
                    err = info.tracking_error_m[sl]
                    teth, guard = info.tether_active[sl], info.guard_active[sl]
                metrics["tracking_error_mean"][g, s] = float(err.mean())
                metrics["tracking_error_max"][g, s] = float(err.max())
                metrics["tether_active"][g, s] = float(np.count_nonzero(teth))
                metrics["guard_active"][g, s] = float(np.count_nonzero(guard))

    def track_close(self, state: PlantState) -> None:
        """Lower each flock's minimum separation to that of the current model step."""
        ps = self.vl_close.pairs(state.pos_m)
        if ps.I.size:
            d = state.pos_m[ps.J] - state.pos_m[ps.I]
            d2 = np.einsum("ij,ij->i", d, d)
            np.minimum.at(self.min_sep2, self.gidx[ps.I], d2)

    def results(self, merge: _MergeTransit | None) -> list[SimResult]:
        out = []
        for g, c in enumerate(self.cfgs):
            ms = float(np.sqrt(self.min_sep2[g])) if np.isfinite(self.min_sep2[g]) else float("nan")
            extra = {"min_separation_steps_m": ms}
            if merge is not None:
                extra["merge_contact_s"] = float(merge.contact_s[g])
            out.append(SimResult(c, self.t.copy(), self.pos[g], self.vel[g],
                                 {name: col[g] for name, col in self.metrics.items()}, extra))
        return out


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
    path's numbers on the pair kernel (a test pins it: ensembles take it; one flock of at most
    ``DENSE_STEP_MAX_N`` agents takes the all-pairs step, the same to ~1e-13 m).
    """
    base = cfgs[0]
    k, n, m = len(cfgs), base.agents, base.dim
    dt = base.model.dt_s
    inits = [initial_conditions(c, np.random.default_rng(c.seed)) for c in cfgs]
    pos0 = np.concatenate([p for p, _ in inits])
    vel0 = np.concatenate([v for _, v in inits])
    N = k * n
    groups = np.repeat(np.arange(k), n) if k > 1 else None
    noise = base.noise
    sensors = _Sensors(cfgs)
    state = PlantState.start(pos0, vel0, base.plant, NoiseParams())
    sensors.start(state)

    mig = base.migration
    mig_vec = np.zeros(m) if mig is None else mig
    sub = base.substeps
    tick_s = sub * dt
    law_field = base.law == "field"
    meas = sensors.measure(state, 0.0)
    # Each agent's p(0) (and its reference's start) is its position averaged over the hover that
    # precedes the start (DESIGN.md): ``p0_average_s`` of measurements at the control rate, so the
    # white noise is divided by sqrt(samples); the wandering bias is not averaged out.
    p0 = sensors.averaged_p0(state, max(1, int(round(base.p0_average_s / (base.substeps * dt)))))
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
    pair_ref = (_PairReference(r, base.pair_gap_s, N)
                if base.model.reference == "pair" and base.model.model != "posvel" else None)
    # Merge scenario: each half's transit, until the flock's first contact between the halves.
    merge = _MergeTransit(base, k, groups) if base.scenario == "merge" else None

    steps, every = base.steps, base.sample_every
    rec = _Recorder(cfgs, groups)
    last_info = None
    rec.sample(0, 0.0, state, last_info)
    rec.track_close(state)
    prev_pub = None
    step = 0
    tick = 0
    while step < steps:
        t_tick = step * dt
        if tick > 0:
            meas = sensors.measure(state, tick_s)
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
            if merge is not None:  # the transit moves each half's reference world (a migration)
                merge.update(t_tick, state.pos_m, ref_vel)
            for j in range(sub):
                # The reference moves with the frame's new velocity over the step, and is pinned
                # to the anchor at the step's start: X(t + dt) - X(t) = V(t + dt) dt exactly.
                disp_t = frame.disp_m
                frame = frame_step(frame, steer, center0, base.nav, dt)
                rows = (lambda x: x) if k == 1 else (lambda x: np.repeat(x, n, axis=0))
                ref_pos, ref_vel, cmd, last_info = field_batch_step(
                    ref_pos, ref_vel, meas, p0, t_tick + j * dt, base.model, fp,
                    migrate_m_s=rows(frame.vel_m_s) + (merge.transit if merge is not None else 0.0),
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
            if merge is not None:
                # after the law's update: each half's mean is exact
                merge.update(t_tick, state.pos_m, v_int)
                cmd = cmd + merge.transit
        for j in range(min(sub, steps - step)):
            state = plant_step(state, cmd, dt, base.plant)
            step += 1
            rec.track_close(state)
            if step % every == 0:
                rec.sample(step // every, step * dt, state, last_info)
                if progress is not None:
                    progress(step, steps)
        tick += 1
    return rec.results(merge)
