"""The ``jaxspectral`` command line: ``spectrum`` (eigenvalues of a mesh file, point file or built-in shape),
``match`` (functional-map correspondence between two mesh or point files) and ``demo``."""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from collections.abc import Sequence

import numpy as np

from ._progress import progress_bar


def _setup(dtype: str) -> None:
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


def _is_point_file(path: str) -> bool:
    """A text point file (by extension), or a file trimesh reads without faces (``.ply`` / ``.off`` points)."""
    import trimesh

    from ._io import TEXT_POINT_FORMATS

    if path.lower().endswith(TEXT_POINT_FORMATS):
        return True
    if not os.path.exists(path):
        return False
    try:
        loaded = trimesh.load(path, process=False)
    except Exception:  # unreadable: load_mesh reports it
        return False
    return isinstance(loaded, trimesh.PointCloud) or (isinstance(loaded, trimesh.Trimesh) and len(loaded.faces) == 0
                                                      and len(loaded.vertices) > 0)


def _load_file(path: str, dtype: str, strict: bool = False, as_cloud: bool = False, n_neighbors: int = 30):
    """``load_mesh`` (or ``load_point_cloud`` for a point file, or a mesh file with ``as_cloud``), its
    ``MeshWarning`` s (one per kind of defect) printed as ``jaxspectral: warning: ...``."""
    import jaxspectral as js

    from ._pointcloud import load_point_cloud

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", js.MeshWarning)
        if as_cloud or _is_point_file(path):
            mesh = load_point_cloud(path, n_neighbors, dtype=dtype)
        else:
            mesh = js.load_mesh(path, strict=strict, dtype=dtype)
    for w in caught:
        if issubclass(w.category, js.MeshWarning):
            print(f"jaxspectral: warning: {path}: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return mesh


def _load(args):
    import jaxspectral as js

    if args.mesh is not None:
        return _load_file(args.mesh, args.dtype, args.strict, args.point_cloud, args.n_neighbors), args.mesh
    if args.point_cloud:
        raise ValueError("--point-cloud needs a file (the built-in shapes are meshes)")
    mesh = js.shapes.by_name(args.shape, args.resolution, dtype=args.dtype)
    return mesh, f"shapes.{args.shape}" + (f"({args.resolution})" if args.resolution is not None else "()")


def _spectrum(args) -> int:
    import jaxspectral as js

    _setup(args.dtype)
    _check_n_neighbors(args.n_neighbors)
    mesh, name = _load(args)
    cloud = isinstance(mesh, js.PointCloud)
    kind = _laplacian_kind(args.laplacian, cloud, name)
    if cloud and args.mass != "lumped":
        raise ValueError(f"{name} is a point cloud: its Laplacian has a lumped mass only (drop --mass {args.mass})")
    n_all = mesh.n_points if cloud else mesh.n_vertices
    kept = None
    if not cloud and not mesh.topology.referenced.all():  # zero mass, no spectrum: solve on the used vertices
        mesh, kept = mesh.remove_unreferenced()
    t0 = time.perf_counter()
    if cloud:  # spectrum(cloud) is eigsh of its Laplacian; the mass gives the area
        C, M = js.point_cloud_laplacian(mesh)
        evals, evecs, info = js.eigsh(C, M, args.k, args.method, return_info=True)
    else:
        evals, evecs, info = js.spectrum(mesh, args.k, mass=args.mass, method=args.method, kind=kind,
                                         return_info=True)
    evals = np.asarray(evals)
    evecs = np.asarray(evecs)
    dt = time.perf_counter() - t0
    if cloud:
        print(f"# {name}: point cloud of {n_all} points ({mesh.n_neighbors} neighbours, {mesh.triangles.shape[0]} "
              f"triangles in its local Delaunay fans), area {float(M.diag.sum()):.6g}")
    else:
        print(f"# {name}: {n_all} vertices, {mesh.n_faces} faces, area {float(mesh.total_area):.6g}")
    if kept is not None:
        print(f"# {n_all - kept.size} unreferenced vertices left out of the eigenproblem (eigenvectors are 0 there)")
        lifted = np.zeros((n_all, evecs.shape[1]), evecs.dtype)
        lifted[kept] = evecs
        evecs = lifted
    label = "pointcloud" if cloud else kind
    print(f"# first {args.k} eigenvalues of C phi = lambda M phi (laplacian={label}, mass={args.mass}, "
          f"method={args.method}, "
          f"{args.dtype}), max relative residual {float(np.max(np.asarray(info.residuals))):.2e}, {dt:.2f} s")
    for i, lam in enumerate(evals):
        print(f"{i:4d}  {lam:.12g}")
    if args.out:
        if args.out.endswith(".npz"):
            np.savez(args.out, evals=evals, evecs=evecs)
        else:
            np.savetxt(args.out, evals)
        print(f"# wrote {args.out}")
    return 0


def _check_n_neighbors(k: int) -> None:
    if k < 2:
        raise ValueError(f"--n-neighbors must be >= 2; got {k}")


def _laplacian_kind(choice: str | None, cloud: bool, name: str) -> str:
    """The ``kind`` for :func:`jaxspectral.spectrum`: ``--laplacian`` (default cotan) for a mesh; a point cloud has
    the point-cloud Laplacian (``pointcloud``, or robust: the same operator) only."""
    if not cloud:
        if choice == "pointcloud":
            raise ValueError(f"--laplacian pointcloud: {name} is a mesh; pass --point-cloud to use its vertices as a "
                             "point cloud")
        return choice or "cotan"
    if choice not in (None, "pointcloud", "robust"):
        raise ValueError(f"--laplacian {choice}: {name} is a point cloud (no faces); its Laplacian is the point-cloud "
                         "one (--laplacian pointcloud, the default for point files)")
    return "robust"


def _read_index_file(path: str, what: str, columns: int) -> np.ndarray:
    """Whitespace-separated 0-based integer indices, ``columns`` per line (``#`` comments allowed)."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"no {what} file at {path!r}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns on an empty file; reported below instead
            data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise ValueError(f"{what} file {path!r} is not a table of integers: {err}") from None
    if data.size == 0:
        raise ValueError(f"{what} file {path!r} is empty")
    if data.shape[1] != columns or not np.all(data == np.round(data)):
        want = "two integers per line (index on A, index on B)" if columns == 2 else "one integer per line"
        raise ValueError(f"{what} file {path!r} must hold {want}; got a table of shape {data.shape}")
    return data.astype(np.int64)


def _check_range(idx: np.ndarray, n: int, path: str, what: str, mesh_name: str) -> None:
    bad = np.flatnonzero((idx < 0) | (idx >= n))
    if bad.size:
        raise ValueError(f"{what} file {path!r}, line {bad[0] + 1}: index {idx[bad[0]]} out of range for "
                         f"{mesh_name} ({n} vertices, indices 0..{n - 1})")


def _match(args) -> int:
    import jaxspectral as js

    _setup(args.dtype)
    for name, value in (("-k", args.k), ("--k-final", args.k_final), ("--n-descr", args.n_descr),
                        ("--k-descr", args.k_descr)):
        if value < 1:
            raise ValueError(f"{name} must be positive, got {value}")
    if args.refine == "zoomout" and args.k_final < args.k:
        raise ValueError(f"--k-final ({args.k_final}) must be >= -k ({args.k}) for ZoomOut")
    if args.oversample is not None and not args.oversample >= 1.0:
        raise ValueError(f"--oversample must be >= 1 (mesh B's basis size relative to A's); got {args.oversample}")
    if args.out:
        out_dir = os.path.dirname(os.path.abspath(args.out))
        if not os.path.isdir(out_dir):
            raise ValueError(f"--out {args.out!r}: directory {out_dir!r} does not exist")
    _check_n_neighbors(args.n_neighbors)
    t0 = time.perf_counter()
    mesh_a = _load_file(args.mesh_a, args.dtype, args.strict, args.point_cloud in ("A", "AB"), args.n_neighbors)
    mesh_b = _load_file(args.mesh_b, args.dtype, args.strict, args.point_cloud in ("B", "AB"), args.n_neighbors)
    for shape, label, path in ((mesh_a, "A", args.mesh_a), (mesh_b, "B", args.mesh_b)):
        if isinstance(shape, js.PointCloud):
            print(f"# {label} = {path}: point cloud of {shape.n_points} points ({shape.n_neighbors} neighbours)")
        else:
            print(f"# {label} = {path}: {shape.n_vertices} vertices, {shape.n_faces} faces")
    # the meshes' Laplacian; point clouds always get theirs
    laplacian_kind = "cotan" if args.laplacian in (None, "pointcloud") else args.laplacian
    n_a, n_b = (s.n_points if isinstance(s, js.PointCloud) else s.n_vertices for s in (mesh_a, mesh_b))
    if args.gt is not None and isinstance(mesh_a, js.PointCloud):
        raise ValueError(f"--gt: A = {args.mesh_a} is a point cloud, and the geodesic error is measured on A's "
                         "surface (heat-method geodesics need faces); pass A as a mesh")
    landmarks = None
    if args.landmarks is not None:
        landmarks = _read_index_file(args.landmarks, "landmarks", 2)
        if args.n_landmarks is not None:
            if not 1 <= args.n_landmarks <= len(landmarks):
                raise ValueError(f"--n-landmarks {args.n_landmarks}: {args.landmarks!r} holds {len(landmarks)} "
                                 "landmark pairs")
            landmarks = landmarks[: args.n_landmarks]
        _check_range(landmarks[:, 0], n_a, args.landmarks, "landmarks", "A")
        _check_range(landmarks[:, 1], n_b, args.landmarks, "landmarks", "B")
    elif args.n_landmarks is not None:
        raise ValueError("--n-landmarks needs --landmarks FILE")
    gt = None
    if args.gt is not None:
        gt = _read_index_file(args.gt, "ground-truth", 1)[:, 0]
        if gt.shape[0] != n_b:
            raise ValueError(f"ground-truth file {args.gt!r} has {gt.shape[0]} lines; expected one per vertex of "
                             f"B ({n_b})")
        _check_range(gt, n_a, args.gt, "ground-truth", "A")
    print(f"# loaded in {time.perf_counter() - t0:.2f} s; "
          f"{0 if landmarks is None else len(landmarks)} landmark pairs, {args.dtype}", flush=True)
    refine = None if args.refine == "none" else args.refine
    k_final = args.k_final if refine == "zoomout" else args.k
    k_spec = max(args.k, k_final, args.k_descr)
    for name, n in (("A", n_a), ("B", n_b)):
        if k_spec >= n:
            raise ValueError(f"{k_spec} eigenpairs needed (max of -k, --k-final, --k-descr) but {name} has only {n} "
                             "vertices; lower them")
    print(f"# matching: {args.descriptor.upper()} descriptors ({args.n_descr} from {args.k_descr} eigenpairs), "
          f"{args.k} x {args.k} map, refinement {args.refine}"
          + (f" to {k_final} functions of A" if refine == "zoomout" else ""), flush=True)
    options = {} if args.oversample is None else {"oversample": args.oversample}
    res = js.match(mesh_a, mesh_b, landmarks=landmarks, descriptor=args.descriptor, k=args.k, refine=refine,
                   k_final=k_final, n_descr=args.n_descr, k_descr=args.k_descr, engine=args.engine,
                   laplacian_kind=laplacian_kind, **options)
    labels = {"preprocess": "eigenpairs, descriptors", "spectra": "eigenpairs of A and B", "descriptors": "descriptors",
              "fit": "functional map fit", "refine": f"refinement ({args.refine})"}
    for key, seconds in res.timings.items():  # the stages js.match reports, in its order
        print(f"  {labels.get(key, key):<24s} {seconds:8.2f} s")
    print(f"# functional maps (rows: basis of B, columns: basis of A): fitted {tuple(res.fmap_fit.shape)}"
          + (f", refined {tuple(res.fmap_12.shape)}" if refine is not None else ""))
    p2p = np.asarray(res.p2p_21, dtype=np.int64)
    if args.out:
        np.savetxt(args.out, p2p, fmt="%d")
        print(f"# wrote {args.out}: line y is the vertex of A matched to vertex y of B (0-based, {n_b} lines)")
    if gt is not None:
        t1 = time.perf_counter()
        if args.dtype != "float64":  # evaluate in float64 whatever the matching precision (host factorisations)
            _setup("float64")
            with warnings.catch_warnings():  # reported when A was loaded above
                warnings.simplefilter("ignore", js.MeshWarning)
                mesh_a = js.load_mesh(args.mesh_a, strict=args.strict, dtype="float64")
        maps = {"fitted": np.asarray(res.p2p_fit, dtype=np.int64)}
        if refine is not None:
            maps[f"refined ({args.refine})"] = p2p
        # one call: the distances from the ground-truth vertices are computed once for all maps
        both = np.concatenate(list(maps.values()))
        _, per_vertex = js.geodesic_error(mesh_a, both, np.tile(gt, len(maps)), return_per_vertex=True)
        print(f"# geodesic error x1000 vs {args.gt} (mean over B, distances on A / sqrt(area A)) "
              f"[{time.perf_counter() - t1:.2f} s]")
        for i, name in enumerate(maps):
            print(f"  {name:<24s} {1000 * float(np.mean(per_vertex[i * n_b:(i + 1) * n_b])):8.2f}")
    return 0


def _bumpy_pair(sub1: int, sub2: int, seed: int = 0):
    """Two triangulations of one asymmetric bumpy sphere, with the ground-truth map from the second to the first.

    Mesh 1 samples the surface at the vertices of ``icosphere(sub1)``, mesh 2 at a randomly rotated
    ``icosphere(sub2)``; ``gt_21[y]`` is the mesh-1 vertex nearest (on the unit sphere) to mesh-2 vertex ``y``.
    """
    import jaxspectral as js

    rng = np.random.default_rng(seed)
    coef = rng.standard_normal((3, 3))
    rot = np.linalg.qr(rng.standard_normal((3, 3)))[0]

    def surface(p):
        r = 1.0 + 0.25 * np.tanh(p @ coef[0]) * np.sin(2 * p @ coef[1]) + 0.15 * np.cos(3 * p @ coef[2])
        return p * r[:, None]

    s1, s2 = js.shapes.icosphere(sub1), js.shapes.icosphere(sub2)
    u1, u2 = np.asarray(s1.vertices), np.asarray(s2.vertices) @ rot.T
    gt_21 = np.argmax(u2 @ u1.T, axis=1)
    return js.Mesh(surface(u1), s1.faces), js.Mesh(surface(u2), s2.faces), gt_21


def _demo(args) -> int:
    _setup("float64")
    import jax
    import jax.numpy as jnp

    import jaxspectral as js

    print("jaxspectral demo: differentiable spectral geometry on built-in shapes (float64)\n")
    sub = 2 if args.quick else 3
    sphere = js.shapes.icosphere(sub)
    k = 16
    t0 = time.perf_counter()
    evals, _ = js.spectrum(sphere, k, mass="voronoi")
    print(f"1. Unit icosphere ({sphere.n_vertices} vertices): first {k} eigenvalues vs l(l+1), "
          f"multiplicity 2l+1 [{time.perf_counter() - t0:.2f} s]")
    exact = np.repeat([0, 2, 6, 12], [1, 3, 5, 7])
    for lam, ref in zip(np.asarray(evals), exact, strict=True):
        print(f"   {lam:10.5f}   exact {ref:3d}")

    torus = js.shapes.torus(32, 16) if args.quick else js.shapes.torus(64, 24)
    C, M = js.laplacian(torus, mass="fem")
    print(f"\n2. Torus ({torus.n_vertices} vertices, Euler characteristic {torus.euler_characteristic}): "
          f"stiffness with {C.nnz} non-zeros, C @ 1 = {float(jnp.abs(C @ jnp.ones(torus.n_vertices)).max()):.1e}, "
          f"total mass {float(jnp.sum(M.diag) + 2 * jnp.sum(M.offdiag)):.6f} = area {float(torus.total_area):.6f}")
    w, _ = js.eigsh(C, M, 6)
    print("   first 6 eigenvalues:", " ".join(f"{x:.4f}" for x in np.asarray(w)))

    ell = js.shapes.ellipsoid(sub)
    target = jnp.asarray(np.asarray(js.spectrum(js.shapes.icosphere(sub, radius=0.75), 10)[0]))

    def loss_and_evals(v):
        lam, _ = js.spectrum(ell.replace(vertices=v), 10)
        return jnp.sum(((lam[1:] - target[1:]) / jnp.arange(1, 10)) ** 2), lam

    def loss(v):
        return loss_and_evals(v)[0]

    value_and_grad = jax.jit(jax.value_and_grad(loss_and_evals, has_aux=True))
    (l0, _), g = value_and_grad(ell.vertices)
    d = jnp.asarray(np.random.default_rng(0).standard_normal(ell.vertices.shape))
    h = 1e-6
    fd = (loss(ell.vertices + h * d) - loss(ell.vertices - h * d)) / (2 * h)
    print(f"\n3. Gradient of an eigenvalue-matching loss w.r.t. the {ell.n_vertices} ellipsoid vertices "
          f"(custom VJP, no unrolling):\n   directional derivative {float(jnp.vdot(g, d)):.8e}, central difference "
          f"{float(fd):.8e}")
    v, t0 = ell.vertices, time.perf_counter()
    bar = progress_bar(10, {"auto": "auto", "always": True, "never": False}[args.progress], desc="   gradient steps")
    with bar:
        for _ in range(10):
            t_step = time.perf_counter()
            (value, lam), g = value_and_grad(v)
            v = v - 2e-3 * g / jnp.abs(g).max()  # normalised gradient step
            err = float(js.eigenvalue_error(lam[1:], target[1:]))
            bar.set_postfix_str(f"loss={float(value):.4e}  eig_error={err:.3e}  "
                                f"{(time.perf_counter() - t_step) * 1e3:.0f} ms/step", refresh=False)
            bar.update()
    print(f"   10 normalised gradient steps: loss {float(l0):.5f} -> {float(loss(v)):.5f} "
          f"[{time.perf_counter() - t0:.2f} s]")

    # 4. functional maps between two triangulations of the same surface, landmarks from the known map
    m1, m2, gt = _bumpy_pair(2, 3) if args.quick else _bumpy_pair(3, 4)
    k, k_final, k_descr = (15, 25, 60) if args.quick else (20, 40, 60)
    lm = np.array([[gt[y], y] for y in np.linspace(0, m2.n_vertices - 1, 4).astype(int)])
    t0 = time.perf_counter()
    res = js.match(m1, m2, landmarks=lm, k=k, k_final=k_final, k_descr=k_descr, n_descr=50)
    print(f"\n4. Functional map between two triangulations of one bumpy sphere ({m1.n_vertices} and "
          f"{m2.n_vertices} vertices), WKS + {len(lm)} landmarks, {k} x {k} map, ZoomOut to {k_final} "
          f"[{time.perf_counter() - t0:.2f} s]")
    for name, p2p in (("fitted", res.p2p_fit), ("ZoomOut", res.p2p_21)):
        err = js.geodesic_error(m1, p2p, gt)
        print(f"   {name:8s} mean geodesic error x1000 = {1000 * err:6.2f}, exact matches "
              f"{100 * float(np.mean(np.asarray(p2p) == gt)):5.1f}%")
    print("\nSee README.md for the API; `jaxspectral spectrum --help` and `jaxspectral match --help` for the "
          "commands.")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``jaxspectral`` command (its subcommands ``spectrum``, ``match``, ``demo``).

    Returns
    -------
    argparse.ArgumentParser
        The parser :func:`main` uses; the documentation's CLI reference is generated from it.
    """
    from .shapes import NAMES

    parser = argparse.ArgumentParser(prog="jaxspectral", description="Differentiable spectral geometry in JAX.")
    sub = parser.add_subparsers(dest="command", required=True)
    sp = sub.add_parser("spectrum", help="print the first k Laplace-Beltrami eigenvalues of a mesh or point cloud")
    src = sp.add_mutually_exclusive_group(required=True)
    src.add_argument("mesh", nargs="?", help="mesh file (OFF, OBJ, PLY, STL, ...) or point file (.xyz, .pts, .txt, "
                     "or .ply / .off without faces: the point-cloud Laplacian)")
    src.add_argument("--shape", choices=NAMES, help="built-in shape instead of a file")
    sp.add_argument("--resolution", type=int, default=None, help="resolution of the built-in shape")
    sp.add_argument("-k", type=int, default=10, help="number of eigenvalues (default 10)")
    sp.add_argument("--laplacian", choices=["cotan", "intrinsic_delaunay", "robust", "pointcloud"], default=None,
                    help="meshes: cotangent Laplacian of the faces as given (cotan, the default), of their intrinsic "
                    "Delaunay triangulation (libigl's), or robust: Sharp & Crane's tufted intrinsic Delaunay "
                    "Laplacian (robust_laplacian's, with mollification 1e-5; any mesh, non-manifold included). "
                    "Point clouds: pointcloud (their only one, the default): Sharp & Crane's point-cloud Laplacian")
    sp.add_argument("--point-cloud", action="store_true",
                    help="use the file's vertices as a point cloud (faces ignored); point files are clouds anyway")
    sp.add_argument("--n-neighbors", type=int, default=30, metavar="K",
                    help="point clouds: neighbours of each point's local Delaunay fan (default 30)")
    sp.add_argument("--mass", choices=["lumped", "voronoi", "fem"], default="lumped")
    sp.add_argument("--method", choices=["auto", "dense", "shift_invert", "lobpcg"], default="auto")
    sp.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    sp.add_argument("--out", help="write eigenvalues (.txt) or eigenvalues and eigenvectors (.npz, one row per "
                    "vertex of the file)")
    sp.add_argument("--strict", action="store_true",
                    help="reject duplicate faces, non-manifold edges/vertices and zero-area faces (default: warn "
                    "and compute the spectrum of the faces as given, as libigl does)")
    mt = sub.add_parser(
        "match", help="point-to-point map between two meshes or point clouds with functional maps",
        description="Match shape B to shape A: descriptors, a functional map fit, refinement, and a vertex map "
        "from B to A (line y of --out: the 0-based vertex of A matched to vertex y of B). Either may be a point "
        "file (.xyz, .pts, .txt, .ply / .off without faces) or, with --point-cloud, a mesh file's vertices.")
    mt.add_argument("mesh_a", metavar="A", help="mesh or point file of shape A (the map's target: indices refer to A)")
    mt.add_argument("mesh_b", metavar="B", help="mesh or point file of shape B (one output line per vertex of B)")
    mt.add_argument("--landmarks", metavar="FILE",
                    help="landmark pairs, one per line: 'index_on_A index_on_B' (0-based)")
    mt.add_argument("--n-landmarks", type=int, metavar="N", help="use only the first N landmark pairs")
    mt.add_argument("--out", metavar="FILE", help="write the map p2p_21: one A vertex index per B vertex")
    mt.add_argument("-k", type=int, default=35, help="size of the fitted functional map (default 35)")
    mt.add_argument("--k-final", type=int, default=50, help="ZoomOut's final map size (default 50)")
    mt.add_argument("--refine", choices=["zoomout", "icp", "none"], default="zoomout",
                    help="refinement of the fitted map (default zoomout)")
    mt.add_argument("--descriptor", choices=["wks", "hks"], default="wks", help="spectral descriptor (default wks)")
    mt.add_argument("--n-descr", type=int, default=100, help="descriptor samples (energies or times; default 100)")
    mt.add_argument("--k-descr", type=int, default=128, help="eigenpairs the descriptors use (default 128)")
    mt.add_argument("--oversample", type=float, metavar="X",
                    help="refinement gives B round(X k) basis functions for k of A (default: jaxspectral.match's)")
    mt.add_argument("--gt", metavar="FILE",
                    help="ground-truth map in the --out format: print the geodesic error x1000 of the maps")
    mt.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    mt.add_argument("--strict", action="store_true",
                    help="reject duplicate faces, non-manifold edges/vertices and zero-area faces (default: warn)")
    mt.add_argument("--engine", choices=["auto", "jax", "numpy"], default="auto",
                    help="compiled JAX programs or NumPy/SciPy (no compilation); auto: NumPy on the CPU")
    mt.add_argument("--laplacian", choices=["cotan", "intrinsic_delaunay", "robust", "pointcloud"], default=None,
                    help="the meshes' Laplacian (as for spectrum; default cotan); point clouds always get the "
                    "point-cloud Laplacian")
    mt.add_argument("--point-cloud", choices=["A", "B", "AB"], default=None,
                    help="use the vertices of A, B or both as point clouds (faces ignored)")
    mt.add_argument("--n-neighbors", type=int, default=30, metavar="K",
                    help="point clouds: neighbours of each point's local Delaunay fan (default 30)")
    dm = sub.add_parser("demo", help="run the library's main job on built-in shapes")
    dm.add_argument("--quick", action="store_true", help="smaller shapes")
    dm.add_argument("--progress", choices=["auto", "always", "never"], default="auto",
                    help="progress bar of the gradient steps on stderr (default auto: only on a terminal)")
    from .nn._cli_preprocess import add_parser as add_preprocess_parser

    add_preprocess_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``jaxspectral`` console script.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name; default ``sys.argv[1:]``.

    Returns
    -------
    int
        Exit status: 0 on success, 2 for a user error (bad file, bad option value), reported on stderr.
    """
    args = build_parser().parse_args(argv)
    import jax

    x64 = jax.config.jax_enable_x64  # commands set the precision; restore it for in-process callers (tests)
    try:
        if args.command == "preprocess":
            from .nn._cli_preprocess import run as run_preprocess

            return run_preprocess(args)
        return {"spectrum": _spectrum, "match": _match, "demo": _demo}[args.command](args)
    except Exception as err:  # user-facing: one clear line, no XLA traceback
        from ._errors import MeshError

        if isinstance(err, MeshError | FileNotFoundError | ValueError):
            print(f"jaxspectral: error: {err}", file=sys.stderr)
            return 2
        raise
    finally:
        jax.config.update("jax_enable_x64", x64)


if __name__ == "__main__":
    raise SystemExit(main())
