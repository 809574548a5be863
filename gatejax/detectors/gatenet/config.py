"""GateNet's training configuration: :class:`TrainConfig`, the named :data:`RECIPES` and the
static :class:`Program` part of a config (paper III-C; the optimiser's defaults are the authors').

Only :data:`STATIC_FIELDS` (architecture, grid, input size, batch size, kernels, conv backend,
filters, skipped poolings) fix the compiled train step (:class:`Program`, where
``conv_backend="auto"``, the default, is already the backend this machine runs:
:func:`gatejax.training.conv_backend.resolve_conv_backend`); the rest travel in the state as
data (:func:`gatejax.detectors.gatenet.train.make_hparams`) or stay on the host, so changing a
seed, a lambda, the learning rate, the epochs or the patience never recompiles the step.
The corner UNet's config carries a TrainConfig as its optimiser recipe.

``arch`` picks the network: ``gatenet`` (the default), or a Table I family of
:data:`gatejax.detectors.baselines.ARCHS` trained by the same recipe, loss and driver. The
fast paths (``kernels="fastconv"``, the oneDNN ``conv_backend``) and ``filters`` /
``skip_pools`` are GateNet's: for another family the program holds ``kernels="flax"`` and
``conv_backend="xla"`` (``"auto"`` resolves to XLA; ``"onednn"`` is an error), and
``filters`` / ``skip_pools`` must keep their defaults. :meth:`TrainConfig.to_dict` writes
``arch`` only when it is not ``gatenet``, so a GateNet config (and every checkpoint written
before the field) reads the same as it always has.

``input_filter`` puts one of PencilNet's fixed filters (:mod:`gatejax.detectors.input_filters`:
``none``, ``pencil``, ``sobel``, ``canny``) between the image and the network, for any arch:
the train step applies it after the photometric jitter, the eval step, the BatchNorm
re-estimation and the detectors after ``/255``; the first convolution takes its
``input_filters.channels(name)`` channels. Like ``arch`` it is written only when it is not
``none``, so every checkpoint without it reads as unfiltered.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Mapping, NamedTuple

from gatejax.detectors import baselines, input_filters
from gatejax.detectors.gatenet import model
from gatejax.detectors.gatenet.loss import LossWeights
from gatejax.training.conv_backend import CONV_BACKEND_CHOICES, resolve_conv_backend

BATCH_KEYS = ("images", "center_px", "distance_m", "yaw_rad", "mask")
SCHEDULES = ("piecewise", "cosine")  # index = the schedule code in the hyper-parameters
KERNELS = ("flax", "fastconv")  # gatejax.detectors.gatenet.model or gatejax.detectors.gatenet.fastconv (same math)
# Fields that fix the compiled program (shapes, or which functions are traced). Everything
# else in TrainConfig is data (HParams) or host-side (epochs count, patience, threshold...).
STATIC_FIELDS = ("grid", "image_size", "batch_size", "kernels", "conv_backend", "filters", "skip_pools", "arch",
                 "input_filter")
GATENET = "gatenet"
NO_FILTER = "none"
ARCHS = tuple(baselines.ARCHS)  # gatenet first, then the Table I baselines


def check_finite(name: str, value: float, low: float | None = None, high: float | None = None,
                 low_open: bool = False, high_open: bool = False) -> None:
    """ValueError naming ``name`` unless ``value`` is finite and within the (open or closed) bounds."""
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

    arch: str = GATENET  # the network: gatenet, or a Table I baseline (adrnet-mod, bb-mod, morales-mod, darknet-mod)
    input_filter: str = NO_FILTER  # PencilNet's filter before the network: none, pencil, sobel or canny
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
    kernels: str = "flax"  # "flax" (gatejax.detectors.gatenet.model) or "fastconv" (gatejax.detectors.gatenet.fastconv, same math)
    conv_backend: str = "auto"  # "auto" (oneDNN where it builds and loads, else XLA), "xla" or "onednn" (gatejax.training.onednn: the train step's 3x3 convs on CPU)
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
            check_finite(f"lambda_{name}", v, 0.0)
        if len(self.lr_boundaries) != len(self.lr_multipliers):
            raise ValueError("lr_boundaries and lr_multipliers must have the same length")
        if list(self.lr_boundaries) != sorted(self.lr_boundaries) or any(b < 0 for b in self.lr_boundaries):
            raise ValueError(f"lr_boundaries must be increasing and >= 0, got {self.lr_boundaries}")
        for v in self.lr_multipliers:
            check_finite("lr_multipliers", v, 0.0)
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
        check_finite("learning_rate", self.learning_rate, 0.0, low_open=True)
        check_finite("lr_final_fraction", self.lr_final_fraction, 0.0, 1.0)
        check_finite("adam_b1", self.adam_b1, 0.0, 1.0, high_open=True)
        check_finite("adam_b2", self.adam_b2, 0.0, 1.0, high_open=True)
        check_finite("adam_eps", self.adam_eps, 0.0, low_open=True)
        check_finite("weight_decay", self.weight_decay, 0.0)
        check_finite("decoupled_weight_decay", self.decoupled_weight_decay, 0.0)
        check_finite("flip_prob", self.flip_prob, 0.0, 1.0)
        for name in ("brightness", "contrast", "saturation"):
            check_finite(name, getattr(self, name), 0.0, 1.0)
        check_finite("threshold", self.threshold, 0.0, 1.0, low_open=True, high_open=True)
        if not isinstance(self.skip_pools, int) or isinstance(self.skip_pools, bool):
            raise ValueError(f"skip_pools must be an integer, got {self.skip_pools!r}")
        try:
            input_filters.check(self.input_filter)
        except ValueError:
            raise ValueError(f"input_filter must be one of {', '.join(input_filters.NAMES)}, "
                             f"got {self.input_filter!r}") from None
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {', '.join(ARCHS)}, got {self.arch!r}")
        if self.arch == GATENET:
            model.feature_shape(self.image_size, model.n_pools(self.filters, self.skip_pools))
            return
        if self.conv_backend == "onednn":
            raise ValueError(f"conv_backend onednn is GateNet's fast path; arch {self.arch} trains with XLA's "
                             "convolutions (conv_backend auto or xla)")
        if self.filters != tuple(model.FILTERS) or self.skip_pools:
            raise ValueError(f"filters and skip_pools are GateNet's; arch {self.arch} has its own layers "
                             "(leave them at their defaults)")
        _check_baseline_input(self.arch, self.grid, self.image_size)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists, lambdas by name)."""
        out = dataclasses.asdict(self)
        out["lambdas"] = self.lambdas._asdict()
        if self.arch == GATENET:  # GateNet's dict as it was before the field existed
            del out["arch"]
        if self.input_filter == NO_FILTER:  # likewise an unfiltered model's
            del out["input_filter"]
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
        """The static part, ``conv_backend="auto"`` resolved (:func:`resolve_conv_backend`); a
        baseline family's holds ``kernels="flax"`` and ``conv_backend="xla"`` (module docstring)."""
        if self.arch != GATENET:
            return Program(self.grid, self.image_size, self.batch_size, "flax", "xla", self.filters, self.skip_pools,
                           self.arch, self.input_filter)
        return Program(self.grid, self.image_size, self.batch_size, self.kernels,
                       resolve_conv_backend(self.conv_backend), self.filters, self.skip_pools,
                       input_filter=self.input_filter)


def fast_path_notice(configs) -> str | None:
    """The one console line for baseline configs whose recipe asks for GateNet's fast paths
    (``kernels="fastconv"`` or ``conv_backend="auto"``): they train with XLA's convolutions;
    ``None`` when there are none."""
    asked = sorted({c.arch for c in configs if c.arch != GATENET and (c.conv_backend != "xla" or c.kernels != "flax")})
    if not asked:
        return None
    return (f"notice: arch {'/'.join(asked)}: GateNet's fast paths (fastconv kernels, oneDNN convolutions) do not "
            "apply; training with Flax's layers and XLA's convolutions")


@functools.lru_cache(maxsize=64)
def _check_baseline_input(arch: str, grid: tuple[int, int], image_size: tuple[int, int]) -> None:
    """ValueError when ``image_size`` is too small for family ``arch`` (shapes only, no initialiser runs)."""
    baselines.param_shapes(baselines.build(arch, Program(grid, image_size, 1, arch=arch)), image_size)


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
    arch: str = GATENET  # gatejax.detectors.baselines.build(arch, program) for any other family
    input_filter: str = NO_FILTER  # gatejax.detectors.input_filters' name, applied before the network
