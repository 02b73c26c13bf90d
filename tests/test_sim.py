"""The batch simulator: the paper's claims (medians over fixed seeds), outputs, determinism."""

import json

import numpy as np
import pytest

from flockctl.compare import run_comparison, table
from flockctl.model import ModelParams
from flockctl.sim import SimConfig, initial_conditions, run, run_many, write_outputs

SEEDS = [0, 1, 2, 3, 4]


@pytest.fixture(scope="module")
def paper_table():
    results = run_comparison(SimConfig(), SEEDS)
    return table(results), results


def med(tab, label, key):
    return tab[label][key]["median"]


def test_position_based_alignment_and_separation(paper_table):
    tab, _ = paper_table
    assert med(tab, "position", "gamma_mean_after_20s") >= 0.95
    sep = med(tab, "position", "min_separation_median_after_20s_m")
    assert 1.2 <= sep <= 2.0, sep


def test_posvel_separation_wider(paper_table):
    tab, _ = paper_table
    sep_pv = med(tab, "posvel", "min_separation_median_after_20s_m")
    assert 2.0 <= sep_pv <= 3.0, sep_pv
    assert sep_pv > med(tab, "position", "min_separation_median_after_20s_m")


def test_no_threshold_loses_alignment(paper_table):
    tab, _ = paper_table
    g_pos = med(tab, "position", "gamma_mean_after_20s")
    g_nt = med(tab, "nothreshold", "gamma_mean_after_20s")
    assert g_nt < g_pos - 0.2, (g_nt, g_pos)
    # and it is a loss over time: late alignment is below early alignment
    _, results = paper_table
    late = np.median([r.metrics["gamma"][r.t >= 80].mean() for r in results["nothreshold"]])
    early = np.median([r.metrics["gamma"][(r.t >= 5) & (r.t < 20)].mean() for r in results["nothreshold"]])
    assert late < early


def test_position_formation_more_rigid_than_posvel(paper_table):
    tab, _ = paper_table
    assert med(tab, "position", "formation_rigidity_m") < med(tab, "posvel", "formation_rigidity_m")


def test_ensemble_equals_single_runs():
    cfg = SimConfig(duration_s=5.0)
    single = [run(cfg.with_(seed=s)) for s in (3, 4)]
    both = run_many([cfg.with_(seed=s) for s in (3, 4)])
    for a, b in zip(single, both):
        np.testing.assert_allclose(a.pos, b.pos, atol=1e-9)
        np.testing.assert_allclose(a.metrics["gamma"], b.metrics["gamma"], atol=1e-9)


def test_deterministic_by_seed_and_seed_matters():
    cfg = SimConfig(duration_s=2.0, agents=20)
    a, b, c = run(cfg), run(cfg), run(cfg.with_(seed=1))
    np.testing.assert_array_equal(a.pos, b.pos)
    assert not np.array_equal(a.pos, c.pos)


def test_initial_conditions_as_in_paper():
    cfg = SimConfig(agents=200)
    pos, vel = initial_conditions(cfg, np.random.default_rng(0))
    side = 25 * np.sqrt(200 / 50)
    assert cfg.side_m == pytest.approx(side)
    assert pos.min() >= 0 and pos.max() <= side
    speed = np.linalg.norm(vel, axis=1)
    assert speed.max() <= 1.0 and speed.min() >= 0
    pos3, vel3 = initial_conditions(cfg.with_(dim=3), np.random.default_rng(0))
    assert pos3.shape == (200, 3) and np.linalg.norm(vel3, axis=1).max() <= 1.0


def test_outputs_written(tmp_path):
    cfg = SimConfig(duration_s=3.0, agents=12, dim=3, model=ModelParams(model="posvel"))
    res = run(cfg)
    summary = write_outputs(res, tmp_path, plots=True)
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    for col in ("t", "gamma", "min_separation", "neighbors_mean", "neighbors_min", "neighbors_max",
                "velocity_dispersion"):
        assert col in header
    rows = (tmp_path / "metrics.csv").read_text().splitlines()[1:]
    assert len(rows) == 31  # 0.0 .. 3.0 s every 0.1 s
    npz = np.load(tmp_path / "trajectory.npz")
    assert npz["t"].shape == (31,) and npz["pos"].shape == (31, 12, 3) and npz["vel"].shape == (31, 12, 3)
    np.testing.assert_allclose(np.diff(npz["t"]), 0.1, atol=1e-9)
    js = json.loads((tmp_path / "summary.json").read_text())
    assert js["seed"] == 0 and js["config"]["model"]["model"] == "posvel"
    assert js["results"]["gamma_final"] == pytest.approx(summary["results"]["gamma_final"])
    for png in ("snapshots.png", "gamma.png", "separation.png"):
        assert (tmp_path / png).stat().st_size > 10_000


def test_velocity_bound_in_long_run():
    res = run(SimConfig(duration_s=10.0))
    assert np.linalg.norm(res.vel, axis=-1).max() < 5.0
    assert np.isfinite(res.pos).all()
