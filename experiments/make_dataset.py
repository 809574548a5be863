"""Render the synthetic fisheye gate dataset in the AU-DR format.

    python -m experiments.make_dataset --out data/synth --samples 10000 --seed 0 --size 160x120
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from gatejax.cli import parse_size


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.make_dataset", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="output folder (created)")
    ap.add_argument("--samples", type=int, default=1000, help="number of images (default 1000)")
    ap.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives byte-identical output")
    ap.add_argument("--size", type=parse_size, default=(160, 120), help="stored image size WxH (default 160x120)")
    ap.add_argument("--supersample", type=int, default=2, help="rays per pixel side for anti-aliasing (default 2)")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    ap.add_argument("--force", action="store_true", help="write into a non-empty --out")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ph = ap.add_argument_group("harder photometric settings (defaults: the training set's, byte-identical)")
    ph.add_argument("--exposure", type=float, default=1.0,
                    help="multiplies the drawn exposure gain (0.55-1.35); < 1 is darker (default 1)")
    ph.add_argument("--blur-prob", type=float, default=0.3,
                    help="probability of motion blur per image (default 0.3)")
    ph.add_argument("--blur-extra", type=int, default=0,
                    help="pixels added to the drawn blur half-length of 1-3 px (default 0)")
    ph.add_argument("--noise-scale", type=float, default=1.0,
                    help="multiplies the drawn sensor-noise std of 0.5-3%% of full scale (default 1)")
    args = ap.parse_args(argv)
    if args.samples <= 0:
        ap.error("--samples must be positive")
    if args.supersample < 1:
        ap.error("--supersample must be >= 1")
    from gatejax.data.shading import Photometric

    try:
        photometric = Photometric(args.exposure, args.blur_prob, args.blur_extra, args.noise_scale)
    except ValueError as e:
        ap.error(str(e).replace("blur_extra_px", "--blur-extra").replace("blur_prob", "--blur-prob")
                 .replace("noise_scale", "--noise-scale").replace("exposure", "--exposure"))
    if args.out.exists() and any(args.out.iterdir()) and not args.force:
        ap.error(f"{args.out} exists and is not empty (use --force to overwrite)")

    from gatejax.data import synthetic

    t0 = time.perf_counter()
    synthetic.generate_dataset(
        args.out,
        samples=args.samples,
        seed=args.seed,
        size=args.size,
        supersample=args.supersample,
        workers=args.workers,
        progress=not args.quiet,
        photometric=photometric,
    )
    dt = time.perf_counter() - t0
    workers = args.workers or min(os.cpu_count() or 1, args.samples)
    print(f"wrote {args.samples} samples to {args.out} in {dt:.1f} s ({args.samples / dt:.0f} img/s, {workers} workers)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
