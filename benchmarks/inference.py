"""Per-frame inference time of GateNet and of the corner detector, one frame at a time.

Both networks see the same rendered frames of the simulated flight (``gatejax.mapping.flight``,
the default track, ``gatejax.data.synthetic.ViewRenderer`` at the network input size) and
run their whole single-frame pipeline, as a drone would:

* **GateNet** (``gatejax.detectors.gatenet.inference.frame_pipeline``): cv2 resize (a copy at the input
  size) -> /255 -> network -> grid decoding, jitted; centres, distances and yaws out.
* **corners** (``gatejax.detectors.corners.driver.frame_pipeline``): /255 -> UNet -> peak decoding
  (jitted), then PAF grouping into gates (numpy).

Each also runs network-only (the jitted forward, ``block_until_ready``; for a GateNet trained on
an input filter, ``TrainConfig.input_filter``, the filter is part of it: :func:`gatenet_network`). Compile excluded
(warm-up frames); ``--rounds`` rounds of ``--frames`` frames, the pipelines alternating within
a round; the table gives the median over rounds of wall and process-CPU milliseconds per
frame, and the ratio corners / GateNet. The machine and the load average are printed.

    python -m benchmarks.inference --corners runs/corners-10k [--gatenet gatenet-3x4-synth40k] [--json OUT]
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from gatejax.cli import Parser, UsageError, guard


def flight_frames(camera, n: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` frames along one lap of the default track (every ``T // n``-th pose)."""
    from gatejax.data.synthetic import ViewRenderer
    from gatejax.mapping import flight as fl

    flight = fl.fly(fl.default_track(), 1, 2.0, 10.0)
    renderer = ViewRenderer(camera)
    picks = np.linspace(0, len(flight.time_s) - 1, n).round().astype(int)
    return [renderer.render(flight.position_m[t], flight.ypr_rad[t],
                            [(g[:3], g[3]) for g in flight.gates_true[t]], seed=seed, frame=int(t)) for t in picks]


def timed_per_frame(fn, frames) -> tuple[float, float]:
    """(wall ms, CPU ms) per frame of ``fn`` over ``frames``."""
    w, c = time.perf_counter(), time.process_time()
    for f in frames:
        fn(f)
    n = len(frames)
    return 1e3 * (time.perf_counter() - w) / n, 1e3 * (time.process_time() - c) / n


def gatenet_network(variables, config):
    """GateNet's jitted network-only ``forward(frame (H, W, 3) uint8 at the input) -> (1, R, C, 5)``:
    /255 -> the config's input filter (``gatejax.detectors.gatenet.train.network_input``; none:
    nothing) -> network, as :func:`gatejax.detectors.gatenet.inference.frame_pipeline` runs it."""
    import jax
    import jax.numpy as jnp

    from gatejax.detectors.gatenet import model
    from gatejax.detectors.gatenet.train import network_input

    return jax.jit(lambda x: model.apply_eval(
        variables, network_input(x[None].astype(jnp.float32) / 255.0, config.input_filter), config.grid))


def pipelines(gatenet: str, corners: str):
    """``({name: once(frame)}, frames' size, info)`` of the four timed functions."""
    import jax
    import jax.numpy as jnp

    from gatejax.detectors.corners import checkpoint as cck
    from gatejax.detectors.corners import driver as cdrv
    from gatejax.detectors.corners import model as cm
    from gatejax.detectors.gatenet import inference, model
    from gatejax.detectors.gatenet.checkpoint import resolve

    g = inference.load(resolve(gatenet))
    cv, cc, cstep, _ = cck.load(corners)
    if tuple(cc.image_size) != tuple(g.config.image_size):
        raise UsageError(f"the corner detector's input {tuple(cc.image_size)} is not GateNet's "
                         f"{tuple(g.config.image_size)}: the frames could not be the same")
    g_net = gatenet_network(g.variables, g.config)
    c_net = jax.jit(lambda x: cm.apply_eval(cv, x[None].astype(jnp.float32) / 255.0, cc.arch))
    fns = {
        "gatenet": inference.frame_pipeline(g.variables, g.config, float(g.config.threshold)),
        "corners": cdrv.frame_pipeline(cv, cc),
        "gatenet network": lambda f: g_net(f).block_until_ready(),
        "corners network": lambda f: c_net(f).block_until_ready(),
    }
    info = {"gatenet": {"checkpoint": str(resolve(gatenet)), "step": g.step, "grid": list(g.config.grid),
                        "params": model.count_params(g.variables["params"])},
            "corners": {"checkpoint": str(corners), "step": int(cstep), "arch": cc.arch._asdict(),
                        "params": model.count_params(cv["params"])}}
    return fns, g.camera, info


@guard
def main(argv=None) -> int:
    p = Parser(prog="python -m benchmarks.inference", description=__doc__.split("\n")[0])
    p.add_argument("--corners", type=Path, required=True, help="corner detector run or checkpoint folder")
    p.add_argument("--gatenet", default="gatenet-3x4-synth40k",
                   help="GateNet checkpoint: a shipped name or a path (default gatenet-3x4-synth40k)")
    p.add_argument("--frames", type=int, default=50, help="frames per round (default 50)")
    p.add_argument("--rounds", type=int, default=5, help="rounds; the table has their medians (default 5)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    args = p.parse_args(argv)
    if args.frames < 1 or args.rounds < 1:
        p.error("--frames and --rounds must be >= 1")
    from gatejax.training import machine as _machine

    fns, camera, info = pipelines(args.gatenet, args.corners)
    machine = _machine.describe()
    load0 = os.getloadavg()
    print(f"machine: {machine['cpu']}, {machine['cores']} cores, jax {machine['jax']} ({machine['backend']}); "
          f"load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}", flush=True)
    frames = flight_frames(camera, args.frames)
    for fn in fns.values():
        for f in frames[:3]:
            fn(f)  # compile and warm up
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in fns}
    for _ in range(args.rounds):
        for name, fn in fns.items():
            times[name].append(timed_per_frame(fn, frames))
    load1 = os.getloadavg()
    rows = {name: {"wall_ms": statistics.median(w for w, _ in t), "cpu_ms": statistics.median(c for _, c in t),
                   "wall_ms_rounds": [w for w, _ in t]} for name, t in times.items()}
    print(f"\n{args.frames} frames x {args.rounds} rounds at {camera.size[0]}x{camera.size[1]}, batch 1, "
          "median over rounds (ms per frame)")
    print(f"| {'pipeline':<16} | {'params':>7} | {'wall ms':>8} | {'CPU ms':>7} | {'wall / GateNet':>14} |")
    print(f"|{'-' * 18}|{'-' * 9}|{'-' * 10}|{'-' * 9}|{'-' * 16}|")
    for name, r in rows.items():
        base = rows["gatenet network" if name.endswith("network") else "gatenet"]["wall_ms"]
        params = info[name.split()[0]]["params"]
        print(f"| {name:<16} | {params:>7,} | {r['wall_ms']:>8.2f} | {r['cpu_ms']:>7.2f} | {r['wall_ms'] / base:>14.2f} |")
    print(f"load average at the end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"machine": machine, "load_average_start": load0, "load_average_end": load1,
                                         "frames": args.frames, "rounds": args.rounds, "models": info,
                                         "rows": rows}, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
