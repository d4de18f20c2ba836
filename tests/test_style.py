"""The code base stays ruff clean (lint and format) and mypy clean (pyproject's [tool.mypy])."""

import shutil
import subprocess
import sys

import pytest

from conftest import ROOT


def _ruff():
    exe = shutil.which("ruff", path=str(ROOT / ".venv" / "bin")) or shutil.which("ruff")
    if exe is None:
        try:
            import ruff  # noqa: F401
        except ImportError:
            pytest.skip("ruff is not installed (pip install '.[test]')")
        return [sys.executable, "-m", "ruff"]
    return [exe]


def test_ruff_check():
    p = subprocess.run([*_ruff(), "check", "."], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr


def test_ruff_format():
    p = subprocess.run([*_ruff(), "format", "--check", "."], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr


def test_mypy():
    # mypy is a test dependency ('.[test]'): run it from this interpreter, so a missing install fails loudly.
    p = subprocess.run([sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
