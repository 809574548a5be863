"""TrainConfig.input_filter: GateNet and the Table I baselines trained on PencilNet's filtered input
(``gatejax.detectors.input_filters``), stored, loaded by the detectors, put into the ONNX graph;
the unfiltered path as it was before the field.

Random images and labels (nothing rendered). The unfiltered steps are test_arch.py's two-block
GateNet at 64x48; the filtered runs a one-block GateNet at 32x24 (the first convolution, where
the filter's channels go, at the least compile: each init and train step is a program of its own).
"""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax import cli
from gatejax.data import audr, splits
from gatejax.detectors import baselines, input_filters
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import driver, encoding, model
from gatejax.detectors.gatenet import train as T
from gatejax.detectors.gatenet.loss import loss

SIZE = (64, 48)
TINY = {"image_size": SIZE, "batch_size": 4, "filters": (4, 4), "conv_backend": "xla"}
SMALL = (32, 24)  # the filtered runs
ONE_BLOCK = {"image_size": SMALL, "batch_size": 4, "filters": (4,), "conv_backend": "xla", "flip_prob": 0.0}


def fake_batch(n: int, seed: int = 0, gates: int = 2, size: tuple[int, int] = SIZE) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    w, h = size
    return {"images": rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8),
            "center_px": np.stack([rng.uniform(2, w - 3, (n, gates)), rng.uniform(2, h - 3, (n, gates))],
                                  -1).astype(np.float32),
            "distance_m": rng.uniform(1.0, 8.0, (n, gates)).astype(np.float32),
            "yaw_rad": rng.uniform(-1.0, 1.0, (n, gates)).astype(np.float32),
            "mask": np.arange(gates)[None, :] < rng.integers(1, gates + 1, (n, 1))}


def filtered(name: str, images_u8: np.ndarray) -> jax.Array:
    """The filter applied on its own, outside the train / eval code (the reference)."""
    return input_filters.apply(name, jnp.asarray(images_u8))


def test_the_field_is_checked_static_and_written_only_when_set():
    with pytest.raises(ValueError, match="input_filter must be one of none, pencil, sobel, canny, got 'laplace'"):
        T.TrainConfig(input_filter="laplace")
    with pytest.raises(cli.UsageError, match="--input-filter must be one of"):
        cli.make_config(input_filter="laplace")
    assert "input_filter" in T.STATIC_FIELDS
    d = T.TrainConfig().to_dict()  # an unfiltered config (and every checkpoint before the field) reads as before
    assert "input_filter" not in d and T.TrainConfig.from_dict(d).input_filter == "none"
    c = T.TrainConfig(input_filter="sobel", **ONE_BLOCK)
    assert c.to_dict()["input_filter"] == "sobel" and T.TrainConfig.from_dict(c.to_dict()) == c
    assert c.program.input_filter == "sobel" and c.program != T.TrainConfig(**ONE_BLOCK).program
    assert T.TrainConfig(arch="bb-mod", input_filter="pencil", image_size=SIZE).program.input_filter == "pencil"

    from experiments import sweep
    from experiments import train as train_cli

    assert train_cli.build_parser().parse_args(["--out", "x", "--input-filter", "canny"]).input_filter == "canny"
    _, spec = sweep.parse_args(["--input-filter", "none,pencil", "--epochs", "1", "--seeds", "0"])
    assert spec["vary"]["input_filter"] == ["none", "pencil"]


# An unfiltered GateNet (test_arch.py's program, so that the suite compiles it once; the filter
# sits in the train step that every kernel shares): three steps with the photometric jitter on,
# then the eval step and the BatchNorm re-estimation, as the code gave them before TrainConfig had
# an input_filter field (recorded with the previous commit's gatejax on these batches).
BEFORE = {"losses": (256.577392578125, 193.35311889648438, 266.0527038574219), "head_sum": 50.275415949046874,
          "eval": 211.8395538330078, "recal_sum": 10.168965620920062}


def run_unfiltered() -> dict:
    config = T.TrainConfig(brightness=0.2, contrast=0.2, saturation=0.2, **TINY)
    state = T.committed(T.create_train_state(jax.random.PRNGKey(0), config, 10))
    losses = []
    for k in range(3):
        state, m = T.train_step(state, fake_batch(4, seed=10 + k))
        losses.append(float(m["loss"]))
    metrics, _, _ = T.eval_step(state, fake_batch(4, seed=20))
    rec = T.recalibrate_batch_stats(state, fake_batch(8, seed=21)["images"].reshape(2, 4, 48, 64, 3))
    return {"losses": losses, "head_sum": float(np.sum(np.asarray(state.params["head"]["kernel"], np.float64))),
            "eval": float(metrics["loss"]),
            "recal_sum": float(sum(np.sum(np.abs(np.asarray(x, np.float64)))
                                   for x in jax.tree_util.tree_leaves(rec.batch_stats)))}


def test_unfiltered_steps_are_the_ones_before_the_field():
    got = run_unfiltered()
    for key, want in BEFORE.items():
        np.testing.assert_allclose(got[key], want, rtol=1e-6, err_msg=key)


def small_batch(seed: int) -> dict[str, np.ndarray]:
    return fake_batch(4, seed=seed, size=SMALL)


@jax.jit
def _first_loss_reference(variables, images, batch):
    """Eq. 1 of the network's train pass on already filtered images: what the train step's first
    loss must be (flip and jitter off)."""
    pred, _ = model.apply_train(variables, images, (3, 4))
    return loss(pred, T.encode_batch(batch, (3, 4), SMALL), T.LossWeights())[0]


def two_steps(name: str, kernels: str = "flax", backend: str = "xla", same_batch: bool = False):
    """``(losses of two steps, the first's reference, state)`` of a one-block GateNet on filter ``name``."""
    config = T.TrainConfig(input_filter=name, kernels=kernels, **{**ONE_BLOCK, "conv_backend": backend})
    state = T.committed(T.create_train_state(jax.random.PRNGKey(0), config, 10))
    assert state.params["conv0"]["kernel"].shape == (3, 3, input_filters.channels(name), 4)
    batch = small_batch(30)
    labels = {k: v for k, v in batch.items() if k != "images"}
    reference = float(_first_loss_reference(state.variables, filtered(name, batch["images"]), labels))
    losses = []
    for b in (batch, batch if same_batch else small_batch(31)):
        state, m = T.train_step(state, b)
        losses.append(float(m["loss"]))
    return losses, reference, state


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """24 random samples at 32x24: 16 train, 2 val, 6 test, scene labels single / multiple."""
    root = tmp_path_factory.mktemp("filtered") / "d"
    b = fake_batch(24, seed=1, size=SMALL)
    samples = []
    for i in range(24):
        gates = [audr.gate_record(c, d, y, (c[0] - 2, c[1] - 2, c[0] + 2, c[1] + 2))
                 for c, d, y, m in zip(b["center_px"][i], b["distance_m"][i], b["yaw_rad"][i], b["mask"][i]) if m]
        samples.append({"image": f"{i:03d}.png", "annotations": gates, "scene": "single" if len(gates) == 1 else "multiple"})
    idx = np.arange(24)
    audr.write_dataset(root, list(b["images"]), samples, {"train": idx[:16], "val": idx[16:18], "test": idx[18:]})
    return root


def test_pencil_trains_round_trips_and_its_detector_filters(data_root, tmp_path, capsys):
    from experiments import export_onnx

    from gatejax import detectors
    from gatejax.detectors.gatenet import inference

    # the train step filters after the (here inactive) jitter, before the network
    losses, reference, state = two_steps("pencil")
    assert losses[0] == pytest.approx(reference, rel=1e-5) and np.isfinite(losses[1]) and losses[1] != losses[0]
    # the eval step and the BatchNorm re-estimation filter as the train step does
    batch = small_batch(32)
    x = filtered("pencil", batch["images"])
    _, pred, _ = T.eval_step(state, batch)
    apply_eval = jax.jit(model.apply_eval, static_argnums=2)
    np.testing.assert_allclose(pred, apply_eval(state.variables, x, (3, 4)), atol=1e-5)
    rec = T.recalibrate_batch_stats(state, batch["images"][None])
    moments = model.batch_moments(state.variables, x, (3, 4))  # one batch: the average is its own moments
    for a, b in zip(jax.tree_util.tree_leaves(rec.batch_stats), jax.tree_util.tree_leaves(moments)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)

    # the driver (the same program), its checkpoint and config.json
    data = splits.load_data(data_root, SMALL)
    out = tmp_path / "pencil"
    config = T.TrainConfig(input_filter="pencil", epochs=1, bn_recalibration_batches=1, **ONE_BLOCK)
    meta, = driver.train([config], data, [out], progress=False, log=lambda line: None)
    assert meta["config"]["input_filter"] == "pencil" and meta["epoch"] == 1
    assert json.loads((out / "config.json").read_text())["input_filter"] == "pencil"
    state, saved = ck.restore_checkpoint(out / ck.LATEST)
    assert state.program.input_filter == "pencil" and state.params["conv0"]["kernel"].shape == (3, 3, 1, 4)

    # the detector takes RGB and filters after /255
    det = detectors.load(out)
    assert det.family == "gatenet" and det.config.input_filter == "pencil"
    images = data.ds.images[data.test]
    want = apply_eval(det.variables, filtered("pencil", images), det.grid)
    np.testing.assert_allclose(det.predict(images), want, atol=1e-5)
    # so does inference's one-frame pipeline: the cells of the filtered prediction
    net = inference.load(out)
    conf = np.sort(np.asarray(want[0, ..., 0]).ravel())
    threshold = float(conf[-4] + conf[-3]) / 2  # the three most confident cells
    centres, _, _ = inference.frame_pipeline(net.variables, net.config, threshold)(images[0])
    truth = encoding.decode(want[0], threshold, SMALL)
    assert len(centres) == 3
    np.testing.assert_allclose(centres, np.asarray(truth.center_px)[np.asarray(truth.mask)], atol=1e-4)

    # the ONNX export puts the filter into the graph (tests/test_export_filters.py checks its outputs)
    assert export_onnx.main(["--model", str(out), "--out", str(tmp_path / "p.onnx"), "--verify", "0"]) == 0
    assert "the pencil input filter in the graph" in capsys.readouterr().out
    assert (tmp_path / "p.onnx").exists()


@pytest.mark.parametrize("name,kernels", [("sobel", "fastconv"), ("canny", "flax")])
def test_onednn_trains_a_one_or_two_channel_first_conv(name, kernels, onednn_backend):
    # fastconv: oneDNN's fused blocks; flax: its convolutions in Flax's module (test_onednn_fused.py
    # compares the 1- and 2-channel blocks' gradients with XLA's)
    losses, reference, state = two_steps(name, kernels, "onednn", same_batch=True)
    assert state.program.conv_backend == "onednn"
    assert losses[0] == pytest.approx(reference, rel=1e-4)
    assert losses[1] < losses[0]  # the same batch again: the step went downhill
    assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree_util.tree_leaves(state.params))


def test_a_filtered_baseline_loads_as_its_family_and_localise_names_it(tmp_path, capsys):
    from experiments import localise

    from gatejax import detectors

    # random weights of BB-mod on Sobel's two channels, written as an inference checkpoint
    config = T.TrainConfig(arch="bb-mod", input_filter="sobel", image_size=SIZE)
    module = T.network(config.program)
    shapes = baselines.param_shapes(module, SIZE, channels=2)
    assert shapes["params"]["conv0"]["kernel"].shape[2] == 2
    rng = np.random.default_rng(0)

    def draw(tree, scale, offset=0.0):  # BatchNorm's variances positive
        return jax.tree_util.tree_map(lambda s: (offset + scale * rng.standard_normal(s.shape)).astype(s.dtype), tree)

    variables = {"params": draw(shapes["params"], 0.1), "batch_stats": draw(shapes["batch_stats"], 0.05, 0.5)}
    out = tmp_path / "bb-sobel"
    ck.save_inference(out, variables, 7, {"config": config.to_dict()})

    assert detectors.family_of(out) == "bb-mod"
    det = detectors.load(out)
    assert det.family == "bb-mod" and det.config.input_filter == "sobel" and det.step == 7
    images = fake_batch(2, seed=40)["images"]
    want = jax.jit(functools.partial(baselines.apply_eval, module))(det.variables, filtered("sobel", images))
    np.testing.assert_allclose(det.predict(images), want, rtol=1e-4, atol=1e-5)

    assert localise.main(["--corners-checkpoint", str(out), "--out", str(tmp_path / "l")]) == 2
    err = capsys.readouterr().err.strip()
    assert "is a bb-mod model, which experiments.localise cannot serve" in err and len(err.splitlines()) == 1
