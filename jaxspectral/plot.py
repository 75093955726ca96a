"""Matplotlib helpers: a mesh coloured by a per-vertex field, several views side by side, and spectra.

Needs matplotlib (``pip install jaxspectral[plot]``); imported lazily so the rest of the library does not.
Rendering uses ``mpl_toolkits.mplot3d`` with faces sorted by depth, flat-shaded by the mean of their vertex
values; good for notebooks and reports up to ~100k faces.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ._mesh import Mesh

__all__ = ["plot_mesh", "plot_fields", "plot_spectrum"]


# proper rotations taking the chosen axis to +z
_UP = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "x": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
}


def _plt():
    try:
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("jaxspectral.plot needs matplotlib: pip install 'jaxspectral[plot]'") from err
    return plt


def _field_colors(values: np.ndarray | None, faces: np.ndarray, cmap: str, vmin, vmax, plt) -> np.ndarray:
    if values is None:
        return np.tile(np.array([[0.75, 0.78, 0.85, 1.0]]), (faces.shape[0], 1))
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    per_face = values[faces].mean(axis=1)
    lo = np.nanmin(values) if vmin is None else vmin
    hi = np.nanmax(values) if vmax is None else vmax
    scale = (per_face - lo) / (hi - lo if hi > lo else 1.0)
    return plt.get_cmap(cmap)(np.clip(scale, 0.0, 1.0))


def plot_mesh(
    mesh: Mesh,
    values: Any = None,
    ax: Any = None,
    *,
    view: tuple[float, float] = (20.0, -60.0),
    cmap: str = "viridis",
    vmin: float | None = None,
    vmax: float | None = None,
    title: str | None = None,
    shade: bool = True,
    up: str = "z",
):
    """Draw ``mesh`` coloured by a per-vertex field.

    Parameters
    ----------
    mesh : Mesh
        The surface.
    values : array_like (n,), optional
        Per-vertex values (eigenfunction, descriptor channel, distance, labels); faces get their mean.
    ax : matplotlib 3-D axes, optional
        Drawn into; a new figure is made otherwise.
    view : (elevation, azimuth) in degrees.
    cmap, vmin, vmax
        Colour map and its range (default: the field's range).
    shade : bool
        Darken faces turned away from the viewer (simple Lambert shading).
    up : {"z", "y", "x"}
        Which mesh axis points up on screen (scans are often y-up).

    Returns
    -------
    The 3-D axes.
    """
    plt = _plt()
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    if ax is None:
        fig = plt.figure(figsize=(4, 4))
        ax = fig.add_subplot(projection="3d")
    rot = _UP[up]
    v = np.asarray(mesh.vertices, dtype=np.float64) @ rot.T
    f = np.asarray(mesh.faces)
    colors = _field_colors(values, f, cmap, vmin, vmax, plt)
    if shade:
        n = np.asarray(mesh.face_normals, dtype=np.float64) @ rot.T
        elev, azim = np.deg2rad(view[0]), np.deg2rad(view[1])
        eye = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
        light = 0.35 + 0.65 * np.abs(n @ eye)
        colors = colors.copy()
        colors[:, :3] *= light[:, None]
    coll = Poly3DCollection(v[f], facecolors=colors, edgecolors="none", linewidths=0)
    ax.add_collection3d(coll)
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=view[0], azim=view[1])
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def plot_fields(
    mesh: Mesh,
    fields: Sequence[Any],
    titles: Sequence[str] | None = None,
    *,
    view: tuple[float, float] = (20.0, -60.0),
    views: Sequence[tuple[float, float]] | None = None,
    cmap: str = "viridis",
    size: float = 3.0,
    up: str = "z",
):
    """Several fields (or several views of one field) side by side.

    Parameters
    ----------
    fields : sequence of (n,) arrays (``None`` draws the bare mesh).
    titles : sequence of str, optional
    views : sequence of (elevation, azimuth), optional
        One per panel; default ``view`` for all. Pass one field and several views to turn a shape around.

    Returns
    -------
    The matplotlib figure.
    """
    plt = _plt()
    fields = list(fields)
    if views is not None and len(fields) == 1:
        fields = fields * len(views)
    views = list(views) if views is not None else [view] * len(fields)
    if len(views) != len(fields):
        raise ValueError(f"{len(fields)} fields but {len(views)} views")
    fig = plt.figure(figsize=(size * len(fields), size))
    for i, (vals, vw) in enumerate(zip(fields, views, strict=True)):
        ax = fig.add_subplot(1, len(fields), i + 1, projection="3d")
        plot_mesh(mesh, vals, ax, view=vw, cmap=cmap, title=None if titles is None else titles[i], up=up)
    fig.tight_layout()
    return fig


def plot_spectrum(evals: Any, *, reference: Any = None, ax: Any = None, label: str = "computed"):
    """Eigenvalues against their index, optionally with a reference spectrum (e.g. the analytic one).

    Returns
    -------
    The matplotlib axes.
    """
    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=(4.5, 3))
    evals = np.asarray(evals)
    ax.plot(np.arange(evals.size), evals, ".", label=label)
    if reference is not None:
        ref = np.asarray(reference)
        ax.plot(np.arange(ref.size), ref, "-", lw=1, label="reference")
    ax.set_xlabel("index i")
    ax.set_ylabel(r"$\lambda_i$")
    ax.legend(fontsize=8)
    return ax
