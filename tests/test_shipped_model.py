"""The shipped model restores from the repository and detects gates on freshly rendered images."""

from pathlib import Path

import numpy as np
import pytest

from gatejax.data import splits
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import driver, inference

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
    from gatejax.detectors.corners import checkpoint as cck
    from gatejax.detectors.corners import driver as cdriver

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


CENTRES = SHIPPED.parent / "corners-centres-synth10k"


def test_shipped_centre_unet_fuses_alone_on_a_fresh_seed(fresh, tmp_path, capsys):
    """The corner UNet with the centre head (5,000 oneDNN steps on data/corners10k-s3), by name:
    small; with ``--residual centres`` corner_table fuses its corner gates and its own centre
    peaks, no GateNet in the loop. On the 60 fresh images the centre head alone is a precise
    detector and the fused one finds more gates than the corners alone (test split of
    synth10k-s0: centres P 0.97 / R 0.76, corners 0.92 / 0.86, fused at 0.45 0.90 / 0.91)."""
    import json

    from experiments import corner_table
    from gatejax.detectors.corners import checkpoint as cck

    size = sum(p.stat().st_size for p in CENTRES.rglob("*") if p.is_file())
    assert size < 1_000_000
    _, config, step, _ = cck.load("corners-centres-synth10k")
    assert step == 5000 and config.centre_head == 1 and config.image_size == (160, 120)
    out = tmp_path / "c.json"
    assert corner_table.main(["--data", str(fresh), "--split", "all", "--two-corners", "--corners",
                              "corners-centres-synth10k", "--residual", "centres", "--gatenet-threshold", "0.45",
                              "--scan-gatenet-thresholds", "0.3,0.45,0.7", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| centres |" in printed and "placed with the centre head's yaw" in printed
    assert "fused at each centre threshold" in printed
    result = json.loads(out.read_text())
    assert result["residual"] == "centres"
    t = {k: v["overall"] for k, v in result["tables"].items()}
    assert t["centres"]["precision"] > 0.85 and t["centres"]["recall"] > 0.5
    assert t["fused"]["recall"] > t["corners"]["recall"] and t["fused"]["tp"] > t["corners"]["tp"]
    assert t["fused"]["precision"] > 0.8 and t["fused"]["recall"] > 0.8
    assert result["tables"]["fused"]["labels"]["single"]["e_c"] < 0.1
    at03, at045, at07 = result["scan"]
    assert at045["tp"] == t["fused"]["tp"] and at045["fp"] == t["fused"]["fp"]
    assert at07["tp"] <= at045["tp"] <= at03["tp"] and at07["fp"] <= at045["fp"] <= at03["fp"]
    # the corners-only UNet has no centre head to fuse
    assert corner_table.main(["--data", str(fresh), "--residual", "centres"]) == 2
    assert "needs a corner UNet with the centre head" in capsys.readouterr().err


def test_corner_route_scores_every_kept_validation(fresh, tmp_path, capsys):
    """benchmarks.corner_route on a run folder holding the shipped centre UNet as its one kept
    validation: the threshold pick, the run's recorded time beside it, JSON and plot; bad input
    is refused in one line."""
    import json
    import shutil

    from benchmarks import corner_route

    run = tmp_path / "run"
    shutil.copytree(CENTRES / "5000", run / "validations" / "5000" / "5000")
    (run / "results.json").write_text(json.dumps({
        "validations": [{"step": 5000, "wall_s": 812.5, "cpu_s": 1200.0}],
        "segments": [{"from_step": 0, "to_step": 5000, "load_start": 1.5, "load_end": 2.25, "steal_share": 0.1}]}))
    out, png = tmp_path / "r.json", tmp_path / "r.png"
    assert corner_route.main(["--run", str(run), "--data", str(fresh), "--split", "all", "--thresholds", "0.45,0.7",
                              "--support", "0,5", "--json", str(out), "--plot", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "| 5000 | 812 | 1200 |" in printed
    assert "steps 0-5000: load 1.50 -> 2.25, CPU steal 10.0 %" in printed
    r = json.loads(out.read_text())
    (p,) = r["points"]
    assert p["step"] == 5000 and p["wall_s"] == 812.5 and r["supports"] == [0, 5]
    assert [(x["support"], x["threshold"]) for x in p["thresholds"]] == [(0, 0.45), (0, 0.7), (5, 0.45), (5, 0.7)]
    assert p["best"]["threshold"] in (0.45, 0.7) and png.stat().st_size > 1000
    # support 5 drops the corner gates the centre head does not see: false ones, mostly
    none, every = p["thresholds"][0], p["thresholds"][2]
    assert none["unsupported"] == 0 and every["unsupported"] > 0 and every["fp"] < none["fp"]
    assert (r["first_met"] is None) == (not p["best"]["met"])
    # the pick: a row that meets the target wins over a better-balanced one that does not
    ok = {"threshold": 0.5, "precision": 0.91, "recall": 0.90, "single": [0.04, 0.2, 0.05]}
    unmet = {"threshold": 0.4, "precision": 0.95, "recall": 0.95, "single": [0.06, 0.2, 0.05]}
    assert corner_route.pick([unmet, ok])["threshold"] == 0.5 and corner_route.pick([unmet])["met"] is False
    assert corner_route.main(["--run", str(run), "--thresholds", "1.5"]) == 2
    assert "--thresholds must be" in capsys.readouterr().err
    for bad in ("2", "0,x"):
        assert corner_route.main(["--run", str(run), "--support", bad]) == 2
        assert "--support" in capsys.readouterr().err
    plain = tmp_path / "plain"
    shutil.copytree(CORNERS / "10000", plain / "10000")
    assert corner_route.main(["--run", str(plain), "--data", str(fresh)]) == 2
    assert "without the centre head" in capsys.readouterr().err


CENTRES_D4 = SHIPPED.parent / "corners-centres-d4-synth10k"
# its model card's figures on these 60 images (python -m experiments.make_dataset --out
# data/fresh60-s123 --samples 60 --seed 123; python -m experiments.evaluate --model
# corners-centres-d4-synth10k --data data/fresh60-s123 --split all)
D4_CARD = {"tp": 77, "fp": 6, "fn": 4, "precision": 0.928, "recall": 0.951, "single": (0.005, 0.054, 0.029)}


def test_shipped_d4_centre_unet_gives_its_cards_figures_on_a_fresh_seed(fresh, tmp_path, capsys):
    """The pick of the shipped detectors (a fourth UNet level, 4,000 steps on data/corners10k-s3),
    by name through experiments.evaluate at its detector.json threshold: its card's counts on the
    60 fresh images within two gates (another machine's floating point may move a peak across
    the threshold), its single-gate errors within 0.01 / 0.03 m / 0.02."""
    import json

    from experiments import evaluate
    from gatejax import detectors
    from gatejax.detectors.corners import checkpoint as cck

    size = sum(p.stat().st_size for p in CENTRES_D4.rglob("*") if p.is_file())
    assert size < 3_000_000
    _, config, step, _ = cck.load("corners-centres-d4-synth10k")
    assert step == 4000 and config.depth == 4 and config.centre_head == 1 and config.image_size == (160, 120)
    assert detectors.settings_of(CENTRES_D4)["threshold"] == 0.5
    out = tmp_path / "e.json"
    assert evaluate.main(["--model", "corners-centres-d4-synth10k", "--data", str(fresh), "--split", "all",
                          "--json", str(out), "--fps-frames", "1"]) == 0
    assert "corners-centres-d4-synth10k" in capsys.readouterr().out
    r = json.loads(out.read_text())
    assert r["threshold"] == 0.5 and r["step"] == 4000
    o, single = r["overall"], r["labels"]["single"]
    for k in ("tp", "fp", "fn"):
        assert abs(o[k] - D4_CARD[k]) <= 2, (k, o[k])
    assert o["precision"] == pytest.approx(D4_CARD["precision"], abs=0.025)
    assert o["recall"] == pytest.approx(D4_CARD["recall"], abs=0.025)
    for got, want, tol in zip((single["e_c"], single["e_d"], single["e_theta"]), D4_CARD["single"], (0.01, 0.03, 0.02)):
        assert got == pytest.approx(want, abs=tol)
