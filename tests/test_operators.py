"""Cotangent stiffness, mass matrices, graph Laplacians, gradient/divergence: oracles, identities, gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.test_util
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxspectral as js

MASSES = ("lumped", "voronoi", "fem")


def _rel(a, b) -> float:
    return float(scipy.sparse.linalg.norm(a - b) / scipy.sparse.linalg.norm(b))


def _random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# -- oracles ----------------------------------------------------------------------------------------------------


def test_matches_libigl_on_cat(cat, oracle):
    igl = oracle("igl")
    v = np.asarray(cat.vertices, dtype=np.float64)
    f = np.asarray(cat.faces, dtype=np.int64)
    C, Mv = js.laplacian(cat, mass="voronoi")
    _, Mb = js.laplacian(cat, mass="lumped")
    _, Mf = js.laplacian(cat, mass="fem")
    assert _rel(C.to_scipy(), -igl.cotmatrix(v, f)) < 1e-10
    assert _rel(Mv.to_scipy(), igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI)) < 1e-10
    assert _rel(Mb.to_scipy(), igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_BARYCENTRIC)) < 1e-10
    assert _rel(Mf.to_scipy(), igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_FULL)) < 1e-10


def test_fem_and_stiffness_match_gpytoolbox(lion, oracle):
    gpy = oracle("gpytoolbox")
    v = np.asarray(lion.vertices, dtype=np.float64)
    f = np.asarray(lion.faces, dtype=np.int64)
    C, Mf = js.laplacian(lion, mass="fem")
    assert _rel(C.to_scipy(), gpy.cotangent_laplacian(v, f)) < 1e-10
    assert _rel(Mf.to_scipy(), gpy.massmatrix(v, f, type="full")) < 1e-10


def test_voronoi_obtuse_and_right_triangles(oracle):
    igl = oracle("igl")
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2.5, 0.3, 0], [0.5, -0.2, 0]])
    f = np.array([[0, 1, 2], [1, 3, 2], [0, 4, 1]])  # right, obtuse at 2? and obtuse at 4
    mesh = js.Mesh(v, f)
    _, M = js.laplacian(mesh, mass="voronoi")
    ref = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).diagonal()
    np.testing.assert_allclose(np.asarray(M.diag), ref, rtol=1e-12)


def test_single_right_triangle_analytic():
    # unit right triangle at the origin: cot(90) = 0, cot(45) = 1
    mesh = js.Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    C, M = js.laplacian(mesh, mass="lumped")
    expected = 0.5 * np.array([[2.0, -1, -1], [-1, 1, 0], [-1, 0, 1]])
    np.testing.assert_allclose(np.asarray(C.todense()), expected, atol=1e-15)
    np.testing.assert_allclose(np.asarray(M.diag), np.full(3, 0.5 / 3), rtol=1e-15)
    _, Mf = js.laplacian(mesh, mass="fem")
    np.testing.assert_allclose(np.asarray(Mf.todense()), 0.5 / 12 * (np.ones((3, 3)) + np.eye(3)), rtol=1e-14)


# -- identities and invariances -----------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", ["icosphere", "torus", "square", "cylinder"])
@pytest.mark.parametrize("mass", MASSES)
def test_symmetry_rowsums_psd_area(shape, mass):
    mesh = js.shapes.by_name(shape)
    C, M = js.laplacian(mesh, mass=mass)
    Cd, Md = np.asarray(C.todense()), np.asarray(M.todense())
    np.testing.assert_array_equal(Cd, Cd.T)
    np.testing.assert_allclose(Cd.sum(axis=1), 0.0, atol=1e-12 * np.abs(Cd).max())
    assert np.linalg.eigvalsh(Cd).min() > -1e-10 * np.abs(Cd).max()
    assert np.linalg.eigvalsh(Md).min() > 0
    np.testing.assert_allclose(Md.sum(), float(mesh.total_area), rtol=1e-12)


@pytest.mark.parametrize("mass", MASSES)
def test_scaling_and_rigid_motion(mass):
    mesh = js.shapes.ellipsoid(2)
    C, M = js.laplacian(mesh, mass=mass)
    s = 2.7
    R = _random_rotation(0)
    moved = mesh.replace(vertices=s * mesh.vertices @ jnp.asarray(R).T + jnp.array([[1.0, -2.0, 0.5]]))
    C2, M2 = js.laplacian(moved, mass=mass)
    np.testing.assert_allclose(C2.offdiag, C.offdiag, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(C2.diag, C.diag, rtol=1e-10)
    np.testing.assert_allclose(M2.diag, s**2 * M.diag, rtol=1e-10)
    np.testing.assert_allclose(M2.offdiag, s**2 * M.offdiag, rtol=1e-10)


def test_gradient_divergence_identities():
    mesh = js.shapes.torus(24, 12)
    C, _ = js.laplacian(mesh)
    topo = mesh.topology
    u = jnp.asarray(np.random.default_rng(1).standard_normal((mesh.n_vertices, 2)))
    G = js.face_gradient(mesh.vertices, topo, u)  # (m, 3, 2)
    A = mesh.face_areas
    # u^T C u == sum_f A_f |grad u|^2 ; div grad u == -C u
    np.testing.assert_allclose(jnp.einsum("mdc,mdc,m->c", G, G, A), jnp.einsum("nc,nc->c", u, C @ u), rtol=1e-10)
    np.testing.assert_allclose(js.vertex_divergence(mesh.vertices, topo, G), -(C @ u), atol=1e-10)
    # gradients are tangent to faces
    np.testing.assert_allclose(jnp.einsum("mdc,md->mc", G, mesh.face_normals), 0.0, atol=1e-10)
    # gradient of a linear function is exact on a flat patch
    sq = js.shapes.square(6)
    lin = sq.vertices @ jnp.array([0.3, -1.2, 0.0])
    np.testing.assert_allclose(js.face_gradient(sq.vertices, sq.topology, lin),
                               np.broadcast_to(np.array([[0.3, -1.2, 0.0]]), (sq.n_faces, 3)), atol=1e-12)


@pytest.mark.parametrize("weights", ["uniform", "inverse_length"])
def test_graph_laplacians(weights):
    mesh = js.shapes.icosphere(2)
    L = js.graph_laplacian(mesh.topology, mesh.vertices, weights=weights)
    Ld = np.asarray(L.todense())
    np.testing.assert_allclose(Ld.sum(axis=1), 0.0, atol=1e-12)
    assert np.linalg.eigvalsh(Ld).min() > -1e-10
    e = mesh.edges
    if weights == "uniform":
        deg = np.bincount(e.ravel(), minlength=mesh.n_vertices)
        np.testing.assert_array_equal(np.asarray(L.diag), deg)
    else:
        length = np.linalg.norm(np.asarray(mesh.vertices)[e[:, 0]] - np.asarray(mesh.vertices)[e[:, 1]], axis=1)
        np.testing.assert_allclose(-np.asarray(L.offdiag), 1 / length, rtol=1e-12)


def test_cotangent_weights_match_stiffness(cat):
    w = js.cotangent_weights(cat.vertices, cat.topology)
    C = js.stiffness_matrix(cat.vertices, cat.topology)
    np.testing.assert_allclose(w, -C.offdiag, rtol=1e-13)


def test_intrinsic_layer_equals_extrinsic():
    mesh = js.shapes.capsule(12)
    l2 = js.squared_edge_lengths(mesh.vertices, jnp.asarray(mesh.faces))
    C = js.stiffness_from_squared_lengths(l2, mesh.topology)
    M = js.mass_from_squared_lengths(l2, mesh.topology, "voronoi")
    C2, M2 = js.laplacian(mesh, mass="voronoi")
    np.testing.assert_allclose(C.offdiag, C2.offdiag, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(M.diag, M2.diag, rtol=1e-13)
    np.testing.assert_allclose(js.face_areas_from_squared_lengths(l2), mesh.face_areas, rtol=1e-10)


def test_sphere_spectrum_converges():
    """Dense check that the operators give l(l+1) with multiplicity 2l+1 on a fine unit sphere."""
    mesh = js.shapes.icosphere(3)  # 642 vertices
    C, M = js.laplacian(mesh, mass="voronoi")
    ev = scipy.linalg.eigh(np.asarray(C.todense()), np.diag(np.asarray(M.diag)), eigvals_only=True)[:16]
    expected = np.repeat([0.0, 2.0, 6.0, 12.0], [1, 3, 5, 7])
    np.testing.assert_allclose(ev, expected, atol=0.02 * 12)
    assert abs(ev[0]) < 1e-10


# -- gradients ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mass", MASSES)
def test_grad_matches_central_differences(mass):
    mesh = js.shapes.ellipsoid(1)
    rng = np.random.default_rng(3)
    n_off = mesh.n_edges
    r0, r1, r2 = rng.standard_normal(n_off), rng.standard_normal(mesh.n_vertices), rng.standard_normal(n_off)

    def loss(v):
        C, M = js.laplacian(mesh.replace(vertices=v), mass=mass)
        moff = M.offdiag if M.offdiag.size else jnp.zeros(n_off)
        return jnp.sum(C.offdiag * r0) + jnp.sum(C.diag * r1) + jnp.sum(M.diag**2) + jnp.sum(moff * r2)

    v0 = mesh.vertices
    g = jax.grad(loss)(v0)
    for seed in range(3):
        d = jnp.asarray(np.random.default_rng(10 + seed).standard_normal(v0.shape))
        h = 1e-6
        fd = (loss(v0 + h * d) - loss(v0 - h * d)) / (2 * h)
        np.testing.assert_allclose(jnp.vdot(g, d), fd, rtol=1e-6)
    jax.test_util.check_grads(loss, (v0,), order=1, modes=["rev"], eps=1e-6)


def test_grad_through_normals_and_area():
    mesh = js.shapes.torus(12, 8)
    f = lambda v: mesh.replace(vertices=v).total_area + jnp.sum(mesh.replace(vertices=v).vertex_normals[:, 2] ** 2)
    jax.test_util.check_grads(f, (mesh.vertices,), order=1, modes=["rev"], eps=1e-6)


# -- robustness and hygiene -----------------------------------------------------------------------------------------


@settings(deadline=None, max_examples=15)
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 0.3))
def test_random_meshes_give_finite_outputs(seed, noise):
    rng = np.random.default_rng(seed)
    base = js.shapes.icosphere(1)
    v = np.asarray(base.vertices) * rng.uniform(0.2, 3.0, size=3) + noise * rng.standard_normal((base.n_vertices, 3))
    mesh = js.Mesh(v, base.faces, allow_degenerate=True) if noise else js.Mesh(v, base.faces)
    for mass in MASSES:
        C, M = js.laplacian(mesh, mass=mass)
        assert np.isfinite(np.asarray(C.diag)).all() and np.isfinite(np.asarray(C.offdiag)).all()
        assert np.isfinite(np.asarray(M.diag)).all() and (np.asarray(M.diag) >= 0).all()
        g = jax.grad(lambda x, k=mass: jnp.sum(js.laplacian(mesh.replace(vertices=x), mass=k)[0].offdiag ** 2))(
            mesh.vertices
        )
        assert np.isfinite(np.asarray(g)).all()


def test_degenerate_face_gets_zero_weight_and_finite_grad():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]])  # face 1 is collinear
    with pytest.warns(js.MeshWarning, match="face 1"):
        mesh = js.Mesh(v, np.array([[0, 1, 2], [0, 1, 3]]), allow_degenerate=True)
    C, M = js.laplacian(mesh, mass="voronoi")
    assert np.isfinite(np.asarray(C.todense())).all()
    assert float(M.diag[3]) == 0.0
    g = jax.grad(lambda x: jnp.sum(js.laplacian(mesh.replace(vertices=x))[0].offdiag ** 2))(mesh.vertices)
    assert np.isfinite(np.asarray(g)).all()


def test_one_compilation_per_topology():
    mesh = js.shapes.icosphere(2)
    traces = []

    @jax.jit
    def f(m):
        traces.append(1)
        C, M = js.laplacian(m)
        return jnp.sum(C.diag) + jnp.sum(M.diag)

    f(mesh)
    f(mesh.replace(vertices=mesh.vertices * 2.0))
    f(js.Mesh(np.asarray(mesh.vertices) + 0.01, mesh.faces))  # equal faces, new Mesh object
    assert len(traces) == 1


def test_float32_works():
    mesh = js.shapes.icosphere(2, dtype="float32")
    C, M = js.laplacian(mesh, mass="voronoi")
    assert C.dtype == jnp.float32 and M.dtype == jnp.float32
    C64, M64 = js.laplacian(js.shapes.icosphere(2), mass="voronoi")
    np.testing.assert_allclose(C.offdiag, C64.offdiag, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(M.diag, M64.diag, rtol=1e-4)


def test_boundary_neumann_spectrum():
    """Flat unit square with natural boundary: eigenvalues pi^2 (a^2 + b^2)."""
    mesh = js.shapes.square(24)
    C, M = js.laplacian(mesh, mass="fem")
    ev = scipy.linalg.eigh(np.asarray(C.todense()), np.asarray(M.todense()), eigvals_only=True)[:6]
    expected = np.pi**2 * np.array([0, 1, 1, 2, 4, 4])
    np.testing.assert_allclose(ev, expected, rtol=0.02, atol=1e-9)
