"""Ahead-of-time compiled batch integrator (C): ``flockctl.fast``'s kernel without numba's start-up.

``flockctl sim --kernel c``. The extension ``flockctl._ckernel`` (``flockctl/_ckernel.c``, plain
CPython C API and the buffer protocol) is built at install when a C compiler is present and is
optional: without it this module imports, ``available()`` is False and ``run_flock`` raises with
how to build it. numpy stays the default and the reference: the C functions are ``fast.py``'s
``_neighbours``, ``_step`` and ``_run`` line for line (the same quantities per model step as
``flockctl.model.flocking.accel_batch`` + ``integrate``, pairs summed in the same order), so
trajectories agree with ``Flock`` to rounding (``tests/model/test_ckernel.py``). After the run,
``flock_metrics_series`` computes every sample's metrics in C as well (the numpy form's pairs).

The onboard agent uses one function of it, ``field_steps``: the model-step loop of the field law's
fused tick (``flockctl.agent.law.FieldLaw._step_fused``, the law's CPU per tick), where the
extension is built (``FieldLaw.kernel``; "python" runs the same loop in Python). Its kernel stays
``field_agent_step`` / ``accel_agent`` (STYLE rule 2): ``tests/agent/test_law_fused.py`` pins both
fused kernels to ``FieldLaw.step_reference`` (1e-12) and the C loop to the Python one (1e-14).

Why: one ``flockctl sim`` of 50 agents is ~0.07 s of compiled steps, but ``import numba`` and
loading its cache take 0.7-1.3 s; this module costs an ``import`` of a small shared library.
"""

from __future__ import annotations

import math

import numpy as np

try:  # built by setup.py at install; optional
    from flockctl import _ckernel

    CKERNEL_ERROR: str | None = None
except ImportError as exc:  # pragma: no cover - depends on the build
    _ckernel = None
    CKERNEL_ERROR = (f"the C kernel flockctl._ckernel is not built ({exc}); it is compiled at "
                     "install when a C compiler and the Python headers are present: install them, "
                     "then reinstall flockctl (pip install -e .), or in a source tree run "
                     "python setup.py build_ext --inplace")

MODEL_CODES = {"position": 0, "nothreshold": 1, "posvel": 2}  # as flockctl.fast
DENSE_MAX_N = 64  # at or below, all pairs of a group are tested (no cell list), as flockctl.fast


def available() -> bool:
    return _ckernel is not None


def field_steps(*args):
    """The model steps of the field law's fused tick (``FieldLaw._step_fused``, which builds the
    arguments; ``flockctl._ckernel.field_steps`` documents them): updates the state and pair
    arrays in place, returns the last step's command, acceleration, count and the tether flag.
    Raises (ValueError / TypeError) on a malformed argument, never reads outside a buffer."""
    if _ckernel is None:
        raise RuntimeError(CKERNEL_ERROR)
    return _ckernel.field_steps(*args)


def flock_metrics_series(pos_T: np.ndarray, vel_T: np.ndarray, radius_m: float, *,
                         collision_m: float = 0.5) -> dict[str, np.ndarray]:
    """``flockctl.model.metrics.flock_metrics_series`` compiled: column -> (T,), the same columns.

    Every pair of each sample in C (``_ckernel.metrics_series``) up to ``SERIES_DENSE_MAX_N``
    agents, where the numpy form also takes every pair: the same pairs (the same d2 against the
    same r^2), so the counts, the union, the collisions and the minimum separation are equal; the
    sums (gamma, the means) agree to rounding (tests/model/test_ckernel.py; a 3-D speed within
    rounding of the 1e-12 cut-off of a zero velocity can fall on the other side of it). Fewer
    than 2 or more than ``SERIES_DENSE_MAX_N`` agents, a non-finite number anywhere, or a radius
    or collision distance whose square is not finite: the numpy form."""
    from flockctl.model.metrics import METRIC_COLUMNS, SERIES_DENSE_MAX_N
    from flockctl.model.metrics import flock_metrics_series as numpy_form

    pos = np.ascontiguousarray(pos_T, dtype=np.float64)
    vel = np.ascontiguousarray(vel_T, dtype=np.float64)
    try:  # squared as the numpy form squares them (a float32 radius squares in float32)
        r2, c2 = float(radius_m ** 2), float(collision_m ** 2)
    except (OverflowError, TypeError, ValueError):
        r2 = c2 = math.nan  # the numpy form's own error, or its numbers
    if (_ckernel is None or pos.ndim != 3 or pos.shape != vel.shape or pos.shape[2] not in (2, 3)
            or not 2 <= pos.shape[1] <= SERIES_DENSE_MAX_N
            or not (math.isfinite(r2) and math.isfinite(c2) and r2 >= 0 and c2 >= 0)
            or not (np.isfinite(pos).all() and np.isfinite(vel).all())):
        return numpy_form(pos, vel, radius_m, collision_m=collision_m)
    out = np.empty((pos.shape[0], len(METRIC_COLUMNS)))
    _ckernel.metrics_series(pos, vel, out, r2, c2)
    return {name: out[:, k].copy() for k, name in enumerate(METRIC_COLUMNS)}


def run_flock(pos0_m: np.ndarray, vel0_m_s: np.ndarray, params, steps: int, every: int,
              n_group: int | None = None, progress=None) -> tuple[np.ndarray, np.ndarray]:
    """Integrate ``steps`` model steps from (pos0, vel0) (N, m); sample every ``every`` steps.

    The same contract as ``flockctl.fast.run_flock``: ``n_group`` agents per independent flock
    (contiguous groups; default one flock); returns (pos, vel), each (steps // every + 1, N, m),
    sample 0 the start; ``params`` a ``ModelParams`` (global reference). A non-finite initial
    state is refused (ValueError), as ``Flock`` refuses it.
    """
    if _ckernel is None:
        raise RuntimeError(CKERNEL_ERROR)
    if params.model not in MODEL_CODES:
        raise ValueError(f"unknown model {params.model!r}")
    p = np.array(pos0_m, dtype=np.float64, order="C")
    v = np.array(vel0_m_s, dtype=np.float64, order="C")
    if p.ndim != 2 or p.shape != v.shape or p.shape[1] not in (2, 3):
        raise ValueError("pos0 and vel0 must both be (N, 2) or (N, 3)")
    if not (np.isfinite(p).all() and np.isfinite(v).all()):
        raise ValueError("initial positions and velocities must be finite")
    p0 = p.copy()
    N, m = p.shape
    n_group = N if n_group is None else int(n_group)
    if n_group < 1 or N % n_group:
        raise ValueError("N must be a multiple of n_group")
    steps, every = int(steps), int(every)
    if steps < 0 or every < 1:
        raise ValueError("steps must be >= 0 and every >= 1")
    n_samples = steps // every + 1
    out_p = np.empty((n_samples, N, m))
    out_v = np.empty((n_samples, N, m))
    out_p[0], out_v[0] = p, v
    dense = n_group <= DENSE_MAX_N
    k, s = 0, 1
    chunk = max(every, (200_000 // max(N, 1)) // every * every) if progress else steps
    while k < steps:
        todo = min(chunk, steps - k)
        s = _ckernel.run(p, v, p0, out_p, out_v, k, todo, every, s, n_group, params.radius_m,
                         params.max_speed_m_s, params.accel_limit_m_s2, params.threshold_k,
                         params.dt_s, MODEL_CODES[params.model], dense)
        k += todo
        if progress is not None:
            progress(k, steps)
    return out_p, out_v
