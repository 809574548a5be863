"""Gate mapping on a simulated flight: detections -> decode -> back-project -> associate -> EKF.

The flight and the track are in :mod:`gatejax.mapping.flight`; the filter in :mod:`gatejax.mapping.ekf`.

* :class:`Detector` -- frames of a flight -> ``ekf.FrameDetections``: either
  :func:`oracle_detector` (the "network" that knows the truth: labels plus Table-I-like
  noise, encoded into the output grid with ``gatejax.detectors.gatenet.encoding.encode``) or
  :func:`network_detector` (every frame rendered by ``gatejax.data.synthetic.ViewRenderer``
  and run through a trained GateNet or Table I baseline, its input filter applied;
  :func:`model_detector` the same for a detector of any family, ``gatejax.detectors``). All
  decode with ``gatejax.detectors.gatenet.encoding.decode``, so they take the same path into
  the filter.
* :func:`run_flights` -- detect and filter F flights as one batched (``vmap``) EKF run.
* :func:`map_errors`, :func:`next_gate_errors`, :func:`flight_summary` -- how good the map is,
  above all the error of the next gate when the previous one is passed (paper: < 0.25 m).
* :func:`moved_gate_trials`, :func:`score_moved_gate` -- the Table II study: a gate moved
  between laps, judged shortly before the drone reaches it.

No printing and no files; progress bars are the caller's (``progress`` wraps a loop).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gatejax.detectors.gatenet import encoding
from gatejax.geometry import fisheye
from gatejax.mapping import ekf
from gatejax.mapping import flight as fl

POSITION_CHANGES_M = (0.5, 1.0, 1.5, 2.0)  # Table II rows
ORIENTATION_CHANGES_DEG = (0, 15, 30, 45, 60)  # Table II columns


def _no_progress(iterable: Iterable, **_) -> Iterable:
    return iterable


# ------------------------------------------------------------------------- detectors


@dataclass(frozen=True)
class OracleNoise:
    """Noise of the oracle detector at ``sigma = 1``, in the network's output units.

    Roughly Table I's GateNet errors (E_c ~ 0.02 cells ~ 1 px, E_d ~ 0.05 m, E_theta
    ~ 0.03 rad), the distance error growing with the distance.

    Outliers (gross errors, not scaled by ``sigma``): with probability ``outlier_prob`` a
    detected gate's output is replaced by its true centre shifted by up to
    ``outlier_center_px`` (uniform in each axis), its true distance times a factor uniform
    in ``1 +- outlier_distance_frac`` and a yaw uniform in ``(-pi/2, pi/2]``: a detection
    near the gate, mostly within the association threshold (2.25 m), but wrong.
    """

    center_px: float = 1.0
    distance_frac: float = 0.02  # std of the distance = frac * distance
    yaw_rad: float = 0.03
    miss_prob: float = 0.05  # a visible gate is not detected in a frame
    max_view_angle_rad: float = math.radians(75.0)  # beyond: the gate is seen edge-on
    max_distance_m: float = 12.0
    min_distance_m: float = 0.5
    border_frac: float = 0.1  # centres this far outside the image still count
    outlier_prob: float = 0.0  # a detection is a gross error (below)
    outlier_center_px: float = 20.0
    outlier_distance_frac: float = 0.5


def gate_labels(gates: jnp.ndarray, pose: fisheye.Pose, camera: fisheye.Camera):
    """Ground truth of one frame: ``center_px (G, 2)``, ``distance_m``, ``yaw_rel``, view angle.

    ``yaw_rel`` follows ``gatejax.data.synthetic``: gate yaw minus drone yaw, wrapped to
    ``(-pi/2, pi/2]``; the view angle is between the gate's normal and the line of sight.
    """
    p_cam = fisheye.world_to_camera(gates[:, :3], pose, fisheye.Mount())
    center = fisheye.project(camera, p_cam)
    valid = fisheye.project_valid(camera, p_cam)
    distance = jnp.linalg.norm(p_cam, axis=-1)
    yaw_rel = -((-(gates[:, 3] - pose.yaw_rad) + math.pi / 2) % math.pi - math.pi / 2)
    sight = gates[:, :3] - jnp.asarray(pose.position_m)
    normal = jnp.stack([jnp.cos(gates[:, 3]), jnp.sin(gates[:, 3]), jnp.zeros_like(gates[:, 3])], -1)
    cos_view = jnp.abs(jnp.sum(sight * normal, -1)) / jnp.maximum(jnp.linalg.norm(sight, axis=-1), 1e-6)
    return center, distance, yaw_rel, jnp.arccos(jnp.clip(cos_view, 0, 1)), valid


def make_oracle(camera: fisheye.Camera, grid: tuple[int, int], sigma: float,
                noise: OracleNoise = OracleNoise()):
    """A jitted ``oracle(key, gates_true (T, G, 4), poses) -> (T, R, C, 5)`` output grids.

    Truth plus noise, encoded like the network's targets (nearest gate wins a shared cell,
    out-of-image centres go to the border cell), so it decodes like a network output.
    Oracles of the same grid and noise share one compiled program (camera and sigma are
    traced).
    """
    return functools.partial(_oracle, camera=camera, sigma=jnp.float32(sigma), noise=noise, grid=tuple(grid))


@functools.partial(jax.jit, static_argnames=("noise", "grid"))
def _oracle(key, gates_true, poses, *, camera: fisheye.Camera, sigma, noise: OracleNoise, grid: tuple[int, int]):
    width, height = camera.size

    def one(k, gates, pose):
        center, distance, yaw_rel, view, valid = gate_labels(gates, pose, camera)
        k1, k2, k3, k4 = jax.random.split(k, 4)
        bw, bh = noise.border_frac * width, noise.border_frac * height
        visible = (valid & (center[:, 0] > -bw) & (center[:, 0] < width - 1 + bw)
                   & (center[:, 1] > -bh) & (center[:, 1] < height - 1 + bh)
                   & (distance > noise.min_distance_m) & (distance < noise.max_distance_m)
                   & (view < noise.max_view_angle_rad))
        detected = visible & (jax.random.uniform(k1, distance.shape) >= noise.miss_prob)
        center_true, distance_true = center, distance
        center = center + sigma * noise.center_px * jax.random.normal(k2, center.shape)
        distance = distance * (1 + sigma * noise.distance_frac * jax.random.normal(k3, distance.shape))
        yaw_rel = yaw_rel + sigma * noise.yaw_rad * jax.random.normal(k4, yaw_rel.shape)
        # outliers from a key of their own: the clean draws stay those of outlier_prob = 0
        o1, o2, o3, o4 = jax.random.split(jax.random.fold_in(k, 1), 4)
        outlier = jax.random.uniform(o1, distance.shape) < noise.outlier_prob
        shift = noise.outlier_center_px * jax.random.uniform(o2, center.shape, minval=-1, maxval=1)
        factor = 1 + noise.outlier_distance_frac * jax.random.uniform(o3, distance.shape, minval=-1,
                                                                      maxval=1)
        center = jnp.where(outlier[:, None], center_true + shift, center)
        distance = jnp.where(outlier, distance_true * factor, distance)
        yaw_rel = jnp.where(outlier, jax.random.uniform(o4, yaw_rel.shape, minval=-math.pi / 2,
                                                        maxval=math.pi / 2), yaw_rel)
        return encoding.encode(center, distance, yaw_rel, detected, grid, camera.size)

    keys = jax.random.split(key, gates_true.shape[0])
    return jax.vmap(one)(keys, jnp.asarray(gates_true, jnp.float32), poses)


def make_decoder(threshold: float, camera: fisheye.Camera):
    """A jitted ``decode(pred (T, R, C, 5), poses) -> ekf.FrameDetections`` (T leading);
    decoders of one image size share a compiled program (the threshold is traced)."""
    return functools.partial(_decode, threshold=jnp.float32(threshold), size=tuple(camera.size))


@functools.partial(jax.jit, static_argnames=("size",))
def _decode(pred, poses, *, threshold, size: tuple[int, int]):
    dets = jax.vmap(lambda p: encoding.decode(p, threshold, size))(pred)
    return jax.vmap(ekf.from_decoded)(dets, poses)


@functools.partial(jax.jit, static_argnames=("program",))
def _apply_eval_uint8(variables, images, *, program):
    """The program's network on uint8 RGB ``images``: /255, its input filter, eval mode (as the
    eval step and ``gatejax.detectors.load``'s detector run it: ``network_input``, ``apply_eval``)."""
    from gatejax.detectors.gatenet import train as T

    return T.apply_eval(variables, T.network_input(images.astype(jnp.float32) / 255.0, program.input_filter),
                        program)


@dataclass(frozen=True)
class Detector:
    """``detector(key, gates_true (T, G, 4), poses (T leading)) -> ekf.FrameDetections``.

    ``camera``: the camera the detections are made and back-projected with; ``grid`` and
    ``threshold``: the network output grid and the decode confidence threshold;
    ``predict(key, gates_true, poses) -> (T, R, C, 5)`` output grids; ``noise``: the
    measurement noise the filter uses with these detections (``ekf.FittedNoise`` fitted
    to a network's errors, ``gatejax.mapping.detector_noise``), None for ``ekf.default_noise``
    (the oracle's); ``crowd_radius_px``: the filter does not fuse a detection with two or
    more predicted gates within this many pixels (``gatejax.mapping.ekf.crowded_detections``,
    fitted to a network by ``gatejax.mapping.detector_noise.fit_crowding``); 0: off.
    """

    camera: fisheye.Camera
    grid: tuple[int, int]
    threshold: float
    predict: Callable[..., Any]
    decode: Callable[..., Any]
    noise: Any = None
    crowd_radius_px: float = 0.0

    def __call__(self, key, gates_true, poses) -> ekf.FrameDetections:
        return self.decode(self.predict(key, gates_true, poses), poses)


def oracle_detector(camera: fisheye.Camera, sigma: float, grid: tuple[int, int] = (3, 4),
                    threshold: float = 0.5, noise: OracleNoise = OracleNoise()) -> Detector:
    """The ground truth plus ``sigma`` times :class:`OracleNoise`, as network output grids."""
    if not sigma >= 0:
        raise ValueError(f"oracle noise sigma must be >= 0, got {sigma}")
    return Detector(camera, tuple(grid), float(threshold), make_oracle(camera, grid, sigma, noise),
                    make_decoder(threshold, camera))


def _rendered(camera: fisheye.Camera, apply: Callable[[np.ndarray], np.ndarray], progress, batch: int):
    """``predict(key, gates_true, poses) -> (T, R, C, 5)``: every frame of a flight rendered
    through ``camera`` (``gatejax.data.synthetic.ViewRenderer``; the render seed is the key's
    last word) and ``apply``-d to uint8 batches of up to ``batch`` frames."""
    from gatejax.data.synthetic import ViewRenderer

    renderer = ViewRenderer(camera)

    def predict(key, gates_true, poses):
        seed = int(key[-1])
        pos = np.asarray(poses.position_m)
        ypr = np.stack([np.asarray(poses.yaw_rad), np.asarray(poses.pitch_rad), np.asarray(poses.roll_rad)], -1)
        gates_true = np.asarray(gates_true)
        preds, frames = [], []
        for t in progress(range(len(pos))):
            frames.append(renderer.render(pos[t], ypr[t], [(g[:3], g[3]) for g in gates_true[t]],
                                          seed=seed, frame=t))
            if len(frames) == batch or t == len(pos) - 1:
                preds.append(apply(np.stack(frames)))
                frames = []
        return jnp.asarray(np.concatenate(preds))

    return predict


def network_detector(variables, config, camera: fisheye.Camera, threshold: float | None = None,
                     progress: Callable[..., Iterable] = _no_progress, batch: int = 128,
                     noise: Any = None, crowd_radius_px: float = 0.0) -> Detector:
    """A trained GateNet or Table I baseline on rendered frames (``gatejax.data.synthetic.ViewRenderer``).

    Args:
      variables, config: the network (``gatejax.detectors.gatenet.inference.load``, or a
        ``gatejax.detectors.Detector``'s ``variables`` and ``config``); its family
        (``config.arch``), grid, input size and input filter (``config.input_filter``: the
        rendered RGB frames are filtered after /255, as in training).
      camera: the camera the network was trained for, at ``config.image_size``; the frames
        are rendered through it and the detections back-projected with it.
      threshold: decode threshold (default: the config's).
      progress: wraps the per-frame loop, e.g. ``functools.partial(tqdm, desc=...)``.
      batch: frames per network call.
      noise: the filter's measurement noise for this network (``ekf.FittedNoise``, from
        ``gatejax.mapping.detector_noise.load``); None: ``ekf.default_noise``, the oracle's.
      crowd_radius_px: see :class:`Detector` (``gatejax.mapping.detector_noise.crowd_radius_px``).

    The render seed of a flight is the last word of its key: the room is the same along a
    flight, the sensor noise changes per frame. ~25 ms per 160x120 frame on one CPU core.
    """
    grid = tuple(config.grid)
    if tuple(camera.size) != tuple(config.image_size):
        raise ValueError(f"camera size {camera.size} is not the network input {tuple(config.image_size)}")
    threshold = float(config.threshold if threshold is None else threshold)
    apply = functools.partial(_apply_eval_uint8, program=config.program)
    predict = _rendered(camera, lambda frames: np.asarray(apply(variables, jnp.asarray(frames))), progress, batch)
    return Detector(camera, grid, threshold, predict, make_decoder(threshold, camera), noise,
                    float(crowd_radius_px))


def model_detector(det, threshold: float | None = None, progress: Callable[..., Iterable] = _no_progress,
                   batch: int = 64, noise: Any = None, crowd_radius_px: float = 0.0) -> Detector:
    """Any trained detector (``gatejax.detectors.Detector``, of any family) on rendered frames,
    as :func:`network_detector` runs GateNet: the frames rendered through the detector's camera,
    its grid (``Detector.predict``) decoded at ``threshold`` (default: the detector's)."""
    camera = det.camera
    threshold = float(det.threshold if threshold is None else threshold)
    predict = _rendered(camera, lambda frames: det.predict(frames, threshold), progress, batch)
    return Detector(camera, tuple(det.grid), threshold, predict, make_decoder(threshold, camera), noise,
                    float(crowd_radius_px))


# ------------------------------------------------------------------------ filtering


# one program per shapes and model, shared by every call (a jit made per call compiled it each time)
_run_maps = jax.jit(jax.vmap(ekf.run_map, in_axes=(0, 0, None, None, None)), static_argnums=4)


def run_flights(flights: list[fl.Flight], coarse_maps: list[np.ndarray], detector: Detector, *,
                rate_hz: float, model: str = ekf.WORLD, position_std_m: float = 0.4,
                yaw_std_rad: float = 0.15, seed: int = 0, innovation_gate_prob: float | None = None,
                progress: Callable[..., Iterable] = _no_progress) -> tuple[ekf.StepOutput, np.ndarray]:
    """Detect and filter F flights in one batched EKF run (``vmap`` over flights).

    Flights are padded to the longest (:func:`gatejax.mapping.flight.pad_flights`); padded frames
    have no detections. The filters start from ``coarse_maps`` (F of ``(G, 4)``) with prior
    std ``position_std_m`` / ``yaw_std_rad``; ``ekf.default_config(rate_hz,
    innovation_gate_prob, detector.noise, detector.crowd_radius_px)`` otherwise (None: no
    outlier gate; the detector's measurement noise and crowding radius).

    Returns:
      the EKF's ``StepOutput`` as numpy with leading ``(F, T)`` axes, and the true gates
      ``(F, T, G, 4)``.
    """
    pos, ypr, gates, valid = fl.pad_flights(flights)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(flights))
    frames = []
    for i in progress(range(len(flights))):
        poses = fisheye.Pose(*(jnp.asarray(a, jnp.float32) for a in
                               (pos[i], ypr[i, :, 0], ypr[i, :, 1], ypr[i, :, 2])))
        fr = detector(keys[i], gates[i], poses)
        frames.append(fr._replace(mask=fr.mask & jnp.asarray(valid[i])[:, None]))
    frames = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *frames)
    init = ekf.initial_map(jnp.asarray(np.stack(coarse_maps), jnp.float32), position_std_m, yaw_std_rad)
    config = ekf.default_config(rate_hz, innovation_gate_prob, detector.noise, detector.crowd_radius_px)
    out = _run_maps(init, frames, detector.camera, config, model)
    return jax.tree_util.tree_map(np.asarray, out), gates


# ---------------------------------------------------------------------- evaluation


def wrap_half_pi(a):
    """Wrap to (-pi/2, pi/2] (gates are symmetric: yaw is defined modulo pi)."""
    return -((-np.asarray(a) + math.pi / 2) % math.pi - math.pi / 2)


def map_errors(means: np.ndarray, gates_true: np.ndarray):
    """Position error (m) ``(T, G)`` and yaw error (rad, modulo pi) ``(T, G)``."""
    pos = np.linalg.norm(means[..., :3] - gates_true[..., :3], axis=-1)
    yaw = np.abs(wrap_half_pi(means[..., 3] - gates_true[..., 3]))
    return pos, yaw


def next_gate_errors(flight: fl.Flight, mean: np.ndarray, gates_true: np.ndarray) -> list[dict]:
    """At each pass of a gate, the error of the next gate (the paper: < 0.25 m)."""
    pos, yaw = map_errors(mean, gates_true)
    rows = []
    num = gates_true.shape[1]
    for p in range(len(flight.pass_frame) - 1):
        t, k = int(flight.pass_frame[p]), int(flight.pass_gate[p])
        nxt = (k + 1) % num
        rows.append({"lap": int(flight.pass_lap[p]), "passed_gate": k, "next_gate": nxt,
                     "time_s": float(flight.time_s[t]), "position_error_m": float(pos[t, nxt]),
                     "yaw_error_deg": float(np.degrees(yaw[t, nxt]))})
    return rows


def flight_summary(flight: fl.Flight, gates: np.ndarray, cmap: np.ndarray, out: ekf.StepOutput,
                   gates_true: np.ndarray) -> dict:
    """What one filtered flight (``out`` and ``gates_true`` without the flight axis) achieved:
    ``summary`` (counts: detections = fused + unmatched + rejected by the outlier gate +
    crowded (``gatejax.mapping.ekf.crowded_detections``), rejected also per gate; next-gate error at each pass, final map error), the per-pass
    ``next_gate_at_pass`` rows and the map error every 10 frames."""
    mean = out.posterior.mean
    pos, yaw = map_errors(mean, gates_true)
    rows = next_gate_errors(flight, mean, gates_true)
    errs = np.array([r["position_error_m"] for r in rows])
    by_lap: dict[int, list[float]] = {}
    for r in rows:
        by_lap.setdefault(r["lap"], []).append(r["position_error_m"])
    summary = {
        "frames": len(flight.time_s),
        "seconds_simulated": float(flight.time_s[-1]),
        "detections": int(out.det_valid.sum()),
        "fused": int(out.association.gate_mask.sum()),
        "unmatched": int(out.association.n_unmatched.sum()),
        "rejected": int(out.association.n_rejected.sum()),
        "rejected_by_gate": [int(v) for v in out.association.rejected_of_gate.sum(axis=0)],
        "crowded": int(out.association.n_crowded.sum()),
        "next_gate_error_at_pass_m": {"mean": float(errs.mean()), "max": float(errs.max()),
                                      "fraction_below_0.25m": float(np.mean(errs < 0.25))},
        "next_gate_error_at_pass_max_by_lap_m": {str(k): float(max(v)) for k, v in by_lap.items()},
        "final_map_error_m": [float(v) for v in pos[-1]],
        "final_yaw_error_deg": [float(np.degrees(v)) for v in yaw[-1]],
        "coarse_map_error_m": [float(v) for v in np.linalg.norm(cmap[:, :3] - gates[:, :3], axis=1)],
    }
    return {"summary": summary, "next_gate_at_pass": rows,
            "map_error_every_10_frames": {
                "time_s": flight.time_s[::10].round(3).tolist(),
                "position_error_m": pos[::10].round(4).tolist(),
                "yaw_error_deg": np.degrees(yaw[::10]).round(3).tolist()}}


# ------------------------------------------------------------------------- Table II


class MovedGateTrial(NamedTuple):
    """One Table II trial: a 2-lap ``flight`` in which ``gate`` moved by ``position_change_m``
    and ``orientation_change_deg`` at the lap boundary, and the filters' ``coarse_map``."""

    flight: fl.Flight
    coarse_map: np.ndarray
    gate: int
    position_change_m: float
    orientation_change_deg: float


def cell_name(position_change_m: float, orientation_change_deg: float) -> str:
    return f"{position_change_m:g}m_{orientation_change_deg:g}deg"


def moved_gate_trials(gates: np.ndarray, rng: np.random.Generator, trials: int, *, speed_mps: float,
                      rate_hz: float, position_std_m: float, yaw_std_rad: float) -> list[MovedGateTrial]:
    """``trials`` trials per Table II cell (:data:`POSITION_CHANGES_M` x
    :data:`ORIENTATION_CHANGES_DEG`).

    At the moment the drone passes gate 0 after lap 1, one gate drawn from 1..G-1 moves by
    the cell's distance in a random horizontal direction and turns by the cell's angle
    (random sign); lap 2 flies through the moved gate (the planner is assumed to know it).
    """
    out = []
    for dp in POSITION_CHANGES_M:
        for dtheta in ORIENTATION_CHANGES_DEG:
            for _ in range(trials):
                k = int(rng.integers(1, gates.shape[0]))
                phi = rng.uniform(0, 2 * math.pi)
                sign = rng.choice([-1.0, 1.0])
                new = gates[k].copy()
                new[:2] += dp * np.array([math.cos(phi), math.sin(phi)])
                new[3] += sign * math.radians(dtheta)
                flight = fl.fly(gates, 2, speed_mps, rate_hz, moved=(k, new))
                out.append(MovedGateTrial(flight, fl.coarse_map(rng, gates, position_std_m, yaw_std_rad),
                                          k, dp, dtheta))
    return out


def score_moved_gate(trials: list[MovedGateTrial], out: ekf.StepOutput, gates_true: np.ndarray, *,
                     check_frames_before: int, rate_hz: float, tol_m: float, tol_deg: float) -> dict:
    """Table II cells: ``{cell_name: {position_change_m, orientation_change_deg, trials,
    success_rate}}`` from the batched run of ``trials`` (``out``, ``gates_true`` with the
    trial axis first).

    A trial succeeds when, ``check_frames_before`` frames before the drone passes the moved
    gate, its estimate is within ``tol_m`` and ``tol_deg`` (modulo 180 deg) of the gate.
    """
    results = {cell_name(dp, dt): {"position_change_m": dp, "orientation_change_deg": dt, "trials": []}
               for dp in POSITION_CHANGES_M for dt in ORIENTATION_CHANGES_DEG}
    for i, trial in enumerate(trials):
        f, k = trial.flight, trial.gate
        p_move = gates_true.shape[-2]  # waypoint index of the pass of gate 0 that ends lap 0
        p = next(j for j in range(p_move + 1, len(f.pass_gate)) if f.pass_gate[j] == k)
        t_check = int(f.pass_frame[p]) - check_frames_before
        t_move = int(f.pass_frame[p_move])
        pos, yaw = map_errors(out.posterior.mean[i], gates_true[i])
        fused = int(out.association.gate_mask[i, t_move:t_check, k].sum())
        rejected = int(out.association.rejected_of_gate[i, t_move:t_check, k].sum())
        ok = bool(pos[t_check, k] <= tol_m and np.degrees(yaw[t_check, k]) <= tol_deg)
        results[cell_name(trial.position_change_m, trial.orientation_change_deg)]["trials"].append({
            "gate": k, "success": ok, "position_error_m": float(pos[t_check, k]),
            "yaw_error_deg": float(np.degrees(yaw[t_check, k])), "fused_after_move": fused,
            "rejected_after_move": rejected,
            "seconds_move_to_check": (t_check - t_move) / rate_hz})
    for r in results.values():
        r["success_rate"] = float(np.mean([t["success"] for t in r["trials"]]))
    return results
