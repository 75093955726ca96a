"""Shared fixtures: float64 everywhere, rank promotion errors, the location of ../shared data, and the oracle
libraries of the test extra (a failed import is a failure in CI, not a skip)."""

from __future__ import annotations

import contextlib
import importlib
import os
import sys

# JAX's CPU eigh calls OpenBLAS, whose threads fight XLA's on small machines (a 360 x 360 eigh: 1.9 s instead
# of 25 ms under load); one BLAS thread per process keeps test times sane. Must be set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

_ROOT = Path(__file__).resolve().parents[1]


def in_ci() -> bool:
    """``CI`` is set to a true value (``.ci/run`` exports ``CI=true``)."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def import_oracle(name: str):
    """Import a library of the ``test`` extra that tests compare against (libigl, pyFM, gpytoolbox,
    robust_laplacian, nbclient, ...). Outside CI a missing one skips the test with the reason; in CI it fails it:
    an install that silently lost an oracle must not turn its checks into skips."""
    try:
        return importlib.import_module(name)
    except ImportError as e:
        msg = f"oracle library {name!r} is not importable ({e}); it is in the test extra (pip install -e '.[test]')"
        if in_ci():
            pytest.fail(f"{msg}: in CI its checks must run, not skip", pytrace=False)
        pytest.skip(msg)


@pytest.fixture(scope="package")
def oracle():
    """``oracle("igl")`` imports an oracle library: skip outside CI when missing, fail in CI (:func:`import_oracle`)."""
    return import_oracle


@contextlib.contextmanager
def geomfum_backend(name: str):
    """geomfum (an oracle of the ``oracle`` extra) with the array backend ``name`` (``"numpy"`` or ``"pytorch"``):
    its gsops layer reads ``GEOMSTATS_BACKEND`` once, at import, so within the block gsops and geomfum are imported
    afresh with that backend (gsops' import hook, which it appends to ``sys.meta_path``, included), and the modules
    of before are restored after it (tests need both backends, in any order, in one process)."""
    ours = lambda mod: mod.split(".")[0] in ("gsops", "geomfum")  # noqa: E731
    saved = {k: v for k, v in sys.modules.items() if ours(k)}
    meta_path = list(sys.meta_path)
    env = os.environ.get("GEOMSTATS_BACKEND")
    for k in saved:
        del sys.modules[k]
    sys.meta_path[:] = [f for f in meta_path if not ours(type(f).__module__)]
    os.environ["GEOMSTATS_BACKEND"] = name
    try:
        yield
    finally:
        for k in [k for k in sys.modules if ours(k)]:
            del sys.modules[k]
        sys.modules.update(saved)
        sys.meta_path[:] = meta_path
        if env is None:
            os.environ.pop("GEOMSTATS_BACKEND", None)
        else:
            os.environ["GEOMSTATS_BACKEND"] = env


@pytest.fixture
def geomfum_numpy():
    """geomfum imported with its numpy backend for the test (:func:`geomfum_backend`)."""
    with geomfum_backend("numpy"):
        yield


@pytest.fixture
def geomfum_pytorch():
    """geomfum imported with its pytorch backend for the test (:func:`geomfum_backend`)."""
    with geomfum_backend("pytorch"):
        yield


def _shared_dir() -> Path | None:
    env = os.environ.get("JAXSPECTRAL_SHARED")
    p = Path(env) if env else _ROOT.parent / "shared"
    return p if (p / "data").is_dir() else None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (or ``$JAXSPECTRAL_SHARED/data``); skips the test when it is absent."""
    p = _shared_dir()
    if p is None:
        pytest.skip("real-mesh data not found: needs ../shared/data beside the checkout (or $JAXSPECTRAL_SHARED)")
    return p / "data"


@pytest.fixture(scope="session")
def cat(shared_data):
    import jaxspectral as js

    return js.load_mesh(shared_data / "pyfm" / "cat-00.off")


@pytest.fixture(scope="session")
def lion(shared_data):
    import jaxspectral as js

    return js.load_mesh(shared_data / "pyfm" / "lion-00.off")
