"""Bad inputs to train, evaluate and sweep: one line on stderr naming the culprit, exit code 2, no traceback."""

import json
import shutil

import numpy as np
import pytest

from experiments import evaluate, sweep
from experiments import train as train_cli


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    from gatejax.data import synthetic

    root = tmp_path_factory.mktemp("clierr") / "d"
    synthetic.generate_dataset(root, samples=20, seed=5, size=(80, 60), workers=1, progress=False)
    return root


def _copy(small, tmp_path, name="d"):
    dst = tmp_path / name
    shutil.copytree(small, dst, ignore=shutil.ignore_patterns(".cache"))
    return dst


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "error" in lines[0], err
    for needle in needles:
        assert needle in lines[0], (needle, err)
    return lines[0]


def _annotations(root):
    return json.loads((root / "annotations.json").read_text())


def test_missing_dataset_in_train_evaluate_and_sweep(tmp_path, capsys):
    missing = tmp_path / "no-such-data"
    assert train_cli.main(["--data", str(missing), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    _one_line_error(capsys, "no-such-data", "does not exist")
    assert sweep.main(["--data", str(missing), "--out", str(tmp_path / "s"), "--quiet", "--preset", "tiny"]) == 2
    _one_line_error(capsys, "no-such-data")
    assert evaluate.main(["--checkpoint", str(tmp_path / "o"), "--data", str(missing)]) == 2
    _one_line_error(capsys, "does not exist")


def test_unreadable_annotations(small, tmp_path, capsys):
    d = _copy(small, tmp_path)
    (d / "annotations.json").write_text("{broken")
    assert train_cli.main(["--data", str(d), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    _one_line_error(capsys, "annotations.json")


def test_batch_larger_than_the_training_split(small, tmp_path, capsys):
    assert train_cli.main(["--data", str(small), "--out", str(tmp_path / "o"), "--size", "80x60",
                           "--batch-size", "64", "--quiet"]) == 2
    _one_line_error(capsys, "--batch-size 64", "training split")
    assert sweep.main(["--data", str(small), "--out", str(tmp_path / "s"), "--image-size", "80x60",
                       "--batch-size", "64", "--quiet", "--preset", "tiny"]) == 2
    _one_line_error(capsys, "--batch-size 64")


@pytest.mark.parametrize("argv,needle", [
    (["--epochs", "0"], "--epochs must be >= 1"),
    (["--lambda-coord", "-1"], "--lambda-coord must be finite and >= 0"),
    (["--lambda-noobj", "nan"], "--lambda-noobj"),
    (["--grid", "3by4"], "ROWSxCOLS"),
    (["--lr", "abc"], "--learning-rate"),
    (["--flip-prob", "2"], "--flip-prob"),
    (["--lr-schedule", "linear"], "--lr-schedule"),
    (["--max-minutes", "-3"], "--max-minutes"),
])
def test_bad_training_flags(argv, needle, tmp_path, capsys):
    assert train_cli.main(["--out", str(tmp_path / "o"), "--quiet", *argv]) == 2
    _one_line_error(capsys, needle)


def test_malformed_yaml_and_bad_grid_string_in_a_sweep_file(tmp_path, capsys):
    f = tmp_path / "s.yaml"
    f.write_text("vary: {lambda_coord: [1, 2]\n")
    assert sweep.main(["--config", str(f), "--quiet"]) == 2
    _one_line_error(capsys, "s.yaml", "not valid YAML")
    f.write_text("vary: {grid: [3x4, 2-3]}\n")
    assert sweep.main(["--config", str(f), "--quiet"]) == 2
    _one_line_error(capsys, "s.yaml", "grid", "ROWSxCOLS")
    f.write_text("vary: {lambda_coord: [1, -2]}\n")
    assert sweep.main(["--config", str(f), "--quiet"]) == 2
    _one_line_error(capsys, "--lambda-coord")
    assert sweep.main(["--lambda-dist", "1,-5", "--quiet"]) == 2
    _one_line_error(capsys, "--lambda-dist")


def test_a_folder_that_is_not_a_checkpoint(tmp_path, capsys):
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "notes.txt").write_text("hello")
    assert evaluate.main(["--checkpoint", str(tmp_path / "plain")]) == 2
    _one_line_error(capsys, "no checkpoint under", "plain")
    assert evaluate.main(["--checkpoint", str(tmp_path / "absent")]) == 2
    _one_line_error(capsys, "absent", "does not exist")


@pytest.mark.parametrize("damage,needle", [
    ("missing", "missing"),
    ("empty", "unreadable"),
    ("text", "unreadable"),
])
def test_missing_empty_or_non_image_file(small, tmp_path, capsys, damage, needle):
    d = _copy(small, tmp_path)
    name = _annotations(d)["annotations"][3]["image"]
    img = d / "images" / name
    if damage == "missing":
        img.unlink()
    elif damage == "empty":
        img.write_bytes(b"")
    else:
        img.write_text("not a picture")
    assert train_cli.main(["--data", str(d), "--out", str(tmp_path / "o"), "--size", "80x60", "--quiet"]) == 2
    line = _one_line_error(capsys, name)
    assert needle in line or "empty" in line or "not an image" in line


@pytest.mark.parametrize("value", [-2.0, float("inf"), float("nan")])
def test_negative_or_non_finite_distance(small, tmp_path, capsys, value):
    d = _copy(small, tmp_path)
    doc = _annotations(d)
    doc["annotations"][2]["annotations"][0]["distance"] = value
    (d / "annotations.json").write_text(json.dumps(doc))  # json writes NaN / Infinity literals
    assert train_cli.main(["--data", str(d), "--out", str(tmp_path / "o"), "--size", "80x60", "--quiet"]) == 2
    _one_line_error(capsys, "sample 2", "distance")


def test_overlapping_train_and_test_indices(small, tmp_path, capsys):
    d = _copy(small, tmp_path)
    train = np.load(d / "train-indices.npy")
    test = np.load(d / "test-indices.npy")
    np.save(d / "test-indices.npy", np.concatenate([test, train[:2]]))
    assert train_cli.main(["--data", str(d), "--out", str(tmp_path / "o"), "--size", "80x60", "--quiet"]) == 2
    _one_line_error(capsys, "train", "test")


def test_evaluate_never_switches_to_another_dataset(small, tmp_path, capsys):
    d = _copy(small, tmp_path, "moved")
    out = tmp_path / "run"
    assert train_cli.main(["--data", str(d), "--out", str(out), "--size", "80x60", "--batch-size", "4",
                           "--epochs", "1", "--bn-recalibration-batches", "1", "--quiet"]) == 0
    capsys.readouterr()
    shutil.rmtree(d)
    assert evaluate.main(["--checkpoint", str(out), "--fps-frames", "2"]) == 2
    _one_line_error(capsys, str(d), "--data")
