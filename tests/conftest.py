"""Shared fixtures: float64 everywhere, rank promotion errors, and the location of ../shared data."""

from __future__ import annotations

import os

# JAX's CPU eigh calls OpenBLAS, whose threads fight XLA's on small machines (a 360 x 360 eigh: 1.9 s instead
# of 25 ms under load); one BLAS thread per process keeps test times sane. Must be set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

_ROOT = Path(__file__).resolve().parents[1]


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
