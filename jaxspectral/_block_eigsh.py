"""Host block eigensolver for the shift-inverted pencil: thick-restart block Lanczos on ``(C - sigma M)^{-1} M``.

The solver behind ``eigsh(method="shift_invert")``, the CPU default of ``method="auto"`` above the dense limit.
ARPACK (``method="arpack"``) applies the inverse one vector at a time and reorthogonalises with matrix-vector products
(BLAS-2): on the cat subdivided twice (115k vertices, k = 100) its 255 single-vector solves take 2 s of a 19 s call
(one core), the rest is its own dense work. Here the Krylov space is built a block of ``b`` vectors at a time: one
multi-right-hand-side solve per block with the sparse Cholesky factor (CHOLMOD's simplicial solve through its C
API, :mod:`jaxspectral._cholmod`: an 8-column block at 2.7x less time per column than one vector at 115k, its
4-column chunks on the host threads), block Gram-Schmidt and a Cholesky QR (matrix-matrix products, BLAS-3), a
Rayleigh-Ritz step on the projected matrix (which comes for free from the orthogonalisation coefficients) and a
thick restart that keeps the ``k + guard`` best Ritz vectors.

Threads. From ``_PAR_MIN_ROWS`` rows on, the solve's host threads (:func:`jaxspectral._cholmod.solve_threads`,
``$JAXSPECTRAL_SOLVE_THREADS``) share the work that scales with ``n``: the solves' column chunks, the tall products
against the basis in row parts (NumPy's ``matmul`` releases the GIL), the in-place rotation and the last step's
Gram matrices in row blocks. Products that read fewer than ``_PAR_MIN_WORK`` entries (an (n, 8) block's own
Gram matrix and Cholesky QR at the cat) stay on the calling thread: a hand-off costs more than they do. Each part
runs on one BLAS thread; with one host thread the tall products use the configured BLAS threads instead
(:class:`_BlasThreads`).

Orthogonalisation (:func:`_extend`). Block products of width 8 against the basis are bound by memory bandwidth (16
columns cost 1.2x 8), so the cost is the number of reads of the basis. A first pass against the blocks the Krylov
relation couples the new block to (the previous block and itself) removes the large components. One read of the
whole basis then measures what is left, ``V^T W``, together with the block's own Gram matrix, and only the column
ranges whose coefficients in the normalised block are above ``eta = tol / 10`` are subtracted: the first blocks
(the converged directions of the largest ``theta``, where ``OP`` amplifies the loss of orthogonality most) and,
every other block, a range after them. The basis stays orthogonal to ``eta``, far inside the semi-orthogonality
(``sqrt(eps)``) under which the Ritz values of the projected matrix are those of the projection to working
precision (Simon's analysis of partial reorthogonalisation). Cat, k = 100: 11.8k basis columns read against 18.3k
for classical Gram-Schmidt with the DGKS test after the first pass.

Restarts and convergence tests. A cycle restarts at ``kept + nconv`` basis columns (:func:`block_params`; the
cat's wanted pairs converge after 3 / 2 cycles at k = 100 / 200, 517 / 841 applied columns), and stops earlier
once they have converged: cheap probes of the last wanted pairs at points predicted from the residual's decay
with the applied columns, across restarts (:class:`_Probe`), then the full test, whose ``||M y||`` comes from
the rotation that forms the Ritz vectors.

Krylov relation. A diagonal (lumped) mass ``D`` is folded into the coordinates (``u = D^{1/2} v``), so the operator
``D^{1/2} (C - sigma D)^{-1} D^{1/2}`` is symmetric and the products need no mass scaling; a general ``M`` keeps the
``M`` inner product. With ``OP = (C - sigma M)^{-1} M`` (eigenvalues ``theta = 1 / (lambda - sigma)``) and an
orthonormal basis ``V``, every applied block satisfies ``OP V_j = V H_j + V_new R_j``; the coefficients form
``OP V_applied = V_all T`` (arrow-plus-band after a restart), so the Ritz pairs and their residuals need no further
products: a Ritz vector ``y = V s`` has ``r = OP y - theta y = V_last (T_last s)``.

Convergence and the last step. After one more inverse step (``y' = OP y / theta``) the residual is
``C y' - lambda M y' = (lambda - sigma)^2 M r``; a pair has converged when its relative size (the formula of
:func:`jaxspectral.relative_residuals`) is at most ``tol``. The wanted vectors then get that step as an explicit
block solve, and a Rayleigh-Ritz step of ``(C, M)`` on them (ARPACK's mode-3 purification, but with a fresh solve:
taken from the Krylov relation, whose round-off is the solves' own, it left residuals of 2.6e-9 on the cat at
k = 100, against 7e-11). The estimate carries no round-off from forming ``C y``, whose floor (``eps ||C|| / lambda``,
about 1e-9 at 115k vertices for the constant vector) limits the directly computed residual, as for ARPACK.

Everything here is NumPy / SciPy on float64 arrays; the JAX entry point wraps it in one ``pure_callback``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
import scipy.linalg
import scipy.sparse
from scipy.linalg.blas import dgemm, dtrsm

from . import _cholmod
from ._factor import HostFactor, factorize_spd

__all__ = ["BlockResult", "block_shift_invert", "block_params", "is_diagonal"]

_REORTH = 1.0 / 0.717  # DGKS: a second Gram-Schmidt pass when the first cancelled more than this ratio
_ETA_MAX = 1e-8  # the largest loss of orthogonality a new block may bring into the basis (about sqrt(eps))


class BlockResult(NamedTuple):
    """Output of :func:`block_shift_invert` (float64 NumPy arrays).

    Attributes
    ----------
    evals : (p,) ascending eigenvalues; the first ``nconv`` converged, the rest guard Ritz values (upper bounds).
    evecs : (n, p) ``M``-orthonormal Ritz vectors, C-ordered; usually a view into the solver's basis (no copy of
        (n, p) is made: at 115k vertices, k = 100, that keeps the peak at the basis plus the factor), so it holds
        the basis's memory while it lives: copy it to keep it longer.
    residuals : (p,) relative residual estimates after the last inverse step (see the module docstring).
    restarts : int, number of Rayleigh-Ritz cycles.
    applied : int, number of columns the inverse was applied to (solves).
    converged : bool, whether the first ``nconv`` pairs met ``tol``.
    rest : (n, p - split) the vectors after the first ``split`` when :func:`block_shift_invert` was given
        ``split`` (then ``evecs`` holds the first ``split``), both C-ordered arrays of their own (in the basis's
        memory, like ``evecs``); else None.
    """

    evals: np.ndarray
    evecs: np.ndarray
    residuals: np.ndarray
    restarts: int
    applied: int
    converged: bool
    rest: np.ndarray | None = None


def block_params(nconv: int, n: int, guard: int | None = None, block: int | None = None,
                 growth: float = 1.0) -> tuple[int, int, int]:
    """``(kept, block, max_basis)``: Ritz vectors kept at a restart (``nconv + guard``), block width and the basis
    size at which the solver restarts, for ``nconv`` wanted pairs of an ``n``-row problem.

    Defaults (measured on the cat, k = 100 / 200, CPU time against ARPACK with the same factor, one BLAS thread,
    a shared machine): ``guard = max(8, nconv // 5)``, block 8, basis ``kept + growth * nconv`` (``growth =
    1``; a cycle stops earlier when the wanted pairs have converged, see :class:`_Probe`). With the measured
    orthogonalisation (2026-12-25, interleaved, ratio to SciPy + CHOLMOD per round): growth 0.75 / 1 / 1.5 / 2.5
    gave 0.84 / 0.79 / 0.82 / 0.95 at k = 100 and 0.60 / 0.51 / 0.75 / 0.64 at k = 200 (a repeat at k = 100 with
    the probes across restarts: 0.87 / 0.82 / 0.85 for 1 / 1.5 / 2.5, within the VM's noise); at 115k, k = 100,
    1 and 2.5 took the same time within noise (5.2-5.6 s). Growth 1 keeps the basis at ``2 kept + 2 b``
    columns against ``kept + 2.5 nconv``: 14 against 23 MB at the cat, 214 against 362 MB at 115k.
    Blocks of 8 / 12 / 16 took 0.83 / 1.30 / 1.02x (k = 100) and 0.89 / 0.80 / 1.17x (k = 200) of ARPACK's time
    (before the one-full-pass orthogonalisation): narrower blocks need fewer solves (k = 100, growth 2: 429 / 645 /
    853 / 1125 columns at b = 4 / 8 / 16 / 32) but run their products at a lower rate. The guard Ritz vectors also
    deflate the exact VJP's projected CG. 25 of them at k = 50 (29k vertices, an HKS loss) took it from 24 to 17
    iterations, but at 115k vertices the eigenpairs of that run left two of its 50 columns stalled above 1e-10
    (300 iterations; 24 with the default guard), so the default stays.
    """
    guard = max(8, nconv // 5) if guard is None else int(guard)
    b = 8 if block is None else int(block)
    kept = nconv + guard
    mmax = kept + max(int(growth * nconv), 4 * b)
    mmax = kept + b * max(1, -(-(mmax - kept) // b))  # a whole number of blocks beyond the kept ones
    return kept, b, mmax


def is_diagonal(M) -> bool:
    """Whether the mass ``M`` (a SciPy sparse matrix, or a vector of its diagonal) is diagonal (lumped)."""
    if not scipy.sparse.issparse(M):
        return True
    return M.nnz == np.count_nonzero(M.diagonal()) == M.shape[0]


def _mass_mul(M):
    if scipy.sparse.issparse(M):
        d = M.diagonal()
        if is_diagonal(M):
            return lambda X: d[:, None] * X
        Mc = scipy.sparse.csr_matrix(M)
        return lambda X: Mc @ X
    d = np.asarray(M, np.float64)
    return lambda X: d[:, None] * X


class _BlasThreads:
    """The BLAS thread count inside a solve: one for the small products and the sequential rest, the configured
    count (``OPENBLAS_NUM_THREADS``, threadpoolctl, the default) for the tall products against the basis only.
    With OpenBLAS's 2 threads throughout, its hand-offs on the (8 x 8) and (n, 8) operations cost more than the
    second thread gains: on a quiet 2-core machine (2026-12-18, commit bc4cca6) the cat's k = 100 solve took
    0.67 s against 0.35 s on one thread. The count is process-wide: concurrent solves in threads may see each
    other's setting (a speed, not a result, difference)."""

    def __init__(self):
        try:
            from threadpoolctl import ThreadpoolController

            self.libs = ThreadpoolController().select(user_api="blas").lib_controllers
        except Exception:  # noqa: BLE001 - no controllable BLAS: leave it as it is
            self.libs = []
        self.full = [lc.get_num_threads() for lc in self.libs]
        self.wide_ok = any(n > 1 for n in self.full)

    def narrow(self) -> None:
        for lc in self.libs:
            lc.set_num_threads(1)

    def wide(self) -> None:
        for lc, n in zip(self.libs, self.full, strict=True):
            lc.set_num_threads(n)


_THREADS: _BlasThreads | None = None

_PAR_MIN_ROWS = 4096  # fewer rows: the tall products stay on the calling thread (a hand-off costs ~50 us; cat,
# 7207 rows, k = 100: 0.354 s with row parts against 0.418 s without, default threads, 2026-12-25)


class _Host:
    """The host threads of one solve (:func:`jaxspectral._cholmod.solve_threads`, one below ``_PAR_MIN_ROWS``
    rows): the tall products split their rows over them (NumPy's ``matmul`` releases the GIL; each part runs on
    one BLAS thread), and the factor's solves split their columns. 115k x 300 against 8 columns, 2-core machine:
    ``V^T W`` 46 -> 28 ms, ``W -= V h`` 46 -> 25 ms. ``scratch`` keeps the (n, b) products' buffers for the
    solve's duration (fresh memory is expensive here)."""

    def __init__(self, n: int):
        self.t = _cholmod.solve_threads() if n >= _PAR_MIN_ROWS else 1
        self.scratch: dict[tuple[str, tuple[int, int]], np.ndarray] = {}

    def parts(self, n: int) -> list[tuple[int, int]]:
        return [(n * i // self.t, n * (i + 1) // self.t) for i in range(self.t)]

    def buffer(self, name: str, shape: tuple[int, int]) -> np.ndarray:
        """A Fortran-ordered scratch array, the same one for the same ``name`` and ``shape``."""
        b = self.scratch.get((name, shape))
        if b is None:
            b = self.scratch[(name, shape)] = np.empty(shape, order="F")
        return b


_HOST: _Host | None = None


def _run(parts: list, fn) -> list:
    """``[fn(*part) for part in parts]`` on the host threads (:func:`jaxspectral._cholmod.run_parts`)."""
    return _cholmod.run_parts(fn, parts)


def _split(work: int | None = None) -> _Host | None:
    """The solve's host threads when there are several (and ``work``, the entries an operation reads, is at least
    ``_PAR_MIN_WORK``), else None."""
    h = _HOST
    if work is not None and work < _PAR_MIN_WORK:
        return None
    return h if h is not None and h.t > 1 else None


_PAR_MIN_WORK = 500_000  # entries an operation reads below which it stays on the calling thread (a hand-off to the
# pool costs 0.1-0.2 ms on the 2-core VM, an (n, 8) block's products at the cat 0.02-0.07 ms; cat, k = 100: 0.457 ->
# 0.377 s with this threshold against splitting everything, 2026-12-25)


def _row_blocks(n: int, fn, work: int | None = None) -> list:
    """``[fn(lo, hi) for each row block of _ROWS rows]``, the blocks dealt in turn to the solve's host threads."""
    host = _split(work)
    t = 1 if host is None else host.t

    def part(i):
        return [fn(lo, min(lo + _ROWS, n)) for lo in range(i * _ROWS, n, t * _ROWS)]

    return [r for rs in _run([(i,) for i in range(t)], part) for r in rs]


def _narrow_blas(f):
    """Run a solve (its first argument ``C`` gives the rows) with one BLAS thread, widened by :func:`_wide` for
    the tall products when the solve has one host thread; restored after."""

    @functools.wraps(f)
    def g(*args, **kwargs):
        global _THREADS, _HOST
        outer, _THREADS = _THREADS, _BlasThreads()
        outer_host, _HOST = _HOST, _Host(args[0].shape[0])
        if _THREADS.wide_ok:
            _THREADS.narrow()
        try:
            return f(*args, **kwargs)
        finally:
            if _THREADS.wide_ok:
                _THREADS.wide()
            _THREADS, _HOST = outer, outer_host

    return g


def _wide(f):
    """Run ``f`` with the configured BLAS threads inside a solve with one host thread (one BLAS thread
    otherwise: several host threads split the work themselves)."""

    @functools.wraps(f)
    def g(*args, **kwargs):
        t = _THREADS
        if t is None or not t.wide_ok or _split() is not None:
            return f(*args, **kwargs)
        t.wide()
        try:
            return f(*args, **kwargs)
        finally:
            t.narrow()

    return g


@_wide
def _tn(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """``X^T Y`` for Fortran-ordered float64 blocks through BLAS directly: NumPy's ``X.T @ Y`` on a tall basis is
    25-35% slower and does not use a second BLAS thread for this shape (115k x 376 against 8 columns: 63 / 34 ms
    on 1 / 2 threads against 48 / 31 ms here)."""
    host = _split(X.shape[0] * X.shape[1])
    if host is None:
        return dgemm(1.0, X, Y, trans_a=1)
    parts = _run(host.parts(X.shape[0]), lambda lo, hi: X[lo:hi].T @ Y[lo:hi])
    return functools.reduce(np.add, parts[1:], parts[0])


@_wide
def _sub_mul(W: np.ndarray, X: np.ndarray, h: np.ndarray) -> np.ndarray:
    """``W -= X h`` in place for a Fortran-ordered ``W`` (no temporary; 45 / 26 ms on 1 / 2 BLAS threads at
    115k x 376 against 8 columns, where NumPy's ``W -= X @ h`` takes 70 ms on either). With several host threads,
    row parts through a kept (n, b) buffer."""
    host = _split(X.shape[0] * X.shape[1])
    if host is None:
        return dgemm(-1.0, X, np.asfortranarray(h), 1.0, W, overwrite_c=True)
    hf = np.asfortranarray(h)
    tmp = host.buffer("sub_mul", W.shape)

    def part(lo, hi):
        np.matmul(X[lo:hi], hf, out=tmp[lo:hi])
        np.subtract(W[lo:hi], tmp[lo:hi], out=W[lo:hi])

    _run(host.parts(W.shape[0]), part)
    return W


class _Space:
    """Coordinates of the Krylov basis. A diagonal (lumped) mass ``M = D`` is folded in, ``u = D^{1/2} v``: the
    operator ``D^{1/2} (C - sigma D)^{-1} D^{1/2}`` is symmetric and the inner product Euclidean, so the
    Gram-Schmidt products need no mass scaling. A general ``M`` keeps ``v`` and the ``M`` inner product. Blocks
    are Fortran-ordered float64 arrays (the basis's column slices are)."""

    def __init__(self, M, factor: HostFactor):
        self.factor = factor
        self.mmul = _mass_mul(M)
        d = M.diagonal() if scipy.sparse.issparse(M) else np.asarray(M, np.float64)
        self.diagonal = is_diagonal(M)
        self.sq = np.sqrt(d) if self.diagonal else None
        self.d = d if self.diagonal else None
        self.M_csr = None if self.diagonal else scipy.sparse.csr_matrix(M)

    def op(self, U: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The operator on the block ``U`` (n, b): a Fortran-ordered (n, b) array (``out`` when given, e.g. the
        basis's next free columns, which must not overlap ``U``)."""
        W = np.empty(U.shape, order="F") if out is None else out
        if self.diagonal:
            rhs = np.multiply(self.sq[:, None], U, out=_HOST.buffer("op", U.shape) if _HOST else None)
        else:
            rhs = self.mmul(U)
        if self.factor.binding == "direct":  # any layout in and out: the factor's chunks read the columns
            self.factor.solve(rhs, out=W)
        else:  # the binding and SuperLU take C-ordered blocks
            W[:] = self.factor.solve(np.ascontiguousarray(rhs))
        if self.diagonal:
            W *= self.sq[:, None]
        return W

    def ip(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """``X^T M Y`` in real terms."""
        return _tn(X, Y) if self.diagonal else _tn(X, np.asfortranarray(self.mmul(Y)))

    def norms(self, X: np.ndarray) -> np.ndarray:
        return np.sqrt(np.einsum("ij,ij->j", X, X if self.diagonal else self.mmul(X)))

    def coords(self, X: np.ndarray) -> np.ndarray:
        return X * self.sq[:, None] if self.diagonal else X

    def mass_real(self, U: np.ndarray) -> np.ndarray:
        """``M v`` for the real vectors ``v`` of coordinates ``U``."""
        return U * self.sq[:, None] if self.diagonal else self.mmul(U)


def _orthonormalize(W: np.ndarray, space: _Space, rng: np.random.Generator, against: np.ndarray | None = None,
                    passes: int = 2):
    """``W = Q R`` with ``Q`` orthonormal in the space's inner product (Cholesky QR, twice). Numerically dependent
    directions (an invariant subspace was reached) are dropped from ``R`` and replaced in ``Q`` by random ones
    orthogonalised against ``against`` and the kept ones, so the block keeps its width (their rows of ``R`` are
    zero)."""
    b = W.shape[1]
    R = np.eye(b)
    Q = W  # transformed in place (row blocks): no new (n, b) array
    for _ in range(passes):
        G = space.ip(Q, Q)
        L = _cholesky(0.5 * (G + G.T))
        if L is None:
            Qr, Rr = _orthonormalize_robust(Q, space, rng, against)  # Q = W R^{-1}, so W = Qr (Rr R)
            return Qr, Rr @ R
        _right_solve(Q, L)
        R = L.T @ R
    return np.asfortranarray(Q), R


def _right_solve(Q: np.ndarray, L: np.ndarray) -> None:
    """``Q = Q L^{-T}`` in place for a small lower triangle ``L``: one BLAS triangular solve on a Fortran-ordered
    ``Q`` below ``_PAR_MIN_WORK`` entries, else row blocks on the host threads (a b x b triangle's inverse is
    cheaper to apply than a solve there)."""
    if _split(Q.shape[0] * Q.shape[1]) is None and Q.flags.f_contiguous:
        dtrsm(1.0, L, Q, side=1, lower=1, trans_a=1, overwrite_b=1)
        return
    X = np.linalg.inv(L).T

    def block(lo, hi):
        Q[lo:hi] = Q[lo:hi] @ X

    _row_blocks(Q.shape[0], block, Q.shape[0] * Q.shape[1])


def _orthonormalize_robust(W, space, rng, against):
    b = W.shape[1]
    G = space.ip(W, W)
    s, U = np.linalg.eigh(0.5 * (G + G.T))
    keep = s > 1e-14 * max(s.max(), 1e-300)
    s_k, U_k = s[keep], U[:, keep]
    Q = W @ (U_k / np.sqrt(s_k))
    R = np.zeros((b, b))
    R[: keep.sum()] = (U_k * np.sqrt(s_k)).T
    fill = b - Q.shape[1]
    if fill:
        X = rng.standard_normal((W.shape[0], fill))
        for basis in (against, Q):
            if basis is not None and basis.shape[1]:
                for _ in range(2):
                    X -= basis @ space.ip(basis, X)
        Xq, _ = _orthonormalize(X, space, rng, None)
        Q = np.concatenate([Q, Xq], axis=1)
    # one more pass keeps Q orthonormal to working precision
    G = space.ip(Q, Q)
    L = np.linalg.cholesky(0.5 * (G + G.T))
    Q = scipy.linalg.solve_triangular(L, Q.T, lower=True).T
    R = L.T @ R
    return np.asfortranarray(Q), R


@_narrow_blas
def block_shift_invert(
    C: scipy.sparse.spmatrix,
    M: scipy.sparse.spmatrix,
    nconv: int,
    sigma: float,
    *,
    res_shift: float,
    tol: float = 1e-10,
    guard: int | None = None,
    block: int | None = None,
    x0: np.ndarray | None = None,
    factor: HostFactor | None = None,
    max_restarts: int = 200,
    seed: int = 0,
    growth: float = 1.0,
    split: int | None = None,
) -> BlockResult:
    """The ``nconv`` smallest eigenpairs of ``C phi = lambda M phi`` (plus ``guard`` Ritz pairs), by thick-restart
    block Lanczos on the shift-inverted operator ``(C - sigma M)^{-1} M``.

    Parameters
    ----------
    C, M : scipy.sparse matrices (n, n)
        Symmetric PSD stiffness and SPD mass (float64).
    nconv : int
        Pairs that must converge (``eigsh`` asks for ``k + 1``: ``lambda_{k+1}`` feeds the VJP's cluster test).
    sigma : float
        Shift, below the smallest eigenvalue (``C - sigma M`` positive definite).
    res_shift : float
        The ``shift`` of the relative residual ``||C y - lambda M y|| / ((|lambda| + shift) ||M y||)``.
    tol : float
        Convergence tolerance on the relative residual estimate of each of the ``nconv`` pairs.
    guard, block : int, optional
        Extra Ritz pairs kept at restarts and block width (:func:`block_params`).
    x0 : (n, c) array, optional
        Warm start (e.g. the previous solve's vectors): its columns (at most ``nconv + guard``) form the first block.
    factor : HostFactor, optional
        A factorisation of ``C - sigma M`` (made here when omitted).
    max_restarts : int
        Cap on Rayleigh-Ritz cycles; the result then has ``converged=False``.
    seed : int
        Seed of the random start (deterministic).
    growth : float
        Basis size at which a cycle restarts, ``kept + growth * nconv`` (:func:`block_params`).
    split : int, optional
        Return the vectors as two C-ordered arrays, the first ``split`` (``evecs``) and the rest (``rest``), so
        that a caller needs no copy of either part (``eigsh``: the ``k`` eigenvectors and the guard vectors).

    Returns
    -------
    BlockResult
    """
    n = C.shape[0]
    kept, b, mmax = block_params(nconv, n, guard, block, growth)
    if factor is None:
        factor = factorize_spd(scipy.sparse.csr_matrix(C - sigma * M))
    if mmax + 2 * b > n:  # too small for a Krylov basis of that size: dense, all pairs
        return _dense(C, M, kept, sigma, res_shift, split)
    space = _Space(M, factor)
    rng = np.random.default_rng(seed)
    # the first cycle may end up to a block past mmax; the last step's result takes the columns kept : 2 kept
    V = np.empty((n, max(mmax + 2 * b, 2 * kept)), order="F")
    T = np.zeros((mmax + 2 * b, mmax + b))
    if x0 is not None and x0.shape[1] >= 1:
        # a warm start: a random mix of the previous vectors, so the Krylov space grows inside (nearly) the wanted
        # invariant subspace; a block of width b keeps the solver's cost per step
        X0 = space.coords(np.asarray(x0, np.float64)[:, :kept])
        X0 = X0 @ rng.standard_normal((X0.shape[1], b)) + 1e-8 * rng.standard_normal((n, b)) * np.std(X0)
    else:
        X0 = rng.standard_normal((n, b))
    Q, _ = _orthonormalize(X0, space, rng)
    V[:, :b] = Q
    m_app, m_tot = 0, b  # columns with OP applied; columns in the basis
    applied = 0
    restarts = 0
    cycle_start = 0  # the first applied column of this cycle: its block couples to every kept Ritz vector
    # the probes' row sample (a diagonal mass; sorted, so the gather reads the basis in order)
    rows = np.sort(rng.choice(n, size=min(n, 4096), replace=False)) if space.diagonal and n > 8192 else None
    eta = min(0.1 * tol, _ETA_MAX)
    probe = _Probe(kept, nconv, b, tol)  # its schedule counts applied columns, across restarts
    while True:
        # expand: apply OP to the newest block, orthogonalise against the basis, append
        while m_app < mmax:
            lo, hi = m_app, m_tot
            W = space.op(V[:, lo:hi], out=V[:, m_tot:m_tot + b])  # the basis's next free columns
            applied += hi - lo
            loc = 0 if lo == cycle_start else lo - b  # the blocks the Krylov relation couples the new one to
            Q, H, R = _extend(V, W, space, rng, loc, hi, m_tot, eta)
            T[:m_tot, lo:hi] = H
            T[m_tot:m_tot + b, lo:hi] = R
            V[:, m_tot:m_tot + b] = Q
            m_app, m_tot = hi, m_tot + b
            if m_app < mmax and probe.due(applied):
                # a convergence test inside the cycle (the basis stops growing once the wanted pairs have
                # converged): a probe of the last wanted Ritz pairs (which converge last); when they have, the
                # cycle ends and the test of all of them comes with the rotation below
                theta, S, lam, Blast, mr = _ritz(T, V, space, m_app, m_tot, probe.which(), sigma)
                if probe.update(applied, _residuals(lam, sigma, res_shift, mr, _ritz_norms(V, S, space, m_app,
                                                                                               rows))):
                    break
        restarts += 1
        # Rayleigh-Ritz on the applied part; the Ritz vectors replace the first ``kept`` columns of the basis in
        # place (row blocks), so no (n, kept) array is allocated (fresh memory is what a large solve pays most for
        # after its products: 115k vertices, k = 100: the first touch of the basis and of the final phase's
        # temporaries cost 5-8 s of kernel time on the 2-core development VM, against 9 s of arithmetic), and
        # ``||M y||`` of the residual test comes from the same pass
        theta, S, lam, Blast, mr = _ritz(T, V, space, m_app, m_tot, kept, sigma)
        res_p = _residuals(lam, sigma, res_shift, mr, _rotate(V, S, m_app, kept, space))
        done = bool(np.all(res_p[:nconv] <= tol))
        if not done:  # the test also schedules the next probe; after a cycle that a probe ended early but whose
            # other pairs lag, the probes cover all wanted pairs
            probe.wide = probe.wide or m_app < mmax
            i0, i1 = probe.which()
            probe.update(applied, res_p[i0:i1])
        if done or restarts >= max_restarts:
            lam_p, Y = _finish(C, space, V, nconv, kept, split)
            applied += nconv
            lam = np.concatenate([lam_p, lam[nconv:]])
            return BlockResult(lam, Y[0], res_p, restarts, applied, done, Y[1] if split is not None else None)
        # thick restart: the kept Ritz vectors, then the last block (not yet applied)
        nb = m_tot - m_app
        V[:, kept:kept + nb] = V[:, m_app:m_tot]
        T[:] = 0.0
        T[:kept, :kept] = np.diag(theta[:kept])
        T[kept:kept + nb, :kept] = Blast[:, :kept]
        m_app, m_tot = kept, kept + nb
        cycle_start = kept


def _extend(V: np.ndarray, W: np.ndarray, space: _Space, rng: np.random.Generator, loc: int, hi: int, m_tot: int,
            eta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthogonalise the new block ``W = OP V[:, lo:hi]`` (it lies in ``V[:, m_tot:m_tot + b]``) against the basis
    ``V[:, :m_tot]`` and orthonormalise it: ``W = V H + Q R``. Returns ``(Q, H, R)``, with ``Q`` (n, b) in ``W``'s
    memory (Fortran-ordered), ``H`` (m_tot, b), ``R`` (b, b). ``eta``: the loss of orthogonality a block may keep
    (``tol / 10``, at most ``_ETA_MAX``; at ``tol / 10`` the final residuals are those of full reorthogonalisation,
    at ``tol`` they rose 2-4x on the cat and the lion).

    1. A first pass against the blocks ``V[:, loc:hi]`` that the Krylov relation couples the new one to in exact
       arithmetic (the previous block and this one; for the first block of a cycle the whole basis, the kept Ritz
       vectors' arrow) removes the large components (cat, k = 100: ``||W||`` drops 3-4x).
    2. One read of the whole basis then gives both the far coefficients ``h = V^T W`` and the block's own Gram
       matrix (``W`` lies in the basis's next columns). Its Cholesky factor ``L`` gives the coefficients of the
       normalised block ``W L^{-T}``, ``L^{-1} h^T``. The column ranges where they are above ``eta`` are
       subtracted (:func:`_far_ranges`), the rest stays in the block and out of ``H``: the relation
       ``OP V = V_all T`` stays exact and the basis orthogonal to ``eta``. After a subtraction the block is
       normalised anew and the remaining coefficients measured against its new ``R`` (no read), until none is
       above ``eta``. With no range at all, the Gram matrix already read is the first Cholesky QR pass.
    3. A subtraction leaves round-off of about ``eps kappa`` (``kappa``: the largest column norm before it over the
       smallest singular value of ``R`` after). Only when ``64 eps kappa sqrt(m)`` exceeds ``eta`` does one more
       read measure it (then DGKS's second pass); the first block of a cycle keeps classical Gram-Schmidt with
       the DGKS test (ARPACK's criterion).

    Which columns are above ``eta`` (cat, k = 100): every other block only the first two blocks (``OP``
    amplifies the loss of orthogonality most along the converged directions of the largest ``theta``, the
    constant vector first); the block after it a range from the second block to about the middle of the basis (the
    coefficients the block before kept, amplified), so no column region can be left unmeasured. 11.8k basis
    columns read in all, against 18.3k for classical Gram-Schmidt with the DGKS test after the first pass.
    """
    b = W.shape[1]
    Vl = V[:, loc:hi]
    Vb = V[:, :m_tot]
    H = np.zeros((m_tot, b))
    H[loc:hi] = space.ip(Vl, W)
    W = _sub_mul(W, Vl, H[loc:hi])
    L = None
    if loc > 0:  # one read: the far coefficients and the block's Gram matrix
        g = space.ip(V[:, :m_tot + b], W)
        h, G = g[:m_tot], 0.5 * (g[m_tot:] + g[m_tot:].T)
        L = _cholesky(G)
    if L is not None:
        # the basis columns where the normalised block's coefficients are above eta: the first blocks (the
        # converged directions of the largest theta) and the last few beyond the first pass's (the loss that a
        # kept block brought in, amplified by OP)
        ranges = _far_ranges(h, L.T, eta, b)
        if not ranges:
            _right_solve(W, L)  # W L^{-T}: the first Cholesky QR pass, from the Gram matrix already read
            Q, R2 = _orthonormalize(W, space, rng, Vb, passes=1)
            return Q, H, R2 @ L.T
        n0 = np.sqrt(np.max(np.diag(G)))
        Q, R = W, np.eye(b)
        while ranges:  # subtract them; the new normalisation may lift more columns above eta
            hc = scipy.linalg.solve_triangular(R, h.T, trans=1, lower=False).T  # h R^{-1}: Q's coefficients
            for c0, c1 in ranges:
                Q = _sub_mul(Q, V[:, c0:c1], hc[c0:c1])
                H[c0:c1] += h[c0:c1]
                h[c0:c1] = 0.0
            Q, R2 = _orthonormalize(Q, space, rng, Vb)
            R = R2 @ R
            ranges = _far_ranges(h, R, eta, b)
        kappa = n0 / np.linalg.svd(R, compute_uv=False)[-1]
        if 64 * np.finfo(float).eps * kappa * np.sqrt(m_tot) <= eta:  # round-off left by the subtraction
            return Q, H, R
    else:
        h = space.ip(Vb, W)
        n0 = np.max(space.norms(W))
        W = _sub_mul(W, Vb, h)
        H += h
        Q, R = _orthonormalize(W, space, rng, Vb)
        kappa = n0 / np.linalg.svd(R, compute_uv=False)[-1]
    if kappa > _REORTH:
        h = space.ip(Vb, Q)
        if np.max(np.abs(h)) > eta:
            Q = _sub_mul(Q, Vb, h)
            Q, R2 = _orthonormalize(Q, space, rng, Vb)
            H += h @ R
            R = R2 @ R
    return Q, H, R



def _far_ranges(h: np.ndarray, R: np.ndarray, eta: float, b: int) -> list[tuple[int, int]]:
    """The column ranges of the basis, whole blocks of ``b``, that hold every coefficient above ``eta`` of the
    block ``W R^{-1}`` (``h = V^T W``, (m, b)); ranges less than two blocks apart are merged. Empty when there is
    none."""
    a = np.abs(scipy.linalg.solve_triangular(R, h.T, trans=1, lower=False)).max(axis=0)
    big = np.flatnonzero(a > eta) // b
    if big.size == 0:
        return []
    ranges = []
    start = prev = int(big[0])
    for blk in big[1:]:
        if blk > prev + 2:
            ranges.append((start * b, min((prev + 1) * b, h.shape[0])))
            start = int(blk)
        prev = int(blk)
    ranges.append((start * b, min((prev + 1) * b, h.shape[0])))
    return ranges


def _cholesky(G: np.ndarray) -> np.ndarray | None:
    """The lower Cholesky factor of the Gram matrix ``G``, or None when ``G`` is numerically singular (a pivot
    below 1e-7 of the largest column norm: the block has (nearly) dependent columns)."""
    try:
        L = np.linalg.cholesky(G)
    except np.linalg.LinAlgError:
        return None
    return L if np.min(np.abs(np.diag(L))) >= 1e-7 * np.sqrt(np.max(np.diag(G))) else None


class _Probe:
    """When to test convergence inside a cycle. A Rayleigh-Ritz test costs an eigendecomposition of the projected
    matrix (0.03 / 0.07 s at 400 / 600 columns against about 0.01 s for one block's products on the cat), so it
    runs at points predicted from the decay of the residual with the number of applied columns, across restarts
    (the thick restart keeps the convergence): from the first probe at ``kept + 1.5 nconv`` applied columns on, the
    residual of the last ``b`` wanted pairs falls geometrically (cat: a decade per 14 / 16 columns at k = 100 /
    200, faster towards the end). The second probe comes two blocks after the first; from then on the next one
    after 0.8 times the columns that the rate measured between the last two needs to reach ``tol`` (at most
    ``nconv / 2``). The full test at the end of a cycle counts as a probe. ``wide``: probe all wanted pairs (set
    after a cycle that a probe ended while other pairs lagged)."""

    def __init__(self, kept: int, nconv: int, b: int, tol: float):
        self.b, self.tol, self.nconv = b, tol, nconv
        self.next = kept + int(1.5 * nconv)
        self.hist: list[tuple[int, float]] = []
        self.wide = False

    def due(self, m: int) -> bool:
        return m >= self.next

    def which(self) -> tuple[int, int]:
        """Index range (in the ordering of the largest ``theta`` first) of the probed pairs: the last ``b`` wanted
        ones, or all of them (``wide``)."""
        return (0 if self.wide else max(0, self.nconv - self.b), self.nconv)

    def update(self, m: int, res: np.ndarray) -> bool:
        """Record the probe after ``m`` applied columns; True when the probed pairs have converged (the cycle
        ends)."""
        r = float(np.max(res))
        self.hist.append((m, r))
        if r <= self.tol:
            self.next = m + self.b
            return True
        if len(self.hist) == 1:  # a second probe two blocks on measures the rate
            self.next = m + 2 * self.b
            return False
        (m1, r1), (m2, r2) = self.hist[-2:]
        per_decade = (m2 - m1) / np.log10(r1 / r2) if r2 < r1 else 2.0 * (m2 - m1)
        step = min(0.8 * per_decade * np.log10(r / self.tol), max(2 * self.b, self.nconv // 2))
        self.next = m + self.b * max(1, int(round(step / self.b)))
        return False


def _ritz(T, V, space: _Space, m_app: int, m_tot: int, which, sigma: float):
    """Rayleigh-Ritz on the ``m_app`` applied columns: the Ritz pairs of the largest ``theta``, largest first.
    ``which``: the number of pairs kept, or an index range ``(i0, i1)`` of them (in that order). Returns
    ``(theta, S, lam, Blast, mr)``; the Ritz vectors are ``V S`` (:func:`_rotate` forms them in place), and
    ``mr`` are the norms ``||M r||`` of their Krylov residuals (below).

    After purification (``y' = OP y / theta``) the residual is ``C y' - lambda M y' = (lambda - sigma)^2 M r``
    with ``r = OP y - theta y = Vlast Blast s``: its size comes from the Gram matrix of ``M Vlast``, with no
    product against the basis (:func:`_residuals`)."""
    i0, i1 = (0, which) if np.isscalar(which) else which
    Tm = T[:m_app, :m_app]
    if i1 - i0 > 16:  # many pairs: the full divide-and-conquer eigh is faster (cat, 624 columns: 45 against 73 ms)
        theta, S = np.linalg.eigh(0.5 * (Tm + Tm.T))
        theta, S = theta[m_app - i1:m_app - i0], S[:, m_app - i1:m_app - i0]
    else:  # a probe of a few pairs: MRRR on the selected ones (0.03 s at 624 columns)
        theta, S = scipy.linalg.eigh(0.5 * (Tm + Tm.T), subset_by_index=[m_app - i1, m_app - 1 - i0], driver="evr")
    theta, S = theta[::-1].copy(), np.asfortranarray(S[:, ::-1])  # reversed strides would miss BLAS in V @ S
    lam = sigma + 1.0 / theta
    Blast = T[m_app:m_tot, :m_app] @ S  # (b, kept): OP y_i - theta_i y_i = Vlast @ Blast[:, i]
    MVl = space.mass_real(V[:, m_app:m_tot])
    G2 = MVl.T @ MVl
    mr = np.sqrt(np.maximum(np.einsum("ji,jk,ki->i", Blast, G2, Blast), 0.0))
    return theta, S, lam, Blast, mr


def _residuals(lam: np.ndarray, sigma: float, res_shift: float, mr: np.ndarray, my: np.ndarray) -> np.ndarray:
    """The relative residuals after the inverse step, ``(lambda - sigma)^2 ||M r|| / ((|lambda| + shift)
    ||M y||)`` (:func:`_ritz`)."""
    return (lam - sigma) ** 2 * mr / ((np.abs(lam) + res_shift) * my)


def _ritz_norms(V: np.ndarray, S: np.ndarray, space: _Space, m_app: int, rows: np.ndarray | None) -> np.ndarray:
    """``||M y||`` of a probe's few Ritz vectors ``y = V S``: from the row sample ``rows`` when given (a read of
    the basis costs 0.05 s per probe at 115k vertices; the estimate only decides when a cycle ends), else from the
    product (``S`` has few columns)."""
    if rows is not None:  # eigenvectors of mesh Laplacians are spread out: a row sample estimates the norm
        return np.sqrt(V.shape[0] / rows.size) * np.linalg.norm((V[rows, :m_app] @ S) * space.sq[rows, None], axis=0)
    return np.linalg.norm(space.mass_real(V[:, :m_app] @ S), axis=0)


_ROWS = 2048  # row block of the in-place products: (2048 x 400) float64 is 6.5 MB, within the L2 + L3 budget


@_wide
def _rotate(V: np.ndarray, S: np.ndarray, m: int, p: int, space: _Space) -> np.ndarray:
    """``V[:, :p] = V[:, :m] @ S[:, :p]`` in place, one row block at a time (each block's rows are read before
    they are written). Returns ``||M y||`` (p,) of the new columns' real vectors (a diagonal mass: from the same
    row blocks)."""
    Sp = np.asfortranarray(S[:, :p])
    sq = space.sq

    def block(lo, hi):
        Y = V[lo:hi, :m] @ Sp
        V[lo:hi, :p] = Y
        if sq is None:
            return None
        Y *= sq[lo:hi, None]
        return np.einsum("ij,ij->j", Y, Y)

    parts = _row_blocks(V.shape[0], block, V.shape[0] * m)
    if sq is None:
        return np.linalg.norm(space.mmul(V[:, :p]), axis=0)
    return np.sqrt(functools.reduce(np.add, parts))


def _as_rows(V: np.ndarray, c0: int, c: int) -> np.ndarray:
    """The memory of columns ``c0 : c0 + c`` of the Fortran-ordered basis ``V`` as a C-ordered (n, c) scratch
    array (the same bytes, other indexing)."""
    return V[:, c0:c0 + c].reshape(-1, order="F").reshape(V.shape[0], c)


def _finish(C, space: _Space, V: np.ndarray, nconv: int, kept: int,
            split: int | None = None) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray | None]]:
    """The last step on the Ritz vectors in ``V[:, :kept]`` (coordinates): one explicit inverse step and a
    Rayleigh-Ritz of ``(C, M)`` on the ``nconv`` wanted ones (the purification of ARPACK's mode 3, with a fresh
    solve instead of the Krylov relation, whose round-off, the solves' own, would stay in the residual: 2.6e-9
    against 7e-11 on the cat at k = 100; the inverse step damps the high-frequency round-off that ``C``
    amplifies in the residual). Returns the ascending values (nconv,) and the ``M``-orthonormal real vectors, the
    purified ones then the guard Ritz vectors: one C-ordered (n, kept) array, or with ``split`` two, its first
    ``split`` columns and the rest, and None. They lie in the basis's memory (its columns ``kept : 2 kept``).

    The solves run on column groups of at most ``_GROUP``; each group's right-hand side lives in the basis's
    free columns from ``kept`` on and its result in the wanted vectors' own columns once they are read, so the
    only new (n, *) array is the factor's workspace for one group (115k vertices, k = 100, peak memory of the host
    solve: 640 MiB with one 101-column solve and a new result, 917 MiB with (n, nconv) temporaries)."""
    n = V.shape[0]
    sq = space.sq
    groups = [(c0, min(_GROUP, nconv - c0)) for c0 in range(0, nconv, _GROUP)]
    inplace = V.shape[1] - kept >= _GROUP
    X = []  # the inverse-step vectors (real), one C-ordered (n, w) array per group
    for c0, w in groups:
        U = V[:, c0:c0 + w]
        if inplace:
            rhs = _as_rows(V, kept, w)
            if space.diagonal:
                for lo in range(0, n, _ROWS):
                    np.multiply(sq[lo:lo + _ROWS, None], U[lo:lo + _ROWS], out=rhs[lo:lo + _ROWS])
            else:
                rhs[:] = space.mmul(U)
            Xg = _as_rows(V, c0, w)  # the group's own columns, read by now
            space.factor.solve(rhs, out=Xg)  # y' = (C - sigma M)^{-1} M y
        else:  # too few free columns (a basis narrower than kept + _GROUP): new arrays
            Xg = space.factor.solve(np.ascontiguousarray(space.mass_real(U)))
        X.append(Xg)
    # Rayleigh-Ritz of (C, M) on X, block by block: no further (n, nconv) arrays; row parts on the host threads
    host = _split()
    parts = [(0, n)] if host is None else host.parts(n)
    C_rows = [C[lo:hi] for lo, hi in parts] if len(parts) > 1 else [C]
    M_rows = None if space.diagonal else [space.M_csr[lo:hi] for lo, hi in parts] if len(parts) > 1 else [space.M_csr]
    A = np.zeros((nconv, nconv))
    Bm = np.zeros((nconv, nconv))

    def gram(i):
        lo, hi = parts[i]
        Ai, Bi = np.empty((nconv, nconv)), np.empty((nconv, nconv))
        for (c0, w), Xg in zip(groups, X, strict=True):
            CX = C_rows[i] @ Xg
            MX = space.d[lo:hi, None] * Xg[lo:hi] if space.diagonal else M_rows[i] @ Xg  # M times real vectors
            for (r0, v), Xr in zip(groups, X, strict=True):
                if r0 > c0:  # symmetric: the upper blocks, mirrored below
                    break
                Ai[r0:r0 + v, c0:c0 + w] = Xr[lo:hi].T @ CX
                Bi[r0:r0 + v, c0:c0 + w] = Xr[lo:hi].T @ MX
                Ai[c0:c0 + w, r0:r0 + v] = Ai[r0:r0 + v, c0:c0 + w].T
                Bi[c0:c0 + w, r0:r0 + v] = Bi[r0:r0 + v, c0:c0 + w].T
        return Ai, Bi

    for Ai, Bi in _run([(i,) for i in range(len(parts))], gram):
        A += Ai
        Bm += Bi
    w_, S = scipy.linalg.eigh(0.5 * (A + A.T), 0.5 * (Bm + Bm.T))
    # the result in the basis's columns kept : 2 kept (free once the solves are done)
    if split is None:
        outs = [(0, kept, _as_rows(V, kept, kept))]
    else:
        outs = [(0, split, _as_rows(V, kept, split)), (split, kept, _as_rows(V, kept + split, kept - split))]

    def combine(lo, hi):
        acc = np.zeros((hi - lo, kept))
        for (c0, w), Xg in zip(groups, X, strict=True):
            acc[:, :nconv] += Xg[lo:hi] @ S[c0:c0 + w]
        guard = V[lo:hi, nconv:kept]
        acc[:, nconv:] = guard / sq[lo:hi, None] if space.diagonal else guard
        for c0, c1, out in outs:
            out[lo:hi] = acc[:, c0:c1]

    _row_blocks(n, combine)
    return w_, (outs[0][2], outs[1][2] if split is not None else None)


_GROUP = 32  # columns per solve of the last step


def _dense(C, M, kept, sigma, res_shift, split=None) -> BlockResult:
    w, U = scipy.linalg.eigh(C.toarray(), M.toarray() if scipy.sparse.issparse(M) else np.diag(M))
    kept = min(kept, C.shape[0])
    w, U = w[:kept], U[:, :kept]
    r = C @ U - (M @ U) * w[None, :]
    res = np.linalg.norm(r, axis=0) / ((np.abs(w) + res_shift) * np.linalg.norm(M @ U, axis=0))
    if split is None:
        return BlockResult(w, U, res, 0, 0, True)
    return BlockResult(w, np.ascontiguousarray(U[:, :split]), res, 0, 0, True, np.ascontiguousarray(U[:, split:]))
