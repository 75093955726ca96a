"""Input features for DiffusionNet: positions (xyz) and spectral descriptors (HKS, WKS) from the operators.

As in diffusion-net's experiments: xyz inputs are centred, optionally scaled by ``1 / sqrt(area)`` and randomly
rotated as augmentation (rotation-sensitive); HKS inputs are ``compute_hks_autoscale``'s 16 unnormalised
heat-kernel signatures at times ``logspace(-2, 0)`` (intrinsic, so rotation invariant); ULRSSM uses 128 WKS.
All helpers are pure functions (``jit``/``vmap``-able) and respect padding through the operators' mass.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from .._descriptors import hks, wks, wks_energies
from ._operators import EIG_EPS, DiffusionOperators

__all__ = ["hks_features", "random_rotation", "wks_features", "xyz_features"]


def random_rotation(key: PRNGKeyArray, dtype=None) -> Float[Array, "3 3"]:
    """A rotation matrix drawn uniformly from SO(3) (normalised Gaussian quaternion; the same distribution as
    diffusion-net's ``random_rotation_matrix``, Arvo 1992, drawn differently)."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    q = jax.random.normal(key, (4,), dtype)
    w, x, y, z = q / jnp.linalg.norm(q)
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ], dtype)


def xyz_features(
    vertices: Float[Array, "n 3"],
    *,
    area: float | Array | None = None,
    mask: Array | None = None,
    key: PRNGKeyArray | None = None,
) -> Float[Array, "n 3"]:
    """Positions as DiffusionNet inputs: centred at their mean, divided by ``sqrt(area)`` when ``area`` is
    given, then (with ``key``) multiplied by a uniform random rotation, ``x @ R`` (the reference's
    ``random_rotate_points`` augmentation, applied after the operators were computed).

    Parameters
    ----------
    vertices : (n, 3) float
    area : float, optional
        Total surface area (e.g. ``mesh.total_area``) for the reference's ``1 / sqrt(area)`` normalisation.
    mask : (n,) bool, optional
        Real vertices of a padded shape (``ops.mask``): the mean is taken over them, padded rows are set to 0.
    key : PRNGKey, optional
        Random rotation augmentation; none without a key.

    Returns
    -------
    (n, 3) float, same dtype. Not rotation invariant: a network on xyz inputs sees the orientation (use
    augmentation, or HKS/WKS inputs).
    """
    v = jnp.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3); got {v.shape}")
    if mask is None:
        x = v - jnp.mean(v, axis=0, keepdims=True)
    else:
        w = mask.astype(v.dtype)[:, None]
        x = (v - jnp.sum(w * v, axis=0, keepdims=True) / jnp.sum(w)) * w
    if area is not None:
        x = x / jnp.sqrt(jnp.asarray(area, v.dtype))
    if key is not None:
        x = x @ random_rotation(key, v.dtype)
    return x


def hks_features(ops: DiffusionOperators, n_times: int = 16, t_min: float = 1e-2, t_max: float = 1.0
                 ) -> Float[Array, "n t"]:
    """Unnormalised HKS at ``logspace(log10 t_min, log10 t_max, n_times)``: diffusion-net's
    ``compute_hks_autoscale(evals, evecs, 16)`` by default, through :func:`jaxspectral.hks`.

    Returns (n, n_times) in the operators' dtype; zero rows at padded vertices.
    """
    times = jnp.logspace(jnp.log10(t_min), jnp.log10(t_max), n_times, dtype=ops.dtype)
    return hks(ops.evals, ops.evecs, times, scaled=False, exact_clusters=False)


def wks_features(ops: DiffusionOperators, n_energies: int = 128, scaled: bool = False) -> Float[Array, "n e"]:
    """WKS with :func:`jaxspectral.wks_energies`' sampling (ULRSSM's 128 WKS inputs), through
    :func:`jaxspectral.wks`.

    The regularised null eigenvalue (the operators solve ``(C + 1e-8 I) phi = lambda M phi``, so ``lambda_0`` is
    about ``1e-8 / mean(mass)`` instead of 0) is recognised (``lambda <= 2e-8 / min(mass)``, a bound of the
    shift) and skipped like a zero eigenvalue. Returns (n, n_energies); zero rows at padded vertices.
    """
    real_mass = jnp.where(ops.mass > 0, ops.mass, jnp.inf)
    evals = jnp.where(ops.evals <= 2 * EIG_EPS / jnp.min(real_mass), 0.0, ops.evals)
    energies, sigma = wks_energies(evals, n_energies)
    return wks(evals, ops.evecs, energies, sigma, scaled=scaled, exact_clusters=False)
