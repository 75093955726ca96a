"""The host block shift-invert eigensolver (``eigsh(method="block")``, which ``"shift_invert"`` and the CPU default
``"auto"`` run for ``k >= BLOCK_MIN_K``) and the deflated
projected CG of the exact VJP: accuracy against dense references, warm starts, the ARPACK path kept as
``method="arpack"``, and the deflated solve's equality with the plain one."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse

import jaxspectral as js
from jaxspectral._block_eigsh import block_params, block_shift_invert
from jaxspectral._eigsh import HostFactorPreconditioner, default_shift
from jaxspectral._eigvjp import projected_cg


@pytest.fixture(scope="module")
def torus():
    return js.shapes.torus(30, 12)  # 360 vertices, double eigenvalues (rotational symmetry)


@pytest.fixture(scope="module")
def small_torus():
    return js.shapes.torus(20, 8)  # 160 vertices; lambda_8 = 8.64 < lambda_9 = 9.28 (k = 8 ends a cluster)


@pytest.mark.parametrize("mass", ["lumped", "fem"])
def test_host_solver_matches_dense(torus, mass):
    C, M = js.laplacian(torus, mass=mass)
    Cs, Ms = C.to_scipy(), M.to_scipy()
    ref = scipy.linalg.eigh(Cs.toarray(), Ms.toarray(), eigvals_only=True)[:21]
    r = block_shift_invert(Cs, Ms, 21, -0.01, res_shift=float(default_shift(M, C)), tol=1e-10)
    assert r.converged and r.restarts >= 1
    kept = block_params(21, 360)[0]
    assert r.evals.shape == (kept,) and r.evecs.shape == (360, kept)
    np.testing.assert_allclose(r.evals[1:21], ref[1:], rtol=1e-10)
    assert abs(r.evals[0]) < 1e-10
    U, w = r.evecs[:, :21], r.evals[:21]
    assert np.abs(U.T @ (Ms @ U) - np.eye(21)).max() < 1e-12
    res = np.linalg.norm(Cs @ U - (Ms @ U) * w, axis=0) / ((np.abs(w) + 0.1) * np.linalg.norm(Ms @ U, axis=0))
    assert res.max() < 1e-9


def test_host_solver_warm_start_needs_fewer_solves(torus):
    C, M = js.laplacian(torus)
    Cs, Ms = C.to_scipy(), M.to_scipy()
    s = float(default_shift(M, C))
    cold = block_shift_invert(Cs, Ms, 21, -0.01, res_shift=s)
    moved = torus.replace(vertices=torus.vertices * jnp.asarray([[1.0, 1.0, 1.001]]))
    C2, M2 = js.laplacian(moved)
    again = block_shift_invert(C2.to_scipy(), M2.to_scipy(), 21, -0.01, res_shift=s)
    warm = block_shift_invert(C2.to_scipy(), M2.to_scipy(), 21, -0.01, res_shift=s, x0=cold.evecs)
    assert warm.converged and again.converged
    assert warm.applied < again.applied, (warm.applied, again.applied)
    np.testing.assert_allclose(warm.evals[1:21], again.evals[1:21], rtol=1e-10)


def test_host_solver_stops_the_cycle_at_convergence(torus):
    """The convergence test inside a cycle: with room for a basis of 159 columns, the solver stops growing it
    once the wanted pairs have converged (one cycle, fewer solves), with the same pairs."""
    C, M = js.laplacian(torus)
    Cs, Ms = C.to_scipy(), M.to_scipy()
    s = float(default_shift(M, C))
    ref = block_shift_invert(Cs, Ms, 21, -0.01, res_shift=s)
    wide = block_shift_invert(Cs, Ms, 21, -0.01, res_shift=s, growth=6.0)
    mmax = block_params(21, 360, growth=6.0)[2]
    assert wide.converged and wide.restarts == 1 and wide.applied - 21 < mmax, (wide.applied, mmax)
    np.testing.assert_allclose(wide.evals[1:21], ref.evals[1:21], rtol=1e-10)


def test_eigsh_block_and_arpack_agree(torus):
    C, M = js.laplacian(torus)
    w, U, info = js.eigsh(C, M, 20, method="block", return_info=True)
    wa, Ua, infoa = js.eigsh(C, M, 20, method="arpack", return_info=True)
    np.testing.assert_allclose(w[1:], wa[1:], rtol=1e-10)
    np.testing.assert_allclose(float(info.next_eigenvalue), float(infoa.next_eigenvalue), rtol=1e-10)
    assert bool(jnp.all(info.converged)) and float(jnp.max(info.residuals)) < 1e-9
    assert info.block.shape == (360, block_params(21, 360)[0]) and int(info.iterations) >= 1
    np.testing.assert_array_equal(np.asarray(info.block[:, :20]), np.asarray(U))
    # same eigenspaces (the torus has double eigenvalues, whose bases are arbitrary): the spectral projectors
    kk = js.complete_cluster_k(w, 5)
    P, Pa = U[:, :kk] @ U[:, :kk].T, Ua[:, :kk] @ Ua[:, :kk].T
    assert float(jnp.abs(P - Pa).max()) < 1e-8 * float(jnp.abs(Pa).max())
    # "shift_invert" picks ARPACK below BLOCK_MIN_K pairs (no cycles counted, eigenvectors only) and the block
    # solver from there on
    _, _, small = js.eigsh(C, M, 20, method="shift_invert", return_info=True)
    assert int(small.iterations) == 0 and small.block.shape == (360, 20)
    from jaxspectral._eigsh import BLOCK_MIN_K

    _, _, large = js.eigsh(C, M, BLOCK_MIN_K, method="shift_invert", return_info=True)
    assert int(large.iterations) >= 1 and large.block.shape[1] > BLOCK_MIN_K
    # warm start through eigsh: the previous block as x0, same pairs
    w2, _, info2 = js.eigsh(C, M, 20, method="block", x0=info.block, return_info=True)
    np.testing.assert_allclose(w2[1:], w[1:], rtol=1e-10)
    assert bool(jnp.all(info2.converged))


def test_deflated_projected_cg_same_solution_fewer_iterations(small_torus):
    C, M = js.laplacian(small_torus)
    k = 8
    w, U, info = js.eigsh(C, M, k, method="block", return_info=True)
    rhs = jax.random.normal(jax.random.key(0), U.shape, U.dtype)
    rhs = rhs - M @ (U @ (U.T @ rhs))
    prec = HostFactorPreconditioner(C, M, jnp.asarray(0.01)).prepare()
    plain, it0, ok0 = jax.jit(lambda r: projected_cg(C, M, w, U, r, prec, 1e-10, 300))(rhs)
    deflated = jax.jit(lambda r, Z: projected_cg(C, M, w, U, r, prec, 1e-10, 300, deflation=Z))
    Z = info.block[:, k:]
    defl, it1, ok1 = deflated(rhs, Z)
    assert bool(jnp.all(ok0)) and bool(jnp.all(ok1))
    assert int(it1) < int(it0), (int(it1), int(it0))
    np.testing.assert_allclose(np.asarray(defl), np.asarray(plain), rtol=0, atol=1e-9 * float(jnp.abs(plain).max()))
    # a poor deflation space (random vectors) changes the iteration count, not the solution
    other, _, ok2 = deflated(rhs, jax.random.normal(jax.random.key(1), Z.shape, U.dtype))
    assert bool(jnp.all(ok2))
    np.testing.assert_allclose(np.asarray(other), np.asarray(plain), rtol=0, atol=1e-9 * float(jnp.abs(plain).max()))
    # the host twin that the backward pass runs with a host factor (one callback): same iterations, same solution
    host, it2, ok3 = jax.jit(lambda r, Z: prec.projected_cg(w, U, r, 1e-10, 300, Z))(rhs, Z)
    assert bool(jnp.all(ok3)) and int(it2) == int(it1)
    np.testing.assert_allclose(np.asarray(host), np.asarray(defl), rtol=0, atol=1e-9 * float(jnp.abs(plain).max()))
    # undeflated, with a zero right-hand side (a cut cluster's column): the host twin equals the JAX loop
    rhs0 = rhs.at[:, 3].set(0.0)
    plain0, _, _ = jax.jit(lambda r: projected_cg(C, M, w, U, r, prec, 1e-10, 300))(rhs0)
    host0, _, ok4 = jax.jit(lambda r: prec.projected_cg(w, U, r, 1e-10, 300))(rhs0)
    assert bool(jnp.all(ok4)) and float(jnp.abs(host0[:, 3]).max()) == 0.0
    np.testing.assert_allclose(np.asarray(host0), np.asarray(plain0), rtol=0,
                               atol=1e-9 * float(jnp.abs(plain).max()))


@pytest.mark.slow  # ~9 s (two compiled gradients); the solver-independent VJP is checked in test_eigsh.py
def test_eigenvector_gradient_same_as_arpack_path(small_torus):
    """The exact VJP with the forward's factor and the guard vectors deflated: same gradient as the ARPACK path
    (undeflated CG on the default-shift factor)."""
    times = jnp.asarray([0.01, 0.1])

    def loss(v, method):
        w, U = js.spectrum(small_torus.replace(vertices=v), 8, method=method)
        return jnp.sum(js.hks(w, U, times) ** 2)

    g = jax.grad(loss)(small_torus.vertices, "block")
    ga = jax.grad(loss)(small_torus.vertices, "arpack")
    assert float(jnp.linalg.norm(g - ga) / jnp.linalg.norm(ga)) < 1e-8


def test_host_shift_invert_matches_arpack(torus):
    from jaxspectral._eigsh import arpack_shift_invert, host_shift_invert

    C, M = js.laplacian(torus)
    w, U = host_shift_invert(C.to_scipy(), M.to_scipy(), 20, -0.01)
    wa, _ = arpack_shift_invert(C.to_scipy(), M.to_scipy(), 20, -0.01)
    assert w.shape == (20,) and U.shape == (360, 20)
    np.testing.assert_allclose(w[1:], wa[1:], rtol=1e-10)
    with pytest.raises(ValueError, match="sigma must be negative"):
        host_shift_invert(C.to_scipy(), M.to_scipy(), 20, 0.5)


def test_last_step_layouts_agree(torus, monkeypatch):
    """The last step's solves in the basis's free columns (column groups) and in new arrays (no free columns)
    give the same pairs; the in-place Ritz rotation equals the product it replaces."""
    import jaxspectral._block_eigsh as B

    C, M = js.laplacian(torus, mass="lumped")
    Cs, Ms = C.to_scipy().tocsr(), M.to_scipy().tocsr()
    shift = float(js.default_shift(M, C))
    ref = B.block_shift_invert(Cs, Ms, 21, -0.01, res_shift=shift)
    monkeypatch.setattr(B, "_GROUP", 7)  # several groups, one of them narrower
    grouped = B.block_shift_invert(Cs, Ms, 21, -0.01, res_shift=shift)
    monkeypatch.setattr(B, "_GROUP", 10**6)  # never enough free columns: new arrays
    fresh = B.block_shift_invert(Cs, Ms, 21, -0.01, res_shift=shift)
    for r in (grouped, fresh):
        np.testing.assert_allclose(r.evals, ref.evals, rtol=1e-12, atol=1e-12)
        Y = r.evecs[:, :21]
        res = np.linalg.norm(Cs @ Y - (Ms @ Y) * r.evals[:21], axis=0) / (r.evals[:21] + shift)
        assert np.max(res / np.linalg.norm(Ms @ Y, axis=0)) < 1e-9
        np.testing.assert_allclose(Y.T @ Ms @ Y, np.eye(21), atol=1e-12)
    rng = np.random.default_rng(0)
    V = np.asfortranarray(rng.standard_normal((5000, 40)))
    S = rng.standard_normal((30, 12))
    want = V[:, :30] @ S
    d = rng.uniform(0.5, 2.0, 5000)  # coordinates u = d^(1/2) v of a lumped mass: ||M v|| = ||d^(1/2) u||
    my = B._rotate(V, S, 30, 12, B._Space(scipy.sparse.diags(d).tocsr(), None))
    np.testing.assert_allclose(V[:, :12], want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(my, np.linalg.norm(want * np.sqrt(d)[:, None], axis=0), rtol=1e-12)
    R = B._as_rows(V, 12, 3)
    R[:] = 1.5
    assert R.flags.c_contiguous and np.all(V[:, 12:15] == 1.5)


def test_blas_threads_restored_after_a_solve(torus, monkeypatch):
    """The solver runs its small products on one BLAS thread and its tall ones on the configured count; the
    configured count is what remains after the call, also when it raises."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    import jaxspectral._block_eigsh as B

    C, M = js.laplacian(torus, mass="lumped")
    Cs, Ms = C.to_scipy().tocsr(), M.to_scipy().tocsr()
    ctl = threadpoolctl.ThreadpoolController()
    if not ctl.select(user_api="blas").lib_controllers:
        pytest.skip("no BLAS that threadpoolctl controls")

    def threads():
        return ctl.select(user_api="blas").lib_controllers[0].get_num_threads()

    wide, narrow = [], []
    real_tn, real_op = B._tn.__wrapped__, B._Space.op

    def spy_tn(X, Y):
        wide.append(threads())
        return real_tn(X, Y)

    def spy_op(self, U, out=None):
        narrow.append(threads())
        return real_op(self, U, out=out)

    with threadpoolctl.threadpool_limits(2, user_api="blas"):
        B.block_shift_invert(Cs, Ms, 21, -0.01, res_shift=1.0)
        assert threads() == 2
        with monkeypatch.context() as m:
            m.setattr(B, "_tn", B._wide(spy_tn))
            m.setattr(B._Space, "op", spy_op)
            B.block_shift_invert(Cs, Ms, 21, -0.01, res_shift=1.0)
        assert wide and set(wide) == {2}
        assert narrow and set(narrow) == {1}
        with pytest.raises(ValueError):  # a warm start of the wrong height fails inside the solve
            B.block_shift_invert(Cs, Ms, 21, -0.01, res_shift=1.0, x0=np.zeros((3, 2)))
        assert threads() == 2


def test_host_cg_products_write_in_place():
    """The host CG's products: CSR (matrix or array) and other sparse formats into a given output, and the
    in-place ``x -= B s`` on C-ordered blocks."""
    import scipy.sparse

    from jaxspectral._host_cg import _matmul_into, _sub_left

    rng = np.random.default_rng(0)
    A = scipy.sparse.random(300, 300, density=0.05, format="csr", random_state=0) + scipy.sparse.eye(300)
    x = rng.standard_normal((300, 7))
    for B in (scipy.sparse.csr_matrix(A), scipy.sparse.csr_array(A), A.tocsc()):
        out = np.full((300, 7), np.nan)
        assert _matmul_into(B, x, out) is out
        np.testing.assert_allclose(out, A @ x, rtol=1e-13, atol=1e-13)
    U, s = rng.standard_normal((300, 5)), rng.standard_normal((5, 7))
    y = x.copy()
    _sub_left(y, U, s)
    np.testing.assert_allclose(y, x - U @ s, rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("mass", ["lumped", "fem"])
def test_host_threads_give_the_same_pairs(torus, mass, monkeypatch):
    """Several host threads (row parts of the tall products, column chunks of the solves) give the pairs of one
    thread: the same eigenvalues to round-off and the same vectors up to sign."""
    import jaxspectral._block_eigsh as B

    C, M = js.laplacian(torus, mass=mass)
    Cs, Ms = C.to_scipy().tocsr(), M.to_scipy().tocsr()
    monkeypatch.setattr(B, "_PAR_MIN_ROWS", 0)  # the torus is far below the size where they start
    monkeypatch.setattr(B, "_PAR_MIN_WORK", 0)
    seen = []
    real_run = B._run

    def spy_run(parts, fn):
        seen.append(len(parts))
        return real_run(parts, fn)

    monkeypatch.setattr(B, "_run", spy_run)
    out = {}
    for t in ("1", "3"):
        monkeypatch.setenv("JAXSPECTRAL_SOLVE_THREADS", t)
        seen.clear()
        out[t] = B.block_shift_invert(Cs, Ms, 21, -0.01, res_shift=1.0, tol=1e-10)
        assert set(seen) == {int(t)}
    a, b = out["1"], out["3"]
    assert a.converged and b.converged and a.applied == b.applied
    np.testing.assert_allclose(b.evals[1:21], a.evals[1:21], rtol=1e-11)
    # the torus's double eigenvalues: compare the spanned subspaces of the 21 wanted vectors
    P = a.evecs[:, :21].T @ (Ms @ b.evecs[:, :21])
    np.testing.assert_allclose(np.linalg.svd(P, compute_uv=False), 1.0, atol=1e-8)


@pytest.mark.parametrize("mass", ["lumped", "fem"])
def test_host_cg_row_parts_same_solution(torus, mass):
    """The host CG with its products in row parts on several threads: the iterations and solution of one thread
    (deflated and not, a zero column included)."""
    from jaxspectral._eigsh import _Diagonal
    from jaxspectral._factor import factorize_spd
    from jaxspectral._host_cg import projected_cg_host

    C, M = js.laplacian(torus, mass=mass)
    Cs, Ms = C.to_scipy().tocsr(), M.to_scipy().tocsr()
    r = block_shift_invert(Cs, Ms, 16, -0.01, res_shift=1.0, tol=1e-10)
    gaps = np.diff(r.evals[:16]) / r.evals[1:16]
    k = 10 + int(np.argmax(gaps[9:] > 0.01))  # the torus's pairs come in clusters: k ends one
    lam, U, Z = r.evals[:k], np.ascontiguousarray(r.evecs[:, :k]), np.ascontiguousarray(r.evecs[:, k:])
    rng = np.random.default_rng(0)
    rhs = rng.standard_normal(U.shape)
    rhs -= Ms @ (U @ (U.T @ rhs))
    rhs[:, 5] = 0.0
    f = factorize_spd((Cs + 0.01 * Ms).tocsr())
    Mh = _Diagonal(Ms.diagonal()) if mass == "lumped" else Ms
    for defl in (None, Z):
        ref, it1, ok1 = projected_cg_host(Cs, Mh, lam, U, rhs, f.solve, 1e-10, 300, defl, threads=1)
        for t in (2, 3):
            got, it2, ok2 = projected_cg_host(Cs, Mh, lam, U, rhs, f.solve, 1e-10, 300, defl, threads=t)
            assert it2 == it1 and ok2.all() and ok1.all()
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
            assert not got[:, 5].any()


def test_far_ranges_cover_the_coefficients_above_eta():
    """The column ranges (whole blocks) that hold every coefficient of ``W R^{-1}`` above ``eta``, merged when less
    than two blocks apart; none when all are below."""
    from jaxspectral._block_eigsh import _far_ranges

    b, m = 4, 40
    h = np.full((m, b), 1e-14)
    R = np.diag([1.0, 2.0, 0.5, 1.0])  # W R^{-1} scales the columns by 1, 1/2, 2, 1
    assert _far_ranges(h, R, 1e-12, b) == []
    h[1, 2] = 1e-12  # 2e-12 after the scaling: block 0
    h[9, 1] = 3e-12  # 1.5e-12: block 2, merged with block 0 (one block between)
    h[30, 0] = 1e-11  # block 7
    assert _far_ranges(h, R, 1e-12, b) == [(0, 12), (28, 32)]
    h[13, 1] = 1.9e-12  # 0.95e-12 after the scaling: below eta
    assert _far_ranges(h, R, 1e-12, b) == [(0, 12), (28, 32)]


@pytest.mark.parametrize("mass", ["lumped", "fem"])
def test_measured_orthogonalisation_reads_less_same_pairs(mass, monkeypatch):
    """Blocks whose far coefficients are below eta keep them (one read of the basis instead of two), others subtract
    only the column ranges above it: the same pairs as subtracting against the whole basis every time, with
    fewer columns read, and the returned vectors M-orthonormal."""
    import jaxspectral._block_eigsh as B

    mesh = js.shapes.icosphere(4)  # 2562 vertices: a basis of 300+ columns
    C, M = js.laplacian(mesh, mass=mass)
    Cs, Ms = C.to_scipy().tocsr(), M.to_scipy().tocsr()
    shift = float(js.default_shift(M, C))
    reads = []
    real_sub = B._sub_mul

    def spy_sub(W, X, h):
        if X.shape[1] > 2 * W.shape[1]:  # not the first pass against the last two blocks
            reads[-1] += X.shape[1]
        return real_sub(W, X, h)

    monkeypatch.setattr(B, "_sub_mul", spy_sub)
    out = {}
    for eta_max in (1e-300, B._ETA_MAX):  # subtract everything, then the default
        monkeypatch.setattr(B, "_ETA_MAX", eta_max)
        reads.append(0)
        out[eta_max] = B.block_shift_invert(Cs, Ms, 81, -0.01, res_shift=shift, tol=1e-10)
    full, measured = out[1e-300], out[B._ETA_MAX]
    assert full.converged and measured.converged
    assert reads[1] < 0.6 * reads[0], reads
    np.testing.assert_allclose(measured.evals[:81], full.evals[:81], rtol=1e-11, atol=1e-12)
    U, w = measured.evecs[:, :81], measured.evals[:81]
    assert np.abs(U.T @ (Ms @ U) - np.eye(81)).max() < 1e-12
    res = np.linalg.norm(Cs @ U - (Ms @ U) * w, axis=0) / ((np.abs(w) + shift) * np.linalg.norm(Ms @ U, axis=0))
    assert res.max() < 1e-9


def test_cycle_ended_early_restarts_and_converges(torus, monkeypatch):
    """A probe that ends a cycle before the wanted pairs have converged (forced here: its first call says they
    have) leads to a thick restart from that point, with the probes covering all wanted pairs from then on; the
    pairs are those of the dense solver."""
    import jaxspectral._block_eigsh as B

    C, M = js.laplacian(torus, mass="lumped")
    Cs, Ms = C.to_scipy().tocsr(), M.to_scipy().tocsr()
    ref = scipy.linalg.eigh(Cs.toarray(), Ms.toarray(), eigvals_only=True)[:21]
    real_update = B._Probe.update
    probes = []

    def early(self, m, res):
        probes.append(self)
        if len(probes) == 1:
            real_update(self, m, res)
            return True  # the first probe ends the cycle whatever the residuals
        return real_update(self, m, res)

    monkeypatch.setattr(B._Probe, "update", early)
    r = B.block_shift_invert(Cs, Ms, 21, -0.01, res_shift=float(default_shift(M, C)), tol=1e-10, growth=2.5)
    assert probes and probes[0].wide  # the forced cycle's full test failed: all wanted pairs probed after it
    assert r.converged and r.restarts >= 2
    np.testing.assert_allclose(r.evals[1:21], ref[1:], rtol=1e-10)
