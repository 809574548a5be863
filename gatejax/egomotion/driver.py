"""Training loop and timed evaluation of the ego-motion network (an edge module: checkpoints,
TensorBoard, the clock).

Layout of a run folder::

    OUT/latest/<step>/{state,meta}  the training checkpoint: weights, BatchNorm statistics, Adam, step;
                                    meta: the run's settings, loss history, data, wall time
    OUT/model/<step>/{state,meta}   the inference checkpoint written at the end (weights and statistics)
    OUT/kept/<step>/<step>/...      ``keep_every``'s inference checkpoints, each in a folder of its own
    OUT/tb/                         TensorBoard event files (tensorboardX): losses, gradient norm, rate
    OUT/config.json                 the EgoConfig of the run
    OUT/results.json                history, wall time, parameter count, the load average while it trained

Training is step-limited and deterministic: the batch order depends only on ``(seed,
epoch)`` (:func:`gatejax.egomotion.samples.batches`) and nothing is random in a step, so a run
killed and started again with the same settings (config, steps, data) continues from
``OUT/latest`` to the uninterrupted run's weights; other settings are refused
(:class:`ResumeError`, naming what differs). The learning rate is a function of the step
alone (constant, or a schedule of fixed steps), so ``steps`` is no part of the trajectory: a
run of N steps (finished or not) started again with ``steps`` M > N goes on to M, to the
weights of a fresh M-step run (fewer steps than it has trained are refused). A config with
``init_from`` starts from that run's weights and statistics (:func:`initial_state`). One
process trains into a folder at a time (:class:`gatejax.training.storage.RunLock`).

:func:`evaluate` runs the pipeline frame by frame as a camera would feed it (resize, Canny,
the two stacks, the network at batch 1), timing each part of each frame (medians over the
frames: one slow frame, a compile or another process, does not move them), and integrates the predicted
translations with the true orientations (Eq. 2) for :mod:`gatejax.egomotion.metrics`.
"""

from __future__ import annotations

import collections
import hashlib
import itertools
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from gatejax.training.storage import CheckpointError, RunLock, checkpoints, clean_json, resolve, restore_tree, save_tree
from gatejax.egomotion import metrics as EM
from gatejax.egomotion import model as M
from gatejax.egomotion import samples as SA
from gatejax.egomotion import sequences as S
from gatejax.egomotion import train as ET
from gatejax.egomotion.samples import Samples, batch_of, concat_samples, make_samples  # noqa: F401 - re-exported

Log = Callable[[str], None]
LOG_EVERY = 10
LATEST, MODEL, TB, KEPT = "latest", "model", "tb", "kept"
TRAIN_FORMAT, FORMAT = "gatejax-egomotion-train-v1", "gatejax-egomotion-v1"


class ResumeError(CheckpointError):
    """A run folder that holds another run (other settings or data)."""


# ----------------------------------------------------------------------------- data


def read_sequence(root: str | Path) -> S.Sequence:
    """The :class:`~gatejax.egomotion.sequences.Sequence` (grey frames) of a sequence folder
    (:mod:`gatejax.data.tum`)."""
    from gatejax.data import tum

    return S.Sequence(*tum.read_sequence(root))


def write_sequence(root: str | Path, spec: S.SequenceSpec, progress: Callable | None = None) -> Path:
    """Render ``spec`` into the sequence folder ``root`` (written beside it, then renamed: an
    interrupted render leaves no folder that reads as complete)."""
    import shutil

    from gatejax import fisheye
    from gatejax.data import tum

    root = Path(root)
    tmp = root.with_name(root.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    seq, rgb, flight = S.render(spec, progress=progress or S.no_progress)
    tum.write_sequence(tmp, rgb, seq.time_s, seq.position_m, seq.quat_xyzw,
                       {"spec": spec.to_dict(), "gates": S.track(spec.track).tolist(),
                        "camera": fisheye.camera_to_dict(fisheye.authors_camera(spec.camera_size))})
    if root.exists():
        shutil.rmtree(root)
    os.replace(tmp, root)
    return root


def ensure_sequence(root: str | Path, spec: S.SequenceSpec, progress: Callable | None = None) -> tuple[Path, bool]:
    """``(root, rendered)``: the sequence folder of ``spec``, rendered unless ``root`` already
    holds it (its ``sequence.json`` records the same spec)."""
    from gatejax.data import tum

    root = Path(root)
    if (root / tum.POSES).exists() and tum.read_meta(root).get("spec") == spec.to_dict():
        return root, False
    return write_sequence(root, spec, progress), True


# ----------------------------------------------------------------------------- checkpoints


def _tree(state: ET.EgoState) -> dict[str, Any]:
    return {"step": state.step, "params": state.params, "batch_stats": state.batch_stats,
            "opt_state": state.opt_state}


def _read_meta(step_dir: Path) -> dict[str, Any]:
    path = step_dir / "meta" / "metadata"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{step_dir} has no metadata ({path} missing)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path} is corrupted: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") not in (FORMAT, TRAIN_FORMAT):
        raise CheckpointError(f"{step_dir} is not an ego-motion checkpoint ({FORMAT} or {TRAIN_FORMAT})")
    return meta


def _config(meta: dict[str, Any], where) -> ET.EgoConfig:
    try:
        return ET.EgoConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: bad config in metadata: {e}") from None


def restore_training(directory: Path) -> tuple[ET.EgoState, dict[str, Any]]:
    """``(state, meta)`` of the newest complete training checkpoint under ``directory``."""
    found = checkpoints(directory)
    if not found:
        raise CheckpointError(f"no ego-motion training checkpoint under {directory}")
    meta = _read_meta(found[-1])
    config = _config(meta, found[-1])
    tree, _ = restore_tree(found[-1], _tree(ET.abstract_state(config)))
    return ET.make_state(config, tree["step"], tree["params"], tree["batch_stats"], tree["opt_state"]), meta


def initial_state(config: ET.EgoConfig) -> tuple[ET.EgoState, dict[str, Any] | None]:
    """``(state, init)``: :func:`gatejax.egomotion.train.create_state` of ``config``; with
    ``config.init_from``, of the weights and BatchNorm statistics that :func:`load` reads there
    (a fresh Adam state, step 0), and ``init`` records them (path, steps, config, data
    fingerprint, a fingerprint of the variables). CheckpointError when that network's
    architecture is not the config's."""
    if config.init_from is None:
        return ET.create_state(config), None
    step_dir = _step_dir(resolve(config.init_from))
    meta = _read_meta(step_dir)
    source = _config(meta, step_dir)
    if source.arch != config.arch:  # before the weights are read
        diff = "; ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in zip(source.arch._fields, source.arch, config.arch)
                         if a != b)
        raise CheckpointError(f"init_from {config.init_from} is another network ({diff}): train with its "
                              f"input size, width, streams and BatchNorm momentum")
    variables, _, _ = load(step_dir)
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(variables):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    init = {"path": str(config.init_from), "steps": meta.get("steps"), "config": source.to_dict(),
            "data_fingerprint": meta.get("data_fingerprint"), "variables_fingerprint": h.hexdigest()[:16]}
    return ET.create_state(config, variables), init


def _step_dir(path: Path) -> Path:
    """The step folder :func:`load` reads in ``path``."""
    for candidate in (path / MODEL, path / LATEST, path):
        if candidate.name.isdigit() and (candidate / "state").is_dir():
            return candidate
        found = checkpoints(candidate) if candidate.is_dir() else []
        if found:
            return found[-1]
    raise CheckpointError(f"no ego-motion checkpoint in {path} (expected {path}/{MODEL}/<step> or "
                          f"{path}/{LATEST}/<step>)")


def load(path: str | Path) -> tuple[dict[str, Any], ET.EgoConfig, dict[str, Any]]:
    """``(variables, config, meta)`` of a run folder (its ``model``, else its ``latest``
    checkpoint), a folder of steps or a step folder; a shipped model's name works too
    (:func:`gatejax.training.storage.resolve`)."""
    step_dir = _step_dir(resolve(path))
    meta = _read_meta(step_dir)
    config = _config(meta, step_dir)
    fresh = ET.abstract_state(config)
    abstract = {"step": fresh.step, "params": fresh.params, "batch_stats": fresh.batch_stats}
    if meta["format"] == TRAIN_FORMAT:
        abstract["opt_state"] = fresh.opt_state
    tree, _ = restore_tree(step_dir, abstract)
    return {"params": tree["params"], "batch_stats": tree["batch_stats"]}, config, meta


# ----------------------------------------------------------------------------- training


def differences(saved: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """``"key: saved -> wanted"`` for the top-level and config keys that differ."""
    def flat(d):
        out = {}
        for k, v in d.items():
            out.update({f"{k}.{kk}": vv for kk, vv in v.items()} if isinstance(v, dict) else {k: v})
        return out

    a, b = flat(saved), flat(wanted)
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def _resume(out: Path, settings: dict[str, Any]):
    """The run in ``out`` (``(None, None)`` without one), extended to ``settings["steps"]`` when
    that is more than it has (module docstring)."""
    found = checkpoints(out / LATEST)
    if not found:
        return None, None
    old = dict(_read_meta(found[-1]).get("settings", {}))  # compared before the weights are read
    diff = differences({k: v for k, v in old.items() if k != "steps"},
                       {k: v for k, v in settings.items() if k != "steps"})
    if diff:
        raise ResumeError(f"{out} holds a run with other settings or data ({'; '.join(diff)}); rerun with the same "
                          "arguments, or use another --out, or --force to start over")
    state, meta = restore_training(out / LATEST)
    steps, done = int(settings["steps"]), int(state.step)
    if steps < done:
        raise ResumeError(f"{out} holds a run already {done} steps long; --steps {steps} would need fewer: use "
                          f"--steps >= {done}, another --out, or --force to start over")
    if steps != int(old.get("steps", steps)):
        meta = {**meta, "settings": {**old, "steps": steps}, "finished": False,
                "extended": [*meta.get("extended", []), {"from_steps": int(old.get("steps", done)), "to_steps": steps}]}
    return state, meta


def clear(out: Path) -> None:
    """Remove a run's files from ``out`` (checkpoints, TensorBoard events, config, results)."""
    import shutil

    for name in (LATEST, MODEL, TB, KEPT):
        if (out / name).is_dir():
            shutil.rmtree(out / name)
    for name in ("config.json", "results.json"):
        (out / name).unlink(missing_ok=True)


def train(config: ET.EgoConfig, samples: Samples, out: str | Path, steps: int, checkpoint_every: int = 100,
          log: Log = lambda s: None, progress: bool = False, force: bool = False, data: dict[str, Any] | None = None,
          on_step: Callable[[int], None] | None = None, keep_every: int | None = None) -> dict[str, Any]:
    """Train ``steps`` Adam steps on every stack of ``samples`` (or resume them; module
    docstring); returns and writes ``results.json``'s dict. The training checkpoint is
    written every ``checkpoint_every`` steps and at the end, the inference checkpoint of every
    ``keep_every`` steps in ``OUT/kept/<step>`` (before that step's training checkpoint: a
    resumed run writes again only what it trains again, not a setting); ``data`` (e.g. the sequence's
    folder and spec) is recorded in the metadata; ``on_step(step)`` runs after every step
    (tests interrupt there); ``progress``: a tqdm bar, else a ``log`` line every
    :data:`LOG_EVERY` steps."""
    out = Path(out)
    with RunLock(out):
        return _train(config, samples, out, steps, checkpoint_every, log, progress, force, data or {}, on_step,
                      keep_every)


def _train(config, samples, out, steps, checkpoint_every, log, progress, force, data, on_step, keep_every):
    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    ends = samples.ends
    steps_per_epoch = SA.steps_per_epoch(samples, config.batch_size, config.segment_length)
    if steps_per_epoch < 1:
        raise ValueError(f"batch size {config.batch_size} is larger than the sequence's {len(ends)} stacks"
                         + (f" (in windows of {config.segment_length})" if config.segment_length > 1 else ""))
    if steps < 1 or checkpoint_every < 1 or (keep_every is not None and keep_every < 1):
        raise ValueError(f"steps, checkpoint_every and keep_every must be >= 1, got {steps}, {checkpoint_every} and "
                         f"{keep_every}")
    settings = {"config": config.to_dict(), "steps": int(steps), "data_fingerprint": samples.fingerprint}
    if force:
        clear(out)
    state, meta = _resume(out, settings)
    if meta is not None and meta.get("finished"):
        log(f"{out}: run already finished ({steps} steps)")
        return json.loads((out / "results.json").read_text())
    if state is None:
        state, init = initial_state(config)
        meta = {"format": TRAIN_FORMAT, "config": config.to_dict(), "settings": settings, "data": data, "init": init,
                "target_mean_m": samples.target_m[ends - 1].mean(0).tolist(),
                "stacks": int(len(ends)), "steps_per_epoch": steps_per_epoch, "history": [], "window": [],
                "wall_s": 0.0, "segments": [], "finished": False,
                "param_count": M.param_count(state.params)}
    else:
        log(f"resuming {out} at step {int(state.step)} of {steps}")
    (out / "config.json").write_text(json.dumps(config.to_dict(), indent=1) + "\n")
    state = jax.device_put(state, jax.devices()[0])  # a restored state too: committed, one compile per run
    step = step0 = int(state.step)
    segment = {"from_step": step, "load_start": os.getloadavg()[0]}
    meta["segments"].append(segment)
    window = list(meta["window"])
    t0, wall0 = time.perf_counter(), meta["wall_s"]
    writer = SummaryWriter(str(out / TB), purge_step=step if step > 0 else None)
    if step == 0:
        writer.add_text("config", "```\n" + json.dumps(config.to_dict(), indent=1) + "\n```", 0)

    def clock():
        meta["wall_s"] = wall0 + time.perf_counter() - t0
        segment.update(to_step=step, load_end=os.getloadavg()[0])

    def checkpoint():
        clock()
        meta["window"] = window
        save_tree(out / LATEST, _tree(state), step, meta)

    def inference(directory):
        save_tree(directory, {"step": state.step, "params": state.params, "batch_stats": state.batch_stats}, step,
                  {"format": FORMAT, "config": config.to_dict(), "data": data,
                   "data_fingerprint": samples.fingerprint, "steps": steps, "target_mean_m": meta["target_mean_m"]})

    bar = tqdm(total=steps, initial=step, desc="ego-motion steps", disable=not progress, dynamic_ncols=True,
               leave=False)
    try:
        while step < steps:
            epoch, done = divmod(step, steps_per_epoch)
            order = SA.batches(samples, config.batch_size, config.segment_length, config.seed, epoch)
            for idx in itertools.islice(order, done, None):
                state, m = ET.train_step(state, batch_of(samples, ends[idx]))
                window.append({k: float(v) for k, v in m.items()})
                step += 1
                bar.update(1)
                if step % LOG_EVERY == 0 or step == steps:
                    mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
                    window = []
                    meta["history"].append({"step": step, **mean, "wall_s": wall0 + time.perf_counter() - t0})
                    for k, v in mean.items():
                        writer.add_scalar(f"train/{k}", v, step)
                    bar.set_postfix(loss=f"{mean['loss']:.4f}", refresh=False)
                    if not progress:
                        drift = f"segment {mean['loss_segment']:.4f} m  " if "loss_segment" in mean else ""
                        log(f"step {step}/{steps}: loss {mean['loss']:.4f} m  {drift}"
                            f"{(step - step0) / (time.perf_counter() - t0):.2f} steps/s")
                if keep_every is not None and step % keep_every == 0:
                    inference(out / KEPT / str(step))
                if step % checkpoint_every == 0 and step < steps:
                    checkpoint()
                if on_step is not None:
                    on_step(step)
                if step >= steps:
                    break
    finally:
        bar.close()
        writer.close()
    clock()
    inference(out / MODEL)
    result = {"config": config.to_dict(), "steps": steps, "data": data, "data_fingerprint": samples.fingerprint,
              **({"init": meta["init"]} if meta.get("init") else {}),
              "stacks": meta["stacks"], "param_count": meta["param_count"], "history": meta["history"],
              "wall_s": meta["wall_s"], "segments": meta["segments"], "devices": [str(d) for d in jax.devices()]}
    (out / "results.json").write_text(json.dumps(clean_json(result), indent=1) + "\n")
    meta["finished"] = True  # last: a run killed before this resumes and redoes the end, to the same weights
    checkpoint()
    return result


def time_train_step(config: ET.EgoConfig, steps: int = 10, seed: int = 0) -> dict[str, Any]:
    """Seconds per train step of ``config`` (its input size, width and batch size) on random
    uint8 stacks: one step to compile, then ``steps`` timed ones. Returns ``compile_s``,
    ``step_s`` (each), ``median_s``, ``param_count`` and the 1-minute load average at the end."""
    rng = np.random.default_rng(seed)
    shape = M.input_shape(config.arch, config.batch_size)
    batch = {"grey": rng.integers(0, 256, shape, np.uint8), "edges": (rng.random(shape) < 0.05).astype(np.uint8) * 255,
             "target_m": rng.normal(0.0, 0.2, (config.batch_size, 3)).astype(np.float32),
             "rot_w": np.tile(np.eye(3, dtype=np.float32), (config.batch_size, 1, 1))}
    state = ET.create_state(config)
    params = M.param_count(state.params)
    t0 = time.perf_counter()
    state, m = ET.train_step(state, batch)
    jax.block_until_ready(m)
    compile_s, times = time.perf_counter() - t0, []
    for _ in range(steps):
        t0 = time.perf_counter()
        state, m = ET.train_step(state, batch)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    return {"compile_s": compile_s, "step_s": times, "median_s": float(np.median(times)), "param_count": params,
            "load_average": os.getloadavg()[0]}


# ----------------------------------------------------------------------------- evaluation


def evaluate(variables: dict[str, Any], config: ET.EgoConfig, seq: S.Sequence,
             constant_m: np.ndarray | None = None) -> dict[str, Any]:
    """The timed frame-by-frame pipeline on ``seq`` (module docstring), beside the
    constant-motion anchor.

    Returns ``t_rel_m``, ``rmse_m``, ``rmse_unaligned_m``, ``length_m``, ``segments``
    (:func:`gatejax.egomotion.metrics.summary`), ``loss_m`` (Eq. 3 over the sequence), the
    time per pose broken down, each part the median over the frames (:func:`pose_times`):
    ``ms_resize``, ``ms_canny`` (per frame), ``ms_stack`` (the two stacks from the last 6
    frames), ``ms_network`` (host to device, the network at batch 1, back), ``ms_per_pose``
    (their sum; the same four in ``ms_per_pose_parts``), ``ms_per_pose_median`` and
    ``ms_per_pose_mean`` (of each pose's own total); ``poses``, and the arrays
    ``estimate_m`` / ``truth_m`` (frames ``STACK - 2 .. T - 1``), ``predicted_m`` /
    ``target_m`` (``p^c`` of frames ``STACK - 1 .. T - 1``) and ``segment_errors_m`` (per
    length). ``constant``: the same metrics for one translation ``constant_m (3,)``
    predicted for every frame (the training targets' mean, :func:`train` records it as
    ``target_mean_m``; None: this sequence's own mean), integrated with the same true
    orientations, which alone give the trajectory its shape: what the network adds is the speed.
    """
    arch, size = config.arch, config.input_size
    if seq.frames is None or len(seq.frames) < S.STACK + 1:
        raise ValueError(f"an evaluation sequence needs at least {S.STACK + 1} frames")
    zeros = jnp.zeros(M.input_shape(arch), jnp.uint8)
    ET.predict(variables, zeros, zeros, arch).block_until_ready()  # compile outside the clock
    grey_buf, edge_buf = collections.deque(maxlen=S.STACK), collections.deque(maxlen=S.STACK)
    clock = {"resize": [], "canny": [], "stack": [], "network": []}
    preds = []
    for k, frame in enumerate(seq.frames):
        t0 = time.perf_counter()
        small = S.resize(frame, size)
        t1 = time.perf_counter()
        edges = S.canny(small, config.canny_low, config.canny_high)
        t2 = time.perf_counter()
        clock["resize"].append(t1 - t0)
        clock["canny"].append(t2 - t1)
        grey_buf.append(small)
        edge_buf.append(edges)
        if k < S.STACK - 1:
            continue
        t2 = time.perf_counter()
        g, e = np.stack(grey_buf, -1)[None], np.stack(edge_buf, -1)[None]
        t3 = time.perf_counter()
        preds.append(np.asarray(ET.predict(variables, jnp.asarray(g), jnp.asarray(e), arch))[0])
        t4 = time.perf_counter()
        clock["stack"].append(t3 - t2)
        clock["network"].append(t4 - t3)
    times = pose_times(clock)
    predicted = np.asarray(preds, np.float64)
    target = seq.relative_translations()[S.STACK - 2:]
    first = S.STACK - 2
    rotation = seq.rotation
    estimate = S.integrate(seq.position_m[first], rotation[first:-1], predicted)
    truth = np.asarray(seq.position_m[first:], np.float64)
    result = EM.summary(estimate, truth)
    _, per_length = EM.t_rel(estimate, truth)
    own = constant_m is None
    constant_m = target.mean(0) if own else np.asarray(constant_m, np.float64)
    anchor = S.integrate(seq.position_m[first], rotation[first:-1], np.tile(constant_m, (len(predicted), 1)))
    result["constant"] = {**{k: v for k, v in EM.summary(anchor, truth).items() if k != "segments"},
                          "loss_m": float(np.mean(np.linalg.norm(constant_m - target, axis=1))),
                          "translation_m": constant_m.tolist(),
                          "source": "the evaluation sequence's mean" if own else "the training targets' mean"}
    result.update(loss_m=float(np.mean(np.linalg.norm(predicted - target, axis=1))), poses=len(preds), **times,
                  estimate_m=estimate, truth_m=truth, predicted_m=predicted, target_m=target,
                  segment_errors_m=[seg["errors_m"] for seg in per_length])
    return result


PARTS = ("canny", "resize", "stack", "network")


def pose_times(clock: dict[str, list[float]]) -> dict[str, Any]:
    """The time per pose of the seconds ``clock[part]`` of every frame (``resize``,
    ``canny``: every frame, the first ``STACK - 1`` included; ``stack``, ``network``: every
    pose): ``ms_<part>``, the median over its frames; ``ms_per_pose``, their sum (also as
    ``ms_per_pose_parts``); ``ms_per_pose_median`` and ``ms_per_pose_mean``, of each pose's
    own total (its frame's resize and Canny, its stacks, its network)."""
    ms = {k: 1e3 * np.asarray(clock[k], np.float64) for k in PARTS}
    parts = {k: float(np.median(ms[k])) for k in PARTS}
    poses = len(ms["network"])
    total = ms["network"] + ms["stack"] + ms["resize"][-poses:] + ms["canny"][-poses:]
    return {**{f"ms_{k}": v for k, v in parts.items()}, "ms_per_pose": float(sum(parts.values())),
            "ms_per_pose_parts": parts, "ms_per_pose_median": float(np.median(total)),
            "ms_per_pose_mean": float(np.mean(total))}
