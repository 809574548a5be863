"""The GateNet paper's Table I families side by side: parameters, latency here, and trained runs' errors.

    python -m experiments.table1 [--runs NAME=RUN_DIR,...] [--runs-dir runs/table1] [--json OUT]
        [--families ARCH,...] [--repeats 50] [--no-onnx] [--grid 3x4] [--size 160x120] [--markdown]
    python -m experiments.table1 --params-only [--json OUT]

Every family of ``gatejax.detectors.baselines`` (GateNet, ADRNet-mod, BB-mod, Morales-mod,
Darknet-mod) with GateNet's output layer: its trainable parameters at the input size beside
Table I's count and Jetson TX2 rate; its batch-1 latency on this CPU (the jitted eval-mode
forward pass on one image, median of ``--repeats`` after a warm-up; and the same network
exported to ONNX and run by ONNX Runtime where the export packages are installed); and, for
each trained run of it, single-gate E_c / E_d / E_theta and precision / recall over all
labels, then every scene label, on the test split of the data the run was trained on
(``gatejax.detectors.scoring.score``, as ``experiments.evaluate`` scores), beside the paper's
GateNet row. A family without a run shows its parameters and latency and says "not trained".

Runs are trained by ``python -m experiments.train --arch NAME``. ``--runs`` names them one by
one (``NAME=RUN_DIR``); ``--runs-dir`` takes every run folder under it, named
``<arch>-<regime>`` (``runs/table1/bb-mod-flights``). The family is read from each checkpoint;
the regime is the name without the family's prefix. ``--params-only`` prints the parameter
columns alone (no timing, no scoring). Latency is measured now, on this machine at its
current load (printed beside it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gatejax import cli


def parse_runs(text: str) -> dict[str, Path]:
    """``'NAME=DIR,NAME2=DIR2'`` -> ``{NAME: Path(DIR), ...}`` (argparse type)."""
    out = {}
    for item in (t.strip() for t in str(text).split(",")):
        name, sep, folder = item.partition("=")
        if not item or not sep or not name.strip() or not folder.strip():
            raise argparse.ArgumentTypeError(f"expected NAME=RUN_DIR[,NAME=RUN_DIR...], got {item!r}")
        out[name.strip()] = Path(folder.strip())
    return out


def build_parser() -> cli.Parser:
    ap = cli.Parser(prog="python -m experiments.table1", description=__doc__.split("\n\n")[0],
                    formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--params-only", action="store_true", help="the parameter columns only (no timing, no scoring)")
    ap.add_argument("--runs", type=parse_runs, action="append", default=[], metavar="NAME=RUN_DIR[,...]",
                    help="trained run folders by name (<arch>-<regime>); repeatable")
    ap.add_argument("--runs-dir", type=Path, default=None, metavar="DIR",
                    help="every run folder under DIR, each named <arch>-<regime> (e.g. runs/table1)")
    ap.add_argument("--families", type=lambda t: [v.strip() for v in t.split(",") if v.strip()], default=None,
                    metavar="ARCH,...", help="only these families (default: every one of gatejax.detectors.baselines)")
    ap.add_argument("--repeats", type=int, default=50, help="timed batch-1 calls per family (default 50)")
    ap.add_argument("--no-onnx", action="store_true", help="skip the ONNX Runtime latency")
    ap.add_argument("--json", type=Path, default=None, help="also write the table to this JSON file")
    ap.add_argument("--grid", type=cli.parse_grid, default=(3, 4), help="output grid ROWSxCOLS (default 3x4)")
    ap.add_argument("--size", type=cli.parse_size, default=(160, 120), help="network input WxH (default 160x120)")
    ap.add_argument("--markdown", action="store_true", help="print Markdown tables")
    cli.add_progress_argument(ap)
    return ap


def params_only(args) -> int:
    from gatejax.detectors.baselines.table import format_param_table, param_rows

    try:
        rows = param_rows(args.grid, args.size)
    except ValueError as e:
        raise cli.UsageError(f"--size: {e}") from None
    print(f"Table I parameters at {args.size[0]}x{args.size[1]}, grid {args.grid[0]}x{args.grid[1]} "
          "(trainable parameters; BN stats = BatchNorm running statistics)")
    print(format_param_table(rows, markdown=args.markdown))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        doc = {"grid": list(args.grid), "image_size": list(args.size), "families": rows,
               "not_measured": ["E_c, E_d, E_theta per scene label and data regime",
                                "batch-1 latency (JAX, ONNX Runtime)"]}
        args.json.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


def gather_runs(args) -> dict[str, Path]:
    """The named run folders of ``--runs`` and ``--runs-dir`` (a name given twice is an error)."""
    from gatejax.detectors.baselines.trained import find_runs

    runs: dict[str, Path] = {}
    if args.runs_dir is not None:
        if not args.runs_dir.is_dir():
            raise cli.UsageError(f"--runs-dir {args.runs_dir} is not a folder")
        runs.update(find_runs(args.runs_dir))
        if not runs:
            raise cli.UsageError(f"--runs-dir {args.runs_dir} holds no run folders (none has a best or latest checkpoint)")
    for group in args.runs:
        for name, folder in group.items():
            if name in runs:
                raise cli.UsageError(f"--runs: the name {name} is given twice")
            if not folder.exists():
                raise cli.UsageError(f"--runs {name}={folder}: {folder} does not exist")
            runs[name] = folder
    return runs


@cli.guard
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.repeats < 1:
        raise cli.UsageError(f"--repeats must be >= 1, got {args.repeats}")
    if args.params_only:
        if args.runs or args.runs_dir is not None:
            raise cli.UsageError("--params-only prints the parameter columns alone; drop --runs/--runs-dir")
        return params_only(args)
    if args.json is not None and args.json.is_dir():
        raise cli.UsageError(f"--json {args.json} is a folder; give the file to write")
    from tqdm import tqdm

    from gatejax.detectors import baselines
    from gatejax.detectors.baselines.table import format_table
    from gatejax.detectors.baselines.trained import table
    from gatejax.training.storage import clean_json

    unknown = [a for a in args.families or () if a not in baselines.ARCHS]
    if unknown:
        raise cli.UsageError(f"--families: unknown {', '.join(unknown)}; expected some of {', '.join(baselines.ARCHS)}")
    runs = gather_runs(args)
    bar = (lambda it: tqdm(list(it), desc="timing families", disable=args.no_progress, dynamic_ncols=True))
    try:
        doc = table(runs, args.grid, args.size, args.repeats, onnx=not args.no_onnx, archs=args.families,
                    progress=bar)
    except ValueError as e:  # an input size too small for a family
        raise cli.UsageError(f"--size: {e}") from None
    print(f"Table I at {args.size[0]}x{args.size[1]}, grid {args.grid[0]}x{args.grid[1]}; latency: batch 1 on this "
          f"CPU, median of {args.repeats} after a warm-up, load average {doc['load_average']:.1f}")
    print(format_table(doc, markdown=args.markdown))
    for f in doc["families"]:
        for r in f["runs"]:
            if r["data_changed"]:
                print(f"warning: {r['run']}: its data {r['data']} changed since training", file=sys.stderr)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(clean_json(doc), indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
