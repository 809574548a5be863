"""GateNet (paper Fig. 2): six 3x3 conv blocks and one linear dense head onto an R x C x 5 grid.

The network is a Flax ``linen`` module used only through pure functions of
``variables = {"params": ..., "batch_stats": ...}``:

* :func:`init_variables` -- fresh He-normal variables for a grid, an input size and the
  filters of the six conv blocks (the paper's 16-32-16-16-16-16 by default; wider variants
  for the width study of ``benchmarks/README.md``);
* :func:`apply_train` -- BatchNorm in train mode (batch statistics), returns the updated
  ``batch_stats``;
* :func:`apply_eval` -- BatchNorm in eval mode (running statistics); the inference function
  that the ONNX exporter and the evaluator use;
* :func:`batch_moments` -- the BatchNorm moments of one batch (for re-estimating the
  running statistics).

The other functions read the filters from the variables (:func:`filters_of`) and the
poolings from the head's fan-in at the input's size (:func:`skip_pools_of`), so a wider or
finer network's checkpoint needs nothing but its variables and grid.

Images are NHWC float32 in [0, 1]; the output channel order is
``[confidence, x_offset, y_offset, distance_m, yaw_rad]`` (``gatejax.detectors.gatenet.encoding``).
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

Variables = dict[str, Any]

# Authors' Keras model: filters per conv, BatchNorm(momentum=0.997, epsilon=1e-5).
FILTERS = (16, 32, 16, 16, 16, 16)
BN_MOMENTUM = 0.997
BN_EPSILON = 1e-5
CHANNELS = 5


def max_pool_2x2(x: jax.Array) -> jax.Array:
    """2x2 max-pooling, stride 2, 'valid' (odd trailing rows/columns dropped, as in Keras).

    Written as a reshape + max rather than ``nn.max_pool``: same forward values, but its
    gradient avoids XLA's select-and-scatter, which is several times slower on CPU.
    """
    b, h, w, c = x.shape
    x = x[:, : h // 2 * 2, : w // 2 * 2]
    return x.reshape(b, h // 2, 2, w // 2, 2, c).max(axis=(2, 4))


class GateNet(nn.Module):
    """GateNet backbone + linear head.

    Attributes:
      grid: ``(R, C)`` rows and columns of the output grid.
      filters: output channels of the six conv blocks; the first ``len(filters) - 1``
        blocks are followed by 2x2 max-pooling (stride 2, 'valid' like Keras).
      skip_pools: the last this many of those poolings left out (0, the paper's: the head
        sees a 3x5 map at 160x120; 1: 7x10), a variant for the centre's precision.
      bn_momentum: running-average momentum of BatchNorm (the authors' 0.997).
    """

    grid: tuple[int, int] = (3, 4)
    filters: Sequence[int] = FILTERS
    bn_momentum: float = BN_MOMENTUM  # 0.0 makes train mode return the batch's own moments
    skip_pools: int = 0

    @nn.compact
    def __call__(self, images: jax.Array, train: bool) -> jax.Array:
        """images (B, H, W, 3) float in [0, 1] -> (B, R, C, 5)."""
        init = nn.initializers.he_normal()
        x = images
        pools = n_pools(self.filters, self.skip_pools)
        for i, features in enumerate(self.filters):
            x = nn.Conv(features, (3, 3), padding="SAME", kernel_init=init, name=f"conv{i}")(x)
            x = nn.BatchNorm(
                use_running_average=not train,
                momentum=self.bn_momentum,
                epsilon=BN_EPSILON,
                name=f"bn{i}",
            )(x)
            x = nn.relu(x)
            if i < pools:
                x = max_pool_2x2(x)
        x = x.reshape(x.shape[0], -1)
        rows, cols = self.grid
        x = nn.Dense(rows * cols * CHANNELS, kernel_init=init, name="head")(x)
        return x.reshape(x.shape[0], rows, cols, CHANNELS)


def feature_shape(image_size: tuple[int, int], n_pool: int = len(FILTERS) - 1) -> tuple[int, int]:
    """(h, w) of the last feature map for an input ``image_size=(W, H)`` ('valid' pooling floors)."""
    w, h = image_size
    for _ in range(n_pool):
        w, h = w // 2, h // 2
    if w < 1 or h < 1:
        raise ValueError(f"input size {image_size} is too small for {n_pool} 2x2 poolings")
    return h, w


def n_pools(filters: Sequence[int], skip_pools: int = 0) -> int:
    """Number of 2x2 poolings of a GateNet: one after each block but the last, less ``skip_pools``."""
    n = len(filters) - 1 - int(skip_pools)
    if skip_pools < 0 or n < 0:
        raise ValueError(f"skip_pools must be in 0..{len(filters) - 1} for {len(filters)} conv blocks, got {skip_pools}")
    return n


def skip_pools_of(variables: Variables, image_size: tuple[int, int]) -> int:
    """The ``skip_pools`` of ``variables`` at input ``image_size=(W, H)``, read from the head's fan-in."""
    return skip_pools_for(filters_of(variables), int(variables["params"]["head"]["kernel"].shape[0]), image_size)


def skip_pools_for(filters: Sequence[int], fan_in: int, image_size: tuple[int, int]) -> int:
    """The ``skip_pools`` whose last map, flattened, is a head's ``fan_in`` (ValueError if none)."""
    filters = tuple(filters)
    for skip in range(len(filters)):
        try:
            h, w = feature_shape(image_size, n_pools(filters, skip))
        except ValueError:
            continue
        if h * w * filters[-1] == fan_in:
            return skip
    raise ValueError(f"the head's fan-in {fan_in} fits no pooling of {len(filters)} conv blocks "
                     f"(last width {filters[-1]}) at input {image_size[0]}x{image_size[1]}")


def _module(variables: Variables, images: jax.Array, grid, **kw) -> GateNet:
    filters = filters_of(variables)
    skip = skip_pools_of(variables, (images.shape[2], images.shape[1]))
    return GateNet(grid=tuple(grid), filters=filters, skip_pools=skip, **kw)


def check_filters(filters: Sequence[int]) -> tuple[int, ...]:
    """``filters`` as a tuple of positive ints; ValueError otherwise."""
    try:
        out = tuple(int(f) for f in filters)
    except (TypeError, ValueError):
        raise ValueError(f"filters must be a list of positive integers, got {filters!r}") from None
    if not out or min(out) < 1 or any(int(f) != f for f in filters):
        raise ValueError(f"filters must be a non-empty list of positive integers, got {list(filters)!r}")
    return out


def filters_of(variables: Variables) -> tuple[int, ...]:
    """The output channels of the conv blocks ``conv0, conv1, ...`` of ``variables``."""
    params = variables["params"]
    n = sum(1 for k in params if k.startswith("conv"))
    try:
        return tuple(int(params[f"conv{i}"]["kernel"].shape[-1]) for i in range(n))
    except KeyError as e:
        raise ValueError(f"variables lack conv block {e}: conv blocks must be numbered 0..{n - 1}") from None


def init_variables(rng: jax.Array, grid: tuple[int, int], image_size: tuple[int, int],
                   filters: Sequence[int] = FILTERS, skip_pools: int = 0, channels: int = 3) -> Variables:
    """Fresh variables ``{"params", "batch_stats"}`` for ``grid=(R, C)``, ``image_size=(W, H)``,
    ``filters`` (output channels per conv block; ``len(filters) - 1 - skip_pools`` poolings) and
    ``channels`` input channels (3: RGB; an input filter's, ``gatejax.detectors.input_filters.channels``)."""
    filters = check_filters(filters)
    feature_shape(image_size, n_pools(filters, skip_pools))
    w, h = image_size
    dummy = jnp.zeros((1, h, w, int(channels)), jnp.float32)
    return _init(rng, dummy, tuple(grid), filters, int(skip_pools))


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _init(rng: jax.Array, dummy: jax.Array, grid: tuple[int, int], filters: tuple[int, ...],
          skip_pools: int) -> Variables:
    # Jitted: eager init would dispatch (and compile) every initializer op separately.
    variables = GateNet(grid=grid, filters=filters, skip_pools=skip_pools).init(rng, dummy, train=False)
    return {"params": variables["params"], "batch_stats": variables["batch_stats"]}


def apply_train(
    variables: Variables, images: jax.Array, grid: tuple[int, int]
) -> tuple[jax.Array, Any]:
    """Forward pass in train mode: (B, H, W, 3) float [0, 1] -> ((B, R, C, 5), new batch_stats)."""
    pred, updates = _module(variables, images, grid).apply(
        variables, images, train=True, mutable=["batch_stats"]
    )
    return pred, updates["batch_stats"]


def batch_moments(variables: Variables, images: jax.Array, grid: tuple[int, int]) -> Any:
    """The per-layer BatchNorm mean and (biased) variance of one batch, in train mode.

    Same tree as ``variables["batch_stats"]``; averaging it over many batches gives the
    population statistics of "precise BatchNorm" (``gatejax.detectors.gatenet.train.recalibrate_batch_stats``).
    """
    _, updates = _module(variables, images, grid, bn_momentum=0.0).apply(
        variables, images, train=True, mutable=["batch_stats"]
    )
    return updates["batch_stats"]


def apply_eval(variables: Variables, images_float01: jax.Array, grid: tuple[int, int]) -> jax.Array:
    """Inference (BatchNorm with running statistics): (B, H, W, 3) float [0, 1] -> (B, R, C, 5).

    ``grid`` is static (bind it with ``functools.partial`` before ``jax.jit``/export); the
    head's size fixes only R*C, so it cannot be read back from ``variables``.
    """
    return _module(variables, images_float01, grid).apply(variables, images_float01, train=False)


def count_params(tree: Any) -> int:
    """Number of scalars in a pytree (e.g. ``variables["params"]``)."""
    return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))
