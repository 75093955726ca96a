"""The functional-map layer and the losses of deep functional maps: exact minimiser, solvers agree, analytic cases,
gradients through the layer against central differences, and (oracle extra) equality with geomfum's
``ForwardFunctionalMap`` and transcriptions of DiffusionNet's and ULRSSM's layers in torch."""

from __future__ import annotations

from types import SimpleNamespace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import jaxspectral as js
from jaxspectral.nn import _losses as L
from jaxspectral.nn._fmap_layer import FmapLayer, SpectralBasis, fmaps_from_features, regularized_fmap

K = 12
#: the layer as one compiled program (eager calls would compile every primitive on its own)
jit_fmaps = eqx.filter_jit(fmaps_from_features)
_jit_call = eqx.filter_jit(lambda layer, *args: layer(*args))


def _basis(mesh, k=K + 4, dtype=jnp.float64):
    mesh = mesh.replace(vertices=jnp.asarray(mesh.vertices, dtype))
    evals, evecs = js.spectrum(mesh, k)
    mass = js.mass_matrix(mesh.vertices, mesh.topology).diag
    return SpectralBasis(jnp.maximum(evals, 0.0), evecs, mass)


@pytest.fixture(scope="module")
def pair():
    """A sphere and an ellipsoid with the same connectivity (vertex i matches vertex i), their bases and xyz."""
    x, y = js.shapes.icosphere(2), js.shapes.ellipsoid(2, radii=(1.0, 0.8, 0.6))
    return SimpleNamespace(mesh_x=x, mesh_y=y, bx=_basis(x), by=_basis(y), vx=jnp.asarray(x.vertices),
                           vy=jnp.asarray(y.vertices))


class TinyNet(eqx.Module):
    """A stand-in feature extractor (per-vertex MLP on xyz, smooth), for tests that do not need DiffusionNet."""

    mlp: eqx.nn.MLP

    def __init__(self, out=24, *, key):
        self.mlp = eqx.nn.MLP(3, out, 16, 2, activation=jnp.tanh, key=key)

    def __call__(self, v):
        return jax.vmap(self.mlp)(v)


@pytest.fixture(scope="module")
def net():
    return TinyNet(key=jax.random.PRNGKey(0))


def _features(seed, n, p=24):
    return jax.random.normal(jax.random.PRNGKey(seed), (n, p))


# -- the layer -------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mask", ["standard", "resolvent"])
def test_rows_solve_is_the_minimiser(pair, mask):
    F, G = _features(1, pair.vx.shape[0]), _features(2, pair.vy.shape[0])
    lam = 1e-3 if mask == "standard" else 100.0
    C_xy, C_yx = jit_fmaps(F, G, pair.bx, pair.by, k=K, lam=lam, mask=mask)
    A = pair.bx.evecs[:, :K].T @ (pair.bx.mass[:, None] * F)
    B = pair.by.evecs[:, :K].T @ (pair.by.mass[:, None] * G)
    D = js.laplacian_mask(pair.bx.evals[:K], pair.by.evals[:K], mask)

    def energy(C, A, B, D):
        return jnp.sum((C @ A - B) ** 2) + lam * jnp.sum(D * C**2)

    g = jax.grad(energy)(C_xy, A, B, D)
    assert float(jnp.abs(g).max()) < 1e-10 * float(jnp.abs(B).max())  # stationary point of a convex quadratic
    Dt = js.laplacian_mask(pair.by.evals[:K], pair.bx.evals[:K], mask)
    assert float(jnp.abs(jax.grad(energy)(C_yx, B, A, Dt)).max()) < 1e-10 * float(jnp.abs(A).max())
    # row i by its own (k, k) solve
    i = 5
    row = np.linalg.solve(np.asarray(A @ A.T + lam * jnp.diag(D[i])), np.asarray(B @ A.T)[i])
    np.testing.assert_allclose(np.asarray(C_xy[i]), row, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("solver", ["closed_form", "implicit"])
def test_solvers_agree(pair, solver):
    F, G = _features(3, pair.vx.shape[0]), _features(4, pair.vy.shape[0])
    ref = _jit_call(FmapLayer(k=K, lam=100.0, mask="resolvent"), F, G, pair.bx, pair.by)
    out = _jit_call(FmapLayer(k=K, lam=100.0, mask="resolvent", solver=solver), F, G, pair.bx, pair.by)
    tol = 1e-12 if solver == "closed_form" else 1e-6
    for a, b in zip(ref, out, strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=tol * float(jnp.abs(a).max()))


def test_identical_shapes_give_the_identity(pair):
    """Same shape, same features, a mask with a zero diagonal: ``C = I`` has zero energy, so it is the map."""
    F = _features(5, pair.vx.shape[0])
    C_xy, C_yx = _jit_call(FmapLayer.diffusionnet(k=K), F, F, pair.bx, pair.bx)
    np.testing.assert_allclose(np.asarray(C_xy), np.eye(K), atol=1e-9)
    np.testing.assert_allclose(np.asarray(C_yx), np.eye(K), atol=1e-9)


def test_zero_mass_padding_changes_nothing(pair):
    F, G = _features(6, pair.vx.shape[0]), _features(7, pair.vy.shape[0])
    ref = _jit_call(FmapLayer.ulrssm(k=K), F, G, pair.bx, pair.by)
    pad = 10
    bxp = SpectralBasis(pair.bx.evals, jnp.pad(pair.bx.evecs, ((0, pad), (0, 0))), jnp.pad(pair.bx.mass, (0, pad)))
    Fp = jnp.concatenate([F, 5.0 * jnp.ones((pad, F.shape[1]))])  # junk features on padding
    out = _jit_call(FmapLayer.ulrssm(k=K), Fp, G, bxp, pair.by)
    for a, b in zip(ref, out, strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-12, atol=1e-12)
    P = L.soft_correspondence(Fp, G, bxp.mass)
    assert float(jnp.abs(P[:, -pad:]).max()) == 0.0
    np.testing.assert_allclose(np.asarray(P.sum(1)), 1.0, rtol=1e-12)


def test_float32(pair):
    bx = SpectralBasis(*(jnp.asarray(a, jnp.float32) for a in pair.bx))
    by = SpectralBasis(*(jnp.asarray(a, jnp.float32) for a in pair.by))
    F, G = _features(8, bx.evecs.shape[0]).astype(jnp.float32), _features(9, by.evecs.shape[0]).astype(jnp.float32)
    C_xy, C_yx = _jit_call(FmapLayer.ulrssm(k=K), F, G, bx, by)
    ref = _jit_call(FmapLayer.ulrssm(k=K), F.astype(jnp.float64), G.astype(jnp.float64), pair.bx, pair.by)[0]
    assert C_xy.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(C_yx)))
    np.testing.assert_allclose(np.asarray(C_xy), np.asarray(ref), atol=1e-3 * float(jnp.abs(ref).max()))
    total, _ = L.unsupervised_loss(C_xy, C_yx, F, G, bx, by)
    assert total.dtype == jnp.float32 and bool(jnp.isfinite(total))


def test_bad_input(pair):
    F, G = _features(1, pair.vx.shape[0]), _features(2, pair.vy.shape[0])
    with pytest.raises(ValueError, match="differ in width: 24 and 5"):
        fmaps_from_features(F, G[:, :5], pair.bx, pair.by, k=K)
    with pytest.raises(ValueError, match="features of shape y have shape"):
        fmaps_from_features(F, G[:-1], pair.bx, pair.by, k=K)
    with pytest.raises(ValueError, match="k = 40 needs 40 eigenpairs; shape x has 16"):
        fmaps_from_features(F, G, pair.bx, pair.by, k=40)
    with pytest.raises(ValueError, match="unknown solver 'lu'"):
        FmapLayer(solver="lu")
    with pytest.raises(ValueError, match="unknown solver"):
        regularized_fmap(F[:K].T, G[:K].T, jnp.zeros((24, 24)), 1.0, solver="lu")
    with pytest.raises(ValueError, match="every loss weight is 0"):
        L.unsupervised_loss(jnp.eye(K), jnp.eye(K), F, G, pair.bx, pair.by, bijectivity=0, orthonormality=0,
                            coupling=0)


# -- losses: values ---------------------------------------------------------------------------------------------------


def test_loss_values(pair):
    rng = np.random.default_rng(0)
    C12, C21 = rng.normal(size=(K, K)), rng.normal(size=(K, K))
    eye = np.eye(K)
    assert np.isclose(float(L.bijectivity_loss(C12, C21)),
                      np.sum((C12 @ C21 - eye) ** 2) + np.sum((C21 @ C12 - eye) ** 2))
    assert np.isclose(float(L.orthonormality_loss(C12, C21)),
                      np.sum((C12.T @ C12 - eye) ** 2) + np.sum((C21.T @ C21 - eye) ** 2))
    ex, ey = np.asarray(pair.bx.evals[:K]), np.asarray(pair.by.evals[:K])
    lap = np.sum((C12 @ np.diag(ex) - np.diag(ey) @ C12) ** 2) + np.sum((C21 @ np.diag(ey) - np.diag(ex) @ C21) ** 2)
    assert np.isclose(float(L.laplacian_commutativity_loss(C12, C21, pair.bx.evals, pair.by.evals)), lap)
    # identity correspondence of the ellipsoid and the sphere: its ground-truth map equals the projection
    gt = L.ground_truth_fmap(jnp.arange(pair.vy.shape[0]), pair.bx, pair.by, K)
    ref = pair.by.evecs[:, :K].T @ (pair.by.mass[:, None] * pair.bx.evecs[:, :K])
    np.testing.assert_allclose(np.asarray(gt), np.asarray(ref), rtol=1e-12)
    assert float(L.fmap_supervision_loss(gt, gt)) == 0.0


def test_coupling_loss_of_a_hard_identity(pair):
    """Features that identify vertices exactly (one-hot) and a tiny temperature: the soft map is the identity
    permutation and the coupling term is ``||C - C_gt||^2`` with the ground-truth map of that permutation."""
    n = pair.vx.shape[0]
    onehot = jnp.eye(n)
    C = jnp.zeros((K, K))
    gt_xy = L.ground_truth_fmap(jnp.arange(n), pair.bx, pair.by, K)
    gt_yx = L.ground_truth_fmap(jnp.arange(n), pair.by, pair.bx, K)
    val = L.coupling_loss(C, C, onehot, onehot, pair.bx, pair.by, temperature=1e-3)
    np.testing.assert_allclose(float(val), float(jnp.sum(gt_xy**2) + jnp.sum(gt_yx**2)), rtol=1e-10)


def test_soft_geodesic_loss_of_a_hard_map(pair):
    n = pair.vx.shape[0]
    dist = js.geodesic_distances(pair.mesh_x, np.arange(n))
    p2p = np.roll(np.arange(n), 3)
    P = jax.nn.one_hot(p2p, n)
    gt = jnp.arange(n)
    err = js.geodesic_error(pair.mesh_x, p2p, np.arange(n)) * np.sqrt(float(pair.mesh_x.total_area))
    np.testing.assert_allclose(float(L.soft_geodesic_loss(P, jnp.asarray(dist), gt)), err, rtol=1e-10)


# -- losses: gradients through the layer and the network against central differences ---------------------------------


def _loss_cases(pair):
    n = pair.vx.shape[0]
    dist = jnp.asarray(js.geodesic_distances(pair.mesh_x, np.arange(n)))
    gt = jnp.arange(n)
    C_gt = L.ground_truth_fmap(gt, pair.bx, pair.by, K)
    bx, by = pair.bx, pair.by
    return {
        "orthonormality": lambda Cxy, Cyx, F, G: L.orthonormality_loss(Cxy, Cyx),
        "bijectivity": lambda Cxy, Cyx, F, G: L.bijectivity_loss(Cxy, Cyx),
        "laplacian": lambda Cxy, Cyx, F, G: L.laplacian_commutativity_loss(Cxy, Cyx, bx.evals, by.evals),
        "descriptor_preservation": lambda Cxy, Cyx, F, G: L.descriptor_preservation_loss(
            Cxy, Cyx, pair.vx, pair.vy, bx, by),
        "descriptor_commutativity": lambda Cxy, Cyx, F, G: L.descriptor_commutativity_loss(
            Cxy, Cyx, pair.vx, pair.vy, bx, by),
        "coupling": lambda Cxy, Cyx, F, G: L.coupling_loss(Cxy, Cyx, F, G, bx, by),
        "supervised": lambda Cxy, Cyx, F, G: L.fmap_supervision_loss(Cxy, C_gt),
        "soft_geodesic": lambda Cxy, Cyx, F, G: L.soft_geodesic_loss(L.soft_correspondence(F, G, bx.mass), dist, gt,
                                                                     by.mass),
        "unsupervised": lambda Cxy, Cyx, F, G: L.unsupervised_loss(Cxy, Cyx, F, G, bx, by, laplacian=1e-3)[0],
    }


def _check_fd(pair, net, layer, cases):
    """Reverse-mode gradients (one Jacobian row per loss) against central differences along a random direction."""
    params, static = eqx.partition(net, eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)
    losses = _loss_cases(pair)

    def f(flat):
        model = eqx.combine(unravel(flat), static)
        F, G = model(pair.vx), model(pair.vy)
        Cxy, Cyx = layer(F, G, pair.bx, pair.by)
        return jnp.stack([losses[c](Cxy, Cyx, F, G) for c in cases])

    jac = jax.jit(jax.jacrev(f))(flat)  # (cases, params)
    v = jax.random.normal(jax.random.PRNGKey(11), flat.shape)
    eps = 1e-6
    f = jax.jit(f)
    fd = (f(flat + eps * v) - f(flat - eps * v)) / (2 * eps)
    an = jac @ v
    val = f(flat)
    for i, case in enumerate(cases):
        assert bool(jnp.isfinite(an[i])) and abs(float(an[i])) > 0, case
        np.testing.assert_allclose(float(an[i]), float(fd[i]), rtol=2e-6, atol=1e-9 * abs(float(val[i])),
                                   err_msg=case)


def test_loss_gradients_match_central_differences(pair, net):
    _check_fd(pair, net, FmapLayer.ulrssm(k=K), tuple(_loss_cases(pair)))


def _jacobian(pair, net, layer, cases):
    params, static = eqx.partition(net, eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)
    losses = _loss_cases(pair)

    def f(flat):
        model = eqx.combine(unravel(flat), static)
        F, G = model(pair.vx), model(pair.vy)
        Cxy, Cyx = layer(F, G, pair.bx, pair.by)
        return jnp.stack([losses[c](Cxy, Cyx, F, G) for c in cases])

    return jax.jit(jax.jacrev(f))(flat)


@pytest.mark.slow
def test_gradients_through_other_solvers(pair, net):
    """The library's closed form (autodiff of its solves) and fit_fmap (implicit differentiation at the converged
    L-BFGS solution) give the rows solver's gradients, which match central differences above."""
    cases = ("bijectivity", "coupling")
    ref = _jacobian(pair, net, FmapLayer.ulrssm(k=K), cases)
    for solver, tol in (("closed_form", 1e-10), ("implicit", 1e-6)):
        jac = _jacobian(pair, net, FmapLayer.ulrssm(k=K, solver=solver), cases)
        np.testing.assert_allclose(np.asarray(jac), np.asarray(ref), atol=tol * float(jnp.abs(ref).max()),
                                   err_msg=solver)


# -- oracles (torch): geomfum's ForwardFunctionalMap, DiffusionNet's and ULRSSM's layers ------------------------------


def _torch_geomfum():
    """torch and geomfum's layer module; the tests that call this take the ``geomfum_pytorch`` fixture (geomfum
    imported with its pytorch array backend, conftest.py)."""
    torch = pytest.importorskip("torch", reason="needs the oracle extra (make oracle)")
    geomfum_ffm = pytest.importorskip("geomfum.forward_functional_map", reason="needs the oracle extra (make oracle)")
    import gsops.backend

    assert "pytorch" in gsops.backend.__name__, gsops.backend.__name__
    return torch, geomfum_ffm


def _torch_inputs(torch, pair, seed):
    F, G = _features(seed, pair.vx.shape[0]), _features(seed + 1, pair.vy.shape[0])
    t = lambda a: torch.as_tensor(np.array(a), dtype=torch.float64)  # noqa: E731
    ev_x, ev_y = t(pair.bx.evals[:K]), t(pair.by.evals[:K])
    trans_x = t(pair.bx.evecs[:, :K].T * pair.bx.mass[None, :])  # Phi^T M, as the references' evecs_trans
    trans_y = t(pair.by.evecs[:, :K].T * pair.by.mass[None, :])
    return F, G, t(F), t(G), ev_x, ev_y, trans_x, trans_y


@pytest.mark.oracle
def test_equals_geomfum_forward_functional_map(pair, geomfum_pytorch):
    torch, ffm = _torch_geomfum()
    F, G, tF, tG, ev_x, ev_y, trans_x, trans_y = _torch_inputs(torch, pair, 20)

    def mesh(evals, trans):  # geomfum's TriangleMesh as its layer uses it: basis.vals and basis.project (D, n)
        return SimpleNamespace(basis=SimpleNamespace(vals=evals, project=lambda d: (trans @ d.T).T))

    layer = ffm.ForwardFunctionalMap(lmbda=100, resolvent_gamma=0.5)  # ULRSSM's setting
    ref_xy, ref_yx = layer(mesh(ev_x, trans_x), mesh(ev_y, trans_y), tF.T, tG.T)
    C_xy, C_yx = FmapLayer.ulrssm(k=K)(F, G, pair.bx, pair.by)
    np.testing.assert_allclose(np.asarray(C_xy), ref_xy.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(C_yx), ref_yx.numpy(), rtol=0, atol=1e-10)
    # geomfum's own defaults (lmbda 1e3, gamma 1)
    ref_xy, _ = ffm.ForwardFunctionalMap()(mesh(ev_x, trans_x), mesh(ev_y, trans_y), tF.T, tG.T)
    C_xy, _ = FmapLayer(k=K, lam=1e3, mask="resolvent", gamma=1.0)(F, G, pair.bx, pair.by)
    np.testing.assert_allclose(np.asarray(C_xy), ref_xy.numpy(), rtol=0, atol=1e-10)


def _reference_rows(torch, feat_x, feat_y, trans_x, trans_y, mask, lam):
    """The row loop of DiffusionNet's ``compute_correspondence`` / ULRSSM's ``RegularizedFMNet`` (batch 1):
    ``A = Phi_x^T M F``, ``B = Phi_y^T M G``, ``C_i = inverse(A A^T + lam diag(D_i)) (B A^T)_i``."""
    A, B = trans_x @ feat_x, trans_y @ feat_y
    AAt, BAt = A @ A.T, B @ A.T
    rows = [torch.inverse(AAt + lam * torch.diag(mask[i])) @ BAt[i] for i in range(mask.shape[0])]
    return torch.stack(rows)


@pytest.mark.oracle
def test_equals_diffusionnet_and_ulrssm_layers(pair, monkeypatch):
    torch = pytest.importorskip("torch", reason="needs the oracle extra (make oracle)")
    F, G, tF, tG, ev_x, ev_y, trans_x, trans_y = _torch_inputs(torch, pair, 30)
    # DiffusionNet: D_ij = (evals_x[j] - evals_y[i])^2, lambda 1e-3
    D = (ev_x[None, :] - ev_y[:, None]) ** 2
    ref = _reference_rows(torch, tF, tG, trans_x, trans_y, D, 1e-3)
    C_xy, _ = FmapLayer.diffusionnet(k=K)(F, G, pair.bx, pair.by)
    np.testing.assert_allclose(np.asarray(C_xy), ref.numpy(), rtol=0, atol=1e-10)
    # ULRSSM: resolvent mask of eigenvalues over their joint max, gamma 0.5, lambda 100, both directions
    def resolvent(e1, e2, gamma=0.5):
        s = max(torch.max(e1), torch.max(e2))
        g1, g2 = ((e1 / s) ** gamma)[None, :], ((e2 / s) ** gamma)[:, None]
        return (g2 / (g2**2 + 1) - g1 / (g1**2 + 1)) ** 2 + (1 / (g2**2 + 1) - 1 / (g1**2 + 1)) ** 2

    ref_xy = _reference_rows(torch, tF, tG, trans_x, trans_y, resolvent(ev_x, ev_y), 100.0)
    ref_yx = _reference_rows(torch, tG, tF, trans_y, trans_x, resolvent(ev_y, ev_x), 100.0)
    C_xy, C_yx = FmapLayer.ulrssm(k=K)(F, G, pair.bx, pair.by)
    np.testing.assert_allclose(np.asarray(C_xy), ref_xy.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(C_yx), ref_yx.numpy(), rtol=0, atol=1e-10)


@pytest.mark.oracle
def test_losses_equal_geomfum(pair, geomfum_pytorch):
    torch, _ = _torch_geomfum()
    losses = pytest.importorskip("geomfum.learning.losses", reason="needs the oracle extra (make oracle)")
    rng = np.random.default_rng(1)
    C12, C21 = rng.normal(size=(K, K)), rng.normal(size=(K, K))
    t12, t21 = torch.as_tensor(C12), torch.as_tensor(C21)
    assert np.isclose(float(L.bijectivity_loss(C12, C21)), float(losses.BijectivityLoss()(t12, t21)), rtol=1e-12)
    assert np.isclose(float(L.orthonormality_loss(C12, C21)), float(losses.OrthonormalityLoss()(t12, t21)),
                      rtol=1e-12)
    # the coupling loss as geomfum's RobustFMNet + FmapDescriptorsSupervisionLoss compute it
    F, G, tF, tG, _, _, trans_x, trans_y = _torch_inputs(torch, pair, 40)
    vx, vy = (torch.as_tensor(np.array(b.evecs[:, :K])) for b in (pair.bx, pair.by))
    fa, fb = tF / torch.linalg.norm(tF, dim=1, keepdim=True), tG / torch.linalg.norm(tG, dim=1, keepdim=True)
    P_yx, P_xy = torch.softmax(fb @ fa.T / 0.07, dim=1), torch.softmax(fa @ fb.T / 0.07, dim=1)
    ref = losses.FmapDescriptorsSupervisionLoss()(t12, t21, trans_y @ (P_yx @ vx), trans_x @ (P_xy @ vy))
    np.testing.assert_allclose(float(L.coupling_loss(C12, C21, F, G, pair.bx, pair.by)), float(ref), rtol=1e-10)
