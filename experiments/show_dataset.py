"""Draw a mosaic of dataset samples per scene label, with the grid, true centres, distance and yaw.

    python -m experiments.show_dataset data/synth --out mosaic.png [--model NAME]

The labels are drawn in green; with ``--model`` (any detector, ``gatejax.detectors``) its
detections are drawn beside them in red, at the model's threshold.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from gatejax.cli import parse_grid


def draw_sample(image_rgb, centers, distances, yaws, mask, grid, scale=3, color=(0, 255, 0), label=None, predictions=None):
    """An enlarged BGR copy of one sample with grid lines, centres (+ optional predictions)."""
    h, w, _ = image_rgb.shape
    img = cv2.resize(np.ascontiguousarray(image_rgb[..., ::-1]), (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    rows, cols = grid
    for r in range(1, rows):
        y = int(round(r * h / rows * scale))
        cv2.line(img, (0, y), (w * scale - 1, y), (255, 255, 255), 1)
    for c in range(1, cols):
        x = int(round(c * w / cols * scale))
        cv2.line(img, (x, 0), (x, h * scale - 1), (255, 255, 255), 1)

    def mark(cx, cy, d, yaw, col):
        x, y = int(round(cx * scale)), int(round(cy * scale))
        xc, yc = int(np.clip(x, 0, w * scale - 1)), int(np.clip(y, 0, h * scale - 1))
        if (x, y) == (xc, yc):
            cv2.drawMarker(img, (x, y), col, cv2.MARKER_CROSS, 14, 2)
        else:  # outside the image: an arrow on the border points at it
            cv2.arrowedLine(img, (int(w * scale / 2 + (xc - w * scale / 2) * 0.85), int(h * scale / 2 + (yc - h * scale / 2) * 0.85)), (xc, yc), col, 2)
        cv2.putText(img, f"{d:.1f}m {np.degrees(yaw):+.0f}d", (min(xc + 4, w * scale - 90), max(yc - 6, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, cv2.LINE_AA)

    for (cx, cy), d, yaw, m in zip(centers, distances, yaws, mask):
        if m:
            mark(cx, cy, d, yaw, color)
    if predictions is not None:
        for cx, cy, d, yaw in predictions:
            mark(cx, cy, d, yaw, (0, 0, 255))
    if label:
        cv2.putText(img, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 255, 255), 1, cv2.LINE_AA)
    return img


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.show_dataset", description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="an AU-DR dataset folder")
    ap.add_argument("--out", type=Path, default=Path("mosaic.png"), help="output PNG (default mosaic.png)")
    ap.add_argument("--per-label", type=int, default=4, help="samples per scene label (default 4)")
    ap.add_argument("--grid", type=parse_grid, default=(3, 4), help="grid lines to draw, RxC (default 3x4)")
    ap.add_argument("--scale", type=int, default=2, help="enlargement factor (default 2)")
    ap.add_argument("--model", default=None, metavar="NAME_OR_PATH",
                    help="also draw this detector's detections (red), by shipped name or checkpoint path")
    args = ap.parse_args(argv)

    from gatejax.data import audr

    try:
        ds = audr.read_dataset(args.data)
    except audr.DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    det = None
    if args.model is not None:
        from gatejax import detectors

        try:
            det = detectors.load(args.model)
        except detectors.CheckpointError as e:
            print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
            return 2

    def predicted(i):
        if det is None:
            return None
        return [(g.center_px[0], g.center_px[1], g.distance_m, g.yaw_rad) for g in det.detect(ds.images[i])[0]]

    labels = [s for s in dict.fromkeys(ds.scene.tolist())] or [""]
    rows = []
    for lab in sorted(labels):
        idx = np.nonzero(ds.scene == lab)[0][: args.per_label]
        tiles = [
            draw_sample(ds.images[i], ds.center_px[i], ds.distance_m[i], ds.yaw_rad[i], ds.mask[i], args.grid, args.scale, label=f"{lab or 'unlabelled'} #{i}",
                        predictions=predicted(i))
            for i in idx
        ]
        while len(tiles) < args.per_label:
            tiles.append(np.zeros_like(tiles[0]))
        rows.append(np.concatenate(tiles, axis=1))
    mosaic = np.concatenate(rows, axis=0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), mosaic)
    print(f"wrote {args.out} ({len(rows)} labels x {args.per_label} samples"
          + (f"; truth green, {det.name} red)" if det is not None else ")"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
