"""Evaluate an ego-motion run on a sequence: t_rel, RMSE, time per pose, the anchors on the same frames, the figures.

    python -m experiments.evaluate_egomotion --checkpoint RUN --out DIR [--data DIR | --track eight-eval --laps 4]
        [--anchors vo,pnp | none] [--pnp-corners auto|detector|truth] [--corner-model NAME]

Without --data, the evaluation track (eight-eval: another figure-eight than the training
one, 4 laps, 821 frames) is rendered afresh into DIR/sequence at the training data's frame
size. The frames go through the pipeline one at a time, as from the camera (resize to the
network's input, Canny, the two 6-frame stacks, the network at batch 1), each part of each
frame timed: ms_canny, ms_resize, ms_stack, ms_network are medians over the frames and
ms_per_pose their sum, printed beside the paper's 12.8 ms (i5-9300 + RTX 2060). The
predicted translations are integrated with the true orientations (Eq. 2) from the true
pose of the first stack's second-to-last frame.

Anchors, on the same frames, each with t_rel, RMSE and ms per pose (gatejax.egomotion.anchors):
the constant-motion anchor (the training targets' mean translation predicted for every
frame, integrated the same way: with the true orientations it already follows the track,
so the network's worth is how far below it lands); ``vo``, classical monocular VO
(Shi-Tomasi features tracked by Lucas-Kanade, undistorted through the sequence's fisheye,
cv2.findEssentialMat + cv2.recoverPose, the scale of each step from the truth as usual for
monocular VO, integrated as Eq. 2); ``pnp``, the project's PnP localisation on gate
corners, scored over the frames it localises, with the coverage, and its constant-velocity
filter over every frame. --pnp-corners: ``detector`` runs --corner-model (default the
shipped corners-centres-synth10k) on the frames resized to its input, its gates put in the
map gates' slots by the truth (oracle association); ``truth`` takes the renderer's exact
corners; ``auto`` (default) the detector where the frames have its input's aspect ratio and
are at least its size, else the truth. The table printed says which.

Writes DIR/metrics.json (t_rel_m, rmse_m, rmse_unaligned_m, the ms_* fields, loss_m,
per-segment errors, constant, anchors, the comparison table; definitions in
gatejax.egomotion.metrics), DIR/trajectory.png (top view, truth vs estimate),
DIR/segment_errors.png (error per segment length), DIR/anchors.png (top view of the truth,
the network and the anchors) and DIR/estimate.txt (the estimated trajectory, TUM format).
With the PnP anchor, the network's translations are also fused with PnP's poses, the
network as the filter's motion model (gatejax.egomotion.fusion; --motion-std), against
PnP with the constant-velocity filter over every frame of the flight.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from gatejax import cli


def build_parser() -> cli.Parser:
    from gatejax.egomotion.sequences import EVAL, TRACKS

    ap = cli.Parser(prog="python -m experiments.evaluate_egomotion", description=__doc__.split("\n\n")[0],
                    epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, metavar="RUN",
                    help="run folder of python -m experiments.train_egomotion (or a shipped model's name)")
    ap.add_argument("--out", type=Path, required=True, help="output folder (metrics.json, figures)")
    ap.add_argument("--data", type=Path, default=None, help="sequence folder (default: render the evaluation track)")
    ap.add_argument("--track", choices=sorted(TRACKS), default=None,
                    help=f"track rendered without --data (default {EVAL.track})")
    ap.add_argument("--laps", type=int, default=None, help=f"laps rendered without --data (default {EVAL.laps})")
    ap.add_argument("--hall-seed", type=int, default=None,
                    help=f"hall seed (textures, lighting, camera noise) rendered without --data (default {EVAL.seed})")
    ap.add_argument("--anchors", default="vo,pnp", metavar="LIST",
                    help="anchors beside the constant-motion one: vo, pnp, both comma-separated, or none "
                         "(default vo,pnp)")
    ap.add_argument("--pnp-corners", choices=("auto", "detector", "truth"), default="auto",
                    help="the corners of the PnP anchor (default auto: the detector where the frames fit it)")
    ap.add_argument("--corner-model", default="corners-centres-synth10k", metavar="NAME_OR_PATH",
                    help="the corner detector of the PnP anchor (default the shipped corners-centres-synth10k)")
    ap.add_argument("--motion-std", type=float, default=0.05, metavar="M",
                    help="with the PnP anchor: the network's error per axis and frame (m) in the filter that "
                         "fuses its motion with PnP (default 0.05)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


ANCHORS = ("vo", "pnp")


def parse_anchors(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if names == ["none"]:
        return []
    bad = [n for n in names if n not in ANCHORS]
    if bad or not names:
        raise cli.UsageError(f"--anchors takes {', '.join(ANCHORS)} (comma-separated) or none, got {text!r}")
    return names


def run_anchors(names, data, seq, corners: str, corner_model: str) -> dict:
    """The anchors of ``names`` on ``seq`` (the sequence folder ``data``)."""
    import numpy as np

    from gatejax.data import tum
    from gatejax.egomotion import anchors as A
    from gatejax.geometry import fisheye

    meta = tum.read_meta(data)
    h, w = seq.frames.shape[1:3]
    camera = fisheye.camera_from_dict(meta["camera"]) if "camera" in meta else fisheye.authors_camera((w, h))
    out = {}
    if "vo" in names:
        out["vo"] = A.visual_odometry(seq.frames, camera, seq.position_m, seq.rotation)
    if "pnp" in names:
        if meta.get("gates") is None:
            raise cli.UsageError(f"{data}/{tum.META} lists no gates: the PnP anchor needs the gate map")
        detector = None
        if corners != "truth":
            from gatejax.detectors.corners import checkpoint as cck

            variables, config, _, _ = cck.load(corner_model)
            fits = A.detector_matches((w, h), tuple(config.image_size))
            if corners == "detector" and not fits:
                raise cli.UsageError(f"{corner_model} takes {config.image_size[0]}x{config.image_size[1]} images; "
                                     f"the {w}x{h} frames of {data} do not have that aspect ratio or are smaller "
                                     "(--pnp-corners truth uses the renderer's corners)")
            detector = (variables, config) if fits else None
        rgb = tum.read_sequence(data, grey=False)[3] if detector is not None else None
        out["pnp"] = A.pnp_anchor(seq, np.asarray(meta["gates"], np.float64), camera, rgb, detector)
    return out


@cli.guard
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.data is not None and (args.track is not None or args.laps is not None or args.hall_seed is not None):
        raise cli.UsageError("--track, --laps and --hall-seed choose the flight to render; they do not apply with --data")
    if args.laps is not None and args.laps < 1:
        raise cli.UsageError(f"--laps must be >= 1, got {args.laps}")
    if not args.motion_std > 0:
        raise cli.UsageError(f"--motion-std must be positive, got {args.motion_std}")
    anchor_names = parse_anchors(args.anchors)
    import dataclasses

    import numpy as np
    from tqdm import tqdm

    from gatejax.training.storage import clean_json
    from gatejax.data import tum
    from gatejax.egomotion import driver, plots
    from gatejax.egomotion import sequences as S

    variables, config, meta = driver.load(args.checkpoint)
    args.out.mkdir(parents=True, exist_ok=True)
    data = args.data
    if data is None:
        trained_on = (meta.get("data") or {}).get("spec") or {}
        spec = dataclasses.replace(S.EVAL, track=args.track or S.EVAL.track, laps=args.laps or S.EVAL.laps,
                                   seed=S.EVAL.seed if args.hall_seed is None else args.hall_seed,
                                   camera_size=tuple(trained_on.get("camera_size", S.EVAL.camera_size)))
        data = driver.write_sequence(args.out / "sequence", spec,
                                     progress=lambda it: tqdm(it, desc="rendering", unit="frame", disable=args.quiet))
    seq = driver.read_sequence(data)
    gates = tum.read_meta(data).get("gates")
    r = driver.evaluate(variables, config, seq, meta.get("target_mean_m"))
    est = r["estimate_m"]
    first = S.STACK - 2
    tum.write_poses(args.out / "estimate.txt", seq.time_s[first:], est, seq.quat_xyzw[first:])
    title = f"{Path(args.checkpoint).name} on {Path(data).name}: t_rel {r['t_rel_m']:.2f} m, RMSE {r['rmse_m']:.2f} m"
    plots.trajectory(args.out / "trajectory.png", r["truth_m"], est, None if gates is None else np.asarray(gates),
                     title)
    plots.segment_errors(args.out / "segment_errors.png", [s["length_m"] for s in r["segments"]],
                         r["segment_errors_m"], title)
    anchors = run_anchors(anchor_names, data, seq, args.pnp_corners, args.corner_model)
    from gatejax.egomotion import fusion
    from gatejax.egomotion import report as RP

    if "pnp" in anchors:
        anchors["fusion"] = fusion.motion_anchor(r["predicted_m"], seq.position_m, seq.rotation,
                                                 anchors["pnp"]["track"], first,
                                                 fusion.MotionFilterConfig(motion_std_m=args.motion_std))

    rows = RP.comparison_rows(r, anchors)
    if anchors:
        tracks = {"two-stream network": est}
        tracks.update({name: anchors[key][field] for key, field, name in
                       (("vo", "estimate_m", "monocular VO"), ("pnp", "estimate_m", "PnP per frame"),
                        ("fusion", "position_m", "network + PnP")) if key in anchors})
        plots.estimates(args.out / "anchors.png", r["truth_m"], tracks,
                        None if gates is None else np.asarray(gates), title)
    plain = lambda d: {k: v for k, v in d.items()  # noqa: E731
                       if not isinstance(v, np.ndarray) and k not in ("segment_errors_m", "track")}
    report = plain(r)
    report.update(checkpoint=str(args.checkpoint), data=str(data), config=config.to_dict(),
                  anchors={k: plain(v) for k, v in anchors.items()}, comparison=rows, paper=RP.PAPER,
                  load_average=os.getloadavg()[0])
    (args.out / "metrics.json").write_text(json.dumps(clean_json(report), indent=1) + "\n")
    print(f"{data}: {seq.describe()}; {r['poses']} poses over {r['length_m']:.1f} m")
    print(f"t_rel_m {r['t_rel_m']:.3f}  rmse_m {r['rmse_m']:.3f} (unaligned {r['rmse_unaligned_m']:.3f})  "
          f"loss_m {r['loss_m']:.4f}")
    print(f"{RP.times_line(r)}; load average {report['load_average']:.2f}")
    c = r["constant"]
    print(f"constant-motion anchor ({c['source']}): t_rel_m {c['t_rel_m']:.3f}  rmse_m {c['rmse_m']:.3f}  "
          f"loss_m {c['loss_m']:.4f}")
    for s in r["segments"]:
        print(f"  segments of {s['length_m']:g} m: mean {s['mean_m']:.3f} m, median {s['median_m']:.3f} m "
              f"({s['count']})")
    if "vo" in anchors:
        v = anchors["vo"]
        print(f"monocular VO: {v['pairs_ok']}/{v['poses']} pairs posed, median {v['median_tracks']:.0f} tracks / "
              f"{v['median_inliers']:.0f} inliers, median direction error {v['median_direction_error_deg']:.2f} deg")
    if "pnp" in anchors:
        p = anchors["pnp"]
        print(f"PnP on gate corners ({p['corners']}): localises {p['frames_valid']}/{p['frames']} frames "
              f"({100 * p['coverage']:.1f} %); {len(p['frames_without_pose'])} frames without a pose are marked in "
              "metrics.json (anchors.pnp.frames_without_pose)")
        if "ms_detect" in p:
            print(f"  detector: {p['detections']} gates detected, {p['associated']} associated by the truth, corners "
                  f"{p['corner_error_median_px']:.2f} px off (median); ms per frame: detection {p['ms_detect']:.2f} + "
                  f"PnP {p['ms_pnp']:.2f}")
        f = anchors["fusion"]
        print(f"over every frame ({f['frames']}; {f['frames_without_pnp']} without a PnP pose), mean position error: "
              + ", ".join(f"{name} {f[key]['every_frame']['mean_m']:.3f} m (without PnP "
                          f"{f[key]['frames_without_pnp'].get('mean_m', float('nan')):.3f})"
                          for key, name in (("network_and_pnp", "network + PnP"),
                                            ("pnp_filtered", "PnP + constant velocity"), ("network", "network alone")))
              + f"; PnP poses fused {f['pnp_used']}, refused {f['pnp_rejected']}, restarts {f['resets']}")
    print("\n" + RP.markdown(rows, ("estimate", "t_rel_m", "rmse_m", "ms_per_pose", "frames")) + "\n")
    print(f"wrote {args.out / 'metrics.json'}, trajectory.png, segment_errors.png, estimate.txt"
          + (", anchors.png" if anchors else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
