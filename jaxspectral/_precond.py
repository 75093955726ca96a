"""Block preconditioners approximating ``(C + sigma M)^{-1}`` for :func:`jaxspectral._lobpcg.lobpcg`.

Every preconditioner is an :class:`equinox.Module` (a pytree, so it can be an argument of a jitted function) with
``__call__(R: (n, b)) -> (n, b)`` that treats the whole block in one application (one V-cycle or one block
triangular solve per LOBPCG iteration, never one per column).

- :class:`JacobiPreconditioner`: ``R / diag(C + sigma M)``; a cheap baseline, weak on cotangent Laplacians.
- :class:`AMGPreconditioner`: one smoothed-aggregation V-cycle (hierarchy built once with pyamg on the host,
  stored as JAX arrays; Chebyshev smoothing, dense Cholesky on the coarsest level). Runs entirely in JAX, so it
  runs on GPU and under ``vmap``.
- :class:`FactorizedPreconditioner`: a sparse Cholesky (CHOLMOD) or LU (SuperLU) factor of ``C + sigma M`` on the
  host, applied through :func:`jax.pure_callback`. The fastest choice on CPU; on an accelerator each application
  is a host round trip.

``sigma`` defaults to ``0.01 * 4 pi / area`` (1% of Weyl's estimate of the first non-zero eigenvalue), the
default shift of :func:`~jaxspectral._lobpcg.lobpcg`.

References
----------
- Vanek, Mandel, Brezina (1996), Algebraic multigrid by smoothed aggregation; Bell, Olson, Schroder, PyAMG.
- Adams, Brezina, Hu, Tuminaro (2003), Parallel multigrid smoothing: polynomial versus Gauss-Seidel (Chebyshev
  smoothing on the upper part ``[lambda_max / 30, 1.1 lambda_max]`` of the Jacobi-scaled spectrum).
- Saad (2003), Iterative Methods for Sparse Linear Systems, Alg. 12.1 (Chebyshev iteration).
"""

from __future__ import annotations

import itertools
import threading
import weakref
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
from jaxtyping import Array, Float, Int

from ._factor import factorize_spd, solve_by_handle
from ._sparse import SymmetricSparse

__all__ = [
    "default_shift",
    "EllMatrix",
    "JacobiPreconditioner",
    "AMGPreconditioner",
    "FactorizedPreconditioner",
]


def default_shift(mass: SymmetricSparse) -> Array:
    """``0.01 * 4 pi / area`` with ``area = sum of all entries of mass``: 1% of Weyl's estimate of ``lambda_1``.

    Parameters
    ----------
    mass : SymmetricSparse, shape (n, n)
        Lumped, Voronoi or FEM mass matrix.

    Returns
    -------
    Array, float, shape ()
        The shift, traced (works inside ``jit``).
    """
    area = jnp.sum(mass.diag) + 2 * jnp.sum(mass.offdiag)
    return 0.01 * 4 * jnp.pi / area


def _host_shift(mass: SymmetricSparse, sigma: float | None) -> float:
    return float(default_shift(mass)) if sigma is None else float(sigma)


# ---------------------------------------------------------------------------------------------------------------
# Padded row storage ("ELLPACK"): y[i] = sum_d val[i, d] * x[nbr[i, d]]. On CPU an unrolled loop of gathers is
# ~10x faster than ``segment_sum`` over COO for (n, b) blocks (measured on cat, n = 7207, b = 120: 2.3 ms vs 23 ms);
# on GPU it is a plain coalesced gather. Rows longer than the ELL width spill into a COO remainder.
# ---------------------------------------------------------------------------------------------------------------
def _ell_arrays(rows: np.ndarray, cols: np.ndarray, n_rows: int, width_cap: int | None = None):
    """Host: ELL layout of the entries ``(rows[e], cols[e])``.

    Returns ``nbr (n_rows, D)``, ``slot_entry (n_rows, D)`` (entry index or ``-1`` for padding) and the entry indices
    of the COO remainder (rows longer than ``D``). ``D`` is the largest row length, capped at ``width_cap``
    (default: the mean row length + 2, at least 4): padding every row to the longest one (22 on the cat's
    Laplacian, mean 6) made the stiffness product 2.7x slower (b = 120: 6.1 against 2.3 ms with D = 8).
    """
    rows = np.asarray(rows, np.int64)
    cols = np.asarray(cols, np.int64)
    order = np.lexsort((cols, rows))
    r = rows[order]
    deg = np.bincount(r, minlength=n_rows)
    if width_cap is None:
        width_cap = max(int(np.ceil(deg.mean())) + 2, 4) if deg.size else 4
    width = int(deg.max()) if deg.size and deg.max() > 0 else 1
    width = min(width, width_cap)  # long rows' extra entries go to the COO remainder
    start = np.concatenate([[0], np.cumsum(deg)[:-1]])
    slot = np.arange(r.size) - start[r]
    in_ell = slot < width
    nbr = np.zeros((n_rows, width), dtype=np.int64)
    slot_entry = np.full((n_rows, width), -1, dtype=np.int64)
    nbr[r[in_ell], slot[in_ell]] = cols[order][in_ell]
    slot_entry[r[in_ell], slot[in_ell]] = order[in_ell]
    rest = order[~in_ell]
    return nbr.astype(np.int32), slot_entry, rest


_ELL_GROUP = 8


def _ell_apply(nbr: Array, val: Array, x: Array, difference: bool = False) -> Array:
    """``sum_d val[:, d] * x[nbr[:, d]]`` (or ``* (x[nbr[:, d]] - x)`` with ``difference``), shape (n_rows, b).

    The slots are visited in a ``fori_loop`` over groups of ``_ELL_GROUP`` unrolled gathers. A fully unrolled sum
    is as fast alone (2-4 ms for cat, b = 120) but XLA then fuses chains of such products (a Chebyshev smoother)
    into one kernel that recomputes each operand inside every gather: 10-30x slower (measured, jax 0.10 CPU). The
    loop boundary keeps each product a separate kernel.
    """
    n_rows, width = nbr.shape
    groups = -(-width // _ELL_GROUP)
    pad = groups * _ELL_GROUP - width
    nbr_g = jnp.pad(jnp.asarray(nbr), ((0, 0), (0, pad))).T.reshape(groups, _ELL_GROUP, n_rows)
    val_g = jnp.pad(val, ((0, 0), (0, pad))).T.reshape(groups, _ELL_GROUP, n_rows)

    def body(i, y):
        for j in range(_ELL_GROUP):
            xj = x[nbr_g[i, j]]
            y = y + val_g[i, j][:, None] * ((xj - x) if difference else xj)
        return y

    return jax.lax.fori_loop(0, groups, body, jnp.zeros((n_rows,) + x.shape[1:], x.dtype))


class EllMatrix(eqx.Module):
    """A general sparse matrix (n_rows, n_cols) in padded-row (ELL) storage plus a COO remainder.

    Parameters
    ----------
    nbr : Array, int32, shape (n_rows, D)
        Column index of each slot (``0`` for padding slots, whose value is ``0``).
    val : Array, float, shape (n_rows, D)
        Value of each slot.
    rest_rows, rest_cols : Array, int32, shape (q,)
        COO remainder (entries of rows longer than ``D``), rows sorted.
    rest_val : Array, float, shape (q,)
    n_cols : int
        Static number of columns.
    """

    nbr: Int[Array, "n D"]
    val: Float[Array, "n D"]
    rest_rows: Int[Array, " q"]
    rest_cols: Int[Array, " q"]
    rest_val: Float[Array, " q"]
    n_cols: int = eqx.field(static=True)

    @classmethod
    def from_scipy(cls, a: scipy.sparse.spmatrix, dtype: Any) -> EllMatrix:
        """Host: convert a SciPy sparse matrix."""
        a = scipy.sparse.coo_matrix(a)
        nbr, slot_entry, rest = _ell_arrays(a.row, a.col, a.shape[0])
        data = np.concatenate([a.data, [0.0]])
        val = data[slot_entry]  # -1 -> appended 0
        return cls(
            jnp.asarray(nbr),
            jnp.asarray(val, dtype),
            jnp.asarray(a.row[rest], jnp.int32),
            jnp.asarray(a.col[rest], jnp.int32),
            jnp.asarray(a.data[rest], dtype),
            int(a.shape[1]),
        )

    @property
    def shape(self) -> tuple[int, int]:
        return (self.nbr.shape[0], self.n_cols)

    def __matmul__(self, x: Float[Array, "m b"]) -> Float[Array, "n b"]:
        y = _ell_apply(self.nbr, self.val, x)
        if self.rest_rows.shape[0]:
            y = y + jax.ops.segment_sum(
                self.rest_val[:, None] * x[self.rest_cols], self.rest_rows, num_segments=y.shape[0],
                indices_are_sorted=True,
            )
        return y


# ---------------------------------------------------------------------------------------------------------------
# Jacobi
# ---------------------------------------------------------------------------------------------------------------
class JacobiPreconditioner(eqx.Module):
    """``R / diag(C + sigma M)`` (diagonal scaling): cheap, parallel, weak (iteration counts grow with n).

    Parameters
    ----------
    inv_diag : Array, float, shape (n,)
        ``1 / diag(C + sigma M)``.
    """

    inv_diag: Float[Array, " n"]

    @classmethod
    def build(cls, stiffness: SymmetricSparse, mass: SymmetricSparse, sigma: float | Array | None = None
              ) -> JacobiPreconditioner:
        """Works inside ``jit`` (no host work).

        Parameters
        ----------
        stiffness, mass : SymmetricSparse, shape (n, n)
        sigma : float or Array, optional
            Shift; default :func:`default_shift`.
        """
        sigma = default_shift(mass) if sigma is None else sigma
        return cls(1.0 / (stiffness.diag + sigma * mass.diag))

    def __call__(self, r: Float[Array, "n b"]) -> Float[Array, "n b"]:
        return self.inv_diag[:, None] * r


# ---------------------------------------------------------------------------------------------------------------
# Smoothed-aggregation AMG, one V-cycle per application, all in JAX
# ---------------------------------------------------------------------------------------------------------------
class _AMGLevel(eqx.Module):
    a: EllMatrix  # level operator
    p: EllMatrix  # prolongation to this level from the next coarser one (n_l, n_{l+1})
    r: EllMatrix  # restriction P^T (n_{l+1}, n_l)
    inv_diag: Float[Array, " n"]
    lmax: Float[Array, ""]  # spectral radius estimate of D^{-1} A


def _chebyshev(level: _AMGLevel, rhs: Array, degree: int) -> Array:
    """Degree-``degree`` Chebyshev approximation of ``A^{-1} rhs`` (zero initial guess), Jacobi scaled, targeting the
    interval ``[lmax / 30, 1.1 lmax]`` of ``D^{-1} A`` (Adams et al. 2003; Saad 2003, Alg. 12.1)."""
    hi = 1.1 * level.lmax
    lo = level.lmax / 30.0
    theta = (hi + lo) / 2
    delta = (hi - lo) / 2
    sigma1 = theta / delta
    rho = 1.0 / sigma1
    dinv = level.inv_diag[:, None]
    d = dinv * rhs / theta
    x = d
    res = rhs
    for _ in range(degree - 1):
        res = res - level.a @ d
        rho_new = 1.0 / (2 * sigma1 - rho)
        d = rho_new * rho * d + (2 * rho_new / delta) * (dinv * res)
        rho = rho_new
        x = x + d
    return x


class AMGPreconditioner(eqx.Module):
    """One symmetric V-cycle of smoothed-aggregation AMG for ``C + sigma M``, applied to a whole block.

    The hierarchy (aggregates, smoothed prolongators, Galerkin coarse operators) is built once on the host with
    pyamg; everything stored here is a JAX array, so the application is pure JAX (jit, vmap, GPU).

    Parameters
    ----------
    levels : list of _AMGLevel
        Fine to second-coarsest: operator, prolongator, restriction, inverse diagonal, ``lambda_max(D^{-1} A)``.
    coarse_chol : Array, float, shape (n_c, n_c)
        Lower Cholesky factor of the coarsest operator (dense).
    degree : int
        Chebyshev degree of the pre- and post-smoother (static).

    Notes
    -----
    The same polynomial pre- and post-smoothes from a zero guess, so the V-cycle is a symmetric positive definite
    operator, as LOBPCG's theory assumes. The hierarchy depends on the values of ``C`` and ``M``; an old one stays
    a valid (slightly weaker) preconditioner after small changes of the mesh.
    """

    levels: list
    coarse_chol: Float[Array, "nc nc"]
    degree: int = eqx.field(static=True)

    @classmethod
    def build(cls, stiffness: SymmetricSparse, mass: SymmetricSparse, sigma: float | None = None, *,
              degree: int = 3, max_coarse: int = 300, strength: str | tuple = "symmetric") -> AMGPreconditioner:
        """Host: build the hierarchy of ``C + sigma M`` with ``pyamg.smoothed_aggregation_solver``.

        Parameters
        ----------
        stiffness, mass : SymmetricSparse, shape (n, n)
            Concrete values (not inside ``jit``).
        sigma : float, optional
            Shift; default :func:`default_shift`.
        degree : int
            Chebyshev smoother degree (matrix products per smoothing sweep: ``degree - 1`` plus one residual).
        max_coarse : int
            Largest coarsest level, solved by dense Cholesky.
        strength : str or tuple
            pyamg strength-of-connection measure.

        Returns
        -------
        AMGPreconditioner
            Values in the dtype of ``stiffness``.
        """
        import pyamg

        dtype = stiffness.dtype
        a = (stiffness.to_scipy() + _host_shift(mass, sigma) * mass.to_scipy()).astype(np.float64).tocsr()
        ml = pyamg.smoothed_aggregation_solver(a, symmetry="hermitian", strength=strength, max_coarse=max_coarse,
                                               keep=False)
        levels = []
        for lv in ml.levels[:-1]:
            al = lv.A.tocsr()
            dinv = 1.0 / al.diagonal()
            lmax = pyamg.util.linalg.approximate_spectral_radius(scipy.sparse.diags(dinv) @ al, maxiter=30)
            levels.append(_AMGLevel(EllMatrix.from_scipy(al, dtype), EllMatrix.from_scipy(lv.P, dtype),
                                    EllMatrix.from_scipy(lv.P.T.tocsr(), dtype), jnp.asarray(dinv, dtype),
                                    jnp.asarray(lmax, dtype)))
        ac = ml.levels[-1].A.toarray()
        chol = np.linalg.cholesky(0.5 * (ac + ac.T))
        return cls(levels, jnp.asarray(chol, dtype), degree)

    @property
    def n_levels(self) -> int:
        return len(self.levels) + 1

    def _vcycle(self, i: int, rhs: Array) -> Array:
        if i == len(self.levels):
            return jax.scipy.linalg.cho_solve((self.coarse_chol, True), rhs)
        lv = self.levels[i]
        x = _chebyshev(lv, rhs, self.degree)
        res = rhs - lv.a @ x
        x = x + lv.p @ self._vcycle(i + 1, lv.r @ res)
        res = rhs - lv.a @ x
        return x + _chebyshev(lv, res, self.degree)

    def __call__(self, r: Float[Array, "n b"]) -> Float[Array, "n b"]:
        return self._vcycle(0, r)


# ---------------------------------------------------------------------------------------------------------------
# Host factorization through pure_callback
# ---------------------------------------------------------------------------------------------------------------
_FACTORS: dict[int, Any] = {}
_FACTORS_LOCK = threading.Lock()
_NEXT_ID = itertools.count(1)


def _release(key: int) -> None:
    with _FACTORS_LOCK:
        _FACTORS.pop(key, None)


def _lookup(key: int):
    with _FACTORS_LOCK:
        factor = _FACTORS.get(key)
    if factor is None:
        raise RuntimeError(f"FactorizedPreconditioner: factor {key} was released (its preconditioner object was "
                           "garbage collected); keep the object returned by FactorizedPreconditioner.build alive")
    return factor


def _solve_host(handle: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Host side of :class:`FactorizedPreconditioner`; ``handle`` (...) and ``r`` (..., n, b) broadcast."""
    return solve_by_handle(handle, r, _lookup)


class FactorizedPreconditioner(eqx.Module):
    """Exact ``(C + sigma M)^{-1}`` from a host sparse factorization, applied to a block in one callback.

    Parameters
    ----------
    handle : Array, int32, shape ()
        Key of the factor in a host registry. It is a pytree *leaf*, not static data: two preconditioners of the
        same size share one compiled LOBPCG kernel, and a new factor (e.g. after the mesh moved) needs no
        recompilation.
    n : int
        Static matrix size.

    Notes
    -----
    A sparse Cholesky factor (CHOLMOD, from the ``cholespy`` wheel) when installed, else SciPy's SuperLU in
    symmetric mode with a minimum-degree ordering of ``A + A^T`` (``jaxspectral._factor.factorize_spd``).
    The factor is freed when the object returned by :meth:`build` is garbage collected; copies made by
    ``jit`` flattening share its key but do not keep it alive. Applying it inside ``jit`` is a host callback
    (``jax.pure_callback``, ``vmap_method="broadcast_all"``): one round trip per LOBPCG iteration, fast on CPU, a
    synchronisation point on accelerators. Not differentiable (a preconditioner needs no derivative).
    """

    handle: Int[Array, ""]
    n: int = eqx.field(static=True)

    @classmethod
    def build(cls, stiffness: SymmetricSparse, mass: SymmetricSparse, sigma: float | None = None
              ) -> FactorizedPreconditioner:
        """Host: factorize ``C + sigma M``.

        Parameters
        ----------
        stiffness, mass : SymmetricSparse, shape (n, n)
            Concrete values (not inside ``jit``).
        sigma : float, optional
            Shift (must make the matrix definite); default :func:`default_shift`.
        """
        a = (stiffness.to_scipy() + _host_shift(mass, sigma) * mass.to_scipy()).astype(np.float64)
        factor = factorize_spd(a)
        key = next(_NEXT_ID)
        with _FACTORS_LOCK:
            _FACTORS[key] = factor
        obj = cls(jnp.asarray(key, jnp.int32), a.shape[0])
        weakref.finalize(obj, _release, key)
        return obj

    def __call__(self, r: Float[Array, "n b"]) -> Float[Array, "n b"]:
        out = jax.ShapeDtypeStruct(r.shape, r.dtype)
        return jax.pure_callback(_solve_host, out, self.handle, r, vmap_method="broadcast_all")
