"""Every path that runs a GateNet (or a Table I baseline) trained on a filtered input
(``TrainConfig.input_filter``) on RGB images filters them as training did, or refuses.

The models are untrained (random weights of a one-block GateNet and of BB-mod), written as
inference checkpoints; the frames are a few rendered views of the default track at the
network input. The reference is the filter applied on its own
(``gatejax.detectors.input_filters.apply``) and the family's eval-mode network on its output.
The detector interface (``gatejax.detectors.load``) and ``experiments.export_onnx`` are also
covered by ``test_input_filter_train.py``; here they are the yardstick of the other paths.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.detectors import baselines, input_filters
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import model
from gatejax.detectors.gatenet import train as T
from gatejax.geometry import fisheye
from gatejax.mapping import flight as fl

SIZE = (32, 24)
GATENET = {"image_size": SIZE, "batch_size": 4, "filters": (4,), "conv_backend": "xla"}
FRAMES = 3
SEED = 5  # the render seed: the last word of the flight's key


def random_variables(shapes, seed: int):
    """Random weights of the shapes' tree (BatchNorm's variances positive), so that the output
    depends on every input channel more than fresh initialisers make it."""
    rng = np.random.default_rng(seed)

    def draw(tree, scale, offset=0.0):
        return jax.tree_util.tree_map(lambda s: (offset + scale * rng.standard_normal(s.shape)).astype(np.float32),
                                      tree)

    return {"params": draw(shapes["params"], 0.3), "batch_stats": draw(shapes["batch_stats"], 0.05, 0.5)}


def checkpoint(tmp_path, arch: str, name: str):
    """``(path, config, reference)``: an inference checkpoint of family ``arch`` on filter ``name``,
    and ``reference(images_u8) -> (N, R, C, 5)``, its network on the filter applied on its own."""
    if arch == T.GATENET:
        config = T.TrainConfig(input_filter=name, **GATENET)
        shapes = jax.eval_shape(lambda k: model.init_variables(k, config.grid, SIZE, config.filters,
                                                               channels=input_filters.channels(name)),
                                jax.random.PRNGKey(0))
        net = jax.jit(model.apply_eval, static_argnums=2)
        apply = lambda v, x: net(v, x, config.grid)  # noqa: E731
    else:
        config = T.TrainConfig(arch=arch, input_filter=name, image_size=SIZE)
        module = T.network(config.program)
        shapes = baselines.param_shapes(module, SIZE, channels=input_filters.channels(name))
        apply = jax.jit(functools.partial(baselines.apply_eval, module))
    variables = random_variables(shapes, seed=len(arch))
    path = tmp_path / f"{arch}-{name}"
    ck.save_inference(path, variables, 3, {"config": config.to_dict()})
    return path, config, lambda images: np.asarray(apply(variables, input_filters.apply(name, jnp.asarray(images))))


@functools.lru_cache(maxsize=1)
def flight():
    """``(gates_true (T, G, 4), poses, frames (T, H, W, 3) uint8)``: FRAMES views of the default
    track, rendered as ``gatejax.mapping.track``'s detectors render them."""
    from gatejax.data.synthetic import ViewRenderer

    f = fl.fly(fl.default_track(), 1, 2.0, 5.0)
    picks = np.linspace(0, len(f.time_s) - 1, FRAMES).round().astype(int)
    gates, pos, ypr = f.gates_true[picks], f.position_m[picks], f.ypr_rad[picks]
    renderer = ViewRenderer(fisheye.authors_camera(SIZE))
    frames = np.stack([renderer.render(pos[t], ypr[t], [(g[:3], g[3]) for g in gates[t]], seed=SEED, frame=t)
                       for t in range(FRAMES)])
    poses = fisheye.Pose(*(jnp.asarray(a, jnp.float32) for a in (pos, ypr[:, 0], ypr[:, 1], ypr[:, 2])))
    return gates, poses, frames


@pytest.mark.parametrize("arch,name", [("gatenet", "pencil"), ("bb-mod", "sobel")])
def test_the_mapping_detectors_filter_as_the_detector_does(tmp_path, arch, name):
    from gatejax import detectors
    from gatejax.mapping import track as tr

    path, config, reference = checkpoint(tmp_path, arch, name)
    gates, poses, frames = flight()
    want = reference(frames)
    det = detectors.load(path)
    np.testing.assert_allclose(det.predict(frames), want, rtol=1e-4, atol=1e-5)

    key = jnp.array([0, SEED], jnp.uint32)
    # experiments.track, calibrate --study pipeline and fit_detector_noise's flight: the detector
    by_model = tr.model_detector(det).predict(key, jnp.asarray(gates), poses)
    np.testing.assert_allclose(by_model, want, rtol=1e-4, atol=1e-5)
    # the variables and config passed in directly: the same filter (RGB into the first
    # convolution was Flax's shape error before)
    net = tr.network_detector(det.variables, det.config, det.camera)
    np.testing.assert_allclose(net.predict(key, jnp.asarray(gates), poses), want, rtol=1e-4, atol=1e-5)
    assert float(np.abs(want).max()) > 0 and not np.allclose(want[0], want[1])  # frames and weights matter


def test_network_detector_of_an_unfiltered_gatenet_is_the_network_on_rgb():
    from gatejax.mapping import track as tr

    config = T.TrainConfig(**GATENET)
    variables = random_variables(jax.eval_shape(lambda k: model.init_variables(k, config.grid, SIZE, config.filters),
                                                jax.random.PRNGKey(0)), seed=1)
    gates, poses, frames = flight()
    want = jax.jit(model.apply_eval, static_argnums=2)(variables, frames.astype(np.float32) / 255.0, config.grid)
    got = tr.network_detector(variables, config, fisheye.authors_camera(SIZE)).predict(
        jnp.array([0, SEED], jnp.uint32), jnp.asarray(gates), poses)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_the_inference_benchmark_times_the_filtered_network(tmp_path):
    from benchmarks import inference as bench

    from gatejax import detectors

    path, _, reference = checkpoint(tmp_path, "gatenet", "sobel")
    frames = flight()[2]
    det = detectors.load(path)
    got = bench.gatenet_network(det.variables, det.config)(jnp.asarray(frames[1]))
    np.testing.assert_allclose(got, reference(frames[1:2]), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(got, det.predict(frames[1:2]), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("arch,name", [("gatenet", "sobel"), ("bb-mod", "pencil")])
def test_the_onnx_export_and_its_benchmark_take_a_filtered_model(tmp_path, capsys, arch, name):
    # the filter goes into the graph (tests/test_export_filters.py compares it with the detector)
    from experiments import export_onnx

    path, _, _ = checkpoint(tmp_path, arch, name)
    out = tmp_path / "m.onnx"
    assert export_onnx.main(["--model", str(path), "--out", str(out), "--verify", "0"]) == 0
    assert f"the {name} input filter in the graph" in capsys.readouterr().out
    assert out.exists()
    if arch == "gatenet":  # the benchmark times GateNet's export only
        from benchmarks import export as bench

        assert bench.main(["--model", str(path), "--repeats", "1", "--batches", "1"]) == 0
        assert f"after the {name} input filter" in capsys.readouterr().out
