"""Exact gradients of spectral functions at repeated eigenvalues (Daleckii-Krein): HKS, WKS, heat kernels, heat
diffusion and diffusion distances through every eigensolver, against central differences on symmetric shapes
(icosphere: multiplicities 1, 3, 5, 4 + 3; capsule: pairs) and a generic one (ellipsoid: simple spectrum)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxspectral as js

METHODS = ("dense", "shift_invert", "lobpcg")
SOURCES = jnp.array([0, 17, 100])


def _mesh(name):
    return {"icosphere": (js.shapes.icosphere(3), 16), "capsule": (js.shapes.capsule(16, height=1.5), 12),
            "ellipsoid": (js.shapes.ellipsoid(2), 12)}[name]


def _terms(mesh, exact=True):
    """Each descriptor as a scalar loss of (evals, evecs), with fixed times / energies (hks_times and
    wks_energies use lambda_max, not differentiable inside a cluster) and random positive weights."""
    w = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, size=mesh.n_vertices))
    src = SOURCES % mesh.n_vertices
    t, e = jnp.array([0.1, 0.5]), jnp.linspace(0.5, 2.5, 5)
    return {
        "hks": lambda ev, U, M: jnp.sum(js.hks(ev, U, t, exact_clusters=exact) * w[:, None]),
        "hks_scaled": lambda ev, U, M: jnp.sum(js.hks(ev, U, t, scaled=True, exact_clusters=exact) * w[:, None]),
        "wks": lambda ev, U, M: jnp.sum(js.wks(ev, U, e, 0.4, exact_clusters=exact) * w[:, None]),
        "heat_kernel": lambda ev, U, M: jnp.sum(js.heat_kernel(ev, U, 0.2, src, exact_clusters=exact) * w[None, :]),
        "hks_landmarks": lambda ev, U, M: jnp.sum(js.hks_landmarks(ev, U, src, t, exact_clusters=exact) ** 2),
        "diffusion_distance": lambda ev, U, M: jnp.sum(
            js.diffusion_distance(ev, U, 0.2, src, exact_clusters=exact) * w[None, :]),
        "heat_diffusion": lambda ev, U, M: jnp.sum(js.heat_diffusion(w, ev, U, M, 0.3, exact_clusters=exact) ** 2),
    }


def _loss(mesh, k, method, term):
    def loss(v):
        C, M = js.laplacian(mesh.replace(vertices=v))
        ev, U = js.eigsh(C, M, k, method=method)
        return term(ev, U, M)

    return loss


def _directional(loss, v, seed, h):
    d = jnp.asarray(np.random.default_rng(seed).standard_normal(v.shape))
    return d, float((loss(v + h * d) - loss(v - h * d)) / (2 * h))


# central differences from the shift-invert forward (ARPACK to machine precision): LOBPCG's forward, converged to
# 1e-9, is too noisy for a 1e-6 difference quotient, while its gradient equals the others' (measured 7e-10)
H = 1e-6  # the icosphere's l = 3 eigenvalue splits 4 + 3 with a gap of 7e-3: truncation error ~ (h / gap)^2


@pytest.mark.parametrize("name, methods", [
    ("icosphere", ("dense", "shift_invert")),  # two solvers, two different bases within each multiplet
    # slow: the coupling terms are computed from (evals, evecs) whatever the solver (checked above on two bases),
    # and LOBPCG's eigenpairs give exact gradients at complete clusters in the default suite at a smaller size
    # (tests/test_eigsh.py::test_complete_cluster_k_gives_exact_gradients[lobpcg], icosphere(2))
    pytest.param("icosphere", ("lobpcg",), marks=pytest.mark.slow),
    pytest.param("capsule", METHODS, marks=pytest.mark.slow),
    pytest.param("ellipsoid", METHODS, marks=pytest.mark.slow),
], ids=["icosphere", "icosphere-lobpcg", "capsule", "ellipsoid"])
def test_descriptor_gradients_exact_at_repeated_eigenvalues(name, methods):
    """All descriptors in one loss, each method, two directions. Measured (icosphere, per descriptor): 3e-10 ..
    1e-7 with the coupling; 8e-5 .. 5e-1 without it (the plain rule within each multiplet)."""
    mesh, k = _mesh(name)
    terms = _terms(mesh)
    total = lambda ev, U, M: sum(f(ev, U, M) for f in terms.values())  # noqa: E731
    ref_loss = _loss(mesh, k, "shift_invert", total)
    fds = [_directional(ref_loss, mesh.vertices, s, H) for s in (0, 1)]
    for method in methods:
        g = jax.grad(_loss(mesh, k, method, total))(mesh.vertices)
        for d, fd in fds:
            np.testing.assert_allclose(float(jnp.vdot(g, d)), fd, rtol=1e-6, err_msg=f"{name} {method}")


def test_without_the_coupling_the_gradient_is_wrong():
    """The same check fails with plain autodiff (``exact_clusters=False``) on the icosphere: the test can fail."""
    mesh, k = _mesh("icosphere")
    terms = _terms(mesh, exact=False)
    for name in ("hks", "heat_kernel", "wks", "diffusion_distance"):
        loss = _loss(mesh, k, "dense", terms[name])
        d, fd = _directional(loss, mesh.vertices, 0, H)
        rel = abs(float(jnp.vdot(jax.grad(loss)(mesh.vertices), d)) - fd) / abs(fd)
        assert rel > 1e-4, (name, rel)


@pytest.mark.slow
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", ["icosphere", "capsule"])
def test_each_descriptor_gradient(name, method):
    mesh, k = _mesh(name)
    for term_name, term in _terms(mesh).items():
        ref = _loss(mesh, k, "shift_invert", term)
        g = jax.grad(_loss(mesh, k, method, term))(mesh.vertices)
        for s in (0, 1):
            d, fd = _directional(ref, mesh.vertices, s, H)
            np.testing.assert_allclose(float(jnp.vdot(g, d)), fd, rtol=1e-6, err_msg=f"{name} {method} {term_name}")


def test_coupling_changes_nothing_for_cluster_projector_losses():
    """A loss of the clusters' spectral projectors alone (constant weight per cluster) has no coupling term:
    the coupling-free and coupled VJPs agree there (the decoding reads zero)."""
    mesh = js.shapes.icosphere(2)
    w = jnp.asarray(np.random.default_rng(1).uniform(size=mesh.n_vertices))
    g = jnp.array([1.0, 0.5, 0.5, 0.5])

    def loss(v, exact):
        ev, U = js.spectrum(mesh.replace(vertices=v), 4, method="dense")
        const = js.hks(jnp.zeros_like(ev), U, jnp.array([0.0]), exact_clusters=exact)  # sum_i phi_i^2, f = 1
        return jnp.sum(const * w[:, None]) + jnp.sum(g[None, :] * U**2 * w[:, None])

    a = jax.grad(loss)(mesh.vertices, True)
    b = jax.grad(loss)(mesh.vertices, False)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
