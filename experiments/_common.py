"""Helpers shared by the experiment scripts (the edge: paths, argument parsing, caching)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

DEFAULT_SAMPLES = 3000
DEFAULT_SEED = 0
DEFAULT_SIZE = (160, 120)


def _parse_pair(text: str, what: str, example: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what} such as {example}, got {text!r}") from None
    if a <= 0 or b <= 0:
        raise argparse.ArgumentTypeError(f"{what} must be positive, got {text!r}")
    return a, b


def parse_size(text: str) -> tuple[int, int]:
    """``'160x120'`` -> ``(160, 120)`` (width x height)."""
    return _parse_pair(text, "WIDTHxHEIGHT", "160x120")


def parse_grid(text: str) -> tuple[int, int]:
    """``'3x4'`` -> ``(3, 4)`` (rows x columns)."""
    return _parse_pair(text, "ROWSxCOLS", "3x4")


def cache_root() -> Path:
    """Where generated datasets are cached: ``$GATEJAX_CACHE`` or ``./data``."""
    return Path(os.environ.get("GATEJAX_CACHE", "data"))


def default_dataset(
    samples: int = DEFAULT_SAMPLES,
    seed: int = DEFAULT_SEED,
    size: tuple[int, int] = DEFAULT_SIZE,
    progress: bool = True,
) -> Path:
    """The synthetic dataset for ``(samples, seed, size)``, generated once and then reused."""
    from gatejax.data import synthetic

    root = cache_root() / f"synthetic-{samples}-s{seed}-{size[0]}x{size[1]}"
    if (root / "annotations.json").exists() and (root / "test-indices.npy").exists():
        return root
    tmp = root.with_name(root.name + ".partial")
    synthetic.generate_dataset(tmp, samples=samples, seed=seed, size=size, progress=progress)
    if root.exists():
        import shutil

        shutil.rmtree(root)
    tmp.rename(root)
    return root
