"""Back-projection throughput: gatejax.fisheye (jit + vmap) vs cv2 vs a Python loop.

    python -m benchmarks.fisheye [--json OUT] [--sizes 1,100,10000,1000000] [--repeats 15]

For each N: points/s of
  * ``jnp-f32`` / ``jnp-f64``: ``jax.jit(jax.vmap(backproject))`` on N pixels and distances
    (pixels -> 3-D points at the distance, Eq. 3-6), float32 and float64;
  * ``cv2``: one batched ``cv2.fisheye.undistortPoints`` call (pixels -> normalised
    coordinates, float64 inside OpenCV; less work: no distance scaling);
  * ``python-loop``: the authors' algorithm point by point in Python (``math``), timed on
    at most ``--python-max`` points and extrapolated (marked ``*``) above that.
Each number is the median of ``--repeats`` timed calls after a warm-up (compile) call;
the methods take turns within each repeat (fair on a shared, busy machine).
Ratio = points/s / cv2's points/s at the same N (> 1 is faster than cv2).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from gatejax import fisheye as fe


def machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f
                       if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "load_avg_1m": os.getloadavg()[0],
            "jax": jax.__version__, "backend": jax.default_backend(),
            "opencv": cv2.__version__, "opencv_threads": cv2.getNumThreads(),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def authors_backproject_point(u, v, distance_m, fx, fy, cx, cy, k1, k2, k3, k4):
    """The authors' per-point algorithm (Eq. 3-6), with the correct derivative."""
    x = (u - cx) / fx
    y = (v - cy) / fy
    theta_d = math.sqrt(x * x + y * y)
    theta = theta_d
    for _ in range(10):
        t2 = theta * theta
        t4 = t2 * t2
        t6 = t4 * t2
        t8 = t4 * t4
        step = (theta * (1 + k1 * t2 + k2 * t4 + k3 * t6 + k4 * t8) - theta_d) / (
            1 + 3 * k1 * t2 + 5 * k2 * t4 + 7 * k3 * t6 + 9 * k4 * t8)
        theta -= step
        if abs(step) < 1e-9:
            break
    scale = math.tan(theta) / theta_d if theta_d > 0 else 1.0
    rx, ry = x * scale, y * scale
    norm = math.sqrt(rx * rx + ry * ry + 1.0)
    s = distance_m / norm
    return rx * s, ry * s, s


def _median_seconds_round_robin(fns: dict, repeats: int) -> tuple[dict, dict]:
    """Median wall and process-CPU seconds of each fn; one warm-up (compile) call each,
    then the fns take turns, so a busy machine slows all of them alike."""
    for fn in fns.values():
        fn()
    wall = {name: [] for name in fns}
    cpu = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    return ({name: statistics.median(ts) for name, ts in wall.items()},
            {name: statistics.median(ts) for name, ts in cpu.items()})


def _inputs(camera, n, seed=0):
    rng = np.random.default_rng(seed)
    w, h = camera.size
    pixels = rng.uniform([0, 0], [w, h], (n, 2))
    distance = rng.uniform(1.0, 10.0, n)
    return pixels, distance


def run(sizes, repeats, python_max):
    camera = fe.authors_camera()
    K, D = fe.to_k_d(camera)
    params = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
              *(float(v) for v in np.asarray(camera.k)))
    vmapped = jax.jit(jax.vmap(fe.backproject, in_axes=(None, 0, 0)))
    rows = []
    python_rate = None
    for n in sizes:
        pixels, distance = _inputs(camera, n)
        reps = repeats if n < 1_000_000 else max(3, repeats // 3)
        fns = {}
        for name, dtype in (("jnp-f32", jnp.float32), ("jnp-f64", jnp.float64)):
            p = jax.device_put(jnp.asarray(pixels, dtype))
            d = jax.device_put(jnp.asarray(distance, dtype))
            fns[name] = lambda p=p, d=d: jax.block_until_ready(vmapped(camera, p, d))
        cv_pixels = pixels[:, None, :].copy()
        fns["cv2"] = lambda: cv2.fisheye.undistortPoints(cv_pixels, K, D)
        secs, cpu_secs = _median_seconds_round_robin(fns, reps)
        row = {"n": n, **{name: n / secs[name] for name in fns},
               **{name + "-per-cpu-s": n / max(cpu_secs[name], 1e-9) for name in fns}}
        # Timed on its own: 40 ms of pure Python between calls lets XLA's worker threads
        # fall asleep, and on a busy machine waking them costs milliseconds.
        m = min(n, python_max)
        extrapolated = n > m
        if not extrapolated or python_rate is None:
            py_points = list(zip(pixels[:m].tolist(), distance[:m].tolist()))
            py_secs, _ = _median_seconds_round_robin(
                {"python-loop": lambda: [authors_backproject_point(u, v, dd, *params)
                                         for (u, v), dd in py_points]}, reps)
            python_rate = m / py_secs["python-loop"]
        row["python-loop"] = python_rate
        row["python-loop-extrapolated"] = extrapolated
        rows.append(row)
    return rows


COLUMNS = ("jnp-f32", "jnp-f64", "cv2", "python-loop")


def table(rows) -> str:
    head = f"{'N':>9} | " + " | ".join(f"{c + ' pts/s':>18}" for c in COLUMNS) + " | " + \
        " | ".join(f"{c + '/cv2':>12}" for c in ("jnp-f32", "jnp-f64", "python"))
    lines = [head, "-" * len(head)]
    for r in rows:
        star = "*" if r["python-loop-extrapolated"] else " "
        rates = [f"{r[c]:>17.3e}" + (star if c == "python-loop" else " ") for c in COLUMNS]
        ratios = [f"{r[c] / r['cv2']:>12.3f}" for c in ("jnp-f32", "jnp-f64",
                                                      "python-loop")]
        lines.append(f"{r['n']:>9} | " + " | ".join(rates) + " | " + " | ".join(ratios))
    lines.append("* python-loop rate measured on fewer points and extrapolated "
                 "(per-point cost is constant).")
    lines.append("")
    lines.append("points per CPU-second (process time, all threads; robust to a busy "
                 "machine):")
    for r in rows:
        lines.append(f"{r['n']:>9} | " + " | ".join(
            f"{c}: {r[c + '-per-cpu-s']:.3e}" for c in ("jnp-f32", "jnp-f64", "cv2")))
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write results to this JSON file")
    parser.add_argument("--sizes", default="1,100,10000,1000000")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--python-max", type=int, default=10_000,
                        help="largest N run through the Python loop; above: extrapolated")
    args = parser.parse_args(argv)
    # float64 available for the jnp-f64 column; float32 inputs still compute in float32
    # (gatejax.fisheye follows the input dtype). Set once: toggling per call is slow.
    jax.config.update("jax_enable_x64", True)
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    info = machine()
    print(f"machine: {info['cpu']}, {info['cores']} cores, load {info['load_avg_1m']:.1f}, "
          f"jax {info['jax']} ({info['backend']}), opencv {info['opencv']} "
          f"({info['opencv_threads']} threads)")
    rows = run(sizes, args.repeats, args.python_max)
    print(table(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"benchmark": "fisheye-backproject", "machine": info,
                       "repeats": args.repeats, "camera": "gatenet-authors 160x120",
                       "results": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
