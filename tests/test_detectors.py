"""gatejax.detectors: every shipped model by name behind one interface, and the predict command."""

import json
import shutil
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from gatejax import detectors
from gatejax.data import splits
from gatejax.detectors import fusion
from gatejax.detectors import metrics
from gatejax.detectors.gatenet import model
from gatejax.detectors.gatenet import train as T
from gatejax.detectors.gatenet.checkpoint import SHIPPED_DIR, CheckpointError

SHIPPED = {"gatenet-3x4-synth40k": ("gatenet", 0.7), "corners-unet-synth10k": ("corners", 0.5),
           "corners-centres-synth10k": ("corners-centres", 0.45),
           "corners-centres-d4-synth10k": ("corners-centres", 0.5)}


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    from gatejax.data import synthetic

    root = tmp_path_factory.mktemp("det") / "d"
    synthetic.generate_dataset(root, samples=24, seed=321, workers=1, progress=False)
    return splits.load_data(root, (160, 120))


def _listing():
    return sorted((p.relative_to(SHIPPED_DIR), p.stat().st_mtime_ns) for p in SHIPPED_DIR.rglob("*"))


def test_every_shipped_model_loads_by_name_from_anywhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    listed = dict(detectors.list_shipped())
    assert set(SHIPPED) <= set(listed)
    for name, (family, threshold) in SHIPPED.items():
        det = detectors.load(name)
        assert det.name == name and det.family == family and det.threshold == threshold
        assert det.grid == (3, 4) and det.image_size == (160, 120) and det.camera.size == (160, 120)
        assert det.camera_note is None and det.params > 10_000
        assert listed[name].startswith(f"{name}: ") and f"threshold {threshold:g}" in listed[name]
    assert detectors.load("corners-centres-synth10k", threshold=0.6).threshold == 0.6
    with pytest.raises(CheckpointError, match="does not exist"):
        detectors.load("no-such-model")


def test_gatenet_predict_is_the_network_at_any_batch_and_frame_size(fresh):
    det = detectors.load("gatenet-3x4-synth40k")
    images = fresh.ds.images
    want = np.asarray(jax.jit(model.apply_eval, static_argnums=2)(det.variables, images / np.float32(255), det.grid))
    for n in (1, 5, len(images)):  # the batch buckets pad; the padding never shows
        np.testing.assert_allclose(det.predict(images[:n]), want[:n], rtol=1e-5, atol=1e-5)
    # a frame four times larger (nearest): the same input pixels, positions four times larger
    big = np.stack([cv2.resize(f, (640, 480), interpolation=cv2.INTER_NEAREST) for f in images[:3]])
    np.testing.assert_array_equal(det.predict(big), det.predict(images[:3]))
    small, large = det.detect(images[:3]), det.detect(big)
    assert [len(g) for g in small] == [len(g) for g in large] == [int((p[..., 0] > 0.7).sum()) for p in want[:3]]
    for gs, gl in zip(small, large):
        for a, b in zip(gs, gl):
            np.testing.assert_allclose(np.multiply(a.center_px, 4), b.center_px, rtol=1e-6)
            assert a.distance_m == b.distance_m and a.yaw_rad == b.yaw_rad and a.source == "gatenet"
            assert a.corners_px is None


def test_fused_detector_is_corner_tables_fusion_and_meets_its_card(fresh):
    """The corners-centres detector's grid is what experiments.corner_table fuses (--residual
    centres --two-corners at 0.45), cell for cell; on fresh images it finds most gates
    precisely (its card: test P 0.90 / R 0.91, single-gate E_c 0.034 on synth10k-s0)."""
    from gatejax.detectors.corners import driver as cdrv

    det = detectors.load("corners-centres-synth10k")
    images = fresh.ds.images
    outs = cdrv.predict(det.variables, det.config.arch, images)
    f = fusion.fuse(cdrv.detect(outs, det.config), det.camera, det.grid, det.image_size, 2, "centres",
                    centres=fusion.centre_peaks(outs, det.config.stride, det.config.max_peaks))
    want = fusion.combine(f, 0.45)[1]
    got = det.predict(images)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    target = np.asarray(T.encode_batch(T.select(fresh.arrays, np.arange(len(images))), det.grid, det.image_size))
    o = metrics.evaluate(got, target, fresh.ds.scene, det.threshold)["overall"]
    assert o["precision"] > 0.8 and o["recall"] > 0.8 and o["e_c"] < 0.3
    gates = det.detect(images)
    assert [len(g) for g in gates] == [int((p[..., 0] > 0.45).sum()) for p in got]
    placed = [g for gs in gates for g in gs if g.source == "corners"]
    assert placed and all(g.corners_px is not None and sum(g.corners_present) >= 2 for g in placed)
    assert {g.source for gs in gates for g in gs} <= {"corners", "centres"}
    for g in placed:  # the corners the gate was solved from: its centre lies near their box
        pts = np.asarray(g.corners_px)[list(g.corners_present)]
        lo, hi = pts.min(0) - 40, pts.max(0) + 40
        assert np.all(np.asarray(g.center_px) >= lo) and np.all(np.asarray(g.center_px) <= hi)
    json.dumps([g.to_dict() for gs in gates for g in gs])  # JSON-ready


def test_detector_json_support_is_fusions_support(fresh, tmp_path):
    """``support`` in detector.json reaches the fusion: the detector's grid is fuse(support=5)'s,
    and bad values are refused when the model loads."""
    from gatejax.detectors.corners import driver as cdrv

    model = tmp_path / "m"
    shutil.copytree(SHIPPED_DIR / "corners-centres-synth10k", model)
    (model / "detector.json").write_text(json.dumps({"threshold": 0.45, "support": 5}))
    det = detectors.load(model)
    assert det.settings["support"] == 5
    images = fresh.ds.images
    outs = cdrv.predict(det.variables, det.config.arch, images)
    f = fusion.fuse(cdrv.detect(outs, det.config), det.camera, det.grid, det.image_size, 2, "centres",
                    centres=fusion.centre_peaks(outs, det.config.stride, det.config.max_peaks), support=5)
    assert f.counts["unsupported"] > 0
    np.testing.assert_allclose(det.predict(images), fusion.combine(f, 0.45)[1], rtol=1e-5, atol=1e-5)
    for bad in (2, True, "3"):
        (model / "detector.json").write_text(json.dumps({"support": bad}))
        with pytest.raises(ValueError, match="support must be"):
            detectors.load(model)


def test_corners_alone_places_only_corner_gates(fresh):
    det = detectors.load("corners-unet-synth10k")
    gates = det.detect(fresh.ds.images[:8])
    assert sum(len(g) for g in gates) > 0
    assert all(g.source == "corners" and g.confidence == 1.0 for gs in gates for g in gs)


def test_bad_images_and_settings_are_one_line_errors(tmp_path):
    det = detectors.load("gatenet-3x4-synth40k")
    with pytest.raises(detectors.InputError, match="uint8"):
        det.predict(np.zeros((2, 120, 160, 3), np.float32))
    with pytest.raises(detectors.InputError, match="RGB"):
        det.predict(np.zeros((120, 160, 4), np.uint8))
    with pytest.raises(detectors.InputError, match=r"\(H, W, 3\)"):
        det.predict(np.zeros((160,), np.uint8))
    with pytest.raises(ValueError, match="threshold"):
        det.predict(np.zeros((120, 160, 3), np.uint8), threshold=1.5)
    copy = tmp_path / "m"
    shutil.copytree(SHIPPED_DIR / "gatenet-3x4-synth40k", copy)
    (copy / "detector.json").write_text(json.dumps({"threshold": 0.55}))
    assert detectors.load(copy).threshold == 0.55 and detectors.load(copy / "10500").threshold == 0.55
    (copy / "detector.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        detectors.load(copy)
    (copy / "detector.json").write_text(json.dumps({"threshold": 2}))
    with pytest.raises(CheckpointError, match=r"threshold must be a number in \(0, 1\)"):
        detectors.load(copy)


def _not_rendered_here(path: Path, size=(640, 480), seed=0):
    """A frame drawn with OpenCV, not by the project's renderer: a noisy floor and a square frame."""
    rng = np.random.default_rng(seed)
    img = (rng.random((size[1], size[0], 3)) * 60 + 90).astype(np.uint8)
    cv2.rectangle(img, (size[0] // 3, size[1] // 4), (2 * size[0] // 3, 3 * size[1] // 4), (200, 60, 30),
                  max(4, size[0] // 40))
    cv2.imwrite(str(path), img)


def test_predict_command_on_a_folder_and_a_video(fresh, tmp_path, capsys):
    from experiments import predict

    before = _listing()
    src = tmp_path / "frames"
    src.mkdir()
    for i in range(3):
        cv2.imwrite(str(src / f"render_{i}.png"), fresh.ds.images[i][..., ::-1])
    _not_rendered_here(src / "drawn.jpg")
    (src / "broken.png").write_text("not an image")
    (src / "notes.txt").write_text("ignored: not an image suffix")
    out = tmp_path / "o" / "det.json"
    assert predict.main(["--model", "gatenet-3x4-synth40k", str(src), "--out", str(out), "--draw",
                         str(tmp_path / "draw"), "--quiet"]) == 0
    printed = capsys.readouterr()
    assert "640x480 frames resized to the input 160x120" in printed.out and "broken.png" in printed.err
    r = json.loads(out.read_text())
    assert r["model"] == "gatenet-3x4-synth40k" and r["family"] == "gatenet" and r["threshold"] == 0.7
    assert [f["file"] for f in r["frames"]] == ["drawn.jpg", "render_0.png", "render_1.png", "render_2.png"]
    assert r["skipped"] == ["broken.png"] and r["frames"][0]["size"] == [640, 480]
    det = detectors.load("gatenet-3x4-synth40k")
    want = det.detect(fresh.ds.images[:3])
    assert [[g["center_px"] for g in f["gates"]] for f in r["frames"][1:]] == \
        [[pytest.approx(list(g.center_px)) for g in gs] for gs in want]
    rows = out.with_suffix(".csv").read_text().splitlines()
    assert rows[0].startswith("frame,file,gate,source,confidence,center_x_px") and len(rows) == 1 + r["gates"]
    drawn = sorted(p.name for p in (tmp_path / "draw").iterdir())
    assert drawn == ["drawn.png", "render_0.png", "render_1.png", "render_2.png"]
    assert cv2.imread(str(tmp_path / "draw" / "drawn.png")).shape == (480, 640, 3)
    # a video, with the fused model (the default)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    for f in fresh.ds.images[:4]:
        writer.write(np.ascontiguousarray(f[..., ::-1]))
    writer.release()
    vout = tmp_path / "v.json"
    assert predict.main([str(video), "--out", str(vout), "--quiet"]) == 0
    v = json.loads(vout.read_text())
    assert v["model"] == "corners-centres-d4-synth10k" and [f["video_frame"] for f in v["frames"]] == [0, 1, 2, 3]
    assert any("corners_px" in g for f in v["frames"] for g in f["gates"])
    assert _listing() == before  # nothing written into a shipped model's folder
    capsys.readouterr()
    # bad input: one line each
    for argv, needle in [([str(tmp_path / "absent"), "--out", str(tmp_path / "x.json")], "does not exist"),
                         ([str(src), "--out", str(out)], "exists; pass --force"),
                         ([str(src), "--out", str(tmp_path / "x.txt")], "must end in .json"),
                         ([str(src), "--out", str(SHIPPED_DIR / "gatenet-3x4-synth40k" / "x.json")], "shipped model"),
                         ([str(src), "--out", str(tmp_path / "y.json"), "--threshold", "1.5"], "--threshold"),
                         ([str(src / "notes.txt"), "--out", str(tmp_path / "z.json")], "neither an image")]:
        assert predict.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, (argv, err)
    assert predict.main(["--list"]) == 0
    assert len([l for l in capsys.readouterr().out.splitlines() if l.strip()]) >= 3


def test_evaluate_takes_every_family_and_a_test_only_dataset(fresh, tmp_path, monkeypatch, capsys):
    """experiments.evaluate with a corner model by name, on a dataset with only a test split:
    Table I equal to metrics on the detector's grid, the report outside the shipped folder."""
    from experiments import evaluate

    root = tmp_path / "only-test"
    shutil.copytree(fresh.root, root)
    n = len(fresh.ds)
    np.save(root / "train-indices.npy", np.zeros(0, np.int64))
    np.save(root / "val-indices.npy", np.zeros(0, np.int64))
    np.save(root / "test-indices.npy", np.arange(n, dtype=np.int64))
    before = _listing()
    monkeypatch.chdir(tmp_path)
    assert evaluate.main(["--model", "corners-unet-synth10k", "--data", str(root), "--fps-frames", "3"]) == 0
    printed = capsys.readouterr().out
    assert "corners (corners-unet-synth10k)" in printed
    # another dataset than the model's own: its folder's name in the report's name
    report = tmp_path / "runs" / "eval" / "corners-unet-synth10k-only-test-test.json"
    r = json.loads(report.read_text())
    det = detectors.load("corners-unet-synth10k")
    pred = det.predict(fresh.ds.images)
    target = np.asarray(T.encode_batch(T.select(fresh.arrays, np.arange(n)), det.grid, det.image_size))
    want = metrics.evaluate(pred, target, fresh.ds.scene, 0.5)["overall"]
    assert r["family"] == "corners" and r["overall"]["tp"] == want["tp"] and r["overall"]["fp"] == want["fp"]
    assert r["overall"]["e_c"] == pytest.approx(want["e_c"]) and r["fps"]["fps"] > 0 and r["loss"] is None
    assert _listing() == before


def test_track_flies_the_fused_detector_and_localise_refuses_gatenet(tmp_path, capsys):
    """experiments.track with the corners-centres model by name: its detections go through the
    same decode and filter (with the oracle's noise: no noise file is shipped for it); the EKF
    measurement model's old flag spelling is a one-line hint; localise serves corner models
    only and says which command maps with GateNet."""
    from experiments import localise, track

    out = tmp_path / "t"
    assert track.main(["--model", "corners-centres-synth10k", "--detector-noise", "oracle", "--laps", "1",
                       "--rate", "5", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "corners-centres-synth10k: corner UNet + centre head" in printed
    s = json.loads((out / "results.json").read_text())["summary"]
    assert s["frames"] > 40 and s["detections"] > 20 and s["fused"] > 10
    assert max(s["final_map_error_m"]) < max(s["coarse_map_error_m"])
    assert track.main(["--model", "camera", "--out", str(tmp_path / "x")]) == 2
    assert "--measurement camera" in capsys.readouterr().err
    assert localise.main(["--corners-checkpoint", "gatenet-3x4-synth40k", "--out", str(tmp_path / "l")]) == 2
    err = capsys.readouterr().err.strip()
    assert "GateNet model, which experiments.localise cannot serve" in err and len(err.splitlines()) == 1
