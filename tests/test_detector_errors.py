"""benchmarks.detector_errors: every false negative and false positive cell put down to one cause."""

import numpy as np
import pytest

from benchmarks import detector_errors as E
from gatejax.detectors import metrics
from gatejax.detectors.corners import gates as cg

GRID, SIZE = (3, 4), (160, 120)  # cells of 40 x 40 px


def square(xy, half):
    """The corners (4, 2) of a gate of ``2 * half`` px about ``xy``."""
    x, y = xy
    return np.array([[x - half, y - half], [x + half, y - half], [x + half, y + half], [x - half, y + half]])


def labels(xy, d):
    """Target grid of the gates at ``xy (G, 2)``, distances ``d (G,)`` (the encoder's rule: nearest wins)."""
    xy, d = np.asarray(xy, float).reshape(-1, 2), np.asarray(d, float)
    return cg.grid(xy, d, np.zeros(len(d)), np.ones(len(d)), GRID, SIZE)


def dets(xy, d, score=None):
    xy, d = np.asarray(xy, float).reshape(-1, 2), np.asarray(d, float)
    return cg.grid(xy, d, np.zeros(len(d)), np.ones(len(d)) if score is None else np.asarray(score, float),
                   GRID, SIZE, strongest=True)


def run(gates_xy, gates_d, det_xy, det_d, candidates=(), half=10.0, threshold=0.45):
    gates_xy = np.asarray(gates_xy, float).reshape(-1, 2)
    corners = np.stack([square(p, half) for p in gates_xy]) if len(gates_xy) else np.zeros((0, 4, 2))
    target, pred = labels(gates_xy, gates_d), dets(det_xy, det_d)
    recs = E.classify(target, pred, threshold, gates_xy, gates_d, corners, SIZE, candidates)
    m = metrics.per_sample(pred[None], target[None], threshold)
    # the records are exactly the cells the metric counts as false
    assert sum(r["kind"] == "fn" for r in recs) == int(m["fn"][0])
    assert sum(r["kind"] == "fp" for r in recs) == int(m["fp"][0])
    return sorted((r["kind"], r["cause"]) for r in recs), recs


def test_a_detection_across_a_cell_border_is_one_neighbour_pair_with_its_distances():
    causes, recs = run([[39.0, 20.0]], [3.0], [[41.5, 20.0]], [3.1])  # the border x = 40 between
    assert causes == [("fn", "neighbour"), ("fp", "neighbour")]
    fn = next(r for r in recs if r["kind"] == "fn")
    assert fn["border_px"] == pytest.approx(1.0) and fn["error_px"] == pytest.approx(2.5)
    assert fn["det_cell"] == [0, 1] and fn["cell"] == [0, 0] and not fn["outside"]
    # in the same cell it is a true positive: no record
    assert run([[39.0, 20.0]], [3.0], [[38.0, 20.0]], [3.1])[0] == []


def test_duplicates_lost_labels_and_unmatched_detections():
    # a second detection of a gate whose own cell is detected
    assert run([[30.0, 20.0]], [3.0], [[30.0, 20.0], [45.0, 20.0]], [3.0, 3.0], half=20)[0] == [("fp", "duplicate")]
    # two gates in one cell: the label keeps the nearer; the farther one detected across the border
    causes, _ = run([[30.0, 20.0], [38.0, 22.0]], [2.0, 6.0], [[30.0, 20.0], [41.0, 22.0]], [2.0, 6.0])
    assert causes == [("fp", "two_in_cell")]
    # nothing labelled near; near in the image but at three times the distance: still unmatched, flagged
    causes, recs = run([[20.0, 20.0]], [3.0], [[20.0, 20.0], [140.0, 100.0], [45.0, 22.0]], [3.0, 3.0, 9.0], half=30)
    assert causes == [("fp", "unmatched"), ("fp", "unmatched")]
    assert sorted(r["far_off_distance"] for r in recs) == [False, True]


def test_false_negatives_below_the_threshold_suppressed_or_missed():
    below = [{"xy_px": np.array([100.0, 60.0]), "distance_m": 3.0, "score": 0.4, "why": "below"}]
    causes, recs = run([[100.0, 60.0]], [3.0], np.zeros((0, 2)), [], below)
    assert causes == [("fn", "below")] and recs[0]["score"] == pytest.approx(0.4)
    # a candidate at another distance or far away does not count
    off = [{**below[0], "distance_m": 9.0}, {**below[0], "xy_px": np.array([130.0, 60.0])}]
    assert run([[100.0, 60.0]], [3.0], np.zeros((0, 2)), [], off)[0] == [("fn", "missed")]
    sup = [{**below[0], "score": 0.9, "why": "suppressed"}]
    assert run([[100.0, 60.0]], [3.0], np.zeros((0, 2)), [], sup + below)[0] == [("fn", "suppressed")]


def test_a_centre_outside_the_image_is_scored_in_its_border_cell():
    # the label at x = -12 lives in column 0; a detection clamped to the border is in that cell
    assert run([[-12.0, 60.0]], [2.0], [[0.5, 60.0]], [2.0], half=30)[0] == []
    causes, recs = run([[-12.0, 79.0]], [2.0], [[0.5, 81.0]], [2.0], half=30)
    assert causes == [("fn", "neighbour"), ("fp", "neighbour")] and all(r["outside"] for r in recs)


def test_the_oracle_fixes_one_cause_at_a_time():
    counts = {"tp": 90, "fp": 10, "fn": 10}
    table = {"fn/neighbour": {"all": 4}, "fn/below": {"all": 2}, "fp/neighbour": {"all": 4}, "fp/duplicate": {"all": 3}}
    o = E.oracle(counts, table)
    assert o["fn/neighbour"] == pytest.approx({"precision": 94 / 100, "recall": 94 / 100})
    assert o["fn/below"] == pytest.approx({"precision": 92 / 102, "recall": 92 / 100})
    assert o["fp/duplicate"] == pytest.approx({"precision": 90 / 97, "recall": 0.9})


def test_script_help_and_one_line_errors(capsys, tmp_path):
    assert E.main(["--help"]) == 0 and "neighbour" in capsys.readouterr().out
    assert E.main(["--data", str(tmp_path / "none")]) == 2
    assert capsys.readouterr().err.startswith("error: --data")
    assert E.main(["--data", str(tmp_path), "--limit", "0"]) == 2
    assert "error: --limit" in capsys.readouterr().err


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    from gatejax.data import splits, synthetic

    root = tmp_path_factory.mktemp("errors") / "d"
    synthetic.generate_dataset(root, samples=8, seed=321, workers=1, progress=False)
    return splits.load_data(root, (160, 120))


def test_the_fused_pieces_are_the_shipped_detectors_grid(fresh):
    """The diagnosis scores the very grid the detector predicts, and its candidates are what that grid left out."""
    from gatejax import detectors

    det = detectors.load("corners-centres-synth10k")
    images = fresh.ds.images
    # two chunks, 5 and 3 images: the batch bucket of 8, as predict's
    pred, cands, sources, pieces = E.run_fused(det, images, det.threshold, chunk=5)
    np.testing.assert_allclose(pred, det.predict(images), rtol=1e-5, atol=1e-5)
    detected = pred[..., 0] > det.threshold
    assert set(np.unique(sources[detected])) <= {"corners2", "corners3", "corners4", "centres"}
    assert np.all(sources[~detected] == "")
    for cs in cands:
        for c in cs:
            assert c["why"] in ("below", "suppressed", "cell_taken")
            assert (c["score"] <= det.threshold) == (c["why"] == "below")
    # the variants' rebuild without a variant is the fused grid, cell for cell where it detects
    again = np.stack([E.rebuild(*pp, det.grid, det.image_size, det.threshold) for pp in pieces])
    np.testing.assert_array_equal(again[..., 0] > 0.5, detected)
    np.testing.assert_allclose(again[detected], pred[detected], rtol=1e-5, atol=1e-5)
    for name, fn in E.variants(pieces, det.grid, det.image_size, det.threshold).items():
        assert fn(pieces[0]).shape == pred[0].shape, name


def test_gate_cells_recall_inside_and_outside_the_image():
    xy = [np.array([[20.0, 20.0], [-10.0, 60.0]]), np.array([[80.2, 100.0]])]
    d = [np.array([3.0, 2.0]), np.array([4.0])]
    vis = [np.array([[True] * 4, [False, True, True, False]]), np.array([[True] * 4])]
    target = np.stack([labels(x, dd) for x, dd in zip(xy, d)])
    pred = np.stack([dets([[20.0, 20.0]], [3.0]), dets([[80.2, 100.0]], [4.0])])
    c = E.gate_cells(target, pred, 0.45, xy, d, vis, SIZE)
    assert c["inside"]["cells"] == 2 and c["inside"]["recall"] == 1.0
    assert c["outside"] == {"cells": 1, "recall": 0.0, "by_visible_corners": {2: {"cells": 1, "recall": 0.0}}}
    # 80.2 is 0.2 px from the border x = 80; 20 and the clamped 0 are not near one
    assert c["near_border"]["0.5"]["labels"] == pytest.approx(1 / 3)
    assert c["near_border"]["0.5"]["uniform"] == pytest.approx(1 - (1 - 3 / 160) * (1 - 2 / 120))
