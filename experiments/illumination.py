"""A detector under test-time illumination: Table I's figures at several exposure gains.

    python -m experiments.illumination --model NAME_OR_RUN [--data DIR] [--split test]
        [--gains 0.3,0.5,0.75,1,1.5,2] [--threshold T] [--filters none,pencil,sobel,canny]
        [--json OUT] [--no-progress]

``--model`` is any detector (``gatejax.detectors``: a shipped model's name, a run folder or
a checkpoint, of any family). Without ``--data`` the dataset the model was trained on is
used (an error where it no longer exists). For every gain the images of ``--split`` are
multiplied by it, rounded to 8 bits and clipped (``gatejax.detectors.illumination``:
a camera's output at that exposure; labels unchanged) and the detector scored on them as
``experiments.evaluate`` scores it (``gatejax.detectors.scoring.score``, at the model's
threshold unless ``--threshold``): gain 1 gives evaluate's figures exactly. It prints one
row per gain: the single-gate errors (E_c, E_d m, E_theta rad; Eq. 2 on the ``single`` scene
label) and precision / recall over all labels.

Then, without a network, how much each of ``--filters`` (PencilNet's input filters,
``gatejax.detectors.input_filters``) moves under each gain on the same images:
``sum |f(gain x) - f(x)| / sum |f(x)|`` (``none``: the image itself; ``--filters ''``: skip).
``--json OUT`` writes every figure (per gain: the overall and per-label Table I).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from gatejax import cli

DEFAULT_GAINS = "0.3,0.5,0.75,1,1.5,2"
SINGLE = "single"


def parse_gains(text: str) -> list[float]:
    """``'0.3,1,2'`` -> ``[0.3, 1.0, 2.0]``: finite numbers > 0, repeats dropped (argparse type)."""
    import argparse

    try:
        gains = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated gains such as 0.5,1,2, got {text!r}") from None
    if not gains or any(not (math.isfinite(g) and g > 0) for g in gains):
        raise argparse.ArgumentTypeError(f"gains must be finite numbers > 0, got {text!r}")
    return list(dict.fromkeys(gains))


def parse_filters(text: str) -> list[str]:
    """``'pencil,canny'`` -> names of ``gatejax.detectors.input_filters.NAMES`` (argparse type)."""
    import argparse

    from gatejax.detectors.input_filters import NAMES

    names = list(dict.fromkeys(v.strip() for v in str(text).split(",") if v.strip()))
    unknown = [n for n in names if n not in NAMES]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown filter(s) {', '.join(unknown)}; choose from {', '.join(NAMES)}")
    return names


def parse_args(argv=None):
    ap = cli.Parser(prog="python -m experiments.illumination", description=__doc__.split("\n\n")[0],
                    formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
                    epilog="\n\n".join(__doc__.split("\n\n")[2:]))
    cli.add_model_argument(ap)
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: the one the model was trained on)")
    ap.add_argument("--split", default="test", choices=("train", "val", "test", "all"))
    ap.add_argument("--gains", type=parse_gains, default=parse_gains(DEFAULT_GAINS),
                    help=f"comma-separated exposure gains (default {DEFAULT_GAINS})")
    ap.add_argument("--threshold", type=float, default=None,
                    help="detection confidence threshold (default: the model's own, e.g. 0.7 for GateNet)")
    ap.add_argument("--filters", type=parse_filters, default=None,
                    help="input filters whose change under the gains is shown (default all; '' for none)")
    ap.add_argument("--json", type=Path, default=None, help="write every figure here as JSON")
    cli.add_progress_argument(ap)
    args = ap.parse_args(argv)
    if args.threshold is not None and not 0.0 < args.threshold < 1.0:
        ap.error(f"--threshold must be in (0, 1), got {args.threshold}")
    if args.json is not None and args.json.is_dir():
        ap.error(f"--json {args.json} is a folder; give the file to write")
    if args.filters is None:
        from gatejax.detectors.input_filters import NAMES

        args.filters = list(NAMES)
    return args


def data_root(det, given: Path | None) -> Path:
    """``given``, else the dataset the model records; :class:`cli.UsageError` where neither exists."""
    if given is not None:
        return given
    saved = det.meta.get("data")
    if not saved:
        raise cli.UsageError(f"{det.name} records no dataset; pass --data DIR")
    if not Path(saved).exists():
        raise cli.UsageError(f"the dataset {saved} that {det.name} was trained on does not exist (here); "
                             "pass --data DIR to score on another copy")
    return Path(saved)


def _f(v, digits: int) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def gain_table(rows: list[dict]) -> str:
    """One line per gain: single-gate E_c, E_d, E_theta and all-label precision, recall."""
    head = ["gain", "single E_c", "single E_d (m)", "single E_theta (rad)", "precision", "recall", "TP", "FP", "FN"]
    lines = [head]
    for r in rows:
        s, o = r["labels"].get(SINGLE, {}), r["overall"]
        lines.append([f"{r['gain']:g}", _f(s.get("e_c"), 3), _f(s.get("e_d"), 3), _f(s.get("e_theta"), 3),
                      _f(o["precision"], 3), _f(o["recall"], 3), str(o["tp"]), str(o["fp"]), str(o["fn"])])
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(line, widths)) for line in lines)


def change_table(gains: list[float], change: dict[str, list[float]]) -> str:
    """Gains (rows) by filters: :func:`gatejax.detectors.illumination.filter_change`."""
    names = list(change)
    lines = [["gain", *names]] + [[f"{g:g}", *(_f(change[n][i], 3) for n in names)] for i, g in enumerate(gains)]
    widths = [max(len(line[i]) for line in lines) for i in range(len(lines[0]))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(line, widths)) for line in lines)


@cli.guard
def main(argv=None) -> int:
    args = parse_args(argv)
    from tqdm import tqdm

    from gatejax import detectors
    from gatejax.data import splits
    from gatejax.detectors import illumination, scoring
    from gatejax.training.storage import clean_json

    det = detectors.load(args.model, args.threshold)
    if args.json is not None and detectors.is_shipped(args.json):
        raise cli.UsageError(f"{args.json} is inside a shipped model's folder (checkpoints/); write elsewhere")
    root = data_root(det, args.data)
    data = splits.load_data(root, det.image_size, need_train=False)
    indices = scoring.split_indices(data, args.split)
    rows = []
    for gain in tqdm(args.gains, desc="gains", leave=False, disable=args.no_progress):
        scored = scoring.score(det, illumination.with_gain(data, gain, indices), args.split, det.threshold)
        rows.append({"gain": gain, "overall": scored.result["overall"], "labels": scored.result["labels"]})
    images = data.ds.images[indices]
    change = {name: [illumination.filter_change(images, name, g) for g in args.gains]
              for name in tqdm(args.filters, desc="filters", leave=False, disable=args.no_progress)}
    print(f"illumination: {det.describe()}, step {int(det.step)}")
    print(f"on {root} ({args.split} split, {len(indices)} images); images x gain, rounded to 8 bits and clipped")
    if not any(SINGLE in r["labels"] for r in rows):
        print(f"(the data has no '{SINGLE}' scene label: the single-gate columns are empty)")
    print()
    print(gain_table(rows))
    if change:
        print("\ninput-filter change under the gain, sum |f(gain x) - f(x)| / sum |f(x)| (no network)")
        print(change_table(args.gains, change))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(clean_json(
            {"model": det.name, "family": det.family, "checkpoint": str(det.path), "step": int(det.step),
             "data": str(root), "data_fingerprint": data.fingerprint, "split": args.split,
             "images": int(len(indices)), "threshold": det.threshold, "gains": rows,
             "filter_change": {"gains": args.gains, **change}}), indent=1) + "\n")
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
