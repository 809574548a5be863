"""experiments.train_corners end to end on a tiny rendered set, the corner checkpoint, and
one-line CLI errors."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import train_corners
from gatejax.data import splits, synthetic
from gatejax.detectors.corners import checkpoint as ck
from gatejax.detectors.corners import driver
from gatejax.detectors.corners import model as M
from gatejax.detectors.corners.train import CornerConfig
from gatejax.detectors.gatenet.checkpoint import CheckpointError
from tests import _fast_compile

SIZE = (64, 48)


@pytest.fixture(scope="module", autouse=True)
def fast_build():
    """The corner programs of this file in the faster-compiling build (tests/_fast_compile.py): its
    tests compare runs and checkpoints of this process only; fresh weights drawn with numpy (no
    init to compile per architecture and input size)."""
    patch = pytest.MonkeyPatch()
    _fast_compile.patch_corners(patch)
    _fast_compile.patch_corner_init_drawn(patch)
    yield
    patch.undo()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("corners") / "tiny-64x48"
    synthetic.generate_dataset(root, samples=24, seed=5, size=SIZE, workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def run(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("corners") / "run"
    rc = train_corners.main(["--data", str(tiny), "--out", str(out), "--steps", "4", "--batch-size", "4", "--image-size", "64x48",
                             "--depth", "2", "--width", "4", "--eval-every", "2", "--eval-images", "4", "--test",
                             "--quiet"])
    return rc, out


def test_rendered_data_has_corner_labels(tiny):
    data = splits.load_data(tiny, SIZE)
    assert driver.has_corner_labels(data.ds)
    assert data.ds.corners_px.shape[2:] == (4, 2)


def test_a_tiny_run_writes_a_loadable_checkpoint_and_its_results(run, tiny):
    rc, out = run
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert [v["step"] for v in res["validations"]] == [2, 4]
    assert res["history"][-1]["step"] == 4 and np.isfinite(res["history"][-1]["loss"])
    assert res["test"]["images"] == len(np.load(tiny / "test-indices.npy"))
    variables, config, step, meta = ck.load(out)
    assert step == 4 and config.depth == 2 and config.width == 4 and config.image_size == SIZE
    assert meta["camera"]["width"] == SIZE[0]
    data = splits.load_data(tiny, SIZE)
    again = driver.assess(variables, config, data.ds, data.test)
    assert again["loss"] == pytest.approx(res["test"]["loss"], rel=1e-5)


def test_checkpoint_round_trip_and_errors(tmp_path):
    config = CornerConfig(depth=1, width=3, image_size=(20, 16))
    v = M.init_variables(jax.random.PRNGKey(1), config.arch, config.image_size)
    ck.save(tmp_path / "c", v, config, 7, {"note": "x"})
    back, cfg, step, meta = ck.load(tmp_path / "c")
    assert cfg == config and step == 7 and meta["note"] == "x"
    for a, b in zip(jax.tree.leaves(v), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(CheckpointError, match="does not exist"):
        ck.load(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="no corner checkpoint"):
        ck.load(tmp_path / "empty")


def _error(capsys, argv):
    rc = train_corners.main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    return err


def test_cli_errors_are_one_line(tiny, tmp_path, capsys):
    base = ["--out", str(tmp_path / "o"), "--steps", "2"]
    assert "does not exist" in _error(capsys, ["--data", str(tmp_path / "nope"), *base])
    assert "does not apply" in _error(capsys, ["--data", str(tiny), *base, "--grid", "2x3"])
    assert "use --steps" in _error(capsys, ["--data", str(tiny), *base, "--epochs", "3"])
    assert "stride" in _error(capsys, ["--data", str(tiny), *base, "--stride", "3"])
    assert "--steps must be >= 1" in _error(capsys, ["--data", str(tiny), "--out", str(tmp_path / "o"), "--steps", "0"])
    assert "larger than the training split" in _error(capsys, ["--data", str(tiny), *base, "--batch-size", "500"])
    bare = tmp_path / "no-corners"
    bare.mkdir()
    doc = json.loads((tiny / "annotations.json").read_text())
    for sample in doc["annotations"]:
        for gate in sample["annotations"]:
            for key in ("corners", "corners_visible", "corners_cam"):
                gate.pop(key, None)
    (bare / "annotations.json").write_text(json.dumps(doc))
    (bare / "images").symlink_to(tiny / "images")
    for name in ("camera.json", "train-indices.npy", "val-indices.npy", "test-indices.npy"):
        (bare / name).symlink_to(tiny / name)
    assert "no corner labels" in _error(capsys, ["--data", str(bare), *base])


def test_associate_puts_detections_in_their_gates_slots():
    from gatejax.detectors.corners.decode import Gates
    from gatejax.mapping.corner_flight import associate

    rng = np.random.default_rng(0)
    true = rng.uniform(0, 150, (2, 3, 4, 2))
    vis = np.ones((2, 3, 4), bool)
    vis[1, 2, 3] = False
    near = true[0, 2] + 0.5  # gate 2, all four corners 0.7 px off
    part = true[1, 0].copy()
    part[1] = (0.0, 0.0)  # gate 0 with one corner missing
    frame0 = Gates(np.stack([near, true[0, 1] + 40.0]), np.ones((2, 4), bool), np.ones(2))  # 2nd: agrees with nothing
    frame1 = Gates(part[None], np.array([[True, False, True, True]]), np.ones(1))
    found = associate([frame0, frame1], true, vis)
    assert (found.detections, found.associated, found.unassociated) == (3, 2, 1)
    np.testing.assert_allclose(found.corners_px[0, 2], near)
    assert found.visible[0, 2].all() and not found.visible[0, :2].any()
    np.testing.assert_array_equal(found.visible[1, 0], [True, False, True, True])
    np.testing.assert_allclose(np.sort(found.errors_px), np.r_[np.zeros(3), np.full(4, np.sqrt(0.5))], atol=1e-9)


def test_localise_refuses_a_detector_of_another_size(tmp_path, capsys):
    from experiments import localise

    config = CornerConfig(depth=1, width=3, image_size=(40, 32))
    ck.save(tmp_path / "c", M.init_variables(jax.random.PRNGKey(1), config.arch, config.image_size), config, 1)
    rc = localise.main(["--corners-checkpoint", str(tmp_path / "c"), "--size", "64x48", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "takes 40x32 images, not --image-size 64x48" in err and len(err.splitlines()) == 1
    rc = localise.main(["--corners-checkpoint", str(tmp_path / "none"), "--out", str(tmp_path / "o")])
    assert rc == 2 and "does not exist" in capsys.readouterr().err


def test_inference_benchmark_times_both_pipelines_on_the_same_frames(tmp_path, capsys):
    """benchmarks.inference: a table of the four pipelines and its JSON (tiny settings; speed
    itself is the benchmark's, not a test's); a detector of another input size is refused."""
    from benchmarks import inference as bench

    config = CornerConfig(depth=1, width=3)  # 160x120, the shipped GateNet's input
    ck.save(tmp_path / "c", M.init_variables(jax.random.PRNGKey(1), config.arch, config.image_size), config, 1)
    assert bench.main(["--corners", str(tmp_path / "c"), "--frames", "2", "--rounds", "1",
                       "--json", str(tmp_path / "b.json")]) == 0
    out = capsys.readouterr().out
    assert "load average" in out and all(f"| {name:<16} |" in out for name in
                                         ("gatenet", "corners", "gatenet network", "corners network"))
    res = json.loads((tmp_path / "b.json").read_text())
    assert set(res["rows"]) == {"gatenet", "corners", "gatenet network", "corners network"}
    assert all(r["wall_ms"] > 0 and r["cpu_ms"] >= 0 for r in res["rows"].values())
    assert res["models"]["gatenet"]["params"] == 31356 and res["models"]["corners"]["step"] == 1
    other = CornerConfig(depth=1, width=3, image_size=(40, 32))
    ck.save(tmp_path / "o", M.init_variables(jax.random.PRNGKey(1), other.arch, other.image_size), other, 1)
    assert bench.main(["--corners", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "input (40, 32) is not GateNet's (160, 120)" in err and len(err.splitlines()) == 1


RESUME_ARGS = ["--steps", "7", "--batch-size", "4", "--image-size", "64x48", "--depth", "2", "--width", "4",
               "--eval-every", "3", "--eval-images", "4", "--checkpoint-every", "2", "--quiet"]


class Interrupted(Exception):
    pass


def _timeless(records):
    """The records without their timings, NaN as None (results.json's JSON)."""
    from gatejax.detectors.gatenet.checkpoint import clean_json

    return [{k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for r in clean_json(records)]


def _leaves(out):
    state, _, meta = ck.restore_training(out / driver.LATEST)
    return int(state.step), jax.tree.leaves((state.params, state.batch_stats, state.opt_state, state.rng)), meta


def test_an_interrupted_run_resumes_to_the_uninterrupted_runs_weights(tiny, tmp_path, capsys):
    """7 steps over 3 epochs (3 steps each), validations at 3 and 7, resume checkpoints every 2:
    interrupted after step 5 (its checkpoint is step 4, mid-epoch 2), the same command again
    continues from step 4 and ends with the uninterrupted run's weights, Adam state, loss
    history and validations, bit for bit."""
    full, part = tmp_path / "full", tmp_path / "part"
    assert train_corners.main(["--data", str(tiny), "--out", str(full), *RESUME_ARGS]) == 0

    args = train_corners.build_parser().parse_args(["--data", str(tiny), "--out", str(part), *RESUME_ARGS])
    config = train_corners.config_from_args(args)
    data = splits.load_data(tiny, config.image_size)
    assert driver.batching.num_batches(len(data.train), 4) == 3

    def stop(step):
        if step == 5:
            raise Interrupted

    with pytest.raises(Interrupted):
        driver.train(config, data, part, 7, 3, 4, checkpoint_every=2, on_step=stop)
    step, _, meta = _leaves(part)
    assert step == 4 and not meta["finished"] and [v["step"] for v in meta["validations"]] == [3]
    assert not (part / "results.json").exists()

    messages = []
    again = driver.train(config, data, part, 7, 3, 4, checkpoint_every=2, log=messages.append)
    assert any("resuming" in m and "step 4 of 7" in m for m in messages), messages
    a_step, a, a_meta = _leaves(part)
    b_step, b, b_meta = _leaves(full)
    assert a_step == b_step == 7 and a_meta["finished"]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    expected = json.loads((full / "results.json").read_text())
    assert _timeless(again["history"]) == _timeless(expected["history"])
    assert [h["step"] for h in again["history"]] == [7]  # LOG_EVERY 10: the window crossed the interruption
    assert _timeless(again["validations"]) == _timeless(expected["validations"])
    # each process that trained the run is a segment: its steps, the load and the CPU steal meanwhile
    assert [(g["from_step"], g["to_step"]) for g in again["segments"]] == [(0, 4), (4, 7)]
    assert [(g["from_step"], g["to_step"]) for g in expected["segments"]] == [(0, 7)]
    assert all(g["load_end"] >= 0 and (g["steal_share"] is None or 0 <= g["steal_share"] <= 1)
               for g in again["segments"])
    va, _, sa, _ = ck.load(part)
    vb, _, sb, _ = ck.load(full)
    assert sa == sb == 7
    for x, y in zip(jax.tree.leaves(va), jax.tree.leaves(vb)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    # a finished run is not retrained; the same command says so and succeeds
    before = (full / "results.json").read_text()
    capsys.readouterr()
    assert train_corners.main(["--data", str(tiny), "--out", str(full), *RESUME_ARGS]) == 0
    assert (full / "results.json").read_text() == before


def test_resume_with_other_arguments_names_what_differs(tiny, tmp_path, capsys):
    out = tmp_path / "r"
    base = ["--data", str(tiny), "--out", str(out)]
    args = [a for a in RESUME_ARGS]
    args[args.index("--steps") + 1] = "2"
    assert train_corners.main([*base, *args]) == 0
    err = _error(capsys, [*base, *args, "--lr", "0.001"])
    assert "other settings" in err and "config.train.learning_rate: 0.01 -> 0.001" in err, err
    longer = [a if a != "2" else "4" for a in args]
    err = _error(capsys, [*base, *longer])
    assert "steps: 2 -> 4" in err and "learning_rate" not in err, err
    err = _error(capsys, [*base, *args, "--depth", "1"])
    assert "config.depth: 2 -> 1" in err, err
    assert train_corners.main([*base, *args, "--lr", "0.001", "--force"]) == 0  # starts over
    assert ck.read_meta(out / driver.LATEST)["config"]["train"]["learning_rate"] == 0.001
    assert _error(capsys, [*base, *args, "--checkpoint-every", "0"]).endswith("--checkpoint-every must be >= 1, got 0")
    old = tmp_path / "old"  # a finished run from before resume existed
    old.mkdir()
    (old / "results.json").write_text("{}")
    assert "without a resume checkpoint" in _error(capsys, ["--data", str(tiny), "--out", str(old), *args])


def test_a_centre_head_run_keeps_every_validation_and_reports_the_centre_cells(tiny, tmp_path):
    """--centre-head 1 --keep-validations: the UNet has the centre head's channels, every
    validation's inference checkpoint stays under OUT/validations/<step> (the last one also at
    OUT/<step>), and the validations report the centre head's cell precision / recall."""
    out = tmp_path / "c"
    assert train_corners.main(["--data", str(tiny), "--out", str(out), "--steps", "4", "--batch-size", "4",
                               "--image-size", "64x48", "--depth", "2", "--width", "4", "--eval-every", "2",
                               "--eval-images", "4", "--centre-head", "1", "--keep-validations", "--quiet"]) == 0
    assert sorted(p.name for p in (out / "validations").iterdir()) == ["2", "4"]
    v2, config, step, _ = ck.load(out / "validations" / "2")
    v4, _, step4, _ = ck.load(out / "validations" / "4")
    assert (step, step4) == (2, 4) and config.centre_head == 1
    last, _, _, _ = ck.load(out)
    k = lambda v: np.asarray(v["params"]["conv_head"]["kernel"])  # noqa: E731
    assert k(v2).shape[-1] == M.CHANNELS + M.CENTRE_CHANNELS
    np.testing.assert_array_equal(k(v4), k(last))
    assert not np.array_equal(k(v2), k(v4))
    res = json.loads((out / "results.json").read_text())
    assert all("centre_recall" in v and "centre_tp" in v for v in res["validations"])
    assert "centre" in res["history"][-1] and "centre_reg" in res["history"][-1]
    driver.clear(out)  # --force's cleaning removes the kept validations too
    assert not (out / "validations").exists()
