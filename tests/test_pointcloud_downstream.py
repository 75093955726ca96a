"""Point clouds downstream of their Laplacian: point files, spectra and their gradients, descriptors, functional
maps (mesh-cloud, cloud-cloud, meshes with any Laplacian kind), geodesics (a clear error), batches, the CLI, and
the real-data checks on the cat's and lion's vertex clouds."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse.linalg
import trimesh

import jaxspectral as js
from jaxspectral import load_point_cloud
from jaxspectral._cli import _bumpy_pair, main
from jaxspectral._pointcloud import oriented_point_cloud_triangles
from jaxspectral._spectra import shape_laplacian


def sphere_random(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).standard_normal((n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def ellipsoid_cloud():
    return js.PointCloud(sphere_random(200, seed=1) * np.array([1.0, 0.8, 0.6]), n_neighbors=10)


# -- point files -----------------------------------------------------------------------------------------------------


def test_load_point_files(tmp_path):
    p = sphere_random(120, seed=2)
    xyz = tmp_path / "c.xyz"  # extra columns (normals) and comments are ignored
    with open(xyz, "w") as fh:
        fh.write("# a scan\n\n")
        np.savetxt(fh, np.hstack([p, p]), fmt="%.17g")
    pts = tmp_path / "c.pts"  # a first line with the point count; commas allowed
    with open(pts, "w") as fh:
        fh.write(f"{len(p)}\n")
        np.savetxt(fh, p, fmt="%.17g", delimiter=",")
    ply = tmp_path / "c.ply"
    trimesh.PointCloud(p).export(ply)
    off = tmp_path / "c.off"
    with open(off, "w") as fh:
        fh.write(f"OFF\n{len(p)} 0 0\n")
        np.savetxt(fh, p, fmt="%.17g")
    for path, atol in ((xyz, 0.0), (pts, 0.0), (ply, 1e-7), (off, 0.0)):  # trimesh writes float32 PLY
        cloud = load_point_cloud(path, n_neighbors=10)
        assert isinstance(cloud, js.PointCloud) and cloud.n_points == 120 and cloud.n_neighbors == 10
        np.testing.assert_allclose(np.asarray(cloud.points), p, atol=atol, rtol=0)
    mesh_file = tmp_path / "m.off"  # a mesh file: its vertices, in file order
    js.save_mesh(js.shapes.icosphere(1), mesh_file)
    np.testing.assert_allclose(np.asarray(load_point_cloud(mesh_file, 10).points),
                               np.asarray(js.shapes.icosphere(1).vertices), atol=1e-12)
    # load_mesh on a face-less file points to load_point_cloud
    for path in (xyz, ply, off):
        with pytest.raises(js.MeshError, match="load_point_cloud"):
            js.load_mesh(path)


def test_load_point_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no point file"):
        load_point_cloud(tmp_path / "missing.xyz")
    bad = tmp_path / "bad.xyz"
    bad.write_text("0 0 0\n1 0\n")
    with pytest.raises(js.MeshError, match=r"bad.xyz', line 2: expected at least 3 coordinates"):
        load_point_cloud(bad)
    bad.write_text("0 0 0\n1 x 0\n")
    with pytest.raises(js.MeshError, match="line 2: not a number"):
        load_point_cloud(bad)
    count = tmp_path / "count.pts"
    count.write_text("5\n0 0 0\n1 0 0\n")
    with pytest.raises(js.MeshError, match="announces 5 points but 2 follow"):
        load_point_cloud(count)
    empty = tmp_path / "empty.xyz"
    empty.write_text("# nothing\n")
    with pytest.raises(js.MeshError, match="holds no points"):
        load_point_cloud(empty)
    few = tmp_path / "few.xyz"
    np.savetxt(few, sphere_random(20))
    with pytest.raises(js.MeshError, match="at least 31 points"):
        load_point_cloud(few)


# -- spectra, gradients, descriptors ---------------------------------------------------------------------------------


def test_spectrum_of_a_cloud(ellipsoid_cloud):
    cloud = ellipsoid_cloud
    evals, evecs = js.spectrum(cloud, 8, method="dense", triangulation=cloud.triangulation())
    C, M = js.point_cloud_laplacian(cloud)
    ref = np.sort(scipy.linalg.eigh(C.to_scipy().toarray(), np.diag(np.asarray(M.diag)), eigvals_only=True))[:8]
    np.testing.assert_allclose(np.asarray(evals), ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(np.asarray(evecs.T @ (M.diag[:, None] * evecs)), np.eye(8), atol=1e-9)
    assert np.asarray(evals)[0] < 1e-9 < np.asarray(evals)[1]
    # descriptors work on the cloud's eigenpairs
    h = js.hks(evals, evecs, jnp.asarray([0.01, 0.1]))
    w = js.wks(evals, evecs, *js.wks_energies(evals, 6))
    assert h.shape == (200, 2) and w.shape == (200, 6)
    assert np.all(np.asarray(h) > 0) and np.all(np.isfinite(np.asarray(w)))
    # the point-cloud Laplacian only
    with pytest.raises(ValueError, match="needs faces"):
        js.spectrum(cloud, 4, kind="intrinsic_delaunay")
    with pytest.raises(ValueError, match="lumped"):
        js.spectrum(cloud, 4, mass="voronoi")
    mesh = js.shapes.icosphere(1)
    with pytest.raises(TypeError, match="PointCloudTriangulation belongs to a PointCloud"):
        js.spectrum(mesh, 4, kind="robust", triangulation=cloud.triangulation())
    with pytest.raises(TypeError, match="takes a PointCloudTriangulation"):
        shape_laplacian(cloud, triangulation=js.intrinsic_triangulation(mesh))


@pytest.mark.slow  # the point-cloud Laplacian's own gradient is checked in test_pointcloud.py (default suite)
def test_spectrum_gradient_of_a_cloud(ellipsoid_cloud):
    """d(sum of eigenvalues 1..3) / d(points) through the point-cloud Laplacian and eigsh's VJP, for the fixed
    soup and flips, against central differences."""
    cloud = ellipsoid_cloud
    tri = cloud.triangulation()

    @jax.jit
    def loss(x):
        lam, _ = js.spectrum(cloud.replace(points=x), 8, method="dense", triangulation=tri)
        return jnp.sum(lam[1:4]) + 0.1 * lam[4]

    x0 = cloud.points
    g = jax.jit(jax.grad(loss))(x0)
    d = jnp.asarray(np.random.default_rng(3).standard_normal(x0.shape))
    h = 1e-6
    fd = (loss(x0 + h * d) - loss(x0 - h * d)) / (2 * h)
    np.testing.assert_allclose(float(jnp.vdot(g, d)), float(fd), rtol=1e-6)
    with pytest.raises(TypeError, match="traced"):
        jax.grad(lambda x: js.spectrum(cloud.replace(points=x), 3, method="dense")[0].sum())(x0)


# -- functional maps -------------------------------------------------------------------------------------------------


MATCH = dict(k=10, k_final=16, k_descr=30, n_descr=20)


@pytest.fixture(scope="module")
def bumpy():
    """Two samplings of one bumpy sphere, the ground truth, 4 landmarks, and the mesh -> mesh (cotangent) map's
    geodesic error."""
    m1, m2, gt = _bumpy_pair(2, 3)
    lm = np.array([[gt[y], y] for y in np.linspace(0, m2.n_vertices - 1, 4).astype(int)])
    base = js.match(m1, m2, landmarks=lm, **MATCH)
    return m1, m2, gt, lm, js.geodesic_error(m1, base.p2p_21, gt)


def test_match_mesh_and_cloud(bumpy):
    """mesh -> cloud and cloud -> cloud on two samplings of one bumpy sphere (mesh 2 given by its vertices):
    the orientation term uses the cloud's oriented soup (no warning), and the maps stay near the mesh -> mesh one;
    both engines agree."""
    m1, m2, gt, lm, e_mesh = bumpy
    c1, c2 = (js.PointCloud(np.asarray(m.vertices), n_neighbors=12) for m in (m1, m2))
    with warnings.catch_warnings():
        warnings.simplefilter("error", js.MeshWarning)
        res = js.match(m1, c2, landmarks=lm, **MATCH)
        res_cc = js.match(c1, c2, landmarks=lm, **MATCH)
    assert res.p2p_21.shape == (m2.n_vertices,) and res.evecs2.shape[0] == m2.n_vertices
    e_cloud = js.geodesic_error(m1, res.p2p_21, gt)
    e_cc = js.geodesic_error(m1, res_cc.p2p_21, gt)
    assert e_cloud <= 1.5 * e_mesh + 0.01 and e_cc <= 1.5 * e_mesh + 0.01, (e_mesh, e_cloud, e_cc)


@pytest.mark.slow
def test_match_mesh_and_cloud_jax_engine(bumpy):
    """The JAX engine (orientation operators of the soup in the per-face form) gives the NumPy engine's map."""
    m1, m2, gt, lm, _ = bumpy
    c2 = js.PointCloud(np.asarray(m2.vertices), n_neighbors=12)
    res = js.match(m1, c2, landmarks=lm, engine="numpy", **MATCH)
    res_jax = js.match(m1, c2, landmarks=lm, engine="jax", **MATCH)
    assert np.mean(np.asarray(res_jax.p2p_21) == np.asarray(res.p2p_21)) > 0.97
    np.testing.assert_allclose(np.asarray(res_jax.evals2), np.asarray(res.evals2), rtol=1e-7, atol=1e-9)


def test_match_laplacian_kinds_and_errors(bumpy):
    m1, m2, gt, lm, e_cotan = bumpy
    e = {"cotan": e_cotan}
    for kind in ("intrinsic_delaunay", "robust"):
        res = js.match(m1, m2, landmarks=lm, laplacian_kind=kind, **MATCH)
        e[kind] = js.geodesic_error(m1, res.p2p_21, gt)
    # clean, well-shaped meshes: the three Laplacians nearly agree, and so do the maps
    assert max(e.values()) <= 1.5 * min(e.values()) + 0.01, e
    # the basis of mesh 1 is that of laplacian(kind="robust") (the last match above), at unit area
    C, M = js.laplacian(m1, kind="robust")
    w = scipy.sparse.linalg.eigsh(C.to_scipy().tocsc(), 6, (M.to_scipy() / float(M.diag.sum())).tocsc(),
                                  sigma=-0.01)[0]
    np.testing.assert_allclose(np.asarray(res.evals1)[1:6], np.sort(w)[1:6], rtol=1e-7)
    cloud = js.PointCloud(np.asarray(m2.vertices), n_neighbors=12)
    with pytest.raises(ValueError, match="unknown laplacian_kind"):
        js.match(m1, m2, laplacian_kind="cot", **MATCH)
    with pytest.raises(TypeError, match="Mesh or a PointCloud"):
        js.match(m1, np.asarray(m2.vertices), **MATCH)
    with pytest.raises(ValueError, match="out of range for mesh2"):
        js.match(m1, cloud, landmarks=[[0, m2.n_vertices]], **MATCH)


def test_oriented_soup():
    """On a sphere cloud every oriented soup triangle faces outwards, whatever the input's fan orientations."""
    p = sphere_random(500, seed=4) * np.array([1.0, 0.7, 1.3])
    cloud = js.PointCloud(p, n_neighbors=12)
    T = oriented_point_cloud_triangles(p, cloud.triangles)
    assert T.shape == cloud.triangles.shape and T.dtype == np.int32
    np.testing.assert_array_equal(np.sort(T, axis=1), np.sort(cloud.triangles, axis=1))
    normal = np.cross(p[T[:, 1]] - p[T[:, 0]], p[T[:, 2]] - p[T[:, 0]])
    assert np.all(np.sum(normal * p[T].mean(axis=1), axis=1) > 0)
    T2 = oriented_point_cloud_triangles(-p, cloud.triangles)  # mirrored: still outwards
    normal2 = np.cross(-p[T2[:, 1]] + p[T2[:, 0]], -p[T2[:, 2]] + p[T2[:, 0]])
    assert np.all(np.sum(normal2 * -p[T2].mean(axis=1), axis=1) > 0)


# -- geodesics -------------------------------------------------------------------------------------------------------


def test_geodesics_need_a_mesh(ellipsoid_cloud):
    with pytest.raises(js.MeshError, match="needs a triangle mesh.*PointCloud"):
        js.geodesic_distances(ellipsoid_cloud, [0])
    with pytest.raises(js.MeshError, match="geodesic_error needs a triangle mesh"):
        js.geodesic_error(ellipsoid_cloud, np.zeros(3, int), np.zeros(3, int))


# -- batches ---------------------------------------------------------------------------------------------------------


def test_batch_cloud(ellipsoid_cloud):
    """A batch of positions shares the cloud's soup and flips: vmap == loop."""
    cloud = ellipsoid_cloud
    tri = cloud.triangulation()
    scales = 1 + 0.05 * np.random.default_rng(5).standard_normal((3, 1, 3))
    X = jnp.asarray(np.asarray(cloud.points)[None] * scales)
    evals, evecs = js.batch_spectrum(cloud, X, 5)
    for b in range(3):
        C, M = js.point_cloud_laplacian(X[b], triangulation=tri)
        ref = js.eigsh(C, M, 5, "dense")[0]
        np.testing.assert_allclose(np.asarray(evals[b]), np.asarray(ref), rtol=1e-9, atol=1e-10)
    Cb, Mb = js.batch_laplacian(cloud, X)
    assert Cb.diag.shape == (3, cloud.n_points)
    np.testing.assert_allclose(np.asarray(Mb.diag[1]), np.asarray(js.point_cloud_laplacian(X[1], triangulation=tri)[1]
                                                                   .diag), rtol=1e-12)
    mesh = js.shapes.icosphere(1)
    V = jnp.asarray(np.asarray(mesh.vertices)[None] * scales)
    with pytest.raises(ValueError, match="needs faces"):
        js.batch_spectrum(cloud, X, 5, kind="intrinsic_delaunay")
    with pytest.raises(ValueError, match="lumped"):
        js.batch_laplacian(cloud, X, mass="fem")
    with pytest.raises(TypeError, match="takes an IntrinsicTriangulation"):
        js.batch_laplacian(mesh, V, kind="robust", triangulation=tri)
    with pytest.raises(ValueError, match=r"shape \(B, 200, 3\)"):
        js.batch_spectrum(cloud, V, 5)


@pytest.mark.slow
def test_batch_robust_mesh():
    """``kind="robust"``: one intrinsic triangulation (the mesh's own flips) for the batch: vmap == loop."""
    mesh = js.shapes.icosphere(2)
    scales = 1 + 0.05 * np.random.default_rng(5).standard_normal((3, 1, 3))
    V = jnp.asarray(np.asarray(mesh.vertices)[None] * scales)
    itri = js.intrinsic_triangulation(mesh, "robust")
    evals_r, _ = js.batch_spectrum(mesh, V, 5, kind="robust")
    for b in range(3):
        ref = js.spectrum(mesh.replace(vertices=V[b]), 5, method="dense", kind="robust", triangulation=itri)[0]
        np.testing.assert_allclose(np.asarray(evals_r[b]), np.asarray(ref), rtol=1e-9, atol=1e-10)


# -- command line ----------------------------------------------------------------------------------------------------


def test_cli_point_files(tmp_path, capsys):
    p = sphere_random(300, seed=6)
    path = tmp_path / "sphere.xyz"
    np.savetxt(path, p)
    out = tmp_path / "s.npz"
    assert main(["spectrum", str(path), "-k", "4", "--n-neighbors", "12", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "point cloud of 300 points (12 neighbours" in text and "laplacian=pointcloud" in text
    data = np.load(out)
    ref = js.spectrum(js.PointCloud(p, n_neighbors=12), 4)[0]
    np.testing.assert_allclose(data["evals"], np.asarray(ref), rtol=1e-8, atol=1e-10)
    assert data["evecs"].shape == (300, 4)
    assert main(["spectrum", str(path), "--laplacian", "cotan"]) == 2
    assert "is a point cloud (no faces)" in capsys.readouterr().err
    mesh_file = tmp_path / "ico.off"
    js.save_mesh(js.shapes.icosphere(2), mesh_file)
    assert main(["spectrum", str(mesh_file), "--point-cloud", "-k", "3", "--n-neighbors", "10"]) == 0
    assert "point cloud of 162 points" in capsys.readouterr().out
    assert main(["spectrum", str(mesh_file), "--laplacian", "pointcloud"]) == 2
    assert "pass --point-cloud" in capsys.readouterr().err


def test_cli_match_with_a_point_file(tmp_path, capsys):
    m1, m2, gt = _bumpy_pair(2, 3)
    a, b = tmp_path / "a.off", tmp_path / "b.xyz"
    js.save_mesh(m1, a)
    np.savetxt(b, np.asarray(m2.vertices), fmt="%.17g")
    np.savetxt(tmp_path / "lm.txt", np.array([[gt[y], y] for y in (0, 200, 400, 600)]), fmt="%d")
    np.savetxt(tmp_path / "gt.txt", gt, fmt="%d")
    args = ["match", str(a), str(b), "--landmarks", str(tmp_path / "lm.txt"), "-k", "10", "--k-final", "16",
            "--k-descr", "30", "--n-descr", "20", "--n-neighbors", "12"]
    assert main(args + ["--gt", str(tmp_path / "gt.txt"), "--out", str(tmp_path / "p2p.txt")]) == 0
    text = capsys.readouterr().out
    assert "B = " in text and "point cloud of 642 points" in text and "geodesic error x1000" in text
    assert np.loadtxt(tmp_path / "p2p.txt").shape == (642,)
    # the meshes' Laplacian (A's here); the cloud keeps its own
    assert main(args + ["--laplacian", "intrinsic_delaunay"]) == 0
    capsys.readouterr()
    assert main(["match", str(b), str(a), "--gt", str(tmp_path / "gt.txt")]) == 2
    assert "A = " in capsys.readouterr().err


# -- real data: the cat's and lion's vertex clouds --------------------------------------------------------------------


def _cloud_vs_mesh_spectra(mesh, rl, k: int = 30):
    """Relative errors of the first ``k`` eigenvalues (zero excluded) of ours and robust_laplacian's point-cloud
    Laplacians of the vertex cloud against the mesh's cotangent spectrum."""
    ref = np.asarray(js.spectrum(mesh, k)[0])[1:]
    V = np.asarray(mesh.vertices)
    ours = np.asarray(js.spectrum(js.PointCloud(V), k)[0])[1:]
    L, M = rl.point_cloud_laplacian(V, n_neighbors=30)
    theirs = np.sort(scipy.sparse.linalg.eigsh(L.tocsc(), k, M.tocsc(), sigma=-0.01)[0])[1:]
    return np.abs(ours - ref) / ref, np.abs(theirs - ref) / ref


def test_cat_cloud_spectrum_closer_than_robust_laplacian(cat, oracle):
    """The cat's 7207 vertices as a cloud: our first 30 eigenvalues are closer to the mesh's cotangent spectrum
    than robust_laplacian's point-cloud ones (measured: mean relative error 5.9% against 7.8%)."""
    ours, theirs = _cloud_vs_mesh_spectra(cat, oracle("robust_laplacian"))
    assert ours.mean() < theirs.mean() and np.abs(ours).sum() < np.abs(theirs).sum(), (ours.mean(), theirs.mean())
    assert ours.mean() < 0.07


@pytest.mark.slow
def test_lion_cloud_spectrum_closer_than_robust_laplacian(lion, oracle):
    """The lion's 5000 vertices (measured: 8.5% against 10.2%)."""
    ours, theirs = _cloud_vs_mesh_spectra(lion, oracle("robust_laplacian"))
    assert ours.mean() < theirs.mean(), (ours.mean(), theirs.mean())
    assert ours.mean() < 0.1


@pytest.mark.slow
def test_cat_to_lion_cloud(cat, lion, shared_data):
    """cat -> lion with the lion given only as its vertex cloud: the geodesic error on the cat (pyFM's setting,
    5 landmarks, ZoomOut 35 -> 50) within 1.5x of the mesh -> mesh result (measured 24.2 against 19.9 x1000)."""
    root = shared_data / "pyfm"
    lm = np.loadtxt(root / "landmarks.txt", dtype=int)[:5]
    gt = np.loadtxt(root / "lion2cat", dtype=int)
    uniq, inv = np.unique(gt, return_inverse=True)
    D = js.geodesic_distances(cat, uniq)
    err = lambda p: 1000 * float(np.mean(D[inv, np.asarray(p)]) / np.sqrt(float(cat.total_area)))  # noqa: E731
    mesh_err = err(js.match(cat, lion, landmarks=lm).p2p_21)
    cloud = js.PointCloud(np.asarray(lion.vertices))
    cloud_err = err(js.match(cat, cloud, landmarks=lm).p2p_21)
    assert cloud_err <= 1.5 * mesh_err, (cloud_err, mesh_err)
    assert cloud_err <= 25.0, cloud_err


def test_point_cloud_and_robust_modules_sit_in_the_operator_layer():
    """``_pointcloud`` and ``_robust`` import nothing from the eigen layer or above (the consumers import them); the
    IO layer below them (``_io``: files to arrays and meshes) imports no operator."""
    import ast
    import inspect

    import jaxspectral._pointcloud as pcm
    import jaxspectral._robust as rbm

    above = {"_eigsh", "_spectra", "_eigvjp", "_lobpcg", "_batch", "_descriptors", "_fmaps", "_match", "_optimize",
             "_cli", "_geodesics", "_refine", "plot", "datasets", "nn"}
    import jaxspectral._io as iom

    for mod in (pcm, rbm, iom):
        imported = set()
        for node in ast.walk(ast.parse(inspect.getsource(mod))):
            if isinstance(node, ast.ImportFrom):
                imported.add((node.module or "").rsplit(".", 1)[-1])
            elif isinstance(node, ast.Import):
                imported.update(alias.name.rsplit(".", 1)[-1] for alias in node.names)
        assert not imported & above, (mod.__name__, imported & above)
        if mod is iom:
            assert not imported & {"_pointcloud", "_robust", "_operators", "_geometry"}, imported
