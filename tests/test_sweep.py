"""flockctl sweep: the grid, the rows, and the same results.csv locally and on a Dask cluster."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from flockctl.cli import main
from flockctl.errors import ConfigError
from flockctl.sim import SimConfig, run_many, summarize
from flockctl.sweep import load_grid, results_csv, run_grid, write_sweep

GRID = """
[sweep]
law = ["position", "field"]
agents = [8]
duration_s = [3.0]
"model.radius_m" = [6.0, 7.5]
seeds = [5101, 5102]
"""


def grid_file(tmp_path: Path, text: str = GRID) -> Path:
    p = tmp_path / "grid.toml"
    p.write_text(text)
    return p


def test_grid_is_crossed_and_every_case_validated(tmp_path):
    g = load_grid(grid_file(tmp_path))
    assert g.keys == ("law", "agents", "duration_s", "model.radius_m") and g.seeds == (5101, 5102)
    assert len(g.cases) == 4
    c = g.cases[3]
    assert dict(c.values) == {"law": "field", "agents": 8, "duration_s": 3.0, "model.radius_m": 7.5}
    assert [cfg.seed for cfg in c.configs] == [5101, 5102]
    assert all(cfg.law == "field" and cfg.model.radius_m == 7.5 and cfg.agents == 8 for cfg in c.configs)
    assert g.cases[0].configs[0].law == "paper" and g.cases[0].configs[0].model.model == "position"


@pytest.mark.parametrize("body,key", [
    ("law = ['position', 'flying']", "sweep.law"),
    ("agentz = [3]", "sweep.agentz"),
    ("agents = [1]", "sweep.agents"),
    ("'model.radius_m' = [-1.0]", "sweep.model.radius_m"),
    ("seeds = [1, 1]", "sweep.seeds"),
    ("duration_s = []", "sweep.duration_s"),
])
def test_grid_errors_name_the_key_and_the_file(tmp_path, body, key):
    p = grid_file(tmp_path, "[sweep]\n" + body + "\n")
    with pytest.raises(ConfigError) as exc:
        load_grid(p)
    assert exc.value.key == key and exc.value.file == str(p), str(exc.value)


def test_rows_are_the_runs_summaries(tmp_path):
    g = load_grid(grid_file(tmp_path))
    rows, info = run_grid(g)
    assert info["backend"] == "local" and len(rows) == 8
    assert [(r["case"], r["seed"]) for r in rows] == [(c, s) for c in range(4) for s in (5101, 5102)]
    # a row is the summary of that case and seed (run here on its own, not in the ensemble)
    want = summarize(run_many([SimConfig(agents=8, duration_s=3.0, seed=5102)
                               .with_(model=g.cases[0].configs[0].model)])[0])
    got = rows[1]
    assert got["law"] == "position" and got["model.radius_m"] == 6.0
    for k, v in want.items():
        assert (math.isnan(v) and math.isnan(got[k])) or got[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    text = results_csv(g, rows)
    head = next(csv.reader([text.splitlines()[0]]))
    assert head[:6] == ["case", "seed", "law", "agents", "duration_s", "model.radius_m"]
    assert "gamma_mean_after_20s" in head and "tracking_error_max_m" in head  # field rows add it
    assert len(text.splitlines()) == 9


@pytest.mark.timeout(120)
def test_results_identical_locally_and_on_a_dask_cluster(tmp_path):
    distributed = pytest.importorskip("distributed", reason="Dask's distributed: pip install 'flockctl[sweep]'")
    g = load_grid(grid_file(tmp_path))
    rows, _ = run_grid(g)
    local = write_sweep(g, rows, {"backend": "local"}, tmp_path / "local", plots=False).read_text()
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        out = tmp_path / "dask"
        rc = main(["sweep", str(grid_file(tmp_path)), "--out", str(out), "--dask",
                   cluster.scheduler_address, "--no-progress"])
        assert rc == 0
    assert (out / "results.csv").read_text() == local
    assert (out / "sweep.png").stat().st_size > 10_000
    assert '"backend": "dask"' in (out / "sweep.json").read_text()


def test_cli_local_sweep_writes_csv_json_and_figure(tmp_path, capsys):
    p = grid_file(tmp_path, "[sweep]\nlaw = 'position'\nagents = 6\nduration_s = 2.0\nseeds = 3\n")
    assert main(["sweep", str(p), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    assert "1 cases x 3 seeds = 3 runs" in capsys.readouterr().out
    rows = list(csv.DictReader(open(tmp_path / "o" / "results.csv")))
    assert [r["seed"] for r in rows] == ["0", "1", "2"]
    assert all(np.isfinite(float(r["gamma_final"])) for r in rows)
    assert (tmp_path / "o" / "sweep.png").exists()


def test_the_shipped_example_grid_loads():
    g = load_grid(Path(__file__).resolve().parents[1] / "configs" / "sweep_example.toml")
    assert len(g.cases) == 8 and len(g.seeds) == 4
