"""Why a detector's precision and recall stop where they do: every false negative and false positive cell, by cause.

    python -m benchmarks.detector_errors [--model corners-centres-synth10k] [--data data/synth10k-s0]
                                         [--split val] [--threshold T] [--json OUT.json]

Precision and recall (``gatejax.detectors.metrics``) are counted per cell of GateNet's grid: a
detection counts in the cell its centre falls in, a labelled gate in the cell of its centre
(clamped to the border when the centre projects outside the image; the nearest gate wins a
cell it shares). Each false negative (a gate cell without a detection) and each false positive
(a detection in a cell without a gate) is put down to one cause, in this order:

false negatives
  ``neighbour``  a detection of the gate sits in another cell (it is also a false positive there)
  ``suppressed`` a centre peak above the threshold found the gate, but a corner gate "explained" it
                 away (``gatejax.detectors.fusion``: inside the box of a corner gate, at a similar distance)
  ``cell_taken`` a detection of the gate above the threshold lost its cell in the fused grid
  ``below``      the best candidate for the gate was below the threshold (its score is kept)
  ``missed``     nothing near the gate at all
false positives
  ``duplicate``  a second detection of a gate whose own cell is detected
  ``neighbour``  the detection of a gate whose own cell is not (the pair of a false negative)
  ``two_in_cell`` the detection of a gate the labels drop (it shares its cell with a nearer gate)
  ``unmatched``  no labelled gate near it (``far_off_distance``: one is near in the image, at
                 another distance)

A detection is a gate's when its centre lies within ``max(8 px, half the gate's size in the
image)`` of the label's and its distance within 50 % (the nearest such gate, by pixels over
that radius). Every record also says whether the gate's centre projects outside the image
(``outside``), its distance to its cell's border and the detection's pixel error; the
``oracle`` lines give precision and recall were one cause's cells right.

The corner families (``corners``, ``corners-centres``) are run through their own pieces (the
UNet, the corner grouping, ``gatejax.detectors.fusion``) so that the candidates a grid drops
(centre peaks below the threshold, explained away or losing a cell) are seen; any other
family through its grid alone (its cells below the threshold as the candidates). The table
goes to stdout, every record to ``--json`` (default ``runs/eval/detector_errors-MODEL-SPLIT.json``).
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from gatejax import cli

MIN_RADIUS_PX = 8.0
DISTANCE_TOL = 0.5
CANDIDATE_FLOOR = 0.1  # a grid family's cells above this and below the threshold are its candidates
FN_CAUSES = ("neighbour", "suppressed", "cell_taken", "below", "missed")
FP_CAUSES = ("duplicate", "neighbour", "two_in_cell", "unmatched")


def gate_radius_px(corners_px: np.ndarray) -> np.ndarray:
    """``(G,)`` matching radius of each gate: half the larger side of its corners' box (unclipped), >= 8 px."""
    c = np.asarray(corners_px, np.float64).reshape(-1, 4, 2)
    size = np.max(c.max(1) - c.min(1), axis=-1)
    return np.maximum(MIN_RADIUS_PX, 0.5 * size)


def match(xy_px, distance_m, gate_xy, gate_d, radius):
    """The labelled gate a detection at ``xy_px`` (distance ``distance_m``, NaN: not checked) belongs to, or -1."""
    if len(gate_xy) == 0:
        return -1
    err = np.linalg.norm(np.asarray(gate_xy) - np.asarray(xy_px)[None], axis=-1) / radius
    ok = err <= 1.0
    if np.isfinite(distance_m):
        ok &= np.abs(distance_m - gate_d) <= DISTANCE_TOL * gate_d
    if not ok.any():
        return -1
    return int(np.argmin(np.where(ok, err, np.inf)))


def cells_of(xy_px: np.ndarray, grid: tuple[int, int], image_size: tuple[int, int]) -> np.ndarray:
    """``(n, 2)`` (row, col) of pixel centres, clamped to the border cells (the labels' rule)."""
    xy = np.asarray(xy_px, np.float64).reshape(-1, 2)
    cw, ch = image_size[0] / grid[1], image_size[1] / grid[0]
    col = np.clip(np.floor(xy[:, 0] / cw), 0, grid[1] - 1).astype(int)
    row = np.clip(np.floor(xy[:, 1] / ch), 0, grid[0] - 1).astype(int)
    return np.stack([row, col], -1)


def border_px(xy_px: np.ndarray, cell: np.ndarray, grid: tuple[int, int], image_size: tuple[int, int]) -> float:
    """Distance (px) from a centre (clamped into the image) to the nearest inner border of its cell."""
    cw, ch = image_size[0] / grid[1], image_size[1] / grid[0]
    x = float(np.clip(xy_px[0], 0.0, image_size[0]))
    y = float(np.clip(xy_px[1], 0.0, image_size[1]))
    r, c = int(cell[0]), int(cell[1])
    gaps = []
    if c > 0:
        gaps.append(x - c * cw)
    if c < grid[1] - 1:
        gaps.append((c + 1) * cw - x)
    if r > 0:
        gaps.append(y - r * ch)
    if r < grid[0] - 1:
        gaps.append((r + 1) * ch - y)
    return float(min(gaps)) if gaps else float("inf")


def detections(pred: np.ndarray, threshold: float, image_size: tuple[int, int], above: bool = True):
    """Cells of one grid ``(R, C, 5)`` above (or, ``above=False``, in ``(CANDIDATE_FLOOR, threshold]``)
    the threshold: ``(cells (n, 2), xy_px (n, 2), distance_m (n,), score (n,))``."""
    rows, cols = pred.shape[:2]
    cw, ch = image_size[0] / cols, image_size[1] / rows
    conf = pred[..., 0]
    sel = conf > threshold if above else (conf > CANDIDATE_FLOOR) & (conf <= threshold)
    r, c = np.nonzero(sel)
    p = pred[r, c]
    xy = np.stack([(c + p[:, 1]) * cw, (r + p[:, 2]) * ch], -1)
    return np.stack([r, c], -1), xy, p[:, 3].astype(np.float64), p[:, 0].astype(np.float64)


def classify(target: np.ndarray, pred: np.ndarray, threshold: float, gate_xy: np.ndarray, gate_d: np.ndarray,
             gate_corners: np.ndarray, image_size: tuple[int, int], candidates=(), sources=None) -> list[dict]:
    """Every false negative and false positive cell of one image, with its cause (module docstring).

    ``target``, ``pred``: ``(R, C, 5)`` grids; ``gate_xy (G, 2)``, ``gate_d (G,)``, ``gate_corners
    (G, 4, 2)``: the labelled gates (all of them, those losing their cell included); ``candidates``:
    what the detector found but did not put in its grid, dicts ``{"xy_px", "distance_m" (NaN: not
    checked), "score", "why"}`` with ``why`` one of ``"suppressed"``, ``"cell_taken"``, ``"below"``;
    ``sources``: ``(R, C)`` strings, where each detection came from (optional).
    """
    grid = target.shape[:2]
    gate_xy = np.asarray(gate_xy, np.float64).reshape(-1, 2)
    gate_d = np.asarray(gate_d, np.float64).reshape(-1)
    radius = gate_radius_px(gate_corners)
    gcell = cells_of(gate_xy, grid, image_size)
    w, h = image_size
    outside = (gate_xy[:, 0] < -0.5) | (gate_xy[:, 0] > w - 0.5) | (gate_xy[:, 1] < -0.5) | (gate_xy[:, 1] > h - 0.5)
    has_gate = target[..., 0] > 0.5
    # the gate the label keeps in each of its cells: the nearest (encoding's rule)
    winner = np.zeros(len(gate_xy), bool)
    for r, c in zip(*np.nonzero(has_gate)):
        in_cell = np.nonzero((gcell[:, 0] == r) & (gcell[:, 1] == c))[0]
        if len(in_cell):
            winner[in_cell[np.argmin(np.abs(gate_d[in_cell] - target[r, c, 3]))]] = True
    detected = pred[..., 0] > threshold
    cells, xy, dist, _ = detections(pred, threshold, image_size)
    owner = np.array([match(xy[k], dist[k], gate_xy, gate_d, radius) for k in range(len(xy))], int)
    cand_owner = [match(np.asarray(c["xy_px"], np.float64), float(c["distance_m"]), gate_xy, gate_d, radius)
                  for c in candidates]

    def gate_info(g):
        return {"gate_px": [float(v) for v in gate_xy[g]], "gate_distance_m": float(gate_d[g]),
                "outside": bool(outside[g]), "border_px": border_px(gate_xy[g], gcell[g], grid, image_size),
                "gate_radius_px": float(radius[g])}

    out = []
    for r, c in zip(*np.nonzero(has_gate & ~detected)):
        here = set(np.nonzero((gcell[:, 0] == r) & (gcell[:, 1] == c))[0].tolist())
        g = next((k for k in here if winner[k]), min(here) if here else -1)
        rec = {"kind": "fn", "cell": [int(r), int(c)], **(gate_info(g) if g >= 0 else {})}
        elsewhere = [k for k in range(len(xy)) if owner[k] in here]
        if elsewhere:
            k = min(elsewhere, key=lambda k: np.linalg.norm(xy[k] - gate_xy[owner[k]]))
            rec.update(cause="neighbour", det_cell=[int(v) for v in cells[k]], det_px=[float(v) for v in xy[k]],
                       error_px=float(np.linalg.norm(xy[k] - gate_xy[owner[k]])),
                       source=None if sources is None else str(sources[tuple(cells[k])]))
        else:
            mine = [i for i, o in enumerate(cand_owner) if o in here]
            whys = {candidates[i]["why"]: i for i in sorted(mine, key=lambda i: candidates[i]["score"])}
            cause = next((w for w in ("suppressed", "cell_taken", "below") if w in whys), "missed")
            rec["cause"] = cause
            if cause != "missed":
                cand = candidates[whys[cause]]
                rec.update(score=float(cand["score"]), error_px=float(np.linalg.norm(
                    np.asarray(cand["xy_px"]) - gate_xy[cand_owner[whys[cause]]])))
        out.append(rec)
    for k in range(len(xy)):
        r, c = (int(v) for v in cells[k])
        if has_gate[r, c]:
            continue
        g = owner[k]
        rec = {"kind": "fp", "cell": [r, c], "det_px": [float(v) for v in xy[k]], "det_distance_m": float(dist[k]),
               "source": None if sources is None else str(sources[r, c])}
        if g < 0:
            rec["cause"] = "unmatched"
            if len(gate_xy):
                near = np.linalg.norm(gate_xy - xy[k][None], axis=-1) / radius
                j = int(np.argmin(near))
                rec.update(nearest_gate_px=float(near[j] * radius[j]), far_off_distance=bool(near[j] <= 1.0))
        else:
            rec.update(gate_info(g), error_px=float(np.linalg.norm(xy[k] - gate_xy[g])))
            gr, gc = (int(v) for v in gcell[g])
            if not winner[g]:
                rec["cause"] = "two_in_cell"
            elif detected[gr, gc]:
                rec["cause"] = "duplicate"
            else:
                rec["cause"] = "neighbour"
        out.append(rec)
    return out


def fused_candidates(pred: np.ndarray, threshold: float, image_size: tuple[int, int], peaks, unexplained,
                     placed_px: np.ndarray) -> list[dict]:
    """What the fused corner detector found in one image but left out of its grid ``pred``: its
    centre peaks (``decode.Centres``) below the threshold, explained by a corner gate or losing
    their cell, and the corner gates (centres ``placed_px (k, 2)``) losing their cell."""
    grid = pred.shape[:2]
    cw, ch = image_size[0] / grid[1], image_size[1] / grid[0]

    def in_grid(p):
        (r, c), = cells_of(p, grid, image_size)
        cell = pred[r, c]
        xy = np.array([(c + cell[1]) * cw, (r + cell[2]) * ch])
        return cell[0] > threshold and np.linalg.norm(xy - p) < 1e-2

    out = []
    if peaks is not None:
        for k in range(len(peaks.score)):
            p = peaks.xy_px[k]
            if peaks.score[k] <= threshold:
                why = "below"
            elif unexplained is not None and not unexplained[k]:
                why = "suppressed"
            elif in_grid(p):
                continue
            else:
                why = "cell_taken"
            out.append({"xy_px": p, "distance_m": float(peaks.distance_m[k]), "score": float(peaks.score[k]),
                        "why": why})
    for p in np.asarray(placed_px).reshape(-1, 2):
        if not in_grid(p):
            out.append({"xy_px": p, "distance_m": float("nan"), "score": 1.0, "why": "cell_taken"})
    return out


def run_fused(det, images: np.ndarray, threshold: float, chunk: int = 64):
    """``(pred (N, R, C, 5), candidates per image, sources (N, R, C), pieces)`` of a corner-family
    detector, through the pieces its ``predict`` runs (``gatejax.detectors.corners.detector``);
    ``pieces``: per image ``(poses, peaks)``, its solved corner gates (``Fusion.poses``) and its
    centre peaks (``decode.Centres``, None without the centre head), for :func:`rebuild`."""
    import jax.numpy as jnp

    from gatejax.detectors import fusion
    from gatejax.detectors.base import batched
    from gatejax.detectors.corners import decode as D
    from gatejax.detectors.corners.detector import _apply_u8

    config = det.config
    centres = bool(config.centre_head)
    preds, cands, sources, pieces = [], [], [], []
    for s in range(0, len(images), chunk):
        outs = batched(lambda x: _apply_u8(det.variables, jnp.asarray(x), config.arch), images[s:s + chunk])
        found = [D.decode(o, config.stride, threshold=config.peak_threshold, max_peaks=config.max_peaks) for o in outs]
        peaks = fusion.centre_peaks(outs, config.stride, config.max_peaks) if centres else None
        f = fusion.fuse(found, det.camera, det.grid, det.image_size, det.settings["min_corners"],
                        "centres" if centres else "none", centres=peaks, support=det.settings.get("support", 0))
        _, fused = fusion.combine(f, threshold)
        preds.append(fused)
        src = np.where(f.has, "corners", np.where(fused[..., 0] > threshold, "centres", "")).astype(object)
        for j in range(len(outs)):
            centre_px, _, present = f.placed[j]
            for r, c in zip(*np.nonzero(f.has[j])):  # the corner gate a cell holds, by its centre: its corners
                cell = fused[j, r, c]
                xy = np.array([(c + cell[1]) * det.image_size[0] / det.grid[1],
                               (r + cell[2]) * det.image_size[1] / det.grid[0]])
                k = int(np.argmin(np.linalg.norm(centre_px - xy[None], axis=-1)))
                src[j, r, c] = f"corners{int(present[k].sum())}"
        sources.append(src)
        for j in range(len(outs)):
            cands.append(fused_candidates(fused[j], threshold, det.image_size, peaks[j] if centres else None,
                                          f.unexplained[j] if centres else None, f.placed[j][0]))
            pieces.append((f.poses[j], peaks[j] if centres else None))
    return np.concatenate(preds), cands, np.concatenate(sources), pieces


def best_peaks(pose: dict, peaks) -> tuple[np.ndarray, np.ndarray]:
    """``(score (k,), xy_px (k, 2))`` of the strongest centre peak each corner gate of one image
    explains (``gates.explained_points``: in the box of its pose, at a similar distance); score -1: none."""
    from gatejax.detectors.corners import gates as cg

    n = len(pose["distance_m"])
    score, xy = np.full(n, -1.0), np.zeros((n, 2))
    for k in range(n if peaks is not None else 0):
        ex = cg.explained_points(peaks.xy_px, peaks.distance_m, cg.box_quads(pose["box_px"][k:k + 1]),
                                 pose["distance_m"][k:k + 1])
        if ex.any():
            i = int(np.argmax(np.where(ex, peaks.score, -np.inf)))
            score[k], xy[k] = peaks.score[i], peaks.xy_px[i]
    return score, xy


def rebuild(pose: dict, peaks, grid: tuple[int, int], image_size: tuple[int, int], threshold: float,
            keep: np.ndarray | None = None, move: np.ndarray | None = None,
            border: tuple[float, float] | None = None) -> np.ndarray:
    """One image's fused grid ``(R, C, 5)`` under a decoding variant (detected cells as
    ``fusion.combine`` gives them when no variant is asked; the cells below the threshold are 0).

    ``keep (k,)``: which corner gates to keep (the others' centre peaks are then no longer
    explained away); ``move (k,)``: corner gates put at the centre peak they explain (its pixel;
    their distance and yaw kept); ``border = (margin_px, threshold_b)``: centre peaks within
    ``margin_px`` of the image's edge count above ``threshold_b`` instead of ``threshold``.
    """
    from gatejax.detectors.corners import gates as cg

    n = len(pose["distance_m"])
    keep = np.ones(n, bool) if keep is None else np.asarray(keep, bool)
    xy = np.asarray(pose["center_px"], np.float64).reshape(-1, 2).copy()
    if move is not None and np.any(move):
        xy[move] = best_peaks(pose, peaks)[1][move]
    d, yaw = pose["distance_m"][keep], pose["yaw_rad"][keep]
    corner = cg.grid(xy[keep], d, yaw, np.ones(len(d)), grid, image_size)
    if peaks is None or len(peaks.score) == 0:
        return corner
    left = ~cg.explained_points(peaks.xy_px, peaks.distance_m, cg.box_quads(pose["box_px"][keep]), d) \
        if keep.any() else np.ones(len(peaks.score), bool)
    thr = np.full(len(peaks.score), float(threshold))
    if border is not None:
        margin, t_b = border
        p = peaks.xy_px
        near = (p[:, 0] < margin) | (p[:, 0] > image_size[0] - 1 - margin) | (p[:, 1] < margin) \
            | (p[:, 1] > image_size[1] - 1 - margin)
        thr = np.where(near, t_b, thr)
    k = left & (peaks.score > thr)
    centre = cg.grid(peaks.xy_px[k], peaks.distance_m[k], peaks.yaw_rad[k], np.ones(int(k.sum())), grid, image_size,
                     strongest=True)
    return np.where((corner[..., 0] > 0.5)[..., None], corner, centre)


def variants(pieces: list, grid: tuple[int, int], image_size: tuple[int, int], threshold: float) -> dict:
    """The decoding variants tried, each as a function of one image's ``(pose, peaks)`` -> grid:
    the threshold itself, a border threshold for the centre peaks, corner gates of two corners
    kept only when a centre peak corroborates them, and corner gates of two (or three) corners
    moved to the centre peak they explain."""
    out = {}
    for t in (0.4, threshold, 0.5):
        out[f"centre threshold {t:g}"] = lambda pp, t=t: rebuild(*pp, grid, image_size, t)
    for margin in (1.0, 3.0):
        for t_b in (0.3, 0.35, 0.4):
            out[f"border peaks (<= {margin:g} px from the edge) above {t_b:g}"] = \
                lambda pp, b=(margin, t_b): rebuild(*pp, grid, image_size, threshold, border=b)
    for t in (0.4, threshold):
        for s in (0.1, 0.3):
            def drop(pp, s=s, t=t):
                score, _ = best_peaks(*pp)
                return rebuild(*pp, grid, image_size, t, keep=~((pp[0]["corners"] == 2) & (score <= s)))
            out[f"two-corner gates only with a centre peak > {s:g}, threshold {t:g}"] = drop
    for n in ((2,), (2, 3)):
        for s in (0.45, 0.6):
            def move(pp, n=n, s=s):
                score, _ = best_peaks(*pp)
                return rebuild(*pp, grid, image_size, threshold, move=np.isin(pp[0]["corners"], n) & (score > s))
            out[f"{'/'.join(map(str, n))}-corner gates at their centre peak > {s:g}"] = move
    return out


def gate_cells(target: np.ndarray, pred: np.ndarray, threshold: float, gate_xy: list, gate_d: list,
               visible: list, image_size: tuple[int, int]) -> dict:
    """Recall of the gate cells whose label's centre projects inside / outside the image (by the
    gate's visible corners, 0-4), and the share of labelled centres within 0.5 / 1 / 2 px of an inner
    cell border beside that of centres spread uniformly. ``gate_xy``, ``gate_d``, ``visible``: per
    image, its gates' centres ``(G, 2)``, distances ``(G,)`` and corner visibility ``(G, 4)``."""
    grid = target.shape[1:3]
    w, h = image_size
    cw, ch = w / grid[1], h / grid[0]
    hit = {False: Counter(), True: Counter()}
    cells = {False: Counter(), True: Counter()}
    gaps = []
    for j, (xy, d, vis) in enumerate(zip(gate_xy, gate_d, visible)):
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        for g, (r, c) in enumerate(cells_of(xy, grid, image_size)):
            x, y = np.clip(xy[g, 0], 0, w), np.clip(xy[g, 1], 0, h)
            gaps.append(min([abs(x - k * cw) for k in range(1, grid[1])]
                            + [abs(y - k * ch) for k in range(1, grid[0])]))
            if not (target[j, r, c, 0] > 0.5 and abs(target[j, r, c, 3] - d[g]) < 1e-4):
                continue  # the cell's label is another gate's
            out = bool((xy[g, 0] < -0.5) | (xy[g, 0] > w - 0.5) | (xy[g, 1] < -0.5) | (xy[g, 1] > h - 0.5))
            n = int(np.sum(vis[g]))
            cells[out][n] += 1
            hit[out][n] += int(pred[j, r, c, 0] > threshold)
    gaps = np.asarray(gaps)
    out = {}
    for where, key in ((False, "inside"), (True, "outside")):
        n = sum(cells[where].values())
        out[key] = {"cells": n, "recall": sum(hit[where].values()) / max(n, 1),
                    "by_visible_corners": {v: {"cells": cells[where][v], "recall": hit[where][v] / cells[where][v]}
                                           for v in range(5) if cells[where][v]}}
    out["near_border"] = {f"{t:g}": {"labels": float(np.mean(gaps < t)) if len(gaps) else float("nan"),
                                     "uniform": 1 - (1 - 2 * t * (grid[1] - 1) / w) * (1 - 2 * t * (grid[0] - 1) / h)}
                          for t in (0.5, 1.0, 2.0)}
    return out


def tally(records: list[dict], scenes: list[str], labels: list[str]) -> dict:
    """Counts per ``kind/cause`` and scene label (``all`` too)."""
    table = {}
    for kind, causes in (("fn", FN_CAUSES), ("fp", FP_CAUSES)):
        for cause in causes:
            row = Counter(s for r, s in zip(records, scenes) if r["kind"] == kind and r["cause"] == cause)
            table[f"{kind}/{cause}"] = {"all": sum(row.values()), **{lab: row.get(lab, 0) for lab in labels}}
    return table


def oracle(counts: dict, table: dict) -> dict:
    """P / R were each cause's cells right: a neighbour pair turns one FN and one FP into a TP, a
    duplicate or unmatched FP goes, an FN of another cause becomes a TP."""
    tp, fp, fn = counts["tp"], counts["fp"], counts["fn"]
    out = {}
    for key, row in table.items():
        n = row["all"]
        kind, cause = key.split("/")
        if kind == "fn":
            t, p, f = tp + n, fp - (n if cause == "neighbour" else 0), fn - n
        else:
            t, p, f = tp + (n if cause == "neighbour" else 0), fp - n, fn - (n if cause == "neighbour" else 0)
        out[key] = {"precision": t / max(t + p, 1), "recall": t / max(t + f, 1)}
    return out


@cli.guard
def main(argv=None) -> int:
    ap = cli.Parser(prog="python -m benchmarks.detector_errors", description=__doc__.split("\n\n")[0],
                    formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
                    epilog=__doc__.split("\n\n", 1)[1])
    cli.add_model_argument(ap, default="corners-centres-synth10k")
    ap.add_argument("--data", type=Path, default=Path("data/synth10k-s0"), help="dataset (default data/synth10k-s0)")
    ap.add_argument("--split", default="val", choices=("train", "val", "test", "all"))
    ap.add_argument("--threshold", type=float, default=None, help="detection threshold (default: the model's own)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N images of the split")
    ap.add_argument("--json", type=Path, default=None,
                    help="write every record here (default runs/eval/detector_errors-MODEL-SPLIT.json)")
    ap.add_argument("--variants", action="store_true",
                    help="also score the decoding variants tried (corner families with the centre head): "
                         "the threshold, a border threshold, two-corner gates only when corroborated, moved gates")
    args = ap.parse_args(argv)
    if args.threshold is not None and not 0.0 < args.threshold < 1.0:
        raise cli.UsageError(f"--threshold must be in (0, 1), got {args.threshold}")
    if args.limit is not None and args.limit < 1:
        raise cli.UsageError(f"--limit must be >= 1, got {args.limit}")
    if not args.data.is_dir():
        raise cli.UsageError(f"--data {args.data} does not exist")
    if args.json is not None and args.json.is_dir():
        raise cli.UsageError(f"--json {args.json} is a folder; give the file to write")

    from gatejax import detectors
    from gatejax.data import splits
    from gatejax.detectors import metrics, scoring
    from gatejax.training.storage import clean_json

    det = detectors.load(args.model, args.threshold)
    thr = det.threshold
    data = splits.load_data(args.data, det.image_size, need_train=False)
    idx = scoring.split_indices(data, args.split)[:args.limit]
    ds = data.ds
    target = scoring.targets(data, idx, det.grid, det.image_size)
    if args.variants and det.family != "corners-centres":
        raise cli.UsageError(f"--variants needs a corners-centres detector, {args.model} is {det.family}")
    pieces = None
    if det.family in ("corners", "corners-centres"):
        pred, cands, sources, pieces = run_fused(det, ds.images[idx], thr)
    else:
        pred, _, _ = scoring.predict_split(det, data, idx, thr)
        sources = None
        cands = []
        for p in pred:
            _, xy, d, score = detections(p, thr, det.image_size, above=False)
            cands.append([{"xy_px": xy[k], "distance_m": d[k], "score": score[k], "why": "below"}
                          for k in range(len(d))])
    scene = np.asarray(ds.scene[idx]).astype(str)
    found = metrics.evaluate(pred, target, scene, thr)
    records, rec_scene = [], []
    for j, i in enumerate(idx):
        m = ds.mask[i]
        recs = classify(target[j], pred[j], thr, ds.center_px[i][m], ds.distance_m[i][m], ds.corners_px[i][m],
                        det.image_size, cands[j], None if sources is None else sources[j])
        for r in recs:
            r["image"] = int(i)
            r["scene"] = scene[j]
        records += recs
        rec_scene += [scene[j]] * len(recs)
    labels = metrics.label_order(scene)
    table = tally(records, rec_scene, labels)
    o = found["overall"]
    print(f"{det.describe()}; {args.data} {args.split}, {len(idx)} images")
    print(f"all labels: P {o['precision']:.3f} R {o['recall']:.3f} (TP {o['tp']}, FP {o['fp']}, FN {o['fn']})")
    print("| cause | all | " + " | ".join(labels) + " | oracle P | oracle R |")
    print("|---|---:|" + "---:|" * len(labels) + "---:|---:|")
    ora = oracle(o, table)
    for kind, title in (("fn", "FN"), ("fp", "FP")):
        for key in (k for k in table if k.startswith(kind + "/")):
            row = table[key]
            print(f"| {title} {key.split('/')[1]} | {row['all']} | " + " | ".join(str(row[lab]) for lab in labels)
                  + f" | {ora[key]['precision']:.3f} | {ora[key]['recall']:.3f} |")
    print("| TP / FP / FN of the label | | " + " | ".join(
        f"{found['labels'][lab]['tp']} / {found['labels'][lab]['fp']} / {found['labels'][lab]['fn']}" for lab in labels)
        + " | | |")
    print("| P / R of the label | | " + " | ".join(
        f"{found['labels'][lab]['precision']:.2f} / {found['labels'][lab]['recall']:.2f}" for lab in labels) + " | | |")
    details = {}
    for key in table:
        kind, cause = key.split("/")
        sel = [r for r in records if r["kind"] == kind and r["cause"] == cause]
        if not sel:
            continue
        d = {"n": len(sel), "outside": sum(bool(r.get("outside")) for r in sel)}
        for name in ("border_px", "error_px", "score", "gate_distance_m"):
            v = np.array([r[name] for r in sel if r.get(name) is not None and np.isfinite(r[name])])
            if len(v):
                d[name] = {"median": float(np.median(v)), "p10": float(np.percentile(v, 10)),
                           "p90": float(np.percentile(v, 90))}
        if sources is not None:
            d["sources"] = dict(Counter(str(r.get("source")) for r in sel))
        if cause == "unmatched":
            d["far_off_distance"] = sum(bool(r.get("far_off_distance")) for r in sel)
        details[key] = d
        extra = ", ".join(f"{n} median {d[n]['median']:.1f} (p10 {d[n]['p10']:.1f}, p90 {d[n]['p90']:.1f})"
                          for n in ("border_px", "error_px", "score", "gate_distance_m") if n in d)
        print(f"{key}: {d['n']}, centre outside the image {d['outside']}"
              + (f", {extra}" if extra else "") + (f", sources {d['sources']}" if "sources" in d else "")
              + (f", a gate near in the image at another distance {d['far_off_distance']}" if "far_off_distance" in d
                 else ""))
    m = [ds.mask[i] for i in idx]
    cells = gate_cells(target, pred, thr, [ds.center_px[i][k] for i, k in zip(idx, m)],
                       [ds.distance_m[i][k] for i, k in zip(idx, m)], [ds.corner_visible[i][k] for i, k in zip(idx, m)],
                       det.image_size)
    for key in ("inside", "outside"):
        c = cells[key]
        print(f"gate cells whose centre projects {key} the image: {c['cells']}, recall {c['recall']:.3f}; by visible "
              "corners " + ", ".join(f"{v}: {b['cells']} at {b['recall']:.2f}"
                                     for v, b in c["by_visible_corners"].items()))
    print("labelled centres near an inner cell border: " + ", ".join(
        f"within {t} px {b['labels']:.3f} (uniform {b['uniform']:.3f})" for t, b in cells["near_border"].items()))
    tried = {}
    if args.variants:
        print("\n| decoding variant | P | R | min | TP / FP / FN | partial P / R | close P / R |\n"
              "|---|---:|---:|---:|---:|---|---|")
        for name, fn in variants(pieces, det.grid, det.image_size, thr).items():
            v = metrics.evaluate(np.stack([fn(pp) for pp in pieces]), target, scene, thr)
            vo, vl = v["overall"], v["labels"]
            tried[name] = {"overall": vo, "labels": vl}
            print(f"| {name} | {vo['precision']:.3f} | {vo['recall']:.3f} | {min(vo['precision'], vo['recall']):.3f} | "
                  f"{vo['tp']} / {vo['fp']} / {vo['fn']} | "
                  + " | ".join(f"{vl[lab]['precision']:.3f} / {vl[lab]['recall']:.3f}" if lab in vl else "-"
                               for lab in ("partial", "close")) + " |")
    out = args.json or Path("runs") / "eval" / f"detector_errors-{Path(det.name).name}-{args.split}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(clean_json({
        "model": det.name, "data": str(args.data), "split": args.split, "images": len(idx), "threshold": thr,
        "overall": o, "labels": found["labels"], "table": table, "oracle": ora, "details": details,
        "gate_cells": cells, "variants": tried, "records": records}), indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
