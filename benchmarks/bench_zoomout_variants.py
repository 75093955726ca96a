"""ZoomOut variants on cat -> lion: does the error still grow from k = 50 to k = 100?

An exploration script (not a peer comparison): starting from ``js.match``'s fitted 35 x 35 map (defaults, first 5
landmarks), it runs ZoomOut 35 -> 100 (mesh 2 oversampled 1.2x, step 1) in NumPy with modified nearest-neighbour
embeddings and reports the error x1000 (mean geodesic distance on the cat / sqrt(area), our heat geodesics) at
k = 50 and k = 100. Variants (``--variants``, any of):

* ``base``: plain oversampled ZoomOut, what ``js.zoomout(..., oversample=1.2)`` computes;
* ``descr:A``: the (unit-rms) WKS descriptors of ``match`` appended to both embeddings at weight ``A`` times the rms
  norm of the 60-column embedding;
* ``descr_scaled:A``: the same with the weight rescaled to the current embedding's rms norm at every k;
* ``spectral_weight:P``: spectral coordinates weighted by ``(lambda2_j + lambda2_1)^-P``;
* ``adjoint:B``: an extra block ``B Phi1`` against ``B Phi2 C`` (the adjoint map's embedding);
* ``pin``: landmark vertices forced to their landmark after every conversion;
* ``sinkhorn:T`` / ``sinkhorn_hard:T``: the nearest-neighbour step replaced by a Sinkhorn-balanced transport plan on
  each query's 16 nearest points (Pai et al. 2021, "Fast Sinkhorn filters"), kernel ``exp(-d^2 / eps)`` with
  ``eps = T`` times the mean squared nearest-neighbour distance, marginals the two meshes' (normalised) lumped
  masses, 20 Sinkhorn iterations; ``sinkhorn`` builds the next map from the soft plan, ``sinkhorn_hard`` from its
  row-wise argmax. The error is always that of the row-wise argmax;
* ``lapreg:A`` / ``lapreg_abs:A``: every projected map damped by Laplacian commutativity (as in Ren et al. 2021's
  discrete solver): ``C_ij <- C_ij / (1 + A d_ij)``, the closed-form minimiser of ``||C - C_proj||^2 + A sum d_ij
  C_ij^2``, with ``d_ij = ((lambda2_i - lambda1_j) / (lambda2_i + lambda1_j))^2`` (``lapreg``, relative) or
  ``(lambda2_i - lambda1_j)^2 / lambda1_k^2`` (``lapreg_abs``, k the current size);
* ``ortho``: every projected map replaced by its closest semi-orthogonal matrix (``U V^T`` of its SVD: ICP's
  Procrustes step inside ZoomOut);
* ``tail:P`` / ``tail35:P``: spectral coordinates above mesh 2's index ``k2(50)`` / ``k2(35)`` low-passed by
  ``(lambda2_r / lambda2_j)^P`` (``tail35:1`` is ``match``'s default, :func:`jaxspectral.zoomout_lowpass_weights`);
  ``tail50_descr:P``: ``tail:P`` plus ``descr:0.3``.

``--k-end K`` runs ZoomOut to K (default 100); ``--trajectory`` reports the error every 10 sizes.

Command: ``python benchmarks/bench_zoomout_variants.py`` (results in ``benchmarks/results/zoomout_variants.json``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _timing import write_results  # noqa: E402
from bench_match import load_cat_lion  # noqa: E402

import jaxspectral as js  # noqa: E402
from jaxspectral._conversions import _host_nearest_neighbors  # noqa: E402

DEFAULT = ["base", "descr:0.3", "descr:0.5", "descr:1", "descr_scaled:0.5", "descr_scaled:1", "descr_scaled:2",
           "spectral_weight:0.25", "spectral_weight:-0.25", "adjoint:0.5", "pin", "sinkhorn:0.03", "sinkhorn:0.1",
           "sinkhorn:0.3", "sinkhorn:1", "sinkhorn_hard:1", "lapreg:0.3", "lapreg:1", "lapreg:3", "lapreg:10",
           "lapreg_abs:1", "lapreg_abs:10", "lapreg_abs:100", "ortho"]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=DEFAULT)
    ap.add_argument("--oversample", type=float, default=1.2)
    ap.add_argument("--results-dir", default=None)
    ap.add_argument("--k-end", type=int, default=100)
    ap.add_argument("--trajectory", action="store_true", help="report the error every 10 sizes")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    _, lm, gt, cat, lion = load_cat_lion("bench_zoomout_variants")
    uniq, inv = np.unique(gt, return_inverse=True)
    D = js.geodesic_distances(cat, uniq)
    scale = 1000.0 / np.sqrt(float(cat.total_area))

    def err(p):
        return float(np.mean(D[inv, np.asarray(p)]) * scale)

    o = args.oversample
    k_end = args.k_end
    # (ZoomOut's refinement is only run for the spectrum it needs beyond k_descr = 128 eigenpairs)
    r = js.match(cat, lion, landmarks=lm, refine="zoomout" if js.zoomout_k2(k_end, o) > 128 else None,
                 k_final=k_end, oversample=o)
    C0, U1, U2 = np.asarray(r.fmap_fit), np.asarray(r.evecs1), np.asarray(r.evecs2)
    ev2 = np.asarray(r.evals2)
    ev1 = np.asarray(r.evals1)
    d1, d2 = np.asarray(r.descr1), np.asarray(r.descr2)
    m2 = np.asarray(js.laplacian(lion.replace(vertices=lion.vertices / jnp.sqrt(lion.total_area)))[1].diag)
    d1 = d1 / np.sqrt(np.mean(np.sum(d1**2, 1)))
    d2 = d2 / np.sqrt(np.mean(np.sum(d2**2, 1)))
    emb_norm = np.sqrt(np.mean(np.sum(U2[:, :60] ** 2, 1)))

    def k2of(k):
        return js.zoomout_k2(k, o)

    m1 = np.asarray(js.laplacian(cat.replace(vertices=cat.vertices / jnp.sqrt(cat.total_area)))[1].diag)
    a_marg, b_marg = m2 / m2.sum(), m1 / m1.sum()

    def sinkhorn(points, queries, t, n_nbr=16, n_iter=20):
        """Row-wise argmax, neighbour indices (n2, K) and row-normalised plan (n2, K)."""
        p_sq = np.einsum("ij,ij->i", points, points)
        idx = np.empty((queries.shape[0], n_nbr), np.int64)
        d2 = np.empty((queries.shape[0], n_nbr))
        for s0 in range(0, queries.shape[0], 512):
            q = queries[s0:s0 + 512]
            sc = p_sq[None, :] - 2.0 * q @ points.T + np.einsum("ij,ij->i", q, q)[:, None]
            part = np.argpartition(sc, n_nbr, axis=1)[:, :n_nbr]
            vals = np.take_along_axis(sc, part, 1)
            o = np.argsort(vals, 1)
            idx[s0:s0 + 512] = np.take_along_axis(part, o, 1)
            d2[s0:s0 + 512] = np.maximum(np.take_along_axis(vals, o, 1), 0.0)
        eps = t * max(float(np.mean(d2[:, 0])), 1e-30)
        kern = np.exp(-(d2 - d2[:, :1]) / eps)
        v = np.ones(points.shape[0])
        for _ in range(n_iter):
            u = a_marg / np.sum(kern * v[idx], 1)
            col = np.bincount(idx.ravel(), (kern * u[:, None]).ravel(), minlength=points.shape[0])
            v = np.where(col > 0, b_marg / np.where(col > 0, col, 1.0), 0.0)
        plan = kern * v[idx]
        plan /= plan.sum(1, keepdims=True)
        return idx[np.arange(len(idx)), np.argmax(plan, 1)], idx, plan

    def zoomout(descr=0.0, descr_scaled=False, power=0.0, adjoint=0.0, pin=False, sink=0.0, sink_soft=True, lapreg=0.0,
                lap_abs=False, ortho=False, tail=0.0, tail_k=50):
        C, out = C0.copy(), {}
        for k in range(C0.shape[1], k_end + 1):
            kk2 = k2of(k)
            Ck = np.zeros((kk2, k))
            Ck[: min(kk2, C.shape[0]), : min(k, C.shape[1])] = C[:kk2, :k]
            wt = (ev2[:kk2] + ev2[1]) ** (-power)
            if tail:  # low-pass beyond mesh 2's eigenvalue of index k2(tail_k)
                wt = wt * np.minimum(1.0, ev2[k2of(tail_k)] / np.maximum(ev2[:kk2], 1e-300)) ** tail
            P, Q = [U1[:, :k] @ Ck.T * wt], [U2[:, :kk2] * wt]
            if adjoint:
                P.append(adjoint * U1[:, :k])
                Q.append(adjoint * U2[:, :kk2] @ Ck)
            if descr:
                a = descr * (np.sqrt(np.mean(np.sum(U2[:, :kk2] ** 2, 1))) if descr_scaled else emb_norm)
                P.append(a * d1)
                Q.append(a * d2)
            if sink:
                p, nidx, plan = sinkhorn(np.hstack(P), np.hstack(Q), sink)
            else:
                p = _host_nearest_neighbors(np.hstack(P).astype(np.float32), np.hstack(Q).astype(np.float32), 512)
            if pin:
                p[lm[:, 1]] = lm[:, 0]
            if k in (50, k_end) or (args.trajectory and k % 10 == 0):
                out[str(k)] = err(p)
            if k < k_end and sink and sink_soft:
                pulled = np.einsum("ij,ijk->ik", plan, U1[nidx, : k + 1])
                C = U2[:, : k2of(k + 1)].T @ (m2[:, None] * pulled)
            elif k < k_end:
                C = U2[:, : k2of(k + 1)].T @ (m2[:, None] * U1[p, : k + 1])
            if k < k_end and lapreg:
                l1, l2 = ev1[: k + 1][None, :], ev2[: k2of(k + 1)][:, None]
                dij = (l2 - l1) ** 2 / (ev1[k] ** 2 if lap_abs else (l2 + l1 + ev1[1]) ** 2)
                C = C / (1.0 + lapreg * dij)
            if k < k_end and ortho:
                u, _, vt = np.linalg.svd(C, full_matrices=False)
                C = u @ vt
        return out

    rows = {"fitted": {"fit": err(r.p2p_fit)}}
    for v in args.variants:
        name, _, val = v.partition(":")
        x = float(val) if val else 0.0
        kw = {"base": {}, "descr": {"descr": x}, "descr_scaled": {"descr": x, "descr_scaled": True},
              "spectral_weight": {"power": x}, "adjoint": {"adjoint": x}, "pin": {"pin": True},
              "sinkhorn": {"sink": x}, "sinkhorn_hard": {"sink": x, "sink_soft": False},
              "lapreg": {"lapreg": x}, "lapreg_abs": {"lapreg": x, "lap_abs": True},
              "ortho": {"ortho": True}, "tail": {"tail": x},
              "tail35": {"tail": x, "tail_k": 35}, "tail50_descr": {"tail": x, "descr": 0.3}}.get(name)
        if kw is None:
            sys.exit(f"unknown variant {v!r}")
        t0 = time.perf_counter()
        rows[v] = zoomout(**kw)
        print(f"{v:24s} " + "  ".join(f"k = {key}: {val:6.2f}" for key, val in rows[v].items())
              + f"   ({time.perf_counter() - t0:.1f} s)", flush=True)
    payload = {"benchmark": "zoomout_variants", "command": " ".join(sys.argv), "oversample": o,
               "errors_x1000": rows, "total_wall_s": time.perf_counter() - t_start}
    path = write_results("zoomout_variants", payload, args.results_dir)
    print(f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
