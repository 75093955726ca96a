"""Host sparse factorisations of symmetric positive definite matrices (``C + s M`` and friends).

One place decides how the library factors a sparse SPD matrix on the host: a sparse Cholesky factorisation
(SuiteSparse CHOLMOD from the ``cholespy`` wheel) when it is installed, SciPy's SuperLU otherwise (or when the
Cholesky factorisation reports the matrix not positive definite). CHOLMOD is called through its C API
(:mod:`jaxspectral._cholmod`: a simplicial factor, solves that release the GIL and run column chunks on several
threads) and through cholespy's Python binding where that path is unavailable. Used by the shift-invert
eigensolver, the exact VJP's shifted solves, the LOBPCG host preconditioner and the heat-method geodesics.

Measured on cat-00 (7207 vertices, ``C + 0.01 M``, 2-core CPU): one solve 0.3 ms (CHOLMOD) against 0.6-1.1 ms
(SuperLU, COLAMD) and 0.6 ms (SuperLU, symmetric minimum degree); a 110-column block 29-51 ms against 52-61 ms;
factorisation 48 ms against 30 ms. ARPACK shift-invert at k = 100 spends most of its time in solves, so it runs
20-30% faster with the Cholesky factor (``benchmarks/RESULTS.md``).
"""

from __future__ import annotations

import atexit
import weakref

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from . import _cholmod

try:  # optional: a self-contained wheel bundling CHOLMOD
    import cholespy as _cholespy
except ImportError:  # pragma: no cover - exercised only where the wheel is missing
    _cholespy = None

__all__ = ["HostFactor", "factorize_spd", "cholmod_available", "solve_by_handle"]

_LIVE: weakref.WeakSet[HostFactor] = weakref.WeakSet()


@atexit.register
def _release_all() -> None:
    # factors still cached at exit (module-level caches) are dropped before the interpreter tears the binding
    # down, which otherwise reports them as leaked
    for f in list(_LIVE):
        f._impl = None


def cholmod_available() -> bool:
    """Whether the CHOLMOD path (``cholespy``) is importable."""
    return _cholespy is not None


class HostFactor:
    """A factorised sparse SPD matrix ``A`` (n, n), float64, solving ``A X = B`` on the host.

    Attributes
    ----------
    kind : str
        ``"cholmod"`` (sparse Cholesky) or ``"superlu"``.
    binding : str
        ``"direct"`` (CHOLMOD's C API, :mod:`jaxspectral._cholmod`), ``"cholespy"`` (its Python binding) or
        ``"superlu"``.
    n : int
        Matrix size.
    """

    def __init__(self, kind: str, n: int, impl, binding: str | None = None):
        self.kind = kind
        self.n = n
        self._impl = impl
        self.binding = binding or ("cholespy" if kind == "cholmod" else kind)
        _LIVE.add(self)

    def solve(self, b: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``A^{-1} b`` for ``b`` of shape (n,) or (n, r); returns float64 of the same shape.

        ``out``: a writable float64 array of ``b``'s shape that receives the result (and is returned); it must
        not overlap ``b``. C-ordered, or of any layout with the direct CHOLMOD path. Large solves reuse memory
        this way instead of allocating their result. Without ``out`` the result is C-ordered, except that the
        direct path returns a Fortran-ordered result for a Fortran-ordered (n, r) ``b``."""
        b = np.asarray(b, dtype=np.float64)
        if b.shape[0] != self.n:
            raise ValueError(f"right-hand side has {b.shape[0]} rows; the factor is {self.n} x {self.n}")
        direct = self.binding == "direct"
        if out is not None and not (out.shape == b.shape and out.dtype == np.float64 and out.flags.writeable
                                    and (direct or out.flags.c_contiguous)):
            raise ValueError(f"out must be a writable {'' if direct else 'C-ordered '}float64 array of shape "
                             f"{b.shape}")
        if direct:
            if out is None:
                fortran = b.ndim == 2 and b.flags.f_contiguous and not b.flags.c_contiguous
                out = np.empty(b.shape, order="F" if fortran else "C")
            if b.size:
                self._impl.solve(b, out)
            return out
        if self.kind == "cholmod":
            if not (b.flags.c_contiguous and b.flags.writeable):  # the binding takes writable C-ordered arrays
                b = np.array(b, order="C")
            x = np.empty_like(b) if out is None else out
            if b.size:
                self._impl.solve(b, x)
            return x
        x = self._impl.solve(b)
        if out is None:
            return x
        out[...] = x
        return out

    def as_linear_operator(self) -> scipy.sparse.linalg.LinearOperator:
        """``A^{-1}`` as a SciPy ``LinearOperator`` (e.g. ``OPinv`` of ``scipy.sparse.linalg.eigsh``)."""
        return scipy.sparse.linalg.LinearOperator(
            (self.n, self.n), matvec=lambda v: self.solve(np.ravel(v)), matmat=self.solve, dtype=np.float64)


def _superlu(a: scipy.sparse.spmatrix) -> HostFactor:
    # symmetric mode with a minimum-degree ordering of A + A^T: 2-3x less fill than COLAMD on mesh Laplacians
    lu = scipy.sparse.linalg.splu(scipy.sparse.csc_matrix(a), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                  options={"SymmetricMode": True})
    return HostFactor("superlu", a.shape[0], lu)


def factorize_spd(a: scipy.sparse.spmatrix, method: str = "auto") -> HostFactor:
    """Factorise a sparse symmetric positive definite matrix on the host.

    Parameters
    ----------
    a : scipy.sparse matrix, shape (n, n)
        Symmetric positive definite (both triangles stored); cast to float64.
    method : {"auto", "cholmod", "cholespy", "superlu"}
        ``"auto"``: CHOLMOD when ``cholespy`` is installed, falling back to SuperLU if CHOLMOD finds the matrix
        not positive definite (numerically semidefinite input still gets a factor). ``"cholmod"``: CHOLMOD
        through its C API where available, else through cholespy's binding; ``"cholespy"``: through the binding
        (its own settings: the reference of ``benchmarks/bench_eigsh.py``).

    Returns
    -------
    HostFactor
    """
    if method not in ("auto", "cholmod", "cholespy", "superlu"):
        raise ValueError(f"unknown factorisation {method!r}; expected 'auto', 'cholmod', 'cholespy' or 'superlu'")
    a = scipy.sparse.csr_matrix(a, dtype=np.float64)
    a.sum_duplicates()
    n = a.shape[0]
    if method == "superlu" or (method == "auto" and _cholespy is None):
        return _superlu(a)
    if _cholespy is None:
        raise ImportError(f"method={method!r} needs the 'cholespy' package (pip install cholespy)")
    try:
        if method != "cholespy" and _cholmod.available():
            return HostFactor("cholmod", n, _cholmod.CholmodFactor(a), binding="direct")
        impl = _cholespy.CholeskySolverD(n, a.indptr.astype(np.int32), a.indices.astype(np.int32),
                                         np.ascontiguousarray(a.data), _cholespy.MatrixType.CSR)
    except ValueError:  # "Matrix is not positive definite!" (both paths)
        if method != "auto":
            raise
        return _superlu(a)
    return HostFactor("cholmod", n, impl)


def solve_by_handle(handle: np.ndarray, b: np.ndarray, lookup) -> np.ndarray:
    """Host side of a ``pure_callback`` solve with registered factors: ``lookup(key) -> HostFactor`` (raising a
    clear error for a released key) solves ``b[idx]`` for every ``idx`` of the broadcast batch of ``handle`` (...)
    and ``b`` (..., n, c) (``vmap_method="broadcast_all"``)."""
    handle = np.asarray(handle)
    b = np.asarray(b)
    batch = np.broadcast_shapes(handle.shape, b.shape[:-2])
    handle = np.broadcast_to(handle, batch)
    b = np.broadcast_to(b, batch + b.shape[-2:])
    out = np.empty(b.shape, b.dtype)
    for idx in np.ndindex(*batch):
        out[idx] = lookup(int(handle[idx])).solve(b[idx]).astype(b.dtype, copy=False)
    return out
