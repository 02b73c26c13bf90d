"""Model parameters: one frozen dataclass, every default defined once (the paper's).

Symbols of the paper -> names here:
    r_i          radius_m                 interaction radius (m)
    v_i^max      max_speed_m_s            speed bound (m/s)
    t_i^vmax     time_to_max_speed_s      time to reach v_max (s)
    s_i          accel_limit_m_s2         = v_max / t_vmax (m/s^2)
    k            threshold_k              threshold weight factor, phi_min = k |N_i|
    dt           dt_s                     the model's own integration step (s)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Literal

from flockctl.errors import ParameterError

ModelName = Literal["position", "nothreshold", "posvel"]
MODELS: tuple[str, ...] = ("position", "nothreshold", "posvel")
ReferenceMode = Literal["global", "pair"]
REFERENCES: tuple[str, ...] = ("global", "pair")


@dataclass(frozen=True)
class ModelParams:
    """Parameters of the flocking law (defaults: the paper's, n = 50 in 2D)."""

    model: str = "position"
    radius_m: float = 7.5
    max_speed_m_s: float = 5.0
    time_to_max_speed_s: float = 1.0
    threshold_k: float = 0.1
    dt_s: float = 0.01
    #: "global": the paper's p_j(0) - p_i(0); "pair": reference taken when j enters N_i.
    reference: str = "global"

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ParameterError("model", f"must be one of {', '.join(MODELS)}, got {self.model!r}")
        if self.reference not in REFERENCES:
            raise ParameterError(
                "reference", f"must be one of {', '.join(REFERENCES)}, got {self.reference!r}"
            )
        for name in ("radius_m", "max_speed_m_s", "time_to_max_speed_s", "threshold_k", "dt_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(name, f"must be a number, got {value!r}")
            if not math.isfinite(value) or value <= 0:
                raise ParameterError(name, f"must be finite and > 0, got {value!r}")
        if self.dt_s > 0.1:
            raise ParameterError("dt_s", f"model step must be <= 0.1 s, got {self.dt_s}")

    @property
    def accel_limit_m_s2(self) -> float:
        """s = v_max / t_vmax (m/s^2)."""
        return self.max_speed_m_s / self.time_to_max_speed_s

    def with_(self, **changes: object) -> "ModelParams":
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))
