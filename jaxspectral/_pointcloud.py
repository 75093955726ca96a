"""Point-cloud Laplacian after Sharp & Crane 2020 (section 5.7), differentiable for fixed neighbourhoods.

Pipeline (as ``robust_laplacian.point_cloud_laplacian``, without its quirks):

1. **Host, combinatorial** (:func:`point_cloud_triangles`): ``k`` nearest neighbours of every point
   (``scipy.spatial.cKDTree``); a tangent plane per point by PCA of the ``k + 1`` points (the point and its
   neighbours) centred on their mean; the neighbours projected to that plane; the 2-D Delaunay triangulation
   (``scipy.spatial.Delaunay``) of the point and its neighbours; the triangles incident to the point (its *fan*).
   The union of all fans, duplicates kept (a triangle can appear in the fans of its three corners), is a
   triangle soup on the cloud.
2. **The robust mesh Laplacian of that soup** (:mod:`._robust`: mollification, tufted cover, intrinsic Delaunay
   flips), divided by 3 as robust_laplacian does (each triangle appears in up to three fans). The cover is built
   and flipped on the soup's distinct triangles only: on the cover of the whole soup the further copies of a
   triangle are closed two-triangle pillows, apart from the rest, each flipped at most once; they are added in
   closed form with their multiplicities (the same operator, to rounding, flip for flip; :func:`_mesh_stage`).

The soup and the flips depend on the positions only combinatorially; the matrices are smooth functions of the
positions for a fixed soup and fixed flips, so gradients flow to the points (pass ``triangulation`` from
:func:`point_cloud_triangulation` under ``jit``/``grad``, as for ``laplacian(mesh, kind="robust")``).

Differences from robust_laplacian (v1.1.0):

- its tangent-plane centre is ``sum(neighbours) / (k + 1)`` (the point counted in the divisor, not in the
  sum), which is not translation invariant; here the centre is the mean of the ``k + 1`` points;
- its neighbour order and local triangulation depend on the input order (nanoflann ties, an angular sweep
  with perturbations); here the neighbours are ordered by (squared distance, lexicographic rank of the
  coordinates), the fan is that of the exact Delaunay triangulation of the projected neighbourhood
  (cocircular ties broken by that order), and the whole mesh stage runs on the points in lexicographic order,
  so permuting the input permutes the operator exactly;
- its local triangulation is an angular sweep with tolerances; ours is the exact Delaunay triangulation of
  the projected neighbourhood.

This module is the operator layer: it imports mesh, sparse and robust-Laplacian helpers, nothing from the
eigensolvers.
"""

from __future__ import annotations

import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
from jaxtyping import Array, Float

from ._errors import MeshError
from ._geometry import (
    _NEXT,
    _PREV,
    _safe_sqrt,
    cotangents_from_squared_lengths,
    face_areas_from_squared_lengths,
)
from ._io import read_points
from ._robust import (
    DELAUNAY_EPS,
    IntrinsicTriangulation,
    _check_kind,
    _flip_np,
    _flip_to_delaunay,
    _intrinsic_values,
    _mollify_np,
    _tufted_cover,
)
from ._sparse import SparsityPattern, SymmetricSparse
from ._topology import Topology

__all__ = ["load_point_cloud", "PointCloud", "PointCloudTriangulation", "point_cloud_triangles",
           "point_cloud_triangulation", "point_cloud_laplacian"]

#: a neighbourhood is collinear (no tangent plane, no fan) when its second covariance eigenvalue is below this
#: fraction of the largest
COLLINEAR_RTOL = 1e-10
#: two points closer than this fraction of the bounding-box diagonal are duplicates (an error)
DUPLICATE_RTOL = 1e-12
#: a neighbour whose projection is closer to the centre's than this fraction of the farthest one (squared) is left
#: out of the centre's fan (it projects onto the centre)
PROJECTED_RTOL = 1e-20
#: turning (pseudo-)angles this close count as equal in the hull march: collinear inverted neighbours, i.e.
#: neighbours cocircular with the centre
ANGLE_TIE = 1e-12
#: rows of the vectorised fan computation per block (bounds its (rows, k) temporaries)
FAN_BLOCK = 8192
#: host threads of the soup: the kNN queries (``cKDTree.query(workers=...)``) and the fan blocks (a thread pool;
#: NumPy releases the GIL in its kernels). The result does not depend on it; 1 runs everything on one thread
HOST_THREADS = 2


def _listify(seq, limit: int = 8) -> str:
    items = list(seq)
    head = ", ".join(str(i) for i in items[:limit])
    return head + (f", ... ({len(items)} in all)" if len(items) > limit else "")


def _check_points(points: Any, n_neighbors: int) -> np.ndarray:
    if isinstance(points, jax.core.Tracer):
        raise TypeError(
            "the point-cloud neighbourhoods and flips are computed on the host from concrete positions, but the "
            "points are a traced value (inside jit, grad or vmap); compute tri = "
            "jaxspectral.point_cloud_triangulation(points) outside, then call "
            "point_cloud_laplacian(points, triangulation=tri) inside"
        )
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise MeshError(f"points must have shape (n, 3); got {p.shape}")
    if not (np.issubdtype(p.dtype, np.floating) or np.issubdtype(p.dtype, np.integer)):
        raise MeshError(f"points must be numeric; got dtype {p.dtype}")
    p = p.astype(np.float64)
    k = int(n_neighbors)
    if k != n_neighbors or k < 2:
        raise ValueError(f"n_neighbors must be an integer >= 2; got {n_neighbors!r}")
    n = p.shape[0]
    if n < k + 1:
        raise MeshError(f"n_neighbors={k} needs at least {k + 1} points (each point and its {k} neighbours); got "
                        f"{n} point(s): pass n_neighbors <= {max(n - 1, 0)}")
    bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
    if bad.size:
        raise MeshError(f"point {bad[0]} has a non-finite coordinate {p[bad[0]].tolist()} (NaN/inf at points "
                        f"{_listify(bad)})")
    return p


def _lex_order(p: np.ndarray) -> np.ndarray:
    """The points' lexicographic order by (x, y, z): a labelling that does not depend on the input order."""
    return np.lexsort((p[:, 2], p[:, 1], p[:, 0]))


def _knn(p: np.ndarray, k: int) -> np.ndarray:
    """(n, k) neighbours of the points ``p`` (already in lexicographic order, so index = lexicographic rank),
    nearest first, ties in squared distance broken by index; the squared distances are recomputed exactly from
    the coordinate differences (the same floats whatever the input order)."""
    n = p.shape[0]
    tree = scipy.spatial.cKDTree(p)
    extra = min(n - 1 - k, 1)
    out = np.empty((n, k), np.int64)
    todo = np.arange(n)
    while todo.size:
        q = k + 1 + extra
        _, idx = tree.query(p[todo], k=q, workers=max(1, int(HOST_THREADS)))
        idx = idx.reshape(todo.size, q)
        diff = p[idx] - p[todo, None, :]
        d2 = np.einsum("nkj,nkj->nk", diff, diff)
        # by squared distance, then index: most rows are in that order already (the tree's), sort the others
        ok = np.all((d2[:, 1:] > d2[:, :-1]) | ((d2[:, 1:] == d2[:, :-1]) & (idx[:, 1:] > idx[:, :-1])), axis=1)
        bad = np.flatnonzero(~ok)
        if bad.size:
            order = np.lexsort((idx[bad], d2[bad]), axis=1)
            idx[bad] = np.take_along_axis(idx[bad], order, axis=1)
            d2[bad] = np.take_along_axis(d2[bad], order, axis=1)
        # the k-th neighbour is settled unless a point tied with it might lie beyond the query
        open_ = (d2[:, -1] <= d2[:, k]) & (q < n)
        done = ~open_
        out[todo[done]] = idx[done, 1:k + 1]
        todo = todo[open_]
        extra = min(n - 1 - k, 2 * extra + 4)
    return out


def _check_duplicates(p: np.ndarray, nbrs: np.ndarray, order: np.ndarray) -> None:
    scale = float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))
    d = np.linalg.norm(p[nbrs[:, 0]] - p, axis=1)
    dup = np.flatnonzero(d <= DUPLICATE_RTOL * scale)
    if dup.size:
        pairs = [(int(min(order[i], order[nbrs[i, 0]])), int(max(order[i], order[nbrs[i, 0]]))) for i in dup]
        pairs = sorted(set(pairs))
        raise MeshError(
            f"duplicate points: {len(pairs)} pair(s) closer than {DUPLICATE_RTOL:g} x the bounding-box diagonal, "
            f"e.g. points {_listify(pairs, 4)}; merge them first (e.g. np.unique(points, axis=0))"
        )


def _fans(p: np.ndarray, nbrs: np.ndarray) -> np.ndarray:
    """The union of the local Delaunay fans, (t, 3) indices into ``p``, each row ``(centre, a, b)``
    counter-clockwise in the centre's tangent frame; centres in index order.

    The fan of a centre is the set of triangles of the 2-D Delaunay triangulation of its projected neighbourhood
    that contain it. Computed for all centres at once, without a per-point triangulation: under the inversion
    ``w = x / |x|^2`` about the centre, circles through the centre become lines and their interiors the half-planes
    away from it, so ``(centre, a, b)`` is Delaunay exactly when ``w_a w_b`` is an edge of the convex hull of the
    inverted neighbours with the centre on the hull's side. The hulls are traced by a gift-wrapping march
    vectorised over the centres (a few steps each: a fan has ~6 triangles), in blocks of ``FAN_BLOCK`` centres
    run on ``HOST_THREADS`` threads (each row's result depends on that row only).
    Cocircular neighbours (collinear after the inversion) are all kept in the fan, which stays a Delaunay
    triangulation.
    """
    n = nbrs.shape[0]
    threads = max(1, int(HOST_THREADS))
    size = max(1, min(FAN_BLOCK, -(-n // threads)))  # at least one block per thread
    starts = range(0, n, size)
    block = lambda s: _fans_block(p, nbrs[s:s + size], np.arange(s, min(n, s + size)))  # noqa: E731
    threads = min(threads, len(starts))
    if threads > 1:  # blocks are independent and come back in order: the same soup for any thread count
        with ThreadPoolExecutor(threads) as pool:
            out = list(pool.map(block, starts))
    else:
        out = [block(s) for s in starts]
    out = [o for o in out if o.size]
    return np.concatenate(out) if out else np.zeros((0, 3), np.int64)


def _fans_block(p: np.ndarray, nbrs: np.ndarray, centres: np.ndarray) -> np.ndarray:
    b, k = nbrs.shape
    hood = np.concatenate([p[centres, None, :], p[nbrs]], axis=1)  # (b, k + 1, 3), the point first
    x = hood - hood.mean(axis=1, keepdims=True)
    lam, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", x, x))  # ascending: vec[..., 0] is the normal
    rel = hood[:, 1:, :] - hood[:, :1, :]
    u = np.einsum("nki,ni->nk", rel, vec[:, :, 2])
    v = np.einsum("nki,ni->nk", rel, vec[:, :, 1])
    r2 = u * u + v * v
    ok = r2 > PROJECTED_RTOL * np.max(r2, axis=1, keepdims=True)  # a neighbour projecting onto the centre: left out
    inv = np.where(ok, 1.0 / np.where(ok, r2, 1.0), 0.0)
    wu, wv = u * inv, v * inv  # the inverted neighbours
    rows = np.arange(b)
    start = np.argmax(np.where(ok, wu * wu + wv * wv, -1.0), axis=1)  # the farthest is on the hull
    cur = start.copy()
    du, dv = -wv[rows, start], wu[rows, start]  # counter-clockwise tangent of the hull there
    active = (lam[:, 1] > COLLINEAR_RTOL * lam[:, 2]) & ok[rows, start]
    tails, heads, owners = [], [], []
    for _ in range(k):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        c = cur[idx]
        cu, cv = wu[idx, c], wv[idx, c]
        qu, qv = wu[idx] - cu[:, None], wv[idx] - cv[:, None]
        cr = du[idx, None] * qv - dv[idx, None] * qu
        dt = du[idx, None] * qu + dv[idx, None] * qv
        # the counter-clockwise turn from the last hull edge as a pseudo-angle in [0, 4): monotone in the angle
        # in [0, 2 pi), cheaper than atan2
        with np.errstate(invalid="ignore", divide="ignore"):
            r = dt / (np.abs(dt) + np.abs(cr))
        ang = np.where(cr >= 0, 1.0 - r, 3.0 + r)
        d2 = qu * qu + qv * qv
        ang = np.where(~ok[idx] | (d2 == 0), np.inf, ang)
        tie = ang <= ang.min(axis=1, keepdims=True) + ANGLE_TIE
        nxt = np.argmin(np.where(tie, d2, np.inf), axis=1)  # among collinear candidates, the nearest
        tails.append(c)
        heads.append(nxt)
        owners.append(idx)
        du[idx], dv[idx] = wu[idx, nxt] - cu, wv[idx, nxt] - cv
        cur[idx] = nxt
        active[idx[nxt == start[idx]]] = False
    if not tails:
        return np.zeros((0, 3), np.int64)
    a, h, r = np.concatenate(tails), np.concatenate(heads), np.concatenate(owners)
    au, av, bu, bv = wu[r, a], wv[r, a], wu[r, h], wv[r, h]
    inner = (bu - au) * (-av) - (bv - av) * (-au) > 0  # the centre on the hull's side of the edge
    r, a, h = r[inner], a[inner], h[inner]
    tri = np.stack([centres[r], nbrs[r, a], nbrs[r, h]], axis=1)
    return tri[np.argsort(r, kind="stable")]


def point_cloud_triangles(points: Any, n_neighbors: int = 30) -> np.ndarray:
    """The triangle soup of a point cloud: the union of the local Delaunay fans (host, NumPy; no gradient).

    Parameters
    ----------
    points : array_like, float, shape (n, 3)
        Concrete positions (not inside ``jit``/``grad``); ``n >= n_neighbors + 1``, all finite and distinct.
    n_neighbors : int
        ``k``: each point's neighbourhood is itself and its ``k`` nearest neighbours (ties in distance broken by
        the lexicographic order of the coordinates, so the result does not depend on the input order).

    Returns
    -------
    np.ndarray, int32, shape (t, 3)
        Triangles ``(i, a, b)``: ``i`` the centre of the fan it comes from, ``a, b`` two of its neighbours,
        counter-clockwise in ``i``'s tangent plane. Duplicates are kept (a triangle can lie in the fans of all
        three of its corners); ``t`` is about ``3 n`` for a closed surface sampled evenly. Fans are listed by
        centre in input order. Permuting the points permutes the triangles' labels and the order of the fans,
        nothing else.

    Raises
    ------
    MeshError
        Fewer than ``n_neighbors + 1`` points, a non-finite coordinate, duplicate points (closer than ``1e-12``
        times the bounding-box diagonal), or a point that lies in no triangle (all neighbourhoods around it
        degenerate, e.g. a cloud on a line).
    ValueError
        ``n_neighbors`` not an integer >= 2.
    TypeError
        If ``points`` is a tracer.

    Notes
    -----
    The tangent plane of a point is spanned by the two leading principal directions of its ``k + 1``-point
    neighbourhood centred on its mean. A *collinear* neighbourhood (second covariance eigenvalue
    ``<= 1e-10`` times the largest) has no tangent plane and contributes no fan; a neighbour that projects onto
    the point itself is left out of its fan. Cocircular neighbours (a regular grid) are all kept in the fan (a
    valid Delaunay fan; the triangulation there is not unique, so neither is the mass). A planar
    neighbourhood is the ideal case. A neighbourhood that is nearly isotropic (a blob, or ``k`` much larger
    than the sampling of a thin part) has an ill-defined normal: the result is deterministic but not
    stable under rotation there. The kNN queries and the fans run on ``HOST_THREADS`` (a module constant of
    ``jaxspectral._pointcloud``, 2) host threads; the soup does not depend on it.
    """
    p = _check_points(points, n_neighbors)
    soup_sorted, order = _sorted_soup(p, int(n_neighbors))
    # fans in the centres' input order (stable: within a fan, counter-clockwise from the nearest neighbour)
    soup = order[soup_sorted]
    soup = soup[np.argsort(soup[:, 0], kind="stable")]
    return np.ascontiguousarray(soup, dtype=np.int32)


def _sorted_soup(p: np.ndarray, n_neighbors: int) -> tuple[np.ndarray, np.ndarray]:
    """The soup of checked points ``p`` in the labels of ``p[order]`` (``order`` their lexicographic order)."""
    order = _lex_order(p)
    ps = p[order]
    same = np.flatnonzero(np.all(ps[1:] == ps[:-1], axis=1))  # exact duplicates are consecutive here
    if same.size:
        pairs = sorted({(int(min(order[i], order[i + 1])), int(max(order[i], order[i + 1]))) for i in same})
        raise MeshError(f"duplicate points: {len(pairs)} pair(s) with equal coordinates, e.g. points "
                        f"{_listify(pairs, 4)}; merge them first (e.g. np.unique(points, axis=0))")
    nbrs = _knn(ps, int(n_neighbors))  # the point itself comes first (the only one at distance 0)
    _check_duplicates(ps, nbrs, order)
    soup_sorted = _fans(ps, nbrs)
    n = p.shape[0]
    used = np.bincount(soup_sorted.reshape(-1), minlength=n) > 0
    if not used.all():
        lost = np.sort(order[np.flatnonzero(~used)])
        raise MeshError(
            f"point(s) {_listify(lost)} lie in no local triangle: their neighbourhoods are degenerate (collinear, "
            f"or the point projects onto a neighbour); use more neighbours, or drop or jitter these points"
        )
    return soup_sorted, order


# -- the triangulation record ---------------------------------------------------------------------------------------


class PointCloudTriangulation:
    """The combinatorics of a point-cloud Laplacian: soup and flips (host data, static, hashable by content).

    Built by :func:`point_cloud_triangulation`; passed to ``point_cloud_laplacian(points, triangulation=...)``
    to evaluate the matrices at any positions of the same points inside ``jit``/``grad``/``vmap``.

    Attributes
    ----------
    triangles : np.ndarray, int32, shape (t, 3)
        The triangle soup, in input labels (:func:`point_cloud_triangles`).
    order : np.ndarray, int64, shape (n,)
        The lexicographic order of the points the triangulation was built from: the mesh stage runs on
        ``points[order]``, so that its result does not depend on the input order.
    intrinsic : IntrinsicTriangulation
        The robust (tufted-cover) flips of the soup's *distinct* triangles, in the labels of ``points[order]``
        (the further copies of a triangle are closed pillows of the cover, evaluated apart: see
        :func:`point_cloud_triangulation`).
    n_neighbors : int
        ``k`` (informational; ``None`` when the soup was given).
    mollify_factor : float
        As for :func:`jaxspectral.intrinsic_triangulation`.
    n_flips : int
        Number of intrinsic flips on the tufted cover of the whole soup (pillows included).
    pattern : SparsityPattern
        The off-diagonal pattern of the stiffness, in input labels.
    """

    def __init__(self, triangles: np.ndarray | None, order: np.ndarray, intrinsic: IntrinsicTriangulation,
                 n_neighbors: int | None, copies: dict | None = None, soup_sorted: np.ndarray | None = None):
        self._triangles = triangles
        self._soup_sorted = soup_sorted  # the fans in sorted labels, when ``triangles`` is left to be derived
        self.order = np.ascontiguousarray(order, np.int64)
        self.order.setflags(write=False)
        self.intrinsic = intrinsic
        self.n_neighbors = n_neighbors
        self.mollify_factor = intrinsic.mollify_factor
        n = self.order.size
        inv = np.empty(n, np.int64)
        inv[self.order] = np.arange(n)
        self._inverse = inv
        copies = _no_copies() if copies is None else copies
        pf, flipped = copies["faces"].astype(np.int64), copies["flipped"].astype(bool)
        self.n_flips = intrinsic.n_flips + int(copies["count"][flipped].sum())
        # the stiffness pattern in sorted labels: the intrinsic edges' pairs and the pillows' (a flipped pillow
        # keeps two of its three edges, those at its corners 1 and 2; the one opposite corner 0 became a loop)
        pat = intrinsic.pattern
        kept = np.ones(pf.shape, bool)
        kept[:, 0] = ~flipped
        a = np.concatenate([pat.rows, pf[:, [1, 2, 0]][kept]]).astype(np.int64)
        b = np.concatenate([pat.cols, pf[:, [2, 0, 1]][kept]]).astype(np.int64)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        if pf.size:
            uniq, entry = np.unique(lo * n + hi, return_inverse=True)
            lo, hi = uniq // n, uniq % n
        else:
            entry = np.arange(lo.size)
        k0 = pat.n_offdiag
        pillow_entries = np.zeros(pf.shape, np.int64)
        pillow_entries[kept] = entry[k0:]
        pillow_entries[~kept] = pillow_entries[~kept[:, 0], 1]  # a loop: weight 0 on any entry of its pillow
        r, c = self.order[lo], self.order[hi]
        lo2, hi2 = np.minimum(r, c), np.maximum(r, c)
        perm = np.lexsort((hi2, lo2))
        self.pattern = SparsityPattern(n, lo2[perm], hi2[perm])
        self._host_arrays = {
            "order": _readonly(self.order, np.int64), "inverse": _readonly(inv, np.int64),
            "perm": _readonly(perm, np.int64),  # entry e of the output is entry perm[e] of the sorted-label result
            "rows": _readonly(lo), "cols": _readonly(hi), "intrinsic_entries": _readonly(entry[:k0]),
            "pillow_entries": _readonly(pillow_entries), "pillow_faces": _readonly(pf),
            "pillow_edges": _readonly(copies["edges"]), "pillow_count": _readonly(copies["count"]),
            "pillow_flipped": _readonly(flipped, bool),
        }
        self._device: dict | None = None
        digest = hashlib.sha1(intrinsic._digest.encode())
        for key in ("order", "pillow_faces", "pillow_count", "pillow_flipped"):
            arr = self._host_arrays[key]
            digest.update(np.int64(arr.size).tobytes())
            digest.update(arr.tobytes())
        self._digest = digest.hexdigest()
        self._meta = (n, lo.size, pf.shape[0])

    def _arrays(self) -> dict:
        """The index arrays of the assembly as device arrays (cached)."""
        if self._device is None:
            with jax.ensure_compile_time_eval():  # concrete device arrays, also when first asked inside a trace
                self._device = jax.tree_util.tree_map(jax.device_put, self._host_arrays)
        return self._device

    @property
    def n_points(self) -> int:
        return int(self.order.size)

    @property
    def triangles(self) -> np.ndarray:
        if self._triangles is None:  # fans in the centres' input order (stable: within a fan, as computed)
            soup = self.order[self._soup_sorted]
            soup = np.ascontiguousarray(soup[np.argsort(soup[:, 0], kind="stable")], np.int32)
            soup.setflags(write=False)
            self._triangles = soup
        return self._triangles

    def __hash__(self) -> int:
        return hash(self._digest)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, PointCloudTriangulation) and other._digest == self._digest

    def __repr__(self) -> str:
        return (f"PointCloudTriangulation(n_points={self.n_points}, n_triangles={self.triangles.shape[0]}, "
                f"mollify_factor={self.mollify_factor}, n_flips={self.n_flips})")


def _readonly(a: np.ndarray, dtype=np.int32) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=dtype)
    a.setflags(write=False)
    return a


def _no_copies() -> dict:
    z3, z = np.zeros((0, 3), np.int32), np.zeros(0, np.int32)
    return {"faces": z3, "edges": z3, "count": z, "flipped": np.zeros(0, bool)}


def _corner_cotangents(l2: np.ndarray) -> np.ndarray:
    """Cotangents (t, 3) from squared lengths (t, 3), with the very operations of ``_robust._flip_to_delaunay``
    (so that a pillow's flip decision is bit for bit the one the flips would take on the whole soup)."""
    area = face_areas_from_squared_lengths(l2, np)
    return (l2.sum(axis=1, keepdims=True) - 2.0 * l2) / (4.0 * area[:, None])


def _distinct_triangles(soup: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The distinct triangles of a soup as sorted vertex triples in lexicographic order (the soup's canonical
    order: orientation plays no part in the tufted cover), int64 (u, 3), and how often each occurs (u,)."""
    s = np.sort(soup, axis=1).astype(np.int64)
    if n < 2**21:  # one int64 key per triangle, ordered as the rows
        key, count = np.unique((s[:, 0] * n + s[:, 1]) * n + s[:, 2], return_counts=True)
        distinct = np.stack([key // (n * n), key // n % n, key % n], axis=1)
    else:
        distinct, count = np.unique(s, axis=0, return_counts=True)
    return distinct, count


def _mesh_stage(ps: np.ndarray, distinct: np.ndarray, count: np.ndarray, factor: float
                ) -> tuple[IntrinsicTriangulation, dict | None]:
    """The robust flips of a soup given by its distinct triangles (:func:`_distinct_triangles`, labels of the
    sorted points ``ps``) and their multiplicities, computed on the distinct triangles; the further copies come
    back as pillows.

    In the soup's canonical order (the sorted triples in lexicographic order, copies consecutive) the stacked
    tufted cover (:func:`._robust._tufted_cover`) puts the copies ``t_1 .. t_k`` of a triangle next to each other
    at all three of its edges, and glues the back sheet of ``t_i`` to the front sheet of ``t_(i+1)`` at all
    three: these ``k - 1`` pairs are closed pillows (two triangles glued along their three edges), sharing no edge
    with the rest, whose gluing is that of the cover of the distinct triangles alone. Flips never cross from one
    part to another, and the mollification (mean length over the distinct edges, maximum over the faces) is the
    same, so the cover of the soup is the cover of the distinct triangles plus the pillows, flip for flip.

    A pillow of a non-obtuse triangle is Delaunay (each edge weight is the cotangent of
    its angle); one whose obtuse edge has weight ``< -DELAUNAY_EPS`` (decided here with the flips' own
    arithmetic) flips once, that edge becoming a loop, after which its two triangles ``(c, a, c)`` and
    ``(c, b, c)`` are Delaunay and none of their edges is flippable. Returns ``None`` for the pillows if any
    distinct triangle does not fit that account (then the caller flips the whole soup)."""
    n = ps.shape[0]
    topo = Topology.from_faces(distinct, n)
    e = topo.edges
    le = np.sqrt(np.sum((ps[e[:, 1]] - ps[e[:, 0]]) ** 2, axis=1))
    q_in = (_mollify_np(le, topo.face_edges, factor) if factor > 0 else le) ** 2
    faces, he_edge, edge_he, origin = _tufted_cover(ps, topo, stacked=True)
    q = q_in[origin]
    rounds = _flip_to_delaunay(q, faces, he_edge, edge_he)
    intr = IntrinsicTriangulation("robust", factor, topo, faces, he_edge.reshape(-1, 3), edge_he, origin, rounds)
    sel = np.flatnonzero(count > 1)
    fe = topo.face_edges[sel].astype(np.int64)
    fv = distinct[sel]
    l2 = q_in[fe]
    with np.errstate(divide="ignore", invalid="ignore"):
        # edge k of the pillow: front corner k and back corner _BACK[k] (the back copy is (v0, v2, v1))
        w = 0.5 * (_corner_cotangents(l2) + _corner_cotangents(l2[:, [0, 2, 1]])[:, [0, 2, 1]])
        bad = w < -DELAUNAY_EPS
        if np.any(bad.sum(axis=1) > 1):
            return intr, None
        rows = np.flatnonzero(bad.any(axis=1))
        g = np.argmax(bad[rows], axis=1)
        turn = (g[:, None] + np.arange(3)) % 3  # the obtuse corner first: (c, a, b), edges (ab, bc, ca)
        l2r = np.take_along_axis(l2[rows], turn, axis=1)
        new = _flip_np(l2r[:, 0], l2r[:, 1], l2r[:, 2], l2r[:, 2], l2r[:, 1])
    good = np.isfinite(new)  # a non-finite new length: the flips leave that edge as it is
    rows, turn = rows[good], turn[good]
    fv[rows] = np.take_along_axis(fv[rows], turn, axis=1)  # a flipped pillow: its obtuse corner first
    fe[rows] = np.take_along_axis(fe[rows], turn, axis=1)
    flipped = np.zeros(sel.size, bool)
    flipped[rows] = True
    copies = {"faces": fv, "edges": fe, "count": count[sel] - 1}
    return intr, {**{k: np.ascontiguousarray(v, np.int32) for k, v in copies.items()}, "flipped": flipped}


def _soup_triangulation(ps: np.ndarray, canon: np.ndarray, factor: float) -> IntrinsicTriangulation:
    """The robust flips of the whole soup ``canon`` (sorted triples in lexicographic order, copies included), as
    ``intrinsic_triangulation(mesh, "robust")`` with the stacked cover: the reference :func:`_mesh_stage`
    reproduces, and its fallback."""
    topo = Topology.from_faces(canon, ps.shape[0])
    e = topo.edges
    le = np.sqrt(np.sum((ps[e[:, 1]] - ps[e[:, 0]]) ** 2, axis=1))
    faces, he_edge, edge_he, origin = _tufted_cover(ps, topo, stacked=True)
    q = (_mollify_np(le, topo.face_edges, factor) if factor > 0 else le) ** 2
    q = q[origin].copy()
    rounds = _flip_to_delaunay(q, faces, he_edge, edge_he)
    return IntrinsicTriangulation("robust", factor, topo, faces, he_edge.reshape(-1, 3), edge_he, origin, rounds)


@partial(jax.jit, static_argnames=("meta", "imeta"))
def _cloud_values(x: Float[Array, "n 3"], arrays: dict, iarrays: dict, meta: tuple, imeta: tuple
                  ) -> tuple[Array, Array, Array]:
    """Stiffness diagonal (n,), off-diagonal (p,) and lumped mass (n,) of a point cloud, in input labels."""
    n, p, n_pillows = meta
    factor = imeta[1]
    xs = x[arrays["order"]]
    _, off, mdiag, _ = _intrinsic_values(xs, iarrays, imeta, "lumped")
    vals, idx = [-off], [arrays["intrinsic_entries"]]
    if n_pillows:
        # the input edges' mollified squared lengths, as the replay computes them
        e = iarrays["edges"]
        d = xs[e[:, 1]] - xs[e[:, 0]]
        q = jnp.sum(d * d, axis=1)
        if factor > 0:
            le = _safe_sqrt(q)
            lf = le[iarrays["input_face_edges"]]
            eps = jnp.maximum(jnp.max(lf - lf[:, _NEXT] - lf[:, _PREV]) + factor * jnp.mean(le), 0.0)
            q = (le + eps) ** 2
        l2 = q[arrays["pillow_edges"]]
        area = face_areas_from_squared_lengths(l2)
        cot = cotangents_from_squared_lengths(l2, area)
        cnt = arrays["pillow_count"].astype(l2.dtype)
        flip = arrays["pillow_flipped"][:, None]
        # an unflipped pillow is its triangle twice: weight cot / 2 on each edge, mass A / 3 at each corner. A
        # flipped one (c, a, b), obtuse at c: ab became the loop from c to its mirror image across ab, and the
        # pillow the isosceles triangles (c, a, c) and (c, b, c), with base angles pi/2 - A and pi/2 - B and areas
        # A n_a / |ab|^2 and A n_b / |ab|^2 (n_a = 4 A cot A): weight tan(A) / 2 on ca, tan(B) / 2 on cb, none
        # on the loop; mass 2 A / 3 at c, A n_a / (6 |ab|^2) at a, A n_b / (6 |ab|^2) at b
        tan = jnp.where(cot > 0, 0.5 / jnp.where(cot > 0, cot, 1.0), 0.0)  # 0 on a degenerate triangle
        w = jnp.where(flip, jnp.stack([jnp.zeros_like(area), tan[:, 2], tan[:, 1]], axis=1), 0.5 * cot)
        vals.append((cnt[:, None] * w).reshape(-1))
        idx.append(arrays["pillow_entries"].reshape(-1))
        share = jnp.stack([2.0 * jnp.ones_like(area), 2.0 * area * cot[:, 1] / l2[:, 0],
                           2.0 * area * cot[:, 2] / l2[:, 0]], axis=1)
        mass = jnp.where(flip, share, 1.0) * (cnt * area / 3.0)[:, None]
        mdiag = mdiag + jax.ops.segment_sum(mass.reshape(-1), arrays["pillow_faces"].reshape(-1), num_segments=n)
    w = jax.ops.segment_sum(jnp.concatenate(vals), jnp.concatenate(idx), num_segments=p)
    diag = (jax.ops.segment_sum(w, arrays["rows"], num_segments=n, indices_are_sorted=True)
            + jax.ops.segment_sum(w, arrays["cols"], num_segments=n))
    inv = arrays["inverse"]
    return diag[inv] / 3.0, -w[arrays["perm"]] / 3.0, mdiag[inv] / 3.0


def point_cloud_triangulation(
    points: Any, n_neighbors: int = 30, mollify_factor: float = 1e-5, triangles: np.ndarray | None = None
) -> PointCloudTriangulation:
    """Neighbourhoods, soup and intrinsic flips of a point cloud (host, NumPy float64; no gradient).

    Parameters
    ----------
    points : array_like, float, shape (n, 3)
        Concrete positions.
    n_neighbors : int
        As :func:`point_cloud_triangles` (unused when ``triangles`` is given).
    mollify_factor : float
        Relative intrinsic mollification of the soup (robust_laplacian's default 1e-5; 0 disables it).
    triangles : np.ndarray, int, shape (t, 3), optional
        A precomputed soup (:func:`point_cloud_triangles`), e.g. to keep the neighbourhoods of earlier positions.

    Returns
    -------
    PointCloudTriangulation

    Raises
    ------
    MeshError, ValueError, TypeError
        As :func:`point_cloud_triangles`; ``ValueError`` for a negative or non-finite ``mollify_factor``.

    Notes
    -----
    The tufted cover is built and flipped on the soup's distinct triangles; the other copies of a triangle (a
    triangle lies in the fans of two or three of its corners) are closed pillows of the cover of the whole soup,
    kept as closed-form terms with multiplicities. The operator is the one of the cover of the whole soup
    (same pattern, same number of flips, values equal to rounding); at ~2.8 copies per distinct triangle
    (a closed surface, 30 neighbours) the mesh stage costs about a quarter of the whole soup's.
    """
    factor = _check_kind("robust", mollify_factor)
    if triangles is None:  # the soup straight in the sorted labels the mesh stage runs on
        p = _check_points(points, n_neighbors)
        ss, order = _sorted_soup(p, int(n_neighbors))
        soup, k = None, int(n_neighbors)
    else:
        p = _check_points(points, 2)
        soup = np.asarray(triangles)
        if soup.ndim != 2 or soup.shape[1] != 3 or not np.issubdtype(soup.dtype, np.integer):
            raise MeshError(f"triangles must be an integer array of shape (t, 3); got {soup.dtype} {soup.shape}")
        n = p.shape[0]
        bad = np.flatnonzero(np.any((soup < 0) | (soup >= n), axis=1))
        if bad.size:
            raise MeshError(f"triangles: {bad.size} triangle(s) with a vertex index outside [0, {n}), e.g. "
                            f"triangle {int(bad[0])} = {soup[bad[0]].tolist()}; indices are 0-based rows of points")
        rep = np.flatnonzero((soup[:, 0] == soup[:, 1]) | (soup[:, 1] == soup[:, 2]) | (soup[:, 0] == soup[:, 2]))
        if rep.size:
            raise MeshError(f"triangles: {rep.size} triangle(s) repeat a vertex, e.g. triangle {int(rep[0])} = "
                            f"{soup[rep[0]].tolist()}; drop them (a triangle needs three distinct points)")
        soup = np.array(soup, np.int32)
        soup.setflags(write=False)
        order = _lex_order(p)
        inv = np.empty(order.size, np.int64)
        inv[order] = np.arange(order.size)
        ss = inv[soup]
        k = None
    distinct, count = _distinct_triangles(ss, p.shape[0])
    ps = p[order]
    intr, copies = _mesh_stage(ps, distinct, count, factor)
    if copies is None:  # a case the pillows do not cover: flip the whole soup
        intr = _soup_triangulation(ps, np.repeat(distinct, count, axis=0), factor)
    return PointCloudTriangulation(soup, order, intr, k, copies, soup_sorted=ss if soup is None else None)


def point_cloud_laplacian(
    points: Float[Array, "n 3"] | PointCloud,
    n_neighbors: int = 30,
    mollify_factor: float = 1e-5,
    triangles: np.ndarray | None = None,
    triangulation: PointCloudTriangulation | None = None,
) -> tuple[SymmetricSparse, SymmetricSparse]:
    """Stiffness and lumped mass of a point cloud (Sharp & Crane 2020), differentiable in the points.

    Parameters
    ----------
    points : array, float32/float64, shape (n, 3), or PointCloud
        Positions (the differentiable input; may be traced when ``triangulation`` is given). A
        :class:`PointCloud` supplies its own soup.
    n_neighbors : int
        Neighbourhood size ``k`` (robust_laplacian's default 30); unused when ``triangles`` or
        ``triangulation`` is given.
    mollify_factor : float
        Relative intrinsic mollification (default 1e-5, as robust_laplacian).
    triangles : np.ndarray, int, shape (t, 3), optional
        A precomputed soup (:func:`point_cloud_triangles`).
    triangulation : PointCloudTriangulation, optional
        Precomputed soup and flips (:func:`point_cloud_triangulation`): needed inside ``jit``/``grad``/``vmap``.
        Its ``mollify_factor`` is used.

    Returns
    -------
    stiffness : SymmetricSparse, shape (n, n)
        PSD, zero row sums: ``(robust Laplacian of the soup) / 3`` (same sign as
        ``robust_laplacian.point_cloud_laplacian``'s ``L``).
    mass : SymmetricSparse, shape (n, n)
        Diagonal lumped (barycentric) mass of the intrinsic cover, divided by 3; positive.

    Raises
    ------
    MeshError, ValueError, TypeError
        As :func:`point_cloud_triangles`; ``TypeError`` for traced points without ``triangulation``.

    Notes
    -----
    For fixed neighbourhoods and flips the matrices are smooth functions of the points (gradients flow through
    the mollified, flipped intrinsic lengths). Moving the points can change the neighbourhoods, the fans and
    the Delaunay flips; recompute the triangulation outside ``jit`` when that matters. The result is invariant
    to rigid motions and to permutations of the points (up to rounding, except where neighbourhoods are tied
    or Delaunay-degenerate within rounding). It differs from robust_laplacian by the normal estimate and the
    local triangulation (see the module notes), so the matrices agree only approximately.

    Examples
    --------
    >>> import numpy as np, jax, jaxspectral as js
    >>> p = np.random.default_rng(0).normal(size=(300, 3)); p /= np.linalg.norm(p, axis=1, keepdims=True)
    >>> C, M = js.point_cloud_laplacian(p)
    >>> tri = js.point_cloud_triangulation(p)
    >>> g = jax.grad(lambda x: js.point_cloud_laplacian(x, triangulation=tri)[1].diag.sum())(jax.numpy.asarray(p))
    """
    if isinstance(points, PointCloud):
        if triangles is None:
            triangles = points.triangles
        points = points.points
    if triangulation is None:
        triangulation = point_cloud_triangulation(points, n_neighbors, mollify_factor, triangles)
    elif not isinstance(triangulation, PointCloudTriangulation):
        raise TypeError(f"triangulation must be a PointCloudTriangulation; got {type(triangulation).__name__}")
    tri = triangulation
    x = jnp.asarray(points)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.shape != (tri.n_points, 3):
        raise MeshError(f"points must have shape {(tri.n_points, 3)} for this triangulation; got {x.shape}")
    diag, off, mdiag = _cloud_values(x, tri._arrays(), tri.intrinsic._arrays(jnp), tri._meta, tri.intrinsic._meta)
    return SymmetricSparse(tri.pattern, diag, off), SymmetricSparse(SparsityPattern.diagonal(tri.n_points), mdiag,
                                                                  jnp.zeros(0, mdiag.dtype))


# -- the point-cloud type ------------------------------------------------------------------------------------------


@jax.tree_util.register_pytree_node_class
class PointCloud:
    """An immutable point cloud: differentiable positions and static neighbourhoods (its triangle soup).

    Parameters
    ----------
    points : array_like, shape (n, 3)
        Positions (float32/float64 kept; the only pytree leaf).
    n_neighbors : int
        Neighbourhood size for the soup (:func:`point_cloud_triangles`).
    triangles : np.ndarray, int, shape (t, 3), optional
        A precomputed soup; by default computed from ``points``.

    Attributes
    ----------
    points : Array, shape (n, 3)
    n_neighbors : int
    triangles : np.ndarray, int32, shape (t, 3)
        Static (pytree auxiliary data): :meth:`replace` keeps them, so the neighbourhoods stay fixed while the
        positions move.

    Raises
    ------
    MeshError, ValueError
        As :func:`point_cloud_triangles`.
    """

    __slots__ = ("points", "n_neighbors", "triangles", "_key")

    def __init__(self, points: Any, n_neighbors: int = 30, triangles: np.ndarray | None = None):
        if isinstance(points, jax.core.Tracer):
            raise MeshError("PointCloud(...) needs concrete points; inside jit/grad use cloud.replace(points=p)")
        p = np.asarray(points)
        _check_points(p, n_neighbors if triangles is None else 2)
        if triangles is None:
            triangles = point_cloud_triangles(p, n_neighbors)
        t = np.ascontiguousarray(triangles, np.int32)
        if t.ndim != 2 or t.shape[1] != 3 or (t.size and (t.min() < 0 or t.max() >= p.shape[0])):
            raise MeshError(f"triangles must be indices into the points, shape (t, 3); got shape {t.shape}")
        t.setflags(write=False)
        dt = jax.dtypes.canonicalize_dtype(p.dtype if p.dtype in (np.float32, np.float64) else float)
        object.__setattr__(self, "points", jnp.asarray(p, dtype=dt))
        object.__setattr__(self, "n_neighbors", int(n_neighbors))
        object.__setattr__(self, "triangles", t)
        object.__setattr__(self, "_key", (p.shape[0], int(n_neighbors), hash(t.tobytes())))

    def tree_flatten(self):
        return (self.points,), _Static(self.n_neighbors, self.triangles, self._key)

    @classmethod
    def tree_unflatten(cls, aux: _Static, children):
        obj = object.__new__(cls)
        object.__setattr__(obj, "points", children[0])
        object.__setattr__(obj, "n_neighbors", aux.n_neighbors)
        object.__setattr__(obj, "triangles", aux.triangles)
        object.__setattr__(obj, "_key", aux.key)
        return obj

    def __setattr__(self, name, value):
        raise AttributeError("PointCloud is immutable; use cloud.replace(points=...)")

    def replace(self, points: Float[Array, "n 3"]) -> PointCloud:
        """A cloud with new positions and the same soup; cheap, works on tracers inside ``jit``/``grad``."""
        shape = getattr(points, "shape", None)
        if shape != self.points.shape:
            raise MeshError(f"replacement points must have shape {self.points.shape}; got {shape}")
        return PointCloud.tree_unflatten(_Static(self.n_neighbors, self.triangles, self._key),
                                         (jnp.asarray(points),))

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def triangulation(self, mollify_factor: float = 1e-5) -> PointCloudTriangulation:
        """The soup's flips at the current (concrete) positions: :func:`point_cloud_triangulation`."""
        return point_cloud_triangulation(self.points, self.n_neighbors, mollify_factor, self.triangles)

    def laplacian(self, mollify_factor: float = 1e-5, triangulation: PointCloudTriangulation | None = None
                  ) -> tuple[SymmetricSparse, SymmetricSparse]:
        """Stiffness and mass: :func:`point_cloud_laplacian` on this cloud's soup."""
        return point_cloud_laplacian(self.points, mollify_factor=mollify_factor, triangles=self.triangles,
                                     triangulation=triangulation)

    def __repr__(self) -> str:
        return (f"PointCloud(n_points={self.n_points}, n_neighbors={self.n_neighbors}, "
                f"n_triangles={self.triangles.shape[0]}, dtype={self.points.dtype})")


class _Static:
    """Hashable auxiliary data of a :class:`PointCloud`."""

    __slots__ = ("n_neighbors", "triangles", "key")

    def __init__(self, n_neighbors: int, triangles: np.ndarray, key: tuple):
        self.n_neighbors, self.triangles, self.key = n_neighbors, triangles, key

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, _Static) and other.key == self.key
                and np.array_equal(other.triangles, self.triangles))



# -- consistent orientation of the soup ----------------------------------------------------------------------------


def oriented_point_cloud_triangles(points: Any, triangles: np.ndarray) -> np.ndarray:
    """The soup with consistently oriented triangles (host, NumPy): outward for a closed surface.

    Each fan of :func:`point_cloud_triangles` is oriented counter-clockwise in its centre's tangent frame, whose
    normal sign is arbitrary. Here each centre gets the normal ``n_i`` (the sum of its fan's triangle normals);
    the signs are made consistent by Hoppe et al.'s (1992) propagation along a minimum spanning tree of the soup's
    edges weighted by ``1 - |n_i . n_j|`` (one tree per connected component), the fans of flipped centres are
    reversed, and each component's global sign is chosen so that its soup has a non-negative signed volume (outward
    normals, as a closed mesh's counter-clockwise faces seen from outside).

    Parameters
    ----------
    points : array_like, float, shape (n, 3)
    triangles : np.ndarray, int, shape (t, 3)
        A soup ``(centre, a, b)`` from :func:`point_cloud_triangles` (fans grouped by centre).

    Returns
    -------
    np.ndarray, int32, shape (t, 3)
        The same triangles, ``(centre, b, a)`` where the centre's fan was reversed.

    Notes
    -----
    On an open or non-orientable surface the orientation is only as consistent as the surface allows (a Moebius
    strip has none), and the global sign of an open component is the one of its (open) signed volume. Used by
    :func:`jaxspectral.match` for the orientation term of a point cloud.
    """
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    n = p.shape[0]
    normals = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    nrm = np.zeros((n, 3))
    np.add.at(nrm, t[:, 0], normals)
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = nrm / np.where(length > 0, length, 1.0)
    # the soup's edges between centres and their fan neighbours, weighted by the normals' disagreement
    i = np.concatenate([t[:, 0], t[:, 0]])
    j = np.concatenate([t[:, 1], t[:, 2]])
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    key = np.unique(lo * n + hi)
    lo, hi = key // n, key % n
    w = 1.0 - np.abs(np.sum(nrm[lo] * nrm[hi], axis=1)) + 1e-12  # > 0: zero weights are no edges to SciPy
    graph = scipy.sparse.coo_matrix((w, (lo, hi)), shape=(n, n)).tocsr()
    tree = scipy.sparse.csgraph.minimum_spanning_tree(graph)
    tree = tree + tree.T
    n_comp, labels = scipy.sparse.csgraph.connected_components(tree, directed=False)
    sign = np.zeros(n)
    for c in range(n_comp):
        root = int(np.flatnonzero(labels == c)[0])
        order, pred = scipy.sparse.csgraph.breadth_first_order(tree, root, directed=False)
        sign[root] = 1.0
        # in breadth-first order every parent is settled before its children
        dots = np.sum(nrm[order[1:]] * nrm[pred[order[1:]]], axis=1)
        rel = np.where(dots < 0, -1.0, 1.0)
        for v, par, r in zip(order[1:], pred[order[1:]], rel, strict=True):
            sign[v] = sign[par] * r
    flip = sign[t[:, 0]] < 0
    out = t.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    # the global sign per component: a non-negative signed volume
    vol = np.einsum("ij,ij->i", p[out[:, 0]], np.cross(p[out[:, 1]], p[out[:, 2]]))
    comp_vol = np.bincount(labels[out[:, 0]], weights=vol, minlength=n_comp)
    rev = comp_vol[labels[out[:, 0]]] < 0
    out[rev] = out[rev][:, [0, 2, 1]]
    return np.ascontiguousarray(out, dtype=np.int32)


def load_point_cloud(path: str | os.PathLike, n_neighbors: int = 30, *, dtype: Any = None) -> PointCloud:
    """Read a point cloud: a point file, or the vertices of a mesh file (its faces ignored), in file order.

    Parameters
    ----------
    path : str or PathLike
        ``.xyz`` / ``.pts`` / ``.txt`` / ``.csv`` / ``.asc``: text, ``x y z`` first on each line (further columns,
        e.g. normals, colours or intensity, are ignored; ``#`` comments; an optional first line with the point
        count). Anything trimesh reads (``.ply`` with vertices only, ``.off`` with zero faces, or a mesh file:
        then its vertices, faces ignored).
    n_neighbors : int
        Neighbourhood size of the cloud's triangle soup (:class:`~jaxspectral.PointCloud`).
    dtype : optional
        Dtype of the positions (default: float64 when x64 is enabled, else float32).

    Returns
    -------
    PointCloud
        Point ``i`` is the ``i``-th point (or vertex) of the file.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    MeshError
        If the file holds no points, a malformed line, a non-finite coordinate, duplicate points, or too few
        points for ``n_neighbors`` (see :func:`~jaxspectral.point_cloud_triangles`).

    Examples
    --------
    >>> import os, tempfile, numpy as np
    >>> import jaxspectral as js
    >>> p = np.random.default_rng(0).normal(size=(200, 3))
    >>> path = os.path.join(tempfile.mkdtemp(), "cloud.xyz")
    >>> np.savetxt(path, p)
    >>> js.load_point_cloud(path, n_neighbors=10).n_points
    200
    """
    return PointCloud(read_points(path, dtype=dtype), n_neighbors=n_neighbors)
