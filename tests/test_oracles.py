"""Oracle libraries of the test extra: a missing one skips outside CI and fails in CI (``CI=true``), so a broken
install cannot turn the checks against libigl, pyFM, gpytoolbox, ... into skips while CI stays green."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_missing_oracle_skips_outside_ci_and_fails_in_ci(oracle, monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="not importable"):
        oracle("jaxspectral_no_such_oracle")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="in CI its checks must run"):
        oracle("jaxspectral_no_such_oracle")
    assert oracle("scipy").__name__ == "scipy"


def test_broken_libigl_fails_a_ci_run(tmp_path):
    """A CI-like run (``CI=true``) of a libigl oracle test with ``import igl`` broken fails; without CI it skips."""
    (tmp_path / "igl").mkdir()
    (tmp_path / "igl" / "__init__.py").write_text("raise ImportError('igl deliberately broken for this test')\n")
    test = "tests/test_operators.py::test_voronoi_obtuse_and_right_triangles"
    base = {k: v for k, v in os.environ.items() if k != "CI"}
    base["PYTHONPATH"] = os.pathsep.join([str(tmp_path), base.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist", test]
    ci = subprocess.run(cmd, cwd=ROOT, env={**base, "CI": "true"}, capture_output=True, text=True, timeout=300)
    assert ci.returncode == 1 and "1 failed" in ci.stdout, ci.stdout[-2000:]
    assert "deliberately broken" in ci.stdout
    local = subprocess.run(cmd, cwd=ROOT, env=base, capture_output=True, text=True, timeout=300)
    assert local.returncode == 0 and "1 skipped" in local.stdout, local.stdout[-2000:]
