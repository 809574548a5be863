"""gatejax.detectors.corners.fused: the corner UNet's train pass on oneDNN's fused blocks computes the Flax module's.

Every test needs the backend and skips, with the reason, where it cannot be built (fails
instead under ``GATEJAX_REQUIRE_ONEDNN=1``: ``tests/conftest.py``). Tolerances are
``tests/test_onednn_fused.py``'s. The variables are drawn with numpy on the module's tree
(``jax.eval_shape`` of its init): compiling Flax's initialiser costs about 20 s of CPU here, the
rest of a test a few.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.detectors.corners import fused
from gatejax.detectors.corners import model as M
from gatejax.detectors.corners import train as CT
from gatejax.detectors.gatenet import train as T
from gatejax.training.onednn import fused as onednn_fused

SIZE = (37, 29)  # (W, H): odd at every level (29 -> 14 -> 7, 37 -> 18 -> 9)


@pytest.fixture(scope="module")
def backend(onednn_backend):
    return onednn_backend


def rel_err(a, b):
    """max |a - b| / max |b| (float64)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


def max_abs(a) -> float:
    return float(np.max(np.abs(np.asarray(a))))


def custom_calls(fn, *args) -> dict[str, int]:
    text = jax.jit(fn).lower(*args).as_text()
    return {k: text.count(f"custom_call @gatejax_onednn_{k}") for k in ("bn_relu_pool_fwd", "conv_fwd")}


def n_blocks(arch: M.Arch) -> int:
    """conv3x3 + BatchNorm + ReLU blocks: two per encoder level, two per decoder level."""
    return 2 * (arch.depth + 1) + 2 * (arch.depth - (arch.stride.bit_length() - 1))


def variables(arch: M.Arch, seed: int = 0) -> M.Variables:
    """The module's variable tree with He-normal kernels and conv biases, gammas, betas and
    running averages away from Flax's (0, 1, 0, 0 and 1) start, so every term is seen."""
    shapes = jax.eval_shape(lambda: M.init_variables(jax.random.PRNGKey(0), arch, SIZE))
    rng = np.random.default_rng(seed)

    def draw(path, s):
        key = path[-1].key
        z = rng.standard_normal(s.shape)
        if key == "kernel":
            z = z * np.sqrt(2 / np.prod(s.shape[:-1]))
        elif key == "scale":
            z = 1 + 0.3 * z
        elif key == "var":
            z = rng.uniform(0.5, 1.5, s.shape)
        else:  # biases, betas, running means
            z = 0.3 * z
        return jnp.asarray(z, jnp.float32)

    return jax.tree_util.tree_map_with_path(draw, shapes)


@pytest.mark.parametrize("centre,stride", [(0, 1), (1, 2)], ids=["stride1", "stride2-centre"])
def test_train_pass_outputs_statistics_and_gradients_equal_the_module(backend, centre, stride):
    arch = M.Arch(depth=2, width=3, stride=stride, bn_momentum=0.8, centre=centre)
    v = variables(arch)
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.uniform(size=(2, SIZE[1], SIZE[0], 3)), jnp.float32)
    out_shape = (2, *M.output_shape(SIZE, stride), M.channels(centre))
    cot = jnp.asarray(rng.standard_normal(out_shape), jnp.float32)

    def run(apply):
        def f(p):
            out, new_stats = apply({"params": p, "batch_stats": v["batch_stats"]}, x, arch)
            return jnp.sum(out * cot), (out, new_stats)

        return jax.jit(jax.grad(f, has_aux=True))(v["params"])

    g_ref, (out_ref, s_ref) = run(M.apply_train)
    g_new, (out_new, s_new) = run(fused.apply_train)
    assert out_new.shape == out_ref.shape == out_shape and out_new.dtype == jnp.float32
    assert rel_err(out_new, out_ref) <= 1e-4, rel_err(out_new, out_ref)
    assert jax.tree_util.tree_structure(s_new) == jax.tree_util.tree_structure(s_ref)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(s_new), jax.tree_util.tree_leaves(s_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=jax.tree_util.keystr(path))
    assert jax.tree_util.tree_structure(g_new) == jax.tree_util.tree_structure(v["params"])
    for name, layer in g_ref.items():
        for key, b in layer.items():
            got = g_new[name][key]
            if name.startswith("conv_") and name != "conv_head" and key == "bias":
                # before a train-mode BatchNorm: exactly zero here, XLA's round-off there
                assert np.all(np.asarray(got) == 0), name
                assert max_abs(b) <= 1e-4 * max_abs(g_ref[name]["kernel"]), name
                continue
            assert rel_err(got, b) <= 1e-4, (name, key, rel_err(got, b))
    # every block in oneDNN: one conv and one BatchNorm + ReLU (+ pool) call each
    calls = custom_calls(lambda p: fused.apply_train({"params": p, "batch_stats": v["batch_stats"]}, x, arch)[0],
                         v["params"])
    assert calls == {"bn_relu_pool_fwd": n_blocks(arch), "conv_fwd": n_blocks(arch)}


def _batch(n, seed=0):
    w, h = SIZE
    rng = np.random.default_rng(seed)
    corners = np.stack([rng.uniform(2, w - 3, (n, 2, 4)), rng.uniform(2, h - 3, (n, 2, 4))], -1)
    return {"images": rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8),
            "corners_px": corners.astype(np.float32), "corner_visible": rng.random((n, 2, 4)) < 0.8,
            "mask": np.array([[1, 1], [1, 0], [0, 1]], bool)[:n],
            "center_px": corners.mean(2).astype(np.float32),
            "distance_m": rng.uniform(1, 8, (n, 2)).astype(np.float32),
            "yaw_rad": rng.uniform(-1, 1, (n, 2)).astype(np.float32)}


def _state(conv_backend: str) -> CT.CornerState:
    """:func:`gatejax.detectors.corners.train.create_state`'s state on :func:`variables` (its
    own init compiles Flax's initialiser)."""
    tc = T.TrainConfig(batch_size=3, conv_backend=conv_backend, flip_prob=0.5, brightness=0.2)
    config = CT.CornerConfig(depth=2, width=3, stride=2, image_size=SIZE, centre_head=1, train=tc)
    v = variables(config.arch)
    h = CT.make_hparams(config, steps_per_epoch=10)
    return CT.CornerState(jnp.zeros((), jnp.int32), v["params"], v["batch_stats"],
                          T.make_optimizer(h).init(v["params"]), jnp.asarray([0, 7], jnp.uint32), h, config.program)


def test_two_corner_train_steps_match_xla(backend, monkeypatch):
    monkeypatch.delenv(onednn_fused.ENV, raising=False)
    assert CT._apply_train_fn("onednn") is fused.apply_train
    assert CT._apply_train_fn("auto") is fused.apply_train  # "auto" resolves to oneDNN where it builds
    batch = _batch(3)
    losses = {}
    for conv_backend in ("xla", "onednn"):
        state = _state(conv_backend)
        assert state.program.conv_backend == conv_backend
        if conv_backend == "onednn":
            assert custom_calls(lambda s, b: CT._train_step(s, b), state, batch)["bn_relu_pool_fwd"] == 8
        losses[conv_backend] = []
        for _ in range(2):
            state, m = CT.train_step(state, batch)
            losses[conv_backend].append(float(m["loss"]))
    np.testing.assert_allclose(losses["onednn"], losses["xla"], rtol=1e-4)
    assert losses["xla"][1] != losses["xla"][0]


def test_environment_switch_keeps_only_the_convolutions(backend, monkeypatch):
    monkeypatch.setenv(onednn_fused.ENV, "0")
    assert CT._apply_train_fn("onednn") is not fused.apply_train
    calls = custom_calls(lambda s, b: CT._train_step(s, b), _state("onednn"), _batch(3))
    assert calls == {"bn_relu_pool_fwd": 0, "conv_fwd": 8}


def test_corner_speed_gives_each_variant_its_switch(monkeypatch):
    """benchmarks.corner_speed's workers: the convs-only variant traces with the switch off, the
    fused one with it on, whatever the caller's environment (no timing, no backend needed)."""
    from benchmarks import _rounds, corner_speed

    seen = {}
    monkeypatch.setattr(_rounds, "spawn_json", lambda module, argv, env, label: seen.setdefault(label, (argv, env)))
    args = type("Args", (), {"steps": 1, "batch": 2, "depth": 4, "centre_head": 1})()
    for variant in corner_speed.VARIANTS:
        corner_speed._spawn(variant, args)
    assert seen["onednn-convs"][1][onednn_fused.ENV] == "0" and seen["onednn"][1][onednn_fused.ENV] == "1"
    assert seen["onednn-edge-pad"][1][onednn_fused.ENV] == "1"  # the baseline of the upsampling: fused too
    assert seen["onednn"][0][-4:] == ["--depth", "4", "--centre-head", "1"]  # the architecture reaches the worker
    assert onednn_fused.ENV not in seen["xla"][1] and seen["onednn"][0][:2] == ["--worker", "onednn"]
    assert corner_speed.SETUP["onednn-convs"][0] == corner_speed.SETUP["onednn"][0] == "onednn"
