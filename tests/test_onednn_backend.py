"""gatejax.training.onednn: oneDNN's convolutions as XLA custom calls compute what XLA's convolution does.

Tests marked by the ``backend`` fixture skip, with the reason, where the backend cannot be
built (no oneDNN, no compiler, a failed compile), and fail there instead under
``GATEJAX_REQUIRE_ONEDNN=1`` (``.ci/run``; ``tests/conftest.py``); the rest run everywhere.
"""

import argparse
import dataclasses
import os
import subprocess
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from gatejax import cli
from gatejax.detectors.gatenet import model
from gatejax.detectors.gatenet import train as T
from gatejax.training import onednn
from gatejax.training.onednn import build as B
from gatejax.training.onednn import conv as C
from tests import _fast_compile
from tests._checkpoints import perturbed_variables

DN = ("NHWC", "HWIO", "NHWC")
# GateNet's six convs at the 160x120 input (H, W, Cin, Cout), then odd sizes
LAYERS = [(120, 160, 3, 16), (60, 80, 16, 32), (30, 40, 32, 16), (15, 20, 16, 16), (7, 10, 16, 16), (3, 5, 16, 16)]
ODD = [(7, 9, 5, 5), (7, 9, 5, 3), (1, 1, 1, 1), (2, 3, 1, 7), (5, 1, 4, 2), (9, 7, 33, 17)]


@pytest.fixture(autouse=True)
def _drawn_gatenet_init(monkeypatch):
    """GateNet's fresh variables drawn with numpy in every test here (tests/_fast_compile.py): each
    test compares two computations on the same weights, none the real init's values, and the init
    is a program of several seconds of CPU per configuration."""
    _fast_compile.patch_gatenet_init_drawn(monkeypatch)


@pytest.fixture(scope="module")
def backend(onednn_backend):
    """The backend's description; skips, or fails under GATEJAX_REQUIRE_ONEDNN, where it cannot be
    built (tests/conftest.py)."""
    return onednn_backend


def xla_conv(x, w):
    return lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=DN)


def rel_err(a, b):
    """max |a - b| / max |b| (float64)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


def random_inputs(n, h, w, ci, co, seed=0):
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.standard_normal((n, h, w, ci)), jnp.float32)
    k = jnp.asarray(rng.standard_normal((3, 3, ci, co)), jnp.float32)
    dy = jnp.asarray(rng.standard_normal((n, h, w, co)), jnp.float32)
    return x, k, dy


def conv_and_grads(fn, x, k, dy):
    y, vjp = jax.vjp(fn, x, k)
    dx, dk = vjp(dy)
    return y, dx, dk


def uses_onednn(fn, *args) -> bool:
    return "gatejax_onednn_conv" in jax.jit(fn).lower(*args).as_text()


# ----------------------------------------------------------------------------- same math


@pytest.mark.parametrize("shape", LAYERS + ODD, ids=lambda s: "x".join(map(str, s)))
def test_forward_and_gradients_equal_xla(backend, shape):
    h, w, ci, co = shape
    n = 2
    x, k, dy = random_inputs(n, h, w, ci, co, seed=h * 1000 + ci)
    ref = jax.jit(lambda x, k, dy: conv_and_grads(xla_conv, x, k, dy))(x, k, dy)
    got = jax.jit(lambda x, k, dy: conv_and_grads(onednn.conv3x3, x, k, dy))(x, k, dy)
    for name, a, b in zip(("y", "dx", "dw"), got, ref):
        assert a.shape == b.shape and a.dtype == jnp.float32, name
        # forward and input gradient sum 9 * Cin (9 * Cout) products; the weight gradient
        # sums N * H * W of them, where float32 accumulation order shows
        tol = 1e-4 if name == "dw" else 1e-5
        assert rel_err(a, b) <= tol, (name, rel_err(a, b))
    assert uses_onednn(onednn.conv3x3, x, k)


@pytest.mark.parametrize("shape", LAYERS[:3] + ODD[:4], ids=lambda s: "x".join(map(str, s)))
def test_fused_bias_relu_forward_equals_xla(backend, shape):
    h, w, ci, co = shape
    x, k, _ = random_inputs(2, h, w, ci, co, seed=7 + h)
    b = jnp.asarray(np.random.default_rng(h).standard_normal(co), jnp.float32) * 3.0  # some channels all-zero
    ref = jax.nn.relu(xla_conv(x, k) + b)
    got = jax.jit(onednn.conv3x3_bias_relu)(x, k, b)
    assert got.shape == ref.shape
    assert rel_err(got, ref) <= 1e-5
    if ref.size > 50:  # the ReLU did clip (and kept the positive part)
        assert float(jnp.min(got)) == 0.0 and 0.05 < float(jnp.mean(got == 0)) < 0.95
    assert uses_onednn(onednn.conv3x3_bias_relu, x, k, b)
    # under vmap (per-item weights and biases)
    ks, bs = jnp.stack([k, 2 * k]), jnp.stack([b, -b])
    vm = jax.vmap(onednn.conv3x3_bias_relu, in_axes=(None, 0, 0))(x, ks, bs)
    assert rel_err(vm[1], jax.nn.relu(xla_conv(x, 2 * k) - b)) <= 1e-5


def test_fastconv_eval_with_fused_onednn_blocks_matches(backend):
    from gatejax.detectors.gatenet import fastconv

    v = model.init_variables(jax.random.PRNGKey(0), (3, 4), (64, 48))
    rng = np.random.default_rng(4)  # numpy draws: each jax.random shape is a program to compile
    stats = jax.tree_util.tree_map(lambda s: s + jnp.asarray(0.1 * rng.uniform(size=s.shape), jnp.float32),
                                   v["batch_stats"])
    v = {"params": v["params"], "batch_stats": stats}
    x = jnp.asarray(rng.uniform(size=(3, 48, 64, 3)), jnp.float32)
    ref = jax.jit(lambda v, x: model.apply_eval(v, x, (3, 4)))(v, x)
    fused = lambda v, x: fastconv.apply_eval(v, x, (3, 4), conv_bias_relu=onednn.conv3x3_bias_relu)
    got = jax.jit(fused)(v, x)
    assert rel_err(got, ref) <= 1e-5
    assert jax.jit(fused).lower(v, x).as_text().count("custom_call @gatejax_onednn_conv_bias_relu") == 6


def test_by_size_sends_small_layers_to_xla_with_the_same_values(backend):
    """At batch 1 and 160x120 the first three layers (>= MIN_ONEDNN_PIXELS outputs) run in
    oneDNN, the three small ones in XLA; the pass equals the all-oneDNN one."""
    from gatejax.detectors.gatenet import fastconv
    from gatejax.training.onednn import conv as oc

    v = perturbed_variables((3, 4), 3, (160, 120))  # drawn with numpy: no init to compile
    x = jnp.asarray(np.random.default_rng(2).uniform(size=(1, 120, 160, 3)), jnp.float32)
    by_size = lambda v, x: fastconv.apply_eval(v, x, (3, 4), conv_bias_relu=onednn.conv3x3_bias_relu_by_size)
    every = lambda v, x: fastconv.apply_eval(v, x, (3, 4), conv_bias_relu=onednn.conv3x3_bias_relu)
    assert rel_err(jax.jit(by_size)(v, x), jax.jit(every)(v, x)) <= 1e-5
    assert rel_err(jax.jit(by_size)(v, x), jax.jit(lambda v, x: model.apply_eval(v, x, (3, 4)))(v, x)) <= 1e-5
    pixels = [120 * 160 // 4 ** i for i in range(6)]  # each layer's output at batch 1
    assert jax.jit(by_size).lower(v, x).as_text().count("custom_call @gatejax_onednn_conv_bias_relu") == \
        sum(p >= oc.MIN_ONEDNN_PIXELS for p in pixels) == 3


@pytest.mark.parametrize("shape", [(1, 120, 160, 3), (3, 61, 83, 5)], ids=["b1-160x120", "b3-odd"])
def test_eval_stem_equals_the_blocks_it_replaces(backend, shape):
    """One custom call for conv + bias + ReLU + 2x2 pool of several blocks equals XLA's blocks
    (odd sizes drop the last row / column as the model's pooling); under vmap; empty batch."""
    from gatejax.detectors.gatenet import fastconv

    n, h, w, c = shape
    rng = np.random.default_rng(h)
    blocks, ci = [], c
    for co in (16, 32, 16):
        k = jnp.asarray(rng.standard_normal((3, 3, ci, co)) * np.sqrt(2 / (9 * ci)), jnp.float32)
        blocks.append((k, jnp.asarray(rng.standard_normal(co) * 0.3, jnp.float32)))
        ci = co
    x = jnp.asarray(rng.uniform(0, 1, shape), jnp.float32)
    ref = x
    for k, b in blocks:
        ref = model.max_pool_2x2(jax.nn.relu(xla_conv(ref, k) + b))
    got = jax.jit(onednn.eval_stem)(x, blocks)
    assert got.shape == ref.shape == (n, h // 8, w // 8, 16)
    assert rel_err(got, ref) <= 1e-5 and float(jnp.max(got)) > 0.1
    assert rel_err(jax.jit(onednn.eval_stem)(x, blocks[:1]), model.max_pool_2x2(jax.nn.relu(xla_conv(x, blocks[0][0]) + blocks[0][1]))) <= 1e-5
    xs = jnp.stack([x, 1.0 - x])
    vm = jax.vmap(onednn.eval_stem, in_axes=(0, None))(xs, blocks)
    assert rel_err(vm[0], got) <= 1e-5 and rel_err(vm[1], onednn.eval_stem(1.0 - x, blocks)) <= 1e-5
    assert onednn.eval_stem(x[:0], blocks).shape == (0,) + ref.shape[1:]
    with pytest.raises(ValueError, match="too small"):
        onednn.eval_stem(x[:, :4, :4], blocks)
    # in the folded pass: the blocks >= MIN_ONEDNN_PIXELS in one call, the rest as before
    v = perturbed_variables((3, 4), 3, (w, h))
    f = jax.jit(lambda v, x: fastconv.apply_folded(fastconv.fold_batchnorm(v), v["params"]["head"], x, (3, 4),
                                                   onednn.conv3x3_bias_relu_by_size, onednn.eval_stem_by_size))
    xi = x[..., :3]
    assert rel_err(f(v, xi), model.apply_eval(v, xi, (3, 4))) <= 1e-5
    hlo = f.lower(v, xi).as_text()
    assert hlo.count("custom_call @gatejax_onednn_eval_stem") == 1


def test_not_a_copy_of_the_input(backend):
    # a wrong handler (say, one that returned its input or zeros) must fail the comparison
    x, k, dy = random_inputs(2, 7, 9, 5, 5)
    y = onednn.conv3x3(x, k)
    assert rel_err(y, xla_conv(x, k)) < 1e-5
    assert rel_err(y, x) > 0.1 and float(jnp.max(jnp.abs(y))) > 0.1
    k2 = k.at[1, 1].add(1.0)
    assert rel_err(onednn.conv3x3(x, k2), xla_conv(x, k2)) < 1e-5
    assert rel_err(onednn.conv3x3(x, k2), y) > 1e-2


def test_conv_general_dilated_routes_only_the_supported_case(backend):
    x, k, _ = random_inputs(2, 8, 6, 4, 3)
    flax_dn = lax.conv_dimension_numbers(x.shape, k.shape, DN)  # what nn.Conv passes
    for padding, dn in (("SAME", DN), ([(1, 1), (1, 1)], DN), ("SAME", flax_dn)):
        def f(x, k, padding=padding, dn=dn):
            return onednn.conv_general_dilated(x, k, (1, 1), padding, dimension_numbers=dn)

        assert uses_onednn(f, x, k)
        assert rel_err(f(x, k), xla_conv(x, k)) < 1e-5
    for strides, padding in (((2, 2), "SAME"), ((1, 1), "VALID")):
        def g(x, k, strides=strides, padding=padding):
            return onednn.conv_general_dilated(x, k, strides, padding, dimension_numbers=DN)

        assert not uses_onednn(g, x, k)
        ref = lax.conv_general_dilated(x, k, strides, padding, dimension_numbers=DN)
        np.testing.assert_array_equal(g(x, k), ref)


def test_flax_module_with_swapped_convs_matches(backend):
    v = model.init_variables(jax.random.PRNGKey(0), (3, 4), (64, 48))
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.uniform(size=(4, 48, 64, 3)), jnp.float32)
    t = jnp.asarray(rng.standard_normal((4, 3, 4, 5)), jnp.float32)

    def grads(apply):
        def f(p):
            pred, stats = apply({"params": p, "batch_stats": v["batch_stats"]}, x, (3, 4))
            return jnp.sum(jnp.square(pred - t)), (pred, stats)

        return jax.jit(jax.grad(f, has_aux=True))(v["params"])

    g_ref, (p_ref, s_ref) = grads(model.apply_train)
    g_new, (p_new, s_new) = grads(onednn.flax_apply_train)
    assert rel_err(p_new, p_ref) < 1e-5
    for a, b in zip(jax.tree_util.tree_leaves(s_new), jax.tree_util.tree_leaves(s_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    for name in g_ref:
        for key, b in g_ref[name].items():
            # conv biases: zero in exact arithmetic before a train-mode BatchNorm, round-off of
            # the layer's kernel-gradient scale in both (tests/test_speed_equivalence.py)
            scale = g_ref[name]["kernel"] if name.startswith("conv") else b
            np.testing.assert_allclose(g_new[name][key], b, rtol=1e-4, atol=1e-5 * float(jnp.max(jnp.abs(scale))),
                                       err_msg=f"{name}/{key}")
    hlo = jax.jit(lambda p: onednn.flax_apply_train({"params": p, "batch_stats": v["batch_stats"]}, x, (3, 4))[0]
                  ).lower(v["params"]).as_text()
    assert hlo.count("custom_call @gatejax_onednn_conv_fwd") == 6  # all six convs of the module


def test_corner_unet_train_step_on_onednn_matches_xla(backend, monkeypatch):
    """The corner UNet's whole train step (flip, jitter, targets, loss, Adam) with
    ``conv_backend="onednn"``: the same loss and weights as on XLA's convs, every 3x3 conv of
    the UNet (encoder, decoder with its concatenated skips) a oneDNN call, the 1x1 head XLA's.
    (A width-2 UNet of one pooling on a small input: an encoder level, the bottom, and a decoder
    level with its skip; both steps in the faster-compiling build, tests/_fast_compile.py. Its XLA
    reference there was run at XLA's default level 3 too: the weights compared here agreed within
    9e-8 relative, the oneDNN step's bit for bit.)"""
    from gatejax.detectors.corners import model as CM
    from gatejax.detectors.corners import train as CT

    _fast_compile.patch_corners(monkeypatch)
    size = (32, 24)
    rng = np.random.default_rng(3)
    batch = {"images": rng.integers(0, 255, (4, 24, 32, 3)).astype(np.uint8),
             "corners_px": rng.uniform(4, 20, (4, 2, 4, 2)).astype(np.float32),
             "corner_visible": rng.random((4, 2, 4)) < 0.8, "mask": np.array([[1, 1], [1, 0], [0, 0], [1, 1]], bool)}
    states, losses = {}, {}
    for backend_name in ("xla", "onednn"):
        tc = T.TrainConfig(batch_size=4, conv_backend=backend_name, flip_prob=0.5, brightness=0.2)
        cfg = CT.CornerConfig(depth=1, width=2, stride=1, image_size=size, train=tc)
        assert cfg.program.conv_backend == backend_name
        state = CT.create_state(jax.random.PRNGKey(0), cfg, steps_per_epoch=10)
        losses[backend_name] = []
        for _ in range(3):
            state, m = CT.train_step(state, batch)
            losses[backend_name].append(float(m["loss"]))
        states[backend_name] = state
    np.testing.assert_allclose(losses["onednn"], losses["xla"], rtol=1e-4)
    for name, layer in states["xla"].params.items():
        for key, b in layer.items():
            if key == "bias" and name != "conv_head":
                continue  # before a train-mode BatchNorm: zero gradient, Adam scales its round-off up
            assert rel_err(states["onednn"].params[name][key], b) < 1e-4, f"{name}/{key}"
    arch = CM.Arch(1, 2, 1)
    v = CM.init_variables(jax.random.PRNGKey(0), arch, size)
    x = jnp.zeros((2, 24, 32, 3), jnp.float32)
    hlo = jax.jit(lambda p: onednn.with_onednn_convs(CM.apply_train)({"params": p, "batch_stats": v["batch_stats"]},
                                                                      x, arch)[0]).lower(v["params"]).as_text()
    n3x3 = sum(1 for name, layer in v["params"].items() if name.startswith("conv") and layer["kernel"].shape[0] == 3)
    assert n3x3 == 6 and hlo.count("custom_call @gatejax_onednn_conv_fwd") == n3x3


# ----------------------------------------------------------------------------- jit, vmap, donation


def test_jit_and_eager_agree(backend):
    x, k, _ = random_inputs(3, 7, 9, 5, 4)
    np.testing.assert_array_equal(jax.jit(onednn.conv3x3)(x, k), onednn.conv3x3(x, k))


def test_vmap_over_inputs_weights_and_both(backend):
    rng = np.random.default_rng(7)
    xs = jnp.asarray(rng.standard_normal((3, 2, 7, 9, 5)), jnp.float32)
    ks = jnp.asarray(rng.standard_normal((3, 3, 3, 5, 4)), jnp.float32)
    loop = lambda xs, ks: jnp.stack([xla_conv(a, b) for a, b in zip(xs, ks)])
    both = jax.vmap(onednn.conv3x3)(xs, ks)
    assert rel_err(both, loop(xs, ks)) < 1e-5
    only_x = jax.vmap(onednn.conv3x3, in_axes=(0, None))(xs, ks[0])
    assert rel_err(only_x, loop(xs, [ks[0]] * 3)) < 1e-5
    only_k = jax.vmap(onednn.conv3x3, in_axes=(None, 0))(xs[0], ks)
    assert rel_err(only_k, loop([xs[0]] * 3, ks)) < 1e-5
    # mapped axis not in front, and two levels of vmap
    moved = jax.vmap(onednn.conv3x3, in_axes=(1, None), out_axes=1)(jnp.moveaxis(xs, 0, 1), ks[0])
    assert rel_err(moved, jnp.moveaxis(only_x, 0, 1)) < 1e-5
    nested = jax.vmap(jax.vmap(onednn.conv3x3, in_axes=(0, None)), in_axes=(0, 0))(xs.reshape(3, 2, 1, 7, 9, 5), ks)
    ref = jnp.stack([jnp.stack([xla_conv(xs[i, j:j + 1], ks[i]) for j in range(2)]) for i in range(3)])
    assert rel_err(nested, ref) < 1e-5


def test_vmap_of_gradients_per_example(backend):
    # per-example weight and input gradients (vmap of grad: the custom calls' backward under vmap)
    rng = np.random.default_rng(8)
    xs = jnp.asarray(rng.standard_normal((4, 1, 6, 5, 3)), jnp.float32)
    k = jnp.asarray(rng.standard_normal((3, 3, 3, 2)), jnp.float32)

    def loss(conv):
        return lambda x, k: jnp.sum(jnp.sin(conv(x, k)))

    g = jax.jit(jax.vmap(jax.grad(loss(onednn.conv3x3), argnums=(0, 1)), in_axes=(0, None)))(xs, k)
    r = jax.vmap(jax.grad(loss(xla_conv), argnums=(0, 1)), in_axes=(0, None))(xs, k)
    assert g[1].shape == (4, 3, 3, 3, 2)
    assert rel_err(g[0], r[0]) < 1e-5 and rel_err(g[1], r[1]) < 1e-4


def test_buffer_donation(backend):
    x, k, _ = random_inputs(2, 7, 9, 5, 5)
    expected = np.asarray(xla_conv(x, k) + 2 * x)
    step = jax.jit(lambda x, k: onednn.conv3x3(x, k) + 2 * x, donate_argnums=(0,))
    x_donated = jnp.array(x)  # a fresh buffer to give away
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "Some donated buffers were not usable" would fail here
        out = step(x_donated, k)
    assert x_donated.is_deleted()
    assert rel_err(out, expected) < 1e-5


# ----------------------------------------------------------------------------- train steps


def _batch(n, w=64, h=48):
    rng = np.random.default_rng(0)
    return {
        "images": rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8),
        "center_px": rng.uniform(0, w, (n, 2, 2)).astype(np.float32),
        "distance_m": rng.uniform(1, 5, (n, 2)).astype(np.float32),
        "yaw_rad": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        "mask": rng.uniform(size=(n, 2)) < 0.6,
    }


def test_three_train_steps_match_xla(backend, monkeypatch):
    # kernels="flax" (the module's convs swapped); fastconv's step on oneDNN, the same test with
    # its fused blocks counted, is tests/test_onednn_fused.py's. Each backend's step in
    # the faster-compiling build (tests/_fast_compile.py), on a two-layer GateNet: the first conv
    # (no input gradient) and one after it are the two cases of the swap; every layer shape's
    # parity is test_forward_and_gradients_equal_xla's. (Both backends' three steps in that build
    # were run at XLA's default level 3 too: the same losses, weights and statistics, bit for bit.)
    train_step = _fast_compile.jit(T._train_step, donate_argnums=(0,))
    batch = _batch(4)
    states, metrics = {}, {}
    for conv_backend in T.CONV_BACKENDS:
        config = T.TrainConfig(image_size=(64, 48), batch_size=4, kernels="flax", conv_backend=conv_backend,
                               filters=(8, 8))
        state = T.create_train_state(jax.random.PRNGKey(3), config, 10)
        assert state.program.conv_backend == conv_backend
        hlo = jax.jit(T._train_step).lower(state, batch).as_text()
        # forward of both layers, input grad of the second (not the images'), weight grad of both
        assert hlo.count("custom_call @gatejax_onednn_conv") == (2 + 1 + 2 if conv_backend == "onednn" else 0)
        history = []
        for _ in range(3):
            state, m = train_step(state, batch)  # donates the state
            history.append(float(m["loss"]))
        states[conv_backend], metrics[conv_backend] = state, history
    np.testing.assert_allclose(metrics["onednn"], metrics["xla"], rtol=1e-4)
    assert metrics["xla"][2] != metrics["xla"][0]  # the steps did move the weights
    a, b = states["onednn"], states["xla"]
    assert int(a.step) == int(b.step) == 3
    for name in b.params:
        for key in b.params[name]:
            if name.startswith("conv") and key == "bias":
                continue  # zero-gradient direction before a train-mode BatchNorm: Adam amplifies round-off
            # a tenth of one Adam step (lr 1e-3), as tests/test_speed_equivalence.py
            np.testing.assert_allclose(a.params[name][key], b.params[name][key], rtol=0, atol=1e-4,
                                       err_msg=f"{name}/{key}")
    for x, y in zip(jax.tree_util.tree_leaves(a.batch_stats), jax.tree_util.tree_leaves(b.batch_stats)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-4)


def test_vmapped_train_steps_of_stacked_configs_match_per_config_steps(backend, monkeypatch):
    # gatejax.training.parallel's "vmap" strategy: configurations stacked on a leading axis. The custom
    # calls loop over that axis, so the vmapped steps are each configuration's own steps (within
    # a tenth of one Adam step: the ops left to XLA round differently when batched). Not compared
    # with XLA's vmapped step: there the convs become grouped convolutions, whose layer-0 weight
    # gradient was measured ~5e-4 (relative) off XLA's own unbatched one and oneDNN's, and at
    # batch 2 Adam turns such round-off in near-zero gradients into whole-step differences.
    from gatejax.training import parallel

    # two conv layers: the stacking of the custom calls, not the depth, is under test (a smaller
    # step to compile three times: stacked, single, XLA's, each in the faster-compiling build,
    # tests/_fast_compile.py; at XLA's default level 3 the stacked, single and XLA steps gave the
    # same weights and loss bit for bit); every layer shape's parity is above
    batch = _batch(2)
    configs = [T.TrainConfig(image_size=(64, 48), batch_size=2, conv_backend="onednn", seed=s, learning_rate=lr,
                             filters=(8, 8)) for s, lr in ((0, 1e-3), (1, 3e-3))]
    singles = [T.create_train_state(jax.random.PRNGKey(c.seed), c, 10) for c in configs]
    stacked = parallel.stack(singles)
    step = _fast_compile.jit(jax.vmap(T._train_step, in_axes=(0, None)))
    assert "gatejax_onednn_conv" in step.lower(stacked, batch).as_text()
    one = _fast_compile.jit(T._train_step)
    first_xla = None
    for k in range(2):
        stacked, m = step(stacked, batch)
        losses = np.asarray(m["loss"])
        singles, ms = zip(*[one(s, batch) for s in singles])
        np.testing.assert_allclose(losses, [float(x["loss"]) for x in ms], rtol=1e-5)
        if k == 0:  # and the first step's loss is XLA's (same forward)
            xla = T.create_train_state(jax.random.PRNGKey(1), dataclasses.replace(configs[1], conv_backend="xla"), 10)
            first_xla = float(one(xla, batch)[1]["loss"])
            np.testing.assert_allclose(losses[1], first_xla, rtol=1e-5)
    assert losses[0] != losses[1]  # two different configurations
    for i, single in enumerate(singles):
        for name in single.params:
            for key in single.params[name]:
                if name.startswith("conv") and key == "bias":
                    continue  # round-off directions (the bias sums run in XLA, batched or not)
                np.testing.assert_allclose(stacked.params[name][key][i], single.params[name][key], rtol=0, atol=1e-4,
                                           err_msg=f"config {i} {name}/{key}")


def test_eval_and_export_paths_never_use_onednn(backend):
    # eval_step, BatchNorm recalibration and the ONNX export are model.apply_eval / batch_moments:
    # XLA's convolutions whatever conv_backend says
    config = T.TrainConfig(image_size=(64, 48), batch_size=2, conv_backend="onednn")
    state = T.create_train_state(jax.random.PRNGKey(0), config, 1)
    batch = _batch(2)
    assert "gatejax_onednn" not in T.eval_step.lower(state, batch).as_text()
    images = np.stack([batch["images"]] * 2)
    assert "gatejax_onednn" not in T.recalibrate_batch_stats.lower(state, images).as_text()
    assert "gatejax_onednn" not in jax.jit(lambda v, x: model.apply_eval(v, x, (3, 4))).lower(
        state.variables, jnp.zeros((1, 48, 64, 3))).as_text()


# ----------------------------------------------------------------------------- everywhere (no oneDNN needed)


def test_config_switch_is_static_and_validated():
    assert T.TrainConfig().conv_backend == "auto" and set(T.CONV_BACKEND_CHOICES) == {"auto", *T.CONV_BACKENDS}
    assert "conv_backend" in T.STATIC_FIELDS
    a, b = T.TrainConfig(conv_backend="xla"), T.TrainConfig(conv_backend="onednn")
    assert a.program != b.program and b.program.conv_backend == "onednn" and a.program.conv_backend == "xla"
    for config in (T.TrainConfig(), a, b):
        assert T.TrainConfig.from_dict(config.to_dict()) == config
    # a config saved before "auto" (with "xla", or without the field) still loads, as saved
    old = {k: v for k, v in a.to_dict().items() if k != "conv_backend"}
    assert T.TrainConfig.from_dict({**old, "conv_backend": "xla"}) == a
    assert T.TrainConfig.from_dict(old).conv_backend == "auto"
    with pytest.raises(ValueError, match="conv_backend"):
        T.TrainConfig(conv_backend="mkl")
    with pytest.raises(ValueError, match="conv_backend"):
        T.resolve_conv_backend("mkl")
    # the generated command-line flag
    ap = argparse.ArgumentParser()
    cli.add_config_arguments(ap)
    args = ap.parse_args(["--conv-backend", "onednn"])
    assert cli.make_config(None, **cli.config_overrides(args)).conv_backend == "onednn"
    assert cli.make_config(None, **cli.config_overrides(ap.parse_args([]))).conv_backend == "auto"
    with pytest.raises(cli.UsageError, match="--conv-backend"):
        cli.make_config(None, conv_backend="mkl")


def test_fallback_to_xla_with_a_warning(monkeypatch):
    monkeypatch.setattr(C, "_state", B.BackendUnavailable("no oneDNN here (test)"))
    ok, reason = onednn.availability()
    if jax.default_backend() == "cpu":
        assert not ok and reason == "no oneDNN here (test)"
    for kernels in T.KERNELS:
        with pytest.warns(onednn.UnavailableWarning, match="training with XLA's convolutions"):
            fn = T._apply_train_fn(kernels, "onednn")
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert fn is T._apply_train_fn(kernels, "xla")
    # the corner UNet's train step falls back the same way (the same one helper)
    from gatejax.detectors.corners import model as CM
    from gatejax.detectors.corners import train as CT

    with pytest.warns(onednn.UnavailableWarning, match="training with XLA's convolutions"):
        assert CT._apply_train_fn("onednn") is CM.apply_train
    # and a train step with the switch on still trains, on XLA (batch 3: a program no other test
    # traced, so jit's trace cache cannot hand back a step traced while the backend was there)
    config = T.TrainConfig(image_size=(64, 48), batch_size=3, conv_backend="onednn")
    state = T.create_train_state(jax.random.PRNGKey(0), config, 1)
    with pytest.warns(onednn.UnavailableWarning):
        assert "gatejax_onednn" not in jax.jit(T._train_step).lower(state, _batch(3)).as_text()


def test_auto_is_resolved_in_the_program_before_jit(monkeypatch):
    """``"auto"`` is oneDNN where the backend builds and loads, XLA otherwise, already in the
    static Program (GateNet's and the corner UNet's), so jit compiles for the backend that runs."""
    from gatejax.detectors.corners import train as CT

    ok, why = onednn.availability()
    chosen = "onednn" if ok else "xla"
    assert T.conv_backend_choice("auto") == (chosen, why) and T.conv_backend_choice("xla")[0] == "xla"
    config = T.TrainConfig(image_size=(64, 48), batch_size=2)
    assert config.conv_backend == "auto" and config.program.conv_backend == chosen
    assert config.program == dataclasses.replace(config, conv_backend=chosen).program  # one program for both
    corner = CT.CornerConfig(depth=2, width=4, image_size=(48, 40), train=T.TrainConfig(batch_size=2))
    assert corner.train.conv_backend == "auto" and corner.program.conv_backend == chosen
    state = T.create_train_state(jax.random.PRNGKey(0), config, 1)
    hlo = jax.jit(T._train_step).lower(state, _batch(2)).as_text()
    assert ("custom_call @gatejax_onednn_conv" in hlo) == ok
    line = T.conv_backend_notice(["auto"])
    assert line.startswith("conv_backend auto: " if ok else "notice: conv_backend auto: ") and why in line
    assert T.conv_backend_notice(["xla", "xla"]) is None

    # where the backend is unavailable "auto" is XLA with no warning (only "onednn" asked for warns)
    monkeypatch.setattr(C, "_state", B.BackendUnavailable("no oneDNN here (test)"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", onednn.UnavailableWarning)
        assert config.program.conv_backend == "xla" and corner.program.conv_backend == "xla"
        for kernels in T.KERNELS:
            assert T._apply_train_fn(kernels, "auto") is T._apply_train_fn(kernels, "xla")
        state = T.create_train_state(jax.random.PRNGKey(0), config, 1)
        assert "gatejax_onednn" not in jax.jit(T._train_step).lower(state, _batch(2)).as_text()
    if jax.default_backend() == "cpu":
        assert T.conv_backend_choice("auto") == ("xla", "no oneDNN here (test)")
        line = T.conv_backend_notice(["auto"])
        assert line.startswith("notice: conv_backend auto: ") and "(no oneDNN here (test))" in line
        assert "training with XLA's convolutions" in line and "\n" not in line


def test_auto_without_a_compiler_is_xla_and_says_why(tmp_path):
    """A fresh process with no C++ compiler: the default config's program is XLA's, the notice
    names the missing compiler, nothing is built and nothing warns."""
    code = ("from gatejax import train as T; c = T.TrainConfig(); "
            "print(c.program.conv_backend); print(T.conv_backend_notice([c.conv_backend]))")
    env = {**os.environ, "CXX": str(tmp_path / "no-such-compiler"), "GATEJAX_ONEDNN_CACHE": str(tmp_path / "cache")}
    env.pop("GATEJAX_ONEDNN_ROOT", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    backend, line = out.stdout.splitlines()
    assert backend == "xla"
    assert line.startswith("notice: conv_backend auto: ") and "no C++ compiler" in line and "no-such-compiler" in line
    assert "UnavailableWarning" not in out.stderr and not (tmp_path / "cache").exists()


def test_a_failed_compile_is_a_reason_remembered_and_auto_is_xla(backend, monkeypatch, tmp_path):
    """A compiler that fails: a one-line reason (its first error line), "auto" falls back to XLA,
    and the same build is not compiled again until ``rebuild=True``."""
    calls = tmp_path / "calls"
    cxx = tmp_path / "broken-c++"
    cxx.write_text('#!/bin/sh\nif [ "$1" = "--version" ]; then echo "broken-c++ 1.0"; exit 0; fi\n'
                   f'echo compile >> "{calls}"\necho "conv_ffi.cpp:1:1: error: broken on purpose (test)" >&2\nexit 1\n')
    cxx.chmod(0o755)
    monkeypatch.setenv("CXX", str(cxx))
    monkeypatch.setenv("GATEJAX_ONEDNN_CACHE", str(tmp_path / "cache"))
    with pytest.raises(B.BackendUnavailable, match="compiling csrc/.*failed: conv_ffi.cpp:1:1: error: broken") as e:
        B.build()
    assert "\n" not in str(e.value) and calls.read_text().count("compile") == 1
    assert not list((tmp_path / "cache").glob("*.so")) and len(list((tmp_path / "cache").glob("*.failed"))) == 1
    monkeypatch.setattr(C, "_state", None)  # a process that has not loaded the backend yet
    ok, reason = onednn.availability()
    assert not ok and "error: broken on purpose (test)" in reason and "an earlier build" in reason
    assert calls.read_text().count("compile") == 1  # remembered, not compiled again
    assert T.conv_backend_choice("auto") == ("xla", reason) and T.TrainConfig().program.conv_backend == "xla"
    with pytest.raises(B.BackendUnavailable, match="broken on purpose"):
        B.build(rebuild=True)
    assert calls.read_text().count("compile") == 2


def test_an_overwritten_wheel_file_is_not_that_wheels(backend, monkeypatch, tmp_path):
    """The OpenMP and SYCL wheels write the same lib/libdnnl.so.3: a file whose size is not its
    wheel's RECORD's belongs to another wheel, and the reason says so."""
    import importlib.metadata as md

    runtime, devel = next((r, d) for r, d in B.WHEELS if B._dist_file(r, "libdnnl.so.3")[0] is not None)
    real = md.distribution(runtime)

    class Shrunk:  # the runtime wheel as if its RECORD listed another size for its library
        version = real.version

        @property
        def files(self):
            out = []
            for f in real.files:
                if str(f).endswith("libdnnl.so.3"):
                    f = type(f)(str(f))
                    f.dist, f.size, f.hash = real, 1, None
                out.append(f)
            return out

    distribution = md.distribution
    monkeypatch.setattr(B.md, "distribution", lambda name: Shrunk() if name == runtime else distribution(name))
    monkeypatch.setattr(B, "WHEELS", ((runtime, devel),))
    monkeypatch.delenv("GATEJAX_ONEDNN_ROOT", raising=False)
    path, why = B._dist_file(runtime, "libdnnl.so.3")
    assert path is None and "overwritten by another oneDNN wheel" in why
    with pytest.raises(B.BackendUnavailable, match="no intact oneDNN install: .*overwritten") as e:
        B.find_onednn()
    assert "\n" not in str(e.value)


def test_a_missing_backend_skips_or_fails_as_the_environment_says(onednn_unavailable, monkeypatch):
    """tests/conftest.py's rule: a skip, a failure where GATEJAX_REQUIRE_ONEDNN is set (CI)."""
    for value, outcome in ((None, pytest.skip.Exception), ("0", pytest.skip.Exception), ("", pytest.skip.Exception),
                           ("1", pytest.fail.Exception), ("yes", pytest.fail.Exception)):
        if value is None:
            monkeypatch.delenv("GATEJAX_REQUIRE_ONEDNN", raising=False)
        else:
            monkeypatch.setenv("GATEJAX_REQUIRE_ONEDNN", value)
        with pytest.raises(outcome, match="no oneDNN here \\(test\\)") as e:
            onednn_unavailable("no oneDNN here (test)")
        assert ("GATEJAX_REQUIRE_ONEDNN is set" in str(e.value)) == (outcome is pytest.fail.Exception)


def test_missing_onednn_or_compiler_is_a_one_line_reason(monkeypatch, tmp_path):
    monkeypatch.setenv("GATEJAX_ONEDNN_ROOT", str(tmp_path / "nowhere"))
    with pytest.raises(B.BackendUnavailable, match="GATEJAX_ONEDNN_ROOT=.*no lib/libdnnl.so.3") as e:
        B.find_onednn()
    assert "\n" not in str(e.value)
    monkeypatch.setenv("CXX", "no-such-compiler-gatejax")
    with pytest.raises(B.BackendUnavailable, match="no C\\+\\+ compiler") as e:
        B.find_compiler()
    assert "\n" not in str(e.value)
    monkeypatch.delenv("GATEJAX_ONEDNN_ROOT")
    monkeypatch.setattr(B, "WHEELS", (("no-such-dist-gatejax", "no-such-devel-gatejax"),))
    with pytest.raises(B.BackendUnavailable, match="oneDNN is not installed"):
        B.find_onednn()


def test_supported_case_detection():
    x = jax.ShapeDtypeStruct((2, 8, 6, 4), jnp.float32)
    k = jax.ShapeDtypeStruct((3, 3, 4, 3), jnp.float32)
    assert C.supported(x, k, (1, 1), "SAME", dimension_numbers=DN)
    assert C.supported(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=DN)
    assert not C.supported(x, k, (2, 2), "SAME", dimension_numbers=DN)
    assert not C.supported(x, k, (1, 1), "VALID", dimension_numbers=DN)
    assert not C.supported(x, k, (1, 1), "SAME", dimension_numbers=("NCHW", "OIHW", "NCHW"))
    assert not C.supported(x, k, (1, 1), "SAME", rhs_dilation=(2, 2), dimension_numbers=DN)
    assert not C.supported(x, k, (1, 1), "SAME")  # no dimension numbers: lax's NCHW default
    assert not C.supported(x, jax.ShapeDtypeStruct((5, 5, 4, 3), jnp.float32), (1, 1), "SAME", dimension_numbers=DN)
    assert not C.supported(jax.ShapeDtypeStruct((2, 8, 6, 4), jnp.bfloat16), k, (1, 1), "SAME", dimension_numbers=DN)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from gatejax.data import splits, synthetic

    root = tmp_path_factory.mktemp("onednn") / "d"
    synthetic.generate_dataset(root, samples=24, seed=3, size=(64, 48), workers=1, progress=False)
    return splits.load_data(root, (64, 48))


@pytest.mark.parametrize("asked", ["onednn", "auto"])
def test_driver_says_the_fallback_in_one_line_and_trains_on_xla(asked, tiny_data, monkeypatch, tmp_path):
    from gatejax.detectors.gatenet import driver

    monkeypatch.setattr(C, "_state", B.BackendUnavailable("no oneDNN here (test)"))
    config = T.TrainConfig(image_size=(64, 48), batch_size=5, epochs=1, conv_backend=asked, bn_recalibration_batches=1,
                           filters=(8, 8))  # the notice and the backend recorded are under test, not the network
    logs = []
    with warnings.catch_warnings():
        warnings.simplefilter("error", onednn.UnavailableWarning)  # no second notice as a warning
        meta, = driver.train([config], tiny_data, [tmp_path / "r"], progress=False, log=logs.append)
    notices = [line for line in logs if "conv_backend" in line]
    assert len(notices) == 1 and f"conv_backend {asked}" in notices[0] and "\n" not in notices[0]
    assert "unavailable (no oneDNN here (test))" in notices[0] and "XLA's convolutions" in notices[0]
    assert meta["finished"] and np.isfinite(meta["history"][-1]["train"]["loss"])
    assert meta["conv_backend"] == "xla" and meta["config"]["conv_backend"] == asked  # what ran; what was asked


class _Stop(Exception):
    pass


@pytest.mark.parametrize("asked", ["onednn", "auto"])
def test_corner_driver_says_the_fallback_in_one_line_and_records_it(asked, tiny_data, monkeypatch, tmp_path):
    """The corner driver: one log line (XLA's convolutions and why), no warning at the trace, and
    the backend that trained in the run's segment (a one-step run of a depth-1 UNet, stopped
    after its first checkpoint; in the faster-compiling build, tests/_fast_compile.py)."""
    from gatejax.detectors.corners import checkpoint as CK
    from gatejax.detectors.corners import driver as CD
    from gatejax.detectors.corners import train as CT

    _fast_compile.patch_corners(monkeypatch)
    monkeypatch.setattr(C, "_state", B.BackendUnavailable("no oneDNN here (test)"))
    config = CT.CornerConfig(depth=1, width=2, image_size=(64, 48),
                             train=T.TrainConfig(batch_size=4, conv_backend=asked))

    def stop(step):
        raise _Stop

    logs = []
    with warnings.catch_warnings():
        warnings.simplefilter("error", onednn.UnavailableWarning)
        with pytest.raises(_Stop):
            CD.train(config, tiny_data, tmp_path / "c", 2, eval_images=4, log=logs.append, checkpoint_every=1,
                     on_step=stop)
    notices = [line for line in logs if "conv_backend" in line]
    assert notices == [T.conv_backend_notice([asked])] and "(no oneDNN here (test))" in notices[0]
    assert f"conv_backend {asked}" in notices[0] and "XLA's convolutions" in notices[0]
    _, saved, meta = CK.restore_training(tmp_path / "c" / CD.LATEST)
    assert [g["conv_backend"] for g in meta["segments"]] == ["xla"] and saved.train.conv_backend == asked


def test_checkpoints_saved_before_auto_still_load():
    """The shipped models' configs (GateNet's without the field, the corner UNet's with "xla")."""
    from gatejax.detectors.corners import checkpoint as CK
    from gatejax.detectors.gatenet import checkpoint as ck

    meta = ck.read_meta(ck.resolve("gatenet-3x4-synth40k"))
    assert "conv_backend" not in meta["config"] and ck.config_of(meta).conv_backend == "auto"
    variables, config, step, _ = CK.load("corners-unet-synth10k")
    assert config.train.conv_backend == "xla" and config.program.conv_backend == "xla" and step > 0
    assert variables["params"]
