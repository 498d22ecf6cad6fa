"""The linter over the whole tree and the type checker over the pure core, the wire and the
errors, each with the project's own configuration (pyproject.toml ``[tool.ruff]``,
``[tool.mypy]``): a finding fails the suite, so CI (which runs the suite) fails on it."""
import importlib.util
import shutil
import subprocess
import sys

import pytest
from conftest import ROOT


@pytest.mark.skipif(importlib.util.find_spec("mypy") is None, reason="mypy is not installed (pip install -e '.[test]')")
def test_mypy_passes_on_the_core_and_the_wire():
    out = subprocess.run([sys.executable, "-m", "mypy", "--no-incremental"], capture_output=True, text=True,
                         cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr


def _ruff() -> list[str] | None:
    if importlib.util.find_spec("ruff") is not None:
        return [sys.executable, "-m", "ruff"]
    exe = shutil.which("ruff")
    return [exe] if exe else None


@pytest.mark.skipif(_ruff() is None, reason="ruff is not installed (pip install -e '.[test]')")
def test_ruff_finds_nothing_in_the_tree():
    out = subprocess.run([*_ruff(), "check", "--no-cache", "."], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
