"""The reverse-mode rule shared by every eigensolver: cotangents of ``C phi = lambda M phi`` on the sparse pattern.

The forward solve (dense ``eigh``, SciPy shift-invert through a host callback, LOBPCG in a ``while_loop``) is
never differentiated. Its results are attached to the matrices by :func:`attach_vjp`, an identity on
``(evals, evecs)`` whose custom VJP maps ``(lam_bar, Phi_bar)`` to cotangents of the matrix values.

Derivation (``../shared/notes/eigen-vjp.md``, checked against central differences): with
``Phi^T M Phi = I`` and ``g_i = (dC - lambda_i dM) phi_i``,

1. eigenvalues: ``Cbar += sum_i lam_bar_i phi_i phi_i^T``, ``Mbar -= sum_i lam_bar_i lambda_i phi_i phi_i^T``;
2. in-subspace, ``F_ij = 1 / (lambda_i - lambda_j)`` (0 on the diagonal and for pairs closer than the gap),
   ``K_ij = F_ij <phi_bar_i, phi_j>``:
   ``Cbar += sum_ij K_ij phi_j phi_i^T``, ``Mbar -= sum_ij K_ij lambda_i phi_j phi_i^T``;
3. normalisation: ``Mbar -= 1/2 sum_i <phi_bar_i, phi_i> phi_i phi_i^T``, extended to pairs ``(i, j)`` of one
   cluster (``Mbar -= 1/2 sum_{i ~ j} <phi_bar_i, phi_j> phi_j phi_i^T``): within a repeated eigenvalue the
   in-subspace coefficients are not fixed by the eigen-equation, and keeping the cluster M-orthonormal sets
   their symmetric part to ``-1/2 phi_j^T dM phi_i`` (the antisymmetric part is a gauge);
4. out-of-subspace (``vjp="exact"``): ``w_i`` in ``V = {w : Phi^T M w = 0}`` solves
   ``(C - lambda_i M) w_i = -(I - M Phi Phi^T) phi_bar_i``; ``Cbar += sum_i w_i phi_i^T``,
   ``Mbar -= sum_i lambda_i w_i phi_i^T``. On ``V`` the operator is positive definite while
   ``lambda_i < lambda_{k+1}``, so a projected, preconditioned CG (batched over the k columns) solves it.

Every outer-product sum is symmetrised and evaluated only on the pattern: entry ``(p, q)`` of ``U V^T`` is
``sum_c U[p, c] V[q, c]``, an O(nnz k) gather. For a diagonal (lumped) mass only the diagonal is formed.

Gap rule: pairs with ``|lambda_i - lambda_j| <= gap * max_i |lambda_i|`` form a cluster: ``F_ij = 0`` and the
normalisation term covers the pair. This is exact for losses that depend on each whole cluster only through
its eigenvalue sum and its spectral projector with a cluster-wide weight (``sum_c g_c sum_{i in c} phi_i^T W
phi_i``, eigenvalue sums over whole clusters). A loss whose eigenvalue weights vary inside an exactly repeated
eigenvalue (``sum_i f(lambda_i) phi_i^T W phi_i`` with non-constant ``f``, or the 1/i weights) also depends on
how a perturbation splits the cluster; that term (``f'(lambda) sum_{ij} (phi_i^T W phi_j)(phi_j^T dA phi_i)``)
cannot be recovered from the cotangents ``(lam_bar, phi_bar)`` and is omitted: the rule then returns the
derivative with the cluster's splitting restricted to the current basis (for the 1/i weights the derivative
does not exist at all). Away from exact repetition (gaps above the threshold) the rule is the exact one.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._sparse import SymmetricSparse

__all__ = ["attach_vjp", "pattern_outer", "projected_cg"]


def pattern_outer(A: SymmetricSparse, U: Float[Array, "n c"], V: Float[Array, "n c"]) -> SymmetricSparse:
    """Cotangent on ``A``'s pattern of the dense cotangent ``(U V^T + V U^T) / 2``.

    Returns a :class:`SymmetricSparse` with ``diag[p] = sum_c U[p, c] V[p, c]`` and
    ``offdiag[e] = sum_c U[i, c] V[j, c] + U[j, c] V[i, c]`` for ``e = (i, j)`` (the cotangent of an off-diagonal
    value counts both mirror entries).
    """
    diag = jnp.sum(U * V, axis=1)
    if A.pattern.is_diagonal:
        off = jnp.zeros(0, diag.dtype)
    else:
        r, c = A.pattern.rows, A.pattern.cols
        off = jnp.sum(U[r] * V[c] + U[c] * V[r], axis=1)
    return SymmetricSparse(A.pattern, diag, off)


def projected_cg(
    C: SymmetricSparse,
    M: SymmetricSparse,
    evals: Float[Array, " k"],
    evecs: Float[Array, "n k"],
    rhs: Float[Array, "n k"],
    preconditioner: Callable[[Array], Array] | None,
    tol: float,
    maxiter: int,
) -> tuple[Float[Array, "n k"], Array, Array]:
    """Solve ``(C - evals[i] M) w_i = rhs_i`` for all i at once on ``V = {w : evecs^T M w = 0}``.

    ``rhs`` must satisfy ``evecs^T rhs = 0``. Preconditioned CG with the projection ``I - evecs evecs^T M``
    applied to the preconditioned residual; each column stops when its residual falls below ``tol`` times its
    right-hand side norm.

    Returns
    -------
    w : (n, k) solutions; iterations : int; converged : bool (k,).
    """

    def proj(x):
        return x - evecs @ (evecs.T @ (M @ x))

    def op(x):
        return C @ x - (M @ x) * evals[None, :]

    def prec(r):
        return proj(r if preconditioner is None else preconditioner(r))

    bnorm = jnp.linalg.norm(rhs, axis=0)
    thresh = tol * jnp.where(bnorm > 0, bnorm, 1.0)
    w = jnp.zeros_like(rhs)
    r = rhs
    z = prec(r)
    p = z
    rz = jnp.sum(r * z, axis=0)

    def cond(state):
        _, r, _, _, _, it = state
        return (it < maxiter) & jnp.any(jnp.linalg.norm(r, axis=0) > thresh)

    def body(state):
        w, r, p, z, rz, it = state
        active = jnp.linalg.norm(r, axis=0) > thresh
        ap = op(p)
        pap = jnp.sum(p * ap, axis=0)
        alpha = jnp.where(active & (pap > 0), rz / jnp.where(pap > 0, pap, 1.0), 0.0)
        w = w + p * alpha[None, :]
        r = r - ap * alpha[None, :]
        z = prec(r)
        rz_new = jnp.sum(r * z, axis=0)
        beta = jnp.where(active & (rz != 0), rz_new / jnp.where(rz != 0, rz, 1.0), 0.0)
        p = z + p * beta[None, :]
        return w, r, p, z, rz_new, it + 1

    w, r, _, _, _, it = jax.lax.while_loop(cond, body, (w, r, p, z, rz, jnp.asarray(0)))
    return proj(w), it, jnp.linalg.norm(r, axis=0) <= thresh


def _zero_cotangent(x: Any) -> Any:
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.zeros_like(x)
    return np.zeros(x.shape, dtype=jax.dtypes.float0)


def _gap_matrix(evals: Array, gap: float) -> tuple[Array, Array]:
    """``F_ij = 1 / (lambda_i - lambda_j)`` outside clusters (0 inside) and the cluster mask (diagonal included)."""
    d = evals[:, None] - evals[None, :]  # d_ij = lambda_i - lambda_j
    scale = jnp.max(jnp.abs(evals))
    close = jnp.abs(d) <= gap * jnp.where(scale > 0, scale, 1.0)
    return jnp.where(close, 0.0, 1.0 / jnp.where(close, 1.0, d)), close.astype(evals.dtype)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _attach(config, C, M, evals, evecs, aux):
    return evals, evecs


def _attach_fwd(config, C, M, evals, evecs, aux):
    return (evals, evecs), (C, M, evals, evecs, aux)


def _attach_bwd(config, res, cts):
    mode, gap, cg_tol, cg_maxiter, precond_fn = config
    C, M, evals, evecs, aux = res
    lam_bar, phi_bar = cts
    lam_bar = jnp.zeros_like(evals) if lam_bar is None else lam_bar
    phi_bar = jnp.zeros_like(evecs) if phi_bar is None else phi_bar

    # 1 + 2 + 3: U_c (left factors) for C and M, all paired with right factors phi_i.
    F, close = _gap_matrix(evals, gap)
    G = phi_bar.T @ evecs  # G_ij = <phi_bar_i, phi_j>
    left_c = evecs @ (F * G).T  # column i: sum_j K_ij phi_j with K = F * G
    left_c = left_c + evecs * lam_bar[None, :]
    # normalisation, extended to each cluster: keeping Phi_c^T M Phi_c = I fixes the symmetric in-cluster part
    # c_ij = -1/2 phi_j^T dM phi_i (j = i: the unit norm; j != i in a cluster: orthogonality)
    left_m = left_c * evals[None, :] + 0.5 * evecs @ (close * G).T
    if mode == "exact":
        rhs = -(phi_bar - M @ (evecs @ (evecs.T @ phi_bar)))
        if precond_fn == "dense":
            w = _dense_out_of_subspace(aux, evals, rhs)
        else:
            prec = None if precond_fn is None else partial(precond_fn, aux)
            # eigenvalue-only losses have phi_bar = 0: skip the solve (and its preconditioner set-up) entirely
            w = jax.lax.cond(
                jnp.any(rhs != 0),
                lambda r: projected_cg(C, M, evals, evecs, r, prec, cg_tol, cg_maxiter)[0],
                jnp.zeros_like,
                rhs,
            )
        left_c = left_c + w
        left_m = left_m + w * evals[None, :]
    # Cbar = sym(left_c Phi^T), Mbar = -sym(left_m Phi^T), evaluated on the patterns only
    C_bar = pattern_outer(C, left_c, evecs)
    M_bar = -pattern_outer(M, left_m, evecs)
    aux_bar = jax.tree_util.tree_map(_zero_cotangent, aux)
    return C_bar, M_bar, jnp.zeros_like(evals), jnp.zeros_like(evecs), aux_bar


_attach.defvjp(_attach_fwd, _attach_bwd)


def _dense_out_of_subspace(aux, evals: Array, rhs: Array) -> Array:
    """Exact out-of-subspace solve from a full dense eigendecomposition ``aux = (all_evals, all_evecs, k)``."""
    all_evals, all_evecs = aux
    k = evals.shape[0]
    rest_vals, rest_vecs = all_evals[k:], all_evecs[:, k:]
    # w_i = sum_{j > k} phi_j (phi_j^T rhs_i) / (lambda_j - lambda_i)
    coeff = (rest_vecs.T @ rhs) / (rest_vals[:, None] - evals[None, :])
    return rest_vecs @ coeff


def attach_vjp(
    C: SymmetricSparse,
    M: SymmetricSparse,
    evals: Float[Array, " k"],
    evecs: Float[Array, "n k"],
    *,
    mode: str = "exact",
    gap: float | None = None,
    cg_tol: float | None = None,
    cg_maxiter: int = 2000,
    preconditioner: Callable | None = None,
    aux: Any = None,
) -> tuple[Float[Array, " k"], Float[Array, "n k"]]:
    """Return ``(evals, evecs)`` unchanged, differentiable with respect to ``C`` and ``M`` by the rule above.

    Parameters
    ----------
    C, M : SymmetricSparse
        Stiffness and mass the eigenpairs belong to (their values receive the cotangents).
    evals, evecs : (k,), (n, k)
        Eigenpairs computed by any solver (their own derivatives are discarded).
    mode : {"exact", "truncated"}
        ``"truncated"`` drops the out-of-subspace term 4 (cheaper, approximate eigenvector gradients;
        eigenvalue gradients are exact in both modes).
    gap : float, optional
        Relative gap below which pairs count as one eigenspace; default ``sqrt(eps)`` of the dtype.
    cg_tol, cg_maxiter
        Projected CG controls for the exact mode (default tol ``1e-10`` float64, ``1e-5`` float32).
    preconditioner : callable ``(aux, R) -> Z``, or "dense", optional
        Static function applied with ``aux`` as its data; ``"dense"`` means ``aux = (all_evals, all_evecs)`` of
        a full decomposition and the exact term is evaluated from it.
    aux : pytree
        Data for the preconditioner (no gradient flows into it).
    """
    if mode not in ("exact", "truncated"):
        raise ValueError(f"vjp must be 'exact' or 'truncated', got {mode!r}")
    dtype = jnp.result_type(evecs)
    eps = float(jnp.finfo(dtype).eps)
    gap = float(np.sqrt(eps)) if gap is None else float(gap)
    if not gap >= 0:
        raise ValueError(f"gap must be >= 0 (a relative eigenvalue gap), got {gap}")
    cg_tol = (1e-10 if dtype == jnp.float64 else 1e-5) if cg_tol is None else float(cg_tol)
    config = (mode, gap, cg_tol, int(cg_maxiter), preconditioner)
    evals = jax.lax.stop_gradient(evals)
    evecs = jax.lax.stop_gradient(evecs)
    aux = jax.lax.stop_gradient(aux)
    return _attach(config, C, M, evals, evecs, aux)
