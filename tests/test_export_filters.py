"""ONNX export of networks trained on PencilNet's input filters (``TrainConfig.input_filter``):
the filter goes into the graph, traced from ``train.network_input``, and onnxruntime on the RGB
images equals the JAX detector (``gatejax.detectors.load``: ``/255``, the filter, the network).

The checkpoints are untrained (random weights of a one-block GateNet and of BB-mod at 32x24);
the images are synthetic scenes of dataset seed 1, the images ``--verify`` uses. Canny's
hysteresis carries its candidate map through the loop (so that jax2onnx converts it); the
first test holds it to the closed-over formulation it replaced, bit for bit.
"""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import onnx
import pytest

from gatejax.detectors import baselines, input_filters
from gatejax.detectors.baselines import onnx as bonnx
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import export as gx
from gatejax.detectors.gatenet import model
from gatejax.detectors.gatenet import onnx_export as ox
from gatejax.detectors.gatenet import train as T
from tests._checkpoints import assert_clear_error

SIZE = (32, 24)
N_IMAGES = 6


def closed_over_hysteresis(seeds, candidates, steps):
    """Hysteresis with ``candidates`` closed over by the loop body (the formulation before the carry)."""
    shape = seeds.shape[1:]

    def step(_, edges):
        padded = jnp.pad(edges, ((0, 0), (1, 1), (1, 1)))
        near = edges
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy or dx:
                    near = near | input_filters._shifted(padded, dy, dx, 1, shape)
        return near & candidates

    return jax.lax.fori_loop(0, steps, step, seeds)


@functools.lru_cache(maxsize=1)
def images():
    from experiments.export_onnx import synthetic_test_images

    return synthetic_test_images(N_IMAGES, SIZE)


def checkpoint(tmp_path, arch: str, name: str):
    """``(path, config)``: an inference checkpoint of family ``arch`` on filter ``name``, random
    weights (BatchNorm variances positive) so that every input channel moves the output."""
    if arch == T.GATENET:
        config = T.TrainConfig(input_filter=name, image_size=SIZE, filters=(4,))
        shapes = jax.eval_shape(lambda k: model.init_variables(k, config.grid, SIZE, config.filters,
                                                               channels=input_filters.channels(name)),
                                jax.random.PRNGKey(0))
    else:
        config = T.TrainConfig(arch=arch, input_filter=name, image_size=SIZE)
        shapes = baselines.param_shapes(T.network(config.program), SIZE, channels=input_filters.channels(name))
    rng = np.random.default_rng(len(arch) + len(name))

    def draw(path, leaf):
        key, shape = jax.tree_util.keystr(path, simple=True, separator="/"), leaf.shape
        if key.endswith("kernel"):  # He-normal: activations of order one, as trained ones
            return rng.normal(0.0, np.sqrt(2.0 / np.prod(shape[:-1])), shape).astype(np.float32)
        if key.endswith("var"):
            return rng.uniform(0.3, 3.0, shape).astype(np.float32)
        if key.endswith("scale"):
            return rng.uniform(0.5, 1.5, shape).astype(np.float32)
        return rng.normal(0.0, 0.3, shape).astype(np.float32)  # biases, BatchNorm offsets and means

    variables = jax.tree_util.tree_map_with_path(draw, {k: shapes[k] for k in ("params", "batch_stats")})
    path = tmp_path / f"{arch}-{name}"
    ck.save_inference(path, variables, 3, {"config": config.to_dict()})
    return path, config


def test_canny_with_the_candidates_in_the_carry_is_the_closed_over_loop(monkeypatch):
    rng = np.random.default_rng(0)
    seeds, candidates = rng.random((2, 3, 17, 23)) < np.array([0.02, 0.5])[:, None, None, None]
    for steps in (64,):
        want = jax.jit(closed_over_hysteresis, static_argnums=2)(seeds & candidates, candidates, steps)
        got = jax.jit(input_filters.hysteresis, static_argnums=2)(seeds & candidates, candidates, steps)
        assert np.array_equal(got, want)
    assert 0 < int(want.sum()) < int(candidates.sum())  # the loop grew the seeds and stopped at non-candidates
    x = jnp.asarray(images())
    got = np.asarray(input_filters.apply("canny", x))
    monkeypatch.setattr(input_filters, "hysteresis", closed_over_hysteresis)
    want = np.asarray(jax.jit(lambda x: input_filters.canny(x))(x))  # a new function: traced anew
    assert np.array_equal(got, want) and want.any()


def test_export_cli_exports_and_verifies_a_pencil_gatenet(tmp_path, capsys):
    from experiments import export_onnx

    from gatejax import detectors

    path, config = checkpoint(tmp_path, "gatenet", "pencil")
    out, report = tmp_path / "pencil.onnx", tmp_path / "report.json"
    assert export_onnx.main(["--model", str(path), "--out", str(out), "--verify", str(N_IMAGES),
                             "--report", str(report)]) == 0
    printed = capsys.readouterr().out
    assert "the pencil input filter in the graph" in printed and f"verify on {N_IMAGES} images" in printed
    result = json.loads(report.read_text())
    assert result["input_filter"] == "pencil" and result["onnxruntime_warnings"] == []
    assert result["verify"]["within_atol"] and result["verify"]["detection_masks_identical"]
    m = onnx.load(str(out))
    check_graph(m, "gatenet", "pencil")
    compare_with_the_detector(m, detectors.load(path), ox.ATOL, "gatenet pencil")
    print(f"gatenet pencil: --verify max |onnx - jax| = {result['verify']['max_abs_diff']:.2e}")


@pytest.mark.parametrize("arch,name", [("bb-mod", "sobel"), ("gatenet", "canny")])
def test_a_filtered_model_exports_with_its_filter_and_matches_the_detector(tmp_path, arch, name):
    from gatejax import detectors

    path, config = checkpoint(tmp_path, arch, name)
    det = detectors.load(path)
    if arch == T.GATENET:
        m, atol = ox.convert(det.variables, config, step=3), ox.ATOL
    else:
        m, atol = bonnx.convert(arch, det.variables, config, step=3), bonnx.ATOL
    check_graph(m, arch, name)
    assert ox.onnxruntime_warnings(m) == []
    compare_with_the_detector(m, det, atol, f"{arch} {name}")
    # verify(), what --verify prints, runs the filter in JAX too
    report = (ox.verify(m, det.variables, config, images()) if arch == T.GATENET
              else bonnx.verify(m, arch, det.variables, config, images()))
    assert report["within_atol"] and report["detection_masks_identical"]
    print(f"{arch} {name}: verify() max |onnx - jax| = {report['max_abs_diff']:.2e}")


def check_graph(m, arch: str, name: str) -> None:
    """A clean graph on the RGB input, its filter named in the metadata and the doc string."""
    assert ox.graph_problems(m, (3, 4), SIZE) == []
    (inp,) = m.graph.input
    assert (inp.name, ox.value_dims(inp)) == ("images", ["batch", SIZE[1], SIZE[0], 3])
    meta = ox.read_metadata(m)
    assert meta["gatejax.input_filter"] == name and meta["gatejax.train_config"]["input_filter"] == name
    assert meta["gatejax.family"] == arch and f"The {name} input filter" in m.doc_string


def compare_with_the_detector(m, det, atol: float, what: str) -> None:
    """onnxruntime on ``images() / 255`` against the JAX detector on the uint8 images (``/255``,
    the filter, the network), within ``atol``."""
    frames = images()
    got = ox.run_onnx(ox.session(m), frames.astype(np.float32) / 255.0)
    want = det.predict(frames)
    diff = float(np.abs(got - want).max())
    print(f"{what}: max |onnx - detector| = {diff:.2e}, max |detector| = {float(np.abs(want).max()):.2f}")
    assert diff <= atol
    assert float(np.abs(want).max()) > 0.1 and not np.allclose(want[0], want[1])  # images and weights matter


def test_the_metadata_of_an_unfiltered_graph_says_none_and_its_function_is_the_network():
    config = T.TrainConfig(image_size=SIZE, filters=(4,))
    assert json.loads(gx.metadata(config)["gatejax.input_filter"]) == "none"
    variables = model.init_variables(jax.random.PRNGKey(0), config.grid, SIZE, config.filters)
    x = jnp.asarray(images()[:2], jnp.float32) / 255.0
    np.testing.assert_array_equal(gx.inference_fn(variables, config.grid)(x), model.apply_eval(variables, x, config.grid))


@pytest.mark.parametrize("argv,fragment", [
    (["--init-steps", "0", "--input-filter", "sepia"], "unknown input filter 'sepia'"),
    (["--model", "gatenet-3x4-synth40k", "--input-filter", "pencil"], "--input-filter goes with --init-steps"),
])
def test_export_cli_input_filter_errors_are_one_line(tmp_path, capsys, argv, fragment):
    from experiments import export_onnx

    code = export_onnx.main([*argv, "--out", str(tmp_path / "m.onnx")])
    assert_clear_error(code, capsys.readouterr().err, fragment)
