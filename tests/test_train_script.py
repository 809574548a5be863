"""experiments.train / gatejax.detectors.gatenet.driver: checkpoints (save/restore, errors), resume after SIGKILL, TensorBoard."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import train as train_cli
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import model
from gatejax.detectors.gatenet import train as T

REPO = Path(__file__).resolve().parents[1]
# 40 samples -> 24 train (3 steps of 8 per epoch), 4 val, 12 test. Two conv layers: checkpoints,
# resume and logging are under test, not the network (a smaller train step to compile, here and in
# the files that train this run: tests/test_resume_kill.py, tests/test_evaluate.py)
ARGS = ["--size", "80x60", "--batch-size", "8", "--epochs", "3", "--seed", "3", "--filters", "8,8", "--quiet"]


def tiny_dataset(tmp_path_factory) -> Path:
    """A 40-sample synthetic set at 80x60, rendered once per test session."""
    root = tmp_path_factory.getbasetemp() / "tiny-synthetic-80x60"
    if not (root / "test-indices.npy").exists():
        from gatejax.data import synthetic

        synthetic.generate_dataset(root, samples=40, seed=0, size=(80, 60), workers=1, progress=False)
    return root


def config_for(data, out):
    return train_cli.config_from_args(train_cli.build_parser().parse_args(["--data", str(data), "--out", str(out), *ARGS]))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


def trained_run(tmp_path_factory) -> Path:
    """An uninterrupted 3-epoch run through the command line, trained once per session."""
    data = tiny_dataset(tmp_path_factory)
    out = tmp_path_factory.getbasetemp() / "full-run"
    if not (out / "latest").is_dir():
        assert train_cli.main(["--data", str(data), "--out", str(out), *ARGS]) == 0
    return out


@pytest.fixture(scope="module")
def full_run(data, tmp_path_factory):
    return trained_run(tmp_path_factory)


KILL_SCRIPT = """
import os, signal, sys
from experiments import train as cli
from gatejax import driver
from gatejax.data import splits
args = cli.build_parser().parse_args(sys.argv[1:])
config = cli.config_from_args(args)
def kill(run, step):
    if step == 5:  # epoch 2 of 3 steps each, mid-epoch; latest checkpoint is step 3
        os.kill(os.getpid(), signal.SIGKILL)
data = splits.load_data(args.data, config.image_size)
driver.train([config], data, [args.out], progress=False, on_step=kill)
"""


def test_sigkilled_run_resumes_and_reproduces_the_uninterrupted_run(data, full_run, tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-c", KILL_SCRIPT, "--data", str(data), "--out", str(out), *ARGS],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == -9, proc.stderr[-2000:]
    killed_meta = ck.read_meta(out / "latest")
    assert killed_meta["epoch"] == 1 and not killed_meta["finished"]

    assert train_cli.main(["--data", str(data), "--out", str(out), *ARGS]) == 0  # the same command again
    resumed, full = ck.read_meta(out / "latest"), ck.read_meta(full_run / "latest")
    # What an interrupted run reproduces: everything. The killed epoch is recomputed from its
    # start with the same batch order and augmentation keys, so the per-epoch train and
    # validation losses, the final parameters and the best epoch are bit-identical.
    assert [h.get("train") for h in resumed["history"]] == [h.get("train") for h in full["history"]]
    assert [h["val"] for h in resumed["history"]] == [h["val"] for h in full["history"]]
    assert resumed["best_epoch"] == full["best_epoch"] and resumed["epoch"] == 3
    a, _ = ck.restore_checkpoint(out / "latest")
    b, _ = ck.restore_checkpoint(full_run / "latest")
    assert int(a.step) == int(b.step) == 9
    for x, y in zip(jax.tree_util.tree_leaves((a.params, a.batch_stats, a.opt_state)),
                    jax.tree_util.tree_leaves((b.params, b.batch_stats, b.opt_state))):
        np.testing.assert_array_equal(x, y)

    # TensorBoard dropped the events the killed process wrote after its checkpoint (step 4, 5).
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(out / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    steps = [e.step for e in acc.Scalars("train/loss")]
    assert steps == sorted(set(steps)), steps


def test_finished_run_is_not_retrained_and_a_different_config_is_refused(data, full_run):
    before = ck.read_meta(full_run / "latest")
    assert train_cli.main(["--data", str(data), "--out", str(full_run), *ARGS]) == 0
    assert ck.read_meta(full_run / "latest")["history"] == before["history"]
    assert train_cli.main(["--data", str(data), "--out", str(full_run), *ARGS, "--lambda-coord", "1"]) == 2


def test_tensorboard_events_read_back_with_tensorboards_reader(full_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(full_run / "tb"), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    acc.Reload()
    tags = acc.Tags()
    for name in ("loss", *T.TERMS, "l2", "learning_rate"):
        assert f"train/{name}" in tags["scalars"], name
    for name in ("loss", "e_c", "e_d", "e_theta", "precision", "recall", "false_negative_pct"):
        assert f"val/{name}" in tags["scalars"], name
    assert [e.step for e in acc.Scalars("val/loss")] == [3, 6, 9]
    lr = acc.Scalars("train/learning_rate")
    config = config_for(full_run, full_run)  # the default recipe's rate: no drop within these 3 epochs
    assert config.lr_boundaries[0] > 3
    assert lr[-1].value == pytest.approx(config.learning_rate)
    assert "val/centres" in tags["images"]
    image = acc.Images("val/centres")[-1]
    assert image.height == 60 * 3 and image.width > 80 * 3
    config_text = acc.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
    assert '"lambdas"' in config_text and '"grid"' in config_text


def test_checkpoints_hold_config_camera_and_state(full_run):
    meta = ck.read_meta(full_run)  # a run folder means its best checkpoint
    assert T.TrainConfig.from_dict(meta["config"]) == config_for("x", "y")
    assert meta["camera"] is not None and "fx" in json.dumps(meta["camera"])
    variables, config, step = ck.restore_for_inference(full_run)
    assert config.image_size == (80, 60) and step == 3 * meta["best_epoch"]
    assert json.loads((full_run / "config.json").read_text()) == meta["config"]


def test_save_restore_gives_identical_predictions_and_continues_identically(tmp_path):
    config = T.TrainConfig(image_size=(80, 60), batch_size=8, seed=3, epochs=3)
    from tests.test_train import fake_arrays

    batch = fake_arrays(8, seed=5)
    state = T.create_train_state(jax.random.PRNGKey(0), config, steps_per_epoch=3)
    for _ in range(2):
        state, _ = T.train_step(state, batch, config.lambdas)
    ck.save_checkpoint(tmp_path / "ck", state, {"format": ck.FORMAT, "config": config.to_dict(),
                                                         "steps_per_epoch": 3})
    restored, meta = ck.restore_checkpoint(tmp_path / "ck")
    assert ck.config_of(meta) == config and int(restored.step) == 2 and restored.program == config.program
    images = np.asarray(batch["images"], np.float32) / 255.0
    apply_eval = jax.jit(model.apply_eval, static_argnums=2)
    np.testing.assert_array_equal(apply_eval(restored.variables, images, config.grid),
                                  apply_eval(state.variables, images, config.grid))
    np.testing.assert_array_equal(restored.rng, state.rng)
    _, m1 = T.train_step(restored, batch, config.lambdas)
    _, m2 = T.train_step(state, batch, config.lambdas)
    assert float(m1["loss"]) == float(m2["loss"])


def test_missing_and_corrupted_checkpoints_give_clear_errors(full_run, tmp_path):
    with pytest.raises(ck.CheckpointError, match="does not exist"):
        ck.restore_checkpoint(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ck.CheckpointError, match="no checkpoint under"):
        ck.restore_checkpoint(tmp_path / "empty")

    broken = tmp_path / "broken"
    shutil.copytree(full_run, broken)
    step_dir = next(p for p in (broken / "best").iterdir() if p.name.isdigit())
    for f in (step_dir / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"\x00garbage" * 7)
    with pytest.raises(ck.CheckpointError, match="could not be restored"):
        ck.restore_checkpoint(broken)

    (step_dir / "meta" / "metadata").write_text("{not json")
    with pytest.raises(ck.CheckpointError, match="corrupted"):
        ck.restore_checkpoint(broken)
    (step_dir / "meta" / "metadata").unlink()
    with pytest.raises(ck.CheckpointError, match="no metadata"):
        ck.restore_checkpoint(step_dir)
