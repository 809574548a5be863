"""Fit the EKF measurement noise of a trained GateNet to its own errors.

    python -m experiments.fit_detector_noise --model NAME_OR_PATH [--data DIR] [--split val]
        [--estimator rms|robust] [--threshold T] [--out FILE]

Runs the network on labelled images it was not trained on (default: the validation split
of the dataset the checkpoint records; the test split is refused, it scores the model),
takes the detections that fall in ground-truth gate cells (confidence above the
checkpoint's decode threshold, as ``experiments.track`` decodes), and fits, per bin of the
measured distance, the standard deviation of each raw output channel (centre x and y in
pixels, distance, yaw; ``gatejax.mapping.detector_noise``). It prints the table (with the bias
and the back-projected 3-D position error of each bin) and writes it to
``CKPT/detector_noise.json`` (``--out`` for another file), where ``experiments.track
--model NAME_OR_PATH`` and ``experiments.calibrate --study pipeline --model CKPT`` find
it: the filter then uses R = diag(std^2) of the measured distance (camera model), carried
through the back-projection's Jacobian for the world model.

The errors of consecutive frames of a flight are strongly correlated (the network sees nearly
the same image from one frame to the next); labelled still images cannot show that, so a
calibration flight (``--flight-laps`` laps through a moved copy of the track, in another
room: ``--flight-seed``) measures each channel's integrated autocorrelation time ``tau``
(errors scaled by the fitted std; summed to the first negative correlation or
``--max-lag``). ``experiments.track`` multiplies the std by ``sqrt(tau x frame rate)``
(``--no-noise-correlation``: not).

Where two gates meet in the image the network (one gate per grid cell) blends them. On the
same validation images, each detection's errors (in fitted stds) are binned by the distance
from its centre to the second-nearest labelled gate centre and compared with those of the
detections alone in their image; the crowding radius is the upper edge of the run of bins,
from the nearest, in which a position channel errs more than ``--crowd-factor`` (1.5) times
as much (``gatejax.mapping.detector_noise.fit_crowding``). ``experiments.track`` then fuses no
detection with two or more predicted gates within that radius (``--no-crowding``: it does).

``--estimator rms`` (default): root mean square about zero, bias and tails included;
``robust``: 1.4826 x the median absolute deviation, the core only (the chi-square gate then
treats the tails as outliers).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from gatejax import cli


def parse_args(argv=None):
    ap = cli.Parser(prog="python -m experiments.fit_detector_noise", description=__doc__.split("\n\n")[0],
                    formatter_class=argparse.RawDescriptionHelpFormatter,
                    epilog="\n\n".join(__doc__.split("\n\n")[2:]))
    cli.add_model_argument(ap)
    ap.add_argument("--data", type=Path, default=None,
                    help="labelled dataset (default: the one the checkpoint was trained on)")
    ap.add_argument("--split", default="val", choices=("val", "train"),
                    help="split to fit on (default val; the test split is not offered: it scores the model)")
    ap.add_argument("--estimator", default="rms", choices=("rms", "robust"),
                    help="std per bin: rms (bias and tails included, default) or robust (1.4826 MAD)")
    ap.add_argument("--threshold", type=float, default=None,
                    help="decode confidence threshold (default: the model's mapping threshold, as experiments.track decodes)")
    ap.add_argument("--edges", default=None,
                    help="measured-distance bin edges in m, comma-separated (default "
                         "0,1,1.5,2,2.5,3,4,5,6,8,10,13,inf)")
    ap.add_argument("--min-per-bin", type=int, default=30,
                    help="a bin with fewer matched detections is merged into the next (default 30)")
    ap.add_argument("--flight-laps", type=int, default=2,
                    help="laps of the calibration flight that measures the errors' correlation over "
                         "time (0: none; the filter then treats frames as independent) (default 2)")
    ap.add_argument("--flight-seed", type=int, default=99,
                    help="seed of the calibration flight's track and room (default 99; "
                         "experiments.track flies the default track in rooms drawn from its --seed)")
    ap.add_argument("--max-lag", type=float, default=2.0,
                    help="longest lag (s) summed into the correlation time (default 2)")
    ap.add_argument("--crowd-factor", type=float, default=1.5,
                    help="a bin of the distance to the second-nearest gate is crowded when a position "
                         "channel errs more than this many times as much as alone (default 1.5)")
    ap.add_argument("--out", type=Path, default=None, help="output file (default CKPT/detector_noise.json)")
    args = ap.parse_args(argv)
    if args.threshold is not None and not 0 < args.threshold < 1:
        ap.error(f"--threshold must be in (0, 1), got {args.threshold}")
    if not 0 <= args.flight_laps <= 10:
        ap.error(f"--flight-laps must be in [0, 10], got {args.flight_laps}")
    if not 0 < args.max_lag <= 10:
        ap.error(f"--max-lag must be in (0, 10] s, got {args.max_lag}")
    if not 1 < args.crowd_factor <= 10:
        ap.error(f"--crowd-factor must be in (1, 10], got {args.crowd_factor}")
    if args.min_per_bin < 2:
        ap.error(f"--min-per-bin must be >= 2, got {args.min_per_bin}")
    if args.edges is not None:
        try:
            args.edges = [float(v) for v in args.edges.split(",")]
        except ValueError:
            ap.error(f"--edges: expected comma-separated numbers such as 0,2,5,inf, got {args.edges!r}")
        if len(args.edges) < 2 or any(b <= a for a, b in zip(args.edges, args.edges[1:])) or args.edges[0] < 0:
            ap.error(f"--edges must be at least two increasing values >= 0, got {args.edges}")
    return args


@cli.guard
def main(argv=None) -> int:
    args = parse_args(argv)
    import numpy as np

    import jax.numpy as jnp

    from gatejax import detectors
    from gatejax.data import splits
    from gatejax.detectors.scoring import predict_split, split_indices
    from gatejax.mapping import detector_noise as dn
    from gatejax.mapping import ekf
    from gatejax.training.storage import clean_json

    net = detectors.load(args.model)
    meta = net.meta
    if args.out is None and detectors.is_shipped(net.path):
        raise cli.UsageError(f"{net.name} is a shipped model, whose folder is not written: pass --out FILE, then "
                             "--detector-noise FILE to experiments.track / calibrate")
    if args.out is not None and detectors.is_shipped(args.out):
        raise cli.UsageError(f"--out {args.out} is inside a shipped model's folder (checkpoints/); write elsewhere")
    data_root = args.data
    if data_root is None:
        if not meta.get("data"):
            raise cli.UsageError(f"{args.model} records no dataset; pass --data DIR")
        data_root = Path(meta["data"])
        if not data_root.exists():
            raise cli.UsageError(f"the dataset {data_root} that {args.model} was trained on does not "
                                 "exist (here); pass --data DIR")
    threshold = float(net.mapping_threshold if args.threshold is None else args.threshold)
    if net.camera_note:
        print(f"note: {net.camera_note}")
    t0 = time.time()
    data = splits.load_data(data_root, net.image_size, need_train=False)
    indices = split_indices(data, args.split)
    if (meta.get("data") and Path(meta["data"]).resolve() == Path(data_root).resolve()
            and args.split == "train"):
        print("warning: fitting on the split the network was trained on underestimates its errors",
              file=sys.stderr)
    pred, target, _ = predict_split(net, data, indices, threshold)  # GateNet: as it was validated
    found = dn.matched_errors(pred, target, threshold, tuple(net.image_size), net.camera,
                              np.asarray(data.arrays["center_px"])[indices], np.asarray(data.arrays["mask"])[indices])
    edges = dn.DEFAULT_EDGES_M if args.edges is None else args.edges
    try:
        bins = dn.fit(found["errors"], found["measured_distance_m"], edges, args.estimator,
                      args.min_per_bin, found["position_error_m"])
    except ValueError as e:
        raise cli.UsageError(f"{data_root} {args.split} split: {e}") from None
    provenance = {
        "checkpoint": str(args.model), "family": net.family, "step": int(net.step), "grid": list(net.grid),
        "image_size": list(net.image_size), "data": str(data_root), "data_fingerprint": data.fingerprint,
        "split": args.split, "images": found["images"], "threshold": threshold, "estimator": args.estimator,
        "support": int(net.settings.get("support", 0)),
        "gate_cells": found["gate_cells"], "matched": found["matched"],
        "false_positive_cells": found["false_positive_cells"],
        "command": "python -m experiments.fit_detector_noise " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    content = dn.to_json(bins, **provenance)
    std = np.asarray(ekf.fitted_raw_std(jnp.asarray(found["measured_distance_m"], jnp.float32), dn.to_noise(bins)))
    z = found["errors"][:, :3] / std[:, :3]
    try:
        content["crowding"] = dn.fit_crowding(z, found["second_gate_px"], factor=args.crowd_factor,
                                              min_per_bin=args.min_per_bin)
    except ValueError as e:
        raise cli.UsageError(f"{data_root} {args.split} split: {e}") from None
    content["correlation"] = (None if args.flight_laps == 0 else
                              flight_correlation(args, net, dn.to_noise(bins), threshold))
    out = args.out or dn.default_path(net.path)

    print(f"fit_detector_noise: {args.model} (step {net.step}) on {data_root} {args.split} "
          f"({found['images']} images, {time.time() - t0:.0f} s), threshold {threshold:g}, "
          f"estimator {args.estimator}")
    print(f"gate cells {found['gate_cells']}, detected {found['matched']} "
          f"({100 * found['matched'] / max(found['gate_cells'], 1):.0f}%), detections in cells without a gate "
          f"{found['false_positive_cells']}")
    head = (f"{'measured d (m)':>15} {'n':>5} {'knot':>5} | {'cx px':>11} | {'cy px':>11} | {'d m':>11} | "
            f"{'yaw rad':>11} | 3-D err m med/p90")
    print(head)
    print(f"{'':>27} | {'bias  std':>11} | {'bias  std':>11} | {'bias  std':>11} | {'bias  std':>11} |")
    for b in bins:
        hi = "inf" if b["hi_m"] is None or b["hi_m"] == float("inf") else f"{b['hi_m']:g}"
        cells = " | ".join(f"{b['bias'][ch]:+5.2f} {b['std'][ch]:5.2f}" for ch in dn.CHANNELS)
        pe = b["position_error_m"]
        print(f"{b['lo_m']:>7g}-{hi:<7} {b['n']:>5} {b['knot_m']:5.2f} | {cells} | {pe['median']:.2f} / {pe['p90']:.2f}")
    norm = np.linalg.norm(found["position_error_m"], axis=-1)
    print(f"3-D position error of the matched detections (optical frame): median {np.median(norm):.3f} m, "
          f"mean {norm.mean():.3f} m, 90th percentile {np.percentile(norm, 90):.3f} m")
    crowd = content["crowding"]
    print(f"crowding: errors (rms, in fitted stds) by the distance from a detection to the second-nearest "
          f"gate centre, relative to the {crowd['alone']['n']} detections alone in their image:")
    for b in crowd["bins"]:
        hi = "inf" if b["hi_px"] is None or b["hi_px"] == float("inf") else f"{b['hi_px']:g}"
        ratios = " ".join(f"{b['ratio'][ch]:5.2f}" for ch in dn.CROWD_CHANNELS)
        print(f"  {b['lo_px']:>5g}-{hi:<5} px  n {b['n']:>4}  cx/cy/d x {ratios}")
    print(f"  crowding radius {crowd['radius_px']:g} px (the run of bins from the nearest erring more than "
          f"{crowd['factor']:g}x): the filter fuses no detection with two or more predicted gates that near")
    corr = content["correlation"]
    if corr is None:
        print("no calibration flight (--flight-laps 0): the filter will treat frames as independent")
    else:
        print(f"calibration flight ({corr['laps']} laps of a moved track, room {corr['render_seed']}, "
              f"{corr['frames']} frames at {corr['rate_hz']:g} Hz, {corr['speed_mps']:g} m/s, "
              f"{corr['matched']} matched gate-frames):")
        for ch in dn.CHANNELS:
            print(f"  {ch:>10}: correlation time {corr['tau_s'][ch]:.2f} s ({corr['tau_frames'][ch]:.1f} frames), "
                  f"rho at 0.1/0.5/1 s {corr['rho_at_s'][ch]['0.1']:.2f}/{corr['rho_at_s'][ch]['0.5']:.2f}/"
                  f"{corr['rho_at_s'][ch]['1']:.2f}; in-flight error / fitted std (rms) {corr['rms_z'][ch]:.2f}")
        print("  the filter's std per frame = fitted std x sqrt(correlation time x frame rate)")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(clean_json(content), indent=1) + "\n")
    print(f"wrote {out}")
    return 0


def flight_correlation(args, net, noise, threshold: float) -> dict:
    """The errors' correlation time per channel on a calibration flight (``--flight-laps``
    laps of ``gatejax.mapping.detector_noise.calibration_track(--flight-seed)`` at 2 m/s and 50 Hz,
    rendered in room ``--flight-seed``), errors scaled by the fitted std first."""
    import jax.numpy as jnp
    import numpy as np

    from gatejax.mapping import detector_noise as dn, ekf
    from gatejax.mapping import flight as fl
    from gatejax.mapping import track as tr

    rate, speed = 50.0, 2.0
    flight = fl.fly(dn.calibration_track(args.flight_seed), args.flight_laps, speed, rate)
    detector = tr.model_detector(net, threshold)
    poses = flight.poses()
    key = jnp.array([0, args.flight_seed], jnp.uint32)  # the render seed is the key's last word
    pred = np.asarray(detector.predict(key, jnp.asarray(flight.gates_true), poses))
    errors, measured = dn.flight_errors(pred, flight.gates_true, poses, net.camera, threshold)
    std = np.asarray(ekf.fitted_raw_std(jnp.asarray(np.nan_to_num(measured), jnp.float32), noise), np.float64)
    z = errors / std
    max_lag = int(round(args.max_lag * rate))
    tau, rho_at, rms_z = {}, {}, {}
    for j, ch in enumerate(dn.CHANNELS):
        tau_frames, rho = dn.correlation_time(z[..., j], max_lag)
        tau[ch] = tau_frames
        rho_at[ch] = {k: float(rho[min(int(round(float(k) * rate)), max_lag)]) for k in ("0.1", "0.5", "1")}
        rms_z[ch] = float(np.sqrt(np.nanmean(z[..., j] ** 2)))
    return {"tau_frames": tau, "tau_s": {ch: v / rate for ch, v in tau.items()}, "rho_at_s": rho_at,
            "rms_z": rms_z, "rate_hz": rate, "speed_mps": speed, "laps": args.flight_laps,
            "track_seed": args.flight_seed, "render_seed": args.flight_seed, "frames": len(flight.time_s),
            "matched": int(np.sum(~np.isnan(measured))), "max_lag_s": args.max_lag}


if __name__ == "__main__":
    sys.exit(main())
