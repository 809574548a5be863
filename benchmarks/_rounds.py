"""Interleaved rounds of benchmark workers (one subprocess each), shared by the step benchmarks.

Round 1 runs every variant once, round 2 all again, ...: a burst of load from elsewhere on a
shared machine hits them alike. Prints the machine and the load average before, and a line
per worker run.
"""

from __future__ import annotations

import os
import time
from typing import Callable

import numpy as np


def run(names: list[str], rounds: int, spawn: Callable[[str], dict | None], wall_key: str,
        cpu_key: str) -> tuple[dict, tuple[float, ...], tuple[float, ...], dict[str, list[dict]]]:
    """``spawn(name)`` for each name in each round (``None``: skipped, it said why).

    Returns ``(machine, load_before, load_after, {name: [result per round]})``; each worker
    line gives the median of ``result[wall_key]`` and ``result[cpu_key]`` (seconds) in ms."""
    from gatejax import machine as _machine

    machine = _machine.describe()
    load_before = os.getloadavg()
    print(f"machine: {machine['cpu']}, {machine['cores']} cores, jax {machine['jax']}; "
          f"load average {load_before[0]:.1f}", flush=True)
    results: dict[str, list[dict]] = {n: [] for n in names}
    for rnd in range(rounds):
        for n in names:
            t = time.perf_counter()
            res = spawn(n)
            if res:
                results[n].append(res)
                print(f"  round {rnd + 1} {n}: step {1e3 * np.median(res[wall_key]):.0f} ms "
                      f"(cpu {1e3 * np.median(res[cpu_key]):.0f} ms), {time.perf_counter() - t:.0f} s", flush=True)
    return machine, load_before, os.getloadavg(), results


def names(parser, only: str, known, what: str) -> list[str]:
    """The comma list ``only`` as names, each one of ``known`` (else ``parser.error``)."""
    out = [n for n in only.split(",") if n]
    for n in out:
        if n not in known:
            parser.error(f"unknown {what} {n!r} (choose from {', '.join(known)})")
    return out


def spawn_json(module: str, argv: list[str], env: dict[str, str], label: str) -> dict | None:
    """``python -m module *argv`` with ``env`` over this environment, from the repository root:
    its last stdout line that starts with ``{`` as JSON, or ``None`` after printing why
    (``label: skipped (last stderr line)``)."""
    import json
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", module, *argv], env={**os.environ, **env}, capture_output=True,
                          text=True, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        err = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        hint = "; install the bench extra: pip install -e .[bench]" if "ModuleNotFoundError" in err else ""
        print(f"  {label}: skipped ({err}{hint})", flush=True)
        return None
    return json.loads(lines[-1])


def write_json(path: str | None, machine: dict, load_before, load_after, args, rows: dict, raw: dict) -> None:
    """The benchmark's numbers as JSON at ``path`` (nothing when ``None``)."""
    if path:
        import json

        with open(path, "w") as f:
            json.dump({"machine": machine, "load_before": load_before, "load_after": load_after,
                       "args": vars(args), "rows": rows, "raw": raw}, f, indent=1)
