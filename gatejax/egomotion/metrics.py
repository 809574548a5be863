"""Trajectory errors as the paper reports them: t_rel and the RMSE (numpy, pure).

The paper evaluates with the dataset authors' tool (rpg_trajectory_evaluation, Zhang and
Scaramuzza 2018, its [23]) without restating the definitions; these are that tool's, for
an estimate whose orientations are the truth's (Eq. 2 integrates the predicted
translations with the true orientations):

* **t_rel** (:func:`relative_errors`, :func:`t_rel`): sub-trajectories of lengths
  ``d = floor(f L)`` m for ``f`` in 10, 20, 30, 40, 50 % of the true trajectory's length
  ``L`` (the tool's default when no lengths are preset). For every start frame ``i``, the
  end frame ``j >= i`` is the one whose distance travelled since ``i`` (along the truth) is
  closest to ``d``, kept when it is within ``0.2 d``. The segment's error is the norm of
  the translation of the relative pose error ``inv(T_gt,ij) T_est,ij`` expressed in the
  world, which with the true orientations is the drift over the segment once its start is
  aligned: ``|| (p_est,j - p_est,i) - (p_gt,j - p_gt,i) ||``. ``t_rel_m`` is the mean over
  every segment of every length; per length, the mean, the median and the count.
* **RMSE** (:func:`rmse`): ``sqrt(mean_k || p_est,k - p_gt,k ||^2)`` over every frame, after
  the tool's alignment for visual-inertial odometry (``posyaw``: the rotation about z and
  the translation minimising the squared error, :func:`align_position_yaw`); also
  without alignment (the integration starts at the true pose).

An estimate that has no position at some frames (an absolute localiser with no gate in
view) passes ``valid (T,)``: a segment starts and ends at valid frames (its length still
measured along the whole true trajectory, the lengths still fractions of the whole
length), and the RMSE is over the valid frames; with every frame valid the numbers are
those without the mask.
"""

from __future__ import annotations

import math

import numpy as np

FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5)
MAX_LENGTH_DIFFERENCE = 0.2  # a segment is kept when its length is within this fraction of d


def travelled_m(position_m: np.ndarray) -> np.ndarray:
    """``(T,)`` distance travelled from the first frame (m)."""
    p = np.asarray(position_m, np.float64)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def segment_lengths(true_m: np.ndarray, fractions=FRACTIONS) -> list[float]:
    """``floor(f L)`` for each fraction, the zero lengths left out (m)."""
    total = travelled_m(true_m)[-1]
    return [float(d) for d in (math.floor(f * total) for f in fractions) if d > 0]


def _valid(valid, n: int) -> np.ndarray:
    if valid is None:
        return np.ones(n, bool)
    valid = np.asarray(valid, bool)
    if valid.shape != (n,):
        raise ValueError(f"valid must be ({n},), got {valid.shape}")
    return valid


def relative_errors(est_m: np.ndarray, true_m: np.ndarray, length_m: float,
                    tolerance: float = MAX_LENGTH_DIFFERENCE,
                    valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(start, end, error_m)`` of every segment of ``length_m`` (module docstring); with
    ``valid (T,)`` bool, only between valid frames."""
    est, true = np.asarray(est_m, np.float64), np.asarray(true_m, np.float64)
    if est.shape != true.shape or est.ndim != 2 or est.shape[1] != 3:
        raise ValueError(f"expected two (T, 3) trajectories, got {est.shape} and {true.shape}")
    ok = _valid(valid, len(true))
    dist = travelled_m(true)
    starts, ends = [], []
    for i in np.flatnonzero(ok):
        gap = np.where(ok[i:], np.abs(dist[i:] - (dist[i] + length_m)), np.inf)
        j = i + int(np.argmin(gap))
        if gap[j - i] < tolerance * length_m:
            starts.append(i)
            ends.append(j)
    s, e = np.asarray(starts, np.int64), np.asarray(ends, np.int64)
    err = np.linalg.norm((est[e] - est[s]) - (true[e] - true[s]), axis=1)
    return s, e, err


def t_rel(est_m: np.ndarray, true_m: np.ndarray, fractions=FRACTIONS,
          valid: np.ndarray | None = None) -> tuple[float, list[dict]]:
    """``(t_rel_m, per_length)``: the mean segment error over every length, and per length
    ``{"length_m", "mean_m", "median_m", "count", "errors_m"}``; ``valid``: the frames with an
    estimate (module docstring)."""
    per_length, every = [], []
    for d in segment_lengths(true_m, fractions):
        _, _, err = relative_errors(est_m, true_m, d, valid=valid)
        every.append(err)
        per_length.append({"length_m": d, "mean_m": float(err.mean()) if len(err) else float("nan"),
                           "median_m": float(np.median(err)) if len(err) else float("nan"),
                           "count": int(len(err)), "errors_m": err})
    every = np.concatenate(every) if every else np.zeros(0)
    return (float(every.mean()) if len(every) else float("nan")), per_length


def align_position_yaw(est_m: np.ndarray, true_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R (3, 3), t (3,))``, a rotation about z and a translation minimising
    ``sum_k || R p_est,k + t - p_gt,k ||^2`` (closed form)."""
    est, true = np.asarray(est_m, np.float64), np.asarray(true_m, np.float64)
    a, b = est - est.mean(0), true - true.mean(0)
    yaw = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])),
                     float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])))
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R, true.mean(0) - R @ est.mean(0)


def rmse(est_m: np.ndarray, true_m: np.ndarray, align: bool = True, valid: np.ndarray | None = None) -> float:
    """Root mean square of the position error (m), after :func:`align_position_yaw` with
    ``align``; over the ``valid`` frames only when given."""
    est, true = np.asarray(est_m, np.float64), np.asarray(true_m, np.float64)
    if valid is not None:
        ok = _valid(valid, len(true))
        est, true = est[ok], true[ok]
    if align:
        R, t = align_position_yaw(est, true)
        est = est @ R.T + t
    return float(np.sqrt(np.mean(np.sum((est - true) ** 2, axis=1))))


def summary(est_m: np.ndarray, true_m: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """``t_rel_m``, ``rmse_m`` (aligned), ``rmse_unaligned_m``, ``length_m`` and the per-length
    ``segments`` (without the errors' arrays); with ``valid``, also ``frames`` and
    ``frames_valid`` (the coverage)."""
    value, per_length = t_rel(est_m, true_m, valid=valid)
    out = {"t_rel_m": value, "rmse_m": rmse(est_m, true_m, valid=valid),
           "rmse_unaligned_m": rmse(est_m, true_m, align=False, valid=valid),
           "length_m": float(travelled_m(true_m)[-1]),
           "segments": [{k: v for k, v in seg.items() if k != "errors_m"} for seg in per_length]}
    if valid is not None:
        out.update(frames=int(len(true_m)), frames_valid=int(np.count_nonzero(valid)))
    return out
