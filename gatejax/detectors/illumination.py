"""Test-time illumination: images at another exposure gain, as the detector's camera would give them.

:func:`apply_gain` multiplies the pixel values by ``gain`` and clips them to the valid range;
uint8 images are rounded back to uint8, as the camera's 8-bit output at that exposure (so a
dark image loses levels, a bright one saturates). The gain acts on the stored values (the
camera's tone-mapped output, not linear light). PencilNet (``gatejax.detectors.input_filters``)
tests illumination on real images recorded under dimmer lights, not with a synthetic gain or
gamma; this module models the change as the gain alone.

:func:`with_gain` gives a dataset (:class:`gatejax.data.splits.Data`) whose images the
detector sees at the gain: :func:`gatejax.detectors.scoring.score` of it scores any family
under that illumination, after loading and before the detector's own input transform, with
the labels unchanged. Gain 1 leaves every byte as it is. :func:`filter_change` measures how
much an input filter's output moves under a gain, without a network. Nothing here reads,
writes or prints.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gatejax.detectors import input_filters

CHUNK = 256  # images gained (or filtered) at a time: bounds the memory of a large split


def check_gain(gain: float) -> float:
    """``gain`` as a float; ValueError unless it is finite and > 0."""
    g = float(gain)
    if not (np.isfinite(g) and g > 0):
        raise ValueError(f"gain must be a finite number > 0, got {gain}")
    return g


def apply_gain(images: jax.Array, gain: float) -> jax.Array:
    """``images * gain`` clipped: float images to [0, 1] (float32); uint8 images rounded to the
    nearest level (ties to even) and clipped to 0..255 (uint8). Gain 1 is the identity."""
    return _scale(jnp.asarray(images), jnp.float32(check_gain(gain)))


def _scale(images: jax.Array, gain: jax.Array) -> jax.Array:
    if images.dtype == jnp.uint8:
        return jnp.clip(jnp.round(images.astype(jnp.float32) * gain), 0, 255).astype(jnp.uint8)
    return jnp.clip(images.astype(jnp.float32) * gain, 0.0, 1.0)


_scale_jit = jax.jit(_scale)


def _gain_jit(images, gain: float) -> jax.Array:
    return _scale_jit(jnp.asarray(images), jnp.float32(gain))


def gained(images: np.ndarray, gain: float) -> np.ndarray:
    """:func:`apply_gain` of a numpy batch, :data:`CHUNK` images at a time, as numpy."""
    gain = check_gain(gain)
    if len(images) == 0:
        return np.array(images, copy=True)
    return np.concatenate([np.asarray(_gain_jit(images[s: s + CHUNK], gain)) for s in range(0, len(images), CHUNK)])


def with_gain(data, gain: float, indices: np.ndarray | None = None):
    """A copy of ``data`` (:class:`gatejax.data.splits.Data`) whose images at ``indices``
    (default all) are at ``gain`` (:func:`apply_gain`); labels, splits and the other images as
    they are. ``data`` is not modified."""
    images = np.array(data.ds.images, copy=True)
    idx = np.arange(len(images)) if indices is None else np.asarray(indices, np.int64)
    images[idx] = gained(images[idx], gain)
    ds = dataclasses.replace(data.ds, images=images)
    return dataclasses.replace(data, ds=ds, arrays={**data.arrays, "images": images})


@jax.jit
def _change_sums(filtered: jax.Array, reference: jax.Array) -> tuple[jax.Array, jax.Array]:
    return jnp.sum(jnp.abs(filtered - reference)), jnp.sum(jnp.abs(reference))


def filter_change(images: np.ndarray, name: str, gain: float) -> float:
    """How far input filter ``name`` moves under ``gain``: ``sum |f(gain x) - f(x)| / sum |f(x)|``
    over uint8 ``images`` ``(N, H, W, 3)`` (``f`` = :func:`gatejax.detectors.input_filters.apply`,
    the gain by :func:`apply_gain`, so the filter sees what the detector would). 0 is a filter
    blind to the gain; ``none`` gives about ``|gain - 1|`` (less where pixels clip)."""
    input_filters.check(name)
    gain = check_gain(gain)
    moved = total = 0.0
    for s in range(0, len(images), CHUNK):
        chunk = jnp.asarray(images[s: s + CHUNK])
        ref = input_filters.apply(name, chunk)
        d, t = _change_sums(input_filters.apply(name, _gain_jit(chunk, gain)), ref)
        moved, total = moved + float(d), total + float(t)
    return moved / total if total > 0 else float("nan")
