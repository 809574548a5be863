"""Sweeps: a base configuration plus lists of values of any field of a model (an edge module).

A *spec* is ``{"samples", "seeds", "mode", "recipe", "data", "data_seed", "strategy", "out",
"base": {option: value}, "vary": {option: [values]}}`` (and ``"model"``, default ``gatenet``)
with the flat options of the spec's model. What a sweep trains is a
:class:`~gatejax.training.sweep_model.Model` of a family's sweep module: :data:`GATENET`
(:mod:`gatejax.detectors.gatenet.sweep`: TrainConfig's fields, ``lambda_<name>`` for the
lambdas, ``arch`` for the Table I families, each trained as its own compiled program) or ``corners`` (:mod:`gatejax.detectors.corners.sweep`). :func:`build_runs` turns a
spec into runs (``ablation``: one field at a time around the base; ``grid``: the product) and
:func:`load_spec_file` reads it from YAML/JSON (errors name file and key). Reports are in
``gatejax.sweep_report``."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

from gatejax import cli
from gatejax.detectors.corners.sweep import CORNERS
from gatejax.detectors.gatenet.sweep import (DEFAULTS, GATENET, METRIC_KEYS, PRESETS, gatenet_options, log_hparams,
                                             score, train_runs)
from gatejax.training.sweep_model import Model, fmt
from gatejax.training.sweep_model import short as _short

__all__ = ["CORNERS", "DEFAULTS", "GATENET", "METRIC_KEYS", "PRESETS", "SWEEP_KEYS", "Model", "build_runs",
           "choose_strategy", "field_error", "fmt", "gatenet_options", "load_spec_file", "log_hparams", "merge",
           "model_of", "models", "score", "train_runs"]

SWEEP_KEYS = ("samples", "seeds", "mode", "recipe", "data", "data_seed", "strategy", "out", "model")


def load_spec_file(path: Path, model: str | None = None) -> dict[str, Any]:
    """A sweep spec from a YAML or JSON file (see the module docstring); errors name file and key.

    Its fields are those of ``model`` (a name of :func:`models`), else of the file's own
    ``model`` key, else GateNet's.
    """
    doc = cli.read_mapping(path, "sweep file")
    if "family" in doc:  # the spelling of --family
        if "model" in doc:
            raise cli.UsageError(f"{path}: give model or family, not both")
        doc = {("model" if k == "family" else k): v for k, v in doc.items()}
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
                    spec["vary"][k] = [cli.coerce_value(k, x, f"{path}: vary.{k}", kinds[k]) for x in v]
                else:
                    spec["base"][k] = cli.coerce_value(k, v, f"{path}: base.{k}", kinds[k])
        elif key in kinds:  # a field at the top level: a list varies it, a value sets the base
            if isinstance(value, list) and not (key in ("grid", "image_size", "lr_boundaries", "lr_multipliers")
                                                and value and not isinstance(value[0], (list, str))):
                if not value:
                    raise cli.UsageError(f"{path}: {key} must be a non-empty list of values")
                spec["vary"][key] = [cli.coerce_value(key, x, f"{path}: {key}", kinds[key]) for x in value]
            else:
                spec["base"][key] = cli.coerce_value(key, value, f"{path}: {key}", kinds[key])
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
    from gatejax.detectors.gatenet.train import RECIPES

    from gatejax.detectors.gatenet.train import DEFAULT_RECIPE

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


def choose_strategy(requested: str, backend: str) -> str:
    """``auto``: sequential on CPU (fastest measured here, ``benchmarks/sweep.py``), vmap elsewhere."""
    if requested != "auto":
        return requested
    return "sequential" if backend == "cpu" else "vmap"


def models() -> dict[str, Model]:
    """The models a sweep trains, by name."""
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
