"""jaxspectral.datasets with the offline path (JAXSPECTRAL_DATA) pointed at ../shared/data/pyfm."""

from __future__ import annotations

import pytest

import jaxspectral as js


def test_offline_datasets(shared_data, monkeypatch):
    monkeypatch.setenv("JAXSPECTRAL_DATA", str(shared_data / "pyfm"))
    assert js.datasets.cat().n_vertices == 7207
    assert js.datasets.lion().n_vertices == 5000
    lm = js.datasets.cat_lion_landmarks()
    assert lm.shape == (5, 2)
    assert js.datasets.lion2cat().shape == (5000,)


def test_dataset_errors(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXSPECTRAL_DATA", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="has no file 'cat-00.off'"):
        js.datasets.fetch("cat-00.off")
    (tmp_path / "lion2cat").write_text("0\n1\n")
    with pytest.raises(ValueError, match="SHA-256"):
        js.datasets.fetch("lion2cat")
    with pytest.raises(KeyError, match="unknown dataset"):
        js.datasets.fetch("dragon.off")


def test_download_failure_is_clear(tmp_path, monkeypatch):
    pytest.importorskip("pooch")
    monkeypatch.delenv("JAXSPECTRAL_DATA", raising=False)
    monkeypatch.setenv("JAXSPECTRAL_CACHE", str(tmp_path))
    monkeypatch.setattr(js.datasets, "_BASE_URL", "http://127.0.0.1:9/")  # nothing listens on the discard port
    with pytest.raises(FileNotFoundError, match="JAXSPECTRAL_DATA"):
        js.datasets.fetch("landmarks.txt")
