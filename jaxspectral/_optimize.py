r"""Gradient-based shape optimisation through the eigensolver: spectral losses, geometric regularisers, Adam, and
an isospectralisation driver (Cosmo, Panine, Rampini, Ovsjanikov, Bronstein, Rodola, "Isospectralization, or how
to hear shape, style, and correspondence", CVPR 2019).

Building blocks (pure JAX functions, differentiable, float32/float64):

- spectral losses: :func:`eigenvalue_loss` (``1/i``-weighted, absolute or relative), :func:`eigenvalue_error`
  (mean relative error, the reported metric), :func:`hks_loss`, :func:`wks_loss` (descriptor matching on a mesh
  with the same connectivity as the target);
- regularisers of the displacement ``d = v - v0`` or the positions: :func:`laplacian_smoothness`,
  :func:`bilaplacian_smoothness`, :func:`l2_displacement`, :func:`volume_change` (signed volume of a closed
  surface), :func:`area_change`, :func:`flip_barrier` (signed area relative to the initial mesh: penalises faces
  about to flip or collapse) and :func:`quality_barrier` (triangle aspect ratio, against slivers);
- :func:`mesh_quality` (host check: flipped and degenerate faces);
- :func:`decay_schedule` (the regularisers' cosine decay, an optax schedule); :func:`adam_init` /
  :func:`adam_update` / :func:`cosine_decay` are deprecated aliases (optax);
- :class:`ShapeOptimizer`: a pure ``init`` / ``step`` pair over a :class:`ShapeState` pytree (parameters, optax
  state, LOBPCG warm-start block, preconditioner and large-steps factor handles) for a user's own loop under
  ``jit``;
- drivers: :func:`optimize_shape` (any loss of positions and eigenpairs; a thin loop over the jitted step with
  progress, callbacks, stopping rules, preconditioner refreshes and flip rejection) and :func:`isospectralize`
  (the preset).

Optimiser. Any optax ``GradientTransformation`` (``optimizer=``); the default is ``optax.adam(lr)``, the
hand-written Adam it replaces to round-off (on round_cuber 1k, 100 steps: final vertices equal to 1.2e-9, final
eigenvalue errors to 1e-11). Cosmo et al. use Adam, and the problem wants its properties -- per-coordinate step
normalisation (the spectral gradient spans orders of magnitude between vertices), robustness to the noisy,
non-smooth objective (eigenvalue crossings), a fixed cost per step, and nothing but the current gradient.
optimistix's and jaxopt's minimisers (BFGS, nonlinear CG, LBFGS) own the iteration loop and do line searches, so
they cannot carry the eigensolver's warm start and preconditioner from step to step. With
``parameterization="large_steps"`` the optimiser moves the differential coordinates ``u = (I + lambda L) x`` of
Nicolet et al. 2021 (:mod:`jaxspectral._largesteps`), default :func:`jaxspectral.uniform_adam`.

Eigensolver. Each step solves for the ``k + 1`` smallest pairs (the zero eigenvalue included; ``k`` pairs under
the Dirichlet condition, which has none) with :func:`jaxspectral.eigsh`. ``method="lobpcg"`` (``"auto"`` on
accelerators) warm-starts from the previous step's whole LOBPCG block (``x0=``: eigenvectors
and guard columns, :attr:`jaxspectral.EigshInfo.block`) and uses a host
factorisation of ``C + s M`` as preconditioner, refactorised every ``precond_every`` steps outside ``jit`` (the
factor handle is a traced leaf: no recompilation). ``"shift_invert"`` and ``"dense"`` are cold solves.
Eigenvalue-only losses use ``vjp="truncated"``, which is exact for eigenvalue gradients.

Boundaries and planar meshes. ``boundary="neumann"`` (default) keeps the operators' natural condition on
boundaries: the spectrum starts with a zero eigenvalue, which the losses skip (``evals[1:k+1]``).
``boundary="dirichlet"`` (``phi = 0`` on the boundary, the 2D setting of Cosmo et al.: the spectrum of a planar
domain, a drum) solves the interior problem ``C_II phi = lambda M_II phi`` of
:func:`jaxspectral.dirichlet_laplacian`: no zero eigenvalue, so the first ``k`` eigenvalues are matched
(``evals[:k]``), and the eigenvectors handed to a loss are lifted to all vertices with zeros on the boundary. The
interior matrix entries depend on the boundary vertices' positions, which move with everything else (the boundary
is what shapes a drum). For a planar mesh (all ``z == 0``) the ``z`` coordinate is frozen (``free`` mask), so the
mesh stays in the plane; ``fixed`` vertices (e.g. a boundary to keep) can be frozen too.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from ._descriptors import hks, wks
from ._eigsh import eigsh
from ._geometry import _face_cross, squared_edge_lengths
from ._largesteps import DifferentialSystem, from_differential, to_differential, uniform_adam
from ._lobpcg import block_size
from ._mesh import Mesh
from ._operators import _dirichlet_index, laplacian, lift_interior
from ._precond import FactorizedPreconditioner
from ._progress import progress_bar
from ._robust import IntrinsicTriangulation, intrinsic_triangulation
from ._sparse import SymmetricSparse

__all__ = [
    "AdamState",
    "adam_init",
    "adam_update",
    "cosine_decay",
    "decay_schedule",
    "eigenvalue_loss",
    "eigenvalue_error",
    "hks_loss",
    "wks_loss",
    "laplacian_smoothness",
    "bilaplacian_smoothness",
    "l2_displacement",
    "signed_volume",
    "volume_change",
    "area_change",
    "flip_barrier",
    "quality_barrier",
    "triangle_quality",
    "mesh_quality",
    "IsoWeights",
    "OptimizeHistory",
    "OptimizeResult",
    "ShapeOptimizer",
    "ShapeState",
    "StepInfo",
    "optimize_shape",
    "isospectralize",
]


# -- optimiser and schedule ----------------------------------------------------------------------------------------


class AdamState(NamedTuple):
    """State of the deprecated :func:`adam_init` / :func:`adam_update` (use ``optax.adam``)."""

    count: Array
    mu: Any
    nu: Any


def adam_init(params: Any) -> AdamState:
    """Deprecated: use ``optax.adam(lr).init(params)``. Zero moments for ``params`` (any pytree of arrays)."""
    warnings.warn("jaxspectral.adam_init is deprecated; use optax.adam(lr).init(params)", DeprecationWarning,
                  stacklevel=2)
    state = optax.scale_by_adam().init(params)
    return AdamState(state.count, state.mu, state.nu)


def adam_update(grads: Any, state: AdamState, lr: float | Array, b1: float = 0.9, b2: float = 0.999,
                eps: float = 1e-8) -> tuple[Any, AdamState]:
    """Deprecated: use ``optax.adam(lr).update``. One Adam step: the *updates* (to add) and the new state."""
    warnings.warn("jaxspectral.adam_update is deprecated; use optax.adam(lr).update(grads, state)",
                  DeprecationWarning, stacklevel=2)
    upd, new = optax.scale_by_adam(b1, b2, eps).update(grads, optax.ScaleByAdamState(state.count, state.mu,
                                                                                     state.nu))
    upd = jax.tree_util.tree_map(lambda u: (-lr * u).astype(u.dtype), upd)
    return upd, AdamState(new.count, new.mu, new.nu)


def decay_schedule(steps: int, target: float = 0.05) -> optax.Schedule:
    """Regulariser weight schedule of Cosmo et al. as an optax schedule: from 1 down to ``target`` along half a
    cosine over the first ``steps / 2`` steps, then constant at ``target``
    (``optax.cosine_decay_schedule(1, steps / 2, target)``).

    Parameters
    ----------
    steps : int
        Length of the run (the decay spans its first half).
    target : float
        Final value.

    Returns
    -------
    optax.Schedule
        ``step -> factor`` (float, shape ()), jittable.
    """
    return optax.cosine_decay_schedule(1.0, max(steps / 2.0, 1.0), target)


def cosine_decay(step: int | Array, steps: int, target: float = 0.05) -> Array:
    """Deprecated: use :func:`decay_schedule` (``decay_schedule(steps, target)(step)``)."""
    warnings.warn("jaxspectral.cosine_decay is deprecated; use jaxspectral.decay_schedule(steps, target)(step)",
                  DeprecationWarning, stacklevel=2)
    return decay_schedule(steps, target)(jnp.asarray(step, float))


# -- spectral losses -----------------------------------------------------------------------------------------------


def _index_weights(k: int, weighting: str | Array | None, dtype) -> Array:
    if weighting is None or (isinstance(weighting, str) and weighting == "none"):
        return jnp.ones(k, dtype)
    if isinstance(weighting, str):
        if weighting != "inverse_index":
            raise ValueError(f"unknown weighting {weighting!r}; expected 'inverse_index', 'none' or an array")
        return 1.0 / jnp.arange(1, k + 1, dtype=dtype)
    return jnp.asarray(weighting, dtype)


def eigenvalue_loss(evals: Float[Array, " k"], target: Float[Array, " k"], *, weighting: Any = "inverse_index",
                    relative: bool = False) -> Array:
    r"""Weighted eigenvalue matching, ``mean_i (w_i r_i)^2``.

    ``r_i = lambda_i - mu_i`` (absolute, as Cosmo et al.) or ``(lambda_i - mu_i) / mu_i`` (relative) and
    ``w_i = 1 / i`` (``i = 1..k``, Cosmo et al.'s weighting: low frequencies, which carry the coarse shape, count
    most). Pass the *non-zero* eigenvalues, aligned: ``evals[1:k+1]`` against ``target[1:k+1]`` on a connected
    mesh (Neumann or closed), ``evals[:k]`` against ``target[:k]`` for Dirichlet spectra.

    Parameters
    ----------
    evals, target : (k,)
    weighting : "inverse_index", "none", or a (k,) array of weights
    relative : bool
    """
    evals = jnp.asarray(evals)
    target = jnp.asarray(target, evals.dtype)
    r = evals - target
    if relative:
        r = r / target
    w = _index_weights(evals.shape[0], weighting, evals.dtype)
    return jnp.mean((w * r) ** 2)


def eigenvalue_error(evals: Float[Array, " k"], target: Float[Array, " k"]) -> Array:
    """Mean relative error ``mean_i |lambda_i / mu_i - 1|`` (pass non-zero eigenvalues)."""
    target = jnp.asarray(target, jnp.asarray(evals).dtype)
    return jnp.mean(jnp.abs(evals / target - 1.0))


def _mass_weighted_mse(a: Array, b: Array, mass_diag: Array) -> Array:
    scale = jnp.mean(jnp.abs(b), axis=0, keepdims=True)  # per column, so every time / energy counts alike
    scale = jnp.where(scale > 0, scale, 1.0)
    diff = (a - b) / scale
    return jnp.sum(mass_diag[:, None] * diff**2) / (jnp.sum(mass_diag) * a.shape[1])


def hks_loss(evals: Float[Array, " k"], evecs: Float[Array, "n k"], target: Float[Array, "n t"],
             times: Float[Array, " t"], mass_diag: Float[Array, " n"], *, scaled: bool = False) -> Array:
    """Heat kernel signature matching (same connectivity, vertex-to-vertex correspondence): area-weighted mean
    squared difference, each time normalised by the target's mean magnitude.

    ``mass_diag`` (n,) weighs vertices (e.g. ``M.diag`` of the current or the target mesh).
    """
    return _mass_weighted_mse(hks(evals, evecs, times, scaled=scaled), target, mass_diag)


def wks_loss(evals: Float[Array, " k"], evecs: Float[Array, "n k"], target: Float[Array, "n e"],
             energies: Float[Array, " e"], sigma: Array, mass_diag: Float[Array, " n"], *,
             scaled: bool = False) -> Array:
    """Wave kernel signature matching; as :func:`hks_loss`."""
    return _mass_weighted_mse(wks(evals, evecs, energies, sigma, scaled=scaled), target, mass_diag)


# -- regularisers --------------------------------------------------------------------------------------------------


def laplacian_smoothness(displacement: Float[Array, "n 3"], stiffness: SymmetricSparse,
                         mass: SymmetricSparse | None = None) -> Array:
    r"""``sum_c ||C d_c||^2`` (or ``d^T C M^{-1} C d`` style with ``mass``: ``||M^{-1/2} C d||^2``), the
    squared Laplacian of the displacement: small when the displacement is smooth. ``stiffness`` is usually the
    initial mesh's (fixed) stiffness; then this is a quadratic form. Normalised by the number of vertices."""
    cd = stiffness @ displacement
    if mass is not None:
        cd = cd / jnp.sqrt(mass.diag)[:, None]
    return jnp.sum(cd**2) / displacement.shape[0]


def bilaplacian_smoothness(displacement: Float[Array, "n 3"], stiffness: SymmetricSparse,
                           mass: SymmetricSparse) -> Array:
    r"""Bi-Laplacian (thin-plate) energy ``sum_c d_c^T C M^{-1} C d_c / area`` (lumped/diagonal ``mass``)."""
    if not mass.is_diagonal:
        raise ValueError("bilaplacian_smoothness needs a diagonal (lumped or voronoi) mass")
    cd = stiffness @ displacement
    return jnp.sum(cd**2 / mass.diag[:, None]) / jnp.sum(mass.diag)


def l2_displacement(displacement: Float[Array, "n 3"], mass_diag: Float[Array, " n"] | None = None) -> Array:
    """Mean squared displacement, area-weighted with ``mass_diag`` (n,)."""
    if mass_diag is None:
        return jnp.mean(jnp.sum(displacement**2, axis=1))
    return jnp.sum(mass_diag * jnp.sum(displacement**2, axis=1)) / jnp.sum(mass_diag)


def signed_volume(vertices: Float[Array, "n 3"], faces: Any) -> Array:
    """Signed volume enclosed by a closed, consistently oriented surface (positive for outward normals)."""
    faces = jnp.asarray(faces)
    p = vertices[faces]
    return jnp.sum(jnp.einsum("md,md->m", p[:, 0], jnp.cross(p[:, 1], p[:, 2]))) / 6.0


def volume_change(vertices: Float[Array, "n 3"], faces: Any, volume0: float | Array) -> Array:
    """``((V - V0) / V0)^2`` with ``V`` the signed volume (closed surfaces)."""
    return ((signed_volume(vertices, faces) - volume0) / volume0) ** 2


def area_change(vertices: Float[Array, "n 3"], faces: Any, area0: float | Array) -> Array:
    """``((A - A0) / A0)^2`` with ``A`` the total surface area (planar meshes, open surfaces)."""
    x = _face_cross(vertices, jnp.asarray(faces))
    area = 0.5 * jnp.sum(jnp.sqrt(jnp.sum(x * x, axis=1) + jnp.finfo(x.dtype).tiny))
    return ((area - area0) / area0) ** 2


def _reference_normals(vertices0: Array, faces: Array) -> Array:
    """Initial face normals scaled by 1 / (2 A0): ``dot(cross(v), n0s) = A / A0`` with sign (flip) information."""
    x0 = _face_cross(vertices0, faces)
    return x0 / jnp.sum(x0 * x0, axis=1, keepdims=True)


def flip_barrier(vertices: Float[Array, "n 3"], faces: Any, vertices0: Float[Array, "n 3"],
                 threshold: float = 0.1, reduction: str = "mean") -> Array:
    r"""Penalty on faces about to flip (normal reversed relative to the initial mesh) or collapse.

    ``s_f = <cross_f(v), n0_f> / (2 A0_f)`` is the face's signed area relative to the initial one, projected on
    its initial normal (1 unchanged, 0 degenerate or edge-on, < 0 flipped; for a planar mesh exactly the signed area
    ratio). Penalty ``mean_f relu(1 - s_f / threshold)^2`` (``reduction="sum"``: the sum over faces): zero for
    faces keeping at least ``threshold`` of their area along the initial normal, growing quadratically (C1) below.
    """
    faces = jnp.asarray(faces)
    s = jnp.sum(_face_cross(vertices, faces) * _reference_normals(vertices0, faces), axis=1)
    pen = jax.nn.relu(1.0 - s / threshold) ** 2
    if reduction not in ("mean", "sum"):
        raise ValueError(f"unknown reduction {reduction!r}; expected 'mean' or 'sum'")
    return jnp.mean(pen) if reduction == "mean" else jnp.sum(pen)


def triangle_quality(vertices: Float[Array, "n 3"], faces: Any) -> Float[Array, " m"]:
    r"""Aspect-ratio quality ``q = 4 sqrt(3) A / (l_0^2 + l_1^2 + l_2^2)`` in ``[0, 1]`` (1 equilateral, 0
    degenerate), per face."""
    faces = jnp.asarray(faces)
    x = _face_cross(vertices, faces)
    area = 0.5 * jnp.sqrt(jnp.sum(x * x, axis=1) + jnp.finfo(x.dtype).tiny)
    l2 = squared_edge_lengths(vertices, faces)
    return 4.0 * math.sqrt(3.0) * area / jnp.sum(l2, axis=1)


def quality_barrier(vertices: Float[Array, "n 3"], faces: Any, threshold: float | Array = 0.1) -> Array:
    """``mean_f relu(1 - q_f / threshold)^2`` with ``q`` from :func:`triangle_quality`: keeps triangles from
    turning into slivers or needles. ``threshold`` may be per face (e.g. a fraction of the initial quality)."""
    q = triangle_quality(vertices, faces)
    return jnp.mean(jax.nn.relu(1.0 - q / threshold) ** 2)


def mesh_quality(vertices: Any, faces: Any, vertices0: Any | None = None, degenerate_quality: float = 1e-3
                 ) -> dict[str, Any]:
    """Host check of a deformed mesh: number of flipped faces (normal reversed relative to ``vertices0``),
    degenerate faces (quality below ``degenerate_quality``, or zero area by :class:`~jaxspectral.Mesh`'s rule)
    and the minimum quality."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    p = v[f]
    x = _host_face_cross(v, f)
    area = 0.5 * np.linalg.norm(x, axis=1)
    l2 = np.stack([np.sum((p[:, (k + 1) % 3] - p[:, (k + 2) % 3]) ** 2, axis=1) for k in range(3)], axis=1)
    q = 4.0 * math.sqrt(3.0) * area / np.maximum(np.sum(l2, axis=1), np.finfo(float).tiny)
    out = {"n_degenerate": int(np.sum((q < degenerate_quality) | (area <= 1e-10 * l2.max(axis=1)))),
           "min_quality": float(q.min()), "n_faces": int(f.shape[0])}
    if vertices0 is not None:
        out["n_flipped"] = _n_flipped(x, _host_face_cross(np.asarray(vertices0, np.float64), f))
    return out


def _host_face_cross(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    p = v[f]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def _n_flipped(x: np.ndarray, x0: np.ndarray) -> int:
    """Faces whose normal (face cross product ``x``) is reversed or degenerate against the initial ``x0``."""
    return int(np.sum(np.sum(x * x0, axis=1) <= 0))


# -- drivers -------------------------------------------------------------------------------------------------------


class OptimizeHistory(NamedTuple):
    """Per-step records (NumPy arrays of length ``n_steps``), ready to plot.

    ``loss``: total objective; ``metrics``: dict of per-term arrays (e.g. ``"spectral"``, ``"eig_error"``,
    regulariser values, ``"decay"``); ``solver_iterations``: eigensolver iterations (LOBPCG; 0 dense, -1 ARPACK);
    ``converged``: all pairs converged; ``time``: wall seconds per step (host view, incl. preconditioner builds);
    ``mesh_quality``: ``{"min_quality", "n_flipped", "n_degenerate"}`` of the mesh each step was evaluated at (as
    :func:`mesh_quality`, flips relative to the initial mesh; computed inside the step, in the vertices' dtype).
    """

    step: np.ndarray
    loss: np.ndarray
    metrics: dict[str, np.ndarray]
    solver_iterations: np.ndarray
    converged: np.ndarray
    time: np.ndarray
    mesh_quality: dict[str, np.ndarray] | None = None


class OptimizeResult(NamedTuple):
    """``mesh``: optimised mesh (same topology); ``evals``: the last step's ``k + 1`` eigenvalues (``k`` with
    ``boundary="dirichlet"``; before its update); ``history``; ``stopped``: why the loop ended (``"steps"``,
    ``"tol"``, ``"patience"``, ``"callback"``, ``"nonfinite"``); ``compile_time``: seconds of the first step beyond
    the median."""

    mesh: Mesh
    evals: np.ndarray | None
    history: OptimizeHistory
    stopped: str
    compile_time: float


#: ``method="auto"`` in :func:`optimize_shape`: SciPy shift-invert (cold) up to this many unknowns on CPU, warm-started
#: LOBPCG above and on accelerators. With the CHOLMOD factor, shift-invert is faster at every size measured on 2 CPU
#: cores (``python benchmarks/bench_optimize.py --full``: 16k vertices, k = 20, 478 ms against 1488 ms per step;
#: it was the other way round with SciPy's SuperLU, when this threshold was 8000), so the CPU default is always
#: shift-invert; the constant stays for users who want the crossover elsewhere.
AUTO_LOBPCG_N = 10**9

LossFn = Callable[..., tuple[Array, dict[str, Array]]]
_BOUNDARIES = ("neumann", "dirichlet")
_PARAMETERIZATIONS = ("vertices", "large_steps")


def _check_boundary(boundary: str, mesh: Mesh) -> np.ndarray | None:
    """Validate ``boundary``; the static interior index for ``"dirichlet"`` (error on a closed mesh), else None."""
    if boundary not in _BOUNDARIES:
        raise ValueError(f"boundary must be 'neumann' or 'dirichlet'; got {boundary!r}")
    return _dirichlet_index(mesh.topology) if boundary == "dirichlet" else None


class ShapeState(NamedTuple):
    """State of a :class:`ShapeOptimizer` (a pytree: pass it through ``jit``).

    Attributes
    ----------
    params : Array, shape (n, 3)
        What the optimiser moves: the vertex positions (``parameterization="vertices"``) or the differential
        coordinates ``u = A x`` (``"large_steps"``); :meth:`ShapeOptimizer.vertices` maps them to positions.
    opt_state : optax.OptState
        State of the optax transformation.
    block : Array, shape (n_unknowns, b), or None
        LOBPCG warm start (the previous step's whole block); None for the other eigensolvers.
    precond : FactorizedPreconditioner or None
        LOBPCG preconditioner (host factor of ``C + s M``; its handle is a traced leaf), refreshed on the host by
        :meth:`ShapeOptimizer.refresh`.
    system : DifferentialSystem or None
        Large steps: ``A = I + lambda L`` and its host factor (handle traced).
    count : Array, int32, shape ()
        Steps taken.
    triangulation : StaticTriangulation or None
        The intrinsic Laplacian kinds: the edge flips the step replays (static pytree data, no leaves: a new one
        retraces the jitted step, the same one reuses it), recomputed on the host by
        :meth:`ShapeOptimizer.retriangulate`; None for the cotangent Laplacian.
    """

    params: Array
    opt_state: Any
    block: Array | None
    precond: Any
    system: Any
    count: Array
    triangulation: Any = None


@jax.tree_util.register_pytree_node_class
class StaticTriangulation:
    """An :class:`~jaxspectral.IntrinsicTriangulation` as a pytree without leaves (its hashable content is the
    tree's static structure), so that a :class:`ShapeState` carrying it passes through ``jit``."""

    __slots__ = ("triangulation",)

    def __init__(self, triangulation: IntrinsicTriangulation):
        self.triangulation = triangulation

    def tree_flatten(self):
        return (), self.triangulation

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(aux)

    def __repr__(self) -> str:
        return f"StaticTriangulation({self.triangulation!r})"


class StepInfo(NamedTuple):
    """What :meth:`ShapeOptimizer.step` reports about the point it evaluated (arrays, shape () unless said).

    ``loss``; ``metrics`` (the loss function's dict); ``evals`` (the eigenvalues, ``(k + 1,)`` or ``(k,)``;
    ``(0,)`` without eigensolve); ``iterations`` (LOBPCG; 0 dense, -1 ARPACK); ``converged``; ``min_quality``,
    ``n_flipped``, ``n_degenerate`` (as :func:`mesh_quality`, flips relative to the initial mesh) of the evaluated
    point, and ``n_flipped_next`` of the point the step moves to (for flip rejection)."""

    loss: Array
    metrics: dict[str, Array]
    evals: Array
    iterations: Array
    converged: Array
    min_quality: Array
    n_flipped: Array
    n_degenerate: Array
    n_flipped_next: Array


def _quality_stats(v: Array, faces: Array, cross0: Array, degenerate_quality: float = 1e-3
                   ) -> tuple[Array, Array, Array]:
    x = _face_cross(v, faces)
    area2 = jnp.sum(x * x, axis=1)
    l2 = squared_edge_lengths(v, faces)
    q = 2.0 * math.sqrt(3.0) * jnp.sqrt(area2) / jnp.maximum(jnp.sum(l2, axis=1), jnp.finfo(v.dtype).tiny)
    degenerate = (q < degenerate_quality) | (0.5 * jnp.sqrt(area2) <= 1e-10 * jnp.max(l2, axis=1))
    flipped = jnp.sum(x * cross0, axis=1) <= 0
    return jnp.min(q), jnp.sum(flipped).astype(jnp.int32), jnp.sum(degenerate).astype(jnp.int32)


class ShapeOptimizer:
    r"""Gradient-based optimisation of a mesh's vertex positions through the eigensolver, as a pure ``init`` /
    ``step`` pair for a user's own loop (:func:`optimize_shape` is such a loop).

    Parameters
    ----------
    mesh : Mesh
        Initial shape; its topology is kept.
    loss_fn : callable
        ``loss_fn(vertices, evals, evecs, decay) -> (loss, metrics)`` (see :func:`optimize_shape`). Pure JAX.
    k : int, optional
        Non-zero eigenvalues wanted (``k + 1`` pairs solved, ``k`` with Dirichlet); None: no eigensolve.
    optimizer : optax.GradientTransformation, optional
        Any optax transformation (chains, schedules, clipping, Lion, ...). Default ``optax.adam(lr)``
        (with ``parameterization="large_steps"``: :func:`jaxspectral.uniform_adam` ``(lr)``, largesteps'
        choice), after ``optax.clip(grad_clip)`` when ``grad_clip`` is given.
    lr : float
        Learning rate of the default optimiser (unused when ``optimizer`` is given).
    parameterization : {"vertices", "large_steps"}
        Optimise the positions, or the differential coordinates ``u = (I + lambda L) x`` of Nicolet et al. 2021
        (:mod:`jaxspectral._largesteps`): each step is then smoothed by ``(I + lambda L)^{-2}``, which keeps
        triangles well shaped; one host solve per evaluation and per gradient.
    large_steps_lambda : float or callable
        ``lambda`` of ``I + lambda L``, or a schedule ``step -> lambda`` (e.g.
        ``optax.piecewise_constant_schedule``): the optimiser starts at ``schedule(0)``; :func:`optimize_shape`
        applies the schedule through :meth:`set_large_steps_lambda` (a step function keeps the number of
        factorisations small: one per distinct value).
    large_steps_laplacian : {"uniform", "cotangent"}
        ``L``: combinatorial, or largesteps' cotangent Laplacian of the initial mesh.
    method, boundary, mass, vjp, guard, eig_tol, maxiter, free, fixed, laplacian_kind, mollify_factor
        See :func:`optimize_shape`.

    Notes
    -----
    ``init()`` (host) builds the state; ``step(state, decay=1.0, scale=1.0)`` is pure and jittable (compile it
    once: ``step = jax.jit(opt.step)``; the warm start, the preconditioner and large-steps factor handles, the
    decay and the scale are traced, so nothing recompiles); ``refresh(state)`` (host) refactorises the LOBPCG
    preconditioner at the current vertices; ``vertices(state)`` gives the positions. ``scale`` multiplies the
    optimiser's updates (for Adam, a learning-rate factor; used by the flip rejection of :func:`optimize_shape`).
    The free mask applies to the positions: ``vertices = v0 + free * (x(params) - v0)``. With an intrinsic
    ``laplacian_kind`` the state carries the edge flips (computed on the host at ``init``); the step replays them
    (gradients through the flipped lengths); ``retriangulate(state)`` (host) recomputes them at the current
    vertices, and ``needs_retriangulation(state)`` says when the replayed ones stopped being Delaunay.

    Examples
    --------
    >>> import jax, jax.numpy as jnp, optax
    >>> import jaxspectral as js
    >>> mesh = js.shapes.icosphere(1)
    >>> def loss_fn(v, evals, evecs, decay):  # push lambda_1 towards 3
    ...     return (evals[1] - 3.0) ** 2, {"lambda_1": evals[1]}
    >>> opt = js.ShapeOptimizer(mesh, loss_fn, k=3, optimizer=optax.adam(1e-2), method="dense")
    >>> state, step = opt.init(), jax.jit(opt.step)
    >>> for _ in range(3):
    ...     state, info = step(state)
    >>> opt.vertices(state).shape
    (42, 3)
    """

    def __init__(self, mesh: Mesh, loss_fn: LossFn, *, k: int | None = None,
                 optimizer: optax.GradientTransformation | None = None, lr: float = 1e-3,
                 parameterization: str = "vertices", large_steps_lambda: float | Callable[[int], Any] = 10.0,
                 large_steps_laplacian: str = "uniform", method: str = "auto", boundary: str = "neumann",
                 mass: str = "lumped", vjp: str = "truncated", guard: int = 10, eig_tol: float | None = None,
                 maxiter: int = 200, free: Any = None, fixed: Any = None, grad_clip: float | None = None,
                 laplacian_kind: str = "cotan", mollify_factor: float = 1e-5):
        if laplacian_kind not in ("cotan", "intrinsic_delaunay", "robust"):
            raise ValueError(f"laplacian_kind must be 'cotan', 'intrinsic_delaunay' or 'robust'; got "
                             f"{laplacian_kind!r}")
        if laplacian_kind != "cotan" and boundary == "dirichlet":
            raise ValueError(f"boundary='dirichlet' needs laplacian_kind='cotan' (the Dirichlet operators are "
                             f"cotangent ones); got {laplacian_kind!r}")
        self.laplacian_kind = laplacian_kind
        self.mollify_factor = float(mollify_factor)
        self.mesh = mesh
        self.loss_fn = loss_fn
        v0 = mesh.vertices
        n = mesh.n_vertices
        self.dtype = v0.dtype
        if method not in ("auto", "lobpcg", "shift_invert", "dense"):
            raise ValueError(f"method must be 'auto', 'lobpcg', 'shift_invert' or 'dense'; got {method!r}")
        if parameterization not in _PARAMETERIZATIONS:
            raise ValueError(f"parameterization must be 'vertices' or 'large_steps'; got {parameterization!r}")
        if large_steps_laplacian not in ("uniform", "cotangent"):
            raise ValueError(f"large_steps_laplacian must be 'uniform' or 'cotangent'; got {large_steps_laplacian!r}")
        self.interior = _check_boundary(boundary, mesh)
        self.n_sol = n if self.interior is None else int(self.interior.size)  # unknowns of the eigenproblem
        if method == "auto":
            method = "shift_invert" if (jax.default_backend() == "cpu" and self.n_sol <= AUTO_LOBPCG_N) else "lobpcg"
        if eig_tol is None and method == "lobpcg":
            eig_tol = 1e-6 if self.dtype == jnp.float64 else 1e-3
        self.method, self.mass, self.vjp, self.guard, self.eig_tol, self.maxiter = (method, mass, vjp, guard,
                                                                                    eig_tol, maxiter)
        if free is None:
            planar = bool(np.all(np.asarray(v0)[:, 2] == 0))
            free = np.ones((n, 3), bool)
            if planar:
                free[:, 2] = False
        free = np.array(free, bool).reshape(n, 3)
        if fixed is not None:
            fx = np.asarray(fixed)
            free[fx if fx.dtype != bool else np.flatnonzero(fx)] = False
        self.free = jnp.asarray(free, self.dtype)
        self.k = k
        self.n_eig = None if k is None else (k + 1 if self.interior is None else k)
        self.use_lobpcg = method == "lobpcg" and k is not None
        self.parameterization = parameterization
        self.lambda_schedule = large_steps_lambda if callable(large_steps_lambda) else None
        lam0 = float(large_steps_lambda(0) if callable(large_steps_lambda) else large_steps_lambda)
        if not lam0 >= 0.0:
            raise ValueError(f"large_steps_lambda must be >= 0; got {lam0} (at step 0)")
        self.large_steps = (lam0, large_steps_laplacian)
        if optimizer is None:
            optimizer = uniform_adam(lr) if parameterization == "large_steps" else optax.adam(lr)
        if grad_clip is not None:
            optimizer = optax.chain(optax.clip(grad_clip), optimizer)
        self.optimizer = optimizer
        self._faces = jnp.asarray(mesh.faces)
        self._cross0 = _face_cross(v0, self._faces)
        self._keep: list[Any] = []  # host objects whose factors the states refer to

    # -- host --------------------------------------------------------------------------------------------------
    def _operators(self, v: Array, triangulation: Any = None) -> tuple[SymmetricSparse, SymmetricSparse]:
        if self.laplacian_kind != "cotan":
            tri = triangulation.triangulation if isinstance(triangulation, StaticTriangulation) else triangulation
            return laplacian(self.mesh.replace(vertices=v), mass=self.mass, kind=self.laplacian_kind,
                             mollify_factor=self.mollify_factor, triangulation=tri)
        C, M = laplacian(self.mesh.replace(vertices=v), mass=self.mass)
        return (C, M) if self.interior is None else (C.restrict(self.interior), M.restrict(self.interior))

    def _triangulation(self, v: Any) -> StaticTriangulation | None:
        """Host: the intrinsic flips at positions ``v`` (None for the cotangent Laplacian)."""
        if self.laplacian_kind == "cotan":
            return None
        mesh = self.mesh.replace(vertices=jnp.asarray(np.asarray(v), self.dtype))
        return StaticTriangulation(intrinsic_triangulation(mesh, self.laplacian_kind, self.mollify_factor))

    def needs_retriangulation(self, state: ShapeState) -> bool:
        """Host: whether the flips ``state`` replays are no longer those of its vertices' intrinsic Delaunay
        triangulation (an intrinsic edge with cotangent weight ``< -1e-6``, or a replayed flip across a quad that
        is no longer convex); always False for the cotangent Laplacian."""
        if state.triangulation is None:
            return False
        tri = state.triangulation.triangulation
        v = np.asarray(self.vertices(state), np.float64)
        return tri.delaunay_violations(v) > 0 or tri.invalid_flips(v) > 0

    def retriangulate(self, state: ShapeState) -> ShapeState:
        """Host: recompute the intrinsic flips at the current vertices (no-op for the cotangent Laplacian). The
        jitted step retraces for a triangulation it has not seen (its flip record is static); the optimiser state
        and the warm start carry over (the eigenproblem's size does not change); LOBPCG's preconditioner is
        refactorised."""
        if state.triangulation is None:
            return state
        state = state._replace(triangulation=self._triangulation(self.vertices(state)))
        return self.refresh(state)  # the LOBPCG preconditioner of the new operator (no-op otherwise)

    def cold_block(self) -> Array | None:
        """The LOBPCG start block of :meth:`init` (fixed random, (n_unknowns, b)); None without LOBPCG."""
        if not self.use_lobpcg:
            return None
        b = block_size(self.n_eig, self.n_sol, self.guard)
        return jax.random.normal(jax.random.key(0), (self.n_sol, b), self.dtype)

    def init(self, vertices: Any = None) -> ShapeState:
        """Host: the state at ``vertices`` (default: the mesh's), with fresh optimiser state, the cold LOBPCG
        block and preconditioner, and the large-steps system of the *initial* mesh (built once per optimiser;
        its factor is reused by every state)."""
        v = self.mesh.vertices if vertices is None else jnp.asarray(vertices, self.dtype)
        system = None
        if self.parameterization == "large_steps":
            lam, kind = self.large_steps
            system = DifferentialSystem.build(self.mesh, lam, laplacian_kind=kind)  # type: ignore[arg-type]
            self._keep = [system]
            params = to_differential(v, system)
        else:
            params = v
        tri = self._triangulation(v)
        precond = None
        if self.use_lobpcg:
            precond = FactorizedPreconditioner.build(*self._operators(v, tri))
            self._keep.append(precond)
        return ShapeState(params, self.optimizer.init(params), self.cold_block(), precond, system,
                          jnp.zeros((), jnp.int32), tri)

    def set_large_steps_lambda(self, state: ShapeState, lambda_: float, reset_optimizer: bool = False
                               ) -> ShapeState:
        """Host: the same positions under another ``lambda`` of the large-steps matrix ``A = I + lambda L``
        (lambda continuation): ``u' = A' A^{-1} u``, the system of ``A'`` (factorised once per distinct value and
        shared while alive). The optimiser state carries over (``reset_optimizer``: a fresh one). No
        recompilation: the system's values, handle and lambda are traced leaves.

        Parameters
        ----------
        state : ShapeState
            A state of this optimiser with ``parameterization="large_steps"``.
        lambda_ : float
            New ``lambda >= 0``; returns ``state`` unchanged when it equals the current one.
        reset_optimizer : bool
            Start the optax state afresh (Adam's moments refer to the old coordinates ``u``).
        """
        if state.system is None:
            raise ValueError("set_large_steps_lambda needs parameterization='large_steps'")
        lam = float(lambda_)
        if not lam >= 0.0:
            raise ValueError(f"large_steps_lambda must be >= 0; got {lam}")
        current = np.asarray(state.system.lambda_)
        if np.asarray(lam, current.dtype) == current:  # compared in the system's dtype (float32: 0.3 stays 0.3)
            return state
        raw = from_differential(state.params, state.system)  # A^{-1} u (before the free mask): positions kept
        system = DifferentialSystem.build(self.mesh, lam, laplacian_kind=self.large_steps[1])  # type: ignore[arg-type]
        self._keep = [o for o in self._keep if not isinstance(o, DifferentialSystem)] + [system]
        params = to_differential(raw, system)
        opt_state = self.optimizer.init(params) if reset_optimizer else state.opt_state
        return state._replace(params=params, opt_state=opt_state, system=system)

    def refresh(self, state: ShapeState) -> ShapeState:
        """Host: refactorise the LOBPCG preconditioner ``C + s M`` at the current vertices (no-op without
        LOBPCG). A new handle, same structure: the jitted step does not recompile."""
        if not self.use_lobpcg:
            return state
        precond = FactorizedPreconditioner.build(*self._operators(self.vertices(state), state.triangulation))
        self._keep = [o for o in self._keep if not isinstance(o, FactorizedPreconditioner)] + [precond]
        return state._replace(precond=precond)

    # -- pure ----------------------------------------------------------------------------------------------------
    def _positions(self, params: Array, system: Any) -> Array:
        if system is None:
            return params
        v0 = self.mesh.vertices
        return v0 + self.free * (from_differential(params, system) - v0)

    def vertices(self, state: ShapeState) -> Array:
        """Vertex positions (n, 3) of ``state`` (a solve with large steps)."""
        return self._positions(state.params, state.system)

    def _objective(self, params, block, precond, system, decay, triangulation=None):
        v = self._positions(params, system)
        if self.n_eig is None:
            loss, metrics = self.loss_fn(v, None, None, decay)
            return loss, (metrics, block, jnp.asarray(0), jnp.asarray(True), jnp.zeros(0, self.dtype), v)
        C, M = self._operators(v, triangulation)
        kw: dict[str, Any] = dict(vjp=self.vjp, return_info=True, throw=False, tol=self.eig_tol)
        if self.use_lobpcg:
            kw.update(x0=block, preconditioner=precond, guard=self.guard, maxiter=self.maxiter)
        evals, evecs, info = eigsh(C, M, self.n_eig, self.method, **kw)
        # the whole final block (guard columns included) on the unknowns (interior for Dirichlet)
        new_block = info.block if self.use_lobpcg else block
        if self.interior is not None:
            evecs = lift_interior(evecs, self.interior, self.mesh.n_vertices)
        loss, metrics = self.loss_fn(v, evals, evecs, decay)
        return loss, (metrics, new_block, info.iterations, jnp.all(info.converged), jax.lax.stop_gradient(evals), v)

    def step(self, state: ShapeState, decay: float | Array = 1.0, scale: float | Array = 1.0
             ) -> tuple[ShapeState, StepInfo]:
        """One step: loss and gradient at ``state`` (one eigensolve, one backward pass), the optimiser's update
        (times ``scale``). Pure: jit it once (``decay`` and ``scale`` may be traced).

        Returns
        -------
        state : ShapeState
            The moved state (its ``block`` is the evaluated point's final LOBPCG block).
        info : StepInfo
            Loss, metrics, eigenvalues, solver statistics and mesh quality of the evaluated point.
        """
        decay = jnp.asarray(decay, self.dtype)
        grad_fn = jax.value_and_grad(self._objective, has_aux=True)
        (loss, (metrics, new_block, iters, conv, evals, v)), g = grad_fn(state.params, state.block, state.precond,
                                                                         state.system, decay, state.triangulation)
        vertex_params = state.system is None
        if vertex_params:
            g = g * self.free
        upd, opt_state = self.optimizer.update(g, state.opt_state, state.params)
        upd = upd * jnp.asarray(scale, self.dtype)
        if vertex_params:
            upd = upd * self.free
        params = optax.apply_updates(state.params, upd)
        q_min, n_flip, n_deg = _quality_stats(v, self._faces, self._cross0)
        v_next = jax.lax.stop_gradient(self._positions(params, state.system))
        n_flip_next = _quality_stats(v_next, self._faces, self._cross0)[1]
        new = ShapeState(params, opt_state, new_block, state.precond, state.system, state.count + 1,
                         state.triangulation)
        return new, StepInfo(loss, metrics, evals, iters, conv, q_min, n_flip, n_deg, n_flip_next)


def optimize_shape(
    mesh: Mesh,
    loss_fn: LossFn,
    steps: int,
    *,
    k: int | None = None,
    lr: float = 1e-3,
    optimizer: optax.GradientTransformation | None = None,
    parameterization: str = "vertices",
    large_steps_lambda: float | Callable[[int], Any] = 10.0,
    large_steps_laplacian: str = "uniform",
    method: str = "auto",
    boundary: str = "neumann",
    mass: str = "lumped",
    vjp: str = "truncated",
    guard: int = 10,
    eig_tol: float | None = None,
    maxiter: int = 200,
    precond_every: int = 10,
    warm_start: bool = True,
    free: Any = None,
    fixed: Any = None,
    decay_target: float = 0.05,
    grad_clip: float | None = None,
    reject_flips: bool = False,
    laplacian_kind: str = "cotan",
    mollify_factor: float = 1e-5,
    retriangulate: str | int = "auto",
    tol: float | None = None,
    tol_metric: str = "eig_error",
    patience: int | None = None,
    verbose: bool | int = False,
    callback: Callable[[int, dict[str, float]], bool | None] | None = None,
    progress: bool | str | None = "auto",
    progress_desc: str = "optimize_shape",
) -> OptimizeResult:
    r"""Minimise ``loss_fn`` over the vertex positions with an optax optimiser (default Adam), through the
    eigensolver: a loop over :class:`ShapeOptimizer`'s jitted ``step``.

    Parameters
    ----------
    mesh : Mesh
        Initial shape; its topology is kept.
    loss_fn : callable
        ``loss_fn(vertices, evals, evecs, decay) -> (loss, metrics)``: ``evals (k + 1,)``/``evecs (n, k + 1)``
        are the current smallest eigenpairs, zero eigenvalue first (Dirichlet: ``(k,)``/``(n, k)``, zeros on the
        boundary rows; ``None`` when ``k is None``), ``decay`` the scheduled regulariser factor
        (:func:`decay_schedule`), ``metrics`` a dict of scalars recorded in the history. Pure JAX.
    steps : int
        Maximum number of steps (also sets the decay schedule).
    k : int, optional
        Number of non-zero eigenvalues wanted; ``k + 1`` pairs are solved each step (``k`` with Dirichlet).
        ``None``: no eigensolve (the loss computes whatever it needs, e.g. the dense baseline).
    lr : float
        Step size of the default optimiser (Adam: in the units of the coordinates).
    optimizer : optax.GradientTransformation, optional
        Any optax transformation, e.g. ``optax.chain(optax.clip_by_global_norm(1.0), optax.lion(1e-4))``;
        default ``optax.adam(lr)`` (``uniform_adam(lr)`` with large steps). Its updates are added to the
        parameters (positions or differential coordinates).
    parameterization : {"vertices", "large_steps"}
        What the optimiser moves; ``"large_steps"``: the differential coordinates ``u = (I + lambda L) x`` of
        Nicolet et al. 2021 (see :class:`ShapeOptimizer`).
    large_steps_lambda, large_steps_laplacian
        ``lambda`` and ``L`` (``"uniform"`` or ``"cotangent"``) of the large-steps parameterisation.
        ``large_steps_lambda`` may be a schedule ``step -> lambda`` (lambda continuation: start stiff, end
        flexible), e.g. ``optax.piecewise_constant_schedule(10.0, {40: 0.1})``: before step ``i`` the positions
        are re-expressed under ``lambda = schedule(i)`` when it changed
        (:meth:`ShapeOptimizer.set_large_steps_lambda`: one host factorisation per distinct value, no
        recompilation), recorded as ``metrics["large_steps_lambda"]``. Measured on the isospectral preset
        (``benchmarks/RESULTS.md``, mesh health): lambda 10 -> 0.5 in five steps of 20 with
        ``uniform_adam(30 * lr)`` flips no face at 1k and 16k, error 0.0076 / 0.0364 after 100 steps (plain Adam:
        0.0061 / 0.0133, flipping faces mid-run); the uniform Laplacian's smoothing depends on the resolution, so
        the same schedule is not as good at every size.
    method : {"auto", "lobpcg", "shift_invert", "dense"}
        Eigensolver (see module docstring); ``"lobpcg"`` warm-starts from the previous eigenvectors;
        ``"auto"``: shift-invert on CPU (up to :data:`AUTO_LOBPCG_N` unknowns: always, by default), LOBPCG on
        accelerators.
    boundary : {"neumann", "dirichlet"}
        Boundary condition of the spectrum: the operators' natural (Neumann) one, or ``phi = 0`` on the boundary
        (interior problem of :func:`jaxspectral.dirichlet_laplacian`; needs a mesh with boundary).
    mass, vjp, guard, eig_tol, maxiter
        Passed to :func:`laplacian` / :func:`eigsh` (``vjp="exact"`` when the loss uses eigenvectors). LOBPCG's
        ``eig_tol`` defaults to 1e-6 (float64): eigenvalues are then exact to ~1e-12 relative, plenty for a
        gradient step, at half the iterations of the 1e-9 default.
    precond_every : int
        LOBPCG: refactorise the preconditioner ``C + s M`` (host) every this many steps.
    warm_start : bool
        LOBPCG: start from the previous step's block, eigenvectors and guard columns (else from the same random
        block every step).
    free : (n, 3) bool, optional
        Coordinates allowed to move. Default: all, except ``z`` for a planar mesh (all ``z == 0``).
    fixed : (n,) bool or int indices, optional
        Vertices that do not move.
    decay_target : float
        Final value of the cosine decay passed to ``loss_fn``.
    grad_clip : float, optional
        Clip each gradient entry to ``[-grad_clip, grad_clip]`` before the optimiser (``optax.clip``; Cosmo et al.
        clip at 1e-4).
    reject_flips : bool
        Safeguard (off by default): a step that would flip a face not flipped before (normal reversed relative to
        the initial mesh) is not taken; the updates are halved for the next try and grow back (x2 per accepted
        step) to full size. Rejected steps count towards ``steps`` and show as ``metrics["rejected"] = 1``.
        Measured on the isospectralisation preset (round_cuber, k = 20, 100 steps, ``benchmarks/RESULTS.md``):
        final error 0.0069 against 0.0061 at 1k, 0.0072-0.0074 against 0.0064 at 4k and 0.029 against 0.013 at
        16k, because faces that flip and recover mid-run are refused too; without it one 4k run ended with 2
        flipped faces out of 7984.
    laplacian_kind : {"cotan", "intrinsic_delaunay", "robust"}
        The Laplacian of the spectrum (:func:`jaxspectral.laplacian`'s ``kind``): ``"robust"`` for non-manifold or
        badly triangulated meshes (Neumann boundary only). ``mollify_factor`` as there.
    retriangulate : "auto", "never" or int
        Intrinsic kinds: when to recompute the edge flips on the host (outside the jitted step). The step replays
        the flips of the state's triangulation, so within a step the matrices are smooth functions of the
        positions and the gradient is exact; a step can move the vertices to where those flips are no longer the
        Delaunay ones (negative weights reappear: the replayed operator is an intrinsic, non-Delaunay Laplacian of
        the new surface, while ``laplacian(kind=...)`` would flip further). ``"auto"`` (default): after every step,
        recompute the flips when :meth:`ShapeOptimizer.needs_retriangulation` (a host replay, cheap next to the
        eigensolve); ``N``: every ``N`` steps; ``"never"``: keep the initial flips. Each new triangulation retraces
        and recompiles the step (its flip record is static), so the number of recomputations is reported as
        ``metrics["retriangulated"]`` (1 on the steps after which the flips were recomputed). The Delaunay
        stiffness is continuous where the combinatorics change, the lumped mass is not: the loss can jump slightly
        there.
    tol, tol_metric : early stop when ``metrics[tol_metric] <= tol``.
    patience : int, optional
        Early stop when the loss has not improved for this many steps.
    verbose : bool or int
        Print progress every ``verbose`` steps (``True``: 10 lines over the run).
    callback : callable, optional
        ``callback(step, record)`` after every step with the host record (floats); returning True stops.
    progress : bool, "auto" or None
        A tqdm progress bar on stderr with the loss, the eigenvalue error (when the loss reports
        ``metrics["eig_error"]``) and the time of the last step. ``"auto"`` (default): shown when stderr is a
        terminal, so logs, pipes and CI jobs get no bar; ``True``: always; ``False`` / ``None``: never. The
        ``verbose`` lines are printed above the bar.
    progress_desc : str
        Label of the progress bar.

    Returns
    -------
    OptimizeResult
        ``history.mesh_quality``: minimum triangle quality, flipped and degenerate faces at every step.

    Notes
    -----
    :meth:`ShapeOptimizer.step` is jitted once; the preconditioner and large-steps handles, the warm start, the
    decay and the update scale are traced, so no step recompiles. Each step does one eigensolve and one backward
    pass through the custom VJP (no differentiation through solver iterations).
    """
    opt = ShapeOptimizer(mesh, loss_fn, k=k, optimizer=optimizer, lr=lr, parameterization=parameterization,
                         large_steps_lambda=large_steps_lambda, large_steps_laplacian=large_steps_laplacian,
                         method=method, boundary=boundary, mass=mass, vjp=vjp, guard=guard, eig_tol=eig_tol,
                         maxiter=maxiter, free=free, fixed=fixed, grad_clip=grad_clip, laplacian_kind=laplacian_kind,
                         mollify_factor=mollify_factor)
    if not (retriangulate in ("auto", "never") or (isinstance(retriangulate, int) and retriangulate >= 1)):
        raise ValueError(f"retriangulate must be 'auto', 'never' or a positive int; got {retriangulate!r}")
    step_fn = jax.jit(opt.step)
    dtype = opt.dtype
    schedule = decay_schedule(steps, decay_target)
    state = opt.init()
    x0_cold = state.block
    every = max(steps // 10, 1) if verbose is True else int(verbose)
    bar = progress_bar(steps, progress, desc=progress_desc)
    rec: dict[str, list] = {"loss": [], "iters": [], "conv": [], "time": []}
    mrec: dict[str, list] = {}
    qrec: dict[str, list] = {"min_quality": [], "n_flipped": [], "n_degenerate": []}
    best, since_best, stopped, evals_last = np.inf, 0, "steps", None
    done = 0
    n_flip0 = int(_quality_stats(mesh.vertices, opt._faces, opt._cross0)[1]) if reject_flips else 0
    lr_scale = 1.0
    try:
        for i in range(steps):
            t0 = time.perf_counter()
            if opt.use_lobpcg and i > 0 and i % max(precond_every, 1) == 0:
                state = opt.refresh(state)
            if opt.use_lobpcg and not warm_start:
                state = state._replace(block=x0_cold)
            if opt.lambda_schedule is not None and i > 0:
                state = opt.set_large_steps_lambda(state, float(opt.lambda_schedule(i)))
            decay = schedule(i).astype(dtype)
            new_state, info = step_fn(state, decay, jnp.asarray(lr_scale, dtype))
            loss_f = float(info.loss)
            rejected = False
            if reject_flips:
                rejected = int(info.n_flipped_next) > n_flip0
                lr_scale = 0.5 * lr_scale if rejected else min(1.0, 2.0 * lr_scale)
            dt = time.perf_counter() - t0
            record = {"loss": loss_f, **{key: float(val) for key, val in info.metrics.items()}, "decay": float(decay),
                      "rejected": float(rejected), "solver_iterations": int(info.iterations),
                      "converged": bool(info.converged), "time": dt, "min_quality": float(info.min_quality),
                      "n_flipped": int(info.n_flipped), "n_degenerate": int(info.n_degenerate)}
            if not np.isfinite(loss_f):
                stopped = "nonfinite"
                break
            # the block of the current point, rejected step or not
            state = new_state if not rejected else state._replace(block=new_state.block)
            retri = False
            if state.triangulation is not None and retriangulate != "never":
                if isinstance(retriangulate, int):
                    due = (i + 1) % retriangulate == 0
                else:
                    due = opt.needs_retriangulation(state)
                if due:
                    state, retri = opt.retriangulate(state), True
            record["retriangulated"] = float(retri)
            if state.system is not None:
                record["large_steps_lambda"] = float(state.system.lambda_)
            evals_last = np.asarray(info.evals) if opt.n_eig is not None else None
            done = i + 1
            rec["loss"].append(loss_f)
            rec["iters"].append(record["solver_iterations"])
            rec["conv"].append(record["converged"])
            rec["time"].append(dt)
            for key in (*info.metrics, "decay", "rejected", "retriangulated", "large_steps_lambda"):
                if key in record:
                    mrec.setdefault(key, []).append(record[key])
            for key in qrec:
                qrec[key].append(record[key])
            if not bar.disable:
                err = f"  eig_error={record['eig_error']:.3e}" if "eig_error" in record else ""
                bar.set_postfix_str(f"loss={loss_f:.4e}{err}  {dt * 1e3:.0f} ms/step", refresh=False)
                bar.update()
            if every and (i % every == 0 or i == steps - 1):
                extra = " ".join(f"{key}={record[key]:.3e}" for key in info.metrics)
                line = (f"step {i:5d}  loss={loss_f:.4e}  {extra}  min_q={record['min_quality']:.3f}  "
                        f"it={record['solver_iterations']}  {dt * 1e3:.0f} ms")
                if bar.disable:
                    print(line, flush=True)
                else:  # above the bar, which is redrawn below it
                    bar.write(line)
            if callback is not None and callback(i, record):
                stopped = "callback"
                break
            if tol is not None and tol_metric in record and record[tol_metric] <= tol:
                stopped = "tol"
                break
            if loss_f < best:
                best, since_best = loss_f, 0
            else:
                since_best += 1
                if patience is not None and since_best >= patience:
                    stopped = "patience"
                    break
    finally:
        bar.close()
    times = np.asarray(rec["time"])
    compile_time = float(max(times[0] - np.median(times[1:]), 0.0)) if times.size > 1 else 0.0
    history = OptimizeHistory(
        step=np.arange(done), loss=np.asarray(rec["loss"]), metrics={k_: np.asarray(x) for k_, x in mrec.items()},
        solver_iterations=np.asarray(rec["iters"]), converged=np.asarray(rec["conv"], bool), time=times,
        mesh_quality={key: np.asarray(x) for key, x in qrec.items()},
    )
    return OptimizeResult(mesh.replace(vertices=opt.vertices(state)), evals_last, history, stopped, compile_time)


class IsoWeights(NamedTuple):
    """Weights of the isospectralisation objective. ``spectral`` multiplies :func:`eigenvalue_loss`; the
    smoothness, volume/area and displacement terms are scaled by the cosine decay (Cosmo et al.); the barriers
    are not (they must hold to the end)."""

    spectral: float = 1e3
    smoothness: float = 1e-2  # laplacian_smoothness of the displacement (initial mesh's C, M)
    bilaplacian: float = 0.0
    volume: float = 0.1  # closed surfaces: volume_change; otherwise area_change
    l2: float = 0.0
    flip: float = 0.5  # per face (flip_barrier summed over faces)
    quality: float = 0.1


def isospectralize(
    mesh: Mesh,
    target_evals: Any,
    k: int = 20,
    steps: int = 300,
    *,
    lr: float | None = None,
    weights: IsoWeights | None = None,
    relative: bool = True,
    weighting: Any = "inverse_index",
    mass: str = "lumped",
    boundary: str = "neumann",
    preserve: str | None = None,
    flip_threshold: float = 0.1,
    quality_fraction: float = 0.2,
    spectrum_fn: Callable[[Array], Array] | None = None,
    **kwargs: Any,
) -> OptimizeResult:
    r"""Deform ``mesh`` so that its first ``k`` non-zero eigenvalues match ``target_evals`` (Cosmo et al. 2019),
    under the Neumann (default; closed surfaces) or the Dirichlet boundary condition (planar domains).

    Objective (per step ``t`` with decay ``c_t`` from 1 to ``decay_target``):
    ``w_s eigenvalue_loss(lambda_{1..k}, mu_{1..k}) + c_t (w_smooth ||M^{-1/2} C0 d||^2 / n
    + w_bilap bilaplacian(d) + w_vol volume_or_area_change + w_l2 l2(d)) + w_flip flip_barrier (summed over faces)
    + w_q quality_barrier``, ``d = v - v0``.

    Parameters
    ----------
    mesh : Mesh
        Initial shape (connected; closed for the volume term; with boundary for ``boundary="dirichlet"``).
    target_evals : array
        Neumann: target spectrum *including* the zero eigenvalue (``target[0] ~ 0``); ``target[1:k+1]`` is used.
        Dirichlet: the Dirichlet spectrum, which has no zero eigenvalue; ``target[:k]`` is used (e.g. from
        :func:`jaxspectral.dirichlet_spectrum`, or analytic values: ``j_{m,n}^2 / r^2`` for a disc). It must be
        computed with the same mass type (``evals.txt`` of the isospectralisation data: lumped mass).
    k : int
        Number of non-zero eigenvalues to match.
    steps : int
        Adam steps.
    lr : float, optional
        Default ``0.04 *`` mean edge length (Adam moves each coordinate by about ``lr`` per step, so the step is
        kept small relative to the triangles: finer meshes take smaller steps and do not fold).
    weights : IsoWeights, optional
        Default ``IsoWeights()``.
    relative, weighting
        See :func:`eigenvalue_loss`; the relative form makes the default weights scale-free.
    boundary : {"neumann", "dirichlet"}
        Boundary condition of both spectra (see :func:`optimize_shape`); Dirichlet matches ``lambda_{1..k}`` =
        ``evals[:k]`` (``lambda_1 > 0``), Neumann ``evals[1:k+1]``.
    preserve : {"volume", "area", None}, optional
        What the volume term preserves; default volume for closed surfaces, area otherwise (planar meshes).
    flip_threshold : float
        See :func:`flip_barrier`.
    quality_fraction : float
        Faces are pushed back when their quality falls below this fraction of their initial quality.
    spectrum_fn : callable, optional
        ``vertices -> evals (k + 1,)`` (Dirichlet: ``(k,)``) replacing the built-in eigensolve (e.g. a dense
        ``eigh`` differentiated by autodiff, the baseline of ``benchmarks/bench_optimize.py``); the same objective
        otherwise.
    **kwargs
        :func:`optimize_shape` options (``method``, ``verbose``, ``callback``, ``progress``, ``tol``,
        ``patience``, ...);
        ``tol`` defaults to stopping on ``eig_error``.

    Returns
    -------
    OptimizeResult
        ``history.metrics["eig_error"]``: mean relative error of the ``k`` eigenvalues at each step.
    """
    _check_boundary(boundary, mesh)
    skip = 1 if boundary == "neumann" else 0  # the zero eigenvalue of the Neumann / closed spectrum
    target = jnp.asarray(target_evals, mesh.vertices.dtype)
    if target.ndim != 1 or target.shape[0] < k + skip:
        what = f"k + 1 = {k + 1} (zero included)" if skip else f"k = {k} (Dirichlet: no zero eigenvalue)"
        raise ValueError(f"target_evals has shape {target.shape}; need at least {what} values")
    mu = target[skip : skip + k]
    faces = jnp.asarray(mesh.faces)
    v0 = mesh.vertices
    C0, M0 = laplacian(mesh, mass="lumped")
    closed = not mesh.has_boundary
    preserve = ("volume" if closed else "area") if preserve is None else preserve
    if preserve == "volume":
        ref = signed_volume(v0, faces)
        keep = lambda v: volume_change(v, faces, ref)
    elif preserve == "area":
        ref = jnp.sum(mesh.face_areas)
        keep = lambda v: area_change(v, faces, ref)
    else:
        raise ValueError(f"preserve must be 'volume' or 'area'; got {preserve!r}")
    q_thr = quality_fraction * triangle_quality(v0, faces)
    edges = np.asarray(v0)[mesh.edges]
    mean_edge = float(np.mean(np.linalg.norm(edges[:, 0] - edges[:, 1], axis=1)))
    lr = 0.04 * mean_edge if lr is None else lr  # Adam moves a coordinate by ~lr per step: relative to the edges
    w = IsoWeights() if weights is None else weights

    def loss_fn(v, evals, evecs, decay):
        if spectrum_fn is not None:
            evals = spectrum_fn(v)
        d = v - v0
        lam = evals[skip : skip + k]
        spectral = eigenvalue_loss(lam, mu, weighting=weighting, relative=relative)
        smooth = laplacian_smoothness(d, C0, M0)  # scale-free: M^{-1/2} C d is dimensionless
        bil = bilaplacian_smoothness(d, C0, M0) if w.bilaplacian else jnp.zeros((), v.dtype)
        vol = keep(v)
        l2 = l2_displacement(d, M0.diag) / mean_edge**2 if w.l2 else jnp.zeros((), v.dtype)
        # summed over faces (weight per face): averaged, a single face's penalty is diluted by the face count and
        # short schedules flipped a face (30 steps on round_cuber at 1k / 4k / 16k: 1 flipped face each). Measured
        # at 1k: per-face weight 0.5 gives no flip at 30 steps and error 0.0060 after 100 (mean, weight 10: 0.0051
        # with the 30-step flip; per-face 2: 0.0065; per-face 10: 0.0076)
        flip = flip_barrier(v, faces, v0, flip_threshold, reduction="sum")
        qual = quality_barrier(v, faces, q_thr)
        total = (w.spectral * spectral + decay * (w.smoothness * smooth + w.bilaplacian * bil + w.volume * vol
                                                  + w.l2 * l2) + w.flip * flip + w.quality * qual)
        metrics = {"spectral": spectral, "eig_error": eigenvalue_error(lam, mu), "smoothness": smooth,
                   "volume": vol, "flip": flip, "quality": qual}
        return total, metrics

    kwargs.setdefault("tol_metric", "eig_error")
    kwargs.setdefault("progress_desc", "isospectralize")
    return optimize_shape(mesh, loss_fn, steps, k=None if spectrum_fn is not None else k, lr=lr, mass=mass,
                          boundary=boundary, **kwargs)
