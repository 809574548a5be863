"""GateNet and the Table I baselines as :class:`~gatejax.detectors.base.Detector`\\ s: the network's grid is the output.

A checkpoint of :mod:`gatejax.detectors.gatenet.driver` (a run folder, a ``best``/``latest`` or
step folder, or an inference checkpoint) holds GateNet or, where its config's ``arch`` says so,
a baseline family of :mod:`gatejax.detectors.baselines` trained by the same driver; the
detector's ``family`` is that arch. GateNet is read by :func:`gatejax.detectors.gatenet.inference.load`;
a baseline's variables are checked against its family's shapes. The operating threshold is
the training config's ``threshold`` unless ``detector.json`` beside the weights says otherwise.
A model trained on a filtered input (``TrainConfig.input_filter``) gets its filter after ``/255``,
as in training, so :meth:`~gatejax.detectors.base.Detector.predict` takes RGB images whatever the filter.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gatejax.detectors import baselines, input_filters
from gatejax.detectors.base import Detector, batched
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import inference, model
from gatejax.detectors.gatenet import train as T


@functools.partial(jax.jit, static_argnums=(2, 3))
def _apply_u8(variables, images_u8, grid, input_filter=T.NO_FILTER):
    images = T.network_input(images_u8.astype(jnp.float32) / 255.0, input_filter)
    return model.apply_eval(variables, images, grid)


@functools.partial(jax.jit, static_argnums=(2,))
def _apply_u8_program(variables, images_u8, program):
    images = T.network_input(images_u8.astype(jnp.float32) / 255.0, program.input_filter)
    return T.apply_eval(variables, images, program)


def check_baseline_variables(variables: dict[str, Any], config: T.TrainConfig) -> None:
    """ValueError naming the first leaf of ``variables`` that is missing, extra or of another
    shape than family ``config.arch`` has at the config's grid and input size."""
    expected = baselines.param_shapes(T.network(config.program), config.image_size,
                                      input_filters.channels(config.input_filter))

    def flat(tree):
        leaves = jax.tree_util.tree_leaves_with_path(tree)
        return {jax.tree_util.keystr(p, simple=True, separator="/"): tuple(np.shape(x)) for p, x in leaves}

    want = flat({k: expected[k] for k in ("params", "batch_stats")})
    got = flat({k: variables[k] for k in ("params", "batch_stats") if k in variables})
    where = f"{config.arch} with grid {config.grid[0]}x{config.grid[1]} at input {config.image_size[0]}x{config.image_size[1]}"
    if config.input_filter != T.NO_FILTER:
        where += f" after the {config.input_filter} input filter"
    for name in sorted(set(want) | set(got)):
        if name not in got:
            raise ValueError(f"variables lack {name}, which {where} has")
        if name not in want:
            raise ValueError(f"variables hold {name}, which {where} does not have")
        if got[name] != want[name]:
            raise ValueError(f"{name} has shape {got[name]}, {where} needs {want[name]}")


def load_baseline(path: Path) -> inference.InferenceModel:
    """A baseline family's checkpoint at ``path`` for inference (as :func:`inference.load` reads GateNet's);
    :class:`CheckpointError` for weights that do not fit the saved config or a bad camera."""
    variables, config, step = ck.restore_for_inference(path)
    try:
        check_baseline_variables(variables, config)
    except ValueError as e:
        raise ck.CheckpointError(f"checkpoint {path}: {e}") from None
    try:
        camera, note = inference.camera_or_authors(ck.read_meta(path).get("camera"), config.image_size,
                                                   f"checkpoint {path}")
    except (TypeError, ValueError) as e:
        raise ck.CheckpointError(f"checkpoint {path}: bad camera in its metadata: {e}") from None
    return inference.InferenceModel(variables, config, int(step), camera, note)


def load(path: Path, name: str, settings: dict[str, Any]) -> Detector:
    """The checkpoint at ``path`` (resolved) as a detector; ``settings`` from ``detector.json``."""
    meta = ck.read_meta(path)
    arch = ck.config_of(meta, str(path)).arch
    net = inference.load(path) if arch == T.GATENET else load_baseline(path)
    grid = tuple(net.config.grid)
    variables = net.variables
    if arch == T.GATENET:
        input_filter = net.config.input_filter
        apply = lambda v, x: _apply_u8(v, x, grid, input_filter)  # noqa: E731
    else:
        program = net.config.program
        apply = lambda v, x: _apply_u8_program(v, x, program)  # noqa: E731

    def run(images: np.ndarray, threshold: float):
        pred = batched(lambda x: apply(variables, jnp.asarray(x)), images)
        if len(images) == 0:
            pred = np.zeros((0, *grid, 5), np.float32)
        return pred, [None] * len(images)

    threshold = float(settings.get("threshold", net.config.threshold))
    return Detector(name=name, family=arch, path=path, step=net.step, image_size=tuple(net.config.image_size),
                    grid=grid, camera=net.camera, camera_note=net.camera_note, threshold=threshold,
                    params=model.count_params(variables["params"]), variables=variables, config=net.config,
                    settings={**settings, "threshold": threshold}, meta=meta, _run=run)
