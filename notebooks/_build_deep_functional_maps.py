"""Write notebooks/deep_functional_maps.ipynb from its cell sources (outputs stripped).

Run: python notebooks/_build_deep_functional_maps.py
"""

from __future__ import annotations

from pathlib import Path

from nbformat.v4 import new_code_cell, new_markdown_cell

HERE = Path(__file__).parent

SETUP = '''import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import jaxspectral as js
import jaxspectral.plot as jsp
from jaxspectral.nn import (DiffusionNet, FmapLayer, Sample, adapt, deep_match, diffusion_operators, fit,
                            make_optimizer, wks_features)

QUICK = os.environ.get("JAXSPECTRAL_NB_QUICK") == "1"  # the test suite runs the notebook on small settings
shared = Path(os.environ.get("JAXSPECTRAL_SHARED", Path.cwd().parent.parent / "shared")) / "data" / "pyfm"
if (shared / "cat-00.off").exists():
    os.environ.setdefault("JAXSPECTRAL_DATA", str(shared))  # js.datasets reads these files in place


def bumpy(sub, seed, rot=None):
    """An asymmetric bumpy sphere sampled by an icosphere (optionally rotated first: another sampling of the same
    surface). Returns the mesh and the points on the unit sphere, which give correspondences between samplings."""
    coef = np.random.default_rng(seed).standard_normal((3, 3))
    base = js.shapes.icosphere(sub)
    u = np.asarray(base.vertices) if rot is None else np.asarray(base.vertices) @ rot.T
    r = 1.0 + 0.25 * np.tanh(u @ coef[0]) * np.sin(2 * u @ coef[1]) + 0.15 * np.cos(3 * u @ coef[2])
    return js.Mesh(u * r[:, None], base.faces), u


def unit_area(mesh):
    return mesh.replace(vertices=mesh.vertices / jnp.sqrt(mesh.total_area))


rot = np.linalg.qr(np.random.default_rng(1).standard_normal((3, 3)))[0]
if not QUICK:
    # without ../shared, js.datasets downloads the files once (pooch, checked against SHA-256 sums)
    mesh1, mesh2 = js.datasets.cat(), js.datasets.lion()
    gt_21 = js.datasets.lion2cat()  # (5000,): the cat vertex of every lion vertex
    names, up = ("cat", "lion"), "y"
    K_EIG, N_WKS, WIDTH, BLOCKS, OUT, K = 128, 128, 128, 4, 256, 30
    TTA_STEPS, TRAIN_STEPS, LEVELS, TRAIN_SEEDS = 40, 60, (3, 4), (10, 11, 12)
else:
    # quick: two samplings of one bumpy sphere, the ground truth known by construction
    (mesh1, u1), (mesh2, u2) = bumpy(2, 0), bumpy(3, 0, rot)
    gt_21 = np.argmax(u2 @ u1.T, axis=1)  # nearest mesh-1 vertex on the underlying sphere
    names, up = ("bumpy sphere 1", "bumpy sphere 2"), "z"
    K_EIG, N_WKS, WIDTH, BLOCKS, OUT, K = 48, 32, 32, 2, 64, 16
    TTA_STEPS, TRAIN_STEPS, LEVELS, TRAIN_SEEDS = 8, 8, (2, 2), (10,)
mesh1, mesh2 = unit_area(mesh1), unit_area(mesh2)  # maps do not depend on scale; the losses' balance does
print(f"mesh 1 ({names[0]}): {mesh1.n_vertices} vertices; mesh 2 ({names[1]}): {mesh2.n_vertices} vertices")'''

CELLS = [
    new_markdown_cell("""# Deep functional maps: learned features, one pair and a small training set

Axiomatic functional maps (the `functional_maps` notebook) fit a map to hand-made descriptors (WKS). Deep
functional maps learn the descriptors instead: a network (here **DiffusionNet**, Sharp et al. 2022) turns simple
per-vertex inputs into features, a **functional-map layer** solves for the map in closed form from them, and a
loss on the map trains the network through the solve. With the unsupervised loss of ULRSSM (Cao et al. 2023:
bijectivity, orthonormality and the coupling of the map with the features' soft point map) no ground truth is
needed, so the network can even be fitted to **one pair** at test time (test-time adaptation).

The pieces, all in `jaxspectral.nn` and all pure JAX (jit, grad, vmap):

* `diffusion_operators(mesh, k)`: DiffusionNet's operators (lumped mass, `k` Laplace eigenpairs, tangent
  gradients); `wks_features(ops, n)` its inputs (ULRSSM uses 128 WKS);
* `DiffusionNet(in, out, width=128, n_blocks=4)`: the network, an equinox module;
* `FmapLayer.ulrssm(k)`: `C_xy = argmin ||C A - B||^2 + 100 * sum_ij D_ij C_ij^2` with `A = Phi_x^T M_x F`,
  `B = Phi_y^T M_y G` and the resolvent mask `D`, all k rows in one batched solve, both directions;
* `adapt`, `fit`, `deep_match`: test-time adaptation, training over pairs (padded to size buckets, so few
  programs are compiled), and inference returning the `MatchResult` of `js.match`, with ZoomOut.

**Conventions** (those of `js.match`): `C_xy` (k, k) maps spectral coefficients on x (mesh 1) to y (mesh 2);
`p2p_21[j]` is the mesh-1 vertex matched to vertex `j` of mesh 2; errors are mean geodesic distances on mesh 1
divided by `sqrt(area)`, x1000.
"""),
    new_code_cell(SETUP),
    new_markdown_cell("""## Operators, inputs and the axiomatic baseline

Both shapes get DiffusionNet's operators and WKS inputs. The baseline is `js.match` **without landmarks** (the
deep pipeline below uses none either): WKS are intrinsic, so on shapes with a left/right symmetry the fitted map
can come out mirrored, and ZoomOut only polishes what it is given."""),
    new_code_cell('''t0 = time.perf_counter()
ops1, ops2 = diffusion_operators(mesh1, K_EIG), diffusion_operators(mesh2, K_EIG)
x, y = Sample(wks_features(ops1, N_WKS), ops1), Sample(wks_features(ops2, N_WKS), ops2)
print(f"operators and WKS inputs: {time.perf_counter() - t0:.1f} s ({K_EIG} eigenpairs, {N_WKS} WKS)")

errors = {}  # name -> per-vertex geodesic errors on mesh 1 / sqrt(area)
ref = js.match(mesh1, mesh2)
errors["match (no landmarks)"] = js.geodesic_error(mesh1, ref.p2p_21, gt_21, return_per_vertex=True)[1]
e_match = 1000 * errors["match (no landmarks)"].mean()
print(f"js.match without landmarks (fitted + ZoomOut): error x1000 {e_match:.1f}")'''),
    new_markdown_cell("""## Test-time adaptation on the pair

A fresh DiffusionNet (ULRSSM's gradient features, no dropout) is fitted to this pair alone: `TTA_STEPS` Adam
steps (lr 1e-3) of ULRSSM's unsupervised loss. `adapt` returns new weights and leaves its input untouched (the
network is an immutable pytree). `deep_match` then takes the point map from the layer's map by nearest neighbours
in the spectral embedding and refines it by ZoomOut to 50 (30 in quick mode)."""),
    new_code_cell('''layer = FmapLayer.ulrssm(k=K)
net0 = DiffusionNet(N_WKS, OUT, width=WIDTH, n_blocks=BLOCKS, dropout=False, gradient_features="ulrssm",
                    key=jax.random.PRNGKey(0))
t0 = time.perf_counter()
net, tta_losses = adapt(net0, x, y, steps=TTA_STEPS, key=jax.random.PRNGKey(1), layer=layer)
print(f"{TTA_STEPS} adaptation steps: {time.perf_counter() - t0:.1f} s (first call compiles); "
      f"loss {tta_losses[0]:.3f} -> {tta_losses[-1]:.3f}")

k_final = 30 if QUICK else 50
for name, model in (("fresh network", net0), ("adapted network", net)):
    res = deep_match(model, x, y, layer=layer, k_final=k_final)
    errors[f"{name}, fitted"] = js.geodesic_error(mesh1, res.p2p_fit, gt_21, return_per_vertex=True)[1]
    errors[f"{name} + ZoomOut"] = js.geodesic_error(mesh1, res.p2p_21, gt_21, return_per_vertex=True)[1]
deep = res  # the adapted network's result
for name, e in errors.items():
    print(f"{name:32s} error x1000 {1000 * e.mean():6.1f}")
tta_error = 1000 * errors["adapted network + ZoomOut"].mean()
match_error = 1000 * errors["match (no landmarks)"].mean()
print(f"HEADLINE: test-time adaptation + ZoomOut {tta_error:.1f} vs js.match without landmarks {match_error:.1f}")'''),
    new_code_cell('''fig = plt.figure(figsize=(12, 3.4))
ax = fig.add_subplot(1, 3, 1)
ax.plot(tta_losses, ".-")
ax.set(xlabel="Adam step", ylabel="unsupervised loss", title="test-time adaptation")
jsp.plot_error_curves(errors, ax=fig.add_subplot(1, 3, 2), title="cumulative geodesic error")
ax = fig.add_subplot(1, 3, 3)
ax.imshow(np.abs(np.asarray(deep.fmap_fit)), cmap="magma")
ax.set(title="|C_xy| of the layer (adapted)", xlabel="mesh 1 eigenfunction", ylabel="mesh 2 eigenfunction")
fig.tight_layout()'''),
    new_markdown_cell("""Learned features (three of the network's output channels) on both shapes: matching vertices
should get similar values, which is what the map layer and the coupling loss reward."""),
    new_code_cell('''feats = (np.asarray(deep.descr1), np.asarray(deep.descr2))
cols = [0, 1, 2]
fig = plt.figure(figsize=(2.6 * 2 * len(cols), 2.6))
for j, c in enumerate(cols):
    lo, hi = np.percentile(np.concatenate([feats[0][:, c], feats[1][:, c]]), [2, 98])
    for s, mesh in enumerate((mesh1, mesh2)):
        ax = fig.add_subplot(1, 2 * len(cols), 2 * j + s + 1, projection="3d")
        jsp.plot_mesh(mesh, feats[s][:, c], ax, up=up, view=(15, -60), cmap="magma", vmin=lo, vmax=hi,
                      title=f"feature {c}\\n{names[s]}")
fig.tight_layout()

maps = {"ground truth": gt_21, "match (no landmarks)": ref.p2p_21, "deep + ZoomOut": deep.p2p_21}
fig = jsp.plot_map(mesh1, mesh2, maps, titles=[names[0], *maps], up=up, view=(15, -60), size=2.6)'''),
    new_markdown_cell("""## Training on a small generated dataset

Test-time adaptation starts from scratch on every pair. Training shares what is learned across shapes: here a
small dataset is generated in memory, bumpy spheres with different bumps, each sampled twice (two triangulations,
the second rotated), with correspondences known through the underlying sphere. `fit` trains on all ordered pairs
of the training shapes with the same unsupervised loss; shapes of different sizes are padded to size buckets
(`pad_sample`), so the run compiles one program per pair of buckets (`compilations`). The score is the error on a
held-out pair (a bump pattern not seen in training) before and after training, without adaptation."""),
    new_code_cell('''def make_shape(seed, sampling):  # 0: icosphere(LEVELS[0]); 1: a rotated icosphere(LEVELS[1])
    mesh, u = bumpy(LEVELS[sampling], seed, None if sampling == 0 else rot)
    mesh = unit_area(mesh)
    ops = diffusion_operators(mesh, K_EIG)
    return mesh, u, Sample(wks_features(ops, N_WKS), ops)


train = [make_shape(s, i) for s in TRAIN_SEEDS for i in (0, 1)]
pairs = [(a[2], b[2]) for i, a in enumerate(train) for j, b in enumerate(train) if i != j]
(hm1, hu1, hx), (hm2, hu2, hy) = make_shape(20, 0), make_shape(20, 1)  # held out: bumps not trained on
held_gt = np.argmax(hu2 @ hu1.T, axis=1)
sizes = sorted({s[2].ops.n_vertices for s in train})
print(f"{len(train)} training shapes ({', '.join(map(str, sizes))} vertices), {len(pairs)} ordered pairs")

student = DiffusionNet(N_WKS, OUT, width=WIDTH, n_blocks=BLOCKS, dropout=False, gradient_features="ulrssm",
                       key=jax.random.PRNGKey(2))
before = js.geodesic_error(hm1, deep_match(student, hx, hy, layer=layer, refine=None).p2p_21, held_gt)
run = fit(student, pairs, key=jax.random.PRNGKey(3), steps=TRAIN_STEPS, optimizer=make_optimizer(1e-3),
          layer=layer, progress=False)
after = js.geodesic_error(hm1, deep_match(run.net, hx, hy, layer=layer, refine=None).p2p_21, held_gt)
w = max(1, TRAIN_STEPS // 5)
print(f"{TRAIN_STEPS} steps in {run.seconds:.1f} s, {run.compilations} compiled program(s); loss "
      f"{run.losses[:w].mean():.3f} -> {run.losses[-w:].mean():.3f} (first / last {w} steps)")
print(f"held-out pair, layer map without ZoomOut: error x1000 {1000 * before:.1f} before training, "
      f"{1000 * after:.1f} after")

fig, ax = plt.subplots(figsize=(5, 3))
ax.plot(run.losses, ".", alpha=0.5)
ax.plot(np.convolve(run.losses, np.ones(w) / w, mode="valid"), "-")
ax.set(xlabel="step (one pair)", ylabel="unsupervised loss", title="training")
fig.tight_layout()'''),
    new_markdown_cell("""**What it takes, measured** (`python benchmarks/bench_nn.py --accuracy --steps 40`, cat → lion,
no landmarks, 2026-12-18, a shared 2-core CPU): 40 adaptation steps from fresh weights take 249 s and lower the
loss from 10376 to 142, but the map stays poor: error x1000 451.6 after ZoomOut (466.0 for the fresh network),
against 244.4 for `js.match` without landmarks (itself mirrored: 19.9 with 5 landmarks). On the quick bumpy
pair, which has no symmetry, a few steps suffice (12.8 against 157.7). ULRSSM adapts weights **trained** on a
dataset (FAUST/SCAPE) for 12-25 steps; from scratch on one pair of a symmetric animal the unsupervised loss
is not enough. One training step on cat + lion (width 128, 4 blocks, 128 eigenpairs, a 30 x 30 map) takes
0.48x the time of geomfum's torch model on the same machine, nothing else running (1.43 s against 2.99 s,
`bench_nn.py --timing`). The same functions train
on real collections (`jaxspectral.nn` datasets and cached operators):
`fit(net, pairs, epochs=..., checkpoint=path)`."""),
]


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(HERE))
    from _build import write  # one writer for every notebook (kernelspec, outputs stripped)

    write("deep_functional_maps.ipynb", CELLS)
