"""Intrinsic Delaunay and robust (tufted-cover) Laplacians, differentiable through replayed edge flips.

Two Laplacian kinds beside the cotangent one of :mod:`._operators` (``laplacian(mesh, kind=...)``):

``"intrinsic_delaunay"``
    The cotangent Laplacian of the intrinsic Delaunay triangulation of the mesh (Bobenko & Springborn 2007):
    interior edges are flipped intrinsically until every cotangent weight is ``>= -1e-6``; boundary edges stay.
    Equals libigl's ``intrinsic_delaunay_cotmatrix``. Needs an oriented edge-manifold mesh.
``"robust"``
    Sharp & Crane 2020, "A Laplacian for Nonmanifold Triangle Meshes", as ``robust_laplacian.mesh_laplacian``:
    intrinsic mollification (``delta = mollify_factor * mean edge length``; every edge length grows by one
    global ``eps = max(0, max over corners (l_k - l_i - l_j) + delta)``, so every triangle inequality holds with
    margin ``delta``), the tufted cover (every face doubled, the copies glued around each edge in the angular order
    of robust_laplacian), intrinsic Delaunay flips on the cover, then cotangent stiffness and mass on the cover,
    halved. Works on any triangle mesh: non-manifold edges and vertices, duplicate faces, boundaries.

Two stages:

1. **Host (combinatorial, no gradient)**: :func:`intrinsic_triangulation` builds the cover and runs the flips
   in float64 NumPy from concrete positions. Flips run in rounds: each round flips a set of non-Delaunay edges
   no two of which share a face (the most negative weight first), so the flips of one round commute. The result,
   an :class:`IntrinsicTriangulation`, records the rounds and the final faces; it is cached per connectivity,
   positions, kind and factor.
2. **JAX (differentiable)**: the edge lengths are recomputed from the vertex positions: exact edge lengths,
   mollification, then one vectorised update per round, each new diagonal a smooth function of the five lengths
   of its two triangles (the law of cosines across the quad). Gradients flow through the mollified, flipped
   lengths into the stiffness and mass.

This module is the operator layer: it imports geometry, sparse and operator helpers, nothing from the eigensolvers.
``_operators.laplacian`` dispatches to it; it imports nothing from ``_operators`` (its helpers live in ``_geometry``).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from functools import partial
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._errors import MeshError
from ._geometry import (
    _MASS_TYPES,
    _NEXT,
    _PREV,
    MassType,
    _safe_sqrt,
    _voronoi_corner_areas,
    cotangents_from_squared_lengths,
    face_areas_from_squared_lengths,
)
from ._mesh import Mesh
from ._sparse import SparsityPattern, SymmetricSparse
from ._topology import Topology

__all__ = ["IntrinsicKind", "IntrinsicTriangulation", "intrinsic_triangulation", "intrinsic_laplacian"]

IntrinsicKind = Literal["intrinsic_delaunay", "robust"]
_KINDS = ("intrinsic_delaunay", "robust")

#: an edge is flipped while its cotangent weight ``(cot a + cot b) / 2`` is below ``-DELAUNAY_EPS`` (as
#: geometry-central's ``flipToDelaunay``, which robust_laplacian calls)
DELAUNAY_EPS = 1e-6

_CACHE: OrderedDict[tuple, IntrinsicTriangulation] = OrderedDict()
_CACHE_SIZE = 4

_BACK = np.array([0, 2, 1], np.int64)  # corner k of a face is corner _BACK[k] of its reversed copy


def _readonly(a: np.ndarray, dtype=np.int32) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=dtype)
    a.setflags(write=False)
    return a


# -- the triangulation record --------------------------------------------------------------------------------------


class IntrinsicTriangulation:
    """The combinatorics of an intrinsic Delaunay triangulation: host data, static (hashable by content).

    Built by :func:`intrinsic_triangulation`; passed to ``laplacian(mesh, kind=..., triangulation=...)`` to
    compute the matrices from any positions of the same mesh inside ``jit``/``grad``/``vmap``.

    Attributes
    ----------
    kind : {"intrinsic_delaunay", "robust"}
        The Laplacian it belongs to.
    mollify_factor : float
        The relative mollification (0 for ``intrinsic_delaunay``).
    topology : Topology
        The connectivity of the input mesh.
    faces : np.ndarray, int32, shape (mi, 3)
        Vertex indices of the intrinsic faces after the flips (``mi = 2 m`` on the tufted cover, ``m`` otherwise);
        a face may repeat a vertex (an intrinsic edge may be a loop).
    face_edges : np.ndarray, int32, shape (mi, 3)
        Intrinsic edge opposite each corner.
    edge_sides : np.ndarray, int32, shape (Ei, 2)
        The two flat corners ``3 f + k`` opposite each intrinsic edge (``-1`` on the free side of a boundary
        edge of ``intrinsic_delaunay``).
    edge_origin : np.ndarray, int32, shape (Ei,)
        The input edge (index into ``topology.edges``) whose length every intrinsic edge starts with.
    rounds : tuple of np.ndarray, int32, shape (r_i, 5)
        The flips, round by round: ``[e, e_ca, e_bc, e_ad, e_db]`` for a flip of edge ``e = ab`` between faces
        ``(c, a, b)`` and ``(d, b, a)`` into ``cd``. Edges flipped in one round share no face.
    pattern : SparsityPattern
        The off-diagonal pattern of the stiffness: vertex pairs joined by an intrinsic edge (loops excluded).
    n_flips : int
        Number of flips.
    """

    def __init__(self, kind: str, mollify_factor: float, topology: Topology, faces: np.ndarray,
                 face_edges: np.ndarray, edge_sides: np.ndarray, edge_origin: np.ndarray, rounds: list[np.ndarray]):
        self.kind = kind
        self.mollify_factor = float(mollify_factor)
        self.topology = topology
        self.faces = _readonly(faces)
        self.face_edges = _readonly(face_edges)
        self.edge_sides = _readonly(edge_sides)
        self.edge_origin = _readonly(edge_origin)
        self.rounds = tuple(_readonly(r) for r in rounds)
        n = topology.n_vertices
        h = self.edge_sides[:, 0].astype(np.int64)  # one corner opposite each edge gives its endpoints
        fl = self.faces.astype(np.int64)
        a, b = fl[h // 3, (h % 3 + 1) % 3], fl[h // 3, (h % 3 + 2) % 3]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        keep = np.flatnonzero(lo != hi)  # loops (an edge from a vertex to itself) add nothing to the stiffness
        key = lo[keep] * n + hi[keep]
        order = np.argsort(key, kind="stable")
        ks = key[order]
        head = np.ones(ks.size, bool)
        head[1:] = ks[1:] != ks[:-1]
        uniq = ks[head]
        self.pattern = SparsityPattern(n, uniq // n, uniq % n)
        self._sorted_edges = _readonly(keep[order])  # non-loop edges sorted by their pattern entry
        self._sorted_entries = _readonly(np.cumsum(head) - 1)
        corner_loop = (fl[:, _NEXT] == fl[:, _PREV]).reshape(-1)
        self._loop_corners = _readonly(np.flatnonzero(corner_loop))
        self._entry_corners = _readonly(np.flatnonzero(~corner_loop))
        entry = np.full(self.edge_sides.shape[0], -1, np.int64)
        entry[self._sorted_edges] = self._sorted_entries
        self._entry_ids = _readonly(entry[self.face_edges.reshape(-1)[self._entry_corners]])
        fv = self.faces.reshape(-1)
        lc = self._loop_corners.astype(np.int64)  # the loop's vertex: either end of the edge opposite the corner
        n_e = self.edge_origin.size
        total = self.n_flips
        size = max(64, -(-total // 16))  # one replay step per chunk of one round: few steps, little padding
        chunks = []
        for r in self.rounds:
            for s0 in range(0, r.shape[0], size):
                part = r[s0 : s0 + size].astype(np.int64)
                c = np.full((size, 6), n_e, np.int64)
                c[:, 0] = n_e + 1 + np.arange(size)  # distinct out-of-range targets: dropped
                c[: part.shape[0], 0] = part[:, 0]
                c[: part.shape[0], 1:] = part
                chunks.append(c)
        chunk_arr = np.stack(chunks) if chunks else np.zeros((0, size, 6), np.int64)
        self._host_arrays = {
            "edges": topology.edges, "input_face_edges": topology.face_edges, "edge_origin": self.edge_origin,
            "chunks": _readonly(chunk_arr), "face_edges": self.face_edges, "edge_sides": self.edge_sides,
            "sorted_edges": self._sorted_edges, "sorted_entries": self._sorted_entries,
            "rows": self.pattern.rows, "cols": self.pattern.cols, "faces": self.faces,
            "loop_corners": self._loop_corners, "loop_vertices": _readonly(fv[lc - lc % 3 + (lc % 3 + 1) % 3]),
            "entry_corners": self._entry_corners, "entry_ids": self._entry_ids,
        }
        self._device: dict | None = None
        digest = hashlib.sha1(f"{kind}:{self.mollify_factor!r}:{topology._digest}".encode())
        for arr in (self.faces, self.face_edges, self.edge_sides, self.edge_origin, *self.rounds):
            digest.update(np.int64(arr.size).tobytes())
            digest.update(arr.tobytes())
        self._digest = digest.hexdigest()

    @property
    def _meta(self) -> tuple:
        """Static shape data of the replay: triangulations with equal ``_meta`` share one compilation."""
        return (self.topology.n_vertices, self.mollify_factor, self.scale, bool(np.any(self.edge_sides[:, 1] < 0)),
                self.pattern.n_offdiag, self.faces.shape[0], self.edge_origin.size,
                self._host_arrays["chunks"].shape, self._loop_corners.size)

    def _arrays(self, xp) -> dict:
        """The index arrays of the replay, as NumPy (``xp=np``) or device arrays (``jax.numpy``, cached)."""
        if xp is np:
            return self._host_arrays
        if self._device is None:
            with jax.ensure_compile_time_eval():  # concrete device arrays, also when first asked inside a trace
                self._device = jax.tree_util.tree_map(jax.device_put, self._host_arrays)
        return self._device

    @property
    def n_flips(self) -> int:
        """Number of edge flips (all rounds)."""
        return int(sum(r.shape[0] for r in self.rounds))

    @property
    def scale(self) -> float:
        """0.5 on the tufted cover (each input face appears twice), else 1."""
        return 0.5 if self.kind == "robust" else 1.0

    def delaunay_violations(self, vertices: np.ndarray) -> int:
        """How many intrinsic edges are not Delaunay when these flips are replayed at other positions.

        Parameters
        ----------
        vertices : array, shape (n, 3)
            Positions of the same mesh (any float dtype; evaluated in float64 NumPy, host).

        Returns
        -------
        int
            The number of flippable edges with cotangent weight ``< -1e-6``: 0 at the positions the triangulation
            was built from; after an optimisation step a positive count means the flips should be recomputed
            (:func:`intrinsic_triangulation`).
        """
        v = np.asarray(vertices, dtype=np.float64)
        q = _replay_lengths(v, self._arrays(np), self._meta, np)
        l2 = q[self.face_edges]
        w = _edge_weights_np(l2, self.face_edges, q.size)
        interior = np.bincount(self.face_edges.reshape(-1), minlength=q.size) == 2  # boundary edges never flip
        return int(np.count_nonzero(interior & (w < -DELAUNAY_EPS)))

    def invalid_flips(self, vertices: np.ndarray) -> int:
        """How many replayed flips are across a quad that is not convex at other positions.

        Parameters
        ----------
        vertices : array, shape (n, 3)
            Positions of the same mesh (evaluated in float64 NumPy, host).

        Returns
        -------
        int
            The number of flips whose quad has an angle sum ``>= pi`` at an end of the old diagonal: 0 at the
            build positions. While it is 0 the replayed triangulation is an intrinsic triangulation of the surface
            at ``vertices`` (same metric, same total area); past that the replayed lengths describe a slightly
            different metric, and the flips should be recomputed.
        """
        v = np.asarray(vertices, dtype=np.float64)
        q = _replay_lengths(v, self._arrays(np), self._meta, np, check=True)
        return int(q[1])

    def __hash__(self) -> int:
        return hash(self._digest)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, IntrinsicTriangulation) and other._digest == self._digest

    def __repr__(self) -> str:
        return (f"IntrinsicTriangulation(kind={self.kind!r}, mollify_factor={self.mollify_factor}, "
                f"n_faces={self.faces.shape[0]}, n_edges={self.edge_origin.size}, n_flips={self.n_flips}, "
                f"rounds={len(self.rounds)})")


def _edge_weights_np(l2: np.ndarray, face_edges: np.ndarray, n_edges: int) -> np.ndarray:
    cot = cotangents_from_squared_lengths(l2, xp=np)
    return np.bincount(face_edges.reshape(-1), weights=0.5 * cot.reshape(-1), minlength=n_edges)


# -- host: cover and flips -------------------------------------------------------------------------------------------


def _mollify_np(le: np.ndarray, face_edges: np.ndarray, factor: float) -> np.ndarray:
    delta = factor * le.mean()
    lf = le[face_edges]
    eps = max(0.0, float(np.max(lf - lf[:, _NEXT] - lf[:, _PREV])) + delta)
    return le + eps


#: ``3 f + (k + 1) % 3 - (3 f + k)`` per corner ``k``: the next corner of a face in flat corner ids
_NEXT_STEP = np.array([1, 1, -2])


def _edge_angles(v: np.ndarray, tail: np.ndarray, tip: np.ndarray, opp: np.ndarray) -> np.ndarray:
    """robust_laplacian's angle of the face with opposite vertex ``opp`` around edge ``tail -> tip``
    (geometry-central's ``Vector3::buildTangentBasis`` of the edge vector, ``atan2`` of the out-vector; the basis
    ``x = unit(test x u)``, ``y = u x x`` is orthonormal, and ``atan2`` needs no unit out-vector)."""
    vt = v[tail]
    d = v[tip] - vt
    u0, u1, u2 = (d / np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]).T
    swap = np.abs(u0) > 0.9
    # x = test x u with test = e_x, or e_y where u is near e_x
    x0 = np.where(swap, u2, 0.0)
    x1 = np.where(swap, 0.0, -u2)
    x2 = np.where(swap, -u0, u1)
    s = 1.0 / np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    x0, x1, x2 = x0 * s, x1 * s, x2 * s
    o0, o1, o2 = (v[opp] - vt).T
    ox = x0 * o0 + x1 * o1 + x2 * o2
    oy = (u1 * x2 - u2 * x1) * o0 + (u2 * x0 - u0 * x2) * o1 + (u0 * x1 - u1 * x0) * o2  # y = u x x
    return np.arctan2(oy, ox)


def _tufted_cover(v: np.ndarray, topology: Topology, stacked: bool = False
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The tufted cover's connectivity: faces (2m, 3), corner -> edge (6m,), edge -> its two corners (3m, 2),
    edge -> input edge (3m,). Face ``f + m`` is face ``f`` reversed; around every input edge the incident faces
    are ordered by decreasing angle (robust_laplacian's order) and glued cyclically, the sheet of each face that
    runs against the edge's direction (as in its first face) to the next face's sheet that runs along it.

    Ties (copies of one triangle have equal angles) go by face index (robust_laplacian's order), or, with
    ``stacked``, by face index along the edge's reference direction and by decreasing index against it: for faces
    given as sorted vertex triples in lexicographic order (copies consecutive and equally oriented) the copies then
    form the same stack at all three of their edges, so the cover does not depend on the labels of the points
    (the point-cloud Laplacian's permutation and rigid-motion invariance)."""
    f = topology.faces.astype(np.int64)
    m = f.shape[0]
    order, ptr = topology._half_edges  # corner ids 3 f + k grouped by edge, by face within an edge
    counts = topology.edge_face_counts.astype(np.int64)
    n_e = counts.size
    edge_of = np.repeat(np.arange(n_e), counts)
    first = order[ptr[:-1]]
    tail = f[first // 3, (first % 3 + 1) % 3]
    tip = f[first // 3, (first % 3 + 2) % 3]
    h = order.astype(np.int64)
    nm = counts[edge_of] > 2
    if nm.any():
        ang = np.zeros(h.size)
        hn = h[nm]
        if stacked:  # copies of a face are consecutive equal rows: one angle per distinct face and edge
            head = np.ones(m, bool)
            head[1:] = np.any(f[1:] != f[:-1], axis=1)
            rep = np.maximum.accumulate(np.where(head, np.arange(m), 0))
            key = 3 * rep[hn // 3] + hn % 3  # the same corner of the first copy
            en = edge_of[nm]
            # within an edge the corners are ordered by face, so the copies' corners are adjacent
            new = np.ones(hn.size, bool)
            new[1:] = (key[1:] != key[:-1]) | (en[1:] != en[:-1])
            src_pos = np.maximum.accumulate(np.where(new, np.arange(hn.size), 0))
            sel = np.flatnonzero(new)
            a = _edge_angles(v, tail[en[sel]], tip[en[sel]], f[hn[sel] // 3, hn[sel] % 3])
            full = np.empty(hn.size)
            full[sel] = a
            ang[nm] = full[src_pos]
        else:
            ang[nm] = _edge_angles(v, tail[edge_of[nm]], tip[edge_of[nm]], f[hn // 3, hn % 3])
        if stacked:
            fi0, ki0 = h // 3, h % 3
            tie = np.where(f[fi0, (ki0 + 1) % 3] == tail[edge_of], fi0, -fi0)
        else:
            tie = np.arange(h.size)
        perm = np.lexsort((tie, -ang, edge_of))
        h = h[perm]
    pos = np.arange(h.size)
    nxt = pos + 1
    last = ptr[1:] - 1  # the last corner of each edge's group wraps round to its first
    nxt[last] = ptr[:-1]
    fi, ki = h // 3, h % 3
    along = f.reshape(-1)[h + _NEXT_STEP[ki]] == np.repeat(tail, counts)
    front = 3 * fi + ki
    back = 3 * (fi + m) + _BACK[ki]
    s_true = np.where(along, front, back)
    s_false = np.where(along, back, front)
    edge_he = np.stack([s_false, s_true[nxt]], axis=1)
    he_edge = np.empty(6 * m, np.int64)
    he_edge[edge_he[:, 0]] = pos
    he_edge[edge_he[:, 1]] = pos
    faces = np.concatenate([f, f[:, [0, 2, 1]]])
    return faces, he_edge, edge_he, edge_of


def _plain_structure(topology: Topology) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The input mesh as an intrinsic triangulation (boundary edges get corner -1 on their free side)."""
    topology.require_oriented("kind='intrinsic_delaunay' (intrinsic edge flips)")
    order, ptr = topology._half_edges
    counts = topology.edge_face_counts
    first = order[ptr[:-1]]
    second = np.where(counts >= 2, order[np.minimum(ptr[:-1] + 1, order.size - 1)], -1)
    edge_he = np.stack([first, second], axis=1).astype(np.int64)
    return (topology.faces.astype(np.int64), topology.face_edges.reshape(-1).astype(np.int64), edge_he,
            np.arange(topology.n_edges))


def _flip_np(q_ab, q_bc, q_ca, q_ad, q_db, xp=np):
    """Squared length of the new diagonal ``cd`` of the quad ``(c, a, b) + (d, b, a)`` from the five squared
    lengths: ``|cd|^2 = |ca|^2 + |ad|^2 - 2 |ca| |ad| cos(angle at a)`` with the angle at ``a`` the sum of the two
    triangles' angles there; with ``n = 2 |ab| |ca| cos`` (law of cosines) and ``D = n^2 tan^2 = 16 A^2``
    per triangle this is ``|ca|^2 + |ad|^2 - (n1 n2 - sqrt(D1 D2)) / (2 |ab|^2)``: smooth where both triangles
    are non-degenerate, and cheap to differentiate."""
    n1 = q_ca + q_ab - q_bc
    n2 = q_ad + q_ab - q_db
    d12 = xp.maximum(4.0 * q_ab * q_ca - n1 * n1, 0.0) * xp.maximum(4.0 * q_ab * q_ad - n2 * n2, 0.0)
    return q_ca + q_ad - (n1 * n2 - _safe_sqrt(d12, xp)) / (2.0 * q_ab)


def _convex_np(q_ab, q_bc, q_ca, q_ad, q_db) -> np.ndarray:
    """Whether the quad ``(c, a, b) + (d, b, a)`` is strictly convex: the angle sums at ``a`` and ``b`` are below
    pi, i.e. ``sin(t1 + t2) > 0`` there (``A1 n2 + n1 A2 > 0`` with the law-of-cosines numerators ``n``)."""
    a1 = face_areas_from_squared_lengths(np.stack([q_ab, q_bc, q_ca], axis=-1), np)
    a2 = face_areas_from_squared_lengths(np.stack([q_ab, q_db, q_ad], axis=-1), np)
    at_a = a1 * (q_ad + q_ab - q_db) + (q_ca + q_ab - q_bc) * a2
    at_b = a1 * (q_db + q_ab - q_ad) + (q_bc + q_ab - q_ca) * a2
    return (at_a > 0) & (at_b > 0)


def _flip_to_delaunay(q: np.ndarray, faces: np.ndarray, he_edge: np.ndarray, edge_he: np.ndarray
                      ) -> list[np.ndarray]:
    """Flip (in place) until every edge weight is ``>= -DELAUNAY_EPS``; returns the rounds."""
    mi, n_e = faces.shape[0], edge_he.shape[0]
    rounds: list[np.ndarray] = []
    cand = np.flatnonzero(edge_he[:, 1] >= 0)
    facemin = np.full(mi, np.iinfo(np.int64).max, np.int64)
    mark = np.zeros(n_e, bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        while cand.size:
            h = edge_he[cand]  # (c, 2) corners opposite the edge
            fc = h // 3
            ok = fc[:, 0] != fc[:, 1]
            if 2 * cand.size > mi:  # most faces involved: cotangents of all corners at once
                l2 = q[he_edge].reshape(-1, 3)
                area = face_areas_from_squared_lengths(l2, np)
                cot = ((l2.sum(axis=1, keepdims=True) - 2.0 * l2) / (4.0 * area[:, None])).reshape(-1)
                w = 0.5 * (cot[h[:, 0]] + cot[h[:, 1]])
            else:  # cotangent of each side's corner, from its face's squared lengths
                l2 = q[he_edge[(3 * fc)[..., None] + np.arange(3)]]  # (c, 2, 3)
                l_opp = np.take_along_axis(l2, (h % 3)[..., None], axis=2)[..., 0]
                area = face_areas_from_squared_lengths(l2.reshape(-1, 3), np).reshape(fc.shape)
                cot = (l2.sum(axis=2) - 2.0 * l_opp) / (4.0 * area)
                w = 0.5 * (cot[:, 0] + cot[:, 1])
            bad = ok & (w < -DELAUNAY_EPS)
            if not bad.any():
                break
            eb, wb, fb = cand[bad], w[bad], fc[bad]
            rank = np.empty(eb.size, np.int64)
            rank[np.argsort(wb, kind="stable")] = np.arange(eb.size)
            np.minimum.at(facemin, fb[:, 0], rank)
            np.minimum.at(facemin, fb[:, 1], rank)
            sel = (facemin[fb[:, 0]] == rank) & (facemin[fb[:, 1]] == rank)
            facemin[fb.reshape(-1)] = np.iinfo(np.int64).max
            es = eb[sel]
            h1, h2 = edge_he[es, 0], edge_he[es, 1]
            f1, k1, f2, k2 = h1 // 3, h1 % 3, h2 // 3, h2 % 3
            c1_a, c1_b = 3 * f1 + (k1 + 1) % 3, 3 * f1 + (k1 + 2) % 3  # corners at a and b in (c, a, b)
            c2_b, c2_a = 3 * f2 + (k2 + 1) % 3, 3 * f2 + (k2 + 2) % 3  # corners at b and a in (d, b, a)
            e_bc, e_ca, e_ad, e_db = he_edge[c1_a], he_edge[c1_b], he_edge[c2_b], he_edge[c2_a]
            new = _flip_np(q[es], q[e_bc], q[e_ca], q[e_ad], q[e_db])
            good = np.isfinite(new)
            if not good.all():
                es, h1, h2, f1, k1, f2, k2 = (x[good] for x in (es, h1, h2, f1, k1, f2, k2))
                c1_a, c1_b, c2_b, c2_a = c1_a[good], c1_b[good], c2_b[good], c2_a[good]
                e_bc, e_ca, e_ad, e_db, new = e_bc[good], e_ca[good], e_ad[good], e_db[good], new[good]
            if es.size:
                # which side slot of each quad edge holds the corner that moves (read before any write)
                s_ad = (edge_he[e_ad, 1] == c2_b).astype(np.int64)
                s_ca = (edge_he[e_ca, 1] == c1_b).astype(np.int64)
                s_bc = (edge_he[e_bc, 1] == c1_a).astype(np.int64)
                s_db = (edge_he[e_db, 1] == c2_a).astype(np.int64)
                va, vb, vc, vd = faces[f1, (k1 + 1) % 3], faces[f1, (k1 + 2) % 3], faces[f1, k1], faces[f2, k2]
                faces[f1] = np.stack([vc, va, vd], axis=1)
                faces[f2] = np.stack([vd, vb, vc], axis=1)
                he_edge[3 * f1], he_edge[3 * f1 + 1], he_edge[3 * f1 + 2] = e_ad, es, e_ca
                he_edge[3 * f2], he_edge[3 * f2 + 1], he_edge[3 * f2 + 2] = e_bc, es, e_db
                edge_he[es, 0], edge_he[es, 1] = 3 * f1 + 1, 3 * f2 + 1
                edge_he[e_ad, s_ad] = 3 * f1
                edge_he[e_ca, s_ca] = 3 * f1 + 2
                edge_he[e_bc, s_bc] = 3 * f2
                edge_he[e_db, s_db] = 3 * f2 + 2
                q[es] = np.maximum(new, 0.0)
                rounds.append(np.stack([es, e_ca, e_bc, e_ad, e_db], axis=1))
            for x in (eb[~sel], e_bc, e_ca, e_ad, e_db):
                mark[x] = True
            cand = np.flatnonzero(mark)
            mark[cand] = False
    return rounds


def _concrete_vertices(mesh: Mesh, what: str) -> np.ndarray:
    if isinstance(mesh.vertices, jax.core.Tracer):
        raise TypeError(
            f"{what} computes its edge flips on the host from concrete vertex positions, but mesh.vertices is a "
            "traced value (inside jit, grad or vmap); compute tri = jaxspectral.intrinsic_triangulation(mesh, "
            "kind=...) outside, then call laplacian(mesh, kind=..., triangulation=tri) inside"
        )
    return np.asarray(mesh.vertices, dtype=np.float64)


def _check_kind(kind: str, mollify_factor: float) -> float:
    if kind not in _KINDS:
        raise ValueError(f"unknown intrinsic Laplacian kind {kind!r}; expected one of {_KINDS}")
    factor = float(mollify_factor)
    if not np.isfinite(factor) or factor < 0:
        raise ValueError(f"mollify_factor must be a finite number >= 0; got {mollify_factor!r}")
    return factor if kind == "robust" else 0.0


def intrinsic_triangulation(
    mesh: Mesh, kind: IntrinsicKind = "robust", mollify_factor: float = 1e-5
) -> IntrinsicTriangulation:
    """Compute the intrinsic Delaunay flips of a mesh (host, NumPy float64; no gradient).

    Parameters
    ----------
    mesh : Mesh
        Vertices (n, 3) with concrete values (not inside ``jit``/``grad``), faces (m, 3).
    kind : {"robust", "intrinsic_delaunay"}
        ``"robust"``: mollify, build the tufted cover, flip on it (any triangle mesh).
        ``"intrinsic_delaunay"``: flip the mesh itself (oriented edge-manifold meshes; boundary edges stay).
    mollify_factor : float
        ``delta = mollify_factor * mean edge length`` (``"robust"`` only; 0 disables the mollification, as in
        robust_laplacian).

    Returns
    -------
    IntrinsicTriangulation
        Cached per connectivity, positions, kind and factor (a few recent ones are kept).

    Raises
    ------
    TypeError
        If ``mesh.vertices`` is a tracer.
    MeshError
        For ``"intrinsic_delaunay"`` on a non-manifold or inconsistently oriented mesh (use ``"robust"``).
    ValueError
        For an unknown ``kind`` or a negative / non-finite ``mollify_factor``.
    """
    factor = _check_kind(kind, mollify_factor)
    v = _concrete_vertices(mesh, f"kind={kind!r}")
    topo = mesh.topology
    key = (topo._digest, kind, factor, hashlib.sha1(np.ascontiguousarray(v).tobytes()).hexdigest())
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    e = topo.edges
    le2 = np.sum((v[e[:, 1]] - v[e[:, 0]]) ** 2, axis=1)
    if kind == "robust":
        faces, he_edge, edge_he, origin = _tufted_cover(v, topo)
        le = np.sqrt(le2)
        q = (_mollify_np(le, topo.face_edges, factor) if factor > 0 else le) ** 2
    else:
        faces, he_edge, edge_he, origin = _plain_structure(topo)
        q = le2
    q = q[origin].copy()
    rounds = _flip_to_delaunay(q, faces, he_edge, edge_he)
    tri = IntrinsicTriangulation(kind, factor, topo, faces, he_edge.reshape(-1, 3), edge_he, origin, rounds)
    _CACHE[key] = tri
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return tri


# -- JAX: replay and assembly -----------------------------------------------------------------------------------------


def _replay_lengths(vertices, arrays: dict, meta: tuple, xp=jnp, check: bool = False):
    """Squared lengths (Ei,) of the intrinsic edges at ``vertices``: input lengths, mollification, the flips.

    ``arrays`` are :meth:`IntrinsicTriangulation._arrays` (NumPy or device arrays), ``meta`` its static
    :meth:`IntrinsicTriangulation._meta`; ``xp`` is ``jax.numpy`` (differentiable) or ``numpy``. With ``check``
    (NumPy only) returns ``(q, number of flips across a non-convex quad)``."""
    factor = meta[1]
    e = arrays["edges"]
    d = vertices[e[:, 1]] - vertices[e[:, 0]]
    le2 = xp.sum(d * d, axis=1)
    if factor > 0:
        le = _safe_sqrt(le2, xp)
        delta = factor * xp.mean(le)
        lf = le[arrays["input_face_edges"]]
        eps = xp.maximum(xp.max(lf - lf[:, _NEXT] - lf[:, _PREV]) + delta, 0.0)
        le2 = (le + eps) ** 2
    n_e = arrays["edge_origin"].shape[0]
    q = le2[arrays["edge_origin"]]
    chunks = arrays["chunks"]
    if chunks.shape[0] == 0:
        return (q, 0) if check else q
    # one extra slot (index n_e, length 1) that padding rows read; their writes go out of range and are dropped
    q = xp.concatenate([q, xp.ones(1, q.dtype)])
    if xp is np:
        bad = 0
        for c in chunks:
            five = [q[c[:, j]] for j in (1, 3, 2, 4, 5)]
            new = np.maximum(_flip_np(*five), 0.0)
            keep = c[:, 0] < n_e
            q[c[keep, 0]] = new[keep]
            if check:
                bad += int(np.count_nonzero(keep & ~_convex_np(*five)))
        return (q[:n_e], bad) if check else q[:n_e]

    def step(q, c):
        new = jnp.maximum(_flip_np(*(q[c[:, j]] for j in (1, 3, 2, 4, 5)), xp=jnp), 0.0)
        return q.at[c[:, 0]].set(new, mode="drop", unique_indices=True), None

    q, _ = jax.lax.scan(step, q, chunks)
    return q[:n_e]


@partial(jax.jit, static_argnames=("meta", "mass"))
def _intrinsic_values(vertices: Float[Array, "n 3"], arrays: dict, meta: tuple, mass: MassType
                      ) -> tuple[Array, Array, Array, Array]:
    """Values of the stiffness (diag (n,), offdiag (p,)) and mass (diag (n,), offdiag (p,) or (0,))."""
    n, _, scale, boundary, p = meta[0], meta[1], meta[2], meta[3], meta[4]
    q = _replay_lengths(vertices, arrays, meta)
    l2 = q[arrays["face_edges"]]
    areas = face_areas_from_squared_lengths(l2)
    cot = cotangents_from_squared_lengths(l2, areas).reshape(-1)
    sides = arrays["edge_sides"]
    if boundary:  # intrinsic_delaunay on a mesh with boundary: one side of a boundary edge is -1
        w_edge = cot[sides[:, 0]] + jnp.where(sides[:, 1] >= 0, cot[jnp.maximum(sides[:, 1], 0)], 0.0)
    else:
        w_edge = cot[sides[:, 0]] + cot[sides[:, 1]]
    w = jax.ops.segment_sum((0.5 * scale) * w_edge[arrays["sorted_edges"]], arrays["sorted_entries"],
                            num_segments=p, indices_are_sorted=True)
    diag = (jax.ops.segment_sum(w, arrays["rows"], num_segments=n, indices_are_sorted=True)
            + jax.ops.segment_sum(w, arrays["cols"], num_segments=n))
    fv = arrays["faces"].reshape(-1)
    if mass == "fem":
        a = jnp.broadcast_to(scale * areas[:, None], l2.shape).reshape(-1)
        mdiag = jax.ops.segment_sum(a / 6.0, fv, num_segments=n)
        # a loop edge joins a vertex to itself: both of its off-diagonal terms land on that vertex's diagonal
        mdiag = mdiag + jax.ops.segment_sum(a[arrays["loop_corners"]] / 6.0, arrays["loop_vertices"],
                                            num_segments=n)
        moff = jax.ops.segment_sum(a[arrays["entry_corners"]] / 12.0, arrays["entry_ids"], num_segments=p)
        return diag, -w, mdiag, moff
    if mass == "lumped":
        corner = jnp.broadcast_to(areas[:, None] / 3.0, l2.shape)
    else:
        corner = _voronoi_corner_areas(l2, areas)
    mdiag = jax.ops.segment_sum(scale * corner.reshape(-1), fv, num_segments=n)
    return diag, -w, mdiag, jnp.zeros(0, l2.dtype)


def intrinsic_laplacian(
    mesh: Mesh,
    mass: MassType = "lumped",
    kind: IntrinsicKind = "robust",
    mollify_factor: float = 1e-5,
    triangulation: IntrinsicTriangulation | None = None,
) -> tuple[SymmetricSparse, SymmetricSparse]:
    """Stiffness and mass of an intrinsic Delaunay triangulation (``laplacian(mesh, kind=...)``'s engine).

    Parameters
    ----------
    mesh : Mesh
        Vertices (n, 3) float32/float64, faces (m, 3).
    mass : {"lumped", "voronoi", "fem"}
        As :func:`jaxspectral.laplacian`, on the intrinsic faces.
    kind, mollify_factor
        As :func:`intrinsic_triangulation`.
    triangulation : IntrinsicTriangulation, optional
        Precomputed flips (needed inside ``jit``/``grad``/``vmap``); by default computed (cached) from the
        concrete positions.

    Returns
    -------
    stiffness, mass : SymmetricSparse, shape (n, n)
        PSD stiffness on ``triangulation.pattern``; mass diagonal (``lumped``/``voronoi``) or on the pattern.
    """
    if mass not in _MASS_TYPES:
        raise ValueError(f"unknown mass type {mass!r}; expected one of {_MASS_TYPES}")
    factor = _check_kind(kind, mollify_factor)
    if triangulation is None:
        triangulation = intrinsic_triangulation(mesh, kind, factor)
    elif not isinstance(triangulation, IntrinsicTriangulation):
        raise TypeError(f"triangulation must be an IntrinsicTriangulation; got {type(triangulation).__name__}")
    elif (triangulation.kind, triangulation.mollify_factor) != (kind, factor):
        raise ValueError(
            f"triangulation was built for kind={triangulation.kind!r}, mollify_factor="
            f"{triangulation.mollify_factor}, not kind={kind!r}, mollify_factor={factor}"
        )
    elif triangulation.topology != mesh.topology:
        raise MeshError("triangulation was built for a mesh with other faces: rebuild it for this mesh")
    tri = triangulation
    diag, off, mdiag, moff = _intrinsic_values(mesh.vertices, tri._arrays(jnp), tri._meta, mass)
    mpattern = tri.pattern if mass == "fem" else SparsityPattern.diagonal(tri.topology.n_vertices)
    return SymmetricSparse(tri.pattern, diag, off), SymmetricSparse(mpattern, mdiag, moff)
