"""The corner UNet's train pass with every conv3x3 + BatchNorm + ReLU block in oneDNN.

:func:`apply_train` computes what :func:`gatejax.detectors.corners.model.apply_train` does, on
the same ``variables`` tree (Flax's names ``conv_{down,up}{level}_{k}``, ``bn_...``,
``conv_head``), with each block by :func:`gatejax.training.onednn.block_train`: the oneDNN
convolution, then one oneDNN call for training-mode BatchNorm + ReLU (and, where the block's
output is pooled and nothing else reads it, the 2x2 max-pool). The rest stays XLA's: the
max-pool after a skip that the decoder reads (the skip is the unpooled map), the nearest
upsampling with its edge padding, the concatenation and the 1x1 head.

Which skips the decoder reads: levels ``log2(stride)`` to ``depth - 1``. Below the output
level (stride 2 and up) the skip is never read, so its block pools in the same oneDNN call.

Same math as the Flax module within float32 round-off, with the two differences of
:mod:`gatejax.training.onednn.fused`: the blocks' conv biases are folded into the returned batch
means (their gradients are exactly zero, round-off in XLA's path) and oneDNN's pool backward
sends a window's cotangent to its first maximum (exact ties of positive activations only).
The running averages follow Flax's update, ``m * old + (1 - m) * batch`` with ``m`` the
architecture's ``bn_momentum``. ``tests/test_corners_fused.py`` checks it against the module.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

from gatejax.detectors.corners import model as M
from gatejax.detectors.gatenet.fastconv import max_pool_2x2
from gatejax.training.onednn.fused import block_train


def apply_train(variables: M.Variables, images: jax.Array, arch: M.Arch) -> tuple[jax.Array, Any]:
    """As :func:`gatejax.detectors.corners.model.apply_train`: ``(outputs (B, h, w, channels),
    new batch_stats)`` for float32 ``images`` (B, H, W, 3), BatchNorm in train mode."""
    arch = M.Arch(*arch)
    params, stats = variables["params"], variables["batch_stats"]
    momentum = float(arch.bn_momentum)
    new_stats = {}

    def block(x, name: str, pool: bool = False):
        for k in range(2):
            conv, bn = params[f"conv_{name}_{k}"], params[f"bn_{name}_{k}"]
            x, mean, var = block_train(x, conv["kernel"], conv["bias"], bn["scale"], bn["bias"], pool and k == 1)
            old = stats[f"bn_{name}_{k}"]
            new_stats[f"bn_{name}_{k}"] = {"mean": momentum * old["mean"] + (1 - momentum) * mean,
                                           "var": momentum * old["var"] + (1 - momentum) * var}
        return x

    out_level = int(arch.stride).bit_length() - 1
    skips = {}
    x = images
    for level in range(int(arch.depth) + 1):
        name = f"down{level}"
        if level == int(arch.depth):
            x = block(x, name)
        elif level < out_level:  # no decoder block reads this skip: pool in the block's call
            x = block(x, name, pool=True)
        else:
            skips[level] = block(x, name)
            x = max_pool_2x2(skips[level])
    for level in reversed(range(out_level, int(arch.depth))):
        skip = skips[level]
        x = jnp.concatenate([M._upsample_to(x, skip.shape[1:3]), skip], axis=-1)
        x = block(x, f"up{level}")
    head = params["conv_head"]
    # Flax's 1x1 'SAME' nn.Conv: the same lax call, then the bias
    out = lax.conv_general_dilated(x, head["kernel"], (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return out + head["bias"], new_stats
