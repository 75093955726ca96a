"""DiffusionNet's precomputed operators: lumped mass, Laplace eigenpairs, tangent frames and vertex gradients.

The construction follows ``diffusion_net.geometry.compute_operators`` (Sharp et al. 2022, nmwsharp/diffusion-net)
and geomfum 1.0.0's ``TriangleMesh`` operators, computed on the host in float64 and cast to the requested dtype:

- **Laplacian and mass.** Meshes: the weak cotangent Laplacian ``C`` and the barycentric lumped mass of
  :func:`jaxspectral.laplacian` (equal to ``potpourri3d.cotan_laplacian`` / ``vertex_areas``), the mass
  regularised as the reference does, ``mass + 1e-8 * mean(mass)``. Point clouds: :func:`jaxspectral.
  point_cloud_laplacian` (Sharp & Crane 2020; it differs from ``robust_laplacian.point_cloud_laplacian`` by its
  normal estimate and local triangulation, see :mod:`jaxspectral._pointcloud`), mass unregularised as the
  reference.
- **Eigenpairs** of ``(C + 1e-8 I) phi = lambda diag(mass) phi`` (the reference's ``L + eps I``), ascending,
  clipped at 0, ``evecs.T @ (mass * evecs) = I``, through :func:`jaxspectral.eigsh`.
- **Frames** (rows ``basis_x, basis_y, normal``): mesh vertex normals are the normalised sums of the unit face
  normals; point-cloud normals the smallest right singular vector of the ``n_neighbors`` nearest neighbours'
  offsets (unoriented, LAPACK's sign, as the reference); ``basis_x`` is ``[1, 0, 0]`` (``[0, 1, 0]`` where
  ``|n_x| >= 0.9``) projected to the tangent plane and normalised; ``basis_y = normal x basis_x``.
- **Gradients**: at every vertex ``i`` a least-squares fit over its outgoing edges ``i -> j`` (the Laplacian's
  off-diagonal pattern for meshes, the k nearest neighbours for clouds), edge vectors in the tangent frame of
  ``i`` as the rows of ``A``: ``(A^T A + 1e-5 I)^{-1} A^T`` applied to ``f_j - f_i``. ``grad_x`` and ``grad_y``
  are the real and imaginary parts of the reference's complex ``gradX + i gradY``.

Differences from the references, on purpose:

- geomfum 1.0.0 builds the gradient from the edges ``(i, j)`` with ``i < j`` only (``TriangleMesh.edges``), so
  vertex ``i`` fits its gradient to its higher-numbered neighbours only (the last vertex gets a zero gradient);
  here, as in diffusion-net, every vertex uses all its neighbours.
- diffusion-net normalises face normals and ``basis_x`` as ``x / (|x| + 1e-6)``, so its "unit" vectors are short
  by a relative ``1e-6 / |x|`` (``|x|`` is twice the face area for face normals: small faces weigh less in the
  vertex normals, a scale-dependent weighting); here they are exactly unit by default (as geomfum's, which adds
  1e-12); ``normalize_eps=1e-6`` reproduces diffusion-net.
- A vertex used by no face gets the normal ``[0, 0, 1]`` and a zero gradient row (the reference draws a random
  normal); a referenced vertex whose face normals cancel raises :class:`~jaxspectral.MeshError`.

Gather layout of the gradients (speed only; the same values as the COO leaves, up to the order of float
summation): with XLA CPU a COO ``segment_sum`` over the ``nnz`` entries (and the scatter-add of a gather's
backward pass) is several times slower than gathers (the cat, 7,207 vertices, 128 channels: about 30 ms against
5 ms per application). So the operators also hold the gradient matrices in a blocked ELL layout, one for ``G``
(the forward pass) and one for ``G^T`` (the backward pass, through a custom VJP). Each row's entries, in COO order,
fill "virtual rows" of ``ELL_WIDTH`` slots: row ``i``'s first ``ELL_WIDTH`` entries are virtual row ``i``, further
chunks are the overflow virtual rows ``n, n + 1, ...``, owned by row ``ell_owner[v - n]``. Applying ``G`` is one
gather per slot and a slot sum (``x`` and ``y`` components share the gathers), plus a scatter-add of the overflow
rows into their owners. Static shapes: ``(n + X, ELL_WIDTH)``, ``X`` the overflow rows: exact for one shape (the
cat: 442), ``ceil(nnz / ELL_WIDTH)`` when padded (:func:`pad_operators`; a bound for any shape of at most ``nnz``
entries, so that every shape padded to the same ``(n, nnz)`` has the same shapes; the empty overflow rows cost
about as much work as the real ones: pass ``overflow`` for less).

Layering: ``jaxspectral.nn`` sits above the operators and the eigensolvers; this module imports them, nothing
from the rest of ``nn``.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.spatial
from jaxtyping import Array, Float, Int

from .._eigsh import Method, eigsh
from .._errors import MeshError
from .._geometry import cotangents_from_squared_lengths, face_areas_from_squared_lengths, squared_edge_lengths
from .._mesh import Mesh
from .._operators import edge_pattern
from .._pointcloud import PointCloud, point_cloud_laplacian
from .._sparse import SparsityPattern, SymmetricSparse

__all__ = ["DiffusionOperators", "diffusion_operators", "ell_layout", "pad_operators", "tangent_frames",
           "vertex_gradients"]

#: the reference's regularisation of the Laplacian (``L + eps I``) and of the mesh mass (``+ eps * mean``)
EIG_EPS = 1e-8
#: the reference's Tikhonov term in the per-vertex least squares ``(A^T A + eps I)^{-1} A^T``
GRAD_EPS = 1e-5
#: slots per virtual row of the gradients' gather layout (a mesh vertex has 7 entries on average: itself and 6
#: neighbours; a row with more spills into overflow virtual rows)
ELL_WIDTH = 8


class DiffusionOperators(eqx.Module):
    """The operators DiffusionNet needs for one shape: a pytree of arrays (stackable, vmappable, cacheable).

    Float leaves share one dtype (float32 or float64); the gradient's index leaves are int32. A padded shape
    (:func:`pad_operators`) has extra vertices with zero mass, zero eigenvector rows, zero gradient rows and zero
    frames: the real vertices are those with ``mass > 0`` (:attr:`mask`).

    Attributes
    ----------
    mass : (n,) float
        Lumped vertex mass (mesh: vertex areas ``+ 1e-8 * mean``; cloud: the point-cloud Laplacian's mass).
    evals : (k,) float
        Ascending eigenvalues, clipped at 0.
    evecs : (n, k) float
        Eigenvectors, ``evecs.T @ (mass[:, None] * evecs) = I``.
    grad_rows, grad_cols : (nnz,) int32
        Pattern of the gradient matrices, sorted by row; static length ``nnz`` (padding entries have value 0).
    grad_x, grad_y : (nnz,) float
        Values of the X and Y (tangent-frame) components of the vertex gradient: ``(G_x f)_i =
        sum_e grad_x[e] f[grad_cols[e]]`` over the entries ``e`` with ``grad_rows[e] == i``.
    frames : (n, 3, 3) float
        Rows ``basis_x, basis_y, normal`` per vertex.
    ell_index, ell_owner, ell_weight : (n + X, w) int32, (X,) int32, (n + X, w, 2) float, optional
        The gradients in the gather layout (module docstring): ``ell_weight[v, s] = (grad_x, grad_y)`` of the entry
        in slot ``s`` of virtual row ``v``, its column ``ell_index[v, s]`` (zero weight and column 0 in unused
        slots); ``ell_owner`` the row of each overflow virtual row. ``None`` in operators built without them
        (e.g. read from an older cache): :meth:`gradient` then falls back to the COO leaves.
    ellt_index, ellt_owner, ellt_weight : (n + XT, w) int32, (XT,) int32, (n + XT, w, 2) float, optional
        The same for the transposed matrices ``G_x^T``, ``G_y^T`` (used by the backward pass).
    """

    mass: Float[Array, " n"]
    evals: Float[Array, " k"]
    evecs: Float[Array, "n k"]
    grad_rows: Int[Array, " nnz"]
    grad_cols: Int[Array, " nnz"]
    grad_x: Float[Array, " nnz"]
    grad_y: Float[Array, " nnz"]
    frames: Float[Array, "n 3 3"]
    ell_index: Int[Array, "v w"] | None = None
    ell_owner: Int[Array, " x"] | None = None
    ell_weight: Float[Array, "v w 2"] | None = None
    ellt_index: Int[Array, "vt w"] | None = None
    ellt_owner: Int[Array, " xt"] | None = None
    ellt_weight: Float[Array, "vt w 2"] | None = None

    @property
    def n_vertices(self) -> int:
        """Number of vertices ``n`` (padded ones included)."""
        return int(self.mass.shape[-1])

    @property
    def k(self) -> int:
        """Number of eigenpairs."""
        return int(self.evals.shape[-1])

    @property
    def nnz(self) -> int:
        """Stored gradient entries (padding included)."""
        return int(self.grad_x.shape[-1])

    @property
    def dtype(self):
        return self.mass.dtype

    @property
    def mask(self) -> Array:
        """(n,) bool: the real (not padded) vertices, ``mass > 0``."""
        return self.mass > 0

    def gradient(self, x: Float[Array, "n c"]) -> tuple[Float[Array, "n c"], Float[Array, "n c"]]:
        """``(G_x x, G_y x)``: tangent-frame gradient components of vertex features ``x`` (n, c) or (n,).

        With the gather layout (the default): one gather and slot sum per direction, the backward pass a gather
        through ``G^T`` (a custom VJP), no scatter but the overflow rows'. Without it: a gather and a sorted
        segment sum over the ``nnz`` COO entries. No dense (n, n) matrix; works under ``jit``/``vmap``/``grad``
        (also with respect to the operators' values: cotangents go to the leaves used).
        """
        if self.ell_index is not None:
            g = self.gradient_stacked(x.reshape(x.shape[0], -1))
            return g[:, 0].reshape(x.shape), g[:, 1].reshape(x.shape)
        xc = x[self.grad_cols]  # (nnz, c)
        wx = self.grad_x.reshape(self.grad_x.shape + (1,) * (x.ndim - 1))
        wy = self.grad_y.reshape(wx.shape)
        n = x.shape[0]
        gx = jax.ops.segment_sum(wx * xc, self.grad_rows, num_segments=n, indices_are_sorted=True)
        gy = jax.ops.segment_sum(wy * xc, self.grad_rows, num_segments=n, indices_are_sorted=True)
        return gx, gy

    def gradient_stacked(self, x: Float[Array, "n c"]) -> Float[Array, "n 2 c"]:
        """``[G_x x, G_y x]`` stacked on axis 1, (n, 2, c): :meth:`gradient` without splitting its result (the
        gather layout computes both components as one array; ``reshape(2 n, c)`` of it is free)."""
        if self.ell_index is None:
            return jnp.stack(self.gradient(x), axis=1)
        return _ell_gradient(self.ell_index, self.ell_owner, self.ell_weight, self.ellt_index, self.ellt_owner,
                             self.ellt_weight, x)

    def gradient_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Dense (n, n) ``G_x``, ``G_y`` as NumPy arrays (for tests and inspection; O(n^2) memory)."""
        n = self.n_vertices
        rows, cols = np.asarray(self.grad_rows), np.asarray(self.grad_cols)
        out = []
        for vals in (self.grad_x, self.grad_y):
            g = np.zeros((n, n), dtype=np.asarray(vals).dtype)
            np.add.at(g, (rows, cols), np.asarray(vals))
            out.append(g)
        return out[0], out[1]


# -- gather layout of the gradients ---------------------------------------------------------------------------------


def _ell_slot_sums(index: Array, weight: Array, xs: tuple[Array, ...]) -> Array:
    """``sum_s weight[:, s] * x[index[:, s]]`` over the slots of a gather layout's virtual rows.

    One input ``x`` (n, c): both components, (v, 2, c) (each slot's gather shared). Two inputs ``a``, ``b``
    (n, c): ``sum_s weight[:, s, 0] a[index[:, s]] + weight[:, s, 1] b[index[:, s]]`` (v, c) (the transposed
    application; gathering rows of one (n, 2, c) array instead is several times slower with XLA CPU)."""
    acc = None
    for s in range(index.shape[1]):
        i = index[:, s]
        if len(xs) == 1:
            term = weight[:, s, :, None] * xs[0][i][:, None, :]
        else:
            term = weight[:, s, 0:1] * xs[0][i] + weight[:, s, 1:2] * xs[1][i]
        acc = term if acc is None else acc + term
    return acc


def _ell_rows(index: Array, owner: Array, weight: Array, xs: tuple[Array, ...]) -> Array:
    """Slot sums of the virtual rows ``[0, n)``, plus the overflow rows ``[n, n + X)`` scattered into their owners.

    The two ranges are summed apart, so that every gather has one consumer and XLA fuses or streams it (one sum
    sliced in two materialises every gathered block first); the scatter works on 2-d rows."""
    n = xs[0].shape[0]
    head = _ell_slot_sums(index[:n], weight[:n], xs)
    if owner.shape[0] == 0:
        return head
    tail = _ell_slot_sums(index[n:], weight[n:], xs)
    return head.reshape(n, -1).at[owner].add(tail.reshape(owner.shape[0], -1)).reshape(head.shape)


def _ell_apply(index: Array, owner: Array, weight: Array, x: Array) -> Array:
    """``[G_x x, G_y x]`` (n, 2, c) of ``x`` (n, c) from a gather layout."""
    return _ell_rows(index, owner, weight, (x,))


def _ell_apply_t(index: Array, owner: Array, weight: Array, a: Array, b: Array) -> Array:
    """``G_x^T a + G_y^T b`` (n, c) of ``a``, ``b`` (n, c) from the transposed gather layout."""
    return _ell_rows(index, owner, weight, (a, b))


@jax.custom_vjp
def _ell_gradient(index, owner, weight, t_index, t_owner, t_weight, x):
    """``[G_x x, G_y x]`` (n, 2, c) from the gather layout; the backward pass applies ``G^T`` from the transposed
    layout."""
    return _ell_apply(index, owner, weight, x)


def _ell_gradient_fwd(index, owner, weight, t_index, t_owner, t_weight, x):
    return _ell_apply(index, owner, weight, x), (index, owner, weight, t_index, t_owner, t_weight, x)


def _ell_gradient_bwd(res, cot):
    index, owner, weight, t_index, t_owner, t_weight, x = res
    cx, cy = cot[:, 0], cot[:, 1]
    x_bar = _ell_apply_t(t_index, t_owner, t_weight, cx, cy)  # G_x^T cx + G_y^T cy
    # cotangent of the forward layout's values (dead code that XLA removes unless the operators are
    # differentiated): weight_bar[v, s, d] = <cot[row(v), d], x[index[v, s]]>, row(v) = v or owner[v - n]
    rows = jnp.concatenate([jnp.arange(x.shape[0], dtype=owner.dtype), owner])
    xg = x[index]  # (n + X, w, c)
    w_bar = jnp.stack([jnp.einsum("vc,vsc->vs", cx[rows], xg), jnp.einsum("vc,vsc->vs", cy[rows], xg)], axis=-1)
    return None, None, w_bar.astype(weight.dtype), None, None, None, x_bar


_ell_gradient.defvjp(_ell_gradient_fwd, _ell_gradient_bwd)


def ell_layout(rows: np.ndarray, cols: np.ndarray, gx: np.ndarray, gy: np.ndarray, n: int,
               width: int = ELL_WIDTH) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Host NumPy: the gather layout (module docstring) of the (n, n) matrices with COO entries ``(rows, cols)``
    and values ``gx``, ``gy`` (entries of a row in the order given).

    Returns
    -------
    index : (n + X, width) int32
    owner : (X,) int32
    weight : (n + X, width, 2), the dtype of ``gx``
    """
    rows = np.asarray(rows, np.int64)
    order = np.argsort(rows, kind="stable")
    rows, cols = rows[order], np.asarray(cols, np.int64)[order]
    vals = np.stack([np.asarray(gx)[order], np.asarray(gy)[order]], axis=-1)
    deg = np.bincount(rows, minlength=n)
    start = np.cumsum(deg) - deg
    pos = np.arange(rows.shape[0]) - start[rows]
    chunk, slot = pos // width, pos % width
    extra = np.maximum(-(-deg // width) - 1, 0)  # overflow virtual rows per row
    first_extra = n + np.cumsum(extra) - extra
    vrow = np.where(chunk == 0, rows, first_extra[rows] + chunk - 1)
    n_virtual = n + int(extra.sum())
    index = np.zeros((n_virtual, width), np.int32)
    weight = np.zeros((n_virtual, width, 2), vals.dtype)
    index[vrow, slot] = cols
    weight[vrow, slot] = vals
    owner = np.repeat(np.arange(n), extra).astype(np.int32)
    return index, owner, weight


def _ell_leaves(rows: np.ndarray, cols: np.ndarray, gx: np.ndarray, gy: np.ndarray, n: int, dtype: Any
                ) -> dict[str, Array]:
    """The six gather-layout leaves of :class:`DiffusionOperators` from the COO gradients."""
    index, owner, weight = ell_layout(rows, cols, gx, gy, n)
    t_index, t_owner, t_weight = ell_layout(cols, rows, gx, gy, n)
    return dict(ell_index=jnp.asarray(index), ell_owner=jnp.asarray(owner), ell_weight=jnp.asarray(weight, dtype),
                ellt_index=jnp.asarray(t_index), ellt_owner=jnp.asarray(t_owner),
                ellt_weight=jnp.asarray(t_weight, dtype))


def _pad_ell(index: Array, owner: Array, weight: Array, n0: int, n: int, n_overflow: int
             ) -> tuple[Array, Array, Array]:
    """A gather layout of ``n0`` rows padded to ``n`` rows and ``n_overflow`` overflow rows (all empty)."""
    x0 = owner.shape[0]
    if n_overflow < x0:
        raise ValueError(f"cannot pad {x0} overflow rows of the gradients' gather layout to {n_overflow}: choose "
                         f"overflow >= {x0}")

    def grow(a):
        z = lambda m: jnp.zeros((m,) + a.shape[1:], a.dtype)  # noqa: E731
        return jnp.concatenate([a[:n0], z(n - n0), a[n0:], z(n_overflow - x0)], axis=0)

    return grow(index), jnp.pad(owner, (0, n_overflow - x0)), grow(weight)


# -- host construction (NumPy, float64) ----------------------------------------------------------------------------


def _normalize_rows(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    safe = np.where(norm > 0, norm, 1.0)
    return np.where(norm > 0, x / safe, 0.0), norm[..., 0]


def mesh_vertex_normals(vertices: np.ndarray, faces: np.ndarray, normalize_eps: float = 0.0) -> np.ndarray:
    """Unit vertex normals: normalised sums of the unit normals of the incident faces (diffusion-net's
    ``mesh_vertex_normals``; degenerate faces contribute nothing). Zero rows where the sum vanishes.
    ``normalize_eps > 0`` divides the face normals by ``|n| + normalize_eps`` instead (diffusion-net: 1e-6)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    raw = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if normalize_eps:
        unit = raw / (np.linalg.norm(raw, axis=1, keepdims=True) + normalize_eps)
    else:
        unit, _ = _normalize_rows(raw)
    acc = np.zeros_like(v)
    for c in range(3):
        np.add.at(acc, f[:, c], unit)
    normals, _ = _normalize_rows(acc)
    return normals


def cloud_normals(points: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """PCA normals of a point cloud as diffusion-net's ``neighborhood_normal``: the last right singular vector
    of the (k, 3) offsets ``p[neighbors[i]] - p[i]`` (not mean-centred; sign as LAPACK returns it)."""
    p = np.asarray(points, np.float64)
    offsets = p[neighbors] - p[:, None, :]
    _, _, vh = np.linalg.svd(offsets, full_matrices=False)
    normal = vh[:, 2, :]
    return normal / np.linalg.norm(normal, axis=-1, keepdims=True)


def tangent_frames(normals: np.ndarray, normalize_eps: float = 0.0) -> np.ndarray:
    """(n, 3, 3) frames with rows ``basis_x, basis_y, normal`` from unit ``normals`` (n, 3).

    ``basis_x`` is ``[1, 0, 0]``, or ``[0, 1, 0]`` where ``|normal . [1, 0, 0]| >= 0.9``, projected to the tangent
    plane and normalised (divided by ``|b| + normalize_eps``; diffusion-net: 1e-6); ``basis_y = normal x basis_x``
    (as diffusion-net's ``build_tangent_frames``).
    """
    nrm = np.asarray(normals, np.float64)
    n = nrm.shape[0]
    cand1 = np.broadcast_to(np.array([1.0, 0.0, 0.0]), (n, 3))
    cand2 = np.broadcast_to(np.array([0.0, 1.0, 0.0]), (n, 3))
    bx = np.where((np.abs(nrm[:, 0]) < 0.9)[:, None], cand1, cand2)
    bx = bx - np.sum(bx * nrm, axis=1, keepdims=True) * nrm
    bx = bx / (np.linalg.norm(bx, axis=1, keepdims=True) + normalize_eps)
    by = np.cross(nrm, bx)
    return np.stack([bx, by, nrm], axis=1)


def vertex_gradients(vertices: np.ndarray, frames: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                     eps: float = GRAD_EPS) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares vertex gradients in the tangent frames over the directed edges ``rows[e] -> cols[e]``.

    Parameters
    ----------
    vertices : (n, 3) float64
    frames : (n, 3, 3) float64
        From :func:`tangent_frames`.
    rows, cols : (e,) int
        Directed edges ``i -> j`` (``i != j``, no duplicates); vertex ``i`` fits its gradient to its out-edges.
    eps : float
        Tikhonov term of ``(A^T A + eps I)^{-1} A^T`` (the reference's 1e-5).

    Returns
    -------
    grad_rows, grad_cols : (nnz,) int32, sorted by (row, col); the diagonal is stored for every vertex.
    grad_x, grad_y : (nnz,) float64
    """
    v = np.asarray(vertices, np.float64)
    n = v.shape[0]
    rows = np.asarray(rows, np.int64)
    cols = np.asarray(cols, np.int64)
    keep = rows != cols
    rows, cols = rows[keep], cols[keep]
    e = v[cols] - v[rows]
    ex = np.sum(e * frames[rows, 0], axis=1)
    ey = np.sum(e * frames[rows, 1], axis=1)
    a = np.bincount(rows, ex * ex, n) + eps  # A^T A + eps I = [[a, b], [b, c]]
    b = np.bincount(rows, ex * ey, n)
    c = np.bincount(rows, ey * ey, n) + eps
    det = a * c - b * b
    i00, i01, i11 = c / det, -b / det, a / det
    wx = i00[rows] * ex + i01[rows] * ey  # column j of (A^T A + eps I)^{-1} A^T
    wy = i01[rows] * ex + i11[rows] * ey
    diag_x = -np.bincount(rows, wx, n)
    diag_y = -np.bincount(rows, wy, n)
    all_rows = np.concatenate([rows, np.arange(n)])
    all_cols = np.concatenate([cols, np.arange(n)])
    gx = np.concatenate([wx, diag_x])
    gy = np.concatenate([wy, diag_y])
    order = np.lexsort((all_cols, all_rows))
    return (all_rows[order].astype(np.int32), all_cols[order].astype(np.int32), gx[order], gy[order])


def _knn(points: np.ndarray, k: int) -> np.ndarray:
    """(n, k) nearest neighbours of every point, itself left out, nearest first (``scipy.spatial.cKDTree``)."""
    _, idx = scipy.spatial.cKDTree(points).query(points, k=k + 1)
    self_mask = idx != np.arange(points.shape[0])[:, None]
    # drop exactly one entry per row: the point itself, or the farthest one among many duplicates
    self_mask[self_mask.all(axis=1), -1] = False
    return idx[self_mask].reshape(points.shape[0], k)


def _check_finite(v: np.ndarray, what: str) -> None:
    bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
    if bad.size:
        raise MeshError(f"{what} {bad[:10].tolist()} {'have' if bad.size > 1 else 'has'} non-finite coordinates "
                        f"({bad.size} in all); DiffusionNet operators need finite positions: fix or remove them")


def _check_k(k: int, n: int) -> None:
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive int; got {k!r}")
    if k >= n:
        raise ValueError(f"k = {k} eigenpairs need more vertices than that: this shape has n = {n}; use k <= {n - 1}")


def diffusion_operators(
    shape: Mesh | PointCloud,
    k: int = 128,
    *,
    dtype: Any = jnp.float32,
    n_neighbors: int = 30,
    method: Method = "auto",
    tol: float | None = None,
    cotan_denom_eps: float = 1e-10,
    normalize_eps: float = 0.0,
) -> DiffusionOperators:
    """DiffusionNet's operators of a mesh or point cloud, computed in float64 on the host, cast to ``dtype``.

    Parameters
    ----------
    shape : Mesh or PointCloud
        A triangle mesh (cotangent Laplacian) or a point cloud (:func:`jaxspectral.point_cloud_laplacian` on its
        own soup; ``n_neighbors`` nearest neighbours for normals and gradients). Concrete positions (not traced).
    k : int
        Number of eigenpairs (the reference's ``k_eig``, default 128), ``1 <= k < n``.
    dtype : float32 or float64
        Float dtype of the result (float64 needs ``jax_enable_x64``).
    n_neighbors : int
        Point clouds only: neighbourhood size of the normals and gradients (the reference's 30).
    method, tol
        Passed to :func:`jaxspectral.eigsh` (``tol`` defaults to 1e-10, tighter than eigsh's float64 default).
    cotan_denom_eps : float
        Meshes only: the reference's ``potpourri3d.cotan_laplacian(..., denom_eps=1e-10)`` regularisation,
        ``cot = (u . w) / (|u x w| + denom_eps)`` (absolute, in squared length units: it matters for faces of
        area near 1e-10, e.g. 3e-4 relative on the lion's smallest faces). 0 gives :func:`jaxspectral.laplacian`.
    normalize_eps : float
        0 (default, as geomfum): exactly unit face normals and ``basis_x``. diffusion-net normalises both as
        ``x / (|x| + 1e-6)``; pass 1e-6 to reproduce it. That eps is absolute: face normals of faces with
        ``|u x w| = 2 A`` near 1e-6 are shortened, so they weigh less in the vertex normal (on the lion, 2,508 of
        5,000 vertex normals move by more than 1e-3).

    Returns
    -------
    DiffusionOperators
        ``mass`` (n,), ``evals`` (k,), ``evecs`` (n, k), ``grad_*`` (nnz,), ``frames`` (n, 3, 3); see the
        module docstring for the conventions.

    Raises
    ------
    MeshError
        Non-finite positions (naming the vertices), a referenced vertex without a normal.
    ValueError
        ``k`` not in ``[1, n)``; float64 requested without ``jax_enable_x64``.

    Examples
    --------
    >>> import jaxspectral as js
    >>> from jaxspectral.nn import diffusion_operators
    >>> ops = diffusion_operators(js.shapes.icosphere(2), k=16)
    >>> ops.evecs.shape, ops.frames.shape
    ((162, 16), (162, 3, 3))
    """
    dtype = jnp.dtype(dtype)
    if dtype not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
        raise ValueError(f"dtype must be float32 or float64; got {dtype}")
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise ValueError("dtype=float64 needs jax_enable_x64 (jax.config.update('jax_enable_x64', True))")
    if isinstance(shape, Mesh):
        v = np.asarray(shape.vertices, np.float64)
        _check_finite(v, "vertices")
        _check_k(k, v.shape[0])
        C, mass = cotan_operators(v, shape, cotan_denom_eps)
        mass = mass + EIG_EPS * np.mean(mass)
        pattern = C.pattern
        with jax.enable_x64(True):
            evals, evecs = _eigenpairs(C, mass, k, method, tol)
        normals = mesh_vertex_normals(v, shape.faces, normalize_eps)
        referenced = shape.topology.referenced
        missing = np.flatnonzero(referenced & ~(np.linalg.norm(normals, axis=1) > 0))
        if missing.size:
            raise MeshError(f"vertices {missing[:10].tolist()} have no normal (the unit normals of their faces sum "
                            "to zero: opposite orientations or degenerate faces); repair the mesh "
                            "(jaxspectral.repair_mesh) before computing DiffusionNet operators")
        normals[~referenced] = (0.0, 0.0, 1.0)
        frames = tangent_frames(normals, normalize_eps)
        rows = np.concatenate([pattern.rows, pattern.cols])
        cols = np.concatenate([pattern.cols, pattern.rows])
    elif isinstance(shape, PointCloud):
        v = np.asarray(shape.points, np.float64)
        _check_finite(v, "points")
        _check_k(k, v.shape[0])
        if not 3 <= n_neighbors < v.shape[0]:
            raise ValueError(f"n_neighbors must be in [3, n) = [3, {v.shape[0]}); got {n_neighbors}")
        with jax.enable_x64(True):
            C, M = point_cloud_laplacian(jnp.asarray(v), triangles=shape.triangles)
            mass = np.asarray(M.diag, np.float64)
            evals, evecs = _eigenpairs(C, mass, k, method, tol)
        nbrs = _knn(v, n_neighbors)
        frames = tangent_frames(cloud_normals(v, nbrs), normalize_eps)
        rows = np.repeat(np.arange(v.shape[0]), n_neighbors)
        cols = nbrs.reshape(-1)
    else:
        raise TypeError(f"shape must be a jaxspectral Mesh or PointCloud; got {type(shape).__name__}")
    g_rows, g_cols, gx, gy = vertex_gradients(v, frames, rows, cols)
    return DiffusionOperators(
        mass=jnp.asarray(mass, dtype), evals=jnp.asarray(evals, dtype), evecs=jnp.asarray(evecs, dtype),
        grad_rows=jnp.asarray(g_rows), grad_cols=jnp.asarray(g_cols), grad_x=jnp.asarray(gx, dtype),
        grad_y=jnp.asarray(gy, dtype), frames=jnp.asarray(frames, dtype),
        **_ell_leaves(g_rows, g_cols, gx.astype(dtype), gy.astype(dtype), v.shape[0], dtype))


def cotan_operators(vertices: np.ndarray, mesh: Mesh, denom_eps: float = 1e-10
                    ) -> tuple[SymmetricSparse, np.ndarray]:
    """Float64 weak cotangent stiffness (on :func:`jaxspectral.edge_pattern`) and barycentric lumped mass of a
    mesh, with potpourri3d's ``denom_eps``: ``cot = (u . w) / (|u x w| + denom_eps)`` at every corner (the
    library's ``cotangents_from_squared_lengths`` with the area ``A + denom_eps / 2``, since ``|u x w| = 2 A``).
    ``denom_eps = 0`` equals :func:`jaxspectral.laplacian` with ``mass="lumped"``. Host NumPy.
    """
    topo = mesh.topology
    l2 = squared_edge_lengths(vertices, np.asarray(topo.faces), xp=np)
    areas = face_areas_from_squared_lengths(l2, xp=np)
    half_cot = 0.5 * cotangents_from_squared_lengths(l2, areas + 0.5 * denom_eps, xp=np)
    f = np.asarray(topo.faces)
    n = topo.n_vertices
    w = np.bincount(np.asarray(topo.face_edges).reshape(-1), half_cot.reshape(-1), topo.n_edges)
    diag = np.bincount(f.reshape(-1), (half_cot[:, [1, 2, 0]] + half_cot[:, [2, 0, 1]]).reshape(-1), n)
    mass = np.bincount(f.reshape(-1), np.repeat(areas / 3.0, 3), n)
    with jax.enable_x64(True):
        C = SymmetricSparse(edge_pattern(topo), jnp.asarray(diag, jnp.float64), jnp.asarray(-w, jnp.float64))
    return C, mass


def _eigenpairs(C: SymmetricSparse, mass: np.ndarray, k: int, method: Method, tol: float | None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Eigenpairs of ``(C + EIG_EPS I, diag(mass))`` in float64 (inside ``enable_x64``), evals clipped at 0."""
    n = mass.shape[0]
    C_reg = SymmetricSparse(C.pattern, jnp.asarray(C.diag, jnp.float64) + EIG_EPS,
                            jnp.asarray(C.offdiag, jnp.float64))
    M = SymmetricSparse(SparsityPattern.diagonal(n), jnp.asarray(mass), jnp.zeros(0, jnp.float64))
    evals, evecs = eigsh(C_reg, M, k, method, tol=1e-10 if tol is None else tol)
    return np.clip(np.asarray(evals, np.float64), 0.0, None), np.asarray(evecs, np.float64)


def pad_operators(ops: DiffusionOperators, n: int, nnz: int | None = None, overflow: int | None = None
                  ) -> DiffusionOperators:
    """Pad operators to ``n`` vertices and ``nnz`` gradient entries, so differently sized shapes share programs.

    Padded vertices get mass 0, zero eigenvector rows, zero frames and no gradient entries (the padding entries
    have value 0, row ``n - 1`` and column 0, so rows stay sorted). A network run on the padded operators gives
    the same outputs on the real vertices; a vertex mask is ``ops.mass > 0`` (:attr:`DiffusionOperators.mask`).
    Stack padded operators with ``jax.tree.map(lambda *x: jnp.stack(x), *ops_list)`` and ``vmap`` over them.

    Parameters
    ----------
    ops : DiffusionOperators
        Unbatched operators with ``n_vertices <= n`` and ``nnz <= nnz``.
    n : int
        Padded vertex count (a size bucket).
    nnz : int, optional
        Padded number of gradient entries (default: ``ops.nnz`` grown in proportion to ``n``,
        ``ceil(ops.nnz * n / ops.n_vertices)``, enough for shapes of similar mean degree).
    overflow : int, optional
        Overflow rows of both gather layouts (module docstring), default ``ceil(nnz / ELL_WIDTH)``: a bound for any
        shape of at most ``nnz`` entries, so shapes padded to the same ``(n, nnz)`` stack. Pass the largest
        ``ops.ell_owner.shape[0]`` / ``ops.ellt_owner.shape[0]`` of a bucket's shapes for less work.

    Returns
    -------
    DiffusionOperators
        Same dtype and ``k``; shapes (n,), (n, k), (nnz,), (n, 3, 3), gather layouts (n + overflow, ELL_WIDTH).
        Operators without the gather layout stay without it.
    """
    n0, e0 = ops.n_vertices, ops.nnz
    if ops.mass.ndim != 1:
        raise ValueError("pad_operators takes the operators of one shape (unbatched); pad before stacking")
    if nnz is None:
        nnz = -(-e0 * n // n0)
    if n < n0:
        raise ValueError(f"cannot pad {n0} vertices to n = {n}: choose n >= {n0}")
    if nnz < e0:
        raise ValueError(f"cannot pad {e0} gradient entries to nnz = {nnz}: choose nnz >= {e0}")
    dn, de = n - n0, nnz - e0

    def pad(x, amount, value=0):
        return jnp.pad(x, [(0, amount)] + [(0, 0)] * (x.ndim - 1), constant_values=value)

    ell = {}
    if ops.ell_index is not None:
        if overflow is None:
            overflow = -(-nnz // ops.ell_index.shape[1])
        ell["ell_index"], ell["ell_owner"], ell["ell_weight"] = _pad_ell(ops.ell_index, ops.ell_owner,
                                                                         ops.ell_weight, n0, n, overflow)
        ell["ellt_index"], ell["ellt_owner"], ell["ellt_weight"] = _pad_ell(ops.ellt_index, ops.ellt_owner,
                                                                            ops.ellt_weight, n0, n, overflow)
    return DiffusionOperators(
        mass=pad(ops.mass, dn), evals=ops.evals, evecs=pad(ops.evecs, dn),
        grad_rows=pad(ops.grad_rows, de, n - 1), grad_cols=pad(ops.grad_cols, de, 0),
        grad_x=pad(ops.grad_x, de), grad_y=pad(ops.grad_y, de), frames=pad(ops.frames, dn), **ell)
