"""Evaluate a checkpoint: Table I of the paper (E_c, E_d, E_theta per scene), detection, fps.

    python -m experiments.evaluate --checkpoint checkpoints/NAME [--data DIR] [--split test]
        [--threshold 0.7] [--by-distance] [--json OUT.json] [--markdown OUT.md]

``--checkpoint`` is a run folder (its ``best`` checkpoint), a ``best``/``latest`` or step
folder, or an inference checkpoint. Without ``--data`` the dataset the run was trained on
is used; when it no longer exists that is an error (never a silent switch to other data).
Errors are Eq. 2 scored on ground-truth gate cells; detections are cells with confidence
above the threshold (``gatejax.metrics``; ``gatejax.driver.assess``, as the sweep scores).
Throughput is frames per second at batch 1 on this machine, counting resize (nearest, from
the stored image size), normalisation, inference and decoding, as Table I's fps.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from gatejax import cli


@cli.guard
def main(argv=None) -> int:
    ap = cli.Parser(prog="python -m experiments.evaluate", description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="run folder, best/latest folder or step folder")
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: the one the run was trained on)")
    ap.add_argument("--split", default="test", choices=("train", "val", "test", "all"))
    ap.add_argument("--threshold", type=float, default=0.7, help="detection confidence threshold (default 0.7)")
    ap.add_argument("--json", type=Path, default=None, help="JSON output (default CKPT_RUN/eval-SPLIT.json)")
    ap.add_argument("--markdown", type=Path, default=None, help="Markdown output (default: the JSON path with .md)")
    ap.add_argument("--by-distance", action="store_true",
                    help="also print the errors per gate cell in bins of the true distance, with the yaw's "
                         "regression slope and sign flips (gatejax.metrics.by_distance)")
    ap.add_argument("--fps-frames", type=int, default=200, help="frames timed for the throughput (default 200)")
    args = ap.parse_args(argv)
    if not 0.0 < args.threshold < 1.0:
        raise cli.UsageError(f"--threshold must be in (0, 1), got {args.threshold}")
    if args.fps_frames < 1:
        raise cli.UsageError(f"--fps-frames must be >= 1, got {args.fps_frames}")

    from gatejax import checkpoint, driver, model
    from gatejax.inference import source_frames, throughput
    from gatejax.tables import format_tables
    from gatejax.data import splits

    state, config, meta = driver.load_for_eval(args.checkpoint)
    data_root = args.data
    if data_root is None:
        saved = meta.get("data")
        if not saved:
            raise cli.UsageError(f"{args.checkpoint} records no dataset; pass --data DIR")
        data_root = Path(saved)
        if not data_root.exists():
            raise cli.UsageError(f"the dataset {data_root} that {args.checkpoint} was trained on does not exist "
                                 "(here); pass --data DIR to evaluate on another copy")
    data = splits.load_data(data_root, config.image_size)
    if args.data is None and meta.get("data_fingerprint") not in (None, data.fingerprint):
        print(f"warning: {data_root} changed since training (fingerprint {meta['data_fingerprint']} then, "
              f"{data.fingerprint} now)", file=sys.stderr)
    indices = data.split(args.split)
    if len(indices) == 0:
        raise cli.UsageError(f"the {args.split} split of {data_root} is empty")

    result_tables, pred, target = driver.assess(state, data, indices, args.threshold, config.lambdas)
    fps = throughput(state.variables, config, source_frames(data, indices), args.threshold, args.fps_frames)
    result = {
        "checkpoint": str(args.checkpoint), "step": int(state.step), "epoch": meta.get("epoch"),
        "data": str(data_root), "data_fingerprint": data.fingerprint, "split": args.split,
        "threshold": args.threshold, "params": model.count_params(state.params), "fps": fps,
        "loss": result_tables["loss"], "overall": result_tables["overall"], "labels": result_tables["labels"],
        "config": config.to_dict(),
    }
    print(format_tables(result, markdown=False))
    if args.by_distance:
        from gatejax.metrics import by_distance
        from gatejax.tables import format_by_distance

        result["by_distance"] = by_distance(pred, target, threshold=args.threshold)
        print("\nErrors per gate cell by true distance (not Eq. 2: every gate cell counts once)")
        print(format_by_distance(result["by_distance"], markdown=False))
    ckpt = args.checkpoint
    own = (ckpt / "best").is_dir() or (ckpt / "latest").is_dir() or any(
        p.name.isdigit() and p.is_dir() for p in ckpt.iterdir())  # a run folder or an inference checkpoint
    run_dir = ckpt if own else ckpt.parent
    json_path = args.json or run_dir / f"eval-{args.split}.json"
    md_path = args.markdown or json_path.with_suffix(".md")
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(checkpoint.clean_json(result), indent=1) + "\n")
    md_path.write_text(format_tables(result, markdown=True) + (
        "\nErrors per gate cell by true distance\n\n" + format_by_distance(result["by_distance"], markdown=True) + "\n"
        if args.by_distance else ""))
    print(f"\nwrote {json_path} and {md_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
