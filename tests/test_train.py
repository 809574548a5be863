"""Train state, schedule, L2, augmentation, jitted steps: overfitting, determinism, scan epoch."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.detectors.gatenet import encoding, model
from gatejax.detectors.gatenet import train as T
from tests import _fast_compile

SIZE = (80, 60)  # (W, H): a small input keeps compilation and steps cheap


@pytest.fixture(autouse=True)
def _drawn_gatenet_init(monkeypatch):
    """GateNet's fresh variables drawn with numpy in every test here (tests/_fast_compile.py): the
    init's distributions from the seed's bits, nothing to compile (the init is a program of ~7 s of
    CPU per grid); no test here compares with the real init's values or another process."""
    _fast_compile.patch_gatenet_init_drawn(monkeypatch)


def fake_arrays(n, size=SIZE, gates=3, seed=0):
    """Random uint8 images with random (partly masked) gate labels, as a batch dict."""
    rng = np.random.default_rng(seed)
    w, h = size
    return {
        "images": rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8),
        "center_px": np.stack([rng.uniform(0, w - 1, (n, gates)), rng.uniform(0, h - 1, (n, gates))], -1).astype(np.float32),
        "distance_m": rng.uniform(1.0, 8.0, (n, gates)).astype(np.float32),
        "yaw_rad": rng.uniform(-1.0, 1.0, (n, gates)).astype(np.float32),
        "mask": np.arange(gates)[None, :] < rng.integers(1, gates + 1, (n, 1)),
    }


CONFIG = T.TrainConfig(image_size=SIZE, batch_size=8, flip_prob=0.5, seed=0)
OVERFIT = T.TrainConfig(image_size=SIZE, batch_size=8, flip_prob=0.0, lr_boundaries=(), lr_multipliers=())
# a constant rate as OVERFIT's for the first 1000 epochs, in CONFIG's program (two boundaries as
# the default's: the schedule's arrays have the same shapes, so its train step is compiled once)
OVERFIT_STEP = T.TrainConfig(image_size=SIZE, batch_size=8, flip_prob=0.0, lr_boundaries=(1000, 2000))


def run_steps(config, batches, seed):
    state = T.create_train_state(jax.random.PRNGKey(seed), config, steps_per_epoch=len(batches))
    losses = []
    for batch in batches:
        state, m = T.train_step(state, batch)  # the loss weights: the state's (config.lambdas)
        losses.append(float(m["loss"]))
    return state, losses


def test_learning_rate_follows_the_authors_code_by_epoch():
    sched = T.learning_rate_schedule(T.TrainConfig(), steps_per_epoch=10)
    got = [float(sched(s)) for s in (0, 49, 50, 79, 80, 5000)]
    np.testing.assert_allclose(got, [1e-3, 1e-3, 1e-4, 1e-4, 1e-5, 1e-5], rtol=1e-6)
    paper = T.TrainConfig(learning_rate=1e-2, lr_multipliers=(0.1, 0.01))
    assert float(T.learning_rate_schedule(paper, 10)(55)) == pytest.approx(1e-3)
    flat = T.learning_rate_schedule(OVERFIT, 10)
    assert float(flat(10_000)) == pytest.approx(1e-3)


def test_config_round_trips_through_json_and_is_hashable():
    cfg = T.TrainConfig(grid=[2, 5], lambdas={"coord": 1.0, "obj": 2.0, "noobj": 0.1, "dist": 3.0, "ori": 4.0})
    back = T.TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and hash(back) == hash(cfg) and back.grid == (2, 5)
    assert back.lambdas == T.LossWeights(1.0, 2.0, 0.1, 3.0, 4.0)
    with pytest.raises(ValueError, match="unknown"):
        T.TrainConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="same length"):
        T.TrainConfig(lr_boundaries=(5,), lr_multipliers=(0.1, 0.01))


def test_l2_covers_conv_and_dense_kernels_and_biases_but_not_batchnorm():
    params = jax.tree_util.tree_map(jnp.ones_like, T.create_train_state(jax.random.PRNGKey(0), CONFIG, 1).params)
    expected = sum(x.size for name, layer in params.items() if not name.startswith("bn")
                   for x in jax.tree_util.tree_leaves(layer))
    assert float(T.l2_penalty(params)) == pytest.approx(expected)
    assert expected < model.count_params(params)  # BatchNorm scale/offset left out


def test_flip_moves_the_labels_with_the_image():
    w, h = SIZE
    batch = fake_arrays(4, gates=2, seed=3)
    batch["center_px"] = np.round(batch["center_px"])
    batch["images"][:] = 0
    for n in range(4):  # a white pixel at each gate centre
        for g in range(2):
            x, y = batch["center_px"][n, g].astype(int)
            batch["images"][n, y, x] = 255
    flipped = T.augment(batch, jax.random.PRNGKey(0), 1.0, SIZE[0])
    for n in range(4):
        for g in range(2):
            x, y = np.asarray(flipped["center_px"][n, g]).astype(int)
            assert x == w - 1 - batch["center_px"][n, g, 0]
            assert int(flipped["images"][n, y, x, 0]) == 255
    np.testing.assert_array_equal(flipped["yaw_rad"], -batch["yaw_rad"])
    np.testing.assert_array_equal(flipped["distance_m"], batch["distance_m"])
    np.testing.assert_array_equal(flipped["center_px"][..., 1], batch["center_px"][..., 1])
    kept = T.augment(batch, jax.random.PRNGKey(0), 0.0, SIZE[0])
    np.testing.assert_array_equal(kept["images"], batch["images"])


def test_a_few_hundred_steps_on_8_fixed_samples_drive_the_loss_near_zero():
    batch = fake_arrays(8, seed=1)
    assert OVERFIT_STEP.program == CONFIG.program
    state = T.create_train_state(jax.random.PRNGKey(0), OVERFIT_STEP, steps_per_epoch=1)
    first = None
    for _ in range(300):
        state, m = T.train_step(state, batch)
        first = float(m["loss"]) if first is None else first
    last = float(m["loss"])
    assert int(state.step) == 300
    assert last < 0.02 * first and last < 0.5, (first, last)


@pytest.fixture(scope="module")
def five_batches():
    data = fake_arrays(40, seed=2)
    return [T.select(data, np.arange(i * 8, (i + 1) * 8)) for i in range(5)]


def test_same_seed_gives_identical_losses_and_params(five_batches):
    s1, l1 = run_steps(CONFIG, five_batches, seed=7)
    s2, l2 = run_steps(CONFIG, five_batches, seed=7)
    assert l1 == l2
    for a, b in zip(jax.tree_util.tree_leaves(s1.params), jax.tree_util.tree_leaves(s2.params)):
        np.testing.assert_array_equal(a, b)
    _, l3 = run_steps(CONFIG, five_batches, seed=8)
    assert l3 != l1


def test_train_epoch_scan_matches_a_loop_of_train_steps(five_batches):
    state_loop, losses = run_steps(CONFIG, five_batches, seed=3)
    data = {k: np.concatenate([b[k] for b in five_batches]) for k in T.BATCH_KEYS}
    order = np.arange(40).reshape(5, 8)
    state = T.create_train_state(jax.random.PRNGKey(3), CONFIG, steps_per_epoch=5)
    state, m = jax.jit(T.train_epoch)(state, data, order, CONFIG.lambdas)
    assert m["loss"].shape == (5,) and int(state.step) == 5
    # Same computation, separately compiled: equal up to float reassociation. (Parameters are
    # not compared: Adam turns float noise in near-zero gradients into +-lr steps.)
    np.testing.assert_allclose(np.asarray(m["loss"]), losses, rtol=1e-4)


def test_train_step_reports_terms_and_updates_batch_statistics(five_batches):
    state = T.create_train_state(jax.random.PRNGKey(0), CONFIG, steps_per_epoch=5)
    stats0 = jax.tree_util.tree_map(np.asarray, state.batch_stats)
    state, m = T.train_step(state, five_batches[0])
    assert set(m) == {"loss", "coord", "dist", "ori", "obj", "noobj", "l2", "learning_rate"}
    assert float(m["loss"]) == pytest.approx(sum(float(m[k]) for k in T.TERMS), rel=1e-5)
    assert float(m["l2"]) > 0 and float(m["learning_rate"]) == pytest.approx(1e-3)
    assert not np.allclose(state.batch_stats["bn0"]["mean"], stats0["bn0"]["mean"])


def test_eval_step_uses_running_statistics_and_no_augmentation(five_batches):
    state, _ = run_steps(CONFIG, five_batches[:2], seed=0)
    batch = five_batches[3]
    metrics, pred, target = T.eval_step(state, batch, CONFIG.lambdas)
    images = jnp.asarray(batch["images"], jnp.float32) / 255.0
    direct = jax.jit(model.apply_eval, static_argnums=2)(state.variables, images, CONFIG.grid)
    np.testing.assert_allclose(pred, direct, rtol=1e-4, atol=1e-5)
    enc = jax.vmap(lambda c, d, y, m: encoding.encode(c, d, y, m, CONFIG.grid, SIZE))
    np.testing.assert_array_equal(target, enc(batch["center_px"], batch["distance_m"], batch["yaw_rad"], batch["mask"]))
    assert set(metrics) == {"loss", *T.TERMS}


def test_recalibrated_batchnorm_statistics_are_the_training_batch_moments(five_batches):
    state = T.create_train_state(jax.random.PRNGKey(0), CONFIG, steps_per_epoch=5)
    state, _ = T.train_step(state, five_batches[0])
    b1, b2 = five_batches[1]["images"], five_batches[2]["images"]
    one = T.recalibrate_batch_stats(state, b1[None])
    # With the statistics of exactly this batch, eval mode reproduces train mode on it.
    x = jnp.asarray(b1, jnp.float32) / 255.0
    train_pred, _ = jax.jit(model.apply_train, static_argnums=2)(state.variables, x, CONFIG.grid)
    eval_pred = jax.jit(model.apply_eval, static_argnums=2)(one.variables, x, CONFIG.grid)
    np.testing.assert_allclose(eval_pred, train_pred, rtol=1e-3, atol=1e-3)
    assert not np.allclose(one.batch_stats["bn0"]["mean"], state.batch_stats["bn0"]["mean"])
    # K batches: the average of the per-batch moments; the parameters are untouched.
    two = T.recalibrate_batch_stats(state, np.stack([b1, b2]))
    other = T.recalibrate_batch_stats(state, b2[None])
    for a, b, c in zip(*(jax.tree_util.tree_leaves(s.batch_stats) for s in (two, one, other))):
        np.testing.assert_allclose(a, (b + c) / 2, rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(two.params), jax.tree_util.tree_leaves(state.params)):
        np.testing.assert_array_equal(a, b)


def test_only_shape_fields_are_static_other_fields_never_recompile_the_step():
    """Seed, lambdas, rate, schedule, decay, flip, jitter, epochs, patience, threshold are data."""
    batch = fake_arrays(8, seed=11)
    base = T.TrainConfig(image_size=SIZE, batch_size=8)
    variants = [
        base,
        T.TrainConfig(image_size=SIZE, batch_size=8, seed=7, epochs=3, patience=1, threshold=0.5,
                      learning_rate=1e-2, lr_schedule="cosine", warmup_steps=5, weight_decay=0.0,
                      decoupled_weight_decay=1e-4, flip_prob=0.0, brightness=0.2, contrast=0.1, saturation=0.3,
                      lambdas=T.LossWeights(1.0, 2.0, 3.0, 4.0, 5.0), lr_boundaries=(1, 2), lr_multipliers=(0.5, 0.2),
                      bn_recalibration_batches=0, eval_every_steps=9),
    ]
    assert variants[0].program == variants[1].program
    T.train_step(T.create_train_state(jax.random.PRNGKey(0), variants[0], 4), batch)
    size = T.train_step._cache_size()
    for i, cfg in enumerate(variants):
        state = T.create_train_state(jax.random.PRNGKey(i), cfg, 4 + i)  # steps_per_epoch is data too
        state, m = T.train_step(state, batch)
        assert np.isfinite(float(m["loss"]))
    assert T.train_step._cache_size() == size
    # a shape field does recompile
    other = T.TrainConfig(image_size=SIZE, batch_size=8, grid=(2, 2))
    T.train_step(T.create_train_state(jax.random.PRNGKey(0), other, 4), batch)
    assert T.train_step._cache_size() == size + 1
    # so do the filters: a wider config is its own program (a sweep never stacks the two);
    # its variables have the widths (training one is tests/test_model.py's wider variants)
    wide = T.TrainConfig(image_size=SIZE, batch_size=8, filters=(8, 16, 16, 32, 32, 32))
    assert wide.program != base.program and wide.program.filters == (8, 16, 16, 32, 32, 32)
    shapes = jax.eval_shape(lambda k: T.create_train_state(k, wide, 4), jax.random.PRNGKey(0))
    assert shapes.params["conv5"]["kernel"].shape == (3, 3, 32, 32)


def test_schedules_warmup_and_cosine():
    cfg = T.TrainConfig(learning_rate=1e-2, lr_schedule="cosine", lr_final_fraction=0.1, warmup_steps=10, epochs=11)
    sched = T.learning_rate_schedule(cfg, steps_per_epoch=10)  # 110 steps, 100 after warm-up
    np.testing.assert_allclose([float(sched(s)) for s in (0, 4, 9)], [1e-3, 5e-3, 1e-2], rtol=1e-5)
    np.testing.assert_allclose(float(sched(60)), 1e-2 * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * 0.5))), rtol=1e-5)
    np.testing.assert_allclose(float(sched(110)), 1e-3, rtol=1e-5)
    np.testing.assert_allclose(float(sched(10_000)), 1e-3, rtol=1e-5)
    warm_piecewise = T.learning_rate_schedule(T.TrainConfig(warmup_steps=4), 10)
    np.testing.assert_allclose([float(warm_piecewise(s)) for s in (0, 3, 49, 50)], [2.5e-4, 1e-3, 1e-3, 1e-4], rtol=1e-5)


def test_decoupled_weight_decay_is_adamw():
    """With the same gradients, decoupled decay moves each conv/dense weight by -lr * decay * w."""
    batch = fake_arrays(8, seed=2)
    plain = T.TrainConfig(image_size=SIZE, batch_size=8, flip_prob=0.0, weight_decay=0.0)
    decayed = T.TrainConfig(image_size=SIZE, batch_size=8, flip_prob=0.0, weight_decay=0.0, decoupled_weight_decay=0.05)
    a0 = T.create_train_state(jax.random.PRNGKey(0), plain, 4)
    b0 = T.create_train_state(jax.random.PRNGKey(0), decayed, 4)
    p0 = jax.device_get(a0.params)
    a, _ = T.train_step(a0, batch)
    b, _ = T.train_step(b0, batch)
    for layer in ("conv0", "head"):
        for leaf in ("kernel", "bias"):
            diff = np.asarray(b.params[layer][leaf]) - np.asarray(a.params[layer][leaf])
            np.testing.assert_allclose(diff, -1e-3 * 0.05 * p0[layer][leaf], atol=1e-7)
    np.testing.assert_array_equal(np.asarray(b.params["bn0"]["scale"]), np.asarray(a.params["bn0"]["scale"]))


def test_photometric_jitter_is_identity_at_zero_and_bounded():
    images = jnp.asarray(fake_arrays(6, seed=4)["images"]).astype(jnp.float32) / 255.0
    key = jax.random.PRNGKey(1)
    np.testing.assert_array_equal(np.asarray(T.photometric(images, key, 0.0, 0.0, 0.0)), np.asarray(images))
    out = np.asarray(T.photometric(images, key, 0.3, 0.3, 0.3))
    assert out.min() >= 0.0 and out.max() <= 1.0
    assert np.abs(out - np.asarray(images)).mean() > 0.01
    # brightness only scales every pixel of an image by one factor
    bright = np.asarray(T.photometric(images * 0.5, key, 0.3, 0.0, 0.0))
    ratio = bright / np.maximum(np.asarray(images) * 0.5, 1e-6)
    for n in range(6):
        r = ratio[n][np.asarray(images)[n] > 0.1]
        assert np.ptp(r) < 1e-4 and 0.7 - 1e-6 <= r[0] <= 1.3 + 1e-6


@pytest.mark.parametrize("field,value,message", [
    ("lambdas", T.LossWeights(coord=-1.0), "lambda_coord"),
    ("learning_rate", 0.0, "learning_rate"),
    ("epochs", 0, "epochs"),
    ("flip_prob", 1.5, "flip_prob"),
    ("threshold", 1.0, "threshold"),
    ("lr_schedule", "linear", "lr_schedule"),
    ("adam_b2", float("nan"), "adam_b2"),
    ("filters", (), "filters"),
    ("filters", (16, 0, 16), "filters"),
    ("filters", (16, 32.5), "filters"),
    ("filters", (8,) * 9, "too small"),  # eight poolings of 160x120
])
def test_config_rejects_bad_values_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        T.TrainConfig(**{field: value})
