"""gatejax.mapping.ekf against filterpy's ExtendedKalmanFilter (float64), plus association and batching."""

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from gatejax.geometry import fisheye as fe
from gatejax.mapping import ekf

T = 40


def np_wrap(a, period):
    """Independent wrap to (-period/2, period/2] (the synthetic labels' convention)."""
    return -((-a + period / 2) % period - period / 2)


def random_spd(rng, n, scale):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T / n + 0.1 * np.eye(n))


def camera_problem(rng):
    """A gate ahead of the drone and T drone poses that keep it in view."""
    gate = np.array([4.0, 0.5, 1.8, 0.3])
    t = np.linspace(0, 1, T)
    positions = np.stack([0.5 + 1.5 * t, -0.3 + 0.4 * t, 1.5 + 0.2 * np.sin(3 * t)], -1)
    poses = fe.Pose(position_m=jnp.asarray(positions),
                    yaw_rad=jnp.asarray(0.1 * np.sin(2 * t)),
                    pitch_rad=jnp.asarray(0.05 + 0.02 * t),
                    roll_rad=jnp.asarray(-0.04 * t))
    return gate, poses


def pose_at(poses, i):
    """Frame ``i`` of ``poses`` as numpy scalars (of the leaves' dtype): the float64 references
    index it per filter step, where a device array would dispatch one op per leaf and call."""
    return jax.tree_util.tree_map(lambda leaf: np.asarray(leaf)[i], poses)


def run_filterpy(init, Q, z, R, mask, hx, hjac, period):
    kf = ExtendedKalmanFilter(dim_x=4, dim_z=4)
    kf.x = init.mean.reshape(4, 1).copy()
    kf.P = init.cov.copy()
    kf.Q = Q.copy()

    def residual(a, b):
        y = a - b
        y[ekf.YAW] = np_wrap(y[ekf.YAW], period)
        return y

    means, covs = [], []
    for i in range(len(z)):
        kf.predict()
        if mask[i]:
            kf.update(z[i].reshape(4, 1), lambda x: hjac(x[:, 0], i),
                      lambda x: hx(x[:, 0], i).reshape(4, 1), R=R[i], residual=residual)
        means.append(kf.x[:, 0].copy())
        covs.append(kf.P.copy())
    return np.array(means), np.array(covs)


@pytest.mark.parametrize("model", ["world", "camera"])
@pytest.mark.parametrize("period", [math.pi, 2 * math.pi])
def test_matches_filterpy(model, period):
    rng = np.random.default_rng([["world", "camera"].index(model), round(period / math.pi)])  # not hash(): it changes per process
    with jax.enable_x64(True):
        camera = fe.authors_camera()
        mount = fe.Mount()
        if model == "world":
            truth = rng.normal(size=4)
            z_true = np.tile(truth, (T, 1))
            std = np.array([0.2, 0.2, 0.2, 0.1])
            poses = None
            hx = lambda x, i: x
            hjac = lambda x, i: np.eye(4)
            h_args = ()
        else:
            truth, poses = camera_problem(rng)
            h = jax.jit(ekf.camera_measurement)
            jac = jax.jit(jax.jacfwd(ekf.camera_measurement))
            hx = lambda x, i: np.asarray(h(jnp.asarray(x), camera, pose_at(poses, i), mount))
            hjac = lambda x, i: np.asarray(jac(jnp.asarray(x), camera, pose_at(poses, i), mount))
            z_true = np.stack([hx(truth, i) for i in range(T)])
            std = np.array([2.0, 2.0, 0.1, 0.1])
            h_args = (camera, poses, mount)
        z = z_true + rng.normal(size=(T, 4)) * std
        # yaw measurements near the wrap-around, so the residual wrapping is exercised
        z[:, ekf.YAW] += period * rng.integers(-2, 3, size=T)
        R = np.stack([random_spd(rng, 4, 1.0) * np.outer(std, std) for _ in range(T)])
        mask = rng.uniform(size=T) < 0.7
        mask[:3] = [True, False, True]
        init = ekf.GaussState(truth + rng.normal(size=4) * [0.5, 0.5, 0.3, 0.2],
                              random_spd(rng, 4, 0.3))
        Q = random_spd(rng, 4, 1e-3)

        out = jax.jit(ekf.filter_sequence, static_argnames="model")(
            ekf.GaussState(jnp.asarray(init.mean), jnp.asarray(init.cov)), jnp.asarray(z),
            jnp.asarray(R), jnp.asarray(mask), jnp.asarray(Q), model=model, h_args=h_args,
            yaw_period_rad=period)
        assert out.mean.dtype == jnp.float64
        ref_mean, ref_cov = run_filterpy(init, Q, z, R, mask, hx, hjac, period)
        np.testing.assert_allclose(np.asarray(out.mean), ref_mean, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(out.cov), ref_cov, rtol=1e-9, atol=1e-12)
        # the estimate actually moved towards the truth (the test is not vacuous)
        assert np.abs(wrapped_error(ref_mean[-1], truth, period)).max() < np.abs(
            wrapped_error(init.mean, truth, period)).max() + 0.05
        cov = np.asarray(out.cov)
        np.testing.assert_array_equal(cov, np.swapaxes(cov, -1, -2))
        assert np.all(np.linalg.eigvalsh(cov) > 0)


def wrapped_error(x, truth, period):
    e = np.asarray(x, float) - truth
    e[ekf.YAW] = np_wrap(e[ekf.YAW], period)
    return e


def test_camera_measurement_matches_cv2_and_finite_differences():
    with jax.enable_x64(True):
        camera = fe.authors_camera()
        mount = fe.Mount()
        gate, poses = camera_problem(np.random.default_rng(0))
        for i in (0, T // 2, T - 1):
            pose = pose_at(poses, i)
            z = np.asarray(ekf.camera_measurement(jnp.asarray(gate), camera, pose, mount))
            # independent chain: numpy rotations, then cv2.fisheye.projectPoints
            p_cam = np_world_to_camera(gate[None, :3], pose)[0]
            K, D = fe.to_k_d(camera)
            px, _ = cv2.fisheye.projectPoints(p_cam[None, None], np.zeros(3), np.zeros(3), K, D)
            np.testing.assert_allclose(z[:2], px[0, 0], atol=1e-6)
            np.testing.assert_allclose(z[2], np.linalg.norm(p_cam), rtol=1e-12)
            np.testing.assert_allclose(z[3], gate[3] - float(pose.yaw_rad), rtol=1e-12)
            J = np.asarray(jax.jacfwd(ekf.camera_measurement)(jnp.asarray(gate), camera, pose,
                                                               mount))
            eps = 1e-6
            for j in range(4):
                dx = np.zeros(4)
                dx[j] = eps
                fd = (np.asarray(ekf.camera_measurement(jnp.asarray(gate + dx), camera, pose,
                                                        mount)) - np.asarray(
                    ekf.camera_measurement(jnp.asarray(gate - dx), camera, pose, mount))) / (2 * eps)
                np.testing.assert_allclose(J[:, j], fd, rtol=1e-5, atol=1e-6)


def np_world_to_camera(points, pose, mount=fe.Mount()):
    """Independent numpy chain (Eq. 7 inverted): world -> body -> optical frame."""
    R_wb = rz(float(pose.yaw_rad)) @ ry(float(pose.pitch_rad)) @ rx(float(pose.roll_rad))
    p_body = (np.asarray(points, float) - np.asarray(pose.position_m, float)) @ R_wb
    R_bc = ry(float(mount.pitch_rad)) @ fe.OPTICAL_TO_BODY
    return (p_body - np.asarray(mount.offset_m, float)) @ R_bc


def rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_wrap_angle():
    a = jnp.array([-7.0, -math.pi, -1.0, 0.0, 1.0, math.pi, 7.0, math.pi / 2, -math.pi / 2])
    for period in (math.pi, 2 * math.pi):
        w = np.asarray(ekf.wrap_angle(a, period))
        assert np.all(w > -period / 2 - 1e-12) and np.all(w <= period / 2 + 1e-12)
        np.testing.assert_allclose(np.sin(2 * np.pi * (w - np.asarray(a)) / period), 0, atol=1e-6)
        np.testing.assert_allclose(w, np_wrap(np.asarray(a), period), atol=1e-6)
    assert float(ekf.wrap_angle(jnp.float32(math.pi))) == pytest.approx(math.pi)
    assert float(ekf.wrap_angle(jnp.float32(math.pi / 2), math.pi)) == pytest.approx(math.pi / 2)


def test_masked_update_is_predict_only():
    state = ekf.GaussState(jnp.ones(4), jnp.eye(4))
    Q = 0.01 * jnp.eye(4)
    prior = ekf.predict(state, Q)
    upd = jax.jit(lambda s, m: ekf.update(s, jnp.zeros(4), jnp.eye(4), ekf.world_measurement,
                                          (), m))
    post = upd(prior, False)
    np.testing.assert_array_equal(post.mean, prior.mean)
    np.testing.assert_array_equal(post.cov, prior.cov)
    post = upd(prior, True)
    assert float(jnp.max(jnp.abs(post.mean))) < 0.6


def test_yaw_symmetry_of_gates():
    """A measurement pi away from the state is the same gate yaw (period pi), not a flip."""
    state = ekf.GaussState(jnp.array([0.0, 0.0, 1.0, 0.1]), jnp.eye(4))
    z = jnp.array([0.0, 0.0, 1.0, 0.1 + math.pi])
    upd = jax.jit(lambda period: ekf.update(state, z, jnp.eye(4), ekf.world_measurement, (),
                                            True, period))
    post = upd(math.pi)
    assert float(post.mean[3]) == pytest.approx(0.1, abs=1e-6)
    post = upd(2 * math.pi)
    assert abs(float(post.mean[3]) - 0.1) > 1.0


def test_noise_trusts_distances_like_the_authors():
    noise = ekf.default_noise()
    s = np.asarray(ekf.trust_scale(jnp.array([1.0, 2.2, 2.7, 4.0, 6.0]), noise))
    assert s[2] == 1.0 and s[1] == s[3] > 1.0 and s[0] == s[4] > s[1]
    R = ekf.measurement_noise(jnp.array([2.7, 6.0]), noise, "camera")
    assert R.shape == (2, 4, 4)
    np.testing.assert_allclose(np.diag(R[0]), np.asarray(noise.camera_std) ** 2, rtol=1e-6)


def test_associate_nearest_threshold_one_per_gate():
    gates = jnp.array([[0.0, 0, 0], [4.5, 0, 0], [4.5, 4.5, 0]])
    dets = jnp.array([
        [0.3, 0.0, 0.0],   # gate 0
        [4.0, 0.2, 0.0],   # gate 1 (nearer than the next one)
        [5.5, 0.0, 0.0],   # gate 1 too, farther: unmatched
        [10.0, 10.0, 0.0],  # beyond the threshold: unmatched
        [4.5, 4.4, 0.0],   # gate 2 but not valid
    ])
    valid = jnp.array([True, True, True, True, False])
    a = ekf.associate(gates, dets, valid, 2.25)
    np.testing.assert_array_equal(a.gate_mask, [True, True, False])
    np.testing.assert_array_equal(a.det_of_gate[:2], [0, 1])
    np.testing.assert_array_equal(a.gate_of_det, [0, 1, -1, -1, -1])
    assert int(a.n_unmatched) == 2
    a = jax.jit(ekf.associate)(gates, dets, jnp.zeros(5, bool), 2.25)
    assert not bool(jnp.any(a.gate_mask)) and int(a.n_unmatched) == 0


def _world_frames(rng, truth, n_frames, k=3, dtype=jnp.float32):
    """Oracle frames whose back-projection is the truth plus noise (model "world")."""
    camera = fe.authors_camera()
    t = np.arange(n_frames) / 50.0
    positions = np.stack([-1.0 + 0.5 * t, 0.1 * t, 1.5 + 0 * t], -1)
    poses = fe.Pose(position_m=jnp.asarray(positions, dtype), yaw_rad=jnp.zeros(n_frames, dtype),
                    pitch_rad=jnp.zeros(n_frames, dtype), roll_rad=jnp.zeros(n_frames, dtype))
    raws, masks = [], []
    for i in range(n_frames):
        pose = pose_at(poses, i)
        p_cam = np_world_to_camera(truth[:, :3], pose)
        px = cv2.fisheye.projectPoints(p_cam[:, None], np.zeros(3), np.zeros(3),
                                       *fe.to_k_d(camera))[0][:, 0]
        raw = np.concatenate([px + rng.normal(size=px.shape), np.linalg.norm(p_cam, axis=1)[:, None],
                              (truth[:, 3] - float(pose.yaw_rad))[:, None]], -1)
        raw = np.concatenate([raw, np.zeros((k - len(truth), 4))], 0)
        raws.append(raw)
        masks.append(np.r_[rng.uniform(size=len(truth)) < 0.8, np.zeros(k - len(truth), bool)])
    return camera, ekf.FrameDetections(jnp.asarray(np.array(raws), dtype),
                                       jnp.asarray(np.array(masks)), poses)


def test_run_map_converges_and_vmaps_over_flights(model="camera"):
    """(The world model's run_map is exercised end to end by tests/test_track.py, float32 here by
    test_float32_map_as_experiments_track_runs_it_matches_filterpy.) Float64, 60 frames, 2 gates:
    the single run is the map program of test_map_step_equals_single_gate_filter (one compile)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        truth = np.array([[4.0, -1.0, 1.6, 0.1], [4.5, 1.5, 2.0, -0.2]])
        camera, frames = _world_frames(rng, truth, 60, dtype=jnp.float64)
        config = ekf.default_config()
        coarse = truth + np.array([[0.5, -0.3, 0.2, 0.2], [-0.4, 0.4, -0.2, -0.15]])
        init = ekf.initial_map(jnp.asarray(coarse), 0.5, 0.3)
        run = jax.jit(ekf.run_map, static_argnames="model")
        out = run(init, frames, camera, config, model=model)
        assert out.posterior.mean.dtype == jnp.float64
        err = np.abs(np.asarray(out.posterior.mean[-1]) - truth)
        assert err[:, :3].max() < 0.25 and err[:, 3].max() < 0.05
        assert np.asarray(out.association.gate_mask).sum() > 60
        # two flights at once (the first one the flight above) equal separate runs
        frames2 = jax.tree_util.tree_map(lambda a: jnp.stack([a, a[::-1]]), frames)
        init2 = jax.tree_util.tree_map(lambda a: jnp.stack([a, a + 0.1]), init)
        both = jax.jit(jax.vmap(ekf.run_map, in_axes=(0, 0, None, None, None)),
                       static_argnums=4)(init2, frames2, camera, config, model)
        np.testing.assert_allclose(both.posterior.mean[0], out.posterior.mean, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(both.posterior.cov[0], out.posterior.cov, rtol=1e-5, atol=1e-8)
        assert np.abs(np.asarray(both.posterior.mean[1] - both.posterior.mean[0])).max() > 1e-3


def test_map_step_equals_single_gate_filter():
    """The map's per-gate updates are filter_sequence's with the associated measurements.
    (60 frames, the map program of test_infinite_gate_is_the_ungated_filter_and_rejection_only_predicts[camera]:
    one compile for both in a run.)"""
    with jax.enable_x64(True):
        rng = np.random.default_rng(5)
        truth = np.array([[4.0, -1.0, 1.6, 0.1], [4.5, 1.5, 2.0, -0.2]])
        n_frames = 60
        camera, frames = _world_frames(rng, truth, n_frames, dtype=jnp.float64)
        config = ekf.default_config()
        init = ekf.initial_map(jnp.asarray(truth + 0.2), 0.5, 0.3)
        out = jax.jit(ekf.run_map, static_argnames="model")(init, frames, camera, config, model="camera")
        a = out.association
        k = a.det_of_gate.T  # (G, T)
        z = frames.raw[jnp.arange(n_frames)[None, :], k]  # (G, T, 4)
        R = ekf.measurement_noise(z[..., 2], config.noise, "camera")
        single = jax.jit(jax.vmap(lambda m, P, z_g, R_g, mask_g: ekf.filter_sequence(
            ekf.GaussState(m, P), z_g, R_g, mask_g, config.Q, "camera",
            (camera, frames.pose, fe.Mount()), config.yaw_period_rad)))(
            init.mean, init.cov, z, R, a.gate_mask.T)
        np.testing.assert_allclose(out.posterior.mean, np.swapaxes(single.mean, 0, 1),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.posterior.cov, np.swapaxes(single.cov, 0, 1),
                                   rtol=1e-12, atol=1e-15)
        assert 10 < int(a.gate_mask.sum()) < len(truth) * n_frames  # some fused, not every gate in every frame


@pytest.mark.parametrize("model", ["world", "camera"])
def test_batched_filter_equals_per_gate_and_vmap(model):
    """Leading batch axes (F, G) give each filter's own result, like vmap and single runs."""
    rng = np.random.default_rng(11)
    F, G, n = 2, 3, T  # T steps and the Mount: the single run is test_matches_filterpy's program
    with jax.enable_x64(True):
        camera = fe.authors_camera()
        truth, poses = camera_problem(rng)
        poses = jax.tree_util.tree_map(lambda a: a[:n], poses)
        mean0 = truth + rng.normal(size=(F, G, 4)) * 0.3
        cov0 = np.stack([[random_spd(rng, 4, 0.2) for _ in range(G)] for _ in range(F)])
        if model == "camera":
            rows = jnp.asarray(np.broadcast_to(truth, (F, G, 4)))
            z = np.stack([np.asarray(ekf.camera_measurement(rows, camera, pose_at(poses, t)))
                          for t in range(n)])
            z = z + rng.normal(size=z.shape) * [2, 2, 0.1, 0.1]
            h_args = (camera, poses, fe.Mount())
        else:
            z = truth + rng.normal(size=(n, F, G, 4)) * 0.2
            h_args = ()
        R = np.stack([[[random_spd(rng, 4, 0.05) for _ in range(G)] for _ in range(F)]
                      for _ in range(n)])
        mask = rng.uniform(size=(n, F, G)) < 0.6
        Q = random_spd(rng, 4, 1e-3)
        run = jax.jit(ekf.filter_sequence, static_argnames="model")
        out = run(ekf.GaussState(jnp.asarray(mean0), jnp.asarray(cov0)), jnp.asarray(z),
                  jnp.asarray(R), jnp.asarray(mask), jnp.asarray(Q), model=model, h_args=h_args,
                  yaw_period_rad=math.pi)
        assert out.mean.shape == (n, F, G, 4) and out.cov.shape == (n, F, G, 4, 4)
        f, g = 1, 2
        # the same filter under vmap over gates (time axis first inside)
        vm = jax.jit(jax.vmap(lambda m, P, zz, RR, mm: ekf.filter_sequence(
            ekf.GaussState(m, P), zz, RR, mm, jnp.asarray(Q), model, h_args, math.pi),
            in_axes=(0, 0, 1, 1, 1), out_axes=1))(
            jnp.asarray(mean0[f]), jnp.asarray(cov0[f]), jnp.asarray(z[:, f]),
            jnp.asarray(R[:, f]), jnp.asarray(mask[:, f]))
        np.testing.assert_allclose(out.mean[:, f], vm.mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.cov[:, f], vm.cov, rtol=1e-12, atol=1e-14)
        # and filter (f, g) run on its own (no batch axes)
        one = run(ekf.GaussState(jnp.asarray(mean0[f, g]), jnp.asarray(cov0[f, g])), jnp.asarray(z[:, f, g]),
                  jnp.asarray(R[:, f, g]), jnp.asarray(mask[:, f, g]), jnp.asarray(Q), model=model, h_args=h_args,
                  yaw_period_rad=math.pi)
        np.testing.assert_allclose(out.mean[:, f, g], one.mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.cov[:, f, g], one.cov, rtol=1e-12, atol=1e-14)


def np_camera_measurement(x, pose, camera):
    """Independent float64 h(x) of the camera model: numpy frames and cv2.fisheye.projectPoints."""
    p_cam = np_world_to_camera(np.asarray(x[:3])[None], pose)
    px = cv2.fisheye.projectPoints(p_cam[:, None], np.zeros(3), np.zeros(3), *fe.to_k_d(camera))[0][0, 0]
    return np.array([px[0], px[1], np.linalg.norm(p_cam), x[3] - float(pose.yaw_rad)])


def np_jacobian(fn, x, rel_step=1e-6):
    """Central differences, float64."""
    cols = []
    for j in range(len(x)):
        h = rel_step * max(1.0, abs(x[j]))
        e = np.zeros(len(x))
        e[j] = h
        cols.append((fn(x + e) - fn(x - e)) / (2 * h))
    return np.stack(cols, -1)


def _filterpy_map(init_mean, init_cov, Q, out, raw, poses, model, camera, period):
    """filterpy (float64), gate by gate, fed the detections the run fused into each gate;
    the camera model's h is numpy + cv2 and its H central differences (no JAX)."""
    G, T = init_mean.shape[0], out.association.gate_mask.shape[0]
    noise = ekf.default_noise()
    poses = jax.tree_util.tree_map(np.asarray, poses)  # once, not per h(x) call of pose_at
    means, covs = [], []
    for g in range(G):
        k = out.association.det_of_gate[:, g]
        z_world = out.det_world[np.arange(T), k].astype(np.float64)
        z_raw = raw[np.arange(T), k].astype(np.float64)
        R = np.asarray(ekf.measurement_noise(jnp.asarray(z_raw[:, 2], jnp.float32), noise, model), np.float64)
        if model == "world":
            z, hx, hjac = z_world, (lambda x, i: x), (lambda x, i: np.eye(4))
        else:
            z = z_raw
            hx = lambda x, i: np_camera_measurement(x, pose_at(poses, i), camera)
            hjac = lambda x, i: np_jacobian(lambda y: hx(y, i), x)
        init = ekf.GaussState(init_mean[g].astype(np.float64), init_cov[g].astype(np.float64))
        m, P = run_filterpy(init, Q.astype(np.float64), z, R, out.association.gate_mask[:, g], hx, hjac, period)
        means.append(m)
        covs.append(P)
    return np.stack(means, 1), np.stack(covs, 1)


@pytest.mark.parametrize("model", ["world", "camera"])
def test_float32_map_as_experiments_track_runs_it_matches_filterpy(model):
    """The float32 filter of experiments.track (``gatejax.mapping.track.run_flights``: jit(vmap(run_map)),
    oracle detections on the 4-gate flight) against filterpy in float64, gate by gate, with
    the detections the float32 run associated to each gate."""
    from gatejax.mapping import flight as fl
    from gatejax.mapping import track as tr

    rate, seed = 50.0, 0
    gates = fl.default_track()
    flight = fl.fly(gates, 1, 2.0, rate)
    cmap = fl.coarse_map(np.random.default_rng(seed), gates, 0.4, 0.15)
    detector = tr.oracle_detector(fe.authors_camera(), 1.0)
    out, _ = tr.run_flights([flight], [cmap], detector, rate_hz=rate, model=model, position_std_m=0.4,
                            yaw_std_rad=0.15, seed=seed)
    out = jax.tree_util.tree_map(lambda a: a[0], out)
    assert out.posterior.mean.dtype == np.float32
    fused = out.association.gate_mask
    assert fused.sum() > 500 and fused.any(axis=0).all()
    # the same detections (run_flights' key for flight 0) and the float32 prior it started from
    poses = fe.Pose(*(jnp.asarray(a, jnp.float32) for a in
                      (flight.position_m, *flight.ypr_rad.T)))
    raw = np.asarray(detector(jax.random.split(jax.random.PRNGKey(seed), 1)[0], flight.gates_true, poses).raw)
    init = ekf.initial_map(jnp.asarray(cmap, jnp.float32), 0.4, 0.15)
    config = ekf.default_config(rate)
    ref_mean, ref_cov = _filterpy_map(np.asarray(init.mean), np.asarray(init.cov), np.asarray(config.Q), out, raw,
                                      poses, model, detector.camera, math.pi)
    mean, cov = out.posterior.mean.astype(np.float64), out.posterior.cov.astype(np.float64)
    err_pos = np.abs(mean[..., :3] - ref_mean[..., :3]).max()
    err_yaw = np.abs(np_wrap(mean[..., 3] - ref_mean[..., 3], math.pi)).max()
    err_cov = (np.abs(cov - ref_cov) / np.sqrt(np.einsum("...ii,...jj->...ij", ref_cov, ref_cov))).max()
    print(f"{model}: float32 vs filterpy float64: max |mean| {err_pos:.2e} m, yaw {err_yaw:.2e} rad, "
          f"cov (relative to sqrt(P_ii P_jj)) {err_cov:.2e}")
    assert err_pos < 5e-6 and err_yaw < 5e-6 and err_cov < 5e-5
    # the bound discriminates: 2 % more process noise moves filterpy's estimate far more
    other_mean, _ = _filterpy_map(np.asarray(init.mean), np.asarray(init.cov), 1.02 * np.asarray(config.Q),
                                  out, raw, poses, model, detector.camera, math.pi)
    assert np.abs(other_mean[..., :3] - ref_mean[..., :3]).max() > 20 * err_pos


def test_benchmark_prints_the_agreement_with_filterpy(capsys):
    """``python -m benchmarks.ekf`` reports these figures (README), float32 and float64."""
    from benchmarks import ekf as bench

    f32, f64 = bench.agreement(G=2, F=2, T=100, x64=False), bench.agreement(G=2, F=2, T=100, x64=True)
    assert (f32["dtype"], f64["dtype"]) == ("float32", "float64") and f32["updates"] > 200
    assert f64["max_abs_mean_position_m"] < 1e-12 and f64["max_rel_cov"] < 1e-12
    assert 1e-9 < f32["max_abs_mean_position_m"] < 1e-5 and 1e-9 < f32["max_rel_cov"] < 1e-5
    assert bench.main(["--repeats", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--repeats" in err and "Traceback" not in err


# ------------------------------------------------------------------------ outlier gate


def test_chi2_quantile_matches_scipy():
    from scipy.stats import chi2

    probs = np.array([0.5, 0.9, 0.95, 0.99, 0.997, 0.999])
    dofs = np.array([1, 2, 3, 4, 6])
    expected = chi2.ppf(probs[None, :], dofs[:, None])
    # eager, as ekf.default_config calls it (under jit its six Newton steps inline six copies of
    # gammaincc, a program of about 10 s of CPU to compile per dtype); every dof at once (it broadcasts)
    q32 = ekf.chi2_quantile(jnp.asarray(probs, jnp.float32)[None, :], jnp.asarray(dofs)[:, None])
    assert q32.dtype == jnp.float32 and q32.shape == expected.shape
    np.testing.assert_allclose(q32, expected, rtol=5e-6)
    # and it traces under jit (pure jnp: no Python branch on a value)
    traced = jax.jit(ekf.chi2_quantile).eval_shape(jnp.asarray(probs, jnp.float32)[None, :], jnp.asarray(dofs)[:, None])
    assert (traced.shape, traced.dtype) == (expected.shape, jnp.float32)
    with jax.enable_x64(True):
        q = ekf.chi2_quantile(jnp.asarray(probs)[None, :], jnp.asarray(dofs)[:, None])
        assert q.dtype == jnp.float64
        np.testing.assert_allclose(q, expected, rtol=1e-12)
    assert float(ekf.default_config(innovation_gate_prob=0.997).innovation_gate_chi2) == pytest.approx(
        16.0143, abs=1e-3)
    assert np.isinf(float(ekf.default_config().innovation_gate_chi2))
    # gated or not, the same leaf types (weak types included): one run_map program for both
    kinds = [[(a.dtype, a.weak_type) for a in jax.tree_util.tree_leaves(ekf.default_config(innovation_gate_prob=p))]
             for p in (None, 0.997)]
    assert kinds[0] == kinds[1]
    with pytest.raises(ValueError):
        ekf.default_config(innovation_gate_prob=1.0)


@pytest.mark.parametrize("model", ["world", "camera"])
def test_gate_statistic_is_filterpys_innovation(model):
    """d2 = y^T S^-1 y with filterpy's own y and S (its update stores both), both models."""
    rng = np.random.default_rng(["world", "camera"].index(model) + 20)
    with jax.enable_x64(True):
        camera, mount = fe.authors_camera(), fe.Mount()
        truth, poses = camera_problem(rng)
        pose = pose_at(poses, 7)
        if model == "world":
            h_np, jac_np, h_args = (lambda x: x), (lambda x: np.eye(4)), ()
            z = truth + rng.normal(size=4) * [0.3, 0.3, 0.3, 0.2]
        else:
            h_np = lambda x: np.asarray(ekf.camera_measurement(jnp.asarray(x), camera, pose, mount))
            jac_np = lambda x: np.asarray(jax.jacfwd(ekf.camera_measurement)(jnp.asarray(x), camera, pose, mount))
            h_args = (camera, pose, mount)
            z = h_np(truth) + rng.normal(size=4) * [3.0, 3.0, 0.2, 0.2]
        z[ekf.YAW] += math.pi  # the wrapped residual (period pi)
        mean = truth + rng.normal(size=4) * 0.2
        P, R = random_spd(rng, 4, 0.05), random_spd(rng, 4, 0.1) * np.outer([3, 3, 0.2, 0.2], [3, 3, 0.2, 0.2])
        kf = ExtendedKalmanFilter(dim_x=4, dim_z=4)
        kf.x, kf.P = mean.reshape(4, 1).copy(), P.copy()

        def residual(a, b):
            y = a - b
            y[ekf.YAW] = np_wrap(y[ekf.YAW], math.pi)
            return y

        kf.update(z.reshape(4, 1), lambda x: jac_np(x[:, 0]), lambda x: h_np(x[:, 0]).reshape(4, 1), R=R,
                  residual=residual)
        y, S = kf.y[:, 0], kf.S
        expected = y @ np.linalg.solve(S, y)
        h = ekf.world_measurement if model == "world" else ekf.camera_measurement
        H = None if model == "world" else ekf.jacobian(h, jnp.asarray(mean)[None], h_args)
        HPHt = ekf.projected_cov(jnp.asarray(P)[None], H)
        # broadcasting: one measurement against two filters (the second another mean)
        rows = jnp.asarray(np.stack([mean, mean + 0.3]))
        d2 = ekf.mahalanobis2(jnp.asarray(z), jnp.asarray(R), h(rows, *h_args), HPHt, math.pi)
        assert d2.shape == (2,)
        np.testing.assert_allclose(float(d2[0]), expected, rtol=1e-10)
        assert expected > 1.0 and abs(float(d2[1]) - expected) > 0.1


def test_associate_gate_rejects_and_counts_per_gate():
    gates = jnp.array([[0.0, 0, 0], [4.5, 0, 0]])
    dets = jnp.array([
        [0.1, 0.0, 0.0],   # gate 0, nearest, but an outlier by its innovation: rejected
        [0.5, 0.0, 0.0],   # gate 0, farther, accepted: fused instead
        [4.4, 0.0, 0.0],   # gate 1, rejected
        [10.0, 0.0, 0.0],  # beyond the threshold: unmatched, never tested
        [4.0, 0.0, 0.0],   # gate 1, accepted (fused)
        [0.6, 0.0, 0.0],   # gate 0, accepted, but gate 0 took a nearer one: unmatched
    ])
    valid = jnp.ones(6, bool)
    d2 = jnp.array([50.0, 3.0, 20.0, 99.0, 1.0, 2.0])  # against each one's nearest gate
    a = jax.jit(ekf.associate)(gates, dets, valid, 2.25, d2, 16.0)
    np.testing.assert_array_equal(a.gate_of_det, [-1, 0, -1, -1, 1, -1])
    np.testing.assert_array_equal(a.det_rejected, [True, False, True, False, False, False])
    np.testing.assert_array_equal(a.rejected_of_gate, [1, 1])
    np.testing.assert_array_equal(a.det_mahalanobis2, [50.0, 3.0, 20.0, np.inf, 1.0, 2.0])
    assert int(a.n_rejected) == 2 and int(a.n_unmatched) == 2  # fused + rejected + unmatched = 6
    # an infinite gate is the ungated association, whatever d2 (inf, nan included)
    plain = ekf.associate(gates, dets, valid, 2.25)
    for d2_any in (d2, d2.at[0].set(jnp.nan), jnp.full(6, jnp.inf)):
        off = ekf.associate(gates, dets, valid, 2.25, d2_any, jnp.inf)
        for name in ("det_of_gate", "gate_mask", "gate_of_det", "n_unmatched", "det_rejected", "n_rejected"):
            np.testing.assert_array_equal(getattr(off, name), getattr(plain, name))
    np.testing.assert_array_equal(plain.gate_of_det, [0, -1, 1, -1, -1, -1])


def _with_outliers(rng, frames, prob):
    """Replace a fraction of the frames' detections by gross errors (centre +-20 px,
    distance x U(0.5, 1.5), yaw uniform)."""
    raw = np.asarray(frames.raw).copy()
    bad = rng.uniform(size=raw.shape[:-1]) < prob
    n = int(bad.sum())
    raw[bad, :2] += rng.uniform(-20, 20, size=(n, 2))
    raw[bad, 2] *= rng.uniform(0.5, 1.5, size=n)
    raw[bad, 3] = rng.uniform(-math.pi / 2, math.pi / 2, size=n)
    return frames._replace(raw=jnp.asarray(raw, frames.raw.dtype))


@pytest.mark.parametrize("model", ["world", "camera"])
def test_infinite_gate_is_the_ungated_filter_and_rejection_only_predicts(model):
    with jax.enable_x64(True):
        rng = np.random.default_rng(["world", "camera"].index(model) + 30)
        truth = np.array([[4.0, -1.0, 1.6, 0.1], [4.5, 1.5, 2.0, -0.2]])
        camera, frames = _world_frames(rng, truth, 60, dtype=jnp.float64)
        frames = _with_outliers(rng, frames, 0.3)
        init = ekf.initial_map(jnp.asarray(truth + 0.2), 0.5, 0.3)
        run = jax.jit(ekf.run_map, static_argnames="model")
        config = ekf.default_config()
        off = run(init, frames, camera, config, model=model)
        # the gate's arithmetic, with a threshold no detection reaches: the same filter
        huge = run(init, frames, camera, config._replace(innovation_gate_chi2=jnp.asarray(1e30, config.innovation_gate_chi2.dtype)), model=model)
        gated = run(init, frames, camera, ekf.default_config(innovation_gate_prob=0.997), model=model)
        assert int(off.association.n_rejected.sum()) == int(huge.association.n_rejected.sum()) == 0
        for a, b in ((off.posterior, huge.posterior), (off.association, huge.association)):
            jax.tree_util.tree_map(np.testing.assert_array_equal, a._replace(**(
                {"det_mahalanobis2": 0} if hasattr(a, "det_mahalanobis2") else {})),
                b._replace(**({"det_mahalanobis2": 0} if hasattr(b, "det_mahalanobis2") else {})))
        rejected = np.asarray(gated.association.det_rejected)
        assert rejected.sum() > 10
        assert np.abs(np.asarray(gated.posterior.mean) - np.asarray(off.posterior.mean)).max() > 1e-2
        # a rejected detection is as if it had not been made: the ungated filter on the frames
        # without it gives the gated filter's map, frame by frame
        masked = run(init, frames._replace(mask=frames.mask & ~rejected), camera, config, model=model)
        np.testing.assert_array_equal(masked.posterior.mean, gated.posterior.mean)
        np.testing.assert_array_equal(masked.posterior.cov, gated.posterior.cov)
        np.testing.assert_array_equal(masked.association.gate_of_det, gated.association.gate_of_det)
        np.testing.assert_array_equal(gated.association.rejected_of_gate.sum(-1), gated.association.n_rejected)


@pytest.mark.parametrize("model", ["world", "camera"])
def test_rejection_rate_of_a_consistent_filter_is_one_minus_prob(model):
    """Noise drawn from R itself, prior drawn from P0, static gates and Q = 0: the innovations
    are chi-square(4) (exactly for the linear world model, nearly for the camera model), so a
    gate at p rejects 1 - p of the tested detections, within sampling error."""
    F, G, T, prob = 64, 2, 40, 0.95
    rng = np.random.default_rng(["world", "camera"].index(model) + 40)
    camera = fe.authors_camera()
    truth = np.array([[4.0, -1.0, 1.6, 0.1], [4.5, 1.5, 2.0, -0.2]])
    noise = ekf.default_noise()._replace(trusted_scale=jnp.asarray(1.0), untrusted_scale=jnp.asarray(1.0))
    config = ekf.default_config(innovation_gate_prob=prob)._replace(Q=jnp.zeros((4, 4)), noise=noise)
    std = np.asarray(noise.world_std if model == "world" else noise.camera_std)
    t = np.arange(T) / 50.0
    poses = fe.Pose(position_m=jnp.asarray(np.stack([-1.0 + 0.5 * t, 0.1 * t, 1.5 + 0 * t], -1), jnp.float32),
                    yaw_rad=jnp.zeros(T), pitch_rad=jnp.zeros(T), roll_rad=jnp.zeros(T))
    z_true = jax.vmap(lambda p: ekf.camera_measurement(jnp.asarray(truth, jnp.float32), camera, p))(poses)
    # raw detections whose "world" or "camera" measurement is the truth plus N(0, R)
    if model == "camera":
        raw = np.asarray(z_true)[None] + rng.normal(size=(F, T, G, 4)) * std
    else:  # back-projection is exact: perturb the world point, then project it
        pts = truth[None, None] + rng.normal(size=(F, T, G, 4)) * std
        project = jax.vmap(lambda x, p: ekf.camera_measurement(x, camera, p))  # over T
        raw = np.asarray(jax.vmap(project, in_axes=(0, None))(jnp.asarray(pts, jnp.float32), poses))
    frames = ekf.FrameDetections(jnp.asarray(raw, jnp.float32), jnp.ones((F, T, G), bool),
                                 jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (F,) + a.shape), poses))
    p0 = np.array([0.1, 0.1, 0.1, 0.05])
    init = ekf.GaussState(jnp.asarray(truth[None] + rng.normal(size=(F, G, 4)) * p0, jnp.float32),
                          jnp.broadcast_to(jnp.diag(jnp.asarray(p0 ** 2, jnp.float32)), (F, G, 4, 4)))
    out = jax.jit(jax.vmap(ekf.run_map, in_axes=(0, 0, None, None, None)), static_argnums=4)(
        init, frames, camera, config, model)
    d2 = np.asarray(out.association.det_mahalanobis2)
    tested = np.isfinite(d2)
    assert tested.mean() > 0.99
    n, rejected = int(tested.sum()), int(out.association.n_rejected.sum())
    expected, sd = n * (1 - prob), math.sqrt(n * prob * (1 - prob))
    print(f"{model}: {rejected} of {n} rejected, expected {expected:.0f} +- {sd:.0f}; mean d2 {d2[tested].mean():.3f}")
    assert abs(rejected - expected) < 4 * sd
    assert abs(d2[tested].mean() - 4.0) < 0.15  # the mean of chi-square(4)


def test_crowded_detections_need_two_predicted_gates_near_the_detection():
    """A detection is crowded when two or more predicted gates project within the radius of
    its centre (in front of the lens, inside the image, beyond 0.3 m); crowded detections are
    fused nowhere and counted apart, and radius 0 is the plain filter."""
    camera = fe.authors_camera((160, 120))
    pose = fe.Pose(jnp.array([0.0, 0.0, 1.5]), jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.0))
    gates = jnp.array([[3.0, 0.0, 1.5, 0.0],  # ahead
                       [7.0, 1.0, 1.5, 0.0],  # behind it, ~10 px beside
                       [2.0, 3.0, 1.5, 0.0],  # far to the left in the image
                       [-3.0, 0.05, 1.5, 0.0]])  # behind the drone: never counted
    px = np.asarray(fe.world_to_pixels(camera, gates[:, :3], pose))
    sep = float(np.linalg.norm(px[0] - px[1]))
    assert 2.0 < sep < 30.0 and np.linalg.norm(px[0] - px[2]) > 60.0
    raw = jnp.asarray(np.array([[*px[0], 3.0, 0.0], [*px[2], 4.2, 0.0]]), jnp.float32)
    frame = ekf.FrameDetections(raw, jnp.ones(2, bool), pose)
    crowded = jax.jit(ekf.crowded_detections)
    np.testing.assert_array_equal(crowded(frame, gates, camera, sep + 1.0), [True, False])
    np.testing.assert_array_equal(crowded(frame, gates, camera, sep - 1.0), [False, False])
    np.testing.assert_array_equal(crowded(frame, gates, camera, 0.0), [False, False])
    np.testing.assert_array_equal(crowded(frame, gates, camera, 500.0), [True, True])  # 3 seen gates
    # gate 0 and only gates behind the drone (the same shape: the same program)
    np.testing.assert_array_equal(crowded(frame, gates[jnp.array([0, 3, 3, 3])], camera, 500.0), [False, False])

    # in the map step: the crowded detection is neither fused nor unmatched
    init = ekf.initial_map(gates, 0.3, 0.1)
    for radius, fused in ((0.0, [True, False, True, False]), (sep + 1.0, [False, False, True, False])):
        config = ekf.default_config(crowd_radius_px=radius)
        post, out = jax.jit(ekf.map_step)(init, frame, camera, config)
        a = out.association
        np.testing.assert_array_equal(a.gate_mask, fused)
        assert int(a.n_crowded) == (radius > 0) and bool(a.det_crowded[0]) == (radius > 0)
        assert int(a.gate_mask.sum() + a.n_unmatched + a.n_rejected + a.n_crowded) == 2
        moved = np.linalg.norm(np.asarray(post.mean[0, :3] - init.mean[0, :3]))
        assert (moved > 1e-3) == (radius == 0)
    assert float(ekf.default_config().crowd_radius_px) == 0.0
