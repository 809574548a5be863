"""gatejax.training.onednn.fused: whole train blocks through oneDNN compute what fastconv's XLA blocks do.

Every test needs the backend and skips, with the reason, where it cannot be built (fails
instead under ``GATEJAX_REQUIRE_ONEDNN=1``: ``tests/conftest.py``).
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.detectors.gatenet import fastconv
from gatejax.detectors.gatenet import train as T
from gatejax.training import onednn
from gatejax.training.onednn import fused
from tests import _fast_compile

# GateNet's blocks at the 160x120 input (H, W, Cin, Cout, pool), then odd sizes
LAYERS = [(120, 160, 3, 16, True), (60, 80, 16, 32, True), (30, 40, 32, 16, True), (15, 20, 16, 16, True),
          (7, 10, 16, 16, True), (3, 5, 16, 16, False)]
ODD = [(37, 29, 3, 16, True), (29, 37, 5, 7, True), (9, 7, 33, 17, False), (2, 3, 1, 4, True), (5, 1, 4, 2, False),
       (3, 3, 2, 3, True)]


@pytest.fixture(autouse=True)
def _drawn_gatenet_init(monkeypatch):
    """GateNet's fresh variables drawn with numpy in every test here (tests/_fast_compile.py): each
    test compares two computations on the same weights, none the real init's values, and the init
    is a program of seconds of CPU per configuration."""
    _fast_compile.patch_gatenet_init_drawn(monkeypatch)


@pytest.fixture(scope="module")
def backend(onednn_backend):
    """The backend's description; skips, or fails under GATEJAX_REQUIRE_ONEDNN, where it cannot be
    built (tests/conftest.py)."""
    return onednn_backend


def rel_err(a, b):
    """max |a - b| / max |b| (float64)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


def xla_block(x, kernel, bias, scale, shift, pool):
    """fastconv's block on XLA (the reference)."""
    y = fastconv._conv(x, kernel) + bias
    mean, var = fastconv._moments(y)
    out = fastconv.bn_relu_train(y, scale, shift, mean, var)
    return (fastconv.max_pool_2x2(out) if pool else out), jax.lax.stop_gradient(mean), jax.lax.stop_gradient(var)


def block_inputs(n, h, w, ci, co, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(rng.standard_normal(s), jnp.float32)
    x = f(n, h, w, ci)
    kernel = f(3, 3, ci, co) * np.sqrt(2 / (9 * ci))  # He-normal, as the model's init
    bias, scale, shift = f(co) * 0.5, 1 + 0.3 * f(co), 0.3 * f(co)
    return x, kernel, bias, scale, shift


def outputs_and_grads(block, args, pool, cotangent):
    def f(x, kernel, bias, scale, shift):
        out, mean, var = block(x, kernel, bias, scale, shift, pool)
        return jnp.sum(out * cotangent), (out, mean, var)

    grads, outs = jax.jit(jax.grad(f, argnums=(0, 1, 2, 3, 4), has_aux=True))(*args)
    return outs, grads


def custom_calls(fn, *args) -> dict[str, int]:
    text = jax.jit(fn).lower(*args).as_text()
    names = ["bn_relu_pool_fwd", "bn_relu_pool_bwd", "conv_fwd", "conv_bwd_data", "conv_bwd_weights"]
    return {k: text.count(f"custom_call @gatejax_onednn_{k}") for k in names}


# ----------------------------------------------------------------------------- same math


@pytest.mark.parametrize("shape", LAYERS + ODD, ids=lambda s: "x".join(map(str, s[:4])) + ("-pool" if s[4] else ""))
def test_block_outputs_statistics_and_gradients_equal_xla(backend, shape):
    h, w, ci, co, pool = shape
    args = block_inputs(2, h, w, ci, co, seed=h * 100 + w)
    out_shape = (2, h // 2, w // 2, co) if pool else (2, h, w, co)
    cot = jnp.asarray(np.random.default_rng(1).standard_normal(out_shape), jnp.float32)
    (out, mean, var), grads = outputs_and_grads(onednn.block_train, args, pool, cot)
    (r_out, r_mean, r_var), r_grads = outputs_and_grads(xla_block, args, pool, cot)
    assert out.shape == r_out.shape == out_shape and out.dtype == jnp.float32
    # the variance: oneDNN's E[(y - m)^2] against Flax's E[y^2] - m^2 (float32 cancellation)
    assert rel_err(out, r_out) <= 1e-4, rel_err(out, r_out)
    np.testing.assert_allclose(mean, r_mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(var, r_var, rtol=1e-4, atol=1e-6)
    for name, g, r in zip(("x", "kernel", "bias", "scale", "shift"), grads, r_grads):
        if name == "bias":
            # zero in exact arithmetic before a train-mode BatchNorm: exactly zero here, XLA's
            # round-off of the kernel gradient's scale
            assert np.all(np.asarray(g) == 0)
            assert float(jnp.max(jnp.abs(r))) <= 1e-4 * float(jnp.max(jnp.abs(r_grads[1])))
            continue
        assert rel_err(g, r) <= 1e-4, (name, rel_err(g, r))
    calls = custom_calls(lambda *a: outputs_and_grads(onednn.block_train, a, pool, cot), *args)
    assert calls == {"bn_relu_pool_fwd": 1, "bn_relu_pool_bwd": 1, "conv_fwd": 1, "conv_bwd_data": 1,
                     "conv_bwd_weights": 1}


def test_bn_relu_pool_alone_equals_xla(backend):
    rng = np.random.default_rng(3)
    y = jnp.asarray(rng.standard_normal((3, 37, 29, 6)) * 2 + 1, jnp.float32)
    scale, shift = jnp.asarray(rng.uniform(0.5, 1.5, 6), jnp.float32), jnp.asarray(rng.standard_normal(6), jnp.float32)
    for pool in (True, False):
        def ref(y, scale, shift):
            mean, var = fastconv._moments(y)
            out = fastconv.bn_relu_train(y, scale, shift, mean, var)
            return (fastconv.max_pool_2x2(out) if pool else out), mean, var

        got = jax.jit(onednn.bn_relu_pool, static_argnums=3)(y, scale, shift, pool)
        want = ref(y, scale, shift)
        for a, b in zip(got, want):
            assert a.shape == b.shape and rel_err(a, b) <= 1e-5
        cot = jnp.asarray(rng.standard_normal(want[0].shape), jnp.float32)
        g = jax.grad(lambda *a: jnp.sum(onednn.bn_relu_pool(*a, pool)[0] * cot), argnums=(0, 1, 2))(y, scale, shift)
        r = jax.grad(lambda *a: jnp.sum(ref(*a)[0] * cot), argnums=(0, 1, 2))(y, scale, shift)
        # with pool, the dropped last row (37 rows -> 18 windows) gets no cotangent from the pool
        # but BatchNorm's mean/variance terms: equal only if oneDNN zeroes it as XLA does
        for a, b in zip(g, r):
            assert rel_err(a, b) <= 1e-5


def test_unsupported_shapes_run_xla_blocks(backend):
    # pooling a map under 2x2: XLA's block (no BatchNorm custom call), still the same values
    args = block_inputs(2, 1, 6, 3, 4)
    out, mean, var = jax.jit(onednn.block_train, static_argnums=5)(*args, True)
    ref = xla_block(*args, True)
    assert out.shape == (2, 0, 3, 4)
    for a, b in zip((out, mean, var), ref):
        assert a.shape == b.shape
    np.testing.assert_allclose(mean, ref[1], rtol=1e-5, atol=1e-6)
    assert not fused.supported((2, 1, 6, 4), True) and fused.supported((2, 2, 2, 4), True)
    assert custom_calls(lambda *a: onednn.block_train(*a, True), *args)["bn_relu_pool_fwd"] == 0


def test_whole_train_pass_equals_fastconv_on_an_odd_input(backend):
    # 75x45: every map odd somewhere (45 -> 22 -> 11 -> 5 -> 2, 75 -> 37 -> 18 -> 9 -> 4); one
    # pooling skipped: pooled blocks, then two unpooled ones at 2x4 (the whole pass without the skip
    # runs the same fused blocks, one pooling more: the pooled odd maps are the block tests')
    grid, skip_pools = (1, 2), 1
    from gatejax.detectors.gatenet import model

    v = model.init_variables(jax.random.PRNGKey(0), grid, (75, 45), skip_pools=skip_pools)
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.uniform(size=(3, 45, 75, 3)), jnp.float32)
    t = jnp.asarray(rng.standard_normal((3, *grid, 5)), jnp.float32)

    def grads(apply):
        def f(p):
            pred, stats = apply({"params": p, "batch_stats": v["batch_stats"]}, x, grid)
            return jnp.sum(jnp.square(pred - t)), (pred, stats)

        return jax.jit(jax.grad(f, has_aux=True))(v["params"])

    g_ref, (p_ref, s_ref) = grads(fastconv.apply_train)
    g_new, (p_new, s_new) = grads(fused.apply_train)
    assert rel_err(p_new, p_ref) < 1e-4
    for a, b in zip(jax.tree_util.tree_leaves(s_new), jax.tree_util.tree_leaves(s_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    for name in g_ref:
        for key, b in g_ref[name].items():
            if name.startswith("conv") and key == "bias":
                assert np.all(np.asarray(g_new[name][key]) == 0)
                continue
            assert rel_err(g_new[name][key], b) < 1e-4, (name, key, rel_err(g_new[name][key], b))


# ----------------------------------------------------------------------------- jit, vmap, donation


def test_vmap_over_blocks_equals_a_loop(backend):
    xs, ks, bs, ss, hs = zip(*[block_inputs(2, 9, 11, 3, 5, seed=s) for s in range(3)])
    xs, ks, bs, ss, hs = map(jnp.stack, (xs, ks, bs, ss, hs))
    block = lambda x, k, b, s, h: onednn.block_train(x, k, b, s, h, True)
    got = jax.jit(jax.vmap(block))(xs, ks, bs, ss, hs)
    want = [xla_block(xs[i], ks[i], bs[i], ss[i], hs[i], True) for i in range(3)]
    for j in range(3):
        assert rel_err(got[j], jnp.stack([w[j] for w in want])) <= 1e-5
    # shared weights (in_axes None), and per-example gradients (the backward under vmap)
    shared = jax.vmap(block, in_axes=(0, None, None, None, None))(xs, ks[0], bs[0], ss[0], hs[0])
    assert rel_err(shared[0], jnp.stack([xla_block(xs[i], ks[0], bs[0], ss[0], hs[0], True)[0] for i in range(3)])) <= 1e-5

    def loss(blk):
        return lambda x, k, s, h: jnp.sum(jnp.sin(blk(x, k, bs[0], s, h)[0]))

    g = jax.jit(jax.vmap(jax.grad(loss(block), argnums=(0, 1, 2, 3))))(xs, ks, ss, hs)
    r = jax.vmap(jax.grad(loss(lambda *a: xla_block(*a, True)), argnums=(0, 1, 2, 3)))(xs, ks, ss, hs)
    for a, b in zip(g, r):
        assert a.shape == b.shape and rel_err(a, b) <= 1e-4


def test_buffer_donation(backend):
    # (the train steps below donate their state too); no pool: the result can take x's buffer
    args = block_inputs(2, 8, 10, 4, 4)
    expected = np.asarray(xla_block(*args, False)[0])
    step = jax.jit(lambda x, *p: onednn.block_train(x, *p, False)[0] + 1.0, donate_argnums=(0,))
    x = jnp.array(args[0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = step(x, *args[1:])
    assert x.is_deleted()
    assert rel_err(out - 1.0, expected) <= 1e-5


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
    monkeypatch.delenv(fused.ENV, raising=False)
    batch = _batch(4)
    states, metrics = {}, {}
    for conv_backend in T.CONV_BACKENDS:
        config = T.TrainConfig(image_size=(64, 48), batch_size=4, kernels="fastconv", conv_backend=conv_backend)
        state = T.create_train_state(jax.random.PRNGKey(3), config, 10)
        if conv_backend == "onednn":
            calls = custom_calls(lambda s, b: T._train_step(s, b), state, batch)
            # six blocks; input gradients of five (not the images')
            assert calls == {"bn_relu_pool_fwd": 6, "bn_relu_pool_bwd": 6, "conv_fwd": 6, "conv_bwd_data": 5,
                             "conv_bwd_weights": 6}
        history = []
        for _ in range(3):
            state, m = T.train_step(state, batch)  # donates the state
            history.append(float(m["loss"]))
        states[conv_backend], metrics[conv_backend] = state, history
    np.testing.assert_allclose(metrics["onednn"], metrics["xla"], rtol=1e-4)
    assert metrics["xla"][2] != metrics["xla"][0]
    a, b = states["onednn"], states["xla"]
    for name in b.params:
        for key in b.params[name]:
            if name.startswith("conv") and key == "bias":
                continue  # XLA's Adam moves it by round-off, ours by weight decay only (zero gradient)
            np.testing.assert_allclose(a.params[name][key], b.params[name][key], rtol=0, atol=1e-4,
                                       err_msg=f"{name}/{key}")
    # the running means include the conv biases, which XLA's Adam moved by round-off (<= 3 lr)
    for x, y in zip(jax.tree_util.tree_leaves(a.batch_stats), jax.tree_util.tree_leaves(b.batch_stats)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-4)


def test_environment_switch_keeps_only_the_convolutions(backend, monkeypatch):
    monkeypatch.setenv(fused.ENV, "0")
    assert not onednn.fused_blocks()
    config = T.TrainConfig(image_size=(64, 48), batch_size=2, kernels="fastconv", conv_backend="onednn")
    state = T.create_train_state(jax.random.PRNGKey(0), config, 10)
    calls = custom_calls(lambda s, b: T._train_step(s, b), state, _batch(2))
    assert calls["bn_relu_pool_fwd"] == 0 and calls["conv_fwd"] == 6
    monkeypatch.setenv(fused.ENV, "1")
    assert onednn.fused_blocks()


def test_vmapped_train_steps_of_stacked_configs_match_per_config_steps(backend, monkeypatch):
    from gatejax.training import parallel

    monkeypatch.delenv(fused.ENV, raising=False)
    batch = _batch(2)
    configs = [T.TrainConfig(image_size=(64, 48), batch_size=2, kernels="fastconv", conv_backend="onednn", seed=s,
                             learning_rate=lr) for s, lr in ((0, 1e-3), (1, 3e-3))]
    singles = [T.create_train_state(jax.random.PRNGKey(c.seed), c, 10) for c in configs]
    stacked = parallel.stack(singles)
    step = jax.jit(jax.vmap(lambda s, b: T._train_step(s, b), in_axes=(0, None)))
    assert "gatejax_onednn_bn_relu_pool_fwd" in step.lower(stacked, batch).as_text()
    one = jax.jit(lambda s, b: T._train_step(s, b))
    for _ in range(2):
        stacked, m = step(stacked, batch)
        singles, ms = zip(*[one(s, batch) for s in singles])
        np.testing.assert_allclose(np.asarray(m["loss"]), [float(x["loss"]) for x in ms], rtol=1e-5)
    for i, single in enumerate(singles):
        for name in single.params:
            for key in single.params[name]:
                np.testing.assert_allclose(stacked.params[name][key][i], single.params[name][key], rtol=0, atol=1e-4,
                                           err_msg=f"config {i} {name}/{key}")
