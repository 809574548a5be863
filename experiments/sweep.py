"""Loss-weight ablations, grid-size and hyper-parameter sweeps of GateNet or the corner detector.

    python -m experiments.sweep                                   # the default sweep
    python -m experiments.sweep --lambda-coord 1,5,10 --grid 2x3,3x4 --seeds 0,1 --epochs 5
    python -m experiments.sweep --learning-rate 1e-3,1e-2 --mode grid --flip-prob 0,0.5
    python -m experiments.sweep --config sweep.yaml               # the same from a file
    python -m experiments.sweep --preset paper --data /path/to/AU-DR
    python -m experiments.sweep --arch gatenet,bb-mod,darknet-mod --seeds 0,1 --epochs 5
    python -m experiments.sweep --family corners --data DIR --steps 200 --sigma-px 1.5,2,3 --depth 2,3

A sweep is a base configuration (``gatejax.detectors.gatenet.train.TrainConfig``: recipe, then single-valued
options) plus lists of values for any of its fields (``--help`` lists them; a flag with
several values varies that field). Modes: ``ablation`` (default) varies one field at a
time around the base; ``grid`` trains the full product. Every configuration is trained
with every seed of ``--seeds``, each by the one training driver (``gatejax.detectors.gatenet.driver``,
the same as ``experiments.train``), and its best checkpoint is scored on the test split
with the same function as ``experiments.evaluate``.

``--family corners`` sweeps the corner detector instead (``gatejax.detectors.corners``, what
``experiments.train_corners`` trains): any field of ``gatejax.detectors.corners.train.CornerConfig``
(``--depth``, ``--width``, ``--stride``, ``--sigma-px``, ``--loss-peak`` ...), the
TrainConfig fields that apply to it (``--learning-rate``, ``--batch-size`` ... ; the
corner group of ``--help`` lists them) and the run's ``--steps`` and ``--eval-images``,
on the recipe of ``experiments.train_corners`` (``gatejax``) unless ``--recipe``. Runs are step-limited and trained one at a
time by ``gatejax.detectors.corners.driver`` (resumed after an interruption), validated at the end and
scored on the whole test split from their final checkpoint: corner error (px, mean and
median of the corners matched within 3 px), corner and gate precision / recall. Its default
sweep: ``sigma_px`` 1.5 / 2 / 3 and ``loss_peak`` 1 / 10, 200 steps of batch 16, 2 seeds;
``--preset tiny`` is a smoke test. A field of the other model (``--grid`` or the lambdas
with corners, ``--depth`` without) is an error naming it.

A YAML/JSON ``--config`` file holds sweep keys (``samples``, ``seeds``, ``mode``,
``recipe``, ``data``, ``data_seed``, ``strategy``, ``out``, ``model`` (also spelled
``family``): ``gatenet`` by default, or ``corners``), a ``base`` mapping of configuration fields and a ``vary``
mapping of fields to value lists, e.g.::

    samples: 3000
    seeds: [0, 1]
    base: {epochs: 5, learning_rate: 0.01}
    vary: {lambda_coord: [1, 5, 20], grid: [2x3, 3x4]}

or ``model: corners``, ``base: {steps: 200, depth: 2}``, ``vary: {sigma_px: [1.5, 3]}``.
A preset or a file that has ``vary`` replaces the default sweep's varied fields (flags then
add to or override them one by one). Unknown keys, empty lists and a field both in
``base`` and ``vary`` are errors.

Output under ``--out`` (default ``runs/sweep-<time>``): ``results.csv`` (one row per run),
``results.md`` (mean +- std over seeds per configuration, Table I metrics per scene label;
the differences from the base configuration, marked where beyond the seed spread),
``plots/*.png`` (each metric against each varied field), ``runs/<run>/`` (the run folders
of ``gatejax.detectors.gatenet.driver``: best/latest checkpoints, TensorBoard with the HParams plugin under
``runs/<run>/tb`` -- ``tensorboard --logdir OUT/runs`` -- and ``result.json``; corner
runs: the folder of ``gatejax.detectors.corners.driver``, its ``results.json`` with the test
metrics, and ``result.json``, no TensorBoard). A rerun
with the same ``--out`` skips finished runs; a run folder trained under other settings or
data stops the sweep with a message naming what differs.

``--arch`` is a model axis like any field: the Table I families of ``gatejax.detectors.baselines``
(``adrnet-mod``, ``bb-mod``, ``morales-mod``, ``darknet-mod``) beside ``gatenet``, each trained by
the same driver and recipe and scored by the same test split; runs of different archs are
different compiled programs, so they never share a stack. ``--input-filter none,pencil,sobel``
(PencilNet's filters before the network, ``gatejax.detectors.input_filters``) is one too, for
any arch.

Configurations that share the compiled program (arch, input filter, grid, input size, batch size) can be
trained as one stack (``--strategy vmap|map``); ``auto`` picks the fastest measured for
the backend (sequential on CPU, ``benchmarks/README.md``). Corner runs are sequential.

``--engine ray`` trains each run as a Ray task (``gatejax.training.ray_engine``): on the
cluster of ``--address auto|HOST:PORT``, or on one it starts here, each task reserving
``--ray-cpus`` / ``--ray-gpus``; the run folders, ``results.csv``/``.md`` and plots are the
local engine's. The sweep folder and the data must be on a file system every node mounts at
the same path; a task lost with its node is run again (``--ray-retries``) and resumes from
its last checkpoint. ``--search optuna --trials N`` searches ranges instead of a grid
(``--lambda-coord 0.5:50:log --learning-rate 1e-3:3e-2:log``, any numeric field;
``gatejax.training.search``): Optuna's TPE sampler, the median pruner on each epoch's
validation ``--objective``, the study in ``OUT/search.db`` (a rerun with more ``--trials``
goes on), ``search.md`` listing the trials and the best configuration; on either engine.
docs/guide/ray.md has both.

Before it trains, a GateNet sweep times its train step, a validation, a checkpoint write and
a test scoring on its data (``gatejax.sweep_time``; the programs compiled then are the ones
the runs reuse) and prints its estimated training time; ``--estimate`` prints that and stops.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from gatejax import cli
from gatejax.sweep_report import write_csv, write_markdown, write_plots
from gatejax.training.search import DEFAULT_OBJECTIVE, OBJECTIVES
from gatejax.training.sweep import (DEFAULTS, GATENET, build_runs, choose_strategy, load_spec_file, merge, model_of,
                                    models)


def build_parser() -> cli.Parser:
    from gatejax.detectors.corners import sweep as corner_sweep
    from gatejax.detectors.corners.train import TRAIN_FIELDS, CornerConfig, corner_fields
    from gatejax.detectors.gatenet.train import RECIPES

    ap = cli.Parser(prog="python -m experiments.sweep", description=__doc__.split("\n\n")[0],
                    formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
                    epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--family", dest="model", choices=sorted(models()),
                    help="what to train: gatenet (default) or corners (the corner detector, gatejax.detectors.corners)")
    cli.add_alias(ap, "--model", dest="model")
    ap.add_argument("--seeds", type=lambda t: [int(v) for v in t.split(",") if v.strip()],
                    help="training seeds, comma-separated (default 0,1)")
    ap.add_argument("--samples", type=int,
                    help=f"synthetic samples when --data is omitted (default {DEFAULTS['samples']})")
    ap.add_argument("--mode", choices=("ablation", "grid"), help="one field at a time (default) or the full product")
    ap.add_argument("--preset", choices=sorted({p for m in models().values() for p in m.presets}),
                    help="a named sweep ('paper': paper-sized, 'tiny': seconds; corners: 'tiny', about a minute)")
    ap.add_argument("--recipe", choices=sorted(RECIPES), help="training recipe of the base configuration")
    ap.add_argument("--config", type=Path, help="YAML or JSON sweep file (see above)")
    ap.add_argument("--data", type=Path, help="AU-DR dataset folder (default: the synthetic set, generated once)")
    ap.add_argument("--data-seed", type=int, help="seed of the synthetic dataset (default 0)")
    ap.add_argument("--out", type=Path, help="output folder (default runs/sweep-<time>); rerun to resume")
    ap.add_argument("--strategy", choices=("auto", "sequential", "vmap", "map"),
                    help="how configurations of one program are trained (default auto)")
    ap.add_argument("--estimate", action="store_true",
                    help="print the estimated training time (the train step timed on this machine) and stop")
    ap.add_argument("--engine", choices=("local", "ray"), default="local",
                    help="local: this process (default); ray: each run a Ray task (docs/guide/ray.md)")
    ap.add_argument("--address", help="--engine ray: the cluster to join, auto or HOST:PORT (default: start one here)")
    ap.add_argument("--ray-cpus", type=float, default=1.0, help="--engine ray: CPUs each task reserves (default 1)")
    ap.add_argument("--ray-gpus", type=float, default=0.0, help="--engine ray: GPUs each task reserves (default 0)")
    ap.add_argument("--ray-retries", type=int, default=3,
                    help="--engine ray: how often a task lost with its worker or node runs again (default 3)")
    ap.add_argument("--search", choices=("optuna",),
                    help="search ranges (--FIELD LOW:HIGH or LOW:HIGH:log, any numeric field) with Optuna's TPE "
                         "sampler and median pruner instead of a grid or ablation (docs/guide/ray.md)")
    ap.add_argument("--trials", type=int, default=20, help="--search: trials in the study, in all (default 20)")
    ap.add_argument("--objective", choices=sorted(OBJECTIVES), default=DEFAULT_OBJECTIVE,
                    help=f"--search: the validation metric optimised (default {DEFAULT_OBJECTIVE})")
    cli.add_progress_argument(ap)
    cli.add_config_arguments(ap, multi=True)
    group = ap.add_argument_group(
        "corner detector (--family corners: gatejax.detectors.corners.train.CornerConfig and the run's plan; of the training "
        "configuration flags above only these apply: " + ", ".join(f"--{f.replace('_', '-')}" for f in TRAIN_FIELDS)
        + ")")
    kinds = corner_sweep.options()
    shown = {**{k: getattr(CornerConfig(), k) for k in corner_fields()}, "eval_images": 200,
             "steps": f"{corner_sweep.DEFAULTS['base']['steps']} in the default corner sweep"}
    for name, default in shown.items():
        group.add_argument(f"--{name.replace('_', '-')}", dest=name, metavar="V1,V2", help=f"(default {default})",
                           type=cli.list_parser(cli.scalar_parser(name, kinds[name])))
    return ap


def parse_args(argv=None) -> tuple[Any, dict[str, Any]]:
    """``(args, spec)``: the model's defaults, then the preset, the file, then the flags."""
    from gatejax.training import search

    ap = build_parser()
    argv, ranges = search.split_ranges(list(sys.argv[1:] if argv is None else argv),
                                       {o: k for m in models().values() for o, k in m.kinds().items()})
    args = ap.parse_args(argv)
    args.ranges = ranges
    name = args.model or (load_spec_file(args.config).get("model") if args.config else None)
    model = model_of({"model": name} if name else {})
    spec = merge({k: v for k, v in model.defaults.items()}, {})
    if args.preset:
        if args.preset not in model.presets:
            raise cli.UsageError(f"--preset {args.preset} is not a preset of model {model.name} (its presets: "
                                 f"{', '.join(sorted(model.presets))})")
        spec = merge(spec, model.presets[args.preset], replace_vary=True)
    if args.config:
        spec = merge(spec, load_spec_file(args.config, model.name), replace_vary=True)
    flags = {k: getattr(args, k) for k in ("seeds", "samples", "mode", "recipe", "data", "data_seed", "out", "strategy",
                                           "model")
             if getattr(args, k) is not None}
    update: dict[str, Any] = {"base": {}, "vary": {}, **flags}
    options = {o: getattr(args, o) for m in models().values() for o in m.kinds()
               if getattr(args, o, None) is not None}
    for option, values in options.items():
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
    if args.search:
        _search_spec(args, model, update)
    elif ranges:
        flag = next(iter(ranges.values()))
        raise cli.UsageError(f"--{flag.option.replace('_', '-')} {flag.text()} is a range: ranges are searched "
                             "with --search optuna")
    spec = merge(spec, update)
    if args.search:
        spec["vary"] = {}  # the ranges vary; the lists of the default sweep, a preset or a file are not used
    if int(spec["samples"]) < 10:
        raise cli.UsageError(f"--samples must be >= 10, got {spec['samples']}")
    if not spec["seeds"]:
        raise cli.UsageError("--seeds needs at least one value")
    if spec["mode"] not in ("ablation", "grid"):
        raise cli.UsageError(f"mode must be 'ablation' or 'grid', got {spec['mode']!r}")
    if model is not GATENET:  # one run at a time
        if spec.get("strategy", "auto") not in ("auto", "sequential"):
            raise cli.UsageError(f"strategy {spec['strategy']} does not apply to the {model.title} (its runs are "
                                 "trained one at a time)")
        spec["strategy"] = "sequential"
    if args.engine == "ray" and spec.get("strategy", "auto") not in ("auto", "sequential"):
        raise cli.UsageError(f"--strategy {spec['strategy']} stacks runs in one process; with --engine ray each run "
                             "is a task (use auto or sequential)")
    if args.engine == "local" and (args.address or args.ray_cpus != 1.0 or args.ray_gpus != 0.0):
        raise cli.UsageError("--address, --ray-cpus and --ray-gpus apply to --engine ray")
    if args.ray_cpus < 0 or args.ray_gpus < 0 or args.ray_cpus + args.ray_gpus == 0 or args.ray_retries < 0:
        raise cli.UsageError("--ray-cpus and --ray-gpus must be >= 0 (not both 0), --ray-retries >= 0")
    build_runs(spec)  # every configuration is valid before anything is trained
    for r in ranges.values():  # ... and both ends of every range
        for end in (r.low, r.high):
            build_runs({**spec, "base": {**spec["base"], r.option: end}})
    return args, spec


def _search_spec(args, model, update: dict[str, Any]) -> None:
    """Check a search's flags; its ranges replace the base values of their fields."""
    if model is not GATENET:
        raise cli.UsageError(f"--search applies to GateNet (the {model.title} validates once, at the end of its "
                             "steps: there is nothing per epoch to prune on)")
    if not args.ranges:
        raise cli.UsageError("--search needs at least one range, e.g. --lambda-coord 0.5:50:log")
    if update["vary"]:
        option = next(iter(update["vary"]))
        raise cli.UsageError(f"--{option.replace('_', '-')} has a list of values: a search takes ranges "
                             "(LOW:HIGH or LOW:HIGH:log) and single values")
    if args.trials < 1:
        raise cli.UsageError(f"--trials must be >= 1, got {args.trials}")
    for option in args.ranges:
        if option in update["base"]:
            raise cli.UsageError(f"--{option.replace('_', '-')} is given a value and a range; give one")


# ----------------------------------------------------------------------------- main


@cli.guard
def main(argv=None) -> int:
    args, spec = parse_args(argv)
    import jax
    from tqdm import tqdm

    from gatejax.data import splits
    from gatejax.data.cache import default_dataset
    from gatejax.training import ray_engine, search
    from gatejax.training.machine import describe

    t0 = time.perf_counter()
    model = model_of(spec)
    out = Path(spec["out"] or f"runs/sweep-{time.strftime('%Y%m%d-%H%M%S')}")
    if args.search:  # the base configuration per trial, for the checks and the estimate below
        runs = [search.trial_run(spec, {}, k) for k in range(args.trials)]
        keys = list(args.ranges)
    else:
        runs = build_runs(spec)
        keys = list(spec["vary"])
    machine = describe()
    strategy = "sequential" if args.engine == "ray" else choose_strategy(spec["strategy"], jax.default_backend())
    engine = "" if args.engine == "local" else f", engine ray ({args.address or 'a cluster started here'})"
    what = (f"search: {args.trials} trials over {', '.join(f'{k} {r.text()}' for k, r in args.ranges.items())} "
            f"({args.objective} on the validation split)" if args.search else
            f"sweep: {len(runs)} runs ({len({r['config_name'] for r in runs})} configurations x "
            f"{len(spec['seeds'])} seeds)")
    print(f"{what}, strategy {strategy} on {machine['backend']} ({machine['cpu']}, {machine['cores']} cores, "
          f"{jax.device_count()} devices){engine}", flush=True)
    image_sizes = {r["config"].image_size for r in runs}
    if spec["data"] is None and len(image_sizes) > 1:
        raise cli.UsageError("the synthetic default data is rendered at one size; vary image_size only with --data")
    data_root = spec["data"] or default_dataset(samples=int(spec["samples"]), seed=int(spec["data_seed"]),
                                                size=next(iter(image_sizes)), progress=not args.no_progress)
    datasets = {size: splits.load_data(data_root, size) for size in sorted(image_sizes)}
    for r in runs:
        n = len(datasets[r["config"].image_size].train)
        if r["config"].batch_size > n:
            raise cli.UsageError(f"--batch-size {r['config'].batch_size} is larger than the training split of "
                                 f"{data_root} ({n} samples)")
    if model is GATENET and (args.estimate or not args.search):  # a search's length is the pruner's: on request
        from gatejax.sweep_time import sweep_estimate  # the train step timed here and now, at this machine's load

        line = sweep_estimate(runs, datasets, out, strategy)
        print(line + (f" (a search: at most, {args.trials} trials of the base configuration)" if args.search else ""),
              flush=True)
    if args.estimate:
        if model is not GATENET:
            print(f"estimate: none for the {model.title} (only GateNet's train step is timed)")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    saved = {**spec, "search": search.identity(spec, args.ranges, args.objective)} if args.search else spec
    (out / ray_engine.SPEC).write_text(json.dumps(saved, indent=1, default=str) + "\n")
    first = next(iter(datasets.values()))
    info = {"data": str(data_root), "n_train": len(first.train), "n_val": len(first.val), "n_test": len(first.test),
            "strategy": strategy, "machine": f"{machine['cpu']} ({machine['cores']} cores, {machine['backend']})"}

    options = ray_engine.RayOptions(args.address, args.ray_cpus, args.ray_gpus, args.ray_retries)
    disconnect = ray_engine.connect(options) if args.engine == "ray" else (lambda: None)
    desc, unit = ("search (trials)", "trial") if args.search else model.unit
    bar = tqdm(total=len(runs) if args.search else sum(model.length(r["config"]) for r in runs), desc=desc,
               unit=unit, disable=args.no_progress, dynamic_ncols=True)
    log = tqdm.write if not args.no_progress else (lambda s: print(s, flush=True))
    done = (lambda r: bar.update(1)) if args.search else (lambda r: bar.update(model.length(r["config"])))
    try:
        if args.search:
            trials = search.run(model, spec, args.ranges, args.trials, args.objective, datasets, data_root, out, log,
                                done, options if args.engine == "ray" else None)
        elif args.engine == "ray":
            results, tasks = ray_engine.train_runs(model, runs, data_root, out, options, log, done)
            (out / ray_engine.TASKS).write_text(json.dumps(tasks, indent=1) + "\n")
        else:
            results = model.train(runs, datasets, out, strategy, log, done)
    finally:
        bar.close()
        disconnect()

    if args.search:
        results = search.results_of(trials, out)
        write_csv(out / "results.csv", results, keys, model)
        text = search.report(trials, results, args.ranges, args.objective, spec["base"])
        (out / "search.md").write_text(text)
        print(text)
        print(f"wrote {out}/search.md, results.csv (the complete trials' test metrics), search.db (the Optuna "
              f"study), runs/trial-NNN/ in {time.perf_counter() - t0:.0f} s")
        return 0
    write_csv(out / "results.csv", results, keys, model)
    text = write_markdown(out / "results.md", results, spec, info, keys)
    plots = write_plots(out / "plots", results, keys, model)
    print(text)
    files = f"TensorBoard with HParams: tensorboard --logdir {out}/runs" if model is GATENET else "results.json"
    print(f"wrote {out}/results.csv, results.md, {len(plots)} plots, runs/<run>/ (checkpoints, {files}) in "
          f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    from gatejax.training.machine import keep_heap

    keep_heap()  # before JAX starts: XLA's per-step buffers come back from the heap (gatejax.training.machine)
    sys.exit(main())
