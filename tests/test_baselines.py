"""The Table I families (gatejax.detectors.baselines): shapes, parameter counts against the
paper's, finite forward passes, GateNet through the registry, and ONNX parity with onnxruntime.

Weights are He-normal with perturbed BatchNorm statistics, drawn with numpy from each
family's variable shapes (no init pass to compile; ``init_variables`` itself is checked on
GateNet, where ``gatejax.model`` is the independent reference).
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from gatejax import model
from gatejax.detectors import baselines
from gatejax.train import TrainConfig

SIZE = (160, 120)
GRID = (3, 4)
CONFIG = TrainConfig(grid=GRID, image_size=SIZE)
ATOL = 1e-4
BASELINES = [a for a in baselines.ARCHS if a != "gatenet"]


def perturbed(shapes, seed: int):
    """He-normal kernels, BatchNorm statistics and affine parameters far from their defaults."""
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = jax.tree_util.keystr(path, simple=True, separator="/")
        if name.endswith("kernel"):
            return rng.normal(0.0, np.sqrt(2.0 / np.prod(leaf.shape[:-1])), leaf.shape)
        if name.endswith("mean"):
            return rng.normal(0.0, 0.3, leaf.shape)
        if name.endswith("var"):
            return rng.uniform(0.3, 3.0, leaf.shape)
        if name.endswith("scale"):
            return rng.uniform(0.5, 1.5, leaf.shape)
        return rng.normal(0.0, 0.1, leaf.shape)

    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), jax.tree_util.tree_map_with_path(draw, shapes))


@pytest.fixture(scope="module")
def families():
    """arch -> (module, variables, images, eval-mode predictions)."""
    images = np.random.default_rng(0).random((3, SIZE[1], SIZE[0], 3), dtype=np.float32)
    out = {}
    for k, arch in enumerate(baselines.ARCHS):
        module = baselines.build(arch, CONFIG)
        variables = perturbed(baselines.param_shapes(module, SIZE), k)
        pred = np.asarray(jax.jit(functools.partial(baselines.apply_eval, module))(variables, images))
        out[arch] = (module, variables, images, pred)
    return out


@pytest.mark.parametrize("arch", list(baselines.ARCHS))
def test_output_is_the_grid_and_finite(families, arch):
    _, _, images, pred = families[arch]
    assert pred.shape == (len(images), *GRID, 5)
    assert np.isfinite(pred).all()
    assert pred.std() > 0.1  # not a dead network
    assert not np.allclose(pred[0], pred[1])  # depends on the image


@pytest.mark.parametrize("arch", list(baselines.ARCHS))
def test_parameter_count_is_the_papers(arch):
    module = baselines.build(arch, CONFIG)
    counts = baselines.count_params(baselines.param_shapes(module, SIZE))
    paper = baselines.ARCHS[arch].paper_params
    assert abs(counts["params"] / paper - 1) <= baselines.PARAM_TOLERANCE, (arch, counts, paper)
    assert counts["batch_stats"] > 0  # BatchNorm, handled as GateNet's


def test_counts_are_the_documented_ones():
    """The counts the family docstrings quote (a change of architecture must update them)."""
    want = {"gatenet": 31_356, "adrnet-mod": 2_429_052, "bb-mod": 463_644, "morales-mod": 1_046_812,
            "darknet-mod": 8_198_604}
    got = {a: baselines.count_params(baselines.param_shapes(baselines.build(a, CONFIG), SIZE))["params"]
           for a in baselines.ARCHS}
    assert got == want


def test_gatenet_through_the_registry_is_gatejax_model():
    """Same variables from the same key, and the same eval / train / BatchNorm-moment outputs."""
    config = TrainConfig(grid=(2, 3), image_size=(64, 48), filters=(8, 8, 8, 8))
    module = baselines.build("gatenet", config)
    rng = jax.random.PRNGKey(3)
    got = baselines.init_variables(module, rng, config.image_size)
    want = model.init_variables(rng, config.grid, config.image_size, config.filters)
    jax.tree_util.tree_map(np.testing.assert_array_equal, got, want)
    x = np.random.default_rng(1).random((2, 48, 64, 3), dtype=np.float32)

    @jax.jit
    def registry(v, images):
        return (baselines.apply_eval(module, v, images), baselines.apply_train(module, v, images),
                baselines.batch_moments(module, v, images))

    @jax.jit
    def reference(v, images):
        return (model.apply_eval(v, images, config.grid), model.apply_train(v, images, config.grid),
                model.batch_moments(v, images, config.grid))

    jax.tree_util.tree_map(functools.partial(np.testing.assert_allclose, atol=1e-6), registry(got, x),
                           reference(want, x))


def test_layers_are_named_for_the_l2_penalty(families):
    """Every kernel and bias sits in a top-level conv*/head layer, BatchNorm in bn*: the train
    step's L2 penalty covers exactly the weights, as for GateNet."""
    for arch, (_, variables, _, _) in families.items():
        for name, layer in variables["params"].items():
            assert name.startswith(("conv", "head", "bn")), (arch, name)
            assert set(layer) <= ({"kernel", "bias"} if not name.startswith("bn") else {"scale", "bias"}), (arch, name)


def test_unknown_arch_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown arch 'resnet'.*darknet-mod"):
        baselines.build("resnet", CONFIG)


@pytest.mark.parametrize("arch", list(baselines.ARCHS))
def test_onnx_export_matches_onnxruntime(families, arch):
    from gatejax import onnx_export as ex
    from gatejax.detectors.baselines import onnx as bonnx

    module, variables, images, pred = families[arch]
    m = bonnx.convert(arch, variables, CONFIG)
    assert ex.graph_problems(m, GRID, SIZE) == []
    assert ex.read_metadata(m)["gatejax.family"] == arch
    got = ex.run_onnx(ex.session(m), images)
    assert got.shape == pred.shape
    np.testing.assert_allclose(got, pred, atol=ATOL, rtol=0)


def test_table1_script_prints_and_writes_the_counts(tmp_path, capsys):
    import json

    from experiments import table1

    out = tmp_path / "t" / "table1.json"
    assert table1.main(["--params-only", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert [r["arch"] for r in doc["families"]] == list(baselines.ARCHS)
    for r in doc["families"]:
        assert f"{r['params']:,}" in printed and r["within_tolerance"]
    assert doc["image_size"] == list(SIZE) and doc["grid"] == list(GRID)
    assert table1.main(["--runs", "bb-mod"]) == 2  # a run without its folder: a one-line error
    assert "expected NAME=RUN_DIR" in capsys.readouterr().err
    assert table1.main(["--params-only", "--size", "40x30"]) == 2
    assert "too small" in capsys.readouterr().err
