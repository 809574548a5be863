"""The shipped ego-motion network (``checkpoints/egomotion-128-w05-eight``) against its model
card (docs/models/egomotion-128-w05-eight.md): on one lap of the freshly rendered evaluation
figure-eight (``evaluate_egomotion --laps 1 --anchors none``, the card's short check) it gives
the card's t_rel and RMSE and beats the constant-motion anchor by the card's margin.
"""

from __future__ import annotations

import json

import pytest

from experiments import evaluate_egomotion

NAME = "egomotion-128-w05-eight"
CARD_T_REL_M, CARD_RMSE_M = 1.232, 0.953  # the card's one-lap figures
CARD_CONSTANT_T_REL_M = 2.928


def test_one_lap_gives_the_cards_figures(tmp_path):
    out = tmp_path / "eval"
    assert evaluate_egomotion.main(["--checkpoint", NAME, "--out", str(out), "--laps", "1", "--anchors", "none",
                                    "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["poses"] == 210
    assert m["t_rel_m"] == pytest.approx(CARD_T_REL_M, abs=0.01)
    assert m["rmse_m"] == pytest.approx(CARD_RMSE_M, abs=0.01)
    assert m["constant"]["t_rel_m"] == pytest.approx(CARD_CONSTANT_T_REL_M, abs=0.01)
    assert m["t_rel_m"] < 0.5 * m["constant"]["t_rel_m"]
