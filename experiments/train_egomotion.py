"""Train the two-stream ego-motion network (gatejax.egomotion) on rendered flight sequences.

    python -m experiments.train_egomotion --out runs/egomotion [--steps N]
        [--data DIR[,DIR...] | --train-tracks eight-train,oval --train-seeds 0,1]
        [--input-size 224 --width 1.0 --grey-only] [--canny-low 250 --canny-high 300]
        [--lr 0.01 --batch-size 8 --seed 0] [--checkpoint-every 100] [--keep-every N] [--force]
        [--segment-length K --loss-segment W] [--init-from RUN_OR_CHECKPOINT]
        [--lr-boundaries STEP[,STEP...] --lr-multipliers M[,M...]]

Without --data, the default training sequence (the eight-train figure-eight, 5 laps at
racing speed, 320x240 fisheye frames, 1,118 frames) is rendered once into
data/egomotion-eight-train-5laps-320x240 and reused after. --data takes any sequence folders
(frames + a TUM pose file, gatejax.data.tum), comma-separated; --train-tracks / --train-seeds
render the training sequence's spec on each track with each hall seed instead (every pair,
into data/egomotion-TRACK-5laps-320x240[-seedN], once). Several sequences train as one set
whose stacks each lie within one sequence. The recipe is the paper's (Adam 0.01, batch 8,
Eq. 3); training is step-limited, by default to the paper's 100 epochs of the stacks (13,900
steps over the default sequence's 1,113). --time-steps N only times the train step of the
configuration (on random stacks) and exits.
The training checkpoint goes to OUT/latest every --checkpoint-every steps; starting the
same command again after the process died continues from it to the uninterrupted run's
weights; a finished run is not retrained, and a larger --steps extends it (the rate is
constant: the weights of a fresh run of that many steps); other arguments or data in an
existing --out are an error naming what differs (--force starts over). --keep-every N keeps the
inference checkpoint of every N-th step in OUT/kept/<step> (snapshots for
experiments.average_egomotion; evaluate_egomotion --checkpoint OUT/kept/<step> reads one).
Beyond the paper: --segment-length K makes each batch batch-size / K windows of K
consecutive stacks of one sequence, and --loss-segment W adds W times the drift Eq. 2
accumulates over a window (the norm of the sum of the world-frame errors, divided by K) to
Eq. 3; --init-from starts from another run's or a shipped model's weights and BatchNorm
statistics (the same network: --input-size, --width, --grey-only as it was trained with; a
fresh Adam state, step 0); --lr-boundaries / --lr-multipliers make the rate --lr times the
j-th multiplier from the j-th step on. All are recorded in OUT/config.json.
TensorBoard: tensorboard --logdir OUT/tb.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from gatejax import cli

PAPER_EPOCHS = 100


def paths(text: str) -> list[Path]:
    out = [Path(part.strip()) for part in text.split(",")]
    if not all(part.strip() for part in text.split(",")):
        raise argparse.ArgumentTypeError(f"expected comma-separated folders, got {text!r}")
    if len(set(out)) < len(out):
        raise argparse.ArgumentTypeError(f"a folder is named twice in {text!r}")
    return out


def names(text: str) -> list[str]:
    from gatejax.egomotion import sequences as S

    known = train_tracks()
    out = [part.strip() for part in text.split(",")]
    bad = [n for n in out if n not in known]
    if bad:
        hint = f" ({S.EVAL.track} is the evaluation track)" if S.EVAL.track in bad else ""
        raise argparse.ArgumentTypeError(f"unknown training track {bad[0]!r}{hint}; known: {', '.join(known)}")
    if len(set(out)) < len(out):
        raise argparse.ArgumentTypeError(f"a track is named twice in {text!r}")
    return out


def comma_list(text: str, convert, example: str) -> list:
    """``text`` split at commas, each part through ``convert``; ``example`` names the expected
    parts in the one-line error (argparse type helpers below)."""
    try:
        return [convert(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated {example}, got {text!r}") from None


def seeds(text: str) -> list[int]:
    out = comma_list(text, int, "integers such as 0,1")
    if any(v < 0 for v in out) or len(set(out)) < len(out):
        raise argparse.ArgumentTypeError(f"seeds must be >= 0 and distinct, got {text!r}")
    return out


def steps_list(text: str) -> list[int]:
    out = comma_list(text, int, "steps such as 2000,3000")
    if any(v < 1 for v in out) or any(b <= a for a, b in zip(out, out[1:])):
        raise argparse.ArgumentTypeError(f"steps must be >= 1 and increasing, got {text!r}")
    return out


def multipliers(text: str) -> list[float]:
    out = comma_list(text, float, "numbers such as 0.1,0.01")
    if not all(v > 0 and v != float("inf") for v in out):
        raise argparse.ArgumentTypeError(f"multipliers must be positive, got {text!r}")
    return out


def train_tracks() -> list[str]:
    """The tracks one may train on: every track but the evaluation one."""
    from gatejax.egomotion import sequences as S

    return [name for name in S.TRACKS if name != S.EVAL.track]


def build_parser() -> cli.Parser:
    from gatejax.egomotion import sequences as S
    from gatejax.egomotion.train import EgoConfig

    d = EgoConfig()
    ap = cli.Parser(prog="python -m experiments.train_egomotion", description=__doc__.split("\n\n")[0],
                    epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=None,
                    help="run folder (checkpoints, tb/, config.json, results.json); required unless --time-steps")
    ap.add_argument("--steps", type=int, default=None,
                    help=f"optimizer steps (default: the paper's {PAPER_EPOCHS} epochs of the sequence's stacks)")
    ap.add_argument("--data", type=paths, default=None, metavar="DIR[,DIR...]",
                    help="sequence folders, comma-separated (default: the training sequence, rendered once into "
                         "data/)")
    ap.add_argument("--train-tracks", type=names, default=None, metavar="TRACK[,TRACK...]",
                    help=f"render the training sequence on these tracks instead ({', '.join(train_tracks())}; "
                         f"default {S.TRAIN.track} when only --train-seeds is given)")
    ap.add_argument("--train-seeds", type=seeds, default=None, metavar="N[,N...]",
                    help="with each of these hall seeds (textures, lighting, camera noise; default 0)")
    ap.add_argument("--input-size", type=int, default=d.input_size,
                    help=f"stacks resized to SxS, a multiple of 32 (default {d.input_size}, the paper's)")
    ap.add_argument("--width", type=float, default=d.width,
                    help=f"channel multiplier of the network, 1 = GoogLeNet's widths (default {d.width:g})")
    ap.add_argument("--grey-only", action="store_true", help="the grey stream alone (the paper's ablation)")
    ap.add_argument("--canny-low", type=float, default=d.canny_low,
                    help=f"Canny's lower threshold (default {d.canny_low:g})")
    ap.add_argument("--canny-high", type=float, default=d.canny_high,
                    help=f"Canny's upper threshold (default {d.canny_high:g})")
    ap.add_argument("--lr", type=float, default=d.learning_rate,
                    help=f"Adam's learning rate (default {d.learning_rate})")
    ap.add_argument("--batch-size", type=int, default=d.batch_size, help=f"(default {d.batch_size})")
    ap.add_argument("--seed", type=int, default=d.seed, help="initial weights and batch order (default 0)")
    ap.add_argument("--segment-length", type=int, default=d.segment_length, metavar="K",
                    help="batches of batch-size / K windows of K consecutive stacks of one sequence (default 1: "
                         "shuffled stacks, the paper's; batch-size must be a multiple of K)")
    ap.add_argument("--loss-segment", type=float, default=d.loss_segment, metavar="W",
                    help="weight of the segment term beside Eq. 3: the mean over the windows of "
                         "||sum_k R(q_k-1)(x_hat_k - x_k)|| / K, Eq. 2's drift over a window (needs K > 1; default 0)")
    ap.add_argument("--init-from", default=None, metavar="RUN_OR_CHECKPOINT",
                    help="start from the weights and BatchNorm statistics of this run folder or checkpoint (e.g. "
                         "checkpoints/egomotion-128-w05-eight), fresh Adam state; the same network (default: "
                         "fresh weights from --seed)")
    ap.add_argument("--lr-boundaries", type=steps_list, default=[], metavar="STEP[,STEP...]",
                    help="steps from which the rate is --lr times the matching --lr-multipliers (default: none, "
                         "the constant rate)")
    ap.add_argument("--lr-multipliers", type=multipliers, default=[], metavar="M[,M...]",
                    help="one per boundary, relative to --lr (e.g. 0.1,0.01)")
    ap.add_argument("--checkpoint-every", type=int, default=100,
                    help="resume checkpoint every this many steps (default 100)")
    ap.add_argument("--keep-every", type=int, default=None, metavar="N",
                    help="keep the inference checkpoint of every N-th step in OUT/kept/<step> (default: none)")
    ap.add_argument("--force", action="store_true", help="discard the run in --out and start over")
    ap.add_argument("--no-progress", action="store_true", help="a log line every 10 steps instead of a progress bar")
    ap.add_argument("--quiet", action="store_true", help="no progress bar, no per-step log")
    ap.add_argument("--time-steps", type=int, default=None, metavar="N",
                    help="only time N train steps of the configuration (after one that compiles) on random stacks, "
                         "print the median and exit: no data, nothing written")
    return ap


def config_from_args(args):
    from gatejax.egomotion.train import EgoConfig

    try:
        return EgoConfig(input_size=args.input_size, canny_low=args.canny_low, canny_high=args.canny_high,
                         width=args.width, edge_stream=not args.grey_only, learning_rate=args.lr,
                         batch_size=args.batch_size, seed=args.seed, segment_length=args.segment_length,
                         loss_segment=args.loss_segment, lr_boundaries=tuple(args.lr_boundaries),
                         lr_multipliers=tuple(args.lr_multipliers), init_from=args.init_from)
    except ValueError as e:
        raise cli.UsageError(str(e)) from None


def default_data_dir(spec) -> Path:
    w, h = spec.camera_size
    return Path("data") / f"egomotion-{spec.track}-{spec.laps}laps-{w}x{h}{f'-seed{spec.seed}' if spec.seed else ''}"


def training_specs(tracks: list[str] | None, seeds: list[int] | None) -> list:
    """The training sequence's spec on every ``(track, seed)`` pair; ``[TRAIN]`` without either."""
    from gatejax.egomotion import sequences as S

    return [dataclasses.replace(S.TRAIN, track=t, seed=s) for t in (tracks or [S.TRAIN.track])
            for s in (seeds or [S.TRAIN.seed])]


@cli.guard
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    config = config_from_args(args)
    for name in ("steps", "checkpoint_every", "keep_every"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise cli.UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.time_steps is not None:
        return time_steps(config, args.time_steps)
    if args.out is None:
        raise cli.UsageError("--out is required (the run folder)")
    from tqdm import tqdm

    from gatejax.data import tum
    from gatejax.egomotion import driver

    progress = not (args.quiet or args.no_progress)
    log = (lambda s: None) if args.quiet else (tqdm.write if progress else (lambda s: print(s, flush=True)))
    if args.data is not None and (args.train_tracks or args.train_seeds):
        raise cli.UsageError("--data and --train-tracks / --train-seeds exclude each other")
    folders = args.data
    if folders is None:
        folders = []
        for spec in training_specs(args.train_tracks, args.train_seeds):
            folder, rendered = driver.ensure_sequence(default_data_dir(spec), spec,
                                                      progress=lambda it: tqdm(it, desc="rendering", unit="frame",
                                                                               disable=not progress))
            if rendered:
                log(f"rendered the training sequence into {folder}")
            folders.append(folder)
    samples, lines = read_samples(folders, config)
    where = folders[0] if len(folders) == 1 else f"the {len(folders)} sequences"
    if len(samples.ends) < config.batch_size:
        raise cli.UsageError(f"--batch-size {config.batch_size} is larger than the {len(samples.ends)} stacks of "
                             f"{where}")
    steps = args.steps or PAPER_EPOCHS * (len(samples.ends) // config.batch_size)
    print("config:", json.dumps(config.to_dict()), flush=True)
    if len(folders) > 1:
        print("\n".join(f"data: {line}" for line in lines), flush=True)
        lines = [f"{len(folders)} sequences, {len(samples.ends)} stacks"]
    print(f"data: {lines[0]}  out: {args.out}  steps: {steps} "
          f"({steps / (len(samples.ends) // config.batch_size):.1f} epochs)", flush=True)
    described = [{"path": str(f), "spec": tum.read_meta(f).get("spec")} for f in folders]
    # several: each one's, and the first's spec (evaluate_egomotion renders at its frame size)
    data = described[0] if len(described) == 1 else {"sequences": described, "spec": described[0]["spec"]}
    result = driver.train(config, samples, args.out, steps, args.checkpoint_every, log, progress, args.force,
                          data=data, keep_every=args.keep_every)
    last = result["history"][-1]
    print(f"done: {result['steps']} steps, {result['param_count']:,} parameters, {result['wall_s']:.0f} s of "
          f"training; loss {last['loss']:.4f} m over the last logged steps", flush=True)
    return 0


def read_samples(folders: list[Path], config):
    """``(samples, lines)``: the sequences' samples end to end (gatejax.egomotion.driver.concat_samples)
    and a line describing each."""
    from gatejax.egomotion import driver

    parts, lines = [], []
    for folder in folders:
        seq = driver.read_sequence(folder)
        parts.append(driver.make_samples(seq, config))
        lines.append(f"{folder} ({seq.describe()}; {len(parts[-1].ends)} stacks)")
    return driver.concat_samples(parts), lines


def time_steps(config, steps: int) -> int:
    if steps < 1:
        raise cli.UsageError(f"--time-steps must be >= 1, got {steps}")
    from gatejax import machine
    from gatejax.egomotion import driver

    print("config:", json.dumps(config.to_dict()), flush=True)
    t = driver.time_train_step(config, steps)
    print(f"{t['param_count']:,} parameters; compile + first step {t['compile_s']:.1f} s; median of {steps} steps "
          f"{t['median_s']:.3f} s (min {min(t['step_s']):.3f}, max {max(t['step_s']):.3f}); load average "
          f"{t['load_average']:.2f} on {machine.cpu_model()}, {os.cpu_count()} CPUs", flush=True)
    return 0


if __name__ == "__main__":
    from gatejax.machine import keep_heap

    keep_heap()  # before JAX starts (gatejax.machine)
    sys.exit(main())
