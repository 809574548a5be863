"""The corner UNet (Flax ``linen``): corner heatmaps and Part Affinity Fields on a grid.

A UNet (Ronneberger et al. 2015) with ``depth`` 2x2 max-poolings: level ``l`` has two
3x3 conv + BatchNorm + ReLU blocks of ``width * 2**l`` channels; the decoder upsamples
(nearest, 2x), concatenates the encoder's skip of the same level and applies two blocks,
down to level ``log2(stride)``; a 1x1 conv gives :data:`CHANNELS` outputs there:

* ``[..., 0:4]`` corner heatmaps TL, TR, BR, BL (linear: regressed onto Gaussians);
* ``[..., 4:12]`` PAFs of the limbs TL-TR, TR-BR, BR-BL, BL-TL, ``(x, y)`` per limb;
* with ``centre`` (the centre head, CenterNet's "objects as points", Zhou et al. 2019),
  ``[..., 12:16]``: a heatmap of gate centres (linear, regressed onto Gaussians), and at
  each cell the log distance (m) and ``(sin 2 yaw, cos 2 yaw)`` of the gate centred there:
  GateNet's three quantities for gates the corners cannot place (too close, partly outside
  the image, occluded).

Odd sizes: pooling drops a trailing row/column (Keras 'valid', as GateNet); the decoder
pads its upsampled map by edge values to the skip's size. The output grid is then
:func:`output_shape` and cell ``(i, j)`` is centred on input pixel ``(s j + (s-1)/2,
s i + (s-1)/2)`` (package docstring).

Used through pure functions of ``variables = {"params", "batch_stats"}`` like
:mod:`gatejax.detectors.gatenet.model`: :func:`init_variables`, :func:`apply_train`, :func:`apply_eval`.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from gatejax.detectors.gatenet.model import BN_EPSILON, max_pool_2x2

Variables = dict[str, Any]
N_CORNERS = 4
N_LIMBS = 4
CHANNELS = N_CORNERS + 2 * N_LIMBS
CENTRE_CHANNELS = 4  # centre heatmap, log distance, sin 2 yaw, cos 2 yaw


class Arch(NamedTuple):
    """The static shape of the network (hashable: a ``jit`` static argument)."""

    depth: int = 3  # 2x2 poolings
    width: int = 8  # channels of level 0; level l has width * 2**l
    stride: int = 2  # output stride: 1, 2, 4 ... <= 2**depth
    bn_momentum: float = 0.9  # running averages for eval mode (GateNet's 0.997 lags short runs)
    centre: int = 0  # 1: the centre head's CENTRE_CHANNELS after the CHANNELS (module docstring)


def check_arch(arch: Arch, image_size: tuple[int, int]) -> None:
    """ValueError naming the field when ``arch`` cannot run on ``image_size=(W, H)``."""
    if int(arch.depth) < 0:
        raise ValueError(f"depth must be >= 0, got {arch.depth}")
    if int(arch.width) < 1:
        raise ValueError(f"width must be >= 1, got {arch.width}")
    s = int(arch.stride)
    if s < 1 or s & (s - 1) or s > 2 ** int(arch.depth):
        raise ValueError(f"stride must be a power of 2 from 1 to 2**depth = {2 ** int(arch.depth)}, got {s}")
    if not 0.0 <= float(arch.bn_momentum) < 1.0:
        raise ValueError(f"bn_momentum must be in [0, 1), got {arch.bn_momentum}")
    if int(arch.centre) not in (0, 1):
        raise ValueError(f"centre (the centre head) must be 0 or 1, got {arch.centre}")
    w, h = image_size
    if (w >> int(arch.depth)) < 1 or (h >> int(arch.depth)) < 1:
        raise ValueError(f"input size {w}x{h} is too small for depth {arch.depth} (2x2 poolings)")


def output_shape(image_size: tuple[int, int], stride: int) -> tuple[int, int]:
    """``(h, w)`` of the output grid for ``image_size=(W, H)``: ``log2(stride)`` floor halvings."""
    w, h = int(image_size[0]), int(image_size[1])
    for _ in range(int(stride).bit_length() - 1):
        w, h = w // 2, h // 2
    return h, w


def _upsample_to(x: jax.Array, shape: tuple[int, int]) -> jax.Array:
    """Nearest 2x upsampling, edge-padded (or cropped) to ``shape=(h, w)``.

    The edge rows and columns are concatenated only along an axis that needs them: ``jnp.pad(mode="edge")``
    builds a concatenation on every axis even at zero width, and its transpose (a pad of the whole map per
    axis and side) slowed the train step (``python -m benchmarks.corner_speed --only onednn,onednn-edge-pad``)."""
    x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
    for axis, size in ((1, int(shape[0])), (2, int(shape[1]))):
        n = size - x.shape[axis]
        if n < 0:
            x = lax.slice_in_dim(x, 0, size, axis=axis)
        elif n > 0:
            edge = lax.slice_in_dim(x, x.shape[axis] - 1, x.shape[axis], axis=axis)
            x = jnp.concatenate([x, *[edge] * n], axis=axis)
    return x


class CornerUNet(nn.Module):
    """UNet -> ``(B, h, w, channels(centre))`` (module docstring)."""

    depth: int = 3
    width: int = 8
    stride: int = 2
    bn_momentum: float = 0.9
    centre: int = 0

    def _block(self, x, features: int, name: str, train: bool):
        init = nn.initializers.he_normal()
        for k in range(2):
            x = nn.Conv(features, (3, 3), padding="SAME", kernel_init=init, name=f"conv_{name}_{k}")(x)
            x = nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum, epsilon=BN_EPSILON,
                             name=f"bn_{name}_{k}")(x)
            x = nn.relu(x)
        return x

    @nn.compact
    def __call__(self, images: jax.Array, train: bool) -> jax.Array:
        """images (B, H, W, 3) float in [0, 1] -> (B, h, w, channels(centre))."""
        skips = []
        x = images
        for level in range(self.depth + 1):
            x = self._block(x, self.width * 2**level, f"down{level}", train)
            if level < self.depth:
                skips.append(x)
                x = max_pool_2x2(x)
        out_level = int(self.stride).bit_length() - 1
        for level in reversed(range(out_level, self.depth)):
            skip = skips[level]
            x = jnp.concatenate([_upsample_to(x, skip.shape[1:3]), skip], axis=-1)
            x = self._block(x, self.width * 2**level, f"up{level}", train)
        # small initial outputs: a He-normal head starts the per-image sums of squares in the 10^4
        head_init = nn.initializers.normal(1e-2)
        return nn.Conv(channels(self.centre), (1, 1), kernel_init=head_init, name="conv_head")(x)


def channels(centre: int) -> int:
    """Output channels: :data:`CHANNELS`, plus :data:`CENTRE_CHANNELS` with the centre head."""
    return CHANNELS + (CENTRE_CHANNELS if int(centre) else 0)


def _module(arch: Arch) -> CornerUNet:
    return CornerUNet(int(arch.depth), int(arch.width), int(arch.stride), float(arch.bn_momentum), int(arch.centre))


def init_variables(rng: jax.Array, arch: Arch, image_size: tuple[int, int]) -> Variables:
    """Fresh He-normal variables ``{"params", "batch_stats"}`` for ``image_size=(W, H)``."""
    check_arch(arch, image_size)
    w, h = image_size
    return _init(rng, jnp.zeros((1, h, w, 3), jnp.float32), Arch(*arch))


@functools.partial(jax.jit, static_argnums=(2,))
def _init(rng, dummy, arch: Arch) -> Variables:
    v = _module(arch).init(rng, dummy, train=False)
    return {"params": v["params"], "batch_stats": v["batch_stats"]}


def apply_train(variables: Variables, images: jax.Array, arch: Arch) -> tuple[jax.Array, Any]:
    """Train mode (batch statistics): ``(outputs (B, h, w, CHANNELS), new batch_stats)``."""
    out, updates = _module(arch).apply(variables, images, train=True, mutable=["batch_stats"])
    return out, updates["batch_stats"]


def apply_eval(variables: Variables, images_float01: jax.Array, arch: Arch) -> jax.Array:
    """Inference (running statistics): (B, H, W, 3) float [0, 1] -> (B, h, w, CHANNELS)."""
    return _module(arch).apply(variables, images_float01, train=False)


def split(outputs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(heatmaps (..., h, w, 4), pafs (..., h, w, 4, 2))`` of the raw outputs (a centre
    head's channels, if any, are left out: :func:`centre_maps`)."""
    heat = outputs[..., :N_CORNERS]
    paf = outputs[..., N_CORNERS:CHANNELS].reshape(*outputs.shape[:-1], N_LIMBS, 2)
    return heat, paf


def centre_maps(outputs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(centre heatmap (..., h, w), regression (..., h, w, 3): log distance, sin 2 yaw,
    cos 2 yaw)`` of the raw outputs of a UNet with the centre head."""
    if outputs.shape[-1] != CHANNELS + CENTRE_CHANNELS:
        raise ValueError(f"outputs have {outputs.shape[-1]} channels; the centre head's are "
                         f"{CHANNELS}..{CHANNELS + CENTRE_CHANNELS - 1} (a UNet trained with centre_head=1)")
    return outputs[..., CHANNELS], outputs[..., CHANNELS + 1:CHANNELS + CENTRE_CHANNELS]


def merge(heatmaps: jax.Array, pafs: jax.Array) -> jax.Array:
    """Inverse of :func:`split`."""
    return jnp.concatenate([heatmaps, pafs.reshape(*pafs.shape[:-2], 2 * N_LIMBS)], axis=-1)
