"""The ego-motion anchors: monocular VO against a hand-built two-view scene with known
motion (OpenCV's undistortion against the project's fisheye projection, the recovered
direction, the lever arm of the camera mount), PnP on gate corners on a few rendered
frames (exact corners and the shipped corner detector), the metrics over the frames an
absolute localiser covers, and the time per pose broken down."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gatejax.egomotion import anchors as A
from gatejax.egomotion import driver as D
from gatejax.egomotion import metrics as EM
from gatejax.egomotion import sequences as S
from gatejax.geometry import fisheye

CAMERA = fisheye.authors_camera((320, 240))


def _project(points_cam):
    return np.array(fisheye.project(CAMERA, np.asarray(points_cam, np.float64)))


def _angle_deg(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return math.degrees(math.acos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1)))


# ----------------------------------------------------------------------------- VO geometry


def test_undistort_inverts_the_projects_fisheye():
    rng = np.random.default_rng(0)
    theta = rng.uniform(0, math.radians(70), 200)
    phi = rng.uniform(-math.pi, math.pi, 200)
    rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    n, ok = A.undistort(CAMERA, _project(rays), max_angle_deg=75)
    assert ok.all()
    np.testing.assert_allclose(n, rays[:, :2] / rays[:, 2:], atol=1e-5)
    _, ok = A.undistort(CAMERA, _project(rays), max_angle_deg=40)
    np.testing.assert_array_equal(ok, theta < math.radians(40))


@pytest.mark.parametrize("motion", ["forward", "sideways and turning"])
@pytest.mark.parametrize("noise_px, max_deg", [(0.0, 1.0), (0.2, 1.5)])
def test_two_view_recovers_the_direction_of_a_hand_built_scene(motion, noise_px, max_deg):
    rng = np.random.default_rng(1)
    # 300 points 3-15 m in front of camera 1 (optical frame: x right, y down, z forward)
    pts = rng.uniform([-8, -5, 3], [8, 5, 15], (300, 3))
    if motion == "forward":
        R, centre = np.eye(3), np.array([0.05, -0.02, 0.4])
    else:
        R = Rotation.from_euler("yx", [0.12, -0.05]).as_matrix()
        centre = np.array([0.3, 0.05, 0.15])
    t = -R @ centre  # x2 = R x1 + t, camera 2's centre at `centre` in camera 1's frame
    px1 = _project(pts)
    px2 = _project(pts @ R.T + t)
    px2 += rng.normal(0, noise_px, px2.shape)
    px2[:20] += rng.uniform(-30, 30, (20, 2))  # and 20 outliers for RANSAC
    n1, ok1 = A.undistort(CAMERA, px1, 80)
    n2, ok2 = A.undistort(CAMERA, px2, 80)
    keep = ok1 & ok2
    view = A.two_view(n1[keep], n2[keep], threshold=1.0 / float(CAMERA.fx))
    assert view is not None and view.inliers >= 250
    assert _angle_deg(view.direction, centre) < max_deg
    assert np.linalg.norm(Rotation.from_matrix(view.rotation @ R.T).as_rotvec()) < math.radians(max_deg / 5)
    again = A.two_view(n1[keep], n2[keep], threshold=1.0 / float(CAMERA.fx))
    np.testing.assert_array_equal(again.direction, view.direction)  # seeded: the same points, the same pose


def test_two_view_gives_up_without_enough_points():
    assert A.two_view(np.zeros((4, 2)), np.zeros((4, 2)), 1e-2) is None


def test_vo_step_undoes_the_mount_lever_arm():
    # a body step with a yaw turn: the camera centre moves by the step plus the mount offset's swing
    mount = fisheye.Mount()
    R0 = S.rotation_matrix(np.array([0.3, -0.1, 0.05]))
    R1 = S.rotation_matrix(np.array([0.45, -0.05, 0.1]))
    p0, p1 = np.array([1.0, 2.0, 1.5]), np.array([1.25, 2.1, 1.55])
    o = np.asarray(mount.offset_m)
    c0, c1 = p0 + R0 @ o, p1 + R1 @ o
    M = np.asarray(fisheye.mount_rotation(mount))  # optical -> body (float32: the reference)
    d_cam = M.T @ (R0.T @ (c1 - c0))
    body_step = R0.T @ (p1 - p0)
    got = A.vo_step(d_cam / np.linalg.norm(d_cam), body_step, R0, R1, mount)
    np.testing.assert_allclose(got, body_step, atol=1e-6)
    np.testing.assert_allclose(A.mount_rotation(mount), M, atol=1e-6)


def test_track_follows_a_shifted_texture():
    rng = np.random.default_rng(2)
    import cv2

    img = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.uint8), (5, 5), 1.5)
    shifted = np.roll(img, (2, 3), axis=(0, 1))
    p0, p1 = A.track(img, shifted)
    inner = (p0[:, 0] > 10) & (p0[:, 0] < 150) & (p0[:, 1] > 10) & (p0[:, 1] < 110)
    assert inner.sum() > 30
    np.testing.assert_allclose(np.median(p1[inner] - p0[inner], axis=0), [3, 2], atol=0.1)


def test_ypr_of_rotation_inverts_rotation_matrix():
    ypr = np.random.default_rng(3).uniform([-math.pi, -1.3, -1.3], [math.pi, 1.3, 1.3], (100, 3))
    np.testing.assert_allclose(A.ypr_of_rotation(S.rotation_matrix(ypr)), ypr, atol=1e-9)


# ----------------------------------------------------------------------------- metrics over covered frames


def test_metrics_with_a_mask():
    k = np.arange(101, dtype=np.float64)
    truth = np.stack([k, np.zeros_like(k), np.zeros_like(k)], -1)
    est = truth + np.stack([np.zeros_like(k), 0.01 * k, np.zeros_like(k)], -1)
    whole = EM.summary(est, truth)
    every = EM.summary(est, truth, np.ones(101, bool))
    assert every.pop("frames") == 101 and every.pop("frames_valid") == 101
    assert every == whole
    valid = np.ones(101, bool)
    valid[40:60] = False
    est_gap = np.where(valid[:, None], est, np.nan)  # no position where invalid: must not be read
    s, e, err = EM.relative_errors(est_gap, truth, 10.0, valid=valid)
    assert valid[s].all() and valid[e].all() and np.isfinite(err).all()
    # a start at 35 cannot end at 45: the nearest valid end within 20 % of 10 m is none (60 is 25 m away)
    assert 35 not in s and 32 not in s and 30 in s
    got = EM.summary(est_gap, truth, valid)
    assert got["frames_valid"] == 81
    assert got["rmse_unaligned_m"] == pytest.approx(math.sqrt(np.mean((0.01 * k[valid]) ** 2)), abs=1e-12)


def test_pose_times_are_medians_and_their_sum():
    clock = {"resize": [0.001] * 5 + [0.002, 0.003, 0.010], "canny": [0.0005] * 8,
             "stack": [0.0002, 0.0003, 0.0001], "network": [0.02, 0.03, 0.5]}
    t = D.pose_times(clock)
    assert t["ms_resize"] == pytest.approx(1.0) and t["ms_network"] == pytest.approx(30.0)
    assert t["ms_per_pose"] == pytest.approx(1.0 + 0.5 + 0.2 + 30.0)
    assert t["ms_per_pose_parts"] == {k: t[f"ms_{k}"] for k in ("canny", "resize", "stack", "network")}
    totals = 1e3 * (np.array([0.02, 0.03, 0.5]) + [0.0002, 0.0003, 0.0001] + [0.002, 0.003, 0.010] + 0.0005)
    assert t["ms_per_pose_median"] == pytest.approx(np.median(totals))
    assert t["ms_per_pose_mean"] == pytest.approx(np.mean(totals))


# ----------------------------------------------------------------------------- PnP on rendered frames

FRAMES = 10
START = 40  # one to three whole gates in view from here on


@pytest.fixture(scope="module")
def fast_compile():
    """The localiser and the corner network compiled without LLVM's optimisations and with
    XLA's classic fusion emitters: the same programs, half the compile time on CPU."""
    import jax

    from gatejax.detectors.corners import driver as cdriver
    from gatejax.detectors.corners import model as CM
    from gatejax.mapping import localise as lo

    options = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
    run = jax.jit(lo.make_localiser().__wrapped__, compiler_options=options)
    patch = pytest.MonkeyPatch()
    patch.setattr(A, "_localiser", lambda: run)
    patch.setattr(cdriver, "_apply", jax.jit(CM.apply_eval, static_argnums=(2,), compiler_options=options))
    yield
    patch.undo()


@pytest.fixture(scope="module")
def head():
    """Ten frames of the evaluation flight with gates in view, as a sequence and its RGB frames."""
    f = S.EVAL.flight()
    window = slice(START, START + FRAMES)
    cut = dataclasses.replace(f, time_s=f.time_s[window], position_m=f.position_m[window],
                              ypr_rad=f.ypr_rad[window], gates_true=f.gates_true[window])
    seq, rgb = S.render_flight(cut, (160, 120))
    return seq, rgb


def test_flight_of_a_sequence_gives_back_its_poses(head):
    seq, _ = head
    f = A.flight_of(seq, S.track("eight-eval"))
    np.testing.assert_allclose(S.rotation_matrix(f.ypr_rad), seq.rotation, atol=1e-9)
    assert f.gates_true.shape == (FRAMES, 6, 4) and f.rate_hz == pytest.approx(30.0)


def test_pnp_anchor_on_exact_and_detected_corners(head, fast_compile):
    seq, rgb = head
    gates = S.track("eight-eval")
    camera = fisheye.authors_camera((160, 120))
    exact = A.pnp_anchor(seq, gates, camera)
    assert exact["corners"].startswith("ground truth") and exact["frames"] == FRAMES - (S.STACK - 2)
    assert exact["frames_valid"] == exact["frames"] and exact["coverage"] == 1.0  # a whole gate in every frame
    assert exact["rmse_unaligned_m"] < 1e-3  # exact corners: PnP is exact (1.6 m of flight: too short for t_rel)
    assert len(exact["frames_without_pose"]) == exact["frames"] - exact["frames_valid"]
    from gatejax.detectors.corners import checkpoint as cck

    variables, config, _, _ = cck.load("corners-centres-synth10k")
    assert A.detector_matches((160, 120), tuple(config.image_size))
    assert not A.detector_matches((64, 48), tuple(config.image_size))
    found = A.pnp_anchor(seq, gates, camera, rgb, (variables, config))
    assert found["corners"] == "detector at 160x120" and found["associated"] >= 5
    # the detector's corners on these racing frames are pixels off: PnP localises some frames, metres off
    assert 2 <= found["frames_valid"] < found["frames"] and found["corner_error_median_px"] < 5.0
    assert found["rmse_unaligned_m"] < 5.0
    assert found["frames_without_pose"] == [k + S.STACK - 2 for k in range(found["frames"])
                                            if not found["track"].ok[k + S.STACK - 2]]
    assert found["ms_per_pose"] == pytest.approx(found["ms_detect"] + found["ms_pnp"])


# ----------------------------------------------------------------------------- the network as the motion model


def test_fuse_motion_equals_filterpys_kalman_filter():
    from filterpy.kalman import KalmanFilter

    from gatejax.egomotion import fusion as F

    rng = np.random.default_rng(4)
    n = 60
    rotation = S.rotation_matrix(np.stack([np.linspace(0, 3, n), 0.1 * np.ones(n), np.zeros(n)], -1))
    truth_rel = np.tile([0.25, 0.02, 0.0], (n, 1))
    truth = S.integrate(np.zeros(3), rotation, truth_rel)
    relative = truth_rel + rng.normal(0, 0.03, (n, 3))  # the network's error
    ok = rng.random(n + 1) < 0.5
    ok[20:40] = False  # a U-turn without a gate
    cov = np.stack([np.diag(rng.uniform(0.01, 0.05, 3) ** 2) for _ in range(n + 1)])
    pnp = truth + rng.normal(0, 0.03, (n + 1, 3))
    pnp[50] += 5.0  # an outlier for the gate
    ok[50] = True
    config = F.MotionFilterConfig(motion_std_m=0.03)
    got = F.fuse_motion(truth[0], rotation, relative, pnp, cov, ok, config)
    kf = KalmanFilter(dim_x=3, dim_z=3)
    kf.x, kf.P, kf.F, kf.H = truth[0].copy(), 0.05 ** 2 * np.eye(3), np.eye(3), np.eye(3)
    ref = []
    for i in range(n + 1):
        if i:
            R = rotation[i - 1]
            kf.predict(u=relative[i - 1], B=R, Q=R @ (0.03 ** 2 * np.eye(3)) @ R.T)
        meas_cov = cov[i] + 1e-6 * np.eye(3)
        y = pnp[i] - kf.x
        if ok[i] and y @ np.linalg.solve(kf.P + meas_cov, y) <= F.CHI2_3_999:
            kf.update(pnp[i], R=meas_cov)
        ref.append(kf.x.copy())
    np.testing.assert_allclose(got["position_m"], np.asarray(ref), atol=1e-9)
    assert got["rejected"][50] and not got["used"][50] and not got["used"][20:40].any()
    assert got["resets"] == []
    # the fused track beats the network alone (whose drift PnP takes out)
    err = np.linalg.norm(got["position_m"] - truth, axis=1)
    err_net = np.linalg.norm(S.integrate(truth[0], rotation, relative) - truth, axis=1)
    assert err.mean() < err_net.mean()
    # a network that drifts off (twice the speed) in a gap: the gate refuses PnP, then restarts at it
    biased = F.fuse_motion(truth[0], rotation, 2 * relative, pnp, cov, np.arange(n + 1) >= 30, config)
    first = biased["resets"][0]
    assert biased["rejected"][30:first + 1].all() and first == 30 + config.reset_after - 1
    np.testing.assert_array_equal(biased["position_m"][first], pnp[first])
