"""The pure flocking core: numpy and the standard library only (no I/O, clocks, global RNG)."""

from flockctl.model.flocking import (
    PairSet,
    AccelResult,
    Flock,
    accel_agent,
    accel_batch,
    clip_norm,
    integrate,
    saturate_speed,
)
from flockctl.model.metrics import METRIC_COLUMNS, FlockMetrics, flock_metrics
from flockctl.model.neighbors import VerletList, find_pairs
from flockctl.model.params import MODELS, ModelParams

__all__ = [
    "AccelResult",
    "Flock",
    "FlockMetrics",
    "METRIC_COLUMNS",
    "MODELS",
    "ModelParams",
    "PairSet",
    "VerletList",
    "accel_agent",
    "accel_batch",
    "clip_norm",
    "find_pairs",
    "flock_metrics",
    "integrate",
    "saturate_speed",
]
