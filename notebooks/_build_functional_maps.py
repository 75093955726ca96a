"""Write notebooks/functional_maps.ipynb from its cell sources (outputs stripped).

Run: python notebooks/_build_functional_maps.py
"""

from __future__ import annotations

from pathlib import Path

from nbformat.v4 import new_code_cell, new_markdown_cell

HERE = Path(__file__).parent

SETUP = '''import os
import time
from pathlib import Path

import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optax

import jaxspectral as js
import jaxspectral.plot as jsp

QUICK = os.environ.get("JAXSPECTRAL_NB_QUICK") == "1"  # the test suite runs the notebook on small settings
shared = Path(os.environ.get("JAXSPECTRAL_SHARED", Path.cwd().parent.parent / "shared")) / "data" / "pyfm"
if (shared / "cat-00.off").exists():
    os.environ.setdefault("JAXSPECTRAL_DATA", str(shared))  # js.datasets reads these files in place
if not QUICK:
    # without ../shared, js.datasets downloads the files once (pooch, checked against SHA-256 sums)
    mesh1, mesh2 = js.datasets.cat(), js.datasets.lion()
    landmarks = js.datasets.cat_lion_landmarks(5)  # (5, 2): (cat vertex, lion vertex) pairs
    gt_21 = js.datasets.lion2cat()  # (5000,): the cat vertex of every lion vertex
    names, up = ("cat", "lion"), "y"
    K, K_FINAL, K_DESCR, N_DESCR, K_ZOOM = 35, 50, 128, 100, 100
else:
    # quick: two triangulations of one asymmetric bumpy sphere; the ground truth is known by construction
    rng = np.random.default_rng(0)
    coef, rot = rng.standard_normal((3, 3)), np.linalg.qr(rng.standard_normal((3, 3)))[0]

    def bumpy(p):
        r = 1.0 + 0.25 * np.tanh(p @ coef[0]) * np.sin(2 * p @ coef[1]) + 0.15 * np.cos(3 * p @ coef[2])
        return p * r[:, None]

    s1, s2 = js.shapes.icosphere(3), js.shapes.icosphere(4)
    u1, u2 = np.asarray(s1.vertices), np.asarray(s2.vertices) @ rot.T  # mesh 2: a rotated, finer sampling
    mesh1, mesh2 = js.Mesh(bumpy(u1), s1.faces), js.Mesh(bumpy(u2), s2.faces)
    gt_21 = np.argmax(u2 @ u1.T, axis=1)  # nearest mesh-1 vertex on the underlying sphere
    landmarks = np.array([[gt_21[y], y] for y in np.linspace(0, mesh2.n_vertices - 1, 5).astype(int)])
    names, up = ("bumpy sphere 1", "bumpy sphere 2"), "z"
    K, K_FINAL, K_DESCR, N_DESCR, K_ZOOM = 20, 40, 60, 50, 50
OVERSAMPLE = 1.2  # ICP and ZoomOut give mesh 2 round(1.2 k) basis functions for k of mesh 1 (see js.zoomout)
# unit area: maps do not depend on scale, but the energy balance does; js.match scales the same way
# internally, and doing it here keeps our mass matrices consistent with the eigenvectors it returns
mesh1 = mesh1.replace(vertices=mesh1.vertices / jnp.sqrt(mesh1.total_area))
mesh2 = mesh2.replace(vertices=mesh2.vertices / jnp.sqrt(mesh2.total_area))
print(f"mesh 1 ({names[0]}): {mesh1.n_vertices} vertices; mesh 2 ({names[1]}): {mesh2.n_vertices} vertices; "
      f"{len(landmarks)} landmark pairs")'''

CELLS = [
    new_markdown_cell("""# Functional maps: cat → lion

A point-to-point correspondence between two scans from spectral information only, following Ovsjanikov et al.
2012 and the reference setting of pyFM: Laplace-Beltrami eigenpairs of both shapes, wave kernel signatures
(WKS) plus 5 landmark pairs, a small linear map between the eigenbases fitted by least squares, and its
refinement by ICP or ZoomOut (Melzi et al. 2019). Everything is a JAX function, so the last section
differentiates the map with respect to descriptor weights and learns them from a few known correspondences.

**Conventions** (those of `js.match`, `js.fmap_to_p2p`, `js.geodesic_error`):

* `evecs1` (n1, K) is an M1-orthonormal eigenbasis `Phi1` of mesh 1 (`Phi1^T M1 Phi1 = I`), the same for mesh 2.
* `fmap_12` is a **(k2, k1)** matrix `C` acting on coefficients: a function `f = Phi1 a` on mesh 1 goes to
  `Phi2 (C a)` on mesh 2. Pulling functions back along a vertex map gives `C = Phi2^T M2 Pi_21 Phi1`
  (`js.p2p_to_fmap`), with `Pi_21` the (n2, n1) 0/1 matrix of the map. The fitted map is square; the refined
  ones are taller, `k2 = round(1.2 k1)`: mesh 2 gets a few more basis functions, since the order of the
  eigenvalues differs between non-isometric shapes.
* `p2p_21` is an **(n2,)** integer array: `p2p_21[y]` is the **mesh-1** vertex matched to vertex `y` of
  **mesh 2**. From `C` it is the nearest neighbour of row `y` of `Phi2` among the rows of `Phi1 C^T`
  (`js.fmap_to_p2p`).
* The error of a map is the geodesic distance on mesh 1 between `p2p_21[y]` and the true vertex `gt_21[y]`,
  divided by `sqrt(area(mesh 1))` and averaged over `y`; the literature reports it x1000.

Quick mode (`JAXSPECTRAL_NB_QUICK=1`, used by the test suite) replaces the scans by two triangulations of a
bumpy sphere with smaller settings."""),
    new_code_cell(SETUP),
    new_markdown_cell("""## What a correct map looks like
`jsp.plot_map` colours mesh 1 by its vertex coordinates (RGB = position in the bounding box) and gives every
vertex `y` of mesh 2 the colour of `p2p_21[y]`: with the ground truth, the same colours sit at the same body
parts."""),
    new_code_cell('''titles = [names[0], f"{names[1]}: ground truth"]
fig = jsp.plot_map(mesh1, mesh2, {"ground truth": gt_21}, titles=titles, up=up, view=(15, -60))'''),
    new_markdown_cell("""## The pipeline in one call
`js.match` computes `max(k_final, k_descr)` eigenpairs of each mesh, WKS descriptors (global and per landmark,
every 5th kept, unit M-norm), fits a (k, k) map minimising

`w_descr ||C A - B||^2 + w_lap ||C Lambda1 - Lambda2 C||^2 (resolvent form) + w_comm sum_q ||C X_q - Y_q C||^2`

(`A`, `B`: projected descriptors; `X_q`, `Y_q`: multiplication by descriptor `q` in the reduced bases; by
default `js.match` adds an orientation-preserving term that keeps left/right flips out) with scale-free weights,
then refines it with ZoomOut from k to `k_final` mesh-1 functions (mesh 2 oversampled). `fmap_fit` / `p2p_fit`
are the fitted map before refinement, `fmap_12` / `p2p_21` after.

On the CPU `js.match` runs these steps with NumPy / SciPy (`engine="auto"` picks `"numpy"`: nothing is compiled,
so the first call is as fast as the next); `engine="jax"` runs them as compiled JAX programs (the choice on GPUs),
with the same maps."""),
    new_code_cell('''res = js.match(mesh1, mesh2, landmarks=landmarks, k=K, k_final=K_FINAL, k_descr=K_DESCR,
               n_descr=N_DESCR, oversample=OVERSAMPLE)
print("stage times:", ", ".join(f"{key} {val:.2f} s" for key, val in res.timings.items()))
print(f"fmap_fit {res.fmap_fit.shape}, fmap_12 {res.fmap_12.shape} (k2, k1); p2p_21 {res.p2p_21.shape} with values "
      f"in [0, {mesh1.n_vertices}); eigenvectors {res.evecs1.shape}, {res.evecs2.shape}; "
      f"descriptors {res.descr1.shape}, {res.descr2.shape}")
print("effective weights:", {key: f"{float(val):.3g}" for key, val in res.weights.items()})'''),
    new_markdown_cell("""### Descriptors
Columns of `res.descr1` / `res.descr2`: first the global WKS energies, then one block per landmark (the wave
kernel map from that landmark, at the same energies), every 5th column kept. Corresponding descriptors look alike
on both shapes; that is all the fit sees, besides the eigenvalues."""),
    new_code_cell('''n_global = -(-N_DESCR // 5)  # global WKS columns kept (every 5th); landmark blocks follow
cols = {"WKS, low energy": 1, "WKS, high energy": n_global - 2, "landmark 0, low energy": n_global + 1}
fig = plt.figure(figsize=(2.6 * 2 * len(cols), 2.6))
for i, (title, j) in enumerate(cols.items()):
    for s, (mesh, d) in enumerate(((mesh1, res.descr1), (mesh2, res.descr2))):
        ax = fig.add_subplot(1, 2 * len(cols), 2 * i + s + 1, projection="3d")
        jsp.plot_mesh(mesh, d[:, j], ax, up=up, view=(15, -60), cmap="magma", title=f"{title}\\n{names[s]}")
fig.tight_layout()'''),
    new_markdown_cell("""### The functional maps
For near-isometric shapes `C` is close to diagonal up to signs (each eigenfunction goes to plus or minus the
eigenfunction of the same frequency), with a funnel of mixing where eigenvalues are close or repeated. ZoomOut
grows it to `k_final` columns by alternating point-to-point and functional maps."""),
    new_code_cell('''fig, axes = plt.subplots(1, 2, figsize=(8, 3.6))
panels = {f"fitted {tuple(res.fmap_fit.shape)}": res.fmap_fit, f"ZoomOut {tuple(res.fmap_12.shape)}": res.fmap_12}
for ax, (title, C) in zip(axes, panels.items(), strict=True):
    im = ax.imshow(np.abs(np.asarray(C)), cmap="Greys", vmin=0, vmax=1)
    ax.set(title=f"|C|, {title}", xlabel="mesh-1 coefficient j", ylabel="mesh-2 coefficient i")
fig.colorbar(im, ax=axes, shrink=0.8);'''),
    new_markdown_cell("""## Refinement: ICP and ZoomOut
Both start from the fitted map and use the eigenvectors `js.match` returns (of the unit-area meshes, so the
mass matrix is that of `mesh2` as scaled above). `js.icp_refine` keeps k mesh-1 functions and alternates
nearest neighbours with the closest orthonormal map; `js.zoomout` grows the map one frequency at a time.
`js.match` already returned ZoomOut to `k_final`; here also a longer ZoomOut, with the same oversampling and the
same low-pass of the coordinates above the fitted size (`js.zoomout_lowpass_weights`, `match(lowpass=1)`), which
keeps the error from growing with the size on this non-isometric pair."""),
    new_code_cell('''M2 = js.laplacian(mesh2)[1]  # lumped mass, as in js.match
t0 = time.perf_counter()
C_icp, p2p_icp = js.icp_refine(res.fmap_fit, res.evecs1, res.evecs2, M2, oversample=OVERSAMPLE)
p2p_icp.block_until_ready()
t1 = time.perf_counter()
lowpass = js.zoomout_lowpass_weights(res.evals2, K, K_ZOOM, OVERSAMPLE)  # js.match's default (lowpass=1)
C_zoom, p2p_zoom = js.zoomout(res.fmap_fit, res.evecs1, res.evecs2, M2, k_end=K_ZOOM, oversample=OVERSAMPLE,
                              column_weights=lowpass)
p2p_zoom.block_until_ready()
print(f"ICP {t1 - t0:.2f} s, ZoomOut {K} -> {K_ZOOM} {time.perf_counter() - t1:.2f} s (including compilation)")
maps = {"fitted": res.p2p_fit, "ICP": p2p_icp, f"ZoomOut {K}→{K_FINAL}": res.p2p_21,
        f"ZoomOut {K}→{K_ZOOM}": p2p_zoom}'''),
    new_markdown_cell("""## Evaluation against the ground truth
`js.geodesic_error(mesh1, p2p_21, gt_21, return_per_vertex=True)` returns the mean normalised error and the
per-vertex errors (heat-method geodesics on mesh 1 from every ground-truth vertex). For cat → lion, pyFM 1.3.1
on the same setting (area-normalised meshes, square maps; see `../shared/README.md`) gives fitted 49.0,
ICP 24.3, ZoomOut 35→50 21.8 and ZoomOut 35→100 25.9."""),
    new_code_cell('''t0 = time.perf_counter()
errors = {}
for name, p2p in maps.items():
    mean, errors[name] = js.geodesic_error(mesh1, p2p, gt_21, return_per_vertex=True)
    print(f"{name:16s} mean geodesic error x1000 = {1000 * mean:6.1f}")
print(f"[{time.perf_counter() - t0:.1f} s]")'''),
    new_markdown_cell("""### Colour transfer
The fitted map is right at the coarse scale but noisy (and may swap symmetric parts, e.g. left and right legs);
refinement makes the transfer smooth."""),
    new_code_cell('''titles = [names[0], "ground truth", *maps]
fig = jsp.plot_map(mesh1, mesh2, {"ground truth": gt_21, **maps}, titles=titles, up=up, view=(15, -60), size=2.6)'''),
    new_markdown_cell("""### Interactive colour transfer: cat → lion
The same colour transfer in 3-D, to turn with the mouse (drag to rotate, scroll to zoom; each shape turns on its
own): `jsp.view_map` draws both meshes as plotly WebGL surfaces, the lion coloured through the ZoomOut map.
In quick mode the cell matches the cat and lion scans with `js.match`'s defaults when the files are at hand
(`../shared/data/pyfm` or a download), so the rendered notebook always shows cat → lion; without them, the bumpy
spheres above."""),
    new_code_cell('''import plotly.io as pio

pio.renderers.default = "plotly_mimetype+notebook"  # interactive in Jupyter and in HTML exports of the notebook
have_scans = not QUICK or (shared / "cat-00.off").exists() or bool(os.environ.get("JAXSPECTRAL_DATA"))
if QUICK and have_scans:
    cat, lion = js.datasets.cat(), js.datasets.lion()
    t0 = time.perf_counter()
    p2p_view = js.match(cat, lion, landmarks=js.datasets.cat_lion_landmarks(5)).p2p_21
    print(f"js.match cat -> lion (defaults): {time.perf_counter() - t0:.1f} s")
    view = (cat, lion, p2p_view, ("cat", "lion: colours through the ZoomOut map"), "y")
else:
    view = (mesh1, mesh2, res.p2p_21, (names[0], f"{names[1]}: colours through the ZoomOut map"), up)
jsp.view_map(view[0], view[1], view[2], titles=view[3], up=view[4])'''),
    new_markdown_cell("""### Cumulative error curves
The fraction of mesh-2 vertices whose match lies within a given normalised geodesic distance of the truth
(higher is better), and where on mesh 2 the fitted and refined maps err."""),
    new_code_cell('''fig = plt.figure(figsize=(11, 3.4))
jsp.plot_error_curves(errors, ax=fig.add_subplot(1, 3, 1), title="cumulative geodesic error")
vmax = float(np.quantile(errors["fitted"], 0.95))
zoom_name = f"ZoomOut {K}→{K_FINAL}"
for i, name in enumerate(("fitted", zoom_name)):
    jsp.plot_mesh(mesh2, errors[name], fig.add_subplot(1, 3, i + 2, projection="3d"), up=up, view=(15, -60),
                  cmap="inferno", vmin=0.0, vmax=vmax, title=f"error of the {name} map on {names[1]}")
fig.tight_layout()'''),
    new_markdown_cell("""## Differentiating through the solver: learning descriptor weights
The fitted map is a differentiable function of everything upstream. Here each descriptor column `q` gets a
weight `w_q = exp(theta_q)` (scaling its column of `A` and `B` and its operators `X_q`, `Y_q`); the map
`C(theta)` minimises the three-term energy above (uniform `theta = 0` is pyFM's reference energy, without the
orientation term of `js.match`). From a few known correspondences `(x_i, y_i)` we minimise a soft
nearest-neighbour loss: the cross-entropy of the true mesh-1 vertex `x_i` under
`softmax_x(-||Phi2[y_i] - C Phi1[x]||^2 / T)`, the smooth version of `js.fmap_to_p2p`.

`js.fit_fmap_closed_form` solves the quadratic energy exactly (a Cholesky solve, differentiated by autodiff);
`js.fit_fmap` minimises it iteratively with optimistix L-BFGS and differentiates by the implicit function
theorem (`ImplicitAdjoint`: one linear solve with the energy's Hessian at the solution, no unrolling). Both give
the same gradient."""),
    new_code_cell('''k = res.fmap_fit.shape[0]
M1 = js.laplacian(mesh1)[1]
U1, U2 = res.evecs1[:, :k], res.evecs2[:, :k]
A0, B0 = U1.T @ (M1 @ res.descr1), U2.T @ (M2 @ res.descr2)  # (k, p) projected descriptors
ops1, ops2 = js.descriptor_operators(res.descr1, U1, M1), js.descriptor_operators(res.descr2, U2, M2)  # (p, k, k)
mask = js.laplacian_mask(res.evals1[:k], res.evals2[:k], "resolvent")
w = js.effective_weights(js.FmapData(A0, B0, mask, ops1, ops2), 1.0, 1e-2, 1e-1)  # the reference balance
w_descr, w_lap, w_comm = (float(w[key]) for key in ("w_descr", "w_lap", "w_comm"))

def fmap(theta, solver="closed_form"):
    """(k, k) map fitted with descriptor q weighted by exp(theta[q])."""
    s = jnp.exp(theta)
    data = js.FmapData(A0 * s, B0 * s, mask, ops1 * s[:, None, None], ops2 * s[:, None, None])
    if solver == "closed_form":
        return js.fit_fmap_closed_form(data, w_descr, w_lap, w_comm)
    return js.fit_fmap(data, {"w_descr": w_descr, "w_lap": w_lap, "w_comm": w_comm}, max_steps=20000)

rng = np.random.default_rng(0)
train = rng.choice(mesh2.n_vertices, 50, replace=False)  # 50 known correspondences (mesh-2 vertex, mesh-1 vertex)
test = np.setdiff1d(np.arange(mesh2.n_vertices), train)
x_train = jnp.asarray(gt_21[train])
T = 1.0  # temperature, in squared spectral-embedding distance (unit-area shapes)

def loss(theta, solver="closed_form"):
    emb1 = U1 @ fmap(theta, solver).T  # (n1, k): mesh-1 vertices in mesh-2 spectral coordinates
    q = U2[train]  # (50, k)
    d2 = jnp.sum(q**2, 1)[:, None] - 2 * q @ emb1.T + jnp.sum(emb1**2, 1)[None, :]
    logp = jax.nn.log_softmax(-d2 / T, axis=1)
    return -jnp.mean(logp[jnp.arange(len(train)), x_train])

theta0 = jnp.zeros(A0.shape[1])
value_and_grad = jax.jit(jax.value_and_grad(loss))  # compiled once: the training below reuses it
loss0, g_cf = value_and_grad(theta0)
g_it = jax.jit(jax.grad(loss), static_argnums=1)(theta0, "lbfgs")
print(f"{A0.shape[1]} weights; loss {float(loss0):.4f}; gradient closed form vs optimistix (implicit): "
      f"relative difference {float(jnp.linalg.norm(g_it - g_cf) / jnp.linalg.norm(g_cf)):.1e}")'''),
    new_markdown_cell("Adam on `theta` (optax: `optax.adam(0.1)`, its `init` / `update` and `optax.apply_updates`), "
                      "each step a fit and its gradient:"),
    new_code_cell('''steps = 15 if QUICK else 30
optimizer = optax.adam(0.1)
theta, state, history = theta0, optimizer.init(theta0), []
t0 = time.perf_counter()
for _ in range(steps):
    value, g = value_and_grad(theta)
    updates, state = optimizer.update(g, state, theta)
    theta = optax.apply_updates(theta, updates)
    history.append(float(value))
history.append(float(value_and_grad(theta)[0]))
print(f"{steps} steps in {time.perf_counter() - t0:.1f} s: loss {history[0]:.4f} -> {history[-1]:.4f}")

learned = {}
for name, th in (("uniform weights", theta0), ("learned weights", theta)):
    p2p = js.fmap_to_p2p(fmap(th), res.evecs1, res.evecs2)
    per = js.geodesic_error(mesh1, p2p, gt_21, return_per_vertex=True)[1]
    learned[name] = per[test]
    print(f"{name}: geodesic error x1000 on the {len(test)} held-out vertices {1000 * per[test].mean():.1f}, "
          f"on the 50 training vertices {1000 * per[train].mean():.1f}")

fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
axes[0].plot(history, ".-")
axes[0].set(xlabel="Adam step", ylabel="soft nearest-neighbour loss", title="training loss")
axes[1].bar(np.arange(theta.size), np.exp(np.asarray(theta)))
axes[1].axvline(n_global - 0.5, color="k", lw=0.8)
axes[1].set(xlabel="descriptor column (global WKS | per landmark)", ylabel="weight exp(theta)", yscale="log",
            title="learned weights")
jsp.plot_error_curves(learned, ax=axes[2], title="held-out vertices")
fig.tight_layout()'''),
    new_markdown_cell("""In full mode (cat → lion) the loss falls steadily and the held-out error of the fitted
map drops well below that of uniform weights (measured: 49.5 → 32.4 x1000 after 30 steps): 50 known
correspondences tell the solver which descriptors to trust. The weights could as well be the output of a
descriptor network: the same gradient flows through the solver into its parameters."""),
]


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(HERE))
    from _build import write  # one writer for every notebook (kernelspec, outputs stripped)

    write("functional_maps.ipynb", CELLS)
