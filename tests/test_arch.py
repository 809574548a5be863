"""TrainConfig.arch: a Table I baseline trained by GateNet's driver, stored, loaded, scored
and swept; GateNet's own path as it was before the field.

The data is a 24-sample set of random images and labels written at 64x48 (nothing rendered);
BB-mod (DroNet) is the family small enough to train here in seconds.
"""

from __future__ import annotations

import functools
import json

import jax
import numpy as np
import pytest

from gatejax import cli
from gatejax.data import audr, splits
from gatejax.detectors import baselines
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import driver
from gatejax.detectors.gatenet import train as T
from tests import _fast_compile

SIZE = (64, 48)
ARCH = "bb-mod"


def fake_batch(n: int, seed: int = 0, gates: int = 2) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    w, h = SIZE
    return {"images": rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8),
            "center_px": np.stack([rng.uniform(2, w - 3, (n, gates)), rng.uniform(2, h - 3, (n, gates))],
                                  -1).astype(np.float32),
            "distance_m": rng.uniform(1.0, 8.0, (n, gates)).astype(np.float32),
            "yaw_rad": rng.uniform(-1.0, 1.0, (n, gates)).astype(np.float32),
            "mask": np.arange(gates)[None, :] < rng.integers(1, gates + 1, (n, 1))}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """24 random samples: 16 train, 2 val, 6 test, scene labels single / multiple."""
    root = tmp_path_factory.mktemp("arch") / "d"
    b = fake_batch(24, seed=1)
    samples = []
    for i in range(24):
        gates = [audr.gate_record(c, d, y, (c[0] - 3, c[1] - 3, c[0] + 3, c[1] + 3))
                 for c, d, y, m in zip(b["center_px"][i], b["distance_m"][i], b["yaw_rad"][i], b["mask"][i]) if m]
        samples.append({"image": f"{i:03d}.png", "annotations": gates, "scene": "single" if len(gates) == 1 else "multiple"})
    idx = np.arange(24)
    audr.write_dataset(root, list(b["images"]), samples, {"train": idx[:16], "val": idx[16:18], "test": idx[18:]})
    return root


def baseline_config(**kw) -> T.TrainConfig:
    # the default recipe's fast paths asked for: a baseline trains with XLA's convolutions all the same
    return T.TrainConfig(**{"arch": ARCH, "image_size": SIZE, "batch_size": 4, "epochs": 1, "learning_rate": 3e-3,
                            "bn_recalibration_batches": 1, "kernels": "fastconv", "conv_backend": "auto", **kw})


def test_arch_is_validated_and_only_a_baseline_writes_it():
    with pytest.raises(ValueError, match="arch must be one of gatenet, adrnet-mod, bb-mod, morales-mod, darknet-mod"):
        T.TrainConfig(arch="resnet")
    with pytest.raises(cli.UsageError, match="--arch must be one of"):
        cli.make_config(arch="resnet")
    with pytest.raises(ValueError, match="conv_backend onednn is GateNet's"):
        T.TrainConfig(arch=ARCH, conv_backend="onednn")
    with pytest.raises(ValueError, match="filters and skip_pools are GateNet's"):
        T.TrainConfig(arch=ARCH, skip_pools=1)
    with pytest.raises(ValueError, match="too small for ADRNetMod"):
        T.TrainConfig(arch="adrnet-mod", image_size=SIZE)
    assert "arch" not in T.TrainConfig().to_dict()  # GateNet's dict (and checkpoints) as before the field
    assert T.TrainConfig.from_dict(T.TrainConfig().to_dict()).arch == "gatenet"
    c = baseline_config()
    assert c.to_dict()["arch"] == ARCH and T.TrainConfig.from_dict(c.to_dict()) == c
    p = c.program  # "auto" and fastconv resolved without asking for oneDNN
    assert (p.arch, p.kernels, p.conv_backend) == (ARCH, "flax", "xla") and "arch" in T.STATIC_FIELDS
    g = T.TrainConfig(conv_backend="xla", kernels="fastconv").program
    assert (g.arch, g.kernels, g.conv_backend) == ("gatenet", "fastconv", "xla")
    from gatejax.detectors.gatenet.config import fast_path_notice

    assert fast_path_notice([T.TrainConfig(), baseline_config(kernels="flax", conv_backend="xla")]) is None
    assert "arch bb-mod" in fast_path_notice([baseline_config()])


# Losses and a weight checksum of two GateNet steps (a two-block GateNet: the same code path as the
# paper's six blocks, a fraction of the compile), as the code gave them before TrainConfig had an
# arch field (recorded with the previous commit's gatejax on these batches and this config).
GATENET_BEFORE = {"loss": (261.832763671875, 197.5137939453125), "head_sum": 27.37016483242678}


def test_gatenet_steps_are_the_ones_before_the_arch_field():
    config = T.TrainConfig(image_size=SIZE, batch_size=4, conv_backend="xla", filters=(4, 4))
    state = T.create_train_state(jax.random.PRNGKey(0), config, 10)
    losses = []
    for k in range(2):
        state, m = T.train_step(state, fake_batch(4, seed=10 + k))
        losses.append(float(m["loss"]))
    np.testing.assert_allclose(losses, GATENET_BEFORE["loss"], rtol=1e-6)
    head = float(np.sum(np.asarray(state.params["head"]["kernel"], np.float64)))
    np.testing.assert_allclose(head, GATENET_BEFORE["head_sum"], rtol=1e-6)


def test_a_baseline_trains_through_the_driver_and_loads_and_scores(data_root, tmp_path, capsys, monkeypatch):
    from gatejax import detectors
    from gatejax.detectors.scoring import score

    # fresh BB-mod variables drawn with numpy (the real init's distributions): every check below
    # compares this run with itself (checkpoint, loader, scores), none with the real init's values
    _fast_compile.patch_baseline_init_drawn(monkeypatch)
    data = splits.load_data(data_root, SIZE)
    out, logs = tmp_path / "bb-mod-random", []
    meta, = driver.train([baseline_config(eval_every_steps=2)], data, [out], progress=False, log=logs.append)
    assert sum("arch bb-mod" in line and "XLA" in line for line in logs) == 1  # one line says the fast paths do not apply
    assert not any("oneDNN is unavailable" in line for line in logs)
    assert meta["config"]["arch"] == ARCH and meta["conv_backend"] == "xla" and meta["epoch"] == 1
    assert json.loads((out / "config.json").read_text())["arch"] == ARCH
    train_losses = [h["train"]["loss"] for h in meta["history"]]  # steps 1-2, then 3-4
    assert len(train_losses) == 2 and all(np.isfinite(train_losses)) and train_losses[0] != train_losses[1]

    # orbax round trip: the restored state is the family's, the program names it
    state, saved = ck.restore_checkpoint(out / ck.LATEST)
    assert state.program.arch == ARCH and int(state.step) == 4 and saved["config"]["arch"] == ARCH
    module = baselines.build(ARCH, state.program)
    want = jax.tree_util.tree_map(np.shape, baselines.param_shapes(module, SIZE)["params"])
    assert jax.tree_util.tree_map(np.shape, state.params) == want

    # a tiny overfit: the same batch four times, the loss falls
    fixed = T.select(data.arrays, data.train[:4])
    st = T.committed(T.create_train_state(jax.random.PRNGKey(0), baseline_config(flip_prob=0.0), 4))
    losses = []
    for _ in range(4):
        st, m = T.train_step(st, fixed)
        losses.append(float(m["loss"]))
    assert losses[-1] < losses[0]

    # the detector loader: family, parameters, predictions equal the module's own eval pass
    det = detectors.load(out)
    assert det.family == ARCH and "BB-mod" in det.describe()
    assert det.params == baselines.count_params(baselines.param_shapes(module, SIZE))["params"]
    images = data.ds.images[data.test]
    expect = jax.jit(functools.partial(module.apply, train=False))(det.variables, images.astype(np.float32) / 255.0)
    np.testing.assert_allclose(det.predict(images), np.asarray(expect), atol=1e-5)
    scored = score(det, data, "test")
    assert scored.result["overall"]["n_samples"] == 6 and set(scored.result["labels"]) <= {"single", "multiple"}
    assert np.isfinite(scored.result["overall"]["e_c"])

    # GateNet-only loaders refuse it in one line
    from gatejax.detectors.gatenet import inference

    with pytest.raises(ck.CheckpointError, match="is a bb-mod model, not GateNet"):
        inference.load(out)

    # export_onnx reads the family from the checkpoint and takes GateNet's route without folding
    # (the families' ONNX parity is tests/test_baselines.py's)
    from experiments import export_onnx

    assert export_onnx.main(["--model", str(out), "--out", str(tmp_path / "bb.onnx"), "--fold-bn"]) == 2
    assert "--fold-bn is GateNet's; " in capsys.readouterr().err

    # Table I: the trained run's scores beside the families' parameters; GateNet "not trained"
    from experiments import table1

    capsys.readouterr()
    j = tmp_path / "t1.json"
    assert table1.main(["--runs", f"bb-mod-random={out}", "--families", ARCH, "--size", "64x48",
                        "--repeats", "2", "--no-onnx", "--no-progress", "--json", str(j)]) == 0
    printed = capsys.readouterr().out
    doc = json.loads(j.read_text())
    fam, = doc["families"]
    run, = fam["runs"]
    assert fam["arch"] == ARCH and run["regime"] == "random" and run["step"] == det.step
    assert run["overall"]["e_c"] == pytest.approx(scored.result["overall"]["e_c"])
    assert fam["latency"]["jax"]["median_ms"] > 0 and fam["latency"]["onnxruntime"]["median_ms"] is None
    for m in run["labels"].values():  # every scene label's errors, beside the paper's GateNet row
        assert f"{m['e_c']:.2f}/{m['e_d']:.2f}/{m['e_theta']:.2f}" in printed
    assert "0.02/0.03/0.02" in printed
    # a family without a run: its parameters and latency, "not trained", no numbers made up
    from gatejax.detectors.baselines.table import format_table

    text = format_table({**doc, "families": [{**fam, "arch": "gatenet", "title": "GateNet", "runs": []}]})
    assert "not trained" in text and "Per scene label" not in text


def test_arch_is_a_sweep_axis_of_separate_stacks(monkeypatch, tmp_path):
    from experiments import sweep as sweep_cli
    from gatejax.detectors.gatenet import sweep as gsweep
    from gatejax.training.sweep import build_runs

    _, spec = sweep_cli.parse_args(["--arch", "gatenet,bb-mod", "--epochs", "1", "--seeds", "0"])
    assert spec["vary"]["arch"] == ["gatenet", "bb-mod"]  # beside the default sweep's fields
    # the families beside two loss weights: GateNet's two weightings share a stack, BB-mod has its own
    spec = {**spec, "vary": {"arch": ["gatenet", "bb-mod"], "lambda_coord": [1.0, 5.0]}}
    runs = build_runs(spec)
    archs = {r["name"]: r["config"].arch for r in runs}
    assert sorted(set(archs.values())) == ["bb-mod", "gatenet"]
    calls = []

    def fake_train(configs, data, dirs, **kw):
        calls.append(sorted(c.arch for c in configs))
        return [{"epoch": 1} for _ in configs]

    monkeypatch.setattr(driver, "train", fake_train)
    monkeypatch.setattr(gsweep, "score", lambda r, d, data, strategy, meta: {"overall": {}})
    monkeypatch.setattr(gsweep, "log_hparams", lambda *a: None)
    monkeypatch.setattr(driver, "summary_line", lambda r: "")
    for r in runs:
        (tmp_path / "runs" / r["name"] / "tb").mkdir(parents=True)
    gsweep.train_runs(runs, {(160, 120): None}, tmp_path, "vmap", lambda s: None, lambda r: None)
    # one stack per arch (GateNet's two lambda_coord runs share theirs), never a mixed one
    assert sorted(calls) == [["bb-mod"], ["gatenet", "gatenet"]]
