"""The ego-motion tests' compile setting, shared by their files: the train step and the network
compiled without LLVM's optimisations and with XLA's classic fusion emitters (the same programs;
a fifth of the compile time on CPU)."""

from __future__ import annotations

import jax
import pytest

from gatejax.egomotion import model as M
from gatejax.egomotion import train as ET

OPTIONS = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}


def fast_compile_patch() -> pytest.MonkeyPatch:
    """A MonkeyPatch holding the fast-compiling ``train_step`` and ``predict``; undo it after use."""
    patch = pytest.MonkeyPatch()
    patch.setattr(ET, "train_step", jax.jit(ET._train_step, donate_argnums=(0,), compiler_options=OPTIONS))
    patch.setattr(ET, "predict", jax.jit(M.apply_eval, static_argnums=(3,), compiler_options=OPTIONS))
    return patch
