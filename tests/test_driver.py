"""gatejax.detectors.gatenet.driver: validation every N steps, early stopping, the flip check, inference checkpoints."""

import json
import shutil

import jax
import numpy as np
import pytest

from gatejax.data import splits
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import driver
from gatejax.detectors.gatenet import train as T
from tests import _fast_compile

QUIET = dict(progress=False, log=lambda s: None)


@pytest.fixture(autouse=True)
def _drawn_gatenet_init(monkeypatch):
    """GateNet's fresh variables drawn with numpy in every test here (tests/_fast_compile.py): the
    init's distributions from the seed's bits, nothing to compile (the init is a program of ~7 s of
    CPU per grid); every comparison here is between runs and checkpoints of this process."""
    _fast_compile.patch_gatenet_init_drawn(monkeypatch)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    from gatejax.data import synthetic

    root = tmp_path_factory.mktemp("driver") / "d"
    synthetic.generate_dataset(root, samples=40, seed=6, size=(80, 60), workers=1, progress=False)
    return root


def _config(**kw):
    return T.TrainConfig(**{"image_size": (80, 60), "batch_size": 8, "epochs": 2, "bn_recalibration_batches": 2, **kw})


def test_validation_every_n_steps_feeds_history_callback_and_best(data_root, tmp_path):
    data = splits.load_data(data_root, (80, 60))
    steps = len(data.train) // 8  # 3 per epoch
    seen = []
    meta, = driver.train([_config(eval_every_steps=2)], data, [tmp_path / "r"],
                         on_validate=lambda i, rec: seen.append((i, rec["step"])), **QUIET)
    # every 2 steps and at each epoch end (steps 3 and 6), once each
    assert [s for _, s in seen] == [2, 3, 4, 6] and {i for i, _ in seen} == {0}
    assert [h["step"] for h in meta["history"]] == [2, 3, 4, 6]
    assert [h["epoch_end"] for h in meta["history"]] == [False, True, False, True]
    for h in meta["history"]:
        assert h["images"] == h["step"] * 8 and h["wall_seconds"] > 0 and h["cpu_seconds"] > 0
        assert np.isfinite(h["train"]["loss"]) and h["train"]["loss"] > 0  # the train loss beside the val loss
    # mid-epoch: the mean of the epoch's steps so far (2 steps); epoch end: the whole epoch's (3)
    assert meta["history"][0]["train"] != meta["history"][1]["train"]
    best = min(meta["history"], key=lambda h: h["val"]["loss"])
    assert meta["best_step"] == best["step"] and steps == 3
    state, _ = ck.restore_checkpoint(tmp_path / "r" / "best")
    assert int(state.step) == best["step"]
    # the best checkpoint reproduces the validation loss recorded for it (same statistics, same data)
    result, _, _ = driver.assess(state, data, data.val, 0.7)
    assert result["loss"]["loss"] == pytest.approx(best["val"]["loss"], rel=1e-6)


def test_early_stopping_counts_validations(data_root, tmp_path):
    data = splits.load_data(data_root, (80, 60))
    # a rate this large makes the validation loss explode: no improvement after the first validation
    meta, = driver.train([_config(epochs=5, patience=2, learning_rate=0.5, eval_every_steps=1)], data,
                         [tmp_path / "r"], **QUIET)
    assert meta["finished"].startswith("early stop")
    assert meta["bad_validations"] == 2
    assert len(meta["history"]) < 15
    latest, lmeta = ck.restore_checkpoint(tmp_path / "r" / "latest")
    assert int(latest.step) == meta["history"][-1]["step"]  # stopped where it stopped, not at the epoch end


def test_flip_is_turned_off_with_a_warning_for_an_off_centre_principal_point(data_root, tmp_path):
    shifted = tmp_path / "shifted"
    shutil.copytree(data_root, shifted, ignore=shutil.ignore_patterns(".cache"))
    cam = json.loads((shifted / "camera.json").read_text())
    cam["cx"] += 1.0  # 1 px off the centre line of the 160-px stored image (0.5 px at 80 px)
    (shifted / "camera.json").write_text(json.dumps(cam))
    data = splits.load_data(shifted, (80, 60))
    logs = []
    meta, = driver.train([_config(epochs=1)], data, [tmp_path / "r"], progress=False, log=logs.append)
    assert any("flip turned off" in line for line in logs)
    assert meta["flip_applied"] is False and meta["config"]["flip_prob"] == 0.5  # the config is kept as asked
    # on the centred camera nothing is said and the flip is applied
    logs = []
    meta, = driver.train([_config(epochs=1)], splits.load_data(data_root, (80, 60)), [tmp_path / "c"],
                         progress=False, log=logs.append)
    assert not any("flip turned off" in line for line in logs) and meta["flip_applied"] is True


def test_dataset_without_a_camera_says_so_and_records_the_default(data_root, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(data_root, bare, ignore=shutil.ignore_patterns(".cache"))
    (bare / "camera.json").unlink()
    logs = []
    meta, = driver.train([_config(epochs=1)], splits.load_data(bare, (80, 60)), [tmp_path / "r"],
                         progress=False, log=logs.append)
    assert any("no camera.json" in line for line in logs)
    assert meta["camera_source"].startswith("authors") and meta["camera"]["width"] == 80


def test_inference_checkpoint_round_trip_and_refuses_resume(data_root, tmp_path):
    data = splits.load_data(data_root, (80, 60))
    meta, = driver.train([_config(epochs=1)], data, [tmp_path / "r"], **QUIET)
    state, config, _ = driver.best_state(tmp_path / "r")
    ck.save_inference(tmp_path / "inf", state.variables, int(state.step),
                      {"config": config.to_dict(), "camera": meta["camera"], "data": meta["data"]})
    variables, config2, step = ck.restore_for_inference(tmp_path / "inf")
    assert config2 == config and step == int(state.step)
    for a, b in zip(jax.tree_util.tree_leaves(variables), jax.tree_util.tree_leaves(state.variables)):
        np.testing.assert_array_equal(a, b)
    size = sum(p.stat().st_size for p in (tmp_path / "inf").rglob("*") if p.is_file())
    assert size < 1_000_000
    with pytest.raises(ck.CheckpointError, match="inference checkpoint"):
        ck.restore_checkpoint(tmp_path / "inf")
    loaded, _, lmeta = driver.load_for_eval(tmp_path / "inf")
    a, _, _ = driver.assess(loaded, data, data.test, 0.7)
    b, _, _ = driver.assess(state, data, data.test, 0.7)
    assert a["overall"] == b["overall"] and lmeta["format"] == ck.INFERENCE_FORMAT


def test_warm_start_keeps_the_backbone_and_a_matching_head(data_root, tmp_path):
    data = splits.load_data(data_root, (80, 60))
    driver.train([_config(epochs=1)], data, [tmp_path / "a"], **QUIET)
    source, _ = ck.restore_checkpoint(tmp_path / "a" / "best")
    logs = []
    quiet = dict(progress=False, log=logs.append)
    compiled = T.train_step._cache_size()
    # same grid: the run starts from the source's variables exactly (checked at step 0 via a 0-rate run)
    meta, = driver.train([_config(epochs=1, init_from=str(tmp_path / "a"), learning_rate=1e-12,
                                  bn_recalibration_batches=0)], data, [tmp_path / "b"], **quiet)
    assert meta["init_from"]["path"] == str(tmp_path / "a") and meta["init_from"]["fresh"] == []
    # the warm-started run reuses the first run's compiled step (restored leaves are committed first)
    assert T.train_step._cache_size() == compiled
    assert any(line.startswith("initialised from") for line in logs)
    b, _ = ck.restore_checkpoint(tmp_path / "b" / "latest")
    for x, y in zip(jax.tree_util.tree_leaves(source.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
    # another grid: backbone and BatchNorm statistics kept, the head fresh (and said so)
    fresh = T.create_train_state(jax.random.PRNGKey(3), _config(grid=(2, 3)), 3)
    state, fresh_paths = T.warm_start(fresh, source.variables)
    assert fresh_paths == ["params/head/bias", "params/head/kernel"] or fresh_paths == ["params/head/kernel", "params/head/bias"]
    np.testing.assert_array_equal(state.params["conv0"]["kernel"], source.params["conv0"]["kernel"])
    np.testing.assert_array_equal(state.batch_stats["bn5"]["mean"], source.batch_stats["bn5"]["mean"])
    np.testing.assert_array_equal(state.params["head"]["kernel"], fresh.params["head"]["kernel"])


def test_warm_start_refuses_another_network_and_a_missing_source(data_root, tmp_path):
    data = splits.load_data(data_root, (80, 60))
    fresh = T.create_train_state(jax.random.PRNGKey(0), _config(), 3)
    bad = jax.tree_util.tree_map(lambda x: x, fresh.variables)
    bad["params"]["conv1"]["kernel"] = np.zeros((3, 3, 16, 8), np.float32)
    with pytest.raises(ValueError, match="conv1/kernel"):
        T.warm_start(fresh, bad)
    with pytest.raises(ck.CheckpointError, match="does not exist"):
        driver.train([_config(init_from=str(tmp_path / "nope"))], data, [tmp_path / "c"], **QUIET)


def test_resolve_finds_a_shipped_model_by_name_from_anywhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    found = ck.resolve("gatenet-3x4-synth40k")
    assert found == ck.SHIPPED_DIR / "gatenet-3x4-synth40k" and found.is_dir()
    assert ck.resolve("checkpoints/gatenet-3x4-synth40k") == found
    (tmp_path / "mine").mkdir()
    assert ck.resolve("mine").resolve() == (tmp_path / "mine").resolve()  # an existing path wins
    with pytest.raises(ck.CheckpointError, match="does not exist"):
        ck.resolve("no-such-model")
    with pytest.raises(ck.CheckpointError, match="does not exist"):
        ck.resolve("/elsewhere/gatenet-3x4-synth40k")  # only a bare name or checkpoints/<name> is looked up
