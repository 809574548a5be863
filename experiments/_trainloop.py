"""The training loop with its I/O: data, orbax checkpoints, resume, early stopping, TensorBoard.

``gatejax.train`` is the pure core (state, steps); this module is the edge around it, in the
shape of the Flax examples' ``train_and_evaluate``. Layout of an output folder::

    OUT/latest/<step>/{state,meta}   last finished epoch (resume point), orbax
    OUT/best/<step>/{state,meta}     epoch with the lowest validation loss, orbax
    OUT/tb/                          TensorBoard event files (tensorboardX)
    OUT/config.json                  the TrainConfig of the run

``state`` holds ``params, batch_stats, opt_state, step, rng``; ``meta`` (JSON) holds the
config, ``steps_per_epoch``, the epoch counter, early-stopping state, the per-epoch history,
the data folder and the camera (if the dataset has one).

Resume: checkpoints are written at the end of every epoch (orbax finalises a checkpoint by
an atomic rename, so a SIGKILL leaves either the previous or the new one). A killed run
restarts the interrupted epoch from its beginning; since the batch order depends only on
``(seed, epoch)``, the augmentation key only on ``(seed, step)`` and the BatchNorm
recalibration batches on ``(seed, epoch)``, the resumed run
recomputes exactly what the uninterrupted run computes: identical losses, parameters and
history on the same machine.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from tensorboardX import SummaryWriter
from tqdm import tqdm

from gatejax import fisheye
from gatejax import metrics as gm
from gatejax import train as T
from gatejax.data import audr, batching
from gatejax.encoding import decode
from gatejax.loss import loss

from gatejax.checkpoint import (BEST, FORMAT, LATEST, CheckpointError, clean_json, read_meta,  # noqa: F401
                                restore_checkpoint, restore_for_inference, save_checkpoint)

TB = "tb"
_clean = clean_json
LOG_EVERY = 10  # steps between progress-bar / TensorBoard updates


# ----------------------------------------------------------------------------- data


@dataclass
class Data:
    """The decoded dataset and the index arrays of its splits."""

    ds: Any  # gatejax.data.audr.Dataset
    arrays: dict[str, np.ndarray]  # the BATCH_KEYS arrays of every sample
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray
    root: str


def load_data(root: str | Path, config: T.TrainConfig) -> Data:
    """Read a dataset folder at the network input size; carve a validation split if absent.

    The authors' format has only train and test indices; then the last 10% of a seeded
    permutation of the training indices becomes the validation split.
    """
    ds = audr.read_dataset(root, size=tuple(config.image_size))
    train = np.asarray(ds.splits.get("train", np.arange(len(ds))), np.int64)
    val = np.asarray(ds.splits.get("val", np.zeros(0, np.int64)), np.int64)
    test = np.asarray(ds.splits.get("test", np.zeros(0, np.int64)), np.int64)
    if val.size == 0 and train.size >= 10:
        perm = np.random.default_rng(config.seed).permutation(train)
        cut = len(perm) - len(perm) // 10
        train, val = np.sort(perm[:cut]), np.sort(perm[cut:])
    arrays = {
        "images": ds.images,
        "center_px": ds.center_px,
        "distance_m": ds.distance_m,
        "yaw_rad": ds.yaw_rad,
        "mask": ds.mask,
    }
    return Data(ds=ds, arrays=arrays, train=train, val=val, test=test, root=str(root))


_jit_loss = jax.jit(loss)


def predict(state: T.TrainState, data: Data, indices: np.ndarray, config: T.TrainConfig, weights=None):
    """Eval-mode predictions and targets ``(N, R, C, 5)`` for ``indices``, in fixed-size batches.

    The last batch is padded (and the padding dropped) so that one compiled step serves all.
    Returns ``(pred, target, loss_parts)``; ``loss_parts`` are per-sample means of Eq. 1.
    """
    weights = config.lambdas if weights is None else weights
    preds, targets = [], []
    bs = config.batch_size
    for start in range(0, len(indices), bs):
        idx = indices[start : start + bs]
        pad = np.concatenate([idx, np.full(bs - len(idx), idx[-1])]) if len(idx) < bs else idx
        _, pred, target = T.eval_step(state, T.select(data.arrays, pad), weights)
        preds.append(np.asarray(pred)[: len(idx)])
        targets.append(np.asarray(target)[: len(idx)])
    pred = np.concatenate(preds) if preds else np.zeros((0, *config.grid, 5), np.float32)
    target = np.concatenate(targets) if targets else np.zeros_like(pred)
    total, parts = _jit_loss(jnp.asarray(pred), jnp.asarray(target), weights)
    return pred, target, {"loss": float(total), **{k: float(v) for k, v in parts.items()}}


# ----------------------------------------------------------------------------- TensorBoard


def draw_centres(images: np.ndarray, pred: np.ndarray, target: np.ndarray, threshold: float, scale: int = 3) -> np.ndarray:
    """A row of images (HWC uint8) with true centres (green circles) and detections (red crosses)."""
    h, w = images.shape[1:3]
    tiles = []
    for img, p, t in zip(images, pred, target):
        big = cv2.resize(np.ascontiguousarray(img), (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
        truth, det = decode(t, 0.5, (w, h)), decode(p, threshold, (w, h))
        for (cx, cy), ok in zip(np.asarray(truth.center_px), np.asarray(truth.mask)):
            if ok:
                cv2.circle(big, (int(round(cx * scale)), int(round(cy * scale))), 3 * scale, (0, 255, 0), 2)
        for (cx, cy), ok in zip(np.asarray(det.center_px), np.asarray(det.mask)):
            if ok:
                cv2.drawMarker(big, (int(round(cx * scale)), int(round(cy * scale))), (255, 0, 0),
                               cv2.MARKER_CROSS, 4 * scale, 2)
        tiles.append(big)
    return np.concatenate(tiles, axis=1)


# ----------------------------------------------------------------------------- loop


def recalibrate(state: T.TrainState, data: Data, epoch: int) -> T.TrainState:
    """Precise-BN statistics from ``bn_recalibration_batches`` seeded training batches (no-op at 0)."""
    config = state.config
    k = min(config.bn_recalibration_batches, len(data.train) // config.batch_size)
    if k <= 0:
        return state
    rng = np.random.default_rng([config.seed, epoch, 1])
    idx = rng.choice(data.train, k * config.batch_size, replace=False)
    images = data.arrays["images"][idx].reshape(k, config.batch_size, *data.arrays["images"].shape[1:])
    return T.recalibrate_batch_stats(state, images)


def _epoch_summary(parts: dict[str, float], found: dict[str, Any]) -> dict[str, float]:
    overall = found["overall"]
    keys = ("e_c", "e_d", "e_theta", "precision", "recall", "false_negative_pct")
    return {**parts, **{k: overall[k] for k in keys}}


def train_and_evaluate(
    config: T.TrainConfig,
    data_root: str | Path,
    out_dir: str | Path,
    *,
    max_seconds: float | None = None,
    progress: bool = True,
    on_step: Callable[[int, int], None] | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train (or resume) a run in ``out_dir``; returns the final metadata.

    Args:
      config: the run's hyper-parameters; must equal the config of an existing run in
        ``out_dir`` (which is then resumed).
      data_root: dataset folder (AU-DR format).
      out_dir: output folder (see the module docstring).
      max_seconds: training-time budget (epochs incl. validation, counted over resumes): stop
        when another epoch as long as the last one would exceed it; None = no limit.
      progress: show a tqdm bar.
      on_step: ``on_step(epoch, global_step)`` after every step (tests kill the process here).
      log: where one-line messages go.
    """
    out = Path(out_dir)
    data = load_data(data_root, config)
    n_train = len(data.train)
    steps_per_epoch = batching.num_batches(n_train, config.batch_size)
    if steps_per_epoch == 0:
        raise ValueError(f"{n_train} training samples are fewer than one batch of {config.batch_size}")

    camera = None if data.ds.camera is None else fisheye.camera_to_dict(data.ds.camera)
    meta = {
        "format": FORMAT,
        "config": config.to_dict(),
        "steps_per_epoch": steps_per_epoch,
        "epoch": 0,
        "best_val_loss": None,
        "best_epoch": None,
        "bad_epochs": 0,
        "train_seconds": 0.0,
        "history": [],
        "finished": None,
        "data": str(data_root),
        "camera": camera,
    }
    if (out / LATEST).is_dir() and any(p.name.isdigit() for p in (out / LATEST).iterdir()):
        state, old = restore_checkpoint(out / LATEST)
        if state.config != config:
            raise CheckpointError(
                f"{out} holds a run with a different config; use another --out.\n"
                f"  saved:     {state.config}\n  requested: {config}"
            )
        if old["steps_per_epoch"] != steps_per_epoch:
            raise CheckpointError(f"{out}: the dataset changed ({old['steps_per_epoch']} steps per epoch saved, "
                                  f"{steps_per_epoch} now)")
        meta.update({k: old[k] for k in ("epoch", "best_val_loss", "best_epoch", "bad_epochs",
                                          "train_seconds", "history", "finished")})
        log(f"resuming {out} at epoch {meta['epoch']} (step {int(state.step)})")
    else:
        out.mkdir(parents=True, exist_ok=True)
        state = T.create_train_state(jax.random.PRNGKey(config.seed), config, steps_per_epoch)
    (out / "config.json").write_text(json.dumps(config.to_dict(), indent=1) + "\n")
    if meta["finished"]:
        log(f"{out}: run already finished ({meta['finished']})")
        return meta

    step = int(state.step)
    # purge_step drops events a killed run wrote beyond its last checkpoint.
    writer = SummaryWriter(str(out / TB), purge_step=step if step > 0 else None)
    if step == 0:
        writer.add_text("config", "```\n" + json.dumps(config.to_dict(), indent=1) + "\n```", 0)
    weights = config.lambdas
    preview = data.val[: min(6, len(data.val))]

    try:
        while meta["epoch"] < config.epochs:
            epoch = meta["epoch"]
            t0 = time.perf_counter()
            pending, history = [], []
            bar = tqdm(total=steps_per_epoch, desc=f"epoch {epoch + 1}/{config.epochs}", disable=not progress,
                       dynamic_ncols=True, leave=False)
            for idx in batching.batches(n_train, config.batch_size, config.seed, epoch):
                state, m = T.train_step(state, T.select(data.arrays, data.train[idx]), weights)
                pending.append(m)
                step += 1
                if len(pending) == LOG_EVERY or step % steps_per_epoch == 0:
                    fetched = jax.device_get(pending)
                    history.extend(fetched)
                    mean = T.mean_metrics(fetched)
                    for k, v in mean.items():
                        writer.add_scalar(f"train/{k}", v, step)
                    bar.set_postfix({k: f"{mean[k]:.3g}" for k in ("loss", *T.TERMS)}, refresh=False)
                    bar.update(len(pending))
                    pending = []
                if on_step is not None:
                    on_step(epoch, step)
            bar.close()
            train_mean = T.mean_metrics(history)
            state = recalibrate(state, data, epoch)

            pred, target, parts = predict(state, data, data.val, config, weights)
            found = gm.evaluate(pred, target, data.ds.scene[data.val], config.threshold)
            val = _epoch_summary(parts, found)
            step = int(state.step)
            for k, v in val.items():
                writer.add_scalar(f"val/{k}", v, step)
            writer.add_scalar("epoch", epoch + 1, step)
            if len(preview):
                k = len(preview)
                writer.add_image("val/centres", draw_centres(data.arrays["images"][preview], pred[:k], target[:k],
                                                             config.threshold), step, dataformats="HWC")
            writer.flush()

            seconds = time.perf_counter() - t0
            meta["train_seconds"] += seconds
            meta["epoch"] = epoch + 1
            meta["history"].append({"epoch": epoch + 1, "step": step, "seconds": seconds,
                                    "train": train_mean, "val": val})
            improved = meta["best_val_loss"] is None or val["loss"] < meta["best_val_loss"]
            if improved:
                meta.update(best_val_loss=val["loss"], best_epoch=epoch + 1, bad_epochs=0)
            else:
                meta["bad_epochs"] += 1
            log(f"epoch {epoch + 1}: train loss {train_mean['loss']:.4f} | val loss {val['loss']:.4f} "
                f"E_c {val['e_c']:.3f} E_d {val['e_d']:.3f} E_theta {val['e_theta']:.3f} "
                f"P {val['precision']:.3f} R {val['recall']:.3f} | lr {train_mean['learning_rate']:.2g} "
                f"| {seconds:.0f} s{' *' if improved else ''}")
            if meta["bad_epochs"] >= config.patience:
                meta["finished"] = f"early stop: no better validation loss for {config.patience} epochs"
            elif meta["epoch"] >= config.epochs:
                meta["finished"] = f"reached {config.epochs} epochs"
            elif max_seconds is not None and meta["train_seconds"] + seconds > max_seconds:
                meta["finished"] = f"time limit: another epoch would pass {max_seconds:.0f} s"
            if improved:
                save_checkpoint(out / BEST, state, meta)
            save_checkpoint(out / LATEST, state, meta)
            if meta["finished"]:
                break
    finally:
        writer.close()
    log(f"{out}: {meta['finished']}; best epoch {meta['best_epoch']} (val loss {meta['best_val_loss']:.4f})")
    return meta
