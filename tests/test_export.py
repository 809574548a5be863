"""ONNX export: graph cleanliness, onnxruntime vs JAX on synthetic images, BatchNorm folding,
metadata, and clear errors on bad checkpoints.

Weights are random He-normal with perturbed BatchNorm statistics and affine parameters (so
folding and eval-mode BatchNorm are exercised, and confidences straddle the threshold);
the 1,000-image check with trained weights is ``python -m experiments.export_onnx --verify``.
The conversion lives in ``gatejax.detectors.gatenet.onnx_export``; the script's errors are tested at the end.
"""

from __future__ import annotations

import functools
import json

import jax
import numpy as np
import onnx
import pytest

from gatejax.detectors.gatenet import export as gx
from gatejax.detectors.gatenet import model
from gatejax.detectors.gatenet import onnx_export as ex
from gatejax.detectors.gatenet.train import TrainConfig
from gatejax.geometry import fisheye
from tests._checkpoints import assert_clear_error, perturbed_variables, run_cli, write_checkpoint

SIZE = (160, 120)
N_IMAGES = 128


def variable_shapes(grid, image_size=SIZE):
    return jax.eval_shape(functools.partial(model.init_variables, grid=grid, image_size=image_size),
                          jax.random.PRNGKey(0))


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
    assert (inp.name, ex.value_dims(inp)) == ("images", ["batch", 120, 160, 3])
    assert (out.name, ex.value_dims(out)) == ("predictions", ["batch", *grid, 5])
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
    vi = next(v for v in bad.graph.value_info if ex.value_dims(v)[1:] == [32, 60, 80])
    vi.type.tensor_type.shape.dim[1].dim_value = 33
    assert any(vi.name in p for p in ex.graph_problems(bad))
    warnings = ex.onnxruntime_warnings(bad)
    assert warnings and "MergeShapeInfo" in warnings[0]


@pytest.mark.parametrize("grid", [(3, 4), (6, 8)])
def test_onnxruntime_equals_jax_on_synthetic_images(exported, images, grid):
    config, variables, models = exported[grid]
    x = images.astype(np.float32) / 255.0
    want = ex.run_jax(variables, grid, x, batch=len(x))  # one program per grid (its batches are not what is tested)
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
    assert meta["gatejax.family"] == "gatenet" and meta["gatejax.grid"] == [6, 8]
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
    ex.save(variables, config, path)
    m = onnx.load(str(path))
    assert ex.graph_problems(m, config.grid, SIZE) == []
    x = np.full((2, 120, 160, 3), 0.5, np.float32)
    np.testing.assert_allclose(ex.run_onnx(ex.session(path), x), ex.run_jax(variables, config.grid, x),
                               atol=ex.ATOL, rtol=0)


def test_variables_of_another_grid_or_size_are_rejected():
    config = TrainConfig(grid=(3, 4))
    with pytest.raises(gx.ExportError, match=r"params/head/bias has shape \(20,\) but grid 3x4 .* needs \(60,\)"):
        ex.convert(variable_shapes((2, 2)), config)
    with pytest.raises(ValueError, match=r"params/head/kernel has shape \(96, 60\) but .* needs \(240, 60\)"):
        gx.check_variables(variable_shapes((3, 4), (96, 64)), (3, 4), SIZE)
    gx.check_variables(variable_shapes((2, 6)), (3, 4), SIZE)  # same R*C: only the config tells
    broken = variable_shapes((3, 4))
    del broken["batch_stats"]["bn2"]
    with pytest.raises(ValueError, match="lack"):
        gx.check_variables(broken, (3, 4), SIZE)


def test_a_wider_network_exports_from_its_checkpoint_and_matches_onnxruntime(tmp_path, images):
    """The filters travel in the checkpoint's config; restore, export and check need nothing else."""
    from gatejax.detectors.gatenet import checkpoint

    filters = (16, 32, 32, 64, 64, 64)
    write_checkpoint(tmp_path / "run", grid=(3, 4), filters=filters, seed=8)
    variables, config, _ = checkpoint.restore_for_inference(tmp_path / "run")
    assert config.filters == filters and model.filters_of(variables) == filters
    with pytest.raises(ValueError, match=r"has shape .* filters 16,32,32,64,64,64"):
        gx.check_variables(variable_shapes((3, 4)), (3, 4), SIZE, filters)
    gx.check_variables(variables, config.grid, SIZE, config.filters)
    x = images[:8].astype(np.float32) / 255.0
    for fold in (False, True):
        m = ex.convert(variables, config, fold_bn=fold)
        assert ex.graph_problems(m, config.grid, SIZE) == []
        assert ex.read_metadata(m)["gatejax.train_config"]["filters"] == list(filters)
        np.testing.assert_allclose(ex.run_onnx(ex.session(m), x), ex.run_jax(variables, config.grid, x),
                                   atol=ex.ATOL, rtol=0)


def test_a_network_with_a_pooling_skipped_exports_and_matches_onnxruntime(tmp_path, images):
    """skip_pools travels in the config; the export's own graph pools as the checkpoint does."""
    from gatejax.detectors.gatenet import checkpoint

    write_checkpoint(tmp_path / "run", grid=(3, 4), seed=9, skip_pools=1)
    variables, config, _ = checkpoint.restore_for_inference(tmp_path / "run")
    assert config.skip_pools == 1 and model.skip_pools_of(variables, SIZE) == 1
    assert variables["params"]["head"]["kernel"].shape == (7 * 10 * 16, 60)
    with pytest.raises(ValueError, match=r"head/kernel has shape \(1120, 60\) but .* needs \(240, 60\)"):
        gx.check_variables(variables, (3, 4), SIZE)  # the paper's pooling
    gx.check_variables(variables, config.grid, SIZE, config.filters, config.skip_pools)
    x = images[:8].astype(np.float32) / 255.0
    ref = ex.run_jax(variables, config.grid, x)
    np.testing.assert_allclose(gx.inference_fn(variables, config.grid, fold_bn=True)(x), ref, atol=2e-5, rtol=0)
    m = ex.convert(variables, config, fold_bn=True)  # the folded graph: FoldedGateNet's own pooling
    assert ex.graph_problems(m, config.grid, SIZE) == []
    assert ex.read_metadata(m)["gatejax.train_config"]["skip_pools"] == 1
    np.testing.assert_allclose(ex.run_onnx(ex.session(m), x), ref, atol=ex.ATOL, rtol=0)


# ------------------------------------------------------------------ checkpoints and the CLI


def test_inference_load_checks_the_grid_and_says_when_the_camera_is_missing(tmp_path):
    from gatejax.detectors.gatenet import checkpoint, inference

    config = write_checkpoint(tmp_path / "run", grid=(2, 2), step=3)
    with pytest.raises(checkpoint.CheckpointError, match="is for grid 2x2, not the requested 3x4"):
        inference.load(tmp_path / "run", grid=(3, 4))
    net = inference.load(tmp_path / "run", grid=(2, 2))
    assert net.config == config and net.step == 3
    np.testing.assert_array_equal(net.variables["params"]["head"]["kernel"],
                                  perturbed_variables((2, 2), 5)["params"]["head"]["kernel"])
    authors = fisheye.camera_to_dict(fisheye.authors_camera(SIZE))
    assert fisheye.camera_to_dict(net.camera) == authors
    assert net.camera_note == (f"checkpoint {tmp_path / 'run'} has no camera: using the authors' "
                               "calibration scaled to 160x120")
    # a stored camera is used as it is (scaled to the input size if stored at another), no note
    other = fisheye.from_k_d([[300.0, 0, 321.0], [0, 305.0, 238.0], [0, 0, 1]], [-0.05, 0.01, 0, 0], (640, 480))
    write_checkpoint(tmp_path / "cam", grid=(2, 2), camera=fisheye.camera_to_dict(other))
    net = inference.load(tmp_path / "cam")
    assert net.camera_note is None and net.camera.size == SIZE
    assert float(net.camera.fx) == pytest.approx(75.0) and float(net.camera.cy) == pytest.approx(59.5)
    write_checkpoint(tmp_path / "bad", grid=(2, 2), camera={"fx": 1.0})
    with pytest.raises(checkpoint.CheckpointError, match="bad camera in its metadata"):
        inference.load(tmp_path / "bad")


def test_export_cli_says_which_camera_it_stores(tmp_path, capsys):
    from experiments import export_onnx as cli

    write_checkpoint(tmp_path / "run", grid=(2, 2))
    out = tmp_path / "m.onnx"
    assert cli.main(["--checkpoint", str(tmp_path / "run"), "--out", str(out), "--verify", "0"]) == 0
    stdout = capsys.readouterr().out
    notes = [line for line in stdout.splitlines() if line.startswith("note:")]
    assert len(notes) == 1 and "has no camera: using the authors' calibration scaled to 160x120" in notes[0]
    meta = ex.read_metadata(onnx.load(str(out)))
    assert meta["gatejax.camera"] == fisheye.camera_to_dict(fisheye.authors_camera(SIZE))
    assert meta["gatejax.grid"] == [2, 2]
    camera = fisheye.camera_to_dict(fisheye.authors_camera((320, 240)))  # another size: scaled
    write_checkpoint(tmp_path / "cam", grid=(2, 2), camera=camera)
    assert cli.main(["--checkpoint", str(tmp_path / "cam"), "--out", str(out), "--fold-bn", "--verify", "0"]) == 0
    assert "note:" not in capsys.readouterr().out
    stored = ex.read_metadata(onnx.load(str(out)))["gatejax.camera"]
    assert stored["width"] == 160 and stored["fx"] == pytest.approx(camera["fx"] / 2)


def test_export_cli_exports_the_shipped_gatenet_by_name_from_anywhere(tmp_path, capsys, monkeypatch):
    """``--model NAME`` finds the shipped model from another working directory, writes only
    ``--out`` and ``--report`` and verifies the graph on rendered images."""
    from experiments import export_onnx as cli
    from gatejax.detectors.gatenet import checkpoint, inference

    monkeypatch.chdir(tmp_path)
    folder = checkpoint.SHIPPED_DIR / "gatenet-3x4-synth40k"
    before = sorted((str(p), p.stat().st_mtime_ns) for p in folder.rglob("*"))
    assert cli.main(["--model", "gatenet-3x4-synth40k", "--out", "m.onnx", "--verify", "24", "--report", "r.json"]) == 0
    assert "verify on 24 images" in capsys.readouterr().out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["family"] == "gatenet" and report["verify"]["within_atol"]
    assert report["verify"]["detection_masks_identical"] and report["verify"]["detections_jax"] > 0
    m = onnx.load("m.onnx")
    meta = ex.read_metadata(m)
    net = inference.load(folder)
    assert meta["gatejax.family"] == "gatenet" and meta["gatejax.step"] == net.step
    assert TrainConfig.from_dict(meta["gatejax.train_config"]) == net.config
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx", "r.json"]
    assert sorted((str(p), p.stat().st_mtime_ns) for p in folder.rglob("*")) == before


@pytest.mark.parametrize("case", ["missing", "missing-name", "not-a-checkpoint", "other-grid", "bad-camera-file"])
def test_export_cli_errors_are_one_line(tmp_path, capsys, case):
    from experiments import export_onnx as cli

    out = tmp_path / "m.onnx"
    (tmp_path / "empty").mkdir()
    if case in ("other-grid", "bad-camera-file"):
        write_checkpoint(tmp_path / "run", grid=(2, 2))
    argv, fragment = {
        "missing": (["--checkpoint", str(tmp_path / "nope")], "does not exist"),
        "missing-name": (["--model", "no-such-model"], "no-such-model does not exist (nor a shipped model"),
        "not-a-checkpoint": (["--checkpoint", str(tmp_path / "empty")], "no checkpoint under"),
        "other-grid": (["--checkpoint", str(tmp_path / "run"), "--grid", "3x4"], "is for grid 2x2, not the requested 3x4"),
        "bad-camera-file": (["--checkpoint", str(tmp_path / "run"), "--camera", str(tmp_path / "cam.json")],
                            "cam.json"),
    }[case]
    code = cli.main(argv + ["--out", str(out)])
    assert_clear_error(code, capsys.readouterr().err, fragment)
    assert not out.exists()


@pytest.mark.parametrize("argv, fragment", [
    (["--init-steps", "0", "--grid", "3by4"], "expected ROWSxCOLS"),
    (["--init-steps", "-1"], "--init-steps must be >= 0"),
    (["--init-steps", "0", "--verify", "-5"], "--verify must be >= 0"),
])
def test_export_cli_bad_arguments(tmp_path, capsys, argv, fragment):
    from experiments import export_onnx as cli

    code = cli.main(argv + ["--out", str(tmp_path / "m.onnx")])
    assert_clear_error(code, capsys.readouterr().err, fragment)


def test_console_errors_have_no_traceback(tmp_path, capsys):
    """The real command line, for the script and its benchmark (one process each): one error line,
    exit 2; the benchmark's parse error in process."""
    from benchmarks import export as bench

    (tmp_path / "empty").mkdir()
    proc = run_cli("experiments.export_onnx", "--checkpoint", tmp_path / "empty", "--out", tmp_path / "m.onnx")
    assert_clear_error(proc, proc.stderr, "no checkpoint under")
    proc = run_cli("benchmarks.export", "--checkpoint", tmp_path / "nope")
    assert_clear_error(proc, proc.stderr, "does not exist")
    assert_clear_error(bench.main(["--batches", "1,x"]), capsys.readouterr().err, "expected comma-separated integers")
