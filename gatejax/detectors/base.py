"""The one interface of every gate detector: a grid in GateNet's encoding, and gates per frame.

A :class:`Detector` wraps a trained network of any family (:mod:`gatejax.detectors.gatenet`
and the Table I baselines its driver trains, :mod:`gatejax.detectors.corners`) with what it
needs to run on its own: the input size, the camera it was trained for, GateNet's grid and
the operating threshold. Two calls serve every consumer:

* :meth:`Detector.predict` ``(images) -> (N, R, C, 5)``: GateNet's output encoding
  (``gatejax.detectors.gatenet.encoding``: confidence, x / y offset in the cell, distance m, yaw rad) at the
  network input, so Table I (``gatejax.detectors.metrics``), the EKF (``gatejax.mapping.track``) and the noise
  fit (``gatejax.mapping.detector_noise``) keep their maths whatever the family. A cell is a detection
  where its confidence is above :attr:`Detector.threshold` (the corner families give 1 or 0:
  their threshold is applied inside, to the centre head's peaks);
* :meth:`Detector.detect` ``(frames) -> [[Gate, ...], ...]``: the same detections as a list per
  frame, in the pixels of the frame given (any size: frames are resized to the input with
  ``cv2.INTER_NEAREST``, as the dataset reader does, and the positions mapped back), with the
  gate's corners where the family finds them.

Images are uint8 RGB ``(H, W, 3)`` or ``(N, H, W, 3)`` (OpenCV reads BGR: convert first).
Nothing here prints or writes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np

from gatejax.detectors import baselines
from gatejax.detectors.gatenet import encoding
from gatejax.geometry import fisheye

# batch sizes the networks are compiled for: one frame, a few, a full batch
BUCKETS = (1, 8, 64)


class Gate(NamedTuple):
    """One detected gate in a frame's pixels (OpenCV's convention)."""

    center_px: tuple[float, float]  # the projection of the gate's centre
    distance_m: float  # camera to the gate's centre
    yaw_rad: float  # the gate's yaw relative to the drone's heading, in [-pi/2, pi/2]
    confidence: float  # the grid cell's confidence (1 for a gate placed by its corners)
    cell: tuple[int, int]  # (row, col) of GateNet's grid at the network input
    source: str  # "gatenet", "corners" (PnP on the corners found) or "centres" (the centre head)
    corners_px: tuple | None = None  # ((x, y),) * 4: TL, TR, BR, BL, where source is "corners"
    corners_present: tuple | None = None  # (bool,) * 4: which of the four corners were found

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: lists and floats."""
        d = {"center_px": [float(v) for v in self.center_px], "distance_m": float(self.distance_m),
             "yaw_rad": float(self.yaw_rad), "confidence": float(self.confidence),
             "cell": [int(v) for v in self.cell], "source": self.source}
        if self.corners_px is not None:
            d["corners_px"] = [[float(v) for v in c] for c in self.corners_px]
            d["corners_present"] = [bool(v) for v in self.corners_present]
        return d


class InputError(ValueError):
    """Images a detector cannot take (wrong dtype, shape or channels)."""


def as_frames(images: Any) -> list[np.ndarray]:
    """``images`` (one ``(H, W, 3)`` frame, a batch ``(N, H, W, 3)`` or a sequence of frames of
    any sizes) as a list of uint8 ``(H, W, 3)`` arrays; :class:`InputError` otherwise."""
    if isinstance(images, np.ndarray):
        if images.ndim == 3:
            images = [images]
        elif images.ndim != 4:
            raise InputError(f"images must be (H, W, 3) or (N, H, W, 3), got shape {images.shape}")
    frames = [np.asarray(f) for f in images]
    for f in frames:
        if f.ndim != 3 or f.shape[-1] != 3:
            raise InputError(f"a frame must be (H, W, 3) RGB, got shape {f.shape}")
        if f.dtype != np.uint8:
            raise InputError(f"frames must be uint8 (0-255), got {f.dtype}")
        if min(f.shape[:2]) < 1:
            raise InputError(f"an empty frame: shape {f.shape}")
    return frames


def to_input(frames: list[np.ndarray], size: tuple[int, int]) -> np.ndarray:
    """The frames at the network input ``size = (W, H)`` (nearest resize where needed), stacked."""
    import cv2

    w, h = size
    return np.stack([f if f.shape[:2] == (h, w) else cv2.resize(f, (w, h), interpolation=cv2.INTER_NEAREST)
                     for f in frames]) if frames else np.zeros((0, h, w, 3), np.uint8)


def batched(apply: Callable[[np.ndarray], np.ndarray], images: np.ndarray) -> np.ndarray:
    """``apply`` over ``images`` in batches of :data:`BUCKETS` sizes (padded with zeros), so a
    network compiles for three shapes whatever the number of images."""
    outs = []
    start = 0
    while start < len(images):
        left = len(images) - start
        size = next((b for b in BUCKETS if b >= left), BUCKETS[-1])
        chunk = images[start:start + size]
        n = len(chunk)
        if n < size:
            chunk = np.concatenate([chunk, np.zeros((size - n, *chunk.shape[1:]), chunk.dtype)])
        outs.append(np.asarray(apply(chunk))[:n])
        start += n
    return np.concatenate(outs) if outs else np.zeros((0,), np.float32)


@dataclass
class Detector:
    """A loaded detector (:func:`gatejax.detectors.load`); the family's functions do the work.

    ``settings`` is what ``detector.json`` beside the weights says (or the family's
    defaults): ``threshold`` and the family's own keys (``min_corners`` for the corner
    families), and optionally ``mapping_threshold``: the operating point for the gate-map
    filter (:attr:`mapping_threshold`). ``params`` counts the network's parameters.
    """

    name: str
    family: str
    path: Path
    step: int
    image_size: tuple[int, int]
    grid: tuple[int, int]
    camera: fisheye.Camera
    camera_note: str | None
    threshold: float
    params: int
    variables: dict[str, Any]
    config: Any
    settings: dict[str, Any]
    meta: dict[str, Any] = field(repr=False, default_factory=dict)
    # (images (N, H, W, 3) uint8 at the input, threshold) -> (grid (N, R, C, 5), per-image extras)
    _run: Callable[[np.ndarray, float], tuple[np.ndarray, list]] | None = field(repr=False, default=None)

    def describe(self) -> str:
        """One line: name, family, parameters, input, grid, threshold."""
        return (f"{self.name}: {FAMILY_TITLES.get(self.family, self.family)}, {self.params:,} parameters, "
                f"input {self.image_size[0]}x{self.image_size[1]}, grid {self.grid[0]}x{self.grid[1]}, "
                f"threshold {self.threshold:g}")

    @property
    def mapping_threshold(self) -> float:
        """The decode threshold the gate-map filter uses by default (``experiments.track``,
        ``calibrate --study pipeline``, ``fit_detector_noise``): ``detector.json``'s
        ``mapping_threshold``, else :attr:`threshold`. A filter fusing 50 frames a second
        wants fewer, surer detections than a one-image score does."""
        return float(self.settings.get("mapping_threshold", self.threshold))

    def _threshold(self, threshold: float | None) -> float:
        t = self.threshold if threshold is None else float(threshold)
        if not 0.0 < t < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {t}")
        return t

    def predict(self, images: Any, threshold: float | None = None) -> np.ndarray:
        """GateNet's grid ``(N, R, C, 5)`` of ``images`` (module docstring); a frame of another
        size than the input is resized to it."""
        frames = as_frames(images)
        grid, _ = self._run(to_input(frames, self.image_size), self._threshold(threshold))
        return grid

    def detect(self, frames: Any, threshold: float | None = None) -> list[list[Gate]]:
        """The gates of every frame, positions in that frame's pixels (module docstring)."""
        frames = as_frames(frames)
        t = self._threshold(threshold)
        grid, extras = self._run(to_input(frames, self.image_size), t)
        out = []
        for f, g, extra in zip(frames, grid, extras):
            out.append(gates_of(g, t, self.image_size, (f.shape[1], f.shape[0]), extra))
        return out


FAMILY_TITLES = {
    "gatenet": "GateNet (grid of gate centres, distance, yaw)",
    "corners": "corner UNet (corner heatmaps + PAFs, PnP on the opening)",
    "corners-centres": "corner UNet + centre head, fused (corners by PnP, the rest from the centre head)",
    # the Table I baselines (gatejax.detectors.baselines), trained and loaded as GateNet is
    **{arch: f"{spec.title} with GateNet's output layer" for arch, spec in baselines.ARCHS.items() if arch != "gatenet"},
}


def gates_of(grid: np.ndarray, threshold: float, input_size: tuple[int, int], frame_size: tuple[int, int],
             extra: dict | None = None) -> list[Gate]:
    """The detections of one ``(R, C, 5)`` grid as :class:`Gate`\\ s in a frame of ``frame_size``.

    ``extra`` (the corner families'): ``cell_source`` ``(R, C)`` strings and ``placed``
    ``(center_px (k, 2), corners_px (k, 4, 2), present (k, 4))`` at the input: a cell that a
    corner gate holds gets that gate's corners (the gate whose centre the cell holds).
    """
    det = encoding.decode(np.asarray(grid), threshold, tuple(input_size))
    centre, dist, yaw, conf = (np.asarray(v) for v in (det.center_px, det.distance_m, det.yaw_rad, det.confidence))
    mask, cells = np.asarray(det.mask), np.asarray(det.cell)
    (ax, bx), (ay, by) = fisheye.resize_map(frame_size, input_size)  # frame -> input

    def back(xy):
        xy = np.asarray(xy, np.float64)
        return np.stack([(xy[..., 0] - bx) / ax, (xy[..., 1] - by) / ay], -1)

    extra = extra or {}
    placed = extra.get("placed")
    sources = extra.get("cell_source")
    out = []
    for k in np.nonzero(mask)[0]:
        r, c = (int(v) for v in cells[k])
        source = "gatenet" if sources is None else str(sources[r, c])
        corners = present = None
        if source == "corners" and placed is not None and len(placed[0]):
            j = int(np.argmin(np.linalg.norm(placed[0] - centre[k], axis=-1)))
            corners = tuple(tuple(float(v) for v in p) for p in back(placed[1][j]))
            present = tuple(bool(v) for v in placed[2][j])
        cx, cy = back(centre[k])
        out.append(Gate((float(cx), float(cy)), float(dist[k]), float(yaw[k]), float(conf[k]), (r, c), source,
                        corners, present))
    return out

