"""A faster-compiling build of the GateNet and corner-UNet programs, for tests that compare only
what they run in their own process: XLA's CPU backend with LLVM's optimisation level 1 instead of
XLA's default 3 (``xla_backend_optimization_level``). The same programs, a shorter compile (here the
corner UNet's init took 2.8 s of CPU against 17 s, GateNet's train step 6.5 s against 9.1 s).

Its numbers are not promised to be the default build's, and at least once they are wrong: the
corner UNet of tests/test_corners_fused.py (depth 2 on an odd input size, jax.grad of
model.apply_train) gets a BatchNorm scale gradient of 191.7 at levels 1 and 2 against 344.6 at
level 3 (finite differences: 354.9), so that file does not use it. A test under it compares runs
of this build with each other (a resumed run with an uninterrupted one, a sweep's run with the
same training alone) and with nothing outside it (a subprocess, a shipped model). Where its
reference is another computation of the same training (the oneDNN backend's steps against XLA's,
tests/test_onednn_backend.py; the sweep's strategies against each configuration's train_epoch,
tests/test_sweep.py), that reference was run at level 3 too and the test says what it gave.
(tests/_egomotion_compile.py's level 0 with the classic fusion emitters compiles faster still;
under it tests/test_onednn_backend.py's three GateNet train steps ended with NaN BatchNorm biases
on both backends.)"""

from __future__ import annotations

import jax
import numpy as np
import pytest

OPTIONS = {"xla_backend_optimization_level": 1}
_JITTED: dict = {}


def jit(fn, **kwargs):
    """``jax.jit(fn, **kwargs)`` compiled with :data:`OPTIONS`; one jitted function per ``fn`` and
    arguments in a process, so its compiled programs are kept from one test to the next."""
    key = (fn, tuple(sorted(kwargs.items())))
    if key not in _JITTED:
        _JITTED[key] = jax.jit(fn, compiler_options=OPTIONS, **kwargs)
    return _JITTED[key]


def _original(fn):
    return getattr(fn, "__wrapped__", fn)


def _top_level(fn, **kwargs):
    """``fn`` jitted with :data:`OPTIONS` where it is called from outside a trace; inside one
    (another ``jit``, whose program it joins, or ``eval_shape``: JAX takes compiler options only at
    the top level) by its default ``jax.jit``. One per ``fn`` and arguments in a process, as :func:`jit`."""
    key = ("top-level", _original(fn), tuple(sorted(kwargs.items())))
    if key not in _JITTED:
        fast, plain = jit(_original(fn), **kwargs), jax.jit(_original(fn), **kwargs)

        def call(*args):
            try:
                return fast(*args)
            except ValueError as e:  # staged into a trace (jit, eval_shape): said before anything runs
                if "top-level" not in str(e):
                    raise
                return plain(*args)

        call.__wrapped__ = _original(fn)
        _JITTED[key] = call
    return _JITTED[key]


def patch_corners(patch: pytest.MonkeyPatch) -> None:
    """The corner UNet's init, train step and eval forward (what ``gatejax.detectors.corners.driver``
    and ``train`` call) compiled with :data:`OPTIONS`, until ``patch`` is undone."""
    from gatejax.detectors.corners import driver as CD
    from gatejax.detectors.corners import model as CM
    from gatejax.detectors.corners import train as CT

    patch.setattr(CM, "_init", _top_level(CM._init, static_argnums=(2,)))
    patch.setattr(CT, "train_step", _top_level(CT.train_step, donate_argnums=(0,)))
    patch.setattr(CD, "_apply", _top_level(CM.apply_eval, static_argnums=(2,)))


def patch_gatenet_init(patch: pytest.MonkeyPatch) -> None:
    """GateNet's variable init compiled with :data:`OPTIONS` (the default build compiles it for
    seconds: a random initialiser per layer), until ``patch`` is undone."""
    from gatejax.detectors.gatenet import model as GM

    patch.setattr(GM, "_init", _top_level(GM._init, static_argnums=(2, 3, 4)))


def _draw_like(rng, real_call, small_normal: tuple[str, ...] = ()):
    """The variables ``real_call(rng)`` returns, drawn with numpy from ``rng``'s bits on the tree of
    ``jax.eval_shape(real_call, rng)``: He-normal kernels truncated at two standard deviations
    (Flax's ``he_normal``) or, for a path ending in one of ``small_normal``, normal with std 0.01;
    zero biases, BatchNorm at scale 1, offset 0, mean 0 and variance 1. Inside a trace (``eval_shape``,
    ``jit``), where ``rng`` has no bits, the real init."""
    try:
        key = jax.random.key_data(rng) if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key) else rng
        bits = np.asarray(key)
    except jax.errors.TracerArrayConversionError:
        return real_call(rng)
    shapes = jax.eval_shape(real_call, rng)
    draws = np.random.default_rng([int(v) for v in bits.ravel()])

    def draw(path, leaf):
        name = jax.tree_util.keystr(path, simple=True, separator="/")
        if name.endswith(small_normal):  # normal(1e-2)
            value = draws.standard_normal(leaf.shape) * 1e-2
        elif name.endswith("kernel"):  # variance_scaling(2, fan_in, truncated_normal)
            z = draws.standard_normal(leaf.shape)
            while (out := np.abs(z) > 2.0).any():
                z[out] = draws.standard_normal(int(out.sum()))
            value = z * np.sqrt(2.0 / np.prod(leaf.shape[:-1])) / 0.87962566103423978
        elif name.endswith(("scale", "var")):
            value = np.ones(leaf.shape)
        else:  # conv and head biases, BatchNorm offsets and means
            value = np.zeros(leaf.shape)
        return jax.numpy.asarray(value, leaf.dtype)

    return jax.tree_util.tree_map_with_path(draw, shapes)


def _drawn_gatenet_init(rng, dummy, grid, filters, skip_pools):
    """GateNet's fresh variables drawn with numpy (:func:`_draw_like`: the distributions of its
    init's He-normal kernels, zero biases and fresh BatchNorm)."""
    real = _REAL_INIT["gatenet"]
    return _draw_like(rng, lambda r: real(r, dummy, grid, filters, skip_pools))


_REAL_INIT: dict = {}


def patch_gatenet_init_drawn(patch: pytest.MonkeyPatch) -> None:
    """GateNet's variable init drawn with numpy (:func:`_drawn_gatenet_init`: the real init's
    distributions, nothing to compile), until ``patch`` is undone. For tests whose assertions hold
    for any fresh weights: the values are not the real init's, so a run in another process or a
    recorded figure would not match."""
    from gatejax.detectors.gatenet import model as GM

    _REAL_INIT.setdefault("gatenet", GM._init)
    patch.setattr(GM, "_init", _drawn_gatenet_init)


def _drawn_corner_init(rng, dummy, arch):
    """The corner UNet's fresh variables drawn with numpy (:func:`_draw_like`): He-normal 3x3
    kernels, the 1x1 head's kernel normal with std 0.01, zero biases, fresh BatchNorm
    (gatejax.detectors.corners.model's initialisers)."""
    real = _REAL_INIT["corners"]
    return _draw_like(rng, lambda r: real(r, dummy, arch), small_normal=("conv_head/kernel",))


def patch_corner_init_drawn(patch: pytest.MonkeyPatch) -> None:
    """The corner UNet's variable init drawn with numpy (:func:`_drawn_corner_init`: the real
    init's distributions, nothing to compile; the default build compiles it for many seconds),
    until ``patch`` is undone. For tests whose assertions hold for any fresh weights."""
    from gatejax.detectors.corners import model as CM

    _REAL_INIT.setdefault("corners", CM._init)
    patch.setattr(CM, "_init", _drawn_corner_init)


def _drawn_baseline_init(module, rng, dummy):
    """A Table I baseline's fresh variables drawn with numpy (:func:`_draw_like`): He-normal
    kernels (every kernel of gatejax.detectors.baselines.layers, conv and head), zero biases,
    fresh BatchNorm."""
    real = _REAL_INIT["baselines"]
    return _draw_like(rng, lambda r: real(module, r, dummy))


def patch_baseline_init_drawn(patch: pytest.MonkeyPatch) -> None:
    """The Table I baselines' variable init (``gatejax.detectors.baselines._init``) drawn with
    numpy (:func:`_drawn_baseline_init`: the real init's distributions, nothing to compile; the
    default build compiles BB-mod's for several seconds), until ``patch`` is undone. For tests
    whose assertions hold for any fresh weights."""
    from gatejax.detectors import baselines as B

    _REAL_INIT.setdefault("baselines", B._init)
    patch.setattr(B, "_init", _drawn_baseline_init)
