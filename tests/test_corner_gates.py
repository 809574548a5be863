"""gatejax.detectors.corners.gates: GateNet's labels from a gate's four corners, against the renderer's labels."""

import jax
import numpy as np
import pytest

from gatejax.data import audr, synthetic
from gatejax.detectors.corners import gates as cg
from gatejax.detectors.gatenet import encoding

SIZE = (160, 120)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("cg") / "set"
    synthetic.generate_dataset(root, samples=30, seed=11, size=SIZE, workers=1, progress=False)
    return audr.read_dataset(root, size=SIZE)


def test_the_renderers_corners_give_its_centre_distance_and_yaw(rendered):
    """Labels come from the 3-D geometry, the corners too: one-gate PnP on the exact corners
    must return the label's centre pixel, distance and relative yaw (with the drone's pitch and
    roll of every scene, and the camera's 18 deg mount)."""
    ds = rendered
    whole = ds.mask & ds.corner_visible.all(-1)  # every corner in the image and the lens's field
    assert whole.sum() >= 20
    with jax.enable_x64(True):
        q = cg.quantities(ds.camera, ds.corners_px[whole])
    assert q["ok"].all()
    np.testing.assert_allclose(q["center_px"], ds.center_px[whole], atol=2e-3)
    np.testing.assert_allclose(q["distance_m"], ds.distance_m[whole], rtol=1e-5, atol=1e-5)
    d_yaw = np.asarray(encoding.yaw_difference(q["yaw_rad"], ds.yaw_rad[whole]))
    assert np.abs(d_yaw).max() < 1e-4
    assert np.abs(ds.yaw_rad[whole]).max() > 0.3  # the check sees real yaws, of both signs
    assert (ds.yaw_rad[whole] > 0.1).any() and (ds.yaw_rad[whole] < -0.1).any()
    # a 1 px error in one corner moves the answer: the test could fail
    moved = ds.corners_px[whole].copy()
    moved[:, 0, 0] += 1.0
    with jax.enable_x64(True):
        q2 = cg.quantities(ds.camera, moved)
    assert np.abs(q2["distance_m"] - ds.distance_m[whole]).max() > 1e-3


def test_the_solvers_run_on_one_shape_whatever_the_number_of_gates(rendered, monkeypatch):
    """Few gates or many, four corners or three: each solver is called on chunks of the one
    padded size (one program each, seconds of CPU to compile), and a gate's answer among 70 is
    its answer alone."""
    ds = rendered
    corners = np.concatenate([ds.corners_px[ds.mask & ds.corner_visible.all(-1)]] * 4)[:70]
    present = np.ones(corners.shape[:2], bool)
    present[1::2, 3] = False  # every other gate on three corners: the upright solver too
    rows = {"solve": [], "upright": []}

    def recorded(name, fn):
        def call(*args):
            rows[name].append(np.shape(args[1 if name == "solve" else 2])[0])
            return fn(*args)
        return call

    monkeypatch.setattr(cg, "_solve_batch", recorded("solve", cg._solve_batch))
    monkeypatch.setattr(cg, "_upright_batch", recorded("upright", cg._upright_batch))
    with jax.enable_x64(True):
        many = cg.quantities(ds.camera, corners, present=present)
        few = cg.quantities(ds.camera, corners[:5], present=present[:5])
    assert set(rows["solve"]) == set(rows["upright"]) == {cg._SMALL}
    # 35 gates of each kind padded to 64, then the five's three and two to 8
    assert len(rows["solve"]) == len(rows["upright"]) == 64 // cg._SMALL + 1
    assert many["ok"].mean() > 0.9
    for k in many:
        np.testing.assert_allclose(few[k], many[k][:5], rtol=1e-9, atol=1e-9, err_msg=k)


def test_grid_follows_the_encoders_cell_rule(rendered):
    """grid() of the true labels is encoding.encode's target (nearest gate wins a cell)."""
    ds = rendered
    for i in range(len(ds.mask)):
        m = ds.mask[i]
        out = cg.grid(ds.center_px[i][m].astype(np.float64), ds.distance_m[i][m], ds.yaw_rad[i][m],
                      np.ones(m.sum()), (3, 4), SIZE)
        ref = np.asarray(encoding.encode(ds.center_px[i], ds.distance_m[i], ds.yaw_rad[i], m, (3, 4), SIZE))
        np.testing.assert_allclose(out, ref, atol=1e-5)
    assert cg.grid(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), (3, 4), SIZE).sum() == 0


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match=r"\(n, 4, 2\)"):
        cg.quantities(None, np.zeros((2, 3, 2)))
    assert cg.quantities(None, np.zeros((0, 4, 2)))["ok"].shape == (0,)


def test_three_corners_give_the_true_pose_of_an_upright_gate(rendered):
    """A gate with one corner dropped: three points of a square leave P3P's few exact fits;
    the upright prior (the gate stands, the drone flies nearly level) picks the true one,
    and the exact fit from there returns the labels for most gates."""
    ds = rendered
    whole = ds.mask & ds.corner_visible.all(-1)
    corners = ds.corners_px[whole]
    exact, solved = 0, 0
    for m in range(4):
        present = np.ones(corners.shape[:2], bool)
        present[:, m] = False
        with jax.enable_x64(True):
            q = cg.quantities(ds.camera, corners, present=present)
        assert (q["corners"] == 3).all()
        ok = q["ok"]
        solved += int(ok.sum())
        right = ok & (np.linalg.norm(q["center_px"] - ds.center_px[whole], axis=-1) < 1e-3) \
            & (np.abs(q["distance_m"] - ds.distance_m[whole]) < 1e-5)
        assert q["rms_px"][right].max() < 1e-6
        exact += int(right.sum())
    assert solved >= 0.9 * 4 * len(corners)
    # 96 of 112 here (the parallelogram start of before: about 3 in 4); small far gates are the rest
    assert exact >= 0.8 * 4 * len(corners), (exact, solved, 4 * len(corners))
    # fewer than three corners: not solved unless min_corners allows two; bad arguments rejected
    two = np.zeros(corners.shape[:2], bool)
    two[:, :2] = True
    with jax.enable_x64(True):
        assert not cg.quantities(ds.camera, corners, present=two)["ok"].any()
    with pytest.raises(ValueError, match="present"):
        cg.quantities(ds.camera, corners, present=two[:, :3])
    with pytest.raises(ValueError, match="min_corners"):
        cg.quantities(ds.camera, corners, present=two, min_corners=1)


def test_two_corners_place_an_upright_gate_and_four_give_its_box(rendered):
    """Two corners of the 1.5 m opening (a bar: TL-TR or BL-BR) fix an upright gate's
    position up to the drone's small tilt: the distance within 15 % and the centre in the
    label's grid cell for most gates; a post (TL-BL) leaves the turn about it to a weak
    prior, so only the distance is asked there. ``box_px`` of a four-corner gate is its
    corners' box."""
    ds = rendered
    whole = ds.mask & ds.corner_visible.all(-1)
    corners = ds.corners_px[whole]
    cell = np.floor(ds.center_px[whole] / 40.0)
    for pair, cells in (((0, 1), 0.8), ((3, 2), 0.8), ((0, 3), None)):
        present = np.zeros(corners.shape[:2], bool)
        present[:, list(pair)] = True
        with jax.enable_x64(True):
            q = cg.quantities(ds.camera, corners, present=present, min_corners=2)
        ok = q["ok"]
        assert ok.mean() >= 0.9 and (q["corners"] == 2).all()
        rel = np.abs(q["distance_m"] - ds.distance_m[whole]) / ds.distance_m[whole]
        assert np.median(rel[ok]) < 0.15, (pair, np.median(rel[ok]))
        if cells is not None:
            same = (np.floor(q["center_px"] / 40.0) == cell).all(-1)
            assert same[ok].mean() >= cells, (pair, same[ok].mean())
    # a post with the gate's yaw known (GateNet's, in corner_table) is placed like a bar
    post = np.zeros(corners.shape[:2], bool)
    post[:, [0, 3]] = True
    with jax.enable_x64(True):
        q = cg.quantities(ds.camera, corners, present=post, min_corners=2, yaw_prior=ds.yaw_rad[whole],
                          yaw_sigma=0.05)
    ok = q["ok"]
    assert ok.mean() >= 0.9
    assert (np.floor(q["center_px"] / 40.0) == cell).all(-1)[ok].mean() >= 0.8
    rel = np.abs(q["distance_m"] - ds.distance_m[whole]) / ds.distance_m[whole]
    assert np.median(rel[ok]) < 0.1
    with jax.enable_x64(True):
        q = cg.quantities(ds.camera, corners)
    np.testing.assert_allclose(q["box_px"], np.concatenate([corners.min(1), corners.max(1)], 1), atol=1e-3)
    np.testing.assert_allclose(cg.box_quads(q["box_px"][:1])[0].min(0), q["box_px"][0, :2])


def test_gatenet_yaw_is_the_most_confident_explained_cell():
    net = np.zeros((3, 4, 5))
    net[..., 3] = 4.0
    net[0, 1, [0, 4]] = (0.9, 0.3)
    net[1, 1, [0, 4]] = (0.6, -0.2)
    net[2, 3, [0, 4]] = (0.95, 0.7)  # outside the box
    box = np.array([[42.0, 2.0, 118.0, 79.0], [130.0, 90.0, 150.0, 110.0]])
    yaw, found = cg.gatenet_yaw(net, box, np.array([4.5, 40.0]), SIZE)
    assert found.tolist() == [True, False] and yaw[0] == 0.3
    net[0, 1, 0] = 0.2
    yaw, found = cg.gatenet_yaw(net, box[:1], np.array([4.5]), SIZE)
    assert found[0] and yaw[0] == -0.2
    assert not cg.gatenet_yaw(net, box[:1], np.array([4.5]), SIZE, min_confidence=0.7)[1][0]


def test_explained_cells_meet_the_gates_box_at_its_distance():
    """GateNet cells whose box meets a corner gate's corner box and whose distance is within
    the tolerance are the gate's; a farther gate seen through it (distance off) is not."""
    net = np.zeros((3, 4, 5))
    net[..., 3] = 4.0
    net[2, 3, 3] = 12.0  # another gate, far behind
    quad = np.array([[42.0, 2.0], [118.0, 2.0], [118.0, 79.0], [42.0, 79.0]])  # 160x120, cells 40x40
    got = cg.explained(net, quad[None], np.array([4.5]), SIZE)
    want = np.zeros((3, 4), bool)
    want[0:2, 1:3] = True
    np.testing.assert_array_equal(got, want)
    # the far gate's cell meets a wider box but its distance is not the gate's
    wide = quad + np.array([[0, 0], [40, 0], [40, 40], [0, 40]])
    got = cg.explained(net, wide[None], np.array([4.5]), SIZE)
    assert got[2, 3] == False and got[1, 3] and got[2, 2]  # noqa: E712
    # a corner not found (three-corner gates) does not widen the box, wherever its pixel is
    stray = quad.copy()
    stray[2] = [158.0, 118.0]
    found = np.array([[True, True, False, True]])
    np.testing.assert_array_equal(cg.explained(net, stray[None], np.array([4.5]), SIZE, present=found), want)
    assert cg.explained(net, stray[None], np.array([4.5]), SIZE)[2, 2]  # counted, it would
    assert not cg.explained(net, np.zeros((0, 4, 2)), np.zeros(0), SIZE).any()
    with pytest.raises(ValueError, match="distance_tol"):
        cg.explained(net, quad[None], np.array([4.5]), SIZE, distance_tol=0.0)


def test_support_drops_the_corner_gates_the_centre_head_does_not_see(rendered):
    """fusion.fuse(support=N): a solved corner gate of fewer than N corners stays only where a
    centre peak above 0.3 lies in its box at a distance within 50 %; the others are untouched, and
    a dropped gate's centre peak, if any, is what the cell detects."""
    from gatejax.detectors import fusion
    from gatejax.detectors.corners import decode as D

    ds = rendered
    whole = ds.mask & ds.corner_visible.all(-1)
    one = [j for j in range(len(whole)) if whole[j].sum() == 1]
    many = [j for j in range(len(whole)) if whole[j].any() and j not in one[:1]]
    imgs = [one[0]] + many[:4]
    assert len(imgs) == 5
    found, centres = [], []
    for j in imgs:
        g = np.flatnonzero(whole[j])
        found.append(D.Gates(ds.corners_px[j, g].astype(np.float64), np.ones((len(g), 4), bool), np.ones(len(g))))
        centres.append(D.Centres(ds.center_px[j, g].astype(np.float64), np.full(len(g), 0.9),
                                 ds.distance_m[j, g].astype(np.float64), ds.yaw_rad[j, g].astype(np.float64)))

    def edit(i, gates=None, peaks=None):
        found[i] = found[i]._replace(**(gates or {}))
        centres[i] = centres[i]._replace(**(peaks or {}))

    # image 0 (one gate): its peak weak (0.25) and 30 % farther: supports nothing above 0.3
    edit(0, peaks={"score": np.array([0.25]), "distance_m": centres[0].distance_m * 1.3})
    # image 1: its first gate seen as a bar (two corners) with its peak: supported
    bar = found[1].present.copy()
    bar[0, 2:] = False
    edit(1, gates={"present": bar})
    # image 2: the same bar, its peak gone
    bar = found[2].present.copy()
    bar[0, 2:] = False
    edit(2, gates={"present": bar}, peaks={k: v[1:] for k, v in centres[2]._asdict().items()})
    # image 3: two stray corners 3 px apart (a tiny, far bar), a strong peak there but 1 m away
    stray = np.array([[[10.0, 10.0], [13.0, 10.0], [0.0, 0.0], [0.0, 0.0]]])
    edit(3, gates={"corners_px": np.concatenate([found[3].corners_px, stray]),
                   "present": np.concatenate([found[3].present, [[True, True, False, False]]]),
                   "score": np.ones(len(found[3].score) + 1)},
         peaks={"xy_px": np.concatenate([centres[3].xy_px, [[11.5, 10.0]]]),
                "score": np.append(centres[3].score, 0.9), "distance_m": np.append(centres[3].distance_m, 1.0),
                "yaw_rad": np.append(centres[3].yaw_rad, 0.0)})
    # image 4: its first (four-corner) gate's peak gone
    edit(4, peaks={k: v[1:] for k, v in centres[4]._asdict().items()})

    args = (found, ds.camera, (3, 4), SIZE, 2, "centres")
    base = fusion.fuse(*args, centres=centres)
    assert base.counts["unsupported"] == 0
    n = [len(p["distance_m"]) for p in base.poses]
    assert n == [len(g.score) for g in found]  # every gate solved
    assert base.poses[3]["distance_m"][-1] > 10.0  # the stray bar reads as a far gate
    dropped = {3: (2, 3), 4: (2, 3), 5: (0, 2, 3, 4)}  # images losing their first (or the stray, last) gate
    for support, images in dropped.items():
        f = fusion.fuse(*args, centres=centres, support=support)
        assert f.counts["unsupported"] == len(images) and f.counts["solved"] == base.counts["solved"]
        for i, p in enumerate(f.poses):
            gone = ([len(found[i].score) - 1] if i == 3 else [0]) if i in images else []
            keep = [k for k in range(n[i]) if k not in gone]
            assert len(p["distance_m"]) == len(keep), (support, i)
            np.testing.assert_array_equal(p["distance_m"], base.poses[i]["distance_m"][keep])
    # a gate dropped for a weak peak leaves that peak to the cell, counted above its threshold
    r, c = (np.asarray(ds.center_px[imgs[0]][whole[imgs[0]]][0]) // 40).astype(int)[::-1]
    f5 = fusion.fuse(*args, centres=centres, support=5)
    assert fusion.combine(base, 0.2)[1][0, r, c, 3] == pytest.approx(base.poses[0]["distance_m"][0])
    assert fusion.combine(f5, 0.45)[1][0, r, c, 0] == 0.0
    assert fusion.combine(f5, 0.2)[1][0, r, c, 3] == pytest.approx(centres[0].distance_m[0])
    with pytest.raises(ValueError, match="support must be"):
        fusion.fuse(*args, centres=centres, support=2)
    with pytest.raises(ValueError, match="support needs"):
        fusion.fuse(found, ds.camera, (3, 4), SIZE, 2, "none", support=3)
    # a three-corner gate is checked from support 4 on, not at 3 (the gates above have two or four)
    three = found[4].present.copy()
    three[0, 3] = False
    edit(4, gates={"present": three})
    f3, f4 = (fusion.fuse(*args, centres=centres, support=s) for s in (3, 4))
    assert f3.counts["with"][3] == (1, 1) and (f3.counts["unsupported"], f4.counts["unsupported"]) == (2, 3)
