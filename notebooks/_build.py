"""Write the notebooks from their cell sources (outputs stripped). Run: python notebooks/_build.py"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).parent

SETUP = '''import os
from pathlib import Path

import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import jaxspectral as js
import jaxspectral.plot as jsp

QUICK = os.environ.get("JAXSPECTRAL_NB_QUICK") == "1"  # the test suite runs the notebook on small settings
shared = Path(os.environ.get("JAXSPECTRAL_SHARED", Path.cwd().parent.parent / "shared")) / "data" / "pyfm"
if (shared / "cat-00.off").exists():
    mesh, up = js.load_mesh(shared / "cat-00.off"), "y"
else:  # no ../shared: a built-in shape keeps the notebook runnable
    mesh, up = js.shapes.capsule(24, height=2.0), "z"
mesh'''

DESCRIPTORS = [
    new_markdown_cell("""# Spectral descriptors with jaxspectral

Spectrum and eigenfunctions of the Laplace-Beltrami operator of a real scan (pyFM's cat), heat and wave kernel
signatures, low-pass reconstruction of the geometry (Levy 2006) and a Fiedler segmentation, all computed as
differentiable JAX functions of the vertex positions."""),
    new_code_cell(SETUP),
    new_markdown_cell("""## Spectrum
`js.spectrum` assembles the cotangent stiffness `C` and a mass `M`, then solves `C phi = lambda M phi`.
Weyl's law says `lambda_j ~ 4 pi j / area`."""),
    new_code_cell('''k = 60 if QUICK else 200
C, M = js.laplacian(mesh, mass="voronoi")
evals, evecs, info = js.eigsh(C, M, k, return_info=True)
print(f"{mesh.n_vertices} vertices, max relative residual {float(info.residuals.max()):.1e}")
area = float(mesh.total_area)
ax = jsp.plot_spectrum(evals, reference=4 * np.pi * np.arange(k) / area, label="lambda_i")
ax.set_title("spectrum vs Weyl's law");'''),
    new_markdown_cell("## Eigenfunctions"),
    new_code_cell('''idx = (1, 2, 3, 10)
fig = jsp.plot_fields(mesh, [evecs[:, i] for i in idx], [f"phi_{i}" for i in idx], view=(15, -60), up=up,
                      cmap="coolwarm")'''),
    new_markdown_cell("""## Heat and wave kernel signatures
Default samplings as in Sun et al. 2009 (times) and Aubry et al. 2011 (energies, sigma); both equal pyFM's
`HKS` / `WKS` given the same eigenpairs. Small times see local curvature, large times the global shape."""),
    new_code_cell('''times = js.hks_times(evals, 100)
hks = js.hks(evals, evecs, times, scaled=True)
energies, sigma = js.wks_energies(evals, 100)
wks = js.wks(evals, evecs, energies, sigma, scaled=True)
print(hks.shape, wks.shape)
fig = jsp.plot_fields(mesh, [hks[:, 0], hks[:, 50], wks[:, 10], wks[:, 90]],
                      ["HKS small t", "HKS medium t", "WKS low e", "WKS high e"], view=(15, -60), up=up,
                      cmap="magma")'''),
    new_markdown_cell("""## Low-pass reconstruction
Project the coordinates on the first `k` eigenfunctions, `Phi_k Phi_k^T M x`, and synthesise them back."""),
    new_code_cell('''ks = (5, 20, 60) if QUICK else (5, 20, 100, 200)
shapes = [mesh.replace(vertices=js.lowpass(mesh.vertices, evecs, M, kk)) for kk in ks]
fig = plt.figure(figsize=(3 * len(ks), 3))
for i, (kk, m) in enumerate(zip(ks, shapes, strict=True)):
    jsp.plot_mesh(m, None, fig.add_subplot(1, len(ks), i + 1, projection="3d"), view=(15, -60), up=up,
                  title=f"k = {kk}")'''),
    new_markdown_cell("""## Fiedler segmentation
The sign of the first non-constant eigenfunction splits the shape in two along its longest direction."""),
    new_code_cell('''labels = js.fiedler_segmentation(evals, evecs)
print("fraction of area in part 1:", float(jnp.sum(M.diag * labels) / jnp.sum(M.diag)))
fig = jsp.plot_fields(mesh, [js.fiedler_vector(evals, evecs), labels], ["Fiedler vector", "two-way cut"],
                      view=(15, -60), up=up, cmap="coolwarm")'''),
    new_markdown_cell("""## Gradients
Everything above is differentiable with respect to the vertices: here, how to move the vertices to increase
the heat kernel signature at one time everywhere (through the eigensolver's custom VJP)."""),
    new_code_cell('''def loss(v):
    w, U = js.spectrum(mesh.replace(vertices=v), 30)
    return jnp.sum(js.hks(w, U, times[50:51], scaled=False))

g = jax.grad(loss)(mesh.vertices)
fig = jsp.plot_fields(mesh, [jnp.linalg.norm(g, axis=1)], ["|d loss / d vertex|"], view=(15, -60), up=up)'''),
]


def write(name: str, cells) -> None:
    nb = new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(nb, HERE / name)


if __name__ == "__main__":
    write("descriptors.ipynb", DESCRIPTORS)
