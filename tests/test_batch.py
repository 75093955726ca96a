"""Batched spectra: vmap == loop for every solver; sharding over 2 CPU devices == loop (in a subprocess, since
the device count must be set before JAX initialises)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxspectral as js
from jaxspectral import _batch as jb

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def family():
    m = js.shapes.icosphere(2)
    scales = 1 + 0.1 * jax.random.normal(jax.random.key(0), (3, 1, 3))
    return m, m.vertices[None] * scales


def _same_pairs(w, U, w_ref, U_ref, M):
    np.testing.assert_allclose(w, w_ref, rtol=1e-8, atol=1e-9)
    # eigenvectors up to sign / rotation within eigenspaces: the M-projector on the leading pairs agrees
    P = U_ref.T @ (M.diag[:, None] * U)
    sv = np.linalg.svd(np.asarray(P[:4, :4]), compute_uv=False)  # pairs 0..3: one zero + one cluster of 3
    np.testing.assert_allclose(sv, 1.0, atol=1e-6)


@pytest.mark.parametrize("method", ["dense", "shift_invert", "lobpcg"])
def test_vmap_equals_loop(family, method):
    mesh, V = family
    k = 6
    w, U = jb.batch_spectrum(mesh, V, k, method=method)
    assert w.shape == (3, k) and U.shape == (3, mesh.n_vertices, k)
    for b in range(V.shape[0]):
        C, M = js.laplacian(mesh.replace(vertices=V[b]))
        w_ref, U_ref = js.eigsh(C, M, k, method=method)
        _same_pairs(w[b], U[b], w_ref, U_ref, M)


def test_batch_gradient_and_hks(family):
    mesh, V = family
    g = jax.grad(lambda x: jnp.sum(jb.batch_spectrum(mesh, x, 5, method="dense")[0]))(V)
    g1 = jax.grad(lambda x: jnp.sum(js.spectrum(mesh.replace(vertices=x), 5, method="dense")[0]))(V[1])
    np.testing.assert_allclose(g[1], g1, rtol=1e-8, atol=1e-10)
    times = jnp.array([0.1, 1.0])
    h = jb.batch_hks(mesh, V, 8, times)
    w, U = js.spectrum(mesh.replace(vertices=V[2]), 8, method="dense")
    np.testing.assert_allclose(h[2], js.hks(w, U, times), rtol=1e-8)
    with pytest.raises(ValueError, match="shape"):
        jb.batch_spectrum(mesh, V[0], 5)


def test_sharded_single_device(family):
    mesh, V = family
    w, _ = jb.sharded_spectrum(mesh, V, 5)
    np.testing.assert_allclose(w, jb.batch_spectrum(mesh, V, 5)[0], rtol=1e-12)


def test_sharded_second_call_compiles_nothing(family):
    """The shard_map program is cached per options and shapes (it was rebuilt from new closures, and recompiled,
    on every call); the padding and host assembly compile nothing the second time either."""
    mesh, V = family
    jb.sharded_spectrum(mesh, V, 5)
    V2 = V * 1.01
    compiles = []

    def listener(name, _duration, **_kw):
        if name == "/jax/core/compile/backend_compile_duration":
            compiles.append(name)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        w2, _ = jb.sharded_spectrum(mesh, V2, 5)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert compiles == []
    np.testing.assert_allclose(w2, jb.batch_spectrum(mesh, V2, 5)[0], rtol=1e-12, atol=1e-12)


def test_sharded_throw_defaults_to_eigsh(family):
    """A batch member that cannot converge (NaN positions) raises by default, naming it; throw=False returns the
    info instead."""
    mesh, V = family
    bad = V.at[1, 0, 0].set(jnp.nan)
    with pytest.raises(RuntimeError, match=r"batch members \[1\]"):
        jb.sharded_spectrum(mesh, bad, 5)
    _, _, info = jb.sharded_spectrum(mesh, bad, 5, throw=False, return_info=True)
    assert np.asarray(info.converged).all(axis=1).tolist() == [True, False, True]


def test_sharded_two_cpu_devices():
    code = textwrap.dedent("""
        import jax
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp, numpy as np
        import jaxspectral as js
        from jaxspectral import _batch as jb
        assert len(jax.devices()) == 2, jax.devices()
        m = js.shapes.icosphere(2)
        V = m.vertices[None] * (1 + 0.1 * jax.random.normal(jax.random.key(0), (5, 1, 3)))  # 5: padded to 6
        for method in ("dense", "shift_invert"):
            w, U = jb.sharded_spectrum(m, V[:4], 6, method=method)
            assert len(w.sharding.device_set) == 2, w.sharding
            w5, _ = jb.sharded_spectrum(m, V, 6, method=method)  # padded to 6, padding dropped
            np.testing.assert_allclose(np.asarray(w5[:4]), np.asarray(w), rtol=1e-12)
            w = w5
            ref = np.stack([np.asarray(js.spectrum(m.replace(vertices=V[b]), 6, method=method)[0]) for b in range(5)])
            np.testing.assert_allclose(np.asarray(w), ref, rtol=1e-8, atol=1e-9)
            V2 = V * 1.01
            compiles = []
            def listener(name, d, **kw):
                if name.endswith("backend_compile_duration"):
                    compiles.append(name)
            jax.monitoring.register_event_duration_secs_listener(listener)
            jb.sharded_spectrum(m, V2, 6, method=method)  # second call, same shapes: cached program
            jax.monitoring.unregister_event_duration_listener(listener)
            assert compiles == [], compiles
        print("OK")
    """)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stdout[-2000:] + proc.stderr[-4000:]
