"""Notebooks run on small settings, so they cannot rot, and stay what their builders write."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
#: notebook -> (builder module in notebooks/, name of its list of cells)
BUILDERS = {
    "descriptors.ipynb": ("_build", "DESCRIPTORS"),
    "shape_optimisation.ipynb": ("_build_shape_optimisation", "CELLS"),
    "functional_maps.ipynb": ("_build_functional_maps", "CELLS"),
    "deep_functional_maps.ipynb": ("_build_deep_functional_maps", "CELLS"),
}


#: notebook -> assertions run in its kernel after it executed in quick mode: its headline figures, so that they
#: cannot regress silently
HEADLINES = {
    "descriptors.ipynb": """
assert float(info.residuals.max()) < 1e-8, info.residuals.max()
assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.abs(g).max()) > 0
""",
    "functional_maps.ipynb": """
_fit, _zo = 1000 * errors["fitted"].mean(), 1000 * errors[list(maps)[2]].mean()
assert _zo < _fit, ("refinement must lower the error", _fit, _zo)
assert history[-1] < history[0], history
_u, _l = 1000 * learned["uniform weights"].mean(), 1000 * learned["learned weights"].mean()
assert _l < _u, ("learned weights must beat uniform ones on the held-out vertices", _u, _l)
""",
    "deep_functional_maps.ipynb": """
_tta, _fresh = 1000 * errors["adapted network + ZoomOut"].mean(), 1000 * errors["fresh network + ZoomOut"].mean()
_match = 1000 * errors["match (no landmarks)"].mean()
assert _tta < _match, ("test-time adaptation must beat js.match without landmarks", _tta, _match)
assert _tta < _fresh, ("test-time adaptation must improve on the fresh network", _fresh, _tta)
assert tta_losses[-1] < 0.5 * tta_losses[0], tta_losses
assert run.losses[-w:].mean() < run.losses[:w].mean(), run.losses
assert run.compilations == (1 if QUICK else 4), run.compilations
""",
    "shape_optimisation.ipynb": """
_e = res.history.metrics["eig_error"]
assert _e[-1] < 0.5 * _e[0], ("the isospectral error must fall", _e[0], _e[-1])
for _name in ("Adam + barrier + reject flips", "large steps, lambda 10 -> 0.5"):
    _mq = runs[_name].history.mesh_quality
    assert int(_mq["n_flipped"].max()) == 0, (_name, "flipped faces", _mq["n_flipped"])
""",
}


def test_every_notebook_has_a_builder():
    assert {p.name for p in NOTEBOOKS} == set(BUILDERS) == set(HEADLINES)


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_notebook_matches_its_builder(name, oracle):
    """The committed notebook is its builder's output: edit the builder, then run it (python notebooks/<builder>)."""
    nbformat = oracle("nbformat")
    module, attr = BUILDERS[name]
    spec = importlib.util.spec_from_file_location(module, NOTEBOOK_DIR / f"{module}.py")
    builder = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(builder)
    nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
    built = [(c.cell_type, c.source) for c in getattr(builder, attr)]
    assert [(c.cell_type, c.source) for c in nb.cells] == built, f"{name} is stale: run notebooks/{module}.py"


#: XLA flag of the notebook kernels (quick mode compiles more than it computes)
FAST_COMPILE = "--xla_backend_optimization_level=0"
#: notebooks that tests/test_docs.py::test_site_builds_and_renders executes (through :func:`run_notebook`, with
#: their headline assertions) and then renders in the site it checks: one execution serves both tests
RUN_BY_THE_DOCS_TEST = ("functional_maps.ipynb",)


def run_notebook(path: Path, monkeypatch: pytest.MonkeyPatch, oracle, mpl_backend: str = "Agg"):
    """Execute the notebook ``path`` in quick mode (``JAXSPECTRAL_NB_QUICK=1``), then its :data:`HEADLINES` in the
    same kernel; fail on any error. Returns the executed notebook, without the headline cell (as the docs render
    it: ``mpl_backend="module://matplotlib_inline.backend_inline"`` keeps the figures as outputs)."""
    nbformat = oracle("nbformat")
    nbclient = oracle("nbclient")
    oracle("matplotlib")
    monkeypatch.setenv("JAXSPECTRAL_NB_QUICK", "1")
    monkeypatch.setenv("MPLBACKEND", mpl_backend)
    # quick runs are compile-bound: XLA's CPU backend without LLVM optimisation compiles ~30-40% faster and runs
    # the few quick steps a little slower (measured: 18-29% less CPU per notebook, the same printed figures)
    monkeypatch.setenv("XLA_FLAGS", " ".join(filter(None, (os.environ.get("XLA_FLAGS"), FAST_COMPILE))))
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "commit notebooks without outputs"
    nb.cells.append(nbformat.v4.new_code_cell(HEADLINES[path.name].strip()))
    resources = {"metadata": {"path": str(path.parent)}}
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3", resources=resources)
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, [f"{e.ename}: {e.evalue}" for e in errors]
    assert os.environ["JAXSPECTRAL_NB_QUICK"] == "1"
    nb.cells.pop()
    return nb


def test_every_notebook_runs_somewhere():
    from . import test_docs

    assert set(RUN_BY_THE_DOCS_TEST) == {Path(test_docs.NOTEBOOK).name + ".ipynb"}
    assert set(RUN_BY_THE_DOCS_TEST) <= {p.name for p in NOTEBOOKS}


@pytest.mark.parametrize("path", [p for p in NOTEBOOKS if p.name not in RUN_BY_THE_DOCS_TEST],
                         ids=[p.name for p in NOTEBOOKS if p.name not in RUN_BY_THE_DOCS_TEST])
def test_notebook_runs(path, monkeypatch, oracle):
    run_notebook(path, monkeypatch, oracle)
