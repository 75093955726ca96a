"""The functional-map pipeline in one call: spectra, descriptors, energy fit, refinement (meshes with any Laplacian
kind, point clouds)."""

from __future__ import annotations

import time
import warnings
from functools import lru_cache, partial
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from . import _match_numpy as _numpy
from ._conversions import fmap_to_p2p
from ._descriptors import _signature_set, normalize_descriptors
from ._eigsh import eigsh
from ._errors import MeshError, MeshWarning
from ._fmaps import (
    _WEIGHT_NAMES,
    FmapData,
    _orientation_face_terms,
    _scaled_weights,
    descriptor_operators,
    effective_weights,
    fit_fmap,
    fit_fmap_closed_form,
    laplacian_mask,
    orientation_operators,
)
from ._mesh import Mesh
from ._operators import LaplacianKind, laplacian
from ._pointcloud import PointCloud, oriented_point_cloud_triangles
from ._refine import check_lowpass, icp_refine, zoomout, zoomout_k2, zoomout_lowpass_weights
from ._spectra import shape_laplacian

__all__ = ["MatchResult", "match"]


class MatchResult(NamedTuple):
    """Result of :func:`match`. ``fmap_12`` (k2, k1) maps coefficients on mesh 1 to mesh 2 (rectangular after
    oversampled refinement, e.g. (60, 50)); ``p2p_21`` (n2,) gives the mesh-1 vertex of every mesh-2 vertex.
    ``fmap_fit`` (k, k) / ``p2p_fit`` are the unrefined ones; ``evals*``/``evecs*`` the bases of the unit-area
    meshes; ``weights`` the effective (scale-free) energy weights; ``timings`` seconds per stage
    (``preprocess``, ``fit``, ``refine``, ``total``)."""

    fmap_12: Array
    p2p_21: Array
    fmap_fit: Array
    p2p_fit: Array
    evals1: Array
    evecs1: Array
    evals2: Array
    evecs2: Array
    descr1: Array
    descr2: Array
    weights: dict
    timings: dict


def _check_landmarks(landmarks, n1: int, n2: int) -> np.ndarray | None:
    if landmarks is None:
        return None
    lm = np.asarray(landmarks)
    if lm.size and not np.issubdtype(lm.dtype, np.integer):
        if not np.all(np.isfinite(lm)) or np.any(lm != np.round(lm)):
            raise ValueError(f"landmarks must be integer vertex indices; got {lm.dtype} values such as "
                             f"{lm.ravel()[np.flatnonzero(lm.ravel() != np.round(lm.ravel()))[:1]]}")
    lm = lm.astype(np.int64)
    if lm.ndim == 1:
        lm = np.stack([lm, lm], axis=1)
    if lm.ndim != 2 or lm.shape[1] != 2:
        raise ValueError(f"landmarks must be (p, 2) pairs (mesh1 index, mesh2 index); got shape {lm.shape}")
    for col, n, name in ((0, n1, "mesh1"), (1, n2, "mesh2")):
        bad = np.flatnonzero((lm[:, col] < 0) | (lm[:, col] >= n))
        if bad.size:
            raise ValueError(f"landmark {bad[0]} has index {lm[bad[0], col]} out of range for {name} ({n} vertices)")
    return lm


@partial(jax.jit, static_argnames=("kind", "n_descr", "step"))
def _descriptors(kind, evals, evecs, mass, lm, n_descr, step):
    lm = None if lm is None else jnp.asarray(lm)
    return normalize_descriptors(_signature_set(kind, evals, evecs, lm, n_descr, step), mass)


def _prepare(mesh, lm, ops, soup, *, k_spec, k, k_descr, kind, n_descr, step, orient, normalize):
    """One mesh's side of :func:`match`, one compiled program: (unit-area) mesh, mass, eigenpairs, descriptors,
    projected descriptors (k, p), descriptor operators and (if ``orient``) orientation operators.

    ``ops``: ``None`` for the cotangent Laplacian of ``mesh`` (computed here), else precomputed ``(C, M)`` (intrinsic
    kinds, point clouds), normalised here to unit total mass (their stiffness is scale-free). ``soup``: a point
    cloud's oriented triangle soup (t, 3) for its orientation operators (per-face form, divided by 3), else None."""
    if ops is None:
        if normalize:
            mesh = mesh.replace(vertices=mesh.vertices / jnp.sqrt(mesh.total_area))
        C, M = laplacian(mesh)
    else:
        C, M = ops
        if normalize:
            area = jnp.sum(M.diag) + 2.0 * jnp.sum(M.offdiag)
            M = M * (1.0 / area)
            if orient and soup is not None:  # the orientation operators use the faces' geometry
                mesh = mesh.replace(points=mesh.points / jnp.sqrt(area))
            elif orient:
                mesh = mesh.replace(vertices=mesh.vertices / jnp.sqrt(area))
    ev, U = eigsh(C, M, k_spec)
    d = _descriptors(kind, ev[:k_descr], U[:, :k_descr], M, lm, n_descr, step)
    Uk = U[:, :k]
    G = None
    if orient and soup is not None:
        Q, Psi = _orientation_face_terms(mesh.points, soup, d, Uk)  # (t, 3, p), (t, k); no manifold check
        G = jnp.einsum("fk,fcp,fcl->pkl", Psi, Q, Uk[soup]) / 3.0
    elif orient:
        G = orientation_operators(mesh, d, Uk, M)
    return mesh, M, ev, U, d, Uk.T @ (M @ d), descriptor_operators(d, Uk, M), G


def _fit_stage(prep1, prep2, weights, *, k, present, nn_dtype):
    """The closed-form fit and its p2p map, one program: FmapData, scale-free weights, solve, conversion."""
    (_, _, ev1, U1, _, A, X1, G1), (_, _, ev2, U2, _, B, X2, G2) = prep1, prep2
    data = FmapData(A, B, laplacian_mask(ev1[:k], ev2[:k], "resolvent"), X1, X2, G1, G2)
    w = _scaled_weights(data, weights, present)
    C = fit_fmap_closed_form(data, *(w.get(name, 0.0) for name in _WEIGHT_NAMES))  # absent terms: Python 0, dropped
    return C, fmap_to_p2p(C, U1, U2, score_dtype=nn_dtype), w


def _refine_stage(C, U1, U2, M2, ev2, *, refine, k_final, oversample, nn_dtype, lowpass):
    if refine == "zoomout":
        wts = None if lowpass == 0 else zoomout_lowpass_weights(ev2, C.shape[1], k_final, oversample, lowpass)
        return zoomout(C, U1, U2, M2, k_end=k_final, oversample=oversample, column_weights=wts, nn_dtype=nn_dtype)
    return icp_refine(C, U1, U2, M2, oversample=oversample, nn_dtype=nn_dtype)


#: XLA options of ``match``'s one-shot programs on the CPU: the legacy (non-MLIR) fusion emitters compile the
#: preprocessing ~30% faster (cat: 2.9 against 4.0 CPU-seconds for Laplacian, descriptors, operators, fit and
#: ZoomOut) at equal run time (``benchmarks/RESULTS.md``).
CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


@lru_cache(maxsize=4)
def _programs(backend: str):
    """``match``'s compiled stages for a backend (options differ on the CPU)."""
    opts = CPU_COMPILER_OPTIONS if backend == "cpu" else None
    return (
        jax.jit(_prepare, static_argnames=("k_spec", "k", "k_descr", "kind", "n_descr", "step", "orient", "normalize"),
                compiler_options=opts),
        jax.jit(_fit_stage, static_argnames=("k", "present", "nn_dtype"), compiler_options=opts),
        jax.jit(_refine_stage, static_argnames=("refine", "k_final", "oversample", "nn_dtype", "lowpass"),
                compiler_options=opts),
    )


def _size(shape: Mesh | PointCloud) -> int:
    return shape.n_points if isinstance(shape, PointCloud) else shape.n_vertices


def _check_shape(shape: Any, name: str) -> None:
    if not isinstance(shape, Mesh | PointCloud):
        raise TypeError(f"{name} must be a Mesh or a PointCloud; got {type(shape).__name__}")


def _host_operators(shape: Mesh | PointCloud, laplacian_kind: str, mollify_factor: float):
    """``(C, M)`` computed outside the compiled programs (host flips, neighbourhoods), or ``None`` for the cotangent
    Laplacian of a mesh (computed inside them)."""
    if isinstance(shape, PointCloud):  # its own Laplacian, whatever the meshes'
        return shape_laplacian(shape, "lumped", "robust", mollify_factor)
    if laplacian_kind == "cotan":
        return None
    return shape_laplacian(shape, "lumped", laplacian_kind, mollify_factor)


def match(
    mesh1: Mesh | PointCloud,
    mesh2: Mesh | PointCloud,
    landmarks: Any = None,
    descriptor: Literal["wks", "hks"] = "wks",
    k: int = 35,
    refine: Literal["zoomout", "icp", None] = "zoomout",
    k_final: int = 50,
    n_descr: int = 100,
    k_descr: int = 128,
    subsample_step: int = 5,
    weights: tuple[float, ...] = (1.0, 1e-2, 1e-1, 1e-1),
    area_normalize: bool = True,
    solver: Literal["closed_form", "lbfgs"] = "closed_form",
    oversample: float = 1.2,
    lowpass: float = 1.0,
    nn_dtype: Any = jnp.float32,
    engine: Literal["auto", "jax", "numpy"] = "auto",
    verbose: bool = False,
    laplacian_kind: LaplacianKind = "cotan",
    mollify_factor: float = 1e-5,
) -> MatchResult:
    """Match two shapes with functional maps: ``fmap_12`` and ``p2p_21`` (mesh 2 -> mesh 1 vertices).

    Either shape may be a :class:`~jaxspectral.PointCloud` (then "vertices" are its points): its basis comes from
    the point-cloud Laplacian (:func:`jaxspectral.point_cloud_laplacian`, lumped mass, unit total mass when
    ``area_normalize``). The orientation term needs oriented faces and normals: a cloud uses its triangle soup,
    consistently oriented (:func:`jaxspectral.oriented_point_cloud_triangles`: Hoppe's normal propagation, outward
    by signed volume), its per-face terms divided by 3 as in its Laplacian. Maps onto a mesh (``mesh1`` a Mesh)
    are evaluated with :func:`jaxspectral.geodesic_error` on it as usual; a cloud has no geodesics here.

    Pipeline: scale both meshes to unit area (``area_normalize``; maps do not depend on scale, but the energy
    balance does); ``max(k_final, k_descr)`` eigenpairs of each (lumped mass); WKS (or HKS) with ``n_descr``
    samples from the first ``k_descr`` pairs, plus the same per landmark, every ``subsample_step``-th column,
    unit M-norm; a (k, k) map minimising ``w_descr ||C A - B||^2 + w_lap (resolvent Laplacian commutativity) +
    w_comm (descriptor commutativity) + w_orient (orientation-preserving commutativity, Ren et al. 2018)`` with
    scale-free weights (:func:`jaxspectral.effective_weights`), solved exactly (the energy is quadratic:
    :func:`jaxspectral.fit_fmap_closed_form`) or by L-BFGS (optimistix); then ZoomOut to ``k_final`` with
    mesh 2 oversampled by ``oversample`` (:func:`jaxspectral.zoomout`; the refined map is
    ``(round(oversample k_final), k_final)``), or ICP at size k (oversampled the same way).

    Defaults are pyFM's reference setting (WKS, 100 energies, 128 eigenpairs, step 5, weights 1 / 1e-2 / 1e-1)
    plus the orientation term at the commutativity term's weight: it keeps left/right symmetric flips out of the
    fitted map (cat -> lion, 5 landmarks: fitted error 49.5 without it, 36.0 with it; see
    ``benchmarks/RESULTS.md``).

    Parameters
    ----------
    landmarks : (p, 2) int, optional
        Pairs ``(vertex on mesh1, vertex on mesh2)``; a (p,) array means the same indices on both.
    weights : (w_descr, w_lap, w_comm[, w_orient])
        Relative weights (only ratios matter); ``w_orient = 0`` drops the orientation term. It is also dropped,
        with a :class:`jaxspectral.MeshWarning` naming the edge, when a mesh is not a consistently oriented
        edge-manifold (non-manifold edges, flipped faces: the orientation is undefined there).
    solver : {"closed_form", "lbfgs"}
        Exact Cholesky solve of the quadratic energy (default) or optimistix L-BFGS on it.
    oversample : float
        ZoomOut's and ICP's mesh-2 basis size relative to mesh 1's (1.0: plain, square refinement).
    lowpass : float
        ZoomOut's nearest-neighbour coordinates are weighted by ``(lambda2_r / max(lambda2_j, lambda2_r)) **
        lowpass`` with ``r = zoomout_k2(k, oversample)`` (:func:`jaxspectral.zoomout_lowpass_weights`; 0: plain
        ZoomOut): the frequencies above the fitted map's size, which the fit did not constrain, count less, and the
        error grows far less with ``k_final``: cat -> lion error x1000 at k_final = 50 / 100 / 200 is 19.9 / 19.8 /
        28.0 with 1 (the default), 19.8 / 21.1 / 33.3 with 0 (``benchmarks/RESULTS.md``).
    nn_dtype : dtype or None
        Precision of the nearest-neighbour scores of the p2p conversions (:func:`jaxspectral.nearest_neighbors`):
        float32 by default (half the time; cat -> lion errors unchanged to 0.01), ``None`` for the working dtype.
    engine : {"auto", "jax", "numpy"}
        ``"jax"``: compiled JAX programs (any device; the first call for new mesh connectivities compiles them:
        ~3.3 s of a 5.8 s first call on cat -> lion on 2 CPU cores, 2.4 s later). ``"numpy"``: the same pipeline and
        numerical kernels run by NumPy / SciPy on the host (:mod:`jaxspectral._match_numpy`): nothing compiled, a
        first call costs what a later one does (cat -> lion 2.5 s, pyFM 6.6 s; ``benchmarks/RESULTS.md``); the same
        maps as the JAX engine (identical p2p on cat -> lion; over long ZoomOut runs float32 near-ties can differ:
        99.5% equal at ``k_final=100``). It computes in float64 whatever the mesh dtype and casts the results to
        it: float32 meshes get float64-accurate maps, which differ from the JAX engine's float32 ones (p2p 95-97%
        equal on a small pair). ``"auto"`` (default): ``"numpy"`` on the CPU backend with the closed-form solver,
        else ``"jax"``. ``match`` is not differentiable in either engine (p2p maps are discrete): use the functions
        it is built from for gradients.

    laplacian_kind : {"cotan", "intrinsic_delaunay", "robust"}
        The meshes' Laplacian (:func:`jaxspectral.laplacian`'s ``kind``): ``"robust"`` for non-manifold or badly
        triangulated meshes. The intrinsic kinds' flips are computed on the host before the compiled stages. Point
        clouds always get the point-cloud Laplacian, whatever the meshes' kind.
    mollify_factor : float
        ``laplacian_kind="robust"`` and point clouds: the relative intrinsic mollification (default 1e-5).

    Returns
    -------
    MatchResult
    """
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if solver not in ("closed_form", "lbfgs"):
        raise ValueError(f"unknown solver {solver!r}; expected 'closed_form' or 'lbfgs'")
    if refine not in ("zoomout", "icp", None):
        raise ValueError(f"unknown refine {refine!r}; expected 'zoomout', 'icp' or None")
    for name, val in (("k", k), ("k_final", k_final), ("n_descr", n_descr), ("k_descr", k_descr),
                      ("subsample_step", subsample_step)):
        if not isinstance(val, int | np.integer) or val < 1:
            raise ValueError(f"{name} must be a positive int; got {val!r}")
    if laplacian_kind not in ("cotan", "intrinsic_delaunay", "robust"):
        raise ValueError(f"unknown laplacian_kind {laplacian_kind!r}; expected 'cotan', 'intrinsic_delaunay' or "
                         "'robust'")
    _check_shape(mesh1, "mesh1")
    _check_shape(mesh2, "mesh2")
    lowpass = check_lowpass(lowpass)
    if not oversample >= 1.0:
        raise ValueError(f"oversample must be >= 1 (mesh 2's basis size relative to mesh 1's); got {oversample}")
    lm = _check_landmarks(landmarks, _size(mesh1), _size(mesh2))
    if refine == "zoomout" and k_final < k:
        raise ValueError(f"k_final = {k_final} is smaller than the fitted map's size k = {k}: ZoomOut only grows maps")
    for mesh, name in ((mesh1, "mesh1"), (mesh2, "mesh2")):
        if isinstance(mesh, PointCloud):
            continue
        unref = np.flatnonzero(~mesh.topology.referenced)
        if unref.size:
            raise ValueError(f"{name} has {unref.size} unreferenced vertex(es), e.g. vertex {unref[0]}: zero mass, no "
                             "spectrum; call mesh.remove_unreferenced() first (and renumber landmarks)")
    k_spec = max(zoomout_k2(k_final if refine == "zoomout" else k, oversample), k_descr, k)
    for mesh, name in ((mesh1, "mesh1"), (mesh2, "mesh2")):
        if k_spec >= _size(mesh):
            raise ValueError(f"k = {k_spec} eigenpairs requested but {name} has only {_size(mesh)} vertices")
    weights = tuple(float(x) for x in weights) + (0.0,) * (4 - len(weights))
    if len(weights) != 4:
        raise ValueError(f"weights must be (w_descr, w_lap, w_comm[, w_orient]); got {len(weights)} values")
    if not weights[0] > 0 or any(not w >= 0 for w in weights):
        raise ValueError(f"weights must be non-negative with w_descr > 0 (the descriptor term fixes the map's "
                         f"scale); got {weights}")
    if descriptor not in ("wks", "hks"):
        raise ValueError(f"unknown descriptor {descriptor!r}; expected 'wks' or 'hks'")
    if weights[3] > 0:
        # the orientation term needs consistently oriented edge-manifolds; on other meshes (dirty scans, non-manifold
        # edges) it is undefined: drop it with a warning rather than refuse the pair
        for mesh, name in ((mesh1, "mesh1"), (mesh2, "mesh2")):
            if isinstance(mesh, PointCloud):
                continue  # its consistently oriented triangle soup stands in for faces
            try:
                mesh.topology.require_oriented("the orientation term")
            except MeshError as err:
                warnings.warn(f"match: {name}: {err}. The orientation term is dropped (w_orient = 0); pass "
                              "weights=(1.0, 1e-2, 1e-1, 0.0) to silence this", MeshWarning, stacklevel=2)
                weights = weights[:3] + (0.0,)
                break
    if engine == "auto":
        engine = "numpy" if jax.default_backend() == "cpu" and solver == "closed_form" else "jax"
    if engine not in ("jax", "numpy"):
        raise ValueError(f"unknown engine {engine!r}; expected 'auto', 'jax' or 'numpy'")
    if engine == "numpy" and solver != "closed_form":
        raise ValueError(f"engine='numpy' solves the energy in closed form only; use engine='jax' for "
                         f"solver={solver!r}")
    static = {"k_spec": k_spec, "k": k, "k_descr": k_descr, "kind": descriptor, "n_descr": n_descr,
              "step": subsample_step, "orient": bool(weights[3]), "normalize": area_normalize}
    ops = [_host_operators(mesh, laplacian_kind, mollify_factor) for mesh in (mesh1, mesh2)]
    soups = [oriented_point_cloud_triangles(mesh.points, mesh.triangles) if isinstance(mesh, PointCloud)
             and weights[3] > 0 else None for mesh in (mesh1, mesh2)]
    if engine == "numpy":
        return _match_numpy(mesh1, mesh2, lm, ops, soups, weights, refine, k_final, oversample, lowpass, nn_dtype,
                            verbose, t0, **static)
    prepare, fit_stage, refine_stage = _programs(jax.default_backend())
    lms = [None if lm is None else jnp.asarray(lm[:, i]) for i in range(2)]
    present = tuple(w > 0 for w in weights)
    fit_static = {"k": k, "present": present, "nn_dtype": nn_dtype}
    ref_static = {"refine": refine, "k_final": k_final if refine == "zoomout" else k, "oversample": oversample,
                  "nn_dtype": nn_dtype, "lowpass": lowpass if refine == "zoomout" else 0.0}
    soups = [None if s is None else jnp.asarray(s) for s in soups]
    prep1 = jax.block_until_ready(prepare(mesh1, lms[0], ops[0], soups[0], **static))
    prep2 = jax.block_until_ready(prepare(mesh2, lms[1], ops[1], soups[1], **static))
    (mesh1, M1, ev1, U1, d1, A, X1, G1), (mesh2, M2, ev2, U2, d2, B, X2, G2) = prep1, prep2
    timings["preprocess"] = time.perf_counter() - t0
    if solver == "closed_form":
        C, p2p_fit, w = jax.block_until_ready(
            fit_stage(prep1, prep2, jnp.asarray(weights, ev1.dtype), **fit_static))
    else:  # L-BFGS from the map of the constant functions (sign of the bases' first columns, sqrt of the areas)
        data = FmapData(A, B, laplacian_mask(ev1[:k], ev2[:k], "resolvent"), X1, X2, G1, G2)
        w = effective_weights(data, *weights)
        sign = jnp.sign(U1[0, 0] * U2[0, 0])
        C0 = jnp.zeros((k, k), A.dtype).at[0, 0].set(sign * jnp.sqrt(jnp.sum(M2.diag) / jnp.sum(M1.diag)))
        C = fit_fmap(data, w, C0=C0)
        p2p_fit = jax.block_until_ready(fmap_to_p2p(C, U1, U2, score_dtype=nn_dtype))
    w = {name: float(w[name]) for name in _WEIGHT_NAMES if name in w}  # in the order of the weights argument
    timings["fit"] = time.perf_counter() - t0 - timings["preprocess"]
    if refine is None:
        Cr, p2p = C, p2p_fit
    else:
        Cr, p2p = refine_stage(C, U1, U2, M2, ev2, **ref_static)
    p2p.block_until_ready()
    timings["refine"] = time.perf_counter() - t0 - sum(timings.values())
    return _result(Cr, p2p, C, p2p_fit, ev1, U1, ev2, U2, d1, d2, w, timings, t0=t0, verbose=verbose)


def _result(*fields, t0: float, verbose: bool) -> MatchResult:
    timings = fields[-1]
    timings["total"] = time.perf_counter() - t0
    if verbose:
        print(" ".join(f"{key} {val:.2f} s" for key, val in timings.items()))
    return MatchResult(*fields)


def _scipy_operators(ops):
    """Precomputed ``(C, M)`` as the NumPy engine's (SciPy CSR stiffness, lumped mass vector) in float64."""
    if ops is None:
        return None
    C, M = ops
    if M.offdiag.size and bool(jnp.any(M.offdiag != 0)):
        raise ValueError("the NumPy engine of match needs a lumped (diagonal) mass")
    return C.to_scipy().astype(np.float64).tocsr(), np.asarray(M.diag, np.float64)


def _match_numpy(mesh1, mesh2, lm, ops, soups, weights, refine, k_final, oversample, lowpass, nn_dtype, verbose, t0,
                 **static):
    """``match`` by the NumPy engine (arguments checked by ``match``); arrays returned as JAX arrays of the
    meshes' dtype."""
    timings: dict[str, float] = {}
    side1 = _numpy.prepare(mesh1, None if lm is None else lm[:, 0], operators=_scipy_operators(ops[0]),
                           soup_faces=soups[0], **static)
    side2 = _numpy.prepare(mesh2, None if lm is None else lm[:, 1], operators=_scipy_operators(ops[1]),
                           soup_faces=soups[1], **static)
    timings["preprocess"] = time.perf_counter() - t0
    nn = None if nn_dtype is None else np.dtype(nn_dtype)
    C, p2p_fit, w = _numpy.fit(side1, side2, weights, static["k"], nn)
    timings["fit"] = time.perf_counter() - t0 - timings["preprocess"]
    if refine == "zoomout":
        Cr, p2p = _numpy.zoomout(C, side1, side2, k_final, oversample, lowpass, nn)
    elif refine == "icp":
        Cr, p2p = _numpy.icp(C, side1, side2, oversample, nn)
    else:
        Cr, p2p = C, p2p_fit
    timings["refine"] = time.perf_counter() - t0 - sum(timings.values())
    d1, d2 = (m.points.dtype if isinstance(m, PointCloud) else m.vertices.dtype for m in (mesh1, mesh2))
    dmap = jnp.result_type(d1, d2)
    arrays = ((Cr, dmap), (p2p, jnp.int32), (C, dmap), (p2p_fit, jnp.int32), (side1.evals, d1), (side1.evecs, d1),
              (side2.evals, d2), (side2.evecs, d2), (side1.descr, d1), (side2.descr, d2))
    return _result(*(jnp.asarray(x, dt) for x, dt in arrays), w, timings, t0=t0, verbose=verbose)
