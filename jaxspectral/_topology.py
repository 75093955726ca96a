"""Combinatorial structure of a triangle mesh, built once on the host with NumPy.

Everything here is integer data derived from the faces only. It is static (hashable, compared by a digest of
the faces) so that a :class:`~jaxspectral.Mesh` can carry it as pytree auxiliary data: two meshes with the same
faces share compiled functions.
"""

from __future__ import annotations

import hashlib
from functools import cached_property

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from ._errors import MeshError

__all__ = ["Topology"]


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


class Topology:
    """Static connectivity of a triangle mesh (manifold or not).

    Built from faces by :meth:`from_faces`; never mutated. Conventions: corner ``k`` of face ``f`` is
    ``faces[f, k]``; the edge *opposite* corner ``k`` joins ``faces[f, (k + 1) % 3]`` and ``faces[f, (k + 2) % 3]``.

    Any number of faces may share an edge: the operators sum over all of them (as libigl does). Attributes that
    assume at most two faces per edge (:attr:`edge_faces`, :attr:`edge_opposite`) raise :class:`MeshError`
    naming the edge on a non-manifold mesh; :meth:`require_manifold` and :meth:`require_oriented` give features
    that need a manifold the same clear error.

    Attributes
    ----------
    n_vertices : int
        Number of vertices ``n`` (including unreferenced ones).
    faces : np.ndarray, int32, shape (m, 3)
        Triangle vertex indices.
    edges : np.ndarray, int32, shape (E, 2)
        Unique undirected edges, ``edges[e, 0] < edges[e, 1]``, sorted lexicographically.
    face_edges : np.ndarray, int32, shape (m, 3)
        ``face_edges[f, k]`` is the edge opposite corner ``k`` of face ``f``.
    edge_face_counts : np.ndarray, int32, shape (E,)
        Number of faces incident to each edge: 1 on the boundary, 2 inside a manifold, 3 or more on a
        non-manifold edge (a duplicated face counts again).
    """

    def __init__(
        self,
        n_vertices: int,
        faces: np.ndarray,
        edges: np.ndarray,
        face_edges: np.ndarray,
        edge_face_counts: np.ndarray,
    ):
        object.__setattr__(self, "n_vertices", int(n_vertices))
        object.__setattr__(self, "faces", _readonly(faces.astype(np.int32)))
        object.__setattr__(self, "edges", _readonly(edges.astype(np.int32)))
        object.__setattr__(self, "face_edges", _readonly(face_edges.astype(np.int32)))
        object.__setattr__(self, "edge_face_counts", _readonly(edge_face_counts.astype(np.int32)))
        h = hashlib.sha1(np.int64(self.n_vertices).tobytes())
        h.update(self.faces.tobytes())
        object.__setattr__(self, "_digest", h.hexdigest())

    def __setattr__(self, name, value):
        raise AttributeError("Topology is immutable")

    # -- construction -------------------------------------------------------------------------------------------
    @classmethod
    def from_faces(cls, faces: np.ndarray, n_vertices: int) -> Topology:
        """Derive edges and incidences from faces with in-range indices and no repeated vertex in a face.

        Non-manifold edges, non-manifold vertices and duplicate faces are allowed (see :attr:`nonmanifold_edges`,
        :attr:`nonmanifold_vertices`, :attr:`duplicate_faces`); :class:`~jaxspectral.Mesh` reports them.
        """
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        m = faces.shape[0]
        # half-edge opposite corner k: (f[k+1], f[k+2])
        a = faces[:, [1, 2, 0]].reshape(-1)
        b = faces[:, [2, 0, 1]].reshape(-1)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        key = lo * n_vertices + hi
        uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        edges = np.stack([uniq // n_vertices, uniq % n_vertices], axis=1)
        return cls(n_vertices, faces, edges, inverse.reshape(m, 3), counts)

    # -- incidence -------------------------------------------------------------------------------------------------
    @cached_property
    def _half_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """All (face, corner) half-edges grouped by edge: ``order`` (3m,) flat corner ids ``3 f + k`` sorted by
        edge (stable: by face within an edge) and ``ptr`` (E + 1,), edge ``e`` owning ``order[ptr[e]:ptr[e+1]]``."""
        fe = self.face_edges.reshape(-1)
        order = np.argsort(fe, kind="stable")
        ptr = np.zeros(self.n_edges + 1, dtype=np.int64)
        np.cumsum(self.edge_face_counts, out=ptr[1:])
        return _readonly(order.astype(np.int64)), _readonly(ptr)

    def incident_faces(self, edge: int) -> np.ndarray:
        """The faces incident to edge ``edge`` (any number), ascending, int32."""
        order, ptr = self._half_edges
        return (order[ptr[edge] : ptr[edge + 1]] // 3).astype(np.int32)

    @cached_property
    def _two_sided(self) -> tuple[np.ndarray, np.ndarray]:
        order, ptr = self._half_edges
        first = order[ptr[:-1]]
        second = np.where(self.edge_face_counts >= 2, order[np.minimum(ptr[:-1] + 1, order.size - 1)], -1)
        corners = np.stack([first, second], axis=1)
        flat = self.faces.reshape(-1)
        edge_faces = np.where(corners >= 0, corners // 3, -1)
        edge_opposite = np.where(corners >= 0, flat[np.maximum(corners, 0)], -1)
        return _readonly(edge_faces.astype(np.int32)), _readonly(edge_opposite.astype(np.int32))

    @property
    def edge_faces(self) -> np.ndarray:
        """The (at most two) faces incident to each edge, int32 (E, 2), ``-1`` where an edge has only one face.

        Raises
        ------
        MeshError
            On a mesh with a non-manifold edge (more than two faces; see :meth:`incident_faces`).
        """
        self.require_manifold("edge_faces (two faces per edge)", vertices=False)
        return self._two_sided[0]

    @property
    def edge_opposite(self) -> np.ndarray:
        """The vertex opposite each edge in ``edge_faces[e, s]``, int32 (E, 2), ``-1`` on the boundary side.

        Raises
        ------
        MeshError
            On a mesh with a non-manifold edge.
        """
        self.require_manifold("edge_opposite (two faces per edge)", vertices=False)
        return self._two_sided[1]

    # -- defects -------------------------------------------------------------------------------------------------
    @cached_property
    def nonmanifold_edges(self) -> np.ndarray:
        """Indices (into :attr:`edges`) of edges shared by more than two faces, int32 (k,)."""
        return _readonly(np.flatnonzero(self.edge_face_counts > 2).astype(np.int32))

    @cached_property
    def corner_fans(self) -> np.ndarray:
        """Fan label of every corner, int32 (m, 3): two corners at one vertex share a label when their faces are
        joined around that vertex through edges with exactly two faces.

        A manifold vertex has one fan (a disc or half-disc of faces); a vertex where fans touch only at the vertex,
        or the end of a non-manifold edge, has several.
        """
        order, ptr = self._half_edges
        two = np.flatnonzero(self.edge_face_counts == 2)
        h1, h2 = order[ptr[two]], order[ptr[two] + 1]  # corner ids opposite the edge in each face
        f1, k1, f2, k2 = h1 // 3, h1 % 3, h2 // 3, h2 % 3
        flat = self.faces.reshape(-1)
        a1 = 3 * f1 + (k1 + 1) % 3  # the two edge-end corners in face 1 ...
        b1 = 3 * f1 + (k1 + 2) % 3
        a2 = 3 * f2 + (k2 + 1) % 3  # ... and in face 2 (same or opposite order)
        b2 = 3 * f2 + (k2 + 2) % 3
        same = flat[a1] == flat[a2]
        src = np.concatenate([a1, b1])
        dst = np.concatenate([np.where(same, a2, b2), np.where(same, b2, a2)])
        size = flat.size
        graph = scipy.sparse.coo_matrix((np.ones(src.size, np.int8), (src, dst)), shape=(size, size))
        _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
        return _readonly(labels.reshape(-1, 3).astype(np.int32))

    @cached_property
    def _fans_per_vertex(self) -> np.ndarray:
        flat = self.faces.reshape(-1).astype(np.int64)
        pairs = np.unique(flat * (3 * self.n_faces) + self.corner_fans.reshape(-1))
        return np.bincount(pairs // (3 * self.n_faces), minlength=self.n_vertices)

    @cached_property
    def nonmanifold_vertices(self) -> np.ndarray:
        """Vertices whose faces form more than one fan, not counting ends of non-manifold edges, int32 (k,).

        E.g. two cones touching at their apex, or two boundary loops touching at a vertex (a "bow tie").
        """
        bad = self._fans_per_vertex > 1
        bad[self.edges[self.nonmanifold_edges].reshape(-1)] = False
        return _readonly(np.flatnonzero(bad).astype(np.int32))

    @cached_property
    def duplicate_faces(self) -> np.ndarray:
        """Faces using the same three vertices as an earlier face (either orientation), ascending, int32 (d,)."""
        key = np.sort(self.faces, axis=1).astype(np.int64)
        n = max(self.n_vertices, 1)
        if n < 2**20:  # one int64 per face: much faster than unique rows
            key = (key[:, 0] * n + key[:, 1]) * n + key[:, 2]
            _, first = np.unique(key, return_index=True)
        else:
            _, first = np.unique(key, axis=0, return_index=True)
        dup = np.ones(self.n_faces, dtype=bool)
        dup[first] = False
        return _readonly(np.flatnonzero(dup).astype(np.int32))

    @property
    def is_manifold(self) -> bool:
        """No non-manifold edge and no non-manifold vertex (duplicate faces make their edges non-manifold)."""
        return self.nonmanifold_edges.size == 0 and self.nonmanifold_vertices.size == 0

    def _describe_edge(self, e: int) -> str:
        fs = self.incident_faces(e).tolist()
        shown = ", ".join(str(x) for x in fs[:8]) + (", ..." if len(fs) > 8 else "")
        return f"edge ({self.edges[e, 0]}, {self.edges[e, 1]}) is shared by {len(fs)} faces [{shown}]"

    def require_manifold(self, what: str, *, vertices: bool = True) -> None:
        """Raise :class:`MeshError` naming the first non-manifold edge (or vertex, when ``vertices``) for a
        feature ``what`` that needs a manifold mesh; do nothing on a manifold one."""
        remedy = "; repair first: jaxspectral.repair_mesh(mesh, split_nonmanifold=True) (keep its vertex maps)"
        nme = self.nonmanifold_edges
        if nme.size:
            raise MeshError(f"{what} needs a manifold mesh, but {nme.size} edge(s) are non-manifold: "
                            f"{self._describe_edge(int(nme[0]))}{remedy}")
        nmv = self.nonmanifold_vertices
        if vertices and nmv.size:
            v = int(nmv[0])
            raise MeshError(f"{what} needs a manifold mesh, but {nmv.size} vertex(es) are non-manifold: vertex {v} "
                            f"joins {self._fans_per_vertex[v]} fans of faces that touch only there{remedy}")

    def require_oriented(self, what: str) -> None:
        """Raise :class:`MeshError` unless the mesh is an edge-manifold whose faces are consistently oriented
        (every edge with two faces is traversed once in each direction), naming the first offending edge."""
        self.require_manifold(what, vertices=False)
        order, ptr = self._half_edges
        two = np.flatnonzero(self.edge_face_counts == 2)
        h1, h2 = order[ptr[two]], order[ptr[two] + 1]
        flat = self.faces.reshape(-1)
        src1 = flat[3 * (h1 // 3) + (h1 % 3 + 1) % 3]
        src2 = flat[3 * (h2 // 3) + (h2 % 3 + 1) % 3]
        bad = two[src1 == src2]
        if bad.size:
            e = int(bad[0])
            raise MeshError(f"{what} needs consistently oriented faces, but {bad.size} edge(s) are traversed in the "
                            f"same direction by both faces: edge ({self.edges[e, 0]}, {self.edges[e, 1]}) in faces "
                            f"{self.incident_faces(e).tolist()}; reorient them (e.g. trimesh.repair.fix_winding)")

    # -- derived, cached (pure functions of the immutable data) -------------------------------------------------
    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    @cached_property
    def boundary_edges(self) -> np.ndarray:
        """Indices (into :attr:`edges`) of edges with a single incident face, int32 (b,)."""
        return _readonly(np.flatnonzero(self.edge_face_counts == 1).astype(np.int32))

    @cached_property
    def boundary_loops(self) -> tuple[np.ndarray, ...]:
        """Boundary loops as ordered vertex index arrays, following the faces' orientation.

        Each loop lists its vertices once; the loop is closed implicitly (last vertex joins the first).
        Loops are sorted by length, longest first.

        Raises
        ------
        MeshError
            Where the loops are not defined: a boundary vertex with other than one incoming and one outgoing
            boundary edge (loops touching at a non-manifold vertex, faces on a non-manifold edge, or
            inconsistently oriented faces), named with its edges.
        """
        be = self.boundary_edges
        if be.size == 0:
            return ()
        # orient each boundary edge as it appears in its face: corner k -> edge (f[k+1], f[k+2])
        order, ptr = self._half_edges
        corner = order[ptr[be]]
        f, k = corner // 3, corner % 3
        src = self.faces[f, (k + 1) % 3].astype(np.int64)
        dst = self.faces[f, (k + 2) % 3].astype(np.int64)
        n_out = np.bincount(src, minlength=self.n_vertices)
        n_in = np.bincount(dst, minlength=self.n_vertices)
        bad = np.flatnonzero((n_out + n_in > 0) & ((n_out != 1) | (n_in != 1)))
        if bad.size:
            v = int(bad[0])
            touching = [(int(a), int(b)) for a, b in zip(src, dst, strict=True) if v in (a, b)][:8]
            raise MeshError(
                f"boundary loops are not defined: boundary vertex {v} has {n_in[v]} incoming and {n_out[v]} "
                f"outgoing boundary edge(s) {touching} ({bad.size} such vertices); a non-manifold vertex or edge "
                "there, or inconsistently oriented faces: jaxspectral.repair_mesh(mesh, split_nonmanifold=True) "
                "separates the loops (boundary_vertices works as is)"
            )
        nxt = np.full(self.n_vertices, -1, dtype=np.int64)
        nxt[src] = dst
        seen = np.zeros(self.n_vertices, dtype=bool)
        loops = []
        for start in src.tolist():
            if seen[start]:
                continue
            loop = []
            v = start
            while not seen[v]:
                loop.append(v)
                seen[v] = True
                v = int(nxt[v])
            loops.append(_readonly(np.asarray(loop, dtype=np.int32)))
        loops.sort(key=len, reverse=True)
        return tuple(loops)

    @cached_property
    def _components(self) -> tuple[int, np.ndarray]:
        n = self.n_vertices
        e = self.edges
        adj = scipy.sparse.coo_matrix((np.ones(e.shape[0]), (e[:, 0], e[:, 1])), shape=(n, n))
        count, labels = scipy.sparse.csgraph.connected_components(adj, directed=False)
        return int(count), _readonly(labels.astype(np.int32))

    @property
    def n_components(self) -> int:
        """Number of connected components of the vertex-edge graph (an unreferenced vertex counts as one)."""
        return self._components[0]

    @property
    def component_labels(self) -> np.ndarray:
        """Component label of every vertex, int32 (n,), labels ``0 .. n_components - 1``."""
        return self._components[1]

    @cached_property
    def referenced(self) -> np.ndarray:
        """Boolean mask (n,) of vertices used by at least one face."""
        mask = np.zeros(self.n_vertices, dtype=bool)
        mask[self.faces.reshape(-1)] = True
        return _readonly(mask)

    # -- hashing: by content digest, so equal faces share compiled functions ------------------------------------
    def __hash__(self) -> int:
        return hash(self._digest)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Topology) and other._digest == self._digest

    def __repr__(self) -> str:
        return (
            f"Topology(n_vertices={self.n_vertices}, n_faces={self.n_faces}, n_edges={self.n_edges}, "
            f"boundary_edges={self.boundary_edges.size}, n_components={self.n_components}, "
            f"nonmanifold_edges={self.nonmanifold_edges.size})"
        )
