"""Orbax checkpoints of training runs (a disk edge of the package, beside ``gatejax.data``).

Layout of a run folder::

    RUN/latest/<step>/{state,meta}   last finished epoch (resume point)
    RUN/best/<step>/{state,meta}     epoch with the lowest validation loss

``state`` holds ``params, batch_stats, opt_state, step, rng`` (StandardSave); ``meta`` is
JSON with at least ``format``, ``config`` and ``steps_per_epoch`` (the driver adds the
epoch counter, history, data fingerprint and camera). A path given to the readers may be a
run folder (its best checkpoint, else its latest), a ``best``/``latest`` folder or a step
folder.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from gatejax import train as T

LATEST, BEST = "latest", "best"
FORMAT = "gatejax-train-v1"
INFERENCE_FORMAT = "gatejax-inference-v1"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable or does not fit the requested run."""


# the models shipped in the repository (``checkpoints/<name>``, found from a source checkout)
SHIPPED_DIR = Path(__file__).resolve().parents[1] / "checkpoints"


def resolve(path: str | Path) -> Path:
    """``path`` if it exists, else the shipped model of that name (``checkpoints/<name>`` of
    the repository, whatever the working directory); raises CheckpointError otherwise."""
    p = Path(path)
    if p.exists():
        return p
    shipped = SHIPPED_DIR / p.name if p.name else None
    if shipped is not None and len(p.parts) <= 2 and p.parts[0] in (p.name, "checkpoints") and shipped.is_dir():
        return shipped
    raise CheckpointError(f"{path} does not exist (nor a shipped model of that name in {SHIPPED_DIR})")


def _manager(directory: Path, create: bool):
    options = ocp.CheckpointManagerOptions(max_to_keep=1, create=create, enable_async_checkpointing=False)
    return ocp.CheckpointManager(directory.absolute(), options=options)


def _state_tree(state: T.TrainState) -> dict[str, Any]:
    return {
        "step": state.step,
        "params": state.params,
        "batch_stats": state.batch_stats,
        "opt_state": state.opt_state,
        "rng": state.rng,
    }


def clean_json(obj):
    """JSON-safe copy: NaN/inf -> None, numpy scalars -> Python."""
    if isinstance(obj, dict):
        return {str(k): clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean_json(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def save_checkpoint(directory: Path, state: T.TrainState, meta: dict[str, Any]) -> None:
    """Write ``state`` and ``meta`` as the only checkpoint under ``directory`` (step = state.step)."""
    mngr = _manager(Path(directory), create=True)
    step = int(state.step)
    args = ocp.args.Composite(
        state=ocp.args.StandardSave(_state_tree(state)), meta=ocp.args.JsonSave(clean_json(meta))
    )
    if step in mngr.all_steps():  # an epoch with 0 steps or a rewrite of the same step
        mngr.delete(step)
    mngr.save(step, args=args, force=True)
    mngr.wait_until_finished()
    mngr.close()


def _resolve(path: Path) -> tuple[Path, int | None]:
    """Checkpoint manager folder and step for a run folder, a best/latest folder or a step folder."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if (path / BEST).is_dir() or (path / LATEST).is_dir():
        return _resolve(path / BEST if (path / BEST).is_dir() else path / LATEST)
    if path.name.isdigit() and (path / "state").exists():
        return path.parent, int(path.name)
    steps = sorted(int(p.name) for p in path.iterdir() if p.name.isdigit() and p.is_dir())
    if not steps:
        raise CheckpointError(
            f"no checkpoint under {path} (expected {path}/<step>/ or a run folder with {BEST}/ or {LATEST}/)"
        )
    return path, steps[-1]


def read_meta(path: str | Path) -> dict[str, Any]:
    """The JSON metadata of a checkpoint (run, best/latest or step folder; training or inference)."""
    directory, step = _resolve(Path(path))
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
    """The :class:`~gatejax.train.TrainConfig` recorded in a checkpoint's metadata."""
    try:
        return T.TrainConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: bad config in metadata: {e}") from None


def _restore_tree(directory: Path, step: int, abstract: Any) -> Any:
    try:
        mngr = _manager(directory, create=False)
        tree = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))).state
        mngr.close()
    except Exception as e:  # orbax / tensorstore raise many types for damaged files
        raise CheckpointError(
            f"checkpoint {directory / str(step)} could not be restored ({type(e).__name__}: {str(e)[:300]})"
        ) from None
    return tree


def restore_checkpoint(path: str | Path) -> tuple[T.TrainState, dict[str, Any]]:
    """``(state, meta)`` of a training checkpoint; :class:`CheckpointError` when missing or corrupted.

    The state's hyper-parameters are rebuilt from the recorded config
    (``TrainConfig.from_dict(meta["config"])``, also :func:`config_of`).
    """
    directory, step = _resolve(Path(path))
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
    tree = _restore_tree(directory, step, _state_tree(fresh))
    hparams = T.make_hparams(config, steps_per_epoch)
    return T.TrainState(**tree, hparams=hparams, program=config.program), meta


def save_inference(directory: Path, variables: dict[str, Any], step: int, meta: dict[str, Any]) -> None:
    """A small checkpoint for inference: params, BatchNorm statistics, step, and ``meta``.

    ``meta`` must hold ``config`` (a TrainConfig dict); put the camera of the data in
    ``meta["camera"]``. Readable by :func:`restore_for_inference` and :func:`read_meta`.
    """
    save_variables(directory, variables, step, {**meta, "format": INFERENCE_FORMAT})


def save_variables(directory: Path, variables: dict[str, Any], step: int, meta: dict[str, Any]) -> None:
    """The only checkpoint under ``directory``: ``{step, params, batch_stats}`` and JSON ``meta``
    (any format: GateNet's inference checkpoints, the corner detector's)."""
    tree = {"step": np.asarray(step, np.int32), "params": variables["params"],
            "batch_stats": variables["batch_stats"]}
    save_tree(directory, tree, step, meta)


def save_tree(directory: Path, tree: Any, step: int, meta: dict[str, Any]) -> None:
    """The only checkpoint under ``directory`` (step folder ``step``): any pytree of arrays as
    ``state`` and JSON ``meta`` (any format; e.g. the corner detector's training state)."""
    mngr = _manager(Path(directory), create=True)
    if int(step) in mngr.all_steps():
        mngr.delete(int(step))
    mngr.save(int(step), args=ocp.args.Composite(state=ocp.args.StandardSave(tree),
                                                  meta=ocp.args.JsonSave(clean_json(meta))), force=True)
    mngr.wait_until_finished()
    mngr.close()


def restore_tree(path: str | Path, abstract: Any) -> tuple[Any, int]:
    """``(state, step)`` of any checkpoint written by this module (a step folder, or a folder
    of steps: its latest), restored into the shapes of ``abstract``; the caller reads and
    checks the metadata. :class:`CheckpointError` when missing or damaged."""
    directory, step = _resolve(Path(path))
    return _restore_tree(directory, step, abstract), step


def restore_for_inference(path: str | Path) -> tuple[dict[str, Any], T.TrainConfig, int]:
    """``(variables, config, step)`` of a training or inference checkpoint (a run folder: its best)."""
    directory, step = _resolve(Path(path))
    where = str(directory / str(step))
    meta = read_meta(directory / str(step))
    if meta["format"] == FORMAT:
        state, _ = restore_checkpoint(directory / str(step))
        return state.variables, config_of(meta, where), int(state.step)
    config = config_of(meta, where)
    fresh = jax.eval_shape(lambda k: T.create_train_state(k, config, 1), jax.random.PRNGKey(0))
    abstract = {"step": fresh.step, "params": fresh.params, "batch_stats": fresh.batch_stats}
    tree = _restore_tree(directory, step, abstract)
    return {"params": tree["params"], "batch_stats": tree["batch_stats"]}, config, int(tree["step"])
