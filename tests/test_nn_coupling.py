"""The coupling loss's fast path (one exponential of the similarities, a custom VJP) against the two softmaxes it
replaces: values and gradients in float64 and float32, padded shapes, vmap, central differences, and the fallback
for temperatures the fixed shift cannot serve."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxspectral as js
from jaxspectral.nn import _losses as L
from jaxspectral.nn._fmap_layer import SpectralBasis, project_features

K = 8


def _basis(mesh, k=K + 2):
    evals, evecs = js.spectrum(mesh, k)
    mass = js.mass_matrix(mesh.vertices, mesh.topology).diag
    return SpectralBasis(jnp.maximum(evals, 0.0), evecs, mass)


@pytest.fixture(scope="module")
def case():
    """Two shapes of different sizes (162 and 642 vertices), their bases, features and maps (float64)."""
    bx, by = _basis(js.shapes.icosphere(2)), _basis(js.shapes.ellipsoid(3, radii=(1.0, 0.8, 0.6)))
    F = jax.random.normal(jax.random.PRNGKey(0), (bx.mass.shape[0], 16))
    G = jax.random.normal(jax.random.PRNGKey(1), (by.mass.shape[0], 16))
    C_xy = jax.random.normal(jax.random.PRNGKey(2), (K, K)) * 0.3
    C_yx = jax.random.normal(jax.random.PRNGKey(3), (K, K)) * 0.3
    return C_xy, C_yx, F, G, bx, by


def _reference(C_xy, C_yx, F, G, bx, by, temperature=0.07):
    """The two softmaxes of ``soft_correspondence``, shifted by their row / column maxima (jax.nn.softmax)."""
    logits = L._l2_normalize(G) @ L._l2_normalize(F).T / temperature
    P_yx = jax.nn.softmax(logits, axis=1, where=(bx.mass > 0)[None, :])
    P_xy = jax.nn.softmax(logits, axis=0, where=(by.mass > 0)[:, None]).T
    k = C_xy.shape[0]
    out = jnp.sum((C_xy - project_features(P_yx @ bx.evecs[:, :k], by, k)) ** 2)
    return out + jnp.sum((C_yx - project_features(P_xy @ by.evecs[:, :k], bx, k)) ** 2)


def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), tree)


def _value_and_grads(fn, C_xy, C_yx, F, G, bx, by):
    """Value and gradients with respect to the maps, the features and the eigenvectors of both bases."""

    def f(C_xy, C_yx, F, G, ex, ey):
        return fn(C_xy, C_yx, F, G, bx._replace(evecs=ex), by._replace(evecs=ey))

    return jax.jit(jax.value_and_grad(f, argnums=tuple(range(6))))(C_xy, C_yx, F, G, bx.evecs, by.evecs)


@pytest.mark.parametrize("dtype, rtol", [(jnp.float64, 1e-11), (jnp.float32, 2e-5)])
def test_fast_path_equals_two_softmaxes(case, dtype, rtol):
    args = _cast(case, dtype)
    assert L._fixed_shift(0.07, dtype) == pytest.approx(1 / 0.07)
    val, grads = _value_and_grads(L.coupling_loss, *args)
    ref, ref_grads = _value_and_grads(_reference, *args)
    assert val.dtype == dtype and all(g.dtype == dtype for g in grads)
    np.testing.assert_allclose(float(val), float(ref), rtol=rtol)
    for name, g, r in zip(("C_xy", "C_yx", "F", "G", "evecs_x", "evecs_y"), grads, ref_grads, strict=True):
        assert float(jnp.linalg.norm(r)) > 0, name
        np.testing.assert_allclose(float(jnp.linalg.norm(g - r) / jnp.linalg.norm(r)), 0.0, atol=rtol, err_msg=name)


def test_fast_path_central_differences(case):
    C_xy, C_yx, F, G, bx, by = case
    check_grads(lambda F, G: L.coupling_loss(C_xy, C_yx, F, G, bx, by), (F, G), order=1, modes=["rev"])
    check_grads(lambda ex, ey: L.coupling_loss(C_xy, C_yx, F, G, bx._replace(evecs=ex), by._replace(evecs=ey)),
                (bx.evecs, by.evecs), order=1, modes=["rev"])


def _pad(feat, basis, extra):
    """``extra`` padded vertices: zero features, zero mass, zero eigenvector rows (as ``pad_sample``)."""
    return (jnp.pad(feat, ((0, extra), (0, 0))),
            SpectralBasis(basis.evals, jnp.pad(basis.evecs, ((0, extra), (0, 0))), jnp.pad(basis.mass, (0, extra))))


def test_padding_changes_nothing(case):
    C_xy, C_yx, F, G, bx, by = case
    Fp, bxp = _pad(F, bx, 7)
    Gp, byp = _pad(G, by, 5)
    val, grads = _value_and_grads(L.coupling_loss, C_xy, C_yx, F, G, bx, by)
    valp, gradsp = _value_and_grads(L.coupling_loss, C_xy, C_yx, Fp, Gp, bxp, byp)
    refp, ref_gradsp = _value_and_grads(_reference, C_xy, C_yx, Fp, Gp, bxp, byp)
    np.testing.assert_allclose(float(valp), float(val), rtol=1e-12)
    np.testing.assert_allclose(float(valp), float(refp), rtol=1e-11)
    for g, gp, rp in zip(grads, gradsp, ref_gradsp, strict=True):
        assert bool(jnp.all(jnp.isfinite(gp)))
        n = g.shape[0]
        np.testing.assert_allclose(np.asarray(gp[:n]), np.asarray(g), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(gp), np.asarray(rp), rtol=1e-8, atol=1e-12)
    # no cotangent reaches the padded features
    assert float(jnp.max(jnp.abs(gradsp[2][F.shape[0]:]))) == 0.0
    assert float(jnp.max(jnp.abs(gradsp[3][G.shape[0]:]))) == 0.0


def test_vmap_equals_loop(case):
    C_xy, C_yx, F, G, bx, by = case
    Fs, Gs = jnp.stack([F, 2 * F[::-1]]), jnp.stack([G, G[::-1] - 1])
    fast = jax.value_and_grad(lambda F, G: L.coupling_loss(C_xy, C_yx, F, G, bx, by), argnums=(0, 1))
    ref = jax.value_and_grad(lambda F, G: _reference(C_xy, C_yx, F, G, bx, by), argnums=(0, 1))
    values, (gF, gG) = jax.jit(jax.vmap(fast))(Fs, Gs)
    for i in range(2):
        v, (rF, rG) = ref(Fs[i], Gs[i])
        np.testing.assert_allclose(float(values[i]), float(v), rtol=1e-11)
        np.testing.assert_allclose(np.asarray(gF[i]), np.asarray(rF), rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(np.asarray(gG[i]), np.asarray(rG), rtol=1e-8, atol=1e-12)


def test_fixed_shift_only_where_it_is_safe(case):
    assert L._fixed_shift(0.07, jnp.float32) == pytest.approx(1 / 0.07)
    assert L._fixed_shift(0.02, jnp.float32) is None  # exp(-2 / 0.02) = exp(-100) underflows float32
    assert L._fixed_shift(0.02, jnp.float64) == pytest.approx(50.0)
    assert L._fixed_shift(1e-3, jnp.float64) is None
    assert L._fixed_shift(jnp.asarray(0.07), jnp.float64) is None  # a traced or array temperature: the softmaxes
    # the fallback gives the same loss, with a concrete or a traced temperature
    ref = float(_reference(*case, temperature=0.02))
    np.testing.assert_allclose(float(L.coupling_loss(*case, temperature=0.02)), ref, rtol=1e-11)
    traced = jax.jit(lambda t: L.coupling_loss(*case, temperature=t))(0.02)
    np.testing.assert_allclose(float(traced), ref, rtol=1e-11)
    # float32 with a temperature too small for the fixed shift: the softmaxes, finite and equal to float64's
    val32 = L.coupling_loss(*_cast(case, jnp.float32), temperature=0.02)
    assert val32.dtype == jnp.float32
    np.testing.assert_allclose(float(val32), ref, rtol=1e-4)


def test_dependency_on_the_maps_changes_no_bit(case):
    """``_after_maps`` (which orders the similarity GEMM after the map layer's solve) returns the features bit for
    bit and sends no cotangent to the maps, under jit too."""
    C_xy, C_yx, F, G, _, _ = case
    for dtype in (jnp.float64, jnp.float32):
        Cx, Cy, Fd, Gd = _cast((C_xy, C_yx, F, G), dtype)
        out = jax.jit(L._after_maps)(Fd, Gd, Cx, Cy)
        assert np.array_equal(np.asarray(out[0]), np.asarray(Fd)) and np.array_equal(np.asarray(out[1]), np.asarray(Gd))
        def f(Cx, Cy, Fd, Gd):
            return jnp.sum(jnp.sin(jnp.concatenate(L._after_maps(Fd, Gd, Cx, Cy))))

        gC = jax.jit(jax.grad(f, argnums=(0, 1)))(Cx, Cy, Fd, Gd)
        assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in gC)
