"""Shared timing helper for the benchmarks.

* :func:`time_jax` times a JAX callable: the first call (trace + compile + one run) on its own, then the steady
  state as the median of repeated ``jax.block_until_ready`` calls.
* :func:`time_host` times a plain host callable (a peer: SciPy, libigl, ...) the same way; its first call is
  a warm-up reported apart.
* :class:`Suite` does both for a set of callables, interleaved: the steady-state calls run in several rounds
  over all of them, so that load from other processes on a shared machine hits every entry alike and ratios
  between entries stay meaningful.
* :func:`machine_info` records where the numbers came from; :func:`write_results` writes
  ``benchmarks/results/<name>.json``.

Steady state runs at least ``repeat`` calls and keeps going until ``min_time`` seconds have been spent (capped at
``max_repeat`` calls). Times are in seconds in the returned dicts; the scripts print milliseconds.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import jax

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def _steady(call: Callable[[], Any], repeat: int, min_time: float, max_repeat: int) -> list[float]:
    times: list[float] = []
    total = 0.0
    while len(times) < repeat or (total < min_time and len(times) < max_repeat):
        t0 = time.perf_counter()
        call()
        dt = time.perf_counter() - t0
        times.append(dt)
        total += dt
    return times


def _summary(first: float, times: list[float]) -> dict[str, Any]:
    return {
        "first_s": first,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "repeats": len(times),
    }


def time_jax(
    fn: Callable[..., Any], *args: Any, repeat: int = 7, min_time: float = 0.5, max_repeat: int = 200
) -> dict[str, Any]:
    """Time ``fn(*args)`` (a jitted JAX callable).

    Returns ``first_s`` (first call: trace, compile and one run), ``median_s``/``min_s``/``max_s`` of the
    steady state and the number of steady ``repeats``. ``compile_s`` is ``first_s - median_s``, an estimate of
    the one-off cost.
    """
    call = lambda: jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    out = _summary(first, _steady(call, repeat, min_time, max_repeat))
    out["compile_s"] = max(first - out["median_s"], 0.0)
    return out


def time_host(
    fn: Callable[..., Any], *args: Any, repeat: int = 7, min_time: float = 0.5, max_repeat: int = 200
) -> dict[str, Any]:
    """Time a plain host callable ``fn(*args)``; same keys as :func:`time_jax` (``first_s`` is the warm-up)."""
    call = lambda: fn(*args)
    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    return _summary(first, _steady(call, repeat, min_time, max_repeat))


class Suite:
    """Callables timed together: first calls at :meth:`add_jax`/:meth:`add_host`, steady state by :meth:`run`.

    :meth:`run` makes ``rounds`` passes; each pass calls every entry at least ``repeat`` times and for at least
    ``min_time / rounds`` seconds (at most ``max_repeat`` calls). Summaries pool the samples of all passes.
    """

    def __init__(self, repeat: int = 3, min_time: float = 0.5, rounds: int = 3, max_repeat: int = 100):
        self.repeat, self.min_time, self.rounds, self.max_repeat = repeat, min_time, rounds, max_repeat
        self._calls: dict[str, Callable[[], Any]] = {}
        self._first: dict[str, float] = {}
        self._jax: set[str] = set()

    def _add(self, name: str, call: Callable[[], Any]) -> None:
        t0 = time.perf_counter()
        call()
        self._first[name] = time.perf_counter() - t0
        self._calls[name] = call

    def add_jax(self, name: str, fn: Callable[..., Any], *args: Any) -> None:
        """Register a JAX callable; its first call (trace + compile + run) is timed now."""
        self._add(name, lambda: jax.block_until_ready(fn(*args)))
        self._jax.add(name)

    def add_host(self, name: str, fn: Callable[..., Any], *args: Any) -> None:
        """Register a host callable; its first call (warm-up) is timed now."""
        self._add(name, lambda: fn(*args))

    def run(self) -> dict[str, dict[str, Any]]:
        """Steady-state summaries per entry, keys as :func:`time_jax`."""
        samples: dict[str, list[float]] = {k: [] for k in self._calls}
        for _ in range(self.rounds):
            for name, call in self._calls.items():
                samples[name] += _steady(call, self.repeat, self.min_time / self.rounds, self.max_repeat)
        out = {}
        for name, times in samples.items():
            out[name] = _summary(self._first[name], times)
            if name in self._jax:
                out[name]["compile_s"] = max(self._first[name] - out[name]["median_s"], 0.0)
        return out


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def source_revision() -> dict[str, Any]:
    """The git commit of the checkout the benchmark runs from, and whether tracked files differ from it.

    ``{"commit": None, "dirty": None}`` outside a git checkout (e.g. an installed copy) or without ``git``.
    """
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                                check=True, timeout=10).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                capture_output=True, text=True, check=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": bool(status.strip())}


def _cpu_model() -> str | None:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def machine_info() -> dict[str, Any]:
    """CPU count, platform, Python and library versions, JAX backend and devices, x64 flag, source commit."""
    return {
        "source": source_revision(),
        "cpu_count": os.cpu_count(),
        "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": _cpu_model(),
        "python": platform.python_version(),
        "versions": {
            d: _version(d) for d in ("jax", "jaxlib", "numpy", "scipy", "libigl", "robust_laplacian", "trimesh")
        },
        "jax_backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "jax_enable_x64": bool(jax.config.jax_enable_x64),
        "threads": {v: os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                                    "JAXSPECTRAL_SOLVE_THREADS")},
    }


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table with right-aligned columns (the layout of ``benchmarks/RESULTS.md``)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def write_results(name: str, payload: dict[str, Any], results_dir: str | os.PathLike | None = None) -> Path:
    """Write ``payload`` plus ``machine`` info and a UTC timestamp to ``<results_dir>/<name>.json``."""
    out_dir = Path(results_dir) if results_dir is not None else RESULTS_DIR
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.json"
    doc = {
        "benchmark": name,
        "timestamp_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine_info(),
        **payload,
    }
    path.write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n")
    return path


def ms(seconds: float) -> str:
    """Format seconds as milliseconds for tables."""
    x = seconds * 1e3
    return f"{x:.0f}" if x >= 1000 else f"{x:.1f}" if x >= 100 else f"{x:.2f}"
