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
from dataclasses import dataclass

import cv2
import numpy as np

from gatejax.data.raycast import Geometry, Hits, render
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
    "SCENES", "WHITE", "Geometry", "Hits", "Panel", "Placement", "Scene", "View", "ViewRenderer",
    "annotate", "camera_response", "finish", "generate_dataset", "render", "render_sample",
    "sample_light", "sample_room", "sample_scene", "sample_view", "scene_labels", "wrap_half_pi",
]

_Geometry = Geometry  # the name before the split


def annotate(scene: Scene, pl: Placement, hits: Hits) -> list[tuple[int, dict]]:
    """The annotated gates of a rendered scene: ``(panel index, gate record)``, in panel order.

    A gate is annotated when its centre projects inside the lens's valid field and at least
    ``MIN_VISIBLE_RAYS`` rays see its frame; the record (``audr.gate_record``) holds the
    labels described in this module's docstring, from the 3-D geometry.
    """
    from gatejax.data.audr import gate_record

    width, height = pl.geo.camera.size
    out = []
    for k in range(scene.num_gates):
        center, yaw = scene.panels[k].center, scene.panels[k].yaw
        p_cam = pl.to_cam(center)
        px, valid = pl.geo.project(p_cam[None])
        if not bool(valid[0]) or hits.visible[k] < MIN_VISIBLE_RAYS:
            continue
        out_px, out_valid = pl.outline_px(center, yaw)
        pts = out_px[out_valid]
        bbox = (
            float(np.clip(pts[:, 0].min(), 0, width - 1)),
            float(np.clip(pts[:, 1].min(), 0, height - 1)),
            float(np.clip(pts[:, 0].max(), 0, width - 1)),
            float(np.clip(pts[:, 1].max(), 0, height - 1)),
        )
        yaw_rel = wrap_half_pi(yaw - pl.drone_yaw)
        out.append((k, gate_record(px[0], float(np.linalg.norm(p_cam)), yaw_rel, bbox, p_cam)))
    return out


@dataclass
class View:
    """An accepted sample before the camera response: what :func:`render_sample` writes."""

    scene: Scene
    placement: Placement
    hits: Hits  # at the supersampled resolution
    gates: list  # [(panel index, gate record)] of the annotated gates, the main gate first
    occluded: float  # fraction of the main gate's frame that other panels hide


def sample_view(rng: np.random.Generator, label: str, geo: Geometry, attempts: int = 200) -> View | None:
    """Sample and ray-cast scenes with ``label`` until one holds what the label says.

    The main gate (panel 0) must be annotated; ``occlusion``: 15-80 % of its frame hidden;
    ``single``, ``far``, ``close``, ``partial``: at most 10 % hidden; ``single``: the only
    annotated gate; ``multiple``: at least two. None after ``attempts`` tries.
    """
    for _attempt in range(attempts):
        sampled = sample_scene(rng, label, geo)
        if sampled is None:
            continue
        scene, pl = sampled
        hits = render(scene, geo.rays, pl.cam_to_world, pl.origin)
        gates = annotate(scene, pl, hits)
        if not gates or gates[0][0] != 0:
            continue
        occluded = 1.0 - hits.visible[0] / max(hits.total[0], 1)
        if label == "occlusion":
            if not (0.15 <= occluded <= 0.8):
                continue
        elif label in ("single", "far", "close", "partial") and occluded > 0.1:
            continue  # a distractor hides the gate: not what the label says
        if label == "multiple" and len(gates) < 2:
            continue
        if label == "single" and len(gates) != 1:
            continue
        return View(scene, pl, hits, gates, float(occluded))
    return None


def _downsample(colour: np.ndarray, geo: Geometry) -> np.ndarray:
    """Each pixel the mean of its ``s x s`` rays (INTER_AREA is exactly that for integer s)."""
    width, height = geo.camera.size
    s = geo.supersample
    return cv2.resize(colour.reshape(height * s, width * s, 3), (width, height), interpolation=cv2.INTER_AREA)


def render_sample(index: int, seed: int, label: str, geo: Geometry):
    """Render sample ``index`` of the set with ``seed``: (RGB uint8 image, gate records)."""
    rng = np.random.default_rng([seed, index])
    view = sample_view(rng, label, geo)
    if view is None:
        raise RuntimeError(f"could not sample a {label!r} scene for sample {index} (seed {seed})")
    return finish(_downsample(view.hits.colour, geo), rng), [rec for _, rec in view.gates]


# ----------------------------------------------------------------------------- generation

_WORKER: dict = {}


def _worker_init(camera_dict: dict, supersample: int) -> None:
    from gatejax import fisheye

    camera = fisheye.camera_from_dict(camera_dict)
    _WORKER["geo"] = Geometry(camera, supersample)


def _worker_render(job):
    root, index, seed, label = job
    from gatejax.data.audr import write_image

    img, records = render_sample(index, seed, label, _WORKER["geo"])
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
    worker processes does not change a byte. ``camera`` (default: the authors'
    calibration) may have any size; it is scaled to ``size`` by ``fisheye.scaled``'s
    default (nearest) convention and written as ``camera.json``; the labels are projections
    through that very camera.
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
    with ``frame``). :meth:`layers` gives what the rays hit and the gates' labels.
    """

    def __init__(self, camera, supersample: int = 2):
        self.geo = Geometry(camera, supersample)
        self.supersample = supersample

    def _scene(self, drone_position_m, drone_ypr_rad, gates, seed, distractors):
        scene_rng = np.random.default_rng([seed, 1])
        room, light = sample_room(scene_rng), sample_light(scene_rng)
        panels = [
            Panel(center=np.asarray(c, np.float64), yaw=float(y), width=GATE_OUTER_M, height=GATE_OUTER_M, kind="gate", seed=k)
            for k, (c, y) in enumerate(gates)
        ]
        panels += list(distractors)
        scene = Scene("flight", np.asarray(drone_position_m), np.asarray(drone_ypr_rad), panels, len(gates), light, room)
        _, cam_to_world, origin = self.geo.camera_pose(scene.drone_position, scene.drone_ypr)
        pl = Placement(self.geo, origin, cam_to_world, float(scene.drone_ypr[0]))
        return scene, pl, render(scene, self.geo.rays, cam_to_world, origin)

    def render(self, drone_position_m, drone_ypr_rad, gates, seed: int = 0, frame: int = 0, distractors=()):
        _, _, hits = self._scene(drone_position_m, drone_ypr_rad, gates, seed, distractors)
        img = _downsample(hits.colour, self.geo)
        # one camera response for the whole flight; blur and noise per frame
        response = camera_response(np.random.default_rng([seed, 2]))
        return finish(img, np.random.default_rng([seed, 3, frame]), response)

    def layers(self, drone_position_m, drone_ypr_rad, gates, seed: int = 0, distractors=()):
        """``(hits, records)``: the :class:`~gatejax.data.raycast.Hits` of the view, at the
        supersampled resolution ``(H * s, W * s)``, and the gate record of each gate of
        ``gates`` (None for a gate that would not be annotated)."""
        scene, pl, hits = self._scene(drone_position_m, drone_ypr_rad, gates, seed, distractors)
        records = [None] * len(gates)
        for k, rec in annotate(scene, pl, hits):
            records[k] = rec
        return hits, records
