"""Ego-motion training on several sequences: the stacks of sequences put end to end stay within
each, the data fingerprint covers the set, one sequence trains on the same batches as the
one-sequence code did, and ``train_egomotion --data A,B`` / ``--train-tracks`` / ``--train-seeds``.

The train step is replaced by one that records its batches (nothing compiles): what is checked
here is which stacks the driver feeds it."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from experiments import train_egomotion
from gatejax.data import batching, tum
from gatejax.egomotion import driver as D
from gatejax.egomotion import sequences as S
from gatejax.egomotion import train as ET

FRAMES = (12, 9)  # 7 and 4 stacks
CONFIG = ET.EgoConfig(input_size=32, width=0.125, batch_size=4)


def fake_sequence(seed: int, frames: int) -> S.Sequence:
    """Random grey 48 x 64 frames on a random wobbly flight (the targets differ per frame)."""
    rng = np.random.default_rng(seed)
    position = np.cumsum(rng.normal([0.2, 0.0, 0.0], 0.05, (frames, 3)), 0)
    quat = S.quaternion_of_rotation(S.rotation_matrix(rng.uniform(-0.3, 0.3, (frames, 3))))
    grey = rng.integers(0, 256, (frames, 48, 64), np.uint8)
    return S.Sequence(np.arange(frames) / 30.0, position, quat, grey)


@pytest.fixture(scope="module")
def seqs():
    return [fake_sequence(seed, n) for seed, n in zip((1, 2), FRAMES)]


@pytest.fixture(scope="module")
def parts(seqs):
    return [D.make_samples(seq, CONFIG) for seq in seqs]


@pytest.fixture
def recorded(monkeypatch):
    """The batches every train step gets (the step only counts)."""
    seen = []

    def step(state, batch):
        seen.append({k: np.array(v) for k, v in batch.items()})
        return state.replace(step=state.step + 1), {"loss": float(np.abs(batch["target_m"]).sum())}

    monkeypatch.setattr(ET, "train_step", step)
    return seen


def eq1(seq: S.Sequence, frame: int) -> np.ndarray:
    R = S.rotation_of_quaternion(seq.quat_xyzw)
    return R[frame - 1].T @ (seq.position_m[frame] - seq.position_m[frame - 1])


def test_stacks_stay_within_each_sequence(seqs, parts):
    a, b = parts
    both = D.concat_samples([a, b])
    assert both.starts == (0, 12) and len(both.grey) == 21 and both.target_m.shape == (20, 3)
    # the stacks ending at b's frames 0..4 would hold a's last frames: none
    np.testing.assert_array_equal(both.ends, np.r_[5:12, 17:21])
    for end in both.ends:
        k, local = (0, end) if end < 12 else (1, end - 12)
        batch = D.batch_of(both, np.array([end]))
        for c in range(S.STACK):  # oldest first, every frame from sequence k
            np.testing.assert_array_equal(batch["grey"][0, ..., c], parts[k].grey[local - 5 + c])
            np.testing.assert_array_equal(batch["edges"][0, ..., c], parts[k].edges[local - 5 + c])
        np.testing.assert_allclose(batch["target_m"][0], eq1(seqs[k], local), atol=1e-6)
    three = D.concat_samples([both, a])  # nested: a's starts carried over
    assert three.starts == (0, 12, 21)
    np.testing.assert_array_equal(three.ends, np.r_[5:12, 17:21, 26:33])
    assert np.isfinite(three.target_m[three.ends - 1]).all()
    with pytest.raises(ValueError, match="no sequences"):
        D.concat_samples([])


def test_fingerprint_covers_every_sequence_and_their_order(seqs, parts):
    a, b = parts
    assert D.concat_samples([a]) is a
    prints = [p.fingerprint for p in (a, b, D.concat_samples([a, b]), D.concat_samples([b, a]),
                                      D.concat_samples([a, a]), D.concat_samples([a, b, a]))]
    assert len(set(prints)) == len(prints)
    assert D.concat_samples([a, b]).fingerprint == D.concat_samples(
        [D.make_samples(seq, CONFIG) for seq in seqs]).fingerprint


def test_one_sequence_trains_on_the_one_sequence_batches(parts, recorded, tmp_path):
    a, b = parts
    D.train(CONFIG, a, tmp_path / "one", steps=5, checkpoint_every=100)
    # the one-sequence code: every stack ending at STACK - 1 .. T - 1, shuffled by (seed, epoch)
    ends = np.arange(S.STACK - 1, len(a.grey))
    per_epoch = len(ends) // CONFIG.batch_size
    assert len(recorded) == 5
    for step, batch in enumerate(recorded):
        epoch, k = divmod(step, per_epoch)
        idx = list(batching.batches(len(ends), CONFIG.batch_size, CONFIG.seed, epoch))[k]
        np.testing.assert_array_equal(batch["grey"], S.stacks(a.grey, ends[idx]))
        np.testing.assert_array_equal(batch["edges"], S.stacks(a.edges, ends[idx]))
        np.testing.assert_array_equal(batch["target_m"], a.target_m[ends[idx] - 1])
    h = hashlib.sha256()  # the one-sequence fingerprint: runs trained before resume
    for x in (a.grey, a.edges, a.target_m):
        h.update(str(x.shape).encode())
        h.update(np.ascontiguousarray(x).tobytes())
    assert a.fingerprint == h.hexdigest()[:16]
    assert json.loads((tmp_path / "one" / "results.json").read_text())["data_fingerprint"] == a.fingerprint
    recorded.clear()
    both = D.concat_samples([a, b])
    D.train(CONFIG, both, tmp_path / "two", steps=4, checkpoint_every=100)
    assert len(recorded) == 4  # 2 epochs of 2 batches of the 11 stacks
    for step, batch in enumerate(recorded):
        idx = list(batching.batches(len(both.ends), CONFIG.batch_size, CONFIG.seed, step // 2))[step % 2]
        np.testing.assert_array_equal(batch["grey"], S.stacks(both.grey, both.ends[idx]))
        assert np.isfinite(batch["target_m"]).all()
    for epoch in (recorded[:2], recorded[2:]):
        seen = [which_stack(parts, batch["grey"][n]) for batch in epoch for n in range(CONFIG.batch_size)]
        # 8 distinct stacks, each one of a sequence's own: more than either holds (7, 4), so from both
        assert len(set(seen)) == 8 and {k for k, _ in seen} == {0, 1}


def which_stack(parts, grey_stack):
    """``(sequence, last frame)`` of the one stack of ``parts`` equal to ``grey_stack`` (S, S, 6)."""
    found = [(k, end) for k, p in enumerate(parts) for end in p.ends
             if np.array_equal(S.stacks(p.grey, np.array([end]))[0], grey_stack)]
    assert len(found) == 1
    return found[0]


def test_script_trains_on_two_folders_and_refuses_other_data(seqs, recorded, tmp_path, capsys):
    folders = []
    for k, seq in enumerate(seqs):
        rgb = np.repeat(seq.frames[..., None], 3, -1)
        folders.append(tum.write_sequence(tmp_path / f"seq{k}", rgb, seq.time_s, seq.position_m, seq.quat_xyzw))
    run = tmp_path / "run"
    common = ["--out", str(run), "--input-size", "32", "--width", "0.125", "--batch-size", "4", "--quiet"]
    assert train_egomotion.main([*common, "--data", ",".join(map(str, folders)), "--steps", "3"]) == 0
    printed = capsys.readouterr().out
    assert f"data: {folders[0]} (12 frames" in printed and f"data: {folders[1]} (9 frames" in printed
    assert "data: 2 sequences, 11 stacks" in printed and "done: 3 steps" in printed
    result = json.loads((run / "results.json").read_text())
    assert [s["path"] for s in result["data"]["sequences"]] == [str(f) for f in folders]
    expected = D.concat_samples([D.make_samples(D.read_sequence(f), CONFIG) for f in folders])
    assert result["data_fingerprint"] == expected.fingerprint and result["stacks"] == 11
    assert train_egomotion.main([*common, "--data", str(folders[0]), "--steps", "4"]) == 2
    assert "data_fingerprint" in capsys.readouterr().err
    assert train_egomotion.main([*common, "--data", str(folders[0]), "--train-seeds", "1"]) == 2
    assert "exclude each other" in capsys.readouterr().err
    assert train_egomotion.main([*common, "--data", f"{folders[0]},{folders[0]}"]) == 2
    assert "twice" in capsys.readouterr().err
    assert train_egomotion.main([*common, "--train-tracks", "eight-train,eight-eval"]) == 2
    assert "evaluation track" in capsys.readouterr().err
    assert train_egomotion.main([*common, "--train-seeds", "0,-1"]) == 2
    assert ">= 0" in capsys.readouterr().err


def test_train_tracks_and_seeds_name_every_pair():
    assert train_egomotion.training_specs(None, None) == [S.TRAIN]
    assert train_egomotion.default_data_dir(S.TRAIN) == Path("data/egomotion-eight-train-5laps-320x240")
    specs = train_egomotion.training_specs(["eight-train", "oval"], [0, 1])
    assert [(s.track, s.seed) for s in specs] == [("eight-train", 0), ("eight-train", 1), ("oval", 0), ("oval", 1)]
    assert all(s.laps == S.TRAIN.laps and s.camera_size == S.TRAIN.camera_size for s in specs)
    dirs = [train_egomotion.default_data_dir(s) for s in specs]
    assert dirs[0] == train_egomotion.default_data_dir(S.TRAIN) and len(set(dirs)) == 4
    assert dirs[3] == Path("data/egomotion-oval-5laps-320x240-seed1")
    assert [s.seed for s in train_egomotion.training_specs(None, [2])] == [2]
