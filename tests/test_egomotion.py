"""The two-stream ego-motion network: Eq. 1 / Eq. 2 against hand-built trajectories, the
TUM sequence files, the input stacks and patches, training (loss down, resume), the
metrics against independent computations, and both scripts end to end on a tiny
rendered sequence."""

import dataclasses
import json
import math

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from experiments import evaluate_egomotion, train_egomotion
from gatejax import fisheye
from gatejax.data import tum
from gatejax.egomotion import driver as D
from gatejax.egomotion import metrics as EM
from gatejax.egomotion import model as M
from gatejax.egomotion import sequences as S
from gatejax.egomotion import train as ET
from tests._egomotion_compile import fast_compile_patch

FRAMES = 40
CAMERA = (64, 48)
TINY = dict(input_size=64, width=0.125, batch_size=4)  # one compiled train step for the whole module


@pytest.fixture(scope="module", autouse=True)
def fast_compile():
    """The train step and the network compiled without LLVM's optimisations and with XLA's
    classic fusion emitters (the same programs; a fifth of the compile time on CPU), for every
    test here and the driver and scripts they call."""
    patch = fast_compile_patch()
    yield
    patch.undo()


@pytest.fixture(scope="module")
def rendered():
    f = S.TRAIN.flight()
    head = dataclasses.replace(f, time_s=f.time_s[:FRAMES], position_m=f.position_m[:FRAMES],
                               ypr_rad=f.ypr_rad[:FRAMES], gates_true=f.gates_true[:FRAMES])
    seq, rgb = S.render_flight(head, CAMERA)
    return seq, rgb, head


@pytest.fixture(scope="module")
def seq_dir(rendered, tmp_path_factory):
    seq, rgb, _ = rendered
    root = tmp_path_factory.mktemp("ego") / "tiny"
    return tum.write_sequence(root, rgb, seq.time_s, seq.position_m, seq.quat_xyzw,
                              {"gates": S.track("eight-train").tolist()})


@pytest.fixture(scope="module")
def samples(rendered):
    return D.make_samples(rendered[0], ET.EgoConfig(**TINY))


# ----------------------------------------------------------------------------- poses, Eq. 1 and Eq. 2


def test_eq1_on_a_circle_matches_the_chord_in_the_body_frame():
    # level flight counter-clockwise on a circle, nose along the tangent: each step's chord is
    # r sin(dtheta) forward and r (1 - cos dtheta) to the left, whatever the frame
    r, n = 5.0, 60
    theta = np.arange(n + 1) * 2 * math.pi / n
    pos = np.stack([r * np.cos(theta), r * np.sin(theta), np.full_like(theta, 1.5)], -1)
    ypr = np.stack([theta + math.pi / 2, np.zeros_like(theta), np.zeros_like(theta)], -1)
    rel = S.relative_translations(pos, S.rotation_matrix(ypr))
    d = 2 * math.pi / n
    np.testing.assert_allclose(rel, np.tile([r * math.sin(d), r * (1 - math.cos(d)), 0.0], (n, 1)), atol=1e-12)
    back = S.integrate(pos[0], S.rotation_matrix(ypr)[:-1], rel)
    np.testing.assert_allclose(back, pos, atol=1e-12)


def test_eq1_eq2_round_trip_on_a_racing_flight():
    f = S.racing_flight(S.track("oval"), 1)
    R = Rotation.from_euler("ZYX", f.ypr_rad).as_matrix()  # intrinsic z-y-x: Rz(yaw) Ry(pitch) Rx(roll)
    rel = S.relative_translations(f.position_m, R)
    expected = np.einsum("tji,tj->ti", R[:-1], np.diff(f.position_m, axis=0))
    np.testing.assert_allclose(rel, expected, atol=1e-12)
    assert np.abs(f.ypr_rad[:, 1:]).max() > 0.5  # the turns tilt the body: Eq. 1 is not a yaw-only rotation here
    np.testing.assert_allclose(S.integrate(f.position_m[0], R[:-1], rel), f.position_m, atol=1e-9)


def test_rotations_and_quaternions_against_scipy_and_fisheye():
    ypr = np.random.default_rng(0).uniform([-math.pi, -1.2, -1.2], [math.pi, 1.2, 1.2], (200, 3))
    R = S.rotation_matrix(ypr)
    np.testing.assert_allclose(R, Rotation.from_euler("ZYX", ypr).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(R, np.asarray(fisheye.rotation_matrix(*ypr.T.astype(np.float32))), atol=1e-5)
    q = S.quaternion_of_rotation(R)
    ref = Rotation.from_matrix(R).as_quat()  # (x, y, z, w)
    ref = np.where(ref[:, 3:] < 0, -ref, ref)
    np.testing.assert_allclose(q, ref, atol=1e-12)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(S.rotation_of_quaternion(q), R, atol=1e-12)


def test_racing_flight_brakes_into_turns_and_stays_in_the_hall():
    f = S.racing_flight(S.track("eight-train"), 2, top_speed_mps=8.0, lateral_accel_mps2=15.0)
    speed = np.linalg.norm(np.diff(f.position_m, axis=0), axis=1) * f.rate_hz
    assert speed.max() <= 8.0 + 1e-6 and speed.min() < 6.5  # slower in the turns than on the straights
    from gatejax.data.scenes import HALL

    assert np.all(np.abs(f.position_m[:, 0]) < HALL[0] / 2) and np.all(np.abs(f.position_m[:, 1]) < HALL[1] / 2)
    assert len(f.gates_true) == len(f.time_s) and f.gates_true.shape[1:] == (6, 4)


# ----------------------------------------------------------------------------- TUM files


def test_tum_sequence_round_trip(rendered, seq_dir):
    seq, rgb, _ = rendered
    time_s, pos, quat, grey = tum.read_sequence(seq_dir)
    np.testing.assert_allclose(time_s, seq.time_s, atol=1e-9)
    np.testing.assert_allclose(pos, seq.position_m, atol=1e-9)
    np.testing.assert_allclose(quat, seq.quat_xyzw, atol=1e-9)
    np.testing.assert_array_equal(grey, seq.frames)
    np.testing.assert_array_equal(tum.read_sequence(seq_dir, grey=False)[3], rgb)
    rows = np.loadtxt(seq_dir / tum.POSES)  # any TUM reader: 8 columns, '#' comments
    assert rows.shape == (FRAMES, 8)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-8)


def test_tum_reader_names_the_bad_line(tmp_path):
    path = tmp_path / "poses.txt"
    path.write_text("# timestamp tx ty tz qx qy qz qw\n0.0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 1\n")
    with pytest.raises(tum.SequenceError, match=r"poses.txt:3: expected 8"):
        tum.read_poses(path)
    path.write_text("0.0 1 2 3 0 0 0 1\n0.0 1 2 3 0 0 0 1\n")
    with pytest.raises(tum.SequenceError, match="increase"):
        tum.read_poses(path)


# ----------------------------------------------------------------------------- stacks and patches


def test_preprocess_stacks_and_targets(rendered, samples):
    seq = rendered[0]
    assert samples.grey.shape == samples.edges.shape == (FRAMES, 64, 64)
    k = 17
    small = cv2_resize(seq.frames[k], 64)
    np.testing.assert_array_equal(samples.grey[k], small)
    import cv2

    np.testing.assert_array_equal(samples.edges[k], cv2.Canny(small, 250, 300))
    assert set(np.unique(samples.edges)) <= {0, 255}
    b = D.batch_of(samples, np.array([5, 20]))
    assert b["grey"].shape == b["edges"].shape == (2, 64, 64, 6) and b["target_m"].shape == (2, 3)
    for n, end in enumerate([5, 20]):
        for c in range(6):  # oldest first
            np.testing.assert_array_equal(b["grey"][n, ..., c], samples.grey[end - 5 + c])
    # the target of the stack ending at frame i: Eq. 1 between frames i-1 and i
    R = S.rotation_of_quaternion(seq.quat_xyzw)
    np.testing.assert_allclose(b["target_m"][1], R[19].T @ (seq.position_m[20] - seq.position_m[19]), atol=1e-6)
    assert 0.1 < np.linalg.norm(b["target_m"][1]) < 0.35  # 4-10 m/s at 30 Hz


def cv2_resize(frame, size):
    import cv2

    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)


def test_four_56px_patches_at_the_quadrant_centres():
    x = np.random.default_rng(1).integers(0, 255, (2, 224, 224, 6)).astype(np.uint8)
    p = np.asarray(S.extract_patches(x))
    assert p.shape == (2, 56, 56, 24)
    for n, (r, c) in enumerate([(28, 28), (28, 140), (140, 28), (140, 140)]):
        np.testing.assert_array_equal(p[..., 6 * n:6 * n + 6], x[:, r:r + 56, c:c + 56])


def test_network_shapes_at_the_papers_size():
    arch = M.Arch(224)
    variables = M.variable_shapes(arch)
    x = jax.ShapeDtypeStruct((8, 224, 224, 6), np.uint8)
    assert jax.eval_shape(lambda v, g, e: M.apply_eval(v, g, e, arch), variables, x, x).shape == (8, 3)
    both = M.param_count(variables["params"])
    grey = M.param_count(M.variable_shapes(M.Arch(224, edge_stream=False))["params"])
    branch = sum(math.prod(a.shape) for k, v in variables["params"].items() if k.startswith("edges_")
                 for a in jax.tree_util.tree_leaves(v))
    assert branch > 0 and both - grey > branch  # the edge branch, and the wider input of the fusion block
    with pytest.raises(ValueError, match="multiple of 32"):
        M.check_arch(M.Arch(100))


# ----------------------------------------------------------------------------- training


def test_init_is_he_normal_and_seeded():
    arch = M.Arch(64, 0.125)
    a, b = M.init_variables(3, arch), M.init_variables(3, arch)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    k = np.asarray(M.init_variables(4, arch)["params"]["fusion_4a"]["b3"]["Conv_0"]["kernel"])
    assert k.std() == pytest.approx(math.sqrt(2 / (9 * k.shape[2])), rel=0.05)
    assert not np.array_equal(k, np.asarray(a["params"]["fusion_4a"]["b3"]["Conv_0"]["kernel"]))
    assert float(np.asarray(a["batch_stats"]["grey_stem"]["BatchNorm_0"]["var"]).min()) == 1.0


def test_train_steps_lower_the_loss_on_a_fixed_batch(samples):
    state = ET.create_state(ET.EgoConfig(**TINY, learning_rate=1e-3))
    batch = D.batch_of(samples, samples.ends[:4])
    losses = []
    for _ in range(8):
        state, m = ET.train_step(state, batch)
        losses.append(float(m["loss"]))
    assert np.all(np.isfinite(losses)) and losses[-1] < 0.5 * losses[0]


def test_loss_is_the_mean_euclidean_distance():
    rng = np.random.default_rng(2)
    pred, target = rng.normal(size=(8, 3)), rng.normal(size=(8, 3))
    ref = np.mean([math.dist(p, t) for p, t in zip(pred, target)])
    assert float(ET.loss(pred.astype(np.float32), target.astype(np.float32))) == pytest.approx(ref, rel=1e-6)


def test_resume_gives_the_uninterrupted_weights(samples, tmp_path):
    config = ET.EgoConfig(**TINY)
    whole = D.train(config, samples, tmp_path / "whole", steps=3, checkpoint_every=2)

    class Stop(Exception):
        pass

    def stop(step):
        if step == 3:  # after the checkpoint of step 2, before the last one
            raise Stop

    with pytest.raises(Stop):
        D.train(config, samples, tmp_path / "cut", steps=3, checkpoint_every=2, on_step=stop)
    logs = []
    D.train(config, samples, tmp_path / "cut", steps=3, checkpoint_every=2, log=logs.append)
    assert any("resuming" in s and "step 2" in s for s in logs)
    a, _, _ = D.load(tmp_path / "whole")
    b, _, _ = D.load(tmp_path / "cut")
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    fresh = ET.create_state(config).params
    assert not np.array_equal(np.asarray(a["params"]["out"]["kernel"]), np.asarray(fresh["out"]["kernel"]))
    assert [h["step"] for h in whole["history"]] == [3]
    assert (tmp_path / "whole" / "tb").is_dir()
    assert json.loads((tmp_path / "whole" / "config.json").read_text())["width"] == 0.125
    with pytest.raises(D.ResumeError, match="3 steps long"):
        D.train(config, samples, tmp_path / "cut", steps=2)
    with pytest.raises(D.ResumeError, match="learning_rate"):
        D.train(ET.EgoConfig(**TINY, learning_rate=0.02), samples, tmp_path / "cut", steps=4)
    # the rate is constant: a finished 3-step run extended to 4 is a fresh 4-step run
    logs = []
    D.train(config, samples, tmp_path / "cut", steps=4, log=logs.append)
    assert any("resuming" in s and "step 3 of 4" in s for s in logs)
    D.train(config, samples, tmp_path / "four", steps=4, checkpoint_every=10)
    c, meta_c, _ = D.load(tmp_path / "cut")
    d, _, _ = D.load(tmp_path / "four")
    for x, y in zip(jax.tree_util.tree_leaves(c), jax.tree_util.tree_leaves(d)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(c["params"]["out"]["kernel"]), np.asarray(a["params"]["out"]["kernel"]))


# ----------------------------------------------------------------------------- metrics


def test_t_rel_and_rmse_on_a_hand_made_trajectory():
    k = np.arange(101, dtype=np.float64)  # 1 m per frame along x: 100 m
    truth = np.stack([k, np.zeros_like(k), np.zeros_like(k)], -1)
    est = truth + np.stack([np.zeros_like(k), 0.01 * k, np.zeros_like(k)], -1)  # 1 cm of drift per metre
    # every start i: the end is i + d when it exists (error 0.01 d), else the last frame when the
    # segment is still within 20 % of d (error 0.01 (100 - i))
    expected = {}
    for d in (10, 20, 30, 40, 50):
        errs = [0.01 * d if i + d <= 100 else 0.01 * (100 - i) for i in range(101)
                if i + d <= 100 or (i + d - 100) < 0.2 * d]
        expected[d] = errs
    value, per_length = EM.t_rel(est, truth)
    assert [s["length_m"] for s in per_length] == [10, 20, 30, 40, 50]
    for seg in per_length:
        np.testing.assert_allclose(np.sort(seg["errors_m"]), np.sort(expected[int(seg["length_m"])]), atol=1e-12)
    assert value == pytest.approx(np.mean(np.concatenate([expected[d] for d in expected])), abs=1e-12)
    assert EM.rmse(est, truth, align=False) == pytest.approx(math.sqrt(np.mean((0.01 * k) ** 2)), abs=1e-12)
    # aligned: the best yaw and translation by brute force
    best = np.inf
    for yaw in np.linspace(-0.02, 0.02, 4001):
        c, s = math.cos(yaw), math.sin(yaw)
        moved = est @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
        moved += truth.mean(0) - moved.mean(0)
        best = min(best, math.sqrt(np.mean(np.sum((moved - truth) ** 2, 1))))
    assert EM.rmse(est, truth) == pytest.approx(best, abs=1e-6)
    assert EM.rmse(est, truth) < 0.2 * EM.rmse(est, truth, align=False)


def test_rmse_alignment_removes_a_rigid_yaw_and_shift():
    t = np.linspace(0, 2 * math.pi, 200)
    truth = np.stack([5 * np.sin(t), 2 * np.sin(2 * t), 1.5 + 0.3 * np.cos(t)], -1)
    c, s = math.cos(0.4), math.sin(0.4)
    est = truth @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [1.0, -2.0, 0.5]
    assert EM.rmse(est, truth) < 1e-9 and EM.rmse(est, truth, align=False) > 1.0
    value, _ = EM.t_rel(truth, truth)
    assert value == 0.0


# ----------------------------------------------------------------------------- scripts


def test_scripts_end_to_end(seq_dir, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["--out", str(run), "--data", str(seq_dir), "--input-size", "64", "--width", "0.125", "--batch-size", "4",
            "--steps", "3", "--quiet"]
    assert train_egomotion.main(args) == 0
    assert "done: 3 steps" in capsys.readouterr().out
    assert train_egomotion.main(args) == 0  # finished: returned as it is
    out = tmp_path / "eval"
    assert evaluate_egomotion.main(["--checkpoint", str(run), "--out", str(out), "--data", str(seq_dir),
                                    "--anchors", "none"]) == 0
    printed = capsys.readouterr().out
    assert "t_rel_m" in printed and "ms_per_pose" in printed
    m = json.loads((out / "metrics.json").read_text())
    assert m["poses"] == FRAMES - 5
    assert set(m["ms_per_pose_parts"]) == {"resize", "canny", "stack", "network"}
    assert m["ms_per_pose"] == pytest.approx(sum(m["ms_per_pose_parts"].values()))
    assert m["ms_per_pose"] == pytest.approx(m["ms_canny"] + m["ms_resize"] + m["ms_stack"] + m["ms_network"])
    assert "the paper: 12.8 ms" in printed and m["anchors"] == {} and len(m["comparison"]) == 3
    for name in ("trajectory.png", "segment_errors.png"):
        assert (out / name).stat().st_size > 1000
    _, est, _ = tum.read_poses(out / "estimate.txt")
    truth = tum.read_poses(seq_dir / tum.POSES)[1][S.STACK - 2:]
    assert est.shape == truth.shape
    np.testing.assert_allclose(est[0], truth[0], atol=1e-9)  # integrated from the true pose
    assert m["rmse_unaligned_m"] == pytest.approx(EM.rmse(est, truth, align=False), abs=1e-6)
    assert m["t_rel_m"] == pytest.approx(EM.t_rel(est, truth)[0], abs=1e-6)
    # the anchor: the training stacks' mean Eq. 1 translation, from the pose file and scipy's rotations
    _, pos, quat = tum.read_poses(seq_dir / tum.POSES)
    R = Rotation.from_quat(quat).as_matrix()
    rel = np.einsum("tji,tj->ti", R[:-1], np.diff(pos, axis=0))[S.STACK - 2:]
    assert m["constant"]["source"] == "the training targets' mean"
    np.testing.assert_allclose(m["constant"]["translation_m"], rel.mean(0), atol=1e-6)
    assert m["constant"]["loss_m"] == pytest.approx(np.mean(np.linalg.norm(rel - rel.mean(0), axis=1)), abs=1e-5)


def test_scripts_help_and_one_line_errors(tmp_path, capsys):
    assert train_egomotion.main(["--help"]) == 0
    assert "--canny-low" in capsys.readouterr().out
    assert train_egomotion.main(["--out", str(tmp_path / "r"), "--steps", "0"]) == 2
    assert capsys.readouterr().err.startswith("error: --steps must be >= 1")
    assert train_egomotion.main(["--out", str(tmp_path / "r"), "--input-size", "100"]) == 2
    assert "multiple of 32" in capsys.readouterr().err
    assert evaluate_egomotion.main(["--checkpoint", str(tmp_path / "none"), "--out", str(tmp_path / "e")]) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert train_egomotion.main(["--out", str(tmp_path / "r"), "--data", str(tmp_path / "missing")]) == 2
    assert "not a sequence folder" in capsys.readouterr().err
    assert evaluate_egomotion.main(["--checkpoint", str(tmp_path / "none"), "--out", str(tmp_path / "e"),
                                    "--data", str(tmp_path), "--hall-seed", "2"]) == 2
    assert "do not apply with --data" in capsys.readouterr().err


def test_every_track_flies_inside_the_hall_and_the_validation_track_is_its_own():
    from gatejax.data.scenes import HALL

    gates = {name: S.track(name) for name in S.TRACKS}
    assert "eight-val" in gates
    for name, g in gates.items():
        f = S.racing_flight(g, 1)
        assert np.all(np.abs(f.position_m[:, 0]) < HALL[0] / 2 - 1.0), name
        assert np.all(np.abs(f.position_m[:, 1]) < HALL[1] / 2 - 1.0), name
        assert np.all((f.position_m[:, 2] > 0.5) & (f.position_m[:, 2] < HALL[2] - 0.5)), name
    for other in ("eight-train", "eight-eval", "oval"):  # step choice on a flight neither trained nor evaluated on
        assert np.abs(gates["eight-val"][:, :3] - gates[other][:, :3]).min(axis=0).max() > 0.3, other
