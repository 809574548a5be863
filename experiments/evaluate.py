"""Evaluate a checkpoint: Table I of the paper (E_c, E_d, E_theta per scene), detection, fps.

    python -m experiments.evaluate --checkpoint checkpoints/NAME [--data DIR] [--split test]
        [--threshold 0.7] [--json OUT.json] [--markdown OUT.md]

``--checkpoint`` is a run folder (its ``best`` checkpoint), a ``best``/``latest`` or step
folder, or an inference checkpoint. Without ``--data`` the dataset the run was trained on
is used; when it no longer exists that is an error (never a silent switch to other data). Errors are Eq. 2 scored on ground-truth gate cells;
detections are cells with confidence above the threshold (``gatejax.metrics``).
Throughput is frames per second at batch 1 on this machine, counting resize (nearest, from
the stored image size), normalisation, inference and decoding, as Table I's fps.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from gatejax import cli

LABEL_TITLES = {"single": "single gate", "multiple": "multiple gate", "close": "too close",
                "too_close": "too close", "far": "too far", "partial": "partial", "occlusion": "occlusion"}


def throughput(variables, config, frames: list[np.ndarray], threshold: float, repeats: int = 200) -> dict:
    """Frames per second of the single-frame pipeline resize -> /255 -> network -> decode."""
    import cv2
    import jax
    import jax.numpy as jnp

    from gatejax import encoding, model

    size = tuple(config.image_size)

    @jax.jit
    def infer(image_u8):
        pred = model.apply_eval(variables, image_u8[None].astype(jnp.float32) / 255.0, config.grid)[0]
        return encoding.decode(pred, threshold, size)

    def once(frame):
        small = cv2.resize(frame, size, interpolation=cv2.INTER_NEAREST)
        det = jax.device_get(infer(small))
        return det.center_px[det.mask], det.distance_m[det.mask], det.yaw_rad[det.mask]

    for frame in frames[:5]:
        once(frame)  # compile and warm up
    t0 = time.perf_counter()
    for i in range(repeats):
        once(frames[i % len(frames)])
    dt = time.perf_counter() - t0
    return {"fps": repeats / dt, "frames": repeats, "batch": 1,
            "source_size": [int(frames[0].shape[1]), int(frames[0].shape[0])], "input_size": list(size)}


def source_frames(data, indices: np.ndarray, limit: int = 50) -> list[np.ndarray]:
    """Up to ``limit`` stored images at their own size (RGB); the resized ones if unreadable."""
    import cv2

    frames = []
    root = Path(data.root)
    for i in indices[:limit]:
        img = None
        if data.ds.image_names:
            img = cv2.imread(str(root / "images" / data.ds.image_names[i]), cv2.IMREAD_COLOR)
        frames.append(data.ds.images[i] if img is None else img[..., ::-1].copy())
    return frames


def _f(v, digits=2) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def format_tables(result: dict, markdown: bool) -> str:
    """Table I's layout (method, #, fps, then E_c E_d E_theta per scene) and a detection table."""
    labels = list(result["labels"])
    title = [LABEL_TITLES.get(l, l) for l in labels]
    row = ["GateNet (gatejax)", f"{result['params'] / 1000:.1f}K", f"{result['fps']['fps']:.0f}"]
    for l in labels:
        g = result["labels"][l]
        row += [_f(g["e_c"]), _f(g["e_d"]), _f(g["e_theta"])]
    o = result["overall"]
    row += [_f(o["e_c"]), _f(o["e_d"]), _f(o["e_theta"])]
    head1 = ["", "", ""] + [c for t in title + ["all"] for c in (t, "", "")]
    head2 = ["method", "#", "fps"] + ["E_c", "E_d", "E_theta"] * (len(labels) + 1)
    det_head = ["scene", "samples", "gates", "precision", "recall", "FN %", "TP", "FP", "FN"]
    det_rows = []
    for name, g in [*((LABEL_TITLES.get(l, l), result["labels"][l]) for l in labels), ("all", o)]:
        det_rows.append([name, str(g["n_samples"]), str(g["n_gates"]), _f(g["precision"], 3), _f(g["recall"], 3),
                         _f(g["false_negative_pct"], 1), str(g["tp"]), str(g["fp"]), str(g["fn"])])
    thr = f"threshold {result['threshold']:g}"
    if markdown:
        def md(rows):
            lines = ["| " + " | ".join(r) + " |" for r in rows]
            lines.insert(1, "|" + "---|" * len(rows[0]))
            return "\n".join(lines)
        head = ["method", "#", "fps"] + [f"{t} {e}" for t in title + ["all"] for e in ("E_c", "E_d", "E_θ")]
        return (f"Errors (Eq. 2, {result['split']} split, {o['n_samples']} samples)\n\n" + md([head, row])
                + f"\n\nDetection ({thr})\n\n" + md([det_head, *det_rows]) + "\n")

    def text(rows):
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows)

    return (f"Errors (Eq. 2, {result['split']} split, {o['n_samples']} samples)\n" + text([head1, head2, row])
            + f"\n\nDetection ({thr})\n" + text([det_head, *det_rows]))


@cli.guard
def main(argv=None) -> int:
    ap = cli.Parser(prog="python -m experiments.evaluate", description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="run folder, best/latest folder or step folder")
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: the one the run was trained on)")
    ap.add_argument("--split", default="test", choices=("train", "val", "test", "all"))
    ap.add_argument("--threshold", type=float, default=0.7, help="detection confidence threshold (default 0.7)")
    ap.add_argument("--json", type=Path, default=None, help="JSON output (default CKPT_RUN/eval-SPLIT.json)")
    ap.add_argument("--markdown", type=Path, default=None, help="Markdown output (default: the JSON path with .md)")
    ap.add_argument("--fps-frames", type=int, default=200, help="frames timed for the throughput (default 200)")
    args = ap.parse_args(argv)
    if not 0.0 < args.threshold < 1.0:
        raise cli.UsageError(f"--threshold must be in (0, 1), got {args.threshold}")
    if args.fps_frames < 1:
        raise cli.UsageError(f"--fps-frames must be >= 1, got {args.fps_frames}")

    from gatejax import checkpoint, driver, model
    from gatejax.data import splits

    state, config, meta = driver.load_for_eval(args.checkpoint)
    data_root = args.data
    if data_root is None:
        saved = meta.get("data")
        if not saved:
            raise cli.UsageError(f"{args.checkpoint} records no dataset; pass --data DIR")
        data_root = Path(saved)
        if not data_root.exists():
            raise cli.UsageError(f"the dataset {data_root} that {args.checkpoint} was trained on does not exist "
                                 "(here); pass --data DIR to evaluate on another copy")
    data = splits.load_data(data_root, config.image_size)
    if args.data is None and meta.get("data_fingerprint") not in (None, data.fingerprint):
        print(f"warning: {data_root} changed since training (fingerprint {meta['data_fingerprint']} then, "
              f"{data.fingerprint} now)", file=sys.stderr)
    indices = data.split(args.split)
    if len(indices) == 0:
        raise cli.UsageError(f"the {args.split} split of {data_root} is empty")

    result_tables, _, _ = driver.assess(state, data, indices, args.threshold, config.lambdas)
    fps = throughput(state.variables, config, source_frames(data, indices), args.threshold, args.fps_frames)
    result = {
        "checkpoint": str(args.checkpoint), "step": int(state.step), "epoch": meta.get("epoch"),
        "data": str(data_root), "data_fingerprint": data.fingerprint, "split": args.split,
        "threshold": args.threshold, "params": model.count_params(state.params), "fps": fps,
        "loss": result_tables["loss"], "overall": result_tables["overall"], "labels": result_tables["labels"],
        "config": config.to_dict(),
    }
    print(format_tables(result, markdown=False))
    ckpt = args.checkpoint
    own = (ckpt / "best").is_dir() or (ckpt / "latest").is_dir() or any(
        p.name.isdigit() and p.is_dir() for p in ckpt.iterdir())  # a run folder or an inference checkpoint
    run_dir = ckpt if own else ckpt.parent
    json_path = args.json or run_dir / f"eval-{args.split}.json"
    md_path = args.markdown or json_path.with_suffix(".md")
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(checkpoint.clean_json(result), indent=1) + "\n")
    md_path.write_text(format_tables(result, markdown=True))
    print(f"\nwrote {json_path} and {md_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
