"""Suite-wide set-up: one persistent XLA compilation cache for the run, removed at its end; the
oneDNN backend's skip-or-fail rule (:func:`onednn_unavailable`, the ``onednn_backend`` fixture).

Many tests build the same programs again (a fresh ``make_train_step`` closure per config, the
experiment scripts in subprocesses, the two pytest-xdist workers); their HLO is identical,
so a cache keyed on it lets each compile once per run (about 12 % of the time of the sweep,
model and train tests). The cache is a fresh temporary folder: every run still compiles
every program once, and nothing is kept between runs. A ``JAX_COMPILATION_CACHE_DIR`` set
by the caller is used as it is (and kept).

The persistent cache keeps every program, however small or quick to compile (both thresholds
are set, also where the caller chose the folder).

Files run slowest first (:data:`SLOWEST_FILES`, then the rest in collection order) and
pytest-xdist hands them out in that order (``--dist loadfile`` without its reordering by
test count, which put the files of few but long tests, the Ray and Optuna sweeps among
them, last): the files handed out last are short ones, so neither worker runs a long file
alone at the end.

A test that needs the oneDNN backend (``gatejax.training.onednn``) skips, with the reason, where it
cannot be built or loaded; with ``GATEJAX_REQUIRE_ONEDNN=1`` in the environment (``.ci/run``)
it fails instead, so a broken compile is a red run, not a row of skips.
"""

import os
import shutil
import tempfile

import pytest

_VAR = "JAX_COMPILATION_CACHE_DIR"
REQUIRE_ONEDNN = "GATEJAX_REQUIRE_ONEDNN"


def onednn_required() -> bool:
    """Whether ``$GATEJAX_REQUIRE_ONEDNN`` is set (to anything but empty, 0, false, no or off)."""
    return os.environ.get(REQUIRE_ONEDNN, "").strip().lower() not in ("", "0", "false", "no", "off")


def onednn_unavailable(reason: str) -> None:
    """Skip the running test because the oneDNN backend (or what it needs) is missing, ``reason``
    saying what; fail it instead where :func:`onednn_required`."""
    if onednn_required():
        pytest.fail(f"{reason} ({REQUIRE_ONEDNN} is set: the backend must build and load here)", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(name="onednn_unavailable", scope="session")
def _onednn_unavailable_fixture():
    """:func:`onednn_unavailable`, for test modules (which do not import this file)."""
    return onednn_unavailable


@pytest.fixture(scope="module")
def onednn_backend() -> str:
    """The oneDNN backend's one-line description (``gatejax.training.onednn.availability``); a test using
    it skips, or fails under ``GATEJAX_REQUIRE_ONEDNN``, where the backend cannot be built or loaded."""
    from gatejax.training import onednn

    ok, reason = onednn.availability()
    if not ok:
        onednn_unavailable(f"oneDNN backend unavailable: {reason}")
    return reason


# the files that take longest on two workers, longest first (``--durations`` of a run): they are
# handed out first; a file not named here runs after them, so a stale list costs balance only
SLOWEST_FILES = (
    "test_onednn_backend.py", "test_egomotion.py", "test_sweep.py", "test_track.py", "test_localise.py",
    "test_calibration.py", "test_export_corners.py", "test_ekf.py", "test_train.py", "test_sweep_ray.py",
    "test_model.py", "test_corners.py", "test_corner_centres.py", "test_corners_script.py", "test_resume_kill.py",
    "test_onednn_fused.py", "test_sweep_optuna.py", "test_pnp.py",
)


def pytest_configure(config):
    # before any test module imports jax; xdist's workers (started later) and the scripts the
    # tests run in subprocesses inherit the environment. -1: no size threshold (0 lets jax pick one)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
    if hasattr(config.option, "loadscopereorder"):  # xdist: keep the order of pytest_collection_modifyitems
        config.option.loadscopereorder = False
    if os.environ.get(_VAR):
        return
    config._gatejax_xla_cache = tempfile.mkdtemp(prefix="gatejax-xla-cache-")
    os.environ[_VAR] = config._gatejax_xla_cache


def pytest_collection_modifyitems(config, items):
    """The files of :data:`SLOWEST_FILES` first, in its order; every file's tests in their own order."""
    rank = {name: i for i, name in enumerate(SLOWEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def pytest_unconfigure(config):
    path = getattr(config, "_gatejax_xla_cache", None)
    if path:
        shutil.rmtree(path, ignore_errors=True)
