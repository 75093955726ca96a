"""Training deep functional maps: the step lowers the loss, padding to buckets changes nothing and bounds the number
of compiled programs, checkpoints round-trip, test-time adaptation leaves its input untouched, inference returns
a MatchResult, bad input is refused with a clear message."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxspectral as js
from jaxspectral.nn import DiffusionNet, diffusion_operators, wks_features
from jaxspectral.nn import _train as T
from jaxspectral.nn._fmap_layer import FmapLayer

K_OPS, K, WIDTH = 24, 12, 8
LAYER = FmapLayer.ulrssm(k=K)


def _bumpy(sub: int, seed: int = 0) -> js.Mesh:
    """An asymmetric bumpy sphere (no symmetry to confuse the map), sampled by an icosphere of ``sub`` levels."""
    rng = np.random.default_rng(seed)
    coef = rng.standard_normal((3, 3))
    p = np.asarray(js.shapes.icosphere(sub).vertices)
    r = 1.0 + 0.25 * np.tanh(p @ coef[0]) * np.sin(2 * p @ coef[1]) + 0.15 * np.cos(3 * p @ coef[2])
    return js.Mesh(p * r[:, None], js.shapes.icosphere(sub).faces)


def _sample(mesh) -> T.Sample:
    ops = diffusion_operators(mesh, k=K_OPS, dtype=jnp.float64)
    return T.Sample(wks_features(ops, 16), ops)


@pytest.fixture(scope="module")
def shapes():
    """Two bumpy spheres of 162 vertices (different bumps) and one of 642."""
    return _sample(_bumpy(2, 0)), _sample(_bumpy(2, 1)), _sample(_bumpy(3, 0))


def _net(seed=0):
    return DiffusionNet(16, 16, width=WIDTH, n_blocks=1, dropout=False, dtype=jnp.float64, key=jax.random.PRNGKey(seed))


@pytest.fixture(scope="module")
def optimizer():
    """The Adam object ``adapt(learning_rate=1e-2)`` uses: tests that step the same shapes share its programs."""
    return T._adam(1e-2)


def _leaves(tree):
    return [np.asarray(a) for a in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


def test_train_step_lowers_the_loss(shapes, optimizer):
    a, _, c = shapes
    net = _net()
    state = optimizer.init(eqx.filter(net, eqx.is_inexact_array))
    losses = []
    for i in range(12):
        net, state, loss, terms = T.train_step(net, state, a, c, jax.random.PRNGKey(i), optimizer=optimizer,
                                               layer=LAYER)
        losses.append(float(loss))
        assert set(terms) == {"bijectivity", "orthonormality", "coupling"}
    assert np.all(np.isfinite(losses)) and losses[-1] < 0.98 * losses[0], losses
    assert np.all(np.diff(losses) < 1e-3 * losses[0]), losses  # a steady descent


def test_padding_changes_nothing(shapes):
    a, _, c = shapes
    net = _net()
    loss = eqx.filter_jit(lambda net, x, y: T.pair_loss(net, x, y, layer=LAYER, inference=True)[0])
    ref = loss(net, a, c)
    out = loss(net, T.pad_sample(a, 200, a.ops.nnz + 50), T.pad_sample(c, 700))
    np.testing.assert_allclose(float(out), float(ref), rtol=1e-10)


def test_buckets_bound_the_compilations(shapes, optimizer, tmp_path):
    a, b, c = shapes
    pairs = [(a, c), (a, b), (b, c), (b, a)]  # 162, 162 and 642 vertices
    before = T.TRACES["train_step"]
    res = T.fit(_net(), pairs, key=jax.random.PRNGKey(0), epochs=1, optimizer=optimizer, layer=LAYER,
                buckets=(256, 1024), progress=False, checkpoint=tmp_path / "run.eqx", checkpoint_every=3)
    assert res.compilations == 2
    assert T.TRACES["train_step"] - before == 2  # buckets (256, 1024) and (256, 256)
    assert res.losses.shape == (4,) and np.all(np.isfinite(res.losses))
    like = _net(5)
    net, _, step = T.load_checkpoint(tmp_path / "run.eqx", like, optimizer.init(eqx.filter(like, eqx.is_inexact_array)))
    assert step == 4  # written at step 3 and at the end
    for u, v in zip(_leaves(net), _leaves(res.net), strict=True):
        np.testing.assert_array_equal(u, v)
    before = T.TRACES["train_step"]
    T.fit(res.net, pairs[:2], key=jax.random.PRNGKey(1), steps=2, optimizer=optimizer, opt_state=res.opt_state,
          layer=LAYER, buckets=(256, 1024), progress=False)
    assert T.TRACES["train_step"] == before  # the same programs again


def test_checkpoint_round_trip(shapes, optimizer, tmp_path):
    a, _, c = shapes
    net = _net(1)
    state = optimizer.init(eqx.filter(net, eqx.is_inexact_array))
    net, state, _, _ = T.train_step(net, state, a, c, jax.random.PRNGKey(0), optimizer=optimizer, layer=LAYER)
    path = tmp_path / "model.eqx"
    T.save_checkpoint(path, net, state, 7)
    fresh = _net(2)
    net2, state2, step = T.load_checkpoint(path, fresh, optimizer.init(eqx.filter(fresh, eqx.is_inexact_array)))
    assert step == 7
    for u, v in zip(_leaves((net, state)), _leaves((net2, state2)), strict=True):
        np.testing.assert_array_equal(u, v)
    with pytest.raises(ValueError, match="does not fit the given network"):
        T.load_checkpoint(path, DiffusionNet(16, 16, width=WIDTH + 1, n_blocks=1, dtype=jnp.float64,
                                             key=jax.random.PRNGKey(0)))
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        T.load_checkpoint(tmp_path / "missing.eqx", fresh)


def test_adaptation_leaves_the_input_untouched(shapes):
    a, _, c = shapes
    net = _net(3)
    before = _leaves(net)
    adapted, losses = T.adapt(net, a, c, steps=6, key=jax.random.PRNGKey(0), learning_rate=1e-2, layer=LAYER)
    for u, v in zip(before, _leaves(net), strict=True):
        np.testing.assert_array_equal(u, v)
    assert any(not np.array_equal(u, v) for u, v in zip(before, _leaves(adapted), strict=True))
    assert losses.shape == (6,) and losses[-1] < losses[0]


def test_deep_match_fields(shapes):
    a, _, c = shapes
    net = _net(4)
    res = T.deep_match(net, a, c, layer=LAYER, k_final=16)
    assert isinstance(res, js.MatchResult)
    k2 = js.zoomout_k2(16, 1.2)
    assert res.fmap_12.shape == (k2, 16) and res.fmap_fit.shape == (K, K)
    assert res.p2p_21.shape == (c.ops.n_vertices,) and res.p2p_fit.shape == (c.ops.n_vertices,)
    for p in (res.p2p_21, res.p2p_fit):
        assert 0 <= int(p.min()) and int(p.max()) < a.ops.n_vertices
    assert res.descr1.shape == (a.ops.n_vertices, 16) and res.evecs2.shape == (c.ops.n_vertices, K_OPS)
    assert set(res.timings) == {"adapt", "features", "refine", "total"}
    plain = T.deep_match(net, a, c, layer=LAYER, refine=None, p2p_from="features")
    assert plain.fmap_12.shape == (K, K) and plain.p2p_21.shape == (c.ops.n_vertices,)
    np.testing.assert_allclose(np.asarray(plain.fmap_fit), np.asarray(res.fmap_fit))
    with pytest.raises(ValueError, match="needs 60 eigenpairs; the operators have 24 and 24"):
        T.deep_match(net, a, c, layer=LAYER, k_final=50)
    # ZoomOut from the layer's point map projected on the first k_start functions
    small = T.deep_match(net, a, c, layer=LAYER, k_final=16, k_start=6)
    np.testing.assert_array_equal(np.asarray(small.p2p_fit), np.asarray(res.p2p_fit))
    C6 = c.ops.evecs[:, :6].T @ (c.ops.mass[:, None] * a.ops.evecs[res.p2p_fit, :6])
    ref_map, ref_p2p = js.zoomout(C6, a.ops.evecs, c.ops.evecs, T._diag_mass(c.ops.mass), k_end=16, oversample=1.2,
                                  nn_dtype=jnp.float32)
    np.testing.assert_array_equal(np.asarray(small.p2p_21), np.asarray(ref_p2p))
    np.testing.assert_allclose(np.asarray(small.fmap_12), np.asarray(ref_map), atol=1e-12)
    assert small.weights["k_start"] == 6 and small.fmap_12.shape == (k2, 16)
    with pytest.raises(ValueError, match=r"k_start = 0 must be in \[1, 24\]"):
        T.deep_match(net, a, c, layer=LAYER, k_final=16, k_start=0)
    with pytest.raises(ValueError, match="k_final = 16 is smaller than the start map size k = 20"):
        T.deep_match(net, a, c, layer=LAYER, k_final=16, k_start=20)
    with pytest.raises(ValueError, match="adapt_steps > 0 needs a key"):
        T.deep_match(net, a, c, layer=LAYER, adapt_steps=2)


def test_bad_input(shapes, optimizer):
    a, b, c = shapes
    net = _net()
    with pytest.raises(ValueError, match="at least one pair"):
        T.fit(net, [], key=jax.random.PRNGKey(0), steps=1)
    with pytest.raises(ValueError, match="exactly one of steps and epochs"):
        T.fit(net, [(a, c)], key=jax.random.PRNGKey(0))
    mismatched = T.Sample(c.inputs, a.ops)  # 642 input rows, operators of 162 vertices
    with pytest.raises(ValueError, match=r"pair 0: shape y: inputs of shape \(642, 16\) do not match its operators of "
                                         "162 vertices"):
        T.fit(net, [(a, mismatched)], key=jax.random.PRNGKey(0), steps=1)
    with pytest.raises(ValueError, match="642 vertices exceeds the largest padding bucket \\(256\\)"):
        T.fit(net, [(a, c)], key=jax.random.PRNGKey(0), steps=1, buckets=(256,))
    with pytest.raises(ValueError, match="inputs differ in width"):
        T.train_step(net, None, a, T.Sample(c.inputs[:, :3], c.ops), jax.random.PRNGKey(0), optimizer=optimizer,
                     layer=LAYER)
    with pytest.raises(ValueError, match="unknown loss weights \\['bij'\\]"):
        T.fit(net, [(a, b)], key=jax.random.PRNGKey(0), steps=1, weights={"bij": 1.0})
    with pytest.raises(ValueError, match="bucket is too small"):
        T.pad_sample(c, 300)
