"""The ego-motion paper's ablation as a sweep: grey only vs grey + edges, and its Canny-threshold grid.

    python -m experiments.sweep_egomotion --out runs/sweep-egomotion [--steps 1000] [--input-size 128 --width 0.5]
        [--lows 50,100,150,200,250 --highs 100,150,200,250,300] [--no-grey-only] [--only NAME,...]
        [--data DIR] [--eval-data DIR] [--print-plan]

Runs (gatejax.egomotion.sweep): ``grey-only`` (the grey stream alone) and ``canny-L-U`` for
every pair of --lows x --highs with L < U (by default the paper's Table 1: 15 pairs), each
trained for --steps steps from the same seed on the training sequence (default: the one
experiments.train_egomotion renders into data/) into OUT/runs/<name>, then evaluated on one
evaluation track, the same for every run: by default eight-eval, rendered once into
OUT/eval-sequence at the training frames' size (--eval-data: any sequence folder). A rerun
with the same arguments skips the runs already evaluated and resumes an interrupted one.
Before training it prints the plan and an estimate (a timed train step and a timed network
call at batch 1 of the base configuration, times the runs left); --print-plan prints them
and stops. At the end: the table of t_rel / RMSE / Eq. 3 loss per configuration beside
the paper's Table 1 (on UZH-FPV track 10), written to OUT/results.md and OUT/results.json.
The defaults (128 px, width 0.5, 1000 steps) are a reduced version of the paper's setting,
which is --input-size 224 --width 1 --steps 13900 (100 epochs).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

from gatejax import cli


def _numbers(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


def build_parser() -> cli.Parser:
    from gatejax.egomotion import sweep as SW
    from gatejax.egomotion.train import EgoConfig

    d = EgoConfig()
    ap = cli.Parser(prog="python -m experiments.sweep_egomotion", description=__doc__.split("\n\n")[0],
                    epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/sweep-egomotion"), help="sweep folder")
    ap.add_argument("--steps", type=int, default=1000, help="optimizer steps per run (default 1000)")
    ap.add_argument("--input-size", type=int, default=128, help="stacks resized to SxS, a multiple of 32 (default 128)")
    ap.add_argument("--width", type=float, default=0.5, help="channel multiplier of the network (default 0.5)")
    ap.add_argument("--lows", type=_numbers, default=",".join(str(v) for v in SW.LOWS),
                    help="Canny lower thresholds (default the paper's 50,100,150,200,250)")
    ap.add_argument("--highs", type=_numbers, default=",".join(str(v) for v in SW.HIGHS),
                    help="Canny upper thresholds (default the paper's 100,150,200,250,300)")
    ap.add_argument("--no-grey-only", action="store_true", help="leave out the grey-only run")
    ap.add_argument("--only", default=None, metavar="NAME,...", help="only these runs of the plan (e.g. grey-only,canny-250-300)")
    ap.add_argument("--data", type=Path, default=None, help="training sequence folder (default: rendered into data/)")
    ap.add_argument("--eval-data", type=Path, default=None,
                    help="evaluation sequence folder (default: eight-eval rendered into OUT/eval-sequence)")
    ap.add_argument("--lr", type=float, default=d.learning_rate, help=f"Adam's learning rate (default {d.learning_rate})")
    ap.add_argument("--batch-size", type=int, default=d.batch_size, help=f"(default {d.batch_size})")
    ap.add_argument("--seed", type=int, default=d.seed, help="initial weights and batch order of every run (default 0)")
    ap.add_argument("--checkpoint-every", type=int, default=250, help="resume checkpoint interval (default 250)")
    ap.add_argument("--estimate-steps", type=int, default=3, help="timed train steps of the estimate (default 3)")
    ap.add_argument("--print-plan", action="store_true", help="print the runs and the estimate, train nothing")
    cli.add_progress_argument(ap, "no progress bars (a log line every 10 steps)")
    return ap


def sequences(args, log, progress):
    """``(train_seq, train_dir, eval_seq, eval_dir)``, rendering the defaults where needed."""
    from tqdm import tqdm

    from experiments.train_egomotion import default_data_dir
    from gatejax.data import tum
    from gatejax.egomotion import driver
    from gatejax.egomotion import sequences as S

    bar = lambda desc: (lambda it: tqdm(it, desc=desc, unit="frame", disable=not progress))  # noqa: E731
    train_dir = args.data
    if train_dir is None:
        train_dir, rendered = driver.ensure_sequence(default_data_dir(S.TRAIN), S.TRAIN, bar("rendering training"))
        if rendered:
            log(f"rendered the training sequence into {train_dir}")
    train_seq = driver.read_sequence(train_dir)
    eval_dir = args.eval_data
    if eval_dir is None:
        size = (tum.read_meta(train_dir).get("spec") or {}).get("camera_size", S.EVAL.camera_size)
        spec = dataclasses.replace(S.EVAL, camera_size=tuple(size))
        eval_dir, rendered = driver.ensure_sequence(args.out / "eval-sequence", spec, bar("rendering evaluation"))
        if rendered:
            log(f"rendered the evaluation track into {eval_dir}")
    return train_seq, train_dir, driver.read_sequence(eval_dir), eval_dir


@cli.guard
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    for name in ("steps", "checkpoint_every", "estimate_steps", "batch_size"):
        if getattr(args, name) < 1:
            raise cli.UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    from gatejax.data import tum
    from gatejax.egomotion import sweep as SW
    from gatejax.egomotion.train import EgoConfig

    try:
        base = EgoConfig(input_size=args.input_size, width=args.width, learning_rate=args.lr,
                         batch_size=args.batch_size, seed=args.seed)
        pairs = SW.canny_grid(args.lows, args.highs)
        only = None if args.only is None else [n.strip() for n in args.only.split(",") if n.strip()]
        runs = SW.plan(base, pairs, grey_only=not args.no_grey_only, only=only)
    except ValueError as e:
        raise cli.UsageError(str(e)) from None
    if not runs:
        raise cli.UsageError("the plan is empty (no pair with lower < upper, and --no-grey-only)")
    progress = not args.no_progress
    log = lambda s: print(s, flush=True)  # noqa: E731
    train_seq, train_dir, eval_seq, eval_dir = sequences(args, log, progress)
    eval_fp = SW.fingerprint(eval_seq)
    left = [r for r in runs if SW.finished(args.out, r, args.steps, eval_fp) is None]
    print(f"plan: {len(runs)} runs of {args.steps} steps ({len(left)} to do) at {args.input_size} px, width "
          f"{args.width:g}, batch {args.batch_size}, seed {args.seed}: {', '.join(r.name for r in runs)}", flush=True)
    print(f"training: {train_dir} ({train_seq.describe()}); evaluation: {eval_dir} ({eval_seq.describe()})", flush=True)
    if left:
        from gatejax.egomotion import driver
        from gatejax.egomotion.sequences import STACK

        t = driver.time_train_step(base, args.estimate_steps)
        ms_pose = SW.time_pose(base)
        poses = len(eval_seq.time_s) - (STACK - 1)
        seconds = SW.estimate(left, args.steps, t["median_s"], poses, ms_pose)
        total = f"{seconds / 3600:.2f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"
        print(f"estimate: {len(left)} runs x ({args.steps} steps x {t['median_s']:.3f} s + {poses} poses x "
              f"{ms_pose:.1f} ms) = {total}, compiles not counted (load average {os.getloadavg()[0]:.2f})", flush=True)
    if args.print_plan:
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    data = {"path": str(train_dir), "spec": tum.read_meta(train_dir).get("spec")}
    results = SW.run(runs, train_seq, eval_seq, args.out, args.steps, args.checkpoint_every, data, log, progress)
    info = {"steps": args.steps, "train_data": str(train_dir), "eval_data": str(eval_dir), "eval_fingerprint": eval_fp,
            "base": base.to_dict(), "load_average": os.getloadavg()[0]}
    table = SW.write_results(args.out, runs, results, info)
    c = results[0]["constant"]
    print(f"\non {eval_dir} ({len(eval_seq.time_s)} frames), {args.steps} steps per run; constant-motion anchor "
          f"t_rel {c['t_rel_m']:.3f} m, RMSE {c['rmse_m']:.3f} m; the paper's columns: UZH-FPV track 10")
    print(table)
    print(f"wrote {args.out / 'results.md'}, {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    from gatejax.machine import keep_heap

    keep_heap()  # before JAX starts (gatejax.machine)
    sys.exit(main())
