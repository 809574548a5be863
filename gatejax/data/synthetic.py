"""Synthetic fisheye racing-gate scenes, rendered by ray casting, written in the AU-DR format.

Every (sub)pixel casts the ray that ``fisheye.pixel_rays`` gives for it, so each straight
3-D edge curves exactly as the lens curves it, and occlusion and partial views are right by
construction. Each pixel averages ``supersample**2`` rays placed at the centres of its
sub-pixels (a box filter: anti-aliasing without any resampling offset).

The world (metres): an indoor hall, the box ``|x| <= L/2, |y| <= W/2, 0 <= z <= H`` with a
textured concrete floor, panelled walls with windows and equipment, and a roof truss with
rows of lights. Gates are square frames standing on two legs: 1.5 m inner opening, bar one
sixth of the 2.25 m outer width, dark navy with white checkerboards in the corners and
white lettering on the bars. Distractors (people, loose gate pieces, boxes) and occluders
are vertical panels facing the camera.

Labels come from the 3-D geometry (``gatejax.fisheye`` is the camera model):

* ``center_x, center_y``: projection of the gate centre, kept when outside the image;
* ``distance``: norm of the gate centre in the camera frame (m);
* ``yaw_relative``: the yaw of the gate's normal minus the drone's yaw, wrapped to
  ``(-pi/2, pi/2]`` (the normal is the one pointing away from the drone, the gate being
  symmetric). 0 = seen head-on by a level drone flying straight through it; positive = the
  normal turned counter-clockwise (to the drone's left) seen from above. A horizontal image
  flip negates it.
* bbox: the projected outer outline of the frame, clipped to the image;
* ``gx, gy, gz``: the gate centre in the camera's optical frame.

A gate is annotated when its centre lies in the lens's valid field and at least
``MIN_VISIBLE_RAYS`` of its frame's rays reach the camera unoccluded.

Scene labels, by construction: ``single`` one gate fully in the image at 1.5-8 m;
``multiple`` 2-4 gates; ``occlusion`` a panel covers 15-80 % of the main gate's frame;
``partial`` the gate's outline or centre leaves the image; ``far`` main gate > 8 m;
``close`` main gate < 1.5 m.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import cv2
import numpy as np

SCENES = ("single", "multiple", "occlusion", "partial", "far", "close")
GATE_INNER_M = 1.5
GATE_OUTER_M = GATE_INNER_M * 1.5  # bar = outer / 6  =>  inner = 2/3 outer
GATE_BAR_M = GATE_OUTER_M / 6.0
LEG_W_M = 0.06
MIN_VISIBLE_RAYS = 12
HALL = (36.0, 24.0, 7.0)  # length x, width y, height z (m)

NAVY = np.array([0.07, 0.10, 0.30], np.float32)
WHITE = np.array([0.92, 0.92, 0.90], np.float32)


# ----------------------------------------------------------------------------- scene


@dataclass
class Panel:
    """A vertical rectangle-ish sprite: centre, yaw of its normal, size and a kind."""

    center: np.ndarray  # (3,) world, m
    yaw: float  # of the panel normal, rad
    width: float
    height: float
    kind: str  # "gate", "occluder", "person", "piece", "box"
    color: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    seed: int = 0


@dataclass
class Scene:
    label: str
    drone_position: np.ndarray  # (3,)
    drone_ypr: np.ndarray  # (3,) yaw, pitch, roll (rad)
    panels: list  # list[Panel]; gates first
    num_gates: int
    light: dict
    room: dict


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- textures


def _hash01(*ints) -> np.ndarray:
    """A cheap deterministic hash of integer arrays to [0, 1)."""
    h = np.uint32(2166136261)
    for v in ints:
        h = (h ^ np.asarray(v).astype(np.int64).astype(np.uint32)) * np.uint32(16777619)
        h = h ^ (h >> np.uint32(13))
    return (h & np.uint32(0xFFFFFF)).astype(np.float32) / np.float32(0x1000000)


def _floor_color(px, py, room):
    tile = room["floor_tile"]
    ix, iy = np.floor(px / tile), np.floor(py / tile)
    base = room["floor"] * (0.85 + 0.3 * _hash01(ix, iy, room["seed"]))[:, None]
    fx, fy = px / tile - ix, py / tile - iy
    seam = (np.minimum(np.minimum(fx, 1 - fx), np.minimum(fy, 1 - fy)) * tile) < 0.02
    col = np.where(seam[:, None], base * 0.6, base)
    # painted tape lines along the hall
    tape = np.abs(((py + room["tape_off"]) % room["tape_every"]) - 0.0) < 0.05
    col = np.where(tape[:, None], room["tape"], col)
    stains = 0.9 + 0.1 * np.sin(px * 0.7 + room["seed"]) * np.sin(py * 0.9)
    return col * stains[:, None]


def _ceiling_color(px, py, room):
    col = np.broadcast_to(room["ceiling"], (px.shape[0], 3)).copy()
    beam = (np.abs((px % 3.0) - 1.5) < 0.12) | (np.abs((py % 4.0) - 2.0) < 0.08)
    col[beam] *= 0.45
    lx, ly = (px % room["light_dx"]) / room["light_dx"], (py % 4.0) / 4.0
    lamp = (np.abs(lx - 0.5) < 0.06) & (np.abs(ly - 0.5) < 0.25)
    col[lamp] = 3.0
    sky = (np.abs(py) < 2.0) & (np.abs((px % 8.0) - 4.0) < 1.2)
    col[sky & ~beam] = np.array([1.6, 1.7, 1.9], np.float32)
    return col


def _wall_color(u, z, wall_id, room):
    """``u``: horizontal coordinate along the wall, ``z``: height."""
    base = room["walls"][wall_id]
    col = np.broadcast_to(base, (u.shape[0], 3)).copy()
    panel = np.floor(u / 1.2)
    col *= (0.9 + 0.15 * _hash01(panel, wall_id, room["seed"]))[:, None]
    seam = np.abs(u / 1.2 - panel - 0.5) > 0.48
    col[seam] *= 0.7
    low = z < 1.0
    col[low] = room["dado"]
    win = (z > 4.0) & (z < 5.8) & (np.abs((u % 5.0) - 2.5) < 1.4)
    col[win] = np.array([1.5, 1.55, 1.7], np.float32)
    # equipment / tables against the walls: boxes from hashed slots
    slot = np.floor(u / 2.5)
    has = _hash01(slot, wall_id, room["seed"] + 3) < 0.45
    hgt = 0.6 + 1.4 * _hash01(slot, wall_id, room["seed"] + 5)
    box = has & (z < hgt) & (np.abs(u / 2.5 - slot - 0.5) < 0.35)
    tint = _hash01(slot, wall_id, room["seed"] + 9)
    boxcol = np.stack([0.25 + 0.5 * tint, 0.25 + 0.3 * (1 - tint), 0.2 + 0.2 * tint], -1)
    col[box] = boxcol[box].astype(np.float32)
    return col


def _gate_color(a, b, rng_seed):
    """Colour of gate-frame points at local coords ``a`` (along, m) and ``b`` (up, m)."""
    half = GATE_OUTER_M / 2
    col = np.broadcast_to(NAVY, (a.shape[0], 3)).copy()
    aa, bb = np.abs(a), np.abs(b)
    corner = (aa > half - GATE_BAR_M) & (bb > half - GATE_BAR_M)
    n_check = 4
    cell = GATE_BAR_M / n_check
    ci = np.floor((a + half) / cell)
    cj = np.floor((b + half) / cell)
    check = corner & (((ci + cj) % 2) == 0)
    col[check] = WHITE
    # lettering: a 3x5 block font, letters hashed from their slot, on the bars' mid-line
    on_bar = ~corner
    along = np.where(bb > half - GATE_BAR_M, a, b)  # horizontal bars run along a
    across = np.where(bb > half - GATE_BAR_M, bb - (half - GATE_BAR_M / 2), aa - (half - GATE_BAR_M / 2))
    letter_w, letter_h = 0.11, 0.15
    slot = np.floor(along / letter_w)
    fx = np.floor((along / letter_w - slot) * 4)  # 0..3, column 3 = spacing
    fy = np.floor((across / letter_h + 0.5) * 5)  # 0..4 inside the letter band
    inside = (np.abs(across) < letter_h / 2) & (fx < 3) & (np.abs(along) < half - GATE_BAR_M - 0.05)
    bit = _hash01(slot, fx, fy, rng_seed) < 0.55
    col[on_bar & inside & bit] = WHITE
    return col


# ----------------------------------------------------------------------------- rendering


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
    for sel, fn in ((np.nonzero(is_z & ~up)[0], _floor_color), (np.nonzero(is_z & up)[0], _ceiling_color)):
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
        col[sel] = _wall_color(u, z, wall_id, room) * shade[:, None]
    return t, col


def _panel_hit(origin, dirs, panel: Panel, light):
    """(indices of rays, t, colour) where the rays (``(3, M)``) hit the panel's shape."""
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
    elif panel.kind == "person":
        w, h = panel.width, panel.height
        body = ((a / (w / 2)) ** 2 + ((b + 0.1 * h) / (0.42 * h)) ** 2) < 1.0
        head = (a**2 + (b - 0.38 * h) ** 2) < (0.11 * h) ** 2
        shape = body | head
    else:  # occluder, box, gate piece
        shape = (np.abs(a) <= panel.width / 2) & (np.abs(b) <= panel.height / 2)
    hit = np.nonzero(ok & shape)[0]
    idx, t, a, b = idx[hit], t[hit], a[hit], b[hit]
    if panel.kind == "gate":
        col = _gate_color(a, b, panel.seed)
        col[np.abs(b) > half] = np.array([0.55, 0.55, 0.58], np.float32)  # legs
    elif panel.kind == "piece":  # a loose bar of a gate: navy, lettering, a checker end
        col = _gate_color(a * (GATE_OUTER_M / max(panel.width, 1e-3)) * 0.5, np.full_like(b, half - GATE_BAR_M / 2), panel.seed)
    elif panel.kind == "person":
        col = np.broadcast_to(panel.color, (a.shape[0], 3)).copy()
        col[b > 0.27 * panel.height] = np.array([0.75, 0.58, 0.45], np.float32)
        col[b < -0.2 * panel.height] *= 0.5
    else:
        stripes = (np.floor((a + b * 0.3) / 0.15) % 2) == 0
        col = np.broadcast_to(panel.color, (a.shape[0], 3)).copy()
        col[stripes] *= 0.7
    lam = light["ambient"] + light["diffuse"] * abs(float(normal @ light["dir"]))
    return idx, t, col * np.float32(lam)


def render(scene: Scene, rays_cam: np.ndarray, cam_to_world: np.ndarray, cam_origin: np.ndarray):
    """Ray-cast a scene.

    Args:
      scene: the scene.
      rays_cam: ``(3, M)`` unit rays in the optical frame (float32), one column a ray.
      cam_to_world: ``(3, 3)`` rotation optical frame -> world.
      cam_origin: ``(3,)`` camera centre in the world.

    Returns:
      ``(colour (M, 3) float32 linear, visible (num_gates,) int, total (num_gates,) int)``:
      for each gate the rays that see its frame, and those that would without occluders.
    """
    dirs = cam_to_world.astype(np.float32) @ rays_cam
    origin = cam_origin.astype(np.float32)
    t_best, col = _room_hit(origin, dirs, scene.room)
    owner = np.full(dirs.shape[1], -1, np.int32)
    total = np.zeros(scene.num_gates, np.int64)
    for k, panel in enumerate(scene.panels):
        idx, t, c = _panel_hit(origin, dirs, panel, scene.light)
        front = t < t_best[idx]
        if k < scene.num_gates:
            total[k] = int(front.sum())  # gates come first: nothing but the room is drawn yet
        idx, t, c = idx[front], t[front], c[front]
        t_best[idx] = t
        col[idx] = c
        owner[idx] = k
    visible = np.bincount(owner[owner >= 0], minlength=len(scene.panels))[: scene.num_gates]
    return col, visible, total


# ----------------------------------------------------------------------------- sampling


class _Geometry:
    """The camera model (``gatejax.fisheye``) as numpy in and out, for one camera."""

    def __init__(self, camera, supersample: int):
        import jax
        import jax.numpy as jnp

        from gatejax import fisheye

        self.fisheye = fisheye
        self.camera = camera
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


def _wrap_half_pi(a: float) -> float:
    """Wrap an angle to (-pi/2, pi/2] (a gate looks the same from both sides)."""
    return float(-((-a + math.pi / 2) % math.pi - math.pi / 2))


def _room(rng) -> dict:
    grey = rng.uniform(0.35, 0.65)
    tint = rng.uniform(-0.05, 0.05, 3)
    return {
        "size": HALL,
        "seed": int(rng.integers(1 << 20)),
        "floor": np.clip(np.array([grey, grey, grey * 0.97]) + tint, 0, 1).astype(np.float32),
        "floor_tile": float(rng.choice([0.5, 1.0, 1.2])),
        "tape": np.array(rng.choice([[0.9, 0.8, 0.1], [0.85, 0.85, 0.85], [0.8, 0.2, 0.15]]), np.float32),
        "tape_every": float(rng.uniform(3.0, 7.0)),
        "tape_off": float(rng.uniform(0, 7.0)),
        "ceiling": np.full(3, rng.uniform(0.15, 0.35), np.float32),
        "light_dx": float(rng.uniform(2.0, 4.0)),
        "walls": [
            np.clip(rng.uniform(0.45, 0.75) + rng.uniform(-0.06, 0.06, 3), 0, 1).astype(np.float32)
            for _ in range(4)
        ],
        "dado": np.clip(rng.uniform(0.15, 0.45, 3), 0, 1).astype(np.float32),
    }


def _light(rng) -> dict:
    az, el = rng.uniform(0, 2 * math.pi), rng.uniform(0.2, 1.2)
    return {
        "dir": np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)], np.float32),
        "ambient": float(rng.uniform(0.55, 0.85)),
        "diffuse": float(rng.uniform(0.2, 0.6)),
    }


@dataclass
class _Placement:
    """A gate placed by its image position: helpers for the sampler."""

    geo: _Geometry
    origin: np.ndarray
    cam_to_world: np.ndarray
    drone_yaw: float

    def world(self, px, distance):
        p_cam, valid = self.geo.backproject(np.asarray(px)[None], np.asarray([distance]))
        return self.origin + self.cam_to_world @ p_cam[0], bool(valid[0])

    def to_cam(self, p_world):
        return self.cam_to_world.T @ (np.asarray(p_world) - self.origin)

    def outline_px(self, center, yaw, n=24):
        along = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        h = GATE_OUTER_M / 2
        s = np.linspace(-h, h, n)
        pts = np.concatenate(
            [
                center + s[:, None] * along + h * up,
                center + s[:, None] * along - h * up,
                center + h * along + s[:, None] * up,
                center - h * along + s[:, None] * up,
            ]
        )
        p_cam = (pts - self.origin) @ self.cam_to_world
        px, valid = self.geo.project(p_cam)
        return px, valid & (p_cam[:, 2] > 0)


def _inside(px, size, margin=0.0) -> np.ndarray:
    w, h = size
    return (px[..., 0] >= margin) & (px[..., 0] <= w - 1 - margin) & (px[..., 1] >= margin) & (px[..., 1] <= h - 1 - margin)


def _sample_gate(rng, pl: _Placement, size, dist_range, where: str, yaw_max=1.1):
    """Place a gate whose centre appears at a sampled pixel; None when no placement fits."""
    w, h = size
    lx, ly, _ = HALL
    for _ in range(40):
        d = rng.uniform(*dist_range)
        if where == "inside":
            px = np.array([rng.uniform(0.12 * w, 0.88 * w), rng.uniform(0.12 * h, 0.88 * h)])
        elif where == "anywhere":
            px = np.array([rng.uniform(0.02 * w, 0.98 * w), rng.uniform(0.02 * h, 0.98 * h)])
        else:  # "edge": centre near or beyond a border
            side = rng.integers(4)
            t = rng.uniform(0.1, 0.9)
            out = rng.uniform(-0.12, 0.25)  # fraction of the size beyond the border
            px = {
                0: np.array([-out * w, t * h]),
                1: np.array([(1 + out) * w - 1, t * h]),
                2: np.array([t * w, -out * h]),
                3: np.array([t * w, (1 + out) * h - 1]),
            }[int(side)]
        center, ok = pl.world(px, d)
        if not ok:
            continue
        if not (1.15 <= center[2] <= 3.3):
            continue
        if abs(center[0]) > lx / 2 - 1.5 or abs(center[1]) > ly / 2 - 1.5:
            continue
        # the gate's normal: the drone's heading turned by up to yaw_max either way
        return center, pl.drone_yaw + rng.uniform(-yaw_max, yaw_max)
    return None


def _hides(origin, center, radius, target, target_radius) -> bool:
    """Whether a sphere (center, radius) in front of ``target`` may cover part of it."""
    a, b = center - origin, target - origin
    da, db = np.linalg.norm(a), np.linalg.norm(b)
    if da - radius > db:
        return False
    ang = math.acos(float(np.clip(a @ b / (da * db + 1e-9), -1, 1)))
    ra = math.asin(min(1.0, radius / max(da, 1e-6)))
    rb = math.asin(min(1.0, target_radius / max(db, 1e-6)))
    return ang < ra + rb


def sample_scene(rng: np.random.Generator, label: str, geo: _Geometry):
    """Sample a scene with the given label; returns (scene, placement) or None to retry."""
    size = geo.camera.size
    lx, ly, _ = HALL
    pos = np.array([rng.uniform(-lx / 2 + 4, lx / 2 - 4), rng.uniform(-ly / 2 + 4, ly / 2 - 4), rng.uniform(0.8, 2.4)])
    ypr = np.array([rng.uniform(-math.pi, math.pi), rng.uniform(-0.15, 0.12), rng.uniform(-0.12, 0.12)])
    _, cam_to_world, origin = geo.camera_pose(pos, ypr)
    pl = _Placement(geo, origin, cam_to_world, float(ypr[0]))

    gates = []
    if label == "single":
        g = _sample_gate(rng, pl, size, (1.5, 8.0), "inside")
        if g is None:
            return None
        px, valid = pl.outline_px(*g)
        if not (valid.all() and _inside(px, size).all()):
            return None
        gates.append(g)
    elif label == "multiple":
        for _ in range(int(rng.integers(2, 5))):
            g = _sample_gate(rng, pl, size, (2.0, 10.0), "anywhere")
            if g is not None and all(np.linalg.norm(g[0] - o[0]) > GATE_OUTER_M * 1.1 for o in gates):
                gates.append(g)
        if len(gates) < 2:
            return None
    elif label == "occlusion":
        g = _sample_gate(rng, pl, size, (2.0, 7.0), "inside", yaw_max=0.8)
        if g is None:
            return None
        gates.append(g)
    elif label == "partial":
        g = _sample_gate(rng, pl, size, (1.5, 6.0), "edge")
        if g is None:
            return None
        px, valid = pl.outline_px(*g)
        seen = valid & _inside(px, size)
        if seen.all() or seen.sum() < 3:  # must leave the image, and still show some frame
            return None
        gates.append(g)
    elif label == "far":
        g = _sample_gate(rng, pl, size, (8.0, 14.0), "inside")
        if g is None:
            return None
        gates.append(g)
    elif label == "close":
        g = _sample_gate(rng, pl, size, (0.7, 1.5), "inside", yaw_max=0.9)
        if g is None:
            return None
        gates.append(g)
    else:
        raise ValueError(f"unknown scene label {label!r}; expected one of {SCENES}")

    # a second, unrelated gate elsewhere now and then (it may be out of view)
    if label not in ("single", "multiple") and rng.random() < 0.3:
        g = _sample_gate(rng, pl, size, (3.0, 12.0), "anywhere")
        if g is not None and np.linalg.norm(g[0] - gates[0][0]) > 3.0:
            gates.append(g)

    panels = [
        Panel(center=c, yaw=yaw, width=GATE_OUTER_M, height=GATE_OUTER_M, kind="gate", seed=int(rng.integers(1 << 20)))
        for c, yaw in gates
    ]
    if label == "occlusion":
        c0 = gates[0][0]
        frac = rng.uniform(0.3, 0.7)
        to_g = c0 - origin
        side = np.cross(to_g, [0, 0, 1.0])
        side /= np.linalg.norm(side) + 1e-9
        scale = frac  # the panel's apparent size shrinks toward the camera
        shift = rng.uniform(-0.75, 0.75) * GATE_OUTER_M * scale
        center = origin + frac * to_g + side * shift + np.array([0, 0, rng.uniform(-0.6, 0.6) * scale])
        width = rng.uniform(0.5, 1.3) * GATE_OUTER_M * scale
        height = rng.uniform(0.5, 1.5) * GATE_OUTER_M * scale
        kind = "person" if rng.random() < 0.35 else "occluder"
        if kind == "person":  # human proportions
            width = 0.3 * height
        panels.append(
            Panel(
                center=center,
                yaw=math.atan2(-to_g[1], -to_g[0]),
                width=width,
                height=height,
                kind=kind,
                color=rng.uniform(0.1, 0.9, 3).astype(np.float32),
            )
        )
    # distractors: people, loose gate pieces, boxes, placed anywhere in the hall
    for _ in range(int(rng.integers(0, 4))):
        kind = str(rng.choice(["person", "piece", "box"]))
        center = np.array([rng.uniform(-lx / 2 + 1, lx / 2 - 1), rng.uniform(-ly / 2 + 1, ly / 2 - 1), 0.0])
        if np.linalg.norm(center[:2] - origin[:2]) < 1.5:
            continue
        if kind == "person":
            w, h = rng.uniform(0.4, 0.6), rng.uniform(1.5, 1.9)
        elif kind == "piece":
            w, h = rng.uniform(0.5, GATE_OUTER_M), GATE_BAR_M
        else:
            w, h = rng.uniform(0.5, 1.5), rng.uniform(0.4, 1.2)
        center[2] = h / 2 if kind != "piece" else rng.uniform(0.2, 2.5)
        if _hides(origin, center, math.hypot(w, h) / 2, gates[0][0], GATE_OUTER_M * 0.75):
            continue  # it would hide the main gate: only the occlusion label's occluder may
        panels.append(
            Panel(
                center=center,
                yaw=float(rng.uniform(-math.pi, math.pi)),
                width=w,
                height=h,
                kind=kind,
                color=rng.uniform(0.1, 0.9, 3).astype(np.float32),
                seed=int(rng.integers(1 << 20)),
            )
        )
    scene = Scene(
        label=label,
        drone_position=pos,
        drone_ypr=ypr,
        panels=panels,
        num_gates=len(gates),
        light=_light(rng),
        room=_room(rng),
    )
    return scene, pl


def _response(rng: np.random.Generator) -> dict:
    """Camera response of one shot (or one flight): exposure, white balance, vignette, tone."""
    return {
        "gain": rng.uniform(0.55, 1.35),
        "wb": rng.uniform(0.85, 1.15, 3).astype(np.float32),
        "vignette": rng.uniform(0.0, 0.35),
        "gamma": rng.uniform(1.6, 2.6),
        "contrast": rng.uniform(0.75, 1.25),
        "offset": rng.uniform(-0.08, 0.08),
    }


def _finish(img_lin: np.ndarray, rng: np.random.Generator, response: dict | None = None) -> np.ndarray:
    """Camera effects on a linear (H, W, 3) image: the response (drawn from ``rng`` unless
    given), then this frame's motion blur and sensor noise (always from ``rng``)."""
    h, w, _ = img_lin.shape
    r = _response(rng) if response is None else response
    img = img_lin * (r["gain"] * r["wb"])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    img *= (1.0 - r["vignette"] * r2 / 2)[..., None]
    img = np.clip(img, 0, 1) ** np.float32(1 / r["gamma"])
    img = (img - 0.5) * r["contrast"] + 0.5 + r["offset"]
    if rng.random() < 0.3:  # motion blur along a random direction
        length = int(rng.integers(1, 4))
        k = np.zeros((length * 2 + 1, length * 2 + 1), np.float32)
        ang = rng.uniform(0, math.pi)
        for s in np.linspace(-length, length, 4 * length + 1):
            k[int(round(length + s * math.sin(ang))), int(round(length + s * math.cos(ang)))] = 1.0
        img = cv2.filter2D(img.astype(np.float32), -1, k / k.sum(), borderType=cv2.BORDER_REFLECT)
    img = img + rng.normal(0.0, rng.uniform(0.005, 0.03), img.shape).astype(np.float32)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def render_sample(index: int, seed: int, label: str, geo: _Geometry, supersample: int):
    """Render sample ``index`` of the set with ``seed``: (RGB uint8 image, gate records)."""
    from gatejax.data.audr import gate_record

    rng = np.random.default_rng([seed, index])
    width, height = geo.camera.size
    s = supersample
    for _attempt in range(200):
        sampled = sample_scene(rng, label, geo)
        if sampled is None:
            continue
        scene, pl = sampled
        col, visible, total = render(scene, geo.rays, pl.cam_to_world, pl.origin)
        gates = []
        for k in range(scene.num_gates):
            center, yaw = scene.panels[k].center, scene.panels[k].yaw
            p_cam = pl.to_cam(center)
            px, valid = geo.project(p_cam[None])
            if not bool(valid[0]) or visible[k] < MIN_VISIBLE_RAYS:
                continue
            gates.append((k, p_cam, px[0], yaw))
        main_visible = len(gates) > 0 and gates[0][0] == 0
        if not main_visible:
            continue
        if label == "occlusion":
            occluded = 1.0 - visible[0] / max(total[0], 1)
            if not (0.15 <= occluded <= 0.8):
                continue
        elif label in ("single", "far", "close", "partial") and visible[0] < 0.9 * total[0]:
            continue  # a distractor hides the gate: not what the label says
        if label == "multiple" and len(gates) < 2:
            continue
        if label == "single" and len(gates) != 1:
            continue
        records = []
        for k, p_cam, c_px, yaw in gates:
            out_px, out_valid = pl.outline_px(scene.panels[k].center, yaw)
            pts = out_px[out_valid]
            bbox = (
                float(np.clip(pts[:, 0].min(), 0, width - 1)),
                float(np.clip(pts[:, 1].min(), 0, height - 1)),
                float(np.clip(pts[:, 0].max(), 0, width - 1)),
                float(np.clip(pts[:, 1].max(), 0, height - 1)),
            )
            yaw_rel = _wrap_half_pi(yaw - pl.drone_yaw)
            records.append(gate_record(c_px, float(np.linalg.norm(p_cam)), yaw_rel, bbox, p_cam))
        # box filter over each pixel's s x s rays (INTER_AREA is exactly that for integer s)
        img = cv2.resize(col.reshape(height * s, width * s, 3), (width, height), interpolation=cv2.INTER_AREA)
        return _finish(img, rng), records
    raise RuntimeError(f"could not sample a {label!r} scene for sample {index} (seed {seed})")


def scene_labels(samples: int, seed: int) -> list[str]:
    """Balanced scene labels: each label equally often, in a seeded order."""
    labels = [SCENES[i % len(SCENES)] for i in range(samples)]
    order = np.random.default_rng([seed, 11]).permutation(samples)
    return [labels[i] for i in order]


# ----------------------------------------------------------------------------- generation

_WORKER: dict = {}


def _worker_init(camera_dict: dict, supersample: int) -> None:
    from gatejax import fisheye

    camera = fisheye.camera_from_dict(camera_dict)
    _WORKER["geo"] = _Geometry(camera, supersample)
    _WORKER["s"] = supersample


def _worker_render(job):
    root, index, seed, label = job
    from gatejax.data.audr import write_image

    img, records = render_sample(index, seed, label, _WORKER["geo"], _WORKER["s"])
    name = f"{index:06d}.png"
    write_image(root, name, img)
    return index, {"image": name, "annotations": records, "scene": label}


def generate_dataset(
    out_dir,
    samples: int,
    seed: int,
    size: tuple[int, int] = (160, 120),
    supersample: int = 2,
    workers: int | None = None,
    progress: bool = True,
    camera=None,
) -> None:
    """Render ``samples`` scenes with ``seed`` into ``out_dir`` in the AU-DR format.

    The output depends only on ``(samples, seed, size, supersample, camera)``: every
    sample draws from its own generator ``default_rng([seed, index])``, so the number of
    worker processes does not change a byte.
    """
    import multiprocessing as mp
    from pathlib import Path

    from gatejax import fisheye
    from gatejax.data import audr

    if samples <= 0:
        raise ValueError(f"samples must be positive, got {samples}")
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    camera = fisheye.authors_camera(size) if camera is None else fisheye.scaled(camera, size)
    root = Path(out_dir)
    (root / audr.IMAGES).mkdir(parents=True, exist_ok=True)
    labels = scene_labels(samples, seed)
    jobs = [(str(root), i, seed, labels[i]) for i in range(samples)]
    workers = workers or min(os.cpu_count() or 1, samples)
    cam_dict = fisheye.camera_to_dict(camera)
    results = [None] * samples
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=samples, desc=f"rendering {root.name}", unit="img")
    if workers == 1:
        _worker_init(cam_dict, supersample)
        it = map(_worker_render, jobs)
        pool = None
    else:
        pool = mp.get_context("spawn").Pool(workers, _worker_init, (cam_dict, supersample))
        it = pool.imap_unordered(_worker_render, jobs, chunksize=16)
    try:
        for i, rec in it:
            results[i] = rec
            if bar is not None:
                bar.update(1)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if bar is not None:
            bar.close()
    audr.write_index(root, results, audr.split_indices(samples, seed), camera)


class ViewRenderer:
    """Render the hall with gates at given world poses from given drone poses (e.g. a flight).

    ``render(drone_position_m, drone_ypr_rad, gates, seed)`` -> RGB uint8 ``(H, W, 3)``,
    where ``gates`` is a sequence of ``(center_xyz_m, normal_yaw_rad)`` in the world frame
    (gate centre height above the floor = its z). ``seed`` draws the room textures, lighting
    and camera effects; keep it fixed along a flight for a steady scene (noise still varies
    with ``frame``).
    """

    def __init__(self, camera, supersample: int = 2):
        self.geo = _Geometry(camera, supersample)
        self.supersample = supersample

    def render(self, drone_position_m, drone_ypr_rad, gates, seed: int = 0, frame: int = 0, distractors=()):
        scene_rng = np.random.default_rng([seed, 1])
        room, light = _room(scene_rng), _light(scene_rng)
        panels = [
            Panel(center=np.asarray(c, np.float64), yaw=float(y), width=GATE_OUTER_M, height=GATE_OUTER_M, kind="gate", seed=k)
            for k, (c, y) in enumerate(gates)
        ]
        panels += list(distractors)
        scene = Scene("flight", np.asarray(drone_position_m), np.asarray(drone_ypr_rad), panels, len(gates), light, room)
        _, cam_to_world, origin = self.geo.camera_pose(scene.drone_position, scene.drone_ypr)
        col, _, _ = render(scene, self.geo.rays, cam_to_world, origin)
        width, height = self.geo.camera.size
        s = self.supersample
        img = cv2.resize(col.reshape(height * s, width * s, 3), (width, height), interpolation=cv2.INTER_AREA)
        # one camera response for the whole flight; blur and noise per frame
        response = _response(np.random.default_rng([seed, 2]))
        return _finish(img, np.random.default_rng([seed, 3, frame]), response)
