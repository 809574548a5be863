"""Ray casting of synthetic scenes through the fisheye camera.

:class:`Geometry` holds one camera's rays: every (sub)pixel casts the ray that
``fisheye.pixel_rays`` gives for it, so each straight 3-D edge curves exactly as the lens
curves it, and occlusion and partial views are right by construction. Each pixel averages
``supersample**2`` rays placed at the centres of its sub-pixels (a box filter: anti-aliasing
without any resampling offset). :func:`render` intersects the rays with the hall's walls and
with every panel and keeps the nearest hit; :func:`occluded` casts the rays to given points
(a gate's corners) and says which ones a panel hides.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from gatejax.data.scenes import GATE_BAR_M, GATE_INNER_M, GATE_OUTER_M, LEG_W_M, Panel, Scene
from gatejax.data.shading import ceiling_color, floor_color, panel_color, wall_color


class Geometry:
    """The camera model (``gatejax.fisheye``) as numpy in and out, for one camera.

    ``rays`` is ``(3, M)`` float32, ``M = H * s * W * s``, unit rays in the optical frame of
    the sub-pixel centres laid out row-major as ``(H, s, W, s)``: reshaped to
    ``(H * s, W * s)`` it is the supersampled image.
    """

    def __init__(self, camera, supersample: int):
        import jax
        import jax.numpy as jnp

        from gatejax import fisheye

        self.fisheye = fisheye
        self.camera = camera
        self.supersample = supersample
        self.mount = fisheye.Mount()
        width, height = camera.size
        s = supersample
        # sub-pixel centres of pixel (u, v): u + (i + 0.5) / s - 0.5, laid out (H, s, W, s)
        sub = (np.arange(s) + 0.5) / s - 0.5
        us = (np.arange(width)[:, None] + sub[None, :]).reshape(-1)
        vs = (np.arange(height)[:, None] + sub[None, :]).reshape(-1)
        grid = np.stack(np.meshgrid(us, vs, indexing="xy"), -1).reshape(-1, 2)
        rays, valid = fisheye.pixel_rays(camera, jnp.asarray(grid, jnp.float32))
        self.rays = np.ascontiguousarray(np.asarray(rays, np.float32).T)  # (3, M)
        if not bool(np.all(np.asarray(valid))):
            raise ValueError("the camera's image contains pixels outside the lens's valid range")
        self._project = jax.jit(lambda p: fisheye.project(camera, p))
        self._valid = jax.jit(lambda p: fisheye.project_valid(camera, p))
        self._backproject = jax.jit(lambda px, d: fisheye.backproject(camera, px, d))
        basis = np.concatenate([np.zeros((1, 3)), np.eye(3)], 0).astype(np.float32)
        self._cam_to_world = jax.jit(lambda pose: fisheye.camera_to_world(basis, pose, self.mount))

    def camera_pose(self, position, ypr):
        import jax.numpy as jnp

        pose = self.fisheye.Pose(
            position_m=jnp.asarray(position, jnp.float32),
            yaw_rad=jnp.float32(ypr[0]),
            pitch_rad=jnp.float32(ypr[1]),
            roll_rad=jnp.float32(ypr[2]),
        )
        w = np.asarray(self._cam_to_world(pose), np.float64)
        origin = w[0]
        return pose, (w[1:] - origin).T, origin  # columns = optical axes in the world

    def project(self, p_cam):
        p = np.asarray(p_cam, np.float32)
        return np.asarray(self._project(p), np.float64), np.asarray(self._valid(p))

    def backproject(self, px, d):
        pts, valid = self._backproject(np.asarray(px, np.float32), np.asarray(d, np.float32))
        return np.asarray(pts, np.float64), np.asarray(valid)


def _room_hit(origin, dirs, room):
    """Distance along each ray (``dirs`` is ``(3, M)``) to the hall's inner surface, and colour."""
    lx, ly, lz = room["size"]
    hi = (lx / 2, ly / 2, lz)
    lo = (-lx / 2, -ly / 2, 0.0)
    ts = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for ax in range(3):
            d = dirs[ax]
            bound = np.where(d > 0, np.float32(hi[ax] - origin[ax]), np.float32(lo[ax] - origin[ax]))
            t = bound / d  # inside the box: >= 0, inf where d == 0
            t[np.isnan(t)] = np.inf
            ts.append(t)
    tx, ty, tz = ts
    txy = np.minimum(tx, ty)
    t = np.minimum(txy, tz)
    col = np.empty((dirs.shape[1], 3), np.float32)
    is_z = tz <= txy
    is_x = ~is_z & (tx <= ty)
    is_y = ~is_z & ~is_x
    up = dirs[2] >= 0
    for sel, fn in ((np.nonzero(is_z & ~up)[0], floor_color), (np.nonzero(is_z & up)[0], ceiling_color)):
        ts_ = t[sel]
        col[sel] = fn(origin[0] + ts_ * dirs[0, sel], origin[1] + ts_ * dirs[1, sel], room)
    pos_x, pos_y = dirs[0] > 0, dirs[1] > 0
    for wall_id, (sel, ax) in enumerate(
        (
            (np.nonzero(is_x & pos_x)[0], 0),
            (np.nonzero(is_x & ~pos_x)[0], 0),
            (np.nonzero(is_y & pos_y)[0], 1),
            (np.nonzero(is_y & ~pos_y)[0], 1),
        )
    ):
        ts_ = t[sel]
        u = origin[1 - ax] + ts_ * dirs[1 - ax, sel]
        z = origin[2] + ts_ * dirs[2, sel]
        # fake lighting: walls lit from the roof, darker near the floor
        shade = 0.75 + 0.25 * np.clip(z / lz, 0, 1)
        col[sel] = wall_color(u, z, wall_id, room) * shade[:, None]
    return t, col


def _panel_hit(origin, dirs, panel: Panel, light):
    """Where the rays (``(3, M)``) hit the panel's shape: ``(ray indices, t, colour, frame)``.

    ``frame`` is True where the hit is on a gate's frame (not its legs or feet), and False
    for every other kind of panel.
    """
    c = panel.center.astype(np.float32)
    normal = np.array([math.cos(panel.yaw), math.sin(panel.yaw), 0.0], np.float32)
    along = np.array([-math.sin(panel.yaw), math.cos(panel.yaw), 0.0], np.float32)
    if panel.kind == "gate":
        bottom = -c[2]
        radius = math.hypot(GATE_OUTER_M / 2, max(c[2], GATE_OUTER_M / 2)) + 0.05
    else:
        bottom = -panel.height / 2
        radius = math.hypot(panel.width / 2, panel.height / 2) + 0.05
    to_c = c - origin
    dist = float(np.linalg.norm(to_c))
    if dist > radius:  # cull by the bounding cone: only rays within its angular radius
        cos_lim = math.cos(math.asin(radius / dist))
        u = to_c / dist
        idx = np.nonzero(u[0] * dirs[0] + u[1] * dirs[1] + u[2] * dirs[2] > cos_lim)[0]
    else:
        idx = np.arange(dirs.shape[1])
    d = dirs[:, idx]
    denom = normal[0] * d[0] + normal[1] * d[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.float32(to_c @ normal) / denom
    rel = origin - c
    a = np.float32(rel @ along) + t * (along[0] * d[0] + along[1] * d[1])
    b = np.float32(rel[2]) + t * d[2]
    ok = np.isfinite(t) & (t > 0.05)
    half = GATE_OUTER_M / 2
    if panel.kind == "gate":
        aa, bb = np.abs(a), np.abs(b)
        frame = (aa <= half) & (bb <= half) & ~((aa < GATE_INNER_M / 2) & (bb < GATE_INNER_M / 2))
        on_leg = np.abs(aa - (half - GATE_BAR_M / 2))
        leg = (on_leg < LEG_W_M / 2) & (b < -half) & (b >= bottom)
        foot = (b < bottom + 0.05) & (b >= bottom) & (on_leg < 0.3)
        shape = frame | leg | foot
        on_frame = frame
    elif panel.kind == "person":
        w, h = panel.width, panel.height
        body = ((a / (w / 2)) ** 2 + ((b + 0.1 * h) / (0.42 * h)) ** 2) < 1.0
        head = (a**2 + (b - 0.38 * h) ** 2) < (0.11 * h) ** 2
        shape = body | head
        on_frame = np.zeros_like(shape)
    else:  # occluder, box, gate piece
        shape = (np.abs(a) <= panel.width / 2) & (np.abs(b) <= panel.height / 2)
        on_frame = np.zeros_like(shape)
    hit = np.nonzero(ok & shape)[0]
    idx, t, a, b = idx[hit], t[hit], a[hit], b[hit]
    return idx, t, panel_color(panel, a, b, normal, light), on_frame[hit]


class Hits(NamedTuple):
    """What each ray of a render sees, and how much of each gate's frame is in view.

    Frame counts are rays (sub-pixels) on the gate's frame: its legs and feet do not count.
    """

    colour: np.ndarray  # (M, 3) float32, linear RGB
    owner: np.ndarray  # (M,) int32: index of the nearest panel in scene.panels, -1 = the hall
    frame: np.ndarray  # (M,) bool: the nearest hit is a gate's frame (owner < num_gates)
    visible: np.ndarray  # (num_gates,) int64: rays that see the gate's frame
    total: np.ndarray  # (num_gates,) int64: rays that would see it with no other panel


def render(scene: Scene, rays_cam: np.ndarray, cam_to_world: np.ndarray, cam_origin: np.ndarray) -> Hits:
    """Ray-cast a scene: the nearest of the hall's surfaces and the scene's panels, per ray.

    Args:
      scene: the scene.
      rays_cam: ``(3, M)`` unit rays in the optical frame (float32), one column a ray.
      cam_to_world: ``(3, 3)`` rotation optical frame -> world.
      cam_origin: ``(3,)`` camera centre in the world.

    Returns:
      :class:`Hits`; ``1 - visible / total`` is the occluded fraction of a gate's frame.
    """
    dirs = cam_to_world.astype(np.float32) @ rays_cam
    origin = cam_origin.astype(np.float32)
    t_best, col = _room_hit(origin, dirs, scene.room)
    t_room = t_best.copy()
    owner = np.full(dirs.shape[1], -1, np.int32)
    frame = np.zeros(dirs.shape[1], bool)
    total = np.zeros(scene.num_gates, np.int64)
    for k, panel in enumerate(scene.panels):
        idx, t, c, on_frame = _panel_hit(origin, dirs, panel, scene.light)
        if k < scene.num_gates:  # in front of the hall, whatever other panel may hide it
            total[k] = int(np.count_nonzero(on_frame & (t < t_room[idx])))
        front = t < t_best[idx]
        idx, t, c = idx[front], t[front], c[front]
        t_best[idx] = t
        col[idx] = c
        owner[idx] = k
        frame[idx] = on_frame[front]
    gate_frame = owner[frame]
    visible = np.bincount(gate_frame, minlength=scene.num_gates)[: scene.num_gates].astype(np.int64)
    return Hits(col, owner, frame, visible, total)


# the corner is hidden when a panel is hit this much nearer (float32 hits are ~1e-5 m exact)
OCCLUSION_MARGIN_M = 1e-3


def occluded(scene: Scene, cam_origin: np.ndarray, points_world: np.ndarray, own: np.ndarray) -> np.ndarray:
    """Whether each point ``(P, 3)`` (world) is hidden from the camera by a panel: the ray
    cast from ``cam_origin`` to the point hits a panel (any gate's frame, legs or feet, an
    occluder, a person, a piece or a box) more than ``OCCLUSION_MARGIN_M`` before it.

    ``own (P,)``: the panel each point lies on (its gate), skipped: a frame of zero thickness
    cannot hide its own opening's corner. The hall's surfaces are not cast against: they
    enclose every panel. Returns bool ``(P,)``.
    """
    origin = np.asarray(cam_origin, np.float32)
    to_p = np.asarray(points_world, np.float64) - np.asarray(cam_origin, np.float64)
    dist = np.linalg.norm(to_p, axis=-1)
    dirs = np.ascontiguousarray((to_p / np.maximum(dist, 1e-12)[:, None]).T.astype(np.float32))
    hidden = np.zeros(len(dist), bool)
    for k, panel in enumerate(scene.panels):
        idx, t, _, _ = _panel_hit(origin, dirs, panel, scene.light)
        sel = np.asarray(own)[idx] != k
        idx, t = idx[sel], t[sel]
        hidden[idx[t < dist[idx] - OCCLUSION_MARGIN_M]] = True
    return hidden
