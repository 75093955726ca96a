"""The eigensolver benchmarks keep running: ``bench_eigsh.py --quick`` and ``bench_isospectral.py --quick`` complete
and write their JSON (speed not checked; accuracy loosely)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, tmp_path: Path, *extra: str) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), "--quick", "--results-dir", str(tmp_path), *extra],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=180,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]


@pytest.mark.slow  # ~90 s on 2 busy cores: kept out of CI, run with -m slow
def test_bench_eigsh_quick(tmp_path):
    _run("bench_eigsh.py", tmp_path)
    doc = json.loads((tmp_path / "eigsh_quick.json").read_text())
    assert doc["quick"] and doc["machine"]["jax_enable_x64"]
    (cell,) = doc["cells"]
    assert not cell["failures"], cell["failures"]
    for key in ("scipy_si", "scipy_lobpcg", "ours_si", "ours_lobpcg", "ours_lobpcg_warm"):
        t = cell["timings"][key]
        assert t["median_s"] > 0 and t["first_s"] > 0
        assert cell["accuracy"][key]["max_rel_eval_err"] < 1e-6
    assert set(cell["ratios_vs_scipy_si"]) >= {"ours_si", "ours_lobpcg", "ours_lobpcg_warm"}
    (mem,) = doc["memory"]
    assert mem["error"] is None and mem["ru_maxrss_mib"] > 0


@pytest.mark.slow  # ~150 s on 2 busy cores: kept out of CI, run with -m slow
def test_bench_isospectral_quick(tmp_path):
    _run("bench_isospectral.py", tmp_path)
    doc = json.loads((tmp_path / "isospectral_quick.json").read_text())
    (res,) = doc["results"]
    assert not res["failures"], res["failures"]
    for key in ("reference", "ours_si", "ours_lobpcg_warm", "dense_autodiff"):
        assert res["timings"][key]["median_s"] > 0
    for key in ("ours_si", "ours_lobpcg_warm", "dense_autodiff"):
        assert res["grad_rel_diff_vs_reference"][key] < 1e-6
