"""Localisation by PnP on gate corners along a simulated flight (gatejax.mapping.localise) and its
script (experiments.localise): corner order, exact poses, the mirror ambiguity of a lone
gate, the 1 px goal, the pose filter, one-line CLI errors."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.data.scenes import gate_corners
from gatejax.geometry import fisheye, pnp
from gatejax.mapping import flight as fl
from gatejax.mapping import localise as lo

CAMERA = fisheye.authors_camera((160, 120))


def test_map_corners_are_the_renderers_order_from_either_side():
    rng = np.random.default_rng(0)
    gates = np.concatenate([rng.uniform(-5, 5, (6, 2)), rng.uniform(1, 3, (6, 1)), rng.uniform(-4, 4, (6, 1))], 1)
    for _ in range(4):
        eye = np.concatenate([rng.uniform(-8, 8, 2), rng.uniform(0.5, 3, 1)])
        ours = np.asarray(lo.map_corners(jnp.asarray(gates), jnp.asarray(eye)))
        ref = np.stack([gate_corners(g[:3], g[3], eye) for g in gates])
        np.testing.assert_allclose(ours, ref, atol=1e-6)


@pytest.fixture(scope="module")
def short_flight():
    """One lap at 10 Hz (116 frames) and the renderer's exact corners along it."""
    f = fl.fly(fl.default_track(), 1, rate_hz=10.0)
    return f, lo.flight_corners(f, CAMERA)


@pytest.fixture(scope="module")
def localiser():
    """One localiser for the module: every flight here has the 10 Hz lap's shapes, so one program."""
    return lo.make_localiser()


@pytest.fixture(scope="module")
def runs(short_flight, localiser):
    f, corners = short_flight
    run = localiser
    out = {}
    with jax.enable_x64(True):
        cam = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), CAMERA)
        for name, kw in {"exact": dict(sigma_px=0.0, drop_prob=0.25),
                         "exact, every frame alone": dict(sigma_px=0.0, drop_prob=0.25, use_last_pose=False),
                         "1 px": dict(sigma_px=1.0, drop_prob=0.1)}.items():
            out[name] = lo.localise_flight(run, cam, f, corners, jax.random.PRNGKey(3), **kw)
    return out


def test_exact_corners_give_the_flights_pose_and_the_lone_gates_mirror_is_resolved(short_flight, runs):
    """Noise-free corners, a quarter dropped: every frame with >= 4 corners gets the true pose
    (to the renderer's float32 projection), lone-gate frames among them (flagged ambiguous:
    the mirror pose behind the gate fits as well) resolved by the last pose; on its own a
    frame without a whole gate has no start."""
    f, _ = short_flight
    res = runs["exact"]
    est, visible = res.estimate, res.visible
    ok = est.status == pnp.Status.OK
    enough = visible.sum((1, 2)) >= 4
    assert ok.sum() >= 70 and np.all(ok == enough), (ok.sum(), enough.sum())
    pos, yaw = lo.frame_errors(est.position_m, est.ypr_rad[:, 0], f)
    assert pos[ok].max() < 1e-4 and yaw[ok].max() < 1e-5, (pos[ok].max(), yaw[ok].max())
    np.testing.assert_allclose(est.ypr_rad[ok, 1:], f.ypr_rad[ok, 1:], atol=1e-5)
    assert est.ambiguous[ok].sum() >= 5 and np.all(est.gates_used[est.ambiguous] == 1)
    assert np.all(est.status[~ok] == pnp.Status.TOO_FEW_CORNERS)
    alone = runs["exact, every frame alone"].estimate
    no_whole = ~visible.all(-1).any(-1)
    assert (no_whole & enough).sum() >= 5
    assert np.all(alone.status[no_whole] != pnp.Status.OK)
    assert np.all(alone.status[~no_whole & enough] == pnp.Status.OK)
    assert (alone.status == pnp.Status.OK).sum() < ok.sum()


def test_one_pixel_noise_meets_the_goal_and_the_filter_helps(short_flight, runs):
    """1 px noise, 10 % of corners dropped, 160x120: mean position error with >= 2 gates
    below 0.25 m (the goal; the thesis: 22.75 m), the fused track below that, and PnP's
    covariance consistent with the errors (median squared Mahalanobis near chi^2_3's 2.37)."""
    f, _ = short_flight
    res = runs["1 px"]
    s = lo.summarise(res.estimate, f)
    assert s["pose_found"] >= 70
    assert s["two_or_more_gates"]["frames"] >= 50 and s["two_or_more_gates"]["mean_m"] < 0.25, s
    fz = lo.fused_summary(res, f)
    assert fz["two_or_more_gates"]["mean_m"] < s["two_or_more_gates"]["mean_m"], (fz, s)
    c = lo.covariance_check(res.estimate, f)
    assert 1.2 < c["median_squared_mahalanobis"] < 4.5 and c["fraction_below_chi2_95"] > 0.8, c


def _reference_filter(z, r, rate, x0, p0, accel, yaw_accel, gate):
    """The constant-velocity Kalman filter written out in numpy, one frame at a time."""
    dt = 1.0 / rate
    f = np.eye(8)
    f[:4, 4:] = dt * np.eye(4)
    q = np.diag([accel ** 2] * 3 + [yaw_accel ** 2])
    qm = np.block([[q * dt ** 3 / 3, q * dt ** 2 / 2], [q * dt ** 2 / 2, q * dt]])
    h = np.hstack([np.eye(4), np.zeros((4, 4))])
    x, p, out, rejected = x0.copy(), p0.copy(), [], []
    for zt, rt in zip(z, r):
        x, p = f @ x, f @ p @ f.T + qm
        y = zt - h @ x
        y[3] = (y[3] + math.pi) % (2 * math.pi) - math.pi
        s = h @ p @ h.T + rt
        if y @ np.linalg.solve(s, y) <= gate:
            k = p @ h.T @ np.linalg.inv(s)
            x = x + k @ y
            p = (np.eye(8) - k @ h) @ p @ (np.eye(8) - k @ h).T + k @ rt @ k.T
            rejected.append(False)
        else:
            rejected.append(True)
        out.append(x.copy())
    return np.array(out), np.array(rejected)


def test_fuse_equals_a_reference_kalman_filter_and_gates_outliers():
    """A straight flight at 1.1 m/s with a yaw wrapping through pi, measured with 0.1 m
    noise and one 5 m outlier: lo.fuse equals the filter written out in numpy (1e-9), the
    outlier is rejected, and the filter halves the measurement error."""
    T, rate = 200, 20.0
    t = np.arange(T) / rate
    truth = np.stack([t, 0.5 * t, np.full(T, 1.5)], 1)
    yaw = np.full(T, math.pi - 0.05) + 0.01 * t
    rng = np.random.default_rng(1)
    std = 0.1
    meas = truth + std * rng.normal(size=truth.shape)
    meas[100] += 5.0
    yaw_meas = (yaw + 0.01 * rng.normal(size=T) + math.pi) % (2 * math.pi) - math.pi  # wraps to -pi
    cov = np.zeros((T, 6, 6))
    cov[:, :3, :3] = std ** 2 * np.eye(3)
    cov[:, 3, 3] = 0.01 ** 2
    zeros = jnp.zeros(T, jnp.int32)
    est = lo.FrameEstimate(
        pose=pnp.CameraPose(jnp.zeros((T, 3, 3)), jnp.zeros((T, 3))), status=zeros, position_m=jnp.asarray(meas),
        ypr_rad=jnp.asarray(np.stack([yaw_meas, np.zeros(T), np.zeros(T)], 1)), covariance=jnp.asarray(cov),
        rms_px=jnp.zeros(T), corners_used=zeros, gates_used=zeros, ambiguous=jnp.zeros(T, bool),
        from_prior=jnp.zeros(T, bool))
    config = lo.FilterConfig(accel_std_mps2=0.5, yaw_accel_std_radps2=0.5)
    with jax.enable_x64(True):
        track = jax.tree.map(np.asarray, lo.fuse(jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), est), rate,
                                                  truth[0], float(yaw[0]), config))
    z = np.concatenate([meas, yaw_meas[:, None]], 1)
    r = cov[:, :4, :4] + config.measurement_floor_m ** 2 * np.eye(4)
    x0 = np.concatenate([truth[0], [yaw[0]], np.zeros(4)])
    p0 = np.diag([config.start_std_m ** 2] * 3 + [config.start_yaw_std_rad ** 2] + [1.0] * 4)
    ref, rejected = _reference_filter(z, r, rate, x0, p0, 0.5, 0.5, config.gate_chi2)
    np.testing.assert_allclose(track.position_m, ref[:, :3], atol=1e-9)
    np.testing.assert_allclose(track.yaw_rad, ref[:, 3], atol=1e-9)
    np.testing.assert_array_equal(track.rejected, rejected)
    assert rejected[100] and rejected.sum() <= 2
    err = np.linalg.norm(track.position_m - truth, axis=1)
    raw = np.linalg.norm(meas - truth, axis=1)
    assert err[20:].mean() < 0.6 * np.delete(raw, 100)[20:].mean()
    assert np.abs(track.yaw_rad - yaw).max() < 0.05  # followed through the wrap at pi


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--laps", "0"], "--laps must be in"),
        (["--noise-levels", "1,x"], "expected comma-separated numbers"),
        (["--drop", "1"], "--drop must be in"),
        (["--sigma", "-1"], "--sigma must be in"),
        (["--size", "160by120"], "WIDTHxHEIGHT"),
        (["--speed", "3"], "--speed must be in"),
    ],
)
def test_script_bad_arguments_are_one_line_errors(argv, message, capsys):
    from experiments import localise

    assert localise.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_script_help(capsys):
    from experiments import localise

    assert localise.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "--noise-levels" in out and "--drop" in out and "--image-size" in out


# ----------------------------------------------------------------------------- association without the truth

from gatejax.detectors.corners.decode import Gates
from gatejax.mapping import association as A

FLIGHT_10HZ = fl.fly(fl.default_track(), 1, rate_hz=10.0)


def _pose(t, shift_m=(0.0, 0.0, 0.0), yaw_off=0.0):
    f = FLIGHT_10HZ
    return pnp.camera_pose_of_drone(fisheye.Pose(jnp.asarray(f.position_m[t] + np.asarray(shift_m)),
                                                 jnp.asarray(f.ypr_rad[t, 0] + yaw_off), *(jnp.asarray(v) for v in f.ypr_rad[t, 1:])))


def _view(t, seed=0, sigma_px=1.0):
    """Frame t's detections: the map gates' corners projected from the true pose, those inside
    the image, 1 px noise, gates with >= 2 corners in shuffled order; and their true gates."""
    rng = np.random.default_rng(seed)
    px, ok = (np.asarray(a) for a in A.predict(CAM64, _pose(t), GATES))
    on = ok & (px[..., 0] >= 0) & (px[..., 0] <= 159) & (px[..., 1] >= 0) & (px[..., 1] <= 119)
    seen = rng.permutation(np.flatnonzero(on.sum(-1) >= 2))
    return px[seen] + sigma_px * rng.normal(size=(len(seen), 4, 2)), on[seen], seen


with jax.enable_x64(True):
    CAM64 = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), CAMERA)
    GATES = jnp.asarray(fl.default_track(), jnp.float64)


@pytest.fixture()
def x64():
    with jax.enable_x64(True):
        yield


def test_association_from_the_last_pose_and_without_one(x64):
    """Four gates in view, detections shuffled: from the last frame's pose the prediction
    matches them all; without any pose the search finds the same assignment, unambiguous."""
    px, on, truth = _view(0)
    assert len(truth) == 4
    fa = A.associate_frame(CAM64, GATES, px, on, _pose(0, (0.1, -0.1, 0.05), 0.03))
    assert fa.source == A.PREDICTED and not fa.ambiguous
    np.testing.assert_array_equal(fa.assignment, truth)
    assert fa.visible.sum() == on.sum() and fa.rms_px < 2.5
    for g_idx, d in zip(truth, range(len(truth))):
        np.testing.assert_allclose(fa.corners_px[g_idx][on[d]], px[d][on[d]])
    cold = A.associate_frame(CAM64, GATES, px, on, None)
    assert cold.source == A.SEARCH and not cold.ambiguous
    np.testing.assert_array_equal(cold.assignment, truth)
    centre = np.asarray(pnp.camera_center(cold.pose))
    assert np.linalg.norm(centre - np.asarray(pnp.camera_center(_pose(0)))) < 0.2


@pytest.mark.parametrize("prior", ["last pose", "none"])
def test_a_false_detection_is_rejected(prior, x64):
    """A fifth gate-like detection where no map gate projects (a real gate's shape moved 25 px)
    is associated with nothing; the real ones keep their gates."""
    px, on, truth = _view(70)
    assert len(truth) >= 2
    fake = px[:1] + np.array([25.0, 18.0])
    det_px, det_on = np.concatenate([px, fake]), np.concatenate([on, np.ones((1, 4), bool)])
    fa = A.associate_frame(CAM64, GATES, det_px, det_on, _pose(69) if prior == "last pose" else None)
    np.testing.assert_array_equal(fa.assignment, np.r_[truth, -1])


def test_a_far_off_last_pose_falls_back_to_the_search(x64):
    """The last pose 3 m and 80 deg off: the prediction matches nothing that verifies, the
    search recovers the true assignment and pose."""
    px, on, truth = _view(0)
    fa = A.associate_frame(CAM64, GATES, px, on, _pose(0, (3.0, -2.0, 0.5), 1.4))
    assert fa.source == A.SEARCH and not fa.ambiguous
    np.testing.assert_array_equal(fa.assignment, truth)
    assert np.linalg.norm(np.asarray(pnp.camera_center(fa.pose)) - np.asarray(pnp.camera_center(_pose(0)))) < 0.2


def test_a_lone_gate_is_ambiguous_without_a_last_pose_and_resolved_with_one(x64):
    """One gate fits every map gate from either side equally well: without a pose there is no
    association (never a confident wrong one); with the last pose the nearest reading wins."""
    px, on, truth = _view(42)
    assert len(truth) == 1 and on.all()
    cold = A.associate_frame(CAM64, GATES, px, on, None)
    assert cold.ambiguous and cold.source == A.NONE and np.all(cold.assignment == -1) and cold.pose is None
    far = A.associate_frame(CAM64, GATES, px, on, _pose(42, (0.5, 0.5, 0.0), 1.2))  # prediction fails, search ties
    assert far.source == A.SEARCH and far.ambiguous
    np.testing.assert_array_equal(far.assignment, truth)


def test_too_few_corners_give_no_association(x64):
    px, on, _ = _view(0)
    on = on & (np.arange(4) < 1)  # one corner per gate
    fa = A.associate_frame(CAM64, GATES, px, on, _pose(0))
    assert fa.source == A.NONE and np.all(fa.assignment == -1) and not fa.visible.any()
    assert A.associate_frame(CAM64, GATES, np.zeros((0, 4, 2)), np.zeros((0, 4), bool), None).source == A.NONE


def test_compare_counts_each_kind_of_error():
    c = A.compare([np.array([0, 1, -1, 2]), np.array([-1, 3])], [np.array([0, 2, 1, -1]), np.array([-1, 3])])
    assert (c["correct"], c["wrong_gate"], c["missed"], c["false_accepted"], c["rejected"]) == (2, 1, 1, 1, 1)
    assert c["frames_wrong"] == 1 and c["wrong_rate"] == pytest.approx(2 / 4)
    with pytest.raises(ValueError, match="inlier_px"):
        A.AssociationConfig(inlier_px=0)
    assert A.AssociationConfig().scaled(720).inlier_px == pytest.approx(4.0 * 4.5)


def test_flight_association_is_never_wrong_and_localises_like_the_truths(short_flight, runs, localiser):
    """The 10 Hz lap's renderer corners with 1 px noise and 10 % dropped, each frame's gates
    (>= 2 corners) as shuffled detections, associated from the known start pose on (the last
    pose forgotten after 1 s): no detection goes to a wrong gate (the track is nearly
    point-symmetric and lone gates fit any map gate, so after a loss it rather associates
    nothing), about half are associated, and PnP on them meets the 0.25 m goal with >= 2 gates."""
    f, corners = short_flight
    res = runs["1 px"]
    with jax.enable_x64(True):
        px, _ = lo.corrupt(jax.random.PRNGKey(3), jnp.asarray(corners.corners_px, jnp.float64),
                           jnp.asarray(corners.visible), 1.0, 0.1)
        px, vis = np.asarray(px), res.visible  # the same draws as the "1 px" run
        rng = np.random.default_rng(1)
        dets, truth = [], []
        for t in range(len(f.time_s)):
            seen = rng.permutation(np.flatnonzero(vis[t].sum(-1) >= 2))
            dets.append(Gates(px[t][seen], vis[t][seen], np.ones(len(seen))))
            truth.append(seen)
        start = pnp.camera_pose_of_drone(fisheye.Pose(jnp.asarray(f.position_m[0]), *(jnp.asarray(v) for v in f.ypr_rad[0])))
        found = A.associate_flight(CAM64, f.gates_true, dets, start, max_age=10)
        c = A.compare(found.assignments, truth)
        assert c["wrong_gate"] == 0 and c["false_accepted"] == 0, c
        assert c["recall"] > 0.45, c
        assert (found.source == A.PREDICTED).sum() > 0.8 * (found.source != A.NONE).sum()
        from gatejax.mapping.corner_flight import localise_detections

        ours = localise_detections(localiser, CAM64, f, found, sigma_px=1.0)
    s = lo.summarise(ours.estimate, f)
    assert s["two_or_more_gates"]["frames"] >= 25 and s["two_or_more_gates"]["mean_m"] < 0.25, s
