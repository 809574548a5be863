"""gatejax.geometry.calibration: recovery of known calibrations, agreement with cv2.fisheye.calibrate,
exact Jacobians, and the solver's building blocks on problems with known answers."""

import json
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.geometry import calibration as cal
from gatejax.geometry import calibration_scenes as scenes
from gatejax.geometry import fisheye as fe
from tests._checkpoints import assert_clear_error, run_cli, write_checkpoint

SIZE = (1440, 1080)
BOARD = scenes.checkerboard_points(9, 6, 0.08)
NUM_VIEWS = 12


def _rel_err(estimate, truth, floor):
    err = np.abs(np.asarray(estimate) - truth)
    return err / np.maximum(np.abs(truth), floor) if floor > 0 else err / np.abs(truth)


@pytest.fixture(scope="module")
def planar():
    """Truth (8,), noise-free pixels (V, N, 2) of 12 board views over the whole image, and
    the board poses R (V, 3, 3), t (V, 3)."""
    with jax.enable_x64(True):
        camera = fe.authors_camera(SIZE)
        R, t, pixels = scenes.synthetic_board_views(camera, BOARD, NUM_VIEWS,
                                                 np.random.default_rng(3))
        return np.asarray(cal.camera_to_vector(camera)), pixels, R, t


def test_planar_views_cover_the_image(planar):
    _, pixels, _, _ = planar
    pts = pixels.reshape(-1, 2)
    assert pts.min(0).max() < 0.1 * SIZE[1] and (np.array(SIZE) - pts.max(0)).max() < 0.1 * SIZE[1]


def test_planar_noise_free_recovers_truth(planar):
    truth, pixels, _, _ = planar
    with jax.enable_x64(True):
        result = cal.calibrate_planar(jnp.asarray(pixels), jnp.asarray(BOARD), SIZE)
        assert bool(result.converged)
        # starts far away: f = max(W, H) / pi = 458 px vs 635 px, k = 0
        assert np.all(_rel_err(result.intrinsics, truth, 0) < 1e-6)
        assert float(result.rms_px) < 1e-8


def test_planar_noisy_agrees_with_cv2_within_noise(planar):
    truth, pixels, _, _ = planar
    noise_px = 0.5
    obs = pixels + noise_px * np.random.default_rng(4).normal(size=pixels.shape)
    with jax.enable_x64(True):
        ours = cal.calibrate_planar(jnp.asarray(obs), jnp.asarray(BOARD), SIZE)
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        rms_cv, K, D, _, _ = cv2.fisheye.calibrate(
            [BOARD[None]] * NUM_VIEWS, [o[None] for o in obs], SIZE, np.zeros((3, 3)),
            np.zeros(4), flags=flags, criteria=criteria)
        theirs = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *D.ravel()])
        std = np.asarray(ours.std)
        # both are the least-squares estimate of the same problem: far inside the noise
        assert np.all(np.abs(np.asarray(ours.intrinsics) - theirs) < 0.1 * std)
        assert abs(float(ours.rms_px) - rms_cv) < 1e-6
        # and the noise level is right: the truth is inside a few posterior std
        assert np.all(np.abs(np.asarray(ours.intrinsics) - truth) < 5 * std)
        assert abs(float(ours.rms_px) - noise_px * math.sqrt(2)) < 0.1
        # the lens mapping (extrapolated to the image corners) is off by about the noise
        rms_map, _ = cal.mapping_error_px(ours.intrinsics, jnp.asarray(truth), SIZE)
        assert float(rms_map) < 4 * noise_px


def test_homography_poses_exact_with_true_camera(planar):
    _, pixels, R, t = planar
    with jax.enable_x64(True):
        camera = fe.authors_camera(SIZE)
        R0, t0 = cal.homography_poses(camera, jnp.asarray(pixels), jnp.asarray(BOARD))
        np.testing.assert_allclose(R0, R, atol=1e-9)
        np.testing.assert_allclose(t0, t, atol=1e-9)


@pytest.fixture(scope="module")
def flight():
    """Truth (12,), noise-free pixels (F, P, 2), mask (F, P), gate points, poses."""
    with jax.enable_x64(True):
        return _flight_problem()


def _flight_problem(num_frames=60):
    centres, yaws, coef = scenes.circle_track()
    points = jnp.asarray(scenes.gate_points(centres, yaws))
    poses = jax.tree.map(jnp.asarray, scenes.circle_flight(num_frames, np.random.default_rng(1),
                                                        height_coef=coef))
    truth = jnp.concatenate([cal.camera_to_vector(fe.authors_camera(SIZE)),
                             cal.mount_to_vector(fe.Mount())])
    pixels, mask = cal.flight_pixels(truth, points, poses, SIZE)
    return np.asarray(truth), pixels, mask, points, poses


def test_flight_noise_free_recovers_intrinsics_and_mount(flight):
    truth, pixels, mask, points, poses = flight
    with jax.enable_x64(True):
        assert int(mask.sum()) > 500
        start = np.concatenate([np.asarray(cal.camera_to_vector(cal.initial_camera(SIZE))),
                                [-0.2, 0.0, 0.0, 0.0]])
        result = cal.calibrate_flight(pixels, mask, points, poses, SIZE, jnp.asarray(start))
        assert bool(result.converged)
        # offset_y is 0: relative to 1 m there
        assert np.all(_rel_err(result.calibration, truth, 1.0) < 1e-6)
        nonzero = truth != 0
        assert np.all(_rel_err(result.calibration[nonzero], truth[nonzero], 0) < 1e-6)


def test_flight_residuals_zero_at_truth_and_masked(flight):
    truth, pixels, mask, points, poses = flight
    with jax.enable_x64(True):
        r = cal.flight_residuals(jnp.asarray(truth), pixels, mask, points, poses, SIZE)
        assert float(jnp.max(jnp.abs(r))) < 1e-9
        far = cal.flight_residuals(jnp.asarray(truth), pixels + 1.0, mask, points, poses, SIZE)
        assert float(jnp.sum(far * far)) == pytest.approx(2 * float(mask.sum()))


def test_sensitivity_jacobian_equals_finite_differences():
    with jax.enable_x64(True):
        size = (160, 120)
        calib = jnp.concatenate([cal.camera_to_vector(fe.authors_camera(size)),
                                 cal.mount_to_vector(fe.Mount())])
        rng = np.random.default_rng(5)
        pixels = jnp.asarray(rng.uniform([2, 2], [158, 118], (20, 2)))
        pixels = pixels.at[0].set(jnp.array([calib[2], calib[3]]))  # the principal point
        dist = jnp.asarray(rng.uniform(1, 10, 20))
        pose = fe.Pose(position_m=jnp.array([1.0, -2.0, 1.5]), yaw_rad=0.4,
                       pitch_rad=0.05, roll_rad=-0.1)
        jac, valid = cal.world_jacobian(calib, pixels, dist, pose, size)
        assert jac.shape == (20, 3, 12) and bool(valid.all())
        step = 1e-6 * jnp.maximum(jnp.abs(calib), 1e-2)
        world = jax.vmap(lambda c: cal.backproject_world(c, pixels, dist, pose, size)[0])
        eye = jnp.diag(step)
        fd = jnp.moveaxis((world(calib + eye) - world(calib - eye)) / step[:, None, None],
                          0, -1) / 2
        scale = jnp.max(jnp.abs(fd), axis=(0, 1))  # per parameter
        np.testing.assert_array_less(jnp.max(jnp.abs(jac - fd), axis=(0, 1)), 1e-6 * scale)
        # the offset enters linearly with unit Jacobian
        np.testing.assert_allclose(jac[..., 9:], jnp.broadcast_to(
            fe.rotation_matrix(0.4, 0.05, -0.1), (20, 3, 3)), atol=1e-12)


def test_world_errors_analytic_cases():
    with jax.enable_x64(True):
        size = (160, 120)
        calib = jnp.concatenate([cal.camera_to_vector(fe.authors_camera(size)),
                                 cal.mount_to_vector(fe.Mount())])
        deltas = jnp.concatenate([0.01 * jnp.abs(calib[:8]),
                                  jnp.array([math.radians(1.0), 0.01, 0.01, 0.01])])
        centre = jnp.array([calib[2], calib[3]])
        pose = fe.Pose(position_m=jnp.zeros(3))
        errors = jax.vmap(lambda d: cal.world_errors(calib, deltas, centre, d, pose, size))
        all_linear, all_exact, _ = errors(jnp.array([2.0, 5.0, 10.0]))
        for d, linear, exact in zip((2.0, 5.0, 10.0), all_linear, all_exact):
            # a pitch error rotates the optical axis: chord 2 d sin(delta / 2)
            assert float(exact[8]) == pytest.approx(2 * d * math.sin(math.radians(0.5)),
                                                    rel=1e-9)
            assert float(linear[8]) == pytest.approx(d * math.radians(1.0), rel=1e-9)
            np.testing.assert_allclose(exact[9:], 0.01, rtol=1e-9)
            # on the optical axis only cx, cy move the ray (to first order)
            assert float(jnp.max(linear[jnp.array([0, 1, 4, 5, 6, 7])])) < 1e-9


def test_rodrigues_matches_cv2_and_is_smooth_at_zero():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        rvecs = np.concatenate([rng.normal(size=(5, 3)), np.zeros((1, 3)),
                                [[1e-6, -2e-6, 3e-7]]])
        ours = cal.rodrigues(jnp.asarray(rvecs))
        for rvec, R in zip(rvecs, ours):
            np.testing.assert_allclose(R, cv2.Rodrigues(rvec)[0], atol=1e-12)
        J = jax.jit(jax.jacfwd(cal.rodrigues))(jnp.zeros(3))
        for i in range(3):  # dR/dv_i at 0 = skew(e_i)
            np.testing.assert_allclose(J[..., i], cal._skew(jnp.eye(3)[i]), atol=1e-12)


def test_levenberg_marquardt_rosenbrock():
    def residual(x):
        return jnp.stack([10 * (x[1] - x[0] ** 2), 1 - x[0]])

    with jax.enable_x64(True):
        result = cal.levenberg_marquardt(residual, jnp.array([-1.2, 1.0]))
        np.testing.assert_allclose(result.params, [1.0, 1.0], atol=1e-10)
        assert bool(result.converged)


def test_posterior_covariance_of_linear_least_squares():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(50, 3))
    b = A @ np.array([1.0, -2.0, 0.5]) + 0.1 * rng.normal(size=50)
    with jax.enable_x64(True):
        result = cal.levenberg_marquardt(lambda x, A, b: A @ x - b, jnp.zeros(3),
                                         (jnp.asarray(A), jnp.asarray(b)))
        x_ls, res, _, _ = np.linalg.lstsq(A, b, rcond=None)
        np.testing.assert_allclose(result.params, x_ls, atol=1e-10)
        cov = cal.posterior_covariance(result.normal, result.cost, 50)
        np.testing.assert_allclose(cov, res[0] / 47 * np.linalg.inv(A.T @ A), rtol=1e-8)
        # with every other parameter known, the std is that of a one-parameter fit
        cond = cal.conditional_std(cov, jnp.array([0]))
        np.testing.assert_allclose(cond, np.sqrt(res[0] / 47 / (A[:, 0] @ A[:, 0])),
                                   rtol=1e-8)


def test_cli_help_and_unknown_study(capsys, tmp_path):
    from experiments import calibrate

    assert calibrate.main(["--help"]) == 0 and "--study" in capsys.readouterr().out
    code = calibrate.main(["--study", "nope", "--out", str(tmp_path)])
    assert_clear_error(code, capsys.readouterr().err, "unknown study 'nope'")


@pytest.mark.parametrize("argv, fragment", [
    (["--study", "intrinsics", "--noise-px", "-0.5"], "--noise-px must be >= 0, got -0.5"),
    (["--study", "mount", "--noise-px", "nan"], "--noise-px must be >= 0, got nan"),
    (["--study", "intrinsics", "--trials", "1"], "--trials must be >= 2"),
    (["--study", "mount", "--checkpoint", "x"], "--model is used by the pipeline study only"),
    (["--study", "pipeline", "--no-crowding"], "--no-crowding is for the pipeline study with --model"),
])
def test_cli_bad_arguments(capsys, tmp_path, argv, fragment):
    from experiments import calibrate

    code = calibrate.main(argv + ["--out", str(tmp_path / "o")])
    assert_clear_error(code, capsys.readouterr().err, fragment)
    assert not (tmp_path / "o").exists()


def test_cli_checkpoint_errors_are_one_line(capsys, tmp_path):
    from experiments import calibrate

    (tmp_path / "empty").mkdir()
    for ckpt, fragment in ((tmp_path / "nope", "does not exist"), (tmp_path / "empty", "no checkpoint under")):
        code = calibrate.main(["--study", "pipeline", "--checkpoint", str(ckpt), "--out", str(tmp_path / "o")])
        assert_clear_error(code, capsys.readouterr().err, fragment)
    proc = run_cli("experiments.calibrate", "--study", "pipeline", "--checkpoint", tmp_path / "empty",
                   "--out", tmp_path / "o")
    assert_clear_error(proc, proc.stderr, "no checkpoint under")


def test_pipeline_says_when_the_checkpoint_has_no_camera(capsys, tmp_path):
    from experiments import calibrate

    write_checkpoint(tmp_path / "run", grid=(2, 2))
    args = calibrate.parse_args(["--study", "pipeline", "--checkpoint", str(tmp_path / "run"),
                                 "--out", str(tmp_path / "o"), "--quiet", "--detector-noise", "oracle"])
    detector = calibrate.pipeline_detector(args)
    out = capsys.readouterr().out
    assert out.startswith(f"{tmp_path / 'run'}: GateNet (grid of gate centres, distance, yaw), ")
    assert out.split("\n", 1)[1] == (f"note: checkpoint {tmp_path / 'run'} has no camera: using the "
                                       "authors' calibration scaled to 160x120\n"
                                       "pipeline measurement noise: the oracle's (ekf.default_noise), "
                                       "not fitted to this network\n"
                                       "pipeline crowded detections: off (the oracle's noise)\n")
    assert detector.noise is None and detector.crowd_radius_px == 0
    assert fe.camera_to_dict(detector.camera) == fe.camera_to_dict(fe.authors_camera((160, 120)))
    assert detector.grid == (2, 2)
    camera = fe.camera_to_dict(fe.authors_camera((320, 240)))
    write_checkpoint(tmp_path / "cam", grid=(2, 2), camera=camera)
    args.checkpoint = tmp_path / "cam"
    calibrate.pipeline_detector(args)
    assert capsys.readouterr().out.splitlines()[1] == "pipeline camera: the checkpoint's, 160x120"
    args.detector_noise = None  # the default: the fitted file, which this checkpoint lacks
    code = calibrate.main(["--study", "pipeline", "--checkpoint", str(tmp_path / "cam"), "--out",
                           str(tmp_path / "o"), "--quiet"])
    assert_clear_error(code, capsys.readouterr().err, "no fitted detector noise",
                       "experiments.fit_detector_noise")


def test_pipeline_takes_the_shipped_models_crowding_rule_as_track_does(capsys, tmp_path):
    from experiments import calibrate

    from gatejax.mapping import detector_noise as dn

    shipped = "checkpoints/gatenet-3x4-synth40k"
    radius, _ = dn.crowding_for_checkpoint(shipped)
    assert radius > 0
    for extra, expected in (([], radius), (["--no-crowding"], 0.0)):
        args = calibrate.parse_args(["--study", "pipeline", "--checkpoint", shipped, "--out", str(tmp_path / "o"),
                                     "--quiet", *extra])
        detector = calibrate.pipeline_detector(args)
        assert detector.crowd_radius_px == expected and detector.noise is not None
        line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("pipeline crowded detections:")]
        assert len(line) == 1 and (f"within {radius:g} px" in line[0] if expected else "--no-crowding" in line[0])


def test_mount_study_end_to_end(tmp_path, capsys):
    """A small mount study through the CLI: JSON, plot, and an estimate within its std."""
    import json

    from experiments import calibrate

    assert calibrate.main(["--study", "mount", "--out", str(tmp_path), "--frames", "60", "--trials", "2",
                           "--repeats", "1", "--quiet"]) == 0
    out = json.loads((tmp_path / "mount.json").read_text())
    assert out["names"] == list(cal.CALIBRATION_NAMES) and out["converged"]
    truth, est, std = (np.asarray(out[k]) for k in ("truth", "estimate", "posterior_std"))
    assert np.all(np.abs(est - truth) < 5 * std)
    np.testing.assert_allclose(out["noise_free_estimate"], truth, rtol=1e-6, atol=1e-9)
    assert (tmp_path / "mount_flight.png").stat().st_size > 20_000
    assert "=== mount" in capsys.readouterr().out


def test_world_covariance_is_jacobian_sandwich():
    with jax.enable_x64(True):
        size = (160, 120)
        calib = jnp.concatenate([cal.camera_to_vector(fe.authors_camera(size)),
                                 cal.mount_to_vector(fe.Mount())])
        cov = jnp.diag(jnp.zeros(12).at[8].set(1e-4))  # pitch only, 0.01 rad std
        centre = jnp.array([calib[2], calib[3]])
        world_cov = cal.world_covariance(calib, cov, centre, jnp.asarray(5.0),
                                         fe.Pose(position_m=jnp.zeros(3)), size)
        # on the optical axis a pitch error moves the point by d * dpitch, perpendicular
        assert float(jnp.trace(world_cov)) == pytest.approx((5.0 * 0.01) ** 2, rel=1e-9)


def test_pipeline_with_a_checkpoint_sets_the_oracle_beside_it(capsys, tmp_path):
    from experiments import calibrate

    # a 64x48 network: the study renders and runs it on every frame of the lap (the branch, not
    # the input size, is under test); the posteriors it draws from on this file's problem sizes
    # (12 board views, 60 flight frames: the calibrations compiled once for both)
    write_checkpoint(tmp_path / "run", grid=(2, 2), image_size=(64, 48))
    out = tmp_path / "o"
    assert calibrate.main(["--study", "pipeline", "--checkpoint", str(tmp_path / "run"), "--detector-noise",
                           "oracle", "--pipeline-seeds", "1", "--pipeline-laps", "1", "--pipeline-draws", "2",
                           "--views", str(NUM_VIEWS), "--frames", "60", "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "beside the oracle's" in text and "oracle: final map err m" in text
    assert "the authors' calibration scaled to 64x48" in text  # the network's own camera, not the oracle's
    net = json.loads((out / "pipeline.json").read_text())
    oracle = json.loads((out / "pipeline_oracle.json").read_text())
    assert net["checkpoint"] == str(tmp_path / "run") and oracle["checkpoint"] is None
    assert [r[0] for r in net["table_rows"]] == [r[0] for r in oracle["table_rows"]]
