"""Average the weights of ego-motion checkpoints (Stochastic Weight Averaging) and re-estimate BatchNorm.

    python -m experiments.average_egomotion --runs RUN[:STEP][,RUN[:STEP]...] --out OUT [--bn-steps N]

Each RUN is a run folder of experiments.train_egomotion: RUN alone stands for every
inference checkpoint it holds (its kept steps, RUN/kept/<step> of --keep-every, and its
final model, RUN/model); RUN:STEP for the one of that step. All must share the config and the
training data. Their parameters are averaged elementwise (gatejax.egomotion.average), then
the BatchNorm statistics estimated again over the runs' own training sequences (the folders
the run recorded, read as training reads them and checked against the run's data
fingerprint): the network in training mode over --bn-steps batches of the run's batch size in
its training order (default: one epoch of its stacks), each layer's statistics the mean over
the batches of each batch's mean and biased variance; the parameters are not changed.
--bn-steps 0 keeps the mean of the checkpoints' running statistics instead.

OUT becomes a run folder that evaluate_egomotion --checkpoint OUT loads: OUT/model/<step>
(the largest step averaged) with the first run's data and target mean, and in its metadata,
in OUT/average.json and OUT/config.json, which runs and steps were averaged and how the
statistics were made. OUT must be empty, new or a former average (replaced).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gatejax import cli

RECORD = "average.json"


def parse_runs(text: str) -> list[tuple[Path, int | None]]:
    """``"a,b:200"`` -> ``[(Path("a"), None), (Path("b"), 200)]``."""
    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            raise argparse.ArgumentTypeError(f"expected comma-separated RUN or RUN:STEP, got {text!r}")
        run, sep, step = part.rpartition(":")
        if sep and step.isdigit() and run:
            out.append((Path(run), int(step)))
        else:
            out.append((Path(part), None))
    return out


def build_parser() -> cli.Parser:
    ap = cli.Parser(prog="python -m experiments.average_egomotion", description=__doc__.split("\n\n")[0],
                    epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=parse_runs, required=True, metavar="RUN[:STEP][,...]",
                    help="run folders (every inference checkpoint each holds) or RUN:STEP, comma-separated")
    ap.add_argument("--out", type=Path, required=True, help="the averaged run folder to write")
    ap.add_argument("--bn-steps", type=int, default=None, metavar="N",
                    help="batches of the BatchNorm re-estimation (default: one epoch of the training stacks; "
                         "0: average the checkpoints' running statistics instead)")
    return ap


def inference_checkpoints(run: Path) -> dict[int, Path]:
    """``{step: step folder}`` of a run folder's inference checkpoints, oldest first: its kept
    steps (``RUN/kept/<step>``) and its final model (``RUN/model``)."""
    from gatejax.egomotion import driver
    from gatejax.training.storage import checkpoints

    found = {}
    if (run / driver.KEPT).is_dir():
        for sub in sorted((run / driver.KEPT).iterdir()):
            steps = checkpoints(sub) if sub.name.isdigit() else []
            if steps and steps[-1].name == sub.name:
                found[int(sub.name)] = steps[-1]
    for step_dir in checkpoints(run / driver.MODEL)[-1:]:
        found[int(step_dir.name)] = step_dir
    return dict(sorted(found.items()))


def data_folders(data) -> list[Path]:
    """The sequence folders a run's recorded ``data`` names (train_egomotion records
    ``{"path", "spec"}`` for one, ``{"sequences": [{"path", "spec"}, ...], "spec"}`` for several)."""
    entries = data.get("sequences", [data]) if isinstance(data, dict) else []
    paths = [e.get("path") for e in entries if isinstance(e, dict)]
    if not paths or not all(isinstance(p, str) and p for p in paths):
        raise cli.UsageError(f"cannot re-estimate BatchNorm: the run's data names no sequence folders ({data!r}); "
                             "--bn-steps 0 averages the statistics")
    return [Path(p) for p in paths]


def select(runs: list[tuple[Path, int | None]]) -> list[tuple[Path, int, Path]]:
    """``(run, step, step folder)`` of every checkpoint ``runs`` names, in order."""
    from gatejax.egomotion import driver

    out = []
    for run, step in runs:
        if not run.is_dir():
            raise cli.UsageError(f"{run} does not exist (expected a run folder of experiments.train_egomotion)")
        if (run / RECORD).exists():
            raise cli.UsageError(f"{run} is an average ({run / RECORD}); name the runs it averaged instead")
        found = inference_checkpoints(run)
        if not found:
            raise cli.UsageError(f"{run} has no inference checkpoint ({run}/{driver.MODEL}/<step> or "
                                 f"{run}/{driver.KEPT}/<step>): an unfinished run without --keep-every?")
        if step is not None and step not in found:
            raise cli.UsageError(f"{run} has no inference checkpoint of step {step} (it has steps "
                                 f"{', '.join(map(str, found))})")
        out.extend((run, s, d) for s, d in found.items() if step is None or s == step)
    seen = set()
    for run, step, d in out:
        if d.resolve() in seen:
            raise cli.UsageError(f"{run}:{step} is named twice")
        seen.add(d.resolve())
    return out


def load_all(chosen):
    """``(variables list, config, meta of the first)``; one-line errors for other configs or data."""
    from gatejax.egomotion import driver

    trees, first = [], None
    for run, step, step_dir in chosen:
        variables, config, meta = driver.load(step_dir)
        if "averaged" in meta:
            raise cli.UsageError(f"{run}:{step} is an average; name the runs it averaged instead")
        if first is None:
            first = (run, step, config, meta)
        else:
            name = f"{first[0]}:{first[1]}"
            diff = driver.differences(first[2].to_dict(), config.to_dict())
            if diff:
                raise cli.UsageError(f"{run}:{step} has another config than {name} ({'; '.join(diff)})")
            if meta.get("data_fingerprint") != first[3].get("data_fingerprint"):
                raise cli.UsageError(f"{run}:{step} was trained on other data than {name} (data fingerprint "
                                     f"{meta.get('data_fingerprint')} against {first[3].get('data_fingerprint')})")
        trees.append(variables)
    return trees, first[2], first[3]


def bn_batches(config, meta, bn_steps: int | None):
    """``(batches, count, folders)``: the run's training stacks in its training order."""
    from gatejax.egomotion import average as A
    from gatejax.egomotion import driver

    folders = data_folders(meta.get("data"))
    for folder in folders:
        if not folder.is_dir():
            raise cli.UsageError(f"the training sequence {folder} does not exist (run from the folder the run was "
                                 "trained in, or --bn-steps 0)")
    # as train_egomotion reads them; the fingerprint says whether they are the run's data
    samples = driver.concat_samples([driver.make_samples(driver.read_sequence(f), config) for f in folders])
    if samples.fingerprint != meta.get("data_fingerprint"):
        raise cli.UsageError(f"the sequences {', '.join(map(str, folders))} are not the data the runs trained on "
                             f"(fingerprint {samples.fingerprint} against {meta.get('data_fingerprint')})")
    per_epoch = len(samples.ends) // config.batch_size
    count = per_epoch if bn_steps is None else bn_steps
    ends = A.training_ends(len(samples.ends), config.batch_size, config.seed, count)
    return (driver.batch_of(samples, samples.ends[idx]) for idx in ends), count, folders


@cli.guard
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.bn_steps is not None and args.bn_steps < 0:
        raise cli.UsageError(f"--bn-steps must be >= 0, got {args.bn_steps}")
    from gatejax.egomotion import driver

    if args.out.exists() and any(args.out.iterdir()) and not (args.out / RECORD).exists():
        raise cli.UsageError(f"{args.out} is not empty and holds no average ({RECORD}): averages go to a folder of "
                             "their own")
    chosen = select(args.runs)
    from gatejax.egomotion import average as A
    from gatejax.training.storage import clean_json, save_variables

    trees, config, meta = load_all(chosen)
    averaged = [{"run": str(run), "step": step} for run, step, _ in chosen]
    print(f"averaging {len(trees)} checkpoints: " + ", ".join(f"{a['run']}:{a['step']}" for a in averaged),
          flush=True)
    variables = A.mean_variables(trees)
    if args.bn_steps == 0:
        stats = {"source": "the mean of the checkpoints' running statistics"}
    else:
        batches, count, folders = bn_batches(config, meta, args.bn_steps)
        print(f"re-estimating BatchNorm over {count} batches of {config.batch_size} stacks of "
              f"{', '.join(map(str, folders))}", flush=True)
        variables, count = A.reestimate(variables, batches, config.arch)
        stats = {"source": "re-estimated: the mean over the batches of each batch's mean and biased variance, "
                           "training mode, the training order", "batches": count, "batch_size": config.batch_size,
                 "sequences": [str(f) for f in folders]}
    step = max(a["step"] for a in averaged)
    record = {"averaged": averaged, "batch_stats": stats}
    args.out.mkdir(parents=True, exist_ok=True)
    save_variables(args.out / driver.MODEL, variables, step,
                   {"format": driver.FORMAT, "config": config.to_dict(), "data": meta.get("data"),
                    "data_fingerprint": meta.get("data_fingerprint"), "steps": step,
                    "target_mean_m": meta.get("target_mean_m"), **record})
    (args.out / "config.json").write_text(json.dumps(config.to_dict(), indent=1) + "\n")
    (args.out / RECORD).write_text(json.dumps(clean_json({"config": config.to_dict(), **record}), indent=1) + "\n")
    print(f"wrote {args.out / driver.MODEL / str(step)} and {args.out / RECORD}", flush=True)
    return 0


if __name__ == "__main__":
    from gatejax.machine import keep_heap

    keep_heap()  # before JAX starts (gatejax.machine)
    sys.exit(main())
