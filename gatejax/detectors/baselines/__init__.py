"""The detector families of the GateNet paper's Table I, each with GateNet's output layer.

    from gatejax.detectors import baselines
    module = baselines.build("darknet-mod", config)          # config: .grid, .image_size
    variables = baselines.init_variables(module, rng, config.image_size)
    pred = baselines.apply_eval(module, variables, images)   # (B, R, C, 5)

:data:`ARCHS` maps a name to its :class:`Arch`: the Flax module and the paper's parameter
count and Jetson TX2 rate. Every module has GateNet's call signature,
``module(images (B, H, W, 3) float in [0, 1], train: bool) -> (B, R, C, 5)`` with channels
``[confidence, x_offset, y_offset, distance_m, yaw_rad]``, GateNet's attributes ``grid`` and
``bn_momentum``, and variables ``{"params", "batch_stats"}`` (BatchNorm batch statistics in
train mode, running ones in eval mode), so one train step, loss, evaluator and ONNX route
serve them all. The first layer takes the channels it is given (an input filter's:
``init_variables(..., channels)``). Layers are named flat (``conv*``, ``bn*``, ``head``) so the
train step's L2 penalty and weight decay apply to them as to GateNet's.

Families (each module's docstring gives its sources, its parameter count at 160x120 against
the paper's, and the choices that are ours):

* ``gatenet`` -- :class:`gatejax.model.GateNet` itself (``filters``/``skip_pools`` from the config);
* ``adrnet-mod`` -- AlexNet's convolutions (:mod:`.adrnet`);
* ``bb-mod`` -- the DroNet / ResNet-8 backbone of "Beauty and the Beast" (:mod:`.dronet`);
* ``morales-mod`` -- MobileNetV2 at width 0.65 (:mod:`.mobilenet`);
* ``darknet-mod`` -- YOLOv3-tiny's Darknet backbone and large-object branch (:mod:`.darknet`).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from gatejax import model
from gatejax.detectors.baselines.adrnet import ADRNetMod
from gatejax.detectors.baselines.darknet import DarknetMod
from gatejax.detectors.baselines.dronet import DroNetMod
from gatejax.detectors.baselines.mobilenet import MobileNetV2Mod

Variables = dict[str, Any]


class Arch(NamedTuple):
    """A family: its Flax module class and Table I's row (parameters, frames/s on a Jetson TX2)."""

    module: type[nn.Module]
    title: str
    paper_params: int
    paper_fps: float


ARCHS: dict[str, Arch] = {
    "gatenet": Arch(model.GateNet, "GateNet", 32_000, 57.0),
    "adrnet-mod": Arch(ADRNetMod, "ADRNet-mod (AlexNet)", 2_500_000, 14.0),
    "bb-mod": Arch(DroNetMod, "BB-mod (DroNet)", 478_000, 22.0),
    "morales-mod": Arch(MobileNetV2Mod, "Morales-mod (MobileNetV2)", 1_100_000, 19.0),
    "darknet-mod": Arch(DarknetMod, "Darknet-mod (YOLOv3-tiny)", 7_800_000, 9.0),
}
PARAM_TOLERANCE = 0.10  # |ours / paper - 1| every family meets at 160x120

__all__ = ["ARCHS", "Arch", "PARAM_TOLERANCE", "build", "init_variables", "param_shapes", "apply_train", "apply_eval",
           "batch_moments", "count_params", "ADRNetMod", "DarknetMod", "DroNetMod", "MobileNetV2Mod"]


def build(arch: str, config: Any) -> nn.Module:
    """The module of family ``arch`` for ``config`` (a ``TrainConfig``, its ``Program``, or any
    object with ``grid``; ``gatenet`` also reads ``filters`` and ``skip_pools`` when present).

    Raises ValueError for an unknown ``arch``.
    """
    if arch not in ARCHS:
        raise ValueError(f"unknown arch {arch!r}; expected one of {', '.join(ARCHS)}")
    grid = tuple(int(v) for v in config.grid)
    if arch == "gatenet":
        return model.GateNet(grid=grid, filters=tuple(getattr(config, "filters", model.FILTERS)),
                             skip_pools=int(getattr(config, "skip_pools", 0)))
    return ARCHS[arch].module(grid=grid)


def init_variables(module: nn.Module, rng: jax.Array, image_size: tuple[int, int], channels: int = 3) -> Variables:
    """Fresh variables ``{"params", "batch_stats"}`` of ``module`` for input ``image_size=(W, H)``
    of ``channels`` channels (3: RGB; an input filter's, ``gatejax.detectors.input_filters.channels``).

    For ``build("gatenet", config)`` they equal ``model.init_variables`` of the same config and key.
    Raises ValueError when the input is too small for the module's strides and poolings.
    """
    w, h = (int(v) for v in image_size)
    param_shapes(module, image_size, channels)  # a clear error before anything compiles
    return _init(module, rng, jnp.zeros((1, h, w, int(channels)), jnp.float32))


@functools.partial(jax.jit, static_argnums=(0,))
def _init(module: nn.Module, rng: jax.Array, dummy: jax.Array) -> Variables:
    # Jitted: eager init would dispatch (and compile) every initializer op separately.
    variables = module.init(rng, dummy, train=False)
    return {"params": variables["params"], "batch_stats": variables["batch_stats"]}


def param_shapes(module: nn.Module, image_size: tuple[int, int], channels: int = 3) -> Variables:
    """The variables' shapes (``jax.ShapeDtypeStruct`` leaves) for ``image_size=(W, H)`` and
    ``channels`` input channels, without running or compiling the initialisers; ValueError when
    the input is too small for the module's strides and poolings."""
    w, h = (int(v) for v in image_size)
    dummy = jax.ShapeDtypeStruct((1, h, w, int(channels)), jnp.float32)
    try:
        shapes = jax.eval_shape(functools.partial(module.init, train=False), jax.random.PRNGKey(0), dummy)
    except (TypeError, ValueError, ZeroDivisionError) as e:
        # strides and poolings that leave no pixel: a negative or empty map, or a head with no fan-in
        raise ValueError(f"input size {w}x{h} is too small for {type(module).__name__} "
                         f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'empty feature map'})") from None
    return {"params": shapes["params"], "batch_stats": shapes["batch_stats"]}


def apply_train(module: nn.Module, variables: Variables, images: jax.Array) -> tuple[jax.Array, Any]:
    """Train mode (batch statistics): ``(B, H, W, 3)`` float [0, 1] -> ``((B, R, C, 5), new batch_stats)``."""
    pred, updates = module.apply(variables, images, train=True, mutable=["batch_stats"])
    return pred, updates["batch_stats"]


def apply_eval(module: nn.Module, variables: Variables, images: jax.Array) -> jax.Array:
    """Inference (running statistics): ``(B, H, W, 3)`` float [0, 1] -> ``(B, R, C, 5)``."""
    return module.apply(variables, images, train=False)


def batch_moments(module: nn.Module, variables: Variables, images: jax.Array) -> Any:
    """The BatchNorm mean and biased variance of one batch, per layer (``model.batch_moments``'s rule)."""
    _, updates = module.clone(bn_momentum=0.0).apply(variables, images, train=True, mutable=["batch_stats"])
    return updates["batch_stats"]


def count_params(variables: Variables) -> dict[str, int]:
    """``{"params": trainable scalars, "batch_stats": BatchNorm statistics}`` of ``variables``
    (arrays or :func:`param_shapes`' shapes)."""
    return {k: model.count_params(variables[k]) for k in ("params", "batch_stats")}
