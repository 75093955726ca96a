"""The ``jaxspectral`` command line: ``spectrum`` (eigenvalues of a mesh file or built-in shape) and ``demo``."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence


def _setup(dtype: str) -> None:
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


def _load(args):
    import jaxspectral as js

    if args.mesh is not None:
        return js.load_mesh(args.mesh, dtype=args.dtype), args.mesh
    mesh = js.shapes.by_name(args.shape, args.resolution, dtype=args.dtype)
    return mesh, f"shapes.{args.shape}" + (f"({args.resolution})" if args.resolution is not None else "()")


def _spectrum(args) -> int:
    import numpy as np

    import jaxspectral as js

    _setup(args.dtype)
    mesh, name = _load(args)
    t0 = time.perf_counter()
    evals, evecs, info = js.spectrum(mesh, args.k, mass=args.mass, method=args.method, return_info=True)
    evals = np.asarray(evals)
    dt = time.perf_counter() - t0
    print(f"# {name}: {mesh.n_vertices} vertices, {mesh.n_faces} faces, area {float(mesh.total_area):.6g}")
    print(f"# first {args.k} eigenvalues of C phi = lambda M phi (mass={args.mass}, method={args.method}, "
          f"{args.dtype}), max relative residual {float(np.max(np.asarray(info.residuals))):.2e}, {dt:.2f} s")
    for i, lam in enumerate(evals):
        print(f"{i:4d}  {lam:.12g}")
    if args.out:
        if args.out.endswith(".npz"):
            np.savez(args.out, evals=evals, evecs=np.asarray(evecs))
        else:
            np.savetxt(args.out, evals)
        print(f"# wrote {args.out}")
    return 0


def _demo(args) -> int:
    _setup("float64")
    import jax
    import jax.numpy as jnp
    import numpy as np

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

    def loss(v):
        lam, _ = js.spectrum(ell.replace(vertices=v), 10)
        return jnp.sum(((lam[1:] - target[1:]) / jnp.arange(1, 10)) ** 2)

    value_and_grad = jax.jit(jax.value_and_grad(loss))
    l0, g = value_and_grad(ell.vertices)
    d = jnp.asarray(np.random.default_rng(0).standard_normal(ell.vertices.shape))
    h = 1e-6
    fd = (loss(ell.vertices + h * d) - loss(ell.vertices - h * d)) / (2 * h)
    print(f"\n3. Gradient of an eigenvalue-matching loss w.r.t. the {ell.n_vertices} ellipsoid vertices "
          f"(custom VJP, no unrolling):\n   directional derivative {float(jnp.vdot(g, d)):.8e}, central difference "
          f"{float(fd):.8e}")
    v, t0 = ell.vertices, time.perf_counter()
    for _ in range(10):
        _, g = value_and_grad(v)
        v = v - 2e-3 * g / jnp.abs(g).max()  # normalised gradient step
    print(f"   10 normalised gradient steps: loss {float(l0):.5f} -> {float(loss(v)):.5f} "
          f"[{time.perf_counter() - t0:.2f} s]")
    print("\nSee README.md for the API; `jaxspectral spectrum --help` for the spectrum command.")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``jaxspectral`` console script."""
    from .shapes import NAMES

    parser = argparse.ArgumentParser(prog="jaxspectral", description="Differentiable spectral geometry in JAX.")
    sub = parser.add_subparsers(dest="command", required=True)
    sp = sub.add_parser("spectrum", help="print the first k Laplace-Beltrami eigenvalues of a mesh")
    src = sp.add_mutually_exclusive_group(required=True)
    src.add_argument("mesh", nargs="?", help="mesh file (OFF, OBJ, PLY, STL, ...)")
    src.add_argument("--shape", choices=NAMES, help="built-in shape instead of a file")
    sp.add_argument("--resolution", type=int, default=None, help="resolution of the built-in shape")
    sp.add_argument("-k", type=int, default=10, help="number of eigenvalues (default 10)")
    sp.add_argument("--mass", choices=["lumped", "voronoi", "fem"], default="lumped")
    sp.add_argument("--method", choices=["auto", "dense", "shift_invert", "lobpcg"], default="auto")
    sp.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    sp.add_argument("--out", help="write eigenvalues (.txt) or eigenvalues and eigenvectors (.npz)")
    dm = sub.add_parser("demo", help="run the library's main job on built-in shapes")
    dm.add_argument("--quick", action="store_true", help="smaller shapes")
    args = parser.parse_args(argv)
    try:
        return _spectrum(args) if args.command == "spectrum" else _demo(args)
    except Exception as err:  # user-facing: one clear line, no XLA traceback
        from ._errors import MeshError

        if isinstance(err, MeshError | FileNotFoundError | ValueError):
            print(f"jaxspectral: error: {err}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    raise SystemExit(main())
