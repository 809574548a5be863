"""The training stacks of one or several sequences and their batches (numpy, pure).

:class:`Samples` holds the preprocessed frames of the sequences end to end, Eq. 1's target of
every frame and the world-from-body rotation Eq. 1 and Eq. 2 turn it with. A batch
(:func:`batch_of`) is the stacks ending at some frames; :func:`batches` draws one epoch of
them:

* ``segment_length`` K = 1: ``batch_size`` stacks shuffled by ``(seed, epoch)``
  (:func:`gatejax.data.batching.batches`), every stack once an epoch;
* K > 1: ``batch_size / K`` *windows* of K consecutive stacks of one sequence (a window never
  crosses a sequence's end), their first stacks distinct starts of a permutation of every
  window start drawn from ``(seed, epoch)``; windows may overlap. An epoch is as many stacks
  as at K = 1 (``n // batch_size`` batches; fewer when there are fewer windows), so the step
  count of an epoch does not depend on K. The rows of a batch are window-major: rows
  ``j K .. j K + K - 1`` are window j, oldest stack first (what
  :func:`gatejax.egomotion.train.segment_loss` sums over).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from gatejax.data import batching
from gatejax.egomotion import sequences as S


@dataclass
class Samples:
    """The preprocessed frames of one sequence, or of several end to end
    (:func:`concat_samples`), and Eq. 1's targets."""

    grey: np.ndarray  # (T, S, S) uint8
    edges: np.ndarray  # (T, S, S) uint8
    target_m: np.ndarray  # (T - 1, 3) float32: row i - 1 is p^c_i (NaN at a sequence's first frame)
    starts: tuple[int, ...] = (0,)  # the first frame of each sequence
    rot_w: np.ndarray | None = None  # (T - 1, 3, 3) float32: row i - 1 is R(q_{i-1}), body -> world

    @property
    def ends(self) -> np.ndarray:
        """The frames a full stack ends at: ``start + STACK - 1 .. stop - 1`` of each sequence
        (no stack spans two)."""
        stops = (*self.starts[1:], len(self.grey))
        return np.concatenate([np.arange(a + S.STACK - 1, b) for a, b in zip(self.starts, stops)])

    @property
    def stacks_per_sequence(self) -> list[int]:
        """How many of :attr:`ends` each sequence holds, in order."""
        stops = (*self.starts[1:], len(self.grey))
        return [max(0, b - a - (S.STACK - 1)) for a, b in zip(self.starts, stops)]

    @property
    def fingerprint(self) -> str:
        """Of the frames, the targets and the sequences' starts (the rotations come from the
        same poses as the targets)."""
        h = hashlib.sha256()
        for a in (self.grey, self.edges, self.target_m):
            h.update(str(a.shape).encode())
            h.update(np.ascontiguousarray(a).tobytes())
        if self.starts != (0,):
            h.update(f"starts {list(self.starts)}".encode())
        return h.hexdigest()[:16]


def concat_samples(parts: list[Samples]) -> Samples:
    """One :class:`Samples` of several sequences' end to end (one of them: itself)."""
    if not parts:
        raise ValueError("no sequences to train on")
    if len(parts) == 1:
        return parts[0]
    gap = np.full((1, 3), np.nan, np.float32)  # the target of a first frame, which no stack ends at
    offsets = np.cumsum([0, *(len(p.grey) for p in parts[:-1])])
    starts = tuple(int(o + a) for o, p in zip(offsets, parts) for a in p.starts)
    target = np.concatenate([x for p in parts for x in (gap, p.target_m)][1:])
    rot = None
    if all(p.rot_w is not None for p in parts):
        rot = np.concatenate([x for p in parts for x in (np.full((1, 3, 3), np.nan, np.float32), p.rot_w)][1:])
    return Samples(np.concatenate([p.grey for p in parts]), np.concatenate([p.edges for p in parts]), target, starts,
                   rot)


def make_samples(seq: S.Sequence, config) -> Samples:
    """:func:`gatejax.egomotion.sequences.preprocess` of the sequence's frames at the
    config's size and thresholds (a :class:`gatejax.egomotion.train.EgoConfig`), its Eq. 1
    targets and the rotations of their frames."""
    if seq.frames is None or len(seq.frames) < S.STACK:
        raise ValueError(f"a sequence needs at least {S.STACK} frames for one stack")
    grey, edges = S.preprocess(seq.frames, config.input_size, config.canny_low, config.canny_high)
    return Samples(grey, edges, seq.relative_translations().astype(np.float32), (0,),
                   seq.rotation[:-1].astype(np.float32))


def batch_of(samples: Samples, ends: np.ndarray) -> dict[str, np.ndarray]:
    """The batch (:data:`gatejax.egomotion.train.BATCH_KEYS`) of the stacks ending at ``ends``;
    with the rotations when ``samples`` has them (``rot_w (B, 3, 3)``, of the frame before each
    stack's last)."""
    rows = np.asarray(ends) - 1
    out = {"grey": S.stacks(samples.grey, ends), "edges": S.stacks(samples.edges, ends),
           "target_m": samples.target_m[rows]}
    if samples.rot_w is not None:
        out["rot_w"] = samples.rot_w[rows]
    return out


def window_starts(samples: Samples, segment_length: int) -> np.ndarray:
    """Indices into :attr:`Samples.ends` of every stack that starts ``segment_length``
    consecutive stacks of its own sequence."""
    offsets = np.cumsum([0, *samples.stacks_per_sequence[:-1]])
    return np.concatenate([o + np.arange(max(0, n - segment_length + 1))
                           for o, n in zip(offsets, samples.stacks_per_sequence)]).astype(np.int64)


def steps_per_epoch(samples: Samples, batch_size: int, segment_length: int = 1) -> int:
    """Batches in an epoch (module docstring)."""
    n = len(samples.ends)
    if segment_length == 1:
        return batching.num_batches(n, batch_size)
    return min(n // batch_size, len(window_starts(samples, segment_length)) // (batch_size // segment_length))


def batches(samples: Samples, batch_size: int, segment_length: int, seed: int, epoch: int) -> Iterator[np.ndarray]:
    """Index arrays ``(batch_size,)`` into :attr:`Samples.ends` of one epoch (module docstring);
    the order depends only on ``(seed, epoch)``."""
    if segment_length < 1 or batch_size % segment_length:
        raise ValueError(f"batch_size ({batch_size}) must be a multiple of segment_length ({segment_length})")
    if segment_length == 1:
        yield from batching.batches(len(samples.ends), batch_size, seed, epoch)
        return
    starts = window_starts(samples, segment_length)
    order = starts[np.random.default_rng([seed, epoch]).permutation(len(starts))]
    per = batch_size // segment_length
    for k in range(steps_per_epoch(samples, batch_size, segment_length)):
        yield (order[k * per:(k + 1) * per, None] + np.arange(segment_length)).reshape(-1)
