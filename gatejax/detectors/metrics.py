"""Evaluation metrics: paper Eq. 2 (E_c, E_d, E_theta) and gate detection counts.

All functions take grids ``pred`` / ``target`` of shape (N, R, C, 5) (channel order of
``gatejax.detectors.gatenet.encoding``) as NumPy or JAX arrays and compute on the host in float64.

Eq. 2 as the authors compute it: per sample, the absolute errors are summed over the cells
that hold a ground-truth gate (the error is multiplied by the target confidence, whatever
the predicted confidence), then averaged over the N samples of the group, samples without
a gate included (they add 0). E_c adds the x and y offset errors (cell units), E_d is in
metres, E_theta in radians: ``|wrap(theta^ - theta)|`` with the difference wrapped to
``[-pi/2, pi/2]``, the yaw being defined modulo pi (a gate looks the same from front and
back: predicting +1.5 for a true -1.5 is an error of pi - 3 = 0.14, not 3). Eq. 2 writes
the plain difference, the same for any two yaws within pi/2 of each other.

Detection (cell level, at a confidence threshold, default 0.7 as the authors): a cell with
predicted confidence > threshold is a true positive when the target cell holds a gate and a
false positive otherwise; a gate cell without such a detection is a false negative.
``false_negative_pct`` is the percentage of images that hold at least one gate but have no
detection at all (the companion work's definition).
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from gatejax.detectors.gatenet.encoding import CONF, DIST, X_OFF, Y_OFF, YAW, YAW_PERIOD_RAD

DEFAULT_THRESHOLD = 0.7
# Scene labels in the column order of the paper's Table I (with the synthetic set's names
# "close" and "far" for "too close" and "too far"); other labels follow, sorted.
TABLE_I_LABELS = ("single", "multiple", "occlusion", "partial", "close", "too_close", "far", "too_far")


def per_sample(pred: Any, target: Any, threshold: float = DEFAULT_THRESHOLD) -> dict[str, np.ndarray]:
    """Per-sample sums (each (N,)): Eq. 2 errors and detection counts.

    Returns:
      dict with ``e_c``, ``e_d``, ``e_theta`` (Eq. 2 sums over gate cells, the yaw error
      wrapped modulo pi), ``gates`` (gate cells), ``tp``, ``fp``, ``fn`` (cell counts at
      ``threshold``) and ``detections`` (cells above it).
    """
    pred = np.asarray(pred, np.float64)
    target = np.asarray(target, np.float64)
    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[-1] != 5:
        raise ValueError(f"pred and target must both be (N, R, C, 5), got {pred.shape} and {target.shape}")
    gate = target[..., CONF] > 0.5
    # np.where, not a product: a non-finite prediction in a cell without a gate scores 0
    err = np.where(gate[..., None], np.abs(pred - target), 0.0)
    d_yaw = pred[..., YAW] - target[..., YAW]
    wrapped = d_yaw - YAW_PERIOD_RAD * np.round(d_yaw / YAW_PERIOD_RAD)  # encoding.yaw_difference
    err_yaw = np.where(gate, np.abs(wrapped), 0.0)
    detected = pred[..., CONF] > threshold
    axes = (1, 2)
    return {
        "e_c": np.sum(err[..., X_OFF] + err[..., Y_OFF], axis=axes),
        "e_d": np.sum(err[..., DIST], axis=axes),
        "e_theta": np.sum(err_yaw, axis=axes),
        "gates": np.sum(gate, axis=axes),
        "tp": np.sum(detected & gate, axis=axes),
        "fp": np.sum(detected & ~gate, axis=axes),
        "fn": np.sum(~detected & gate, axis=axes),
        "detections": np.sum(detected, axis=axes),
    }


def cell_errors(pred: Any, target: Any) -> np.ndarray:
    """Per cell, ``(..., R, C, 3)``: ``|dx| + |dy|`` (cells), ``|d^ - d|`` (m) and the yaw error
    wrapped modulo pi (rad), as :func:`per_sample` sums them (meaningful in gate cells)."""
    pred = np.asarray(pred, np.float64)
    target = np.asarray(target, np.float64)
    err = np.abs(pred - target)
    d_yaw = pred[..., YAW] - target[..., YAW]
    wrapped = np.abs(d_yaw - YAW_PERIOD_RAD * np.round(d_yaw / YAW_PERIOD_RAD))
    return np.stack([err[..., X_OFF] + err[..., Y_OFF], err[..., DIST], wrapped], -1)


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den > 0 else float("nan")


def aggregate(sums: dict[str, np.ndarray]) -> dict[str, float]:
    """Group metrics from the per-sample sums of :func:`per_sample` (restricted to a group).

    Returns ``n_samples``, ``n_gates``, ``e_c``, ``e_d``, ``e_theta`` (Eq. 2: means over the
    samples), ``precision``, ``recall``, ``false_negative_pct`` and ``tp``/``fp``/``fn``.
    Ratios with a zero denominator are NaN.
    """
    n = int(sums["e_c"].shape[0])
    tp, fp, fn = (int(np.sum(sums[k])) for k in ("tp", "fp", "fn"))
    with_gate = sums["gates"] > 0
    missed = with_gate & (sums["detections"] == 0)
    return {
        "n_samples": n,
        "n_gates": int(np.sum(sums["gates"])),
        "e_c": _ratio(np.sum(sums["e_c"]), n),
        "e_d": _ratio(np.sum(sums["e_d"]), n),
        "e_theta": _ratio(np.sum(sums["e_theta"]), n),
        "precision": _ratio(tp, tp + fp),
        "recall": _ratio(tp, tp + fn),
        "false_negative_pct": 100.0 * _ratio(np.sum(missed), np.sum(with_gate)),
        "tp": tp,
        "fp": fp,
        "fn": fn,
    }


def label_order(labels: Iterable[str]) -> list[str]:
    """Distinct non-empty labels, Table I's columns first, then the rest sorted."""
    present = {str(label) for label in labels if str(label)}
    known = [label for label in TABLE_I_LABELS if label in present]
    return known + sorted(present - set(known))


def _scenes(scene: Any, n: int) -> np.ndarray:
    """``scene`` as ``(n,)`` strings (``""`` for every sample when None); a wrong shape is refused."""
    scene = np.full(n, "", dtype=object) if scene is None else np.asarray(scene).astype(str)
    if scene.shape != (n,):
        raise ValueError(f"scene must have shape ({n},), got {scene.shape}")
    return scene


def evaluate(
    pred: Any, target: Any, scene: Any = None, threshold: float = DEFAULT_THRESHOLD
) -> dict[str, Any]:
    """Eq. 2 errors and detection metrics overall and per scene label.

    Args:
      pred, target: (N, R, C, 5).
      scene: (N,) scene labels (``""`` = unlabelled, counted only in ``overall``), or None.
      threshold: detection confidence threshold.

    Returns:
      ``{"threshold": t, "overall": {...}, "labels": {label: {...}}}`` with the entries of
      :func:`aggregate`; labels in :func:`label_order`.
    """
    sums = per_sample(pred, target, threshold)
    scene = _scenes(scene, sums["e_c"].shape[0])
    labels = {}
    for label in label_order(scene):
        sel = scene == label
        labels[label] = aggregate({k: v[sel] for k, v in sums.items()})
    return {"threshold": float(threshold), "overall": aggregate(sums), "labels": labels}


DISTANCE_BINS_M = (0.0, 1.5, 3.0, 5.0, 8.0, 12.0, math.inf)


def by_distance(pred: Any, target: Any, bins_m: Iterable[float] = DISTANCE_BINS_M,
                threshold: float = DEFAULT_THRESHOLD) -> dict[str, Any]:
    """Where the errors come from: per-gate-cell errors in bins of the true distance.

    Unlike Eq. 2 (sums per sample, averaged over samples), every ground-truth gate cell counts
    once, so bins of different sizes compare. Per bin: ``n`` gate cells, mean ``e_c`` (x + y
    offset error, cells), ``e_d`` (m), ``e_d_rel`` (``|d^ - d| / d``), ``e_theta`` (wrapped,
    rad), ``sign_flips`` (fraction of cells where ``-theta`` is at least 3x closer to the
    prediction than ``theta`` and the error exceeds 0.3 rad: the front/back ambiguity of a
    symmetric gate), ``yaw_slope`` (least-squares slope of predicted on true yaw; 1 is
    unbiased, below 1 the network shrinks its yaws towards 0, as it does when it cannot
    tell the sign) and ``recall`` (the cell's predicted confidence above ``threshold``).
    ``all`` is every gate cell.
    """
    pred = np.asarray(pred, np.float64)
    target = np.asarray(target, np.float64)
    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[-1] != 5:
        raise ValueError(f"pred and target must both be (N, R, C, 5), got {pred.shape} and {target.shape}")
    edges = [float(b) for b in bins_m]
    if len(edges) < 2 or any(b >= a for a, b in zip(edges[1:], edges[:-1])):
        raise ValueError(f"bins_m must be at least two increasing edges, got {edges}")
    gate = target[..., CONF] > 0.5
    p, t = pred[gate], target[gate]
    d = t[:, DIST]

    def wrap(x):
        return x - YAW_PERIOD_RAD * np.round(x / YAW_PERIOD_RAD)

    e_yaw = np.abs(wrap(p[:, YAW] - t[:, YAW]))
    e_flip = np.abs(wrap(p[:, YAW] + t[:, YAW]))

    def summary(sel: np.ndarray) -> dict[str, float]:
        n = int(np.sum(sel))
        if n == 0:
            return {"n": 0}
        ty, py = t[sel, YAW], p[sel, YAW]
        var = float(np.var(ty))
        return {
            "n": n,
            "e_c": float(np.mean(np.abs(p[sel, X_OFF] - t[sel, X_OFF]) + np.abs(p[sel, Y_OFF] - t[sel, Y_OFF]))),
            "e_d": float(np.mean(np.abs(p[sel, DIST] - d[sel]))),
            "e_d_rel": float(np.mean(np.abs(p[sel, DIST] - d[sel]) / np.maximum(d[sel], 1e-6))),
            "e_theta": float(np.mean(e_yaw[sel])),
            "sign_flips": float(np.mean((e_yaw[sel] > 0.3) & (3 * e_flip[sel] <= e_yaw[sel]))),
            "yaw_slope": float(np.mean((ty - ty.mean()) * (py - py.mean())) / var) if var > 1e-12 else float("nan"),
            "recall": float(np.mean(p[sel, CONF] > threshold)),
        }

    out = {"bins_m": edges, "all": summary(np.ones(len(d), bool)), "bins": []}
    for lo, hi in zip(edges[:-1], edges[1:]):
        out["bins"].append({"from_m": lo, "to_m": hi, **summary((d >= lo) & (d < hi))})
    return out


def worst(pred: Any, target: Any, scene: Any = None, threshold: float = DEFAULT_THRESHOLD, n: int = 10,
          label: str | None = None) -> dict[str, Any]:
    """Whether a group's Eq. 2 distance error is decided by a few images: its samples ranked by their
    ``e_d`` (the sum over their gate cells of ``|d^ - d|``, a missed gate's cell counting its
    prediction's distance as any other), largest first.

    Returns ``{"label", "n_samples", "e_d" (mean), "e_d_median", "share" (of the group's summed
    e_d carried by the ``n`` listed), "samples": [...]}``, each sample ``index`` (into ``pred``),
    ``scene``, ``e_d`` and its gate ``cells``: ``row``, ``col``, ``distance_m`` (true),
    ``predicted_m``, ``confidence`` and ``detected`` (above ``threshold``). ``label``: only samples
    of that scene label (None: all).
    """
    pred = np.asarray(pred, np.float64)
    target = np.asarray(target, np.float64)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    sums = per_sample(pred, target, threshold)
    scene = _scenes(scene, sums["e_c"].shape[0])
    members = np.flatnonzero(scene == label) if label is not None else np.arange(len(scene))
    e_d = sums["e_d"][members]
    order = members[np.argsort(-e_d, kind="stable")[:n]]
    samples = []
    for i in order:
        cells = np.argwhere(target[i][..., CONF] > 0.5)
        samples.append({"index": int(i), "scene": str(scene[i]), "e_d": float(sums["e_d"][i]), "cells": [
            {"row": int(r), "col": int(c), "distance_m": float(target[i, r, c, DIST]),
             "predicted_m": float(pred[i, r, c, DIST]), "confidence": float(pred[i, r, c, CONF]),
             "detected": bool(pred[i, r, c, CONF] > threshold)} for r, c in cells]})
    summed = float(np.sum(e_d))
    return {"label": label, "n_samples": int(len(members)), "e_d": _ratio(summed, len(members)),
            "e_d_median": float(np.median(e_d)) if len(e_d) else float("nan"),
            "share": _ratio(sum(s["e_d"] for s in samples), summed), "samples": samples}
