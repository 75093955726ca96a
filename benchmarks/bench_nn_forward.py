"""DiffusionNet forward and forward + backward on the CPU: jaxspectral.nn against geomfum's torch DiffusionNet.

Usage::

    python benchmarks/bench_nn_forward.py            # the cat (../shared/data/pyfm/cat-00.off), k = 128
    python benchmarks/bench_nn_forward.py --quick    # a bumpy icosphere(2), width 16: keeps the script from rotting

The same network on both sides: 16 HKS inputs (``compute_hks_autoscale``), width 128, 4 blocks, MLPs [128, 128],
32 outputs, ULRSSM's gradient features (geomfum's form), no dropout (evaluation mode), float32, with the same
precomputed operators (:func:`jaxspectral.nn.diffusion_operators`, 128 eigenpairs; torch gets dense eigenvectors
and sparse COO gradient matrices, as geomfum's own ``_get_operators`` returns them). Timed: the forward pass, and
forward + backward of ``sum(out ** 2)`` with respect to the parameters. JAX: one ``equinox.filter_jit`` program
each, the first call (trace + compile + run) reported apart from the steady state; torch: eager, first call as a
warm-up. Steady state is the median of calls interleaved in rounds (``benchmarks/_timing.Suite``), so load from
other processes on a shared machine hits both alike: compare the ratios of one run. Also checked: the two
forward passes agree (relative max error, copied weights).

"before / after" in one run: ``jax_coo_*`` is the same JAX network on the same operators without their gather
layout (the COO ``segment_sum`` gradients, as operators from an older cache run), ``jax_*`` the default (the
gather layout with its custom VJP, :mod:`jaxspectral.nn._operators`); ``--padded`` adds both on the operators
padded to a 1.2x bucket (``pad_operators`` defaults), as training pads them.

Writes ``benchmarks/results/nn_forward.json`` (``nn_forward_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _timing import Suite, ms, write_results  # noqa: E402

import jaxspectral as js  # noqa: E402
from jaxspectral.nn import DiffusionNet, diffusion_operators, hks_features, pad_operators  # noqa: E402

#: the operators' gather-layout leaves (None: the COO path)
LAYOUT = ("ell_index", "ell_owner", "ell_weight", "ellt_index", "ellt_owner", "ellt_weight")

ROOT = Path(__file__).resolve().parents[1]


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _copy_weights(ref, net: DiffusionNet) -> DiffusionNet:
    """Our network with the torch model's weights (``nn.Linear``'s (out, in) layout is equinox's)."""

    def t(x):
        return jnp.asarray(x.detach().numpy())

    pairs = [(lambda m: m.first_linear.weight, ref.first_linear.weight), (lambda m: m.first_linear.bias,
                                                                          ref.first_linear.bias),
             (lambda m: m.last_linear.weight, ref.last_linear.weight), (lambda m: m.last_linear.bias,
                                                                        ref.last_linear.bias)]
    for i, rb in enumerate(ref.blocks):
        lin = [m for m in rb.mlp if m.__class__.__name__ == "Linear"]
        pairs += [(lambda m, i=i: m.blocks[i].diffusion.diffusion_time, rb.diffusion.diffusion_time),
                  (lambda m, i=i: m.blocks[i].gradient_features.A_re.weight, rb.gradient_features.A_re.weight),
                  (lambda m, i=i: m.blocks[i].gradient_features.A_im.weight, rb.gradient_features.A_im.weight)]
        for j, lj in enumerate(lin):
            pairs += [(lambda m, i=i, j=j: m.blocks[i].mlp.layers[j].weight, lj.weight),
                      (lambda m, i=i, j=j: m.blocks[i].mlp.layers[j].bias, lj.bias)]
    for where, value in pairs:
        net = eqx.tree_at(where, net, t(value))
    return net


def run(quick: bool, threads: int | None, padded: bool = False) -> dict:
    import geomfum.wrap.diffusionnet as gdn
    import torch

    if threads:
        torch.set_num_threads(threads)
    if quick:
        m = js.shapes.icosphere(2)
        rng = np.random.default_rng(0)
        mesh = js.Mesh(np.asarray(m.vertices) * (1 + 0.1 * rng.standard_normal((m.n_vertices, 1))), m.faces)
        k, width, name = 32, 16, "bumpy icosphere(2)"
    else:
        mesh = js.load_mesh(ROOT.parent / "shared" / "data" / "pyfm" / "cat-00.off")
        k, width, name = 128, 128, "cat-00"
    mesh = mesh.replace(vertices=mesh.vertices / jnp.sqrt(mesh.total_area))  # unit area, as the experiments
    ops = diffusion_operators(mesh, k=k, dtype=jnp.float32)
    x = hks_features(ops)
    torch.manual_seed(0)
    ref = gdn.DiffusionNet(16, 32, hidden_channels=width, n_block=4).float().eval()
    with torch.no_grad():
        for b in ref.blocks:
            b.diffusion.diffusion_time.copy_(torch.rand(width) * 0.05)
    net = _copy_weights(ref, DiffusionNet(16, 32, width=width, gradient_features="ulrssm", dropout=False,
                                          dtype=jnp.float32, key=jax.random.key(0)))
    n = ops.n_vertices
    idx = torch.tensor(np.stack([np.asarray(ops.grad_rows), np.asarray(ops.grad_cols)]), dtype=torch.int64)
    gX = torch.sparse_coo_tensor(idx, torch.tensor(np.asarray(ops.grad_x)), (n, n),
                                 check_invariants=False).coalesce()[None]
    gY = torch.sparse_coo_tensor(idx, torch.tensor(np.asarray(ops.grad_y)), (n, n),
                                 check_invariants=False).coalesce()[None]
    frames, mass, evals, evecs = (torch.tensor(np.asarray(a))[None] for a in (ops.frames, ops.mass, ops.evals,
                                                                                ops.evecs))
    xt = torch.tensor(np.asarray(x))[None]

    def torch_forward():
        with torch.no_grad():
            return ref(xt, None, xt, frames, mass, None, evals, evecs, gX, gY)

    def torch_backward():
        ref.zero_grad(set_to_none=True)
        out = ref(xt, None, xt, frames, mass, None, evals, evecs, gX, gY)
        (out**2).sum().backward()
        return out

    jax_forward = eqx.filter_jit(lambda net, x, ops: net(x, ops, inference=True))
    jax_backward = eqx.filter_jit(eqx.filter_value_and_grad(
        lambda net, x, ops: jnp.sum(net(x, ops, inference=True) ** 2)))
    ops_coo = dataclasses.replace(ops, **dict.fromkeys(LAYOUT))
    suite = Suite(repeat=3, min_time=1.0 if quick else 6.0, rounds=3)
    suite.add_jax("jax_forward", jax_forward, net, x, ops)
    suite.add_jax("jax_coo_forward", jax_forward, net, x, ops_coo)
    suite.add_host("torch_forward", torch_forward)
    suite.add_jax("jax_forward_backward", jax_backward, net, x, ops)
    suite.add_jax("jax_coo_forward_backward", jax_backward, net, x, ops_coo)
    suite.add_host("torch_forward_backward", torch_backward)
    if padded:
        n_pad = -(-6 * n // 5)
        ops_pad = pad_operators(ops, n_pad)
        x_pad = jnp.pad(x, ((0, n_pad - n), (0, 0)))
        suite.add_jax("jax_padded_forward_backward", jax_backward, net, x_pad, ops_pad)
        suite.add_jax("jax_coo_padded_forward_backward", jax_backward, net, x_pad,
                      dataclasses.replace(ops_pad, **dict.fromkeys(LAYOUT)))
    timings = suite.run()
    out_coo = np.asarray(jax_forward(net, x, ops_coo))
    layout_err = float(np.abs(np.asarray(jax_forward(net, x, ops)) - out_coo).max() / np.abs(out_coo).max())
    out_ref = torch_forward()[0].numpy()
    err = float(np.abs(np.asarray(jax_forward(net, x, ops)) - out_ref).max() / np.abs(out_ref).max())
    ratios = {"torch_over_jax_forward": timings["torch_forward"]["median_s"] / timings["jax_forward"]["median_s"],
              "torch_over_jax_forward_backward": timings["torch_forward_backward"]["median_s"]
              / timings["jax_forward_backward"]["median_s"],
              "coo_over_layout_forward": timings["jax_coo_forward"]["median_s"] / timings["jax_forward"]["median_s"],
              "coo_over_layout_forward_backward": timings["jax_coo_forward_backward"]["median_s"]
              / timings["jax_forward_backward"]["median_s"]}
    if padded:
        ratios["coo_over_layout_padded_forward_backward"] = (timings["jax_coo_padded_forward_backward"]["median_s"]
                                                             / timings["jax_padded_forward_backward"]["median_s"])
    return {"shape": name, "n_vertices": n, "k": k, "width": width, "n_blocks": 4, "forward_rel_err": err,
            "layout_vs_coo_forward_rel_err": layout_err,
            "torch_threads": torch.get_num_threads(), "timings": timings, "ratios": ratios}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small mesh and network (smoke test)")
    parser.add_argument("--torch-threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--padded", action="store_true", help="also time forward + backward on padded operators")
    parser.add_argument("--results-dir", default=None)
    args = parser.parse_args(argv)
    res = run(args.quick, args.torch_threads, args.padded)
    res["commit"] = _commit()
    path = write_results("nn_forward_quick" if args.quick else "nn_forward", {"quick": args.quick, "results": [res]},
                         args.results_dir)
    t = res["timings"]
    print(f"{res['shape']}: n = {res['n_vertices']}, k = {res['k']}, width {res['width']}, 4 blocks, float32 "
          f"(commit {res['commit']}); forward rel. error JAX vs geomfum {res['forward_rel_err']:.1e}, gather layout "
          f"vs COO {res['layout_vs_coo_forward_rel_err']:.1e}")
    print(f"{'':24s}{'JAX first (ms)':>16s}{'JAX steady':>12s}{'JAX COO':>10s}{'torch steady':>14s}"
          f"{'torch / JAX':>13s}{'COO / JAX':>11s}")
    for key, label in (("forward", "forward"), ("forward_backward", "forward + backward")):
        j, c, tt = t[f"jax_{key}"], t[f"jax_coo_{key}"], t[f"torch_{key}"]
        print(f"{label:24s}{ms(j['first_s']):>16s}{ms(j['median_s']):>12s}{ms(c['median_s']):>10s}"
              f"{ms(tt['median_s']):>14s}{tt['median_s'] / j['median_s']:>12.2f}x"
              f"{c['median_s'] / j['median_s']:>10.2f}x")
    if "jax_padded_forward_backward" in t:
        j, c = t["jax_padded_forward_backward"], t["jax_coo_padded_forward_backward"]
        print(f"{'padded fwd + bwd':24s}{ms(j['first_s']):>16s}{ms(j['median_s']):>12s}{ms(c['median_s']):>10s}"
              f"{'':>14s}{'':>13s}{c['median_s'] / j['median_s']:>10.2f}x")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
