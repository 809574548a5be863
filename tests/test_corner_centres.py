"""The corner UNet's centre head (gatejax.detectors.corners, ``centre_head=1``): targets, loss, flip,
decoding round trip, cell metrics, the explained-centre rule, and a tiny overfit."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.detectors.corners import decode as D
from gatejax.detectors.corners import gates as CG
from gatejax.detectors.corners import metrics as CM
from gatejax.detectors.corners import model as M
from gatejax.detectors.corners import targets as TG
from gatejax.detectors.corners import train as CT
from gatejax.detectors.corners.loss import LossWeights, loss
from gatejax.detectors.gatenet import train as T

SIZE = (160, 120)
centre_targets = jax.jit(TG.centre_targets, static_argnums=(4, 5))


def three_gates():
    """Centres (one outside the image on the left, one padded away), distances, yaws, mask."""
    c = np.array([[40.3, 30.7], [-12.0, 80.2], [120.6, 90.1], [10.0, 10.0]], np.float32)
    d = np.array([3.0, 1.2, 7.5, 2.0], np.float32)
    y = np.array([0.4, -1.2, 1.5, 0.0], np.float32)
    m = np.array([True, True, True, False])
    return c, d, y, m


def test_centre_targets_peak_at_the_clamped_centre_and_carry_the_gate_there():
    c, d, y, m = three_gates()
    t = {k: np.asarray(v) for k, v in centre_targets(c, d, y, m, SIZE, 1, 3.0).items()}
    heat, reg = t["centre"], t["centre_reg"]
    assert heat.shape == (120, 160) and reg.shape == (120, 160, 3)
    # stride 1: cell (i, j) is pixel (j, i); the outside centre sits on the border x = 0
    for (x, yy), dist, yaw in ((c[0], d[0], y[0]), ((0.0, c[1, 1]), d[1], y[1]), (c[2], d[2], y[2])):
        i, j = int(round(float(yy))), int(round(float(x)))
        assert heat[i, j] == pytest.approx(math.exp(-((j - x) ** 2 + (i - yy) ** 2) / 18.0), rel=1e-5)
        np.testing.assert_allclose(reg[i, j], [math.log(dist), math.sin(2 * yaw), math.cos(2 * yaw)], rtol=1e-5,
                                   atol=1e-6)
    assert heat[10, 10] < 1e-6  # the padded gate draws nothing
    assert heat.max() <= 1.0 and heat.min() >= 0.0


def test_loss_with_the_centre_head_is_zero_at_the_target_and_weighs_the_regression_by_the_centre():
    c, d, y, m = three_gates()
    corners = np.zeros((1, 4, 4, 2), np.float32)
    tb = TG.batch_targets(jnp.asarray(corners), jnp.zeros((1, 4, 4), bool), jnp.asarray(m)[None], SIZE, 2, 2.0, 3.0)
    tb.update(TG.batch_centre_targets(*(jnp.asarray(v)[None] for v in (c, d, y, m)), SIZE, 2, 4.0))
    exact = jnp.concatenate([M.merge(tb["heatmaps"], tb["pafs"]), tb["centre"][..., None], tb["centre_reg"]], -1)
    assert exact.shape[-1] == M.channels(1) == 16
    total, parts = loss(exact, tb, LossWeights())
    assert float(total) == 0.0 and set(parts) == {"heatmap", "paf", "centre", "centre_reg"}
    i, j = 15, 20  # the first gate's centre (40.3, 30.7) at stride 2
    g = float(tb["centre"][0, i, j])
    assert g > 0.9
    bumped = exact.at[0, i, j, 12].add(0.1)
    assert float(loss(bumped, tb, LossWeights(centre=2.0))[0]) == pytest.approx(2.0 * 0.01 * (1 + 10 * g), rel=1e-4)
    reg_bumped = exact.at[0, i, j, 13].add(0.5)
    assert float(loss(reg_bumped, tb)[1]["centre_reg"]) == pytest.approx(0.25 * g, rel=1e-4)
    far = exact.at[0, 59, 0, 13].add(0.5)  # no centre near: the regression is not asked for there
    assert float(loss(far, tb)[1]["centre_reg"]) == pytest.approx(0.0, abs=1e-8)
    # without the centre keys the loss is the corner loss of the first 12 channels
    plain = {k: tb[k] for k in ("heatmaps", "pafs", "paf_mask")}
    assert set(loss(bumped, plain)[1]) == {"heatmap", "paf"}


def test_decoding_centre_targets_recovers_the_gates():
    c, d, y, m = three_gates()
    t = centre_targets(c, d, y, m, SIZE, 2, 4.0)
    out = jnp.concatenate([jnp.zeros((60, 80, 12)), t["centre"][..., None], t["centre_reg"]], -1)
    found = D.centres(out, 2, threshold=0.3)
    assert len(found.score) == 3
    order = np.argsort(found.xy_px[:, 0])
    xy, dist, yaw = found.xy_px[order], found.distance_m[order], found.yaw_rad[order]
    np.testing.assert_allclose(xy, [[0.0, 80.2], [40.3, 30.7], [120.6, 90.1]], atol=0.6)
    np.testing.assert_allclose(dist, [1.2, 3.0, 7.5], rtol=0.02)
    np.testing.assert_allclose(yaw, [-1.2, 0.4, 1.5], atol=0.02)
    assert (np.abs(yaw) <= math.pi / 2).all()
    with pytest.raises(ValueError, match="centre head"):
        D.centres(jnp.zeros((60, 80, 12)), 2)


def test_centre_cells_count_as_gatenet_cells():
    c, _, _, m = three_gates()
    # the label cells on 3x4 (40 px): (0, 1), (2, 0) (clamped), (2, 3)
    pred = [np.array([[45.0, 35.0], [3.0, 85.0], [60.0, 60.0]])]  # two right, one wrong; one missed
    r = CM.centre_cells(pred, c[None], m[None], (3, 4), SIZE)
    assert (r["centre_tp"], r["centre_fp"], r["centre_fn"]) == (2, 1, 1)
    assert r["centre_precision"] == pytest.approx(2 / 3) and r["centre_recall"] == pytest.approx(2 / 3)
    none = CM.centre_cells([np.zeros((0, 2))], np.zeros((1, 1, 2)), np.zeros((1, 1), bool), (3, 4), SIZE)
    assert np.isnan(none["centre_precision"]) and np.isnan(none["centre_recall"])


def test_explained_points_need_the_box_and_a_similar_distance():
    quad = CG.box_quads(np.array([[20.0, 10.0, 60.0, 50.0]]))
    xy = np.array([[40.0, 30.0], [40.0, 30.0], [70.0, 30.0], [21.0, 49.0]])
    dist = np.array([3.0, 8.0, 3.0, 4.4])  # inside; inside but far behind; outside; inside at +47 %
    np.testing.assert_array_equal(CG.explained_points(xy, dist, quad, [3.0]), [True, False, False, True])
    assert CG.explained_points(np.zeros((0, 2)), np.zeros(0), quad, [3.0]).shape == (0,)
    assert not CG.explained_points(xy, dist, np.zeros((0, 4, 2)), np.zeros(0)).any()
    yaw, found = CG.centre_yaw(xy, dist, np.array([0.3, -0.9, 0.1, 0.7]), np.array([0.5, 0.9, 0.9, 0.8]),
                               np.array([[20.0, 10.0, 60.0, 50.0], [100.0, 10.0, 140.0, 50.0]]), np.array([3.0, 3.0]))
    # the strongest explained centre of the first gate is the fourth (0.8 > 0.5); none for the second
    assert found.tolist() == [True, False] and yaw[0] == pytest.approx(0.7)
    with pytest.raises(ValueError, match="distance_tol"):
        CG.explained_points(xy, dist, quad, [3.0], distance_tol=0.0)
    # a gate is supported by a centre it explains above the score: the two 0.9 ones are not its
    two = CG.box_quads(np.array([[20.0, 10.0, 60.0, 50.0], [100.0, 10.0, 140.0, 50.0]]))
    assert CG.supported(xy, dist, [0.5, 0.9, 0.9, 0.8], two, [3.0, 3.0]).tolist() == [True, False]
    assert CG.supported(xy, dist, [0.2, 0.9, 0.9, 0.3], two, [3.0, 3.0]).tolist() == [False, False]
    assert CG.supported(xy, dist, [0.2, 0.9, 0.9, 0.3], two, [3.0, 3.0], min_score=0.25).tolist() == [True, False]
    assert CG.supported(xy, dist, [0.2, 0.9, 0.9, 0.8], two, [3.0, 3.0], distance_tol=0.4).tolist() == [False, False]
    assert CG.supported(np.zeros((0, 2)), np.zeros(0), np.zeros(0), two, [3.0, 3.0]).tolist() == [False, False]


def test_flip_mirrors_the_centre_and_negates_the_yaw():
    c, d, y, m = three_gates()
    batch = {"images": np.zeros((2, 120, 160, 3), np.uint8), "corners_px": np.zeros((2, 4, 4, 2), np.float32),
             "corner_visible": np.zeros((2, 4, 4), bool), "mask": np.stack([m, m]),
             "center_px": np.stack([c, c]), "distance_m": np.stack([d, d]), "yaw_rad": np.stack([y, y])}
    out = CT.flip(batch, jax.random.PRNGKey(0), 1.0, 160)
    np.testing.assert_allclose(np.asarray(out["center_px"])[:, :, 0], 159.0 - np.stack([c, c])[:, :, 0])
    np.testing.assert_allclose(np.asarray(out["center_px"])[:, :, 1], np.stack([c, c])[:, :, 1])
    np.testing.assert_allclose(np.asarray(out["yaw_rad"]), -np.stack([y, y]))
    np.testing.assert_array_equal(np.asarray(out["distance_m"]), np.stack([d, d]))
    kept = CT.flip(batch, jax.random.PRNGKey(0), 0.0, 160)
    np.testing.assert_array_equal(np.asarray(kept["center_px"]), batch["center_px"])


def test_config_and_arch_carry_the_centre_head():
    cfg = CT.CornerConfig(centre_head=1)
    assert cfg.arch.centre == 1 and CT.CornerConfig.from_dict(cfg.to_dict()) == cfg
    assert CT.CornerConfig().arch.centre == 0  # older checkpoints' configs have no such key
    with pytest.raises(ValueError, match="centre"):
        CT.CornerConfig(centre_head=2)
    with pytest.raises(ValueError, match="centre_sigma_px"):
        CT.CornerConfig(centre_head=1, centre_sigma_px=0.0)
    # the traced shapes (nothing to compile: the UNet's init is a program of many seconds)
    arch = M.Arch(1, 4, 2, 0.9, 1)
    v = jax.eval_shape(lambda k: M.init_variables(k, arch, (32, 24)), jax.random.PRNGKey(0))
    assert jax.eval_shape(lambda v, x: M.apply_eval(v, x, arch), v, jnp.zeros((1, 24, 32, 3))).shape == (1, 12, 16, 16)


def drawn_batch(n, size, seed=0):
    """test_corners' drawn gates with GateNet's labels: centre, a distance from the side, a yaw."""
    from tests.test_corners import drawn_batch as corner_batch

    out = corner_batch(n, size, seed)
    corners = out["corners_px"]
    side = corners[:, :, 1, 0] - corners[:, :, 0, 0]
    return {**out, "center_px": corners.mean(2), "distance_m": (30.0 / side).astype(np.float32),
            "yaw_rad": np.full((n, 1), 0.2, np.float32)}


def test_tiny_overfit_learns_the_centres_with_the_corners():
    """Four drawn gates, 60 Adam steps with the centre head: the centre, regression and corner
    heatmap losses each fall by more than 5x, and the centres decode within 2 px of the
    labels, their distances within 15 %."""
    size = (48, 40)
    cfg = CT.CornerConfig(depth=2, width=8, stride=2, image_size=size, sigma_px=1.5, paf_width_px=2.0, centre_head=1,
                          centre_sigma_px=2.0,
                          train=T.TrainConfig(learning_rate=1e-2, batch_size=4, flip_prob=0.0, weight_decay=0.0))
    state = CT.create_state(jax.random.PRNGKey(0), cfg, steps_per_epoch=1000)
    batch = drawn_batch(4, size)
    first = None
    for _ in range(60):
        state, m = CT.train_step(state, batch)
        first = first or {k: float(m[k]) for k in ("centre", "centre_reg", "heatmap")}
    for k in first:
        assert float(m[k]) < 0.2 * first[k], (k, first[k], float(m[k]))
    _, out = CT.eval_step(state, batch)
    for o, c, dist in zip(np.asarray(out), batch["center_px"], batch["distance_m"]):
        found = D.centres(o, 2, threshold=0.3)
        assert len(found.score) >= 1
        assert np.linalg.norm(found.xy_px[0] - c[0]) < 2.0
        assert found.distance_m[0] == pytest.approx(float(dist[0]), rel=0.15)
    with pytest.raises(ValueError, match="lacks"):
        CT.make_targets(state, {k: batch[k] for k in CT.BATCH_KEYS})


def test_grid_strongest_keeps_the_stronger_of_two_detections_in_a_cell():
    xy = np.array([[50.0, 50.0], [60.0, 55.0]])
    dist, yaw, score = np.array([4.0, 2.0]), np.array([0.1, -0.2]), np.array([0.9, 0.2])
    nearest = CG.grid(xy, dist, yaw, score, (3, 4), SIZE)
    strongest = CG.grid(xy, dist, yaw, score, (3, 4), SIZE, strongest=True)
    assert nearest[1, 1, 0] == pytest.approx(0.2) and nearest[1, 1, 3] == pytest.approx(2.0)  # GateNet's rule
    assert strongest[1, 1, 0] == pytest.approx(0.9) and strongest[1, 1, 3] == pytest.approx(4.0)
    assert (strongest[..., 0] > 0).sum() == 1
