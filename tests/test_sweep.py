"""flockctl sweep: the grid, the rows, and the same results.csv locally and on a Dask cluster."""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from flockctl.cli import main
from flockctl.errors import ConfigError, ParameterError
from flockctl.sim import SimConfig, run_many, summarize
from flockctl.sweep import load_grid, results_csv, run_grid, write_sweep

ckernel = pytest.importorskip("flockctl.ckernel")
needs_c = pytest.mark.skipif(not ckernel.available(), reason=f"the C kernel is not built: {ckernel.CKERNEL_ERROR}")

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
@pytest.mark.parametrize("kernel", ["numpy", pytest.param("c", marks=needs_c)])
def test_results_identical_locally_and_on_a_dask_cluster(tmp_path, kernel):
    distributed = pytest.importorskip("distributed", reason="Dask's distributed: pip install 'flockctl[sweep]'")
    g = load_grid(grid_file(tmp_path))
    rows, info = run_grid(g, kernel=kernel)
    local = write_sweep(g, rows, info, tmp_path / "local", plots=False).read_text()
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        out = tmp_path / "dask"
        rc = main(["sweep", str(grid_file(tmp_path)), "--out", str(out), "--dask",
                   cluster.scheduler_address, "--no-progress", "--kernel", kernel])
        assert rc == 0
    assert (out / "results.csv").read_text() == local
    assert (out / "sweep.png").stat().st_size > 10_000
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["backend"] == "dask" and meta["kernel"] == kernel
    assert [c["kernel"] for c in meta["cases"]] == [kernel, kernel, "numpy", "numpy"]  # field: numpy


def _counting(monkeypatch, module, name):
    """Count the calls of ``module.name``, which still runs."""
    calls = []
    real = getattr(module, name)

    def counted(*a, **kw):
        calls.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(module, name, counted)
    return calls


AGENT_GRID = """
[sweep]
level = "agents"
vehicles = [2]
duration_s = [4.0]
"safety.max_speed_m_s" = [2.0, 3.0]
seeds = [7]
"""


def test_agent_level_cases_fly_the_real_agents_in_lockstep_the_same_on_dask(tmp_path):
    """``level = "agents"``: each case a lockstep flight of the real agents per seed; the rows are
    the flights' figures, byte-identical locally and on a Dask cluster (separate processes)."""
    distributed = pytest.importorskip("distributed", reason="Dask's distributed: pip install 'flockctl[sweep]'")
    g = load_grid(grid_file(tmp_path, AGENT_GRID))
    assert len(g.cases) == 2 and g.cases[1].values[-1] == ("safety.max_speed_m_s", 3.0)
    rows, info = run_grid(g)
    assert [r["ok"] for r in rows] == [True, True]
    assert all(r["min_separation_m"] > 0.5 and r["vehicles"] == 2 for r in rows)
    local = write_sweep(g, rows, info, tmp_path / "local", plots=False).read_text()
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        out = tmp_path / "dask"
        rc = main(["sweep", str(grid_file(tmp_path, AGENT_GRID)), "--out", str(out), "--dask",
                   cluster.scheduler_address, "--no-progress", "--no-plots"])
        assert rc == 0
    assert (out / "results.csv").read_text() == local
    meta = json.loads((out / "sweep.json").read_text())
    assert [c["kernel"] for c in meta["cases"]] == ["lockstep", "lockstep"]


@pytest.mark.parametrize("body, key", [
    ('level = "agents"\n"safety.max_speed_m_s" = [-1.0]', "sweep.safety.max_speed_m_s"),
    ('level = "agents"\nnosuch = [1]', "sweep.nosuch"),
    ('level = "agents"\n"bogus.key" = [1]', "sweep.bogus"),
    ('level = "swarm"', "sweep.level"),
])
def test_agent_level_grid_errors_name_the_key(tmp_path, body, key):
    with pytest.raises(ConfigError) as e:
        load_grid(grid_file(tmp_path, "[sweep]\n" + body + "\n"))
    assert (e.value.key or "").startswith(key), (e.value.key, str(e.value))
    assert str(grid_file(tmp_path, "[sweep]\n" + body + "\n")) in str(e.value)


@needs_c
def test_kernel_c_runs_the_ideal_cases_compiled_and_the_field_cases_on_numpy(tmp_path, monkeypatch):
    g = load_grid(grid_file(tmp_path))
    numpy_rows, numpy_info = run_grid(g)
    calls = _counting(monkeypatch, ckernel, "run_flock")
    rows, info = run_grid(g, kernel="c")
    assert len(calls) == 2  # the two position cases, each one ensemble call; never the field ones
    assert info["kernel"] == "c" and info["compiled_cases"] == 2 and numpy_info["compiled_cases"] == 0
    assert [(r["case"], r["seed"]) for r in rows] == [(r["case"], r["seed"]) for r in numpy_rows]
    for case in g.cases[:2]:  # each position row is the C kernel's run of that case and seed
        want = [summarize(r) for r in run_many(list(case.configs), kernel="c")]
        got = [r for r in rows if r["case"] == case.index]
        for w, r, n in zip(want, got, [r for r in numpy_rows if r["case"] == case.index]):
            for k, v in w.items():
                both_nan = math.isnan(v) and math.isnan(r[k])
                assert both_nan or r[k] == v, k
                assert both_nan or r[k] == pytest.approx(n[k], rel=1e-6, abs=1e-9), k  # numpy's, to rounding
    for a, b in zip(rows[4:], numpy_rows[4:]):  # the field cases: numpy's rows, exactly
        assert results_csv(g, [a]) == results_csv(g, [b])
    assert len(calls) == 4


def test_a_kernel_that_cannot_run_is_refused_before_any_case(tmp_path, monkeypatch):
    g = load_grid(grid_file(tmp_path))
    with pytest.raises(ParameterError, match="must be one of numpy, numba, c"):
        run_grid(g, kernel="fortran")
    monkeypatch.setattr(ckernel, "available", lambda: False)
    monkeypatch.setattr(ckernel, "CKERNEL_ERROR", "the C kernel flockctl._ckernel is not built (test)")
    from flockctl import sweep

    ran = _counting(monkeypatch, sweep, "run_case")
    with pytest.raises(ParameterError, match="not built"):
        run_grid(g, kernel="c")
    assert ran == []
    field_only = load_grid(grid_file(tmp_path, "[sweep]\nlaw = 'field'\nagents = 6\nduration_s = 2.0\nseeds = 1\n"))
    rows, info = run_grid(field_only, kernel="c")  # nothing to compile: runs, on numpy
    assert len(rows) == 1 and len(ran) == 1 and info["compiled_cases"] == 0


@needs_c
def test_cli_kernel_c_says_which_cases_it_compiles(tmp_path, capsys):
    assert main(["sweep", str(grid_file(tmp_path)), "--out", str(tmp_path / "o"), "--no-progress",
                 "--no-plots", "--kernel", "c"]) == 0
    assert "kernel c: 2 of 4 cases (the others, of the vehicle-model path, on numpy)" in capsys.readouterr().out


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
