"""Test helpers: small real checkpoints (written by ``gatejax.detectors.gatenet.checkpoint``) and CLI error checks."""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from gatejax.detectors.gatenet import checkpoint, model, train
from gatejax.detectors.gatenet.train import TrainConfig
from tests import _fast_compile


def perturbed_variables(grid, seed, image_size=(160, 120), filters=model.FILTERS, skip_pools=0):
    """He-normal weights with BatchNorm statistics / scale / offset far from their initial
    values, drawn with numpy from the model's variable shapes (no init pass to compile)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(functools.partial(model.init_variables, grid=tuple(grid), image_size=tuple(image_size),
                                              filters=tuple(filters), skip_pools=skip_pools), jax.random.PRNGKey(0))

    def draw(path, leaf):
        name = jax.tree_util.keystr(path, simple=True, separator="/")
        shape = leaf.shape
        if name.endswith("kernel"):
            return rng.normal(0.0, np.sqrt(2.0 / np.prod(shape[:-1])), shape)
        if name.endswith("mean"):
            return rng.normal(0.0, 0.3, shape)
        if name.endswith("var"):
            return rng.uniform(0.3, 3.0, shape)
        if name.endswith("scale"):
            return rng.uniform(0.5, 1.5, shape)
        return rng.normal(0.0, 0.1 if name.startswith("params/conv") else 0.3, shape)  # biases, BN offsets

    tree = jax.tree_util.tree_map_with_path(draw, shapes)
    return jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x, np.float32), tree)


def write_checkpoint(run_dir: Path, grid=(2, 2), camera: dict | None = None, seed: int = 5, step: int = 0,
                     filters=model.FILTERS, skip_pools: int = 0, image_size=(160, 120)) -> TrainConfig:
    """A run folder with a ``best`` checkpoint of random (perturbed) weights for ``image_size``
    (width, height) input; returns its config."""
    config = TrainConfig(grid=tuple(grid), filters=tuple(filters), skip_pools=skip_pools,
                         image_size=tuple(image_size))
    v = perturbed_variables(config.grid, seed, config.image_size, config.filters, config.skip_pools)
    with pytest.MonkeyPatch.context() as patch:  # its weights are replaced: no init program to compile
        _fast_compile.patch_gatenet_init_drawn(patch)
        fresh = train.create_train_state(jax.random.PRNGKey(seed), config, 1)
    state = fresh.replace(step=jax.numpy.asarray(step, jax.numpy.int32), params=v["params"],
                          batch_stats=v["batch_stats"])
    checkpoint.save_checkpoint(Path(run_dir) / checkpoint.BEST, state,
                               {"format": checkpoint.FORMAT, "config": config.to_dict(), "steps_per_epoch": 1,
                                "camera": camera})
    return config


def run_cli(module: str, *argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m module argv...`` in a subprocess (the real console behaviour)."""
    return subprocess.run([sys.executable, "-m", module, *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, cwd=Path(__file__).resolve().parents[1])


def assert_clear_error(proc_or_code, err: str, *fragments: str) -> None:
    """Exit code 2, no traceback, and stderr exactly one ``error:`` line naming every fragment
    (the guard's ``error: ...`` or the parser's ``prog: error: ... (see --help)``)."""
    code = proc_or_code if isinstance(proc_or_code, int) else proc_or_code.returncode
    assert code == 2, (code, err)
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "error: " in lines[0], err
    for f in fragments:
        assert f in lines[0], (f, err)
