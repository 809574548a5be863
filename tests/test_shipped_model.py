"""The shipped model restores from the repository and detects gates on freshly rendered images."""

from pathlib import Path

import numpy as np
import pytest

from gatejax import checkpoint as ck
from gatejax import driver, inference
from gatejax.data import splits

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "gatenet-3x4-synth40k"


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    from gatejax.data import synthetic

    root = tmp_path_factory.mktemp("shipped") / "d"
    synthetic.generate_dataset(root, samples=60, seed=123, workers=1, progress=False)
    return root


def test_shipped_checkpoint_is_small_and_complete():
    assert SHIPPED.is_dir(), "the shipped model is missing from checkpoints/"
    size = sum(p.stat().st_size for p in SHIPPED.rglob("*") if p.is_file())
    assert size < 1_000_000
    meta = ck.read_meta(SHIPPED)
    assert meta["format"] == ck.INFERENCE_FORMAT and meta["camera"]["width"] == 160
    model = inference.load(SHIPPED)
    assert model.config.grid == (3, 4) and model.camera_note is None and model.step == 10_500


def test_shipped_model_detects_gates_on_a_fresh_seed(fresh):
    state, config, _ = driver.load_for_eval(SHIPPED)
    data = splits.load_data(fresh, config.image_size)
    result, _, _ = driver.assess(state, data, np.arange(len(data.ds)), 0.7)
    single = result["labels"]["single"]
    # far from chance (an untrained net has recall ~0.1 and E_c > 1): a trained detector
    assert result["overall"]["recall"] > 0.7 and result["overall"]["precision"] > 0.5
    assert single["e_c"] < 0.3 and single["e_d"] < 0.8


CORNERS = SHIPPED.parent / "corners-unet-synth10k"


def test_shipped_corner_detector_finds_corners_on_a_fresh_seed(fresh, tmp_path, monkeypatch):
    """The corner UNet (10,000 steps on data/corners10k-s3), loaded by its name from anywhere:
    small, and on 60 freshly rendered images (another seed) near its test-split figures
    (0.51 px, gates P 0.85 / R 0.89)."""
    from gatejax.corners import checkpoint as cck
    from gatejax.corners import driver as cdriver

    size = sum(p.stat().st_size for p in CORNERS.rglob("*") if p.is_file())
    assert size < 1_000_000
    monkeypatch.chdir(tmp_path)
    variables, config, step, _ = cck.load("corners-unet-synth10k")
    assert step == 10_000 and config.image_size == (160, 120) and config.depth == 3
    data = splits.load_data(fresh, config.image_size)
    assert cdriver.has_corner_labels(data.ds)
    r = cdriver.assess(variables, config, data.ds, np.arange(len(data.ds)))
    assert r["corner_error_mean_px"] < 1.0 and r["corner_recall"] > 0.8 and r["corner_precision"] > 0.8
    assert r["gate_recall"] > 0.7 and r["gate_precision"] > 0.7


def test_corner_table_scores_both_shipped_detectors_on_the_same_cells(fresh, tmp_path, capsys):
    """experiments.corner_table on the 60 fresh images: the corner gates' centres, distances and
    yaws (one-gate PnP) are scored on the cells GateNet is scored on; on single-gate images the
    corners' centre error is several times GateNet's (0.009 vs 0.126 cells on the 3,000-image
    test split of synth10k-s0)."""
    import json

    from experiments import corner_table

    out = tmp_path / "t.json"
    assert corner_table.main(["--data", str(fresh), "--split", "all", "--two-corners", "--json", str(out),
                              "--scan-gatenet-thresholds", "0.7,0.9"]) == 0
    printed = capsys.readouterr().out
    assert "Table I" in printed and "| combined |" in printed and "| fused |" in printed
    assert "placed with GateNet's yaw" in printed
    result = json.loads(out.read_text())
    single = result["same_cells"]["single"]
    assert single["with_corner_gate"] >= 0.8 * single["gate_cells"] > 0
    assert single["corners"][0] < 0.5 * single["gatenet_same"][0]  # E_c
    assert single["corners"][1] < single["gatenet_same"][1] + 0.1  # E_d (m), no worse
    tables = result["tables"]
    assert tables["corners"]["overall"]["precision"] > 0.8
    assert tables["combined"]["overall"]["recall"] >= tables["gatenet"]["overall"]["recall"]
    # fused drops GateNet's duplicates of corner gates: fewer false positives, the same corner gates
    comb, fused = tables["combined"]["overall"], tables["fused"]["overall"]
    assert fused["fp"] < comb["fp"] and fused["tp"] >= 0.95 * comb["tp"]  # few of its gates lost (1 % on val)
    assert fused["precision"] > comb["precision"]
    assert result["three_corner_gates"] > 0 and result["two_corner_gates"] > 0 and result["two_corners"]
    assert result["gatenet_fp_next_to_gate"] >= 0.8 * result["gatenet_fp"] > 0  # its false positives are duplicates
    # the scan rescoring the same predictions: at the run's own threshold it is the fused row;
    # a higher GateNet threshold keeps a subset of GateNet's cells (the corner gates stay)
    at07, at09 = result["scan"]
    assert at07["gatenet_threshold"] == 0.7 and at07["precision"] == fused["precision"] and at07["tp"] == fused["tp"]
    assert at09["tp"] <= at07["tp"] and at09["fp"] <= at07["fp"] and at09["recall"] <= at07["recall"]
    assert "fused at each GateNet threshold" in printed
    assert corner_table.main(["--data", str(fresh), "--gatenet-threshold", "1.5"]) == 2
    assert "--gatenet-threshold must be in (0, 1)" in capsys.readouterr().err
    assert corner_table.main(["--data", str(fresh), "--scan-gatenet-thresholds", "0.7,x"]) == 2
    assert "--scan-gatenet-thresholds takes numbers" in capsys.readouterr().err
