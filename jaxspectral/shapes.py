"""Procedural meshes for tests, examples and the demo, each parameterised by resolution.

Every function returns a validated :class:`~jaxspectral.Mesh` (JAX's default float dtype unless ``dtype`` is
given) with consistently oriented faces (outward normals on closed shapes, +z on planar ones).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.spatial
import trimesh

from ._mesh import Mesh

__all__ = ["icosphere", "ellipsoid", "torus", "capsule", "cylinder", "square", "disc", "by_name", "NAMES"]


def icosphere(subdivisions: int = 3, radius: float = 1.0, dtype: Any = None) -> Mesh:
    """Subdivided icosahedron projected to a sphere: ``10 * 4**s + 2`` vertices.

    Its Laplace-Beltrami spectrum approaches ``l (l + 1) / radius**2`` with multiplicity ``2 l + 1``.
    """
    t = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Mesh(np.asarray(t.vertices), np.asarray(t.faces), dtype=dtype)


def ellipsoid(subdivisions: int = 3, radii: tuple[float, float, float] = (1.0, 0.7, 0.5), dtype: Any = None) -> Mesh:
    """An icosphere scaled along the axes by ``radii``."""
    t = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return Mesh(np.asarray(t.vertices) * np.asarray(radii), np.asarray(t.faces), dtype=dtype)


def _grid_faces(nu: int, nv: int, wrap_u: bool, wrap_v: bool) -> np.ndarray:
    """Two triangles per cell of an (nu, nv) vertex grid (index ``i * nv + j``), optional periodic wrap."""
    cu = nu if wrap_u else nu - 1
    cv = nv if wrap_v else nv - 1
    i, j = np.meshgrid(np.arange(cu), np.arange(cv), indexing="ij")
    i, j = i.ravel(), j.ravel()
    a = i * nv + j
    b = ((i + 1) % nu) * nv + j
    c = ((i + 1) % nu) * nv + (j + 1) % nv
    d = i * nv + (j + 1) % nv
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def torus(major_sections: int = 48, minor_sections: int = 24, major_radius: float = 1.0, minor_radius: float = 0.35,
          dtype: Any = None) -> Mesh:
    """Torus of revolution around z: ``major_sections * minor_sections`` vertices, genus 1."""
    u = np.linspace(0, 2 * np.pi, major_sections, endpoint=False)
    v = np.linspace(0, 2 * np.pi, minor_sections, endpoint=False)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    r = major_radius + minor_radius * np.cos(vv)
    pts = np.stack([r * np.cos(uu), r * np.sin(uu), minor_radius * np.sin(vv)], -1).reshape(-1, 3)
    return Mesh(pts, _grid_faces(major_sections, minor_sections, True, True), dtype=dtype)


def capsule(count: int = 24, height: float = 1.0, radius: float = 0.5, dtype: Any = None) -> Mesh:
    """Closed capsule (cylinder with hemispherical caps) along z; ``count`` sections around and per cap."""
    t = trimesh.creation.capsule(height=height, radius=radius, count=[count, count])
    return Mesh(np.asarray(t.vertices), np.asarray(t.faces), dtype=dtype)


def cylinder(sections: int = 32, rings: int = 16, height: float = 2.0, radius: float = 0.5, dtype: Any = None) -> Mesh:
    """Open tube (two boundary loops) along z: ``sections * rings`` vertices."""
    u = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    z = np.linspace(-height / 2, height / 2, rings)
    uu, zz = np.meshgrid(u, z, indexing="ij")
    pts = np.stack([radius * np.cos(uu), radius * np.sin(uu), zz], -1).reshape(-1, 3)
    f = _grid_faces(sections, rings, True, False)
    return Mesh(pts, f[:, [0, 2, 1]], dtype=dtype)  # outward normals


def square(resolution: int = 16, size: float = 1.0, dtype: Any = None) -> Mesh:
    """Flat ``size x size`` square in the z = 0 plane, ``(resolution + 1)**2`` vertices, one boundary loop.

    With Neumann boundary the spectrum is ``pi^2 (a^2 + b^2) / size^2`` for integers ``a, b >= 0``.
    """
    s = np.linspace(0.0, size, resolution + 1)
    xx, yy = np.meshgrid(s, s, indexing="ij")
    pts = np.stack([xx, yy, np.zeros_like(xx)], -1).reshape(-1, 3)
    return Mesh(pts, _grid_faces(resolution + 1, resolution + 1, False, False), dtype=dtype)


def disc(rings: int = 12, radius: float = 1.0, dtype: Any = None) -> Mesh:
    """Flat disc in the z = 0 plane: concentric rings (about ``6 i`` points on ring ``i``), Delaunay-triangulated."""
    pts = [np.zeros((1, 2))]
    for i in range(1, rings + 1):
        k = 6 * i
        a = np.linspace(0, 2 * np.pi, k, endpoint=False) + (0.5 * np.pi / k) * (i % 2)
        pts.append(radius * i / rings * np.stack([np.cos(a), np.sin(a)], 1))
    p2 = np.concatenate(pts)
    tri = scipy.spatial.Delaunay(p2).simplices
    e1, e2 = p2[tri[:, 1]] - p2[tri[:, 0]], p2[tri[:, 2]] - p2[tri[:, 0]]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return Mesh(np.concatenate([p2, np.zeros((p2.shape[0], 1))], 1), tri, dtype=dtype)


NAMES = ("icosphere", "ellipsoid", "torus", "capsule", "cylinder", "square", "disc")
"""Names of the built-in shapes, as :func:`by_name` and the command line's ``--shape`` accept them."""


def by_name(name: str, resolution: int | None = None, dtype: Any = None) -> Mesh:
    """Build a shape from its name (as the CLI does); ``resolution`` is the shape's first parameter."""
    fns = {"icosphere": icosphere, "ellipsoid": ellipsoid, "torus": torus, "capsule": capsule,
           "cylinder": cylinder, "square": square, "disc": disc}
    if name not in fns:
        raise ValueError(f"unknown shape {name!r}; built-in shapes are {', '.join(NAMES)}")
    return fns[name](dtype=dtype) if resolution is None else fns[name](resolution, dtype=dtype)
