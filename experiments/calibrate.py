"""Differentiable calibration studies through the fisheye model (issue 8).

    python -m experiments.calibrate --study intrinsics  --out runs/calibrate
    python -m experiments.calibrate --study mount       --out runs/calibrate
    python -m experiments.calibrate --study sensitivity --out runs/calibrate
    python -m experiments.calibrate --study pipeline    --out runs/calibrate
    python -m experiments.calibrate --study all         --out runs/calibrate

Each study prints its table and writes ``<study>.json`` and ``<study>_*.png`` into --out.
intrinsics: fx, fy, cx, cy, k1..k4 from noisy views of a checkerboard, our Levenberg-
  Marquardt (jax.jacfwd through gatejax.fisheye) against cv2.fisheye.calibrate.
mount: intrinsics and the camera mount (Eq. 7 pitch and offset) jointly from a flight past
  gates at known world positions with known drone poses; posterior std from J^T J.
sensitivity: d(back-projected world gate position)/d(calibration) over the image and
  distance; world error of a 1% intrinsic error and a 1-degree mount-pitch error.
pipeline: a perturbed calibration fed through detections and the EKF gate map.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

if __name__ == "__main__":
    # The solves are small (<= 200 x 200); multi-threaded OpenBLAS spins its threads on
    # them and, on a shared 2-core machine, made each 152 x 152 solve 50-100x slower
    # (measured). Must be set before numpy (and jax's LAPACK, scipy's OpenBLAS) loads;
    # only when run as the script, so importing this module changes nothing.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

STUDIES = ("intrinsics", "mount", "sensitivity", "pipeline")
POSE_NOISE_M = 0.001  # mount study: mocap-like pose error, per axis
POSE_NOISE_DEG = 0.1


@dataclass(frozen=True)
class Config:
    """Every knob of the studies; printed at start and saved in each JSON."""

    seed: int = 0
    noise_px: float = 0.5            # pixel noise sigma per coordinate at image_size
    image_size: tuple = (1440, 1080)  # the authors' full-resolution calibration size
    board: tuple = (9, 6, 0.08)      # inner corners (cols, rows), square size (m)
    views: int = 24
    trials: int = 20                 # Monte-Carlo noise draws (intrinsics, mount)
    repeats: int = 5                 # timing repeats (median)
    frames: int = 200                # flight frames used for the mount study (10 Hz)
    sensitivity_size: tuple = (160, 120)  # the network's input size: detections live here
    distances_m: tuple = (2.0, 5.0, 10.0)
    checkpoint: str | None = None    # pipeline: trained GateNet (else oracle detections)
    pipeline_seeds: int = 4          # pipeline: detection-noise / coarse-map draws
    pipeline_laps: int = 2
    pipeline_draws: int = 8          # pipeline: calibrations drawn from the study-1 posterior


# ------------------------------------------------------------------------- helpers


def machine_info() -> dict:
    """CPU model, cores, load and library versions (the numbers depend on them)."""
    import cv2
    import jax

    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"cpu": model, "cores": os.cpu_count(), "usable_cores": usable,
            "load_average_1_5_15": list(os.getloadavg()), "platform": platform.platform(),
            "python": platform.python_version(), "jax": jax.__version__,
            "jax_backend": jax.default_backend(), "opencv": cv2.__version__,
            "numpy": np.__version__}


def timed(fn, repeats: int) -> tuple[object, dict]:
    """Run ``fn`` once (cold: includes jit compilation) and ``repeats`` more times.

    Returns the last result and {first_wall_s, first_cpu_s, median_wall_s, median_cpu_s}.
    CPU = process time (all threads); on a shared machine it is steadier than wall time.
    """
    import jax

    def once():
        w, c = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn())
        return out, time.perf_counter() - w, time.process_time() - c

    out, w0, c0 = once()
    walls, cpus = [], []
    for _ in range(repeats):
        out, w, c = once()
        walls.append(w)
        cpus.append(c)
    return out, {"first_wall_s": w0, "first_cpu_s": c0,
                 "median_wall_s": float(np.median(walls)),
                 "median_cpu_s": float(np.median(cpus))}


def format_table(header: list[str], rows: list[list], title: str = "") -> str:
    """Plain-text table; floats in compact %.4g."""
    def cell(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    cells = [[cell(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(header)]
    line = "  ".join(h.rjust(w) for h, w in zip(header, widths))
    out = [title] if title else []
    out += [line, "-" * len(line)]
    out += ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in cells]
    return "\n".join(out)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_json(out: Path, name: str, payload: dict) -> Path:
    path = out / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2, default=_json_default))
    return path


def _json_default(v):
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON-serialisable: {type(v)}")


def _progress(iterable, total, desc, quiet):
    if quiet:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, leave=False, file=sys.stderr)


# ---------------------------------------------------------- shared synthetic problems


def _planar_problem(cfg: Config):
    """(truth (8,), board (N, 3), noise-free pixels (V, N, 2), rng) of study 1."""
    from gatejax import calibration as cal
    from gatejax import fisheye as fe

    camera = fe.authors_camera(tuple(cfg.image_size))
    board = cal.checkerboard_points(*cfg.board)
    rng = np.random.default_rng(cfg.seed)
    _, _, clean = cal.synthetic_board_views(camera, board, cfg.views, rng)
    return np.asarray(cal.camera_to_vector(camera)), board, clean, rng


def _flight_problem(cfg: Config):
    """(truth (12,), gate points (P, 3), poses (F,), pixels (F, P, 2), mask (F, P), start
    (12,), rng) of study 2."""
    import jax
    import jax.numpy as jnp

    from gatejax import calibration as cal
    from gatejax import fisheye as fe

    size = tuple(cfg.image_size)
    truth = np.concatenate([np.asarray(cal.camera_to_vector(fe.authors_camera(size))),
                            np.asarray(cal.mount_to_vector(fe.Mount()))])
    centres, yaws, coef = cal.circle_track()
    points = cal.gate_points(centres, yaws)
    rng = np.random.default_rng(cfg.seed + 1)
    poses = jax.tree.map(jnp.asarray, cal.circle_flight(cfg.frames, rng, height_coef=coef))
    clean, mask = cal.flight_pixels(jnp.asarray(truth), jnp.asarray(points), poses, size)
    # no calibration known: generic lens, camera assumed level and at the body origin
    start = np.concatenate([np.asarray(cal.camera_to_vector(cal.initial_camera(size))),
                            [0.0, 0.0, 0.0, 0.0]])
    return truth, points, poses, np.asarray(clean), np.asarray(mask), start, rng


def _scale_covariance(cov: np.ndarray, from_size, to_size) -> np.ndarray:
    """A covariance of intrinsics (+ mount) re-expressed for images resized to to_size."""
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    d = np.ones(cov.shape[0])
    d[:4] = [sx, sy, sx, sy]
    return cov * d[:, None] * d[None, :]


def _posteriors(cfg: Config, to_size) -> dict:
    """Posterior covariances (12, 12) at ``to_size`` of one noisy study-1 calibration
    (intrinsics; the mount exact) and one noisy study-2 calibration (all 12)."""
    import jax.numpy as jnp

    from gatejax import calibration as cal

    size = tuple(cfg.image_size)
    _, board, clean, rng = _planar_problem(cfg)
    planar = cal.calibrate_planar(
        jnp.asarray(clean + cfg.noise_px * rng.normal(size=clean.shape)), jnp.asarray(board),
        size)
    cov_planar = np.zeros((12, 12))
    cov_planar[:8, :8] = np.asarray(planar.covariance)
    _, points, poses, fclean, mask, start, frng = _flight_problem(cfg)
    flight = cal.calibrate_flight(
        jnp.asarray(fclean + cfg.noise_px * frng.normal(size=fclean.shape)), jnp.asarray(mask),
        jnp.asarray(points), poses, size, jnp.asarray(start))
    return {"checkerboard": _scale_covariance(cov_planar, size, to_size),
            "flight": _scale_covariance(np.asarray(flight.covariance), size, to_size)}


# ------------------------------------------------------------------ study 1: intrinsics


CV2_DEFAULT_EPS = float(np.finfo(np.float64).eps)  # cv2.fisheye.calibrate's default criteria


def _cv2_calibrate(board, pixels, size, eps=CV2_DEFAULT_EPS):
    import cv2

    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, eps)
    rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
        [board[None].astype(np.float64)] * len(pixels),
        [p[None].astype(np.float64) for p in pixels], tuple(size), np.zeros((3, 3)),
        np.zeros(4), flags=flags, criteria=criteria)
    return rms, K, D, rvecs, tvecs


def _cv2_rms(board, pixels, K, D, rvecs, tvecs):
    """sqrt(mean |reprojection error|^2) of OpenCV's solution, by cv2.fisheye.projectPoints
    (the same definition as ours)."""
    import cv2

    sq = []
    for obs, rvec, tvec in zip(pixels, rvecs, tvecs):
        proj, _ = cv2.fisheye.projectPoints(board[:, None, :].astype(np.float64), rvec, tvec,
                                            K, D)
        sq.append(np.sum((proj[:, 0] - obs) ** 2, axis=-1))
    return float(np.sqrt(np.mean(np.concatenate(sq))))


def study_intrinsics(cfg: Config, out: Path, quiet: bool) -> dict:
    import jax
    import jax.numpy as jnp

    from gatejax import calibration as cal

    size = tuple(cfg.image_size)
    truth, board, clean, rng = _planar_problem(cfg)
    start = np.asarray(cal.camera_to_vector(cal.initial_camera(size)))

    def ours(pixels):
        return cal.calibrate_planar(jnp.asarray(pixels), jnp.asarray(board), size)

    def theirs(pixels, eps=CV2_DEFAULT_EPS):
        rms, K, D, rv, tv = _cv2_calibrate(board, pixels, size, eps)
        return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *D.ravel()]), rms, (K, D, rv, tv)

    # one noisy data set: the side-by-side table and the timings (the first call compiles)
    noisy = clean + cfg.noise_px * rng.normal(size=clean.shape)
    res, t_ours = timed(lambda: ours(noisy), cfg.repeats)
    (cv_params, cv_rms_reported, cv_sol), t_cv = timed(lambda: theirs(noisy), cfg.repeats)
    # OpenCV's default stops only at 100 iterations here; a practical tolerance:
    (cv_fast, _, cv_fast_sol), t_cv_fast = timed(lambda: theirs(noisy, 1e-10), cfg.repeats)
    cv_fast_rms = _cv2_rms(board, noisy, *cv_fast_sol)
    cv_fast_diff = float(np.max(np.abs(cv_fast - cv_params) / np.asarray(res.std)))
    # noise-free: both should return the truth
    exact_ours = ours(clean)
    exact_cv = theirs(clean)[0]
    rel = lambda v: np.abs(np.asarray(v) - truth) / np.abs(truth)
    cv_rms = _cv2_rms(board, noisy, *cv_sol)
    est, std = np.asarray(res.intrinsics), np.asarray(res.std)
    map_ours = [float(v) for v in cal.mapping_error_px(jnp.asarray(est), jnp.asarray(truth), size)]
    map_cv = [float(v) for v in cal.mapping_error_px(jnp.asarray(cv_params), jnp.asarray(truth),
                                                     size)]

    # Monte-Carlo: new noise on the same views; estimator spread vs posterior std
    obs_all = clean + cfg.noise_px * rng.normal(size=(cfg.trials,) + clean.shape)
    mc_ours, mc_cv, mc_std, mc_map = [], [], [], []
    loop_wall = loop_cv_wall = 0.0
    for obs in _progress(obs_all, cfg.trials, "intrinsics trials", quiet):
        w = time.perf_counter()
        r = jax.block_until_ready(ours(obs))
        loop_wall += time.perf_counter() - w
        mc_ours.append(np.asarray(r.intrinsics))
        mc_std.append(np.asarray(r.std))
        w = time.perf_counter()
        mc_cv.append(theirs(obs)[0])
        loop_cv_wall += time.perf_counter() - w
        mc_map.append([float(cal.mapping_error_px(jnp.asarray(p), jnp.asarray(truth),
                                                  size)[0]) for p in (mc_ours[-1], mc_cv[-1])])
    mc_ours, mc_cv, mc_std, mc_map = map(np.asarray, (mc_ours, mc_cv, mc_std, mc_map))
    # the same draws as one vmapped program (PureJaxRL-style sweep)
    board_j = jnp.asarray(board)
    batched = jax.jit(jax.vmap(lambda p: cal.calibrate_planar(p, board_j, size)))
    res_b, t_batch = timed(lambda: batched(jnp.asarray(obs_all)), 1)
    batch_diff = float(np.max(np.abs(np.asarray(res_b.intrinsics) - mc_ours) / mc_std))

    names = cal.INTRINSIC_NAMES
    rows = []
    for i, n in enumerate(names):
        rows.append([n, truth[i], start[i], est[i], std[i], cv_params[i],
                     (est[i] - cv_params[i]) / std[i], (est[i] - truth[i]) / std[i],
                     float(np.std(mc_ours[:, i], ddof=1)), float(np.mean(mc_std[:, i])),
                     float(np.max(np.abs(mc_ours[:, i] - mc_cv[:, i]) / mc_std[:, i]))])
    header = ["param", "truth", "start", "ours", "ours std", "OpenCV", "(ours-cv)/std",
              "(ours-truth)/std", "MC std", "MC mean post.std", "MC max|ours-cv|/std"]
    table = format_table(header, rows, title=(
        f"intrinsics: {cfg.views} views of a {cfg.board[0]}x{cfg.board[1]} board "
        f"({cfg.board[2] * 100:.0f} cm squares), {size[0]}x{size[1]}, noise "
        f"{cfg.noise_px} px; MC = {cfg.trials} noise draws"))
    summary_rows = [
        ["ours (jax LM)", float(res.rms_px), map_ours[0], map_ours[1],
         float(np.mean(mc_map[:, 0])), int(res.iterations), t_ours["first_wall_s"],
         t_ours["median_wall_s"], t_ours["median_cpu_s"], float(np.max(rel(exact_ours.intrinsics)))],
        ["cv2.fisheye.calibrate", cv_rms, map_cv[0], map_cv[1], float(np.mean(mc_map[:, 1])),
         "-", t_cv["first_wall_s"], t_cv["median_wall_s"], t_cv["median_cpu_s"],
         float(np.max(rel(exact_cv)))],
        ["cv2 (eps 1e-10)", cv_fast_rms, "-", "-", "-", "-", t_cv_fast["first_wall_s"],
         t_cv_fast["median_wall_s"], t_cv_fast["median_cpu_s"], "-"],
    ]
    summary = format_table(
        ["method", "RMS px", "map RMS px", "map max px", "MC map RMS px", "iters",
         "first wall s", "median wall s", "median CPU s", "noise-free max rel err"],
        summary_rows, title="reprojection RMS, lens-mapping error vs truth, run time")
    text = table + "\n\n" + summary + (
        f"\n(OpenCV's own returned RMS: {cv_rms_reported:.6g} px; 'map' = pixel distance "
        "between where the estimate and the truth put the same rays, over the whole image)"
        f"\ncv2 with eps 1e-10 instead of its default DBL_EPSILON: max |difference| "
        f"{cv_fast_diff:.1e} std from its default result"
        f"\nMC, {cfg.trials} calibrations: ours in a loop {loop_wall:.2f} s wall, "
        f"OpenCV in a loop {loop_cv_wall:.2f} s, ours as one jax.vmap program "
        f"{t_batch['median_wall_s']:.2f} s ({t_batch['first_wall_s']:.2f} s with jit; "
        f"max |vmap - loop| = {batch_diff:.1e} std)")

    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(13, 4.8))
    for v in range(clean.shape[0]):
        ax[0].plot(clean[v, :, 0], clean[v, :, 1], ".", ms=2)
    ax[0].set(xlim=(0, size[0]), ylim=(size[1], 0), aspect="equal",
              title=f"{cfg.views} checkerboard views (corners)", xlabel="u px", ylabel="v px")
    x = np.arange(len(names))
    ax[1].bar(x - 0.2, np.std(mc_ours, axis=0, ddof=1) / np.mean(mc_std, axis=0), 0.4,
              label="ours: MC std / posterior std")
    ax[1].bar(x + 0.2, np.std(mc_cv, axis=0, ddof=1) / np.mean(mc_std, axis=0), 0.4,
              label="OpenCV: MC std / our posterior std")
    ax[1].axhline(1, color="k", lw=0.8)
    ax[1].set(xticks=x, xticklabels=names, title=f"estimator spread over {cfg.trials} draws")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "intrinsics_views.png", dpi=110)
    plt.close(fig)

    payload = {
        "truth": dict(zip(names, truth)), "start": dict(zip(names, start)),
        "ours": dict(zip(names, est)), "ours_std": dict(zip(names, std)),
        "opencv": dict(zip(names, cv_params)),
        "ours_rms_px": float(res.rms_px), "opencv_rms_px": cv_rms,
        "opencv_reported_rms_px": float(cv_rms_reported),
        "ours_iterations": int(res.iterations), "ours_converged": bool(res.converged),
        "mapping_error_px": {"ours": map_ours, "opencv": map_cv},
        "noise_free_max_rel_error": {"ours": float(np.max(rel(exact_ours.intrinsics))),
                                     "opencv": float(np.max(rel(exact_cv)))},
        "opencv_eps_1e-10": {"params": dict(zip(names, cv_fast)), "rms_px": cv_fast_rms,
                             "max_diff_from_default_std": cv_fast_diff},
        "timing": {"ours": t_ours, "opencv": t_cv, "opencv_eps_1e-10": t_cv_fast,
                   "monte_carlo_loop_wall_s": {"ours": loop_wall, "opencv": loop_cv_wall},
                   "monte_carlo_vmap": t_batch, "vmap_vs_loop_max_diff_std": batch_diff},
        "monte_carlo": {"ours": mc_ours, "opencv": mc_cv, "posterior_std": mc_std,
                        "mapping_rms_px": mc_map},
        "table": text,
    }
    return {"text": text, "json": payload, "plots": ["intrinsics_views.png"]}


# ----------------------------------------------------------------------- study 2: mount


def study_mount(cfg: Config, out: Path, quiet: bool) -> dict:
    import jax.numpy as jnp

    from gatejax import calibration as cal
    from gatejax import fisheye as fe

    size = tuple(cfg.image_size)
    truth, points, poses, clean, mask, start, rng = _flight_problem(cfg)

    def solve(pixels, believed_poses=poses):
        return cal.calibrate_flight(jnp.asarray(pixels), jnp.asarray(mask),
                                    jnp.asarray(points), believed_poses, size,
                                    jnp.asarray(start))

    def noisy_poses():
        """The poses as a motion-capture system reports them: 1 mm, 0.1 deg noise."""
        n = len(poses.yaw_rad)
        a = math.radians(POSE_NOISE_DEG)
        return fe.Pose(position_m=poses.position_m + POSE_NOISE_M * rng.normal(size=(n, 3)),
                       yaw_rad=poses.yaw_rad + a * rng.normal(size=n),
                       pitch_rad=poses.pitch_rad + a * rng.normal(size=n),
                       roll_rad=poses.roll_rad + a * rng.normal(size=n))

    noisy = clean + cfg.noise_px * rng.normal(size=clean.shape)
    res, t_ours = timed(lambda: solve(noisy), cfg.repeats)  # the first call compiles
    exact = solve(clean)
    est, std = np.asarray(res.calibration), np.asarray(res.std)
    cov = res.covariance
    cond_mount = np.asarray(cal.conditional_std(cov, jnp.arange(8, 12)))
    cond_intr = np.asarray(cal.conditional_std(cov, jnp.arange(0, 8)))
    cond = np.concatenate([cond_intr, cond_mount])

    mc, mc_pose = [], []
    for _ in _progress(range(cfg.trials), cfg.trials, "mount trials", quiet):
        mc.append(np.asarray(solve(clean + cfg.noise_px * rng.normal(size=clean.shape))
                             .calibration))
        mc_pose.append(np.asarray(solve(clean + cfg.noise_px * rng.normal(size=clean.shape),
                                        noisy_poses()).calibration))
    mc, mc_pose = np.asarray(mc), np.asarray(mc_pose)
    # RMS error over the draws: spread and bias together
    rms_pose = np.sqrt(np.mean((mc_pose - truth) ** 2, axis=0))

    names = cal.CALIBRATION_NAMES
    scale = np.array([1, 1, 1, 1, 1, 1, 1, 1, 180 / math.pi, 1000, 1000, 1000])
    unit = ["px"] * 4 + [""] * 4 + ["deg", "mm", "mm", "mm"]
    rows = []
    for i, n in enumerate(names):
        rows.append([n, unit[i], truth[i] * scale[i], start[i] * scale[i], est[i] * scale[i],
                     (est[i] - truth[i]) * scale[i], std[i] * scale[i],
                     (est[i] - truth[i]) / std[i], cond[i] * scale[i],
                     float(np.std(mc[:, i], ddof=1)) * scale[i],
                     std[i] / abs(truth[i]) if truth[i] else float("nan"),
                     rms_pose[i] * scale[i]])
    header = ["param", "unit", "truth", "start", "estimate", "error", "post. std",
              "error/std", "std, other group known", "MC std", "std/|truth|",
              "MC RMS err, pose noise"]
    n_obs = int(mask.sum())
    table = format_table(header, rows, title=(
        f"mount + intrinsics from a flight: {cfg.frames} frames (2 laps, 4 gates, "
        f"{n_obs} gate-point observations), {size[0]}x{size[1]}, noise {cfg.noise_px} px, "
        f"poses known; MC = {cfg.trials} noise draws; last column: the same with the poses "
        f"off by {POSE_NOISE_M * 1000:g} mm / {POSE_NOISE_DEG:g} deg (mocap-like) per axis"))
    corr = np.asarray(res.correlation)
    strongest = sorted(((abs(corr[i, j]), names[i], names[j], corr[i, j])
                        for i in range(12) for j in range(i + 1, 12)), reverse=True)[:5]
    text = table + (
        f"\nRMS {float(res.rms_px):.4f} px, {int(res.iterations)} LM iterations "
        f"(converged {bool(res.converged)}); noise-free max rel. error "
        f"{float(np.max(np.abs(np.asarray(exact.calibration) - truth)[truth != 0] / np.abs(truth[truth != 0]))):.2e}"
        f", max abs. error of zero-valued params "
        f"{float(np.max(np.abs(np.asarray(exact.calibration) - truth)[truth == 0])):.2e}\n"
        f"time: first call {t_ours['first_wall_s']:.2f} s wall (with jit), then median "
        f"{t_ours['median_wall_s']:.3f} s wall / {t_ours['median_cpu_s']:.3f} s CPU\n"
        "strongest correlations: " + ", ".join(f"{a}-{b} {c:+.2f}" for _, a, b, c in strongest))

    plt = _plt()
    fig, ax = plt.subplots(1, 3, figsize=(17, 5))
    pos = np.asarray(poses.position_m)
    ax[0].plot(pos[:, 0], pos[:, 1], "-", lw=1, label="drone")
    pts = points.reshape(-1, 16, 3)
    for g in pts:
        ax[0].plot(g[:, 0], g[:, 1], "k.", ms=3)
    ax[0].set(aspect="equal", title="flight (top view) and gate points", xlabel="x m",
              ylabel="y m")
    obs = clean[mask]
    ax[1].plot(obs[:, 0], obs[:, 1], ".", ms=1, alpha=0.4)
    ax[1].set(xlim=(0, size[0]), ylim=(size[1], 0), aspect="equal",
              title=f"{n_obs} observed gate points", xlabel="u px", ylabel="v px")
    im = ax[2].imshow(corr, cmap="RdBu_r", vmin=-1, vmax=1)
    ax[2].set(xticks=range(12), yticks=range(12), title="posterior correlation")
    ax[2].set_xticklabels(names, rotation=90, fontsize=7)
    ax[2].set_yticklabels(names, fontsize=7)
    fig.colorbar(im, ax=ax[2], fraction=0.046)
    fig.tight_layout()
    fig.savefig(out / "mount_flight.png", dpi=110)
    plt.close(fig)

    payload = {"names": names, "truth": truth, "start": start, "estimate": est,
               "posterior_std": std, "std_if_others_known": cond, "correlation": corr,
               "monte_carlo": mc, "monte_carlo_pose_noise": mc_pose,
               "pose_noise": {"position_m": POSE_NOISE_M, "angle_deg": POSE_NOISE_DEG},
               "rms_px": float(res.rms_px), "observations": n_obs,
               "iterations": int(res.iterations), "converged": bool(res.converged),
               "noise_free_estimate": np.asarray(exact.calibration), "timing": t_ours,
               "table": text}
    return {"text": text, "json": payload, "plots": ["mount_flight.png"]}


# ------------------------------------------------------------------ study 3: sensitivity


def study_sensitivity(cfg: Config, out: Path, quiet: bool) -> dict:
    import jax
    import jax.numpy as jnp

    from gatejax import calibration as cal
    from gatejax import fisheye as fe

    size = tuple(cfg.sensitivity_size)
    calib = jnp.concatenate([cal.camera_to_vector(fe.authors_camera(size)),
                             cal.mount_to_vector(fe.Mount())])
    names = cal.CALIBRATION_NAMES
    deltas = jnp.concatenate([0.01 * jnp.abs(calib[:8]),
                              jnp.array([math.radians(1.0), 0.01, 0.01, 0.01])])
    delta_text = [f"1% ({float(d):.3g})" for d in deltas[:8]] + ["1 deg", "1 cm", "1 cm", "1 cm"]
    u, v = np.meshgrid(np.arange(size[0], dtype=np.float64),
                       np.arange(size[1], dtype=np.float64))
    pixels = jnp.asarray(np.stack([u, v], -1))  # (H, W, 2), every pixel centre
    distances = np.round(np.linspace(1.0, 10.0, 19), 6)  # includes 2, 5 and 10
    pose = fe.Pose(position_m=jnp.zeros(3))  # world = body; the norms are pose-invariant

    def run():
        errors = jax.vmap(lambda d: cal.world_errors(calib, deltas, pixels, d, pose, size))
        return errors(jnp.asarray(distances))

    (linear, exact, valid), t_run = timed(run, cfg.repeats)
    linear, exact, valid = np.asarray(linear), np.asarray(exact), np.asarray(valid[0])

    # self-check: jacfwd against central differences at 200 random pixels
    rng = np.random.default_rng(cfg.seed + 2)
    px = jnp.asarray(rng.uniform([0, 0], [size[0] - 1, size[1] - 1], (200, 2)))
    dist = jnp.asarray(rng.uniform(1, 10, 200))
    jac, _ = cal.world_jacobian(calib, px, dist, pose, size)
    step = 1e-6 * jnp.maximum(jnp.abs(calib), 1e-2)
    world = jax.vmap(lambda c: cal.backproject_world(c, px, dist, pose, size)[0])
    fd = jnp.moveaxis((world(calib + jnp.diag(step)) - world(calib - jnp.diag(step)))
                      / (2 * step[:, None, None]), 0, -1)
    fd_rel = float(jnp.max(jnp.abs(jac - fd)) / jnp.max(jnp.abs(fd)))
    fd_rel_per = np.asarray(jnp.max(jnp.abs(jac - fd), axis=(0, 1))
                            / jnp.max(jnp.abs(fd), axis=(0, 1)))

    rows = []
    for i, n in enumerate(names):
        row = [n, delta_text[i]]
        for d in cfg.distances_m:
            j = int(np.argmin(np.abs(distances - d)))
            e = linear[j][valid][:, i] * 100
            row += [float(np.median(e)), float(np.max(e))]
        j10 = int(np.argmin(np.abs(distances - 10.0)))
        row.append(float(np.max(np.abs(exact[j10][valid][:, i] - linear[j10][valid][:, i]))
                         / max(np.max(linear[j10][valid][:, i]), 1e-300)))
        rows.append(row)
    # the realistic case: the whole posterior of a study-1 / study-2 calibration
    posteriors = _posteriors(cfg, size)
    post_rows = {}
    for post, cov in posteriors.items():
        row = [f"{post} posterior", "1 sigma, all"]
        for d in cfg.distances_m:
            wc = cal.world_covariance(calib, jnp.asarray(cov), pixels, jnp.asarray(d), pose,
                                      size)
            e = np.sqrt(np.asarray(jnp.trace(wc, axis1=-2, axis2=-1)))[valid] * 100
            row += [float(np.median(e)), float(np.max(e))]
        rows.append(row + ["-"])
        post_rows[post] = row
    header = ["param", "error"] + [f"{s} {d:g} m" for d in cfg.distances_m
                                   for s in ("median cm", "max cm")] + ["nonlin."]
    text = format_table(header, rows, title=(
        f"world error of the back-projected gate centre (cm) from one calibration error, "
        f"over all {int(valid.sum())} pixels of the {size[0]}x{size[1]} image "
        f"(authors' camera, Mount()); nonlin. = max |exact - linear| / max linear at 10 m; "
        f"posterior rows: RMS 3-D error sqrt(tr(J C J^T)) of a noisy ({cfg.noise_px} px) "
        f"study-1 (intrinsics) / study-2 (intrinsics + mount) calibration"))
    text += (f"\njacfwd vs central differences (200 random pixels, 1-10 m): max rel. "
             f"difference {fd_rel:.2e}; time {t_run['median_wall_s']:.3f} s wall for "
             f"{len(distances)} distances x {int(valid.size)} pixels x 12 params "
             f"(first call {t_run['first_wall_s']:.2f} s with jit)")

    plt = _plt()
    j5 = int(np.argmin(np.abs(distances - 5.0)))
    fig, axes = plt.subplots(3, 4, figsize=(17, 10))
    for i, ax in enumerate(axes.ravel()[:9]):
        img = np.where(valid, linear[j5][..., i] * 100, np.nan)
        im = ax.imshow(img, cmap="viridis")
        ax.set_title(f"{names[i]} {delta_text[i]}: cm at 5 m", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(im, ax=ax, fraction=0.046)
    ax = axes.ravel()[9]
    # where each intrinsic matters most relative to its own typical effect: the 1% errors
    # of cx, cy, fx, fy dwarf k1..k4 everywhere, so a raw argmax would show one colour
    relative = linear[j5][..., :8] / np.median(linear[j5][valid][:, :8], axis=0)
    worst = np.argmax(relative, axis=-1)
    cmap = plt.get_cmap("tab10", 8)
    im = ax.imshow(np.where(valid, worst, np.nan), cmap=cmap, vmin=-0.5, vmax=7.5)
    cb = fig.colorbar(im, ax=ax, fraction=0.046, ticks=range(8))
    cb.ax.set_yticklabels(names[:8], fontsize=7)
    ax.set_title("largest error / its image median", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    ax = axes.ravel()[10]
    for i in range(12):
        ax.semilogy(distances, np.median(linear[:, valid, i], axis=1) * 100,
                    label=names[i], ls="-" if i < 8 else "--")
    ax.set(xlabel="distance m", ylabel="median world error cm", title="error vs distance")
    ax.legend(fontsize=6, ncol=2)
    axes.ravel()[11].axis("off")
    fig.tight_layout()
    fig.savefig(out / "sensitivity_heatmaps.png", dpi=100)
    plt.close(fig)

    payload = {"names": names, "deltas": np.asarray(deltas), "delta_text": delta_text,
               "distances_m": distances,
               "median_cm": np.median(linear[:, valid, :], axis=1) * 100,
               "max_cm": np.max(linear[:, valid, :], axis=1) * 100,
               "exact_max_cm": np.max(exact[:, valid, :], axis=1) * 100,
               "posterior_rows": post_rows, "posterior_covariances_160": posteriors,
               "fd_max_rel_difference": fd_rel, "fd_rel_per_param": fd_rel_per,
               "timing": t_run, "table": text}
    return {"text": text, "json": payload, "plots": ["sensitivity_heatmaps.png"]}


# --------------------------------------------------------------------- study 4: pipeline


def pipeline_missing() -> str | None:
    """Why the pipeline study cannot run here, or None when its dependencies exist."""
    import importlib.util

    missing = [m for m in ("gatejax.ekf", "experiments.track")
               if importlib.util.find_spec(m) is None]
    if missing:
        return (f"the pipeline study needs GateNet detections and the flight simulation's "
                f"EKF; missing module(s): {', '.join(missing)}")
    return None


def _pipeline_perturbations(calib: np.ndarray, posteriors: dict,
                            rng: np.random.Generator, draws: int):
    """(name, calibration (12,)) pairs: the truth, one-parameter errors, and draws from
    the posteriors (12, 12) of the study-1 and study-2 calibrations (:func:`_posteriors`)."""
    out = [("truth", calib.copy())]

    def shifted(i, delta):
        c = calib.copy()
        c[i] += delta
        return c

    for i, n in enumerate(("fx", "fy", "cx", "cy")):
        out.append((f"{n} +1%", shifted(i, 0.01 * abs(calib[i]))))
    for i in range(4, 8):
        out.append((f"k{i - 3} +1%", shifted(i, 0.01 * abs(calib[i]))))
    no_k = calib.copy()
    no_k[4:8] = 0
    out.append(("k1..k4 = 0", no_k))
    for deg in (1.0, -1.0, 3.0):
        out.append((f"pitch {deg:+g} deg", shifted(8, math.radians(deg))))
    out.append(("offset x +1 cm", shifted(9, 0.01)))
    out.append(("offset z +1 cm", shifted(11, 0.01)))
    for name, cov in posteriors.items():
        for j, d in enumerate(rng.multivariate_normal(np.zeros(12), cov, draws)):
            out.append((f"{name} draw {j}", calib + d))
    return out


def study_pipeline(cfg: Config, out: Path, quiet: bool) -> dict:
    """A perturbed calibration through detections -> decode -> back-project -> EKF.

    Detections do not depend on the calibration (the network sees pixels), so they are
    made once per seed, from a trained GateNet when ``checkpoint`` is given (frames are
    rendered) or else from experiments.track's oracle (truth + Table-I-like noise); the
    EKF of experiments.track then runs once per perturbed calibration, vmapped.
    """
    reason = pipeline_missing()
    if reason:
        raise RuntimeError(reason)
    import jax
    import jax.numpy as jnp

    checkpoint = Path(cfg.checkpoint) if cfg.checkpoint else None
    seeds, laps, draws = cfg.pipeline_seeds, cfg.pipeline_laps, cfg.pipeline_draws

    from experiments import _track, track
    from gatejax import calibration as cal
    from gatejax import ekf
    from gatejax import fisheye as fe

    argv = (["--checkpoint", str(checkpoint)] if checkpoint else ["--oracle-noise", "1.0"])
    targs = track.parse_args(argv + ["--laps", str(laps), "--seed", str(cfg.seed)]
                             + (["--no-progress"] if quiet else []))
    targs.map_noise_std = max(targs.map_noise, 0.05)  # as experiments.track.main
    targs.map_yaw_std = 0.15
    rng = np.random.default_rng(cfg.seed + 3)

    with jax.enable_x64(False):  # experiments.track runs the filter in float32
        detector = track.Detector(targs)
        size = tuple(detector.camera.size)
        with jax.enable_x64(True):
            posteriors = _posteriors(cfg, size)
        calib = np.concatenate([np.asarray(cal.camera_to_vector(detector.camera), np.float64),
                                np.asarray(cal.mount_to_vector(fe.Mount()), np.float64)])
        perturbations = _pipeline_perturbations(calib, posteriors, rng, draws)
        names = [p[0] for p in perturbations]
        calibs = jnp.asarray(np.stack([p[1] for p in perturbations]), jnp.float32)

        gates = _track.default_track()
        flight = _track.fly(gates, targs.laps, targs.speed, targs.rate)
        poses = flight.poses(jnp.float32)
        keys = jax.random.split(jax.random.PRNGKey(cfg.seed), seeds)
        t0 = time.perf_counter()
        frames = []
        for s in _progress(range(seeds), seeds, "detect", quiet):
            if checkpoint and s > 0:
                frames.append(frames[0])  # the network is deterministic: reuse its output
            else:
                frames.append(detector(keys[s], jnp.asarray(flight.gates_true), poses))
        frames = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *frames)
        t_detect = time.perf_counter() - t0
        map_rng = np.random.default_rng(cfg.seed + 7)
        coarse = np.stack([track.coarse_map(map_rng, gates, targs.map_noise_std,
                                            targs.map_yaw_std) for _ in range(seeds)])
        init = ekf.initial_map(jnp.asarray(coarse, jnp.float32), targs.map_noise_std,
                               targs.map_yaw_std)
        config = ekf.default_config(targs.rate)

        def one(c, init_s, frames_s):
            camera = cal.vector_to_camera(c[:8], size)
            return ekf.run_map(init_s, frames_s, camera, config, targs.model,
                               cal.vector_to_mount(c[8:12])).posterior.mean

        # perturbations (inner) x seeds (outer): one compiled program
        run = jax.jit(jax.vmap(jax.vmap(one, in_axes=(0, None, None)), in_axes=(None, 0, 0)))
        means, t_ekf = timed(lambda: run(calibs, init, frames), 1)
        means = np.asarray(means)  # (S, P, T, G, 4)

    gates_true = np.asarray(flight.gates_true)
    rows, per = [], {}
    for p, name in enumerate(names):
        final, nxt, frac, yaw = [], [], [], []
        for s in range(seeds):
            pos_err, yaw_err = _track.map_errors(means[s, p], gates_true)
            final.append(float(np.mean(pos_err[-1])))
            yaw.append(float(np.degrees(np.mean(yaw_err[-1]))))
            errs = [r["position_error_m"] for r in track.next_gate_errors(flight, means[s, p],
                                                                          gates_true)]
            nxt.append(float(np.mean(errs)))
            frac.append(float(np.mean(np.array(errs) < 0.25)))
        per[name] = {"final_map_error_m": final, "next_gate_error_at_pass_m": nxt,
                     "fraction_next_gate_below_0.25m": frac, "final_yaw_error_deg": yaw}
        rows.append([name, float(np.mean(final)), float(np.mean(final)) - 0.0,
                     float(np.mean(nxt)), float(np.mean(frac)), float(np.mean(yaw))])
    base = rows[0][1]
    for r in rows:
        r[2] = r[1] - base
    table_rows = [r for r in rows if " draw " not in r[0]]
    for post in posteriors:
        draw_rows = [r for r in rows if r[0].startswith(f"{post} draw ")]
        table_rows.append([f"{post} posterior ({len(draw_rows)} draws, mean)",
                           *[float(np.mean([r[i] for r in draw_rows])) for i in range(1, 6)]])
        table_rows.append([f"{post} posterior (worst draw)",
                           *max(draw_rows, key=lambda r: r[1])[1:]])
    source = (f"GateNet checkpoint {checkpoint}" if checkpoint else
              "oracle detections (truth + 1 px / 2% / 0.03 rad noise, 5% misses; no trained "
              "checkpoint used)")
    text = format_table(
        ["calibration used by the filter", "final map err m", "vs truth m",
         "next-gate err at pass m", "next-gate < 0.25 m", "final yaw err deg"],
        table_rows, title=(
            f"pipeline: {source} -> decode -> back-project -> associate -> EKF "
            f"({targs.model} model), {laps} laps, {len(flight.time_s)} frames at "
            f"{targs.rate:g} Hz, mean over {seeds} seeds ("
            f"{'coarse map; the network output is deterministic' if checkpoint else 'detection noise + coarse map'}); "
            "the detections are made with the true calibration"))
    text += (f"\ntime: detections {t_detect:.1f} s; {len(names)} calibrations x {seeds} seeds "
             f"of EKF in one vmapped program: {t_ekf['first_wall_s']:.1f} s with jit, "
             f"{t_ekf['median_wall_s']:.2f} s warm")

    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 5))
    labels = [r[0] for r in table_rows]
    ax.barh(range(len(labels)), [r[1] for r in table_rows], color="tab:blue")
    ax.axvline(base, color="k", lw=0.8, ls="--", label="true calibration")
    ax.set(yticks=range(len(labels)), xlabel="final map position error (m), mean of gates",
           title="map error per calibration perturbation")
    ax.set_yticklabels(labels, fontsize=8)
    ax.invert_yaxis()
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "pipeline_map_error.png", dpi=110)
    plt.close(fig)

    payload = {"source": source, "checkpoint": str(checkpoint) if checkpoint else None,
               "names": names, "calibrations": np.asarray(calibs, np.float64),
               "per_perturbation": per, "table_rows": table_rows,
               "timing": {"detect_s": t_detect, "ekf": t_ekf}, "seeds": seeds, "laps": laps,
               "frames": len(flight.time_s), "table": text}
    return {"text": text, "json": payload, "plots": ["pipeline_map_error.png"]}


RUNNERS = {"intrinsics": study_intrinsics, "mount": study_mount,
           "sensitivity": study_sensitivity, "pipeline": study_pipeline}


# ------------------------------------------------------------------------------ main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.calibrate",
                                 description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    ap.add_argument("--study", required=True,
                    help=f"one of {', '.join(STUDIES)}, or 'all' (1-3, and pipeline when "
                         "its dependencies exist)")
    ap.add_argument("--out", required=True, type=Path, help="output folder (created)")
    ap.add_argument("--seed", type=int, default=Config.seed)
    ap.add_argument("--noise-px", type=float, default=Config.noise_px,
                    help="pixel noise sigma at 1440x1080 (default 0.5)")
    ap.add_argument("--views", type=int, default=Config.views,
                    help="checkerboard views (intrinsics study, default 24)")
    ap.add_argument("--trials", type=int, default=Config.trials,
                    help="Monte-Carlo noise draws (default 20)")
    ap.add_argument("--frames", type=int, default=Config.frames,
                    help="flight frames (mount study, default 200)")
    ap.add_argument("--repeats", type=int, default=Config.repeats,
                    help="timing repeats (default 5)")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="pipeline: a trained GateNet checkpoint (default: oracle detections)")
    ap.add_argument("--pipeline-seeds", type=int, default=Config.pipeline_seeds,
                    help="pipeline: detection-noise and coarse-map draws (default 4)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)

    if args.study == "all":
        studies = ["intrinsics", "mount", "sensitivity"]
        if pipeline_missing() is None:
            studies.append("pipeline")
    elif args.study in STUDIES:
        studies = [args.study]
    else:
        ap.error(f"unknown study {args.study!r}; choose one of {', '.join(STUDIES)} or 'all'")
    if args.study == "pipeline" and pipeline_missing():
        ap.error(pipeline_missing())
    for name in ("views", "trials", "frames", "repeats", "pipeline_seeds"):
        if getattr(args, name) < (2 if name == "trials" else 1):
            ap.error(f"--{name.replace('_', '-')} is too small")
    if args.noise_px < 0:
        ap.error("--noise-px must be >= 0")

    if args.checkpoint is not None and not args.checkpoint.exists():
        ap.error(f"checkpoint {args.checkpoint} does not exist")
    cfg = Config(seed=args.seed, noise_px=args.noise_px, views=args.views,
                 trials=args.trials, frames=args.frames, repeats=args.repeats,
                 checkpoint=str(args.checkpoint) if args.checkpoint else None,
                 pipeline_seeds=args.pipeline_seeds)
    args.out.mkdir(parents=True, exist_ok=True)

    import jax

    machine = machine_info()
    print(f"config: {asdict(cfg)}")
    print(f"machine: {machine['cpu']}, {machine['usable_cores']} usable cores, load "
          f"{machine['load_average_1_5_15'][0]:.1f}, jax {machine['jax']} "
          f"({machine['jax_backend']}), opencv {machine['opencv']}")
    skipped = [] if "pipeline" in studies or args.study != "all" else [
        {"study": "pipeline", "reason": pipeline_missing()}]
    for s in skipped:
        print(f"skipping {s['study']}: {s['reason']}")
    with jax.enable_x64(True):
        for name in studies:
            t0 = time.perf_counter()
            result = RUNNERS[name](cfg, args.out, args.quiet)
            wall = time.perf_counter() - t0
            payload = {"study": name, "config": asdict(cfg), "machine": machine,
                       "machine_after": {"load_average_1_5_15": list(os.getloadavg())},
                       "study_wall_s": wall, **result["json"]}
            path = _save_json(args.out, name, payload)
            print(f"\n=== {name} ({wall:.1f} s) ===\n{result['text']}")
            print(f"wrote {path} and " + ", ".join(str(args.out / p) for p in result["plots"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
