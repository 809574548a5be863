"""GateNet's training driver: single runs and stacks of configurations, with their I/O.

This is an edge module (it writes checkpoints and TensorBoard events;
:mod:`gatejax.detectors.gatenet.train` is the pure core it drives), in the shape of the Flax
examples' ``train_and_evaluate``. ``experiments.train`` calls :func:`train` with one
configuration; ``experiments.sweep`` calls it with many, and reports. Every path validates
with the same :func:`~gatejax.detectors.gatenet.evaluation.validate` (re-estimate BatchNorm
statistics, predict, Table I metrics; :mod:`gatejax.detectors.gatenet.evaluation`, whose
names are importable from here too) and stops with the same early-stopping rule.

Layout of a run folder::

    RUN/latest/<step>/{state,meta}   last finished epoch (resume point), orbax
    RUN/best/<step>/{state,meta}     validation with the lowest validation loss, orbax
    RUN/tb/                          TensorBoard event files (tensorboardX)
    RUN/config.json                  the TrainConfig of the run

``meta`` (JSON) holds the config, ``steps_per_epoch``, the epoch counter, early-stopping
state, the validation history (with wall and CPU seconds), the data folder and its
fingerprint, and the camera of the data.

Validation happens at the end of every epoch and, with ``config.eval_every_steps > 0``,
every that many steps too; early stopping counts validations without a better validation
loss (``config.patience``).

Resume: the latest checkpoint is written at the end of every epoch (orbax finalises a
checkpoint by an atomic rename, and the previous one is removed only after that, so a
SIGKILL leaves either the previous or the new one; the newest complete one is resumed,
:func:`gatejax.detectors.gatenet.checkpoint.checkpoints`). A killed run restarts the interrupted epoch from
its beginning; since the batch order depends only on ``(seed, epoch)``, the augmentation
keys only on ``(seed, step)`` and the BatchNorm re-estimation batches on ``(seed, step)``,
the resumed run recomputes exactly what the uninterrupted run computes. A run folder is
resumed only by the same config on the same data
(:class:`~gatejax.detectors.gatenet.checkpoint.CheckpointError` otherwise, naming what differs), and trained
into by one process at a time (:class:`~gatejax.detectors.gatenet.checkpoint.RunLock`).

Stacks: configurations that share :data:`gatejax.detectors.gatenet.train.STATIC_FIELDS` (and the length of
``lr_boundaries``) can be trained ``sequential``-ly (one after the other, each exactly as
alone), or in lockstep as one ``vmap`` / ``lax.map`` program (``gatejax.training.parallel``).
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gatejax.data import batching
from gatejax.data.splits import Data
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import train as T
from gatejax.detectors.gatenet.config import fast_path_notice
from gatejax.detectors.gatenet.encoding import decode
from gatejax.detectors.gatenet.evaluation import (SUMMARY_KEYS, assess, best_state, inference_state, load_for_eval,
                                                  predict, recalibrate, summary_line, validate)
from gatejax.detectors.gatenet.loss import loss
from gatejax.geometry import fisheye
from gatejax.training import parallel

TB = "tb"
LOG_EVERY = 10  # steps between progress-bar / TensorBoard updates
FLIP_TOLERANCE_PX = 0.25  # |cx - (W - 1) / 2| above which the horizontal flip is not exact

Log = Callable[[str], None]


# ----------------------------------------------------------------------------- evaluation

# ----------------------------------------------------------------------------- conventions


def camera_of(data: Data, image_size: tuple[int, int], log: Log) -> tuple[dict[str, Any], str]:
    """The camera dict of the data and where it came from (said on the console when defaulted)."""
    if data.ds.camera is not None:
        return fisheye.camera_to_dict(data.ds.camera), "dataset"
    log(f"note: {data.root} has no camera.json; its checkpoints record the authors' calibration "
        f"scaled to {image_size[0]}x{image_size[1]} as the camera")
    return fisheye.camera_to_dict(fisheye.authors_camera(tuple(image_size))), "authors (default)"


def flip_is_exact(camera: dict[str, Any], width: int) -> tuple[bool, float]:
    """Whether mirroring columns keeps the camera (principal point on the centre line)."""
    offset = float(fisheye.camera_from_dict(camera).cx) - (width - 1) / 2.0
    return abs(offset) <= FLIP_TOLERANCE_PX, offset


# ----------------------------------------------------------------------------- TensorBoard


def draw_centres(images: np.ndarray, pred: np.ndarray, target: np.ndarray, threshold: float, scale: int = 3) -> np.ndarray:
    """A row of images (HWC uint8) with true centres (green circles) and detections (red crosses)."""
    import cv2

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


# ----------------------------------------------------------------------------- runs


def _diff(saved: dict[str, Any], wanted: dict[str, Any]) -> str:
    keys = sorted(set(saved) | set(wanted))
    return ", ".join(f"{k}: {saved.get(k)!r} -> {wanted.get(k)!r}" for k in keys if saved.get(k) != wanted.get(k))


def warm_start(state: T.TrainState, source: str | Path, log: Log) -> tuple[T.TrainState, dict[str, Any]]:
    """``state`` started from the variables of the checkpoint ``source`` (any path
    :func:`load_for_eval` takes, or a shipped model's name: ``gatejax.detectors.gatenet.checkpoint.resolve``); the head stays fresh when its shape differs (another grid
    or input size). Returns the state and what the run's metadata records about the source."""
    try:
        path = ck.resolve(source)
    except ck.CheckpointError as e:
        raise ck.CheckpointError(f"init_from: {e}") from None
    old, old_config, old_meta = load_for_eval(path)
    try:
        state, fresh = T.warm_start(state, old.variables)
    except ValueError as e:
        raise ck.CheckpointError(f"init_from {path}: {e}") from None
    log(f"initialised from {path} (step {int(old.step)}, grid {old_config.grid[0]}x{old_config.grid[1]})"
        + (f"; fresh: {', '.join(fresh)}" if fresh else ""))
    return state, {"path": str(path), "step": int(old.step), "data_fingerprint": old_meta.get("data_fingerprint"),
                   "fresh": fresh}


class _Run:
    """Host-side bookkeeping of one run: its folder, metadata, writer and current state."""

    def __init__(self, config: T.TrainConfig, out: Path, data: Data, steps_per_epoch: int, log: Log):
        self.config, self.out, self.log = config, Path(out), log
        camera, source = camera_of(data, config.image_size, log)
        flip_ok, offset = flip_is_exact(camera, config.image_size[0])
        self.train_config = config
        if config.flip_prob > 0 and not flip_ok:
            log(f"warning: {self.out}: the principal point is {offset:+.2f} px from the image's centre line "
                f"(tolerance {FLIP_TOLERANCE_PX} px), so a horizontal flip would not be exact: flip turned off")
            self.train_config = T.TrainConfig.from_dict({**config.to_dict(), "flip_prob": 0.0})
        self.meta: dict[str, Any] = {
            "format": ck.FORMAT, "config": config.to_dict(), "steps_per_epoch": steps_per_epoch,
            "epoch": 0, "best_val_loss": None, "best_epoch": None, "best_step": None, "bad_validations": 0,
            "train_seconds": 0.0, "cpu_seconds": 0.0, "eval_seconds": 0.0, "history": [], "finished": None,
            "data": str(data.root), "data_fingerprint": data.fingerprint, "camera": camera,
            "camera_source": source, "flip_applied": self.train_config.flip_prob > 0,
            # what trains here ("auto" resolved; a baseline family's is XLA's)
            "conv_backend": T.conv_backend_choice(config.conv_backend)[0] if config.arch == T.GATENET else "xla",
        }
        latest = self.out / ck.LATEST
        resumable = ck.checkpoints(latest)  # complete ones: an interrupted write is passed over
        if not resumable and latest.is_dir() and ck.interrupted_writes(latest):
            log(f"note: {latest} holds only an interrupted write ({', '.join(ck.interrupted_writes(latest))}); "
                "starting from step 0")
        if resumable:
            state, old = ck.restore_checkpoint(latest)
            if old["config"] != self.meta["config"]:
                raise ck.CheckpointError(f"{self.out} holds a run with another config ({_diff(old['config'], self.meta['config'])}); "
                                         "use another output folder or delete it")
            if old.get("data_fingerprint") != data.fingerprint or old["steps_per_epoch"] != steps_per_epoch:
                raise ck.CheckpointError(f"{self.out} was trained on other data ({old.get('data')}, fingerprint "
                                         f"{old.get('data_fingerprint')}) than {data.root} ({data.fingerprint}); "
                                         "use another output folder or delete it")
            for k in ("epoch", "best_val_loss", "best_epoch", "best_step", "bad_validations", "train_seconds",
                      "cpu_seconds", "eval_seconds", "history", "finished"):
                self.meta[k] = old.get(k, self.meta[k])
            # a killed run may have validated past its last checkpoint: those records are recomputed
            self.meta["history"] = [h for h in self.meta["history"] if h["step"] <= int(state.step)]
            self.state = state.replace(hparams=T.make_hparams(self.train_config, steps_per_epoch))
            if not self.meta["finished"]:
                log(f"resuming {self.out} at epoch {self.meta['epoch']} (step {int(state.step)})")
        else:
            self.out.mkdir(parents=True, exist_ok=True)
            self.state = T.create_train_state(jax.random.PRNGKey(config.seed), self.train_config, steps_per_epoch)
            if config.init_from:
                self.state, self.meta["init_from"] = warm_start(self.state, config.init_from, log)
        self.state = T.committed(self.state)  # one compile of the train step per run
        (self.out / "config.json").write_text(json.dumps(config.to_dict(), indent=1) + "\n")
        self.writer = None

    @property
    def active(self) -> bool:
        return not self.meta["finished"]

    def open_writer(self):
        from tensorboardX import SummaryWriter

        step = int(self.state.step)
        # purge_step drops events a killed run wrote beyond its last checkpoint
        self.writer = SummaryWriter(str(self.out / TB), purge_step=step if step > 0 else None)
        if step == 0:
            self.writer.add_text("config", "```\n" + json.dumps(self.config.to_dict(), indent=1) + "\n```", 0)

    def close(self):
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def train(
    configs: Sequence[T.TrainConfig],
    data: Data,
    outs: Sequence[str | Path],
    *,
    strategy: str = "sequential",
    max_seconds: float | None = None,
    progress: bool = True,
    on_step: Callable[[int, int], None] | None = None,
    on_validate: Callable[[int, dict[str, Any]], None] | None = None,
    log: Log = print,
) -> list[dict[str, Any]]:
    """Train (or resume) one run per config, each in its folder; returns their final metadata.

    Args:
      configs: the runs' hyper-parameters. With ``strategy`` ``vmap`` or ``map`` they must
        share :data:`gatejax.detectors.gatenet.train.STATIC_FIELDS` and the length of ``lr_boundaries``.
      data: the dataset and splits (``gatejax.data.splits.load_data``).
      outs: one run folder per config (see the module docstring), each locked while it trains
        (:class:`gatejax.detectors.gatenet.checkpoint.RunLock`: another process on it is refused, naming this one's pid).
      strategy: ``sequential`` (one run after the other, each exactly as alone), ``vmap`` or
        ``map`` (lockstep, one compiled program for the stack; ``gatejax.training.parallel``).
      max_seconds: training-time budget per run (epochs incl. validation, counted over
        resumes): stop when another epoch as long as the last would exceed it; None = none.
      progress: show a tqdm bar.
      on_step: ``on_step(run_index, global_step)`` after every step (tests kill the process here).
      on_validate: ``on_validate(run_index, record)`` after every validation (benchmarks).
      log: where one-line messages go.
    """
    configs, outs = list(configs), [Path(o) for o in outs]
    if len(configs) != len(outs):
        raise ValueError(f"{len(configs)} configs but {len(outs)} output folders")
    if len(set(outs)) != len(outs):
        raise ValueError("two runs share an output folder")
    if strategy not in parallel.STRATEGIES:
        raise ValueError(f"strategy must be one of {parallel.STRATEGIES}, got {strategy!r}")
    baseline = fast_path_notice(configs)  # a baseline family trains with XLA's convolutions
    if baseline is not None:
        log(baseline)
    # GateNet's "auto" and "onednn": which convolutions, and why not oneDNN's
    notice = T.conv_backend_notice(c.conv_backend for c in configs if c.arch == T.GATENET)
    if notice is not None:
        import warnings

        from gatejax.training import onednn

        log(notice)
        with warnings.catch_warnings():  # said once above, not again at every trace
            warnings.simplefilter("ignore", onednn.UnavailableWarning)
            return _train_all(configs, data, outs, strategy, max_seconds, progress, on_step, on_validate, log)
    return _train_all(configs, data, outs, strategy, max_seconds, progress, on_step, on_validate, log)


def _train_all(configs, data, outs, strategy, max_seconds, progress, on_step, on_validate, log):
    with contextlib.ExitStack() as locks:  # one process at a time trains into a run folder
        for out in outs:
            locks.enter_context(ck.RunLock(out))
        return _train_locked(configs, data, outs, strategy, max_seconds, progress, on_step, on_validate, log)


def _train_locked(configs, data, outs, strategy, max_seconds, progress, on_step, on_validate, log):
    if strategy == "sequential" or len(configs) == 1:
        metas = []
        for i, (config, out) in enumerate(zip(configs, outs)):
            metas += _train_group([config], data, [out], "sequential", max_seconds, progress,
                                  None if on_step is None else (lambda _, s, i=i: on_step(i, s)),
                                  None if on_validate is None else (lambda _, r, i=i: on_validate(i, r)), log)
        return metas
    keys = {(c.program, len(c.lr_boundaries)) for c in configs}
    if len(keys) > 1:
        raise ValueError("a vmap/map stack needs configs with the same arch, grid, image size, batch size, "
                         f"kernels and number of lr boundaries; got {len(keys)} different ones")
    return _train_group(configs, data, outs, strategy, max_seconds, progress, on_step, on_validate, log)


def _train_group(configs, data: Data, outs, strategy, max_seconds, progress, on_step, on_validate, log):
    from tqdm import tqdm

    n_train = len(data.train)
    batch_size = configs[0].batch_size
    steps_per_epoch = batching.num_batches(n_train, batch_size)
    if steps_per_epoch == 0:
        raise ValueError(f"the training split has {n_train} samples, fewer than one batch of {batch_size}")
    runs = [_Run(c, o, data, steps_per_epoch, log) for c, o in zip(configs, outs)]
    active = [r for r in runs if r.active]
    for r in runs:
        if not r.active:
            log(f"{r.out}: run already finished ({r.meta['finished']})")
    if not active:
        return [r.meta for r in runs]
    epochs = {r.meta["epoch"] for r in active}
    if len(epochs) > 1:
        raise ck.CheckpointError("the runs of a stack were interrupted at different epochs "
                                 f"({sorted(epochs)}); resume them with --strategy sequential")
    stacked = len(active) > 1
    train_arrays = {k: jnp.asarray(v[data.train]) for k, v in data.arrays.items()} if stacked else None
    preview = data.val[: min(6, len(data.val))]
    max_epochs = max(r.config.epochs for r in active)
    for r in active:
        r.open_writer()

    def validate_run(i: int, r: _Run, epoch_end: bool, t_epoch: float, train: dict | None = None):
        t0 = time.perf_counter()
        r.state, val, pred, target = validate(r.state, r.train_config, data)
        step = int(r.state.step)
        for k, v in val.items():
            if k != "labels":
                r.writer.add_scalar(f"val/{k}", v, step)
        if len(preview):
            k = len(preview)
            r.writer.add_image("val/centres", draw_centres(data.arrays["images"][preview], pred[:k], target[:k],
                                                           r.config.threshold), step, dataformats="HWC")
        r.writer.flush()
        dt_eval = time.perf_counter() - t0
        r.meta["eval_seconds"] += dt_eval
        record = {"epoch": r.meta["epoch"] + (1 if epoch_end else 0), "step": step,
                  "epoch_end": epoch_end, "images": step * batch_size,
                  "wall_seconds": r.meta["train_seconds"] + (time.perf_counter() - t_epoch),
                  "cpu_seconds": r.meta["cpu_seconds"] + (time.process_time() - cpu_epoch),
                  "eval_seconds": r.meta["eval_seconds"], "val": val}
        if train:  # the train metrics of the steps since the last validation (of this epoch)
            record["train"] = train
        r.meta["history"].append(record)
        improved = r.meta["best_val_loss"] is None or val["loss"] < r.meta["best_val_loss"]
        if improved:
            r.meta.update(best_val_loss=val["loss"], best_epoch=record["epoch"], best_step=step, bad_validations=0)
        else:
            r.meta["bad_validations"] += 1
        if r.meta["bad_validations"] >= r.config.patience:
            r.meta["finished"] = f"early stop: no better validation loss for {r.config.patience} validations"
        if on_validate is not None:
            on_validate(i, record)
        return improved, val

    try:
        while any(r.active for r in runs):
            live = [r for r in runs if r.active]
            epoch = live[0].meta["epoch"]
            if epoch >= max_epochs:
                break
            t_epoch, cpu_epoch = time.perf_counter(), time.process_time()
            orders = [np.stack(list(batching.batches(n_train, batch_size, r.config.seed, epoch))) for r in live]
            bar = tqdm(total=steps_per_epoch, desc=f"epoch {epoch + 1}/{max_epochs}", disable=not progress,
                       dynamic_ncols=True, leave=False)
            pending: list[Any] = []
            histories: list[list[dict]] = [[] for _ in live]
            frozen: list[Any] = [None] * len(live)  # states of runs early-stopped mid-epoch
            if stacked:
                states = parallel.stack([r.state for r in live])
            for s in range(steps_per_epoch):
                if stacked:
                    idx = jnp.asarray(np.stack([o[s] for o in orders]))
                    states, m = parallel.step(strategy, states, train_arrays, idx)
                else:
                    r = live[0]
                    r.state, m = T.train_step(r.state, T.select(data.arrays, data.train[orders[0][s]]))
                pending.append(m)
                step = epoch * steps_per_epoch + s + 1
                last = s == steps_per_epoch - 1
                every = [r.config.eval_every_steps for r in live]
                due = not last and any(e and step % e == 0 for e in every)
                if len(pending) == LOG_EVERY or last or due:  # a validation reports the train loss so far
                    fetched = jax.device_get(pending)
                    for j, r in enumerate(live):
                        per = [{k: float(np.asarray(v).reshape(-1)[j] if stacked else v) for k, v in f.items()}
                               for f in fetched]
                        histories[j].extend(per)
                        for k, v in T.mean_metrics(per).items():
                            r.writer.add_scalar(f"train/{k}", v, step)
                    mean = T.mean_metrics(histories[0][-len(fetched):])
                    bar.set_postfix({k: f"{mean[k]:.3g}" for k in ("loss", *T.TERMS)}, refresh=False)
                    bar.update(len(pending))
                    pending = []
                if on_step is not None:
                    on_step(0, step)
                if due:
                    if stacked:
                        for j, st in enumerate(parallel.unstack(states, len(live))):
                            live[j].state = st
                    for j, r in enumerate(live):
                        if r.config.eval_every_steps and step % r.config.eval_every_steps == 0 and r.active:
                            recent = histories[j][-r.config.eval_every_steps:]
                            imp, _ = validate_run(runs.index(r), r, False, t_epoch,
                                                  T.mean_metrics(recent) if recent else None)
                            if imp:
                                ck.save_checkpoint(r.out / ck.BEST, r.state, r.meta)
                            if not r.active:
                                frozen[j] = r.state
                    if stacked:
                        states = parallel.stack([r.state for r in live])
                if not stacked and not live[0].active:
                    break  # early-stopped by a mid-epoch validation
            bar.close()
            if stacked:
                for j, st in enumerate(parallel.unstack(states, len(live))):
                    live[j].state = st
            for j, r in enumerate(live):
                if not r.active:  # early-stopped by a mid-epoch validation: its state at that point
                    r.state = frozen[j] if frozen[j] is not None else r.state
                    r.meta["train_seconds"] += time.perf_counter() - t_epoch
                    r.meta["cpu_seconds"] += time.process_time() - cpu_epoch
                    ck.save_checkpoint(r.out / ck.LATEST, r.state, r.meta)
                    continue
                train_mean = T.mean_metrics(histories[j])
                improved, val = validate_run(runs.index(r), r, True, t_epoch, train_mean)
                seconds = time.perf_counter() - t_epoch
                r.meta["train_seconds"] += seconds
                r.meta["cpu_seconds"] += time.process_time() - cpu_epoch
                r.meta["epoch"] = epoch + 1
                r.meta["history"][-1]["seconds"] = seconds
                r.writer.add_scalar("epoch", epoch + 1, int(r.state.step))
                log(f"{r.out.name} epoch {epoch + 1}: train loss {train_mean['loss']:.4f} | val loss {val['loss']:.4f} "
                    f"E_c {val['e_c']:.3f} E_d {val['e_d']:.3f} E_theta {val['e_theta']:.3f} "
                    f"P {val['precision']:.3f} R {val['recall']:.3f} | lr {train_mean['learning_rate']:.2g} "
                    f"| {seconds:.0f} s{' *' if improved else ''}")
                if not r.meta["finished"]:
                    if r.meta["epoch"] >= r.config.epochs:
                        r.meta["finished"] = f"reached {r.config.epochs} epochs"
                    elif max_seconds is not None and r.meta["train_seconds"] + seconds > max_seconds:
                        r.meta["finished"] = f"time limit: another epoch would pass {max_seconds:.0f} s"
                if improved:
                    ck.save_checkpoint(r.out / ck.BEST, r.state, r.meta)
                ck.save_checkpoint(r.out / ck.LATEST, r.state, r.meta)
    finally:
        for r in runs:
            r.close()
    for r in runs:
        best = r.meta["best_val_loss"]
        log(f"{r.out}: {r.meta['finished']}; best at step {r.meta['best_step']} "
            f"(val loss {best:.4f})" if best is not None else f"{r.out}: {r.meta['finished']}")
    return [r.meta for r in runs]


__all__ = ["FLIP_TOLERANCE_PX", "LOG_EVERY", "SUMMARY_KEYS", "TB", "assess", "best_state", "camera_of",
           "draw_centres", "flip_is_exact", "inference_state", "load_for_eval", "predict", "recalibrate",
           "summary_line", "train", "validate", "warm_start"]
