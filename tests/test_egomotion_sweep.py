"""The ego-motion ablation sweep: the paper's grid, the plan, and a tiny sweep end to end
(two configurations, a few steps, 64 px inputs): trained, evaluated on one sequence,
tabled beside the paper's Table 1, and skipped when run again."""

import dataclasses
import json

import pytest

from experiments import sweep_egomotion
from gatejax.data import tum
from gatejax.egomotion import report as R
from gatejax.egomotion import sequences as S
from gatejax.egomotion import sweep as SW
from gatejax.egomotion import train as ET
from tests._egomotion_compile import fast_compile_patch

FRAMES = 30


@pytest.fixture(scope="module", autouse=True)
def fast_compile():
    """The train step and the network compiled without LLVM's optimisations (the same programs)."""
    patch = fast_compile_patch()
    yield
    patch.undo()


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    f = S.TRAIN.flight()
    head = dataclasses.replace(f, time_s=f.time_s[:FRAMES], position_m=f.position_m[:FRAMES],
                               ypr_rad=f.ypr_rad[:FRAMES], gates_true=f.gates_true[:FRAMES])
    seq, rgb = S.render_flight(head, (64, 48))
    return tum.write_sequence(tmp_path_factory.mktemp("sweep") / "tiny", rgb, seq.time_s, seq.position_m,
                              seq.quat_xyzw, {"gates": S.track("eight-train").tolist()})


def test_the_papers_grid_and_plan():
    pairs = SW.canny_grid()
    assert len(pairs) == 15 and set(pairs) == set(R.TABLE1)  # every pair of Table 1, and nothing else
    assert R.TABLE1[(250, 300)] == (R.PAPER["t_rel_m"], R.PAPER["rmse_m"])
    assert min(R.TABLE1.values()) == (2.21, 1.70)  # its best row is the headline
    runs = SW.plan(ET.EgoConfig(input_size=128, width=0.5))
    assert [r.name for r in runs][:3] == ["grey-only", "canny-50-100", "canny-50-150"] and len(runs) == 16
    grey = runs[0].config
    assert not grey.edge_stream and grey.input_size == 128 and grey.width == 0.5
    assert all(r.config.edge_stream and r.config.width == 0.5 for r in runs[1:])
    assert runs[-1].config.canny_low == 250 and runs[-1].config.canny_high == 300
    assert [r.name for r in SW.plan(ET.EgoConfig(), only=["canny-250-300", "grey-only"])] == ["grey-only",
                                                                                              "canny-250-300"]
    with pytest.raises(ValueError, match="no run named canny-1-2"):
        SW.plan(ET.EgoConfig(), only=["canny-1-2"])


def test_tiny_sweep_end_to_end_and_resumed(seq_dir, tmp_path, capsys):
    out = tmp_path / "sweep"
    args = ["--out", str(out), "--data", str(seq_dir), "--eval-data", str(seq_dir), "--input-size", "64",
            "--width", "0.125", "--batch-size", "4", "--steps", "2", "--lows", "50,250", "--highs", "100,300",
            "--only", "canny-50-100,canny-250-300", "--estimate-steps", "1", "--no-progress"]
    assert sweep_egomotion.main(args + ["--print-plan"]) == 0
    printed = capsys.readouterr().out
    assert "plan: 2 runs of 2 steps (2 to do)" in printed and "estimate: 2 runs x (2 steps x" in printed
    assert not (out / "runs").exists()  # the plan trains nothing
    assert sweep_egomotion.main(args) == 0
    printed = capsys.readouterr().out
    doc = json.loads((out / "results.json").read_text())
    rows = {r["run"]: r for r in doc["table"]}
    assert set(rows) == {"canny-50-100", "canny-250-300"}
    assert (rows["canny-50-100"]["paper_t_rel_m"], rows["canny-50-100"]["paper_rmse_m"]) == (2.26, 1.75)
    assert rows["canny-250-300"]["paper_t_rel_m"] == 2.21
    for name, row in rows.items():
        ev = json.loads((out / "runs" / name / SW.EVAL_FILE).read_text())
        assert ev["t_rel_m"] == row["t_rel_m"] and ev["poses"] == FRAMES - (S.STACK - 1)
        assert ev["config"]["canny_low"] == row["lower"] and ev["ms_per_pose"] > 0
    # the two runs saw different edges: different weights, different estimates
    assert rows["canny-50-100"]["t_rel_m"] != rows["canny-250-300"]["t_rel_m"]
    assert "| canny-250-300 | grey + edges | 250 | 300 |" in (out / "results.md").read_text()
    assert "canny-250-300" in printed and "2.210" in printed
    # a rerun trains and evaluates nothing
    assert sweep_egomotion.main(args) == 0
    printed = capsys.readouterr().out
    assert "(0 to do)" in printed and printed.count("done already") == 2 and "estimate:" not in printed
    assert json.loads((out / "results.json").read_text())["table"] == doc["table"]


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    assert sweep_egomotion.main(["--help"]) == 0
    assert "--print-plan" in capsys.readouterr().out
    assert sweep_egomotion.main(["--out", str(tmp_path), "--steps", "0"]) == 2
    assert capsys.readouterr().err.startswith("error: --steps must be >= 1")
    assert sweep_egomotion.main(["--out", str(tmp_path), "--lows", "300", "--highs", "100", "--no-grey-only"]) == 2
    assert "plan is empty" in capsys.readouterr().err
    assert sweep_egomotion.main(["--out", str(tmp_path), "--only", "canny-7-8"]) == 2
    assert "no run named canny-7-8" in capsys.readouterr().err
