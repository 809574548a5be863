"""Simulated flight through a 4-gate track: detections -> decode -> back-project -> associate -> EKF.

The track (``experiments._track.default_track``): 4 gates about 4.5 m apart at heights
1.4-2.1 m, flown in a loop at 2 m/s with camera frames at 50 Hz. The filters are seeded
from a coarse map (the true gates plus ``--map-noise`` Gaussian error).

Detections come either from a trained GateNet checkpoint (``--checkpoint``: every frame is
rendered with ``gatejax.data.synthetic.ViewRenderer``, ~25 ms a frame) or, with
``--oracle-noise SIGMA``, from the ground truth plus noise (``SIGMA`` times a Table-I-like
error: 1 px centre, 2 % distance, 0.03 rad yaw; 5 % misses; gates seen more than 75 deg
edge-on are not detected), encoded into the network's output grid so both go through
``gatejax.encoding.decode`` and the same filter.

Outputs (in ``--out``): ``results.json`` (config, per-pass errors of the next gate,
summary), ``map_error.png`` (per-gate error over time), ``fig10.png`` (one gate's
coordinates: raw detections as dots, the EKF mean with its 2-sigma band, the true value,
the moments it is passed; like the paper's Fig. 10), ``top_view.png`` (map vs true gates,
like Fig. 7) and, with ``--table2``, ``table2.md`` / ``table2.json``.

Table II study (``--table2``): a 2-lap flight per trial. At the lap boundary (the moment
the drone passes gate 0 after lap 1) one gate, drawn from gates 1-3, is moved by 0.5-2 m
in a random horizontal direction and rotated by 0-60 deg (random sign); the drone flies
lap 2 through the moved gate (the planner is assumed to know where it is). Success: at
the moment the drone is ``--check-before-m`` (1 m) before the moved gate, the estimate is
within ``--tol-m`` (0.25 m) and ``--tol-deg`` (10 deg, modulo 180) of it. ``--trials``
(8) trials per cell; all trials run as one batched EKF (``vmap`` over flights). A moved
gate 1 leaves the least time (1-3 s between the move and the check), gates 2 and 3 most.

Examples::

    python -m experiments.track --oracle-noise 1.0
    python -m experiments.track --oracle-noise 1.0 --table2
    python -m experiments.track --checkpoint checkpoints/gatenet --laps 2
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

POSITION_CHANGES_M = (0.5, 1.0, 1.5, 2.0)
ORIENTATION_CHANGES_DEG = (0, 15, 30, 45, 60)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.track",
        description="Gate mapping (per-gate EKF) on a simulated flight through a 4-gate track.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", type=Path, default=None,
                     help="trained GateNet checkpoint (frames are rendered and run through it)")
    src.add_argument("--oracle-noise", type=float, default=None, metavar="SIGMA",
                     help="use ground truth plus SIGMA x (1 px, 2%% distance, 0.03 rad) noise "
                          "instead of a network (no rendering)")
    p.add_argument("--model", choices=("world", "camera"), default="world",
                   help="EKF measurement model: back-projected world pose (linear) or raw "
                        "network output [cx, cy, d, yaw] (h = world->pixels, H = jacfwd(h))")
    p.add_argument("--laps", type=int, default=3)
    p.add_argument("--speed", type=float, default=2.0, help="m/s (at most 2, as in the paper)")
    p.add_argument("--rate", type=float, default=50.0, help="camera frames per second")
    p.add_argument("--map-noise", type=float, default=0.4,
                   help="std (m) of the coarse map's position error; yaw error std is 0.15 rad")
    p.add_argument("--threshold", type=float, default=None,
                   help="decode confidence threshold (default: the checkpoint's, 0.5 for the oracle)")
    p.add_argument("--gate", type=int, default=1, help="gate shown in fig10.png")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results/track"))
    p.add_argument("--table2", action="store_true", help="run the moved-gate study (Table II)")
    p.add_argument("--trials", type=int, default=8, help="Table II trials per cell")
    p.add_argument("--tol-m", type=float, default=0.25)
    p.add_argument("--tol-deg", type=float, default=10.0)
    p.add_argument("--check-before-m", type=float, default=1.0,
                   help="Table II: judge the estimate when the drone is this far before the gate")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.checkpoint is None and args.oracle_noise is None:
        p.error("no detector: pass --checkpoint PATH (a trained GateNet) or --oracle-noise SIGMA")
    if args.oracle_noise is not None and not (0 <= args.oracle_noise <= 20):
        p.error(f"--oracle-noise must be in [0, 20], got {args.oracle_noise}")
    if args.checkpoint is not None and not args.checkpoint.exists():
        p.error(f"checkpoint {args.checkpoint} does not exist")
    if args.laps < 1 or args.laps > 50:
        p.error(f"--laps must be in [1, 50], got {args.laps}")
    if not 0 < args.speed <= 2.0:
        p.error(f"--speed must be in (0, 2] m/s, got {args.speed}")
    if not 5 <= args.rate <= 200:
        p.error(f"--rate must be in [5, 200] Hz, got {args.rate}")
    if args.map_noise < 0 or args.map_noise > 2:
        p.error(f"--map-noise must be in [0, 2] m, got {args.map_noise}")
    if args.threshold is not None and not 0 <= args.threshold < 1:
        p.error(f"--threshold must be in [0, 1), got {args.threshold}")
    if not 0 <= args.gate < 4:
        p.error(f"--gate must be 0-3, got {args.gate}")
    if args.trials < 1:
        p.error(f"--trials must be >= 1, got {args.trials}")
    if args.tol_m <= 0 or args.tol_deg <= 0 or args.check_before_m < 0:
        p.error("--tol-m and --tol-deg must be > 0, --check-before-m >= 0")
    return args


# ------------------------------------------------------------------------ detectors


class Detector:
    """Frames -> ``ekf.FrameDetections`` for a batch of flights padded to one length."""

    def __init__(self, args):
        from gatejax import fisheye

        self.args = args
        self.progress = not args.no_progress
        if args.checkpoint is not None:
            self.variables, self.config = load_network(args.checkpoint)
            self.grid = tuple(self.config.grid)
            self.camera = fisheye.authors_camera(tuple(self.config.image_size))
            self.threshold = (args.threshold if args.threshold is not None
                              else float(getattr(self.config, "threshold", 0.5)))
        else:
            self.grid = (3, 4)
            self.camera = fisheye.authors_camera((160, 120))
            self.threshold = 0.5 if args.threshold is None else args.threshold
            from experiments import _track

            self.oracle = _track.make_oracle(self.camera, self.grid, args.oracle_noise)
        from experiments import _track

        self.decode = _track.make_decoder(self.threshold, self.camera)

    def __call__(self, key, gates_true, poses):
        """``gates_true (T, G, 4)``, ``poses`` (T leading) -> FrameDetections (T leading)."""
        if self.args.checkpoint is None:
            pred = self.oracle(key, gates_true, poses)
        else:
            pred = self._network(gates_true, poses, int(key[-1]))
        return self.decode(pred, poses)

    def _network(self, gates_true, poses, seed):
        import jax
        import jax.numpy as jnp
        from tqdm import tqdm

        from gatejax import model
        from gatejax.data.synthetic import ViewRenderer

        renderer = ViewRenderer(self.camera)
        apply = jax.jit(lambda v, x: model.apply_eval(v, x.astype(jnp.float32) / 255.0, self.grid))
        pos = np.asarray(poses.position_m)
        ypr = np.stack([np.asarray(poses.yaw_rad), np.asarray(poses.pitch_rad),
                        np.asarray(poses.roll_rad)], -1)
        preds, batch = [], []
        for t in tqdm(range(len(pos)), desc="render+GateNet", disable=not self.progress,
                      leave=False):
            gates = [(g[:3], g[3]) for g in np.asarray(gates_true[t])]
            batch.append(renderer.render(pos[t], ypr[t], gates, seed=seed, frame=t))
            if len(batch) == 128 or t == len(pos) - 1:
                preds.append(np.asarray(apply(self.variables, jnp.asarray(np.stack(batch)))))
                batch = []
        return jnp.asarray(np.concatenate(preds))


def load_network(path: Path):
    """``(variables, config)`` of a training checkpoint, via the training code's restore."""
    try:
        from experiments import _trainloop
    except ImportError:
        sys.exit("error: checkpoint restore (experiments._trainloop.restore_for_inference) is "
                 "not in this checkout yet; use --oracle-noise SIGMA")
    try:
        variables, config, _ = _trainloop.restore_for_inference(path)
    except Exception as e:  # noqa: BLE001 -- orbax raises many types
        sys.exit(f"error: checkpoint {path} could not be restored: {type(e).__name__}: {e}")
    return variables, config


# ------------------------------------------------------------------------ simulation


def pad_flights(flights):
    """Stack flights of different lengths: repeat the last frame; ``valid (F, T)``."""
    t_max = max(len(f.time_s) for f in flights)

    def pad(a):
        extra = t_max - len(a)
        return np.concatenate([a, np.repeat(a[-1:], extra, axis=0)]) if extra else a

    pos = np.stack([pad(f.position_m) for f in flights])
    ypr = np.stack([pad(f.ypr_rad) for f in flights])
    gates = np.stack([pad(f.gates_true) for f in flights])
    valid = np.stack([np.arange(t_max) < len(f.time_s) for f in flights])
    return pos, ypr, gates, valid


def run_flights(flights, coarse_maps, detector: Detector, args, seed: int, progress=None):
    """Detect and filter F flights in one batched EKF run.

    Returns the EKF's ``StepOutput`` as numpy with leading ``(F, T)`` axes (flights padded
    to the longest; padded frames have no detections) and the true gates ``(F, T, G, 4)``.
    """
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from gatejax import ekf, fisheye

    pos, ypr, gates, valid = pad_flights(flights)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(flights))
    frames = []
    for i in tqdm(range(len(flights)), desc=progress or "detect", leave=False,
                  disable=args.no_progress or (progress is None and len(flights) == 1)):
        poses = fisheye.Pose(*(jnp.asarray(a, jnp.float32) for a in
                               (pos[i], ypr[i, :, 0], ypr[i, :, 1], ypr[i, :, 2])))
        fr = detector(keys[i], gates[i], poses)
        frames.append(fr._replace(mask=fr.mask & jnp.asarray(valid[i])[:, None]))
    frames = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *frames)
    config = ekf.default_config(args.rate)
    init = ekf.initial_map(jnp.asarray(np.stack(coarse_maps), jnp.float32), args.map_noise_std,
                           args.map_yaw_std)
    run = jax.jit(jax.vmap(ekf.run_map, in_axes=(0, 0, None, None, None)), static_argnums=4)
    out = jax.tree_util.tree_map(np.asarray, run(init, frames, detector.camera, config,
                                                 args.model))
    return out, gates


def coarse_map(rng, gates, position_std, yaw_std):
    err = rng.normal(size=gates.shape) * np.array([position_std] * 3 + [yaw_std])
    err[:, 2] *= 0.5  # heights are easier to measure by hand
    return gates + err


# ----------------------------------------------------------------------- main flight


def next_gate_errors(flight, mean, gates_true):
    """At each pass of a gate, the error of the next gate (the paper: < 0.25 m)."""
    from experiments import _track

    pos, yaw = _track.map_errors(mean, gates_true)
    rows = []
    num = gates_true.shape[1]
    for p in range(len(flight.pass_frame) - 1):
        t, k = int(flight.pass_frame[p]), int(flight.pass_gate[p])
        nxt = (k + 1) % num
        rows.append({"lap": int(flight.pass_lap[p]), "passed_gate": k, "next_gate": nxt,
                     "time_s": float(flight.time_s[t]), "position_error_m": float(pos[t, nxt]),
                     "yaw_error_deg": float(np.degrees(yaw[t, nxt]))})
    return rows


def main_flight(args, detector):
    from experiments import _track

    rng = np.random.default_rng(args.seed)
    gates = _track.default_track()
    flight = _track.fly(gates, args.laps, args.speed, args.rate)
    cmap = coarse_map(rng, gates, args.map_noise_std, args.map_yaw_std)
    t0 = time.time()
    out, gates_true = run_flights([flight], [cmap], detector, args, args.seed)
    elapsed = time.time() - t0
    mean = out.posterior.mean[0]
    cov = out.posterior.cov[0]
    pos, yaw = _track.map_errors(mean, gates_true[0])
    rows = next_gate_errors(flight, mean, gates_true[0])
    errs = np.array([r["position_error_m"] for r in rows])
    by_lap = {}
    for r in rows:
        by_lap.setdefault(r["lap"], []).append(r["position_error_m"])
    summary = {
        "frames": len(flight.time_s),
        "seconds_simulated": float(flight.time_s[-1]),
        "seconds_wall_detect_and_filter": elapsed,
        "detections": int(out.det_valid[0].sum()),
        "fused": int(out.association.gate_mask[0].sum()),
        "unmatched": int(out.association.n_unmatched[0].sum()),
        "next_gate_error_at_pass_m": {"mean": float(errs.mean()), "max": float(errs.max()),
                                      "fraction_below_0.25m": float(np.mean(errs < 0.25))},
        "next_gate_error_at_pass_max_by_lap_m": {str(k): float(max(v)) for k, v in by_lap.items()},
        "final_map_error_m": [float(v) for v in pos[-1]],
        "final_yaw_error_deg": [float(np.degrees(v)) for v in yaw[-1]],
        "coarse_map_error_m": [float(v) for v in np.linalg.norm(cmap[:, :3] - gates[:, :3], axis=1)],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    plots(args, flight, gates, cmap, mean, cov, out, pos, yaw)
    return {"summary": summary, "next_gate_at_pass": rows,
            "map_error_every_10_frames": {
                "time_s": flight.time_s[::10].round(3).tolist(),
                "position_error_m": pos[::10].round(4).tolist(),
                "yaw_error_deg": np.degrees(yaw[::10]).round(3).tolist()}}


def plots(args, flight, gates, cmap, mean, cov, out, pos, yaw):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments import _track

    t = flight.time_s
    T = len(t)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    # per-gate map error over time
    fig, ax = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for g in range(gates.shape[0]):
        ax[0].plot(t, pos[:, g], color=colors[g], label=f"gate {g}")
        ax[1].plot(t, np.degrees(yaw[:, g]), color=colors[g])
        for p in np.flatnonzero(flight.pass_gate == g):
            ax[0].axvline(t[flight.pass_frame[p]], color=colors[g], lw=0.6, ls=":")
    ax[0].axhline(0.25, color="k", lw=0.8, ls="--", label="0.25 m")
    ax[0].set_yscale("log")
    ax[0].set_ylabel("position error (m)")
    ax[1].set_ylabel("yaw error (deg)")
    ax[1].set_xlabel("time (s); dotted: gate passed")
    ax[0].legend(ncol=5, fontsize=8)
    ax[0].set_title(f"map error per gate ({args.model} model, {source_name(args)})")
    fig.tight_layout()
    fig.savefig(args.out / "map_error.png", dpi=120)
    plt.close(fig)

    # Fig. 10: one gate's coordinates
    g = args.gate
    assoc = out.association.gate_of_det[0][:T]  # (T, K)
    det_world = out.det_world[0][:T]
    tt, kk = np.nonzero(assoc == g)
    fig, ax = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    labels = ["x (m)", "y (m)", "z (m)", "yaw (deg)"]
    true_g = flight.gates_true[:, g]
    for j in range(4):
        m = mean[:T, g, j]
        s = 2 * np.sqrt(cov[:T, g, j, j])
        raw = det_world[tt, kk, j]
        truth = true_g[:, j]
        if j == 3:  # modulo pi, shown near the truth
            m = truth + _track.wrap_half_pi(m - truth)
            raw = truth[tt] + _track.wrap_half_pi(raw - truth[tt])
            m, s, raw, truth = np.degrees(m), np.degrees(s), np.degrees(raw), np.degrees(truth)
        ax[j].plot(t[tt], raw, ".", ms=2, color="0.55", label="detections (back-projected)")
        ax[j].plot(t, m, color="C3", lw=1.2, label="EKF estimate")
        ax[j].fill_between(t, m - s, m + s, color="C3", alpha=0.25, label="2 sigma")
        ax[j].plot(t, truth, "k--", lw=0.8, label="true")
        for p in np.flatnonzero(flight.pass_gate == g):
            ax[j].axvline(t[flight.pass_frame[p]], color="C2", lw=1.0)
        ax[j].set_ylabel(labels[j])
        lo, hi = np.min(truth), np.max(truth)
        pad = 0.6 if j < 3 else 20.0
        ax[j].set_ylim(lo - pad, hi + pad)
    ax[0].legend(ncol=4, fontsize=7, loc="upper right")
    ax[0].set_title(f"gate {g}: detections, EKF estimate +- 2 sigma; green: gate passed")
    ax[3].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(args.out / "fig10.png", dpi=120)
    plt.close(fig)

    # Fig. 7: top view
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(flight.position_m[:, 0], flight.position_m[:, 1], color="0.7", lw=0.8, label="flight")
    ok = out.association.gate_of_det[0][:T] >= 0
    ax.plot(det_world[..., 0][ok], det_world[..., 1][ok], ".", ms=1, color="C0", alpha=0.3,
            label="fused detections")
    half = 0.75  # half the inner opening
    for k in range(gates.shape[0]):
        for pose, style, lab in ((gates[k], "k-", "true gate"), (mean[-1, k], "r-", "EKF map")):
            c, yw = pose[:3], pose[3]
            along = np.array([-math.sin(yw), math.cos(yw)])
            ends = np.stack([c[:2] - half * along, c[:2] + half * along])
            ax.plot(ends[:, 0], ends[:, 1], style, lw=3 if style == "k-" else 1.5,
                    label=lab if k == 0 else None)
        ax.plot(*cmap[k, :2], "x", color="C1", label="coarse map" if k == 0 else None)
        ax.annotate(f"{k}", gates[k, :2] + 0.3)
        w, v = np.linalg.eigh(cov[-1, k, :2, :2])
        ang = np.linspace(0, 2 * np.pi, 60)
        ell = (v @ (2 * np.sqrt(w)[:, None] * np.stack([np.cos(ang), np.sin(ang)]))).T + mean[-1, k, :2]
        ax.plot(ell[:, 0], ell[:, 1], "r", lw=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("top view: final map (red, 2-sigma ellipse) vs true gates (black)")
    ax.legend(fontsize=8, loc="center")
    fig.tight_layout()
    fig.savefig(args.out / "top_view.png", dpi=120)
    plt.close(fig)


def source_name(args):
    if args.checkpoint is not None:
        return f"GateNet {args.checkpoint}"
    return f"oracle sigma={args.oracle_noise:g}"


# ------------------------------------------------------------------------- Table II


def table2(args, detector):
    """All cells x trials as one batch of flights (one compiled detector + EKF run)."""
    from tqdm import tqdm

    from experiments import _track

    gates = _track.default_track()
    rng = np.random.default_rng(args.seed + 1000)
    cells = [(dp, dt) for dp in POSITION_CHANGES_M for dt in ORIENTATION_CHANGES_DEG]
    before = int(round(args.check_before_m / args.speed * args.rate))
    flights, cmaps, moved, cell_of = [], [], [], []
    for c, (dp, dtheta) in enumerate(cells):
        for _ in range(args.trials):
            k = int(rng.integers(1, gates.shape[0]))
            phi = rng.uniform(0, 2 * math.pi)
            sign = rng.choice([-1.0, 1.0])
            new = gates[k].copy()
            new[:2] += dp * np.array([math.cos(phi), math.sin(phi)])
            new[3] += sign * math.radians(dtheta)
            flights.append(_track.fly(gates, 2, args.speed, args.rate, moved=(k, new)))
            cmaps.append(coarse_map(rng, gates, args.map_noise_std, args.map_yaw_std))
            moved.append(k)
            cell_of.append(c)
    out, gates_true = run_flights(flights, cmaps, detector, args, args.seed + 1,
                                  progress="Table II flights")
    results = {f"{dp:g}m_{dt:g}deg": {"position_change_m": dp, "orientation_change_deg": dt,
                                      "trials": []} for dp, dt in cells}
    p_move = gates.shape[0]  # waypoint index of the pass of gate 0 that ends lap 0
    for i, (f, k) in enumerate(zip(flights, moved)):
        dp, dt = cells[cell_of[i]]
        p = next(j for j in range(p_move + 1, len(f.pass_gate)) if f.pass_gate[j] == k)
        t_check = int(f.pass_frame[p]) - before
        t_move = int(f.pass_frame[p_move])
        pos, yaw = _track.map_errors(out.posterior.mean[i], gates_true[i])
        fused = int(out.association.gate_mask[i, t_move:t_check, k].sum())
        ok = bool(pos[t_check, k] <= args.tol_m and np.degrees(yaw[t_check, k]) <= args.tol_deg)
        results[f"{dp:g}m_{dt:g}deg"]["trials"].append({
            "gate": k, "success": ok, "position_error_m": float(pos[t_check, k]),
            "yaw_error_deg": float(np.degrees(yaw[t_check, k])), "fused_after_move": fused,
            "seconds_move_to_check": (t_check - t_move) / args.rate})
    for r in results.values():
        r["success_rate"] = float(np.mean([t["success"] for t in r["trials"]]))
    return results


def table2_markdown(results, args) -> str:
    head = "| position change \\ orientation change | " + " | ".join(
        f"{d} deg" for d in ORIENTATION_CHANGES_DEG) + " |"
    lines = [head, "|" + "---|" * (len(ORIENTATION_CHANGES_DEG) + 1)]
    for dp in POSITION_CHANGES_M:
        cells = []
        for dt in ORIENTATION_CHANGES_DEG:
            r = results[f"{dp:g}m_{dt:g}deg"]
            n = len(r["trials"])
            cells.append(f"{100 * r['success_rate']:.0f}% ({sum(t['success'] for t in r['trials'])}/{n})")
        lines.append(f"| {dp:g} m | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"Success: within {args.tol_m:g} m and {args.tol_deg:g} deg of the moved gate "
                 f"{args.check_before_m:g} m before reaching it; {source_name(args)}, "
                 f"{args.model} model, {args.trials} trials per cell, seed {args.seed}.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = parse_args(argv)
    args.map_noise_std = max(args.map_noise, 0.05)  # prior std of the filters (m)
    args.map_yaw_std = 0.15
    print(f"experiments.track: {source_name(args)}, model={args.model}, laps={args.laps}, "
          f"speed={args.speed} m/s, rate={args.rate} Hz, map noise={args.map_noise} m, "
          f"seed={args.seed}, out={args.out}", flush=True)
    detector = Detector(args)
    report = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}}
    report.update(main_flight(args, detector))
    s = report["summary"]
    print(f"flight: {s['frames']} frames ({s['seconds_simulated']:.1f} s), {s['detections']} "
          f"detections, {s['fused']} fused, {s['unmatched']} unmatched")
    e = s["next_gate_error_at_pass_m"]
    print(f"next-gate error when the previous gate is passed: mean {e['mean']:.3f} m, max "
          f"{e['max']:.3f} m, {100 * e['fraction_below_0.25m']:.0f}% below 0.25 m; by lap (max): "
          + ", ".join(f"lap {k}: {v:.3f}" for k, v in s["next_gate_error_at_pass_max_by_lap_m"].items()))
    print("final map error (m): " + ", ".join(f"{v:.3f}" for v in s["final_map_error_m"]))
    if args.table2:
        t2 = table2(args, detector)
        report["table2"] = t2
        md = table2_markdown(t2, args)
        (args.out / "table2.md").write_text(md)
        print(md)
    (args.out / "results.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}/results.json, map_error.png, fig10.png, top_view.png"
          + (", table2.md" if args.table2 else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
