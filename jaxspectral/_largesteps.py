r"""Laplacian-preconditioned ("large steps") shape parameterisation (Nicolet, Jacobson & Jakob 2021, "Large Steps in
Inverse Rendering of Geometry", ACM TOG 40(6)), in the conventions of their ``largesteps`` package.

Instead of the vertex positions ``x`` (n, 3), optimise the differential coordinates ``u = A x`` with
``A = I + lambda L`` (or ``(1 - alpha) I + alpha L``), ``L`` the uniform (combinatorial, ``L = D - adjacency``)
or the cotangent Laplacian of the initial mesh, and recover ``x = A^{-1} u`` by a sparse Cholesky solve. A
gradient step on ``u`` is a step on ``x`` preconditioned by ``A^{-2}`` (a Sobolev gradient): high-frequency
components of the gradient, which fold and tangle the mesh, are damped by ``(1 + lambda mu)^{-2}`` for a Laplacian
eigenvalue ``mu``, so much larger steps keep the mesh well shaped.

- :func:`parameterization_matrix`: ``A`` as a :class:`~jaxspectral.SymmetricSparse` (pure JAX; largesteps'
  ``compute_matrix``);
- :class:`DifferentialSystem`: ``A`` with a host Cholesky factor (CHOLMOD through ``cholespy``, SuperLU
  otherwise; ``jaxspectral._factor``), built once and reused by every step: factors are shared by digest of the
  matrix, so rebuilding the same matrix (same connectivity for the uniform Laplacian, same vertices for the
  cotangent one) does not refactorise;
- :func:`to_differential` (``u = A x``) and :func:`from_differential` (``x = A^{-1} u``, differentiable: its VJP is
  another solve with the same symmetric ``A``);
- :func:`uniform_adam`: largesteps' ``AdamUniform`` (Adam whose second moment is replaced by its maximum over each
  parameter array, one scalar) as an optax ``GradientTransformation``.

Conventions, checked against ``largesteps`` 0.2.2 (``tests/test_largesteps.py``, float64): the uniform Laplacian
has the vertex degrees on the diagonal and ``-1`` per edge; largesteps' cotangent Laplacian has off-diagonal
entries ``-(cot a + cot b)`` (the sum, not the half-sum), i.e. ``2 C`` with ``C`` the library's stiffness
(:func:`jaxspectral.laplacian`, ``C == -igl.cotmatrix``). Both are computed from the mesh the system is built on
and stay fixed while the vertices move (as largesteps does): the factor is made once.

The solve runs on the host through :func:`jax.pure_callback` (float64 factor, result cast to the input dtype):
one host round trip per call, cheap on CPU (16k vertices, 3 right-hand sides: about a millisecond), a
synchronisation point on accelerators. Reverse mode only (``jax.grad``, ``jax.vjp``); the matrix ``A`` is a
constant (no gradient flows to it).
"""

from __future__ import annotations

import hashlib
import itertools
import threading
import weakref
from typing import Any, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, Int

from ._factor import HostFactor, factorize_spd, solve_by_handle
from ._mesh import Mesh
from ._operators import laplacian
from ._sparse import SparsityPattern, SymmetricSparse

__all__ = [
    "uniform_laplacian",
    "parameterization_matrix",
    "DifferentialSystem",
    "to_differential",
    "from_differential",
    "ScaleByUniformAdamState",
    "scale_by_uniform_adam",
    "uniform_adam",
]

LaplacianKind = Literal["uniform", "cotangent"]


def _edge_pattern(mesh: Mesh) -> SparsityPattern:
    edges = np.asarray(mesh.topology.edges)
    return SparsityPattern(mesh.n_vertices, edges[:, 0], edges[:, 1])


def uniform_laplacian(mesh: Mesh, dtype: Any = None) -> SymmetricSparse:
    r"""Combinatorial (uniform) Laplacian ``L = D - W``: vertex degree on the diagonal, ``-1`` per edge.

    Parameters
    ----------
    mesh : Mesh
        Only its connectivity is used.
    dtype : dtype, optional
        Default: the dtype of ``mesh.vertices``.

    Returns
    -------
    SymmetricSparse, shape (n, n)
        Positive semi-definite, ``L @ 1 == 0``; on the edge pattern of the mesh.
    """
    dtype = mesh.vertices.dtype if dtype is None else dtype
    edges = np.asarray(mesh.topology.edges)
    degree = np.bincount(edges.ravel(), minlength=mesh.n_vertices)
    return SymmetricSparse(_edge_pattern(mesh), jnp.asarray(degree, dtype), -jnp.ones(edges.shape[0], dtype))


def _check_options(lambda_: float, alpha: float | None, laplacian_kind: str) -> None:
    if laplacian_kind not in ("uniform", "cotangent"):
        raise ValueError(f"laplacian must be 'uniform' or 'cotangent'; got {laplacian_kind!r}")
    if alpha is not None and not 0.0 <= alpha < 1.0:
        raise ValueError(f"alpha must lie in [0, 1); got {alpha}")
    if alpha is None and not lambda_ >= 0.0:
        raise ValueError(f"lambda_ must be >= 0; got {lambda_}")


def parameterization_matrix(mesh: Mesh, lambda_: float = 10.0, *, alpha: float | None = None,
                            laplacian_kind: LaplacianKind = "uniform") -> SymmetricSparse:
    r"""The parameterisation matrix ``A = I + lambda L`` (or ``(1 - alpha) I + alpha L``) of largesteps'
    ``compute_matrix``.

    Parameters
    ----------
    mesh : Mesh
        Vertices (n, 3) float32/float64 and faces; the cotangent Laplacian is computed at these vertices.
    lambda_ : float
        ``A = I + lambda_ L`` (``lambda_ >= 0``; the paper uses 10-100 with the uniform Laplacian).
    alpha : float in [0, 1), optional
        If given, ``A = (1 - alpha) I + alpha L`` instead (largesteps' alternative, whose scale varies less).
    laplacian_kind : {"uniform", "cotangent"}
        ``L``: :func:`uniform_laplacian`, or largesteps' cotangent Laplacian ``2 C`` (``C`` the stiffness of
        :func:`jaxspectral.laplacian`: off-diagonal ``-(cot a + cot b)``).

    Returns
    -------
    SymmetricSparse, shape (n, n), dtype of the vertices
        Symmetric positive definite for ``lambda_ >= 0`` (``alpha < 1``) on a mesh without degenerate faces.
    """
    _check_options(lambda_, alpha, laplacian_kind)
    dtype = mesh.vertices.dtype
    if laplacian_kind == "uniform":
        lap = uniform_laplacian(mesh, dtype)
    else:
        C, _ = laplacian(mesh, mass="lumped")
        lap = C * 2.0
    eye = SymmetricSparse(SparsityPattern.diagonal(mesh.n_vertices), jnp.ones(mesh.n_vertices, dtype),
                          jnp.zeros(0, dtype))
    if alpha is None:
        return eye + lap * lambda_
    return eye * (1.0 - alpha) + lap * alpha


# -- host factor registry ------------------------------------------------------------------------------------------
_LOCK = threading.Lock()
_NEXT = itertools.count(1)
_FACTORS: dict[int, HostFactor] = {}
_REFS: dict[int, int] = {}
_BY_DIGEST: dict[str, int] = {}
#: number of factorisations made so far (tests check that unchanged matrices are not refactorised)
N_FACTORIZATIONS = [0]


def _digest(matrix: SymmetricSparse) -> str:
    h = hashlib.sha1(matrix.pattern._digest.encode())
    h.update(np.asarray(matrix.diag, np.float64).tobytes())
    h.update(np.asarray(matrix.offdiag, np.float64).tobytes())
    return h.hexdigest()


def _acquire(matrix: SymmetricSparse) -> int:
    key = _digest(matrix)
    with _LOCK:
        handle = _BY_DIGEST.get(key)
        if handle is not None:
            _REFS[handle] += 1
            return handle
    factor = factorize_spd(matrix.to_scipy())
    N_FACTORIZATIONS[0] += 1
    with _LOCK:
        handle = next(_NEXT)
        _FACTORS[handle] = factor
        _REFS[handle] = 1
        _BY_DIGEST[key] = handle
    return handle


def _release(handle: int) -> None:
    with _LOCK:
        _REFS[handle] -= 1
        if _REFS[handle] == 0:
            del _REFS[handle]
            _FACTORS.pop(handle, None)
            for key in [k for k, h in _BY_DIGEST.items() if h == handle]:
                del _BY_DIGEST[key]


def _lookup(key: int) -> HostFactor:
    with _LOCK:
        factor = _FACTORS.get(key)
    if factor is None:
        raise RuntimeError(f"DifferentialSystem: factor {key} was released (the DifferentialSystem returned by "
                           "DifferentialSystem.build was garbage collected); keep that object alive")
    return factor


def _solve_host(handle: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``A^{-1} b`` on the host; ``handle`` (...) and ``b`` (..., n, c) broadcast (``vmap``)."""
    return solve_by_handle(handle, b, _lookup)


def _callback_solve(handle: Array, b: Array) -> Array:
    return jax.pure_callback(_solve_host, jax.ShapeDtypeStruct(b.shape, b.dtype), handle, b,
                             vmap_method="broadcast_all")


@jax.custom_vjp
def _solve(handle: Array, b: Array) -> Array:
    return _callback_solve(handle, b)


def _solve_fwd(handle: Array, b: Array) -> tuple[Array, Array]:
    return _callback_solve(handle, b), handle


def _solve_bwd(handle: Array, g: Array) -> tuple[None, Array]:
    return None, _callback_solve(handle, g)  # A is symmetric: the VJP of b -> A^{-1} b is g -> A^{-1} g


_solve.defvjp(_solve_fwd, _solve_bwd)


class DifferentialSystem(eqx.Module):
    r"""``A = I + lambda L`` with a host sparse Cholesky factor, for :func:`to_differential` /
    :func:`from_differential`.

    Parameters
    ----------
    matrix : SymmetricSparse, shape (n, n)
        ``A`` (values are pytree leaves; they are only used by :func:`to_differential`).
    handle : Array, int32, shape ()
        Key of the factor in a host registry: a traced leaf, so a new system of the same size (another mesh,
        another lambda) runs through the same compiled step.
    n : int
        Static size.
    lambda_ : Array, shape ()
        ``lambda`` of ``A = I + lambda L`` (NaN for :meth:`from_matrix`), in the matrix dtype; a pytree leaf, not
        static, so that a lambda continuation (:func:`jaxspectral.optimize_shape` with a schedule) does not
        recompile.

    Notes
    -----
    Build with :meth:`build` (from a mesh) or :meth:`from_matrix` (any SPD ``A``), on the host. Factors are shared
    by digest of the pattern and the values: building the same matrix again reuses the factor (no
    refactorisation); :meth:`refresh` rebuilds the matrix at new vertex positions and refactorises only if it
    changed (never for the uniform Laplacian, which depends on the connectivity alone). The factor is freed when
    the last object returned by :meth:`build` / :meth:`from_matrix` / :meth:`refresh` sharing it is garbage
    collected; copies made by ``jit`` flattening share the key but do not keep it alive.
    """

    matrix: SymmetricSparse
    handle: Int[Array, ""]
    n: int = eqx.field(static=True)
    lambda_: float | Array = 10.0  # a leaf: systems of other lambdas run through the same compiled step
    alpha: float | None = eqx.field(static=True, default=None)
    laplacian_kind: str = eqx.field(static=True, default="uniform")

    @classmethod
    def build(cls, mesh: Mesh, lambda_: float = 10.0, *, alpha: float | None = None,
              laplacian_kind: LaplacianKind = "uniform") -> DifferentialSystem:
        """Host: :func:`parameterization_matrix` of ``mesh`` and its factor (see that function for the options)."""
        matrix = parameterization_matrix(mesh, lambda_, alpha=alpha, laplacian_kind=laplacian_kind)
        return cls._make(matrix, lambda_, alpha, laplacian_kind)

    @classmethod
    def from_matrix(cls, matrix: SymmetricSparse) -> DifferentialSystem:
        """Host: factor any symmetric positive definite ``matrix`` (concrete values)."""
        return cls._make(matrix, float("nan"), None, "custom")

    @classmethod
    def _make(cls, matrix: SymmetricSparse, lambda_: float, alpha: float | None, kind: str) -> DifferentialSystem:
        if isinstance(matrix.diag, jax.core.Tracer):
            raise TypeError("DifferentialSystem is built on the host: call it outside jit (concrete matrix values)")
        handle = _acquire(matrix)
        obj = cls(matrix, jnp.asarray(handle, jnp.int32), matrix.shape[0], jnp.asarray(lambda_, matrix.diag.dtype),
                  alpha, kind)
        weakref.finalize(obj, _release, handle)
        return obj

    def refresh(self, mesh: Mesh) -> DifferentialSystem:
        """Host: the system of the same options at ``mesh``'s vertices (cotangent Laplacian) or connectivity; the
        factor is reused when the matrix is unchanged."""
        if self.laplacian_kind == "custom":
            raise ValueError("a system built with from_matrix has no mesh to refresh from; use from_matrix again")
        return DifferentialSystem.build(mesh, float(self.lambda_), alpha=self.alpha,
                                        laplacian_kind=self.laplacian_kind)  # type: ignore[arg-type]


def to_differential(x: Float[Array, "n c"], system: DifferentialSystem) -> Float[Array, "n c"]:
    r"""Differential coordinates ``u = A x`` (largesteps' ``to_differential``).

    Parameters
    ----------
    x : Array, float32/float64, shape (n,) or (n, c)
        Vertex positions (``c = 3``) or any per-vertex field.
    system : DifferentialSystem

    Returns
    -------
    Array, shape and dtype of ``x``
    """
    x = jnp.asarray(x)
    return system.matrix.astype(x.dtype) @ x


def from_differential(u: Float[Array, "n c"], system: DifferentialSystem) -> Float[Array, "n c"]:
    r"""Positions from differential coordinates, ``x = A^{-1} u`` (largesteps' ``from_differential``), by the
    system's host Cholesky factor.

    Parameters
    ----------
    u : Array, float32/float64, shape (n,) or (n, c)
    system : DifferentialSystem

    Returns
    -------
    Array, shape and dtype of ``u``
        Differentiable in reverse mode: the cotangent ``g`` of ``x`` becomes ``A^{-1} g`` (one more solve with the
        same factor). Works under ``jit`` and ``vmap`` (the solve is a :func:`jax.pure_callback`).
    """
    u = jnp.asarray(u)
    if u.shape[0] != system.n:
        raise ValueError(f"u has {u.shape[0]} rows; the system is {system.n} x {system.n}")
    b = u.reshape(system.n, -1)
    return _solve(system.handle, b).reshape(u.shape)


# -- uniform Adam --------------------------------------------------------------------------------------------------


class ScaleByUniformAdamState(NamedTuple):
    """State of :func:`scale_by_uniform_adam`: step count (int32, shape ()) and the two moments (like the
    parameters)."""

    count: Array
    mu: Any
    nu: Any


def scale_by_uniform_adam(b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8) -> optax.GradientTransformation:
    r"""Adam with its second moment replaced by the maximum over each parameter array (largesteps'
    ``AdamUniform``): ``m_hat / (eps + max_j sqrt(v_hat_j))``, one scalar per leaf.

    Dividing every coordinate by the same scalar keeps the direction of the (Laplacian-preconditioned) gradient,
    which per-coordinate Adam would distort.

    Parameters
    ----------
    b1, b2 : float
        Moment decay rates.
    eps : float
        Added to the maximum (outside the square root, as largesteps).

    Returns
    -------
    optax.GradientTransformation
        Updates ``m_hat / (eps + max sqrt(v_hat))`` (not yet scaled by a learning rate or negated).
    """

    def init_fn(params):
        zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
        return ScaleByUniformAdamState(jnp.zeros((), jnp.int32), zeros, zeros)

    def update_fn(updates, state, params=None):
        del params
        count = state.count + 1
        mu = jax.tree_util.tree_map(lambda m, g: b1 * m + (1 - b1) * g, state.mu, updates)
        nu = jax.tree_util.tree_map(lambda v, g: b2 * v + (1 - b2) * g * g, state.nu, updates)

        def scale(m, v):
            c1 = (1 - b1 ** count.astype(m.dtype))
            c2 = (1 - b2 ** count.astype(m.dtype))
            return (m / c1) / (eps + jnp.sqrt(jnp.max(v / c2)))

        return jax.tree_util.tree_map(scale, mu, nu), ScaleByUniformAdamState(count, mu, nu)

    return optax.GradientTransformation(init_fn, update_fn)


def uniform_adam(learning_rate: optax.ScalarOrSchedule = 0.1, b1: float = 0.9, b2: float = 0.999,
                 eps: float = 1e-8) -> optax.GradientTransformation:
    r"""largesteps' ``AdamUniform`` optimiser as an optax transformation: :func:`scale_by_uniform_adam` then
    ``-learning_rate``.

    Parameters
    ----------
    learning_rate : float or optax schedule
        largesteps' default is 0.1 (for their differential coordinates); see :func:`scale_by_uniform_adam` for
        the rest.

    Returns
    -------
    optax.GradientTransformation

    Examples
    --------
    >>> import jax.numpy as jnp, optax
    >>> import jaxspectral as js
    >>> opt = js.uniform_adam(0.1)
    >>> params = jnp.array([1.0, -2.0])
    >>> upd, state = opt.update(jnp.array([1.0, 0.5]), opt.init(params))
    >>> [round(float(x), 6) for x in upd]  # every coordinate divided by the largest |gradient|
    [-0.1, -0.05]
    """
    return optax.chain(scale_by_uniform_adam(b1, b2, eps), optax.scale_by_learning_rate(learning_rate))
