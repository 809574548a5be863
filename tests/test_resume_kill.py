"""A SIGKILL at any moment of a checkpoint write: the readers take the newest complete step,
the next write clears what the killed one left, and a training run killed while it writes
its resume checkpoint resumes to the uninterrupted run's weights (GateNet's command, the
corner driver's rewrite of its last step)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import train as train_cli
from gatejax.detectors.gatenet import checkpoint as ck
from tests import _fast_compile
from tests.test_train_script import ARGS, tiny_dataset, trained_run

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}

# Writes step 3, then writes again (step 6, or step 3 anew for "rewrite") and SIGKILLs itself
# at one moment of that write, leaving on disk what orbax and save_tree leave there then:
#   item     an item finished inside the temporary step folder, the step not committed
#   commit   everything written, killed at the rename that commits the step
#   prune    the new step committed, the old one half removed (its commit record goes first)
#   rewrite  the same step written again: killed at its commit, the old one set aside
KILL_WRITE = r"""
import os, shutil, signal, sys
from pathlib import Path
import numpy as np
from gatejax import checkpoint as ck

directory, stage = Path(sys.argv[1]).absolute(), sys.argv[2]
tree = lambda v: {"w": np.full((16, 16), float(v)), "step": np.asarray(v, np.int32)}
ck.save_tree(directory, tree(3), 3, {"v": 3})
step, value = (3, 30) if stage == "rewrite" else (6, 6)
rename, rmtree, unlink = os.rename, shutil.rmtree, os.unlink
removing = []

def die():
    os.kill(os.getpid(), signal.SIGKILL)

def renaming(src, dst, *a, **k):
    dst = Path(dst)
    if stage == "item" and dst.name == "state" and dst.parent.name.startswith(f"{step}.orbax-checkpoint-tmp"):
        die()
    if stage in ("commit", "rewrite") and dst == directory / str(step):
        die()
    return rename(src, dst, *a, **k)

def removing_tree(path, *a, **k):
    if stage == "prune" and Path(path) == directory / "3":
        removing.append(path)
    return rmtree(path, *a, **k)

def unlinking(path, *a, **k):
    unlink(path, *a, **k)
    if removing:
        die()  # one file of the old step removed

os.rename, shutil.rmtree, os.unlink = renaming, removing_tree, unlinking
ck.save_tree(directory, tree(value), step, {"v": value})
"""

STAGES = {"item": (3, 3), "commit": (3, 3), "prune": (6, 6), "rewrite": (3, 3)}  # stage -> (step, value) read


def _value(directory: Path):
    tree, step = ck.restore_tree(directory, {"w": jax.ShapeDtypeStruct((16, 16), np.float64),
                                             "step": jax.ShapeDtypeStruct((), np.int32)})
    return step, float(np.asarray(tree["w"])[0, 0])


def test_a_write_killed_at_any_stage_leaves_the_previous_or_the_new_checkpoint(tmp_path):
    procs = {stage: subprocess.Popen([sys.executable, "-c", KILL_WRITE, str(tmp_path / stage), stage], cwd=REPO,
                                     env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for stage in STAGES}
    for stage, proc in procs.items():
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == -9, (stage, err[-2000:])
    for stage, (step, value) in STAGES.items():
        d = tmp_path / stage
        found = ck.checkpoints(d)
        assert found and int(found[-1].name) == step, (stage, sorted(os.listdir(d)))
        assert _value(d) == (step, value), stage
        assert json.loads((found[-1] / "meta" / "metadata").read_text()) == {"v": value}, stage
        left = ck.interrupted_writes(d)
        if stage == "prune":
            assert left == ["3"], left  # half removed: orbax still lists it, it is not complete
        else:
            assert [n.split(".")[0] for n in left] == [str(6 if stage != "rewrite" else 3)], (stage, left)
        if stage == "rewrite":
            assert found[-1] == d / ck.PREVIOUS / "3"  # the old step 3, set aside, until the new one commits
        # the next write clears what the killed one left
        ck.save_tree(d, {"w": np.full((16, 16), 9.0), "step": np.asarray(9, np.int32)}, 9, {"v": 9})
        assert sorted(os.listdir(d)) == ["9"], (stage, sorted(os.listdir(d)))
        assert _value(d) == (9, 9.0)


def test_a_rewrite_of_the_same_step_replaces_it_and_leaves_nothing_aside(tmp_path):
    d = tmp_path / "c"
    tree = lambda v: {"w": np.full((16, 16), float(v)), "step": np.asarray(4, np.int32)}  # noqa: E731
    ck.save_tree(d, tree(1), 4, {"v": 1})
    ck.save_tree(d, tree(2), 4, {"v": 2})
    assert sorted(os.listdir(d)) == ["4"] and _value(d) == (4, 2.0)


# experiments.train, SIGKILLed at the rename that commits latest/6 (the end of epoch 2 of 3)
KILL_TRAIN = r"""
import os, signal, sys
from pathlib import Path

rename = os.rename
def renaming(src, dst, *a, **k):
    if Path(dst).parent.name == "latest" and Path(dst).name == "6":
        os.kill(os.getpid(), signal.SIGKILL)
    return rename(src, dst, *a, **k)
os.rename = renaming

from experiments import train as cli
sys.exit(cli.main(sys.argv[1:]))
"""


def test_a_run_killed_while_writing_its_checkpoint_resumes_to_the_uninterrupted_weights(tmp_path_factory, tmp_path,
                                                                                         capsys):
    data, full = tiny_dataset(tmp_path_factory), trained_run(tmp_path_factory)
    out = tmp_path / "run"
    argv = ["--data", str(data), "--out", str(out), *ARGS]
    proc = subprocess.Popen([sys.executable, "-c", KILL_TRAIN, *argv], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    _, err = proc.communicate(timeout=900)
    assert proc.returncode == -9, err[-2000:]
    latest = out / ck.LATEST
    assert ck.checkpoints(latest) == [latest / "3"]  # the previous one, kept: step 6 was not committed
    assert [n.split(".")[0] for n in ck.interrupted_writes(latest)] == ["6"]
    assert (out / ck.LOCK).read_text().strip() == str(proc.pid)  # the killed one's lock file: must not block

    capsys.readouterr()
    assert train_cli.main(argv) == 0  # the same command again
    assert "resuming" in capsys.readouterr().out
    assert sorted(os.listdir(latest)) == ["9"] and not (out / ck.LOCK).exists()
    resumed, expected = ck.read_meta(latest), ck.read_meta(full / ck.LATEST)
    assert [h.get("train") for h in resumed["history"]] == [h.get("train") for h in expected["history"]]
    assert [h["val"] for h in resumed["history"]] == [h["val"] for h in expected["history"]]
    assert resumed["best_epoch"] == expected["best_epoch"] and resumed["epoch"] == 3
    a, _ = ck.restore_checkpoint(latest)
    b, _ = ck.restore_checkpoint(full / ck.LATEST)
    assert int(a.step) == int(b.step) == 9
    for x, y in zip(jax.tree.leaves((a.params, a.batch_stats, a.opt_state)),
                    jax.tree.leaves((b.params, b.batch_stats, b.opt_state))):
        np.testing.assert_array_equal(x, y)
    a_best, _ = ck.restore_checkpoint(out / ck.BEST)
    b_best, _ = ck.restore_checkpoint(full / ck.BEST)
    assert int(a_best.step) == int(b_best.step)
    for x, y in zip(jax.tree.leaves(a_best.params), jax.tree.leaves(b_best.params)):
        np.testing.assert_array_equal(x, y)


class Killed(Exception):
    pass


def test_a_corner_run_interrupted_while_rewriting_its_last_step_resumes(tmp_path_factory, tmp_path, monkeypatch):
    """4 steps, resume checkpoints every 2: latest/4 is written at step 4 and again, finished,
    after the last validation; that rewrite is interrupted at its commit. The old latest/4 was
    set aside and is what the rerun resumes from; it ends with the uninterrupted run's results.
    (The network, data and faster-compiling build of tests/test_corners_script.py: its compiled
    programs are reused.)"""
    from experiments import train_corners
    from gatejax.data import splits, synthetic
    from gatejax.detectors.corners import checkpoint as cck
    from gatejax.detectors.corners import driver

    _fast_compile.patch_corners(monkeypatch)
    _fast_compile.patch_corner_init_drawn(monkeypatch)  # as tests/test_corners_script.py
    root = tmp_path_factory.getbasetemp() / "tiny-corners-64x48"
    if not (root / "test-indices.npy").exists():
        synthetic.generate_dataset(root, samples=24, seed=5, size=(64, 48), workers=1, progress=False)
    config = train_corners.config_from_args(train_corners.build_parser().parse_args(
        ["--data", str(root), "--out", "x", "--steps", "4", "--batch-size", "4", "--image-size", "64x48",
         "--depth", "2", "--width", "4"]))
    data = splits.load_data(root, config.image_size)
    full, part = tmp_path / "full", tmp_path / "part"
    expected = driver.train(config, data, full, 4, 0, 4, checkpoint_every=2)

    commits = []
    rename = os.rename

    def renaming(src, dst, *a, **k):
        if Path(dst) == (part / driver.LATEST / "4").absolute():
            commits.append(dst)
            if len(commits) == 2:
                raise Killed  # the disk as a SIGKILL there leaves it
        return rename(src, dst, *a, **k)

    monkeypatch.setattr(os, "rename", renaming)
    with pytest.raises(Killed):
        driver.train(config, data, part, 4, 0, 4, checkpoint_every=2)
    monkeypatch.setattr(os, "rename", rename)
    latest = part / driver.LATEST
    assert ck.checkpoints(latest) == [latest / ck.PREVIOUS / "4"]
    assert not cck.read_meta(latest)["finished"] and not (part / "results.json").exists()

    messages = []
    again = driver.train(config, data, part, 4, 0, 4, checkpoint_every=2, log=messages.append)
    assert any("resuming" in m and "step 4 of 4" in m for m in messages), messages
    assert sorted(os.listdir(latest)) == ["4"] and cck.read_meta(latest)["finished"]

    def timeless(records):
        return [{k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for r in ck.clean_json(records)]

    assert timeless(again["validations"]) == timeless(expected["validations"])
    assert timeless(again["history"]) == timeless(expected["history"])
    (va, _, sa, _), (vb, _, sb, _) = cck.load(part), cck.load(full)
    assert sa == sb == 4
    for x, y in zip(jax.tree.leaves(va), jax.tree.leaves(vb)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
