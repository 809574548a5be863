"""The oneDNN spike harness of issue 14 (``benchmarks/onednn_spike.py``): it builds, its
correctness mode passes, and it agrees with XLA on small shapes. No timing here.

Skips (with the reason) when the ``onednn`` extra (the SYCL build, opt-in: not what the
default install or CI has) or a C++ compiler is missing; a missing compiler fails instead under
``GATEJAX_REQUIRE_ONEDNN=1`` (``tests/conftest.py``). The build goes to ``.cache/onednn_spike/``
(keyed by source, flags and library), so only the first run compiles (~10 s); afterwards the
module takes a few seconds.
"""

from __future__ import annotations

import pytest

from benchmarks import onednn_spike as spike
from gatejax.cli import UsageError
from tests._checkpoints import assert_clear_error


@pytest.fixture(scope="module")
def harness(onednn_unavailable):
    try:
        spike.find_onednn()
    except UsageError as e:  # the opt-in SYCL extra: a skip even where the default backend is required
        pytest.skip(f"oneDNN spike not buildable: {e}")
    try:
        spike.find_compiler()
    except UsageError as e:
        onednn_unavailable(f"oneDNN spike not buildable: {e}")
    return spike.build(quiet=True)


def test_harness_check_mode_matches_naive_reference(harness):
    out = spike.check(harness)
    assert out["returncode"] == 0, out
    assert out["passed"]
    records = out["records"]
    assert {r["direction"] for r in records} == set(spike.DIRECTIONS)
    assert len(records) == 15  # 5 tiny shapes x 3 directions
    for r in records:
        assert r["max_rel_error"] <= r["tolerance"] <= 1e-5, r
        assert r["weight_format"] and r["weight_format"] != "non-blocked", r
        assert r["impl"], r
    assert out["info"]["onednn"].startswith("3.")
    assert out["nthr"] and out["nthr"] >= 1


def test_harness_pins_its_threads(harness):
    out = spike.run_harness(harness, ["--check"], threads=1)
    assert out["returncode"] == 0 and out["nthr"] == 1 and out["info"]["cpus_allowed"] == 1


def test_onednn_agrees_with_xla_and_float64(harness, tmp_path):
    rows = spike.agreement(harness, shapes=((2, 12, 16, 3, 16), (3, 7, 9, 16, 32)), workdir=tmp_path)
    assert len(rows) == 6
    for r in rows:
        assert r["pass"], r
        assert r["onednn_vs_xla"] <= 1e-5, r


def test_reference64_matches_jax_on_odd_shape():
    # the float64 reference itself, against XLA in float32 (shifts and transposes right)
    import jax

    x, w, dy = spike.random_inputs((2, 5, 3, 4, 6), seed=3)
    ref = spike.reference64(x, w, dy)
    fns = spike.xla_functions()
    for direction in spike.DIRECTIONS:
        got = jax.device_get(fns[direction](x, w, dy))
        scale = abs(ref[direction]).max()
        assert abs(got - ref[direction]).max() <= 1e-5 * scale, direction


def test_cli_errors_are_one_line(capsys):
    assert_clear_error(spike.main(["--shapes", "32x120x160"]), capsys.readouterr().err, "--shapes")
    assert_clear_error(spike.main(["--threads", "0"]), capsys.readouterr().err, "--threads")
    assert_clear_error(spike.main(["--repeats", "0"]), capsys.readouterr().err, "--repeats")
