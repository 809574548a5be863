"""A training checkpoint ready for inference: weights, config, step and its camera.

The one place where scripts (ONNX export, the mapping flight, the calibration pipeline,
the export benchmark) turn a checkpoint path into what inference needs. Reading goes
through :mod:`gatejax.detectors.gatenet.checkpoint` (a disk edge); nothing here prints. When the checkpoint
holds no camera, the authors' calibration scaled to the network input stands in and
:attr:`InferenceModel.camera_note` says so, for the caller to show: no silent substitution.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

from gatejax.detectors import input_filters
from gatejax.detectors.gatenet.checkpoint import CheckpointError, read_meta, restore_for_inference
from gatejax.detectors.gatenet.export import check_variables
from gatejax.detectors.gatenet.train import TrainConfig
from gatejax.geometry import fisheye


class InferenceModel(NamedTuple):
    """``variables`` ``{"params", "batch_stats"}``; ``config`` the training config; ``step``
    the optimizer steps; ``camera`` the camera the network was trained for, at
    ``config.image_size``; ``camera_note`` ``None``, or one line saying that the checkpoint
    had no camera and which one stands in."""

    variables: dict[str, Any]
    config: TrainConfig
    step: int
    camera: fisheye.Camera
    camera_note: str | None


def camera_or_authors(camera: Mapping[str, Any] | None, size: tuple[int, int],
                      source: str) -> tuple[fisheye.Camera, str | None]:
    """``(camera, note)``: ``camera`` (a :func:`fisheye.camera_to_dict` dict) at ``size``, or,
    when it is ``None``, the authors' calibration scaled to ``size`` and a one-line note
    naming ``source`` (e.g. ``"checkpoint runs/x"``).

    A camera stored at another size is scaled to ``size`` (the same lens, resized images).
    Raises ``ValueError`` for a malformed camera dict.
    """
    size = (int(size[0]), int(size[1]))
    if camera is None:
        note = (f"{source} has no camera: using the authors' calibration scaled to "
                f"{size[0]}x{size[1]}")
        return fisheye.authors_camera(size), note
    cam = fisheye.camera_from_dict(dict(camera))
    return (cam if cam.size == size else fisheye.scaled(cam, size)), None


def load(path: str | Path, grid: tuple[int, int] | None = None) -> InferenceModel:
    """The checkpoint at ``path`` (a run folder means its best checkpoint) for inference.

    Args:
      path: run, ``best``/``latest`` or step folder, or an inference checkpoint
        (``gatejax.detectors.gatenet.checkpoint.save_inference``).
      grid: if given, the grid the caller needs; checked against the saved config before
        the weights are read.

    Raises:
      CheckpointError: missing or damaged checkpoint, another grid than ``grid``, weights
        that do not fit the saved config, or a malformed camera in its metadata.
    """
    path = Path(path)
    try:
        config = TrainConfig.from_dict(read_meta(path)["config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path}: bad config in its metadata: {e}") from None
    if config.arch != "gatenet":
        raise CheckpointError(f"checkpoint {path} is a {config.arch} model, not GateNet; load it with "
                              "gatejax.detectors.load (a GateNet-only command cannot serve it)")
    if grid is not None and tuple(grid) != tuple(config.grid):
        raise CheckpointError(
            f"checkpoint {path} is for grid {config.grid[0]}x{config.grid[1]}, not the requested "
            f"{grid[0]}x{grid[1]}; drop the grid option or pick a checkpoint of that grid")
    variables, _, step = restore_for_inference(path)  # a training or an inference checkpoint
    meta = read_meta(path)
    try:
        check_variables(variables, config.grid, config.image_size, config.filters, config.skip_pools,
                        input_filters.channels(config.input_filter))
    except ValueError as e:
        raise CheckpointError(f"checkpoint {path}: {e}") from None
    try:
        camera, note = camera_or_authors(meta.get("camera"), config.image_size, f"checkpoint {path}")
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path}: bad camera in its metadata: {e}") from None
    return InferenceModel(variables, config, int(step), camera, note)


def frame_pipeline(variables, config, threshold: float):
    """``once(frame) -> (centres, distances, yaws)`` of the detected gates: the single-frame
    pipeline cv2 nearest resize to the network input -> /255 -> the config's input filter (none:
    nothing) -> network -> decode (jitted; the first call compiles)."""
    import cv2
    import jax
    import jax.numpy as jnp

    from gatejax.detectors.gatenet import encoding, model
    from gatejax.detectors.gatenet.train import network_input

    size = tuple(config.image_size)

    @jax.jit
    def infer(image_u8):
        images = network_input(image_u8[None].astype(jnp.float32) / 255.0, config.input_filter)
        pred = model.apply_eval(variables, images, config.grid)[0]
        return encoding.decode(pred, threshold, size)

    def once(frame):
        small = cv2.resize(frame, size, interpolation=cv2.INTER_NEAREST)
        det = jax.device_get(infer(small))
        return det.center_px[det.mask], det.distance_m[det.mask], det.yaw_rad[det.mask]

    return once


def throughput(variables, config, frames: list[np.ndarray], threshold: float, repeats: int = 200) -> dict:
    """Frames per second of :func:`frame_pipeline`, one frame at a time."""
    import time

    once = frame_pipeline(variables, config, threshold)
    for frame in frames[:5]:
        once(frame)  # compile and warm up
    t0 = time.perf_counter()
    for i in range(repeats):
        once(frames[i % len(frames)])
    dt = time.perf_counter() - t0
    return {"fps": repeats / dt, "frames": repeats, "batch": 1,
            "source_size": [int(frames[0].shape[1]), int(frames[0].shape[0])], "input_size": list(config.image_size)}


def source_frames(data, indices: np.ndarray, limit: int = 50) -> list[np.ndarray]:
    """Up to ``limit`` stored images at their own size (RGB); the resized ones if unreadable."""
    import cv2

    frames = []
    root = Path(data.root)
    for i in indices[:limit]:
        img = None
        if data.ds.image_names:
            img = cv2.imread(str(root / "images" / data.ds.image_names[i]), cv2.IMREAD_COLOR)
        frames.append(data.ds.images[i] if img is None else img[..., ::-1].copy())
    return frames
