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
``gatejax.metrics`` score a corner detector and GateNet alike.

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


def quantities(camera: fisheye.Camera, corners_px: Any, mount: fisheye.Mount | None = None) -> dict[str, np.ndarray]:
    """Centre, distance and yaw of ``n`` gates from their corners ``(n, 4, 2)`` (pixels).

    Returns numpy arrays: ``ok (n,)`` (PnP's status OK), ``center_px (n, 2)``,
    ``distance_m (n,)``, ``yaw_rad (n,)`` (meaningful where ``ok``) and ``rms_px (n,)``.
    """
    corners = np.asarray(corners_px, np.float64)
    if corners.ndim != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"corners_px must be (n, 4, 2), got {corners.shape}")
    if len(corners) == 0:
        z = np.zeros(0)
        return {"ok": z.astype(bool), "center_px": np.zeros((0, 2)), "distance_m": z, "yaw_rad": z, "rms_px": z}
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    r = _solve(camera, jnp.asarray(corners, dtype))
    rot, t = np.asarray(r.pose.rotation, np.float64), np.asarray(r.pose.translation, np.float64)
    ok = np.asarray(r.status) == pnp.Status.OK
    center = np.asarray(fisheye.project(camera, jnp.asarray(t, dtype)), np.float64)
    body = np.asarray(fisheye._mount_rotation(mount or fisheye.Mount(), jnp.float64))  # optical -> body
    normal = rot[:, :, 0] @ body.T  # the gate's axes (columns of world -> optical) in the body frame
    up = rot[:, :, 2] @ body.T
    heading = np.array([1.0, 0.0, 0.0]) - up[:, 0:1] * up  # body x on the horizontal plane
    yaw = np.arctan2(np.einsum("ij,ij->i", up, np.cross(heading, normal)), np.einsum("ij,ij->i", heading, normal))
    yaw = yaw - np.pi * np.round(yaw / np.pi)  # modulo pi (encoding.yaw_difference)
    return {"ok": ok, "center_px": center, "distance_m": np.linalg.norm(t, axis=-1), "yaw_rad": yaw,
            "rms_px": np.asarray(r.rms_px, np.float64)}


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
