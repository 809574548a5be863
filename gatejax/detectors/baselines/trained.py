"""Table I's measured columns (an edge module: it reads run folders and datasets, and times).

* :func:`jax_latency` / :func:`onnx_latency` -- batch-1 latency of a family on this machine:
  its eval-mode forward pass on one image, jitted (JAX) or exported by GateNet's ONNX route
  and run by ONNX Runtime; the median of ``repeats`` calls after a warm-up. The weights are
  fresh (He-normal): a dense network's time does not depend on their values.
* :func:`find_runs` -- trained run folders by name, ``<arch>-<regime>`` (e.g.
  ``runs/table1/bb-mod-flights``); :func:`score_run` -- a run's best checkpoint
  (``gatejax.detectors.load``) scored on its data's test split by
  :func:`gatejax.detectors.scoring.score`, per scene label.
* :func:`table` -- all of it per family, the document that ``experiments.table1`` prints
  (:func:`gatejax.detectors.baselines.table.format_table`) and writes as JSON.

The family of a run is its checkpoint's ``arch`` (never the folder's name); the regime is the
name with the family's prefix taken off (the whole name when it has none).
"""

from __future__ import annotations

import functools
import statistics
import time
from pathlib import Path
from typing import Any, Callable, Iterable

import jax
import numpy as np

from gatejax.detectors import baselines
from gatejax.detectors.baselines.table import param_rows
from gatejax.detectors.gatenet.config import TrainConfig

WARMUP = 5


def _timed(call: Callable[[], Any], repeats: int) -> dict[str, Any]:
    for _ in range(WARMUP):
        call()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        call()
        times.append(1e3 * (time.perf_counter() - t))
    return {"median_ms": statistics.median(times), "min_ms": min(times), "max_ms": max(times), "repeats": repeats}


def _fresh(arch: str, grid: tuple[int, int], image_size: tuple[int, int]):
    config = TrainConfig(arch=arch, grid=tuple(grid), image_size=tuple(image_size))
    module = baselines.build(arch, config)
    return config, module, baselines.init_variables(module, jax.random.PRNGKey(0), config.image_size)


def _image(image_size: tuple[int, int]) -> np.ndarray:
    w, h = image_size
    return np.random.default_rng(0).random((1, h, w, 3), dtype=np.float32)


def jax_latency(arch: str, grid: tuple[int, int], image_size: tuple[int, int], repeats: int = 50) -> dict[str, Any]:
    """Milliseconds of family ``arch``'s jitted eval-mode forward pass on one ``image_size`` image
    (float input, no resize or decoding): ``{"median_ms", "min_ms", "max_ms", "repeats"}``."""
    _, module, variables = _fresh(arch, grid, image_size)
    fn = jax.jit(functools.partial(baselines.apply_eval, module))
    x = jax.device_put(_image(image_size))
    return _timed(lambda: fn(variables, x).block_until_ready(), repeats)


def onnx_latency(arch: str, grid: tuple[int, int], image_size: tuple[int, int], repeats: int = 50) -> dict[str, Any]:
    """As :func:`jax_latency`, the family exported to ONNX and run by ONNX Runtime (CPU, its
    default threads); ``{"median_ms": None, "skipped": why}`` when the export packages are missing."""
    from gatejax.detectors.baselines import onnx as bonnx
    from gatejax.detectors.gatenet import onnx_export as ox
    from gatejax.detectors.gatenet.export import ExportError

    try:
        for name in ("onnx", "jax2onnx", "onnxruntime"):
            ox.require(name)
    except ExportError as e:
        return {"median_ms": None, "skipped": f"not measured: {e}"}
    config, _, variables = _fresh(arch, grid, image_size)
    sess = ox.session(bonnx.convert(arch, variables, config))
    x = _image(image_size)
    return _timed(lambda: sess.run(None, {"images": x}), repeats)


def arch_of(run: Path) -> str:
    """The family a run folder's checkpoint holds (its config's ``arch``)."""
    from gatejax.detectors.gatenet import checkpoint as ck

    return ck.config_of(ck.read_meta(run), str(run)).arch


def regime_of(name: str, arch: str) -> str:
    """The regime part of a run's name ``<arch>-<regime>`` (``name`` itself without the prefix)."""
    return name[len(arch) + 1:] if name.startswith(arch + "-") and len(name) > len(arch) + 1 else name


def find_runs(root: Path) -> dict[str, Path]:
    """``{name: folder}`` of the run folders directly under ``root`` (those with a ``best`` or
    ``latest`` checkpoint), sorted by name."""
    from gatejax.detectors.gatenet import checkpoint as ck

    return {p.name: p for p in sorted(Path(root).iterdir())
            if p.is_dir() and (ck.checkpoints(p / ck.BEST) or ck.checkpoints(p / ck.LATEST))}


def score_run(name: str, run: Path, data_root: Path | None = None) -> dict[str, Any]:
    """A run's best checkpoint on the test split of its data (``data_root``, default the data
    it was trained on): ``{"arch", "regime", "run", "step", "data", "threshold", "overall",
    "labels"}`` (:func:`gatejax.detectors.scoring.score`'s metrics). Raises
    ``FileNotFoundError`` naming the run when its data is gone."""
    from gatejax import detectors
    from gatejax.data import splits
    from gatejax.detectors.scoring import score

    det = detectors.load(run)
    root = Path(data_root) if data_root is not None else (Path(det.meta["data"]) if det.meta.get("data") else None)
    if root is None or not root.exists():
        raise FileNotFoundError(f"run {run}: its dataset {root} does not exist (here)")
    data = splits.load_data(root, det.image_size, need_train=False)
    found = score(det, data, "test").result
    return {"arch": det.family, "regime": regime_of(name, det.family), "run": str(run), "step": int(det.step),
            "grid": list(det.grid), "image_size": list(det.image_size),
            "data": str(root), "data_changed": det.meta.get("data_fingerprint") not in (None, data.fingerprint),
            "threshold": det.threshold, "overall": found["overall"], "labels": found["labels"]}


def table(runs: dict[str, Path], grid: tuple[int, int] = (3, 4), image_size: tuple[int, int] = (160, 120),
          repeats: int = 50, onnx: bool = True, archs: Iterable[str] | None = None,
          progress: Callable[[Iterable], Iterable] = lambda it: it) -> dict[str, Any]:
    """Table I here: per family (``archs``, default every one) its parameters beside the paper's,
    its batch-1 latencies (:func:`jax_latency`, :func:`onnx_latency` unless ``onnx`` is False),
    and the scores of its trained ``runs`` (``{name: folder}``; :func:`score_run`), families
    without a run with ``runs: []``. ``progress`` wraps the loop over families (a bar)."""
    import os

    archs = list(baselines.ARCHS if archs is None else archs)
    scored = [score_run(name, run) for name, run in runs.items()]
    families = []
    rows = {r["arch"]: r for r in param_rows(grid, image_size, archs)}
    for arch in progress(archs):
        latency = {"jax": jax_latency(arch, grid, image_size, repeats)}
        latency["onnxruntime"] = (onnx_latency(arch, grid, image_size, repeats) if onnx
                                  else {"median_ms": None, "skipped": "not measured (--no-onnx)"})
        families.append({**rows[arch], "latency": latency, "runs": [r for r in scored if r["arch"] == arch]})
    return {"grid": list(grid), "image_size": list(image_size), "load_average": os.getloadavg()[0],
            "latency": {"batch": 1, "repeats": repeats, "warmup": WARMUP,
                        "what": "eval-mode forward pass on one float image (no resize, no decoding)"},
            "families": families}
