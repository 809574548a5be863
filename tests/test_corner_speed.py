"""benchmarks.corner_speed and the interleaved rounds it shares with benchmarks.train_speed
(no timing asserted: the table's arithmetic, the rounds' order and skips, bad arguments)."""

import numpy as np
import pytest

from benchmarks import _rounds, corner_speed


def test_rounds_interleave_the_variants_and_keep_what_each_returned(capsys):
    calls = []

    def spawn(name):
        calls.append(name)
        if name == "b":
            return None  # a skipped worker (it printed why)
        return {"wall": [0.2, 0.1, 0.3], "cpu": [0.4, 0.4, 0.4], "round": len(calls)}

    machine, before, after, results = _rounds.run(["a", "b"], 2, spawn, "wall", "cpu")
    assert calls == ["a", "b", "a", "b"]  # round 1: all, round 2: all again
    assert results["b"] == [] and [r["round"] for r in results["a"]] == [1, 3]
    assert len(before) == len(after) == 3 and machine["cores"] >= 1
    printed = capsys.readouterr().out
    assert "round 2 a: step 200 ms (cpu 400 ms)" in printed and "machine:" in printed


def test_summary_is_the_median_over_steps_and_rounds_with_the_ratio_to_xla():
    results = {"xla": [{"wall_s": [0.4, 0.5, 0.3], "cpu_s": [0.6] * 3}, {"wall_s": [0.4], "cpu_s": [0.6]}],
               "onednn": [{"wall_s": [0.2, 0.1, 0.3], "cpu_s": [0.35] * 3}], "missing": []}
    rows = corner_speed.summarise(results, batch=16)
    assert set(rows) == {"xla", "onednn"}
    assert rows["xla"]["step_ms"] == pytest.approx(400.0) and rows["onednn"]["step_ms"] == pytest.approx(200.0)
    assert rows["onednn"]["speedup_vs_xla"] == pytest.approx(2.0) and rows["xla"]["speedup_vs_xla"] == 1.0
    assert rows["onednn"]["img_per_s"] == pytest.approx(80.0)
    assert rows["xla"]["round_medians_ms"] == pytest.approx([400.0, 400.0])


def test_batch_has_the_corner_train_steps_keys_and_shapes():
    b = corner_speed.make_batch(4)
    w, h = corner_speed.IMAGE_SIZE
    assert b["images"].shape == (4, h, w, 3) and b["images"].dtype == np.uint8
    assert b["corners_px"].shape == (4, 3, 4, 2) and b["corner_visible"].shape == (4, 3, 4)
    assert b["mask"].shape == (4, 3) and b["mask"].dtype == bool
    assert b["center_px"].shape == (4, 3, 2) and b["distance_m"].shape == b["yaw_rad"].shape == (4, 3)


def test_the_edge_pad_baseline_computes_the_models_upsampling():
    """``onednn-edge-pad`` times another formulation of the same function, not another function."""
    import jax

    from gatejax.detectors.corners import model as M

    x = jax.random.normal(jax.random.PRNGKey(0), (1, 7, 10, 2))
    for shape in ((15, 20), (14, 20), (13, 19)):
        np.testing.assert_array_equal(np.asarray(corner_speed.edge_pad_upsample(x, shape)),
                                      np.asarray(M._upsample_to(x, shape)))


@pytest.mark.parametrize("argv, message", [(["--only", "xla,cuda"], "unknown variant 'cuda'"),
                                           (["--steps", "0"], "must be >= 1"),
                                           (["--depth", "0"], "must be >= 1"),
                                           (["--only", "onednn-edge"], "unknown variant")])
def test_bad_arguments_are_refused(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        corner_speed.main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err
