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
