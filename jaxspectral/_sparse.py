"""A symmetric sparse matrix with a static pattern and differentiable values.

The pattern (which entries may be non-zero) comes from mesh topology and is fixed; the values are JAX arrays and
are the only pytree leaves, so ``jax.grad`` of anything computed from a :class:`SymmetricSparse` returns
cotangents on the pattern (O(nnz) memory), never an n x n array.
"""

from __future__ import annotations

import hashlib
from functools import cached_property

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
from jaxtyping import Array, Float

__all__ = ["SparsityPattern", "SymmetricSparse"]


class SparsityPattern:
    """Static pattern of a symmetric n x n matrix: the diagonal plus the strict upper-triangle entries ``(i, j)``.

    Parameters
    ----------
    n : int
        Matrix size.
    rows, cols : np.ndarray, int, shape (p,)
        Strict upper-triangle entries, ``rows < cols``, without duplicates. Empty for a diagonal matrix.
    """

    def __init__(self, n: int, rows: np.ndarray, cols: np.ndarray):
        rows = np.asarray(rows, dtype=np.int32).reshape(-1)
        cols = np.asarray(cols, dtype=np.int32).reshape(-1)
        if rows.shape != cols.shape:
            raise ValueError(f"rows and cols differ in length: {rows.shape} vs {cols.shape}")
        if rows.size and (np.any(rows >= cols) or rows.min() < 0 or cols.max() >= n):
            raise ValueError("pattern entries must satisfy 0 <= row < col < n")
        rows.setflags(write=False)
        cols.setflags(write=False)
        self.n = int(n)
        self.rows = rows
        self.cols = cols
        h = hashlib.sha1(np.int64(n).tobytes())
        h.update(rows.tobytes())
        h.update(cols.tobytes())
        self._digest = h.hexdigest()

    @classmethod
    def diagonal(cls, n: int) -> SparsityPattern:
        """The pattern of a diagonal n x n matrix."""
        empty = np.zeros(0, dtype=np.int32)
        return cls(n, empty, empty)

    @property
    def n_offdiag(self) -> int:
        """Number of stored strict upper-triangle entries."""
        return int(self.rows.size)

    @property
    def is_diagonal(self) -> bool:
        return self.rows.size == 0

    @cached_property
    def _full(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Both triangles sorted by row: (row, col, index into the upper-triangle values)."""
        r = np.concatenate([self.rows, self.cols])
        c = np.concatenate([self.cols, self.rows])
        idx = np.concatenate([np.arange(self.rows.size), np.arange(self.rows.size)]).astype(np.int32)
        order = np.lexsort((c, r))
        return r[order], c[order], idx[order]

    def __hash__(self) -> int:
        return hash(self._digest)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SparsityPattern) and other._digest == self._digest

    def __repr__(self) -> str:
        return f"SparsityPattern(n={self.n}, n_offdiag={self.n_offdiag})"

    def restrict(self, index: np.ndarray) -> tuple[SparsityPattern, np.ndarray]:
        """Pattern of the principal submatrix ``A[index][:, index]`` (host computation, cached per ``index``).

        Parameters
        ----------
        index : np.ndarray, int, shape (q,), or bool, shape (n,)
            Kept rows/columns, distinct, in the order they take in the submatrix (a boolean mask keeps ascending
            order). Must be concrete host data (it fixes a static pattern).

        Returns
        -------
        pattern : SparsityPattern
            The q x q pattern: the entries of ``self`` with both ends kept, renumbered by position in ``index``,
            sorted lexicographically.
        entries : np.ndarray, int32, shape (p',)
            For each of its off-diagonal entries, the position of the same entry in ``self.rows``/``self.cols``.
        """
        index = _as_index(index, self.n)
        h = hashlib.sha1(index.tobytes()).hexdigest()
        cache = self.__dict__.setdefault("_restrictions", {})
        if h not in cache:
            pos = -np.ones(self.n, dtype=np.int64)
            pos[index] = np.arange(index.size)
            a, b = pos[self.rows], pos[self.cols]
            kept = np.flatnonzero((a >= 0) & (b >= 0))
            lo, hi = np.minimum(a[kept], b[kept]), np.maximum(a[kept], b[kept])
            order = np.lexsort((hi, lo))
            entries = kept[order].astype(np.int32)
            entries.setflags(write=False)
            if len(cache) >= 8:  # a handful of index sets per pattern in practice (interior, a few crops)
                cache.pop(next(iter(cache)))
            cache[h] = (SparsityPattern(index.size, lo[order], hi[order]), entries)
        return cache[h]


def _as_index(index, n: int) -> np.ndarray:
    """Validate a static row/column selection: int indices (distinct, in ``[0, n)``) or a boolean mask (n,)."""
    if isinstance(index, jax.core.Tracer):
        raise TypeError("the index of a restriction must be concrete host data (a NumPy array), not a traced array: "
                        "it fixes the static sparsity pattern")
    index = np.asarray(index)
    if index.dtype == bool:
        if index.shape != (n,):
            raise ValueError(f"a boolean mask must have shape ({n},); got {index.shape}")
        return np.flatnonzero(index).astype(np.int32)
    if index.size and not np.issubdtype(index.dtype, np.integer):
        raise TypeError(f"index must hold integers or be a boolean mask; got dtype {index.dtype}")
    index = index.astype(np.int64).reshape(-1)
    if index.size and (index.min() < 0 or index.max() >= n):
        raise ValueError(f"index out of range for an {n} x {n} matrix: values must lie in [0, {n})")
    if np.unique(index).size != index.size:
        raise ValueError("index has repeated entries; a principal submatrix keeps each row/column once")
    return index.astype(np.int32)


def _union(a: SparsityPattern, b: SparsityPattern) -> tuple[SparsityPattern, np.ndarray, np.ndarray]:
    """Union pattern and the positions of ``a``'s and ``b``'s entries in it (host computation)."""
    ka = a.rows.astype(np.int64) * a.n + a.cols
    kb = b.rows.astype(np.int64) * b.n + b.cols
    keys = np.union1d(ka, kb)
    p = SparsityPattern(a.n, keys // a.n, keys % a.n)
    return p, np.searchsorted(keys, ka), np.searchsorted(keys, kb)


@jax.tree_util.register_pytree_node_class
class SymmetricSparse:
    """Symmetric sparse n x n matrix: ``A = diag(diag) + sum_e offdiag[e] (e_i e_j^T + e_j e_i^T)``.

    Parameters
    ----------
    pattern : SparsityPattern
        Static pattern; part of the pytree structure (equal patterns share compiled functions).
    diag : Array, float, shape (n,)
        Diagonal values (differentiable leaf).
    offdiag : Array, float, shape (p,)
        Values of the strict upper-triangle entries ``(pattern.rows[e], pattern.cols[e])`` (differentiable leaf);
        each value also stands for its mirror entry.

    Notes
    -----
    ``A @ x`` works for vectors (n,) and blocks (n, k) inside ``jit``/``grad``/``vmap``. Cotangents of a loss
    with respect to ``A`` are again a :class:`SymmetricSparse` on the same pattern: the cotangent of
    ``offdiag[e]`` is ``Abar[i, j] + Abar[j, i]`` of the dense cotangent.
    """

    def __init__(self, pattern: SparsityPattern, diag: Float[Array, " n"], offdiag: Float[Array, " p"]):
        self.pattern = pattern
        self.diag = diag
        self.offdiag = offdiag

    # -- pytree --------------------------------------------------------------------------------------------------
    def tree_flatten(self):
        return (self.diag, self.offdiag), self.pattern

    @classmethod
    def tree_unflatten(cls, pattern, children):
        obj = object.__new__(cls)
        obj.pattern = pattern
        obj.diag, obj.offdiag = children
        return obj

    # -- basic properties ----------------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return (self.pattern.n, self.pattern.n)

    @property
    def dtype(self):
        return jnp.result_type(self.diag)

    @property
    def nnz(self) -> int:
        """Number of stored non-zeros counting both triangles and the full diagonal."""
        return self.pattern.n + 2 * self.pattern.n_offdiag

    @property
    def is_diagonal(self) -> bool:
        return self.pattern.is_diagonal

    def diagonal(self) -> Float[Array, " n"]:
        """The diagonal, shape (n,)."""
        return self.diag

    def __repr__(self) -> str:
        return f"SymmetricSparse(n={self.pattern.n}, n_offdiag={self.pattern.n_offdiag}, dtype={self.dtype})"

    # -- products ------------------------------------------------------------------------------------------------
    def matvec(self, x: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
        """``A @ x`` for x of shape (n,) or (n, k)."""
        x = jnp.asarray(x)
        if x.shape[0] != self.pattern.n:
            raise ValueError(f"dimension mismatch: matrix is {self.shape}, operand has shape {x.shape}")
        d = self.diag.reshape((-1,) + (1,) * (x.ndim - 1))
        y = d * x
        if self.pattern.is_diagonal:
            return y
        r, c, idx = self.pattern._full
        v = self.offdiag[idx].reshape((-1,) + (1,) * (x.ndim - 1))
        contrib = jax.ops.segment_sum(v * x[c], r, num_segments=self.pattern.n, indices_are_sorted=True)
        return y + contrib

    def __matmul__(self, x):
        return self.matvec(x)

    def quadratic_form(self, x: Float[Array, " n"], y: Float[Array, " n"] | None = None) -> Array:
        """``x^T A y`` (``y = x`` by default) without forming ``A @ y`` densely row by row."""
        y = x if y is None else y
        val = jnp.sum(self.diag * x * y)
        if not self.pattern.is_diagonal:
            r, c = self.pattern.rows, self.pattern.cols
            val = val + jnp.sum(self.offdiag * (x[r] * y[c] + x[c] * y[r]))
        return val

    # -- algebra -------------------------------------------------------------------------------------------------
    def __mul__(self, s) -> SymmetricSparse:
        return SymmetricSparse(self.pattern, self.diag * s, self.offdiag * s)

    __rmul__ = __mul__

    def __truediv__(self, s) -> SymmetricSparse:
        return SymmetricSparse(self.pattern, self.diag / s, self.offdiag / s)

    def __neg__(self) -> SymmetricSparse:
        return SymmetricSparse(self.pattern, -self.diag, -self.offdiag)

    def __add__(self, other: SymmetricSparse) -> SymmetricSparse:
        if not isinstance(other, SymmetricSparse):
            return NotImplemented
        if other.pattern.n != self.pattern.n:
            raise ValueError(f"shape mismatch: {self.shape} + {other.shape}")
        diag = self.diag + other.diag
        if other.pattern == self.pattern:
            return SymmetricSparse(self.pattern, diag, self.offdiag + other.offdiag)
        if other.pattern.is_diagonal:
            return SymmetricSparse(self.pattern, diag, self.offdiag)
        if self.pattern.is_diagonal:
            return SymmetricSparse(other.pattern, diag, other.offdiag)
        p, ia, ib = _union(self.pattern, other.pattern)
        dtype = jnp.result_type(self.offdiag, other.offdiag)
        off = jnp.zeros(p.n_offdiag, dtype).at[ia].add(self.offdiag).at[ib].add(other.offdiag)
        return SymmetricSparse(p, diag, off)

    def __sub__(self, other: SymmetricSparse) -> SymmetricSparse:
        if not isinstance(other, SymmetricSparse):
            return NotImplemented
        return self + (-other)

    def restrict(self, index: np.ndarray) -> SymmetricSparse:
        """Principal submatrix ``A[index][:, index]``, e.g. the interior block of a Dirichlet problem.

        Parameters
        ----------
        index : np.ndarray, int, shape (q,), or bool, shape (n,)
            Kept rows/columns (distinct; a mask keeps ascending order). Static: host NumPy data, not a traced
            array (the values may be traced, so this works inside ``jit``/``grad``/``vmap``).

        Returns
        -------
        SymmetricSparse, shape (q, q)
            On :meth:`SparsityPattern.restrict` of this pattern; its values are gathers of this matrix's values,
            so cotangents flow back onto the full pattern (zero on the dropped rows, columns and entries).
        """
        idx = _as_index(index, self.pattern.n)
        pattern, entries = self.pattern.restrict(idx)
        return SymmetricSparse(pattern, self.diag[idx], self.offdiag[entries])

    def astype(self, dtype) -> SymmetricSparse:
        """The same matrix with its values cast to ``dtype`` (the pattern is shared).

        Parameters
        ----------
        dtype : dtype
            Target dtype of ``diag`` and ``offdiag``, e.g. ``jnp.float32``.

        Returns
        -------
        SymmetricSparse
        """
        return SymmetricSparse(self.pattern, self.diag.astype(dtype), self.offdiag.astype(dtype))

    # -- conversions (host / small only) -------------------------------------------------------------------------
    def to_scipy(self) -> scipy.sparse.csr_matrix:
        """SciPy CSR copy (host). Needs concrete values (not inside ``jit``)."""
        n = self.pattern.n
        diag = np.asarray(self.diag)
        off = np.asarray(self.offdiag)
        r, c = self.pattern.rows, self.pattern.cols
        rows = np.concatenate([np.arange(n), r, c])
        cols = np.concatenate([np.arange(n), c, r])
        vals = np.concatenate([diag, off, off])
        return scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(n, n))

    def todense(self) -> Float[Array, "n n"]:
        """Dense (n, n) array, for small matrices and tests only."""
        n = self.pattern.n
        a = jnp.zeros((n, n), self.dtype).at[jnp.arange(n), jnp.arange(n)].set(self.diag)
        if not self.pattern.is_diagonal:
            r, c = self.pattern.rows, self.pattern.cols
            a = a.at[r, c].add(self.offdiag).at[c, r].add(self.offdiag)
        return a

    @classmethod
    def from_scipy(cls, a, pattern: SparsityPattern | None = None, dtype=None) -> SymmetricSparse:
        """Build from a symmetric SciPy sparse matrix (its upper triangle is read).

        If ``pattern`` is given, values are read at its entries (entries absent from ``a`` become 0).
        """
        a = scipy.sparse.csr_matrix(a)
        n = a.shape[0]
        if a.shape != (n, n):
            raise ValueError(f"matrix must be square, got {a.shape}")
        if pattern is None:
            up = scipy.sparse.triu(a, k=1).tocoo()
            keep = up.data != 0
            pattern = SparsityPattern(n, up.row[keep], up.col[keep])
        off = np.asarray(a[pattern.rows, pattern.cols]).reshape(-1) if pattern.n_offdiag else np.zeros(0)
        diag = a.diagonal()
        dtype = dtype or a.dtype
        return cls(pattern, jnp.asarray(diag, dtype), jnp.asarray(off, dtype))
