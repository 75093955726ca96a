"""Dirty and non-manifold meshes: default acceptance, equality with libigl, manifold-only features, repair_mesh."""

from __future__ import annotations

import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse.linalg

import jaxspectral as js

from ._meshes import book

try:
    import igl
except ImportError:  # the oracle of this file, in the test extra: a failure in CI (conftest.import_oracle)
    if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
        raise
    pytest.skip("libigl is not installed (it is in the test extra)", allow_module_level=True)


# -- meshes built here -----------------------------------------------------------------------------------------------


def two_squares_touching() -> tuple[np.ndarray, np.ndarray]:
    """Two squares in different planes sharing only a corner vertex (a non-manifold vertex, edge-manifold)."""
    sq = js.shapes.square(3)
    v = np.asarray(sq.vertices)
    corner = int(np.argmin(np.linalg.norm(v - [1.0, 1, 0], axis=1)))
    other = v @ np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]) + (np.array([1.0, 1, 0]) - v[0] @ np.array(
        [[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]))  # square rotated into a vertical plane, its vertex 0 at the corner
    n = v.shape[0]
    idx = np.arange(n) + n - 1
    idx[0] = corner
    idx[1:] = n + np.arange(n - 1)
    return np.vstack([v, other[1:]]), np.vstack([sq.faces, idx[sq.faces]])


def with_duplicate_face(face: int = 7) -> tuple[np.ndarray, np.ndarray]:
    s = js.shapes.icosphere(2)
    f = np.asarray(s.faces)
    return np.asarray(s.vertices), np.vstack([f, f[face][::-1]])  # the copy even has the other orientation


def expect_warnings(*patterns: str):
    """Context manager: each pattern matches exactly one MeshWarning raised inside, and every MeshWarning is
    matched (so each defect is reported once)."""
    import contextlib
    import re

    @contextlib.contextmanager
    def ctx():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            yield
        messages = [str(w.message) for w in caught if issubclass(w.category, js.MeshWarning)]
        for p in patterns:
            assert sum(bool(re.search(p, m)) for m in messages) == 1, (p, messages)
        assert len(messages) == len(patterns), messages

    return ctx()


def quiet_mesh(v, f, **kwargs) -> js.Mesh:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", js.MeshWarning)
        return js.Mesh(v, f, **kwargs)


def igl_reference(v: np.ndarray, f: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``-igl.cotmatrix``, barycentric ``igl.massmatrix`` (dense) and their ``k`` smallest generalized eigenvalues
    (SciPy shift-invert)."""
    C = -igl.cotmatrix(v, f)
    M = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_BARYCENTRIC)
    # dense LAPACK, not ARPACK: ARPACK from a random start vector at its default tolerance can miss a copy of a
    # repeated eigenvalue (seen here: the 27.0 pair of the two-squares mesh came back as 27.0, 27.66)
    evals = scipy.linalg.eigh(C.toarray(), M.toarray(), eigvals_only=True, subset_by_index=[0, k - 1])
    return C.toarray(), M.toarray(), np.sort(evals)


@pytest.fixture(scope="module")
def cat_decimated(shared_data, oracle):
    """A quadric decimation of the cat (fast_simplification, 90%, aggressiveness 7): 722 vertices, one duplicated
    face (faces 905, 906) and one non-manifold edge (441, 450) with four faces, which stays (three faces, a fin)
    after the duplicate is dropped."""
    fs = oracle("fast_simplification")
    import trimesh

    tm = trimesh.load(shared_data / "pyfm" / "cat-00.off", process=False)
    v, f = fs.simplify(np.asarray(tm.vertices, np.float32), np.asarray(tm.faces, np.int32), target_reduction=0.9,
                       agg=7)
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


# -- libigl equality ---------------------------------------------------------------------------------------------------


CASES = {
    "book": (book, ["4 non-manifold edge"]),  # the four spine edges
    "duplicate_face": (with_duplicate_face, ["duplicate faces: faces \\[7, 320\\]", "3 non-manifold edge"]),
    "nonmanifold_vertex": (two_squares_touching, ["1 non-manifold vertex"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_operators_and_spectrum_equal_libigl(case):
    build, patterns = CASES[case]
    v, f = build()
    with expect_warnings(*patterns):
        mesh = js.Mesh(v, f)
    C, M = js.laplacian(mesh)
    C_ref, M_ref, ev_ref = igl_reference(v, f, 10)
    np.testing.assert_allclose(np.asarray(C.todense()), C_ref, atol=1e-12)
    np.testing.assert_allclose(np.asarray(M.todense()), M_ref, atol=1e-15)
    if case == "book":  # the mixed Voronoi mass too (per face, like the stiffness)
        M_vor = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).toarray()
        np.testing.assert_allclose(np.asarray(js.laplacian(mesh, mass="voronoi")[1].todense()), M_vor, atol=1e-15)
    evals, evecs = js.spectrum(mesh, 10)
    np.testing.assert_allclose(np.asarray(evals), ev_ref, rtol=1e-9, atol=1e-9 * ev_ref[-1])
    r = np.asarray(C @ evecs) - np.asarray(M @ evecs) * np.asarray(evals)[None, :]
    assert np.abs(r).max() < 1e-8


def test_decimated_cat_has_the_defects_and_equals_libigl(cat_decimated, tmp_path):
    v, f = cat_decimated
    path = tmp_path / "cat-decimated.off"
    with open(path, "w") as fh:  # written by hand: exporters may drop the duplicate
        fh.write(f"OFF\n{len(v)} {len(f)} 0\n")
        np.savetxt(fh, v, fmt="%.17g")
        np.savetxt(fh, np.hstack([np.full((len(f), 1), 3), f]), fmt="%d")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mesh = js.load_mesh(path)
    messages = [str(w.message) for w in caught if issubclass(w.category, js.MeshWarning)]
    assert len(messages) == 2
    assert "duplicate faces: faces [905, 906]" in messages[0]
    assert "edge (441, 450) is shared by 4 faces [803, 905, 906, 907]" in messages[1]
    np.testing.assert_array_equal(mesh.faces, f)  # loaded as given, nothing merged or dropped
    C, M = js.laplacian(mesh)
    C_ref, M_ref, ev_ref = igl_reference(v, f, 10)
    np.testing.assert_allclose(np.asarray(C.todense()), C_ref, atol=1e-10 * np.abs(C_ref).max())
    np.testing.assert_allclose(np.asarray(M.diag), np.diag(M_ref), rtol=1e-12)
    evals, _ = js.spectrum(mesh, 10, method="shift_invert")
    np.testing.assert_allclose(np.asarray(evals), ev_ref, rtol=1e-8, atol=1e-9 * ev_ref[-1])
    # after dropping the duplicate the fin is still a non-manifold edge (three faces), and libigl still agrees
    with pytest.warns(js.MeshWarning, match=r"edge \(441, 450\) is shared by 3 faces \[803, 905, 906\]"):
        fixed, old_to_new, new_to_old, face_map = js.repair_mesh(mesh)
    assert fixed.n_faces == mesh.n_faces - 1 and 906 not in face_map
    np.testing.assert_array_equal(old_to_new, np.arange(mesh.n_vertices))
    C_fixed = -igl.cotmatrix(np.asarray(fixed.vertices), fixed.faces).toarray()
    np.testing.assert_allclose(np.asarray(js.laplacian(fixed)[0].todense()), C_fixed, atol=1e-10 * np.abs(C_ref).max())
    # split: a manifold mesh, two more vertices (the fin's edge gets its own copies), features that need it work
    split = js.repair_mesh(mesh, split_nonmanifold=True)
    assert split.mesh.is_manifold and split.mesh.n_vertices == mesh.n_vertices + 2
    np.testing.assert_array_equal(split.new_to_old[: mesh.n_vertices], np.arange(mesh.n_vertices))
    assert sorted(split.new_to_old[mesh.n_vertices :].tolist()) == [441, 450]
    labels = split.mesh.topology.component_labels
    assert split.mesh.n_components == 2  # the fin comes off
    d = js.geodesic_distances(split.mesh, [0], method="heat")[0]
    assert np.isfinite(d[labels == labels[0]]).all() and np.isinf(d[labels != labels[0]]).all()


def test_defect_meshes_give_finite_operators_and_gradients():
    v, f = book()
    v = v.copy()
    v[-1] = v[-2]  # also a zero-area face at the far edge of the last page
    v[-1, 2] = 0.5 * (v[-2, 2] + v[-3, 2])
    for dtype, masses in (("float32", ("lumped",)), ("float64", ("lumped", "voronoi", "fem"))):
        mesh = quiet_mesh(v, f, dtype=dtype)
        for mass in masses:
            C, M = js.laplacian(mesh, mass=mass)
            for x in (C.diag, C.offdiag, M.diag, M.offdiag):
                assert x.dtype == jnp.dtype(dtype) and np.isfinite(np.asarray(x)).all()
    g = jax.grad(lambda x: jnp.sum(js.laplacian(mesh.replace(vertices=x))[0].offdiag ** 2))(mesh.vertices)
    assert np.isfinite(np.asarray(g)).all()


def test_dirichlet_on_a_book_equals_restricted_libigl():
    v, f = book(3, 6)
    mesh = quiet_mesh(v, f)
    # boundary: vertices of edges with exactly one face (the spine edges have three)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    edges, counts = np.unique(e, axis=0, return_counts=True)
    interior = np.setdiff1d(np.arange(len(v)), edges[counts == 1].ravel())
    np.testing.assert_array_equal(js.interior_vertices(mesh.topology), interior)
    C_ref, M_ref, _ = igl_reference(v, f, 1)
    ev_ref = scipy.linalg.eigh(C_ref[np.ix_(interior, interior)], M_ref[np.ix_(interior, interior)],
                               eigvals_only=True, subset_by_index=[0, 5])
    evals, evecs = js.dirichlet_spectrum(mesh, 6, method="dense")
    np.testing.assert_allclose(np.asarray(evals), ev_ref, rtol=1e-10)
    assert np.all(np.asarray(evecs)[js.boundary_vertices(mesh.topology)] == 0)


# -- features that need a manifold -------------------------------------------------------------------------------------


def test_manifold_features_raise_naming_the_edge():
    v, f = book()
    mesh = quiet_mesh(v, f)
    spine_edge = r"edge \(0, 1\) is shared by 3 faces"
    with pytest.raises(js.MeshError, match=r"heat-method geodesics.*" + spine_edge + ".*repair_mesh"):
        js.geodesic_distances(mesh, [0])
    d = js.geodesic_distances(mesh, [0], method="dijkstra")  # any mesh
    assert np.isfinite(d).all() and d[0, 4] == pytest.approx(1.0)
    _, U = js.spectrum(mesh, 4)
    with pytest.raises(js.MeshError, match=r"orientation_operators needs a manifold mesh.*" + spine_edge):
        js.orientation_operators(mesh, U, U, js.laplacian(mesh)[1])
    from jaxspectral._fmaps import _orientation_face_terms  # the NumPy engine's entry point checks too

    with pytest.raises(js.MeshError, match="orientation_operators.*" + spine_edge):
        _orientation_face_terms(v, mesh.faces, np.asarray(U), np.asarray(U), np)
    with pytest.raises(js.MeshError, match="boundary loops are not defined"):
        _ = mesh.boundary_loops
    with pytest.raises(js.MeshError, match=spine_edge):
        _ = mesh.topology.edge_faces


def test_heat_geodesics_through_a_non_manifold_vertex():
    v, f = two_squares_touching()
    mesh = quiet_mesh(v, f)
    corner = int(np.flatnonzero(mesh.topology._fans_per_vertex > 1)[0])
    second = np.arange(js.shapes.square(3).n_vertices, v.shape[0])
    far = int(second[np.argmax(np.linalg.norm(v[second] - v[corner], axis=1))])  # far corner of the second square
    d = js.geodesic_distances(mesh, [0], method="heat")[0]  # vertex 0: the far corner of the first square
    exact = np.sqrt(2) + np.linalg.norm(v[far] - v[corner])  # through the shared corner
    assert abs(d[far] - exact) / exact < 0.05 and np.isfinite(d).all()


# -- repair_mesh -------------------------------------------------------------------------------------------------------


def test_repair_merges_drops_and_maps_vertices():
    sq = js.shapes.square(2)
    v = np.asarray(sq.vertices)
    f = np.asarray(sq.faces)
    n = v.shape[0]
    # a soup-like copy: vertex n duplicates vertex 4 (1e-9 away), n + 1 is unreferenced, n + 2 only in a
    # zero-area face; extra faces: two zero-area ones ([0, 1, 2] lies on the square's edge), a duplicate and
    # a collapsed one
    v2 = np.vstack([v, v[4] + 1e-9, [[9.0, 9, 9]], 0.5 * (v[0] + v[1])])
    f2 = f.copy()
    f2[f2 == 4] = n  # faces use the copy of vertex 4 ...
    f2[0] = np.where(f[0] == 4, 4, f2[0])  # ... except face 0, which still uses vertex 4
    f2 = np.vstack([f2, [[0, 1, 2]], f2[3], [[0, n + 2, 1]], [[3, 3, 5]]])
    mesh, old_to_new, new_to_old, face_map = js.repair_mesh((v2, f2), merge_tol=1e-6)
    assert mesh.n_vertices == n and mesh.n_faces == f.shape[0]
    assert old_to_new[n] == old_to_new[4] == 4 and old_to_new[n + 1] == -1 and old_to_new[n + 2] == -1
    np.testing.assert_array_equal(new_to_old, np.arange(n))
    np.testing.assert_array_equal(np.asarray(mesh.vertices), v2[new_to_old])
    np.testing.assert_array_equal(mesh.faces, old_to_new[f2[face_map]])
    assert face_map.tolist() == list(range(f.shape[0]))  # duplicate, zero-area, collapsed faces dropped
    # exact merging only (the default) keeps the 1e-9 copy apart: face 0 then touches the rest at two vertices
    with expect_warnings("2 non-manifold vertex"):
        _, o2n, _, _ = js.repair_mesh((v2, f2))
    assert o2n[n] != o2n[4]
    # nothing merged, nothing removed: degenerate kept (with its warning), unreferenced kept silently
    with expect_warnings("2 zero-area", "1 non-manifold edge", "non-manifold vertex"):
        keep = js.repair_mesh((v2, f2), merge_tol=None, drop_degenerate=False, remove_unreferenced=False)
    assert keep.mesh.n_vertices == v2.shape[0] and keep.mesh.n_faces == f2.shape[0] - 2  # duplicate, collapsed


def test_repair_splits_book_and_bow_tie():
    v, f = book(3, 2)
    mesh = quiet_mesh(v, f)
    out = js.repair_mesh(mesh, split_nonmanifold=True)
    assert out.mesh.is_manifold and out.mesh.n_components == 3
    spine = 3  # book(3, 2): spine vertices 0, 1, 2, each copied onto the two other pages
    assert out.mesh.n_vertices == mesh.n_vertices + 2 * spine
    np.testing.assert_array_equal(np.asarray(out.mesh.vertices), v[out.new_to_old])
    np.testing.assert_array_equal(out.new_to_old[out.mesh.faces], f[out.face_map])  # same geometry per face
    np.testing.assert_array_equal(out.old_to_new, np.arange(mesh.n_vertices))
    assert [len(x) for x in out.mesh.boundary_loops] == [8, 8, 8]
    bv, bf = two_squares_touching()
    bow = js.repair_mesh(quiet_mesh(bv, bf), split_nonmanifold=True).mesh
    assert bow.is_manifold and bow.n_components == 2 and bow.n_vertices == bv.shape[0] + 1


def test_repair_input_errors():
    with pytest.raises(js.MeshError, match="no face left"):
        js.repair_mesh((np.zeros((3, 3)), [[0, 1, 2]]))
    with pytest.raises(js.MeshError, match="non-finite"):
        js.repair_mesh((np.array([[0.0, 0, 0], [1, 0, 0], [0, np.nan, 0]]), [[0, 1, 2]]))
    with pytest.raises(js.MeshError, match="out of range"):
        js.repair_mesh((np.eye(3), [[0, 1, 3]]))
    with pytest.raises(js.MeshError, match="Mesh or a"):
        js.repair_mesh(np.eye(3))
