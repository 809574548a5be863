"""Targets and shuffled mini-batch indices for a decoded :class:`~gatejax.data.audr.Dataset`."""

from __future__ import annotations

from typing import Iterator

import jax
import numpy as np

from gatejax import encoding
from gatejax.data.audr import Dataset


def targets(ds: Dataset, grid: tuple[int, int], indices: np.ndarray | None = None) -> np.ndarray:
    """The ``(N, R, C, 5)`` float32 grid targets of ``ds`` (or of ``ds[indices]``)."""
    sel = slice(None) if indices is None else np.asarray(indices, dtype=np.int64)
    enc = jax.jit(
        jax.vmap(lambda c, d, y, m: encoding.encode(c, d, y, m, tuple(grid), ds.size)),
    )
    out = enc(ds.center_px[sel], ds.distance_m[sel], ds.yaw_rad[sel], ds.mask[sel])
    return np.asarray(out, dtype=np.float32)


def batches(
    n: int,
    batch_size: int,
    seed: int,
    epoch: int,
    shuffle: bool = True,
    drop_last: bool = True,
) -> Iterator[np.ndarray]:
    """Index arrays of one epoch; the order depends only on ``(seed, epoch)``."""
    if batch_size <= 0:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    order = np.random.default_rng([seed, epoch]).permutation(n) if shuffle else np.arange(n)
    stop = n - n % batch_size if drop_last else n
    for start in range(0, stop, batch_size):
        yield order[start : start + batch_size]


def num_batches(n: int, batch_size: int, drop_last: bool = True) -> int:
    """How many batches :func:`batches` yields."""
    return n // batch_size if drop_last else -(-n // batch_size)
