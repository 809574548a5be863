"""Optuna searches: the range parser, the median pruner's hook, a search that resumes from its SQLite study."""

import json
import math

import pytest

optuna = pytest.importorskip("optuna")

from experiments import sweep  # noqa: E402
from gatejax import cli  # noqa: E402
from gatejax.detectors.gatenet import checkpoint as ck  # noqa: E402
from gatejax.training import search  # noqa: E402

# a two-layer GateNet (filters 8,8): the search's study, pruning and resume are under test, not the
# network (a smaller train step to compile)
ARGS = ["--quiet", "--epochs", "2", "--patience", "2", "--batch-size", "16", "--image-size", "80x60",
        "--bn-recalibration-batches", "2", "--filters", "8,8", "--search", "optuna", "--lambda-coord", "0.5:50:log",
        "--lambda-ori", "1:10"]


def test_ranges_parse_and_bad_ones_fail_in_one_line(capsys):
    assert search.parse_range("lambda_coord", "0.5:50:log", "float") == search.Range("lambda_coord", 0.5, 50.0, True,
                                                                                     "float")
    assert search.parse_range("epochs", "2:8", "int") == search.Range("epochs", 2, 8, False, "int")
    argv, ranges = search.split_ranges(["--lambda-coord=1:5", "--epochs", "3", "--lambda-ori", "0.1:10:log"],
                                       {"lambda_coord": "float", "lambda_ori": "float", "epochs": "int"})
    assert argv == ["--epochs", "3"] and set(ranges) == {"lambda_coord", "lambda_ori"} and ranges["lambda_ori"].log
    for option, text, kind, message in [
            ("lambda_coord", "0.5", "float", "expected LOW:HIGH"),
            ("lambda_coord", "1:2:lin", "float", "expected LOW:HIGH"),
            ("lambda_coord", "a:b", "float", "must be numbers"),
            ("epochs", "1.5:3", "int", "must be integers"),
            ("lambda_coord", "5:1", "float", "LOW must be below HIGH"),
            ("lambda_coord", "0:1:log", "float", "needs LOW > 0"),
            ("grid", "2:3", "grid", "numeric field")]:
        with pytest.raises(cli.UsageError, match=message) as e:
            search.parse_range(option, text, kind)
        assert f"--{option.replace('_', '-')} {text}" in str(e.value) and "\n" not in str(e.value)
    for argv, message in [(["--search", "optuna", "--lambda-coord", "5:1"], "LOW must be below HIGH"),
                          (["--lambda-coord", "1:5"], "ranges are searched with --search optuna"),
                          (["--search", "optuna"], "needs at least one range"),
                          (["--search", "optuna", "--lambda-coord", "1:5", "--lambda-ori", "1,5"],
                           "a search takes ranges"),
                          (["--search", "optuna", "--lambda-coord", "-1:5"], "--lambda-coord"),
                          (["--family", "corners", "--search", "optuna", "--sigma-px", "1:3"], "applies to GateNet")]:
        assert sweep.main([*argv, "--quiet"]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err, (argv, err)


def test_the_median_pruner_stops_a_trial_worse_than_the_median_at_its_epoch():
    study = optuna.create_study(direction="minimize", pruner=search.pruner())
    for value in (1.0, 1.1, 0.9, 1.2, 1.0):  # the pruner's five start-up trials
        t = study.ask()
        t.report(value, 1)
        study.tell(t, value)
    record = {"epoch_end": True, "epoch": 1, "val": {"e_c": 5.0}}
    bad = study.ask()
    with pytest.raises(search.Pruned):
        search.LocalReporter(bad, "e_c")({}, record)
    good = study.ask()
    search.LocalReporter(good, "e_c")({}, {**record, "val": {"e_c": 0.5}})  # better than the median: goes on
    mid_epoch = {**record, "epoch_end": False, "val": {"e_c": 50.0}}
    search.LocalReporter(good, "e_c")({}, mid_epoch)  # not reported
    assert study.trials[bad.number].intermediate_values == {1: 5.0}
    assert study.trials[good.number].intermediate_values == {1: 0.5}


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from gatejax.data import synthetic

    root = tmp_path_factory.mktemp("searchdata") / "d"
    synthetic.generate_dataset(root, samples=72, seed=3, size=(80, 60), workers=1, progress=False)
    return root


def _study(out):
    return optuna.load_study(study_name=search.STUDY, storage=search.storage_url(out))


def test_a_search_resumes_from_its_study_without_redoing_trials(tiny_data, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "se"
    argv = ["--data", str(tiny_data), "--out", str(out), *ARGS]
    assert sweep.main([*argv, "--trials", "4"]) == 0
    first = {t.number: t for t in _study(out).trials}
    assert sorted(first) == [0, 1, 2, 3] and all(t.state.name == "COMPLETE" for t in first.values())
    for t in first.values():
        assert 0.5 <= t.params["lambda_coord"] <= 50 and 1 <= t.params["lambda_ori"] <= 10
        assert sorted(t.intermediate_values) == [1, 2]  # each epoch's validation reported
        meta = ck.read_meta(out / "runs" / f"trial-{t.number:03d}" / ck.BEST)
        config = ck.config_of(meta)
        assert config.lambdas.coord == pytest.approx(t.params["lambda_coord"])
        best = next(h for h in meta["history"] if h["step"] == meta["best_step"])
        assert t.value == pytest.approx(best["val"]["e_c"]) == pytest.approx(t.intermediate_values[best["epoch"]])
    stamps = {n: (out / "runs" / f"trial-{n:03d}" / "result.json").stat().st_mtime_ns for n in first}

    # the driver killed during trial 4: the study holds it as running, its folder nothing yet
    study = _study(out)
    ranges = sweep.parse_args(argv)[0].ranges
    killed = study.ask({k: r.distribution() for k, r in ranges.items()})
    capsys.readouterr()
    assert sweep.main([*argv, "--trials", "6"]) == 0
    printed = capsys.readouterr().out
    assert f"resuming trial {killed.number}" in printed
    trials = {t.number: t for t in _study(out).trials}
    states = [trials[n].state.name for n in sorted(trials)]
    # five complete trials start the median pruner: the sixth may be stopped after its first epoch
    assert sorted(trials) == [0, 1, 2, 3, 4, 5] and states[:5] == ["COMPLETE"] * 5, states
    assert states[5] in ("COMPLETE", "PRUNED") and len(trials[5].intermediate_values) >= 1, states
    assert trials[4].params == killed.params  # the interrupted trial, with its own parameters
    for n, t in first.items():  # the first four untouched: not retrained, not rescored
        assert trials[n].params == t.params and trials[n].value == t.value
        assert (out / "runs" / f"trial-{n:03d}" / "result.json").stat().st_mtime_ns == stamps[n]
    assert "search: trial 0 " not in printed and "search: trial 5 " in printed
    assert len({json.dumps(t.params, sort_keys=True) for t in trials.values()}) == 6  # no trial drawn twice

    # the report: every trial, the best one by its value, and its configuration
    best = min((t for t in trials.values() if t.value is not None), key=lambda t: t.value)
    md = (out / "search.md").read_text()
    assert f"| {best.number} **best** | complete |" in md and md.count("**best**") == 1
    assert f"Best: trial {best.number}, e_c {best.value:.4g}" in md
    shown = json.loads(md.split("```json\n", 1)[1].split("```", 1)[0])
    assert shown["lambdas"]["coord"] == pytest.approx(best.params["lambda_coord"])
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + states.count("COMPLETE")
    assert rows[0].startswith("name,config,varied,lambda_coord,lambda_ori,seed")
    assert all(math.isfinite(t.value) for t in trials.values() if t.state.name == "COMPLETE")
    # another search in the same folder is refused, naming what differs
    assert sweep.main([*argv[:-1], "1:20", "--trials", "6"]) == 2
    assert "holds another search" in capsys.readouterr().err
