"""The batch simulator: the paper's claims (medians over fixed seeds), outputs, determinism."""

import json

import numpy as np
import pytest

from flockctl.errors import ParameterError
from flockctl.model import ModelParams
from flockctl.sim import (
    SimConfig,
    initial_conditions,
    merge_halves,
    merge_report,
    merge_transit,
    run,
    run_many,
    write_outputs,
)
from flockctl.sim.compare import all_variants, format_markdown, run_comparison, table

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


# ---------------------------------------------------------------------------------------------
# The late-join (merge) scenario and the pair reference (issue 4)

def test_merge_transit_moves_each_half_as_a_whole_towards_the_other():
    rng = np.random.default_rng(3)
    pos = np.concatenate([rng.uniform(0, 10, (5, 2)), rng.uniform(0, 10, (5, 2)) + [30.0, 8.0]])
    law_vel = rng.normal(0.0, 0.5, (10, 2))
    tr = merge_transit(pos, law_vel, 1.5)
    b = merge_halves(10)
    assert b.tolist() == [False] * 5 + [True] * 5
    # one offset per half (the law's relative motion untouched) ...
    np.testing.assert_allclose(tr[~b], np.broadcast_to(tr[0], (5, 2)))
    np.testing.assert_allclose(tr[b], np.broadcast_to(tr[-1], (5, 2)))
    # ... that makes each half's mean velocity 1.5 m/s straight at the other half's centroid
    u = pos[b].mean(0) - pos[~b].mean(0)
    u /= np.linalg.norm(u)
    np.testing.assert_allclose((law_vel + tr)[~b].mean(0), 1.5 * u, atol=1e-12)
    np.testing.assert_allclose((law_vel + tr)[b].mean(0), -1.5 * u, atol=1e-12)
    # batched over an ensemble axis
    both = merge_transit(np.stack([pos, pos + 1.0]), np.stack([law_vel, law_vel]), 1.5)
    np.testing.assert_allclose(both[0], tr)
    np.testing.assert_allclose(both[1], tr)


def test_merge_halves_meet_in_every_seed_and_the_transit_stops():
    cfg = SimConfig(scenario="merge", duration_s=22.0, min_spacing_m=1.0)
    runs = run_many([cfg.with_(seed=s) for s in (0, 1, 2)])
    half = merge_halves(cfg.agents)
    for r in runs:
        tc = r.extra["merge_contact_s"]
        # geometry: 40 m gap, closing at 2 x 1 m/s, contact within r = 7.5 m: ~16 s
        assert 14.0 <= tc <= 18.5, tc
        # before contact each half flies at 1 m/s towards the other (ideal plant: vel = command)
        k = int(np.searchsorted(r.t, 8.0))
        u = r.pos[k, half].mean(0) - r.pos[k, ~half].mean(0)
        u /= np.linalg.norm(u)
        np.testing.assert_allclose(r.vel[k, ~half].mean(0), u, atol=0.01)
        np.testing.assert_allclose(r.vel[k, half].mean(0), -u, atol=0.01)
        # and nothing was in range across the halves until the contact
        pre = r.t < tc - 0.05
        d = np.linalg.norm(r.pos[pre][:, half][:, :, None] - r.pos[pre][:, ~half][:, None], axis=-1)
        assert d.min() > cfg.model.radius_m
        # the transit is switched off merge_engage_s after contact: the halves stop closing at 2 m/s
        k2 = int(np.searchsorted(r.t, tc + cfg.merge_engage_s + 0.5))
        gap_v = r.vel[k2, half].mean(0) - r.vel[k2, ~half].mean(0)
        assert np.linalg.norm(gap_v + 2 * u) > 0.3
        rep = merge_report(r, settle_s=2.0, tail_s=1.0)
        assert rep["contact_s"] == tc and np.isfinite(rep["gamma_after"])


def test_merge_config_checked_and_ensembles_not_mixed():
    with pytest.raises(ParameterError) as exc:
        SimConfig(scenario="merge", merge_engage_s=-1.0)
    assert exc.value.name == "merge_engage_s"
    with pytest.raises(ParameterError):
        SimConfig(scenario="late")
    with pytest.raises(ValueError):
        run_many([SimConfig(duration_s=1.0), SimConfig(duration_s=1.0, scenario="merge")])
    with pytest.raises(ValueError):
        run_many([SimConfig(duration_s=1.0, scenario="merge"),
                  SimConfig(duration_s=1.0, scenario="merge", merge_gap_m=20.0)])


def test_merge_report_when_the_halves_never_meet():
    cfg = SimConfig(scenario="merge", agents=10, duration_s=3.0, merge_speed_m_s=0.0)
    r = run(cfg)
    assert np.isnan(r.extra["merge_contact_s"])
    rep = merge_report(r)
    assert all(np.isnan(v) for v in rep.values())
    assert np.isnan(r.summary()["merge_joined"])


def test_compare_on_merge_leaves_out_the_field_law_and_reports_the_join():
    base = SimConfig(scenario="merge", agents=10, duration_s=6.0, merge_gap_m=8.0)
    results = run_comparison(base, [0], all_variants())
    assert "field" not in results and "position-pair" in results and "position" in results
    md = format_markdown(table(results), [0])
    assert "Late join: first contact of the halves (s)" in md
    assert "Late join: joined" in md


def test_pair_reference_is_the_global_one_while_no_pair_enters_or_leaves():
    # six agents in a 3 m square: every pair is in range from t = 0 to the end, so each pair's
    # reference is its initial offset and its time origin t = 0, exactly the paper's
    cfg = SimConfig(agents=6, square_side_m=3.0, duration_s=10.0)
    glob = run_many([cfg], plant_path=True)[0]
    pair = run(cfg.with_(model=ModelParams(reference="pair")))
    assert glob.metrics["neighbors_min"].min() == 5
    np.testing.assert_allclose(pair.pos, glob.pos, atol=1e-9)


def test_late_join_pair_reference_joins_where_the_global_one_repels():
    # measured on 20 seeds (benchmarks/study_pair.py, docs/model.md): pair joined 20/20, global
    # 0/20; the margins here are those of seeds 1-3 at 45 s
    cfg = SimConfig(scenario="merge", duration_s=45.0, min_spacing_m=1.0)
    reps = {}
    for ref in ("global", "pair"):
        runs = run_many([cfg.with_(seed=s, model=ModelParams(reference=ref)) for s in (1, 2, 3)])
        reps[ref] = [merge_report(r) for r in runs]
    for g, p in zip(reps["global"], reps["pair"]):
        assert np.isfinite(g["contact_s"]) and np.isfinite(p["contact_s"])
        assert p["joined"] == 1.0 and g["joined"] < 0.9, (g["joined"], p["joined"])
        assert p["cross_pairs"] >= 3 and g["cross_pairs"] <= 2
        # the pairs that met: pulled together (pair), pushed towards their stale offsets (global)
        assert p["cross_drift_m"] < 0.0
        assert g["cross_drift_m"] > 0.5
        assert p["half_velocity_gap_m_s"] < 0.05
        assert p["collisions_after"] == 0
    assert np.median([g["half_velocity_gap_m_s"] for g in reps["global"]]) > 0.1


def test_field_law_late_join_with_the_pair_reference():
    """Issue 10: the field law's batch late join (two half-flocks, transit in the reference) -
    the pair reference makes them one flock, the global one does not (n = 20, lagging plant)."""
    from flockctl.model.plant import PlantParams

    from flockctl.model.field import FieldParams

    # Without the navigation term (issue 12 pins each half to its own p(0) anchor; the study of
    # docs/model.md section 4 was measured without it).
    base = SimConfig(law="field", scenario="merge", agents=20, duration_s=45.0, seed=0,
                     plant=PlantParams(lag_s=1.0), min_spacing_m=1.0, merge_gap_m=30.0,
                     field=FieldParams(nav_kx_s2=0.0, nav_kv_s=0.0))
    out = {}
    for ref in ("global", "pair"):
        r = run(base.with_(model=base.model.with_(reference=ref)))
        out[ref] = merge_report(r, settle_s=10.0, tail_s=5.0)
    assert np.isfinite(out["pair"]["contact_s"])
    assert out["pair"]["joined"] == 1.0 and out["global"]["joined"] < 1.0, out
    assert out["pair"]["cross_pairs"] > out["global"]["cross_pairs"]


def test_public_names_of_the_package():
    """``flockctl.sim`` is a package (config, scenario, runner, ideal, plant, result, summary,
    latejoin, outputs, compare, plots); its public names stay importable from the package, and
    importing it does not import matplotlib (only figures need it)."""
    import subprocess
    import sys

    import flockctl.sim as sim

    assert sorted(sim.__all__) == sorted([
        "CSV_COLUMNS", "KERNELS", "LAWS", "PAPER_N", "PAPER_SQUARE_M", "PLANT_COLUMNS", "SCENARIOS",
        "ProgressFn", "SimConfig", "SimResult", "config_dict", "formation_rigidity",
        "initial_conditions", "kernel_error", "kernel_for", "merge_halves", "merge_report", "merge_transit",
        "run", "run_many",
        "steering_report", "summarize", "write_metrics_csv", "write_outputs",
    ])
    assert all(hasattr(sim, name) for name in sim.__all__)
    assert callable(sim.run) and sim.run.__module__ == "flockctl.sim.runner"
    code = "import sys, flockctl.sim, flockctl.sim.compare; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
