"""Sweeps: a base configuration plus lists of values of any TrainConfig field (an edge module).

A *spec* is ``{"samples", "seeds", "mode", "recipe", "data", "data_seed", "strategy", "out",
"base": {option: value}, "vary": {option: [values]}}`` with flat options as in
``gatejax.cli.make_config`` (field names, ``lambda_<name>`` for the lambdas). :func:`build_runs`
turns it into runs (``ablation``: one field at a time around the base; ``grid``: the
product), :func:`load_spec_file` reads it from YAML/JSON (errors name file and key), and
:func:`score` scores a run's best checkpoint on the test split with
``gatejax.driver.assess`` (what ``experiments.evaluate`` prints). Reports are in
``gatejax.sweep_report``.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

from gatejax import cli

METRIC_KEYS = ("e_c", "e_d", "e_theta", "precision", "recall", "false_negative_pct")
SWEEP_KEYS = ("samples", "seeds", "mode", "recipe", "data", "data_seed", "strategy", "out")

# The default sweep: about 10 minutes on 2 CPU cores. Six configurations (lambda_coord and
# lambda_ori at 1 / 5 / 20, the 6x8 grid beside 3x4) with two seeds each, so that the report
# can tell differences beyond the seed spread from noise; from scratch on the default recipe,
# its rate drops fitted to the 4 epochs (README, "The default sweep", has what it shows).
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


# ----------------------------------------------------------------------------- spec


def _short(option: str) -> str:
    return option[len("lambda_"):] if option.startswith("lambda_") else option


def fmt(value: Any) -> str:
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


def merge(spec: dict[str, Any], update: dict[str, Any], replace_vary: bool = False) -> dict[str, Any]:
    """``spec`` with ``update``'s keys; a field set in one of base/vary leaves the other.

    ``replace_vary``: ``update`` is a whole sweep (a preset or a file), so its ``vary`` (when
    it has one) replaces the varied fields instead of adding to them; command-line flags
    merge field by field.
    """
    out = {**spec, **{k: v for k, v in update.items() if k not in ("base", "vary")}}
    base, vary = dict(spec.get("base", {})), dict(spec.get("vary", {}))
    if replace_vary and "vary" in update:
        vary = {}
    for k, v in update.get("base", {}).items():
        vary.pop(k, None)
        base[k] = v
    for k, v in update.get("vary", {}).items():
        base.pop(k, None)
        vary[k] = v
    out["base"], out["vary"] = base, vary
    return out


def build_runs(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """The runs of a spec: ``{"name", "config_name", "varied", "values", "seed", "config"}``.

    ``ablation``: the base, then each varied field at each of its values (others at the
    base); ``grid``: every combination. Duplicates are dropped; the order is stable.
    """
    from gatejax.train import RECIPES

    from gatejax.train import DEFAULT_RECIPE

    recipe = spec.get("recipe", DEFAULT_RECIPE)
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
        key = tuple((k, fmt(v)) for k, v in values.items())
        if key in seen:
            continue
        seen.add(key)
        config_name = "-".join(f"{_short(k)}{fmt(v)}" for k, v in values.items()) or "base"
        for seed in spec["seeds"]:
            config = cli.make_config(**{**base_options, **values, "seed": int(seed)})
            runs.append({"name": f"{config_name}-s{seed}", "config_name": config_name, "varied": varied,
                         "values": {k: fmt(v) for k, v in values.items()}, "seed": int(seed), "config": config})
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


def log_hparams(run_dir: Path, run: dict[str, Any], result: dict[str, Any]) -> None:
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
