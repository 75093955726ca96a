"""Operator assembly: jaxspectral's cotangent stiffness and mass matrices against libigl and robust_laplacian.

Usage::

    python benchmarks/bench_operators.py           # cat-00 (7207 vertices) and two midpoint subdivisions
    python benchmarks/bench_operators.py --quick   # cat-00 only (icosphere(3) without ../shared), ~30 s

float64 throughout. Per mesh size it times, in one run:

* jaxspectral: ``laplacian(mesh, mass=...)`` for voronoi/lumped/fem, stiffness and voronoi mass alone, the
  gradient ``jit(grad(loss))`` of a scalar of all assembled values and the pure backward pass (the function
  returned by ``jax.vjp``, jitted); first calls (trace + compile) are reported apart from the steady state;
* the one-off host topology build ``Mesh(V, F)`` (validation, edges);
* libigl: ``cotmatrix`` + ``massmatrix(VORONOI)`` together and each alone;
* robust_laplacian: ``mesh_laplacian`` (intrinsic Delaunay, a different operator: a speed peer only).

Before timing it checks that ``C == -igl.cotmatrix`` and the voronoi mass equals libigl's to 1e-10 (relative to
the largest entry), so the comparison is of equal work. Results go to ``benchmarks/results/operators.json``
(``operators_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import igl  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import robust_laplacian  # noqa: E402
import trimesh  # noqa: E402
from _timing import Suite, ms, write_results  # noqa: E402
from _timing import markdown_table as _table  # noqa: E402

import jaxspectral as js  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHECK_RTOL = 1e-10


def shared_dir() -> Path | None:
    """``$JAXSPECTRAL_SHARED`` or ``../shared`` beside the checkout, if it holds ``data``."""
    env = os.environ.get("JAXSPECTRAL_SHARED")
    p = Path(env) if env else ROOT.parent / "shared"
    return p if (p / "data").is_dir() else None


def meshes(quick: bool) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, V float64, F int64) per size: cat-00 and its midpoint subdivisions (one size in quick mode)."""
    shared = shared_dir()
    path = shared / "data" / "pyfm" / "cat-00.off" if shared else None
    if path is None or not path.exists():
        if not quick:
            raise SystemExit("needs ../shared/data/pyfm/cat-00.off (or $JAXSPECTRAL_SHARED); try --quick")
        ico = js.shapes.icosphere(3)
        return [("icosphere(3)", np.asarray(ico.vertices, np.float64), np.asarray(ico.faces, np.int64))]
    t = trimesh.load(path, process=False, force="mesh")
    v, f = np.asarray(t.vertices, np.float64), np.asarray(t.faces, np.int64)
    out = [("cat-00", v, f)]
    for k in range(0 if quick else 2):
        v, f = trimesh.remesh.subdivide(v, f)
        v, f = np.ascontiguousarray(v, np.float64), np.ascontiguousarray(f, np.int64)
        out.append((f"cat-00 sub{k + 1}", v, f))
    return out


def check_against_igl(C: js.SymmetricSparse, M: js.SymmetricSparse, V: np.ndarray, F: np.ndarray) -> dict:
    """Max |ours - libigl| / max |libigl| for the stiffness (``C == -cotmatrix``) and the voronoi mass."""
    L = igl.cotmatrix(V, F)
    Mi = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI)
    dC = abs(C.to_scipy() + L).max() / abs(L).max()
    mi = Mi.diagonal()
    dM = np.abs(np.asarray(M.diag) - mi).max() / np.abs(mi).max()
    res = {"stiffness_rel_err": float(dC), "voronoi_mass_rel_err": float(dM)}
    if not (dC <= CHECK_RTOL and dM <= CHECK_RTOL):
        raise AssertionError(f"jaxspectral and libigl disagree beyond {CHECK_RTOL}: {res}")
    return res


def bench_size(label: str, V: np.ndarray, F: np.ndarray, repeat: int, min_time: float, rounds: int) -> dict:
    s = Suite(repeat=repeat, min_time=min_time, rounds=rounds)
    s.add_host("build_mesh", js.Mesh, V, F)
    mesh = js.Mesh(V, F)
    topo = mesh.topology
    v = mesh.vertices

    for mass in ("voronoi", "lumped", "fem"):
        s.add_jax(f"ours_{mass}", lambda m, mass=mass: js.laplacian(m, mass=mass), mesh)
    s.add_jax("ours_stiffness", lambda x: js.stiffness_matrix(x, topo), v)
    s.add_jax("ours_mass_voronoi", lambda x: js.mass_matrix(x, topo, kind="voronoi"), v)

    C, M = js.laplacian(mesh, mass="voronoi")
    check = check_against_igl(C, M, V, F)

    # gradient of a scalar of every assembled value, and the pure backward pass; the weights r are arguments,
    # not closed-over constants (XLA would constant-fold through them and compile for seconds)
    rng = np.random.default_rng(0)
    r = tuple(jnp.asarray(rng.standard_normal(k)) for k in (C.offdiag.size, C.diag.size, M.diag.size))

    def forward(x):
        return js.laplacian(mesh.replace(vertices=x), mass="voronoi")

    def loss(x, r):
        c, m = forward(x)
        return jnp.vdot(c.offdiag, r[0]) + jnp.vdot(c.diag, r[1]) + jnp.vdot(m.diag, r[2])

    s.add_jax("ours_grad", jax.jit(jax.grad(loss)), v, r)
    _, vjp_fn = jax.vjp(forward, v)
    ct = (js.SymmetricSparse(C.pattern, r[1], r[0]), js.SymmetricSparse(M.pattern, r[2], jnp.zeros_like(M.offdiag)))
    s.add_jax("ours_vjp_backward", jax.jit(lambda f, c: f(c)), vjp_fn, ct)

    s.add_host("igl_cot_mass", lambda: (igl.cotmatrix(V, F), igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI)))
    s.add_host("igl_cotmatrix", igl.cotmatrix, V, F)
    s.add_host("igl_massmatrix_voronoi", igl.massmatrix, V, F, igl.MASSMATRIX_TYPE_VORONOI)
    s.add_host("robust_laplacian", robust_laplacian.mesh_laplacian, V, F)
    t = s.run()

    med = {k: d["median_s"] for k, d in t.items()}
    ratios = {
        "ours_over_igl": med["ours_voronoi"] / med["igl_cot_mass"],
        "ours_over_igl_min": t["ours_voronoi"]["min_s"] / t["igl_cot_mass"]["min_s"],
        "ours_stiffness_over_igl_cotmatrix": med["ours_stiffness"] / med["igl_cotmatrix"],
        "ours_mass_over_igl_massmatrix": med["ours_mass_voronoi"] / med["igl_massmatrix_voronoi"],
        "ours_over_robust_laplacian": med["ours_voronoi"] / med["robust_laplacian"],
        "grad_over_forward": med["ours_grad"] / med["ours_voronoi"],
        "vjp_over_forward": med["ours_vjp_backward"] / med["ours_voronoi"],
    }
    return {
        "mesh": label,
        "n_vertices": int(V.shape[0]),
        "n_faces": int(F.shape[0]),
        "n_edges": int(topo.n_edges),
        "check": check,
        "timings": t,
        "ratios": ratios,
    }


def tables(results: list[dict]) -> str:
    """Three markdown tables: steady state (ms), ratios, one-off costs (ms) and the libigl check."""
    steady = [
        ("ours C+M vor", "ours_voronoi"), ("ours C+M lump", "ours_lumped"), ("ours C+M fem", "ours_fem"),
        ("ours C", "ours_stiffness"), ("ours M vor", "ours_mass_voronoi"), ("igl C+M", "igl_cot_mass"),
        ("igl C", "igl_cotmatrix"), ("igl M", "igl_massmatrix_voronoi"), ("robust_lap", "robust_laplacian"),
        ("ours grad", "ours_grad"), ("ours VJP", "ours_vjp_backward"),
    ]
    ratio = [
        ("ours/igl C+M", "ours_over_igl"), ("(of mins)", "ours_over_igl_min"),
        ("ours/igl C", "ours_stiffness_over_igl_cotmatrix"),
        ("ours/igl M", "ours_mass_over_igl_massmatrix"), ("ours/robust_lap", "ours_over_robust_laplacian"),
        ("grad/fwd", "grad_over_forward"), ("VJP/fwd", "vjp_over_forward"),
    ]
    first = [
        ("Mesh(V,F) build", "build_mesh", "median_s"), ("1st vor", "ours_voronoi", "first_s"),
        ("1st lump", "ours_lumped", "first_s"), ("1st fem", "ours_fem", "first_s"),
        ("1st grad", "ours_grad", "first_s"), ("1st VJP", "ours_vjp_backward", "first_s"),
    ]
    head = ["mesh", "V"]
    key = lambda r: [r["mesh"], str(r["n_vertices"])]
    t1 = _table(head + [n for n, _ in steady], [key(r) + [ms(r["timings"][k]["median_s"]) for _, k in steady]
                                                 for r in results])
    t2 = _table(head + [n for n, _ in ratio], [key(r) + [f"{r['ratios'][k]:.2f}" for _, k in ratio] for r in results])
    t3 = _table(
        head + [n for n, _, _ in first] + ["C vs -igl", "M vs igl"],
        [key(r) + [ms(r["timings"][k][s]) for _, k, s in first]
         + [f"{r['check']['stiffness_rel_err']:.1e}", f"{r['check']['voronoi_mass_rel_err']:.1e}"] for r in results],
    )
    return (f"Steady state, median (ms):\n\n{t1}\n\nRatios of medians:\n\n{t2}\n\n"
            f"One-off costs (ms; first call = trace + compile + one run) and max relative error vs libigl:\n\n{t3}")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one small mesh, few repeats (~30 s)")
    ap.add_argument("--results-dir", default=None, help="where to write the JSON (default benchmarks/results)")
    args = ap.parse_args(argv)
    repeat, min_time, rounds = (2, 0.1, 2) if args.quick else (3, 3.0, 3)

    t0 = time.perf_counter()
    # warm JAX up (backend start, first-dispatch costs) so first calls below measure compilation only
    jax.block_until_ready(js.laplacian(js.shapes.icosphere(1), mass="voronoi"))
    results = []
    for label, V, F in meshes(args.quick):
        print(f"{label}: {V.shape[0]} vertices, {F.shape[0]} faces ...", flush=True)
        results.append(bench_size(label, V, F, repeat, min_time, rounds))

    big = results[-1]
    acceptance = {
        "mesh": big["mesh"],
        "n_vertices": big["n_vertices"],
        "ours_over_igl_le_1": big["ratios"]["ours_over_igl"] <= 1.0,
        "grad_over_forward_le_3": big["ratios"]["grad_over_forward"] <= 3.0,
        "vjp_over_forward_le_3": big["ratios"]["vjp_over_forward"] <= 3.0,
    }
    print()
    print(tables(results))
    print(f"\nacceptance at {big['mesh']} ({big['n_vertices']} vertices): {acceptance}")
    payload = {
        "command": "python benchmarks/bench_operators.py" + (" --quick" if args.quick else ""),
        "quick": args.quick,
        "settings": {
            "repeat_per_round": repeat, "min_time_s": min_time, "rounds": rounds, "dtype": "float64",
            "check_rtol": CHECK_RTOL,
        },
        "results": results,
        "acceptance": acceptance,
        "total_wall_s": time.perf_counter() - t0,
    }
    path = write_results("operators_quick" if args.quick else "operators", payload, args.results_dir)
    print(f"wrote {path} ({payload['total_wall_s']:.0f} s)")
    return payload


if __name__ == "__main__":
    main()
