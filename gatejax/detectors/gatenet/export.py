"""Pure helpers for exporting the GateNet inference function (no file I/O, no ONNX here).

The converter call, the graph fixes, file writing and the onnxruntime checks are in
:mod:`gatejax.detectors.gatenet.onnx_export` (which imports onnx, jax2onnx and onnxruntime lazily, so this
module works without the ``export`` extra); this module holds what is a plain function of
pytrees:

* :class:`ExportError` -- a checkpoint or graph that cannot be exported;
* :func:`check_variables` -- clear error when variables do not fit a grid / input size;
* :func:`fold_batchnorm` -- BatchNorm (eval mode) folded into the preceding convolutions;
* :func:`apply_folded` -- the inference function on folded parameters (no BatchNorm);
* :func:`inference_fn` -- ``images -> (B, R, C, 5)`` with the weights closed over, the
  function a converter traces; a model trained on a filtered input gets its filter in front
  (:func:`filtered`), so the graph's input stays the RGB image;
* :func:`input_spec`, :func:`metadata` -- the string key/value pairs stored with an exported
  graph (the input's description is shared with the corner UNet's, :mod:`gatejax.detectors.corners.onnx`).

Interface of the exported function (fixed, documented in the graph's ``doc_string`` too):
input ``images`` float32 ``(batch, H, W, 3)`` NHWC, RGB, values in ``[0, 1]`` -- resizing to
the network size and the ``/255`` scaling happen *before* the graph; output ``predictions``
float32 ``(batch, R, C, 5)`` with channels ``[confidence, x_offset, y_offset, distance_m,
yaw_rad]`` (decode with :func:`gatejax.detectors.gatenet.encoding.decode`).
"""

from __future__ import annotations

import json
from typing import Any, Callable, Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from gatejax.detectors.gatenet import model
from gatejax.detectors.gatenet.encoding import NUM_CHANNELS

INPUT_NAME = "images"
OUTPUT_NAME = "predictions"
BATCH_DIM = "batch"
OUTPUT_CHANNELS = ("confidence", "x_offset", "y_offset", "distance_m", "yaw_rad")
FAMILY = "gatenet"  # the gatejax.family of GateNet's graph

Folded = dict[str, dict[str, jax.Array]]


class ExportError(ValueError):
    """A model or graph that cannot be exported (the message names the file / value)."""


def _shapes(tree: Any) -> dict[str, tuple[int, ...]]:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(path, simple=True, separator="/"): tuple(np.shape(x)) for path, x in flat}


def check_variables(variables: Mapping[str, Any], grid: tuple[int, int], image_size: tuple[int, int],
                    filters: Sequence[int] = model.FILTERS, skip_pools: int = 0, channels: int = 3) -> None:
    """Raise ``ValueError`` naming the first mismatch if ``variables`` do not fit
    ``grid``/``image_size``/``filters``/``skip_pools``/``channels`` (the conv blocks' widths,
    the poolings left out and the input's channels, an input filter's: from the saved config).

    Only R*C (the head's width) and the input size (the head's fan-in) show in the weights,
    so a 3x4 and a 2x6 checkpoint are told apart only by their saved config.
    """
    grid, image_size, filters = tuple(grid), tuple(image_size), model.check_filters(filters)
    expected = _shapes(
        jax.eval_shape(lambda k: model.init_variables(k, grid, image_size, filters, skip_pools, channels),
                       jax.random.PRNGKey(0))
    )
    got = _shapes({k: variables[k] for k in ("params", "batch_stats") if k in variables})
    rows, cols = grid
    where = f"grid {rows}x{cols} at input {image_size[0]}x{image_size[1]}"
    if filters != tuple(model.FILTERS):
        where += f" and filters {','.join(map(str, filters))}"
    if skip_pools:
        where += f" with {skip_pools} pooling(s) skipped"
    if channels != 3:
        where += f" on {channels}-channel input"
    missing = sorted(set(expected) - set(got))
    if missing:
        raise ValueError(f"variables lack {missing[:4]} needed by GateNet with {where}")
    extra = sorted(set(got) - set(expected))
    if extra:
        raise ValueError(f"variables hold {extra[:4]}, which GateNet with {where} does not have")
    for name, shape in expected.items():
        if got[name] != shape:
            hint = ""
            if name.startswith("params/head/"):
                hint = f" (head width {got[name][-1]} = R*C*5 of another grid, or fan-in of another input size)"
            raise ValueError(f"{name} has shape {got[name]} but {where} needs {shape}{hint}")


def fold_batchnorm(variables: Mapping[str, Any]) -> Folded:
    """Fold each eval-mode BatchNorm into the convolution before it.

    ``bn(conv(x)) = gamma * (x * k + b - mean) / sqrt(var + eps) + beta`` equals a conv with
    kernel ``k * s`` and bias ``(b - mean) * s + beta``, ``s = gamma / sqrt(var + eps)``
    (per output channel). Computed in float64 and cast back, so folding adds no more than
    float32 rounding of the new weights.

    Returns:
      ``{"conv{i}": {"kernel", "bias"}, ..., "head": {"kernel", "bias"}}``.
    """
    params, stats = variables["params"], variables["batch_stats"]
    folded: Folded = {}
    i = 0
    while f"conv{i}" in params:
        conv, bn, st = params[f"conv{i}"], params[f"bn{i}"], stats[f"bn{i}"]
        dtype = np.asarray(conv["kernel"]).dtype
        f64 = lambda x: np.asarray(x, np.float64)  # noqa: E731
        s = f64(bn["scale"]) / np.sqrt(f64(st["var"]) + model.BN_EPSILON)
        folded[f"conv{i}"] = {
            "kernel": jnp.asarray(f64(conv["kernel"]) * s, dtype),
            "bias": jnp.asarray((f64(conv["bias"]) - f64(st["mean"])) * s + f64(bn["bias"]), dtype),
        }
        i += 1
    folded["head"] = {k: jnp.asarray(v) for k, v in params["head"].items()}
    return folded


class FoldedGateNet(nn.Module):
    """``model.GateNet`` without BatchNorm: conv (folded bias), ReLU, 2x2 pooling, linear head.

    Same layer names as ``GateNet``, so :func:`fold_batchnorm`'s output is its ``params``;
    built from the same Flax layers so a converter maps it to the same ONNX ops.
    """

    grid: tuple[int, int] = (3, 4)
    filters: Sequence[int] = model.FILTERS
    skip_pools: int = 0

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        x = images
        pools = model.n_pools(self.filters, self.skip_pools)
        for i, features in enumerate(self.filters):
            x = nn.relu(nn.Conv(features, (3, 3), padding="SAME", name=f"conv{i}")(x))
            if i < pools:
                x = model.max_pool_2x2(x)
        x = x.reshape(x.shape[0], -1)
        rows, cols = self.grid
        x = nn.Dense(rows * cols * NUM_CHANNELS, name="head")(x)
        return x.reshape(x.shape[0], rows, cols, NUM_CHANNELS)


def apply_folded(folded: Folded, images_float01: jax.Array, grid: tuple[int, int]) -> jax.Array:
    """Inference on :func:`fold_batchnorm` parameters: (B, H, W, 3) float [0, 1] -> (B, R, C, 5)."""
    n_conv = sum(1 for k in folded if k.startswith("conv"))
    filters = tuple(int(folded[f"conv{i}"]["kernel"].shape[-1]) for i in range(n_conv))
    skip = model.skip_pools_of({"params": folded}, (images_float01.shape[2], images_float01.shape[1]))
    return FoldedGateNet(grid=tuple(grid), filters=filters, skip_pools=skip).apply({"params": folded}, images_float01)


def inference_fn(
    variables: Mapping[str, Any], grid: tuple[int, int], fold_bn: bool = False, input_filter: str = "none"
) -> Callable[[jax.Array], jax.Array]:
    """``images_float01 (B, H, W, 3) -> (B, R, C, 5)`` with the weights as constants.

    ``fold_bn=False`` is exactly ``model.apply_eval``; ``True`` runs :func:`apply_folded`. A
    network trained on a filtered input (``TrainConfig.input_filter``) gets its filter first,
    by the function training and the detectors use (:func:`filtered`).
    """
    grid = tuple(grid)
    if fold_bn:
        folded = fold_batchnorm(variables)
        return filtered(lambda images: apply_folded(folded, images, grid), input_filter)
    variables = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
    return filtered(lambda images: model.apply_eval(variables, images, grid), input_filter)


def filtered(net: Callable[[jax.Array], jax.Array], input_filter: str) -> Callable[[jax.Array], jax.Array]:
    """``images_float01 (B, H, W, 3) -> net(network_input(images, input_filter))``: the network
    after ``gatejax.detectors.gatenet.train.network_input`` (the eval step's and the detectors'
    filter); ``net`` itself for ``none``."""
    from gatejax.detectors.gatenet.train import NO_FILTER, network_input

    if input_filter == NO_FILTER:
        return net
    return lambda images: net(network_input(images, input_filter))


def filter_doc(input_filter: str) -> str:
    """The sentence of a graph's ``doc_string`` that names its input filter ("" for ``none``)."""
    if input_filter == "none":
        return ""
    from gatejax.detectors import input_filters

    c = input_filters.channels(input_filter)
    return (f" The {input_filter} input filter (gatejax.detectors.input_filters; {c} channel{'s' * (c > 1)}) "
            "runs inside the graph, between the RGB input and the network.")


def input_spec(image_size: tuple[int, int]) -> dict[str, Any]:
    """The ``gatejax.input`` metadata of a graph on ``image_size=(W, H)`` images (every exported
    family takes the same input)."""
    width, height = image_size
    return {
        "name": INPUT_NAME,
        "layout": "NHWC",
        "shape": [BATCH_DIM, int(height), int(width), 3],
        "dtype": "float32",
        "channels": "RGB",
        "range": [0.0, 1.0],
        "preprocessing_outside_graph": "resize to input_size (nearest), uint8 / 255",
    }


def metadata(
    config: Any,
    camera: Mapping[str, Any] | None = None,
    fold_bn: bool = False,
    step: int | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, str]:
    """The ``metadata_props`` of an exported graph: every value a JSON string.

    Args:
      config: a ``gatejax.detectors.gatenet.train.TrainConfig`` (its ``grid``, ``image_size``, ``lambdas``,
        ``threshold``, ``input_filter`` and the whole ``to_dict()`` are stored).
      camera: ``gatejax.geometry.fisheye.camera_to_dict`` of the camera the model was trained for, or
        ``None`` when unknown (stored as ``null``).
      fold_bn: whether BatchNorm was folded into the convolutions.
      step: optimizer steps of the checkpoint, if known.
      extra: more keys (JSON-serialisable values).
    """
    rows, cols = config.grid
    width, height = config.image_size
    props = {
        "gatejax.family": FAMILY,
        "gatejax.grid": [rows, cols],
        "gatejax.input_size": [width, height],
        "gatejax.input": input_spec(config.image_size),
        "gatejax.output": {
            "name": OUTPUT_NAME,
            "shape": [BATCH_DIM, rows, cols, NUM_CHANNELS],
            "channels": list(OUTPUT_CHANNELS),
        },
        "gatejax.threshold": config.threshold,
        "gatejax.camera": None if camera is None else dict(camera),
        "gatejax.lambdas": config.lambdas._asdict(),
        "gatejax.train_config": config.to_dict(),
        # the filter between the RGB input and the network, inside the graph (none: no filter)
        "gatejax.input_filter": config.input_filter,
        "gatejax.batchnorm_folded": bool(fold_bn),
        "gatejax.step": None if step is None else int(step),
    }
    props.update(extra or {})
    return {k: json.dumps(v, sort_keys=True) for k, v in props.items()}
