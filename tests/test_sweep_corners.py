"""experiments.sweep --model corners: runs and modes, the corner metrics over seeds, what
train_corners trains, resume, fields of the other model refused, the spec file's model key."""

import csv
import json
import math

import jax
import numpy as np
import pytest

from experiments import sweep, train_corners
from gatejax.data import splits
from gatejax.detectors.corners import checkpoint as ck
from gatejax.detectors.corners import driver
from gatejax.detectors.corners.sweep import METRIC_KEYS, CornerRun
from tests import _fast_compile
from tests.test_corners_script import SIZE, tiny  # noqa: F401 - the tiny rendered corner set (a fixture)

# the smallest UNet (no pooling; its train step's compile is most of this file's time), 2 steps
NET = ["--steps", "2", "--batch-size", "4", "--image-size", "64x48", "--depth", "0", "--stride", "1", "--width", "4",
       "--eval-images", "4"]


@pytest.fixture(scope="module", autouse=True)
def fast_build():
    """The corner programs of this file in the faster-compiling build (tests/_fast_compile.py): its
    tests compare runs of this process only."""
    patch = pytest.MonkeyPatch()
    _fast_compile.patch_corners(patch)
    _fast_compile.patch_corner_init_drawn(patch)  # fresh weights drawn with numpy: no init to compile
    yield
    patch.undo()


@pytest.fixture(scope="module")
def swept(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("cornersweep") / "sw"
    argv = ["--model", "corners", "--data", str(tiny), "--out", str(out), *NET, "--sigma-px", "2,1.5",
            "--loss-peak", "10", "--seeds", "0,1", "--quiet"]
    assert sweep.main(argv) == 0
    return argv, out


def _error(capsys, argv):
    rc = sweep.main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_a_corner_sweep_reports_the_test_metrics_over_seeds(swept, tiny):
    _, out = swept
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 4  # (sigma 2 = the base, sigma 1.5) x 2 seeds
    assert sorted((r["sigma_px"], r["seed"]) for r in rows) == [("1.5", "0"), ("1.5", "1"), ("2", "0"), ("2", "1")]
    assert {r["steps"] for r in rows} == {"2"} and len({r["params"] for r in rows}) == 1
    data = splits.load_data(tiny, SIZE)
    for r in rows:
        result = json.loads((out / "runs" / r["name"] / "result.json").read_text())
        test = result["overall"]
        assert test["images"] == len(data.test)
        for key in METRIC_KEYS:  # every column, as scored; after 2 steps no gate is predicted, so the
            # errors and precisions are undefined (empty), the recalls 0 of the labelled corners / gates
            assert r[key] == ("" if test[key] is None else str(test[key])), key
        assert test["gates_labelled"] > 0 and test["corners_matched"] == 0
        for key in ("corner_recall", "gate_recall"):
            assert math.isfinite(float(r[key])) and 0 <= float(r[key]) <= 1
    # the scores are what gatejax.detectors.corners.driver.assess says of the run's checkpoint
    r = rows[-1]
    variables, config, step, _ = ck.load(out / "runs" / r["name"])
    again = driver.assess(variables, config, data.ds, data.test)
    assert step == 2 and config.sigma_px == float(r["sigma_px"]) and config.train.seed == int(r["seed"])
    reported = json.loads((out / "runs" / r["name"] / "result.json").read_text())["overall"]
    assert reported["loss"] == pytest.approx(again["loss"], rel=1e-6)
    assert [reported[k] for k in METRIC_KEYS] == [None if math.isnan(again[k]) else again[k] for k in METRIC_KEYS]
    md = (out / "results.md").read_text()
    assert md.startswith("# Corner detector sweep")
    assert "| corner error (px) | median (px) | corner P | corner R | gate P | gate R |" in md
    assert "| sigma_px1.5 | sigma_px |" in md and "2 ± 0" in md  # steps: mean ± std over 2 seeds
    assert "Differences from `sigma_px2`" in md and "Beyond the seed spread:" in md and "Table I" not in md
    assert (out / "plots" / "sigma_px.png").stat().st_size > 1000
    assert json.loads((out / "spec.json").read_text())["model"] == "corners"


def test_a_sweep_run_is_what_train_corners_trains(swept, tiny, tmp_path):
    _, out = swept
    assert train_corners.main(["--data", str(tiny), "--out", str(tmp_path / "tc"), *NET, "--sigma-px", "1.5",
                               "--seed", "1", "--quiet"]) == 0  # both default to the same recipe
    a, ca, _, _ = ck.load(tmp_path / "tc")
    b, cb, _, _ = ck.load(out / "runs" / "sigma_px1.5-s1")
    assert ca == cb
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_rerun_skips_finished_runs_and_other_settings_stop_it(swept, capsys):
    argv, out = swept
    before = list(csv.DictReader(open(out / "results.csv")))
    capsys.readouterr()
    assert sweep.main(argv) == 0
    assert capsys.readouterr().out.count("run already finished") == 4
    assert list(csv.DictReader(open(out / "results.csv"))) == before
    err = _error(capsys, [*argv, "--learning-rate", "0.003"])
    assert "other settings" in err and "learning_rate" in err


def test_modes_and_fields_of_the_other_model(tmp_path, capsys):
    # flags add to the default corner sweep's varied fields (sigma_px, loss_peak); one value fixes one
    _, spec = sweep.parse_args(["--model", "corners", "--mode", "grid", "--depth", "1,2", "--sigma-px", "1,2,3",
                                "--learning-rate", "1e-3,1e-2", "--seeds", "0,1", "--steps", "5", "--loss-peak", "10"])
    runs = sweep.build_runs(spec)
    assert len(runs) == 2 * 3 * 2 * 2 and all(isinstance(r["config"], CornerRun) for r in runs)
    assert {(r["config"].config.depth, r["config"].config.train.learning_rate) for r in runs} == {
        (1, 1e-3), (1, 1e-2), (2, 1e-3), (2, 1e-2)}
    assert {r["config"].steps for r in runs} == {5} and {r["config"].config.train.seed for r in runs} == {0, 1}
    _, spec = sweep.parse_args(["--model", "corners", "--width", "4,8", "--loss-peak", "1,10", "--sigma-px", "2"])
    runs = sweep.build_runs(spec)  # ablation: base, loss_peak 1, width 4; 2 seeds and 200 steps (the default)
    assert [r["name"] for r in runs[::2]] == ["loss_peak10-width8-s0", "loss_peak1-width8-s0", "loss_peak10-width4-s0"]
    assert len(runs) == 3 * 2 and {r["config"].steps for r in runs} == {200}
    # steps has no default: varied, the base takes its first value
    _, spec = sweep.parse_args(["--model", "corners", "--steps", "5,6", "--loss-peak", "10", "--sigma-px", "2"])
    runs = sweep.build_runs(spec)
    assert [(r["name"], r["config"].steps) for r in runs[::2]] == [("steps5-s0", 5), ("steps6-s0", 6)]
    assert "grid is a GateNet field" in _error(capsys, ["--model", "corners", "--grid", "3x4"])
    assert "lambda_coord is a GateNet field" in _error(capsys, ["--model", "corners", "--lambda-coord", "1,5"])
    assert "use steps" in _error(capsys, ["--model", "corners", "--epochs", "3"])
    assert "depth is a corner detector field" in _error(capsys, ["--depth", "2,3"])
    assert "steps is a corner detector field" in _error(capsys, ["--steps", "3"])
    assert "stride must be a power of 2" in _error(capsys, ["--model", "corners", "--stride", "3"])
    assert "--steps must be >= 1" in _error(capsys, ["--model", "corners", "--steps", "0"])
    assert "not a preset of model corners" in _error(capsys, ["--model", "corners", "--preset", "paper"])
    assert "strategy vmap does not apply" in _error(capsys, ["--model", "corners", "--strategy", "vmap"])


def test_the_spec_files_model_key(tmp_path, capsys):
    f = tmp_path / "c.yaml"
    f.write_text("model: corners\nseeds: [0, 1]\nbase: {steps: 3, depth: 2, learning-rate: 0.001}\n"
                 "vary: {sigma_px: [1, 2], width: [4, 8]}\nmode: grid\n")
    _, spec = sweep.parse_args(["--config", str(f)])
    assert spec["model"] == "corners" and spec["recipe"] == "gatejax"  # experiments.train_corners' default too
    assert spec["vary"] == {"sigma_px": [1.0, 2.0], "width": [4, 8]}
    runs = sweep.build_runs(spec)
    assert len(runs) == 2 * 2 * 2
    c = runs[0]["config"]
    assert (c.steps, c.config.depth, c.config.train.learning_rate) == (3, 2, 0.001)
    j = tmp_path / "c.json"  # JSON, the model from the flag
    j.write_text(json.dumps({"base": {"steps": 4}, "vary": {"loss_peak": [1, 10]}}))
    _, spec = sweep.parse_args(["--config", str(j), "--model", "corners", "--seeds", "0"])
    assert [r["config"].config.loss_peak for r in sweep.build_runs(spec)] == [10.0, 1.0]
    f.write_text("model: corners\nvary: {grid: [2x3, 3x4]}\n")
    assert f"{f}: grid is a GateNet field" in _error(capsys, ["--config", str(f)])
    f.write_text("vary: {sigma_px: [1, 2]}\n")  # no model key: GateNet's fields
    assert "sigma_px is a corner detector field" in _error(capsys, ["--config", str(f)])
    f.write_text("model: yolo\n")
    assert "unknown model 'yolo'" in _error(capsys, ["--config", str(f)])


def _result(config, varied, seed, **overall):
    full = dict(zip(METRIC_KEYS, (1.2, 1.0, 0.6, 0.5, 0.7, 0.4)))
    return {"name": f"{config}-s{seed}", "config": config, "varied": varied, "sigma_px": config[-1], "seed": seed,
            "params": 1296, "steps": 100, "train_seconds": 10.0 + seed, "strategy": "sequential",
            "overall": {**full, **overall}, "labels": {}}


def test_the_report_gives_mean_and_std_of_the_corner_metrics_and_what_is_beyond_the_seed_spread(tmp_path):
    from gatejax.detectors.corners.sweep import CORNERS
    from gatejax.sweep_report import write_csv, write_markdown

    results = [_result("sigma_px2", "base", 0, corner_error_mean_px=1.1, gate_recall=0.40),
               _result("sigma_px2", "base", 1, corner_error_mean_px=1.3, gate_recall=0.42),
               _result("sigma_px3", "sigma_px", 0, corner_error_mean_px=1.2, gate_recall=0.60),
               _result("sigma_px3", "sigma_px", 1, corner_error_mean_px=1.4, gate_recall=0.62)]
    spec = {"model": "corners", "recipe": "paper", "mode": "ablation", "seeds": [0, 1], "base": {"steps": 100}}
    info = {"data": "D", "n_train": 1, "n_val": 1, "n_test": 1, "strategy": "sequential", "machine": "M"}
    text = write_markdown(tmp_path / "results.md", results, spec, info, ["sigma_px"])
    assert "| sigma_px2 | base | 1,296 | 100 ± 0 | 10 ± 0 | 1.20 ± 0.10 | 1.00 ± 0.00 |" in text
    # error +0.1 within its spread (0.2); gate recall +0.2 beyond its spread (0.02)
    assert "| sigma_px3 | +0.100 | +0.000 | +0.000 | +0.000 | +0.000 | **+0.200** |" in text
    assert "Beyond the seed spread: sigma_px3 gate R." in text
    write_csv(tmp_path / "results.csv", results, ["sigma_px"], CORNERS)
    header = (tmp_path / "results.csv").read_text().splitlines()[0].split(",")
    assert header == ["name", "config", "varied", "sigma_px", "seed", "params", "steps", "train_seconds", "strategy",
                      *METRIC_KEYS]
