"""Shape optimisation: gradients of every loss and regulariser against central differences (float64), Adam, the
isospectral driver on a small mesh, and the round_cuber data (lumped mass, zero eigenvalue first)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.linalg

import jaxspectral as js
from jaxspectral import _optimize as jo


def _central_check(f, x, n_dirs=2, h=1e-6, rtol=1e-5, seed=0):
    g = jax.grad(f)(x)
    rng = np.random.default_rng(seed)
    for _ in range(n_dirs):
        d = jnp.asarray(rng.standard_normal(x.shape))
        fd = (f(x + h * d) - f(x - h * d)) / (2 * h)
        an = jnp.sum(g * d)
        assert abs(float(fd - an)) <= rtol * max(abs(float(an)), abs(float(fd))) + 1e-10, (float(fd), float(an))


@pytest.fixture(scope="module")
def sphere():
    m = js.shapes.icosphere(1)
    rng = np.random.default_rng(1)
    v = np.asarray(m.vertices) * (1 + 0.05 * rng.standard_normal((m.n_vertices, 1)))
    return js.Mesh(v, m.faces)


def test_spectral_losses_gradients(sphere):
    k = 8
    target = js.spectrum(js.shapes.icosphere(1), k + 1, method="dense")[0]
    times = jnp.geomspace(0.05, 1.0, 4)
    energies, sigma = js.wks_energies(target, 5)

    def eig(v):
        return js.spectrum(sphere.replace(vertices=v), k + 1, method="dense", vjp="exact")

    w0, U0 = eig(sphere.vertices * 1.02)
    C0, M0 = js.laplacian(sphere)
    h_t = js.hks(w0, U0, times)
    w_t = js.wks(w0, U0, energies, sigma)
    losses = {
        "abs": lambda v: jo.eigenvalue_loss(eig(v)[0][1:], target[1:], relative=False),
        "rel": lambda v: jo.eigenvalue_loss(eig(v)[0][1:], target[1:], relative=True),
        "flat": lambda v: jo.eigenvalue_loss(eig(v)[0][1:], target[1:], weighting="none"),
        "error": lambda v: jo.eigenvalue_error(eig(v)[0][1:], target[1:]),
        "hks": lambda v: jo.hks_loss(*eig(v), h_t, times, M0.diag),
        "wks": lambda v: jo.wks_loss(*eig(v), w_t, energies, sigma, M0.diag),
    }
    for name, f in losses.items():
        _central_check(f, sphere.vertices, rtol=1e-4 if name in ("hks", "wks") else 1e-5, seed=hash(name) % 100)


def test_regulariser_gradients(sphere):
    v0 = sphere.vertices
    faces = jnp.asarray(sphere.faces)
    C0, M0 = js.laplacian(sphere)
    rng = np.random.default_rng(2)
    v = v0 + 0.02 * jnp.asarray(rng.standard_normal(v0.shape))
    regs = {
        "smooth": lambda x: jo.laplacian_smoothness(x - v0, C0),
        "smooth_m": lambda x: jo.laplacian_smoothness(x - v0, C0, M0),
        "bilap": lambda x: jo.bilaplacian_smoothness(x - v0, C0, M0),
        "l2": lambda x: jo.l2_displacement(x - v0, M0.diag),
        "volume": lambda x: jo.volume_change(x, faces, 4.0),
        "area": lambda x: jo.area_change(x, faces, 12.0),
        # thresholds chosen so that some faces are inside the penalised range
        "flip": lambda x: jo.flip_barrier(x, faces, v0, threshold=1.02),
        "quality": lambda x: jo.quality_barrier(x, faces, threshold=0.97),
    }
    for name, f in regs.items():
        assert float(f(v)) > 0, name
        _central_check(f, v, seed=len(name))


def test_regulariser_values(sphere):
    faces = sphere.faces
    v0 = sphere.vertices
    # volume of a (finely tessellated) unit sphere, flips and quality
    fine = js.shapes.icosphere(4)
    assert abs(float(jo.signed_volume(fine.vertices, fine.faces)) - 4 / 3 * np.pi) < 0.02
    assert float(jo.flip_barrier(v0, faces, v0)) == 0.0
    mirrored = v0 * jnp.array([[-1.0, 1.0, 1.0]])
    assert float(jo.flip_barrier(mirrored, faces, v0)) > 0.5
    m = len(np.asarray(faces))
    np.testing.assert_allclose(float(jo.flip_barrier(mirrored, faces, v0, reduction="sum")),
                               m * float(jo.flip_barrier(mirrored, faces, v0)), rtol=1e-12)
    q = jo.mesh_quality(mirrored, faces, v0)
    assert q["n_flipped"] > 0 and q["n_degenerate"] == 0
    assert jo.mesh_quality(v0, faces, v0)["n_flipped"] == 0
    assert float(jnp.max(jo.triangle_quality(jnp.array([[0.0, 0, 0], [1, 0, 0], [0.5, 3**0.5 / 2, 0]]),
                                             np.array([[0, 1, 2]])))) == pytest.approx(1.0)
    d = jnp.ones_like(v0)  # a translation is perfectly smooth
    C0, M0 = js.laplacian(sphere)
    assert float(jo.laplacian_smoothness(d, C0, M0)) < 1e-20
    sched = jo.decay_schedule(100, 0.05)
    assert float(sched(0)) == pytest.approx(1.0)
    assert float(sched(50)) == pytest.approx(0.05)
    assert float(sched(90)) == pytest.approx(0.05)
    with pytest.deprecated_call():
        assert float(jo.cosine_decay(25, 100, 0.05)) == float(sched(25))


def test_deprecated_adam_aliases_match_optax():
    x = jnp.array([3.0, -2.0])
    opt = optax.adam(0.05)
    ref_state = opt.init(x)
    with pytest.deprecated_call():
        state = jo.adam_init(x)
    y = x
    for _ in range(5):
        with pytest.deprecated_call():
            upd, state = jo.adam_update(2 * x, state, 0.05)
        ref, ref_state = opt.update(2 * y, ref_state)
        np.testing.assert_allclose(upd, ref, rtol=1e-12)
        x, y = x + upd, y + ref
    x32 = jnp.ones(2, jnp.float32)  # float32 parameters stay float32 under x64 (no recompilation of a step)
    with pytest.deprecated_call():
        upd, _ = jo.adam_update(x32, jo.adam_init(x32), jnp.asarray(0.1, jnp.float32))
    assert upd.dtype == jnp.float32


@pytest.mark.parametrize(
    "method", ["shift_invert", pytest.param("lobpcg", marks=pytest.mark.slow)]
)  # dense: the planar test
def test_isospectralize_reduces_loss(method):
    src = js.shapes.icosphere(2)
    target_mesh = src.replace(vertices=src.vertices * jnp.array([[1.15, 1.0, 0.9]]))
    target = js.spectrum(target_mesh, 11, method="dense")[0]
    seen = []
    # k = 8 non-zero eigenvalues: 9 pairs end the sphere's l = 2 cluster (k = 10 cut l = 3: no gradient at step 0)
    res = jo.isospectralize(src, target, 8, 25, method=method, callback=lambda i, r: seen.append(r["loss"]))
    err = res.history.metrics["eig_error"]
    assert res.history.loss.shape == (25,) == err.shape and len(seen) == 25
    assert err[-1] < 0.5 * err[0]
    assert res.history.converged.all()
    q = jo.mesh_quality(res.mesh.vertices, src.faces, src.vertices)
    assert q["n_flipped"] == 0 and q["n_degenerate"] == 0
    if method == "lobpcg":
        assert res.history.solver_iterations[1:].mean() < res.history.solver_iterations[0] + 1


def test_planar_mesh_stays_planar_and_early_stop():
    sq = js.shapes.square(8)
    target = js.spectrum(sq.replace(vertices=sq.vertices * jnp.array([[1.2, 0.85, 1.0]])), 7, method="dense")[0]
    res = jo.isospectralize(sq, target, 6, 150, method="dense", tol=0.02)
    assert res.stopped == "tol" and res.history.metrics["eig_error"][-1] <= 0.02
    assert float(jnp.max(jnp.abs(res.mesh.vertices[:, 2]))) == 0.0
    assert jo.mesh_quality(res.mesh.vertices, sq.faces, sq.vertices)["n_flipped"] == 0


def test_round_cuber_data_convention(shared_data):
    """evals.txt starts with the zero eigenvalue and uses the lumped (barycentric) mass on unit-area meshes."""
    d = shared_data / "isospectralization"
    for name in ("round_cuber_1000", "round_cuber_out_1000"):
        v = np.loadtxt(d / name / "mesh.vert")
        f = np.loadtxt(d / name / "mesh.triv").astype(np.int64) - 1  # 1-based
        ref = np.loadtxt(d / name / "evals.txt")
        mesh = js.Mesh(v, f)
        assert abs(float(mesh.total_area) - 1.0) < 1e-5
        w = np.asarray(js.spectrum(mesh, 21, mass="lumped", method="shift_invert")[0])
        assert abs(ref[0]) < 1e-9
        assert np.max(np.abs(w[1:] / ref[1:21] - 1)) < 1e-4  # evals.txt has 5 significant digits
        wv = np.asarray(js.spectrum(mesh, 21, mass="voronoi", method="shift_invert")[0])
        assert np.mean(np.abs(wv[1:] / ref[1:21] - 1)) > 1e-3  # not the voronoi mass


def _anisotropy(vertices) -> float:
    """Ratio of the principal standard deviations of the in-plane positions (1 for a disc, a / b for an
    ellipse with semi-axes a > b), rotation invariant."""
    v = np.asarray(vertices)[:, :2]
    w = np.linalg.eigvalsh(np.cov((v - v.mean(0)).T))
    return float(np.sqrt(w[1] / w[0]))


def _perimeter(loop_vertices) -> float:
    p = np.asarray(loop_vertices)
    return float(np.sum(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)))


@pytest.mark.parametrize("method", ["shift_invert", pytest.param("lobpcg", marks=pytest.mark.slow)])
def test_isospectralize_dirichlet_disc_to_ellipse(method):
    """Cosmo et al.'s 2D setting: a planar disc deformed towards the Dirichlet spectrum of an ellipse of the same
    area (semi-axes 1.25, 0.8)."""
    disc = js.shapes.disc(6)  # 127 vertices, 91 interior
    k = 8
    ellipse = disc.replace(vertices=disc.vertices * jnp.array([[1.25, 0.8, 1.0]]))
    target = js.dirichlet_spectrum(ellipse, k, method="shift_invert")[0]
    res = jo.isospectralize(disc, target, k, 20, boundary="dirichlet", method=method)
    err = res.history.metrics["eig_error"]
    assert err[0] > 0.1 and err[-1] < 0.3 * err[0]
    assert res.evals.shape == (k,) and res.evals[0] > 0  # no zero eigenvalue: lambda_1..k matched
    assert res.history.converged.all()
    q = jo.mesh_quality(res.mesh.vertices, disc.faces, disc.vertices)
    assert q["n_flipped"] == 0 and q["n_degenerate"] == 0
    assert float(jnp.max(jnp.abs(res.mesh.vertices[:, 2]))) == 0.0
    # the boundary moves towards the ellipse's: elongated, and longer (the perimeter is a spectral invariant)
    loop = disc.boundary_loops[0]
    assert _anisotropy(res.mesh.vertices[loop]) > 1.1 * _anisotropy(disc.vertices[loop])
    p0, p1, pt = (_perimeter(m.vertices[loop]) for m in (disc, res.mesh, ellipse))
    assert p1 - p0 > 0.5 * (pt - p0)
    # the Neumann default on the same target is a different problem (and its target needs the zero eigenvalue)
    with pytest.raises(ValueError, match="need at least k = 8"):
        jo.isospectralize(disc, target[:7], k, 1, boundary="dirichlet")


def test_optimize_shape_dirichlet_loss_sees_lifted_eigenvectors():
    disc = js.shapes.disc(6)
    k, n = 8, disc.n_vertices
    bnd = js.boundary_vertices(disc.topology)

    def loss_fn(v, evals, evecs, decay):
        assert evals.shape == (k,) and evecs.shape == (n, k)  # static shapes, checked while tracing
        return evals[0], {"boundary_max": jnp.max(jnp.abs(evecs[bnd])), "lambda_1": evals[0]}

    res = jo.optimize_shape(disc, loss_fn, 4, k=k, lr=1e-2, boundary="dirichlet", method="shift_invert")
    m = res.history.metrics
    assert np.all(m["boundary_max"] == 0.0)
    assert np.all(np.diff(m["lambda_1"]) < 0)  # lambda_1 falls as the drum grows (no regulariser here)
    assert res.evals.shape == (k,)
    np.testing.assert_allclose(m["lambda_1"][0], js.dirichlet_spectrum(disc, 1, method="dense")[0][0], rtol=1e-10)


def test_boundary_option_errors():
    sphere = js.shapes.icosphere(1)
    target = jnp.arange(1.0, 12.0)
    with pytest.raises(ValueError, match="closed"):
        jo.isospectralize(sphere, target, 5, 1, boundary="dirichlet")
    with pytest.raises(ValueError, match="closed"):
        jo.optimize_shape(sphere, lambda *a: (jnp.zeros(()), {}), 1, k=3, boundary="dirichlet")
    with pytest.raises(ValueError, match="boundary must be"):
        jo.isospectralize(js.shapes.disc(3), target, 5, 1, boundary="robin")
    with pytest.raises(ValueError, match="k \\+ 1 = 11"):
        jo.isospectralize(sphere, target[:10], 10, 1)


def test_reject_flips_safeguard(sphere):
    """Pulling one vertex to the antipode flips its faces; with the safeguard no step that flips is taken."""
    v0 = sphere.vertices
    target = -v0[0]

    def loss_fn(v, evals, evecs, decay):
        d = jnp.sum((v[0] - target) ** 2)
        return d, {"dist": d}

    kw = dict(lr=0.05, decay_target=1.0)
    free = np.zeros((sphere.n_vertices, 3), bool)
    free[0] = True
    plain = jo.optimize_shape(sphere, loss_fn, 60, reject_flips=False, free=free, **kw)
    safe = jo.optimize_shape(sphere, loss_fn, 60, reject_flips=True, free=free, **kw)
    assert js.mesh_quality(plain.mesh.vertices, sphere.faces, v0)["n_flipped"] > 0
    assert js.mesh_quality(safe.mesh.vertices, sphere.faces, v0)["n_flipped"] == 0
    rejected = safe.history.metrics["rejected"]
    assert rejected.sum() > 0 and rejected[0] == 0
    # it still moved the vertex as far as it could: inward, towards the target
    assert float(safe.history.metrics["dist"][-1]) < float(safe.history.metrics["dist"][0])


def test_lobpcg_on_a_small_mesh_uses_the_clamped_block(sphere):
    """n = 42, k = 5: the default block (6 + 10 columns) needs 3 b > n; optimize_shape's cold start must use the
    same reduced block as eigsh (it raised "block size b = 16 is too large")."""
    target = js.spectrum(sphere.replace(vertices=sphere.vertices * 1.1), 6, method="dense")[0]
    res = jo.isospectralize(sphere, target, 5, 3, method="lobpcg")
    assert res.history.converged.all() and res.history.loss.shape == (3,)


def _eigenvalue_loss_fn(target, k):
    def loss_fn(v, evals, evecs, decay):
        e = jo.eigenvalue_loss(evals[1 : k + 1], target[1 : k + 1], relative=True)
        return 1e3 * e, {"eig_error": jo.eigenvalue_error(evals[1 : k + 1], target[1 : k + 1])}

    return loss_fn


def test_optax_chain_runs_under_one_compilation(sphere):
    """Any optax transformation (here clipping then Lion) through optimize_shape's jitted step: one compilation
    for the whole run, preconditioner refreshes and a second driver call included."""
    k = 5
    target = js.spectrum(sphere.replace(vertices=sphere.vertices * 1.1), k + 1, method="dense")[0]
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.lion(2e-3))
    compiles = []

    def count(name, *args, **kwargs):
        if name == "/jax/core/compile/backend_compile_duration":
            compiles.append(name)

    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        res = jo.optimize_shape(sphere, _eigenvalue_loss_fn(target, k), 12, k=k, optimizer=opt, method="lobpcg",
                                precond_every=4)
        warm = len(compiles)
        so = jo.ShapeOptimizer(sphere, _eigenvalue_loss_fn(target, k), k=k, optimizer=opt, method="lobpcg")
        step = jax.jit(so.step)
        state = so.init()
        for i in range(4):
            if i == 2:
                state = so.refresh(state)
            state, info = step(state, 0.5)
        assert step._cache_size() == 1
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    err = res.history.metrics["eig_error"]
    assert err[-1] < err[0]
    assert res.history.mesh_quality["n_flipped"].max() == 0
    assert warm > 0 and len(compiles) - warm <= 3  # the user loop: its step (one) and its host helpers only
    np.testing.assert_allclose(res.history.mesh_quality["min_quality"][0],
                               js.mesh_quality(sphere.vertices, sphere.faces)["min_quality"], rtol=1e-12)


@pytest.mark.slow
def test_default_optimizer_is_adam(sphere):
    """optimizer=None is optax.adam(lr): the same trajectory as passing it explicitly."""
    k = 4
    target = js.spectrum(sphere.replace(vertices=sphere.vertices * 1.1), k + 1, method="dense")[0]
    kw = dict(k=k, lr=1e-2, method="dense")
    a = jo.optimize_shape(sphere, _eigenvalue_loss_fn(target, k), 5, **kw)
    b = jo.optimize_shape(sphere, _eigenvalue_loss_fn(target, k), 5, optimizer=optax.adam(1e-2), **kw)
    np.testing.assert_array_equal(a.history.loss, b.history.loss)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_user_loop_init_step(dtype, sphere):
    """init / step in a user's own loop under jit, with large steps; float32 and float64."""
    mesh = sphere.replace(vertices=sphere.vertices.astype(dtype))
    k = 4
    target = js.spectrum(sphere.replace(vertices=sphere.vertices * 1.1), k + 1, method="dense")[0]
    so = jo.ShapeOptimizer(mesh, _eigenvalue_loss_fn(target.astype(dtype), k), k=k, method="dense",
                           parameterization="large_steps", optimizer=optax.adam(1e-2), large_steps_lambda=2.0)
    state = so.init()
    np.testing.assert_allclose(so.vertices(state), mesh.vertices, atol=1e-5 if dtype == jnp.float32 else 1e-12)
    step = jax.jit(so.step)
    losses = []
    for _ in range(6):
        state, info = step(state)
        losses.append(float(info.loss))
    assert step._cache_size() == 1
    assert state.params.dtype == dtype and so.vertices(state).dtype == dtype
    assert losses[-1] < losses[0] and int(state.count) == 6
    assert int(info.n_flipped) == 0 and 0 < float(info.min_quality) <= 1


def test_large_steps_lambda_continuation(sphere):
    """A lambda schedule: the driver re-expresses the positions under each new lambda (vertices unchanged, one
    factorisation per distinct value, no recompilation of the step) and records the lambda of every step. The
    continuation does not depend on the eigensolve: a loss of the positions alone keeps the test cheap."""
    from jaxspectral import _largesteps as jl

    goal = sphere.vertices * jnp.array([[1.2, 1.0, 0.9]])

    def loss_fn(v, evals, evecs, decay):
        d = jnp.mean((v - goal) ** 2)
        return d, {"dist": d}

    schedule = lambda i: 5.0 if i < 2 else 0.25  # noqa: E731
    kw = dict(parameterization="large_steps", optimizer=optax.adam(1e-2), large_steps_lambda=schedule)
    so = jo.ShapeOptimizer(sphere, loss_fn, **kw)
    state, step = so.init(), jax.jit(so.step)
    assert float(state.system.lambda_) == 5.0
    state, _ = step(state)
    v = so.vertices(state)
    n_fact = jl.N_FACTORIZATIONS[0]
    moved = so.set_large_steps_lambda(state, so.lambda_schedule(2))
    assert float(moved.system.lambda_) == 0.25 and jl.N_FACTORIZATIONS[0] == n_fact + 1
    np.testing.assert_allclose(so.vertices(moved), v, rtol=0, atol=1e-12)  # same positions, other coordinates
    assert not np.allclose(moved.params, state.params)
    assert so.set_large_steps_lambda(moved, 0.25) is moved
    moved, info = step(moved)
    assert step._cache_size() == 1 and np.isfinite(float(info.loss))
    fresh = so.set_large_steps_lambda(moved, 5.0, reset_optimizer=True)
    assert int(fresh.opt_state[0].count) == 0 and int(moved.opt_state[0].count) == 2
    res = jo.optimize_shape(sphere, loss_fn, 5, **kw)
    np.testing.assert_array_equal(res.history.metrics["large_steps_lambda"], [5.0, 5.0, 0.25, 0.25, 0.25])
    assert res.history.metrics["dist"][-1] < res.history.metrics["dist"][0]
    with pytest.raises(ValueError, match="large_steps_lambda must be >= 0"):
        so.set_large_steps_lambda(moved, -1.0)
    with pytest.raises(ValueError, match="large_steps_lambda must be >= 0"):
        jo.ShapeOptimizer(sphere, loss_fn, parameterization="large_steps", large_steps_lambda=lambda i: -1.0)
    plain = jo.ShapeOptimizer(sphere, loss_fn)
    with pytest.raises(ValueError, match="needs parameterization='large_steps'"):
        plain.set_large_steps_lambda(plain.init(), 1.0)


def test_large_steps_keeps_planar_and_fixed_vertices():
    sq = js.shapes.square(6)
    k = 4
    target = js.spectrum(sq.replace(vertices=sq.vertices * jnp.array([[1.2, 0.85, 1.0]])), k + 1, method="dense")[0]
    fixed = np.array([0, 5])
    res = jo.optimize_shape(sq, _eigenvalue_loss_fn(target, k), 8, k=k, method="dense", fixed=fixed,
                            parameterization="large_steps", large_steps_laplacian="cotangent", lr=0.05)
    assert float(jnp.max(jnp.abs(res.mesh.vertices[:, 2]))) == 0.0
    np.testing.assert_array_equal(res.mesh.vertices[fixed], sq.vertices[fixed])
    assert res.history.metrics["eig_error"][-1] < res.history.metrics["eig_error"][0]
    with pytest.raises(ValueError, match="parameterization"):
        jo.optimize_shape(sq, _eigenvalue_loss_fn(target, k), 1, k=k, parameterization="sobolev")


# -- the robust (intrinsic Delaunay) Laplacian: flips recomputed outside the jitted step ------------------------------


@pytest.fixture(scope="module")
def rough_sphere():
    """A jittered icosphere(1) (every vertex moved radially and tangentially): many intrinsic flips, which change
    as the shape moves."""
    m = js.shapes.icosphere(1)
    rng = np.random.default_rng(4)
    v = np.asarray(m.vertices) * (1 + 0.15 * rng.standard_normal((m.n_vertices, 1)))
    return js.Mesh(v + 0.08 * rng.standard_normal(v.shape), m.faces)


def _robust_evals(mesh, v, n):
    """The first ``n`` eigenvalues of the robust Laplacian at ``v`` with fresh flips (SciPy, dense)."""
    C, M = js.laplacian(mesh.replace(vertices=jnp.asarray(v)), kind="robust")
    return scipy.linalg.eigh(C.to_scipy().toarray(), M.to_scipy().toarray(), eigvals_only=True)[:n]


def test_shape_optimizer_robust_laplacian_retriangulates(rough_sphere):
    """``laplacian_kind="robust"``: the step replays the state's flips (one compilation per triangulation);
    recomputing them on the host whenever a step made them non-Delaunay keeps every evaluated operator the
    robust Laplacian of its positions (eigenvalues equal fresh flips' there)."""
    mesh, k = rough_sphere, 4
    target = js.spectrum(js.shapes.icosphere(1), k + 1, method="dense")[0]
    so = jo.ShapeOptimizer(mesh, _eigenvalue_loss_fn(target, k), k=k, optimizer=optax.adam(3e-2), method="dense",
                           laplacian_kind="robust")
    step = jax.jit(so.step)
    state = so.init()
    assert isinstance(state.triangulation, jo.StaticTriangulation)
    t0 = state.triangulation.triangulation
    assert t0 == js.intrinsic_triangulation(mesh, "robust") and t0.n_flips > 0
    n_retri, losses = 0, []
    for _ in range(2):
        v = np.asarray(so.vertices(state))
        state, info = step(state)
        losses.append(float(info.loss))
        np.testing.assert_allclose(np.asarray(info.evals), _robust_evals(mesh, v, k + 1), rtol=1e-6, atol=1e-9)
        if so.needs_retriangulation(state):
            state = so.retriangulate(state)
            n_retri += 1
            assert not so.needs_retriangulation(state)
    assert n_retri >= 1 and losses[-1] < losses[0]
    assert t0.delaunay_violations(np.asarray(so.vertices(state))) > 0  # the initial flips went stale
    with pytest.raises(ValueError, match="laplacian_kind"):
        jo.ShapeOptimizer(mesh, _eigenvalue_loss_fn(target, k), k=k, laplacian_kind="cot")
    with pytest.raises(ValueError, match="dirichlet"):
        jo.ShapeOptimizer(mesh, _eigenvalue_loss_fn(target, k), k=k, laplacian_kind="robust", boundary="dirichlet")


@pytest.mark.slow
def test_optimize_shape_robust_laplacian_policies(rough_sphere):
    """The driver's ``retriangulate`` policies: ``"auto"`` recomputes the flips when needed (reported per step),
    ``"never"`` keeps the initial ones."""
    mesh, k = rough_sphere, 4
    target = js.spectrum(js.shapes.icosphere(1), k + 1, method="dense")[0]
    loss_fn = _eigenvalue_loss_fn(target, k)
    res = jo.optimize_shape(mesh, loss_fn, 6, k=k, optimizer=optax.adam(3e-2), method="dense",
                            laplacian_kind="robust")
    retri = res.history.metrics["retriangulated"]
    assert retri.shape == (6,) and retri.sum() >= 1 and res.history.loss[-1] < res.history.loss[0]
    never = jo.optimize_shape(mesh, loss_fn, 6, k=k, optimizer=optax.adam(3e-2), method="dense",
                              laplacian_kind="robust", retriangulate="never")
    assert never.history.metrics["retriangulated"].sum() == 0
    t0 = js.intrinsic_triangulation(mesh, "robust")
    assert t0.delaunay_violations(np.asarray(never.mesh.vertices)) > 0
    every = jo.optimize_shape(mesh, loss_fn, 4, k=k, optimizer=optax.adam(3e-2), method="dense",
                              laplacian_kind="robust", retriangulate=2)
    np.testing.assert_array_equal(every.history.metrics["retriangulated"], [0, 1, 0, 1])
    with pytest.raises(ValueError, match="retriangulate"):
        jo.optimize_shape(mesh, loss_fn, 2, k=k, method="dense", laplacian_kind="robust", retriangulate=0)
