"""Config, train state and the jitted train / eval steps of the corner UNet (pure).

The optimiser, the learning-rate schedule, coupled L2 and decoupled decay, and the
augmentations are those of :mod:`gatejax.detectors.gatenet.train`, read from a
:class:`gatejax.detectors.gatenet.train.TrainConfig` held in :attr:`CornerConfig.train` (a recipe of
``gatejax.detectors.gatenet.train.RECIPES`` plus overrides): ``learning_rate``, ``lr_schedule``,
``lr_boundaries`` / ``lr_multipliers`` (epochs), ``lr_final_fraction``, ``warmup_steps``,
``adam_*``, ``weight_decay``, ``decoupled_weight_decay``, ``batch_size``, ``flip_prob``,
``brightness`` / ``contrast`` / ``saturation``, ``seed``, ``image_size`` and ``conv_backend``
(``"onednn"``: the train step's 3x3 convs by :func:`gatejax.training.onednn.conv3x3`, the same math
as XLA's; eval, checkpoints and the weights never see it; ``"auto"``, the default: oneDNN
where it builds and loads, else XLA, resolved in :class:`Program`); its other
fields (GateNet's grid, loss, kernels, validation and stopping rule, warm start) do not
apply, and the number of epochs only converts epoch boundaries into steps. The horizontal flip mirrors the corners
(``x -> W - 1 - x``) and exchanges left and right (:data:`gatejax.detectors.corners.FLIP_PERMUTATION`);
it is exact in image space whatever the camera's principal point.

A batch::

    {"images": uint8 (B, H, W, 3), "corners_px": (B, G, 4, 2), "corner_visible": bool (B, G, 4),
     "mask": bool (B, G)}

plus, for a UNet with the centre head (``centre_head=1``), GateNet's labels
``"center_px" (B, G, 2)``, ``"distance_m" (B, G)``, ``"yaw_rad" (B, G)`` (:data:`CENTRE_KEYS`);
the flip mirrors the centre and negates the yaw, as GateNet's.

The static part (:class:`Program`: architecture, input size, batch size, conv backend) fixes the compiled
step; target widths, loss weights and the recipe's numbers are data in the state.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from gatejax.detectors.corners import FLIP_PERMUTATION
from gatejax.detectors.corners import model as M
from gatejax.detectors.corners.loss import LossWeights, loss
from gatejax.detectors.corners.targets import batch_centre_targets, batch_targets
from gatejax.detectors.gatenet import train as T
from gatejax.detectors.gatenet.config import check_finite
from gatejax.training import conv_backend as CB

BATCH_KEYS = ("images", "corners_px", "corner_visible", "mask")
CENTRE_KEYS = ("center_px", "distance_m", "yaw_rad")  # the centre head's labels (GateNet's)
# The TrainConfig fields the corner detector uses (module docstring); the others (GateNet's
# grid, loss, kernels, validation, stopping rule, warm start; epochs: a run is step-limited)
# do not apply
TRAIN_FIELDS = ("image_size", "batch_size", "learning_rate", "lr_schedule", "lr_boundaries", "lr_multipliers",
                "lr_final_fraction", "warmup_steps", "adam_b1", "adam_b2", "adam_eps", "weight_decay",
                "decoupled_weight_decay", "flip_prob", "brightness", "contrast", "saturation", "seed",
                "conv_backend")


@dataclasses.dataclass(frozen=True)
class CornerConfig:
    """One corner-detector run: network, targets, loss weights, decoding, and the recipe."""

    depth: int = 3
    width: int = 8
    stride: int = 2
    bn_momentum: float = 0.9
    image_size: tuple[int, int] = (160, 120)  # (W, H) of the network input
    sigma_px: float = 2.0  # heatmap Gaussian, input pixels
    paf_width_px: float = 3.0  # half-width of a PAF band, input pixels
    loss_heatmap: float = 1.0
    loss_paf: float = 1.0
    loss_peak: float = 10.0
    peak_threshold: float = 0.3  # decoding: a heatmap peak above this is a corner
    max_peaks: int = 12  # decoding: candidates per corner type
    centre_head: int = 0  # 1: also gate centres, log distance and yaw (gatejax.detectors.corners.model's centre head)
    centre_sigma_px: float = 4.0  # the centre heatmap's Gaussian, input pixels
    loss_centre: float = 1.0  # weight of the centre heatmap's loss (centre head)
    loss_centre_reg: float = 1.0  # weight of the distance / yaw regression at the centres (centre head)
    centre_threshold: float = 0.3  # decoding: a centre-heatmap peak above this is a gate
    train: T.TrainConfig = T.TrainConfig(**T.RECIPES["paper"])

    def __post_init__(self):
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        if isinstance(self.train, Mapping):
            object.__setattr__(self, "train", T.TrainConfig.from_dict(self.train))
        M.check_arch(self.arch, self.image_size)
        for name in ("sigma_px", "paf_width_px", "centre_sigma_px"):
            check_finite(name, getattr(self, name), 0.0, low_open=True)
        for name in ("loss_heatmap", "loss_paf", "loss_peak", "loss_centre", "loss_centre_reg"):
            check_finite(name, getattr(self, name), 0.0)
        check_finite("peak_threshold", self.peak_threshold)
        check_finite("centre_threshold", self.centre_threshold)
        if int(self.max_peaks) < 1:
            raise ValueError(f"max_peaks must be >= 1, got {self.max_peaks}")

    @property
    def arch(self) -> M.Arch:
        return M.Arch(int(self.depth), int(self.width), int(self.stride), float(self.bn_momentum),
                      int(self.centre_head))

    @property
    def program(self) -> "Program":
        return Program(self.arch, self.image_size, int(self.train.batch_size),
                       CB.resolve_conv_backend(self.train.conv_backend))

    @property
    def loss_weights(self) -> LossWeights:
        return LossWeights(self.loss_heatmap, self.loss_paf, self.loss_peak, self.loss_centre, self.loss_centre_reg)

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["image_size"] = list(self.image_size)
        out["train"] = self.train.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CornerConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown CornerConfig keys: {sorted(unknown)}")
        return cls(**d)


def corner_fields() -> dict[str, type]:
    """CornerConfig's own fields (not ``train``; ``image_size`` is the recipe's) -> their type."""
    hints = typing.get_type_hints(CornerConfig)
    return {f.name: hints[f.name] for f in dataclasses.fields(CornerConfig) if f.name not in ("train", "image_size")}


class Program(NamedTuple):
    arch: M.Arch
    image_size: tuple[int, int]
    batch_size: int
    conv_backend: str = "xla"  # "onednn": the train step's 3x3 convs through gatejax.training.onednn ("auto" resolved)


def make_hparams(config: CornerConfig, steps_per_epoch: int, total_steps: int | None = None) -> dict[str, Any]:
    """:func:`gatejax.detectors.gatenet.train.make_hparams` of the recipe plus the corner targets' widths and
    loss weights; ``total_steps`` (a step-limited run) replaces ``epochs * steps_per_epoch``
    as the length of the cosine schedule."""
    h = T.make_hparams(config.train, steps_per_epoch)
    if total_steps is not None:
        h["total_steps"] = jnp.asarray(float(total_steps), jnp.float32)
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    h.pop("lambdas", None)
    h["sigma_px"] = f32(config.sigma_px)
    h["paf_width_px"] = f32(config.paf_width_px)
    h["centre_sigma_px"] = f32(config.centre_sigma_px)
    h["loss"] = LossWeights(*(f32(v) for v in config.loss_weights))
    return h


@struct.dataclass
class CornerState:
    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array
    hparams: dict[str, Any]
    program: Program = struct.field(pytree_node=False)

    @property
    def variables(self) -> dict[str, Any]:
        return {"params": self.params, "batch_stats": self.batch_stats}


def create_state(rng: jax.Array, config: CornerConfig, steps_per_epoch: int,
                 total_steps: int | None = None) -> CornerState:
    """Fresh He-normal weights (from ``rng``), Adam state, step 0 (see :func:`make_hparams`)."""
    init_rng, aug_rng = jax.random.split(rng)
    variables = M.init_variables(init_rng, config.arch, config.image_size)
    hparams = make_hparams(config, steps_per_epoch, total_steps)
    return CornerState(jnp.zeros((), jnp.int32), variables["params"], variables["batch_stats"],
                       T.make_optimizer(hparams).init(variables["params"]), aug_rng, hparams, config.program)


def flip(batch: Mapping[str, jax.Array], rng: jax.Array, flip_prob, width: int) -> dict[str, jax.Array]:
    """Random horizontal flip per sample of the images and their corner labels (module docstring)."""
    out = {k: jnp.asarray(v) for k, v in batch.items()}
    f = jax.random.bernoulli(rng, flip_prob, (out["images"].shape[0],))
    perm = jnp.array(FLIP_PERMUTATION)
    out["images"] = jnp.where(f[:, None, None, None], out["images"][:, :, ::-1], out["images"])
    c = out["corners_px"]
    mirrored = jnp.stack([width - 1 - c[..., 0], c[..., 1]], -1)[:, :, perm]
    out["corners_px"] = jnp.where(f[:, None, None, None], mirrored, c)
    out["corner_visible"] = jnp.where(f[:, None, None], out["corner_visible"][:, :, perm], out["corner_visible"])
    if "center_px" in out:  # the centre head's labels: x mirrored, yaw negated (GateNet's flip)
        cx = out["center_px"]
        out["center_px"] = jnp.where(f[:, None, None], jnp.stack([width - 1 - cx[..., 0], cx[..., 1]], -1), cx)
        out["yaw_rad"] = jnp.where(f[:, None], -out["yaw_rad"], out["yaw_rad"])
    return out


def make_targets(state: CornerState, batch: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    p, h = state.program, state.hparams
    out = batch_targets(batch["corners_px"], batch["corner_visible"], batch["mask"], p.image_size,
                        p.arch.stride, h["sigma_px"], h["paf_width_px"])
    if p.arch.centre:
        missing = [k for k in CENTRE_KEYS if k not in batch]
        if missing:
            raise ValueError(f"a UNet with the centre head trains on GateNet's labels too; the batch lacks {missing}")
        out.update(batch_centre_targets(batch["center_px"], batch["distance_m"], batch["yaw_rad"], batch["mask"],
                                        p.image_size, p.arch.stride, h["centre_sigma_px"]))
    return out


def _apply_train_fn(conv_backend: str):
    """:func:`gatejax.detectors.corners.model.apply_train`, for ``"onednn"`` where the backend can be
    built its conv3x3 + BatchNorm + ReLU blocks by oneDNN (:func:`gatejax.detectors.corners.fused.apply_train`;
    ``GATEJAX_ONEDNN_FUSED=0``: only the 3x3 convs), else XLA's, with an ``UnavailableWarning``
    saying why; ``"auto"`` as :func:`gatejax.training.conv_backend.resolve_conv_backend` resolves it."""
    conv_backend = CB.resolve_conv_backend(conv_backend)
    if conv_backend == "onednn":
        from gatejax.training import onednn

        if onednn.usable_for_training():
            if onednn.fused_blocks():
                from gatejax.detectors.corners import fused

                return fused.apply_train
            return onednn.with_onednn_convs(M.apply_train)
    return M.apply_train


def _train_step(state: CornerState, batch):
    h = state.hparams
    apply_train = _apply_train_fn(state.program.conv_backend)
    flip_key, photo_key = jax.random.split(jax.random.fold_in(state.rng, state.step))
    batch = flip(batch, flip_key, h["flip_prob"], state.program.image_size[0])
    images = T.photometric(T.to_float01(batch["images"]), photo_key, h["brightness"], h["contrast"], h["saturation"])
    target = make_targets(state, batch)

    def objective(params):
        out, batch_stats = apply_train({"params": params, "batch_stats": state.batch_stats}, images,
                                       state.program.arch)
        data_loss, parts = loss(out, target, h["loss"])
        l2 = h["weight_decay"] * T.l2_penalty(params)
        return data_loss + l2, (data_loss, parts, l2, batch_stats)

    grads, (data_loss, parts, l2, batch_stats) = jax.grad(objective, has_aux=True)(state.params)
    updates, opt_state = T.make_optimizer(h).update(grads, state.opt_state, state.params)
    rate = T.learning_rate_at(h, state.step)
    decay = h["decoupled_weight_decay"]
    updates = {name: jax.tree_util.tree_map(lambda u, p: u - rate * decay * p, layer, state.params[name])
               if name.startswith("conv") else layer for name, layer in updates.items()}
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": data_loss, **parts, "l2": l2, "learning_rate": rate}
    return state.replace(step=state.step + 1, params=params, batch_stats=batch_stats, opt_state=opt_state), metrics


@functools.partial(jax.jit, donate_argnums=(0,))
def train_step(state: CornerState, batch):
    """One Adam step (BatchNorm in train mode, flip and photometric augmentation).

    Returns ``(new_state, metrics)`` with scalars ``loss`` (without L2), ``heatmap``,
    ``paf``, ``l2`` and ``learning_rate``. ``state``'s buffers are donated.
    """
    return _train_step(state, batch)


@jax.jit
def eval_step(state: CornerState, batch):
    """``(metrics, outputs (B, h, w, 12 or 16))`` in eval mode, no augmentation."""
    out = M.apply_eval(state.variables, T.to_float01(batch["images"]), state.program.arch)
    total, parts = loss(out, make_targets(state, batch), state.hparams["loss"])
    return {"loss": total, **parts}, out
