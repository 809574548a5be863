"""Vision-only localisation by PnP on gate corners along a simulated flight (the CTU thesis).

The flight (``gatejax.mapping.flight``): the 4-gate track, ``--laps`` laps at ``--speed`` m/s,
frames at ``--rate`` Hz. Every frame's gate corners come from the renderer's geometry
(``ViewRenderer.corners``: exact projection through the camera, inside the image, not
occluded), then a detector's imperfection is simulated: Gaussian noise of ``SIGMA`` px per
coordinate and each corner dropped with probability ``--drop``. PnP through the fisheye
model (``gatejax.geometry.pnp``) gives the pose from all the corners seen in a frame; a constant-
velocity Kalman filter fuses the poses with PnP's own covariance (``gatejax.mapping.localise``).

Studies (all against the true flight):

* the noise levels ``--noise-levels``: PnP and fused errors, all frames and frames with >= 2
  gates used (the thesis's pipeline: 22.75 m mean; our goal: < 0.25 m at 1 px);
* at ``--sigma``: the error per number of gates used, per distance of the nearest gate, per
  largest off-axis angle of a corner (the fisheye's edge), and PnP's covariance against
  the errors;
* where the error comes from, at ``--sigma``: no dropped corners; every frame on its own
  (no last pose: no start without a whole gate, a lone gate's two mirror poses left
  unresolved); the lens taken for a pinhole (PnP on raw fisheye pixels, no undistortion);
  the focal length off by 1 %; a map off by ``--map-noise``.

With ``--model`` (a run of ``experiments.train_corners`` at ``--image-size``) the
flight is also rendered (``gatejax.mapping.corner_flight.render_flight``), the detector's gates
are decoded per frame, put in the map gates' slots by an *oracle* association (a detection
goes to the gate whose true corners agree with >= 2 of its corners within 4 px;
``gatejax.mapping.corner_flight.associate``) and localised like the oracle corners, with PnP's
covariance scaled by the detector's measured corner error: the ``detector`` table.

``--association predicted`` associates without the truth (``gatejax.mapping.association``): each
frame's gates (>= 2 corners) go to map gates by matching the map projected from the last
pose (extrapolated at constant velocity), verified by PnP, with a search over hypotheses
after a loss; ambiguous frames (a lone gate, the nearly point-symmetric track) stay
unassociated. It adds the ablation "association without the truth" (the configured
corners, shuffled per frame) and, with ``--model``, associates the detector's
gates the same way; both report how often the association is wrong against the truth
(a detection put in another gate's slot, or a false one accepted) and how many it misses.

Outputs in ``--out``: ``results.json`` (config, every table), ``trajectory.png`` (top view
and height: truth, PnP per frame, fused; like the thesis's trajectory comparison),
``errors.png`` (error over time with the gates used) and ``sources.png`` (error against
noise, gates, distance, off-axis angle).

Examples::

    python -m experiments.localise
    python -m experiments.localise --image-size 720x540 --laps 1 --noise-levels 0,1,2
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from gatejax import cli


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


class Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    pass


def parse_args(argv=None) -> argparse.Namespace:
    p = cli.Parser(prog="python -m experiments.localise", description=__doc__.split("\n\n")[0],
                   epilog=__doc__.split("\n\n", 1)[1], formatter_class=Formatter)
    p.add_argument("--image-size", dest="size", type=cli.parse_size, default="160x120",
                   help="image size WxH (the authors' camera scaled to it)")
    cli.add_alias(p, "--size", dest="size")
    p.add_argument("--laps", type=int, default=1, help="laps of the 4-gate track (about 580 frames each at 50 Hz)")
    p.add_argument("--speed", type=float, default=2.0, help="m/s (at most 2, as in the paper)")
    p.add_argument("--rate", type=float, default=50.0, help="camera frames per second")
    p.add_argument("--sigma", type=float, default=1.0, help="corner noise (px) of the breakdown and ablations")
    p.add_argument("--noise-levels", type=_floats, default="0,0.5,1,2,4", metavar="S1,S2,...",
                   help="corner noise levels (px) of the noise study")
    p.add_argument("--drop", type=float, default=0.1, help="probability that a visible corner is not detected")
    p.add_argument("--map-noise", type=float, default=0.05,
                   help="std (m) of the map error of the map-error ablation (yaw: 1 deg per 5 cm)")
    p.add_argument("--seed", type=int, default=0, help="of the noise, the drops and the map error")
    p.add_argument("--out", type=Path, default=Path("results/localise"), help="output folder")
    p.add_argument("--model", dest="corners_checkpoint", default=None, metavar="NAME_OR_PATH",
                   help="a corner detector, by shipped name or checkpoint path (experiments.train_corners): also "
                        "localise from its corners on rendered frames (associated as --association says)")
    cli.add_alias(p, "--corners-checkpoint", dest="corners_checkpoint")
    p.add_argument("--association", choices=("oracle", "predicted"), default="oracle",
                   help="how detections go to map gates: the truth's, or predicted from the last pose "
                        "without the truth (gatejax.mapping.association; adds an ablation row)")
    cli.add_progress_argument(p, "no progress bars")
    args = p.parse_args(argv)
    if not 1 <= args.laps <= 20:
        p.error(f"--laps must be in [1, 20], got {args.laps}")
    if not 0 < args.speed <= 2.0:
        p.error(f"--speed must be in (0, 2] m/s, got {args.speed}")
    if not 5 <= args.rate <= 200:
        p.error(f"--rate must be in [5, 200] Hz, got {args.rate}")
    for name, v in [("--sigma", args.sigma)] + [("--noise-levels", s) for s in args.noise_levels]:
        if not 0 <= v <= 50:
            p.error(f"{name} must be in [0, 50] px, got {v:g}")
    if not 0 <= args.drop < 1:
        p.error(f"--drop must be in [0, 1), got {args.drop}")
    if not 0 <= args.map_noise <= 2:
        p.error(f"--map-noise must be in [0, 2] m, got {args.map_noise}")
    if min(args.size) < 32:
        p.error(f"--image-size must be at least 32x32, got {args.size[0]}x{args.size[1]}")
    return args


LENS = "lens taken for a pinhole (no undistortion)"


def progress_bar(args, desc: str):
    from tqdm import tqdm

    return functools.partial(tqdm, desc=desc, leave=False, disable=args.no_progress)


def run_studies(args):
    """Every localised flight of the studies: ``(report, plot inputs)``."""
    import jax
    import jax.numpy as jnp

    from gatejax.geometry import fisheye
    from gatejax.mapping import flight as fl
    from gatejax.mapping import localise as lo

    detector = load_detector(args) if args.corners_checkpoint is not None else None  # bad input fails first
    camera = fisheye.authors_camera(tuple(args.size))
    flight = fl.fly(fl.default_track(), args.laps, args.speed, args.rate)
    corners = lo.flight_corners(flight, camera, progress=progress_bar(args, "corners"))
    run = lo.make_localiser()
    key = jax.random.PRNGKey(args.seed)
    rng = np.random.default_rng(args.seed)
    cmap = fl.coarse_map(rng, fl.default_track(), args.map_noise, math.radians(20.0) * args.map_noise)
    settings = [("noise", s, {"sigma_px": s}) for s in args.noise_levels]
    settings += [
        ("ablation", "as configured", {"sigma_px": args.sigma}),
        ("ablation", "no dropped corners", {"sigma_px": args.sigma, "drop_prob": 0.0}),
        ("ablation", "every frame on its own (no last pose)", {"sigma_px": args.sigma, "use_last_pose": False}),
        ("ablation", LENS, {"sigma_px": args.sigma, "pnp_camera": lo.pinhole_as_fisheye(camera)}),
        ("ablation", "focal length off by 1 %",
         {"sigma_px": args.sigma, "pnp_camera": camera.replace(fx=camera.fx * 1.01, fy=camera.fy * 1.01)}),
        ("ablation", f"map off by {args.map_noise:g} m", {"sigma_px": args.sigma, "map_gates": cmap}),
    ]
    results, report = {}, {"noise": [], "ablations": []}
    bar = progress_bar(args, "PnP runs")(settings)
    with jax.enable_x64(True):
        cam64 = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), camera)
        for study, name, kw in bar:
            kw = {"drop_prob": args.drop, **kw}
            if "pnp_camera" in kw:
                kw["pnp_camera"] = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), kw["pnp_camera"])
            # the same draws for every setting: differences are the setting's, not luck's
            res = lo.localise_flight(run, cam64, flight, corners, key, **kw)
            row = {"setting": name, "sigma_px": kw["sigma_px"], "drop_prob": kw["drop_prob"],
                   "pnp": lo.summarise(res.estimate, flight), "fused": lo.fused_summary(res, flight)}
            if name in ("as configured", LENS):
                row["breakdown"] = lo.breakdown(res.estimate, flight, corners, res.visible)
            report["noise" if study == "noise" else "ablations"].append(row)
            results[(study, name)] = res
        if args.association == "predicted":
            row, res = association_study(args, run, cam64, flight, corners, key)
            report["ablations"].append(row)
            results[("ablation", row["setting"])] = res
        if args.corners_checkpoint is not None:
            report["detector"], results[("detector", "detector")] = detector_study(
                args, detector, run, cam64, camera, flight, corners)
    main = results[("ablation", "as configured")]
    report["breakdown"] = report["ablations"][0].pop("breakdown")
    report["flight"] = {"frames": len(flight.time_s), "seconds": float(flight.time_s[-1]),
                        "frames_with_a_corner_in_view": int(corners.visible.any((1, 2)).sum()),
                        "frames_with_4_or_more_corners_in_view": int((corners.visible.sum((1, 2)) >= 4).sum()),
                        "mean_gates_in_view": float(corners.visible.any(-1).sum(-1).mean())}
    return report, (flight, corners, main, results)


ASSOCIATION = "association without the truth (predicted from the last pose)"


def associate(args, cam64, flight, detections):
    """``gatejax.mapping.association.associate_flight`` of per-frame detections from the flight's
    start pose (the last pose forgotten after 1 s), thresholds scaled to ``--image-size``."""
    import jax.numpy as jnp

    from gatejax.geometry import fisheye, pnp
    from gatejax.mapping import association as A

    start = pnp.camera_pose_of_drone(fisheye.Pose(jnp.asarray(flight.position_m[0], jnp.float64),
                                                  *(jnp.asarray(v, jnp.float64) for v in flight.ypr_rad[0])))
    return A.associate_flight(cam64, flight.gates_true, detections, start, A.AssociationConfig().scaled(args.size[0]),
                              max_age=max(1, round(args.rate)), progress=progress_bar(args, "association"))


def association_counts(found, reference) -> dict:
    """How the association went against ``reference`` assignments (the truth's)."""
    from gatejax.mapping import association as A

    c = A.compare(found.assignments, reference)
    c["frames_by_source"] = {name: int((found.source == i).sum()) for i, name in enumerate(A.SOURCES)}
    c["frames_ambiguous"] = int(found.ambiguous.sum())
    return c


def association_study(args, run, cam64, flight, corners, key):
    """The configured corners (noise, drops: the same draws as the ablations) as shuffled
    per-frame detections, associated without the truth, then PnP and the filter."""
    import jax.numpy as jnp

    from gatejax.detectors.corners.decode import Gates
    from gatejax.mapping import localise as lo
    from gatejax.mapping.corner_flight import localise_detections

    px, vis = lo.corrupt(key, jnp.asarray(corners.corners_px, jnp.float64), jnp.asarray(corners.visible),
                         args.sigma, args.drop)
    px, vis = np.asarray(px), np.asarray(vis)
    rng = np.random.default_rng(args.seed)
    detections, truth = [], []
    for t in range(len(px)):
        seen = rng.permutation(np.flatnonzero(vis[t].sum(-1) >= 2))
        detections.append(Gates(px[t][seen], vis[t][seen], np.ones(len(seen))))
        truth.append(seen)
    t0 = time.perf_counter()
    found = associate(args, cam64, flight, detections)
    seconds = time.perf_counter() - t0
    res = localise_detections(run, cam64, flight, found, sigma_px=max(args.sigma, 1e-3))
    row = {"setting": ASSOCIATION, "sigma_px": args.sigma, "drop_prob": args.drop,
           "association": {**association_counts(found, truth), "ms_per_frame": 1e3 * seconds / len(px)},
           "pnp": lo.summarise(res.estimate, flight), "fused": lo.fused_summary(res, flight)}
    return row, res


def load_detector(args):
    """``(variables, config, step)`` of ``--model``; UsageError for another input size."""
    from gatejax.detectors.corners import checkpoint as cck

    from gatejax import detectors

    path = detectors.resolve(args.corners_checkpoint)
    family = detectors.family_of(path)
    if family not in ("corners", "corners-centres"):
        name = "GateNet" if family == "gatenet" else family
        raise cli.UsageError(f"{args.corners_checkpoint} is a {name} model, which experiments.localise cannot serve "
                             "(PnP needs a gate's corners): pass a corner model (corners-unet-synth10k, "
                             f"corners-centres-synth10k); {name} maps gates with experiments.track")
    variables, config, step, _ = cck.load(path)
    if tuple(config.image_size) != tuple(args.size):
        raise cli.UsageError(f"--model {args.corners_checkpoint} takes {config.image_size[0]}x"
                             f"{config.image_size[1]} images, not --image-size {args.size[0]}x{args.size[1]}")
    return variables, config, step


def detector_study(args, detector, run, cam64, camera, flight, corners):
    """The flight localised from the corner detector's corners (module docstring)."""
    from gatejax.detectors.corners import driver
    from gatejax.mapping import corner_flight as cfl
    from gatejax.mapping import localise as lo

    variables, config, step = detector
    frames = cfl.render_flight(flight, camera, progress=progress_bar(args, "render"))
    t0 = time.perf_counter()
    outputs = driver.predict(variables, config.arch, frames)
    gates = driver.detect(outputs, config)
    seconds = time.perf_counter() - t0
    found = cfl.associate(gates, corners.corners_px, corners.visible)
    err = found.errors_px
    rms = float(np.sqrt(np.mean(err**2) / 2)) if err.size else 1.0  # per coordinate
    association = {"kind": "oracle"}
    if args.association == "predicted":  # the oracle's association is the truth it is scored against
        ours = associate(args, cam64, flight, gates)
        association = {"kind": "predicted", **association_counts(ours, found.assignments)}
        res = cfl.localise_detections(run, cam64, flight, ours, sigma_px=rms)
    else:
        res = cfl.localise_detections(run, cam64, flight, found, sigma_px=rms)
    row = {"checkpoint": str(args.corners_checkpoint), "step": step, "frames": len(frames), "association": association,
           "batch_detect_ms_per_frame": 1e3 * seconds / len(frames),
           "detections": found.detections, "associated": found.associated, "unassociated": found.unassociated,
           "true_corners_visible": int(corners.visible.sum()), "corners_used": int(found.visible.sum()),
           "corner_error_px": ({"mean": float(err.mean()), "median": float(np.median(err)),
                                "p90": float(np.percentile(err, 90)), "rms_per_coordinate": rms}
                               if err.size else {}),
           "pnp": lo.summarise(res.estimate, flight), "fused": lo.fused_summary(res, flight)}
    return row, res


def print_association(name: str, c: dict) -> None:
    f = c["frames_by_source"]
    print(f"{name}: {c['correct']} detections right, {c['wrong_gate']} in a wrong gate's slot, "
          f"{c['false_accepted']} false ones accepted ({100 * c['wrong_rate']:.1f} % wrong), {c['missed']} missed "
          f"(recall {c['recall']:.2f}), {c['rejected']} rejected that the truth rejects too; frames: "
          f"{f['predicted']} predicted, {f['search']} by search, {f['none']} none ({c['frames_ambiguous']} ambiguous), "
          f"{c['frames_wrong']} with a wrong association")


def _fmt(stats: dict, key: str = "mean_m") -> str:
    return f"{stats[key]:.3f}" if stats.get("frames") else "-"


def print_report(report, args) -> None:
    f = report["flight"]
    print(f"flight: {f['frames']} frames ({f['seconds']:.1f} s), {f['frames_with_4_or_more_corners_in_view']} with >= 4 "
          f"corners in view, {f['mean_gates_in_view']:.2f} gates in view on average")
    print("\nnoise study (position error, m; PnP per frame and fused):")
    print("| sigma (px) | PnP frames | PnP mean, >= 2 gates | PnP mean, all | PnP p95, all | fused mean, >= 2 gates | fused mean, every frame | yaw (deg), >= 2 gates |")
    print("|---|---|---|---|---|---|---|---|")
    for r in report["noise"]:
        p, fz = r["pnp"], r["fused"]
        print(f"| {r['sigma_px']:g} | {p['pose_found']}/{p['frames']} | {_fmt(p['two_or_more_gates'])} | {_fmt(p['all'])} | "
              f"{_fmt(p['all'], 'p95_m')} | {_fmt(fz['two_or_more_gates'])} | {_fmt(fz['all_frames'])} | "
              f"{_fmt(p['two_or_more_gates'], 'mean_yaw_deg')} |")
    print(f"\nwhere the error comes from (sigma {args.sigma:g} px, drop {args.drop:g}):")
    print("| setting | PnP frames | PnP mean, >= 2 gates | PnP mean, all | PnP max | fused mean, every frame |")
    print("|---|---|---|---|---|---|")
    for r in report["ablations"]:
        p, fz = r["pnp"], r["fused"]
        print(f"| {r['setting']} | {p['pose_found']}/{p['frames']} | {_fmt(p['two_or_more_gates'])} | {_fmt(p['all'])} | "
              f"{_fmt(p['all'], 'max_m')} | {_fmt(fz['all_frames'])} |")
    for r in report["ablations"]:
        if "association" in r:
            print_association(r["setting"], r["association"])
    if "detector" in report:
        d = report["detector"]
        e = d["corner_error_px"]
        print(f"\ncorner detector {d['checkpoint']} (step {d['step']}), oracle association: {d['detections']} gates "
              f"detected in {d['frames']} frames, {d['associated']} associated by the truth ({d['unassociated']} dropped); "
              f"{d['corners_used']} corners used of {d['true_corners_visible']} visible; corner error "
              + (f"mean {e['mean']:.2f} / median {e['median']:.2f} / p90 {e['p90']:.2f} px" if e else "-"))
        if d["association"]["kind"] == "predicted":
            print_association("detector, " + ASSOCIATION, d["association"])
        p, fz = d["pnp"], d["fused"]
        print(f"| detector ({d['association']['kind']} association) | PnP frames {p['pose_found']}/{p['frames']} | PnP mean, >= 2 gates {_fmt(p['two_or_more_gates'])} "
              f"| PnP mean, all {_fmt(p['all'])} | fused mean, >= 2 gates {_fmt(fz['two_or_more_gates'])} "
              f"| fused mean, every frame {_fmt(fz['all_frames'])} |")
    b = report["breakdown"]
    for title, table in (("gates used", b["by_gates_used"]), ("nearest gate", b["by_nearest_gate_distance"]),
                         ("largest corner angle", b["by_largest_corner_angle"])):
        print(f"\nby {title} (sigma {args.sigma:g}): " + "; ".join(
            f"{k}: {v['frames']} frames, mean {v['mean_m']:.3f} / median {v['median_m']:.3f} m"
            for k, v in table.items() if v.get("frames")))
    lens = next(r for r in report["ablations"] if r["setting"] == LENS)["breakdown"]["by_largest_corner_angle"]
    print("by largest corner angle, lens taken for a pinhole: " + "; ".join(
        f"{k}: mean {v['mean_m']:.3f} m" for k, v in lens.items() if v.get("frames")))
    c = b["covariance_check"]
    if c.get("frames"):
        print(f"covariance: median squared Mahalanobis {c['median_squared_mahalanobis']:.2f} (chi2_3: "
              f"{c['expected_median']:.2f}), {100 * c['fraction_below_chi2_95']:.1f}% below the 95% bound, "
              f"predicted std {c['mean_predicted_std_m']:.3f} m")


def plots(args, report, flight, corners, main, results) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gatejax.geometry import pnp
    from gatejax.mapping import localise as lo

    est, fused = main.estimate, main.fused
    ok = est.status == pnp.Status.OK
    gates = est.gates_used
    written = []

    # trajectory comparison (top view and height), like the thesis's Fig. 1.1b
    fig, ax = plt.subplots(1, 2, figsize=(13, 6), gridspec_kw={"width_ratios": [1.1, 1]})
    ax[0].plot(flight.position_m[:, 0], flight.position_m[:, 1], color="k", lw=1.0, label="true flight")
    sc = ax[0].scatter(est.position_m[ok, 0], est.position_m[ok, 1], c=gates[ok], s=4, cmap="viridis",
                       vmin=1, vmax=4, label="PnP per frame")
    ax[0].plot(fused.position_m[:, 0], fused.position_m[:, 1], color="C3", lw=1.0, label="fused")
    for k, g in enumerate(flight.gates_true[0]):
        along = np.array([-math.sin(g[3]), math.cos(g[3])])
        ends = np.stack([g[:2] - 0.75 * along, g[:2] + 0.75 * along])
        ax[0].plot(ends[:, 0], ends[:, 1], color="C1", lw=4, label="gates" if k == 0 else None)
        ax[0].annotate(str(k), g[:2] + 0.3)
    fig.colorbar(sc, ax=ax[0], label="gates used")
    ax[0].set_aspect("equal")
    ax[0].set_xlabel("x (m)")
    ax[0].set_ylabel("y (m)")
    ax[0].legend(fontsize=8, loc="center")
    ax[0].set_title(f"top view, sigma {args.sigma:g} px, {args.size[0]}x{args.size[1]}")
    t = flight.time_s
    ax[1].plot(t, flight.position_m[:, 2], "k", lw=1.0, label="true")
    ax[1].plot(t[ok], est.position_m[ok, 2], ".", ms=2, color="C0", label="PnP")
    ax[1].plot(t, fused.position_m[:, 2], color="C3", lw=1.0, label="fused")
    ax[1].set_ylim(0, 4)
    ax[1].set_xlabel("time (s)")
    ax[1].set_ylabel("z (m)")
    ax[1].legend(fontsize=8)
    ax[1].set_title("height")
    fig.tight_layout()
    fig.savefig(args.out / "trajectory.png", dpi=120)
    plt.close(fig)
    written.append("trajectory.png")

    # error over time
    pos, _ = lo.frame_errors(est.position_m, est.ypr_rad[:, 0], flight)
    fpos, _ = lo.frame_errors(fused.position_m, fused.yaw_rad, flight)
    fig, ax = plt.subplots(figsize=(11, 4))
    ax.semilogy(t[ok], np.maximum(pos[ok], 1e-4), ".", ms=2, color="C0", label="PnP per frame")
    ax.semilogy(t, np.maximum(fpos, 1e-4), color="C3", lw=1.0, label="fused")
    ax.axhline(0.25, color="k", ls="--", lw=0.8, label="0.25 m")
    ax2 = ax.twinx()
    ax2.step(t, gates, color="0.6", lw=0.8, where="mid")
    ax2.set_ylabel("gates used (grey)")
    ax2.set_ylim(0, 8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error (m)")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"position error, sigma {args.sigma:g} px, drop {args.drop:g}")
    fig.tight_layout()
    fig.savefig(args.out / "errors.png", dpi=120)
    plt.close(fig)
    written.append("errors.png")

    # where the error comes from
    fig, ax = plt.subplots(1, 4, figsize=(16, 3.8))
    sig = [r["sigma_px"] for r in report["noise"]]
    for key, label, style in ((("pnp", "two_or_more_gates"), "PnP, >= 2 gates", "o-"),
                              (("pnp", "all"), "PnP, all", "s--"),
                              (("fused", "all_frames"), "fused, every frame", "^-")):
        ax[0].plot(sig, [r[key[0]][key[1]].get("mean_m", np.nan) for r in report["noise"]], style, label=label)
    ax[0].axhline(0.25, color="k", ls="--", lw=0.8)
    ax[0].set_xlabel("corner noise sigma (px)")
    ax[0].set_ylabel("mean position error (m)")
    ax[0].legend(fontsize=7)
    b = report["breakdown"]
    lens = next(r for r in report["ablations"] if r["setting"] == LENS)["breakdown"]
    for a, (title, key) in zip(ax[1:], (("gates used", "by_gates_used"), ("nearest gate", "by_nearest_gate_distance"),
                                         ("largest corner angle", "by_largest_corner_angle"))):
        names = [k for k, v in b[key].items() if v.get("frames")]
        x = np.arange(len(names))
        a.bar(x - 0.2, [b[key][k]["mean_m"] for k in names], 0.4, label="fisheye model")
        if key == "by_largest_corner_angle":
            a.bar(x + 0.2, [lens[key][k].get("mean_m", np.nan) for k in names], 0.4, label="taken for a pinhole")
            a.set_yscale("log")
            a.legend(fontsize=7)
        a.set_xticks(x, names, fontsize=7, rotation=20)
        a.set_title(f"by {title}")
    ax[1].set_ylabel(f"mean error at {args.sigma:g} px (m)")
    fig.tight_layout()
    fig.savefig(args.out / "sources.png", dpi=120)
    plt.close(fig)
    written.append("sources.png")
    return written


@cli.guard
def main(argv=None) -> int:
    args = parse_args(argv)
    print(f"experiments.localise: {args.size[0]}x{args.size[1]}, laps={args.laps}, speed={args.speed} m/s, "
          f"rate={args.rate} Hz, sigma={args.sigma:g} px, drop={args.drop:g}, noise levels "
          f"{','.join(f'{s:g}' for s in args.noise_levels)}, seed={args.seed}, out={args.out}", flush=True)
    t0 = time.time()
    report, (flight, corners, main_run, results) = run_studies(args)
    report = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}, **report,
              "seconds_wall": time.time() - t0}
    args.out.mkdir(parents=True, exist_ok=True)
    print_report(report, args)
    written = plots(args, report, flight, corners, main_run, results)
    (args.out / "results.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {', '.join(str(args.out / w) for w in ['results.json', *written])} ({report['seconds_wall']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
