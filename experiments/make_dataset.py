"""Render a synthetic fisheye gate dataset in the AU-DR format: independent scenes, or frames of flights.

    python -m experiments.make_dataset --out data/synth --samples 10000 --seed 0 --size 160x120
    python -m experiments.make_dataset --kind flights --out data/flights --flights 30 --split random
    python -m experiments.make_dataset --kind flights --out data/flights-fw --flights 30 --split flight
    python -m experiments.make_dataset --kind flights --resplit data/flights --split flight --out data/flights-fw

``--kind scenes`` (the default): every image an independent scene, six balanced scene
labels (``gatejax.data.synthetic``). ``--kind flights``: an AU-DR-like set, the frames of
``--flights`` flights through ``--tracks`` random gate tracks, each track in its own hall
(``gatejax.data.flights``), every ``--every``-th frame of the 50 Hz flight; frames that show
no gate are left out. ``--split random`` splits the frames 60/10/30 at random as AU-DR
is; ``flight`` holds out whole flights, ``track`` whole tracks (hall and gate layout);
``--resplit SRC`` writes a rendered flight set under another split without rendering again
(the same samples, ``images/`` a link to SRC's, the split a render with that ``--split``
and seed would give). Both
kinds write the same record fields and a scene label per image, so ``experiments.train
--data DIR`` trains on either.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from gatejax.cli import parse_size

KINDS = ("scenes", "flights")
PHOTOMETRIC_DEFAULTS = {"exposure": 1.0, "blur_prob": 0.3, "blur_extra": 0, "noise_scale": 1.0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.make_dataset", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--out", required=True, type=Path, help="output folder (created)")
    ap.add_argument("--kind", choices=KINDS, default="scenes",
                    help="independent scenes or flight frames (default scenes)")
    ap.add_argument("--samples", type=int, default=None, help="scenes: number of images (default 1000)")
    ap.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives byte-identical output")
    ap.add_argument("--size", type=parse_size, default=(160, 120), help="stored image size WxH (default 160x120)")
    ap.add_argument("--supersample", type=int, default=2, help="rays per pixel side for anti-aliasing (default 2)")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    ap.add_argument("--force", action="store_true", help="write into a non-empty --out")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    fl = ap.add_argument_group("flights (--kind flights)")
    fl.add_argument("--flights", type=int, default=30, help="number of flights (default 30)")
    fl.add_argument("--tracks", type=int, default=None, help="gate tracks, each in its own hall (default flights / 3)")
    fl.add_argument("--every", type=int, default=10, help="keep every N-th frame of the 50 Hz flights (default 10)")
    fl.add_argument("--laps", type=int, default=1, help="laps per flight (default 1)")
    fl.add_argument("--resplit", type=Path, default=None, metavar="SRC",
                    help="re-split the flight set SRC into --out (no rendering; --seed defaults to SRC's)")
    fl.add_argument("--split", choices=("random", "flight", "track"), default="random",
                    help="random 60/10/30 over frames (AU-DR's), or whole flights / tracks held out (default random)")
    ph = ap.add_argument_group("harder photometric settings, scenes only "
                               "(defaults: the training set's, byte-identical)")
    ph.add_argument("--exposure", type=float, default=1.0,
                    help="multiplies the drawn exposure gain (0.55-1.35); < 1 is darker (default 1)")
    ph.add_argument("--blur-prob", type=float, default=0.3,
                    help="probability of motion blur per image (default 0.3)")
    ph.add_argument("--blur-extra", type=int, default=0,
                    help="pixels added to the drawn blur half-length of 1-3 px (default 0)")
    ph.add_argument("--noise-scale", type=float, default=1.0,
                    help="multiplies the drawn sensor-noise std of 0.5-3%% of full scale (default 1)")
    args = ap.parse_args(argv)
    if args.supersample < 1:
        ap.error("--supersample must be >= 1")
    if args.workers is not None and args.workers < 1:
        ap.error("--workers must be >= 1")
    if args.out.exists() and not args.out.is_dir():
        ap.error(f"{args.out} exists and is not a folder")
    if args.out.exists() and any(args.out.iterdir()) and not args.force:
        ap.error(f"{args.out} exists and is not empty (use --force to overwrite)")
    if args.resplit is not None:
        if args.kind != "flights":
            ap.error("--resplit needs --kind flights")
        return _resplit(ap, args, argv)
    if args.kind == "flights":
        return _flights(ap, args)

    if args.samples is None:
        args.samples = 1000
    if args.samples <= 0:
        ap.error("--samples must be positive")
    from gatejax.data.shading import Photometric

    try:
        photometric = Photometric(args.exposure, args.blur_prob, args.blur_extra, args.noise_scale)
    except ValueError as e:
        ap.error(str(e).replace("blur_extra_px", "--blur-extra").replace("blur_prob", "--blur-prob")
                 .replace("noise_scale", "--noise-scale").replace("exposure", "--exposure"))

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
    print(f"wrote {args.samples} samples to {args.out} in {dt:.1f} s "
          f"({args.samples / dt:.0f} img/s, {workers} workers)")
    return 0


def _resplit(ap: argparse.ArgumentParser, args, argv) -> int:
    from gatejax.data import flights

    given = argv if argv is not None else sys.argv[1:]
    seed = args.seed if any(a == "--seed" or a.startswith("--seed=") for a in given) else None
    if not (args.resplit / flights.FLIGHTS_FILE).is_file():
        ap.error(f"--resplit {args.resplit}: no {flights.FLIGHTS_FILE} there (a set from --kind flights)")
    if args.out.resolve() == args.resplit.resolve():
        ap.error("--out must differ from --resplit")
    summary = flights.resplit(args.resplit, args.out, args.split, seed)
    splits = " / ".join(f"{k} {v}" for k, v in summary["splits"].items())
    print(f"wrote {summary['samples']} samples of {args.resplit} to {args.out} (images linked), split {args.split}: {splits}")
    return 0


def _flights(ap: argparse.ArgumentParser, args) -> int:
    if args.samples is not None:
        ap.error("--samples is for --kind scenes; a flight set's size follows --flights, --every and --laps")
    given = {"exposure": args.exposure, "blur_prob": args.blur_prob, "blur_extra": args.blur_extra,
             "noise_scale": args.noise_scale}
    changed = [k for k, v in given.items() if v != PHOTOMETRIC_DEFAULTS[k]]
    if changed:
        ap.error(f"--{changed[0].replace('_', '-')} is for --kind scenes only")
    for name in ("flights", "every", "laps"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1")
    tracks = max(1, args.flights // 3) if args.tracks is None else args.tracks
    if tracks < 1 or tracks > args.flights:
        ap.error(f"--tracks must be in 1..--flights ({args.flights}), got {tracks}")
    groups = args.flights if args.split == "flight" else tracks
    if args.split != "random" and groups < 3:
        ap.error(f"--split {args.split} needs at least 3 {args.split}s (one per split), got {groups}")

    from gatejax.data import flights

    t0 = time.perf_counter()
    summary = flights.generate_flight_dataset(args.out, flights=args.flights, seed=args.seed, tracks=tracks,
                                              size=args.size, supersample=args.supersample, every=args.every,
                                              laps=args.laps, split=args.split, workers=args.workers,
                                              progress=not args.quiet)
    dt = time.perf_counter() - t0
    workers = args.workers or min(os.cpu_count() or 1, summary["frames_planned"])
    splits = " / ".join(f"{k} {v}" for k, v in summary["splits"].items())
    scenes = ", ".join(f"{k} {v}" for k, v in summary["scenes"].items())
    print(f"wrote {summary['samples']} samples ({summary['frames_planned'] - summary['samples']} of "
          f"{summary['frames_planned']} frames showed no gate) from {args.flights} flights over {tracks} tracks "
          f"to {args.out} in {dt:.1f} s ({summary['frames_planned'] / dt:.1f} frames/s, {workers} workers)")
    print(f"split {args.split}: {splits}; scenes: {scenes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
