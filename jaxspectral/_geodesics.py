"""Geodesic distances (heat method of Crane et al. 2013, or Dijkstra on the edge graph) and map evaluation."""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from ._errors import MeshError
from ._factor import factorize_spd
from ._geometry import _safe_normalize
from ._mesh import Mesh
from ._operators import face_gradient, laplacian, vertex_divergence
from ._pointcloud import PointCloud

__all__ = ["geodesic_distances", "geodesic_error", "cumulative_error_curve"]


def _require_mesh(shape, what: str) -> None:
    """Geodesics need a surface with a gradient operator: a clear error for point clouds (and other types)."""
    if isinstance(shape, PointCloud):
        raise MeshError(
            f"{what} needs a triangle mesh (the heat method needs a gradient operator on faces); got a PointCloud. "
            "Evaluate maps on the mesh side (match(mesh, cloud) gives p2p_21 onto the mesh, and "
            "geodesic_error(mesh, p2p_21, gt_21) measures it there), or reconstruct a mesh from the points first"
        )
    if not isinstance(shape, Mesh):
        raise TypeError(f"{what} needs a Mesh; got {type(shape).__name__}")


@jax.jit
def _normalized_neg_gradient_divergence(mesh: Mesh, u: jax.Array) -> jax.Array:
    """``div(-grad u / |grad u|)`` per vertex for every column of ``u`` (n, b)."""
    g = face_gradient(mesh.vertices, mesh.topology, u)  # (m, 3, b)
    x = -jnp.moveaxis(_safe_normalize(jnp.moveaxis(g, 1, 2)), 2, 1)
    return vertex_divergence(mesh.vertices, mesh.topology, x)


def geodesic_distances(
    mesh: Mesh,
    sources,
    method: Literal["heat", "dijkstra"] = "heat",
    t: float | None = None,
    block: int = 512,
    t_factor: float = 3.0,
) -> np.ndarray:
    """Geodesic distances from each source vertex to every vertex, float64 (p, n), on the host.

    ``"heat"``: the heat method (Crane, Weischedel & Wardetzky 2013): solve ``(M + t C) u = delta_s``, normalise
    ``X = -grad u / |grad u|`` per face (:func:`jaxspectral.face_gradient`), then ``C phi = -div X``
    (:func:`jaxspectral.vertex_divergence`) and shift so the source is at 0. ``t`` defaults to ``t_factor``
    times the squared mean edge length: Crane et al. suggest factor 1; we measured 3 to be more accurate
    (unit icosphere(4): mean error 0.0100 vs 0.0128 rad) and closer to pyFM's heat geodesics on the cat (2.5% vs
    4.9% mean difference), so 3 is the default. The two sparse factorisations are computed once on the host
    (CHOLMOD when installed, else SciPy SuperLU) and applied to blocks of ``block`` sources. ``"dijkstra"``:
    exact shortest paths along mesh edges (an upper bound of the geodesic distance). On a mesh with several
    connected components the distance to a vertex outside the source's component is ``inf`` (both methods).

    Non-manifold meshes: ``"dijkstra"`` works on any mesh (it only uses the edge graph). ``"heat"`` needs every
    edge to have at most two faces and raises :class:`~jaxspectral.MeshError` naming a non-manifold edge (or
    duplicated face) otherwise; fans touching at a vertex are fine (the distance passes through the vertex).
    Zero-area faces have a zero gradient and contribute nothing.

    Raises
    ------
    MeshError
        ``method="heat"`` on a mesh with a non-manifold edge: use ``method="dijkstra"`` or
        ``jaxspectral.repair_mesh(mesh, split_nonmanifold=True)``; any method on a
        :class:`~jaxspectral.PointCloud` (no faces, no gradient operator).
    """
    _require_mesh(mesh, "geodesic_distances")
    sources = np.atleast_1d(np.asarray(sources, dtype=np.int64))
    n = mesh.n_vertices
    if sources.size and (sources.min() < 0 or sources.max() >= n):
        raise ValueError(f"source indices must be in [0, {n}); got range [{sources.min()}, {sources.max()}]")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    e = mesh.edges
    lengths = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    if method == "dijkstra":
        graph = scipy.sparse.coo_matrix((lengths, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
        return scipy.sparse.csgraph.dijkstra(graph, directed=False, indices=sources)
    if method != "heat":
        raise ValueError(f"unknown method {method!r}; expected 'heat' or 'dijkstra'")
    mesh.topology.require_manifold("heat-method geodesics (use method='dijkstra' on any mesh)", vertices=False)
    mesh64 = mesh.replace(vertices=jnp.asarray(v))
    C, M = laplacian(mesh64, mass="lumped")
    # host factorisations in float64 whatever the working precision (without x64 the operators are float32)
    Cs, Ms = C.to_scipy().astype(np.float64).tocsc(), M.to_scipy().astype(np.float64).tocsc()
    t = t_factor * float(np.mean(lengths) ** 2) if t is None else float(t)
    heat = factorize_spd(Ms + t * Cs)
    # the Poisson system is singular (constants): a tiny mass shift makes it definite without moving phi
    poisson = factorize_spd(Cs + 1e-10 * Cs.diagonal().mean() / Ms.diagonal().mean() * Ms)
    out = np.empty((sources.size, n))
    mdiag = Ms.diagonal()
    for start in range(0, sources.size, block):
        src = sources[start : start + block]
        b = len(src)
        rhs = np.zeros((n, block))
        rhs[src, np.arange(b)] = mdiag[src]
        u = heat.solve(rhs)
        div = np.asarray(_normalized_neg_gradient_divergence(mesh64, jnp.asarray(u, mesh64.vertices.dtype)), np.float64)
        phi = poisson.solve(-div)[:, :b]
        phi = phi - phi[src, np.arange(b)][None, :]
        out[start : start + b] = np.maximum(phi.T, 0.0)
    if mesh.topology.n_components > 1:  # the Poisson solution is arbitrary on the other components
        labels = mesh.topology.component_labels
        out[labels[sources][:, None] != labels[None, :]] = np.inf
    return out


def geodesic_error(
    mesh1: Mesh,
    p2p_21,
    gt_21,
    method: Literal["heat", "dijkstra"] = "heat",
    return_per_vertex: bool = False,
):
    """Mean geodesic error of a map, normalised by ``sqrt(area(mesh1))``.

    For every vertex ``y`` of mesh 2, the geodesic distance on mesh 1 between the predicted vertex
    ``p2p_21[y]`` and the true one ``gt_21[y]``; the mean over ``y`` divided by ``sqrt(area(mesh1))`` (the
    metric of the functional-maps literature, often reported x1000).

    ``mesh1`` must be a :class:`~jaxspectral.Mesh`; mesh 2 may have been a point cloud (``p2p_21`` then has one
    entry per point).

    Returns
    -------
    float, or (float, (n2,) per-vertex normalised errors) with ``return_per_vertex``.

    Raises
    ------
    MeshError
        If ``mesh1`` is a :class:`~jaxspectral.PointCloud` (see :func:`geodesic_distances`).
    """
    _require_mesh(mesh1, "geodesic_error")
    p2p_21 = np.asarray(p2p_21, dtype=np.int64)
    gt_21 = np.asarray(gt_21, dtype=np.int64)
    if p2p_21.shape != gt_21.shape:
        raise ValueError(f"p2p_21 {p2p_21.shape} and gt_21 {gt_21.shape} differ in shape")
    n1 = mesh1.n_vertices
    for name, arr in (("p2p_21", p2p_21), ("gt_21", gt_21)):
        if arr.size and (arr.min() < 0 or arr.max() >= n1):
            raise ValueError(f"{name} has indices outside [0, {n1}) of mesh1")
    uniq, inv = np.unique(gt_21, return_inverse=True)
    dist = geodesic_distances(mesh1, uniq, method=method)  # (u, n1)
    err = dist[inv, p2p_21] / np.sqrt(float(mesh1.total_area))
    return (float(err.mean()), err) if return_per_vertex else float(err.mean())


def cumulative_error_curve(errors, thresholds=None) -> tuple[np.ndarray, np.ndarray]:
    """Fraction of correspondences with normalised error below each threshold (the usual accuracy curve).

    Returns
    -------
    thresholds : (T,) default ``linspace(0, 0.25, 101)``; fractions : (T,) in [0, 1].
    """
    errors = np.asarray(errors)
    thresholds = np.linspace(0.0, 0.25, 101) if thresholds is None else np.asarray(thresholds)
    return thresholds, (errors[None, :] <= thresholds[:, None]).mean(axis=1)
