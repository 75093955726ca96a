"""Cleaning dirty triangle meshes on the host, keeping track of vertex correspondences.

Correspondences between meshes are vertex indices, so every repair returns the vertex index maps between the
input and the cleaned mesh (and the face map), to carry landmarks, ground truth and per-vertex data across.
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
from jaxtyping import Int

from ._errors import MeshError, MeshWarning
from ._mesh import Mesh, _as_faces, degenerate_faces
from ._topology import Topology

__all__ = ["RepairResult", "repair_mesh"]


class RepairResult(NamedTuple):
    """What :func:`repair_mesh` returns (a named tuple: ``mesh, old_to_new, new_to_old, face_map = result``).

    Attributes
    ----------
    mesh : Mesh
        The cleaned mesh.
    old_to_new : np.ndarray, int64, shape (n_old,)
        For each input vertex, its vertex in ``mesh``, ``-1`` where it was removed (unreferenced). Merged vertices
        map to their common vertex; a vertex split into several copies maps to the copy that kept the first fan
        of its faces (the others are listed by ``new_to_old``).
    new_to_old : np.ndarray, int64, shape (n_new,)
        For each vertex of ``mesh``, the input vertex it comes from (for merged vertices the smallest index of the
        group, whose position it has; for split copies the vertex they were split from).
        ``mesh.vertices == vertices[new_to_old]``.
    face_map : np.ndarray, int64, shape (m_new,)
        For each face of ``mesh``, its input face (faces keep their order and orientation).
    """

    mesh: Mesh
    old_to_new: Int[np.ndarray, " n_old"]
    new_to_old: Int[np.ndarray, " n_new"]
    face_map: Int[np.ndarray, " m_new"]


def _merge_groups(v: np.ndarray, tol: float) -> np.ndarray:
    """Representative (smallest index) of every vertex's group of vertices within ``tol`` (transitively)."""
    n = v.shape[0]
    if tol == 0.0:
        _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
        return first[inverse.reshape(-1)]
    pairs = scipy.spatial.cKDTree(v).query_pairs(r=tol, output_type="ndarray")
    if pairs.size == 0:
        return np.arange(n)
    graph = scipy.sparse.coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    rep = np.full(labels.max() + 1, n, dtype=np.int64)
    np.minimum.at(rep, labels, np.arange(n))
    return rep[labels]


def _split_fans(faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Give every fan of faces around a vertex (:attr:`Topology.corner_fans`) its own vertex.

    Returns new faces (m, 3) and the source vertex of every vertex (n', ): the first fan of a vertex (lowest
    corner) keeps the vertex's index, further fans get new indices ``n, n + 1, ...`` in order of appearance.
    """
    topo = Topology.from_faces(faces, n)
    flat = faces.reshape(-1).astype(np.int64)
    fan = topo.corner_fans.reshape(-1).astype(np.int64)
    # one (vertex, fan) pair per new vertex, ordered by first corner
    key = flat * (3 * faces.shape[0]) + fan
    uniq, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    vert = uniq // (3 * faces.shape[0])
    by_corner = np.argsort(first, kind="stable")
    vert_sorted = vert[by_corner]
    # keeps its index: the first pair (in corner order) of each vertex
    _, keeper_pos = np.unique(vert_sorted, return_index=True)
    is_keeper = np.zeros(uniq.size, dtype=bool)
    is_keeper[keeper_pos] = True
    new_index = np.empty(uniq.size, dtype=np.int64)
    new_index[by_corner[is_keeper]] = vert_sorted[is_keeper]
    extra = by_corner[~is_keeper]
    new_index[extra] = n + np.arange(extra.size)
    source = np.concatenate([np.arange(n), vert[extra]])
    return new_index[inverse.reshape(-1)].reshape(-1, 3), source


def repair_mesh(
    mesh: Mesh | tuple[Any, Any],
    *,
    merge_tol: float | None = 0.0,
    drop_duplicates: bool = True,
    drop_degenerate: bool = True,
    remove_unreferenced: bool = True,
    split_nonmanifold: bool = False,
    dtype: Any = None,
) -> RepairResult:
    r"""Clean a triangle mesh: merge coincident vertices, drop collapsed, zero-area and duplicate faces, optionally
    split non-manifold edges and vertices, remove unreferenced vertices; with the vertex index maps.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        The input; a ``(vertices (n, 3), faces (m, 3))`` pair may hold faces that repeat a vertex, which no
        :class:`~jaxspectral.Mesh` accepts.
    merge_tol : float or None
        Merge vertices closer than this (absolute, in mesh units; transitively, so chains merge), e.g.
        ``1e-6 * bounding-box diagonal``. ``0.0`` (default) merges exactly coincident positions only (STL soups,
        seams); ``None`` merges nothing. A merged group takes the position of its smallest index.
    drop_duplicates : bool
        Keep only the first of faces using the same three vertices (either orientation).
    drop_degenerate : bool
        Drop zero-area faces (the :class:`~jaxspectral.Mesh` criterion: area <= 1e-10 x longest squared edge).
        Faces repeating a vertex (given, or after merging) are always dropped. Needle faces above the threshold
        are kept (the operators handle them: finite, if large, cotangents).
    remove_unreferenced : bool
        Drop vertices used by no face (after the face removals).
    split_nonmanifold : bool
        Give each fan of faces around a vertex (faces joined through edges with exactly two faces) its own copy of
        the vertex. This cuts every non-manifold edge (its faces no longer share it; a crossing of two sheets
        along an edge becomes two sheets) and separates fans touching at a vertex. It changes the connectivity,
        so the operators change near the cut (the cut edges become boundary edges). In the rare configuration
        where all faces of a non-manifold edge are joined around both its ends, the edge stays non-manifold
        (the returned mesh warns).
    dtype : {None, "float32", "float64"}
        Of the returned mesh; default: that of ``mesh.vertices`` (or as :class:`~jaxspectral.Mesh` decides).

    Returns
    -------
    RepairResult
        ``(mesh, old_to_new, new_to_old, face_map)``: the cleaned :class:`~jaxspectral.Mesh` (built by default
        rules, so remaining defects warn once) and the index maps, int64 (see :class:`RepairResult`).
        ``mesh.vertices == vertices[new_to_old]``; ``mesh.faces`` are ``old_to_new``-renumbered input faces
        ``faces[face_map]`` wherever no vertex was split.

    Raises
    ------
    MeshError
        Input no mesh survives (NaN/inf, out-of-range indices, not triangles), or no face left.

    Examples
    --------
    >>> import numpy as np, jaxspectral as js
    >>> v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0], [5, 5, 5]])
    >>> f = np.array([[0, 1, 2], [4, 3, 2], [2, 1, 0]])  # vertex 4 == vertex 1, face 2 duplicates face 0
    >>> mesh, old_to_new, new_to_old, face_map = js.repair_mesh((v, f))
    >>> mesh.faces.tolist(), old_to_new.tolist(), new_to_old.tolist(), face_map.tolist()
    ([[0, 1, 2], [1, 3, 2]], [0, 1, 2, 3, 1, -1], [0, 1, 2, 3], [0, 1])
    """
    if isinstance(mesh, Mesh):
        v = np.asarray(mesh.vertices)
        f = np.asarray(mesh.faces, dtype=np.int64)
        dtype = v.dtype if dtype is None else dtype
    else:
        try:
            vertices, faces = mesh
        except (TypeError, ValueError):
            raise MeshError("repair_mesh takes a Mesh or a (vertices, faces) pair") from None
        v = np.asarray(vertices)
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"vertices must have shape (n, 3); got {v.shape}")
        f = _as_faces(faces)
        if f.shape[0] and (f.min() < 0 or f.max() >= v.shape[0]):
            bad = np.flatnonzero(((f < 0) | (f >= v.shape[0])).any(axis=1))
            raise MeshError(f"face {bad[0]} has a vertex index out of range for {v.shape[0]} vertices "
                            f"{f[bad[0]].tolist()}")
        bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
        if bad.size:
            raise MeshError(f"vertex {bad[0]} has a non-finite coordinate {v[bad[0]].tolist()}; cannot repair")
    n_old = v.shape[0]
    # 1. merge coincident vertices (faces renumbered to the representatives)
    rep = np.arange(n_old) if merge_tol is None else _merge_groups(np.asarray(v, np.float64), float(merge_tol))
    f = rep[f]
    face_map = np.arange(f.shape[0])
    # 2. faces repeating a vertex (always), zero-area faces, duplicates
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    if drop_degenerate:
        keep[degenerate_faces(v, f)] = False
    f, face_map = f[keep], face_map[keep]
    if drop_duplicates and f.shape[0]:
        _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
        first = np.sort(first)
        f, face_map = f[first], face_map[first]
    if f.shape[0] == 0:
        raise MeshError("repair_mesh: no face left (every face is degenerate or collapsed by merge_tol)")
    # 3. split non-manifold edges and vertices into fans (new copies appended after the n_old vertices)
    source = np.arange(n_old)
    if split_nonmanifold:
        f, source = _split_fans(f, n_old)
    # 4. compact: unreferenced (merged-away, dropped, isolated) vertices go
    n_mid = source.size
    used = np.zeros(n_mid, dtype=bool)
    used[f.reshape(-1)] = True
    if not remove_unreferenced:
        used[:n_old] |= rep == np.arange(n_old)  # keep isolated input vertices, not merged-away duplicates
    kept = np.flatnonzero(used)
    renum = -np.ones(n_mid, dtype=np.int64)
    renum[kept] = np.arange(kept.size)
    new_to_old = source[kept]
    old_to_new = renum[rep]
    with warnings.catch_warnings():
        # unreferenced vertices the caller asked to keep were reported when the input was built
        if not remove_unreferenced:
            warnings.filterwarnings("ignore", message=r".*unreferenced vertex", category=MeshWarning)
        out = Mesh(v[new_to_old], renum[f], dtype=dtype)
    return RepairResult(out, old_to_new.astype(np.int64), new_to_old.astype(np.int64), face_map.astype(np.int64))
