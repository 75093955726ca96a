"""The point-cloud Laplacian: ``point_cloud_laplacian`` against ``robust_laplacian.point_cloud_laplacian``,
its gradient against its forward pass.

Usage::

    python benchmarks/bench_pointcloud.py           # cat-00's 7207 vertices and its second midpoint subdivision's
    python benchmarks/bench_pointcloud.py --quick   # cat-00 only (icosphere(3) without ../shared), few repeats
    python benchmarks/bench_pointcloud.py --threads 1   # our host stage on one thread only

Threads: robust_laplacian is single-threaded C++ (no option). Ours runs its host soup (the kNN queries and the fan
blocks) on ``--threads`` threads (default ``jaxspectral._pointcloud.HOST_THREADS``, 2) and its jitted assembly on
XLA's CPU thread pool (all cores unless ``XLA_FLAGS="--xla_cpu_multi_thread_eigen=false
intra_op_parallelism_threads=1"``); the rest of the host work (mesh stage, flips) is single-threaded NumPy. With
``--threads`` other than 1 the run also times ``ours_total_1thread`` (the host soup on one thread) in the same
rounds. The JSON records the thread counts and ``XLA_FLAGS`` / ``OPENBLAS_NUM_THREADS``.

float64, 30 neighbours, ``mollify_factor=1e-5`` (robust_laplacian's defaults). Per cloud it times, interleaved in
one run:

* ``robust_laplacian``: ``point_cloud_laplacian(P, n_neighbors=30)`` (C++: kNN, normals, local triangulations,
  the robust Laplacian of their union);
* ``ours_total``: ``point_cloud_laplacian(P)`` from the points (the headline: kNN, fans, flips, matrices);
* ``ours_total_1thread``: the same with the host soup on one thread (``HOST_THREADS = 1``);
* ``ours_soup``: the host kNN and local Delaunay fans alone (:func:`jaxspectral.point_cloud_triangles`);
* ``ours_flips``: the host mesh stage alone (:func:`jaxspectral.point_cloud_triangulation` with the soup given:
  tufted cover and intrinsic flips);
* ``ours_replay``: the JAX part alone (stiffness and mass from the points with the triangulation given, jitted);
* ``ours_grad``: ``jit(grad(loss))`` of ``loss(P) = <C.offdiag, r1> + <C.diag, r2> + <M.diag, r3>`` for the fixed
  triangulation (replay forward + backward), and ``ours_vjp_backward``: the backward pass alone (``jax.vjp``'s).

It records (not asserts) how the two operators compare: total mass, number of non-zeros, and the relative
difference of their first eigenvalues. Results go to ``benchmarks/results/pointcloud.json``
(``pointcloud_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import bench_operators  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import robust_laplacian  # noqa: E402
import scipy.sparse.linalg  # noqa: E402
from _timing import Suite, ms, write_results  # noqa: E402
from _timing import markdown_table as _table  # noqa: E402

import jaxspectral as js  # noqa: E402
from jaxspectral import _pointcloud  # noqa: E402

FACTOR = 1e-5
K = 30


@contextlib.contextmanager
def host_threads(n: int):
    """Run our host soup (kNN queries, fan blocks) on ``n`` threads inside the block."""
    old = _pointcloud.HOST_THREADS
    _pointcloud.HOST_THREADS = n
    try:
        yield
    finally:
        _pointcloud.HOST_THREADS = old


def total_one_thread(p: np.ndarray):
    with host_threads(1):
        return js.point_cloud_laplacian(p, K, FACTOR)


def clouds(quick: bool) -> list[tuple[str, np.ndarray]]:
    """(label, P float64): the vertices of cat-00 and of its second midpoint subdivision (cat-00 only in quick
    mode), from ``bench_operators.meshes`` (the meshes of ``bench_robust.py``)."""
    return [(label, V) for label, V, _ in bench_operators.meshes(quick) if label != "cat-00 sub1"]


def compare(C: js.SymmetricSparse, M: js.SymmetricSparse, L, Mr, n_eig: int) -> dict:
    """How our operator and robust_laplacian's compare (they differ by design: normals, local triangulation)."""
    m_ours, m_ref = float(M.diag.sum()), float(Mr.diagonal().sum())
    w = np.sort(scipy.sparse.linalg.eigsh(C.to_scipy().tocsc(), n_eig, M.to_scipy().tocsc(), sigma=-0.01)[0])
    w_ref = np.sort(scipy.sparse.linalg.eigsh(L.tocsc(), n_eig, Mr.tocsc(), sigma=-0.01)[0])
    return {"total_mass_rel_diff": abs(m_ours - m_ref) / m_ref, "nnz_ours": int(C.to_scipy().nnz),
            "nnz_robust_laplacian": int(L.nnz),
            "eig_rel_diff_mean": float(np.mean(np.abs(w[1:] - w_ref[1:]) / w_ref[1:])), "n_eig": n_eig}


def bench_size(label: str, P: np.ndarray, repeat: int, min_time: float, rounds: int, threads: int) -> dict:
    s = Suite(repeat=repeat, min_time=min_time, rounds=rounds)
    L, Mr = robust_laplacian.point_cloud_laplacian(P, mollify_factor=FACTOR, n_neighbors=K)
    soup = js.point_cloud_triangles(P, K)
    tri = js.point_cloud_triangulation(P, K, FACTOR, triangles=soup)
    C, M = js.point_cloud_laplacian(P, K, FACTOR, triangulation=tri)
    cmp = compare(C, M, L, Mr, 10)
    x = jnp.asarray(P)

    def forward(p):
        return js.point_cloud_laplacian(p, triangulation=tri)

    rng = np.random.default_rng(0)
    r = tuple(jnp.asarray(rng.standard_normal(k)) for k in (C.offdiag.size, C.diag.size, M.diag.size))

    def loss(p, r):
        c, m = forward(p)
        return jnp.vdot(c.offdiag, r[0]) + jnp.vdot(c.diag, r[1]) + jnp.vdot(m.diag, r[2])

    s.add_host("robust_laplacian", robust_laplacian.point_cloud_laplacian, P, FACTOR, K)
    s.add_jax("ours_total", lambda p: js.point_cloud_laplacian(p, K, FACTOR), P)
    if threads != 1:
        s.add_jax("ours_total_1thread", total_one_thread, P)
    s.add_host("ours_soup", js.point_cloud_triangles, P, K)
    s.add_host("ours_flips", js.point_cloud_triangulation, P, K, FACTOR, soup)
    s.add_jax("ours_replay", jax.jit(forward), x)
    s.add_jax("ours_grad", jax.jit(jax.grad(loss)), x, r)
    _, vjp_fn = jax.vjp(forward, x)
    ct = (js.SymmetricSparse(C.pattern, r[1], r[0]), js.SymmetricSparse(M.pattern, r[2], jnp.zeros_like(M.offdiag)))
    s.add_jax("ours_vjp_backward", jax.jit(lambda f, c: f(c)), vjp_fn, ct)
    t = s.run()

    med = {k: d["median_s"] for k, d in t.items()}
    ratios = {
        "total_over_robust_laplacian": med["ours_total"] / med["robust_laplacian"],
        "total_over_robust_laplacian_min": t["ours_total"]["min_s"] / t["robust_laplacian"]["min_s"],
        "total_1thread_over_robust_laplacian": med.get("ours_total_1thread", med["ours_total"])
        / med["robust_laplacian"],
        "soup_over_robust_laplacian": med["ours_soup"] / med["robust_laplacian"],
        "flips_over_robust_laplacian": med["ours_flips"] / med["robust_laplacian"],
        "grad_over_total": med["ours_grad"] / med["ours_total"],
        "grad_over_replay": med["ours_grad"] / med["ours_replay"],
        "vjp_over_replay": med["ours_vjp_backward"] / med["ours_replay"],
    }
    return {
        "cloud": label,
        "n_points": int(P.shape[0]),
        "n_triangles": int(soup.shape[0]),
        "n_flips": tri.n_flips,
        "n_distinct_triangles": int(tri.intrinsic.faces.shape[0] // 2),
        "compare": cmp,
        "timings": t,
        "ratios": ratios,
    }


def tables(results: list[dict]) -> str:
    steady = [("robust_lap", "robust_laplacian"), ("ours total", "ours_total"), ("1 thread", "ours_total_1thread"),
              ("ours soup", "ours_soup"),
              ("ours flips", "ours_flips"), ("ours replay", "ours_replay"), ("ours grad", "ours_grad"),
              ("ours VJP", "ours_vjp_backward")]
    ratio = [("total/robust_lap", "total_over_robust_laplacian"), ("(of mins)", "total_over_robust_laplacian_min"),
             ("1 thread/robust_lap", "total_1thread_over_robust_laplacian"),
             ("soup/robust_lap", "soup_over_robust_laplacian"), ("flips/robust_lap", "flips_over_robust_laplacian"),
             ("grad/total", "grad_over_total"), ("grad/replay", "grad_over_replay"), ("VJP/replay", "vjp_over_replay")]
    first = [("1st total", "ours_total"), ("1st replay", "ours_replay"), ("1st grad", "ours_grad"),
             ("1st VJP", "ours_vjp_backward")]
    head = ["cloud", "points", "triangles", "flips"]
    key = lambda r: [r["cloud"], str(r["n_points"]), str(r["n_triangles"]), str(r["n_flips"])]  # noqa: E731
    steady = [(n, k) for n, k in steady if all(k in r["timings"] for r in results)]
    t1 = _table(head + [n for n, _ in steady], [key(r) + [ms(r["timings"][k]["median_s"]) for _, k in steady]
                                                 for r in results])
    t2 = _table(head + [n for n, _ in ratio], [key(r) + [f"{r['ratios'][k]:.2f}" for _, k in ratio] for r in results])
    t3 = _table(head + [n for n, _ in first] + ["mass vs RL", "eig vs RL"],
                [key(r) + [ms(r["timings"][k]["first_s"]) for _, k in first]
                 + [f"{r['compare']['total_mass_rel_diff']:.1e}", f"{r['compare']['eig_rel_diff_mean']:.1e}"]
                 for r in results])
    return (f"Steady state, median (ms):\n\n{t1}\n\nRatios of medians:\n\n{t2}\n\n"
            f"One-off costs (ms; first call = trace + compile + one run) and relative differences from "
            f"robust_laplacian (total mass; mean over the first 9 non-zero eigenvalues):\n\n{t3}")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one small cloud, few repeats")
    ap.add_argument("--results-dir", default=None, help="where to write the JSON (default benchmarks/results)")
    ap.add_argument("--threads", type=int, default=_pointcloud.HOST_THREADS,
                    help="host threads of our soup (kNN, fans); robust_laplacian is single-threaded")
    args = ap.parse_args(argv)
    if args.threads < 1:
        ap.error("--threads must be >= 1")
    threads_info = {"ours_host_soup_threads": args.threads, "robust_laplacian_threads": 1,
                    "XLA_FLAGS": os.environ.get("XLA_FLAGS"),
                    "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")}
    print(f"threads: ours host soup {args.threads} (kNN, fans), rest of our host stage 1, jitted assembly XLA "
          f"(XLA_FLAGS={threads_info['XLA_FLAGS']!r}); robust_laplacian 1; "
          f"OPENBLAS_NUM_THREADS={threads_info['OPENBLAS_NUM_THREADS']!r}", flush=True)
    repeat, min_time, rounds = (2, 0.1, 2) if args.quick else (3, 2.0, 2)

    t0 = time.perf_counter()
    jax.block_until_ready(js.point_cloud_laplacian(np.asarray(js.shapes.icosphere(2).vertices), 10))  # start-up
    results = []
    with host_threads(args.threads):
        for label, P in clouds(args.quick):
            print(f"{label}: {P.shape[0]} points ...", flush=True)
            results.append(bench_size(label, P, repeat, min_time, rounds, args.threads))
    payload = {"quick": args.quick, "n_neighbors": K, "mollify_factor": FACTOR, "threads": threads_info,
               "wall_s": time.perf_counter() - t0, "results": results}
    path = write_results("pointcloud_quick" if args.quick else "pointcloud", payload, args.results_dir)
    print(tables(results))
    print(f"\nthreads: ours host soup {args.threads}, robust_laplacian 1")
    print(f"\nwrote {path} ({payload['wall_s']:.0f} s)")
    return payload


if __name__ == "__main__":
    main()
