"""Time to accuracy of the one-network route: the corner UNet with its centre head, fused alone.

    python -m benchmarks.corner_route --run runs/centres-5000 [--data data/synth10k-s0] [--split val]
                                      [--thresholds 0.3,0.4,0.5,0.6,0.7] [--support 0,3] [--json OUT] [--plot OUT.png]

A corner UNet trained with ``python -m experiments.train_corners ... --centre-head 1
--keep-validations`` keeps the inference checkpoint of every validation under
``RUN/validations/<step>``. For each of them (and the run's last checkpoint) this scores the
fused detector of ``python -m experiments.corner_table --residual centres --two-corners``
(``gatejax.detectors.fusion``): the corner gates (PnP) where the corners place a gate, the
centre head's peaks that no corner gate explains elsewhere, counted above each centre
threshold of ``--thresholds``, scored by ``gatejax.detectors.metrics`` at confidence 0.7 against
GateNet's grid targets of the labels. No GateNet is in the loop. Each row
gives the run's training wall and CPU time up to that validation (``RUN/results.json``:
compilation and the validations included), the all-label precision / recall and the
single-gate errors at the threshold that meets issue 13's target with the largest
``min(P, R)`` (else the best ``min(P, R)``), and whether the target is met
(``benchmarks.time_to_accuracy.TARGET``). Choose the threshold on ``--split val``, then score
``--split test`` at it (``--thresholds T``).

``--support N`` (a list: each value a choice the pick weighs beside the thresholds) keeps a
corner gate with fewer than ``N`` corners only where the centre head sees it too
(``fusion.fuse(support=N)``: a centre peak above 0.3 in its box at a distance within 50 %);
0, the default, keeps every solved gate; 3 asks it of the two-corner gates, 5 of all.

The training times are those the run recorded: they are idle-machine figures only if the
run had the machine to itself. Runs since the load was recorded (``results.json``'s
``segments``: each training process's steps, load average at its start and end, and the
share of the machine's CPU time the hypervisor stole meanwhile) have it printed beside the table.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from benchmarks.time_to_accuracy import TARGET, THRESHOLD, target_met
from gatejax import cli


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    """``(step, path)`` of the kept validations of ``run`` and its last checkpoint, by step."""
    found = {}
    vals = run / "validations"
    for p in sorted(vals.iterdir()) if vals.is_dir() else ():
        if p.name.isdigit():
            found[int(p.name)] = p
    for p in run.iterdir():
        if p.name.isdigit() and (p / "state").exists():
            found.setdefault(int(p.name), p)
    return sorted(found.items())


def pick(rows: list[dict]) -> dict:
    """The threshold's row that meets :data:`TARGET` (``time_to_accuracy.target_met``) with the
    largest ``min(P, R)``, else the one with the best ``min(P, R)``; with ``"met"`` added."""
    def met(r):
        single = dict(zip(("e_c", "e_d", "e_theta"), r["single"]))
        return target_met({"labels": {"single": single}, "precision": r["precision"], "recall": r["recall"]})

    scored = [{**r, "met": bool(met(r))} for r in rows]
    return max(scored, key=lambda r: (r["met"], min(r["precision"], r["recall"])))


def plot(points: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    t = [p["wall_s"] / 60 for p in points]
    axes[0].plot(t, [p["best"]["precision"] for p in points], "o-", label="precision")
    axes[0].plot(t, [p["best"]["recall"] for p in points], "s-", label="recall")
    axes[0].axhline(0.9, color="grey", ls=":")
    axes[0].set_xlabel("training wall time (min)")
    axes[0].set_title("all labels (threshold chosen per point)")
    axes[0].legend()
    for k, name, limit in ((0, "E_c (cells)", 0.05), (1, "E_d (m)", 0.25), (2, "E_θ (rad)", 0.08)):
        axes[1].plot(t, [p["best"]["single"][k] / limit for p in points], "o-", label=f"{name} / {limit:g}")
    axes[1].axhline(1.0, color="grey", ls=":")
    axes[1].set_xlabel("training wall time (min)")
    axes[1].set_title("single gate, relative to the target")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@cli.guard
def main(argv=None) -> int:
    ap = cli.Parser(prog="python -m benchmarks.corner_route", description=__doc__.split("\n\n")[0],
                    formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
                    epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--run", type=Path, required=True, help="a train_corners run folder (--centre-head 1)")
    ap.add_argument("--data", type=Path, default=Path("data/synth10k-s0"), help="dataset scored (default data/synth10k-s0)")
    ap.add_argument("--split", default="val", choices=("train", "val", "test", "all"))
    ap.add_argument("--thresholds", default="0.3,0.4,0.5,0.6,0.7", metavar="T1,T2,...",
                    help="centre-peak thresholds for the gates the corners miss (default 0.3,0.4,0.5,0.6,0.7)")
    ap.add_argument("--support", default="0", metavar="N1,N2,...",
                    help="corner gates with fewer than N corners kept only where a centre peak supports them "
                         "(0: none checked, 3: two-corner gates, 5: all; a list is weighed with the thresholds; "
                         "default 0)")
    ap.add_argument("--json", type=Path, default=None, help="write the points as JSON here")
    ap.add_argument("--plot", type=Path, default=None, help="draw P / R and the single-gate errors against time here")
    args = ap.parse_args(argv)
    try:
        ts = [float(v) for v in args.thresholds.split(",") if v.strip()]
    except ValueError:
        raise cli.UsageError(f"--thresholds takes numbers separated by commas, got {args.thresholds!r}") from None
    if not ts or not all(0.0 < v < 1.0 for v in ts):
        raise cli.UsageError("--thresholds must be one or more values in (0, 1)")
    try:
        supports = [int(v) for v in args.support.split(",") if v.strip()]
    except ValueError:
        raise cli.UsageError(f"--support takes integers separated by commas, got {args.support!r}") from None
    if not supports or not all(v == 0 or 3 <= v <= 5 for v in supports):
        raise cli.UsageError(f"--support values must be 0 (none) or 3, 4, 5 (gates with fewer corners checked), "
                             f"got {args.support!r}")
    if not args.run.is_dir():
        raise cli.UsageError(f"--run {args.run} is not a folder")
    points_at = checkpoints(args.run)
    if not points_at:
        raise cli.UsageError(f"{args.run} holds no corner checkpoint (RUN/<step> or RUN/validations/<step>)")
    import numpy as np

    from gatejax.data import splits
    from gatejax.detectors import fusion
    from gatejax.detectors import metrics
    from gatejax.detectors.corners import checkpoint as cck
    from gatejax.detectors.corners import driver as cdrv
    from gatejax.detectors.gatenet import train as T
    from gatejax.geometry import fisheye

    if min(ts) < fusion.CENTRE_FLOOR:
        raise cli.UsageError(f"--thresholds must be >= {fusion.CENTRE_FLOOR} (the centre peaks decoded)")
    results = json.loads((args.run / "results.json").read_text()) if (args.run / "results.json").exists() else {}
    timing = {int(v["step"]): v for v in results.get("validations", [])}
    _, config, _, _ = cck.load(points_at[-1][1])
    if not config.centre_head:
        raise cli.UsageError(f"{args.run} was trained without the centre head (train_corners --centre-head 1)")
    if not args.data.is_dir():
        raise cli.UsageError(f"--data {args.data} does not exist")
    grid, size = tuple(config.train.grid), tuple(config.image_size)
    data = splits.load_data(args.data, size, need_train=False)
    idx = data.split(args.split)
    if len(idx) == 0:
        raise cli.UsageError(f"the {args.split} split of {args.data} is empty")
    ds = data.ds
    camera = ds.camera or fisheye.authors_camera(size)
    target = np.asarray(T.encode_batch({k: getattr(ds, k)[idx] for k in ("center_px", "distance_m", "yaw_rad", "mask")},
                                       grid, size))
    scene = ds.scene[idx]
    print(f"the one-network route of {args.run} on {args.data} ({args.split}, {len(idx)} images), centre thresholds "
          f"{ts}; {len(points_at)} checkpoints", flush=True)
    points = []
    for step, path in points_at:
        variables, cconf, _, _ = cck.load(path)
        outs = cdrv.predict(variables, cconf.arch, ds.images[idx])
        found, peaks = cdrv.detect(outs, cconf), fusion.centre_peaks(outs, cconf.stride, cconf.max_peaks)
        rows = []
        for sup in supports:
            f = fusion.fuse(found, camera, grid, size, 2, "centres", centres=peaks, support=sup)
            for t in ts:
                m = metrics.evaluate(fusion.combine(f, t)[1], target, scene, THRESHOLD)
                single, o = m["labels"].get("single", {}), m["overall"]
                rows.append({"threshold": t, "support": sup, "unsupported": f.counts["unsupported"],
                             "precision": o["precision"], "recall": o["recall"], "tp": o["tp"], "fp": o["fp"],
                             "single": [single.get(k, float("nan")) for k in ("e_c", "e_d", "e_theta")]})
        v = timing.get(step, {})
        point = {"step": step, "checkpoint": str(path), "wall_s": v.get("wall_s"), "cpu_s": v.get("cpu_s"),
                 "thresholds": rows, "best": pick(rows)}
        points.append(point)
        b = point["best"]
        print(f"step {step}: threshold {b['threshold']:g}, support {b['support']}  P {b['precision']:.3f} "
              f"R {b['recall']:.3f}  single "
              f"{b['single'][0]:.3f} / {b['single'][1]:.3f} m / {b['single'][2]:.3f}"
              + ("  target met" if b["met"] else ""), flush=True)
    fmt = lambda v, d=0: "n/a" if v is None else f"{v:.{d}f}"  # noqa: E731
    print("\n| step | train wall s | CPU s | centre threshold | support | all P | all R | single E_c | E_d (m) | E_θ | "
          "target |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for p in points:
        b = p["best"]
        print(f"| {p['step']} | {fmt(p['wall_s'])} | {fmt(p['cpu_s'])} | {b['threshold']:g} | {b['support']} | "
              f"{b['precision']:.3f} | "
              f"{b['recall']:.3f} | {b['single'][0]:.3f} | {b['single'][1]:.3f} | {b['single'][2]:.3f} | "
              f"{'met' if b['met'] else 'not met'} |")
    segments = results.get("segments", [])
    for g in segments:
        steal = g.get("steal_share")
        print(f"training process, steps {g.get('from_step')}-{g.get('to_step')}: load {g.get('load_start', 0):.2f} -> "
              f"{g.get('load_end', 0):.2f}, CPU steal " + ("n/a" if steal is None else f"{100 * steal:.1f} %"))
    if not segments:
        print("(the run recorded no load or steal: trained before gatejax.detectors.corners.driver wrote them)")
    first = next((p for p in points if p["best"]["met"]), None)
    print("\n" + (f"target first met at step {first['step']} ({fmt(first['wall_s'])} s of training, threshold "
                  f"{first['best']['threshold']:g}, support {first['best']['support']})" if first
                  else "target not met at any kept validation"))
    if args.json:
        from gatejax.detectors.gatenet.checkpoint import clean_json
        from gatejax.training.machine import describe

        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(clean_json({
            "run": str(args.run), "data": str(args.data), "split": args.split, "target": TARGET, "thresholds": ts,
            "supports": supports,
            "machine": describe(), "segments": segments, "points": points,
            "first_met": None if first is None else {"step": first["step"], "wall_s": first["wall_s"],
                                                     "threshold": first["best"]["threshold"],
                                                     "support": first["best"]["support"]}}), indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.plot:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        plot(points, args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
