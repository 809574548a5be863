"""GateNet's quantities from a gate's four corners: centre pixel, distance and relative yaw.

A gate's inner opening is a 1.5 m square (``gatejax.data.scenes.GATE_INNER_M``). Given its
four corners in pixels (top-left, top-right, bottom-right, bottom-left as seen from the
gate's front, the corner detector's order), one-gate PnP (:func:`gatejax.geometry.pnp.solve` on the
square in the gate's own frame) gives the gate's pose in the camera's optical frame, and
from it the three labels of the synthetic set (``gatejax.data.synthetic``):

* ``center_px``: the projection of the opening's centre (the pose's translation) through the
  fisheye model;
* ``distance_m``: the norm of that centre in the optical frame;
* ``yaw_rad``: the yaw of the gate's normal minus the drone's yaw, wrapped to
  ``[-pi/2, pi/2]``: the signed angle about the gate's up axis (the world's vertical: gates
  stand upright) from the drone's heading (body x through the camera mount
  ``gatejax.geometry.fisheye.Mount``, projected on the horizontal plane) to the gate's normal. The
  drone's pitch and roll do not enter: with yaw-pitch-roll angles the heading's azimuth is
  the yaw.

With the renderer's exact corners these reproduce the labels (``tests/test_corner_gates.py``);
:func:`grid` puts the gates of an image in GateNet's output grid (``gatejax.detectors.gatenet.encoding``'s
cell rule: the nearest gate wins a cell), so Eq. 2 and the detection counts of
``gatejax.detectors.metrics`` score a corner detector and GateNet alike. :func:`explained` marks the
GateNet cells a corner gate accounts for (one gate, one detection: the fused detector of
``experiments.corner_table``).

Pure functions; run in float64 (``jax.enable_x64``): PnP's tolerances follow the dtype.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gatejax.data.scenes import GATE_INNER_M
from gatejax.detectors.gatenet import encoding
from gatejax.geometry import fisheye, pnp

# the opening in the gate's frame: normal +x (pointing away from the camera: the face seen is
# the front), left +y (a viewer looking along the normal), up +z; TL, TR, BR, BL
GATE_FRAME_CORNERS = (GATE_INNER_M / 2) * np.array(
    [[0.0, 1.0, 1.0], [0.0, -1.0, 1.0], [0.0, -1.0, -1.0], [0.0, 1.0, -1.0]])


# the padded sizes: a few gates, or a multiple of _CHUNK for many; the solvers run on _SMALL rows at a
# time, so each compiles once (a solver's program takes seconds of CPU to compile whatever its rows;
# eight chunks of 8 gates run in milliseconds, like one chunk of 64)
_SMALL, _CHUNK = 8, 64


def _bucket(n: int) -> int:
    """The padded size for ``n`` gates: :data:`_SMALL`, else a multiple of :data:`_CHUNK`."""
    return _SMALL if n <= _SMALL else -(-int(n) // _CHUNK) * _CHUNK


def _pad(x: Any, size: int) -> np.ndarray:
    """``x`` (numpy) with its first axis padded to ``size`` by repeating its last row (rows are
    solved independently, so the padding never changes a real row's result; numpy, so that no
    eager XLA op is compiled per shape)."""
    x = np.asarray(x)
    return np.concatenate([x, np.repeat(x[-1:], size - x.shape[0], axis=0)]) if size > x.shape[0] else x


def _batched(fn, n: int, *args):
    """``fn(*args)`` over their first axis of ``n`` rows, padded to :func:`_bucket` and run in
    chunks of :data:`_SMALL` (arguments that are not per-row pass as ``(value,)``); numpy out."""
    size = _bucket(n)
    step = _SMALL
    rows = [_pad(a, size) if not isinstance(a, tuple) else a for a in args]
    parts = [fn(*[a[0] if isinstance(a, tuple) else a[s:s + step] for a in rows]) for s in range(0, size, step)]
    return jax.tree_util.tree_map(lambda *v: np.concatenate([np.asarray(x) for x in v])[:n], *parts)


def _solve_one(camera: fisheye.Camera, corners_px: jax.Array) -> pnp.PnPResult:
    world = jnp.asarray(GATE_FRAME_CORNERS, corners_px.dtype)[None]
    return pnp.solve(camera, corners_px[None], world, jnp.ones((1, 4), bool))


_solve_batch = jax.jit(jax.vmap(_solve_one, in_axes=(None, 0)))


def _solve(camera: fisheye.Camera, corners_px: jax.Array) -> pnp.PnPResult:
    # one program (chunks of _SMALL gates), the camera an argument: shared by every call
    return _batched(_solve_batch, corners_px.shape[0], (camera,), corners_px)


# Gates stand upright and the drone flies nearly level: the renderer draws its pitch from
# U(-0.15, 0.12) and its roll from U(-0.12, 0.12) rad (std 0.08 and 0.07), so the gate's up
# axis in the body frame is the body's up within ~0.1 rad. With fewer than four corners this
# prior is what picks the pose.
TILT_SIGMA_RAD = 0.1
# A gate with two corners may still turn about the line through them (one post seen): a weak
# prior turns its normal towards the camera (sigma in rad), used for two-corner gates only.
FACING_SIGMA_RAD = 0.7
MAX_TILT_RAD = 0.35  # a solution tilted more than this (3.5 sigma) is not an upright gate
_YAW_STARTS = (-0.9, -0.45, 0.0, 0.45, 0.9)  # rad about the corners' bearing


def _upright_rotation(theta: jax.Array, to_optical: jax.Array) -> jax.Array:
    """Gate frame -> optical frame for ``theta = (relative yaw, pitch, roll, t)``: the gate
    turned by the yaw about the vertical, seen by a drone with that pitch and roll (yaw 0)."""
    z = jnp.zeros((), theta.dtype)
    return to_optical @ fisheye.rotation_matrix(z, theta[1], theta[2]).T @ fisheye.rotation_matrix(theta[0], z, z)


def _upright_one(camera: fisheye.Camera, body: jax.Array, px: jax.Array, seen: jax.Array, prior: jax.Array,
                 sigma: jax.Array):
    """One gate of :func:`_solve_upright` (``body`` the mount's optical -> body rotation)."""
    dtype = px.dtype
    world = jnp.asarray(GATE_FRAME_CORNERS, dtype)
    to_optical = body.T
    chord = jnp.linalg.norm(world[:, None] - world[None], axis=-1)
    tol = 1e-10 if jnp.finfo(dtype).bits > 32 else 1e-5
    w = seen.astype(dtype)
    n = jnp.sum(w)
    rays, ray_ok = fisheye.pixel_rays(camera, px)
    pair = w[:, None] * w[None] * (1.0 - jnp.eye(4, dtype=dtype))
    half_angle = jnp.sqrt(jnp.maximum((1.0 - jnp.clip(rays @ rays.T, -1.0, 1.0)) / 2.0, 1e-12))
    depth = jnp.sum(pair * chord / (2.0 * half_angle)) / jnp.maximum(jnp.sum(pair), 1.0)
    mean_ray = body @ jnp.sum(rays * w[:, None], 0)
    bearing = jnp.arctan2(mean_ray[1], mean_ray[0])
    given = sigma > 0
    facing = jnp.where(n <= 2, 1.0 / jnp.where(given, sigma, FACING_SIGMA_RAD), 0.0).astype(dtype)

    def res(theta):
        cam = world @ _upright_rotation(theta, to_optical).T + theta[3:]
        r = ((fisheye.project(camera, cam) - px) * w[:, None]).reshape(-1)
        centre = body @ theta[3:]
        turn = theta[0] - jnp.arctan2(centre[1], centre[0])
        turn = turn - 2 * jnp.pi * jnp.round(turn / (2 * jnp.pi))
        off = theta[0] - prior
        turn = jnp.where(given, off - jnp.pi * jnp.round(off / jnp.pi), turn)  # labels' yaw: modulo pi
        return jnp.concatenate([r, theta[1:3] / TILT_SIGMA_RAD, (facing * turn)[None]])

    def run(offset):
        level = jnp.zeros(6, dtype).at[0].set(bearing + offset)  # the yaw, level, at the origin
        rot = _upright_rotation(level, to_optical)
        t0 = jnp.sum((depth * rays - world @ rot.T) * w[:, None], 0) / jnp.maximum(n, 1.0)
        theta0 = level.at[3:].set(t0)
        theta, cost, converged, _ = pnp.levenberg_marquardt(res, theta0, pnp.MAX_ITERATIONS, tol, 1.0 + depth)
        return theta, jnp.where(converged & (theta[5] > 0), cost, jnp.inf)

    thetas, costs = jax.vmap(run)(jnp.asarray(_YAW_STARTS, dtype))
    best = jnp.argmin(costs)
    theta = thetas[best]
    rot, t = _upright_rotation(theta, to_optical), theta[3:]
    upright = jnp.isfinite(costs[best]) & (jnp.max(jnp.abs(theta[1:3])) < MAX_TILT_RAD)
    # three corners: the exact fit nearest the upright pose, if it stays upright
    pose, _, converged, _ = pnp.refine(camera, px, world, w, pnp.CameraPose(rot, t))
    tilt = jnp.arccos(jnp.clip((body @ pose.rotation[:, 2])[2], -1.0, 1.0))
    polish = (n >= 3) & converged & (tilt < MAX_TILT_RAD) & jnp.all(jnp.isfinite(pose.rotation)) \
        & (pose.translation[2] > 0)
    rot = jnp.where(polish, pose.rotation, rot)
    t = jnp.where(polish, pose.translation, t)
    err = jnp.linalg.norm(fisheye.project(camera, world @ rot.T + t) - px, axis=-1)
    rms = jnp.sqrt(jnp.sum(w * err * err) / jnp.maximum(n, 1.0))
    ok = upright & (n >= 2) & jnp.all(jnp.where(seen, ray_ok, True)) & (t[2] > 0) & jnp.isfinite(rms)
    return rot, t, ok, rms


_upright_batch = jax.jit(jax.vmap(_upright_one, in_axes=(None, None, 0, 0, 0, 0)))


def _solve_upright(camera: fisheye.Camera, corners_px: jax.Array, present: jax.Array,
                   mount: fisheye.Mount | None = None, yaw_prior: jax.Array | None = None,
                   yaw_sigma: jax.Array | None = None):
    """Poses of gates with two or three corners ``(n, 4, 2)`` (the missing ones' pixels unused).

    Least squares over the gate's relative yaw, the drone's pitch and roll and the gate's
    position: the seen corners' reprojection error (px) plus the priors ``pitch, roll ~
    N(0, TILT_SIGMA_RAD)`` and, for two corners, ``yaw - bearing ~ N(0, FACING_SIGMA_RAD)``.
    Three corners of a square leave P3P's few exact solutions: the upright prior picks
    one, and a plain reprojection refinement (:func:`gatejax.geometry.pnp.refine`) then fits the three
    corners from it (kept when it stays upright). Two corners of the 1.5 m opening fix an
    upright gate's position and yaw (the two rays, their distance apart, the level bar or the
    vertical post). ``yaw_prior, yaw_sigma (n,)`` (rad; where ``yaw_sigma`` > 0) replace the
    facing prior of a two-corner gate by ``yaw ~ N(yaw_prior, yaw_sigma)`` modulo pi (another
    detector's yaw for the gate: GateNet's). Started from five yaws about the corners' bearing
    at the depth their angular separation gives; the least cost wins. Returns ``(rotation,
    translation, ok, rms_px)``; ``rms_px`` over the seen corners.
    """
    dtype = corners_px.dtype
    body = fisheye.mount_rotation(mount, dtype)  # optical -> body
    n = corners_px.shape[0]
    prior = np.zeros(n, dtype) if yaw_prior is None else np.asarray(yaw_prior, dtype)
    sigma = np.zeros(n, dtype) if yaw_sigma is None else np.asarray(yaw_sigma, dtype)
    return tuple(_batched(_upright_batch, n, (camera,), (body,), corners_px, present, prior, sigma))


def quantities(camera: fisheye.Camera, corners_px: Any, mount: fisheye.Mount | None = None,
               present: Any = None, min_corners: int = 3, yaw_prior: Any = None,
               yaw_sigma: Any = None) -> dict[str, np.ndarray]:
    """Centre, distance and yaw of ``n`` gates from their corners ``(n, 4, 2)`` (pixels).

    ``present (n, 4)`` bool (default all): a gate with all four corners is solved by one-gate
    PnP; one with two or three (from ``min_corners``, 2, 3 or 4) by :func:`_solve_upright`
    (the gate upright, the drone nearly level: less certain than four; with three corners its
    ``rms_px`` is ~0, three points fit exactly, with two always); fewer is not ``ok``. The
    pose also gives ``box_px (n, 4)``: ``x0, y0, x1, y1`` of all four corners as it projects
    them, not clipped (a corner not found may lie outside the image). ``yaw_prior, yaw_sigma``
    (scalars or ``(n,)``, rad): a two-corner gate's yaw ~ N(prior, sigma) where sigma > 0 (see
    :func:`gatenet_yaw`), else the facing prior.

    Returns numpy arrays: ``ok (n,)`` (solved), ``center_px (n, 2)``, ``distance_m (n,)``,
    ``yaw_rad (n,)``, ``box_px (n, 4)`` (meaningful where ``ok``), ``rms_px (n,)`` and
    ``corners (n,)`` (the corners used).
    """
    if min_corners not in (2, 3, 4):
        raise ValueError(f"min_corners must be 2, 3 or 4, got {min_corners}")
    corners = np.asarray(corners_px, np.float64)
    if corners.ndim != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"corners_px must be (n, 4, 2), got {corners.shape}")
    seen = np.ones(corners.shape[:2], bool) if present is None else np.asarray(present, bool)
    if seen.shape != corners.shape[:2]:
        raise ValueError(f"present must be (n, 4) like corners_px, got {seen.shape}")
    n = len(corners)
    size = _bucket(n)
    if 0 < n < size:  # padded with gates of no corner (never solved), so every shape is a bucket's
        def pad(v):
            v = np.asarray(v, np.float64)
            return v if v.ndim == 0 else np.concatenate([v, np.repeat(v[-1:], size - n, axis=0)])

        q = quantities(camera, pad(corners), mount, np.concatenate([seen, np.zeros((size - n, 4), bool)]),
                       min_corners, None if yaw_prior is None else pad(yaw_prior),
                       None if yaw_sigma is None else pad(yaw_sigma))
        return {k: v[:n] for k, v in q.items()}
    if len(corners) == 0:
        z = np.zeros(0)
        return {"ok": z.astype(bool), "center_px": np.zeros((0, 2)), "distance_m": z, "yaw_rad": z, "rms_px": z,
                "corners": z.astype(int), "box_px": np.zeros((0, 4))}
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    count = seen.sum(1)
    rot = np.tile(np.eye(3), (len(corners), 1, 1))
    t = np.zeros((len(corners), 3))
    ok = np.zeros(len(corners), bool)
    rms = np.zeros(len(corners))
    full, few = count == 4, (count >= min_corners) & (count < 4)
    if full.any():
        r = _solve(camera, np.asarray(corners[full], dtype))
        rot[full], t[full] = np.asarray(r.pose.rotation, np.float64), np.asarray(r.pose.translation, np.float64)
        ok[full] = np.asarray(r.status) == pnp.Status.OK
        rms[full] = np.asarray(r.rms_px, np.float64)
    if few.any():
        px = np.where(seen[few][..., None], corners[few], 0.0)
        pri = None if yaw_prior is None else np.broadcast_to(np.asarray(yaw_prior, np.float64), count.shape)[few]
        sig = None if yaw_sigma is None else np.broadcast_to(np.asarray(yaw_sigma, np.float64), count.shape)[few]
        r3, t3, ok3, rms3 = _solve_upright(camera, np.asarray(px, dtype), seen[few], mount, pri, sig)
        rot[few], t[few], ok[few] = np.asarray(r3, np.float64), np.asarray(t3, np.float64), np.asarray(ok3)
        rms[few] = np.where(ok[few], np.asarray(rms3, np.float64), 0.0)
    rot = np.where(ok[:, None, None], rot, np.eye(3))
    t = np.where(ok[:, None], t, np.array([0.0, 0.0, 1.0]))
    center = np.asarray(fisheye.project(camera, jnp.asarray(t, dtype)), np.float64)
    quad = np.asarray(fisheye.project(camera, jnp.asarray(GATE_FRAME_CORNERS @ np.swapaxes(rot, 1, 2) + t[:, None],
                                                          dtype)), np.float64)
    box = np.concatenate([quad.min(1), quad.max(1)], axis=1)
    body = np.asarray(fisheye.mount_rotation(mount, jnp.float64))  # optical -> body
    normal = rot[:, :, 0] @ body.T  # the gate's axes (columns of world -> optical) in the body frame
    up = rot[:, :, 2] @ body.T
    heading = np.array([1.0, 0.0, 0.0]) - up[:, 0:1] * up  # body x on the horizontal plane
    yaw = np.arctan2(np.einsum("ij,ij->i", up, np.cross(heading, normal)), np.einsum("ij,ij->i", heading, normal))
    yaw = yaw - np.pi * np.round(yaw / np.pi)  # modulo pi (encoding.yaw_difference)
    return {"ok": ok, "center_px": center, "distance_m": np.linalg.norm(t, axis=-1), "yaw_rad": yaw,
            "rms_px": rms, "corners": count, "box_px": box}


def grid(center_px: np.ndarray, distance_m: np.ndarray, yaw_rad: np.ndarray, score: np.ndarray,
         grid_rc: tuple[int, int], image_size: tuple[int, int], strongest: bool = False) -> np.ndarray:
    """One image's gates as a GateNet output ``(R, C, 5)``: each gate in the cell of its
    centre (clamped to the border, as ``gatejax.detectors.gatenet.encoding``), the nearest gate winning a
    cell (``strongest``: the highest ``score``, for detections of unequal confidence);
    confidence = ``score``, 0 in the other cells (whose other channels are 0)."""
    rows, cols = grid_rc
    out = np.zeros((rows, cols, 5), np.float32)
    if len(center_px) == 0:
        return out
    cw, ch = encoding.cell_size(grid_rc, image_size)
    col = np.clip(np.floor(center_px[:, 0] / cw), 0, cols - 1).astype(int)
    row = np.clip(np.floor(center_px[:, 1] / ch), 0, rows - 1).astype(int)
    key = np.asarray(score, np.float64) if strongest else -np.asarray(distance_m, np.float64)
    for k in np.argsort(key, kind="stable"):  # the one written last wins
        out[row[k], col[k]] = (score[k], center_px[k, 0] / cw - col[k], center_px[k, 1] / ch - row[k],
                               distance_m[k], yaw_rad[k])
    return out


def box_quads(box_px: np.ndarray) -> np.ndarray:
    """Boxes ``(n, 4)`` (``x0, y0, x1, y1``, as :func:`quantities` gives them) as corner quads
    ``(n, 4, 2)`` (TL, TR, BR, BL) for :func:`explained`."""
    x0, y0, x1, y1 = np.asarray(box_px, np.float64).reshape(-1, 4).T
    return np.stack([np.stack([x0, y0], -1), np.stack([x1, y0], -1), np.stack([x1, y1], -1),
                     np.stack([x0, y1], -1)], 1)


def gatenet_yaw(net_pred: np.ndarray, box_px: np.ndarray, distance_m: np.ndarray, image_size: tuple[int, int],
                min_confidence: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """GateNet's yaw for each gate of one image: the yaw in the most confident GateNet cell the
    gate :func:`explained` (its ``box_px (n, 4)`` and ``distance_m (n,)``), if that cell's
    confidence is above ``min_confidence``. Returns ``(yaw (n,), found (n,) bool)``: the prior
    that places a two-corner gate (``quantities(yaw_prior=, yaw_sigma=)``)."""
    box = np.asarray(box_px, np.float64).reshape(-1, 4)
    yaw, found = np.zeros(len(box)), np.zeros(len(box), bool)
    for k in range(len(box)):
        ex = explained(net_pred, box_quads(box[k:k + 1]), np.asarray(distance_m).reshape(-1)[k:k + 1], image_size)
        conf = np.where(ex, net_pred[..., encoding.CONF], -np.inf)
        r, c = np.unravel_index(np.argmax(conf), conf.shape)
        if conf[r, c] > min_confidence:
            yaw[k], found[k] = net_pred[r, c, encoding.YAW], True
    return yaw, found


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


def _explains(xy_px, distance_m, corners_px, gate_distance_m, distance_tol: float) -> np.ndarray:
    """``(m, n)`` bool: centre ``i`` lies in gate ``j``'s corner box at a distance within
    ``distance_tol`` (relative) of the gate's (:func:`explained_points`)."""
    if not distance_tol > 0:
        raise ValueError(f"distance_tol must be > 0, got {distance_tol}")
    xy = np.asarray(xy_px, np.float64).reshape(-1, 2)
    d = np.asarray(distance_m, np.float64).reshape(-1)
    corners = np.asarray(corners_px, np.float64).reshape(-1, 4, 2)
    dg = np.asarray(gate_distance_m, np.float64).reshape(-1)
    if len(xy) == 0 or len(corners) == 0:
        return np.zeros((len(xy), len(corners)), bool)
    lo, hi = corners.min(1), corners.max(1)  # (n, 2)
    inside = np.all((xy[:, None] >= lo[None]) & (xy[:, None] <= hi[None]), -1)  # (m, n)
    close = np.abs(d[:, None] - dg[None]) <= distance_tol * dg[None]
    return inside & close


def explained_points(xy_px: np.ndarray, distance_m: np.ndarray, corners_px: np.ndarray, gate_distance_m: np.ndarray,
                     distance_tol: float = 0.5) -> np.ndarray:
    """Which detected gate centres ``xy_px (m, 2)`` (with their ``distance_m (m,)``, the
    centre head's) a corner gate accounts for: ``(m,)`` bool. A centre is explained by a gate
    (``corners_px (n, 4, 2)``, as its pose projects them, and its ``gate_distance_m (n,)``) when it
    lies in the bounding box of the gate's corners and its distance is within ``distance_tol``
    (relative) of the gate's: the rule of :func:`explained` for a point instead of a cell (the
    distance test keeps a farther gate seen through a near gate's opening)."""
    return np.any(_explains(xy_px, distance_m, corners_px, gate_distance_m, distance_tol), 1)


def supported(xy_px: np.ndarray, distance_m: np.ndarray, score: np.ndarray, corners_px: np.ndarray,
              gate_distance_m: np.ndarray, min_score: float = 0.3, distance_tol: float = 0.5) -> np.ndarray:
    """Which corner gates (``corners_px (n, 4, 2)``, ``gate_distance_m (n,)``) the centre head
    sees too: ``(n,)`` bool, a centre of ``score`` above ``min_score`` that the gate explains
    (:func:`explained_points`' rule). A gate PnP placed from misgrouped or stray corners has none,
    or only one at another distance (a two-corner gate of a few pixels read as 30 m away)."""
    score = np.asarray(score, np.float64).reshape(-1)
    return np.any(_explains(xy_px, distance_m, corners_px, gate_distance_m, distance_tol) & (score > min_score)[:, None],
                  0)


def centre_yaw(xy_px: np.ndarray, distance_m: np.ndarray, yaw_rad: np.ndarray, score: np.ndarray,
               box_px: np.ndarray, gate_distance_m: np.ndarray, min_score: float = 0.3):
    """The centre head's yaw for each gate of one image, as :func:`gatenet_yaw` takes GateNet's:
    the yaw of the strongest centre (``xy_px (m, 2)``, ``distance_m``, ``yaw_rad``, ``score (m,)``)
    that the gate (``box_px (n, 4)``, ``gate_distance_m (n,)``) explains (:func:`explained_points`),
    if its score is above ``min_score``. Returns ``(yaw (n,), found (n,) bool)``."""
    box = np.asarray(box_px, np.float64).reshape(-1, 4)
    yaw, found = np.zeros(len(box)), np.zeros(len(box), bool)
    score = np.asarray(score, np.float64).reshape(-1)
    if len(score) and len(box):
        s = np.where(_explains(xy_px, distance_m, box_quads(box), gate_distance_m, 0.5), score[:, None], -np.inf)
        found = s.max(0) > min_score  # (n,): the strongest centre each gate explains, above the score
        yaw = np.where(found, np.asarray(yaw_rad, np.float64).reshape(-1)[np.argmax(s, 0)], 0.0)
    return yaw, found
