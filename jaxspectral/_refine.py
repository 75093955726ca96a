"""Map refinement: ICP on spectral embeddings and ZoomOut (Melzi et al. 2019), as single compiled loops.

ZoomOut grows the map from (k, k) to (k_end, k_end); to compile one loop for all sizes the map is kept padded
to its final size with zeros outside the current block, which leaves the nearest-neighbour search unchanged
(padded coordinates are zero on both sides).
"""

from __future__ import annotations

from functools import partial
from types import ModuleType
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._conversions import fmap_to_p2p, nearest_neighbors
from ._sparse import SymmetricSparse

__all__ = ["icp_refine", "zoomout", "zoomout_k2", "zoomout_lowpass_weights"]


def _orthogonalize(C: Array) -> Array:
    U, _, Vt = jnp.linalg.svd(C, full_matrices=False)
    return U @ Vt


@partial(jax.jit, static_argnames=("n_iter", "adjoint", "oversample", "nn_dtype"))
def icp_refine(
    fmap_12: Float[Array, "k2 k1"],
    evecs1: Float[Array, "n1 K1"],
    evecs2: Float[Array, "n2 K2"],
    mass2: SymmetricSparse,
    n_iter: int = 10,
    adjoint: bool = False,
    oversample: float = 1.0,
    nn_dtype: Any = None,
) -> tuple[Float[Array, "k2o k1"], Int[Array, " n2"]]:
    """Iterative closest point on the spectral embeddings (Ovsjanikov et al. 2012): alternate the p2p map by
    nearest neighbours and the closest orthogonal functional map (SVD of its projection).

    ``oversample`` > 1 refines a ``(round(oversample k1), k1)`` semi-orthogonal map instead (a square input is
    padded with zero rows), for the reason given in :func:`zoomout`. Measured on cat -> lion (5 landmarks, map
    fitted by :func:`jaxspectral.match`, 10 iterations): error 24.6 with oversample 1.0, 19.7 with 1.2.
    ``nn_dtype`` as in :func:`zoomout`.

    Returns
    -------
    fmap_12 : (k2o, k1) refined map (orthonormal columns), ``k2o = max(k2, zoomout_k2(k1, oversample))``;
    p2p_21 : (n2,) the last point-to-point map.
    """
    k2, k1 = fmap_12.shape
    k2o = max(k2, zoomout_k2(k1, oversample))
    if evecs1.shape[1] < k1 or evecs2.shape[1] < k2o:
        raise ValueError(f"icp_refine of a ({k2o}, {k1}) map needs {k1} and {k2o} basis vectors; got "
                         f"{evecs1.shape[1]}, {evecs2.shape[1]}")
    P1, P2 = evecs1[:, :k1], evecs2[:, :k2o]
    C0 = jnp.zeros((k2o, k1), fmap_12.dtype).at[:k2].set(fmap_12)

    def p2p(C):
        return fmap_to_p2p(C, P1, P2, adjoint=adjoint, score_dtype=nn_dtype)

    def body(_, C):
        return _orthogonalize(P2.T @ (mass2 @ P1[p2p(C)])).astype(C.dtype)

    C = jax.lax.fori_loop(0, n_iter, body, C0)
    return C, p2p(C)


def zoomout_k2(k1: int, oversample: float) -> int:
    """Mesh-2 basis size used by :func:`zoomout` for ``k1`` mesh-1 functions: ``round(oversample * k1)``."""
    return max(k1, int(round(oversample * k1)))


def zoomout_lowpass_weights(
    evals2: Float[Array, " K2"], k: int, k_end: int, oversample: float = 1.0, lowpass: float = 1.0
) -> Float[Array, " k2_end"]:
    """ZoomOut coordinate weights (``column_weights`` of :func:`zoomout`) that damp the frequencies above a
    starting map's size: ``(lambda2_r / max(lambda2_j, lambda2_r)) ** lowpass`` for ``j < k2_end =
    zoomout_k2(k_end, oversample)``, with ``r = zoomout_k2(k, oversample)`` and ``k`` the starting map's size.

    Weights are 1 up to mesh-2 index ``r`` (the functions the first oversampled ZoomOut step uses, and the next) and
    decay as ``lambda^-lowpass`` above, so the nearest-neighbour search trusts the frequencies that only ZoomOut
    matched less. On a non-isometric pair this keeps the error from growing with ``k_end`` up to ~2-3 times ``k``
    (cat -> lion, k = 35, ``lowpass = 1``: 19.9 at k_end = 50, 19.8 at 100, 28.0 at 200; unweighted 19.8, 21.1, 33.3;
    ``benchmarks/RESULTS.md``). ``evals2`` (ascending, at least ``k2_end`` of them) are mesh 2's eigenvalues; if
    ``lambda2_r <= 0`` (a mesh with more than ``r`` components) the weights are all 1.
    """
    lowpass = check_lowpass(lowpass)
    if k > k_end:
        raise ValueError(f"the starting map's size k = {k} exceeds k_end = {k_end}")
    k2, k2_end = zoomout_k2(k, oversample), zoomout_k2(k_end, oversample)
    if evals2.shape[0] < k2_end:
        raise ValueError(f"zoomout_lowpass_weights needs {k2_end} eigenvalues of mesh 2; got {evals2.shape[0]}")
    return _lowpass_ratio(evals2, k2, k2_end, lowpass)


def _lowpass_ratio(evals2: Array, k2: int, k2_end: int, lowpass: float, xp: ModuleType = jnp) -> Array:
    """The weights of :func:`zoomout_lowpass_weights` after its checks; ``xp``: ``jax.numpy`` or ``numpy``."""
    ref = evals2[min(k2, k2_end - 1)]  # k == k_end: all weights 1
    ratio = xp.where(ref > 0, ref / xp.maximum(evals2[:k2_end], ref), 1.0)
    return ratio**lowpass


def check_lowpass(lowpass: Any) -> float:
    """``lowpass`` as a float, or a ValueError unless it is a finite non-negative number (0: no damping)."""
    if isinstance(lowpass, bool) or not (isinstance(lowpass, int | float | np.number) and 0 <= lowpass < np.inf):
        raise ValueError(f"lowpass must be a finite non-negative number (0: plain ZoomOut); got {lowpass!r}")
    return float(lowpass)


@partial(jax.jit, static_argnames=("k_end", "step", "adjoint", "oversample", "nn_dtype"))
def zoomout(
    fmap_12: Float[Array, "k2 k1"],
    evecs1: Float[Array, "n1 K1"],
    evecs2: Float[Array, "n2 K2"],
    mass2: SymmetricSparse,
    k_end: int,
    step: int = 1,
    adjoint: bool = False,
    column_weights: Float[Array, " k2_end"] | None = None,
    oversample: float = 1.0,
    nn_dtype: Any = None,
) -> tuple[Float[Array, "k2_end k_end"], Int[Array, " n2"]]:
    """ZoomOut (Melzi et al. 2019): from a map on ``k1`` functions, repeat ``p2p <- NN(Phi1 C^T, Phi2)`` and
    ``C <- Phi2^T M2 Phi1[p2p]`` while growing the size by ``step`` up to ``k_end`` (``(k_end - k1) / step``
    iterations).

    ``oversample`` > 1 gives mesh 2 more basis functions than mesh 1 at every size: ``k2 = round(oversample k1)``
    (:func:`zoomout_k2`), so the map is (k2, k1). On non-isometric pairs the top mesh-1 eigenfunctions need
    mesh-2 eigenfunctions above index k1 (eigenvalue orders differ between the shapes); truncating them to k1 is
    what makes plain ZoomOut (``oversample = 1``) degrade as k grows. Measured on cat -> lion (5 landmarks,
    ``benchmarks/RESULTS.md``): oversample 1.0 gives error 21.2 at k = 50 and 25.0 at 100; 1.2 gives 19.9 and 21.1.
    A square starting map is padded with zero rows. ``adjoint`` matches ``Phi2 C`` against ``Phi1`` instead
    (see :func:`jaxspectral.fmap_to_p2p`; square maps).
    ``column_weights`` (k2_end,) scales the embedding coordinates of the nearest-neighbour search (default 1).
    ``nn_dtype``: precision of the nearest-neighbour scores (:func:`jaxspectral.nearest_neighbors`; ``float32``
    halves their time, which is most of ZoomOut's).

    Returns
    -------
    fmap_12 : (k2_end, k_end) with ``k2_end = zoomout_k2(k_end, oversample)``; p2p_21 : (n2,) the point-to-point
    map of the final map.
    """
    k2, k1 = fmap_12.shape
    if (k_end - k1) % step or k_end < k1:
        raise ValueError(f"k_end - k ({k_end} - {k1}) must be a non-negative multiple of step = {step}")
    if k2 > zoomout_k2(k1, oversample) or (oversample == 1.0 and k2 != k1):
        raise ValueError(f"zoomout with oversample = {oversample} expects a (k2, {k1}) map with k2 <= "
                         f"{zoomout_k2(k1, oversample)} (a square one is padded with zero rows); got {fmap_12.shape}")
    if adjoint and oversample != 1.0:
        raise ValueError("adjoint zoomout needs square maps (oversample = 1)")
    k2_end = zoomout_k2(k_end, oversample)
    if evecs1.shape[1] < k_end or evecs2.shape[1] < k2_end:
        raise ValueError(f"zoomout to ({k2_end}, {k_end}) needs {k_end} and {k2_end} basis vectors; got "
                         f"{evecs1.shape[1]}, {evecs2.shape[1]}")
    P1, P2 = evecs1[:, :k_end], evecs2[:, :k2_end]
    C = jnp.zeros((k2_end, k_end), fmap_12.dtype).at[:k2, :k1].set(fmap_12)
    idx1, idx2 = jnp.arange(k_end), jnp.arange(k2_end)
    wts = jnp.ones(k2_end, P1.dtype) if column_weights is None else column_weights
    sizes = jnp.asarray([zoomout_k2(k, oversample) for k in range(k_end + 1)])

    def p2p(C, k_cur):
        # rows of C beyond the current k2 are zero: those coordinates of Phi1 C^T vanish and Phi2's add a
        # constant per query, so the padded search equals the unpadded one. Adjoint: the columns of Phi2 C beyond
        # the current k are zero, so Phi1's columns beyond k are masked too (they would shift every score)
        if adjoint:
            keep = (idx1 < k_cur).astype(P1.dtype)
            return nearest_neighbors(P1 * (wts * keep)[None, :], (P2 @ C) * wts[None, :], score_dtype=nn_dtype)
        return nearest_neighbors((P1 @ C.T) * wts[None, :], P2 * wts[None, :], score_dtype=nn_dtype)

    def body(i, C):
        k_new = k1 + (i + 1) * step
        keep1 = (idx1 < k_new).astype(C.dtype)
        keep2 = (idx2 < sizes[k_new]).astype(C.dtype)
        Cn = P2.T @ (mass2 @ P1[p2p(C, k_new - step)])
        return Cn * keep2[:, None] * keep1[None, :]

    C = jax.lax.fori_loop(0, (k_end - k1) // step, body, C)
    return C, p2p(C, k_end)
