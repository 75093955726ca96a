"""The exact eigenvector VJP's projected, preconditioned CG on the host: NumPy / SciPy, float64, preallocated blocks.

The NumPy twin of :func:`jaxspectral._eigvjp.projected_cg` (the same iteration; see that module for the system it
solves), run inside one host callback on the CPU paths that have a host factor of ``C + s M``. Every block the
iteration touches per step (the iterate, residual, direction, preconditioned residual, the operator's product and
one scratch) lives in six (n, k) buffers allocated once: products write into them (CSR products through SciPy's
``csr_matvecs`` kernel, the projections and deflations as in-place GEMM updates, the solves into a given output),
so an iteration allocates no (n, c) array. Converged columns leave the block: the buffers are then read as
narrower (n, c') arrays. From 4096 rows on, the products run in row parts on the host threads
(:func:`jaxspectral._cholmod.solve_threads`) and the solves in column chunks (:mod:`jaxspectral._cholmod`).

Why: at 115k vertices (k = 50, an HKS loss) the allocating version spent 2.5-4.2 of its 8-9.5 s in the kernel,
faulting in fresh pages for its (n, c) temporaries (above glibc's mmap threshold every one of them is a new
mapping), on the 2-core development VM where a first touch costs up to ~10 ms per MB.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse
from scipy.linalg.blas import dgemm
from threadpoolctl import threadpool_limits

from . import _cholmod

try:  # SciPy's CSR times dense-block kernel, accumulating into a given output (public since SciPy 0.x, unexported)
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover - a SciPy without it falls back to allocating products
    _csr_matvecs = None

__all__ = ["projected_cg_host"]


def _matmul_into(A: Any, x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out = A @ x`` for C-ordered float64 ``x``, ``out`` (n, c): a diagonal (an object with a vector ``d``), a
    SciPy CSR matrix (into ``out``, no temporary) or anything with ``@``."""
    d = getattr(A, "d", None)
    if d is not None:
        return np.multiply(d[:, None], x, out=out)
    if _csr_matvecs is not None and scipy.sparse.issparse(A) and A.format == "csr" and A.dtype == np.float64:
        out[...] = 0.0
        _csr_matvecs(A.shape[0], A.shape[1], x.shape[1], A.indptr, A.indices, A.data, x.ravel(), out.ravel())
        return out
    out[...] = A @ x
    return out


def _sub_left(x: np.ndarray, B: np.ndarray, s: np.ndarray) -> None:
    """``x -= B @ s`` in place for C-ordered ``x`` (n, c) and ``B`` (n, m), ``s`` (m, c): one GEMM on the
    transposed (Fortran) views, no (n, c) temporary."""
    out = dgemm(-1.0, np.asfortranarray(s), B.T, 1.0, x.T, trans_a=1, overwrite_c=True)
    if not np.shares_memory(out, x):  # the wrapper copied (it does not for a C-ordered float64 x)
        x.T[...] = out


RESIDUAL_GATE = 100.0  # residuals within this factor of the threshold are measured projected (see
# jaxspectral._eigvjp.projected_cg)

_PAR_MIN_ROWS = 4096  # fewer rows: one thread (the hand-offs would cost more than the parts gain)


class _Rows:
    """Row parts of the iteration's tall work on the host threads (:func:`jaxspectral._cholmod.solve_threads`):
    the CSR products (SciPy's kernel releases the GIL: 115k rows x 50 columns, 24 -> 16 ms on 2 threads), the
    projections' and deflations' GEMMs (NumPy's ``matmul`` releases it). The (n, *) updates go through the
    scratch block, so no part allocates an (n, c) array."""

    def __init__(self, n: int, threads: int):
        self.t = max(1, threads)
        self.parts = [(n * i // self.t, n * (i + 1) // self.t) for i in range(self.t)]

    def run(self, fn) -> list:
        """``[fn(i, lo, hi) for each part]``, the first on the calling thread."""
        return _cholmod.run_parts(fn, [(i, lo, hi) for i, (lo, hi) in enumerate(self.parts)])

    def sum(self, fn) -> np.ndarray:
        return functools.reduce(np.add, self.run(fn))

    def rows_of(self, A: Any) -> list:
        """``A``'s row blocks (a sparse matrix as CSR sliced once, a diagonal's vector), one per part."""
        if self.t == 1:
            return [A]
        d = getattr(A, "d", None)
        if d is not None:
            return [_Diag(d[lo:hi]) for lo, hi in self.parts]
        A = scipy.sparse.csr_matrix(A)
        return [A[lo:hi] for lo, hi in self.parts]


def _row_sliceable(A: Any) -> bool:
    return getattr(A, "d", None) is not None or scipy.sparse.issparse(A)


class _Diag:
    def __init__(self, d: np.ndarray):
        self.d = d


class _Blocks:
    """Six (n, k) buffers read as C-ordered (n, c) arrays for the current number ``c`` of live columns."""

    def __init__(self, n: int, k: int):
        self.n = n
        self.flat = [np.empty(n * k) for _ in range(6)]
        self.c = k

    def view(self, i: int, c: int | None = None) -> np.ndarray:
        c = self.c if c is None else c
        return self.flat[i][: self.n * c].reshape(self.n, c)

    def keep(self, active: np.ndarray, slots: tuple[int, ...]) -> None:
        """Keep only the ``active`` columns of the buffers ``slots``: each is gathered into one of the other
        (free) buffers, which then takes its slot (no temporary)."""
        idx = np.flatnonzero(active)
        c2 = idx.size
        free = [i for i in range(len(self.flat)) if i not in slots]
        for i, j in zip(slots, free, strict=False):
            np.take(self.view(i), idx, axis=1, out=self.view(j, c2))
            self.flat[i], self.flat[j] = self.flat[j], self.flat[i]
        self.c = c2


def projected_cg_host(
    C: Any,
    M: Any,
    evals: np.ndarray,
    evecs: np.ndarray,
    rhs: np.ndarray,
    solve: Callable[..., np.ndarray],
    tol: float,
    maxiter: int,
    deflation: np.ndarray | None = None,
    threads: int | None = None,
) -> tuple[np.ndarray, int, np.ndarray]:
    """NumPy twin of :func:`jaxspectral._eigvjp.projected_cg` (the same iteration, float64) for a host
    preconditioner.

    Parameters
    ----------
    C, M : SciPy sparse matrices (n, n), or a diagonal ``M`` as an object with a vector attribute ``d``
        Stiffness and mass.
    evals : (k,) array
        The eigenvalues ``lambda_i`` of the shifted systems ``(C - lambda_i M) w_i = rhs_i``.
    evecs : (n, k) array
        ``Phi`` (``M``-orthonormal): the iterates stay in ``{w : Phi^T M w = 0}``.
    rhs : (n, k) array
        Right-hand sides (in the range of the projection's transpose).
    solve : callable
        ``solve(R, out=None)``: ``(C + s M)^{-1} R`` for a C-ordered (n, c) float64 block, written into ``out``
        when given (see :meth:`jaxspectral._factor.HostFactor.solve`).
    tol : float
        Relative residual per column.
    maxiter : int
        Iteration cap.
    deflation : (n, g) array, optional
        Next Ritz vectors; the directions are kept A-orthogonal to them (deflated CG).
    threads : int, optional
        Host threads for the row parts of the products (default :func:`jaxspectral._cholmod.solve_threads`
        from 4096 rows on, else 1); the result is the same up to the order of floating-point sums.

    Returns
    -------
    w : (n, k) float64
        The solutions, projected.
    iterations : int
    converged : (k,) bool
    """
    n = np.shape(evecs)[0]
    if threads is None:
        threads = _cholmod.solve_threads() if n >= _PAR_MIN_ROWS else 1
    if not (_row_sliceable(C) and _row_sliceable(M)):  # another operator: its products stay whole
        threads = 1
    if threads > 1:
        # the row parts run on one BLAS thread each: with OpenBLAS's own threads under each of them the 2-core
        # machine ran 4 threads on 2 cores (115k vertices, k = 50, an HKS loss: value and gradient 13.6 s with
        # the default BLAS threads against 10.4 s with one, 2026-12-25)
        with threadpool_limits(1, user_api="blas"):
            return _projected_cg(C, M, evals, evecs, rhs, solve, tol, maxiter, deflation, threads)
    return _projected_cg(C, M, evals, evecs, rhs, solve, tol, maxiter, deflation, threads)


def _projected_cg(C, M, evals, evecs, rhs, solve, tol, maxiter, deflation, threads):
    evals = np.asarray(evals, np.float64)
    U = np.ascontiguousarray(evecs, np.float64)
    n, k = U.shape
    rows = _Rows(n, threads)
    par = rows.t > 1
    MU = np.ascontiguousarray(_matmul_into(M, U, np.empty_like(U)))
    B = _Blocks(n, k)
    W, R, P, Z, AP, T = range(6)

    def sub_left(x, Bm, s):  # x -= Bm @ s in place, (n, c) C-ordered x (never the scratch block T)
        if not par:
            _sub_left(x, Bm, s)
            return
        # T holds no live data between the operator's products and the updates that use it
        tmp = B.view(T, x.shape[1]) if x.shape[1] <= k else np.empty_like(x)

        def part(i, lo, hi):
            np.matmul(Bm[lo:hi], s, out=tmp[lo:hi])
            np.subtract(x[lo:hi], tmp[lo:hi], out=x[lo:hi])

        rows.run(part)

    def tn(A, x):  # A^T x for (n, *) arrays
        return A.T @ x if not par else rows.sum(lambda i, lo, hi: A[lo:hi].T @ x[lo:hi])

    def proj(x):  # x -= U (MU^T x), in place
        sub_left(x, U, tn(MU, x))
        return x

    C_rows, M_rows = rows.rows_of(C), rows.rows_of(M)

    def rnorms(r, th):  # the residuals' norms, projected near the threshold (as jaxspectral._eigvjp.projected_cg)
        rn = np.sqrt(np.einsum("ij,ij->j", r, r))
        near = np.flatnonzero((rn > th) & (rn <= RESIDUAL_GATE * th))
        if near.size:
            rs = r[:, near]
            rs -= MU @ (U.T @ rs)
            rn[near] = np.sqrt(np.einsum("ij,ij->j", rs, rs))
        return rn

    def op(x, lam, out):  # out = C x - (M x) diag(lam)
        tmp = B.view(T)

        def part(i, lo, hi):
            _matmul_into(C_rows[i], x, out[lo:hi])
            _matmul_into(M_rows[i], x if not isinstance(M_rows[i], _Diag) else x[lo:hi], tmp[lo:hi])
            tmp[lo:hi] *= lam[None, :]
            out[lo:hi] -= tmp[lo:hi]

        if par:
            rows.run(part)
        else:
            _matmul_into(C, x, out)
            _matmul_into(M, x, tmp)
            tmp *= lam[None, :]
            out -= tmp
        return out

    b = np.asarray(rhs, np.float64)
    bnorm = np.linalg.norm(b, axis=0)
    thresh = tol * np.where(bnorm > 0, bnorm, 1.0)
    live = bnorm > 0
    w_out = np.zeros((n, k))
    rnorm = bnorm.copy()
    r = B.view(R)
    r[...] = b
    w = B.view(W)
    w[...] = 0.0
    if deflation is not None:
        Zd = np.ascontiguousarray(deflation, np.float64)
        Zd = proj(Zd.copy())
        CZ = np.ascontiguousarray(C @ Zd)
        MZ = np.ascontiguousarray(M @ Zd)
        zc, zm = Zd.T @ CZ, Zd.T @ MZ
        E = 0.5 * (zc + zc.T)[None] - evals[:, None, None] * (0.5 * (zm + zm.T))[None]
        E = np.where(live[:, None, None], E, np.eye(Zd.shape[1])[None])
        E_inv = np.linalg.inv(E)

        def coef(y, cols):  # E_i^{-1} y_i per column i, y (g, c)
            return np.einsum("kgh,hk->gk", E_inv[cols], y)

        def deflate_from(x, z, cols):  # x -= Z E_i^{-1} Z^T A_i z_i: the A_i-orthogonal projection of z on span(Z)
            sub_left(x, Zd, coef(tn(CZ, z) - tn(MZ, z) * evals[None, cols], cols))

        allc = np.arange(k)
        sub_left(w, Zd, -coef(tn(Zd, b), allc))  # w = Z E^{-1} Z^T b
        r -= op(w, evals, B.view(AP))
        r[:, ~live] = 0.0
        rnorm = rnorms(r, thresh)
    else:
        def deflate_from(x, z, cols):
            return None

    cols = np.arange(k)
    it = 0
    active = rnorm > thresh
    if not active.all():
        w_out[:, ~active] = w[:, ~active]
        B.keep(active, (W, R))
        cols = cols[active]
    if cols.size:
        r, z = B.view(R), B.view(Z)
        proj(solve(r, out=z))
        p = B.view(P)
        p[...] = z
        deflate_from(p, z, cols)
        rz = np.einsum("ij,ij->j", r, z)
    going = np.ones(cols.size, bool)  # columns of the block still iterating
    while cols.size and it < maxiter:
        w, r, p, ap, tmp = B.view(W), B.view(R), B.view(P), B.view(AP), B.view(T)
        lam = evals[cols]
        op(p, lam, ap)
        pap = np.einsum("ij,ij->j", p, ap)
        alpha = np.where(going & (pap > 0), rz / np.where(pap > 0, pap, 1.0), 0.0)
        w += np.multiply(p, alpha[None, :], out=tmp)
        r -= np.multiply(ap, alpha[None, :], out=tmp)
        it += 1
        rn = rnorms(r, thresh[cols])
        rnorm[cols[going]] = rn[going]  # converged columns kept in the block do not move (alpha = beta = 0)
        going &= rn > thresh[cols]
        if not going.any():
            break
        done = ~going
        if done.sum() >= max(1, cols.size // 8):
            # converged columns leave the block once there are enough of them to pay for the gathers (a solve
            # costs ~5 ms per column at 115k vertices, the three gathers ~60 ms)
            w_out[:, cols[done]] = w[:, done]
            B.keep(going, (W, R, P))
            cols, rz, going = cols[going], rz[going], going[going]
            w, r, p = B.view(W), B.view(R), B.view(P)
        z = B.view(Z)
        proj(solve(r, out=z))
        rz_new = np.einsum("ij,ij->j", r, z)
        beta = np.where(going & (rz != 0), rz_new / np.where(rz != 0, rz, 1.0), 0.0)
        p *= beta[None, :]
        p += z
        deflate_from(p, z, cols)
        rz = rz_new
    if cols.size:
        w_out[:, cols] = B.view(W)
    return proj(w_out), it, rnorm <= thresh
