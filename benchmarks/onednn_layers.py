"""Where the oneDNN train step's time goes: each GateNet conv layer by oneDNN and by XLA.

    python -m benchmarks.onednn_layers [--batch 32] [--repeats 21] [--json OUT]

For the six 3x3 'SAME' convolutions of GateNet at the 160x120 input, times (jitted, median
of ``--repeats`` calls after 3 warm-up calls, ``block_until_ready``) the forward pass plus
its backward pass (input gradient, except for layer 0 whose input is the image, and weight
gradient, as the train step needs them) with ``gatejax.onednn.conv3x3`` (custom calls) and
with ``lax.conv_general_dilated`` (XLA), then the whole ``gatejax.train.train_step`` with
``kernels=fastconv`` on each backend. The difference between the step and the sum of its
convolutions is the time of everything else (BatchNorm, ReLU, pooling and their gradients,
the head, the loss, Adam). Needs the oneDNN backend (``pip install -e '.[onednn-cpu]'`` or
``GATEJAX_ONEDNN_ROOT``); timed figures need an idle machine (the load is printed).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

# GateNet's convs at the 160x120 input: (H, W, Cin, Cout)
LAYERS = [(120, 160, 3, 16), (60, 80, 16, 32), (30, 40, 32, 16), (15, 20, 16, 16), (7, 10, 16, 16), (3, 5, 16, 16)]


def _median_ms(fn, args, repeats: int) -> float:
    import jax

    for _ in range(3):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.onednn_layers", description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--json", default=None, help="write the numbers here")
    args = ap.parse_args(argv)
    if args.batch < 1 or args.repeats < 1:
        print("error: --batch and --repeats must be >= 1", file=sys.stderr)
        return 2

    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax import lax

    from gatejax import machine, onednn
    from gatejax import train as T

    ok, reason = onednn.availability()
    if not ok:
        print(f"error: the oneDNN backend is unavailable: {reason}", file=sys.stderr)
        return 2
    load0 = os.getloadavg()[0]
    print(f"machine: {machine.cpu_model()}, jax {jax.__version__}, {reason}; load {load0:.2f}")

    def xla(x, w):
        return lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))

    def fwd_bwd(conv, first: bool):
        def f(x, w, g):
            y, vjp = jax.vjp(conv, x, w)
            dx, dw = vjp(g)
            return (y, dw) if first else (y, dx, dw)  # layer 0: XLA drops the image's gradient in training
        return jax.jit(f)

    rng = np.random.default_rng(0)
    rows = []
    for i, (h, w, ci, co) in enumerate(LAYERS):
        x = jnp.asarray(rng.standard_normal((args.batch, h, w, ci)), jnp.float32)
        k = jnp.asarray(rng.standard_normal((3, 3, ci, co)) * 0.1, jnp.float32)
        g = jnp.asarray(rng.standard_normal((args.batch, h, w, co)), jnp.float32)
        row = {"layer": i, "shape": f"{h}x{w} {ci}->{co}"}
        for name, conv in (("onednn", onednn.conv3x3), ("xla", xla)):
            row[name + "_ms"] = _median_ms(fwd_bwd(conv, i == 0), (x, k, g), args.repeats)
        rows.append(row)
        print(f"  conv{i} {row['shape']:>16}: oneDNN {row['onednn_ms']:7.2f} ms  XLA {row['xla_ms']:7.2f} ms")

    steps = {}
    for backend in ("onednn", "xla"):
        config = T.TrainConfig(kernels="fastconv", conv_backend=backend, batch_size=args.batch)
        state = T.create_train_state(jax.random.PRNGKey(0), config, 100)
        w_, h_ = config.image_size
        g_max = 4
        batch = {"images": jnp.asarray(rng.integers(0, 256, (args.batch, h_, w_, 3)), jnp.uint8),
                 "center_px": jnp.asarray(rng.uniform(0, 120, (args.batch, g_max, 2)), jnp.float32),
                 "distance_m": jnp.asarray(rng.uniform(1, 10, (args.batch, g_max)), jnp.float32),
                 "yaw_rad": jnp.asarray(rng.uniform(-1, 1, (args.batch, g_max)), jnp.float32),
                 "mask": jnp.asarray(rng.random((args.batch, g_max)) < 0.5)}
        holder = {"state": state}

        def step(_):
            holder["state"], metrics = T.train_step(holder["state"], batch)
            return metrics

        steps[backend] = _median_ms(step, (None,), args.repeats)
    convs = {b: sum(r[b + "_ms"] for r in rows) for b in ("onednn", "xla")}
    load1 = os.getloadavg()[0]
    print()
    print("| layer | shape | oneDNN fwd+bwd ms | XLA fwd+bwd ms | XLA / oneDNN |")
    print("|---|---|---:|---:|---:|")
    for r in rows:
        print(f"| conv{r['layer']} | {r['shape']} | {r['onednn_ms']:.2f} | {r['xla_ms']:.2f} | {r['xla_ms'] / r['onednn_ms']:.1f} |")
    print(f"| all six | | {convs['onednn']:.1f} | {convs['xla']:.1f} | {convs['xla'] / convs['onednn']:.1f} |")
    print(f"| train step (fastconv) | batch {args.batch} | {steps['onednn']:.1f} | {steps['xla']:.1f} | "
          f"{steps['xla'] / steps['onednn']:.2f} |")
    for b in ("onednn", "xla"):
        rest = steps[b] - convs[b]
        print(f"{b}: convolutions {convs[b]:.1f} ms of the {steps[b]:.1f} ms step ({100 * convs[b] / steps[b]:.0f} %), "
              f"the rest {rest:.1f} ms")
    print(f"load average: {load0:.2f} before, {load1:.2f} after (1-min; 2 cores)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine.describe(), "backend": reason, "batch": args.batch, "layers": rows,
                       "convs_ms": convs, "step_ms": steps, "load": [load0, load1]}, f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
