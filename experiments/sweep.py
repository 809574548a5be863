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

Unknown keys, empty lists and a field both in ``base`` and ``vary`` are errors.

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

import csv
import itertools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from gatejax import cli

METRIC_KEYS = ("e_c", "e_d", "e_theta", "precision", "recall", "false_negative_pct")
SWEEP_KEYS = ("samples", "seeds", "mode", "recipe", "data", "data_seed", "strategy", "out")

# The default sweep: small enough for 10 minutes on 2 CPU cores, wide enough to show trends.
DEFAULTS: dict[str, Any] = {
    "samples": 1500, "seeds": [0], "mode": "ablation", "recipe": "authors", "data": None, "data_seed": 0,
    "strategy": "auto", "out": None,
    "base": {"epochs": 3, "patience": 3},
    "vary": {"lambda_coord": [1.0, 5.0, 20.0], "lambda_dist": [1.0, 5.0, 20.0], "lambda_ori": [1.0, 5.0, 20.0],
             "grid": [(2, 3), (3, 4), (6, 8)]},
}
PRESETS: dict[str, dict[str, Any]] = {
    # the paper's scale: AU-DR-sized data, up to 300 epochs with early stopping, 3 seeds
    "paper": {"samples": 30000, "seeds": [0, 1, 2], "base": {"epochs": 300, "patience": 10},
              "vary": {"lambda_coord": [1.0, 2.5, 5.0, 10.0, 20.0], "lambda_dist": [1.0, 2.5, 5.0, 10.0, 20.0],
                       "lambda_ori": [1.0, 2.5, 5.0, 10.0, 20.0], "grid": [(2, 3), (3, 4), (6, 8), (9, 12)]}},
    # a smoke test: seconds, not minutes
    "tiny": {"samples": 240, "base": {"epochs": 1, "patience": 1},
             "vary": {"lambda_coord": [1.0, 5.0], "grid": [(3, 4)]}},
}


# ----------------------------------------------------------------------------- spec


def _short(option: str) -> str:
    return option[len("lambda_"):] if option.startswith("lambda_") else option


def _fmt(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return "x".join(map(str, value)) if len(value) == 2 and all(isinstance(v, int) for v in value) \
            else ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _coerce(option: str, value: Any, where: str) -> Any:
    """A value of a flat config option from YAML/JSON (strings parsed as on the command line)."""
    try:
        if option in ("grid", "image_size"):
            return cli.parse_value(option, value) if isinstance(value, str) else tuple(int(v) for v in value)
        kind = "float" if option.startswith("lambda_") else cli.field_kinds()[option]
        if kind in ("ints", "floats"):
            if isinstance(value, str):
                return cli.parse_value(option, value)
            return tuple((int if kind == "ints" else float)(v) for v in value)
        if kind == "int" and isinstance(value, float) and not value.is_integer():
            raise ValueError(f"{value} is not an integer")
        if kind == "int" and isinstance(value, bool):
            raise ValueError(f"{value} is not an integer")
        return {"int": int, "float": float, "str": str}[kind](value)
    except Exception as e:  # noqa: BLE001 - any bad value becomes one message
        raise cli.UsageError(f"{where}: bad value {value!r} for {option}: {e}") from None


def load_spec_file(path: Path) -> dict[str, Any]:
    """A sweep spec from a YAML or JSON file (see the module docstring); errors name file and key."""
    import yaml

    if not path.exists():
        raise cli.UsageError(f"sweep file {path} does not exist")
    text = path.read_text()
    try:
        doc = yaml.safe_load(text) if path.suffix.lower() in (".yaml", ".yml") else json.loads(text)
    except (yaml.YAMLError, json.JSONDecodeError) as e:
        raise cli.UsageError(f"{path}: not valid {'YAML' if path.suffix.lower() in ('.yaml', '.yml') else 'JSON'}: "
                             f"{' '.join(str(e).split())}") from None
    if not isinstance(doc, dict):
        raise cli.UsageError(f"{path}: expected a mapping of sweep keys, base and vary")
    options = cli.flag_names()
    spec: dict[str, Any] = {"base": {}, "vary": {}}
    for key, value in doc.items():
        key = str(key).replace("-", "_")
        if key in SWEEP_KEYS:
            spec[key] = value
        elif key in ("base", "vary"):
            if not isinstance(value, dict):
                raise cli.UsageError(f"{path}: {key} must be a mapping of configuration fields")
            for k, v in value.items():
                k = str(k).replace("-", "_")
                if k not in options:
                    raise cli.UsageError(f"{path}: unknown configuration field {k!r} in {key}")
                if key == "vary":
                    if not isinstance(v, list) or not v:
                        raise cli.UsageError(f"{path}: vary.{k} must be a non-empty list of values")
                    spec["vary"][k] = [_coerce(k, x, f"{path}: vary.{k}") for x in v]
                else:
                    spec["base"][k] = _coerce(k, v, f"{path}: base.{k}")
        elif key in options:  # a field at the top level: a list varies it, a value sets the base
            if isinstance(value, list) and not (key in ("grid", "image_size", "lr_boundaries", "lr_multipliers")
                                                and value and not isinstance(value[0], (list, str))):
                if not value:
                    raise cli.UsageError(f"{path}: {key} must be a non-empty list of values")
                spec["vary"][key] = [_coerce(key, x, f"{path}: {key}") for x in value]
            else:
                spec["base"][key] = _coerce(key, value, f"{path}: {key}")
        else:
            raise cli.UsageError(f"{path}: unknown key {key!r} (sweep keys: {', '.join(SWEEP_KEYS)}, base, vary, "
                                 "or a configuration field)")
    for part in ("base", "vary"):
        if "seed" in spec[part]:
            if "seeds" in doc:
                raise cli.UsageError(f"{path}: give the training seeds as seeds or seed, not both")
            seed = spec[part].pop("seed")
            spec["seeds"] = seed if isinstance(seed, list) else [seed]
    both = set(spec["base"]) & set(spec["vary"])
    if both:
        raise cli.UsageError(f"{path}: {sorted(both)} both in base and vary")
    if "seeds" in spec:
        spec["seeds"] = spec["seeds"] if isinstance(spec["seeds"], list) else [spec["seeds"]]
    return spec


def merge(spec: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """``spec`` with ``update``'s keys; a field set in one of base/vary leaves the other."""
    out = {**spec, **{k: v for k, v in update.items() if k not in ("base", "vary")}}
    base, vary = dict(spec.get("base", {})), dict(spec.get("vary", {}))
    for k, v in update.get("base", {}).items():
        vary.pop(k, None)
        base[k] = v
    for k, v in update.get("vary", {}).items():
        base.pop(k, None)
        vary[k] = v
    out["base"], out["vary"] = base, vary
    return out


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
        spec = merge(spec, PRESETS[args.preset])
    if args.config:
        spec = merge(spec, load_spec_file(args.config))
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


# ----------------------------------------------------------------------------- runs


def build_runs(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """The runs of a spec: ``{"name", "config_name", "varied", "values", "seed", "config"}``.

    ``ablation``: the base, then each varied field at each of its values (others at the
    base); ``grid``: every combination. Duplicates are dropped; the order is stable.
    """
    from gatejax.train import RECIPES

    recipe = spec.get("recipe", "authors")
    if recipe not in RECIPES:
        raise cli.UsageError(f"unknown recipe {recipe!r}; expected one of {sorted(RECIPES)}")
    base_options = {**RECIPES[recipe], **spec["base"]}
    vary = spec["vary"]
    base_cfg = cli.make_config(**base_options)
    base_flat = _flat(base_cfg)
    combos: list[tuple[str, dict[str, Any]]] = []
    if spec["mode"] == "grid":
        keys = list(vary)
        for values in itertools.product(*(vary[k] for k in keys)):
            combos.append(("grid", dict(zip(keys, values))))
    else:
        centre = {k: (base_flat[k] if base_flat[k] in vals else vals[0]) for k, vals in vary.items()}
        combos.append(("base", dict(centre)))
        for k, vals in vary.items():
            for v in vals:
                combos.append((k, {**centre, k: v}))
    runs, seen = [], set()
    for varied, values in combos:
        key = tuple((k, _fmt(v)) for k, v in values.items())
        if key in seen:
            continue
        seen.add(key)
        config_name = "-".join(f"{_short(k)}{_fmt(v)}" for k, v in values.items()) or "base"
        for seed in spec["seeds"]:
            config = cli.make_config(**{**base_options, **values, "seed": int(seed)})
            runs.append({"name": f"{config_name}-s{seed}", "config_name": config_name, "varied": varied,
                         "values": {k: _fmt(v) for k, v in values.items()}, "seed": int(seed), "config": config})
    return runs


def _flat(config) -> dict[str, Any]:
    d = {k: getattr(config, k) for k in cli.flag_names() if not k.startswith("lambda_")}
    d.update({f"lambda_{k}": v for k, v in config.lambdas._asdict().items()})
    return d


def choose_strategy(requested: str, backend: str) -> str:
    """``auto``: sequential on CPU (fastest measured here, ``benchmarks/sweep.py``), vmap elsewhere."""
    if requested != "auto":
        return requested
    return "sequential" if backend == "cpu" else "vmap"


def _log_hparams(run_dir: Path, run: dict[str, Any], result: dict[str, Any]) -> None:
    from tensorboardX import SummaryWriter

    hparams = {**run["values"], "seed": run["seed"]}
    metric = {f"hparam/{k}": float(result["overall"][k]) for k in METRIC_KEYS
              if result["overall"][k] is not None and math.isfinite(result["overall"][k])}
    with SummaryWriter(str(run_dir / "tb")) as writer:
        writer.add_hparams(hparams, metric, name=".")


def score(run: dict[str, Any], run_dir: Path, data, strategy: str, meta: dict[str, Any]) -> dict[str, Any]:
    """Test-split Table I of a run's best checkpoint (``gatejax.driver.assess``, as evaluate)."""
    from gatejax import checkpoint, driver, model

    state, config, _ = driver.load_for_eval(run_dir / checkpoint.BEST)
    found, _, _ = driver.assess(state, data, data.test, config.threshold, config.lambdas)
    return checkpoint.clean_json({
        "name": run["name"], "config": run["config_name"], "varied": run["varied"], **run["values"],
        "seed": run["seed"], "params": model.count_params(state.params),
        "epochs": meta["epoch"], "best_epoch": meta["best_epoch"], "best_step": meta["best_step"],
        "best_val_loss": meta["best_val_loss"], "train_seconds": meta["train_seconds"], "strategy": strategy,
        "test_loss": found["loss"]["loss"], "overall": found["overall"], "labels": found["labels"],
        "checkpoint": str(run_dir / checkpoint.BEST), "train_config": config.to_dict(),
    })


# ----------------------------------------------------------------------------- reporting


def flatten(result: dict[str, Any], keys: list[str]) -> dict[str, Any]:
    """One CSV row: identity, varied values, overall metrics, then E_c/E_d/E_theta per scene label."""
    row = {k: result.get(k) for k in ("name", "config", "varied", *keys, "seed", "params", "epochs", "best_epoch",
                                      "train_seconds", "strategy")}
    for k in METRIC_KEYS:
        row[k] = result["overall"].get(k)
    for label, m in result["labels"].items():
        for k in ("e_c", "e_d", "e_theta"):
            row[f"{label}_{k}"] = m.get(k)
    return row


def _num(v) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return math.nan
    return v


def aggregate(results: list[dict[str, Any]], keys: list[str]) -> list[dict[str, Any]]:
    """Mean and standard deviation over seeds per configuration (std = 0 with one seed)."""
    groups: dict[str, list[dict]] = {}
    for r in results:
        groups.setdefault(r["config"], []).append(flatten(r, keys))
    out = []
    for name, rows in groups.items():
        agg = {k: rows[0][k] for k in ("config", "varied", *keys, "params")}
        agg["seeds"] = len(rows)
        numeric = [k for k in rows[0] if k not in agg and k not in ("name", "seed", "strategy")]
        for k in numeric:
            vals = np.array([_num(r.get(k)) for r in rows], np.float64)
            finite = np.isfinite(vals)
            agg[k] = float(np.mean(vals[finite])) if finite.any() else math.nan
            agg[k + "_std"] = float(np.std(vals[finite])) if finite.any() else math.nan
        out.append(agg)
    return out


def write_csv(path: Path, results: list[dict[str, Any]], keys: list[str]) -> None:
    rows = [flatten(r, keys) for r in results]
    names = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        w.writerows(rows)


def _pm(agg, key, fmt="{:.3f}"):
    v, s = agg.get(key, math.nan), agg.get(key + "_std", math.nan)
    if v is None or not math.isfinite(v):
        return "-"
    return fmt.format(v) + (f" ± {fmt.format(s)}" if agg["seeds"] > 1 and math.isfinite(s) else "")


def write_markdown(path: Path, results: list[dict[str, Any]], spec: dict[str, Any], info: dict[str, Any],
                   keys: list[str]) -> str:
    from gatejax import metrics as gm

    aggs = aggregate(results, keys)
    labels = gm.label_order(label for r in results for label in r["labels"])
    base = {k: v for k, v in spec["base"].items()}
    lines = [
        "# GateNet sweep", "",
        f"Data: {info['data']} ({info['n_train']} train / {info['n_val']} val / {info['n_test']} test). "
        f"Recipe {spec['recipe']}, base {json.dumps({k: _fmt(v) for k, v in base.items()})}, mode {spec['mode']}, "
        f"seeds {list(spec['seeds'])}. Strategy: {info['strategy']} on {info['machine']}. "
        "Metrics on the test split of each run's best-validation checkpoint (Eq. 2 on gate cells; "
        "precision/recall of cells at the run's confidence threshold). Values are mean ± std over seeds.", "",
        "| config | varied | params | epochs | train s | E_c | E_d (m) | E_θ (rad) | precision | recall | FN % |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in aggs:
        lines.append(
            f"| {a['config']} | {a['varied']} | {a['params']:,} | {_pm(a, 'epochs', '{:.1f}')} | "
            f"{_pm(a, 'train_seconds', '{:.0f}')} | {_pm(a, 'e_c')} | {_pm(a, 'e_d')} | {_pm(a, 'e_theta')} | "
            f"{_pm(a, 'precision', '{:.2f}')} | {_pm(a, 'recall', '{:.2f}')} | {_pm(a, 'false_negative_pct', '{:.1f}')} |")
    lines += ["", "Per scene label, E_c / E_d / E_θ (Table I layout):", "",
              "| config | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for a in aggs:
        cells = [f"{_pm(a, l + '_e_c', '{:.2f}')} / {_pm(a, l + '_e_d', '{:.2f}')} / {_pm(a, l + '_e_theta', '{:.2f}')}"
                 for l in labels]
        lines.append(f"| {a['config']} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    path.write_text(text)
    return text


def _order_key(value: str):
    parts = value.replace("x", ",").split(",")
    try:
        return (0, float(np.prod([float(p) for p in parts])))
    except ValueError:
        return (1, value)


def write_plots(plot_dir: Path, results: list[dict[str, Any]], keys: list[str]) -> list[Path]:
    """PNG plots: each metric against each varied field (the others at the base)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_dir.mkdir(parents=True, exist_ok=True)
    aggs = aggregate(results, keys)
    written = []
    for key in keys:
        pts = [a for a in aggs if a["varied"] in (key, "base", "grid")]
        if len({a[key] for a in pts}) < 2:
            continue
        if any(a["varied"] == "grid" for a in pts):  # full product: the others at their first values
            others = {k: min((a[k] for a in pts), key=_order_key) for k in keys if k != key}
            pts = [a for a in pts if all(a[k] == v for k, v in others.items())]
        xs = sorted({a[key] for a in pts}, key=_order_key)
        numeric = all(_order_key(x)[0] == 0 and "x" not in x and "," not in x for x in xs)
        fig, axs = plt.subplots(1, len(METRIC_KEYS), figsize=(3.2 * len(METRIC_KEYS), 3.0))
        for ax, metric in zip(axs, METRIC_KEYS):
            by = {a[key]: a for a in pts}
            ys = [by[x].get(metric, math.nan) for x in xs]
            es = [by[x].get(metric + "_std", 0.0) for x in xs]
            pos = np.asarray([float(x) for x in xs]) if numeric else np.arange(len(xs))
            ax.errorbar(pos, ys, yerr=es, marker="o", capsize=3)
            if not numeric:
                ax.set_xticks(pos, xs)
            elif pos.min() > 0 and pos.max() / pos.min() >= 10:
                ax.set_xscale("log")
            ax.set_title(metric)
            ax.set_xlabel(key)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        path = plot_dir / f"{key}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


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
                        _log_hparams(d, r, result)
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
