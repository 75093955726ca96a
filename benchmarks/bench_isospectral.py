"""Isospectralisation gradient step: value and gradient of a spectrum loss w.r.t. the vertices, several ways.

Usage::

    python benchmarks/bench_isospectral.py           # round_cuber at 1k, 4k and 16k vertices
    python benchmarks/bench_isospectral.py --quick   # icosphere(2) -> its perturbed self, k = 6, ~20 s

The workload of Cosmo et al. (2019), "Isospectralization": ``loss(V) = sum_{i=1..k} ((lambda_i(V) - t_i) / i)^2``
over the first ``k = 30`` non-zero eigenvalues of the cotangent Laplacian with lumped mass (the zero eigenvalue
``lambda_0`` is skipped on both sides, so ``k + 1 = 31`` pairs are computed). Source
``../shared/data/isospectralization/round_cuber_1000`` (``mesh.triv`` is 1-based), target spectrum
``round_cuber_out_1000/evals.txt`` (it starts with the zero eigenvalue) at 1k; at 4k and 16k (midpoint
subdivisions) the target is our own spectrum of the subdivided target mesh (same connectivity). float64.

Entries, each a full value + gradient at the same vertex positions:

* ``dense_autodiff`` (1k, 4k): ``jax.jit(jax.value_and_grad)`` through ``jnp.linalg.eigh`` of the dense
  ``M^{-1/2} C M^{-1/2}`` (the paper's way);
* ``reference``: hand-written, non-general: jitted ``laplacian``, SciPy ``eigsh(C, k, M, sigma=-0.01)``, the
  eigenvalue derivative ``d lambda_i = phi_i^T (dC - lambda_i dM) phi_i`` as cotangents on the patterns of ``C``
  and ``M`` in NumPy, pushed to the vertices by a jitted ``jax.vjp`` of ``laplacian``;
* ``ours_si`` / ``ours_si_trunc``: ``jax.jit(jax.value_and_grad)`` through ``spectrum(..., method="shift_invert")``
  (``vjp="exact"`` / ``"truncated"``; ARPACK below ``BLOCK_MIN_K`` pairs, the block solver above); ``ours_block`` /
  ``ours_arpack``: the same through ``method="block"`` / ``"arpack"``; ``ours_si_warm``: the block solver started
  from the previous step's eigenvectors (``x0``);
* ``ours_lobpcg`` (cold): ``spectrum(..., method="lobpcg", preconditioner=P)`` with ``P =
  FactorizedPreconditioner.build(C, M)`` of the current mesh (built inside the timing) and the default random
  start, ``value_and_grad`` jitted with ``P`` as an argument;
* ``ours_lobpcg_warm`` (and ``_trunc``): the same with ``x0 =`` the previous step's eigenvectors.
* ``ours_lobpcg_warm_block``: ``x0 =`` the previous step's whole LOBPCG block (``EigshInfo.block``: eigenvectors
  and guard columns), what ``optimize_shape`` passes.

An optimisation is simulated: ``--steps`` gradient-descent steps from the source (each moves the vertex with the
largest gradient by ``1e-3`` of the bounding-box diagonal), computed once with the reference. Every entry then
cycles over iterates ``1 .. steps`` (never the first point), the warm entries starting from the eigenvectors of
the preceding iterate, so all entries do the same work per call; steady-state times are interleaved
(:class:`_timing.Suite`). Gradients at iterate 1 are compared with the reference (relative 2-norm difference).
Results: ``benchmarks/results/isospectral.json`` (``isospectral_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse.linalg as sla  # noqa: E402
import trimesh  # noqa: E402
from _timing import Suite, ms, write_results  # noqa: E402
from _timing import markdown_table as _table  # noqa: E402

import jaxspectral as js  # noqa: E402
from jaxspectral._precond import FactorizedPreconditioner  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIGMA = -0.01
ISSUE_DENSE_16K = {"n_vertices": 16000, "time_s": 638.0, "peak_memory_gib": 13.7,
                   "source": "the issue (dense eigh with autodiff at 16k vertices), not re-run"}


def shared_dir() -> Path | None:
    env = os.environ.get("JAXSPECTRAL_SHARED")
    p = Path(env) if env else ROOT.parent / "shared"
    return p if (p / "data").is_dir() else None


def load_problem(levels: int, quick: bool):
    """(label, source V, F, target V or None, target evals (with lambda_0) or None)."""
    if quick:
        m = js.shapes.icosphere(2)
        V, F = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
        Vt = V * np.array([1.0, 0.8, 1.2]) + 0.01 * np.random.default_rng(1).standard_normal(V.shape)
        return "icosphere(2)", V, F, Vt, None
    d = shared_dir()
    if d is None:
        raise SystemExit("needs ../shared/data/isospectralization (or $JAXSPECTRAL_SHARED); try --quick")
    d = d / "data" / "isospectralization"
    V = np.loadtxt(d / "round_cuber_1000" / "mesh.vert")
    F = np.loadtxt(d / "round_cuber_1000" / "mesh.triv", dtype=np.int64) - 1  # 1-based on disk
    Vt = np.loadtxt(d / "round_cuber_out_1000" / "mesh.vert")
    Ft = np.loadtxt(d / "round_cuber_out_1000" / "mesh.triv", dtype=np.int64) - 1
    assert np.array_equal(F, Ft), "source and target connectivity differ"
    target_file = np.loadtxt(d / "round_cuber_out_1000" / "evals.txt")
    for _ in range(levels):
        V2, F2 = trimesh.remesh.subdivide(V, F)
        Vt, _ = trimesh.remesh.subdivide(Vt, F)
        V, F = V2, F2
    label = "round_cuber" + (f" sub{levels}" if levels else "")
    return label, np.ascontiguousarray(V), np.ascontiguousarray(F, np.int64), Vt, (target_file if levels == 0
                                                                                    else None)


def bench_size(label, V, F, Vt, target_file, k, steps, dense_max_n, args) -> dict:
    mesh = js.Mesh(V, F)
    n = V.shape[0]
    kk = k + 1  # pairs computed: lambda_0 = 0 plus k
    out: dict = {"mesh": label, "n_vertices": n, "n_faces": int(F.shape[0]), "k": k, "failures": {}, "skipped": {}}

    # target: our spectrum of the target mesh; at 1k also the file (checked against ours)
    et, _ = js.spectrum(mesh.replace(vertices=jnp.asarray(Vt)), kk, method="shift_invert")
    et = np.asarray(et)
    if target_file is not None:
        out["target_file_vs_ours_max_rel"] = float(np.max(np.abs(target_file[1:kk] - et[1:kk]) / et[1:kk]))
        out["target_file_first"] = float(target_file[0])
        target = np.asarray(target_file[1:kk], np.float64)
        out["target_source"] = "round_cuber_out_1000/evals.txt[1:31] (evals.txt[0] is the zero eigenvalue)"
    else:
        target = et[1:kk]
        out["target_source"] = "jaxspectral.spectrum of the subdivided target mesh, lambda_1..lambda_k"
    t = jnp.asarray(target)
    wts = 1.0 / jnp.arange(1, k + 1, dtype=jnp.float64)

    def loss_of(evals):
        return jnp.sum(((evals[1:kk] - t) * wts) ** 2)

    # -- (ii) reference: SciPy shift-invert + analytic eigenvalue gradient + jitted VJP of the assembly ------------
    lap = jax.jit(lambda v: js.laplacian(mesh.replace(vertices=v), mass="lumped"))
    C0, M0 = lap(jnp.asarray(V))
    cp, mp = C0.pattern, M0.pattern
    rows, cols = np.asarray(cp.rows), np.asarray(cp.cols)

    @jax.jit
    def lap_vjp(v, cd, co, md):
        _, f = jax.vjp(lambda x: js.laplacian(mesh.replace(vertices=x), mass="lumped"), v)
        return f((js.SymmetricSparse(cp, cd, co), js.SymmetricSparse(mp, md, jnp.zeros(mp.n_offdiag, md.dtype))))[0]

    tnp, wnp = np.asarray(target), np.asarray(wts)

    def reference(v):
        C, M = lap(v)
        Cs, Ms = C.to_scipy().tocsc(), M.to_scipy().tocsc()
        w, U = sla.eigsh(Cs, kk, M=Ms, sigma=SIGMA)
        o = np.argsort(w)
        lam, phi = w[o][1:kk], U[:, o][:, 1:kk]
        r = (lam - tnp) * wnp
        val = float(np.sum(r**2))
        g = 2.0 * r * wnp  # d loss / d lambda_i
        phig = phi * g
        cd = np.sum(phig * phi, axis=1)
        co = 2.0 * np.sum(phig[rows] * phi[cols], axis=1)
        md = -np.sum(phig * lam * phi, axis=1)
        grad = lap_vjp(v, jnp.asarray(cd), jnp.asarray(co), jnp.asarray(md))
        return val, jax.block_until_ready(grad)

    # iterates of a simulated optimisation (reference gradients)
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    iterates = [jnp.asarray(V)]
    values = []
    for _ in range(steps):
        val, g = reference(iterates[-1])
        values.append(val)
        iterates.append(iterates[-1] - 1e-3 * diag * g / jnp.max(jnp.abs(g)))
    out["loss_along_iterates"] = values
    pts = iterates[1:]  # the steps after the first point
    # eigenvectors of every iterate (warm starts for the next one)
    prev_vecs = []
    for v in iterates[:-1]:
        C, M = lap(v)
        w, U = sla.eigsh(C.to_scipy().tocsc(), kk, M=M.to_scipy().tocsc(), sigma=SIGMA)
        prev_vecs.append(jnp.asarray(U[:, np.argsort(w)]))
    prev_blocks = {}  # LOBPCG's whole final block of every iterate (guard columns included), filled on demand

    def prev_block(i):
        if i not in prev_blocks:
            C, M = lap(iterates[i])
            prev_blocks[i] = js.eigsh(C, M, kk, method="lobpcg", return_info=True)[2].block
        return prev_blocks[i]

    # -- ours --------------------------------------------------------------------------------------------------------
    def make_ours(method, vjp, warm=False, block=False):
        def loss(v, P, x0):
            kw = {"preconditioner": P, "x0": x0} if method == "lobpcg" else {}
            if method == "block":
                kw = {"x0": x0}
            e, phi = js.spectrum(mesh.replace(vertices=v), kk, method=method, vjp=vjp, **kw)
            return loss_of(e), phi

        vg = jax.jit(jax.value_and_grad(loss, has_aux=True))

        def call(i):
            v = pts[i]
            P = None
            if method == "lobpcg":
                C, M = lap(v)
                P = FactorizedPreconditioner.build(C, M)
            x0 = (prev_block(i) if block else prev_vecs[i]) if warm else None
            (val, _), g = vg(v, P, x0)
            return jax.block_until_ready((val, g))

        return call

    def dense_loss(v):
        C, M = js.laplacian(mesh.replace(vertices=v), mass="lumped")
        s = 1.0 / jnp.sqrt(M.diag)
        S = C.todense() * s[:, None] * s[None, :]
        return loss_of(jnp.linalg.eigh(0.5 * (S + S.T))[0])

    dense_vg = jax.jit(jax.value_and_grad(dense_loss))
    entries = {
        "reference": lambda i: reference(pts[i]),
        "ours_si": make_ours("shift_invert", "exact"),
        "ours_si_trunc": make_ours("shift_invert", "truncated"),
        "ours_block": make_ours("block", "exact"),
        "ours_si_warm": make_ours("block", "exact", warm=True),
        "ours_arpack": make_ours("arpack", "exact"),
        "ours_lobpcg": make_ours("lobpcg", "exact"),
        "ours_lobpcg_warm": make_ours("lobpcg", "exact", warm=True),
        "ours_lobpcg_warm_trunc": make_ours("lobpcg", "truncated", warm=True),
        "ours_lobpcg_warm_block": make_ours("lobpcg", "exact", warm=True, block=True),
    }
    if n <= dense_max_n:
        entries = {"dense_autodiff": lambda i: jax.block_until_ready(dense_vg(pts[i])), **entries}
    else:
        out["skipped"]["dense_autodiff"] = (f"n = {n} > --dense-max-n {dense_max_n}; the issue measured 638 s and "
                                            "13.7 GiB at 16k")
    if args.methods:
        entries = {k_: f for k_, f in entries.items() if k_ in args.methods or k_ == "reference"}
    if "ours_lobpcg_warm_block" in entries:
        for i in range(len(pts)):  # outside the timing
            jax.block_until_ready(prev_block(i))

    # library check: value_and_grad through the default LOBPCG preconditioner (built inside eigsh)
    if args.quick:
        out["default_preconditioner_grad"] = "not checked (--quick)"
    else:
        _check_default_preconditioner(out, mesh, kk, loss_of, pts[0])

    suite = Suite(repeat=1, min_time=args.min_time, rounds=args.rounds)

    grads, vals = {}, {}
    for name, fn in entries.items():
        counter = {"i": 0}

        def cyc(fn=fn, counter=counter, name=name):
            i = counter["i"] % len(pts)
            counter["i"] += 1
            val, g = fn(i)
            if i == 0:
                grads[name], vals[name] = np.asarray(g), float(val)
            return g

        t0 = time.perf_counter()
        try:
            if name == "reference":
                suite.add_host(name, cyc)
            else:
                suite.add_jax(name, cyc)
        except Exception as e:
            out["failures"][name] = f"{type(e).__name__}: {str(e).strip().splitlines()[-1][:300]}"
            print(f"    {name}: FAILED {out['failures'][name][:200]}", flush=True)
            continue
        print(f"    {name}: first call {time.perf_counter() - t0:.2f} s", flush=True)
    timings = suite.run()
    out["timings"] = timings
    ref_med = timings["reference"]["median_s"]
    out["ratios_vs_reference"] = {m: tm["median_s"] / ref_med for m, tm in timings.items() if m != "reference"}
    if "ours_lobpcg" in timings and "ours_lobpcg_warm" in timings:
        out["warm_speedup_over_cold"] = timings["ours_lobpcg"]["median_s"] / timings["ours_lobpcg_warm"]["median_s"]
    if "ours_lobpcg" in timings and "ours_lobpcg_warm_block" in timings:
        out["warm_block_speedup_over_cold"] = (timings["ours_lobpcg"]["median_s"]
                                               / timings["ours_lobpcg_warm_block"]["median_s"])
    gref = grads["reference"]
    out["grad_rel_diff_vs_reference"] = {m: float(np.linalg.norm(g - gref) / np.linalg.norm(gref))
                                         for m, g in grads.items() if m != "reference"}
    out["value_rel_diff_vs_reference"] = {m: abs(v - vals["reference"]) / abs(vals["reference"])
                                          for m, v in vals.items() if m != "reference"}
    out["grad_has_nan"] = {m: bool(np.isnan(g).any()) for m, g in grads.items()}
    ours = {m: tm["median_s"] for m, tm in timings.items() if m.startswith("ours")}
    if ours:
        best = min(ours, key=ours.get)
        out["best_ours"] = best
        out["best_ours_over_reference"] = ours[best] / ref_med
    return out


def _check_default_preconditioner(out: dict, mesh, kk: int, loss_of, v) -> None:
    """Eager ``value_and_grad`` through ``spectrum(method="lobpcg")`` with the default (internal) preconditioner."""
    try:
        jax.block_until_ready(jax.value_and_grad(
            lambda x: loss_of(js.spectrum(mesh.replace(vertices=x), kk, method="lobpcg")[0]))(v))
        out["default_preconditioner_grad"] = "ok"
    except Exception as e:  # recorded: a library limitation, worked around by passing P explicitly
        out["default_preconditioner_grad"] = f"{type(e).__name__}: {str(e).strip().splitlines()[-1][:300]}"
    print(f"    grad with the default LOBPCG preconditioner: {out['default_preconditioner_grad'][:160]}", flush=True)


SHORT = {"dense_autodiff": "dense autodiff", "reference": "SciPy+analytic", "ours_si": "ours SI",
         "ours_arpack": "ours ARPACK", "ours_si_warm": "block warm", "ours_block": "ours block",
         "ours_si_trunc": "ours SI trunc", "ours_lobpcg": "LOBPCG cold", "ours_lobpcg_warm": "LOBPCG warm",
         "ours_lobpcg_warm_trunc": "LOBPCG warm trunc", "ours_lobpcg_warm_block": "LOBPCG warm block"}


def tables(results: list[dict]) -> str:
    names = [m for m in SHORT if any(m in r["timings"] for r in results)]
    key = lambda r: [r["mesh"], str(r["n_vertices"])]
    cellt = lambda r, m, f: ms(r["timings"][m][f]) if m in r["timings"] else (
        "fail" if m in r["failures"] else "skip")
    t1 = _table(["mesh", "n"] + [SHORT[m] for m in names], [key(r) + [cellt(r, m, "median_s") for m in names]
                                                            for r in results])
    rn = [m for m in names if m != "reference"]
    sp = lambda r, f: f"{r[f]:.2f}" if f in r else "-"
    t2 = _table(["mesh", "n"] + [SHORT[m] for m in rn] + ["cold/warm", "cold/warm block"],
                [key(r) + [f"{r['ratios_vs_reference'][m]:.2f}" if m in r["ratios_vs_reference"] else "-" for m in rn]
                 + [sp(r, "warm_speedup_over_cold"), sp(r, "warm_block_speedup_over_cold")] for r in results])
    t3 = _table(["mesh", "n"] + [f"1st {SHORT[m]}" for m in names], [key(r) + [cellt(r, m, "first_s") for m in names]
                                                                    for r in results])
    t4 = _table(["mesh", "n"] + [SHORT[m] for m in rn],
                [key(r) + [f"{r['grad_rel_diff_vs_reference'][m]:.1e}" if m in r["grad_rel_diff_vs_reference"]
                           else "-" for m in rn] for r in results])
    return (f"Value + gradient, steady-state median (ms):\n\n{t1}\n\nRatio to the SciPy + analytic reference:\n\n{t2}"
            f"\n\nFirst calls (ms; compile + run):\n\n{t3}\n\nGradient relative difference vs the reference:\n\n{t4}")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="icosphere(2), k = 6, few repeats")
    ap.add_argument("--levels", nargs="+", type=int, default=None, help="subdivision levels (0: 1k, 1: 4k, 2: 16k)")
    ap.add_argument("--k", type=int, default=30)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--dense-max-n", type=int, default=5000)
    ap.add_argument("--methods", nargs="+", default=None)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--min-time", type=float, default=6.0)
    ap.add_argument("--results-dir", default=None)
    ap.add_argument("--name", default=None, help="results file name (default isospectral / isospectral_quick)")
    args = ap.parse_args(argv)
    if args.quick:
        levels, args.k, args.steps, args.rounds, args.min_time = [0], 6, 2, 1, 0.2
        # one compile per entry: keep it short
        args.methods = args.methods or ["dense_autodiff", "ours_si", "ours_lobpcg_warm"]
    else:
        levels = args.levels if args.levels is not None else [0, 1, 2]
    t0 = time.perf_counter()
    results = []
    for lv in levels:
        label, V, F, Vt, tf = load_problem(lv, args.quick)
        print(f"{label}: {V.shape[0]} vertices, k = {args.k} ...", flush=True)
        results.append(bench_size(label, V, F, Vt, tf, args.k, args.steps, args.dense_max_n, args))
    print()
    print(tables(results))
    acceptance = {}
    for r in results:
        rr = r["ratios_vs_reference"]
        acceptance[r["mesh"]] = {
            "ours_si_le_reference": rr.get("ours_si", float("inf")) <= 1.0,
            "best_ours": r.get("best_ours"), "best_ours_le_reference": r.get("best_ours_over_reference", 9) <= 1.0,
            "warm_ge_3x_cold": r.get("warm_speedup_over_cold", 0.0) >= 3.0,
            "warm_block_ge_3x_cold": r.get("warm_block_speedup_over_cold", 0.0) >= 3.0,
            "grads_agree_1e-6": all(d <= 1e-6 for m, d in r["grad_rel_diff_vs_reference"].items()
                                    if "trunc" not in m and m != "dense_autodiff"),
        }
    print("\nacceptance:", json.dumps(acceptance))
    payload = {
        "command": "python benchmarks/bench_isospectral.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "quick": args.quick,
        "settings": vars(args) | {"dtype": "float64", "sigma": SIGMA, "step": "1e-3 bbox diagonal (max vertex)"},
        "results": results,
        "acceptance": acceptance,
        "dense_autodiff_16k_from_issue": ISSUE_DENSE_16K,
        "total_wall_s": time.perf_counter() - t0,
    }
    name = args.name or ("isospectral_quick" if args.quick else "isospectral")
    path = write_results(name, payload, args.results_dir)
    print(f"wrote {path} ({payload['total_wall_s']:.0f} s)")
    return payload


if __name__ == "__main__":
    main()
