"""Losses of deep functional maps: pure functions of the maps, features and spectral bases.

The map terms are :mod:`jaxspectral._fmaps`' energies (``orthonormality``, ``bijectivity``,
``laplacian_commutativity``, ``descriptor_preservation``, ``operator_commutativity``) applied to both directions;
the rest couples the map to a soft point map of the features (ULRSSM) or to ground truth.

Conventions: ``C_xy`` (k, k) maps coefficients on x to y (:mod:`jaxspectral.nn._fmap_layer`); a soft point map
``P_yx`` (n_y, n_x) has rows summing to one and sends functions on x to y (``P_yx @ f_x``). Norms are squared
Frobenius norms summed over the matrix (geomfum's ``SquaredFrobeniusLoss`` with batch size 1). Zero-mass vertices
are padding: they receive no probability in soft maps and do not count in projections.

Reference weights (each total is a weighted sum; every weight is a keyword of :func:`unsupervised_loss`):

- :data:`ULRSSM_WEIGHTS`: bijectivity 1, orthonormality 1, coupling 1, Laplacian 0 (Cao et al. 2023, ULRSSM
  ``options/train/*.yaml`` and ``models/fmnet_model.py``);
- :data:`SURFMNET_WEIGHTS`: bijectivity 1, orthonormality 1, Laplacian 1e-3 (ULRSSM's ``losses/fmap_loss.py``
  ``SURFMNetLoss`` class defaults; the original SURFMNet, Roufosse et al. 2019, used 1e3 / 1e3 / 1).
"""

from __future__ import annotations

import functools
import math
from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._fmaps import (
    bijectivity,
    descriptor_preservation,
    laplacian_commutativity,
    laplacian_mask,
    operator_commutativity,
    orthonormality,
)
from ._fmap_layer import HasSpectrum, project_features

__all__ = [
    "ULRSSM_WEIGHTS",
    "SURFMNET_WEIGHTS",
    "orthonormality_loss",
    "bijectivity_loss",
    "laplacian_commutativity_loss",
    "descriptor_preservation_loss",
    "descriptor_commutativity_loss",
    "soft_correspondence",
    "coupling_loss",
    "ground_truth_fmap",
    "fmap_supervision_loss",
    "soft_geodesic_loss",
    "unsupervised_loss",
]

ULRSSM_WEIGHTS: dict[str, float] = {"bijectivity": 1.0, "orthonormality": 1.0, "coupling": 1.0, "laplacian": 0.0}
"""ULRSSM (Cao et al. 2023): bijectivity + orthonormality + coupling, weight 1 each; the Laplacian term is off."""
SURFMNET_WEIGHTS: dict[str, float] = {"bijectivity": 1.0, "orthonormality": 1.0, "coupling": 0.0, "laplacian": 1e-3}
"""SURFMNet's loss as ULRSSM's ``SURFMNetLoss`` defaults it: bijectivity 1, orthonormality 1, Laplacian 1e-3."""


def orthonormality_loss(C_xy: Float[Array, "k k"], C_yx: Float[Array, "k k"] | None = None) -> Array:
    """``||C_xy^T C_xy - I||^2 (+ ||C_yx^T C_yx - I||^2)``: area preservation (SURFMNet)."""
    out = orthonormality(C_xy)
    return out if C_yx is None else out + orthonormality(C_yx)


def bijectivity_loss(C_xy: Float[Array, "ky kx"], C_yx: Float[Array, "kx ky"]) -> Array:
    """``||C_xy C_yx - I||^2 + ||C_yx C_xy - I||^2`` (SURFMNet; :func:`jaxspectral.bijectivity`)."""
    return bijectivity(C_xy, C_yx)


def laplacian_commutativity_loss(
    C_xy: Float[Array, "k k"],
    C_yx: Float[Array, "k k"] | None,
    evals_x: Float[Array, " K"],
    evals_y: Float[Array, " K"],
    mask: Literal["standard", "resolvent"] = "standard",
) -> Array:
    """``||C_xy Lambda_x - Lambda_y C_xy||^2`` (+ the reverse for ``C_yx``) on the first ``k`` eigenvalues
    (SURFMNet; ``mask="resolvent"`` weighs it as :func:`jaxspectral.laplacian_mask` does)."""
    k = C_xy.shape[1]
    ex, ey = evals_x[:k], evals_y[: C_xy.shape[0]]
    out = laplacian_commutativity(C_xy, laplacian_mask(ex, ey, mask))
    return out if C_yx is None else out + laplacian_commutativity(C_yx, laplacian_mask(ey, ex, mask))


def descriptor_preservation_loss(
    C_xy: Float[Array, "k k"],
    C_yx: Float[Array, "k k"] | None,
    descr_x: Float[Array, "nx p"],
    descr_y: Float[Array, "ny p"],
    basis_x: HasSpectrum,
    basis_y: HasSpectrum,
) -> Array:
    """``||C_xy A - B||^2`` (+ ``||C_yx B - A||^2``) with ``A = Phi_x^T M_x descr_x``, ``B = Phi_y^T M_y descr_y``."""
    k = C_xy.shape[1]
    A, B = project_features(descr_x, basis_x, k), project_features(descr_y, basis_y, k)
    out = descriptor_preservation(C_xy, A, B)
    return out if C_yx is None else out + descriptor_preservation(C_yx, B, A)


def _multiplication_operators(descr: Array, basis: HasSpectrum, k: int) -> Array:
    """``Phi^T M diag(d_q) Phi`` (p, k, k) for each column of ``descr`` (:func:`jaxspectral.descriptor_operators`
    with a diagonal mass)."""
    phi = basis.evecs[:, :k]
    return jnp.einsum("nk,np,nl->pkl", basis.mass[:, None] * phi, descr, phi)


def descriptor_commutativity_loss(
    C_xy: Float[Array, "k k"],
    C_yx: Float[Array, "k k"] | None,
    descr_x: Float[Array, "nx p"],
    descr_y: Float[Array, "ny p"],
    basis_x: HasSpectrum,
    basis_y: HasSpectrum,
) -> Array:
    """``(1 / p) sum_q ||C_xy X_q - Y_q C_xy||^2`` (+ the reverse) with the multiplication operators
    ``X_q = Phi_x^T M_x diag(descr_x[:, q]) Phi_x`` (Nogneng & Ovsjanikov 2017); the mean over descriptors as in
    geomfum's ``DescriptorCommutativityLoss``."""
    k = C_xy.shape[1]
    X, Y = _multiplication_operators(descr_x, basis_x, k), _multiplication_operators(descr_y, basis_y, k)
    out = operator_commutativity(C_xy, X, Y)
    if C_yx is not None:
        out = out + operator_commutativity(C_yx, Y, X)
    return out / descr_x.shape[1]


def _l2_normalize(feat: Array) -> Array:
    """Rows scaled to unit norm; zero rows (padding) stay zero with finite gradients (double ``where``)."""
    sq = jnp.sum(feat**2, axis=1, keepdims=True)
    pos = sq > 0
    return jnp.where(pos, feat / jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def soft_correspondence(
    feat_x: Float[Array, "nx p"],
    feat_y: Float[Array, "ny p"],
    mass_x: Float[Array, " nx"] | None = None,
    temperature: float = 0.07,
) -> Float[Array, "ny nx"]:
    """Soft point map ``P_yx = softmax_x(<f_y, f_x> / temperature)`` of L2-normalised features (ULRSSM,
    temperature 0.07), dense (n_y, n_x); rows sum to one. Vertices of x with zero ``mass_x`` (padding) get zero
    probability."""
    logits = _l2_normalize(feat_y) @ _l2_normalize(feat_x).T / temperature
    if mass_x is None:
        return jax.nn.softmax(logits, axis=1)
    return jax.nn.softmax(logits, axis=1, where=(mass_x > 0)[None, :])


def coupling_loss(
    C_xy: Float[Array, "k k"],
    C_yx: Float[Array, "k k"] | None,
    feat_x: Float[Array, "nx p"],
    feat_y: Float[Array, "ny p"],
    basis_x: HasSpectrum,
    basis_y: HasSpectrum,
    temperature: float = 0.07,
) -> Array:
    """ULRSSM's coupling of the functional map and the features' soft point map:
    ``||C_xy - Phi_y^T M_y P_yx Phi_x||^2 + ||C_yx - Phi_x^T M_x P_xy Phi_y||^2`` with ``P`` from
    :func:`soft_correspondence` (Cao et al. 2023, ``models/fmnet_model.py``; geomfum's
    ``FmapDescriptorsSupervisionLoss``).

    With both maps and a Python-number ``temperature`` that the dtype allows (float32: about ``>= 0.031``, default 0.07;
    float64: about ``>= 0.0038``), both soft maps come from one exponential of the (n_y, n_x) similarities shifted by
    ``1 / temperature`` and a custom VJP: neither softmax nor its transpose is materialised, forward or backward.
    Otherwise (an array temperature, a smaller one) two :func:`jax.nn.softmax`. The same values to rounding."""
    k = C_xy.shape[1]
    if C_yx is None:
        P_yx = soft_correspondence(feat_x, feat_y, basis_x.mass, temperature)
        return jnp.sum((C_xy - project_features(P_yx @ basis_x.evecs[:, :k], basis_y, C_xy.shape[0])) ** 2)
    ky = C_yx.shape[1]
    feat_x, feat_y = _after_maps(feat_x, feat_y, C_xy, C_yx)
    shift = _fixed_shift(temperature, feat_x.dtype)
    if shift is not None:
        # both soft maps from one exponential of the similarities, never normalised as (n_y, n_x) matrices
        q_y = _l2_normalize(feat_y) / temperature
        O_yx, O_xy = _soft_map_products(q_y, _l2_normalize(feat_x), basis_x.evecs[:, :k], basis_y.evecs[:, :ky],
                                        basis_y.mass > 0, basis_x.mass > 0, shift)
    else:
        # both directions from one similarity matrix (n_y, n_x): P_yx normalises its rows, P_xy = its column
        # softmax^T (the same values as two soft_correspondence calls, at half the GEMMs forward and backward)
        logits = _l2_normalize(feat_y) @ _l2_normalize(feat_x).T / temperature
        P_yx = jax.nn.softmax(logits, axis=1, where=(basis_x.mass > 0)[None, :])
        P_xy_t = jax.nn.softmax(logits, axis=0, where=(basis_y.mass > 0)[:, None])  # (n_y, n_x) = P_xy^T
        O_yx, O_xy = P_yx @ basis_x.evecs[:, :k], P_xy_t.T @ basis_y.evecs[:, :ky]
    out = jnp.sum((C_xy - project_features(O_yx, basis_y, C_xy.shape[0])) ** 2)
    return out + jnp.sum((C_yx - project_features(O_xy, basis_x, k)) ** 2)


def _after_maps(feat_x: Array, feat_y: Array, C_xy: Array, C_yx: Array) -> tuple[Array, Array]:
    """The features, unchanged, but data-dependent on the maps, so that XLA starts the similarity GEMM after the
    map layer's solve instead of beside it.

    On XLA CPU the layer's batched LAPACK call (``getrf``) runs on an intra-op pool thread and waits for its batch
    tasks; started beside the (n_y, n_x) GEMM it kept one of two threads blocked until the GEMM and the exponential
    after it were done (a profile of ``train_step`` on 7207 + 5000 vertices: 345 ms for 60 LUs of 30 x 30, 0.5 ms
    alone). ``f + 0 * c`` is ``f`` bit for bit for finite ``c`` (XLA does not fold a float ``x * 0``); a non-finite
    map makes the loss non-finite either way. The maps' cotangent gains ``0 * sum(features' cotangent)``: zero, but it
    also orders the layer's backward triangular solves after the similarity's backward GEMMs."""
    dep = jnp.zeros((), C_xy.dtype) * (C_xy[0, 0] + C_yx[0, 0])
    return feat_x + dep.astype(feat_x.dtype), feat_y + dep.astype(feat_y.dtype)


#: the fixed shift of :func:`_soft_map_products` keeps every exponential >= exp(-_SHIFT_RANGE * log(1 / tiny))
_SHIFT_RANGE = 0.75


def _fixed_shift(temperature, dtype) -> float | None:
    """``1 / temperature`` when one shift serves both softmaxes of L2-normalised similarities, else ``None``.

    The logits ``<f_y, f_x> / temperature`` of unit vectors lie in ``[-1 / t, 1 / t]``, so ``exp(logit - 1 / t)``
    lies in ``[exp(-2 / t), 1]``: no overflow, and no underflow or subnormal as long as ``2 / t`` stays well inside
    the dtype's exponent range (float32: ``t >= 0.0305``; float64: ``t >= 0.00376``). Shifting by the row or column
    maximum instead (:func:`jax.nn.softmax`) gives the same softmaxes to rounding but a different exponential per
    axis. ``None`` for a traced temperature or one too small for the dtype."""
    if isinstance(temperature, bool) or not isinstance(temperature, int | float) or not temperature > 0:
        return None
    bound = -_SHIFT_RANGE * math.log(float(jnp.finfo(dtype).tiny))
    return 1.0 / temperature if 2.0 / temperature <= bound else None


@functools.partial(jax.custom_vjp, nondiff_argnums=(6,))
def _soft_map_products(q_y, k_x, v_x, v_y, mask_y, mask_x, shift):
    """``(P_yx @ v_x, P_xy @ v_y)`` with ``P_yx`` the row softmax and ``P_xy^T`` the column softmax of the
    similarities ``S = q_y k_x^T`` (n_y, n_x), both from the one array ``E = exp(S - shift)`` (zero where
    ``mask_y`` or ``mask_x`` is False): ``P_yx @ v_x = (E v_x) / (E 1)``, ``P_xy @ v_y = (E^T v_y) / (E^T 1)``.
    Rows of padded vertices are zero. ``shift`` bounds ``S`` from above (:func:`_fixed_shift`)."""
    return _soft_map_products_fwd(q_y, k_x, v_x, v_y, mask_y, mask_x, shift)[0]


def _ones_column(a: Array) -> Array:
    return jnp.concatenate([a, jnp.ones((a.shape[0], 1), a.dtype)], axis=1)


def _soft_map_products_fwd(q_y, k_x, v_x, v_y, mask_y, mask_x, shift):
    s = q_y @ k_x.T
    e = jnp.where(mask_y[:, None] & mask_x[None, :], jnp.exp(s - jnp.asarray(shift, s.dtype)), jnp.zeros((), s.dtype))
    u = e @ _ones_column(v_x)  # (n_y, k_x + 1): E v_x and the row sums
    w = e.T @ _ones_column(v_y)  # (n_x, k_y + 1): E^T v_y and the column sums
    one = jnp.ones((), s.dtype)
    r = jnp.where(u[:, -1] > 0, u[:, -1], one)  # padded rows and columns have zero sums (and zero products)
    c = jnp.where(w[:, -1] > 0, w[:, -1], one)
    o_yx, o_xy = u[:, :-1] / r[:, None], w[:, :-1] / c[:, None]
    return (o_yx, o_xy), (q_y, k_x, v_x, v_y, e, r, c, o_yx, o_xy)


def _soft_map_products_bwd(shift, res, cot):
    """With ``a = g_yx / r``, ``b = rowsum(g_yx * o_yx) / r`` (and ``a'``, ``b'`` of the other direction):
    ``dE[y, x] = a_y . v_x - b_y + a'_x . v_y - b'_x``, one GEMM of rank ``k_x + k_y + 2``; ``dS = E * dE``."""
    q_y, k_x, v_x, v_y, e, r, c, o_yx, o_xy = res
    g_yx, g_xy = cot
    a_y, a_x = g_yx / r[:, None], g_xy / c[:, None]
    b_y = jnp.sum(g_yx * o_yx, axis=1, keepdims=True) / r[:, None]
    b_x = jnp.sum(g_xy * o_xy, axis=1, keepdims=True) / c[:, None]
    left = jnp.concatenate([a_y, -b_y, _ones_column(v_y)], axis=1)  # (n_y, k_x + k_y + 2)
    right = jnp.concatenate([_ones_column(v_x), a_x, -b_x], axis=1)  # (n_x, k_x + k_y + 2)
    ds = e * (left @ right.T)
    return ds @ k_x, ds.T @ q_y, e.T @ a_y, e @ a_x, None, None


_soft_map_products.defvjp(_soft_map_products_fwd, _soft_map_products_bwd)


def ground_truth_fmap(
    p2p_yx: Int[Array, " ny"], basis_x: HasSpectrum, basis_y: HasSpectrum, k: int
) -> Float[Array, "k k"]:
    """The functional map ``C_xy = Phi_y^T M_y Phi_x[p2p_yx]`` (k, k) of a point map (``p2p_yx[j]``: the vertex of
    x matching vertex j of y), as :func:`jaxspectral.p2p_to_fmap` with a diagonal mass."""
    return project_features(basis_x.evecs[p2p_yx, :k], basis_y, k)


def fmap_supervision_loss(C: Float[Array, "k k"], C_gt: Float[Array, "k k"]) -> Array:
    """``||C - C_gt||^2``: supervised training to a ground-truth map (DiffusionNet's functional-correspondence
    experiment; geomfum's ``Fmap_Supervision``)."""
    return jnp.sum((C - C_gt) ** 2)


def soft_geodesic_loss(
    P_yx: Float[Array, "ny nx"], dist_x: Float[Array, "nx nx"], gt_yx: Int[Array, " ny"], mass_y: Array | None = None
) -> Array:
    """Soft geodesic error ``mean_y sum_x P_yx[y, x] dist_x[gt_yx[y], x]`` of a soft point map: the expected
    geodesic distance on x between the predicted and the true match of each vertex of y, differentiable in
    ``P_yx`` (a hard map gives :func:`jaxspectral.geodesic_error` before its area normalisation). ``dist_x``:
    geodesic distances on x (e.g. :func:`jaxspectral.geodesic_distances`); with ``mass_y`` the mean is over
    vertices of positive mass only (padding left out)."""
    per_vertex = jnp.sum(P_yx * dist_x[gt_yx], axis=1)
    if mass_y is None:
        return jnp.mean(per_vertex)
    valid = (mass_y > 0).astype(per_vertex.dtype)
    return jnp.sum(per_vertex * valid) / jnp.sum(valid)


def unsupervised_loss(
    C_xy: Float[Array, "k k"],
    C_yx: Float[Array, "k k"],
    feat_x: Float[Array, "nx p"],
    feat_y: Float[Array, "ny p"],
    basis_x: HasSpectrum,
    basis_y: HasSpectrum,
    *,
    bijectivity: float = ULRSSM_WEIGHTS["bijectivity"],
    orthonormality: float = ULRSSM_WEIGHTS["orthonormality"],
    coupling: float = ULRSSM_WEIGHTS["coupling"],
    laplacian: float = ULRSSM_WEIGHTS["laplacian"],
    temperature: float = 0.07,
) -> tuple[Array, dict[str, Array]]:
    """Weighted sum of the unsupervised terms; defaults are ULRSSM's (:data:`ULRSSM_WEIGHTS`), SURFMNet's are
    :data:`SURFMNET_WEIGHTS`. A weight given as the Python number 0 drops its term.

    Returns
    -------
    total : scalar; terms : dict of the unweighted terms present (``"bijectivity"``, ``"orthonormality"``,
    ``"coupling"``, ``"laplacian"``).
    """
    terms = {}
    if not _is_zero(bijectivity):
        terms["bijectivity"] = (bijectivity, bijectivity_loss(C_xy, C_yx))
    if not _is_zero(orthonormality):
        terms["orthonormality"] = (orthonormality, orthonormality_loss(C_xy, C_yx))
    if not _is_zero(coupling):
        terms["coupling"] = (coupling, coupling_loss(C_xy, C_yx, feat_x, feat_y, basis_x, basis_y, temperature))
    if not _is_zero(laplacian):
        terms["laplacian"] = (laplacian, laplacian_commutativity_loss(C_xy, C_yx, basis_x.evals, basis_y.evals))
    if not terms:
        raise ValueError("every loss weight is 0: nothing to minimise")
    total = sum(w * val for w, val in terms.values())
    return total, {name: val for name, (_, val) in terms.items()}


def _is_zero(w) -> bool:
    return isinstance(w, int | float) and w == 0
