"""The cached default synthetic dataset (a disk edge): rendered once, then reused."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

DEFAULT_SAMPLES = 3000
DEFAULT_SEED = 0
DEFAULT_SIZE = (160, 120)


def cache_root() -> Path:
    """Where generated datasets are cached: ``$GATEJAX_CACHE`` or ``./data``."""
    return Path(os.environ.get("GATEJAX_CACHE", "data"))


def default_dataset(
    samples: int = DEFAULT_SAMPLES,
    seed: int = DEFAULT_SEED,
    size: tuple[int, int] = DEFAULT_SIZE,
    progress: bool = True,
) -> Path:
    """The synthetic dataset for ``(samples, seed, size)``, generated once and then reused.

    Lives at ``cache_root()/synthetic-<samples>-s<seed>-<W>x<H>``; it is rendered into a
    ``.partial`` folder and renamed when complete, so an interrupted render is redone.
    """
    from gatejax.data import synthetic

    root = cache_root() / f"synthetic-{samples}-s{seed}-{size[0]}x{size[1]}"
    if (root / "annotations.json").exists() and (root / "test-indices.npy").exists():
        return root
    tmp = root.with_name(root.name + ".partial")
    synthetic.generate_dataset(tmp, samples=samples, seed=seed, size=size, progress=progress)
    if root.exists():
        shutil.rmtree(root)
    tmp.rename(root)
    return root
