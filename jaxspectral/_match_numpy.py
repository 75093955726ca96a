"""NumPy / SciPy engine of :func:`jaxspectral.match`: the same pipeline with nothing traced or compiled.

A first call of ``match``'s JAX programs spends ~3.3 s of 5.8 s tracing and compiling (cat -> lion on 2 CPU
cores, ``benchmarks/RESULTS.md``), and every new mesh compiles its own programs (the topology is static), while
the arithmetic itself takes ~2.5 s. On the CPU this engine runs the same arithmetic with NumPy, SciPy's sparse
matrices and ARPACK, at the steady-state speed from the first call (2.5 s). The numerical kernels are the JAX
functions' own (their ``xp`` argument: Laplacian geometry, WKS / HKS, normalisation, the orientation term's
per-face quantities, Laplacian mask, scale-free weights, closed-form solve, low-pass weights, ARPACK, the
nearest-neighbour search); only the pieces that are JAX-specific there (scatters, vertex-gathered operators,
compiled loops) are written here as sparse products, chunked BLAS products and Python loops. It computes in
float64 whatever the mesh dtype and is not differentiable (use the JAX functions for gradients).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import scipy.sparse

from ._conversions import _default_block, _host_nearest_neighbors
from ._descriptors import _signature_set, _unit_mass_norm
from ._eigsh import (
    BLOCK_MIN_K,
    DENSE_MAX_N,
    _dense_diagonal_mass,
    _fix_signs,
    arpack_shift_invert,
    host_shift_invert,
)
from ._fmaps import (
    _WEIGHT_NAMES,
    FmapData,
    _closed_form_solve,
    _orientation_face_terms,
    _resolvent_mask,
    _scaled_weights,
)
from ._geometry import (
    _NEXT,
    _PREV,
    cotangents_from_squared_lengths,
    face_areas_from_squared_lengths,
    face_normals,
    squared_edge_lengths,
)
from ._operators import _gradient_basis
from ._refine import _lowpass_ratio, zoomout_k2

#: the shift of ARPACK's shift-invert mode, as ``eigsh``'s default ``sigma``
SIGMA = -0.01
#: entries of the descriptor operators' (rows, k^2) temporaries per block of vertices (40 MB in float64)
BLOCK_ENTRIES = 5_000_000
#: entries of the orientation operators' (faces, p, k) temporaries per block of faces (16 MB; ~480 faces at
#: p = 120, k = 35, where 512 measured 0.13 s against 0.18 s for 1024 on the cat)
FACE_BLOCK_ENTRIES = 2_000_000


class Side(NamedTuple):
    """One mesh's preprocessed quantities (float64 NumPy arrays): lumped mass (n,) (unit total if normalised),
    eigenpairs, descriptors (n, p), projected descriptors (k, p), descriptor and orientation operators."""

    mass: np.ndarray
    evals: np.ndarray
    evecs: np.ndarray
    descr: np.ndarray
    proj: np.ndarray
    ops: np.ndarray
    orient: np.ndarray | None


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray) -> tuple[scipy.sparse.csr_matrix, np.ndarray]:
    """PSD cotangent stiffness (SciPy CSR, ``== jaxspectral.laplacian(mesh)[0]``) and lumped mass (n,) diagonal."""
    n = vertices.shape[0]
    l2 = squared_edge_lengths(vertices, faces, np)
    areas = face_areas_from_squared_lengths(l2, np)
    half_cot = 0.5 * cotangents_from_squared_lengths(l2, areas, np)  # weight of the edge opposite each corner
    W = scipy.sparse.csr_matrix((half_cot.ravel(), (faces[:, _NEXT].ravel(), faces[:, _PREV].ravel())), shape=(n, n))
    W = W + W.T
    C = scipy.sparse.diags(np.asarray(W.sum(axis=1)).ravel()) - W
    mass = np.bincount(faces.ravel(), weights=np.repeat(areas / 3.0, 3), minlength=n)
    return C.tocsr(), mass


def descriptor_operators(descr: np.ndarray, evecs: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """``Phi^T M diag(d) Phi`` per descriptor (p, k, k), as :func:`jaxspectral.descriptor_operators`: one matrix
    product per block of vertices, ``d[rows]^T (M Phi (x) Phi)[rows]``."""
    k = evecs.shape[1]
    mphi = mass[:, None] * evecs
    out = np.zeros((descr.shape[1], k * k))
    rows = max(64, BLOCK_ENTRIES // (k * k))
    for s in range(0, descr.shape[0], rows):
        r = slice(s, s + rows)
        out += descr[r].T @ (mphi[r, :, None] * evecs[r, None, :]).reshape(-1, k * k)
    return out.reshape(-1, k, k)


def soup_face_terms(vertices: np.ndarray, faces: np.ndarray, descr: np.ndarray, evecs: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``_orientation_face_terms`` without its check that the faces form an oriented edge-manifold: for a point
    cloud's consistently oriented triangle soup (:func:`jaxspectral._pointcloud.oriented_point_cloud_triangles`),
    whose per-face terms are well defined although its edges are non-manifold."""
    basis, area = _gradient_basis(vertices, faces, np)
    nrm = face_normals(vertices, faces, np)
    K = np.matmul(np.cross(basis, nrm[:, None, :]), basis.transpose(0, 2, 1)) * (area / 3.0)[:, None, None]
    return np.matmul(K, descr[faces]), np.sum(evecs[faces], axis=1)


def orientation_operators(vertices: np.ndarray, faces: np.ndarray, descr: np.ndarray, evecs: np.ndarray,
                          soup: bool = False) -> np.ndarray:
    """Ren et al.'s orientation operators (p, k, k), as :func:`jaxspectral.orientation_operators`, in the
    per-face form ``out[p] = Psi^T Y_p`` with ``Y_p[f] = sum_c' Q[f, c', p] Phi[v_fc']`` (blocks of faces).
    ``soup``: the faces are a point cloud's oriented soup (no manifold check; see :func:`soup_face_terms`)."""
    if soup:
        Q, Psi = soup_face_terms(vertices, faces, descr, evecs)
    else:
        Q, Psi = _orientation_face_terms(vertices, faces, descr, evecs, np)  # (m, 3, p), (m, k)
    (m, k), p = Psi.shape, descr.shape[1]
    Qt = Q.transpose(0, 2, 1)  # (m, p, 3)
    acc = np.zeros((k, p * k))
    rows = max(16, FACE_BLOCK_ENTRIES // (p * k))
    for s in range(0, m, rows):
        r = slice(s, s + rows)
        Y = np.matmul(Qt[r], evecs[faces[r]])  # (faces, p, k): one 3-term sum per face
        acc += Psi[r].T @ Y.reshape(Y.shape[0], -1)
    return acc.reshape(k, p, k).transpose(1, 0, 2)


def smallest_eigenpairs(C: scipy.sparse.csr_matrix, mass: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest pairs of ``C phi = lambda diag(mass) phi``, M-orthonormal, signs as ``eigsh``'s: dense
    ``eigh`` up to ``DENSE_MAX_N`` vertices, shift-invert above (``eigsh(method="auto")``'s choice on the CPU: the
    block solver from ``BLOCK_MIN_K`` pairs on, ARPACK below)."""
    if C.shape[0] <= DENSE_MAX_N:
        evals, evecs = _dense_diagonal_mass(C.toarray(), mass, np)
        evals, evecs = evals[:k], evecs[:, :k]
    else:
        solve = host_shift_invert if k >= BLOCK_MIN_K else arpack_shift_invert
        evals, evecs = solve(C, scipy.sparse.diags(mass).tocsr(), k, SIGMA)
    return evals, _fix_signs(evecs, np)


def prepare(mesh: Any, landmarks: np.ndarray | None, *, k_spec: int, k: int, k_descr: int, kind: str, n_descr: int,
            step: int, orient: bool, normalize: bool,
            operators: tuple[scipy.sparse.csr_matrix, np.ndarray] | None = None,
            soup_faces: np.ndarray | None = None) -> Side:
    """One mesh's side of :func:`jaxspectral.match` (arguments as its ``_prepare``).

    ``operators``: precomputed ``(C, lumped mass (n,))`` (intrinsic Laplacian kinds, point clouds; scale-free
    stiffness, the mass normalised here); by default the cotangent Laplacian of ``mesh``. ``soup_faces``: for a
    point cloud, its oriented triangle soup, whose orientation operators (divided by 3: each triangle lies in up to
    three fans, as in its Laplacian) stand for a mesh's."""
    if operators is None:
        V = np.asarray(mesh.vertices, np.float64)
        F = np.asarray(mesh.topology.faces)
        C, mass = cotangent_laplacian(V, F)
    else:
        C, mass = operators
        V = np.asarray(mesh.points if soup_faces is not None else mesh.vertices, np.float64)
        F = soup_faces if soup_faces is not None else np.asarray(mesh.topology.faces)
    if normalize:  # unit area: the cotangent stiffness is scale-free, the mass scales with the area
        area = np.sum(mass)
        V, mass = V / np.sqrt(area), mass / area
    evals, evecs = smallest_eigenpairs(C, mass, k_spec)
    d = _signature_set(kind, evals[:k_descr], evecs[:, :k_descr], landmarks, n_descr, step, np)
    d = _unit_mass_norm(d, scipy.sparse.diags(mass), np)
    Uk = evecs[:, :k]
    G = None
    if orient:
        G = orientation_operators(V, F, d, Uk, soup=soup_faces is not None)
        if soup_faces is not None:
            G = G / 3.0
    return Side(mass, evals, evecs, d, Uk.T @ (mass[:, None] * d), descriptor_operators(d, Uk, mass), G)


def p2p(fmap: np.ndarray, evecs1: np.ndarray, evecs2: np.ndarray, weights: np.ndarray | None, nn_dtype: Any
        ) -> np.ndarray:
    """``fmap_to_p2p`` of a (k2, k1) map, the embedding coordinates scaled by ``weights[:k2]`` (ZoomOut's)."""
    k2, k1 = fmap.shape
    emb1, emb2 = evecs1[:, :k1] @ fmap.T, evecs2[:, :k2]
    if weights is not None:
        emb1, emb2 = emb1 * weights[None, :k2], emb2 * weights[None, :k2]
    if nn_dtype is not None:
        emb1, emb2 = emb1.astype(nn_dtype), emb2.astype(nn_dtype)
    return _host_nearest_neighbors(emb1, emb2, _default_block(emb1.shape[0]))


def fit(side1: Side, side2: Side, weights: tuple[float, ...], k: int, nn_dtype: Any
        ) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """The closed-form fit of :func:`jaxspectral.match` and its p2p map; scale-free weights as floats."""
    present = tuple(w > 0 for w in weights)
    mask = _resolvent_mask(side1.evals[:k], side2.evals[:k], 0.5, np)
    data = FmapData(side1.proj, side2.proj, mask, side1.ops, side2.ops, side1.orient, side2.orient)
    w = _scaled_weights(data, np.asarray(weights, np.float64), present, np)
    ops = tuple((w[name], X, Y) for name, X, Y in (("w_comm", data.ops1, data.ops2),
                                                   ("w_orient", data.orient1, data.orient2))
                if name in w and X is not None)
    C = _closed_form_solve(data.A, data.B, mask, w["w_descr"], w.get("w_lap", 0.0), ops, np)
    w = {name: float(w[name]) for name in _WEIGHT_NAMES if name in w}
    return C, p2p(C, side1.evecs, side2.evecs, None, nn_dtype), w


def zoomout(C: np.ndarray, side1: Side, side2: Side, k_final: int, oversample: float, lowpass: float, nn_dtype: Any
            ) -> tuple[np.ndarray, np.ndarray]:
    """ZoomOut with step 1 from the (k, k) fit to ``(zoomout_k2(k_final), k_final)``, the nearest-neighbour
    coordinates weighted by :func:`jaxspectral.zoomout_lowpass_weights` (as ``match``'s JAX refinement)."""
    k = C.shape[1]
    k2_end = zoomout_k2(k_final, oversample)
    wts = None if lowpass == 0 else _lowpass_ratio(side2.evals, zoomout_k2(k, oversample), k2_end, lowpass, np)
    U1, U2, m2 = side1.evecs, side2.evecs, side2.mass
    for k_new in range(k + 1, k_final + 1):
        pulled = U1[p2p(C, U1, U2, wts, nn_dtype), :k_new]
        C = U2[:, : zoomout_k2(k_new, oversample)].T @ (m2[:, None] * pulled)
    # k_final == k (no step): the fitted map padded with zero rows, as the JAX zoomout returns it
    C = np.pad(C, ((0, k2_end - C.shape[0]), (0, 0)))
    return C, p2p(C, U1, U2, wts, nn_dtype)


def icp(C: np.ndarray, side1: Side, side2: Side, oversample: float, nn_dtype: Any, n_iter: int = 10
        ) -> tuple[np.ndarray, np.ndarray]:
    """ICP as :func:`jaxspectral.icp_refine` (``n_iter`` iterations, mesh 2 oversampled)."""
    k2, k1 = C.shape
    C = np.concatenate([C, np.zeros((max(k2, zoomout_k2(k1, oversample)) - k2, k1))])
    U1, U2, m2 = side1.evecs, side2.evecs, side2.mass
    for _ in range(n_iter):
        u, _, vt = np.linalg.svd(U2[:, : C.shape[0]].T @ (m2[:, None] * U1[p2p(C, U1, U2, None, nn_dtype), :k1]),
                                 full_matrices=False)
        C = u @ vt
    return C, p2p(C, U1, U2, None, nn_dtype)
