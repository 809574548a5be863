"""Sweeps: a base configuration plus lists of values of any field of a model (an edge module).

A *spec* is ``{"samples", "seeds", "mode", "recipe", "data", "data_seed", "strategy", "out",
"base": {option: value}, "vary": {option: [values]}}`` (and ``"model"``, default ``gatenet``)
with flat options as in ``gatejax.cli.make_config`` (field names, ``lambda_<name>`` for the
lambdas). What a sweep trains is a :class:`Model`: :data:`GATENET` (``gatejax.driver``) or
``corners`` (the corner detector, ``gatejax.corners.sweep``). :func:`build_runs` turns a
spec into runs (``ablation``: one field at a time around the base; ``grid``: the product),
:func:`load_spec_file` reads it from YAML/JSON (errors name file and key), and
:func:`score` scores a GateNet run's best checkpoint on the test split with
``gatejax.driver.assess`` (what ``experiments.evaluate`` prints). Reports are in
``gatejax.sweep_report``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path
from typing import Any, Callable

from gatejax import cli

METRIC_KEYS = ("e_c", "e_d", "e_theta", "precision", "recall", "false_negative_pct")
SWEEP_KEYS = ("samples", "seeds", "mode", "recipe", "data", "data_seed", "strategy", "out", "model")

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


def _coerce(option: str, value: Any, where: str, kind: str) -> Any:
    """A value of a flat config option of ``kind`` (``gatejax.cli.field_kinds``) from YAML/JSON
    (strings parsed as on the command line)."""
    try:
        if kind in ("grid", "size"):
            return cli.parse_value(option, value) if isinstance(value, str) else tuple(int(v) for v in value)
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


def load_spec_file(path: Path, model: str | None = None) -> dict[str, Any]:
    """A sweep spec from a YAML or JSON file (see the module docstring); errors name file and key.

    Its fields are those of ``model`` (a name of :func:`models`), else of the file's own
    ``model`` key, else GateNet's.
    """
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
    swept = model_of({"model": model or doc.get("model", GATENET.name)}, f"{path}: ")
    kinds = swept.kinds()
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
                if k not in kinds:
                    raise field_error(k, swept, f"{path}: ", f"unknown configuration field {k!r} in {key}")
                if key == "vary":
                    if not isinstance(v, list) or not v:
                        raise cli.UsageError(f"{path}: vary.{k} must be a non-empty list of values")
                    spec["vary"][k] = [_coerce(k, x, f"{path}: vary.{k}", kinds[k]) for x in v]
                else:
                    spec["base"][k] = _coerce(k, v, f"{path}: base.{k}", kinds[k])
        elif key in kinds:  # a field at the top level: a list varies it, a value sets the base
            if isinstance(value, list) and not (key in ("grid", "image_size", "lr_boundaries", "lr_multipliers")
                                                and value and not isinstance(value[0], (list, str))):
                if not value:
                    raise cli.UsageError(f"{path}: {key} must be a non-empty list of values")
                spec["vary"][key] = [_coerce(key, x, f"{path}: {key}", kinds[key]) for x in value]
            else:
                spec["base"][key] = _coerce(key, value, f"{path}: {key}", kinds[key])
        else:
            raise field_error(key, swept, f"{path}: ", f"unknown key {key!r} (sweep keys: {', '.join(SWEEP_KEYS)}, "
                              "base, vary, or a configuration field)")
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
    """The runs of a spec: ``{"name", "config_name", "varied", "values", "seed", "config"}``
    (``config``: what the spec's model's ``make_config`` builds).

    ``ablation``: the base, then each varied field at each of its values (others at the
    base); ``grid``: every combination. Duplicates are dropped; the order is stable.
    """
    from gatejax.train import RECIPES

    from gatejax.train import DEFAULT_RECIPE

    model = model_of(spec)
    for option in (*spec["base"], *spec["vary"]):
        if option not in model.kinds():
            raise field_error(option, model, "", f"unknown configuration option {option!r}")
    recipe = spec.get("recipe", model.recipe or DEFAULT_RECIPE)
    if recipe not in RECIPES:
        raise cli.UsageError(f"unknown recipe {recipe!r}; expected one of {sorted(RECIPES)}")
    base_options = {**RECIPES[recipe], **spec["base"]}
    vary = spec["vary"]
    base_cfg = model.make_config(**{k: vary[k][0] for k in model.required if k in vary and k not in base_options},
                                 **base_options)
    base_flat = model.flat(base_cfg)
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
            config = model.make_config(**{**base_options, **values, "seed": int(seed)})
            runs.append({"name": f"{config_name}-s{seed}", "config_name": config_name, "varied": varied,
                         "values": {k: fmt(v) for k, v in values.items()}, "seed": int(seed), "config": config})
    return runs


def _flat(config) -> dict[str, Any]:
    d = {k: getattr(config, k) for k in cli.flag_names() if not k.startswith("lambda_")}
    d.update({f"lambda_{k}": v for k, v in config.lambdas._asdict().items()})
    return d


def gatenet_options() -> dict[str, str]:
    """GateNet's flat options (``gatejax.cli.flag_names``) -> value kind."""
    return {o: "float" if o.startswith("lambda_") else cli.field_kinds()[o] for o in cli.flag_names()}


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


def train_runs(runs: list[dict[str, Any]], datasets: dict, out: Path, strategy: str, log: Callable[[str], None],
               done: Callable[[dict[str, Any]], None]) -> list[dict[str, Any]]:
    """Train GateNet runs by ``gatejax.driver.train`` (configurations of one program together
    unless ``strategy`` is sequential; finished runs are not retrained) and :func:`score`
    each: ``OUT/runs/<run>/result.json`` and the HParams plugin; ``done(run)`` after each."""
    from gatejax import driver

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
                done(r)
    return results


# ----------------------------------------------------------------------------- models


@dataclasses.dataclass(frozen=True)
class Model:
    """What a sweep trains (the spec's ``model``), and how its runs are scored and reported.

    ``kinds()``: its flat options -> value kind (``gatejax.cli.field_kinds``' kinds);
    ``make_config(**options)``: a run's configuration (:class:`gatejax.cli.UsageError`
    naming the flag), with ``image_size`` and ``batch_size``; ``flat(config)``: its options'
    values (the ablation's centre); ``train(runs, datasets, out, strategy, log, done)`` ->
    one result per run (:func:`train_runs`'s contract); ``length(config)``: a run's share of
    the progress bar, counted in ``unit`` (description, unit). The results' ``overall``
    holds ``metric_keys`` (CSV, plots), ``conclusions`` (key, name) are judged against the
    seed spread, ``label_metrics`` are reported per scene label; ``identity`` are the CSV
    columns after the varied values and the seed; ``columns`` (key, header, format) the
    Markdown table's after config, varied and params, whose metrics ``note`` describes;
    ``required``: options without a default, taken from their first varied value for the
    base configuration when the base lacks them (the corner detector's ``steps``).
    """

    name: str
    title: str
    defaults: dict[str, Any]
    presets: dict[str, dict[str, Any]]
    recipe: str | None
    kinds: Callable[[], dict[str, str]]
    make_config: Callable[..., Any]
    flat: Callable[[Any], dict[str, Any]]
    train: Callable[..., list[dict[str, Any]]]
    length: Callable[[Any], int]
    unit: tuple[str, str]
    metric_keys: tuple[str, ...]
    conclusions: tuple[tuple[str, str], ...]
    label_metrics: tuple[str, ...]
    identity: tuple[str, ...]
    columns: tuple[tuple[str, str, str], ...]
    note: str
    required: tuple[str, ...] = ()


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


def models() -> dict[str, Model]:
    """The models a sweep trains, by name."""
    from gatejax.corners.sweep import CORNERS

    return {m.name: m for m in (GATENET, CORNERS)}


def model_of(spec: dict[str, Any], where: str = "") -> Model:
    """The :class:`Model` of a spec (its ``model``, default GateNet); ``where`` prefixes the error."""
    name = spec.get("model", GATENET.name)
    known = models()
    if name not in known:
        raise cli.UsageError(f"{where}unknown model {name!r}; expected one of {', '.join(known)}")
    return known[name]


def field_error(option: str, model: Model, where: str, unknown: str) -> cli.UsageError:
    """The error for an option ``model`` does not have: another model's field is named as
    such, any other is ``unknown``."""
    for other in models().values():
        if other is not model and option in other.kinds():
            hint = " (use steps)" if option == "epochs" and "steps" in model.kinds() else ""
            return cli.UsageError(f"{where}{option} is a {other.title} field; it does not apply to model "
                                  f"{model.name}{hint}")
    return cli.UsageError(f"{where}{unknown}")
