r"""Generalized LOBPCG for the smallest eigenpairs of ``C x = lambda M x`` in pure JAX.

Caveats first:

- Static shapes: the block ``x0`` has ``b >= k`` columns; the ``b - k`` extra (guard) columns speed up the
  convergence of the last wanted pairs (the rate of pair ``i`` depends on ``lambda_i / lambda_{b+1}``, not
  ``lambda_i / lambda_{k+1}``) and are not required to converge. ``b = k + max(10, k // 5)`` is a good default.
- The iteration works on the shifted SPD pencil ``(A, M)`` with ``A = C + shift M`` (``C`` is singular: one
  constant per connected component), and every preconditioner approximates ``A^{-1}``. Unpreconditioned or
  Jacobi-preconditioned LOBPCG is very slow on cotangent Laplacians (condition numbers 1e5 to 1e8); use
  :class:`~jaxspectral._precond.FactorizedPreconditioner` on CPU or :class:`~jaxspectral._precond.AMGPreconditioner`
  on accelerators.
- Convergence: pair ``i`` has converged when the relative residual of the shifted problem

  ``rho_i = ||C x_i - lambda_i M x_i||_2 / ((lambda_i + shift) ||M x_i||_2) < tol``

  (the residual is the same for the shifted and unshifted pencils; the denominator is the shifted eigenvalue, so
  the zero eigenvalues are measured relative to ``shift``). Converged columns are soft-locked: their residual
  directions leave the search block, but they stay in the Rayleigh-Ritz basis and keep improving for free. The
  loop stops when the first ``k`` have converged or after ``maxiter`` iterations.
- No derivative rule here: differentiate through :func:`jaxspectral.eigsh`, which wraps this solver.

Algorithm (one jitted kernel, one ``while_loop`` state, like ``jax.experimental.sparse.linalg.lobpcg_standard``):
the search basis ``S = [X, W, P]`` is kept ``M``-orthonormal as in Hetmaniuk & Lehoucq (2006) and Duersch, Shao,
Yang & Gu (2018): ``W`` (preconditioned residuals of the active columns) is ``M``-orthogonalized against ``X`` and
``P`` and orthonormalized by Cholesky-QR, with SVQB and column dropping (Stathopoulos & Wu 2002) as the fallback when
its Gram matrix is ill-conditioned, in two passes ("twice is enough"); ``P`` is formed implicitly in the small space
from the Ritz coefficients (Duersch et al. 2018, Alg. 2), so it is orthonormal and orthogonal to the new ``X`` by
construction. Dropped columns are exact zero columns flagged invalid; Rayleigh-Ritz (``jnp.linalg.eigh`` of
``S^T C S``) places them above every valid Ritz value, so they are never selected. Stiffness products use the
difference form ``(C x)_i = r_i x_i + sum_j c_ij (x_j - x_i)`` (``r`` the row sums, zero for a Laplacian), which
keeps the residuals of smooth eigenvectors accurate in floating point.

References
----------
- Knyazev (2001), Toward the optimal preconditioned eigensolver: LOBPCG. SIAM J. Sci. Comput. 23(2).
- Hetmaniuk, Lehoucq (2006), Basis selection in LOBPCG. J. Comput. Phys. 218.
- Duersch, Shao, Yang, Gu (2018), A robust and efficient implementation of LOBPCG. SIAM J. Sci. Comput. 40(5).
- Stathopoulos, Wu (2002), A block orthogonalization procedure with constant synchronization requirements (SVQB).
"""

from __future__ import annotations

import functools
import types
from collections.abc import Callable
from functools import lru_cache, partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._precond import JacobiPreconditioner, _ell_apply, _ell_arrays, default_shift
from ._sparse import SparsityPattern, SymmetricSparse

__all__ = ["LobpcgResult", "lobpcg", "initial_block", "default_tol", "default_lobpcg_shift", "guard_size"]


class LobpcgResult(eqx.Module):
    """Result of :func:`lobpcg`.

    Attributes
    ----------
    eigenvalues : Array, float, shape (k,)
        Ascending eigenvalues of the unshifted pencil ``(C, M)`` (Rayleigh quotients of the returned vectors).
    eigenvectors : Array, float, shape (n, k)
        ``M``-orthonormal: ``eigenvectors.T @ M @ eigenvectors = I``. Signs are arbitrary.
    iterations : Array, int32, shape ()
        Number of LOBPCG iterations run.
    residuals : Array, float, shape (k,)
        ``rho_i = ||C x_i - lambda_i M x_i|| / ((lambda_i + shift) ||M x_i||)``.
    converged : Array, bool, shape (k,)
        ``residuals < tol``.
    block : Array, float, shape (n, b)
        All ``b`` final Ritz vectors (``M``-orthonormal, guard columns included): the warm start for a nearby problem.
    """

    eigenvalues: Float[Array, " k"]
    eigenvectors: Float[Array, "n k"]
    iterations: Int[Array, ""]
    residuals: Float[Array, " k"]
    converged: Bool[Array, " k"]
    block: Float[Array, "n b"]


def default_tol(dtype) -> float:
    """Default ``tol`` on ``rho``: ``1e-9`` for float64, ``1e-2`` for float32.

    Measured on the cat (k = 100, exact preconditioner). float64: ``1e-9`` gives eigenvalues within 1e-13
    relative of SciPy shift-invert (``rho`` reaches ~1e-11 to 1e-12 if iterated further). float32: the residual of
    a vector stored in float32 has a floor ``~ eps32 * lambda_max(M^{-1} C) / (lambda_i + shift)`` (``lambda_max``
    ~1e6 on the cat), measured 3e-3 to 7e-3 for the non-zero modes and ~0.1 x (Weyl lambda_1 / shift) for the zero
    modes; hence ``1e-2`` together with the larger float32 default shift (:func:`default_lobpcg_shift`).
    Eigenvalues are then within ~1e-4 relative (measured 5e-5 on the cat).
    """
    return 1e-9 if jnp.dtype(dtype) == jnp.float64 else 1e-2


def default_lobpcg_shift(mass: SymmetricSparse, dtype) -> Array:
    """Default ``shift``: ``0.01 * 4 pi / area`` (1% of Weyl's ``lambda_1`` estimate) in float64; ``4 pi / area``
    in float32, where the zero modes could not otherwise meet the float32 ``tol`` (see :func:`default_tol`).

    The shift does not change the iterates (Rayleigh-Ritz is shift invariant and preconditioners carry their own
    ``sigma``); it sets the scale of ``rho`` for the smallest eigenvalues, so the float32 choice only relaxes the
    test of the zero modes to ``||C x|| < tol * (4 pi / area) ||M x||``.
    """
    s = default_shift(mass)
    return s if jnp.dtype(dtype) == jnp.float64 else 100 * s


def guard_size(k: int) -> int:
    """Recommended number of guard columns: ``max(10, k // 5)``, so ``b = k + guard_size(k)``."""
    return max(10, k // 5)


def block_size(k: int, n: int, guard: int | None = None) -> int:
    """Block size ``b = k + guard`` (default :func:`guard_size`), reduced to ``n // 3`` where that still holds the
    ``k`` wanted columns (:func:`lobpcg` needs ``3 b <= n``)."""
    b = k + (guard_size(k) if guard is None else int(guard))
    return max(k, min(b, n // 3))


def as_pytree_callable(fn: Callable | None) -> Callable | None:
    """Plain functions and ``functools.partial`` objects as static pytree nodes (``jax.tree_util.Partial``), so
    they can be passed through ``jit`` next to pytree preconditioners (equinox modules)."""
    if isinstance(fn, types.FunctionType | functools.partial):
        return jax.tree_util.Partial(fn)
    return fn


def initial_block(n: int, b: int, key: Array, dtype=None) -> Float[Array, "n b"]:
    """A random starting block for :func:`lobpcg`.

    Parameters
    ----------
    n, b : int
        Matrix size and block size (``b >= k``; see :func:`guard_size`).
    key : jax.random key
    dtype : optional
        Default JAX's default float dtype.

    Returns
    -------
    Array, shape (n, b)
        Standard normal entries (full rank with probability one).
    """
    return jax.random.normal(key, (n, b), dtype or jnp.zeros(()).dtype)


# ---------------------------------------------------------------------------------------------------------------
# Sparse products on a static pattern (ELL layout, cached per pattern)
# ---------------------------------------------------------------------------------------------------------------
@lru_cache(maxsize=64)
def _sym_ell(pattern: SparsityPattern) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Host: ELL layout of both triangles of ``pattern``: ``nbr (n, D)``, ``slot (n, D)`` (index into ``offdiag``,
    ``p`` for padding), and the COO remainder ``rows, cols, entry``."""
    p = pattern.n_offdiag
    rows = np.concatenate([pattern.rows, pattern.cols])
    cols = np.concatenate([pattern.cols, pattern.rows])
    entry = np.concatenate([np.arange(p), np.arange(p)])
    nbr, slot_entry, rest = _ell_arrays(rows, cols, pattern.n)
    slot = np.where(slot_entry >= 0, entry[np.maximum(slot_entry, 0)], p).astype(np.int32)
    return nbr, slot, rows[rest].astype(np.int32), cols[rest].astype(np.int32), entry[rest].astype(np.int32)


def _matmul(a: SymmetricSparse, x: Float[Array, "n b"], difference: bool) -> Float[Array, "n b"]:
    """``a @ x``; with ``difference``, as ``rowsum_i x_i + sum_j a_ij (x_j - x_i)`` (accurate for Laplacians)."""
    if a.is_diagonal:
        return a.diag[:, None] * x
    nbr, slot, rr, rc, re = _sym_ell(a.pattern)
    off = jnp.concatenate([a.offdiag, jnp.zeros((1,), a.offdiag.dtype)])[slot]  # (n, D)
    acc = _ell_apply(nbr, off, x, difference)
    diag = a.diag
    if rr.size:
        vr = a.offdiag[re]
        xc = x[rc]
        acc = acc + jax.ops.segment_sum(vr[:, None] * ((xc - x[rr]) if difference else xc), rr,
                                        num_segments=x.shape[0])
        if difference:
            diag = diag + jax.ops.segment_sum(vr, rr, num_segments=x.shape[0])
    if difference:
        diag = diag + jnp.sum(off, axis=1)
    return diag[:, None] * x + acc


# ---------------------------------------------------------------------------------------------------------------
# Small dense helpers
# ---------------------------------------------------------------------------------------------------------------
def _sym(g: Array) -> Array:
    return 0.5 * (g + g.T)


def _normalize(w: Array, mw: Array) -> tuple[Array, Array]:
    """Scale the columns of ``w`` (and ``mw = M w``) to unit ``M``-norm; zero columns stay zero."""
    d = jnp.sum(w * mw, axis=0)
    scale = jnp.where(d > 0, 1.0 / jnp.sqrt(jnp.where(d > 0, d, 1.0)), 0.0)
    return w * scale[None, :], mw * scale[None, :]


def _drop_tol(eps: float) -> float:
    """A column whose squared norm fell below this fraction of its own norm before a projection is dropped
    (``1e4 eps``: the retained part keeps ~1e-10 relative accuracy in float64)."""
    return 1e4 * eps


def _orthonormalize(w: Array, mw: Array, eps: float) -> tuple[Array, Array, Array]:
    """``M``-orthonormalize the columns of ``w`` (``mw = M w``): Cholesky-QR, SVQB with dropping as fallback.

    The columns must have had unit ``M``-norm before the projection that preceded this call (or be zero): a column
    is dropped when its squared norm is below :func:`_drop_tol`, i.e. by its *own* loss in the projection, never
    relative to the other columns (a nearly converged vector has a tiny residual but a useful direction).

    Returns the new block (dropped columns exactly zero), its validity flags (b,), and whether the Gram matrix was
    well conditioned (scalar bool; if not, the caller repeats the pass).
    """
    g = _sym(w.T @ mw)
    d = jnp.diag(g)
    valid = d > _drop_tol(eps)
    dinv = jnp.where(valid, 1.0 / jnp.sqrt(jnp.where(valid, d, 1.0)), 0.0)
    gs = jnp.where(valid[:, None] & valid[None, :], dinv[:, None] * g * dinv[None, :], 0.0)
    eye = jnp.eye(g.shape[0], dtype=g.dtype)
    # Dropped columns get a unit diagonal: Cholesky keeps them exactly decoupled (zero in, zero out).
    lower = jnp.linalg.cholesky(gs + jnp.diag(jnp.where(valid, 0.0, 1.0)))

    def chol_branch(_):
        coeff = jax.scipy.linalg.solve_triangular(lower, eye, lower=True).T  # L^{-T}
        return dinv[:, None] * coeff, valid

    def svqb_branch(_):
        # Dropped columns have a zero row/column here, hence a zero eigenvalue, and are dropped again.
        lam, vec = jnp.linalg.eigh(gs)
        keep = lam > 10 * eps * jnp.max(lam)
        scale = jnp.where(keep, 1.0 / jnp.sqrt(jnp.where(keep, lam, 1.0)), 0.0)
        return dinv[:, None] * vec * scale[None, :], keep

    # Accept Cholesky-QR when the scaled Gram matrix has condition number below ~1/sqrt(eps): one pass then leaves
    # an orthogonality error ~ eps * cond <= sqrt(eps), which a second pass removes.
    ldiag = jnp.diag(lower)
    ok = jnp.all(jnp.isfinite(lower)) & (jnp.min(ldiag) ** 2 > jnp.sqrt(eps))
    coeff, keep = jax.lax.cond(ok, chol_branch, svqb_branch, None)
    # Well conditioned (cond < 1e2): the result is orthonormal to ~1e2 eps and needs no second pass.
    good = ok & (jnp.min(ldiag) ** 2 > 1e-2)
    return w @ coeff, keep, good


def _orthonormalize_small(y: Array, basis: Array, eps: float) -> tuple[Array, Array]:
    """Euclidean: orthonormalize the columns of ``y`` (m, b) against the orthonormal ``basis`` (m, b) and among
    themselves (two passes of normalization, projection and SVQB with dropping). Dropped columns are exactly zero.
    Columns are normalized first, so a small update (nearly converged vector) keeps its direction."""
    keep = jnp.ones(y.shape[1], bool)
    for _ in range(2):
        y, _ = _normalize(y, y)
        y = y - basis @ (basis.T @ y)
        g = _sym(y.T @ y)
        d = jnp.diag(g)
        valid = d > _drop_tol(eps)
        dinv = jnp.where(valid, 1.0 / jnp.sqrt(jnp.where(valid, d, 1.0)), 0.0)
        gs = jnp.where(valid[:, None] & valid[None, :], dinv[:, None] * g * dinv[None, :], 0.0)
        lam, vec = jnp.linalg.eigh(gs)
        keep = lam > 10 * eps * jnp.maximum(jnp.max(lam), 1.0)
        scale = jnp.where(keep, 1.0 / jnp.sqrt(jnp.where(keep, lam, 1.0)), 0.0)
        y = y @ (dinv[:, None] * vec * scale[None, :])
    return y, keep


# ---------------------------------------------------------------------------------------------------------------
# The kernel
# ---------------------------------------------------------------------------------------------------------------
class _State(eqx.Module):
    x: Array
    cx: Array
    mx: Array
    p: Array
    cp: Array
    mp: Array
    p_valid: Array
    lam: Array
    rho: Array
    it: Array


def _residual(cx: Array, mx: Array, lam: Array, shift: Array) -> tuple[Array, Array]:
    r = cx - mx * lam[None, :]
    rn = jnp.linalg.norm(r, axis=0)
    mn = jnp.linalg.norm(mx, axis=0)
    return r, rn / ((lam + shift) * mn)


@partial(jax.jit, static_argnames=("k",))
def _lobpcg_kernel(stiffness: SymmetricSparse, mass: SymmetricSparse, x0: Array, precond: Callable, shift: Array,
                   tol: Array, maxiter: Array, *, k: int) -> LobpcgResult:
    dtype = x0.dtype
    eps = float(jnp.finfo(dtype).eps)
    b = x0.shape[1]
    cmul = lambda v: _matmul(stiffness, v, True)
    mmul = lambda v: _matmul(mass, v, False)

    def masked_eigh(g, valid):
        """``eigh`` of a Gram matrix whose invalid rows/columns belong to zero basis columns: they are decoupled
        exactly and given a diagonal above every valid Ritz value (the b-th smallest valid one is at most the
        largest diagonal entry of the X block), so they are never among the first ``b``."""
        g = jnp.where(valid[:, None] & valid[None, :], _sym(g), 0.0)
        big = jnp.maximum(2 * jnp.max(jnp.diag(g)), jnp.finfo(dtype).tiny * 1e10)
        return jnp.linalg.eigh(g + jnp.diag(jnp.where(valid, 0.0, big)))

    # Initial Rayleigh-Ritz on span(x0). Columns of x0 that are zero or linearly dependent on the others (a warm
    # start padded with zeros, a repeated column) are dropped by the orthonormalization: replace them by random
    # columns (fixed key), or they would stay in the block as zero vectors with Ritz value 0.
    x, mx = _normalize(x0, mmul(x0))
    x, valid, _ = _orthonormalize(x, mx, eps)

    def refill(x):
        x = jnp.where(valid[None, :], x, jax.random.normal(jax.random.key(7), x.shape, dtype))
        x, mx = _normalize(x, mmul(x))
        return _orthonormalize(x, mx, eps)[0]

    x = jax.lax.cond(jnp.all(valid), lambda x: x, refill, x)
    x, valid, _ = _orthonormalize(x, mmul(x), eps)
    lam, z = masked_eigh(x.T @ cmul(x), valid)
    x = x @ z
    cx, mx = cmul(x), mmul(x)
    _, rho = _residual(cx, mx, lam, shift)
    zeros = jnp.zeros_like(x)
    state = _State(x, cx, mx, zeros, zeros, zeros, jnp.zeros(b, bool), lam, rho, jnp.zeros((), jnp.int32))

    def cond(s: _State):
        wanted_done = jnp.all(s.rho[:k] < tol)
        return (s.it < maxiter) & ~wanted_done & jnp.all(jnp.isfinite(s.lam))

    def project(w, q, mq):
        """``w - Q Q^T M w`` for unit-norm or zero columns ``w``; also the smallest squared M-norm left over the
        non-zero columns (how much of a column the projection removed)."""
        nonzero = jnp.any(w != 0, axis=0)
        w = w - q @ (mq.T @ w)
        left = jnp.sum(w * mmul(w), axis=0)
        return w, jnp.min(jnp.where(nonzero, left, 1.0))

    def body(s: _State) -> _State:
        r, rho = _residual(s.cx, s.mx, s.lam, shift)
        active = ~(rho < tol)  # soft locking: converged columns contribute no search direction
        w = precond(jnp.where(active[None, :], r, 0.0))
        w = jnp.where(active[None, :], w, 0.0)
        w, _ = _normalize(w, mmul(w))
        q = jnp.concatenate([s.x, s.p], axis=1)
        mq = jnp.concatenate([s.mx, s.mp], axis=1)
        # First pass: project out [X, P], orthonormalize. A second pass only when the projection removed most of
        # some column (squared M-norm ratio < 1e-2; otherwise one pass leaves an error ~ 10 eps).
        w, ratio = project(w, q, mq)
        w, w_valid, good = _orthonormalize(w, mmul(w), eps)

        def second_pass(w):
            w, _ = project(w, q, mq)  # columns are orthonormal now
            w, w_valid, _ = _orthonormalize(w, mmul(w), eps)
            return w, w_valid

        w, w_valid = jax.lax.cond((ratio < 1e-2) | ~good, second_pass, lambda w: (w, w_valid), w)
        cw = cmul(w)
        # Rayleigh-Ritz on S = [X, W, P]: S^T C S from blocks, X^T C X = diag(lam) (X are Ritz vectors).
        basis = jnp.concatenate([s.x, w, s.p], axis=1)
        g_wp = basis.T @ jnp.concatenate([cw, s.cp], axis=1)  # (3b, 2b): [X; W; P]^T [CW, CP]
        g = jnp.concatenate([jnp.concatenate([jnp.diag(s.lam), g_wp[:b]], axis=1),
                             jnp.concatenate([g_wp[:b].T, g_wp[b:]], axis=1)], axis=0)
        valid = jnp.concatenate([jnp.ones(b, bool), w_valid, s.p_valid])
        theta, z = masked_eigh(g, valid)
        # Rows of invalid (zero) basis columns are exactly decoupled; clear their round-off so that the small-space
        # orthonormalization below stays an M-orthonormalization of the actual vectors.
        zb = jnp.where(valid[:, None], z[:, :b], 0.0)
        lam = theta[:b]
        # P: the non-X part of the Ritz coefficients, orthonormalized against zb in the small space
        # (Duersch et al. 2018): orthonormal and orthogonal to the new X by construction.
        y = jnp.concatenate([jnp.zeros((b, b), dtype), zb[b:]], axis=0)  # invalid rows are zero
        yp, p_valid = _orthonormalize_small(y, zb, eps)
        xp = basis @ jnp.concatenate([zb, yp], axis=1)
        x, p = xp[:, :b], xp[:, b:]
        # Fresh sparse products (cheaper than updating them densely, and exact for the residual).
        cx, mx = cmul(x), mmul(x)
        cp, mp = cmul(p), mmul(p)
        _, rho = _residual(cx, mx, lam, shift)
        return _State(x, cx, mx, p, cp, mp, p_valid, lam, rho, s.it + 1)

    state = jax.lax.while_loop(cond, body, state)

    xk, cxk, mxk = state.x[:, :k], state.cx[:, :k], state.mx[:, :k]
    norm2 = jnp.sum(xk * mxk, axis=0)
    lam = jnp.sum(xk * cxk, axis=0) / norm2
    scale = 1.0 / jnp.sqrt(norm2)
    xk, cxk, mxk = xk * scale[None, :], cxk * scale[None, :], mxk * scale[None, :]
    order = jnp.argsort(lam)
    lam, xk, cxk, mxk = lam[order], xk[:, order], cxk[:, order], mxk[:, order]
    _, rho = _residual(cxk, mxk, lam, shift)
    return LobpcgResult(lam, xk, state.it, rho, rho < tol, state.x)


def lobpcg(stiffness: SymmetricSparse, mass: SymmetricSparse, x0: Float[Array, "n b"], k: int, *,
           preconditioner: Callable | None = None, shift: float | Array | None = None, tol: float | None = None,
           maxiter: int = 500) -> LobpcgResult:
    """The ``k`` smallest eigenpairs of ``C x = lambda M x`` by generalized, preconditioned LOBPCG.

    Parameters
    ----------
    stiffness : SymmetricSparse, shape (n, n)
        ``C``, symmetric positive semi-definite (e.g. the cotangent stiffness).
    mass : SymmetricSparse, shape (n, n)
        ``M``, symmetric positive definite; diagonal (lumped, Voronoi) or not (FEM).
    x0 : Array, float, shape (n, b)
        Starting block, ``b >= k`` (``b - k`` guard columns; see :func:`guard_size`). A random block
        (:func:`initial_block`) or a warm start (e.g. eigenvectors of a nearby mesh, padded with random columns).
        Zero or linearly dependent columns are replaced by random ones. Its dtype is the working dtype.
    k : int
        Number of wanted pairs (static).
    preconditioner : callable, optional
        A pytree (e.g. an :class:`equinox.Module`) mapping ``R (n, b) -> (n, b)``, approximating
        ``(C + shift M)^{-1}``: :class:`~jaxspectral._precond.FactorizedPreconditioner` (CPU),
        :class:`~jaxspectral._precond.AMGPreconditioner` (accelerators). Default: Jacobi (slow; for tests).
    shift : float or Array, optional
        ``A = C + shift M`` must be positive definite; default ``0.01 * 4 pi / area`` with ``area = sum(M)``
        (float64; ``4 pi / area`` in float32, see :func:`default_lobpcg_shift`).
    tol : float, optional
        Threshold on ``rho`` (module docstring); default :func:`default_tol` of the dtype.
    maxiter : int
        Iteration limit (traced: changing it does not recompile).

    Returns
    -------
    LobpcgResult
        ``eigenvalues (k,)`` ascending (unshifted), ``eigenvectors (n, k)`` M-orthonormal, ``iterations``,
        ``residuals (k,)``, ``converged (k,)``, ``block (n, b)`` (warm start). Non-convergence is reported in
        ``converged``, never raised.

    Notes
    -----
    One compilation per (pattern of ``C``, pattern of ``M``, ``b``, ``k``, dtype, preconditioner structure); values
    of the matrices, ``x0``, ``shift``, ``tol``, ``maxiter`` and the factor inside a
    :class:`~jaxspectral._precond.FactorizedPreconditioner` are traced. Works inside ``jit`` and ``vmap``.

    Examples
    --------
    >>> import jax, jaxspectral as js
    >>> from jaxspectral._lobpcg import lobpcg, initial_block
    >>> from jaxspectral._precond import FactorizedPreconditioner
    >>> C, M = js.laplacian(js.shapes.icosphere(2))
    >>> x0 = initial_block(C.shape[0], 14, jax.random.key(0), C.dtype)
    >>> res = lobpcg(C, M, x0, 4, preconditioner=FactorizedPreconditioner.build(C, M))
    >>> bool(res.converged.all())
    True
    """
    n, b = x0.shape
    if (n, n) != stiffness.shape or (n, n) != mass.shape:
        raise ValueError(f"x0 has shape {x0.shape}, matrices are {stiffness.shape} and {mass.shape}")
    if not 0 < k <= b:
        raise ValueError(f"need 0 < k <= b = x0.shape[1] = {b}, got k = {k}")
    if 3 * b > n:
        raise ValueError(f"block size b = {b} is too large for n = {n} (need 3 b <= n); use a dense eigh")
    dtype = x0.dtype
    stiffness, mass = stiffness.astype(dtype), mass.astype(dtype)
    shift = default_lobpcg_shift(mass, dtype) if shift is None else shift
    shift = jnp.asarray(shift, dtype)
    tol = default_tol(dtype) if tol is None else tol
    if preconditioner is None:
        preconditioner = JacobiPreconditioner.build(stiffness, mass)
    preconditioner = as_pytree_callable(preconditioner)
    res = _lobpcg_kernel(stiffness, mass, x0, preconditioner, shift, jnp.asarray(tol, dtype),
                         jnp.asarray(maxiter, jnp.int32), k=k)
    if getattr(preconditioner, "handle", None) is not None and not isinstance(res.iterations, jax.core.Tracer):
        # a host-factor preconditioner's factor lives as long as the Python object: eagerly, wait for the
        # (asynchronous) solve here, so a preconditioner built inline in the call cannot be released mid-run
        res = jax.block_until_ready(res)
    return res
