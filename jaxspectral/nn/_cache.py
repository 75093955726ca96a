"""Preprocessing of shape datasets with the operators cached on disk, in parallel on a local process pool or a Dask
cluster.

One file per shape and settings, content-addressed: the file name is a SHA-256 of (the cache format version, the
mesh's float64 vertex bytes and int64 face bytes (a point cloud's points and neighbourhood size), the settings:
compute function, by default :func:`jaxspectral.nn.diffusion_operators`, ``k``, ``dtype``, options). An
entry is written atomically (a temporary file in the cache folder, then ``os.replace``) and holds, besides the
arrays, the full key and a SHA-256 checksum of its contents. Reading checks all of them: an entry that cannot be
read, lacks a key, has a leaf of another shape or dtype than recorded, fails its checksum, or was computed for
another mesh or other settings is never returned; :func:`preprocess` and :func:`load_operators` recompute it with
a :class:`CacheWarning`.

Finding hits without parsing. Beside the entries, a small index in ``cache_dir/files/`` maps a SHA-256 of a shape
file's bytes (with the reader: kind, neighbourhood size, trimesh version) to its mesh digest; the process computing
or finding an entry writes it. :func:`preprocess` hashes each file's bytes (milliseconds) and looks the entry up
through the index; only files it does not know, or whose entry is missing or unsound, are handed to the workers,
which parse them, check and compute. A warm cache is thus served without parsing a mesh or starting a worker, and
on a cold one the parent only hashes and submits (it parsed every file before, which held the workers back). The
index only shortcuts the look-up: the entry it leads to is checked in full (key, shapes, checksum) as always, and a
missing or unreadable index file just sends the shape to a worker.

Entries are ``.npz`` files; the pytree structure of the operators is stored as a small pickle (the arrays are
plain ``.npy`` members, read with ``allow_pickle=False``), unpickled only after the checksum matched. A cache is
trusted as any pickle is: do not read cache folders from untrusted sources.

Parallel engines. ``engine="process"``: a ``concurrent.futures.ProcessPoolExecutor`` in the ``spawn`` context (JAX
is not fork-safe). Each worker runs on one thread: the pool is started with ``OMP_NUM_THREADS``,
``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS`` (and the other BLAS variables) set to 1 and
``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1`` in the environment the workers
inherit, and the worker initialiser applies ``threadpoolctl.threadpool_limits(1)`` to the BLAS libraries already
loaded (when threadpoolctl is installed). ``engine="dask"``: tasks on a ``distributed`` cluster (a ``Client``, a
scheduler address, or a local cluster of ``workers`` single-threaded processes); the first task in a worker
applies the same limits (XLA's flag acts if JAX has not started in that worker yet; Dask's nanny already sets the
BLAS variables to 1). ``engine="serial"``: in this process.

Layering: above the operators and eigensolvers (the default compute function) and :mod:`jaxspectral.nn._data`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import multiprocessing
import os
import pickle
import tempfile
import time
import warnings
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from .._eigsh import eigsh
from .._errors import MeshError, MeshWarning
from .._io import from_trimesh
from .._mesh import Mesh
from .._operators import laplacian
from .._pointcloud import PointCloud
from .._progress import progress_bar
from ._data import ShapeDataset, ShapeRecord
from ._operators import diffusion_operators

__all__ = [
    "FORMAT_VERSION",
    "CacheWarning",
    "OperatorSettings",
    "cache_path",
    "load_operators",
    "mesh_digest",
    "preprocess",
    "spectral_operators",
    "worker_pool",
]

FORMAT_VERSION = 2  # 2: operators carry the vertex gradients' gather layout (older entries load, slower path)
"""Version of the cache entry format; part of every key, so a new format never reads an old entry."""

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
_XLA_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


class CacheWarning(UserWarning):
    """A cache entry was unusable (unreadable, truncated, inconsistent or computed for something else) and was
    recomputed."""


def spectral_operators(mesh: Mesh, k: int = 128, *, dtype: Any = jnp.float32) -> dict[str, np.ndarray]:
    """Lumped mass and the ``k`` smallest Laplace-Beltrami eigenpairs of a mesh, computed in float64.

    Parameters
    ----------
    mesh : Mesh
        The shape (its vertices are used in float64).
    k : int
        Number of eigenpairs, ``1 <= k < n``.
    dtype : float32 or float64
        dtype of the returned arrays.

    Returns
    -------
    dict
        ``mass`` (n,) lumped vertex areas, ``evals`` (k,) ascending, ``evecs`` (n, k) with
        ``evecs.T @ diag(mass) @ evecs == I`` (signs fixed by :func:`jaxspectral.eigsh`); NumPy arrays of
        ``dtype``.
    """
    dt = np.dtype(jnp.dtype(dtype))
    if dt not in (np.float32, np.float64):
        raise ValueError(f"dtype must be float32 or float64; got {dt}")
    if not 1 <= k < mesh.n_vertices:
        raise ValueError(f"k={k} eigenpairs need 1 <= k < n; the mesh has {mesh.n_vertices} vertices")
    with jax.enable_x64(True):
        m64 = mesh.replace(vertices=jnp.asarray(np.asarray(mesh.vertices, np.float64)))
        stiff, mass_m = laplacian(m64, mass="lumped")
        evals, evecs = eigsh(stiff, mass_m, k)
        mass = mass_m.diag
        return {"mass": np.asarray(mass, dt), "evals": np.asarray(evals, dt), "evecs": np.asarray(evecs, dt)}


def _default_compute() -> Callable[..., Any]:
    return diffusion_operators


def _qualname(fn: Callable[..., Any]) -> str:
    module, name = getattr(fn, "__module__", None), getattr(fn, "__qualname__", None)
    if not module or not name or "<" in name:
        raise ValueError(f"compute must be a module-level function (importable by worker processes and named in "
                         f"the cache key); got {fn!r}")
    return f"{module}:{name}"


@dataclass(frozen=True)
class OperatorSettings:
    """What is computed for each shape; every field is part of the cache key.

    Parameters
    ----------
    k : int
        Number of eigenpairs.
    dtype : {"float32", "float64"}
        dtype of the cached arrays.
    compute : callable, optional
        ``compute(mesh, k, dtype=dtype, **options)`` returning a pytree of arrays; a module-level function
        (worker processes import it by name, and its ``module:qualname`` is in the key). Default
        :func:`jaxspectral.nn.diffusion_operators` (DiffusionNet's operators); :func:`spectral_operators` for
        the mass and eigenpairs only.
    options : mapping, optional
        Further keyword arguments of ``compute``; JSON-serialisable values (they are in the key).

    Notes
    -----
    The key names the function, not its code: bump ``FORMAT_VERSION`` or pass a distinguishing option when a
    compute function changes what it returns.
    """

    k: int = 128
    dtype: str = "float32"
    compute: Callable[..., Any] | None = None
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if isinstance(self.k, bool) or not isinstance(self.k, int | np.integer) or self.k < 1:
            raise ValueError(f"k must be a positive integer; got {self.k!r}")
        object.__setattr__(self, "k", int(self.k))
        dt = str(jnp.dtype(self.dtype))
        if dt not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64'; got {self.dtype!r}")
        object.__setattr__(self, "dtype", dt)
        if self.compute is None:
            object.__setattr__(self, "compute", _default_compute())
        _qualname(self.compute)
        opts = dict(self.options)
        try:
            json.dumps(opts, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as err:
            raise ValueError(f"options must be JSON-serialisable (they are part of the cache key): {err}") from None
        object.__setattr__(self, "options", opts)

    def describe(self) -> dict[str, Any]:
        """The settings as they enter the key (JSON-ready)."""
        return {"compute": _qualname(self.compute), "k": self.k, "dtype": self.dtype, "options": self.options}

    def __hash__(self) -> int:
        return hash(json.dumps(self.describe(), sort_keys=True))


def _digest_arrays(vertices: np.ndarray, faces: np.ndarray, tag: str = "mesh") -> str:
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    h = hashlib.sha256()
    h.update(f"{tag}:v{v.shape}f{f.shape}".encode())
    h.update(v.tobytes())
    h.update(f.tobytes())
    return h.hexdigest()


def mesh_digest(mesh: Mesh | PointCloud | tuple[np.ndarray, np.ndarray]) -> str:
    """SHA-256 (hex) of a shape's contents: its vertices as float64 and faces as int64 bytes, with their shapes
    (a point cloud: its points and neighbourhood size).

    A mesh loaded in float32 has rounded vertices, hence another digest than the same file loaded in float64
    (files are hashed as read, in float64).
    """
    if isinstance(mesh, Mesh):
        return _digest_arrays(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    if isinstance(mesh, PointCloud):
        return _points_digest(np.asarray(mesh.points), mesh.n_neighbors)
    v, f = mesh
    return _digest_arrays(np.asarray(v), np.asarray(f))


def _points_digest(points: np.ndarray, n_neighbors: int) -> str:
    return _digest_arrays(points, np.zeros((0, 3), np.int64), tag=f"points:n_neighbors={int(n_neighbors)}")


def _entry_key(digest: str, settings: OperatorSettings) -> str:
    payload = json.dumps({"format": FORMAT_VERSION, "mesh": digest, "settings": settings.describe()},
                         sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()


def cache_path(cache_dir: str | os.PathLike, digest: str, settings: OperatorSettings) -> Path:
    """The entry file of a mesh digest (:func:`mesh_digest`) and settings: ``cache_dir / (key[:40] + ".npz")``."""
    return Path(cache_dir) / f"{_entry_key(digest, settings)[:40]}.npz"


# -- entry files ---------------------------------------------------------------------------------------------------


class _LeafRef:
    """Placeholder of leaf ``i`` in the pickled structure of a cached pytree."""

    __slots__ = ("i",)

    def __init__(self, i: int):
        self.i = i

    def __getstate__(self):
        return self.i

    def __setstate__(self, state):
        self.i = state


class _Corrupt(Exception):
    pass


def _checksum(meta: bytes, skeleton: bytes, leaves: Sequence[np.ndarray]) -> str:
    h = hashlib.sha256()
    h.update(meta)
    h.update(skeleton)
    for leaf in leaves:
        h.update(f"{leaf.dtype.str}{leaf.shape}".encode())
        h.update(np.ascontiguousarray(leaf).tobytes())
    return h.hexdigest()


def _as_leaves(tree: Any, name: str) -> tuple[list[np.ndarray], Any]:
    paths_leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    leaves = []
    for path, leaf in paths_leaves:
        if not isinstance(leaf, np.ndarray | jax.Array | np.generic | int | float | bool):
            raise TypeError(f"operators of {name}: leaf {jax.tree_util.keystr(path)} is a {type(leaf).__name__}, "
                            "not an array; compute must return a pytree of arrays")
        arr = np.asarray(leaf)
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            bad = int(np.count_nonzero(~np.isfinite(arr)))
            raise MeshError(f"operators of {name}: leaf {jax.tree_util.keystr(path)} has {bad} non-finite values "
                            "(NaN/inf); check the mesh (jaxspectral.repair_mesh) before preprocessing")
        leaves.append(arr)
    skeleton = jax.tree_util.tree_unflatten(treedef, [_LeafRef(i) for i in range(len(leaves))])
    return leaves, skeleton


def _write_entry(path: Path, key: str, digest: str, settings: OperatorSettings, name: str, source: str,
                 tree: Any) -> None:
    leaves, skeleton = _as_leaves(tree, name)
    skel = pickle.dumps(skeleton, protocol=pickle.HIGHEST_PROTOCOL)
    meta = json.dumps({"format": FORMAT_VERSION, "key": key, "mesh": digest, "settings": settings.describe(),
                       "name": name, "source": source, "shapes": [list(x.shape) for x in leaves],
                       "dtypes": [x.dtype.str for x in leaves]}, sort_keys=True).encode()
    arrays = {f"leaf_{i:05d}": x for i, x in enumerate(leaves)}
    arrays["__meta__"] = np.frombuffer(meta, np.uint8)
    arrays["__skeleton__"] = np.frombuffer(skel, np.uint8)
    arrays["__checksum__"] = np.frombuffer(_checksum(meta, skel, leaves).encode(), np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _read_entry(path: Path, key: str) -> Any:
    """The pytree in ``path`` if it is a sound entry for ``key``; raises :class:`_Corrupt` with the reason."""
    try:
        with np.load(path, allow_pickle=False) as z:
            names = set(z.files)
            for req in ("__meta__", "__skeleton__", "__checksum__"):
                if req not in names:
                    raise _Corrupt(f"no {req} member")
            meta_b = z["__meta__"].tobytes()
            skel_b = z["__skeleton__"].tobytes()
            check = z["__checksum__"].tobytes().decode("ascii", "replace")
            meta = json.loads(meta_b)
            if meta.get("format") != FORMAT_VERSION:
                raise _Corrupt(f"format {meta.get('format')!r}, expected {FORMAT_VERSION}")
            if meta.get("key") != key:
                raise _Corrupt("its key (mesh contents and settings) is not the one asked for")
            shapes, dtypes = meta["shapes"], meta["dtypes"]
            leaf_names = [f"leaf_{i:05d}" for i in range(len(shapes))]
            if set(leaf_names) != names - {"__meta__", "__skeleton__", "__checksum__"}:
                raise _Corrupt(f"members {sorted(names)} do not match the {len(shapes)} recorded leaves")
            leaves = []
            for nm, shp, dts in zip(leaf_names, shapes, dtypes, strict=True):
                arr = z[nm]
                if list(arr.shape) != list(shp) or arr.dtype.str != dts:
                    raise _Corrupt(f"{nm} has shape {arr.shape} and dtype {arr.dtype.str}, recorded {tuple(shp)} "
                                   f"{dts}")
                leaves.append(arr)
    except _Corrupt:
        raise
    except (OSError, ValueError, EOFError, KeyError, TypeError, AttributeError, zipfile.BadZipFile) as err:
        raise _Corrupt(f"unreadable ({type(err).__name__}: {err})") from None
    if _checksum(meta_b, skel_b, leaves) != check:
        raise _Corrupt("checksum mismatch")
    try:
        skeleton = pickle.loads(skel_b)
    except Exception as err:  # a sound checksum but a structure this installation cannot rebuild
        raise _Corrupt(f"its structure cannot be rebuilt ({type(err).__name__}: {err})") from None
    refs = jax.tree_util.tree_leaves(skeleton)
    if [r.i for r in refs if isinstance(r, _LeafRef)] != list(range(len(leaves))) or len(refs) != len(leaves):
        raise _Corrupt("its structure does not match its leaves")
    return jax.tree_util.tree_map(lambda r: leaves[r.i], skeleton)


# -- one shape -----------------------------------------------------------------------------------------------------


def _load_trimesh(path: Path) -> trimesh.Trimesh:
    if not path.is_file():
        raise FileNotFoundError(f"no mesh file at {str(path)!r}")
    tm = trimesh.load(path, process=False, force="mesh")
    if not isinstance(tm, trimesh.Trimesh) or len(tm.faces) == 0:
        raise MeshError(f"{str(path)!r} holds no triangle mesh")
    return tm


def _cached(cache_dir: Path, settings: OperatorSettings, name: str, source: str, digest: str,
            make_mesh: Callable[[], Mesh | PointCloud], recompute: bool) -> tuple[Path, str, str | None, Any]:
    """Read or compute one entry: (path, status in {"hit", "computed", "recomputed"}, warning message, tree)."""
    key = _entry_key(digest, settings)
    path = cache_dir / f"{key[:40]}.npz"
    message = None
    if path.exists() and not recompute:
        try:
            return path, "hit", None, _read_entry(path, key)
        except _Corrupt as err:
            message = f"cache entry {str(path)!r} of {name!r} ({source}) is unusable: {err}; recomputing it"
    with jax.enable_x64(True):
        mesh = make_mesh()
        tree = settings.compute(mesh, settings.k, dtype=jnp.dtype(settings.dtype), **settings.options)
        tree = jax.tree_util.tree_map(np.asarray, tree)
    _write_entry(path, key, digest, settings, name, source, tree)
    return path, ("recomputed" if message else "computed"), message, tree


def _limit_threads() -> None:
    """One BLAS/OpenMP/XLA thread in this (worker) process; XLA's flag only acts before JAX's backend starts."""
    for var in _THREAD_VARS:
        os.environ[var] = "1"
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + _XLA_ONE_THREAD).strip()
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - the environment variables still hold for libraries loaded later
        return
    threadpool_limits(1)


_TASK_LIMITED = False


def _read_shape(path: Path, kind: str, n_neighbors: int) -> tuple[str, Callable[[], Mesh | PointCloud]]:
    """The digest of a shape file and a function building the shape (float64; call it under ``enable_x64``)."""
    if kind == "points":
        from .._pointcloud import load_point_cloud

        with jax.enable_x64(True):
            cloud = load_point_cloud(path, n_neighbors, dtype="float64")
        return _points_digest(np.asarray(cloud.points), n_neighbors), lambda: cloud
    tm = _load_trimesh(path)
    return _digest_arrays(tm.vertices, tm.faces), lambda: from_trimesh(tm, dtype="float64")


INDEX_DIR = "files"
"""Subfolder of a cache holding the index from shape-file bytes to mesh digests."""


def _file_fingerprint(path: Path, kind: str, n_neighbors: int) -> str:
    """SHA-256 (hex) of a shape file's bytes and of how they are read (kind, neighbourhood size of a point cloud,
    the trimesh version): equal fingerprints parse to the same shape."""
    try:
        data = path.read_bytes()
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        what = "point cloud" if kind == "points" else "mesh"
        raise FileNotFoundError(f"no {what} file at {str(path)!r}") from None
    reader = f"points:n_neighbors={int(n_neighbors)}" if kind == "points" else f"mesh:trimesh={trimesh.__version__}"
    h = hashlib.sha256(f"jaxspectral-file:{FORMAT_VERSION}:{reader}:{len(data)}:".encode())
    h.update(data)
    return h.hexdigest()


def _index_file(cache_dir: Path, fingerprint: str) -> Path:
    return cache_dir / INDEX_DIR / f"{fingerprint[:40]}.json"


def _index_lookup(cache_dir: Path, fingerprint: str) -> str | None:
    """The mesh digest the index records for a file fingerprint, or None (no record, or an unusable one)."""
    try:
        rec = json.loads(_index_file(cache_dir, fingerprint).read_bytes())
        if rec.get("format") == FORMAT_VERSION and rec.get("file") == fingerprint and isinstance(rec.get("mesh"), str):
            return rec["mesh"]
    except (OSError, ValueError, AttributeError):
        pass
    return None


def _index_write(cache_dir: Path, fingerprint: str, digest: str) -> None:
    """Record ``fingerprint -> digest`` (atomically; a failure to write only costs a later parse)."""
    path = _index_file(cache_dir, fingerprint)
    if _index_lookup(cache_dir, fingerprint) == digest:
        return
    payload = json.dumps({"format": FORMAT_VERSION, "file": fingerprint, "mesh": digest}, sort_keys=True).encode()
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
        os.replace(tmp, path)
    except OSError:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def _task(cache_dir: str, settings: OperatorSettings, name: str, source: str, kind: str, n_neighbors: int,
          recompute: bool, limit: bool) -> tuple[str, str, str | None, list[tuple[str, str]]]:
    """Preprocess one shape file (in a worker or in-process): (entry path, status, cache warning, mesh warnings)."""
    global _TASK_LIMITED
    if limit and not _TASK_LIMITED:
        _limit_threads()
        _TASK_LIMITED = True
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MeshWarning)
        try:
            before = _file_fingerprint(Path(source), kind, n_neighbors)
            digest, make_shape = _read_shape(Path(source), kind, n_neighbors)
            entry, status, message, _ = _cached(Path(cache_dir), settings, name, source, digest, make_shape,
                                                recompute)
            if _file_fingerprint(Path(source), kind, n_neighbors) == before:  # the bytes parsed are the bytes hashed
                _index_write(Path(cache_dir), before, digest)
        except (MeshError, ValueError, TypeError) as err:  # name the file: workers' errors arrive out of order
            try:
                named = type(err)(f"{source}: {err}")
            except Exception:  # an exception type that takes other arguments: as it is
                named = None
            if named is None:
                raise
            raise named from err
    mesh_warnings = [(w.category.__name__, str(w.message)) for w in caught if issubclass(w.category, MeshWarning)]
    for w in caught:
        if not issubclass(w.category, MeshWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return str(entry), status, message, mesh_warnings


def _init_worker() -> None:
    global _TASK_LIMITED
    _limit_threads()
    _TASK_LIMITED = True


@contextlib.contextmanager
def _one_thread_environment() -> Iterator[None]:
    """The environment spawned workers inherit: BLAS/OpenMP variables 1 and XLA on one thread (restored after)."""
    saved = {v: os.environ.get(v) for v in (*_THREAD_VARS, "XLA_FLAGS")}
    try:
        for var in _THREAD_VARS:
            os.environ[var] = "1"
        flags = saved["XLA_FLAGS"] or ""
        if "xla_cpu_multi_thread_eigen" not in flags:
            os.environ["XLA_FLAGS"] = (flags + " " + _XLA_ONE_THREAD).strip()
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


# -- public API ----------------------------------------------------------------------------------------------------


def worker_pool(workers: int | None = None) -> ProcessPoolExecutor:
    """A local pool for :func:`preprocess`: ``workers`` processes (default ``os.cpu_count()``) started with
    ``spawn`` (JAX is not fork-safe), each limited to one BLAS/OpenMP/XLA thread.

    Use it as a context manager, and pass it as ``preprocess(..., executor=pool)`` to keep its workers (their
    imports and compiled programs) across calls.

    Returns
    -------
    concurrent.futures.ProcessPoolExecutor
    """
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    return ProcessPoolExecutor(workers or os.cpu_count() or 1, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker)


def _as_dataset(dataset_or_dir: ShapeDataset | str | os.PathLike | Sequence[str | os.PathLike]) -> ShapeDataset:
    if isinstance(dataset_or_dir, ShapeDataset):
        return dataset_or_dir
    if isinstance(dataset_or_dir, str | os.PathLike):
        return ShapeDataset.from_folder(dataset_or_dir)
    return ShapeDataset(list(dataset_or_dir))


def _settings(settings: OperatorSettings | None, k: int, dtype: str, compute: Callable[..., Any] | None,
              options: Mapping[str, Any] | None) -> OperatorSettings:
    if settings is not None:
        return settings
    return OperatorSettings(k=k, dtype=dtype, compute=compute, options=options or {})


def _report(result: tuple[str, str, str | None, list[tuple[str, str]]], source: str) -> tuple[Path, str]:
    entry, status, message, mesh_warnings = result
    for _, msg in mesh_warnings:
        warnings.warn(f"{source}: {msg}", MeshWarning, stacklevel=3)
    if message:
        warnings.warn(message, CacheWarning, stacklevel=3)
    return Path(entry), status


def preprocess(
    dataset_or_dir: ShapeDataset | str | os.PathLike | Sequence[str | os.PathLike],
    cache_dir: str | os.PathLike,
    *,
    k: int = 128,
    dtype: str = "float32",
    compute: Callable[..., Any] | None = None,
    options: Mapping[str, Any] | None = None,
    settings: OperatorSettings | None = None,
    engine: Literal["process", "dask", "serial"] = "process",
    workers: int | None = None,
    client: Any = None,
    executor: Executor | None = None,
    recompute: bool = False,
    progress: bool | str | None = "auto",
    return_stats: bool = False,
) -> list[Path] | tuple[list[Path], dict[str, Any]]:
    """Compute (or find in the cache) the operators of every shape of a dataset; one entry file per shape.

    Parameters
    ----------
    dataset_or_dir : ShapeDataset, folder, or sequence of mesh files
        The shapes (a folder is read with :meth:`ShapeDataset.from_folder`).
    cache_dir : path
        Cache folder (created if missing).
    k, dtype, compute, options
        The :class:`OperatorSettings` (ignored when ``settings`` is given).
    settings : OperatorSettings, optional
        All settings at once.
    engine : {"process", "dask", "serial"}
        ``"process"``: a local pool of ``workers`` spawned processes, one thread each; ``"dask"``: tasks on a
        ``distributed`` cluster (``client``); ``"serial"``: in this process. The entries are identical.
    workers : int, optional
        Pool size (default ``os.cpu_count()``, at most the number of shapes to compute); for ``engine="dask"``
        without ``client``, the size of the local cluster started for the call.
    client : distributed.Client or str, optional
        For ``engine="dask"``: a client, or a scheduler address (``"tcp://host:8786"``) to connect to. Default: a
        ``distributed.LocalCluster`` of ``workers`` processes with one thread each, closed at the end. Workers
        need jaxspectral installed, and read the shape files and write the entries themselves: on a cluster of
        several machines, the dataset and ``cache_dir`` must be on a file system they share, at the same paths.
    executor : concurrent.futures.Executor, optional
        For ``engine="process"``: a pool to run on, left running (e.g. :func:`worker_pool`, reused across calls so
        that workers start and compile once). Default: a :func:`worker_pool` of ``workers`` processes for the call.
    recompute : bool
        Recompute and overwrite every entry.
    progress : bool, "auto" or None
        A progress bar (:func:`jaxspectral._progress.progress_bar`) over the shapes.
    return_stats : bool
        Also return a dict: ``status`` per shape (``"hit"``, ``"computed"``, ``"recomputed"``), ``seconds``
        (wall time of the call) and ``engine``.

    Returns
    -------
    list of Path
        The entry file of each shape, in dataset order (and the stats with ``return_stats``).

    Warns
    -----
    CacheWarning
        An entry was unusable and was recomputed (the message names the file, the shape and why).
    MeshWarning
        The defects of a mesh, as :func:`jaxspectral.load_mesh` reports them, prefixed by its file.

    Raises
    ------
    ValueError, FileNotFoundError, MeshError
        Bad settings, an empty dataset, a missing or unusable mesh file (raised from the worker, naming it).

    Examples
    --------
    >>> import tempfile, jaxspectral as js
    >>> from pathlib import Path
    >>> from jaxspectral.nn._cache import OperatorSettings, load_operators, preprocess
    >>> root = Path(tempfile.mkdtemp())
    >>> js.save_mesh(js.shapes.icosphere(1), root / "sphere.off")
    >>> paths, stats = preprocess(root, root / "cache", k=4, engine="serial", return_stats=True)
    >>> stats["status"], preprocess(root, root / "cache", k=4, engine="serial", return_stats=True)[1]["status"]
    (['computed'], ['hit'])
    >>> load_operators(root / "cache", root / "sphere.off", OperatorSettings(k=4)).evecs.shape
    (42, 4)
    """
    t0 = time.perf_counter()
    ds = _as_dataset(dataset_or_dir)
    s = _settings(settings, k, dtype, compute, options)
    if engine not in ("process", "dask", "serial"):
        raise ValueError(f"engine must be 'process', 'dask' or 'serial'; got {engine!r}")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    if executor is not None and engine != "process":
        raise ValueError(f"executor= is for engine='process'; got engine={engine!r}")
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    records: tuple[ShapeRecord, ...] = ds.records
    n = len(records)
    out: list[Path | None] = [None] * n
    status: list[str] = [""] * n
    bar = progress_bar(n, progress, desc="preprocess", unit="shape")
    with bar:
        todo = []
        for i, rec in enumerate(records):  # known files' hits are read here: a warm cache starts no worker
            if recompute:
                todo.append(i)
                continue
            digest = _index_lookup(cache, _file_fingerprint(rec.path, ds.kind, ds.n_neighbors))
            if digest is not None:  # the file's bytes were seen before: check its entry without parsing the file
                path = cache_path(cache, digest, s)
                try:
                    if path.exists():
                        _read_entry(path, _entry_key(digest, s))
                        out[i], status[i] = path, "hit"
                        bar.update()
                        continue
                except _Corrupt:
                    pass  # the worker warns and recomputes
            todo.append(i)  # unknown files (parsed by the worker, which finds hits too), missing or unsound entries
        args = [(str(cache), s, records[i].name, str(records[i].path), ds.kind, ds.n_neighbors, recompute)
                for i in todo]
        if todo and engine == "serial":
            for i, a in zip(todo, args, strict=True):
                out[i], status[i] = _report(_task(*a, False), a[3])
                bar.update()
        elif todo and engine == "process":
            with contextlib.ExitStack() as stack:
                pool = executor
                if pool is None:
                    pool = stack.enter_context(worker_pool(min(workers or os.cpu_count() or 1, len(todo))))
                with _one_thread_environment():  # workers are spawned on submission: they inherit it
                    futures = {pool.submit(_task, *a, True): i for i, a in zip(todo, args, strict=True)}
                try:
                    for fut in as_completed(futures):
                        i = futures[fut]
                        out[i], status[i] = _report(fut.result(), str(records[i].path))
                        bar.update()
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
        elif todo:
            for i, result in _dask_map(args, todo, client, workers):
                out[i], status[i] = _report(result, str(records[i].path))
                bar.update()
    paths = [p for p in out if p is not None]
    assert len(paths) == n
    if return_stats:
        return paths, {"status": status, "seconds": time.perf_counter() - t0, "engine": engine}
    return paths


def _dask_map(args: list[tuple], todo: list[int], client: Any, workers: int | None) -> Iterator[tuple[int, Any]]:
    try:
        import distributed
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("engine='dask' needs the distributed package: pip install 'jaxspectral[distributed]'") \
            from err
    stack = contextlib.ExitStack()
    with stack:
        if client is None:
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=min(workers or os.cpu_count() or 1, len(todo)), threads_per_worker=1, processes=True,
                dashboard_address=None))
            client = stack.enter_context(distributed.Client(cluster))
        elif isinstance(client, str):
            client = stack.enter_context(distributed.Client(client))
        elif not isinstance(client, distributed.Client):
            raise TypeError(f"client must be a distributed.Client or a scheduler address; got {type(client).__name__}")
        futures = [client.submit(_task, *a, True, pure=False) for a in args]
        index = {f.key: i for f, i in zip(futures, todo, strict=True)}
        for fut in distributed.as_completed(futures):
            yield index[fut.key], fut.result()


def load_operators(cache_dir: str | os.PathLike, shape: ShapeRecord | Mesh | PointCloud | str | os.PathLike,
                   settings: OperatorSettings | None = None, *, kind: Literal["mesh", "points"] = "mesh",
                   n_neighbors: int = 30, compute_missing: bool = False) -> Any:
    """The cached operators of one shape.

    Parameters
    ----------
    cache_dir : path
        The folder :func:`preprocess` wrote.
    shape : ShapeRecord, shape file, Mesh or PointCloud
        The shape; a file or record is hashed as read (float64), a ``Mesh`` or ``PointCloud`` as it is (see
        :func:`mesh_digest`).
    settings : OperatorSettings, optional
        The settings of the :func:`preprocess` call (default ``OperatorSettings()``).
    kind, n_neighbors
        How a file is read, as the dataset read it (:class:`ShapeDataset`).
    compute_missing : bool
        Compute and store a missing entry instead of raising.

    Returns
    -------
    pytree
        What ``settings.compute`` returned, with NumPy array leaves of the recorded shapes and dtypes.

    Raises
    ------
    FileNotFoundError
        No entry for this mesh and these settings (and not ``compute_missing``).

    Warns
    -----
    CacheWarning
        The entry was unusable and was recomputed.
    """
    s = OperatorSettings() if settings is None else settings
    cache = Path(cache_dir)
    if isinstance(shape, Mesh):
        name, source = "mesh", "a Mesh"
        digest = mesh_digest(shape)

        def make_mesh() -> Mesh:
            return shape.replace(vertices=jnp.asarray(np.asarray(shape.vertices, np.float64)))
    elif isinstance(shape, PointCloud):
        name, source = "point cloud", "a PointCloud"
        digest = mesh_digest(shape)

        def make_mesh() -> PointCloud:
            return shape.replace(points=jnp.asarray(np.asarray(shape.points, np.float64)))
    else:
        path = Path(shape.path if isinstance(shape, ShapeRecord) else shape)
        name, source = path.stem, str(path)
        digest, make_mesh = _read_shape(path, kind, n_neighbors)
    entry = cache_path(cache, digest, s)
    if not entry.exists() and not compute_missing:
        raise FileNotFoundError(f"no cached operators of {name!r} ({source}) for settings {s.describe()} in "
                                f"{str(cache)!r} (expected {entry.name}); run jaxspectral.nn.preprocess(...) or "
                                "`jaxspectral preprocess` with these settings first")
    _, _, message, tree = _cached(cache, s, name, source, digest, make_mesh, False)
    if message:
        warnings.warn(message, CacheWarning, stacklevel=2)
    return tree

