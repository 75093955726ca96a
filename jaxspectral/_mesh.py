"""The :class:`Mesh` pytree: differentiable vertex positions plus static, validated topology."""

from __future__ import annotations

import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._errors import MeshError, MeshWarning
from ._geometry import face_areas, face_normals, vertex_normals
from ._topology import Topology

__all__ = ["Mesh"]

# a face is degenerate when its area is below this fraction of its longest squared edge (angles below ~1e-10)
DEGENERATE_RTOL = 1e-10


def _float_dtype(v: np.ndarray, dtype: Any) -> Any:
    if dtype is not None:
        dt = jnp.dtype(dtype)
        if dt not in (jnp.float32, jnp.float64):
            raise MeshError(f"vertex dtype must be float32 or float64, got {dt}")
        return dt
    if v.dtype in (np.float32, np.float64):
        return jax.dtypes.canonicalize_dtype(v.dtype)  # float64 input becomes float32 without jax_enable_x64
    return jnp.result_type(float)  # float64 with jax_enable_x64, else float32


def _listify(seq: np.ndarray, limit: int = 10) -> str:
    items = seq.tolist()
    head = ", ".join(str(i) for i in items[:limit])
    return head + (f", ... ({len(items)} in all)" if len(items) > limit else "")


def _as_faces(faces: Any) -> np.ndarray:
    try:
        f = np.asarray(faces)
    except ValueError:  # ragged polygon lists
        f = np.asarray(faces, dtype=object)
    if f.dtype == object:
        lens = np.array([len(x) for x in faces])
        bad = np.flatnonzero(lens != 3)
        raise MeshError(
            f"faces must be triangles: face {bad[0]} has {lens[bad[0]]} vertices ({bad.size} non-triangular "
            "face(s)); triangulate first, e.g. trimesh.load(..., process=False) triangulates polygons"
        )
    if f.ndim != 2 or f.shape[1] != 3:
        if f.ndim == 2:
            raise MeshError(
                f"faces must be triangles, shape (m, 3); got shape {f.shape} (polygons with {f.shape[1]} "
                "vertices?); triangulate first"
            )
        raise MeshError(f"faces must be a 2-D integer array of shape (m, 3); got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        if np.issubdtype(f.dtype, np.floating) and np.all(np.isfinite(f)) and np.all(f == np.round(f)):
            f = f.astype(np.int64)
        else:
            raise MeshError(f"faces must hold integer vertex indices; got dtype {f.dtype}")
    return f.astype(np.int64)


def _validate(v: np.ndarray, f: np.ndarray, allow_degenerate: bool) -> Topology:
    n = v.shape[0]
    if n == 0:
        raise MeshError("empty mesh: no vertices")
    if f.shape[0] == 0:
        raise MeshError("empty mesh: no faces")
    bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
    if bad.size:
        raise MeshError(f"vertex {bad[0]} has a non-finite coordinate {v[bad[0]].tolist()} (NaN/inf at vertices "
                        f"{_listify(bad)})")
    neg = np.flatnonzero((f < 0).any(axis=1))
    if neg.size:
        raise MeshError(f"face {neg[0]} has a negative vertex index {f[neg[0]].tolist()} (faces {_listify(neg)}); "
                        "indices are 0-based")
    big = np.flatnonzero((f >= n).any(axis=1))
    if big.size:
        hint = " (1-based indices? subtract 1)" if f.max() == n and f.min() >= 1 else ""
        raise MeshError(f"face {big[0]} has vertex index {f[big[0]].max()} out of range for {n} vertices"
                        f"{hint} (faces {_listify(big)})")
    rep = np.flatnonzero((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0]))
    if rep.size:
        raise MeshError(f"face {rep[0]} repeats a vertex {f[rep[0]].tolist()} (degenerate faces {_listify(rep)})")
    key = np.sort(f, axis=1)
    _, first, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    if counts.max() > 1:
        d = first[np.argmax(counts > 1)]
        same = np.flatnonzero((key == key[d]).all(axis=1))
        raise MeshError(f"duplicate faces: faces {same.tolist()} use the same vertices {key[d].tolist()}")
    try:
        topo = Topology.from_faces(f, n)
    except ValueError as err:
        raise MeshError(str(err) + "; non-manifold meshes are not supported (split the edge or remove faces)") from None
    # geometric degeneracy (float64, on the host)
    p = v.astype(np.float64)[f]
    dbl = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    l2max = np.max(np.sum((p[:, [1, 2, 0]] - p[:, [2, 0, 1]]) ** 2, axis=-1), axis=1)
    degen = np.flatnonzero(0.5 * dbl <= DEGENERATE_RTOL * l2max)
    if degen.size:
        msg = (f"{degen.size} zero-area (degenerate) face(s): face {degen[0]} with vertices {f[degen[0]].tolist()} "
               f"(faces {_listify(degen)})")
        if not allow_degenerate:
            raise MeshError(msg + "; remove them, or pass allow_degenerate=True to give them zero cotangent "
                            "weights and zero area")
        warnings.warn(msg + "; they get zero cotangent weights and zero area", MeshWarning, stacklevel=3)
    unref = np.flatnonzero(~topo.referenced)
    if unref.size:
        warnings.warn(
            f"{unref.size} unreferenced vertex(es) {_listify(unref)}: they have zero mass, so the mass matrix is "
            "singular; call mesh.remove_unreferenced() before spectral computations",
            MeshWarning,
            stacklevel=3,
        )
    return topo


@jax.tree_util.register_pytree_node_class
class Mesh:
    """An immutable triangle mesh: differentiable vertex positions and static topology.

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
        Positions. float32 and float64 are kept; other dtypes become JAX's default float (float64 with
        ``jax_enable_x64``). This is the only pytree leaf.
    faces : array_like, int, shape (m, 3)
        0-based triangle vertex indices. Orientation is kept (it defines normals; operators do not depend on it).
    allow_degenerate : bool
        Zero-area faces raise :class:`MeshError` unless this is True; then a :class:`MeshWarning` names them and
        operators give them zero cotangent weights and zero area.
    dtype : {None, "float32", "float64"}
        Cast vertices to this dtype.

    Raises
    ------
    MeshError
        Empty mesh; non-triangular faces; negative or out-of-range indices; NaN/inf coordinates; a face repeating
        a vertex; duplicate faces; non-manifold edges (more than two faces); zero-area faces (see above).

    Warns
    -----
    MeshWarning
        Unreferenced vertices (their mass is zero; use :meth:`remove_unreferenced`).

    Notes
    -----
    Faces and the derived :class:`~jaxspectral.Topology` (edges, edge-face incidence, opposite vertices,
    boundary loops, components) are pytree *auxiliary data*: functions jitted over a mesh compile once per
    topology, and :meth:`replace` changes positions inside ``jit``/``grad`` without recomputing topology.
    Boundaries are allowed (natural Neumann condition in the operators).
    """

    __slots__ = ("vertices", "topology")

    def __init__(self, vertices: Any, faces: Any, *, allow_degenerate: bool = False, dtype: Any = None):
        if isinstance(vertices, jax.core.Tracer):
            raise MeshError("Mesh(...) validates concrete vertices; inside jit/grad use mesh.replace(vertices=v)")
        v = np.asarray(vertices)
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"vertices must have shape (n, 3); got {v.shape} (pad 2-D points with a zero z)")
        if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
            raise MeshError(f"vertices must be numeric; got dtype {v.dtype}")
        dt = _float_dtype(v, dtype)
        f = _as_faces(faces)
        topo = _validate(v, f, allow_degenerate)
        object.__setattr__(self, "vertices", jnp.asarray(v, dtype=dt))
        object.__setattr__(self, "topology", topo)

    # -- pytree ---------------------------------------------------------------------------------------------------
    def tree_flatten(self):
        return (self.vertices,), self.topology

    @classmethod
    def tree_unflatten(cls, topology: Topology, children):
        obj = object.__new__(cls)
        object.__setattr__(obj, "vertices", children[0])
        object.__setattr__(obj, "topology", topology)
        return obj

    def __setattr__(self, name, value):
        raise AttributeError("Mesh is immutable; use mesh.replace(vertices=...)")

    def replace(self, vertices: Float[Array, "n 3"]) -> Mesh:
        """A mesh with new positions and the same topology; cheap, works on tracers inside ``jit``/``grad``.

        Only the shape is checked (values may be traced).
        """
        shape = getattr(vertices, "shape", None)
        if shape != (self.topology.n_vertices, 3):
            raise MeshError(f"replacement vertices must have shape {(self.topology.n_vertices, 3)}; got {shape}")
        return Mesh.tree_unflatten(self.topology, (jnp.asarray(vertices),))

    def __repr__(self) -> str:
        dt = getattr(self.vertices, "dtype", None)
        return f"Mesh(n_vertices={self.n_vertices}, n_faces={self.n_faces}, dtype={dt})"

    # -- combinatorics (static, NumPy) ----------------------------------------------------------------------------
    @property
    def faces(self) -> np.ndarray:
        """Triangle indices, int32 (m, 3), read-only NumPy (static)."""
        return self.topology.faces

    @property
    def edges(self) -> np.ndarray:
        """Unique edges, int32 (E, 2) with ``edges[:, 0] < edges[:, 1]`` (static)."""
        return self.topology.edges

    @property
    def n_vertices(self) -> int:
        return self.topology.n_vertices

    @property
    def n_faces(self) -> int:
        return self.topology.n_faces

    @property
    def n_edges(self) -> int:
        return self.topology.n_edges

    @property
    def boundary_loops(self) -> tuple[np.ndarray, ...]:
        """Ordered vertex loops of the boundary, longest first; empty for a closed mesh."""
        return self.topology.boundary_loops

    @property
    def has_boundary(self) -> bool:
        return self.topology.boundary_edges.size > 0

    @property
    def n_components(self) -> int:
        return self.topology.n_components

    @property
    def euler_characteristic(self) -> int:
        """``V - E + F`` over referenced vertices."""
        return int(self.topology.referenced.sum()) - self.n_edges + self.n_faces

    # -- geometry (JAX, differentiable) ---------------------------------------------------------------------------
    @property
    def face_areas(self) -> Float[Array, " m"]:
        return face_areas(self.vertices, jnp.asarray(self.faces))

    @property
    def total_area(self) -> Float[Array, ""]:
        return jnp.sum(self.face_areas)

    @property
    def face_normals(self) -> Float[Array, "m 3"]:
        return face_normals(self.vertices, jnp.asarray(self.faces))

    @property
    def vertex_normals(self) -> Float[Array, "n 3"]:
        return vertex_normals(self.vertices, jnp.asarray(self.faces))

    @property
    def bounding_box(self) -> Float[Array, "2 3"]:
        """``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` over referenced vertices."""
        v = self.vertices[np.flatnonzero(self.topology.referenced)]
        return jnp.stack([v.min(axis=0), v.max(axis=0)])

    # -- host-side editing --------------------------------------------------------------------------------------
    def remove_unreferenced(self) -> tuple[Mesh, np.ndarray]:
        """Drop vertices used by no face.

        Returns
        -------
        mesh : Mesh
            The compacted mesh.
        kept : np.ndarray, int, shape (n_kept,)
            Original index of each kept vertex (``new_mesh.vertices == mesh.vertices[kept]``).
        """
        kept = np.flatnonzero(self.topology.referenced)
        remap = -np.ones(self.n_vertices, dtype=np.int64)
        remap[kept] = np.arange(kept.size)
        return Mesh(np.asarray(self.vertices)[kept], remap[self.faces], allow_degenerate=True), kept
