"""Per-face geometry as pure functions of vertex positions (extrinsic) or squared edge lengths (intrinsic).

Conventions: corner ``k`` of a face is ``faces[:, k]``; quantities "of edge k" refer to the edge *opposite*
corner ``k``, from ``faces[:, k + 1]`` to ``faces[:, k + 2]`` (indices mod 3). All functions are safe at
degenerate faces: values and gradients stay finite (double-``where``), degenerate faces get zero area and zero
cotangents.
"""

from __future__ import annotations

from types import ModuleType
from typing import Literal

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

__all__ = [
    "squared_edge_lengths",
    "face_areas_from_squared_lengths",
    "cotangents_from_squared_lengths",
    "face_areas",
    "face_normals",
    "vertex_normals",
]

# NumPy index constants: they index JAX and NumPy arrays alike (the ``xp`` argument of the functions below selects
# the array library: ``jax.numpy`` by default, ``numpy`` for the host engine of :func:`jaxspectral.match`)
_NEXT = np.array([1, 2, 0], np.int32)
_PREV = np.array([2, 0, 1], np.int32)


def _tiny(dtype) -> float:
    return float(jnp.finfo(dtype).tiny) ** 0.5


def _safe_sqrt(x: Array, xp: ModuleType = jnp) -> Array:
    """sqrt with a finite gradient at 0 (returns 0 there, gradient 0)."""
    pos = x > 0
    return xp.where(pos, xp.sqrt(xp.where(pos, x, 1.0)), 0.0)


def _safe_normalize(x: Float[Array, "... 3"], xp: ModuleType = jnp) -> Float[Array, "... 3"]:
    nrm2 = xp.sum(x * x, axis=-1, keepdims=True)
    ok = nrm2 > _tiny(x.dtype) ** 2
    return xp.where(ok, x / xp.sqrt(xp.where(ok, nrm2, 1.0)), 0.0)


def squared_edge_lengths(
    vertices: Float[Array, "n 3"], faces: Int[Array, "m 3"], xp: ModuleType = jnp
) -> Float[Array, "m 3"]:
    """Squared length of the edge opposite each corner.

    Parameters
    ----------
    vertices : Array, float32/float64, shape (n, d)
        Vertex positions (any dimension ``d``; 3 for surfaces).
    faces : Array, int, shape (m, 3)
        Triangle vertex indices.
    xp : module
        ``jax.numpy`` (default) or ``numpy`` (NumPy arrays in and out), as for the other functions here.

    Returns
    -------
    Array, shape (m, 3)
        ``l2[f, k] = |v[faces[f, k+1]] - v[faces[f, k+2]]|^2``.
    """
    # one gather per coordinate and static column slices: much faster on CPU than a fancy-indexed (m, 3, d) block
    out = []
    for k in range(3):
        a, b = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3]
        d2 = 0.0
        for d in range(vertices.shape[1]):
            x = vertices[:, d]
            diff = xp.take(x, b) - xp.take(x, a)
            d2 = d2 + diff * diff
        out.append(d2)
    return xp.stack(out, axis=-1)


def face_areas_from_squared_lengths(l2: Float[Array, "m 3"], xp: ModuleType = jnp) -> Float[Array, " m"]:
    """Triangle areas from squared edge lengths (Kahan's stable Heron formula).

    Returns 0 (with finite gradient) for degenerate triangles and for length triples violating the triangle
    inequality.
    """
    x, y, z = (_safe_sqrt(l2[:, k], xp) for k in range(3))
    # three-element sorting network (a >= b >= c); cheaper than jnp.sort and with a cheaper backward pass
    lo, hi = xp.minimum(x, y), xp.maximum(x, y)
    c, mid = xp.minimum(lo, z), xp.maximum(lo, z)
    b, a = xp.minimum(mid, hi), xp.maximum(mid, hi)
    prod = (a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c))
    return 0.25 * _safe_sqrt(prod, xp)


def cotangents_from_squared_lengths(
    l2: Float[Array, "m 3"], areas: Float[Array, " m"] | None = None, xp: ModuleType = jnp
) -> Float[Array, "m 3"]:
    """Cotangent of the angle at each corner: ``cot_k = (l2_{k+1} + l2_{k+2} - l2_k) / (4 A)``.

    Degenerate faces (area below ``sqrt(tiny) * max(l2)``) get cotangent 0: they then contribute nothing to the
    stiffness matrix (a documented regularisation; :class:`~jaxspectral.Mesh` rejects such faces unless asked
    to allow them).
    """
    if areas is None:
        areas = face_areas_from_squared_lengths(l2, xp)
    num = l2[:, _NEXT] + l2[:, _PREV] - l2
    scale = xp.max(l2, axis=-1)
    ok = areas > _tiny(l2.dtype) * scale
    denom = xp.where(ok, 4.0 * areas, 1.0)
    return xp.where(ok[:, None], num / denom[:, None], 0.0)


def _face_cross(vertices: Float[Array, "n 3"], faces: Int[Array, "m 3"], xp: ModuleType = jnp) -> Float[Array, "m 3"]:
    p = vertices[faces]
    return xp.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def face_areas(vertices: Float[Array, "n 3"], faces: Int[Array, "m 3"]) -> Float[Array, " m"]:
    """Triangle areas from positions (half the norm of the edge cross product), shape (m,)."""
    x = _face_cross(vertices, faces)
    return 0.5 * _safe_sqrt(jnp.sum(x * x, axis=-1))


def face_normals(vertices: Float[Array, "n 3"], faces: Int[Array, "m 3"], xp: ModuleType = jnp) -> Float[Array, "m 3"]:
    """Unit face normals, right-handed with the face orientation; 0 for degenerate faces. Shape (m, 3)."""
    return _safe_normalize(_face_cross(vertices, faces, xp), xp)


def vertex_normals(vertices: Float[Array, "n 3"], faces: Int[Array, "m 3"]) -> Float[Array, "n 3"]:
    """Area-weighted unit vertex normals, shape (n, 3); 0 for unreferenced vertices."""
    x = _face_cross(vertices, faces)  # length 2A, direction normal
    acc = jnp.zeros_like(vertices).at[faces.reshape(-1)].add(jnp.repeat(x, 3, axis=0))
    return _safe_normalize(acc)


#: mass matrix kinds (:func:`jaxspectral.mass_matrix`)
MassType = Literal["lumped", "voronoi", "fem"]
_MASS_TYPES = ("lumped", "voronoi", "fem")


def _voronoi_corner_areas(l2: Float[Array, "m 3"], areas: Float[Array, " m"]) -> Float[Array, "m 3"]:
    """Mixed Voronoi area of each corner (Meyer et al. 2002, as libigl's MASSMATRIX_TYPE_VORONOI)."""
    cot = cotangents_from_squared_lengths(l2, areas)
    # corner i: edges (i, i+1) and (i, i+2) are opposite corners i+2 and i+1
    vor = (l2[:, _PREV] * cot[:, _PREV] + l2[:, _NEXT] * cot[:, _NEXT]) / 8.0
    obtuse = cot < 0
    any_obtuse = jnp.any(obtuse, axis=1, keepdims=True)
    a = areas[:, None]
    return jnp.where(any_obtuse, jnp.where(obtuse, 0.5 * a, 0.25 * a), vor)
