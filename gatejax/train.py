"""Train state, optimizer, and the jitted train / eval steps of GateNet (paper III-C).

Everything here is a pure function of pytrees:

* :class:`TrainConfig` -- one frozen, hashable dataclass of hyper-parameters (model grid and
  input size, Adam, learning-rate schedule, L2, default lambdas, augmentation, seed, early
  stopping). It is a static field of the train state, so steps compiled for one config are
  reused by every state with an equal config.
* :func:`create_train_state` -- params, BatchNorm statistics, Adam state, step, rng.
* :func:`train_step` / :func:`eval_step` -- one batch; the loss weights (the lambdas of
  Eq. 1) are an argument, so a sweep can ``vmap`` over them or over states of many seeds.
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
offset are not regularised. We add the same penalty to the loss; see ``gatejax.loss`` for
how our loss reduction scales it relative to the authors'.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from gatejax import encoding, model
from gatejax.loss import TERMS, LossWeights, loss

Batch = Mapping[str, jax.Array]
BATCH_KEYS = ("images", "center_px", "distance_m", "yaw_rad", "mask")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of one training run (hashable; saved with every checkpoint)."""

    grid: tuple[int, int] = (3, 4)  # (R, C)
    image_size: tuple[int, int] = (160, 120)  # (W, H) of the network input
    batch_size: int = 32
    epochs: int = 300
    learning_rate: float = 1e-3
    lr_boundaries: tuple[int, ...] = (5, 8)  # epochs at which the multiplier changes
    lr_multipliers: tuple[float, ...] = (0.1, 0.01)  # multiplier of the base rate from each boundary
    adam_b1: float = 0.9
    adam_b2: float = 0.999
    adam_eps: float = 1e-8
    weight_decay: float = 2e-4  # coupled L2 on conv/dense kernels and biases
    lambdas: LossWeights = LossWeights()
    flip_prob: float = 0.5  # horizontal flip: x -> W - 1 - x, yaw -> -yaw
    seed: int = 0
    patience: int = 10  # early stopping: epochs without a better validation loss
    threshold: float = 0.7  # confidence threshold of the validation detection metrics
    bn_recalibration_batches: int = 50  # re-estimate BN statistics on this many batches per epoch; 0 = off

    def __post_init__(self):
        object.__setattr__(self, "grid", tuple(int(v) for v in self.grid))
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "lr_boundaries", tuple(int(v) for v in self.lr_boundaries))
        object.__setattr__(self, "lr_multipliers", tuple(float(v) for v in self.lr_multipliers))
        lambdas = self.lambdas
        if isinstance(lambdas, Mapping):
            lambdas = LossWeights(**lambdas)
        object.__setattr__(self, "lambdas", LossWeights(*(float(v) for v in lambdas)))
        if len(self.lr_boundaries) != len(self.lr_multipliers):
            raise ValueError("lr_boundaries and lr_multipliers must have the same length")
        if list(self.lr_boundaries) != sorted(self.lr_boundaries):
            raise ValueError(f"lr_boundaries must be increasing, got {self.lr_boundaries}")
        if len(self.grid) != 2 or min(self.grid) < 1:
            raise ValueError(f"grid must be (rows, cols) >= 1, got {self.grid}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")
        model.feature_shape(self.image_size)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists, lambdas by name)."""
        out = dataclasses.asdict(self)
        out["lambdas"] = self.lambdas._asdict()
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown TrainConfig keys: {sorted(unknown)}")
        return cls(**d)


@struct.dataclass
class TrainState:
    """Everything that changes during training, plus the static config it was built from."""

    step: jax.Array  # int32 scalar, optimizer steps taken
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array  # uint32 (2,) raw PRNG key; step k uses fold_in(rng, k)
    config: TrainConfig = struct.field(pytree_node=False)
    steps_per_epoch: int = struct.field(pytree_node=False)

    @property
    def variables(self) -> dict[str, Any]:
        return {"params": self.params, "batch_stats": self.batch_stats}


def learning_rate_schedule(config: TrainConfig, steps_per_epoch: int) -> optax.Schedule:
    """Piecewise-constant rate by epoch: ``learning_rate * lr_multipliers[i]`` from ``lr_boundaries[i]``."""
    if steps_per_epoch < 1:
        raise ValueError(f"steps_per_epoch must be positive, got {steps_per_epoch}")
    bounds = jnp.asarray(config.lr_boundaries, jnp.int32)
    mults = jnp.asarray((1.0,) + config.lr_multipliers, jnp.float32)

    def schedule(step):
        epoch = jnp.asarray(step, jnp.int32) // steps_per_epoch
        return config.learning_rate * mults[jnp.sum(epoch >= bounds)]

    return schedule


def make_optimizer(config: TrainConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    """Adam with the schedule of :func:`learning_rate_schedule` (L2 is in the loss, not here)."""
    return optax.adam(
        learning_rate_schedule(config, steps_per_epoch),
        b1=config.adam_b1,
        b2=config.adam_b2,
        eps=config.adam_eps,
    )


def create_train_state(rng: jax.Array, config: TrainConfig, steps_per_epoch: int) -> TrainState:
    """A fresh state: He-normal params (from ``rng``), zero step, Adam state.

    ``rng`` is a raw ``jax.random.PRNGKey``; it is split into the init key and the
    augmentation key kept in the state. ``steps_per_epoch`` converts the epoch schedule
    into steps.
    """
    init_rng, aug_rng = jax.random.split(rng)
    variables = model.init_variables(init_rng, config.grid, config.image_size)
    tx = make_optimizer(config, steps_per_epoch)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=variables["params"],
        batch_stats=variables["batch_stats"],
        opt_state=tx.init(variables["params"]),
        rng=aug_rng,
        config=config,
        steps_per_epoch=int(steps_per_epoch),
    )


def l2_penalty(params: Any) -> jax.Array:
    """sum(w**2) over every conv and dense kernel and bias (Keras l2 regularisers); BatchNorm excluded."""
    total = jnp.zeros((), jnp.float32)
    for name, layer in params.items():
        if name.startswith(("conv", "head")):
            total = total + sum(jnp.sum(jnp.square(w)) for w in jax.tree_util.tree_leaves(layer))
    return total


def encode_batch(batch: Batch, config: TrainConfig) -> jax.Array:
    """(B, R, C, 5) grid targets of a batch of raw labels."""
    enc = functools.partial(encoding.encode, grid=config.grid, image_size=config.image_size)
    return jax.vmap(enc)(batch["center_px"], batch["distance_m"], batch["yaw_rad"], batch["mask"])


def augment(batch: Batch, rng: jax.Array, config: TrainConfig) -> dict[str, jax.Array]:
    """Random horizontal flip per sample, applied to the image and its labels alike.

    Mirroring pixel columns maps a centre ``x`` to ``W - 1 - x`` (OpenCV pixel-centre
    convention) and negates the relative yaw; ``y`` and the distance are unchanged. This is
    exact for a camera whose principal point lies on the vertical centre line (the authors'
    ``cx = 715.46 / 9 = 79.5 = (160 - 1) / 2``).
    """
    out = {k: jnp.asarray(v) for k, v in batch.items()}
    images, center_px = out["images"], out["center_px"]
    flip = jax.random.bernoulli(rng, config.flip_prob, (images.shape[0],))
    width = config.image_size[0]
    out["images"] = jnp.where(flip[:, None, None, None], images[:, :, ::-1, :], images)
    cx = jnp.where(flip[:, None], width - 1 - center_px[..., 0], center_px[..., 0])
    out["center_px"] = center_px.at[..., 0].set(cx)
    out["yaw_rad"] = jnp.where(flip[:, None], -out["yaw_rad"], out["yaw_rad"])
    return out


def to_float01(images: jax.Array) -> jax.Array:
    """uint8 images -> float32 in [0, 1] (float input passes through)."""
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


def _train_step(state: TrainState, batch: Batch, weights: LossWeights):
    config = state.config
    rng = jax.random.fold_in(state.rng, state.step)
    if config.flip_prob > 0:
        batch = augment(batch, rng, config)
    images = to_float01(batch["images"])
    target = encode_batch(batch, config)

    def objective(params):
        variables = {"params": params, "batch_stats": state.batch_stats}
        pred, batch_stats = model.apply_train(variables, images, config.grid)
        data_loss, parts = loss(pred, target, weights)
        l2 = config.weight_decay * l2_penalty(params)
        return data_loss + l2, (data_loss, parts, l2, batch_stats)

    grads, (data_loss, parts, l2, batch_stats) = jax.grad(objective, has_aux=True)(state.params)
    tx = make_optimizer(config, state.steps_per_epoch)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {
        "loss": data_loss,
        **parts,
        "l2": l2,
        "learning_rate": learning_rate_schedule(config, state.steps_per_epoch)(state.step),
    }
    new_state = state.replace(
        step=state.step + 1, params=params, batch_stats=batch_stats, opt_state=opt_state
    )
    return new_state, metrics


@functools.partial(jax.jit, donate_argnums=(0,))
def train_step(state: TrainState, batch: Batch, weights: LossWeights):
    """One Adam step on a batch (BatchNorm in train mode, flip augmentation).

    Args:
      state: the train state; its buffers are donated (do not reuse the argument).
      batch: raw-label batch (module docstring).
      weights: the lambdas of Eq. 1.

    Returns:
      ``(new_state, metrics)``; ``metrics`` holds scalars ``loss`` (Eq. 1, without L2), one
      entry per term of :data:`gatejax.loss.TERMS`, ``l2`` (the weighted penalty) and the
      ``learning_rate`` used for this step.
    """
    return _train_step(state, batch, weights)


@jax.jit
def eval_step(state: TrainState, batch: Batch, weights: LossWeights):
    """Loss terms and predictions on a batch, BatchNorm in eval mode, no augmentation.

    Returns:
      ``(metrics, pred, target)``: ``metrics`` has ``loss`` and the terms of Eq. 1 (batch
      means), ``pred`` and ``target`` are (B, R, C, 5).
    """
    config = state.config
    pred = model.apply_eval(state.variables, to_float01(batch["images"]), config.grid)
    target = encode_batch(batch, config)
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

    def add(total, batch):
        moments = model.batch_moments(variables, to_float01(batch), state.config.grid)
        return jax.tree_util.tree_map(jnp.add, total, moments), None

    zeros = jax.tree_util.tree_map(jnp.zeros_like, state.batch_stats)
    total, _ = jax.lax.scan(add, zeros, images)
    return state.replace(batch_stats=jax.tree_util.tree_map(lambda t: t / images.shape[0], total))


def train_epoch(state: TrainState, data: Batch, order: jax.Array, weights: LossWeights):
    """One epoch as a ``lax.scan``: ``order`` (steps, B) int indices into the arrays of ``data``.

    ``data`` holds the whole training set as device arrays (same keys as a batch). Pure and
    jit-/vmap-able (e.g. ``jax.jit(jax.vmap(train_epoch, (0, None, None, 0)))`` trains many
    lambdas at once). Returns ``(state, metrics)`` with each metric stacked over steps.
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
    "BATCH_KEYS",
    "TERMS",
    "LossWeights",
    "TrainConfig",
    "TrainState",
    "augment",
    "create_train_state",
    "encode_batch",
    "eval_step",
    "l2_penalty",
    "learning_rate_schedule",
    "make_optimizer",
    "mean_metrics",
    "recalibrate_batch_stats",
    "select",
    "to_float01",
    "train_epoch",
    "train_step",
]
