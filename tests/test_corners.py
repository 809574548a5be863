"""The corner detector's pure parts (gatejax.detectors.corners): targets, loss, decoding round trip,
metrics, shapes, and a tiny overfit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.detectors.corners import FLIP_PERMUTATION, LIMBS
from gatejax.detectors.corners import decode as D
from gatejax.detectors.corners import metrics as CM
from gatejax.detectors.corners import model as M
from gatejax.detectors.corners import targets as TG
from gatejax.detectors.corners import train as CT
from gatejax.detectors.corners.loss import LossWeights, loss
from gatejax.detectors.gatenet import train as T
from tests import _fast_compile

SIZE = (160, 120)
targets = jax.jit(TG.targets, static_argnums=(3, 4))  # eager dispatch of every op is slow


def square(x0, y0, side, skew=0.0):
    """TL, TR, BR, BL of a slightly skewed square (a gate seen from its front)."""
    return np.array([[x0, y0], [x0 + side, y0 + skew], [x0 + side + skew, y0 + side], [x0 - skew, y0 + side - skew]],
                    np.float32)


def test_heatmap_peaks_at_the_labelled_pixel_and_only_for_visible_corners():
    c = square(30, 20, 50)[None]
    c[0, 0] = (31.0, 21.0)  # on a cell centre at stride 2: x = 2 j + 0.5 -> not; use stride 1
    vis = np.array([[True, True, False, True]])
    hm = np.asarray(jax.jit(TG.heatmaps, static_argnums=(2, 3))(jnp.asarray(c), jnp.asarray(vis), SIZE, 1, 2.0))
    assert hm.shape == (120, 160, 4)
    assert np.unravel_index(np.argmax(hm[..., 0]), hm.shape[:2]) == (21, 31)
    assert hm[21, 31, 0] == pytest.approx(1.0)
    assert hm[..., 2].max() == 0.0  # the hidden corner has no peak
    # at stride 2 the cell centres are at 2 j + 0.5: the peak cell holds the label
    hm2 = np.asarray(TG.heatmaps(jnp.asarray(c), jnp.asarray(vis), SIZE, 2, 2.0))
    i, j = np.unravel_index(np.argmax(hm2[..., 1]), hm2.shape[:2])
    xs, ys = (np.asarray(v) for v in TG.cell_centres(SIZE, 2))
    assert abs(xs[j] - c[0, 1, 0]) <= 1.0 and abs(ys[i] - c[0, 1, 1]) <= 1.0


def test_paf_is_the_unit_vector_along_the_limb_and_masked_where_an_end_is_hidden():
    c = square(30, 20, 60, skew=6.0)[None]
    vis = np.array([[True, True, True, False]])
    paf, mask = (np.asarray(a) for a in TG.pafs(jnp.asarray(c), jnp.asarray(vis), jnp.ones(1, bool), SIZE, 1, 3.0))
    for limb, (k, l) in enumerate(LIMBS):
        mid = np.round((c[0, k] + c[0, l]) / 2).astype(int)
        u = (c[0, l] - c[0, k]) / np.linalg.norm(c[0, l] - c[0, k])
        if vis[0, k] and vis[0, l]:
            np.testing.assert_allclose(paf[mid[1], mid[0], limb], u, atol=1e-6)
            assert mask[mid[1], mid[0], limb] == 1.0
        else:  # BR-BL and BL-TL: no field, no loss on their band
            np.testing.assert_array_equal(paf[mid[1], mid[0], limb], 0.0)
            assert mask[mid[1], mid[0], limb] == 0.0
    np.testing.assert_array_equal(paf[110, 150], 0.0)  # far from every limb
    assert mask[110, 150].min() == 1.0
    centre = np.round(c[0].mean(0)).astype(int)  # inside the opening: no limb
    np.testing.assert_array_equal(paf[centre[1], centre[0]], 0.0)
    assert set(np.unique(mask)) <= {0.0, 1.0}


def test_padded_gates_draw_nothing():
    c = np.zeros((2, 4, 2), np.float32)
    c[0] = square(30, 20, 50)
    t = targets(jnp.asarray(c), jnp.ones((2, 4), bool), jnp.array([True, False]), SIZE, 2, 2.0, 3.0)
    alone = targets(jnp.asarray(c[:1]), jnp.ones((1, 4), bool), jnp.array([True]), SIZE, 2, 2.0, 3.0)
    for k in t:
        np.testing.assert_array_equal(np.asarray(t[k]), np.asarray(alone[k]))


def test_flip_mirrors_images_and_labels_consistently():
    rng = np.random.default_rng(0)
    c = np.stack([square(30, 20, 50, 4), square(95, 50, 40, -3)])[None]
    vis = np.array([[[True, True, False, True], [True, True, True, True]]])
    h, w = SIZE[1], SIZE[0]
    batch = {"images": rng.integers(0, 255, (1, h, w, 3), np.uint8), "corners_px": c, "corner_visible": vis,
             "mask": np.ones((1, 2), bool)}
    out = CT.flip(batch, jax.random.PRNGKey(0), 1.0, w)
    np.testing.assert_array_equal(np.asarray(out["images"]), batch["images"][:, :, ::-1])
    t0 = targets(jnp.asarray(c[0]), jnp.asarray(vis[0]), jnp.ones(2, bool), SIZE, 1, 2.0, 3.0)
    t1 = targets(out["corners_px"][0], out["corner_visible"][0], jnp.ones(2, bool), SIZE, 1, 2.0, 3.0)
    perm = list(FLIP_PERMUTATION)
    np.testing.assert_allclose(np.asarray(t1["heatmaps"]), np.asarray(t0["heatmaps"])[:, ::-1][..., perm], atol=1e-6)
    # flipped limbs: TL-TR <-> TR-TL (= TL-TR reversed), TR-BR <-> TL-BL (= BL-TL reversed), ...
    assert np.asarray(out["corners_px"])[0, 0, 0, 0] == pytest.approx(w - 1 - c[0, 0, 1, 0])
    none = CT.flip(batch, jax.random.PRNGKey(0), 0.0, w)
    np.testing.assert_array_equal(np.asarray(none["corners_px"]), c)


def synthetic_gates():
    """Two overlapping gates (the far one seen through the near one) and a partly visible one."""
    near = square(20.3, 15.7, 55, 3.1)
    far = square(50.4, 40.1, 40, -2.2)  # its TL inside the near opening: two pairs of limbs cross
    part = square(112.6, 70.2, 38, 1.7)
    part[1] = (165.0, 68.0)  # TR outside the image (a corner in the image's last cell is not refined)
    c = np.stack([near, far, part]).astype(np.float32)
    vis = np.array([[True] * 4, [True] * 4, [True, False, True, True]])
    return c, vis


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_decoding_targets_recovers_the_corners_and_the_gates_exactly(stride):
    c, vis = synthetic_gates()
    t = targets(jnp.asarray(c), jnp.asarray(vis), jnp.ones(3, bool), SIZE, stride, 2.0, 3.0)
    gates = D.decode(M.merge(t["heatmaps"], t["pafs"]), stride)
    assert len(gates.score) == 3
    found = sorted(range(3), key=lambda g: gates.corners_px[g][gates.present[g]][0, 0])  # by x of the first corner
    for g, f in zip(range(3), found):
        np.testing.assert_array_equal(gates.present[f], vis[g])
        np.testing.assert_allclose(gates.corners_px[f][vis[g]], c[g][vis[g]], atol=2e-3)
    counts = CM.summarise([CM.match_image(gates, c, vis)])
    assert counts["gate_precision"] == 1.0 and counts["gate_recall"] == 1.0
    assert counts["corner_error_mean_px"] < 2e-3 and counts["corners_matched"] == 11


def _upsample_by_pad(x, shape):
    """The decoder's upsampling as first written: repeat, crop, ``jnp.pad(mode="edge")``."""
    x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)[:, : shape[0], : shape[1]]
    return jnp.pad(x, ((0, 0), (0, shape[0] - x.shape[1]), (0, shape[1] - x.shape[2]), (0, 0)), mode="edge")


@pytest.mark.parametrize("shape", [(10, 14), (11, 15), (12, 14), (9, 13), (11, 13), (9, 16)])
def test_upsampling_and_its_gradient_match_the_edge_pad(shape):
    """Edge rows / columns only where an axis needs them: the values and the gradient (the transpose that
    sums each padded edge back onto its source row) of ``jnp.pad(mode="edge")``, crops and pads mixed."""
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 7, 3))
    ct = jax.random.normal(jax.random.PRNGKey(1), (2, *shape, 3))
    got, vjp = jax.vjp(lambda v: M._upsample_to(v, shape), x)
    want, vjp_ref = jax.vjp(lambda v: _upsample_by_pad(v, shape), x)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    np.testing.assert_allclose(np.asarray(vjp(ct)[0]), np.asarray(vjp_ref(ct)[0]), rtol=1e-6, atol=1e-6)
    assert float(jnp.abs(vjp(ct)[0]).max()) > 1.0  # the edge rows carry their summed cotangents


def test_grouping_keeps_one_corner_per_type_and_min_corners():
    c, vis = synthetic_gates()
    t = targets(jnp.asarray(c), jnp.asarray(vis), jnp.ones(3, bool), SIZE, 2, 2.0, 3.0)
    out = M.merge(t["heatmaps"], t["pafs"] * 0.0)  # no PAFs: no connection
    assert len(D.decode(out, 2).score) == 0
    alone = D.decode(out, 2, min_corners=1)
    assert len(alone.score) == 11 and (alone.present.sum(1) == 1).all()


def test_loss_is_zero_at_the_target_and_positive_elsewhere():
    c, vis = synthetic_gates()
    tb = jax.jit(TG.batch_targets, static_argnums=(3, 4))(jnp.asarray(c)[None], jnp.asarray(vis)[None], jnp.ones((1, 3), bool), SIZE, 2, 2.0, 3.0)
    exact = M.merge(tb["heatmaps"], tb["pafs"])
    total, parts = loss(exact, tb, LossWeights())
    assert float(total) == 0.0 and float(parts["heatmap"]) == 0.0 and float(parts["paf"]) == 0.0
    bumped = exact.at[0, 30, 40, 0].add(0.1)
    assert float(loss(bumped, tb)[0]) == pytest.approx(0.01 * (1 + 10 * float(tb["heatmaps"][0, 30, 40, 0])), rel=1e-4)
    paf_bumped = exact.at[0, 5, 5, 4].add(0.5)
    assert float(loss(paf_bumped, tb)[1]["paf"]) == pytest.approx(0.25)
    # a change inside a masked band costs nothing
    i, j, limb = (int(v[0]) for v in np.nonzero(np.asarray(tb["paf_mask"][0]) == 0))
    masked = exact.at[0, i, j, 4 + 2 * limb].add(1.0)
    assert float(loss(masked, tb)[0]) == 0.0


def test_metrics_shifted_and_wrong_corners():
    c, vis = synthetic_gates()
    shifted = D.Gates(c + np.array([1.0, 0.0], np.float32), vis.copy(), np.ones(3, np.float32))
    s = CM.summarise([CM.match_image(shifted, c, vis)])
    assert s["corner_error_mean_px"] == pytest.approx(1.0, abs=1e-5) and s["gate_recall"] == 1.0
    wrong = c.copy()
    wrong[0, :2] += 10.0  # two of the near gate's corners off: 2 agree < 3
    s = CM.summarise([CM.match_image(D.Gates(wrong, vis.copy(), np.ones(3, np.float32)), c, vis)])
    assert s["gates_detected"] == 2 and s["gate_precision"] == pytest.approx(2 / 3)
    empty = CM.summarise([CM.match_image(D.Gates(np.zeros((0, 4, 2)), np.zeros((0, 4), bool), np.zeros(0)), c, vis)])
    assert empty["gate_recall"] == 0.0 and np.isnan(empty["gate_precision"])


@pytest.mark.parametrize("depth,width,stride,size", [(0, 3, 1, (9, 7)), (1, 5, 2, (33, 17)), (2, 4, 4, (45, 31)),
                                                     (3, 6, 2, (161, 99)), (4, 3, 16, (64, 48))])
def test_output_shapes(depth, width, stride, size):
    arch = M.Arch(depth, width, stride)
    v = jax.eval_shape(lambda k: M.init_variables(k, arch, size), jax.random.PRNGKey(0))
    out = jax.eval_shape(lambda v, x: M.apply_eval(v, x, arch), v, jnp.zeros((2, size[1], size[0], 3)))
    assert out.shape == (2, *M.output_shape(size, stride), M.CHANNELS)
    xs, ys = TG.cell_centres(size, stride)
    assert xs.shape == (out.shape[2],) and ys.shape == (out.shape[1],)
    heat, paf = M.split(jnp.zeros(out.shape))
    assert heat.shape[-1] == 4 and paf.shape[-2:] == (4, 2)
    np.testing.assert_array_equal(M.merge(heat, paf), jnp.zeros(out.shape))


@pytest.mark.parametrize("arch,size,match", [(M.Arch(2, 4, 8), (64, 48), "stride"), (M.Arch(2, 4, 3), (64, 48), "stride"),
                                             (M.Arch(5, 4, 2), (40, 30), "too small"), (M.Arch(2, 0, 2), (64, 48), "width")])
def test_bad_architectures_are_refused(arch, size, match):
    with pytest.raises(ValueError, match=match):
        M.init_variables(jax.random.PRNGKey(0), arch, size)


def test_config_round_trip_and_recipe_fields():
    cfg = CT.CornerConfig(depth=2, width=4, train=T.TrainConfig(learning_rate=3e-3, batch_size=4, lr_schedule="cosine"))
    again = CT.CornerConfig.from_dict(cfg.to_dict())
    assert again == cfg
    h = CT.make_hparams(cfg, 10, total_steps=40)
    assert float(h["learning_rate"]) == pytest.approx(3e-3) and float(h["total_steps"]) == 40.0
    assert float(T.learning_rate_at(h, 39)) < 1e-5  # cosine to 0 over the step limit
    with pytest.raises(ValueError, match="unknown"):
        CT.CornerConfig.from_dict({"depht": 2})
    with pytest.raises(ValueError, match="sigma_px"):
        CT.CornerConfig(sigma_px=0.0)


def drawn_batch(n, size, seed=0):
    """Images of bright square gate frames on a dark noisy ground, with their corner labels."""
    rng = np.random.default_rng(seed)
    w, h = size
    images = rng.integers(0, 40, (n, h, w, 3)).astype(np.uint8)
    corners = np.zeros((n, 1, 4, 2), np.float32)
    for i in range(n):
        side = rng.uniform(14, 22)
        x0, y0 = rng.uniform(4, w - side - 5), rng.uniform(4, h - side - 5)
        ix0, iy0, ix1, iy1 = (int(round(v)) for v in (x0, y0, x0 + side, y0 + side))
        images[i, iy0 - 3:iy1 + 4, ix0 - 3:ix1 + 4] = 230
        images[i, iy0:iy1 + 1, ix0:ix1 + 1] = rng.integers(0, 40, (iy1 - iy0 + 1, ix1 - ix0 + 1, 3))
        corners[i, 0] = [[ix0, iy0], [ix1, iy0], [ix1, iy1], [ix0, iy1]]
    return {"images": images, "corners_px": corners, "corner_visible": np.ones((n, 1, 4), bool),
            "mask": np.ones((n, 1), bool)}


def test_tiny_overfit_loss_falls_and_the_gates_decode(monkeypatch):
    """Four drawn gates, 40 Adam steps at the paper rate: the loss falls by more than 10x and
    the eval-mode outputs decode into the four gates within a pixel. (Fresh weights drawn with numpy,
    tests/_fast_compile.py: the UNet's init is a program of many seconds to compile.)"""
    _fast_compile.patch_corner_init_drawn(monkeypatch)
    size = (48, 40)
    cfg = CT.CornerConfig(depth=2, width=8, stride=2, image_size=size, sigma_px=1.5, paf_width_px=2.0,
                          train=T.TrainConfig(learning_rate=1e-2, batch_size=4, flip_prob=0.0, weight_decay=0.0))
    state = CT.create_state(jax.random.PRNGKey(0), cfg, steps_per_epoch=1000)
    batch = drawn_batch(4, size)
    first = None
    for _ in range(40):
        state, m = CT.train_step(state, batch)
        first = float(m["loss"]) if first is None else first
    last = float(m["loss"])
    assert np.isfinite(last) and last < 0.1 * first, (first, last)
    _, out = CT.eval_step(state, batch)
    counts = [CM.match_image(D.decode(o, 2), batch["corners_px"][i], batch["corner_visible"][i])
              for i, o in enumerate(np.asarray(out))]
    s = CM.summarise(counts)
    assert s["gate_recall"] == 1.0 and s["gate_precision"] == 1.0, s
    assert s["corner_error_mean_px"] < 1.0, s
