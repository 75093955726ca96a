"""Write notebooks/shape_optimisation.ipynb from its cell sources (outputs stripped).

Run: python notebooks/_build_shape_optimisation.py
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
import matplotlib.pyplot as plt
import numpy as np
import trimesh

import jaxspectral as js
import jaxspectral.plot as jsp
from jaxspectral import _optimize as jo

QUICK = os.environ.get("JAXSPECTRAL_NB_QUICK") == "1"  # the test suite runs the notebook on small settings
K = 20
shared = Path(os.environ.get("JAXSPECTRAL_SHARED", Path.cwd().parent.parent / "shared")) / "data"
iso = shared / "isospectralization"
if (iso / "round_cuber_1000" / "mesh.vert").exists():
    read = lambda name: (np.loadtxt(iso / name / "mesh.vert"), np.loadtxt(iso / name / "mesh.triv").astype(int) - 1)
    (v_src, faces), (v_tgt, _) = read("round_cuber_1000"), read("round_cuber_out_1000")
    target_file = np.loadtxt(iso / "round_cuber_out_1000" / "evals.txt")
else:  # no ../shared: a built-in shape keeps the notebook runnable
    m = js.shapes.icosphere(3)
    v_src, faces = np.asarray(m.vertices), np.asarray(m.faces)
    v_tgt, target_file = v_src * np.array([1.2, 1.0, 0.85]), None
source, target_mesh = js.Mesh(v_src, faces), js.Mesh(v_tgt, faces)
source'''

CELLS = [
    new_markdown_cell("""# Isospectralisation: hearing the shape of a round cube

Following Cosmo et al., *Isospectralization, or how to hear shape, style, and correspondence* (CVPR 2019): deform
a mesh so that the first `k = 20` non-zero Laplace-Beltrami eigenvalues match a target spectrum, by Adam on the
vertex positions. Gradients flow through `jaxspectral.eigsh`'s custom VJP (no differentiation through the solver
iterations), LOBPCG is warm-started from the previous step's eigenvectors, and the regularisers (smoothness of
the displacement, volume) decay along a cosine schedule while flip and triangle-quality barriers hold throughout."""),
    new_code_cell(SETUP),
    new_markdown_cell("""## The target spectrum
`evals.txt` of the isospectralisation data starts with the zero eigenvalue and uses the lumped (barycentric)
mass on unit-area meshes: our lumped spectrum of the target mesh reproduces it to its 5 significant digits,
whereas the Voronoi mass differs by about 1%."""),
    new_code_cell('''w_l = np.asarray(js.spectrum(target_mesh, K + 1, mass="lumped")[0])
w_v = np.asarray(js.spectrum(target_mesh, K + 1, mass="voronoi")[0])
w_src = np.asarray(js.spectrum(source, K + 1)[0])
if target_file is not None:
    print("evals.txt[0] =", target_file[0])
    print("lumped  vs evals.txt: max rel. diff", np.max(np.abs(w_l[1:] / target_file[1:K + 1] - 1)))
    print("voronoi vs evals.txt: max rel. diff", np.max(np.abs(w_v[1:] / target_file[1:K + 1] - 1)))
target = target_file if target_file is not None else w_l
print("initial mean relative error", float(jo.eigenvalue_error(w_src[1:], target[1:K + 1])))
ax = jsp.plot_spectrum(w_src, reference=target[:K + 1], label="source")
ax.set_title("source vs target spectrum");'''),
    new_markdown_cell("## Optimisation at 1000 vertices"),
    new_code_cell('''steps = 30 if QUICK else 300
res = jo.isospectralize(source, target, K, steps, method="lobpcg", verbose=max(steps // 6, 1))
h = res.history
print(f"stopped: {res.stopped}; median {np.median(h.time[1:]) * 1e3:.0f} ms/step, "
      f"{h.solver_iterations[1:].mean():.1f} LOBPCG iterations/step (warm), compile {res.compile_time:.1f} s")
print("final mean relative error", h.metrics["eig_error"][-1])
print(jo.mesh_quality(res.mesh.vertices, faces, source.vertices))'''),
    new_code_cell('''fig, axes = plt.subplots(1, 2, figsize=(10, 3))
axes[0].semilogy(h.metrics["eig_error"])
axes[0].set(xlabel="step", ylabel="mean relative error", title="first 20 non-zero eigenvalues")
axes[1].semilogy(h.loss, label="total")
axes[1].semilogy(h.metrics["spectral"] * 1e3, label="spectral (weighted)")
axes[1].semilogy(h.metrics["decay"], "--", label="regulariser decay")
axes[1].set(xlabel="step", title="objective")
axes[1].legend(fontsize=8)
fig.tight_layout()'''),
    new_markdown_cell("""## Keeping the mesh healthy: plain Adam, regularisers, large steps
Three ways to run the same problem, each reporting its mesh health along the way (`history.mesh_quality`: the
minimum triangle quality `4 sqrt(3) A / sum l^2` and the flipped faces of every evaluated step):

- the preset: Adam on the vertex positions (`optax.adam`, any optax transformation can be passed as `optimizer=`);
- the same with a stronger triangle-quality barrier (faces pushed back below 80% of their initial quality) and
  `reject_flips=True`: a step that would flip a face is refused and retried at half the size;
- large steps (Nicolet et al. 2021): "uniform Adam" on the differential coordinates `u = (I + lambda L) x`,
  recovered by a sparse Cholesky solve (`parameterization="large_steps"`), with a lambda continuation
  (`large_steps_lambda=` a schedule): stiff at the start, flexible at the end, one factorisation per value and no
  recompilation.

Note the start: round_cuber_1000's worst triangle already has quality 0.16, and edge flips of the same vertices
(`js.improve_triangulation`) lift it only to 0.20 within a 5-degree dihedral budget. At 1k vertices and 100 steps
(`benchmarks/RESULTS.md`, "Mesh health"): the preset reaches error 0.0061 but passes through quality 0.020 and
flips faces mid-run; the barrier with flip rejection 0.0058 at quality 0.106 and no flip; the continuation
0.0076 at 0.094, no flip. At 4k and 16k neither healthy variant keeps the preset's error in 100 steps."""),
    new_code_cell('''import optax

steps_c = 10 if QUICK else 100
share = max(steps_c // 5, 1)
edges = np.asarray(source.vertices)[source.edges]
mean_edge = float(np.mean(np.linalg.norm(edges[:, 0] - edges[:, 1], axis=1)))
variants = {
    "Adam (preset)": {},
    "Adam + barrier + reject flips": dict(quality_fraction=0.8, weights=js.IsoWeights(quality=1.0),
                                          reject_flips=True),
    # five lambda values from 10 to 0.5 (geometric), an equal share of the steps each
    "large steps, lambda 10 -> 0.5": dict(parameterization="large_steps",
                                          large_steps_lambda=lambda i: 10.0 * 0.05 ** (min(i // share, 4) / 4),
                                          optimizer=js.uniform_adam(30 * 0.04 * mean_edge)),
}
runs = {}
for name, kw in variants.items():
    r = js.isospectralize(source, target, K, steps_c, method="shift_invert", **kw)
    runs[name] = r
    mq = r.history.mesh_quality
    print(f"{name:<30} error {r.history.metrics['eig_error'][-1]:.4f}  min quality along the run "
          f"{mq['min_quality'].min():.3f}  max flipped {mq['n_flipped'].max()}  "
          f"{np.median(r.history.time[1:]) * 1e3:.0f} ms/step")
fig, axes = plt.subplots(1, 2, figsize=(10, 3))
for name, r in runs.items():
    axes[0].semilogy(r.history.metrics["eig_error"], label=name)
    axes[1].plot(r.history.mesh_quality["min_quality"], label=name)
axes[0].set(xlabel="step", ylabel="mean relative error")
axes[1].set(xlabel="step", ylabel="minimum triangle quality")
axes[1].legend(fontsize=8)
fig.tight_layout()'''),
    new_markdown_cell("""## Before and after
Colour: displacement magnitude. The optimised shape should move from the round cube towards the target
(for `round_cuber_out`, an outward-bulged cube); the spectrum alone fixes the shape only up to isometry, so
compare shapes, not positions."""),
    new_code_cell('''disp = np.linalg.norm(np.asarray(res.mesh.vertices - source.vertices), axis=1)
fig = plt.figure(figsize=(9, 3))
for i, (m, vals, title) in enumerate([(source, None, "source"), (res.mesh, disp, "optimised (|displacement|)"),
                                      (target_mesh, None, "target")]):
    jsp.plot_mesh(m, vals, fig.add_subplot(1, 3, i + 1, projection="3d"), view=(25, -50), title=title)'''),
    new_markdown_cell("""## The same at ~16k vertices
`trimesh.remesh.subdivide` twice (source and target alike, so the connectivity matches); the target spectrum is
the subdivided target's. At this size the dense baseline of the paper needs ~14 GiB and ~10 min per step; the
warm-started sparse solver takes seconds."""),
    new_code_cell('''levels = 1 if QUICK else 2
vs, fs, vts = v_src, faces, v_tgt
for _ in range(levels):
    (vs, fs2), (vts, _) = trimesh.remesh.subdivide(vs, fs), trimesh.remesh.subdivide(vts, fs)
    fs = fs2
big, big_target = js.Mesh(vs, fs), js.Mesh(vts, fs)
target_big = np.asarray(js.spectrum(big_target, K + 1, method="shift_invert")[0])
steps_big = 5 if QUICK else 100
t0 = time.perf_counter()
res_big = jo.isospectralize(big, target_big, K, steps_big, method="lobpcg", verbose=max(steps_big // 5, 1))
hb = res_big.history
err = hb.metrics["eig_error"]
print(f"{big.n_vertices} vertices: {time.perf_counter() - t0:.0f} s in all, median "
      f"{np.median(hb.time[1:]):.2f} s/step; error {err[0]:.4f} -> {err[-1]:.4f}")
print(jo.mesh_quality(res_big.mesh.vertices, fs, big.vertices))'''),
    new_code_cell('''fig = plt.figure(figsize=(8, 3))
ax = fig.add_subplot(1, 2, 1)
ax.semilogy(h.metrics["eig_error"], label=f"{source.n_vertices} vertices")
ax.semilogy(hb.metrics["eig_error"], label=f"{big.n_vertices} vertices")
ax.set(xlabel="step", ylabel="mean relative error")
ax.legend(fontsize=8)
disp_b = np.linalg.norm(np.asarray(res_big.mesh.vertices - big.vertices), axis=1)
jsp.plot_mesh(res_big.mesh, disp_b, fig.add_subplot(1, 2, 2, projection="3d"), view=(25, -50),
              title="optimised, 16k");'''),
]


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(HERE))
    from _build import write  # one writer for every notebook (kernelspec, outputs stripped)

    write("shape_optimisation.ipynb", CELLS)
