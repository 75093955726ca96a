"""CHOLMOD through its C API (jaxspectral._cholmod): solutions against SciPy, layouts, threads, errors."""

import threading

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg

import jaxspectral as js
from jaxspectral import _cholmod, _factor

pytestmark = pytest.mark.skipif(not _cholmod.available(),
                                reason=f"direct CHOLMOD path unavailable: {_cholmod.unavailable_reason()}")


@pytest.fixture(scope="module")
def shifted():
    C, M = js.laplacian(js.shapes.icosphere(3))
    A = scipy.sparse.csr_matrix(C.to_scipy() + 0.01 * M.to_scipy(), dtype=np.float64)
    return A, scipy.sparse.linalg.splu(A.tocsc())


@pytest.mark.parametrize("order", ["C", "F"])
@pytest.mark.parametrize("threads", [1, 2, 3])
def test_solutions_match_superlu(shifted, order, threads):
    A, lu = shifted
    f = _cholmod.CholmodFactor(A)
    rng = np.random.default_rng(0)
    for r in (1, 3, 4, 5, 9, 17):  # chunk remainders, more chunks than threads
        B = np.asarray(rng.standard_normal((A.shape[0], r)), order=order)
        X = np.empty(B.shape, order="C" if order == "F" else "F")  # the other layout for the output
        f.solve(B, X, threads)
        np.testing.assert_allclose(X, lu.solve(np.ascontiguousarray(B)), rtol=1e-10, atol=1e-12)
        # column views of a wider array (strided, neither layout contiguous for the F case)
        W = np.asarray(rng.standard_normal((A.shape[0], r + 3)), order=order)
        out = np.zeros((A.shape[0], r + 3), order=order)
        f.solve(W[:, 1:r + 1], out[:, 1:r + 1], threads)
        np.testing.assert_allclose(out[:, 1:r + 1], lu.solve(np.ascontiguousarray(W[:, 1:r + 1])), rtol=1e-10,
                                   atol=1e-12)
        assert not out[:, 0].any() and not out[:, r + 1:].any()
    x = np.empty(A.shape[0])
    f.solve(B[:, 0].copy(), x, threads)  # 1-D
    np.testing.assert_allclose(x, lu.solve(np.ascontiguousarray(B[:, 0])), rtol=1e-10, atol=1e-12)


def test_concurrent_callers_share_a_factor(shifted):
    A, lu = shifted
    f = _cholmod.CholmodFactor(A)
    rng = np.random.default_rng(1)
    Bs = [rng.standard_normal((A.shape[0], 8)) for _ in range(4)]
    outs = [np.empty_like(b) for b in Bs]
    ts = [threading.Thread(target=f.solve, args=(b, o, 2)) for b, o in zip(Bs, outs, strict=True)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for b, o in zip(Bs, outs, strict=True):
        np.testing.assert_allclose(o, lu.solve(b), rtol=1e-10, atol=1e-12)


def test_not_positive_definite_and_freed(capfd):
    A = scipy.sparse.csr_matrix(np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    with pytest.raises(ValueError, match="not positive definite"):
        _cholmod.CholmodFactor(A)
    assert _factor.factorize_spd(A).kind == "superlu"  # auto falls back to LU
    assert "CHOLMOD" not in capfd.readouterr().err  # raised, not also printed by the library
    with pytest.raises(ValueError, match="not positive definite"):
        _factor.factorize_spd(A, method="cholmod")
    f = _cholmod.CholmodFactor(scipy.sparse.eye(3, format="csr"))
    f.free()
    with pytest.raises(RuntimeError, match="freed"):
        f.solve(np.ones(3), np.empty(3))


def test_solve_threads_setting(monkeypatch):
    monkeypatch.setenv("JAXSPECTRAL_SOLVE_THREADS", "3")
    assert _cholmod.solve_threads() == 3
    monkeypatch.setenv("JAXSPECTRAL_SOLVE_THREADS", "two")
    with pytest.raises(ValueError, match="JAXSPECTRAL_SOLVE_THREADS"):
        _cholmod.solve_threads()
    monkeypatch.delenv("JAXSPECTRAL_SOLVE_THREADS")
    assert 1 <= _cholmod.solve_threads() <= 4


def test_binding_used_where_the_direct_path_is_unavailable(shifted, monkeypatch):
    A, lu = shifted
    assert _factor.factorize_spd(A).binding == "direct"
    monkeypatch.setattr(_cholmod, "available", lambda: False)
    f = _factor.factorize_spd(A)
    assert (f.kind, f.binding) == ("cholmod", "cholespy")
    b = np.random.default_rng(2).standard_normal((A.shape[0], 5))
    np.testing.assert_allclose(f.solve(b), lu.solve(b), rtol=1e-10, atol=1e-12)


def test_layout_check_rejects_a_wrong_layout(monkeypatch):
    h = _cholmod._CommonHead()  # zeros: not CHOLMOD's defaults
    assert not _cholmod._defaults_match(h)


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # JAX's warning: this child runs no JAX
def test_solves_in_a_forked_child(shifted):
    """A child forked after the host pool started gets a pool of its own (the inherited one has no threads)."""
    import multiprocessing as mp

    A, lu = shifted
    f = _cholmod.CholmodFactor(A)
    b = np.random.default_rng(3).standard_normal((A.shape[0], 8))
    out = np.empty_like(b)
    f.solve(b, out, 2)  # the parent's pool exists now
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        err = pool.apply_async(_child_solve, (A, b)).get(timeout=60)
    assert err < 1e-10


def _child_solve(A, b):
    f = _cholmod.CholmodFactor(A)
    out = np.empty_like(b)
    f.solve(b, out, 2)
    return float(np.abs(A @ out - b).max() / np.abs(b).max())
