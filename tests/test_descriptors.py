"""Descriptors and spectral tools: pyFM equality, invariances, analytic checks, gradients, vmap."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxspectral as js


def _rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.fixture(scope="module")
def cat_pairs(cat):
    return js.spectrum(cat, 150)


def _rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return jnp.asarray(q if np.linalg.det(q) > 0 else -q)


# -- equality with pyFM -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scaled", [False, True])
def test_hks_wks_equal_pyfm(cat_pairs, scaled, oracle):
    hks_ref = oracle("pyFM.signatures.HKS_functions")
    wks_ref = oracle("pyFM.signatures.WKS_functions")
    w, U = cat_pairs
    wn, Un = np.asarray(w), np.asarray(U)
    t = js.hks_times(w, 100)
    assert _rel(js.hks(w, U, t, scaled=scaled), hks_ref.HKS(wn, Un, np.asarray(t), scaled=scaled)) < 1e-10
    e, s = js.wks_energies(w, 100)
    assert _rel(js.wks(w, U, e, s, scaled=scaled), wks_ref.WKS(wn, Un, np.asarray(e), float(s), scaled=scaled)) < 1e-10
    lm = np.array([3, 100, 2000])
    ref = hks_ref.lm_HKS(wn, Un, lm, np.asarray(t[:7]), scaled=scaled)
    assert _rel(js.hks_landmarks(w, U, jnp.asarray(lm), t[:7], scaled=scaled), ref) < 1e-10
    ref = wks_ref.lm_WKS(wn, Un, lm, np.asarray(e[:7]), float(s), scaled=scaled)
    assert _rel(js.wks_landmarks(w, U, jnp.asarray(lm), e[:7], s, scaled=scaled), ref) < 1e-10
    # default samplings equal pyFM's automatic ones
    assert _rel(js.hks(w, U, js.hks_times(w, 50), scaled=True), hks_ref.auto_HKS(wn, Un, 50)) < 1e-10
    e, s = js.wks_energies(w, 50)
    assert _rel(js.wks(w, U, e, s, scaled=True), wks_ref.auto_WKS(wn, Un, 50)) < 1e-10


# -- invariances ----------------------------------------------------------------------------------------------------


def _descriptors(mesh, k=40):
    w, U = js.spectrum(mesh, k)
    return {
        "hks": js.hks(w, U, js.hks_times(w, 16), scaled=True),
        "wks": js.wks(w, U, *js.wks_energies(w, 16)),
        "sihks": js.sihks(w, U),
        "gps_abs": jnp.abs(js.gps(w, U)[:, 1:4]),
        "dna": js.shape_dna(w, mesh.total_area),
    }


def test_rigid_motion_invariance():
    mesh = js.shapes.ellipsoid(3)
    moved = mesh.replace(vertices=mesh.vertices @ _rotation(1).T + jnp.array([[0.3, -2.0, 1.0]]))
    a, b = _descriptors(mesh), _descriptors(moved)
    for name in a:
        assert _rel(b[name], a[name]) < 1e-7, name


def test_scaling_invariance():
    mesh = js.shapes.ellipsoid(3)
    a, b = _descriptors(mesh), _descriptors(mesh.replace(vertices=2.5 * mesh.vertices))
    assert _rel(b["dna"], a["dna"]) < 1e-10  # exact: lambda ~ 1/s^2, area ~ s^2
    assert _rel(b["gps_abs"], a["gps_abs"]) < 1e-8  # phi ~ 1/s, sqrt(lambda) ~ 1/s
    assert _rel(b["sihks"], a["sihks"]) < 1e-6  # window moves with lambda_max: round-off only
    assert _rel(b["hks"], a["hks"]) > 1e-2  # the plain (scaled) HKS is not scale invariant... at these times
    # ...but it is when times scale with the eigenvalues, which hks_times does: check the unit-normalised HKS
    wa, Ua = js.spectrum(mesh, 40)
    wb, Ub = js.spectrum(mesh.replace(vertices=2.5 * mesh.vertices), 40)
    ha = js.hks(wa, Ua, js.hks_times(wa, 8))
    hb = js.hks(wb, Ub, js.hks_times(wb, 8)) * 2.5**2
    assert _rel(hb, ha) < 1e-8


def test_vertex_permutation():
    mesh = js.shapes.ellipsoid(2)
    perm = np.random.default_rng(0).permutation(mesh.n_vertices)
    inv = np.argsort(perm)
    permuted = js.Mesh(np.asarray(mesh.vertices)[perm], inv[mesh.faces])
    a, b = _descriptors(mesh), _descriptors(permuted)
    for name in ("hks", "wks", "sihks", "gps_abs"):
        np.testing.assert_allclose(b[name], np.asarray(a[name])[perm], rtol=1e-6, atol=1e-9, err_msg=name)
    np.testing.assert_allclose(b["dna"], a["dna"], rtol=1e-9, atol=1e-9)


# -- analytic checks -------------------------------------------------------------------------------------------------


def test_sphere_shape_dna_and_weyl():
    r = 1.7
    ell = np.repeat(np.arange(6), 2 * np.arange(6) + 1)  # l = 0..5 with multiplicity 2l + 1
    exact = ell * (ell + 1) / r**2
    errs = []
    for sub in (3, 4):  # 642 and 2562 vertices
        w, _ = js.spectrum(js.shapes.icosphere(sub, radius=r), 36, mass="voronoi", method="shift_invert")
        np.testing.assert_allclose(w[0], 0.0, atol=1e-9)
        errs.append(np.abs(np.asarray(w[1:]) / exact[1:] - 1).max())
    assert errs[1] < 0.015 and errs[1] < errs[0] / 3  # converges at about O(h^2)
    # Weyl: lambda_j ~ 4 pi j / area, slope within 10% over j = 50..150 on a genus-0 scan
    mesh = js.shapes.icosphere(4)
    w, _ = js.spectrum(mesh, 160, method="shift_invert")
    dna = np.asarray(js.shape_dna(w, mesh.total_area))
    j = np.arange(50, 160)
    slope = np.polyfit(j, dna[j], 1)[0]
    assert abs(slope / (4 * np.pi) - 1) < 0.1


def test_hks_small_t_tracks_gaussian_curvature():
    """HKS(x, t) ~ 1/(4 pi t) + K(x)/(12 pi): higher on the convex outer rim of a torus than on its saddle inner rim,
    and ordered like the Gaussian curvature ``K = cos v / (r (R + r cos v))`` around the tube."""
    big, small = 1.0, 0.4
    mesh = js.shapes.torus(64, 32, major_radius=big, minor_radius=small)
    w, U = js.spectrum(mesh, 300, method="shift_invert")
    t = jnp.asarray([0.02])
    h = np.asarray(js.hks(w, U, t))[:, 0]
    v = np.asarray(mesh.vertices)
    rho = np.hypot(v[:, 0], v[:, 1])
    outer, inner = h[rho > 1.39], h[rho < 0.61]
    assert outer.size and inner.size
    assert outer.mean() > inner.mean()
    cos_v = (rho - big) / small
    gauss = cos_v / (small * (big + small * cos_v))
    assert np.corrcoef(h, gauss)[0, 1] > 0.95


# -- tools -------------------------------------------------------------------------------------------------------------


def test_projection_reconstruction_and_lowpass():
    mesh = js.shapes.ellipsoid(3)
    C, M = js.laplacian(mesh)
    w, U = js.eigsh(C, M, 60, method="dense")
    f = U @ jnp.arange(60.0)
    np.testing.assert_allclose(js.project(f, U, M), jnp.arange(60.0), atol=1e-9)
    np.testing.assert_allclose(js.reconstruct(js.project(f, U, M), U), f, atol=1e-9)
    errs = [float(jnp.linalg.norm(js.lowpass(mesh.vertices, U, M, k) - mesh.vertices)) for k in (3, 10, 30, 60)]
    assert all(a > b for a, b in zip(errs, errs[1:], strict=False))
    # heat diffusion preserves the total mass of a function and decays the rest
    g = jnp.asarray(np.random.default_rng(0).standard_normal(mesh.n_vertices))
    gd = js.heat_diffusion(js.lowpass(g, U, M, 60), w, U, M, 0.1)
    np.testing.assert_allclose(jnp.sum(M @ gd), jnp.sum(M @ g), rtol=1e-8)
    # heat kernel rows: symmetric and the diffusion of a delta
    src = jnp.asarray([5, 77])
    K = js.heat_kernel(w, U, 0.05, src)
    np.testing.assert_allclose(K[0, 77], K[1, 5], rtol=1e-12)
    d = js.diffusion_distance(w, U, 0.05, src)
    assert float(d[0, 5]) == 0.0 and float(d[0, 77]) == pytest.approx(float(d[1, 5]), rel=1e-12)


def test_fiedler_segmentation_and_embedding():
    mesh = js.shapes.capsule(16, height=3.0)
    C, M = js.laplacian(mesh)
    w, U = js.eigsh(C, M, 5, method="dense")
    f = js.fiedler_vector(w, U)
    np.testing.assert_allclose(f, U[:, 1])
    labels = np.asarray(js.fiedler_segmentation(w, U))
    z = np.asarray(mesh.vertices)[:, 2]
    # the Fiedler vector of an elongated capsule separates its two ends
    agree = np.mean(labels == (z > 0)) if np.mean(labels[z > 1]) > 0.5 else np.mean(labels == (z < 0))
    assert agree > 0.9
    half = np.asarray(js.fiedler_segmentation(w, U, M, threshold="median"))
    area = np.asarray(M.diag)
    assert abs(area[half == 1].sum() / area.sum() - 0.5) < 0.05
    emb = js.spectral_embedding(w, U, scaling="heat", t=0.1)
    np.testing.assert_allclose(emb[:, 0], 0.0)


def test_normalisation_and_subsampling():
    mesh = js.shapes.ellipsoid(2)
    C, M = js.laplacian(mesh)
    w, U = js.eigsh(C, M, 20, method="dense")
    d = js.hks(w, U, js.hks_times(w, 10))
    n = js.normalize_descriptors(d, M)
    np.testing.assert_allclose(jnp.sum(n * (M @ n), axis=0), 1.0, rtol=1e-12)
    np.testing.assert_allclose(jnp.linalg.norm(js.normalize_descriptors(d, method="l2"), axis=0), 1.0)
    z = js.normalize_descriptors(d, method="zscore")
    np.testing.assert_allclose(jnp.std(z, axis=0), 1.0, rtol=1e-10)
    assert float(jnp.abs(js.normalize_descriptors(d, method="max")).max()) == pytest.approx(1.0)
    assert js.subsample_columns(d, step=3).shape == (mesh.n_vertices, 4)
    np.testing.assert_array_equal(js.subsample_columns(d, n=2), d[:, jnp.asarray([0, 9])])
    with pytest.raises(ValueError, match="needs the mass"):
        js.normalize_descriptors(d)


# -- gradients and batching ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["hks", "wks"])
def test_descriptor_loss_gradients_through_lobpcg(kind):
    mesh = js.shapes.ellipsoid(2)  # 162 vertices
    rng = np.random.default_rng(0)
    target = jnp.asarray(rng.uniform(size=(mesh.n_vertices, 8)))

    def loss(v, method="lobpcg"):
        w, U = js.spectrum(mesh.replace(vertices=v), 24, method=method)
        if kind == "hks":
            d = js.hks(w, U, jnp.geomspace(0.01, 1.0, 8), scaled=True)
        else:
            d = js.wks(w, U, jnp.linspace(0.5, 3.5, 8), 0.6, scaled=True)
        return jnp.sum((d - target) ** 2 * jnp.arange(1.0, 9.0)[None, :])

    v0 = mesh.vertices
    g = jax.grad(loss)(v0)
    for seed in (0, 1):
        dv = jnp.asarray(np.random.default_rng(seed).standard_normal(v0.shape))
        h = 1e-5
        # the reference differences use the dense solver: LOBPCG's own round-off (residual 1e-9) would
        # dominate a central difference with step 1e-5
        fd = (loss(v0 + h * dv, "dense") - loss(v0 - h * dv, "dense")) / (2 * h)
        np.testing.assert_allclose(jnp.vdot(g, dv), fd, rtol=1e-5)


def test_vmap_over_meshes_with_same_connectivity():
    base = js.shapes.ellipsoid(2)
    rng = np.random.default_rng(0)
    verts = jnp.stack([base.vertices * s for s in (1.0, 1.3)] + [base.vertices + 0.02 * rng.standard_normal((162, 3))])

    def descr(v):
        w, U = js.spectrum(base.replace(vertices=v), 12, method="dense")
        return js.hks(w, U, jnp.geomspace(0.05, 1.0, 5), scaled=True), w

    batched_h, batched_w = jax.vmap(descr)(verts)
    for i in range(verts.shape[0]):
        h, w = descr(verts[i])
        np.testing.assert_allclose(batched_w[i], w, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(batched_h[i], h, rtol=1e-8, atol=1e-12)


def test_diffusion_distance_gradient_same_under_jit():
    """The distance is 0 at its own source: a compiled program may leave ~1e-17 of rounding in ``d2(s, s)`` there,
    whose ``1 / sqrt`` once swamped the exact-cluster gradient under ``jit`` (2.6e-4 relative on icosphere(2))."""
    mesh = js.shapes.icosphere(2)
    C, M = js.laplacian(mesh)
    ev, U = js.eigsh(C, M, 16, method="dense")
    src = jnp.asarray([0, 17, 100])
    w = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, size=mesh.n_vertices))
    for exact in (True, False):
        def loss(ev, U, exact=exact):
            return jnp.sum(js.diffusion_distance(ev, U, 0.2, src, exact_clusters=exact) * w[None, :])

        eager = jax.grad(loss, argnums=(0, 1))(ev, U)
        jitted = jax.jit(jax.grad(loss, argnums=(0, 1)))(ev, U)
        for a, b in zip(eager, jitted, strict=True):
            assert _rel(a, b) < 1e-10, (exact, _rel(a, b))
        assert bool(jnp.all(jnp.isfinite(eager[1])))
