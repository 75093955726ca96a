"""Shape collections for learning: readers of the folder layouts researchers download, pairs, splits and ground-truth
maps from correspondence files.

Layouts (read in place from a local path; nothing is downloaded):

- FAUST_r / SCAPE_r / SHREC'19_r (the remeshed benchmarks of ULRSSM, GeomFmaps, DiffusionNet): ``ROOT/off/*.off``
  and ``ROOT/corres/*.vts``. Line ``t`` of ``NAME.vts`` is the 1-based vertex of shape ``NAME`` matching vertex ``t``
  of a common template, so two shapes correspond through the template: vertex ``corr_y[t]`` of ``y`` matches
  vertex ``corr_x[t]`` of ``x`` (the composition the reference implementations evaluate with).
- any folder of meshes (``.off``, ``.obj``, ``.ply``, read by :func:`jaxspectral.load_mesh` keeping vertex order),
  with optional correspondence files in a ``corres/`` or ``corr/`` folder beside or inside it;
- any folder of point clouds (``kind="points"``: ``.xyz``, ``.pts``, ``.txt``, ``.csv``, ``.asc`` and the vertices
  of mesh files, read by ``jaxspectral.load_point_cloud``), correspondences alike.

Files are taken in sorted name order (as the references do), which fixes the standard splits: FAUST_r trains on
the first 80 of its 100 shapes and tests on the last 20, SCAPE_r on the first 51 of 71 and the last 20.

Layering: above the mesh/IO layer only (``jaxspectral._io``, ``jaxspectral._mesh``).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .._io import load_mesh
from .._mesh import Mesh
from .._pointcloud import PointCloud

__all__ = [
    "MESH_EXTENSIONS",
    "POINT_EXTENSIONS",
    "STANDARD_SPLITS",
    "GroundTruthMap",
    "ShapeDataset",
    "ShapeRecord",
    "make_pairs",
    "read_correspondence",
]

MESH_EXTENSIONS = (".off", ".obj", ".ply")
"""Mesh file extensions a folder is scanned for (lower case; matched case-insensitively)."""

POINT_EXTENSIONS = (".xyz", ".pts", ".txt", ".csv", ".asc")
"""Point-file extensions a folder is scanned for with ``kind="points"`` (besides :data:`MESH_EXTENSIONS`, whose
vertices are then read as points)."""

STANDARD_SPLITS = {"faust": (100, 80), "scape": (71, 51)}
"""Standard train/test splits by file order: name -> (number of shapes, number of training shapes). The training
shapes are the first ones in sorted name order, the test shapes the rest (FAUST_r: 80/20, SCAPE_r: 51/20)."""

_SHAPE_DIRS = ("off", "shapes")  # FAUST_r-style (ULRSSM, DiffusionNet) and geomfum-style sub-folders
_CORR_DIRS = ("corres", "corr")  # ULRSSM / geomfum names of the correspondence folder


@dataclass(frozen=True)
class ShapeRecord:
    """One shape of a :class:`ShapeDataset`: its name (the file stem), its file and its correspondence file.

    Attributes
    ----------
    name : str
        File name without extension; unique within a dataset.
    path : Path
        The mesh file.
    corr_path : Path or None
        Where the correspondence file is expected (it may be missing; :meth:`ShapeDataset.correspondence`
        raises then), or None when the dataset has no correspondence folder.
    """

    name: str
    path: Path
    corr_path: Path | None = None


@dataclass(frozen=True)
class GroundTruthMap:
    """Ground-truth vertex pairs between shape 1 (``x``) and shape 2 (``y``) of a pair, through a common template.

    Vertex ``vertices_2[t]`` of shape 2 corresponds to vertex ``vertices_1[t]`` of shape 1, for every template
    vertex ``t`` (both int64, shape (t,)). Vertices of shape 2 may repeat (remeshed shapes have fewer vertices than
    the template) and some may not appear at all.

    Evaluate a predicted map ``p2p_21`` (one vertex of shape 1 per vertex of shape 2) as the references do, over
    the template: ``jaxspectral.geodesic_error(mesh_1, p2p_21[gt.vertices_2], gt.vertices_1)``.
    """

    vertices_1: np.ndarray
    vertices_2: np.ndarray

    def __len__(self) -> int:
        return int(self.vertices_1.shape[0])

    def p2p_21(self, n2: int, fill: int = -1) -> np.ndarray:
        """A dense map from shape 2 to shape 1, int64 (n2,): for every vertex of shape 2 that appears in
        ``vertices_2``, the shape-1 vertex of its first template occurrence; ``fill`` (default -1) elsewhere."""
        if n2 <= int(self.vertices_2.max(initial=-1)):
            raise ValueError(f"n2={n2} is too small: the correspondence names vertex {int(self.vertices_2.max())} "
                             "of shape 2")
        out = np.full(n2, fill, dtype=np.int64)
        # reversed so that the first occurrence of a repeated vertex is written last and wins
        out[self.vertices_2[::-1]] = self.vertices_1[::-1]
        return out


def read_correspondence(path: str | os.PathLike, n_vertices: int | None = None, *, one_based: bool = True,
                        name: str | None = None) -> np.ndarray:
    """Read a correspondence file (``.vts``: one vertex index per line, 1-based by default) as 0-based int64 (t,).

    Parameters
    ----------
    path : str or PathLike
        The file.
    n_vertices : int, optional
        Vertex count of the shape the indices refer to; every index is checked against it.
    one_based : bool
        The file holds 1-based indices (FAUST_r, SCAPE_r, SHREC'19_r ``.vts``); 1 is subtracted.
    name : str, optional
        Shape name used in error messages.

    Returns
    -------
    np.ndarray, int64, shape (t,)

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        Not one integer per line, empty, or an index out of range (the message names the line and the remedy).
    """
    path = Path(path)
    who = f"shape {name!r}: " if name is not None else ""
    if not path.is_file():
        raise FileNotFoundError(f"{who}no correspondence file at {str(path)!r}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns on an empty file; reported below instead
            data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise ValueError(f"{who}correspondence file {str(path)!r} is not a column of integers: {err}") from None
    if data.size == 0:
        raise ValueError(f"{who}correspondence file {str(path)!r} is empty")
    if data.shape[1] != 1 or not np.all(data == np.round(data)):
        raise ValueError(f"{who}correspondence file {str(path)!r} must hold one integer vertex index per line; got a "
                         f"table of shape {data.shape}")
    idx = data[:, 0].astype(np.int64) - (1 if one_based else 0)
    low = 1 if one_based else 0
    bad = np.flatnonzero(idx < 0)
    if bad.size:
        hint = " (0-based file? pass one_based=False)" if one_based and idx.min() == -1 else ""
        raise ValueError(f"{who}correspondence file {str(path)!r}, line {bad[0] + 1}: index {idx[bad[0]] + low} is "
                         f"below {low}{hint}")
    if n_vertices is not None:
        big = np.flatnonzero(idx >= n_vertices)
        if big.size:
            raise ValueError(f"{who}correspondence file {str(path)!r}, line {big[0] + 1}: index {idx[big[0]] + low} "
                             f"out of range for {n_vertices} vertices ({'1-based' if one_based else '0-based'})")
    return idx


def make_pairs(n: int, mode: Literal["all", "random"] = "all", *, n_pairs: int | None = None,
               seed: int = 0) -> np.ndarray:
    """Ordered pairs ``(i, j)``, ``i != j``, of ``n`` shapes.

    Parameters
    ----------
    n : int
        Number of shapes (at least 2).
    mode : {"all", "random"}
        ``"all"``: every ordered pair without self-pairs, ``n (n - 1)`` of them, ``i`` major. ``"random"``:
        ``n_pairs`` distinct ordered pairs drawn without replacement with ``seed``.
    n_pairs : int, optional
        Number of pairs for ``"random"`` (``1 <= n_pairs <= n (n - 1)``).
    seed : int
        Seed of ``numpy.random.default_rng`` for ``"random"``.

    Returns
    -------
    np.ndarray, int64, shape (p, 2)

    Examples
    --------
    >>> make_pairs(3).tolist()
    [[0, 1], [0, 2], [1, 0], [1, 2], [2, 0], [2, 1]]
    """
    if n < 2:
        raise ValueError(f"pairs need at least 2 shapes; the dataset has {n}")
    total = n * (n - 1)
    if mode == "all":
        if n_pairs is not None:
            raise ValueError("n_pairs is for mode='random'; mode='all' gives all n (n - 1) ordered pairs")
        flat = np.arange(total)
    elif mode == "random":
        if n_pairs is None or not 1 <= n_pairs <= total:
            raise ValueError(f"mode='random' needs n_pairs in [1, {total}] (ordered pairs of {n} shapes); "
                             f"got {n_pairs}")
        flat = np.sort(np.random.default_rng(seed).choice(total, size=n_pairs, replace=False))
    else:
        raise ValueError(f"mode must be 'all' or 'random'; got {mode!r}")
    i, r = np.divmod(flat, n - 1)  # r-th partner of i among the n - 1 others
    j = r + (r >= i)
    return np.stack([i, j], axis=1).astype(np.int64)


def _find_subdir(root: Path, names: Sequence[str]) -> Path | None:
    for name in names:
        if (root / name).is_dir():
            return root / name
    return None


class ShapeDataset:
    """An ordered collection of shape files with optional correspondences, loaded lazily (a file is read when a
    shape is asked for, never kept: the dataset holds names and paths only).

    Parameters
    ----------
    paths : sequence of path
        Mesh files, in dataset order. Their stems are the shape names and must be unique.
    corr_paths : sequence of path or None, optional
        Expected correspondence file of each shape (it need not exist), or None for none.
    one_based : bool
        Correspondence files hold 1-based indices (the ``.vts`` convention).
    dtype : {None, "float32", "float64"}
        Vertex dtype of the loaded meshes (as :func:`jaxspectral.load_mesh`).
    kind : {"mesh", "points"}
        Load the files as triangle meshes (:func:`jaxspectral.load_mesh`) or as point clouds
        (``jaxspectral.load_point_cloud``, whose triangle soup uses ``n_neighbors`` neighbours).
    n_neighbors : int
        Neighbourhood size of the point clouds (``kind="points"``).

    Raises
    ------
    ValueError
        No paths (an empty dataset), duplicate names, or ``corr_paths`` of another length.

    Examples
    --------
    >>> import tempfile, jaxspectral as js
    >>> from jaxspectral.nn._data import ShapeDataset
    >>> root = Path(tempfile.mkdtemp())
    >>> for i in range(3):
    ...     js.save_mesh(js.shapes.icosphere(1), root / f"s{i}.off")
    >>> ds = ShapeDataset.from_folder(root)
    >>> ds.names, len(ds.pairs()), ds[0].n_vertices
    (('s0', 's1', 's2'), 6, 42)
    """

    def __init__(self, paths: Sequence[str | os.PathLike], corr_paths: Sequence[str | os.PathLike | None] | None = None,
                 *, one_based: bool = True, dtype: str | None = None, kind: Literal["mesh", "points"] = "mesh",
                 n_neighbors: int = 30):
        if kind not in ("mesh", "points"):
            raise ValueError(f"kind must be 'mesh' or 'points'; got {kind!r}")
        paths = [Path(p) for p in paths]
        if not paths:
            raise ValueError("empty dataset: no shape files given")
        names = [p.stem for p in paths]
        seen: dict[str, Path] = {}
        for name, p in zip(names, paths, strict=True):
            if name in seen:
                raise ValueError(f"duplicate shape name {name!r}: {str(seen[name])!r} and {str(p)!r} (names are file "
                                 "stems and must be unique)")
            seen[name] = p
        if corr_paths is None:
            corr = [None] * len(paths)
        else:
            corr = [None if c is None else Path(c) for c in corr_paths]
            if len(corr) != len(paths):
                raise ValueError(f"corr_paths has {len(corr)} entries for {len(paths)} shapes")
        self._records = tuple(ShapeRecord(n, p, c) for n, p, c in zip(names, paths, corr, strict=True))
        self.one_based = bool(one_based)
        self.dtype = dtype
        self.kind = kind
        self.n_neighbors = int(n_neighbors)

    # -- construction --------------------------------------------------------------------------------------------

    @classmethod
    def from_folder(cls, root: str | os.PathLike, *, shape_dir: str | os.PathLike | None = None,
                    corr_dir: str | os.PathLike | None = None, corr_ext: str = ".vts",
                    extensions: Sequence[str] | None = None, one_based: bool = True,
                    dtype: str | None = None, kind: Literal["mesh", "points"] = "mesh",
                    n_neighbors: int = 30) -> ShapeDataset:
        """Read a dataset folder: FAUST_r style (``ROOT/off``, ``ROOT/corres``) or a plain folder of meshes.

        Parameters
        ----------
        root : path
            The dataset folder.
        shape_dir : path, optional
            Folder of the shape files (relative to ``root`` or absolute). Default: ``ROOT/off`` or
            ``ROOT/shapes`` if present, else ``root`` itself.
        corr_dir : path, optional
            Folder of the correspondence files ``NAME + corr_ext``. Default: ``corres`` or ``corr`` inside
            ``root`` (or inside the shape folder) if present, else no correspondences.
        corr_ext : str
            Extension of the correspondence files (default ``.vts``).
        extensions : sequence of str, optional
            Shape file extensions to collect (case-insensitive). Default :data:`MESH_EXTENSIONS`, and
            :data:`POINT_EXTENSIONS` too with ``kind="points"``.
        one_based, dtype, kind, n_neighbors
            As for :class:`ShapeDataset`.

        Returns
        -------
        ShapeDataset
            Shapes in sorted file-name order.

        Raises
        ------
        FileNotFoundError
            ``root``, ``shape_dir`` or ``corr_dir`` does not exist.
        ValueError
            No shape file with one of ``extensions`` in the shape folder (an empty dataset).
        """
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"no dataset folder at {str(root)!r}")
        if shape_dir is None:
            sdir = _find_subdir(root, _SHAPE_DIRS) or root
        else:
            sdir = root / shape_dir
            if not sdir.is_dir():
                raise FileNotFoundError(f"no shape folder at {str(sdir)!r}")
        if extensions is None:
            extensions = MESH_EXTENSIONS + (POINT_EXTENSIONS if kind == "points" else ())
        exts = tuple(e.lower() for e in extensions)
        files = sorted((p for p in sdir.iterdir() if p.is_file() and p.suffix.lower() in exts), key=lambda p: p.name)
        if not files:
            raise ValueError(f"empty dataset: no {'/'.join(exts)} files in {str(sdir)!r}"
                             + ("" if sdir != root else f" (nor in {'/'.join(_SHAPE_DIRS)} sub-folders)"))
        if corr_dir is None:
            cdir = _find_subdir(root, _CORR_DIRS) or _find_subdir(sdir, _CORR_DIRS)
        else:
            cdir = root / corr_dir
            if not cdir.is_dir():
                raise FileNotFoundError(f"no correspondence folder at {str(cdir)!r}")
        corr = None if cdir is None else [cdir / (p.stem + corr_ext) for p in files]
        return cls(files, corr, one_based=one_based, dtype=dtype, kind=kind, n_neighbors=n_neighbors)

    # -- access --------------------------------------------------------------------------------------------------

    @property
    def records(self) -> tuple[ShapeRecord, ...]:
        """The shapes' names and files, in dataset order."""
        return self._records

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self._records)

    @property
    def paths(self) -> tuple[Path, ...]:
        return tuple(r.path for r in self._records)

    @property
    def has_correspondences(self) -> bool:
        """Whether the dataset has a correspondence folder (individual files may still be missing)."""
        return any(r.corr_path is not None for r in self._records)

    def __len__(self) -> int:
        return len(self._records)

    def __repr__(self) -> str:
        where = str(self._records[0].path.parent)
        return (f"ShapeDataset({len(self)} {'point clouds' if self.kind == 'points' else 'meshes'} in {where!r}, "
                "correspondences="
                f"{'yes' if self.has_correspondences else 'no'})")

    def index(self, name: str) -> int:
        """Position of the shape called ``name``."""
        for i, r in enumerate(self._records):
            if r.name == name:
                return i
        raise KeyError(f"no shape named {name!r} in the dataset ({len(self)} shapes: {', '.join(self.names[:5])}"
                       + (", ...)" if len(self) > 5 else ")"))

    def _check_index(self, i: int) -> int:
        n = len(self)
        if not -n <= int(i) < n:
            raise IndexError(f"shape index {i} out of range for {n} shapes")
        return int(i) % n

    def load(self, i: int) -> Mesh | PointCloud:
        """Read shape ``i`` from its file (vertex or point order kept): a ``Mesh``, or a ``PointCloud`` with
        ``kind="points"``."""
        path = self._records[self._check_index(i)].path
        if self.kind == "points":
            from .._pointcloud import load_point_cloud

            return load_point_cloud(path, self.n_neighbors, dtype=self.dtype)
        return load_mesh(path, dtype=self.dtype)

    def __getitem__(self, i: int | slice) -> Mesh | PointCloud | ShapeDataset:
        """``ds[i]``: shape ``i`` loaded (:meth:`load`); ``ds[a:b]``: the sub-dataset (:meth:`subset`)."""
        if isinstance(i, slice):
            return self.subset(range(len(self))[i])
        return self.load(i)

    def n_vertices(self, i: int) -> int:
        """Vertex (or point) count of shape ``i`` (reads the file)."""
        shape = self.load(i)
        return shape.n_points if isinstance(shape, PointCloud) else shape.n_vertices

    def correspondence(self, i: int, n_vertices: int | None = None) -> np.ndarray:
        """The 0-based template correspondence of shape ``i``, int64 (t,): vertex ``corr[t]`` of the shape matches
        template vertex ``t``.

        Parameters
        ----------
        i : int
            Shape index.
        n_vertices : int, optional
            The shape's vertex count to check the indices against (default: read from the mesh file).

        Raises
        ------
        FileNotFoundError
            The dataset has no correspondence folder, or the shape's file is missing (the message names the shape
            and the expected path).
        ValueError
            A malformed file or an index out of range.
        """
        rec = self._records[self._check_index(i)]
        if rec.corr_path is None:
            raise FileNotFoundError(
                f"shape {rec.name!r} has no correspondence file: the dataset has no correspondence folder (expected "
                f"{rec.name}.vts in a {' or '.join(repr(d) for d in _CORR_DIRS)} folder in or beside "
                f"{str(rec.path.parent)!r}, or pass corr_dir= to ShapeDataset.from_folder)")
        if not rec.corr_path.is_file():
            raise FileNotFoundError(f"shape {rec.name!r} has no correspondence file: expected {str(rec.corr_path)!r}")
        if n_vertices is None:
            n_vertices = self.n_vertices(i)
        return read_correspondence(rec.corr_path, n_vertices, one_based=self.one_based, name=rec.name)

    def ground_truth(self, i: int, j: int) -> GroundTruthMap:
        """Ground-truth vertex pairs of the pair (shape 1 = ``i``, shape 2 = ``j``) through the template:
        ``vertices_2 = corr_j``, ``vertices_1 = corr_i`` (the ``corr_y -> corr_x`` composition).

        Raises
        ------
        FileNotFoundError
            A correspondence file is missing (named with its shape).
        ValueError
            The two files list different numbers of template vertices.
        """
        c1, c2 = self.correspondence(i), self.correspondence(j)
        if c1.shape != c2.shape:
            n1, n2 = self._records[self._check_index(i)].name, self._records[self._check_index(j)].name
            raise ValueError(f"correspondence files of {n1!r} ({c1.shape[0]} lines) and {n2!r} ({c2.shape[0]} lines) "
                             "refer to templates of different sizes; they must have one line per template vertex")
        return GroundTruthMap(vertices_1=c1, vertices_2=c2)

    # -- subsets, pairs, splits ----------------------------------------------------------------------------------

    def subset(self, indices: Sequence[int] | np.ndarray) -> ShapeDataset:
        """The shapes at ``indices`` (in that order) as a new dataset."""
        idx = [self._check_index(i) for i in np.asarray(indices, dtype=np.int64).reshape(-1)]
        if not idx:
            raise ValueError("empty dataset: the subset selects no shapes")
        recs = [self._records[i] for i in idx]
        return ShapeDataset([r.path for r in recs], [r.corr_path for r in recs], one_based=self.one_based,
                            dtype=self.dtype, kind=self.kind, n_neighbors=self.n_neighbors)

    def pairs(self, mode: Literal["all", "random"] = "all", *, n_pairs: int | None = None,
              seed: int = 0) -> np.ndarray:
        """Ordered pairs of shape indices, int64 (p, 2): :func:`make_pairs` on this dataset's size."""
        return make_pairs(len(self), mode, n_pairs=n_pairs, seed=seed)

    def split_indices(self, standard: str | None = None, *, train: Sequence[int] | None = None,
                      test: Sequence[int] | None = None, test_fraction: float | None = None,
                      seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Train and test indices (int64, sorted unless given) by one of three rules.

        Parameters
        ----------
        standard : {"faust", "scape"}, optional
            The standard split by file order (:data:`STANDARD_SPLITS`): FAUST_r's first 80 shapes / last 20,
            SCAPE_r's first 51 / last 20. The dataset must have the standard size.
        train, test : sequence of int, optional
            Explicit indices; given one, the other is the rest. Must be disjoint and in range.
        test_fraction : float, optional
            A random split: ``round(test_fraction * n)`` test shapes (at least 1, leaving at least 1 for training)
            drawn with ``seed``.
        seed : int
            Seed of the random split.

        Returns
        -------
        train, test : np.ndarray, int64
        """
        n = len(self)
        given = [standard is not None, train is not None or test is not None, test_fraction is not None]
        if sum(given) != 1:
            raise ValueError("give exactly one split rule: standard=..., train=/test= indices, or test_fraction=...")
        if standard is not None:
            if standard not in STANDARD_SPLITS:
                raise ValueError(f"unknown standard split {standard!r}; known: {', '.join(STANDARD_SPLITS)}")
            total, n_train = STANDARD_SPLITS[standard]
            if n != total:
                raise ValueError(f"the standard {standard!r} split needs {total} shapes in file order "
                                 f"({n_train} train, {total - n_train} test); the dataset has {n}")
            return np.arange(n_train, dtype=np.int64), np.arange(n_train, n, dtype=np.int64)
        if test_fraction is not None:
            if not 0.0 < test_fraction < 1.0:
                raise ValueError(f"test_fraction must be in (0, 1); got {test_fraction}")
            if n < 2:
                raise ValueError(f"a random split needs at least 2 shapes; the dataset has {n}")
            n_test = min(max(int(round(test_fraction * n)), 1), n - 1)
            perm = np.random.default_rng(seed).permutation(n)
            return np.sort(perm[n_test:]).astype(np.int64), np.sort(perm[:n_test]).astype(np.int64)
        sets = {}
        for label, idx in (("train", train), ("test", test)):
            if idx is None:
                continue
            arr = np.asarray(idx, dtype=np.int64).reshape(-1)
            bad = arr[(arr < 0) | (arr >= n)]
            if bad.size:
                raise ValueError(f"{label} index {int(bad[0])} out of range for {n} shapes")
            if np.unique(arr).size != arr.size:
                raise ValueError(f"{label} indices repeat a shape")
            sets[label] = arr
        if "train" not in sets:
            sets["train"] = np.setdiff1d(np.arange(n), sets["test"])
        if "test" not in sets:
            sets["test"] = np.setdiff1d(np.arange(n), sets["train"])
        common = np.intersect1d(sets["train"], sets["test"])
        if common.size:
            raise ValueError(f"train and test share shape {int(common[0])} ({self._records[int(common[0])].name!r})")
        return sets["train"], sets["test"]

    def split(self, standard: str | None = None, *, train: Sequence[int] | None = None,
              test: Sequence[int] | None = None, test_fraction: float | None = None,
              seed: int = 0) -> tuple[ShapeDataset, ShapeDataset]:
        """Train and test datasets: :meth:`split_indices` then :meth:`subset`.

        Raises
        ------
        ValueError
            As :meth:`split_indices`, or a side that would be empty.
        """
        tr, te = self.split_indices(standard, train=train, test=test, test_fraction=test_fraction, seed=seed)
        for label, idx in (("train", tr), ("test", te)):
            if idx.size == 0:
                raise ValueError(f"the split leaves the {label} set empty")
        return self.subset(tr), self.subset(te)
