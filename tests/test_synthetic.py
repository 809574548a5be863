"""Synthetic dataset: AU-DR layout, byte determinism, labels from geometry vs cv2.fisheye."""

import hashlib
import json
import math

import cv2
import numpy as np
import pytest

from gatejax import fisheye
from gatejax.data import audr, synthetic

N = 36


def _digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and ".cache" not in p.parts:
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "a"
    synthetic.generate_dataset(root, samples=N, seed=5, workers=1, progress=False)
    return root


def test_layout_splits_and_balanced_labels(dataset):
    for name in ("annotations.json", "train-indices.npy", "val-indices.npy", "test-indices.npy", "camera.json"):
        assert (dataset / name).exists(), name
    doc = json.loads((dataset / "annotations.json").read_text())["annotations"]
    assert len(doc) == N and len(list((dataset / "images").glob("*.png"))) == N
    sizes = {k: np.load(dataset / f"{k}-indices.npy").size for k in ("train", "val", "test")}
    assert sizes == {"train": round(0.6 * N), "val": round(0.1 * N), "test": N - round(0.6 * N) - round(0.1 * N)}
    allidx = np.concatenate([np.load(dataset / f"{k}-indices.npy") for k in ("train", "val", "test")])
    assert sorted(allidx.tolist()) == list(range(N))
    counts = {s: sum(r["scene"] == s for r in doc) for s in synthetic.SCENES}
    assert set(counts.values()) == {N // 6}


def test_same_seed_is_byte_identical_whatever_the_worker_count(dataset, tmp_path):
    other = tmp_path / "b"
    synthetic.generate_dataset(other, samples=N, seed=5, workers=2, progress=False)
    assert _digest(other) == _digest(dataset)
    third = tmp_path / "c"
    synthetic.generate_dataset(third, samples=6, seed=6, workers=1, progress=False)
    assert (third / "images" / "000000.png").read_bytes() != (dataset / "images" / "000000.png").read_bytes()


def test_stored_centres_equal_cv2_projection_of_stored_gate_positions(dataset):
    cam = fisheye.camera_from_dict(json.loads((dataset / "camera.json").read_text()))
    K, D = fisheye.to_k_d(cam)
    doc = json.loads((dataset / "annotations.json").read_text())["annotations"]
    n = 0
    for rec in doc:
        for g in rec["annotations"]:
            p = np.array([[[g["gx"], g["gy"], g["gz"]]]], np.float64)
            px, _ = cv2.fisheye.projectPoints(p, np.zeros(3), np.zeros(3), K, D)
            assert np.abs(px.reshape(2) - [g["center_x"], g["center_y"]]).max() < 0.01
            assert math.isclose(g["distance"], float(np.linalg.norm(p)), rel_tol=1e-6)
            assert -math.pi / 2 < g["yaw_relative"] <= math.pi / 2
            assert g["xmin"] <= g["xmax"] and g["ymin"] <= g["ymax"]
            n += 1
    assert n >= N


def test_scene_labels_hold_by_construction(dataset):
    """The first gate of each sample is the one its label is about."""
    ds = audr.read_dataset(dataset, cache=False)
    w, h = ds.size
    doc = json.loads((dataset / "annotations.json").read_text())["annotations"]
    for i, rec in enumerate(doc):
        gates = rec["annotations"]
        assert gates, f"sample {i} has no visible gate"
        g = gates[0]
        inside = 0 <= g["center_x"] <= w - 1 and 0 <= g["center_y"] <= h - 1
        touches = g["xmin"] <= 0 or g["ymin"] <= 0 or g["xmax"] >= w - 1 or g["ymax"] >= h - 1
        label = rec["scene"]
        if label == "single":
            assert len(gates) == 1 and inside and not touches and 1.5 <= g["distance"] <= 8.0 + 1e-6
        elif label == "multiple":
            assert len(gates) >= 2
        elif label == "partial":
            assert touches or not inside
        elif label == "far":
            assert g["distance"] > 8.0
        elif label == "close":
            assert g["distance"] < 1.5
        elif label == "occlusion":
            assert 2.0 - 1e-6 <= g["distance"] <= 7.0 + 1e-6


def test_images_are_not_blank_and_vary(dataset):
    ds = audr.read_dataset(dataset, cache=False)
    assert ds.images.shape == (N, 120, 160, 3)
    assert ds.images.std(axis=(1, 2, 3)).min() > 5
    assert len({hashlib.md5(im.tobytes()).hexdigest() for im in ds.images}) == N


def test_bad_arguments():
    with pytest.raises(ValueError, match="samples"):
        synthetic.generate_dataset("/tmp/never", samples=0, seed=0, progress=False)
    with pytest.raises(ValueError, match="unknown scene label"):
        geo = synthetic.Geometry(fisheye.authors_camera((32, 24)), 1)
        synthetic.sample_scene(np.random.default_rng(0), "nope", geo)
