"""DiffusionNet (Sharp, Attaiki, Crane, Ovsjanikov 2022) as equinox modules, equal to the reference's forward pass.

Network: ``first_linear`` (C_in -> width), ``n_blocks`` :class:`DiffusionNetBlock`, ``last_linear``
(width -> C_out), optional output averaging and last activation. A block diffuses its input with learned
per-channel times (:class:`LearnedTimeDiffusion`), takes tangent gradients of the diffused features
(:meth:`DiffusionOperators.gradient`), forms rotation-invariant gradient features
(:class:`SpatialGradientFeatures`), and applies a :class:`MiniMLP` to ``[x, x_diffused, gradient_features]``
with a residual connection.

Two published gradient-feature transforms exist (see ``gradient_features``): diffusion-net's complex-linear map
("original") and the one of ULRSSM / geomfum ("ulrssm"); they are different function families, so weights of one
do not transfer to the other.

Conventions: features are (n, C) for one shape (``vmap`` for a batch of padded shapes); parameters follow
PyTorch's ``nn.Linear`` layout (``weight`` (out, in)), so reference weights copy over one to one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from ._operators import DiffusionOperators

__all__ = ["DiffusionNet", "DiffusionNetBlock", "LearnedTimeDiffusion", "MiniMLP", "SpatialGradientFeatures",
           "project_diffusion_times"]

#: lower bound of the diffusion times (the reference clamps them to this in place before every forward pass)
MIN_DIFFUSION_TIME = 1e-8

GradientFeatures = Literal["original", "ulrssm"]


def _linear(layer: eqx.nn.Linear, x: Array) -> Array:
    """``layer`` on the rows of ``x`` (n, in) -> (n, out)."""
    y = x @ layer.weight.T
    return y if layer.bias is None else y + layer.bias[None, :]


def _split(key: PRNGKeyArray | None, n: int) -> list:
    return [None] * n if key is None else list(jax.random.split(key, n))


class MiniMLP(eqx.Module):
    """Linear layers with ReLU between them; with ``dropout``, ``Dropout(0.5)`` before every linear layer but
    the first (the reference's ``MiniMLP``)."""

    layers: tuple[eqx.nn.Linear, ...]
    dropout: eqx.nn.Dropout | None

    def __init__(self, sizes: Sequence[int], *, dropout: bool = False, dtype=None, key: PRNGKeyArray):
        keys = jax.random.split(key, len(sizes) - 1)
        self.layers = tuple(eqx.nn.Linear(a, b, dtype=dtype, key=k)
                            for a, b, k in zip(sizes[:-1], sizes[1:], keys, strict=True))
        self.dropout = eqx.nn.Dropout(0.5) if dropout else None

    def __call__(self, x: Float[Array, "n c"], *, key: PRNGKeyArray | None = None, inference: bool = False
                 ) -> Float[Array, "n d"]:
        keys = _split(key, len(self.layers))
        for i, layer in enumerate(self.layers):
            if self.dropout is not None and i > 0:
                x = self.dropout(x, key=keys[i], inference=True if inference else None)
            x = _linear(layer, x)
            if i + 1 < len(self.layers):
                x = jax.nn.relu(x)
        return x


class LearnedTimeDiffusion(eqx.Module):
    """Spectral heat diffusion with one learned time per channel: ``Phi (exp(-lambda t) * (Phi^T (M x)))``.

    ``diffusion_time`` starts at 0. The reference clamps it in place to ``>= 1e-8`` before each forward pass (a
    projection, then the gradient at the clamped value). Here the forward uses ``max(t, 1e-8)`` with a
    straight-through gradient, ``t + stop_gradient(max(t, 1e-8) - t)``: the same values, and the gradient with
    respect to ``t`` is the reference's (evaluated at the clamped time), but the stored parameter is not
    modified. To reproduce the reference's parameter trajectory exactly, apply :func:`project_diffusion_times`
    after each optimiser step. (A plain ``jnp.maximum`` would give zero gradient to a negative time, so it could
    never recover.)
    """

    diffusion_time: Float[Array, " c"]

    def __init__(self, channels: int, *, dtype=None):
        self.diffusion_time = jnp.zeros(channels, dtype=jnp.result_type(float) if dtype is None else dtype)

    def times(self) -> Float[Array, " c"]:
        """The times used in the forward pass, ``max(t, 1e-8)`` (straight-through gradient)."""
        t = self.diffusion_time
        return t + jax.lax.stop_gradient(jnp.maximum(t, MIN_DIFFUSION_TIME) - t)

    def __call__(self, x: Float[Array, "n c"], ops: DiffusionOperators) -> Float[Array, "n c"]:
        spec = ops.evecs.T @ (ops.mass[:, None] * x)  # (k, c)
        coefs = jnp.exp(-ops.evals[:, None] * self.times()[None, :])
        return ops.evecs @ (coefs * spec)


class SpatialGradientFeatures(eqx.Module):
    """``tanh(Re(conj(g) * (A g)))`` per vertex and channel, ``g = gx + i gy`` the tangent gradient, ``A`` a
    learned complex-linear map without bias (``A_re + i A_im``), or a real one (``A``) without rotations.

    ``variant="original"`` (diffusion-net): ``Re = A_re gx - A_im gy``, ``Im = A_re gy + A_im gx`` (a complex
    product, equivariant to rotations of the tangent frame). ``variant="ulrssm"`` (ULRSSM, geomfum 1.0.0):
    ``Re = A_re gx - A_im gy``, ``Im = A_re gx + A_im gy``; output ``tanh(gx Re + gy Im)`` in both.
    """

    A_re: eqx.nn.Linear | None
    A_im: eqx.nn.Linear | None
    A: eqx.nn.Linear | None
    variant: GradientFeatures = eqx.field(static=True)

    def __init__(self, channels: int, *, variant: GradientFeatures = "original", with_gradient_rotations: bool = True,
                 dtype=None, key: PRNGKeyArray):
        if variant not in ("original", "ulrssm"):
            raise ValueError(f"gradient_features must be 'original' or 'ulrssm'; got {variant!r}")
        k1, k2 = jax.random.split(key)
        self.variant = variant
        if with_gradient_rotations:
            self.A_re = eqx.nn.Linear(channels, channels, use_bias=False, dtype=dtype, key=k1)
            self.A_im = eqx.nn.Linear(channels, channels, use_bias=False, dtype=dtype, key=k2)
            self.A = None
        else:
            self.A_re = self.A_im = None
            self.A = eqx.nn.Linear(channels, channels, use_bias=False, dtype=dtype, key=k1)

    def __call__(self, gx: Float[Array, "n c"], gy: Float[Array, "n c"]) -> Float[Array, "n c"]:
        if self.A is not None:
            re, im = _linear(self.A, gx), _linear(self.A, gy)
        else:
            ax, bx = _linear(self.A_re, gx), _linear(self.A_im, gx)
            ay, by = _linear(self.A_re, gy), _linear(self.A_im, gy)
            re = ax - by
            im = ay + bx if self.variant == "original" else ax + by
        return jnp.tanh(gx * re + gy * im)


class DiffusionNetBlock(eqx.Module):
    """Diffusion, gradient features, MLP on ``[x, x_diffused, gradient_features]`` and a residual ``+ x``."""

    diffusion: LearnedTimeDiffusion
    gradient_features: SpatialGradientFeatures | None
    mlp: MiniMLP

    def __init__(self, width: int, mlp_hidden: Sequence[int], *, dropout: bool = True,
                 gradient_features: GradientFeatures = "original", with_gradient_features: bool = True,
                 with_gradient_rotations: bool = True, dtype=None, key: PRNGKeyArray):
        k1, k2 = jax.random.split(key)
        self.diffusion = LearnedTimeDiffusion(width, dtype=dtype)
        self.gradient_features = (SpatialGradientFeatures(width, variant=gradient_features,
                                                          with_gradient_rotations=with_gradient_rotations,
                                                          dtype=dtype, key=k1)
                                  if with_gradient_features else None)
        n_in = (3 if with_gradient_features else 2) * width
        self.mlp = MiniMLP([n_in, *mlp_hidden, width], dropout=dropout, dtype=dtype, key=k2)

    def __call__(self, x: Float[Array, "n c"], ops: DiffusionOperators, *, key: PRNGKeyArray | None = None,
                 inference: bool = False) -> Float[Array, "n c"]:
        xd = self.diffusion(x, ops)
        parts = [x, xd]
        if self.gradient_features is not None:
            parts.append(self.gradient_features(*ops.gradient(xd)))
        return self.mlp(jnp.concatenate(parts, axis=-1), key=key, inference=inference) + x


class DiffusionNet(eqx.Module):
    """DiffusionNet on one shape's vertices (``vmap`` it over a batch of padded shapes).

    Parameters
    ----------
    in_channels, out_channels : int
    width : int
        Channels inside the blocks (the reference's ``C_width``, 128).
    n_blocks : int
        Number of blocks (4).
    mlp_hidden : sequence of int, optional
        Hidden sizes of each block's MLP (default ``[width, width]``).
    dropout : bool
        ``Dropout(0.5)`` in the MLPs (training needs a ``key``; pass ``inference=True`` to evaluate).
    outputs_at : {"vertices", "global_mean"}
        Per-vertex outputs (n, C_out), zero at padded vertices; or their mass-weighted mean (C_out,).
    last_activation : callable, optional
        Applied to the outputs (e.g. ``jax.nn.log_softmax``).
    gradient_features : {"original", "ulrssm"}
        The gradient-feature transform (:class:`SpatialGradientFeatures`): diffusion-net's or ULRSSM/geomfum's.
    with_gradient_features, with_gradient_rotations : bool
        As the reference (rotations: set False without consistently oriented normals).
    dtype : float dtype, optional
        Parameter dtype (default: JAX's default float).
    key : PRNGKey
        Initialisation (PyTorch's ``nn.Linear`` distribution, ``U(-1/sqrt(in), 1/sqrt(in))``; times 0).

    Examples
    --------
    >>> import jax, jaxspectral as js
    >>> from jaxspectral.nn import DiffusionNet, diffusion_operators, hks_features
    >>> ops = diffusion_operators(js.shapes.icosphere(2), k=32)          # float32 by default
    >>> net = DiffusionNet(16, 8, width=32, n_blocks=2, dtype=jax.numpy.float32, key=jax.random.key(0))
    >>> net(hks_features(ops), ops, inference=True).shape
    (162, 8)
    """

    first_linear: eqx.nn.Linear
    blocks: tuple[DiffusionNetBlock, ...]
    last_linear: eqx.nn.Linear
    in_channels: int = eqx.field(static=True)
    out_channels: int = eqx.field(static=True)
    outputs_at: str = eqx.field(static=True)
    last_activation: Callable | None = eqx.field(static=True)

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        width: int = 128,
        n_blocks: int = 4,
        mlp_hidden: Sequence[int] | None = None,
        dropout: bool = True,
        outputs_at: Literal["vertices", "global_mean"] = "vertices",
        last_activation: Callable | None = None,
        gradient_features: GradientFeatures = "original",
        with_gradient_features: bool = True,
        with_gradient_rotations: bool = True,
        dtype=None,
        key: PRNGKeyArray,
    ):
        if outputs_at not in ("vertices", "global_mean"):
            raise ValueError(f"outputs_at must be 'vertices' or 'global_mean'; got {outputs_at!r}")
        if gradient_features not in ("original", "ulrssm"):
            raise ValueError(f"gradient_features must be 'original' or 'ulrssm'; got {gradient_features!r}")
        for name, val in (("in_channels", in_channels), ("out_channels", out_channels), ("width", width),
                          ("n_blocks", n_blocks)):
            if not isinstance(val, int) or val < (0 if name == "n_blocks" else 1):
                raise ValueError(f"{name} must be a positive int; got {val!r}")
        mlp_hidden = [width, width] if mlp_hidden is None else list(mlp_hidden)
        keys = jax.random.split(key, n_blocks + 2)
        self.first_linear = eqx.nn.Linear(in_channels, width, dtype=dtype, key=keys[0])
        self.blocks = tuple(
            DiffusionNetBlock(width, mlp_hidden, dropout=dropout, gradient_features=gradient_features,
                              with_gradient_features=with_gradient_features,
                              with_gradient_rotations=with_gradient_rotations, dtype=dtype, key=k)
            for k in keys[2:])
        self.last_linear = eqx.nn.Linear(width, out_channels, dtype=dtype, key=keys[1])
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.outputs_at = outputs_at
        self.last_activation = last_activation

    def _check(self, x: Array, ops: DiffusionOperators) -> None:
        if not isinstance(ops, DiffusionOperators):
            raise TypeError(f"ops must be DiffusionOperators (jaxspectral.nn.diffusion_operators); got "
                            f"{type(ops).__name__}")
        if ops.mass.ndim != 1:
            raise ValueError(f"ops are batched (mass shape {ops.mass.shape}); DiffusionNet takes one shape: "
                             "jax.vmap(lambda x, o: net(x, o, ...))(xs, ops) for a batch")
        if x.ndim != 2:
            raise ValueError(f"features must have shape (n, {self.in_channels}); got {x.shape} (vmap for a batch)")
        if x.shape[1] != self.in_channels:
            raise ValueError(f"this DiffusionNet takes {self.in_channels} input channels; the features have "
                             f"{x.shape[1]} (shape {x.shape})")
        if x.shape[0] != ops.n_vertices:
            raise ValueError(f"features have {x.shape[0]} rows but the operators are for {ops.n_vertices} vertices: "
                             "ops of another shape (or padded differently)? pad features and operators alike")

    def __call__(self, x: Float[Array, "n c_in"], ops: DiffusionOperators, *, key: PRNGKeyArray | None = None,
                 inference: bool = False) -> Float[Array, "n c_out"] | Float[Array, " c_out"]:
        """Forward pass.

        Parameters
        ----------
        x : (n, in_channels) float
            Input features (:func:`xyz_features`, :func:`hks_features`, ...).
        ops : DiffusionOperators
            The shape's operators (padded or not), unbatched.
        key : PRNGKey, optional
            Dropout randomness; required when the network has dropout and ``inference`` is False.
        inference : bool
            Disable dropout.

        Returns
        -------
        (n, out_channels), zero rows at padded vertices (``outputs_at="vertices"``), or (out_channels,).
        """
        self._check(x, ops)
        has_dropout = any(b.mlp.dropout is not None and not b.mlp.dropout.inference for b in self.blocks)
        if has_dropout and not inference and key is None:
            raise ValueError("this DiffusionNet uses dropout: pass key=jax.random.key(...) for training, or "
                             "inference=True to evaluate")
        keys = _split(key, len(self.blocks))
        h = _linear(self.first_linear, x)
        for block, k in zip(self.blocks, keys, strict=True):
            h = block(h, ops, key=k, inference=inference)
        h = _linear(self.last_linear, h)
        if self.outputs_at == "vertices":
            out = jnp.where(ops.mask[:, None], h, jnp.zeros((), h.dtype))  # no float64 scalar under x64
        else:
            out = jnp.sum(ops.mass[:, None] * h, axis=0) / jnp.sum(ops.mass)
        return out if self.last_activation is None else self.last_activation(out)


def project_diffusion_times(model: eqx.Module) -> eqx.Module:
    """Clamp every :class:`LearnedTimeDiffusion`'s stored times to ``>= 1e-8`` (the reference's in-place
    projection; apply after an optimiser step to follow its parameter trajectory exactly)."""
    is_diff = lambda m: isinstance(m, LearnedTimeDiffusion)  # noqa: E731
    return jax.tree.map(
        lambda m: eqx.tree_at(lambda d: d.diffusion_time, m, jnp.maximum(m.diffusion_time, MIN_DIFFUSION_TIME))
        if is_diff(m) else m, model, is_leaf=is_diff)
