"""The robust (tufted intrinsic-Delaunay) Laplacian: jaxspectral's ``laplacian(kind="robust")`` against
``robust_laplacian.mesh_laplacian``, its gradient against its forward pass.

Usage::

    python benchmarks/bench_robust.py           # cat-00 (7207 vertices) and its second midpoint subdivision
    python benchmarks/bench_robust.py --quick   # cat-00 only (icosphere(3) without ../shared), few repeats

float64, ``mollify_factor=1e-5`` (robust_laplacian's default). Per mesh size it times, interleaved in one run:

* ``robust_laplacian``: ``mesh_laplacian(V, F)`` (C++: mesh build, mollification, cover, flips, matrices);
* ``ours_total``: ``laplacian(mesh, kind="robust")`` with the flip cache emptied first, so the host flips are
  included (the headline: the issue's "robust stiffness, flips included");
* ``ours_flips``: the host part alone (:func:`jaxspectral.intrinsic_triangulation`, cache emptied);
* ``ours_replay``: the JAX part alone (stiffness and mass from the positions with the flips given, jitted);
* ``ours_grad``: ``jit(grad(loss))`` of ``loss(v) = <C.offdiag, r1> + <C.diag, r2> + <M.diag, r3>`` with the
  flips fixed (replay forward + backward), and ``ours_vjp_backward``: the backward pass alone (``jax.vjp``'s);
* ``igl_idt`` / ``ours_idt``: libigl's ``intrinsic_delaunay_cotmatrix`` and ``laplacian(kind="intrinsic_delaunay")``
  (flips included).

Before timing it checks the stiffness against robust_laplacian's (rtol 1e-10 plus 1e-6 of the largest weight) and
the masses. ``Mesh(V, F)`` (validation and topology, one-off, shared by every Laplacian kind) is timed apart.
Results go to ``benchmarks/results/robust.json`` (``robust_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import bench_operators  # noqa: E402
import igl  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import robust_laplacian  # noqa: E402
from _timing import Suite, ms, write_results  # noqa: E402
from _timing import markdown_table as _table  # noqa: E402

import jaxspectral as js  # noqa: E402
from jaxspectral._robust import _CACHE  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FACTOR = 1e-5


def meshes(quick: bool) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, V float64, F int64): cat-00 and its second midpoint subdivision (cat-00 only in quick mode), from
    ``bench_operators.meshes`` (the same meshes, the same data lookup)."""
    return [m for m in bench_operators.meshes(quick) if m[0] != "cat-00 sub1"]


def check(C: js.SymmetricSparse, M: js.SymmetricSparse, L, Mr) -> dict:
    """Stiffness and mass against robust_laplacian's: max excess over rtol 1e-10, relative to max |L|."""
    scale = abs(L).max()
    excess = (abs(C.to_scipy() - L) - 1e-10 * abs(L)).max() / scale
    dm = np.abs(np.asarray(M.diag) - Mr.diagonal()).max() / Mr.diagonal().max()
    res = {"stiffness_excess_rel": float(excess), "stiffness_rel_err": float(abs(C.to_scipy() - L).max() / scale),
           "mass_rel_err": float(dm), "total_mass_rel_err": float(abs(M.diag.sum() - Mr.diagonal().sum())
                                                                    / Mr.diagonal().sum())}
    if not (excess <= 1e-6 and dm <= 1e-10):
        raise AssertionError(f"jaxspectral and robust_laplacian disagree: {res}")
    return res


def bench_size(label: str, V: np.ndarray, F: np.ndarray, repeat: int, min_time: float, rounds: int) -> dict:
    s = Suite(repeat=repeat, min_time=min_time, rounds=rounds)
    s.add_host("build_mesh", js.Mesh, V, F)
    mesh = js.Mesh(V, F)
    v = mesh.vertices

    L, Mr = robust_laplacian.mesh_laplacian(V, F, mollify_factor=FACTOR)
    C, M = js.laplacian(mesh, kind="robust", mollify_factor=FACTOR)
    chk = check(C, M, L, Mr)
    tri = js.intrinsic_triangulation(mesh, mollify_factor=FACTOR)

    def total(m):
        _CACHE.clear()
        return js.laplacian(m, kind="robust", mollify_factor=FACTOR)

    def flips(m):
        _CACHE.clear()
        return js.intrinsic_triangulation(m, mollify_factor=FACTOR)

    def idt(m):
        _CACHE.clear()
        return js.laplacian(m, kind="intrinsic_delaunay")

    def forward(x):
        return js.laplacian(mesh.replace(vertices=x), kind="robust", mollify_factor=FACTOR, triangulation=tri)

    rng = np.random.default_rng(0)
    r = tuple(jnp.asarray(rng.standard_normal(k)) for k in (C.offdiag.size, C.diag.size, M.diag.size))

    def loss(x, r):
        c, m = forward(x)
        return jnp.vdot(c.offdiag, r[0]) + jnp.vdot(c.diag, r[1]) + jnp.vdot(m.diag, r[2])

    s.add_host("robust_laplacian", robust_laplacian.mesh_laplacian, V, F, FACTOR)
    s.add_jax("ours_total", total, mesh)
    s.add_host("ours_flips", flips, mesh)
    s.add_jax("ours_replay", jax.jit(forward), v)
    s.add_jax("ours_grad", jax.jit(jax.grad(loss)), v, r)
    _, vjp_fn = jax.vjp(forward, v)
    ct = (js.SymmetricSparse(C.pattern, r[1], r[0]), js.SymmetricSparse(M.pattern, r[2], jnp.zeros_like(M.offdiag)))
    s.add_jax("ours_vjp_backward", jax.jit(lambda f, c: f(c)), vjp_fn, ct)
    s.add_host("igl_idt", igl.intrinsic_delaunay_cotmatrix, V, F)
    s.add_jax("ours_idt", idt, mesh)
    t = s.run()

    med = {k: d["median_s"] for k, d in t.items()}
    ratios = {
        "total_over_robust_laplacian": med["ours_total"] / med["robust_laplacian"],
        "total_over_robust_laplacian_min": t["ours_total"]["min_s"] / t["robust_laplacian"]["min_s"],
        "flips_over_robust_laplacian": med["ours_flips"] / med["robust_laplacian"],
        "grad_over_total": med["ours_grad"] / med["ours_total"],
        "grad_over_replay": med["ours_grad"] / med["ours_replay"],
        "vjp_over_replay": med["ours_vjp_backward"] / med["ours_replay"],
        "idt_over_igl": med["ours_idt"] / med["igl_idt"],
    }
    return {
        "mesh": label,
        "n_vertices": int(V.shape[0]),
        "n_faces": int(F.shape[0]),
        "n_flips": tri.n_flips,
        "flip_rounds": len(tri.rounds),
        "check": chk,
        "timings": t,
        "ratios": ratios,
    }


def tables(results: list[dict]) -> str:
    steady = [
        ("robust_lap", "robust_laplacian"), ("ours total", "ours_total"), ("ours flips", "ours_flips"),
        ("ours replay", "ours_replay"), ("ours grad", "ours_grad"), ("ours VJP", "ours_vjp_backward"),
        ("igl IDT", "igl_idt"), ("ours IDT", "ours_idt"),
    ]
    ratio = [
        ("total/robust_lap", "total_over_robust_laplacian"), ("(of mins)", "total_over_robust_laplacian_min"),
        ("flips/robust_lap", "flips_over_robust_laplacian"), ("grad/total", "grad_over_total"),
        ("grad/replay", "grad_over_replay"), ("VJP/replay", "vjp_over_replay"), ("IDT ours/igl", "idt_over_igl"),
    ]
    first = [("Mesh(V,F) build", "build_mesh", "median_s"), ("1st total", "ours_total", "first_s"),
             ("1st replay", "ours_replay", "first_s"), ("1st grad", "ours_grad", "first_s"),
             ("1st VJP", "ours_vjp_backward", "first_s")]
    head = ["mesh", "V", "flips (rounds)"]
    key = lambda r: [r["mesh"], str(r["n_vertices"]), f"{r['n_flips']} ({r['flip_rounds']})"]
    t1 = _table(head + [n for n, _ in steady], [key(r) + [ms(r["timings"][k]["median_s"]) for _, k in steady]
                                                 for r in results])
    t2 = _table(head + [n for n, _ in ratio], [key(r) + [f"{r['ratios'][k]:.2f}" for _, k in ratio] for r in results])
    t3 = _table(
        head + [n for n, _, _ in first] + ["C vs RL", "M vs RL"],
        [key(r) + [ms(r["timings"][k][s]) for _, k, s in first]
         + [f"{r['check']['stiffness_rel_err']:.1e}", f"{r['check']['mass_rel_err']:.1e}"] for r in results],
    )
    return (f"Steady state, median (ms):\n\n{t1}\n\nRatios of medians:\n\n{t2}\n\n"
            f"One-off costs (ms; first call = trace + compile + one run) and max relative error vs "
            f"robust_laplacian:\n\n{t3}")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one small mesh, few repeats")
    ap.add_argument("--results-dir", default=None, help="where to write the JSON (default benchmarks/results)")
    args = ap.parse_args(argv)
    repeat, min_time, rounds = (2, 0.1, 2) if args.quick else (3, 2.0, 2)

    t0 = time.perf_counter()
    jax.block_until_ready(js.laplacian(js.shapes.icosphere(1), kind="robust"))  # backend start-up
    results = []
    for label, V, F in meshes(args.quick):
        print(f"{label}: {V.shape[0]} vertices, {F.shape[0]} faces ...", flush=True)
        results.append(bench_size(label, V, F, repeat, min_time, rounds))
    payload = {"quick": args.quick, "mollify_factor": FACTOR, "wall_s": time.perf_counter() - t0,
               "results": results}
    path = write_results("robust_quick" if args.quick else "robust", payload, args.results_dir)
    print(tables(results))
    print(f"\nwrote {path} ({payload['wall_s']:.0f} s)")
    return payload


if __name__ == "__main__":
    main()
