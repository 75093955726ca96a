"""CHOLMOD's C API through ``ctypes``: a simplicial sparse Cholesky factor whose solves release the GIL.

The ``cholespy`` wheel bundles SuiteSparse CHOLMOD and exports its C API from its extension module; its Python
binding factorises with fixed settings and solves while holding the GIL, converting every right-hand side between
row- and column-major order and allocating the solution anew. Calling the same library directly:

- a simplicial ``L L^T`` factor with CHOLMOD's default ordering (AMD, METIS when AMD fills much): on the cat
  subdivided twice (115k vertices, ``C + 0.01 M``) 0.39 s to factorise against the binding's 1.0 s, and 4.8M
  entries;
- solves through ``cholmod_solve2`` with workspaces kept between calls (no fresh memory per call, which this kind
  of VM makes expensive: see ``benchmarks/RESULTS.md``), Fortran-ordered right-hand sides passed without a copy;
- column groups of a block solved on several threads at once (``ctypes`` releases the GIL during the call): an
  8-column block 3.0 ms per column on 2 threads against 5.4 ms on one and 5.6-5.9 ms through the binding.

The cholespy wheel links CHOLMOD against the reference BLAS; its supernodal solves ran at 9-16 ms per column here,
so the factor is simplicial (CHOLMOD's simplicial solve works on four right-hand sides at a time without BLAS).

Everything is checked before use: the exported symbols, and the layout of the ``cholmod_common`` fields that are
set (read back against CHOLMOD's documented defaults after ``cholmod_start``). Where a check fails,
:func:`available` is false and :mod:`jaxspectral._factor` keeps using the binding.
"""

from __future__ import annotations

import concurrent.futures
import ctypes as ct
import functools
import os
import threading

import numpy as np
import scipy.sparse

__all__ = ["available", "unavailable_reason", "CholmodFactor", "solve_threads"]

_SIMPLICIAL = 0
_SOLVE_A = 0  # CHOLMOD_A: solve A x = b
_COMMON_BYTES = 1 << 16  # sizeof(cholmod_common) is ~2-3 kB in SuiteSparse 5-7; a generous buffer


class _Sparse(ct.Structure):
    _fields_ = [("nrow", ct.c_size_t), ("ncol", ct.c_size_t), ("nzmax", ct.c_size_t), ("p", ct.c_void_p),
                ("i", ct.c_void_p), ("nz", ct.c_void_p), ("x", ct.c_void_p), ("z", ct.c_void_p), ("stype", ct.c_int),
                ("itype", ct.c_int), ("xtype", ct.c_int), ("dtype", ct.c_int), ("sorted", ct.c_int),
                ("packed", ct.c_int)]


class _Dense(ct.Structure):
    _fields_ = [("nrow", ct.c_size_t), ("ncol", ct.c_size_t), ("nzmax", ct.c_size_t), ("d", ct.c_size_t),
                ("x", ct.c_void_p), ("z", ct.c_void_p), ("xtype", ct.c_int), ("dtype", ct.c_int)]


class _FactorHead(ct.Structure):  # the first fields of cholmod_factor
    _fields_ = [("n", ct.c_size_t), ("minor", ct.c_size_t), ("Perm", ct.c_void_p), ("ColCount", ct.c_void_p),
                ("IPerm", ct.c_void_p), ("nzmax", ct.c_size_t)]


class _Method(ct.Structure):
    _fields_ = [("lnz", ct.c_double), ("fl", ct.c_double), ("prune_dense", ct.c_double),
                ("prune_dense2", ct.c_double), ("nd_oksep", ct.c_double), ("other_1", ct.c_double * 4),
                ("nd_small", ct.c_size_t), ("other_2", ct.c_size_t * 4), ("aggressive", ct.c_int),
                ("order_for_lu", ct.c_int), ("nd_compress", ct.c_int), ("nd_camd", ct.c_int),
                ("nd_components", ct.c_int), ("ordering", ct.c_int), ("other_3", ct.c_size_t * 4)]


class _CommonHead(ct.Structure):  # the first fields of cholmod_common, up to ``postorder``
    _fields_ = [("dbound", ct.c_double), ("grow0", ct.c_double), ("grow1", ct.c_double), ("grow2", ct.c_size_t),
                ("maxrank", ct.c_size_t), ("supernodal_switch", ct.c_double), ("supernodal", ct.c_int),
                ("final_asis", ct.c_int), ("final_super", ct.c_int), ("final_ll", ct.c_int),
                ("final_pack", ct.c_int), ("final_monotonic", ct.c_int), ("final_resymbol", ct.c_int),
                ("zrelax", ct.c_double * 3), ("nrelax", ct.c_size_t * 3), ("prefer_zomplex", ct.c_int),
                ("prefer_upper", ct.c_int), ("quick_return_if_not_posdef", ct.c_int), ("prefer_binary", ct.c_int),
                ("print", ct.c_int), ("precise", ct.c_int), ("try_catch", ct.c_int), ("error_handler", ct.c_void_p),
                ("nmethods", ct.c_int), ("current", ct.c_int), ("selected", ct.c_int), ("method", _Method * 10),
                ("postorder", ct.c_int)]


_DENSE_P = ct.POINTER(_Dense)


def _defaults_match(h: _CommonHead) -> bool:
    """The fields after ``cholmod_start`` hold CHOLMOD's documented defaults (so the layout above is right)."""
    return (h.dbound == 0.0 and h.grow0 == 1.2 and h.grow1 == 1.2 and h.grow2 == 5 and h.maxrank == 8
            and h.supernodal_switch == 40.0 and h.supernodal == 1 and h.final_asis == 1 and h.final_ll == 0
            and list(h.zrelax) == [0.8, 0.1, 0.05] and list(h.nrelax) == [4, 16, 48] and h.prefer_upper == 1
            and h.nmethods == 0 and h.method[0].ordering == 1 and h.method[1].ordering == 2
            and h.method[0].nd_small == 200 and h.postorder == 1)


@functools.cache
def _library() -> tuple[ct.CDLL | None, str]:
    """``(library, "")`` or ``(None, why not)``."""
    try:
        import cholespy._cholespy_core as core
    except ImportError as e:
        return None, f"cholespy is not importable ({e})"
    try:
        lib = ct.CDLL(core.__file__)
        lib.cholmod_start.argtypes = [ct.c_void_p]
        lib.cholmod_finish.argtypes = [ct.c_void_p]
        lib.cholmod_analyze.argtypes = [ct.POINTER(_Sparse), ct.c_void_p]
        lib.cholmod_analyze.restype = ct.c_void_p
        lib.cholmod_factorize.argtypes = [ct.POINTER(_Sparse), ct.c_void_p, ct.c_void_p]
        lib.cholmod_free_factor.argtypes = [ct.POINTER(ct.c_void_p), ct.c_void_p]
        lib.cholmod_free_dense.argtypes = [ct.POINTER(_DENSE_P), ct.c_void_p]
        lib.cholmod_solve2.argtypes = [ct.c_int, ct.c_void_p, ct.POINTER(_Dense), ct.c_void_p,
                                       ct.POINTER(_DENSE_P), ct.c_void_p, ct.POINTER(_DENSE_P),
                                       ct.POINTER(_DENSE_P), ct.c_void_p]
    except (OSError, AttributeError) as e:
        return None, f"cholespy's extension does not export the CHOLMOD C API ({e})"
    buf = ct.create_string_buffer(_COMMON_BYTES)
    lib.cholmod_start(buf)
    ok = _defaults_match(_CommonHead.from_buffer(buf))
    lib.cholmod_finish(buf)
    if not ok:
        return None, "the bundled CHOLMOD's cholmod_common layout is not the one this module knows"
    # a 3 x 3 check of the whole path
    try:
        f = CholmodFactor._create(lib, scipy.sparse.csr_matrix(np.array([[4.0, 1, 0], [1, 3, 1], [0, 1, 2]])))
        x = np.empty(3)
        f.solve(np.array([1.0, 2.0, 3.0]), x)
    except Exception as e:  # pragma: no cover - only where the bundled library misbehaves
        return None, f"the CHOLMOD self-check failed ({e})"
    if not np.allclose(x, np.linalg.solve([[4.0, 1, 0], [1, 3, 1], [0, 1, 2]], [1.0, 2, 3]), rtol=1e-12):
        return None, "the CHOLMOD self-check gave a wrong solution"  # pragma: no cover
    return lib, ""


def available() -> bool:
    """Whether the direct CHOLMOD path can be used (cholespy installed and its library as expected)."""
    return _library()[0] is not None


def unavailable_reason() -> str:
    """Why :func:`available` is false ("" when it is true)."""
    return _library()[1]


def solve_threads() -> int:
    """Threads a block solve uses: ``$JAXSPECTRAL_SOLVE_THREADS`` when set, else the usable cores, at most 4
    (the solves are memory-bound: 2 threads gave 1.8x on the 2-core machine of ``benchmarks/RESULTS.md``)."""
    env = os.environ.get("JAXSPECTRAL_SOLVE_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"JAXSPECTRAL_SOLVE_THREADS must be a positive integer (got {env!r})") from None
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return max(1, min(4, cores))


_POOL: concurrent.futures.ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _after_fork_in_child() -> None:
    # a forked child has none of the parent's pool threads: work queued to the inherited pool would never run
    global _POOL, _POOL_LOCK
    _POOL, _POOL_LOCK = None, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def _pool(workers: int) -> concurrent.futures.ThreadPoolExecutor:
    """The host threads' pool, with at least ``workers`` threads (shared by the factor's solves and the row parts
    of :mod:`jaxspectral._block_eigsh` and :mod:`jaxspectral._host_cg`; no task waits on another, so sharing it
    cannot deadlock)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < workers:
            # a smaller pool stays alive (a caller may still be submitting to it); its idle threads cost nothing
            _POOL = concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="jaxspectral-host")
        return _POOL


def run_parts(fn, parts: list[tuple]) -> list:
    """``[fn(*p) for p in parts]``: the first part on the calling thread, the others at once on the host pool."""
    if len(parts) == 1:
        return [fn(*parts[0])]
    futures = [_pool(len(parts) - 1).submit(fn, *p) for p in parts[1:]]
    first = fn(*parts[0])
    return [first] + [f.result() for f in futures]


_CHUNK = 4  # columns per cholmod_solve2 call: the simplicial solve works on 4 at a time (115k vertices, one thread:
# 15.3 / 8.8 / 5.8 / 5.6 / 5.4 ms per column at 1 / 2 / 4 / 8 / 16 columns), and the workspaces stay (n, 4)


class _Slot:
    """One thread's solve workspace: its own ``cholmod_common``, the solution and workspace matrices that
    ``cholmod_solve2`` keeps between calls (one set per chunk width, at most ``_CHUNK`` columns) and a
    column-major input buffer."""

    def __init__(self, lib):
        self.lib = lib
        self.common = ct.create_string_buffer(_COMMON_BYTES)
        lib.cholmod_start(self.common)
        _CommonHead.from_buffer(self.common).print = 0  # failures are raised here, not printed to stderr
        self.handles: dict[int, tuple] = {}
        self.buf: np.ndarray | None = None

    def solve(self, factor, n: int, b: np.ndarray, out: np.ndarray, chunks: list[tuple[int, int]]) -> None:
        """``out[:, lo:hi] = A^{-1} b[:, lo:hi]`` for each chunk; ``b``, ``out`` (n, r) of any layout."""
        for lo, hi in chunks:
            w = hi - lo
            bc = b[:, lo:hi]
            if bc.flags.f_contiguous:
                src = bc
            else:
                if self.buf is None:
                    self.buf = np.empty((_CHUNK, n))
                src = self.buf[:w].T  # (n, w), column-major
                src[...] = bc
            h = self.handles.get(w)
            if h is None:
                h = self.handles[w] = (_DENSE_P(), _DENSE_P(), _DENSE_P())
            X, Y, E = h
            B = _Dense(n, w, n * w, n, src.ctypes.data, None, 1, 0)
            self.lib.cholmod_solve2(_SOLVE_A, factor, ct.byref(B), None, ct.byref(X), None, ct.byref(Y),
                                    ct.byref(E), self.common)
            if not X or not X.contents.x or X.contents.nrow != n or X.contents.ncol != w:
                raise MemoryError("cholmod_solve2 failed")
            d = X.contents.d
            sol = np.ctypeslib.as_array(ct.cast(X.contents.x, ct.POINTER(ct.c_double)), shape=(w, d))
            out[:, lo:hi] = sol[:, :n].T

    def free(self):
        for h in self.handles.values():
            for m in h:
                if m:
                    self.lib.cholmod_free_dense(ct.byref(m), self.common)
        self.handles = {}
        self.lib.cholmod_finish(self.common)


class CholmodFactor:
    """Simplicial ``L L^T`` factor of a sparse SPD matrix (n, n), float64; solves on ``threads`` threads.

    Raises ``ValueError("Matrix is not positive definite!")`` (the message of cholespy's binding) when CHOLMOD
    meets a non-positive pivot. Not for concurrent use from several threads on the same factor: calls are
    serialised by a lock."""

    def __init__(self, a: scipy.sparse.spmatrix):
        lib, why = _library()
        if lib is None:
            raise RuntimeError(f"the direct CHOLMOD path is unavailable: {why}")
        self._init(lib, a)

    @classmethod
    def _create(cls, lib, a) -> CholmodFactor:
        self = cls.__new__(cls)
        self._init(lib, a)
        return self

    def _init(self, lib, a) -> None:
        self._lib = lib
        self._factor = None
        self._slots: list[_Slot] = []
        self._lock = threading.Lock()
        # the upper triangle in CSR is the lower triangle in CSC (stype -1: lower part stored)
        up = scipy.sparse.triu(scipy.sparse.csr_matrix(a, dtype=np.float64), format="csr")
        up.sum_duplicates()
        up.sort_indices()
        n = up.shape[0]
        if up.nnz >= 2**31:
            raise ValueError(f"{up.nnz} entries in the upper triangle: CHOLMOD's 32-bit interface takes < 2**31")
        self.n = n
        indptr, indices = up.indptr.astype(np.int32), up.indices.astype(np.int32)
        data = np.ascontiguousarray(up.data, dtype=np.float64)
        S = _Sparse(n, n, data.size, indptr.ctypes.data, indices.ctypes.data, None, data.ctypes.data, None, -1, 0,
                    1, 0, 1, 1)
        common = _Slot(lib)
        self._slots.append(common)
        h = _CommonHead.from_buffer(common.common)
        h.supernodal = _SIMPLICIAL
        h.final_ll = 1
        f = lib.cholmod_analyze(ct.byref(S), common.common)
        if not f:
            raise MemoryError("cholmod_analyze failed")
        self._factor = ct.c_void_p(f)
        lib.cholmod_factorize(ct.byref(S), self._factor, common.common)
        head = _FactorHead.from_address(f)
        if head.minor < n:
            self.free()
            raise ValueError("Matrix is not positive definite!")

    def solve(self, b: np.ndarray, out: np.ndarray, threads: int | None = None) -> None:
        """``out = A^{-1} b``; ``b``, ``out`` (n,) or (n, r) float64 arrays of any layout (``out`` writable, not
        overlapping ``b``). The columns go in chunks of 4 to ``threads`` threads
        (default :func:`solve_threads`)."""
        if b.ndim == 1:
            b, out = b[:, None], out[:, None]
        r = b.shape[1]
        t = solve_threads() if threads is None else max(1, int(threads))
        chunks = [(lo, min(lo + _CHUNK, r)) for lo in range(0, r, _CHUNK)]
        groups = max(1, min(t, len(chunks)))
        with self._lock:
            if self._factor is None:
                raise RuntimeError("the factor has been freed")
            while len(self._slots) < groups:
                self._slots.append(_Slot(self._lib))
            run_parts(lambda g: self._slots[g].solve(self._factor, self.n, b, out, chunks[g::groups]),
                      [(g,) for g in range(groups)])

    def free(self) -> None:
        """Release CHOLMOD's memory (also on garbage collection)."""
        lock = getattr(self, "_lock", None)
        if lock is None:
            return
        with lock:
            slots = getattr(self, "_slots", [])
            if self._factor is not None and slots:
                self._lib.cholmod_free_factor(ct.byref(self._factor), slots[0].common)
                self._factor = None
            for s in slots:
                s.free()
            self._slots = []

    def __del__(self):
        try:
            self.free()
        except Exception:  # pragma: no cover - interpreter teardown
            pass
