"""Rendered racing sequences, the paper's Eq. 1 / Eq. 2, and the network's input stacks.

Flights. :func:`racing_flight` flies a gate track with :func:`gatejax.flight.fly`'s path
(cubic Hermite segments through the gates along their normals) but re-timed as a racer
flies it: the speed is capped by the lateral acceleration the path's curvature asks for
(``v <= sqrt(a_lat / kappa)``) and by ``top_speed_mps``, and it changes by at most
``longitudinal_accel_mps2`` (forward and backward passes), so the drone brakes into the
turns and accelerates out of them. The attitude is the quadrotor's of ``fly``: yaw along
the velocity, pitch and roll tilting the thrust against the horizontal acceleration (up
to ``max_tilt_rad``), plus ``flight.BASE_PITCH_RAD`` nose down. :data:`TRACKS` holds three
figure-eights (``eight-train``, ``eight-eval``: different sizes, orientations and gate
heights, the paper's training / evaluation split of two eight-shaped tracks; ``eight-val``,
a third to choose a run's step on, neither trained on nor evaluated on) and an
``oval``; :data:`TRAIN` and :data:`EVAL` are the default sequences (30 Hz, as the dataset's
camera; 4-10 m/s, braking into the turns at 9 m/s^2 of lateral acceleration).

Poses. The body frame is :mod:`gatejax.fisheye`'s (x forward, y left, z up); the body's
orientation in the world is ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (body -> world), stored as
the unit quaternion ``(qx, qy, qz, qw)`` (Hamilton, ``qw >= 0``) of the TUM format
(:mod:`gatejax.data.tum`).

* Eq. 1, :func:`relative_translations`: ``p^c_i = R(q_{i-1})^T (p^w_i - p^w_{i-1})``, the
  translation from frame i-1 to frame i in the body frame of frame i-1;
* Eq. 2, :func:`integrate`: ``p^w_i = R(q_{i-1}) p^c_i + p^w_{i-1}`` with the world
  orientation (the paper's ``q^w``; the network predicts only the translation).

Inputs. :func:`preprocess`: each grey frame resized to ``S x S`` (``cv2.INTER_AREA``;
224 in the paper), then its Canny edges (``cv2.Canny`` on the resized frame, thresholds
250 / 300 by default, the paper's best). :func:`stacks`: 6 consecutive frames, oldest
first, on the channel axis; the target of the stack ending at frame i is ``p^c_i``.
:func:`extract_patches`: the four ``S/4 x S/4`` patches of an input (56 x 56 at 224),
centred on the centres of its four quadrants (the paper gives their size, not their
place), concatenated on the channel axis (top-left, top-right, bottom-left, bottom-right).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable, Iterable

import cv2
import jax.numpy as jnp
import numpy as np

from gatejax import flight as fl

STACK = 6  # frames per stack (the paper's)
CANNY_LOW, CANNY_HIGH = 250, 300  # the paper's best thresholds (its Table 1)
INPUT_SIZE = 224  # the paper's input, px
_PATH_STEP_M = 0.01  # spacing of the dense path the flight is re-timed along
_CURVATURE_WINDOW_M = 0.5  # the curvature is averaged over this much path (Hermite joints are not C2)


# ----------------------------------------------------------------------------- tracks


def figure_eight(half_length_m: float, half_width_m: float, heights_m, center_m=(0.0, 0.0),
                 rotation_rad: float = 0.0) -> np.ndarray:
    """``(6, 4)`` gates ``[x, y, z, yaw]`` on the lemniscate of Gerono
    ``(a sin t, 2 b sin t cos t)`` (``a = half_length_m``, ``b = half_width_m``), at
    ``t = k pi / 4`` for k = 1, 2, 3, 5, 6, 7 (none on the crossing), yaw along the curve;
    ``heights_m (6,)`` the gates' centre heights; the whole turned by ``rotation_rad`` about
    z and moved to ``center_m``."""
    t = np.array([1, 2, 3, 5, 6, 7]) * math.pi / 4
    x, y = half_length_m * np.sin(t), half_width_m * np.sin(2 * t)
    yaw = np.arctan2(2 * half_width_m * np.cos(2 * t), half_length_m * np.cos(t)) + rotation_rad
    c, s = math.cos(rotation_rad), math.sin(rotation_rad)
    return np.stack([center_m[0] + c * x - s * y, center_m[1] + s * x + c * y,
                     np.asarray(heights_m, np.float64), yaw], -1)


def oval(half_length_m: float, half_width_m: float, heights_m, center_m=(0.0, 0.0)) -> np.ndarray:
    """``(6, 4)`` gates on the ellipse ``(a cos t, b sin t)`` at ``t = k pi / 3``, flown
    counter-clockwise; ``heights_m (6,)``."""
    t = np.arange(6) * math.pi / 3
    x, y = half_length_m * np.cos(t), half_width_m * np.sin(t)
    yaw = np.arctan2(half_width_m * np.cos(t), -half_length_m * np.sin(t))
    return np.stack([center_m[0] + x, center_m[1] + y, np.asarray(heights_m, np.float64), yaw], -1)


TRACKS: dict[str, Callable[[], np.ndarray]] = {
    "eight-train": lambda: figure_eight(9.0, 3.5, [1.6, 2.2, 1.8, 1.5, 2.4, 1.9]),
    "eight-eval": lambda: figure_eight(7.5, 3.0, [2.0, 1.5, 2.3, 1.9, 1.6, 2.2], center_m=(1.0, -1.0),
                                       rotation_rad=0.5),
    "oval": lambda: oval(10.0, 5.0, [1.8, 2.3, 1.5, 2.0, 2.4, 1.6]),
    # a third figure-eight for choosing a run's step: neither a training nor the evaluation track
    "eight-val": lambda: figure_eight(8.2, 3.3, [1.7, 2.1, 2.4, 1.6, 2.0, 1.8], center_m=(-0.8, 0.6),
                                      rotation_rad=-0.6),
}


def track(name: str) -> np.ndarray:
    """The gates ``(G, 4)`` of a named track (:data:`TRACKS`)."""
    if name not in TRACKS:
        raise ValueError(f"unknown track {name!r}; known: {', '.join(sorted(TRACKS))}")
    return TRACKS[name]()


# ----------------------------------------------------------------------------- flights


def _speed_profile(s_m: np.ndarray, curvature_per_m: np.ndarray, top_speed_mps: float,
                   lateral_accel_mps2: float, longitudinal_accel_mps2: float) -> np.ndarray:
    """Speed (m/s) at each arc length: the curvature's and the top speed's caps, then a
    forward (accelerating) and a backward (braking) pass limited to the longitudinal
    acceleration."""
    v = np.minimum(top_speed_mps, np.sqrt(lateral_accel_mps2 / np.maximum(curvature_per_m, 1e-9)))
    ds = np.diff(s_m)
    for k in range(1, len(v)):
        v[k] = min(v[k], math.sqrt(v[k - 1] ** 2 + 2 * longitudinal_accel_mps2 * ds[k - 1]))
    for k in range(len(v) - 2, -1, -1):
        v[k] = min(v[k], math.sqrt(v[k + 1] ** 2 + 2 * longitudinal_accel_mps2 * ds[k]))
    return v


def attitude(position_m: np.ndarray, rate_hz: float, max_tilt_rad: float) -> np.ndarray:
    """``(T, 3)`` yaw, pitch, roll (rad) of a quadrotor flying ``position_m (T, 3)`` sampled
    at ``rate_hz``: :func:`gatejax.flight.fly`'s model with the tilt capped at ``max_tilt_rad``."""
    dt = 1.0 / rate_hz
    vel = np.gradient(position_m, dt, axis=0)
    acc = np.gradient(vel, dt, axis=0)
    yaw = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    fwd = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    left = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    g_eff = fl.G_MPS2 + acc[:, 2]
    pitch = np.clip(fl.BASE_PITCH_RAD + np.arctan2(np.sum(acc[:, :2] * fwd, -1), g_eff), -max_tilt_rad, max_tilt_rad)
    roll = np.clip(-np.arctan2(np.sum(acc[:, :2] * left, -1), g_eff), -max_tilt_rad, max_tilt_rad)
    return np.stack([yaw, pitch, roll], -1)


def racing_flight(gates: np.ndarray, laps: int, top_speed_mps: float = 10.0, lateral_accel_mps2: float = 9.0,
                  longitudinal_accel_mps2: float = 10.0, rate_hz: float = 30.0, max_tilt_rad: float = 1.0,
                  lead_in_m: float = 3.0) -> fl.Flight:
    """A :class:`gatejax.flight.Flight` of ``laps`` laps through ``gates (G, 4)`` at racing
    speed, sampled at ``rate_hz`` (module docstring)."""
    for name, value in (("top_speed_mps", top_speed_mps), ("lateral_accel_mps2", lateral_accel_mps2),
                        ("longitudinal_accel_mps2", longitudinal_accel_mps2), ("rate_hz", rate_hz),
                        ("max_tilt_rad", max_tilt_rad)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be positive, got {value}")
    # fly's constant-speed samples at 2 m/s and 2 / step Hz are the path at a fixed spacing
    path = fl.fly(gates, laps, speed_mps=2.0, rate_hz=2.0 / _PATH_STEP_M, lead_in_m=lead_in_m)
    p = path.position_m
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    d1 = np.gradient(p, s, axis=0)
    d2 = np.gradient(d1, s, axis=0)
    kappa = np.linalg.norm(np.cross(d1, d2), axis=1) / np.maximum(np.linalg.norm(d1, axis=1), 1e-9) ** 3
    window = max(1, int(round(_CURVATURE_WINDOW_M / _PATH_STEP_M)))
    kappa = np.convolve(np.pad(kappa, window // 2, mode="edge"), np.ones(window) / window, mode="valid")[:len(s)]
    v = _speed_profile(s, kappa, top_speed_mps, lateral_accel_mps2, longitudinal_accel_mps2)
    t_dense = np.concatenate([[0.0], np.cumsum(np.diff(s) / (0.5 * (v[1:] + v[:-1])))])
    time_s = np.arange(0.0, t_dense[-1], 1.0 / rate_hz)
    s_frame = np.interp(time_s, t_dense, s)
    position = np.stack([np.interp(s_frame, s, p[:, j]) for j in range(3)], -1)
    dense_of_frame = np.minimum(np.searchsorted(s, s_frame), len(s) - 1)
    pass_frame = np.minimum(np.searchsorted(time_s, t_dense[path.pass_frame]), len(time_s) - 1)
    return fl.Flight(time_s=time_s, position_m=position, ypr_rad=attitude(position, rate_hz, max_tilt_rad),
                     gates_true=path.gates_true[dense_of_frame], pass_frame=pass_frame, pass_gate=path.pass_gate,
                     pass_lap=path.pass_lap, rate_hz=float(rate_hz))


# ----------------------------------------------------------------------------- rotations


def rotation_matrix(ypr_rad: np.ndarray) -> np.ndarray:
    """Body -> world ``Rz(yaw) Ry(pitch) Rx(roll)`` of ``ypr_rad (..., 3)``: ``(..., 3, 3)``
    (:func:`gatejax.fisheye.rotation_matrix` in float64 numpy)."""
    ypr = np.asarray(ypr_rad, np.float64)
    cy, sy = np.cos(ypr[..., 0]), np.sin(ypr[..., 0])
    cp, sp = np.cos(ypr[..., 1]), np.sin(ypr[..., 1])
    cr, sr = np.cos(ypr[..., 2]), np.sin(ypr[..., 2])
    rows = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr]]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def quaternion_of_rotation(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` as ``(qx, qy, qz, qw)`` with ``qw >= 0`` of rotation
    matrices ``(..., 3, 3)`` (Shepperd's method: the largest of the four squares first)."""
    R = np.asarray(rotation, np.float64)
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    squares = np.stack([1 + 2 * R[..., 0, 0] - trace, 1 + 2 * R[..., 1, 1] - trace,
                        1 + 2 * R[..., 2, 2] - trace, 1 + trace], -1)  # 4 x^2, 4 y^2, 4 z^2, 4 w^2
    which = np.argmax(squares, -1)
    big = np.sqrt(np.maximum(np.take_along_axis(squares, which[..., None], -1)[..., 0], 1e-300))
    # the other components from the off-diagonal sums and differences, divided by 4 * the largest
    xy, xz, yz = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    wx, wy, wz = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    cand = np.stack([np.stack([big * big, xy, xz, wx], -1), np.stack([xy, big * big, yz, wy], -1),
                     np.stack([xz, yz, big * big, wz], -1), np.stack([wx, wy, wz, big * big], -1)], -2)
    q = np.take_along_axis(cand, which[..., None, None], -2)[..., 0, :] / big[..., None]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0, -q, q)


def rotation_of_quaternion(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)`` ``(qx, qy, qz, qw)``
    (normalised first)."""
    q = np.asarray(quat_xyzw, np.float64)
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    rows = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    return np.stack([np.stack(r, -1) for r in rows], -2)


# ----------------------------------------------------------------------------- Eq. 1 and Eq. 2


def relative_translations(position_m: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Eq. 1: ``p^c_i = R(q_{i-1})^T (p^w_i - p^w_{i-1})`` for i = 1..T-1: ``(T-1, 3)`` (m)
    from world positions ``(T, 3)`` and body -> world rotations ``(T, 3, 3)``."""
    position_m = np.asarray(position_m, np.float64)
    return np.einsum("tji,tj->ti", np.asarray(rotation, np.float64)[:-1], np.diff(position_m, axis=0))


def integrate(start_m: np.ndarray, rotation: np.ndarray, relative_m: np.ndarray) -> np.ndarray:
    """Eq. 2: ``p^w_i = R(q_{i-1}) p^c_i + p^w_{i-1}`` from ``p^w_0 = start_m (3,)``.

    Args:
      rotation: ``(N, 3, 3)`` body -> world orientations of frames 0..N-1 (the start of each step).
      relative_m: ``(N, 3)`` relative translations ``p^c_1 .. p^c_N``.
    Returns:
      ``(N + 1, 3)`` world positions of frames 0..N.
    """
    steps = np.einsum("tij,tj->ti", np.asarray(rotation, np.float64), np.asarray(relative_m, np.float64))
    return np.asarray(start_m, np.float64) + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, 0)])


# ----------------------------------------------------------------------------- input stacks


def to_grey(rgb: np.ndarray) -> np.ndarray:
    """``(H, W)`` uint8 luma of an RGB uint8 frame ``(H, W, 3)`` (``cv2.COLOR_RGB2GRAY``)."""
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def resize(grey: np.ndarray, size: int) -> np.ndarray:
    """A grey frame resized to ``size x size`` (``cv2.INTER_AREA``)."""
    return cv2.resize(grey, (size, size), interpolation=cv2.INTER_AREA)


def canny(grey: np.ndarray, low: float = CANNY_LOW, high: float = CANNY_HIGH) -> np.ndarray:
    """Canny edges (0 / 255 uint8) of a grey frame, hysteresis thresholds ``low`` / ``high``."""
    return cv2.Canny(grey, low, high)


def preprocess(grey_frames: Iterable[np.ndarray], size: int = INPUT_SIZE, canny_low: float = CANNY_LOW,
               canny_high: float = CANNY_HIGH) -> tuple[np.ndarray, np.ndarray]:
    """``(grey, edges)``, each ``(T, size, size)`` uint8: every frame resized, then its Canny edges."""
    check_thresholds(canny_low, canny_high)
    small = [resize(np.asarray(f), size) for f in grey_frames]
    edges = [canny(f, canny_low, canny_high) for f in small]
    return np.stack(small), np.stack(edges)


def check_thresholds(low: float, high: float) -> None:
    """ValueError unless ``0 <= low <= high`` (Canny's hysteresis thresholds)."""
    if not (math.isfinite(low) and math.isfinite(high) and 0 <= low <= high):
        raise ValueError(f"Canny thresholds must satisfy 0 <= low <= high, got {low} / {high}")


def stack_indices(last: np.ndarray, depth: int = STACK) -> np.ndarray:
    """``(N, depth)`` frame indices of the stacks ending at frames ``last (N,)``, oldest first."""
    return np.asarray(last, np.int64)[:, None] + np.arange(1 - depth, 1)


def stacks(frames: np.ndarray, last: np.ndarray, depth: int = STACK) -> np.ndarray:
    """``(N, S, S, depth)``: the stacks of ``frames (T, S, S)`` ending at frames ``last (N,)``."""
    idx = stack_indices(last, depth)
    if idx.size and (idx.min() < 0 or idx.max() >= len(frames)):
        raise IndexError(f"a stack of {depth} frames needs frames {idx.min()}..{idx.max()}; there are {len(frames)}")
    return np.moveaxis(np.asarray(frames)[idx], 1, -1)


def patch_boxes(size: int) -> list[tuple[int, int]]:
    """Top-left ``(row, col)`` of the four ``size // 4`` patches of a ``size x size`` input
    (centred on its quadrants' centres), in :func:`extract_patches`' order."""
    check_input_size(size)
    lo, hi = size // 8, size // 2 + size // 8
    return [(lo, lo), (lo, hi), (hi, lo), (hi, hi)]


def check_input_size(size: int) -> None:
    """ValueError unless ``size`` is a positive multiple of 32 px (the patches are ``size / 4``
    and the network halves them three times)."""
    if int(size) != size or size < 32 or size % 32:
        raise ValueError(f"the input size must be a positive multiple of 32 px (the patches are size / 4 and "
                         f"the network halves them three times), got {size}")


def extract_patches(x, size: int | None = None):
    """``(B, S, S, C) -> (B, S/4, S/4, 4 C)``: the four patches (module docstring),
    concatenated on channels; ``jax.numpy`` (works under ``jit``)."""
    size = x.shape[1] if size is None else size
    if x.shape[1] != size or x.shape[2] != size:
        raise ValueError(f"expected a square {size} x {size} input, got {x.shape}")
    p = size // 4
    return jnp.concatenate([x[:, r:r + p, c:c + p] for r, c in patch_boxes(size)], axis=-1)


# ----------------------------------------------------------------------------- sequences


@dataclass
class Sequence:
    """Frames with the body pose of each: ``T`` frames at ``time_s``."""

    time_s: np.ndarray  # (T,)
    position_m: np.ndarray  # (T, 3) body position in the world
    quat_xyzw: np.ndarray  # (T, 4) body -> world orientation (qx, qy, qz, qw)
    frames: np.ndarray | None = None  # (T, H, W) uint8 grey

    @property
    def rotation(self) -> np.ndarray:
        """``(T, 3, 3)`` body -> world rotations."""
        return rotation_of_quaternion(self.quat_xyzw)

    def relative_translations(self) -> np.ndarray:
        """Eq. 1 targets ``(T-1, 3)``: row ``i - 1`` is ``p^c_i``."""
        return relative_translations(self.position_m, self.rotation)

    def describe(self) -> str:
        """``"T frames at R Hz, L m at a-b m/s"`` (the speed between consecutive frames)."""
        step_m = np.linalg.norm(np.diff(self.position_m, axis=0), axis=1)
        speed = step_m / np.diff(self.time_s)
        rate = (len(self.time_s) - 1) / (self.time_s[-1] - self.time_s[0])
        return (f"{len(self.time_s)} frames at {rate:.0f} Hz, {step_m.sum():.0f} m at {speed.min():.1f}-"
                f"{speed.max():.1f} m/s")


@dataclass(frozen=True)
class SequenceSpec:
    """Everything a rendered sequence depends on (written beside it as ``sequence.json``)."""

    track: str = "eight-train"
    laps: int = 3
    top_speed_mps: float = 10.0
    lateral_accel_mps2: float = 9.0
    longitudinal_accel_mps2: float = 10.0
    rate_hz: float = 30.0
    camera_size: tuple[int, int] = (320, 240)  # (W, H) of the rendered frames
    supersample: int = 1
    seed: int = 0  # the hall's textures, lighting and camera noise

    def __post_init__(self):
        object.__setattr__(self, "camera_size", tuple(int(v) for v in self.camera_size))
        track(self.track)
        if int(self.laps) < 1:
            raise ValueError(f"laps must be >= 1, got {self.laps}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["camera_size"] = list(self.camera_size)
        return d

    def flight(self) -> fl.Flight:
        return racing_flight(track(self.track), int(self.laps), self.top_speed_mps, self.lateral_accel_mps2,
                             self.longitudinal_accel_mps2, self.rate_hz)


TRAIN = SequenceSpec("eight-train", laps=5)  # 1,118 frames (the paper's training track: 1,007)
EVAL = SequenceSpec("eight-eval", laps=4)  # 821 frames (the paper's evaluation track: 828)


def no_progress(iterable, **_):
    return iterable


def render(spec: SequenceSpec, progress: Callable = no_progress) -> tuple[Sequence, np.ndarray, fl.Flight]:
    """``(sequence with grey frames, RGB frames (T, H, W, 3), flight)`` of ``spec``."""
    flight = spec.flight()
    seq, rgb = render_flight(flight, spec.camera_size, spec.seed, spec.supersample, progress)
    return seq, rgb, flight


def render_flight(flight: fl.Flight, camera_size: tuple[int, int] = (320, 240), seed: int = 0, supersample: int = 1,
                  progress: Callable = no_progress) -> tuple[Sequence, np.ndarray]:
    """``(sequence with grey frames, RGB frames (T, H, W, 3))`` of ``flight`` through the
    authors' fisheye at ``camera_size`` (:func:`gatejax.corners.flight.render_flight`)."""
    from gatejax import fisheye
    from gatejax.corners import flight as corner_flight

    rgb = corner_flight.render_flight(flight, fisheye.authors_camera(tuple(camera_size)), seed=seed,
                                      supersample=supersample, progress=progress)
    seq = Sequence(flight.time_s, flight.position_m, quaternion_of_rotation(rotation_matrix(flight.ypr_rad)),
                   np.stack([to_grey(f) for f in rgb]))
    return seq, rgb
