"""Discrete differential operators of a triangle mesh: cotangent stiffness, mass matrices, graph Laplacians,
face gradient and vertex divergence.

Layering (one gradient path): ``vertices -> squared edge lengths (m, 3) -> cotangents (m, 3) -> matrices``.
The ``*_from_squared_lengths`` functions are the intrinsic layer; the others take positions.

Sign convention: the stiffness ``C`` is positive semi-definite, ``C_ij = -(cot a_ij + cot b_ij) / 2`` for an
edge ``ij`` and ``C_ii = -sum_j C_ij``, so ``C == -igl.cotmatrix`` and ``C phi = lambda M phi`` has
``lambda >= 0``. On a mesh with boundary this is the natural (Neumann) condition.

Dirichlet condition (``phi = 0`` on the boundary): :func:`dirichlet_laplacian` restricts both matrices to the
interior vertices, ``C_II phi_I = lambda M_II phi_I`` (positive definite: no zero eigenvalue), with a static
interior index from the topology; :func:`lift_interior` puts interior values back on all vertices (zeros on the
boundary) and :func:`jaxspectral.dirichlet_spectrum` (eigen layer, ``_spectra.py``) does both around
:func:`jaxspectral.eigsh`. The interior entries depend on the boundary positions (cotangents of the faces
touching the boundary), and gradients reach them.

Intrinsic kinds: ``laplacian(mesh, kind="intrinsic_delaunay" | "robust")`` delegates to ``_robust.py`` (operator
layer too; it imports nothing from this module).

This module is the operator layer: it imports nothing from the eigensolvers (``_eigsh``, ``_spectra``), which
import it.
"""

from __future__ import annotations

from functools import partial
from types import ModuleType
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._geometry import (
    _MASS_TYPES,
    _NEXT,
    _PREV,
    MassType,
    _face_cross,
    _safe_normalize,
    _safe_sqrt,
    _voronoi_corner_areas,
    cotangents_from_squared_lengths,
    face_areas_from_squared_lengths,
    squared_edge_lengths,
)
from ._mesh import Mesh
from ._robust import IntrinsicTriangulation, intrinsic_laplacian
from ._sparse import SparsityPattern, SymmetricSparse
from ._topology import Topology

__all__ = [
    "MassType",
    "LaplacianKind",
    "edge_pattern",
    "cotangent_weights",
    "stiffness_from_squared_lengths",
    "mass_from_squared_lengths",
    "stiffness_matrix",
    "mass_matrix",
    "laplacian",
    "graph_laplacian",
    "face_gradient",
    "vertex_divergence",
    "boundary_vertices",
    "interior_vertices",
    "dirichlet_laplacian",
    "lift_interior",
]

LaplacianKind = Literal["cotan", "intrinsic_delaunay", "robust"]
_LAPLACIAN_KINDS = ("cotan", "intrinsic_delaunay", "robust")


def edge_pattern(topology: Topology) -> SparsityPattern:
    """The sparsity pattern of the vertex-edge graph (diagonal plus one entry per edge), cached per topology."""
    cache = topology.__dict__
    if "_edge_pattern" not in cache:
        e = topology.edges
        cache["_edge_pattern"] = SparsityPattern(topology.n_vertices, e[:, 0], e[:, 1])
    return cache["_edge_pattern"]


def _diag_pattern(topology: Topology) -> SparsityPattern:
    cache = topology.__dict__
    if "_diag_pattern" not in cache:
        cache["_diag_pattern"] = SparsityPattern.diagonal(topology.n_vertices)
    return cache["_diag_pattern"]


def _faces(topology: Topology) -> Array:
    return jnp.asarray(topology.faces)


def _scatter_vertices(values: Float[Array, "m 3"], topology: Topology) -> Float[Array, " n"]:
    """Sum per-corner values into their vertices, shape (n,)."""
    return jax.ops.segment_sum(values.reshape(-1), _faces(topology).reshape(-1), num_segments=topology.n_vertices)


def _scatter_edges(values: Float[Array, "m 3"], topology: Topology) -> Float[Array, " E"]:
    """Sum per-face-edge values (edge opposite corner k) into unique edges, shape (E,)."""
    fe = jnp.asarray(topology.face_edges).reshape(-1)
    return jax.ops.segment_sum(values.reshape(-1), fe, num_segments=topology.n_edges)


# -- intrinsic layer ---------------------------------------------------------------------------------------------


def stiffness_from_squared_lengths(l2: Float[Array, "m 3"], topology: Topology) -> SymmetricSparse:
    """PSD cotangent stiffness from squared edge lengths ``l2`` (m, 3) (edge opposite corner k).

    Returns
    -------
    SymmetricSparse, shape (n, n), on :func:`edge_pattern`
        ``offdiag[e] = -(cot a_e + cot b_e) / 2``, ``diag = -row sums of offdiag``.
    """
    half_cot = 0.5 * cotangents_from_squared_lengths(l2)
    w = _scatter_edges(half_cot, topology)  # (E,) cotangent weights
    # vertex i of a face touches the edges opposite its two other corners
    diag = _scatter_vertices(half_cot[:, _NEXT] + half_cot[:, _PREV], topology)
    return SymmetricSparse(edge_pattern(topology), diag, -w)


def mass_from_squared_lengths(
    l2: Float[Array, "m 3"], topology: Topology, kind: MassType = "lumped"
) -> SymmetricSparse:
    """Mass matrix from squared edge lengths.

    Parameters
    ----------
    l2 : Array, shape (m, 3)
        Squared length of the edge opposite each corner.
    topology : Topology
        Static connectivity.
    kind : {"lumped", "voronoi", "fem"}
        ``"lumped"``: barycentric, each face gives A/3 to each corner (diagonal).
        ``"voronoi"``: mixed Voronoi areas, Meyer et al. 2002 (diagonal, equals libigl's VORONOI).
        ``"fem"``: consistent linear-FEM mass, A/6 on the diagonal and A/12 per edge (on :func:`edge_pattern`).

    Returns
    -------
    SymmetricSparse, shape (n, n)
        Diagonal pattern for ``lumped``/``voronoi``; edge pattern for ``fem``. Entries sum to the total area.
    """
    areas = face_areas_from_squared_lengths(l2)
    if kind == "lumped":
        corner = jnp.broadcast_to(areas[:, None] / 3.0, l2.shape)
        return SymmetricSparse(_diag_pattern(topology), _scatter_vertices(corner, topology), jnp.zeros(0, l2.dtype))
    if kind == "voronoi":
        corner = _voronoi_corner_areas(l2, areas)
        return SymmetricSparse(_diag_pattern(topology), _scatter_vertices(corner, topology), jnp.zeros(0, l2.dtype))
    if kind == "fem":
        a = jnp.broadcast_to(areas[:, None], l2.shape)
        diag, off = _scatter_vertices(a / 6.0, topology), _scatter_edges(a / 12.0, topology)
        return SymmetricSparse(edge_pattern(topology), diag, off)
    raise ValueError(f"unknown mass type {kind!r}; expected one of {_MASS_TYPES}")


# -- positions layer ---------------------------------------------------------------------------------------------


@partial(jax.jit, static_argnames=("topology",))
def cotangent_weights(vertices: Float[Array, "n 3"], topology: Topology) -> Float[Array, " E"]:
    """Cotangent weight of every unique edge, ``w_e = (cot a_e + cot b_e) / 2`` (one term on the boundary).

    Returns
    -------
    Array, shape (E,), ordered as ``topology.edges``.
    """
    half_cot = 0.5 * cotangents_from_squared_lengths(squared_edge_lengths(vertices, _faces(topology)))
    return _scatter_edges(half_cot, topology)


@partial(jax.jit, static_argnames=("topology",))
def stiffness_matrix(vertices: Float[Array, "n 3"], topology: Topology) -> SymmetricSparse:
    """PSD cotangent stiffness ``C`` (``== -igl.cotmatrix``) from vertex positions, shape (n, n)."""
    return stiffness_from_squared_lengths(squared_edge_lengths(vertices, _faces(topology)), topology)


@partial(jax.jit, static_argnames=("topology", "kind"))
def mass_matrix(vertices: Float[Array, "n 3"], topology: Topology, kind: MassType = "lumped") -> SymmetricSparse:
    """Mass matrix from vertex positions; see :func:`mass_from_squared_lengths` for ``kind``."""
    return mass_from_squared_lengths(squared_edge_lengths(vertices, _faces(topology)), topology, kind)


@partial(jax.jit, static_argnames=("mass",))
def _cotan_laplacian(mesh: Mesh, mass: MassType) -> tuple[SymmetricSparse, SymmetricSparse]:
    topo = mesh.topology
    l2 = squared_edge_lengths(mesh.vertices, _faces(topo))
    return stiffness_from_squared_lengths(l2, topo), mass_from_squared_lengths(l2, topo, mass)


def laplacian(
    mesh: Mesh,
    mass: MassType = "lumped",
    kind: LaplacianKind = "cotan",
    mollify_factor: float = 1e-5,
    triangulation: IntrinsicTriangulation | None = None,
) -> tuple[SymmetricSparse, SymmetricSparse]:
    r"""Stiffness and mass matrices of a triangle mesh: cotangent, intrinsic Delaunay or robust.

    Parameters
    ----------
    mesh : Mesh
        Vertices (n, 3) float32/float64 (differentiable) and faces (m, 3).
    mass : {"lumped", "voronoi", "fem"}
        Barycentric lumped, mixed Voronoi (Meyer et al. 2002) or consistent FEM mass (on the intrinsic faces for
        the intrinsic kinds).
    kind : {"cotan", "intrinsic_delaunay", "robust"}
        ``"cotan"`` (default): the cotangent Laplacian of the faces as given, a jit-compiled pure function of the
        positions (works inside ``jit``/``grad``/``vmap``). ``"intrinsic_delaunay"``: the cotangent Laplacian of
        the intrinsic Delaunay triangulation (equals libigl's ``intrinsic_delaunay_cotmatrix``; oriented
        edge-manifold meshes). ``"robust"``: Sharp & Crane 2020's tufted intrinsic-Delaunay Laplacian (equals
        ``robust_laplacian.mesh_laplacian``; any triangle mesh, non-manifold included).
    mollify_factor : float
        ``kind="robust"`` only: intrinsic mollification ``delta = mollify_factor * mean edge length``
        (robust_laplacian's default 1e-5; 0 disables it).
    triangulation : IntrinsicTriangulation, optional
        Intrinsic kinds only: the edge flips from :func:`jaxspectral.intrinsic_triangulation`. By default they
        are computed (and cached) from the concrete positions, which is impossible inside ``jit``/``grad``/``vmap``:
        there, pass a triangulation computed outside.

    Returns
    -------
    stiffness, mass : SymmetricSparse, shape (n, n)
        ``stiffness`` is positive semi-definite; ``stiffness @ 1 == 0``. For ``"cotan"``
        ``stiffness == -igl.cotmatrix`` on :func:`edge_pattern`; for the intrinsic kinds the pattern is that of the
        intrinsic edges (``triangulation.pattern``).

    Raises
    ------
    ValueError
        For an unknown ``mass`` or ``kind``, a negative ``mollify_factor``, or a triangulation of another kind.
    TypeError
        For an intrinsic kind inside ``jit``/``grad``/``vmap`` without ``triangulation``.
    MeshError
        For ``"intrinsic_delaunay"`` on a non-manifold or inconsistently oriented mesh.

    Notes
    -----
    Pairs as ``stiffness @ phi = lambda * mass @ phi`` with ``lambda >= 0``; boundaries get the natural
    (Neumann) condition. One compilation per topology and mass type; the squared edge lengths are computed
    once for both matrices. Faces of (near) zero area get zero cotangents and zero area (never NaN or inf).
    Any triangle mesh works: every face contributes to its three edges and corners, so on non-manifold edges
    (three or more faces) and duplicated faces (counted once per copy) ``stiffness == -igl.cotmatrix`` and the
    mass equals ``igl.massmatrix`` as well.

    **Intrinsic kinds and gradients.** The flips are combinatorial: they are computed on the host from the
    concrete positions (no gradient) and replayed in JAX, each new diagonal a smooth function of the lengths of
    its two triangles, so gradients with respect to the positions flow through the (mollified) flipped lengths into
    both matrices. When the positions change (an optimisation step) the replayed flips stay those of the old
    positions, and the matrices stay a smooth function of the positions: while every replayed flip is across a
    convex quad (``triangulation.invalid_flips(vertices) == 0``, small steps) they are the Laplacian and mass of an
    intrinsic triangulation of the new surface (zero row sums, total mass = its area), but no longer of the
    Delaunay one (``triangulation.delaunay_violations(vertices) > 0``: negative weights may reappear, and the
    result differs from ``robust_laplacian`` at the new positions); after larger steps the replayed lengths
    describe a slightly different metric. The Delaunay stiffness itself is continuous where the combinatorics
    change, its mass is not. So recompute the triangulation outside the jitted step
    (:func:`jaxspectral.intrinsic_triangulation` on the new positions, or this function called outside ``jit``,
    which does it) after each step or whenever ``delaunay_violations`` is positive. Replays share one compilation
    per shape of the flip record (mesh, number of intrinsic entries and of replay chunks); other shapes compile
    once more.

    Examples
    --------
    >>> import jaxspectral as js
    >>> mesh = js.shapes.icosphere(1)
    >>> C, M = js.laplacian(mesh, mass="voronoi")
    >>> C.shape, bool(abs(M.diag.sum() - mesh.total_area) < 1e-4)
    ((42, 42), True)
    >>> Cr, Mr = js.laplacian(mesh, kind="robust")
    >>> bool(abs(Mr.diag.sum() - mesh.total_area) < 1e-3)
    True
    """
    if mass not in _MASS_TYPES:
        raise ValueError(f"unknown mass type {mass!r}; expected one of {_MASS_TYPES}")
    if kind == "cotan":
        if triangulation is not None:
            raise ValueError("triangulation is for kind='intrinsic_delaunay' or 'robust', not 'cotan'")
        return _cotan_laplacian(mesh, mass)
    if kind not in _LAPLACIAN_KINDS:
        raise ValueError(f"unknown Laplacian kind {kind!r}; expected one of {_LAPLACIAN_KINDS}")

    return intrinsic_laplacian(mesh, mass, kind, mollify_factor, triangulation)


@partial(jax.jit, static_argnames=("topology", "weights"))
def graph_laplacian(
    topology: Topology,
    vertices: Float[Array, "n 3"] | None = None,
    weights: Literal["uniform", "inverse_length"] = "uniform",
) -> SymmetricSparse:
    """PSD graph Laplacian ``L = D - W`` of the vertex-edge graph.

    Parameters
    ----------
    topology : Topology
        Static connectivity (``mesh.topology``).
    vertices : Array, shape (n, 3), optional
        Positions; needed for ``weights="inverse_length"`` (and sets the dtype).
    weights : {"uniform", "inverse_length"}
        ``W_ij = 1`` or ``W_ij = 1 / |v_i - v_j|`` for every edge ``ij``.
    """
    e = jnp.asarray(topology.edges)
    n = topology.n_vertices
    if weights == "uniform":
        dtype = vertices.dtype if vertices is not None else jnp.result_type(float)
        w = jnp.ones(topology.n_edges, dtype)
    elif weights == "inverse_length":
        if vertices is None:
            raise ValueError("weights='inverse_length' needs vertices")
        d = vertices[e[:, 0]] - vertices[e[:, 1]]
        length = _safe_sqrt(jnp.sum(d * d, axis=-1))
        w = jnp.where(length > 0, 1.0 / jnp.where(length > 0, length, 1.0), 0.0)
    else:
        raise ValueError(f"unknown weights {weights!r}; expected 'uniform' or 'inverse_length'")
    deg = jax.ops.segment_sum(w, e[:, 0], num_segments=n) + jax.ops.segment_sum(w, e[:, 1], num_segments=n)
    return SymmetricSparse(edge_pattern(topology), deg, -w)


def _gradient_basis(vertices: Float[Array, "n 3"], faces: Array, xp: ModuleType = jnp) -> tuple[Array, Array]:
    """Per face: gradients of the three hat functions (m, 3, 3) and areas (m,); ``xp``: ``jax.numpy`` or ``numpy``."""
    p = vertices[faces]
    x = _face_cross(vertices, faces, xp)
    dbl = _safe_sqrt(xp.sum(x * x, axis=-1), xp)
    nrm = _safe_normalize(x, xp)
    e = p[:, _PREV] - p[:, _NEXT]  # edge opposite corner k, oriented k+1 -> k+2
    ok = dbl > 0
    inv = xp.where(ok, 1.0 / xp.where(ok, dbl, 1.0), 0.0)
    basis = xp.cross(nrm[:, None, :], e) * inv[:, None, None]
    return basis, 0.5 * dbl


@partial(jax.jit, static_argnames=("topology",))
def face_gradient(
    vertices: Float[Array, "n 3"], topology: Topology, u: Float[Array, "n ..."]
) -> Float[Array, "m 3 ..."]:
    """Gradient of the piecewise-linear function ``u`` on every face.

    Parameters
    ----------
    u : Array, shape (n,) or (n, c)
        Per-vertex values.

    Returns
    -------
    Array, shape (m, 3) or (m, 3, c)
        Constant gradient vector per face, tangent to the face. ``C == G^T diag(A) G`` for the stiffness ``C``.
    """
    faces = _faces(topology)
    basis, _ = _gradient_basis(vertices, faces)
    return jnp.einsum("mkd,mk...->md...", basis, u[faces])


@partial(jax.jit, static_argnames=("topology",))
def vertex_divergence(
    vertices: Float[Array, "n 3"], topology: Topology, field: Float[Array, "m 3 ..."]
) -> Float[Array, "n ..."]:
    """Integrated divergence at vertices of a per-face vector field, ``div X = -G^T diag(A) X``.

    With this sign ``vertex_divergence(face_gradient(u)) == -C @ u`` (libigl's convention: the divergence of a
    gradient is the cotangent matrix ``igl.cotmatrix`` applied to ``u``), as used by the heat method.

    Parameters
    ----------
    field : Array, shape (m, 3) or (m, 3, c)
        One vector per face.

    Returns
    -------
    Array, shape (n,) or (n, c)
    """
    faces = _faces(topology)
    basis, area = _gradient_basis(vertices, faces)
    corner = -jnp.einsum("mkd,md...->mk...", basis, field) * area.reshape((-1, 1) + (1,) * (field.ndim - 2))
    return jax.ops.segment_sum(
        corner.reshape((-1,) + corner.shape[2:]), faces.reshape(-1), num_segments=topology.n_vertices
    )


# -- Dirichlet boundary condition ----------------------------------------------------------------------------------


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.int32)
    a.setflags(write=False)
    return a


def boundary_vertices(topology: Topology) -> Int[np.ndarray, " b"]:
    """Vertices on boundary edges (edges with one incident face), ascending, int32 (b,); empty for a closed mesh.

    Cached per topology. Every vertex of every boundary loop is listed once (also where loops touch). Defined on
    any mesh (non-manifold edges have three or more faces, so they are not boundary edges), unlike
    ``mesh.boundary_loops``.
    """
    cache = topology.__dict__
    if "_boundary_vertices" not in cache:
        e = topology.edges[topology.boundary_edges]
        cache["_boundary_vertices"] = _readonly(np.unique(e.reshape(-1)))
    return cache["_boundary_vertices"]


def interior_vertices(topology: Topology) -> Int[np.ndarray, " q"]:
    """Referenced vertices not on the boundary, ascending, int32 (q,): the unknowns of a Dirichlet problem.

    Cached per topology. Unreferenced vertices (used by no face) are left out, like boundary ones.
    """
    cache = topology.__dict__
    if "_interior_vertices" not in cache:
        keep = np.array(topology.referenced, dtype=bool)
        keep[boundary_vertices(topology)] = False
        cache["_interior_vertices"] = _readonly(np.flatnonzero(keep))
    return cache["_interior_vertices"]


def _dirichlet_index(topology: Topology) -> np.ndarray:
    """:func:`interior_vertices`, with errors for meshes that have no Dirichlet problem."""
    if topology.boundary_edges.size == 0:
        raise ValueError(
            "the Dirichlet condition needs a boundary, but this mesh is closed (no boundary edges); its spectrum "
            "is the Neumann/closed-surface one: use laplacian / spectrum (boundary='neumann')"
        )
    interior = interior_vertices(topology)
    if interior.size == 0:
        raise ValueError("every vertex lies on the boundary: the Dirichlet problem has no interior unknowns")
    return interior


@partial(jax.jit, static_argnames=("mass",))
def _restricted_laplacian(mesh: Mesh, mass: MassType) -> tuple[SymmetricSparse, SymmetricSparse]:
    interior = interior_vertices(mesh.topology)
    C, M = laplacian(mesh, mass=mass)
    return C.restrict(interior), M.restrict(interior)


def dirichlet_laplacian(
    mesh: Mesh, mass: MassType = "lumped"
) -> tuple[SymmetricSparse, SymmetricSparse, Int[np.ndarray, " q"]]:
    r"""Stiffness and mass of the Dirichlet problem: the interior blocks ``C_II``, ``M_II``.

    The eigenproblem ``C_II phi_I = lambda M_II phi_I`` is the linear-FEM discretisation of
    ``-Delta phi = lambda phi`` with ``phi = 0`` on the boundary (the boundary values are fixed at zero, so their
    rows and columns drop out). ``C_II`` is positive definite on a connected mesh with boundary.

    On a non-manifold mesh this is the same linear-FEM problem on the faces as given (the operators of
    :func:`laplacian`, boundary = edges with one face); it equals restricting ``-igl.cotmatrix`` and
    ``igl.massmatrix`` to the interior vertices.

    Parameters
    ----------
    mesh : Mesh
        A mesh with boundary; vertices (n, 3) float32/float64, differentiable (works inside ``jit``/``grad``).
    mass : {"lumped", "voronoi", "fem"}
        As :func:`laplacian`; the restriction of the full mass matrix.

    Returns
    -------
    stiffness, mass : SymmetricSparse, shape (q, q)
        Principal submatrices of :func:`laplacian`'s matrices on the interior vertices (``q`` of them, ordered
        as ``interior``). Their values are gathers of the full matrices' values, which depend on *all* vertex
        positions (boundary vertices included), so gradients reach every vertex.
    interior : np.ndarray, int32, shape (q,)
        :func:`interior_vertices` (static host data): row ``a`` of the matrices is vertex ``interior[a]``.

    Raises
    ------
    ValueError
        If the mesh is closed (no boundary) or has no interior vertex.

    Examples
    --------
    >>> import jaxspectral as js
    >>> C, M, interior = js.dirichlet_laplacian(js.shapes.square(4))
    >>> C.shape, interior.tolist()[:3]
    ((9, 9), [6, 7, 8])
    """
    if mass not in _MASS_TYPES:
        raise ValueError(f"unknown mass type {mass!r}; expected one of {_MASS_TYPES}")
    interior = _dirichlet_index(mesh.topology)
    C, M = _restricted_laplacian(mesh, mass)
    return C, M, interior


def lift_interior(values: Float[Array, "q ..."], interior: Int[np.ndarray, " q"], n_vertices: int
                  ) -> Float[Array, "n ..."]:
    """Put values on the interior vertices back on all vertices, zeros elsewhere (the Dirichlet boundary value).

    Parameters
    ----------
    values : Array, shape (q,) or (q, k)
        E.g. eigenvectors of :func:`dirichlet_laplacian`'s matrices.
    interior : np.ndarray, int, shape (q,)
        The index returned with them.
    n_vertices : int
        ``mesh.n_vertices``.

    Returns
    -------
    Array, shape (n_vertices,) or (n_vertices, k)
        Differentiable (the transpose is the gather ``lifted[interior]``); M-orthonormal columns stay
        M-orthonormal for the full mass, since boundary entries are zero (lumped/voronoi mass).
    """
    values = jnp.asarray(values)
    interior = np.asarray(interior)
    if values.shape[0] != interior.shape[0]:
        raise ValueError(f"values have {values.shape[0]} rows but interior has {interior.shape[0]} vertices")
    return jnp.zeros((n_vertices, *values.shape[1:]), values.dtype).at[interior].set(values)
