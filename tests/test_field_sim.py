"""The field law and the plant in the batch simulator (a few seeds; the full sweep is
benchmarks/study_field.py): the issue's acceptance case, the paper's law's instability under the
same plant, the ideal plant, heavy noise, outputs holding the vehicles' actual state, CLI/config."""

import json
from pathlib import Path

import numpy as np
import pytest

from flockctl.cli import main
from flockctl.config import load_sim_config
from flockctl.errors import ConfigError, ParameterError
from flockctl.model.field import FieldParams
from flockctl.model.plant import NoiseParams, PlantParams
from flockctl.model import ModelParams
from flockctl.sim import SimConfig, run, run_many

ROOT = Path(__file__).resolve().parents[1]
SEEDS = [0, 1, 2]


def lagged(law, **kw):
    base = dict(agents=50, duration_s=40.0, law=law, plant=PlantParams(lag_s=1.0),
                noise=NoiseParams(white_m=0.02), min_spacing_m=1.0)
    base.update(kw)
    return SimConfig(**base)


def summaries(cfg, seeds=SEEDS):
    return [r.summary() for r in run_many([cfg.with_(seed=s) for s in seeds])]


@pytest.fixture(scope="module")
def lag_runs():
    return {law: summaries(lagged(law)) for law in ("paper", "field")}


def test_field_law_stable_on_lagged_noisy_vehicles(lag_runs):
    field = lag_runs["field"]
    assert np.median([s["velocity_dispersion_after_30s_m_s"] for s in field]) <= 0.1
    assert min(s["min_separation_all_steps_m"] for s in field) >= 0.5
    # station keeping by default (no command): the flock does not drift (gamma of a flock at
    # rest says nothing: DESIGN.md); the paper's law drifts at 0.4-0.7 m/s
    assert max(s["centroid_vel_error_max_after_30s_m_s"] for s in field) <= 0.05


def test_paper_law_shows_its_instability_under_the_same_plant(lag_runs):
    paper = lag_runs["paper"]
    assert min(s["velocity_dispersion_after_30s_m_s"] for s in paper) > 0.4
    field_disp = max(s["velocity_dispersion_after_30s_m_s"] for s in lag_runs["field"])
    assert min(s["velocity_dispersion_after_30s_m_s"] for s in paper) > 3 * field_disp


def test_field_law_migrates():
    runs = summaries(lagged("field", migrate_m_s=(1.0, 0.0)))
    assert np.median([s["gamma_mean_after_30s"] for s in runs]) >= 0.95
    assert min(s["min_separation_all_steps_m"] for s in runs) >= 0.5
    # exactly the commanded group velocity (the flock's own drift is gone: it used to add
    # 0.24-0.43 m/s to the command)
    assert max(s["centroid_vel_error_max_after_30s_m_s"] for s in runs) <= 0.05


def test_field_law_goto_arrives_and_stops():
    """The issue's goto 60,0 (n = 50, lag 1 s, 2 cm noise): the centroid ends within 2 m of the
    goal and below 0.1 m/s; aligned and separated on the way (benchmarks/study_steer.py: 20 seeds)."""
    runs = summaries(lagged("field", goto_m=(60.0, 0.0), duration_s=100.0))
    assert max(s["goto_error_final_m"] for s in runs) <= 2.0
    assert max(s["centroid_speed_final_m_s"] for s in runs) < 0.1
    assert max(s["velocity_dispersion_max_after_30s_m_s"] for s in runs) <= 0.1
    assert min(s["min_separation_after_5s_m"] for s in runs) >= 0.5
    assert min(s["min_separation_all_steps_m"] for s in runs) >= 0.5


def test_heavy_noise_keeps_separation():
    runs = summaries(lagged("field", noise=NoiseParams(white_m=0.5), duration_s=25.0), seeds=[0, 1])
    assert min(s["min_separation_all_steps_m"] for s in runs) >= 0.5


def test_ideal_plant_field_law_keeps_the_papers_claims():
    """Ideal agents, n = 50: alignment >= 0.95 after 20 s, min separation about 1.2-2 m."""
    # the navigation term off: the reference world is the paper's model exactly
    cfg = SimConfig(law="field", duration_s=50.0, field=FieldParams(nav_kx_s2=0.0, nav_kv_s=0.0))
    runs = summaries(cfg, seeds=[0, 1, 2, 3, 4])
    assert np.median([s["gamma_mean_after_20s"] for s in runs]) >= 0.95
    sep = np.median([s["min_separation_median_after_20s_m"] for s in runs])
    assert 1.2 <= sep <= 2.0, sep


def test_ideal_plant_path_reproduces_the_flock_path():
    cfg = SimConfig(agents=30, duration_s=3.0)
    a = run_many([cfg.with_(seed=s) for s in (0, 1)])
    b = run_many([cfg.with_(seed=s) for s in (0, 1)], plant_path=True)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.pos, y.pos)
        np.testing.assert_array_equal(x.vel, y.vel)


def test_outputs_hold_the_vehicles_actual_state(tmp_path):
    """With a lagged plant and sampling at every model step, pos advances by vel * dt exactly
    (the vehicle's own state), and the reference is not the vehicle (tracking error > 0)."""
    cfg = lagged("field", agents=8, duration_s=1.0, sample_period_s=0.01, noise=NoiseParams())
    res = run(cfg)
    np.testing.assert_allclose(np.diff(res.pos, axis=0), res.vel[1:] * 0.01, atol=1e-12)
    assert res.metrics["tracking_error_max"][1:].max() > 0.0
    # the lag is visible: the vehicle's speed starts where it was, not at the command
    first = np.linalg.norm(res.vel[1] - res.vel[0], axis=1).max()
    assert first < 0.1


def test_ensemble_with_noise_equals_single_runs():
    cfg = lagged("field", agents=10, duration_s=2.0, noise=NoiseParams(white_m=0.1, walk_m=0.2),
                 control_rate_hz=20.0)
    single = [run(cfg.with_(seed=s)) for s in (3, 4)]
    both = run_many([cfg.with_(seed=s) for s in (3, 4)])
    for a, b in zip(single, both):
        np.testing.assert_allclose(a.pos, b.pos, atol=1e-9)


def test_min_spacing_placement():
    from flockctl.sim import initial_conditions

    cfg = SimConfig(min_spacing_m=1.0)
    pos, vel = initial_conditions(cfg, np.random.default_rng(0))
    pos_paper, vel_paper = initial_conditions(SimConfig(), np.random.default_rng(0))
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos)) * 99
    assert d.min() >= 1.0
    np.testing.assert_array_equal(vel, vel_paper)  # same velocities, only close spawns redrawn
    assert np.mean(np.all(pos == pos_paper, axis=1)) > 0.8


def test_sim_cli_field_law_on_a_plant(tmp_path, capsys):
    rc = main(["sim", "--model", "field", "--plant-lag", "1", "--position-noise", "0.02",
               "--migrate", "1,0", "--control-rate", "20", "--agents", "10", "--duration", "3",
               "--min-spacing", "1", "--out", str(tmp_path), "--no-plots"])
    assert rc == 0
    js = json.loads((tmp_path / "summary.json").read_text())
    assert js["config"]["law"] == "field" and js["config"]["plant"]["lag_s"] == 1.0
    assert js["config"]["migrate_m_s"] == [1.0, 0.0] and js["config"]["control_rate_hz"] == 20.0
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0]
    assert "tracking_error_max" in header
    assert "plant: lag 1 s" in capsys.readouterr().out


def test_field_config_files_load():
    cfg = load_sim_config(ROOT / "configs" / "lag_field.toml")
    assert cfg.law == "field" and cfg.model.model == "position" and cfg.plant.lag_s == 1.0
    assert cfg.noise.white_m == 0.02 and cfg.field == FieldParams()
    lag = load_sim_config(ROOT / "configs" / "lag.toml")
    assert lag.law == "paper" and lag.plant.lag_s == 1.0
    # the command line overrides the file
    assert load_sim_config(ROOT / "configs" / "lag_field.toml", model_name="position").law == "paper"
    assert load_sim_config(ROOT / "configs" / "lag.toml", model_name="field").law == "field"
    assert load_sim_config(None, plant_lag_s=0.5).plant.lag_s == 0.5


@pytest.mark.parametrize("text,key", [
    ("[plant]\nlag = 1.0\n", "plant.lag"),
    ("[plant]\nlag_s = -1.0\n", "plant.lag_s"),
    ("[noise]\nwhite_m = 'big'\n", "noise.white_m"),
    ("[field]\nkp_s = 0\n", "field.kp_s"),
    ("[sim]\nmigrate_m_s = [1.0]\n", "sim.migrate_m_s"),
    ("[sim]\ncontrol_rate_hz = 1000.0\n", "sim.control_rate_hz"),
    ("[sim]\nlaw = 'boids'\n", "sim.law"),
    ("[model]\nmodel = 'posvel'\n[sim]\nlaw = 'field'\n", "sim.model"),
])
def test_bad_plant_config_names_key_and_file(tmp_path, text, key):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_sim_config(f)
    assert exc.value.key == key and str(f) in str(exc.value)


def test_compare_cli_has_field_law_on_both_plants(tmp_path, capsys):
    rc = main(["compare", "--seeds", "1", "--agents", "8", "--duration", "2", "--out", str(tmp_path),
               "--no-progress"])
    assert rc == 0
    md = (tmp_path / "table.md").read_text()
    assert "plant: ideal" in md and "plant: lag 1 s" in md
    for label in ("position", "posvel", "nothreshold", "field"):
        assert md.count(f" {label} |") == 2, label
    assert (tmp_path / "velocity_dispersion.png").exists()


def test_pair_reference_taken_on_entry_and_retaken_after_a_gap():
    from flockctl.model import PairSet
    from flockctl.sim.plant import _PairReference

    pr = _PairReference(7.5, 1.0, 3)
    ps = PairSet(np.array([0, 0, 1]), np.array([1, 2, 2]), 3)
    pos = np.array([[0.0, 0.0], [2.0, 0.0], [20.0, 0.0]])
    d0, tp = pr.update(ps, pos, 0.0)
    np.testing.assert_array_equal(d0[0], [2.0, 0.0])  # in range at t = 0: the initial offset
    assert np.isnan(d0[1]).all() and np.isnan(d0[2]).all()  # out of range: no reference yet
    for t in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5):  # ticks: the pair (0, 1) stays in range
        pr.update(ps, pos, t)
    pos2 = np.array([[0.0, 0.0], [3.0, 0.0], [5.0, 1.0]])  # agent 2 joins at t = 4 s
    d0, tp = pr.update(ps, pos2, 4.0)
    np.testing.assert_array_equal(d0[0], [2.0, 0.0])  # kept
    np.testing.assert_array_equal(d0[1], [5.0, 1.0])  # taken on entry
    assert tp[0] == 4.0 and tp[1] == 0.0
    far = np.array([[0.0, 0.0], [30.0, 0.0], [5.0, 1.0]])
    pr.update(ps, far, 4.5)
    d0, tp = pr.update(ps, pos2, 6.0)  # back after 2 s > gap: re-taken
    np.testing.assert_array_equal(d0[0], [3.0, 0.0])
    assert tp[0] == 0.0


def test_pair_reference_on_the_paper_scenario_aligns():
    cfg = SimConfig(duration_s=30.0, model=ModelParams(reference="pair"))
    runs = summaries(cfg, seeds=[0, 1])
    assert np.median([s["gamma_mean_after_20s"] for s in runs]) >= 0.95


def test_sim_cli_goto_and_nav_config(tmp_path, capsys):
    """`flockctl sim --goto E,N --cruise-speed S` and the [nav] section: the flock arrives."""
    f = tmp_path / "nav.toml"
    f.write_text("[nav]\naccel_m_s2 = 0.4\n")
    rc = main(["sim", "--config", str(f), "--model", "field", "--goto", "10,20", "--cruise-speed", "1.5",
               "--agents", "10", "--duration", "40", "--min-spacing", "1", "--out", str(tmp_path / "o"),
               "--no-plots"])
    assert rc == 0
    js = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert js["config"]["goto_m"] == [10.0, 20.0]
    assert js["config"]["nav"] == {"cruise_speed_m_s": 1.5, "accel_m_s2": 0.4}
    assert js["results"]["goto_error_final_m"] <= 2.0
    assert "goto: centroid" in capsys.readouterr().out
    with pytest.raises(ParameterError):
        SimConfig(goto_m=(1.0, 0.0))  # the paper's law has no goto
    with pytest.raises(ParameterError):
        SimConfig(law="field", goto_m=(1.0, 0.0), migrate_m_s=(1.0, 0.0))
    bad = tmp_path / "bad.toml"
    bad.write_text("[nav]\ncruise_speed_m_s = -1\n")
    with pytest.raises(ConfigError) as exc:
        load_sim_config(bad)
    assert exc.value.key == "nav.cruise_speed_m_s"
