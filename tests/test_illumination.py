"""gatejax.detectors.illumination and experiments.illumination: the gain against numpy, a gained
dataset, the filters' change, and the sweep on the shipped GateNet (gain 1 = experiments.evaluate)."""

import json

import numpy as np
import pytest

from experiments import evaluate
from experiments import illumination as script
from gatejax.data import splits, synthetic
from gatejax.detectors import illumination as I

SHIPPED = "gatenet-3x4-synth40k"


def test_apply_gain_against_numpy():
    rng = np.random.default_rng(0)
    u8 = rng.integers(0, 256, (3, 5, 7, 3), dtype=np.uint8)
    for gain in (0.3, 0.75, 1.0, 1.5, 2.0):
        want = np.clip(np.rint(u8.astype(np.float32) * np.float32(gain)), 0, 255).astype(np.uint8)
        got = np.asarray(I.apply_gain(u8, gain))
        assert got.dtype == np.uint8
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(I.gained(u8, gain), want)
    x = u8.astype(np.float32) / 255
    np.testing.assert_array_equal(np.asarray(I.apply_gain(x, 1.0)), x)
    np.testing.assert_allclose(np.asarray(I.apply_gain(x, 1.7)), np.minimum(x * 1.7, 1.0), atol=1e-7)
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="gain must be"):
            I.apply_gain(x, bad)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("illum") / "d"
    synthetic.generate_dataset(root, samples=12, seed=5, workers=1, progress=False)
    return root


def test_with_gain_changes_only_the_chosen_images(tiny):
    data = splits.load_data(tiny, (160, 120), need_train=False)
    before = data.ds.images.copy()
    idx = np.array([1, 4])
    dark = I.with_gain(data, 0.5, idx)
    np.testing.assert_array_equal(data.ds.images, before)  # the input is not modified
    assert dark.arrays["images"] is dark.ds.images
    np.testing.assert_array_equal(dark.ds.images[idx], I.gained(before[idx], 0.5))
    rest = np.setdiff1d(np.arange(len(before)), idx)
    np.testing.assert_array_equal(dark.ds.images[rest], before[rest])
    np.testing.assert_array_equal(dark.ds.center_px, data.ds.center_px)
    np.testing.assert_array_equal(I.with_gain(data, 1.0).ds.images, before)


def test_filter_change_pencil_barely_moves(tiny):
    """Darkening: the image moves by 1 - gain, the pencil filter (a ratio) by 8-bit rounding only."""
    images = splits.load_data(tiny, (160, 120), need_train=False).ds.images
    assert I.filter_change(images, "none", 0.5) == pytest.approx(0.5, abs=0.01)
    assert I.filter_change(images, "sobel", 0.5) == pytest.approx(0.5, abs=0.05)
    assert I.filter_change(images, "pencil", 0.5) < 0.05
    assert I.filter_change(images, "pencil", 1.0) == 0.0


def test_sweep_at_gain_one_is_evaluate_and_another_gain_differs(tiny, tmp_path, capsys):
    ev_json, il_json = tmp_path / "eval.json", tmp_path / "illum.json"
    assert evaluate.main(["--model", SHIPPED, "--data", str(tiny), "--split", "all", "--json", str(ev_json),
                          "--fps-frames", "5"]) == 0
    capsys.readouterr()
    assert script.main(["--model", SHIPPED, "--data", str(tiny), "--split", "all", "--gains", "1,0.3",
                        "--filters", "none,pencil", "--json", str(il_json), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "single E_c" in out and "precision" in out and "pencil" in out
    ev, il = json.loads(ev_json.read_text()), json.loads(il_json.read_text())
    one, dark = il["gains"]
    assert one["gain"] == 1.0 and dark["gain"] == 0.3 and il["images"] == 12
    assert one["overall"] == ev["overall"] and one["labels"] == ev["labels"]  # exactly
    keys = ("e_c", "e_d", "e_theta", "precision", "recall", "tp", "fp")
    assert any(dark["overall"][k] != one["overall"][k] for k in keys)
    change = il["filter_change"]
    assert change["gains"] == [1.0, 0.3] and change["none"][0] == 0.0 and change["pencil"][1] < change["none"][1]


def test_bad_gains_are_one_line_errors(capsys):
    for bad in ("0,1", "x", "-1"):
        assert script.main(["--model", SHIPPED, "--gains", bad]) == 2
        err = capsys.readouterr().err.strip()
        assert "--gains" in err and len(err.splitlines()) == 1
    assert script.main(["--model", SHIPPED, "--filters", "sepia"]) == 2
    assert "unknown filter(s) sepia" in capsys.readouterr().err
