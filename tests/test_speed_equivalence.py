"""gatejax.detectors.gatenet.fastconv computes the same outputs, BatchNorm statistics and gradients as gatejax.detectors.gatenet.model."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.detectors.gatenet import fastconv as F
from gatejax.detectors.gatenet import model
from gatejax.detectors.gatenet import train as T
from tests import _fast_compile

GRID = (3, 4)


@pytest.fixture(autouse=True)
def _drawn_gatenet_init(monkeypatch):
    """GateNet's fresh variables drawn with numpy in every test here (tests/_fast_compile.py): each
    test compares two computations on the same weights, none the real init's values, and the init
    is a program of seconds of CPU to compile."""
    _fast_compile.patch_gatenet_init_drawn(monkeypatch)


@pytest.fixture(scope="module")
def setup():
    # A small input keeps the test fast; 5 poolings need at least 32x32. The init drawn with
    # numpy (the module-scoped fixture runs before the autouse patch: patched here for itself)
    patch = pytest.MonkeyPatch()
    _fast_compile.patch_gatenet_init_drawn(patch)
    v = model.init_variables(jax.random.PRNGKey(0), GRID, (64, 48))
    patch.undo()
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.uniform(size=(8, 48, 64, 3)), jnp.float32)
    target = jnp.asarray(rng.standard_normal((8, *GRID, 5)), jnp.float32)
    # non-trivial running statistics and BN affine parameters
    stats = jax.tree_util.tree_map(lambda s: s + 0.1 * jnp.asarray(rng.uniform(size=s.shape), s.dtype), v["batch_stats"])
    params = jax.tree_util.tree_map(lambda p: p * 1.3 + 0.05, v["params"])
    return {"params": params, "batch_stats": stats}, x, target


def _grad(apply, variables, x, target):
    def f(params):
        pred, stats = apply({"params": params, "batch_stats": variables["batch_stats"]}, x, GRID)
        return jnp.sum(jnp.square(pred - target)), (pred, stats)

    return jax.jit(jax.grad(f, has_aux=True))(variables["params"])


def test_train_forward_stats_and_gradients_match(setup):
    variables, x, target = setup
    g_ref, (p_ref, s_ref) = _grad(model.apply_train, variables, x, target)
    g_new, (p_new, s_new) = _grad(F.apply_train, variables, x, target)
    np.testing.assert_allclose(p_new, p_ref, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(s_new), jax.tree_util.tree_leaves(s_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert jax.tree_util.tree_structure(g_new) == jax.tree_util.tree_structure(g_ref)
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(g_new)[0], jax.tree_util.tree_leaves(g_ref)):
        name = jax.tree_util.keystr(path[:1])[2:-2]
        if name.startswith("conv") and path[-1].key == "bias":
            # Zero in exact arithmetic (a train-mode BatchNorm follows): both versions give
            # round-off of the layer's gradient scale there.
            atol = 1e-5 * float(jnp.max(jnp.abs(g_ref[name]["kernel"])))
            np.testing.assert_allclose(a, b, rtol=0, atol=atol, err_msg=jax.tree_util.keystr(path))
        else:
            atol = 1e-5 * float(jnp.max(jnp.abs(b)))
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=atol, err_msg=jax.tree_util.keystr(path))


def test_eval_matches_with_folded_batchnorm(setup):
    variables, x, _ = setup
    ref = jax.jit(lambda v, x: model.apply_eval(v, x, GRID))(variables, x)
    new = jax.jit(lambda v, x: F.apply_eval(v, x, GRID))(variables, x)
    np.testing.assert_allclose(new, ref, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(ref))))
    # folded once, then applied (the benchmarks' batch-1 path): the same function
    folded = F.fold_batchnorm(variables)
    once = jax.jit(lambda f, h, x: F.apply_folded(f, h, x, GRID))(folded, variables["params"]["head"], x)
    np.testing.assert_allclose(once, new, rtol=0, atol=1e-6 * float(jnp.max(jnp.abs(ref))))


def test_train_step_matches_reference_step():
    config = T.TrainConfig(image_size=(64, 48), batch_size=4)
    rng = np.random.default_rng(0)
    batch = {
        "images": rng.integers(0, 256, (4, 48, 64, 3), dtype=np.uint8),
        "center_px": rng.uniform(0, 64, (4, 2, 2)).astype(np.float32),
        "distance_m": rng.uniform(1, 5, (4, 2)).astype(np.float32),
        "yaw_rad": rng.uniform(-1, 1, (4, 2)).astype(np.float32),
        "mask": np.array([[True, False], [True, True], [False, False], [True, False]]),
    }
    w = T.LossWeights()
    s_ref = T.create_train_state(jax.random.PRNGKey(3), config, 10)
    s_new = T.create_train_state(jax.random.PRNGKey(3), dataclasses.replace(config, kernels="fastconv"), 10)
    for _ in range(3):
        s_ref, m_ref = T.train_step(s_ref, batch, w)
        s_new, m_new = T.train_step(s_new, batch, w)
        np.testing.assert_allclose(float(m_new["loss"]), float(m_ref["loss"]), rtol=1e-4)
    for name in s_ref.params:
        for key in s_ref.params[name]:
            if name.startswith("conv") and key == "bias":
                continue  # zero-gradient direction: Adam amplifies round-off there (see above)
            # Adam moves every weight by ~lr = 1e-3 per step whatever the gradient's size, so
            # round-off in small gradients shows up as up to a few 1e-5 after 3 steps.
            np.testing.assert_allclose(s_new.params[name][key], s_ref.params[name][key], rtol=0, atol=1e-4,
                                       err_msg=f"{name}/{key}")
    # The running means include the conv biases, which differ by that round-off.
    for a, b in zip(jax.tree_util.tree_leaves(s_new.batch_stats), jax.tree_util.tree_leaves(s_ref.batch_stats)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


def _reshape_max_pool(x):  # the earlier formulation of gatejax.detectors.gatenet.model.max_pool_2x2
    b, h, w, c = x.shape
    x = x[:, : h // 2 * 2, : w // 2 * 2]
    return x.reshape(b, h // 2, 2, w // 2, 2, c).max(axis=(2, 4))


def test_pairwise_max_pool_matches_reshape_max_and_its_gradient():
    x = jax.random.normal(jax.random.PRNGKey(5), (2, 7, 10, 3))  # odd height: last row dropped
    np.testing.assert_array_equal(F.max_pool_2x2(x), _reshape_max_pool(x))
    np.testing.assert_array_equal(model.max_pool_2x2(x), _reshape_max_pool(x))
    g = jax.random.normal(jax.random.PRNGKey(6), (2, 3, 5, 3))
    for xs in (x, jnp.round(x), jnp.maximum(x, 0.0)):  # no ties; many ties; ties at zero
        ref = jax.vjp(_reshape_max_pool, xs)[1](g)[0]
        new = jax.vjp(F.max_pool_2x2, xs)[1](g)[0]
        if xs is x or xs.min() >= 0:
            np.testing.assert_allclose(new, ref, rtol=1e-6)
        # with integer values, 3-way ties may share differently; the total is conserved
        np.testing.assert_allclose(new.sum((1, 2)), ref.sum((1, 2)), rtol=1e-5, atol=1e-5)
