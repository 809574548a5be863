"""The paper's reported numbers and the tables that put ours beside them (pure: strings out).

* :data:`PAPER`: the headline (t_rel 2.21 m, RMSE 1.70 m at Canny 250 / 300; 12.8 ms per
  pose including Canny, rescaling and stacking, on an i5-9300 + RTX 2060);
* :data:`TABLE1`: its Table 1, the Canny-threshold ablation (lower 50-250 x upper 100-300,
  every pair with lower < upper, in steps of 50: 15 pairs), t_rel and RMSE in metres;
* :func:`times_line`, :func:`comparison_rows`, :func:`markdown`: the time per pose broken
  down and the network beside its anchors, as ``experiments.evaluate_egomotion`` prints them;
  :func:`ablation_rows`: the sweep's table (``experiments.sweep_egomotion``).
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

PAPER = {"t_rel_m": 2.21, "rmse_m": 1.70, "ms_per_pose": 12.8, "hardware": "i5-9300 + RTX 2060",
         "canny": (250, 300), "data": "UZH-FPV indoor track 10, 828 frames"}
# (lower, upper) -> (t_rel m, RMSE m), the paper's Table 1
TABLE1: dict[tuple[int, int], tuple[float, float]] = {
    (50, 100): (2.26, 1.75), (50, 150): (2.55, 1.97), (50, 200): (2.42, 1.94), (50, 250): (2.73, 2.08),
    (50, 300): (3.08, 2.08), (100, 150): (2.43, 1.82), (100, 200): (2.43, 1.84), (100, 250): (2.53, 1.93),
    (100, 300): (2.52, 2.02), (150, 200): (2.42, 1.96), (150, 250): (2.43, 1.88), (150, 300): (2.37, 1.79),
    (200, 250): (2.48, 1.94), (200, 300): (2.74, 2.07), (250, 300): (2.21, 1.70),
}
PARTS = ("canny", "resize", "stack", "network")


def _f(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def times_line(result: dict[str, Any]) -> str:
    """``ms_per_pose T = Canny a + resize b + stacks c + network d ... beside the paper's``."""
    parts = " + ".join(f"{k} {result[f'ms_{k}']:.2f}" for k in PARTS)
    return (f"ms_per_pose {result['ms_per_pose']:.2f} = {parts} (medians over the frames; each pose's own total: "
            f"median {result['ms_per_pose_median']:.2f}, mean {result['ms_per_pose_mean']:.2f}); the paper: "
            f"{PAPER['ms_per_pose']:g} ms including Canny, rescaling and stacking on an {PAPER['hardware']} "
            f"({1e3 / PAPER['ms_per_pose']:.0f} Hz)")


def comparison_rows(result: dict[str, Any], anchors: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per estimate on the same frames: the network, the constant-motion anchor,
    the anchors of :mod:`gatejax.egomotion.anchors` present in ``anchors`` (``vo``, ``pnp``),
    the network fused with PnP (``fusion``, :func:`gatejax.egomotion.fusion.motion_anchor`)
    and the paper's headline."""
    poses = result["poses"]
    rows = [{"estimate": "two-stream network", "t_rel_m": result["t_rel_m"], "rmse_m": result["rmse_m"],
             "ms_per_pose": result["ms_per_pose"], "frames": f"{poses}/{poses}"}]
    c = result["constant"]
    rows.append({"estimate": "constant motion (training mean, true orientations)", "t_rel_m": c["t_rel_m"],
                 "rmse_m": c["rmse_m"], "ms_per_pose": None, "frames": f"{poses}/{poses}"})
    if "vo" in anchors:
        v = anchors["vo"]
        rows.append({"estimate": "monocular VO (Shi-Tomasi + LK, E + recoverPose; scale and orientations true)",
                     "t_rel_m": v["t_rel_m"], "rmse_m": v["rmse_m"], "ms_per_pose": v["ms_per_pose"],
                     "frames": f"{v['pairs_ok']}/{v['poses']} pairs posed"})
    if "pnp" in anchors:
        p = anchors["pnp"]
        rows.append({"estimate": f"PnP on gate corners ({p['corners']}), frames it localises",
                     "t_rel_m": p["t_rel_m"], "rmse_m": p["rmse_m"], "ms_per_pose": p["ms_per_pose"],
                     "frames": f"{p['frames_valid']}/{p['frames']} ({100 * p['coverage']:.0f} %)"})
        f = p["filtered"]
        rows.append({"estimate": "PnP + constant-velocity filter, every frame", "t_rel_m": f["t_rel_m"],
                     "rmse_m": f["rmse_m"], "ms_per_pose": p["ms_per_pose"], "frames": f"{p['frames']}/{p['frames']}"})
    if "fusion" in anchors:
        f = anchors["fusion"]["network_and_pnp"]
        rows.append({"estimate": "network + PnP (the network as the filter's motion model), every frame",
                     "t_rel_m": f["t_rel_m"], "rmse_m": f["rmse_m"],
                     "ms_per_pose": result["ms_per_pose"] + anchors["pnp"]["ms_per_pose"],
                     "frames": f"{anchors['fusion']['frames']}/{anchors['fusion']['frames']}"})
    rows.append({"estimate": f"the paper ({PAPER['data']}; {PAPER['hardware']})", "t_rel_m": PAPER["t_rel_m"],
                 "rmse_m": PAPER["rmse_m"], "ms_per_pose": PAPER["ms_per_pose"], "frames": "828"})
    return rows


def markdown(rows: Sequence[dict[str, Any]], columns: Iterable[str]) -> str:
    """A markdown table of ``rows`` (floats to 3 decimals, None / NaN as ``-``)."""
    columns = list(columns)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_f(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def ablation_rows(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The sweep's rows: per configuration its t_rel / RMSE / Eq. 3 loss on the evaluation
    track, the paper's Table 1 values for the same thresholds (none for grey only)."""
    rows = []
    for r in results:
        cfg = r["config"]
        edges = bool(cfg["edge_stream"])
        low, high = int(round(cfg["canny_low"])), int(round(cfg["canny_high"]))
        paper = TABLE1.get((low, high)) if edges else None
        rows.append({"run": r["name"], "input": "grey + edges" if edges else "grey only",
                     "lower": low if edges else None, "upper": high if edges else None,
                     "t_rel_m": r["t_rel_m"], "rmse_m": r["rmse_m"], "loss_m": r["loss_m"],
                     "paper_t_rel_m": paper[0] if paper else None, "paper_rmse_m": paper[1] if paper else None})
    return rows
