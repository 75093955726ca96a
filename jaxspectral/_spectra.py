"""Spectrum helpers of the eigen layer: eigenpairs of the operators of :mod:`jaxspectral._operators`.

Layering: ``_operators`` (matrices) <- ``_eigsh`` (eigensolvers) <- this module. The operator layer imports
nothing from here or from ``_eigsh``, so new operator families never create an import cycle.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from jaxtyping import Array, Float

from ._eigsh import Method, eigsh
from ._mesh import Mesh
from ._operators import LaplacianKind, MassType, dirichlet_laplacian, laplacian, lift_interior
from ._pointcloud import PointCloud, PointCloudTriangulation, point_cloud_laplacian
from ._robust import IntrinsicTriangulation

__all__ = ["dirichlet_spectrum", "spectrum", "shape_laplacian"]


def shape_laplacian(
    shape: Mesh | PointCloud,
    mass: MassType = "lumped",
    kind: LaplacianKind = "cotan",
    mollify_factor: float = 1e-5,
    triangulation: IntrinsicTriangulation | PointCloudTriangulation | None = None,
):
    """Stiffness and mass of a mesh (:func:`laplacian`) or of a point cloud (:func:`point_cloud_laplacian`).

    A :class:`PointCloud` has one Laplacian, the point-cloud one (the robust Laplacian of its triangle soup, lumped
    mass): ``kind`` must be ``"cotan"`` (the default, read as "the shape's own") or ``"robust"``, ``mass`` must be
    ``"lumped"``, ``triangulation`` a :class:`PointCloudTriangulation` (needed inside ``jit``/``grad``).

    Raises
    ------
    ValueError
        For a point cloud with ``kind="intrinsic_delaunay"`` or a mass other than ``"lumped"``.
    TypeError
        For a triangulation of the wrong type.
    """
    if isinstance(shape, PointCloud):
        if kind not in ("cotan", "robust"):
            raise ValueError(f"kind={kind!r} needs faces; a PointCloud has the point-cloud Laplacian only (leave kind "
                             "at its default or pass 'robust')")
        if mass != "lumped":
            raise ValueError(f"mass={mass!r}: the point-cloud Laplacian has a lumped (diagonal) mass only")
        if triangulation is not None and not isinstance(triangulation, PointCloudTriangulation):
            raise TypeError("a PointCloud takes a PointCloudTriangulation (jaxspectral.point_cloud_triangulation or "
                            f"cloud.triangulation()); got {type(triangulation).__name__}")
        return point_cloud_laplacian(shape, mollify_factor=mollify_factor, triangulation=triangulation)
    if isinstance(triangulation, PointCloudTriangulation):
        raise TypeError("a PointCloudTriangulation belongs to a PointCloud; for a Mesh pass an IntrinsicTriangulation")
    return laplacian(shape, mass=mass, kind=kind, mollify_factor=mollify_factor, triangulation=triangulation)


def dirichlet_spectrum(
    mesh: Mesh, k: int, mass: MassType = "lumped", method: Method = "auto", *, lift: bool = True, **kwargs: Any
) -> tuple[Float[Array, " k"], Float[Array, "n k"]]:
    r"""The ``k`` smallest Dirichlet eigenpairs (``phi = 0`` on the boundary).

    :func:`~jaxspectral.dirichlet_laplacian`, then :func:`jaxspectral.eigsh`, then
    :func:`~jaxspectral.lift_interior`.

    Parameters
    ----------
    mesh : Mesh
        A mesh with boundary (differentiable with respect to ``mesh.vertices``, boundary vertices included).
    k : int
        Number of pairs, ``1 <= k < q`` (interior vertices). There is no zero eigenvalue: ``evals[0] > 0``.
    mass, method
        As :func:`jaxspectral.spectrum`; ``method="auto"`` decides on the interior size ``q``.
    lift : bool
        Return eigenvectors on all ``n`` vertices (zeros on the boundary and unreferenced vertices); else on the
        ``q`` interior vertices, ordered as :func:`~jaxspectral.interior_vertices`.
    **kwargs
        Passed to :func:`jaxspectral.eigsh` (``vjp``, ``tol``, ``return_info``, ...).

    Returns
    -------
    evals : (k,) ascending. evecs : (n, k) (``lift=True``) or (q, k); ``evecs.T @ M @ evecs == I`` for the
    full lumped/voronoi mass ``M`` (for the restricted one in every case). With ``return_info=True`` the
    :class:`~jaxspectral.EigshInfo` follows.

    Examples
    --------
    >>> import jaxspectral as js
    >>> evals, evecs = js.dirichlet_spectrum(js.shapes.square(16), 3, method="dense")
    >>> [round(float(x) / 9.8696, 2) for x in evals]  # unit square: pi^2 (a^2 + b^2), a, b >= 1
    [1.99, 4.95, 4.95]
    """
    C, M, interior = dirichlet_laplacian(mesh, mass=mass)
    out = eigsh(C, M, k, method, **kwargs)
    if not lift:
        return out
    return (out[0], lift_interior(out[1], interior, mesh.n_vertices), *out[2:])


def spectrum(
    mesh: Mesh | PointCloud,
    k: int,
    mass: MassType = "lumped",
    method: Method = "auto",
    *,
    kind: LaplacianKind = "cotan",
    mollify_factor: float = 1e-5,
    triangulation: IntrinsicTriangulation | PointCloudTriangulation | None = None,
    **kwargs: Any,
) -> tuple[Float[Array, " k"], Float[Array, "n k"]]:
    """The ``k`` smallest Laplace-Beltrami eigenpairs of a mesh or point cloud: :func:`laplacian` then :func:`eigsh`.

    Differentiable with respect to ``mesh.vertices``; ``kind``, ``mollify_factor`` and ``triangulation`` go to
    :func:`laplacian` (``kind="robust"`` for non-manifold meshes; inside ``grad``/``jit`` the intrinsic kinds need
    a ``triangulation`` from :func:`intrinsic_triangulation`), other keyword arguments to :func:`eigsh`.

    A :class:`PointCloud` gets its point-cloud Laplacian (:func:`point_cloud_laplacian`, lumped mass; ``kind`` left
    at its default or ``"robust"``): differentiable with respect to ``cloud.points`` for its fixed neighbourhoods;
    inside ``grad``/``jit`` pass ``triangulation=cloud.triangulation()`` computed outside.

    Unreferenced vertices (used by no face: zero mass, no eigenproblem there) are left out of the solve and get
    zero rows in ``evecs`` (``evecs.T @ M @ evecs = I`` still holds); ``Mesh`` warned about them when it was built.
    With ``return_info=True`` the info's ``block`` has the referenced vertices' rows only.

    Examples
    --------
    >>> import jaxspectral as js
    >>> evals, evecs = js.spectrum(js.shapes.icosphere(3), 9)
    >>> evecs.shape
    (642, 9)
    """
    C, M = shape_laplacian(mesh, mass=mass, kind=kind, mollify_factor=mollify_factor, triangulation=triangulation)
    if isinstance(mesh, PointCloud):  # every point has positive mass
        return eigsh(C, M, k, method, **kwargs)
    referenced = mesh.topology.referenced
    if referenced.all():
        return eigsh(C, M, k, method, **kwargs)
    keep = np.flatnonzero(referenced)
    out = eigsh(C.restrict(keep), M.restrict(keep), k, method, **kwargs)
    return (out[0], lift_interior(out[1], keep, mesh.n_vertices), *out[2:])
