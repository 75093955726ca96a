"""Spectral descriptors and spectral tools as pure functions of eigenpairs.

Every function takes eigenvalues ``evals`` (k,) ascending and M-orthonormal eigenvectors ``evecs`` (n, k) (from
:func:`jaxspectral.eigsh` / :func:`jaxspectral.spectrum`) and is differentiable with ``jax.grad`` through them.
Layout: per-vertex descriptors are (n, t) arrays, one column per time / energy / channel (pyFM's layout).
Zero eigenvalues (one per connected component) are detected relative to the spectrum,
``evals <= 1e-8 * max(evals)``, and masked where a formula divides by or takes the log of them.

References: Sun, Ovsjanikov & Guibas 2009 (HKS); Aubry, Schlickewei & Cremers 2011 (WKS); Bronstein & Kokkinos
2010 (scale-invariant HKS); Rustamov 2007 (GPS); Reuter, Wolter & Peinecke 2006 (Shape-DNA); Coifman & Lafon 2006
(diffusion distance); Levy 2006 (manifold harmonics).
"""

from __future__ import annotations

from functools import partial
from types import ModuleType
from typing import Any, Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._sparse import SymmetricSparse

__all__ = [
    "nonzero_mask",
    "hks_times",
    "hks",
    "hks_landmarks",
    "sihks",
    "wks_energies",
    "wks",
    "wks_landmarks",
    "gps",
    "shape_dna",
    "heat_kernel",
    "heat_diffusion",
    "diffusion_distance",
    "spectral_embedding",
    "fiedler_vector",
    "fiedler_segmentation",
    "project",
    "reconstruct",
    "lowpass",
    "normalize_descriptors",
    "subsample_columns",
]

def _zero_rtol(dtype) -> float:
    """``1e-8`` in float64, ``1e3 eps`` (1.2e-4) in float32: a float32 Laplacian's rows do not sum to zero exactly,
    so its zero eigenvalue is ~``eps32 * lambda_max`` (measured 5.3e-5 with ``lambda_max`` = 670 on a unit-area mesh,
    8e-8 relative: above the float64 threshold)."""
    return max(1e-8, 1e3 * float(jnp.finfo(dtype).eps))


def nonzero_mask(evals: Float[Array, " k"], xp: ModuleType = jnp) -> Array:
    """Boolean (k,) mask of the eigenvalues above ``rtol * max(evals)``: not a nullspace eigenvalue. ``rtol`` is
    ``1e-8`` in float64 and ``1.2e-4`` in float32 (round-off of the zero eigenvalue). ``xp``: ``jax.numpy``
    (default) or ``numpy``, as for the private helpers here (NumPy engine of :func:`jaxspectral.match`)."""
    return evals > _zero_rtol(evals.dtype) * xp.max(evals)


def _first_nonzero(evals: Array, xp: ModuleType = jnp) -> Array:
    """The smallest eigenvalue above the zero threshold (``lambda_1`` of a connected mesh)."""
    return xp.min(xp.where(nonzero_mask(evals, xp), evals, xp.inf))


# -- heat kernel signature ---------------------------------------------------------------------------------------


@partial(jax.jit, static_argnames=("n_times",))
def hks_times(evals: Float[Array, " k"], n_times: int = 100) -> Float[Array, " t"]:
    """Sun et al.'s time sampling: ``n_times`` log-spaced times from ``4 ln 10 / lambda_max`` to
    ``4 ln 10 / lambda_1`` (``lambda_1`` the first non-zero eigenvalue), as pyFM's ``auto_HKS``."""
    return _hks_times(evals, n_times)


def _hks_times(evals: Array, n_times: int, xp: ModuleType = jnp) -> Array:
    lo = 4.0 * xp.log(10.0) / xp.max(evals)
    hi = 4.0 * xp.log(10.0) / _first_nonzero(evals, xp)
    return xp.geomspace(lo, hi, n_times)


def _scale(coefs: Array, scaled: bool, xp: ModuleType = jnp) -> Array:
    return 1.0 / xp.sum(coefs, axis=1) if scaled else xp.ones(coefs.shape[0], coefs.dtype)


def _hks_coefs(evals: Array, times: Array, xp: ModuleType = jnp) -> Array:
    return xp.exp(-times[:, None] * evals[None, :])  # (t, k)


def _signature(evecs: Array, coefs: Array, scaled: bool, xp: ModuleType = jnp) -> Array:
    """``sum_i coefs[s, i] phi_i(x)^2`` (n, s), columns divided by their coefficient sums if ``scaled``."""
    return (evecs**2 @ coefs.T) * _scale(coefs, scaled, xp)[None, :]


def _landmark_signature(evecs: Array, landmarks: Array, coefs: Array, scaled: bool, xp: ModuleType = jnp) -> Array:
    """Column ``j * s + t`` is ``sum_i coefs[t, i] phi_i(landmark_j) phi_i(x)``, shape (n, p * s)."""
    coefs = coefs * _scale(coefs, scaled, xp)[:, None]
    weighted = evecs[landmarks][:, None, :] * coefs[None, :, :]  # (p, s, k)
    return evecs @ weighted.reshape(-1, evecs.shape[1]).T  # one matrix product (NumPy's einsum would not use BLAS)


def _signature_set(kind: str, evals: Array, evecs: Array, landmarks: Array | None, n_samples: int, step: int,
                   xp: ModuleType = jnp) -> Array:
    """:func:`jaxspectral.match`'s descriptors before normalisation: the scaled WKS (``kind="wks"``, ``n_samples``
    energies) or HKS (``"hks"``, times) of every vertex, then the same from each landmark, every ``step``-th
    column, shape (n, ceil((1 + p) n_samples / step))."""
    if kind == "wks":
        energies, sigma = _wks_energies(evals, n_samples, xp)
        coefs = _wks_coefs(evals, energies, sigma, xp)
    elif kind == "hks":
        coefs = _hks_coefs(evals, _hks_times(evals, n_samples, xp), xp)
    else:
        raise ValueError(f"unknown descriptor {kind!r}; expected 'wks' or 'hks'")
    d = [_signature(evecs, coefs, True, xp)]
    if landmarks is not None:
        d.append(_landmark_signature(evecs, landmarks, coefs, True, xp))
    return xp.concatenate(d, axis=1)[:, ::step]


@partial(jax.jit, static_argnames=("scaled",))
def hks(
    evals: Float[Array, " k"], evecs: Float[Array, "n k"], times: Float[Array, " t"], scaled: bool = False
) -> Float[Array, "n t"]:
    """Heat kernel signature ``HKS(x, t) = sum_i exp(-t lambda_i) phi_i(x)^2``.

    Parameters
    ----------
    evals : (k,), evecs : (n, k)
        Eigenpairs (M-orthonormal), e.g. from :func:`jaxspectral.spectrum`.
    times : (t,)
        Diffusion times (e.g. :func:`hks_times`).
    scaled : bool
        Divide each column by ``sum_i exp(-t lambda_i)`` (the scaled HKS of pyFM / Sun et al.).

    Returns
    -------
    (n, t) array; equals ``pyFM.signatures.HKS_functions.HKS(evals, evecs, times, scaled)``.
    """
    return _signature(evecs, _hks_coefs(evals, times), scaled)


@partial(jax.jit, static_argnames=("scaled",))
def hks_landmarks(
    evals: Float[Array, " k"],
    evecs: Float[Array, "n k"],
    landmarks: Int[Array, " p"],
    times: Float[Array, " t"],
    scaled: bool = False,
) -> Float[Array, "n pt"]:
    """Heat kernel map from landmarks: column ``j * t + s`` is ``k_{t_s}(landmark_j, .)``.

    ``k_t(y, x) = sum_i exp(-t lambda_i) phi_i(y) phi_i(x)``; the column order matches pyFM's ``lm_HKS``.

    Returns
    -------
    (n, p * t) array.
    """
    return _landmark_signature(evecs, landmarks, _hks_coefs(evals, times), scaled)


@partial(jax.jit, static_argnames=("n_tau", "n_freq"))
def sihks(
    evals: Float[Array, " k"],
    evecs: Float[Array, "n k"],
    n_tau: int = 256,
    n_freq: int = 16,
    step: float = 1.0 / 16.0,
) -> Float[Array, "n f"]:
    """Scale-invariant HKS (Bronstein & Kokkinos 2010).

    Samples ``h(tau) = HKS(x, 2^tau)`` on ``n_tau`` log2-times with spacing ``step`` starting at
    ``tau_0 = log2(0.1 / lambda_max)`` (16 octaves by default, covering the decay of every term), takes the
    derivative of ``log h`` in ``tau`` (analytically) and returns the magnitudes of its first ``n_freq``
    discrete Fourier coefficients. Scaling the shape by ``s`` shifts ``tau`` by ``2 log2 s`` and multiplies
    ``h`` by ``s^-2``; the derivative of the log removes the factor, and since the window start moves with
    ``lambda_max`` the sampled signal is the same: the descriptor is scale invariant up to round-off.

    Returns
    -------
    (n, n_freq) array.
    """
    tau = jnp.log2(0.1 / jnp.max(evals)) + step * jnp.arange(n_tau, dtype=evals.dtype)
    t = 2.0**tau
    coefs = _hks_coefs(evals, t)  # (T, k)
    sq = evecs**2
    h = sq @ coefs.T  # (n, T)
    dh = -(sq * evals[None, :]) @ coefs.T * (t * jnp.log(2.0))[None, :]  # d h / d tau
    dlog = dh / h
    return jnp.abs(jnp.fft.rfft(dlog, axis=1))[:, :n_freq]


# -- wave kernel signature --------------------------------------------------------------------------------------


@partial(jax.jit, static_argnames=("n_energies",))
def wks_energies(evals: Float[Array, " k"], n_energies: int = 100) -> tuple[Float[Array, " e"], Array]:
    """Aubry et al.'s energy sampling, as pyFM's ``auto_WKS``: ``sigma = 7 (e_max - e_min) / n_energies`` with
    ``e_min = log lambda_1``, ``e_max = log lambda_max``; energies ``linspace(e_min + 2 sigma, e_max - 2 sigma)``.

    Returns
    -------
    energies : (e,), sigma : scalar.
    """
    return _wks_energies(evals, n_energies)


def _wks_energies(evals: Array, n_energies: int, xp: ModuleType = jnp) -> tuple[Array, Array]:
    e_min = xp.log(_first_nonzero(evals, xp))
    e_max = xp.log(xp.max(evals))
    sigma = 7.0 * (e_max - e_min) / n_energies
    return xp.linspace(e_min + 2 * sigma, e_max - 2 * sigma, n_energies), sigma


def _wks_coefs(evals: Array, energies: Array, sigma, xp: ModuleType = jnp) -> Array:
    keep = nonzero_mask(evals, xp)
    loglam = xp.log(xp.where(keep, xp.abs(evals), 1.0))
    c = xp.exp(-((energies[:, None] - loglam[None, :]) ** 2) / (2.0 * sigma**2))  # (e, k)
    return xp.where(keep[None, :], c, 0.0)


@partial(jax.jit, static_argnames=("scaled",))
def wks(
    evals: Float[Array, " k"],
    evecs: Float[Array, "n k"],
    energies: Float[Array, " e"],
    sigma: float | Array,
    scaled: bool = False,
) -> Float[Array, "n e"]:
    """Wave kernel signature ``WKS(x, e) = sum_i exp(-(e - log lambda_i)^2 / (2 sigma^2)) phi_i(x)^2``.

    Zero eigenvalues are skipped. ``scaled`` divides each column by the sum of its coefficients. Equals
    ``pyFM.signatures.WKS_functions.WKS(evals, evecs, energies, sigma, scaled)``.

    Returns
    -------
    (n, e) array.
    """
    return _signature(evecs, _wks_coefs(evals, energies, sigma), scaled)


@partial(jax.jit, static_argnames=("scaled",))
def wks_landmarks(
    evals: Float[Array, " k"],
    evecs: Float[Array, "n k"],
    landmarks: Int[Array, " p"],
    energies: Float[Array, " e"],
    sigma: float | Array,
    scaled: bool = False,
) -> Float[Array, "n pe"]:
    """Wave kernel map from landmarks, column ``j * e + s`` for landmark j and energy s (pyFM's ``lm_WKS``)."""
    return _landmark_signature(evecs, landmarks, _wks_coefs(evals, energies, sigma), scaled)


# -- other spectral quantities ----------------------------------------------------------------------------------


@jax.jit
def gps(evals: Float[Array, " k"], evecs: Float[Array, "n k"]) -> Float[Array, "n k"]:
    """Global point signature (Rustamov 2007): ``phi_i(x) / sqrt(lambda_i)``; zero-eigenvalue columns are 0.

    With M-orthonormal eigenvectors it is invariant to uniform scaling of the shape.
    """
    keep = nonzero_mask(evals)
    inv = jnp.where(keep, 1.0 / jnp.sqrt(jnp.where(keep, evals, 1.0)), 0.0)
    return evecs * inv[None, :]


@partial(jax.jit, static_argnames=("normalize",))
def shape_dna(evals: Float[Array, " k"], area: float | Array | None = None, normalize: bool = True) -> Array:
    """Shape-DNA (Reuter et al. 2006): the eigenvalue sequence, times ``area`` when ``normalize`` (scale invariant:
    ``lambda`` scales as ``1 / s^2`` and area as ``s^2``). Weyl's law: ``lambda_j * area ~ 4 pi j``."""
    if not normalize:
        return evals
    if area is None:
        raise ValueError("shape_dna(normalize=True) needs the surface area (mesh.total_area)")
    return evals * area


@jax.jit
def heat_kernel(
    evals: Float[Array, " k"], evecs: Float[Array, "n k"], t: float | Array, sources: Int[Array, " p"]
) -> Float[Array, "p n"]:
    """Rows ``k_t(source, x) = sum_i exp(-t lambda_i) phi_i(source) phi_i(x)`` of the heat kernel, (p, n).

    The kernel of ``exp(-t Delta)`` with respect to the area measure (``heat_diffusion`` of a unit mass at a
    vertex divided by its mass).
    """
    return (evecs[sources] * jnp.exp(-t * evals)[None, :]) @ evecs.T


@jax.jit
def heat_diffusion(
    f: Float[Array, "n ..."], evals: Float[Array, " k"], evecs: Float[Array, "n k"], mass: SymmetricSparse, t
) -> Float[Array, "n ..."]:
    """Diffuse ``f`` for time ``t`` in the truncated basis: ``Phi exp(-t Lambda) Phi^T M f``."""
    c = project(f, evecs, mass)
    w = jnp.exp(-t * evals).reshape((-1,) + (1,) * (c.ndim - 1))
    return reconstruct(c * w, evecs)


@jax.jit
def diffusion_distance(
    evals: Float[Array, " k"], evecs: Float[Array, "n k"], t: float | Array, sources: Int[Array, " p"]
) -> Float[Array, "p n"]:
    """Diffusion distance (Coifman & Lafon) ``D_t(s, x) = sqrt(sum_i exp(-2 t lambda_i) (phi_i(s) - phi_i(x))^2)``
    from each source to every vertex, (p, n). Zero at the source (finite gradients via a safe sqrt)."""
    w = jnp.exp(-t * evals)
    emb = evecs * w[None, :]
    d2 = jnp.sum((emb[sources][:, None, :] - emb[None, :, :]) ** 2, axis=-1)
    pos = d2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, 1.0)), 0.0)


@partial(jax.jit, static_argnames=("scaling",))
def spectral_embedding(
    evals: Float[Array, " k"],
    evecs: Float[Array, "n k"],
    scaling: Literal["none", "gps", "heat"] = "none",
    t: float | Array = 1.0,
) -> Float[Array, "n k"]:
    """Per-vertex spectral coordinates, nullspace columns set to 0: ``phi`` (``"none"``),
    ``phi / sqrt(lambda)`` (``"gps"``) or ``exp(-t lambda) phi`` (``"heat"``, the diffusion map)."""
    keep = nonzero_mask(evals)
    if scaling == "none":
        w = keep.astype(evecs.dtype)
    elif scaling == "gps":
        return gps(evals, evecs)
    elif scaling == "heat":
        w = jnp.where(keep, jnp.exp(-t * evals), 0.0)
    else:
        raise ValueError(f"unknown scaling {scaling!r}; expected 'none', 'gps' or 'heat'")
    return evecs * w[None, :]


@jax.jit
def fiedler_vector(evals: Float[Array, " k"], evecs: Float[Array, "n k"]) -> Float[Array, " n"]:
    """The eigenvector of the first non-zero eigenvalue (on a connected mesh ``evecs[:, 1]``), shape (n,)."""
    idx = jnp.argmax(nonzero_mask(evals))
    return evecs[:, idx]


@partial(jax.jit, static_argnames=("threshold",))
def fiedler_segmentation(
    evals: Float[Array, " k"],
    evecs: Float[Array, "n k"],
    mass: SymmetricSparse | None = None,
    threshold: Literal["zero", "median"] = "zero",
) -> Int[Array, " n"]:
    """Two-way segmentation by the sign of the Fiedler vector, labels 0/1 (n,).

    ``"zero"`` cuts at 0 (the vector is M-orthogonal to constants, so both sides have mass); ``"median"`` cuts at
    the mass-weighted median (two halves of equal area; needs ``mass``).
    """
    f = fiedler_vector(evals, evecs)
    if threshold == "zero":
        cut = 0.0
    elif threshold == "median":
        if mass is None:
            raise ValueError("threshold='median' needs the mass matrix")
        w = mass @ jnp.ones_like(f)
        order = jnp.argsort(f)
        cum = jnp.cumsum(w[order])
        cut = f[order][jnp.searchsorted(cum, 0.5 * cum[-1])]
    else:
        raise ValueError(f"unknown threshold {threshold!r}; expected 'zero' or 'median'")
    return (f > cut).astype(jnp.int32)


# -- projection and synthesis -----------------------------------------------------------------------------------


@jax.jit
def project(f: Float[Array, "n ..."], evecs: Float[Array, "n k"], mass: SymmetricSparse) -> Float[Array, "k ..."]:
    """Spectral coefficients ``Phi^T M f`` of per-vertex functions ``f`` (n,) or (n, c)."""
    return evecs.T @ (mass @ f)


@jax.jit
def reconstruct(coeffs: Float[Array, "k ..."], evecs: Float[Array, "n k"]) -> Float[Array, "n ..."]:
    """Synthesis ``Phi c`` from spectral coefficients (k,) or (k, c)."""
    return evecs @ coeffs


@partial(jax.jit, static_argnames=("k",))
def lowpass(f: Float[Array, "n ..."], evecs: Float[Array, "n K"], mass: SymmetricSparse, k: int) -> Array:
    """Keep the first ``k`` frequencies of ``f``: ``Phi_k Phi_k^T M f`` (Levy 2006 reconstruction when ``f`` is
    the vertex coordinates (n, 3))."""
    basis = evecs[:, :k]
    return reconstruct(project(f, basis, mass), basis)


# -- post-processing --------------------------------------------------------------------------------------------


@partial(jax.jit, static_argnames=("method",))
def normalize_descriptors(
    descr: Float[Array, "n t"],
    mass: SymmetricSparse | None = None,
    method: Literal["l2_mass", "l2", "zscore", "max"] = "l2_mass",
) -> Float[Array, "n t"]:
    """Normalise every descriptor column.

    ``"l2_mass"`` (default, as pyFM): unit ``M``-norm, ``d / sqrt(d^T M d)`` (needs ``mass``); ``"l2"``: unit
    Euclidean norm; ``"zscore"``: zero mean, unit standard deviation over vertices; ``"max"``: divide by the
    largest absolute value. Columns that are identically 0 stay 0.
    """
    if method == "l2_mass":
        if mass is None:
            raise ValueError("method='l2_mass' needs the mass matrix")
        return _unit_mass_norm(descr, mass)
    elif method == "l2":
        nrm2 = jnp.sum(descr * descr, axis=0)
    elif method == "zscore":
        centred = descr - jnp.mean(descr, axis=0, keepdims=True)
        nrm2 = jnp.mean(centred**2, axis=0)
        descr = centred
    elif method == "max":
        m = jnp.max(jnp.abs(descr), axis=0)
        return descr / jnp.where(m > 0, m, 1.0)[None, :]
    else:
        raise ValueError(f"unknown method {method!r}; expected 'l2_mass', 'l2', 'zscore' or 'max'")
    return _divide_by_norm(descr, nrm2)


def _divide_by_norm(descr: Array, nrm2: Array, xp: ModuleType = jnp) -> Array:
    ok = nrm2 > 0
    return descr / xp.where(ok, xp.sqrt(xp.where(ok, nrm2, 1.0)), 1.0)[None, :]


def _unit_mass_norm(descr: Array, mass: Any, xp: ModuleType = jnp) -> Array:
    """Columns scaled to unit ``mass``-norm (zero columns stay 0); ``mass`` a SymmetricSparse or a SciPy matrix."""
    return _divide_by_norm(descr, xp.sum(descr * (mass @ descr), axis=0), xp)


def subsample_columns(descr: Float[Array, "n t"], step: int = 1, n: int | None = None) -> Float[Array, "n s"]:
    """Keep every ``step``-th column (pyFM's ``subsample_step``), or ``n`` evenly spaced columns when ``n`` is
    given (first and last included)."""
    t = descr.shape[1]
    if n is not None:
        if not 1 <= n <= t:
            raise ValueError(f"n must be in 1..{t}, got {n}")
        idx = [round(i * (t - 1) / max(n - 1, 1)) for i in range(n)]
        return descr[:, jnp.asarray(idx)]
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    return descr[:, ::step]
