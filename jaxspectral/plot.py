"""Figures: a mesh coloured by a per-vertex field, several views side by side, spectra, and the pictures of
correspondence work (colour transfer through a point-to-point map, cumulative error curves).

Two back-ends, both optional (``pip install jaxspectral[plot]``) and imported lazily so the rest of the library
does not need them:

- matplotlib, static pictures (:func:`plot_mesh`, :func:`plot_fields`, :func:`plot_spectrum`, :func:`plot_map`,
  :func:`plot_error_curves`): ``mpl_toolkits.mplot3d`` with faces sorted by depth, flat-shaded by the mean of
  their vertex values; good for notebooks and reports up to ~100k faces;
- plotly, interactive views to turn, zoom and hover (:func:`view_mesh`, :func:`view_points`, :func:`view_map`):
  WebGL ``Mesh3d`` / ``Scatter3d`` traces, smooth per-vertex colours; they render in Jupyter and in HTML pages
  (``fig.write_html``, the documentation site's notebooks).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ._geodesics import cumulative_error_curve
from ._mesh import Mesh

__all__ = [
    "plot_mesh",
    "plot_fields",
    "plot_spectrum",
    "coordinate_colors",
    "transfer_colors",
    "plot_map",
    "plot_error_curves",
    "view_mesh",
    "view_points",
    "view_map",
]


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
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 2 and values.shape[1] in (3, 4):  # per-vertex RGB(A): faces get the mean colour
        rgba = np.concatenate([values, np.ones((values.shape[0], 1))], axis=1) if values.shape[1] == 3 else values
        return np.clip(rgba[faces].mean(axis=1), 0.0, 1.0)
    values = values.reshape(-1)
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
    values : array_like (n,) or (n, 3) / (n, 4), optional
        Per-vertex values (eigenfunction, descriptor channel, distance, labels), mapped through ``cmap``; or
        per-vertex RGB(A) colours in [0, 1] (e.g. :func:`coordinate_colors`), used as they are. Faces get the
        mean of their three vertices.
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
    # tight per-axis limits with a box of the same proportions: equal scales, and elongated shapes fill the panel
    extent = np.maximum(hi - lo, 1e-3 * (hi - lo).max())
    centre = (lo + hi) / 2
    ax.set_xlim(centre[0] - extent[0] / 2, centre[0] + extent[0] / 2)
    ax.set_ylim(centre[1] - extent[1] / 2, centre[1] + extent[1] / 2)
    ax.set_zlim(centre[2] - extent[2] / 2, centre[2] + extent[2] / 2)
    ax.set_box_aspect(tuple(extent / extent.max()), zoom=1.2)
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


# -- correspondences -------------------------------------------------------------------------------------------------


def coordinate_colors(mesh: Mesh | Any) -> np.ndarray:
    """A smooth colour per vertex from its position: RGB = coordinates rescaled to [0, 1] over the bounding box.

    Parameters
    ----------
    mesh : Mesh or array_like (n, 3)
        The surface (or its vertex positions).

    Returns
    -------
    colors : (n, 3) float64 array in [0, 1]
        Nearby vertices get similar colours and the three axes vary independently, so a correspondence shows as
        the same colour at matching places (:func:`plot_map`).
    """
    v = np.asarray(mesh.vertices if isinstance(mesh, Mesh) else mesh, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"expected (n, 3) vertex positions, got shape {v.shape}")
    lo, hi = v.min(axis=0), v.max(axis=0)
    return (v - lo) / np.where(hi > lo, hi - lo, 1.0)


def transfer_colors(colors1: Any, p2p_21: Any) -> np.ndarray:
    """Pull per-vertex colours (or any per-vertex data) from mesh 1 to mesh 2 through a point-to-point map.

    Parameters
    ----------
    colors1 : array_like (n1, ...)
        Per-vertex values on mesh 1, e.g. (n1, 3) colours from :func:`coordinate_colors`.
    p2p_21 : array_like of int (n2,)
        For every vertex ``y`` of mesh 2, its vertex ``p2p_21[y]`` on mesh 1 (the convention of
        :func:`jaxspectral.match` and :func:`jaxspectral.fmap_to_p2p`).

    Returns
    -------
    colors2 : (n2, ...) array
        ``colors2[y] = colors1[p2p_21[y]]``: a gather, no interpolation.

    Raises
    ------
    ValueError
        If ``p2p_21`` is not 1-D or has indices outside ``[0, n1)``.
    """
    colors1 = np.asarray(colors1)
    p2p = np.asarray(p2p_21)
    if p2p.ndim != 1 or not np.issubdtype(p2p.dtype, np.integer):
        raise ValueError(f"p2p_21 must be a 1-D integer array, got {p2p.dtype} of shape {p2p.shape}")
    n1 = colors1.shape[0]
    if p2p.size and (p2p.min() < 0 or p2p.max() >= n1):
        raise ValueError(f"p2p_21 has indices in [{p2p.min()}, {p2p.max()}], outside [0, {n1}) of mesh 1")
    return colors1[p2p]


def plot_map(
    mesh1: Mesh,
    mesh2: Mesh,
    p2p_21: Any,
    *,
    colors1: Any = None,
    titles: Sequence[str] | None = None,
    view: tuple[float, float] = (20.0, -60.0),
    view2: tuple[float, float] | None = None,
    up: str = "z",
    up2: str | None = None,
    size: float = 3.0,
    shade: bool = True,
):
    """Colour transfer: mesh 1 coloured by position, beside mesh 2 coloured through one or several maps.

    Vertex ``y`` of mesh 2 gets the colour of vertex ``p2p_21[y]`` of mesh 1 (:func:`transfer_colors`), so a good
    map shows the same smooth colours at corresponding places, and errors show as colour jumps or swapped parts
    (a left-right symmetry flip is the classic one).

    Parameters
    ----------
    mesh1, mesh2 : Mesh
        Source and target surfaces (n1 and n2 vertices).
    p2p_21 : array_like of int (n2,), or mapping of str to (n2,) arrays
        The map(s) from mesh-2 vertices to mesh-1 vertices. A mapping draws one mesh-2 panel per entry, titled
        by its key (e.g. ``{"fitted": res.p2p_fit, "ZoomOut": res.p2p_21, "ground truth": gt}``).
    colors1 : array_like (n1, 3) or (n1, 4), optional
        Colours of mesh 1 in [0, 1]; default :func:`coordinate_colors` of mesh 1.
    titles : sequence of str, optional
        Panel titles, mesh 1 first (default ``"mesh 1"``, then ``"mesh 2"`` or the mapping's keys).
    view, view2 : (elevation, azimuth) in degrees
        Camera of mesh 1 and of the mesh-2 panels (``view2`` defaults to ``view``).
    up, up2 : {"z", "y", "x"}
        Which axis points up on screen for mesh 1 and for mesh 2 (``up2`` defaults to ``up``).
    size : float
        Width and height of each panel in inches.
    shade : bool
        Lambert shading (:func:`plot_mesh`); ``False`` shows the transferred colours exactly.

    Returns
    -------
    The matplotlib figure: 1 + (number of maps) 3-D axes, mesh 1 first.
    """
    plt = _plt()
    maps = dict(p2p_21) if isinstance(p2p_21, Mapping) else {"mesh 2": p2p_21}
    if not maps:
        raise ValueError("p2p_21 is an empty mapping: nothing to draw")
    colors1 = coordinate_colors(mesh1) if colors1 is None else np.asarray(colors1, dtype=np.float64)
    if colors1.shape[0] != mesh1.n_vertices:
        raise ValueError(f"colors1 has {colors1.shape[0]} rows but mesh1 has {mesh1.n_vertices} vertices")
    panels = [(mesh1, colors1, view, up)]
    for name, p2p in maps.items():
        p2p = np.asarray(p2p)
        if p2p.shape != (mesh2.n_vertices,):
            raise ValueError(f"map {name!r} has shape {p2p.shape}; expected ({mesh2.n_vertices},), one mesh-1 "
                             "vertex per mesh-2 vertex")
        panels.append((mesh2, transfer_colors(colors1, p2p), view if view2 is None else view2, up2 or up))
    titles = ["mesh 1", *maps] if titles is None else list(titles)
    if len(titles) != len(panels):
        raise ValueError(f"{len(panels)} panels but {len(titles)} titles")
    fig = plt.figure(figsize=(size * len(panels), size))
    for i, ((mesh, cols, vw, u), title) in enumerate(zip(panels, titles, strict=True)):
        ax = fig.add_subplot(1, len(panels), i + 1, projection="3d")
        plot_mesh(mesh, cols, ax, view=vw, title=title, shade=shade, up=u)
    fig.tight_layout()
    return fig


def plot_error_curves(
    errors: Mapping[str, Any],
    *,
    thresholds: Any = None,
    ax: Any = None,
    title: str | None = None,
    show_mean: bool = True,
):
    """Cumulative geodesic-error curves: the fraction of vertices whose map error is below each threshold.

    Parameters
    ----------
    errors : mapping of str to array_like (n2,)
        Per-vertex normalised geodesic errors of each map, e.g. the second output of
        ``jaxspectral.geodesic_error(mesh1, p2p_21, gt_21, return_per_vertex=True)`` (distance on mesh 1 divided
        by ``sqrt(area(mesh1))``).
    thresholds : array_like (T,), optional
        Error thresholds; default that of :func:`jaxspectral.cumulative_error_curve`, ``linspace(0, 0.25, 101)``.
    ax : matplotlib axes, optional
        Drawn into; a new figure is made otherwise.
    title : str, optional
    show_mean : bool
        Append each map's mean error x1000 (the usual summary number) to its legend label.

    Returns
    -------
    The matplotlib axes. A higher curve is a better map; the area under it is the mean accuracy.
    """
    plt = _plt()
    if not errors:
        raise ValueError("errors is empty: nothing to draw")
    new = ax is None
    if new:
        _, ax = plt.subplots(figsize=(4.5, 3.2))
    for label, err in errors.items():
        err = np.asarray(err, dtype=np.float64)
        if err.ndim != 1:
            raise ValueError(f"errors[{label!r}] must be a 1-D per-vertex array, got shape {err.shape}")
        t, frac = cumulative_error_curve(err, thresholds)
        ax.plot(t, frac, label=f"{label} (mean x1000 = {1000 * err.mean():.1f})" if show_mean else label)
    ax.set_xlabel(r"geodesic error / $\sqrt{\mathrm{area}}$")
    ax.set_ylabel("fraction of correspondences")
    ax.set_ylim(0.0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    if title:
        ax.set_title(title, fontsize=9)
    if new:
        ax.figure.tight_layout()
    return ax


# -- interactive views (plotly) --------------------------------------------------------------------------------------


def _go():
    try:
        import plotly.graph_objects as go
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("the interactive views of jaxspectral.plot need plotly: pip install 'jaxspectral[plot]'") \
            from err
    return go


def _rgb_strings(colors: np.ndarray) -> list[str]:
    rgb = np.clip(np.round(255 * np.asarray(colors, dtype=np.float64)[:, :3]), 0, 255).astype(int)
    return [f"rgb({r},{g},{b})" for r, g, b in rgb]


def _mesh_trace(mesh: Mesh, values: Any, *, cmap: str, vmin: float | None, vmax: float | None, up: str,
                name: str | None, showscale: bool, lighting: bool, decimals: int) -> Any:
    go = _go()
    v = np.round(np.asarray(mesh.vertices, dtype=np.float64) @ _UP[up].T, decimals)
    f = np.asarray(mesh.faces)
    kw: dict[str, Any] = {}
    if values is None:
        kw["color"] = "rgb(191,199,217)"
    else:
        vals = np.asarray(values, dtype=np.float64)
        if vals.ndim == 2 and vals.shape[1] in (3, 4):  # per-vertex RGB(A) in [0, 1]
            kw["vertexcolor"] = _rgb_strings(vals)
        else:
            vals = vals.reshape(-1)
            if vals.shape[0] != v.shape[0]:
                raise ValueError(f"values has {vals.shape[0]} entries for a mesh of {v.shape[0]} vertices")
            kw.update(intensity=np.round(vals, 6), intensitymode="vertex", colorscale=cmap, cmin=vmin, cmax=vmax,
                      showscale=showscale)
    light = {"ambient": 0.45, "diffuse": 0.7, "specular": 0.05, "roughness": 0.9} if lighting else \
        {"ambient": 1.0, "diffuse": 0.0, "specular": 0.0}
    return go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2], name=name,
                     flatshading=False, lighting=light, hoverinfo="name" if name else "skip", **kw)


_SCENE = {"aspectmode": "data", "xaxis": {"visible": False}, "yaxis": {"visible": False},
          "zaxis": {"visible": False}, "camera": {"eye": {"x": 1.9, "y": -1.9, "z": 0.9}}}


def view_mesh(
    mesh: Mesh,
    values: Any = None,
    *,
    cmap: str = "viridis",
    vmin: float | None = None,
    vmax: float | None = None,
    title: str | None = None,
    up: str = "z",
    lighting: bool = True,
    height: int = 480,
    decimals: int = 5,
) -> Any:
    """An interactive 3-D view of ``mesh`` coloured by a per-vertex field (plotly).

    Parameters
    ----------
    mesh : Mesh
        The surface.
    values : array_like (n,) or (n, 3) / (n, 4), optional
        Per-vertex scalars (an eigenfunction, a descriptor channel, a distance), interpolated across faces through
        ``cmap``; or per-vertex RGB(A) colours in [0, 1] (e.g. :func:`coordinate_colors`), used as they are.
    cmap : str
        A plotly colour scale name (``"viridis"``, ``"magma"``, ``"RdBu"``, ...).
    vmin, vmax : float, optional
        Range of the colour scale (default: the field's range).
    title : str, optional
        Figure title.
    up : {"z", "y", "x"}
        Which mesh axis points up (scans are often y-up).
    lighting : bool
        Diffuse lighting (else flat colours, for reading values off exactly).
    height : int
        Figure height in pixels.
    decimals : int
        Coordinates are rounded to this many decimals, which keeps the HTML of a page small.

    Returns
    -------
    plotly.graph_objects.Figure
        Show it with ``fig.show()`` (or as a notebook cell's value); ``fig.write_html(path)`` saves a standalone
        page.
    """
    go = _go()
    trace = _mesh_trace(mesh, values, cmap=cmap, vmin=vmin, vmax=vmax, up=up, name=title, showscale=True,
                        lighting=lighting, decimals=decimals)
    fig = go.Figure(trace)
    fig.update_layout(title=title, scene=_SCENE, height=height, margin={"l": 0, "r": 0, "t": 40 if title else 0,
                                                                         "b": 0})
    return fig


def view_points(
    points: Any,
    values: Any = None,
    *,
    size: float = 2.0,
    cmap: str = "viridis",
    vmin: float | None = None,
    vmax: float | None = None,
    title: str | None = None,
    up: str = "z",
    height: int = 480,
) -> Any:
    """An interactive 3-D view of a point cloud, optionally coloured per point (plotly).

    Parameters
    ----------
    points : Mesh or array_like (n, 3)
        Positions (a mesh's vertices are used as they are, without faces).
    values : array_like (n,) or (n, 3) / (n, 4), optional
        Per-point scalars mapped through ``cmap``, or RGB(A) colours in [0, 1].
    size : float
        Marker size in pixels.
    cmap : str
        A plotly colour scale name.
    vmin, vmax : float, optional
        Range of the colour scale (default: the values' range).
    title : str, optional
        Figure title.
    up : {"z", "y", "x"}
        Which axis points up.
    height : int
        Figure height in pixels.

    Returns
    -------
    plotly.graph_objects.Figure
    """
    go = _go()
    p = np.asarray(points.vertices if isinstance(points, Mesh) else points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"expected (n, 3) points, got shape {p.shape}")
    p = p @ _UP[up].T
    marker: dict[str, Any] = {"size": size}
    if values is not None:
        vals = np.asarray(values, dtype=np.float64)
        if vals.ndim == 2 and vals.shape[1] in (3, 4):
            marker["color"] = _rgb_strings(vals)
        else:
            marker.update(color=vals.reshape(-1), colorscale=cmap, cmin=vmin, cmax=vmax, showscale=True)
    fig = go.Figure(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", marker=marker, name=title,
                                 hoverinfo="skip"))
    fig.update_layout(title=title, scene=_SCENE, height=height, margin={"l": 0, "r": 0, "t": 40 if title else 0,
                                                                         "b": 0})
    return fig


def view_map(
    mesh1: Mesh,
    mesh2: Mesh,
    p2p_21: Any,
    *,
    colors1: Any = None,
    titles: Sequence[str] | None = None,
    up: str = "z",
    up2: str | None = None,
    height: int = 460,
    decimals: int = 5,
) -> Any:
    """An interactive side-by-side view of a correspondence: mesh 1 coloured, mesh 2 with the colours transferred
    through ``p2p_21`` (plotly). Each shape turns on its own.

    Parameters
    ----------
    mesh1, mesh2 : Mesh
        The shapes; ``p2p_21[y]`` is the mesh-1 vertex of mesh-2 vertex ``y`` (the convention of
        :func:`jaxspectral.match` and :func:`jaxspectral.fmap_to_p2p`).
    p2p_21 : array_like of int (n2,)
        The point-to-point map from mesh 2 to mesh 1.
    colors1 : array_like (n1, 3), optional
        Colours of mesh 1 in [0, 1]; default :func:`coordinate_colors` (RGB = position in the bounding box).
    titles : (str, str), optional
        Titles of the two views; default ``("mesh 1", "mesh 2 (colours through the map)")``.
    up, up2 : {"z", "y", "x"}
        Which axis points up on mesh 1 and mesh 2 (``up2`` defaults to ``up``).
    height : int
        Figure height in pixels.
    decimals : int
        Coordinates are rounded to this many decimals (smaller pages).

    Returns
    -------
    plotly.graph_objects.Figure
        Two 3-D scenes side by side.
    """
    _go()  # a clear ImportError without plotly
    from plotly.subplots import make_subplots

    colors1 = coordinate_colors(mesh1) if colors1 is None else np.asarray(colors1, dtype=np.float64)
    colors2 = transfer_colors(colors1, p2p_21)
    if colors2.shape[0] != mesh2.n_vertices:
        raise ValueError(f"p2p_21 has {colors2.shape[0]} entries; mesh 2 has {mesh2.n_vertices} vertices")
    titles = ("mesh 1", "mesh 2 (colours through the map)") if titles is None else tuple(titles)
    fig = make_subplots(rows=1, cols=2, specs=[[{"type": "scene"}, {"type": "scene"}]], subplot_titles=titles,
                        horizontal_spacing=0.01)
    for col, (mesh, colors, axis) in enumerate(((mesh1, colors1, up), (mesh2, colors2, up2 or up)), start=1):
        fig.add_trace(_mesh_trace(mesh, colors, cmap="viridis", vmin=None, vmax=None, up=axis, name=titles[col - 1],
                                  showscale=False, lighting=True, decimals=decimals), row=1, col=col)
    fig.update_layout(scene=_SCENE, scene2=_SCENE, height=height, margin={"l": 0, "r": 0, "t": 30, "b": 0},
                      showlegend=False)
    return fig
