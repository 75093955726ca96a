"""The functional-map layer of deep functional maps: a regularised closed-form map from learned features.

Convention (as :mod:`jaxspectral._fmaps`): ``C_xy`` is (k_y, k_x) and takes spectral coefficients on shape x (in its
M-orthonormal basis ``evecs_x[:, :k]``) to coefficients on shape y; features enter projected on the bases,
``A = Phi_x^T M_x F`` (k_x, p) and ``B = Phi_y^T M_y G`` (k_y, p), and a good map has ``C_xy A ~ B``.

The layer solves ``argmin_C ||C A - B||^2 + lam sum_ij D_ij C_ij^2``, which decouples over the rows of ``C``:
row ``i`` is ``C_i = (A A^T + lam diag(D_i))^-1 (B A^T)_i^T``. DiffusionNet's ``compute_correspondence``
(nmwsharp/diffusion-net, ``experiments/functional_correspondence/fmaps_model.py``) uses the standard mask
``D_ij = (lam_x_j - lam_y_i)^2`` with ``lam = 1e-3``; ULRSSM's ``RegularizedFMNet`` (Cao et al. 2023,
``networks/fmap_network.py``) and geomfum's ``ForwardFunctionalMap`` the resolvent mask of Ren et al. 2019 with
``gamma = 0.5`` on eigenvalues divided by their joint maximum and ``lam = 100``. Both loop over the rows in Python;
here the k row systems are one batched ``jnp.linalg.solve``.
"""

from __future__ import annotations

from typing import Literal, NamedTuple, Protocol

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._fmaps import FmapData, fit_fmap, fit_fmap_closed_form, laplacian_mask

__all__ = ["SpectralBasis", "FmapLayer", "project_features", "fmap_mask", "regularized_fmap", "fmaps_from_features"]

MaskKind = Literal["standard", "resolvent"]
Solver = Literal["rows", "closed_form", "implicit"]


class HasSpectrum(Protocol):
    """Anything with ``evals`` (K,), ``evecs`` (n, K) M-orthonormal and the lumped ``mass`` (n,): a
    :class:`SpectralBasis` or the network's ``DiffusionOperators``."""

    evals: Array
    evecs: Array
    mass: Array


class SpectralBasis(NamedTuple):
    """The spectral data the layer and the losses need: ``evals`` (K,), ``evecs`` (n, K) with
    ``evecs^T diag(mass) evecs = I``, ``mass`` (n,) the lumped (diagonal) mass; zero-mass rows are padding."""

    evals: Array
    evecs: Array
    mass: Array


def project_features(feat: Float[Array, "n p"], basis: HasSpectrum, k: int) -> Float[Array, "k p"]:
    """Spectral coefficients of features on the first ``k`` basis functions: ``Phi[:, :k]^T diag(mass) feat``
    (k, p). Zero-mass (padded) vertices do not contribute."""
    return basis.evecs[:, :k].T @ (basis.mass[:, None] * feat)


def fmap_mask(
    evals_x: Float[Array, " kx"], evals_y: Float[Array, " ky"], kind: MaskKind = "standard", gamma: float = 0.5
) -> Float[Array, "ky kx"]:
    """The Laplacian mask ``D`` (k_y, k_x) of the map ``C_xy``: ``"standard"`` ``(lam_x_j - lam_y_i)^2``
    (DiffusionNet), ``"resolvent"`` the resolvent mask of :func:`jaxspectral.laplacian_mask` (ULRSSM, geomfum)."""
    return laplacian_mask(evals_x, evals_y, kind, gamma)


def regularized_fmap(
    A: Float[Array, "kx p"],
    B: Float[Array, "ky p"],
    mask: Float[Array, "ky kx"],
    lam: float | Array,
    solver: Solver = "rows",
) -> Float[Array, "ky kx"]:
    """``argmin_C ||C A - B||_F^2 + lam sum_ij mask_ij C_ij^2`` (k_y, k_x).

    Parameters
    ----------
    A, B : (k_x, p), (k_y, p)
        Projected features of shapes x and y.
    mask : (k_y, k_x)
        Non-negative weights (:func:`fmap_mask`).
    lam : float
        Weight of the mask term; differentiable when given as an array.
    solver : {"rows", "closed_form", "implicit"}
        ``"rows"``: the k_y row systems ``(A A^T + lam diag(mask_i)) c_i = A b_i`` as one batched
        ``jnp.linalg.solve`` (differentiable by autodiff of the solve). ``"closed_form"``:
        :func:`jaxspectral.fit_fmap_closed_form` on the same energy (the same solves, through the library's
        functional-map layer). ``"implicit"``: :func:`jaxspectral.fit_fmap` (optimistix L-BFGS on the energy,
        differentiated implicitly): iterative, for energies without a closed form; slower here.

    Returns
    -------
    C : (k_y, k_x), the dtype of ``A``.
    """
    if solver == "rows":
        kx = A.shape[0]
        AAt = A @ A.T
        systems = AAt[None] + lam * mask[:, :, None] * jnp.eye(kx, dtype=A.dtype)[None]  # (ky, kx, kx)
        return jnp.linalg.solve(systems, (B @ A.T)[:, :, None])[:, :, 0]
    data = FmapData(A, B, mask)
    if solver == "closed_form":
        return fit_fmap_closed_form(data, w_descr=1.0, w_lap=lam)
    if solver == "implicit":
        return fit_fmap(data, {"w_descr": 1.0, "w_lap": lam}, solver="lbfgs", rtol=1e-10, atol=1e-12)
    raise ValueError(f"unknown solver {solver!r}; expected 'rows', 'closed_form' or 'implicit'")


def fmaps_from_features(
    feat_x: Float[Array, "nx p"],
    feat_y: Float[Array, "ny p"],
    basis_x: HasSpectrum,
    basis_y: HasSpectrum,
    *,
    k: int = 30,
    lam: float = 1e-3,
    mask: MaskKind = "standard",
    gamma: float = 0.5,
    solver: Solver = "rows",
    bijective: bool = True,
) -> tuple[Float[Array, "k k"], Float[Array, "k k"] | None]:
    """Functional maps ``C_xy`` (k, k) and (``bijective``) ``C_yx`` (k, k) from per-vertex features.

    Parameters
    ----------
    feat_x, feat_y : (n_x, p), (n_y, p)
        Features (e.g. DiffusionNet outputs) on both shapes; the same ``p``.
    basis_x, basis_y : SpectralBasis or DiffusionOperators
        ``evals`` (K,), ``evecs`` (n, K) M-orthonormal, ``mass`` (n,) with ``K >= k``.
    k : int
        Size of the maps (static).
    lam, mask, gamma, solver
        See :func:`regularized_fmap` and :func:`fmap_mask`.
    bijective : bool
        Also compute ``C_yx`` (the same problem with x and y swapped); ``None`` otherwise.

    Returns
    -------
    C_xy : (k, k); C_yx : (k, k) or None
    """
    _check_inputs(feat_x, feat_y, basis_x, basis_y, k)
    A, B = project_features(feat_x, basis_x, k), project_features(feat_y, basis_y, k)
    ex, ey = basis_x.evals[:k], basis_y.evals[:k]
    D_xy = fmap_mask(ex, ey, mask, gamma)
    if not bijective:
        return regularized_fmap(A, B, D_xy, lam, solver), None
    D_yx = fmap_mask(ey, ex, mask, gamma)
    if solver == "rows":
        # both directions' 2k row systems in one batched solve: one LAPACK call. (Two batched LU calls that XLA runs
        # concurrently can deadlock jaxlib's CPU thread pool on small machines: each blocks a pool thread waiting
        # for batch tasks queued behind the other; seen with k = 30 on 2 cores.)
        return _rows_solve(jnp.stack([A, B]), jnp.stack([B, A]), jnp.stack([D_xy, D_yx]), lam)
    C_xy = regularized_fmap(A, B, D_xy, lam, solver)
    # the same hazard for the library's solvers: order the second solve after the first
    A, B, C_xy = jax.lax.optimization_barrier((A, B, C_xy))
    return C_xy, regularized_fmap(B, A, D_yx, lam, solver)


def _rows_solve(A: Array, B: Array, mask: Array, lam) -> tuple[Array, Array]:
    """:func:`regularized_fmap`'s rows solver for a stack of two problems (2, k, p), (2, k, p), (2, k, k)."""
    k = A.shape[1]
    AAt = jnp.einsum("bip,bjp->bij", A, A)  # (2, k, k)
    rhs = jnp.einsum("bip,bjp->bij", B, A)  # (2, k, k): (B A^T)
    systems = AAt[:, None] + lam * mask[:, :, :, None] * jnp.eye(k, dtype=A.dtype)[None, None]  # (2, k rows, k, k)
    C = jnp.linalg.solve(systems.reshape(2 * k, k, k), rhs.reshape(2 * k, k, 1))[:, :, 0].reshape(2, k, k)
    return C[0], C[1]


def _check_inputs(feat_x, feat_y, basis_x, basis_y, k: int) -> None:
    if not isinstance(k, int) or k < 1:
        raise ValueError(f"k must be a positive int; got {k!r}")
    for name, feat, basis in (("x", feat_x, basis_x), ("y", feat_y, basis_y)):
        n, K = basis.evecs.shape
        if feat.ndim != 2 or feat.shape[0] != n:
            raise ValueError(f"features of shape {name} have shape {tuple(feat.shape)}; expected ({n}, p) to match its "
                             f"basis of {n} vertices")
        if basis.mass.shape != (n,):
            raise ValueError(f"basis of shape {name}: mass has shape {tuple(basis.mass.shape)}; expected ({n},) "
                             "(the lumped mass as a vector)")
        if K < k or basis.evals.shape[0] < k:
            raise ValueError(f"a map of size k = {k} needs {k} eigenpairs; shape {name} has {K} eigenvectors and "
                             f"{basis.evals.shape[0]} eigenvalues")
    if feat_x.shape[1] != feat_y.shape[1]:
        raise ValueError(f"the shapes' features differ in width: {feat_x.shape[1]} and {feat_y.shape[1]} channels")


class FmapLayer(eqx.Module):
    """The layer's configuration (static): ``layer(feat_x, feat_y, basis_x, basis_y) -> (C_xy, C_yx)`` calls
    :func:`fmaps_from_features`. Presets: :meth:`diffusionnet` and :meth:`ulrssm`.

    Attributes
    ----------
    k : int
        Map size. lam : float, mask : {"standard", "resolvent"}, gamma : float, solver : {"rows", "closed_form",
        "implicit"}, bijective : bool -- see :func:`regularized_fmap`.
    """

    k: int = eqx.field(static=True, default=30)
    lam: float = eqx.field(static=True, default=1e-3)
    mask: MaskKind = eqx.field(static=True, default="standard")
    gamma: float = eqx.field(static=True, default=0.5)
    solver: Solver = eqx.field(static=True, default="rows")
    bijective: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if self.mask not in ("standard", "resolvent"):
            raise ValueError(f"unknown mask {self.mask!r}; expected 'standard' or 'resolvent'")
        if self.solver not in ("rows", "closed_form", "implicit"):
            raise ValueError(f"unknown solver {self.solver!r}; expected 'rows', 'closed_form' or 'implicit'")
        if not self.lam >= 0:
            raise ValueError(f"lam must be non-negative; got {self.lam}")

    @classmethod
    def diffusionnet(cls, k: int = 30, solver: Solver = "rows") -> FmapLayer:
        """DiffusionNet's ``compute_correspondence``: standard mask, ``lam = 1e-3``, k = 30."""
        return cls(k=k, lam=1e-3, mask="standard", solver=solver)

    @classmethod
    def ulrssm(cls, k: int = 200, solver: Solver = "rows") -> FmapLayer:
        """ULRSSM's ``RegularizedFMNet``: resolvent mask, ``gamma = 0.5``, ``lam = 100``, k = 200."""
        return cls(k=k, lam=100.0, mask="resolvent", gamma=0.5, solver=solver)

    def __call__(self, feat_x: Array, feat_y: Array, basis_x: HasSpectrum, basis_y: HasSpectrum):
        return fmaps_from_features(feat_x, feat_y, basis_x, basis_y, k=self.k, lam=self.lam, mask=self.mask,
                                   gamma=self.gamma, solver=self.solver, bijective=self.bijective)

