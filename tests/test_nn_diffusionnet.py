"""DiffusionNet in JAX (jaxspectral.nn): operator conventions, forward shapes and dtypes, jit/vmap hygiene, padding
invariance, rotation invariance on HKS inputs, parameter gradients against central differences, the diffusion-time
rule and the error paths. The equality with the references is in test_nn_oracles.py (oracle extra)."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxspectral as js
from jaxspectral.nn import (
    DiffusionNet,
    DiffusionOperators,
    diffusion_operators,
    hks_features,
    pad_operators,
    project_diffusion_times,
    wks_features,
    xyz_features,
)
from jaxspectral.nn._operators import ELL_WIDTH, ell_layout

K = 16


def _bumpy(subdivisions: int, seed: int) -> js.Mesh:
    m = js.shapes.icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    v = np.asarray(m.vertices) * (1 + 0.1 * rng.standard_normal((m.n_vertices, 1)))
    return js.Mesh(v, m.faces)


@pytest.fixture(scope="module")
def shapes():
    """Two small meshes of different sizes (42 and 50 vertices, no symmetric eigenspaces) and their operators."""
    a = _bumpy(1, 0)
    m2 = js.shapes.cylinder(sections=10, rings=4)
    rng = np.random.default_rng(1)
    b = js.Mesh(np.asarray(m2.vertices) + 0.02 * rng.standard_normal((m2.n_vertices, 3)), m2.faces)
    return [(m, diffusion_operators(m, k=K, dtype=jnp.float64)) for m in (a, b)]


def _net(c_in=K, c_out=5, *, dtype=jnp.float64, variant="original", dropout=False, seed=0, **kw):
    net = DiffusionNet(c_in, c_out, width=8, n_blocks=1, mlp_hidden=[8], dropout=dropout, gradient_features=variant,
                       dtype=dtype, key=jax.random.key(seed), **kw)
    # diffusion times away from 0 (their initial value), so that diffusion does something
    times = np.random.default_rng(seed).uniform(0.05, 0.5, (len(net.blocks), 8))
    for i in range(len(net.blocks)):
        net = eqx.tree_at(lambda m, i=i: m.blocks[i].diffusion.diffusion_time, net, jnp.asarray(times[i], dtype))
    return net


@eqx.filter_jit
def _apply(net, x, ops):
    return net(x, ops, inference=True)


@eqx.filter_jit
@eqx.filter_grad
def _grad(net, x, ops, w):
    """Gradient of ``sum(w * net(x, ops))`` with respect to the parameters (one program for the tests)."""
    return jnp.sum(w * net(x, ops, inference=True))


# -- operators ----------------------------------------------------------------------------------------------------


def test_operator_conventions(shapes):
    mesh, ops = shapes[0]
    assert isinstance(ops, DiffusionOperators)
    n = mesh.n_vertices
    assert (ops.n_vertices, ops.k) == (n, K)
    assert ops.mass.shape == (n,) and ops.evecs.shape == (n, K) and ops.frames.shape == (n, 3, 3)
    assert all(x.dtype == jnp.float64 for x in (ops.mass, ops.evals, ops.evecs, ops.grad_x, ops.grad_y, ops.frames))
    assert ops.grad_rows.dtype == jnp.int32 and ops.nnz == n + 2 * mesh.n_edges
    np.testing.assert_allclose(ops.mass.sum(), (1 + 1e-8) * float(mesh.total_area), rtol=1e-12)
    E = np.asarray(ops.evecs)
    np.testing.assert_allclose(E.T @ (np.asarray(ops.mass)[:, None] * E), np.eye(K), atol=1e-10)
    assert np.all(np.diff(ops.evals) > 0) and ops.evals[0] >= 0
    F = np.asarray(ops.frames)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", F, F), np.broadcast_to(np.eye(3), F.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-12)  # right-handed: basis_y = normal x basis_x
    assert np.all(np.sum(F[:, 2] * np.asarray(mesh.vertex_normals), axis=1) > 0.9)
    f32 = diffusion_operators(mesh, k=K)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(f32) if jnp.issubdtype(x.dtype, jnp.floating))
    np.testing.assert_allclose(f32.evals, ops.evals, rtol=1e-5, atol=1e-5)


def test_gradient_of_linear_function_on_a_plane():
    """On a flat grid (normal +z, basis_x = [1, 0, 0], basis_y = [0, 1, 0]) the least-squares gradient of
    ``f = 2x - 3y`` is (2, -3) up to the 1e-5 regularisation."""
    mesh = js.shapes.square(6)
    ops = diffusion_operators(mesh, k=4, dtype=jnp.float64)
    F = np.asarray(ops.frames)
    sign = np.sign(F[:, 2, 2])
    np.testing.assert_allclose(np.abs(F[:, 2, 2]), 1.0)
    np.testing.assert_allclose(F[:, 0], np.broadcast_to([1.0, 0, 0], F[:, 0].shape), atol=1e-12)
    v = np.asarray(mesh.vertices)
    gx, gy = ops.gradient(jnp.asarray(2 * v[:, 0] - 3 * v[:, 1]))
    np.testing.assert_allclose(gx, 2.0, rtol=1e-3)
    np.testing.assert_allclose(gy * sign, -3.0, rtol=1e-3)  # basis_y = normal x basis_x
    dense_x, dense_y = ops.gradient_matrices()
    np.testing.assert_allclose(dense_x @ (2 * v[:, 0] - 3 * v[:, 1]), gx, rtol=1e-12, atol=1e-12)


@pytest.mark.slow  # ~3 s quiet: compiles the point-cloud Laplacian, a 162-point eigensolve and the network once more
def test_point_cloud_operators_and_forward():
    p = np.asarray(js.shapes.icosphere(2).vertices)  # 162 points on the unit sphere: normals are +-p
    ops = diffusion_operators(js.PointCloud(p, n_neighbors=12), k=K, n_neighbors=12, dtype=jnp.float64)
    assert ops.nnz == 162 * 13 and ops.evecs.shape == (162, K)
    np.testing.assert_allclose(np.abs(np.sum(np.asarray(ops.frames)[:, 2] * p, axis=1)), 1.0, atol=0.01)
    out = _apply(_net(), hks_features(ops), ops)
    assert out.shape == (162, 5) and np.all(np.isfinite(out))


# -- forward ------------------------------------------------------------------------------------------------------


def test_forward_shapes_dtypes_and_global_mean(shapes):
    mesh, ops = shapes[0]
    x = hks_features(ops)
    assert x.shape == (mesh.n_vertices, 16)
    out = _apply(_net(), x, ops)
    assert out.shape == (mesh.n_vertices, 5) and out.dtype == jnp.float64
    # same weights; the mass-weighted mean over the vertices, then the last activation
    mean = _apply(_net(outputs_at="global_mean", last_activation=jax.nn.softmax), x, ops)
    assert mean.shape == (5,)
    expected = jax.nn.softmax(np.sum(np.asarray(ops.mass)[:, None] * out, 0) / np.sum(ops.mass))
    np.testing.assert_allclose(mean, expected, rtol=1e-12)
    ops32 = jax.tree.map(lambda a: a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a, ops)
    net32 = jax.tree.map(lambda a: a.astype(jnp.float32) if eqx.is_inexact_array(a) else a, _net())
    out32 = _apply(net32, x.astype(jnp.float32), ops32)
    assert out32.dtype == jnp.float32
    np.testing.assert_allclose(out32, out, rtol=1e-4, atol=1e-5)


def test_dropout_needs_a_key_and_is_random(shapes):
    mesh, ops = shapes[0]
    x = hks_features(ops)
    net = _net(dropout=True)
    with pytest.raises(ValueError, match="pass key="):
        net(x, ops)
    train = eqx.filter_jit(lambda net, x, ops, key: net(x, ops, key=key))
    a = train(net, x, ops, jax.random.key(0))
    b = train(net, x, ops, jax.random.key(1))
    assert not np.allclose(a, b)
    np.testing.assert_array_equal(train(net, x, ops, jax.random.key(0)), a)
    # without dropout: the network without dropout layers (same weights), also through eqx.nn.inference_mode
    plain = _apply(_net(), x, ops)
    np.testing.assert_allclose(_apply(net, x, ops), plain, rtol=1e-14)
    np.testing.assert_allclose(train(eqx.nn.inference_mode(net), x, ops, jax.random.key(0)), plain, rtol=1e-14)


def test_jit_compiles_once_per_shape(shapes):
    (m, ops), (m2, ops2) = shapes
    traces = []

    @eqx.filter_jit
    def f(net, x, ops):
        traces.append(1)
        return net(x, ops, inference=True)

    net = _net()
    x = hks_features(ops)
    f(net, x, ops)
    f(net, 2 * x, ops)
    f(_net(seed=5), x, ops)  # other weights, same program
    assert len(traces) == 1
    # a second shape padded to the first's size reuses the program as well
    p1 = pad_operators(ops, 64, 400)
    p2 = pad_operators(ops2, 64, 400)
    f(net, hks_features(p1), p1)
    f(net, hks_features(p2), p2)
    assert len(traces) == 2


def test_padding_and_vmap_over_a_padded_batch(shapes):
    net = _net()
    n, nnz = 64, 400
    padded = [pad_operators(ops, n, nnz) for _, ops in shapes]
    assert all(p.n_vertices == n and p.nnz == nnz for p in padded)
    np.testing.assert_array_equal(padded[0].mask, np.arange(n) < shapes[0][0].n_vertices)
    batch = jax.tree.map(lambda *a: jnp.stack(a), *padded)
    xs = jax.vmap(hks_features)(batch)
    out = eqx.filter_jit(eqx.filter_vmap(lambda x, o: net(x, o, inference=True), in_axes=(0, 0)))(xs, batch)
    assert out.shape == (2, n, 5)
    # the same outputs on the real vertices as each unpadded shape, zeros on the padding (so a loss on the real
    # vertices is the same function of the parameters, and so are its gradients)
    for b, (mesh, ops) in enumerate(shapes):
        m = mesh.n_vertices
        ref = _apply(net, hks_features(ops), ops)
        np.testing.assert_allclose(out[b, :m], ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(out[b, m:], 0.0)


def test_rotation_invariance_on_hks_not_on_xyz(shapes):
    """HKS inputs are intrinsic, and the original gradient features are invariant to rotations of the tangent
    frames, so the network is rotation invariant. xyz inputs are not; nor is the "ulrssm" transform (not
    complex-linear, so it depends on the arbitrary basis_x of each frame)."""
    mesh, ops = shapes[0]
    R = np.asarray(js.nn.random_rotation(jax.random.key(7), jnp.float64))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    rot = mesh.replace(vertices=mesh.vertices @ R)
    ops_r = diffusion_operators(rot, k=K, dtype=jnp.float64)
    net = _net()
    out, out_r = _apply(net, hks_features(ops), ops), _apply(net, hks_features(ops_r), ops_r)
    np.testing.assert_allclose(out_r, out, rtol=1e-8, atol=1e-9)
    scale = np.abs(out).max()
    net_u = _net(variant="ulrssm")
    diff_u = np.abs(_apply(net_u, hks_features(ops_r), ops_r) - _apply(net_u, hks_features(ops), ops)).max()
    assert diff_u > 1e-6 * scale  # small at initialisation, but far above the invariant variant's round-off
    net_xyz = _net(c_in=3)
    x, x_r = xyz_features(mesh.vertices), xyz_features(rot.vertices)
    np.testing.assert_allclose(x_r, x @ R, atol=1e-12)  # centring commutes with the rotation
    diff_xyz = np.abs(_apply(net_xyz, x_r, ops_r) - _apply(net_xyz, x, ops)).max()
    assert diff_xyz > 1e-3 * np.abs(_apply(net_xyz, x, ops)).max()


def test_input_helpers(shapes):
    mesh, ops = shapes[0]
    times = np.logspace(-2, 0, 16)
    E, lam = np.asarray(ops.evecs), np.asarray(ops.evals)
    np.testing.assert_allclose(hks_features(ops), (E**2) @ np.exp(-np.outer(times, lam)).T, rtol=1e-12)
    w = wks_features(ops, n_energies=12)
    assert w.shape == (mesh.n_vertices, 12) and np.all(np.isfinite(w)) and np.all(w >= 0)
    area = float(mesh.total_area)
    x = xyz_features(mesh.vertices, area=area)
    np.testing.assert_allclose(x.mean(0), 0.0, atol=1e-12)
    v = np.asarray(mesh.vertices)
    np.testing.assert_allclose(x, (v - v.mean(0)) / np.sqrt(area), rtol=1e-12)
    xr = xyz_features(mesh.vertices, area=area, key=jax.random.key(3))
    np.testing.assert_allclose(np.linalg.norm(xr, axis=1), np.linalg.norm(x, axis=1), rtol=1e-12)
    assert not np.allclose(xr, x)
    p = pad_operators(ops, 50)
    xp = xyz_features(jnp.pad(mesh.vertices, ((0, 8), (0, 0)), constant_values=5.0), mask=p.mask)
    np.testing.assert_allclose(xp[:42], xyz_features(mesh.vertices), atol=1e-12)
    np.testing.assert_array_equal(xp[42:], 0.0)


# -- gradients ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", ["original", pytest.param("ulrssm", marks=pytest.mark.slow)])
def test_parameter_gradients_match_central_differences(shapes, variant):
    mesh, ops = shapes[0]
    x = hks_features(ops)
    net = _net(variant=variant)
    w = np.random.default_rng(2).standard_normal((mesh.n_vertices, 5))

    def loss(net):
        return jnp.sum(w * _apply(net, x, ops))

    params, static = eqx.partition(net, eqx.is_inexact_array)
    g = _grad(net, x, ops, w)
    leaves, treedef = jax.tree.flatten(params)
    rng = np.random.default_rng(4)
    d = jax.tree.unflatten(treedef, [rng.standard_normal(a.shape) for a in leaves])  # NumPy: no eager compiles
    directional = sum(np.vdot(a, b) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(d), strict=True))
    h = 1e-6
    f = lambda p: loss(eqx.combine(p, static))  # noqa: E731
    shift = lambda s: jax.tree.map(lambda a, b: np.asarray(a) + s * b, params, d)  # noqa: E731
    fd = (f(shift(h)) - f(shift(-h))) / (2 * h)
    np.testing.assert_allclose(directional, fd, rtol=1e-6)
    assert all(np.all(np.isfinite(a)) for a in jax.tree.leaves(g))


def test_diffusion_time_rule(shapes):
    """Times below 1e-8 act as 1e-8 (the reference's clamp); their gradient is the one at 1e-8 (straight-through,
    as the reference computes it after its in-place clamp); project_diffusion_times applies the clamp."""
    mesh, ops = shapes[0]
    x = hks_features(ops)
    net = _net()
    neg = eqx.tree_at(lambda m: m.blocks[0].diffusion.diffusion_time, net,
                      net.blocks[0].diffusion.diffusion_time.at[:3].set(-0.5))
    at_min = eqx.tree_at(lambda m: m.blocks[0].diffusion.diffusion_time, net,
                         net.blocks[0].diffusion.diffusion_time.at[:3].set(1e-8))
    np.testing.assert_allclose(_apply(neg, x, ops), _apply(at_min, x, ops), rtol=1e-14)

    w = np.random.default_rng(2).standard_normal((mesh.n_vertices, 5))
    g_neg = _grad(neg, x, ops, w).blocks[0].diffusion.diffusion_time
    g_min = _grad(at_min, x, ops, w).blocks[0].diffusion.diffusion_time
    np.testing.assert_allclose(g_neg, g_min, rtol=1e-12)
    assert np.all(np.abs(g_neg[:3]) > 0)
    proj = project_diffusion_times(neg)
    t = proj.blocks[0].diffusion.diffusion_time
    np.testing.assert_array_equal(t[:3], 1e-8)
    np.testing.assert_array_equal(t[3:], neg.blocks[0].diffusion.diffusion_time[3:])
    np.testing.assert_array_equal(proj.first_linear.weight, net.first_linear.weight)


# -- errors -------------------------------------------------------------------------------------------------------


def test_errors(shapes):
    (mesh, ops), (mesh2, ops2) = shapes
    net = _net()
    x = hks_features(ops)
    with pytest.raises(ValueError, match="takes 16 input channels; the features have 3"):
        net(x[:, :3], ops, inference=True)
    with pytest.raises(ValueError, match="ops of another shape"):
        net(x, ops2, inference=True)
    with pytest.raises(ValueError, match="ops are batched"):
        net(x, jax.tree.map(lambda a: a[None], ops), inference=True)
    with pytest.raises(ValueError, match=r"k = 42 eigenpairs need more vertices than that: this shape has n = 42"):
        diffusion_operators(mesh, k=42)
    with pytest.raises(ValueError, match="k must be a positive int"):
        diffusion_operators(mesh, k=0)
    v = np.asarray(mesh.vertices).copy()
    v[17] = np.nan
    bad = mesh.replace(vertices=jnp.asarray(v))
    with pytest.raises(js.MeshError, match=r"vertices \[17\] has non-finite coordinates"):
        diffusion_operators(bad, k=4)
    with pytest.raises(ValueError, match="cannot pad 42 vertices to n = 40"):
        pad_operators(ops, 40)
    with pytest.raises(ValueError, match="choose nnz >="):
        pad_operators(ops, 64, ops.nnz - 1)
    with pytest.raises(ValueError, match="gradient_features must be"):
        DiffusionNet(3, 3, gradient_features="b", key=jax.random.key(0))
    with pytest.raises(TypeError, match="Mesh or PointCloud"):
        diffusion_operators(np.zeros((10, 3)))


def test_normalize_eps_reproduces_diffusion_nets_weighting():
    """diffusion-net divides face normals by ``|n| + 1e-6``: a face with ``|u x w|`` comparable to 1e-6 weighs
    less in the vertex normal. Two faces at a right angle, one with ``|u x w| = 1e-6``, share vertex 0."""
    from jaxspectral.nn._operators import mesh_vertex_normals, tangent_frames

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1e-6]], float)
    f = np.array([[0, 1, 2], [0, 3, 1]])  # normals +z (|u x w| = 1) and +y (|u x w| = 1e-6)
    exact = mesh_vertex_normals(v, f)[0]
    np.testing.assert_allclose(exact, [0, 1 / np.sqrt(2), 1 / np.sqrt(2)], atol=1e-12)
    dn = mesh_vertex_normals(v, f, normalize_eps=1e-6)[0]
    w = np.array([0, 1e-6 / 2e-6, 1 / (1 + 1e-6)])  # |n| / (|n| + eps) per face
    np.testing.assert_allclose(dn, w / np.linalg.norm(w), atol=1e-12)
    F = tangent_frames(np.array([[0.0, 0.0, 1.0]]), normalize_eps=1e-6)
    np.testing.assert_allclose(F[0, 0], [1 / (1 + 1e-6), 0, 0], rtol=1e-15)


# -- the gradients' gather layout -----------------------------------------------------------------------------------

_LAYOUT = ("ell_index", "ell_owner", "ell_weight", "ellt_index", "ellt_owner", "ellt_weight")


def _coo_only(ops):
    """The same operators without the gather layout (as read from an older cache): the COO segment-sum path."""
    return dataclasses.replace(ops, **dict.fromkeys(_LAYOUT))


def _narrow(ops, width=3):
    """The operators with a gather layout of ``width`` slots, so that most rows spill into overflow rows."""
    rows, cols = np.asarray(ops.grad_rows), np.asarray(ops.grad_cols)
    gx, gy = np.asarray(ops.grad_x), np.asarray(ops.grad_y)
    fwd = ell_layout(rows, cols, gx, gy, ops.n_vertices, width)
    bwd = ell_layout(cols, rows, gx, gy, ops.n_vertices, width)
    return dataclasses.replace(ops, **dict(zip(_LAYOUT, map(jnp.asarray, fwd + bwd), strict=True)))


@jax.jit
def _gradient_checks(o, x, rx, ry):
    """One program per layout: the gradient, its stacked and 1-d forms, the input cotangent of ``(rx, ry)`` (the
    custom VJP for a layout) and the cotangents of the operator values."""
    out, vjp = jax.vjp(o.gradient, x)
    loss = lambda o: jnp.sum(o.gradient(x)[0] * rx + o.gradient(x)[1] * ry)  # noqa: E731
    return out, o.gradient_stacked(x), o.gradient(x[:, 0])[1], vjp((rx, ry))[0], eqx.filter_grad(loss)(o)


def test_gather_layout_equals_the_coo_gradient(shapes):
    """The gather layout (default and with overflow rows) gives the COO path's values, input cotangents (its custom
    VJP, through the transposed layout) and value cotangents, in float64."""
    ops = shapes[1][1]
    coo, narrow = _coo_only(ops), _narrow(ops)
    assert ops.ell_index.shape[1] == ELL_WIDTH and narrow.ell_owner.shape[0] > 0 and narrow.ellt_owner.shape[0] > 0
    n = ops.n_vertices
    rng = np.random.default_rng(0)
    x, rx, ry = (jnp.asarray(rng.standard_normal((n, 4))) for _ in range(3))
    ref, _, _, xbar_ref, cot_ref = _gradient_checks(coo, x, rx, ry)
    for o in (ops, narrow):
        out, stacked, one_d, xbar, cot = _gradient_checks(o, x, rx, ry)
        for a, b in zip(out, ref, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13 * float(jnp.abs(b).max()))
        np.testing.assert_allclose(stacked, jnp.stack(ref, 1), rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(one_d, ref[1][:, 0], rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(xbar, xbar_ref, rtol=1e-12, atol=1e-12 * float(jnp.abs(xbar_ref).max()))
        # cotangents of the operator values reach the layout's weights (the COO ones mapped through the same
        # layout; the unused slots, which hold no entry, are not compared)
        width, rows, cols = o.ell_index.shape[1], np.asarray(o.grad_rows), np.asarray(o.grad_cols)
        _, _, want = ell_layout(rows, cols, np.asarray(cot_ref.grad_x), np.asarray(cot_ref.grad_y), n, width)
        _, _, used = ell_layout(rows, cols, np.ones(rows.shape), np.ones(rows.shape), n, width)
        got = np.asarray(cot.ell_weight)
        np.testing.assert_allclose(got[used > 0], want[used > 0], rtol=1e-12, atol=1e-12)
    net = _net()
    np.testing.assert_allclose(_apply(net, hks_features(ops), ops), _apply(net, hks_features(coo), coo),
                               rtol=1e-12, atol=1e-12)


def test_gather_layout_padding_vmap_and_grad(shapes):
    """Padded layouts (default overflow bound: shapes of the same (n, nnz) stack) give the unpadded input
    gradients under vmap; operators without a layout stay without one; too few overflow rows is an error."""
    n, nnz = 64, 400
    batch_ops = [_narrow(ops) for _, ops in shapes]
    padded = [pad_operators(o, n, nnz) for o in batch_ops]
    assert {p.ell_index.shape for p in padded} == {(n + -(-nnz // 3), 3)}
    batch = jax.tree.map(lambda *a: jnp.stack(a), *padded)
    rng = np.random.default_rng(1)
    xs = jnp.asarray(rng.standard_normal((2, n, 3)))
    ws = jnp.asarray(rng.standard_normal((2, n, 2, 3)))

    def f(o, x, w):
        return jax.grad(lambda x: jnp.sum(o.gradient_stacked(x) * w))(x)

    got = jax.jit(jax.vmap(f))(batch, xs, ws)
    for b, o in enumerate(batch_ops):
        m = o.n_vertices
        want = jax.jit(f)(_coo_only(o), xs[b, :m], ws[b, :m])
        np.testing.assert_allclose(got[b, :m], want, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(got[b, m:], 0.0)
    old = pad_operators(_coo_only(shapes[0][1]), n, nnz)
    assert old.ell_index is None and old.gradient(xs[0])[0].shape == (n, 3)
    with pytest.raises(ValueError, match="choose overflow >="):
        pad_operators(batch_ops[0], n, nnz, overflow=0)
