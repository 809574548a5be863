"""GateNet in a sweep (an edge module): :data:`GATENET`, a :class:`gatejax.training.sweep_model.Model`.

GateNet's flat options are those of ``gatejax.cli.make_config`` (TrainConfig's fields,
``lambda_<name>`` for the lambdas; ``arch`` swaps in a Table I baseline family, so the families
are one more axis). Runs of one compiled program (``TrainConfig.program``: arch, grid, input
size, batch size, kernels ...) train together
(:func:`gatejax.detectors.gatenet.driver.train`, unless the strategy is sequential) and
:func:`score` scores each run's best checkpoint on the test split with
:func:`gatejax.detectors.gatenet.driver.assess` (what ``experiments.evaluate`` prints).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Callable

from gatejax import cli
from gatejax.training.sweep_model import Model

METRIC_KEYS = ("e_c", "e_d", "e_theta", "precision", "recall", "false_negative_pct")

# The default sweep: about 6 minutes on 2 CPU cores (docs/research/default-sweep.md). Six configurations (lambda_coord and lambda_ori at 1 / 5 / 20, the 6x8 grid beside
# 3x4) with two seeds each, so that the report can tell differences beyond the seed spread
# from noise; from scratch on the default recipe, its rate drops fitted to the 4 epochs
# (docs/research/default-sweep.md has what it shows).
DEFAULTS: dict[str, Any] = {
    "samples": 1500, "seeds": [0, 1], "mode": "ablation", "recipe": "gatejax", "data": None, "data_seed": 0,
    "strategy": "auto", "out": None,
    "base": {"epochs": 4, "patience": 4, "lr_boundaries": (3, 4)},
    "vary": {"lambda_coord": [1.0, 5.0, 20.0], "lambda_ori": [1.0, 5.0, 20.0], "grid": [(3, 4), (6, 8)]},
}
PRESETS: dict[str, dict[str, Any]] = {
    # the paper's scale: AU-DR-sized data, up to 300 epochs with early stopping, 3 seeds
    "paper": {"samples": 30000, "seeds": [0, 1, 2], "base": {"epochs": 300, "patience": 10, "lr_boundaries": (12, 16)},
              "vary": {"lambda_coord": [1.0, 2.5, 5.0, 10.0, 20.0], "lambda_dist": [1.0, 2.5, 5.0, 10.0, 20.0],
                       "lambda_ori": [1.0, 2.5, 5.0, 10.0, 20.0], "grid": [(2, 3), (3, 4), (6, 8), (9, 12)]}},
    # a smoke test: seconds, not minutes
    "tiny": {"samples": 240, "seeds": [0], "base": {"epochs": 1, "patience": 1},
             "vary": {"lambda_coord": [1.0, 5.0], "grid": [(3, 4)]}},
}


def _flat(config) -> dict[str, Any]:
    d = {k: getattr(config, k) for k in cli.flag_names() if not k.startswith("lambda_")}
    d.update({f"lambda_{k}": v for k, v in config.lambdas._asdict().items()})
    return d


def gatenet_options() -> dict[str, str]:
    """GateNet's flat options (``gatejax.cli.flag_names``) -> value kind."""
    return {o: "float" if o.startswith("lambda_") else cli.field_kinds()[o] for o in cli.flag_names()}


def log_hparams(run_dir: Path, run: dict[str, Any], result: dict[str, Any]) -> None:
    from tensorboardX import SummaryWriter
    from tensorboardX.summary import hparams as hparams_summaries

    hparams = {**run["values"], "seed": run["seed"]}
    metric = {f"hparam/{k}": float(result["overall"][k]) for k in METRIC_KEYS
              if result["overall"][k] is not None and math.isfinite(result["overall"][k])}
    # what SummaryWriter.add_hparams(name=".") writes, in a file of its own name: a writer's
    # file is named by the second it opens in, and add_hparams' inner writer, opening in the
    # training writer's second in a short run, replaced the training log
    with SummaryWriter(str(run_dir / "tb"), filename_suffix=".hparams") as writer:
        for summary in hparams_summaries(hparams, metric):
            writer.file_writer.add_summary(summary)
        for tag, value in metric.items():
            writer.add_scalar(tag, value)


def score(run: dict[str, Any], run_dir: Path, data, strategy: str, meta: dict[str, Any]) -> dict[str, Any]:
    """Test-split Table I of a run's best checkpoint (``gatejax.detectors.gatenet.driver.assess``, as evaluate)."""
    from gatejax.detectors.gatenet import checkpoint, driver, model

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


def train_runs(runs: list[dict[str, Any]], datasets: dict, out: Path, strategy: str, log: Callable[[str], None],
               done: Callable[[dict[str, Any]], None],
               on_validate: Callable[[dict[str, Any], dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Train GateNet runs by ``gatejax.detectors.gatenet.driver.train`` (configurations of one program together
    unless ``strategy`` is sequential; finished runs are not retrained) and :func:`score`
    each: ``OUT/runs/<run>/result.json`` and the HParams plugin; ``done(run)`` after each.
    ``on_validate(run, record)`` after each of a run's validations (the driver's record: epoch,
    step, ``val`` metrics; a search reports them to its trial, and an exception it raises
    stops the training)."""
    from gatejax.detectors.gatenet import driver

    groups: dict[Any, list[dict]] = {}
    for r in runs:
        c = r["config"]
        groups.setdefault((c.program, len(c.lr_boundaries)), []).append(r)
    results = []
    for key, group in groups.items():
        data = datasets[key[0].image_size]
        chunks = [[r] for r in group] if strategy == "sequential" else [group]
        for chunk in chunks:
            dirs = [out / "runs" / r["name"] for r in chunk]
            hook = None if on_validate is None else (lambda i, record, chunk=chunk: on_validate(chunk[i], record))
            metas = driver.train([r["config"] for r in chunk], data, dirs, strategy=strategy,
                                 progress=False, on_validate=hook, log=log)
            for r, d, meta in zip(chunk, dirs, metas):
                result = score(r, d, data, strategy, meta)
                (d / "result.json").write_text(json.dumps(result, indent=1) + "\n")
                if not (d / "tb" / ".hparams").exists():
                    log_hparams(d, r, result)
                    (d / "tb" / ".hparams").write_text("written\n")
                results.append(result)
                log(f"  {r['name']}: test {driver.summary_line(result)} ({meta['epoch']} epochs)")
                done(r)
    return results


GATENET = Model(
    name="gatenet", title="GateNet", defaults=DEFAULTS, presets=PRESETS, recipe=None, kinds=gatenet_options,
    make_config=cli.make_config, flat=_flat, train=train_runs, length=lambda c: c.epochs,
    unit=("sweep (run-epochs)", "ep"), metric_keys=METRIC_KEYS,
    conclusions=(("e_c", "E_c"), ("e_d", "E_d"), ("e_theta", "E_θ"), ("precision", "P"), ("recall", "R")),
    label_metrics=("e_c", "e_d", "e_theta"), identity=("params", "epochs", "best_epoch", "train_seconds", "strategy"),
    columns=(("epochs", "epochs", "{:.1f}"), ("train_seconds", "train s", "{:.0f}"), ("e_c", "E_c", "{:.3f}"),
             ("e_d", "E_d (m)", "{:.3f}"), ("e_theta", "E_θ (rad)", "{:.3f}"), ("precision", "precision", "{:.2f}"),
             ("recall", "recall", "{:.2f}"), ("false_negative_pct", "FN %", "{:.1f}")),
    note="Metrics on the test split of each run's best-validation checkpoint (Eq. 2 on gate cells; "
         "precision/recall of cells at the run's confidence threshold).")
