"""Train GateNet from scratch (or resume an interrupted run).

    python -m experiments.train --data DIR --out checkpoints/NAME [--recipe gatejax|authors|paper]
        [--epochs N --grid RxC --lambda-coord 5 ... --lr 1e-2 --seed S ...] [--max-minutes M]

Every field of ``gatejax.train.TrainConfig`` has a flag (``--help`` lists them); unset
flags take the recipe's value, then the default. Without ``--data`` the cached synthetic
dataset (``gatejax.data.cache.default_dataset``) is used, rendered on first use. Starting
the same command again after the process died resumes from ``OUT/latest``; a different
config or dataset in an existing ``--out`` is an error. TensorBoard: ``tensorboard --logdir OUT/tb``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from gatejax import cli


def build_parser() -> cli.Parser:
    from gatejax.train import DEFAULT_RECIPE, RECIPES

    ap = cli.Parser(prog="python -m experiments.train", description=__doc__.split("\n\n")[0],
                    epilog=__doc__.split("\n\n", 2)[2])
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: cached synthetic set)")
    ap.add_argument("--out", type=Path, required=True, help="run folder, e.g. checkpoints/NAME")
    ap.add_argument("--recipe", choices=sorted(RECIPES), default=DEFAULT_RECIPE,
                    help=f"named training recipe, gatejax.train.RECIPES (default {DEFAULT_RECIPE})")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="training-time budget: stop before an epoch that would exceed it (the weights then "
                         "depend on the machine's speed; prefer --epochs)")
    ap.add_argument("--samples", type=int, default=None, help="size of the default synthetic set (without --data)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    cli.add_config_arguments(ap)
    return ap


def config_from_args(args):
    """The TrainConfig of parsed arguments: recipe, then the flags set."""
    from gatejax.train import RECIPES

    return cli.make_config(**{**RECIPES[args.recipe], **cli.config_overrides(args)})


@cli.guard
def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    config = config_from_args(args)
    if args.max_minutes is not None and not args.max_minutes > 0:
        raise cli.UsageError(f"--max-minutes must be positive, got {args.max_minutes}")
    if args.samples is not None and args.data is not None:
        raise cli.UsageError("--samples sizes the default synthetic set; it cannot be used with --data")
    if args.samples is not None and args.samples < 10:
        raise cli.UsageError(f"--samples must be >= 10, got {args.samples}")
    from gatejax import driver
    from gatejax.data import splits

    data_root = args.data
    if data_root is None:
        from gatejax.data.cache import DEFAULT_SAMPLES, default_dataset

        data_root = default_dataset(samples=args.samples or DEFAULT_SAMPLES, size=tuple(config.image_size),
                                    progress=not args.quiet)
    data = splits.load_data(data_root, config.image_size)
    if len(data.train) < config.batch_size:
        raise cli.UsageError(f"--batch-size {config.batch_size} is larger than the training split of "
                             f"{data_root} ({len(data.train)} samples)")
    print("config:", json.dumps(config.to_dict()), flush=True)
    print(f"data: {data_root} ({len(data.train)} train / {len(data.val)} val / {len(data.test)} test)  "
          f"out: {args.out}", flush=True)
    driver.train([config], data, [args.out],
                 max_seconds=None if args.max_minutes is None else 60.0 * args.max_minutes,
                 progress=not args.quiet, log=lambda s: print(s, flush=True))
    return 0


if __name__ == "__main__":
    from gatejax.machine import keep_heap

    keep_heap()  # before JAX starts: XLA's per-step buffers come back from the heap (gatejax.machine)
    sys.exit(main())
