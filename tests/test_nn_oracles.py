"""DiffusionNet against its references (oracle extra): the operators against diffusion-net's ``compute_operators``
recipe (potpourri3d's cotangent Laplacian and vertex areas, SciPy shift-invert, geomfum's frame and gradient
routines) in float64 on the lion and a point cloud, and the network's forward pass against geomfum's torch
DiffusionNet with copied weights, both gradient-feature variants, in float32."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxspectral as js
from jaxspectral.nn import DiffusionNet, diffusion_operators, hks_features, xyz_features

pytestmark = pytest.mark.oracle

EPS = 1e-8


def _reference_eigenpairs(L, mass, k):
    """diffusion-net's eigensolve: ``eigsh(L + eps I, k, M=diag(mass), sigma=eps)``, evals clipped at 0."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    evals, evecs = sla.eigsh((L + sp.identity(L.shape[0]) * EPS).tocsc(), k=k, M=sp.diags(mass), sigma=EPS)
    return np.clip(evals, 0.0, None), evecs


def _reference_gradient(points, frames, edges):
    """geomfum's (= diffusion-net's ``build_grad``) per-vertex least squares over the directed ``edges`` (e, 2)."""
    from geomfum.shape.shape_utils import compute_edge_tangent_vectors, compute_gradient_matrix_fem

    G = compute_gradient_matrix_fem(points, edges, compute_edge_tangent_vectors(points, edges, frames))
    return G.real.toarray(), G.imag.toarray()


def _assert_eigenpairs(ops, evals, evecs, mass):
    # 1e-8 relative; the regularised null eigenvalue (about 1e-8 / mean(mass), an artefact of ``L + eps I``)
    # within 1e-8 of lambda_1
    np.testing.assert_allclose(ops.evals, evals, rtol=1e-8, atol=1e-8 * evals[1])
    E = np.asarray(ops.evecs)
    sign = np.sign(np.sum(E * evecs * mass[:, None], axis=0))
    np.testing.assert_allclose(E, evecs * sign, rtol=0, atol=1e-8 * np.abs(evecs).max())


@pytest.fixture(scope="module")
def lion64(lion):
    pytest.importorskip("geomfum", reason="needs the oracle extra (make oracle)")
    return lion, diffusion_operators(lion, k=128, dtype=jnp.float64)


def test_mesh_operators_equal_reference(lion64, geomfum_numpy):
    pp3d = pytest.importorskip("potpourri3d", reason="needs the oracle extra (make oracle)")
    from geomfum.shape import TriangleMesh

    lion, ops = lion64
    v, f = np.asarray(lion.vertices, np.float64), np.asarray(lion.faces)
    L = pp3d.cotan_laplacian(v, f, denom_eps=1e-10)
    mass = pp3d.vertex_areas(v, f)
    mass = mass + EPS * np.mean(mass)
    np.testing.assert_allclose(ops.mass, mass, rtol=1e-12)
    _assert_eigenpairs(ops, *_reference_eigenpairs(L, mass, 128), mass)
    frames = TriangleMesh(v, f).vertex_tangent_frames
    np.testing.assert_allclose(ops.frames, frames, rtol=0, atol=1e-8)
    coo = L.tocoo()
    off = coo.row != coo.col  # diffusion-net: the gradient uses the Laplacian's edges, both directions
    gx_ref, gy_ref = _reference_gradient(v, frames, np.stack([coo.row[off], coo.col[off]], 1))
    gx, gy = ops.gradient_matrices()
    np.testing.assert_allclose(gx, gx_ref, rtol=0, atol=1e-8 * np.abs(gx_ref).max())
    np.testing.assert_allclose(gy, gy_ref, rtol=0, atol=1e-8 * np.abs(gy_ref).max())


def test_geomfum_gradient_uses_one_edge_direction(lion64, geomfum_numpy):
    """geomfum 1.0.0's ``TriangleMesh.gradient`` fits each vertex's gradient to its higher-numbered neighbours only
    (``edges[:, 1] > edges[:, 0]``): vertices without such neighbours get a zero gradient. Ours has none."""
    from geomfum.shape import TriangleMesh

    lion, ops = lion64
    G = TriangleMesh(np.asarray(lion.vertices, np.float64), np.asarray(lion.faces)).gradient.gradient_matrix
    zero_rows_geomfum = np.flatnonzero(np.abs(G).sum(axis=1).A.ravel() == 0)
    gx, gy = ops.gradient_matrices()
    assert lion.n_vertices - 1 in zero_rows_geomfum and zero_rows_geomfum.size > 100
    assert np.all(np.abs(gx).sum(1) + np.abs(gy).sum(1) > 0)


def test_point_cloud_operators_equal_reference(lion, geomfum_numpy):
    pytest.importorskip("geomfum", reason="needs the oracle extra (make oracle)")
    sklearn_neighbors = pytest.importorskip("sklearn.neighbors", reason="needs scikit-learn (diffusion-net's kNN)")
    from geomfum.shape.shape_utils import compute_tangent_frames

    p = np.asarray(lion.vertices, np.float64)[::5].copy()
    cloud = js.PointCloud(p)
    ops = diffusion_operators(cloud, k=64, dtype=jnp.float64)
    # eigenpairs: the reference's solve on the library's point-cloud Laplacian (which differs from
    # robust_laplacian's by design, see jaxspectral._pointcloud), mass unregularised as the reference
    C, M = js.point_cloud_laplacian(p, triangles=cloud.triangles)
    mass = np.asarray(M.diag)
    np.testing.assert_allclose(ops.mass, mass, rtol=1e-12)
    _assert_eigenpairs(ops, *_reference_eigenpairs(C.to_scipy(), mass, 64), mass)
    # diffusion-net's kNN (sklearn KDTree, self omitted) and PCA normals (SVD of the offsets)
    _, nbrs = sklearn_neighbors.KDTree(p).query(p, k=31)
    keep = nbrs != np.arange(len(p))[:, None]
    keep[keep.all(axis=1), -1] = False
    nbrs = nbrs[keep].reshape(len(p), 30)
    _, _, vh = np.linalg.svd(p[nbrs] - p[:, None, :], full_matrices=False)
    normals = vh[:, 2, :] / np.linalg.norm(vh[:, 2, :], axis=-1, keepdims=True)
    frames = compute_tangent_frames(p, normals)
    # PCA normals are unoriented: their sign is LAPACK's for the neighbour order, and the kNN libraries order
    # equidistant neighbours differently (2 of 1000 normals here); compare up to that per-point sign s, which
    # flips the normal, basis_y and grad_y
    s = np.sign(np.sum(np.asarray(ops.frames)[:, 2] * frames[:, 2], axis=1))
    np.testing.assert_allclose(ops.frames, frames * np.stack([np.ones_like(s), s, s], 1)[:, :, None], atol=1e-8)
    edges = np.stack([np.repeat(np.arange(len(p)), 30), nbrs.ravel()], 1)
    gx_ref, gy_ref = _reference_gradient(p, frames, edges)
    gx, gy = ops.gradient_matrices()
    np.testing.assert_allclose(gx, gx_ref, rtol=0, atol=1e-8 * np.abs(gx_ref).max())
    np.testing.assert_allclose(gy, gy_ref * s[:, None], rtol=0, atol=1e-8 * np.abs(gy_ref).max())


# -- the network against geomfum's torch DiffusionNet -------------------------------------------------------------


def _torch_sparse(torch, rows, cols, vals, n):
    idx = torch.tensor(np.stack([np.asarray(rows), np.asarray(cols)]), dtype=torch.int64)
    return torch.sparse_coo_tensor(idx, torch.tensor(np.asarray(vals)), (n, n), check_invariants=False).coalesce()


def _copy_weights(ref, net: DiffusionNet) -> DiffusionNet:
    """Our network with the torch model's weights (nn.Linear layout (out, in) is equinox's)."""

    def t(x, like):
        return jnp.asarray(x.detach().numpy(), like.dtype)

    net = eqx_tree_at(net, lambda m: (m.first_linear.weight, m.first_linear.bias),
                      (t(ref.first_linear.weight, net.first_linear.weight), t(ref.first_linear.bias,
                                                                              net.first_linear.bias)))
    net = eqx_tree_at(net, lambda m: (m.last_linear.weight, m.last_linear.bias),
                      (t(ref.last_linear.weight, net.last_linear.weight), t(ref.last_linear.bias,
                                                                            net.last_linear.bias)))
    for i, rb in enumerate(ref.blocks):
        blk = net.blocks[i]
        lin = [m for m in rb.mlp if m.__class__.__name__ == "Linear"]
        assert len(lin) == len(blk.mlp.layers)
        net = eqx_tree_at(net, lambda m, i=i: m.blocks[i].diffusion.diffusion_time,
                          t(rb.diffusion.diffusion_time, blk.diffusion.diffusion_time))
        net = eqx_tree_at(net, lambda m, i=i: (m.blocks[i].gradient_features.A_re.weight,
                                               m.blocks[i].gradient_features.A_im.weight),
                          (t(rb.gradient_features.A_re.weight, blk.gradient_features.A_re.weight),
                           t(rb.gradient_features.A_im.weight, blk.gradient_features.A_im.weight)))
        for j, lj in enumerate(lin):
            net = eqx_tree_at(net, lambda m, i=i, j=j: (m.blocks[i].mlp.layers[j].weight,
                                                         m.blocks[i].mlp.layers[j].bias),
                              (t(lj.weight, blk.mlp.layers[j].weight), t(lj.bias, blk.mlp.layers[j].bias)))
    return net


def eqx_tree_at(tree, where, value):
    return eqx.tree_at(where, tree, value)


@pytest.fixture(scope="module")
def lion32(lion):
    pytest.importorskip("geomfum", reason="needs the oracle extra (make oracle)")
    v = np.asarray(lion.vertices, np.float64)
    mesh = lion.replace(vertices=jnp.asarray(v / np.sqrt(float(lion.total_area))))  # unit area, as the experiments
    return mesh, diffusion_operators(mesh, k=128, dtype=jnp.float32)


@pytest.mark.parametrize("variant", ["ulrssm", "original"])
@pytest.mark.parametrize("inputs", ["hks", "xyz"])
def test_forward_equals_geomfum(lion32, variant, inputs, geomfum_numpy):
    torch = pytest.importorskip("torch", reason="needs the oracle extra (make oracle)")
    import geomfum.wrap.diffusionnet as gdn

    mesh, ops = lion32
    x = hks_features(ops) if inputs == "hks" else xyz_features(mesh.vertices.astype(jnp.float32))
    c_in = x.shape[1]
    torch.manual_seed(0)
    ref = gdn.DiffusionNet(c_in, 32, hidden_channels=128, n_block=4).float().eval()
    if variant == "original":
        # diffusion-net's transform: Im = A_re gy + A_im gx (geomfum's, ULRSSM's: A_re gx + A_im gy)
        def original_forward(self, v):
            re = self.A_re(v[..., 0]) - self.A_im(v[..., 1])
            im = self.A_re(v[..., 1]) + self.A_im(v[..., 0])
            return torch.tanh(v[..., 0] * re + v[..., 1] * im)

        for b in ref.blocks:
            b.gradient_features.forward = original_forward.__get__(b.gradient_features)
    with torch.no_grad():  # diffusion times away from their initial 0 (one negative: both clamp it to 1e-8)
        g = torch.Generator().manual_seed(1)
        for b in ref.blocks:
            b.diffusion.diffusion_time.copy_(torch.rand(128, generator=g) * 0.05)
            b.diffusion.diffusion_time[0] = -1.0
    net = DiffusionNet(c_in, 32, gradient_features=variant, dtype=jnp.float32, key=jax.random.key(0))
    net = _copy_weights(ref, net)
    n = ops.n_vertices
    tops = [torch.tensor(np.asarray(a))[None] for a in (ops.frames, ops.mass, ops.evals, ops.evecs)]
    gX = _torch_sparse(torch, ops.grad_rows, ops.grad_cols, ops.grad_x, n)[None]
    gY = _torch_sparse(torch, ops.grad_rows, ops.grad_cols, ops.grad_y, n)[None]
    L = torch.zeros((1, n, n)).to_sparse()  # unused by the spectral method
    with torch.no_grad():
        xt = torch.tensor(np.asarray(x))[None]
        out_ref = ref(xt, None, xt, tops[0], tops[1], L, tops[2], tops[3], gX, gY)[0].numpy()
    out = np.asarray(eqx.filter_jit(lambda m, a, o: m(a, o, inference=True))(net, x, ops))
    assert out.dtype == np.float32
    err = np.abs(out - out_ref).max() / np.abs(out_ref).max()
    assert err < 1e-5, err


def test_geomfum_global_mean_sums_over_channels(geomfum_numpy):
    """geomfum 1.0.0's ``output_at="global_mean"`` sums ``x * mass`` over the channel axis (``dim=-1``), giving one
    value per vertex instead of a mass-weighted mean per channel; ours is the mean over the vertices."""
    torch = pytest.importorskip("torch", reason="needs the oracle extra (make oracle)")
    import geomfum.wrap.diffusionnet as gdn

    torch.manual_seed(0)
    ref = gdn.DiffusionNet(3, 4, hidden_channels=8, n_block=1, output_at="global_mean").eval()
    n, k = 50, 10
    x, mass = torch.randn(1, n, 3), torch.rand(1, n)
    G = torch.zeros(n, n).to_sparse()[None]
    with torch.no_grad():
        out = ref(x, None, x, None, mass, None, torch.rand(1, k), torch.randn(1, n, k), G, G)
    assert tuple(out.shape) == (1, n)  # not (1, 4)
