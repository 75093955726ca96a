"""Spectral descriptors and spectral tools as pure functions of eigenpairs.

Every function takes eigenvalues ``evals`` (k,) ascending and M-orthonormal eigenvectors ``evecs`` (n, k) (from
:func:`jaxspectral.eigsh` / :func:`jaxspectral.spectrum`) and is differentiable with ``jax.grad`` through them.
Layout: per-vertex descriptors are (n, t) arrays, one column per time / energy / channel (pyFM's layout).
Zero eigenvalues (one per connected component) are detected relative to the spectrum,
``evals <= 1e-8 * max(evals)``, and masked where a formula divides by or takes the log of them.

References: Sun, Ovsjanikov & Guibas 2009 (HKS); Aubry, Schlickewei & Cremers 2011 (WKS); Bronstein & Kokkinos
2010 (scale-invariant HKS); Rustamov 2007 (GPS); Reuter, Wolter & Peinecke 2006 (Shape-DNA); Coifman & Lafon 2006
(diffusion distance); Levy 2006 (manifold harmonics).

Exact gradients at repeated eigenvalues: ``hks``, ``hks_landmarks``, ``wks``, ``wks_landmarks``, ``heat_kernel``,
``heat_diffusion`` and ``diffusion_distance`` are functions of the kernels ``sum_i f(lambda_i) phi_i phi_i^T``,
smooth in the mesh where eigenvalues repeat (spheres, symmetric shapes) as long as ``k`` ends a cluster. Their
derivative inside a cluster needs ``f'(lambda) phi_i^T W phi_j`` (the Daleckii-Krein divided differences), which
the eigenvalue and eigenvector cotangents of ordinary autodiff cannot carry; these functions have a custom VJP
that sends it to the eigensolver's VJP (:func:`jaxspectral._eigvjp.cluster_coupling_cotangent`), so their gradients
through :func:`jaxspectral.eigsh` are exact on every method. What stays inexact or undefined: quantities that
depend on single eigenpairs inside a cluster (``gps``, ``spectral_embedding``, one eigenvector or eigenvalue at
a crossing: no derivative exists), parameters derived from single eigenvalues of a cluster (``hks_times`` /
``wks_energies`` use ``lambda_max``; pass fixed times / energies when differentiating on symmetric shapes), and
``sihks`` (not covered). ``lowpass`` and ``project`` / ``reconstruct`` of whole clusters need no coupling
(``f = 1``). The coupling cotangent assumes the eigenpairs come from the eigensolver (a loss that treats
``evecs`` as free parameters would see it as an extra term): pass ``exact_clusters=False`` then.
"""

from __future__ import annotations

from functools import partial
from types import ModuleType
from typing import Any, Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._eigvjp import cluster_coupling_cotangent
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


# -- exact in-cluster gradients (module docstring) ----------------------------------------------------------------


@partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _cluster_exact(value_fn, coupling_fn, evals, evecs, args):
    return value_fn(evals, evecs, *args)


def _cluster_exact_fwd(value_fn, coupling_fn, evals, evecs, args):
    out, vjp = jax.vjp(lambda w, u, a: value_fn(w, u, *a), evals, evecs, args)
    return out, (evals, evecs, args, vjp)


def _cluster_exact_bwd(value_fn, coupling_fn, res, out_bar):
    evals, evecs, args, vjp = res
    w_bar, u_bar, a_bar = vjp(out_bar)
    D = coupling_fn(evals, evecs, out_bar, *args)
    return w_bar, u_bar + cluster_coupling_cotangent(evals, evecs, D), a_bar


_cluster_exact.defvjp(_cluster_exact_fwd, _cluster_exact_bwd)


def _with_coupling(exact: bool, value_fn, coupling_fn, evals, evecs, *args):
    """``value_fn(evals, evecs, *args)``, with the in-cluster coupling term in its VJP when ``exact``."""
    if not exact:
        return value_fn(evals, evecs, *args)
    return _cluster_exact(value_fn, coupling_fn, evals, evecs, args)


def _elementwise_derivative(fn, evals: Array, *params) -> tuple[Array, Array]:
    """``c = fn(evals, *params)`` and ``dc = d c / d lambda`` for coefficients that depend on each eigenvalue
    alone (one forward-mode pass with a tangent of ones)."""
    return jax.jvp(lambda w: fn(w, *params), (evals,), (jnp.ones_like(evals),))


def _sym(A: Array) -> Array:
    return 0.5 * (A + A.T)


def _signature_value(coef_fn, scaled, evals, evecs, *params):
    return _signature(evecs, coef_fn(evals, *params), scaled)


def _signature_coupling(coef_fn, scaled, evals, evecs, y_bar, *params):
    """``D_ij = sum_{x,t} y_bar[x, t] s_t c'_t(lambda) phi_i(x) phi_j(x)`` for ``y = (phi^2 @ c.T) * s``."""
    c, dc = _elementwise_derivative(coef_fn, evals, *params)  # (T, k)
    W = (y_bar * _scale(c, scaled)[None, :]) @ dc  # (n, k)
    return _sym((evecs * W).T @ evecs)


def _landmark_value(coef_fn, scaled, evals, evecs, landmarks, *params):
    return _landmark_signature(evecs, landmarks, coef_fn(evals, *params), scaled)


def _landmark_coupling(coef_fn, scaled, evals, evecs, y_bar, landmarks, *params):
    """``y[x, j T + t] = sum_i s_t c_ti phi_i(l_j) phi_i(x)``: the kernels ``K_t`` at (landmark, vertex) pairs."""
    c, dc = _elementwise_derivative(coef_fn, evals, *params)  # (T, k)
    dc = dc * _scale(c, scaled)[:, None]
    n, p = evecs.shape[0], landmarks.shape[0]
    Wt = y_bar.reshape(n, p, -1) @ dc  # (n, p, k): sum_t y_bar[x, p, t] dc[t, i]
    U = jnp.sum(Wt * evecs[landmarks][None, :, :], axis=1)  # (n, k): sum_p Wt[x, p, i] phi_i(l_p)
    return _sym(U.T @ evecs)


@partial(jax.jit, static_argnames=("scaled", "exact_clusters"))
def hks(
    evals: Float[Array, " k"], evecs: Float[Array, "n k"], times: Float[Array, " t"], scaled: bool = False,
    exact_clusters: bool = True,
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
    exact_clusters : bool
        Exact gradients at repeated eigenvalues through the eigensolver's VJP (module docstring); False for
        plain autodiff (e.g. when ``evecs`` are free parameters, not eigensolver output).

    Returns
    -------
    (n, t) array; equals ``pyFM.signatures.HKS_functions.HKS(evals, evecs, times, scaled)``.
    """
    return _with_coupling(exact_clusters, partial(_signature_value, _hks_coefs, scaled),
                          partial(_signature_coupling, _hks_coefs, scaled), evals, evecs, jnp.asarray(times))


@partial(jax.jit, static_argnames=("scaled", "exact_clusters"))
def hks_landmarks(
    evals: Float[Array, " k"],
    evecs: Float[Array, "n k"],
    landmarks: Int[Array, " p"],
    times: Float[Array, " t"],
    scaled: bool = False,
    exact_clusters: bool = True,
) -> Float[Array, "n pt"]:
    """Heat kernel map from landmarks: column ``j * t + s`` is ``k_{t_s}(landmark_j, .)``.

    ``k_t(y, x) = sum_i exp(-t lambda_i) phi_i(y) phi_i(x)``; the column order matches pyFM's ``lm_HKS``.

    Returns
    -------
    (n, p * t) array.
    """
    return _with_coupling(exact_clusters, partial(_landmark_value, _hks_coefs, scaled),
                          partial(_landmark_coupling, _hks_coefs, scaled), evals, evecs, jnp.asarray(landmarks),
                          jnp.asarray(times))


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


@partial(jax.jit, static_argnames=("scaled", "exact_clusters"))
def wks(
    evals: Float[Array, " k"],
    evecs: Float[Array, "n k"],
    energies: Float[Array, " e"],
    sigma: float | Array,
    scaled: bool = False,
    exact_clusters: bool = True,
) -> Float[Array, "n e"]:
    """Wave kernel signature ``WKS(x, e) = sum_i exp(-(e - log lambda_i)^2 / (2 sigma^2)) phi_i(x)^2``.

    Zero eigenvalues are skipped. ``scaled`` divides each column by the sum of its coefficients. Equals
    ``pyFM.signatures.WKS_functions.WKS(evals, evecs, energies, sigma, scaled)``.

    Returns
    -------
    (n, e) array.
    """
    sigma = jnp.asarray(sigma, evals.dtype)
    return _with_coupling(exact_clusters, partial(_signature_value, _wks_coefs, scaled),
                          partial(_signature_coupling, _wks_coefs, scaled), evals, evecs, jnp.asarray(energies), sigma)


@partial(jax.jit, static_argnames=("scaled", "exact_clusters"))
def wks_landmarks(
    evals: Float[Array, " k"],
    evecs: Float[Array, "n k"],
    landmarks: Int[Array, " p"],
    energies: Float[Array, " e"],
    sigma: float | Array,
    scaled: bool = False,
    exact_clusters: bool = True,
) -> Float[Array, "n pe"]:
    """Wave kernel map from landmarks, column ``j * e + s`` for landmark j and energy s (pyFM's ``lm_WKS``)."""
    sigma = jnp.asarray(sigma, evals.dtype)
    return _with_coupling(exact_clusters, partial(_landmark_value, _wks_coefs, scaled),
                          partial(_landmark_coupling, _wks_coefs, scaled), evals, evecs, jnp.asarray(landmarks),
                          jnp.asarray(energies), sigma)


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


def _heat_coefs(evals: Array, t: Array) -> Array:
    return jnp.exp(-t * evals)


def _heat_kernel_value(evals, evecs, t, sources):
    return (evecs[sources] * _heat_coefs(evals, t)[None, :]) @ evecs.T


def _heat_kernel_coupling(evals, evecs, y_bar, t, sources):
    _, dc = _elementwise_derivative(_heat_coefs, evals, t)
    return dc[:, None] * _sym(evecs[sources].T @ (y_bar @ evecs))


@partial(jax.jit, static_argnames=("exact_clusters",))
def heat_kernel(
    evals: Float[Array, " k"], evecs: Float[Array, "n k"], t: float | Array, sources: Int[Array, " p"],
    exact_clusters: bool = True,
) -> Float[Array, "p n"]:
    """Rows ``k_t(source, x) = sum_i exp(-t lambda_i) phi_i(source) phi_i(x)`` of the heat kernel, (p, n).

    The kernel of ``exp(-t Delta)`` with respect to the area measure (``heat_diffusion`` of a unit mass at a
    vertex divided by its mass). ``exact_clusters``: as :func:`hks`.
    """
    t = jnp.asarray(t, evals.dtype)
    return _with_coupling(exact_clusters, _heat_kernel_value, _heat_kernel_coupling, evals, evecs, t,
                          jnp.asarray(sources))


def _heat_diffusion_value(evals, evecs, f, mass, t):
    c = project(f, evecs, mass)
    w = _heat_coefs(evals, t).reshape((-1,) + (1,) * (c.ndim - 1))
    return reconstruct(c * w, evecs)


def _heat_diffusion_coupling(evals, evecs, y_bar, f, mass, t):
    _, dc = _elementwise_derivative(_heat_coefs, evals, t)
    n = evecs.shape[0]
    a = evecs.T @ y_bar.reshape(n, -1)  # (k, m)
    b = evecs.T @ (mass @ f).reshape(n, -1)  # (k, m)
    return dc[:, None] * _sym(a @ b.T)


@partial(jax.jit, static_argnames=("exact_clusters",))
def heat_diffusion(
    f: Float[Array, "n ..."], evals: Float[Array, " k"], evecs: Float[Array, "n k"], mass: SymmetricSparse, t,
    exact_clusters: bool = True,
) -> Float[Array, "n ..."]:
    """Diffuse ``f`` for time ``t`` in the truncated basis: ``Phi exp(-t Lambda) Phi^T M f``. ``exact_clusters``:
    as :func:`hks`."""
    t = jnp.asarray(t, evals.dtype)
    return _with_coupling(exact_clusters, _heat_diffusion_value, _heat_diffusion_coupling, evals, evecs, f, mass,
                          t)


def _diffusion_d2(evals, evecs, t, sources):
    emb = evecs * _heat_coefs(evals, t)[None, :]
    return jnp.sum((emb[sources][:, None, :] - emb[None, :, :]) ** 2, axis=-1)


def _off_source(d2, sources):
    """Where the distance is positive and the vertex is not the source itself: ``d2(s, s)`` is zero in exact
    arithmetic, but a compiled program may gather ``emb[s]`` and round it differently from the row it subtracts,
    leaving ~1e-17 there, whose ``1 / sqrt`` would swamp the gradient."""
    same = sources[:, None] == jnp.arange(d2.shape[1])[None, :]
    return (d2 > 0) & ~same


def _diffusion_distance_value(evals, evecs, t, sources):
    d2 = _diffusion_d2(evals, evecs, t, sources)
    pos = _off_source(d2, sources)
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, 1.0)), 0.0)


def _diffusion_distance_coupling(evals, evecs, y_bar, t, sources):
    """``d2(s, x) = K(s, s) + K(x, x) - 2 K(s, x)`` with ``K = sum_i exp(-2 t lambda_i) phi_i phi_i^T``."""
    _, dc = _elementwise_derivative(_heat_coefs, evals, 2.0 * t)
    d2 = _diffusion_d2(evals, evecs, t, sources)
    pos = _off_source(d2, sources)
    g = jnp.where(pos, y_bar / (2.0 * jnp.sqrt(jnp.where(pos, d2, 1.0))), 0.0)  # d loss / d d2, (p, n)
    A = evecs[sources]
    cross = A.T @ (g @ evecs)
    H = (A * jnp.sum(g, axis=1)[:, None]).T @ A + (evecs * jnp.sum(g, axis=0)[:, None]).T @ evecs - cross - cross.T
    return dc[:, None] * _sym(H)


@partial(jax.jit, static_argnames=("exact_clusters",))
def diffusion_distance(
    evals: Float[Array, " k"], evecs: Float[Array, "n k"], t: float | Array, sources: Int[Array, " p"],
    exact_clusters: bool = True,
) -> Float[Array, "p n"]:
    """Diffusion distance (Coifman & Lafon) ``D_t(s, x) = sqrt(sum_i exp(-2 t lambda_i) (phi_i(s) - phi_i(x))^2)``
    from each source to every vertex, (p, n). Zero at the source (finite gradients via a safe sqrt).
    ``exact_clusters``: as :func:`hks`."""
    t = jnp.asarray(t, evals.dtype)
    return _with_coupling(exact_clusters, _diffusion_distance_value, _diffusion_distance_coupling, evals, evecs,
                          t, jnp.asarray(sources))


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
