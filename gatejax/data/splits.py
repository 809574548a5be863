"""A dataset decoded at the network input size with its train / val / test indices (disk edge).

:func:`load_data` is what every training and evaluation path reads: the driver, the sweep
and ``experiments.evaluate`` see the same arrays and splits. :func:`fingerprint` identifies
the data of a run (annotations, splits, camera, input size), so a resumed run or a rerun
sweep can tell that its dataset changed.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gatejax.data import audr

BATCH_KEYS = ("images", "center_px", "distance_m", "yaw_rad", "mask")


@dataclass
class Data:
    """The decoded dataset and the index arrays of its splits."""

    ds: Any  # gatejax.data.audr.Dataset
    arrays: dict[str, np.ndarray]  # the BATCH_KEYS arrays of every sample
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray
    root: str
    fingerprint: str

    def split(self, name: str) -> np.ndarray:
        """Indices of ``train``, ``val``, ``test`` or ``all``."""
        if name == "all":
            return np.arange(len(self.ds))
        if name not in ("train", "val", "test"):
            raise ValueError(f"split must be train, val, test or all, got {name!r}")
        return getattr(self, name)


def fingerprint(root: str | Path, size: tuple[int, int]) -> str:
    """Hash of what defines a dataset for training: annotations, split files, camera, input size."""
    root = Path(root)
    h = hashlib.sha256(f"{tuple(size)}|".encode())
    for name in (audr.ANNOTATIONS, audr.CAMERA, *(f"{s}-indices.npy" for s in audr.SPLITS)):
        p = root / name
        h.update(name.encode() + b"|")
        if p.exists():
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def check_splits(splits: dict[str, np.ndarray], n: int, where: str) -> None:
    """Every split in ``0..n-1``, without repeats, and no sample in two splits."""
    for name, idx in splits.items():
        bad = (idx < 0) | (idx >= n)
        if bad.any():
            raise audr.DatasetError(f"{where}: {name} index {int(idx[bad][0])} is outside 0..{n - 1}")
        if len(np.unique(idx)) != len(idx):
            raise audr.DatasetError(f"{where}: the {name} split lists a sample twice")
    names = list(splits)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            common = np.intersect1d(splits[a], splits[b])
            if common.size:
                raise audr.DatasetError(
                    f"{where}: {common.size} samples are in both the {a} and the {b} split (e.g. {int(common[0])})")


def load_data(root: str | Path, image_size: tuple[int, int], seed: int = 0,
              interpolation: str = "nearest", need_train: bool = True) -> Data:
    """Read a dataset folder at ``image_size`` (W, H); carve a validation split if it has none.

    The authors' format has only train and test indices; then the last 10% of a
    permutation (seeded by ``seed``) of the training indices becomes the validation split.
    The carve is a property of the data, not of a run: every script uses the default seed,
    so runs of any training seed, the sweep and ``experiments.evaluate`` see the same splits.
    A folder without a training index file trains on the samples no other split lists.
    ``need_train=False`` (the commands that only read a dataset) accepts an empty training
    split, e.g. a folder of evaluation data with only ``test-indices.npy``.

    Raises:
      DatasetError: a missing folder or bad files (from :func:`gatejax.data.audr.read_dataset`),
        indices out of range, repeated or shared by two splits, or (with ``need_train``) an
        empty training split.
    """
    if not Path(root).exists():
        raise audr.DatasetError(f"dataset {root} does not exist")
    ds = audr.read_dataset(root, size=tuple(image_size), interpolation=interpolation)
    val = np.asarray(ds.splits.get("val", np.zeros(0, np.int64)), np.int64)
    test = np.asarray(ds.splits.get("test", np.zeros(0, np.int64)), np.int64)
    rest = np.setdiff1d(np.arange(len(ds)), np.concatenate([val, test])) if len(ds) else np.zeros(0, np.int64)
    train = np.asarray(ds.splits.get("train", rest), np.int64)
    check_splits({"train": train, "val": val, "test": test}, len(ds), str(root))
    if train.size == 0 and need_train:
        raise audr.DatasetError(f"{root}: the training split is empty")
    if val.size == 0 and train.size >= 10:
        perm = np.random.default_rng(seed).permutation(train)
        cut = len(perm) - len(perm) // 10
        train, val = np.sort(perm[:cut]), np.sort(perm[cut:])
    arrays = {
        "images": ds.images,
        "center_px": ds.center_px,
        "distance_m": ds.distance_m,
        "yaw_rad": ds.yaw_rad,
        "mask": ds.mask,
    }
    return Data(ds=ds, arrays=arrays, train=train, val=val, test=test, root=str(root),
                fingerprint=fingerprint(root, image_size))
