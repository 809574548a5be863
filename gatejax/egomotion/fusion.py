"""The network's relative motion as the process model of the PnP localisation (beyond the paper).

:func:`gatejax.mapping.localise.fuse` filters PnP's poses with a constant-velocity model:
where no gate is in view (the U-turns, one gate at a time) it coasts on the last velocity.
:func:`fuse_motion` is the same Kalman filter on the position with the network's Eq. 1
translation as the motion between frames instead::

    predict  x_i = x_{i-1} + R(q_{i-1}) u_i          (Eq. 2 with the network's u_i = p^c_i)
             P_i = P_{i-1} + R(q_{i-1}) Q R(q_{i-1})^T,  Q = motion_std_m^2 I
    update   with PnP's position z_i and its covariance C_i (+ measurement_floor_m^2 I) where
             PnP found a pose and its squared Mahalanobis distance is within gate_chi2
    reset    to PnP's position and covariance after reset_after PnP poses in a row were
             refused by the gate (the network drifted off through a gap without a gate: the
             gate alone would refuse every pose after it)

The orientations are the truth's, as Eq. 2 integrates with them (a drone's attitude
estimate from its IMU in practice); PnP's covariance is its Gauss-Newton one
(:func:`gatejax.mapping.localise.make_localiser`). Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

CHI2_3_999 = 16.27  # chi-square, 3 dof, p = 0.999


@dataclass(frozen=True)
class MotionFilterConfig:
    motion_std_m: float = 0.05  # per axis and frame: the network's error in p^c
    gate_chi2: float = CHI2_3_999
    measurement_floor_m: float = 1e-3  # added std, so noise-free PnP does not freeze the filter
    start_std_m: float = 0.05
    reset_after: int = 5  # consecutive poses refused by the gate before the filter restarts at PnP's


def fuse_motion(start_m: np.ndarray, rotation: np.ndarray, relative_m: np.ndarray, pnp_m: np.ndarray,
                pnp_cov_m2: np.ndarray, pnp_ok: np.ndarray,
                config: MotionFilterConfig = MotionFilterConfig()) -> dict[str, Any]:
    """The filter of the module docstring over frames 0..N.

    Args:
      start_m: ``(3,)`` the position of frame 0 (known at the start, as the integration's).
      rotation: ``(N, 3, 3)`` body -> world orientations of frames 0..N-1.
      relative_m: ``(N, 3)`` the network's ``p^c_1 .. p^c_N``.
      pnp_m, pnp_cov_m2, pnp_ok: ``(N + 1, 3)``, ``(N + 1, 3, 3)``, ``(N + 1,)`` PnP's position,
        its covariance and whether it found a pose, for frames 0..N.
    Returns:
      ``position_m (N + 1, 3)``, ``covariance_m2 (N + 1, 3, 3)``, ``used`` / ``rejected``
      ``(N + 1,)`` (PnP fused / refused by the gate), ``resets`` (the frames where the filter
      restarted at PnP's pose).
    """
    rotation, relative_m = np.asarray(rotation, np.float64), np.asarray(relative_m, np.float64)
    n = len(relative_m)
    x = np.asarray(start_m, np.float64).copy()
    P = config.start_std_m ** 2 * np.eye(3)
    Q = config.motion_std_m ** 2 * np.eye(3)
    floor = config.measurement_floor_m ** 2 * np.eye(3)
    pos, cov = np.zeros((n + 1, 3)), np.zeros((n + 1, 3, 3))
    used, rejected = np.zeros(n + 1, bool), np.zeros(n + 1, bool)
    resets, refused = [], 0

    def update(i, x, P):
        nonlocal refused
        if not pnp_ok[i]:
            return x, P
        C = np.asarray(pnp_cov_m2[i], np.float64) + floor
        S = P + C
        y = np.asarray(pnp_m[i], np.float64) - x
        if y @ np.linalg.solve(S, y) > config.gate_chi2:
            rejected[i] = True
            refused += 1
            if refused < config.reset_after:
                return x, P
            resets.append(i)
            refused = 0
            return np.asarray(pnp_m[i], np.float64).copy(), C
        refused = 0
        used[i] = True
        K = np.linalg.solve(S, P).T  # P S^-1 (P and S symmetric)
        ikh = np.eye(3) - K
        return x + K @ y, ikh @ P @ ikh.T + K @ (S - P) @ K.T  # Joseph's form; S - P is the measurement's

    x, P = update(0, x, P)
    pos[0], cov[0] = x, P
    for i in range(1, n + 1):
        R = rotation[i - 1]
        x = x + R @ relative_m[i - 1]
        P = P + R @ Q @ R.T
        x, P = update(i, x, P)
        pos[i], cov[i] = x, 0.5 * (P + P.T)
    return {"position_m": pos, "covariance_m2": cov, "used": used, "rejected": rejected, "resets": resets}


def position_errors(est_m: np.ndarray, truth_m: np.ndarray, mask: np.ndarray | None = None) -> dict[str, Any]:
    """Mean, median, p95 and max of the per-frame position error (m), over ``mask`` when given."""
    err = np.linalg.norm(np.asarray(est_m, np.float64) - np.asarray(truth_m, np.float64), axis=-1)
    if mask is not None:
        err = err[np.asarray(mask, bool)]
    if not len(err):
        return {"frames": 0}
    return {"frames": int(len(err)), "mean_m": float(err.mean()), "median_m": float(np.median(err)),
            "p95_m": float(np.percentile(err, 95)), "max_m": float(err.max())}


def motion_anchor(predicted_m: np.ndarray, position_m: np.ndarray, rotation: np.ndarray, track, first: int,
                  config: MotionFilterConfig = MotionFilterConfig()) -> dict[str, Any]:
    """The network fused with PnP (:func:`fuse_motion`) against PnP with the constant-velocity
    filter (``track.filtered_m``, :class:`gatejax.egomotion.anchors.PnPTrack`) and the network
    alone (Eq. 2), over every frame ``first .. T-1`` and over the frames PnP does not localise.

    ``predicted_m (T - first - 1, 3)``: the network's ``p^c`` of frames ``first + 1 .. T-1``;
    ``position_m (T, 3)`` / ``rotation (T, 3, 3)``: the truth (the start and the orientations).
    Returns per estimate (``network_and_pnp``, ``pnp_filtered``, ``network``) the metrics of
    :func:`gatejax.egomotion.metrics.summary` and :func:`position_errors` (``every_frame``,
    ``frames_without_pnp``), and the fused track (``position_m``).
    """
    from gatejax.egomotion import metrics as EM
    from gatejax.egomotion import sequences as S

    truth = np.asarray(position_m, np.float64)[first:]
    fused = fuse_motion(truth[0], rotation[first:-1], predicted_m, track.position_m[first:],
                        track.covariance_m2[first:], track.ok[first:], config)
    estimates = {"network_and_pnp": fused["position_m"], "pnp_filtered": track.filtered_m[first:],
                 "network": S.integrate(truth[0], rotation[first:-1], predicted_m)}
    gap = ~track.ok[first:]
    out: dict[str, Any] = {"config": dict(vars(config)), "frames": int(len(truth)),
                           "frames_without_pnp": int(gap.sum()), "pnp_used": int(fused["used"].sum()),
                           "pnp_rejected": int(fused["rejected"].sum()), "resets": len(fused["resets"])}
    for name, est in estimates.items():
        m = {k: v for k, v in EM.summary(est, truth).items() if k != "segments"}
        out[name] = {**m, "every_frame": position_errors(est, truth),
                     "frames_without_pnp": position_errors(est, truth, gap)}
    out["position_m"] = fused["position_m"]
    return out
