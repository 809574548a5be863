"""Train GateNet from scratch (or resume an interrupted run).

    python -m experiments.train --data DIR --out checkpoints/NAME [--epochs N --grid RxC
        --lambda-coord 5 --lambda-obj 5 --lambda-noobj 0.5 --lambda-dist 5 --lambda-ori 5
        --seed S --lr 1e-3 --lr-boundaries 5,8 --lr-multipliers 0.1,0.01 --max-minutes M]

Without ``--data`` the cached synthetic dataset (``gatejax.data.cache.default_dataset``)
is used, generated on first use. Starting the same command again after the process died
resumes from ``OUT/latest``. TensorBoard: ``tensorboard --logdir OUT/tb``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gatejax.cli import parse_grid, parse_size


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(",") if v.strip())


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v.strip())


def build_parser() -> argparse.ArgumentParser:
    from gatejax.train import TrainConfig

    d = TrainConfig()
    ap = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: cached synthetic set)")
    ap.add_argument("--out", type=Path, required=True, help="run folder, e.g. checkpoints/NAME")
    ap.add_argument("--epochs", type=int, default=d.epochs, help=f"maximum epochs (default {d.epochs})")
    ap.add_argument("--grid", type=parse_grid, default=d.grid, help="output grid RxC (default 3x4)")
    ap.add_argument("--size", type=parse_size, default=d.image_size, help="network input WxH (default 160x120)")
    ap.add_argument("--batch-size", type=int, default=d.batch_size)
    ap.add_argument("--lr", type=float, default=d.learning_rate, help="base learning rate (authors' code 1e-3, paper 1e-2)")
    ap.add_argument("--lr-boundaries", type=_ints, default=d.lr_boundaries, help="epochs where the multiplier changes (default 5,8)")
    ap.add_argument("--lr-multipliers", type=_floats, default=d.lr_multipliers, help="multipliers from each boundary (default 0.1,0.01)")
    ap.add_argument("--weight-decay", type=float, default=d.weight_decay, help="coupled L2 on kernels and biases (default 2e-4)")
    for name in d.lambdas._fields:
        ap.add_argument(f"--lambda-{name}", type=float, default=getattr(d.lambdas, name))
    ap.add_argument("--flip-prob", type=float, default=d.flip_prob, help="horizontal-flip probability (default 0.5)")
    ap.add_argument("--patience", type=int, default=d.patience, help="early-stopping patience in epochs")
    ap.add_argument("--threshold", type=float, default=d.threshold, help="confidence threshold of validation metrics")
    ap.add_argument("--bn-recalibration", type=int, default=d.bn_recalibration_batches,
                    help="batches that re-estimate BatchNorm statistics each epoch (0: the authors' running averages only)")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--max-minutes", type=float, default=None, help="training-time budget: stop before an epoch that would exceed it")
    ap.add_argument("--samples", type=int, default=None, help="size of the default synthetic set (without --data)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def config_from_args(args) -> "TrainConfig":  # noqa: F821
    from gatejax.loss import LossWeights
    from gatejax.train import TrainConfig

    return TrainConfig(
        grid=args.grid,
        image_size=args.size,
        batch_size=args.batch_size,
        epochs=args.epochs,
        learning_rate=args.lr,
        lr_boundaries=args.lr_boundaries,
        lr_multipliers=args.lr_multipliers,
        weight_decay=args.weight_decay,
        lambdas=LossWeights(**{n: getattr(args, f"lambda_{n}") for n in LossWeights._fields}),
        flip_prob=args.flip_prob,
        seed=args.seed,
        patience=args.patience,
        threshold=args.threshold,
        bn_recalibration_batches=args.bn_recalibration,
    )


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        config = config_from_args(args)
    except ValueError as e:
        ap.error(str(e))
    from experiments import _trainloop

    data = args.data
    if data is None:
        from gatejax.data.cache import DEFAULT_SAMPLES, default_dataset

        data = default_dataset(samples=args.samples or DEFAULT_SAMPLES, size=tuple(args.size), progress=not args.quiet)
    print("config:", json.dumps(config.to_dict()), flush=True)
    print(f"data: {data}  out: {args.out}", flush=True)
    try:
        _trainloop.train_and_evaluate(
            config, data, args.out,
            max_seconds=None if args.max_minutes is None else 60.0 * args.max_minutes,
            progress=not args.quiet,
            log=lambda s: print(s, flush=True),
        )
    except _trainloop.CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
