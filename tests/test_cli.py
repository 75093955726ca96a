"""The jaxspectral console script."""

from __future__ import annotations

import numpy as np

from jaxspectral._cli import main


def test_spectrum_builtin_shape(capsys, tmp_path):
    out = tmp_path / "evals.txt"
    assert main(["spectrum", "--shape", "icosphere", "--resolution", "2", "-k", "4", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "162 vertices" in text
    evals = np.loadtxt(out)
    assert evals.shape == (4,) and abs(evals[0]) < 1e-8
    np.testing.assert_allclose(evals[1:], 2.0, rtol=0.05)


def test_spectrum_file_npz(tmp_path, capsys):
    import jaxspectral as js

    path = tmp_path / "t.off"
    js.save_mesh(js.shapes.torus(12, 6), path)
    out = tmp_path / "s.npz"
    assert main(["spectrum", str(path), "-k", "3", "--mass", "fem", "--out", str(out)]) == 0
    data = np.load(out)
    assert data["evecs"].shape == (72, 3)


def test_spectrum_errors(capsys, tmp_path):
    assert main(["spectrum", str(tmp_path / "missing.off")]) == 2
    assert "no mesh file" in capsys.readouterr().err
    assert main(["spectrum", "--shape", "icosphere", "--resolution", "0", "-k", "12"]) == 2
    assert "1 <= k < n = 12" in capsys.readouterr().err


def test_demo_quick(capsys):
    assert main(["demo", "--quick"]) == 0
    out = capsys.readouterr().out
    assert "exact" in out and "central difference" in out
