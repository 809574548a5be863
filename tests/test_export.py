"""ONNX export: graph cleanliness, onnxruntime vs JAX on synthetic images, BatchNorm folding,
metadata, and clear errors on bad checkpoints.

Weights are random He-normal with perturbed BatchNorm statistics and affine parameters (so
folding and eval-mode BatchNorm are exercised, and confidences straddle the threshold);
the 1,000-image check with trained weights is ``python -m experiments.export_onnx --verify``.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import onnx
import pytest

from experiments import export_onnx as ex
from gatejax import export as gx
from gatejax import fisheye, model
from gatejax.train import TrainConfig

SIZE = (160, 120)
N_IMAGES = 128


def variable_shapes(grid, image_size=SIZE):
    return jax.eval_shape(functools.partial(model.init_variables, grid=grid, image_size=image_size),
                          jax.random.PRNGKey(0))


def perturbed_variables(grid, seed, image_size=SIZE):
    """He-normal weights with BatchNorm statistics / scale / offset far from their initial values.

    Drawn with numpy from the model's variable shapes (no JAX init pass to compile).
    """
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = jax.tree_util.keystr(path, simple=True, separator="/")
        shape = leaf.shape
        if name.endswith("kernel"):
            return rng.normal(0.0, np.sqrt(2.0 / np.prod(shape[:-1])), shape)
        if name.endswith("mean"):
            return rng.normal(0.0, 0.3, shape)
        if name.endswith("var"):
            return rng.uniform(0.3, 3.0, shape)
        if name.endswith("scale"):
            return rng.uniform(0.5, 1.5, shape)
        return rng.normal(0.0, 0.1 if name.startswith("params/conv") else 0.3, shape)  # biases, BN offsets

    tree = jax.tree_util.tree_map_with_path(draw, variable_shapes(grid, image_size))
    return jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x, np.float32), tree)


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    from gatejax.data import audr, synthetic

    root = tmp_path_factory.mktemp("export") / "synth"
    synthetic.generate_dataset(root, samples=N_IMAGES, seed=11, supersample=1, workers=1, progress=False)
    return audr.read_dataset(root, size=SIZE, cache=False).images


@pytest.fixture(scope="module")
def exported():
    """(config, variables, {fold_bn: model}) per grid; the first conversion pays jax2onnx's plugin import."""
    out = {}
    camera = fisheye.camera_to_dict(fisheye.authors_camera(SIZE))
    for grid, seed in (((3, 4), 0), ((6, 8), 1)):
        config = TrainConfig(grid=grid)
        variables = perturbed_variables(grid, seed)
        models = {fold: ex.convert(variables, config, fold_bn=fold, camera=camera, step=7) for fold in (False, True)}
        out[grid] = (config, variables, models)
    return out


def test_fold_batchnorm_equals_eval_mode_batchnorm():
    variables = perturbed_variables((3, 4), 3)
    x = jax.random.uniform(jax.random.PRNGKey(0), (4, SIZE[1], SIZE[0], 3))
    want = jax.jit(functools.partial(model.apply_eval, grid=(3, 4)))(variables, x)
    got = jax.jit(functools.partial(gx.apply_folded, grid=(3, 4)))(gx.fold_batchnorm(variables), x)
    assert float(np.abs(np.asarray(want)).max()) > 0.5  # not a trivially small output
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5, rtol=0)
    # BatchNorm is really gone: the folded parameters hold no scale/mean/var.
    assert all(set(layer) == {"kernel", "bias"} for layer in gx.fold_batchnorm(variables).values())


@pytest.mark.parametrize("grid", [(3, 4), (6, 8)])
@pytest.mark.parametrize("fold_bn", [False, True])
def test_graph_is_clean_and_documented(exported, grid, fold_bn):
    config, _, models = exported[grid]
    m = models[fold_bn]
    onnx.checker.check_model(m, full_check=True)
    assert ex.graph_problems(m, grid, SIZE) == []
    assert [(o.domain, o.version) for o in m.opset_import] == [("", ex.DEFAULT_OPSET)]
    assert m.ir_version == onnx.helper.find_min_ir_version_for(list(m.opset_import))
    (inp,), (out,) = m.graph.input, m.graph.output
    assert (inp.name, ex._dims(inp)) == ("images", ["batch", 120, 160, 3])
    assert (out.name, ex._dims(out)) == ("predictions", ["batch", *grid, 5])
    ops = {n.op_type for n in m.graph.node}
    # Static shapes only: no run-time shape arithmetic left from the dynamic batch.
    assert not ops & {"Shape", "Gather", "Concat", "Squeeze", "Unsqueeze"}
    assert ("BatchNormalization" in ops) == (not fold_bn)
    convs = [n for n in m.graph.node if n.op_type == "Conv"]
    assert len(convs) == 6
    for conv in convs:  # explicit padding, no auto_pad
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in conv.attribute}
        assert "auto_pad" not in attrs and attrs["pads"] == [1, 1, 1, 1]


def test_onnxruntime_logs_no_warnings_and_the_check_can_fail(exported):
    _, _, models = exported[(3, 4)]
    for m in models.values():
        assert ex.onnxruntime_warnings(m) == []
    # A stale value_info (what jax2onnx's raw output has) is caught by both checks.
    bad = onnx.ModelProto()
    bad.CopyFrom(models[False])
    vi = next(v for v in bad.graph.value_info if ex._dims(v)[1:] == [32, 60, 80])
    vi.type.tensor_type.shape.dim[1].dim_value = 33
    assert any(vi.name in p for p in ex.graph_problems(bad))
    warnings = ex.onnxruntime_warnings(bad)
    assert warnings and "MergeShapeInfo" in warnings[0]


@pytest.mark.parametrize("grid", [(3, 4), (6, 8)])
def test_onnxruntime_equals_jax_on_synthetic_images(exported, images, grid):
    config, variables, models = exported[grid]
    x = images.astype(np.float32) / 255.0
    want = ex.run_jax(variables, grid, x)
    spread = want[..., 0]
    # Meaningful detection comparison: some cells above the threshold, some below.
    assert 0.02 < float((spread > config.threshold).mean()) < 0.98
    for fold_bn, m in models.items():
        got = ex.run_onnx(ex.session(m), x, batch=48)  # 48, 48, 32: two batch sizes
        result = ex.compare(got, want, config.threshold, SIZE)
        assert result["max_abs_diff"] <= ex.ATOL, (fold_bn, result)
        assert result["detection_masks_identical"], (fold_bn, result)
        # The graph itself, without onnxruntime's fusions, computes the same function.
        raw = ex.run_onnx(ex.session(m, optimize=False), x[:16])
        np.testing.assert_allclose(raw, want[:16], atol=ex.ATOL, rtol=0)


def test_dynamic_batch_gives_per_image_results(exported, images):
    _, variables, models = exported[(3, 4)]
    sess = ex.session(models[False])
    x = images[:33].astype(np.float32) / 255.0
    whole = ex.run_onnx(sess, x, batch=33)
    for b in (1, 32):
        np.testing.assert_allclose(ex.run_onnx(sess, x, batch=b), whole, atol=1e-6, rtol=0)


def test_metadata_round_trips(exported):
    config, _, models = exported[(6, 8)]
    meta = ex.read_metadata(models[True])
    assert meta["gatejax.grid"] == [6, 8]
    assert meta["gatejax.input_size"] == [160, 120]
    assert meta["gatejax.input"]["layout"] == "NHWC" and meta["gatejax.input"]["range"] == [0.0, 1.0]
    assert meta["gatejax.output"]["channels"] == list(gx.OUTPUT_CHANNELS)
    assert fisheye.camera_from_dict(meta["gatejax.camera"]).size == SIZE
    assert meta["gatejax.lambdas"] == config.lambdas._asdict()
    assert TrainConfig.from_dict(meta["gatejax.train_config"]) == config
    assert meta["gatejax.batchnorm_folded"] is True and meta["gatejax.step"] == 7
    assert all(isinstance(p.value, str) for p in models[True].metadata_props)


def test_export_onnx_writes_a_loadable_file(exported, tmp_path):
    config, variables, _ = exported[(3, 4)]
    path = tmp_path / "sub" / "gatenet.onnx"
    ex.export_onnx(variables, config, path)
    m = onnx.load(str(path))
    assert ex.graph_problems(m, config.grid, SIZE) == []
    x = np.full((2, 120, 160, 3), 0.5, np.float32)
    np.testing.assert_allclose(ex.run_onnx(ex.session(path), x), ex.run_jax(variables, config.grid, x),
                               atol=ex.ATOL, rtol=0)


def test_variables_of_another_grid_or_size_are_rejected():
    config = TrainConfig(grid=(3, 4))
    with pytest.raises(ex.ExportError, match=r"params/head/bias has shape \(20,\) but grid 3x4 .* needs \(60,\)"):
        ex.convert(variable_shapes((2, 2)), config)
    with pytest.raises(ValueError, match=r"params/head/kernel has shape \(96, 60\) but .* needs \(240, 60\)"):
        gx.check_variables(variable_shapes((3, 4), (96, 64)), (3, 4), SIZE)
    gx.check_variables(variable_shapes((2, 6)), (3, 4), SIZE)  # same R*C: only the config tells
    broken = variable_shapes((3, 4))
    del broken["batch_stats"]["bn2"]
    with pytest.raises(ValueError, match="lack"):
        gx.check_variables(broken, (3, 4), SIZE)


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(ex.ExportError, match="does not exist"):
        ex.load_checkpoint(tmp_path / "nope")
    assert ex.main(["--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


def test_checkpoint_of_another_grid_is_a_clear_error(tmp_path):
    tl = pytest.importorskip("experiments._trainloop")
    from gatejax import train

    config = TrainConfig(grid=(2, 2))
    v = perturbed_variables(config.grid, 5)  # built directly: create_train_state would compile the init pass
    state = train.TrainState(step=jax.numpy.zeros((), jax.numpy.int32), params=v["params"],
                             batch_stats=v["batch_stats"], opt_state=train.make_optimizer(config, 1).init(v["params"]),
                             rng=jax.random.PRNGKey(0), config=config, steps_per_epoch=1)
    tl.save_checkpoint(tmp_path / "run" / tl.BEST, state,
                       {"format": tl.FORMAT, "config": config.to_dict(), "steps_per_epoch": 1, "camera": None})
    with pytest.raises(ex.ExportError, match="is for grid 2x2, not the requested 3x4"):
        ex.load_checkpoint(tmp_path / "run", grid=(3, 4))
    variables, got_config, step, camera = ex.load_checkpoint(tmp_path / "run", grid=(2, 2))
    assert got_config == config and step == 0 and camera is None
    np.testing.assert_array_equal(variables["params"]["head"]["kernel"], state.params["head"]["kernel"])
    assert ex.main(["--checkpoint", str(tmp_path / "run"), "--grid", "3x4", "--out", str(tmp_path / "m.onnx")]) == 2
