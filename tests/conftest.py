"""Suite-wide set-up: one persistent XLA compilation cache for the run, removed at its end.

Many tests build the same programs again (a fresh ``make_train_step`` closure per config, the
experiment scripts in subprocesses, the two pytest-xdist workers); their HLO is identical,
so a cache keyed on it lets each compile once per run (about 12 % of the time of the sweep,
model and train tests). The cache is a fresh temporary folder: every run still compiles
every program once, and nothing is kept between runs. A ``JAX_COMPILATION_CACHE_DIR`` set
by the caller is used as it is (and kept).
"""

import os
import shutil
import tempfile

_VAR = "JAX_COMPILATION_CACHE_DIR"


def pytest_configure(config):
    # before any test module imports jax; xdist's workers (started later) and the scripts the
    # tests run in subprocesses inherit the environment
    if os.environ.get(_VAR):
        return
    config._gatejax_xla_cache = tempfile.mkdtemp(prefix="gatejax-xla-cache-")
    os.environ[_VAR] = config._gatejax_xla_cache
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"


def pytest_unconfigure(config):
    path = getattr(config, "_gatejax_xla_cache", None)
    if path:
        shutil.rmtree(path, ignore_errors=True)
