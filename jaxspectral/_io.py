"""Mesh input/output through trimesh, keeping vertex order (correspondences are vertex indices)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import trimesh

from ._errors import MeshError
from ._mesh import Mesh

__all__ = ["load_mesh", "save_mesh", "to_trimesh", "from_trimesh"]


def from_trimesh(
    tm: trimesh.Trimesh, *, strict: bool = False, allow_degenerate: bool | None = None, dtype: Any = None
) -> Mesh:
    """Wrap a ``trimesh.Trimesh`` (its vertices and faces as they are; no processing).

    ``strict``, ``allow_degenerate`` and ``dtype`` as for :class:`~jaxspectral.Mesh`.
    """
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces), strict=strict, allow_degenerate=allow_degenerate,
                dtype=dtype)


def to_trimesh(mesh: Mesh) -> trimesh.Trimesh:
    """A ``trimesh.Trimesh`` copy (float64 vertices), unprocessed so vertex order is kept."""
    return trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces), process=False)


def load_mesh(
    path: str | os.PathLike, *, strict: bool = False, allow_degenerate: bool | None = None, dtype: Any = None
) -> Mesh:
    """Read a triangle mesh (OFF, OBJ, PLY, STL, ... anything trimesh reads) keeping vertex order.

    Parameters
    ----------
    path : str or PathLike
        Mesh file; the format follows the extension.
    strict, allow_degenerate, dtype
        As for :class:`~jaxspectral.Mesh`: by default duplicate faces, non-manifold edges and vertices, zero-area
        faces and unreferenced vertices load with one :class:`~jaxspectral.MeshWarning` per kind of defect
        (:func:`~jaxspectral.repair_mesh` cleans them); ``strict=True`` raises :class:`MeshError` instead.

    Notes
    -----
    Loaded with ``process=False``: no vertex merging or reordering, so vertex ``i`` of the file is vertex ``i``
    of the mesh (ground-truth correspondences are vertex indices). Polygons are triangulated by trimesh.
    STL stores triangle soups, so its vertices are those trimesh reads (not merged).

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    MeshError
        If the file holds no triangle mesh, or the mesh is unusable (see :class:`~jaxspectral.Mesh`).
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no mesh file at {path!r}")
    loaded = trimesh.load(path, process=False, force="mesh")
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshError(f"{path!r} holds no triangle mesh (got {type(loaded).__name__} without faces)")
    return from_trimesh(loaded, strict=strict, allow_degenerate=allow_degenerate, dtype=dtype)


def save_mesh(mesh: Mesh, path: str | os.PathLike) -> None:
    """Write a mesh; the format follows the extension (OFF, OBJ, PLY, STL, ...). Vertex order is kept."""
    to_trimesh(mesh).export(os.fspath(path))
