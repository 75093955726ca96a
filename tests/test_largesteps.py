"""Large-steps parameterisation (Nicolet, Jacobson & Jakob 2021): the matrix, its inverse and their gradients, the
factor reuse, uniform Adam; and, with the ``oracle`` extra (torch, largesteps), equality with the largesteps package
in float64."""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxspectral as js
from jaxspectral import _largesteps as jl


@pytest.fixture(scope="module")
def bumpy():
    m = js.shapes.icosphere(2)
    rng = np.random.default_rng(0)
    v = np.asarray(m.vertices) * (1 + 0.1 * rng.standard_normal((m.n_vertices, 1)))
    return js.Mesh(v, m.faces)


@pytest.mark.parametrize("kind", ["uniform", "cotangent"])
def test_matrix_inverse_and_gradient(bumpy, kind):
    system = jl.DifferentialSystem.build(bumpy, 7.0, laplacian_kind=kind)
    A = np.asarray(system.matrix.todense())
    np.testing.assert_allclose(A, A.T)
    assert np.linalg.eigvalsh(A).min() >= 1.0 - 1e-12  # I + lambda L with L positive semi-definite
    x = bumpy.vertices
    u = jl.to_differential(x, system)
    np.testing.assert_allclose(u, A @ np.asarray(x), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jl.from_differential(u, system), x, atol=1e-12)
    np.testing.assert_allclose(jax.jit(jl.from_differential)(u[:, 0], system), x[:, 0], atol=1e-12)
    # gradient through the solve against central differences
    w = jnp.asarray(np.random.default_rng(1).standard_normal(x.shape))

    def f(u_):
        return jnp.sum(w * jnp.sin(jl.from_differential(u_, system)))

    g = jax.grad(f)(u)
    d = jnp.asarray(np.random.default_rng(2).standard_normal(x.shape))
    h = 1e-6
    fd = (f(u + h * d) - f(u - h * d)) / (2 * h)
    np.testing.assert_allclose(float(jnp.sum(g * d)), float(fd), rtol=1e-7)
    # vmap over right-hand sides
    us = jnp.stack([u, 2 * u])
    np.testing.assert_allclose(jax.vmap(jl.from_differential, (0, None))(us, system)[1], 2 * x, atol=1e-11)


def test_uniform_laplacian_and_alpha(bumpy):
    L = jl.uniform_laplacian(bumpy)
    np.testing.assert_allclose(L @ jnp.ones(bumpy.n_vertices), 0.0)
    assert set(np.unique(np.asarray(L.diag))) == {5.0, 6.0}  # icosphere degrees
    A = jl.parameterization_matrix(bumpy, alpha=0.3)
    np.testing.assert_allclose(A.todense(), 0.7 * np.eye(bumpy.n_vertices) + 0.3 * np.asarray(L.todense()))
    C, _ = js.laplacian(bumpy)
    Ac = jl.parameterization_matrix(bumpy, 2.0, laplacian_kind="cotangent")
    np.testing.assert_allclose(Ac.todense(), np.eye(bumpy.n_vertices) + 4.0 * np.asarray(C.todense()), atol=1e-12)
    with pytest.raises(ValueError, match="alpha"):
        jl.parameterization_matrix(bumpy, alpha=1.0)
    with pytest.raises(ValueError, match="laplacian"):
        jl.parameterization_matrix(bumpy, laplacian_kind="robust")


def test_factor_reused_until_the_matrix_changes(bumpy):
    a = jl.DifferentialSystem.build(bumpy, 3.0)
    n0 = jl.N_FACTORIZATIONS[0]
    moved = bumpy.replace(vertices=bumpy.vertices * 1.3)
    b = a.refresh(moved)  # uniform: depends on the connectivity only
    c = jl.DifferentialSystem.build(bumpy, 3.0)
    assert jl.N_FACTORIZATIONS[0] == n0 and int(b.handle) == int(a.handle) == int(c.handle)
    cot = jl.DifferentialSystem.build(bumpy, 3.0, laplacian_kind="cotangent")
    same = cot.refresh(bumpy)
    assert int(same.handle) == int(cot.handle) and jl.N_FACTORIZATIONS[0] == n0 + 1
    other = cot.refresh(moved.replace(vertices=moved.vertices + 0.01 * jnp.sin(moved.vertices[:, ::-1])))
    assert int(other.handle) != int(cot.handle) and jl.N_FACTORIZATIONS[0] == n0 + 2
    with pytest.raises(ValueError, match="rows"):
        jl.from_differential(jnp.zeros((3, 3)), a)


def test_uniform_adam_update():
    opt = jl.uniform_adam(0.1)
    p = {"a": jnp.zeros(3), "b": jnp.zeros(2)}
    g = {"a": jnp.array([1.0, -0.5, 0.25]), "b": jnp.array([4.0, 2.0])}
    upd, state = opt.update(g, opt.init(p))
    # first step: m_hat = g, v_hat = g^2, so every leaf is divided by its own max |g|
    np.testing.assert_allclose(upd["a"], -0.1 * g["a"] / (1e-8 + 1.0), rtol=1e-12)
    np.testing.assert_allclose(upd["b"], -0.1 * g["b"] / (1e-8 + 4.0), rtol=1e-12)
    upd32, _ = opt.update(jnp.ones(2, jnp.float32), opt.init(jnp.zeros(2, jnp.float32)))
    assert upd32.dtype == jnp.float32


# -- oracle: the largesteps package (torch) --------------------------------------------------------------------


def _largesteps_cpu64(monkeypatch):
    """largesteps 0.2.2 hard-codes ``device='cuda'`` and float32 (``torch.float`` tensors, ``CholeskySolverF``): run
    its own code on the CPU in float64 by giving its geometry module a torch whose constructors drop the device and
    promote float32 to float64, and its solver the float64 ``CholeskySolverD`` of the same cholespy."""
    torch = pytest.importorskip("torch", reason="oracle: needs torch (pip install -e '.[oracle]', make oracle)")
    pytest.importorskip("largesteps", reason="oracle: needs largesteps (pip install -e '.[oracle]', make oracle)")
    import cholespy
    import largesteps.geometry as lg
    import largesteps.parameterize as lp
    import largesteps.solvers as lsol

    def fix(kw):
        kw.pop("device", None)
        if kw.get("dtype") is torch.float:
            kw["dtype"] = torch.float64
        return kw

    class CpuTorch(types.SimpleNamespace):
        def __getattr__(self, name):
            return getattr(torch, name)

    shim = CpuTorch(**{name: (lambda f: lambda *a, **kw: f(*a, **fix(kw)))(getattr(torch, name))
                       for name in ("ones", "arange", "sparse_coo_tensor")})
    monkeypatch.setattr(lg, "torch", shim)
    monkeypatch.setattr(lsol, "CholeskySolverF", cholespy.CholeskySolverD)
    lp._cache.clear()
    return torch, lg, lp


@pytest.mark.oracle
@pytest.mark.filterwarnings("ignore::UserWarning")  # torch.sparse.FloatTensor is deprecated (largesteps' code)
@pytest.mark.parametrize("kind", ["uniform", "cotangent"])
@pytest.mark.parametrize("lam", [0.5, 19.0])
def test_equals_largesteps(bumpy, kind, lam, monkeypatch):
    torch, lg, lp = _largesteps_cpu64(monkeypatch)
    V = torch.tensor(np.asarray(bumpy.vertices))
    F = torch.tensor(np.asarray(bumpy.faces), dtype=torch.long)
    M = lg.compute_matrix(V, F, lam, cotan=kind == "cotangent")
    assert M.dtype == torch.float64
    system = jl.DifferentialSystem.build(bumpy, lam, laplacian_kind=kind)
    Md = M.to_dense().numpy()
    assert np.abs(Md - np.asarray(system.matrix.todense())).max() <= 1e-10 * np.abs(Md).max()
    u = jl.to_differential(bumpy.vertices, system)
    np.testing.assert_allclose(u, lp.to_differential(M, V).numpy(), rtol=0, atol=1e-10)
    rng = np.random.default_rng(3)
    u_rand = rng.standard_normal(u.shape)
    ut = torch.tensor(u_rand, requires_grad=True)
    x_ls = lp.from_differential(M, ut)
    x = jl.from_differential(jnp.asarray(u_rand), system)
    np.testing.assert_allclose(x, x_ls.detach().numpy(), rtol=0, atol=1e-10)
    w = rng.standard_normal(u.shape)
    (x_ls * torch.tensor(w)).sum().backward()
    g = jax.grad(lambda u_: jnp.sum(jnp.asarray(w) * jl.from_differential(u_, system)))(jnp.asarray(u_rand))
    np.testing.assert_allclose(g, ut.grad.numpy(), rtol=0, atol=1e-10)
    alpha_ls = lg.compute_matrix(V, F, lam, alpha=0.4, cotan=kind == "cotangent").to_dense().numpy()
    ours = np.asarray(jl.parameterization_matrix(bumpy, alpha=0.4, laplacian_kind=kind).todense())
    assert np.abs(alpha_ls - ours).max() <= 1e-10 * np.abs(alpha_ls).max()


@pytest.mark.oracle
def test_uniform_adam_equals_adam_uniform():
    torch = pytest.importorskip("torch", reason="oracle: needs torch (pip install -e '.[oracle]', make oracle)")
    pytest.importorskip("largesteps", reason="oracle: needs largesteps (pip install -e '.[oracle]', make oracle)")
    from largesteps.optimize import AdamUniform

    rng = np.random.default_rng(4)
    p0 = rng.standard_normal((30, 3))
    pt = torch.tensor(p0, requires_grad=True)
    ref = AdamUniform([pt], lr=0.05, betas=(0.8, 0.99))
    opt = jl.uniform_adam(0.05, b1=0.8, b2=0.99)
    p = jnp.asarray(p0)
    state = opt.init(p)
    grad = lambda q: np.cos(3 * q) + q**3  # any non-trivial gradient field
    for _ in range(8):
        pt.grad = torch.tensor(grad(pt.detach().numpy()))
        ref.step()
        upd, state = opt.update(jnp.asarray(grad(np.asarray(p))), state)
        p = p + upd
    np.testing.assert_allclose(p, pt.detach().numpy(), rtol=0, atol=1e-12)
