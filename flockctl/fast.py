"""Compiled batch integrator (numba): the ``Flock`` path of the batch simulator in one call.

Optional: ``pip install 'flockctl[fast]'``; ``flockctl sim --kernel numba``. numpy stays the
default and the reference: this module computes, per model step, exactly the quantities of
``flockctl.model.flocking.accel_batch`` (the paper's eq. 2 per pair, the same guards, the same
clip and tanh speed constraint of ``integrate``) and only the order of the per-agent sums
differs, so trajectories agree with ``Flock`` to rounding (``tests/model/test_fast.py`` pins
them on the same initial conditions). The onboard agent never uses it: its kernel is
``accel_agent`` (STYLE rule 2), which the tests pin to ``accel_batch``.

Why: at n = 50 a numpy step is ~45 calls of a few microseconds each on arrays of a few hundred
elements; here the whole run (every step, the samples) is one compiled call. Neighbours come from
a cell list (cell = r) rebuilt every step inside the compiled loop, per group of an ensemble
(groups never interact), so the cost stays linear in n at constant density.

Positions, velocities (k groups x n agents, m = 2 or 3) in metres and m/s; model names as
``ModelParams.model``; global reference only (the pair reference runs on the plant path).
"""

from __future__ import annotations

import numpy as np

try:  # the optional extra
    import numba

    NUMBA_ERROR: str | None = None
except ImportError as exc:  # pragma: no cover - depends on the environment
    numba = None
    NUMBA_ERROR = f"numba is not installed ({exc}); pip install 'flockctl[fast]'"

MODEL_CODES = {"position": 0, "nothreshold": 1, "posvel": 2}
COINCIDENT_M = 1e-9  # as flockctl.model.flocking


def available() -> bool:
    return numba is not None


def _njit(fn):
    return numba.njit(cache=True, fastmath=False, nogil=True)(fn) if numba is not None else fn


@_njit
def _neighbours(p, lo, hi, r, nbr, nnb, cnt, dense, offs, cq, key, start, order):
    """Every pair i < j within r, as nbr[i, :nnb[i]] (j > i), and each agent's |N_i| into cnt
    (the same test as accel_batch's mask: the same pairs). Returns False
    if a row is full (the caller retries with wider rows). Cell list (side r, counting sort),
    or every pair of the group when ``dense``. Work arrays: cq (N, m), key, order (N,), start."""
    r2 = r * r
    m = p.shape[1]
    width = nbr.shape[1]
    for i in range(lo, hi):
        nnb[i] = 0
        cnt[i] = 0.0
    if dense:
        for i in range(lo, hi):
            for j in range(i + 1, hi):
                d2 = 0.0
                for c in range(m):
                    dc = p[j, c] - p[i, c]
                    d2 += dc * dc
                if d2 <= r2:
                    if nnb[i] >= width:
                        return False
                    nbr[i, nnb[i]] = j
                    nnb[i] += 1
                    cnt[i] += 1.0
                    cnt[j] += 1.0
        return True
    ext = np.empty(m, dtype=np.int64)
    origin = np.empty(m)
    for c in range(m):
        mn = p[lo, c]
        mx = p[lo, c]
        for i in range(lo, hi):
            if p[i, c] < mn:
                mn = p[i, c]
            if p[i, c] > mx:
                mx = p[i, c]
        origin[c] = mn
        ext[c] = int((mx - mn) / r) + 1
    ncell = 1
    for c in range(m):
        ncell *= ext[c]
    if ncell + 1 > start.shape[0]:
        return False  # caller grows the work arrays
    for i in range(lo, hi):
        kk = 0
        for c in range(m):
            q = int((p[i, c] - origin[c]) / r)
            if q >= ext[c]:
                q = ext[c] - 1
            cq[i, c] = q
            kk = kk * ext[c] + q
        key[i] = kk
    for j in range(ncell + 1):
        start[j] = 0
    for i in range(lo, hi):
        start[key[i] + 1] += 1
    for j in range(ncell):
        start[j + 1] += start[j]
    for i in range(lo, hi):  # counting sort; start[key] is then the end of each cell
        order[lo + start[key[i]]] = i
        start[key[i]] += 1
    for i in range(lo, hi):
        for o in range(offs.shape[0]):
            ok = True
            nk = 0
            for c in range(m):
                qc = cq[i, c] + offs[o, c]
                if qc < 0 or qc >= ext[c]:
                    ok = False
                    break
                nk = nk * ext[c] + qc
            if not ok:
                continue
            b0 = start[nk - 1] if nk > 0 else 0
            for b in range(b0, start[nk]):
                j = order[lo + b]
                if j <= i:
                    continue
                d2 = 0.0
                for c in range(m):
                    dc = p[j, c] - p[i, c]
                    d2 += dc * dc
                if d2 <= r2:
                    if nnb[i] >= width:
                        return False
                    nbr[i, nnb[i]] = j
                    nnb[i] += 1
                    cnt[i] += 1.0
                    cnt[j] += 1.0
    return True


@_njit
def _step(p, v, p0, t, r, vmax, s_lim, k_thr, dt, model, nbr, nnb, cnt, wgt, acc):
    """One model step of every agent from the pairs in nbr (accel_batch's terms, pair by pair:
    agent i gets +(w_i e + d - c_i u), agent j -(w_j e + d - c_j u))."""
    N, m = p.shape
    tt = t if t > dt else dt
    for i in range(N):
        c_i = cnt[i]
        if model == 0:
            w = c_i / tt
            if k_thr * c_i > w:
                w = k_thr * c_i
        elif model == 1:
            w = c_i / tt
        else:
            w = 1.0 / c_i if c_i > 0 else 0.0
        wgt[i] = w
        for c in range(m):
            acc[i, c] = 0.0
    for i in range(N):
        c_i = cnt[i]
        w_i = wgt[i]
        for a in range(nnb[i]):
            j = nbr[i, a]
            c_j = cnt[j]
            w_j = wgt[j]
            d2 = 0.0
            for c in range(m):
                dc = p[j, c] - p[i, c]
                d2 += dc * dc
            dd = d2 if d2 > COINCIDENT_M * COINCIDENT_M else COINCIDENT_M * COINCIDENT_M
            inv = 1.0 / np.sqrt(dd)
            for c in range(m):
                dc = p[j, c] - p[i, c]
                uc = dc * inv
                if model == 2:
                    ec = v[j, c] - v[i, c]
                else:
                    ec = dc - (p0[j, c] - p0[i, c])
                acc[i, c] += w_i * ec + dc - c_i * uc
                acc[j, c] -= w_j * ec + dc - c_j * uc
    for i in range(N):
        # clip_norm(acc, s)
        nrm = 0.0
        for c in range(m):
            nrm += acc[i, c] * acc[i, c]
        nrm = np.sqrt(nrm)
        scale = s_lim / (nrm if nrm > 1e-300 else 1e-300)
        if scale > 1.0:
            scale = 1.0
        # integrate: v <- v_max tanh(|v + a dt| / v_max) (v + a dt) / |v + a dt|
        sp = 0.0
        for c in range(m):
            v[i, c] = v[i, c] + acc[i, c] * scale * dt
            sp += v[i, c] * v[i, c]
        sp = np.sqrt(sp)
        if sp < 1e-12:
            sp = 1e-12
        f = vmax * np.tanh(sp / vmax) / sp
        for c in range(m):
            v[i, c] = v[i, c] * f
    for i in range(N):
        for c in range(m):
            p[i, c] = p[i, c] + v[i, c] * dt


@_njit
def _run(p, v, p0, step0, steps, every, n_group, r, vmax, s_lim, k_thr, dt, model, dense,
         out_p, out_v, s0, nbr, nnb, cnt, wgt, acc, offs, cq, key, start, order):
    N = p.shape[0]
    s = s0
    for k in range(step0, step0 + steps):
        for lo in range(0, N, n_group):
            if not _neighbours(p, lo, lo + n_group, r, nbr, nnb, cnt, dense, offs, cq, key, start, order):
                return k, s, False
        _step(p, v, p0, k * dt, r, vmax, s_lim, k_thr, dt, model, nbr, nnb, cnt, wgt, acc)
        if (k + 1) % every == 0:
            out_p[s] = p
            out_v[s] = v
            s += 1
    return step0 + steps, s, True


DENSE_MAX_N = 64  # at or below, all pairs of a group are tested (no cell list)


def run_flock(pos0_m: np.ndarray, vel0_m_s: np.ndarray, params, steps: int, every: int,
              n_group: int | None = None, progress=None) -> tuple[np.ndarray, np.ndarray]:
    """Integrate ``steps`` model steps from (pos0, vel0) (N, m); sample every ``every`` steps.

    ``n_group``: agents per independent flock (an ensemble of N / n_group groups, contiguous);
    default one flock. Returns (pos, vel), each (steps // every + 1, N, m): sample 0 the start.
    ``params``: ``ModelParams`` (global reference). Same numbers as ``Flock`` + ``integrate``.
    A non-finite initial state is refused (ValueError), as ``Flock`` refuses it.
    """
    if numba is None:
        raise RuntimeError(NUMBA_ERROR)
    if params.model not in MODEL_CODES:
        raise ValueError(f"unknown model {params.model!r}")
    p = np.array(pos0_m, dtype=np.float64, order="C")
    v = np.array(vel0_m_s, dtype=np.float64, order="C")
    if not (np.isfinite(p).all() and np.isfinite(v).all()):
        raise ValueError("initial positions and velocities must be finite")  # as Flock
    p0 = p.copy()
    N, m = p.shape
    n_group = N if n_group is None else int(n_group)
    if N % n_group:
        raise ValueError("N must be a multiple of n_group")
    n_samples = steps // every + 1
    out_p = np.empty((n_samples, N, m))
    out_v = np.empty((n_samples, N, m))
    out_p[0], out_v[0] = p, v
    width = 32
    nbr = np.empty((N, width), dtype=np.int64)
    nnb = np.zeros(N, dtype=np.int64)
    acc = np.empty((N, m))
    cnt = np.empty(N)
    wgt = np.empty(N)
    dense = n_group <= DENSE_MAX_N
    import itertools

    offs = np.array(list(itertools.product((-1, 0, 1), repeat=m)), dtype=np.int64)
    cq = np.empty((N, m), dtype=np.int64)
    key = np.empty(N, dtype=np.int64)
    order = np.empty(N, dtype=np.int64)
    start = np.empty(4 * N + 64, dtype=np.int64)
    k, s = 0, 1
    chunk = max(every, (200_000 // max(N, 1)) // every * every) if progress else steps
    while k < steps:
        todo = min(chunk, steps - k)
        k_new, s_new, ok = _run(p, v, p0, k, todo, every, n_group, params.radius_m,
                                params.max_speed_m_s, params.accel_limit_m_s2, params.threshold_k,
                                params.dt_s, MODEL_CODES[params.model], dense, out_p, out_v, s,
                                nbr, nnb, cnt, wgt, acc, offs, cq, key, start, order)
        if not ok:  # a row or the cell table was full before step k_new: grow it, redo that step
            if int(nnb.max()) >= width:
                width *= 2
                nbr = np.empty((N, width), dtype=np.int64)
            else:
                start = np.empty(2 * start.shape[0], dtype=np.int64)
                if start.shape[0] > 64 * N + (1 << 24):  # an absurdly sparse cloud: all pairs
                    dense = True
            k, s = k_new, s_new
            continue
        k, s = k_new, s_new
        if progress is not None:
            progress(k, steps)
    return out_p, out_v
