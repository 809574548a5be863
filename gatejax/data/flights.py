"""An AU-DR-like data regime: frames of rendered flights through gate tracks, in the AU-DR format.

AU-DR's samples are frames of a few flights through one hall, split 60/10/30 at random, so
a test frame has training frames from the same flight a few centimetres away. This module
renders sets of that kind with the project's renderer, and can split them by flight instead:

* :func:`random_track` -- a loop of 4-6 gates (an ellipse with jittered angles, radii,
  heights and yaws) somewhere in the hall, and 0-3 distractors (people, boxes, loose gate
  pieces) outside it;
* :func:`plan` -- ``tracks`` tracks, each in its own hall (room, lights and camera
  response drawn from the track's hall seed), and ``flights`` flights spread over them
  (flight ``i`` on track ``i % tracks``): :func:`gatejax.flight.fly` through the track's
  gates with each waypoint moved by up to 0.4 m across and 0.2 m up or down and turned by
  up to 0.15 rad, at 1.2-2.0 m/s, from 2-4 m before the first gate; every ``every``-th
  frame of the 50 Hz flight is kept (from a random phase);
* :func:`render_frame` -- one frame: the image exactly as
  :meth:`gatejax.data.synthetic.ViewRenderer.render` draws it (same seeds), the gate
  records of :func:`gatejax.data.synthetic.annotate` (the independent-scene generator's
  labels), and a scene label from the labels (:func:`scene_label`);
* :func:`generate_flight_dataset` -- render every planned frame (in worker processes)
  and write the folder (:func:`gatejax.data.audr.write_index`); frames with no annotated
  gate are left out (every AU-DR sample shows a gate).

Splits (:data:`SPLITS`): ``random`` -- :func:`gatejax.data.audr.split_indices`, the 60/10/30
random split of the independent-scene sets and of AU-DR; ``flight`` -- whole flights go to
train, val or test (:func:`group_split`, about 60/10/30 of the frames); ``track`` -- whole
tracks, i.e. halls and gate layouts, are held out.

Besides the AU-DR keys, each sample record holds ``flight`` and ``frame`` (its index in
the 50 Hz flight) and ``drone`` (``position_m``, ``ypr_rad``: the pose it was rendered
from), and ``flights.json`` records the tracks, hall seeds, flights and the split, so the
set can be traced back to its geometry. The output depends only on the arguments of
:func:`generate_flight_dataset` (not on ``workers``).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gatejax import flight as fl
from gatejax.data.raycast import Geometry, render
from gatejax.data.scenes import (GATE_OUTER_M, HALL, SCENES, Panel, Placement, Scene, distractor_size,
                                 sample_light, sample_room)
from gatejax.data.shading import camera_response, finish

SPLITS = ("random", "flight", "track")
FLIGHTS_FILE = "flights.json"
RATE_HZ = 50.0
CLOSE_M, FAR_M = 1.5, 8.0  # the independent-scene labels' distance bounds
OCCLUDED_FRACTION = 0.15  # of the main gate's frame hidden by other panels: "occlusion"
_FRAME_KEY = 1_000_000  # flight i's frame t draws its noise with key i * _FRAME_KEY + t


@dataclass
class Track:
    """Gates ``(G, 4)`` ``[x, y, z, yaw]`` (m, rad; yaw = the direction of flight), the seed
    of its hall (room, lights, camera response) and the distractors standing in it."""

    gates: np.ndarray
    hall_seed: int
    distractors: list = field(default_factory=list)


@dataclass
class PlannedFlight:
    """A flight over track ``track`` and the frames of it that are rendered."""

    index: int
    track: int
    flight: fl.Flight
    frames: np.ndarray  # (K,) indices into the flight's 50 Hz samples
    speed_mps: float


def _inside_hall(points_m: np.ndarray, margin_m: float) -> bool:
    lx, ly, lz = HALL
    p = np.asarray(points_m)
    return bool((np.abs(p[:, 0]) <= lx / 2 - margin_m).all() and (np.abs(p[:, 1]) <= ly / 2 - margin_m).all()
                and (p[:, 2] >= 0.4).all() and (p[:, 2] <= lz - 1.0).all())


def _distractor(rng: np.random.Generator, gates: np.ndarray) -> Panel | None:
    """A person, box or loose gate piece at least 2.5 m outside the track's bounding box."""
    lx, ly, _ = HALL
    lo, hi = gates[:, :2].min(0) - 2.5, gates[:, :2].max(0) + 2.5
    center = np.array([rng.uniform(-lx / 2 + 1, lx / 2 - 1), rng.uniform(-ly / 2 + 1, ly / 2 - 1), 0.0])
    kind = str(rng.choice(["person", "piece", "box"]))
    w, h = distractor_size(rng, kind)
    center[2] = h / 2 if kind != "piece" else rng.uniform(0.2, 2.5)
    color = rng.uniform(0.1, 0.9, 3).astype(np.float32)
    yaw, seed = float(rng.uniform(-math.pi, math.pi)), int(rng.integers(1 << 20))
    if ((center[:2] >= lo) & (center[:2] <= hi)).all():
        return None
    return Panel(center=center, yaw=yaw, width=w, height=h, kind=kind, color=color, seed=seed)


def random_track(rng: np.random.Generator, attempts: int = 200) -> Track:
    """A loop of 4-6 gates at least 3 m apart (module docstring); raises RuntimeError if none fits."""
    lx, ly, _ = HALL
    for _ in range(attempts):
        n = int(rng.integers(4, 7))
        a, b = rng.uniform(4.0, 7.0), rng.uniform(2.5, 4.5)
        center = np.array([rng.uniform(-lx / 2 + a + 5, lx / 2 - a - 5), rng.uniform(-ly / 2 + b + 5, ly / 2 - b - 5)])
        rot = rng.uniform(-math.pi, math.pi)
        t = 2 * math.pi * (np.arange(n) + rng.uniform(-0.2, 0.2, n)) / n
        r = rng.uniform(0.85, 1.1, n)
        local = np.stack([a * r * np.cos(t), b * r * np.sin(t)], -1)
        tangent = np.stack([-a * np.sin(t), b * np.cos(t)], -1)
        c, s = math.cos(rot), math.sin(rot)
        rotm = np.array([[c, -s], [s, c]])
        xy = center + local @ rotm.T
        direction = tangent @ rotm.T
        heading = np.arctan2(direction[:, 1], direction[:, 0]) + rng.uniform(-0.3, 0.3, n)
        gates = np.concatenate([xy, rng.uniform(1.3, 2.4, (n, 1)), heading[:, None]], -1)
        if rng.random() < 0.5:  # clockwise: the reverse order, flown the other way through each gate
            gates = gates[::-1].copy()
            gates[:, 3] += math.pi
        gates[:, 3] = np.angle(np.exp(1j * gates[:, 3]))
        spacing = np.linalg.norm(gates[:, None, :2] - gates[None, :, :2], axis=-1) + np.eye(n) * 1e3
        if spacing.min() < 3.0 or not _inside_hall(gates[:, :3], 4.0):
            continue
        hall_seed = int(rng.integers(1 << 30))
        distractors = [d for d in (_distractor(rng, gates) for _ in range(int(rng.integers(0, 4)))) if d is not None]
        return Track(gates, hall_seed, distractors)
    raise RuntimeError(f"no gate track fitted the hall in {attempts} attempts")


def plan(seed: int, flights: int, tracks: int, every: int = 10,
         laps: int = 1) -> tuple[list[Track], list[PlannedFlight]]:
    """The tracks and flights of a flight set (module docstring); pure function of its arguments."""
    if flights < 1 or tracks < 1:
        raise ValueError(f"need at least one flight and one track, got flights={flights}, tracks={tracks}")
    if tracks > flights:
        raise ValueError(f"tracks ({tracks}) cannot exceed flights ({flights}): every track is flown")
    if every < 1 or laps < 1:
        raise ValueError(f"every and laps must be >= 1, got every={every}, laps={laps}")
    track_list = [random_track(np.random.default_rng([seed, 21, k])) for k in range(tracks)]
    out = []
    for i in range(flights):
        k = i % tracks
        track = track_list[k]
        for attempt in range(50):
            rng = np.random.default_rng([seed, 22, i, attempt])
            flown = track.gates.copy()
            across = np.stack([-np.sin(flown[:, 3]), np.cos(flown[:, 3])], -1)
            flown[:, :2] += across * rng.uniform(-0.4, 0.4, (len(flown), 1))
            flown[:, 2] += rng.uniform(-0.2, 0.2, len(flown))
            flown[:, 3] += rng.uniform(-0.15, 0.15, len(flown))
            speed = float(rng.uniform(1.2, 2.0))
            f = fl.fly(flown, laps=laps, speed_mps=speed, rate_hz=RATE_HZ, lead_in_m=float(rng.uniform(2.0, 4.0)))
            if _inside_hall(f.position_m, 1.0) and _clear_of(f.position_m, track.distractors):
                break
        else:
            raise RuntimeError(f"flight {i} left the hall or hit a distractor in 50 attempts (seed {seed})")
        frames = np.arange(int(rng.integers(every)), len(f.time_s), every)
        out.append(PlannedFlight(i, k, f, frames, speed))
    return track_list, out


def _clear_of(position_m: np.ndarray, distractors, radius_m: float = 1.0) -> bool:
    return all(np.linalg.norm(position_m[:, :2] - d.center[:2], axis=-1).min() > radius_m for d in distractors)


def scene_label(scene: Scene, pl: Placement, hits, gates: list[tuple[int, dict]]) -> str:
    """The scene label of a frame from its annotated ``gates`` (``annotate``'s output), by
    the nearest gate first: ``close`` (< 1.5 m), ``partial`` (its outline or centre leaves
    the image), ``occlusion`` (>= 15 % of its frame hidden), ``far`` (> 8 m), then
    ``multiple`` (two or more annotated gates), else ``single``."""
    k, rec = min(gates, key=lambda g: g[1]["distance"])
    w, h = pl.geo.camera.size
    if rec["distance"] < CLOSE_M:
        return "close"
    px, valid = pl.outline_px(scene.panels[k].center, scene.panels[k].yaw)
    seen = valid & (px[:, 0] >= 0) & (px[:, 0] <= w - 1) & (px[:, 1] >= 0) & (px[:, 1] <= h - 1)
    if not seen.all() or not (0 <= rec["center_x"] <= w - 1 and 0 <= rec["center_y"] <= h - 1):
        return "partial"
    if 1.0 - hits.visible[k] / max(int(hits.total[k]), 1) >= OCCLUDED_FRACTION:
        return "occlusion"
    if rec["distance"] > FAR_M:
        return "far"
    return "multiple" if len(gates) >= 2 else "single"


def render_frame(geo: Geometry, track: Track, position_m, ypr_rad, frame_key: int):
    """``(RGB uint8 (H, W, 3), gate records, scene label or None)`` of one drone pose.

    The image is :meth:`~gatejax.data.synthetic.ViewRenderer.render`'s for
    ``seed=track.hall_seed, frame=frame_key`` and the track's gates and distractors; the
    records are :func:`~gatejax.data.synthetic.annotate`'s; the label is None when no gate
    is annotated.
    """
    from gatejax.data.synthetic import annotate

    scene_rng = np.random.default_rng([track.hall_seed, 1])
    room, light = sample_room(scene_rng), sample_light(scene_rng)
    panels = [Panel(center=np.asarray(g[:3], np.float64), yaw=float(g[3]), width=GATE_OUTER_M, height=GATE_OUTER_M,
                    kind="gate", seed=k) for k, g in enumerate(track.gates)] + list(track.distractors)
    position_m, ypr_rad = np.asarray(position_m, np.float64), np.asarray(ypr_rad, np.float64)
    scene = Scene("flight", position_m, ypr_rad, panels, len(track.gates), light, room)
    _, cam_to_world, origin = geo.camera_pose(position_m, ypr_rad)
    pl = Placement(geo, origin, cam_to_world, float(ypr_rad[0]))
    hits = render(scene, geo.rays, pl.cam_to_world, pl.origin)
    width, height = geo.camera.size
    s = geo.supersample
    linear = cv2.resize(hits.colour.reshape(height * s, width * s, 3), (width, height), interpolation=cv2.INTER_AREA)
    image = finish(linear, np.random.default_rng([track.hall_seed, 3, frame_key]),
                   camera_response(np.random.default_rng([track.hall_seed, 2])))
    gates = annotate(scene, pl, hits)
    label = scene_label(scene, pl, hits, gates) if gates else None
    return image, [rec for _, rec in gates], label


def group_split(groups: np.ndarray, seed: int, fractions=(0.6, 0.1, 0.3)) -> dict[str, np.ndarray]:
    """Train/val/test indices with every group (flight, track) in one split: groups in a
    seeded order fill train up to ``fractions[0]`` of the samples, then val up to
    ``fractions[1]``, the rest is test; each split gets at least one group."""
    groups = np.asarray(groups)
    ids = np.unique(groups)
    if len(ids) < 3:
        raise ValueError(f"a split by group needs at least 3 groups (one per split), got {len(ids)}")
    order = np.random.default_rng([seed, 8]).permutation(ids)
    counts = {g: int(np.count_nonzero(groups == g)) for g in ids}
    n = len(groups)
    want_train, want_val = fractions[0] * n, fractions[1] * n
    assign, n_train, n_val = {}, 0, 0
    for j, g in enumerate(order):
        left = len(order) - j  # groups still to assign, this one included
        if not n_train or (n_train < want_train and left > 2):
            assign[g], n_train = "train", n_train + counts[g]
        elif not n_val or (n_val < want_val and left > 1):
            assign[g], n_val = "val", n_val + counts[g]
        else:
            assign[g] = "test"
    return {name: np.flatnonzero([assign[g] == name for g in groups]).astype(np.int64)
            for name in ("train", "val", "test")}


# ----------------------------------------------------------------------------- writing

_WORKER: dict = {}


def _worker_init(camera_dict: dict, supersample: int, tracks: list) -> None:
    from gatejax import fisheye

    _WORKER["geo"] = Geometry(fisheye.camera_from_dict(camera_dict), supersample)
    _WORKER["tracks"] = tracks


def _worker_render(job):
    root, n, flight, track, frame, position_m, ypr_rad = job
    from gatejax.data.audr import write_image

    image, records, label = render_frame(_WORKER["geo"], _WORKER["tracks"][track], position_m, ypr_rad,
                                         flight * _FRAME_KEY + frame)
    if label is None:
        return n, None
    name = f"f{flight:03d}_{frame:05d}.png"
    write_image(root, name, image)
    return n, {"image": name, "annotations": records, "scene": label, "flight": flight, "frame": frame,
               "drone": {"position_m": [float(v) for v in position_m], "ypr_rad": [float(v) for v in ypr_rad]}}


def generate_flight_dataset(out_dir, flights: int, seed: int, tracks: int | None = None, size=(160, 120),
                            supersample: int = 2, every: int = 10, laps: int = 1, split: str = "random",
                            workers: int | None = None, progress: bool = True, camera=None) -> dict[str, Any]:
    """Render a flight set into ``out_dir`` in the AU-DR format (module docstring).

    Args:
      flights: number of flights; ``tracks`` (default ``max(1, flights // 3)``) tracks.
      every: keep every this-many-th frame of the 50 Hz flights (10: 5 frames per second).
      laps: laps per flight.
      split: one of :data:`SPLITS`.
      camera: default the authors' calibration; scaled to ``size`` (as the independent-scene
        generator does) and written as ``camera.json``.

    Returns:
      ``{"frames_planned", "samples", "splits": {name: count}, "scenes": {label: count},
      "flights", "tracks"}``.
    """
    from gatejax.data.synthetic import render_jobs

    from gatejax import fisheye
    from gatejax.data import audr

    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    tracks = max(1, flights // 3) if tracks is None else int(tracks)
    groups_needed = flights if split == "flight" else tracks if split == "track" else 1
    if split != "random" and groups_needed < 3:
        raise ValueError(f"split={split!r} needs at least 3 {split}s, got {groups_needed}")
    track_list, planned = plan(seed, flights, tracks, every, laps)
    camera = fisheye.authors_camera(size) if camera is None else fisheye.scaled(camera, size)
    root = Path(out_dir)
    (root / audr.IMAGES).mkdir(parents=True, exist_ok=True)
    jobs = []
    for p in planned:
        for t in p.frames:
            jobs.append((str(root), len(jobs), p.index, p.track, int(t), p.flight.position_m[t], p.flight.ypr_rad[t]))
    results: list = [None] * len(jobs)
    workers = workers or min(os.cpu_count() or 1, len(jobs))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc=f"rendering {root.name}", unit="frame")
    cam_dict = fisheye.camera_to_dict(camera)
    for n, rec in render_jobs(jobs, _worker_init, (cam_dict, supersample, track_list), _worker_render,
                              workers, 8, bar):
        results[n] = rec
    samples = [r for r in results if r is not None]
    if not samples:
        raise RuntimeError("no rendered frame shows a gate")
    if split == "random":
        splits = audr.split_indices(len(samples), seed)
    else:
        key = "flight" if split == "flight" else "track"
        groups = [r["flight"] if key == "flight" else planned[r["flight"]].track for r in samples]
        splits = group_split(np.asarray(groups), seed)
    audr.write_index(root, samples, splits, camera)
    where = {int(i): name for name, idx in splits.items() for i in idx}
    summary = {
        "seed": seed, "split": split, "every": every, "laps": laps, "rate_hz": RATE_HZ,
        "tracks": [{"gates": t.gates.tolist(), "hall_seed": t.hall_seed,
                    "distractors": [{"kind": d.kind, "center_m": d.center.tolist()} for d in t.distractors]}
                   for t in track_list],
        "flights": [{"track": p.track, "speed_mps": p.speed_mps, "frames_planned": len(p.frames),
                     "samples": sum(r["flight"] == p.index for r in samples),
                     "splits": sorted({where[j] for j, r in enumerate(samples) if r["flight"] == p.index})}
                    for p in planned],
    }
    (root / FLIGHTS_FILE).write_text(json.dumps(summary, indent=1) + "\n")
    return {"frames_planned": len(jobs), "samples": len(samples), "flights": flights, "tracks": tracks,
            "splits": {k: int(len(v)) for k, v in splits.items()},
            "scenes": {s: n for s in SCENES if (n := sum(r["scene"] == s for r in samples))}}


def resplit(src_dir, out_dir, split: str, seed: int | None = None) -> dict[str, Any]:
    """The flight set in ``src_dir`` under another split, written to ``out_dir`` without
    rendering again: the same samples (``annotations.json``, ``camera.json``), ``images/`` a
    symbolic link to the source's, new split indices (:data:`SPLITS`; :func:`group_split` or
    :func:`gatejax.data.audr.split_indices` with ``seed``, by default the source's seed, so
    the result equals a render with ``--split split``) and a ``flights.json`` saying so.

    Returns ``{"samples", "splits": {name: count}}``."""
    from gatejax.data import audr

    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    src, root = Path(src_dir).resolve(), Path(out_dir)
    meta_path = src / FLIGHTS_FILE
    if not meta_path.is_file():
        raise ValueError(f"{src} has no {FLIGHTS_FILE}: not a flight set (make_dataset --kind flights)")
    meta = json.loads(meta_path.read_text())
    doc = json.loads((src / audr.ANNOTATIONS).read_text())
    samples = doc["annotations"]
    seed = int(meta["seed"]) if seed is None else int(seed)
    if split == "random":
        splits = audr.split_indices(len(samples), seed)
    else:
        flight_track = [f["track"] for f in meta["flights"]]
        groups = [r["flight"] if split == "flight" else flight_track[r["flight"]] for r in samples]
        splits = group_split(np.asarray(groups), seed)
    root.mkdir(parents=True, exist_ok=True)
    link = root / audr.IMAGES
    if link.is_symlink() or link.exists():
        if not (link.is_symlink() and link.resolve() == (src / audr.IMAGES).resolve()):
            raise ValueError(f"{link} exists and is not a link to {src / audr.IMAGES}")
    else:
        link.symlink_to(src / audr.IMAGES, target_is_directory=True)
    audr.write_index(root, samples, splits)
    if (src / audr.CAMERA).is_file():
        shutil.copyfile(src / audr.CAMERA, root / audr.CAMERA)
    where = {int(i): name for name, idx in splits.items() for i in idx}
    meta = {**meta, "split": split, "seed": seed, "resplit_from": str(src)}
    for k, f in enumerate(meta["flights"]):
        f["splits"] = sorted({where[j] for j, r in enumerate(samples) if r["flight"] == k})
    (root / FLIGHTS_FILE).write_text(json.dumps(meta, indent=1) + "\n")
    return {"samples": len(samples), "splits": {k: int(len(v)) for k, v in splits.items()}}
