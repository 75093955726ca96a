"""Functional maps: energies, solvers (closed form, optimistix, jaxopt), conversions, refinement, geodesics,
evaluation and the match pipeline."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxspectral as js


def _random_data(k1=8, k2=7, p=12, seed=0):
    rng = np.random.default_rng(seed)
    A = jnp.asarray(rng.standard_normal((k1, p)))
    C_true = jnp.asarray(np.linalg.qr(rng.standard_normal((k2, k1)).T)[0].T)
    B = C_true @ A + 0.01 * jnp.asarray(rng.standard_normal((k2, p)))
    ev1 = jnp.asarray(np.sort(rng.uniform(0, 10, k1)))
    ev2 = jnp.asarray(np.sort(rng.uniform(0, 10, k2)))
    ops1 = jnp.asarray(rng.standard_normal((3, k1, k1)))
    ops2 = jnp.asarray(rng.standard_normal((3, k2, k2)))
    return js.FmapData(A, B, js.laplacian_mask(ev1, ev2, "standard"), ops1, ops2)


# -- energies and solvers -------------------------------------------------------------------------------------------


def test_energy_terms():
    data = _random_data()
    C = jnp.asarray(np.random.default_rng(1).standard_normal((7, 8)))
    ev1 = jnp.arange(8.0)
    ev2 = jnp.arange(7.0) * 1.1
    mask = js.laplacian_mask(ev1, ev2, "standard")
    direct = jnp.sum((C @ jnp.diag(ev1) - jnp.diag(ev2) @ C) ** 2)
    np.testing.assert_allclose(js.laplacian_commutativity(C, mask), direct)
    np.testing.assert_allclose(js.l21_norm(C), jnp.sum(jnp.linalg.norm(C, axis=0)))
    Q = jnp.asarray(np.linalg.qr(np.random.default_rng(2).standard_normal((8, 8)))[0])
    assert float(js.orthonormality(Q)) < 1e-20
    res = js.laplacian_mask(ev1, ev2, "resolvent")
    assert res.shape == (7, 8) and float(res.max()) <= 4.0
    assert float(js.fmap_energy(C, data, 1.0, 0.1, 0.1, 0.1, 0.1)) > 0


@pytest.mark.parametrize("solver", ["lbfgs", "bfgs", "gauss_newton", "levenberg_marquardt", "jaxopt"])
def test_closed_form_equals_iterative(solver):
    data = _random_data()
    C_cf = js.fit_fmap_closed_form(data, 1.0, 0.05)
    w = {"w_descr": 1.0, "w_lap": 0.05}
    C_it = js.fit_fmap_jaxopt(data, w) if solver == "jaxopt" else js.fit_fmap(data, w, solver=solver)
    np.testing.assert_allclose(C_it, C_cf, atol=1e-6)


def test_solvers_share_fmap_energy_default_weights():
    """A weights dict without w_descr means w_descr = 1 (fmap_energy's default) for both iterative solvers."""
    data = _random_data()
    C_cf = js.fit_fmap_closed_form(data, 1.0, 0.05)
    np.testing.assert_allclose(js.fit_fmap(data, {"w_lap": 0.05}), C_cf, atol=1e-6)
    np.testing.assert_allclose(js.fit_fmap_jaxopt(data, {"w_lap": 0.05}), C_cf, atol=1e-6)


def test_fit_fmap_max_steps_error_names_the_remedies():
    data = _random_data()
    with pytest.raises(RuntimeError, match="stopped at max_steps = 3 .* fit_fmap_closed_form"):
        js.fit_fmap(data, {"w_descr": 1.0, "w_lap": 0.05}, max_steps=3)


def test_closed_form_with_operator_terms_equals_iterative():
    rng = np.random.default_rng(7)
    base = _random_data()
    data = base._replace(orient1=jnp.asarray(rng.standard_normal((2, 8, 8))),
                         orient2=jnp.asarray(rng.standard_normal((2, 7, 7))))
    w = {"w_descr": 1.0, "w_lap": 0.05, "w_comm": 0.02, "w_orient": 0.03}
    C_cf = js.fit_fmap_closed_form(data, **w)
    C_it = js.fit_fmap(data, w, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(C_cf, C_it, atol=1e-7)
    g = jax.grad(lambda C: js.fmap_energy(C, data, **w))(C_cf)
    assert float(jnp.abs(g).max()) < 1e-10
    # without operator terms the row-decoupled path gives the same as the coupled one at zero weight
    np.testing.assert_allclose(js.fit_fmap_closed_form(base, 1.0, 0.05),
                               js.fit_fmap_closed_form(base, 1.0, 0.05, jnp.asarray(0.0)), atol=1e-10)


def test_orientation_operators_flip_sign_under_reflection():
    mesh = js.shapes.ellipsoid(3, (1.0, 0.8, 0.6))
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    mirror = js.Mesh(v * np.array([-1.0, 1.0, 1.0]), f[:, ::-1])  # reflection, faces re-oriented outward
    C, M = js.laplacian(mesh)
    evals, evecs = js.eigsh(C, M, 12)
    d = js.hks(evals, evecs, js.hks_times(evals, 4))
    G1 = js.orientation_operators(mesh, d, evecs, M)
    G2 = js.orientation_operators(mirror, d, evecs, js.laplacian(mirror)[1])
    # the identity map is an orientation-reversing isometry: the reversing term vanishes, the preserving does not
    scale = float(jnp.linalg.norm(G1))
    assert scale > 1e-3
    assert float(jnp.linalg.norm(G1 + G2)) < 1e-10 * scale
    data = js.FmapData(jnp.eye(12), jnp.eye(12), orient1=G1, orient2=G2)
    eye = jnp.eye(12)
    assert float(js.fmap_energy(eye, data, 0.0, w_orient=1.0)) > 0.1 * scale**2
    data_rev = data._replace(orient2=-G2)
    assert float(js.fmap_energy(eye, data_rev, 0.0, w_orient=1.0)) < 1e-20 * scale**2


def _orientation_reference(v, f, d, evecs):
    """Per descriptor, the sparse vertex operator of pyFM's orientation term (per-face gradients, 1/3 corner
    weights), projected on the basis."""
    import scipy.sparse as sp

    v1, v2, v3 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    nrm = np.cross(v2 - v1, v3 - v1)
    area2 = np.linalg.norm(nrm, axis=1)
    nrm = nrm / area2[:, None]
    J1, J2, J3 = np.cross(nrm, v3 - v2) / 2, np.cross(nrm, v1 - v3) / 2, np.cross(nrm, v2 - v1) / 2
    n, out = len(v), []
    rows, cols = np.concatenate([f[:, 0], f[:, 1], f[:, 2]]), np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    for p in range(d.shape[1]):
        g = (J1 * d[f[:, 0], p, None] + J2 * d[f[:, 1], p, None] + J3 * d[f[:, 2], p, None]) / (area2[:, None] / 2)
        rot = np.cross(nrm, g)
        dots = [np.einsum("ij,ij->i", a, rot) for a in (J1, J2, J3)]
        Sij = np.concatenate([dots[1], dots[2], dots[0]]) / 3
        Sji = np.concatenate(dots) / 3
        W = sp.coo_matrix((np.concatenate([Sij, Sji, -Sij, -Sji]),
                           (np.concatenate([rows, cols, rows, cols]), np.concatenate([cols, rows, rows, cols]))),
                          shape=(n, n)).tocsr()
        out.append(evecs.T @ (W @ evecs))
    return np.stack(out)


def test_orientation_operators_match_per_face_reference():
    """A fan with a 14-valent apex (corner slots beyond the dense 8 take the overflow path) plus a sphere."""
    rim = 14
    ang = 2 * np.pi * np.arange(rim) / rim
    v = np.concatenate([[[0.0, 0.0, 0.3]], np.stack([np.cos(ang), np.sin(ang), 0.1 * np.cos(3 * ang)], 1),
                        np.stack([2 * np.cos(ang + 0.2), 2 * np.sin(ang + 0.2), np.zeros(rim)], 1)])
    f = [[0, 1 + i, 1 + (i + 1) % rim] for i in range(rim)]
    f += [[1 + i, 1 + rim + i, 1 + (i + 1) % rim] for i in range(rim)]
    f += [[1 + (i + 1) % rim, 1 + rim + i, 1 + rim + (i + 1) % rim] for i in range(rim)]
    for mesh in (js.Mesh(v, np.array(f)), js.shapes.ellipsoid(1)):
        _, U = js.spectrum(mesh, 6, method="dense")
        d = jnp.asarray(np.random.default_rng(0).standard_normal((mesh.n_vertices, 5)))
        G = js.orientation_operators(mesh, d, U, js.laplacian(mesh)[1], chunk=2)
        R = _orientation_reference(np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(d), np.asarray(U))
        np.testing.assert_allclose(G, R, atol=1e-13 * np.abs(R).max())


def test_commutativity_and_orthonormality_terms_solve():
    data = _random_data()
    w = {"w_descr": 1.0, "w_lap": 0.01, "w_comm": 0.01, "w_orth": 0.1}
    C1 = js.fit_fmap(data, w, solver="lbfgs")
    C2 = js.fit_fmap(data, w, solver="levenberg_marquardt")
    np.testing.assert_allclose(C1, C2, atol=1e-5)
    g = jax.grad(lambda C: js.fmap_energy(C, data, **w))(C1)
    assert float(jnp.abs(g).max()) < 1e-5


def test_l21_gives_column_sparsity():
    # descriptors informative only about the first 3 basis functions of mesh 1: the others should vanish
    rng = np.random.default_rng(0)
    A = jnp.asarray(np.vstack([rng.standard_normal((3, 20)), 0.02 * rng.standard_normal((5, 20))]))
    B = jnp.asarray(rng.standard_normal((6, 3))) @ A[:3] + 0.05 * jnp.asarray(rng.standard_normal((6, 20)))
    data = js.FmapData(A, B)
    dense = js.fit_fmap_jaxopt(data)
    sparse = js.fit_fmap_jaxopt(data, w_l21=0.5)
    norms = np.linalg.norm(np.asarray(sparse), axis=0)
    assert (norms[3:] < 1e-8).all() and (norms[:3] > 0.1).all()
    assert (np.linalg.norm(np.asarray(dense), axis=0)[3:] > 1e-3).any()


def test_gradient_through_solvers():
    data = _random_data()

    def loss(A, solver):
        d = data._replace(A=A)
        if solver == "closed_form":
            C = js.fit_fmap_closed_form(d, 1.0, 0.05)
        elif solver == "jaxopt":
            C = js.fit_fmap_jaxopt(d, {"w_descr": 1.0, "w_lap": 0.05}, tol=1e-12)
        else:
            C = js.fit_fmap(d, {"w_descr": 1.0, "w_lap": 0.05}, rtol=1e-12, atol=1e-14)
        return jnp.sum(C**3)

    dA = jnp.asarray(np.random.default_rng(5).standard_normal(data.A.shape))
    h = 1e-5
    fd = (loss(data.A + h * dA, "closed_form") - loss(data.A - h * dA, "closed_form")) / (2 * h)
    for solver in ("closed_form", "optimistix", "jaxopt"):
        g = jax.grad(loss)(data.A, solver)
        np.testing.assert_allclose(jnp.vdot(g, dA), fd, rtol=1e-5)


# -- conversions and refinement ---------------------------------------------------------------------------------------


def test_nearest_neighbors_and_conversions():
    rng = np.random.default_rng(0)
    pts = jnp.asarray(rng.standard_normal((500, 6)))
    q = jnp.asarray(rng.standard_normal((333, 6)))
    ref = np.argmin(((np.asarray(q)[:, None] - np.asarray(pts)[None]) ** 2).sum(-1), axis=1)
    for method in ("jax", "host", "auto"):
        np.testing.assert_array_equal(js.nearest_neighbors(pts, q, block=64, method=method), ref)
    # the host path under jit and vmap (a batch of query sets)
    batched = jax.jit(jax.vmap(lambda qq: js.nearest_neighbors(pts, qq, method="host")))(jnp.stack([q, q[::-1]]))
    np.testing.assert_array_equal(batched, np.stack([ref, ref[::-1]]))
    with pytest.raises(ValueError, match="unknown method"):
        js.nearest_neighbors(pts, q, method="kdtree")
    # float32 scores of float64 points: the same neighbours up to near-ties (random points: none)
    for method in ("jax", "host"):
        np.testing.assert_array_equal(js.nearest_neighbors(pts, q, method=method, score_dtype=jnp.float32), ref)
    mesh = js.shapes.ellipsoid(3)
    C, M = js.laplacian(mesh)
    w, U = js.eigsh(C, M, 30)
    ident = jnp.arange(mesh.n_vertices)
    fm = js.p2p_to_fmap(ident, U, U, M)
    np.testing.assert_allclose(fm, jnp.eye(30), atol=1e-9)
    np.testing.assert_allclose(js.p2p_to_fmap(ident, U, U), jnp.eye(30), atol=1e-9)
    assert float(jnp.mean(js.fmap_to_p2p(fm, U, U) == ident)) > 0.95
    assert float(jnp.mean(js.fmap_to_p2p(fm, U, U, adjoint=True) == ident)) > 0.95
    assert float(jnp.mean(js.fmap_to_p2p(fm, U, U, score_dtype=jnp.float32) == ident)) > 0.95
    Cz, pz = js.zoomout(fm[:20, :20], U, U, M, k_end=30, nn_dtype=jnp.float32)
    assert Cz.dtype == fm.dtype and float(jnp.mean(pz == ident)) > 0.95
    soft = js.soft_p2p(fm[:10, :10], U, U, temperature=1e-3)
    np.testing.assert_allclose(jnp.sum(soft, axis=1), 1.0, rtol=1e-10)
    with pytest.raises(ValueError, match="basis vectors"):
        js.fmap_to_p2p(jnp.eye(40), U, U)


def _bumpy(sub: int, seed: int = 0, bend: float = 0.0):
    """An asymmetric bumpy sphere: the same surface under two triangulations gives a known correspondence."""
    rng = np.random.default_rng(seed)
    coef = rng.standard_normal((4, 3))

    def shape(p):
        r = 1.0 + 0.25 * np.tanh(p @ coef[0]) * np.sin(2 * p @ coef[1]) + 0.15 * np.cos(3 * p @ coef[2])
        q = p * r[:, None]
        q[:, 2] += bend * q[:, 0] ** 2
        return q

    return shape


def _pair():
    shape = _bumpy(0)
    s1 = js.shapes.icosphere(3)
    u = np.asarray(js.shapes.icosphere(4).vertices)
    # a different triangulation of the same sphere: rotate the finer icosphere, then keep the same map to shape
    rot = np.linalg.qr(np.random.default_rng(3).standard_normal((3, 3)))[0]
    u = u @ rot.T
    m1 = js.Mesh(shape(np.asarray(s1.vertices)), s1.faces)
    m2 = js.Mesh(shape(u), js.shapes.icosphere(4).faces)
    gt_21 = np.argmax(u @ np.asarray(s1.vertices).T, axis=1)  # closest point on the unit sphere
    return m1, m2, gt_21


def test_match_synthetic_pair_with_known_correspondence():
    m1, m2, gt = _pair()
    lm = np.array([[int(gt[i]), i] for i in (0, 500, 1500, 2400)])
    res = js.match(m1, m2, landmarks=lm, k=20, k_final=40, k_descr=60, n_descr=50)
    err_fit = js.geodesic_error(m1, res.p2p_fit, gt)
    err = js.geodesic_error(m1, res.p2p_21, gt)
    assert err < 0.05 and err <= err_fit
    assert res.fmap_12.shape == (js.zoomout_k2(40, 1.2), 40) and res.p2p_21.shape == (m2.n_vertices,)
    C_icp, p_icp = js.icp_refine(res.fmap_fit, res.evecs1, res.evecs2, js.laplacian(m2)[1])
    assert js.geodesic_error(m1, p_icp, gt) < err_fit * 1.5


def test_match_bad_inputs():
    m1, m2, _ = _pair()
    with pytest.raises(ValueError, match="landmark 0 has index 99999 out of range for mesh1"):
        js.match(m1, m2, landmarks=[[99999, 0]])
    with pytest.raises(ValueError, match="only 642 vertices"):
        js.match(m1, m2, k_descr=700)
    with pytest.raises(ValueError, match="unknown solver 'newton'"):
        js.match(m1, m2, solver="newton")
    with pytest.raises(ValueError, match="unknown refine 'bcicp'"):
        js.match(m1, m2, refine="bcicp")
    with pytest.raises(ValueError, match=r"\(p, 2\)"):
        js.match(m1, m2, landmarks=np.zeros((2, 3), int))


def test_match_validates_parameters():
    m1, m2, _ = _pair()
    for kw, msg in ((dict(n_descr=0), "n_descr must be a positive int"), (dict(k=0), "k must be a positive int"),
                    (dict(weights=(0.0, 0.0, 0.0)), "w_descr > 0"), (dict(oversample=0.5), "oversample must be >= 1"),
                    (dict(landmarks=np.array([[0.7, 1.0]])), "landmarks must be integer vertex indices")):
        with pytest.raises(ValueError, match=msg):
            js.match(m1, m2, **kw)


def test_zoomout_adjoint_padded_search_equals_unpadded():
    """The adjoint search (Phi2 C against Phi1) must ignore Phi1's columns beyond the current size."""
    from jaxspectral._conversions import nearest_neighbors

    m1, m2 = js.shapes.ellipsoid(2), js.shapes.ellipsoid(2, radii=(1.0, 0.75, 0.5))
    _, U1 = js.spectrum(m1, 30)
    _, U2 = js.spectrum(m2, 30)
    M2 = js.laplacian(m2)[1]
    C0 = js.p2p_to_fmap(js.fmap_to_p2p(jnp.eye(10), U1, U2), U1[:, :10], U2[:, :10], M2)
    for adjoint in (False, True):
        C, _ = js.zoomout(C0, U1, U2, M2, k_end=20, step=10, adjoint=adjoint)
        p = nearest_neighbors(U1[:, :10], U2[:, :10] @ C0) if adjoint else nearest_neighbors(U1[:, :10] @ C0.T,
                                                                                             U2[:, :10])
        np.testing.assert_allclose(C, U2[:, :20].T @ (M2 @ U1[p, :20]), atol=1e-12)


def test_zoomout_lowpass_weights():
    ev = jnp.asarray(np.r_[-1e-14, np.arange(1.0, 80.0)])  # a round-off negative zero eigenvalue
    w = js.zoomout_lowpass_weights(ev, 10, 50, oversample=1.2, lowpass=1.0)
    r = js.zoomout_k2(10, 1.2)
    assert w.shape == (js.zoomout_k2(50, 1.2),)
    np.testing.assert_array_equal(w[: r + 1], 1.0)  # weight 1 up to index r = zoomout_k2(k), damped above
    np.testing.assert_allclose(w[r + 1:], ev[r] / ev[r + 1: w.shape[0]], rtol=1e-15)
    np.testing.assert_allclose(js.zoomout_lowpass_weights(ev, 10, 50, 1.2, lowpass=2.0), w**2, rtol=1e-14)
    np.testing.assert_array_equal(js.zoomout_lowpass_weights(ev, 50, 50, 1.2), 1.0)  # nothing above the start
    with pytest.raises(ValueError, match="needs 60 eigenvalues"):
        js.zoomout_lowpass_weights(ev[:40], 10, 50, 1.2)
    with pytest.raises(ValueError, match="exceeds k_end"):
        js.zoomout_lowpass_weights(ev, 60, 50)
    for bad in (-1.0, np.inf, True):
        with pytest.raises(ValueError, match="finite non-negative number"):
            js.zoomout_lowpass_weights(ev, 10, 50, 1.2, lowpass=bad)
    np.testing.assert_allclose(js.zoomout_lowpass_weights(ev, 10, 50, 1.2, lowpass=np.float32(1.0)), w, rtol=1e-7)
    # lambda2_r <= 0 (more than r components): no damping rather than negative or NaN weights
    np.testing.assert_array_equal(js.zoomout_lowpass_weights(jnp.zeros(80).at[40:].set(1.0), 10, 50, 1.2), 1.0)


def test_match_refinement_is_zoomout_with_lowpass_weights():
    """match's refined map is js.zoomout from its fitted map with zoomout_lowpass_weights (plain with lowpass=0)."""
    m1, m2, _ = _pair()
    kw = dict(k=12, k_final=24, k_descr=40, n_descr=30)
    M2 = js.laplacian(m2.replace(vertices=m2.vertices / jnp.sqrt(m2.total_area)))[1]
    for lowpass in (1.0, 0.0):
        res = js.match(m1, m2, lowpass=lowpass, **kw)
        wts = js.zoomout_lowpass_weights(res.evals2, 12, 24, 1.2, lowpass) if lowpass else None
        C, p = js.zoomout(res.fmap_fit, res.evecs1, res.evecs2, M2, k_end=24, oversample=1.2, column_weights=wts,
                          nn_dtype=jnp.float32)
        np.testing.assert_allclose(res.fmap_12, C, atol=1e-10)
        np.testing.assert_array_equal(res.p2p_21, p)
    with pytest.raises(ValueError, match="lowpass must be a finite non-negative number"):
        js.match(m1, m2, lowpass=-1.0, **kw)


def test_effective_weights_formula():
    """The scale-free weights against the formula written out in NumPy (pyFM's canonical_taus with p_eff)."""
    rng = np.random.default_rng(0)
    k1, k2, p, q = 6, 5, 9, 3
    A, B = rng.standard_normal((k1, p)), rng.standard_normal((k2, p))
    X, Y = rng.standard_normal((q, k1, k1)), rng.standard_normal((q, k2, k2))
    G, H = rng.standard_normal((2, k1, k1)), rng.standard_normal((2, k2, k2))
    mask = rng.random((k2, k1))
    data = js.FmapData(jnp.asarray(A), jnp.asarray(B), jnp.asarray(mask), jnp.asarray(X), jnp.asarray(Y),
                       jnp.asarray(G), jnp.asarray(H))
    w = js.effective_weights(data, 1.0, 1e-2, 1e-1, 1e-1)

    def peff(F):
        g = F[1:].T @ F[1:]
        return np.trace(g) ** 2 / np.sum(g**2)

    pe, m, total = 0.5 * (peff(A) + peff(B)), min(k1, k2), 1.21

    def op(o1, o2):
        tr = k2 * np.sum(o1**2) + k1 * np.sum(o2**2) - 2 * np.sum(np.trace(o1, axis1=1, axis2=2)
                                                                  * np.trace(o2, axis1=1, axis2=2))
        return max(tr, 0.0) * m / (k1 * k2) / pe

    expect = {"w_descr": 1.0 / total / (m * np.sum(A[1:] ** 2) / k1 / pe),
              "w_lap": 1e-2 / total / (m * np.sum(mask) / (k1 * k2)),
              "w_comm": 1e-1 / total / op(X, Y), "w_orient": 1e-1 / total / op(G, H)}
    assert list(w) == list(expect)  # in the order of the arguments
    for key, val in expect.items():
        assert w[key] == pytest.approx(val, rel=1e-12), key
    assert set(js.effective_weights(data, 1.0, 0.0, 1e-1)) == {"w_descr", "w_comm"}  # zero weights are left out
    with pytest.raises(ValueError, match="w_orient > 0 needs"):
        js.effective_weights(data._replace(orient1=None), 1.0, 0.0, 0.0, 1.0)
    # degenerate data (a single basis function: A[1:] is empty) gives large finite weights, not inf
    one = js.FmapData(jnp.ones((1, 3)), jnp.ones((1, 3)), jnp.zeros((1, 1)), jnp.ones((2, 1, 1)), jnp.ones((2, 1, 1)))
    for dtype in (jnp.float64, jnp.float32):
        d = jax.tree.map(lambda x, dt=dtype: x.astype(dt), one)
        assert all(np.isfinite(v) and v > 0 for v in js.effective_weights(d, 0.5, 0.1, 0.1).values())


def test_effective_weights_float32_near_commuting_operators():
    """The commutativity normaliser of near-commuting operator pairs (a large cancellation in
    k2 ||X||^2 + k1 ||Y||^2 - 2 tr X tr Y) agrees between float32 and float64."""
    rng = np.random.default_rng(1)
    k, q = 12, 4
    X = 10.0 * np.eye(k)[None] + 0.01 * rng.standard_normal((q, k, k))  # dominated by the identity
    Y = 10.0 * np.eye(k)[None] + 0.01 * rng.standard_normal((q, k, k))
    A, B = rng.standard_normal((k, 20)), rng.standard_normal((k, 20))
    w = {}
    for dtype in (np.float64, np.float32):
        data = js.FmapData(*(jnp.asarray(x, dtype) for x in (A, B, np.ones((k, k)), X, Y)))
        w[dtype] = js.effective_weights(data, 1.0, 0.0, 0.1)
    assert w[np.float32]["w_comm"] == pytest.approx(w[np.float64]["w_comm"], rel=1e-5)


def test_gradients_through_refinement_on_every_backend():
    """Nearest-neighbour indices carry no derivative: the host search must not break gradients (CPU)."""
    m1, m2, _ = _pair()
    _, U1 = js.spectrum(m1, 12)
    _, U2 = js.spectrum(m2, 12)
    M2 = js.laplacian(m2)[1]
    C0 = jnp.eye(8)
    g = jax.grad(lambda u: jnp.sum(js.zoomout(C0, u, U2, M2, k_end=12)[0] ** 2))(U1)
    assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.abs(g).max()) > 0
    g = jax.grad(lambda u: jnp.sum(js.icp_refine(C0, u, U2, M2, n_iter=2)[0] ** 2))(U1)
    assert bool(jnp.all(jnp.isfinite(g)))
    C, _ = js.icp_refine(C0.astype(jnp.float32), U1, U2, M2, n_iter=2)  # mixed precision
    assert C.dtype == jnp.float32


def test_conversion_errors():
    m1, m2, _ = _pair()
    _, U1 = js.spectrum(m1, 6)
    _, U2 = js.spectrum(m2, 6)
    bad = np.zeros(m2.n_vertices, int)
    bad[3] = m1.n_vertices + 5
    with pytest.raises(ValueError, match=r"p2p_21\[3\] = 647 is out of range for mesh 1"):
        js.p2p_to_fmap(bad, U1, U2)
    with pytest.raises(ValueError, match="same d"):
        js.nearest_neighbors(U1[:, :3], U2[:, :4])
    with pytest.raises(ValueError, match="points is empty"):
        js.nearest_neighbors(U1[:0], U2)
    data = _random_data()._replace(lap_mask=None)
    with pytest.raises(ValueError, match="lap_mask is None"):
        js.fit_fmap_closed_form(data, 1.0, 0.1)


def test_weight_gradients_and_no_recompilation():
    """d C / d w_lap: fit_fmap under jit and fit_fmap_jaxopt agree with the closed form's autodiff; repeated
    jaxopt calls reuse their compiled loops."""
    data = _random_data()

    def loss(fit):
        return lambda w: jnp.sum(fit(w) ** 3)

    g_cf = jax.grad(loss(lambda w: js.fit_fmap_closed_form(data, 1.0, w)))(0.05)
    g_ox = jax.jit(jax.grad(loss(lambda w: js.fit_fmap(data, {"w_descr": 1.0, "w_lap": w}, rtol=1e-12,
                                                        atol=1e-14))))(0.05)
    g_jo = jax.grad(loss(lambda w: js.fit_fmap_jaxopt(data, {"w_descr": 1.0, "w_lap": w}, tol=1e-12)))(0.05)
    np.testing.assert_allclose(g_ox, g_cf, rtol=1e-5)
    np.testing.assert_allclose(g_jo, g_cf, rtol=1e-5)
    w = {"w_descr": 1.0, "w_lap": 0.05}
    js.fit_fmap_jaxopt(data, w)
    with jax.log_compiles():
        import logging

        records = []
        handler = logging.Handler()
        handler.emit = records.append
        logger = logging.getLogger("jax")
        logger.addHandler(handler)
        try:
            js.fit_fmap_jaxopt(data, {"w_descr": 1.0, "w_lap": 0.07})
        finally:
            logger.removeHandler(handler)
    assert not [r for r in records if "Compiling" in r.getMessage()], [r.getMessage() for r in records]


def test_resolvent_mask_gradient_at_zero_eigenvalue():
    ev1, ev2 = jnp.array([0.0, 1.0, 2.5]), jnp.array([0.0, 1.2, 2.0])
    g = jax.grad(lambda e: jnp.sum(js.laplacian_mask(e, ev2, "resolvent")))(ev1)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_nonzero_mask_float32_zero_mode():
    """A float32 Laplacian's zero eigenvalue sits at ~eps32 * lambda_max (measured 5.3e-5 of 670)."""
    ev = jnp.array([5.3e-5, 14.1, 30.0, 670.0], jnp.float32)
    assert js.nonzero_mask(ev).tolist() == [False, True, True, True]
    assert js.nonzero_mask(ev.astype(jnp.float64)).tolist() == [True, True, True, True]


# -- geodesics and evaluation ---------------------------------------------------------------------------------------


def test_geodesics_several_components_are_infinite_across():
    a = js.shapes.icosphere(2)
    v = np.asarray(a.vertices)
    two = js.Mesh(np.concatenate([v, v + 3.0]), np.concatenate([np.asarray(a.faces), np.asarray(a.faces) + len(v)]))
    for method in ("heat", "dijkstra"):
        D = js.geodesic_distances(two, [0, len(v)], method=method)
        assert np.all(np.isinf(D[0, len(v):])) and np.all(np.isfinite(D[0, :len(v)]))
        assert np.all(np.isinf(D[1, :len(v)])) and np.all(np.isfinite(D[1, len(v):]))


def test_heat_geodesics_on_sphere():
    mesh = js.shapes.icosphere(4)
    v = np.asarray(mesh.vertices)
    src = [0, 1234]
    exact = np.arccos(np.clip(v[src] @ v.T, -1, 1))
    heat = js.geodesic_distances(mesh, src)
    dij = js.geodesic_distances(mesh, src, method="dijkstra")
    assert np.abs(heat - exact).mean() < 0.012
    # edge paths zig-zag: Dijkstra overestimates on average and is less accurate than the heat method
    assert (dij - exact).mean() > 0 and np.abs(dij - exact).mean() < 0.15
    assert np.abs(heat - exact).mean() < np.abs(dij - exact).mean()
    np.testing.assert_allclose(heat[:, src].diagonal(), 0.0)


def test_heat_geodesics_float32_mesh():
    mesh = js.shapes.icosphere(3)
    m32 = js.Mesh(np.asarray(mesh.vertices, np.float32), mesh.faces, dtype=np.float32)
    d64 = js.geodesic_distances(mesh, [0, 5])
    d32 = js.geodesic_distances(m32, [0, 5])  # host solves in float64 whatever the mesh dtype
    assert d32.dtype == np.float64
    np.testing.assert_allclose(d32, d64, atol=1e-4)


def test_geodesics_agree_with_pyfm(cat, oracle):
    trimesh_mod = oracle("pyFM.mesh")
    src = np.arange(0, 7000, 1000)
    ref = np.stack([trimesh_mod.TriMesh(np.asarray(cat.vertices), cat.faces).geodesic_from(int(i)) for i in src])
    ours = js.geodesic_distances(cat, src)
    assert np.abs(ours - ref).mean() / ref.mean() < 0.04


def test_geodesic_error_and_curve():
    mesh = js.shapes.icosphere(3)
    gt = np.arange(mesh.n_vertices)
    assert js.geodesic_error(mesh, gt, gt) == 0.0
    shifted = np.roll(gt, 1)
    e, per = js.geodesic_error(mesh, shifted, gt, return_per_vertex=True)
    assert e > 0 and per.shape == (mesh.n_vertices,)
    t, frac = js.cumulative_error_curve(per, np.linspace(0, per.max(), 50))
    assert frac[0] < 1 and frac[-1] == 1.0 and np.all(np.diff(frac) >= 0)
    t, frac = js.cumulative_error_curve(per)  # default thresholds 0 .. 0.25
    assert t.shape == frac.shape == (101,)
    with pytest.raises(ValueError, match="outside"):
        js.geodesic_error(mesh, gt + 1, gt)


def test_cat_lion_reference_setting(cat, lion, shared_data):
    """The setting of pyFM's reference numbers (../shared/README.md): WKS, 5 landmarks, k = 35, ZoomOut 35 -> 50.

    Scored with our heat geodesics (pyFM's own metric differs by ~1%: benchmarks/bench_match.py reports both)."""
    root = shared_data / "pyfm"
    lm = np.loadtxt(root / "landmarks.txt", dtype=int)[:5]
    gt = np.loadtxt(root / "lion2cat", dtype=int)
    res = js.match(cat, lion, landmarks=lm)
    uniq, inv = np.unique(gt, return_inverse=True)
    D = js.geodesic_distances(cat, uniq)
    err = lambda p: 1000 * float(np.mean(D[inv, np.asarray(p)]) / np.sqrt(float(cat.total_area)))  # noqa: E731
    M2 = js.laplacian(lion.replace(vertices=lion.vertices / jnp.sqrt(lion.total_area)))[1]
    _, p_icp = js.icp_refine(res.fmap_fit, res.evecs1, res.evecs2, M2, oversample=1.2)
    lowpass = js.zoomout_lowpass_weights(res.evals2, 35, 100, 1.2)  # match's default refinement, on to 100
    _, p_zo100 = js.zoomout(res.fmap_fit, res.evecs1, res.evecs2, M2, k_end=100, oversample=1.2,
                            column_weights=lowpass, nn_dtype=jnp.float32)
    # our published figures (README, benchmarks/RESULTS.md; pyFM in the same run and metric: 49.1 / 24.4 / 21.2 /
    # 25.0): fitted 36.0, ICP 19.7, ZoomOut to 50 19.9, to 100 19.8; asserted with a 0.3 (~1.5%) margin
    errors = [err(res.p2p_fit), err(p_icp), err(res.p2p_21), err(p_zo100)]
    for e, published in zip(errors, (36.0, 19.7, 19.9, 19.8), strict=True):
        assert e <= published + 0.3, (errors, published)
    # and ZoomOut on to 100 is no worse than to 50 (without the low-pass: 19.8 -> 21.1; plain square ZoomOut 25.0)
    assert err(p_zo100) <= err(res.p2p_21)


def test_numpy_engine_kernels_equal_the_jax_functions():
    """The NumPy engine's Laplacian and operators (written for SciPy / BLAS) against the JAX functions."""
    from jaxspectral import _match_numpy as host

    m1, _, _ = _pair()
    V, F = np.asarray(m1.vertices), np.asarray(m1.faces)
    C, mass = host.cotangent_laplacian(V, F)
    Cj, Mj = js.laplacian(m1)
    np.testing.assert_allclose(C.toarray(), np.asarray(Cj.todense()), atol=1e-12)
    np.testing.assert_allclose(mass, Mj.diag, rtol=1e-13)
    _, U = js.spectrum(m1, 12)
    d = js.normalize_descriptors(js.wks(*js.spectrum(m1, 30), *js.wks_energies(js.spectrum(m1, 30)[0], 9)), Mj)
    ops, orient = js.descriptor_operators(d, U, Mj), js.orientation_operators(m1, d, U, Mj)
    np.testing.assert_allclose(host.descriptor_operators(np.asarray(d), np.asarray(U), mass), ops,
                               atol=1e-12 * float(jnp.max(jnp.abs(ops))))
    np.testing.assert_allclose(host.orientation_operators(V, F, np.asarray(d), np.asarray(U)), orient,
                               atol=1e-12 * float(jnp.max(jnp.abs(orient))))


@pytest.mark.parametrize("kw", [
    dict(),
    dict(refine="icp", descriptor="hks"),
    dict(refine=None, weights=(1.0, 1e-2, 1e-1, 0.0), area_normalize=False),
    dict(weights=(1.0, 0.0, 0.0, 1e-1), lowpass=0.0, nn_dtype=None),
])
def test_match_engines_agree(kw):
    """engine='numpy' (no compilation) and engine='jax' give the same maps, bases, descriptors and weights."""
    m1, m2, gt = _pair()
    lm = np.array([[int(gt[i]), i] for i in (0, 500, 1500)])
    base = dict(landmarks=lm, k=12, k_final=20, k_descr=40, n_descr=30) | kw
    a, b = js.match(m1, m2, engine="numpy", **base), js.match(m1, m2, engine="jax", **base)
    np.testing.assert_array_equal(a.p2p_21, b.p2p_21)
    np.testing.assert_array_equal(a.p2p_fit, b.p2p_fit)
    for x, y in ((a.fmap_12, b.fmap_12), (a.fmap_fit, b.fmap_fit), (a.evecs1, b.evecs1), (a.evecs2, b.evecs2),
                 (a.descr1, b.descr1), (a.descr2, b.descr2)):
        assert x.shape == y.shape and x.dtype == y.dtype
        np.testing.assert_allclose(x, y, atol=1e-8 * float(jnp.max(jnp.abs(y))))
    np.testing.assert_allclose(a.evals1, b.evals1, rtol=1e-9, atol=1e-12)
    assert a.weights.keys() == b.weights.keys()
    # the resolvent mask takes |lambda|^0.5: the zero eigenvalue's round-off (~1e-15, different in SciPy's and XLA's
    # eigh) enters w_lap's normaliser at ~3e-8
    np.testing.assert_allclose(list(a.weights.values()), list(b.weights.values()), rtol=1e-6)
    assert set(a.timings) == set(b.timings) == {"preprocess", "fit", "refine", "total"}


def test_match_engine_choice():
    m1, m2, _ = _pair()
    m1f = js.Mesh(np.asarray(m1.vertices), m1.faces, dtype=np.float32)
    small = dict(k=10, k_final=14, k_descr=30, n_descr=20)
    for engine in ("numpy", "jax"):  # output dtypes as the JAX engine's: per mesh, maps in the promoted dtype
        res = js.match(m1f, m2, engine=engine, **small)
        assert res.fmap_12.dtype == res.fmap_fit.dtype == jnp.float64 and res.p2p_21.dtype == jnp.int32
        assert res.evecs1.dtype == res.descr1.dtype == jnp.float32 and res.evecs2.dtype == jnp.float64
        # k_final == k: no ZoomOut step, the fitted map padded to ZoomOut's oversampled shape in both engines
        assert js.match(m1, m2, engine=engine, **(small | dict(k_final=10))).fmap_12.shape == (12, 10)
        with pytest.raises(ValueError, match="k_final = 8 is smaller than the fitted map's size k = 10"):
            js.match(m1, m2, engine=engine, **(small | dict(k_final=8)))
    with pytest.warns(js.MeshWarning, match="unreferenced"):
        holed = js.Mesh(np.vstack([np.asarray(m1.vertices), [[5.0, 5.0, 5.0]]]), m1.faces)
    with pytest.raises(ValueError, match="mesh1 has 1 unreferenced vertex"):
        js.match(holed, m2, **small)
    with pytest.raises(ValueError, match="unknown engine 'torch'"):
        js.match(m1, m2, engine="torch")
    with pytest.raises(ValueError, match="closed form only"):
        js.match(m1, m2, engine="numpy", solver="lbfgs")


def test_match_on_a_non_manifold_mesh_drops_the_orientation_term():
    """A fin (a third face on one edge) makes the orientation term undefined: match warns, names the edge, and runs
    without it, as with ``w_orient = 0`` given explicitly."""
    base = js.shapes.icosphere(3)
    v = np.asarray(base.vertices)
    f = np.asarray(base.faces)
    a, b = f[0, 0], f[0, 1]
    fin_v = np.vstack([v, 0.5 * (v[a] + v[b]) * 1.3])
    fin_f = np.vstack([f, [[a, b, len(v)]]])
    with pytest.warns(js.MeshWarning, match="non-manifold"):
        m1 = js.Mesh(fin_v, fin_f)
    m2 = js.Mesh(v * np.array([1.2, 1.0, 0.9]), f)
    with pytest.warns(js.MeshWarning, match=r"orientation term is dropped"):
        res = js.match(m1, m2)
    ref = js.match(m1, m2, weights=(1.0, 1e-2, 1e-1, 0.0))
    np.testing.assert_array_equal(res.p2p_21, ref.p2p_21)
    assert res.p2p_21.shape == (m2.n_vertices,)


def test_bijectivity_term():
    """``||C12 C21 - I||^2 + ||C21 C12 - I||^2``: zero for inverse maps, the explicit sum otherwise, rectangular maps
    too, and its gradient matches central differences."""
    from jaxspectral._fmaps import bijectivity

    rng = np.random.default_rng(3)
    C = rng.normal(size=(6, 6))
    assert float(bijectivity(C, np.linalg.inv(C))) < 1e-20
    C12, C21 = rng.normal(size=(7, 5)), rng.normal(size=(5, 7))
    ref = np.sum((C12 @ C21 - np.eye(7)) ** 2) + np.sum((C21 @ C12 - np.eye(5)) ** 2)
    np.testing.assert_allclose(float(bijectivity(C12, C21)), ref, rtol=1e-12)
    from jax.test_util import check_grads

    check_grads(bijectivity, (jnp.asarray(C12), jnp.asarray(C21)), order=1, modes=["rev"])
