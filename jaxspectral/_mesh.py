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

__all__ = ["Mesh", "degenerate_faces"]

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


def _check_indices(v: np.ndarray, f: np.ndarray) -> None:
    """The errors no mesh survives: empty, NaN/inf, indices out of range, a face repeating a vertex."""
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
        raise MeshError(f"face {rep[0]} repeats a vertex {f[rep[0]].tolist()} (degenerate faces {_listify(rep)}); "
                        "jaxspectral.repair_mesh((vertices, faces)) drops such faces")


def degenerate_faces(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Faces of (near) zero area: area <= ``DEGENERATE_RTOL`` x longest squared edge, in float64; int (d,)."""
    p = np.asarray(v, dtype=np.float64)[f]
    dbl = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    l2max = np.max(np.sum((p[:, [1, 2, 0]] - p[:, [2, 0, 1]]) ** 2, axis=-1), axis=1)
    return np.flatnonzero(0.5 * dbl <= DEGENERATE_RTOL * l2max)


def _report(msg: str, behaviour: str, strict: bool, strict_remedy: str) -> None:
    if strict:
        raise MeshError(f"{msg}; {strict_remedy}")
    warnings.warn(f"{msg}; {behaviour}", MeshWarning, stacklevel=4)


_REPAIR = "jaxspectral.repair_mesh(mesh"


def _validate(v: np.ndarray, f: np.ndarray, strict: bool, allow_degenerate: bool | None) -> Topology:
    _check_indices(v, f)
    topo = Topology.from_faces(f, v.shape[0])
    dup = topo.duplicate_faces
    if dup.size:
        key = np.sort(f, axis=1)
        d = int(dup[0])
        same = np.flatnonzero((key == key[d]).all(axis=1))
        _report(
            f"duplicate faces: faces {same.tolist()} use the same vertices {key[d].tolist()} ({dup.size} duplicate "
            f"face(s) in all: {_listify(dup)})",
            "every copy contributes to the operators (stiffness and mass count a face twice, as libigl's cotmatrix "
            f"and massmatrix do); {_REPAIR}) drops them",
            strict, f"strict=True rejects them; {_REPAIR}) drops them",
        )
    nme = topo.nonmanifold_edges
    if nme.size:
        _report(
            f"{nme.size} non-manifold edge(s) (more than two faces): {topo._describe_edge(int(nme[0]))} (edge "
            f"indices {_listify(nme)})",
            "every incident face contributes to the cotangent stiffness and mass (== -igl.cotmatrix); features "
            "that need a manifold (boundary loops, orientation operators, heat geodesics) raise; "
            f"{_REPAIR}, split_nonmanifold=True) splits them",
            strict, f"strict=True rejects non-manifold meshes; {_REPAIR}, split_nonmanifold=True) splits them",
        )
    nmv = topo.nonmanifold_vertices
    if nmv.size:
        _report(
            f"{nmv.size} non-manifold vertex(es) (fans of faces touching only at the vertex): vertex {nmv[0]} "
            f"joins {topo._fans_per_vertex[nmv[0]]} fans (vertices {_listify(nmv)})",
            "the operators are those of the faces as given (the fans share the vertex's value); boundary loops "
            f"through it are not defined; {_REPAIR}, split_nonmanifold=True) gives each fan its own vertex",
            strict, f"strict=True rejects non-manifold meshes; {_REPAIR}, split_nonmanifold=True) splits them",
        )
    degen = degenerate_faces(v, f)
    if degen.size:
        msg = (f"{degen.size} zero-area (degenerate) face(s): face {degen[0]} with vertices {f[degen[0]].tolist()} "
               f"(faces {_listify(degen)})")
        reject = (strict and allow_degenerate is None) or allow_degenerate is False
        _report(
            msg, f"they get zero cotangent weights and zero area; {_REPAIR}) drops them",
            reject, "remove them (jaxspectral.repair_mesh drops them), or pass allow_degenerate=True to give them "
            "zero cotangent weights and zero area",
        )
    unref = np.flatnonzero(~topo.referenced)
    if unref.size:
        warnings.warn(
            f"{unref.size} unreferenced vertex(es) {_listify(unref)}: they have zero mass, so the mass matrix is "
            "singular; call mesh.remove_unreferenced() (or jaxspectral.repair_mesh) before spectral computations",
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
    strict : bool
        Reject (raise :class:`MeshError` for) duplicate faces, non-manifold edges and vertices, and zero-area
        faces instead of warning. Default False: every mesh libigl's ``cotmatrix`` takes is accepted.
    allow_degenerate : bool or None
        Zero-area faces: None (default) accepts them with a warning unless ``strict``; True accepts them even
        with ``strict``; False rejects them. Accepted ones get zero cotangent weights and zero area.
    dtype : {None, "float32", "float64"}
        Cast vertices to this dtype.

    Raises
    ------
    MeshError
        Always: empty mesh; non-triangular faces; negative or out-of-range indices; NaN/inf coordinates; a face
        repeating a vertex (:func:`~jaxspectral.repair_mesh` takes ``(vertices, faces)`` and drops such faces).
        With ``strict``: the defects below.

    Warns
    -----
    MeshWarning
        Once per kind of defect, with its count and the first faces, edges or vertices:

        - duplicate faces (same three vertices): every copy contributes, so stiffness and mass count the face
          twice, as libigl's ``cotmatrix``/``massmatrix`` do;
        - non-manifold edges (more than two faces): every incident face contributes (the stiffness equals
          ``-igl.cotmatrix``); :attr:`boundary_loops`, :func:`~jaxspectral.orientation_operators` and heat
          geodesics raise :class:`MeshError` naming the edge;
        - non-manifold vertices (fans touching at a vertex): operators as given; boundary loops through them
          raise;
        - zero-area faces (area <= 1e-10 x longest squared edge): zero cotangent weights and zero area, never
          NaN or inf (libigl gives inf/NaN there);
        - unreferenced vertices: zero mass, so the mass is singular (use :meth:`remove_unreferenced`).

        Several components and boundaries are normal (no warning). :func:`~jaxspectral.repair_mesh` removes
        these defects and returns the vertex index maps.

    Notes
    -----
    Faces and the derived :class:`~jaxspectral.Topology` (edges, edge-face incidence, opposite vertices,
    boundary loops, components) are pytree *auxiliary data*: functions jitted over a mesh compile once per
    topology, and :meth:`replace` changes positions inside ``jit``/``grad`` without recomputing topology.
    Boundaries are allowed (natural Neumann condition in the operators).
    """

    __slots__ = ("vertices", "topology")

    def __init__(
        self,
        vertices: Any,
        faces: Any,
        *,
        strict: bool = False,
        allow_degenerate: bool | None = None,
        dtype: Any = None,
    ):
        if isinstance(vertices, jax.core.Tracer):
            raise MeshError("Mesh(...) validates concrete vertices; inside jit/grad use mesh.replace(vertices=v)")
        v = np.asarray(vertices)
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"vertices must have shape (n, 3); got {v.shape} (pad 2-D points with a zero z)")
        if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
            raise MeshError(f"vertices must be numeric; got dtype {v.dtype}")
        dt = _float_dtype(v, dtype)
        f = _as_faces(faces)
        topo = _validate(v, f, strict, allow_degenerate)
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

    @property
    def is_manifold(self) -> bool:
        """No non-manifold edge or vertex (see :class:`~jaxspectral.Topology`); duplicate faces make their edges
        non-manifold."""
        return self.topology.is_manifold

    # -- host-side editing --------------------------------------------------------------------------------------
    def remove_unreferenced(self) -> tuple[Mesh, np.ndarray]:
        """Drop vertices used by no face (other defects are kept and not reported again).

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
        with warnings.catch_warnings():  # the caller was told about the other defects when this mesh was built
            warnings.simplefilter("ignore", MeshWarning)
            return Mesh(np.asarray(self.vertices)[kept], remap[self.faces], allow_degenerate=True), kept
