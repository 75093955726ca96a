"""The jaxspectral console script."""

from __future__ import annotations

import re

import numpy as np
import pytest

import jaxspectral as js
from jaxspectral._cli import _bumpy_pair, main


def test_spectrum_builtin_shape(capsys, tmp_path):
    out = tmp_path / "evals.txt"
    assert main(["spectrum", "--shape", "icosphere", "--resolution", "2", "-k", "4", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "162 vertices" in text
    evals = np.loadtxt(out)
    assert evals.shape == (4,) and abs(evals[0]) < 1e-8
    np.testing.assert_allclose(evals[1:], 2.0, rtol=0.05)


def test_spectrum_file_npz(tmp_path, capsys):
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


def _write_off(path, v, f):
    """An OFF file written as is (exporters may clean the faces)."""
    with open(path, "w") as fh:
        fh.write(f"OFF\n{len(v)} {len(f)} 0\n")
        np.savetxt(fh, v, fmt="%.17g")
        np.savetxt(fh, np.hstack([np.full((len(f), 1), 3), f]), fmt="%d")


def test_spectrum_of_a_dirty_mesh_file(tmp_path, capsys, oracle):
    """Duplicate face, non-manifold edge and an unreferenced vertex: warnings on stderr, the spectrum of the faces
    as given (libigl's), eigenvectors with one row per vertex of the file; --strict refuses."""
    igl = oracle("igl")
    import scipy.sparse.linalg

    s = js.shapes.icosphere(2)
    v = np.vstack([np.asarray(s.vertices), [[3.0, 3, 3]]])  # vertex 162 is unreferenced
    f = np.vstack([s.faces, s.faces[5]])  # face 320 duplicates face 5
    path = tmp_path / "dirty.off"
    _write_off(path, v, f)
    out = tmp_path / "s.npz"
    assert main(["spectrum", str(path), "-k", "6", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "jaxspectral: warning" in captured.err and "duplicate faces: faces [5, 320]" in captured.err
    assert "non-manifold edge" in captured.err and "unreferenced" in captured.err
    assert "1 unreferenced vertices left out" in captured.out
    data = np.load(out)
    assert data["evecs"].shape == (163, 6) and np.all(data["evecs"][162] == 0)
    used = np.arange(162)
    C = -igl.cotmatrix(v[used], f)
    M = igl.massmatrix(v[used], f, igl.MASSMATRIX_TYPE_BARYCENTRIC)
    ref = np.sort(scipy.sparse.linalg.eigsh(C.tocsc(), k=6, M=M.tocsc(), sigma=-0.01, return_eigenvectors=False))
    np.testing.assert_allclose(data["evals"], ref, rtol=1e-8, atol=1e-9)
    assert main(["spectrum", str(path), "-k", "6", "--strict"]) == 2
    assert "duplicate faces" in capsys.readouterr().err


def test_demo_quick(capsys):
    assert main(["demo", "--quick"]) == 0
    out = capsys.readouterr().out
    assert "exact" in out and "central difference" in out
    errs = [float(x) for x in re.findall(r"mean geodesic error x1000 = +([0-9.]+)", out)]
    assert len(errs) == 2 and errs[1] < errs[0] < 40  # ZoomOut improves the fitted map of the bumpy pair


# -- match -------------------------------------------------------------------------------------------------------------


def _errors(text: str) -> dict[str, float]:
    """The geodesic errors x1000 printed by ``match --gt``: {"fitted": ..., "refined (zoomout)": ...}."""
    block = text.split("# geodesic error x1000", 1)[1].splitlines()[1:]
    return {line.rsplit(None, 1)[0].strip(): float(line.rsplit(None, 1)[1]) for line in block if line.strip()}


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    """Two triangulations of one bumpy sphere as .off and .obj, the ground truth and 5 landmark pairs."""
    d = tmp_path_factory.mktemp("pair")
    m1, m2, gt = _bumpy_pair(2, 3)
    js.save_mesh(m1, d / "a.off")
    js.save_mesh(m2, d / "b.obj")
    np.savetxt(d / "gt.txt", gt, fmt="%d")
    lm = np.array([[gt[y], y] for y in (0, 160, 320, 480, 641)])
    np.savetxt(d / "lm.txt", lm, fmt="%d")
    return d, gt, lm


SMALL = ["-k", "15", "--k-final", "25", "--k-descr", "60", "--n-descr", "50"]


def test_match_files_writes_the_map_and_reports_errors(pair_files, capsys):
    d, gt, lm = pair_files
    out = d / "p2p.txt"
    argv = ["match", str(d / "a.off"), str(d / "b.obj"), "--landmarks", str(d / "lm.txt"), "--n-landmarks", "4",
            "--gt", str(d / "gt.txt"), "--out", str(out), "--oversample", "1.2", *SMALL]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "162 vertices" in text and "642 vertices" in text and "4 landmark pairs" in text
    for stage in ("descriptors", "functional map fit", "refinement (zoomout)", "total"):
        assert stage in text
    assert "refinement zoomout to 25 functions of A" in text and "fitted (15, 15), refined (30, 25)" in text
    p2p = np.loadtxt(out, dtype=int)
    assert p2p.shape == (642,) and p2p.min() >= 0 and p2p.max() < 162
    # the file is js.match's p2p_21 for the same inputs, and the printed errors are js.geodesic_error's
    m1, m2 = js.load_mesh(d / "a.off"), js.load_mesh(d / "b.obj")
    res = js.match(m1, m2, landmarks=lm[:4], k=15, k_final=25, k_descr=60, n_descr=50, oversample=1.2)
    np.testing.assert_array_equal(p2p, np.asarray(res.p2p_21))
    errs = _errors(text)
    assert set(errs) == {"fitted", "refined (zoomout)"}
    assert errs["fitted"] == pytest.approx(1000 * js.geodesic_error(m1, res.p2p_fit, gt), abs=0.006)
    assert errs["refined (zoomout)"] == pytest.approx(1000 * js.geodesic_error(m1, p2p, gt), abs=0.006)
    assert errs["refined (zoomout)"] < errs["fitted"] < 40


@pytest.mark.parametrize(("refine", "descriptor"), [("icp", "hks"), ("none", "wks")])
def test_match_refine_and_descriptor_options(pair_files, capsys, refine, descriptor):
    d, gt, _ = pair_files
    out = d / f"p2p_{refine}.txt"
    argv = ["match", str(d / "a.off"), str(d / "b.obj"), "--landmarks", str(d / "lm.txt"), "--refine", refine,
            "--descriptor", descriptor, "--gt", str(d / "gt.txt"), "--out", str(out), *SMALL]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert f"{descriptor.upper()} descriptors" in text and "to 25 functions" not in text
    assert "fitted (15, 15)" in text and ("refined" in text) == (refine != "none")
    errs = _errors(text)
    assert set(errs) == ({"fitted"} if refine == "none" else {"fitted", f"refined ({refine})"})
    assert all(e < 80 for e in errs.values())
    p2p = np.loadtxt(out, dtype=int)
    assert p2p.shape == gt.shape
    if refine == "none":  # the written map is the fitted one
        assert errs["fitted"] == pytest.approx(1000 * js.geodesic_error(js.load_mesh(d / "a.off"), p2p, gt), abs=0.006)


def test_match_float32(pair_files, capsys):
    import jax

    d, gt, _ = pair_files
    out = d / "p2p32.txt"
    # engine jax: the NumPy engine computes in float64 whatever the dtype; this checks the float32 JAX programs
    assert main(["match", str(d / "a.off"), str(d / "b.obj"), "--landmarks", str(d / "lm.txt"), "--dtype", "float32",
                 "--refine", "icp", "--gt", str(d / "gt.txt"), "--out", str(out), "--engine", "jax", *SMALL]) == 0
    text = capsys.readouterr().out
    assert "5 landmark pairs, float32" in text
    assert main(["match", str(d / "a.off"), str(d / "b.obj"), "--landmarks", str(d / "lm.txt"), "--refine", "icp",
                 "--gt", str(d / "gt.txt"), *SMALL]) == 0
    e64 = _errors(capsys.readouterr().out)
    # float32 used to count the constant eigenpair (lambda_0 ~ 5e-5) as non-zero: WKS, hence the map, 20x worse
    for key, err in _errors(text).items():
        assert err <= 1.2 * e64[key] + 1.0, (key, err, e64[key])
    assert np.loadtxt(out, dtype=int).shape == gt.shape
    assert jax.config.jax_enable_x64  # main() restores the caller's precision setting


def test_match_bad_inputs(pair_files, capsys, tmp_path):
    d, _, _ = pair_files
    a, b = str(d / "a.off"), str(d / "b.obj")

    def fails(argv, message):
        assert main(["match", *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("jaxspectral: error: ") and message in err, err

    fails([str(tmp_path / "missing.off"), b], "no mesh file at")
    fails([a, b, "--landmarks", str(tmp_path / "missing.txt")], "no landmarks file at")
    bad = tmp_path / "bad.txt"
    bad.write_text("0 0\n9999 3\n")
    fails([a, b, "--landmarks", str(bad)], "line 2: index 9999 out of range for A (162 vertices, indices 0..161)")
    bad.write_text("0 0\n1 642\n")
    fails([a, b, "--landmarks", str(bad)], "line 2: index 642 out of range for B (642 vertices")
    bad.write_text("0 0 0\n")
    fails([a, b, "--landmarks", str(bad)], "two integers per line")
    bad.write_text("0 x\n")
    fails([a, b, "--landmarks", str(bad)], "is not a table of integers")
    bad.write_text("")
    fails([a, b, "--landmarks", str(bad)], "is empty")
    fails([a, b, "--landmarks", str(d / "lm.txt"), "--n-landmarks", "6"], "holds 5 landmark pairs")
    fails([a, b, "--n-landmarks", "2"], "--n-landmarks needs --landmarks")
    fails([a, b, "--gt", str(d / "lm.txt")], "one integer per line")
    bad.write_text("0\n1\n")
    fails([a, b, "--gt", str(bad)], "has 2 lines; expected one per vertex of B (642)")
    fails([a, b, "-k", "0"], "-k must be positive")
    fails([a, b, "--oversample", "0"], "--oversample must be >= 1")
    fails([a, b, "--out", str(tmp_path / "nowhere" / "p.txt")], "does not exist")
    fails([a, b, "-k", "30", "--k-final", "20"], "--k-final (20) must be >= -k (30)")
    fails([a, b, "--k-descr", "200"], "200 eigenpairs needed (max of -k, --k-final, --k-descr) but A has only 162")


@pytest.mark.slow  # the cat -> lion reference setting runs in tests/test_fmaps.py; the CLI on small shapes here
def test_match_cat_lion_five_landmarks(shared_data, tmp_path, capsys):
    """The reference setting of ../shared/README.md from the command line: cat -> lion, first 5 landmarks."""
    root = shared_data / "pyfm"
    out = tmp_path / "lion2cat_pred.txt"
    argv = ["match", str(root / "cat-00.off"), str(root / "lion-00.off"), "--landmarks", str(root / "landmarks.txt"),
            "--n-landmarks", "5", "--gt", str(root / "lion2cat"), "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "7207 vertices" in text and "5000 vertices" in text and "5 landmark pairs" in text
    errs = _errors(text)
    # pyFM on this setting: fitted 49.0, ZoomOut 35 -> 50 21.8 (area-normalised); loose bounds: this tests the
    # command, tests/test_fmaps.py guards the accuracy
    assert errs["fitted"] < 60 and errs["refined (zoomout)"] < 30
    p2p = np.loadtxt(out, dtype=int)
    assert p2p.shape == (5000,) and p2p.min() >= 0 and p2p.max() < 7207
