"""Loss-weight ablations and grid-size sweeps of GateNet on the synthetic (or any AU-DR) data.

    python -m experiments.sweep                                   # the default sweep
    python -m experiments.sweep --lambda-coord 1,5,10 --grid 2x3,3x4 --seeds 0,1 --epochs 5
    python -m experiments.sweep --config sweep.yaml               # the same options from a file
    python -m experiments.sweep --preset paper --data /path/to/AU-DR

Modes: ``ablation`` (default) varies one lambda at a time around the authors' defaults
(the others at default, on the base grid) and every grid at default weights; ``grid`` trains
the full product of all lists. Every configuration is trained with every seed.

Output under ``--out`` (default ``runs/sweep-<time>``): ``results.csv`` (one row per run),
``results.md`` (mean +- std over seeds per configuration, Table I metrics per scene label),
``plots/*.png`` (each metric against each swept lambda and against grid size),
``tb/<run>/`` (TensorBoard scalars and the HParams plugin), ``runs/<run>/result.json`` (what
a rerun with the same ``--out`` skips), and best-validation orbax checkpoints under
``checkpoints/<sweep name>/<run>/``.

Configurations of one grid size share their shapes; they are trained with the strategy of
``gatejax.parallel`` chosen by ``--strategy`` (``auto``: the fastest measured for the
backend, see ``benchmarks/README.md``). With several devices the stack of configurations
is sharded over them (``jax.sharding``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import itertools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from gatejax.cli import parse_grid

LAMBDA_NAMES = ("coord", "dist", "ori", "obj", "noobj")
DEFAULT_LAMBDAS = {"coord": 5.0, "obj": 5.0, "noobj": 0.5, "dist": 5.0, "ori": 5.0}
METRIC_KEYS = ("e_c", "e_d", "e_theta", "precision", "recall", "false_negative_pct")

# The default sweep: small enough for 10 minutes on 2 CPU cores, wide enough to show trends.
DEFAULTS = {
    "lambda_coord": [1.0, 5.0, 20.0],
    "lambda_dist": [1.0, 5.0, 20.0],
    "lambda_ori": [1.0, 5.0, 20.0],
    "lambda_obj": [5.0],
    "lambda_noobj": [0.5],
    "grid": [(2, 3), (3, 4), (6, 8)],
    "seeds": [0],
    "epochs": 3,
    "samples": 1500,
    "batch_size": 32,
    "patience": 3,
    "mode": "ablation",
    "data_seed": 0,
}
PRESETS = {
    # the paper's scale: AU-DR-sized data, up to 300 epochs with early stopping, 3 seeds
    "paper": {"samples": 30000, "epochs": 300, "patience": 10, "seeds": [0, 1, 2],
              "lambda_coord": [1.0, 2.5, 5.0, 10.0, 20.0], "lambda_dist": [1.0, 2.5, 5.0, 10.0, 20.0],
              "lambda_ori": [1.0, 2.5, 5.0, 10.0, 20.0], "grid": [(2, 3), (3, 4), (6, 8), (9, 12)]},
    # a smoke test: seconds, not minutes
    "tiny": {"samples": 240, "epochs": 1, "lambda_coord": [1.0, 5.0], "lambda_dist": [5.0],
             "lambda_ori": [5.0], "grid": [(3, 4)], "patience": 1},
}


@dataclasses.dataclass(frozen=True)
class Run:
    """One training run of the sweep."""

    grid: tuple[int, int]
    lambdas: tuple[float, ...]  # in LAMBDA_NAMES order
    seed: int
    varied: str  # which knob this run varies in an ablation ("base", "coord", ..., "grid")

    @property
    def weights(self) -> dict[str, float]:
        return dict(zip(LAMBDA_NAMES, self.lambdas))

    @property
    def config_name(self) -> str:
        w = self.weights
        return f"g{self.grid[0]}x{self.grid[1]}-c{w['coord']:g}-d{w['dist']:g}-o{w['ori']:g}-ob{w['obj']:g}-no{w['noobj']:g}"

    @property
    def name(self) -> str:
        return f"{self.config_name}-s{self.seed}"


# ----------------------------------------------------------------------------- configurations


def build_runs(spec: dict[str, Any]) -> list[Run]:
    """The runs of a sweep spec (mode ``ablation`` or ``grid``), deduplicated, in a stable order."""
    lists = {name: [float(v) for v in spec[f"lambda_{name}"]] for name in LAMBDA_NAMES}
    grids = [tuple(g) for g in spec["grid"]]
    seeds = [int(s) for s in spec["seeds"]]
    for name, values in lists.items():
        if not values:
            raise ValueError(f"--lambda-{name} needs at least one value")
        if any(v < 0 or not math.isfinite(v) for v in values):
            raise ValueError(f"--lambda-{name}: lambdas must be finite and >= 0, got {values}")
    if not grids or not seeds:
        raise ValueError("--grid and --seeds need at least one value")
    configs: list[tuple[tuple[int, int], tuple[float, ...], str]] = []
    if spec["mode"] == "grid":
        for grid in grids:
            for combo in itertools.product(*(lists[n] for n in LAMBDA_NAMES)):
                configs.append((grid, combo, "grid"))
    elif spec["mode"] == "ablation":
        base = tuple(DEFAULT_LAMBDAS[n] if DEFAULT_LAMBDAS[n] in lists[n] else lists[n][0] for n in LAMBDA_NAMES)
        base_grid = (3, 4) if (3, 4) in grids else grids[0]
        configs.append((base_grid, base, "base"))
        for i, name in enumerate(LAMBDA_NAMES):
            for v in lists[name]:
                configs.append((base_grid, base[:i] + (v,) + base[i + 1 :], name))
        for grid in grids:
            configs.append((grid, base, "grid"))
    else:
        raise ValueError(f"--mode must be 'ablation' or 'grid', got {spec['mode']!r}")
    seen, runs = set(), []
    for grid, lambdas, varied in configs:
        if (grid, lambdas) in seen:
            continue
        seen.add((grid, lambdas))
        for seed in seeds:
            runs.append(Run(grid, lambdas, seed, varied))
    return runs


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _ints(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _grids(text: str) -> list[tuple[int, int]]:
    return [parse_grid(v) for v in text.split(",") if v.strip()]


def load_spec_file(path: Path) -> dict[str, Any]:
    """Options from a JSON or YAML file (keys as the long options, ``-`` or ``_``)."""
    text = path.read_text()
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        doc = yaml.safe_load(text)
    else:
        doc = json.loads(text)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a mapping of options")
    out = {}
    for key, value in doc.items():
        key = key.replace("-", "_")
        if key not in DEFAULTS and key not in ("data", "out", "strategy", "max_minutes"):
            raise ValueError(f"{path}: unknown option {key!r}")
        if key == "grid":
            value = [parse_grid(g) if isinstance(g, str) else tuple(g) for g in (value if isinstance(value, list) else [value])]
        elif key.startswith("lambda_") or key == "seeds":
            value = value if isinstance(value, list) else [value]
        out[key] = value
    return out


def parse_args(argv=None) -> tuple[argparse.Namespace, dict[str, Any]]:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.sweep", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1],
    )
    for name in LAMBDA_NAMES:
        ap.add_argument(f"--lambda-{name}", type=_floats, help=f"values of lambda_{name} (default {DEFAULTS['lambda_' + name]})")
    ap.add_argument("--grid", type=_grids, help="grids RxC, comma-separated (default 2x3,3x4,6x8)")
    ap.add_argument("--seeds", type=_ints, help="training seeds (default 0)")
    ap.add_argument("--epochs", type=int, help=f"max epochs per run (default {DEFAULTS['epochs']})")
    ap.add_argument("--patience", type=int, help="early stopping patience in epochs")
    ap.add_argument("--samples", type=int, help=f"synthetic samples when --data is omitted (default {DEFAULTS['samples']})")
    ap.add_argument("--batch-size", type=int, help="batch size (default 32)")
    ap.add_argument("--mode", choices=("ablation", "grid"), help="one at a time (default) or the full product")
    ap.add_argument("--preset", choices=sorted(PRESETS), help="a named set of defaults ('paper': paper-sized run)")
    ap.add_argument("--config", type=Path, help="JSON or YAML file with any of these options")
    ap.add_argument("--data", type=Path, help="AU-DR dataset folder (default: the synthetic set, generated once)")
    ap.add_argument("--data-seed", type=int, help="seed of the synthetic dataset (default 0)")
    ap.add_argument("--out", type=Path, help="output folder (default runs/sweep-<time>); rerun to resume")
    ap.add_argument("--strategy", choices=("auto", "sequential", "vmap", "map"), default=None,
                    help="how configurations of one grid are trained (default auto)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)

    spec = dict(DEFAULTS)
    spec.update({"data": None, "out": None, "strategy": "auto"})
    if args.preset:
        spec.update(PRESETS[args.preset])
    if args.config:
        try:
            spec.update(load_spec_file(args.config))
        except (OSError, ValueError) as e:
            ap.error(str(e))
    for key in ("grid", "seeds", "epochs", "patience", "samples", "batch_size", "mode", "data", "out", "strategy", "data_seed"):
        value = getattr(args, key)
        if value is not None:
            spec[key] = value
    for name in LAMBDA_NAMES:
        value = getattr(args, f"lambda_{name}")
        if value is not None:
            spec[f"lambda_{name}"] = value
    for key in ("epochs", "samples", "batch_size"):
        if int(spec[key]) < 1:
            ap.error(f"--{key.replace('_', '-')} must be positive")
    if int(spec["patience"]) < 1:
        ap.error("--patience must be positive")
    try:
        build_runs(spec)
    except ValueError as e:
        ap.error(str(e))
    return args, spec


# ----------------------------------------------------------------------------- training


def choose_strategy(requested: str, backend: str) -> str:
    """``auto``: sequential on CPU (fastest measured here, ``benchmarks/sweep.py``), vmap elsewhere."""
    if requested != "auto":
        return requested
    return "sequential" if backend == "cpu" else "vmap"


def _canonical(config):
    """The config the compiled step sees: seed and lambdas are data, so all runs of a grid share it."""
    from gatejax import train as T

    return dataclasses.replace(config, seed=0, lambdas=T.LossWeights())


def train_group(runs: Sequence[Run], spec, data, strategy: str, out: Path, ckpt_root: Path, bar=None, log=print):
    """Train runs that share one grid, all at once (vmap/map) or one by one; returns results."""
    import jax
    import jax.numpy as jnp

    from experiments import _trainloop as TL
    from gatejax import metrics as gm
    from gatejax import model, parallel
    from gatejax import train as T
    from gatejax.data import batching

    grid = runs[0].grid
    configs = [
        T.TrainConfig(grid=grid, batch_size=int(spec["batch_size"]), epochs=int(spec["epochs"]),
                      patience=int(spec["patience"]), seed=r.seed, lambdas=T.LossWeights(**r.weights))
        for r in runs
    ]
    canon = _canonical(configs[0])
    n_train = len(data.train)
    steps = batching.num_batches(n_train, canon.batch_size)
    if steps == 0:
        raise ValueError(f"{n_train} training samples are fewer than one batch of {canon.batch_size}")
    train_arrays = {k: jnp.asarray(v[data.train]) for k, v in data.arrays.items()}
    k = len(runs)
    mesh = None
    if strategy in ("vmap", "map") and jax.device_count() > 1:
        mesh = parallel.config_mesh()
        pad = (-k) % jax.device_count()
    else:
        pad = 0
    members = list(range(k)) + [k - 1] * pad  # pad the stack to a multiple of the devices
    states = parallel.stack([T.create_train_state(jax.random.PRNGKey(configs[i].seed), canon, steps) for i in members])
    weights = parallel.stack_weights([configs[i].lambdas for i in members])
    if mesh is not None:
        states, weights = parallel.shard(states, mesh), parallel.shard(weights, mesh)
        train_arrays = parallel.replicate(train_arrays, mesh)
    best = [None] * k
    best_loss = [math.inf] * k
    bad = [0] * k
    history = [[] for _ in range(k)]
    active = [True] * k
    t_start = time.perf_counter()
    writers = [_writer(out, r) for r in runs]
    for epoch in range(canon.epochs):
        orders = np.stack([np.stack(list(batching.batches(n_train, canon.batch_size, configs[i].seed, epoch))) for i in members])
        orders = jnp.asarray(orders)
        if mesh is not None:
            orders = parallel.shard(orders, mesh)
        states, m = parallel.train_epochs(strategy, states, train_arrays, orders, weights)
        m = jax.device_get(m)
        per_run = parallel.unstack(states, len(members))[:k]
        for i, (run, state) in enumerate(zip(runs, per_run)):
            if not active[i]:
                continue
            pred, target, parts = TL.predict(state, data, data.val, canon, configs[i].lambdas)
            found = gm.evaluate(pred, target, data.ds.scene[data.val], canon.threshold)
            train_mean = {name: float(np.mean(m[name][i])) for name in m}
            step = int(state.step)
            for name, v in train_mean.items():
                writers[i].add_scalar(f"train/{name}", v, step)
            val = {**parts, **{key: found["overall"][key] for key in METRIC_KEYS}}
            for name, v in val.items():
                writers[i].add_scalar(f"val/{name}", v, step)
            history[i].append({"epoch": epoch + 1, "train": train_mean, "val": val})
            if val["loss"] < best_loss[i]:
                best_loss[i], bad[i] = val["loss"], 0
                best[i] = jax.device_get(state)
            else:
                bad[i] += 1
                if bad[i] >= canon.patience:
                    active[i] = False
            if bar is not None:
                bar.update(1)
        if not any(active):
            break
    seconds = time.perf_counter() - t_start
    if bar is not None:  # runs stopped early never take their remaining epochs
        bar.update(sum(canon.epochs - len(h) for h in history))

    results = []
    for i, run in enumerate(runs):
        state = jax.tree_util.tree_map(jnp.asarray, best[i])
        pred, target, parts = TL.predict(state, data, data.test, canon, configs[i].lambdas)
        found = gm.evaluate(pred, target, data.ds.scene[data.test], canon.threshold)
        meta = {
            "format": TL.FORMAT, "config": configs[i].to_dict(), "steps_per_epoch": steps,
            "epoch": len(history[i]), "best_val_loss": best_loss[i], "history": history[i],
            "finished": "sweep", "data": data.root,
            "best_epoch": int(np.argmin([h["val"]["loss"] for h in history[i]])) + 1,
        }
        ckpt = ckpt_root / run.name
        TL.save_checkpoint(ckpt, state.replace(config=configs[i]), meta)
        result = {
            "name": run.name, "config": run.config_name, "varied": run.varied, "grid": f"{grid[0]}x{grid[1]}",
            **{f"lambda_{n}": w for n, w in run.weights.items()}, "seed": run.seed,
            "params": model.count_params(state.params), "epochs": len(history[i]),
            "best_epoch": meta["best_epoch"], "best_val_loss": best_loss[i],
            # a group trains as one program: its time is shared equally by its runs
            "train_seconds": seconds / k, "strategy": strategy, "test_loss": parts["loss"],
            "overall": found["overall"], "labels": found["labels"], "checkpoint": str(ckpt),
        }
        _log_hparams(writers[i], run, result)
        writers[i].close()
        (out / "runs" / run.name).mkdir(parents=True, exist_ok=True)
        text = json.dumps(TL._clean(result), indent=1)  # NaN -> null, as a resumed run reads it back
        (out / "runs" / run.name / "result.json").write_text(text + "\n")
        result = json.loads(text)
        results.append(result)
        log(f"  {run.name}: E_c {found['overall']['e_c']:.3f} E_d {found['overall']['e_d']:.3f} "
            f"E_theta {found['overall']['e_theta']:.3f} P {found['overall']['precision']:.2f} "
            f"R {found['overall']['recall']:.2f} ({len(history[i])} epochs)")
    return results


def _writer(out: Path, run: Run):
    from tensorboardX import SummaryWriter

    return SummaryWriter(str(out / "tb" / run.name))


def _log_hparams(writer, run: Run, result: dict) -> None:
    hparams = {"grid": result["grid"], "seed": run.seed, **{f"lambda_{n}": v for n, v in run.weights.items()}}
    metric = {f"hparam/{k}": float(result["overall"][k]) for k in METRIC_KEYS if result["overall"][k] is not None
              and math.isfinite(result["overall"][k])}
    writer.add_hparams(hparams, metric, name=".")


# ----------------------------------------------------------------------------- reporting

ROW_LABEL_KEYS = ("e_c", "e_d", "e_theta")


def flatten(result: dict) -> dict:
    """One CSV row: identity, overall metrics, then E_c/E_d/E_theta per scene label."""
    row = {k: result[k] for k in ("name", "config", "varied", "grid", *(f"lambda_{n}" for n in LAMBDA_NAMES),
                                   "seed", "params", "epochs", "best_epoch", "train_seconds", "strategy")}
    for k in METRIC_KEYS:
        row[k] = result["overall"].get(k)
    for label, m in result["labels"].items():
        for k in ROW_LABEL_KEYS:
            row[f"{label}_{k}"] = m.get(k)
    return row


def _num(v):
    return float(v) if v is not None and not (isinstance(v, float) and math.isnan(v)) else math.nan


def aggregate(results: list[dict]) -> list[dict]:
    """Mean and standard deviation over seeds per configuration (std = 0 with one seed)."""
    groups: dict[str, list[dict]] = {}
    for r in results:
        groups.setdefault(r["config"], []).append(flatten(r))
    out = []
    for name, rows in groups.items():
        agg = {k: rows[0][k] for k in ("config", "varied", "grid", *(f"lambda_{n}" for n in LAMBDA_NAMES), "params")}
        agg["seeds"] = len(rows)
        numeric = [k for k in rows[0] if k not in agg and k not in ("name", "seed", "strategy", "config")]
        for k in numeric:
            vals = np.array([_num(r.get(k)) for r in rows], np.float64)
            agg[k] = float(np.nanmean(vals)) if np.isfinite(vals).any() else math.nan
            agg[k + "_std"] = float(np.nanstd(vals)) if np.isfinite(vals).any() else math.nan
        out.append(agg)
    return out


def write_csv(path: Path, results: list[dict]) -> None:
    rows = [flatten(r) for r in results]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow(r)


def _pm(agg, key, fmt="{:.3f}"):
    v, s = agg.get(key, math.nan), agg.get(key + "_std", math.nan)
    if v is None or not math.isfinite(v):
        return "-"
    return fmt.format(v) + (f" ± {fmt.format(s)}" if agg["seeds"] > 1 and math.isfinite(s) else "")


def write_markdown(path: Path, results: list[dict], spec: dict, info: dict) -> str:
    from gatejax import metrics as gm

    aggs = aggregate(results)
    labels = gm.label_order(label for r in results for label in r["labels"])
    lines = [
        "# GateNet sweep", "",
        f"Data: {info['data']} ({info['n_train']} train / {info['n_val']} val / {info['n_test']} test). "
        f"Up to {spec['epochs']} epochs, batch {spec['batch_size']}, early stopping patience {spec['patience']}, "
        f"seeds {list(spec['seeds'])}. Strategy: {info['strategy']} on {info['machine']}. "
        f"Metrics on the test split (Eq. 2 on gate cells; precision/recall of cells at confidence > 0.7). "
        f"Values are mean ± std over seeds.", "",
        "| config | varied | params | epochs | train s | E_c | E_d (m) | E_θ (rad) | precision | recall | FN % |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in aggs:
        lines.append(
            f"| {a['config']} | {a['varied']} | {a['params']:,} | {_pm(a, 'epochs', '{:.1f}')} | {_pm(a, 'train_seconds', '{:.0f}')} | "
            f"{_pm(a, 'e_c')} | {_pm(a, 'e_d')} | {_pm(a, 'e_theta')} | {_pm(a, 'precision', '{:.2f}')} | "
            f"{_pm(a, 'recall', '{:.2f}')} | {_pm(a, 'false_negative_pct', '{:.1f}')} |"
        )
    lines += ["", "Per scene label, E_c / E_d / E_θ (Table I layout):", "",
              "| config | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for a in aggs:
        cells = [f"{_pm(a, l + '_e_c', '{:.2f}')} / {_pm(a, l + '_e_d', '{:.2f}')} / {_pm(a, l + '_e_theta', '{:.2f}')}" for l in labels]
        lines.append(f"| {a['config']} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    path.write_text(text)
    return text


def write_plots(plot_dir: Path, results: list[dict]) -> list[Path]:
    """PNG plots: each metric against each swept lambda (others at default) and against grid size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_dir.mkdir(parents=True, exist_ok=True)
    aggs = aggregate(results)
    base = [a for a in aggs if a["varied"] == "base"]
    written = []
    axes_specs = []
    for name in LAMBDA_NAMES:
        pts = [a for a in aggs if a["varied"] in (name, "base")]
        if len({a[f"lambda_{name}"] for a in pts}) > 1:
            axes_specs.append((f"lambda_{name}", sorted(pts, key=lambda a: a[f"lambda_{name}"]), f"lambda_{name}"))
    grid_pts = [a for a in aggs if a["varied"] in ("grid", "base") and all(
        a[f"lambda_{n}"] == (base[0][f"lambda_{n}"] if base else a[f"lambda_{n}"]) for n in LAMBDA_NAMES)]
    if len({a["grid"] for a in grid_pts}) > 1:
        order = sorted({a["grid"] for a in grid_pts}, key=lambda g: int(g.split("x")[0]) * int(g.split("x")[1]))
        axes_specs.append(("grid", sorted(grid_pts, key=lambda a: order.index(a["grid"])), "grid (R x C)"))
    for key, pts, xlabel in axes_specs:
        fig, axs = plt.subplots(1, len(METRIC_KEYS), figsize=(3.2 * len(METRIC_KEYS), 3.0))
        xs = [a[key] for a in pts]
        for ax, metric in zip(axs, METRIC_KEYS):
            ys = [a.get(metric, math.nan) for a in pts]
            es = [a.get(metric + "_std", 0.0) for a in pts]
            pos = np.arange(len(xs)) if key == "grid" else np.asarray(xs, float)
            ax.errorbar(pos, ys, yerr=es, marker="o", capsize=3)
            if key == "grid":
                ax.set_xticks(pos, xs)
            else:
                ax.set_xscale("log")
            ax.set_title(metric)
            ax.set_xlabel(xlabel)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        path = plot_dir / f"{key}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


# ----------------------------------------------------------------------------- main


def main(argv=None) -> int:
    args, spec = parse_args(argv)
    import jax
    from tqdm import tqdm

    from gatejax.machine import describe
    from experiments import _trainloop as TL
    from gatejax.data.cache import default_dataset
    from gatejax import train as T

    t0 = time.perf_counter()
    out = Path(spec["out"] or f"runs/sweep-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "spec.json").write_text(json.dumps({k: (v if not isinstance(v, Path) else str(v)) for k, v in spec.items()}, indent=1, default=list) + "\n")
    ckpt_root = Path("checkpoints") / out.name
    runs = build_runs(spec)
    machine = describe()
    strategy = choose_strategy(spec["strategy"], jax.default_backend())
    print(f"sweep: {len(runs)} runs ({len({r.config_name for r in runs})} configurations x {len(spec['seeds'])} seeds), "
          f"strategy {strategy} on {machine['backend']} ({machine['cpu']}, {machine['cores']} cores, {jax.device_count()} devices)")

    data_root = spec["data"] or default_dataset(samples=int(spec["samples"]), seed=int(spec["data_seed"]), progress=not args.quiet)
    data = TL.load_data(data_root, T.TrainConfig(batch_size=int(spec["batch_size"])))
    info = {"data": str(data_root), "n_train": len(data.train), "n_val": len(data.val), "n_test": len(data.test),
            "strategy": strategy, "machine": f"{machine['cpu']} ({machine['cores']} cores, {machine['backend']})"}

    done, todo = [], []
    for r in runs:
        f = out / "runs" / r.name / "result.json"
        if f.exists():
            done.append(json.loads(f.read_text()))
        else:
            todo.append(r)
    if done:
        print(f"resuming {out}: {len(done)} runs already finished, {len(todo)} to go")
    groups: dict[tuple[int, int], list[Run]] = {}
    for r in todo:
        groups.setdefault(r.grid, []).append(r)
    total = sum(len(g) for g in groups.values()) * int(spec["epochs"])
    bar = tqdm(total=total, desc="sweep (run-epochs)", unit="ep", disable=args.quiet, dynamic_ncols=True)
    results = list(done)
    log = (lambda s: tqdm.write(s)) if not args.quiet else print
    try:
        for grid, group in groups.items():
            # sequential: one run at a time, so an interruption loses at most the run in progress
            chunks = [[r] for r in group] if strategy == "sequential" else [group]
            for chunk in chunks:
                results += train_group(chunk, spec, data, strategy, out, ckpt_root, bar=bar, log=log)
    finally:
        bar.close()

    order = {r.name: i for i, r in enumerate(runs)}
    results.sort(key=lambda r: order.get(r["name"], len(order)))
    write_csv(out / "results.csv", results)
    text = write_markdown(out / "results.md", results, spec, info)
    plots = write_plots(out / "plots", results)
    print(text)
    print(f"wrote {out}/results.csv, results.md, {len(plots)} plots, tb/ (TensorBoard with HParams), "
          f"checkpoints under {ckpt_root}/ in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
