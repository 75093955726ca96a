"""Conversions between functional maps and point-to-point maps.

Conventions: ``fmap_12`` (k2, k1) maps coefficients on mesh 1 to mesh 2; ``p2p_21`` (n2,) int gives, for every
vertex of mesh 2, its vertex on mesh 1 (pyFM's convention). Nearest neighbours are found by blocked brute
force in JAX (``||a||^2 - 2 a.b + ||b||^2`` with a matrix product per block), which runs on any device and,
for the spectral dimensions used here (k >= 20), beats a KD-tree on the CPU as well.
"""

from __future__ import annotations

from functools import cache, partial
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._sparse import SymmetricSparse

__all__ = ["nearest_neighbors", "fmap_to_p2p", "p2p_to_fmap", "soft_p2p"]


def _default_block(n1: int) -> int:
    # about 4M scores per block (32 MB in float64): measured fastest on a 2-core CPU (cat 7207 x lion 5000 in 50
    # dimensions: 0.14 s with 512-row blocks against 0.20 s with 2048), where the score matrix, not the
    # product, bounds the time
    return int(min(2048, max(32, 2 ** int(np.log2(max(2**22 // max(n1, 1), 1))))))


def nearest_neighbors(
    points: Float[Array, "n1 d"],
    queries: Float[Array, "n2 d"],
    block: int | None = None,
    method: Literal["auto", "jax", "host"] = "auto",
    score_dtype: Any = None,
) -> Int[Array, " n2"]:
    """Index in ``points`` of the nearest neighbour of every row of ``queries`` (Euclidean), shape (n2,).

    Brute force on ``||p||^2 - 2 q.p`` scores, queries in blocks of ``block`` rows (memory O(block * n1); the
    default block holds about 4M scores). ``method="jax"``: ``lax.map`` over blocks, on any device.
    ``"host"``: the same blocks with NumPy's BLAS through a host callback (works under ``jit``; scores as one
    product of ``[q, 1]`` with ``[-2 p, ||p||^2]``), 1.7x faster on a 2-core CPU (cat 7207 x lion 5000 points in 60
    dimensions: 0.072 s against 0.126 s, same indices).
    ``"auto"``: host on the CPU backend, JAX elsewhere. Ties resolve to the lowest index in both.
    ``score_dtype`` (default: the inputs' dtype) is the precision of the scores: ``float32`` nearly halves the time
    of float64 inputs (cat x lion, 60 dimensions, host: 0.040 s against 0.072 s) and only reorders neighbours whose
    distances agree to ~1e-7 relative (ZoomOut on cat -> lion: error x1000 19.79 / 21.14 at k = 50 / 100 with
    float32 scores against 19.79 / 21.13 exact).
    """
    if jnp.ndim(points) != 2 or jnp.ndim(queries) != 2 or points.shape[1] != queries.shape[1]:
        raise ValueError(f"points (n1, d) and queries (n2, d) must be 2-D with the same d; got {jnp.shape(points)} "
                         f"and {jnp.shape(queries)}")
    if points.shape[0] == 0:
        raise ValueError("points is empty: no nearest neighbour to find")
    # the indices are piecewise constant in the inputs: no derivative flows (and the host callback has no JVP)
    points, queries = jax.lax.stop_gradient(points), jax.lax.stop_gradient(queries)
    if score_dtype is not None:
        points, queries = points.astype(score_dtype), queries.astype(score_dtype)
    if method == "auto":
        method = "host" if jax.default_backend() == "cpu" else "jax"
    block = _default_block(points.shape[0]) if block is None else int(block)
    if method == "jax":
        return _nearest_neighbors(points, queries, block)
    if method != "host":
        raise ValueError(f"unknown method {method!r}; expected 'auto', 'jax' or 'host'")
    out = jax.ShapeDtypeStruct(queries.shape[:1], jnp.int32)
    return jax.pure_callback(_host_nn_fn(block), out, points, queries, vmap_method="sequential")


@cache
def _host_nn_fn(block: int):
    """One callable per block size: a new ``partial`` per call would make every eager call recompile."""
    return partial(_host_nearest_neighbors, block=block)


def _host_nearest_neighbors(points, queries, block: int) -> np.ndarray:
    P, Q = np.asarray(points), np.asarray(queries)
    # scores ||p||^2 - 2 q.p as one matrix product of [q, 1] with [-2 p, ||p||^2]: no passes over the score block
    # besides the argmin (cat x lion in 60 dimensions, float32: 39 ms against 57 ms for product, scale and add)
    Pa = np.concatenate([-2.0 * P, np.einsum("ij,ij->i", P, P)[:, None]], axis=1).T.copy()
    Qa = np.concatenate([Q, np.ones((Q.shape[0], 1), Q.dtype)], axis=1)
    out = np.empty(Q.shape[0], np.int32)
    for start in range(0, Q.shape[0], block):
        out[start : start + block] = np.argmin(Qa[start : start + block] @ Pa, axis=1)
    return out


@partial(jax.jit, static_argnames=("block",))
def _nearest_neighbors(points: Array, queries: Array, block: int) -> Array:
    n2 = queries.shape[0]
    pad = (-n2) % block
    d = queries.shape[1]
    q = jnp.concatenate([queries, jnp.zeros((pad, d), queries.dtype)]).reshape(-1, block, d)
    p_sq = jnp.sum(points**2, axis=1)

    def one(qb):
        return jnp.argmin(p_sq[None, :] - 2.0 * qb @ points.T, axis=1)  # ||q||^2 is constant per row

    return jax.lax.map(one, q).reshape(-1)[:n2].astype(jnp.int32)


def fmap_to_p2p(
    fmap_12: Float[Array, "k2 k1"],
    evecs1: Float[Array, "n1 K1"],
    evecs2: Float[Array, "n2 K2"],
    adjoint: bool = False,
    score_dtype: Any = None,
) -> Int[Array, " n2"]:
    """Point-to-point map ``p2p_21`` from a functional map by nearest neighbours in the spectral embedding.

    Vertex ``y`` of mesh 2 goes to the vertex ``x`` of mesh 1 minimising ``||Phi2[y] - C Phi1[x]||`` (default:
    rows ``Phi1 C^T`` against ``Phi2``), or with ``adjoint=True`` ``||Phi2[y] C - Phi1[x]||`` (the adjoint
    transports the diracs of mesh 2 instead). Only the first ``k1``, ``k2`` columns of the bases are used.
    ``score_dtype``: see :func:`nearest_neighbors`.
    """
    k2, k1 = fmap_12.shape
    if evecs1.shape[1] < k1 or evecs2.shape[1] < k2:
        raise ValueError(f"fmap of shape {fmap_12.shape} needs at least ({k1}, {k2}) basis vectors; got "
                         f"{evecs1.shape[1]} and {evecs2.shape[1]}")
    if adjoint:
        return nearest_neighbors(evecs1[:, :k1], evecs2[:, :k2] @ fmap_12, score_dtype=score_dtype)
    return nearest_neighbors(evecs1[:, :k1] @ fmap_12.T, evecs2[:, :k2], score_dtype=score_dtype)


def p2p_to_fmap(
    p2p_21: Int[Array, " n2"],
    evecs1: Float[Array, "n1 k1"],
    evecs2: Float[Array, "n2 k2"],
    mass2: SymmetricSparse | None = None,
) -> Float[Array, "k2 k1"]:
    """Functional map of a point-to-point map: the pulled-back basis ``Phi1[p2p_21]`` expressed in ``Phi2``.

    With ``mass2`` the projection ``Phi2^T M2 Phi1[p2p_21]`` (exact for M2-orthonormal ``Phi2``); without it a
    least-squares fit ``argmin ||Phi2 C - Phi1[p2p_21]||`` (for subsampled or non-orthonormal bases).
    """
    if not isinstance(p2p_21, jax.core.Tracer):
        idx = np.asarray(p2p_21)
        if idx.ndim != 1 or idx.shape[0] != evecs2.shape[0]:
            raise ValueError(f"p2p_21 must have one entry per mesh-2 vertex ({evecs2.shape[0]},); got {idx.shape}")
        bad = np.flatnonzero((idx < 0) | (idx >= evecs1.shape[0]))
        if bad.size:
            raise ValueError(f"p2p_21[{bad[0]}] = {idx[bad[0]]} is out of range for mesh 1 ({evecs1.shape[0]} "
                             "vertices)")
    pulled = evecs1[p2p_21]
    if mass2 is not None:
        return evecs2.T @ (mass2 @ pulled)
    return jnp.linalg.lstsq(evecs2, pulled)[0]


@jax.jit
def soft_p2p(
    fmap_12: Float[Array, "k2 k1"], evecs1: Float[Array, "n1 K1"], evecs2: Float[Array, "n2 K2"], temperature=1e-2
) -> Float[Array, "n2 n1"]:
    """Differentiable soft correspondence: row ``y`` is ``softmax_x(-||Phi2[y] - C Phi1[x]||^2 / temperature)``.

    Dense (n2, n1): for small meshes or subsampled vertices. ``soft_p2p @ f1`` transfers a function to mesh 2.
    """
    k2, k1 = fmap_12.shape
    emb1 = evecs1[:, :k1] @ fmap_12.T
    emb2 = evecs2[:, :k2]
    d2 = jnp.sum(emb2**2, 1)[:, None] - 2 * emb2 @ emb1.T + jnp.sum(emb1**2, 1)[None, :]
    return jax.nn.softmax(-d2 / temperature, axis=1)
