"""Train-step time of the corner UNet on XLA, on oneDNN's convolutions and on oneDNN's fused blocks.

    python -m benchmarks.corner_speed [--json OUT] [--steps 20] [--rounds 3] [--batch 16]
                                      [--only xla,onednn-convs,onednn,onednn-edge-pad]
                                      [--depth 3] [--centre-head 0]

``gatejax.detectors.corners.train.train_step`` as ``experiments.train_corners`` runs it (the default
UNet: depth 3, width 8, stride 2, 121k parameters, or ``--depth`` / ``--centre-head`` as the
shipped ``corners-centres-d4-synth10k``; 160x120 uint8 images with corner and centre labels
drawn at random; flip, photometric jitter and the heatmap / PAF targets inside the step),
in three variants: ``xla`` (``conv_backend="xla"``), ``onednn-convs`` (``conv_backend="onednn"``
with ``GATEJAX_ONEDNN_FUSED=0``: every 3x3 conv by :func:`gatejax.training.onednn.conv3x3`,
BatchNorm, ReLU and the biases in XLA) and ``onednn`` (the default oneDNN step: every
conv3x3 + BatchNorm + ReLU block by :func:`gatejax.training.onednn.block_train`,
:mod:`gatejax.detectors.corners.fused`); the same math, ``tests/test_corners_fused.py``.
A fourth, ``onednn-edge-pad``, is ``onednn`` with the decoder's upsampling as it was first
written (:func:`edge_pad_upsample`, ``jnp.pad(mode="edge")``: the same values, a costlier
transpose): the baseline of that change, in the same run. Each
variant runs in its own subprocess with the training scripts' malloc setting
(``gatejax.training.machine.HEAP_ENV``) and its ``GATEJAX_ONEDNN_FUSED``; the rounds interleave
them so load from elsewhere hits all alike. Per worker: 3 warm-up steps (compilation
included), then ``--steps`` timed steps; medians over steps and rounds, wall and process CPU
time; the ratio is to ``xla`` in the same run. The oneDNN variants are skipped with the
reason when the backend cannot be built.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from benchmarks import _rounds
from gatejax.training.machine import HEAP_ENV

VARIANTS = ("xla", "onednn-convs", "onednn", "onednn-edge-pad")
DEFAULT = ("xla", "onednn-convs", "onednn")
# each variant: (conv_backend, GATEJAX_ONEDNN_FUSED in its worker's environment; None: not read)
SETUP = {"xla": ("xla", None), "onednn-convs": ("onednn", "0"), "onednn": ("onednn", "1"),
         "onednn-edge-pad": ("onednn", "1")}
IMAGE_SIZE = (160, 120)  # (W, H)
WARMUP = 3


def make_batch(batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random images and up to three gates' corners per image (some hidden, some padding)."""
    rng = np.random.default_rng(seed)
    w, h = IMAGE_SIZE
    corners = np.stack([rng.uniform(0, w - 1, (batch, 3, 4)), rng.uniform(0, h - 1, (batch, 3, 4))], -1)
    return {"images": rng.integers(0, 256, (batch, h, w, 3), dtype=np.uint8),
            "corners_px": corners.astype(np.float32), "corner_visible": rng.random((batch, 3, 4)) < 0.85,
            "mask": rng.random((batch, 3)) < 0.7,
            "center_px": corners.mean(2).astype(np.float32),
            "distance_m": rng.uniform(1.0, 10.0, (batch, 3)).astype(np.float32),
            "yaw_rad": rng.uniform(-1.5, 1.5, (batch, 3)).astype(np.float32)}


def edge_pad_upsample(x, shape):
    """The decoder's nearest 2x upsampling as first written: repeat, crop, then ``jnp.pad(mode="edge")``,
    which concatenates on every axis even at zero width (the baseline of ``onednn-edge-pad``)."""
    import jax.numpy as jnp

    x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)[:, : shape[0], : shape[1]]
    return jnp.pad(x, ((0, 0), (0, shape[0] - x.shape[1]), (0, shape[1] - x.shape[2]), (0, 0)), mode="edge")


def worker(variant: str, steps: int, batch_size: int, depth: int = 3, centre_head: int = 0) -> dict:
    import warnings

    import jax

    from gatejax.detectors.corners import train as CT
    from gatejax.detectors.gatenet import train as T
    from gatejax.training.onednn import UnavailableWarning

    conv_backend, fused = SETUP[variant]
    if conv_backend == "onednn":
        from gatejax.training import onednn

        ok, reason = onednn.availability()
        if not ok:
            raise SystemExit(f"oneDNN backend unavailable: {reason}")
        if onednn.fused_blocks() != (fused == "1"):  # the switch is read when the step is traced
            raise SystemExit(f"{variant} needs GATEJAX_ONEDNN_FUSED={fused} in its environment")
    if variant == "onednn-edge-pad":
        from gatejax.detectors.corners import model as M

        M._upsample_to = edge_pad_upsample  # read when the step is traced (fused.apply_train calls it)
    cfg = CT.CornerConfig(depth=depth, centre_head=centre_head,
                          train=T.TrainConfig(**{**T.RECIPES["gatejax"], "batch_size": batch_size,
                                                 "conv_backend": conv_backend}))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnavailableWarning)  # an unavailable backend must not be timed as XLA
        state = CT.create_state(jax.random.PRNGKey(0), cfg, steps_per_epoch=375)
        batch = jax.device_put(make_batch(batch_size))
        for _ in range(WARMUP):
            state, m = CT.train_step(state, batch)
        jax.block_until_ready(m)
        walls, cpus = [], []
        for _ in range(steps):
            t, c = time.perf_counter(), time.process_time()
            state, m = CT.train_step(state, batch)
            jax.block_until_ready(m)
            walls.append(time.perf_counter() - t)
            cpus.append(time.process_time() - c)
    return {"variant": variant, "wall_s": walls, "cpu_s": cpus, "loss": float(m["loss"])}


def _spawn(variant: str, args) -> dict | None:
    argv = ["--worker", variant, "--steps", str(args.steps), "--batch", str(args.batch), "--depth", str(args.depth),
            "--centre-head", str(args.centre_head)]
    fused = SETUP[variant][1]
    env = {**HEAP_ENV, **({} if fused is None else {"GATEJAX_ONEDNN_FUSED": fused})}
    return _rounds.spawn_json("benchmarks.corner_speed", argv, env, variant)


def summarise(results: dict[str, list[dict]], batch: int) -> dict[str, dict]:
    rows = {}
    for name, runs in results.items():
        if not runs:
            continue
        wall = float(np.median(np.concatenate([r["wall_s"] for r in runs])))
        cpu = float(np.median(np.concatenate([r["cpu_s"] for r in runs])))
        rows[name] = {"step_ms": 1e3 * wall, "cpu_ms": 1e3 * cpu, "img_per_s": batch / wall,
                      "round_medians_ms": [1e3 * float(np.median(r["wall_s"])) for r in runs]}
    base = rows.get("xla")
    for row in rows.values():
        row["speedup_vs_xla"] = base["step_ms"] / row["step_ms"] if base else float("nan")
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", help="write the numbers to this file")
    p.add_argument("--steps", type=int, default=20, help="timed steps per worker (default 20)")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    p.add_argument("--batch", type=int, default=16, help="batch size (default 16, as the corner runs)")
    p.add_argument("--only", default=",".join(DEFAULT),
                   help=f"comma list of {', '.join(VARIANTS)} (default {','.join(DEFAULT)})")
    p.add_argument("--depth", type=int, default=3, help="UNet depth (default 3; the shipped d4 model: 4)")
    p.add_argument("--centre-head", type=int, choices=(0, 1), default=0, help="with the centre head (default 0)")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.steps < 1 or args.rounds < 1 or args.batch < 1 or args.depth < 1:
        p.error("--steps, --rounds, --batch and --depth must be >= 1")
    if args.worker:
        print(json.dumps(worker(args.worker, args.steps, args.batch, args.depth, args.centre_head)), flush=True)
        return
    names = _rounds.names(p, args.only, VARIANTS, "variant")
    machine, load_before, load_after, results = _rounds.run(names, args.rounds, lambda n: _spawn(n, args),
                                                            "wall_s", "cpu_s")
    rows = summarise(results, args.batch)
    print(f"\ncorner UNet (depth {args.depth}, centre head {args.centre_head}) train step, batch {args.batch}, "
          f"{IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}; medians of "
          f"{args.steps} steps x {args.rounds} rounds")
    print(f"| {'variant':15} | {'step ms':>8} | {'cpu ms':>7} | {'img/s':>6} | {'vs xla':>6} | round medians ms |")
    print(f"|{'-' * 17}|{'-' * 9}:|{'-' * 8}:|{'-' * 7}:|{'-' * 7}:|{'-' * 18}|")
    for n, r in rows.items():
        rounds = ", ".join(f"{v:.0f}" for v in r["round_medians_ms"])
        ratio = r["speedup_vs_xla"]
        ratio = f"{ratio:5.2f}x" if ratio == ratio else "     -"  # NaN: xla not in this run
        print(f"| {n:15} | {r['step_ms']:8.1f} | {r['cpu_ms']:7.1f} | {r['img_per_s']:6.0f} | "
              f"{ratio} | {rounds} |")
    print(f"load average: {load_before[0]:.1f} before, {load_after[0]:.1f} after (1-min; {machine['cores']} cores)")
    _rounds.write_json(args.json, machine, load_before, load_after, args, rows, results)


if __name__ == "__main__":
    main()
