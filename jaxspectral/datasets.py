"""Named example data, fetched on first use into a user cache (pooch), with checksums and an offline path.

Files come from the example data of pyFM (MIT licence, Robin Magnet): the cat and lion scans, 20 landmark pairs
(``cat_index lion_index``, 0-based; the standard setting uses the first 5) and the approximate ground-truth map
``lion2cat`` (line ``i``: the cat vertex matching lion vertex ``i``).

Offline use: set ``JAXSPECTRAL_DATA`` to a folder holding the files (e.g. ``../shared/data/pyfm``); it is read
in place and nothing is downloaded. Otherwise files are downloaded once to pooch's cache
(``pooch.os_cache("jaxspectral")``, overridable with ``JAXSPECTRAL_CACHE``) and checked against SHA-256 sums.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from ._io import load_mesh
from ._mesh import Mesh

__all__ = ["REGISTRY", "fetch", "cat", "lion", "cat_lion_landmarks", "lion2cat"]

_BASE_URL = "https://raw.githubusercontent.com/RobinMagnet/pyFM/master/examples/data/"
REGISTRY = {
    "cat-00.off": "359d02a6b59a74a12eee396717d66169ae6375954c756a26f54b957881619016",
    "lion-00.off": "e2399470274687aaa317e3ccf546e11a13392a7f6058648494875d07ee3d644f",
    "landmarks.txt": "d20b165381bb8f75afd03197fc93c92a260afad806ce60c5cc5e76d94fc5c3d2",
    "lion2cat": "d705e0748d1dfc4dab90aa3060e44d05b4769598888a25eda4d5f0798d37ab3c",
}
"""File name -> SHA-256 of the expected content: the files :func:`fetch` knows, each checked after a download
and when read from ``$JAXSPECTRAL_DATA``."""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def fetch(name: str) -> Path:
    """Local path of a registered file: from ``$JAXSPECTRAL_DATA`` if set, else downloaded and cached.

    Raises
    ------
    KeyError
        Unknown name.
    FileNotFoundError
        ``$JAXSPECTRAL_DATA`` is set but lacks the file, or the download failed (offline) and nothing is cached.
    ValueError
        The file's checksum does not match (a corrupt or different file).
    """
    if name not in REGISTRY:
        raise KeyError(f"unknown dataset file {name!r}; known: {', '.join(REGISTRY)}")
    local = os.environ.get("JAXSPECTRAL_DATA")
    if local:
        path = Path(local) / name
        if not path.exists():
            raise FileNotFoundError(f"JAXSPECTRAL_DATA={local!r} has no file {name!r}")
        if _sha256(path) != REGISTRY[name]:
            raise ValueError(f"{path} does not match the registered SHA-256 of {name!r}")
        return path
    try:
        import pooch
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise FileNotFoundError(
            f"{name!r} is not available: set JAXSPECTRAL_DATA to a folder with the file, or install pooch to "
            "download it"
        ) from err
    cache = os.environ.get("JAXSPECTRAL_CACHE") or pooch.os_cache("jaxspectral")
    try:
        return Path(pooch.retrieve(_BASE_URL + name, known_hash=f"sha256:{REGISTRY[name]}", fname=name, path=cache))
    except Exception as err:
        raise FileNotFoundError(
            f"could not download {name!r} ({type(err).__name__}: {err}); no cached copy in {cache}. Set "
            "JAXSPECTRAL_DATA to a local folder holding the file to work offline"
        ) from err


def cat(**kwargs) -> Mesh:
    """pyFM's cat scan, 7207 vertices (keyword arguments go to :func:`jaxspectral.load_mesh`)."""
    return load_mesh(fetch("cat-00.off"), **kwargs)


def lion(**kwargs) -> Mesh:
    """pyFM's lion scan, 5000 vertices."""
    return load_mesh(fetch("lion-00.off"), **kwargs)


def cat_lion_landmarks(n: int = 5) -> np.ndarray:
    """The first ``n`` (of 20) landmark pairs ``(cat_index, lion_index)``, int (n, 2)."""
    lm = np.loadtxt(fetch("landmarks.txt"), dtype=np.int64)
    if not 1 <= n <= len(lm):
        raise ValueError(f"n must be in [1, {len(lm)}] (landmark pairs in the file); got {n}")
    return lm[:n]


def lion2cat() -> np.ndarray:
    """Ground-truth map, int (5000,): entry ``i`` is the cat vertex of lion vertex ``i`` (a ``p2p_21`` with
    mesh 1 the cat and mesh 2 the lion)."""
    return np.loadtxt(fetch("lion2cat"), dtype=np.int64)
