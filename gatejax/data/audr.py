"""AU-DR dataset on disk: the authors' format, read as it is, and written by our renderer.

Layout of a dataset folder (the authors' loader reads the first four)::

    annotations.json     {"annotations": [{"image": "<file in images/>",
                                           "annotations": [{"class_id": 1, "xmin", "ymin",
                                                            "xmax", "ymax", "center_x",
                                                            "center_y", "distance",
                                                            "yaw_relative", "gx", "gy", "gz",
                                                            "corners", "corners_visible",
                                                            "corners_cam"},   # ours, optional
                                                           ...],
                                           "scene": "single"},      # ours, optional
                                          ...]}
    images/              the images (any format OpenCV reads)
    train-indices.npy    int arrays indexing the annotation list
    val-indices.npy      ours, optional (the authors have none)
    test-indices.npy
    camera.json          ours, optional: the intrinsics of the stored images

Pixel values in ``annotations.json`` refer to the stored image's own size. The reader
resizes every image to the network input size (nearest-neighbour by default, as the
authors do; or linear, area, cubic) and moves the centres where that resize moves a point,
``x' = a x + b`` of ``fisheye.resize_map`` for the interpolation used: ``x' = x W'/W`` for
nearest with an integer factor, ``x' = (x + 0.5) W'/W - 0.5`` for the others. The camera
file is scaled by the same map (``fisheye.scaled(camera, size, interpolation)``), so a
point projected by the returned camera lands on its label.
Keys the reader does not need (``class_id``, the bbox, ``gx, gy, gz``) are optional.

Corner keys (ours; the authors' reader ignores them): ``corners`` ``[[x, y] x 4]`` pixels of
the inner opening's corners, top-left, top-right, bottom-right, bottom-left as seen from
the gate's front (``gatejax.data.scenes.gate_corners``); ``corners_visible`` ``[bool x 4]``;
``corners_cam`` ``[[x, y, z] x 4]`` in the optical frame (m). The reader moves the corners
by the same resize map as the centres; a gate without them reads as zeros, not visible.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from gatejax import fisheye

ANNOTATIONS = "annotations.json"
IMAGES = "images"
CAMERA = "camera.json"
SPLITS = ("train", "val", "test")
REQUIRED_GATE_KEYS = ("center_x", "center_y", "distance", "yaw_relative")
OPTIONAL_NUMBER_KEYS = ("xmin", "ymin", "xmax", "ymax", "gx", "gy", "gz")
# the modes of fisheye.RESIZE_MODES
INTERPOLATIONS = {
    "nearest": cv2.INTER_NEAREST,
    "linear": cv2.INTER_LINEAR,
    "area": cv2.INTER_AREA,
    "cubic": cv2.INTER_CUBIC,
}
CACHE_VERSION = 1


class DatasetError(ValueError):
    """A dataset on disk that cannot be read; the message names the file and sample."""


@dataclass
class Dataset:
    """A decoded dataset, every image resized to the network input size.

    ``G`` is the padded maximum number of gates per image.
    """

    images: np.ndarray  # uint8 (N, H, W, 3), RGB
    center_px: np.ndarray  # float32 (N, G, 2), network-input pixels
    distance_m: np.ndarray  # float32 (N, G)
    yaw_rad: np.ndarray  # float32 (N, G)
    mask: np.ndarray  # bool (N, G)
    scene: np.ndarray  # str (N,), "" where the dataset has no scene label
    splits: dict[str, np.ndarray]  # "train", "val", "test" -> int64 indices
    camera: fisheye.Camera | None  # scaled to the network input size
    image_names: list[str] = field(default_factory=list)
    source_size: tuple[int, int] = (0, 0)  # (W, H) of the stored images
    # the inner-opening corners (module docstring); zeros / False where a gate has none
    corners_px: np.ndarray | None = None  # float32 (N, G, 4, 2), network-input pixels
    corner_visible: np.ndarray | None = None  # bool (N, G, 4)

    def __post_init__(self):
        n, g = self.mask.shape
        if self.corners_px is None:
            self.corners_px = np.zeros((n, g, 4, 2), np.float32)
        if self.corner_visible is None:
            self.corner_visible = np.zeros((n, g, 4), bool)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """Network input size ``(W, H)``."""
        return int(self.images.shape[2]), int(self.images.shape[1])

    def subset(self, indices: np.ndarray) -> "Dataset":
        """The samples at ``indices`` (splits dropped)."""
        indices = np.asarray(indices, dtype=np.int64)
        return Dataset(
            images=self.images[indices],
            center_px=self.center_px[indices],
            distance_m=self.distance_m[indices],
            yaw_rad=self.yaw_rad[indices],
            mask=self.mask[indices],
            scene=self.scene[indices],
            splits={},
            camera=self.camera,
            image_names=[self.image_names[i] for i in indices] if self.image_names else [],
            source_size=self.source_size,
            corners_px=self.corners_px[indices],
            corner_visible=self.corner_visible[indices],
        )


# ----------------------------------------------------------------------------- reading


def _number(value: Any, where: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DatasetError(f"{where}: key {key!r} must be a number, got {type(value).__name__} {value!r}")
    if not math.isfinite(value):
        raise DatasetError(f"{where}: key {key!r} is not finite ({value!r})")
    return float(value)


def _load_json(path: Path) -> Any:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing (an AU-DR folder needs {ANNOTATIONS})") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None


def _parse_corners(gate: dict, where: str):
    """``(corners (4, 2), visible (4,))`` of a gate record, None when it has no ``corners``."""
    if "corners" not in gate:
        if "corners_visible" in gate:
            raise DatasetError(f"{where}: key 'corners_visible' without 'corners'")
        return None
    pts = gate["corners"]
    if not (isinstance(pts, list) and len(pts) == 4 and all(isinstance(p, list) and len(p) == 2 for p in pts)):
        raise DatasetError(f"{where}: key 'corners' must be 4 [x, y] pairs, got {pts!r}")
    xy = np.array([[_number(v, where, "corners") for v in p] for p in pts])
    vis = gate.get("corners_visible", [True] * 4)
    if not (isinstance(vis, list) and len(vis) == 4 and all(isinstance(v, bool) for v in vis)):
        raise DatasetError(f"{where}: key 'corners_visible' must be 4 booleans, got {vis!r}")
    return xy, np.array(vis, bool)


def parse_annotations(doc: Any, path: Path | str = ANNOTATIONS) -> list[dict]:
    """Validate an ``annotations.json`` document; returns its list of sample records.

    Each record is ``{"image": str, "gates": [(cx, cy, distance, yaw), ...], "scene": str,
    "corners": [None or (corners (4, 2), visible (4,)), ...]}`` (one entry per gate).
    """
    if not isinstance(doc, dict) or not isinstance(doc.get("annotations"), list):
        raise DatasetError(f"{path}: expected an object with an 'annotations' list")
    records = []
    for i, sample in enumerate(doc["annotations"]):
        where = f"{path}: sample {i}"
        if not isinstance(sample, dict):
            raise DatasetError(f"{where}: expected an object, got {type(sample).__name__}")
        image = sample.get("image")
        if not isinstance(image, str) or not image:
            raise DatasetError(f"{where}: missing key 'image' (a file name in {IMAGES}/)")
        where = f"{path}: sample {i} ({image})"
        gates_doc = sample.get("annotations")
        if not isinstance(gates_doc, list):
            raise DatasetError(f"{where}: missing key 'annotations' (the list of gates)")
        gates, corners = [], []
        for j, gate in enumerate(gates_doc):
            gwhere = f"{where}, gate {j}"
            if not isinstance(gate, dict):
                raise DatasetError(f"{gwhere}: expected an object")
            for key in REQUIRED_GATE_KEYS:
                if key not in gate:
                    raise DatasetError(f"{gwhere}: missing key {key!r}")
            cx, cy, d, yaw = (_number(gate[k], gwhere, k) for k in REQUIRED_GATE_KEYS)
            if d <= 0:
                raise DatasetError(f"{gwhere}: key 'distance' must be positive (metres), got {d!r}")
            for key in OPTIONAL_NUMBER_KEYS:
                if key in gate:
                    _number(gate[key], gwhere, key)
            gates.append((cx, cy, d, yaw))
            corners.append(_parse_corners(gate, gwhere))
        scene = sample.get("scene", "")
        if not isinstance(scene, str):
            raise DatasetError(f"{where}: key 'scene' must be a string")
        records.append({"image": image, "gates": gates, "scene": scene, "corners": corners})
    return records


def _read_splits(root: Path, n: int) -> dict[str, np.ndarray]:
    """The split index files: 1-D integer arrays in ``0..n-1``, no index twice, no sample
    in two splits. ``val-indices.npy`` may be missing (the authors' format has none)."""
    splits, paths = {}, {}
    for name in SPLITS:
        path = root / f"{name}-indices.npy"
        if not path.exists():
            if name == "val":
                splits[name] = np.zeros((0,), np.int64)
                continue
            raise DatasetError(f"{path}: missing")
        try:
            idx = np.load(path, allow_pickle=False)
        except Exception as e:  # numpy raises several types for corrupt files
            raise DatasetError(f"{path}: unreadable ({e})") from None
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            raise DatasetError(f"{path}: expected a 1-D integer array, got {idx.dtype} {idx.shape}")
        bad = (idx < 0) | (idx >= n)
        if bad.any():
            raise DatasetError(
                f"{path}: index {int(idx[bad][0])} is outside the annotation list (0..{n - 1})"
            )
        values, first, counts = np.unique(idx, return_index=True, return_counts=True)
        if (counts > 1).any():
            k = int(np.argmax(counts > 1))
            where = np.nonzero(idx == values[k])[0]
            raise DatasetError(
                f"{path}: index {int(values[k])} is listed {int(counts[k])} times "
                f"(positions {', '.join(str(int(p)) for p in where[:4])})"
            )
        splits[name], paths[name] = idx.astype(np.int64), path
    names = list(paths)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            common = np.intersect1d(splits[a], splits[b])
            if common.size:
                raise DatasetError(
                    f"{paths[a]} and {paths[b]}: {common.size} sample(s) in both splits "
                    f"(e.g. index {int(common[0])})"
                )
    return splits


def _read_image(path: Path, where: str) -> np.ndarray:
    if not path.exists():
        raise DatasetError(f"{where}: image file {path} is missing")
    if not path.is_file():
        raise DatasetError(f"{where}: image file {path} is not a file")
    size = path.stat().st_size
    if size == 0:
        raise DatasetError(f"{where}: image file {path} is empty (0 bytes)")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise DatasetError(f"{where}: image file {path} ({size} bytes) is not an image OpenCV can decode")
    return img


def _cache_key(root: Path, records: list[dict], size, interpolation: str) -> str:
    h = hashlib.sha256()
    h.update(f"v{CACHE_VERSION}|{size}|{interpolation}|".encode())
    for rec in records:
        p = root / IMAGES / rec["image"]
        try:
            st = p.stat()
            h.update(f"{rec['image']}|{st.st_size}|{st.st_mtime_ns}\n".encode())
        except OSError:
            h.update(f"{rec['image']}|missing\n".encode())
    return h.hexdigest()[:20]


def _cache_dir(root: Path) -> Path:
    env = os.environ.get("GATEJAX_CACHE")
    if env:
        return Path(env) / "decoded"
    if os.access(root, os.W_OK):
        return root / ".cache"
    return Path.home() / ".cache" / "gatejax" / "decoded"


def _decode_images(root: Path, records, size, interpolation: str, path_json: Path):
    """Decode and resize every image; returns (uint8 (N,H,W,3) RGB, per-sample source sizes)."""
    width, height = size
    interp = INTERPOLATIONS[interpolation]
    out = np.empty((len(records), height, width, 3), np.uint8)
    src_sizes = np.empty((len(records), 2), np.int64)

    def work(i):
        rec = records[i]
        img = _read_image(root / IMAGES / rec["image"], f"{path_json}: sample {i} ({rec['image']})")
        src_sizes[i] = (img.shape[1], img.shape[0])
        if (img.shape[1], img.shape[0]) != (width, height):
            img = cv2.resize(img, (width, height), interpolation=interp)
        out[i] = img[..., ::-1]  # BGR -> RGB

    workers = min(8, os.cpu_count() or 1)
    if len(records) < 64 or workers == 1:
        for i in range(len(records)):
            work(i)
    else:
        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(work, range(len(records))))
    return out, src_sizes


def read_dataset(
    root: str | os.PathLike,
    size: tuple[int, int] = (160, 120),
    max_gates: int | None = None,
    interpolation: str = "nearest",
    cache: bool = True,
) -> Dataset:
    """Read an AU-DR folder (the authors' or ours) resized to the network input ``size``.

    Args:
      root: the dataset folder.
      size: network input ``(W, H)``.
      max_gates: padded gates per image; ``None`` = the most any image has (at least 1).
        A sample with more gates than ``max_gates`` is an error.
      interpolation: ``nearest`` (the authors'), ``linear``, ``area`` or ``cubic``; the
        centres and the camera move as this resize moves points (``fisheye.resize_map``).
      cache: keep the decoded uint8 array on disk (``<root>/.cache`` or ``$GATEJAX_CACHE``)
        so the next run does not decode the image files again.

    Raises:
      DatasetError: naming the file and sample, on any bad input: a missing key, a
        non-number, a non-finite value or a distance <= 0 (also naming the gate and key); a
        missing, empty or undecodable image; a split index out of range or listed twice, or
        a sample in two splits (naming both files); a camera file of another image size.
    """
    root = Path(root)
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {sorted(INTERPOLATIONS)}, got {interpolation!r}")
    if len(size) != 2 or min(int(size[0]), int(size[1])) <= 0:
        raise ValueError(f"size must be a positive (width, height), got {size!r}")
    if max_gates is not None and int(max_gates) < 1:
        raise ValueError(f"max_gates must be at least 1, got {max_gates!r}")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a dataset folder")
    path_json = root / ANNOTATIONS
    records = parse_annotations(_load_json(path_json), path_json)
    n = len(records)
    if n == 0:
        raise DatasetError(f"{path_json}: holds no samples")
    splits = _read_splits(root, n)

    counts = [len(r["gates"]) for r in records]
    g = max(1, max(counts)) if max_gates is None else int(max_gates)
    if max(counts) > g:
        i = int(np.argmax(counts))
        raise DatasetError(
            f"{path_json}: sample {i} ({records[i]['image']}) has {counts[i]} gates, more than max_gates={g}"
        )

    images = src_sizes = None
    cache_file = None
    if cache:
        key = _cache_key(root, records, tuple(size), interpolation)
        cache_file = _cache_dir(root) / f"images-{key}.npz"
        if cache_file.exists():
            try:
                with np.load(cache_file, allow_pickle=False) as z:
                    images, src_sizes = z["images"], z["src_sizes"]
            except Exception:
                images = None  # a broken cache is rebuilt
    if images is None:
        images, src_sizes = _decode_images(root, records, tuple(size), interpolation, path_json)
        if cache_file is not None:
            try:
                cache_file.parent.mkdir(parents=True, exist_ok=True)
                tmp = cache_file.with_suffix(".tmp.npz")
                np.savez(tmp, images=images, src_sizes=src_sizes)
                os.replace(tmp, cache_file)
            except OSError:
                pass  # caching is an optimisation only

    center = np.zeros((n, g, 2), np.float32)
    dist = np.zeros((n, g), np.float32)
    yaw = np.zeros((n, g), np.float32)
    mask = np.zeros((n, g), bool)
    corners = np.zeros((n, g, 4, 2), np.float32)
    corner_visible = np.zeros((n, g, 4), bool)
    maps = {}  # source size -> the resize's point map, the one fisheye.scaled applies
    for i, rec in enumerate(records):
        src = (int(src_sizes[i, 0]), int(src_sizes[i, 1]))
        if src not in maps:
            maps[src] = fisheye.resize_map(src, tuple(size), interpolation)
        (ax, bx), (ay, by) = maps[src]
        for j, (cx, cy, d, th) in enumerate(rec["gates"]):
            center[i, j] = (ax * cx + bx, ay * cy + by)
            dist[i, j], yaw[i, j], mask[i, j] = d, th, True
            if rec["corners"][j] is not None:
                xy, vis = rec["corners"][j]
                corners[i, j] = np.stack([ax * xy[:, 0] + bx, ay * xy[:, 1] + by], -1)
                corner_visible[i, j] = vis

    camera = None
    cam_path = root / CAMERA
    if cam_path.exists():
        try:
            camera = fisheye.camera_from_dict(_load_json(cam_path))
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{cam_path}: not a valid camera file: {e}") from None
        other = np.nonzero((src_sizes[:, 0] != camera.size[0]) | (src_sizes[:, 1] != camera.size[1]))[0]
        if other.size:
            i = int(other[0])
            raise DatasetError(
                f"{cam_path}: describes {camera.size[0]}x{camera.size[1]} images, but sample {i} "
                f"({records[i]['image']}) is {int(src_sizes[i, 0])}x{int(src_sizes[i, 1])}: the camera "
                "file must hold the intrinsics of the stored images"
            )
        camera = fisheye.scaled(camera, tuple(size), interpolation)

    return Dataset(
        images=images,
        center_px=center,
        distance_m=dist,
        yaw_rad=yaw,
        mask=mask,
        scene=np.array([r["scene"] for r in records], dtype=str),
        splits=splits,
        camera=camera,
        image_names=[r["image"] for r in records],
        source_size=(int(src_sizes[0, 0]), int(src_sizes[0, 1])),
        corners_px=corners,
        corner_visible=corner_visible,
    )


# ----------------------------------------------------------------------------- writing


def gate_record(
    center_px: Sequence[float],
    distance_m: float,
    yaw_rad: float,
    bbox: Sequence[float],
    position_cam_m: Sequence[float] | None = None,
) -> dict:
    """One gate in the authors' annotation format (``class_id`` 1)."""
    rec = {
        "class_id": 1,
        "xmin": float(bbox[0]),
        "ymin": float(bbox[1]),
        "xmax": float(bbox[2]),
        "ymax": float(bbox[3]),
        "center_x": float(center_px[0]),
        "center_y": float(center_px[1]),
        "distance": float(distance_m),
        "yaw_relative": float(yaw_rad),
    }
    if position_cam_m is not None:
        rec["gx"], rec["gy"], rec["gz"] = (float(v) for v in position_cam_m)
    return rec


def corner_record(corners_px, visible, corners_cam_m=None) -> dict:
    """The corner keys of a gate record (module docstring): pixels ``(4, 2)``, visibility
    ``(4,)`` and, optionally, the corners in the optical frame ``(4, 3)`` (m)."""
    rec = {
        "corners": [[float(v) for v in p] for p in np.asarray(corners_px).reshape(4, 2)],
        "corners_visible": [bool(v) for v in np.asarray(visible).reshape(4)],
    }
    if corners_cam_m is not None:
        rec["corners_cam"] = [[float(v) for v in p] for p in np.asarray(corners_cam_m).reshape(4, 3)]
    return rec


def write_image(root: str | os.PathLike, name: str, image_rgb: np.ndarray) -> None:
    """Write one RGB uint8 image as ``images/<name>`` (PNG: lossless, byte-deterministic)."""
    path = Path(root) / IMAGES / name
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(image_rgb[..., ::-1])):
        raise OSError(f"could not write {path}")


def write_index(
    root: str | os.PathLike,
    samples: Sequence[dict],
    splits: dict[str, np.ndarray],
    camera: fisheye.Camera | None = None,
) -> None:
    """Write ``annotations.json``, the split index files and ``camera.json``.

    ``samples`` are ``{"image": name, "annotations": [gate_record...], "scene": label}``.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ANNOTATIONS, "w", encoding="utf-8") as f:
        json.dump({"annotations": list(samples)}, f, indent=1)
        f.write("\n")
    for name, idx in splits.items():
        np.save(root / f"{name}-indices.npy", np.asarray(idx, dtype=np.int64))
    if camera is not None:
        with open(root / CAMERA, "w", encoding="utf-8") as f:
            json.dump(fisheye.camera_to_dict(camera), f, indent=1)
            f.write("\n")


def write_dataset(
    root: str | os.PathLike,
    images: Sequence[np.ndarray],
    samples: Sequence[dict],
    splits: dict[str, np.ndarray],
    camera: fisheye.Camera | None = None,
) -> None:
    """Write a whole dataset: ``images[i]`` (RGB uint8) is stored as ``samples[i]["image"]``."""
    if len(images) != len(samples):
        raise ValueError(f"{len(images)} images for {len(samples)} samples")
    for img, rec in zip(images, samples):
        write_image(root, rec["image"], img)
    write_index(root, samples, splits, camera)


def split_indices(n: int, seed: int, fractions=(0.6, 0.1, 0.3)) -> dict[str, np.ndarray]:
    """A deterministic 60/10/30 train/val/test split of ``n`` samples."""
    perm = np.random.default_rng([seed, 7]).permutation(n)
    n_train = int(round(fractions[0] * n))
    n_val = int(round(fractions[1] * n))
    return {
        "train": np.sort(perm[:n_train]),
        "val": np.sort(perm[n_train : n_train + n_val]),
        "test": np.sort(perm[n_train + n_val :]),
    }
