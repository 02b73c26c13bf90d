"""The companion-computer kit: configs/field.toml (loads, every key documented), the systemd
unit (valid, its restart rules are the exit-code table), the install command."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from flockctl.agent import load_agent_config
from flockctl.exitcodes import EXIT, NO_RESTART

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "deploy" / "systemd" / "flockctl-agent.service"


def test_field_config_loads_conservative_and_every_key_is_documented():
    cfg = load_agent_config(ROOT / "configs" / "field.toml")
    assert cfg.preflight.require_rtk and not cfg.agent.set_px4_params
    assert cfg.safety.max_speed_m_s <= 2.0 and cfg.safety.geofence_radius_m <= 100.0
    assert cfg.zenoh.mode == "client" and not cfg.zenoh.multicast_scouting
    for n, line in enumerate((ROOT / "configs" / "field.toml").read_text().splitlines(), 1):
        if re.match(r"^\s*[a-z_]+\s*=", line):
            assert "#" in line, f"configs/field.toml:{n}: key without a comment: {line}"


def test_unit_restart_rules_are_the_exit_code_table():
    text = UNIT.read_text()
    prevent = re.search(r"^RestartPreventExitStatus=(.*)$", text, re.M).group(1).split()
    assert sorted(map(int, prevent)) == sorted(int(c) for c in NO_RESTART if c != EXIT.LANDED)
    assert "Restart=on-failure" in text  # 0 (landed) is never restarted
    assert "--log-format json agent" in text and "EnvironmentFile=/etc/flockctl/agent.env" in text
    env = (ROOT / "deploy" / "systemd" / "agent.env.example").read_text()
    for var in re.findall(r"\$\{?(FLOCKCTL_[A-Z]+)", text):
        assert re.search(rf"^{var}=", env, re.M), var


def test_install_command_puts_the_files_in_place(tmp_path):
    env = {**os.environ, "ROOT": str(tmp_path)}
    subprocess.run(["sh", str(ROOT / "deploy" / "systemd" / "install.sh")], env=env, check=True, timeout=30)
    unit = tmp_path / "etc" / "systemd" / "system" / "flockctl-agent.service"
    assert unit.read_text() == UNIT.read_text()
    assert (tmp_path / "etc" / "flockctl" / "agent.env").is_file()
    field = tmp_path / "etc" / "flockctl" / "field.toml"
    field.write_text(field.read_text() + "# edited\n")
    subprocess.run(["sh", str(ROOT / "deploy" / "systemd" / "install.sh")], env=env, check=True, timeout=30)
    assert field.read_text().endswith("# edited\n")  # an operator's edits are kept
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed")
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    problems = [ln for ln in (r.stdout + r.stderr).splitlines()
                if ln.strip() and "/usr/local/bin/flockctl is not executable" not in ln]
    assert not problems, problems


def test_field_profile_has_security_on_and_refuses_to_fly_without_keys(tmp_path):
    """configs/field.toml turns security on; an agent without the swarm's keys exits 2 (a bad
    config: systemd does not retry it) with a line naming the missing key file."""
    import shutil
    import subprocess
    import sys

    cfg = load_agent_config(ROOT / "configs" / "field.toml")
    assert cfg.security.enabled
    field = tmp_path / "field.toml"
    shutil.copy(ROOT / "configs" / "field.toml", field)
    out = subprocess.run(
        [sys.executable, "-m", "flockctl", "agent", "--id", "0", "--config", str(field),
         "--mavlink", "udpin:127.0.0.1:9"],
        capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert "swarm.key" in out.stderr
