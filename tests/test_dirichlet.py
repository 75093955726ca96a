"""Dirichlet spectra: principal submatrices of SymmetricSparse (values, errors, cotangents on the full pattern),
boundary / interior vertices, convergence to the analytic square and disc spectra, agreement with SciPy on the
sliced matrices, and gradients with respect to every vertex (boundary ones included) against central differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse.linalg
from scipy.special import jn_zeros

import jaxspectral as js
from jaxspectral import _optimize as jo


def _jittered(mesh: js.Mesh, scale: float, seed: int = 0) -> js.Mesh:
    """In-plane jitter of the vertices (boundary ones too): breaks the symmetries, so eigenvalues are simple."""
    rng = np.random.default_rng(seed)
    v = np.asarray(mesh.vertices).copy()
    v[:, :2] += scale * rng.standard_normal((v.shape[0], 2))
    return js.Mesh(v, mesh.faces)


# -- SymmetricSparse.restrict ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_disc():
    """Jittered 37-vertex disc (19 interior vertices): shared, so the compiled solves are shared too."""
    return _jittered(js.shapes.disc(3), 0.02, seed=5)


@pytest.fixture(scope="module")
def disc_mats(small_disc):
    mesh = small_disc
    C, Mf = js.laplacian(mesh, mass="fem")
    _, Ml = js.laplacian(mesh, mass="lumped")
    return mesh, C, Mf, Ml


def test_restrict_is_the_principal_submatrix(disc_mats):
    _, C, Mf, Ml = disc_mats
    n = C.shape[0]
    rng = np.random.default_rng(0)
    index = rng.permutation(n)[: n // 2]  # unsorted: the submatrix follows the given order
    mask = rng.random(n) < 0.6
    for A in (C, Mf, Ml, C.astype(jnp.float32)):
        dense = A.to_scipy().toarray()
        for idx, ref_idx in ((index, index), (mask, np.flatnonzero(mask))):
            B = A.restrict(idx)
            assert B.dtype == A.dtype and B.shape == (ref_idx.size, ref_idx.size)
            assert B.is_diagonal == A.is_diagonal
            np.testing.assert_array_equal(B.to_scipy().toarray(), dense[np.ix_(ref_idx, ref_idx)])
    np.testing.assert_array_equal(np.asarray(C.restrict(index).todense()), C.to_scipy().toarray()[np.ix_(index, index)])
    # the same index gives the same (cached, equal) pattern, so jitted consumers do not recompile
    assert C.restrict(index).pattern is C.restrict(index.copy()).pattern
    B = jax.jit(lambda A: A.restrict(index))(C)
    np.testing.assert_array_equal(np.asarray(B.offdiag), np.asarray(C.restrict(index).offdiag))


def test_restrict_errors(disc_mats):
    _, C, _, _ = disc_mats
    n = C.shape[0]
    with pytest.raises(ValueError, match="repeated"):
        C.restrict(np.array([0, 1, 1]))
    with pytest.raises(ValueError, match="out of range"):
        C.restrict(np.array([0, n]))
    with pytest.raises(ValueError, match="out of range"):
        C.restrict(np.array([-1, 2]))
    with pytest.raises(ValueError, match="boolean mask"):
        C.restrict(np.ones(n - 1, bool))
    with pytest.raises(TypeError, match="integers"):
        C.restrict(np.array([0.0, 1.0]))
    with pytest.raises(TypeError, match="concrete host data"):
        jax.jit(lambda i: C.restrict(i).diag)(jnp.arange(3))


def test_restrict_cotangents_on_full_pattern(disc_mats):
    _, C, _, _ = disc_mats
    index = np.arange(0, C.shape[0], 2)
    x = jnp.asarray(np.random.default_rng(1).standard_normal(index.size))

    def f(A):
        return A.restrict(index).quadratic_form(x)

    g = jax.grad(f)(C)
    assert isinstance(g, js.SymmetricSparse) and g.pattern == C.pattern
    # dense reference: d(x^T A_II x)/dA = x x^T on the (I, I) block, zero elsewhere; offdiag counts both mirrors
    xf = np.zeros(C.shape[0])
    xf[index] = np.asarray(x)
    r, c = C.pattern.rows, C.pattern.cols
    np.testing.assert_allclose(np.asarray(g.diag), xf**2, atol=1e-14)
    np.testing.assert_allclose(np.asarray(g.offdiag), 2 * xf[r] * xf[c], atol=1e-14)
    assert np.count_nonzero(np.asarray(g.offdiag)) > 0


# -- boundary and interior vertices ----------------------------------------------------------------------------------


def test_boundary_and_interior_vertices():
    sq = js.shapes.square(4)
    b, i = js.boundary_vertices(sq.topology), js.interior_vertices(sq.topology)
    assert b.size == 16 and i.size == 9 and np.intersect1d(b, i).size == 0
    np.testing.assert_array_equal(np.sort(np.concatenate([b, i])), np.arange(25))
    v = np.asarray(sq.vertices)
    np.testing.assert_array_equal(np.isin(np.arange(25), b), (v[:, 0] % 1 == 0) | (v[:, 1] % 1 == 0))
    cyl = js.shapes.cylinder(8, 5)  # two loops
    assert js.boundary_vertices(cyl.topology).size == 16 and js.interior_vertices(cyl.topology).size == 24
    ico = js.shapes.icosphere(1)
    assert js.boundary_vertices(ico.topology).size == 0
    with pytest.raises(ValueError, match="closed"):
        js.dirichlet_laplacian(ico)
    with pytest.raises(ValueError, match="closed"):
        js.dirichlet_spectrum(ico, 3)
    flat = js.Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]), np.array([[0, 1, 3], [0, 3, 2]]))
    with pytest.raises(ValueError, match="no interior"):
        js.dirichlet_laplacian(flat)
    with pytest.raises(ValueError, match="mass type"):
        js.dirichlet_laplacian(sq, mass="cotan")


def test_dirichlet_laplacian_and_lift(small_disc):
    mesh = small_disc
    C, M, interior = js.dirichlet_laplacian(mesh, mass="fem")
    Cf, Mf = js.laplacian(mesh, mass="fem")
    np.testing.assert_array_equal(interior, js.interior_vertices(mesh.topology))
    for A, Af in ((C, Cf), (M, Mf)):
        np.testing.assert_array_equal(A.to_scipy().toarray(), Af.to_scipy().toarray()[np.ix_(interior, interior)])
    assert np.linalg.eigvalsh(C.to_scipy().toarray()).min() > 0  # positive definite: no zero eigenvalue
    U = jnp.asarray(np.random.default_rng(0).standard_normal((interior.size, 3)))
    L = js.lift_interior(U, interior, mesh.n_vertices)
    assert L.shape == (mesh.n_vertices, 3)
    np.testing.assert_array_equal(np.asarray(L[interior]), np.asarray(U))
    np.testing.assert_array_equal(np.asarray(L[js.boundary_vertices(mesh.topology)]), 0.0)
    assert js.lift_interior(U[:, 0], interior, mesh.n_vertices).shape == (mesh.n_vertices,)
    with pytest.raises(ValueError, match="rows"):
        js.lift_interior(U[1:], interior, mesh.n_vertices)


# -- analytic spectra ------------------------------------------------------------------------------------------------


def _square_reference(k: int) -> np.ndarray:
    return np.sort([np.pi**2 * (a * a + b * b) for a in range(1, 10) for b in range(1, 10)])[:k]


def _disc_reference(k: int) -> np.ndarray:
    """Unit disc: ``j_{m,n}^2``, once for m = 0 and twice (cos, sin) for m >= 1."""
    vals = [jn_zeros(0, 6) ** 2] + [np.repeat(jn_zeros(m, 6) ** 2, 2) for m in range(1, 8)]
    return np.sort(np.concatenate(vals))[:k]


def test_square_dirichlet_spectrum_converges():
    """Unit square [0, 1]^2: pi^2 (a^2 + b^2), a, b >= 1; O(h^2) convergence, exact multiplicities (the grid is
    symmetric under x <-> y)."""
    k = 8
    ref = _square_reference(k)  # 2, 5, 5, 8, 10, 10, 13, 13 (x pi^2)
    errs = []
    for res in (8, 16, 32):
        w = np.asarray(js.dirichlet_spectrum(js.shapes.square(res), k, method="shift_invert")[0])
        errs.append(np.abs(w / ref - 1))
        for i, j in ((1, 2), (4, 5), (6, 7)):
            assert abs(w[i] / w[j] - 1) < 1e-9
    errs = np.asarray(errs)
    assert np.all(errs[:-1] / errs[1:] > 3.5)  # second order: 4x per halving of h
    assert errs[-1].max() < 0.007 and errs[-1][0] < 1e-3


def test_disc_dirichlet_spectrum_converges():
    """Unit disc: squared Bessel zeros 5.7832, 14.682 (x2), 26.375 (x2), 30.471, ...; O(h^2)."""
    k = 8
    ref = _disc_reference(k)
    np.testing.assert_allclose(ref[:6], [5.7832, 14.682, 14.682, 26.375, 26.375, 30.471], rtol=1e-4)
    errs = []
    for rings in (4, 8, 16):
        w = np.asarray(js.dirichlet_spectrum(js.shapes.disc(rings), k, method="shift_invert")[0])
        errs.append(np.abs(w / ref - 1))
    errs = np.asarray(errs)
    for i, j in ((1, 2), (3, 4)):
        assert abs(w[i] / w[j] - 1) < 1e-3  # the m = 1, 2 pairs, split only by the triangulation
    assert np.all(errs[:-1] / errs[1:] > 2.5)  # per eigenvalue (coarse meshes reorder the split pairs)
    assert np.all(errs[:-1].max(axis=1) / errs[1:].max(axis=1) > 3.5)  # second order
    assert errs[-1].max() < 0.015 and errs[-1][0] < 0.003


@pytest.mark.parametrize("method", [
    "shift_invert",
    pytest.param("dense", marks=pytest.mark.slow),  # compile-bound; dense Dirichlet solves run in the float32 test
    pytest.param("lobpcg", marks=pytest.mark.slow),
])
def test_matches_scipy_on_sliced_matrices(method):
    mesh = _jittered(js.shapes.disc(5), 0.01, seed=3)  # 91 vertices, 61 interior
    k = 6
    for mass in ("lumped", "fem"):
        Cf, Mf = (A.to_scipy() for A in js.laplacian(mesh, mass=mass))
        interior = js.interior_vertices(mesh.topology)
        Cs, Ms = Cf[interior][:, interior].tocsc(), Mf[interior][:, interior].tocsc()
        w_ref, U_ref = scipy.sparse.linalg.eigsh(Cs, k=k, M=Ms, sigma=0.0, which="LM")
        order = np.argsort(w_ref)
        w_ref, U_ref = w_ref[order], U_ref[:, order]
        w, U, info = js.dirichlet_spectrum(mesh, k, mass=mass, method=method, return_info=True)
        w, U = np.asarray(w), np.asarray(U)
        assert bool(np.all(info.converged))
        np.testing.assert_allclose(w, w_ref, rtol=1e-8)
        assert U.shape == (mesh.n_vertices, k)
        np.testing.assert_array_equal(U[js.boundary_vertices(mesh.topology)], 0.0)
        UI = U[interior]
        sign = np.sign(np.sum(UI * U_ref, axis=0))
        np.testing.assert_allclose(UI, U_ref * sign, atol=1e-6)
        np.testing.assert_allclose(U.T @ (Mf @ U), np.eye(k), atol=1e-8)  # boundary rows are zero
    wi, UI = js.dirichlet_spectrum(mesh, k, mass="fem", method=method, lift=False)
    np.testing.assert_array_equal(np.asarray(UI), U[interior])


# -- gradients -------------------------------------------------------------------------------------------------------


def _central(f, x, d, h):
    return (f(x + h * d) - f(x - h * d)) / (2 * h)


@pytest.mark.parametrize("method", ["shift_invert", pytest.param("dense", marks=pytest.mark.slow)])
def test_dirichlet_gradients_all_vertices(small_disc, method):
    """Eigenvalue and eigenvector losses of the Dirichlet problem against central differences, along directions
    moving only boundary vertices and only interior ones (in the plane)."""
    mesh = small_disc
    n, k = mesh.n_vertices, 5
    bnd = js.boundary_vertices(mesh.topology)
    target = jnp.asarray(_disc_reference(k))
    _, M0 = js.laplacian(mesh)
    times = jnp.geomspace(0.01, 0.2, 3)
    w0, U0 = js.dirichlet_spectrum(mesh.replace(vertices=mesh.vertices * 1.03), k, method=method)
    h_t = js.hks(w0, U0, times)

    def eig(v, vjp):
        return js.dirichlet_spectrum(mesh.replace(vertices=v), k, method=method, vjp=vjp)

    losses = {
        "eigenvalue": lambda v: jo.eigenvalue_loss(eig(v, "truncated")[0], target, relative=True),
        "hks": lambda v: jo.hks_loss(*eig(v, "exact"), h_t, times, M0.diag),
    }
    rng = np.random.default_rng(2)
    on_b = np.isin(np.arange(n), bnd)
    for name, f in losses.items():
        v = mesh.vertices
        g = np.asarray(jax.grad(f)(v))
        assert np.abs(g[bnd, :2]).max() > 1e-3 * np.abs(g).max()  # the boundary shapes the spectrum
        for part in (on_b, ~on_b):
            d = np.zeros((n, 3))
            d[part, :2] = rng.standard_normal((part.sum(), 2))
            fd = float(_central(f, v, jnp.asarray(d), 1e-6))
            an = float(np.sum(g * d))
            assert abs(fd - an) <= 1e-5 * max(abs(fd), abs(an)) + 1e-10, (name, fd, an)


def test_dirichlet_spectrum_float32(small_disc):
    m64 = small_disc
    m32 = js.Mesh(m64.vertices, m64.faces, dtype=jnp.float32)
    C, M, _ = js.dirichlet_laplacian(m32)
    assert C.dtype == M.dtype == jnp.float32
    w64 = js.dirichlet_spectrum(m64, 5, method="shift_invert")[0]
    for method in ("dense", "shift_invert"):
        w32, U32 = js.dirichlet_spectrum(m32, 5, method=method)
        assert w32.dtype == U32.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(w32), np.asarray(w64), rtol=2e-4)

    def lam1(mesh):
        return jax.grad(lambda v: js.dirichlet_spectrum(mesh.replace(vertices=v), 5, method="shift_invert",
                                                        vjp="truncated")[0][0])(mesh.vertices)

    g, g64 = lam1(m32), lam1(m64)
    assert g.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(g), np.asarray(g64), atol=1e-3 * float(jnp.abs(g64).max()))


# -- layering --------------------------------------------------------------------------------------------------------


def test_operator_layer_imports_nothing_from_the_eigen_layer():
    """``_operators`` (matrices) must not import ``_eigsh`` / ``_spectra`` (eigensolvers), not even lazily or under
    TYPE_CHECKING: the eigen layer imports the operator layer, never the reverse."""
    import ast
    import inspect

    import jaxspectral._operators as ops

    eigen_layer = {"_eigsh", "_spectra", "_eigvjp", "_lobpcg", "_batch"}
    imported = set()
    for node in ast.walk(ast.parse(inspect.getsource(ops))):
        if isinstance(node, ast.ImportFrom):
            imported.add((node.module or "").rsplit(".", 1)[-1])
        elif isinstance(node, ast.Import):
            imported.update(alias.name.rsplit(".", 1)[-1] for alias in node.names)
    assert not imported & eigen_layer, imported & eigen_layer
    assert not hasattr(ops, "dirichlet_spectrum")
    assert js.dirichlet_spectrum.__module__ == "jaxspectral._spectra"
