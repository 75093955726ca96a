"""Spectra and descriptors of many meshes with one connectivity: ``jax.vmap`` on one device, ``jax.shard_map`` over
a device mesh (``jax.sharding``) to spread a collection over several devices.

All meshes share ``mesh``'s faces (a deformation collection, an optimisation trajectory, a shape family); only the
vertex positions ``(B, n, 3)`` differ. Solvers under ``vmap``:

- ``"dense"``: batched ``eigh`` (small meshes; fastest per mesh below ~1-2k vertices).
- ``"shift_invert"``: the SciPy callback runs the batch sequentially on the host
  (``pure_callback(vmap_method="sequential")``); correct, no parallel speed-up.
- ``"lobpcg"``: the JAX LOBPCG is batched, with one host-factorised preconditioner per mesh (built on the host
  before the batched solve; the callback then solves the whole batch in one round trip). Forward only: the
  factorisations need concrete positions, so it cannot run under ``jax.grad`` of the positions.

With ``"dense"`` and ``"shift_invert"`` everything stays differentiable with respect to the batch of positions.

Other Laplacians, where the connectivity is shared: ``kind="intrinsic_delaunay"`` / ``"robust"`` replay one
intrinsic triangulation (``triangulation``, by default the flips of ``mesh``'s own positions) for every member, and a
:class:`~jaxspectral.PointCloud` in place of ``mesh`` gives every member its neighbourhoods (soup) and flips. The
members' matrices are then those of that fixed combinatorics at their positions: exact for members whose Delaunay
flips and neighbourhoods are the same (small deformations), an intrinsic but not Delaunay triangulation otherwise
(``triangulation.delaunay_violations(v)`` counts the difference); for each member's own Delaunay Laplacian, loop
over :func:`jaxspectral.spectrum`.
"""

from __future__ import annotations

import functools
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from ._descriptors import hks
from ._eigsh import eigsh
from ._mesh import Mesh
from ._operators import laplacian
from ._pointcloud import PointCloud, PointCloudTriangulation, point_cloud_laplacian
from ._robust import IntrinsicTriangulation, intrinsic_triangulation

__all__ = ["batch_laplacian", "batch_spectrum", "batch_hks", "sharded_spectrum"]


def _check(mesh: Mesh | PointCloud, vertices: Any) -> Any:
    n = mesh.n_points if isinstance(mesh, PointCloud) else mesh.n_vertices
    shape = getattr(vertices, "shape", None)
    if shape is None or len(shape) != 3 or tuple(shape[1:]) != (n, 3):
        raise ValueError(f"vertices batch must have shape (B, {n}, 3); got {shape}")
    return jnp.asarray(vertices, (mesh.points if isinstance(mesh, PointCloud) else mesh.vertices).dtype)


def _fixed_triangulation(mesh: Mesh | PointCloud, mass: str, kind: str, mollify_factor: float, triangulation: Any):
    """The shared combinatorics of a batch: ``None`` (cotangent), an IntrinsicTriangulation or a
    PointCloudTriangulation, computed from ``mesh``'s own positions unless given; checks the arguments."""
    if isinstance(mesh, PointCloud):
        if kind not in ("cotan", "robust"):
            raise ValueError(f"kind={kind!r} needs faces; a PointCloud batch has the point-cloud Laplacian only")
        if mass != "lumped":
            raise ValueError(f"mass={mass!r}: the point-cloud Laplacian has a lumped mass only")
        if triangulation is None:
            return mesh.triangulation(mollify_factor)
        if not isinstance(triangulation, PointCloudTriangulation):
            raise TypeError(f"a PointCloud batch takes a PointCloudTriangulation; got {type(triangulation).__name__}")
        return triangulation
    if not isinstance(mesh, Mesh):
        raise TypeError(f"mesh must be a Mesh or a PointCloud; got {type(mesh).__name__}")
    if kind == "cotan":
        if triangulation is not None:
            raise ValueError("triangulation is for kind='intrinsic_delaunay' or 'robust'")
        return None
    if triangulation is None:
        return intrinsic_triangulation(mesh, kind, mollify_factor)
    if not isinstance(triangulation, IntrinsicTriangulation):
        raise TypeError(f"a Mesh batch takes an IntrinsicTriangulation; got {type(triangulation).__name__}")
    return triangulation


def _operators(mesh: Mesh | PointCloud, v: Any, mass: str, kind: str, tri: Any):
    """Stiffness and mass of one member (traceable: the combinatorics ``tri`` are fixed)."""
    if isinstance(mesh, PointCloud):
        return point_cloud_laplacian(v, triangulation=tri)
    if tri is None:
        return laplacian(mesh.replace(vertices=v), mass=mass)
    return laplacian(mesh.replace(vertices=v), mass=mass, kind=kind, triangulation=tri)


def batch_laplacian(mesh: Mesh | PointCloud, vertices: Any, mass: str = "lumped", *, kind: str = "cotan",
                    mollify_factor: float = 1e-5, triangulation: Any = None):
    """Stiffness and mass of every mesh of the batch: :class:`SymmetricSparse` with batched values ``(B, ...)``.

    ``kind``, ``mollify_factor``, ``triangulation``: as :func:`jaxspectral.laplacian`, one triangulation shared by
    the batch (by default that of ``mesh``'s positions); a :class:`~jaxspectral.PointCloud` ``mesh`` shares its
    neighbourhoods and flips (see the module notes)."""
    vertices = _check(mesh, vertices)
    tri = _fixed_triangulation(mesh, mass, kind, mollify_factor, triangulation)
    return jax.vmap(lambda v: _operators(mesh, v, mass, kind, tri))(vertices)


def _lobpcg_preconditioners(C, M):
    """One host factorisation per mesh, stacked into a batched preconditioner pytree (handles as leaves)."""
    from ._precond import FactorizedPreconditioner

    B = C.diag.shape[0]
    take = lambda A, i: jax.tree_util.tree_map(lambda x: x[i], A)
    precs = [FactorizedPreconditioner.build(take(C, i), take(M, i)) for i in range(B)]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *precs)
    return stacked, precs  # keep ``precs`` alive: the factors are freed with them


@partial(jax.jit, static_argnames=("k", "mass", "method", "kwargs_items", "kind", "tri"))
def _batch_solve(mesh, vertices, k, mass, method, kwargs_items, kind="cotan", tri=None, precond=None):
    kwargs = dict(kwargs_items)

    def one(v, p):
        C, M = _operators(mesh, v, mass, kind, tri)
        extra = {"preconditioner": p} if p is not None else {}
        return eigsh(C, M, k, method, **extra, **kwargs)

    if precond is None:
        return jax.vmap(lambda v: one(v, None))(vertices)
    return jax.vmap(one)(vertices, precond)


def batch_spectrum(mesh: Mesh | PointCloud, vertices: Any, k: int, mass: str = "lumped", method: str = "dense", *,
                   kind: str = "cotan", mollify_factor: float = 1e-5, triangulation: Any = None, **kwargs: Any):
    """The ``k`` smallest eigenpairs of every mesh ``mesh.replace(vertices=vertices[b])``, vectorised.

    Parameters
    ----------
    mesh : Mesh or PointCloud
        Gives the connectivity (its own positions are not used, except to compute the shared triangulation of
        an intrinsic ``kind`` or a point cloud when ``triangulation`` is not given).
    vertices : (B, n, 3)
    k : int
    mass : {"lumped", "voronoi", "fem"}
    method : {"dense", "shift_invert", "lobpcg"}
        See the module docstring. ``"auto"`` is not allowed (the choice must not depend on the batch).
    kind, mollify_factor, triangulation
        As :func:`batch_laplacian`: one intrinsic triangulation (or point-cloud triangulation) for the batch.
    **kwargs
        :func:`jaxspectral.eigsh` options (hashable values: ``tol``, ``vjp``, ``throw``, ``return_info``,
        ``guard``, ``maxiter``...).

    Returns
    -------
    evals : (B, k), evecs : (B, n, k) (and :class:`EigshInfo` with (B, ...) fields with ``return_info=True``),
    equal to a loop of :func:`jaxspectral.eigsh` over the batch.
    """
    if method not in ("dense", "shift_invert", "lobpcg"):
        raise ValueError(f"method must be 'dense', 'shift_invert' or 'lobpcg' for a batch; got {method!r}")
    vertices = _check(mesh, vertices)
    tri = _fixed_triangulation(mesh, mass, kind, mollify_factor, triangulation)
    items = tuple(sorted(kwargs.items()))
    if method == "lobpcg" and "preconditioner" not in kwargs:
        C, M = batch_laplacian(mesh, vertices, mass, kind=kind, triangulation=tri)
        precond, keep = _lobpcg_preconditioners(C, M)
        out = _batch_solve(mesh, vertices, k, mass, method, items, kind, tri, precond)
        jax.block_until_ready(out)
        del keep
        return out
    return _batch_solve(mesh, vertices, k, mass, method, items, kind, tri)


def batch_hks(mesh: Mesh | PointCloud, vertices: Any, k: int, times: Any, mass: str = "lumped", method: str = "dense",
              scaled: bool = False, **kwargs: Any):
    """Heat kernel signatures ``(B, n, t)`` of every mesh of the batch (``k`` eigenpairs each; ``kind``,
    ``triangulation`` and the other keyword arguments as :func:`batch_spectrum`)."""
    evals, evecs = batch_spectrum(mesh, vertices, k, mass, method, **kwargs)[:2]
    times = jnp.asarray(times, evals.dtype)
    return jax.vmap(lambda w, U: hks(w, U, times, scaled=scaled))(evals, evecs)


@functools.lru_cache(maxsize=32)
def _sharded_program(devices: tuple, k: int, mass: str, method: str, items: tuple, kind: str = "cotan",
                     tri: Any = None):
    """The jitted ``shard_map`` program of :func:`sharded_spectrum`, built once per device set and options (its
    traces are then cached by ``jit`` per mesh connectivity and batch shape), so a repeated call compiles
    nothing."""
    dmesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    spec = PartitionSpec("batch")
    kwargs = dict(items)

    def local(mesh, v):
        def one(x):
            C, M = _operators(mesh, x, mass, kind, tri)
            return eigsh(C, M, k, method, return_info=True, **kwargs)

        # lax.map, not vmap, over a device's slice: a batched dense eigh inside shard_map deadlocked the
        # multi-device CPU runtime (>= 2 meshes per device, jax 0.10.2); the devices still run in parallel
        return jax.lax.map(one, v)

    # check_vma=False: eigsh's internals (callbacks, conds) have device-invariant branches
    fn = jax.shard_map(local, mesh=dmesh, in_specs=(PartitionSpec(), spec), out_specs=spec, check_vma=False)
    return jax.jit(fn), NamedSharding(dmesh, spec)


def sharded_spectrum(mesh: Mesh | PointCloud, vertices: Any, k: int, mass: str = "lumped", method: str = "dense",
                     devices: Any = None, *, kind: str = "cotan", mollify_factor: float = 1e-5,
                     triangulation: Any = None, **kwargs: Any):
    """:func:`batch_spectrum` spread over devices: the batch axis is sharded over a 1-D ``jax.sharding.Mesh``
    (axis ``"batch"``) and each device solves its slice (``jax.shard_map``; ``lax.map`` within a device).

    The batch is padded (repeating its last mesh) to a multiple of the device count and the padding dropped
    (then the result is assembled on the host and returned unsharded).
    ``method`` is ``"dense"`` or ``"shift_invert"`` (host callbacks run per device); LOBPCG's host
    preconditioners are not sharded. The compiled program is cached per device set, options, connectivity and
    batch shape: a second call with the same shapes compiles nothing.

    Parameters
    ----------
    devices : sequence of jax devices, optional
        Default ``jax.devices()``.
    kind, mollify_factor, triangulation
        As :func:`batch_spectrum` (one shared triangulation; a :class:`~jaxspectral.PointCloud` ``mesh`` too).

    **kwargs
        :func:`jaxspectral.eigsh` options. ``throw`` (default True, as :func:`eigsh`) raises a ``RuntimeError``
        naming the batch members that did not converge; the check runs on the host after the sharded solve
        (``equinox.error_if`` callbacks inside the program, one per device, were seen to deadlock the
        multi-device CPU runtime), so the program itself runs with ``throw=False``.

    Returns
    -------
    evals (B, k), evecs (B, n, k) (and :class:`EigshInfo` with (B, ...) fields with ``return_info=True``): arrays
    sharded over the batch axis when ``B`` is a multiple of the device count, equal to :func:`batch_spectrum`.
    """
    if method not in ("dense", "shift_invert"):
        raise ValueError(f"sharded_spectrum supports method 'dense' or 'shift_invert'; got {method!r}")
    vertices = _check(mesh, vertices)
    tri = _fixed_triangulation(mesh, mass, kind, mollify_factor, triangulation)
    devices = tuple(jax.devices() if devices is None else devices)
    nd = len(devices)
    B = vertices.shape[0]
    pad = (-B) % nd
    if pad:
        vertices = jnp.concatenate([vertices, jnp.repeat(vertices[-1:], pad, axis=0)])
    throw = bool(kwargs.pop("throw", True))
    return_info = bool(kwargs.pop("return_info", False))
    items = tuple(sorted(kwargs.items()))
    fn, sharding = _sharded_program(devices, int(k), mass, method, items + (("throw", False),), kind, tri)
    out = fn(mesh, jax.device_put(vertices, sharding))
    if pad:
        # drop the padding without compiling a cross-device gather: assemble the shards on the host
        out = jax.tree_util.tree_map(lambda x: jnp.asarray(_host_concat(x)[:B]), out)
    converged = np.asarray(out[2].converged)[:B]
    if throw and not converged.all():
        bad = np.flatnonzero(~converged.all(axis=1))
        raise RuntimeError(
            f"sharded_spectrum(method={method!r}): batch members {bad[:10].tolist()} ({bad.size} of {B}) did not "
            "converge for every pair; pass throw=False, return_info=True and inspect info.converged"
        )
    return out if return_info else out[:2]


def _host_concat(x: jax.Array) -> np.ndarray:
    shards = sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)
    return np.concatenate([np.asarray(s.data) for s in shards], axis=0)
