"""Agent config errors are one clear line naming the key and the file (issue 11's findings)."""

from __future__ import annotations

import pytest

from flockctl.agent.config import load_agent_config
from flockctl.cli import main
from flockctl.errors import ConfigError


@pytest.mark.parametrize("text, key, words", [
    (b'[swarm]\nname = "\xff\xfe"\n', None, "not UTF-8"),
    (b"agent = 5\n", "agent", "expected a table"),
    (b"security = [1, 2]\n", "security", "expected a table"),
    (b"[swarm]\ndatum_lon_deg = 500.0\n", "swarm.datum_lon_deg", "lon"),
    (b"[swarm]\ndatum_alt_m = 1e9\n", "swarm.datum_alt_m", "alt"),
    (b"[swarm]\ndatum_lat_deg = 91.0\n", "swarm.datum_lat_deg", "lat"),
    (b"[model]\nradius_m = 1e300\n", "model.radius_m", "flyable range"),
    (b"[safety]\nmax_speed_m_s = 1e300\n", "safety.max_speed_m_s", "flyable range"),
    (b"[model]\nmax_speed_m_s = 1e300\n", "model.max_speed_m_s", "flyable range"),
    (b"[field]\nmax_cmd_speed_m_s = 1e300\n", "field.max_cmd_speed_m_s", "flyable range"),
    (b"[safety]\ngeofence_radius_m = 1e300\n", "safety.geofence_radius_m", "flyable range"),
    (b"[security]\nmax_neighbors = 1000000\n", "security.max_neighbors", "integer"),
    (b"[security]\nenabled = 1\n", "security.enabled", "true or false"),
    (b"[security]\nbase_dir = '/'\n", "security.base_dir", "unknown"),
    (b"[agent]\noffboard_retries = 50\n", "agent.offboard_retries", "integer 0..10"),
])
def test_config_error_names_key_and_file(tmp_path, text, key, words):
    f = tmp_path / "swarm.toml"
    f.write_bytes(text)
    with pytest.raises(ConfigError) as ei:
        load_agent_config(f)
    msg = str(ei.value)
    assert str(f) in msg and words in msg and "\n" not in msg
    if key is not None:
        assert f"key '{key}'" in msg


def test_cli_prints_one_line_and_exits_2(tmp_path, capsys):
    f = tmp_path / "swarm.toml"
    f.write_bytes(b"[safety]\nmax_speed_m_s = 1e300\n")
    assert main(["gcs", "status", "--config", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "safety.max_speed_m_s" in err and str(f) in err


def test_security_on_without_keys_is_a_clear_error(tmp_path, capsys):
    f = tmp_path / "swarm.toml"
    f.write_text("[security]\nenabled = true\nkeys_dir = 'nokeys'\n")
    assert main(["gcs", "status", "--config", str(f)]) == 2
    err = capsys.readouterr().err
    assert "swarm.key" in err and "not found" in err and "flockctl keys init" in err


def test_keys_init_cli(tmp_path, capsys):
    assert main(["keys", "init", "--out", str(tmp_path / "k"), "--agents", "2", "--no-tls"]) == 0
    assert (tmp_path / "k" / "gcs.key").exists() and not (tmp_path / "k" / "tls").exists()
    assert main(["keys", "init", "--out", str(tmp_path / "k")]) == 2  # never overwrites silently
    assert "exist already" in capsys.readouterr().err


def test_shipped_swarm_config_loads():
    from pathlib import Path

    cfg = load_agent_config(Path(__file__).resolve().parents[2] / "configs" / "swarm.toml")
    assert not cfg.security.enabled and cfg.security.max_neighbors == 128
