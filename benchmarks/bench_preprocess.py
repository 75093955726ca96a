"""Dataset preprocessing (``jaxspectral.nn._cache.preprocess``): DiffusionNet's operators of a 20-mesh folder with
a local process pool of 1 and 2 workers, a local two-worker Dask cluster, and in-process, startup apart.

Usage::

    python benchmarks/bench_preprocess.py            # 20 deformed copies of pyFM's lion (5000 vertices), k = 128
    python benchmarks/bench_preprocess.py --quick    # 4 copies of a 642-vertex sphere, k = 16, one round

The meshes are smooth random deformations of ``lion-00.off`` (from ``../shared/data/pyfm`` or
``$JAXSPECTRAL_DATA``; without it a 5000-vertex torus), written as ``.off`` files to a temporary folder. All have
the same connectivity, so every worker compiles its programs once.

For each engine the workers are started and warmed up first on ``2 x workers`` other copies (the ``startup_s``
reported: spawning, importing jaxspectral, compiling, and those shapes), then the 20-mesh folder is preprocessed
into an empty cache on the warm workers (``steady_s``), in ``--rounds`` rounds interleaved over the engines so
that load from other processes hits every engine alike (the Dask cluster runs its rounds after the others, alone:
while it is up it takes CPU from everything else). Engines:

* ``process_1``, ``process_2``: :func:`worker_pool` of 1 / 2 spawned single-threaded processes (``executor=``);
* ``dask_2``: ``distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True)``;
* ``serial``: in this process (``OPENBLAS_NUM_THREADS=1`` is set before NumPy loads, as the workers have).

The entries of every engine are checked to be identical (bit for bit) to the serial ones. The headline is
``steady(process_1) / steady(process_2)`` (target >= 1.7 on a machine with two free cores). Besides wall time,
the CPU seconds of the processes doing the work (from ``/proc``: pool workers, Dask workers, or this process) give
``cpu_per_shape_s`` and ``cores_busy`` (CPU / wall): on a shared machine ``cores_busy`` well below the worker
count means the workers waited for a core, not for each other. ``parent_cpu_s``: the CPU seconds of this process
during a pool or Dask run (submission, the hit check, collecting results), the work that competes with the workers
for the cores; it does not depend on the load as wall times do. Results go to
``benchmarks/results/preprocess.json`` (``preprocess_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # the in-process baseline gets what the workers get: one BLAS thread

import argparse  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from _timing import write_results  # noqa: E402

import jaxspectral as js  # noqa: E402
from jaxspectral.nn._cache import preprocess, worker_pool  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def base_mesh(quick: bool) -> tuple[str, js.Mesh]:
    """The mesh the copies deform: pyFM's lion (5000 vertices), a 5000-vertex torus without the data, or a
    642-vertex icosphere with ``--quick``."""
    if quick:
        return "icosphere(3)", js.shapes.icosphere(3)
    for folder in (os.environ.get("JAXSPECTRAL_DATA"), ROOT.parent / "shared" / "data" / "pyfm"):
        if folder and (Path(folder) / "lion-00.off").is_file():
            return "lion-00", js.load_mesh(Path(folder) / "lion-00.off")
    return "torus(100, 50)", js.shapes.torus(100, 50)


def write_copies(mesh: js.Mesh, folder: Path, count: int, seed: int) -> Path:
    """``count`` smooth random deformations of ``mesh`` as ``folder/off/shape_XXX.off``."""
    v = np.asarray(mesh.vertices, np.float64)
    v = (v - v.mean(0)) / np.linalg.norm(v - v.mean(0), axis=1).max()
    rng = np.random.default_rng(seed)
    (folder / "off").mkdir(parents=True)
    for i in range(count):
        a, b = rng.normal(size=3), rng.normal(size=3)
        w = v * (1.0 + 0.15 * np.tanh(v @ a))[:, None] + 0.05 * np.sin(v @ b)[:, None] * b / np.linalg.norm(b)
        js.save_mesh(js.Mesh(w, mesh.faces), folder / "off" / f"shape_{i:03d}.off")
    return folder


def process_cpu(pids: list[int]) -> float:
    """User + system CPU seconds of processes so far (Linux ``/proc``; 0 where unavailable)."""
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            pass
    return total


def engine_pids(kw: dict) -> list[int]:
    """The processes that do an engine's work: the pool's workers, the Dask workers, or this process."""
    if "executor" in kw:
        return [p.pid for p in kw["executor"]._processes.values()]
    if "client" in kw:
        return list(kw["client"].run(os.getpid).values())
    return [os.getpid()]


def leaves(paths: list[Path]) -> list[dict[str, np.ndarray]]:
    out = []
    for p in paths:
        with np.load(p) as z:
            out.append({n: z[n] for n in z.files if n.startswith("leaf_")})
    return out


def identical(a: list[dict[str, np.ndarray]], b: list[dict[str, np.ndarray]]) -> bool:
    return len(a) == len(b) and all(x.keys() == y.keys() and all(np.array_equal(x[n], y[n]) for n in x)
                                    for x, y in zip(a, b, strict=True))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="4 small meshes, k = 16, one round")
    parser.add_argument("--rounds", type=int, default=None, help="steady-state rounds per engine (default 2)")
    parser.add_argument("--no-dask", action="store_true", help="skip the Dask cluster")
    parser.add_argument("--results-dir", default=None, help="where to write the JSON (default benchmarks/results)")
    args = parser.parse_args(argv)
    quick = args.quick
    count, k = (4, 16) if quick else (20, 128)
    rounds = args.rounds or (1 if quick else 2)
    label, mesh = base_mesh(quick)
    load_start = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="bench_preprocess_"))
    try:
        data = write_copies(mesh, tmp / "data", count, seed=0)
        print(f"# {count} deformed copies of {label} ({mesh.n_vertices} vertices, {mesh.n_faces} faces), k = {k}, "
              f"DiffusionNet operators (float32 entries), {os.cpu_count()} CPU cores; {rounds} round(s)", flush=True)
        engines: dict[str, dict] = {}
        ctx: dict[str, dict] = {}
        for name, w in (("process_1", 1), ("process_2", 2)):
            t0 = time.perf_counter()
            pool = worker_pool(w)
            preprocess(write_copies(mesh, tmp / f"warm_{name}", 2 * w, seed=100 + w), tmp / f"warm_cache_{name}",
                       k=k, executor=pool, progress=False)
            engines[name] = {"workers": w, "startup_s": time.perf_counter() - t0, "steady_s": []}
            ctx[name] = {"engine": "process", "executor": pool}
            print(f"  {name:10s} startup (spawn, import, compile, {2 * w} shapes) {engines[name]['startup_s']:7.2f} s",
                  flush=True)
        cluster = client = None
        t0 = time.perf_counter()
        preprocess(write_copies(mesh, tmp / "warm_serial", 1, seed=300), tmp / "warm_cache_serial", k=k,
                   engine="serial", progress=False)
        engines["serial"] = {"workers": 1, "startup_s": time.perf_counter() - t0, "steady_s": []}
        ctx["serial"] = {"engine": "serial"}
        reference = None

        def run_round(name: str, kw: dict, r: int) -> None:
            nonlocal reference
            cache = tmp / f"cache_{name}_{r}"
            pids = engine_pids(kw)
            me = [] if name == "serial" else [os.getpid()]
            c0, p0, t0 = process_cpu(pids), process_cpu(me), time.perf_counter()
            paths = preprocess(data, cache, k=k, progress=False, **kw)
            dt = time.perf_counter() - t0
            cpu, parent = process_cpu(pids) - c0, process_cpu(me) - p0
            engines[name]["steady_s"].append(dt)
            engines[name].setdefault("worker_cpu_s", []).append(cpu)
            engines[name].setdefault("parent_cpu_s", []).append(parent)
            got = leaves(paths)
            if reference is None:
                reference = got
            engines[name]["identical"] = engines[name].get("identical", True) and identical(got, reference)
            shutil.rmtree(cache)
            print(f"  round {r}: {name:10s} {dt:7.2f} s ({count / dt:5.2f} shapes/s), worker CPU {cpu:6.2f} s "
                  f"({cpu / dt:4.2f} cores busy), parent CPU {parent:5.2f} s", flush=True)

        for r in range(rounds):
            for name, kw in ctx.items():
                run_round(name, kw, r)
        for kw in ctx.values():
            if "executor" in kw:
                kw["executor"].shutdown()
        if not args.no_dask:
            # after the pool rounds, not interleaved with them: a live LocalCluster (its scheduler runs in this
            # process, its nannies and workers heartbeat) takes CPU from whatever else runs, which cost the
            # two-worker pool ~0.1 of its speed-up when the rounds were interleaved (1.65x against 1.89x)
            import distributed

            t0 = time.perf_counter()
            cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                               dashboard_address=None)
            client = distributed.Client(cluster)
            preprocess(write_copies(mesh, tmp / "warm_dask", 4, seed=200), tmp / "warm_cache_dask", k=k,
                       engine="dask", client=client, progress=False)
            engines["dask_2"] = {"workers": 2, "startup_s": time.perf_counter() - t0, "steady_s": []}
            print(f"  {'dask_2':10s} startup (cluster, import, compile, 4 shapes)    "
                  f"{engines['dask_2']['startup_s']:7.2f} s", flush=True)
            for r in range(rounds):
                run_round("dask_2", {"engine": "dask", "client": client}, r)
            client.close()
            cluster.close()
        for e in engines.values():
            e["median_s"] = statistics.median(e["steady_s"])
            e["cpu_per_shape_s"] = statistics.median(e["worker_cpu_s"]) / count
            e["cores_busy"] = statistics.median(c / t for c, t in zip(e["worker_cpu_s"], e["steady_s"], strict=True))
            e["parent_cpu_median_s"] = statistics.median(e["parent_cpu_s"])
        base = engines["process_1"]["median_s"]
        speedup = {name: base / e["median_s"] for name, e in engines.items()}
        print(f"# steady state, {count} meshes (median of {rounds}):")
        for name, e in engines.items():
            print(f"  {name:10s} {e['median_s']:7.2f} s   {speedup[name]:5.2f}x process_1   startup "
                  f"{e['startup_s']:6.2f} s   CPU/shape {e['cpu_per_shape_s']:5.2f} s   cores busy "
                  f"{e['cores_busy']:4.2f}   parent CPU {e['parent_cpu_median_s']:5.2f} s   identical entries: "
                  f"{e['identical']}")
        print(f"# process_2 / process_1 speed-up: {speedup['process_2']:.2f}x (target >= 1.7)")
        load_end = os.getloadavg()
        print(f"# load average (1 min) {load_start[0]:.2f} at the start, {load_end[0]:.2f} at the end "
              f"({os.cpu_count()} cores): well above 0 means other jobs shared the cores", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    path = write_results("preprocess_quick" if quick else "preprocess", {
        "quick": quick, "commit": commit, "mesh": label, "n_vertices": mesh.n_vertices, "n_meshes": count, "k": k,
        "rounds": rounds, "engines": engines, "speedup_vs_process_1": speedup,
        "load_average": {"start": list(load_start), "end": list(load_end)},
    }, args.results_dir)
    print(f"# wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
