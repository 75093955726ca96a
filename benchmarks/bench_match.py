"""Functional maps cat -> lion, stage by stage: jaxspectral's ``match`` against pyFM, same run, same metric.

Usage::

    python benchmarks/bench_match.py            # cat-00 -> lion-00 (../shared/data/pyfm), pyFM's reference setting
    python benchmarks/bench_match.py --no-pyfm  # ours only
    python benchmarks/bench_match.py --alternate 5  # first calls only: 5 x (ours, pyFM) in fresh processes

The setting of ``../shared/README.md``: WKS with 100 energies from 128 eigenpairs, the first 5 landmarks,
every 5th descriptor column, a 35 x 35 map with weights (descr 1, lap 1e-2, dcomm 1e-1), then ICP, ZoomOut
35 -> 50 and 35 -> 100 from the fitted map. pyFM runs with both meshes area-normalised (its better setting).
Ours runs ``match`` with its defaults: the same plus the orientation term (weight 1e-1) and ZoomOut with
mesh 2 oversampled 1.2x (ICP too) and its coordinates above the fitted size low-passed (``lowpass=1``,
:func:`jaxspectral.zoomout_lowpass_weights`); ZoomOut without the low-pass and plain (square) ICP and ZoomOut
from our fitted map are reported too.

Every map (ours and pyFM's) is scored with the same geodesic matrix: our heat method on the cat and (unless
``--no-pyfm``) pyFM's own (``TriMesh.geodesic_matrix``, the metric of the numbers in ``../shared/README.md``);
mean geodesic error over lion vertices / sqrt(cat area) x 1000.

Timings (float64, seconds): ours ``match`` first call (what a user waits for in a fresh process) and a second
call (steady state), per stage, with the default engine (on the CPU: NumPy / SciPy, nothing compiled) and with
``engine="jax"`` (trace + compile + run, then steady state); pyFM per stage (``TriMesh`` + ``preprocess``, ``fit``,
``icp_refine``, ``zoomout_refine``). The ratio asked for is ours first call (spectra, descriptors, fit,
ZoomOut to 50) over pyFM's preprocess + fit + ZoomOut to 50. Results: ``benchmarks/results/match.json``.

``--alternate N`` measures only that ratio, robustly on a shared machine: N rounds, each running ours (default
engine, first call of ``match``) and pyFM's pipeline in fresh processes one after the other (the order swapped
every round), so that other load hits both alike; it reports every round's ratio and their median
(``benchmarks/results/match_alternate.json``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _timing import write_results  # noqa: E402
from bench_operators import shared_dir  # noqa: E402

import jaxspectral as js  # noqa: E402


def _pyfm(cat_path: Path, lion_path: Path, lm: np.ndarray) -> tuple[dict, dict]:
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh

    t: dict[str, float] = {}
    p2p: dict[str, np.ndarray] = {}
    t0 = time.perf_counter()
    m1 = TriMesh(str(cat_path), area_normalize=True)
    m2 = TriMesh(str(lion_path), area_normalize=True)
    fm = FunctionalMapping(m1, m2)
    t["load"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    fm.preprocess(n_descr=100, descr_type="WKS", landmarks=lm, subsample_step=5, k_process=200)
    t["preprocess"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    fm.fit(K=(35, 35), w_descr=1, w_lap=1e-2, w_dcomm=1e-1, w_orient=0)
    p2p["fit"] = fm.get_p2p()
    t["fit"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    p2p["icp"] = fm.get_p2p(FM=fm.icp_refine())
    t["icp"] = time.perf_counter() - t0
    for k_end in (50, 100):
        t0 = time.perf_counter()
        p2p[f"zoomout{k_end}"] = fm.get_p2p(FM=fm.zoomout_refine(nit=k_end - 35, step=1))
        t[f"zoomout{k_end}"] = time.perf_counter() - t0
    t["pipeline"] = t["load"] + t["preprocess"] + t["fit"] + t["zoomout50"]
    return t, p2p


def _ours(cat: js.Mesh, lion: js.Mesh, lm: np.ndarray) -> tuple[dict, dict]:
    t: dict[str, float] = {}
    p2p: dict[str, np.ndarray] = {}
    res = js.match(cat, lion, landmarks=lm)  # the default engine on the CPU: NumPy / SciPy, nothing compiled
    t["first_call"] = dict(res.timings)
    res = js.match(cat, lion, landmarks=lm)
    t["second_call"] = dict(res.timings)
    for call in ("first", "second"):  # the compiled JAX programs (the engine on other devices)
        res_jax = js.match(cat, lion, landmarks=lm, engine="jax")
        t[f"jax_{call}_call"] = dict(res_jax.timings)
    t["engines_p2p_agreement"] = float(np.mean(np.asarray(res.p2p_21) == np.asarray(res_jax.p2p_21)))
    p2p["fit"], p2p["zoomout50"] = np.asarray(res.p2p_fit), np.asarray(res.p2p_21)
    M2 = js.laplacian(lion.replace(vertices=lion.vertices / np.sqrt(float(lion.total_area))))[1]
    b = (res.fmap_fit, res.evecs1, res.evecs2, M2)
    nn = {"nn_dtype": jnp.float32}  # match's default precision of the nearest-neighbour scores
    lowpass = js.zoomout_lowpass_weights(res.evals2, 35, 100, 1.2)  # match's default (lowpass=1) at k_final=100
    for name, fn in (
        ("icp", lambda: js.icp_refine(*b, oversample=1.2, **nn)),
        ("icp_plain", lambda: js.icp_refine(*b, **nn)),
        ("zoomout100", lambda: js.zoomout(*b, k_end=100, oversample=1.2, column_weights=lowpass, **nn)),
        ("zoomout50_unweighted", lambda: js.zoomout(*b, k_end=50, oversample=1.2, **nn)),
        ("zoomout100_unweighted", lambda: js.zoomout(*b, k_end=100, oversample=1.2, **nn)),
        ("zoomout50_plain", lambda: js.zoomout(*b, k_end=50, **nn)),
        ("zoomout100_plain", lambda: js.zoomout(*b, k_end=100, **nn)),
    ):
        t0 = time.perf_counter()
        p2p[name] = np.asarray(jax.block_until_ready(fn())[1])
        t[f"{name}_first"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        t[name] = time.perf_counter() - t0
    return t, p2p


def load_cat_lion(script: str) -> tuple[Path, np.ndarray, np.ndarray, js.Mesh, js.Mesh]:
    """The shared README's setting: data folder, the first 5 landmarks (p, 2), lion -> cat ground truth (n2,),
    cat and lion meshes. Exits with a message when ``../shared/data/pyfm`` is absent."""
    shared = shared_dir()
    if shared is None or not (shared / "data/pyfm/cat-00.off").exists():
        sys.exit(f"{script} needs ../shared/data/pyfm (cat-00, lion-00, landmarks, lion2cat)")
    root = shared / "data/pyfm"
    lm = np.loadtxt(root / "landmarks.txt", dtype=int)[:5]
    gt = np.loadtxt(root / "lion2cat", dtype=int)
    return root, lm, gt, js.load_mesh(root / "cat-00.off"), js.load_mesh(root / "lion-00.off")


def _one(who: str) -> None:
    """One fresh-process measurement for ``--alternate``: prints the pipeline's seconds as JSON."""
    root, lm, _, cat, lion = load_cat_lion("bench_match")
    if who == "ours":
        seconds = js.match(cat, lion, landmarks=lm).timings["total"]
    else:
        seconds = _pyfm(root / "cat-00.off", root / "lion-00.off", lm)[0]["pipeline"]
    print(json.dumps({who: seconds}))


def _alternate(rounds: int, results_dir: str | None) -> dict:
    rows = []
    for i in range(rounds):
        row = {}
        for who in (("ours", "pyfm") if i % 2 == 0 else ("pyfm", "ours")):
            out = subprocess.run([sys.executable, __file__, "--one", who], capture_output=True, text=True, check=True)
            row.update(json.loads(out.stdout.strip().splitlines()[-1]))
        row["ratio"] = row["ours"] / row["pyfm"]
        rows.append(row)
        print(f"  round {i + 1}: ours first call {row['ours']:.2f} s, pyFM {row['pyfm']:.2f} s, "
              f"ratio {row['ratio']:.2f}")
    median = statistics.median(r["ratio"] for r in rows)
    print(f"  median ratio over {rounds} rounds: {median:.2f}")
    path = write_results("match_alternate", {"rounds": rows, "median_ratio": median}, results_dir)
    print(f"\nwrote {path}")
    return {"rounds": rows, "median_ratio": median}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-pyfm", action="store_true")
    ap.add_argument("--alternate", type=int, metavar="N", help="only the first-call ratio, N fresh-process rounds")
    ap.add_argument("--one", choices=["ours", "pyfm"], help=argparse.SUPPRESS)
    ap.add_argument("--results-dir", default=None)
    args = ap.parse_args(argv)
    if args.one:
        _one(args.one)
        return {}
    if args.alternate:
        return _alternate(args.alternate, args.results_dir)
    root, lm, gt, cat, lion = load_cat_lion("bench_match")

    t_ours, p_ours = _ours(cat, lion, lm)
    t_pyfm, p_pyfm = _pyfm(root / "cat-00.off", root / "lion-00.off", lm) if not args.no_pyfm else ({}, {})

    uniq, inv = np.unique(gt, return_inverse=True)
    D = js.geodesic_distances(cat, uniq)
    scale = 1000.0 / np.sqrt(float(cat.total_area))

    def err(p):
        return float(np.mean(D[inv, np.asarray(p)]) * scale)

    errors = {"ours": {k: err(v) for k, v in p_ours.items()}, "pyfm": {k: err(v) for k, v in p_pyfm.items()}}
    if not args.no_pyfm:
        from pyFM.mesh import TriMesh

        Dp = TriMesh(str(root / "cat-00.off")).geodesic_matrix()[uniq]
        for who, maps in (("ours", p_ours), ("pyfm", p_pyfm)):
            errors[f"{who}_pyfm_metric"] = {k: float(np.mean(Dp[inv, np.asarray(v)]) * scale) for k, v in maps.items()}
    first = t_ours["first_call"]
    ratios = {}
    if t_pyfm:
        ratios["pipeline_first_call_over_pyfm"] = first["total"] / t_pyfm["pipeline"]
        ratios["pipeline_second_call_over_pyfm"] = t_ours["second_call"]["total"] / t_pyfm["pipeline"]
        for call in ("first", "second"):
            ratios[f"jax_engine_{call}_call_over_pyfm"] = t_ours[f"jax_{call}_call"]["total"] / t_pyfm["pipeline"]

    cols = ("fit", "icp", "zoomout50", "zoomout100", "zoomout50_unweighted", "zoomout100_unweighted", "icp_plain",
            "zoomout50_plain", "zoomout100_plain")
    print("error x1000 (same geodesic matrix)      fit     icp  zoom50 zoom100 (no lowpass: zoom50 zoom100) "
          "(plain: icp zoom50 zoom100)")
    for who, e in errors.items():
        if e:
            print(f"  {who:37s} " + " ".join(f"{e[k]:7.1f}" if k in e else "      -" for k in cols))
    print("\ntimes (s)")
    for key, val in first.items():
        print(f"  ours first call   {key:12s} {val:7.2f}   second call {t_ours['second_call'][key]:7.2f}   "
              f"engine='jax': first {t_ours['jax_first_call'][key]:7.2f}  second {t_ours['jax_second_call'][key]:7.2f}")
    print(f"  p2p maps of the two engines agree on {100 * t_ours['engines_p2p_agreement']:.2f}% of the vertices")
    for key in ("icp", "zoomout100"):  # the plain variants are timed the same way
        print(f"  ours {key:12s} first {t_ours[key + '_first']:7.2f}  steady {t_ours[key]:7.2f}")
    for key, val in t_pyfm.items():
        print(f"  pyFM {key:12s} {val:7.2f}")
    for key, val in ratios.items():
        print(f"  {key}: {val:.2f}")
    payload = {"errors_x1000": errors, "timings_s": {"ours": t_ours, "pyfm": t_pyfm}, "ratios": ratios}
    path = write_results("match", payload, args.results_dir)
    print(f"\nwrote {path}")
    return payload


if __name__ == "__main__":
    main()
