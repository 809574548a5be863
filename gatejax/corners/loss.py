"""Loss of the corner UNet: weighted MSE on the heatmaps + masked L2 on the PAFs (pure jnp).

Per image, summed over cells (OpenPose's L2 on confidence maps and PAFs), averaged over the
batch::

    L_corners = sum_p sum_k (1 + peak * C*_k(p)) (C_k(p) - C*_k(p))^2
    L_PAFs    = sum_p sum_limb W_limb(p) |E_limb(p) - E*_limb(p)|^2
    L         = heatmap * L_corners + paf * L_PAFs

``C*`` and ``E*`` are :mod:`gatejax.corners.targets`; ``W`` its PAF mask. ``peak`` weighs
the cells near a corner up (they are a few dozen among thousands of background cells). It
is zero exactly at the target and positive elsewhere (every weight is >= 1 or the mask).
The weights are data (:class:`LossWeights`), not constants, so they can be swept.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gatejax.corners.model import split


class LossWeights(NamedTuple):
    heatmap: float = 1.0
    paf: float = 1.0
    peak: float = 10.0


def loss(outputs: jax.Array, target: dict[str, jax.Array], weights: LossWeights = LossWeights()):
    """``(total, {"heatmap": L_corners, "paf": L_PAFs})`` of raw outputs ``(B, h, w, 12)``
    against :func:`gatejax.corners.targets.batch_targets`."""
    heat, paf = split(outputs)
    t_heat = target["heatmaps"]
    w = 1.0 + weights.peak * t_heat
    batch = outputs.shape[0]
    l_heat = jnp.sum(w * jnp.square(heat - t_heat)) / batch
    l_paf = jnp.sum(target["paf_mask"][..., None] * jnp.square(paf - target["pafs"])) / batch
    return weights.heatmap * l_heat + weights.paf * l_paf, {"heatmap": l_heat, "paf": l_paf}
