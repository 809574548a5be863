"""Anchors for the ego-motion network on the same frames: classical monocular VO and PnP on gate corners.

Both are scored as the network is (:mod:`gatejax.egomotion.metrics`), on the frames of its
poses: the estimate of frames ``STACK - 2 .. T - 1`` against the truth.

**Monocular VO** (:func:`visual_odometry`), per pair of consecutive frames ``(i-1, i)``:

1. features: ``cv2.goodFeaturesToTrack`` (Shi-Tomasi) on frame i-1, tracked into frame i
   by pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``), kept when tracking back lands
   within ``fb_max_px`` of the start (forward-backward check);
2. undistortion through the sequence's fisheye (``cv2.fisheye.undistortPoints`` with its
   K and D, :func:`undistort`) to normalised pinhole coordinates, the rays more than
   ``max_angle_deg`` off the optical axis dropped (the plane's coordinates run off to
   infinity at 90 deg);
3. ``cv2.findEssentialMat`` (RANSAC, the threshold ``ransac_px`` divided by the focal
   length) and ``cv2.recoverPose`` on the normalised points (:func:`two_view`): the
   rotation and the unit direction of camera i's centre in camera i-1's optical frame,
   ``d = -R^T t``;
4. the scale from the ground truth, as monocular VO is usually scored (:func:`vo_step`):
   the direction is turned into the body frame by the camera mount's rotation, and scaled
   to the true length of the camera centre's step; the mount's offset ``o`` makes the
   body's step ``R_{i-1}^T (c_i - c_{i-1}) - (R_rel - I) o`` with ``R_rel = R_{i-1}^T R_i``
   (the true orientations, as Eq. 2 integrates with them);
5. integrated by Eq. 2 with the true orientations (:func:`gatejax.egomotion.sequences.integrate`).

A pair with too few tracks or inliers keeps the last pair's direction (``ok`` False).
Only the direction comes from the images: with the true scale and orientations this
anchor measures how well two views fix the direction of travel.

**PnP on gate corners** (:func:`pnp_localise`): the project's localisation
(:func:`gatejax.mapping.localise.make_localiser`: every whole gate's closed-form poses and
the last pose proposed, PnP through the fisheye against the known gates, the best fit
kept), from the corner detector's corners put in the map gates' slots by the oracle
association (:func:`gatejax.mapping.corner_flight.associate`) or from the renderer's exact
corners. An absolute pose per frame where enough corners are seen; the frames without one
are marked and the errors are over the frames it localises (``valid``), the coverage
beside. ``filtered``: :func:`gatejax.mapping.localise.fuse`'s constant-velocity filter over
those poses, which has a position at every frame.

Pure functions of arrays; the VO and PnP loops read the clock (``time.perf_counter``) to
give each frame's time; loading checkpoints and frames is the caller's.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import cv2
import numpy as np

from gatejax.egomotion import metrics as EM
from gatejax.egomotion import sequences as S
from gatejax.geometry import fisheye

Clock = Callable[[], float]


# ----------------------------------------------------------------------------- monocular VO


@dataclass(frozen=True)
class VOConfig:
    """Features, tracking and the two-view geometry of :func:`visual_odometry`."""

    max_corners: int = 300
    quality: float = 0.01  # of goodFeaturesToTrack, relative to the strongest corner
    min_distance_px: float = 6.0
    window_px: int = 21  # Lucas-Kanade window
    levels: int = 3  # pyramid levels above the image
    fb_max_px: float = 1.0  # forward-backward disagreement that drops a track
    max_angle_deg: float = 80.0  # rays further off the optical axis are dropped
    ransac_px: float = 1.0  # RANSAC threshold, px at the focal length
    min_inliers: int = 12


def track(prev: np.ndarray, cur: np.ndarray, config: VOConfig = VOConfig()) -> tuple[np.ndarray, np.ndarray]:
    """``(px_prev (N, 2), px_cur (N, 2))`` float64: Shi-Tomasi corners of the uint8 grey frame
    ``prev`` tracked into ``cur`` by pyramidal Lucas-Kanade, forward-backward checked."""
    p0 = cv2.goodFeaturesToTrack(prev, config.max_corners, config.quality, config.min_distance_px)
    if p0 is None or len(p0) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    lk = dict(winSize=(config.window_px, config.window_px), maxLevel=config.levels,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, **lk)
    fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
    keep = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < config.fb_max_px)
    return p0.reshape(-1, 2)[keep].astype(np.float64), p1.reshape(-1, 2)[keep].astype(np.float64)


def undistort(camera: fisheye.Camera, px: np.ndarray, max_angle_deg: float = 90.0) -> tuple[np.ndarray, np.ndarray]:
    """``(normalised (N, 2), ok (N,))``: pixels ``px (N, 2)`` of the Kannala-Brandt ``camera``
    as pinhole coordinates ``(x / z, y / z)`` of their rays (``cv2.fisheye.undistortPoints``
    with :func:`gatejax.geometry.camera.to_k_d`); ``ok``: finite and less than
    ``max_angle_deg`` off the optical axis."""
    px = np.asarray(px, np.float64).reshape(-1, 2)
    if not len(px):
        return np.zeros((0, 2)), np.zeros(0, bool)
    K, D = fisheye.to_k_d(camera)
    n = cv2.fisheye.undistortPoints(px.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    r = np.linalg.norm(n, axis=1)
    ok = np.isfinite(r) & (np.arctan(np.where(np.isfinite(r), r, np.inf)) < math.radians(max_angle_deg))
    return n, ok


class TwoView(NamedTuple):
    rotation: np.ndarray  # (3, 3) camera i-1 -> camera i: x_i = R x_{i-1} + t
    direction: np.ndarray  # (3,) unit: camera i's centre in camera i-1's optical frame, -R^T t
    inliers: int


def two_view(n_prev: np.ndarray, n_cur: np.ndarray, threshold: float, min_inliers: int = 12,
             refine_iterations: int = 20, seed: int = 0) -> TwoView | None:
    """The relative pose of two views from matched normalised points ``(N, 2)``:
    ``cv2.findEssentialMat`` by RANSAC at ``threshold`` (normalised units), ``cv2.recoverPose``
    (the cheirality check picks the pose), then :func:`refine` over the points it kept
    (RANSAC's pose is a minimal sample's: degrees off with a fifth of a pixel of noise);
    None with fewer than ``min_inliers`` points in front of both views. OpenCV's random
    generator is seeded with ``seed`` first (``cv2.setRNGSeed``): the same points, the same pose."""
    if len(n_prev) < max(min_inliers, 5):
        return None
    cv2.setRNGSeed(seed)
    eye = np.eye(3)
    E, mask = cv2.findEssentialMat(n_prev, n_cur, eye, method=cv2.RANSAC, prob=0.999, threshold=threshold)
    if E is None or E.shape[0] < 3:
        return None
    inliers, R, t, kept = cv2.recoverPose(E[:3], n_prev, n_cur, eye, mask=mask)
    if inliers < min_inliers:
        return None
    keep = kept.ravel() > 0
    R, t = refine(R, t.ravel(), n_prev[keep], n_cur[keep], refine_iterations, scale=threshold / 2)
    d = -R.T @ t
    return TwoView(R, d / np.linalg.norm(d), int(inliers))


def sampson(E: np.ndarray, n_prev: np.ndarray, n_cur: np.ndarray) -> np.ndarray:
    """``(N,)`` Sampson distances (first-order geometric error, normalised units) of matched
    normalised points under the essential matrix ``E`` (``x_cur^T E x_prev = 0``)."""
    x1 = np.concatenate([n_prev, np.ones((len(n_prev), 1))], 1)
    x2 = np.concatenate([n_cur, np.ones((len(n_cur), 1))], 1)
    ex1, etx2 = x1 @ E.T, x2 @ E
    den = ex1[:, 0] ** 2 + ex1[:, 1] ** 2 + etx2[:, 0] ** 2 + etx2[:, 1] ** 2
    return np.sum(x2 * ex1, 1) / np.sqrt(den + 1e-300)


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def refine(R: np.ndarray, t: np.ndarray, n_prev: np.ndarray, n_cur: np.ndarray, iterations: int = 10,
           scale: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` (``t`` unit) of ``E = [t]x R`` fitted to matched normalised points from a
    start ``(R, t)``: Levenberg-Marquardt over the 5 degrees of freedom (a rotation
    ``exp([w]) R`` and ``t`` moved in its tangent plane, forward-difference Jacobian) on the
    Sampson distances (:func:`sampson`), under Cauchy's loss ``log(1 + (r / scale)^2)`` with
    ``scale`` (default: none, least squares) so that a near-threshold outlier RANSAC let
    through does not pull the pose (iteratively reweighted)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64) / np.linalg.norm(t)
    if len(n_prev) < 6 or iterations < 1:
        return R, t

    def pose(p, R, t, b):
        t2 = t + b @ p[3:]
        return cv2.Rodrigues(p[:3])[0] @ R, t2 / np.linalg.norm(t2)

    def residual(p, R, t, b):
        Rp, tp = pose(p, R, t, b)
        return sampson(_skew(tp) @ Rp, n_prev, n_cur)

    def cost(r):
        return float(np.sum(r ** 2)) if scale is None else float(np.sum(np.log1p((r / scale) ** 2)))

    lam, eps = 1e-3, 1e-7
    for _ in range(iterations):
        b = np.linalg.svd(t[None])[2][1:].T  # (3, 2) orthonormal to t
        r0 = residual(np.zeros(5), R, t, b)
        J = np.stack([(residual(eps * e, R, t, b) - r0) / eps for e in np.eye(5)], 1)
        w = np.ones_like(r0) if scale is None else 1.0 / (1.0 + (r0 / scale) ** 2)
        g, H = J.T @ (w * r0), J.T @ (w[:, None] * J)
        c0 = cost(r0)
        while lam < 1e8:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
            if cost(residual(step, R, t, b)) < c0:
                R, t = pose(step, R, t, b)
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
        else:
            break
    return R, t

    def pose(p, R, t, b):
        t2 = t + b @ p[3:]
        return cv2.Rodrigues(p[:3])[0] @ R, t2 / np.linalg.norm(t2)

    def residual(p, R, t, b):
        Rp, tp = pose(p, R, t, b)
        return sampson(_skew(tp) @ Rp, n_prev, n_cur)

    lam, eps = 1e-3, 1e-7
    for _ in range(iterations):
        b = np.linalg.svd(t[None])[2][1:].T  # (3, 2) orthonormal to t
        r0 = residual(np.zeros(5), R, t, b)
        J = np.stack([(residual(eps * e, R, t, b) - r0) / eps for e in np.eye(5)], 1)
        g, H = J.T @ r0, J.T @ J
        while lam < 1e8:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
            if np.sum(residual(step, R, t, b) ** 2) < np.sum(r0 ** 2):
                R, t = pose(step, R, t, b)
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
        else:
            break
    return R, t


def mount_rotation(mount: fisheye.Mount) -> np.ndarray:
    """The mount's optical -> body rotation ``Ry(pitch) OPTICAL_TO_BODY`` in float64 numpy
    (:func:`gatejax.geometry.fisheye.mount_rotation`)."""
    return S.rotation_matrix(np.array([0.0, float(mount.pitch_rad), 0.0])) @ fisheye.OPTICAL_TO_BODY


def vo_step(direction_cam: np.ndarray, true_step_body_m: np.ndarray, rotation_prev: np.ndarray,
            rotation_cur: np.ndarray, mount: fisheye.Mount | None = None) -> np.ndarray:
    """The body's step ``p^c_i (3,)`` (Eq. 1's frame) of a unit direction of the camera
    centre in camera i-1's optical frame, scaled to the true step's length (module docstring,
    step 4); ``true_step_body_m`` is Eq. 1's ``p^c_i``, the rotations body -> world."""
    mount = fisheye.Mount() if mount is None else mount
    M = mount_rotation(mount)
    lever = (rotation_prev.T @ rotation_cur - np.eye(3)) @ np.asarray(mount.offset_m, np.float64)
    scale = np.linalg.norm(np.asarray(true_step_body_m, np.float64) + lever)
    return scale * (M @ direction_cam) - lever


def visual_odometry(frames: np.ndarray, camera: fisheye.Camera, position_m: np.ndarray, rotation: np.ndarray,
                    first: int = S.STACK - 2, config: VOConfig = VOConfig(), mount: fisheye.Mount | None = None,
                    clock: Clock = time.perf_counter) -> dict[str, Any]:
    """Monocular VO (module docstring) over frames ``first .. T-1`` of grey ``frames (T, H, W)``
    with the true ``position_m (T, 3)`` and body -> world ``rotation (T, 3, 3)`` (the scale,
    the lever arm and Eq. 2's orientations).

    Returns ``estimate_m`` / ``truth_m`` ``(T - first, 3)``, ``relative_m`` ``(T - first - 1, 3)``,
    ``ok`` (the pairs with a pose), ``inliers``, ``tracks``, ``ms`` (each pair's time: tracking,
    undistortion, essential matrix, recoverPose) and the metrics of
    :func:`gatejax.egomotion.metrics.summary` with ``ms_per_pose`` (the median) beside.
    """
    frames = np.asarray(frames)
    truth_rel = S.relative_translations(position_m, rotation)
    threshold = config.ransac_px / float(camera.fx)
    M = mount_rotation(mount or fisheye.Mount())
    last_dir = M.T @ np.array([1.0, 0.0, 0.0])  # the body's forward axis until a pair gives one
    rel, ok, inliers, tracks, ms = [], [], [], [], []
    for i in range(first + 1, len(frames)):
        t0 = clock()
        p0, p1 = track(frames[i - 1], frames[i], config)
        n0, ok0 = undistort(camera, p0, config.max_angle_deg)
        n1, ok1 = undistort(camera, p1, config.max_angle_deg)
        keep = ok0 & ok1
        view = two_view(n0[keep], n1[keep], threshold, config.min_inliers)
        ms.append(1e3 * (clock() - t0))
        tracks.append(int(keep.sum()))
        ok.append(view is not None)
        inliers.append(0 if view is None else view.inliers)
        if view is not None:
            last_dir = view.direction
        rel.append(vo_step(last_dir, truth_rel[i - 1], rotation[i - 1], rotation[i], mount))
    rel = np.asarray(rel, np.float64)
    estimate = S.integrate(position_m[first], rotation[first:-1], rel)
    truth = np.asarray(position_m[first:], np.float64)
    direction_err = np.degrees(np.arccos(np.clip(np.sum(_unit(rel) * _unit(truth_rel[first:]), 1), -1, 1)))
    return {**EM.summary(estimate, truth), "ms_per_pose": float(np.median(ms)), "poses": len(rel),
            "pairs_ok": int(np.sum(ok)), "median_direction_error_deg": float(np.median(direction_err)),
            "median_tracks": float(np.median(tracks)), "median_inliers": float(np.median(inliers)),
            "estimate_m": estimate, "truth_m": truth, "relative_m": rel, "ok": np.asarray(ok), "ms": np.asarray(ms)}


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


# ----------------------------------------------------------------------------- PnP on gate corners


def ypr_of_rotation(rotation: np.ndarray) -> np.ndarray:
    """``(..., 3)`` yaw, pitch, roll of body -> world ``Rz(yaw) Ry(pitch) Rx(roll)`` matrices
    ``(..., 3, 3)`` (pitch in [-pi/2, pi/2]; the inverse of
    :func:`gatejax.egomotion.sequences.rotation_matrix`)."""
    R = np.asarray(rotation, np.float64)
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    return np.stack([yaw, pitch, roll], -1)


def flight_of(seq: S.Sequence, gates: np.ndarray):
    """A :class:`gatejax.mapping.flight.Flight` of a sequence's poses through ``gates (G, 4)``
    (fixed gates; no passes recorded), for the mapping's localisation."""
    from gatejax.mapping import flight as fl

    t = len(seq.time_s)
    rate = (t - 1) / float(seq.time_s[-1] - seq.time_s[0])
    empty = np.zeros(0, np.int64)
    return fl.Flight(time_s=np.asarray(seq.time_s, np.float64), position_m=np.asarray(seq.position_m, np.float64),
                     ypr_rad=np.unwrap(ypr_of_rotation(seq.rotation), axis=0),
                     gates_true=np.broadcast_to(np.asarray(gates, np.float64), (t, *np.shape(gates))).copy(),
                     pass_frame=empty, pass_gate=empty, pass_lap=empty, rate_hz=float(rate))


def resize_frames(frames_rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``(T, H', W', 3)``: RGB frames resized to ``size = (W', H')`` (``cv2.INTER_AREA``; the
    camera of the result is ``fisheye.scaled(camera, size, "area")``)."""
    return np.stack([f if f.shape[1::-1] == tuple(size) else cv2.resize(f, tuple(size), interpolation=cv2.INTER_AREA)
                     for f in frames_rgb])


def detector_corners(variables, config, frames_rgb: np.ndarray, true_px: np.ndarray, true_visible: np.ndarray,
                     clock: Clock = time.perf_counter) -> tuple[Any, float]:
    """``(associated, ms_per_frame)``: the corner detector's gates of ``frames_rgb (T, H, W, 3)``
    at its input size (:func:`gatejax.detectors.corners.driver.predict` and ``detect``, in
    batches), put in the map gates' slots by the oracle association with the true corners
    ``(T, G, 4, 2)`` (:func:`gatejax.mapping.corner_flight.associate`); the detection's time
    per frame (the network after a compiling batch, and the decoding)."""
    from gatejax.detectors.corners import driver as cdriver
    from gatejax.mapping import corner_flight as cfl

    cdriver.predict(variables, config.arch, frames_rgb[:1])  # compile outside the clock
    t0 = clock()
    gates = cdriver.detect(cdriver.predict(variables, config.arch, frames_rgb), config)
    ms = 1e3 * (clock() - t0) / max(len(frames_rgb), 1)
    return cfl.associate(gates, true_px, true_visible), ms


class PnPTrack(NamedTuple):
    position_m: np.ndarray  # (T, 3) PnP's drone position per frame (0 where none)
    ok: np.ndarray  # (T,) a pose was found
    gates_used: np.ndarray  # (T,) int
    filtered_m: np.ndarray  # (T, 3) the constant-velocity filter over the poses (every frame)
    ms_per_frame: float  # the localiser's time per frame (the scan after a compiling run)
    covariance_m2: np.ndarray  # (T, 3, 3) PnP's covariance of the position (0 where no pose)


@functools.lru_cache(maxsize=1)
def _localiser():
    """One jitted localiser for every call (its compiled programs are kept between flights)."""
    from gatejax.mapping import localise as lo

    return lo.make_localiser()


def pnp_localise(camera: fisheye.Camera, flight, corners_px: np.ndarray, visible: np.ndarray, sigma_px: float,
                 clock: Clock = time.perf_counter) -> PnPTrack:
    """PnP per frame of ``flight`` from ``corners_px (T, G, 4, 2)`` / ``visible (T, G, 4)``
    in the map gates' slots (:func:`gatejax.mapping.localise.make_localiser`, in float64,
    from the flight's first pose), then :func:`gatejax.mapping.localise.fuse`; ``sigma_px``
    scales PnP's covariance (the corners' error)."""
    import jax
    import jax.numpy as jnp

    from gatejax.geometry import pnp
    from gatejax.mapping import localise as lo

    with jax.enable_x64(True):
        f64 = lambda a: jnp.asarray(a, jnp.float64)  # noqa: E731
        cam = jax.tree.map(f64, camera)
        drone0 = fisheye.Pose(f64(flight.position_m[0]), *(f64(v) for v in flight.ypr_rad[0]))
        run = _localiser()
        args = (cam, f64(flight.gates_true), f64(corners_px), jnp.asarray(visible, bool),
                pnp.camera_pose_of_drone(drone0), max(float(sigma_px), 1e-3))
        jax.block_until_ready(run(*args))  # compile outside the clock
        t0 = clock()
        est = jax.block_until_ready(run(*args))
        ms = 1e3 * (clock() - t0) / len(flight.time_s)
        fused = lo.fuse(est, flight.rate_hz, flight.position_m[0], float(flight.ypr_rad[0, 0]))
        ok = np.asarray(est.status) == pnp.Status.OK
        return PnPTrack(np.asarray(est.position_m), ok, np.asarray(est.gates_used), np.asarray(fused.position_m), ms,
                        np.asarray(est.covariance)[:, :3, :3])


def pnp_summary(result: PnPTrack, truth_m: np.ndarray, first: int = S.STACK - 2) -> dict[str, Any]:
    """The metrics of PnP's poses over frames ``first .. T-1`` (``truth_m (T, 3)``): over the
    frames it localises (``frames_valid`` of ``frames``, the coverage), ``filtered``:
    the filter's track over every frame, and ``track``: ``result`` itself."""
    truth = np.asarray(truth_m, np.float64)[first:]
    valid = result.ok[first:]
    est = np.where(valid[:, None], result.position_m[first:], np.nan)
    out: dict[str, Any] = {"frames": int(len(truth)), "frames_valid": int(valid.sum()),
                           "coverage": float(valid.mean()), "ms_per_pose": result.ms_per_frame,
                           "frames_without_pose": (np.flatnonzero(~valid) + first).tolist()}
    if valid.sum() >= 2:
        out.update(EM.summary(est, truth, valid))
    else:
        out.update(t_rel_m=float("nan"), rmse_m=float("nan"), rmse_unaligned_m=float("nan"))
    filt = EM.summary(result.filtered_m[first:], truth)
    out["filtered"] = {k: v for k, v in filt.items() if k != "segments"}
    out["estimate_m"], out["truth_m"], out["track"] = est, truth, result
    return out


def detector_matches(frame_size: tuple[int, int], input_size: tuple[int, int]) -> bool:
    """Whether frames of ``frame_size = (W, H)`` can feed a detector of ``input_size``: the
    same aspect ratio, and not smaller (they are resized down to it)."""
    (w, h), (iw, ih) = frame_size, input_size
    return w * ih == h * iw and w >= iw


def pnp_anchor(seq: S.Sequence, gates: np.ndarray, camera: fisheye.Camera, frames_rgb: np.ndarray | None = None,
               detector: tuple[Any, Any] | None = None, first: int = S.STACK - 2, sigma_px: float = 1.0,
               clock: Clock = time.perf_counter) -> dict[str, Any]:
    """PnP on gate corners along ``seq`` (module docstring), from ``detector = (variables,
    config)`` (a corner checkpoint's) on ``frames_rgb (T, H, W, 3)`` resized to its input,
    else from the renderer's exact corners at ``camera``'s size (PnP's covariance scaled by
    ``sigma_px``). Returns :func:`pnp_summary`'s dict with ``corners`` (which), ``ms_per_pose``
    (detection, when a detector runs, plus PnP), and, with the detector, its corner error."""
    from gatejax.mapping import localise as lo

    flight = flight_of(seq, gates)
    extra: dict[str, Any] = {}
    if detector is not None:
        variables, config = detector
        size = tuple(config.image_size)
        cam = fisheye.scaled(camera, size, "area")
        truth = lo.flight_corners(flight, cam)
        found, ms_detect = detector_corners(variables, config, resize_frames(frames_rgb, size), truth.corners_px,
                                            truth.visible, clock)
        err = found.errors_px
        sigma_px = float(np.sqrt(np.mean(err ** 2) / 2)) if err.size else sigma_px
        result = pnp_localise(cam, flight, found.corners_px, found.visible, sigma_px, clock)
        extra = {"corners": f"detector at {size[0]}x{size[1]}", "ms_detect": ms_detect, "ms_pnp": result.ms_per_frame,
                 "corner_error_median_px": float(np.median(err)) if err.size else float("nan"),
                 "detections": found.detections, "associated": found.associated}
        result = result._replace(ms_per_frame=ms_detect + result.ms_per_frame)
    else:
        truth = lo.flight_corners(flight, camera)
        result = pnp_localise(camera, flight, truth.corners_px, truth.visible, sigma_px, clock)
        extra = {"corners": f"ground truth at {camera.size[0]}x{camera.size[1]}", "ms_pnp": result.ms_per_frame}
    return {**pnp_summary(result, seq.position_m, first), **extra}
