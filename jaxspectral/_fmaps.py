"""Functional-map energies and solvers (Ovsjanikov et al. 2012 and follow-ups).

Convention: ``fmap_12`` is the (k2, k1) matrix taking spectral coefficients of functions on mesh 1 (in the
M1-orthonormal basis ``evecs1[:, :k1]``) to coefficients on mesh 2. Descriptors enter projected on the bases:
``A = evecs1^T M1 D1`` (k1, p) and ``B = evecs2^T M2 D2`` (k2, p); a good map has ``fmap_12 @ A ~ B``.

Every energy is a pure function of the map and precomputed arrays, so energies combine with weights, are
differentiable in the map and in the data, and every solver here is differentiable through its solution
(closed form by autodiff of the linear solves; iterative solvers by implicit differentiation).
"""

from __future__ import annotations

import warnings
from functools import lru_cache, partial
from types import ModuleType
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import scipy.linalg
from jaxtyping import Array, Float

from ._geometry import face_normals
from ._mesh import Mesh
from ._operators import _gradient_basis
from ._precond import _ell_arrays
from ._sparse import SymmetricSparse
from ._topology import Topology

__all__ = [
    "FmapData",
    "descriptor_operators",
    "orientation_operators",
    "laplacian_mask",
    "descriptor_preservation",
    "laplacian_commutativity",
    "operator_commutativity",
    "orthonormality",
    "bijectivity",
    "l21_norm",
    "fmap_energy",
    "fit_fmap_closed_form",
    "fit_fmap",
    "fit_fmap_jaxopt",
]


# -- precomputed data ----------------------------------------------------------------------------------------------


@jax.jit
def descriptor_operators(
    descr: Float[Array, "n p"], evecs: Float[Array, "n k"], mass: SymmetricSparse
) -> Float[Array, "p k k"]:
    """Multiplication by each descriptor in the reduced basis: ``Phi^T M diag(d) Phi`` (Nogneng & Ovsjanikov
    2017), shape (p, k, k)."""
    mphi = mass @ evecs  # (n, k)
    return jnp.einsum("nk,np,nl->pkl", mphi, descr, evecs)


@partial(jax.jit, static_argnames=("chunk",))
def orientation_operators(
    mesh: Mesh, descr: Float[Array, "n p"], evecs: Float[Array, "n k"], mass: SymmetricSparse, chunk: int = 32
) -> Float[Array, "p k k"]:
    """Orientation-aware operators (Ren et al. 2018) in the reduced basis: for each descriptor ``d``,
    ``Phi^T (f -> <n x grad d, grad f>) Phi``, with the per-face gradient and normal and the face values pushed
    to the three corners with weight ``area / 3`` (an integrated, lumped operator), shape (p, k, k).

    With ``g_fc`` the gradient of corner ``c``'s hat function on face ``f``, the operator is
    ``sum_f (area_f / 3) Psi[f] (x) sum_c' Q[f, c'] Phi[v_fc']`` with ``Psi[f] = sum_c Phi[v_fc]`` and
    ``Q[f, c', p] = <n_f x grad d_p, g_fc'>``: gathered per vertex first (padded vertex-face slots), so the
    cost is O(n p k^2) as for :func:`descriptor_operators`, in chunks of ``chunk`` descriptors to bound
    memory (cat, 120 descriptors, k = 35: 0.5 s, against 1.9 s for the per-face form). ``mass`` is unused (the
    operator is integrated) and kept for a signature like :func:`descriptor_operators`'s. An
    orientation-reversing map commutes with ``-ops2`` instead of ``ops2``.

    Raises
    ------
    MeshError
        If the mesh has a non-manifold edge or inconsistently oriented faces (the orientation is undefined),
        naming the edge.
    """
    del mass
    mesh.topology.require_oriented("orientation_operators")
    faces = jnp.asarray(mesh.topology.faces)
    n, p = descr.shape
    Q, Psi = _orientation_face_terms(mesh.vertices, faces, descr, evecs)
    # per vertex, the (face, corner) slots where it sits (host, static): the first few dense (padded), the rare
    # overflow of high-valence vertices as a COO list (padding to the largest valence, 22 on the cat, did 3.7x the
    # work of the mean valence 6)
    fidx, cidx, valid, (of, oc, ov) = _vertex_face_slots(np.asarray(mesh.topology.faces), n)
    Psi_v = jnp.where(valid[:, :, None], Psi[fidx], 0.0)  # (n, S, k)
    Psi_o = Psi[of]  # (o, k)
    pad = (-p) % chunk
    Q_v = jnp.pad(jnp.where(valid[:, :, None], Q[fidx, cidx], 0.0), ((0, 0), (0, 0), (0, pad)))  # (n, S, p+pad)
    Q_v = jnp.moveaxis(Q_v.reshape(n, Q_v.shape[1], -1, chunk), 2, 0)  # (chunks, n, S, chunk)
    Q_o = jnp.pad(Q[of, oc], ((0, 0), (0, pad)))  # (o, p+pad)
    Q_o = jnp.moveaxis(Q_o.reshape(Q_o.shape[0], (p + pad) // chunk, chunk), 1, 0)  # (chunks, o, chunk)
    k = evecs.shape[1]
    # a materialised (k, n) transpose: XLA's CPU dot contracting the leading dimension of both operands (evecs.T @ R
    # folded into one dot) is slower than this plain row-major product
    evecs_t = jax.lax.optimization_barrier(evecs.T)

    def one(qs):  # (n, S, chunk), (o, chunk) -> (chunk, k, k)
        q, qo = qs
        R = jax.ops.segment_sum(qo[:, :, None] * Psi_o[:, None, :], ov, num_segments=n)  # (n, chunk, k)
        for slot in range(q.shape[1]):  # unrolled outer products: faster than the batched einsum on the CPU
            R = R + q[:, slot, :, None] * Psi_v[:, slot, None, :]
        # out[p, k', l] = sum_n evecs[n, l] R[n, p, k'] as one plain matrix product (an einsum with this output
        # layout is 4x slower on the CPU)
        return (evecs_t @ R.reshape(n, -1)).reshape(k, chunk, k).transpose(1, 2, 0)

    return jax.lax.map(one, (Q_v, Q_o)).reshape(-1, k, k)[:p]


def _orientation_face_terms(vertices: Array, faces: Array, descr: Array, evecs: Array, xp: ModuleType = jnp):
    """``Q[f, c', p] = (area_f / 3) <n_f x grad d_p, g_fc'>`` (m, 3, p) and ``Psi[f] = sum_c Phi[v_fc]`` (m, k) of
    :func:`orientation_operators`; ``xp``: ``jax.numpy`` or ``numpy`` (NumPy engine of :func:`jaxspectral.match`)."""
    if xp is np:  # the JAX path checks mesh.topology in orientation_operators
        Topology.from_faces(faces, vertices.shape[0]).require_oriented("orientation_operators")
    basis, area = _gradient_basis(vertices, faces, xp)  # (m, 3 corners, 3 dims), (m,)
    nrm = face_normals(vertices, faces, xp)  # (m, 3)
    # <n x grad d, g_c'> = <grad d, g_c' x n> with grad d = sum_c d[v_c] g_c: Q[f] = K[f] d[faces[f]] with the (3, 3)
    # K[f, c', c] = (area / 3) <g_c' x n, g_c>, one small product per face instead of cross products of (m, 3, p)
    gxn = xp.cross(basis, nrm[:, None, :])  # (m, 3 corners c', 3 dims)
    K = xp.matmul(gxn, basis.transpose(0, 2, 1)) * (area / 3.0)[:, None, None]  # (m, c', c)
    return xp.matmul(K, descr[faces]), xp.sum(evecs[faces], axis=1)


def _vertex_face_slots(faces: np.ndarray, n: int):
    """(n, S) face index, corner index and validity of each vertex's first ``S`` incident (face, corner) pairs (the
    ELL layout of :func:`jaxspectral._precond._ell_arrays`: ``S`` = mean valence + 2), and the remaining pairs as
    (face, corner, vertex) arrays."""
    flat = faces.reshape(-1)
    _, slot_entry, rest = _ell_arrays(flat, np.arange(flat.size), n)
    valid = slot_entry >= 0
    entry = np.where(valid, slot_entry, 0)
    overflow = ((rest // 3).astype(np.int32), (rest % 3).astype(np.int32), flat[rest].astype(np.int32))
    return (entry // 3).astype(np.int32), (entry % 3).astype(np.int32), valid, overflow


@partial(jax.jit, static_argnames=("kind",))
def laplacian_mask(
    evals1: Float[Array, " k1"], evals2: Float[Array, " k2"], kind: Literal["standard", "resolvent"] = "resolvent",
    gamma: float = 0.5,
) -> Float[Array, "k2 k1"]:
    """Weights ``W`` with ``||C Lambda1 - Lambda2 C||^2 = sum W_ij C_ij^2``.

    ``"standard"``: ``(lambda1_j - lambda2_i)^2``. ``"resolvent"`` (Ren et al. 2019): the same with the
    bounded resolvent ``R(lambda) = (lambda^gamma - i)^-1`` of both spectra divided by their joint maximum, so
    the term stays well scaled as k grows.
    """
    if kind == "standard":
        return (evals1[None, :] - evals2[:, None]) ** 2
    if kind != "resolvent":
        raise ValueError(f"unknown mask {kind!r}; expected 'standard' or 'resolvent'")
    return _resolvent_mask(evals1, evals2, gamma)


def _resolvent_mask(evals1: Array, evals2: Array, gamma, xp: ModuleType = jnp) -> Array:
    scale = xp.maximum(xp.max(xp.abs(evals1)), xp.max(xp.abs(evals2)))

    def power(x):  # |x|^gamma with a zero (not NaN) derivative at a zero eigenvalue
        t = xp.abs(x) / scale
        return xp.where(t > 0, xp.where(t > 0, t, 1.0) ** gamma, 0.0)

    lg1, lg2 = power(evals1), power(evals2)
    re1, re2 = lg1 / (lg1**2 + 1), lg2 / (lg2**2 + 1)
    im1, im2 = 1 / (lg1**2 + 1), 1 / (lg2**2 + 1)
    return (re1[None, :] - re2[:, None]) ** 2 + (im1[None, :] - im2[:, None]) ** 2


class FmapData(NamedTuple):
    """Precomputed quantities of a functional-map energy (any field may be ``None`` when its weight is 0).

    Attributes
    ----------
    A : (k1, p) descriptors of mesh 1 projected on its basis. B : (k2, p) the same for mesh 2.
    lap_mask : (k2, k1) Laplacian-commutativity weights (:func:`laplacian_mask`).
    ops1 : (q, k1, k1), ops2 : (q, k2, k2) descriptor operators to commute with (:func:`descriptor_operators`).
    orient1 : (r, k1, k1), orient2 : (r, k2, k2) orientation operators (:func:`orientation_operators`; pass
    ``-orient2`` for an orientation-reversing map).
    """

    A: Array
    B: Array
    lap_mask: Array | None = None
    ops1: Array | None = None
    ops2: Array | None = None
    orient1: Array | None = None
    orient2: Array | None = None


# -- energy terms ----------------------------------------------------------------------------------------------------


def descriptor_preservation(C: Float[Array, "k2 k1"], A: Array, B: Array) -> Array:
    """``||C A - B||_F^2``."""
    return jnp.sum((C @ A - B) ** 2)


def laplacian_commutativity(C: Float[Array, "k2 k1"], lap_mask: Array) -> Array:
    """``||C Lambda1 - Lambda2 C||_F^2 = sum_ij mask_ij C_ij^2`` (mask from :func:`laplacian_mask`)."""
    return jnp.sum(lap_mask * C**2)


def operator_commutativity(C: Float[Array, "k2 k1"], ops1: Array, ops2: Array) -> Array:
    """``sum_q ||C X_q - Y_q C||_F^2`` for operators ``X_q`` (k1, k1) and ``Y_q`` (k2, k2)."""
    return jnp.sum((jnp.einsum("ij,qjk->qik", C, ops1) - jnp.einsum("qij,jk->qik", ops2, C)) ** 2)


def orthonormality(C: Float[Array, "k2 k1"]) -> Array:
    """``||C^T C - I||_F^2`` (area preservation)."""
    return jnp.sum((C.T @ C - jnp.eye(C.shape[1], dtype=C.dtype)) ** 2)


def bijectivity(C12: Float[Array, "k2 k1"], C21: Float[Array, "k1 k2"]) -> Array:
    """``||C12 C21 - I||_F^2 + ||C21 C12 - I||_F^2``: the maps of both directions invert each other (SURFMNet,
    Roufosse et al. 2019)."""
    k2, k1 = C12.shape
    return (jnp.sum((C12 @ C21 - jnp.eye(k2, dtype=C12.dtype)) ** 2)
            + jnp.sum((C21 @ C12 - jnp.eye(k1, dtype=C12.dtype)) ** 2))


def l21_norm(C: Float[Array, "k2 k1"]) -> Array:
    """``sum_j ||C[:, j]||_2`` (column sparsity), with a safe square root at zero columns."""
    sq = jnp.sum(C**2, axis=0)
    pos = sq > 0
    return jnp.sum(jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0))


def fmap_energy(
    C: Float[Array, "k2 k1"],
    data: FmapData,
    w_descr: float = 1.0,
    w_lap: float = 0.0,
    w_comm: float = 0.0,
    w_orth: float = 0.0,
    w_l21: float = 0.0,
    w_orient: float = 0.0,
) -> Array:
    """Weighted sum of the smooth terms above (``w_l21`` adds the non-smooth 2,1 norm; use a proximal solver).
    A weight given as the Python number 0 drops its term (its data may then be ``None``)."""
    weights = {"w_descr": w_descr, "w_lap": w_lap, "w_comm": w_comm, "w_orient": w_orient, "w_orth": w_orth}
    e = _weighted_energy(C, data, {key: val for key, val in weights.items() if not _is_zero(val)})
    return e if _is_zero(w_l21) else e + w_l21 * l21_norm(C)


def _is_zero(w) -> bool:
    return isinstance(w, int | float) and w == 0


# -- solvers ---------------------------------------------------------------------------------------------------------


def fit_fmap_closed_form(
    data: FmapData, w_descr: float = 1.0, w_lap: float = 1e-2, w_comm: float = 0.0, w_orient: float = 0.0
) -> Float[Array, "k2 k1"]:
    """Exact minimiser of the quadratic energy ``w_descr ||C A - B||^2 + w_lap sum mask_ij C_ij^2 +
    w_comm sum_q ||C X_q - Y_q C||^2 + w_orient sum_r ||C G1_r - G2_r C||^2``.

    Without operator terms (``w_comm == w_orient == 0``, or the operators are ``None``) the energy decouples
    over rows: row ``i`` solves ``(w_descr A A^T + w_lap diag(mask_i)) c_i = w_descr A b_i`` (k1 x k1 systems,
    batched). With them, the rows couple: the normal equations are one symmetric positive (semi-)definite system
    of size ``k1 k2`` in ``vec(C)`` (row-major), assembled from Kronecker blocks and solved by Cholesky; with
    ``vec_r(C X - Y C) = (I (x) X^T - Y (x) I) vec_r(C)`` its matrix is
    ``I (x) (w_descr A A^T + w sum X X^T) + w sum Y^T Y (x) I - w sum (Y (x) X + Y^T (x) X^T)
    + w_lap diag(vec(mask))`` summed over both operator families with their weights. Cost O((k1 k2)^3 / 3):
    for 35 x 35 maps a 1225-unknown system, about 0.1 s on 2 cores. Differentiable by autodiff of the solves.
    """
    if data.lap_mask is None and not _is_zero(w_lap):
        raise ValueError("w_lap is non-zero but data.lap_mask is None: pass a laplacian_mask or w_lap=0")
    ops = []
    for w, X, Y in ((w_comm, data.ops1, data.ops2), (w_orient, data.orient1, data.orient2)):
        if X is None or Y is None or _is_zero(w):
            continue
        ops.append((w, X, Y))
    return _closed_form(data.A, data.B, data.lap_mask, w_descr, w_lap, tuple(ops))


@jax.jit
def _closed_form(A, B, lap_mask, w_descr, w_lap, ops) -> Array:
    return _closed_form_solve(A, B, lap_mask, w_descr, w_lap, ops)


def _closed_form_solve(A, B, lap_mask, w_descr, w_lap, ops, xp: ModuleType = jnp) -> Array:
    """The solves of :func:`fit_fmap_closed_form` (``ops``: (w, X, Y) triples); ``xp``: ``jax.numpy`` or ``numpy``."""
    k1, k2 = A.shape[0], B.shape[0]
    AAt = A @ A.T  # (k1, k1)
    rhs = w_descr * (B @ A.T)  # (k2, k1)
    mask = xp.zeros_like(rhs) if lap_mask is None else lap_mask
    if not ops:  # one (k1, k1) system per row of C, batched
        systems = w_descr * AAt[None] + w_lap * mask[:, :, None] * xp.eye(k1, dtype=AAt.dtype)[None]
        return xp.linalg.solve(systems, rhs[:, :, None])[:, :, 0]
    right = w_descr * AAt  # (k1, k1): acts on the column index
    left = xp.zeros((k2, k2), AAt.dtype)  # acts on the row index
    cross = xp.zeros((k2, k1, k2, k1), AAt.dtype)  # [i, j, i', j']
    for w, X, Y in ops:
        right = right + w * xp.einsum("qab,qcb->ac", X, X)
        left = left + w * xp.einsum("qba,qbc->ac", Y, Y)
        # "qac,qbd->abcd" and "qca,qdb->abcd" as products over q (NumPy's einsum would loop without BLAS)
        YX = xp.tensordot(Y, X, axes=(0, 0))  # [a, c, b, d] = sum_q Y[q, a, c] X[q, b, d]
        cross = cross + w * (YX.transpose(0, 2, 1, 3) + YX.transpose(1, 3, 0, 2))
    H = (xp.kron(xp.eye(k2, dtype=AAt.dtype), right) + xp.kron(left, xp.eye(k1, dtype=AAt.dtype))
         - cross.reshape(k2 * k1, k2 * k1) + xp.diag(w_lap * mask.ravel()))
    H = 0.5 * (H + H.T)
    linalg = jax.scipy.linalg if xp is jnp else scipy.linalg
    c = linalg.cho_solve(linalg.cho_factor(H), rhs.ravel())
    return c.reshape(k2, k1)


def fit_fmap(
    data: FmapData,
    weights: dict[str, float] | None = None,
    C0: Array | None = None,
    solver: Literal["lbfgs", "bfgs", "gauss_newton", "levenberg_marquardt"] = "lbfgs",
    rtol: float = 1e-8,
    atol: float = 1e-10,
    max_steps: int = 2000,
) -> Float[Array, "k2 k1"]:
    """Minimise :func:`fmap_energy` (smooth terms) with optimistix, differentiable by implicit differentiation.

    Parameters
    ----------
    data : FmapData
    weights : dict, optional
        Keyword weights of :func:`fmap_energy` (``w_descr``, ``w_lap``, ``w_comm``, ``w_orient``, ``w_orth``) with its
        defaults: a missing ``w_descr`` is 1, the others 0 (as :func:`fit_fmap_jaxopt`).
    C0 : (k2, k1), optional
        Initial map (default zeros).
    solver : {"lbfgs", "bfgs", "gauss_newton", "levenberg_marquardt"}
        Quasi-Newton minimisers on the energy, or least-squares solvers on its residual form
        (all terms are sums of squares).
    """
    if weights is not None and not _is_zero(weights.get("w_l21", 0.0)):
        raise ValueError("the 2,1-norm term is not smooth: use fit_fmap_jaxopt(..., w_l21=...) (proximal gradient)")
    if solver not in ("lbfgs", "bfgs", "gauss_newton", "levenberg_marquardt"):
        raise ValueError(f"unknown solver {solver!r}")
    k1, k2 = data.A.shape[0], data.B.shape[0]
    C0 = jnp.zeros((k2, k1), data.A.dtype) if C0 is None else jnp.asarray(C0, data.A.dtype)
    w = _solver_weights(weights, data.A.dtype, extra=("w_l21",))
    try:
        return _fit_impl(data, w, C0, solver, float(rtol), float(atol), int(max_steps))
    except eqx.EquinoxRuntimeError as err:  # raised at dispatch (not under an outer jit, where it stays optimistix's)
        if "maximum number of steps" not in str(err):
            raise
        raise RuntimeError(
            f"fit_fmap(solver={solver!r}) stopped at max_steps = {max_steps} without meeting rtol = {rtol:g}, "
            f"atol = {atol:g}: the energy is probably ill-conditioned (e.g. fewer independent descriptors than the "
            f"map's {k1} columns, held only by a small Laplacian term). Use fit_fmap_closed_form (exact), "
            "solver='bfgs', more descriptors, or a larger max_steps"
        ) from err


def _solver_weights(weights: dict | None, dtype, extra: tuple[str, ...] = (), hint: str = "") -> dict[str, Array]:
    """The iterative solvers' weights: :func:`fmap_energy`'s defaults (``w_descr`` 1) updated by ``weights``,
    unknown names refused (``extra`` names are allowed and left out), Python zeros dropped (the terms present are
    static), the rest as traced arrays of ``dtype``: one compiled solve per problem shape, differentiable in the
    weights."""
    weights = {"w_descr": 1.0, **({} if weights is None else dict(weights))}
    unknown = set(weights) - {"w_descr", "w_lap", "w_comm", "w_orient", "w_orth", *extra}
    if unknown:
        raise ValueError(f"unknown weights {sorted(unknown)}; expected w_descr, w_lap, w_comm, w_orient, w_orth{hint}")
    return {key: jnp.asarray(val, dtype) for key, val in weights.items() if key not in extra and not _is_zero(val)}


def _weighted_energy(C: Array, data: FmapData, w: dict[str, Array]) -> Array:
    e = w["w_descr"] * descriptor_preservation(C, data.A, data.B) if "w_descr" in w else jnp.zeros((), C.dtype)
    if "w_lap" in w:
        e = e + w["w_lap"] * laplacian_commutativity(C, data.lap_mask)
    if "w_comm" in w:
        e = e + w["w_comm"] * operator_commutativity(C, data.ops1, data.ops2)
    if "w_orient" in w:
        e = e + w["w_orient"] * operator_commutativity(C, data.orient1, data.orient2)
    if "w_orth" in w:
        e = e + w["w_orth"] * orthonormality(C)
    return e


@eqx.filter_jit
def _fit_impl(data, w, C0, solver, rtol, atol, max_steps):
    k1 = data.A.shape[0]
    if solver in ("lbfgs", "bfgs"):
        opt = optx.LBFGS(rtol=rtol, atol=atol) if solver == "lbfgs" else optx.BFGS(rtol=rtol, atol=atol)
        sol = optx.minimise(lambda C, args: _weighted_energy(C, args[0], args[1]), opt, C0, args=(data, w),
                            max_steps=max_steps, adjoint=optx.ImplicitAdjoint())
        return sol.value
    opt = optx.GaussNewton(rtol, atol) if solver == "gauss_newton" else optx.LevenbergMarquardt(rtol, atol)

    def residuals(C, args):
        data, w = args
        r = [jnp.sqrt(w["w_descr"]) * (C @ data.A - data.B).ravel()] if "w_descr" in w else []
        if "w_lap" in w:
            r.append(jnp.sqrt(w["w_lap"] * data.lap_mask).ravel() * C.ravel())
        if "w_comm" in w:
            d = jnp.einsum("ij,qjk->qik", C, data.ops1) - jnp.einsum("qij,jk->qik", data.ops2, C)
            r.append(jnp.sqrt(w["w_comm"]) * d.ravel())
        if "w_orient" in w:
            d = jnp.einsum("ij,qjk->qik", C, data.orient1) - jnp.einsum("qij,jk->qik", data.orient2, C)
            r.append(jnp.sqrt(w["w_orient"]) * d.ravel())
        if "w_orth" in w:
            r.append(jnp.sqrt(w["w_orth"]) * (C.T @ C - jnp.eye(k1, dtype=C.dtype)).ravel())
        return jnp.concatenate(r)

    sol = optx.least_squares(residuals, opt, C0, args=(data, w), max_steps=max_steps, adjoint=optx.ImplicitAdjoint())
    return sol.value


def _jaxopt():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*jaxopt.*", category=DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*JAXopt is no longer maintained.*")
        import jaxopt
    return jaxopt


def fit_fmap_jaxopt(
    data: FmapData,
    weights: dict[str, float] | None = None,
    C0: Array | None = None,
    w_l21: float = 0.0,
    maxiter: int = 2000,
    tol: float = 1e-9,
) -> Float[Array, "k2 k1"]:
    """Minimise the energy with jaxopt (archived upstream; imported lazily here only): ``LBFGS`` for smooth
    energies, ``ProximalGradient`` with the group-lasso prox (columns as groups) when ``w_l21 > 0``.
    Differentiable by jaxopt's implicit differentiation."""
    w = _solver_weights(weights, data.A.dtype, hint=" (the 2,1-norm weight is the w_l21 argument)")
    k1, k2 = data.A.shape[0], data.B.shape[0]
    C0 = jnp.zeros((k2, k1), data.A.dtype) if C0 is None else jnp.asarray(C0, data.A.dtype)
    kind = "lbfgs" if _is_zero(w_l21) else "proximal"
    return _jaxopt_run(C0, jnp.asarray(w_l21, data.A.dtype), data, w, kind=kind, maxiter=int(maxiter), tol=float(tol))


@partial(jax.jit, static_argnames=("kind", "maxiter", "tol"))
def _jaxopt_run(C0, w_l21, data, w, *, kind, maxiter, tol):
    """The jaxopt solve as one compiled program per problem shape (jaxopt's own loop would recompile per call)."""
    solver = _jaxopt_solver(kind, maxiter, tol, C0.size)
    if kind == "lbfgs":
        return solver.run(C0, data, w).params
    return solver.run(C0, w_l21, data, w).params


def _prox_columns(C: Array, lam: Array, scaling: float = 1.0) -> Array:
    """Prox of ``lam * sum_j ||C[:, j]||``: shrink each column's norm by ``lam * scaling`` (group lasso)."""
    nrm = jnp.sqrt(jnp.sum(C**2, axis=0, keepdims=True))
    shrink = jnp.maximum(1.0 - lam * scaling / jnp.where(nrm > 0, nrm, 1.0), 0.0)
    return C * shrink


@lru_cache(maxsize=32)
def _jaxopt_solver(kind: str, maxiter: int, tol: float, size: int):
    """One jaxopt solver object per configuration (its compiled loops are cached on it)."""
    jaxopt = _jaxopt()
    # implicit differentiation solves a linear system with the energy's Hessian: solve it tightly (jaxopt's
    # default CG tolerance, 1e-5, gives gradients good to only ~1e-4)
    lin = partial(jaxopt.linear_solve.solve_cg, tol=1e-12, maxiter=10 * size)
    if kind == "lbfgs":
        return jaxopt.LBFGS(fun=_weighted_energy, maxiter=maxiter, tol=tol, implicit_diff=True, implicit_diff_solve=lin)
    return jaxopt.ProximalGradient(fun=_weighted_energy, prox=_prox_columns, maxiter=maxiter, tol=tol,
                                   implicit_diff=True, implicit_diff_solve=lin)


def effective_weights(
    data: FmapData, w_descr: float, w_lap: float, w_comm: float, w_orient: float = 0.0
) -> dict[str, float]:
    """Scale-free weights: each term divided by its typical size, so only the ratios of ``w_*`` matter.

    Normalisers (as pyFM's ``canonical_taus``): descriptor term ``(m / k1) ||A[1:]||^2 / p_eff``; Laplacian
    ``(m / (k1 k2)) sum(mask)``; commutativity ``(m / (k1 k2)) sum_q (k2 ||X_q||^2 + k1 ||Y_q||^2 - 2 tr X_q tr Y_q)
    / p_eff``, with ``m = min(k1, k2)`` and ``p_eff = (tr G)^2 / ||G||^2`` (``G = A[1:]^T A[1:]``) the effective
    number of independent descriptors; the orientation term (``data.orient1/2``) is normalised like the
    commutativity term, with its own operators. Terms with weight 0 are left out of the result.
    """
    weights = tuple(float(w) for w in (w_descr, w_lap, w_comm, w_orient))
    if weights[3] and (data.orient1 is None or data.orient2 is None):
        raise ValueError("w_orient > 0 needs data.orient1 and data.orient2 (jaxspectral.orientation_operators)")
    present = tuple(bool(w) for w in weights)
    dtype = jax.dtypes.canonicalize_dtype(data.A.dtype)  # float32 when x64 is off, whatever the input arrays
    out = _effective_weights_jit(data, jnp.asarray(weights, dtype), present=present)
    return {name: float(out[name]) for name in _WEIGHT_NAMES if name in out}  # in the order of the arguments


_WEIGHT_NAMES = ("w_descr", "w_lap", "w_comm", "w_orient")


def _scaled_weights(
    data: FmapData, weights: Array, present: tuple[bool, bool, bool, bool], xp: ModuleType = jnp
) -> dict[str, Array]:
    """Traceable core of :func:`effective_weights`: ``weights`` (4,) array (descr, lap, comm, orient), ``present``
    (static) which of them are non-zero; returns scalar arrays for the present terms (descr always). ``xp``:
    ``jax.numpy`` or ``numpy`` (NumPy engine of :func:`jaxspectral.match`)."""
    A, B = data.A, data.B
    k1, k2 = A.shape[0], B.shape[0]
    m = min(k1, k2)
    # floor of every size: weights / total <= 1, so the scaled weights stay finite (at most 1e300 / 1e30)
    tiny = 1e-300 if A.dtype == np.float64 else 1e-30

    def peff(F):
        g = F[1:].T @ F[1:]
        d = xp.sum(g**2)
        return xp.where(d > 0, xp.trace(g) ** 2 / xp.where(d > 0, d, 1.0), 1.0)

    p_eff = xp.maximum(0.5 * (peff(A) + peff(B)), 1e-12)

    def op_size(o1, o2):
        # k2 ||X||^2 + k1 ||Y||^2 - 2 tr X tr Y summed over the operators, written as a sum of non-negative terms
        # (trace-free parts and the difference of the mean diagonals a = tr X / k1, b = tr Y / k2): the direct form
        # cancels to ~1e-3 of its terms on near-commuting pairs, which float32 cannot resolve
        a = xp.trace(o1, axis1=1, axis2=2) / k1
        b = xp.trace(o2, axis1=1, axis2=2) / k2
        tr = (k2 * xp.sum((o1 - a[:, None, None] * xp.eye(k1, dtype=o1.dtype)[None]) ** 2)
              + k1 * xp.sum((o2 - b[:, None, None] * xp.eye(k2, dtype=o2.dtype)[None]) ** 2)
              + k1 * k2 * xp.sum((a - b) ** 2))
        return xp.maximum(tr * m / (k1 * k2) / p_eff, tiny)

    total = xp.sum(weights)
    sizes = {
        "w_descr": lambda: xp.maximum(m * xp.sum(A[1:] ** 2) / k1 / p_eff, tiny),
        "w_lap": lambda: xp.maximum(m * xp.sum(data.lap_mask) / (k1 * k2), tiny),
        "w_comm": lambda: op_size(data.ops1, data.ops2),
        "w_orient": lambda: op_size(data.orient1, data.orient2),
    }
    return {name: weights[i] / total / sizes[name]() for i, name in enumerate(_WEIGHT_NAMES)
            if present[i] or i == 0}


_effective_weights_jit = jax.jit(_scaled_weights, static_argnames=("present",))
