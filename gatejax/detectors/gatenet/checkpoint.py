"""GateNet's checkpoints: its training state and its inference checkpoint (an edge module).

Stored by :mod:`gatejax.training.storage` (run folders, step folders, interrupted writes,
the run lock, shipped names; its names are importable from here too). ``state`` holds
``params, batch_stats, opt_state, step, rng``; ``meta`` is JSON with at least ``format``
(:data:`FORMAT` for training, :data:`INFERENCE_FORMAT` for the small inference checkpoint),
``config`` and ``steps_per_epoch`` (the driver adds the epoch counter, history, data
fingerprint and camera).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax

from gatejax.detectors.gatenet import train as T
from gatejax.training.storage import (BEST, ITEMS, LATEST, LOCK, PREVIOUS, SHIPPED_DIR, CheckpointError, RunLock,
                                      RunLockedError, checkpoints, clean_json, interrupted_writes, locate, resolve,
                                      restore_step, restore_tree, save_tree, save_variables)

FORMAT = "gatejax-train-v1"
INFERENCE_FORMAT = "gatejax-inference-v1"

__all__ = ["BEST", "FORMAT", "INFERENCE_FORMAT", "ITEMS", "LATEST", "LOCK", "PREVIOUS", "SHIPPED_DIR", "CheckpointError",
           "RunLock", "RunLockedError", "checkpoints", "clean_json", "config_of", "interrupted_writes", "locate",
           "read_meta", "resolve", "restore_checkpoint", "restore_for_inference", "restore_step", "restore_tree",
           "save_checkpoint", "save_inference", "save_tree", "save_variables"]


def _state_tree(state: T.TrainState) -> dict[str, Any]:
    return {
        "step": state.step,
        "params": state.params,
        "batch_stats": state.batch_stats,
        "opt_state": state.opt_state,
        "rng": state.rng,
    }


def save_checkpoint(directory: Path, state: T.TrainState, meta: dict[str, Any]) -> None:
    """Write ``state`` and ``meta`` as the only checkpoint under ``directory`` (step = state.step)."""
    save_tree(Path(directory), _state_tree(state), int(state.step), meta)


def read_meta(path: str | Path) -> dict[str, Any]:
    """The JSON metadata of a checkpoint (run, best/latest or step folder; training or inference)."""
    directory, step = locate(Path(path))
    meta_file = directory / str(step) / "meta" / "metadata"
    try:
        meta = json.loads(meta_file.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {directory / str(step)} has no metadata ({meta_file} missing)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint metadata {meta_file} is corrupted: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") not in (FORMAT, INFERENCE_FORMAT) or "config" not in meta:
        raise CheckpointError(f"{meta_file} is not a {FORMAT} or {INFERENCE_FORMAT} checkpoint")
    return meta


def config_of(meta: dict[str, Any], where: str = "checkpoint") -> T.TrainConfig:
    """The :class:`~gatejax.detectors.gatenet.train.TrainConfig` recorded in a checkpoint's metadata
    (its ``arch`` names the network; a config without one, as every checkpoint written before
    the field, is GateNet's)."""
    try:
        return T.TrainConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: bad config in metadata: {e}") from None


def restore_checkpoint(path: str | Path) -> tuple[T.TrainState, dict[str, Any]]:
    """``(state, meta)`` of a training checkpoint; :class:`CheckpointError` when missing or corrupted.

    The state's hyper-parameters are rebuilt from the recorded config
    (``TrainConfig.from_dict(meta["config"])``, also :func:`config_of`).
    """
    directory, step = locate(Path(path))
    where = str(directory / str(step))
    meta = read_meta(directory / str(step))
    if meta["format"] == INFERENCE_FORMAT:
        raise CheckpointError(f"{where} is an inference checkpoint (no optimizer state): it can be "
                              "evaluated or exported, not resumed")
    config = config_of(meta, where)
    try:
        steps_per_epoch = int(meta["steps_per_epoch"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: bad steps_per_epoch in metadata: {e}") from None
    fresh = jax.eval_shape(lambda k: T.create_train_state(k, config, steps_per_epoch), jax.random.PRNGKey(0))
    tree = restore_step(directory, step, _state_tree(fresh))
    hparams = T.make_hparams(config, steps_per_epoch)
    return T.TrainState(**tree, hparams=hparams, program=config.program), meta


def save_inference(directory: Path, variables: dict[str, Any], step: int, meta: dict[str, Any]) -> None:
    """A small checkpoint for inference: params, BatchNorm statistics, step, and ``meta``.

    ``meta`` must hold ``config`` (a TrainConfig dict); put the camera of the data in
    ``meta["camera"]``. Readable by :func:`restore_for_inference` and :func:`read_meta`.
    """
    save_variables(directory, variables, step, {**meta, "format": INFERENCE_FORMAT})


def restore_for_inference(path: str | Path) -> tuple[dict[str, Any], T.TrainConfig, int]:
    """``(variables, config, step)`` of a training or inference checkpoint (a run folder: its best)."""
    directory, step = locate(Path(path))
    where = str(directory / str(step))
    meta = read_meta(directory / str(step))
    if meta["format"] == FORMAT:
        state, _ = restore_checkpoint(directory / str(step))
        return state.variables, config_of(meta, where), int(state.step)
    config = config_of(meta, where)
    fresh = jax.eval_shape(lambda k: T.create_train_state(k, config, 1), jax.random.PRNGKey(0))
    abstract = {"step": fresh.step, "params": fresh.params, "batch_stats": fresh.batch_stats}
    tree = restore_step(directory, step, abstract)
    return {"params": tree["params"], "batch_stats": tree["batch_stats"]}, config, int(tree["step"])
