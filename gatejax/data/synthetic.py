"""Synthetic fisheye racing-gate scenes, rendered by ray casting, written in the AU-DR format.

The renderer is three modules: :mod:`gatejax.data.scenes` (the hall, gates, distractors
and the scene sampler), :mod:`gatejax.data.raycast` (the camera's rays and the ray caster)
and :mod:`gatejax.data.shading` (surface colours and the camera response). This module
renders labelled samples and writes datasets (:func:`generate_dataset`), and renders given
poses (:class:`ViewRenderer`); it re-exports the public names of the other three.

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

import os

import cv2
import numpy as np

from gatejax.data.raycast import Geometry, render
from gatejax.data.scenes import (
    GATE_BAR_M,
    GATE_INNER_M,
    GATE_OUTER_M,
    HALL,
    LEG_W_M,
    MIN_VISIBLE_RAYS,
    SCENES,
    Panel,
    Placement,
    Scene,
    sample_light,
    sample_room,
    sample_scene,
    scene_labels,
    wrap_half_pi,
)
from gatejax.data.shading import NAVY, WHITE, camera_response, finish

__all__ = [
    "GATE_BAR_M", "GATE_INNER_M", "GATE_OUTER_M", "HALL", "LEG_W_M", "MIN_VISIBLE_RAYS", "NAVY",
    "SCENES", "WHITE", "Geometry", "Panel", "Placement", "Scene", "ViewRenderer", "camera_response",
    "finish", "generate_dataset", "render", "render_sample", "sample_light", "sample_room",
    "sample_scene", "scene_labels", "wrap_half_pi",
]

_Geometry = Geometry  # the name before the split


def render_sample(index: int, seed: int, label: str, geo: Geometry, supersample: int):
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
            yaw_rel = wrap_half_pi(yaw - pl.drone_yaw)
            records.append(gate_record(c_px, float(np.linalg.norm(p_cam)), yaw_rel, bbox, p_cam))
        # box filter over each pixel's s x s rays (INTER_AREA is exactly that for integer s)
        img = cv2.resize(col.reshape(height * s, width * s, 3), (width, height), interpolation=cv2.INTER_AREA)
        return finish(img, rng), records
    raise RuntimeError(f"could not sample a {label!r} scene for sample {index} (seed {seed})")


# ----------------------------------------------------------------------------- generation

_WORKER: dict = {}


def _worker_init(camera_dict: dict, supersample: int) -> None:
    from gatejax import fisheye

    camera = fisheye.camera_from_dict(camera_dict)
    _WORKER["geo"] = Geometry(camera, supersample)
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
        self.geo = Geometry(camera, supersample)
        self.supersample = supersample

    def render(self, drone_position_m, drone_ypr_rad, gates, seed: int = 0, frame: int = 0, distractors=()):
        scene_rng = np.random.default_rng([seed, 1])
        room, light = sample_room(scene_rng), sample_light(scene_rng)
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
        response = camera_response(np.random.default_rng([seed, 2]))
        return finish(img, np.random.default_rng([seed, 3, frame]), response)
