"""Table I's rows: each family's parameter count beside the paper's, and the text of the whole table.

Pure: counts come from the variables' shapes (:func:`~gatejax.detectors.baselines.param_shapes`,
no initialiser runs). The measured columns (batch-1 latency, and the errors of trained runs on
each data regime) are gathered by :mod:`gatejax.detectors.baselines.trained`;
:func:`format_table` lays them out beside the paper's rows (:data:`PAPER_GATENET`).
"""

from __future__ import annotations

from typing import Any

from gatejax.detectors import baselines


def param_rows(grid: tuple[int, int] = (3, 4), image_size: tuple[int, int] = (160, 120),
               archs: Any = None) -> list[dict[str, Any]]:
    """One row per family of :data:`~gatejax.detectors.baselines.ARCHS` (or of ``archs``): ``arch``, ``title``,
    ``params`` (trainable), ``batch_stats`` (BatchNorm statistics), ``paper_params``,
    ``ratio`` (params / paper), ``within_tolerance`` (``|ratio - 1| <= PARAM_TOLERANCE``), ``paper_fps``."""
    config = _Config(tuple(grid), tuple(image_size))
    rows = []
    for arch, spec in baselines.ARCHS.items():
        if archs is not None and arch not in archs:
            continue
        counts = baselines.count_params(baselines.param_shapes(baselines.build(arch, config), image_size))
        ratio = counts["params"] / spec.paper_params
        rows.append({"arch": arch, "title": spec.title, "params": counts["params"],
                     "batch_stats": counts["batch_stats"], "paper_params": spec.paper_params, "ratio": ratio,
                     "within_tolerance": abs(ratio - 1) <= baselines.PARAM_TOLERANCE, "paper_fps": spec.paper_fps})
    return rows


class _Config:
    def __init__(self, grid, image_size):
        self.grid, self.image_size = grid, image_size


def _human(n: int) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e6 else f"{n / 1e3:.1f}K"


def format_param_table(rows: list[dict[str, Any]], markdown: bool = False) -> str:
    """The rows as a text (or Markdown) table: family, ours, the paper's, ratio, the paper's fps."""
    head = ["family", "params (ours)", "BN stats", "params (paper)", "ours / paper", "fps (paper, TX2)"]
    body = [[r["title"], f"{r['params']:,} ({_human(r['params'])})", f"{r['batch_stats']:,}", _human(r["paper_params"]),
             f"{r['ratio']:.3f}" + ("" if r["within_tolerance"] else " *"), f"{r['paper_fps']:g}"] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
        lines += ["| " + " | ".join(row) + " |" for row in body]
    else:
        widths = [max(len(x) for x in col) for col in zip(head, *body)]
        lines = ["  ".join(x.ljust(w) for x, w in zip(row, widths)).rstrip() for row in [head, *body]]
    if not all(r["within_tolerance"] for r in rows):
        lines.append(f"* outside {baselines.PARAM_TOLERANCE:.0%} of the paper's count (see the family's docstring)")
    return "\n".join(lines)


# Table I of the paper, GateNet on the AU-DR test set (E_c, E_d m, E_theta rad) per scene label,
# keyed by our labels (gatejax.detectors.metrics.TABLE_I_LABELS); the paper gives no precision /
# recall and no errors for the baselines (their parameters and TX2 rates are in ARCHS)
PAPER_GATENET = {"single": (0.02, 0.03, 0.02), "multiple": (0.03, 0.06, 0.03), "occlusion": (0.02, 0.06, 0.02),
                 "partial": (0.02, 0.04, 0.02), "close": (0.02, 0.05, 0.03)}
SAME_LABEL = {"too_close": "close", "too_far": "far"}  # the independent-scene and flight sets' spellings
LABEL_TITLE = {"single": "single gate", "multiple": "multiple gates", "close": "too close", "far": "too far"}


def _num(v, digits: int = 3) -> str:
    return "n/a" if v is None or v != v else f"{v:.{digits}f}"


def _ms(latency: dict[str, Any] | None) -> str:
    if not latency:
        return "not measured"
    if latency.get("median_ms") is None:
        return latency.get("skipped", "not measured")
    return f"{latency['median_ms']:.2f}"


def _text(rows: list[list[str]], markdown: bool) -> str:
    if markdown:
        lines = ["| " + " | ".join(rows[0]) + " |", "|" + "|".join("---" for _ in rows[0]) + "|"]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows[1:]])
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def labels_of(families: list[dict[str, Any]]) -> list[str]:
    """The scene labels of every trained run, in Table I's order, spellings merged (:data:`SAME_LABEL`)."""
    from gatejax.detectors.metrics import label_order

    seen = {SAME_LABEL.get(label, label) for f in families for r in f.get("runs", []) for label in r["labels"]}
    return label_order(seen)


def run_labels(run: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """A run's per-label metrics keyed by the merged spellings of :func:`labels_of`."""
    return {SAME_LABEL.get(label, label): m for label, m in run["labels"].items()}


def format_table(doc: dict[str, Any], markdown: bool = False) -> str:
    """The whole table of ``experiments.table1``: per family its parameters and latencies beside
    the paper's count and rate; per trained run (family x regime) single-gate E_c / E_d / E_theta
    and precision / recall over all labels; then every scene label of every run, GateNet's
    paper row first. ``doc`` is :func:`gatejax.detectors.baselines.trained.table`'s."""
    families = doc["families"]
    head = ["family", "params", "params (paper)", "JAX ms", "ONNX Runtime ms", "fps (paper, TX2)", "runs"]
    rows = [head] + [[f["title"], f"{f['params']:,}", _human(f["paper_params"]), _ms(f["latency"].get("jax")),
                      _ms(f["latency"].get("onnxruntime")), f"{f['paper_fps']:g}",
                      str(len(f["runs"])) if f["runs"] else "not trained"] for f in families]
    out = [_text(rows, markdown)]
    single = ["family", "regime", "run", "step", "test samples", "single E_c", "single E_d", "single E_theta",
              "P (all)", "R (all)"]
    body = [["GateNet (paper)", "AU-DR random split", "Table I", "", "", *(f"{v:.2f}" for v in PAPER_GATENET["single"]),
             "not given", "not given"]]
    for f in families:
        if not f["runs"]:
            body.append([f["title"], "not trained", "", "", "", "", "", "", "", ""])
        for r in f["runs"]:
            one = run_labels(r).get("single")
            errors = [_num(one[k]) for k in ("e_c", "e_d", "e_theta")] if one else ["no single-gate samples"] + [""] * 2
            body.append([f["title"], r["regime"], r["run"], str(r["step"]), str(r["overall"]["n_samples"]), *errors,
                         _num(r["overall"]["precision"]), _num(r["overall"]["recall"])])
    out += ["", "Trained runs (test split, each run's threshold): single-gate errors, precision / recall of all labels",
            _text([single, *body], markdown)]
    labels = labels_of(families)
    if labels:
        head = ["family", "regime"] + [f"{LABEL_TITLE.get(label, label)} E_c/E_d/E_theta P/R" for label in labels]
        body = [["GateNet (paper)", "AU-DR random split"]
                + ["/".join(f"{v:.2f}" for v in PAPER_GATENET[label]) + " (P/R not given)" if label in PAPER_GATENET
                   else "not given" for label in labels]]
        for f in families:
            for r in f["runs"]:
                by = run_labels(r)
                body.append([f["title"], r["regime"]] + [
                    (f"{_num(by[label]['e_c'], 2)}/{_num(by[label]['e_d'], 2)}/{_num(by[label]['e_theta'], 2)} "
                     f"{_num(by[label]['precision'], 2)}/{_num(by[label]['recall'], 2)}") if label in by else "no samples"
                    for label in labels])
        out += ["", "Per scene label (test split)", _text([head, *body], markdown)]
    return "\n".join(out)

