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

__all__ = ["Topology"]


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


class Topology:
    """Static connectivity of a triangle mesh.

    Built from faces by :meth:`from_faces`; never mutated. Conventions: corner ``k`` of face ``f`` is
    ``faces[f, k]``; the edge *opposite* corner ``k`` joins ``faces[f, (k + 1) % 3]`` and ``faces[f, (k + 2) % 3]``.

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
    edge_faces : np.ndarray, int32, shape (E, 2)
        The (at most two) faces incident to each edge, ``-1`` where an edge has only one face (boundary).
    edge_opposite : np.ndarray, int32, shape (E, 2)
        The vertex opposite each edge in ``edge_faces[e, s]``, ``-1`` on the boundary side.
    """

    def __init__(
        self,
        n_vertices: int,
        faces: np.ndarray,
        edges: np.ndarray,
        face_edges: np.ndarray,
        edge_faces: np.ndarray,
        edge_opposite: np.ndarray,
    ):
        object.__setattr__(self, "n_vertices", int(n_vertices))
        object.__setattr__(self, "faces", _readonly(faces.astype(np.int32)))
        object.__setattr__(self, "edges", _readonly(edges.astype(np.int32)))
        object.__setattr__(self, "face_edges", _readonly(face_edges.astype(np.int32)))
        object.__setattr__(self, "edge_faces", _readonly(edge_faces.astype(np.int32)))
        object.__setattr__(self, "edge_opposite", _readonly(edge_opposite.astype(np.int32)))
        h = hashlib.sha1(np.int64(self.n_vertices).tobytes())
        h.update(self.faces.tobytes())
        object.__setattr__(self, "_digest", h.hexdigest())

    def __setattr__(self, name, value):
        raise AttributeError("Topology is immutable")

    # -- construction -------------------------------------------------------------------------------------------
    @classmethod
    def from_faces(cls, faces: np.ndarray, n_vertices: int) -> Topology:
        """Derive edges and incidences from validated faces (see :func:`jaxspectral.Mesh` for validation).

        Raises
        ------
        ValueError
            If an edge has more than two incident faces (callers turn this into a :class:`MeshError`).
        """
        faces = np.asarray(faces, dtype=np.int64)
        m = faces.shape[0]
        # half-edge opposite corner k: (f[k+1], f[k+2])
        a = faces[:, [1, 2, 0]].reshape(-1)
        b = faces[:, [2, 0, 1]].reshape(-1)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        key = lo * n_vertices + hi
        uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        edges = np.stack([uniq // n_vertices, uniq % n_vertices], axis=1)
        face_edges = inverse.reshape(m, 3)
        n_edges = edges.shape[0]
        if counts.max(initial=0) > 2:
            bad = np.flatnonzero(counts > 2)
            e = bad[0]
            fs = np.flatnonzero((face_edges == e).any(axis=1))
            raise ValueError(
                f"{bad.size} non-manifold edge(s): edge ({edges[e, 0]}, {edges[e, 1]}) is shared by "
                f"{counts[e]} faces {fs.tolist()[:8]}"
            )
        # incidence: sort half-edges by edge, first and second occurrence
        order = np.argsort(inverse, kind="stable")
        he_edge = inverse[order]
        first = np.ones(order.size, dtype=bool)
        first[1:] = he_edge[1:] != he_edge[:-1]
        edge_faces = -np.ones((n_edges, 2), dtype=np.int64)
        edge_opposite = -np.ones((n_edges, 2), dtype=np.int64)
        he_face, he_corner = order // 3, order % 3
        slot = np.where(first, 0, 1)
        edge_faces[he_edge, slot] = he_face
        edge_opposite[he_edge, slot] = faces[he_face, he_corner]
        return cls(n_vertices, faces, edges, face_edges, edge_faces, edge_opposite)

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
        return _readonly(np.flatnonzero(self.edge_faces[:, 1] < 0).astype(np.int32))

    @cached_property
    def boundary_loops(self) -> tuple[np.ndarray, ...]:
        """Boundary loops as ordered vertex index arrays, following the faces' orientation.

        Each loop lists its vertices once; the loop is closed implicitly (last vertex joins the first).
        Loops are sorted by length, longest first.
        """
        be = self.boundary_edges
        if be.size == 0:
            return ()
        # orient each boundary edge as it appears in its face: corner k -> edge (f[k+1], f[k+2])
        f = self.edge_faces[be, 0]
        k = np.argmax(self.face_edges[f] == be[:, None], axis=1)
        src = self.faces[f, (k + 1) % 3]
        dst = self.faces[f, (k + 2) % 3]
        nxt: dict[int, int] = {}
        for s, d in zip(src.tolist(), dst.tolist(), strict=True):
            nxt.setdefault(s, d)
        seen: set[int] = set()
        loops = []
        for start in src.tolist():
            if start in seen:
                continue
            loop = [start]
            seen.add(start)
            v = nxt.get(start)
            while v is not None and v not in seen:
                loop.append(v)
                seen.add(v)
                v = nxt.get(v)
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
            f"boundary_edges={self.boundary_edges.size}, n_components={self.n_components})"
        )
