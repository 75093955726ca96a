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
   ``lambda_i < lambda_{k+1}``, so a projected, preconditioned CG (batched over the k columns) solves it. Its rate
   is set by the gap ``lambda_{k+1} - lambda_i``; solvers that have the next Ritz vectors (the guard columns of
   the block shift-invert solver and of LOBPCG) pass them as ``deflation``, and deflated CG keeps the search
   directions A-orthogonal to them, so the gap that counts is the one to ``lambda_{k+g+1}`` (cat, k = 50, an HKS
   loss: 25 iterations instead of 45, same gradient to 4e-11). The block shift-invert path also hands its factor
   of ``C - sigma M`` (cached by value) to the preconditioner, so the backward pass factorises nothing. With a
   host factor (the CPU paths) the whole CG runs in one host callback (:func:`projected_cg_host`, the same
   iteration in NumPy: CSR products, converged columns leave the block), not one callback per iteration.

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

Spectral functions at repeated eigenvalues. For ``F = sum_i f(lambda_i) phi_i phi_i^T`` (heat kernels, HKS, WKS,
diffusion distances) and complete clusters, the exact derivative is the Daleckii-Krein rule: with
``H = Phi^T (dL/dF) Phi``, ``Cbar_in = Phi (f^[1] o H) Phi^T`` and ``Mbar_in = -Phi (g^[1] o H) Phi^T``,
``g = lambda f``, ``f^[1]_ij = (f(lambda_i) - f(lambda_j)) / (lambda_i - lambda_j)`` (``f'`` on a cluster). Off
clusters the terms above
give exactly this; inside a cluster they miss ``D_ij = f'(lambda) H_ij`` (``i != j``), which ``(lam_bar, phi_bar)``
cannot carry. Such losses (the descriptor functions of :mod:`jaxspectral._descriptors`) send it through the one
part of ``phi_bar`` that a well-defined loss leaves zero: the antisymmetric in-cluster part of
``G = phi_bar^T Phi``, the gauge direction (a loss invariant to rotations ``Phi_c Q`` of a cluster's basis has
``G_c`` symmetric). :func:`cluster_coupling_cotangent` encodes ``D`` as ``phi_bar += Phi B`` with ``B^T E = a``
(``E = Phi_c^T Phi_c`` per cluster, ``a`` antisymmetric with ``a_ij = D_ij`` for ``i < j``); the backward pass
below decodes ``a``, removes ``Phi B`` from ``phi_bar`` and adds ``Cbar += Phi D Phi^T``, ``Mbar -= Phi (D lambda)
Phi^T``. A loss of the cluster projectors alone has ``a = 0``: nothing changes for it.

Failures it reports (never a silent gradient): the rule needs ``lambda_k < lambda_{k+1}``. When ``k`` cuts a
cluster (``lambda_{k+1} - lambda_j <= gap * max|lambda|`` for some kept ``j``) the pairs of the cut cluster have
no derivative (their basis is arbitrary and the cut eigenvalues are not differentiable), and the out-of-subspace
solve for them is singular. The forward solvers pass ``lambda_{k+1}`` (``next_eval``; NaN when unknown) and the
backward pass flags a cotangent that touches a cut cluster, and any projected-CG column that did not converge:
``throw=True`` raises (``equinox.error_if``, also under ``jit``), ``throw=False`` warns from the host
(:class:`GradientWarning`, through ``jax.debug.callback``) and returns the rule with the cut cluster's
out-of-subspace term dropped (not a derivative: there is none).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from functools import partial
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._host_cg import RESIDUAL_GATE, projected_cg_host
from ._sparse import SymmetricSparse

__all__ = [
    "GradientWarning",
    "attach_vjp",
    "cluster_coupling_cotangent",
    "cut_cluster",
    "pattern_outer",
    "projected_cg",
    "projected_cg_host",
]


class GradientWarning(UserWarning):
    """The eigenpairs' reverse-mode rule could not give an exact gradient (a cut cluster or an unconverged
    projected solve) and ``throw=False`` asked for a warning instead of an error."""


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
    deflation: Float[Array, "n g"] | None = None,
) -> tuple[Float[Array, "n k"], Array, Array]:
    """Solve ``(C - evals[i] M) w_i = rhs_i`` for all i at once on ``V = {w : evecs^T M w = 0}``.

    ``rhs`` must satisfy ``evecs^T rhs = 0``. Preconditioned CG with the projection ``I - evecs evecs^T M``
    applied to the preconditioned residual; each column stops when its residual falls below ``tol`` times its
    right-hand side norm. Within ``RESIDUAL_GATE`` times that threshold the residual is measured after the
    projection ``I - M evecs evecs^T`` (onto the range the system lives in): with eigenvectors that are exact to
    the forward solver's tolerance only, the residual keeps a component along ``M evecs`` that no iteration can
    reduce (it is zero for exact ones). Measured: LOBPCG eigenpairs with residuals 8.4e-10, an ellipsoid's column
    next to a 0.24% cluster stalled at that floor above ``tol = 1e-10`` and diverged to 2e-5 by 300 iterations,
    while its projected residual was below 7.5e-11 after 17.

    ``deflation`` (n, g), optional: vectors spanning (approximately) the next eigenvectors, ``lambda_{k+1}``
    onwards (the guard Ritz vectors of the forward solve). Deflated CG (Saad, Yeung, Erhel and Guyomarc'h, SIAM J.
    Sci. Comput. 21, 2000) starts from the Galerkin solution on their span and keeps the search directions
    ``A``-orthogonal to it, so the rate is set by the gap to ``lambda_{k+g+1}`` instead of ``lambda_{k+1}``. The
    solution is the same (CG still solves the full projected system to ``tol``); only the iteration count changes.

    Returns
    -------
    w : (n, k) solutions; iterations : int; converged : bool (k,).
    """

    def proj(x):
        return x - evecs @ (evecs.T @ (M @ x))

    def op(x):
        return C @ x - (M @ x) * evals[None, :]

    m_evecs = M @ evecs

    def rnorm(r):  # the residual's norm, projected near the threshold (see above)
        n0 = jnp.linalg.norm(r, axis=0)
        pn = jnp.linalg.norm(r - m_evecs @ (evecs.T @ r), axis=0)
        return jnp.where((n0 > thresh) & (n0 <= RESIDUAL_GATE * thresh), pn, n0)

    def prec(r):
        return proj(r if preconditioner is None else preconditioner(r))

    bnorm = jnp.linalg.norm(rhs, axis=0)
    thresh = tol * jnp.where(bnorm > 0, bnorm, 1.0)
    if deflation is None:
        def deflate(z):
            return jnp.zeros_like(z)

        w = jnp.zeros_like(rhs)
        r = rhs
    else:
        Z = proj(deflation)
        CZ, MZ = C @ Z, M @ Z
        zc, zm = Z.T @ CZ, Z.T @ MZ
        # E_i = Z^T (C - lambda_i M) Z per column, (k, g, g): positive definite while the guard values exceed
        # lambda_i; columns without a right-hand side (a cut cluster's) get the identity and stay zero
        E = 0.5 * (zc + zc.T)[None] - evals[:, None, None] * (0.5 * (zm + zm.T))[None]
        live = bnorm > 0
        E = jnp.where(live[:, None, None], E, jnp.eye(Z.shape[1], dtype=E.dtype)[None])
        E_inv = jnp.linalg.inv(E)

        def galerkin(y):  # Z E_i^{-1} y_i per column i, y (g, k)
            return Z @ jnp.einsum("kgh,hk->gk", E_inv, y)

        def deflate(z):  # Z E_i^{-1} Z^T A_i z_i: the A_i-orthogonal projection of z on span(Z)
            return galerkin(CZ.T @ z - (MZ.T @ z) * evals[None, :])

        w = galerkin(Z.T @ rhs)
        r = rhs - op(w)
        r = jnp.where(live[None, :], r, 0.0)
    z = prec(r)
    p = z - deflate(z)
    rz = jnp.sum(r * z, axis=0)

    def cond(state):
        *_, rn, it = state
        return (it < maxiter) & jnp.any(rn > thresh)

    def body(state):
        w, r, p, z, rz, rn, it = state
        active = rn > thresh
        ap = op(p)
        pap = jnp.sum(p * ap, axis=0)
        alpha = jnp.where(active & (pap > 0), rz / jnp.where(pap > 0, pap, 1.0), 0.0)
        w = w + p * alpha[None, :]
        r = r - ap * alpha[None, :]
        z = prec(r)
        rz_new = jnp.sum(r * z, axis=0)
        beta = jnp.where(active & (rz != 0), rz_new / jnp.where(rz != 0, rz, 1.0), 0.0)
        p = z - deflate(z) + p * beta[None, :]
        return w, r, p, z, rz_new, rnorm(r), it + 1

    w, _, _, _, _, rn, it = jax.lax.while_loop(cond, body, (w, r, p, z, rz, rnorm(r), jnp.asarray(0)))
    return proj(w), it, rn <= thresh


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


def _cluster_masks(evals: Array, gap: float) -> tuple[Array, Array]:
    """The cluster relation (k, k) (pairs within ``gap * max|lambda|``, diagonal included) and its off-diagonal."""
    _, close = _gap_matrix(evals, gap)
    off = close * (1.0 - jnp.eye(evals.shape[0], dtype=close.dtype))
    return close, off


def _coupling_basis(evecs: Array, close: Array, a: Array) -> Array:
    """``B`` (k, k) with ``B^T E_c = a`` on each cluster (``E_c = Phi_c^T Phi_c``, ``a`` antisymmetric and zero across
    clusters): ``B = -E^{-1} a`` with ``E`` the block-diagonal part of ``Phi^T Phi``. Skipped (zeros) when ``a`` is."""

    def solve(a):
        E = close * (evecs.T @ evecs)  # block diagonal over the clusters (sorted eigenvalues: contiguous blocks)
        return -jnp.linalg.solve(E, a)

    return jax.lax.cond(jnp.any(a != 0), solve, jnp.zeros_like, a)


def cluster_coupling_cotangent(
    evals: Float[Array, " k"], evecs: Float[Array, "n k"], D: Float[Array, "k k"], gap: float | None = None
) -> Float[Array, "n k"]:
    """The eigenvector cotangent that carries a symmetric in-cluster coupling ``D`` to the eigenpairs' VJP.

    ``D_ij`` (pairs ``i != j`` of one cluster; other entries are ignored) is the coefficient of
    ``phi_i^T (dC - lambda dM) phi_j`` in the derivative of the loss: for ``F = sum_i f(lambda_i) phi_i phi_i^T``,
    ``D_ij = f'(lambda) phi_i^T (dL/dF) phi_j``. Add the result to the loss's own ``phi_bar`` (see the module
    docstring). Returns zeros when no two eigenvalues are within ``gap * max|lambda|``.
    """
    dtype = jnp.result_type(evecs)
    gap = float(np.sqrt(np.finfo(dtype).eps)) if gap is None else float(gap)
    close, off = _cluster_masks(evals, gap)
    upper = jnp.triu(off * 0.5 * (D + D.T), 1)
    a = upper - upper.T
    return evecs @ _coupling_basis(evecs, close, a)


def cut_cluster(evals: Float[Array, " k"], next_eval: Float[Array, ""], gap: float) -> Array:
    """Mask ``(k,)`` of the kept pairs in the same cluster as ``lambda_{k+1} = next_eval`` (all False when
    ``next_eval`` is NaN, i.e. unknown): ``|lambda_{k+1} - lambda_j| <= gap * max_i |lambda_i|``, the cluster rule
    of the VJP."""
    scale = jnp.max(jnp.abs(evals))
    return jnp.abs(next_eval - evals) <= gap * jnp.where(scale > 0, scale, 1.0)


_CUT_MESSAGE = (
    "eigenpair gradient undefined: k ends inside a cluster of repeated eigenvalues (lambda_k ~ lambda_(k+1)) and "
    "the loss depends on the cut cluster's pairs; choose k at the end of a cluster "
    "(jaxspectral.complete_cluster_k) or make the loss independent of those pairs"
)
_CG_MESSAGE = (
    "eigenpair gradient inexact: the exact VJP's projected CG did not converge for some eigenvector cotangent "
    "(a near-repeated eigenvalue at the truncation?); raise cg_maxiter, pick k at a wider eigenvalue gap "
    "(jaxspectral.complete_cluster_k), or use vjp='truncated'"
)


def _warn_host(cut: Any, unconverged: Any) -> None:
    if bool(np.asarray(cut)):
        warnings.warn(_CUT_MESSAGE, GradientWarning, stacklevel=2)
    if bool(np.asarray(unconverged)):
        warnings.warn(_CG_MESSAGE, GradientWarning, stacklevel=2)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _attach(config, C, M, evals, evecs, next_eval, aux, deflation):
    return evals, evecs


def _attach_fwd(config, C, M, evals, evecs, next_eval, aux, deflation):
    return (evals, evecs), (C, M, evals, evecs, next_eval, aux, deflation)


def _attach_bwd(config, res, cts):
    mode, gap, cg_tol, cg_maxiter, precond_fn, throw = config
    C, M, evals, evecs, next_eval, aux, deflation = res
    lam_bar, phi_bar = cts
    lam_bar = jnp.zeros_like(evals) if lam_bar is None else lam_bar
    phi_bar = jnp.zeros_like(evecs) if phi_bar is None else phi_bar
    cut = cut_cluster(evals, next_eval, gap)
    touches_cut = jnp.any(cut & ((lam_bar != 0) | jnp.any(phi_bar != 0, axis=0)))
    unconverged = jnp.asarray(False)

    # 1 + 2 + 3: U_c (left factors) for C and M, all paired with right factors phi_i.
    F, close = _gap_matrix(evals, gap)
    G = phi_bar.T @ evecs  # G_ij = <phi_bar_i, phi_j>
    # the in-cluster coupling of spectral functions, carried by the antisymmetric in-cluster part of G (module
    # docstring): decode D, remove its carrier Phi B from phi_bar
    off = close * (1.0 - jnp.eye(evals.shape[0], dtype=close.dtype))
    a = off * 0.5 * (G - G.T)
    upper = jnp.triu(a, 1)
    D = upper + upper.T
    phi_bar = phi_bar - evecs @ _coupling_basis(evecs, close, a)
    G = phi_bar.T @ evecs
    left_c = evecs @ (F * G).T  # column i: sum_j K_ij phi_j with K = F * G
    left_c = left_c + evecs * lam_bar[None, :] + evecs @ D
    # normalisation, extended to each cluster: keeping Phi_c^T M Phi_c = I fixes the symmetric in-cluster part
    # c_ij = -1/2 phi_j^T dM phi_i (j = i: the unit norm; j != i in a cluster: orthogonality)
    left_m = left_c * evals[None, :] + 0.5 * evecs @ (close * G).T
    if mode == "exact":
        rhs = -(phi_bar - M @ (evecs @ (evecs.T @ phi_bar)))
        # a cut cluster's columns make the projected operator singular: their out-of-subspace term is dropped
        # (reported above through ``touches_cut``), so the solve never spins on them
        rhs = jnp.where(cut[None, :], 0.0, rhs)
        if precond_fn == "dense":
            w = _dense_out_of_subspace(aux, evals, rhs)
        else:
            def solve(r):
                data = aux.prepare() if hasattr(aux, "prepare") else aux  # e.g. a factor key, once per solve
                if hasattr(data, "projected_cg"):  # a host factor: the whole CG in one host callback
                    w, _it, conv = data.projected_cg(evals, evecs, r, cg_tol, cg_maxiter, deflation)
                    return w, ~jnp.all(conv)
                prec = None if precond_fn is None else partial(precond_fn, data)
                w, _it, conv = projected_cg(C, M, evals, evecs, r, prec, cg_tol, cg_maxiter, deflation)

                return w, ~jnp.all(conv)

            # eigenvalue-only losses have phi_bar = 0: skip the solve (and its preconditioner set-up) entirely
            w, unconverged = jax.lax.cond(
                jnp.any(rhs != 0), solve, lambda r: (jnp.zeros_like(r), jnp.asarray(False)), rhs
            )
        left_c = left_c + w
        left_m = left_m + w * evals[None, :]
    # Cbar = sym(left_c Phi^T), Mbar = -sym(left_m Phi^T), evaluated on the patterns only
    C_bar = pattern_outer(C, left_c, evecs)
    M_bar = -pattern_outer(M, left_m, evecs)
    if throw:
        diag = eqx.error_if(C_bar.diag, touches_cut, _CUT_MESSAGE)
        diag = eqx.error_if(diag, unconverged, _CG_MESSAGE)
        C_bar = SymmetricSparse(C_bar.pattern, diag, C_bar.offdiag)
    else:
        jax.debug.callback(_warn_host, touches_cut, unconverged)
    aux_bar = jax.tree_util.tree_map(_zero_cotangent, aux)
    deflation_bar = jax.tree_util.tree_map(_zero_cotangent, deflation)
    return (C_bar, M_bar, jnp.zeros_like(evals), jnp.zeros_like(evecs), jnp.zeros_like(next_eval), aux_bar,
            deflation_bar)


_attach.defvjp(_attach_fwd, _attach_bwd)


def _dense_out_of_subspace(aux, evals: Array, rhs: Array) -> Array:
    """Exact out-of-subspace solve from a full dense eigendecomposition ``aux = (all_evals, all_evecs)``; the
    columns of a cut cluster arrive with zero right-hand sides (their zero denominators are masked)."""
    all_evals, all_evecs = aux
    k = evals.shape[0]
    rest_vals, rest_vecs = all_evals[k:], all_evecs[:, k:]
    # w_i = sum_{j > k} phi_j (phi_j^T rhs_i) / (lambda_j - lambda_i)
    d = rest_vals[:, None] - evals[None, :]
    coeff = jnp.where(d == 0, 0.0, (rest_vecs.T @ rhs) / jnp.where(d == 0, 1.0, d))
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
    next_eval: Any = None,
    throw: bool = True,
    deflation: Float[Array, "n g"] | None = None,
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
        Data for the preconditioner (no gradient flows into it). If it has a ``prepare()`` method, the backward
        pass calls it once per solve and hands its result to the preconditioner (e.g. to key a host factor once
        instead of on every CG iteration).
    next_eval : scalar, optional
        ``lambda_{k+1}`` (or an upper bound), used to detect a ``k`` that cuts a cluster; unknown if omitted.
    throw : bool
        On a cotangent touching a cut cluster, or an unconverged projected-CG column: raise
        (``equinox.error_if``, also under ``jit``) if True, else warn (:class:`GradientWarning`) from the host.
    deflation : (n, g) array, optional
        Approximations of the eigenvectors after the k-th (the forward solver's guard vectors): the exact mode's
        projected CG deflates them (:func:`projected_cg`), same solution in fewer iterations.
    """
    if mode not in ("exact", "truncated"):
        raise ValueError(f"vjp must be 'exact' or 'truncated', got {mode!r}")
    dtype = jnp.result_type(evecs)
    eps = float(jnp.finfo(dtype).eps)
    gap = float(np.sqrt(eps)) if gap is None else float(gap)
    if not gap >= 0:
        raise ValueError(f"gap must be >= 0 (a relative eigenvalue gap), got {gap}")
    cg_tol = (1e-10 if dtype == jnp.float64 else 1e-5) if cg_tol is None else float(cg_tol)
    config = (mode, gap, cg_tol, int(cg_maxiter), preconditioner, bool(throw))
    evals = jax.lax.stop_gradient(evals)
    evecs = jax.lax.stop_gradient(evecs)
    aux = jax.lax.stop_gradient(aux)
    next_eval = jnp.asarray(jnp.nan if next_eval is None else next_eval, evals.dtype)
    next_eval = jax.lax.stop_gradient(next_eval)
    if deflation is not None:
        deflation = jax.lax.stop_gradient(jnp.asarray(deflation, dtype))
        if deflation.ndim != 2 or deflation.shape[0] != evecs.shape[0] or deflation.shape[1] == 0:
            deflation = None
    return _attach(config, C, M, evals, evecs, next_eval, aux, deflation)
