"""gatejax.mapping.flight / gatejax.mapping.track (flight, oracle detector, batched filter runs, Table II scoring)
and the experiments.track script (end-to-end run, outputs, one-line errors)."""

import json
import math

import jax
import numpy as np
import pytest

from experiments import track
from gatejax.geometry import fisheye
from gatejax.mapping import ekf
from gatejax.mapping import flight as fl
from gatejax.mapping import track as tr
from tests._checkpoints import assert_clear_error, run_cli, write_checkpoint


def test_flight_passes_through_gates_at_capped_speed():
    gates = fl.default_track()
    spacing = np.linalg.norm(gates[:, :3] - np.roll(gates[:, :3], -1, axis=0), axis=1)
    assert np.all(np.abs(spacing - 4.5) < 0.3) and np.ptp(gates[:, 2]) > 0.4
    f = fl.fly(gates, laps=2)
    speed = np.linalg.norm(np.diff(f.position_m, axis=0), axis=1) * f.rate_hz
    assert speed.max() <= 2.0 + 1e-6
    np.testing.assert_array_equal(f.pass_gate, [0, 1, 2, 3, 0, 1, 2, 3, 0])
    for p, k in zip(f.pass_frame, f.pass_gate):
        assert np.linalg.norm(f.position_m[p] - gates[k, :3]) < 0.05
    assert np.all(np.diff(f.pass_frame) > 0)
    # a moved gate: flown through in lap 1, true after the lap boundary only
    new = gates[2] + np.array([1.0, 0.5, 0.0, math.radians(30)])
    g = fl.fly(gates, laps=2, moved=(2, new))
    assert np.linalg.norm(g.position_m[g.pass_frame[6]] - new[:3]) < 0.05
    np.testing.assert_allclose(g.gates_true[g.pass_frame[3], 2], gates[2])
    np.testing.assert_allclose(g.gates_true[g.pass_frame[4] + 1, 2], new)
    with pytest.raises(ValueError):
        fl.fly(gates, laps=1, speed_mps=3.0)


def test_noiseless_oracle_backprojects_to_the_true_gates():
    gates = fl.default_track()
    f = fl.fly(gates, laps=1)
    camera = fisheye.authors_camera()
    poses = f.poses()
    oracle = tr.make_oracle(camera, (3, 4), sigma=0.0,
                                noise=tr.OracleNoise(miss_prob=0.0))
    frames = tr.make_decoder(0.5, camera)(oracle(jax.random.PRNGKey(0), f.gates_true, poses),
                                              poses)
    world, valid = jax.vmap(ekf.detections_to_world, in_axes=(0, None))(frames, camera)
    world, valid = np.asarray(world), np.asarray(valid)
    assert valid.sum() > 300
    for t, k in zip(*np.nonzero(valid)):
        d = np.linalg.norm(gates[:, :3] - world[t, k, :3], axis=1)
        g = int(np.argmin(d))
        assert d[g] < 2e-3 * max(1.0, float(frames.raw[t, k, 2]))
        # world yaw = drone yaw + yaw_relative, modulo pi (symmetric gates)
        assert abs(tr.wrap_half_pi(world[t, k, 3] - gates[g, 3])) < 1e-4
        assert -math.pi / 2 < float(frames.raw[t, k, 3]) <= math.pi / 2


def test_track_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    # 25 Hz: the flight (and its programs) of the outlier and crowding tests below
    assert track.main(["--oracle-noise", "1.0", "--laps", "1", "--rate", "25", "--out", str(out), "--table2",
                       "--trials", "1", "--no-progress"]) == 0
    report = json.loads((out / "results.json").read_text())
    s = report["summary"]
    assert s["fused"] > 200 and s["fused"] <= s["detections"]
    errs = [r["position_error_m"] for r in report["next_gate_at_pass"]]
    assert len(errs) == 4 and max(errs) < 0.25
    assert max(s["final_map_error_m"]) < 0.15 < max(s["coarse_map_error_m"])
    for name in ("map_error.png", "fig10.png", "top_view.png"):
        assert (out / name).stat().st_size > 10_000
    assert "| 2 m |" in (out / "table2.md").read_text()
    t2 = report["table2"]
    assert len(t2) == len(tr.POSITION_CHANGES_M) * len(tr.ORIENTATION_CHANGES_DEG)
    assert all(len(c["trials"]) == 1 and c["trials"][0]["fused_after_move"] > 0 for c in t2.values())
    # table2.json: the same cells as results.json, the settings they ran with
    saved = json.loads((out / "table2.json").read_text())
    assert saved["cells"] == t2 and saved["config"]["trials"] == 1 and saved["config"]["tol_m"] == 0.25
    for name, cell in saved["cells"].items():
        assert name == tr.cell_name(cell["position_change_m"], cell["orientation_change_deg"])
        assert cell["success_rate"] == np.mean([t["success"] for t in cell["trials"]])
    stdout = capsys.readouterr().out
    assert "next-gate error" in stdout and "table2.json" in stdout
    assert "camera: the authors' calibration at 160x120 (oracle detections)" in stdout


@pytest.mark.parametrize("argv", [
    [],  # no detector
    ["--oracle-noise", "-1"],
    ["--oracle-noise", "1", "--speed", "3"],
    ["--oracle-noise", "1", "--laps", "0"],
    ["--checkpoint", "/nonexistent/ckpt"],
    ["--oracle-noise", "1", "--checkpoint", "x"],
    ["--oracle-noise", "1", "--innovation-gate", "1.5"],
    ["--oracle-noise", "1", "--innovation-gate", "maybe"],
    ["--oracle-noise", "1", "--outlier-prob", "-0.1"],
    ["--checkpoint", "x", "--outlier-prob", "0.1"],
])
def test_bad_arguments_are_clear_errors(argv, capsys):
    assert_clear_error(track.main(argv), capsys.readouterr().err)


def test_padded_flights_have_no_detections_after_their_end():
    gates = fl.default_track()
    flights = [fl.fly(gates, laps=1, rate_hz=10.0), fl.fly(gates, laps=2, rate_hz=10.0)]
    detector = tr.oracle_detector(fisheye.authors_camera(), sigma=1.0)
    cmaps = [fl.coarse_map(np.random.default_rng(i), gates, 0.4, 0.15) for i in range(2)]
    out, gates_true = tr.run_flights(flights, cmaps, detector, rate_hz=10.0)
    n0, n1 = len(flights[0].time_s), len(flights[1].time_s)
    assert out.det_valid.shape[:2] == (2, n1) and gates_true.shape == (2, n1, 4, 4) and n0 < n1
    assert out.det_valid[0, :n0].sum() > 50 and out.det_valid[1].sum() > 100
    assert not out.det_valid[0, n0:].any() and not out.association.gate_mask[0, n0:].any()
    # no measurement after the end: the map only predicts (means stay, covariances grow)
    np.testing.assert_array_equal(out.posterior.mean[0, n0:], np.broadcast_to(out.posterior.mean[0, n0 - 1],
                                                                              out.posterior.mean[0, n0:].shape))
    assert np.all(np.diff(out.posterior.cov[0, n0:, :, 0, 0], axis=0) > 0)


def test_moved_gate_scoring_judges_the_estimate_before_the_gate():
    gates = fl.default_track()
    trials = tr.moved_gate_trials(gates, np.random.default_rng(0), 1, speed_mps=2.0, rate_hz=10.0,
                                  position_std_m=0.4, yaw_std_rad=0.15)
    assert len(trials) == len(tr.POSITION_CHANGES_M) * len(tr.ORIENTATION_CHANGES_DEG)
    for t in trials:  # the drawn gate really moved by the cell's amounts, at the lap boundary
        before, after = t.flight.gates_true[0, t.gate], t.flight.gates_true[-1, t.gate]
        assert 1 <= t.gate <= 3
        assert np.linalg.norm(after[:2] - before[:2]) == pytest.approx(t.position_change_m)
        assert abs(after[3] - before[3]) == pytest.approx(math.radians(t.orientation_change_deg))
    _, _, gates_true, _ = fl.pad_flights([t.flight for t in trials])
    mean = gates_true.copy()
    mean[..., 0] += np.where(np.arange(len(trials)) % 2 == 0, 0.2, 0.3)[:, None, None]  # tol 0.25 m
    T = gates_true.shape[1]
    out = ekf.StepOutput(posterior=ekf.GaussState(mean, np.zeros(mean.shape + (4,))),
                         det_world=None, det_valid=None,
                         association=ekf.Association(None, np.ones((len(trials), T, 4), bool), None, None, None,
                                                     None, np.zeros((len(trials), T, 4), np.int32), None))
    cells = tr.score_moved_gate(trials, out, gates_true, check_frames_before=5, rate_hz=10.0,
                                tol_m=0.25, tol_deg=10.0)
    flat = [t for c in cells.values() for t in c["trials"]]
    assert [t["success"] for t in flat] == [i % 2 == 0 for i in range(len(trials))]
    assert all(t["position_error_m"] == pytest.approx(0.2 if i % 2 == 0 else 0.3) for i, t in enumerate(flat))
    assert all(t["seconds_move_to_check"] > 0.5 for t in flat)
    assert all(t["fused_after_move"] > 0 and t["rejected_after_move"] == 0 for t in flat)


def test_checkpoint_without_camera_is_said_and_used(tmp_path, capsys):
    write_checkpoint(tmp_path / "run", grid=(2, 2))
    out = tmp_path / "out"
    assert track.main(["--checkpoint", str(tmp_path / "run"), "--laps", "1", "--rate", "5", "--out", str(out),
                       "--no-progress", "--detector-noise", "oracle"]) == 0
    stdout = capsys.readouterr().out
    notes = [line for line in stdout.splitlines() if line.startswith("note:")]
    assert notes == [f"note: checkpoint {tmp_path / 'run'} has no camera: using the authors' calibration "
                     "scaled to 160x120"]
    assert json.loads((out / "results.json").read_text())["summary"]["frames"] > 40


@pytest.mark.parametrize("case", ["not-a-checkpoint", "empty-step"])
def test_checkpoint_errors_are_one_line(tmp_path, capsys, case):
    bad = tmp_path / "bad"
    (bad / ("3" if case == "empty-step" else "junk")).mkdir(parents=True)
    code = track.main(["--checkpoint", str(bad), "--out", str(tmp_path / "o"), "--no-progress"])
    assert_clear_error(code, capsys.readouterr().err, str(bad))


def test_console_error_has_no_traceback(tmp_path, capsys):
    """The real command line once (a checkpoint error); a parse error's message in process."""
    (tmp_path / "empty").mkdir()
    proc = run_cli("experiments.track", "--checkpoint", tmp_path / "empty", "--out", tmp_path / "o")
    assert_clear_error(proc, proc.stderr, "no checkpoint under")
    assert_clear_error(track.main(["--oracle-noise", "-0.5"]), capsys.readouterr().err, "--oracle-noise must be in [0, 20]")


def test_help():
    assert track.main(["--help"]) == 0


def _next_gate_errors(flight, out, gates_true):
    return np.array([r["position_error_m"] for f in range(gates_true.shape[0]) for r in
                     tr.next_gate_errors(flight, out.posterior.mean[f], gates_true[f])])


def test_outlier_gate_keeps_the_next_gate_error_of_clean_detections():
    """Oracle detections, 20 % of them gross errors (``OracleNoise.outlier_prob``): the
    ungated filter's next-gate error grows several-fold, the gated one stays near the clean
    one. On clean detections the gate rejects no more than its 1 - p (the filter's R is
    larger than the oracle's noise, so it rejects none here) and changes nothing."""
    gates = fl.default_track()
    flight = fl.fly(gates, 2, 2.0, 25.0)
    camera = fisheye.authors_camera((160, 120))
    cmaps = [fl.coarse_map(np.random.default_rng(i), gates, 0.4, 0.15) for i in range(3)]

    def run(outlier_prob, gate_prob):
        detector = tr.oracle_detector(camera, 1.0, noise=tr.OracleNoise(outlier_prob=outlier_prob))
        out, gates_true = tr.run_flights([flight] * 3, cmaps, detector, rate_hz=25.0, seed=1,
                                         innovation_gate_prob=gate_prob)
        return out, _next_gate_errors(flight, out, gates_true)

    clean, e_clean = run(0.0, None)
    clean_gated, e_clean_gated = run(0.0, 0.99)
    # clean: the expected rejection rate at most (1 - p) of the tested detections, plus 3 sd
    tested = int(np.isfinite(clean_gated.association.det_mahalanobis2).sum())
    assert tested > 0.99 * clean.det_valid.sum()
    bound = 0.01 * tested + 3 * math.sqrt(0.01 * 0.99 * tested)
    assert int(clean_gated.association.n_rejected.sum()) <= bound
    if int(clean_gated.association.n_rejected.sum()) == 0:
        np.testing.assert_array_equal(e_clean_gated, e_clean)
    noisy, e_off = run(0.2, None)
    gated, e_on = run(0.2, 0.997)
    print(f"next-gate error mean/max (m): clean {e_clean.mean():.3f}/{e_clean.max():.3f}, 20 % outliers "
          f"ungated {e_off.mean():.3f}/{e_off.max():.3f}, gated {e_on.mean():.3f}/{e_on.max():.3f}; "
          f"rejected {int(gated.association.n_rejected.sum())} of {int(gated.det_valid.sum())}")
    assert e_off.mean() > 4 * e_clean.mean() and e_off.max() > 0.25
    assert e_on.mean() < 1.5 * e_clean.mean() + 0.005 and e_on.max() < 0.25
    a = gated.association
    assert 0.1 < a.n_rejected.sum() / gated.det_valid.sum() < 0.2  # most of the 20 % are caught
    assert np.all(a.rejected_of_gate.sum(axis=1) > 0)  # every gate's filter rejected some
    np.testing.assert_array_equal(a.rejected_of_gate.sum(-1), a.n_rejected)
    assert (gated.det_valid.sum() == a.gate_mask.sum() + a.n_unmatched.sum() + a.n_rejected.sum())
    assert int(noisy.association.n_rejected.sum()) == 0


def test_outlier_flags_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    assert track.main(["--oracle-noise", "1.0", "--laps", "1", "--rate", "25", "--out", str(out),
                       "--outlier-prob", "0.2", "--innovation-gate", "0.997", "--no-progress"]) == 0
    report = json.loads((out / "results.json").read_text())
    s = report["summary"]
    assert report["config"]["innovation_gate"] == 0.997 and report["config"]["outlier_prob"] == 0.2
    assert report["config"]["innovation_chi2"] == pytest.approx(16.014, abs=1e-3)
    assert s["rejected"] > 20 and sum(s["rejected_by_gate"]) == s["rejected"]
    assert s["detections"] == s["fused"] + s["unmatched"] + s["rejected"]
    stdout = capsys.readouterr().out
    assert f"{s['rejected']} rejected by the outlier gate (chi-square 0.997, d2 < 16.01; per gate: " in stdout
    # off by default: no rejections, the config says so (JSON null, not Infinity)
    assert track.main(["--oracle-noise", "1.0", "--laps", "1", "--rate", "25", "--out", str(out),
                       "--outlier-prob", "0.2", "--no-progress"]) == 0
    report = json.loads((out / "results.json").read_text())
    assert report["config"]["innovation_gate"] is None and report["config"]["innovation_chi2"] is None
    assert report["summary"]["rejected"] == 0 and report["summary"]["unmatched"] > 0
    assert "0 rejected by the outlier gate (off;" in capsys.readouterr().out


def test_crowded_detections_are_counted_and_radius_zero_is_the_plain_filter():
    """On the default track gates meet in the image (the next one seen beside the one ahead):
    a crowding radius leaves some detections out and the summary counts them; radius 0 gives
    exactly the filter without the rule."""
    import dataclasses

    gates = fl.default_track()
    flight = fl.fly(gates, 1, 2.0, 25.0)
    cmap = fl.coarse_map(np.random.default_rng(0), gates, 0.4, 0.15)
    plain = tr.oracle_detector(fisheye.authors_camera((160, 120)), 1.0)
    runs = {}
    for radius in (0.0, 40.0):
        detector = dataclasses.replace(plain, crowd_radius_px=radius)
        out, gates_true = tr.run_flights([flight], [cmap], detector, rate_hz=25.0, seed=1)
        one = jax.tree_util.tree_map(lambda a: a[0], out)
        runs[radius] = (one, tr.flight_summary(flight, gates, cmap, one, gates_true[0])["summary"])
    base, _ = tr.run_flights([flight], [cmap], plain, rate_hz=25.0, seed=1)
    np.testing.assert_array_equal(runs[0.0][0].posterior.mean, base.posterior.mean[0])
    s0, s40 = runs[0.0][1], runs[40.0][1]
    assert s0["crowded"] == 0 and 0 < s40["crowded"] < 0.5 * s40["detections"]
    for s in (s0, s40):
        assert s["detections"] == s["fused"] + s["unmatched"] + s["rejected"] + s["crowded"]
    assert s40["fused"] < s0["fused"]
