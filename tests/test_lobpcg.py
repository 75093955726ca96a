"""Tests of the generalized LOBPCG (jaxspectral._lobpcg) and its preconditioners (jaxspectral._precond)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxspectral as js
from jaxspectral._lobpcg import _lobpcg_kernel, guard_size, initial_block, lobpcg
from jaxspectral._precond import AMGPreconditioner, FactorizedPreconditioner, JacobiPreconditioner


def _dense_reference(C, M, k):
    w = scipy.linalg.eigh(np.asarray(C.todense()), np.asarray(M.todense()), eigvals_only=True)
    return w[:k]


def _check(res, C, M, w_ref, *, rel=1e-8, zero_abs=1e-8, orth=1e-8, n_zero=1):
    lam = np.asarray(res.eigenvalues)
    assert bool(jnp.all(res.converged)), res.residuals
    np.testing.assert_array_less(np.abs(lam[:n_zero]), zero_abs)
    np.testing.assert_allclose(lam[n_zero:], w_ref[n_zero:], rtol=rel)
    phi = res.eigenvectors
    gram = np.asarray(phi.T @ (M @ phi))
    assert np.linalg.norm(gram - np.eye(gram.shape[0])) < orth
    assert float(jnp.max(res.residuals)) < 1e-8 if lam.dtype == np.float64 else True


def _solve(C, M, k, b=None, precond="factorized", seed=0, **kw):
    b = b or k + guard_size(k)
    x0 = initial_block(C.shape[0], b, jax.random.key(seed), C.dtype)
    p = {"factorized": FactorizedPreconditioner.build, "amg": AMGPreconditioner.build,
         "jacobi": JacobiPreconditioner.build}[precond](C, M) if isinstance(precond, str) else precond
    return lobpcg(C, M, x0, k, preconditioner=p, **kw)


@pytest.fixture(scope="module")
def sphere3():
    return js.laplacian(js.shapes.icosphere(3))


def test_small_sphere_vs_dense():
    C, M = js.laplacian(js.shapes.icosphere(2))
    res = _solve(C, M, 12, b=24)
    _check(res, C, M, _dense_reference(C, M, 12))
    # the sphere: 0, then l = 1 (x3) near 2, l = 2 (x5) near 6
    np.testing.assert_allclose(np.asarray(res.eigenvalues[1:4]), 2.0, rtol=0.05)


@pytest.mark.parametrize("precond", ["factorized", "amg", pytest.param("jacobi", marks=pytest.mark.slow)])
def test_each_preconditioner(sphere3, precond):
    C, M = sphere3
    res = _solve(C, M, 16, precond=precond, maxiter=1000)
    _check(res, C, M, _dense_reference(C, M, 16))


@pytest.mark.slow
def test_plain_function_preconditioner(sphere3):
    C, M = sphere3
    lu = scipy.linalg.cho_factor(np.asarray((C + 0.1 * M).todense()))
    fn = lambda r: jax.pure_callback(lambda r: scipy.linalg.cho_solve(lu, np.asarray(r)),
                                     jax.ShapeDtypeStruct(r.shape, r.dtype), r, vmap_method="broadcast_all")
    res = _solve(C, M, 8, precond=fn)
    _check(res, C, M, _dense_reference(C, M, 8))


@pytest.mark.parametrize("start", ["zero column", "repeated column", "zeros"])
def test_rank_deficient_start_is_refilled(sphere3, start):
    """Zero or dependent columns of x0 are replaced by random ones (they used to stay as zero vectors: NaN)."""
    C, M = sphere3
    x0 = initial_block(C.shape[0], 14, jax.random.key(0), C.dtype)
    x0 = {"zero column": x0.at[:, 13].set(0.0), "repeated column": x0.at[:, 13].set(x0[:, 0]),
          "zeros": jnp.zeros_like(x0)}[start]
    res = lobpcg(C, M, x0, 4, preconditioner=FactorizedPreconditioner.build(C, M))
    assert bool(res.converged.all())
    np.testing.assert_allclose(res.eigenvalues[1:], _dense_reference(C, M, 4)[1:], rtol=1e-8)


def test_fem_mass():
    C, M = js.laplacian(js.shapes.icosphere(3), mass="fem")
    assert not M.is_diagonal
    res = _solve(C, M, 16)
    _check(res, C, M, _dense_reference(C, M, 16))


def test_disconnected_mesh_two_zero_eigenvalues():
    s = js.shapes.icosphere(2)
    v = np.asarray(s.vertices)
    f = np.asarray(s.faces)
    mesh = js.Mesh(np.concatenate([v, v + np.array([5.0, 0, 0])]), np.concatenate([f, f + v.shape[0]]))
    assert mesh.n_components == 2
    C, M = js.laplacian(mesh)
    res = _solve(C, M, 10)
    _check(res, C, M, _dense_reference(C, M, 10), n_zero=2)
    assert abs(float(res.eigenvalues[2])) > 1.0


def test_boundary_square_neumann():
    C, M = js.laplacian(js.shapes.square(16))
    res = _solve(C, M, 10)
    _check(res, C, M, _dense_reference(C, M, 10))
    # Neumann spectrum of the unit square: pi^2 (a^2 + b^2) = pi^2 * [0, 1, 1, 2, 4, 4, 5, 5, 8, 9]
    analytic = np.pi**2 * np.array([0, 1, 1, 2, 4, 4, 5, 5, 8, 9])
    np.testing.assert_allclose(np.asarray(res.eigenvalues[1:]), analytic[1:], rtol=0.05)


def test_float32(sphere3):
    C, M = sphere3
    w_ref = _dense_reference(C, M, 16)
    C32, M32 = C.astype(jnp.float32), M.astype(jnp.float32)
    res = _solve(C32, M32, 16, precond=FactorizedPreconditioner.build(C32, M32))
    assert res.eigenvalues.dtype == jnp.float32
    assert bool(jnp.all(res.converged))
    lam = np.asarray(res.eigenvalues, np.float64)
    assert abs(lam[0]) < 1e-4
    np.testing.assert_allclose(lam[1:], w_ref[1:], rtol=1e-4)
    phi = np.asarray(res.eigenvectors, np.float64)
    assert np.linalg.norm(phi.T @ np.asarray(M.todense()) @ phi - np.eye(16)) < 1e-4


@pytest.mark.slow
def test_float32_amg(sphere3):
    C, M = (a.astype(jnp.float32) for a in sphere3)
    res = _solve(C, M, 16, precond="amg")
    assert bool(jnp.all(res.converged))


def test_warm_start_needs_fewer_iterations():
    mesh = js.shapes.icosphere(3)
    C, M = js.laplacian(mesh)
    rng = np.random.default_rng(1)
    v = np.asarray(mesh.vertices)
    C2, M2 = js.laplacian(mesh.replace(jnp.asarray(v + 1e-3 * rng.standard_normal(v.shape))))
    k = 16
    cold = _solve(C, M, k, precond=FactorizedPreconditioner.build(C, M))
    near = _solve(C2, M2, k, precond=FactorizedPreconditioner.build(C2, M2))
    warm = lobpcg(C, M, near.block, k, preconditioner=FactorizedPreconditioner.build(C, M))
    assert bool(jnp.all(warm.converged))
    assert int(warm.iterations) < int(cold.iterations)
    np.testing.assert_allclose(np.asarray(warm.eigenvalues[1:]), np.asarray(cold.eigenvalues[1:]), rtol=1e-9)


@pytest.mark.slow  # warm starts through info.block: test_warm_started_lobpcg_isospectralisation
def test_eigsh_info_block_is_the_warm_start():
    mesh = js.shapes.icosphere(4)  # 2562 vertices: above the dense limit
    C, M = js.laplacian(mesh)
    v = np.asarray(mesh.vertices)
    C2, M2 = js.laplacian(mesh.replace(jnp.asarray(v + 1e-4 * np.random.default_rng(2).standard_normal(v.shape))))
    k, guard = 16, 8
    kw = dict(method="lobpcg", guard=guard, return_info=True)
    _, U_near, near = js.eigsh(C2, M2, k, **kw)
    assert near.block.shape == (C.shape[0], k + guard)
    gram = np.asarray(near.block.T @ (M2 @ near.block))
    np.testing.assert_allclose(gram, np.eye(k + guard), atol=1e-10)
    _, _, cold = js.eigsh(C, M, k, **kw)
    _, _, padded = js.eigsh(C, M, k, x0=U_near, **kw)
    w, _, warm = js.eigsh(C, M, k, x0=near.block, **kw)
    assert int(warm.iterations) < int(padded.iterations) <= int(cold.iterations)
    np.testing.assert_allclose(np.asarray(w), np.asarray(js.eigsh(C, M, k, method="shift_invert")[0]), rtol=1e-9,
                               atol=1e-10)
    _, U_si, si = js.eigsh(C, M, k, method="shift_invert", return_info=True)
    np.testing.assert_array_equal(np.asarray(si.block[:, :k]), np.asarray(U_si))  # then its guard Ritz vectors


def test_non_convergence_is_reported(sphere3):
    C, M = sphere3
    res = _solve(C, M, 16, maxiter=2)
    assert int(res.iterations) == 2
    assert not bool(jnp.all(res.converged))
    assert bool(jnp.all(jnp.isfinite(res.eigenvalues)))


def test_no_retrace_same_shapes(sphere3):
    C, M = sphere3
    x0 = initial_block(C.shape[0], 20, jax.random.key(3), C.dtype)
    p1 = FactorizedPreconditioner.build(C, M)
    lobpcg(C, M, x0, 10, preconditioner=p1)
    before = _lobpcg_kernel._cache_size()
    # new values, new factor, new start, other tol/maxiter: same compiled kernel
    C2 = C * 1.5
    p2 = FactorizedPreconditioner.build(C2, M)
    res = lobpcg(C2, M, x0 + 0.1, 10, preconditioner=p2, tol=1e-8, maxiter=300)
    assert _lobpcg_kernel._cache_size() == before
    assert bool(jnp.all(res.converged))


def test_input_validation(sphere3):
    C, M = sphere3
    x0 = initial_block(C.shape[0], 8, jax.random.key(0), C.dtype)
    with pytest.raises(ValueError, match="k <= b"):
        lobpcg(C, M, x0, 9)
    with pytest.raises(ValueError, match="shape"):
        lobpcg(C, M, x0[:-1], 4)


def test_cat_k100_vs_scipy(cat):
    sla = pytest.importorskip("scipy.sparse.linalg")
    C, M = js.laplacian(cat)
    k = 100
    w_ref = sla.eigsh(C.to_scipy(), k, M=M.to_scipy(), sigma=-0.01)[0]
    res = _solve(C, M, k)
    _check(res, C, M, w_ref)


@pytest.mark.slow
def test_cat_k200_amg_and_float32(cat):
    sla = pytest.importorskip("scipy.sparse.linalg")
    C, M = js.laplacian(cat)
    k = 200
    w_ref = sla.eigsh(C.to_scipy(), k, M=M.to_scipy(), sigma=-0.01)[0]
    _check(_solve(C, M, k), C, M, w_ref)
    _check(_solve(C, M, k, precond="amg", maxiter=1000), C, M, w_ref)
    C32, M32 = C.astype(jnp.float32), M.astype(jnp.float32)
    res = _solve(C32, M32, k, precond=FactorizedPreconditioner.build(C32, M32), maxiter=1000)
    assert bool(jnp.all(res.converged))
    np.testing.assert_allclose(np.asarray(res.eigenvalues[1:], np.float64), w_ref[1:], rtol=1e-4)


def test_warm_started_lobpcg_isospectralisation():
    """The warm-started LOBPCG path of shape optimisation (each step starts from the last step's block), outside
    the slow tests: converged every step, fewer iterations than the cold first step, the error falls."""
    src = js.shapes.icosphere(2)
    src = src.replace(vertices=src.vertices * jnp.array([[1.2, 1.0, 0.85]]))  # simple spectrum: no cut cluster
    target = js.spectrum(src.replace(vertices=src.vertices * jnp.array([[1.1, 1.0, 0.9]])), 9, method="dense")[0]
    res = js.isospectralize(src, target, 8, 15, method="lobpcg")
    h = res.history
    assert h.converged.all() and res.stopped == "steps"
    # measured: 7 cold, then 5-6 per warm step; error 0.057 -> 0.020
    assert np.median(h.solver_iterations[1:]) < h.solver_iterations[0]
    err = h.metrics["eig_error"]
    assert err[-1] < 0.5 * err[0]
