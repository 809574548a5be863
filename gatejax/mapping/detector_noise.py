"""The measurement noise of a trained detector, fitted to its own errors (for the gate-map EKF).

The EKF's default noise (``gatejax.mapping.ekf.default_noise``: 2 px, 0.1 m, 0.08 rad) is the
oracle detector's. A trained GateNet errs far more (the shipped 3x4 model: 5-8 px, 0.3-1 m
and 0.2-0.5 rad rms, growing with the distance), so with the oracle's ``R`` the filter is
overconfident and a chi-square outlier gate rejects most good detections. Here the noise
is measured instead, on labelled images the network was not trained on (the validation
split of its training data; never the test split that scores it):

* :func:`matched_errors` -- the errors of the detections that fall in a ground-truth gate
  cell (confidence above the decode threshold): raw output minus label, per channel
  ``[cx_px, cy_px, distance_m, yaw_rad]`` (yaw wrapped modulo pi), with the measured and
  the true distance, and the back-projected 3-D position error in the optical frame.
* :func:`fit` -- per bin of the *measured* distance (what the filter knows), the bias and
  the standard deviation of each channel: ``rms`` (root mean square about zero, the bias
  and the tails included: the default) or ``robust`` (1.4826 x the median absolute
  deviation about the median: the core of the distribution only).
* :func:`flight_errors`, :func:`correlation_time` -- the errors of consecutive frames of a
  flight are not independent (the network sees nearly the same image 50 times a second):
  their integrated autocorrelation time per channel, measured on a calibration flight
  (:func:`calibration_track`, another room), which :func:`load` turns into an inflation
  of ``R`` for a given frame rate.
* :func:`second_gate_px`, :func:`fit_crowding` -- a grid network reports one gate per
  cell; where two gates meet in the image its output blends them. Per bin of the distance
  from a detection to the second-nearest labelled gate centre, how much larger its errors
  are than those of detections with no other gate in the image; the crowding radius is
  where they stop being :data:`CROWD_FACTOR` times larger. The filter then fuses no
  detection with two or more predicted gates within that radius
  (``gatejax.mapping.ekf.crowded_detections``; :func:`crowd_radius_px` reads it back, 0 from a
  file without one).
* :func:`to_json` / :func:`load` -- the fitted table as ``detector_noise.json`` next to the
  checkpoint (:func:`default_path`), and back as a ``gatejax.mapping.ekf.FittedNoise``; :func:`load`
  refuses a file fitted for another checkpoint step, grid or input size.

``experiments.fit_detector_noise`` runs this for a checkpoint; ``experiments.track
--checkpoint`` and ``experiments.calibrate --study pipeline --checkpoint`` use the file.
numpy on the host; no printing.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable

import jax.numpy as jnp
import numpy as np

from gatejax.detectors.gatenet.encoding import CONF, DIST, X_OFF, Y_OFF, YAW, YAW_PERIOD_RAD, cell_size
from gatejax.geometry import fisheye
from gatejax.mapping import ekf

FILE = "detector_noise.json"
FORMAT = "gatejax-detector-noise-1"
CHANNELS = ("cx_px", "cy_px", "distance_m", "yaw_rad")
ESTIMATORS = ("rms", "robust")
# bins of the measured distance (m); the last is open
DEFAULT_EDGES_M = (0.0, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 13.0, math.inf)
MIN_PER_BIN = 30
# bins (px) of the distance from a detection to the second-nearest gate centre; the last is open
DEFAULT_CROWD_EDGES_PX = (0.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 50.0, 60.0, 80.0, 120.0, math.inf)
# a bin is crowded when a position channel's rms error (in fitted stds) is this many times
# that of the detections alone in their image
CROWD_FACTOR = 1.5
CROWD_CHANNELS = CHANNELS[:3]  # the position channels (the yaw does not move the gate)


class NoiseFileError(ValueError):
    """A missing, malformed or mismatched ``detector_noise.json`` (the message names it)."""


def default_path(checkpoint: str | Path) -> Path:
    """Where the noise of ``checkpoint`` lives: ``<checkpoint>/detector_noise.json``, or the
    run folder's when ``checkpoint`` is a ``best``/``latest``/step folder inside a run."""
    checkpoint = Path(checkpoint)
    if checkpoint.name in ("best", "latest") or checkpoint.name.isdigit():
        return checkpoint.parent / FILE
    return checkpoint / FILE


def matched_errors(pred: np.ndarray, target: np.ndarray, threshold: float, image_size: tuple[int, int],
                   camera: fisheye.Camera | None = None, gate_centers_px: np.ndarray | None = None,
                   gate_mask: np.ndarray | None = None) -> dict[str, Any]:
    """Errors of the detections in ground-truth gate cells.

    Args:
      pred, target: ``(N, R, C, 5)`` network outputs and encoded labels.
      threshold: decode threshold (a cell detects when its confidence is above it).
      image_size: ``(W, H)`` of the network input.
      camera: if given, also the back-projected 3-D position error (optical frame, m).
      gate_centers_px, gate_mask: ``(N, G, 2)`` and ``(N, G)``, every labelled gate of each
        image (the targets keep only the nearest of a cell); if given, also
        ``second_gate_px`` (:func:`second_gate_px` of each detection).

    Returns:
      ``errors (M, 4)`` raw minus label ``[cx_px, cy_px, distance_m, yaw_rad]`` (yaw wrapped
      to ``[-pi/2, pi/2]``), ``measured_distance_m (M,)``, ``true_distance_m (M,)``,
      ``center_px (M, 2)`` of the detections, ``position_error_m (M, 3)`` (with a camera),
      ``second_gate_px (M,)`` (with the gates), and the cell counts ``gate_cells``,
      ``matched`` (detected gate cells), ``false_positive_cells`` (detections in cells
      without a gate) and ``images``.
    """
    pred = np.asarray(pred, np.float64)
    target = np.asarray(target, np.float64)
    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[-1] != 5:
        raise ValueError(f"pred and target must both be (N, R, C, 5), got {pred.shape} and {target.shape}")
    rows, cols = pred.shape[1:3]
    cell_w, cell_h = cell_size((rows, cols), tuple(image_size))
    gate = target[..., CONF] > 0.5
    detected = pred[..., CONF] > threshold
    hit = gate & detected
    n_img, r, c = np.nonzero(hit)
    p, t = pred[hit], target[hit]
    d_yaw = p[:, YAW] - t[:, YAW]
    errors = np.stack([(p[:, X_OFF] - t[:, X_OFF]) * cell_w, (p[:, Y_OFF] - t[:, Y_OFF]) * cell_h,
                       p[:, DIST] - t[:, DIST],
                       d_yaw - YAW_PERIOD_RAD * np.round(d_yaw / YAW_PERIOD_RAD)], -1)
    def centres(v):
        return np.stack([(c + v[:, X_OFF]) * cell_w, (r + v[:, Y_OFF]) * cell_h], -1)

    out = {"errors": errors, "measured_distance_m": p[:, DIST], "true_distance_m": t[:, DIST],
           "center_px": centres(p), "gate_cells": int(gate.sum()), "matched": int(hit.sum()),
           "false_positive_cells": int((detected & ~gate).sum()), "images": int(pred.shape[0])}
    if gate_centers_px is not None:
        out["second_gate_px"] = second_gate_px(centres(p), np.asarray(gate_centers_px)[n_img],
                                               np.asarray(gate_mask, bool)[n_img])
    if camera is not None:
        pts_p, _ = fisheye.backproject(camera, jnp.asarray(centres(p)), jnp.asarray(p[:, DIST]))
        pts_t, _ = fisheye.backproject(camera, jnp.asarray(centres(t)), jnp.asarray(t[:, DIST]))
        out["position_error_m"] = np.asarray(pts_p, np.float64) - np.asarray(pts_t, np.float64)
    return out


def _std(x: np.ndarray, estimator: str) -> float:
    if estimator == "rms":
        return float(np.sqrt(np.mean(x * x)))
    if estimator == "robust":
        med = np.median(x)
        return float(1.4826 * np.median(np.abs(x - med)))
    raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")


def fit(errors: np.ndarray, measured_distance_m: np.ndarray, edges_m: Iterable[float] = DEFAULT_EDGES_M,
        estimator: str = "rms", min_per_bin: int = MIN_PER_BIN,
        position_error_m: np.ndarray | None = None) -> list[dict[str, Any]]:
    """Per bin of the measured distance: ``n``, the knot (median measured distance), and per
    channel ``bias`` and ``std`` (:data:`ESTIMATORS`); with ``position_error_m``, the 3-D
    error's median, mean and 90th percentile. A bin with fewer than ``min_per_bin``
    errors is merged into the next (the last into the one before).

    Raises ``ValueError`` when fewer than ``min_per_bin`` errors are given in all.
    """
    errors = np.asarray(errors, np.float64)
    dist = np.asarray(measured_distance_m, np.float64)
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    edges = [float(e) for e in edges_m]
    if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f"distance bin edges must be increasing, at least two, got {edges}")
    if len(errors) < min_per_bin:
        raise ValueError(f"only {len(errors)} matched detections; need at least {min_per_bin} to fit the noise")
    # merge sparse bins
    groups: list[list[float]] = []
    lo = edges[0]
    for hi in edges[1:]:
        n = int(np.sum((dist >= lo) & (dist < hi)))
        if n >= min_per_bin or hi == edges[-1]:
            groups.append([lo, hi])
            lo = hi
    if len(groups) > 1 and np.sum((dist >= groups[-1][0]) & (dist < groups[-1][1])) < min_per_bin:
        last = groups.pop()
        groups[-1][1] = last[1]
    bins = []
    for lo, hi in groups:
        sel = (dist >= lo) & (dist < hi)
        e = errors[sel]
        row = {"lo_m": lo, "hi_m": hi, "n": int(sel.sum()), "knot_m": float(np.median(dist[sel])),
               "bias": {ch: float(np.mean(e[:, j])) for j, ch in enumerate(CHANNELS)},
               "std": {ch: _std(e[:, j], estimator) for j, ch in enumerate(CHANNELS)}}
        if position_error_m is not None:
            norm = np.linalg.norm(np.asarray(position_error_m)[sel], axis=-1)
            row["position_error_m"] = {"median": float(np.median(norm)), "mean": float(norm.mean()),
                                       "p90": float(np.percentile(norm, 90))}
        bins.append(row)
    return bins


# ------------------------------------------------------------------------ crowding


def second_gate_px(center_px: np.ndarray, gate_centers_px: np.ndarray, gate_mask: np.ndarray) -> np.ndarray:
    """``(M,)`` distance (px) from each detection's centre ``center_px (M, 2)`` to the
    second-nearest of its image's gates ``gate_centers_px (M, G, 2)`` (``gate_mask (M, G)``):
    the statistic ``gatejax.mapping.ekf.crowded_detections`` thresholds (there with the predicted
    map). ``inf`` when the image has fewer than two gates."""
    d = np.linalg.norm(np.asarray(gate_centers_px, np.float64) - np.asarray(center_px, np.float64)[:, None],
                       axis=-1)
    d = np.where(np.asarray(gate_mask, bool), d, np.inf)
    if d.shape[1] < 2:
        return np.full(len(d), np.inf)
    return np.sort(d, axis=1)[:, 1]


def fit_crowding(z: np.ndarray, second_px: np.ndarray, edges_px: Iterable[float] = DEFAULT_CROWD_EDGES_PX,
                 factor: float = CROWD_FACTOR, min_per_bin: int = MIN_PER_BIN) -> dict[str, Any]:
    """The crowding radius of a detector.

    Args:
      z: ``(M, 3)`` errors of the position channels :data:`CROWD_CHANNELS` in units of the
        fitted std at each detection's measured distance.
      second_px: ``(M,)`` :func:`second_gate_px` of each detection (``inf``: alone).
      edges_px: bins of ``second_px``, increasing (the last may be ``inf``).
      factor: a bin is crowded when, in some position channel, its rms ``z`` is more than
        ``factor`` times that of the detections alone in their image.
      min_per_bin: a bin with fewer detections is not judged (it neither extends nor ends
        the run below).

    Returns:
      ``{"radius_px", "factor", "alone": {"n", "rms_z": {channel: v}}, "bins": [{"lo_px",
      "hi_px", "n", "ratio": {channel: v}}]}``; ``radius_px`` is the upper edge of the run of
      crowded bins that starts at the smallest judged distance (0: the nearest judged bin
      is not crowded, the detector does not blend gates measurably). Raises ``ValueError``
      when fewer than ``min_per_bin`` detections are alone, or the edges are not increasing.
    """
    z = np.asarray(z, np.float64)
    second = np.asarray(second_px, np.float64)
    edges = [float(e) for e in edges_px]
    if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f"crowding bin edges must be increasing, at least two, got {edges}")
    if z.ndim != 2 or z.shape[1] != len(CROWD_CHANNELS) or len(second) != len(z):
        raise ValueError(f"z must be (M, {len(CROWD_CHANNELS)}) and second_px (M,), got {z.shape}, "
                         f"{second.shape}")
    alone = np.isinf(second)
    if alone.sum() < min_per_bin:
        raise ValueError(f"only {int(alone.sum())} detections alone in their image; need at least "
                         f"{min_per_bin} to fit the crowding")
    rms_alone = np.sqrt(np.mean(z[alone] ** 2, axis=0))
    bins, radius, run_open = [], 0.0, True
    for lo, hi in zip(edges, edges[1:]):
        sel = (second >= lo) & (second < hi)
        n = int(sel.sum())
        ratio = np.sqrt(np.mean(z[sel] ** 2, axis=0)) / rms_alone if n else np.full(len(CROWD_CHANNELS), np.nan)
        bins.append({"lo_px": lo, "hi_px": hi, "n": n,
                     "ratio": {ch: float(v) for ch, v in zip(CROWD_CHANNELS, ratio)}})
        if n < min_per_bin or math.isinf(hi) or not run_open:
            continue
        if np.max(ratio) > factor:
            radius = hi
        else:
            run_open = False
    return {"radius_px": radius, "factor": float(factor),
            "alone": {"n": int(alone.sum()), "rms_z": {ch: float(v) for ch, v in zip(CROWD_CHANNELS, rms_alone)}},
            "bins": bins}


def crowd_radius_px(content: dict[str, Any]) -> float:
    """The crowding radius (px) of a loaded ``detector_noise.json`` content; 0 (off) for a
    file without one (crowding not fitted). Raises :class:`NoiseFileError`
    for a malformed one."""
    crowding = content.get("crowding")
    if crowding is None:
        return 0.0
    try:
        radius = float(crowding["radius_px"])
    except (KeyError, TypeError, ValueError) as e:
        raise NoiseFileError(f"malformed crowding in the detector noise file: {e!r}") from None
    if not (math.isfinite(radius) and radius >= 0):
        raise NoiseFileError(f"the crowding radius must be finite and >= 0, got {radius}")
    return radius


# ------------------------------------------------------------- temporal correlation


def calibration_track(seed: int) -> np.ndarray:
    """A track for measuring the errors' correlation over time: ``flight.default_track``
    with every gate moved (0.4 m std horizontally, 0.2 m vertically) and turned (0.2 rad
    std), so it is not the track ``experiments.track`` scores."""
    from gatejax.mapping import flight as fl

    rng = np.random.default_rng(seed)
    gates = fl.default_track().copy()
    gates[:, :2] += rng.normal(0.0, 0.4, (len(gates), 2))
    gates[:, 2] += rng.normal(0.0, 0.2, len(gates))
    gates[:, 3] += rng.normal(0.0, 0.2, len(gates))
    return gates


def flight_errors(pred: np.ndarray, gates_true: np.ndarray, poses: fisheye.Pose, camera: fisheye.Camera,
                  threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Errors of a detector along a flight: ``errors (T, G, 4)`` (raw minus truth, as
    :func:`matched_errors`; NaN where gate ``g`` is not matched in frame ``t``) and the
    measured distance ``(T, G)`` (NaN likewise).

    A gate is matched in a frame when its centre is inside the image, it is the nearest
    such gate in its grid cell (the one the labels would put there) and that cell's
    confidence is above ``threshold``.
    """
    from gatejax.detectors.gatenet import encoding
    from gatejax.mapping import track as tr

    import jax

    pred = np.asarray(pred, np.float64)
    rows, cols = pred.shape[1:3]
    width, height = camera.size
    cell_w, cell_h = cell_size((rows, cols), (width, height))
    center, dist, yaw, _, valid = jax.vmap(lambda g, p: tr.gate_labels(g, p, camera))(
        jnp.asarray(gates_true, jnp.float32), poses)
    center, dist, yaw, valid = (np.asarray(a, np.float64) for a in (center, dist, yaw, valid))
    inside = (valid > 0) & (center[..., 0] >= 0) & (center[..., 0] < width) & (center[..., 1] >= 0) & (
        center[..., 1] < height)
    row, col, _, _ = (np.asarray(a) for a in encoding.gate_cells(jnp.asarray(center), (rows, cols),
                                                                  (width, height)))
    cell = row * cols + col  # (T, G)
    d_in = np.where(inside, dist, np.inf)
    nearer = (cell[:, :, None] == cell[:, None, :]) & (d_in[:, None, :] < d_in[:, :, None])
    winner = inside & ~np.any(nearer, axis=2)
    t_idx = np.arange(len(pred))[:, None]
    p = pred[t_idx, row, col]  # (T, G, 5)
    matched = winner & (p[..., CONF] > threshold)
    d_yaw = p[..., YAW] - yaw
    errors = np.stack([(col + p[..., X_OFF]) * cell_w - center[..., 0],
                       (row + p[..., Y_OFF]) * cell_h - center[..., 1], p[..., DIST] - dist,
                       d_yaw - YAW_PERIOD_RAD * np.round(d_yaw / YAW_PERIOD_RAD)], -1)
    errors = np.where(matched[..., None], errors, np.nan)
    return errors, np.where(matched, p[..., DIST], np.nan)


def correlation_time(z: np.ndarray, max_lag: int) -> tuple[float, np.ndarray]:
    """Integrated autocorrelation time (frames) of per-gate error series ``z (T, G)`` (NaN:
    no measurement): ``tau = 1 + 2 sum_k rho_k``, ``rho_k`` the normalised mean of
    ``z_t z_{t+k}`` over the pairs where both are measured (about zero: a persistent bias
    counts as correlation), summed up to the first negative ``rho_k`` or ``max_lag``.
    Returns ``(tau, rho (max_lag + 1,))``."""
    z = np.asarray(z, np.float64)
    rho = np.full(max_lag + 1, np.nan)
    for k in range(max_lag + 1):
        a, b = z[: len(z) - k], z[k:]
        m = ~np.isnan(a) & ~np.isnan(b)
        if m.sum() < 10:
            break
        rho[k] = np.sum(a[m] * b[m]) / np.sqrt(np.sum(a[m] ** 2) * np.sum(b[m] ** 2))
    tau = 1.0
    for k in range(1, max_lag + 1):
        if not rho[k] > 0:  # negative or not measured
            break
        tau += 2.0 * rho[k]
    return float(tau), rho


def to_noise(bins: list[dict[str, Any]]) -> ekf.FittedNoise:
    """The ``ekf.FittedNoise`` of :func:`fit`'s bins (knots at the bins' median distance)."""
    knots = np.array([b["knot_m"] for b in bins], np.float32)
    std = np.array([[b["std"][ch] for ch in CHANNELS] for b in bins], np.float32)
    return ekf.FittedNoise(jnp.asarray(knots), jnp.asarray(std))


def to_json(bins: list[dict[str, Any]], **provenance: Any) -> dict[str, Any]:
    """The file's content: format, channels, the bins and where they come from (checkpoint,
    step, grid, input size, data, split, threshold, estimator, counts)."""
    def finite(v):
        return v if not (isinstance(v, float) and math.isinf(v)) else None

    clean = [{**b, "lo_m": finite(b["lo_m"]), "hi_m": finite(b["hi_m"])} for b in bins]
    return {"format": FORMAT, "channels": list(CHANNELS), **provenance, "bins": clean}


def load(path: str | Path, step: int | None = None, grid: Iterable[int] | None = None,
         image_size: Iterable[int] | None = None,
         rate_hz: float | None = None) -> tuple[ekf.FittedNoise, dict[str, Any]]:
    """``(noise, content)`` of a ``detector_noise.json``.

    ``step``, ``grid``, ``image_size``: those of the checkpoint it is used with; a file
    fitted for another raises :class:`NoiseFileError` (refit it), as do a missing file,
    bad JSON, another format, or a non-positive or non-finite std.

    ``rate_hz``: the frame rate of the flight the filter runs on. When given and the file
    holds the errors' correlation time ``tau_s`` per channel (measured on a calibration
    flight), each channel's std is multiplied by ``sqrt(max(1, tau_s * rate_hz))``: the
    filter treats its frames as independent, and n frames whose errors stay correlated for
    tau frames hold only about n / tau independent ones (so the variance of their mean is
    tau times what independent frames give). None: the per-frame stds as fitted.
    """
    path = Path(path)
    if not path.is_file():
        raise NoiseFileError(f"no detector noise file {path}")
    try:
        content = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise NoiseFileError(f"{path}: not a readable JSON file: {e}") from None
    if not isinstance(content, dict) or content.get("format") != FORMAT:
        raise NoiseFileError(f"{path}: not a detector noise file (format {FORMAT!r} expected)")
    for key, want in (("step", step), ("grid", grid), ("image_size", image_size)):
        if want is None:
            continue
        have = content.get(key)
        want = int(want) if key == "step" else [int(v) for v in want]
        if have != want:
            raise NoiseFileError(f"{path} was fitted for {key} {have}, but the checkpoint has {want}; "
                                 "refit it (python -m experiments.fit_detector_noise --checkpoint ...)")
    try:
        bins = content["bins"]
        knots = np.array([float(b["knot_m"]) for b in bins])
        std = np.array([[float(b["std"][ch]) for ch in CHANNELS] for b in bins])
    except (KeyError, TypeError, ValueError) as e:
        raise NoiseFileError(f"{path}: malformed bins: {e!r}") from None
    if len(knots) == 0 or not np.all(np.isfinite(std)) or np.any(std <= 0):
        raise NoiseFileError(f"{path}: the stds must be finite and > 0 in at least one bin")
    if np.any(np.diff(knots) <= 0):
        raise NoiseFileError(f"{path}: the bins' distances must increase")
    if rate_hz is not None and content.get("correlation") is not None:
        try:
            tau_s = np.array([float(content["correlation"]["tau_s"][ch]) for ch in CHANNELS])
        except (KeyError, TypeError, ValueError) as e:
            raise NoiseFileError(f"{path}: malformed correlation: {e!r}") from None
        if not np.all(np.isfinite(tau_s)) or np.any(tau_s < 0):
            raise NoiseFileError(f"{path}: the correlation times must be finite and >= 0")
        std = std * np.sqrt(np.maximum(1.0, tau_s * float(rate_hz)))[None, :]
    return ekf.FittedNoise(jnp.asarray(knots, jnp.float32), jnp.asarray(std, jnp.float32)), content


def crowding_for_checkpoint(checkpoint: str | Path, choice: str | None = None, off: bool = False) -> tuple[float, str]:
    """``(radius_px, description)`` of the crowding rule for a checkpoint's detections, from
    the same file as :func:`for_checkpoint` (``choice`` likewise): 0 for the oracle's R, a
    file without a fitted radius, or ``off`` (the scripts' ``--no-crowding``). Call it after
    :func:`for_checkpoint` has checked the file."""
    if off:
        return 0.0, "fused like any other (--no-crowding)"
    if choice == "oracle":
        return 0.0, "off (the oracle's noise)"
    path = default_path(checkpoint) if choice is None else Path(choice)
    try:
        content = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise NoiseFileError(f"{path}: not a readable JSON file: {e}") from None
    radius = crowd_radius_px(content)
    if content.get("crowding") is None:
        return 0.0, f"off ({path} holds no crowding radius; refit it to measure one)"
    if radius == 0:
        return 0.0, f"off (fitted radius 0 in {path}: the network does not blend gates measurably)"
    return radius, (f"detections with two or more predicted gates within {radius:g} px are not fused "
                    f"(fitted on {content.get('data')} {content.get('split')}: {path})")


def for_checkpoint(checkpoint: str | Path, net, choice: str | None = None, threshold: float | None = None,
                   rate_hz: float | None = None) -> tuple[ekf.FittedNoise | None, str, str | None]:
    """``(noise, description, warning)``: the filter's R for the detections of ``net``
    (``gatejax.detectors.gatenet.inference.load(checkpoint)``), as the scripts choose it.

    ``choice``: None for :func:`default_path` of the checkpoint, a file, or ``"oracle"``
    (noise None: ``ekf.default_noise``). ``rate_hz``: the flight's frame rate for the
    correlation inflation (:func:`load`; None: per-frame stds). ``warning``: a line to show
    when the file was fitted at another decode threshold than ``threshold`` (None: the
    config's), or at another fusion ``support`` than the detector's ``detector.json``. Raises :class:`NoiseFileError` (saying how to make the file when the
    default one is missing).
    """
    if choice == "oracle":
        return None, "the oracle's (ekf.default_noise), not fitted to this network", None
    path = default_path(checkpoint) if choice is None else Path(choice)
    if choice is None and not path.is_file():
        raise NoiseFileError(
            f"{checkpoint} has no fitted detector noise ({path}); fit it with python -m "
            f"experiments.fit_detector_noise --checkpoint {checkpoint} (on validation data), "
            f"or pass --detector-noise oracle for the oracle's R")
    grid = getattr(net, "grid", None) or net.config.grid  # a gatejax.detectors.Detector, or inference.load's
    size = getattr(net, "image_size", None) or net.config.image_size
    own = getattr(net, "threshold", None) or net.config.threshold
    noise, content = load(path, net.step, grid, size, rate_hz)
    used = float(own if threshold is None else threshold)
    warnings = []
    if abs(used - float(content.get("threshold", used))) > 1e-9:
        warnings.append(f"{path} was fitted at threshold {content['threshold']:g}; decoding at {used:g}")
    support = (getattr(net, "settings", None) or {}).get("support", 0)  # a corner UNet's (detector.json)
    if content.get("support", 0) != support:  # files fitted before support existed: 0
        warnings.append(f"{path} was fitted at support {content.get('support', 0)}; the detector's is {support}")
    warning = "; ".join(warnings) or None
    corr = content.get("correlation")
    if rate_hz is None or corr is None:
        how = "per-frame stds, frames treated as independent"
    else:
        how = ("stds x sqrt(correlation time x rate): "
               + ", ".join(f"{ch} {corr['tau_s'][ch]:.2f} s" for ch in CHANNELS))
    return noise, (f"fitted to the network's errors ({path}: {content.get('estimator')} on "
                   f"{content.get('images')} images of {content.get('data')} {content.get('split')}; "
                   f"{how})"), warning
