"""A training checkpoint ready for inference: weights, config, step and its camera.

The one place where scripts (ONNX export, the mapping flight, the calibration pipeline,
the export benchmark) turn a checkpoint path into what inference needs. Reading goes
through :mod:`gatejax.checkpoint` (a disk edge); nothing here prints. When the checkpoint
holds no camera, the authors' calibration scaled to the network input stands in and
:attr:`InferenceModel.camera_note` says so, for the caller to show: no silent substitution.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, NamedTuple

from gatejax import fisheye
from gatejax.checkpoint import CheckpointError, read_meta, restore_checkpoint
from gatejax.export import check_variables
from gatejax.train import TrainConfig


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
      path: run, ``best``/``latest`` or step folder.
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
    if grid is not None and tuple(grid) != tuple(config.grid):
        raise CheckpointError(
            f"checkpoint {path} is for grid {config.grid[0]}x{config.grid[1]}, not the requested "
            f"{grid[0]}x{grid[1]}; drop the grid option or pick a checkpoint of that grid")
    state, meta = restore_checkpoint(path)
    try:
        check_variables(state.variables, config.grid, config.image_size)
    except ValueError as e:
        raise CheckpointError(f"checkpoint {path}: {e}") from None
    try:
        camera, note = camera_or_authors(meta.get("camera"), config.image_size, f"checkpoint {path}")
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path}: bad camera in its metadata: {e}") from None
    return InferenceModel(state.variables, config, int(state.step), camera, note)
