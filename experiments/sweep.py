"""Loss-weight ablations, grid-size and hyper-parameter sweeps of GateNet.

    python -m experiments.sweep                                   # the default sweep
    python -m experiments.sweep --lambda-coord 1,5,10 --grid 2x3,3x4 --seeds 0,1 --epochs 5
    python -m experiments.sweep --learning-rate 1e-3,1e-2 --mode grid --flip-prob 0,0.5
    python -m experiments.sweep --config sweep.yaml               # the same from a file
    python -m experiments.sweep --preset paper --data /path/to/AU-DR

A sweep is a base configuration (``gatejax.train.TrainConfig``: recipe, then single-valued
options) plus lists of values for any of its fields (``--help`` lists them; a flag with
several values varies that field). Modes: ``ablation`` (default) varies one field at a
time around the base; ``grid`` trains the full product. Every configuration is trained
with every seed of ``--seeds``, each by the one training driver (``gatejax.driver``,
the same as ``experiments.train``), and its best checkpoint is scored on the test split
with the same function as ``experiments.evaluate``.

A YAML/JSON ``--config`` file holds sweep keys (``samples``, ``seeds``, ``mode``,
``recipe``, ``data``, ``data_seed``, ``strategy``, ``out``), a ``base`` mapping of
configuration fields and a ``vary`` mapping of fields to value lists, e.g.::

    samples: 3000
    seeds: [0, 1]
    base: {epochs: 5, learning_rate: 0.01}
    vary: {lambda_coord: [1, 5, 20], grid: [2x3, 3x4]}

A preset or a file that has ``vary`` replaces the default sweep's varied fields (flags then
add to or override them one by one). Unknown keys, empty lists and a field both in
``base`` and ``vary`` are errors.

Output under ``--out`` (default ``runs/sweep-<time>``): ``results.csv`` (one row per run),
``results.md`` (mean +- std over seeds per configuration, Table I metrics per scene label),
``plots/*.png`` (each metric against each varied field), ``runs/<run>/`` (the run folders
of ``gatejax.driver``: best/latest checkpoints, TensorBoard with the HParams plugin under
``runs/<run>/tb`` -- ``tensorboard --logdir OUT/runs`` -- and ``result.json``). A rerun
with the same ``--out`` skips finished runs; a run folder trained under other settings or
data stops the sweep with a message naming what differs.

Configurations that share the compiled program (grid, input size, batch size) can be
trained as one stack (``--strategy vmap|map``); ``auto`` picks the fastest measured for
the backend (sequential on CPU, ``benchmarks/README.md``).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from gatejax import cli
from gatejax.sweep import DEFAULTS, PRESETS, build_runs, choose_strategy, load_spec_file, log_hparams, merge, score
from gatejax.sweep_report import write_csv, write_markdown, write_plots


def build_parser() -> cli.Parser:
    from gatejax.train import RECIPES

    ap = cli.Parser(prog="python -m experiments.sweep", description=__doc__.split("\n\n")[0],
                    formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
                    epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--seeds", type=lambda t: [int(v) for v in t.split(",") if v.strip()],
                    help="training seeds, comma-separated (default 0)")
    ap.add_argument("--samples", type=int, help=f"synthetic samples when --data is omitted (default {DEFAULTS['samples']})")
    ap.add_argument("--mode", choices=("ablation", "grid"), help="one field at a time (default) or the full product")
    ap.add_argument("--preset", choices=sorted(PRESETS), help="a named sweep ('paper': paper-sized, 'tiny': seconds)")
    ap.add_argument("--recipe", choices=sorted(RECIPES), help="training recipe of the base configuration")
    ap.add_argument("--config", type=Path, help="YAML or JSON sweep file (see above)")
    ap.add_argument("--data", type=Path, help="AU-DR dataset folder (default: the synthetic set, generated once)")
    ap.add_argument("--data-seed", type=int, help="seed of the synthetic dataset (default 0)")
    ap.add_argument("--out", type=Path, help="output folder (default runs/sweep-<time>); rerun to resume")
    ap.add_argument("--strategy", choices=("auto", "sequential", "vmap", "map"),
                    help="how configurations of one program are trained (default auto)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    cli.add_config_arguments(ap, multi=True)
    return ap


def parse_args(argv=None) -> tuple[Any, dict[str, Any]]:
    """``(args, spec)``: defaults, then the preset, the file, then the flags."""
    ap = build_parser()
    args = ap.parse_args(argv)
    spec = merge({k: v for k, v in DEFAULTS.items()}, {})
    if args.preset:
        spec = merge(spec, PRESETS[args.preset], replace_vary=True)
    if args.config:
        spec = merge(spec, load_spec_file(args.config), replace_vary=True)
    flags = {k: getattr(args, k) for k in ("seeds", "samples", "mode", "recipe", "data", "data_seed", "out", "strategy")
             if getattr(args, k) is not None}
    update: dict[str, Any] = {"base": {}, "vary": {}, **flags}
    for option, values in cli.config_overrides(args).items():
        if option == "seed":  # --seed is --seeds: every configuration is trained with every seed
            if args.seeds is not None:
                raise cli.UsageError("give the training seeds with --seeds or --seed, not both")
            update["seeds"] = values
            continue
        if not values:
            raise cli.UsageError(f"--{option.replace('_', '-')} needs at least one value")
        if len(values) == 1:
            update["base"][option] = values[0]
        else:
            update["vary"][option] = values
    spec = merge(spec, update)
    if int(spec["samples"]) < 10:
        raise cli.UsageError(f"--samples must be >= 10, got {spec['samples']}")
    if not spec["seeds"]:
        raise cli.UsageError("--seeds needs at least one value")
    if spec["mode"] not in ("ablation", "grid"):
        raise cli.UsageError(f"mode must be 'ablation' or 'grid', got {spec['mode']!r}")
    build_runs(spec)  # every configuration is valid before anything is trained
    return args, spec


# ----------------------------------------------------------------------------- main


@cli.guard
def main(argv=None) -> int:
    args, spec = parse_args(argv)
    import jax
    from tqdm import tqdm

    from gatejax import driver
    from gatejax.data import splits
    from gatejax.data.cache import default_dataset
    from gatejax.machine import describe

    t0 = time.perf_counter()
    out = Path(spec["out"] or f"runs/sweep-{time.strftime('%Y%m%d-%H%M%S')}")
    runs = build_runs(spec)
    keys = list(spec["vary"])
    machine = describe()
    strategy = choose_strategy(spec["strategy"], jax.default_backend())
    print(f"sweep: {len(runs)} runs ({len({r['config_name'] for r in runs})} configurations x "
          f"{len(spec['seeds'])} seeds), strategy {strategy} on {machine['backend']} ({machine['cpu']}, "
          f"{machine['cores']} cores, {jax.device_count()} devices)", flush=True)
    image_sizes = {r["config"].image_size for r in runs}
    if spec["data"] is None and len(image_sizes) > 1:
        raise cli.UsageError("the synthetic default data is rendered at one size; vary image_size only with --data")
    data_root = spec["data"] or default_dataset(samples=int(spec["samples"]), seed=int(spec["data_seed"]),
                                                size=next(iter(image_sizes)), progress=not args.quiet)
    datasets = {size: splits.load_data(data_root, size) for size in sorted(image_sizes)}
    for r in runs:
        n = len(datasets[r["config"].image_size].train)
        if r["config"].batch_size > n:
            raise cli.UsageError(f"--batch-size {r['config'].batch_size} is larger than the training split of "
                                 f"{data_root} ({n} samples)")
    out.mkdir(parents=True, exist_ok=True)
    (out / "spec.json").write_text(json.dumps(spec, indent=1, default=str) + "\n")
    first = next(iter(datasets.values()))
    info = {"data": str(data_root), "n_train": len(first.train), "n_val": len(first.val), "n_test": len(first.test),
            "strategy": strategy, "machine": f"{machine['cpu']} ({machine['cores']} cores, {machine['backend']})"}

    groups: dict[Any, list[dict]] = {}
    for r in runs:
        c = r["config"]
        groups.setdefault((c.program, len(c.lr_boundaries)), []).append(r)
    total = sum(r["config"].epochs for r in runs)
    bar = tqdm(total=total, desc="sweep (run-epochs)", unit="ep", disable=args.quiet, dynamic_ncols=True)
    log = tqdm.write if not args.quiet else (lambda s: print(s, flush=True))
    results = []
    try:
        for key, group in groups.items():
            data = datasets[key[0].image_size]
            chunks = [[r] for r in group] if strategy == "sequential" else [group]
            for chunk in chunks:
                dirs = [out / "runs" / r["name"] for r in chunk]
                metas = driver.train([r["config"] for r in chunk], data, dirs, strategy=strategy,
                                     progress=False, log=log)
                for r, d, meta in zip(chunk, dirs, metas):
                    result = score(r, d, data, strategy, meta)
                    (d / "result.json").write_text(json.dumps(result, indent=1) + "\n")
                    if not (d / "tb" / ".hparams").exists():
                        log_hparams(d, r, result)
                        (d / "tb" / ".hparams").write_text("written\n")
                    results.append(result)
                    log(f"  {r['name']}: test {driver.summary_line(result)} ({meta['epoch']} epochs)")
                    bar.update(r["config"].epochs)
    finally:
        bar.close()

    write_csv(out / "results.csv", results, keys)
    text = write_markdown(out / "results.md", results, spec, info, keys)
    plots = write_plots(out / "plots", results, keys)
    print(text)
    print(f"wrote {out}/results.csv, results.md, {len(plots)} plots, runs/<run>/ (checkpoints, TensorBoard "
          f"with HParams: tensorboard --logdir {out}/runs) in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
