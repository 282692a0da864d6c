"""The code passes the project's lint configuration (ruff.toml)."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _ruff() -> list[str]:
    exe = Path(sys.executable).with_name("ruff")
    if exe.is_file():
        return [str(exe)]
    found = shutil.which("ruff")
    if found is None:
        pytest.skip("ruff is not installed (it is in requirements-test.txt: ./run test installs it)")
    return [found]


def test_ruff_check_passes():
    paths = ["a2si_core", "a2si_ros", "bags", "benchmarks", "tests", "setup.py"]
    out = subprocess.run(_ruff() + ["check", "--output-format", "concise", *paths], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
