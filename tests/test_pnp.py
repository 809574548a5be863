"""PnP through the fisheye lens (gatejax.geometry.pnp) against cv2.solvePnP, finite differences and
the spread of poses over noise draws; bad input gives a status, never NaN.

Every solve goes through one compiled ``vmap`` of ``pnp.solve`` (batch of 32, float64), and
the gradients through one compiled ``jacrev``: the module compiles twice.
"""

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.data.scenes import gate_corners
from gatejax.geometry import fisheye, pnp
from gatejax.mapping import flight as fl

B = 32  # the one batch size (padded with copies)
CAMERA = fisheye.authors_camera((160, 120))
K, D = fisheye.to_k_d(CAMERA)


@pytest.fixture(autouse=True, scope="module")
def x64():
    with jax.enable_x64(True):
        yield


def _cam(camera=CAMERA):
    return jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), camera)


def _solve(cam, px, world, vis, rot, trans, prior_ok):
    return pnp.solve(cam, px, world, vis, pnp.CameraPose(rot, trans), prior_ok)


_BATCH = jax.jit(jax.vmap(_solve))


def solve_many(cases):
    """``cases``: dicts with ``px (4, 4, 2)``, ``world``, ``vis`` and optional ``camera``,
    ``prior`` (a CameraPose). Returns the PnPResults as numpy, one row per case."""
    rows = list(cases) + [cases[0]] * (-len(cases) % B)
    out = []
    for i in range(0, len(rows), B):
        chunk = rows[i : i + B]
        cams = jax.tree.map(lambda *a: jnp.stack(a), *[_cam(c.get("camera", CAMERA)) for c in chunk])
        prior = [c.get("prior") for c in chunk]
        rot = np.stack([np.eye(3) if p is None else np.asarray(p.rotation) for p in prior])
        trans = np.stack([np.zeros(3) if p is None else np.asarray(p.translation) for p in prior])
        res = _BATCH(cams, *(np.stack([c[k] for c in chunk]).astype(v) for k, v in
                             (("px", np.float64), ("world", np.float64), ("vis", bool))),
                     rot, trans, np.array([p is not None for p in prior]))
        out.append(jax.tree.map(np.asarray, res))
    res = jax.tree.map(lambda *a: np.concatenate(a), *out)
    return jax.tree.map(lambda a: a[: len(cases)], res)


def view(drone_position, drone_ypr, gates, camera=CAMERA, noise_px=0.0, rng=None):
    """Exact corners of ``gates (4, 4)`` from a drone pose, float64, and the true pose."""
    drone = fisheye.Pose(jnp.asarray(drone_position, jnp.float64), *(jnp.float64(v) for v in drone_ypr))
    true = pnp.camera_pose_of_drone(drone)
    centre = np.asarray(pnp.camera_center(true))
    world = np.stack([gate_corners(g[:3], g[3], centre) for g in gates])
    p_cam = np.asarray(pnp.to_camera(true, jnp.asarray(world.reshape(-1, 3))))
    px = np.asarray(fisheye.project(_cam(camera), p_cam)).reshape(4, 4, 2)
    w, h = camera.size
    vis = (np.asarray(fisheye.project_valid(_cam(camera), p_cam)).reshape(4, 4)
           & (px[..., 0] >= -0.5) & (px[..., 0] <= w - 0.5) & (px[..., 1] >= -0.5) & (px[..., 1] <= h - 0.5))
    if noise_px:
        px = px + noise_px * rng.normal(size=px.shape)
    return {"px": px, "world": world, "vis": vis, "camera": camera, "true": true,
            "position": np.asarray(drone_position, np.float64), "ypr": np.asarray(drone_ypr, np.float64)}


@pytest.fixture(scope="module")
def flight_views():
    """Noise-free views along a lap of the default track with >= 1 whole gate in view."""
    f = fl.fly(fl.default_track(), 1)
    views = []
    for t in range(0, len(f.time_s), 23):
        v = view(f.position_m[t], f.ypr_rad[t], f.gates_true[t])
        if v["vis"].all(-1).any():
            views.append(v)
    return views


def _cv2_pose(v, pixels=None):
    m = v["vis"].reshape(-1)
    px = (v["px"] if pixels is None else pixels).reshape(-1, 1, 2)[m]
    und = cv2.fisheye.undistortPoints(px, K, D)  # normalised pinhole coordinates
    obj = v["world"].reshape(-1, 3)[m]
    _, rvec, tvec = cv2.solvePnP(obj, und, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
    rvec, tvec = cv2.solvePnPRefineLM(obj, und, np.eye(3), None, rvec, tvec,
                                      (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-15))
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def _fisheye_cost(v, rot, trans):
    p_cam = v["world"].reshape(-1, 3) @ rot.T + trans
    px, _ = cv2.fisheye.projectPoints(p_cam[:, None], np.zeros(3), np.zeros(3), K, D)
    r = (px.reshape(-1, 2) - v["px"].reshape(-1, 2))[v["vis"].reshape(-1)]
    return 0.5 * float(np.sum(r * r))


def test_agrees_with_cv2_solvepnp_on_undistorted_points_on_noise_free_views(flight_views):
    """Noise-free views along the flight (1-4 gates, corners to the image border): the pose
    equals cv2.solvePnP (SQPNP + LM) on cv2.fisheye.undistortPoints to 1e-9 (the issue asks
    1e-6) and the truth to 1e-12."""
    assert len(flight_views) >= 10
    res = solve_many(flight_views)
    assert (res.status == pnp.Status.OK).all(), res.status
    worst_cv2 = worst_true = 0.0
    for i, v in enumerate(flight_views):
        rot_cv, t_cv = _cv2_pose(v)
        worst_cv2 = max(worst_cv2, np.abs(res.pose.rotation[i] - rot_cv).max(), np.abs(res.pose.translation[i] - t_cv).max())
        worst_true = max(worst_true, np.abs(res.pose.rotation[i] - np.asarray(v["true"].rotation)).max(),
                         np.abs(res.pose.translation[i] - np.asarray(v["true"].translation)).max())
    assert worst_cv2 < 1e-9 and worst_true < 1e-12, (worst_cv2, worst_true)  # measured 2e-13, 3e-15
    assert res.rms_px.max() < 1e-8
    # the drone pose through the mount is the flight's
    for i in (0, len(flight_views) // 2):
        pos, ypr = pnp.drone_pose(jax.tree.map(lambda a: jnp.asarray(a[i]), res.pose))
        np.testing.assert_allclose(pos, flight_views[i]["position"], atol=1e-9)
        np.testing.assert_allclose(ypr, flight_views[i]["ypr"], atol=1e-9)


def test_with_noise_it_minimises_the_fisheye_error_cv2_does_not(flight_views):
    """With 1 px noise cv2 minimises the error in the undistorted plane; our pose's fisheye
    reprojection error (computed by cv2.fisheye.projectPoints) is never above cv2's."""
    rng = np.random.default_rng(0)
    noisy = [{**v, "px": v["px"] + rng.normal(size=v["px"].shape)} for v in flight_views]
    res = solve_many(noisy)
    assert (res.status == pnp.Status.OK).all()
    gains = []
    for i, v in enumerate(noisy):
        ours = _fisheye_cost(v, res.pose.rotation[i], res.pose.translation[i])
        theirs = _fisheye_cost(v, *_cv2_pose(v))
        assert ours <= theirs * (1 + 1e-9), (i, ours, theirs)
        assert ours == pytest.approx(res.rms_px[i] ** 2 * v["vis"].sum() / 2, rel=1e-6)
        gains.append(theirs - ours)
    assert max(gains) > 1e-3  # the two costs are not the same problem


def test_closed_form_starts_are_exact_on_exact_data(flight_views):
    v = next(v for v in flight_views if v["vis"].all(-1).sum() >= 2)
    rays, _ = jax.jit(fisheye.pixel_rays)(_cam(), jnp.asarray(v["px"].reshape(-1, 2)))
    g = int(np.flatnonzero(v["vis"].all(-1))[0])
    start = jax.jit(pnp.gate_pose)(rays.reshape(4, 4, 3)[g], jnp.asarray(v["world"][g]))
    np.testing.assert_allclose(start.rotation, v["true"].rotation, atol=1e-9)
    np.testing.assert_allclose(start.translation, v["true"].translation, atol=1e-9)
    w = jnp.asarray(v["vis"].reshape(-1), jnp.float64)
    start = jax.jit(pnp.dlt_pose)(rays, jnp.asarray(v["world"].reshape(-1, 3)), w)
    np.testing.assert_allclose(start.rotation, v["true"].rotation, atol=1e-8)
    np.testing.assert_allclose(start.translation, v["true"].translation, atol=1e-8)


def _outputs(cam, px, world, vis):
    """Camera centre and the rotation's first row: what the gradients are taken of."""
    r = pnp.solve(cam, px, world, vis)
    return jnp.concatenate([pnp.camera_center(r.pose), r.pose.rotation[0]]), r.status


_JAC = jax.jit(jax.jacrev(lambda *a: _outputs(*a)[0], argnums=(0, 1, 2)))


def test_gradients_by_implicit_differentiation_equal_finite_differences(flight_views):
    """d(pose)/d(corners, map, fx, fy, cx, cy, k) at the optimum of a noisy view (residuals
    not zero, so the Hessian's second-order terms count): jacrev through custom_root equals
    central differences of re-solved poses (h = 1e-4 px, m, px and 1e-5 for k) to 1e-6."""
    rng = np.random.default_rng(1)
    v = next(v for v in flight_views if v["vis"].all(-1).sum() >= 2)
    v = {**v, "px": v["px"] + rng.normal(size=v["px"].shape)}
    jac = jax.tree.map(np.asarray, _JAC(_cam(), v["px"], v["world"], v["vis"]))
    g = int(np.flatnonzero(v["vis"].all(-1))[0])
    probes = [("px", (g, 0, 0), 1e-4), ("px", (g, 2, 1), 1e-4), ("world", (g, 1, 0), 1e-4),
              ("world", (g, 3, 2), 1e-4), ("fx", None, 1e-4), ("fy", None, 1e-4), ("cx", None, 1e-4),
              ("cy", None, 1e-4), ("k", 0, 1e-5), ("k", 3, 1e-5)]
    cases = []
    for name, idx, h in probes:
        for sign in (1, -1):
            c = dict(v)
            if name in ("px", "world"):
                a = c[name].copy()
                a[idx] += sign * h
                c[name] = a
            else:
                leaf = np.array(getattr(CAMERA, name), np.float64)
                if idx is None:
                    leaf = leaf + sign * h
                else:
                    leaf[idx] += sign * h
                c["camera"] = CAMERA.replace(**{name: leaf})
            cases.append(c)
    res = solve_many(cases)
    assert (res.status == pnp.Status.OK).all()
    out = np.concatenate([np.stack([-res.pose.rotation[i].T @ res.pose.translation[i] for i in range(len(cases))]),
                          res.pose.rotation[:, 0]], 1)
    for p, (name, idx, h) in enumerate(probes):
        fd = (out[2 * p] - out[2 * p + 1]) / (2 * h)
        if name in ("px", "world"):
            an = jac[1 if name == "px" else 2][(slice(None),) + idx]
        else:
            leaf = getattr(jac[0], name)
            an = leaf if idx is None else leaf[:, idx]
        scale = np.abs(fd).max()
        assert scale > 1e-6, (name, idx)
        assert np.abs(an - fd).max() < 1e-6 * scale, (name, idx, an, fd)  # measured <= 1.1e-8


def test_covariance_matches_the_spread_over_noise_draws():
    """Two gates at 4-6 m, 1 px noise, 320 draws: the empirical std of the drone's x, y, z,
    yaw, pitch, roll is within 15 % of the Gauss-Newton prediction, and the mean squared
    Mahalanobis distance is 6 (+-0.8; chi^2 with 6 degrees of freedom)."""
    gates = fl.default_track()
    base = view([-4.2, -1.6, 1.5], [-0.25, 0.05, 0.02], gates)
    assert base["vis"][:2].all()
    base["vis"][2:] = False  # gates 0 and 1 only
    rng = np.random.default_rng(2)
    draws = [{**base, "px": base["px"] + rng.normal(size=base["px"].shape)} for _ in range(320)]
    res = solve_many(draws)
    assert (res.status == pnp.Status.OK).all()

    @jax.jit
    @jax.vmap
    def drone(pose, cov):
        return jnp.concatenate(pnp.drone_pose(pose)), pnp.drone_covariance(pose, cov)

    est, covs = jax.tree.map(np.asarray, drone(res.pose, res.covariance))
    pred = covs.mean(0)
    ratio = est.std(0, ddof=1) / np.sqrt(np.diag(pred))
    assert np.all(np.abs(ratio - 1) < 0.15), ratio
    err = est - np.concatenate([base["position"], base["ypr"]])
    maha = np.einsum("ni,ij,nj->n", err, np.linalg.inv(pred), err)
    assert abs(maha.mean() - 6) < 0.8, maha.mean()
    assert 0.005 < math.sqrt(pred[0, 0]) < 0.1  # centimetres at 160x120 and 4-6 m


def test_bad_input_gives_a_status_and_no_nan(flight_views):
    """Fewer than 4 corners, all corners on one line, no closed-form start: a status, the
    identity pose, zero covariance, finite gradients; a prior makes the last one solvable."""
    v = next(v for v in flight_views if v["vis"].all(-1).sum() >= 2)
    full = np.flatnonzero(v["vis"].all(-1))
    g0, g1 = int(full[0]), int(full[1])
    three = np.zeros_like(v["vis"])
    three[g0, :3] = True
    none = np.zeros_like(v["vis"])
    five = np.zeros_like(v["vis"])
    five[g0, :3] = five[g1, :2] = True  # no whole gate, fewer than 6 corners
    # two gates side by side at one height, facing the camera: their top edges on one line
    line_gates = np.array([[4.0, -1.2, 2.0, 0.0], [4.0, 1.0, 2.0, 0.0], [0.0, 9.0, 2.0, 0.0], [0.0, -9.0, 2.0, 0.0]])
    line = view([0.0, 0.0, 1.2], [0.0, 0.0, 0.0], line_gates)
    top = np.zeros_like(line["vis"])
    top[:2, :2] = True
    assert line["vis"][:2, :2].all()
    cases = [{**v, "vis": three}, {**v, "vis": none}, {**v, "vis": five}, {**line, "vis": top},
             {**v, "vis": five, "prior": pnp.CameraPose(jnp.asarray(v["true"].rotation),
                                                          jnp.asarray(v["true"].translation) + 0.2)}]
    res = solve_many(cases)
    expect = [pnp.Status.TOO_FEW_CORNERS, pnp.Status.TOO_FEW_CORNERS, pnp.Status.NO_INITIAL_GUESS,
              pnp.Status.DEGENERATE, pnp.Status.OK]
    assert res.status.tolist() == [int(s) for s in expect]
    for leaf in jax.tree.leaves(res):
        assert np.all(np.isfinite(leaf))
    for i in range(4):
        np.testing.assert_array_equal(res.pose.rotation[i], np.eye(3))
        assert not res.pose.translation[i].any() and not res.covariance[i].any()
    np.testing.assert_allclose(res.pose.translation[4], v["true"].translation, atol=1e-9)
    assert res.corners_used.tolist()[:4] == [3, 0, 5, 4]
    for c in cases[:4]:
        jac = _JAC(_cam(), c["px"], c["world"], c["vis"])
        assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(jac))


def test_solve_small_is_lapacks_solve_with_pivoting():
    """The LM loop's own small solve (no LAPACK call: see its docstring) equals numpy's
    ``solve`` on random systems, pivots past a zero on the diagonal, flags a singular matrix
    with non-finite values (LM's step guard) and rejects bad shapes."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(300, 6, 6)) + 3.0 * np.eye(6)
    b = rng.normal(size=(300, 6))
    x = np.asarray(jax.jit(jax.vmap(pnp.solve_small))(a, b))
    np.testing.assert_allclose(x, np.linalg.solve(a, b[..., None])[..., 0], rtol=1e-10, atol=1e-12)
    small = jax.jit(pnp.solve_small)  # one program for both 3x3 systems (eager, each unrolled op compiled alone)
    swap = jnp.asarray([[0.0, 1.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 4.0]])
    np.testing.assert_allclose(small(swap, jnp.asarray([3.0, 4.0, 8.0])), [2.0, 3.0, 2.0])
    assert not np.isfinite(np.asarray(small(jnp.ones((3, 3)), jnp.ones(3)))).all()
    with pytest.raises(ValueError, match="solve_small"):
        pnp.solve_small(jnp.ones((3, 2)), jnp.ones(3))
