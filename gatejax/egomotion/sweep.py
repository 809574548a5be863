"""The paper's ablation as a sweep: grey only against grey + edges, and its Canny-threshold
grid, each a step-limited run scored on one evaluation track (an edge module: run folders,
JSON).

:func:`plan` lists the runs: ``grey-only`` (the grey stream alone; the thresholds do not
matter to it) and ``canny-<lower>-<upper>`` for every pair of :func:`canny_grid` (the
paper's Table 1: lower 50-250, upper 100-300, in steps of 50, lower < upper: 15 pairs),
every other setting the base configuration's. :func:`run` trains each into
``OUT/runs/<name>`` with :func:`gatejax.egomotion.driver.train` (resumable; a finished run
is returned as it is) and evaluates it on the evaluation sequence with
:func:`gatejax.egomotion.driver.evaluate`, the result kept in ``OUT/runs/<name>/eval.json``
with the sequence's fingerprint, so a rerun skips what is done. Layout::

    OUT/runs/<name>/...        the run folder of experiments.train_egomotion, and eval.json
    OUT/eval-sequence/         the evaluation track, rendered once for every run
    OUT/results.json           the plan, every run's metrics, the paper's Table 1 beside
    OUT/results.md             the table
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Callable, Iterable, NamedTuple, Sequence

import numpy as np

from gatejax.egomotion import driver as D
from gatejax.egomotion import report as R
from gatejax.egomotion import sequences as S
from gatejax.egomotion import train as ET
from gatejax.training.storage import clean_json

LOWS, HIGHS = (50, 100, 150, 200, 250), (100, 150, 200, 250, 300)
GREY_ONLY = "grey-only"
EVAL_FILE = "eval.json"


class SweepRun(NamedTuple):
    name: str
    config: ET.EgoConfig


def canny_grid(lows: Iterable[float] = LOWS, highs: Iterable[float] = HIGHS) -> list[tuple[float, float]]:
    """Every ``(lower, upper)`` with ``lower < upper`` (the paper's grid by default)."""
    return [(lo, hi) for lo in lows for hi in highs if lo < hi]


def run_name(config: ET.EgoConfig) -> str:
    if not config.edge_stream:
        return GREY_ONLY
    return f"canny-{config.canny_low:g}-{config.canny_high:g}"


def plan(base: ET.EgoConfig, pairs: Sequence[tuple[float, float]] | None = None, grey_only: bool = True,
         only: Sequence[str] | None = None) -> list[SweepRun]:
    """The runs (module docstring) around ``base``; ``only``: keep these names, in the plan's
    order (ValueError naming an unknown one)."""
    configs = [dataclasses.replace(base, edge_stream=False)] if grey_only else []
    configs += [dataclasses.replace(base, edge_stream=True, canny_low=lo, canny_high=hi)
                for lo, hi in (canny_grid() if pairs is None else pairs)]
    runs = [SweepRun(run_name(c), c) for c in configs]
    if only is not None:
        names = [r.name for r in runs]
        unknown = [n for n in only if n not in names]
        if unknown:
            raise ValueError(f"no run named {', '.join(unknown)} in the plan ({', '.join(names)})")
        runs = [r for r in runs if r.name in set(only)]
    return runs


def fingerprint(seq: S.Sequence) -> str:
    """A short hash of a sequence's frames and poses."""
    h = hashlib.sha256()
    for a in (seq.frames, seq.time_s, seq.position_m, seq.quat_xyzw):
        h.update(str(np.shape(a)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def finished(out: Path, sweep_run: SweepRun, steps: int, eval_fingerprint: str) -> dict[str, Any] | None:
    """The run's evaluation when it is done for these steps and this evaluation sequence."""
    path = Path(out) / "runs" / sweep_run.name / EVAL_FILE
    if not path.is_file():
        return None
    try:
        done = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    if (done.get("steps") != steps or done.get("eval_fingerprint") != eval_fingerprint
            or done.get("config") != sweep_run.config.to_dict()):
        return None
    return done


def run(runs: Sequence[SweepRun], train_seq: S.Sequence, eval_seq: S.Sequence, out: str | Path, steps: int,
        checkpoint_every: int = 250, data: dict[str, Any] | None = None, log: Callable[[str], None] = lambda s: None,
        progress: bool = False, on_run: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """Train and evaluate every run (module docstring); returns one dict per run: ``name``,
    ``config``, ``steps``, ``t_rel_m``, ``rmse_m``, ``rmse_unaligned_m``, ``loss_m``,
    ``ms_per_pose`` and its parts, ``constant`` (the anchor), ``train_wall_s``, ``skipped``
    (already done). ``on_run(name)`` is called before each run is trained (tests stop there)."""
    out = Path(out)
    eval_fp = fingerprint(eval_seq)
    results = []
    for k, r in enumerate(runs):
        done = finished(out, r, steps, eval_fp)
        if done is not None:
            log(f"[{k + 1}/{len(runs)}] {r.name}: done already (t_rel {done['t_rel_m']:.3f} m)")
            results.append({**done, "skipped": True})
            continue
        if on_run is not None:
            on_run(r.name)
        log(f"[{k + 1}/{len(runs)}] {r.name}: training {steps} steps")
        folder = out / "runs" / r.name
        trained = D.train(r.config, D.make_samples(train_seq, r.config), folder, steps, checkpoint_every, log,
                          progress, data=data)
        variables, config, meta = D.load(folder)
        e = D.evaluate(variables, config, eval_seq, meta.get("target_mean_m"))
        keep = {k2: v for k2, v in e.items() if not isinstance(v, np.ndarray) and k2 != "segment_errors_m"}
        done = {"name": r.name, "config": r.config.to_dict(), "steps": steps, "eval_fingerprint": eval_fp,
                "train_wall_s": trained["wall_s"], "param_count": trained["param_count"], **keep}
        (folder / EVAL_FILE).write_text(json.dumps(clean_json(done), indent=1) + "\n")
        log(f"[{k + 1}/{len(runs)}] {r.name}: t_rel {e['t_rel_m']:.3f} m, RMSE {e['rmse_m']:.3f} m")
        results.append({**json.loads(json.dumps(clean_json(done))), "skipped": False})
    return results


def write_results(out: str | Path, runs: Sequence[SweepRun], results: Sequence[dict[str, Any]],
                  info: dict[str, Any]) -> str:
    """Write ``results.json`` and ``results.md``; returns the markdown table."""
    out = Path(out)
    rows = R.ablation_rows(results)
    columns = ("run", "input", "lower", "upper", "t_rel_m", "rmse_m", "loss_m", "paper_t_rel_m", "paper_rmse_m")
    table = R.markdown(rows, columns)
    constant = results[0]["constant"] if results else {}
    doc = {**info, "runs": [r.name for r in runs], "results": list(results), "table": rows,
           "constant_anchor": {k: constant.get(k) for k in ("t_rel_m", "rmse_m", "loss_m")},
           "paper_table1": [{"lower": lo, "upper": hi, "t_rel_m": t, "rmse_m": e}
                            for (lo, hi), (t, e) in R.TABLE1.items()]}
    (out / "results.json").write_text(json.dumps(clean_json(doc), indent=1) + "\n")
    head = (f"Evaluation track: {info.get('eval_data')}; {info.get('steps')} steps per run; constant-motion anchor "
            f"t_rel {constant.get('t_rel_m', float('nan')):.3f} m, RMSE {constant.get('rmse_m', float('nan')):.3f} m.")
    (out / "results.md").write_text(head + "\n\n" + table + "\n")
    return table


def estimate(runs: Sequence[SweepRun], steps: int, step_s: float, eval_poses: int, ms_per_pose: float) -> float:
    """Seconds the plan's runs would take: ``steps`` train steps of ``step_s`` each, and an
    evaluation of ``eval_poses`` poses at ``ms_per_pose`` (the grey-only run, one branch,
    is counted as a whole one)."""
    return len(runs) * (steps * step_s + eval_poses * ms_per_pose / 1e3)


def time_pose(config: ET.EgoConfig, repeats: int = 5) -> float:
    """Milliseconds of the network at batch 1 (:func:`gatejax.egomotion.train.predict`, the
    median of ``repeats`` calls after a compiling one) on fresh weights of ``config``."""
    import time

    import jax.numpy as jnp

    from gatejax.egomotion import model as M

    variables = M.init_variables(config.seed, config.arch)
    x = jnp.zeros(M.input_shape(config.arch), jnp.uint8)
    ET.predict(variables, x, x, config.arch).block_until_ready()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ET.predict(variables, x, x, config.arch).block_until_ready()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))
