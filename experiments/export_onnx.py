"""Export a detector's network to ONNX and verify it with onnxruntime against JAX.

    python -m experiments.export_onnx --model NAME_OR_PATH --out model.onnx [--fold-bn] [--verify 1000]
    python -m experiments.export_onnx --grid 2x2 --init-steps 30 --out m.onnx --verify 1000
    python -m experiments.export_onnx --init-steps 0 --input-filter pencil --out p.onnx --verify 200

``--model`` is a shipped model's name (``gatenet-3x4-synth40k``,
``corners-unet-synth10k``, ``corners-centres-synth10k``: found from any working directory)
or a checkpoint path; the family comes from the checkpoint's metadata:

* GateNet (:mod:`gatejax.detectors.gatenet.onnx_export`): output ``predictions`` ``(batch, R, C, 5)``, decoded
  with :func:`gatejax.detectors.gatenet.encoding.decode`; ``--fold-bn`` folds BatchNorm into the convolutions,
  ``--grid`` checks the checkpoint's grid;
* a Table I baseline family trained by ``experiments.train --arch NAME``
  (:mod:`gatejax.detectors.baselines.onnx`): GateNet's output and decoding, BatchNorm kept
  (``--fold-bn`` is refused), verified within ``gatejax.detectors.baselines.onnx.ATOL``;
* the corner UNet, with or without its centre head (:mod:`gatejax.detectors.corners.onnx`): output
  ``maps`` ``(batch, h, w, 12 | 16)``, the raw heatmaps and fields; their decoding (peaks,
  PAF grouping, PnP, centre peaks) stays in Python and is described in the graph's
  ``gatejax.decoding`` metadata. ``--fold-bn`` and ``--grid`` are refused.

Every graph takes ``images`` float32 ``(batch, H, W, 3)`` NHWC in ``[0, 1]`` (resize and /255
outside), opset 13, dynamic batch, ``gatejax.*`` metadata (family, input, output channels,
input filter, camera, config); a GateNet or a baseline trained on a filtered input
(``experiments.train --input-filter pencil|sobel|canny``) has that filter inside the graph,
between the RGB input and the network, traced from the function training and the detectors
run (``gatejax.detectors.gatenet.train.network_input``). ``--verify N`` (default 1000) compares
onnxruntime with JAX's eval apply (after the filter) on N synthetic test images (dataset seed 1, never used for
training; rendered into a temporary folder): the maximum absolute difference, bounded (GateNet 1e-5, the baselines 1e-4,
the corner maps 5e-5: ``gatejax.detectors.corners.onnx.ATOL``), and the decoded detections (GateNet's cells; the corner gates
with their PnP pose, and the centre peaks), identical.
Nothing is written but ``--out`` and ``--report``. Exit code 0 when the graph is clean and
the checks pass, 1 when a check fails, 2 on a bad input.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from gatejax.cli import Parser, UsageError, add_alias, guard, parse_grid
from gatejax.detectors import input_filters
from gatejax.detectors.gatenet import inference
from gatejax.detectors.gatenet import onnx_export as ox
from gatejax.detectors.gatenet.train import TrainConfig
from gatejax.geometry import fisheye


def _rendered(n: int, seed: int, size) -> np.ndarray:
    """The uint8 images of ``n`` synthetic scenes of ``seed``, rendered into a temporary folder
    (the images of ``default_dataset(n, seed, size)``: each scene draws from its own generator)."""
    from gatejax.data import audr, synthetic

    with tempfile.TemporaryDirectory(prefix="gatejax-export-") as tmp:
        root = Path(tmp) / "synthetic"
        synthetic.generate_dataset(root, samples=n, seed=seed, size=tuple(size), progress=False)
        return audr.read_dataset(root, size=tuple(size), cache=False).images[:n]


def briefly_trained(config: TrainConfig, steps: int, train_samples: int = 320, seed: int = 0):
    """Variables after ``steps`` Adam steps on a small synthetic training set (seed ``seed``).

    For checking the exporter without a checkpoint: not a useful detector, but its weights,
    BatchNorm statistics and outputs are not the initial ones.
    """
    from gatejax.data import audr, synthetic
    from gatejax.detectors.gatenet import train

    state = train.create_train_state(jax.random.PRNGKey(config.seed), config, max(steps, 1))
    if steps:
        with tempfile.TemporaryDirectory(prefix="gatejax-export-") as tmp:
            root = Path(tmp) / "synthetic"
            synthetic.generate_dataset(root, samples=train_samples, seed=seed, size=config.image_size, progress=False)
            ds = audr.read_dataset(root, size=config.image_size, cache=False)
        arrays = {k: getattr(ds, k) for k in ("images", "center_px", "distance_m", "yaw_rad", "mask")}
        rng = np.random.default_rng(seed)
        for _ in range(steps):
            idx = rng.choice(len(ds), config.batch_size, replace=False)
            state, _ = train.train_step(state, train.select(arrays, idx), config.lambdas)
    return state.variables, int(state.step)


def synthetic_test_images(n: int, size, seed: int = 1) -> np.ndarray:
    """``n`` uint8 synthetic images (a dataset of seed ``seed``, not the training seed 0)."""
    return _rendered(n, seed, size)


def read_camera(path: Path, size) -> fisheye.Camera:
    """A camera JSON file (``fisheye.camera_to_dict`` format), scaled to ``size``."""
    try:
        return inference.camera_or_authors(json.loads(path.read_text()), size, str(path))[0]
    except (OSError, json.JSONDecodeError, ValueError, TypeError) as e:
        raise UsageError(f"camera file {path}: {e}") from None


def check_output(path: Path | None, flag: str) -> None:
    """UsageError unless ``path`` can be written as a file: not a directory, not inside a shipped
    model's folder, its folder existing or creatable (nothing is created here)."""
    if path is None:
        return
    from gatejax.detectors.gatenet.checkpoint import SHIPPED_DIR

    if path.is_dir():
        raise UsageError(f"{flag} {path} is a directory; give the file to write")
    target = path.resolve()
    if SHIPPED_DIR.is_dir():
        for shipped in SHIPPED_DIR.iterdir():
            if shipped.is_dir() and target.is_relative_to(shipped.resolve()):
                raise UsageError(f"{flag} {path} is inside the shipped model {shipped.name} "
                                 f"({shipped}); write it elsewhere")
    parent = target.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"{flag} {path}: cannot create its folder, {parent} is a file")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {path}: cannot create it in {parent} (not writable)")


def parse_args(argv=None) -> argparse.Namespace:
    ap = Parser(prog="python -m experiments.export_onnx", description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", dest="model", metavar="NAME_OR_PATH",
                     help="shipped model name or checkpoint path to export (GateNet, a Table I baseline or the "
                          "corner UNet, told apart by its metadata)")
    add_alias(src, "--checkpoint", dest="model")
    src.add_argument("--init-steps", type=int, metavar="K",
                     help="no checkpoint: a GateNet from random init + K training steps (for checking the exporter)")
    ap.add_argument("--grid", type=parse_grid, default=None,
                    help="GateNet RxC; with --model it must match the checkpoint's grid (default: the checkpoint's "
                         "/ 3x4)")
    ap.add_argument("--input-filter", default=None, metavar="NAME",
                    help="with --init-steps: the GateNet's input filter (none, pencil, sobel, canny; default none), "
                         "exported inside the graph; a checkpoint brings its own")
    ap.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    ap.add_argument("--fold-bn", action="store_true", help="GateNet: fold BatchNorm into the convolutions")
    ap.add_argument("--opset", type=int, default=ox.DEFAULT_OPSET, help=f"ONNX opset (default {ox.DEFAULT_OPSET})")
    ap.add_argument("--camera", type=Path, default=None,
                    help="camera JSON to store (default: the checkpoint's; else the authors' calibration, said so)")
    ap.add_argument("--verify", type=int, default=1000, metavar="N",
                    help="compare onnxruntime with JAX on N synthetic test images (seed 1; default 1000, 0: skip)")
    ap.add_argument("--report", type=Path, default=None, help="write the verification result as JSON")
    args = ap.parse_args(argv)
    if args.init_steps is not None and args.init_steps < 0:
        ap.error(f"--init-steps must be >= 0, got {args.init_steps}")
    if args.input_filter is not None:
        if args.init_steps is None:
            ap.error("--input-filter goes with --init-steps; a checkpoint is exported with its own filter")
        try:
            input_filters.check(args.input_filter)
        except ValueError as e:
            ap.error(f"--input-filter: {e}")
    if args.verify < 0:
        ap.error(f"--verify must be >= 0, got {args.verify}")
    if args.opset < 13:
        ap.error(f"--opset must be >= 13 (the lowest opset the exporter is tested with), got {args.opset}")
    return args


def corner_meta(path: Path) -> dict[str, Any] | None:
    """The metadata of a corner checkpoint at ``path``; ``None`` for anything else (GateNet's)."""
    from gatejax.detectors.corners import checkpoint as cck
    from gatejax.detectors.gatenet.checkpoint import CheckpointError

    try:
        return cck.read_meta(path)
    except CheckpointError:
        return None


def export_gatenet(args, path: Path | None) -> tuple[bool, dict[str, Any]]:
    if path is not None:
        variables, config, step, camera, note = inference.load(path, args.grid)
    else:
        config = TrainConfig(grid=args.grid or (3, 4), input_filter=args.input_filter or "none")
        variables, step = briefly_trained(config, args.init_steps)
        camera, note = inference.camera_or_authors(None, config.image_size, "--init-steps (no checkpoint)")
    if args.camera is not None:
        camera, note = read_camera(args.camera, config.image_size), None
    if note:
        print(f"note: {note}; that camera goes into the ONNX metadata (--camera FILE stores another)")
    t0 = time.perf_counter()
    m = ox.save(variables, config, args.out, fold_bn=args.fold_bn, opset=args.opset,
                camera=fisheye.camera_to_dict(camera), step=step)
    rows, cols = config.grid
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB): GateNet grid {rows}x{cols}, opset "
          f"{args.opset}, BatchNorm {'folded' if args.fold_bn else 'kept'}{filter_words(config)}, "
          f"{len(m.graph.node)} nodes, {time.perf_counter() - t0:.1f} s")
    warnings = ox.onnxruntime_warnings(m)
    print(f"onnxruntime warnings: {len(warnings)}" + "".join(f"\n  {w}" for w in warnings))
    result: dict[str, Any] = {"onnx": str(args.out), "family": "gatenet", "model": args.model,
                              "grid": [rows, cols], "fold_bn": args.fold_bn, "input_filter": config.input_filter,
                              "opset": args.opset, "step": step, "camera_note": note,
                              "onnxruntime_warnings": warnings}
    ok = not warnings
    if args.verify:
        v = result["verify"] = ox.verify(m, variables, config, synthetic_test_images(args.verify, config.image_size))
        print(f"verify on {v['images']} images: max |onnx - jax| = {v['max_abs_diff']:.2e} "
              f"(<= {ox.ATOL:g}: {v['within_atol']}); detections {v['detections_onnx']} vs {v['detections_jax']}, "
              f"identical: {v['detection_masks_identical']}; min |conf - threshold| = "
              f"{v['min_conf_margin_to_threshold']:.2e}")
        ok = ok and v["within_atol"] and v["detection_masks_identical"]
    return ok, result


def export_baseline(args, path: Path, arch: str) -> tuple[bool, dict[str, Any]]:
    """A Table I baseline family's checkpoint (``TrainConfig.arch``) by GateNet's route, BatchNorm kept."""
    from gatejax.detectors.baselines import onnx as bonnx
    from gatejax.detectors.gatenet import detector

    if args.fold_bn:
        raise UsageError(f"--fold-bn is GateNet's; {args.model} is a {arch} model, exported with its BatchNorm "
                         "(drop --fold-bn)")
    variables, config, step, camera, note = detector.load_baseline(path)
    if args.grid is not None and tuple(args.grid) != tuple(config.grid):
        raise UsageError(f"checkpoint {path} is for grid {config.grid[0]}x{config.grid[1]}, not --grid "
                         f"{args.grid[0]}x{args.grid[1]}")
    if args.camera is not None:
        camera, note = read_camera(args.camera, config.image_size), None
    if note:
        print(f"note: {note}; that camera goes into the ONNX metadata (--camera FILE stores another)")
    t0 = time.perf_counter()
    m = bonnx.convert(arch, variables, config, camera=fisheye.camera_to_dict(camera), step=step, opset=args.opset)
    ox.write(m, args.out)
    rows, cols = config.grid
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB): {arch} grid {rows}x{cols}, opset "
          f"{args.opset}, BatchNorm kept{filter_words(config)}, {len(m.graph.node)} nodes, "
          f"{time.perf_counter() - t0:.1f} s")
    warnings = ox.onnxruntime_warnings(m)
    print(f"onnxruntime warnings: {len(warnings)}" + "".join(f"\n  {w}" for w in warnings))
    result: dict[str, Any] = {"onnx": str(args.out), "family": arch, "model": args.model, "grid": [rows, cols],
                              "fold_bn": False, "input_filter": config.input_filter, "opset": args.opset,
                              "step": step, "camera_note": note, "onnxruntime_warnings": warnings}
    ok = not warnings
    if args.verify:
        images = synthetic_test_images(args.verify, config.image_size)
        v = result["verify"] = bonnx.verify(m, arch, variables, config, images)
        print(f"verify on {v['images']} images: max |onnx - jax| = {v['max_abs_diff']:.2e} "
              f"(<= {v['atol']:g}: {v['within_atol']}); detections {v['detections_onnx']} vs {v['detections_jax']}, "
              f"identical: {v['detection_masks_identical']}; min |conf - threshold| = "
              f"{v['min_conf_margin_to_threshold']:.2e}")
        ok = ok and v["within_atol"] and v["detection_masks_identical"]
    return ok, result


def gatenet_arch(path: Path) -> str:
    """The ``arch`` of a GateNet-driver checkpoint at ``path`` (``gatenet`` for GateNet itself)."""
    from gatejax.detectors.gatenet import checkpoint as ck

    return ck.config_of(ck.read_meta(path), str(path)).arch


def filter_words(config: TrainConfig) -> str:
    """``", the pencil input filter in the graph"`` for a filtered model, ``""`` otherwise."""
    return "" if config.input_filter == "none" else f", the {config.input_filter} input filter in the graph"


def export_corners(args, path: Path, meta: dict[str, Any]) -> tuple[bool, dict[str, Any]]:
    from gatejax.detectors.corners import checkpoint as cck
    from gatejax.detectors.corners import model as M
    from gatejax.detectors.corners import onnx as co
    from gatejax.detectors.gatenet.checkpoint import CheckpointError

    config = meta.get("config")
    what = co.describe(config.get("centre_head", 0) if isinstance(config, dict) else 0)
    for flag, given in (("--fold-bn", args.fold_bn), ("--grid", args.grid is not None)):
        if given:
            raise UsageError(f"{flag} is an option of GateNet's export; {args.model} is {what}, whose graph "
                             f"is exported without it (drop {flag})")
    variables, config, step, meta = cck.load(path)
    try:
        camera, note = inference.camera_or_authors(meta.get("camera"), config.image_size, f"checkpoint {path}")
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path}: bad camera in its metadata: {e}") from None
    if args.camera is not None:
        camera, note = read_camera(args.camera, config.image_size), None
    if note:
        print(f"note: {note}; that camera goes into the ONNX metadata (--camera FILE stores another)")
    t0 = time.perf_counter()
    m = co.save(variables, config, args.out, opset=args.opset, camera=fisheye.camera_to_dict(camera), step=step)
    h, w = M.output_shape(config.image_size, config.stride)
    channels = M.channels(config.centre_head)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB): {what}, output maps {h}x{w}x{channels} "
          f"(stride {config.stride}), opset {args.opset}, {len(m.graph.node)} nodes, {time.perf_counter() - t0:.1f} s")
    warnings = ox.onnxruntime_warnings(m)
    print(f"onnxruntime warnings: {len(warnings)}" + "".join(f"\n  {w}" for w in warnings))
    result: dict[str, Any] = {"onnx": str(args.out), "family": co.FAMILY, "model": args.model,
                              "centre_head": int(config.centre_head), "output_shape": [h, w, channels],
                              "opset": args.opset, "step": step, "camera_note": note,
                              "onnxruntime_warnings": warnings}
    ok = not warnings
    if args.verify:
        images = synthetic_test_images(args.verify, config.image_size)
        v = result["verify"] = co.verify(m, variables, config, images, camera)
        p = v["pnp"]
        print(f"verify on {v['images']} images: max |onnx - jax| = {v['max_abs_diff']:.2e} "
              f"(<= {co.ATOL:g}: {v['within_atol']}); gates {v['gates_onnx']} vs {v['gates_jax']}, the same in "
              f"{v['images_gates_identical']} of {v['images']} images (corners within "
              f"{v['gate_corner_max_abs_diff_px']:.1e} px); PnP solved {p['solved_onnx']} vs {p['solved_jax']}, "
              f"max diff centre {p['center_px_max_abs_diff']:.1e} px, distance {p['distance_m_max_abs_diff']:.1e} m, "
              f"yaw {p['yaw_rad_max_abs_diff']:.1e} rad")
        if "centres" in v:
            c = v["centres"]
            print(f"  centre peaks {c['peaks_onnx']} vs {c['peaks_jax']}, the same in {c['images_identical']} of "
                  f"{v['images']} images (within {c['xy_px_max_abs_diff']:.1e} px, distance "
                  f"{c['distance_m_max_abs_diff']:.1e} m, yaw {c['yaw_rad_max_abs_diff']:.1e} rad)")
        ok = ok and v["within_atol"] and v["decoded_identical"]
    return ok, result


@guard
def main(argv=None) -> int:
    args = parse_args(argv)
    check_output(args.out, "--out")
    check_output(args.report, "--report")
    path = meta = None
    if args.model is not None:
        from gatejax.detectors.gatenet.checkpoint import resolve

        path = resolve(args.model)
        meta = corner_meta(path)
    arch = gatenet_arch(path) if path is not None and meta is None else "gatenet"
    if meta is not None:
        ok, result = export_corners(args, path, meta)
    elif arch != "gatenet":
        ok, result = export_baseline(args, path, arch)
    else:
        ok, result = export_gatenet(args, path)
    if args.report is not None:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
