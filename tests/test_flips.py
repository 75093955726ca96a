"""Quality-improving extrinsic edge flips (host): a planar case with a known optimum, exactness on curved
surfaces, invariants of the result, errors, and the round_cuber start mesh of the isospectralisation benchmark."""

from __future__ import annotations

import math

import numpy as np
import pytest

import jaxspectral as js
from jaxspectral._flips import _face_qualities, improve_triangulation


def _sheared_grid(n: int = 6, shear: float = 0.8):
    """An ``n x n`` grid of parallelogram cells (x += shear * y), each split along its *long* diagonal."""
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    v = np.stack([i.ravel() + shear * j.ravel(), j.ravel(), np.zeros(i.size)], axis=1).astype(float)
    idx = lambda a, b: a * (n + 1) + b  # noqa: E731
    faces = []
    for a in range(n):
        for b in range(n):
            p, q, r, s = idx(a, b), idx(a + 1, b), idx(a + 1, b + 1), idx(a, b + 1)
            faces += [[p, q, r], [p, r, s]]  # diagonal p-r: (0,0)-(1+shear,1), the long one
    return v, np.array(faces)


def _edges(f):
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return {tuple(x) for x in e.tolist()}


def _quality_of(p0, p1, p2):
    x = np.cross(np.subtract(p1, p0), np.subtract(p2, p0))
    s = sum(np.sum(np.subtract(a, b) ** 2) for a, b in ((p0, p1), (p1, p2), (p2, p0)))
    return 2 * math.sqrt(3) * np.linalg.norm(x) / s


def test_planar_sheared_grid_reaches_the_short_diagonals():
    v, f = _sheared_grid()
    q_long = _quality_of((0, 0, 0), (1, 0, 0), (1.8, 1, 0))  # 0.503
    q_short = _quality_of((0, 0, 0), (1, 0, 0), (0.8, 1, 0))  # 0.941, the best split of a cell
    r = improve_triangulation(v, f)
    assert r.min_quality_before == pytest.approx(q_long)
    assert r.min_quality_after >= q_short - 1e-12 and r.n_flips >= 36  # every cell's diagonal flipped
    assert r.max_volume == 0.0  # coplanar: the surface is unchanged
    q = _face_qualities(v, r.faces)
    assert q.min() == pytest.approx(r.min_quality_after)
    normals = np.cross(v[r.faces[:, 1]] - v[r.faces[:, 0]], v[r.faces[:, 2]] - v[r.faces[:, 0]])
    assert np.all(normals[:, 2] > 0)  # orientation kept, nothing folded
    assert r.faces.shape == f.shape and len(_edges(r.faces)) == len(_edges(f))  # same counts (Euler)
    js.Mesh(v, r.faces, strict=True)  # still a valid, manifold, oriented mesh
    np.testing.assert_array_equal(improve_triangulation(v, r.faces).faces, r.faces)  # a fixed point


def test_curved_surface_is_left_alone_without_an_angle_budget():
    """The sheared grid rolled onto a cylinder: no pair of faces is coplanar, so nothing flips with
    ``max_angle=0``; an angle budget allows flips that sweep a (bounded) volume."""
    v, f = _sheared_grid()
    radius = 10.0
    v = np.stack([radius * np.sin(v[:, 0] / radius), v[:, 1], radius * np.cos(v[:, 0] / radius)], axis=1)
    r0 = improve_triangulation(v, f, max_angle=0.0)
    assert r0.n_flips == 0 and np.array_equal(r0.faces, f)
    r = improve_triangulation(v, f, max_angle=20.0)
    assert r.n_flips > 0 and r.min_quality_after > r.min_quality_before and r.max_volume > 0
    capped = improve_triangulation(v, f, max_angle=20.0, max_volume=0.5 * r.max_volume)
    assert capped.max_volume <= 0.5 * r.max_volume and capped.n_flips < r.n_flips
    js.Mesh(v, r.faces, strict=True)


def test_errors():
    v, f = _sheared_grid(2)
    with pytest.raises(ValueError, match=r"directed edge \(0, 3\) occurs in faces 0 and 8"):
        improve_triangulation(v, np.concatenate([f, f[:1]]))
    with pytest.raises(ValueError, match="face 1 .* indexes outside the 9 vertices"):
        improve_triangulation(v, np.array([[0, 1, 4], [0, 1, 9]]))
    with pytest.raises(ValueError, match=r"faces must have shape \(m, 3\)"):
        improve_triangulation(v, f[:, :2])
    with pytest.raises(ValueError, match="max_angle"):
        improve_triangulation(v, f, max_angle=-1.0)


def test_round_cuber_start_mesh(shared_data):
    """The isospectralisation start mesh: flips within 5 degrees raise its worst triangle from 0.156 to 0.203
    (benchmarks/RESULTS.md) and never lower any pair's minimum."""
    d = shared_data / "isospectralization" / "round_cuber_1000"
    v = np.loadtxt(d / "mesh.vert")
    f = np.loadtxt(d / "mesh.triv").astype(np.int64) - 1
    r = improve_triangulation(v, f, max_angle=5.0)
    assert r.min_quality_before == pytest.approx(0.1555, abs=1e-3)
    assert r.min_quality_after == pytest.approx(0.2034, abs=1e-3) and r.n_flips > 50
    js.Mesh(v, r.faces, strict=True)
