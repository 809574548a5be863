"""Train-step time of the corner UNet on XLA, on oneDNN's convolutions and on oneDNN's fused blocks.

    python -m benchmarks.corner_speed [--json OUT] [--steps 20] [--rounds 3] [--batch 16]
                                      [--only xla,onednn-convs,onednn]

``gatejax.detectors.corners.train.train_step`` as ``experiments.train_corners`` runs it (the default
UNet: depth 3, width 8, stride 2, 121k parameters; 160x120 uint8 images with corner labels
drawn at random; flip, photometric jitter and the heatmap / PAF targets inside the step),
in three variants: ``xla`` (``conv_backend="xla"``), ``onednn-convs`` (``conv_backend="onednn"``
with ``GATEJAX_ONEDNN_FUSED=0``: every 3x3 conv by :func:`gatejax.training.onednn.conv3x3`,
BatchNorm, ReLU and the biases in XLA) and ``onednn`` (the default oneDNN step: every
conv3x3 + BatchNorm + ReLU block by :func:`gatejax.training.onednn.block_train`,
:mod:`gatejax.detectors.corners.fused`); the same math, ``tests/test_corners_fused.py``. Each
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

VARIANTS = ("xla", "onednn-convs", "onednn")
# each variant: (conv_backend, GATEJAX_ONEDNN_FUSED in its worker's environment; None: not read)
SETUP = {"xla": ("xla", None), "onednn-convs": ("onednn", "0"), "onednn": ("onednn", "1")}
IMAGE_SIZE = (160, 120)  # (W, H)
WARMUP = 3


def make_batch(batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random images and up to three gates' corners per image (some hidden, some padding)."""
    rng = np.random.default_rng(seed)
    w, h = IMAGE_SIZE
    corners = np.stack([rng.uniform(0, w - 1, (batch, 3, 4)), rng.uniform(0, h - 1, (batch, 3, 4))], -1)
    return {"images": rng.integers(0, 256, (batch, h, w, 3), dtype=np.uint8),
            "corners_px": corners.astype(np.float32), "corner_visible": rng.random((batch, 3, 4)) < 0.85,
            "mask": rng.random((batch, 3)) < 0.7}


def worker(variant: str, steps: int, batch_size: int) -> dict:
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
    cfg = CT.CornerConfig(train=T.TrainConfig(**{**T.RECIPES["gatejax"], "batch_size": batch_size,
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
    argv = ["--worker", variant, "--steps", str(args.steps), "--batch", str(args.batch)]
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
    p.add_argument("--only", default=",".join(VARIANTS), help=f"comma list of {', '.join(VARIANTS)}")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.steps < 1 or args.rounds < 1 or args.batch < 1:
        p.error("--steps, --rounds and --batch must be >= 1")
    if args.worker:
        print(json.dumps(worker(args.worker, args.steps, args.batch)), flush=True)
        return
    names = _rounds.names(p, args.only, VARIANTS, "variant")
    machine, load_before, load_after, results = _rounds.run(names, args.rounds, lambda n: _spawn(n, args),
                                                            "wall_s", "cpu_s")
    rows = summarise(results, args.batch)
    print(f"\ncorner UNet train step, batch {args.batch}, {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}; medians of "
          f"{args.steps} steps x {args.rounds} rounds")
    print(f"| {'variant':12} | {'step ms':>8} | {'cpu ms':>7} | {'img/s':>6} | {'vs xla':>6} | round medians ms |")
    print(f"|{'-' * 14}|{'-' * 9}:|{'-' * 8}:|{'-' * 7}:|{'-' * 7}:|{'-' * 18}|")
    for n, r in rows.items():
        rounds = ", ".join(f"{v:.0f}" for v in r["round_medians_ms"])
        ratio = r["speedup_vs_xla"]
        ratio = f"{ratio:5.2f}x" if ratio == ratio else "     -"  # NaN: xla not in this run
        print(f"| {n:12} | {r['step_ms']:8.1f} | {r['cpu_ms']:7.1f} | {r['img_per_s']:6.0f} | "
              f"{ratio} | {rounds} |")
    print(f"load average: {load_before[0]:.1f} before, {load_after[0]:.1f} after (1-min; {machine['cores']} cores)")
    _rounds.write_json(args.json, machine, load_before, load_after, args, rows, results)


if __name__ == "__main__":
    main()
