"""Train state, optimizer, and the jitted train / eval steps of GateNet (paper III-C).

Everything here is a pure function of pytrees:

* :class:`~gatejax.detectors.gatenet.config.TrainConfig` -- one frozen, hashable dataclass of
  hyper-parameters (its module, :mod:`gatejax.detectors.gatenet.config`, has the recipes and
  the static :class:`Program`); :func:`make_hparams` -- its data part, so changing a seed, a
  lambda, the learning rate, the epochs or the patience never recompiles the step;
* :func:`create_train_state` -- params, BatchNorm statistics, Adam state, step, rng, hparams.
* :func:`train_step` / :func:`eval_step` -- one batch; the loss weights (the lambdas of
  Eq. 1) come from the state or an argument, so a sweep can ``vmap`` over states of many
  configurations.
* :func:`train_epoch` -- a whole epoch as one ``lax.scan`` over batches of device arrays.
* :func:`recalibrate_batch_stats` -- re-estimate the BatchNorm running statistics from
  training batches before evaluating (see its docstring for why).

A *batch* is a dict of the raw labels, not of the grid targets, so that augmentations that
move the image move the labels before they are encoded::

    {"images": uint8 (B, H, W, 3), "center_px": (B, G, 2), "distance_m": (B, G),
     "yaw_rad": (B, G), "mask": bool (B, G)}

uint8 -> float32 / 255 happens inside the jitted step, so the host only moves bytes.

Optimiser (the authors' code): Adam(b1=0.9, b2=0.999, eps=1e-8), base learning rate 1e-3,
x0.1 from epoch 5 and x0.01 from epoch 8 (the paper instead says 0.01 decayed by 0.1 at
epochs 5 and 8: ``learning_rate=1e-2``). L2: Keras ``kernel_regularizer`` and
``bias_regularizer`` ``l2(2e-4)`` on every conv and dense layer add ``2e-4 * sum(w**2)`` to
the loss before Adam (coupled L2, not AdamW's decoupled decay); BatchNorm's scale and
offset are not regularised. We add the same penalty to the loss; see
:mod:`gatejax.detectors.gatenet.loss` for how our loss reduction scales it relative to the
authors'. Augmentations: :mod:`gatejax.detectors.gatenet.augment`. The names of ``config``,
``augment`` and :mod:`gatejax.training.conv_backend` are importable from here too.

The network is the program's ``arch``: GateNet (:mod:`gatejax.detectors.gatenet.model`, or its
fastconv / oneDNN formulations) or a Table I family of :mod:`gatejax.detectors.baselines`
(:func:`network`), whose layers are named as GateNet's (``conv*``, ``bn*``, ``head``) so the
L2 penalty, the decoupled decay, the warm start and the BatchNorm re-estimation apply unchanged.
The program's ``input_filter`` (:mod:`gatejax.detectors.input_filters`) stands between the
images and the network in every pass (:func:`network_input`): after the photometric jitter in
the train step, after ``/255`` in the eval step and the BatchNorm re-estimation.
"""

from __future__ import annotations

import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import flax
import numpy as np
import optax
from flax import struct

from gatejax.detectors import baselines, input_filters
from gatejax.detectors.gatenet import encoding, model
from gatejax.detectors.gatenet.augment import augment, photometric, to_float01
from gatejax.detectors.gatenet.config import (ARCHS, BATCH_KEYS, DEFAULT_RECIPE, GATENET, KERNELS, NO_FILTER, RECIPES,
                                              SCHEDULES, STATIC_FIELDS, Program, TrainConfig)
from gatejax.detectors.gatenet.loss import TERMS, LossWeights, loss
from gatejax.training.conv_backend import (CONV_BACKEND_CHOICES, CONV_BACKENDS, conv_backend_choice,
                                           conv_backend_notice, resolve_conv_backend)

Batch = Mapping[str, jax.Array]


def make_hparams(config: TrainConfig, steps_per_epoch: int) -> dict[str, jax.Array]:
    """The data part of a config, as float32 / int32 arrays the jitted step reads.

    ``lr_boundaries``/``lr_multipliers`` are arrays of their length (a shape); the rest are
    scalars, so configurations stack along a leading axis for ``vmap``.
    """
    if steps_per_epoch < 1:
        raise ValueError(f"steps_per_epoch must be positive, got {steps_per_epoch}")
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    return {
        "learning_rate": f32(config.learning_rate),
        "schedule": jnp.asarray(SCHEDULES.index(config.lr_schedule), jnp.int32),
        "lr_boundaries": jnp.asarray(config.lr_boundaries, jnp.int32).reshape(-1),
        "lr_multipliers": f32(config.lr_multipliers).reshape(-1),
        "lr_final_fraction": f32(config.lr_final_fraction),
        "warmup_steps": f32(config.warmup_steps),
        "total_steps": f32(config.epochs * steps_per_epoch),
        "steps_per_epoch": jnp.asarray(steps_per_epoch, jnp.int32),
        "adam_b1": f32(config.adam_b1),
        "adam_b2": f32(config.adam_b2),
        "adam_eps": f32(config.adam_eps),
        "weight_decay": f32(config.weight_decay),
        "decoupled_weight_decay": f32(config.decoupled_weight_decay),
        "flip_prob": f32(config.flip_prob),
        "brightness": f32(config.brightness),
        "contrast": f32(config.contrast),
        "saturation": f32(config.saturation),
        "lambdas": LossWeights(*(f32(v) for v in config.lambdas)),
    }


@struct.dataclass
class TrainState:
    """Everything that changes during training, its hyper-parameters as data, and the program."""

    step: jax.Array  # int32 scalar, optimizer steps taken
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array  # uint32 (2,) raw PRNG key; step k uses fold_in(rng, k)
    hparams: dict[str, Any]  # make_hparams(config, steps_per_epoch)
    program: Program = struct.field(pytree_node=False)

    @property
    def variables(self) -> dict[str, Any]:
        return {"params": self.params, "batch_stats": self.batch_stats}

    @property
    def grid(self) -> tuple[int, int]:
        return self.program.grid

    @property
    def image_size(self) -> tuple[int, int]:
        return self.program.image_size


def learning_rate_at(hparams: Mapping[str, Any], step: jax.Array) -> jax.Array:
    """The rate of optimizer step ``step`` (0-based) under ``hparams``.

    piecewise: ``learning_rate * lr_multipliers[i]`` from epoch ``lr_boundaries[i]``;
    cosine: from ``learning_rate`` to ``learning_rate * lr_final_fraction`` over the run's
    ``total_steps`` (after warm-up). Both times a linear warm-up ``(step + 1) / warmup_steps``
    over the first ``warmup_steps`` steps.
    """
    step = jnp.asarray(step, jnp.int32)
    epoch = step // hparams["steps_per_epoch"]
    mults = jnp.concatenate([jnp.ones((1,), jnp.float32), hparams["lr_multipliers"]])
    piecewise = mults[jnp.sum(epoch >= hparams["lr_boundaries"])]
    s = step.astype(jnp.float32)
    warm = hparams["warmup_steps"]
    t = jnp.clip((s - warm) / jnp.maximum(hparams["total_steps"] - warm, 1.0), 0.0, 1.0)
    final = hparams["lr_final_fraction"]
    cosine = final + (1.0 - final) * 0.5 * (1.0 + jnp.cos(jnp.pi * t))
    factor = jnp.where(hparams["schedule"] == 0, piecewise, cosine)
    warmup = jnp.where(warm > 0, jnp.clip((s + 1.0) / jnp.maximum(warm, 1.0), 0.0, 1.0), 1.0)
    return hparams["learning_rate"] * factor * warmup


def learning_rate_schedule(config: TrainConfig, steps_per_epoch: int) -> optax.Schedule:
    """``step -> rate`` of :func:`learning_rate_at` for a config (host-side convenience)."""
    hparams = make_hparams(config, steps_per_epoch)
    return lambda step: learning_rate_at(hparams, step)


def make_optimizer(hparams: Mapping[str, Any]) -> optax.GradientTransformation:
    """Adam with the rate of :func:`learning_rate_at` (L2 is in the loss, decoupled decay in the step).

    Built inside the jitted step from traced hyper-parameters; its state has the structure
    of ``optax.adam`` (``ScaleByAdamState``, ``ScaleByScheduleState``) whatever the values.
    """
    return optax.adam(
        lambda count: learning_rate_at(hparams, count),
        b1=hparams["adam_b1"],
        b2=hparams["adam_b2"],
        eps=hparams["adam_eps"],
    )


def create_train_state(rng: jax.Array, config: TrainConfig, steps_per_epoch: int) -> TrainState:
    """A fresh state: He-normal params (from ``rng``), zero step, Adam state.

    ``rng`` is a raw ``jax.random.PRNGKey``; it is split into the init key and the
    augmentation key kept in the state. ``steps_per_epoch`` converts the epoch schedule
    into steps.
    """
    init_rng, aug_rng = jax.random.split(rng)
    if config.arch == GATENET:
        variables = model.init_variables(init_rng, config.grid, config.image_size, config.filters, config.skip_pools,
                                         input_filters.channels(config.input_filter))
    else:
        variables = baselines.init_variables(network(config.program), init_rng, config.image_size,
                                             input_filters.channels(config.input_filter))
    hparams = make_hparams(config, steps_per_epoch)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=variables["params"],
        batch_stats=variables["batch_stats"],
        opt_state=make_optimizer(hparams).init(variables["params"]),
        rng=aug_rng,
        hparams=hparams,
        program=config.program,
    )


def warm_start(state: TrainState, variables: Mapping[str, Any]) -> tuple[TrainState, list[str]]:
    """``state`` with every parameter and BatchNorm statistic taken from ``variables`` where
    the two trees have a leaf of the same path and shape; returns the state and the paths kept
    fresh (e.g. ``params/head/kernel`` when the grid differs). The optimiser starts anew.

    Raises ValueError when nothing matches (another network) or a backbone layer differs.
    """
    fresh: list[str] = []

    def merge(kind: str, new: Any, old: Any) -> Any:
        new_flat = flax.traverse_util.flatten_dict(flax.core.unfreeze(new), sep="/")
        old_flat = flax.traverse_util.flatten_dict(flax.core.unfreeze(old), sep="/")
        out = {}
        for path, leaf in new_flat.items():
            src = old_flat.get(path)
            if src is not None and tuple(np.shape(src)) == tuple(leaf.shape):
                out[path] = jnp.asarray(src, leaf.dtype)
            else:
                if not path.startswith("head/"):
                    got = "missing" if src is None else f"shape {tuple(np.shape(src))}"
                    raise ValueError(f"cannot warm-start {kind}/{path} {tuple(leaf.shape)} from {got}")
                fresh.append(f"{kind}/{path}")
                out[path] = leaf
        return flax.traverse_util.unflatten_dict(out, sep="/")

    params = merge("params", state.params, variables["params"])
    batch_stats = merge("batch_stats", state.batch_stats, variables["batch_stats"])
    state = state.replace(params=params, batch_stats=batch_stats,
                          opt_state=make_optimizer(state.hparams).init(params))
    return state, fresh


def l2_penalty(params: Any) -> jax.Array:
    """sum(w**2) over every conv and dense kernel and bias (Keras l2 regularisers); BatchNorm excluded."""
    total = jnp.zeros((), jnp.float32)
    for name, layer in params.items():
        if name.startswith(("conv", "head")):
            total = total + sum(jnp.sum(jnp.square(w)) for w in jax.tree_util.tree_leaves(layer))
    return total


def encode_batch(batch: Batch, grid: tuple[int, int], image_size: tuple[int, int]) -> jax.Array:
    """(B, R, C, 5) grid targets of a batch of raw labels."""
    enc = functools.partial(encoding.encode, grid=tuple(grid), image_size=tuple(image_size))
    return jax.vmap(enc)(batch["center_px"], batch["distance_m"], batch["yaw_rad"], batch["mask"])


@functools.lru_cache(maxsize=None)
def network(program: Program):
    """The Flax module of a program's baseline family (``baselines.build``); ``None`` for GateNet,
    whose passes :mod:`gatejax.detectors.gatenet.model` (or fastconv / oneDNN) run."""
    return None if program.arch == GATENET else baselines.build(program.arch, program)


def network_input(images_float01: jax.Array, input_filter: str) -> jax.Array:
    """``(B, H, W, 3)`` float [0, 1] images as a network trained with ``input_filter`` takes them
    (``TrainConfig.input_filter``): ``(B, H, W, input_filters.channels(input_filter))``; the
    images themselves, untouched, for ``none``."""
    if input_filter == NO_FILTER:
        return images_float01
    return input_filters.apply(input_filter, images_float01)


def apply_eval(variables: Any, images: jax.Array, program: Program) -> jax.Array:
    """Eval-mode predictions ``(B, R, C, 5)`` of the program's network (``model.apply_eval`` for GateNet)
    on its input (:func:`network_input` of the float [0, 1] images)."""
    module = network(program)
    if module is None:
        return model.apply_eval(variables, images, program.grid)
    return baselines.apply_eval(module, variables, images)


def _apply_train_fn(kernels: str, conv_backend: str = "xla"):
    conv_backend = resolve_conv_backend(conv_backend)
    if conv_backend == "onednn":
        from gatejax.training import onednn

        if onednn.usable_for_training():
            if kernels == "fastconv":
                from gatejax.detectors.gatenet import fastconv

                # whole blocks (conv, BatchNorm + ReLU, pool) unless GATEJAX_ONEDNN_FUSED=0: convs only
                block = onednn.block_train if onednn.fused_blocks() else None
                return functools.partial(fastconv.apply_train, conv=onednn.conv3x3, block=block)
            return onednn.flax_apply_train
    if kernels == "fastconv":
        from gatejax.detectors.gatenet import fastconv

        return fastconv.apply_train
    return model.apply_train


def _train_step(state: TrainState, batch: Batch, weights: LossWeights | None = None):
    h = state.hparams
    weights = h["lambdas"] if weights is None else weights
    grid, (width, _) = state.program.grid, state.program.image_size
    flip_key, photo_key = jax.random.split(jax.random.fold_in(state.rng, state.step))
    batch = augment(batch, flip_key, h["flip_prob"], width)
    images = photometric(to_float01(batch["images"]), photo_key, h["brightness"], h["contrast"], h["saturation"])
    images = network_input(images, state.program.input_filter)
    target = encode_batch(batch, grid, state.program.image_size)
    module = network(state.program)
    if module is None:
        apply_train = _apply_train_fn(state.program.kernels, state.program.conv_backend)
    else:
        apply_train = lambda variables, x, _: baselines.apply_train(module, variables, x)  # noqa: E731

    def objective(params):
        variables = {"params": params, "batch_stats": state.batch_stats}
        pred, batch_stats = apply_train(variables, images, grid)
        data_loss, parts = loss(pred, target, weights)
        l2 = h["weight_decay"] * l2_penalty(params)
        return data_loss + l2, (data_loss, parts, l2, batch_stats)

    grads, (data_loss, parts, l2, batch_stats) = jax.grad(objective, has_aux=True)(state.params)
    updates, opt_state = make_optimizer(h).update(grads, state.opt_state, state.params)
    rate = learning_rate_at(h, state.step)
    decay = h["decoupled_weight_decay"]
    updates = {name: jax.tree_util.tree_map(lambda u, p: u - rate * decay * p, layer, state.params[name])
               if name.startswith(("conv", "head")) else layer for name, layer in updates.items()}
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": data_loss, **parts, "l2": l2, "learning_rate": rate}
    new_state = state.replace(
        step=state.step + 1, params=params, batch_stats=batch_stats, opt_state=opt_state
    )
    return new_state, metrics


def committed(tree):
    """``tree`` committed to the default device, as every train step's output is: a state that
    mixes committed leaves (jitted init, restore) with uncommitted ones (fresh
    hyper-parameters, numpy) compiles the train step again at the second step."""
    return jax.device_put(tree, jax.config.jax_default_device or jax.devices()[0])


@functools.partial(jax.jit, donate_argnums=(0,))
def train_step(state: TrainState, batch: Batch, weights: LossWeights | None = None):
    """One Adam step on a batch (BatchNorm in train mode, flip and photometric augmentation, then
    the program's input filter).

    Args:
      state: the train state; its buffers are donated (do not reuse the argument).
      batch: raw-label batch (module docstring).
      weights: the lambdas of Eq. 1; ``None`` = the state's own (``hparams["lambdas"]``).

    Returns:
      ``(new_state, metrics)``; ``metrics`` holds scalars ``loss`` (Eq. 1, without L2), one
      entry per term of :data:`gatejax.detectors.gatenet.loss.TERMS`, ``l2`` (the weighted penalty) and the
      ``learning_rate`` used for this step.
    """
    return _train_step(state, batch, weights)


@jax.jit
def eval_step(state: TrainState, batch: Batch, weights: LossWeights | None = None):
    """Loss terms and predictions on a batch, BatchNorm in eval mode, no augmentation.

    Returns:
      ``(metrics, pred, target)``: ``metrics`` has ``loss`` and the terms of Eq. 1 (batch
      means), ``pred`` and ``target`` are (B, R, C, 5).
    """
    weights = state.hparams["lambdas"] if weights is None else weights
    grid = state.program.grid
    images = network_input(to_float01(batch["images"]), state.program.input_filter)
    pred = apply_eval(state.variables, images, state.program)
    target = encode_batch(batch, grid, state.program.image_size)
    total, parts = loss(pred, target, weights)
    return {"loss": total, **parts}, pred, target


@jax.jit
def recalibrate_batch_stats(state: TrainState, images: jax.Array) -> TrainState:
    """Replace the BatchNorm running statistics by their average over K batches ("precise BN").

    The authors' running averages (momentum 0.997, time constant ~330 steps, initialised at
    mean 0 / variance 1) lag the weights for the first thousands of steps, and eval-mode
    predictions inherit that lag. Training itself never reads them (train mode normalises
    with batch moments), so re-estimating them changes evaluation only. Each layer's mean
    and variance become the averages of the per-batch moments that train mode used.

    Args:
      state: the train state (not donated).
      images: (K, B, H, W, 3) uint8 or float [0, 1] training images, without augmentation.
    """
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    module = network(state.program)

    def add(total, batch):
        x = network_input(to_float01(batch), state.program.input_filter)
        if module is None:
            moments = model.batch_moments(variables, x, state.program.grid)
        else:
            moments = baselines.batch_moments(module, variables, x)
        return jax.tree_util.tree_map(jnp.add, total, moments), None

    zeros = jax.tree_util.tree_map(jnp.zeros_like, state.batch_stats)
    total, _ = jax.lax.scan(add, zeros, images)
    return state.replace(batch_stats=jax.tree_util.tree_map(lambda t: t / images.shape[0], total))


def train_epoch(state: TrainState, data: Batch, order: jax.Array, weights: LossWeights | None = None):
    """One epoch as a ``lax.scan``: ``order`` (steps, B) int indices into the arrays of ``data``.

    ``data`` holds the whole training set as device arrays (same keys as a batch). Pure and
    jit-/vmap-able. (On XLA:CPU a host loop over :func:`train_step` is much faster; see
    ``gatejax.training.parallel``.) Returns ``(state, metrics)`` with each metric stacked over steps.
    """

    def body(carry, idx):
        batch = {k: data[k][idx] for k in BATCH_KEYS}
        return _train_step(carry, batch, weights)

    return jax.lax.scan(body, state, order)


def select(arrays: Mapping[str, np.ndarray], indices: np.ndarray) -> dict[str, np.ndarray]:
    """The batch ``{k: arrays[k][indices]}`` for the keys of :data:`BATCH_KEYS`."""
    return {k: arrays[k][indices] for k in BATCH_KEYS}


def mean_metrics(history: list[Mapping[str, Any]]) -> dict[str, float]:
    """Average a list of per-step scalar dicts (host side)."""
    if not history:
        return {}
    return {k: float(np.mean([float(h[k]) for h in history])) for k in history[0]}


__all__ = [
    "ARCHS",
    "BATCH_KEYS",
    "GATENET",
    "DEFAULT_RECIPE",
    "KERNELS",
    "NO_FILTER",
    "RECIPES",
    "SCHEDULES",
    "STATIC_FIELDS",
    "CONV_BACKENDS",
    "CONV_BACKEND_CHOICES",
    "conv_backend_choice",
    "conv_backend_notice",
    "resolve_conv_backend",
    "Program",
    "learning_rate_at",
    "make_hparams",
    "photometric",
    "TERMS",
    "LossWeights",
    "TrainConfig",
    "TrainState",
    "apply_eval",
    "augment",
    "create_train_state",
    "encode_batch",
    "eval_step",
    "l2_penalty",
    "learning_rate_schedule",
    "make_optimizer",
    "mean_metrics",
    "network",
    "network_input",
    "recalibrate_batch_stats",
    "select",
    "to_float01",
    "train_epoch",
    "train_step",
    "warm_start",
]
