"""Isospectralisation round_cuber -> round_cuber_out (k = 20): ours vs the paper's dense-eigh baseline, warm vs cold
LOBPCG, and batched-spectrum throughput.

Usage::

    python benchmarks/bench_optimize.py            # 1k and 4k (baseline too), 16k ours only; 100 steps
    python benchmarks/bench_optimize.py --quick    # 1k only, 10 steps (built-in shapes without ../shared)
    python benchmarks/bench_optimize.py --health   # mesh health: plain Adam, Adam + stronger regularisers (and
                                                   # flip rejection), large steps (and lambda continuation),
                                                   # shift-invert, 1k / 4k / 16k (--quick: 1k, 10 steps)
    python benchmarks/bench_optimize.py --health --levels 1,2 --variants "preset,reject"   # a subset

float64. The baseline is the way of Cosmo et al.: the Laplacian as a dense matrix, full ``jnp.linalg.eigh`` of
``M^{-1/2} C M^{-1/2}`` differentiated by autodiff, with the same objective, regularisers, Adam and steps
(``isospectralize(..., spectrum_fn=dense)``). Meshes at 4k / 16k are ``trimesh.remesh.subdivide`` once / twice
of source and target (same connectivity); their targets are the subdivided target's lumped-mass spectrum. Reports
time per step (median of the steps after the first; compile apart), the final mean relative error of the first
20 non-zero eigenvalues (re-solved with shift-invert at the end), flipped / degenerate faces, warm vs cold LOBPCG
(iterations, time per step), and meshes per second of ``batch_spectrum`` (vmap) vs a Python loop.
Every run also reports the mesh health along the way (``history.mesh_quality``: minimum triangle quality and
flipped faces at every evaluated step, ``min_quality_hist`` / ``n_flipped_hist``). ``--health`` runs only the
comparison of :data:`HEALTH_VARIANTS` with shift-invert.
Results: ``benchmarks/results/optimize.json`` (``optimize_quick.json`` with ``--quick``, ``optimize_health.json``
with ``--health``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from _timing import Suite, ms, write_results  # noqa: E402
from bench_operators import shared_dir  # noqa: E402

import jaxspectral as js  # noqa: E402
from jaxspectral import _batch as jb  # noqa: E402
from jaxspectral import _optimize as jo  # noqa: E402

K = 20
EXTRA: dict = {}  # extra isospectralize options from the command line (--reject-flips)


def _geometric_lambda(start: float, end: float, levels: int, every: int):
    """Lambda continuation: ``levels`` values from ``start`` down to ``end`` (geometric), each for ``every`` steps
    (a step function: one factorisation per value)."""
    return lambda i: start * (end / start) ** (min(i // every, levels - 1) / (levels - 1))


#: --health: label -> isospectralize options. ``optimizer``: ``"adam"`` (optax.adam at the preset's learning rate,
#: 0.04 mean edge lengths) or a callable ``lr0 -> optax transformation`` of that learning rate ``lr0``
HEALTH_VARIANTS: dict[str, dict] = {
    "adam (preset)": {},
    "adam + quality barrier": {"quality_fraction": 0.8, "weights": jo.IsoWeights(quality=1.0)},
    "adam + quality barrier + reject flips": {"quality_fraction": 0.8, "weights": jo.IsoWeights(quality=1.0),
                                              "reject_flips": True},
    "adam + quality barrier 1.0 + reject flips": {"quality_fraction": 1.0, "weights": jo.IsoWeights(quality=1.0),
                                                  "reject_flips": True},
    "large steps (uniform Adam)": {"parameterization": "large_steps", "large_steps_lambda": 10.0},
    "large steps (Adam, lambda 0.2)": {"parameterization": "large_steps", "large_steps_lambda": 0.2,
                                       "optimizer": "adam"},
    "large steps, uniform Adam x30, lambda 10 -> 0.5": {
        "parameterization": "large_steps", "large_steps_lambda": _geometric_lambda(10.0, 0.5, 5, 20),
        "optimizer": lambda lr0: js.uniform_adam(30 * lr0)},
}


def load_pair(quick: bool):
    shared = shared_dir()
    d = None if shared is None else shared / "data" / "isospectralization"
    if d is not None and (d / "round_cuber_1000" / "mesh.vert").exists():
        read = lambda name: (np.loadtxt(d / name / "mesh.vert"), np.loadtxt(d / name / "mesh.triv").astype(int) - 1)
        (v, f), (vt, _) = read("round_cuber_1000"), read("round_cuber_out_1000")
        return v, f, vt, "round_cuber_1000 -> round_cuber_out_1000"
    m = js.shapes.icosphere(3)
    v = np.asarray(m.vertices)
    return v, np.asarray(m.faces), v * np.array([1.2, 1.0, 0.85]), "icosphere(3) -> stretched"


def subdivide(v, f, vt, levels):
    for _ in range(levels):
        v2, f2 = trimesh.remesh.subdivide(v, f)
        vt, _ = trimesh.remesh.subdivide(vt, f)
        v, f = v2, f2
    return v, f, vt


def dense_spectrum_fn(mesh, k):
    def fn(v):
        C, M = js.laplacian(mesh.replace(vertices=v), mass="lumped")
        s = 1.0 / jnp.sqrt(M.diag)
        A = C.todense() * s[:, None] * s[None, :]
        return jnp.linalg.eigh(0.5 * (A + A.T))[0][: k + 1]  # autodiff through the full eigh

    return fn


def _mean_edge(mesh) -> float:
    e = np.asarray(mesh.vertices)[np.asarray(mesh.edges)]
    return float(np.mean(np.linalg.norm(e[:, 0] - e[:, 1], axis=1)))


def run_one(mesh, target, steps, label, **kw):
    kw = {**EXTRA, **kw}
    lr0 = 0.04 * _mean_edge(mesh)  # the preset's learning rate
    if kw.get("optimizer") == "adam":
        import optax

        kw["optimizer"] = optax.adam(lr0)
    elif callable(kw.get("optimizer")) and not hasattr(kw["optimizer"], "update"):
        kw["optimizer"] = kw["optimizer"](lr0)
    t0 = time.perf_counter()
    res = jo.isospectralize(mesh, target, K, steps, **kw)
    total = time.perf_counter() - t0
    w = np.asarray(js.spectrum(res.mesh, K + 1, method="shift_invert")[0])
    h = res.history
    q = jo.mesh_quality(res.mesh.vertices, mesh.faces, mesh.vertices)
    row = {
        "label": label, "n": mesh.n_vertices, "steps": len(h.loss), "total_s": total,
        "step_median_s": float(np.median(h.time[1:])) if len(h.time) > 1 else float(h.time[0]),
        "first_step_s": float(h.time[0]), "initial_error": float(h.metrics["eig_error"][0]),
        "final_error": float(np.mean(np.abs(w[1:] / target[1 : K + 1] - 1))),
        "solver_iterations_mean": float(np.mean(h.solver_iterations[1:])) if len(h.loss) > 1 else None,
        "all_converged": bool(h.converged.all()), **q,
        "min_quality_hist": float(min(h.mesh_quality["min_quality"].min(), q["min_quality"])),
        "n_flipped_hist": int(max(h.mesh_quality["n_flipped"].max(), q["n_flipped"])),
        "initial_min_quality": float(h.mesh_quality["min_quality"][0]),
        "n_rejected": int(np.sum(h.metrics.get("rejected", 0))),
    }
    print(f"  {label:<48} n={row['n']:6d} steps={row['steps']:4d} step={ms(row['step_median_s']):>8} ms "
          f"first={row['first_step_s']:.1f} s err {row['initial_error']:.4f} -> {row['final_error']:.4f} "
          f"flipped={q['n_flipped']} degenerate={q['n_degenerate']} min_q={q['min_quality']:.3f} "
          f"(run: min_q {row['min_quality_hist']:.3f}, flipped {row['n_flipped_hist']}) "
          f"it={row['solver_iterations_mean']} rejected={row['n_rejected']}", flush=True)
    return row


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--baseline-steps-4k", type=int, default=5, help="dense baseline steps at 4k (slow)")
    ap.add_argument("--full", action="store_true", help="also shift-invert at 16k")
    ap.add_argument("--reject-flips", action="store_true", help="optimize_shape's flip safeguard on")
    ap.add_argument("--health", action="store_true", help="only the mesh-health comparison (HEALTH_VARIANTS)")
    ap.add_argument("--variants", default=None,
                    help="--health: comma-separated substrings; only the HEALTH_VARIANTS whose label contains one")
    ap.add_argument("--levels", default=None, help="subdivision levels, comma-separated (default 0,1,2; 0: 1k)")
    ap.add_argument("--name", default=None, help="results file name (default optimize / optimize_quick)")
    ap.add_argument("--results-dir", default=None)
    args = ap.parse_args(argv)
    if args.reject_flips:
        EXTRA["reject_flips"] = True
    steps = args.steps or (10 if args.quick else 100)
    v, f, vt, name = load_pair(args.quick)
    levels = (0,) if args.quick else (0, 1, 2)
    if args.levels:
        levels = tuple(int(x) for x in args.levels.split(","))
    print(f"{name}, k = {K}, {steps} steps")
    if args.health:
        return health(args, v, f, vt, name, steps, levels)
    rows, warm_cold = [], []
    for lvl in levels:
        vs, fs, vts = subdivide(v, f, vt, lvl)
        mesh, tmesh = js.Mesh(vs, fs), js.Mesh(vts, fs)
        target = np.asarray(js.spectrum(tmesh, K + 1, method="shift_invert")[0])
        n = mesh.n_vertices
        rows.append(run_one(mesh, target, steps, "ours lobpcg (warm)", method="lobpcg"))
        if n <= 5000 or args.full:
            rows.append(run_one(mesh, target, steps, "ours shift-invert", method="shift_invert"))
        if n <= 1500:
            rows.append(run_one(mesh, target, steps, "dense eigh + autodiff", spectrum_fn=dense_spectrum_fn(mesh, K)))
        elif n <= 5000 and not args.quick:
            rows.append(run_one(mesh, target, args.baseline_steps_4k, "dense eigh + autodiff",
                                spectrum_fn=dense_spectrum_fn(mesh, K)))
        if lvl == min(levels[-1], 1):
            ws = min(steps, 20)
            for warm in (True, False):
                r = run_one(mesh, target, ws, f"lobpcg {'warm' if warm else 'cold'}", method="lobpcg",
                            warm_start=warm)
                warm_cold.append({**r, "warm": warm})
    # batched spectra throughput
    base = js.Mesh(v, f)
    B = 4 if args.quick else 8
    V = base.vertices[None] * (1 + 0.05 * jax.random.normal(jax.random.key(0), (B, 1, 3)))
    suite = Suite(repeat=2, min_time=1.0, rounds=2)
    loop_dense = jax.jit(lambda x: js.spectrum(base.replace(vertices=x), K + 1, method="dense"))
    suite.add_jax("vmap_dense", lambda x: jb.batch_spectrum(base, x, K + 1, method="dense"), V)
    suite.add_host("loop_dense", lambda x: [jax.block_until_ready(loop_dense(x[b])) for b in range(B)], V)
    suite.add_jax("vmap_shift_invert", lambda x: jb.batch_spectrum(base, x, K + 1, method="shift_invert"), V)
    loop_si = jax.jit(lambda x: js.spectrum(base.replace(vertices=x), K + 1, method="shift_invert"))
    suite.add_host("loop_shift_invert", lambda x: [jax.block_until_ready(loop_si(x[b])) for b in range(B)], V)
    tim = suite.run()
    throughput = {key: B / t["median_s"] for key, t in tim.items()}
    print(f"batched spectra, B = {B}, n = {base.n_vertices}, k = {K + 1}: " +
          ", ".join(f"{key} {val:.1f} meshes/s" for key, val in throughput.items()))
    payload = {"quick": args.quick, "problem": name, "k": K, "steps": steps, "runs": rows, "warm_vs_cold": warm_cold,
               "batch": {"B": B, "n": base.n_vertices, "timings": tim, "meshes_per_s": throughput}}
    out_name = args.name or ("optimize_quick" if args.quick else "optimize")
    path = write_results(out_name, payload, args.results_dir)
    print(f"wrote {path}")
    return payload


def _commit() -> str:
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def health(args, v, f, vt, name, steps, levels) -> dict:
    rows = []
    for lvl in levels:
        vs, fs, vts = subdivide(v, f, vt, lvl)
        mesh, tmesh = js.Mesh(vs, fs), js.Mesh(vts, fs)
        target = np.asarray(js.spectrum(tmesh, K + 1, method="shift_invert")[0])
        for label, kw in HEALTH_VARIANTS.items():
            if args.variants and not any(p in label for p in args.variants.split(",")):
                continue
            rows.append(run_one(mesh, target, steps, label, method="shift_invert", **kw))
    payload = {"quick": args.quick, "problem": name, "k": K, "steps": steps, "health": rows, "commit": _commit()}
    path = write_results(args.name or ("optimize_health_quick" if args.quick else "optimize_health"), payload,
                         args.results_dir)
    print(f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
