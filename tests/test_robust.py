"""The intrinsic Delaunay and robust (tufted-cover) Laplacians: equality with libigl and robust_laplacian,
differentiability through the replayed flips, what happens when the Delaunay combinatorics change, bad input."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse

import jaxspectral as js
from jaxspectral._robust import _CACHE, _intrinsic_values, intrinsic_triangulation

from ._meshes import book

# -- meshes built here -----------------------------------------------------------------------------------------------


def quiet_mesh(v, f) -> js.Mesh:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", js.MeshWarning)
        return js.Mesh(np.asarray(v, np.float64), np.asarray(f))


def obtuse_fan() -> tuple[np.ndarray, np.ndarray]:
    """Five obtuse triangles on one edge, apexes at different distances and angles, mixed orientations: every
    pair glued in the tufted cover flips, so the result depends on the angular gluing order."""
    r = [0.3, 0.5, 0.2, 0.7, 0.4]
    th = [0.0, 2.5, 1.0, 4.0, 5.5]
    v = [[0, 0, -1.0], [0, 0, 1.0]] + [[ri * np.cos(t), ri * np.sin(t), 0.1 * i] for i, (ri, t) in
                                       enumerate(zip(r, th, strict=True))]
    f = [[0, 1, 2 + i] if i % 2 == 0 else [1, 0, 2 + i] for i in range(len(r))]
    return np.array(v), np.array(f)


def duplicated_face() -> tuple[np.ndarray, np.ndarray]:
    s = js.shapes.icosphere(2)
    f = np.asarray(s.faces)
    v = np.asarray(s.vertices) * np.array([1.0, 0.6, 1.3])  # an ellipsoid: obtuse faces, flips
    return v, np.vstack([f, f[7][::-1], f[20]])


NONMANIFOLD = {
    "book3": lambda: book(3),
    "book5-noisy": lambda: book(5, 3, noise=0.05, seed=5),
    "obtuse-fan": obtuse_fan,
    "duplicated-face": duplicated_face,
}


def to_dense(S: js.SymmetricSparse) -> np.ndarray:
    return np.asarray(S.to_scipy().toarray(), dtype=np.float64)


def assert_stiffness_equal(C: js.SymmetricSparse, L_ref) -> None:
    """Entrywise rtol 1e-10 plus an absolute 1e-6 of the largest weight (flips stop at a weight of -1e-6);
    sparse, over the union of the patterns."""
    ref = scipy.sparse.csr_matrix(L_ref, dtype=np.float64)
    scale = abs(ref).max()
    excess = abs(C.to_scipy().astype(np.float64) - ref) - 1e-10 * abs(ref)
    assert excess.max() <= 1e-6 * scale, (excess.max(), scale)


# -- equality with robust_laplacian and libigl ---------------------------------------------------------------------


@pytest.mark.parametrize("factor", [0.0, 1e-5])
@pytest.mark.parametrize("name", ["cat", "lion"])
def test_robust_equals_robust_laplacian(name, factor, request, oracle):
    rl = oracle("robust_laplacian")
    mesh = request.getfixturevalue(name)
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    L, M_ref = rl.mesh_laplacian(v, f, mollify_factor=factor)
    C, M = js.laplacian(mesh, kind="robust", mollify_factor=factor)
    assert_stiffness_equal(C, L)
    # generic meshes: the Delaunay triangulation is unique, so the mass is too
    np.testing.assert_allclose(np.asarray(M.diag), M_ref.diagonal(), rtol=1e-10, atol=1e-14)
    assert abs(float(M.diag.sum()) - M_ref.diagonal().sum()) <= 1e-12 * M_ref.diagonal().sum()
    np.testing.assert_allclose(np.asarray(C @ jnp.ones(mesh.n_vertices)), 0.0, atol=1e-9 * np.abs(L).max())


@pytest.mark.parametrize("name", list(NONMANIFOLD))
def test_robust_equals_robust_laplacian_nonmanifold(name, oracle):
    rl = oracle("robust_laplacian")
    v, f = NONMANIFOLD[name]()
    with pytest.warns(js.MeshWarning):
        mesh = js.Mesh(v, f)
    for factor in (0.0, 1e-5):
        L, M_ref = rl.mesh_laplacian(v, f, mollify_factor=factor)
        C, M = js.laplacian(mesh, kind="robust", mollify_factor=factor)
        assert_stiffness_equal(C, L)
        assert abs(float(M.diag.sum()) - M_ref.diagonal().sum()) <= 1e-12 * M_ref.diagonal().sum()
        np.testing.assert_allclose(np.asarray(M.diag), M_ref.diagonal(), rtol=1e-10, atol=1e-14)


def test_unreferenced_vertex(oracle):
    """An unreferenced vertex gets a zero row and zero mass (as for the cotangent Laplacian); robust_laplacian
    puts 1 on its stiffness diagonal and 1e-3 of the smallest mass there. Everything else is equal."""
    rl = oracle("robust_laplacian")
    v, f = duplicated_face()
    v = np.vstack([v, [[3.0, 3.0, 3.0]]])
    with pytest.warns(js.MeshWarning):
        mesh = js.Mesh(v, f)
    L, M_ref = rl.mesh_laplacian(v, f)
    C, M = js.laplacian(mesh, kind="robust")
    last = v.shape[0] - 1
    assert float(C.diag[last]) == 0.0 and float(M.diag[last]) == 0.0
    assert_stiffness_equal(C, _drop_last(L))
    np.testing.assert_allclose(np.asarray(M.diag)[:last], M_ref.diagonal()[:last], rtol=1e-10)


def _drop_last(L) -> scipy.sparse.csr_matrix:
    L = scipy.sparse.lil_matrix(L)
    L[L.shape[0] - 1, L.shape[0] - 1] = 0.0
    return L.tocsr()


def test_gluing_order_matters_on_the_fan(oracle, monkeypatch):
    """On the obtuse fan the cover's gluing order changes the Laplacian: a scrambled order does not match
    robust_laplacian (so the equality above does test the angular order), a mirrored one does."""
    import jaxspectral._robust as robust

    rl = oracle("robust_laplacian")
    v, f = obtuse_fan()
    mesh = quiet_mesh(v, f)
    L = rl.mesh_laplacian(v, f, mollify_factor=0.0)[0].toarray()
    angles = robust._edge_angles
    for order, equal in ((lambda a: a[[3, 0, 4, 1, 2]], False), (lambda a: -a, True)):
        _CACHE.clear()
        monkeypatch.setattr(robust, "_edge_angles", lambda *args, order=order: order(angles(*args)))
        C, _ = js.laplacian(mesh, kind="robust", mollify_factor=0.0)
        assert np.allclose(to_dense(C), L, rtol=0, atol=1e-9) == equal
    _CACHE.clear()


@pytest.mark.parametrize("name", ["cat", "lion"])
def test_intrinsic_delaunay_equals_libigl(name, request, oracle):
    igl = oracle("igl")
    mesh = request.getfixturevalue(name)
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    L, l_int, f_int = igl.intrinsic_delaunay_cotmatrix(v, f)
    C, M = js.laplacian(mesh, kind="intrinsic_delaunay")
    assert_stiffness_equal(C, -L)
    M_ref = igl.massmatrix_intrinsic(l_int, f_int, igl.MASSMATRIX_TYPE_BARYCENTRIC)
    np.testing.assert_allclose(np.asarray(M.diag), M_ref.diagonal(), rtol=1e-10, atol=1e-14)
    _, Mv = js.laplacian(mesh, kind="intrinsic_delaunay", mass="voronoi")
    Mv_ref = igl.massmatrix_intrinsic(l_int, f_int, igl.MASSMATRIX_TYPE_VORONOI)
    np.testing.assert_allclose(np.asarray(Mv.diag), Mv_ref.diagonal(), rtol=1e-9, atol=1e-14)


def test_intrinsic_delaunay_with_boundary(oracle):
    """Boundary edges are never flipped (libigl's rule); obtuse boundary triangles stay."""
    igl = oracle("igl")
    sq = js.shapes.square(6)
    v = np.asarray(sq.vertices).copy()
    v[:, :2] += 0.03 * np.random.default_rng(1).standard_normal((v.shape[0], 2))
    v[:, 2] = 0.2 * np.sin(3 * v[:, 0])
    f = np.asarray(sq.faces)
    mesh = js.Mesh(v, f)
    L, _, _ = igl.intrinsic_delaunay_cotmatrix(v, f)
    C, M = js.laplacian(mesh, kind="intrinsic_delaunay")
    assert_stiffness_equal(C, -L)
    assert intrinsic_triangulation(mesh, "intrinsic_delaunay").n_flips > 0
    np.testing.assert_allclose(float(M.diag.sum()), float(mesh.total_area), rtol=1e-12)


@pytest.mark.parametrize("mass", ["lumped", "voronoi", "fem"])
def test_mass_types_and_properties(mass, cat):
    """Every mass type sums to the cover's (mollified) area; the stiffness is symmetric with zero row sums and
    PSD on a few random vectors; the pattern holds the intrinsic edges."""
    C, M = js.laplacian(cat, kind="robust", mass=mass)
    _, M_lumped = js.laplacian(cat, kind="robust")
    total = float(M.to_scipy().sum())
    np.testing.assert_allclose(total, float(M_lumped.diag.sum()), rtol=1e-12)
    np.testing.assert_allclose(total, float(cat.total_area), rtol=1e-4)  # mollification adds a little area
    x = np.random.default_rng(0).standard_normal((cat.n_vertices, 4))
    assert np.all(np.einsum("ij,ij->j", x, np.asarray(C @ jnp.asarray(x))) > 0)
    np.testing.assert_allclose(np.asarray(C @ jnp.ones(cat.n_vertices)), 0.0, atol=1e-9)


def test_float32(cat, oracle):
    rl = oracle("robust_laplacian")
    mesh32 = js.Mesh(np.asarray(cat.vertices), np.asarray(cat.faces), dtype=jnp.float32)
    C, M = js.laplacian(mesh32, kind="robust")
    assert C.dtype == jnp.float32 and M.dtype == jnp.float32
    L, M_ref = rl.mesh_laplacian(np.asarray(cat.vertices, np.float64), np.asarray(cat.faces))
    # float32 round-off of near-degenerate faces, as for the cotangent Laplacian of this scan (6e-4 vs libigl)
    assert abs(C.to_scipy().astype(np.float64) - L).max() <= 1e-3 * abs(L).max()
    np.testing.assert_allclose(np.asarray(M.diag), M_ref.diagonal(), rtol=1e-4)


def test_spectrum_kind(oracle):
    """``spectrum(kind="robust")`` of a non-manifold mesh: robust_laplacian's eigenvalues (dense reference)."""
    import scipy.linalg

    rl = oracle("robust_laplacian")
    v, f = book(5, 3, noise=0.05, seed=5)
    mesh = quiet_mesh(v, f)
    L, M_ref = rl.mesh_laplacian(v, f)
    ref = scipy.linalg.eigh(L.toarray(), M_ref.toarray(), eigvals_only=True)[:6]
    evals, _ = js.spectrum(mesh, 6, kind="robust", method="dense")
    np.testing.assert_allclose(np.asarray(evals), ref, rtol=1e-9, atol=1e-9)


def test_cli_laplacian(tmp_path, capsys):
    from jaxspectral._cli import main

    v, f = book(3, 3, noise=0.03)
    path = tmp_path / "book.off"
    with open(path, "w") as fh:
        fh.write(f"OFF\n{len(v)} {len(f)} 0\n")
        np.savetxt(fh, v, fmt="%.17g")
        np.savetxt(fh, np.hstack([np.full((len(f), 1), 3), f]), fmt="%d")
    out = tmp_path / "evals.txt"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", js.MeshWarning)
        assert main(["spectrum", str(path), "-k", "4", "--laplacian", "robust", "--out", str(out)]) == 0
    assert "laplacian=robust" in capsys.readouterr().out
    ref, _ = js.spectrum(quiet_mesh(v, f), 4, kind="robust", method="dense")
    np.testing.assert_allclose(np.loadtxt(out), np.asarray(ref), rtol=1e-8, atol=1e-10)


# -- gradients through the replayed flips --------------------------------------------------------------------------


def _directional_check(mesh: js.Mesh, loss, h: float = 1e-5, seed: int = 0, rtol: float = 1e-6) -> None:
    """``grad(loss) . d`` against central differences, Richardson-extrapolated (O(h^4): the scans' near-degenerate
    faces make plain differences at h = 1e-5 off by percents, for the cotangent Laplacian as well)."""
    v0 = mesh.vertices
    d = jnp.asarray(np.random.default_rng(seed).standard_normal(v0.shape))
    g = jax.grad(loss)(v0)
    analytic = float(jnp.vdot(g, d))

    def central(t: float) -> float:
        return (float(loss(v0 + t * d)) - float(loss(v0 - t * d))) / (2 * t)

    fd = (4 * central(h / 2) - central(h)) / 3
    assert abs(analytic - fd) <= rtol * abs(analytic), (analytic, fd)


def _matrix_loss(mesh: js.Mesh, tri: js.IntrinsicTriangulation, mass: str = "lumped"):
    v = np.asarray(mesh.vertices)
    x = jnp.asarray(np.sin(40 * v[:, 0]) + np.cos(30 * v[:, 1]))  # a smooth function

    @jax.jit
    def loss(v):
        C, M = js.laplacian(mesh.replace(vertices=v), kind="robust", mass=mass,
                            mollify_factor=tri.mollify_factor, triangulation=tri)
        return jnp.sum(C.offdiag ** 2) * 1e-3 + C.quadratic_form(x) * 1e-2 + jnp.sum(jnp.sqrt(M.diag))

    return loss


def test_gradient_of_matrices_cat(cat):
    tri = js.intrinsic_triangulation(cat)
    assert tri.n_flips > 5000  # the cat's 3,873 negative weights: many flips
    _directional_check(cat, _matrix_loss(cat, tri), h=1e-7)


@pytest.mark.parametrize("mass", ["voronoi", "fem"])
def test_gradient_of_matrices_nonmanifold(mass):
    v, f = book(5, 3, noise=0.05, seed=5)
    mesh = quiet_mesh(v, f)
    tri = js.intrinsic_triangulation(mesh)
    assert tri.n_flips > 0
    _directional_check(mesh, _matrix_loss(mesh, tri, mass))


def _spectrum_loss(mesh: js.Mesh, tri: js.IntrinsicTriangulation, method: str):
    evals, _ = js.spectrum(mesh, 16, kind="robust", triangulation=tri, method=method)
    k = js.complete_cluster_k(evals, 8)
    w = jnp.linspace(1.0, 2.0, k)

    def loss(v):
        lam, phi = js.spectrum(mesh.replace(vertices=v), k, kind="robust", triangulation=tri, method=method)
        return jnp.sum(w * lam) + jnp.sum(phi[:, 1] ** 4)

    return loss


def test_gradient_of_spectrum_nonmanifold():
    v, f = book(5, 3, noise=0.05, seed=5)
    mesh = quiet_mesh(v, f)
    tri = js.intrinsic_triangulation(mesh)
    _directional_check(mesh, _spectrum_loss(mesh, tri, "dense"))


@pytest.mark.slow
def test_gradient_of_spectrum_cat(cat):
    tri = js.intrinsic_triangulation(cat)
    _directional_check(cat, _spectrum_loss(cat, tri, "shift_invert"), h=1e-7)


def test_mollification_gradient():
    """A mesh with a zero-area face (collinear vertices): the mollification shift depends on the positions and
    its gradient flows (finite, matching central differences)."""
    sq = js.shapes.square(3)
    v = np.asarray(sq.vertices).copy()
    v[:, 2] = 0.1 * v[:, 0] * v[:, 1]
    f = np.asarray(sq.faces)
    v = np.vstack([v, [[0.5, -0.2, 0.0], [0.5, -0.4, 0.0], [0.5, -0.6, 0.0]]])
    f = np.vstack([f, [[16, 17, 18]]])
    with pytest.warns(js.MeshWarning):
        mesh = js.Mesh(v, f)
    tri = js.intrinsic_triangulation(mesh, mollify_factor=1e-3)
    loss = _matrix_loss(mesh, tri)
    assert np.all(np.isfinite(np.asarray(jax.grad(loss)(mesh.vertices))))
    _directional_check(mesh, loss)


# -- flips, caching and changing combinatorics ------------------------------------------------------------------


def test_jit_cache_and_triangulation_reuse(lion):
    tri = js.intrinsic_triangulation(lion)
    assert js.intrinsic_triangulation(lion) is tri  # cached per positions
    f = jax.jit(lambda v: js.laplacian(lion.replace(vertices=v), kind="robust", triangulation=tri)[0].diag)
    f(lion.vertices)
    # one eager call first: the jitted replay's own cache counts eager calls only (inside f it is inlined), and
    # whether an earlier test already made that entry depends on the test order
    js.laplacian(lion.replace(vertices=lion.vertices * 1.02), kind="robust", triangulation=tri)
    before = _intrinsic_values._cache_size()
    f(lion.vertices * 1.01)
    js.laplacian(lion.replace(vertices=lion.vertices * 1.03), kind="robust", triangulation=tri)
    assert _intrinsic_values._cache_size() == before
    # cotangent weights are scale invariant (the mollification scales with the mesh)
    np.testing.assert_allclose(np.asarray(f(lion.vertices * 2.0)), np.asarray(f(lion.vertices)), rtol=1e-10)


def test_changed_combinatorics():
    """After a step that changes the Delaunay combinatorics the replayed flips give a valid Laplacian of an
    intrinsic triangulation of the new surface (zero row sums, the same total mass as the Delaunay one) but not
    the Delaunay one: the triangulation reports violations, a recomputed one has none. After a larger step some
    replayed flips cross non-convex quads: then even the metric is off (the total mass differs), which
    ``invalid_flips`` reports."""
    v, f = duplicated_face()
    mesh = quiet_mesh(v, f)
    tri = js.intrinsic_triangulation(mesh)
    assert tri.delaunay_violations(mesh.vertices) == 0 and tri.invalid_flips(mesh.vertices) == 0
    d = jnp.asarray(np.random.default_rng(2).standard_normal(v.shape))
    moved = mesh.replace(vertices=mesh.vertices + 0.01 * d)
    assert tri.delaunay_violations(moved.vertices) > 0 and tri.invalid_flips(moved.vertices) == 0
    C_old, M_old = js.laplacian(moved, kind="robust", triangulation=tri)
    C_new, M_new = js.laplacian(moved, kind="robust")  # outside jit: recomputed from the new positions
    assert js.intrinsic_triangulation(moved).delaunay_violations(moved.vertices) == 0
    np.testing.assert_allclose(np.asarray(C_old @ jnp.ones(mesh.n_vertices)), 0.0, atol=1e-10)
    np.testing.assert_allclose(float(M_old.diag.sum()), float(M_new.diag.sum()), rtol=1e-12)
    assert abs(C_old.to_scipy() - C_new.to_scipy()).max() > 1e-2
    far = mesh.replace(vertices=mesh.vertices + 0.08 * d)
    assert tri.invalid_flips(far.vertices) > 0
    _, M_far = js.laplacian(far, kind="robust", triangulation=tri)
    _, M_far_new = js.laplacian(far, kind="robust")
    assert abs(float(M_far.diag.sum()) - float(M_far_new.diag.sum())) > 1e-4


# -- bad input -------------------------------------------------------------------------------------------------------


def test_bad_input(cat):
    with pytest.raises(ValueError, match="unknown Laplacian kind"):
        js.laplacian(cat, kind="tufted")
    with pytest.raises(ValueError, match="mollify_factor must be"):
        js.laplacian(cat, kind="robust", mollify_factor=-1.0)
    with pytest.raises(ValueError, match="mollify_factor must be"):
        js.intrinsic_triangulation(cat, mollify_factor=float("nan"))
    with pytest.raises(ValueError, match="unknown mass type"):
        js.laplacian(cat, kind="robust", mass="barycentric")
    with pytest.raises(ValueError, match="unknown intrinsic Laplacian kind"):
        js.intrinsic_triangulation(cat, kind="cotan")
    tri = js.intrinsic_triangulation(cat)
    with pytest.raises(ValueError, match="not 'cotan'"):
        js.laplacian(cat, triangulation=tri)
    with pytest.raises(ValueError, match="was built for kind='robust'"):
        js.laplacian(cat, kind="intrinsic_delaunay", triangulation=tri)
    with pytest.raises(ValueError, match="was built for kind='robust', mollify_factor=1e-05"):
        js.laplacian(cat, kind="robust", mollify_factor=0.0, triangulation=tri)
    with pytest.raises(TypeError, match="must be an IntrinsicTriangulation"):
        js.laplacian(cat, kind="robust", triangulation="flips")
    other = js.shapes.icosphere(1)
    with pytest.raises(js.MeshError, match="other faces"):
        js.laplacian(other, kind="robust", triangulation=tri)
    with pytest.raises(TypeError, match="traced value"):
        jax.jit(lambda v: js.laplacian(cat.replace(vertices=v), kind="robust")[0].diag)(cat.vertices)
    with pytest.raises(TypeError, match="traced value"):
        jax.grad(lambda v: js.laplacian(cat.replace(vertices=v), kind="robust")[1].diag.sum())(cat.vertices)


def test_intrinsic_delaunay_needs_a_manifold():
    v, f = book(3)
    mesh = quiet_mesh(v, f)
    with pytest.raises(js.MeshError, match="intrinsic_delaunay.*non-manifold"):
        js.laplacian(mesh, kind="intrinsic_delaunay")
    C, _ = js.laplacian(mesh, kind="robust")  # the robust one is defined
    assert np.all(np.isfinite(np.asarray(C.offdiag)))
