"""The SymmetricSparse type: products, algebra, conversions, cotangents on the pattern."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse

import jaxspectral as js


@pytest.fixture(scope="module")
def mats():
    mesh = js.shapes.torus(16, 8)
    C, M = js.laplacian(mesh, mass="fem")
    _, D = js.laplacian(mesh, mass="voronoi")
    return mesh, C, M, D


def test_matvec_vector_and_block(mats):
    _, C, M, D = mats
    rng = np.random.default_rng(0)
    x = rng.standard_normal(C.shape[0])
    X = rng.standard_normal((C.shape[0], 5))
    for A in (C, M, D):
        S = A.to_scipy()
        np.testing.assert_allclose(A @ x, S @ x, atol=1e-12)
        np.testing.assert_allclose(jax.jit(lambda a, b: a @ b)(A, X), S @ X, atol=1e-12)
        np.testing.assert_allclose(A.quadratic_form(jnp.asarray(x)), x @ S @ x, rtol=1e-12)
    with pytest.raises(ValueError, match="dimension mismatch"):
        C @ jnp.ones(3)


def test_algebra_and_conversions(mats):
    _, C, M, D = mats
    for expr, ref in [
        (C + M, C.to_scipy() + M.to_scipy()),
        (C + D, C.to_scipy() + D.to_scipy()),
        (D + C, C.to_scipy() + D.to_scipy()),
        (C - 0.5 * M, C.to_scipy() - 0.5 * M.to_scipy()),
        (M / 4.0, M.to_scipy() / 4.0),
    ]:
        np.testing.assert_allclose(expr.to_scipy().toarray(), ref.toarray(), atol=1e-14)
    assert (C + D).pattern == C.pattern and (C + D).nnz == C.nnz
    np.testing.assert_allclose(C.todense(), C.to_scipy().toarray())
    back = js.SymmetricSparse.from_scipy(C.to_scipy())
    np.testing.assert_allclose(back.todense(), C.todense(), atol=1e-15)
    assert np.array_equal(C.diagonal(), C.diag)


def test_union_of_different_patterns():
    a = js.SymmetricSparse(js.SparsityPattern(4, [0, 1], [1, 3]), jnp.ones(4), jnp.array([2.0, 3.0]))
    b = js.SymmetricSparse(js.SparsityPattern(4, [1, 2], [3, 3]), jnp.ones(4), jnp.array([5.0, 7.0]))
    s = a + b
    assert s.pattern.n_offdiag == 3
    np.testing.assert_allclose(s.todense(), a.todense() + b.todense())


def test_pattern_checks():
    with pytest.raises(ValueError, match="row < col"):
        js.SparsityPattern(3, [1], [0])


def test_cotangent_lives_on_pattern(mats):
    mesh, C, _, _ = mats
    x = jnp.asarray(np.random.default_rng(1).standard_normal(C.shape[0]))
    g = jax.grad(lambda A: A.quadratic_form(x))(C)
    assert isinstance(g, js.SymmetricSparse) and g.pattern == C.pattern
    assert g.offdiag.shape == (mesh.n_edges,)
    r, c = C.pattern.rows, C.pattern.cols
    np.testing.assert_allclose(g.offdiag, 2 * x[r] * x[c], rtol=1e-12)  # Abar_ij + Abar_ji
    np.testing.assert_allclose(g.diag, x * x, rtol=1e-12)


def test_vmap_over_values(mats):
    _, C, _, _ = mats
    stacked = jax.tree_util.tree_map(lambda v: jnp.stack([v, 2 * v]), C)
    x = jnp.ones(C.shape[0]).at[0].set(3.0)
    out = jax.vmap(lambda A: A @ x)(stacked)
    np.testing.assert_allclose(out[1], 2 * out[0])
    assert isinstance(scipy.sparse.csr_matrix(C.to_scipy()), scipy.sparse.csr_matrix)
