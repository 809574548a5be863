"""The sweep on a real Ray cluster on this machine: a head and two worker nodes, one of them killed
mid-run; the results equal the local engine's, every run finishes once, the lost one resumes."""

import csv
import json
import os
import threading
import time
from pathlib import Path

import pytest

# before ray is imported: its nodes and the driver on the loopback address (one machine), no usage statistics
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
ray = pytest.importorskip("ray")
from ray.cluster_utils import Cluster  # noqa: E402

from experiments import sweep  # noqa: E402
from gatejax import cli  # noqa: E402
from gatejax.detectors.gatenet import checkpoint as ck  # noqa: E402
from gatejax.training import ray_engine  # noqa: E402

NODE = {"num_cpus": 1, "object_store_memory": 80 * 2**20, "node_ip_address": "127.0.0.1"}
# three configurations (the base, coord 1, ori 1) for two worker nodes; two conv layers: the engine
# is under test, not the network (a smaller train step to compile, locally and on the nodes)
ARGS = ["--quiet", "--epochs", "2", "--patience", "2", "--batch-size", "16", "--image-size", "80x60",
        "--bn-recalibration-batches", "2", "--lambda-coord", "1,5", "--lambda-dist", "5", "--lambda-ori", "1,5",
        "--grid", "3x4", "--seeds", "0", "--filters", "8,8"]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from gatejax.data import synthetic

    root = tmp_path_factory.mktemp("raydata") / "d"
    synthetic.generate_dataset(root, samples=72, seed=3, size=(80, 60), workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def cluster():
    # a task's oneDNN convolutions sum in an order set by its thread count; Ray gives a task as many
    # threads as CPUs unless OMP_NUM_THREADS is set, so the nodes get the local engine's count
    threads = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = threads or str(len(os.sched_getaffinity(0)))
    c = Cluster(initialize_head=True, enable_token_auth=False,
                head_node_args={**NODE, "num_cpus": 0, "include_dashboard": False})
    workers = [c.add_node(**NODE) for _ in range(2)]
    c.wait_for_nodes()
    try:
        yield c, workers
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()
        if threads is None:
            os.environ.pop("OMP_NUM_THREADS", None)


def _rows(path: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "train_seconds"} for r in csv.DictReader(open(path))]


def _table(path: Path) -> list[str]:
    """results.md without the train-seconds column (timings differ, the metrics must not)."""
    lines, drop = [], None
    for line in path.read_text().splitlines():
        if line.startswith("|"):
            cells = line.split("|")
            if "train s" in [c.strip() for c in cells]:
                drop = [c.strip() for c in cells].index("train s")
            if drop is not None and len(cells) > drop:
                cells = cells[:drop] + cells[drop + 1:]
            line = "|".join(cells)
        lines.append(line)
    return lines


def _node_of(pid: int, workers) -> object | None:
    """The worker node whose raylet started the process ``pid``."""
    try:
        ppid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None
    for node in workers:
        raylets = node.all_processes.get("raylet", [])
        if any(p.process.pid == ppid for p in raylets):
            return node
    return None


def _local_engine(data_root: Path, out: Path) -> None:
    """What ``experiments.sweep`` writes for ARGS with the local engine (its estimate left out)."""
    from gatejax.data import splits
    from gatejax.sweep_report import write_csv, write_markdown, write_plots
    from gatejax.training.machine import describe
    from gatejax.training.sweep import GATENET, build_runs

    _, spec = sweep.parse_args(["--data", str(data_root), "--out", str(out), *ARGS])
    runs, keys = build_runs(spec), list(spec["vary"])
    data = splits.load_data(data_root, runs[0]["config"].image_size)
    results = GATENET.train(runs, {runs[0]["config"].image_size: data}, out, "sequential", lambda s: None,
                            lambda r: None)
    m = describe()
    info = {"data": str(data_root), "n_train": len(data.train), "n_val": len(data.val), "n_test": len(data.test),
            "strategy": "sequential", "machine": f"{m['cpu']} ({m['cores']} cores, {m['backend']})"}
    write_csv(out / "results.csv", results, keys, GATENET)
    write_markdown(out / "results.md", results, spec, info, keys)
    write_plots(out / "plots", results, keys, GATENET)


def test_ray_sweep_survives_a_lost_node_and_equals_the_local_engine(cluster, tiny_data, tmp_path, monkeypatch):
    c, workers = cluster
    monkeypatch.chdir(tmp_path)
    local, remote = tmp_path / "local", tmp_path / "ray"
    _local_engine(tiny_data, local)

    outcome = {}
    thread = threading.Thread(target=lambda: outcome.update(rc=sweep.main(
        ["--data", str(tiny_data), "--out", str(remote), *ARGS, "--engine", "ray", "--address", c.address])))
    thread.start()
    killed = None
    deadline = time.monotonic() + 240
    while killed is None and thread.is_alive() and time.monotonic() < deadline:
        for run in sorted((remote / "runs").glob("*")) if (remote / "runs").is_dir() else []:
            lock = run / ck.LOCK
            if (run / "result.json").exists() or not ck.checkpoints(run / ck.LATEST) or not lock.exists():
                continue  # finished, or not one epoch in yet
            try:
                pid = int(lock.read_text().split()[0])
            except (OSError, ValueError, IndexError):
                continue
            node = _node_of(pid, workers)
            if node is not None:
                c.remove_node(node, allow_graceful=False)  # the node and its worker, mid-run
                killed = (run.name, node)
                break
        time.sleep(0.02)
    thread.join(timeout=300)
    assert not thread.is_alive() and outcome.get("rc") == 0, outcome
    assert killed is not None, "no run was caught mid-run with a checkpoint to kill its node"

    # every run finished once: one result each, the lost one resumed from its folder on the other node
    tasks = json.loads((remote / ray_engine.TASKS).read_text())
    names = [r["name"] for r in csv.DictReader(open(local / "results.csv"))]
    assert sorted(tasks) == sorted(names) and len(names) == 3
    lost, node = killed
    assert tasks[lost]["resumed"] is True and tasks[lost]["node"] != node.node_id
    assert [n for n, t in tasks.items() if t["resumed"]] == [lost]
    meta = ck.read_meta(remote / "runs" / lost / ck.LATEST)
    assert meta["epoch"] == 2 and [h["epoch"] for h in meta["history"]] == [1, 2]

    # the same files with the same numbers as the local engine
    assert _rows(remote / "results.csv") == _rows(local / "results.csv")
    assert _table(remote / "results.md") == _table(local / "results.md")
    plots = sorted(p.name for p in (local / "plots").glob("*.png"))
    assert plots and plots == sorted(p.name for p in (remote / "plots").glob("*.png"))
    for name in plots:
        assert (remote / "plots" / name).read_bytes() == (local / "plots" / name).read_bytes(), name


def test_a_node_that_cannot_see_the_sweep_folder_fails_in_one_line(cluster, tmp_path):
    c, _ = cluster
    ray.init(address=c.address)
    try:
        out = tmp_path / "sw"
        out.mkdir()
        (out / ray_engine.SPEC).write_text("{}\n")
        digest = ray_engine.spec_digest(out)
        (out / ray_engine.SPEC).unlink()  # as a node that does not mount the driver's folder sees it
        task = ray_engine.remote(ray_engine.RayOptions())
        with pytest.raises(Exception) as info:
            ray.get(task.remote("gatenet", {"name": "x"}, str(tmp_path), str(out), digest))
        error = ray_engine.user_error(info.value, "run x")
        assert isinstance(error, cli.UsageError)
        message = str(error)
        assert "cannot see the sweep folder" in message and "same path" in message and "\n" not in message
    finally:
        ray.shutdown()
    with pytest.raises(cli.UsageError, match="no Ray cluster"):
        ray_engine.connect(ray_engine.RayOptions(address="127.0.0.1:1"))
