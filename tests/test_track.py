"""experiments.track and its simulation helpers: flight, oracle detector, end-to-end run."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import _track, track
from gatejax import ekf, fisheye


def test_flight_passes_through_gates_at_capped_speed():
    gates = _track.default_track()
    spacing = np.linalg.norm(gates[:, :3] - np.roll(gates[:, :3], -1, axis=0), axis=1)
    assert np.all(np.abs(spacing - 4.5) < 0.3) and np.ptp(gates[:, 2]) > 0.4
    f = _track.fly(gates, laps=2)
    speed = np.linalg.norm(np.diff(f.position_m, axis=0), axis=1) * f.rate_hz
    assert speed.max() <= 2.0 + 1e-6
    np.testing.assert_array_equal(f.pass_gate, [0, 1, 2, 3, 0, 1, 2, 3, 0])
    for p, k in zip(f.pass_frame, f.pass_gate):
        assert np.linalg.norm(f.position_m[p] - gates[k, :3]) < 0.05
    assert np.all(np.diff(f.pass_frame) > 0)
    # a moved gate: flown through in lap 1, true after the lap boundary only
    new = gates[2] + np.array([1.0, 0.5, 0.0, math.radians(30)])
    g = _track.fly(gates, laps=2, moved=(2, new))
    assert np.linalg.norm(g.position_m[g.pass_frame[6]] - new[:3]) < 0.05
    np.testing.assert_allclose(g.gates_true[g.pass_frame[3], 2], gates[2])
    np.testing.assert_allclose(g.gates_true[g.pass_frame[4] + 1, 2], new)
    with pytest.raises(ValueError):
        _track.fly(gates, laps=1, speed_mps=3.0)


def test_noiseless_oracle_backprojects_to_the_true_gates():
    gates = _track.default_track()
    f = _track.fly(gates, laps=1)
    camera = fisheye.authors_camera()
    poses = f.poses()
    oracle = _track.make_oracle(camera, (3, 4), sigma=0.0,
                                noise=_track.OracleNoise(miss_prob=0.0))
    frames = _track.make_decoder(0.5, camera)(oracle(jax.random.PRNGKey(0), f.gates_true, poses),
                                              poses)
    world, valid = jax.vmap(ekf.detections_to_world, in_axes=(0, None))(frames, camera)
    world, valid = np.asarray(world), np.asarray(valid)
    assert valid.sum() > 300
    for t, k in zip(*np.nonzero(valid)):
        d = np.linalg.norm(gates[:, :3] - world[t, k, :3], axis=1)
        g = int(np.argmin(d))
        assert d[g] < 2e-3 * max(1.0, float(frames.raw[t, k, 2]))
        # world yaw = drone yaw + yaw_relative, modulo pi (symmetric gates)
        assert abs(_track.wrap_half_pi(world[t, k, 3] - gates[g, 3])) < 1e-4
        assert -math.pi / 2 < float(frames.raw[t, k, 3]) <= math.pi / 2


def test_track_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    assert track.main(["--oracle-noise", "1.0", "--laps", "1", "--out", str(out), "--table2",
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
    assert len(t2) == len(track.POSITION_CHANGES_M) * len(track.ORIENTATION_CHANGES_DEG)
    assert all(len(c["trials"]) == 1 and c["trials"][0]["fused_after_move"] > 0 for c in t2.values())
    assert "next-gate error" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [
    [],  # no detector
    ["--oracle-noise", "-1"],
    ["--oracle-noise", "1", "--speed", "3"],
    ["--oracle-noise", "1", "--laps", "0"],
    ["--checkpoint", "/nonexistent/ckpt"],
    ["--oracle-noise", "1", "--checkpoint", "x"],
])
def test_bad_arguments_are_clear_errors(argv, capsys):
    with pytest.raises(SystemExit) as e:
        track.parse_args(argv)
    assert e.value.code == 2
    assert "error:" in capsys.readouterr().err


def test_help():
    with pytest.raises(SystemExit) as e:
        track.parse_args(["--help"])
    assert e.value.code == 0
