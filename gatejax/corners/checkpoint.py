"""Inference checkpoints of the corner UNet (a disk edge, like :mod:`gatejax.checkpoint`).

Layout: ``DIR/<step>/{state,meta}`` (orbax; one step kept). ``state`` holds ``params``,
``batch_stats`` and ``step``; ``meta`` is JSON with ``format`` (:data:`FORMAT`), ``config``
(:meth:`CornerConfig.to_dict`) and whatever the trainer adds (camera, data, history). The
weights' shapes are rebuilt from the config, so a checkpoint restores without the code
that wrote it knowing more than its config. No optimiser state: these are for inference
and evaluation, not for resuming.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from gatejax.checkpoint import CheckpointError, save_variables
from gatejax.corners import model as M
from gatejax.corners.train import CornerConfig

FORMAT = "gatejax-corners-inference-v1"


def _manager(directory: Path, create: bool):
    options = ocp.CheckpointManagerOptions(max_to_keep=1, create=create, enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(directory).absolute(), options=options)


def save(directory: str | Path, variables: dict[str, Any], config: CornerConfig, step: int,
         meta: dict[str, Any] | None = None) -> None:
    """Write the only checkpoint under ``directory`` (its step folder is ``step``)."""
    save_variables(Path(directory), variables, step, {**(meta or {}), "format": FORMAT, "config": config.to_dict()})


def _step_dir(path: Path) -> Path:
    if not path.exists():
        raise CheckpointError(f"corner checkpoint {path} does not exist")
    if path.name.isdigit() and (path / "state").exists():
        return path
    steps = sorted(int(p.name) for p in path.iterdir() if p.name.isdigit() and p.is_dir())
    if not steps:
        raise CheckpointError(f"no corner checkpoint under {path} (expected {path}/<step>/state)")
    return path / str(steps[-1])


def read_meta(path: str | Path) -> dict[str, Any]:
    """The JSON metadata of a corner checkpoint (its folder or a step folder)."""
    step_dir = _step_dir(Path(path))
    meta_file = step_dir / "meta" / "metadata"
    try:
        meta = json.loads(meta_file.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{step_dir} has no metadata ({meta_file} missing)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{meta_file} is corrupted: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{step_dir} is not a corner-detector checkpoint ({FORMAT}); "
                              "GateNet checkpoints are read by gatejax.inference")
    return meta


def load(path: str | Path) -> tuple[dict[str, Any], CornerConfig, int, dict[str, Any]]:
    """``(variables, config, step, meta)`` of a corner checkpoint; :class:`CheckpointError` if bad."""
    step_dir = _step_dir(Path(path))
    meta = read_meta(step_dir)
    try:
        config = CornerConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{step_dir}: bad config in its metadata: {e}") from None
    fresh = jax.eval_shape(lambda k: M.init_variables(k, config.arch, config.image_size), jax.random.PRNGKey(0))
    abstract = {"step": jax.ShapeDtypeStruct((), np.int32), **fresh}
    try:
        mngr = _manager(step_dir.parent, create=False)
        tree = mngr.restore(int(step_dir.name), args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))).state
        mngr.close()
    except Exception as e:  # orbax / tensorstore raise many types for damaged files
        raise CheckpointError(f"{step_dir} could not be restored ({type(e).__name__}: {str(e)[:300]})") from None
    return {"params": tree["params"], "batch_stats": tree["batch_stats"]}, config, int(tree["step"]), meta
