"""Smallest eigenpairs of ``C phi = lambda M phi``: dense, host shift-invert (block Lanczos, or ARPACK through SciPy;
host callbacks) and LOBPCG, all differentiable through one custom VJP (:mod:`jaxspectral._eigvjp`)."""

from __future__ import annotations

import functools
import hashlib
import threading
import warnings
from collections import OrderedDict
from types import ModuleType
from typing import Any, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from jaxtyping import Array, Bool, Float, Int

from ._block_eigsh import block_params, block_shift_invert, is_diagonal
from ._eigvjp import GradientWarning, attach_vjp, cut_cluster, projected_cg_host
from ._factor import factorize_spd
from ._lobpcg import as_pytree_callable, block_size, lobpcg
from ._sparse import SparsityPattern, SymmetricSparse

__all__ = [
    "EigshInfo",
    "HostFactorPreconditioner",
    "complete_cluster_k",
    "default_preconditioner",
    "eigsh",
    "host_shift_invert",
    "relative_residuals",
    "default_shift",
    "DENSE_MAX_N",
    "BLOCK_MIN_K",
]

Method = Literal["auto", "dense", "shift_invert", "block", "arpack", "lobpcg"]
METHODS = ("auto", "dense", "shift_invert", "block", "arpack", "lobpcg")
BLOCK_MIN_K = 48
"""``method="shift_invert"`` (and so ``"auto"`` on the CPU) runs the block solver from this many pairs on, ARPACK
below. Block / ARPACK through ``eigsh`` (best of two calls, one BLAS thread, 2026-12-18 on commit b59995d, a
shared machine): cat (7k vertices) 1.34 / 1.12 / 0.83 / 0.68 at k = 20 / 30 / 50 / 80; the cat subdivided once
(29k) 1.18 / 1.05 / 0.91 at k = 30 / 40 / 50. The crossing lies near k = 45 at both sizes."""
DENSE_MAX_N = 1500
"""``method="auto"`` uses the dense solver (full ``eigh``) up to this many vertices, shift-invert or LOBPCG above."""


class EigshInfo(NamedTuple):
    """Diagnostics of a solve (all JAX arrays, so they pass through ``jit``).

    Attributes
    ----------
    iterations : int array
        LOBPCG iterations; Rayleigh-Ritz cycles (restarts + 1) of the block shift-invert solver; 0 for dense and
        ARPACK (its count of operator applications is not exposed).
    residuals : (k,) float
        Relative residuals ``||C phi - lambda M phi||_2 / ((|lambda| + shift) ||M phi||_2)``, see
        :func:`relative_residuals`.
    converged : (k,) bool
        ``residuals <= tol`` for LOBPCG; finite residuals for dense and ARPACK (run to machine precision); for the
        block shift-invert solver finite residuals and its own test passed (a residual estimate of ``tol / 10``,
        free of the round-off floor of forming ``C phi``).
    block : (n, b) float
        LOBPCG: all ``b = k + guard`` final Ritz vectors (M-orthonormal, guard columns included), the best warm
        start ``x0`` for a nearby problem (cat, k = 100, after a 1e-4-diagonal perturbation: 14 iterations from
        the block against 16 from the k eigenvectors padded with random columns and 20 cold). Block shift-invert:
        the ``k`` eigenvectors then its guard Ritz vectors (``k + 1 + max(8, (k + 1) // 5)`` columns; the exact
        VJP deflates the guard ones), a warm start ``x0`` for the next solve. Dense and ARPACK: the eigenvectors
        (n, k). No derivative flows through it.
    next_eigenvalue : float array
        ``lambda_{k+1}``: exact for dense and the shift-invert methods (one pair more is computed), the Rayleigh
        quotient of the first guard column (an upper bound) for LOBPCG; NaN when ``k = n - 1``.
    split_cluster : bool array
        ``lambda_{k+1}`` lies in the cluster of some kept eigenvalue (within ``gap * max|lambda|``, the VJP's
        cluster rule): ``k`` cuts a repeated eigenvalue, the forward result is fine but gradients through the
        cut cluster's pairs do not exist (the backward pass raises with ``throw=True``, warns otherwise). Round
        ``k`` up with :func:`complete_cluster_k`.
    """

    iterations: Int[Array, ""]
    residuals: Float[Array, " k"]
    converged: Bool[Array, " k"]
    block: Float[Array, "n b"]
    next_eigenvalue: Float[Array, ""]
    split_cluster: Bool[Array, ""]


def default_shift(M: SymmetricSparse, C: SymmetricSparse | None = None) -> Array:
    """Nullspace shift: ``max(0.01 * 4 pi / area, 1000 eps trace(C) / trace(M))``.

    The first term is 1% of Weyl's estimate of ``lambda_1`` (``area = sum(M)``), so the shift scales with the
    mesh. The second (used when ``C`` is given) is the round-off floor of applying ``C`` in the working
    precision; it only matters in float32, where it keeps the zero eigenvalue's relative residual meaningful.
    """
    area = jnp.sum(M.diag) + 2.0 * jnp.sum(M.offdiag)
    shift = 0.01 * 4.0 * jnp.pi / area
    if C is not None:
        floor = 1e3 * jnp.finfo(C.dtype).eps * jnp.sum(C.diag) / jnp.sum(M.diag)
        shift = jnp.maximum(shift, floor)
    return shift


def relative_residuals(
    C: SymmetricSparse, M: SymmetricSparse, evals: Float[Array, " k"], evecs: Float[Array, "n k"], shift=None
) -> Float[Array, " k"]:
    """``||C phi_i - lambda_i M phi_i||_2 / ((|lambda_i| + shift) ||M phi_i||_2)`` per pair.

    The residual relative to the eigenvalue of the shifted problem ``(C + shift M) phi = (lambda + shift) M phi``;
    ``shift`` defaults to :func:`default_shift` (of ``M`` and ``C``) so the zero eigenvalue gets a meaningful
    scale.
    """
    shift = default_shift(M, C) if shift is None else shift
    mphi = M @ evecs
    r = C @ evecs - mphi * evals[None, :]
    return jnp.linalg.norm(r, axis=0) / ((jnp.abs(evals) + shift) * jnp.linalg.norm(mphi, axis=0))


def _fix_signs(evecs: Array, xp: ModuleType = jnp) -> Array:
    """Sign convention: in every column, the first (lowest-index) entry whose magnitude is within 0.1% of the
    column's largest magnitude is positive. The tolerance makes the choice stable across solvers on symmetric
    shapes, where the largest magnitude is attained at mirror vertices with opposite signs. ``xp``: ``jax.numpy``
    or ``numpy``."""
    return evecs * _signs(evecs, xp)[None, :]


def _signs(evecs: Array, xp: ModuleType = jnp) -> Array:
    """The column signs (+-1) of :func:`_fix_signs`."""
    a = xp.abs(evecs)
    idx = xp.argmax(a >= (1.0 - 1e-3) * xp.max(a, axis=0, keepdims=True), axis=0)
    s = xp.sign(evecs[idx, xp.arange(evecs.shape[1])])
    return xp.where(s == 0, 1.0, s)


def _host_signs(Y: np.ndarray, rows: int = 4096) -> np.ndarray:
    """:func:`_signs` of a float64 NumPy block ``Y`` (n, p), in row blocks: no (n, p) temporaries (at 115k
    vertices, k = 100, the whole-array version took 0.22-0.27 s, mostly faulting in fresh pages for them)."""
    n, p = Y.shape
    amax = np.zeros(p)
    for lo in range(0, n, rows):
        np.maximum(amax, np.max(np.abs(Y[lo:lo + rows]), axis=0), out=amax)
    thr = (1.0 - 1e-3) * amax
    idx = np.full(p, -1)
    for lo in range(0, n, rows):
        open_ = idx < 0
        if not open_.any():
            break
        hit = np.abs(Y[lo:lo + rows][:, open_]) >= thr[open_]
        found = hit.any(axis=0)
        cols = np.flatnonzero(open_)[found]
        idx[cols] = lo + np.argmax(hit[:, found], axis=0)
    s = np.sign(Y[idx, np.arange(p)])
    return np.where(s == 0, 1.0, s)


def _host_residuals(C: scipy.sparse.csr_matrix, M: scipy.sparse.csr_matrix, evals: np.ndarray, Y: np.ndarray,
                    shift: float, rows: int = 4096) -> np.ndarray:
    """:func:`relative_residuals` on the host (float64), ``rows`` rows at a time: the row block of ``C Y`` reads
    only the rows of ``Y`` its vertices' neighbours hold, so no (n, *) temporary is made (fresh memory is
    expensive on the development VM). A diagonal ``M`` is applied as a vector."""
    n, k = Y.shape
    d = M.diagonal()
    diagonal = is_diagonal(M)
    Cc = C.tocsr()
    Mc = None if diagonal else M.tocsr()
    lam = np.asarray(evals, np.float64)
    num, den = np.zeros(k), np.zeros(k)
    for lo in range(0, n, rows):
        hi = min(lo + rows, n)
        R = Cc[lo:hi] @ Y
        MY = d[lo:hi, None] * Y[lo:hi] if diagonal else Mc[lo:hi] @ Y
        R -= MY * lam[None, :]
        num += np.einsum("ij,ij->j", R, R)
        den += np.einsum("ij,ij->j", MY, MY)
    return np.sqrt(num) / ((np.abs(lam) + shift) * np.sqrt(den))


# -- dense --------------------------------------------------------------------------------------------------------


def _dense_diagonal_mass(Cd: Array, mass_diag: Array, xp: ModuleType = jnp) -> tuple[Array, Array]:
    """All pairs of ``Cd phi = lambda diag(mass_diag) phi`` (dense ``Cd``), ascending, M-orthonormal, through the
    symmetric ``D^-1/2 Cd D^-1/2``; ``xp``: ``jax.numpy`` or ``numpy``."""
    s = 1.0 / xp.sqrt(mass_diag)
    S = Cd * s[:, None] * s[None, :]
    w, U = xp.linalg.eigh(0.5 * (S + S.T))
    return w, U * s[:, None]


def _dense_full(C: SymmetricSparse, M: SymmetricSparse) -> tuple[Array, Array]:
    """All eigenpairs, ascending, M-orthonormal (dense O(n^3); small meshes only)."""
    Cd = C.todense()
    if M.is_diagonal:
        return _dense_diagonal_mass(Cd, M.diag)
    L = jnp.linalg.cholesky(M.todense())
    tmp = jax.scipy.linalg.solve_triangular(L, Cd, lower=True)
    S = jax.scipy.linalg.solve_triangular(L, tmp.T, lower=True)
    w, U = jnp.linalg.eigh(0.5 * (S + S.T))
    return w, jax.scipy.linalg.solve_triangular(L.T, U, lower=False)


# -- shift-invert through SciPy ------------------------------------------------------------------------------------


def _csr(pattern: SparsityPattern, diag: np.ndarray, off: np.ndarray) -> scipy.sparse.csr_matrix:
    n = pattern.n
    r, c = pattern.rows, pattern.cols
    rows = np.concatenate([np.arange(n), r, c])
    cols = np.concatenate([np.arange(n), c, r])
    return scipy.sparse.csr_matrix((np.concatenate([diag, off, off]), (rows, cols)), shape=(n, n))


#: ARPACK's convergence tolerance (relative residual of the shift-inverted Ritz pairs): 0, machine precision. 1e-10
#: would be 25% faster on the cat (128 pairs: 0.60 against 0.80 s, eigenvectors equal to 7e-13) but stops before
#: every copy of a repeated eigenvalue is found: on the icosphere (multiplicities 2l + 1) it returned a wrong
#: 36-pair spectrum (an eigenvalue 38% off: ``tests/test_descriptors.py::test_sphere_shape_dna_and_weyl``).
ARPACK_TOL = 0.0


def _scipy_eigsh(cp, mp, k, sigma, cd, co, md, mo):
    Cs = _csr(cp, np.asarray(cd, np.float64), np.asarray(co, np.float64))
    Ms = _csr(mp, np.asarray(md, np.float64), np.asarray(mo, np.float64))
    # one pair more than asked: lambda_{k+1} tells the VJP whether k cuts a cluster
    extra = 1 if k + 1 < cp.n else 0
    w, U = arpack_shift_invert(Cs, Ms, k + extra, sigma)
    nxt = np.asarray(w[k] if extra else np.nan, cd.dtype)
    return w[:k].astype(cd.dtype), U.astype(cd.dtype), nxt  # U: (n, k + extra), the next vector last


def arpack_shift_invert(
    C: scipy.sparse.spmatrix, M: scipy.sparse.spmatrix, k: int, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` eigenpairs of ``C phi = lambda M phi`` nearest ``sigma < 0`` (the smallest), ascending, by ARPACK
    in shift-invert mode with a sparse Cholesky factor of ``C - sigma M``; float64 NumPy arrays (k,), (n, k).
    The host solve behind ``eigsh(method="arpack")`` (which asks for ``k + 1`` to learn ``lambda_{k+1}``),
    deterministic (fixed start vector), to ARPACK's relative tolerance ``ARPACK_TOL``."""
    n = C.shape[0]
    v0 = np.ones(n) + np.linspace(0.0, 1.0, n)  # deterministic start vector
    # sigma < 0 (checked by eigsh): C - sigma M is positive definite, and a Cholesky factor (CHOLMOD when installed)
    # beats SciPy's LU (SuperLU with COLAMD), whose single-vector solves are ~2-3x slower on mesh Laplacians
    opinv = factorize_spd(C - sigma * M).as_linear_operator()
    w, U = scipy.sparse.linalg.eigsh(C.tocsc(), k=k, M=M.tocsc(), sigma=sigma, which="LM", v0=v0, OPinv=opinv,
                                     tol=ARPACK_TOL)
    order = np.argsort(w)
    return w[order], U[:, order]


def host_shift_invert(
    C: scipy.sparse.spmatrix, M: scipy.sparse.spmatrix, k: int, sigma: float, tol: float = 1e-10
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest eigenpairs of ``C phi = lambda M phi`` by the block shift-invert solver
    (:func:`jaxspectral._block_eigsh.block_shift_invert`, ``sigma < 0``), ascending, M-orthonormal, float64 NumPy
    arrays (k,), (n, k): the host solve behind ``eigsh(method="block")``, with the contract of
    :func:`arpack_shift_invert` (deterministic, signs not fixed), for NumPy pipelines."""
    if not float(sigma) < 0:
        raise ValueError(f"sigma must be negative (got {sigma})")
    C, M = scipy.sparse.csr_matrix(C, dtype=np.float64), scipy.sparse.csr_matrix(M, dtype=np.float64)
    area = float(M.sum())
    res_shift = 0.01 * 4.0 * np.pi / area if area > 0 else 1.0
    r = block_shift_invert(C, M, k, float(sigma), res_shift=res_shift, tol=tol)
    return r.evals[:k].copy(), np.array(r.evecs[:, :k])  # a copy: the solver's vectors view its whole basis


def _shift_invert(C: SymmetricSparse, M: SymmetricSparse, k: int, sigma: float) -> tuple[Array, Array, Array]:
    """ARPACK through a callback: ``(evals (k,), U (n, k + 1) with lambda_{k+1}'s vector last (n, k) when k + 1 =
    n), lambda_{k+1})``."""
    dtype = C.dtype
    n = C.shape[0]
    extra = 1 if k + 1 < n else 0
    out = (jax.ShapeDtypeStruct((k,), dtype), jax.ShapeDtypeStruct((n, k + extra), dtype),
           jax.ShapeDtypeStruct((), dtype))
    fn = functools.partial(_scipy_eigsh, C.pattern, M.pattern, k, sigma)
    return jax.pure_callback(fn, out, C.diag, C.offdiag, M.diag, M.offdiag, vmap_method="sequential")


def _host_block(cp, mp, k, kept, sigma, tol, guard, cd, co, md, mo, neg_sigma, res_shift, x0=None):
    """Host side of ``method="block"``: the factor of ``C - sigma M`` from (or into) the cache, then
    :func:`jaxspectral._block_eigsh.block_shift_invert` for ``k + 1`` pairs (``lambda_{k+1}`` for the VJP) and the
    guard Ritz vectors, which the exact VJP deflates."""
    key = _FACTORS.digest(cp, mp, cd, co, md, mo, neg_sigma)
    factor, lock = _FACTORS.factor(cp, mp, key, cd, co, md, mo, neg_sigma)
    Cs = _csr(cp, np.asarray(cd, np.float64), np.asarray(co, np.float64))
    Ms = _csr(mp, np.asarray(md, np.float64), np.asarray(mo, np.float64))
    nconv = k + 1 if k + 1 < cp.n else k
    with lock:
        r = block_shift_invert(Cs, Ms, nconv, sigma, res_shift=float(res_shift), tol=tol, guard=guard,
                               x0=None if x0 is None else np.asarray(x0, np.float64), factor=factor, split=k)
    dtype = np.asarray(cd).dtype
    # the eigenvectors and the guard vectors as two C-ordered arrays in the solver's basis (float64): the program
    # takes each as an output, with no (n, k) slice of an (n, kept) block (at 115k vertices, k = 100, 92 MB)
    parts = []
    for Y, w in ((r.evecs, k), (r.rest, kept - k)):
        if Y is not None and Y.shape[1] == w and dtype == np.float64:
            parts.append(Y)
        else:
            P = np.zeros((cp.n, w), dtype)
            if Y is not None:
                m = min(w, Y.shape[1])
                P[:, :m] = Y[:, :m]
            parts.append(P)
    evecs, rest = parts
    # the sign convention and the residuals of the returned vectors here, not in the program: on the 115k-vertex
    # cat (k = 100) the program's (n, k) buffers for them cost 2.7 s of first-touch page faults per call on the
    # 2-core development VM, the host's row blocks and column groups no new (n, k) array
    evecs *= _host_signs(evecs)[None, :]
    evals = r.evals[:k].astype(dtype)
    res = _host_residuals(Cs, Ms, evals, evecs, float(res_shift)).astype(dtype)
    nxt = np.asarray(r.evals[k] if nconv > k else np.nan, dtype)
    return (evals, evecs, rest, res, nxt, key, np.asarray(r.restarts, np.int32), np.asarray(r.converged))


def _block_solve(C, M, k, sigma, tol, guard, res_shift, x0):
    n = C.shape[0]
    dtype = C.dtype
    kept = min(block_params(k + 1 if k + 1 < n else k, n, guard)[0], n)
    out = (jax.ShapeDtypeStruct((k,), dtype), jax.ShapeDtypeStruct((n, k), dtype),
           jax.ShapeDtypeStruct((n, kept - k), dtype),
           jax.ShapeDtypeStruct((k,), dtype), jax.ShapeDtypeStruct((), dtype), jax.ShapeDtypeStruct((20,), jnp.uint8),
           jax.ShapeDtypeStruct((), jnp.int32), jax.ShapeDtypeStruct((), jnp.bool_))
    fn = functools.partial(_host_block, C.pattern, M.pattern, k, kept, sigma, tol, guard)
    neg_sigma = jnp.asarray(-sigma, dtype)
    args = (C.diag, C.offdiag, M.diag, M.offdiag, neg_sigma, jnp.asarray(res_shift, dtype))
    if x0 is not None:
        args = args + (jax.lax.stop_gradient(jnp.asarray(x0, dtype)),)
    evals, evecs, rest, res, nxt, key, restarts, ok = jax.pure_callback(fn, out, *args, vmap_method="sequential")
    return evals, evecs, rest, res, nxt, key, restarts, ok, neg_sigma


class _FactorCache:
    """Host factors of ``C + shift M`` keyed by a SHA-1 digest of the patterns and values, least recently used
    first out; thread-safe (one lock for the store, one per factor for its solves), since callbacks of sharded or
    threaded programs run concurrently.

    The digest is computed once per solve (:meth:`digest`, one callback before an LOBPCG loop or a backward CG),
    not on every application: :meth:`solve` receives it with the values, which it reads only to refactorise an
    evicted entry. It keeps at least ``size`` factors and more while their matrices have at most ``max_rows`` rows
    in all: a ``vmap`` of B meshes (callbacks run one batch member after the other) needs B factors at once, or
    every CG / LOBPCG iteration of the backward pass refactorises every mesh (measured: B = 5 icospheres, 121
    factorisations instead of 10 with a 4-entry cache)."""

    def __init__(self, size: int = 4, max_rows: int = 200_000):
        self.size = size
        self.max_rows = max_rows
        self.store: OrderedDict[bytes, tuple[Any, int, threading.Lock]] = OrderedDict()
        self.lock = threading.Lock()
        self.n_digests = 0  # digests computed so far (tests count them)

    def _over(self) -> bool:
        return len(self.store) > self.size and sum(e[1] for e in self.store.values()) > self.max_rows

    def digest(self, cp, mp, cd, co, md, mo, shift) -> np.ndarray:
        """SHA-1 (20 bytes, uint8) of the patterns, dtype and values of ``C + shift M``."""
        h = hashlib.sha1(f"{cp._digest}/{mp._digest}/{np.asarray(cd).dtype}".encode())
        for a in (cd, co, md, mo, shift):
            h.update(np.ascontiguousarray(a).tobytes())
        with self.lock:
            self.n_digests += 1
        return np.frombuffer(h.digest(), np.uint8).copy()

    def solve(self, cp, mp, key, cd, co, md, mo, shift, R):
        factor, lock = self.factor(cp, mp, key, cd, co, md, mo, shift)
        R = np.asarray(R)
        with lock:
            return factor.solve(R).astype(R.dtype)

    def factor(self, cp, mp, key, cd, co, md, mo, shift):
        """``(HostFactor, lock)`` of ``C + shift M`` under digest ``key``, factorised on a miss."""
        key = np.asarray(key, np.uint8).tobytes()
        with self.lock:
            entry = self.store.get(key)
            if entry is not None:
                self.store.move_to_end(key)
        if entry is None:
            A = _csr(cp, np.asarray(cd, np.float64), np.asarray(co, np.float64))
            A = A + float(shift) * _csr(mp, np.asarray(md, np.float64), np.asarray(mo, np.float64))
            new = (factorize_spd(A), A.shape[0], threading.Lock())
            with self.lock:
                entry = self.store.setdefault(key, new)  # a concurrent miss may have stored it first
                while self._over():
                    self.store.popitem(last=False)
        return entry[0], entry[2]


_FACTORS = _FactorCache()


def _factor_key(C: SymmetricSparse, M: SymmetricSparse, shift: Array) -> Array:
    fn = functools.partial(_FACTORS.digest, C.pattern, M.pattern)
    return jax.pure_callback(fn, jax.ShapeDtypeStruct((20,), jnp.uint8), C.diag, C.offdiag, M.diag, M.offdiag,
                             shift, vmap_method="sequential")


def _host_shifted_solve(aux, R: Array) -> Array:
    """``(C + shift M)^{-1} R`` by a cached host factorisation, ``aux = (C, M, shift, key)``."""
    C, M, shift, key = aux
    fn = functools.partial(_FACTORS.solve, C.pattern, M.pattern)
    return jax.pure_callback(
        fn, jax.ShapeDtypeStruct(R.shape, R.dtype), key, C.diag, C.offdiag, M.diag, M.offdiag, shift, R,
        vmap_method="sequential",
    )


def _apply_preconditioner(preconditioner, R: Array) -> Array:
    return preconditioner(R)


class HostFactorPreconditioner(eqx.Module):
    """``R -> (C + shift M)^{-1} R`` by a host sparse Cholesky factorisation made inside the host callback and
    cached by a digest of the matrix values: works under ``jit`` (no concrete values needed at build time),
    survives as long as the values do, and refactors only when they change. CPU default of LOBPCG and of the
    exact VJP.

    ``key`` is the digest; :meth:`prepare` computes it (one callback) so that repeated applications, an LOBPCG
    loop or a backward CG, do not rehash the values. Without it every application hashes them first.
    """

    C: SymmetricSparse
    M: SymmetricSparse
    shift: Array
    key: Array | None = None

    def prepare(self) -> HostFactorPreconditioner:
        """The same preconditioner with its factor key computed (a no-op when it already has one)."""
        if self.key is not None:
            return self
        return HostFactorPreconditioner(self.C, self.M, self.shift, _factor_key(self.C, self.M, self.shift))

    def __call__(self, R: Array) -> Array:
        p = self.prepare()
        return _host_shifted_solve((p.C, p.M, p.shift, p.key), R)

    def projected_cg(self, evals: Array, evecs: Array, rhs: Array, tol: float, maxiter: int,
                     deflation: Array | None = None) -> tuple[Array, Array, Array]:
        """The exact VJP's projected CG preconditioned by this factor, run on the host in one callback
        (:func:`jaxspectral._eigvjp.projected_cg_host`, float64): same arguments (``C``, ``M`` are this
        preconditioner's) and returns ``(w, iterations, converged)`` as :func:`jaxspectral._eigvjp.projected_cg`."""
        p = self.prepare()
        out = (jax.ShapeDtypeStruct(rhs.shape, rhs.dtype), jax.ShapeDtypeStruct((), jnp.int32),
               jax.ShapeDtypeStruct((rhs.shape[1],), jnp.bool_))
        fn = functools.partial(_host_projected_cg, p.C.pattern, p.M.pattern, float(tol), int(maxiter))
        args = (p.key, p.C.diag, p.C.offdiag, p.M.diag, p.M.offdiag, p.shift, evals, evecs, rhs)
        if deflation is not None:
            args = args + (deflation,)
        return jax.pure_callback(fn, out, *args, vmap_method="sequential")


def _host_projected_cg(cp, mp, tol, maxiter, key, cd, co, md, mo, shift, evals, evecs, rhs, deflation=None):
    """Host side of :meth:`HostFactorPreconditioner.projected_cg`: the cached factor of ``C + shift M`` and CSR
    copies of ``C`` and ``M`` (a diagonal ``M`` as a vector product)."""
    factor, lock = _FACTORS.factor(cp, mp, key, cd, co, md, mo, shift)
    Cs = _csr(cp, np.asarray(cd, np.float64), np.asarray(co, np.float64))
    if mp.is_diagonal:
        Ms = _Diagonal(np.asarray(md, np.float64))
    else:
        Ms = _csr(mp, np.asarray(md, np.float64), np.asarray(mo, np.float64))

    def solve(R, out=None):
        with lock:
            return factor.solve(R, out=out)

    w, it, conv = projected_cg_host(Cs, Ms, np.asarray(evals), np.asarray(evecs), np.asarray(rhs), solve, tol, maxiter,
                                    None if deflation is None else np.asarray(deflation))
    return w.astype(np.asarray(rhs).dtype), np.asarray(it, np.int32), np.asarray(conv)


class _Diagonal:
    """A diagonal matrix applied as ``d[:, None] * X``, without a sparse product."""

    def __init__(self, d: np.ndarray):
        self.d = d

    def __matmul__(self, X: np.ndarray) -> np.ndarray:
        return self.d[:, None] * X if X.ndim == 2 else self.d * X


# -- checks ----------------------------------------------------------------------------------------------------------


def _check_args(C: Any, M: Any, k: Any, method: str) -> None:
    if not isinstance(C, SymmetricSparse) or not isinstance(M, SymmetricSparse):
        raise TypeError(
            f"stiffness and mass must be SymmetricSparse (from jaxspectral.laplacian); got {type(C).__name__}, "
            f"{type(M).__name__}"
        )
    if C.shape != M.shape:
        raise ValueError(f"stiffness {C.shape} and mass {M.shape} differ in shape")
    n = C.shape[0]
    if not isinstance(k, int | np.integer) or isinstance(k, bool):
        raise TypeError(f"k must be a Python int (static), got {type(k).__name__}")
    if not 1 <= k < n:
        raise ValueError(f"k must satisfy 1 <= k < n = {n}; got k = {k}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(map(repr, METHODS))}")
    concrete = not any(isinstance(x, jax.core.Tracer) for x in (C.diag, C.offdiag, M.diag, M.offdiag))
    if concrete:
        # one fused device reduction and one transfer of six flags; the host copies below only on failure
        ok = np.asarray(_input_flags(C.diag, C.offdiag, M.diag, M.offdiag))
        if ok.all():
            return
        for i, (name, arr) in enumerate((("stiffness diagonal", C.diag), ("stiffness off-diagonal", C.offdiag),
                                         ("mass diagonal", M.diag), ("mass off-diagonal", M.offdiag))):
            if ok[i]:
                continue
            a = np.asarray(arr)
            bad = np.flatnonzero(~np.isfinite(a))
            raise ValueError(f"{name} entry {bad[0]} is {a[bad[0]]} ({bad.size} non-finite): check the vertex "
                             "coordinates (jaxspectral.Mesh validates them) and degenerate faces")
        if not ok[4]:
            md = np.asarray(M.diag)
            bad = np.flatnonzero(~(md > 0))
            raise ValueError(
                f"mass matrix is not positive definite: diagonal entry {bad[0]} is {md[bad[0]]} ({bad.size} "
                "non-positive); unreferenced vertices? see Mesh.remove_unreferenced()"
            )
        cd = np.asarray(C.diag)
        bad = np.flatnonzero(cd < 0)
        raise ValueError(
            f"stiffness is not positive semi-definite: diagonal entry {bad[0]} is {cd[bad[0]]} < 0; pass the "
            "PSD stiffness (jaxspectral.laplacian, i.e. -igl.cotmatrix), not the negative cotangent matrix"
        )


@jax.jit
def _input_flags(cd: Array, co: Array, md: Array, mo: Array) -> Array:
    """Finite stiffness diagonal / off-diagonal, finite mass diagonal / off-diagonal, positive mass diagonal,
    non-negative stiffness diagonal: the eager value checks of :func:`eigsh` as one device reduction."""
    fin = [jnp.all(jnp.isfinite(a)) for a in (cd, co, md, mo)]
    return jnp.stack(fin + [jnp.all(md > 0), jnp.all(cd >= 0)])


def _choose(method: str, n: int, x0) -> str:
    if method != "auto":
        return method
    if n <= DENSE_MAX_N:
        return "dense"
    if jax.default_backend() == "cpu":
        return "shift_invert"
    return "lobpcg"


# -- entry points ------------------------------------------------------------------------------------------------------


def eigsh(
    stiffness: SymmetricSparse,
    mass: SymmetricSparse,
    k: int,
    method: Method = "auto",
    *,
    x0: Float[Array, "n b"] | None = None,
    sigma: float = -0.01,
    tol: float | None = None,
    maxiter: int = 500,
    preconditioner: Any = None,
    guard: int | None = None,
    vjp: Literal["exact", "truncated"] = "exact",
    gap: float | None = None,
    return_info: bool = False,
    throw: bool = True,
) -> tuple[Float[Array, " k"], Float[Array, "n k"]] | tuple[Float[Array, " k"], Float[Array, "n k"], EigshInfo]:
    r"""The ``k`` smallest eigenpairs of ``stiffness @ phi = lambda * mass @ phi``, differentiable.

    Parameters
    ----------
    stiffness, mass : SymmetricSparse, shape (n, n)
        PSD stiffness ``C`` and positive definite mass ``M`` (e.g. from :func:`jaxspectral.laplacian`).
    k : int
        Number of pairs (static), ``1 <= k < n``.
    method : {"auto", "dense", "shift_invert", "block", "arpack", "lobpcg"}
        ``"dense"``: full ``eigh`` of ``M^{-1/2} C M^{-1/2}`` (diagonal M) or ``L^{-1} C L^{-T}`` (``M = L L^T``,
        fem mass); O(n^3), for small meshes. ``"shift_invert"``: the host shift-invert solver, ``"block"`` for
        ``k >=`` :data:`BLOCK_MIN_K`, else ``"arpack"``. ``"block"``: thick-restart block Lanczos on
        ``(C - sigma M)^{-1} M`` with a sparse Cholesky factor (CHOLMOD from ``cholespy``), multi-right-hand-side
        solves and BLAS-3 orthogonalisation on the host threads (``$JAXSPECTRAL_SOLVE_THREADS``, default the
        usable cores up to 4), through a host callback (float64 on the host;
        :mod:`jaxspectral._block_eigsh`); warm-startable with ``x0``. ``"arpack"``: SciPy ``eigsh(C, k, M, sigma)``
        (ARPACK, single-vector Lanczos) with the same factor as ``OPinv``, the previous shift-invert path.
        ``"lobpcg"``: the JAX LOBPCG solver (runs on any device; warm-startable with ``x0``). ``"auto"``: dense
        for ``n <=`` :data:`DENSE_MAX_N`, else shift-invert on the CPU backend, else LOBPCG.
    x0 : (n, b) array, optional
        Starting block (e.g. the previous optimisation step's eigenvectors, or ``info.block``): LOBPCG's initial
        iterate (``b >= k``), or the block shift-invert solver's start (a random mix of its columns opens the
        Krylov space inside the previous eigenspace). Ignored by dense and ARPACK.
    sigma : float
        Shift of the shift-invert methods (the field's standard -0.01); must be negative (``C`` is singular, and
        shift-invert returns the eigenvalues nearest ``sigma``). The exact VJP reuses the factor of
        ``C - sigma M`` with method ``"block"``.
    tol : float, optional
        Convergence tolerance on :func:`relative_residuals` (default 1e-9 float64, 1e-2 float32: the float32
        round-off floor of the residual is about ``eps lambda_max(M^-1 C) / lambda_i``, 3e-3 to 7e-3 for LOBPCG on a
        7k-vertex scan, where eigenvalues are then within ~1e-4 relative).
    maxiter : int
        LOBPCG iteration cap.
    preconditioner : pytree callable, optional
        LOBPCG preconditioner approximating ``(C + s M)^{-1}`` on (n, b) blocks (default: host factorisation on
        CPU, AMG V-cycle on accelerators). One holding a host factor (:class:`jaxspectral.FactorizedPreconditioner`)
        must stay alive until the backward pass has run: the exact VJP reuses it.
    guard : int, optional
        LOBPCG guard vectors (default ``max(10, k // 5)``, fewer when ``3 (k + guard) > n``).
    vjp : {"exact", "truncated"}
        Eigenvector cotangents with the out-of-subspace term solved (projected CG) or dropped.
    gap : float, optional
        Relative eigenvalue gap below which pairs are treated as one eigenspace in the VJP (default
        ``sqrt(eps)``): see :mod:`jaxspectral._eigvjp`.
    return_info : bool
        Also return :class:`EigshInfo`.
    throw : bool
        Raise (also under ``jit``, via ``equinox.error_if``) if some pair did not converge, and in the backward
        pass if a gradient is undefined or inexact: the loss depends on pairs of a cluster that ``k`` cuts
        (``lambda_{k+1}`` within the ``gap`` rule of a kept eigenvalue), or the exact VJP's projected CG did not
        converge. With ``throw=False``: check ``info.converged`` and ``info.split_cluster``; the backward pass then
        warns (:class:`jaxspectral.GradientWarning`) instead of raising, and so does an eager call whose ``k``
        cuts a cluster.

    Returns
    -------
    evals : (k,) array
        Eigenvalues, ascending.
    evecs : (n, k) array
        ``evecs.T @ mass @ evecs == I``; each column's entry of largest magnitude is positive (ties within 0.1% go
        to the lowest vertex index; within a repeated eigenvalue the basis is arbitrary).
    info : EigshInfo
        Only with ``return_info=True``.

    Notes
    -----
    Gradients never pass through the iterations: all methods share the custom VJP of
    :func:`jaxspectral._eigvjp.attach_vjp`, whose cotangents live on the sparse patterns of ``C`` and ``M``.

    Choose ``k`` at the end of a cluster of equal eigenvalues (symmetric shapes: spheres have multiplicities
    ``2l + 1``) when differentiating: :func:`complete_cluster_k` rounds ``k`` up.

    Input checks: called eagerly, the values are checked (finite, positive mass diagonal, non-negative stiffness
    diagonal) by one device reduction; under ``jit`` / ``vmap`` they cannot be (the values are traced), and
    non-finite input shows up as non-converged pairs (``throw``).

    Examples
    --------
    >>> import jaxspectral as js
    >>> C, M = js.laplacian(js.shapes.icosphere(3))
    >>> evals, evecs = js.eigsh(C, M, 4, method="dense")
    >>> [round(float(x), 1) for x in evals]
    [0.0, 2.0, 2.0, 2.0]
    """
    C, M = stiffness, mass
    _check_args(C, M, k, method)
    tol = (1e-9 if C.dtype == jnp.float64 else 1e-2) if tol is None else float(tol)
    chosen = _choose(method, C.shape[0], x0)
    if chosen == "shift_invert":
        chosen = "block" if k >= BLOCK_MIN_K else "arpack"
    if chosen in ("block", "arpack") and not float(sigma) < 0:
        raise ValueError(f"sigma must be negative (got {sigma}): C is singular, and ARPACK returns the k eigenvalues "
                         "nearest a positive sigma, which are not the k smallest unless sigma <= lambda_(k-1) / 2")
    if x0 is not None:
        if jnp.ndim(x0) != 2 or jnp.shape(x0)[0] != C.shape[0]:
            raise ValueError(f"x0 must be an (n, b) block with n = {C.shape[0]} rows; got shape {jnp.shape(x0)}")
        if not isinstance(x0, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(x0))):  # reduced on device
            raise ValueError("x0 has non-finite entries")
    preconditioner = as_pytree_callable(preconditioner)
    if chosen == "lobpcg" and preconditioner is None and jax.default_backend() != "cpu":
        # the AMG hierarchy is built on the host from concrete values, so outside the compiled solve
        if any(isinstance(x, jax.core.Tracer) for x in (C.diag, C.offdiag, M.diag, M.offdiag)):
            raise ValueError(
                "eigsh(method='lobpcg') under jit/vmap on an accelerator needs a preconditioner built outside the "
                "transformation: pass preconditioner=jaxspectral.AMGPreconditioner.build(C, M) (its hierarchy is "
                "set up on the host from concrete matrices; the values it holds are traced, so one build serves "
                "nearby meshes)"
            )
        preconditioner = default_preconditioner(jax.lax.stop_gradient(C), jax.lax.stop_gradient(M))
    evals, evecs, info = _eigsh_impl(C, M, x0, preconditioner, k=k, chosen=chosen, sigma=float(sigma), tol=tol,
                                     maxiter=int(maxiter), guard=guard, vjp=vjp, gap=gap, throw=throw,
                                     want_block=bool(return_info))
    if not throw and not isinstance(info.split_cluster, jax.core.Tracer) and bool(info.split_cluster):
        warnings.warn(
            f"k = {k} ends inside a cluster of repeated eigenvalues (lambda_{k + 1} = "
            f"{float(info.next_eigenvalue):.6g} equals a kept one): the eigenpairs are fine, but gradients through "
            f"the cut cluster's pairs do not exist; k = {k} -> jaxspectral.complete_cluster_k(...) gives a k that "
            "ends a cluster", GradientWarning, stacklevel=2)
    if return_info:
        return evals, evecs, info
    return evals, evecs


@eqx.filter_jit
def _eigsh_impl(C, M, x0, preconditioner, *, k, chosen, sigma, tol, maxiter, guard, vjp, gap, throw,
                want_block=True):
    """The solve of :func:`eigsh` after argument checks, compiled as one program per shape and method (arrays
    traced, everything else static), so eager callers do not pay op-by-op dispatch and compilation.
    ``want_block=False``: ``info.block`` is None (the caller drops the info), so the program holds no (n, b)
    output beside the eigenvectors (the block solver's is their concatenation with its guard vectors)."""
    n = C.shape[0]
    dtype = C.dtype
    Cs, Ms = jax.lax.stop_gradient(C), jax.lax.stop_gradient(M)
    shift = default_shift(Ms, Cs)
    iterations = jnp.asarray(0)
    block = None
    deflation = None
    ok = jnp.asarray(True)
    if chosen == "dense":
        w_all, U_all = _dense_full(Cs, Ms)
        evals, evecs = w_all[:k], U_all[:, :k]
        next_eval = w_all[k]
        vjp_prec, aux = "dense", (w_all, U_all)
    elif chosen == "block":
        evals, evecs, rest, residuals, next_eval, key, iterations, ok, neg_sigma = _block_solve(
            Cs, Ms, k, sigma, tol / 10, guard, shift, x0)  # signs fixed and residuals computed on the host
        # the backward pass solves with the forward's factor of C - sigma M (the cache holds it under ``key``) and
        # deflates the guard Ritz vectors
        vjp_prec, aux = _apply_preconditioner, HostFactorPreconditioner(Cs, Ms, neg_sigma, key)
        deflation = rest if rest.shape[1] else None
        block = jnp.concatenate([evecs, rest], axis=1) if want_block else None
    elif chosen == "arpack":
        evals, U, next_eval = _shift_invert(Cs, Ms, k, sigma)
        evecs = U[:, :k]
        # the backward pass keys the factor once (prepare) and reuses it across its CG iterations, and deflates
        # the (k+1)-th eigenvector, which ARPACK computed anyway (the gap to it is the one that slows CG most)
        vjp_prec, aux = _apply_preconditioner, HostFactorPreconditioner(Cs, Ms, jnp.asarray(shift))
        deflation = U[:, k:] if U.shape[1] > k else None
    else:
        if preconditioner is None:
            preconditioner = default_preconditioner(Cs, Ms, shift)
        if hasattr(preconditioner, "prepare"):
            preconditioner = preconditioner.prepare()  # once, not per LOBPCG iteration (and reused by the VJP)
        b = block_size(k, n, guard)
        if x0 is None:
            x0 = jax.random.normal(jax.random.key(0), (n, b), dtype)
        elif x0.shape[1] < b:
            extra = jax.random.normal(jax.random.key(1), (n, b - x0.shape[1]), dtype)
            x0 = jnp.concatenate([jnp.asarray(x0, dtype), extra], axis=1)
        res = lobpcg(Cs, Ms, jax.lax.stop_gradient(jnp.asarray(x0, dtype)), k, preconditioner=preconditioner,
                     shift=shift, tol=tol, maxiter=maxiter)
        evals, evecs, iterations, block = res.eigenvalues, res.eigenvectors, res.iterations, res.block
        if block.shape[1] > k:  # the first guard column's Rayleigh quotient: an upper bound on lambda_{k+1}
            g = block[:, k]
            next_eval = jnp.vdot(g, Cs @ g) / jnp.vdot(g, Ms @ g)
        else:
            next_eval = jnp.asarray(jnp.nan, dtype)
        vjp_prec, aux = _apply_preconditioner, preconditioner
        deflation = block[:, k:] if block.shape[1] > k else None
    if chosen != "block":
        evecs = _fix_signs(evecs)
        residuals = relative_residuals(Cs, Ms, evals, evecs, shift)
    if not want_block:
        block = None
    elif block is None:
        block = evecs
    if block is not None:
        block = jax.lax.stop_gradient(block)
    # dense eigh and ARPACK shift-invert (run to machine precision, raising itself if it does not converge) are
    # not iterated to ``tol``: their residual floor grows with n (1.1e-9 at 115k vertices), so only non-finite
    # output counts as failure; ``info.residuals`` reports the attained accuracy
    # the block solver stops on its residual estimate (tol / 10), which carries no round-off from forming C phi
    converged = jnp.isfinite(residuals) & ok if chosen in ("dense", "block", "arpack") else residuals <= tol
    if throw:
        evals = eqx.error_if(
            evals, ~jnp.all(converged),
            f"eigsh(method={chosen!r}) did not converge to tol={tol:g} for every pair: raise maxiter, use a "
            "better preconditioner, or pass throw=False and inspect info.converged",
        )
    next_eval = jax.lax.stop_gradient(next_eval)
    vjp_gap = float(np.sqrt(jnp.finfo(dtype).eps)) if gap is None else float(gap)
    split = jnp.any(cut_cluster(jax.lax.stop_gradient(evals), next_eval, vjp_gap))
    evals, evecs = attach_vjp(C, M, evals, evecs, mode=vjp, gap=vjp_gap, preconditioner=vjp_prec, aux=aux,
                              next_eval=next_eval, throw=throw, deflation=deflation)
    info = EigshInfo(iterations, residuals, converged, block, next_eval, split)
    return evals, evecs, info


def default_preconditioner(C: SymmetricSparse, M: SymmetricSparse, shift=None):
    """LOBPCG default: :class:`HostFactorPreconditioner` on the CPU backend; elsewhere an algebraic multigrid
    V-cycle in JAX (:class:`jaxspectral.AMGPreconditioner`, hierarchy built on the host, so it needs concrete
    matrices: outside ``jit``)."""
    shift = default_shift(M, C) if shift is None else shift
    if jax.default_backend() == "cpu":
        return HostFactorPreconditioner(C, M, jnp.asarray(shift))
    from ._precond import AMGPreconditioner

    return AMGPreconditioner.build(C, M)


def complete_cluster_k(evals: Any, k: int, gap: float | None = None) -> int:
    """The smallest ``k' >= k`` that does not cut a cluster of (numerically) equal eigenvalues.

    Gradients through eigenpairs need ``lambda_{k'} < lambda_{k'+1}`` beyond the VJP's cluster rule
    (``|lambda_i - lambda_j| <= gap * max|lambda|``, see :func:`eigsh`). Compute a few pairs more than you need,
    then ask for the ``k`` to use.

    Parameters
    ----------
    evals : (K,) array
        Ascending eigenvalues with ``K > k`` (e.g. ``eigsh(C, M, k + 10)[0]``).
    k : int
        The number of pairs wanted.
    gap : float, optional
        The relative cluster tolerance (default ``sqrt(eps)`` of the dtype, :func:`eigsh`'s).

    Returns
    -------
    int
        ``k'`` with ``k <= k' < K``.

    Raises
    ------
    ValueError
        If every ``k' < K`` cuts a cluster (compute more eigenvalues).

    Examples
    --------
    >>> import jaxspectral as js
    >>> C, M = js.laplacian(js.shapes.icosphere(2))
    >>> evals, _ = js.eigsh(C, M, 12, method="dense")
    >>> js.complete_cluster_k(evals, 3)  # multiplicities 1, 3, 5 on a sphere
    4
    """
    w = np.asarray(evals)
    if w.ndim != 1:
        raise ValueError(f"evals must be a 1-D array of ascending eigenvalues; got shape {w.shape}")
    if not isinstance(k, int | np.integer) or not 1 <= k < w.size:
        raise ValueError(f"k must be an int with 1 <= k < len(evals) = {w.size}; got {k!r}")
    gap = float(np.sqrt(np.finfo(w.dtype).eps)) if gap is None else float(gap)
    for kk in range(int(k), w.size):
        scale = np.max(np.abs(w[:kk]))
        if abs(w[kk] - w[kk - 1]) > gap * (scale if scale > 0 else 1.0):
            return kk
    raise ValueError(f"every k' in [{k}, {w.size - 1}] cuts a cluster of {w.size} eigenvalues: compute more")
