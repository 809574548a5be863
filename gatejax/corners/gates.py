"""GateNet's quantities from a gate's four corners: centre pixel, distance and relative yaw.

A gate's inner opening is a 1.5 m square (``gatejax.data.scenes.GATE_INNER_M``). Given its
four corners in pixels (top-left, top-right, bottom-right, bottom-left as seen from the
gate's front, the corner detector's order), one-gate PnP (:func:`gatejax.pnp.solve` on the
square in the gate's own frame) gives the gate's pose in the camera's optical frame, and
from it the three labels of the synthetic set (``gatejax.data.synthetic``):

* ``center_px``: the projection of the opening's centre (the pose's translation) through the
  fisheye model;
* ``distance_m``: the norm of that centre in the optical frame;
* ``yaw_rad``: the yaw of the gate's normal minus the drone's yaw, wrapped to
  ``[-pi/2, pi/2]``: the signed angle about the gate's up axis (the world's vertical: gates
  stand upright) from the drone's heading (body x through the camera mount
  ``gatejax.fisheye.Mount``, projected on the horizontal plane) to the gate's normal. The
  drone's pitch and roll do not enter: with yaw-pitch-roll angles the heading's azimuth is
  the yaw.

With the renderer's exact corners these reproduce the labels (``tests/test_corner_gates.py``);
:func:`grid` puts the gates of an image in GateNet's output grid (``gatejax.encoding``'s
cell rule: the nearest gate wins a cell), so Eq. 2 and the detection counts of
``gatejax.metrics`` score a corner detector and GateNet alike. :func:`explained` marks the
GateNet cells a corner gate accounts for (one gate, one detection: the fused detector of
``experiments.corner_table``).

Pure functions; run in float64 (``jax.enable_x64``): PnP's tolerances follow the dtype.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gatejax import encoding, fisheye, pnp
from gatejax.data.scenes import GATE_INNER_M

# the opening in the gate's frame: normal +x (pointing away from the camera: the face seen is
# the front), left +y (a viewer looking along the normal), up +z; TL, TR, BR, BL
GATE_FRAME_CORNERS = (GATE_INNER_M / 2) * np.array(
    [[0.0, 1.0, 1.0], [0.0, -1.0, 1.0], [0.0, -1.0, -1.0], [0.0, 1.0, -1.0]])


def _solve(camera: fisheye.Camera, corners_px: jax.Array) -> pnp.PnPResult:
    world = jnp.asarray(GATE_FRAME_CORNERS, corners_px.dtype)[None]
    seen = jnp.ones((1, 4), bool)
    # one program for the whole batch of gates (callers pass every gate of a split at once)
    return jax.jit(jax.vmap(lambda c: pnp.solve(camera, c[None], world, seen)))(corners_px)


def _solve_three(camera: fisheye.Camera, corners_px: jax.Array, present: jax.Array):
    """Poses of gates with exactly three corners ``(n, 4, 2)`` (the missing one's pixel unused).

    Three points of a known square fix a pose only up to P3P's few solutions; the start picks
    one: the missing corner completed as a parallelogram on the plane ``z = 1`` of the
    optical frame (exact for a gate seen face-on or far, close otherwise), then
    :func:`gatejax.pnp.gate_pose` on the four rays; :func:`gatejax.pnp.refine` fits the three
    seen corners from there. Returns ``(rotation, translation, ok, rms_px)``. Another of
    P3P's solutions fits the three corners as exactly: the start decides, and on the
    renderer's exact corners it is the true pose for about 3 in 4 gates
    (``tests/test_corner_gates.py``).
    """
    world = jnp.asarray(GATE_FRAME_CORNERS, corners_px.dtype)

    def one(px, seen):
        rays, ray_ok = fisheye.pixel_rays(camera, px)
        m = jnp.argmin(seen)  # the missing corner; its neighbours m +- 1, its opposite m + 2
        z = rays[:, 2:3]
        front = jnp.all(jnp.where(seen, z[:, 0] > 0.2, True))  # within ~78 deg of the axis
        plane = rays / jnp.where(z > 0.2, z, 1.0)
        plane = plane.at[m].set(plane[(m + 1) % 4] + plane[(m + 3) % 4] - plane[(m + 2) % 4])
        start = jax.tree.map(jax.lax.stop_gradient, pnp.gate_pose(plane, world))
        pose, cost, converged, _ = pnp.refine(camera, px, world, seen.astype(px.dtype), start)
        ok = (converged & front & jnp.all(jnp.where(seen, ray_ok, True)) & jnp.isfinite(cost)
              & (pose.translation[2] > 0) & jnp.all(jnp.isfinite(pose.rotation)))
        return pose.rotation, pose.translation, ok, jnp.sqrt(2.0 * cost / 3.0)

    return jax.jit(jax.vmap(one))(corners_px, present)


def quantities(camera: fisheye.Camera, corners_px: Any, mount: fisheye.Mount | None = None,
               present: Any = None) -> dict[str, np.ndarray]:
    """Centre, distance and yaw of ``n`` gates from their corners ``(n, 4, 2)`` (pixels).

    ``present (n, 4)`` bool (default all): a gate with all four corners is solved by one-gate
    PnP; one with exactly three by :func:`_solve_three` (P3P's ambiguity resolved by a
    parallelogram start: less certain than four, and its ``rms_px`` is ~0 whichever solution
    it found: three points fit exactly); fewer than three is not ``ok``.

    Returns numpy arrays: ``ok (n,)`` (solved), ``center_px (n, 2)``, ``distance_m (n,)``,
    ``yaw_rad (n,)`` (meaningful where ``ok``), ``rms_px (n,)`` and ``corners (n,)`` (the
    corners used).
    """
    corners = np.asarray(corners_px, np.float64)
    if corners.ndim != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"corners_px must be (n, 4, 2), got {corners.shape}")
    seen = np.ones(corners.shape[:2], bool) if present is None else np.asarray(present, bool)
    if seen.shape != corners.shape[:2]:
        raise ValueError(f"present must be (n, 4) like corners_px, got {seen.shape}")
    if len(corners) == 0:
        z = np.zeros(0)
        return {"ok": z.astype(bool), "center_px": np.zeros((0, 2)), "distance_m": z, "yaw_rad": z, "rms_px": z,
                "corners": z.astype(int)}
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    count = seen.sum(1)
    rot = np.tile(np.eye(3), (len(corners), 1, 1))
    t = np.zeros((len(corners), 3))
    ok = np.zeros(len(corners), bool)
    rms = np.zeros(len(corners))
    full, three = count == 4, count == 3
    if full.any():
        r = _solve(camera, jnp.asarray(corners[full], dtype))
        rot[full], t[full] = np.asarray(r.pose.rotation, np.float64), np.asarray(r.pose.translation, np.float64)
        ok[full] = np.asarray(r.status) == pnp.Status.OK
        rms[full] = np.asarray(r.rms_px, np.float64)
    if three.any():
        px = np.where(seen[three][..., None], corners[three], 0.0)
        r3, t3, ok3, rms3 = _solve_three(camera, jnp.asarray(px, dtype), jnp.asarray(seen[three]))
        rot[three], t[three], ok[three] = np.asarray(r3, np.float64), np.asarray(t3, np.float64), np.asarray(ok3)
        rms[three] = np.where(ok[three], np.asarray(rms3, np.float64), 0.0)
    rot = np.where(ok[:, None, None], rot, np.eye(3))
    t = np.where(ok[:, None], t, np.array([0.0, 0.0, 1.0]))
    center = np.asarray(fisheye.project(camera, jnp.asarray(t, dtype)), np.float64)
    body = np.asarray(fisheye.mount_rotation(mount, jnp.float64))  # optical -> body
    normal = rot[:, :, 0] @ body.T  # the gate's axes (columns of world -> optical) in the body frame
    up = rot[:, :, 2] @ body.T
    heading = np.array([1.0, 0.0, 0.0]) - up[:, 0:1] * up  # body x on the horizontal plane
    yaw = np.arctan2(np.einsum("ij,ij->i", up, np.cross(heading, normal)), np.einsum("ij,ij->i", heading, normal))
    yaw = yaw - np.pi * np.round(yaw / np.pi)  # modulo pi (encoding.yaw_difference)
    return {"ok": ok, "center_px": center, "distance_m": np.linalg.norm(t, axis=-1), "yaw_rad": yaw,
            "rms_px": rms, "corners": count}


def grid(center_px: np.ndarray, distance_m: np.ndarray, yaw_rad: np.ndarray, score: np.ndarray,
         grid_rc: tuple[int, int], image_size: tuple[int, int]) -> np.ndarray:
    """One image's gates as a GateNet output ``(R, C, 5)``: each gate in the cell of its
    centre (clamped to the border, as ``gatejax.encoding``), the nearest gate winning a
    cell; confidence = ``score``, 0 in the other cells (whose other channels are 0)."""
    rows, cols = grid_rc
    out = np.zeros((rows, cols, 5), np.float32)
    if len(center_px) == 0:
        return out
    cw, ch = encoding.cell_size(grid_rc, image_size)
    col = np.clip(np.floor(center_px[:, 0] / cw), 0, cols - 1).astype(int)
    row = np.clip(np.floor(center_px[:, 1] / ch), 0, rows - 1).astype(int)
    for k in np.argsort(-np.asarray(distance_m), kind="stable"):  # the nearest written last wins
        out[row[k], col[k]] = (score[k], center_px[k, 0] / cw - col[k], center_px[k, 1] / ch - row[k],
                               distance_m[k], yaw_rad[k])
    return out


def explained(net_pred: np.ndarray, corners_px: np.ndarray, distance_m: np.ndarray, image_size: tuple[int, int],
              distance_tol: float = 0.5, present: np.ndarray | None = None) -> np.ndarray:
    """GateNet cells of one image that a corner gate accounts for: ``(R, C)`` bool.

    A cell is explained by a gate (``corners_px (n, 4, 2)``, its PnP ``distance_m (n,)``; with
    ``present (n, 4)`` only the corners found count) when the cell's box meets the bounding box
    of the gate's corners and GateNet's distance
    there is within ``distance_tol`` (relative) of the gate's: GateNet fires in several cells
    of a gate it sees (its neighbours of the centre cell, most of all for a near or a
    partly seen gate), and those are the same gate as the corner detector's. The distance
    test keeps a farther gate seen through a near gate's opening.
    """
    if not distance_tol > 0:
        raise ValueError(f"distance_tol must be > 0, got {distance_tol}")
    rows, cols = net_pred.shape[:2]
    out = np.zeros((rows, cols), bool)
    corners = np.asarray(corners_px, np.float64).reshape(-1, 4, 2)
    if len(corners) == 0:
        return out
    seen = np.ones(corners.shape[:2], bool) if present is None else np.asarray(present, bool).reshape(-1, 4)
    cw, ch = encoding.cell_size((rows, cols), image_size)
    x0 = np.arange(cols)[None, :] * cw  # (1, C) cell boxes
    y0 = np.arange(rows)[:, None] * ch  # (R, 1)
    d_net = np.asarray(net_pred[..., encoding.DIST], np.float64)
    for quad, found, d in zip(corners, seen, np.asarray(distance_m, np.float64).reshape(-1)):
        if not found.any():
            continue
        lo, hi = quad[found].min(0), quad[found].max(0)
        meets = (lo[0] < x0 + cw) & (hi[0] > x0) & (lo[1] < y0 + ch) & (hi[1] > y0)
        out |= meets & (np.abs(d_net - d) <= distance_tol * d)
    return out
