"""Export GateNet's inference function to ONNX and verify it with onnxruntime.

    python -m experiments.export_onnx --checkpoint CKPT --out model.onnx [--fold-bn] [--verify 1000]
    python -m experiments.export_onnx --grid 2x2 --init-steps 30 --out m.onnx --verify 1000

The graph and its fixes are described in :mod:`gatejax.onnx_export`: input ``images``
float32 ``(batch, H, W, 3)`` NHWC in ``[0, 1]``, output ``predictions`` ``(batch, R, C, 5)``,
opset 13, dynamic batch, ``gatejax.*`` metadata (grid, input size, camera, lambdas, training
config). ``--verify N`` compares onnxruntime with ``jax.jit(model.apply_eval)`` on N
synthetic test images (dataset seed 1, never used for training). Exit code 0 when the
graph is clean (and, with ``--verify``, within 1e-5 of JAX with identical detections), 1
when a check fails, 2 on a bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from gatejax import fisheye, inference
from gatejax import onnx_export as ox
from gatejax.cli import UsageError, Parser, guard, parse_grid
from gatejax.train import TrainConfig


def briefly_trained(config: TrainConfig, steps: int, train_samples: int = 320, seed: int = 0):
    """Variables after ``steps`` Adam steps on a small synthetic training set (seed ``seed``).

    For checking the exporter without a checkpoint: not a useful detector, but its weights,
    BatchNorm statistics and outputs are not the initial ones.
    """
    from gatejax import train
    from gatejax.data import audr
    from gatejax.data.cache import default_dataset

    state = train.create_train_state(jax.random.PRNGKey(config.seed), config, max(steps, 1))
    if steps:
        ds = audr.read_dataset(default_dataset(train_samples, seed, config.image_size, progress=False),
                               size=config.image_size)
        arrays = {k: getattr(ds, k) for k in ("images", "center_px", "distance_m", "yaw_rad", "mask")}
        rng = np.random.default_rng(seed)
        for _ in range(steps):
            idx = rng.choice(len(ds), config.batch_size, replace=False)
            state, _ = train.train_step(state, train.select(arrays, idx), config.lambdas)
    return state.variables, int(state.step)


def synthetic_test_images(n: int, size, seed: int = 1) -> np.ndarray:
    """``n`` uint8 synthetic images (a dataset of seed ``seed``, not the training seed 0)."""
    from gatejax.data import audr
    from gatejax.data.cache import default_dataset

    return audr.read_dataset(default_dataset(n, seed, tuple(size), progress=False), size=tuple(size)).images[:n]


def read_camera(path: Path, size) -> fisheye.Camera:
    """A camera JSON file (``fisheye.camera_to_dict`` format), scaled to ``size``."""
    try:
        return inference.camera_or_authors(json.loads(path.read_text()), size, str(path))[0]
    except (OSError, json.JSONDecodeError, ValueError, TypeError) as e:
        raise UsageError(f"camera file {path}: {e}") from None


def parse_args(argv=None) -> argparse.Namespace:
    ap = Parser(prog="python -m experiments.export_onnx", description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="training checkpoint to export")
    src.add_argument("--init-steps", type=int, metavar="K",
                     help="no checkpoint: random init + K training steps (for checking the exporter)")
    ap.add_argument("--grid", type=parse_grid, default=None,
                    help="RxC; with --checkpoint it must match the checkpoint's grid (default: the checkpoint's / 3x4)")
    ap.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    ap.add_argument("--fold-bn", action="store_true", help="fold BatchNorm into the convolutions")
    ap.add_argument("--opset", type=int, default=ox.DEFAULT_OPSET, help=f"ONNX opset (default {ox.DEFAULT_OPSET})")
    ap.add_argument("--camera", type=Path, default=None,
                    help="camera JSON to store (default: the checkpoint's; else the authors' calibration, said so)")
    ap.add_argument("--verify", type=int, default=0, metavar="N",
                    help="compare onnxruntime with JAX on N synthetic test images (seed 1)")
    ap.add_argument("--report", type=Path, default=None, help="write the verification result as JSON")
    args = ap.parse_args(argv)
    if args.init_steps is not None and args.init_steps < 0:
        ap.error(f"--init-steps must be >= 0, got {args.init_steps}")
    if args.verify < 0:
        ap.error(f"--verify must be >= 0, got {args.verify}")
    if args.opset < 13:
        ap.error(f"--opset must be >= 13 (the lowest opset the exporter is tested with), got {args.opset}")
    return args


@guard
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.checkpoint is not None:
        net = inference.load(args.checkpoint, args.grid)
        variables, config, step, camera, note = net
    else:
        config = TrainConfig(grid=args.grid or (3, 4))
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
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB): grid {rows}x{cols}, opset "
          f"{args.opset}, BatchNorm {'folded' if args.fold_bn else 'kept'}, {len(m.graph.node)} nodes, "
          f"{time.perf_counter() - t0:.1f} s")
    warnings = ox.onnxruntime_warnings(m)
    print(f"onnxruntime warnings: {len(warnings)}" + "".join(f"\n  {w}" for w in warnings))
    result: dict[str, Any] = {"onnx": str(args.out), "grid": [rows, cols], "fold_bn": args.fold_bn,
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
    if args.report is not None:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
