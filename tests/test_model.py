"""GateNet architecture: output shapes, parameter counts, pooling, BatchNorm modes."""

from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.detectors.gatenet import model
from tests._checkpoints import perturbed_variables


def shapes(rng, grid, image_size):
    """Variable shapes without computing them."""
    return jax.eval_shape(partial(model.init_variables, grid=grid, image_size=image_size), rng)


def expected_params(grid, image_size, filters=(16, 32, 16, 16, 16, 16), skip_pools=0):
    """Closed-form count from the REFERENCE.md architecture (conv + BN scale/offset + head)."""
    c_in, total = 3, 0
    for f in filters:
        total += 3 * 3 * c_in * f + f + 2 * f
        c_in = f
    w, h = image_size
    for _ in range(len(filters) - 1 - skip_pools):
        w, h = w // 2, h // 2
    rows, cols = grid
    return total + (h * w * filters[-1] + 1) * rows * cols * 5


def assert_fastconv_matches_flax(variables, images, grid):
    """fastconv's eval and train passes equal the Flax model's (outputs, BatchNorm statistics);
    returns the Flax eval output. Each pass jitted: one compile each instead of one per eager op."""
    from gatejax.detectors.gatenet import fastconv

    run = lambda fn: jax.jit(fn, static_argnums=2)(variables, images, grid)  # noqa: E731
    ref = run(model.apply_eval)
    np.testing.assert_allclose(run(fastconv.apply_eval), ref, rtol=2e-4, atol=2e-4)
    pred, stats = run(model.apply_train)
    pred_f, stats_f = run(fastconv.apply_train)
    np.testing.assert_allclose(pred_f, pred, rtol=2e-4, atol=2e-4)
    for a, b in zip(jax.tree_util.tree_leaves(stats_f), jax.tree_util.tree_leaves(stats)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    return ref


def test_gatenet_3x4_160x120_has_31356_trainable_parameters():
    variables = shapes(jax.random.PRNGKey(0), (3, 4), (160, 120))
    assert model.count_params(variables["params"]) == 31_356
    # BatchNorm running mean + variance: 2 * (16 + 32 + 4 * 16)
    assert model.count_params(variables["batch_stats"]) == 224
    assert variables["params"]["head"]["kernel"].shape == (3 * 5 * 16, 3 * 4 * 5)


@pytest.mark.parametrize(
    "grid,image_size", [((3, 4), (160, 120)), ((6, 8), (160, 120)), ((1, 1), (80, 60)), ((2, 5), (96, 64))]
)
def test_output_shape_and_parameter_count(grid, image_size):
    variables = shapes(jax.random.PRNGKey(1), grid, image_size)
    assert model.count_params(variables["params"]) == expected_params(grid, image_size)
    w, h = image_size
    images = jax.ShapeDtypeStruct((2, h, w, 3), jnp.float32)
    assert jax.eval_shape(partial(model.apply_eval, grid=grid), variables, images).shape == (2, *grid, 5)
    pred, stats = jax.eval_shape(partial(model.apply_train, grid=grid), variables, images)
    assert pred.shape == (2, *grid, 5)
    assert jax.tree_util.tree_structure(stats) == jax.tree_util.tree_structure(variables["batch_stats"])


@pytest.mark.parametrize("filters", [(16, 32, 32, 64, 64, 64), (8, 12, 8, 8)])  # wider; shallower, odd widths
def test_wider_and_shallower_variants_read_their_filters_from_the_variables(filters):
    """init_variables builds any widths/depth; apply_* and fastconv take them from the variables.
    (init_variables' tree, traced by eval_shape, with numpy-drawn values: its initialisers, a
    program of their own per width, are test_initialisation_is_he_normal_with_zero_biases's.)"""

    size = (96, 64)
    variables = perturbed_variables((2, 3), 2, size, filters)
    assert model.filters_of(variables) == filters
    assert model.count_params(variables["params"]) == expected_params((2, 3), size, filters)
    assert model.count_params(variables["batch_stats"]) == 2 * sum(filters)
    images = jnp.asarray(np.random.default_rng(3).uniform(size=(3, 64, 96, 3)), jnp.float32)
    assert assert_fastconv_matches_flax(variables, images, (2, 3)).shape == (3, 2, 3, 5)
    moments = model.batch_moments(variables, images, (2, 3))
    assert jax.tree_util.tree_structure(moments) == jax.tree_util.tree_structure(variables["batch_stats"])


@pytest.mark.parametrize("skip,map_hw", [(1, (7, 10))])  # 2 and more: the same code path, a bigger head
def test_skipped_poolings_give_a_finer_last_map_read_back_from_the_head(skip, map_hw):
    """skip_pools leaves out the last poolings; every apply reads it from the head's fan-in."""

    size = (160, 120)
    variables = perturbed_variables((3, 4), 4, size, skip_pools=skip)  # init_variables' tree, numpy values
    assert variables["params"]["head"]["kernel"].shape == (map_hw[0] * map_hw[1] * 16, 60)
    assert model.count_params(variables["params"]) == expected_params((3, 4), size, skip_pools=skip)
    assert model.skip_pools_of(variables, size) == skip
    images = jnp.asarray(np.random.default_rng(5).uniform(size=(2, 120, 160, 3)), jnp.float32)
    assert_fastconv_matches_flax(variables, images, (3, 4))
    with pytest.raises(ValueError, match="fits no pooling"):  # a head of another input size
        model.skip_pools_of(variables, (96, 64))


@pytest.mark.parametrize("skip", [-1, 6, 1.0, True])
def test_bad_skip_pools_are_rejected(skip):
    from gatejax.detectors.gatenet.train import TrainConfig

    with pytest.raises(ValueError, match="skip_pools"):
        TrainConfig(skip_pools=skip)


@pytest.mark.parametrize("filters", [(), (16, 0), (16, -2), (16, 1.5), ("a",)])
def test_bad_filters_are_rejected(filters):
    with pytest.raises(ValueError, match="filters"):
        model.init_variables(jax.random.PRNGKey(0), (3, 4), (160, 120), filters)


def test_too_small_input_is_rejected():
    with pytest.raises(ValueError, match="too small"):
        model.init_variables(jax.random.PRNGKey(0), (3, 4), (16, 16))


@pytest.mark.parametrize("shape", [(2, 8, 10, 3), (1, 7, 9, 4), (3, 15, 20, 2)])
def test_max_pool_matches_flax_valid_pooling(shape):
    x = np.random.default_rng(2).normal(size=shape).astype(np.float32)
    np.testing.assert_array_equal(
        model.max_pool_2x2(x), nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID")
    )


@pytest.fixture(scope="module")
def variables_80x60():
    return model.init_variables(jax.random.PRNGKey(3), (3, 4), (80, 60))


def test_eval_mode_is_per_sample_and_train_mode_uses_batch_statistics(variables_80x60):
    grid, variables = (3, 4), variables_80x60
    images = jnp.asarray(np.random.default_rng(4).uniform(size=(4, 60, 80, 3)), jnp.float32)
    apply_eval = jax.jit(model.apply_eval, static_argnums=2)
    apply_train = jax.jit(model.apply_train, static_argnums=2)
    full = apply_eval(variables, images, grid)
    first = apply_eval(variables, images[:1], grid)
    np.testing.assert_allclose(full[:1], first, rtol=1e-5, atol=1e-5)
    # Train mode normalises with the batch statistics, so the batch changes sample 0's output,
    # and it moves the running statistics away from their initial values.
    t_full, stats = apply_train(variables, images, grid)
    t_pair, _ = apply_train(variables, images[:2], grid)
    assert not np.allclose(t_full[:1], t_pair[:1], atol=1e-4)
    assert not np.allclose(stats["bn0"]["mean"], variables["batch_stats"]["bn0"]["mean"])


def test_initialisation_is_he_normal_with_zero_biases(variables_80x60):
    conv1 = variables_80x60["params"]["conv1"]
    fan_in = 3 * 3 * 16
    std = float(np.std(conv1["kernel"]))
    assert 0.7 * np.sqrt(2 / fan_in) < std < 1.1 * np.sqrt(2 / fan_in)
    assert np.all(np.asarray(conv1["bias"]) == 0)
