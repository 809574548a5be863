"""Training and evaluation loop of the corner UNet (an edge module: checkpoints, a log callback).

The pure pieces are :mod:`gatejax.corners.train` (steps), :mod:`~gatejax.corners.decode`
and :mod:`~gatejax.corners.metrics`; this module loops them over a dataset
(:class:`gatejax.data.splits.Data`, which reads the corner labels), in the shape of
:mod:`gatejax.driver` but step-limited and without resume or early stopping.

Layout of a run folder::

    OUT/<step>/{state,meta}   the inference checkpoint of the last validation (gatejax.corners.checkpoint)
    OUT/config.json           the CornerConfig of the run
    OUT/results.json          history (loss per logged step, validation metrics), final test metrics, timings
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gatejax import fisheye
from gatejax.checkpoint import clean_json
from gatejax.corners import checkpoint as ck
from gatejax.corners import decode as D
from gatejax.corners import metrics as CM
from gatejax.corners import model as M
from gatejax.corners import train as CT
from gatejax.corners.loss import loss
from gatejax.corners.targets import batch_targets
from gatejax.data import batching

Log = Callable[[str], None]
LOG_EVERY = 10


def batch_of(ds, indices: np.ndarray) -> dict[str, np.ndarray]:
    """The corner batch (:data:`gatejax.corners.train.BATCH_KEYS`) of dataset samples ``indices``."""
    return {"images": ds.images[indices], "corners_px": ds.corners_px[indices],
            "corner_visible": ds.corner_visible[indices], "mask": ds.mask[indices]}


def has_corner_labels(ds) -> bool:
    """Whether any gate of the dataset has a visible corner label (datasets rendered before
    the corner keys existed read as all invisible)."""
    return bool(np.asarray(ds.corner_visible).any())


_apply = jax.jit(M.apply_eval, static_argnums=(2,))


def predict(variables, arch: M.Arch, images: np.ndarray, batch_size: int = 32) -> np.ndarray:
    """Eval-mode outputs ``(N, h, w, 12)`` of uint8 images ``(N, H, W, 3)``, in fixed-size batches."""
    outs = []
    for start in range(0, len(images), batch_size):
        chunk = images[start:start + batch_size]
        n = len(chunk)
        if n < batch_size:  # pad: one compiled shape for every batch
            chunk = np.concatenate([chunk, np.zeros((batch_size - n, *chunk.shape[1:]), chunk.dtype)])
        outs.append(np.asarray(_apply(variables, jnp.asarray(chunk, jnp.float32) / 255.0, arch))[:n])
    return np.concatenate(outs) if outs else np.zeros((0,), np.float32)


def detect(outputs: np.ndarray, config: CT.CornerConfig, **decode_options) -> list[D.Gates]:
    """Gates of every image's outputs (:func:`gatejax.corners.decode.decode`, the config's
    threshold and number of candidates unless given)."""
    opts = {"threshold": config.peak_threshold, "max_peaks": config.max_peaks, **decode_options}
    return [D.decode(o, config.stride, **opts) for o in outputs]


@functools.lru_cache(maxsize=8)
def _loss_fn(config: CT.CornerConfig):
    @jax.jit
    def fn(outputs, corners_px, visible, mask):
        target = batch_targets(corners_px, visible, mask, config.image_size, config.stride, config.sigma_px,
                               config.paf_width_px)
        total, parts = loss(outputs, target, config.loss_weights)
        return {"loss": total, **parts}
    return fn


def assess(variables, config: CT.CornerConfig, ds, indices: np.ndarray, radius_px: float = 3.0,
           batch_size: int = 32) -> dict[str, Any]:
    """Loss (eval mode) and corner / gate metrics (:func:`gatejax.corners.metrics.summarise`)
    on dataset samples ``indices``."""
    indices = np.asarray(indices, np.int64)
    out = predict(variables, config.arch, ds.images[indices], batch_size)
    fn = _loss_fn(config)
    parts = [fn(out[i:i + batch_size], ds.corners_px[indices[i:i + batch_size]],
                ds.corner_visible[indices[i:i + batch_size]], ds.mask[indices[i:i + batch_size]])
             for i in range(0, len(indices), batch_size)]
    sizes = [min(batch_size, len(indices) - i) for i in range(0, len(indices), batch_size)]
    result = {k: float(sum(float(p[k]) * s for p, s in zip(parts, sizes)) / max(1, sum(sizes))) for k in parts[0]}
    gates = detect(out, config)
    counts = [CM.match_image(g, ds.corners_px[i], ds.corner_visible[i], radius_px) for g, i in zip(gates, indices)]
    return {**result, **CM.summarise(counts), "radius_px": radius_px}


def train(config: CT.CornerConfig, data, out: str | Path, steps: int, eval_every: int = 0,
          eval_images: int = 200, log: Log = lambda s: None, camera: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train ``steps`` Adam steps on ``data.train``; validate on up to ``eval_images`` of
    ``data.val`` every ``eval_every`` steps (0: at the end only), writing the checkpoint each
    time; returns (and writes) ``results.json``'s dict."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = data.ds
    bs = config.train.batch_size
    steps_per_epoch = batching.num_batches(len(data.train), bs)
    if steps_per_epoch < 1:
        raise ValueError(f"batch size {bs} is larger than the training split ({len(data.train)} samples)")
    (out / "config.json").write_text(json.dumps(config.to_dict(), indent=1))
    state = CT.create_state(jax.random.PRNGKey(config.train.seed), config, steps_per_epoch, total_steps=steps)
    val = np.asarray(data.val[:eval_images] if len(data.val) else data.train[:eval_images])
    cam = camera or (fisheye.camera_to_dict(ds.camera) if ds.camera is not None else None)
    history, validations = [], []
    t0, cpu0 = time.perf_counter(), time.process_time()
    step, epoch, window = 0, 0, []

    def validate():
        v = assess(state.variables, config, ds, val)
        v.update(step=step, wall_s=time.perf_counter() - t0, cpu_s=time.process_time() - cpu0)
        validations.append(v)
        log(f"step {step}: val loss {v['loss']:.3f} (heatmap {v['heatmap']:.3f}, paf {v['paf']:.3f}); corners "
            f"error {v['corner_error_mean_px']:.2f} px (median {v['corner_error_median_px']:.2f}), P "
            f"{v['corner_precision']:.3f} R {v['corner_recall']:.3f}; gates P {v['gate_precision']:.3f} "
            f"R {v['gate_recall']:.3f} ({v['gates_detected']}/{v['gates_labelled']})")
        ck.save(out, state.variables, config, step, {"camera": cam, "data": data.root,
                                                     "data_fingerprint": data.fingerprint, "validation": v})

    while step < steps:
        for idx in batching.batches(len(data.train), bs, config.train.seed, epoch):
            if step >= steps:
                break
            state, m = CT.train_step(state, batch_of(ds, data.train[idx]))
            window.append(m)
            step += 1
            if step % LOG_EVERY == 0 or step == steps:
                mean = {k: float(np.mean([float(w[k]) for w in window])) for k in window[0]}
                history.append({"step": step, **mean, "wall_s": time.perf_counter() - t0})
                log(f"step {step}/{steps}: loss {mean['loss']:.3f} (heatmap {mean['heatmap']:.3f}, paf "
                    f"{mean['paf']:.3f}) lr {mean['learning_rate']:.2e}  {step / (time.perf_counter() - t0):.2f} steps/s")
                window = []
            if eval_every and step % eval_every == 0 and step < steps:
                validate()
        epoch += 1
    validate()
    result = {"config": config.to_dict(), "steps": steps, "data": data.root, "train_samples": len(data.train),
              "val_samples_assessed": len(val), "history": history, "validations": validations,
              "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - cpu0,
              "devices": [str(d) for d in jax.devices()]}
    (out / "results.json").write_text(json.dumps(clean_json(result), indent=1))
    return result


def throughput(variables, config: CT.CornerConfig, frames: Sequence[np.ndarray], repeats: int = 100) -> dict[str, float]:
    """Frames per second of one frame at a time: network (jitted) then decoding and grouping."""
    fn = jax.jit(lambda x: D.decode_maps(M.apply_eval(variables, x[None].astype(jnp.float32) / 255.0,
                                                      config.arch)[0], config.stride, config.peak_threshold,
                                         config.max_peaks))

    def once(frame):
        return D.group(jax.device_get(fn(frame)))

    for f in frames[:3]:
        once(f)
    t = time.perf_counter()
    for i in range(repeats):
        once(frames[i % len(frames)])
    dt = time.perf_counter() - t
    return {"fps": repeats / dt, "ms_per_frame": 1e3 * dt / repeats, "frames": repeats}
