"""Datasets for learning (jaxspectral.nn._data) and the on-disk operator cache with its parallel engines
(jaxspectral.nn._cache, the ``preprocess`` command)."""

from __future__ import annotations

import argparse
import os
import shutil
import zipfile

import jax
import numpy as np
import pytest

import jaxspectral as js
from jaxspectral.nn import _cache
from jaxspectral.nn._cache import CacheWarning, OperatorSettings, load_operators, preprocess, spectral_operators
from jaxspectral.nn._cli_preprocess import add_parser, run
from jaxspectral.nn._data import GroundTruthMap, ShapeDataset, make_pairs, read_correspondence

K = 8
N_SHAPES = 4


def _template():
    return js.shapes.icosphere(1)  # 42 vertices, 80 faces


def _write_faust_like(root, n_shapes=N_SHAPES, skip_corr=()):
    """FAUST_r layout: root/off/tr_reg_XXX.off, root/corres/tr_reg_XXX.vts (1-based). Shape i is a smooth
    deformation of the template with its vertices shuffled: shape vertex p is template vertex order[i][p]."""
    t = _template()
    v0, f0 = np.asarray(t.vertices, np.float64), np.asarray(t.faces)
    rng = np.random.default_rng(0)
    (root / "off").mkdir(parents=True)
    (root / "corres").mkdir()
    orders = []
    for i in range(n_shapes):
        order = rng.permutation(v0.shape[0])
        inv = np.argsort(order)
        a = rng.normal(size=3)
        v = v0 * (1.0 + 0.2 * np.tanh(v0 @ a))[:, None]
        name = f"tr_reg_{i:03d}"
        js.save_mesh(js.Mesh(v[order], inv[f0]), root / "off" / f"{name}.off")
        if i not in skip_corr:
            np.savetxt(root / "corres" / f"{name}.vts", inv + 1, fmt="%d")  # template vertex t -> shape vertex
        orders.append(order)
    return orders


@pytest.fixture(scope="module")
def faust(tmp_path_factory):
    root = tmp_path_factory.mktemp("faust_r")
    orders = _write_faust_like(root)
    return root, orders


@pytest.fixture(scope="module")
def serial(faust, tmp_path_factory):
    """The serial run every engine is compared with (default compute: DiffusionNet's operators)."""
    root, _ = faust
    cache = tmp_path_factory.mktemp("cache_serial")
    ds = ShapeDataset.from_folder(root)
    paths, stats = preprocess(ds, cache, k=K, engine="serial", return_stats=True)
    return ds, cache, paths, stats


def _leaves(path):
    with np.load(path) as z:
        return {name: z[name] for name in z.files if name.startswith("leaf_")}


def _assert_identical_entries(paths_a, paths_b):
    assert [p.name for p in paths_a] == [p.name for p in paths_b]
    for a, b in zip(paths_a, paths_b, strict=True):
        la, lb = _leaves(a), _leaves(b)
        assert la.keys() == lb.keys() and len(la) >= 6
        for name in la:
            np.testing.assert_array_equal(la[name], lb[name], err_msg=f"{a.name}:{name}")


# -- readers -------------------------------------------------------------------------------------------------------


def test_faust_layout_reader(faust):
    root, orders = faust
    ds = ShapeDataset.from_folder(root)
    assert ds.names == tuple(f"tr_reg_{i:03d}" for i in range(N_SHAPES))
    assert len(ds) == N_SHAPES and ds.has_correspondences
    assert ds.records[1].corr_path == root / "corres" / "tr_reg_001.vts"
    mesh = ds[2]
    assert isinstance(mesh, js.Mesh) and mesh.n_vertices == 42 and mesh.n_faces == 80
    corr = ds.correspondence(2)
    assert corr.dtype == np.int64 and corr.min() == 0  # 1-based file, 0-based result
    np.testing.assert_array_equal(orders[2][corr], np.arange(42))  # corr[t] is the shape vertex of template t
    assert ds.index("tr_reg_003") == 3
    assert ds[1:3].names == ("tr_reg_001", "tr_reg_002") and ds[::-1].names[0] == "tr_reg_003"
    with pytest.raises(KeyError, match="no shape named 'nope'"):
        ds.index("nope")
    with pytest.raises(IndexError, match="out of range for 4 shapes"):
        ds.load(4)


def test_ground_truth_composition(faust):
    root, orders = faust
    ds = ShapeDataset.from_folder(root)
    gt = ds.ground_truth(0, 2)  # shape 1 = tr_reg_000 (x), shape 2 = tr_reg_002 (y)
    assert len(gt) == 42
    np.testing.assert_array_equal(gt.vertices_1, ds.correspondence(0))
    np.testing.assert_array_equal(gt.vertices_2, ds.correspondence(2))
    # paired vertices are the same template vertex
    np.testing.assert_array_equal(orders[0][gt.vertices_1], orders[2][gt.vertices_2])
    p2p = gt.p2p_21(42)
    np.testing.assert_array_equal(orders[0][p2p], orders[2])  # every vertex of y to its template twin on x
    # the reference evaluation over the template: a perfect map has zero geodesic error
    assert js.geodesic_error(ds[0], p2p[gt.vertices_2], gt.vertices_1, method="dijkstra") == 0.0


def test_dense_map_repeats_and_gaps():
    gt = GroundTruthMap(vertices_1=np.array([5, 6, 7, 8]), vertices_2=np.array([0, 0, 2, 0]))
    np.testing.assert_array_equal(gt.p2p_21(4), [5, -1, 7, -1])  # first template occurrence wins, -1 if absent
    np.testing.assert_array_equal(gt.p2p_21(3, fill=9), [5, 9, 7])
    with pytest.raises(ValueError, match="n2=2 is too small"):
        gt.p2p_21(2)


def test_missing_correspondences(tmp_path):
    root = tmp_path / "ds"
    _write_faust_like(root, n_shapes=3, skip_corr=(1,))
    ds = ShapeDataset.from_folder(root)
    expected = str(root / "corres" / "tr_reg_001.vts")
    with pytest.raises(FileNotFoundError, match="shape 'tr_reg_001' has no correspondence file: expected") as err:
        ds.ground_truth(0, 1)
    assert expected in str(err.value)
    shutil.rmtree(root / "corres")
    plain = ShapeDataset.from_folder(root)
    assert not plain.has_correspondences
    with pytest.raises(FileNotFoundError, match="'tr_reg_000' has no correspondence file: the dataset has no corr"):
        plain.correspondence(0)


def test_bad_correspondence_files(tmp_path):
    f = tmp_path / "a.vts"
    np.savetxt(f, np.arange(5), fmt="%d")  # 0-based file read as 1-based
    with pytest.raises(ValueError, match=r"line 1: index 0 is below 1 \(0-based file\? pass one_based=False\)"):
        read_correspondence(f)
    np.testing.assert_array_equal(read_correspondence(f, one_based=False), np.arange(5))
    np.savetxt(f, [1, 2, 9], fmt="%d")
    with pytest.raises(ValueError, match="shape 'a': .*line 3: index 9 out of range for 5 vertices"):
        read_correspondence(f, 5, name="a")
    f.write_text("1 2\n3 4\n")
    with pytest.raises(ValueError, match="one integer vertex index per line"):
        read_correspondence(f)
    f.write_text("")
    with pytest.raises(ValueError, match="is empty"):
        read_correspondence(f)
    with pytest.raises(FileNotFoundError, match="no correspondence file"):
        read_correspondence(tmp_path / "missing.vts")


def test_plain_folder_and_empty_dataset(tmp_path):
    root = tmp_path / "meshes"
    root.mkdir()
    with pytest.raises(ValueError, match="empty dataset: no .off/.obj/.ply files in"):
        ShapeDataset.from_folder(root)
    (root / "notes.txt").write_text("not a mesh")
    with pytest.raises(ValueError, match="empty dataset"):
        ShapeDataset.from_folder(root)
    with pytest.raises(ValueError, match="empty dataset: no shape files given"):
        ShapeDataset([])
    with pytest.raises(FileNotFoundError, match="no dataset folder"):
        ShapeDataset.from_folder(tmp_path / "missing")
    js.save_mesh(js.shapes.icosphere(1), root / "b.obj")
    js.save_mesh(js.shapes.torus(8, 4), root / "a.ply")
    (root / "corr").mkdir()
    np.savetxt(root / "corr" / "a.vts", [1, 2, 32], fmt="%d")
    ds = ShapeDataset.from_folder(root)
    assert ds.names == ("a", "b") and ds.has_correspondences
    assert ds[0].n_vertices == 32 and ds[1].n_vertices == 42
    np.testing.assert_array_equal(ds.correspondence(0), [0, 1, 31])
    with pytest.raises(ValueError, match="duplicate shape name 'a'"):
        ShapeDataset([root / "a.ply", tmp_path / "a.off"])
    with pytest.raises(ValueError, match="the subset selects no shapes"):
        ds.subset([])


def _cloud_folder(root, mesh_file):
    root.mkdir()
    rng = np.random.default_rng(1)
    for i in range(2):
        np.savetxt(root / f"c{i}.xyz", rng.normal(size=(42, 3)))
    shutil.copyfile(mesh_file, root / "m.off")  # a mesh file's vertices as a cloud
    return ShapeDataset.from_folder(root, kind="points", n_neighbors=10)


def test_point_cloud_folder(tmp_path, faust):
    ds = _cloud_folder(tmp_path / "clouds", faust[0] / "off" / "tr_reg_000.off")
    assert ds.names == ("c0", "c1", "m")
    clouds = [ds[i] for i in range(3)]
    assert all(isinstance(c, js.PointCloud) for c in clouds) and clouds[2].n_points == 42
    assert clouds[0].n_neighbors == 10 and ds.n_vertices(0) == 42 and "point clouds" in repr(ds)
    assert ShapeDataset.from_folder(tmp_path / "clouds").names == ("m",)  # meshes only by default
    mesh = ShapeDataset.from_folder(faust[0])[0]  # the same vertices as a mesh, or with other neighbourhoods
    assert _cache.mesh_digest(clouds[2]) != _cache.mesh_digest(mesh)
    assert _cache.mesh_digest(clouds[2]) != _cache.mesh_digest(js.PointCloud(mesh.vertices, 12))


@pytest.mark.slow  # every cloud compiles its own programs (static soup): seconds per cloud
def test_point_cloud_cache(tmp_path, faust, serial):
    ds = _cloud_folder(tmp_path / "clouds", faust[0] / "off" / "tr_reg_000.off")
    paths, st = preprocess(ds, tmp_path / "c", k=K, engine="serial", return_stats=True)
    assert st["status"] == ["computed"] * 3
    ops = load_operators(tmp_path / "c", tmp_path / "clouds" / "c1.xyz", OperatorSettings(k=K), kind="points",
                         n_neighbors=10)
    assert ops.evecs.shape == (42, K) and ops.frames.shape == (42, 3, 3)
    with pytest.raises(FileNotFoundError):  # another neighbourhood size: another key
        load_operators(tmp_path / "c", tmp_path / "clouds" / "c1.xyz", OperatorSettings(k=K), kind="points",
                       n_neighbors=12)
    assert paths[2].name != serial[2][0].name  # the mesh file read as a cloud is not the mesh's entry


# -- pairs and splits ----------------------------------------------------------------------------------------------


def test_pairs():
    allp = make_pairs(5)
    assert allp.shape == (20, 2) and np.all(allp[:, 0] != allp[:, 1])
    assert len({tuple(p) for p in allp.tolist()}) == 20
    r1 = make_pairs(5, "random", n_pairs=7, seed=3)
    assert r1.shape == (7, 2) and np.all(r1[:, 0] != r1[:, 1]) and len({tuple(p) for p in r1.tolist()}) == 7
    assert {tuple(p) for p in r1.tolist()} <= {tuple(p) for p in allp.tolist()}
    np.testing.assert_array_equal(r1, make_pairs(5, "random", n_pairs=7, seed=3))
    assert not np.array_equal(r1, make_pairs(5, "random", n_pairs=7, seed=4))
    full = make_pairs(5, "random", n_pairs=20, seed=0)
    np.testing.assert_array_equal(full, allp)
    with pytest.raises(ValueError, match=r"n_pairs in \[1, 20\]"):
        make_pairs(5, "random", n_pairs=21)
    with pytest.raises(ValueError, match="at least 2 shapes"):
        make_pairs(1)
    with pytest.raises(ValueError, match="mode must be"):
        make_pairs(3, "some")


def test_splits(tmp_path):
    ds = ShapeDataset([tmp_path / f"tr_reg_{i:03d}.off" for i in range(100)])  # files are read lazily
    train, test = ds.split("faust")
    assert train.names == tuple(f"tr_reg_{i:03d}" for i in range(80))
    assert test.names == tuple(f"tr_reg_{i:03d}" for i in range(80, 100))
    with pytest.raises(ValueError, match=r"'scape' split needs 71 shapes .*the dataset has 100"):
        ds.split("scape")
    tr, te = ds.split_indices(test_fraction=0.25, seed=1)
    assert tr.size == 75 and te.size == 25 and np.intersect1d(tr, te).size == 0
    np.testing.assert_array_equal(np.union1d(tr, te), np.arange(100))
    np.testing.assert_array_equal(te, ds.split_indices(test_fraction=0.25, seed=1)[1])
    assert not np.array_equal(te, ds.split_indices(test_fraction=0.25, seed=2)[1])
    tr, te = ds.split_indices(test=[3, 1])
    np.testing.assert_array_equal(te, [3, 1])
    assert tr.size == 98 and 1 not in tr and 3 not in tr
    with pytest.raises(ValueError, match="train and test share shape 5"):
        ds.split_indices(train=[5, 6], test=[5])
    with pytest.raises(ValueError, match="test index 100 out of range"):
        ds.split_indices(test=[100])
    with pytest.raises(ValueError, match="exactly one split rule"):
        ds.split_indices("faust", test_fraction=0.2)
    with pytest.raises(ValueError, match="leaves the test set empty"):
        ds.split(train=np.arange(100))


# -- cache ---------------------------------------------------------------------------------------------------------


def test_cache_hits_and_operators(serial):
    ds, cache, paths, stats = serial
    assert stats["status"] == ["computed"] * N_SHAPES and len(set(paths)) == N_SHAPES
    mtimes = [p.stat().st_mtime_ns for p in paths]
    again, stats2 = preprocess(ds, cache, k=K, engine="serial", return_stats=True)
    assert again == paths and stats2["status"] == ["hit"] * N_SHAPES
    assert [p.stat().st_mtime_ns for p in paths] == mtimes  # not rewritten
    assert not [p for p in cache.iterdir() if p.suffix == ".tmp"]  # no temporary file left
    ops = load_operators(cache, ds.records[1], OperatorSettings(k=K))
    assert isinstance(ops, js.nn.DiffusionOperators)
    with jax.enable_x64(True):
        ref = js.nn.diffusion_operators(js.load_mesh(ds.paths[1], dtype="float64"), K)
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(ops), strict=True):
        assert b.dtype == np.float32 or b.dtype.kind == "i"
        np.testing.assert_array_equal(np.asarray(a), b)


def test_cache_keyed_by_settings(serial, tmp_path):
    ds, cache, paths, _ = serial
    cache2 = tmp_path / "c"
    shutil.copytree(cache, cache2)
    rec = ds.records[0]
    other_k, st = preprocess(ds.subset([0]), cache2, k=K - 2, engine="serial", return_stats=True)
    assert st["status"] == ["computed"] and other_k[0] != paths[0]
    assert load_operators(cache2, rec, OperatorSettings(k=K - 2)).evals.shape == (K - 2,)
    assert load_operators(cache2, rec, OperatorSettings(k=K)).evals.shape == (K,)
    s64 = OperatorSettings(k=K, dtype="float64")
    with pytest.raises(FileNotFoundError, match=r"no cached operators of 'tr_reg_000' .* run jaxspectral.nn.prepro"):
        load_operators(cache2, rec, s64)
    assert load_operators(cache2, rec, s64, compute_missing=True).mass.dtype == np.float64
    spec = OperatorSettings(k=K, compute=spectral_operators)
    with pytest.raises(FileNotFoundError):
        load_operators(cache2, rec, spec)
    (p_spec,), st = preprocess(ds.subset([0]), cache2, settings=spec, engine="serial", return_stats=True)
    assert st["status"] == ["computed"] and p_spec not in paths
    ops = load_operators(cache2, rec, spec)
    assert sorted(ops) == ["evals", "evecs", "mass"]
    full = load_operators(cache2, rec, OperatorSettings(k=K))
    np.testing.assert_allclose(ops["evals"], full.evals, rtol=1e-4, atol=1e-5)  # same cotangent spectrum
    with pytest.raises(ValueError, match="options must be JSON-serialisable"):
        OperatorSettings(options={"x": object()})
    with pytest.raises(ValueError, match="module-level function"):
        OperatorSettings(compute=lambda m, k, dtype: {})


def test_cache_keyed_by_contents(serial, tmp_path):
    ds, cache, paths, _ = serial
    cache2 = tmp_path / "c"
    shutil.copytree(cache, cache2)
    mesh = js.load_mesh(ds.paths[0], dtype="float64")
    v = np.asarray(mesh.vertices).copy()
    v[3] += 1e-3  # one vertex moved: other contents, other entry
    moved = tmp_path / "moved" / "tr_reg_000.off"
    moved.parent.mkdir()
    js.save_mesh(js.Mesh(v, mesh.faces), moved)
    (p_moved,), st = preprocess([moved], cache2, k=K, engine="serial", return_stats=True)
    assert st["status"] == ["computed"] and p_moved != paths[0]
    assert not np.array_equal(load_operators(cache2, moved, OperatorSettings(k=K)).mass,
                              load_operators(cache2, ds.records[0], OperatorSettings(k=K)).mass)
    # the same contents under another name: the same entry
    copy = tmp_path / "copy" / "renamed.off"
    copy.parent.mkdir()
    shutil.copyfile(ds.paths[0], copy)
    (p_copy,), st = preprocess([copy], cache2, k=K, engine="serial", return_stats=True)
    assert st["status"] == ["hit"] and p_copy == cache2 / paths[0].name
    assert _cache.mesh_digest(mesh) == _cache.mesh_digest((np.asarray(mesh.vertices), np.asarray(mesh.faces)))


def test_file_index_serves_hits_without_parsing(serial, tmp_path, monkeypatch):
    ds, cache, paths, _ = serial
    cache2 = tmp_path / "c"
    shutil.copytree(cache, cache2)
    index = sorted((cache2 / _cache.INDEX_DIR).iterdir())
    assert len(index) == N_SHAPES and all(p.suffix == ".json" for p in index)  # one record per file, no .tmp

    def no_parsing(*args, **kwargs):
        raise AssertionError("a known file was parsed")

    with monkeypatch.context() as m:  # every file known: hits from the bytes' hash, no mesh parsed, no task run
        m.setattr(_cache, "_read_shape", no_parsing)
        again, st = preprocess(ds, cache2, k=K, engine="serial", return_stats=True)
    assert again == [cache2 / p.name for p in paths] and st["status"] == ["hit"] * N_SHAPES
    # without the index (or with unusable records) the task parses, finds the hits and writes the index again
    shutil.rmtree(cache2 / _cache.INDEX_DIR)
    (cache2 / _cache.INDEX_DIR).mkdir()
    for p in index[:2]:
        p.write_text("{not json")
    _, st = preprocess(ds, cache2, k=K, engine="serial", return_stats=True)
    assert st["status"] == ["hit"] * N_SHAPES
    assert sorted((cache2 / _cache.INDEX_DIR).iterdir()) == index
    # a file rewritten in place with other contents: new bytes, another record, a new entry
    mesh = js.load_mesh(ds.paths[0], dtype="float64")
    moved = tmp_path / "tr_reg_000.off"
    shutil.copyfile(ds.paths[0], moved)
    assert preprocess([moved], cache2, k=K, engine="serial", return_stats=True)[1]["status"] == ["hit"]
    js.save_mesh(mesh.replace(vertices=mesh.vertices * 1.01), moved)
    (p_new,), st = preprocess([moved], cache2, k=K, engine="serial", return_stats=True)
    assert st["status"] == ["computed"] and p_new.name not in {p.name for p in paths}


def _rewrite(path, change):
    with np.load(path) as z:
        arrays = {name: z[name] for name in z.files}
    change(arrays)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _flip(path):
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 16] = bytes(b ^ 0xFF for b in data[mid:mid + 16])
    path.write_bytes(bytes(data))


CORRUPTIONS = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]),
    "flipped bytes": _flip,
    "not a zip": lambda p: p.write_bytes(b"garbage"),
    "empty": lambda p: p.write_bytes(b""),
    "missing key": lambda p: _rewrite(p, lambda a: a.pop("__checksum__")),
    "missing leaf": lambda p: _rewrite(p, lambda a: a.pop("leaf_00002")),
    "wrong shape": lambda p: _rewrite(p, lambda a: a.update(leaf_00000=a["leaf_00000"][:-1])),
    "checksum mismatch": lambda p: _rewrite(p, lambda a: a.update(leaf_00000=a["leaf_00000"] * 1.5)),
}


@pytest.mark.parametrize("kind", list(CORRUPTIONS))
def test_corrupted_entry_recomputed(serial, tmp_path, kind):
    ds, cache, paths, _ = serial
    cache2 = tmp_path / "c"
    shutil.copytree(cache, cache2)
    target = cache2 / paths[1].name
    CORRUPTIONS[kind](target)
    with pytest.warns(CacheWarning, match=r"tr_reg_001.*is unusable: .*recomputing it"):
        new, st = preprocess(ds, cache2, k=K, engine="serial", return_stats=True)
    assert st["status"] == ["hit", "recomputed", "hit", "hit"]
    _assert_identical_entries(new, paths)
    # load_operators checks as well
    CORRUPTIONS[kind](target)
    with pytest.warns(CacheWarning, match="unusable"):
        ops = load_operators(cache2, ds.records[1], OperatorSettings(k=K))
    np.testing.assert_array_equal(ops.evecs, _leaves(paths[1])["leaf_00002"])


def test_entry_of_another_mesh_never_returned(serial, tmp_path):
    ds, cache, paths, _ = serial
    cache2 = tmp_path / "c"
    shutil.copytree(cache, cache2)
    shutil.copyfile(cache2 / paths[2].name, cache2 / paths[1].name)  # a sound entry, but of tr_reg_002
    with pytest.warns(CacheWarning, match=r"not the one asked for"):
        ops = load_operators(cache2, ds.records[1], OperatorSettings(k=K))
    np.testing.assert_array_equal(ops.mass, _leaves(paths[1])["leaf_00000"])
    _assert_identical_entries([cache2 / p.name for p in paths], paths)


def test_nonfinite_operators_rejected(tmp_path):
    mesh = _template()
    with pytest.raises(js.MeshError, match=r"leaf \['mass'\] has 42 non-finite values"):
        _cache._as_leaves({"mass": np.full(42, np.nan)}, "m")
    with pytest.raises(TypeError, match="is a str, not an array"):
        _cache._as_leaves({"a": "x"}, "m")
    with pytest.raises(ValueError, match="workers must be >= 1"):
        preprocess([tmp_path / "x.off"], tmp_path, workers=0)
    with pytest.raises(ValueError, match="engine must be"):
        preprocess([tmp_path / "x.off"], tmp_path, engine="threads")
    with pytest.raises(FileNotFoundError, match="no mesh file"):
        preprocess([tmp_path / "x.off"], tmp_path, engine="serial")
    assert mesh.n_vertices == 42


def test_errors_name_the_file(serial, tmp_path):
    ds, _, _, _ = serial
    with pytest.raises(ValueError, match=r"tr_reg_000\.off: .*k"):
        preprocess(ds.subset([0]), tmp_path / "c", k=42, engine="serial")  # k >= n
    bad = tmp_path / "bad.off"
    bad.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 1\n")  # a face repeating a vertex
    with pytest.raises(js.MeshError, match=r"bad\.off: face 0 repeats a vertex"):
        preprocess([bad], tmp_path / "c", k=1, engine="serial")


def test_worker_environment():
    before = {v: os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "XLA_FLAGS")}
    with _cache._one_thread_environment():
        assert os.environ["OMP_NUM_THREADS"] == "1" and os.environ["MKL_NUM_THREADS"] == "1"
        assert "--xla_cpu_multi_thread_eigen=false" in os.environ["XLA_FLAGS"]
    assert {v: os.environ.get(v) for v in before} == before


# -- parallel engines ----------------------------------------------------------------------------------------------


def test_process_pool_matches_serial(serial, tmp_path):
    ds, _, paths, _ = serial
    with _cache.worker_pool(2) as pool:
        new, st = preprocess(ds, tmp_path / "c", k=K, executor=pool, return_stats=True)
        assert st["status"] == ["computed"] * N_SHAPES
        _assert_identical_entries(new, paths)
        # each worker runs one BLAS/OpenMP thread and XLA without its Eigen thread pool
        assert pool.submit(os.getenv, "OPENBLAS_NUM_THREADS").result() == "1"
        assert "--xla_cpu_multi_thread_eigen=false" in pool.submit(os.getenv, "XLA_FLAGS").result()
        threadpoolctl = pytest.importorskip("threadpoolctl")
        info = pool.submit(threadpoolctl.threadpool_info).result()
        assert info and all(lib["num_threads"] == 1 for lib in info)
    with pytest.raises(ValueError, match="executor= is for engine='process'"):
        preprocess(ds, tmp_path / "c", engine="serial", executor=pool)


@pytest.fixture(scope="module")
def dask_cluster():
    distributed = pytest.importorskip("distributed", reason="needs the distributed extra")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        yield cluster


def test_dask_matches_serial(serial, dask_cluster, tmp_path):
    import distributed

    ds, _, paths, _ = serial
    with distributed.Client(dask_cluster) as client:
        new, st = preprocess(ds, tmp_path / "c", k=K, engine="dask", client=client, return_stats=True)
    assert st["status"] == ["computed"] * N_SHAPES
    _assert_identical_entries(new, paths)
    # by scheduler address, recomputing one shape (the workers are warm)
    again, st = preprocess(ds.subset([2]), tmp_path / "c", k=K, engine="dask", client=dask_cluster.scheduler_address,
                           recompute=True, return_stats=True)
    assert st["status"] == ["computed"]
    _assert_identical_entries(again, paths[2:3])


# -- command line --------------------------------------------------------------------------------------------------


def _parse(argv):
    parser = argparse.ArgumentParser(prog="jaxspectral")
    add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def test_cli_preprocess(faust, serial, tmp_path, capsys):
    root, _ = faust
    _, cache, paths, _ = serial
    out = tmp_path / "cache"
    shutil.copytree(cache, out)
    (out / paths[0].name).write_bytes(b"broken")
    args = _parse(["preprocess", str(root), "--out", str(out), "--k", str(K), "--engine", "serial",
                   "--progress", "never"])
    assert run(args) == 0
    captured = capsys.readouterr()
    assert f"{N_SHAPES} shapes: 0 computed, 3 from the cache, 1 recomputed" in captured.out
    assert "jaxspectral: warning: cache entry" in captured.err and "tr_reg_000" in captured.err
    _assert_identical_entries(paths, [out / p.name for p in paths])
    args = _parse(["preprocess", str(root), "--out", str(tmp_path / "f64"), "--k", str(K), "--dtype", "float64",
                   "--engine", "serial"])
    assert run(args) == 0
    assert f"{N_SHAPES} computed, 0 from the cache" in capsys.readouterr().out
    with pytest.raises(ValueError, match="--scheduler ADDR needs --engine dask"):
        run(_parse(["preprocess", str(root), "--out", str(out), "--scheduler", "tcp://x:1"]))
    with pytest.raises(ValueError, match="--k must be positive"):
        run(_parse(["preprocess", str(root), "--out", str(out), "--k", "0"]))


def test_entry_is_a_zip_of_npy(serial):
    _, _, paths, _ = serial
    with zipfile.ZipFile(paths[0]) as z:
        names = sorted(z.namelist())
    assert names[:3] == ["__checksum__.npy", "__meta__.npy", "__skeleton__.npy"]
    assert all(n.startswith("leaf_") for n in names[3:])
