"""Train state, optimizer, and the jitted train / eval steps of GateNet (paper III-C).

Everything here is a pure function of pytrees:

* :class:`TrainConfig` -- one frozen, hashable dataclass of hyper-parameters (model grid and
  input size, Adam, learning-rate schedule, L2, default lambdas, augmentation, seed, early
  stopping). Only its :data:`STATIC_FIELDS` (grid, input size, batch size, kernels, conv
  backend, filters) are
  static under ``jit`` (:class:`Program`, where ``conv_backend="auto"``, the default, is
  already the backend this machine runs: :func:`resolve_conv_backend`); the rest travel in the state as data
  (:func:`make_hparams`) or stay on the host, so changing a seed, a lambda, the learning
  rate, the epochs or the patience never recompiles the step.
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
offset are not regularised. We add the same penalty to the loss; see ``gatejax.loss`` for
how our loss reduction scales it relative to the authors'.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import flax
import numpy as np
import optax
from flax import struct

from gatejax import encoding, model
from gatejax.loss import TERMS, LossWeights, loss

Batch = Mapping[str, jax.Array]
BATCH_KEYS = ("images", "center_px", "distance_m", "yaw_rad", "mask")
SCHEDULES = ("piecewise", "cosine")  # index = the schedule code in the hyper-parameters
KERNELS = ("flax", "fastconv")  # gatejax.model or gatejax.fastconv (same math)
CONV_BACKENDS = ("xla", "onednn")  # what a train step runs: XLA's convolutions or gatejax.onednn's custom calls (same math)
# TrainConfig.conv_backend: one of CONV_BACKENDS, or "auto" (oneDNN where it builds and loads here, else XLA;
# resolve_conv_backend), the default
CONV_BACKEND_CHOICES = ("auto", *CONV_BACKENDS)
# Fields that fix the compiled program (shapes, or which functions are traced). Everything
# else in TrainConfig is data (HParams) or host-side (epochs count, patience, threshold...).
STATIC_FIELDS = ("grid", "image_size", "batch_size", "kernels", "conv_backend", "filters", "skip_pools")


def _finite(name: str, value: float, low: float | None = None, high: float | None = None,
            low_open: bool = False, high_open: bool = False) -> None:
    ok = math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
        hi = "" if high is None else f"{'<' if high_open else '<='} {high:g}"
        rng = " and ".join(x for x in (lo, hi) if x)
        raise ValueError(f"{name} must be finite{' and ' + rng if rng else ''}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of one training run (hashable; saved with every checkpoint).

    Only :data:`STATIC_FIELDS` shape the compiled train step; every other field is passed to
    it as data (:func:`make_hparams`) or used on the host, so runs that differ in seed,
    lambdas, learning rate, schedule, epochs, patience, threshold ... share one program.
    """

    grid: tuple[int, int] = (3, 4)  # (R, C)
    image_size: tuple[int, int] = (160, 120)  # (W, H) of the network input
    filters: tuple[int, ...] = model.FILTERS  # output channels of the conv blocks (the paper's 16-32-16-16-16-16)
    skip_pools: int = 0  # the last N 2x2 poolings left out: the head sees a 2^N times finer map (0: the paper's)
    batch_size: int = 32
    epochs: int = 300
    learning_rate: float = 1e-3
    lr_schedule: str = "piecewise"  # piecewise: multipliers by epoch; cosine: to lr_final_fraction
    lr_boundaries: tuple[int, ...] = (5, 8)  # piecewise: epochs at which the multiplier changes
    lr_multipliers: tuple[float, ...] = (0.1, 0.01)  # piecewise: multiplier of the base rate from each boundary
    lr_final_fraction: float = 0.0  # cosine: final rate / base rate
    warmup_steps: int = 0  # linear warm-up of the rate over this many steps (0 = none)
    adam_b1: float = 0.9
    adam_b2: float = 0.999
    adam_eps: float = 1e-8
    weight_decay: float = 2e-4  # coupled L2 on conv/dense kernels and biases (the authors')
    decoupled_weight_decay: float = 0.0  # AdamW-style decay of the same weights (rate-scaled)
    lambdas: LossWeights = LossWeights()
    flip_prob: float = 0.5  # horizontal flip: x -> W - 1 - x, yaw -> -yaw
    brightness: float = 0.0  # photometric jitter: image * (1 + U(-b, b))
    contrast: float = 0.0  # (image - mean) * (1 + U(-c, c)) + mean
    saturation: float = 0.0  # grey + (image - grey) * (1 + U(-s, s))
    kernels: str = "flax"  # "flax" (gatejax.model) or "fastconv" (gatejax.fastconv, same math)
    conv_backend: str = "auto"  # "auto" (oneDNN where it builds and loads, else XLA), "xla" or "onednn" (gatejax.onednn: the train step's 3x3 convs on CPU)
    seed: int = 0
    init_from: str = ""  # warm start: a checkpoint's variables (the head only if the grid matches); "" = fresh
    patience: int = 10  # early stopping: validations without a better validation loss
    eval_every_steps: int = 0  # validate every this many steps as well as after each epoch (0: epochs only)
    threshold: float = 0.7  # confidence threshold of the validation detection metrics
    bn_recalibration_batches: int = 50  # re-estimate BN statistics on this many batches per validation; 0 = off

    def __post_init__(self):
        object.__setattr__(self, "grid", tuple(int(v) for v in self.grid))
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "lr_boundaries", tuple(int(v) for v in self.lr_boundaries))
        object.__setattr__(self, "filters", model.check_filters(self.filters))
        object.__setattr__(self, "lr_multipliers", tuple(float(v) for v in self.lr_multipliers))
        lambdas = self.lambdas
        if isinstance(lambdas, Mapping):
            unknown = set(lambdas) - set(LossWeights._fields)
            if unknown:
                raise ValueError(f"unknown lambdas {sorted(unknown)}; expected {list(LossWeights._fields)}")
            lambdas = LossWeights(**lambdas)
        object.__setattr__(self, "lambdas", LossWeights(*(float(v) for v in lambdas)))
        for name, v in zip(LossWeights._fields, self.lambdas):
            _finite(f"lambda_{name}", v, 0.0)
        if len(self.lr_boundaries) != len(self.lr_multipliers):
            raise ValueError("lr_boundaries and lr_multipliers must have the same length")
        if list(self.lr_boundaries) != sorted(self.lr_boundaries) or any(b < 0 for b in self.lr_boundaries):
            raise ValueError(f"lr_boundaries must be increasing and >= 0, got {self.lr_boundaries}")
        for v in self.lr_multipliers:
            _finite("lr_multipliers", v, 0.0)
        if len(self.grid) != 2 or min(self.grid) < 1:
            raise ValueError(f"grid must be (rows, cols) >= 1, got {self.grid}")
        for name in ("batch_size", "epochs", "patience"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("warmup_steps", "bn_recalibration_batches", "eval_every_steps"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.lr_schedule not in SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {SCHEDULES}, got {self.lr_schedule!r}")
        if self.kernels not in KERNELS:
            raise ValueError(f"kernels must be one of {KERNELS}, got {self.kernels!r}")
        if self.conv_backend not in CONV_BACKEND_CHOICES:
            raise ValueError(f"conv_backend must be one of {CONV_BACKEND_CHOICES}, got {self.conv_backend!r}")
        _finite("learning_rate", self.learning_rate, 0.0, low_open=True)
        _finite("lr_final_fraction", self.lr_final_fraction, 0.0, 1.0)
        _finite("adam_b1", self.adam_b1, 0.0, 1.0, high_open=True)
        _finite("adam_b2", self.adam_b2, 0.0, 1.0, high_open=True)
        _finite("adam_eps", self.adam_eps, 0.0, low_open=True)
        _finite("weight_decay", self.weight_decay, 0.0)
        _finite("decoupled_weight_decay", self.decoupled_weight_decay, 0.0)
        _finite("flip_prob", self.flip_prob, 0.0, 1.0)
        for name in ("brightness", "contrast", "saturation"):
            _finite(name, getattr(self, name), 0.0, 1.0)
        _finite("threshold", self.threshold, 0.0, 1.0, low_open=True, high_open=True)
        if not isinstance(self.skip_pools, int) or isinstance(self.skip_pools, bool):
            raise ValueError(f"skip_pools must be an integer, got {self.skip_pools!r}")
        model.feature_shape(self.image_size, model.n_pools(self.filters, self.skip_pools))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists, lambdas by name)."""
        out = dataclasses.asdict(self)
        out["lambdas"] = self.lambdas._asdict()
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error (missing keys take defaults)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown TrainConfig keys: {sorted(unknown)}")
        return cls(**d)

    @property
    def program(self) -> "Program":
        """The static part, ``conv_backend="auto"`` resolved (:func:`resolve_conv_backend`)."""
        return Program(self.grid, self.image_size, self.batch_size, self.kernels,
                       resolve_conv_backend(self.conv_backend), self.filters, self.skip_pools)


def conv_backend_choice(conv_backend: str) -> tuple[str, str]:
    """``(backend, why)``: the backend a train step of ``conv_backend`` runs here and a one-line reason.

    ``"xla"``: ``("xla", "asked for")``. ``"onednn"`` and ``"auto"``: ``("onednn", "oneDNN <version>
    <runtime> (<where from>)")`` where :func:`gatejax.onednn.availability` says the backend builds
    and loads, else ``("xla", <why not>)``. The first call in a process builds or loads the library
    (:mod:`gatejax.onednn.build`: cached on disk, the outcome remembered for the process).
    """
    if conv_backend not in CONV_BACKEND_CHOICES:
        raise ValueError(f"conv_backend must be one of {CONV_BACKEND_CHOICES}, got {conv_backend!r}")
    if conv_backend == "xla":
        return "xla", "asked for"
    from gatejax import onednn

    ok, reason = onednn.availability()
    return ("onednn" if ok else "xla"), reason


def resolve_conv_backend(conv_backend: str) -> str:
    """The backend a :class:`Program` holds (one of :data:`CONV_BACKENDS`): ``"auto"`` is
    :func:`conv_backend_choice`'s; ``"xla"`` and ``"onednn"`` stay as asked (a train step traced
    for an ``"onednn"`` that cannot be built here runs XLA's convolutions, with an
    :class:`gatejax.onednn.UnavailableWarning`)."""
    if conv_backend == "auto":
        return conv_backend_choice(conv_backend)[0]
    if conv_backend not in CONV_BACKENDS:
        raise ValueError(f"conv_backend must be one of {CONV_BACKEND_CHOICES}, got {conv_backend!r}")
    return conv_backend


def conv_backend_notice(conv_backends) -> str | None:
    """The one console line of a training run asked for ``conv_backends`` (an iterable of
    ``TrainConfig.conv_backend`` values): which convolutions train and, if not oneDNN's, why;
    ``None`` when every one asked for ``"xla"``."""
    asked = sorted(set(conv_backends) - {"xla"})
    if not asked:
        return None
    name = "/".join(asked)
    backend, reason = conv_backend_choice(asked[0])
    if backend == "onednn":
        return f"conv_backend {name}: {reason}"
    return f"notice: conv_backend {name}: oneDNN is unavailable ({reason}); training with XLA's convolutions"


# Named recipes: flat TrainConfig options over the defaults (``gatejax.cli.make_config``).
RECIPES: dict[str, dict[str, Any]] = {
    # the authors' code: Adam 1e-3, x0.1 from epoch 5, x0.01 from epoch 8, batch 32, L2 2e-4
    "authors": {},
    # the paper's text: the same with base rate 1e-2
    "paper": {"learning_rate": 1e-2},
    # ours, the default (benchmarks/README.md, "Time to accuracy"): the paper's rate, its drops
    # moved to epochs 12 and 16, and the faster formulation of the same network
    "gatejax": {"learning_rate": 1e-2, "lr_boundaries": (12, 16), "kernels": "fastconv"},
}
DEFAULT_RECIPE = "gatejax"


class Program(NamedTuple):
    """The static part of a config: what fixes the compiled train step (:data:`STATIC_FIELDS`)."""

    grid: tuple[int, int]
    image_size: tuple[int, int]
    batch_size: int
    kernels: str = "flax"
    conv_backend: str = "xla"
    filters: tuple[int, ...] = model.FILTERS
    skip_pools: int = 0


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
    variables = model.init_variables(init_rng, config.grid, config.image_size, config.filters, config.skip_pools)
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


def augment(batch: Batch, rng: jax.Array, flip_prob: jax.Array | float, width: int) -> dict[str, jax.Array]:
    """Random horizontal flip per sample, applied to the image and its labels alike.

    Mirroring pixel columns maps a centre ``x`` to ``W - 1 - x`` (OpenCV pixel-centre
    convention) and negates the relative yaw; ``y`` and the distance are unchanged. The
    mirrored image is what the same camera sees of the mirrored world only when the
    principal point lies on the vertical centre line, ``cx = (W - 1) / 2`` (the authors'
    ``715.46 / 9 = 79.5`` at 160 px); the driver turns the flip off, with a warning, for a
    camera further from it than ``gatejax.driver.FLIP_TOLERANCE_PX``.
    """
    out = {k: jnp.asarray(v) for k, v in batch.items()}
    images, center_px = out["images"], out["center_px"]
    flip = jax.random.bernoulli(rng, flip_prob, (images.shape[0],))
    out["images"] = jnp.where(flip[:, None, None, None], images[:, :, ::-1, :], images)
    cx = jnp.where(flip[:, None], width - 1 - center_px[..., 0], center_px[..., 0])
    out["center_px"] = center_px.at[..., 0].set(cx)
    out["yaw_rad"] = jnp.where(flip[:, None], -out["yaw_rad"], out["yaw_rad"])
    return out


def photometric(images: jax.Array, rng: jax.Array, brightness, contrast, saturation) -> jax.Array:
    """Per-image brightness, contrast and saturation jitter of float [0, 1] images (labels unchanged).

    Factors are ``1 + U(-a, a)`` for amplitudes ``a``; a stage whose amplitude is 0 is the
    identity exactly (selected, not multiplied by 1). Jittered values are clipped to [0, 1].
    With all three amplitudes 0 (the default) the images pass through a ``lax.cond`` without
    being touched: the selects alone cost four passes over the batch (~10 ms of a ~190 ms
    oneDNN step). Under ``vmap`` over configurations the cond becomes a select (both sides).
    """
    active = (jnp.asarray(brightness) > 0) | (jnp.asarray(contrast) > 0) | (jnp.asarray(saturation) > 0)
    return jax.lax.cond(active, lambda x: _jitter(x, rng, brightness, contrast, saturation), lambda x: x, images)


def _jitter(images: jax.Array, rng: jax.Array, brightness, contrast, saturation) -> jax.Array:
    kb, kc, ks = jax.random.split(rng, 3)
    b = images.shape[0]

    def factor(key, amp):
        return (1.0 + amp * jax.random.uniform(key, (b, 1, 1, 1), minval=-1.0, maxval=1.0)).astype(images.dtype)

    def stage(x, amp, jittered):
        return jnp.where(amp > 0, jnp.clip(jittered, 0.0, 1.0), x)

    x = stage(images, brightness, images * factor(kb, brightness))
    mean = jnp.mean(x, axis=(1, 2, 3), keepdims=True)
    x = stage(x, contrast, (x - mean) * factor(kc, contrast) + mean)
    grey = jnp.mean(x, axis=-1, keepdims=True)
    return stage(x, saturation, grey + (x - grey) * factor(ks, saturation))


def to_float01(images: jax.Array) -> jax.Array:
    """uint8 images -> float32 in [0, 1] (float input passes through)."""
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


def _apply_train_fn(kernels: str, conv_backend: str = "xla"):
    conv_backend = resolve_conv_backend(conv_backend)
    if conv_backend == "onednn":
        from gatejax import onednn

        if onednn.usable_for_training():
            if kernels == "fastconv":
                from gatejax import fastconv

                # whole blocks (conv, BatchNorm + ReLU, pool) unless GATEJAX_ONEDNN_FUSED=0: convs only
                block = onednn.block_train if onednn.fused_blocks() else None
                return functools.partial(fastconv.apply_train, conv=onednn.conv3x3, block=block)
            return onednn.flax_apply_train
    if kernels == "fastconv":
        from gatejax import fastconv

        return fastconv.apply_train
    return model.apply_train


def _train_step(state: TrainState, batch: Batch, weights: LossWeights | None = None):
    h = state.hparams
    weights = h["lambdas"] if weights is None else weights
    grid, (width, _) = state.program.grid, state.program.image_size
    flip_key, photo_key = jax.random.split(jax.random.fold_in(state.rng, state.step))
    batch = augment(batch, flip_key, h["flip_prob"], width)
    images = photometric(to_float01(batch["images"]), photo_key, h["brightness"], h["contrast"], h["saturation"])
    target = encode_batch(batch, grid, state.program.image_size)
    apply_train = _apply_train_fn(state.program.kernels, state.program.conv_backend)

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
    """One Adam step on a batch (BatchNorm in train mode, flip and photometric augmentation).

    Args:
      state: the train state; its buffers are donated (do not reuse the argument).
      batch: raw-label batch (module docstring).
      weights: the lambdas of Eq. 1; ``None`` = the state's own (``hparams["lambdas"]``).

    Returns:
      ``(new_state, metrics)``; ``metrics`` holds scalars ``loss`` (Eq. 1, without L2), one
      entry per term of :data:`gatejax.loss.TERMS`, ``l2`` (the weighted penalty) and the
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
    pred = model.apply_eval(state.variables, to_float01(batch["images"]), grid)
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

    def add(total, batch):
        moments = model.batch_moments(variables, to_float01(batch), state.program.grid)
        return jax.tree_util.tree_map(jnp.add, total, moments), None

    zeros = jax.tree_util.tree_map(jnp.zeros_like, state.batch_stats)
    total, _ = jax.lax.scan(add, zeros, images)
    return state.replace(batch_stats=jax.tree_util.tree_map(lambda t: t / images.shape[0], total))


def train_epoch(state: TrainState, data: Batch, order: jax.Array, weights: LossWeights | None = None):
    """One epoch as a ``lax.scan``: ``order`` (steps, B) int indices into the arrays of ``data``.

    ``data`` holds the whole training set as device arrays (same keys as a batch). Pure and
    jit-/vmap-able. (On XLA:CPU a host loop over :func:`train_step` is much faster; see
    ``gatejax.parallel``.) Returns ``(state, metrics)`` with each metric stacked over steps.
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
    "DEFAULT_RECIPE",
    "KERNELS",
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
    "warm_start",
]
