"""eigsh: accuracy against SciPy, the shared custom VJP against finite differences, repeated eigenvalues,
disconnected and boundary meshes, errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.test_util
import numpy as np
import pytest
import scipy.sparse.linalg

import jaxspectral as js

METHODS = ("dense", "block", "lobpcg")  # "shift_invert" runs "arpack" below BLOCK_MIN_K pairs (tested elsewhere)


def _scipy_reference(C, M, k):
    w, U = scipy.sparse.linalg.eigsh(C.to_scipy().tocsc(), k=k, M=M.to_scipy().tocsc(), sigma=-0.01)
    return np.sort(w)


def _check_pairs(C, M, w, U, ref, rtol=1e-8, orth=1e-8, res=1e-8):
    w, U = np.asarray(w), np.asarray(U)
    nz = np.abs(ref) > 1e-8
    np.testing.assert_allclose(w[nz], ref[nz], rtol=rtol)
    np.testing.assert_allclose(w[~nz], 0.0, atol=1e-8)
    Ms = M.to_scipy()
    assert np.abs(U.T @ (Ms @ U) - np.eye(U.shape[1])).max() < orth
    assert float(jnp.max(js.relative_residuals(C, M, jnp.asarray(w), jnp.asarray(U)))) < res


# -- accuracy -------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("mass", ["lumped", "fem"])
def test_small_mesh_all_methods(method, mass):
    mesh = js.shapes.torus(30, 12)  # 360 vertices
    C, M = js.laplacian(mesh, mass=mass)
    w, U, info = js.eigsh(C, M, 20, method=method, return_info=True)
    _check_pairs(C, M, w, U, _scipy_reference(C, M, 20))
    assert bool(jnp.all(info.converged))
    assert np.all(np.diff(np.asarray(w)) >= -1e-12)


# LOBPCG on the cat against SciPy is also tests/test_lobpcg.py::test_cat_k100_vs_scipy: slow here
@pytest.mark.parametrize("method", ["shift_invert", pytest.param("lobpcg", marks=pytest.mark.slow)])
def test_cat_k100_matches_scipy(cat, method):
    C, M = js.laplacian(cat)
    w, U = js.eigsh(C, M, 100, method=method)
    _check_pairs(C, M, w, U, _scipy_reference(C, M, 100))


@pytest.mark.slow
def test_cat_k100_dense_matches_scipy(cat):
    C, M = js.laplacian(cat)
    w, U = js.eigsh(C, M, 100, method="dense")
    _check_pairs(C, M, w, U, _scipy_reference(C, M, 100))


def test_sign_convention_and_determinism():
    C, M = js.laplacian(js.shapes.ellipsoid(2))
    _, U1 = js.eigsh(C, M, 8, method="dense")
    _, U2 = js.eigsh(C, M, 8, method="shift_invert")
    a = np.abs(np.asarray(U1))
    idx = np.argmax(a >= 0.999 * a.max(axis=0), axis=0)
    assert (np.asarray(U1)[idx, np.arange(8)] > 0).all()
    # ellipsoid spectrum is simple: vectors agree up to the (fixed) sign
    np.testing.assert_allclose(np.asarray(U1), np.asarray(U2), atol=1e-7)


def test_sphere_multiplicities():
    C, M = js.laplacian(js.shapes.icosphere(3))
    w, _ = js.eigsh(C, M, 16, method="dense")
    np.testing.assert_allclose(w, np.repeat([0.0, 2.0, 6.0, 12.0], [1, 3, 5, 7]), atol=0.25)


@pytest.mark.parametrize("method", METHODS)
def test_disconnected_and_boundary(method):
    a = js.shapes.icosphere(2)
    two = js.Mesh(np.vstack([a.vertices, np.asarray(a.vertices) * 2 + 5.0]),
                  np.vstack([a.faces, a.faces + a.n_vertices]))
    C, M = js.laplacian(two)
    w, U = js.eigsh(C, M, 6, method=method)
    np.testing.assert_allclose(w[:2], 0.0, atol=1e-8)
    np.testing.assert_allclose(w[2:5], 2 / 4.0, rtol=0.05)  # l = 1 of the radius-2 sphere
    _check_pairs(C, M, w, U, _scipy_reference(C, M, 6))
    sq = js.shapes.square(20)
    C, M = js.laplacian(sq, mass="fem")
    w, _ = js.eigsh(C, M, 6, method=method)
    np.testing.assert_allclose(w, np.pi**2 * np.array([0, 1, 1, 2, 4, 4]), rtol=0.03, atol=1e-8)


def test_float32():
    mesh = js.shapes.torus(30, 12, dtype="float32")
    C, M = js.laplacian(mesh)
    ref = _scipy_reference(C.astype(jnp.float64), M.astype(jnp.float64), 10)
    for method in METHODS:
        w, U = js.eigsh(C, M, 10, method=method)
        assert w.dtype == jnp.float32 and U.dtype == jnp.float32
        np.testing.assert_allclose(w[1:], ref[1:], rtol=1e-3)


def test_jit_static_k():
    C, M = js.laplacian(js.shapes.icosphere(2))
    f = jax.jit(lambda C, M: js.eigsh(C, M, 5, method="dense")[0])
    g = jax.jit(lambda C, M: js.eigsh(C, M, 5, method="shift_invert")[0])
    np.testing.assert_allclose(f(C, M), g(C, M), rtol=1e-9, atol=1e-10)


# -- errors ----------------------------------------------------------------------------------------------------------


def test_bad_arguments():
    C, M = js.laplacian(js.shapes.icosphere(1))
    with pytest.raises(ValueError, match="1 <= k < n = 42"):
        js.eigsh(C, M, 42)
    with pytest.raises(ValueError, match="differ in shape"):
        js.eigsh(C, js.laplacian(js.shapes.icosphere(2))[1], 4)
    with pytest.raises(ValueError, match="not positive semi-definite"):
        js.eigsh(-C, M, 4)
    with pytest.raises(ValueError, match="mass matrix is not positive definite: diagonal entry 3"):
        js.eigsh(C, js.SymmetricSparse(M.pattern, M.diag.at[3].set(0.0), M.offdiag), 4)
    with pytest.raises(ValueError, match="unknown method"):
        js.eigsh(C, M, 4, method="superlu")
    with pytest.raises(TypeError, match="SymmetricSparse"):
        js.eigsh(C.todense(), M, 4)
    with pytest.raises(ValueError, match="stiffness off-diagonal entry 5 is nan"):
        js.eigsh(js.SymmetricSparse(C.pattern, C.diag, C.offdiag.at[5].set(jnp.nan)), M, 4)
    with pytest.raises(ValueError, match="mass diagonal entry 2 is inf"):
        js.eigsh(C, js.SymmetricSparse(M.pattern, M.diag.at[2].set(jnp.inf), M.offdiag), 4)
    with pytest.raises(ValueError, match="sigma must be negative"):
        js.eigsh(C, M, 4, method="shift_invert", sigma=0.5)
    with pytest.raises(ValueError, match="gap must be >= 0"):
        js.eigsh(C, M, 4, method="dense", gap=-1.0)
    with pytest.raises(ValueError, match="x0 must be an"):
        js.eigsh(C, M, 4, method="lobpcg", x0=jnp.ones((41, 14)))
    with pytest.raises(ValueError, match="x0 has non-finite"):
        js.eigsh(C, M, 4, method="lobpcg", x0=jnp.full((42, 14), jnp.nan))


def test_lobpcg_under_jit_on_accelerator_needs_a_preconditioner(monkeypatch):
    """Simulated accelerator: the default AMG hierarchy needs concrete matrices, so a traced call must say so."""
    C, M = js.laplacian(js.shapes.icosphere(3))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    with pytest.raises(ValueError, match="AMGPreconditioner.build"):
        jax.jit(lambda C, M: js.eigsh(C, M, 6, method="lobpcg"))(C, M)


def test_lobpcg_small_problem_clamps_guard():
    """n = 42, k = 10: the default 10 guard columns would need 3 b = 60 > n; fewer are used."""
    C, M = js.laplacian(js.shapes.icosphere(1))
    w, U, info = js.eigsh(C, M, 10, method="lobpcg", return_info=True)
    assert info.block.shape == (42, 14)
    np.testing.assert_allclose(w[1:], js.eigsh(C, M, 10, method="dense")[0][1:], rtol=1e-8)


def test_factor_cache_keys_on_the_pattern():
    """Same values, different connectivity (a 60-cycle and 20 triangles): two different factors."""
    n = 60
    cyc = np.stack([np.arange(n), (np.arange(n) + 1) % n], 1)
    tri = np.array([[3 * t + a, 3 * t + b] for t in range(20) for a, b in ((0, 1), (1, 2), (0, 2))])
    R = jnp.asarray(np.random.default_rng(0).standard_normal((n, 3)))
    eye = js.SymmetricSparse(js.SparsityPattern.diagonal(n), jnp.ones(n), jnp.zeros(0))
    for edges in (cyc, tri):
        e = np.sort(edges, axis=1)
        A = js.SymmetricSparse(js.SparsityPattern(n, e[:, 0], e[:, 1]), 2.0 * jnp.ones(n), -jnp.ones(len(e)))
        X = js.HostFactorPreconditioner(A, eye, jnp.asarray(0.1))(R)
        dense = np.asarray(A.todense()) + 0.1 * np.eye(n)
        np.testing.assert_allclose(dense @ np.asarray(X), np.asarray(R), atol=1e-10)


def test_vmap_backward_factorises_each_mesh_once_per_matrix(monkeypatch):
    """A vmap of 6 meshes: the exact VJP's CG solves must not evict each other's factors (they did with a
    4-entry cache: 24 factorisations per mesh)."""
    import jaxspectral._eigsh as es

    calls = []
    real = es.factorize_spd
    monkeypatch.setattr(es, "factorize_spd", lambda a, *args, **kw: calls.append(1) or real(a, *args, **kw))
    es._FACTORS.store.clear()
    base = js.shapes.icosphere(2)
    V = base.vertices[None] * (1 + 0.05 * jax.random.normal(jax.random.key(0), (6, 1, 3)))

    def loss(v):
        _, U = js.spectrum(base.replace(vertices=v), 6, method="shift_invert")
        return jnp.sum(U[:, 1:] ** 4)

    g = jax.vmap(jax.grad(loss))(V)
    assert bool(jnp.all(jnp.isfinite(g)))
    assert len(calls) <= 2 * 6, len(calls)


def test_non_convergence_is_reported():
    C, M = js.laplacian(js.shapes.torus(30, 12))
    with pytest.raises(Exception, match="did not converge"):
        jax.block_until_ready(js.eigsh(C, M, 10, method="lobpcg", maxiter=2))
    w, U, info = js.eigsh(C, M, 10, method="lobpcg", maxiter=2, throw=False, return_info=True)
    assert not bool(jnp.all(info.converged))


# -- gradients ---------------------------------------------------------------------------------------------------------


def _fd_check(loss, v0, rtol, seeds=(0, 1), h=1e-5):
    g = jax.grad(loss)(v0)
    assert np.isfinite(np.asarray(g)).all()
    for s in seeds:
        d = jnp.asarray(np.random.default_rng(s).standard_normal(v0.shape))
        fd = (loss(v0 + h * d) - loss(v0 - h * d)) / (2 * h)
        np.testing.assert_allclose(jnp.vdot(g, d), fd, rtol=rtol)
    return g


def _losses(mesh, k, method, mass="lumped", vjp="exact"):
    weights = jnp.asarray(np.random.default_rng(7).uniform(size=mesh.n_vertices))

    def eig_loss(v):
        w, _ = js.spectrum(mesh.replace(vertices=v), k, mass=mass, method=method, vjp=vjp)
        return jnp.sum(w / jnp.arange(1, k + 1))

    def heat_loss(v):
        w, U = js.spectrum(mesh.replace(vertices=v), k, mass=mass, method=method, vjp=vjp)
        return jnp.sum(jnp.exp(-0.1 * w)[None, :] * U**2 * weights[:, None])

    return eig_loss, heat_loss


@pytest.mark.parametrize("mass", ["lumped", "voronoi", "fem"])
def test_dense_vjp_matches_central_differences(mass):
    mesh = js.shapes.ellipsoid(1)
    eig_loss, heat_loss = _losses(mesh, 8, "dense", mass)
    # this mesh has a near-right angle (|cot| = 4e-3): the mixed Voronoi area switches formula there (continuous,
    # with a kink), so its central differences use a step that stays on one side of the switch
    h = 1e-7 if mass == "voronoi" else 1e-5
    _fd_check(eig_loss, mesh.vertices, 1e-6, h=h)
    _fd_check(heat_loss, mesh.vertices, 1e-6, h=h)
    jax.test_util.check_grads(heat_loss, (mesh.vertices,), order=1, modes=["rev"], eps=h)


def test_iterative_exact_vjp_equals_dense(shared_data):
    root = shared_data / "isospectralization" / "round_cuber_1000"
    mesh = js.Mesh(np.loadtxt(root / "mesh.vert"), np.loadtxt(root / "mesh.triv", dtype=np.int64) - 1)
    grads = {}
    # every gradient checked below (the block solver's truncated one would be compiled and never compared)
    cases = [(m, v) for m in METHODS for v in ("exact", "truncated") if (m, v) != ("block", "truncated")]
    for method, vjp in cases:
        _, heat_loss = _losses(mesh, 20, method, vjp=vjp)
        grads[method, vjp] = np.asarray(jax.grad(heat_loss)(mesh.vertices))
    ref = grads["dense", "exact"]
    scale = np.abs(ref).max()
    for method in ("block", "lobpcg"):
        assert np.abs(grads[method, "exact"] - ref).max() < 1e-6 * scale
    # the truncated mode drops the out-of-subspace term: a measurable, reported difference
    trunc_err = np.abs(grads["dense", "truncated"] - ref).max() / scale
    assert trunc_err > 1e-3
    np.testing.assert_allclose(grads["lobpcg", "truncated"], grads["dense", "truncated"], atol=1e-6 * scale)


CLUSTER_WEIGHTS = jnp.repeat(jnp.exp(-0.3 * jnp.array([0.0, 2.0, 6.0, 12.0])), jnp.array([1, 3, 5, 7]),
                             total_repeat_length=16)


def _projector_loss(mesh, method, weights):
    """``sum_c g_c sum_{i in c} phi_i^T W phi_i`` over the clusters l = 0..3 of the sphere, with weights ``g_c``
    constant on each cluster: a function of the clusters' spectral projectors only."""

    def loss(v):
        w, U = js.spectrum(mesh.replace(vertices=v), 16, method=method)
        return jnp.sum(CLUSTER_WEIGHTS[None, :] * U**2 * weights[:, None])

    return loss


@pytest.mark.parametrize("method", METHODS)
def test_repeated_eigenvalues_sphere(method):
    """Clusters 1, 3, 5, 7 on an icosphere: cluster-invariant losses get finite, correct gradients."""
    mesh = js.shapes.icosphere(2)
    weights = jnp.asarray(np.random.default_rng(3).uniform(size=mesh.n_vertices))

    def eig_sum(v):
        return jnp.sum(js.spectrum(mesh.replace(vertices=v), 16, method=method)[0])

    # measured 2e-11 .. 4e-8 relative over the three methods and two directions
    _fd_check(eig_sum, mesh.vertices, 1e-6)
    _fd_check(_projector_loss(mesh, method, weights), mesh.vertices, 1e-6)


def test_eigh_autodiff_fails_where_ours_does_not():
    mesh = js.shapes.icosphere(2)
    weights = jnp.asarray(np.random.default_rng(3).uniform(size=mesh.n_vertices))

    def loss_eigh(v):
        C, M = js.laplacian(mesh.replace(vertices=v))
        s = 1 / jnp.sqrt(M.diag)
        _, U = jnp.linalg.eigh(C.todense() * s[:, None] * s[None, :])
        U = U[:, :16] * s[:, None]
        return jnp.sum(CLUSTER_WEIGHTS[None, :] * U**2 * weights[:, None])

    g_eigh = np.asarray(jax.grad(loss_eigh)(mesh.vertices))
    _fd_check(_projector_loss(mesh, "dense", weights), mesh.vertices, 1e-6)  # finite and correct
    # jnp.linalg.eigh differentiates 1 / (lambda_i - lambda_j) inside each cluster: NaN or garbage
    d = jnp.asarray(np.random.default_rng(0).standard_normal(mesh.vertices.shape))
    h = 1e-5
    fd = float((loss_eigh(mesh.vertices + h * d) - loss_eigh(mesh.vertices - h * d)) / (2 * h))
    assert (not np.isfinite(g_eigh).all()) or abs(float(np.vdot(g_eigh, d)) - fd) > 1e-2 * abs(fd)


# -- gradients that report their own failure --------------------------------------------------------------------------


def _heat(mesh, k, method, throw=True):
    weights = jnp.asarray(np.random.default_rng(5).uniform(size=mesh.n_vertices))

    def loss(v):
        w, U = js.spectrum(mesh.replace(vertices=v), k, method=method, throw=throw)
        return jnp.sum(jnp.exp(-0.1 * w)[None, :] * U**2 * weights[:, None])

    return loss


@pytest.mark.parametrize("method", METHODS)
def test_k_cutting_a_cluster_raises_or_flags(method):
    """icosphere(2), k = 3 cuts the triplet after the zero eigenvalue: no gradient exists. ``throw=True`` raises,
    eagerly and under jit; ``throw=False`` flags it in the info and warns (forward and backward)."""
    mesh = js.shapes.icosphere(2)
    C, M = js.laplacian(mesh)
    w, _, info = js.eigsh(C, M, 3, method=method, return_info=True)
    assert bool(info.split_cluster)
    np.testing.assert_allclose(info.next_eigenvalue, w[-1], rtol=1e-9)
    loss = _heat(mesh, 3, method)
    with pytest.raises(Exception, match="gradient undefined"):
        jax.block_until_ready(jax.grad(loss)(mesh.vertices))
    if method != "dense":  # the rest does not depend on the solver (one VJP): checked once, on the cheapest
        return
    with pytest.raises(Exception, match="gradient undefined"):
        jax.block_until_ready(jax.jit(jax.grad(loss))(mesh.vertices))
    eig_only = lambda v: jnp.sum(js.spectrum(mesh.replace(vertices=v), 3, method=method)[0])  # noqa: E731
    with pytest.raises(Exception, match="gradient undefined"):
        jax.block_until_ready(jax.grad(eig_only)(mesh.vertices))
    with pytest.warns(js.GradientWarning) as rec:
        g = jax.block_until_ready(jax.grad(_heat(mesh, 3, method, throw=False))(mesh.vertices))
    assert np.isfinite(np.asarray(g)).all()
    text = " ".join(str(r.message) for r in rec)
    assert "k = 3 ends inside a cluster" in text and "gradient undefined" in text
    # a loss that does not touch the cut pairs keeps its (well-defined) gradient
    first = lambda v: js.spectrum(mesh.replace(vertices=v), 3, method=method)[0][0] ** 2  # noqa: E731
    assert np.isfinite(np.asarray(jax.grad(first)(mesh.vertices))).all()


@pytest.mark.parametrize("method", METHODS)
def test_complete_cluster_k_gives_exact_gradients(method):
    mesh = js.shapes.icosphere(2)
    C, M = js.laplacian(mesh)
    k = js.complete_cluster_k(js.eigsh(C, M, 12, method="dense")[0], 3)
    assert k == 4
    w, _, info = js.eigsh(C, M, k, method=method, return_info=True)
    assert not bool(info.split_cluster)
    weights = jnp.asarray(np.random.default_rng(5).uniform(size=mesh.n_vertices))
    g = jnp.array([1.0, 0.5, 0.5, 0.5])  # constant on each cluster: the exact case of the rule (module docstring)

    def loss(v):
        w, U = js.spectrum(mesh.replace(vertices=v), k, method=method, throw=False)
        return jnp.sum(w) + jnp.sum(g[None, :] * U**2 * weights[:, None])

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", js.GradientWarning)  # converged CG, no cut: no warning
        # measured: 2e-9 relative (dense, shift-invert), 4e-9 (LOBPCG)
        _fd_check(loss, mesh.vertices, 1e-7)


def test_complete_cluster_k_checks():
    w = jnp.array([0.0, 2.0, 2.0, 2.0, 6.0, 6.0])
    assert js.complete_cluster_k(w, 1) == 1 and js.complete_cluster_k(w, 2) == 4
    with pytest.raises(ValueError, match="compute more"):
        js.complete_cluster_k(w, 5)
    with pytest.raises(ValueError, match="1 <= k"):
        js.complete_cluster_k(w, 6)


def test_unconverged_projected_cg_raises_or_warns():
    """The exact VJP's CG flag is no longer dropped: 2 iterations cannot solve it."""
    mesh = js.shapes.ellipsoid(1)
    weights = jnp.asarray(np.random.default_rng(1).uniform(size=mesh.n_vertices))

    def loss(v, throw):
        C, M = js.laplacian(mesh.replace(vertices=v))
        w, U = js.eigsh(jax.lax.stop_gradient(C), jax.lax.stop_gradient(M), 6, method="shift_invert")
        w, U = js.attach_vjp(C, M, w, U, cg_maxiter=2, throw=throw)
        return jnp.sum(U**2 * weights[:, None])

    with pytest.raises(Exception, match="did not converge"):
        jax.block_until_ready(jax.grad(loss)(mesh.vertices, True))
    with pytest.warns(js.GradientWarning, match="did not converge"):
        jax.block_until_ready(jax.grad(loss)(mesh.vertices, False))


@pytest.mark.parametrize("method", ["shift_invert", "lobpcg"])
def test_factor_key_once_per_solve(method):
    """The host factor's digest is computed once per solve (LOBPCG's loop and the backward CG reuse it), not on
    every preconditioner application (it was: one SHA-1 of all values per CG iteration)."""
    import jaxspectral._eigsh as es

    mesh = js.shapes.torus(40, 16)  # 640 vertices, eigenvalues in pairs
    C, M = js.laplacian(mesh)
    k = js.complete_cluster_k(js.eigsh(C, M, 20, method="dense")[0], 12)
    loss = _heat(mesh, k, method)
    jax.block_until_ready(jax.grad(loss)(mesh.vertices))  # compile
    before = es._FACTORS.n_digests
    jax.block_until_ready(jax.grad(loss)(mesh.vertices * 1.01))
    # shift-invert: one digest in the backward solve; LOBPCG: one before its loop, reused by the backward CG
    assert es._FACTORS.n_digests - before == 1


def test_factor_cache_under_concurrent_callbacks():
    """Four threads differentiate through the shift-invert solver at once (their callbacks, factorisations and
    solves interleave on the shared cache): the same gradients as one after the other."""
    from concurrent.futures import ThreadPoolExecutor

    base = js.shapes.icosphere(2)
    meshes = [base.replace(vertices=base.vertices * jnp.array([[1.0 + 0.1 * i, 1.0, 1.0 - 0.05 * i]]))
              for i in range(4)]
    fns = [jax.jit(jax.grad(_heat(m, 9, "shift_invert"))) for m in meshes]
    ref = [np.asarray(f(m.vertices)) for f, m in zip(fns, meshes, strict=True)]
    import jaxspectral._eigsh as es

    es._FACTORS.store.clear()
    with ThreadPoolExecutor(4) as pool:
        for _ in range(2):
            out = list(pool.map(lambda fm: np.asarray(fm[0](fm[1].vertices)), zip(fns, meshes, strict=True)))
            for a, b in zip(out, ref, strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


def test_eager_checks_are_one_device_reduction(monkeypatch):
    """Eager input checks copy nothing to the host when the input is valid (one fused reduction)."""
    C, M = js.laplacian(js.shapes.icosphere(1))
    copies = []
    real = np.asarray
    import jaxspectral._eigsh as es

    es._check_args(C, M, 4, "dense")  # compile the reduction first (tracing calls np.asarray on its own)

    monkeypatch.setattr(es.np, "asarray", lambda a, *args, **kw: copies.append(getattr(a, "shape", None))
                        or real(a, *args, **kw))
    es._check_args(C, M, 4, "dense")
    assert copies == [(6,)]
    bad = js.SymmetricSparse(M.pattern, M.diag.at[3].set(0.0), M.offdiag)
    with pytest.raises(ValueError, match="diagonal entry 3"):
        es._check_args(C, bad, 4, "dense")


def test_float32_on_a_real_scan(lion):
    """The README's float32 claim on a real mesh, outside the slow tests: eigenvalues of the float32 lion (5k
    vertices, LOBPCG in float32) within ~1e-4 of the float64 SciPy spectrum (measured 7.9e-5; shift-invert, whose
    host solve is float64, 6.6e-5: the float32 geometry sets the floor)."""
    C64, M64 = js.laplacian(lion)
    ref = _scipy_reference(C64, M64, 30)
    C, M = js.laplacian(js.Mesh(np.asarray(lion.vertices, np.float32), lion.faces, dtype=jnp.float32))
    w, U, info = js.eigsh(C, M, 30, method="lobpcg", return_info=True)
    assert w.dtype == U.dtype == jnp.float32 and bool(jnp.all(info.converged))
    np.testing.assert_allclose(np.asarray(w[1:], np.float64), ref[1:], rtol=1.2e-4)


def test_spectrum_leaves_unreferenced_vertices_out():
    """A vertex used by no face (zero mass) no longer stops spectrum: it is left out of the solve, gets zero
    eigenvector rows, and gradients flow (zero at that vertex)."""
    base = js.shapes.ellipsoid(1)
    v = np.vstack([np.asarray(base.vertices), [[3.0, 3.0, 3.0]]])
    with pytest.warns(js.MeshWarning, match="unreferenced"):
        mesh = js.Mesh(v, base.faces)
    w, U = js.spectrum(mesh, 6, method="dense")
    w0, U0 = js.spectrum(base, 6, method="dense")
    np.testing.assert_allclose(w, w0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(U[:-1], U0, atol=1e-10)
    assert float(jnp.abs(U[-1]).max()) == 0.0
    g = jax.grad(lambda x: jnp.sum(js.spectrum(mesh.replace(vertices=x), 6, method="dense")[0]))(mesh.vertices)
    assert np.isfinite(np.asarray(g)).all() and float(jnp.abs(g[-1]).max()) == 0.0


def test_host_signs_and_residuals_match_the_whole_array_versions():
    """The host's sign convention and residuals in row blocks (a diagonal mass as a vector, a shorter last block)
    equal the whole-array formulas, ties within 0.1% included."""
    import scipy.sparse

    from jaxspectral._eigsh import _host_residuals, _host_signs, _signs

    rng = np.random.default_rng(0)
    for n, p in [(10000, 37), (5, 3), (9000, 1)]:
        Y = rng.standard_normal((n, p))
        Y[123 % n, 0], Y[777 % n, 0] = 10.0, -10.005  # within 0.1%: the lower index decides
        if p > 2:
            Y[:, 2] = 0.0
            Y[4 % n, 2] = -1.0
        np.testing.assert_array_equal(_host_signs(Y, rows=1000), _signs(Y, np))
    n, k = 3000, 70
    A = scipy.sparse.random(n, n, density=0.002, random_state=0)
    C = (A + A.T + 5.0 * scipy.sparse.eye(n)).tocsr()
    d = rng.uniform(1.0, 2.0, n)
    for M in (scipy.sparse.diags(d).tocsr(), (scipy.sparse.diags(d) + 0.01 * (A + A.T)).tocsr()):
        Y, lam = rng.standard_normal((n, k)), rng.uniform(0.0, 3.0, k)
        ref = np.linalg.norm(C @ Y - (M @ Y) * lam, axis=0) / ((np.abs(lam) + 0.5) * np.linalg.norm(M @ Y, axis=0))
        np.testing.assert_allclose(_host_residuals(C, M, lam, Y, 0.5, rows=700), ref, rtol=1e-12)
