"""LOBPCG warm starts and block size on the cat: iterations and time, cold vs warm, against SciPy shift-invert.

For each perturbation scale ``s`` (vertices + ``s`` x bbox diagonal x N(0, 1) noise, seed 0), the k = 100
eigenpairs of the *unperturbed* cat are computed by ``jaxspectral._lobpcg.lobpcg`` with the host-factor
preconditioner (b = k + guard columns) from three starts:

* ``cold``: the random block ``eigsh`` uses;
* ``warm k+rand``: the perturbed mesh's k eigenvectors padded with random columns (what ``eigsh(x0=evecs)`` does);
* ``warm block``: the perturbed mesh's whole final LOBPCG block (``EigshInfo.block``, guard columns included).

Then a block-size sweep of cold starts (guard columns 10 .. 100). SciPy ``eigsh(C, k, M, sigma=-0.01)`` is timed
in the same run as the yardstick. Each entry is one call after a compile call (``--repeats`` to take the best of
several). Results: ``benchmarks/results/lobpcg_warm.json``.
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
import scipy.sparse.linalg as sla  # noqa: E402
from _timing import machine_info, write_results  # noqa: E402
from bench_operators import shared_dir  # noqa: E402

import jaxspectral as js  # noqa: E402
from jaxspectral._lobpcg import guard_size, lobpcg  # noqa: E402
from jaxspectral._precond import FactorizedPreconditioner  # noqa: E402


def best_of(fn, repeats: int) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--scales", type=float, nargs="+", default=[1e-3, 1e-4, 1e-5])
    ap.add_argument("--guards", type=int, nargs="+", default=[10, 20, 30, 50, 100])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--results-dir", default=None)
    args = ap.parse_args(argv)
    shared = shared_dir()
    if shared is None or not (shared / "data/pyfm/cat-00.off").exists():
        sys.exit("bench_lobpcg_warm needs ../shared/data/pyfm/cat-00.off")
    t_start = time.perf_counter()
    cat = js.load_mesh(shared / "data/pyfm/cat-00.off")
    V = np.asarray(cat.vertices)
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    C, M = js.laplacian(cat)
    n, k = V.shape[0], args.k
    b = k + guard_size(k)
    P = FactorizedPreconditioner.build(C, M)
    Cs, Ms = C.to_scipy().tocsc(), M.to_scipy().tocsc()
    t_si, _ = best_of(lambda: sla.eigsh(Cs, k, M=Ms, sigma=-0.01), max(args.repeats, 2))
    print(f"cat-00 ({n} vertices), k = {k}, b = {b}: SciPy shift-invert {t_si:.2f} s", flush=True)
    x_cold = jax.random.normal(jax.random.key(0), (n, b))
    lobpcg(C, M, x_cold, k, preconditioner=P, maxiter=2).eigenvalues.block_until_ready()  # compile

    def solve(x0):
        return lobpcg(C, M, x0, k, preconditioner=P)

    rows = []
    for s in args.scales:
        pert = cat.replace(vertices=jnp.asarray(V + s * diag * np.random.default_rng(0).standard_normal(V.shape)))
        Cp, Mp = js.laplacian(pert)
        near = lobpcg(Cp, Mp, x_cold, k, preconditioner=FactorizedPreconditioner.build(Cp, Mp))
        starts = {"cold": x_cold, "warm k+rand": jnp.concatenate([near.eigenvectors, x_cold[:, k:]], axis=1),
                  "warm block": near.block}
        for name, x0 in starts.items():
            t, res = best_of(lambda x0=x0: solve(x0), args.repeats)
            row = {"scale": s, "start": name, "b": b, "iterations": int(res.iterations), "time_s": t,
                   "ratio_vs_scipy_si": t / t_si, "converged": bool(jnp.all(res.converged))}
            rows.append(row)
            print(f"  perturbation {s:g} {name:12s} {row['iterations']:3d} it {t:6.2f} s "
                  f"({row['ratio_vs_scipy_si']:.2f}x SciPy SI)", flush=True)
    sweep = []
    for g in args.guards:
        x0 = jax.random.normal(jax.random.key(0), (n, k + g))
        lobpcg(C, M, x0, k, preconditioner=P, maxiter=2).eigenvalues.block_until_ready()  # compile this b
        t, res = best_of(lambda x0=x0: solve(x0), args.repeats)
        sweep.append({"guard": g, "b": k + g, "iterations": int(res.iterations), "time_s": t,
                      "ratio_vs_scipy_si": t / t_si})
        print(f"  cold, guard {g:3d} (b = {k + g}): {int(res.iterations):3d} it {t:6.2f} s ({t / t_si:.2f}x)",
              flush=True)
    payload = {"benchmark": "lobpcg_warm", "machine": machine_info(), "command": " ".join(sys.argv),
               "k": k, "n": n, "scipy_si_s": t_si, "warm": rows, "guard_sweep": sweep,
               "total_wall_s": time.perf_counter() - t_start}
    path = write_results("lobpcg_warm", payload, args.results_dir)
    print(f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
