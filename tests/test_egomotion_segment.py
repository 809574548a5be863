"""The segment (integrated-drift) loss, batches of windows, fine-tuning (``init_from``) and the
learning-rate schedule of the ego-motion trainer.

The segment term against Eq. 2 integrated by numpy (``sequences.integrate``) on hand-built
trajectories; windows that never cross a sequence's end, and ``segment_length`` 1 giving the
shuffled batches exactly; the rate of each step against optax and inside Adam's update; the
weights ``init_from`` loads; a killed run with every option resuming to the uninterrupted
run's weights; the script's flags. What compiles: the train step at K = 2 on 32 px inputs
(tests/_egomotion_compile.py's options), once; the rest is numpy or a fake step."""

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from experiments import train_egomotion
from gatejax.data import batching, tum
from gatejax.egomotion import driver as D
from gatejax.egomotion import model as M
from gatejax.egomotion import samples as SA
from gatejax.egomotion import sequences as S
from gatejax.egomotion import train as ET
from gatejax.training.storage import CheckpointError, save_variables
from tests._egomotion_compile import fast_compile_patch

FRAMES = (12, 9)  # 7 and 4 stacks
BASE = dict(input_size=32, width=0.125, batch_size=4)
OPTIONS = dict(segment_length=2, loss_segment=0.5, lr_boundaries=(2,), lr_multipliers=(0.1,))
TINY = ["--input-size", "32", "--width", "0.125", "--batch-size", "4"]
SHIPPED = "checkpoints/egomotion-128-w05-eight"  # trained before the options existed
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", autouse=True)
def fast_compile():
    patch = fast_compile_patch()
    yield
    patch.undo()


def fake_sequence(seed: int, frames: int) -> S.Sequence:
    rng = np.random.default_rng(seed)
    position = np.cumsum(rng.normal([0.2, 0.0, 0.0], 0.05, (frames, 3)), 0)
    quat = S.quaternion_of_rotation(S.rotation_matrix(rng.uniform(-0.3, 0.3, (frames, 3))))
    return S.Sequence(np.arange(frames) / 30.0, position, quat, rng.integers(0, 256, (frames, 48, 64), np.uint8))


@pytest.fixture(scope="module")
def seqs():
    return [fake_sequence(seed, n) for seed, n in zip((1, 2), FRAMES)]


@pytest.fixture(scope="module")
def samples(seqs):
    return D.concat_samples([D.make_samples(s, ET.EgoConfig(**BASE)) for s in seqs])


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """An inference checkpoint (a run folder's ``model/``) of other weights than a fresh run's:
    seed 7's, the running means shifted by 0.25."""
    out = tmp_path_factory.mktemp("init") / "src"
    config = ET.EgoConfig(**BASE, seed=7)
    v = M.init_variables(7, config.arch)
    v = {"params": v["params"], "batch_stats": jax.tree_util.tree_map_with_path(
        lambda p, x: x + 0.25 if p[-1].key == "mean" else x, v["batch_stats"])}
    save_variables(out / D.MODEL, v, 5, {"format": D.FORMAT, "config": config.to_dict(), "steps": 5,
                                         "data_fingerprint": "f" * 16})
    return out, v


@pytest.fixture
def recorded(monkeypatch):
    """The batches every train step gets (the step only counts; nothing compiles)."""
    seen = []

    def step(state, batch):
        seen.append({k: np.array(v) for k, v in batch.items()})
        return state.replace(step=state.step + 1), {"loss": 0.0}

    monkeypatch.setattr(ET, "train_step", step)
    return seen


def leaves(tree):
    """Copies (a train step donates its state's buffers)."""
    return [np.array(x) for x in jax.tree_util.tree_leaves(tree)]


def yaw(rad):
    return S.rotation_matrix(np.stack([np.asarray(rad, np.float64), 0 * rad, 0 * rad], -1))


# ----------------------------------------------------------------------------- the segment term


def integrated_drift(position, rotation, pred, k):
    """numpy: per window of ``k`` stacks, Eq. 2 integrated from the window's first pose with the
    predictions and with the truth's own translations; the mean end-point distance / k."""
    target = S.relative_translations(position, rotation)
    out = []
    for a in range(0, len(pred), k):
        est = S.integrate(position[a], rotation[a:a + k], pred[a:a + k])
        true = S.integrate(position[a], rotation[a:a + k], target[a:a + k])
        np.testing.assert_allclose(true[-1], position[a + k], atol=1e-9)  # Eq. 2 gives the truth back
        out.append(np.linalg.norm(est[-1] - true[-1]))
    return np.mean(out) / k


segment_loss = jax.jit(ET.segment_loss, static_argnums=3)  # one compile per shape, not one per operation
eq3 = jax.jit(ET.loss)


def segment(pred, target, rot, k):
    f = lambda x: jnp.asarray(np.asarray(x, np.float32))  # noqa: E731
    return float(segment_loss(f(pred), f(target), f(rot), k))


def test_segment_term_is_eq2s_drift_on_a_square():
    # 1 m forward, then a 90 degree left turn, each step: the flight goes round a square
    n = 8
    heading = np.arange(n + 1) * math.pi / 2
    rotation = yaw(heading)
    position = np.concatenate([[[0.0, 0.0, 1.0]], [0.0, 0.0, 1.0] + np.cumsum(
        np.stack([np.cos(heading[:-1]), np.sin(heading[:-1]), 0 * heading[:-1]], -1), 0)])
    target = S.relative_translations(position, rotation)
    np.testing.assert_allclose(target, np.tile([1.0, 0, 0], (n, 1)), atol=1e-12)
    # a constant forward bias: 10 cm per stack in the body frame, Eq. 3's 0.1 m at every stack
    pred = target + [0.1, 0.0, 0.0]
    assert float(eq3(jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32))) == pytest.approx(0.1)
    for k, drift in ((1, 0.1), (2, 0.1 * math.sqrt(2) / 2), (4, 0.0), (8, 0.0)):
        assert integrated_drift(position, rotation, pred, k) == pytest.approx(drift, abs=1e-12)
        # round the square the bias closes on itself: Eq. 2 ends where the truth does
        assert segment(pred, target, rotation[:-1], k) == pytest.approx(drift, abs=1e-6)
    # a sideways bias that turns with the body still cancels; a world-fixed one does not
    world = np.einsum("tji,j->ti", rotation[:-1], [0.0, 0.05, 0.0])  # R^T of 5 cm along the world's y
    assert segment(target + world, target, rotation[:-1], 4) == pytest.approx(0.05, abs=1e-6)
    assert segment(target + world, target, rotation[:-1], 4) > segment(target + [0, 0.05, 0], target,
                                                                      rotation[:-1], 4) + 0.04


def test_segment_term_against_numpy_on_a_tilted_random_flight():
    rng = np.random.default_rng(3)
    n, k = 24, 6
    rotation = S.rotation_matrix(rng.uniform([-math.pi, -0.8, -0.8], [math.pi, 0.8, 0.8], (n + 1, 3)))
    position = np.cumsum(rng.normal(0.0, 0.3, (n + 1, 3)), 0)
    target = S.relative_translations(position, rotation)
    pred = target + rng.normal(0.0, 0.05, (n, 3))
    assert segment(pred, target, rotation[:-1], k) == pytest.approx(integrated_drift(position, rotation, pred, k),
                                                                   rel=1e-5)
    # K = 1: Eq. 3 (a rotation keeps the norm)
    mean = float(eq3(jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32)))
    assert segment(pred, target, rotation[:-1], 1) == pytest.approx(mean, rel=1e-6)


def test_weight_zero_is_eq3_and_gradients_are_finite():
    rng = np.random.default_rng(4)
    target = jnp.asarray(rng.normal(0.0, 0.2, (8, 3)), jnp.float32)
    rot = jnp.asarray(S.rotation_matrix(rng.uniform(-1, 1, (8, 3))), jnp.float32)

    def objective(pred, w, k):
        return ET.loss(pred, target) + w * ET.segment_loss(pred, target, rot, k)

    value_and_grad = jax.jit(jax.value_and_grad(objective), static_argnums=2)
    pred = target + jnp.asarray(rng.normal(0.0, 0.05, (8, 3)), jnp.float32)
    value, grad = value_and_grad(pred, 0.0, 4)
    assert float(value) == float(eq3(pred, target))
    np.testing.assert_allclose(grad, jax.jit(jax.grad(ET.loss))(pred, target), rtol=1e-6)  # + 0 x its gradient
    # exactly zero error, and a window whose errors cancel: the sqrt(.. + 1e-12) keeps the gradient finite
    v = np.array([0.1, -0.05, 0.02], np.float32)
    r = np.asarray(rot)
    cancel = np.array(target)
    cancel[0] += r[0].T @ v
    cancel[1] -= r[1].T @ v  # world errors v and -v: window 0 of K = 2 closes
    for p in (target, jnp.asarray(cancel)):
        value, grad = value_and_grad(p, 1.0, 2)
        assert np.isfinite(float(value)) and np.isfinite(np.asarray(grad)).all()
    assert segment(cancel[:2], target[:2], rot[:2], 2) < 1e-6 < float(eq3(jnp.asarray(cancel), target))


# ----------------------------------------------------------------------------- batches of windows


def test_windows_stay_within_each_sequence_and_k1_is_the_shuffled_order(samples):
    ends = samples.ends  # frames 5..11 and 17..20
    assert samples.stacks_per_sequence == [7, 4]
    np.testing.assert_array_equal(SA.window_starts(samples, 3), [0, 1, 2, 3, 4, 7, 8])
    for epoch in range(4):
        assert [b.tolist() for b in SA.batches(samples, 4, 1, 0, epoch)] == \
            [b.tolist() for b in batching.batches(len(ends), 4, 0, epoch)]
    seen = set()
    for k, bs in ((2, 4), (4, 4), (2, 8)):
        assert SA.steps_per_epoch(samples, bs, k) == min(len(ends) // bs,
                                                         len(SA.window_starts(samples, k)) // (bs // k))
        for epoch in range(6):
            got = list(SA.batches(samples, bs, k, 5, epoch))
            assert len(got) == SA.steps_per_epoch(samples, bs, k)
            assert [b.tolist() for b in got] == [b.tolist() for b in SA.batches(samples, bs, k, 5, epoch)]
            for b in got:
                frames = ends[b].reshape(-1, k)
                assert (np.diff(frames, axis=1) == 1).all()  # consecutive stacks, oldest first
                assert ((frames < 12).all(1) | (frames >= 17).all(1)).all()  # one sequence each
                starts = b.reshape(-1, k)[:, 0]
                assert len(set(starts.tolist())) == len(starts)
                seen.update((k, s) for s in starts.tolist())
    assert {s for k, s in seen if k == 2} == set(SA.window_starts(samples, 2).tolist())  # every start drawn
    with pytest.raises(ValueError, match="multiple of segment_length"):
        next(SA.batches(samples, 6, 4, 0, 0))
    with pytest.raises(ValueError, match="multiple of segment_length"):
        ET.EgoConfig(**{**BASE, "segment_length": 3})


# ----------------------------------------------------------------------------- rate, init, old configs


def test_the_rate_at_each_step_against_optax():
    schedule = ((3, 0.1), (5, 0.01))
    steps = np.arange(8)
    got = np.asarray(ET.scheduled_rate(jnp.float32(0.01), steps, schedule))
    np.testing.assert_allclose(got, [0.01] * 3 + [0.001] * 2 + [0.0001] * 3, rtol=1e-6)
    ref = optax.piecewise_constant_schedule(0.01, {3: 0.1, 5: 0.1})  # optax's scales are relative to the last
    np.testing.assert_allclose(got, [float(ref(s)) for s in steps], rtol=1e-6)
    assert float(ET.scheduled_rate(jnp.float32(0.01), 100, ())) == pytest.approx(0.01)
    with pytest.raises(ValueError, match="one multiplier per boundary"):
        ET.EgoConfig(lr_boundaries=(3,))
    with pytest.raises(ValueError, match="increasing"):
        ET.EgoConfig(lr_boundaries=(5, 3), lr_multipliers=(0.1, 0.1))
    with pytest.raises(ValueError, match="needs segment_length > 1"):
        ET.EgoConfig(loss_segment=1.0)


def test_old_configs_load_and_write_the_same_dict():
    old = json.loads((ROOT / SHIPPED / "config.json").read_text())
    config = ET.EgoConfig.from_dict(old)
    assert (config.segment_length, config.loss_segment, config.lr_schedule, config.init_from) == (1, 0.0, (), None)
    assert config.to_dict() == old  # an old run's settings compare equal: it resumes
    new = ET.EgoConfig(**BASE, **OPTIONS, init_from="runs/x")
    assert json.loads(json.dumps(new.to_dict()))["lr_boundaries"] == [2]
    assert ET.EgoConfig.from_dict(json.loads(json.dumps(new.to_dict()))) == new


def test_init_from_loads_the_exact_weights_and_refuses_another_network(source):
    folder, v = source
    state, init = D.initial_state(ET.EgoConfig(**BASE, init_from=str(folder)))
    for got, want in zip(leaves(state.variables), leaves(v)):
        np.testing.assert_array_equal(got, want)
    fresh = ET.create_state(ET.EgoConfig(**BASE))
    assert not np.array_equal(np.asarray(state.params["out"]["kernel"]), np.asarray(fresh.params["out"]["kernel"]))
    assert int(state.step) == 0 and all(not np.any(x) for x in leaves(state.opt_state))  # fresh Adam
    assert init["steps"] == 5 and init["config"]["seed"] == 7 and len(init["variables_fingerprint"]) == 16
    with pytest.raises(CheckpointError, match=r"another network \(width: 0.125 -> 0.25\)"):
        D.initial_state(ET.EgoConfig(**{**BASE, "width": 0.25}, init_from=str(folder)))
    with pytest.raises(CheckpointError, match="does not exist"):
        D.initial_state(ET.EgoConfig(**BASE, init_from=str(folder / "missing")))
    # a shipped model, its config written before the options existed
    state, init = D.initial_state(ET.EgoConfig(input_size=128, width=0.5, init_from=SHIPPED))
    meta = json.loads(next((ROOT / SHIPPED / "model").glob("*/meta/metadata")).read_text())
    assert (init["steps"], init["data_fingerprint"]) == (7000, meta["data_fingerprint"]) == (7000, "9b07e5e8763ad81e")
    assert M.param_count(state.params) == 924_083 and int(state.step) == 0


# ----------------------------------------------------------------------------- the compiled step


def test_each_step_updates_at_its_scheduled_rate(samples):
    config = ET.EgoConfig(**BASE, **OPTIONS)
    state = ET.create_state(config)
    batch = D.batch_of(samples, samples.ends[list(SA.batches(samples, 4, 2, 0, 0))[0]])
    b1, b2 = 0.9, 0.999
    largest = []
    for t in range(1, 4):
        before = leaves(state.params)
        state, m = ET.train_step(state, batch)
        rate = 0.01 if t <= 2 else 0.001  # the updates from steps 0, 1 at the base rate, from step 2 on x 0.1
        assert float(m["learning_rate"]) == pytest.approx(rate)
        assert float(m["objective"]) == pytest.approx(float(m["loss"]) + 0.5 * float(m["loss_segment"]), rel=1e-6)
        adam = state.opt_state[0]  # Adam's moments after this update
        for x0, x1, mu, nu in zip(before, leaves(state.params), leaves(adam.mu), leaves(adam.nu)):
            want = -rate * (mu / (1 - b1 ** t)) / (np.sqrt(nu / (1 - b2 ** t)) + ET.ADAM_EPSILON)
            # float32 rounding of x0 + update: a few ulps of the weight
            assert np.all(np.abs((x1 - x0) - want) <= 1e-3 * np.abs(want) + 2 * np.spacing(np.abs(x1) + np.abs(x0)))
            largest.append(np.abs(want).max() / rate)
    assert max(largest) > 0.5  # Adam's steps are of the rate's size: a rate 10 times off would show
    assert np.isfinite([float(v) for v in m.values()]).all()


def test_resume_with_every_option_gives_the_uninterrupted_weights(samples, source, tmp_path):
    config = ET.EgoConfig(**BASE, **OPTIONS, init_from=str(source[0]))
    # the uninterrupted run, stepped here: the source's weights, then the epochs' windows in order
    state = ET.create_state(config, source[1])
    assert SA.steps_per_epoch(samples, 4, 2) == 2
    for step in range(4):
        idx = list(SA.batches(samples, 4, 2, config.seed, step // 2))[step % 2]
        state, _ = ET.train_step(state, D.batch_of(samples, samples.ends[idx]))
    whole = leaves(state.variables)

    class Stop(Exception):
        pass

    def stop(step):
        if step == 3:
            raise Stop

    with pytest.raises(Stop):
        D.train(config, samples, tmp_path / "cut", steps=4, checkpoint_every=2, on_step=stop)
    logs = []
    cut = D.train(config, samples, tmp_path / "cut", steps=4, checkpoint_every=2, log=logs.append)
    assert any("resuming" in s and "step 2" in s for s in logs)
    b, loaded, _ = D.load(tmp_path / "cut")
    for x, y in zip(whole, leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert loaded == config and cut["init"]["path"] == str(source[0]) and cut["init"]["steps"] == 5
    assert not np.array_equal(np.asarray(b["params"]["out"]["kernel"]), source[1]["params"]["out"]["kernel"])
    h = cut["history"][-1]
    assert h["learning_rate"] == pytest.approx((2 * 0.01 + 2 * 0.001) / 4) and "loss_segment" in h
    with pytest.raises(D.ResumeError, match="loss_segment"):
        D.train(ET.EgoConfig(**BASE, **{**OPTIONS, "loss_segment": 1.0}, init_from=str(source[0])), samples,
                tmp_path / "cut", steps=5)


# ----------------------------------------------------------------------------- the script


def test_script_flags_record_the_options_and_refuse_bad_ones(seqs, source, recorded, tmp_path, capsys):
    folders = [tum.write_sequence(tmp_path / f"seq{k}", np.repeat(s.frames[..., None], 3, -1), s.time_s, s.position_m,
                                  s.quat_xyzw) for k, s in enumerate(seqs)]
    run = tmp_path / "run"
    common = ["--out", str(run), "--data", ",".join(map(str, folders)), *TINY, "--quiet", "--steps", "5"]
    assert train_egomotion.main(["--help"]) == 0
    printed = capsys.readouterr().out
    assert all(f in printed for f in ("--segment-length", "--loss-segment", "--init-from", "--lr-boundaries",
                                      "--lr-multipliers"))
    for bad, message in ((["--segment-length", "3"], "multiple of segment_length"),
                         (["--loss-segment", "1"], "needs segment_length > 1"),
                         (["--lr-boundaries", "5"], "one multiplier per boundary"),
                         (["--lr-boundaries", "5,3", "--lr-multipliers", "0.1,0.1"], "increasing"),
                         (["--lr-boundaries", "5", "--lr-multipliers", "-1"], "positive"),
                         (["--init-from", str(tmp_path / "missing")], "does not exist"),
                         (["--init-from", str(source[0]), "--width", "0.25"], "another network")):
        assert train_egomotion.main([*common, *bad]) == 2, bad
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert train_egomotion.main([*common, "--segment-length", "2", "--loss-segment", "0.5", "--init-from",
                                 str(source[0]), "--lr-boundaries", "2", "--lr-multipliers", "0.1"]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["segment_length"] == 2 and config["loss_segment"] == 0.5 and config["init_from"] == str(source[0])
    assert config["lr_boundaries"] == [2] and config["lr_multipliers"] == [0.1]
    result = json.loads((run / "results.json").read_text())
    assert result["init"]["steps"] == 5 and result["config"] == config
    # the driver fed the epochs' windows, each stack with Eq. 1's rotation (the frame before its last)
    samples = D.concat_samples([D.make_samples(D.read_sequence(f), ET.EgoConfig(**BASE)) for f in folders])
    assert len(recorded) == 5 and SA.steps_per_epoch(samples, 4, 2) == 2
    rotations = [S.rotation_of_quaternion(s.quat_xyzw) for s in seqs]
    for step, batch in enumerate(recorded):
        idx = list(SA.batches(samples, 4, 2, 0, step // 2))[step % 2]
        np.testing.assert_array_equal(batch["grey"], S.stacks(samples.grey, samples.ends[idx]))
        for row, end in enumerate(samples.ends[idx]):
            which, local = (0, end) if end < 12 else (1, end - 12)
            np.testing.assert_allclose(batch["rot_w"][row], rotations[which][local - 1], atol=1e-6)
            step_m = seqs[which].position_m[local] - seqs[which].position_m[local - 1]
            np.testing.assert_allclose(batch["rot_w"][row].T @ step_m, batch["target_m"][row], atol=1e-6)
