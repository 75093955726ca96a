r"""Quality-improving extrinsic edge flips: a better triangulation of the same vertices (host, NumPy).

An edge ``(a, b)`` shared by the faces ``(a, b, c)`` and ``(b, a, d)`` is replaced by the edge ``(c, d)``
(faces ``(c, a, d)`` and ``(d, b, c)``) when that raises the worse of the two triangles' aspect-ratio quality
``q = 4 sqrt(3) A / (l_0^2 + l_1^2 + l_2^2)`` (1 equilateral, 0 degenerate; as
:func:`jaxspectral.triangle_quality`). The vertex positions are never moved; only the connectivity changes. A flip
replaces the two triangles by the other two triangles over the same four vertices, so it leaves the surface exactly
where it was when they are coplanar and moves it by a tetrahedron otherwise: ``max_angle`` bounds the dihedral
angle of the flipped pairs (and of the new pairs: no fold), and ``max_volume`` the tetrahedron's volume relative
to the cube of the mean edge length.

Greedy, worst first: the edges are visited from the one whose adjacent faces have the lowest quality up, each
accepted flip puts the four edges around it back in the queue. Every accepted flip strictly raises the minimum of
the pair's qualities, so the sorted vector of face qualities rises lexicographically and the loop ends; the
minimum quality of the mesh never decreases.

Not provided by the libraries at hand: libigl's Python bindings (2.6) have intrinsic Delaunay flips
(``intrinsic_delaunay_triangulation``: edge lengths, no embedding) and edge collapses, not extrinsic flips;
gpytoolbox's ``remesh_botsch`` moves and adds vertices.
"""

from __future__ import annotations

import heapq
import math
from typing import Any, NamedTuple

import numpy as np

__all__ = ["FlipResult", "improve_triangulation"]


class FlipResult(NamedTuple):
    """Result of :func:`improve_triangulation`.

    ``faces`` (m, 3) int64, the new triangulation (same vertices, same number of faces, orientation kept);
    ``n_flips``: flips made; ``min_quality_before`` / ``min_quality_after``: the mesh's worst face quality;
    ``max_volume``: the largest tetrahedron volume a flip swept (0 when every flipped pair was coplanar), in units
    of the mean edge length cubed."""

    faces: np.ndarray
    n_flips: int
    min_quality_before: float
    min_quality_after: float
    max_volume: float


def _sub(p: tuple[float, ...], q: tuple[float, ...]) -> tuple[float, float, float]:
    return (p[0] - q[0], p[1] - q[1], p[2] - q[2])


def _cross(x: tuple[float, ...], y: tuple[float, ...]) -> tuple[float, float, float]:
    return (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])


def _dot(x: tuple[float, ...], y: tuple[float, ...]) -> float:
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


def _quality_normal(p0: tuple[float, ...], p1: tuple[float, ...], p2: tuple[float, ...]
                    ) -> tuple[float, tuple[float, float, float] | None]:
    """Quality of triangle ``(p0, p1, p2)`` and its unit normal (None when degenerate); plain floats (the loop
    visits single triangles, where NumPy's per-call overhead dominates)."""
    e0, e1, e2 = _sub(p1, p0), _sub(p2, p1), _sub(p0, p2)
    x = _cross(e0, _sub(p2, p0))
    nrm = math.sqrt(_dot(x, x))
    s = _dot(e0, e0) + _dot(e1, e1) + _dot(e2, e2)
    if nrm == 0.0 or s == 0.0:
        return 0.0, None
    return 2.0 * math.sqrt(3.0) * nrm / s, (x[0] / nrm, x[1] / nrm, x[2] / nrm)


def _face_qualities(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    p = v[f]
    x = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    s = sum(np.sum((p[:, (k + 1) % 3] - p[:, k]) ** 2, axis=1) for k in range(3))
    return 2.0 * math.sqrt(3.0) * np.linalg.norm(x, axis=1) / np.maximum(s, np.finfo(float).tiny)


def improve_triangulation(vertices: Any, faces: Any, *, max_angle: float = 1.0, max_volume: float | None = None,
                          max_flips: int | None = None) -> FlipResult:
    r"""Flip edges of a manifold, consistently oriented triangle mesh to raise its worst triangle qualities,
    keeping the vertices (see the module docstring).

    Parameters
    ----------
    vertices : array, shape (n, 3)
        Positions (any float dtype; computed in float64). Not modified.
    faces : array of int, shape (m, 3)
        Consistently oriented, edge-manifold triangles (each directed edge in at most one face).
    max_angle : float
        Degrees: only pairs of faces whose normals differ by at most this angle are flipped, and only when the two
        new faces' normals are within it too (flat regions; 0 allows exactly coplanar pairs only). The default,
        1 degree, keeps the surface within a tiny distance of the original one.
    max_volume : float, optional
        Also bound the volume of the tetrahedron a flip sweeps (the volume between the old and the new pair), in
        units of the mean edge length cubed.
    max_flips : int, optional
        Stop after this many flips (default: ``10 * m``, never reached in practice).

    Returns
    -------
    FlipResult
        The new faces and statistics. Boundary edges are never flipped; an interior vertex's degree never falls
        below 3 (a boundary vertex's below 2); no flip creates an edge that already exists.

    Raises
    ------
    ValueError
        ``faces`` is not (m, 3), indexes outside the vertices, or a directed edge occurs twice (non-manifold or
        inconsistently oriented; the message names the edge): repair the mesh first
        (:func:`jaxspectral.repair_mesh`).

    Examples
    --------
    >>> import numpy as np
    >>> v = np.array([[0.0, 0, 0], [1, 0, 0], [1.8, 1, 0], [0.8, 1, 0]])  # a parallelogram
    >>> r = improve_triangulation(v, np.array([[0, 1, 2], [0, 2, 3]]))  # split along its long diagonal
    >>> r.n_flips, round(r.min_quality_before, 3), round(r.min_quality_after, 3), r.faces.tolist()
    (1, 0.504, 0.941, [[1, 2, 3], [3, 0, 1]])
    """
    v = np.asarray(vertices, np.float64)
    f = np.array(faces, np.int64, copy=True)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3); got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (m, 3); got {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        bad = int(np.flatnonzero((f < 0).any(axis=1) | (f >= v.shape[0]).any(axis=1))[0])
        raise ValueError(f"face {bad} {f[bad].tolist()} indexes outside the {v.shape[0]} vertices")
    if not max_angle >= 0:
        raise ValueError(f"max_angle must be >= 0 degrees; got {max_angle}")
    m = f.shape[0]
    max_flips = 10 * m if max_flips is None else int(max_flips)
    cos_max = math.cos(math.radians(max_angle)) - 1e-12
    # directed edge (i, j) -> face holding it
    half: dict[tuple[int, int], int] = {}
    for fi in range(m):
        a, b, c = (int(x) for x in f[fi])
        for e in ((a, b), (b, c), (c, a)):
            if e in half:
                raise ValueError(f"directed edge {e} occurs in faces {half[e]} and {fi}: the mesh is non-manifold or "
                                 "inconsistently oriented; repair it first (jaxspectral.repair_mesh)")
            half[e] = fi
    nbrs: dict[int, set[int]] = {}
    for a, b in half:
        nbrs.setdefault(a, set()).add(b)
        nbrs.setdefault(b, set()).add(a)
    degree = np.array([len(nbrs.get(i, ())) for i in range(v.shape[0])])
    # a vertex keeps degree >= 3 (interior) or >= 2 (boundary: a corner triangle)
    on_boundary = np.zeros(v.shape[0], bool)
    for a, b in half:
        if (b, a) not in half:
            on_boundary[a] = on_boundary[b] = True
    min_degree = np.where(on_boundary, 2, 3)
    q = _face_qualities(v, f).tolist()
    pts = [tuple(p) for p in v.tolist()]
    q_before = min(q) if m else 1.0
    edges = {(min(a, b), max(a, b)) for a, b in half}
    if edges:
        ea = np.array(sorted(edges))
        mean_edge = float(np.mean(np.linalg.norm(v[ea[:, 0]] - v[ea[:, 1]], axis=1)))
    else:
        mean_edge = 1.0
    heap = []
    for a, b in edges:
        if (a, b) in half and (b, a) in half:
            heap.append((min(q[half[(a, b)]], q[half[(b, a)]]), a, b))
    heapq.heapify(heap)
    n_flips, max_vol = 0, 0.0
    while heap and n_flips < max_flips:
        key, a, b = heapq.heappop(heap)
        f1, f2 = half.get((a, b)), half.get((b, a))
        if f1 is None or f2 is None or key != min(q[f1], q[f2]):
            continue  # stale entry (the edge was flipped away or its faces changed)
        c = next(int(x) for x in f[f1] if x != a and x != b)
        d = next(int(x) for x in f[f2] if x != a and x != b)
        if c == d or d in nbrs[c] or degree[a] <= min_degree[a] or degree[b] <= min_degree[b]:
            continue
        # f1 holds a -> b, so f1 = (a, b, c) up to rotation and f2 = (b, a, d)
        new1, new2 = (c, a, d), (d, b, c)
        q1, n1 = _quality_normal(pts[c], pts[a], pts[d])
        q2, n2 = _quality_normal(pts[d], pts[b], pts[c])
        if not min(q1, q2) > key * (1.0 + 1e-9) + 1e-15 or n1 is None or n2 is None:
            continue
        n_old1 = _quality_normal(pts[a], pts[b], pts[c])[1]
        n_old2 = _quality_normal(pts[b], pts[a], pts[d])[1]
        if n_old1 is None or n_old2 is None:
            continue
        if min(_dot(n_old1, n_old2), _dot(n1, n2), _dot(n_old1, n1), _dot(n_old1, n2), _dot(n_old2, n1),
               _dot(n_old2, n2)) < cos_max:
            continue
        vol = abs(_dot(_sub(pts[b], pts[a]), _cross(_sub(pts[c], pts[a]), _sub(pts[d], pts[a])))) / 6.0 / mean_edge**3
        if max_volume is not None and vol > max_volume:
            continue
        # apply
        for e in ((a, b), (b, c), (c, a), (b, a), (a, d), (d, b)):
            half.pop(e, None)
        f[f1], f[f2] = new1, new2
        for fi, t in ((f1, new1), (f2, new2)):
            for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
                half[e] = fi
        nbrs[a].discard(b)
        nbrs[b].discard(a)
        nbrs[c].add(d)
        nbrs[d].add(c)
        degree[a] -= 1
        degree[b] -= 1
        degree[c] += 1
        degree[d] += 1
        q[f1], q[f2] = q1, q2
        n_flips += 1
        max_vol = max(max_vol, vol)
        for i, j in ((a, c), (c, b), (b, d), (d, a), (c, d)):
            g1, g2 = half.get((i, j)), half.get((j, i))
            if g1 is not None and g2 is not None:
                heapq.heappush(heap, (min(q[g1], q[g2]), min(i, j), max(i, j)))
    return FlipResult(f, n_flips, q_before, min(q) if m else 1.0, max_vol)
