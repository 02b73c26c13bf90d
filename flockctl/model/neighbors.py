"""Neighbour search: all unordered pairs (i < j) closer than a cutoff.

Two methods with one result:
- ``dense``: O(n^2) pairwise distances; the fastest below a few hundred agents.
- ``cells``: a uniform cell list (cell side = cutoff) built with numpy sorting and
  ``searchsorted``; cost grows linearly with n at constant density, memory with the pair count.

``VerletList`` keeps the pairs within ``cutoff + skin`` and rebuilds only after some agent moved
more than ``skin / 2`` since the last build; between rebuilds the exact pairs within ``cutoff``
are a subset of the kept ones, so the result is exact, not approximate.

Pure numpy. Positions are ``(N, m)`` arrays in metres; non-finite rows take part in no pair.
"""

from __future__ import annotations

import itertools

import numpy as np

DENSE_MAX_N = 128  # at or below this, the dense method is faster (benchmarks/bench_model.py)


def _finite_rows(pos: np.ndarray) -> np.ndarray:
    return np.isfinite(pos).all(axis=1)


def pairs_dense(pos: np.ndarray, cutoff: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(I, J)`` with ``I < J`` and ``|p_J - p_I| <= cutoff``; O(n^2)."""
    n = pos.shape[0]
    if n < 2:
        empty = np.empty(0, dtype=np.intp)
        return empty, empty.copy()
    ii, jj = np.triu_indices(n, k=1)
    diff = pos[jj] - pos[ii]
    with np.errstate(invalid="ignore"):
        d2 = np.einsum("ij,ij->i", diff, diff)
        keep = d2 <= cutoff * cutoff  # NaN compares False
    return ii[keep].astype(np.intp), jj[keep].astype(np.intp)


def pairs_cells(pos: np.ndarray, cutoff: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(I, J)`` with ``I < J`` and ``|p_J - p_I| <= cutoff``; cell list, ~O(n)."""
    n, m = pos.shape
    ok = _finite_rows(pos)
    idx = np.flatnonzero(ok)
    if idx.size < 2:
        empty = np.empty(0, dtype=np.intp)
        return empty, empty.copy()
    p = pos[idx]
    cell = np.floor((p - p.min(axis=0)) / cutoff).astype(np.int64)
    # Linearise with a padded extent so that cell +/- 1 never aliases another cell.
    extent = cell.max(axis=0) + 3
    if float(np.prod(extent.astype(np.float64))) >= 2.0**62:
        # An absurdly sparse cloud (agents km apart): pairs are few, the dense method is fine
        # per connected blob, but the simplest safe answer is dense on the finite rows.
        ii, jj = pairs_dense(p, cutoff)
        return idx[ii], idx[jj]
    stride = np.ones(m, dtype=np.int64)
    for d in range(m - 2, -1, -1):
        stride[d] = stride[d + 1] * extent[d + 1]
    key = (cell + 1) @ stride
    order = np.argsort(key, kind="stable")
    skey = key[order]

    # Half of the 3^m offsets (plus zero) so each unordered cell pair is visited once.
    offsets = [o for o in itertools.product((-1, 0, 1), repeat=m)]
    half = [o for o in offsets if o > tuple([0] * m)]
    out_i: list[np.ndarray] = []
    out_j: list[np.ndarray] = []
    cutoff2 = cutoff * cutoff

    def emit(a_local: np.ndarray, b_local: np.ndarray) -> None:
        diff = p[b_local] - p[a_local]
        keep = np.einsum("ij,ij->i", diff, diff) <= cutoff2
        out_i.append(a_local[keep])
        out_j.append(b_local[keep])

    # Same cell: for each agent (in sorted order) pair with later agents of its cell.
    starts = np.searchsorted(skey, skey, side="left")
    ends = np.searchsorted(skey, skey, side="right")
    pos_in_sorted = np.arange(skey.size)
    cnt = ends - pos_in_sorted - 1
    a_s, b_s = _expand(pos_in_sorted, pos_in_sorted + 1, cnt)
    emit(order[a_s], order[b_s])
    del starts

    for o in half:
        nkey = key + np.asarray(o, dtype=np.int64) @ stride
        lo = np.searchsorted(skey, nkey, side="left")
        hi = np.searchsorted(skey, nkey, side="right")
        a_local, b_sorted = _expand(np.arange(key.size), lo, hi - lo)
        emit(a_local, order[b_sorted])

    ii = np.concatenate(out_i)
    jj = np.concatenate(out_j)
    lo_, hi_ = np.minimum(ii, jj), np.maximum(ii, jj)
    return idx[lo_].astype(np.intp), idx[hi_].astype(np.intp)


def _expand(owner: np.ndarray, first: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each k, emit (owner[k], first[k] + 0..count[k]-1); vectorised."""
    count = np.maximum(count, 0)
    total = int(count.sum())
    if total == 0:
        empty = np.empty(0, dtype=np.intp)
        return empty, empty.copy()
    rep_owner = np.repeat(owner, count)
    base = np.repeat(first - np.cumsum(count) + count, count)
    return rep_owner, base + np.arange(total)


def find_pairs(
    pos: np.ndarray, cutoff: float, method: str = "auto", groups: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """All pairs within ``cutoff``; ``method`` is ``dense``, ``cells`` or ``auto``.

    ``groups`` (N,) integer labels of independent flocks simulated together (an ensemble): no pair
    crosses groups. They are separated in an extra search dimension, so the result stays exact.
    """
    pos = np.asarray(pos, dtype=np.float64)
    if groups is not None and pos.shape[0]:
        g = np.asarray(groups, dtype=np.float64)
        if g.min() != g.max():
            pos = np.column_stack([pos, g * (4.0 * cutoff)])
    if method == "auto":
        method = "dense" if pos.shape[0] <= DENSE_MAX_N else "cells"
    if method == "dense":
        return pairs_dense(pos, cutoff)
    if method == "cells":
        return pairs_cells(pos, cutoff)
    raise ValueError(f"unknown neighbour method {method!r}")


class VerletList:
    """Candidate pairs within ``cutoff + skin``, rebuilt only when needed (exact).

    ``pairs(pos)`` returns a ``PairSet`` of candidates; the kernel filters them by the true cutoff.
    A rebuild happens when some agent may have moved more than ``skin / 2`` since the last one:
    measured from the positions, or, cheaper, from a caller's bound on the distance moved
    (``moved_m``: e.g. max speed x dt per step, which the caller accumulates exactly).
    """

    def __init__(
        self, cutoff: float, skin: float = 1.0, method: str = "auto", groups: np.ndarray | None = None
    ):
        if cutoff <= 0 or skin < 0:
            raise ValueError("cutoff must be > 0 and skin >= 0")
        self.groups = groups
        self.cutoff = float(cutoff)
        self.skin = float(skin)
        self.method = method
        self._ref: np.ndarray | None = None
        self._pairs = None
        self._moved_m = 0.0
        self.rebuilds = 0
        self.version = 0

    def pairs(self, pos: np.ndarray, moved_m: float | None = None):
        from flockctl.model.flocking import PairSet  # local: flocking imports this module

        if moved_m is not None:
            self._moved_m += moved_m
        if self._needs_rebuild(pos, moved_m is not None):
            I, J = find_pairs(pos, self.cutoff + self.skin, self.method, self.groups)
            self._pairs = PairSet(I, J, pos.shape[0])
            self._ref = pos.copy()
            self._moved_m = 0.0
            self.rebuilds += 1
            self.version += 1
        return self._pairs

    def invalidate(self) -> None:
        """Forget the candidates: the next ``pairs`` call rebuilds (the positions moved unseen)."""
        self._ref = None
        self._pairs = None
        self._moved_m = 0.0

    def _needs_rebuild(self, pos: np.ndarray, have_bound: bool) -> bool:
        ref = self._ref
        if ref is None or ref.shape != pos.shape or self.skin == 0:
            return True
        if have_bound:
            return self._moved_m > 0.5 * self.skin
        ok_now = np.isfinite(pos).all(axis=1)
        if not np.array_equal(ok_now, np.isfinite(ref).all(axis=1)):
            return True  # an agent appeared or vanished
        if not ok_now.any():
            return False
        disp = pos[ok_now] - ref[ok_now]
        moved2 = np.einsum("ij,ij->i", disp, disp)
        return bool(moved2.max() > (0.5 * self.skin) ** 2)
