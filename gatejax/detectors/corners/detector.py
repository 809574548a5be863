"""The corner UNet as a :class:`~gatejax.detectors.base.Detector`, alone or fused with its centre head.

Per batch of images: the UNet's maps, its gates' corners grouped by PAF
(:func:`gatejax.detectors.corners.decode.decode`), one-gate PnP on each gate with at least
``min_corners`` corners (:mod:`gatejax.detectors.corners.gates`: two or three corners with the gate
upright), put in GateNet's grid with confidence 1 (:func:`gatejax.detectors.fusion.fuse`). A
UNet with the centre head (family ``corners-centres``) adds its centre peaks above the
threshold that no corner gate explains, and gives two-corner gates their yaw; without it
(family ``corners``) the corner gates are the detections.

``detector.json`` beside the weights may set ``threshold`` (the centre peaks'; default the
config's ``centre_threshold``), ``min_corners`` (2, 3 or 4; default 2) and, with the centre head,
``support`` (0, 3, 4 or 5; default 0): a corner gate of fewer corners is kept only where a centre
peak supports it (:func:`gatejax.detectors.fusion.fuse`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gatejax.detectors import fusion
from gatejax.detectors.base import Detector, batched
from gatejax.detectors.corners import checkpoint as cck
from gatejax.detectors.corners import decode as D
from gatejax.detectors.corners import model as M
from gatejax.detectors.gatenet import inference

_apply_u8 = jax.jit(lambda v, x, arch: M.apply_eval(v, x.astype(jnp.float32) / 255.0, arch), static_argnums=(2,))
DEFAULT_MIN_CORNERS = 2


def load(path: Path, name: str, settings: dict[str, Any]) -> Detector:
    """The corner checkpoint at ``path`` (resolved) as a detector; ``settings`` from ``detector.json``."""
    variables, config, step, meta = cck.load(path)
    centres = bool(config.centre_head)
    family = "corners-centres" if centres else "corners"
    min_corners = int(settings.get("min_corners", DEFAULT_MIN_CORNERS))
    if min_corners not in (2, 3, 4):
        raise ValueError(f"{path}: detector.json's min_corners must be 2, 3 or 4, got {min_corners}")
    support = settings.get("support", 0)
    if support not in (0, 3, 4, 5) or isinstance(support, bool):
        raise ValueError(f"{path}: detector.json's support must be 0, 3, 4 or 5, got {support!r}")
    if support and not centres:
        raise ValueError(f"{path}: detector.json's support needs the centre head (this UNet has none)")
    threshold = float(settings.get("threshold", config.centre_threshold if centres else 0.5))
    size = tuple(config.image_size)
    grid = tuple(config.train.grid)
    try:
        camera, note = inference.camera_or_authors(meta.get("camera"), size, f"checkpoint {path}")
    except (TypeError, ValueError) as e:
        raise cck.CheckpointError(f"checkpoint {path}: bad camera in its metadata: {e}") from None
    arch = config.arch
    residual = "centres" if centres else "none"
    label = "centres" if centres else ""

    def run(images: np.ndarray, threshold: float):
        if len(images) == 0:
            return np.zeros((0, *grid, 5), np.float32), []
        outs = batched(lambda x: _apply_u8(variables, jnp.asarray(x), arch), images)
        found = [D.decode(o, config.stride, threshold=config.peak_threshold, max_peaks=config.max_peaks)
                 for o in outs]
        peaks = fusion.centre_peaks(outs, config.stride, config.max_peaks) if centres else None
        f = fusion.fuse(found, camera, grid, size, min_corners, residual, centres=peaks, support=support)
        _, fused = fusion.combine(f, threshold)
        source = np.where(f.has, "corners", np.where(fused[..., 0] > threshold, label, ""))
        return fused, [{"placed": p, "cell_source": s} for p, s in zip(f.placed, source)]

    params = int(sum(x.size for x in jax.tree_util.tree_leaves(variables["params"])))
    return Detector(name=name, family=family, path=path, step=step, image_size=size, grid=grid, camera=camera,
                    camera_note=note, threshold=threshold, params=params, variables=variables, config=config,
                    settings={**settings, "threshold": threshold, "min_corners": min_corners,
                              **({"support": support} if centres else {})}, meta=meta, _run=run)
