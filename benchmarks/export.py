"""Inference latency of the exported ONNX graph in onnxruntime against JAX ``jit``, in one run.

    python -m benchmarks.export [--json OUT] [--grid 3x4] [--repeats 300] [--model NAME_OR_PATH] [--unoptimized]

GateNet: four variants at batch 1 and 32: JAX ``jit(model.apply_eval)``, JAX ``jit`` of the
BatchNorm-folded function, onnxruntime (CPU provider, default graph optimisations) on the
plain and on the folded export; a GateNet trained on a filtered input
(``TrainConfig.input_filter``) runs its filter in every variant (inside the ONNX graph, before
the network in JAX). A corner UNet (``--model`` of that family, e.g.
``corners-centres-synth10k``): JAX ``jit(gatejax.detectors.corners.model.apply_eval)`` and onnxruntime
on its export (:mod:`gatejax.detectors.corners.onnx`). Each call starts from a host float32 NHWC
array and ends with the host output array (JAX: ``np.asarray`` of the result, which waits for it).
Calls are interleaved in rounds (every variant runs a few calls per round) so that load from
other processes hits all variants alike. The table shows, per variant, the median and the
minimum over all calls, each with its ratio to plain JAX ``jit`` (< 1: faster than JAX). On
a machine shared with other jobs the median mixes in time the process spent preempted; the
minimum is the closest to the uncontended latency.
"""

from __future__ import annotations

import functools
import json
import os
import statistics
import sys
import time

import jax
import numpy as np

from gatejax.cli import Parser, guard, parse_grid, positive_ints
from gatejax.detectors.gatenet import export as gx
from gatejax.detectors.gatenet import inference, model
from gatejax.detectors.gatenet import onnx_export as ox
from gatejax.detectors.gatenet.train import TrainConfig, network_input
from gatejax.training.machine import describe


def _variants(variables, config, threads, unoptimized):
    grid, f = config.grid, config.input_filter  # a filtered model's filter runs in every variant
    jax_plain = jax.jit(lambda v, x: model.apply_eval(v, network_input(x, f), grid))
    jax_folded = jax.jit(lambda v, x: gx.apply_folded(v, network_input(x, f), grid))
    folded = gx.fold_batchnorm(variables)
    m_plain, m_folded = ox.convert(variables, config), ox.convert(variables, config, fold_bn=True)
    run = lambda m, opt=True: functools.partial(  # noqa: E731
        lambda s, x: s.run([gx.OUTPUT_NAME], {gx.INPUT_NAME: x})[0], ox.session(m, threads=threads, optimize=opt))
    out = {
        "jax": lambda x: np.asarray(jax_plain(variables, x)),
        "jax_folded": lambda x: np.asarray(jax_folded(folded, x)),
        "onnxruntime": run(m_plain),
        "onnxruntime_folded": run(m_folded),
    }
    if unoptimized:  # onnxruntime without its graph optimisations (no Conv+BatchNorm fusion of its own)
        out["onnxruntime_noopt"] = run(m_plain, False)
        out["onnxruntime_folded_noopt"] = run(m_folded, False)
    return out


def _corner_variants(variables, config, threads, unoptimized):
    from gatejax.detectors.corners import model as M
    from gatejax.detectors.corners import onnx as co

    jax_plain = jax.jit(functools.partial(M.apply_eval, arch=config.arch))
    m = co.convert(variables, config)
    run = lambda opt=True: functools.partial(  # noqa: E731
        lambda s, x: s.run(None, {gx.INPUT_NAME: x})[0], ox.session(m, threads=threads, optimize=opt))
    out = {"jax": lambda x: np.asarray(jax_plain(variables, x)), "onnxruntime": run()}
    if unoptimized:
        out["onnxruntime_noopt"] = run(False)
    return out


def measure(variants, x, repeats, per_round=2, warmup=5):
    """Median seconds per call of every variant on input ``x``, interleaved in rounds."""
    outs = {}
    for name, fn in variants.items():
        for _ in range(warmup):
            outs[name] = fn(x)
    ref = outs["jax"]
    diffs = {name: float(np.abs(out - ref).max()) for name, out in outs.items()}
    times = {name: [] for name in variants}
    for _ in range(max(1, repeats // per_round)):
        for name, fn in variants.items():
            for _ in range(per_round):
                t0 = time.perf_counter()
                fn(x)
                times[name].append(time.perf_counter() - t0)
    return {
        name: {"median_ms": 1e3 * statistics.median(t), "min_ms": 1e3 * min(t),
               "p10_ms": 1e3 * float(np.percentile(t, 10)),
               "p90_ms": 1e3 * float(np.percentile(t, 90)), "calls": len(t), "max_abs_diff_vs_jax": diffs[name]}
        for name, t in times.items()
    }


@guard
def main(argv=None) -> int:
    ap = Parser(prog="python -m benchmarks.export", description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=str, default=None, help="write the results here")
    ap.add_argument("--grid", type=parse_grid, default=(3, 4), help="grid RxC (default 3x4; ignored with --checkpoint)")
    ap.add_argument("--model", "--checkpoint", dest="model", default=None, metavar="NAME_OR_PATH",
                    help="export this shipped model or checkpoint, GateNet or corner UNet (default: a GateNet of "
                         "random weights; latency does not depend on the weights' values)")
    ap.add_argument("--batches", type=positive_ints, default=[1, 32], help="batch sizes (default 1,32)")
    ap.add_argument("--repeats", type=int, default=300, help="timed calls per variant and batch at batch 1 "
                    "(scaled down for larger batches, at least 40)")
    ap.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: its own)")
    ap.add_argument("--unoptimized", action="store_true",
                    help="also time onnxruntime with graph optimisations off (the effect of folding there)")
    args = ap.parse_args(argv)
    if args.repeats < 1 or (args.threads is not None and args.threads < 1):
        ap.error("--repeats and --threads must be >= 1")

    corners = None
    if args.model:
        from gatejax.detectors.corners import checkpoint as cck
        from gatejax.detectors.gatenet.checkpoint import CheckpointError, resolve

        path = resolve(args.model)
        try:
            cck.read_meta(path)
        except CheckpointError:  # not a corner checkpoint: GateNet's
            net = inference.load(path)
            variables, config = net.variables, net.config
        else:
            variables, config, _, _ = cck.load(path)
            corners = config
    else:
        config = TrainConfig(grid=args.grid)
        variables = jax.jit(model.init_variables, static_argnums=(1, 2))(
            jax.random.PRNGKey(0), config.grid, config.image_size)
    load_start = list(os.getloadavg())
    make = _corner_variants if corners is not None else _variants
    variants = make(variables, config, args.threads, args.unoptimized)
    w, h = config.image_size
    rng = np.random.default_rng(0)
    results = {}
    for b in args.batches:
        x = rng.uniform(0, 1, (b, h, w, 3)).astype(np.float32)
        repeats = max(40, args.repeats // max(1, b // 4))
        results[str(b)] = measure(variants, x, repeats)
    import onnxruntime as ort

    machine = {**describe(), "load_average_at_start": load_start, "onnxruntime": ort.__version__, "onnxruntime_threads": args.threads or "default",
               "load_average_at_end": list(os.getloadavg())}
    if corners is not None:
        from gatejax.detectors.corners import onnx as co

        what, shape = co.describe(corners.centre_head), {"family": co.FAMILY, "model": args.model}
    else:
        rows, cols = config.grid
        what, shape = f"GateNet {rows}x{cols}", {"grid": [rows, cols], "input_filter": config.input_filter}
        if config.input_filter != "none":
            what += f" after the {config.input_filter} input filter"
    print(f"{what} at {w}x{h}; {machine['cpu']}, {machine['cores']} cores, "
          f"load {machine['load_average_at_end'][0]:.1f}")
    print(f"{'batch':>5} {'variant':>24} {'median ms':>10} {'/ jax':>6} {'min ms':>8} {'/ jax':>6} {'p10':>8} {'p90':>8}")
    for b, res in results.items():
        for name, r in res.items():
            r["ratio_vs_jax"] = r["median_ms"] / res["jax"]["median_ms"]
            r["min_ratio_vs_jax"] = r["min_ms"] / res["jax"]["min_ms"]
            print(f"{b:>5} {name:>24} {r['median_ms']:>10.3f} {r['ratio_vs_jax']:>6.2f} {r['min_ms']:>8.3f} "
                  f"{r['min_ratio_vs_jax']:>6.2f} {r['p10_ms']:>8.3f} {r['p90_ms']:>8.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"benchmark": "export", **shape, "image_size": [w, h],
                       "machine": machine, "results": results}, f, indent=2)
            f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
