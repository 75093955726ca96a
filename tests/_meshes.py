"""Small non-manifold test meshes shared by the test files."""

from __future__ import annotations

import numpy as np

import jaxspectral as js


def book(pages: int = 3, res: int = 4, noise: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``pages`` triangulated unit squares glued along one spine (the z axis): every spine edge has ``pages``
    faces; spine vertices are ``0 .. res``. ``noise`` jitters the vertices (so the pages are not flat and flips
    happen)."""
    sq = js.shapes.square(res)
    uv = np.asarray(sq.vertices)[:, :2]
    spine = np.flatnonzero(uv[:, 1] == 0)
    rest = np.flatnonzero(uv[:, 1] > 0)
    verts = [np.stack([np.zeros(spine.size), np.zeros(spine.size), uv[spine, 0]], axis=1)]
    faces = []
    for p in range(pages):
        theta = 2 * np.pi * p / pages + 0.3
        idx = np.empty(uv.shape[0], dtype=np.int64)
        idx[spine] = np.arange(spine.size)
        offset = sum(len(x) for x in verts)
        idx[rest] = offset + np.arange(rest.size)
        t = uv[rest, 1]
        verts.append(np.stack([t * np.cos(theta), t * np.sin(theta), uv[rest, 0]], axis=1))
        faces.append(idx[np.asarray(sq.faces)])
    v = np.concatenate(verts)
    return v + noise * np.random.default_rng(seed).standard_normal(v.shape), np.concatenate(faces)
