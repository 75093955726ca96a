"""The point-cloud Laplacian (Sharp & Crane 2020, section 5.7): agreement with robust_laplacian, invariance to
rigid motions and permutations, accuracy on sphere clouds, gradients for fixed neighbourhoods, bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg

import jaxspectral as js


def sphere_random(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).standard_normal((n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def sphere_fibonacci(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    t = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([r * np.cos(t), r * np.sin(t), z], axis=1)


def rotation(seed: int = 1) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def dense(S: js.SymmetricSparse) -> np.ndarray:
    return np.asarray(S.to_scipy().toarray(), np.float64)


def sphere_errors(C, M) -> np.ndarray:
    ev = scipy.sparse.linalg.eigsh(scipy.sparse.csc_matrix(C), 16, scipy.sparse.csc_matrix(M), sigma=-0.01)[0]
    ell = np.arange(4)
    exact = np.repeat(ell * (ell + 1), 2 * ell + 1)[:16]
    return np.abs(np.sort(ev) - exact)


# -- basic properties and robust_laplacian ---------------------------------------------------------------------------


def test_properties_and_robust_laplacian(oracle):
    """Same construction, different normal estimate and local triangulation: ours differs from robust_laplacian
    by their quirks (centre sum/(k+1), angular sweep); the spectra agree closely, the total masses nearly."""
    rl = oracle("robust_laplacian")
    p = sphere_random(600, seed=3)
    C, M = js.point_cloud_laplacian(p, n_neighbors=20)
    L, M_ref = rl.point_cloud_laplacian(p, n_neighbors=20)
    A = dense(C)
    assert np.allclose(A, A.T)
    np.testing.assert_allclose(A.sum(axis=1), 0.0, atol=1e-10 * np.abs(A).max())
    assert np.all(np.linalg.eigvalsh(A) > -1e-9 * np.abs(A).max())  # PSD
    assert np.all(np.asarray(M.diag) > 0)
    # the soup covers the sphere once: total mass near 4 pi (each triangle counted 3 times, divided by 3)
    assert abs(float(M.diag.sum()) - 4 * np.pi) < 0.05 * 4 * np.pi
    assert abs(float(M.diag.sum()) - M_ref.diagonal().sum()) < 0.01 * M_ref.diagonal().sum()
    # on this cloud the quirk of robust_laplacian (the cloud is centred at 0, so its normal error is small)
    # matters little: same sparsity up to a few entries, close spectra
    ours = scipy.sparse.linalg.eigsh(scipy.sparse.csc_matrix(A), 10, M.to_scipy().tocsc(), sigma=-0.01)[0]
    ref = scipy.sparse.linalg.eigsh(L.tocsc(), 10, M_ref.tocsc(), sigma=-0.01)[0]
    np.testing.assert_allclose(ours[1:], ref[1:], rtol=0.02)


def test_soup(oracle):
    p = sphere_random(400, seed=4)
    T = js.point_cloud_triangles(p, n_neighbors=12)
    assert T.dtype == np.int32 and T.shape[1] == 3
    assert np.all(np.diff(T[:, 0]) >= 0)  # fans by centre, in input order
    assert np.array_equal(np.unique(T[:, 0]), np.arange(400))  # every point has a fan
    # every triangle appears in the fans of at most its three corners
    _, counts = np.unique(np.sort(T, axis=1), axis=0, return_counts=True)
    assert counts.max() <= 3 and np.mean(counts == 3) > 0.5
    # a given soup or triangulation gives the same matrices
    C1, M1 = js.point_cloud_laplacian(p, n_neighbors=12)
    C2, M2 = js.point_cloud_laplacian(p, triangles=T)
    tri = js.point_cloud_triangulation(p, n_neighbors=12)
    C3, M3 = js.point_cloud_laplacian(p, triangulation=tri)
    cloud = js.PointCloud(p, n_neighbors=12)
    C4, M4 = cloud.laplacian()
    for C, M in ((C2, M2), (C3, M3), (C4, M4)):
        np.testing.assert_array_equal(dense(C), dense(C1))
        np.testing.assert_array_equal(np.asarray(M.diag), np.asarray(M1.diag))


# -- the mesh stage on the distinct triangles; threads -----------------------------------------------------------------


def test_copies_as_pillows_and_threads_change_nothing(monkeypatch):
    """The soup's repeated triangles are evaluated as pillows of the tufted cover (closed form) beside the cover
    of its distinct triangles: the same operator, flip for flip, as the cover of the whole soup (the fallback);
    the host thread count and block size change nothing at all."""
    from jaxspectral import _pointcloud as pc

    p = sphere_random(300, seed=14) * np.array([1.0, 0.8, 0.6])
    tri = js.point_cloud_triangulation(p, n_neighbors=12)
    flipped = tri._host_arrays["pillow_flipped"]
    assert 0 < flipped.sum() < flipped.size  # unflipped and flipped pillows both occur
    C, M = js.point_cloud_laplacian(p, triangulation=tri)
    stage = pc._mesh_stage
    monkeypatch.setattr(pc, "_mesh_stage", lambda *a: (stage(*a)[0], None))  # force the whole-soup cover
    ref = js.point_cloud_triangulation(p, n_neighbors=12)
    assert ref._meta[2] == 0 and ref.intrinsic.faces.shape[0] == 2 * ref.triangles.shape[0]
    assert ref.n_flips == tri.n_flips and ref.intrinsic.n_flips > tri.intrinsic.n_flips
    C_ref, M_ref = js.point_cloud_laplacian(p, triangulation=ref)
    np.testing.assert_array_equal(np.asarray(C.pattern.rows), np.asarray(C_ref.pattern.rows))
    np.testing.assert_array_equal(np.asarray(C.pattern.cols), np.asarray(C_ref.pattern.cols))
    A, A_ref = dense(C), dense(C_ref)
    assert np.abs(A - A_ref).max() <= 1e-12 * np.abs(A_ref).max()
    np.testing.assert_allclose(np.asarray(M.diag), np.asarray(M_ref.diag), rtol=1e-13)
    monkeypatch.setattr(pc, "_mesh_stage", stage)
    monkeypatch.setattr(pc, "FAN_BLOCK", 64)  # several blocks
    results = []
    for threads in (1, 2):
        monkeypatch.setattr(pc, "HOST_THREADS", threads)
        results.append((js.point_cloud_triangles(p, n_neighbors=12), js.point_cloud_triangulation(p, n_neighbors=12)))
    (t1, tri1), (t2, tri2) = results
    np.testing.assert_array_equal(t1, t2)
    np.testing.assert_array_equal(t1, tri.triangles)
    assert tri1 == tri2 == tri
    C2, M2 = js.point_cloud_laplacian(p, triangulation=tri2)
    np.testing.assert_array_equal(dense(C2), A)
    np.testing.assert_array_equal(np.asarray(M2.diag), np.asarray(M.diag))


# -- invariance ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cloud", ["random", "fibonacci"])
def test_rigid_and_permutation_invariance(cloud):
    p = sphere_random(800, seed=5) if cloud == "random" else sphere_fibonacci(800)
    p = p * np.array([1.0, 0.8, 1.2])  # an ellipsoid: not rotationally symmetric
    C, M = js.point_cloud_laplacian(p, n_neighbors=16)
    A, m = dense(C), np.asarray(M.diag)
    moved = p @ rotation().T + np.array([10.0, -5.0, 3.0])
    C2, M2 = js.point_cloud_laplacian(moved, n_neighbors=16)
    assert np.abs(dense(C2) - A).max() <= 1e-10 * np.abs(A).max()
    assert np.abs(np.asarray(M2.diag) - m).max() <= 1e-10 * m.max()
    perm = np.random.default_rng(6).permutation(p.shape[0])
    C3, M3 = js.point_cloud_laplacian(p[perm], n_neighbors=16)
    inv = np.argsort(perm)
    assert np.abs(dense(C3)[np.ix_(inv, inv)] - A).max() <= 1e-10 * np.abs(A).max()
    assert np.abs(np.asarray(M3.diag)[inv] - m).max() <= 1e-10 * m.max()


def test_quirk_of_robust_laplacian(oracle):
    """robust_laplacian's normal centre sum/(k+1) is not translation invariant (documented difference)."""
    rl = oracle("robust_laplacian")
    p = sphere_random(500, seed=7) * np.array([1.0, 0.7, 0.5])
    L1, _ = rl.point_cloud_laplacian(p, n_neighbors=16)
    L2, _ = rl.point_cloud_laplacian(p + np.array([10.0, -5.0, 3.0]), n_neighbors=16)
    assert abs(L1 - L2).max() > 1e-3 * abs(L1).max()


# -- accuracy on the sphere ------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("cloud", ["random", "fibonacci"])
def test_sphere_spectrum_beats_robust_laplacian(cloud, oracle):
    rl = oracle("robust_laplacian")
    p = sphere_random(2000, seed=0) if cloud == "random" else sphere_fibonacci(2000)
    C, M = js.point_cloud_laplacian(p)
    ours = sphere_errors(C.to_scipy(), M.to_scipy())
    L, M_ref = rl.point_cloud_laplacian(p)
    ref = sphere_errors(L, M_ref)
    # on the Fibonacci cloud the two operators coincide (to ~1e-15: the same fans), so the sums agree to the
    # eigensolver's rounding, which decides a plain <= either way
    assert ours.max() < 0.1 * 20 and ours.sum() <= ref.sum() * (1 + 1e-9) and ours.max() <= ref.max() * 1.001, (
        ours, ref)


# -- gradients -------------------------------------------------------------------------------------------------------


def test_gradient_matches_central_differences():
    p = jnp.asarray(sphere_random(150, seed=8) * np.array([1.0, 0.8, 0.6]))
    tri = js.point_cloud_triangulation(p, n_neighbors=10)
    assert tri.n_flips > 0
    x = jnp.asarray(np.sin(3 * np.asarray(p)[:, 0]) + np.cos(2 * np.asarray(p)[:, 1]))

    @jax.jit
    def loss(v):
        C, M = js.point_cloud_laplacian(v, triangulation=tri)
        return jnp.sum(C.offdiag ** 2) + C.quadratic_form(x) + jnp.sum(jnp.sqrt(M.diag))

    d = jnp.asarray(np.random.default_rng(9).standard_normal(p.shape))
    analytic = float(jnp.vdot(jax.grad(loss)(p), d))

    def central(t: float) -> float:
        return (float(loss(p + t * d)) - float(loss(p - t * d))) / (2 * t)

    h = 1e-5
    fd = (4 * central(h / 2) - central(h)) / 3
    assert abs(analytic - fd) <= 1e-6 * abs(analytic), (analytic, fd)
    # the PointCloud pytree: gradients with respect to its points leaf
    cloud = js.PointCloud(p, n_neighbors=10)
    g = jax.grad(lambda c: js.point_cloud_laplacian(c, triangulation=tri)[1].diag.sum())(cloud)
    assert isinstance(g, js.PointCloud) and np.all(np.isfinite(np.asarray(g.points)))


def test_float32():
    p = sphere_random(300, seed=10)
    C64, M64 = js.point_cloud_laplacian(p, n_neighbors=12)
    C32, M32 = js.point_cloud_laplacian(p.astype(np.float32), n_neighbors=12)
    assert C32.dtype == jnp.float32 and M32.dtype == jnp.float32
    np.testing.assert_allclose(dense(C32), dense(C64), atol=1e-4 * np.abs(dense(C64)).max())
    np.testing.assert_allclose(np.asarray(M32.diag), np.asarray(M64.diag), rtol=1e-4)


# -- bad input -------------------------------------------------------------------------------------------------------


def test_bad_input():
    p = sphere_random(100, seed=11)
    with pytest.raises(js.MeshError, match="at least 31 points"):
        js.point_cloud_laplacian(p[:20])
    with pytest.raises(ValueError, match="n_neighbors"):
        js.point_cloud_triangles(p, n_neighbors=1)
    q = p.copy()
    q[7] = np.nan
    with pytest.raises(js.MeshError, match="point 7 has a non-finite"):
        js.point_cloud_laplacian(q, n_neighbors=10)
    q = np.vstack([p, p[3:4]])
    with pytest.raises(js.MeshError, match=r"duplicate points.*\(3, 100\)"):
        js.point_cloud_laplacian(q, n_neighbors=10)
    with pytest.raises(js.MeshError, match="shape"):
        js.point_cloud_laplacian(p[:, :2])
    line = np.stack([np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)], axis=1)
    with pytest.raises(js.MeshError, match="lie in no local triangle"):
        js.point_cloud_laplacian(line, n_neighbors=8)
    tri = js.point_cloud_triangulation(p, n_neighbors=10)
    with pytest.raises(TypeError, match="traced"):
        jax.jit(lambda v: js.point_cloud_laplacian(v, n_neighbors=10)[0].diag)(jnp.asarray(p))
    with pytest.raises(js.MeshError, match="shape"):
        js.point_cloud_laplacian(p[:50], triangulation=tri)
    soup = js.point_cloud_triangles(p, n_neighbors=10).copy()
    soup[5, 1] = 100
    with pytest.raises(js.MeshError, match=r"outside \[0, 100\).*triangle 5 ="):
        js.point_cloud_laplacian(p, triangles=soup)
    soup[5, 1] = soup[5, 0]
    with pytest.raises(js.MeshError, match="repeat a vertex.*triangle 5 ="):
        js.point_cloud_triangulation(p, triangles=soup)


def test_planar_and_collinear_neighbourhoods():
    """A flat grid (every neighbourhood planar: the ideal case) gives the area as total mass; a cloud with a
    collinear tail: those points get no fan of their own but lie in their neighbours' fans, or raise."""
    g = np.stack(np.meshgrid(np.linspace(0, 1, 12), np.linspace(0, 1, 12)), -1).reshape(-1, 2)
    g = g + 1e-3 * np.random.default_rng(12).standard_normal(g.shape)  # generic: no cocircular ties
    p = np.column_stack([g, np.zeros(len(g))])
    C, M = js.point_cloud_laplacian(p, n_neighbors=8)
    hull = scipy.spatial.ConvexHull(g).volume
    assert abs(float(M.diag.sum()) - hull) < 0.05 * hull
    tail = np.column_stack([np.linspace(1.05, 1.5, 6), np.full(6, 0.5), np.zeros(6)])
    with pytest.raises(js.MeshError, match="lie in no local triangle"):
        js.point_cloud_laplacian(np.vstack([p, tail]), n_neighbors=3)


def test_pointcloud_type():
    p = sphere_random(120, seed=13)
    cloud = js.PointCloud(p, n_neighbors=10)
    assert cloud.n_points == 120 and "PointCloud" in repr(cloud)
    leaves, treedef = jax.tree_util.tree_flatten(cloud)
    assert len(leaves) == 1
    moved = cloud.replace(points=jnp.asarray(p) * 1.1)
    np.testing.assert_array_equal(moved.triangles, cloud.triangles)
    C, M = js.point_cloud_laplacian(moved)
    np.testing.assert_allclose(float(M.diag.sum()), 1.21 * float(cloud.laplacian()[1].diag.sum()), rtol=1e-10)
    with pytest.raises(AttributeError):
        cloud.points = p
    with pytest.raises(js.MeshError):
        cloud.replace(points=p[:10])
