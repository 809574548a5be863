"""A faster-compiling build of the GateNet and corner-UNet programs, for tests that compare only
what they run in their own process: XLA's CPU backend with LLVM's optimisation level 1 instead of
the default 2. The same programs, a shorter compile (here the corner UNet's init took 2.8 s of
CPU against 17 s, GateNet's train step 6.5 s against 9.1 s); in the cases checked the values were
the default build's bit for bit, but that is not promised, so a test under it does not compare with
a run outside it (a subprocess, a shipped model). (tests/_egomotion_compile.py's level 0 with the
classic fusion emitters compiles faster still; under it tests/test_onednn_backend.py's three GateNet
train steps ended with NaN BatchNorm biases on both backends.)"""

from __future__ import annotations

import jax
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
