"""Plot helpers run headless (Agg) and draw what they say: colour transfer is a gather, error curves are the
cumulative fractions of :func:`jaxspectral.cumulative_error_curve`."""

from __future__ import annotations

import os

import numpy as np
import pytest

import jaxspectral as js

try:
    import matplotlib as mpl
except ImportError:  # in the test extra: a failure in CI (as conftest.import_oracle), a skip elsewhere
    if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
        raise
    pytest.skip("matplotlib is not installed (it is in the test extra)", allow_module_level=True)
mpl.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import jaxspectral.plot as jsp  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _sorted_rows(a: np.ndarray) -> np.ndarray:
    """Rows in lexicographic order: mplot3d sorts faces by depth, so compare face colours as a multiset."""
    return a[np.lexsort(a.T[::-1])]


def test_coordinate_colors_and_transfer_is_a_gather():
    mesh = js.shapes.ellipsoid(2)
    c = jsp.coordinate_colors(mesh)
    assert c.shape == (mesh.n_vertices, 3) and c.min() == 0.0 and c.max() == 1.0
    np.testing.assert_array_equal(jsp.coordinate_colors(np.asarray(mesh.vertices)), c)
    p2p = np.random.default_rng(0).integers(0, mesh.n_vertices, 500)
    out = jsp.transfer_colors(c, p2p)
    assert out.shape == (500, 3)
    for y in (0, 17, 499):
        np.testing.assert_array_equal(out[y], c[p2p[y]])
    with pytest.raises(ValueError, match=r"outside \[0, 162\)"):
        jsp.transfer_colors(c, np.array([0, 162]))
    with pytest.raises(ValueError, match="1-D integer"):
        jsp.transfer_colors(c, np.array([0.0, 1.0]))


def test_plot_map_panels_show_the_gathered_colours():
    m1, m2 = js.shapes.icosphere(2), js.shapes.ellipsoid(2)  # same vertex count (162), different geometry
    rng = np.random.default_rng(1)
    p2p = rng.permutation(m1.n_vertices)
    fig = jsp.plot_map(m1, m2, {"random": p2p, "identity": np.arange(m2.n_vertices)}, shade=False)
    assert isinstance(fig, mpl.figure.Figure)
    axes = fig.axes
    assert len(axes) == 3 and [ax.get_title() for ax in axes] == ["mesh 1", "random", "identity"]
    c1 = jsp.coordinate_colors(m1)
    f2 = np.asarray(m2.faces)
    for ax, cols in ((axes[1], c1[p2p]), (axes[2], c1)):
        drawn = ax.collections[0].get_facecolor()[:, :3]
        np.testing.assert_allclose(_sorted_rows(drawn), _sorted_rows(cols[f2].mean(axis=1)), rtol=0, atol=1e-15)
    # a single map: two panels; rendering works headless
    fig = jsp.plot_map(m1, m2, p2p, titles=["a", "b"], up="y", view2=(10.0, 30.0))
    assert len(fig.axes) == 2 and fig.axes[1].get_title() == "b"
    fig.canvas.draw()
    with pytest.raises(ValueError, match=r"expected \(162,\)"):
        jsp.plot_map(m1, m2, p2p[:10])
    with pytest.raises(ValueError, match="2 panels but 1 titles"):
        jsp.plot_map(m1, m2, p2p, titles=["a"])


def test_plot_mesh_accepts_rgb_vertex_colours():
    mesh = js.shapes.icosphere(1)
    rgb = jsp.coordinate_colors(mesh)
    ax = jsp.plot_mesh(mesh, rgb, shade=False)
    drawn = ax.collections[0].get_facecolor()
    f = np.asarray(mesh.faces)
    np.testing.assert_allclose(_sorted_rows(drawn[:, :3]), _sorted_rows(rgb[f].mean(axis=1)), atol=1e-15)
    np.testing.assert_array_equal(drawn[:, 3], 1.0)


def test_plot_error_curves():
    rng = np.random.default_rng(0)
    good, bad = 0.02 * rng.random(300), 0.2 * rng.random(300)
    ax = jsp.plot_error_curves({"good": good, "bad": bad}, title="curves")
    lines = ax.get_lines()
    assert len(lines) == 2 and ax.get_title() == "curves"
    t, frac = js.cumulative_error_curve(good)
    np.testing.assert_array_equal(lines[0].get_xdata(), t)
    np.testing.assert_array_equal(lines[0].get_ydata(), frac)
    assert lines[0].get_label().startswith("good (mean x1000 = ")
    assert f"{1000 * bad.mean():.1f}" in lines[1].get_label()
    assert np.all(lines[0].get_ydata() >= lines[1].get_ydata())  # the better map's curve is above
    _, ax2 = plt.subplots()
    thr = np.linspace(0, 0.1, 11)
    assert jsp.plot_error_curves({"good": good}, thresholds=thr, ax=ax2, show_mean=False) is ax2
    np.testing.assert_array_equal(ax2.get_lines()[0].get_xdata(), thr)
    assert ax2.get_lines()[0].get_label() == "good"
    with pytest.raises(ValueError, match="empty"):
        jsp.plot_error_curves({})
    with pytest.raises(ValueError, match="1-D"):
        jsp.plot_error_curves({"x": np.zeros((3, 2))})


# -- interactive views (plotly) --------------------------------------------------------------------------------------


@pytest.fixture
def go(oracle):
    oracle("plotly")
    import plotly.graph_objects as go

    return go


def test_view_mesh_scalar_field_and_colours(go):
    mesh = js.shapes.ellipsoid(2)
    field = np.asarray(mesh.vertices[:, 2])
    fig = jsp.view_mesh(mesh, field, cmap="magma", title="z")
    (trace,) = fig.data
    assert isinstance(trace, go.Mesh3d)
    np.testing.assert_array_equal(np.c_[trace.i, trace.j, trace.k], np.asarray(mesh.faces))
    np.testing.assert_allclose(trace.z, np.asarray(mesh.vertices[:, 2]), atol=1e-5)
    np.testing.assert_allclose(trace.intensity, field, atol=1e-6)
    assert trace.intensitymode == "vertex" and fig.layout.scene.aspectmode == "data"
    rgb = jsp.view_mesh(mesh, jsp.coordinate_colors(mesh)).data[0]
    assert len(rgb.vertexcolor) == mesh.n_vertices and rgb.intensity is None
    y_up = jsp.view_mesh(mesh, up="y").data[0]
    np.testing.assert_allclose(y_up.z, np.asarray(mesh.vertices[:, 1]), atol=1e-5)  # y drawn upwards
    with pytest.raises(ValueError, match="entries for a mesh"):
        jsp.view_mesh(mesh, field[:-1])


def test_view_points(go):
    pts = np.random.default_rng(0).standard_normal((50, 3))
    fig = jsp.view_points(pts, pts[:, 0])
    (trace,) = fig.data
    assert isinstance(trace, go.Scatter3d) and trace.mode == "markers"
    np.testing.assert_allclose(trace.marker.color, pts[:, 0])
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        jsp.view_points(pts[:, :2])


def test_view_map_transfers_colours_through_the_map(go):
    m1, m2 = js.shapes.icosphere(2), js.shapes.icosphere(1)
    p2p = np.random.default_rng(1).integers(0, m1.n_vertices, m2.n_vertices)
    fig = jsp.view_map(m1, m2, p2p, titles=("A", "B"))
    assert len(fig.data) == 2 and fig.data[0].scene == "scene" and fig.data[1].scene == "scene2"
    c1 = jsp.coordinate_colors(m1)
    expected = [f"rgb({r},{g},{b})" for r, g, b in np.round(255 * c1[p2p]).astype(int)]
    assert list(fig.data[1].vertexcolor) == expected
    html = fig.to_html(include_plotlyjs=False, full_html=False)
    assert "scene2" in html and "mesh3d" in html
    with pytest.raises(ValueError, match="mesh 2 has"):
        jsp.view_map(m1, m2, p2p[:-1])
