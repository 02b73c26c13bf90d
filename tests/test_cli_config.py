"""CLI and configuration: runs end to end, and bad input gets errors naming key and file."""

import json
from pathlib import Path

import pytest

from flockctl.cli import main
from flockctl.config import load_sim_config
from flockctl.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_paper_config_equals_defaults():
    from flockctl.sim import SimConfig

    cfg = load_sim_config(ROOT / "configs" / "paper.toml")
    assert cfg == SimConfig()


def test_sim_cli_writes_outputs(tmp_path, capsys):
    rc = main(["sim", "--agents", "10", "--duration", "2", "--seed", "3", "--out", str(tmp_path),
               "--no-plots", "--model", "nothreshold"])
    assert rc == 0
    js = json.loads((tmp_path / "summary.json").read_text())
    assert js["seed"] == 3 and js["config"]["agents"] == 10
    assert js["config"]["model"]["model"] == "nothreshold"
    assert "alignment gamma" in capsys.readouterr().out


def test_compare_cli(tmp_path, capsys):
    rc = main(["compare", "--seeds", "2", "--agents", "10", "--duration", "3", "--out", str(tmp_path),
               "--no-progress"])
    assert rc == 0
    md = (tmp_path / "table.md").read_text()
    for label in ("position", "posvel", "nothreshold", "position-pair", "field"):
        assert label in md
    assert "Alignment" in capsys.readouterr().out
    for png in ("gamma.png", "min_separation.png", "velocity_dispersion.png"):
        assert (tmp_path / png).exists()


@pytest.mark.parametrize(
    "text,key",
    [
        ("[sim]\nagentz = 3\n", "sim.agentz"),
        ("[sim]\nagents = 'many'\n", "sim.agents"),
        ("[sim]\nagents = 1\n", "sim.agents"),
        ("[model]\nradius_m = -1\n", "model.radius_m"),
        ("[model]\nmodel = 'boids'\n", "model.model"),
        ("[sim]\nduration_s = true\n", "sim.duration_s"),
        ("[bogus]\n", "bogus"),
    ],
)
def test_bad_config_names_key_and_file(tmp_path, text, key):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_sim_config(f)
    assert exc.value.key == key
    assert str(f) in str(exc.value)


def test_syntax_error_and_missing_file(tmp_path, capsys):
    f = tmp_path / "broken.toml"
    f.write_text("[sim\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_sim_config(f)
    assert main(["sim", "--config", str(tmp_path / "nope.toml")]) == 2
    assert "file not found" in capsys.readouterr().err
