"""Config, train state, the losses (Eq. 3, the segment drift) and the jitted train / predict steps (pure).

The paper's recipe: Adam at a learning rate of 0.01 (Keras' defaults otherwise: beta
0.9 / 0.999, epsilon 1e-7), batch 8, the Euclidean distance between the predicted and
the true relative translation as the loss (Eq. 3), no augmentation. Training here is
step-limited (the paper's 100 epochs over 1,007 frames are about 12,600 steps at batch 8).

Beyond it, all off by default: batches of windows of ``segment_length`` K consecutive stacks
(:mod:`gatejax.egomotion.samples`) and the drift Eq. 2 accumulates over each window added
to the loss with the weight ``loss_segment`` (:func:`segment_loss`); a piecewise-constant
learning rate (``lr_boundaries``, ``lr_multipliers``: :func:`scheduled_rate`); the initial
weights and BatchNorm statistics of another run (``init_from``, read by
:func:`gatejax.egomotion.driver.initial_state`).

A batch::

    {"grey": (B, S, S, 6), "edges": (B, S, S, 6)  uint8-valued stacks (gatejax.egomotion.sequences),
     "target_m": float32 (B, 3)                    Eq. 1's relative translation of the stack's last frame,
     "rot_w": float32 (B, 3, 3)                    R(q_{i-1}) of that translation, body -> world
                                                   (read when segment_length > 1)}
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import optax
from flax import struct

from gatejax.egomotion import model as M
from gatejax.egomotion.sequences import CANNY_HIGH, CANNY_LOW, INPUT_SIZE, check_thresholds

ADAM_EPSILON = 1e-7  # Keras' default (the paper trained with Keras)
BATCH_KEYS = ("grey", "edges", "target_m", "rot_w")
# fields that to_dict writes only when set: a run without them has the dict of the paper's recipe
OPTIONAL = {"segment_length": 1, "loss_segment": 0.0, "lr_boundaries": (), "lr_multipliers": (), "init_from": None}


@dataclasses.dataclass(frozen=True)
class EgoConfig:
    """One ego-motion run: the input pipeline, the network and the optimiser (the paper's by default)."""

    input_size: int = INPUT_SIZE  # S: stacks resized to S x S (the paper's 224)
    canny_low: float = CANNY_LOW
    canny_high: float = CANNY_HIGH
    width: float = 1.0  # channel multiplier of the network (gatejax.egomotion.model)
    edge_stream: bool = True  # False: grey stack only (the paper's ablation)
    bn_momentum: float = 0.9
    learning_rate: float = 0.01
    batch_size: int = 8
    seed: int = 0  # the initial weights and the batch order
    segment_length: int = 1  # K: batches of batch_size / K windows of K consecutive stacks
    loss_segment: float = 0.0  # weight of segment_loss beside Eq. 3 (needs K > 1)
    lr_boundaries: tuple[int, ...] = ()  # steps from which the rate is learning_rate * lr_multipliers[j]
    lr_multipliers: tuple[float, ...] = ()
    init_from: str | None = None  # a run folder or checkpoint whose weights and statistics start the run

    def __post_init__(self):
        object.__setattr__(self, "lr_boundaries", tuple(int(b) for b in self.lr_boundaries))
        object.__setattr__(self, "lr_multipliers", tuple(float(m) for m in self.lr_multipliers))
        check_thresholds(self.canny_low, self.canny_high)
        M.check_arch(self.arch)
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate}")
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if int(self.segment_length) < 1 or self.batch_size % self.segment_length:
            raise ValueError(f"batch_size ({self.batch_size}) must be a multiple of segment_length "
                             f"({self.segment_length} >= 1)")
        if not (math.isfinite(self.loss_segment) and self.loss_segment >= 0):
            raise ValueError(f"loss_segment must be >= 0, got {self.loss_segment}")
        if self.loss_segment > 0 and self.segment_length == 1:
            raise ValueError("loss_segment needs segment_length > 1 (over one stack the segment term is Eq. 3)")
        b, m = self.lr_boundaries, self.lr_multipliers
        if len(b) != len(m):
            raise ValueError(f"{len(b)} lr_boundaries and {len(m)} lr_multipliers: give one multiplier per boundary")
        if any(x < 1 for x in b) or any(y <= x for x, y in zip(b, b[1:])):
            raise ValueError(f"lr_boundaries must be increasing steps >= 1, got {list(b)}")
        if not all(math.isfinite(x) and x > 0 for x in m):
            raise ValueError(f"lr_multipliers must be positive, got {list(m)}")

    @property
    def arch(self) -> M.Arch:
        return M.Arch(int(self.input_size), float(self.width), bool(self.edge_stream), float(self.bn_momentum))

    @property
    def lr_schedule(self) -> tuple[tuple[int, float], ...]:
        """``((boundary, multiplier), ...)``, the static schedule of :func:`scheduled_rate`."""
        return tuple(zip(self.lr_boundaries, self.lr_multipliers))

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON values (tuples as lists); those of :data:`OPTIONAL` only when set."""
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
        return {k: v for k, v in d.items() if k not in OPTIONAL or getattr(self, k) != OPTIONAL[k]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EgoConfig":
        """The config of :meth:`to_dict`'s dict (absent fields: their defaults)."""
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown EgoConfig keys: {sorted(unknown)}")
        return cls(**d)


@struct.dataclass
class EgoState:
    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    learning_rate: jax.Array  # the base rate (scheduled_rate scales it)
    arch: M.Arch = struct.field(pytree_node=False)
    loss_segment: jax.Array | float = 0.0  # the segment term's weight (data, as the rate)
    segment_length: int = struct.field(pytree_node=False, default=1)
    lr_schedule: tuple[tuple[int, float], ...] = struct.field(pytree_node=False, default=())

    @property
    def variables(self) -> dict[str, Any]:
        return {"params": self.params, "batch_stats": self.batch_stats}


def optimizer(learning_rate) -> optax.GradientTransformation:
    """Adam with Keras' epsilon; ``learning_rate`` may be traced (it is data in the state)."""
    return optax.adam(learning_rate, eps=ADAM_EPSILON)


def make_state(config: EgoConfig, step, params, batch_stats, opt_state) -> EgoState:
    """The state of ``config`` (its rate, segment weight and length, schedule) with these leaves."""
    return EgoState(step, params, batch_stats, opt_state, jnp.asarray(config.learning_rate, jnp.float32),
                    config.arch, jnp.asarray(config.loss_segment, jnp.float32), int(config.segment_length),
                    config.lr_schedule)


def create_state(config: EgoConfig, variables: Mapping[str, Any] | None = None) -> EgoState:
    """Fresh weights from ``config.seed`` (:func:`gatejax.egomotion.model.init_variables`), or
    ``variables`` (``params`` and ``batch_stats``, e.g. another run's), a fresh Adam state,
    step 0, committed to the device as every train step's output is (a mix of committed and
    uncommitted leaves would compile the step a second time)."""
    if variables is None:
        variables = M.init_variables(config.seed, config.arch)
    params = jax.tree_util.tree_map(jnp.asarray, variables["params"])
    state = make_state(config, jnp.zeros((), jnp.int32), params,
                       jax.tree_util.tree_map(jnp.asarray, variables["batch_stats"]), _adam_init(params))
    return jax.device_put(state, jax.devices()[0])


# Adam's state does not depend on the learning rate: one compiled init per network shape
_adam_init = jax.jit(lambda params: optimizer(0.0).init(params))


def abstract_state(config: EgoConfig) -> EgoState:
    """The shapes and dtypes of :func:`create_state`'s state (nothing drawn or computed)."""
    shapes = M.variable_shapes(config.arch)
    return make_state(config, jax.ShapeDtypeStruct((), jnp.int32), shapes["params"], shapes["batch_stats"],
                      jax.eval_shape(_adam_init, shapes["params"]))


def scheduled_rate(learning_rate, step, schedule: tuple[tuple[int, float], ...] = ()):
    """The rate of the update from ``step`` to ``step + 1``: ``learning_rate`` times the
    multiplier of the last boundary ``<= step`` of ``schedule`` ``((boundary, multiplier),
    ...)`` (increasing boundaries), 1 before the first: optax's ``piecewise_constant_schedule``,
    whose scales are relative to the previous rate, with the multipliers relative to the base."""
    if not schedule:
        return learning_rate
    previous = (1.0,) + tuple(m for _, m in schedule[:-1])
    scales = {int(b): m / p for (b, m), p in zip(schedule, previous)}
    return learning_rate * optax.piecewise_constant_schedule(1.0, scales)(step)


def loss(pred_m: jax.Array, target_m: jax.Array) -> jax.Array:
    """Eq. 3: the mean over the batch of ``||x_hat - x||_2`` (m); ``(B, 3), (B, 3) -> ()``.

    The norm is ``sqrt(sum d^2 + 1e-12)``: finite gradients where the error is exactly zero.
    """
    return jnp.mean(jnp.sqrt(jnp.sum(jnp.square(pred_m - target_m), -1) + 1e-12))


def segment_loss(pred_m: jax.Array, target_m: jax.Array, rot_w: jax.Array, segment_length: int) -> jax.Array:
    """The drift of Eq. 2 over windows of K = ``segment_length`` consecutive stacks, per stack
    (m): the mean over the windows of ``|| sum_k R(q_{k-1}) (x_hat_k - x_k) || / K``.

    Eq. 2 integrates ``p^w_i = R(q_{i-1}) p^c_i + p^w_{i-1}`` with the true orientations, so
    the predicted trajectory ends a window ``sum_k R(q_{k-1}) (x_hat_k - x_k)`` away from the
    truth. Rows ``j K .. j K + K - 1`` of ``(B, 3), (B, 3), (B, 3, 3)`` are window j
    (:func:`gatejax.egomotion.samples.batches`); ``-> ()``. The norm has Eq. 3's
    ``+ 1e-12`` under the root; with K = 1 the term is Eq. 3 (a rotation keeps the norm).
    """
    world = jnp.einsum("bij,bj->bi", rot_w, pred_m - target_m)
    drift = jnp.sum(world.reshape(-1, segment_length, 3), axis=1)
    return jnp.mean(jnp.sqrt(jnp.sum(jnp.square(drift), -1) + 1e-12)) / segment_length


def _train_step(state: EgoState, batch: Mapping[str, jax.Array]):
    k = state.segment_length

    def objective(params):
        pred, batch_stats = M.apply_train({"params": params, "batch_stats": state.batch_stats}, batch["grey"],
                                          batch["edges"], state.arch)
        eq3 = loss(pred, batch["target_m"])
        if k == 1:
            return eq3, (batch_stats, {})
        segment = segment_loss(pred, batch["target_m"], batch["rot_w"], k)
        return eq3 + state.loss_segment * segment, (batch_stats, {"loss": eq3, "loss_segment": segment})

    (value, (batch_stats, parts)), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
    rate = scheduled_rate(state.learning_rate, state.step, state.lr_schedule)
    updates, opt_state = optimizer(rate).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": value, **parts, "grad_norm": optax.tree.norm(grads), "learning_rate": rate}
    if parts:
        metrics["objective"] = value
    return state.replace(step=state.step + 1, params=params, batch_stats=batch_stats, opt_state=opt_state), metrics


@functools.partial(jax.jit, donate_argnums=(0,))
def train_step(state: EgoState, batch: Mapping[str, jax.Array]):
    """One Adam step (BatchNorm in train mode). Returns ``(new_state, metrics)`` with the
    scalars ``loss`` (Eq. 3, m), ``grad_norm`` and ``learning_rate`` (this step's), and with
    K > 1 ``loss_segment`` (:func:`segment_loss`, m) and ``objective`` (Eq. 3 + its weight
    times it, what the gradient is of); ``state``'s buffers are donated."""
    return _train_step(state, batch)


@functools.partial(jax.jit, static_argnums=(3,))
def predict(variables, grey, edges, arch: M.Arch) -> jax.Array:
    """Eval-mode relative translations ``(B, 3)`` (m) of stacks ``(B, S, S, 6)``."""
    return M.apply_eval(variables, grey, edges, arch)
