"""The corner detector as a GateNet-style detector, alone or fused with a second source (pure).

From the decoded gates of the corner UNet (:func:`gatejax.detectors.corners.decode.decode`) of each
image, one-gate PnP (:func:`gatejax.detectors.corners.gates.quantities`) gives GateNet's centre pixel,
distance and yaw of every gate with at least ``min_corners`` corners, put in GateNet's grid
(:func:`~gatejax.detectors.corners.gates.grid`, confidence 1). The gates the corners do not place come
from a *residual* source:

* ``"gatenet"``: GateNet's cells (``net_pred``), less those a corner gate explains
  (:func:`~gatejax.detectors.corners.gates.explained`: the cell meets the box of the gate's corners as
  its pose projects them, GateNet's distance within 50 %);
* ``"centres"``: the corner UNet's own centre head (:func:`~gatejax.detectors.corners.decode.centres`),
  its peaks that no corner gate explains (:func:`~gatejax.detectors.corners.gates.explained_points`),
  gridded: the fused detector is then one network;
* ``"none"``: the corner gates alone (a UNet without the centre head, on its own).

A two-corner gate (``min_corners=2``) turns about its post: its yaw is taken from the
residual source where the gate's first pose explains a detection (GateNet's cell or a centre
peak) and the gate is solved again with that prior (``yaw_sigma_rad``), else it keeps the
facing prior. With ``support=N`` a corner gate of fewer than ``N`` corners is kept only where the
centre head sees it too (:func:`~gatejax.detectors.corners.gates.supported`: a centre peak above 0.3
in its box at a distance within 50 %); a gate PnP placed from stray or misgrouped corners (two
corners a few pixels apart, read as a gate 30 m away) is dropped, and the residual's detection
there, if any (the centre peak, or GateNet's cell), takes its cell. :func:`combine` counts the
residual source above a threshold: GateNet's cells keep their confidence, a centre peak above it
becomes a detection of confidence 1 (like a corner gate: its heatmap value is no probability).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import numpy as np

from gatejax.detectors.corners import decode as D
from gatejax.detectors.corners import gates as cg

CENTRE_FLOOR = 0.1  # the centre peaks decoded (then counted above a threshold >= this): fixed, so that a
# result at one threshold does not depend on which others were asked for (the two-corner yaw uses peaks > 0.3)
GATENET_YAW_SIGMA_RAD = 0.35  # the prior on a two-corner gate's yaw from the residual's (chosen on val: 0.2 and 0.35 alike)
RESIDUALS = ("gatenet", "centres", "none")


class Fusion(NamedTuple):
    """What :func:`fuse` finds on ``N`` images (grids ``(N, R, C, 5)``, masks ``(N, R, C)``)."""

    corner_pred: np.ndarray  # the corner gates, confidence 1
    has: np.ndarray  # cells holding a corner gate
    source: np.ndarray  # the residual source's detections (GateNet's cells, or the unexplained centre peaks)
    gone: np.ndarray  # the source's cells a corner gate explains (GateNet's; none for centres)
    binary: bool  # the source's confidence becomes 1 above the threshold (centres)
    centre_pred: np.ndarray | None  # every centre peak gridded (the centre head alone), if the UNet has one
    counts: dict  # corner gates with >= min_corners corners, solved, with 3 / 2 corners, two-corner yaws from the source
    # and unsupported (solved, then dropped by ``support``: placed = solved - unsupported)
    placed: list | None = None  # per image, the solved corner gates: (center_px (k, 2), corners_px (k, 4, 2), present (k, 4))
    unexplained: list | None = None  # per image (residual "centres"): which centre peaks no corner gate explains
    poses: list | None = None  # per image, the solved corner gates (placed's order): center_px, distance_m, yaw_rad,
    # box_px (k, 4) and corners (k,), as :func:`gatejax.detectors.corners.gates.quantities` gives them


def centre_peaks(outputs: np.ndarray, stride: int, max_peaks: int = 12) -> list:
    """The centre head's peaks of each image's raw outputs ``(N, h, w, 16)`` above :data:`CENTRE_FLOOR`."""
    return [D.centres(o, stride, CENTRE_FLOOR, max_peaks) for o in outputs]


def fuse(found: Sequence, camera, grid: tuple[int, int], image_size: tuple[int, int], min_corners: int = 4,
         residual: str = "gatenet", net_pred: np.ndarray | None = None, centres: Sequence | None = None,
         yaw_sigma_rad: float = GATENET_YAW_SIGMA_RAD, support: int = 0) -> Fusion:
    """Corner gates of every image's ``found`` (``Gates``) and the residual source (module docstring).

    ``net_pred (N, R, C, 5)`` is needed for ``residual="gatenet"``, ``centres`` (one
    ``decode.Centres`` per image) for ``"centres"``; centres given with ``"gatenet"`` only fill
    :attr:`Fusion.centre_pred` and, with ``support``, check the corner gates. ``support``: 0 (keep
    every solved gate) or 3, 4, 5: the gates of fewer corners need a centre peak's support (module
    docstring; needs ``centres``).
    """
    if residual not in RESIDUALS:
        raise ValueError(f"residual must be one of {RESIDUALS}, got {residual!r}")
    if min_corners not in (2, 3, 4):
        raise ValueError(f"min_corners must be 2, 3 or 4, got {min_corners}")
    if residual == "gatenet" and net_pred is None:
        raise ValueError("residual 'gatenet' needs GateNet's predictions (net_pred)")
    if residual == "centres" and centres is None:
        raise ValueError("residual 'centres' needs the centre head's peaks (centres)")
    if support not in (0, 3, 4, 5):
        raise ValueError(f"support must be 0, 3, 4 or 5 (gates with fewer corners checked), got {support}")
    if support and centres is None:
        raise ValueError("support needs the centre head's peaks (centres)")
    n = len(found)
    whole = [(j, c, p) for j, g in enumerate(found) for c, p in zip(g.corners_px, g.present) if p.sum() >= min_corners]
    quads = np.stack([c for _, c, _ in whole]) if whole else np.zeros((0, 4, 2))
    seen = np.stack([p for _, _, p in whole]) if whole else np.zeros((0, 4), bool)
    with jax.enable_x64(True):  # PnP in float64 (gatejax.detectors.corners.gates)
        q = cg.quantities(camera, quads, present=seen, min_corners=min_corners)
    yaw_placed = 0
    if min_corners == 2 and len(whole):
        yaw, has_yaw = np.zeros(len(whole)), np.zeros(len(whole), bool)
        for k, (j, _, p) in enumerate(whole):
            if q["ok"][k] and p.sum() == 2 and residual != "none":
                if residual == "centres":
                    c = centres[j]
                    y, f = cg.centre_yaw(c.xy_px, c.distance_m, c.yaw_rad, c.score, q["box_px"][k:k + 1],
                                         q["distance_m"][k:k + 1])
                else:
                    y, f = cg.gatenet_yaw(net_pred[j], q["box_px"][k:k + 1], q["distance_m"][k:k + 1], image_size)
                yaw[k], has_yaw[k] = y[0], f[0]
        if has_yaw.any():
            with jax.enable_x64(True):
                q = cg.quantities(camera, quads, present=seen, min_corners=min_corners, yaw_prior=yaw,
                                  yaw_sigma=np.where(has_yaw, yaw_sigma_rad, 0.0))
        yaw_placed = int(has_yaw.sum())
    solved = q["ok"]
    unsupported = np.zeros(len(whole), bool)
    if support and len(whole):
        image_of = np.array([j for j, _, _ in whole])
        check = q["ok"] & (q["corners"] < support)
        for j in np.unique(image_of[check]):  # each image's checked gates against its centre peaks at once
            ks = np.flatnonzero(check & (image_of == j))
            c = centres[j]
            unsupported[ks] = ~cg.supported(c.xy_px, c.distance_m, c.score, cg.box_quads(q["box_px"][ks]),
                                            q["distance_m"][ks])
        q = dict(q, ok=q["ok"] & ~unsupported)
    per_image = [[] for _ in range(n)]
    for k, (j, _, _) in enumerate(whole):
        if q["ok"][k]:
            per_image[j].append(k)
    corner_pred = np.stack([cg.grid(q["center_px"][ks], q["distance_m"][ks], q["yaw_rad"][ks], np.ones(len(ks)),
                                    grid, image_size) for ks in per_image])
    has = corner_pred[..., 0] > 0.5
    gone = np.zeros_like(has)

    def centre_grid(keep):
        # the strongest peak wins a cell: a weak, nearer one must not hide it below the threshold
        return np.stack([cg.grid(c.xy_px[k], c.distance_m[k], c.yaw_rad[k], c.score[k], grid, image_size,
                                 strongest=True) for c, k in zip(centres, keep)])

    centre_pred = centre_grid([np.ones(len(c.score), bool) for c in centres]) if centres is not None else None
    if residual == "gatenet":
        for j, ks in enumerate(per_image):
            if ks:  # the box of the gate's four corners as its pose projects them (a corner not found included)
                gone[j] = cg.explained(net_pred[j], cg.box_quads(q["box_px"][ks]), q["distance_m"][ks],
                                       image_size) & ~has[j]
        source = net_pred
    elif residual == "none":
        source = np.zeros_like(corner_pred)
    else:  # the centre peaks no corner gate explains (in its box, at a similar distance)
        left = [~cg.explained_points(c.xy_px, c.distance_m, cg.box_quads(q["box_px"][ks]), q["distance_m"][ks])
                if ks else np.ones(len(c.score), bool) for c, ks in zip(centres, per_image)]
        source = centre_grid(left)
    counts = {"corner_gates": len(whole), "solved": int(solved.sum()), "two_corner_yaw_from_residual": yaw_placed,
              "unsupported": int(unsupported.sum()),  # solved, then dropped (support)
              # gates with exactly 3 / 2 corners: (found, solved)
              "with": {c: (int((q["corners"] == c).sum()), int(solved[q["corners"] == c].sum())) for c in (3, 2)}}
    placed = [(q["center_px"][ks].reshape(-1, 2), quads[ks].reshape(-1, 4, 2), seen[ks].reshape(-1, 4))
              for ks in per_image]
    poses = [{k: q[k][ks] for k in ("center_px", "distance_m", "yaw_rad", "box_px", "corners")} for ks in per_image]
    return Fusion(corner_pred, has, source, gone, residual != "gatenet", centre_pred, counts, placed,
                  left if residual == "centres" else None, poses)


def combine(f: Fusion, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """``(combined, fused)`` grids: the corner gate where a cell has one, else the residual
    source's cell if its confidence is above ``threshold``; fused also drops the source's cells
    a corner gate explains (one gate, one detection)."""
    if f.binary and threshold < CENTRE_FLOOR:
        raise ValueError(f"a centre threshold must be >= {CENTRE_FLOOR} (the peaks decoded), got {threshold}")
    kept = f.source.copy()
    conf = f.source[..., 0]
    kept[..., 0] = np.where(conf > threshold, 1.0 if f.binary else conf, 0.0)
    hybrid = np.where(f.has[..., None], f.corner_pred, kept)
    fused = hybrid.copy()
    fused[..., 0] = np.where(f.gone, 0.0, fused[..., 0])
    return hybrid, fused
