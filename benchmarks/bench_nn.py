"""Deep functional maps on cat -> lion: one training iteration in JAX against geomfum's torch model, and the accuracy
of test-time adaptation against the axiomatic ``jaxspectral.match`` (both without landmarks).

Usage::

    python benchmarks/bench_nn.py                  # timing + accuracy (../shared/data/pyfm)
    python benchmarks/bench_nn.py --timing         # one training iteration only
    python benchmarks/bench_nn.py --accuracy --steps 40
    python benchmarks/bench_nn.py --quick          # bumpy spheres, tiny network: keeps the script from rotting

**Timing.** The same model and losses on both sides: DiffusionNet (128 WKS inputs, width 128, 4 blocks, 256
outputs, ULRSSM's gradient features, no dropout) on both shapes with 128 eigenpairs, the regularised map layer
(resolvent mask, gamma 0.5, lambda 100, a 30 x 30 map, both directions), ULRSSM's loss (bijectivity +
orthonormality + coupling to the features' soft map, temperature 0.07, weight 1 each), backward, one Adam step.
JAX: :func:`jaxspectral.nn.train_step` (float32, one compiled program; compile time reported apart from the
steady state). torch: geomfum 1.0.0's ``wrap.diffusionnet.DiffusionNet`` (float32) fed the same operators (dense
eigenvectors, sparse COO gradients), geomfum's ``ForwardFunctionalMap`` (its row loop; geomfum casts the features
to float64 before it, as ``LearnedDescriptor`` does), ``BijectivityLoss``, ``OrthonormalityLoss`` and
``FmapDescriptorsSupervisionLoss`` on ``RobustFMNet``'s soft maps, ``torch.optim.Adam``. geomfum's feature
extractor recomputes the operators inside every forward pass (``_get_operators``); that is left out here: both
sides get precomputed operators, so the ratio compares the iteration itself. Steady state: median of several
iterations, the two interleaved in rounds (``benchmarks/_timing.Suite``) so that load on a shared machine hits
both alike.

**Accuracy.** Test-time adaptation (:func:`jaxspectral.nn.adapt`) from fresh weights on the pair only (no
training set, no landmarks): ``--steps`` Adam steps (lr ``--lr``) of ULRSSM's unsupervised loss, then
:func:`jaxspectral.nn.deep_match` (point map from the layer's map, then ZoomOut 30 -> 50 with mesh 2 oversampled
1.2x), scored by :func:`jaxspectral.geodesic_error` x 1000 against ``lion2cat``, beside ``jaxspectral.match``
without landmarks (and with ``--landmarks`` of them, default 5) on the same unit-area meshes. The accuracy network
is set apart from the timing one (``--inputs``, ``--width``, ``--blocks``, ``--out``; defaults in
``ACCURACY_DEFAULTS``). ``--inputs xyz`` feeds the vertex positions (centred, divided by ``sqrt(area)``, no
rotation augmentation): extrinsic inputs, which break the cat's and lion's left/right symmetry that intrinsic
descriptors (WKS) cannot, *because the two scans are pre-aligned* (same axes; checked: the true matches' coordinates
correlate 0.95 / 1.00 / 0.99 along x / y / z). With xyz inputs the run also scores what the positions give with no
network at all (nearest neighbours between the two vertex sets, then the same ZoomOut), so that the network's part
can be told from the alignment's. ``--k-start`` (default 10) also scores ZoomOut started from the point map projected
on that many functions (``deep_match(..., k_start=...)``) instead of from the layer's 30 x 30 map. ``--quick`` uses
WKS (its second sphere is rotated).

Results: ``benchmarks/results/nn.json`` (``nn_timing.json`` / ``nn_accuracy.json`` for one part, ``nn_quick*.json``
with ``--quick``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _timing import Suite, ms, write_results  # noqa: E402

import jaxspectral as js  # noqa: E402
from jaxspectral._sparse import SparsityPattern  # noqa: E402
from jaxspectral.nn import (  # noqa: E402
    DiffusionNet,
    FmapLayer,
    Sample,
    adapt,
    deep_match,
    diffusion_operators,
    make_optimizer,
    train_step,
    wks_features,
    xyz_features,
)

INPUTS = ("xyz", "xyz+wks", "wks")


def _unit_area(mesh):
    return mesh.replace(vertices=mesh.vertices / jnp.sqrt(mesh.total_area))


def _bumpy(sub: int, seed: int, rot=None):
    rng = np.random.default_rng(seed)
    coef = rng.standard_normal((3, 3))
    s = js.shapes.icosphere(sub)
    p = np.asarray(s.vertices) if rot is None else np.asarray(s.vertices) @ rot.T
    r = 1.0 + 0.25 * np.tanh(p @ coef[0]) * np.sin(2 * p @ coef[1]) + 0.15 * np.cos(3 * p @ coef[2])
    return js.Mesh(p * r[:, None], s.faces), p


def load_pair(quick: bool):
    """(mesh1, mesh2, gt_21): cat -> lion, or (quick) two samplings of one bumpy sphere."""
    if quick:
        rot = np.linalg.qr(np.random.default_rng(1).standard_normal((3, 3)))[0]
        (m1, u1), (m2, u2) = _bumpy(2, 0), _bumpy(3, 0, rot)
        return _unit_area(m1), _unit_area(m2), np.argmax(u2 @ u1.T, axis=1)
    data = ROOT.parent / "shared" / "data" / "pyfm"
    os.environ.setdefault("JAXSPECTRAL_DATA", str(data))
    return _unit_area(js.datasets.cat()), _unit_area(js.datasets.lion()), js.datasets.lion2cat()


def operators(m1, m2, k_eig: int):
    return diffusion_operators(m1, k_eig), diffusion_operators(m2, k_eig)


def input_features(mesh, ops, inputs: str, n_wks: int):
    """The network's inputs: ``"wks"`` (``n_wks`` WKS, intrinsic), ``"xyz"`` (the vertices centred and divided by
    ``sqrt(area)``, no rotation: extrinsic, so they tell left from right only on pre-aligned shapes) or
    ``"xyz+wks"`` (both, concatenated); float32."""
    if inputs not in INPUTS:
        raise ValueError(f"inputs must be one of {INPUTS}; got {inputs!r}")
    parts = []
    if "xyz" in inputs:
        parts.append(xyz_features(jnp.asarray(mesh.vertices, jnp.float32), area=mesh.total_area))
    if "wks" in inputs:
        parts.append(wks_features(ops, n_wks))
    return jnp.concatenate(parts, axis=1).astype(jnp.float32)


def samples(m1, m2, ops, inputs: str, n_wks: int):
    return tuple(Sample(input_features(m, o, inputs, n_wks), o) for m, o in zip((m1, m2), ops, strict=True))


def zoomout_from_p2p(p2p_21, x: Sample, y: Sample, k: int, k_final: int = 50, oversample: float = 1.2):
    """ZoomOut k -> ``k_final`` from a point map, as :func:`jaxspectral.nn.deep_match` refines (mesh 2
    oversampled)."""
    mass2 = js.SymmetricSparse(SparsityPattern.diagonal(y.ops.n_vertices), y.ops.mass, jnp.zeros(0, y.ops.dtype))
    C = js.p2p_to_fmap(jnp.asarray(p2p_21), x.ops.evecs[:, :k], y.ops.evecs[:, :k], mass2)
    return js.zoomout(C, x.ops.evecs, y.ops.evecs, mass2, k_end=k_final, oversample=oversample,
                      nn_dtype=jnp.float32)[1]


# -- timing ------------------------------------------------------------------------------------------------------


def _torch_iteration(x: Sample, y: Sample, width: int, n_blocks: int, out: int, k: int):
    """geomfum's model, layer and losses on the same operators; returns a callable doing one iteration."""
    os.environ["GEOMSTATS_BACKEND"] = "pytorch"
    import torch
    from geomfum.forward_functional_map import ForwardFunctionalMap
    from geomfum.learning.losses import BijectivityLoss, FmapDescriptorsSupervisionLoss, OrthonormalityLoss
    from geomfum.wrap.diffusionnet import DiffusionNet as TorchDiffusionNet

    def ops_t(s: Sample):
        o = s.ops
        n = o.n_vertices

        def sparse(vals):
            idx = torch.as_tensor(np.stack([np.zeros_like(np.asarray(o.grad_rows)), np.asarray(o.grad_rows),
                                            np.asarray(o.grad_cols)]), dtype=torch.long)
            return torch.sparse_coo_tensor(idx, torch.as_tensor(np.array(vals), dtype=torch.float32),
                                           (1, n, n)).coalesce()

        f32 = lambda a: torch.as_tensor(np.array(a), dtype=torch.float32)[None]  # noqa: E731
        return dict(feats=f32(s.inputs), mass=f32(o.mass), evals=f32(o.evals), evecs=f32(o.evecs),
                    gradX=sparse(o.grad_x), gradY=sparse(o.grad_y), frames=f32(o.frames), L=None)

    tx, ty = ops_t(x), ops_t(y)
    # float32 as geomfum's DiffusionnetFeatureExtractor builds it (gsops' torch backend makes float64 the default)
    model = TorchDiffusionNet(x.inputs.shape[1], out, hidden_channels=width, n_block=n_blocks, dropout=False).float()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    fmap_layer = ForwardFunctionalMap(lmbda=100, resolvent_gamma=0.5)
    losses = [BijectivityLoss(), OrthonormalityLoss(), FmapDescriptorsSupervisionLoss()]

    def basis(s: Sample):  # geomfum's TriangleMesh.basis as the layer and RobustFMNet use it (float64, k functions)
        vecs = torch.as_tensor(np.array(s.ops.evecs[:, :k]), dtype=torch.float64)
        pinv = vecs.T * torch.as_tensor(np.array(s.ops.mass), dtype=torch.float64)[None]
        vals = torch.as_tensor(np.array(s.ops.evals[:k]), dtype=torch.float64)
        attrs = {"vals": vals, "vecs": vecs, "pinv": pinv, "project": lambda self, d: (pinv @ d.T).T}
        return type("Basis", (), attrs)()

    bx, by = basis(x), basis(y)
    mx, my = type("Mesh", (), {"basis": bx})(), type("Mesh", (), {"basis": by})()

    def features(t):
        f = model(t["feats"], None, t["feats"], t["frames"], t["mass"], t["L"], t["evals"], t["evecs"], t["gradX"],
                  t["gradY"])
        return f.squeeze(0).double().T  # LearnedDescriptor: (p, n) float64

    def iteration():
        opt.zero_grad()
        da, db = features(tx), features(ty)
        fmap12, fmap21 = fmap_layer(mx, my, da, db)
        da = da / torch.linalg.norm(da, dim=0, keepdim=True)  # RobustFMNet's soft maps, tau 0.07
        db = db / torch.linalg.norm(db, dim=0, keepdim=True)
        P12 = torch.softmax(db.T @ da / 0.07, dim=1)  # (n_b, n_a)
        P21 = torch.softmax(da.T @ db / 0.07, dim=1)
        fmap21_desc = bx.pinv @ (P21 @ by.vecs)
        fmap12_desc = by.pinv @ (P12 @ bx.vecs)
        loss = (losses[0](fmap12, fmap21) + losses[1](fmap12, fmap21)
                + losses[2](fmap12, fmap21, fmap12_desc, fmap21_desc))
        loss.backward()
        opt.step()
        return float(loss)

    return iteration, torch.get_num_threads()


def timing(x: Sample, y: Sample, *, width: int, n_blocks: int, out: int, k: int, rounds: int, repeat: int,
           torch_peer: bool = True) -> dict:
    net = DiffusionNet(x.inputs.shape[1], out, width=width, n_blocks=n_blocks, dropout=False,
                       gradient_features="ulrssm", key=jax.random.PRNGKey(0))
    optimizer = make_optimizer(1e-3)
    layer = FmapLayer.ulrssm(k=k)
    state = {"net": net, "opt": optimizer.init(eqx.filter(net, eqx.is_inexact_array)), "i": 0}

    def jax_iteration():
        state["i"] += 1
        state["net"], state["opt"], loss, _ = train_step(state["net"], state["opt"], x, y,
                                                         jax.random.PRNGKey(state["i"]), optimizer=optimizer,
                                                         layer=layer)
        return loss

    suite = Suite(repeat=repeat, min_time=0.0, rounds=rounds)
    suite.add_jax("jax_train_step", jax_iteration)
    threads = None
    if torch_peer:
        torch_iter, threads = _torch_iteration(x, y, width, n_blocks, out, k)
        suite.add_host("geomfum_torch", torch_iter)
    res = suite.run()
    out_d = {"timings": res, "torch_threads": threads}
    if torch_peer:
        out_d["ratio_jax_over_geomfum"] = res["jax_train_step"]["median_s"] / res["geomfum_torch"]["median_s"]
    return out_d


# -- accuracy ----------------------------------------------------------------------------------------------------


def accuracy(m1, m2, gt, ops, *, inputs: str, n_wks: int, width: int, n_blocks: int, out: int, k: int, steps: int,
             lr: float, seed: int, landmarks: int = 0, k_start: int | None = None) -> dict:
    # js.geodesic_error's metric with the distances from the true matches computed once (heat method on mesh 1)
    uniq, inv = np.unique(gt, return_inverse=True)
    dist = np.asarray(js.geodesic_distances(m1, uniq)) / np.sqrt(float(m1.total_area))

    def geodesic_error(p2p):
        return float(dist[inv, np.asarray(p2p)].mean())

    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    ref = js.match(m1, m2)
    seconds["match"] = time.perf_counter() - t0
    err = {"match_fitted": geodesic_error(ref.p2p_fit), "match_zoomout": geodesic_error(ref.p2p_21)}
    if landmarks:
        lm = js.datasets.cat_lion_landmarks(landmarks)
        ref_lm = js.match(m1, m2, landmarks=lm)
        err.update(match_landmarks_fitted=geodesic_error(ref_lm.p2p_fit),
                   match_landmarks_zoomout=geodesic_error(ref_lm.p2p_21))
    x, y = samples(m1, m2, ops, inputs, n_wks)
    if "xyz" in inputs:  # what the positions give without any network: nearest neighbours, then the same ZoomOut
        t0 = time.perf_counter()
        p2p = js.nearest_neighbors(x.inputs[:, :3], y.inputs[:, :3])
        err["xyz_nn_fitted"] = geodesic_error(p2p)
        err["xyz_nn_zoomout"] = geodesic_error(zoomout_from_p2p(p2p, x, y, k))
        if k_start:
            err[f"xyz_nn_zoomout_from_{k_start}"] = geodesic_error(zoomout_from_p2p(p2p, x, y, k_start))
        seconds["xyz_nn"] = time.perf_counter() - t0
    net = DiffusionNet(x.inputs.shape[1], out, width=width, n_blocks=n_blocks, dropout=False,
                       gradient_features="ulrssm", key=jax.random.PRNGKey(seed))
    layer = FmapLayer.ulrssm(k=k)
    t0 = time.perf_counter()
    adapted, losses = adapt(net, x, y, steps=steps, key=jax.random.PRNGKey(seed + 1), learning_rate=lr, layer=layer)
    seconds["adapt"] = time.perf_counter() - t0
    for name, model in (("fresh", net), ("adapted", adapted)):
        t0 = time.perf_counter()
        res = deep_match(model, x, y, layer=layer, k_final=50)
        seconds[f"deep_match_{name}"] = time.perf_counter() - t0
        err[f"{name}_fitted"] = geodesic_error(res.p2p_fit)
        err[f"{name}_zoomout"] = geodesic_error(res.p2p_21)
        if k_start:
            t0 = time.perf_counter()
            res = deep_match(model, x, y, layer=layer, k_final=50, k_start=k_start)
            seconds[f"deep_match_{name}_from_{k_start}"] = time.perf_counter() - t0
            err[f"{name}_zoomout_from_{k_start}"] = geodesic_error(res.p2p_21)
    return {"errors_x1000": {key: 1000 * val for key, val in err.items()}, "losses": [float(v) for v in losses],
            "seconds": seconds, "steps": steps, "learning_rate": lr, "seed": seed, "inputs": inputs,
            "network": {"width": width, "n_blocks": n_blocks, "out_channels": out, "in_channels": x.inputs.shape[1]},
            "landmarks": landmarks, "k_start": k_start}


#: the accuracy run's defaults on cat -> lion (measured in benchmarks/RESULTS.md); quick: WKS (its pair is rotated)
ACCURACY_DEFAULTS = {"inputs": "xyz", "width": 128, "n_blocks": 4, "out": 256, "steps": 10, "lr": 1e-3, "k_start": 10}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="bumpy spheres and a tiny network")
    ap.add_argument("--timing", action="store_true", help="the training iteration only")
    ap.add_argument("--accuracy", action="store_true", help="the test-time adaptation run only")
    ap.add_argument("--steps", type=int, default=None,
                    help=f"adaptation steps (default {ACCURACY_DEFAULTS['steps']}; quick 5)")
    ap.add_argument("--lr", type=float, default=None,
                    help=f"adaptation learning rate (default {ACCURACY_DEFAULTS['lr']})")
    ap.add_argument("--inputs", choices=INPUTS, default=None,
                    help=f"accuracy run's network inputs (default {ACCURACY_DEFAULTS['inputs']}; quick wks)")
    ap.add_argument("--width", type=int, default=None,
                    help=f"accuracy run's network width (default {ACCURACY_DEFAULTS['width']})")
    ap.add_argument("--blocks", type=int, default=None,
                    help=f"accuracy run's DiffusionNet blocks (default {ACCURACY_DEFAULTS['n_blocks']})")
    ap.add_argument("--out", type=int, default=None,
                    help=f"accuracy run's output features (default {ACCURACY_DEFAULTS['out']})")
    ap.add_argument("--landmarks", type=int, default=None, help="also match with this many landmarks (default 5; "
                    "quick 0)")
    ap.add_argument("--k-start", type=int, default=None,
                    help=f"also ZoomOut from the point map on this many functions (default "
                         f"{ACCURACY_DEFAULTS['k_start']}; quick 6; 0: no)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-torch", action="store_true", help="skip geomfum's torch model")
    ap.add_argument("--results-dir", default=None)
    args = ap.parse_args(argv)
    both = not (args.timing or args.accuracy)
    q = args.quick
    width, n_blocks, out, k, k_eig, n_wks = (16, 2, 32, 12, 64, 32) if q else (128, 4, 256, 30, 128, 128)
    m1, m2, gt = load_pair(q)
    t0 = time.perf_counter()
    ops = operators(m1, m2, k_eig)
    payload: dict = {
        "quick": q, "date": "2026-12-18",
        "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                 text=True).stdout.strip(),
        "setting": {"n_vertices": [m1.n_vertices, m2.n_vertices], "width": width, "n_blocks": n_blocks,
                    "out_channels": out, "map_size": k, "eigenpairs": k_eig, "wks": n_wks, "dtype": "float32"},
        "operators_s": time.perf_counter() - t0,
    }
    print(f"shapes {m1.n_vertices} / {m2.n_vertices} vertices; operators {payload['operators_s']:.1f} s")
    if both or args.timing:
        x, y = samples(m1, m2, ops, "wks", n_wks)
        tim = timing(x, y, width=width, n_blocks=n_blocks, out=out, k=k, rounds=2 if q else 3, repeat=1 if q else 3,
                     torch_peer=not args.no_torch)
        payload["timing"] = tim
        for name, t in tim["timings"].items():
            extra = ""
            if "jax" in name:
                extra = f", first call {t['first_s']:.2f} s (compile {t['compile_s']:.2f} s)"
            print(f"{name}: median {ms(t['median_s'])} ms over {t['repeats']}{extra}")
        if "ratio_jax_over_geomfum" in tim:
            print(f"JAX / geomfum per iteration: {tim['ratio_jax_over_geomfum']:.2f}x (torch threads "
                  f"{tim['torch_threads']})")
    if both or args.accuracy:
        d = ACCURACY_DEFAULTS
        pick = lambda value, full, quick: value if value is not None else (quick if q else full)  # noqa: E731
        steps = pick(args.steps, d["steps"], 5)
        acc = accuracy(m1, m2, gt, ops, inputs=pick(args.inputs, d["inputs"], "wks"), n_wks=n_wks,
                       width=pick(args.width, d["width"], width), n_blocks=pick(args.blocks, d["n_blocks"], n_blocks),
                       out=pick(args.out, d["out"], out), k=k, steps=steps, lr=pick(args.lr, d["lr"], 1e-3),
                       seed=args.seed, landmarks=pick(args.landmarks, 5, 0),
                       k_start=pick(args.k_start, d["k_start"], 6) or None)
        payload["accuracy"] = acc
        e = acc["errors_x1000"]
        print(f"geodesic error x1000: match (no landmarks) fitted {e['match_fitted']:.1f}, ZoomOut "
              f"{e['match_zoomout']:.1f}", end="")
        if "match_landmarks_zoomout" in e:
            print(f"; match ({acc['landmarks']} landmarks) {e['match_landmarks_fitted']:.1f} / "
                  f"{e['match_landmarks_zoomout']:.1f}", end="")
        ks = acc["k_start"]
        if "xyz_nn_zoomout" in e:
            print(f"; xyz nearest neighbours (no network) {e['xyz_nn_fitted']:.1f} / {e['xyz_nn_zoomout']:.1f}"
                  + (f" / from {ks}: {e[f'xyz_nn_zoomout_from_{ks}']:.1f}" if ks else ""), end="")
        net = acc["network"]
        print(f"\n  {acc['inputs']} inputs, width {net['width']}, {net['n_blocks']} blocks, {net['out_channels']} "
              f"outputs: fresh network {e['fresh_fitted']:.1f} / {e['fresh_zoomout']:.1f}; after {steps} adaptation "
              f"steps (lr {acc['learning_rate']:g}) {e['adapted_fitted']:.1f} / {e['adapted_zoomout']:.1f} (loss "
              f"{acc['losses'][0]:.3f} -> {acc['losses'][-1]:.3f}, adaptation {acc['seconds']['adapt']:.1f} s, "
              f"deep_match {acc['seconds']['deep_match_adapted']:.1f} s)")
        if ks:
            print(f"  ZoomOut from the point map on {ks} functions: fresh {e[f'fresh_zoomout_from_{ks}']:.1f}, "
                  f"adapted {e[f'adapted_zoomout_from_{ks}']:.1f}")
    name = "nn" + ("_quick" if q else "") + ("" if both else "_timing" if args.timing else "_accuracy")
    path = write_results(name, payload, args.results_dir)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
