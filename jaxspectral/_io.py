"""Mesh and point-cloud input/output through trimesh, keeping vertex order (correspondences are vertex indices)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import trimesh

from ._errors import MeshError
from ._mesh import Mesh

__all__ = ["load_mesh", "read_points", "save_mesh", "to_trimesh", "from_trimesh"]

#: extensions read as plain text tables of coordinates (x y z per line, extra columns ignored)
TEXT_POINT_FORMATS = (".xyz", ".pts", ".txt", ".csv", ".asc")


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
    if path.lower().endswith(TEXT_POINT_FORMATS):
        raise MeshError(f"{path!r} is a point file (no faces): load it with jaxspectral.load_point_cloud(path)")
    loaded = trimesh.load(path, process=False, force="mesh")
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshError(f"{path!r} holds no triangle mesh (got {type(loaded).__name__} without faces); if it is a "
                        "point cloud, load it with jaxspectral.load_point_cloud(path)")
    return from_trimesh(loaded, strict=strict, allow_degenerate=allow_degenerate, dtype=dtype)


def _read_text_points(path: str) -> np.ndarray:
    """Coordinates of a text point file: ``x y z`` (then any further columns) per line, separated by blanks or
    commas; ``#`` / ``//`` comments and blank lines skipped; a first line holding a single integer (the point count
    of some ``.pts`` writers) is checked against the number of lines that follow."""
    rows: list[list[float]] = []
    count: int | None = None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            text = line.split("#", 1)[0].split("//", 1)[0].replace(",", " ").strip()
            if not text:
                continue
            tokens = text.split()
            if not rows and count is None and len(tokens) == 1:
                try:
                    count = int(tokens[0])
                    continue
                except ValueError:
                    pass
            if len(tokens) < 3:
                raise MeshError(f"{path!r}, line {lineno}: expected at least 3 coordinates (x y z), got "
                                f"{len(tokens)}: {line.strip()[:80]!r}")
            try:
                rows.append([float(t) for t in tokens[:3]])
            except ValueError:
                raise MeshError(f"{path!r}, line {lineno}: not a number in {line.strip()[:80]!r}") from None
    if count is not None and count != len(rows):
        raise MeshError(f"{path!r}: the header announces {count} points but {len(rows)} follow")
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def read_points(path: str | os.PathLike, *, dtype: Any = None) -> np.ndarray:
    """The points of a point file, or the vertices of a mesh file (faces ignored), in file order, as ``(n, 3)``
    NumPy array (float64 unless ``dtype``). :func:`jaxspectral.load_point_cloud` wraps them in a
    :class:`~jaxspectral.PointCloud`; the formats, the errors and the conventions are documented there."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no point file at {path!r}")
    if path.lower().endswith(TEXT_POINT_FORMATS):
        points = _read_text_points(path)
    else:
        loaded = trimesh.load(path, process=False)
        if isinstance(loaded, trimesh.Scene):
            geoms = list(loaded.geometry.values())
            if len(geoms) != 1:
                raise MeshError(f"{path!r} holds a scene of {len(geoms)} geometries; expected one point cloud")
            loaded = geoms[0]
        if not hasattr(loaded, "vertices"):
            raise MeshError(f"{path!r} holds no points (got {type(loaded).__name__})")
        points = np.asarray(loaded.vertices, dtype=np.float64)
    if points.shape[0] == 0:
        raise MeshError(f"{path!r} holds no points")
    if dtype is not None:
        points = points.astype(dtype)
    return points


def save_mesh(mesh: Mesh, path: str | os.PathLike) -> None:
    """Write a mesh; the format follows the extension (OFF, OBJ, PLY, STL, ...). Vertex order is kept."""
    to_trimesh(mesh).export(os.fspath(path))
