"""Detect gates in an image, a folder of images or a video with any trained detector.

    python -m experiments.predict --model corners-centres-d4-synth10k SOURCE --out DETECTIONS.json [--draw DIR]
    python -m experiments.predict --list

SOURCE is an image file, a folder (its images in name order: .png .jpg .jpeg .bmp .tif
.tiff .webp) or a video OpenCV can read. Frames of another size than the network input are
resized to it (nearest, as the dataset reader resizes) and the positions are given back in
the frame's own pixels; a frame whose aspect ratio differs from the input's is warned
about once (the network then sees a stretched lens).

Writes ``DETECTIONS.json``: the model, its family, threshold and input size, and per frame
its file (or video frame index), size and gates (centre px, distance m, yaw rad,
confidence, GateNet grid cell, source, and the four corners where the family finds them),
and ``DETECTIONS.csv`` beside it, one row per gate. With ``--draw DIR`` each frame is also
written with its gates drawn (centre, corners, distance and yaw). The model's operating
threshold is used unless ``--threshold`` says otherwise.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

from gatejax import cli

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
CSV_COLUMNS = ("frame", "file", "gate", "source", "confidence", "center_x_px", "center_y_px", "distance_m", "yaw_rad",
               *(f"{c}_{a}_px" for c in ("tl", "tr", "br", "bl") for a in ("x", "y")))


def frame_source(source: Path):
    """``(count, iterator of (label, frame RGB or None))`` of an image, a folder or a video;
    :class:`cli.UsageError` when it is none of these."""
    import cv2

    def read(path: Path):
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        return None if img is None else img[..., ::-1].copy()

    if not source.exists():
        raise cli.UsageError(f"{source} does not exist")
    if source.is_dir():
        files = sorted(p for p in source.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise cli.UsageError(f"{source} holds no images ({' '.join(IMAGE_SUFFIXES)})")
        return len(files), ((p.name, read(p)) for p in files)
    if source.suffix.lower() in IMAGE_SUFFIXES:
        img = read(source)
        if img is None:
            raise cli.UsageError(f"{source} is not an image OpenCV can read")
        return 1, iter([(source.name, img)])
    cap = cv2.VideoCapture(str(source))
    if not cap.isOpened():
        raise cli.UsageError(f"{source} is neither an image, a folder nor a video OpenCV can read")
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None

    def frames():
        i = 0
        try:
            while True:
                ok, img = cap.read()
                if not ok:
                    return
                yield i, img[..., ::-1].copy()
                i += 1
        finally:
            cap.release()

    return count, frames()


def draw(frame_rgb, gates):
    """The frame (BGR, for cv2.imwrite) with its gates: corners and their quad, the centre, and
    ``distance m / yaw deg`` beside it."""
    import cv2
    import numpy as np

    img = np.ascontiguousarray(frame_rgb[..., ::-1])
    scale = max(1.0, img.shape[1] / 320.0)
    thick = max(1, int(round(scale)))
    colours = {"corners": (0, 220, 0), "centres": (0, 200, 255), "gatenet": (255, 140, 0)}
    for g in gates:
        colour = colours.get(g.source, (255, 255, 255))
        if g.corners_px is not None:
            pts = np.asarray(g.corners_px)
            for a in range(4):
                b = (a + 1) % 4
                if g.corners_present[a] and g.corners_present[b]:
                    cv2.line(img, tuple(int(round(v)) for v in pts[a]), tuple(int(round(v)) for v in pts[b]),
                             colour, thick, cv2.LINE_AA)
            for p, seen in zip(pts, g.corners_present):
                if seen:
                    cv2.circle(img, (int(round(p[0])), int(round(p[1]))), 2 * thick, colour, -1, cv2.LINE_AA)
        c = (int(round(g.center_px[0])), int(round(g.center_px[1])))
        cv2.drawMarker(img, c, colour, cv2.MARKER_CROSS, int(8 * scale), thick)
        text = f"{g.distance_m:.1f}m {np.degrees(g.yaw_rad):+.0f}deg"
        cv2.putText(img, text, (c[0] + int(4 * scale), c[1] - int(4 * scale)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.3 * scale, colour, thick, cv2.LINE_AA)
    return img


def csv_rows(frames: list[dict]):
    """One CSV row per gate of every frame (:data:`CSV_COLUMNS`)."""
    for f in frames:
        for k, g in enumerate(f["gates"]):
            corners = [""] * 8
            if "corners_px" in g:
                corners = [f"{v:.2f}" if seen else "" for (x, y), seen in zip(g["corners_px"], g["corners_present"])
                           for v in (x, y)]
            yield [f["frame"], f.get("file") or "", k, g["source"], f"{g['confidence']:.4f}",
                   f"{g['center_px'][0]:.2f}", f"{g['center_px'][1]:.2f}", f"{g['distance_m']:.3f}",
                   f"{g['yaw_rad']:.4f}", *corners]


def build_parser() -> cli.Parser:
    ap = cli.Parser(prog="python -m experiments.predict", description=__doc__.split("\n\n")[0],
                    formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
                    epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("source", type=Path, nargs="?", help="an image, a folder of images or a video")
    cli.add_model_argument(ap, default="corners-centres-d4-synth10k")
    ap.add_argument("--out", type=Path, default=None, help="detections JSON to write (a CSV is written beside it)")
    ap.add_argument("--draw", type=Path, default=None, metavar="DIR", help="also write each frame with its gates drawn")
    ap.add_argument("--threshold", type=float, default=None, help="detection threshold (default: the model's own)")
    ap.add_argument("--batch", type=int, default=64, help="frames per network call (default 64)")
    ap.add_argument("--force", action="store_true", help="replace an existing --out file")
    cli.add_progress_argument(ap)
    ap.add_argument("--list", action="store_true", help="list the shipped models and exit")
    return ap


@cli.guard
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    from gatejax import detectors

    if args.list:
        for name, line in detectors.list_shipped():
            print(line)
        return 0
    if args.source is None or args.out is None:
        ap.error("SOURCE and --out are required (or --list)")
    if args.threshold is not None and not 0.0 < args.threshold < 1.0:
        raise cli.UsageError(f"--threshold must be in (0, 1), got {args.threshold}")
    if args.batch < 1:
        raise cli.UsageError(f"--batch must be >= 1, got {args.batch}")
    if args.out.is_dir():
        raise cli.UsageError(f"--out {args.out} is a folder; give the JSON file to write")
    if args.out.suffix.lower() != ".json":
        raise cli.UsageError(f"--out {args.out} must end in .json (the CSV is written beside it)")
    if args.out.exists() and not args.force:
        raise cli.UsageError(f"--out {args.out} exists; pass --force to replace it")
    if args.draw is not None and args.draw.exists() and not args.draw.is_dir():
        raise cli.UsageError(f"--draw {args.draw} is a file, not a folder")
    for target in [args.out] + ([args.draw] if args.draw is not None else []):
        if detectors.is_shipped(target):
            raise cli.UsageError(f"{target} is inside a shipped model's folder (checkpoints/); write elsewhere")
    count, frames = frame_source(args.source)

    import cv2
    from tqdm import tqdm

    det = detectors.load(args.model, args.threshold)
    print(det.describe())
    if det.camera_note:
        print(f"note: {det.camera_note}")
    if args.draw is not None:
        args.draw.mkdir(parents=True, exist_ok=True)
    w, h = det.image_size
    records, skipped, warned = [], [], set()
    bar = tqdm(total=count, desc="frames", unit="frame", disable=args.no_progress or (count or 0) <= 1, leave=False)

    def flush(chunk):
        found = det.detect([f for _, f in chunk])
        for (label, frame), gates in zip(chunk, found):
            fh, fw = frame.shape[:2]
            if (fw, fh) != (w, h) and (fw, fh) not in warned:
                warned.add((fw, fh))
                aspect = abs(fw / fh - w / h) / (w / h)
                print(f"note: {fw}x{fh} frames resized to the input {w}x{h} (nearest); positions in the frame's "
                      "pixels" + (f"; their aspect ratio differs by {100 * aspect:.0f} %: the network sees a "
                                  "stretched lens" if aspect > 0.01 else ""))
            rec = {"frame": len(records), "file": label if isinstance(label, str) else None,
                   "video_frame": label if not isinstance(label, str) else None, "size": [fw, fh],
                   "gates": [g.to_dict() for g in gates]}
            records.append(rec)
            if args.draw is not None:
                stem = Path(label).stem if isinstance(label, str) else f"frame_{label:06d}"
                cv2.imwrite(str(args.draw / f"{stem}.png"), draw(frame, gates))
        bar.update(len(chunk))

    chunk = []
    for label, frame in frames:
        if frame is None:
            skipped.append(label)
            bar.update(1)
            continue
        chunk.append((label, frame))
        if len(chunk) == args.batch:
            flush(chunk)
            chunk = []
    if chunk:
        flush(chunk)
    bar.close()
    if not records:
        raise cli.UsageError(f"no frame of {args.source} could be read")
    n_gates = sum(len(r["gates"]) for r in records)
    out = {"model": det.name, "family": det.family, "threshold": det.threshold, "input_size": [w, h],
           "source": str(args.source), "frames": records, "skipped": skipped,
           "gates": n_gates}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    csv_path = args.out.with_suffix(".csv")
    with csv_path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(CSV_COLUMNS)
        writer.writerows(csv_rows(records))
    if skipped:
        print(f"warning: {len(skipped)} file(s) could not be read and were skipped: {', '.join(map(str, skipped[:5]))}"
              + (" ..." if len(skipped) > 5 else ""), file=sys.stderr)
    print(f"{len(records)} frame(s), {n_gates} gate(s); wrote {args.out} and {csv_path}"
          + (f", drawings in {args.draw}" if args.draw is not None else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
