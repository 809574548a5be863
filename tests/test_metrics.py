"""Eq. 2 and detection metrics against a hand-computed example."""

import math

import numpy as np
import pytest

from gatejax.detectors import metrics


def grid(cells):
    """(R=1, C=3, 5) grid from {col: [conf, x, y, d, yaw]}."""
    g = np.zeros((1, 3, 5))
    for col, values in cells.items():
        g[0, col] = values
    return g


@pytest.fixture()
def example():
    # Sample 0 ("single"): one gate in col 1; predicted with conf 0.9, errors x 0.1, y 0.2,
    # d 0.5, yaw 0.05; col 2 is a false positive (conf 0.8 > 0.7).
    t0 = grid({1: [1, 0.5, 0.5, 3.0, 0.10]})
    p0 = grid({1: [0.9, 0.6, 0.3, 3.5, 0.15], 2: [0.8, 0.4, 0.4, 9.0, 1.0]})
    # Sample 1 ("multiple"): gates in cols 0 and 2; col 0 found (conf 0.75), col 2 missed
    # (conf 0.6) but still scored by Eq. 2 (errors x 0.2, y 0, d 1.0, yaw 0.2 and
    # x 0, y 0.1, d 2.0, yaw 0.1).
    t1 = grid({0: [1, 0.2, 0.8, 2.0, -0.3], 2: [1, 0.5, 0.5, 6.0, 0.4]})
    p1 = grid({0: [0.75, 0.4, 0.8, 3.0, -0.1], 2: [0.6, 0.5, 0.6, 4.0, 0.5]})
    # Sample 2 ("single"): gate in col 0, no detection at all (conf 0.1): an image-level miss.
    t2 = grid({0: [1, 0.5, 0.5, 4.0, 0.0]})
    p2 = grid({0: [0.1, 0.5, 0.5, 4.0, 0.0]})
    # Sample 3 ("multiple"): no gate, nothing predicted.
    t3, p3 = grid({}), grid({})
    pred = np.stack([p0, p1, p2, p3])
    target = np.stack([t0, t1, t2, t3])
    return pred, target, np.array(["single", "multiple", "single", "multiple"])


def test_hand_computed_example(example):
    pred, target, scene = example
    out = metrics.evaluate(pred, target, scene, threshold=0.7)
    overall = out["overall"]
    assert overall["n_samples"] == 4 and overall["n_gates"] == 4
    # Sums over gate cells: E_c 0.3 + (0.2 + 0.1) + 0 + 0 = 0.6 over N = 4 samples.
    assert overall["e_c"] == pytest.approx(0.6 / 4)
    assert overall["e_d"] == pytest.approx((0.5 + 1.0 + 2.0) / 4)
    assert overall["e_theta"] == pytest.approx((0.05 + 0.2 + 0.1) / 4)
    # Cells: TP = s0c1, s1c0; FP = s0c2; FN = s1c2, s2c0.
    assert (overall["tp"], overall["fp"], overall["fn"]) == (2, 1, 2)
    assert overall["precision"] == pytest.approx(2 / 3)
    assert overall["recall"] == pytest.approx(2 / 4)
    # Images with a gate: s0, s1, s2; without any detection: s2.
    assert overall["false_negative_pct"] == pytest.approx(100 / 3)

    single, multiple = out["labels"]["single"], out["labels"]["multiple"]
    assert list(out["labels"]) == ["single", "multiple"]
    assert single["e_c"] == pytest.approx(0.3 / 2) and single["e_d"] == pytest.approx(0.5 / 2)
    assert single["precision"] == pytest.approx(1 / 2) and single["recall"] == pytest.approx(1 / 2)
    assert single["false_negative_pct"] == pytest.approx(50.0)
    assert multiple["e_c"] == pytest.approx(0.3 / 2) and multiple["e_d"] == pytest.approx(3.0 / 2)
    assert multiple["e_theta"] == pytest.approx(0.3 / 2)
    assert multiple["precision"] == pytest.approx(1.0) and multiple["recall"] == pytest.approx(1 / 2)
    assert multiple["false_negative_pct"] == pytest.approx(0.0)


def test_threshold_is_strict_and_moves_precision_recall(example):
    pred, target, scene = example
    low = metrics.evaluate(pred, target, scene, threshold=0.05)["overall"]
    assert (low["tp"], low["fp"], low["fn"]) == (4, 1, 0)
    at = metrics.evaluate(pred, target, scene, threshold=0.75)["overall"]  # 0.75 is not > 0.75
    assert (at["tp"], at["fp"], at["fn"]) == (1, 1, 3)


def test_label_order_follows_table_i_then_sorted_rest():
    labels = ["zeta", "far", "too_close", "", "single", "distant", "partial", "single", "close"]
    assert metrics.label_order(labels) == ["single", "partial", "close", "too_close", "far", "distant", "zeta"]


def test_empty_group_ratios_are_nan_and_shapes_are_checked():
    empty = np.zeros((2, 3, 4, 5))
    out = metrics.evaluate(empty, empty)["overall"]
    assert out["e_c"] == 0.0 and np.isnan(out["precision"]) and np.isnan(out["recall"])
    assert np.isnan(out["false_negative_pct"])
    with pytest.raises(ValueError, match="pred and target"):
        metrics.evaluate(empty, empty[:, :2])


def test_e_theta_wraps_modulo_pi():
    """A gate looks the same from front and back: yaw errors are taken modulo pi."""
    cases = [(1.5, -1.5, math.pi - 3.0), (-1.5, 1.5, math.pi - 3.0), (0.25, 0.1, 0.15),
             (1.0, 1.0 - math.pi, 0.0), (0.3, 0.3 + 2 * math.pi, 0.0), (math.pi / 2 + 0.2, 0.0, math.pi / 2 - 0.2)]
    for pred_yaw, true_yaw, err in cases:
        target = grid({1: [1, 0.5, 0.5, 3.0, true_yaw]})[None]
        pred = grid({1: [0.9, 0.5, 0.5, 3.0, pred_yaw]})[None]
        out = metrics.evaluate(pred, target)["overall"]
        assert out["e_theta"] == pytest.approx(err, abs=1e-12), (pred_yaw, true_yaw)
        assert out["e_c"] == 0.0 and out["e_d"] == 0.0
    # never more than pi/2, whatever the prediction
    rng = np.random.default_rng(0)
    target = np.zeros((50, 1, 3, 5))
    target[:, 0, 1] = [1, 0.5, 0.5, 3.0, 0.0]
    target[:, 0, 1, 4] = rng.uniform(-math.pi / 2, math.pi / 2, 50)
    pred = target.copy()
    pred[..., 4] = rng.uniform(-20, 20, (50, 1, 3))
    e = metrics.per_sample(pred, target)["e_theta"]
    assert e.max() <= math.pi / 2 + 1e-12 and e.min() >= 0.0
    np.testing.assert_allclose(e, [abs(math.remainder(p - t, math.pi)) for p, t in zip(pred[:, 0, 1, 4], target[:, 0, 1, 4])])


def test_non_finite_predictions_in_empty_cells_score_nothing():
    target = grid({1: [1, 0.5, 0.5, 3.0, 0.1]})[None]
    pred = grid({1: [0.9, 0.6, 0.5, 3.5, 0.2], 2: [0.1, np.nan, np.inf, -np.inf, np.nan]})[None]
    out = metrics.evaluate(pred, target)["overall"]
    assert out["e_c"] == pytest.approx(0.1) and out["e_d"] == pytest.approx(0.5) and out["e_theta"] == pytest.approx(0.1)


def _gate_grid(distances, yaws, pred_yaws, pred_d=None, conf=0.9):
    """(N, 1, 1, 5) target/pred pairs: one gate cell per sample, offsets exact."""
    n = len(distances)
    target = np.zeros((n, 1, 1, 5))
    target[:, 0, 0] = np.stack([np.ones(n), np.full(n, 0.5), np.full(n, 0.5), distances, yaws], -1)
    pred = target.copy()
    pred[:, 0, 0, 0] = conf
    pred[:, 0, 0, 4] = pred_yaws
    if pred_d is not None:
        pred[:, 0, 0, 3] = pred_d
    return pred, target


def test_by_distance_bins_slope_and_flips():
    from gatejax.detectors.metrics import by_distance

    yaws = np.array([-0.6, -0.2, 0.2, 0.6, -0.6, -0.2, 0.2, 0.6])
    # near gates (2 m): yaws exact; far gates (10 m): shrunk by half, and one sign flipped
    pred_yaws = np.concatenate([yaws[:4], 0.5 * yaws[4:]])
    pred_yaws[7] = -0.6
    d = np.array([2.0] * 4 + [10.0] * 4)
    pred, target = _gate_grid(d, yaws, pred_yaws, pred_d=d * 1.1)
    out = by_distance(pred, target, bins_m=(0, 5, 20))
    near, far = out["bins"]
    assert near["n"] == 4 and far["n"] == 4 and out["all"]["n"] == 8
    assert near["yaw_slope"] == pytest.approx(1.0) and near["e_theta"] == pytest.approx(0.0)
    assert near["sign_flips"] == 0.0 and far["sign_flips"] == pytest.approx(0.25)
    # far: errors 0.3, 0.1, 0.1, 1.2
    assert far["e_theta"] == pytest.approx((0.3 + 0.1 + 0.1 + 1.2) / 4)
    assert far["yaw_slope"] < 0.5
    assert near["e_d_rel"] == pytest.approx(0.1) and far["e_d"] == pytest.approx(1.0)
    assert near["e_c"] == 0.0 and out["all"]["recall"] == 1.0
    # a cell without a gate never counts; an empty bin says n = 0
    out = by_distance(pred, target, bins_m=(0, 1, 5, 20))
    assert out["bins"][0] == {"from_m": 0.0, "to_m": 1.0, "n": 0}


def test_by_distance_rejects_bad_bins_and_shapes():
    from gatejax.detectors.metrics import by_distance

    pred, target = _gate_grid([2.0], [0.1], [0.1])
    with pytest.raises(ValueError, match="increasing"):
        by_distance(pred, target, bins_m=(5, 1))
    with pytest.raises(ValueError, match="must both be"):
        by_distance(pred[..., :4], target)


def test_cell_errors_summed_over_gate_cells_are_eq2s_per_sample_sums():
    rng = np.random.default_rng(3)
    target = np.zeros((5, 3, 4, 5))
    target[..., 0] = rng.random((5, 3, 4)) < 0.4
    target[..., 1:3] = rng.random((5, 3, 4, 2))
    target[..., 3] = rng.uniform(1, 10, (5, 3, 4))
    target[..., 4] = rng.uniform(-1.5, 1.5, (5, 3, 4))
    pred = target + rng.normal(0, 0.3, target.shape)
    pred[..., 4] += np.pi * rng.integers(-1, 2, (5, 3, 4))  # yaw modulo pi: no error added
    cells = metrics.cell_errors(pred, target)
    gate = target[..., 0] > 0.5
    sums = metrics.per_sample(pred, target)
    for k, name in enumerate(("e_c", "e_d", "e_theta")):
        np.testing.assert_allclose(np.where(gate, cells[..., k], 0).sum((1, 2)), sums[name], rtol=1e-12)
    assert cells[..., 2].max() <= np.pi / 2


def test_worst_ranks_the_distance_errors_with_their_share_and_cells(example):
    pred, target, scene = example
    # per-sample e_d: 0.5 (single), 1.0 + 2.0 (multiple), 0.0 (single, missed but d right), 0 (no gate)
    w = metrics.worst(pred, target, scene, threshold=0.7, n=2)
    assert [s["index"] for s in w["samples"]] == [1, 0]
    assert w["samples"][0]["e_d"] == pytest.approx(3.0) and w["e_d"] == pytest.approx(3.5 / 4)
    assert w["share"] == pytest.approx(1.0) and w["n_samples"] == 4 and w["e_d_median"] == pytest.approx(0.25)
    cells = w["samples"][0]["cells"]
    assert [(c["col"], c["distance_m"], c["predicted_m"], c["detected"]) for c in cells] == [
        (0, 2.0, 3.0, True), (2, 6.0, 4.0, False)]  # col 2: confidence 0.6, under the threshold
    assert cells[1]["confidence"] == pytest.approx(0.6)
    single = metrics.worst(pred, target, scene, threshold=0.7, n=1, label="single")
    assert [s["index"] for s in single["samples"]] == [0] and single["n_samples"] == 2
    assert single["e_d"] == pytest.approx(0.25) and single["share"] == pytest.approx(1.0)
    # the mean is Eq. 2's: the group's e_d in metrics.evaluate
    assert single["e_d"] == pytest.approx(metrics.evaluate(pred, target, scene, 0.7)["labels"]["single"]["e_d"])
    assert metrics.worst(pred, target, scene, n=0)["samples"] == []
    with pytest.raises(ValueError, match="n must be"):
        metrics.worst(pred, target, scene, n=-1)
    with pytest.raises(ValueError, match="scene must have shape"):
        metrics.worst(pred, target, scene[:2])
