"""Descriptors: jaxspectral's HKS / WKS (100 samples) against pyFM's, and their VJP, on the cat (7207 vertices).

Usage::

    python benchmarks/bench_descriptors.py           # k = 100, 150, 200 on cat-00
    python benchmarks/bench_descriptors.py --quick   # k = 50 only (icosphere(3) without ../shared)

float64. Eigenpairs come from SciPy shift-invert once per k (not timed); then, in one interleaved suite:
pyFM ``HKS``/``WKS`` (NumPy), jaxspectral ``hks``/``wks`` (jitted, steady state, compile reported apart), and
the VJP of ``sum(descriptor * R)`` with respect to ``(evals, evecs)`` (the backward pass alone, from
``jax.vjp``). Before timing it checks the outputs agree with pyFM to 1e-10 relative.
Results: ``benchmarks/results/descriptors.json`` (``descriptors_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse.linalg  # noqa: E402
from _timing import Suite, ms, write_results  # noqa: E402
from bench_operators import shared_dir  # noqa: E402
from pyFM.signatures.HKS_functions import HKS  # noqa: E402
from pyFM.signatures.WKS_functions import WKS  # noqa: E402

import jaxspectral as js  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--results-dir", default=None)
    args = ap.parse_args(argv)
    shared = shared_dir()
    if shared is not None and (shared / "data/pyfm/cat-00.off").exists():
        mesh, name = js.load_mesh(shared / "data/pyfm/cat-00.off"), "cat-00"
    else:
        mesh, name = js.shapes.icosphere(3), "icosphere(3)"
    ks = (50,) if args.quick else (100, 150, 200)
    n_samples = 100
    C, M = js.laplacian(mesh)
    Cs, Ms = C.to_scipy().tocsc(), M.to_scipy().tocsc()
    rows = []
    for k in ks:
        w, U = scipy.sparse.linalg.eigsh(Cs, k=k, M=Ms, sigma=-0.01)
        order = np.argsort(w)
        w, U = w[order], U[:, order]
        wj, Uj = jnp.asarray(w), jnp.asarray(U)
        t = js.hks_times(wj, n_samples)
        e, s = js.wks_energies(wj, n_samples)
        tn, en, sn = np.asarray(t), np.asarray(e), float(s)
        R = jnp.asarray(np.random.default_rng(0).standard_normal((mesh.n_vertices, n_samples)))
        err_h = float(np.abs(np.asarray(js.hks(wj, Uj, t, scaled=True)) - HKS(w, U, tn, scaled=True)).max()
                      / np.abs(HKS(w, U, tn, scaled=True)).max())
        err_w = float(np.abs(np.asarray(js.wks(wj, Uj, e, s, scaled=True)) - WKS(w, U, en, sn, scaled=True)).max()
                      / np.abs(WKS(w, U, en, sn, scaled=True)).max())
        assert err_h < 1e-10 and err_w < 1e-10, (err_h, err_w)

        hks_fn = jax.jit(lambda w, U, t: js.hks(w, U, t, scaled=True))
        wks_fn = jax.jit(lambda w, U, e, s: js.wks(w, U, e, s, scaled=True))
        _, hks_vjp = jax.vjp(lambda w, U, t=t: js.hks(w, U, t, scaled=True), wj, Uj)
        _, wks_vjp = jax.vjp(lambda w, U, e=e, s=s: js.wks(w, U, e, s, scaled=True), wj, Uj)
        hks_bwd, wks_bwd = jax.jit(hks_vjp), jax.jit(wks_vjp)
        suite = Suite(repeat=5, min_time=1.0)
        suite.add_host("pyfm_hks", HKS, w, U, tn, True)
        suite.add_host("pyfm_wks", WKS, w, U, en, sn, True)
        suite.add_jax("ours_hks", hks_fn, wj, Uj, t)
        suite.add_jax("ours_wks", wks_fn, wj, Uj, e, s)
        suite.add_jax("ours_hks_vjp", hks_bwd, R)
        suite.add_jax("ours_wks_vjp", wks_bwd, R)
        res = suite.run()
        med = {key: v["median_s"] for key, v in res.items()}
        rows.append({"k": k, "results": res, "err_hks": err_h, "err_wks": err_w})
        print(f"{name} k={k}: HKS ours {ms(med['ours_hks'])} ms vs pyFM {ms(med['pyfm_hks'])} ms "
              f"(ratio {med['ours_hks'] / med['pyfm_hks']:.2f}), VJP {ms(med['ours_hks_vjp'])} ms | "
              f"WKS ours {ms(med['ours_wks'])} ms vs pyFM {ms(med['pyfm_wks'])} ms "
              f"(ratio {med['ours_wks'] / med['pyfm_wks']:.2f}), VJP {ms(med['ours_wks_vjp'])} ms | "
              f"compile hks {res['ours_hks']['compile_s']:.2f} s; max rel. diff to pyFM {max(err_h, err_w):.1e}")
    payload = {"mesh": name, "n_vertices": mesh.n_vertices, "n_samples": n_samples, "rows": rows}
    path = write_results("descriptors_quick" if args.quick else "descriptors", payload, args.results_dir)
    print(f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
