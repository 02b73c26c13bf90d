"""The batch simulator's configuration: ``SimConfig`` (one run), validated when built."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from flockctl.errors import ParameterError
from flockctl.model import ModelParams
from flockctl.model.field import FieldParams, check_field_model
from flockctl.model.navigation import NavParams, SteerCommand
from flockctl.model.plant import NoiseParams, PlantParams

PAPER_SQUARE_M = 25.0
PAPER_N = 50
LAWS: tuple[str, ...] = ("paper", "field")
SCENARIOS: tuple[str, ...] = ("paper", "merge")


@dataclass(frozen=True)
class SimConfig:
    """One batch run. Defaults: the paper's scenario (n = 50, 2D, 100 s)."""

    model: ModelParams = field(default_factory=ModelParams)
    agents: int = PAPER_N
    dim: int = 2
    duration_s: float = 100.0
    sample_period_s: float = 0.1
    seed: int = 0
    #: side of the initial square; None = 25 m x sqrt(N / 50) (the paper's density)
    square_side_m: float | None = None
    init_speed_max_m_s: float = 1.0
    collision_m: float = 0.5
    #: "paper": the law ``model.model`` flies the vehicle directly (its integrator state is the
    #: velocity setpoint); "field": reference-model flocking (flockctl.model.field)
    law: str = "paper"
    plant: PlantParams = field(default_factory=PlantParams)
    noise: NoiseParams = field(default_factory=NoiseParams)
    field: FieldParams = field(default_factory=FieldParams)
    #: rate of the control loop (Hz); None = every model step. Measurements are taken at each
    #: tick and held; the command is held between ticks; the model is sub-stepped at dt.
    control_rate_hz: float | None = None
    #: common migration velocity (m/s), one value per axis; None = no migration. Field law: the
    #: command ``migrate`` from t = 0 (the frame ramps to it at ``nav.accel_m_s2``)
    migrate_m_s: tuple[float, ...] | None = None
    #: field law: the command ``goto`` (a point of the frame, m) from t = 0; None = none
    goto_m: tuple[float, ...] | None = None
    #: field law: how commands are flown (cruise speed, ramps)
    nav: NavParams = NavParams()
    #: minimum spacing of the initial placement (m); None = the paper's plain uniform square
    min_spacing_m: float | None = None
    #: p(0) is the mean of the measurements over this hover before the start (s; plant path)
    p0_average_s: float = 1.0
    #: "paper": one flock in the square. "merge" (late join): two half-flocks (the first n // 2
    #: agents, then the rest), each in a square at the paper's density, ``merge_gap_m`` apart
    #: along x, every agent with its p(0) at t = 0; each half is sent towards the other half's
    #: centroid at ``merge_speed_m_s`` (``merge_transit``: added to the command outside the model,
    #: as a migration is) until ``merge_engage_s`` after the flock's first contact (the first
    #: control tick at which an agent of one half is within r of one of the other;
    #: ``SimResult.extra["merge_contact_s"]``), then switched off for the whole flock. Defaults:
    #: contact at about 16 s, long after t = 0 and after the paper's weight has reached its
    #: floor (t > 1/k = 10 s); 2 s of engagement carry the halves up to ~4 m into range.
    scenario: str = "paper"
    merge_gap_m: float = 40.0
    merge_speed_m_s: float = 1.0
    merge_engage_s: float = 2.0
    #: field law with a control loop slower than dt: between ticks, extrapolate the neighbours'
    #: published references linearly from their last two publications (positions only; see
    #: field.extrapolate_references) instead of holding them
    field_extrapolate: bool = True
    #: pair reference (``model.reference = "pair"``): a pair out of range longer than this
    #: re-takes its reference when it meets again (s)
    pair_gap_s: float = 1.0

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ParameterError("scenario", f"must be one of {', '.join(SCENARIOS)}, got {self.scenario!r}")
        for name in ("merge_gap_m", "merge_speed_m_s", "merge_engage_s", "pair_gap_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ParameterError(name, f"must be a finite number >= 0, got {v!r}")
        if self.law not in LAWS:
            raise ParameterError("law", f"must be one of {', '.join(LAWS)}, got {self.law!r}")
        if self.law == "field":
            check_field_model(self.model)
        if self.control_rate_hz is not None:
            r = self.control_rate_hz
            if isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r) or r <= 0:
                raise ParameterError("control_rate_hz", f"must be > 0, got {r!r}")
            if 1.0 / r < self.model.dt_s * (1 - 1e-9):
                raise ParameterError("control_rate_hz", f"must be <= 1 / dt = {1 / self.model.dt_s:g} Hz")
        if self.migrate_m_s is not None:
            mig = self.migrate_m_s
            if not isinstance(mig, tuple) or len(mig) != self.dim or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in mig
            ):
                raise ParameterError("migrate_m_s", f"must be {self.dim} finite numbers, got {mig!r}")
        if self.goto_m is not None:
            g = self.goto_m
            if not isinstance(g, tuple) or len(g) != self.dim or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in g
            ):
                raise ParameterError("goto_m", f"must be {self.dim} finite numbers, got {g!r}")
            if self.law != "field":
                raise ParameterError("goto_m", "goto is a command of the field law (--model field)")
            if self.migration is not None:
                raise ParameterError("goto_m", "give either a migration or a goto, not both")
        if not isinstance(self.p0_average_s, (int, float)) or not math.isfinite(self.p0_average_s) \
                or self.p0_average_s < 0:
            raise ParameterError("p0_average_s", f"must be >= 0, got {self.p0_average_s!r}")
        if self.min_spacing_m is not None:
            ms = self.min_spacing_m
            if isinstance(ms, bool) or not isinstance(ms, (int, float)) or not math.isfinite(ms) or ms < 0:
                raise ParameterError("min_spacing_m", f"must be >= 0, got {ms!r}")
            if ms > 0 and ms ** self.dim * self.agents > 0.5 * self.side_m ** self.dim:
                raise ParameterError("min_spacing_m", f"{ms} m is too large for {self.agents} agents "
                                     f"in a {self.side_m:g} m square")
        if isinstance(self.agents, bool) or not isinstance(self.agents, int) or self.agents < 2:
            raise ParameterError("agents", f"must be an integer >= 2, got {self.agents!r}")
        if self.dim not in (2, 3):
            raise ParameterError("dim", f"must be 2 or 3, got {self.dim!r}")
        for name in ("duration_s", "sample_period_s", "init_speed_max_m_s", "collision_m"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                raise ParameterError(name, f"must be a finite number >= 0, got {v!r}")
        if self.duration_s <= 0:
            raise ParameterError("duration_s", "must be > 0")
        if self.sample_period_s < self.model.dt_s:
            raise ParameterError(
                "sample_period_s", f"must be >= the model step {self.model.dt_s} s"
            )
        if self.square_side_m is not None and not (
            isinstance(self.square_side_m, (int, float)) and self.square_side_m > 0
        ):
            raise ParameterError("square_side_m", f"must be > 0, got {self.square_side_m!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ParameterError("seed", f"must be an integer >= 0, got {self.seed!r}")

    @property
    def side_m(self) -> float:
        if self.square_side_m is not None:
            return float(self.square_side_m)
        return PAPER_SQUARE_M * math.sqrt(self.agents / PAPER_N)

    @property
    def uses_plant(self) -> bool:
        """True when the run needs the vehicle-model path (any non-ideal setting, or the field law)."""
        return (
            self.law == "field" or not self.plant.ideal or not self.noise.zero
            or self.control_rate_hz is not None or self.migration is not None
            or self.model.reference == "pair" or self.scenario != "paper" or self.goto_m is not None
        )

    @property
    def migration(self) -> np.ndarray | None:
        if self.migrate_m_s is None or not any(self.migrate_m_s):
            return None
        return np.asarray(self.migrate_m_s, dtype=np.float64)

    @property
    def steer(self) -> SteerCommand:
        """The field law's command: goto, migrate, or station keeping."""
        if self.goto_m is not None:
            return SteerCommand.goto(self.goto_m)
        if self.migration is not None:
            return SteerCommand.migrate(self.migrate_m_s)
        return SteerCommand()

    @property
    def substeps(self) -> int:
        """Model steps per control tick."""
        if self.control_rate_hz is None:
            return 1
        return max(1, int(round(1.0 / (self.control_rate_hz * self.model.dt_s))))

    @property
    def label(self) -> str:
        """Short name of the law: ``position``, ``field``, ..."""
        return "field" if self.law == "field" else self.model.model

    @property
    def steps(self) -> int:
        return int(round(self.duration_s / self.model.dt_s))

    @property
    def sample_every(self) -> int:
        return max(1, int(round(self.sample_period_s / self.model.dt_s)))

    def with_(self, **changes) -> "SimConfig":
        return replace(self, **changes)
