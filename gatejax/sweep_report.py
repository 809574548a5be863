"""Sweep reports: CSV rows, the Markdown table (mean +- std over seeds; GateNet: Table I per label), plots.

The columns and metrics are the sweep's model's (``gatejax.sweep.Model``; GateNet's by default)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from gatejax.sweep import GATENET, Model, fmt, model_of


def flatten(result: dict[str, Any], keys: list[str], model: Model = GATENET) -> dict[str, Any]:
    """One CSV row: identity, varied values, overall metrics, then (GateNet) E_c/E_d/E_theta per scene label."""
    row = {k: result.get(k) for k in ("name", "config", "varied", *keys, "seed", *model.identity)}
    for k in model.metric_keys:
        row[k] = result["overall"].get(k)
    for label, m in result["labels"].items():
        for k in model.label_metrics:
            row[f"{label}_{k}"] = m.get(k)
    return row


def _num(v) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return math.nan
    return v


def aggregate(results: list[dict[str, Any]], keys: list[str], model: Model = GATENET) -> list[dict[str, Any]]:
    """Mean and standard deviation over seeds per configuration (std = 0 with one seed)."""
    groups: dict[str, list[dict]] = {}
    for r in results:
        groups.setdefault(r["config"], []).append(flatten(r, keys, model))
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


def write_csv(path: Path, results: list[dict[str, Any]], keys: list[str], model: Model = GATENET) -> None:
    rows = [flatten(r, keys, model) for r in results]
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
    """``results.md`` of the spec's model: the mean ± std table, (GateNet) Table I per scene
    label and the conclusions; returns its text."""
    from gatejax import metrics as gm

    model = model_of(spec)
    aggs = aggregate(results, keys, model)
    base = {k: v for k, v in spec["base"].items()}
    lines = [
        f"# {model.title[:1].upper()}{model.title[1:]} sweep", "",
        f"Data: {info['data']} ({info['n_train']} train / {info['n_val']} val / {info['n_test']} test). "
        f"Recipe {spec['recipe']}, base {json.dumps({k: fmt(v) for k, v in base.items()})}, mode {spec['mode']}, "
        f"seeds {list(spec['seeds'])}. Strategy: {info['strategy']} on {info['machine']}. "
        f"{model.note} Values are mean ± std over seeds.", "",
        "| config | varied | params | " + " | ".join(header for _, header, _ in model.columns) + " |",
        "|---|---|---|" + "---|" * len(model.columns),
    ]
    for a in aggs:
        lines.append(f"| {a['config']} | {a['varied']} | {a['params']:,} | "
                     + " | ".join(_pm(a, key, form) for key, _, form in model.columns) + " |")
    if model.label_metrics:
        labels = gm.label_order(label for r in results for label in r["labels"])
        lines += ["", "Per scene label, E_c / E_d / E_θ (Table I layout):", "",
                  "| config | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
        for a in aggs:
            cells = [" / ".join(_pm(a, f"{l}_{k}", "{:.2f}") for k in model.label_metrics) for l in labels]
            lines.append(f"| {a['config']} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    found = format_conclusions(conclusions(results, model.conclusions), model.conclusions)
    if found:
        text += "\n" + found
    path.write_text(text)
    return text


def _order_key(value: str):
    parts = value.replace("x", ",").split(",")
    try:
        return (0, float(np.prod([float(p) for p in parts])))
    except ValueError:
        return (1, value)


def write_plots(plot_dir: Path, results: list[dict[str, Any]], keys: list[str], model: Model = GATENET) -> list[Path]:
    """PNG plots: each metric against each varied field (the others at the base)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_dir.mkdir(parents=True, exist_ok=True)
    aggs = aggregate(results, keys, model)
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
        fig, axs = plt.subplots(1, len(model.metric_keys), figsize=(3.2 * len(model.metric_keys), 3.0))
        for ax, metric in zip(axs, model.metric_keys):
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


def conclusions(results: list[dict[str, Any]], metrics: tuple[tuple[str, str], ...] = GATENET.conclusions
                ) -> dict[str, Any]:
    """Which differences from the reference configuration exceed the seed spread.

    The reference is the ablation's ``base`` configuration (in grid mode: the first one).
    For every other configuration and overall metric of ``metrics`` ((key, name) pairs; the
    model's ``conclusions``): the difference of the means over
    seeds, and whether it is larger than the spread (max - min over seeds) of either
    configuration. With one seed per configuration there is no spread to compare with and
    every difference is reported as unjudged (``beyond`` None).

    Returns ``{"reference", "seeds", "rows": [{"config", "varied", metric: {"diff", "spread",
    "beyond"}}]}``.
    """
    groups: dict[str, list[dict]] = {}
    varied: dict[str, str] = {}
    for r in results:
        groups.setdefault(r["config"], []).append(r)
        varied[r["config"]] = r["varied"]
    if not groups:
        return {"reference": None, "seeds": 0, "rows": []}
    ref = next((c for c, v in varied.items() if v == "base"), next(iter(groups)))

    def values(config, key):
        vals = np.array([_num(r["overall"].get(key)) for r in groups[config]], np.float64)
        return vals[np.isfinite(vals)]

    seeds = min(len(g) for g in groups.values())
    rows = []
    for config in groups:
        if config == ref:
            continue
        row = {"config": config, "varied": varied[config]}
        for key, _ in metrics:
            a, b = values(config, key), values(ref, key)
            if len(a) == 0 or len(b) == 0:
                row[key] = {"diff": math.nan, "spread": math.nan, "beyond": None}
                continue
            spread = max(float(np.ptp(a)), float(np.ptp(b)))
            diff = float(np.mean(a) - np.mean(b))
            beyond = None if min(len(a), len(b)) < 2 else bool(abs(diff) > spread)
            row[key] = {"diff": diff, "spread": spread, "beyond": beyond}
        rows.append(row)
    return {"reference": ref, "seeds": seeds, "rows": rows}


def format_conclusions(found: dict[str, Any], metrics: tuple[tuple[str, str], ...] = GATENET.conclusions) -> str:
    """Markdown: the differences from the reference, bold where larger than the seed spread."""
    if not found["rows"]:
        return ""
    lines = [f"Differences from `{found['reference']}` (mean over seeds; **bold**: larger than the spread "
             "between seeds of either configuration, i.e. not explained by the seed; plain: within that "
             "spread, i.e. noise at this size):", ""]
    if found["seeds"] < 2:
        lines = [f"Differences from `{found['reference']}`: one seed per configuration, so the seed spread is "
                 "not measured and no difference can be told from noise (use `--seeds 0,1`).", ""]
    lines += ["| config | " + " | ".join(name for _, name in metrics) + " |",
              "|---|" + "---|" * len(metrics)]
    for row in found["rows"]:
        cells = []
        for key, _ in metrics:
            c = row[key]
            if not math.isfinite(c["diff"]):
                cells.append("-")
                continue
            text = f"{c['diff']:+.3f}"
            cells.append(f"**{text}**" if c["beyond"] else text)
        lines.append(f"| {row['config']} | " + " | ".join(cells) + " |")
    beyond = [f"{row['config']} {name}" for row in found["rows"] for key, name in metrics
              if row[key]["beyond"]]
    if found["seeds"] >= 2:
        lines += ["", "Beyond the seed spread: " + (", ".join(beyond) if beyond else
                                                    "nothing: every difference is within noise at this size") + "."]
    return "\n".join(lines) + "\n"
