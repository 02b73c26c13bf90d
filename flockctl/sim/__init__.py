"""Batch simulator: the paper's scenario (and others) on the pure model core.

``run(cfg)`` integrates one flock; ``run_many(cfgs)`` integrates several independent flocks of the
same size and law together in one kernel call per step (an ensemble: seeds of a study), which is
how ``flockctl compare`` and the studies run. Both return ``SimResult`` objects holding the
sampled trajectory (``t``, ``pos``, ``vel``), the metrics time series and a headline summary.

Nothing here does I/O except ``write_outputs`` (and ``compare.write_comparison``); randomness
comes from ``np.random.default_rng(seed)``.

The parts (the names below are importable from ``flockctl.sim`` itself):

- ``config``: ``SimConfig``, one run, validated when built;
- ``scenario``: the initial state (the paper's square, the late join's two halves) and the late
  join's transit;
- ``runner``: ``run``, ``run_many``: check an ensemble and pick its path;
- ``ideal``: the ideal path (``Flock``, or its compiled form ``flockctl.fast``);
- ``plant``: the vehicle-model path (held commands, plant, measurements, the pair reference);
- ``result``: ``SimResult``;
- ``summary``: the headline figures (``summarize``); ``latejoin``: the late join's report;
- ``outputs``: metrics.csv, trajectory.npz, summary.json, figures;
- ``compare``: ``flockctl compare`` (every law on the same seeds); ``plots``: the figures
  (matplotlib, imported only when figures are wanted).
"""

from flockctl.sim.config import LAWS, PAPER_N, PAPER_SQUARE_M, SCENARIOS, SimConfig
from flockctl.sim.latejoin import merge_report
from flockctl.sim.outputs import CSV_COLUMNS, config_dict, write_metrics_csv, write_outputs
from flockctl.sim.plant import PLANT_COLUMNS
from flockctl.sim.result import ProgressFn, SimResult
from flockctl.sim.runner import KERNELS, kernel_error, kernel_for, run, run_many
from flockctl.sim.scenario import initial_conditions, merge_halves, merge_transit
from flockctl.sim.summary import formation_rigidity, steering_report, summarize

__all__ = [
    "CSV_COLUMNS",
    "KERNELS",
    "LAWS",
    "PAPER_N",
    "PAPER_SQUARE_M",
    "PLANT_COLUMNS",
    "SCENARIOS",
    "ProgressFn",
    "SimConfig",
    "SimResult",
    "config_dict",
    "formation_rigidity",
    "initial_conditions",
    "kernel_error",
    "kernel_for",
    "merge_halves",
    "merge_report",
    "merge_transit",
    "run",
    "run_many",
    "steering_report",
    "summarize",
    "write_metrics_csv",
    "write_outputs",
]
