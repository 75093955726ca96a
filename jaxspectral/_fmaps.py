"""Functional-map energies and solvers (Ovsjanikov et al. 2012 and follow-ups).

Convention: ``fmap_12`` is the (k2, k1) matrix taking spectral coefficients of functions on mesh 1 (in the
M1-orthonormal basis ``evecs1[:, :k1]``) to coefficients on mesh 2. Descriptors enter projected on the bases:
``A = evecs1^T M1 D1`` (k1, p) and ``B = evecs2^T M2 D2`` (k2, p); a good map has ``fmap_12 @ A ~ B``.

Every energy is a pure function of the map and precomputed arrays, so energies combine with weights, are
differentiable in the map and in the data, and every solver here is differentiable through its solution
(closed form by autodiff of the linear solves; iterative solvers by implicit differentiation).
"""

from __future__ import annotations

import warnings
from functools import partial
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from ._geometry import face_normals
from ._mesh import Mesh
from ._operators import face_gradient
from ._sparse import SymmetricSparse

__all__ = [
    "FmapData",
    "descriptor_operators",
    "orientation_operators",
    "laplacian_mask",
    "descriptor_preservation",
    "laplacian_commutativity",
    "operator_commutativity",
    "orthonormality",
    "l21_norm",
    "fmap_energy",
    "fit_fmap_closed_form",
    "fit_fmap",
    "fit_fmap_jaxopt",
]


# -- precomputed data ----------------------------------------------------------------------------------------------


def descriptor_operators(
    descr: Float[Array, "n p"], evecs: Float[Array, "n k"], mass: SymmetricSparse
) -> Float[Array, "p k k"]:
    """Multiplication by each descriptor in the reduced basis: ``Phi^T M diag(d) Phi`` (Nogneng & Ovsjanikov
    2017), shape (p, k, k)."""
    mphi = mass @ evecs  # (n, k)
    return jnp.einsum("nk,np,nl->pkl", mphi, descr, evecs)


def orientation_operators(
    mesh: Mesh, descr: Float[Array, "n p"], evecs: Float[Array, "n k"], mass: SymmetricSparse
) -> Float[Array, "p k k"]:
    """Orientation-aware operators (Ren et al. 2018) in the reduced basis: for each descriptor ``d``,
    ``Phi^T M (f -> <n x grad d, grad f>) Phi`` with the per-face gradient and normal, shape (p, k, k)."""
    topo = mesh.topology
    gd = face_gradient(mesh.vertices, topo, descr)  # (m, 3, p)
    nrm = face_normals(mesh.vertices, jnp.asarray(topo.faces))  # (m, 3)
    rot = jnp.cross(nrm[:, :, None], gd, axisa=1, axisb=1, axisc=1)  # n x grad d, (m, 3, p)
    gphi = face_gradient(mesh.vertices, topo, evecs)  # (m, 3, k)
    per_face = jnp.einsum("mdp,mdk->mpk", rot, gphi)  # (m, p, k)
    # to vertices: average of adjacent faces weighted by area / 3 (a lumped push of the face field)
    area = mesh.face_areas
    faces = jnp.asarray(topo.faces)
    contrib = jnp.repeat((per_face * area[:, None, None] / 3.0), 3, axis=0)
    vert = jax.ops.segment_sum(contrib, faces.reshape(-1), num_segments=mesh.n_vertices)  # (n, p, k), integrated
    return jnp.einsum("nk,npl->pkl", evecs, vert)


def laplacian_mask(
    evals1: Float[Array, " k1"], evals2: Float[Array, " k2"], kind: Literal["standard", "resolvent"] = "resolvent",
    gamma: float = 0.5,
) -> Float[Array, "k2 k1"]:
    """Weights ``W`` with ``||C Lambda1 - Lambda2 C||^2 = sum W_ij C_ij^2``.

    ``"standard"``: ``(lambda1_j - lambda2_i)^2``. ``"resolvent"`` (Ren et al. 2019): the same with the
    bounded resolvent ``R(lambda) = (lambda^gamma - i)^-1`` of both spectra divided by their joint maximum, so
    the term stays well scaled as k grows.
    """
    if kind == "standard":
        return (evals1[None, :] - evals2[:, None]) ** 2
    if kind != "resolvent":
        raise ValueError(f"unknown mask {kind!r}; expected 'standard' or 'resolvent'")
    scale = jnp.maximum(jnp.max(jnp.abs(evals1)), jnp.max(jnp.abs(evals2)))
    lg1, lg2 = (jnp.abs(evals1) / scale) ** gamma, (jnp.abs(evals2) / scale) ** gamma
    re1, re2 = lg1 / (lg1**2 + 1), lg2 / (lg2**2 + 1)
    im1, im2 = 1 / (lg1**2 + 1), 1 / (lg2**2 + 1)
    return (re1[None, :] - re2[:, None]) ** 2 + (im1[None, :] - im2[:, None]) ** 2


class FmapData(NamedTuple):
    """Precomputed quantities of a functional-map energy (any field may be ``None`` when its weight is 0).

    Attributes
    ----------
    A : (k1, p) descriptors of mesh 1 projected on its basis. B : (k2, p) the same for mesh 2.
    lap_mask : (k2, k1) Laplacian-commutativity weights (:func:`laplacian_mask`).
    ops1 : (q, k1, k1), ops2 : (q, k2, k2) descriptor (or orientation) operators to commute with.
    """

    A: Array
    B: Array
    lap_mask: Array | None = None
    ops1: Array | None = None
    ops2: Array | None = None


# -- energy terms ----------------------------------------------------------------------------------------------------


def descriptor_preservation(C: Float[Array, "k2 k1"], A: Array, B: Array) -> Array:
    """``||C A - B||_F^2``."""
    return jnp.sum((C @ A - B) ** 2)


def laplacian_commutativity(C: Float[Array, "k2 k1"], lap_mask: Array) -> Array:
    """``||C Lambda1 - Lambda2 C||_F^2 = sum_ij mask_ij C_ij^2`` (mask from :func:`laplacian_mask`)."""
    return jnp.sum(lap_mask * C**2)


def operator_commutativity(C: Float[Array, "k2 k1"], ops1: Array, ops2: Array) -> Array:
    """``sum_q ||C X_q - Y_q C||_F^2`` for operators ``X_q`` (k1, k1) and ``Y_q`` (k2, k2)."""
    return jnp.sum((jnp.einsum("ij,qjk->qik", C, ops1) - jnp.einsum("qij,jk->qik", ops2, C)) ** 2)


def orthonormality(C: Float[Array, "k2 k1"]) -> Array:
    """``||C^T C - I||_F^2`` (area preservation)."""
    return jnp.sum((C.T @ C - jnp.eye(C.shape[1], dtype=C.dtype)) ** 2)


def l21_norm(C: Float[Array, "k2 k1"]) -> Array:
    """``sum_j ||C[:, j]||_2`` (column sparsity), with a safe square root at zero columns."""
    sq = jnp.sum(C**2, axis=0)
    pos = sq > 0
    return jnp.sum(jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0))


def fmap_energy(
    C: Float[Array, "k2 k1"],
    data: FmapData,
    w_descr: float = 1.0,
    w_lap: float = 0.0,
    w_comm: float = 0.0,
    w_orth: float = 0.0,
    w_l21: float = 0.0,
) -> Array:
    """Weighted sum of the smooth terms above (``w_l21`` adds the non-smooth 2,1 norm; use a proximal solver)."""
    e = w_descr * descriptor_preservation(C, data.A, data.B)
    if w_lap:
        e = e + w_lap * laplacian_commutativity(C, data.lap_mask)
    if w_comm:
        e = e + w_comm * operator_commutativity(C, data.ops1, data.ops2)
    if w_orth:
        e = e + w_orth * orthonormality(C)
    if w_l21:
        e = e + w_l21 * l21_norm(C)
    return e


# -- solvers ---------------------------------------------------------------------------------------------------------


@jax.jit
def fit_fmap_closed_form(data: FmapData, w_descr: float = 1.0, w_lap: float = 1e-2) -> Float[Array, "k2 k1"]:
    """Exact minimiser of ``w_descr ||C A - B||^2 + w_lap sum mask_ij C_ij^2``.

    The energy decouples over rows: row ``i`` solves ``(w_descr A A^T + w_lap diag(mask_i)) c_i = w_descr A b_i``
    (k1 x k1 systems, batched). Differentiable by autodiff of the solves.
    """
    AAt = data.A @ data.A.T  # (k1, k1)
    rhs = w_descr * (data.B @ data.A.T)  # (k2, k1)
    mask = jnp.zeros_like(rhs) if data.lap_mask is None else data.lap_mask

    def row(m_i, r_i):
        return jnp.linalg.solve(w_descr * AAt + w_lap * jnp.diag(m_i), r_i)

    return jax.vmap(row)(mask, rhs)


def fit_fmap(
    data: FmapData,
    weights: dict[str, float] | None = None,
    C0: Array | None = None,
    solver: Literal["lbfgs", "bfgs", "gauss_newton", "levenberg_marquardt"] = "lbfgs",
    rtol: float = 1e-8,
    atol: float = 1e-10,
    max_steps: int = 2000,
) -> Float[Array, "k2 k1"]:
    """Minimise :func:`fmap_energy` (smooth terms) with optimistix, differentiable by implicit differentiation.

    Parameters
    ----------
    data : FmapData
    weights : dict, optional
        Keyword weights of :func:`fmap_energy` (``w_descr``, ``w_lap``, ``w_comm``, ``w_orth``); default
        ``{"w_descr": 1}``.
    C0 : (k2, k1), optional
        Initial map (default zeros).
    solver : {"lbfgs", "bfgs", "gauss_newton", "levenberg_marquardt"}
        Quasi-Newton minimisers on the energy, or least-squares solvers on its residual form
        (all terms are sums of squares).
    """
    weights = {"w_descr": 1.0} if weights is None else dict(weights)
    if weights.get("w_l21"):
        raise ValueError("the 2,1-norm term is not smooth: use fit_fmap_jaxopt(..., w_l21=...) (proximal gradient)")
    k1, k2 = data.A.shape[0], data.B.shape[0]
    C0 = jnp.zeros((k2, k1), data.A.dtype) if C0 is None else C0
    if solver in ("lbfgs", "bfgs"):
        opt = optx.LBFGS(rtol=rtol, atol=atol) if solver == "lbfgs" else optx.BFGS(rtol=rtol, atol=atol)

        def fn(C, args):
            return fmap_energy(C, args, **weights)

        sol = optx.minimise(fn, opt, C0, args=data, max_steps=max_steps, adjoint=optx.ImplicitAdjoint())
        return sol.value
    if solver in ("gauss_newton", "levenberg_marquardt"):
        opt = optx.GaussNewton(rtol, atol) if solver == "gauss_newton" else optx.LevenbergMarquardt(rtol, atol)

        def residuals(C, args):
            r = [jnp.sqrt(weights.get("w_descr", 1.0)) * (C @ args.A - args.B).ravel()]
            if weights.get("w_lap"):
                r.append(jnp.sqrt(weights["w_lap"] * args.lap_mask).ravel() * C.ravel())
            if weights.get("w_comm"):
                d = jnp.einsum("ij,qjk->qik", C, args.ops1) - jnp.einsum("qij,jk->qik", args.ops2, C)
                r.append(jnp.sqrt(weights["w_comm"]) * d.ravel())
            if weights.get("w_orth"):
                r.append(jnp.sqrt(weights["w_orth"]) * (C.T @ C - jnp.eye(k1, dtype=C.dtype)).ravel())
            return jnp.concatenate(r)

        sol = optx.least_squares(residuals, opt, C0, args=data, max_steps=max_steps, adjoint=optx.ImplicitAdjoint())
        return sol.value
    raise ValueError(f"unknown solver {solver!r}")


def _jaxopt():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*jaxopt.*", category=DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*JAXopt is no longer maintained.*")
        import jaxopt
    return jaxopt


def fit_fmap_jaxopt(
    data: FmapData,
    weights: dict[str, float] | None = None,
    C0: Array | None = None,
    w_l21: float = 0.0,
    maxiter: int = 2000,
    tol: float = 1e-9,
) -> Float[Array, "k2 k1"]:
    """Minimise the energy with jaxopt (archived upstream; imported lazily here only): ``LBFGS`` for smooth
    energies, ``ProximalGradient`` with the group-lasso prox (columns as groups) when ``w_l21 > 0``.
    Differentiable by jaxopt's implicit differentiation."""
    jaxopt = _jaxopt()
    weights = {"w_descr": 1.0} if weights is None else dict(weights)
    k1, k2 = data.A.shape[0], data.B.shape[0]
    C0 = jnp.zeros((k2, k1), data.A.dtype) if C0 is None else C0

    def fn(C, args):
        return fmap_energy(C, args, **weights)

    # implicit differentiation solves a linear system with the energy's Hessian: solve it tightly (jaxopt's
    # default CG tolerance, 1e-5, gives gradients good to only ~1e-4)
    lin = partial(jaxopt.linear_solve.solve_cg, tol=1e-12, maxiter=10 * C0.size)
    if w_l21 == 0:
        solver = jaxopt.LBFGS(fun=fn, maxiter=maxiter, tol=tol, implicit_diff=True, implicit_diff_solve=lin)
        return solver.run(C0, data).params

    def prox_columns(C, lam, scaling=1.0):
        # prox of lam * sum_j ||C[:, j]||: shrink each column's norm by lam * scaling
        nrm = jnp.sqrt(jnp.sum(C**2, axis=0, keepdims=True))
        shrink = jnp.maximum(1.0 - lam * scaling / jnp.where(nrm > 0, nrm, 1.0), 0.0)
        return C * shrink

    pg = jaxopt.ProximalGradient(fun=fn, prox=prox_columns, maxiter=maxiter, tol=tol, implicit_diff=True,
                                 implicit_diff_solve=lin)
    return pg.run(C0, w_l21, data).params


def effective_weights(data: FmapData, w_descr: float, w_lap: float, w_comm: float) -> dict[str, float]:
    """Scale-free weights: each term divided by its typical size, so only the ratios of ``w_*`` matter.

    Normalisers (as pyFM's ``canonical_taus``): descriptor term ``(m / k1) ||A[1:]||^2 / p_eff``; Laplacian
    ``(m / (k1 k2)) sum(mask)``; commutativity ``(m / (k1 k2)) sum_q (k2 ||X_q||^2 + k1 ||Y_q||^2 - 2 tr X_q tr Y_q)
    / p_eff``, with ``m = min(k1, k2)`` and ``p_eff = (tr G)^2 / ||G||^2`` (``G = A[1:]^T A[1:]``) the effective
    number of independent descriptors.
    """
    A, B = np.asarray(data.A), np.asarray(data.B)
    k1, k2 = A.shape[0], B.shape[0]
    m = min(k1, k2)

    def peff(F):
        g = F[1:].T @ F[1:]
        d = np.sum(g**2)
        return np.trace(g) ** 2 / d if d > 0 else 1.0

    p_eff = max(0.5 * (peff(A) + peff(B)), 1e-12)
    total = w_descr + w_lap + w_comm
    out = {"w_descr": w_descr / total / max(m * np.sum(A[1:] ** 2) / k1 / p_eff, 1e-300)}
    if w_lap:
        out["w_lap"] = w_lap / total / max(m * float(np.sum(np.asarray(data.lap_mask))) / (k1 * k2), 1e-300)
    if w_comm:
        o1, o2 = np.asarray(data.ops1), np.asarray(data.ops2)
        tr = (k2 * np.sum(o1**2) + k1 * np.sum(o2**2) - 2 * np.sum(np.trace(o1, axis1=1, axis2=2)
                                                                     * np.trace(o2, axis1=1, axis2=2)))
        out["w_comm"] = w_comm / total / max(max(tr, 0.0) * m / (k1 * k2) / p_eff, 1e-300)
    return out
