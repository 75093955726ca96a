"""Host SPD factorisations (CHOLMOD through cholespy, SuperLU fallback)."""

import numpy as np
import pytest
import scipy.sparse

import jaxspectral as js
from jaxspectral import _eigsh, _factor


def _shifted(mesh):
    C, M = js.laplacian(mesh)
    return (C.to_scipy() + 0.01 * M.to_scipy()).astype(np.float64)


@pytest.mark.parametrize("method", ["superlu", "cholmod"])
def test_solves_match_dense(method):
    if method == "cholmod" and not _factor.cholmod_available():
        pytest.skip("cholespy is not installed")
    A = _shifted(js.shapes.icosphere(2))
    f = _factor.factorize_spd(A, method)
    assert f.kind == method
    rng = np.random.default_rng(0)
    B = rng.standard_normal((A.shape[0], 3))
    ref = np.linalg.solve(A.toarray(), B)
    np.testing.assert_allclose(f.solve(B), ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(f.solve(B[:, 0]), ref[:, 0], rtol=1e-10, atol=1e-12)
    # read-only and Fortran-ordered right-hand sides (broadcast views from callbacks)
    Bf = np.asfortranarray(B)
    Bf.setflags(write=False)
    np.testing.assert_allclose(f.solve(Bf), ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(f.as_linear_operator() @ B[:, 1], ref[:, 1], rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="rows"):
        f.solve(B[:-1])


def test_indefinite_falls_back_to_lu():
    A = scipy.sparse.diags([1.0, -2.0, 3.0]).tocsr()
    f = _factor.factorize_spd(A)
    assert f.kind == "superlu"
    np.testing.assert_allclose(f.solve(np.ones(3)), [1.0, -0.5, 1.0 / 3.0])
    if _factor.cholmod_available():
        with pytest.raises(ValueError, match="positive definite"):
            _factor.factorize_spd(A, "cholmod")
    with pytest.raises(ValueError, match="unknown factorisation"):
        _factor.factorize_spd(A, "qr")


def test_shift_invert_same_with_either_factor(monkeypatch):
    mesh = js.shapes.icosphere(3)
    ref = js.spectrum(mesh, 12, method="shift_invert")[0]
    kinds = []
    real = _factor.factorize_spd

    def spy(a, method="auto"):
        f = real(a, method)
        kinds.append(f.kind)
        return f

    monkeypatch.setattr(_factor, "_cholespy", None)  # as where the wheel is missing
    monkeypatch.setattr("jaxspectral._eigsh.factorize_spd", spy)
    _eigsh._FACTORS.store.clear()  # the forward's factor is cached by value: make the second solve factor again
    lu = js.spectrum(mesh, 12, method="shift_invert")[0]
    assert kinds == ["superlu"]  # the callback ran again, on the fallback factor
    np.testing.assert_allclose(np.asarray(lu), np.asarray(ref), rtol=1e-10, atol=1e-10)


def test_solve_into_out():
    A = scipy.sparse.csr_matrix(scipy.sparse.diags([4.0, 5.0, 6.0]) + 0.5 * scipy.sparse.eye(3, k=1)
                                + 0.5 * scipy.sparse.eye(3, k=-1))
    b = np.arange(6.0).reshape(3, 2)
    for method in ("cholmod", "cholespy", "superlu"):
        if method != "superlu" and not _factor.cholmod_available():
            continue
        f = _factor.factorize_spd(A, method=method)
        out = np.empty((3, 2))
        assert f.solve(b, out=out) is out
        np.testing.assert_allclose(A @ out, b, atol=1e-12)
        if f.binding == "direct":  # any layout
            out_f = np.empty((3, 2), order="F")
            assert f.solve(b, out=out_f) is out_f
            np.testing.assert_allclose(A @ out_f, b, atol=1e-12)
        else:
            with pytest.raises(ValueError, match="C-ordered float64"):
                f.solve(b, out=np.empty((3, 2), order="F"))
        with pytest.raises(ValueError, match="float64 array of shape"):
            f.solve(b, out=np.empty((3, 2), np.float32))
