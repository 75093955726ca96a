"""Point-cloud Laplacian after Sharp & Crane 2020 (section 5.7), differentiable for fixed neighbourhoods.

Pipeline (as ``robust_laplacian.point_cloud_laplacian``, without its quirks):

1. **Host, combinatorial** (:func:`point_cloud_triangles`): ``k`` nearest neighbours of every point
   (``scipy.spatial.cKDTree``); a tangent plane per point by PCA of the ``k + 1`` points (the point and its
   neighbours) centred on their mean; the neighbours projected to that plane; the 2-D Delaunay triangulation
   (``scipy.spatial.Delaunay``) of the point and its neighbours; the triangles incident to the point (its *fan*).
   The union of all fans, duplicates kept (a triangle can appear in the fans of its three corners), is a
   triangle soup on the cloud.
2. **The robust mesh Laplacian of that soup** (:mod:`._robust`: mollification, tufted cover, intrinsic Delaunay
   flips), divided by 3 as robust_laplacian does (each triangle appears in up to three fans).

The soup and the flips depend on the positions only combinatorially; the matrices are smooth functions of the
positions for a fixed soup and fixed flips, so gradients flow to the points (pass ``triangulation`` from
:func:`point_cloud_triangulation` under ``jit``/``grad``, as for ``laplacian(mesh, kind="robust")``).

Differences from robust_laplacian (v1.1.0):

- its tangent-plane centre is ``sum(neighbours) / (k + 1)`` (the point counted in the divisor, not in the
  sum), which is not translation invariant; here the centre is the mean of the ``k + 1`` points;
- its neighbour order and local triangulation depend on the input order (nanoflann ties, an angular sweep
  with perturbations); here the neighbours are ordered by (squared distance, lexicographic rank of the
  coordinates), the triangulation is Qhull's Delaunay triangulation of that ordered neighbourhood, and the
  whole mesh stage runs on the points in lexicographic order, so permuting the input permutes the operator
  exactly;
- its local triangulation is an angular sweep with tolerances; ours is the exact Delaunay triangulation of
  the projected neighbourhood.

This module is the operator layer: it imports mesh, sparse and robust-Laplacian helpers, nothing from the
eigensolvers.
"""

from __future__ import annotations

import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.spatial
from jaxtyping import Array, Float

from ._errors import MeshError, MeshWarning
from ._mesh import Mesh
from ._robust import (
    IntrinsicTriangulation,
    _check_kind,
    _flip_to_delaunay,
    _mollify_np,
    _tufted_cover,
    intrinsic_laplacian,
)
from ._sparse import SparsityPattern, SymmetricSparse

__all__ = ["PointCloud", "PointCloudTriangulation", "point_cloud_triangles", "point_cloud_triangulation",
           "point_cloud_laplacian"]

#: a neighbourhood is collinear (no tangent plane, no fan) when its second covariance eigenvalue is below this
#: fraction of the largest
COLLINEAR_RTOL = 1e-10
#: two points closer than this fraction of the bounding-box diagonal are duplicates (an error)
DUPLICATE_RTOL = 1e-12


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
    extra = min(n - 1 - k, 4)
    out = np.empty((n, k), np.int64)
    todo = np.arange(n)
    while todo.size:
        q = k + 1 + extra
        _, idx = tree.query(p[todo], k=q)
        idx = idx.reshape(todo.size, q)
        d2 = np.sum((p[idx] - p[todo, None, :]) ** 2, axis=2)
        order = np.lexsort((idx, d2), axis=1)  # by squared distance, then index
        idx = np.take_along_axis(idx, order, axis=1)
        d2 = np.take_along_axis(d2, order, axis=1)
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
    counter-clockwise in the centre's tangent frame; centres in index order."""
    n, k = nbrs.shape
    hood = np.concatenate([p[:, None, :], p[nbrs]], axis=1)  # (n, k + 1, 3), the point first
    mean = hood.mean(axis=1, keepdims=True)
    x = hood - mean
    cov = np.einsum("nki,nkj->nij", x, x)
    lam, vec = np.linalg.eigh(cov)  # ascending: vec[..., 0] is the normal
    rel = hood - hood[:, :1, :]
    uv = np.stack([np.einsum("nki,ni->nk", rel, vec[:, :, 2]), np.einsum("nki,ni->nk", rel, vec[:, :, 1])], axis=2)
    collinear = lam[:, 1] <= COLLINEAR_RTOL * lam[:, 2]
    out = []
    for i in range(n):
        if collinear[i]:
            continue
        try:
            tri = scipy.spatial.Delaunay(uv[i])
        except scipy.spatial.QhullError:
            continue
        s = tri.simplices
        s = s[np.any(s == 0, axis=1)]
        if s.shape[0] == 0:
            continue
        # rotate each triangle so the centre (local index 0) comes first, keeping its orientation
        pos = np.argmax(s == 0, axis=1)
        s = np.stack([s[np.arange(s.shape[0]), (pos + j) % 3] for j in range(3)], axis=1)
        a, b = uv[i][s[:, 1]], uv[i][s[:, 2]]  # the centre is at the origin
        cw = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0] < 0
        s[cw] = s[cw][:, [0, 2, 1]]
        glob = np.concatenate([[i], nbrs[i]])[s]
        out.append(glob)
    if not out:
        return np.zeros((0, 3), np.int64)
    return np.concatenate(out)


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
    ``<= 1e-10`` times the largest) has no tangent plane and contributes no fan; so does one whose projection
    is degenerate for Qhull, or one where the point projects inside a neighbour's position. A planar
    neighbourhood is the ideal case. A neighbourhood that is nearly isotropic (a blob, or ``k`` much larger
    than the sampling of a thin part) has an ill-defined normal: the result is deterministic but not
    stable under rotation there.
    """
    p = _check_points(points, n_neighbors)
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
    # fans in the centres' input order (stable: within a fan, Qhull's order of the lexicographic problem)
    soup = order[soup_sorted]
    soup = soup[np.argsort(soup[:, 0], kind="stable")]
    return np.ascontiguousarray(soup, dtype=np.int32)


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
        The robust (tufted-cover) flips of the soup, in the labels of ``points[order]``.
    n_neighbors : int
        ``k`` (informational; ``None`` when the soup was given).
    mollify_factor : float
        As for :func:`jaxspectral.intrinsic_triangulation`.
    """

    def __init__(self, triangles: np.ndarray, order: np.ndarray, intrinsic: IntrinsicTriangulation,
                 n_neighbors: int | None):
        self.triangles = triangles
        self.order = np.ascontiguousarray(order, np.int64)
        self.order.setflags(write=False)
        self.intrinsic = intrinsic
        self.n_neighbors = n_neighbors
        self.mollify_factor = intrinsic.mollify_factor
        n = self.order.size
        inv = np.empty(n, np.int64)
        inv[self.order] = np.arange(n)
        self._inverse = inv
        pat = intrinsic.pattern
        r, c = self.order[pat.rows], self.order[pat.cols]
        lo, hi = np.minimum(r, c), np.maximum(r, c)
        perm = np.lexsort((hi, lo))
        self._offdiag_perm = perm  # entry e of the output is entry perm[e] of the sorted-label result
        self.pattern = SparsityPattern(n, lo[perm], hi[perm])

    @property
    def n_points(self) -> int:
        return int(self.order.size)

    def __hash__(self) -> int:
        return hash((self.intrinsic, self.order.tobytes()))

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, PointCloudTriangulation) and other.intrinsic == self.intrinsic
                and np.array_equal(other.order, self.order))

    def __repr__(self) -> str:
        return (f"PointCloudTriangulation(n_points={self.n_points}, n_triangles={self.triangles.shape[0]}, "
                f"mollify_factor={self.mollify_factor}, n_flips={self.intrinsic.n_flips})")


def _soup_mesh(points_sorted: np.ndarray, soup_sorted: np.ndarray) -> Mesh:
    with warnings.catch_warnings():  # the soup has duplicate faces and non-manifold edges by construction
        warnings.simplefilter("ignore", MeshWarning)
        return Mesh(points_sorted, soup_sorted)


def _soup_triangulation(mesh: Mesh, factor: float) -> IntrinsicTriangulation:
    """The robust flips of the soup mesh (as ``intrinsic_triangulation(mesh, "robust")``, with the stacked
    cover)."""
    v = np.asarray(mesh.vertices, np.float64)
    topo = mesh.topology
    e = topo.edges
    le = np.sqrt(np.sum((v[e[:, 1]] - v[e[:, 0]]) ** 2, axis=1))
    faces, he_edge, edge_he, origin = _tufted_cover(v, topo, stacked=True)
    q = (_mollify_np(le, topo.face_edges, factor) if factor > 0 else le) ** 2
    q = q[origin].copy()
    rounds = _flip_to_delaunay(q, faces, he_edge, edge_he)
    return IntrinsicTriangulation("robust", factor, topo, faces, he_edge.reshape(-1, 3), edge_he, origin, rounds)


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
    """
    if triangles is None:
        p = _check_points(points, n_neighbors)
        soup = point_cloud_triangles(p, n_neighbors)
        k: int | None = int(n_neighbors)
    else:
        p = _check_points(points, 2)
        soup = np.asarray(triangles)
        if soup.ndim != 2 or soup.shape[1] != 3 or not np.issubdtype(soup.dtype, np.integer):
            raise MeshError(f"triangles must be an integer array of shape (t, 3); got {soup.dtype} {soup.shape}")
        soup = np.ascontiguousarray(soup, np.int32)
        k = None
    order = _lex_order(p)
    inv = np.empty(order.size, np.int64)
    inv[order] = np.arange(order.size)
    factor = _check_kind("robust", mollify_factor)
    ss = np.sort(inv[soup], axis=1)  # orientation plays no part in the tufted cover: sorted triples
    ss = ss[np.lexsort((ss[:, 2], ss[:, 1], ss[:, 0]))]  # a canonical face order, copies consecutive
    mesh = _soup_mesh(p[order], ss)
    intr = _soup_triangulation(mesh, factor)
    soup = soup.copy()
    soup.setflags(write=False)
    return PointCloudTriangulation(soup, order, intr, k)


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
    mesh = Mesh.tree_unflatten(tri.intrinsic.topology, (x[tri.order],))
    C, M = intrinsic_laplacian(mesh, "lumped", "robust", tri.mollify_factor, tri.intrinsic)
    inv = tri._inverse
    diag = C.diag[inv] / 3.0
    off = C.offdiag[tri._offdiag_perm] / 3.0
    mdiag = M.diag[inv] / 3.0
    n = tri.n_points
    return SymmetricSparse(tri.pattern, diag, off), SymmetricSparse(SparsityPattern.diagonal(n), mdiag,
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
        dt = p.dtype if p.dtype in (np.float32, np.float64) else jnp.result_type(float)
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

