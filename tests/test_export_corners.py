"""ONNX export of the corner UNet: the traced twin computes the trained network's numbers, the
graph is clean and documented, onnxruntime matches JAX on the raw maps and the decoded gates,
and ``experiments.export_onnx`` exports both shipped corner models by name from any directory,
writing nothing but its outputs, and refuses GateNet-only options in one line.

The command runs on ``VERIFY`` rendered images here; its default (1,000) is the full check.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
from pathlib import Path

import jax
import numpy as np
import onnx
import pytest

from gatejax.detectors.corners import checkpoint as cck
from gatejax.detectors.corners import model as M
from gatejax.detectors.corners import onnx as co
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import export as gx
from gatejax.detectors.gatenet import onnx_export as ox
from gatejax.geometry import fisheye
from tests._checkpoints import assert_clear_error

SHIPPED = {"corners-unet-synth10k": 0, "corners-centres-synth10k": 1}  # name: centre head
VERIFY = 24


def random_variables(arch: M.Arch, image_size, seed: int):
    """He-normal weights and BatchNorm statistics far from their initial values, drawn with
    numpy from the UNet's variable shapes (no init pass to compile)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(functools.partial(M.init_variables, arch=arch, image_size=tuple(image_size)),
                            jax.random.PRNGKey(0))

    def draw(path, leaf):
        name = jax.tree_util.keystr(path, simple=True, separator="/")
        if name.endswith("kernel"):
            return rng.normal(0.0, np.sqrt(2.0 / np.prod(leaf.shape[:-1])), leaf.shape)
        if name.endswith("var"):
            return rng.uniform(0.3, 3.0, leaf.shape)
        if name.endswith("scale"):
            return rng.uniform(0.5, 1.5, leaf.shape)
        return rng.normal(0.0, 0.3, leaf.shape)

    tree = jax.tree_util.tree_map_with_path(draw, shapes)
    return jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x, np.float32), tree)


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


@pytest.fixture(scope="module")
def images():
    from experiments.export_onnx import synthetic_test_images

    return synthetic_test_images(VERIFY, (160, 120))


@pytest.fixture(scope="module")
def shipped():
    return {name: cck.load(name) for name in SHIPPED}


@pytest.fixture(scope="module")
def exported(tmp_path_factory, shipped):
    """Both shipped models exported by ``python -m experiments.export_onnx --model NAME`` run in
    another directory: ``{name: (cwd, onnx path, report, stdout, folder before, after)}``."""
    from experiments import export_onnx as cli

    out = {}
    mp = pytest.MonkeyPatch()
    try:
        for name in SHIPPED:
            cwd = tmp_path_factory.mktemp(name)
            mp.chdir(cwd)
            folder = ck.SHIPPED_DIR / name
            before = snapshot(folder)
            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                code = cli.main(["--model", name, "--out", "sub/m.onnx", "--verify", str(VERIFY),
                                 "--report", "r.json"])
            assert code == 0, buf.getvalue()
            report = json.loads((cwd / "r.json").read_text())
            out[name] = (cwd, cwd / "sub" / "m.onnx", report, buf.getvalue(), before, snapshot(folder))
    finally:
        mp.undo()
    return out


def test_channel_names_follow_the_models_split():
    """The documented channel order is the one model.split / centre_maps read."""
    for centre in (0, 1):
        names = co.channel_names(centre)
        assert len(names) == M.channels(centre) and len(set(names)) == len(names)
        index = np.arange(len(names), dtype=np.float32)[None, None]  # channel k holds k
        heat, paf = M.split(index)
        assert [names[int(k)] for k in np.asarray(heat).reshape(-1)] == ["heatmap_tl", "heatmap_tr", "heatmap_br",
                                                                         "heatmap_bl"]
        limbs = [names[int(k)] for k in np.asarray(paf).reshape(-1)]
        assert limbs[:2] == ["paf_tl_tr_x", "paf_tl_tr_y"] and limbs[-2:] == ["paf_bl_tl_x", "paf_bl_tl_y"]
        if centre:
            c, reg = M.centre_maps(index)
            assert names[int(np.asarray(c).reshape(-1)[0])] == "centre_heatmap"
            assert [names[int(k)] for k in np.asarray(reg).reshape(-1)] == ["log_distance_m", "sin_2yaw", "cos_2yaw"]


@pytest.mark.parametrize("name", list(SHIPPED))
def test_the_traced_twin_gives_the_shipped_weights_outputs(shipped, images, name):
    variables, config, _, _ = shipped[name]
    x = images[:8].astype(np.float32) / 255.0
    want = co.run_jax(variables, config.arch, x)
    got = co.run_jax(variables, config.arch, x, twin=True)
    assert want.shape == (8, 60, 80, M.channels(config.centre_head))
    assert float(np.abs(want).max()) > 0.5  # trained maps, not zeros
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)
    assert co.check_twin(variables, config.arch, x) <= 1e-6


def test_upsampling_pads_and_crops_like_the_model():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 7, 3))
    for shape in ((10, 14), (11, 15), (12, 14), (9, 13)):
        np.testing.assert_array_equal(np.asarray(co.upsample_to(x, shape)), np.asarray(M._upsample_to(x, shape)))


def test_an_odd_input_size_exports_and_matches_onnxruntime():
    """A size whose poolings drop rows and columns: the decoder pads by edge values (Split + Concat)."""
    from gatejax.detectors.corners.train import CornerConfig

    config = CornerConfig(depth=2, width=4, stride=2, centre_head=1, image_size=(54, 38))
    variables = random_variables(config.arch, config.image_size, 3)
    x = jax.random.uniform(jax.random.PRNGKey(1), (5, 38, 54, 3))
    want = co.run_jax(variables, config.arch, np.asarray(x))
    np.testing.assert_allclose(co.run_jax(variables, config.arch, np.asarray(x), twin=True), want, atol=1e-6, rtol=0)
    m = co.convert(variables, config)
    assert ox.graph_problems(m, image_size=(54, 38), output_name="maps", output_dims=(19, 27, 16)) == []
    assert not {n.op_type for n in m.graph.node} & {"Shape", "Pad"}
    # static shapes only: an Expand (seen when other tests ran first in the same process) must
    # broadcast to a constant shape, never to one computed from the input
    consts = {i.name for i in m.graph.initializer} | {o for n in m.graph.node if n.op_type == "Constant" for o in n.output}
    assert all(n.input[1] in consts for n in m.graph.node if n.op_type == "Expand")
    np.testing.assert_allclose(ox.run_onnx(ox.session(m), np.asarray(x)), want, atol=co.ATOL, rtol=0)
    with pytest.raises(co.ExportError, match=r"has shape \(4,\) but the corner UNet depth 2, width 8, stride 2 "
                                             r"with the centre head needs \(8,\)"):
        co.convert(variables, CornerConfig(depth=2, width=8, stride=2, centre_head=1, image_size=(54, 38)))
    with pytest.raises(co.ExportError, match="variables lack .* needed by the corner UNet depth 3"):
        co.convert(variables, CornerConfig(depth=3, width=4, stride=2, centre_head=1, image_size=(54, 38)))


@pytest.mark.parametrize("name", list(SHIPPED))
def test_shipped_corner_models_export_by_name_and_verify(exported, name):
    cwd, path, report, stdout, before, after = exported[name]
    centre = SHIPPED[name]
    v = report["verify"]
    assert report["family"] == co.FAMILY and report["centre_head"] == centre and report["onnxruntime_warnings"] == []
    assert v["images"] == VERIFY and v["max_abs_diff"] <= co.ATOL and v["within_atol"]
    assert len(v["max_abs_diff_per_channel"]) == M.channels(centre)
    # the decoded gates are a meaningful comparison (there are gates) and the same on both outputs
    assert v["gates_jax"] >= VERIFY // 2 and v["images_with_gate"] >= VERIFY // 3
    assert v["gates_onnx"] == v["gates_jax"] and v["images_gates_identical"] == VERIFY and v["decoded_identical"]
    assert v["gate_corner_max_abs_diff_px"] <= co.CORNER_TOL_PX
    assert v["pnp"]["solved_jax"] > 0 and v["pnp"]["solved_identical"]
    assert v["pnp"]["distance_m_max_abs_diff"] < 1e-3 and v["pnp"]["center_px_max_abs_diff"] < 1e-2
    assert ("centres" in v) == bool(centre)
    if centre:
        assert v["centres"]["peaks_jax"] > 0 and v["centres"]["identical"]
    assert f"the same in {VERIFY} of {VERIFY} images" in stdout
    # outputs only where asked: the shipped folder untouched, the working directory holds only them
    assert after == before
    assert sorted(str(p.relative_to(cwd)) for p in cwd.rglob("*")) == ["r.json", "sub", "sub/m.onnx"]


@pytest.mark.parametrize("name", list(SHIPPED))
def test_the_written_graph_is_clean_documented_and_matches_jax(exported, shipped, images, name):
    _, path, _, _, _, _ = exported[name]
    variables, config, step, meta = shipped[name]
    centre = SHIPPED[name]
    m = onnx.load(str(path))
    channels = M.channels(centre)
    assert ox.graph_problems(m, image_size=(160, 120), output_name="maps", output_dims=(60, 80, channels)) == []
    (inp,), (out,) = m.graph.input, m.graph.output
    assert (inp.name, ox.value_dims(inp)) == ("images", ["batch", 120, 160, 3])
    assert (out.name, ox.value_dims(out)) == ("maps", ["batch", 60, 80, channels])
    assert not {n.op_type for n in m.graph.node} & {"Shape", "Gather", "Expand", "Pad"}  # static shapes only
    assert [(o.domain, o.version) for o in m.opset_import] == [("", ox.DEFAULT_OPSET)]
    meta_onnx = ox.read_metadata(m)
    assert meta_onnx["gatejax.family"] == "corner-unet"
    assert meta_onnx["gatejax.input"] == gx.input_spec((160, 120))  # GateNet's graph's input
    assert meta_onnx["gatejax.input"]["range"] == [0.0, 1.0] and meta_onnx["gatejax.input"]["dtype"] == "float32"
    assert meta_onnx["gatejax.output"]["channels"] == list(co.channel_names(centre))
    assert meta_onnx["gatejax.output"]["shape"] == ["batch", 60, 80, channels]
    assert meta_onnx["gatejax.camera"] == fisheye.camera_to_dict(fisheye.camera_from_dict(meta["camera"]))
    assert meta_onnx["gatejax.camera"]["fx"] == pytest.approx(meta["camera"]["fx"])
    assert meta_onnx["gatejax.step"] == step
    assert meta_onnx["gatejax.corner_config"] == json.loads(json.dumps(config.to_dict()))
    decoding = meta_onnx["gatejax.decoding"]
    assert decoding["in_graph"] is False and decoding["corners"]["settings"]["threshold"] == config.peak_threshold
    assert ("centres" in decoding) == bool(centre)
    assert "PnP" in decoding["pose"]["method"] and "decode" in m.doc_string
    # the file runs in onnxruntime with any batch and gives JAX's maps
    x = images[-5:].astype(np.float32) / 255.0
    want = co.run_jax(variables, config.arch, x)
    sess = ox.session(path)
    for batch in (1, 5):
        np.testing.assert_allclose(ox.run_onnx(sess, x, batch=batch), want, atol=co.ATOL, rtol=0)
    # the graph itself, without onnxruntime's fusions
    np.testing.assert_allclose(ox.run_onnx(ox.session(m, optimize=False), x[:2]), want[:2], atol=co.ATOL, rtol=0)


def test_compare_sees_a_changed_gate(shipped, images):
    """The decoded comparison can fail: a corner heatmap's peak moved in one image."""
    variables, config, _, _ = shipped["corners-unet-synth10k"]
    x = images.astype(np.float32) / 255.0  # the command's images: the same gates, PnP compiled once
    out = co.run_jax(variables, config.arch, x)
    camera = fisheye.authors_camera((160, 120))
    same = co.compare(out.copy(), out, config, camera)
    assert same["decoded_identical"] and same["max_abs_diff"] == 0.0
    k = int(np.argmax([float(o[..., 0].max()) for o in out]))  # the image with the strongest TL peak
    bad = out.copy()
    bad[k, ..., 0] = np.roll(bad[k, ..., 0], 3, axis=1)  # TL heatmap shifted 3 cells (6 px)
    r = co.compare(bad, out, config, camera)
    assert not r["within_atol"] and not r["decoded_identical"]
    assert r["images_gates_identical"] == len(x) - 1 and r["images_gates_differ"] == [k]


@pytest.mark.parametrize("name", list(SHIPPED))
@pytest.mark.parametrize("flag", [["--fold-bn"], ["--grid", "3x4"]])
def test_gatenet_options_are_refused_for_a_corner_model(tmp_path, capsys, monkeypatch, name, flag):
    from experiments import export_onnx as cli

    monkeypatch.chdir(tmp_path)
    code = cli.main(["--model", name, "--out", "m.onnx", *flag])
    what = "a corner UNet with the centre head (16 output channels)" if SHIPPED[name] else \
        "a corner UNet (12 output channels)"
    assert_clear_error(code, capsys.readouterr().err, flag[0], name, what)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("case", ["out-is-a-directory", "parent-is-a-file", "inside-a-shipped-model",
                                  "report-is-a-directory"])
def test_bad_outputs_are_one_line_errors(tmp_path, capsys, monkeypatch, case):
    from experiments import export_onnx as cli

    monkeypatch.chdir(tmp_path)
    (tmp_path / "d").mkdir()
    (tmp_path / "f").write_text("x")
    name = "corners-unet-synth10k"
    before = snapshot(ck.SHIPPED_DIR / name)
    argv, fragment = {
        "out-is-a-directory": (["--out", "d"], "--out d is a directory"),
        "parent-is-a-file": (["--out", "f/sub/m.onnx"], "is a file"),
        "inside-a-shipped-model": (["--out", str(ck.SHIPPED_DIR / name / "m.onnx")],
                                   f"inside the shipped model {name}"),
        "report-is-a-directory": (["--out", "m.onnx", "--report", "d"], "--report d is a directory"),
    }[case]
    code = cli.main(["--model", name, "--verify", "0", *argv])
    assert_clear_error(code, capsys.readouterr().err, fragment)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d", "f"] and list((tmp_path / "d").iterdir()) == []
    assert snapshot(ck.SHIPPED_DIR / name) == before


def test_help_names_both_families(capsys):
    from experiments import export_onnx as cli

    assert cli.main(["--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--model NAME_OR_PATH" in text and "GateNet, a Table I baseline or the corner UNet" in text
    assert "--checkpoint" not in text  # the old spelling, still read, is not shown
