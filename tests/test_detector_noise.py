"""The detector noise fitted to a network's errors (gatejax.mapping.detector_noise) and its use in the EKF."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.detectors.gatenet import encoding
from gatejax.geometry import fisheye
from gatejax.mapping import detector_noise as dn
from gatejax.mapping import ekf
from tests._checkpoints import assert_clear_error, write_checkpoint

CAMERA = fisheye.authors_camera((160, 120))


def _frame(raw, yaw=0.3):
    pose = fisheye.Pose(jnp.array([1.0, -2.0, 1.5]), jnp.asarray(yaw), jnp.asarray(0.05), jnp.asarray(-0.02))
    raw = jnp.asarray(raw, jnp.float32)
    return ekf.FrameDetections(raw, jnp.ones(raw.shape[0], bool), pose)


def test_fitted_std_interpolates_between_knots_and_holds_beyond():
    noise = ekf.FittedNoise(jnp.array([2.0, 4.0]), jnp.array([[2.0, 3.0, 0.2, 0.1], [4.0, 5.0, 0.6, 0.3]]))
    std = np.asarray(ekf.fitted_raw_std(jnp.array([1.0, 2.0, 3.0, 4.0, 9.0]), noise))
    np.testing.assert_allclose(std[:, 0], [2.0, 2.0, 3.0, 4.0, 4.0])
    np.testing.assert_allclose(std[:, 2], [0.2, 0.2, 0.4, 0.6, 0.6], rtol=1e-6)


def test_world_noise_is_the_raw_noise_carried_through_the_backprojection():
    raw = np.array([[70.0, 50.0, 3.0, 0.2], [120.0, 90.0, 6.0, -0.4]])
    frame = _frame(raw)
    noise = ekf.FittedNoise(jnp.array([3.0, 6.0]), jnp.array([[5.0, 4.0, 0.4, 0.3], [3.0, 2.5, 0.9, 0.5]]))
    R_cam = np.asarray(ekf.detection_noise(frame, CAMERA, noise, ekf.CAMERA))
    np.testing.assert_allclose(np.diagonal(R_cam, axis1=1, axis2=2),
                               np.asarray(ekf.fitted_raw_std(frame.raw[:, 2], noise)) ** 2, rtol=1e-6)
    R = np.asarray(ekf.detection_noise(frame, CAMERA, noise, ekf.WORLD))
    # Monte Carlo: the spread of back-projected samples of the raw noise
    rng = np.random.default_rng(0)
    std = np.asarray(ekf.fitted_raw_std(frame.raw[:, 2], noise))
    for k in range(2):
        draws = raw[k] + 0.05 * std[k] * rng.standard_normal((4000, 4))  # small: the linear regime
        draws[0] = raw[k]  # the detection itself (its world point: the line of sight below), one program
        pts = jax.vmap(lambda r: ekf.raw_to_world(r, CAMERA, frame.pose))(jnp.asarray(draws, jnp.float32))
        pts = np.asarray(pts, np.float64)
        cov = np.cov(pts.T) / 0.05 ** 2
        np.testing.assert_allclose(R[k], cov, atol=0.06 * np.max(np.abs(R[k])))
    # a distance error lies along the line of sight: the largest axis of R's position block
    w, v = np.linalg.eigh(R[1, :3, :3])
    sight = pts[0, :3] - np.array([1.0, -2.0, 1.5])  # detection 1's world point
    cos = abs(v[:, -1] @ sight) / np.linalg.norm(sight)
    assert cos > 0.9  # the camera offset on the body tilts it slightly
    assert np.all(w > 0)


def test_default_noise_path_is_unchanged():
    frame = _frame([[70.0, 50.0, 2.7, 0.2], [20.0, 30.0, 6.0, 0.0]])
    for model in ekf.MODELS:
        np.testing.assert_array_equal(
            np.asarray(ekf.detection_noise(frame, CAMERA, ekf.default_noise(), model)),
            np.asarray(ekf.measurement_noise(frame.raw[:, 2], ekf.default_noise(), model)))
    assert isinstance(ekf.default_config().noise, ekf.NoiseModel)


def test_fit_recovers_the_std_per_distance_bin_and_merges_sparse_bins():
    rng = np.random.default_rng(1)
    d = np.concatenate([rng.uniform(1, 3, 3000), rng.uniform(5, 8, 3000), rng.uniform(8.5, 9, 5)])
    true_std = np.where(d < 4, 1.0, 3.0)[:, None] * np.array([5.0, 4.0, 0.3, 0.2])
    e = rng.standard_normal((len(d), 4)) * true_std
    bins = dn.fit(e, d, (0, 4, 8, 20), "rms", min_per_bin=30)
    assert [b["n"] for b in bins] == [3000, 3005]  # the 5 beyond 8 m joined the bin before
    assert bins[0]["std"]["cx_px"] == pytest.approx(5.0, rel=0.05)
    assert bins[1]["std"]["distance_m"] == pytest.approx(0.9, rel=0.05)
    robust = dn.fit(e, d, (0, 4, 8, 20), "robust")
    assert robust[0]["std"]["yaw_rad"] == pytest.approx(0.2, rel=0.06)
    with pytest.raises(ValueError, match="need at least 30"):
        dn.fit(e[:10], d[:10])


def test_matched_errors_take_the_detected_gate_cells():
    grid, size = (3, 4), (160, 120)
    center = jnp.array([[50.0, 30.0], [130.0, 100.0]])
    target = encoding.encode(center, jnp.array([3.0, 7.0]), jnp.array([0.1, -1.5]), jnp.array([True, True]),
                             grid, size)
    pred = np.array(target)
    pred[0, 1, 1:] += [0.1, -0.05, 0.4, 0.2]  # gate 0 (cell 0, 1): +4 px, -2 px, +0.4 m, +0.2 rad
    pred[2, 3, 4] = 1.55  # gate 1: yaw -1.5 -> 1.55 is an error of 0.05 - pi ... wrapped: +0.0084
    pred[1, 0, 0] = 0.9  # a detection in a cell without a gate
    found = dn.matched_errors(pred[None], np.asarray(target)[None], 0.7, size, CAMERA)
    assert (found["gate_cells"], found["matched"], found["false_positive_cells"]) == (2, 2, 1)
    np.testing.assert_allclose(found["errors"][0], [4.0, -2.0, 0.4, 0.2], atol=1e-5)
    assert found["errors"][1, 3] == pytest.approx(1.55 + 1.5 - math.pi, abs=1e-6)
    assert np.linalg.norm(found["position_error_m"][0]) > 0.4


def test_correlation_time_of_an_ar1_series():
    rng = np.random.default_rng(2)
    rho = 0.9
    z = np.zeros((20000, 2))
    for t in range(1, len(z)):
        z[t] = rho * z[t - 1] + math.sqrt(1 - rho ** 2) * rng.standard_normal(2)
    z[::50, 1] = np.nan  # gaps are skipped
    tau, r = dn.correlation_time(z, 200)
    assert r[1] == pytest.approx(rho, abs=0.02)
    assert tau == pytest.approx((1 + rho) / (1 - rho), rel=0.15)
    white, _ = dn.correlation_time(rng.standard_normal((5000, 1)), 50)
    assert white < 1.5


def _write(path, step=7, grid=(2, 2), tau=None):
    bins = [{"lo_m": 0.0, "hi_m": 4.0, "n": 100, "knot_m": 2.0,
             "bias": dict.fromkeys(dn.CHANNELS, 0.0), "std": dict(zip(dn.CHANNELS, (5.0, 4.0, 0.4, 0.3)))},
            {"lo_m": 4.0, "hi_m": math.inf, "n": 100, "knot_m": 6.0,
             "bias": dict.fromkeys(dn.CHANNELS, 0.0), "std": dict(zip(dn.CHANNELS, (3.0, 2.0, 0.8, 0.5)))}]
    content = dn.to_json(bins, step=step, grid=list(grid), image_size=[160, 120], threshold=0.7)
    content["correlation"] = None if tau is None else {"tau_s": dict(zip(dn.CHANNELS, tau))}
    path.write_text(json.dumps(content))
    return path


def test_load_checks_the_checkpoint_and_inflates_by_the_correlation_time(tmp_path):
    path = _write(tmp_path / "n.json", tau=(0.5, 1.0, 0.02, 0.0))
    noise, content = dn.load(path, step=7, grid=(2, 2), image_size=(160, 120))
    np.testing.assert_allclose(np.asarray(noise.raw_std[1]), [3.0, 2.0, 0.8, 0.5])
    inflated, _ = dn.load(path, rate_hz=50.0)
    np.testing.assert_allclose(np.asarray(inflated.raw_std[1]),
                               [3.0 * 5.0, 2.0 * math.sqrt(50), 0.8, 0.5], rtol=1e-6)  # tau x rate < 1: x1
    with pytest.raises(dn.NoiseFileError, match="fitted for step 7, but the checkpoint has 8"):
        dn.load(path, step=8)
    with pytest.raises(dn.NoiseFileError, match="no detector noise file"):
        dn.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(dn.NoiseFileError, match="not a readable JSON"):
        dn.load(tmp_path / "bad.json")
    assert dn.default_path(tmp_path / "run" / "best") == tmp_path / "run" / dn.FILE
    assert dn.default_path(tmp_path / "ckpt") == tmp_path / "ckpt" / dn.FILE


def test_track_uses_the_fitted_noise_and_says_so(tmp_path, capsys):
    from experiments import track

    run = tmp_path / "run"
    write_checkpoint(run, grid=(2, 2), step=7)
    argv = ["--checkpoint", str(run), "--laps", "1", "--rate", "5", "--no-progress"]
    code = track.main(argv + ["--out", str(tmp_path / "o0")])
    assert_clear_error(code, capsys.readouterr().err, "no fitted detector noise",
                       "python -m experiments.fit_detector_noise --checkpoint")
    _write(dn.default_path(run), step=7, tau=(1.0, 1.0, 1.0, 0.3))
    assert track.main(argv + ["--out", str(tmp_path / "o1")]) == 0
    out = capsys.readouterr().out
    assert "measurement noise: fitted to the network's errors" in out
    assert "stds x sqrt(correlation time x rate): cx_px 1.00 s" in out
    _write(dn.default_path(run), step=3)
    code = track.main(argv + ["--out", str(tmp_path / "o2")])
    assert_clear_error(code, capsys.readouterr().err, "fitted for step 3")


def test_fit_script_help_and_errors(tmp_path, capsys):
    from experiments import fit_detector_noise as fit

    assert fit.main(["--help"]) == 0
    assert "correlation" in capsys.readouterr().out
    code = fit.main(["--checkpoint", str(tmp_path / "nope")])
    assert_clear_error(code, capsys.readouterr().err, "does not exist")
    code = fit.main(["--checkpoint", str(tmp_path), "--split", "test"])
    assert_clear_error(code, capsys.readouterr().err, "--split")
    code = fit.main(["--checkpoint", str(tmp_path), "--edges", "3,2"])
    assert_clear_error(code, capsys.readouterr().err, "--edges")


def test_second_gate_px_and_matched_errors_with_all_labelled_gates():
    centers = np.array([[[10.0, 10.0], [40.0, 10.0], [10.0, 50.0], [0.0, 0.0]],
                        [[90.0, 60.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    mask = np.array([[True, True, True, False], [True, False, False, False]])
    d = dn.second_gate_px(np.array([[12.0, 10.0], [90.0, 60.0]]), centers, mask)
    np.testing.assert_allclose(d, [28.0, np.inf])
    # matched_errors: the detection of the first gate has the second 28 px away
    grid, size = (3, 4), (160, 120)
    target = encoding.encode(jnp.asarray(centers[0, :3]), jnp.array([3.0, 7.0, 5.0]), jnp.zeros(3),
                             jnp.ones(3, bool), grid, size)
    pred = np.array(target)
    pred[0, 0, 1] += 2.0 / 40.0  # gate 0 at (12, 10)
    found = dn.matched_errors(pred[None], np.asarray(target)[None], 0.7, size, None, centers[:1], mask[:1])
    assert found["matched"] == 3
    first = int(np.argmin(found["measured_distance_m"]))
    np.testing.assert_allclose(found["center_px"][first], [12.0, 10.0], atol=1e-4)
    assert found["second_gate_px"][first] == pytest.approx(28.0, abs=1e-4)


def test_fit_crowding_recovers_the_radius_of_a_blending_detector():
    """A synthetic detector whose errors are 3x larger when a second gate is within 30 px of
    the detection: the fit finds 30 px; one that does not blend, or blends less than the
    factor, gets radius 0."""
    rng = np.random.default_rng(3)
    second = np.concatenate([rng.uniform(0.0, 150.0, 6000), np.full(3000, np.inf)])
    z = rng.standard_normal((len(second), 3))
    blended = z * np.where(second < 30.0, 3.0, 1.0)[:, None] * np.array([1.0, 0.5, 1.0])  # cy stays
    fit = dn.fit_crowding(blended, second)
    assert fit["radius_px"] == 30.0 and fit["factor"] == dn.CROWD_FACTOR
    assert fit["alone"]["n"] == 3000 and fit["alone"]["rms_z"]["cx_px"] == pytest.approx(1.0, rel=0.05)
    rows = {(b["lo_px"], b["hi_px"]): b for b in fit["bins"]}
    assert rows[(20.0, 25.0)]["ratio"]["distance_m"] == pytest.approx(3.0, rel=0.15)
    assert rows[(40.0, 50.0)]["ratio"]["cx_px"] == pytest.approx(1.0, rel=0.15)
    assert dn.fit_crowding(z, second)["radius_px"] == 0.0
    assert dn.fit_crowding(z * np.where(second < 30.0, 1.3, 1.0)[:, None], second)["radius_px"] == 0.0
    assert dn.fit_crowding(z * np.where(second < 30.0, 1.3, 1.0)[:, None], second, factor=1.2)["radius_px"] == 30.0
    # the run starts at the nearest judged bin: a blend only at 60-80 px is not a crowd
    assert dn.fit_crowding(z * np.where((second >= 60) & (second < 80), 3.0, 1.0)[:, None], second)["radius_px"] == 0
    with pytest.raises(ValueError, match="alone in their image"):
        dn.fit_crowding(z[:6000], second[:6000])


def test_old_files_load_without_crowding_and_new_ones_with_it(tmp_path):
    old = _write(tmp_path / "old.json", tau=(1.0, 1.0, 1.0, 0.3))  # the format before crowding
    noise, content = dn.load(old, step=7, grid=(2, 2), image_size=(160, 120), rate_hz=50.0)
    assert noise.raw_std.shape == (2, 4) and dn.crowd_radius_px(content) == 0.0
    radius, text = dn.crowding_for_checkpoint(tmp_path, str(old))
    assert radius == 0.0 and "holds no crowding radius" in text
    new = json.loads(old.read_text())
    new["crowding"] = {"radius_px": 40.0, "factor": 1.5}
    (tmp_path / "new.json").write_text(json.dumps(new))
    radius, text = dn.crowding_for_checkpoint(tmp_path, str(tmp_path / "new.json"))
    assert radius == 40.0 and "within 40 px are not fused" in text
    assert dn.crowding_for_checkpoint(tmp_path, "oracle")[0] == 0.0
    new["crowding"] = {"radius_px": -1}
    (tmp_path / "bad.json").write_text(json.dumps(new))
    with pytest.raises(dn.NoiseFileError, match="crowding radius"):
        dn.crowding_for_checkpoint(tmp_path, str(tmp_path / "bad.json"))


def test_track_leaves_out_crowded_detections_unless_told(tmp_path, capsys):
    from experiments import track

    run = tmp_path / "run"
    write_checkpoint(run, grid=(2, 2), step=7)
    path = _write(dn.default_path(run), step=7, tau=(1.0, 1.0, 1.0, 0.3))
    content = json.loads(path.read_text())
    content["crowding"] = {"radius_px": 40.0, "factor": 1.5}
    path.write_text(json.dumps(content))
    argv = ["--checkpoint", str(run), "--laps", "1", "--rate", "5", "--no-progress"]
    assert track.main(argv + ["--out", str(tmp_path / "o1")]) == 0
    out = capsys.readouterr().out
    assert "crowded detections: detections with two or more predicted gates within 40 px are not fused" in out
    s = json.loads((tmp_path / "o1" / "results.json").read_text())["summary"]
    assert s["detections"] == s["fused"] + s["unmatched"] + s["rejected"] + s["crowded"]
    assert track.main(argv + ["--out", str(tmp_path / "o2"), "--no-crowding"]) == 0
    assert "crowded detections: fused like any other (--no-crowding)" in capsys.readouterr().out
    assert json.loads((tmp_path / "o2" / "results.json").read_text())["summary"]["crowded"] == 0
    code = track.main(["--oracle-noise", "1", "--no-crowding", "--out", str(tmp_path / "o3")])
    assert_clear_error(code, capsys.readouterr().err, "--no-crowding")
