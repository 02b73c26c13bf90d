"""What a run returns: ``SimResult`` (the sampled trajectory, the metrics, extras)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from flockctl.sim.config import SimConfig
from flockctl.sim.summary import summarize


@dataclass
class SimResult:
    """Sampled output of one run. ``pos``/``vel`` are (T, N, m); ``metrics`` column -> (T,)."""

    config: SimConfig
    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    metrics: dict[str, np.ndarray]
    extra: dict[str, object] = field(default_factory=dict)

    def summary(self) -> dict:
        return summarize(self)


ProgressFn = Callable[[int, int], None]
