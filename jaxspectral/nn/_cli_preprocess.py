"""The ``jaxspectral preprocess`` command: cache the operators of every shape of a dataset folder
(:func:`jaxspectral.nn._cache.preprocess`), on a local process pool or a Dask cluster, with a progress bar.

``add_parser(subparsers)`` registers the command on the ``jaxspectral`` parser; ``run(args)`` executes it.
"""

from __future__ import annotations

import argparse
import sys
import warnings

__all__ = ["add_parser", "run"]


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``preprocess`` subcommand to the subparsers of the ``jaxspectral`` parser.

    Parameters
    ----------
    subparsers
        What ``parser.add_subparsers(...)`` returned.

    Returns
    -------
    argparse.ArgumentParser
        The subcommand's parser.
    """
    pp = subparsers.add_parser(
        "preprocess", help="compute and cache the operators of every shape of a dataset folder",
        description="Compute DiffusionNet's operators (mass, k eigenpairs, gradients, frames) of every mesh of a "
        "dataset folder (FAUST_r style DIR/off/*.off, or a folder of .off/.obj/.ply files) and cache them in OUT, "
        "one file per shape, keyed by the mesh contents and the settings. Cached entries are reused; unusable ones "
        "are recomputed with a warning.")
    pp.add_argument("dir", metavar="DIR", help="dataset folder")
    pp.add_argument("--out", metavar="CACHE", required=True, help="cache folder (created if missing)")
    pp.add_argument("--k", type=int, default=128, help="number of eigenpairs (default 128)")
    pp.add_argument("--dtype", choices=["float32", "float64"], default="float32",
                    help="dtype of the cached arrays (computed in float64; default float32)")
    pp.add_argument("--workers", type=int, default=None, metavar="N",
                    help="worker processes (default: the number of CPU cores); with --engine dask and no "
                    "--scheduler, the size of the local cluster")
    pp.add_argument("--engine", choices=["process", "dask", "serial"], default="process",
                    help="process: a local pool of spawned single-threaded processes (default); dask: a Dask "
                    "distributed cluster (--scheduler, or a local one); serial: in this process")
    pp.add_argument("--scheduler", metavar="ADDR", default=None,
                    help="address of a running Dask scheduler, e.g. tcp://host:8786 (needs --engine dask)")
    pp.add_argument("--recompute", action="store_true", help="recompute every entry, cached or not")
    pp.add_argument("--progress", choices=["auto", "always", "never"], default="auto",
                    help="progress bar on stderr (default auto: only on a terminal)")
    return pp


def run(args: argparse.Namespace) -> int:
    """Run ``jaxspectral preprocess`` with parsed arguments.

    Returns
    -------
    int
        0 on success. User errors (bad folder, bad option values) raise ``ValueError`` / ``FileNotFoundError`` /
        ``MeshError`` for the ``jaxspectral`` entry point to report.
    """
    from .._errors import MeshWarning
    from ._cache import CacheWarning, preprocess
    from ._data import ShapeDataset

    if args.k < 1:
        raise ValueError(f"--k must be positive, got {args.k}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be positive, got {args.workers}")
    if args.scheduler is not None and args.engine != "dask":
        raise ValueError("--scheduler ADDR needs --engine dask")
    ds = ShapeDataset.from_folder(args.dir)
    print(f"# {args.dir}: {len(ds)} shapes; operators with k={args.k} ({args.dtype}) cached in {args.out}; "
          f"engine {args.engine}" + ("" if args.workers is None else f", {args.workers} workers"), flush=True)
    progress = {"auto": "auto", "always": True, "never": False}[args.progress]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CacheWarning)
        warnings.simplefilter("always", MeshWarning)
        paths, stats = preprocess(ds, args.out, k=args.k, dtype=args.dtype, engine=args.engine,
                                  workers=args.workers, client=args.scheduler, recompute=args.recompute,
                                  progress=progress, return_stats=True)
    for w in caught:
        if issubclass(w.category, CacheWarning | MeshWarning):
            print(f"jaxspectral: warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    counts = {s: stats["status"].count(s) for s in ("computed", "hit", "recomputed")}
    print(f"# {len(paths)} shapes: {counts['computed']} computed, {counts['hit']} from the cache, "
          f"{counts['recomputed']} recomputed (unusable entries) in {stats['seconds']:.2f} s")
    return 0
