"""Map refinement: ICP on spectral embeddings and ZoomOut (Melzi et al. 2019), as single compiled loops.

ZoomOut grows the map from (k, k) to (k_end, k_end); to compile one loop for all sizes the map is kept padded
to its final size with zeros outside the current block, which leaves the nearest-neighbour search unchanged
(padded coordinates are zero on both sides).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._conversions import nearest_neighbors
from ._sparse import SymmetricSparse

__all__ = ["icp_refine", "zoomout"]


def _orthogonalize(C: Array) -> Array:
    U, _, Vt = jnp.linalg.svd(C, full_matrices=False)
    return U @ Vt


@partial(jax.jit, static_argnames=("n_iter", "adjoint"))
def icp_refine(
    fmap_12: Float[Array, "k2 k1"],
    evecs1: Float[Array, "n1 K1"],
    evecs2: Float[Array, "n2 K2"],
    mass2: SymmetricSparse,
    n_iter: int = 10,
    adjoint: bool = False,
) -> tuple[Float[Array, "k2 k1"], Int[Array, " n2"]]:
    """Iterative closest point on the spectral embeddings (Ovsjanikov et al. 2012): alternate the p2p map by
    nearest neighbours and the closest orthogonal functional map (SVD of its projection).

    Returns
    -------
    fmap_12 : (k2, k1) refined map (orthogonal); p2p_21 : (n2,) the last point-to-point map.
    """
    k2, k1 = fmap_12.shape
    P1, P2 = evecs1[:, :k1], evecs2[:, :k2]

    def p2p(C):
        return nearest_neighbors(P1 @ C.T, P2) if not adjoint else nearest_neighbors(P1, P2 @ C)

    def body(_, C):
        return _orthogonalize(P2.T @ (mass2 @ P1[p2p(C)]))

    C = jax.lax.fori_loop(0, n_iter, body, fmap_12)
    return C, p2p(C)


@partial(jax.jit, static_argnames=("k_end", "step", "adjoint"))
def zoomout(
    fmap_12: Float[Array, "k k"],
    evecs1: Float[Array, "n1 K1"],
    evecs2: Float[Array, "n2 K2"],
    mass2: SymmetricSparse,
    k_end: int,
    step: int = 1,
    adjoint: bool = False,
    column_weights: Float[Array, " k_end"] | None = None,
) -> tuple[Float[Array, "k_end k_end"], Int[Array, " n2"]]:
    """ZoomOut: from a (k, k) map, repeat ``p2p <- NN(Phi1 C^T, Phi2)`` and ``C <- Phi2^T M2 Phi1[p2p]`` while
    growing the size by ``step`` up to ``k_end`` (``(k_end - k) / step`` iterations). ``adjoint`` matches
    ``Phi2 C`` against ``Phi1`` instead (see :func:`jaxspectral.fmap_to_p2p`). ``column_weights`` (k_end,)
    scales the embedding coordinates of the nearest-neighbour search (default all 1: plain ZoomOut).

    Returns
    -------
    fmap_12 : (k_end, k_end); p2p_21 : (n2,) the point-to-point map of the final map.
    """
    k2, k1 = fmap_12.shape
    if k1 != k2:
        raise ValueError(f"zoomout expects a square map, got {fmap_12.shape}")
    if (k_end - k1) % step or k_end < k1:
        raise ValueError(f"k_end - k ({k_end} - {k1}) must be a non-negative multiple of step = {step}")
    if evecs1.shape[1] < k_end or evecs2.shape[1] < k_end:
        raise ValueError(f"zoomout to {k_end} needs {k_end} basis vectors; got {evecs1.shape[1]}, {evecs2.shape[1]}")
    P1, P2 = evecs1[:, :k_end], evecs2[:, :k_end]
    C = jnp.zeros((k_end, k_end), fmap_12.dtype).at[:k1, :k1].set(fmap_12)
    idx = jnp.arange(k_end)
    wts = jnp.ones(k_end, P1.dtype) if column_weights is None else column_weights

    def p2p(C):
        if adjoint:
            return nearest_neighbors(P1 * wts[None, :], (P2 @ C) * wts[None, :])
        return nearest_neighbors((P1 @ C.T) * wts[None, :], P2 * wts[None, :])

    def body(i, C):
        k_new = k1 + (i + 1) * step
        keep = (idx < k_new).astype(C.dtype)
        Cn = P2.T @ (mass2 @ P1[p2p(C)])
        return Cn * keep[:, None] * keep[None, :]

    C = jax.lax.fori_loop(0, (k_end - k1) // step, body, C)
    return C, p2p(C)
