"""Train GateNet or a Table I baseline from scratch (or resume an interrupted run).

    python -m experiments.train --data DIR --out checkpoints/NAME [--recipe gatejax|authors|paper]
        [--arch gatenet|adrnet-mod|bb-mod|morales-mod|darknet-mod] [--input-filter none|pencil|sobel|canny]
        [--config FILE.yaml]
        [--epochs N --grid RxC --lambda-coord 5 ... --learning-rate 1e-2 --seed S ...] [--max-minutes M]

``--arch`` picks the network (``gatejax.detectors.baselines``: GateNet by default, or a family
of the paper's Table I with GateNet's output layer), trained by the same recipe, loss and
driver; it is recorded in the run's ``config.json`` and checkpoints, from which
``experiments.evaluate``, ``predict`` and ``export_onnx`` load it. GateNet's fast paths
(``--kernels fastconv``, the oneDNN ``--conv-backend``) do not apply to the baselines.
``--input-filter`` trains any of them on PencilNet's filtered image (``gatejax.detectors.input_filters``:
after the photometric jitter, before the network; the first convolution takes the filter's
channels), also recorded, so the detectors filter as training did (``export_onnx`` refuses it).

Every field of ``gatejax.detectors.gatenet.config.TrainConfig`` has a flag (``--help`` lists
them); unset flags take the ``--config`` file's value (a YAML or JSON mapping of those fields,
``lambdas`` as a mapping or ``lambda_<name>`` keys, an optional ``recipe``; a run's own
``config.json`` is one), then the recipe's, then the default. Without ``--data`` the cached synthetic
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
    from gatejax.detectors.gatenet.config import DEFAULT_RECIPE, RECIPES

    ap = cli.Parser(prog="python -m experiments.train", description=__doc__.split("\n\n")[0],
                    epilog=__doc__.split("\n\n", 2)[2])
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: cached synthetic set)")
    ap.add_argument("--out", type=Path, required=True, help="run folder, e.g. checkpoints/NAME")
    ap.add_argument("--recipe", choices=sorted(RECIPES), default=None,
                    help=f"named training recipe, gatejax.detectors.gatenet.config.RECIPES (default: the --config "
                         f"file's, else {DEFAULT_RECIPE})")
    ap.add_argument("--config", type=Path, default=None, metavar="FILE",
                    help="YAML or JSON file of TrainConfig fields (a run's config.json is one); flags override it")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="training-time budget: stop before an epoch that would exceed it (the weights then "
                         "depend on the machine's speed; prefer --epochs)")
    ap.add_argument("--samples", type=int, default=None, help="size of the default synthetic set (without --data)")
    cli.add_progress_argument(ap)
    cli.add_config_arguments(ap)
    return ap


def config_from_args(args):
    """The TrainConfig of parsed arguments: the recipe, then the ``--config`` file, then the flags set."""
    from gatejax.detectors.gatenet.config import DEFAULT_RECIPE, RECIPES

    options = cli.read_config_file(args.config, cli.gatenet_kinds()) if args.config is not None else {}
    recipe = args.recipe or options.pop("recipe", None) or DEFAULT_RECIPE
    options.pop("recipe", None)
    return cli.make_config(**{**RECIPES[recipe], **options, **cli.config_overrides(args)})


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
    from gatejax.data import splits
    from gatejax.detectors.gatenet import driver

    data_root = args.data
    if data_root is None:
        from gatejax.data.cache import DEFAULT_SAMPLES, default_dataset

        data_root = default_dataset(samples=args.samples or DEFAULT_SAMPLES, size=tuple(config.image_size),
                                    progress=not args.no_progress)
    data = splits.load_data(data_root, config.image_size)
    if len(data.train) < config.batch_size:
        raise cli.UsageError(f"--batch-size {config.batch_size} is larger than the training split of "
                             f"{data_root} ({len(data.train)} samples)")
    print("config:", json.dumps(config.to_dict()), flush=True)
    print(f"data: {data_root} ({len(data.train)} train / {len(data.val)} val / {len(data.test)} test)  "
          f"out: {args.out}", flush=True)
    driver.train([config], data, [args.out],
                 max_seconds=None if args.max_minutes is None else 60.0 * args.max_minutes,
                 progress=not args.no_progress, log=lambda s: print(s, flush=True))
    return 0


if __name__ == "__main__":
    from gatejax.training.machine import keep_heap

    keep_heap()  # before JAX starts: XLA's per-step buffers come back from the heap (gatejax.training.machine)
    sys.exit(main())
