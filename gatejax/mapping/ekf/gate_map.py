"""The gate map: one filter per gate along a flight (Eq. 8 with the measurements of
:mod:`~gatejax.mapping.ekf.measurement`), association, crowding, ``lax.scan`` over time
(:mod:`gatejax.mapping.ekf`)."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from gatejax.geometry import fisheye
from gatejax.mapping.ekf.filter import (CAMERA, MEAS_DIM, WORLD, YAW, Array, GaussState, _entries, _entries2,
                                        _joseph_update, _update_linearised, chi2_quantile, jacobian, mahalanobis2,
                                        predict, projected_cov, wrap_angle)
from gatejax.mapping.ekf.measurement import (FittedNoise, FrameDetections, NoiseModel, _model_fn, _mount,
                                             default_noise, detection_noise, detections_to_world)



# --------------------------------------------------------------- single-gate filter


def filter_sequence(
    init: GaussState,
    z: Array,
    R: Array,
    mask: Array,
    Q: Array,
    model: str = WORLD,
    h_args: tuple = (),
    yaw_period_rad: Array = math.pi,
) -> GaussState:
    """Gates over time: predict then (masked) update at every step, ``lax.scan``.

    Args:
      init: ``mean (..., 4)``, ``cov (..., 4, 4)`` before the first step: one gate, or
        any leading batch axes ``...`` (gates, flights), filtered independently.
      z: ``(T, ..., 4)`` measurements; R: ``(T, ..., 4, 4)``; mask: ``(T, ...)`` bool.
      Q: ``(4, 4)`` process noise per step.
      model: ``"world"`` or ``"camera"`` (static).
      h_args: for ``"camera"``, ``(camera, poses, mount)`` with ``poses`` a ``Pose`` whose
        leaves have a leading ``T`` axis (shared by the batch; the mount may be None).

    Returns:
      The posterior after every step, ``mean (T, ..., 4)``, ``cov (T, ..., 4, 4)``.

    The scan carries the batch "entries first" (``(4, ...)``, ``(4, 4, ...)``), so a large
    batch runs as one vectorised loop per step (see ``benchmarks/ekf.py``).
    """
    h = _model_fn(model)
    if model == CAMERA:
        camera, poses, mount = h_args
    else:
        camera = poses = mount = None
    # the batch is flattened to one axis, the last one: long contiguous vector loops
    batch = init.mean.shape[:-1]
    size = math.prod(batch)
    steps = z.shape[0]
    Q_e = _entries2(jnp.asarray(Q, init.cov.dtype))[..., None]
    z_e = jnp.moveaxis(z, -1, 1).reshape(steps, 4, size)
    R_e = jnp.moveaxis(jnp.broadcast_to(R, z.shape + (4,)), (-2, -1), (1, 2)).reshape(
        steps, 4, 4, size)
    mask = jnp.broadcast_to(jnp.asarray(mask, bool), z.shape[:-1]).reshape(steps, size)

    def step(carry, inputs):
        m, P = carry
        z_t, R_t, mask_t, pose_t = inputs
        P = P + Q_e  # Eq. 8 predict
        if model == CAMERA:
            mean = jnp.moveaxis(m, 0, -1)
            args = (camera, pose_t, mount)
            hx = _entries(h(mean, *args))
            H = _entries2(jacobian(h, mean, args))
        else:
            hx, H = m, None
        y = [z_t[i] - hx[i] for i in range(4)]
        y[YAW] = wrap_angle(y[YAW], yaw_period_rad)
        carry = _joseph_update(m, P, y, H, R_t, mask_t)
        return carry, carry

    init_e = (_entries(init.mean).reshape(4, size), _entries2(init.cov).reshape(4, 4, size))
    _, (m, P) = jax.lax.scan(step, init_e, (z_e, R_e, mask, poses))
    m = jnp.moveaxis(m, 1, -1).reshape((steps,) + batch + (4,))
    P = jnp.moveaxis(P, (1, 2), (-2, -1)).reshape((steps,) + batch + (4, 4))
    return GaussState(m, P)


class Association(NamedTuple):
    """Result of :func:`associate` for G gates and K detections.

    Every valid detection is exactly one of: fused, rejected (by the outlier gate),
    crowded (not considered: :func:`crowded_detections`) or unmatched (no gate within the
    threshold, or its gate took a nearer detection).
    """

    det_of_gate: Array  # (G,) int32: index of the detection fused into each gate
    gate_mask: Array  # (G,) bool: the gate gets a measurement this frame
    gate_of_det: Array  # (K,) int32: gate a detection is fused into, -1 if none
    n_unmatched: Array  # int32: valid detections neither fused nor rejected
    det_mahalanobis2: Array  # (K,) innovation d2 against the nearest gate's filter (inf: untested)
    det_rejected: Array  # (K,) bool: tested and above the outlier gate
    rejected_of_gate: Array  # (G,) int32: detections each gate's filter rejected this frame
    n_rejected: Array  # int32
    det_crowded: Array = None  # (K,) bool: valid, but crowded (:func:`crowded_detections`)
    n_crowded: Array = None  # int32


def nearest_gate(gate_positions_m: Array, det_positions_m: Array) -> tuple[Array, Array]:
    """Each detection's nearest gate ``(K,)`` int and its Euclidean distance ``(K,)`` (m)."""
    diff = det_positions_m[:, None, :] - gate_positions_m[None, :, :]
    dist = jnp.sqrt(jnp.sum(diff * diff, axis=-1))  # (K, G)
    return jnp.argmin(dist, axis=1), jnp.min(dist, axis=1)


def associate(gate_positions_m: Array, det_positions_m: Array, det_valid: Array,
              threshold_m: Array, innovation_d2: Array | None = None,
              chi2_threshold: Array = math.inf, crowded: Array | None = None) -> Association:
    """Nearest-gate association (paper: coarse map, nearest by Euclidean distance), with an
    optional outlier gate on the innovation.

    Args:
      gate_positions_m: ``(G, 3)`` predicted gate centres.
      det_positions_m: ``(K, 3)`` back-projected detections; det_valid ``(K,)`` bool.
      threshold_m: a detection farther than this from every gate is not fused.
      innovation_d2: ``(K,)`` innovation ``y^T S^-1 y`` of every detection for the filter
        of its :func:`nearest_gate` (:func:`mahalanobis2`); None: no outlier gate.
      chi2_threshold: a detection whose ``innovation_d2`` is at or above this is rejected;
        ``inf`` (the default) rejects none, whatever the distances (nan included).
      crowded: ``(K,)`` bool, detections left out (counted as crowded); None: none.
    """
    nearest, d_near = nearest_gate(gate_positions_m, det_positions_m)
    crowded = jnp.zeros(d_near.shape, bool) if crowded is None else det_valid & crowded
    in_reach = det_valid & ~crowded & (d_near < threshold_m)
    num_gates = gate_positions_m.shape[0]
    if innovation_d2 is None:
        d2 = jnp.full(d_near.shape, jnp.inf, d_near.dtype)
        rejected = jnp.zeros(d_near.shape, bool)
    else:
        d2 = innovation_d2
        chi2_threshold = jnp.asarray(chi2_threshold, d2.dtype)
        rejected = in_reach & ~jnp.isinf(chi2_threshold) & ~(d2 < chi2_threshold)
        d2 = jnp.where(in_reach, d2, jnp.inf)
    candidate = in_reach & ~rejected
    gate_ids = jnp.arange(num_gates)[None, :]
    claims = candidate[:, None] & (nearest[:, None] == gate_ids)
    cost = jnp.where(claims, d_near[:, None], jnp.inf)  # (K, G)
    det_of_gate = jnp.argmin(cost, axis=0).astype(jnp.int32)
    gate_mask = jnp.any(claims, axis=0)
    k = jnp.arange(det_positions_m.shape[0])
    fused = candidate & (det_of_gate[nearest] == k)
    return Association(
        det_of_gate=det_of_gate,
        gate_mask=gate_mask,
        gate_of_det=jnp.where(fused, nearest, -1).astype(jnp.int32),
        n_unmatched=jnp.sum(det_valid & ~fused & ~rejected & ~crowded).astype(jnp.int32),
        det_mahalanobis2=d2,
        det_rejected=rejected,
        rejected_of_gate=jnp.sum(rejected[:, None] & (nearest[:, None] == gate_ids),
                                 axis=0).astype(jnp.int32),
        n_rejected=jnp.sum(rejected).astype(jnp.int32),
        det_crowded=crowded,
        n_crowded=jnp.sum(crowded).astype(jnp.int32),
    )


# a gate nearer than this is being flown through: its projection sweeps the whole image
CROWD_MIN_DISTANCE_M = 0.3


def crowded_detections(frame: FrameDetections, gates_mean: Array, camera: fisheye.Camera,
                       radius_px: Array, mount: fisheye.Mount | None = None) -> Array:
    """``(K,)`` bool: the detection's centre has two or more of the gates ``gates_mean (G, 4)``
    (the predicted map) within ``radius_px`` pixels, counting the gates that project inside
    the image from in front of the lens and farther than :data:`CROWD_MIN_DISTANCE_M`.
    ``radius_px`` 0: none is crowded."""
    p_cam = fisheye.world_to_camera(gates_mean[:, :3], frame.pose, _mount(mount))
    px = fisheye.project(camera, p_cam)
    width, height = camera.size
    seen = (fisheye.project_valid(camera, p_cam)
            & (jnp.linalg.norm(p_cam, axis=-1) > CROWD_MIN_DISTANCE_M)
            & (px[:, 0] >= 0) & (px[:, 0] < width) & (px[:, 1] >= 0) & (px[:, 1] < height))
    d_px = jnp.linalg.norm(frame.raw[:, None, :2] - px[None, :, :], axis=-1)  # (K, G)
    near = seen[None, :] & (d_px < jnp.asarray(radius_px, d_px.dtype))
    return jnp.sum(near, axis=1) >= 2


class MapConfig(NamedTuple):
    """Filter parameters shared by all gates (array leaves: vmappable for sweeps)."""

    Q: Array  # (4, 4) process noise per frame
    noise: NoiseModel | FittedNoise  # measurement noise (detection_noise)
    gate_threshold_m: Array  # association threshold (see module docstring)
    yaw_period_rad: Array  # pi: gates are symmetric
    innovation_gate_chi2: Array  # outlier gate on y^T S^-1 y (inf: off; see module docstring)
    crowd_radius_px: Array = 0.0  # crowded detections are not fused (0: off; module docstring)


def default_config(frame_rate_hz: float = 50.0,
                   innovation_gate_prob: float | None = None,
                   noise: NoiseModel | FittedNoise | None = None,
                   crowd_radius_px: float = 0.0) -> MapConfig:
    """Q: random walk of 0.05 m/sqrt(s) in position and 0.02 rad/sqrt(s) in yaw.

    ``innovation_gate_prob``: the outlier gate keeps a detection whose innovation is below
    the chi-square quantile at this probability (4 dof; 0.997 -> 16.01); None: no gate.
    ``noise``: the measurement noise; None: :func:`default_noise` (set for the oracle
    detector); a trained network's is fitted to its errors (:class:`FittedNoise`).
    ``crowd_radius_px``: :func:`crowded_detections` are not fused (0: off, the oracle's).
    """
    if innovation_gate_prob is None:  # strongly typed as chi2_quantile's: one run_map program for both
        chi2 = jnp.asarray(math.inf, jnp.result_type(float))
    elif not 0 < innovation_gate_prob < 1:
        raise ValueError(f"innovation gate probability must be in (0, 1), got {innovation_gate_prob}")
    else:
        chi2 = chi2_quantile(jnp.asarray(innovation_gate_prob), MEAS_DIM)
    per_s = jnp.array([0.05, 0.05, 0.05, 0.02]) ** 2
    return MapConfig(Q=jnp.diag(per_s / frame_rate_hz),
                     noise=default_noise() if noise is None else noise,
                     gate_threshold_m=jnp.asarray(2.25),
                     yaw_period_rad=jnp.asarray(math.pi),
                     innovation_gate_chi2=chi2,
                     crowd_radius_px=jnp.asarray(float(crowd_radius_px)))


class StepOutput(NamedTuple):
    """Per-frame output of :func:`map_step` (besides the new map)."""

    posterior: GaussState  # (G, 4), (G, 4, 4)
    det_world: Array  # (K, 4) back-projected detections
    det_valid: Array  # (K,)
    association: Association


def map_step(gates: GaussState, frame: FrameDetections, camera: fisheye.Camera,
             config: MapConfig, model: str = WORLD,
             mount: fisheye.Mount | None = None) -> tuple[GaussState, StepOutput]:
    """One frame for a map of G gates: predict all, associate, update the matched ones.

    ``gates``: ``mean (G, 4)``, ``cov (G, 4, 4)``. The association uses the back-projected
    positions in both models, after leaving out the detections crowded among the predicted
    gates (``config.crowd_radius_px``); the outlier gate and the update use the world measurement
    (model ``"world"``) or the raw network output (model ``"camera"``) of a detection.
    """
    prior = predict(gates, config.Q)
    det_world, det_valid = detections_to_world(frame, camera, mount)
    R_all = detection_noise(frame, camera, config.noise, model, mount)  # (K, 4, 4)
    z_all = det_world if model == WORLD else frame.raw
    h = _model_fn(model)
    h_args = (camera, frame.pose, mount) if model == CAMERA else ()
    hx = h(prior.mean, *h_args)  # (G, 4)
    H = None if model == WORLD else jacobian(h, prior.mean, h_args)
    # the outlier gate's statistic, each detection against its nearest gate's filter
    nearest, _ = nearest_gate(prior.mean[:, :3], det_world[:, :3])
    d2 = mahalanobis2(z_all, R_all, hx[nearest], projected_cov(prior.cov, H)[nearest],
                      config.yaw_period_rad)
    crowded = crowded_detections(frame, prior.mean, camera, config.crowd_radius_px, mount)
    assoc = associate(prior.mean[:, :3], det_world[:, :3], det_valid,
                      config.gate_threshold_m, d2, config.innovation_gate_chi2, crowded)
    z = z_all[assoc.det_of_gate]
    R = R_all[assoc.det_of_gate]
    post = _update_linearised(prior, z, R, hx, H, assoc.gate_mask, config.yaw_period_rad)
    return post, StepOutput(post, det_world, det_valid, assoc)


def run_map(init: GaussState, frames: FrameDetections, camera: fisheye.Camera,
            config: MapConfig, model: str = WORLD,
            mount: fisheye.Mount | None = None) -> StepOutput:
    """:func:`map_step` over T frames (``lax.scan``); ``frames`` leaves have a leading T.

    Returns the :class:`StepOutput` of every frame (leading T axis). ``vmap`` it over
    independent flights (``init`` and ``frames`` with a leading flight axis).
    """

    def step(gates, frame):
        return map_step(gates, frame, camera, config, model, mount)

    _, out = jax.lax.scan(step, init, frames)
    return out


def initial_map(coarse_map: Array, position_std_m: Array, yaw_std_rad: Array) -> GaussState:
    """Filters seeded from the coarse map ``(G, 4)`` with diagonal prior covariance."""
    coarse_map = jnp.asarray(coarse_map)
    std = jnp.concatenate([jnp.broadcast_to(jnp.asarray(position_std_m, coarse_map.dtype), (3,)),
                           jnp.asarray(yaw_std_rad, coarse_map.dtype)[None]])
    cov = jnp.broadcast_to(jnp.diag(std * std), coarse_map.shape[:-1] + (4, 4))
    return GaussState(coarse_map, cov)
