"""The repository names no path of a development machine (the CI guard, run as a test too)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(
    shutil.which("git") is None or not (ROOT / ".git").exists(), reason="not a git checkout"
)
def test_no_machine_specific_paths_in_tracked_files():
    out = subprocess.run(
        ["bash", str(ROOT / ".ci" / "check-paths")], cwd=ROOT, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
