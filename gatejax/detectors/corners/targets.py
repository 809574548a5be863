"""Training targets of the corner UNet from the corner labels (pure jnp; jit / vmap per image).

Labels are those of :class:`gatejax.data.audr.Dataset`: ``corners_px (G, 4, 2)`` input
pixels (TL, TR, BR, BL), ``visible (G, 4)``, and ``gate_mask (G,)`` (padding False).

* Heatmaps (OpenPose's confidence maps): channel ``k`` is the max over gates of
  ``exp(-|p - c_gk|^2 / (2 sigma^2))`` at the cell centres ``p``, for the *visible* corners
  only: an occluded or out-of-image corner has no peak (a detector cannot see it).
* PAFs (OpenPose's part affinity fields): for limb ``(k, l)`` of a gate with both corners
  visible, the unit vector ``u = (c_l - c_k) / |c_l - c_k|`` on the cells within
  ``width_px`` of the segment (``0 <= (p - c_k).u <= |c_l - c_k|``, distance to the line
  ``<= width_px``); the mean where several gates' limbs overlap, zero elsewhere.
* PAF loss mask: 0 on the band of a limb with an *invisible* end (the edge may well be in
  view, but grouping never uses it: training it to zero would contradict the same edge's
  look when both ends are visible), 1 elsewhere; a band of a fully visible limb stays 1.
  Bands are drawn only when both ends lie within one image size of the image (labels far
  outside come from projections near the lens's field limit).
* Centre head (:func:`centre_targets`, from GateNet's labels ``center_px (G, 2)``,
  ``distance_m (G,)``, ``yaw_rad (G,)``): a Gaussian of ``centre_sigma_px`` at each gate's
  centre, clamped into the image first (``0 <= x <= W - 1``, likewise y: a centre outside
  goes to the border, where GateNet's encoder puts it in the nearest border cell), the max
  over gates; and at every cell ``(log d, sin 2 yaw, cos 2 yaw)`` of the gate whose Gaussian
  is the largest there, weighed by that Gaussian in the loss (the regression is only asked
  for near a centre). ``sin 2 yaw, cos 2 yaw`` carry the yaw modulo pi exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gatejax.detectors.corners import LIMBS
from gatejax.detectors.corners.model import output_shape

EPS = 1e-6


def cell_centres(image_size: tuple[int, int], stride: int) -> tuple[jax.Array, jax.Array]:
    """``(x (w,), y (h,))`` input-pixel centres of the output cells: ``s j + (s - 1) / 2``."""
    h, w = output_shape(image_size, stride)
    s = float(stride)
    return s * jnp.arange(w, dtype=jnp.float32) + (s - 1) / 2, s * jnp.arange(h, dtype=jnp.float32) + (s - 1) / 2


def heatmaps(corners_px: jax.Array, visible: jax.Array, image_size: tuple[int, int], stride: int,
             sigma_px: float) -> jax.Array:
    """``(h, w, 4)`` Gaussian corner heatmaps in [0, 1] (module docstring); ``sigma_px`` in input pixels."""
    xs, ys = cell_centres(image_size, stride)
    dx = xs[None, None, :, None] - corners_px[:, :, 0][:, None, None, :]  # (G, 1, w, 4)
    dy = ys[None, :, None, None] - corners_px[:, :, 1][:, None, None, :]  # (G, h, 1, 4)
    g = jnp.exp(-(dx**2 + dy**2) / (2.0 * sigma_px**2))
    g = jnp.where(visible[:, None, None, :], g, 0.0)
    return jnp.max(g, axis=0, initial=0.0)


def pafs(corners_px: jax.Array, visible: jax.Array, gate_mask: jax.Array, image_size: tuple[int, int],
         stride: int, width_px: float) -> tuple[jax.Array, jax.Array]:
    """``(paf (h, w, 4, 2), mask (h, w, 4))`` of the limbs :data:`gatejax.detectors.corners.LIMBS`."""
    xs, ys = cell_centres(image_size, stride)
    p = jnp.stack(jnp.broadcast_arrays(xs[None, :], ys[:, None]), -1)  # (h, w, 2)
    k, l = (jnp.array(i) for i in zip(*LIMBS))
    a, b = corners_px[:, k], corners_px[:, l]  # (G, 4, 2)
    d = b - a
    length = jnp.linalg.norm(d, axis=-1)  # (G, 4)
    u = d / jnp.maximum(length, EPS)[..., None]
    rel = p[None, :, :, None, :] - a[:, None, None]  # (G, h, w, 4, 2)
    # the dot product over the last axis of 2 written out: XLA:CPU ran jnp.sum over it as a library
    # reduction, the costliest op of the targets in a profile of the train step
    along = rel[..., 0] * u[:, None, None, :, 0] + rel[..., 1] * u[:, None, None, :, 1]
    perp = jnp.abs(rel[..., 0] * u[:, None, None, :, 1] - rel[..., 1] * u[:, None, None, :, 0])
    band = (along >= 0.0) & (along <= length[:, None, None]) & (perp <= width_px) & (length[:, None, None] > EPS)
    both = (visible[:, k] & visible[:, l] & gate_mask[:, None])[:, None, None]  # (G, 1, 1, 4)
    w, h = image_size
    near = (corners_px[..., 0] >= -w) & (corners_px[..., 0] <= 2 * w) & (corners_px[..., 1] >= -h) & (corners_px[..., 1] <= 2 * h)
    drawable = (near[:, k] & near[:, l] & gate_mask[:, None])[:, None, None]
    on = band & both
    count = jnp.sum(on, axis=0)  # (h, w, 4)
    total = jnp.sum(jnp.where(on[..., None], u[:, None, None], 0.0), axis=0)
    paf = total / jnp.maximum(count, 1)[..., None]
    ambiguous = jnp.any(band & drawable & ~both, axis=0)
    mask = jnp.where((count == 0) & ambiguous, 0.0, 1.0)
    return paf, mask


def targets(corners_px: jax.Array, visible: jax.Array, gate_mask: jax.Array, image_size: tuple[int, int],
            stride: int, sigma_px: float, paf_width_px: float) -> dict[str, jax.Array]:
    """All targets of one image: ``{"heatmaps" (h, w, 4), "pafs" (h, w, 4, 2), "paf_mask" (h, w, 4)}``."""
    visible = visible & gate_mask[:, None]
    paf, mask = pafs(corners_px, visible, gate_mask, image_size, stride, paf_width_px)
    return {"heatmaps": heatmaps(corners_px, visible, image_size, stride, sigma_px), "pafs": paf, "paf_mask": mask}


def centre_targets(center_px: jax.Array, distance_m: jax.Array, yaw_rad: jax.Array, gate_mask: jax.Array,
                   image_size: tuple[int, int], stride: int, sigma_px: float) -> dict[str, jax.Array]:
    """``{"centre" (h, w), "centre_reg" (h, w, 3)}`` of one image (module docstring)."""
    xs, ys = cell_centres(image_size, stride)
    w, h = image_size
    cx = jnp.clip(center_px[:, 0], 0.0, w - 1.0)
    cy = jnp.clip(center_px[:, 1], 0.0, h - 1.0)
    g = jnp.exp(-((xs[None, None, :] - cx[:, None, None]) ** 2 + (ys[None, :, None] - cy[:, None, None]) ** 2)
                / (2.0 * sigma_px**2))  # (G, h, w)
    g = jnp.where(gate_mask[:, None, None], g, 0.0)
    heat = jnp.max(g, axis=0, initial=0.0)
    owner = jnp.argmax(g, axis=0)  # (h, w): the gate of the largest Gaussian (any gate where all are 0)
    reg = jnp.stack([jnp.log(jnp.maximum(distance_m, 1e-3)), jnp.sin(2.0 * yaw_rad), jnp.cos(2.0 * yaw_rad)], -1)
    return {"centre": heat, "centre_reg": reg[owner]}


def batch_targets(corners_px, visible, gate_mask, image_size, stride, sigma_px, paf_width_px):
    """:func:`targets` over a leading batch axis (``vmap``)."""
    fn = lambda c, v, m: targets(c, v, m, tuple(image_size), int(stride), sigma_px, paf_width_px)  # noqa: E731
    return jax.vmap(fn)(corners_px, visible, gate_mask)


def batch_centre_targets(center_px, distance_m, yaw_rad, gate_mask, image_size, stride, sigma_px):
    """:func:`centre_targets` over a leading batch axis (``vmap``)."""
    fn = lambda c, d, y, m: centre_targets(c, d, y, m, tuple(image_size), int(stride), sigma_px)  # noqa: E731
    return jax.vmap(fn)(center_px, distance_m, yaw_rad, gate_mask)
