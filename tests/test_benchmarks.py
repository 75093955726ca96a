"""The benchmarks keep running: ``bench_operators.py --quick`` completes and writes its JSON (speed not checked)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bench_operators_quick(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    script = ROOT / "benchmarks" / "bench_operators.py"
    proc = subprocess.run(
        [sys.executable, str(script), "--quick", "--results-dir", str(tmp_path)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    doc = json.loads((tmp_path / "operators_quick.json").read_text())
    assert doc["quick"] and doc["machine"]["jax_enable_x64"]
    (res,) = doc["results"]
    assert res["check"]["stiffness_rel_err"] <= 1e-10
    for key in ("ours_voronoi", "ours_grad", "ours_vjp_backward", "igl_cot_mass", "robust_laplacian", "build_mesh"):
        t = res["timings"][key]
        assert t["median_s"] > 0 and t["first_s"] > 0
    expected = {"ours_over_igl", "ours_over_robust_laplacian", "grad_over_forward", "vjp_over_forward"}
    assert set(res["ratios"]) >= expected
