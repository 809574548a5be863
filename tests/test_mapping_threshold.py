"""The mapping operating point: ``detector.json``'s ``mapping_threshold`` is what the gate-map
filter's commands decode at by default, and the shipped fused model's fitted noise matches it."""

import json

import pytest

from gatejax import detectors
from gatejax.detectors import CheckpointError
from gatejax.mapping import detector_noise as dn

CENTRES = "corners-centres-synth10k"


def _model_with(tmp_path, settings, name="m"):
    """A copy of the shipped centre model's folder (links) with ``settings`` as its detector.json."""
    src = detectors.resolve(CENTRES)
    dst = tmp_path / name
    dst.mkdir()
    for p in src.iterdir():
        if p.name != "detector.json":
            (dst / p.name).symlink_to(p.resolve())
    (dst / "detector.json").write_text(json.dumps(settings))
    return dst


@pytest.mark.parametrize("bad", [1.5, 0.0, True, "0.9"])
def test_a_bad_mapping_threshold_is_refused_in_one_line(tmp_path, bad):
    path = _model_with(tmp_path, {"threshold": 0.45, "mapping_threshold": bad})
    with pytest.raises(CheckpointError, match="mapping_threshold must be a number in"):
        detectors.settings_of(path)


def test_mapping_threshold_defaults_to_the_threshold(tmp_path):
    det = detectors.load(_model_with(tmp_path, {"threshold": 0.45}))
    assert det.threshold == 0.45 and det.mapping_threshold == 0.45
    det = detectors.load(_model_with(tmp_path, {"threshold": 0.45, "mapping_threshold": 0.8}, "b"))
    assert det.threshold == 0.45 and det.mapping_threshold == 0.8


def test_the_shipped_fused_model_maps_at_its_mapping_threshold_with_noise_fitted_there():
    det = detectors.load(CENTRES)
    settings = detectors.settings_of(det.path)
    assert det.mapping_threshold == settings["mapping_threshold"] > det.threshold
    content = json.loads(dn.default_path(det.path).read_text())
    assert content["threshold"] == pytest.approx(det.mapping_threshold)
    noise, _, warning = dn.for_checkpoint(det.path, det, None, det.mapping_threshold, 50.0)
    assert noise is not None and warning is None


def test_noise_fitted_at_another_support_is_named_in_the_warning(tmp_path):
    """The shipped noise was fitted with every corner gate kept (support 0, unrecorded then): a
    detector.json asking support 3 of the same weights gets a warning, not silence."""
    det = detectors.load(_model_with(tmp_path, {"threshold": 0.45, "mapping_threshold": 0.9, "support": 3}))
    _, _, warning = dn.for_checkpoint(det.path, det, None, det.mapping_threshold, 50.0)
    assert warning is not None and "fitted at support 0; the detector's is 3" in warning
    assert "threshold" not in warning


def test_track_decodes_at_the_mapping_threshold_unless_told(capsys):
    from experiments import track

    d = track.make_detector(track.parse_args(["--model", CENTRES]))
    assert d.threshold == pytest.approx(detectors.load(CENTRES).mapping_threshold)
    assert "mapping threshold" in capsys.readouterr().out
    d = track.make_detector(track.parse_args(["--model", CENTRES, "--threshold", "0.5"]))
    assert d.threshold == pytest.approx(0.5)
