"""benchmarks.time_to_accuracy: the target test and the table/plot of a comparison (no training here;
``python -m benchmarks.time_to_accuracy`` runs the real one)."""

import math

import pytest

from benchmarks import time_to_accuracy as tta


def _val(e_c=0.04, e_d=0.2, e_theta=0.07, precision=0.95, recall=0.92):
    return {"labels": {"single": {"e_c": e_c, "e_d": e_d, "e_theta": e_theta}},
            "precision": precision, "recall": recall}


def test_the_target_needs_every_bound():
    assert tta.target_met(_val())
    for bad in ({"e_c": 0.051}, {"e_d": 0.26}, {"e_theta": 0.081}, {"precision": 0.89}, {"recall": 0.5},
                {"e_c": math.nan}, {"recall": None}):
        assert not tta.target_met(_val(**bad)), bad
    assert not tta.target_met({"precision": 1.0, "recall": 1.0, "labels": {}})  # no single-gate images


@pytest.mark.parametrize("met", [False, True])
def test_table_and_plot_of_a_comparison(tmp_path, met):
    point = {"step": 10, "images": 320, "wall_s": 60.0, "cpu_s": 90.0, "eval_s": 6.0, "train_loss": 20.0,
             "val_loss": 25.0, "single_e_c": 0.2, "single_e_d": 0.5, "single_e_theta": 0.4, "e_c": 0.3,
             "e_d": 0.8, "e_theta": 0.5, "precision": 0.6, "recall": 0.7, "met": met}
    result = {"recipe": "r1", "target_met": met, "stopped": "step limit 10",
              "to_target": {"wall_s": 60.0, "cpu_s": 90.0, "step": 10, "images": 320} if met else None,
              "best": {k: point[k] for k in ("single_e_c", "single_e_d", "single_e_theta", "precision", "recall")},
              "steps": 10, "wall_s": 60.0, "eval_s": 6.0, "load_before": [1.0, 1, 1], "load_after": [1.5, 1, 1],
              "curve": [point, {**point, "step": 20, "train_loss": None}]}
    table = tta._table([result]).splitlines()
    assert table[0].startswith("recipe") and table[1].startswith("r1")
    if met:
        assert "not met" not in table[1] and "1.0 min" in table[1] and "1.5 min" in table[1]  # wall, CPU
    else:
        assert "not met (step limit 10)" in table[1] and "min" not in table[1]
    assert "10 %" in table[1] and "1.00 / 1.50" in table[1]
    pytest.importorskip("matplotlib")
    tta.plot([result], tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000
