"""The field law: reference-model flocking. Pure numpy.

Each agent ``i`` runs the paper's position-based model (``params.model``: ``position`` or
``nothreshold``) on a *reference* state ``(p_ref_i, v_ref_i)``, driven by its neighbours'
*reference* positions and their ``p(0)``, and its vehicle tracks the reference with a velocity
setpoint. One model step ``dt`` of agent ``i``::

    a_i      = paper's acceleration at p_ref_i from {p_ref_j} and {p_j(0)}        (accel_agent)
    a_nav_i  = clip(-k_x (p_ref_i - p_i(0) - X) - k_v v_ref_i, a_nav_max)        (navigation)
    v_ref_i <- v_max tanh(|v_ref_i + (a_i + a_nav_i) dt| / v_max) (...)/|...|   (the paper's update)
    p_ref_i <- p_ref_i + (v_ref_i + V) dt                       (the commanded frame moves at V)
    tether:   if |p_ref_i - p_meas_i| > L: p_ref_i <- p_meas_i + L e/|e|, and the outward component
              of v_ref_i is removed                       (the reference never runs away, L = tether_m)
    v_cmd_i  = v_ref_i + V + k_p (p_ref_i - p_meas_i) + g_i                            (tracking)
    g_i      = k_g sum_{j: |q_ij| < d_g} (d_g - |q_ij|) q_ij / |q_ij|,  q_ij = p_meas_i - p_meas_j
                                                          (separation guard on measured positions)
    |v_cmd_i| <= max_cmd_speed_m_s

Why this shape (docs/model.md has the derivation): the reference world is the paper's ideal
model, so it keeps the paper's behaviour (alignment, rigid compact formation); the vehicles only
*follow* it, and a follower loop ``tau s^2 + s + k_p`` is stable for every lag ``tau`` and gain
``k_p > 0``, whereas the paper's law closed through a lagging vehicle (``tau s^3 + s^2 + lambda``)
is unstable for every lag. Migration is added outside the model because the law depends only on
relative positions, so a common frame velocity leaves the internal dynamics exactly the paper's,
whereas an in-model migration term is throttled by the per-step tanh drag. The commanded frame
``(X, V)`` (``flockctl.model.navigation``: station keeping, migrate, goto) is the same on every
agent; the navigation term pins each reference to its anchor ``p_i(0) + X`` and damps its model
velocity, which removes the flock's own drift (the paper's law is not reciprocal and propels
itself) and makes ``V`` the flock's velocity (docs/model.md section 3.5). ``k_x = k_v = 0``: the
reference world is exactly the paper's model.

Only positions travel between agents: the reference position (and, for the guard, the measured
position). No velocity is exchanged; the own velocity estimate is not needed.

Non-finite input: a non-finite own measurement => the reference is held (not advanced) and the
command is zero (the vehicle holds; ``FieldInfo.holding``); a non-finite reference is re-seeded
at the measured position with zero velocity; non-finite neighbour rows take part in nothing; a
non-finite ``p(0)`` gives that pair no alignment term; ``t`` NaN is treated as late (threshold
weight), a non-finite migration as zero. The command is always finite and bounded.

Shapes: ``(m,)`` vectors and ``(K, m)`` / ``(N, m)`` arrays, metres, m/s, one shared frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flockctl.errors import ParameterError
from flockctl.model.flocking import COINCIDENT_M, PairSet, _alignment_weight, accel_agent, clip_norm, saturate_speed
from flockctl.model.neighbors import find_pairs
from flockctl.model.params import ModelParams

FIELD_INNER_MODELS = ("position", "nothreshold")


@dataclass(frozen=True)
class FieldParams:
    """Gains and limits of the field law (defaults: the values measured on PX4 SITL)."""

    #: k_p, tracking gain (1/s): 1-1.5 measured best on PX4 (0.5 too soft, 2 rings)
    kp_s: float = 1.0
    #: L, the reference never runs further than this from the measured vehicle (m)
    tether_m: float = 3.0
    #: d_g, the guard acts on measured neighbours closer than this (m); 0 disables it
    guard_distance_m: float = 1.2
    #: k_g, guard gain (1/s): push of k_g (d_g - d) m/s away from each too-close neighbour
    guard_gain_s: float = 3.0
    #: bound on |v_cmd| (m/s)
    max_cmd_speed_m_s: float = 5.0
    #: k_x, navigation: spring of each reference towards its anchor p_i(0) + X (1/s^2); with
    #: nav_kv_s 0 and this 0 the navigation term is off (the flock drifts on its own)
    nav_kx_s2: float = 1.0
    #: k_v, navigation: damping of the reference's model velocity (1/s)
    nav_kv_s: float = 2.0
    #: bound on |a_nav| (m/s^2)
    nav_accel_max_m_s2: float = 5.0

    def __post_init__(self) -> None:
        for name in ("kp_s", "tether_m", "guard_distance_m", "guard_gain_s", "max_cmd_speed_m_s",
                     "nav_kx_s2", "nav_kv_s", "nav_accel_max_m_s2"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(name, f"must be a number, got {value!r}")
            if not math.isfinite(value) or value < 0:
                raise ParameterError(name, f"must be finite and >= 0, got {value!r}")
        for name in ("kp_s", "tether_m", "max_cmd_speed_m_s", "nav_accel_max_m_s2"):
            if getattr(self, name) <= 0:
                raise ParameterError(name, f"must be > 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class ReferenceState:
    """One agent's reference: position ``pos_m`` (m,) and model velocity ``vel_m_s`` (m,).

    ``vel_m_s`` is the paper model's velocity in the frame moving at ``v_mig``.
    """

    pos_m: np.ndarray
    vel_m_s: np.ndarray

    @classmethod
    def start(cls, meas_pos_m: np.ndarray, vel_m_s: np.ndarray | None = None) -> "ReferenceState":
        """The reference at the start: at the measured position, with ``vel_m_s`` (default 0)."""
        p = np.array(meas_pos_m, dtype=np.float64)
        v = np.zeros_like(p) if vel_m_s is None else np.array(vel_m_s, dtype=np.float64)
        return cls(p, v)


@dataclass(frozen=True)
class FieldInfo:
    """What one step did: neighbourhood size, model acceleration (m,), |p_ref - p_meas| (m),
    whether the tether clamped the reference, whether the guard pushed, whether it held."""

    n_neighbors: int
    accel: np.ndarray
    tracking_error_m: float
    tether_active: bool
    guard_active: bool
    holding: bool = False


@dataclass(frozen=True)
class FieldBatchInfo:
    """Per-agent arrays of ``FieldInfo``: (N,), (N, m), (N,), (N,) bool, (N,) bool, (N,) bool."""

    n_neighbors: np.ndarray
    accel: np.ndarray
    tracking_error_m: np.ndarray
    tether_active: np.ndarray
    guard_active: np.ndarray
    holding: np.ndarray


def check_field_model(params: ModelParams) -> None:
    """The reference model must be a position-only law."""
    if params.model not in FIELD_INNER_MODELS:
        raise ParameterError(
            "model", f"the field law runs a position-only model ({', '.join(FIELD_INNER_MODELS)}), "
            f"got {params.model!r}"
        )


def _finite_t(t_s: float) -> float:
    t = float(t_s)
    return math.inf if math.isnan(t) else t


def _vec(x, m: int) -> np.ndarray:
    if x is None:
        return np.zeros(m)
    v = np.asarray(x, dtype=np.float64).reshape(m)
    return np.where(np.isfinite(v), v, 0.0)


def _rows(x, n: int, m: int) -> np.ndarray:
    """A (m,) vector or (n, m) rows, non-finite entries as 0; None as zeros (m,)."""
    if x is None:
        return np.zeros(m)
    v = np.asarray(x, dtype=np.float64)
    v = v.reshape(n, m) if v.size == n * m and v.ndim == 2 else v.reshape(m)
    return np.where(np.isfinite(v), v, 0.0)


def _nav_accel(ref_pos: np.ndarray, ref_vel: np.ndarray, anchor: np.ndarray,
               fparams: FieldParams) -> np.ndarray:
    """Navigation term, rows (N, m): ``clip(-k_x (p_ref - anchor) - k_v v_ref, a_nav_max)``;
    no spring where the anchor is not finite (no p(0)), the damping stays."""
    with np.errstate(over="ignore", invalid="ignore"):
        e = ref_pos - anchor
    # |a_nav| saturates long before 1e6 m: clipping keeps the norm below overflow
    e = np.clip(np.where(np.isfinite(e), e, 0.0), -1e6, 1e6)
    a = -fparams.nav_kx_s2 * e - fparams.nav_kv_s * np.clip(ref_vel, -1e6, 1e6)
    return clip_norm(a, fparams.nav_accel_max_m_s2)


def _tether_and_command(
    ref_pos: np.ndarray, ref_vel: np.ndarray, meas: np.ndarray, mig: np.ndarray,
    guard_push: np.ndarray, fparams: FieldParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows (N, m): tether the reference, then the command. Returns (pos, vel, cmd, err, tethered)."""
    e = ref_pos - meas
    dist = np.sqrt(np.add.reduce(e * e, axis=-1))
    tethered = dist > fparams.tether_m
    if tethered.any():
        unit = e / np.maximum(dist, 1e-300)[..., None]
        ref_pos = np.where(tethered[..., None], meas + unit * fparams.tether_m, ref_pos)
        outward = np.maximum(np.add.reduce(ref_vel * unit, axis=-1), 0.0)
        ref_vel = np.where(tethered[..., None], ref_vel - outward[..., None] * unit, ref_vel)
        e = ref_pos - meas
        dist = np.minimum(dist, fparams.tether_m)
    cmd = ref_vel + mig + fparams.kp_s * e + guard_push
    return ref_pos, ref_vel, clip_norm(cmd, fparams.max_cmd_speed_m_s), dist, tethered


def guard_push(meas: np.ndarray, nbr_meas_pos_m, fparams: FieldParams) -> tuple[np.ndarray, bool]:
    """The separation guard ``g_i`` on measured positions: ``(push (m,), whether it acted)``.
    Non-finite and coincident rows push nothing."""
    m = meas.shape[-1]
    if nbr_meas_pos_m is None or not (fparams.guard_distance_m > 0 and fparams.guard_gain_s > 0):
        return np.zeros(m), False
    q = meas - np.asarray(nbr_meas_pos_m, dtype=np.float64).reshape(-1, m)
    with np.errstate(invalid="ignore"):
        d = np.sqrt(np.einsum("ij,ij->i", q, q))
        close = (d < fparams.guard_distance_m) & (d >= COINCIDENT_M)
    if not close.any():
        return np.zeros(m), False
    qc, dc = q[close], d[close]
    return fparams.guard_gain_s * (((fparams.guard_distance_m - dc) / dc)[:, None] * qc).sum(axis=0), True


def field_agent_step(
    ref: ReferenceState,
    own_meas_pos_m: np.ndarray,
    own_pos0_m: np.ndarray,
    nbr_ref_pos_m: np.ndarray,
    nbr_pos0_m: np.ndarray,
    t_s: float,
    params: ModelParams,
    fparams: FieldParams,
    *,
    migrate_m_s: np.ndarray | None = None,
    nbr_meas_pos_m: np.ndarray | None = None,
    nbr_d0_m: np.ndarray | None = None,
    nbr_t_s: np.ndarray | None = None,
    frame_disp_m: np.ndarray | None = None,
) -> tuple[ReferenceState, np.ndarray, FieldInfo]:
    """One agent, one model step ``params.dt_s``: the new reference and the velocity command.

    Args:
        ref: the agent's reference state before the step.
        own_meas_pos_m: the vehicle's measured position (m,).
        own_pos0_m: its position at the start epoch (m,).
        nbr_ref_pos_m: the neighbours' last received reference positions (K, m); rows beyond the
            radius or non-finite are ignored, so the whole table may be passed.
        nbr_pos0_m: the neighbours' epoch positions (K, m), same rows.
        t_s: time since the start epoch (s), at the start of the step.
        params: the paper model's parameters (``position`` or ``nothreshold``).
        fparams: the field law's gains and limits.
        migrate_m_s: the frame's velocity V (m,) (a migration, or the commanded frame of
            ``flockctl.model.navigation``); default zero.
        nbr_meas_pos_m: the neighbours' measured positions (K', m) for the separation guard;
            default: no guard.
        nbr_d0_m, nbr_t_s: the pair reference (``flockctl.model.pairref``): per-neighbour
            offsets (K, m) and their ages (K,), used instead of ``p_j(0) - p_i(0)`` and ``t``.
        frame_disp_m: the frame's displacement X (m,) since the epoch; the navigation term pins
            the reference to ``own_pos0_m + X`` (default X = 0: station keeping about p(0)).

    Returns:
        ``(new reference, v_cmd (m,) m/s, FieldInfo)``; v_cmd finite with |v_cmd| <= max_cmd_speed.
    """
    check_field_model(params)
    p_ref = np.asarray(ref.pos_m, dtype=np.float64)
    m = p_ref.shape[0]
    meas = np.asarray(own_meas_pos_m, dtype=np.float64).reshape(m)
    mig = _vec(migrate_m_s, m)
    if not np.isfinite(meas).all():
        held = ref if np.isfinite(p_ref).all() and np.isfinite(ref.vel_m_s).all() else ReferenceState(
            np.where(np.isfinite(p_ref), p_ref, 0.0), np.zeros(m))
        return held, np.zeros(m), FieldInfo(0, np.zeros(m), 0.0, False, False, True)
    v_ref = np.asarray(ref.vel_m_s, dtype=np.float64).reshape(m)
    if not (np.isfinite(p_ref).all() and np.isfinite(v_ref).all()):
        p_ref, v_ref = meas.copy(), np.zeros(m)
    acc, count = accel_agent(
        p_ref, np.asarray(nbr_ref_pos_m, dtype=np.float64).reshape(-1, m), _finite_t(t_s), params,
        own_pos0_m=np.asarray(own_pos0_m, dtype=np.float64).reshape(m),
        nbr_pos0_m=np.asarray(nbr_pos0_m, dtype=np.float64).reshape(-1, m),
        nbr_d0_m=nbr_d0_m, nbr_t_s=nbr_t_s,
    )
    anchor = np.asarray(own_pos0_m, dtype=np.float64).reshape(m) + _vec(frame_disp_m, m)
    acc_nav = _nav_accel(p_ref[None], v_ref[None], anchor[None], fparams)[0]
    v_new = saturate_speed(v_ref + (acc + acc_nav) * params.dt_s, params.max_speed_m_s)
    p_new = p_ref + (v_new + mig) * params.dt_s
    push, guard = guard_push(meas, nbr_meas_pos_m, fparams)
    p_out, v_out, cmd, err, teth = _tether_and_command(
        p_new[None], v_new[None], meas[None], mig, push[None], fparams)
    info = FieldInfo(int(count), acc, float(err[0]), bool(teth[0]), guard)
    return ReferenceState(p_out[0], v_out[0]), cmd[0], info


def _directed_accel(
    own: np.ndarray, held: np.ndarray, pos0: np.ndarray, t_s: float, params: ModelParams,
    ps: PairSet, pair_d0: np.ndarray | None = None, pair_t: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Paper acceleration of every agent at its own ``own[i]`` seeing the others at ``held[j]``.

    The candidate pairs ``ps`` must contain every pair with ``|held_j - own_i| <= r`` (either
    direction). Same numbers as ``accel_agent`` per agent. Returns ``(accel (N, m), counts (N,))``.
    ``pair_d0`` (P, m) / ``pair_t`` (P,): the pair reference (offset J - I and its age) instead of
    ``pos0[J] - pos0[I]`` and ``t``.
    """
    n, m = own.shape
    I, J = ps.I, ps.J
    r2 = params.radius_m ** 2
    out = []
    for a, b in ((I, J), (J, I)):  # a sees b
        d = held[b] - own[a]
        with np.errstate(invalid="ignore"):
            d2 = np.einsum("ij,ij->i", d, d)
            mask = d2 <= r2
        d = np.where(mask[:, None], d, 0.0)
        # As accel_agent and accel_batch: |d| / max(|d|, eps) <= 1, bounded and never NaN
        # when coincident (a hard zero below eps disagreed with them for pairs 1e-10 m apart).
        inv = np.divide(1.0, np.sqrt(np.maximum(d2, COINCIDENT_M ** 2)), out=np.zeros_like(d2), where=mask)
        if pair_d0 is None:
            e = d - (pos0[b] - pos0[a])
        else:
            e = d - (pair_d0 if a is I else -pair_d0)
        e = np.where((mask & np.isfinite(e).all(axis=1))[:, None], e, 0.0)
        out.append((a, d, d * inv[:, None], e, mask))
    counts = np.zeros(n)
    for a, _, _, _, mask in out:
        counts += np.bincount(a, mask, minlength=n)
    w = _alignment_weight(counts, t_s, params)
    acc = np.zeros((n, m))
    for a, d, u, e, _ in out:
        wa = w[a] if pair_t is None else _alignment_weight(counts[a], pair_t, params)
        for c in range(m):
            acc[:, c] += np.bincount(a, d[:, c] - counts[a] * u[:, c] + wa * e[:, c], minlength=n)
    return clip_norm(acc, params.accel_limit_m_s2), counts.astype(np.int64)


def guard_push_batch(
    meas_m: np.ndarray, fparams: FieldParams, ps: PairSet | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Guard velocities (N, m) from measured positions and which agents it acted on (N,) bool;
    ``ps``: candidate pairs within d_g (found here when omitted)."""
    n, m = meas_m.shape
    push = np.zeros((n, m))
    active = np.zeros(n, dtype=bool)
    dg = fparams.guard_distance_m
    if dg <= 0 or fparams.guard_gain_s <= 0:
        return push, active
    if ps is None:
        I, J = find_pairs(meas_m, dg)
    else:
        I, J = ps.I, ps.J
    if I.size == 0:
        return push, active
    q = meas_m[I] - meas_m[J]
    with np.errstate(invalid="ignore"):
        d = np.sqrt(np.einsum("ij,ij->i", q, q))
        close = (d < dg) & (d >= COINCIDENT_M)
    if not close.any():
        return push, active
    I, J, q, d = I[close], J[close], q[close], d[close]
    f = fparams.guard_gain_s * ((dg - d) / d)[:, None] * q
    for c in range(m):
        push[:, c] += np.bincount(I, f[:, c], minlength=n) - np.bincount(J, f[:, c], minlength=n)
    active[I] = True
    active[J] = True
    return push, active


def field_batch_step(
    ref_pos_m: np.ndarray,
    ref_vel_m_s: np.ndarray,
    meas_pos_m: np.ndarray,
    pos0_m: np.ndarray,
    t_s: float,
    params: ModelParams,
    fparams: FieldParams,
    *,
    migrate_m_s: np.ndarray | None = None,
    held_ref_pos_m: np.ndarray | None = None,
    guard_pos_m: np.ndarray | None = None,
    pairs: PairSet | tuple[np.ndarray, np.ndarray] | None = None,
    guard_pairs: PairSet | tuple[np.ndarray, np.ndarray] | None = None,
    pair_d0_m: np.ndarray | None = None,
    pair_t_s: np.ndarray | None = None,
    frame_disp_m: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, FieldBatchInfo]:
    """``field_agent_step`` for every agent at once (same numbers).

    Args:
        ref_pos_m, ref_vel_m_s: references (N, m) before the step.
        meas_pos_m: measured vehicle positions (N, m).
        pos0_m: epoch positions (N, m).
        held_ref_pos_m: the reference positions the others see (N, m) (the last published ones,
            when the control loop is slower than the model step); default ``ref_pos_m``.
        guard_pos_m: measured positions the guard sees for the neighbours (N, m); default
            ``meas_pos_m``; pass ``None`` with ``fparams.guard_distance_m = 0`` to disable.
        pairs: candidate pairs (I < J) containing every pair within r in the directed sense
            (found here when omitted); guard_pairs: candidates within d_g on ``guard_pos_m``.
        Agents in different ensemble groups must not share candidate pairs.
        pair_d0_m, pair_t_s: the pair reference per candidate pair of ``pairs`` (offset J - I
            (P, m), age (P,)), instead of the global ``p(0)`` and ``t`` (needs ``pairs``).
        migrate_m_s: the frame's velocity V, (m,) or per agent (N, m); frame_disp_m: its
            displacement X, (m,) or (N, m) (anchors ``pos0 + X``; default 0).

    Returns:
        ``(ref_pos (N, m), ref_vel (N, m), v_cmd (N, m), FieldBatchInfo)``.
    """
    check_field_model(params)
    ref_pos = np.asarray(ref_pos_m, dtype=np.float64)
    ref_vel = np.asarray(ref_vel_m_s, dtype=np.float64)
    meas = np.asarray(meas_pos_m, dtype=np.float64)
    n, m = ref_pos.shape
    mig = _rows(migrate_m_s, n, m)
    have = np.isfinite(meas).all(axis=1)
    bad_ref = ~(np.isfinite(ref_pos).all(axis=1) & np.isfinite(ref_vel).all(axis=1))
    if bad_ref.any():
        ref_pos = ref_pos.copy()
        ref_vel = ref_vel.copy()
        reseed = bad_ref & have
        ref_pos[reseed] = meas[reseed]
        ref_vel[bad_ref] = 0.0
        hold_bad = bad_ref & ~have
        ref_pos[hold_bad] = np.where(np.isfinite(ref_pos[hold_bad]), ref_pos[hold_bad], 0.0)
    # Agents without a measurement hold: their reference neither moves nor is seen to move.
    own = np.where(have[:, None], ref_pos, np.nan)
    held = ref_pos if held_ref_pos_m is None else np.asarray(held_ref_pos_m, dtype=np.float64)
    if pairs is None:
        # Directed distances |held_j - own_i| <= |ref_j - ref_i| + |held_j - ref_j|.
        shift = np.linalg.norm(held - ref_pos, axis=1)
        shift = float(np.max(np.where(np.isfinite(shift), shift, 0.0), initial=0.0))
        ps = PairSet(*find_pairs(ref_pos, params.radius_m + shift + 1e-9), n)
    else:
        ps = pairs if isinstance(pairs, PairSet) else PairSet(pairs[0], pairs[1], n)
    if pair_d0_m is not None and pairs is None:
        raise ValueError("pair_d0_m needs the candidate pairs it belongs to (pairs=)")
    pos0 = np.asarray(pos0_m, dtype=np.float64)
    acc, counts = _directed_accel(own, held, pos0, _finite_t(t_s), params, ps, pair_d0_m, pair_t_s)
    acc_nav = _nav_accel(ref_pos, ref_vel, pos0 + _rows(frame_disp_m, n, m), fparams)
    v_new = saturate_speed(ref_vel + (acc + acc_nav) * params.dt_s, params.max_speed_m_s)
    p_new = ref_pos + (v_new + mig) * params.dt_s
    gpos = meas if guard_pos_m is None else np.asarray(guard_pos_m, dtype=np.float64)
    if guard_pairs is None:
        gp = None
    else:
        gp = guard_pairs if isinstance(guard_pairs, PairSet) else PairSet(guard_pairs[0], guard_pairs[1], n)
    push, guard = guard_push_batch(gpos, fparams, gp)
    meas_f = np.where(have[:, None], meas, 0.0)
    p_out, v_out, cmd, err, teth = _tether_and_command(p_new, v_new, meas_f, mig, push, fparams)
    # Holding agents: reference unchanged, zero command.
    p_out = np.where(have[:, None], p_out, ref_pos)
    v_out = np.where(have[:, None], v_out, ref_vel)
    cmd = np.where(have[:, None], cmd, 0.0)
    info = FieldBatchInfo(
        np.where(have, counts, 0), np.where(have[:, None], acc, 0.0), np.where(have, err, 0.0),
        teth & have, guard & have, ~have,
    )
    return p_out, v_out, cmd, info


def extrapolate_references(
    last_pos_m: np.ndarray, prev_pos_m: np.ndarray, interval_s: float, age_s: float
) -> np.ndarray:
    """Neighbours' reference positions ``age_s`` after their last publication, extrapolated
    linearly from the last two (``(K, m)`` each, published ``interval_s`` apart). Positions only:
    the rate is a finite difference of received positions, no velocity is exchanged.

    Between control ticks the agent sub-steps its own reference; holding the neighbours' instead
    is a delay inside the reference world, which the paper's law (undamped but for the tanh drag)
    does not tolerate well: measured (lag 1 s, n = 50, 10 Hz, 6 seeds) velocity dispersion after
    30 s 0.02-0.21 m/s held vs 0.015-0.12 extrapolated (0.004-0.11 at 100 Hz). Rows with a
    non-finite previous position, or a non-positive interval, are held; ``age_s`` is clamped to
    ``[0, 2 interval_s]``.
    """
    last = np.asarray(last_pos_m, dtype=np.float64)
    prev = np.asarray(prev_pos_m, dtype=np.float64)
    if not (interval_s > 0) or not math.isfinite(interval_s):
        return last.copy()
    age = min(max(float(age_s), 0.0), 2.0 * interval_s) if math.isfinite(age_s) else 0.0
    step = (last - prev) * (age / interval_s)
    return np.where(np.isfinite(step), last + step, last)
