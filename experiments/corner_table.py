"""Table I of the corner detector beside GateNet: centre, distance and yaw from a gate's corners.

    python -m experiments.corner_table [--corners corners-unet-synth10k] [--checkpoint gatenet-3x4-synth40k]
                                       [--data DIR] [--split test] [--three-corners] [--two-corners] [--json OUT]
                                       [--gatenet-threshold T] [--scan-gatenet-thresholds 0.7,0.75,0.8]
                                       [--residual gatenet|centres]

The corner UNet (``gatejax.corners``) finds each gate's four inner corners; one-gate PnP on
the 1.5 m opening turns a gate with all four into GateNet's three quantities (centre pixel,
distance, relative yaw: ``gatejax.corners.gates``), put in GateNet's grid by the encoder's
cell rule. On the same images the script scores, with the same Eq. 2 and detection code
(``gatejax.metrics``; confidence 1 for a corner gate):

* **on the same cells**: per scene label, the gate cells where the corner detector has a
  gate, its errors there beside GateNet's errors on those cells (and GateNet's on all);
* **as detectors** (Table I, Eq. 2: every gate cell counts, a missed gate's cell with its
  zero prediction): GateNet, the corner detector alone, the two combined (the corner
  gate where it has one, GateNet's cell elsewhere, counted when its confidence is above
  ``--gatenet-threshold``) and fused: combined, less GateNet's cells that a corner gate
  accounts for (``gatejax.corners.gates.explained``: the cell meets the box of the gate's four
  corners as its pose projects them, and GateNet's distance there is within 50 % of the
  gate's; one gate, one detection).

``--residual centres`` takes the gates the corners do not place from the corner UNet's own
centre head (a UNet trained with ``--centre-head 1``) instead of GateNet: its centre peaks
that no corner gate explains (``gatejax.corners.gates.explained_points``: in the box of the
gate's corners, the distance within 50 %), counted above ``--gatenet-threshold`` (then the
centre-peak threshold), and the two-corner gates' yaw from the centre head as well: the
fused detector is then one network. The tables add the centre head alone as a detector.

``--scan-gatenet-thresholds`` adds the fused detector's precision, recall and single-gate
errors at each listed GateNet threshold from the same predictions: choose the threshold on
``--split val``, then score the test split at it. The dataset needs only images and
GateNet's labels (no corner labels).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from gatejax import cli

LABELS = ("single", "multiple", "occlusion", "partial", "close", "far")


@cli.guard
def main(argv=None) -> int:
    ap = cli.Parser(prog="python -m experiments.corner_table", description=__doc__.split("\n\n")[0],
                    formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
                    epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--corners", default="corners-unet-synth10k", help="corner checkpoint (path or shipped name)")
    ap.add_argument("--checkpoint", default="gatenet-3x4-synth40k", help="GateNet checkpoint (path or shipped name)")
    ap.add_argument("--data", type=Path, default=None, help="dataset (default: the GateNet run's own)")
    ap.add_argument("--split", default="test", choices=("train", "val", "test", "all"))
    ap.add_argument("--threshold", type=float, default=0.7, help="detection confidence (default 0.7)")
    ap.add_argument("--gatenet-threshold", type=float, default=None,
                    help="combined detector: a GateNet cell without a corner gate counts only above this "
                         "confidence (default: --threshold); choose it on the val split")
    ap.add_argument("--three-corners", action="store_true",
                    help="also solve gates with three of their four corners found (the gate upright, the drone nearly "
                         "level: gatejax.corners.gates.quantities)")
    ap.add_argument("--two-corners", action="store_true",
                    help="also solve gates with two corners found (implies --three-corners; upright prior, and "
                         "GateNet's yaw in the cell the gate explains, else a facing prior)")
    ap.add_argument("--scan-gatenet-thresholds", default=None, metavar="T1,T2,...",
                    help="also print the fused detector's P / R and single-gate errors at each of these GateNet "
                         "thresholds (one pass; for choosing --gatenet-threshold on the val split)")
    ap.add_argument("--residual", choices=("gatenet", "centres"), default="gatenet",
                    help="where the gates the corners miss come from: GateNet's cells (default) or the corner UNet's "
                         "centre head (a UNet trained with --centre-head 1; then GateNet is only compared with)")
    ap.add_argument("--json", type=Path, default=None, help="write the tables as JSON here")
    args = ap.parse_args(argv)
    net_t = args.threshold if args.gatenet_threshold is None else args.gatenet_threshold
    if not 0.0 < args.threshold < 1.0 or not 0.0 < net_t < 1.0:
        raise cli.UsageError("--threshold and --gatenet-threshold must be in (0, 1)")
    scan = []
    if args.scan_gatenet_thresholds is not None:
        try:
            scan = [float(v) for v in args.scan_gatenet_thresholds.split(",") if v.strip()]
        except ValueError:
            raise cli.UsageError(f"--scan-gatenet-thresholds takes numbers separated by commas, got "
                                 f"{args.scan_gatenet_thresholds!r}") from None
        if not scan or not all(0.0 < v < 1.0 for v in scan):
            raise cli.UsageError("--scan-gatenet-thresholds must be one or more values in (0, 1)")

    import numpy as np
    from tqdm import tqdm

    from gatejax import checkpoint, driver, fisheye, metrics
    from gatejax.corners import checkpoint as cck
    from gatejax.corners import driver as cdrv
    from gatejax.corners import fusion
    from gatejax.data import splits

    state, config, meta = driver.load_for_eval(checkpoint.resolve(args.checkpoint))
    root = args.data or (Path(meta["data"]) if meta.get("data") else None)
    if root is None or not Path(root).exists():
        raise cli.UsageError(f"the dataset {root} does not exist; pass --data DIR")
    variables, cconf, _, _ = cck.load(args.corners)
    if args.residual == "centres" and not cconf.centre_head:
        raise cli.UsageError(f"--residual centres needs a corner UNet with the centre head; {args.corners} has none "
                             "(train one with python -m experiments.train_corners ... --centre-head 1)")
    if args.residual == "centres" and min([net_t, *scan]) < fusion.CENTRE_FLOOR:
        raise cli.UsageError(f"with --residual centres the thresholds must be >= {fusion.CENTRE_FLOOR} (the centre "
                             "peaks decoded)")
    if tuple(cconf.image_size) != tuple(config.image_size):
        raise cli.UsageError(f"the corner detector's input {cconf.image_size} differs from GateNet's {config.image_size}")
    data = splits.load_data(root, config.image_size, need_train=False)
    idx = data.split(args.split)
    if len(idx) == 0:
        raise cli.UsageError(f"the {args.split} split of {root} is empty")
    ds = data.ds
    camera = ds.camera or fisheye.authors_camera(tuple(config.image_size))
    if ds.camera is None:
        print(f"note: {root} has no camera.json; the authors' calibration scaled to the input is used")

    print(f"GateNet {args.checkpoint} and corners {args.corners} on {root} ({args.split}, {len(idx)} images)")
    outs = np.concatenate([cdrv.predict(variables, cconf.arch, ds.images[idx[s:s + 256]])
                           for s in tqdm(range(0, len(idx), 256), desc="corner UNet", leave=False)])
    found = cdrv.detect(outs, cconf)
    net_pred, target, _ = driver.predict(state, data, idx)
    cents = fusion.centre_peaks(outs, cconf.stride, cconf.max_peaks) if cconf.centre_head else None
    need = 2 if args.two_corners else 3 if args.three_corners else 4
    f = fusion.fuse(found, camera, config.grid, config.image_size, need, args.residual, net_pred=net_pred,
                    centres=cents)
    corner_pred, has, counts = f.corner_pred, f.has, f.counts
    if args.two_corners:
        print(f"two-corner gates placed with {'the centre head' if args.residual == 'centres' else 'GateNet'}'s yaw: "
              f"{counts['two_corner_yaw_from_residual']} of {counts['with'][2][0]}")
    centre_pred = f.centre_pred

    hybrid, fused = fusion.combine(f, net_t)
    scene = ds.scene[idx]

    # the same cells
    gate = target[..., 0] > 0.5

    e_cor, e_net = metrics.cell_errors(corner_pred, target), metrics.cell_errors(net_pred, target)
    same = {}
    lines = ["| scene | gate cells | with a corner gate | corners E_c / E_d / E_θ there | GateNet there | GateNet, all cells |",
             "|---|---:|---:|---|---|---|"]
    for lab in (*LABELS, "all"):
        sel = gate & ((scene == lab)[:, None, None] if lab != "all" else True)
        both = sel & has
        n, nb = int(sel.sum()), int(both.sum())
        if n == 0:
            continue
        c = e_cor[both].mean(0) if nb else np.full(3, np.nan)
        m = e_net[both].mean(0) if nb else np.full(3, np.nan)
        a = e_net[sel].mean(0)
        same[lab] = {"gate_cells": n, "with_corner_gate": nb, "corners": c.tolist(), "gatenet_same": m.tolist(),
                     "gatenet_all": a.tolist()}
        lines.append(f"| {lab} | {n} | {nb} ({100 * nb / n:.0f} %) | {c[0]:.3f} / {c[1]:.3f} / {c[2]:.3f} | "
                     f"{m[0]:.3f} / {m[1]:.3f} / {m[2]:.3f} | {a[0]:.3f} / {a[1]:.3f} / {a[2]:.3f} |")
    print("\nPer gate cell, where the corner detector has a gate in the cell (E_c in cells, E_d m, E_θ rad):\n")
    print("\n".join(lines))

    detectors = [("gatenet", net_pred), ("corners", corner_pred)]
    if centre_pred is not None:
        detectors.append(("centres", centre_pred))
    tables = {name: metrics.evaluate(p, target, scene, args.threshold)
              for name, p in (*detectors, ("combined", hybrid), ("fused", fused))}
    rows = ["| detector | single E_c | E_d (m) | E_θ | all E_c | E_d | E_θ | all P | all R |", "|---|---|---|---|---|---|---|---|---|"]
    for name, t in tables.items():
        s, o = t["labels"].get("single", {}), t["overall"]
        rows.append(f"| {name} | {s.get('e_c', float('nan')):.3f} | {s.get('e_d', float('nan')):.3f} | "
                    f"{s.get('e_theta', float('nan')):.3f} | {o['e_c']:.3f} | {o['e_d']:.3f} | {o['e_theta']:.3f} | "
                    f"{o['precision']:.3f} | {o['recall']:.3f} |")
    what = "the centre head's unexplained peaks" if args.residual == "centres" else "GateNet's cells"
    print(f"\nTable I (Eq. 2 per sample, every gate cell; detection at confidence {args.threshold:g}; "
          f"combined: {what} above {net_t:g}; fused: less those a corner gate explains):\n")
    print("\n".join(rows))
    # GateNet's false positives next to a gate cell (8 neighbours): its duplicates of a gate it sees
    scanned = []
    if scan:
        print(f"\nfused at each {'centre' if args.residual == 'centres' else 'GateNet'} threshold (all labels P / R; "
              "single gate E_c / E_d / E_θ):\n")
        print("| threshold | all P | all R | single E_c | E_d (m) | E_θ |\n|---:|---:|---:|---:|---:|---:|")
        for t in scan:
            tf = metrics.evaluate(fusion.combine(f, t)[1], target, scene, args.threshold)
            s, o = tf["labels"].get("single", {}), tf["overall"]
            scanned.append({"gatenet_threshold": t, "precision": o["precision"], "recall": o["recall"],
                            "tp": o["tp"], "fp": o["fp"],
                            "single": [s.get(k, float("nan")) for k in ("e_c", "e_d", "e_theta")]})
            print(f"| {t:g} | {o['precision']:.3f} | {o['recall']:.3f} | {s.get('e_c', float('nan')):.3f} | "
                  f"{s.get('e_d', float('nan')):.3f} | {s.get('e_theta', float('nan')):.3f} |")
    net_fp = (net_pred[..., 0] > args.threshold) & ~gate
    near = np.zeros_like(gate)
    padded = np.pad(gate, ((0, 0), (1, 1), (1, 1)))
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            near |= padded[:, 1 + dr:1 + dr + gate.shape[1], 1 + dc:1 + dc + gate.shape[2]]
    fp_next = int((net_fp & near).sum())
    print(f"\nGateNet's false positives: {int(net_fp.sum())}, next to a gate cell: {fp_next}")
    print(f"(corner gates with {need} or more corners: {counts['corner_gates']}, solved: {counts['solved']}"
          + "".join(f"; with {c}: {n}, solved {ok}" for c, (n, ok) in counts["with"].items() if c >= need) + ")")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(checkpoint.clean_json(
            {"gatenet": str(args.checkpoint), "corners": str(args.corners), "data": str(root), "split": args.split,
             "threshold": args.threshold, "gatenet_threshold": net_t, "same_cells": same, "tables": tables,
             "corner_gates": counts["corner_gates"], "pnp_ok": counts["solved"],
             "three_corners": bool(args.three_corners), "two_corners": bool(args.two_corners),
             "residual": args.residual, "three_corner_gates": counts["with"][3][0],
             "two_corner_gates": counts["with"][2][0],
             "gatenet_fp": int(net_fp.sum()), "gatenet_fp_next_to_gate": fp_next, "scan": scanned}),
            indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
