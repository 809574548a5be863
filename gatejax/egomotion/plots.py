"""The evaluation's figures (an edge module: matplotlib, writes PNG files).

* :func:`trajectory` -- top view (x, y) of the true and the estimated trajectory, as the
  paper's Fig. 2 (truth red, estimate blue), the gates as short bars;
* :func:`segment_errors` -- the relative translation error per segment length, one box per
  length (the paper's Fig. 3; :mod:`gatejax.egomotion.metrics` defines the segments);
* :func:`estimates` -- the top view of the truth and several estimates (the network and its
  anchors on the same frames).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def trajectory(path: str | Path, truth_m: np.ndarray, estimate_m: np.ndarray, gates: np.ndarray | None = None,
               title: str = "") -> Path:
    """Write the top view of ``truth_m`` and ``estimate_m (T, 3)``; ``gates (G, 4)`` drawn when given."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 5.5), dpi=110)
    ax.plot(truth_m[:, 0], truth_m[:, 1], color="tab:red", lw=1.4, label="ground truth")
    ax.plot(estimate_m[:, 0], estimate_m[:, 1], color="tab:blue", lw=1.2, label="estimate")
    ax.plot(*truth_m[0, :2], "ko", ms=4, label="start")
    if gates is not None:
        for x, y, _, yaw in np.asarray(gates):
            half = 0.75 * np.array([-np.sin(yaw), np.cos(yaw)])  # the 1.5 m opening, across the normal
            ax.plot([x - half[0], x + half[0]], [y - half[1], y + half[1]], color="0.3", lw=3)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def segment_errors(path: str | Path, lengths_m: list[float], errors_m: list[np.ndarray], title: str = "") -> Path:
    """Write one box of segment errors per segment length (m)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    data = [np.asarray(e) if len(e) else np.array([np.nan]) for e in errors_m]
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(lengths_m) + 1), [f"{d:g}" for d in lengths_m])
    ax.set_xlabel("segment length (m)")
    ax.set_ylabel("translation error (m)")
    ax.grid(alpha=0.3, axis="y")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def estimates(path: str | Path, truth_m: np.ndarray, tracks: dict[str, np.ndarray], gates: np.ndarray | None = None,
              title: str = "") -> Path:
    """Write the top view of ``truth_m (T, 3)`` and every track of ``tracks`` (name -> ``(T, 3)``;
    NaN rows, frames without an estimate, are left as gaps and drawn as dots)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 6), dpi=110)
    ax.plot(truth_m[:, 0], truth_m[:, 1], color="tab:red", lw=1.6, label="ground truth")
    for k, (name, est) in enumerate(tracks.items()):
        est = np.asarray(est, np.float64)
        color = f"C{(k + 1) % 10 if k + 1 != 3 else 9}"  # C3 is the truth's red
        if np.isnan(est).any():
            ax.plot(est[:, 0], est[:, 1], ".", ms=2, color=color, label=name)
        else:
            ax.plot(est[:, 0], est[:, 1], lw=1.0, color=color, label=name)
    if gates is not None:
        for x, y, _, yaw in np.asarray(gates):
            half = 0.75 * np.array([-np.sin(yaw), np.cos(yaw)])
            ax.plot([x - half[0], x + half[0]], [y - half[1], y + half[1]], color="0.3", lw=3)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
