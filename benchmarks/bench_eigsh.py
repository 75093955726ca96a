"""Eigensolvers: jaxspectral.eigsh (auto, shift-invert, LOBPCG cold and warm) against SciPy, speed and accuracy.

Usage::

    python benchmarks/bench_eigsh.py                       # lion (5k), cat (7k), cat sub1 (29k), sub2 (115k)
    python benchmarks/bench_eigsh.py --sizes cat --ks 100  # one cell
    python benchmarks/bench_eigsh.py --quick               # icosphere(3), k = 8, ~20 s
    python benchmarks/bench_eigsh.py --breakdown --sizes cat --ks 100 200  # where the block solver's time goes

float64 by default (``--float32`` for the LOBPCG methods only). Per (mesh, k) cell, interleaved in one
:class:`_timing.Suite`:

* ``scipy_si``: ``scipy.sparse.linalg.eigsh(C, k, M=M, sigma=-0.01)`` on CSC matrices built outside the
  timing: the reference for accuracy and the denominator of every ratio;
* ``scipy_lobpcg``: ``scipy.sparse.linalg.lobpcg`` on ``C + s M`` (``s`` = :func:`jaxspectral.default_shift`)
  with an LU (SuperLU, symmetric mode, the library's options) of ``C + s M`` as preconditioner, factorisation
  inside the timing, random block of ``k + max(4, k // 10)`` columns, absolute residual tolerance equal to our
  relative ``1e-9`` at the first non-zero eigenvalue (``1e-9 lambda_1 sqrt(median mass)``), ``maxiter=30``;
  failures (exceptions, non-convergence warnings) are recorded;
* ``scipy_cholmod``: the same with a CHOLMOD factor of ``C - sigma M`` (cholespy, factorised inside the timing) as
  ``OPinv``, what an expert does;
* ``ours_block`` / ``ours_arpack``: ``method="block"`` / ``"arpack"`` (the two host shift-invert solvers that
  ``"shift_invert"`` chooses between at ``BLOCK_MIN_K``); ``ours_si_warm``: the block solver with ``x0`` as below;
* ``--vjp``: the backward pass instead (see :func:`bench_vjp`);
* ``ours_auto``, ``ours_si``, ``ours_lobpcg``: ``jaxspectral.eigsh(C, M, k, method=..., return_info=True)``
  called eagerly, as a user would (LOBPCG builds its default preconditioner, a host factorisation, inside the
  call);
* ``ours_lobpcg_warm``: the same with ``x0=`` the ``k`` eigenvectors of a perturbed mesh (vertices plus
  ``1e-3 * bbox diagonal * N(0, 1)``, seed 0), i.e. an optimisation step;
* with ``--amg``: ``ours_lobpcg_amg`` (and ``_warm``), ``preconditioner=AMGPreconditioner.build(C, M)`` built
  inside the call.

First calls (compile for ours, warm-up for SciPy) are reported apart from the steady state. Cells whose reference
call takes longer than ``--single-call-s`` run every entry once ("single call": ``first_s`` only, compile
included); there ``ours_si`` is not re-run, being the code path ``auto`` takes on the CPU for ``n > DENSE_MAX_N``
without ``x0``. A method whose predicted time (its last ratio to the reference times the reference's time in this
cell) exceeds ``--max-call-s`` or the remaining ``--budget-s`` is skipped with the reason recorded.

Entries slower than ``--repeat-max-s`` (measured, or predicted from the last cell) are also timed by their one
call. Accuracy (of the first call's output): max relative eigenvalue error vs ``scipy_si`` (``|lam_i - ref_i| /
max(|ref_i|, ref_1)``, ``ref_1`` the first non-zero eigenvalue), M-orthonormality ``max |Phi^T M Phi - I|``, max
relative residual :func:`jaxspectral.relative_residuals` (the formula of ``info.residuals``).

Peak memory (``--mem-k``, default 100): each method once more in a fresh subprocess; it reports ``ru_maxrss`` of
the child and the peak RSS sampled every 2 ms during the call (psutil) minus the RSS just before it; with
``--mem-warm`` the measured call is the second one in that process (the first compiles ours), so the figure is the
solve's own memory, not the compiler's. The dense
solver (``method="dense"``, all pairs, O(n^3)) runs only there, once, for ``n <= --dense-max-n``.
Results: ``benchmarks/results/eigsh.json`` (``eigsh_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
import warnings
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
from jaxspectral._factor import cholmod_available, factorize_spd  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIGMA = -0.01
SCIPY_LOBPCG_MAXITER = 30
METHODS = ["scipy_si", "scipy_cholmod", "scipy_lobpcg", "ours_auto", "ours_si", "ours_si_warm", "ours_arpack",
           "ours_lobpcg", "ours_lobpcg_warm"]
AMG_METHODS = ["ours_lobpcg_amg", "ours_lobpcg_amg_warm"]
# order in which cells run (the targets first), so that a tight budget drops the least important cells
PRIORITY_K = [100, 200, 50]


def shared_dir() -> Path | None:
    env = os.environ.get("JAXSPECTRAL_SHARED")
    p = Path(env) if env else ROOT.parent / "shared"
    return p if (p / "data").is_dir() else None


def load_size(name: str) -> tuple[str, np.ndarray, np.ndarray]:
    """(label, V, F) for ``lion``, ``cat``, ``sub1``, ``sub2`` (cat subdivided) or ``ico<level>``."""
    if name.startswith("ico"):
        m = js.shapes.icosphere(int(name[3:]))
        return f"icosphere({name[3:]})", np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    shared = shared_dir()
    if shared is None:
        raise SystemExit("needs ../shared/data/pyfm (or $JAXSPECTRAL_SHARED); try --quick")
    fname = "lion-00.off" if name == "lion" else "cat-00.off"
    t = trimesh.load(shared / "data" / "pyfm" / fname, process=False, force="mesh")
    v, f = np.asarray(t.vertices, np.float64), np.asarray(t.faces, np.int64)
    levels = {"lion": 0, "cat": 0, "sub1": 1, "sub2": 2}[name]
    for _ in range(levels):
        v, f = trimesh.remesh.subdivide(v, f)
    label = fname[:-4] + (f" sub{levels}" if levels else "")
    return label, np.ascontiguousarray(v, np.float64), np.ascontiguousarray(f, np.int64)


def perturbed(V: np.ndarray, seed: int = 0, scale: float = 1e-3) -> np.ndarray:
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    return V + scale * diag * np.random.default_rng(seed).standard_normal(V.shape)


def guard(k: int) -> int:
    return max(4, k // 10)  # eigsh's default guard size


# -- the methods -----------------------------------------------------------------------------------------------------


def make_calls(C, M, k: int, x0, dtype, amg: bool, throw: bool = True):
    """name -> zero-argument callable returning (evals, evecs, extra-info dict)."""
    Cs, Ms = C.to_scipy().tocsc(), M.to_scipy().tocsc()
    shift = float(js.default_shift(M, C))
    n = C.shape[0]
    Cx, Mx = (C, M) if dtype == jnp.float64 else _cast(C, M, dtype)
    x0x = None if x0 is None else jnp.asarray(x0, dtype)

    def scipy_si():
        w, U = sla.eigsh(Cs, k, M=Ms, sigma=SIGMA)
        o = np.argsort(w)
        return w[o], U[:, o], {}

    rng = np.random.default_rng(0)
    X0 = rng.standard_normal((n, k + guard(k)))

    def scipy_cholmod():
        # what an expert does: ARPACK with a CHOLMOD factor of C - sigma M as OPinv (cholespy's binding, inside
        # the timing)
        A = (Cs - SIGMA * Ms).tocsr()
        f = factorize_spd(A, method="cholespy" if cholmod_available() else "auto")
        w, U = sla.eigsh(Cs, k, M=Ms, sigma=SIGMA, OPinv=f.as_linear_operator())
        o = np.argsort(w)
        return w[o], U[:, o], {"factor": f.kind}

    def scipy_lobpcg(ref_lam1):
        A = (Cs + shift * Ms).tocsc()
        lu = sla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        P = sla.LinearOperator((n, n), matvec=lu.solve, matmat=lu.solve, dtype=np.float64)
        tol = 1e-9 * ref_lam1 * float(np.sqrt(np.median(Ms.diagonal())))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            w, U = sla.lobpcg(A, X0, B=Ms, M=P, tol=tol, maxiter=SCIPY_LOBPCG_MAXITER, largest=False)
        o = np.argsort(w)[:k]
        msgs = sorted({str(c.message)[:200] for c in caught})
        return w[o] - shift, U[:, o], {"warnings": msgs, "tol_abs": tol}

    def ours(method, **kw):
        def call():
            e, v, info = js.eigsh(Cx, Mx, k, method=method, return_info=True, throw=throw, **kw)
            jax.block_until_ready((e, v, info))
            return e, v, {"iterations": int(info.iterations), "info_max_residual": float(jnp.max(info.residuals)),
                          "all_converged": bool(jnp.all(info.converged))}
        return call

    def ours_amg(warm):
        def call():
            from jaxspectral._precond import AMGPreconditioner

            P = AMGPreconditioner.build(Cx, Mx)
            kw = {"x0": x0x} if warm else {}
            return ours("lobpcg", preconditioner=P, **kw)()
        return call

    calls = {
        "scipy_si": scipy_si,
        "scipy_cholmod": scipy_cholmod,
        "scipy_lobpcg": scipy_lobpcg,
        "ours_auto": ours("auto"),
        "ours_si": ours("shift_invert"),
        "ours_si_warm": ours("block", x0=x0x),
        "ours_block": ours("block"),
        "ours_arpack": ours("arpack"),
        "ours_lobpcg": ours("lobpcg"),
        "ours_lobpcg_warm": ours("lobpcg", x0=x0x),
        "ours_dense": ours("dense"),
    }
    if amg:
        calls["ours_lobpcg_amg"] = ours_amg(False)
        calls["ours_lobpcg_amg_warm"] = ours_amg(True)
    return calls


def _cast(C, M, dtype):
    c = js.SymmetricSparse(C.pattern, C.diag.astype(dtype), C.offdiag.astype(dtype))
    m = js.SymmetricSparse(M.pattern, M.diag.astype(dtype), M.offdiag.astype(dtype))
    return c, m


def accuracy(C, M, evals, evecs, ref) -> dict:
    evals = np.asarray(evals, np.float64)
    evecs = np.asarray(evecs, np.float64)
    Ms = M.to_scipy()
    nz = ref[ref > 1e-8 * ref[-1]]
    lam1 = float(nz[0]) if nz.size else 1.0
    rel = np.abs(evals - ref) / np.maximum(np.abs(ref), lam1)
    gram = evecs.T @ (Ms @ evecs)
    res = js.relative_residuals(C, M, jnp.asarray(evals), jnp.asarray(evecs))
    return {
        "max_rel_eval_err": float(rel.max()),
        "m_orth_err": float(np.abs(gram - np.eye(gram.shape[0])).max()),
        "max_rel_residual": float(jnp.max(res)),
    }


# -- peak memory in a subprocess -------------------------------------------------------------------------------------


def _rss() -> int:
    import psutil

    return psutil.Process().memory_info().rss


def mem_child(spec: dict) -> dict:
    """Run one method once in this (fresh) process; peak RSS measures."""
    label, V, F = load_size(spec["size"])
    mesh = js.Mesh(V, F)
    C, M = js.laplacian(mesh, mass="lumped")
    jax.block_until_ready((C.diag, M.diag))
    x0 = np.load(spec["x0"]) if spec.get("x0") else None
    dtype = jnp.float32 if spec.get("float32") else jnp.float64
    calls = make_calls(C, M, spec["k"], x0, dtype, spec["method"].startswith("ours_lobpcg_amg"),
                       throw=not spec.get("no_throw", False))
    fn = calls[spec["method"]]
    if spec["method"] in ("ours_auto", "ours_si", "ours_block", "ours_arpack"):
        # the pairs only, as the peers return them: no EigshInfo (the block solver's info.block is an (n, b)
        # array of its own beside the eigenvectors)
        method = {"ours_auto": "auto", "ours_si": "shift_invert"}.get(spec["method"], spec["method"][5:])
        Cm, Mm = (C, M) if dtype == jnp.float64 else _cast(C, M, dtype)

        def fn(method=method):
            jax.block_until_ready(js.eigsh(Cm, Mm, spec["k"], method=method))
    if spec["method"] == "scipy_lobpcg":
        fn = lambda f=fn: f(spec["lam1"])
    if spec.get("warm"):
        fn()  # compilation (ours) and first-call set-up (both) outside the measured call
    before = _rss()
    maxrss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    peak = [before]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            peak[0] = max(peak[0], _rss())
            time.sleep(0.002)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.perf_counter()
    err = None
    try:
        fn()
    except Exception as e:  # recorded, not raised
        err = f"{type(e).__name__}: {str(e)[:300]}"
    wall = time.perf_counter() - t0
    stop.set()
    th.join()
    peak[0] = max(peak[0], _rss())
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    mib = 1.0 / 1024**2
    return {
        "wall_s": wall, "error": err, "rss_before_mib": before * mib,
        "sampled_peak_minus_before_mib": (peak[0] - before) * mib,
        "ru_maxrss_mib": maxrss / 1024, "ru_maxrss_before_call_mib": maxrss_before / 1024,
    }


def run_mem(size: str, k: int, method: str, x0_path: str | None, lam1: float, float32: bool, timeout: float,
            no_throw: bool = False, warm: bool = False) -> dict:
    spec = {"size": size, "k": k, "method": method, "x0": x0_path, "lam1": lam1, "float32": float32,
            "no_throw": no_throw, "warm": warm}
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    try:
        proc = subprocess.run([sys.executable, __file__, "--mem-child", json.dumps(spec)], capture_output=True,
                              text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout:.0f} s"}
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("MEMJSON ")]
    if proc.returncode != 0 or not lines:
        return {"error": f"child rc={proc.returncode}: {proc.stderr[-500:]}"}
    return json.loads(lines[-1][8:])


# -- one cell --------------------------------------------------------------------------------------------------------


class Budget:
    def __init__(self, total_s: float, max_call_s: float):
        self.t0 = time.perf_counter()
        self.total, self.max_call = total_s, max_call_s
        self.ratio: dict[str, float] = {}  # method -> last first-call time / reference first-call time

    def left(self) -> float:
        return self.total - (time.perf_counter() - self.t0)

    def skip_reason(self, method: str, ref_s: float, calls: int) -> str | None:
        r = self.ratio.get(method)
        if r is None:
            return None
        pred = r * ref_s
        if pred > self.max_call:
            return f"predicted {pred:.0f} s per call (ratio {r:.2f} x reference {ref_s:.1f} s) > --max-call-s"
        if pred * calls > self.left():
            return f"predicted {pred * calls:.0f} s for {calls} calls > {self.left():.0f} s left of --budget-s"
        return None


def bench_cell(size: str, label: str, mesh, C, M, k: int, methods: list[str], budget: Budget, args,
               x0_cache: dict) -> dict:
    n = C.shape[0]
    out: dict = {"mesh": label, "size": size, "n_vertices": n, "k": k, "skipped": {}, "failures": {}}
    dtype = jnp.float32 if args.float32 else jnp.float64
    Cs, Ms = C.to_scipy().tocsc(), M.to_scipy().tocsc()

    # the reference, timed first (its time decides the mode and predicts the others)
    t0 = time.perf_counter()
    w, U = sla.eigsh(Cs, k, M=Ms, sigma=SIGMA)
    ref_first = time.perf_counter() - t0
    o = np.argsort(w)
    ref, ref_vecs = w[o], U[:, o]
    lam1 = float(ref[ref > 1e-8 * ref[-1]][0])
    single = ref_first > args.single_call_s
    out["mode"] = "single call" if single else "steady"
    calls_per = 1 if single else 1 + args.rounds

    x0 = None
    want_warm = any(m.endswith("_warm") for m in methods)
    if want_warm:
        # eigenvectors of the perturbed mesh, computed once per mesh for the largest k (sliced for smaller k);
        # --x0-cache keeps them on disk across runs (e.g. the float64 and float32 runs of gpu.sh)
        kx = max(k, x0_cache.get("k_max", {}).get(size, k))
        have = x0_cache.get(size)
        disk = Path(args.x0_cache) / f"x0_{size}_{n}_{kx}.npy" if args.x0_cache else None
        if (have is None or have.shape[1] < k) and disk is not None and disk.exists():
            x0_cache[size] = have = np.load(disk)
        if have is None or have.shape[1] < k:
            pm = mesh.replace(vertices=jnp.asarray(perturbed(np.asarray(mesh.vertices))))
            Cp, Mp = js.laplacian(pm, mass="lumped")
            t0 = time.perf_counter()
            wp, Up = sla.eigsh(Cp.to_scipy().tocsc(), kx, M=Mp.to_scipy().tocsc(), sigma=SIGMA)
            x0_cache[size] = have = np.ascontiguousarray(Up[:, np.argsort(wp)])
            out["x0_setup_s"] = time.perf_counter() - t0
            if disk is not None:
                disk.parent.mkdir(parents=True, exist_ok=True)
                np.save(disk, have)
        x0 = np.ascontiguousarray(have[:, :k])
    calls = make_calls(C, M, k, x0, dtype, args.amg, throw=not args.no_throw)
    calls["scipy_lobpcg"] = (lambda f: (lambda: f(lam1)))(calls["scipy_lobpcg"])

    results: dict = {}
    once: dict[str, float] = {}  # entries timed by one call only (too slow to repeat)
    suite = Suite(repeat=1, min_time=args.min_time, rounds=args.rounds)
    for name in methods:
        if name == "scipy_si":
            continue
        if single and name == "ours_si" and n > js.DENSE_MAX_N and "ours_auto" in methods:
            out["skipped"][name] = "single-call cell: same code path as ours_auto (CPU, n > DENSE_MAX_N, no x0)"
            continue
        why = budget.skip_reason(name, ref_first, calls_per)
        if why:
            out["skipped"][name] = why
            continue
        fn = calls[name]

        def keep(fn=fn, name=name):
            results[name] = fn()
            return results[name]

        t0 = time.perf_counter()
        try:
            if single:
                keep()
                suite._first[name] = time.perf_counter() - t0
            elif name in budget.ratio and budget.ratio[name] * ref_first > args.repeat_max_s:
                keep()  # predicted too slow to repeat: its one call is its time
                once[name] = time.perf_counter() - t0
            elif name.startswith("ours"):
                suite.add_jax(name, keep)
            else:
                suite.add_host(name, keep)
        except Exception as e:  # a failing solver is a result, not a crash
            msg = " | ".join(ln.strip() for ln in str(e).splitlines() if "converge" in ln or "Error" in ln)
            out["failures"][name] = f"{type(e).__name__}: {(msg or str(e))[:400]}"
            print(f"    {name}: FAILED {out['failures'][name][:200]}", flush=True)
            budget.ratio[name] = (time.perf_counter() - t0) / ref_first
            continue
        dt = time.perf_counter() - t0
        budget.ratio[name] = dt / ref_first
        if not single and name in suite._calls and dt > args.repeat_max_s:  # too slow to repeat: first call only
            del suite._calls[name]
            once[name] = suite._first.pop(name)
            suite._jax.discard(name)
        print(f"    {name}: first call {dt:.2f} s", flush=True)
    # the reference joins the steady rounds too (its first call above was the warm-up)
    if single:
        suite._first["scipy_si"] = ref_first
        timings = {name: {"first_s": t, "median_s": t, "min_s": t, "max_s": t, "repeats": 0, "single_call": True}
                   for name, t in suite._first.items()}
        results["scipy_si"] = (ref, ref_vecs, {})
    elif args.ref_once:  # the reference's one call only (e.g. gpu.sh, where it is the slow part)
        timings = suite.run()
        timings["scipy_si"] = {"first_s": ref_first, "median_s": ref_first, "min_s": ref_first, "max_s": ref_first,
                               "repeats": 0, "single_call": True}
        results["scipy_si"] = (ref, ref_vecs, {})
    else:
        suite._first["scipy_si"] = ref_first
        suite._calls["scipy_si"] = lambda: results.__setitem__("scipy_si", calls["scipy_si"]())
        timings = suite.run()
        timings["scipy_si"]["first_s"] = ref_first
    for name, t in once.items():
        timings[name] = {"first_s": t, "median_s": t, "min_s": t, "max_s": t, "repeats": 0, "single_call": True}
    out["timings"] = timings

    acc = {}
    for name, (e, v, extra) in results.items():
        acc[name] = {**accuracy(C, M, e, v, ref), **extra}
    out["accuracy"] = acc
    ref_med = timings["scipy_si"]["median_s"]
    out["ratios_vs_scipy_si"] = {name: t["median_s"] / ref_med for name, t in timings.items() if name != "scipy_si"}
    out["ratios_vs_scipy_si_min"] = {name: t["min_s"] / timings["scipy_si"]["min_s"] for name, t in timings.items()
                                     if name != "scipy_si"}
    if "scipy_cholmod" in timings:
        ref2 = timings["scipy_cholmod"]
        out["ratios_vs_scipy_cholmod"] = {name: t["median_s"] / ref2["median_s"] for name, t in timings.items()
                                          if name != "scipy_cholmod"}
        out["ratios_vs_scipy_cholmod_min"] = {name: t["min_s"] / ref2["min_s"] for name, t in timings.items()
                                              if name != "scipy_cholmod"}
    if "ours_lobpcg" in timings and "ours_lobpcg_warm" in timings:
        out["warm_speedup_over_cold"] = timings["ours_lobpcg"]["median_s"] / timings["ours_lobpcg_warm"]["median_s"]
    out["lam1"] = lam1
    out["ref_evals_head"] = [float(x) for x in ref[:5]]
    return out


# -- tables ----------------------------------------------------------------------------------------------------------


SHORT = {"scipy_si": "SciPy SI", "scipy_cholmod": "SciPy+CHOLMOD", "scipy_lobpcg": "SciPy LOBPCG", "ours_auto": "auto",
         "ours_si": "ours SI", "ours_si_warm": "block warm", "ours_block": "block", "ours_arpack": "ours ARPACK",
         "ours_lobpcg": "LOBPCG cold", "ours_lobpcg_warm": "LOBPCG warm", "ours_lobpcg_amg": "LOBPCG AMG",
         "ours_lobpcg_amg_warm": "LOBPCG AMG warm", "ours_dense": "dense"}


def tables(cells: list[dict], methods: list[str]) -> str:
    cells = sorted(cells, key=lambda c: (c["n_vertices"], c["k"]))
    head = ["mesh", "n", "k", "mode"]
    key = lambda c: [c["mesh"], str(c["n_vertices"]), str(c["k"]), c["mode"]]

    def cell_t(c, m, field="median_s"):
        t = c["timings"].get(m)
        if t is None:
            return "fail" if m in c["failures"] else "skip"
        return ms(t[field]) + ("*" if t.get("single_call") and field == "median_s" else "")

    t1 = _table(head + [SHORT[m] for m in methods], [key(c) + [cell_t(c, m) for m in methods] for c in cells])
    rmeth = [m for m in methods if m != "scipy_si"]
    t2 = _table(head[:3] + [SHORT[m] for m in rmeth] + ["warm/cold speedup"],
                [key(c)[:3] + [f"{c['ratios_vs_scipy_si'][m]:.2f}" if m in c["ratios_vs_scipy_si"] else "-"
                               for m in rmeth]
                 + [f"{c['warm_speedup_over_cold']:.1f}" if "warm_speedup_over_cold" in c else "-"] for c in cells])
    ours = [m for m in methods if m.startswith("ours")]
    t2b = _table(head[:3] + [SHORT[m] for m in methods if m != "scipy_cholmod"],
                 [key(c)[:3] + [f"{c['ratios_vs_scipy_cholmod'][m]:.2f}" if m in c.get("ratios_vs_scipy_cholmod", {})
                                else "-" for m in methods if m != "scipy_cholmod"] for c in cells])
    t3 = _table(head[:3] + [f"1st {SHORT[m]}" for m in ours],
                [key(c)[:3] + [cell_t(c, m, "first_s") for m in ours] for c in cells])
    rows = []
    for c in cells:
        for m, a in c["accuracy"].items():
            rows.append(key(c)[:3] + [SHORT.get(m, m), f"{a['max_rel_eval_err']:.1e}", f"{a['m_orth_err']:.1e}",
                                      f"{a['max_rel_residual']:.1e}", str(a.get("iterations", "-"))])
    t4 = _table(head[:3] + ["method", "eval err", "M-orth err", "max residual", "iters"], rows)
    return (f"Wall time (ms; median of the steady state; *: one call only, compile included):\n\n{t1}\n\n"
            f"Ratio to SciPy shift-invert (same cell, medians):\n\n{t2}\n\n"
            f"Ratio to SciPy + CHOLMOD OPinv (same cell, medians):\n\n{t2b}\n\n"
            f"First calls of ours (ms; compile + run):\n\n{t3}\n\nAccuracy (vs SciPy shift-invert):\n\n{t4}")


def mem_table(mem: list[dict]) -> str:
    rows = [[r["mesh"], str(r["n_vertices"]), str(r["k"]), r["method"],
             f"{r.get('wall_s', float('nan')):.2f}", f"{r.get('sampled_peak_minus_before_mib', float('nan')):.0f}",
             f"{r.get('ru_maxrss_mib', float('nan')):.0f}", (r.get("error") or "")[:60]] for r in mem]
    return _table(["mesh", "n", "k", "method", "1 call (s)", "peak - before (MiB)", "ru_maxrss (MiB)", "error"], rows)


# -- the backward pass of an eigenvector loss -----------------------------------------------------------------------

VJP_METHODS = ["block", "arpack"]


def bench_vjp(sizes: list[str], k: int, methods: list[str], rounds: int, fd: bool) -> list[dict]:
    """``loss(P) = sum(hks(lam, phi, [0.01, 0.1])**2)`` through ``eigsh(..., k, method)`` (exact VJP): the jitted
    forward and the jitted ``value_and_grad``, interleaved per mesh; the gradient of each method against the first
    one's, and a central-difference check of the first method along a random direction."""
    out = []
    times = jnp.asarray([0.01, 0.1])
    for size in sizes:
        label, V, F = load_size(size)
        mesh = js.Mesh(V, F)
        P = jnp.asarray(mesh.vertices)

        def loss(P, method, mesh=mesh):
            C, M = js.laplacian(mesh.replace(vertices=P), mass="lumped")
            w, U = js.eigsh(C, M, k, method)
            return jnp.sum(js.hks(w, U, times) ** 2)

        suite = Suite(repeat=1, min_time=0.0, rounds=rounds)
        grads = {}
        for m in methods:
            fwd = jax.jit(lambda P, m=m: loss(P, m))
            vg = jax.jit(jax.value_and_grad(lambda P, m=m: loss(P, m)))
            suite.add_jax(f"{m}_fwd", fwd, P)
            suite.add_jax(f"{m}_value_and_grad", vg, P)
            grads[m] = np.asarray(vg(P)[1])
            print(f"    {label}: {m} first calls done", flush=True)
        t = suite.run()
        cell = {"mesh": label, "size": size, "n_vertices": int(P.shape[0]), "k": k, "timings": t,
                "ratio_vg_over_fwd": {m: t[f"{m}_value_and_grad"]["median_s"] / t[f"{m}_fwd"]["median_s"]
                                      for m in methods},
                "ratio_vg_over_fwd_min": {m: t[f"{m}_value_and_grad"]["min_s"] / t[f"{m}_fwd"]["min_s"]
                                          for m in methods}}
        g0 = grads[methods[0]]
        cell["grad_rel_diff_vs_" + methods[0]] = {m: float(np.linalg.norm(grads[m] - g0) / np.linalg.norm(g0))
                                                  for m in methods[1:]}
        if fd:
            d = np.random.default_rng(0).standard_normal(P.shape)
            d /= np.linalg.norm(d)
            h = 1e-5 * float(np.linalg.norm(np.ptp(V, axis=0)))
            f = jax.jit(lambda P: loss(P, methods[0]))
            fd_val = (float(f(P + h * d)) - float(f(P - h * d))) / (2 * h)
            an = float(np.sum(g0 * d))
            cell["fd_check"] = {"step": h, "directional_fd": fd_val, "directional_vjp": an,
                                "rel_err": abs(fd_val - an) / max(abs(fd_val), 1e-300)}
        print(f"  {label} k={k}: " + ", ".join(
            f"{m}: fwd {ms(t[m + '_fwd']['median_s'])} ms, value+grad {ms(t[m + '_value_and_grad']['median_s'])} ms "
            f"({cell['ratio_vg_over_fwd'][m]:.2f}x)" for m in methods)
            + f"; grad diff {cell['grad_rel_diff_vs_' + methods[0]]}" + (f"; FD {cell['fd_check']}" if fd else ""),
            flush=True)
        out.append(cell)
    return out


# -- where the block solver's time goes -------------------------------------------------------------------------------


def bench_breakdown(sizes: list[str], ks: list[int], reps: int) -> list[dict]:
    """CPU time (``time.process_time``, best of ``reps``) of the CHOLMOD peer (``scipy_cholmod``, factorisation
    included) and of the host block solver (:func:`jaxspectral._block_eigsh.block_shift_invert` for ``k + 1``
    pairs, as ``eigsh`` calls it; factorisation included), with the solver's phases: the factorisation, the
    inverse applications (``op``: solves and mass scaling), the Cholesky QR of the new blocks, the Rayleigh-Ritz
    tests (``ritz``: probes, the final test and the Ritz vectors ``V S``), the purification and the rest (the
    Gram-Schmidt products against the basis). CPU time, not wall time, so that a shared machine distorts less."""
    import collections

    import jaxspectral._block_eigsh as B

    acc: dict[str, float] = collections.defaultdict(float)
    originals = {}

    def wrap(obj, name, label):
        f = getattr(obj, name)
        originals[(obj, name)] = f

        def g(*a, **kw):
            t = time.process_time()
            try:
                return f(*a, **kw)
            finally:
                acc[label] += time.process_time() - t

        setattr(obj, name, g)

    wrap(B._Space, "op", "op")
    wrap(B, "_orthonormalize", "cholqr")
    wrap(B, "_finish", "purify")
    wrap(B, "_ritz", "ritz")
    out = []
    try:
        for size in sizes:
            label, V, F = load_size(size)
            C, M = js.laplacian(js.Mesh(V, F), mass="lumped")
            Cs, Ms = C.to_scipy().tocsr(), M.to_scipy().tocsr()
            shift = float(js.default_shift(M, C))
            for k in ks:
                best: dict[str, float] = collections.defaultdict(lambda: float("inf"))
                for _ in range(reps):
                    t0 = time.process_time()
                    f = factorize_spd((Cs - SIGMA * Ms).tocsr(), method="cholmod" if cholmod_available() else "auto")
                    w, _ = sla.eigsh(Cs.tocsc(), k, M=Ms.tocsc(), sigma=SIGMA, OPinv=f.as_linear_operator())
                    best["peer"] = min(best["peer"], time.process_time() - t0)
                    acc.clear()
                    t0 = time.process_time()
                    f = factorize_spd((Cs - SIGMA * Ms).tocsr())
                    acc["factor"] = time.process_time() - t0
                    r = B.block_shift_invert(Cs, Ms, k + 1, SIGMA, res_shift=shift, tol=1e-10, factor=f)
                    tot = time.process_time() - t0
                    best["ours"] = min(best["ours"], tot)
                    for a, b in acc.items():
                        best[a] = min(best[a], b)
                    best["rest"] = min(best["rest"], tot - sum(acc.values()))
                ref = np.sort(w)
                cell = {"mesh": label, "n_vertices": int(C.shape[0]), "k": k, "reps": reps,
                        "cpu_s": dict(best), "ratio_ours_over_peer": best["ours"] / best["peer"],
                        "solve_columns": r.applied, "cycles": r.restarts,
                        "max_rel_eval_err": float(np.max(np.abs(r.evals[:k] - ref) / np.maximum(np.abs(ref), ref[1])))}
                print(f"  {label} k={k}: ours / peer {cell['ratio_ours_over_peer']:.2f} (CPU s: "
                      + ", ".join(f"{a} {b:.3f}" for a, b in best.items()) + f"); {r.applied} solve columns, "
                      f"{r.restarts} cycles", flush=True)
                out.append(cell)
    finally:
        for (obj, name), f in originals.items():
            setattr(obj, name, f)
    return out


# -- main ------------------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="icosphere(3), k = 8, few repeats")
    ap.add_argument("--sizes", nargs="+", default=None, help="lion cat sub1 sub2 (or ico<level>)")
    ap.add_argument("--ks", nargs="+", type=int, default=None)
    ap.add_argument("--methods", nargs="+", default=None,
                    help=f"subset of {METHODS + AMG_METHODS} or ours_dense (timed with the others when named)")
    ap.add_argument("--amg", action="store_true", help="also ours LOBPCG with the AMG preconditioner")
    ap.add_argument("--float32", action="store_true", help="ours in float32 (SciPy stays float64)")
    ap.add_argument("--budget-s", type=float, default=1500.0)
    ap.add_argument("--max-call-s", type=float, default=150.0)
    ap.add_argument("--single-call-s", type=float, default=25.0)
    ap.add_argument("--repeat-max-s", type=float, default=40.0, help="entries slower than this run once only")
    ap.add_argument("--no-throw", action="store_true",
                    help="eigsh(throw=False): time non-converged solves too (info.converged is recorded)")
    ap.add_argument("--ref-once", action="store_true", help="time the SciPy reference once, not in the rounds")
    ap.add_argument("--x0-cache", default=None, help="directory keeping the warm-start blocks across runs")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--min-time", type=float, default=4.0)
    ap.add_argument("--mem-k", type=int, default=100, help="k of the peak-memory subprocess runs (0: none)")
    ap.add_argument("--mem-methods", nargs="+", default=None, help="methods of the memory runs (default: all run)")
    ap.add_argument("--mem-warm", action="store_true",
                    help="measure each method's second call in its subprocess (compilation outside the figure)")
    ap.add_argument("--dense-max-n", type=int, default=7500)
    ap.add_argument("--name", default=None, help="results file name (default eigsh / eigsh_quick)")
    ap.add_argument("--results-dir", default=None)
    ap.add_argument("--vjp", action="store_true",
                    help="only the backward-pass benchmark: an HKS eigenvector loss, value+grad against forward")
    ap.add_argument("--vjp-k", type=int, default=50)
    ap.add_argument("--vjp-methods", nargs="+", default=VJP_METHODS)
    ap.add_argument("--no-fd", action="store_true", help="--vjp without the central-difference check")
    ap.add_argument("--breakdown", action="store_true",
                    help="only the CPU-time breakdown of the block solver against the CHOLMOD peer (host, no JAX)")
    ap.add_argument("--breakdown-reps", type=int, default=3)
    ap.add_argument("--mem-child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.mem_child:
        print("MEMJSON " + json.dumps(mem_child(json.loads(args.mem_child))), flush=True)
        return {}
    if args.breakdown:
        t0 = time.perf_counter()
        cells = bench_breakdown(args.sizes or ["cat"], args.ks or [100, 200], args.breakdown_reps)
        payload = {"command": "python benchmarks/bench_eigsh.py " + " ".join(sys.argv[1:] if argv is None else argv),
                   "breakdown_cells": cells, "total_wall_s": time.perf_counter() - t0}
        path = write_results(args.name or "eigsh_breakdown", payload, args.results_dir)
        print(f"wrote {path}")
        return payload
    if args.vjp:
        t0 = time.perf_counter()
        sizes = args.sizes or (["ico4"] if args.quick else ["cat", "sub1", "sub2"])
        cells = bench_vjp(sizes, args.vjp_k, args.vjp_methods, args.rounds, not args.no_fd)
        payload = {"command": "python benchmarks/bench_eigsh.py " + " ".join(sys.argv[1:] if argv is None else argv),
                   "vjp_cells": cells, "total_wall_s": time.perf_counter() - t0}
        path = write_results(args.name or "eigsh_vjp", payload, args.results_dir)
        print(f"wrote {path}")
        return payload
    if args.quick:
        sizes, ks = args.sizes or ["ico3"], args.ks or [8]
        args.rounds, args.min_time = 1, 0.2
        if args.mem_k == 100:
            args.mem_k = ks[0]
        args.mem_methods = args.mem_methods or ["scipy_si"]
        # auto is the dense path below DENSE_MAX_N (compile-heavy); the quick run checks the other paths
        args.methods = args.methods or [m for m in METHODS if m != "ours_auto"]
    else:
        sizes, ks = args.sizes or ["lion", "cat", "sub1", "sub2"], args.ks or [50, 100, 200]
    methods = args.methods or (METHODS + (AMG_METHODS if args.amg else []))
    args.amg = args.amg or any("amg" in m for m in methods)
    if "scipy_si" not in methods:
        methods = ["scipy_si"] + methods
    budget = Budget(args.budget_s, args.max_call_s)
    jax.block_until_ready(js.eigsh(*js.laplacian(js.shapes.icosphere(1)), 3, method="dense"))  # JAX start-up

    loaded = {}
    for s in sizes:
        label, V, F = load_size(s)
        mesh = js.Mesh(V, F)
        C, M = js.laplacian(mesh, mass="lumped")
        loaded[s] = (label, mesh, C, M)
    order = sorted(((s, k) for s in sizes for k in ks),
                   key=lambda sk: (PRIORITY_K.index(sk[1]) if sk[1] in PRIORITY_K else 9, sizes.index(sk[0])))
    cells, skipped_cells = [], []
    x0_cache: dict = {"k_max": {s: max(k for k in ks if k + guard(k) < loaded[s][2].shape[0]) for s in sizes
                                if any(k + guard(k) < loaded[s][2].shape[0] for k in ks)}}
    mem = []
    for s, k in order:
        label, mesh, C, M = loaded[s]
        n = C.shape[0]
        if k + guard(k) >= n:
            continue
        if budget.left() < 30:
            skipped_cells.append({"size": s, "k": k, "reason": "budget exhausted"})
            continue
        print(f"{label} ({n} vertices), k = {k} ({budget.left():.0f} s of budget left) ...", flush=True)
        cell = bench_cell(s, label, mesh, C, M, k, methods, budget, args, x0_cache)
        cells.append(cell)
        if k == args.mem_k:
            x0_path = None
            if s in x0_cache:
                x0_path = str(Path(tempfile.gettempdir()) / f"bench_eigsh_x0_{os.getpid()}_{s}_{k}.npy")
                np.save(x0_path, x0_cache[s][:, :k])
            mem_methods = [m for m in methods if m in cell["timings"]]
            if args.mem_methods:
                mem_methods = [m for m in args.mem_methods if m in cell["timings"] or m == "ours_dense"]
            elif n <= args.dense_max_n and "ours_dense" not in mem_methods:
                mem_methods.append("ours_dense")
            for m in mem_methods:
                t_est = cell["timings"][m]["first_s"] if m in cell["timings"] else 0.0
                if m != "ours_dense" and t_est * 1.5 + 10 > budget.left():
                    mem.append({"mesh": label, "n_vertices": n, "k": k, "method": m, "error": "skipped: budget"})
                    continue
                print(f"    peak memory: {m} ...", flush=True)
                timeout = 600.0 if m == "ours_dense" else max(60.0, 3 * t_est + 60)
                r = run_mem(s, k, m, x0_path, cell["lam1"], args.float32, timeout=timeout * (2 if args.mem_warm else 1),
                            no_throw=args.no_throw, warm=args.mem_warm)
                mem.append({"mesh": label, "n_vertices": n, "k": k, "method": m, **r})
            if x0_path:
                os.unlink(x0_path)

    methods_shown = [m for m in methods if any(m in c["timings"] or m in c["failures"] for c in cells)]
    print()
    print(tables(cells, methods_shown))
    if mem:
        how = "the second call in a fresh subprocess" if args.mem_warm else "one call in a fresh subprocess"
        print(f"\nPeak memory ({how}):\n\n" + mem_table(mem))
    targets = {}
    for c in cells:
        r = c["ratios_vs_scipy_si"]
        r2 = c.get("ratios_vs_scipy_cholmod", {})
        targets[f"{c['size']} k={c['k']}"] = {
            "auto_vs_cholmod": r2.get("ours_auto"),
            "auto_le_1.1": r.get("ours_auto", float("inf")) <= 1.1 if "ours_auto" in r else None,
            "lobpcg_cold_le_3": r.get("ours_lobpcg", float("inf")) <= 3.0 if "ours_lobpcg" in r else None,
            "lobpcg_warm_le_0.5": r.get("ours_lobpcg_warm", float("inf")) <= 0.5 if "ours_lobpcg_warm" in r else None,
        }
    print("\ntargets:", json.dumps(targets))
    payload = {
        "command": "python benchmarks/bench_eigsh.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "quick": args.quick,
        "settings": {k: v for k, v in vars(args).items() if k != "mem_child"}
        | {"dtype": "float32" if args.float32 else "float64", "sigma": SIGMA},
        "cells": cells,
        "skipped_cells": skipped_cells,
        "memory": mem,
        "targets": targets,
        "total_wall_s": time.perf_counter() - budget.t0,
    }
    name = args.name or ("eigsh_quick" if args.quick else "eigsh")
    path = write_results(name, payload, args.results_dir)
    print(f"wrote {path} ({payload['total_wall_s']:.0f} s)")
    return payload


if __name__ == "__main__":
    main()
