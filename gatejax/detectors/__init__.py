"""Every trained gate detector behind one interface (:class:`Detector`), loaded by name or path.

    from gatejax import detectors
    det = detectors.load("corners-centres-synth10k")     # a shipped model, or any checkpoint path
    grid = det.predict(images)                           # (N, R, C, 5), GateNet's encoding
    gates = det.detect(frame)[0]                         # [Gate(center_px, distance_m, yaw_rad, ...)]

Families (:data:`FAMILIES`): ``gatenet`` and the Table I baselines of its driver (``adrnet-mod``,
``bb-mod``, ... : :mod:`gatejax.detectors.gatenet.detector`), ``corners`` and
``corners-centres`` (:mod:`gatejax.detectors.corners.detector`). The family is read from the
checkpoint's metadata. The operating settings live with the weights: an optional
``detector.json`` in the model's folder (beside its step folders, or in the run folder)
with ``threshold`` and the family's keys; without it the family's defaults apply.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gatejax.detectors import baselines
from gatejax.detectors.base import FAMILY_TITLES, Detector, Gate, InputError, as_frames, gates_of
from gatejax.training.storage import SHIPPED_DIR, CheckpointError, resolve

FAMILIES = tuple(FAMILY_TITLES)
SETTINGS_FILE = "detector.json"

__all__ = ["Detector", "Gate", "resolve", "InputError", "FAMILIES", "SETTINGS_FILE", "load", "list_shipped", "family_of",
           "settings_of", "is_shipped", "as_frames", "gates_of", "CheckpointError"]


def is_shipped(path: str | Path) -> bool:
    """Whether ``path`` lies inside the repository's ``checkpoints/`` (a shipped model, read-only)."""
    try:
        Path(path).resolve().relative_to(SHIPPED_DIR.resolve())
        return True
    except ValueError:
        return False


def _model_dir(path: Path) -> Path:
    """The folder that holds a checkpoint's step folders (a step, ``best`` or ``latest``
    folder's parent run folder; else ``path`` itself)."""
    if path.name.isdigit():
        path = path.parent
    if path.name in ("best", "latest"):
        path = path.parent
    return path


def settings_of(path: str | Path) -> dict[str, Any]:
    """The ``detector.json`` of the model at ``path`` (``{}`` when there is none);
    :class:`CheckpointError` for a file that is not a JSON object."""
    f = _model_dir(Path(path)) / SETTINGS_FILE
    if not f.is_file():
        return {}
    try:
        d = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{f} is not valid JSON: {e}") from None
    if not isinstance(d, dict):
        raise CheckpointError(f"{f} must hold a JSON object, got {type(d).__name__}")
    for key in ("threshold", "mapping_threshold"):
        t = d.get(key)
        if t is not None and not (isinstance(t, (int, float)) and not isinstance(t, bool) and 0.0 < float(t) < 1.0):
            raise CheckpointError(f"{f}: {key} must be a number in (0, 1), got {t!r}")
    return d


def family_of(path: str | Path) -> str:
    """The family of the checkpoint at ``path`` (resolved), from its metadata: ``corners`` or
    ``corners-centres`` for the corner UNet, else the ``arch`` of GateNet's driver's config
    (``gatenet``, or a Table I baseline's name)."""
    from gatejax.detectors.corners import checkpoint as cck

    path = Path(path)
    try:
        meta = cck.read_meta(path)
    except CheckpointError:
        from gatejax.detectors.gatenet.checkpoint import config_of, read_meta

        # raises CheckpointError when it is no GateNet-driver checkpoint either
        return config_of(read_meta(path), str(path)).arch
    return "corners-centres" if int(meta.get("config", {}).get("centre_head", 0)) else "corners"


def load(name_or_path: str | Path, threshold: float | None = None) -> Detector:
    """The detector at ``name_or_path``: a shipped model's name (``checkpoints/<name>``, from
    any working directory) or a checkpoint path of any family. ``threshold`` overrides the
    operating threshold. Raises :class:`CheckpointError` (one line) for a missing or damaged
    checkpoint."""
    path = resolve(name_or_path)
    settings = settings_of(path)
    if threshold is not None:
        if not 0.0 < float(threshold) < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {threshold}")
        settings = {**settings, "threshold": float(threshold)}
    family = family_of(path)
    name = path.name if is_shipped(path) and path.parent.resolve() == SHIPPED_DIR.resolve() else str(name_or_path)
    if family in baselines.ARCHS:  # GateNet's driver trained it: GateNet or a Table I baseline
        from gatejax.detectors.gatenet import detector as gatenet

        return gatenet.load(path, name, settings)
    from gatejax.detectors.corners import detector as corners

    return corners.load(path, name, settings)


def list_shipped() -> list[tuple[str, str]]:
    """``(name, one line)`` of every shipped model under ``checkpoints/``, sorted by name; the
    line is :meth:`Detector.describe` plus the ``summary`` of its ``detector.json``."""
    out = []
    for p in sorted(SHIPPED_DIR.iterdir()) if SHIPPED_DIR.is_dir() else []:
        if not p.is_dir():
            continue
        try:
            det = load(p.name)
        except CheckpointError:
            continue
        summary = det.settings.get("summary")
        out.append((p.name, det.describe() + (f"; {summary}" if summary else "")))
    return out
