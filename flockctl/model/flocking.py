"""The flocking kernels of the paper (Jond, SWARM 2025), batch and per-agent forms. Pure numpy.

Acceleration of agent i (``d_ij = p_j - p_i``, ``c_i = |N_i|``, ``N_i = {j : |d_ij| <= r}``):

- ``position`` (paper eq. 2)::

      a_i = sum_j (psi_ij + w_i) d_ij - sum_j w_i (p_j(0) - p_i(0)),
      psi_ij = 1 - c_i / |d_ij|,   w_i = max(c_i / t, k c_i)

- ``nothreshold``: the same with ``w_i = c_i / t``;
- ``posvel`` (paper eq. 1, the baseline)::

      a_i = sum_j psi_ij d_ij + sum_j (1 / c_i) (v_j - v_i)

Rewritten as per-agent sums (what the code evaluates; ``u_ij = d_ij / |d_ij|``)::

      a_i = S1_i - c_i S2_i + w_i (S1_i - S0_i),  S1 = sum d_ij, S2 = sum u_ij, S0 = sum d0_ij

Guards: ``t`` is floored at ``dt`` (bounded weight at t -> 0); a (nearly) coincident pair
(``|d| < 1e-9``) contributes ``d / 1e-9``, a vector of norm < 1, instead of a unit vector (no NaN); agents with a non-finite position take part in no pair and get
zero acceleration; a pair with a non-finite reference ``p(0)`` contributes no alignment term; the
result is clipped to ``|a| <= s``. Finite in, finite out.

The discrete update (DESIGN.md, the form that reproduces the paper)::

      v <- v_max tanh(|v + a dt| / v_max) (v + a dt) / |v + a dt|,   p <- p + v dt
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flockctl.model.neighbors import VerletList, find_pairs
from flockctl.model.params import ModelParams

COINCIDENT_M = 1e-9


@dataclass(frozen=True)
class AccelResult:
    """Acceleration ``accel`` (N, m) in m/s^2 and neighbourhood size ``n_neighbors`` (N,)."""

    accel: np.ndarray
    n_neighbors: np.ndarray


def _alignment_weight(counts: np.ndarray, t_s: float | np.ndarray, params: ModelParams) -> np.ndarray:
    """w_i of the position-based models (zero for posvel)."""
    t = np.maximum(t_s, params.dt_s)
    if params.model == "position":
        return np.maximum(counts / t, params.threshold_k * counts)
    if params.model == "nothreshold":
        return counts / t
    return np.zeros_like(counts, dtype=np.float64)


def _sumsq_last(vec: np.ndarray) -> np.ndarray:
    """``np.add.reduce(vec * vec, axis=-1)`` with the same arithmetic (the squares summed in
    order), one component at a time: a reduction over a last axis of 2 or 3 is ~10x slower."""
    acc = vec[..., 0] * vec[..., 0]
    for c in range(1, vec.shape[-1]):
        acc = acc + vec[..., c] * vec[..., c]
    return acc


def clip_norm(vec: np.ndarray, limit: float) -> np.ndarray:
    """Scale rows of ``vec`` (..., m) so that each norm is <= ``limit``; non-finite rows -> 0."""
    vec = np.where(np.isfinite(vec), vec, 0.0)
    norm = np.sqrt(_sumsq_last(vec))
    return vec * np.minimum(1.0, limit / np.maximum(norm, 1e-300))[..., None]


class PairSet:
    """Candidate unordered pairs ``I < J`` (a superset of the true neighbours).

    The kernel multiplies by a distance mask instead of compressing, so a ``PairSet`` stays valid
    for every step until the candidate list is rebuilt (see ``VerletList``).
    """

    __slots__ = ("I", "J", "n", "_ws")

    def __init__(self, I: np.ndarray, J: np.ndarray, n: int):
        self.I = np.ascontiguousarray(I, dtype=np.intp)
        self.J = np.ascontiguousarray(J, dtype=np.intp)
        self.n = int(n)
        self._ws: dict = {}

    def work(self, key: str, shape: tuple, dtype=np.float64) -> np.ndarray:
        """A scratch array of the kernel, kept with the pairs (reused at every step until the
        list is rebuilt): fresh temporaries of P elements cost more in page faults than in
        arithmetic at n = 10,000. Never part of a result."""
        a = self._ws.get(key)
        if a is None or a.shape != shape or a.dtype != dtype:
            a = self._ws[key] = np.empty(shape, dtype=dtype)
        return a

    def antisym_sum(self, x: np.ndarray) -> np.ndarray:
        """Per agent: sum of +x over pairs where it is I and -x where it is J.

        ``x`` is (k, P) (one row per quantity); returns (n, k).
        """
        out = np.empty((self.n, x.shape[0]))
        for r in range(x.shape[0]):
            out[:, r] = np.bincount(self.I, x[r], minlength=self.n)
            out[:, r] -= np.bincount(self.J, x[r], minlength=self.n)
        return out

    def sym_count(self, mask: np.ndarray) -> np.ndarray:
        """Per agent: number of pairs (with ``mask`` true) it belongs to."""
        out = np.bincount(self.I, mask, minlength=self.n).astype(np.float64, copy=False)
        out += np.bincount(self.J, mask, minlength=self.n)
        return out


def accel_batch(
    pos_m: np.ndarray,
    t_s: float,
    params: ModelParams,
    *,
    pos0_m: np.ndarray | None = None,
    vel_m_s: np.ndarray | None = None,
    pairs: "PairSet | tuple[np.ndarray, np.ndarray] | None" = None,
    pair_d0_m: np.ndarray | None = None,
    pair_t_s: np.ndarray | None = None,
) -> AccelResult:
    """Acceleration of every agent (batch form).

    Args:
        pos_m: positions (N, m), metres, any common frame.
        t_s: time since the flock's start epoch, seconds.
        params: model parameters (``params.model`` selects the law).
        pos0_m: positions at the epoch (N, m); needed by ``position`` / ``nothreshold`` unless
            ``pair_d0_m`` is given.
        vel_m_s: velocities (N, m); needed by ``posvel``.
        pairs: candidate unordered pairs (a ``PairSet`` or ``(I, J)`` with ``I < J``, a superset
            of the true ones, e.g. from a ``VerletList``); found here when omitted.
        pair_d0_m: per-candidate-pair reference offset (P, m), used instead of
            ``p_J(0) - p_I(0)`` (a cache of it, or the ``pair`` reference); NaN: no reference.
        pair_t_s: per-candidate-pair time since its reference was taken (P,), used instead of
            ``t`` in the weight (the ``pair`` reference).

    Returns:
        AccelResult with ``accel`` (N, m), clipped to ``s``, and ``n_neighbors`` (N,).
    """
    pos = np.asarray(pos_m, dtype=np.float64)
    n, m = pos.shape
    if pairs is None:
        pairs = find_pairs(pos, params.radius_m)
    ps = pairs if isinstance(pairs, PairSet) else PairSet(pairs[0], pairs[1], n)
    I, J = ps.I, ps.J
    P = I.size
    # Structure of arrays: one contiguous (P,) row per component (fast on long arrays).
    posT = np.ascontiguousarray(pos.T)
    rows = ps.work("rows", (3 * m, P))
    d2, tmp, ta, tb = (ps.work(k, (P,)) for k in ("d2", "tmp", "ta", "tb"))
    for c in range(m):
        np.subtract(posT[c].take(J, out=ta), posT[c].take(I, out=tb), out=rows[c])
        if c == 0:
            np.multiply(rows[0], rows[0], out=d2)
        else:
            d2 += np.multiply(rows[c], rows[c], out=tmp)
    mask = np.less_equal(d2, params.radius_m**2, out=ps.work("mask", (P,), bool))  # NaN: False
    maskf = ps.work("maskf", (P,))
    np.copyto(maskf, mask)
    finite = bool(np.isfinite(d2, out=ps.work("fin", (P,), bool)).all())
    if finite:
        rows[:m] *= maskf
    else:
        np.copyto(rows[:m], 0.0, where=~mask)
    counts = ps.sym_count(maskf)
    # |d| / max(|d|, eps) <= 1: a coincident pair gets a bounded, never a NaN, direction.
    if finite:  # d is already 0 outside the radius, so is d / |d|
        inv = np.maximum(d2, COINCIDENT_M**2, out=ps.work("inv", (P,)))
        np.sqrt(inv, out=inv)
        np.divide(1.0, inv, out=inv)
    else:
        inv = np.divide(1.0, np.sqrt(np.maximum(d2, COINCIDENT_M**2)), out=np.zeros(P), where=mask)
    np.multiply(rows[:m], inv, out=rows[m : 2 * m])

    if params.model == "posvel":
        if vel_m_s is None:
            raise ValueError("posvel needs vel_m_s")
        velT = np.ascontiguousarray(np.where(np.isfinite(vel_m_s), vel_m_s, 0.0).T)
        for c in range(m):
            np.subtract(velT[c].take(J, out=ta), velT[c].take(I, out=tb), out=rows[2 * m + c])
        rows[2 * m :] *= maskf
    else:
        if pair_d0_m is not None:
            d0 = np.asarray(pair_d0_m, dtype=np.float64).T  # (m, P) view
        elif pos0_m is not None:
            p0T = np.asarray(pos0_m, dtype=np.float64).T
            d0 = np.stack([p0T[c].take(J) - p0T[c].take(I) for c in range(m)])
        else:
            raise ValueError(f"{params.model} needs pos0_m or pair_d0_m")
        np.subtract(rows[:m], d0, out=rows[2 * m :])
        if bool(np.isfinite(rows[2 * m :], out=ps.work("fin2", (m, P), bool)).all()):
            rows[2 * m :] *= maskf
        else:
            keep = mask & np.isfinite(d0).all(axis=0)  # no reference, no alignment term
            np.copyto(rows[2 * m :], 0.0, where=~keep)

    if params.model == "posvel" or pair_t_s is None:
        if params.model == "posvel":
            w = np.divide(1.0, counts, out=np.zeros_like(counts), where=counts > 0)
        else:
            w = _alignment_weight(counts, t_s, params)
        # a_i = S1_i - c_i S2_i + w_i S3_i, summed per pair with each side's own c and w:
        # agent I gets +(d - c_I u + w_I e), agent J -(d - c_J u + w_J e) (2 m weighted
        # bincounts instead of 6 m; the same sums up to rounding)
        cI, cJ, wI, wJ = (x.take(K, out=ps.work(k, (P,)))
                          for x, K, k in ((counts, I, "cI"), (counts, J, "cJ"), (w, I, "wI"), (w, J, "wJ")))
        acc = np.empty((n, m))
        xI, xJ = ps.work("ta", (P,)), ps.work("tb", (P,))
        for c in range(m):
            dc, uc, ec = rows[c], rows[m + c], rows[2 * m + c]
            np.multiply(wI, ec, out=xI)
            xI += dc
            xI -= np.multiply(cI, uc, out=tmp)
            np.multiply(wJ, ec, out=xJ)
            xJ += dc
            xJ -= np.multiply(cJ, uc, out=tmp)
            acc[:, c] = np.bincount(I, xI, minlength=n)
            acc[:, c] -= np.bincount(J, xJ, minlength=n)
    else:
        # Pair reference: the weight depends on the pair's own time origin, so the alignment sum
        # is not antisymmetric; each side is weighted with its own |N|.
        sums = ps.antisym_sum(rows[: 2 * m])
        tp = np.asarray(pair_t_s, dtype=np.float64)
        wi = _alignment_weight(counts[I], tp, params)
        wj = _alignment_weight(counts[J], tp, params)
        align = np.empty((n, m))
        for c in range(m):
            e = rows[2 * m + c]
            align[:, c] = np.bincount(I, wi * e, minlength=n)
            align[:, c] -= np.bincount(J, wj * e, minlength=n)
        acc = sums[:, :m] - counts[:, None] * sums[:, m:] + align

    return AccelResult(clip_norm(acc, params.accel_limit_m_s2), counts.astype(np.int64))


def accel_agent(
    own_pos_m: np.ndarray,
    nbr_pos_m: np.ndarray,
    t_s: float,
    params: ModelParams,
    *,
    own_pos0_m: np.ndarray | None = None,
    nbr_pos0_m: np.ndarray | None = None,
    own_vel_m_s: np.ndarray | None = None,
    nbr_vel_m_s: np.ndarray | None = None,
    nbr_d0_m: np.ndarray | None = None,
    nbr_t_s: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Acceleration of one agent from its own neighbour table (per-agent form).

    Args:
        own_pos_m: own position (m,).
        nbr_pos_m: positions of the agents it knows of (K, m); those beyond ``r`` or non-finite
            are ignored, so the whole table may be passed.
        own_pos0_m, nbr_pos0_m: positions at the epoch (m,), (K, m) (global reference).
        own_vel_m_s, nbr_vel_m_s: velocities, only for ``posvel``.
        nbr_d0_m, nbr_t_s: per-neighbour reference offset (K, m) and its age (K,) (pair reference).

    Returns:
        ``(accel (m,), |N_i|)``; the same numbers as ``accel_batch`` for that agent.
    """
    p = np.asarray(own_pos_m, dtype=np.float64)
    m = p.shape[0]
    if not np.isfinite(p).all():
        return np.zeros(m), 0
    q = np.asarray(nbr_pos_m, dtype=np.float64).reshape(-1, m)
    diff = q - p
    with np.errstate(invalid="ignore"):
        d2 = np.einsum("ij,ij->i", diff, diff)
        inr = d2 <= params.radius_m**2
    diff = diff[inr]
    c = int(inr.sum())
    if c == 0:
        return np.zeros(m), 0
    dist = np.sqrt(d2[inr])
    # as in the batch form: |d| / max(|d|, eps) <= 1, bounded and never NaN when coincident
    unit = diff / np.maximum(dist, COINCIDENT_M)[:, None]
    acc = diff.sum(axis=0) - c * unit.sum(axis=0)
    if params.model == "posvel":
        dv = np.asarray(nbr_vel_m_s, dtype=np.float64).reshape(-1, m)[inr] - own_vel_m_s
        dv = np.where(np.isfinite(dv), dv, 0.0)
        acc = acc + dv.sum(axis=0) / c
    else:
        if nbr_d0_m is not None:
            d0 = np.asarray(nbr_d0_m, dtype=np.float64).reshape(-1, m)[inr]
            tp = (
                np.asarray(nbr_t_s, dtype=np.float64)[inr]
                if nbr_t_s is not None
                else np.full(c, float(t_s))
            )
        else:
            d0 = np.asarray(nbr_pos0_m, dtype=np.float64).reshape(-1, m)[inr] - own_pos0_m
            tp = np.full(c, float(t_s))
        err = diff - d0
        err[~np.isfinite(err).all(axis=1)] = 0.0
        w = _alignment_weight(np.full(c, float(c)), tp, params)
        acc = acc + (w[:, None] * err).sum(axis=0)
    return clip_norm(acc, params.accel_limit_m_s2), c


def integrate(
    pos_m: np.ndarray, vel_m_s: np.ndarray, accel_m_s2: np.ndarray, params: ModelParams
) -> tuple[np.ndarray, np.ndarray]:
    """One model step: per-step tanh velocity constraint, then position. Returns new arrays."""
    v = saturate_speed(vel_m_s + accel_m_s2 * params.dt_s, params.max_speed_m_s)
    return pos_m + v * params.dt_s, v


def saturate_speed(vel_m_s: np.ndarray, max_speed_m_s: float) -> np.ndarray:
    """``v_max tanh(|v|/v_max) v/|v|`` row-wise (the paper's smooth speed constraint)."""
    v = np.where(np.isfinite(vel_m_s), vel_m_s, 0.0)
    speed = np.maximum(np.sqrt(_sumsq_last(v)), 1e-12)
    # tanh(x)/x -> 1 as x -> 0; at |v| <= 1e-12 the scale is 1 - O(1e-26): no special case.
    return v * (max_speed_m_s * np.tanh(speed / max_speed_m_s) / speed)[..., None]


DENSE_STEP_MAX_N = 96  # at or below, ``Flock`` steps on all pairs (benchmarks/bench_model.py)


class DenseStep:
    """One model step of ``Flock`` for a small flock, on all n x n pairs at once.

    The same maths as ``accel_batch`` + ``integrate`` (global reference), written as n x n
    matrices so that a step is ~40 numpy calls on contiguous arrays instead of ~80 on pair lists:
    the offsets ``d_ij = p_j - p_i`` are the same subtractions (so the same distances and the
    same neighbour sets), and

        a_i = sum_j M_ij d_ij - w_i (sum_j A_ij p0_j - c_i p0_i),  M_ij = A_ij (1 + w_i - c_i / |d_ij|)

    for the position laws (``posvel``: ``M_ij = A_ij (1 - c_i / |d_ij|)`` plus
    ``(1 / c_i) (sum_j A_ij v_j - c_i v_i)``), ``A`` the adjacency within ``r`` (no self pair, no
    pair across ``groups``); the sums of ``A`` are one matrix product with ``[p0 | 1]``. Only the
    summation order differs from the pair form: ``tests/model/test_flocking.py`` pins the two to
    1e-9 m over thousands of steps. State is kept as (m, N) rows; finite in, finite out (``Flock``
    hands a non-finite state to the pair kernel, whose guards handle it).
    """

    def __init__(self, pos0: np.ndarray, params: ModelParams, groups: np.ndarray | None):
        n, m = pos0.shape
        self.n, self.m, self.params = n, m, params
        self.r2, self.dt, self.s = params.radius_m**2, params.dt_s, params.accel_limit_m_s2
        self.vmax, self.k, self.model = params.max_speed_m_s, params.threshold_k, params.model
        self.D = np.empty((m, n, n))
        self.SQ = np.empty((m, n, n))
        self.d2 = np.empty((n, n))
        self.W = np.empty((2, n, n))  # A, A / |d|
        self.Ab = np.empty((n, n), dtype=bool)
        self.E = np.empty((2, m, n))
        self.R = np.empty((m + 1, n))
        # no self pair, no pair across flocks: +inf on those distances (then A = 0, 1/|d| = 0)
        off = np.zeros((n, n))
        if groups is not None:
            g = np.asarray(groups)
            off[g[:, None] != g[None, :]] = np.inf
        np.fill_diagonal(off, np.inf)
        self.floor = np.maximum(off, COINCIDENT_M**2)
        # p0 centred (the sums of A p0 are differences of ~flock-size numbers), and a row of ones
        self.X = np.empty((m + 1, n))
        c0 = pos0.mean(axis=0)
        self.p0c = np.ascontiguousarray((pos0 - c0).T)
        self.X[:m] = self.p0c
        self.X[m] = 1.0

    def step(self, x: np.ndarray, v: np.ndarray, t_s: float) -> tuple:
        """From finite rows ``x``, ``v`` (m, N) at time ``t_s``: ``(x', v', accel (m, N),
        counts (N,))``, all finite (every quotient is guarded, the speed bounded)."""
        # (outputs passed positionally: a call is ~40 % numpy's argument parsing at this size)
        D, SQ, d2, W, E, R, m, model = self.D, self.SQ, self.d2, self.W, self.E, self.R, self.m, self.model
        sub, mul, add = np.subtract, np.multiply, np.add
        sub(x[:, None, :], x[:, :, None], D)  # D[k, i, j] = x_kj - x_ki
        mul(D, D, SQ)
        add(SQ[0], SQ[1], d2)
        if m == 3:
            d2 += SQ[2]
        # max(|d|^2, eps^2), and +inf on the excluded pairs (the guard does not move the mask)
        np.maximum(d2, self.floor, out=d2)
        A = W[0]
        np.less_equal(d2, self.r2, self.Ab)
        np.copyto(A, self.Ab)  # (a bool compare and a cast are faster than a float compare)
        np.sqrt(d2, d2)
        np.divide(A, d2, W[1])  # A / max(|d|, eps); 0 on the excluded pairs
        posvel = model == "posvel"
        if posvel:
            self.X[:m] = v
        np.dot(self.X, A, R)  # A symmetric: R[:m] = (A X)^T, R[m] = c
        c = R[m]
        np.einsum("aij,kij->aki", W, D, out=E)  # sum_j A_ij d_ij, sum_j A_ij d_ij / |d_ij|
        acc = E[0] - c * E[1]
        # alignment: posvel + w (sum A v - c v); position laws + w (sum A d - (sum A p0 - c p0))
        if posvel:
            w = np.divide(1.0, c, out=np.zeros(self.n), where=c > 0)
            al = R[:m] - c * v
        else:
            w = c / max(t_s, self.dt)
            if model == "position":
                np.maximum(w, self.k * c, out=w)
            al = E[0] - R[:m]
            al += c * self.p0c
        al *= w
        acc += al
        norm = self._norm(acc)
        s = self.s
        if norm.max() > s:  # else every factor below is exactly 1
            acc *= np.minimum(1.0, s / np.maximum(norm, 1e-300))
        vmax, dt = self.vmax, self.dt
        vn = acc * dt
        vn += v
        speed = np.maximum(self._norm(vn), 1e-12)
        vn *= vmax * np.tanh(speed / vmax) / speed
        xn = vn * dt
        xn += x
        return xn, vn, acc, c

    def _norm(self, rows: np.ndarray) -> np.ndarray:
        if self.m == 2:
            return np.hypot(rows[0], rows[1])
        return np.sqrt(np.add.reduce(rows * rows, axis=0))


class Flock:
    """Stateful batch integrator over the pure kernels (filterpy pattern).

    Attributes ``pos``, ``vel``, ``pos0`` (N, m) and ``t`` (s); ``step()`` advances one model step
    with ``accel_batch`` + ``integrate``, exactly as calling them by hand would (a test pins it).
    The candidate pairs come from a ``VerletList`` whose rebuilds are scheduled by the exact bound
    ``sum_k max_i |v_i| dt`` on how far any agent moved; the global reference offsets
    ``p_J(0) - p_I(0)`` are cached per candidate list. ``groups`` (N,) labels independent flocks
    stepped together (an ensemble of seeds): no agent sees another group's.

    ``step_method``: ``pairs`` (the above), ``dense`` (``DenseStep``: all n x n pairs at once, the
    same maths summed in another order; ``pos`` and ``vel`` are then (N, m) views of its rows,
    replaced at every step as before), or ``auto``: dense at or below ``DENSE_STEP_MAX_N`` agents,
    where it is the faster (benchmarks/bench_model.py). ``advance(k)`` is ``k`` steps.
    """

    def __init__(
        self,
        pos0_m: np.ndarray,
        vel0_m_s: np.ndarray,
        params: ModelParams,
        *,
        skin_m: float = 1.0,
        neighbor_method: str = "auto",
        groups: np.ndarray | None = None,
        step_method: str = "auto",
    ):
        self.params = params
        self.pos0 = np.array(pos0_m, dtype=np.float64)
        self.pos = self.pos0.copy()
        self.vel = np.array(vel0_m_s, dtype=np.float64)
        if self.pos.ndim != 2 or self.pos.shape != self.vel.shape or self.pos.shape[1] not in (2, 3):
            raise ValueError("pos0 and vel0 must both be (N, 2) or (N, 3)")
        if not (np.isfinite(self.pos).all() and np.isfinite(self.vel).all()):
            raise ValueError("initial positions and velocities must be finite")
        self.t = 0.0
        self.steps = 0
        self.verlet = VerletList(params.radius_m, skin_m, neighbor_method, groups)
        self._moved_m: float | None = None
        self._d0_version = -1
        self._d0: np.ndarray | None = None
        self.last = AccelResult(np.zeros_like(self.pos), np.zeros(self.pos.shape[0], dtype=np.int64))
        if step_method not in ("auto", "dense", "pairs"):
            raise ValueError(f"unknown step method {step_method!r}")
        n = self.pos.shape[0]
        dense = step_method == "dense" or (step_method == "auto" and n <= DENSE_STEP_MAX_N)
        self._dense = DenseStep(self.pos0, params, groups) if dense else None
        self._rows: tuple | None = None  # (pos, vel, x, v): the dense state and its (N, m) views

    def pairs(self) -> "PairSet":
        return self.verlet.pairs(self.pos, self._moved_m)

    def sample_pairs(self) -> "PairSet | None":
        """The candidate pairs at the current positions, rebuilt now if the next step would
        rebuild them (the same list that step then uses: the motion is counted once), for a
        caller's metrics; None on the all-pairs path (``DenseStep``), which keeps no list."""
        if self._dense is not None:
            return None
        ps = self.verlet.pairs(self.pos, self._moved_m)
        self._moved_m = 0.0 if self._moved_m is not None else None
        return ps

    def current_pairs(self) -> "PairSet | None":
        """The candidate pairs if they still cover every pair within ``r`` at the current
        positions (the displacement bound since the last build, this step's included, is within
        ``skin / 2``), else None. Read-only: it never rebuilds nor counts the motion twice."""
        vl = self.verlet
        if vl._pairs is None or vl._ref is None or vl._ref.shape != self.pos.shape:
            return None
        if vl._moved_m + (self._moved_m or 0.0) > 0.5 * vl.skin:
            return None
        return vl._pairs

    def accel(self) -> AccelResult:
        ps = self.pairs()
        d0 = None
        if self.params.model != "posvel":
            if self._d0_version != self.verlet.version:
                p0T = self.pos0.T
                # (P, m) view of a contiguous (m, P) array: the kernel reads it row-wise.
                self._d0 = np.stack([p0T[c].take(ps.J) - p0T[c].take(ps.I) for c in range(p0T.shape[0])]).T
                self._d0_version = self.verlet.version
            d0 = self._d0
        return accel_batch(
            self.pos, self.t, self.params, vel_m_s=self.vel, pairs=ps, pair_d0_m=d0
        )

    def step(self) -> AccelResult:
        if self._dense is not None:
            res = self._step_dense()
            if res is not None:
                return res
        res = self.accel()
        self.pos, self.vel = integrate(self.pos, self.vel, res.accel, self.params)
        # |v| <= v_max tanh(.) < v_max; the exact max speed bounds every agent's displacement.
        self._moved_m = float(np.sqrt(_sumsq_last(self.vel).max())) * self.params.dt_s
        self.steps += 1
        self.t = self.steps * self.params.dt_s
        self.last = res
        return res

    def advance(self, k: int) -> None:
        """``k`` steps, as ``k`` calls of ``step`` (``last`` is the k-th step's result), without
        building the intermediate results: what a batch run between two samples needs."""
        if self._dense is None or k < 1 or self._step_dense(k) is None:
            for _ in range(k):
                self.step()

    def _step_dense(self, k: int = 1) -> AccelResult | None:
        rows = self._rows
        if rows is not None and rows[0] is self.pos and rows[1] is self.vel:
            x, v = rows[2], rows[3]
        else:  # first step, or pos / vel were assigned from outside
            if not (np.isfinite(self.pos).all() and np.isfinite(self.vel).all()):
                return None  # the pair kernel's guards handle non-finite agents
            x, v = np.ascontiguousarray(self.pos.T), np.ascontiguousarray(self.vel.T)
        step, dt, n0 = self._dense.step, self.params.dt_s, self.steps
        for s in range(n0, n0 + k):
            x, v, acc, c = step(x, v, s * dt)  # t = steps * dt, as step() keeps it
        if self.verlet._pairs is not None:  # an earlier pair-kernel step's list is stale now
            self.verlet.invalidate()
        self._moved_m = None
        self.pos, self.vel = x.T, v.T  # (N, m) views of the (m, N) rows
        self._rows = (self.pos, self.vel, x, v)
        self.steps = n0 + k
        self.t = self.steps * dt
        self.last = res = AccelResult(acc.T, c.astype(np.int64))
        return res
