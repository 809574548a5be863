"""experiments.evaluate: Table I report, JSON/Markdown outputs, agreement with gatejax.detectors.metrics."""

import json

import jax
import numpy as np
import pytest

from experiments import evaluate as ev
from gatejax.data import audr, batching
from gatejax.detectors import metrics, tables
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import model
from tests.test_train_script import trained_run


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    run = trained_run(tmp_path_factory)
    out = tmp_path_factory.mktemp("eval")
    assert ev.main(["--checkpoint", str(run), "--json", str(out / "r.json"), "--fps-frames", "20"]) == 0
    return run, out


def test_json_matches_metrics_recomputed_from_the_checkpoint(report):
    run, out = report
    result = json.loads((out / "r.json").read_text())
    variables, config, step = ck.restore_for_inference(run)
    ds = audr.read_dataset(result["data"], size=config.image_size)
    test = ds.splits["test"]
    pred = jax.jit(model.apply_eval, static_argnums=2)(variables, ds.images[test] / np.float32(255), config.grid)
    expected = metrics.evaluate(pred, batching.targets(ds, config.grid, test), ds.scene[test], 0.7)
    assert result["step"] == step and result["split"] == "test" and result["threshold"] == 0.7
    assert list(result["labels"]) == list(expected["labels"])
    for group, want in [("overall", expected["overall"]), *((l, expected["labels"][l]) for l in expected["labels"])]:
        got = result["overall"] if group == "overall" else result["labels"][group]
        for key in ("n_samples", "n_gates", "tp", "fp", "fn"):
            assert got[key] == want[key], (group, key)
        for key in ("e_c", "e_d", "e_theta"):
            assert got[key] == pytest.approx(want[key], rel=1e-4, abs=1e-6), (group, key)
    assert result["params"] == model.count_params(variables["params"])
    assert result["fps"]["fps"] > 0 and result["fps"]["input_size"] == [80, 60]


def test_tables_in_table_i_layout(report, capsys):
    _, out = report
    md = (out / "r.md").read_text()
    assert "| method | # | fps | single gate E_c | single gate E_d | single gate E_θ |" in md
    assert "| GateNet (gatejax) |" in md and "Detection (threshold 0.7)" in md
    result = json.loads((out / "r.json").read_text())
    text = tables.format_tables(result, markdown=False)
    first_label = tables.LABEL_TITLES.get(next(iter(result["labels"])))
    assert first_label in text.splitlines()[1] and "E_theta" in text.splitlines()[2]


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    assert ev.main(["--checkpoint", str(tmp_path / "absent")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_worst_lists_the_largest_distance_errors_of_a_label(report, tmp_path, capsys):
    run, out = report
    capsys.readouterr()
    assert ev.main(["--checkpoint", str(run), "--json", str(tmp_path / "w.json"), "--fps-frames", "2",
                    "--worst", "3"]) == 0
    printed = capsys.readouterr().out
    result = json.loads((tmp_path / "w.json").read_text())
    w = result["worst"]
    assert w["label"] == "single" and len(w["samples"]) == 3
    assert w["e_d"] == pytest.approx(result["labels"]["single"]["e_d"], rel=1e-6)  # Eq. 2's mean of the label
    errors = [s["e_d"] for s in w["samples"]]
    assert errors == sorted(errors, reverse=True) and all(s["scene"] == "single" for s in w["samples"])
    assert f"Largest distance errors, single: mean E_d {w['e_d']:.3f} m" in printed
    assert all(f"{s['image']}  E_d {s['e_d']:.2f} m" in printed for s in w["samples"])
    assert ev.main(["--checkpoint", str(run), "--json", str(tmp_path / "x.json"), "--fps-frames", "2",
                    "--worst", "3", "--worst-label", "underwater"]) == 2
    assert "--worst-label underwater: no image" in capsys.readouterr().err
    assert ev.main(["--checkpoint", str(run), "--worst", "-1"]) == 2
    assert "--worst must be >= 0" in capsys.readouterr().err
