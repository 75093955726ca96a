"""Training, test-time adaptation and inference of deep functional maps (DiffusionNet features -> map layer).

Plain functions in the library's functional style: a network is an equinox module (a pytree), an optimiser an
optax transformation, a step returns new values and never mutates its inputs.

- :func:`train_step`: one compiled step (``eqx.filter_jit``, ``eqx.filter_value_and_grad``) on one pair: features
  of both shapes, the maps of :class:`~jaxspectral.nn.FmapLayer`, the loss (ULRSSM's unsupervised loss by
  default, :func:`~jaxspectral.nn.unsupervised_loss`), an optax update and DiffusionNet's projection of the
  diffusion times (``>= 1e-8``, as the reference clamps them).
- :func:`fit`: the loop over pairs, with progress, optional checkpoints; shapes are padded to size buckets
  (:func:`pad_sample`, through :func:`~jaxspectral.nn.pad_operators`) so that a dataset of many sizes compiles one
  program per pair of buckets, not one per pair.
- :func:`adapt`: test-time adaptation on one pair (N steps of the unsupervised loss; ULRSSM: 12-25 Adam steps),
  returning new weights; the input network is untouched.
- :func:`deep_match`: inference, a :class:`jaxspectral.MatchResult` like :func:`jaxspectral.match`'s, with
  optional ZoomOut.
- :func:`save_checkpoint` / :func:`load_checkpoint`: ``eqx.tree_serialise_leaves`` of (network, optimiser state,
  step).

Convention: a pair is ``(x, y)`` of :class:`Sample`; maps are ``C_xy`` (k, k) from x to y, ``p2p_yx`` (n_y,)
gives the vertex of x matching each vertex of y (``fmap_12`` and ``p2p_21`` of :func:`jaxspectral.match` with
x = 1, y = 2).
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from collections.abc import Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, PRNGKeyArray

from .._conversions import fmap_to_p2p, nearest_neighbors
from .._match import MatchResult
from .._progress import progress_bar
from .._refine import zoomout, zoomout_k2
from .._sparse import SparsityPattern, SymmetricSparse
from ._diffusionnet import project_diffusion_times
from ._fmap_layer import FmapLayer
from ._losses import ULRSSM_WEIGHTS, _l2_normalize, unsupervised_loss
from ._operators import DiffusionOperators, pad_operators

__all__ = [
    "Sample",
    "TrainResult",
    "make_optimizer",
    "pad_sample",
    "bucket_size",
    "pair_loss",
    "train_step",
    "fit",
    "adapt",
    "deep_match",
    "save_checkpoint",
    "load_checkpoint",
]

#: default size buckets (vertices): 1.5x apart, so padding wastes at most a third of a program's work
DEFAULT_BUCKETS = tuple(int(256 * 1.5**i) for i in range(14))  # 256 ... 49,269

#: how many times each compiled program of this module was traced (a test counts compilations with it)
TRACES: Counter = Counter()


class Sample(NamedTuple):
    """One shape ready for the network: ``inputs`` (n, c_in) (xyz, HKS or WKS features, zero rows at padding) and
    its :class:`~jaxspectral.nn.DiffusionOperators` ``ops`` (n vertices)."""

    inputs: Float[Array, "n c"]
    ops: DiffusionOperators


class TrainResult(NamedTuple):
    """Result of :func:`fit`: the trained ``net``, the optimiser state ``opt_state``, ``losses`` (steps,) the loss of
    every step, ``terms`` dict name -> (steps,) the unweighted terms, ``compilations`` the number of distinct padded
    pair shapes (programs) the run used, ``seconds`` wall time."""

    net: eqx.Module
    opt_state: Any
    losses: np.ndarray
    terms: dict
    compilations: int
    seconds: float


def make_optimizer(learning_rate: float = 1e-3, weight_decay: float = 0.0, steps: int | None = None,
                   final_learning_rate: float | None = None) -> optax.GradientTransformation:
    """Adam as the references train: ULRSSM Adam 1e-3 with a cosine decay to 1e-4 (``steps`` and
    ``final_learning_rate`` give the schedule); geomfum's trainer Adam 1e-3 with weight decay 1e-5 (``weight_decay``,
    decoupled: AdamW)."""
    lr: Any = learning_rate
    if steps is not None:
        alpha = 0.0 if final_learning_rate is None else final_learning_rate / learning_rate
        lr = optax.cosine_decay_schedule(learning_rate, steps, alpha=alpha)
    return optax.adamw(lr, weight_decay=weight_decay) if weight_decay else optax.adam(lr)


def bucket_size(n: int, buckets: Sequence[int] = DEFAULT_BUCKETS) -> int:
    """The smallest bucket ``>= n``; a ValueError when ``n`` exceeds the largest."""
    for b in sorted(buckets):
        if b >= n:
            return int(b)
    raise ValueError(f"a shape with {n} vertices exceeds the largest padding bucket ({max(buckets)}): pass "
                     f"buckets=(..., {n}) or larger, or remesh the shape")


def pad_sample(sample: Sample, n: int, nnz: int | None = None, overflow: int | None = None) -> Sample:
    """``sample`` padded to ``n`` vertices (zero input rows; :func:`~jaxspectral.nn.pad_operators` for the operators,
    ``nnz`` gradient entries, ``overflow`` rows of the gradients' gather layout). The network and the losses give the
    same values on the real vertices."""
    x, ops = sample
    if x.shape[0] != ops.n_vertices:
        raise ValueError(f"sample inputs have {x.shape[0]} rows but its operators {ops.n_vertices} vertices")
    if n < ops.n_vertices:
        raise ValueError(f"cannot pad a shape of {ops.n_vertices} vertices to the bucket n = {n}: the bucket is too "
                         "small (choose larger buckets)")
    return Sample(jnp.pad(x, ((0, n - x.shape[0]), (0, 0))), pad_operators(ops, n, nnz, overflow))


def _check_pair(x: Sample, y: Sample, where: str = "") -> None:
    for name, s in (("x", x), ("y", y)):
        if not isinstance(s, Sample):
            raise TypeError(f"{where}shape {name} must be a Sample(inputs, ops); got {type(s).__name__}")
        if not isinstance(s.ops, DiffusionOperators):
            raise TypeError(f"{where}shape {name}: ops must be DiffusionOperators; got {type(s.ops).__name__}")
        if s.inputs.ndim != 2 or s.inputs.shape[0] != s.ops.n_vertices:
            raise ValueError(f"{where}shape {name}: inputs of shape {tuple(s.inputs.shape)} do not match its operators "
                             f"of {s.ops.n_vertices} vertices")
    if x.inputs.shape[1] != y.inputs.shape[1]:
        raise ValueError(f"{where}the shapes' inputs differ in width: {x.inputs.shape[1]} and {y.inputs.shape[1]}")
    if x.ops.k != y.ops.k:
        raise ValueError(f"{where}the shapes' operators have different numbers of eigenpairs: {x.ops.k} and {y.ops.k}")


def pair_loss(
    net: eqx.Module,
    x: Sample,
    y: Sample,
    *,
    layer: FmapLayer,
    weights: dict[str, float] | None = None,
    key: PRNGKeyArray | None = None,
    inference: bool = False,
) -> tuple[Array, dict[str, Array]]:
    """The unsupervised loss of one pair: ``F = net(x)``, ``G = net(y)``, ``(C_xy, C_yx) = layer(F, G)``, then
    :func:`~jaxspectral.nn.unsupervised_loss` with ``weights`` (default :data:`~jaxspectral.nn.ULRSSM_WEIGHTS`).

    Returns
    -------
    total : scalar; terms : dict of the unweighted terms.
    """
    if not layer.bijective:
        raise ValueError("the unsupervised losses need both maps: use a bijective FmapLayer")
    kx, ky = (None, None) if key is None else jax.random.split(key)
    F = net(x.inputs, x.ops, key=kx, inference=inference)
    G = net(y.inputs, y.ops, key=ky, inference=inference)
    C_xy, C_yx = layer(F, G, x.ops, y.ops)
    return unsupervised_loss(C_xy, C_yx, F, G, x.ops, y.ops, **(ULRSSM_WEIGHTS if weights is None else weights))


@eqx.filter_jit
def _step(net, opt_state, x, y, key, optimizer, layer, weights):
    TRACES["train_step"] += 1

    def loss(net):
        return pair_loss(net, x, y, layer=layer, weights=weights, key=key)

    (total, terms), grads = eqx.filter_value_and_grad(loss, has_aux=True)(net)
    updates, opt_state = optimizer.update(grads, opt_state, eqx.filter(net, eqx.is_inexact_array))
    net = project_diffusion_times(eqx.apply_updates(net, updates))
    return net, opt_state, total, terms


def train_step(
    net: eqx.Module,
    opt_state: Any,
    x: Sample,
    y: Sample,
    key: PRNGKeyArray,
    *,
    optimizer: optax.GradientTransformation,
    layer: FmapLayer,
    weights: dict[str, float] | None = None,
) -> tuple[eqx.Module, Any, Array, dict[str, Array]]:
    """One optimisation step on the pair ``(x, y)``: loss and gradients (:func:`pair_loss`), an optax update, the
    diffusion times projected to ``>= 1e-8``.

    One compiled program per (network structure, pair shapes, optimiser, layer, weights): pass the same
    ``optimizer`` object every call and pad shapes to buckets (:func:`pad_sample`) to reuse it.

    Parameters
    ----------
    net : DiffusionNet (or any module ``net(inputs, ops, key=..., inference=...) -> (n, p)``)
    opt_state : optax state of ``optimizer.init(eqx.filter(net, eqx.is_inexact_array))``
    x, y : Sample
    key : PRNGKey
        Dropout randomness.
    optimizer : optax.GradientTransformation
    layer : FmapLayer
    weights : dict, optional
        Keywords of :func:`~jaxspectral.nn.unsupervised_loss` (default ULRSSM's).

    Returns
    -------
    net, opt_state, loss (scalar), terms (dict of scalars)
    """
    _check_pair(x, y)
    return _step(net, opt_state, x, y, key, optimizer, layer, _weights(weights))


def _weights(weights: dict | None) -> dict[str, float]:
    w = dict(ULRSSM_WEIGHTS if weights is None else weights)
    unknown = set(w) - {"bijectivity", "orthonormality", "coupling", "laplacian", "temperature"}
    if unknown:
        raise ValueError(f"unknown loss weights {sorted(unknown)}; expected bijectivity, orthonormality, coupling, "
                         "laplacian, temperature")
    return {name: float(val) for name, val in w.items()}


def _pad_pairs(pairs: Sequence[tuple[Sample, Sample]], buckets: Sequence[int] | None):
    """Pairs padded to buckets, with one ``nnz`` per vertex bucket (the largest its shapes need), so that every pair
    of the same buckets has the same array shapes."""
    if buckets is None:
        buckets = DEFAULT_BUCKETS
    shapes = [s for pair in pairs for s in pair]
    sizes = [bucket_size(s.ops.n_vertices, buckets) for s in shapes]
    nnz: dict[int, int] = {}
    ovf: dict[int, int] = {}  # overflow rows of the gather layout: the largest its shapes need, per bucket
    for s, b in zip(shapes, sizes, strict=True):
        nnz[b] = max(nnz.get(b, 0), s.ops.nnz)
        if s.ops.ell_owner is not None:
            ovf[b] = max(ovf.get(b, 0), s.ops.ell_owner.shape[0], s.ops.ellt_owner.shape[0])
    padded = [pad_sample(s, b, nnz[b], ovf.get(b)) for s, b in zip(shapes, sizes, strict=True)]
    return [(padded[2 * i], padded[2 * i + 1]) for i in range(len(pairs))]


def fit(
    net: eqx.Module,
    pairs: Sequence[tuple[Sample, Sample]],
    *,
    key: PRNGKeyArray,
    steps: int | None = None,
    epochs: int | None = None,
    optimizer: optax.GradientTransformation | None = None,
    opt_state: Any = None,
    layer: FmapLayer | None = None,
    weights: dict[str, float] | None = None,
    buckets: Sequence[int] | None = None,
    shuffle: bool = True,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int = 0,
    progress: bool | str | None = "auto",
) -> TrainResult:
    """Train ``net`` on ``pairs`` with :func:`train_step`, one pair per step (batch size 1, as ULRSSM).

    Parameters
    ----------
    net : DiffusionNet
    pairs : sequence of (Sample, Sample)
        Unpadded shapes; each is padded to the smallest of ``buckets`` that holds it.
    key : PRNGKey
        Order of the pairs (``shuffle``) and dropout.
    steps, epochs : int
        Number of steps, or of passes over the pairs (exactly one of them).
    optimizer : optax.GradientTransformation, optional
        Default :func:`make_optimizer` (Adam 1e-3). ``opt_state``: continue from a state (default fresh).
    layer : FmapLayer, optional
        Default ``FmapLayer.ulrssm(k=min(30, k of the operators))``.
    weights : dict, optional
        Loss weights (default :data:`~jaxspectral.nn.ULRSSM_WEIGHTS`).
    buckets : sequence of int, optional
        Padded vertex counts (default 256 * 1.5^i); a shape larger than the largest is an error.
    checkpoint : path, optional
        Where :func:`save_checkpoint` writes (network, optimiser state, step) every ``checkpoint_every`` steps
        (0: at the end only).
    progress : bool or "auto"
        Progress bar (:func:`jaxspectral._progress.progress_bar`) with the running loss.

    Returns
    -------
    TrainResult
    """
    if len(pairs) == 0:
        raise ValueError("fit needs at least one pair of shapes; got an empty sequence")
    if (steps is None) == (epochs is None):
        raise ValueError("pass exactly one of steps and epochs")
    for i, pair in enumerate(pairs):
        if len(pair) != 2:
            raise ValueError(f"pair {i} must be (x, y); got {len(pair)} items")
        _check_pair(*pair, where=f"pair {i}: ")
    total_steps = int(steps) if steps is not None else int(epochs) * len(pairs)
    if total_steps < 1:
        raise ValueError(f"steps must be positive; got {total_steps}")
    if layer is None:
        layer = FmapLayer.ulrssm(k=min(30, pairs[0][0].ops.k))
    optimizer = make_optimizer() if optimizer is None else optimizer
    if opt_state is None:
        opt_state = optimizer.init(eqx.filter(net, eqx.is_inexact_array))
    w = _weights(weights)
    padded = _pad_pairs(pairs, buckets)
    programs = {(a.ops.n_vertices, a.ops.nnz, b.ops.n_vertices, b.ops.nnz) for a, b in padded}
    order_key, key = jax.random.split(key)
    rng = np.random.default_rng(int(jax.random.randint(order_key, (), 0, 2**31 - 1)))
    losses, terms = np.zeros(total_steps), {}
    bar = progress_bar(total_steps, progress, desc="fit", unit="step")
    t0 = time.perf_counter()
    order: list[int] = []
    try:
        for step in range(total_steps):
            if not order:
                order = list(rng.permutation(len(padded)) if shuffle else range(len(padded)))
            x, y = padded[order.pop(0)]
            key, sub = jax.random.split(key)
            net, opt_state, loss, parts = _step(net, opt_state, x, y, sub, optimizer, layer, w)
            losses[step] = float(loss)
            for name, val in parts.items():
                terms.setdefault(name, np.zeros(total_steps))[step] = float(val)
            if not math.isfinite(losses[step]):
                raise FloatingPointError(f"the loss is {losses[step]} at step {step}: lower the learning rate or check "
                                         "the inputs (degenerate shapes, features that vanish)")
            bar.update()
            bar.set_postfix_str(f"loss {losses[step]:.4g}", refresh=False)
            if checkpoint is not None and checkpoint_every and (step + 1) % checkpoint_every == 0:
                save_checkpoint(checkpoint, net, opt_state, step + 1)
    finally:
        bar.close()
    if checkpoint is not None:
        save_checkpoint(checkpoint, net, opt_state, total_steps)
    return TrainResult(net, opt_state, losses, terms, len(programs), time.perf_counter() - t0)


def adapt(
    net: eqx.Module,
    x: Sample,
    y: Sample,
    *,
    steps: int = 15,
    key: PRNGKeyArray,
    learning_rate: float = 1e-3,
    layer: FmapLayer | None = None,
    weights: dict[str, float] | None = None,
    progress: bool | str | None = False,
) -> tuple[eqx.Module, np.ndarray]:
    """Test-time adaptation on one pair: ``steps`` Adam steps of the unsupervised loss from ``net``'s weights
    (trained or fresh), with a fresh optimiser (ULRSSM adapts each test pair with 12-25 steps, then restores the
    weights; here the input ``net`` is never modified, the adapted copy is returned).

    Returns
    -------
    adapted net; losses (steps,) the loss before each step.
    """
    if steps < 1:
        raise ValueError(f"steps must be positive; got {steps}")
    res = fit(net, [(x, y)], key=key, steps=steps, optimizer=_adam(learning_rate), layer=layer, weights=weights,
              buckets=(x.ops.n_vertices, y.ops.n_vertices), shuffle=False, progress=progress)
    return res.net, res.losses


_OPTIMIZERS: dict[float, optax.GradientTransformation] = {}


def _adam(lr: float) -> optax.GradientTransformation:
    """One Adam object per learning rate, so that repeated adaptations reuse the compiled step."""
    return _OPTIMIZERS.setdefault(float(lr), optax.adam(float(lr)))


def _diag_mass(mass: Array) -> SymmetricSparse:
    return SymmetricSparse(SparsityPattern.diagonal(mass.shape[0]), mass, jnp.zeros(0, mass.dtype))


@eqx.filter_jit
def _features_and_maps(net, x, y, layer):
    TRACES["deep_match"] += 1
    F = net(x.inputs, x.ops, inference=True)
    G = net(y.inputs, y.ops, inference=True)
    C_xy, C_yx = layer(F, G, x.ops, y.ops)
    return F, G, C_xy, C_yx


def deep_match(
    net: eqx.Module,
    x: Sample,
    y: Sample,
    *,
    layer: FmapLayer | None = None,
    refine: str | None = "zoomout",
    k_final: int = 50,
    k_start: int | None = None,
    oversample: float = 1.2,
    p2p_from: str = "fmap",
    adapt_steps: int = 0,
    key: PRNGKeyArray | None = None,
    learning_rate: float = 1e-3,
    weights: dict[str, float] | None = None,
    nn_dtype: Any = jnp.float32,
) -> MatchResult:
    """Match two shapes with learned features: :class:`jaxspectral.MatchResult` with x as mesh 1 and y as mesh 2.

    Pipeline: optional test-time adaptation (:func:`adapt`, ``adapt_steps`` > 0, needs ``key``); features of both
    shapes (dropout off); ``C_xy`` from the layer; ``p2p_yx`` by nearest neighbours in the spectral embedding
    (``p2p_from="fmap"``, :func:`jaxspectral.fmap_to_p2p`, ULRSSM's choice for near-isometric pairs) or between the
    L2-normalised features (``"features"``, its choice for non-isometric pairs); then ZoomOut to ``k_final``
    (``refine="zoomout"``, :func:`jaxspectral.zoomout` with ``oversample``), or none.

    ZoomOut starts from the layer's ``k x k`` map (``p2p_from="fmap"``) or from the features' point map projected
    on ``k`` functions (``"features"``); with ``k_start`` it starts from the point map (either) projected on the
    first ``k_start`` functions, ``Phi_y^T M_y Phi_x[p2p_yx]``: the low frequencies of a map are the reliable ones,
    and a small start lets ZoomOut rebuild the rest (cat -> lion, xyz inputs, a fresh width-64 network,
    ``benchmarks/RESULTS.md``: geodesic error x1000 19.9 from ``k_start=10`` against 65.9 from the layer's 30 x 30
    map).

    Returns
    -------
    MatchResult
        ``fmap_12`` the refined map (or the layer's), ``p2p_21`` (n_y,), ``fmap_fit`` / ``p2p_fit`` the layer's map
        and its point map, ``evals*`` / ``evecs*`` the operators' bases, ``descr1`` / ``descr2`` the learned
        features, ``weights`` the settings (the layer's, ``adapt_steps``, ``k_start``), ``timings`` seconds (``adapt``,
        ``features``, ``refine``, ``total``).
    """
    _check_pair(x, y)
    if k_start is not None and not 1 <= k_start <= min(x.ops.k, y.ops.k):
        raise ValueError(f"k_start = {k_start} must be in [1, {min(x.ops.k, y.ops.k)}] (the operators' eigenpairs)")
    if refine not in ("zoomout", None):
        raise ValueError(f"unknown refine {refine!r}; expected 'zoomout' or None")
    if p2p_from not in ("fmap", "features"):
        raise ValueError(f"unknown p2p_from {p2p_from!r}; expected 'fmap' or 'features'")
    layer = FmapLayer.ulrssm(k=min(30, x.ops.k)) if layer is None else layer
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    if adapt_steps:
        if key is None:
            raise ValueError("adapt_steps > 0 needs a key (dropout and the adaptation's randomness)")
        net, _ = adapt(net, x, y, steps=adapt_steps, key=key, learning_rate=learning_rate, layer=layer,
                       weights=weights)
    timings["adapt"] = time.perf_counter() - t0
    F, G, C_xy, _ = jax.block_until_ready(_features_and_maps(net, x, y, layer))
    if p2p_from == "fmap":
        p2p_fit = fmap_to_p2p(C_xy, x.ops.evecs, y.ops.evecs, score_dtype=nn_dtype)
    else:
        p2p_fit = nearest_neighbors(_l2_normalize(F), _l2_normalize(G), score_dtype=nn_dtype)
    p2p_fit = jax.block_until_ready(p2p_fit)
    timings["features"] = time.perf_counter() - t0 - timings["adapt"]
    if refine == "zoomout":
        k = C_xy.shape[1] if k_start is None else int(k_start)
        if k_final < k:
            raise ValueError(f"k_final = {k_final} is smaller than the start map size k = {k} (the layer's k or "
                             "k_start)")
        if zoomout_k2(k_final, oversample) > min(x.ops.k, y.ops.k):
            raise ValueError(f"ZoomOut to k_final = {k_final} with oversample = {oversample} needs "
                             f"{zoomout_k2(k_final, oversample)} eigenpairs; the operators have {x.ops.k} and "
                             f"{y.ops.k}")
        C = C_xy  # square: zoomout pads it with zero rows when oversampling
        if p2p_from == "features" or k_start is not None:  # start ZoomOut from the point map on k functions
            C = y.ops.evecs[:, :k].T @ (y.ops.mass[:, None] * x.ops.evecs[p2p_fit, :k])
        fmap, p2p = zoomout(C, x.ops.evecs, y.ops.evecs, _diag_mass(y.ops.mass), k_end=k_final, oversample=oversample,
                            nn_dtype=nn_dtype)
        p2p = jax.block_until_ready(p2p)
    else:
        fmap, p2p = C_xy, p2p_fit
    timings["refine"] = time.perf_counter() - t0 - timings["adapt"] - timings["features"]
    timings["total"] = time.perf_counter() - t0
    settings = {"k": layer.k, "lam": layer.lam, "mask": layer.mask, "gamma": layer.gamma, "adapt_steps": adapt_steps,
                "k_start": k_start}
    return MatchResult(fmap, p2p, C_xy, p2p_fit, x.ops.evals, x.ops.evecs, y.ops.evals, y.ops.evecs, F, G, settings,
                       timings)


def save_checkpoint(path: str | os.PathLike, net: eqx.Module, opt_state: Any = None, step: int = 0) -> None:
    """Write ``(net, opt_state, step)`` with ``eqx.tree_serialise_leaves`` (array leaves only; the structure comes
    from the ``like`` arguments of :func:`load_checkpoint`). Written to a temporary file, then renamed."""
    path = os.fspath(path)
    tmp = path + ".tmp"
    eqx.tree_serialise_leaves(tmp, (net, opt_state, jnp.asarray(step, jnp.int32)))
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike, net_like: eqx.Module, opt_state_like: Any = None
                    ) -> tuple[eqx.Module, Any, int]:
    """Read a :func:`save_checkpoint` file into the structure of ``net_like`` (e.g. a freshly built network of the
    same configuration) and ``opt_state_like`` (``optimizer.init(...)``, or None if none was saved).

    Returns
    -------
    net, opt_state, step
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        net, opt_state, step = eqx.tree_deserialise_leaves(path, (net_like, opt_state_like, jnp.asarray(0, jnp.int32)))
    except (ValueError, RuntimeError, EOFError) as err:
        raise ValueError(f"checkpoint {path} does not fit the given network/optimiser structure (another width, "
                         f"number of blocks, channels or dtype?): {err}") from err
    return net, opt_state, int(step)
