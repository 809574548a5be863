"""Evaluate a detector: Table I of the paper (E_c, E_d, E_theta per scene), detection, fps.

    python -m experiments.evaluate --model NAME_OR_PATH [--data DIR] [--split test]
        [--threshold T] [--by-distance] [--worst N [--worst-label LABEL]] [--json OUT.json] [--markdown OUT.md]

``--model`` is any detector (``gatejax.detectors``): a shipped
model's name (``python -m experiments.predict --list``), a run folder (its ``best``
checkpoint), a ``best``/``latest`` or step folder, or an inference checkpoint, of any
family. Without ``--data`` the dataset the model was trained on is used; when it no longer
exists that is an error (never a silent switch to other data). Only the split scored is
needed (a dataset with just a test split is fine). Errors are Eq. 2 scored on ground-truth
gate cells; detections are cells with confidence above the threshold (the model's own by
default; ``gatejax.detectors.scoring``, as the sweep scores). Throughput is frames per second at
batch 1 on this machine, counting resize (nearest, from the stored image size),
normalisation, inference and decoding (for the corner families also the grouping and PnP),
as Table I's fps. The Eq. 1 loss is reported for GateNet only. ``--worst N`` lists the N images
of a label (single gate by default) with the largest distance error, each gate's true and
predicted distance, and their share of the label's E_d: a mean of a few hundred images can be
decided by a handful (a wild distance, a missed gate counting its whole distance).

The report goes to ``--json`` (and ``--markdown``, default the JSON path with ``.md``);
by default into a run folder's own folder (``eval-<split>.json``), and for a shipped model into
``runs/eval/<name>-<split>.json`` (a shipped model's folder is never written); on a dataset
other than the one the model records, the file name holds that folder's name too
(``eval-<data>-<split>.json``), so one model scored on two datasets keeps both reports.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from gatejax import cli


def default_json(det, split: str, other_data: str | None = None) -> Path:
    """Where the report goes without ``--json``: beside a run's checkpoint, never into a shipped model.

    ``other_data``: the name of the dataset folder when it is not the one the model records (its
    training data), so that scoring one model on two datasets writes two files, not one twice."""
    from gatejax import detectors

    tag = f"{other_data}-{split}" if other_data else split
    if detectors.is_shipped(det.path):
        return Path("runs") / "eval" / f"{Path(det.name).name}-{tag}.json"
    ckpt = det.path
    own = (ckpt / "best").is_dir() or (ckpt / "latest").is_dir() or any(
        p.name.isdigit() and p.is_dir() for p in ckpt.iterdir())  # a run folder or an inference checkpoint
    return (ckpt if own else ckpt.parent) / f"eval-{tag}.json"


def _other_data(data_root: Path, recorded: str | None) -> str | None:
    """``data_root``'s folder name when it is not the recorded dataset (by resolved path)."""
    if recorded and Path(recorded).resolve() == Path(data_root).resolve():
        return None
    return Path(data_root).resolve().name


def detector_fps(det, frames, repeats: int) -> dict:
    """Frames per second of ``det.detect`` one frame at a time (after a warm-up of five)."""
    import time

    for frame in frames[:5]:
        det.detect(frame)
    t0 = time.perf_counter()
    for i in range(repeats):
        det.detect(frames[i % len(frames)])
    dt = time.perf_counter() - t0
    return {"fps": repeats / dt, "frames": repeats, "batch": 1,
            "source_size": [int(frames[0].shape[1]), int(frames[0].shape[0])], "input_size": list(det.image_size)}


@cli.guard
def main(argv=None) -> int:
    ap = cli.Parser(prog="python -m experiments.evaluate", description=__doc__.splitlines()[0],
                    formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
                    epilog=__doc__.split("\n\n", 1)[1])
    cli.add_model_argument(ap)
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: the one the model was trained on)")
    ap.add_argument("--split", default="test", choices=("train", "val", "test", "all"))
    ap.add_argument("--threshold", type=float, default=None,
                    help="detection confidence threshold (default: the model's own, e.g. 0.7 for GateNet)")
    ap.add_argument("--json", type=Path, default=None,
                    help="JSON output (default: RUN/eval-SPLIT.json, RUN/eval-DATA-SPLIT.json on another dataset than "
                         "the model's; runs/eval/NAME[-DATA]-SPLIT.json for a shipped model)")
    ap.add_argument("--markdown", type=Path, default=None, help="Markdown output (default: the JSON path with .md)")
    ap.add_argument("--by-distance", action="store_true",
                    help="also print the errors per gate cell in bins of the true distance, with the yaw's "
                         "regression slope and sign flips (gatejax.detectors.metrics.by_distance)")
    ap.add_argument("--worst", type=int, default=0, metavar="N",
                    help="also list the N images with the largest distance error (Eq. 2's E_d per image) of "
                         "--worst-label, and their share of its mean (gatejax.detectors.metrics.worst; default 0)")
    ap.add_argument("--worst-label", default=None, metavar="LABEL",
                    help="the scene label --worst ranks (default: single, where the data has it, else every image)")
    ap.add_argument("--fps-frames", type=int, default=200, help="frames timed for the throughput (default 200)")
    args = ap.parse_args(argv)
    if args.worst < 0:
        raise cli.UsageError(f"--worst must be >= 0, got {args.worst}")
    if args.threshold is not None and not 0.0 < args.threshold < 1.0:
        raise cli.UsageError(f"--threshold must be in (0, 1), got {args.threshold}")
    if args.fps_frames < 1:
        raise cli.UsageError(f"--fps-frames must be >= 1, got {args.fps_frames}")
    for f in (args.json, args.markdown):
        if f is not None and f.is_dir():
            raise cli.UsageError(f"{f} is a folder; give the file to write")

    from gatejax import detectors
    from gatejax.data import splits
    from gatejax.detectors.gatenet.inference import source_frames, throughput
    from gatejax.detectors.scoring import score, split_indices
    from gatejax.detectors.tables import format_tables
    from gatejax.training.storage import clean_json

    det = detectors.load(args.model, args.threshold)
    meta = det.meta
    for f in (args.json, args.markdown):
        if f is not None and detectors.is_shipped(f):
            raise cli.UsageError(f"{f} is inside a shipped model's folder (checkpoints/); write elsewhere")
    data_root = args.data
    if data_root is None:
        saved = meta.get("data")
        if not saved:
            raise cli.UsageError(f"{args.model} records no dataset; pass --data DIR")
        data_root = Path(saved)
        if not data_root.exists():
            raise cli.UsageError(f"the dataset {data_root} that {args.model} was trained on does not exist "
                                 "(here); pass --data DIR to evaluate on another copy")
    data = splits.load_data(data_root, det.image_size, need_train=False)
    if args.data is None and meta.get("data_fingerprint") not in (None, data.fingerprint):
        print(f"warning: {data_root} changed since training (fingerprint {meta['data_fingerprint']} then, "
              f"{data.fingerprint} now)", file=sys.stderr)
    frames = source_frames(data, split_indices(data, args.split))
    scored = score(det, data, args.split)
    result_tables, pred, target = scored.result, scored.pred, scored.target
    if det.family == "gatenet":  # its own frame pipeline: resize, normalise, the folded network, decode
        fps = throughput(det.variables, det.config, frames, det.threshold, args.fps_frames)
    else:
        fps = detector_fps(det, frames, args.fps_frames)
    loss = result_tables["loss"]
    config = det.config.to_dict()
    result = {
        "model": det.name, "family": det.family, "method": f"{det.family} ({Path(det.name).name})",
        "checkpoint": str(det.path), "step": int(det.step), "epoch": meta.get("epoch"),
        "data": str(data_root), "data_fingerprint": data.fingerprint, "split": args.split,
        "threshold": det.threshold, "params": det.params, "fps": fps,
        "loss": loss, "overall": result_tables["overall"], "labels": result_tables["labels"],
        "config": config, "settings": det.settings,
    }
    if det.family == "gatenet":
        result["method"] = "GateNet (gatejax)"
    print(det.describe())
    print(format_tables(result, markdown=False))
    if args.by_distance:
        from gatejax.detectors.metrics import by_distance
        from gatejax.detectors.tables import format_by_distance

        result["by_distance"] = by_distance(pred, target, threshold=det.threshold)
        print("\nErrors per gate cell by true distance (not Eq. 2: every gate cell counts once)")
        print(format_by_distance(result["by_distance"], markdown=False))
    if args.worst:
        from gatejax.detectors.metrics import worst

        scenes = data.ds.scene[scored.indices]
        label = args.worst_label or ("single" if "single" in set(scenes.tolist()) else None)
        if label is not None and label not in set(scenes.tolist()):
            raise cli.UsageError(f"--worst-label {label}: no image of the {args.split} split has that label "
                                 f"(labels: {', '.join(sorted(set(scenes.tolist()) - {''})) or 'none'})")
        result["worst"] = w = worst(pred, target, scenes, det.threshold, args.worst, label)
        names = data.ds.image_names
        print(f"\nLargest distance errors, {label or 'all images'}: mean E_d {w['e_d']:.3f} m over {w['n_samples']} "
              f"images (median {w['e_d_median']:.3f} m); these {len(w['samples'])} carry {100 * w['share']:.0f} % of it")
        for s in w["samples"]:
            i = int(scored.indices[s["index"]])
            s["image"] = names[i] if names else str(i)
            cells = "; ".join(f"cell ({c['row']},{c['col']}): d {c['distance_m']:.2f} m, predicted "
                              f"{c['predicted_m']:.2f} m" + ("" if c["detected"] else f", missed (confidence "
                                                             f"{c['confidence']:.2f})") for c in s["cells"])
            print(f"  {s['image']}  E_d {s['e_d']:.2f} m  {cells}")
    json_path = args.json or default_json(det, args.split, _other_data(data_root, meta.get("data")))
    md_path = args.markdown or json_path.with_suffix(".md")
    json_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(clean_json(result), indent=1) + "\n")
    md_path.write_text(format_tables(result, markdown=True) + (
        "\nErrors per gate cell by true distance\n\n" + format_by_distance(result["by_distance"], markdown=True) + "\n"
        if args.by_distance else ""))
    print(f"\nwrote {json_path} and {md_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
