"""Mesh construction, validation errors, topology, pytree behaviour and I/O."""

from __future__ import annotations

import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxspectral as js

TRI = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
TWO = np.array([[0, 1, 2], [1, 3, 2]])


# -- validation ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("vertices", "faces", "match"),
    [
        (np.zeros((0, 3)), np.zeros((0, 3), int), "empty mesh: no vertices"),
        (TRI, np.zeros((0, 3), int), "empty mesh: no faces"),
        (TRI, np.array([[0, 1, 2, 3]]), r"triangles.*\(1, 4\)"),
        (TRI, [[0, 1, 2], [1, 3, 2, 0]], "face 1 has 4 vertices"),
        (TRI, np.array([[0, 1, 2], [1, -1, 2]]), "face 1 has a negative vertex index"),
        (TRI, np.array([[0, 1, 2], [1, 4, 2]]), "face 1 has vertex index 4 out of range for 4 vertices"),
        (TRI, np.array([[1, 2, 3], [2, 4, 3]]), "1-based"),
        (TRI, np.array([[0, 1, 2], [0.5, 1, 2]]), "integer vertex indices"),
        (np.array([[0.0, 0, 0], [1, np.nan, 0], [0, 1, 0], [1, 1, 0]]), TWO, "vertex 1 has a non-finite"),
        (np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, np.inf]]), TWO, "vertex 3 has a non-finite"),
        (TRI, np.array([[0, 1, 2], [1, 1, 3]]), "face 1 repeats a vertex.*repair_mesh"),
        (TRI[:, :2], TWO, r"shape \(n, 3\)"),
    ],
)
def test_bad_input_raises_specific_error(vertices, faces, match):
    with pytest.raises(js.MeshError, match=match):
        js.Mesh(vertices, faces)


BOOK_V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]])
BOOK_F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # edge (0, 1) has three faces
FLAT = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [1, 1, 0]])  # face [0, 1, 2] is collinear


@pytest.mark.parametrize(
    ("vertices", "faces", "match"),
    [
        (TRI, np.array([[0, 1, 2], [1, 3, 2], [2, 1, 0]]), r"duplicate faces: faces \[0, 2\]"),
        (BOOK_V, BOOK_F, r"non-manifold edge.*\(0, 1\).*3 faces \[0, 1, 2\]"),
        (np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 0, 0], [-1, -1, 0]]), np.array([[0, 1, 2], [0, 3, 4]]),
         "non-manifold vertex.*vertex 0 joins 2 fans"),
        (FLAT, np.array([[0, 1, 2], [0, 1, 3]]), "zero-area.*face 0"),
    ],
)
def test_defects_warn_once_by_default_and_raise_when_strict(vertices, faces, match):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        js.Mesh(vertices, faces)
    messages = [str(w.message) for w in caught if issubclass(w.category, js.MeshWarning)]
    # reported once; a duplicated face also makes its edges non-manifold (a second, different warning)
    assert sum(bool(re.search(match, m)) for m in messages) == 1 and len(messages) <= 2
    with pytest.raises(js.MeshError, match=match):
        js.Mesh(vertices, faces, strict=True)


def test_degenerate_flags():
    with pytest.raises(js.MeshError, match="zero-area.*allow_degenerate=True"):
        js.Mesh(FLAT, np.array([[0, 1, 2], [0, 1, 3]]), allow_degenerate=False)
    with pytest.warns(js.MeshWarning, match="zero-area"):  # allowed even when strict
        js.Mesh(FLAT, np.array([[0, 1, 2], [0, 1, 3]]), strict=True, allow_degenerate=True)


def test_non_manifold_edge_topology():
    with pytest.warns(js.MeshWarning, match=r"1 non-manifold edge\(s\).*edge \(0, 1\) is shared by 3 faces"):
        mesh = js.Mesh(BOOK_V, BOOK_F)
    t = mesh.topology
    e = int(np.flatnonzero((mesh.edges == [0, 1]).all(axis=1))[0])
    assert t.edge_face_counts[e] == 3 and t.nonmanifold_edges.tolist() == [e]
    np.testing.assert_array_equal(t.incident_faces(e), [0, 1, 2])
    assert not mesh.is_manifold and mesh.has_boundary and mesh.n_components == 1
    assert t.boundary_edges.size == 6 and mesh.euler_characteristic == 5 - 7 + 3
    np.testing.assert_array_equal(js.boundary_vertices(t), [0, 1, 2, 3, 4])
    for name in ("edge_faces", "edge_opposite"):
        with pytest.raises(js.MeshError, match=r"needs a manifold mesh.*edge \(0, 1\) is shared by 3 faces"):
            getattr(t, name)
    with pytest.raises(js.MeshError, match="boundary loops are not defined: boundary vertex 0"):
        _ = mesh.boundary_loops


def test_bow_tie_boundary_loops_raise_naming_the_vertex():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 0, 0], [-1, -1, 0]])
    with pytest.warns(js.MeshWarning, match="non-manifold vertex"):
        mesh = js.Mesh(v, np.array([[0, 1, 2], [0, 3, 4]]))
    assert mesh.topology.nonmanifold_vertices.tolist() == [0] and mesh.topology.nonmanifold_edges.size == 0
    with pytest.raises(js.MeshError, match=r"boundary vertex 0 has 2 incoming and 2 outgoing"):
        _ = mesh.boundary_loops
    assert (mesh.topology.edge_faces[:, 1] == -1).all()  # edge-manifold: the two-sided incidence is defined


def test_orientation_check_names_the_edge():
    flipped = js.Mesh(TRI, np.array([[0, 1, 2], [1, 2, 3]]))  # edge (1, 2) traversed 1 -> 2 by both faces
    with pytest.raises(js.MeshError, match=r"consistently oriented.*edge \(1, 2\) in faces \[0, 1\]"):
        flipped.topology.require_oriented("orientation_operators")
    js.Mesh(TRI, TWO).topology.require_oriented("orientation_operators")  # consistent: no error


def test_unreferenced_vertices_warn_and_can_be_removed():
    v = np.vstack([TRI, [[5.0, 5, 5]]])
    with pytest.warns(js.MeshWarning, match="unreferenced vertex.*4"):
        mesh = js.Mesh(v, TWO)
    _, M = js.laplacian(mesh)
    assert float(M.diag[4]) == 0.0  # the singular mass the warning talks about
    clean, kept = mesh.remove_unreferenced()
    np.testing.assert_array_equal(kept, [0, 1, 2, 3])
    assert clean.n_vertices == 4
    assert np.all(np.asarray(js.laplacian(clean)[1].diag) > 0)


def test_degenerate_allowed_with_warning():
    with pytest.warns(js.MeshWarning, match="face 0"):
        js.Mesh(FLAT, np.array([[0, 1, 2], [0, 1, 3]]), allow_degenerate=True)


def test_mesh_inside_jit_needs_replace():
    mesh = js.Mesh(TRI, TWO)

    @jax.jit
    def bad(v):
        return js.Mesh(v, TWO).total_area

    with pytest.raises(js.MeshError, match="replace"):
        bad(mesh.vertices)
    with pytest.raises(js.MeshError, match=r"shape \(4, 3\)"):
        mesh.replace(vertices=jnp.zeros((3, 3)))


# -- topology ------------------------------------------------------------------------------------------------------


def test_topology_of_closed_sphere():
    mesh = js.shapes.icosphere(2)
    t = mesh.topology
    assert mesh.euler_characteristic == 2 and not mesh.has_boundary and mesh.n_components == 1
    assert (t.edge_faces >= 0).all() and (t.edge_opposite >= 0).all()
    # every face edge maps to an edge joining its two other corners; opposite vertices are the third corner
    f = mesh.faces
    for k in range(3):
        e = mesh.edges[t.face_edges[:, k]]
        a, b = f[:, (k + 1) % 3], f[:, (k + 2) % 3]
        np.testing.assert_array_equal(e[:, 0], np.minimum(a, b))
        np.testing.assert_array_equal(e[:, 1], np.maximum(a, b))
    opp = t.edge_opposite
    fs = t.edge_faces
    assert all(opp[e, s] in f[fs[e, s]] for e in range(0, mesh.n_edges, 37) for s in range(2))


def test_boundary_loops_and_components():
    sq = js.shapes.square(5)
    (loop,) = sq.boundary_loops
    assert loop.size == 20 and sq.has_boundary
    assert (sq.topology.edge_opposite[sq.topology.boundary_edges, 1] == -1).all()
    cyl = js.shapes.cylinder(12, 4)
    assert [len(x) for x in cyl.boundary_loops] == [12, 12]
    assert cyl.euler_characteristic == 0
    assert len(js.shapes.disc(4).boundary_loops) == 1
    a = js.shapes.icosphere(1)
    two = js.Mesh(np.vstack([a.vertices, np.asarray(a.vertices) + 3.0]), np.vstack([a.faces, a.faces + a.n_vertices]))
    assert two.n_components == 2
    np.testing.assert_array_equal(np.unique(two.topology.component_labels), [0, 1])


def test_torus_genus():
    assert js.shapes.torus(16, 8).euler_characteristic == 0


# -- pytree, properties ---------------------------------------------------------------------------------------------


def test_pytree_and_immutability():
    mesh = js.shapes.icosphere(1)
    leaves, treedef = jax.tree_util.tree_flatten(mesh)
    assert len(leaves) == 1 and leaves[0].shape == (42, 3)
    again = jax.tree_util.tree_unflatten(treedef, leaves)
    assert again.topology is mesh.topology
    with pytest.raises(AttributeError):
        mesh.vertices = None
    g = jax.grad(lambda m: m.total_area)(mesh)  # grad w.r.t. a Mesh gives a Mesh of cotangents
    assert isinstance(g, js.Mesh) and g.vertices.shape == (42, 3)
    # area gradient of a sphere points outward (shrinking reduces area)
    assert float(jnp.sum(g.vertices * mesh.vertices)) > 0


def test_geometry_properties():
    mesh = js.shapes.icosphere(4, radius=2.0)
    np.testing.assert_allclose(float(mesh.total_area), 4 * np.pi * 4, rtol=2e-3)
    np.testing.assert_allclose(mesh.bounding_box, [[-2, -2, -2], [2, 2, 2]], atol=1e-2)
    vn = np.asarray(mesh.vertex_normals)
    np.testing.assert_allclose(np.sum(vn * np.asarray(mesh.vertices) / 2.0, axis=1), 1.0, atol=1e-3)
    fn = np.asarray(mesh.face_normals)
    centroid = np.asarray(mesh.vertices)[mesh.faces].mean(axis=1)
    assert (np.sum(fn * centroid, axis=1) > 0).all()  # outward
    np.testing.assert_allclose(np.linalg.norm(fn, axis=1), 1.0, rtol=1e-12)


def test_dtypes():
    assert js.Mesh(TRI.astype(np.float32), TWO).vertices.dtype == jnp.float32
    assert js.Mesh(TRI, TWO).vertices.dtype == jnp.float64
    assert js.Mesh(TRI.astype(int), TWO).vertices.dtype == jnp.float64  # x64 default in tests
    assert js.Mesh(TRI, TWO, dtype="float32").vertices.dtype == jnp.float32
    with pytest.raises(js.MeshError, match="float32 or float64"):
        js.Mesh(TRI, TWO, dtype="float16")


@pytest.mark.parametrize("name", js.shapes.NAMES)
def test_shapes_are_valid_and_oriented(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mesh = js.shapes.by_name(name)
    assert mesh.n_components == 1
    t = js.to_trimesh(mesh)
    assert t.is_winding_consistent
    if not mesh.has_boundary:
        assert t.is_watertight and float(t.volume) > 0


# -- I/O -------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", ["off", "obj", "ply", "stl"])
def test_save_load_roundtrip(tmp_path, ext):
    mesh = js.shapes.torus(10, 6)
    path = tmp_path / f"m.{ext}"
    js.save_mesh(mesh, path)
    back = js.load_mesh(path)
    if ext == "stl":  # triangle soup: compare per-face positions
        np.testing.assert_allclose(np.asarray(back.vertices)[back.faces], np.asarray(mesh.vertices)[mesh.faces],
                                   atol=1e-6)
    else:
        np.testing.assert_array_equal(back.faces, mesh.faces)
        np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)


def test_load_keeps_vertex_order(cat, shared_data):
    lines = (shared_data / "pyfm" / "cat-00.off").read_text().split("\n")
    n, m = map(int, lines[1].split()[:2])
    v = np.array([list(map(float, ln.split())) for ln in lines[2 : 2 + n]])
    f = np.array([list(map(int, ln.split()))[1:] for ln in lines[2 + n : 2 + n + m]])
    np.testing.assert_array_equal(np.asarray(cat.vertices), v)
    np.testing.assert_array_equal(cat.faces, f)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no mesh file"):
        js.load_mesh(tmp_path / "missing.off")
    quad = tmp_path / "quad.obj"
    quad.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    assert js.load_mesh(quad).n_faces == 2  # polygons are triangulated by trimesh


def test_trimesh_conversion():
    mesh = js.shapes.capsule(8)
    t = js.to_trimesh(mesh)
    assert isinstance(t, trimesh.Trimesh)
    back = js.from_trimesh(t)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    assert back.topology == mesh.topology
