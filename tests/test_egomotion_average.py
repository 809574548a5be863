"""Weight averaging of ego-motion checkpoints (gatejax.egomotion.average) and
``experiments.average_egomotion``: the mean of variable trees against numpy, BatchNorm
re-estimation against numpy statistics of every BatchNorm layer's input, ``--keep-every``
snapshots (and their resume), and the averaged folder read by ``evaluate_egomotion``'s loader
(``gatejax.egomotion.driver.load``).

Training here uses a fake step that adds 1 to every parameter and 0.5 to every running
statistic (nothing compiles): what is checked is which weights are kept and averaged.
What compiles: the network in training mode at batch 2 (input 32, width 0.125), for the
statistics and for the reference's layer inputs, fast (tests/_egomotion_compile.py's options)."""

import dataclasses
import json

import flax.linen as nn
import jax
import numpy as np
import pytest

from experiments import average_egomotion, train_egomotion
from gatejax.data import tum
from gatejax.egomotion import average as A
from gatejax.egomotion import driver as D
from gatejax.egomotion import model as M
from gatejax.egomotion import sequences as S
from gatejax.egomotion import train as ET
from gatejax.training.storage import save_variables
from tests._egomotion_compile import OPTIONS, fast_compile_patch

CONFIG = ET.EgoConfig(input_size=32, width=0.125, batch_size=2)
ARCH = CONFIG.arch
FRAMES = (12, 9)  # 7 and 4 stacks: 5 batches of 2 an epoch
TINY = ["--input-size", "32", "--width", "0.125", "--batch-size", "2"]


@pytest.fixture(scope="module", autouse=True)
def fast_compile():
    patch = fast_compile_patch()
    patch.setattr(A, "_per_batch_statistics", jax.jit(A.per_batch_statistics, static_argnums=(3,),
                                                      compiler_options=OPTIONS))
    yield
    patch.undo()


def fake_train_step(state, batch):
    bump = lambda d: lambda x: np.asarray(x) + np.float32(d)  # noqa: E731 - numpy: nothing to compile
    return state.replace(step=state.step + 1, params=jax.tree_util.tree_map(bump(1.0), state.params),
                         batch_stats=jax.tree_util.tree_map(bump(0.5), state.batch_stats)), {"loss": 0.0}


@pytest.fixture
def fake_step(monkeypatch):
    monkeypatch.setattr(ET, "train_step", fake_train_step)


def fake_sequence(seed: int, frames: int) -> tuple[S.Sequence, np.ndarray]:
    rng = np.random.default_rng(seed)
    position = np.cumsum(rng.normal([0.2, 0.0, 0.0], 0.05, (frames, 3)), 0)
    quat = S.quaternion_of_rotation(S.rotation_matrix(rng.uniform(-0.3, 0.3, (frames, 3))))
    grey = rng.integers(0, 256, (frames, 48, 64), np.uint8)
    return S.Sequence(np.arange(frames) / 30.0, position, quat, grey), np.repeat(grey[..., None], 3, -1)


@pytest.fixture(scope="module")
def seq_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("avg")
    out = []
    for k, n in enumerate(FRAMES):
        seq, rgb = fake_sequence(k + 1, n)
        out.append(tum.write_sequence(root / f"seq{k}", rgb, seq.time_s, seq.position_m, seq.quat_xyzw))
    return out


def random_variables(seed: int):
    """Random variables near a fresh network's (numpy): He-scaled kernels, small biases and
    BatchNorm shifts, scales near 1 (activations whose mean does not dwarf their spread: Flax's
    float32 variance, mean(x^2) - mean(x)^2, stays accurate), statistics in [0.1, 2]."""
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = path[-1].key
        if name == "kernel":
            x = rng.standard_normal(leaf.shape) * np.sqrt(2 / np.prod(leaf.shape[:-1]))
        elif name == "bias":
            x = rng.normal(0.0, 0.1, leaf.shape)
        else:
            x = rng.uniform(0.8, 1.2, leaf.shape) if name == "scale" else rng.uniform(0.1, 2.0, leaf.shape)
        return x.astype(np.float32)

    return jax.tree_util.tree_map_with_path(draw, dict(M.variable_shapes(ARCH)))


def stepped(x, steps: int, bump: float) -> np.ndarray:
    """``x`` after ``steps`` of the fake step's float32 additions of ``bump``."""
    for _ in range(steps):
        x = x + np.float32(bump)
    return x


def leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


# ----------------------------------------------------------------------------- the mean


def test_mean_of_two_is_elementwise_and_copies_give_the_tree_back():
    a, b = random_variables(1), random_variables(2)
    mean = A.mean_variables([a, b])
    assert jax.tree_util.tree_structure(mean) == jax.tree_util.tree_structure(a)
    for m, x, y in zip(leaves(mean), leaves(a), leaves(b)):
        assert m.dtype == np.float32
        np.testing.assert_array_equal(m, ((x.astype(np.float64) + y) / 2).astype(np.float32))
    assert not np.array_equal(leaves(mean)[0], leaves(a)[0])
    for m, x in zip(leaves(A.mean_variables([a, a, a])), leaves(a)):
        np.testing.assert_array_equal(m, x)
    with pytest.raises(ValueError, match="no variables"):
        A.mean_variables([])
    with pytest.raises(ValueError, match="another structure"):
        A.mean_variables([a, {"params": a["params"]}])
    with pytest.raises(ValueError, match="different shapes"):
        A.mean_variables([{"x": np.zeros(2)}, {"x": np.zeros(3)}])


# ----------------------------------------------------------------------------- BatchNorm statistics


def numpy_statistics(variables, batches):
    """Per BatchNorm layer: each batch's numpy mean and variance (over batch, height, width) of
    the layer's input, the output of the conv before it in training mode, averaged over the
    batches; and the variance pooled over every batch's positions."""
    apply = jax.jit(lambda v, g, e: M.TwoStream(ARCH).apply(
        v, g, e, train=True, mutable=["batch_stats", "intermediates"],
        capture_intermediates=lambda mdl, _: isinstance(mdl, nn.Conv))[1], compiler_options=OPTIONS)
    per_batch = []
    for batch in batches:
        state = apply(variables, batch["grey"], batch["edges"])
        convs = jax.tree_util.tree_flatten_with_path(state["intermediates"])[0]
        # path: (..., the ConvBN block, Conv_0, __call__, 0); its BatchNorm: (..., the block, BatchNorm_0)
        per_batch.append({tuple(k.key for k in path[:-3]): np.asarray(x, np.float64) for path, x in convs})
    out = {}
    for layer in per_batch[0]:
        xs = [b[layer] for b in per_batch]
        pooled = np.concatenate([x.reshape(-1, x.shape[-1]) for x in xs])
        out[layer] = {"mean": np.mean([x.mean((0, 1, 2)) for x in xs], 0),
                      "var": np.mean([x.var((0, 1, 2)) for x in xs], 0), "pooled_var": pooled.var(0),
                      "square": np.mean(np.square(pooled), 0)}
    return out


def test_reestimated_statistics_are_the_batches_own_averaged():
    variables = random_variables(3)
    rng = np.random.default_rng(0)
    shape = M.input_shape(ARCH, 2)
    batches = [{"grey": (rng.integers(0, 256, shape) * scale).astype(np.uint8),  # batch means that differ
                "edges": (rng.random(shape) < 0.1).astype(np.uint8) * 255} for scale in (1.0, 0.3, 0.6)]
    want = numpy_statistics(variables, batches)
    garbage = {"params": variables["params"],  # the running values going in are not used
               "batch_stats": jax.tree_util.tree_map(lambda x: np.full(x.shape, np.nan, np.float32),
                                                     variables["batch_stats"])}
    got, count = A.reestimate(garbage, iter(batches), ARCH)
    assert count == 3
    assert got["params"] is variables["params"]
    stats = jax.tree_util.tree_flatten_with_path(got["batch_stats"])[0]
    layers = {tuple(k.key for k in path[:-2]) for path, _ in stats}
    assert layers == set(want) and len(layers) == 2 * 13 + 3 * 6  # stem + 2 inceptions per stream, 3 fused
    pooled_differs = False
    for path, value in stats:
        layer, name = tuple(k.key for k in path[:-2]), path[-1].key
        assert np.asarray(value).dtype == np.float32
        # float32 against float64: Flax's variance is mean(x^2) - mean(x)^2 in float32, so its error
        # scales with mean(x^2), not with the variance
        tol = 1e-4 * (want[layer]["square"] if name == "var" else np.sqrt(want[layer]["square"])) + 1e-7
        np.testing.assert_array_less(np.abs(np.asarray(value, np.float64) - want[layer][name]), tol)
        if name == "var":
            pooled_differs |= bool(np.any(np.abs(want[layer]["pooled_var"] - want[layer]["var"]) > 10 * tol))
    assert pooled_differs  # the mean of the batches' variances, which the pooled variance would fail
    with pytest.raises(ValueError, match="no batches"):
        A.batch_statistics(variables, [], ARCH)


def test_training_ends_follow_the_training_order():
    from gatejax.data import batching

    ends = A.training_ends(11, 2, 7, 12)  # 5 a epoch: two epochs and two batches of the third
    want = [idx for e in range(3) for idx in batching.batches(11, 2, 7, e)][:12]
    assert len(ends) == 12 and all(np.array_equal(a, b) for a, b in zip(ends, want))
    with pytest.raises(ValueError, match="larger than"):
        A.training_ends(1, 2, 0, 1)


# ----------------------------------------------------------------------------- runs and the script


def train(out, seq_dirs, *extra):
    argv = ["--out", str(out), "--data", ",".join(map(str, seq_dirs)), *TINY, "--quiet", *extra]
    assert train_egomotion.main(argv) == 0


@pytest.fixture(scope="module")
def samples(seq_dirs):
    return D.concat_samples([D.make_samples(D.read_sequence(d), CONFIG) for d in seq_dirs])


@pytest.fixture(scope="module")
def resumed(seq_dirs, samples, tmp_path_factory):
    """A 6-step run keeping every 2nd step, killed after step 5 (its training checkpoint at 3,
    kept steps 2 and 4) and finished by ``train_egomotion --keep-every 2`` from step 3."""
    patch = pytest.MonkeyPatch()
    patch.setattr(ET, "train_step", fake_train_step)
    out = tmp_path_factory.mktemp("runs") / "run"

    def stop(step):
        if step == 5:
            raise KeyboardInterrupt

    try:
        with pytest.raises(KeyboardInterrupt):
            D.train(CONFIG, samples, out, 6, checkpoint_every=3, keep_every=2, on_step=stop,
                    data={"sequences": [{"path": str(d), "spec": None} for d in seq_dirs], "spec": None})
        assert sorted(average_egomotion.inference_checkpoints(out)) == [2, 4]
        written = {s: (out / "kept" / str(s) / str(s) / "_CHECKPOINT_METADATA").read_text() for s in (2, 4)}
        train(out, seq_dirs, "--steps", "6", "--checkpoint-every", "3", "--keep-every", "2")  # from step 3
    finally:
        patch.undo()
    return out, written


def test_keep_every_keeps_each_step_through_a_resume(resumed, samples, tmp_path):
    run, written = resumed
    found = average_egomotion.inference_checkpoints(run)
    assert found == {2: run / "kept" / "2" / "2", 4: run / "kept" / "4" / "4", 6: run / "model" / "6"}
    assert D.checkpoints(run / "kept" / "6")[-1] == run / "kept" / "6" / "6"
    # step 4, trained again after the resume, written again; step 2, before the training checkpoint, not
    assert [(run / "kept" / str(s) / str(s) / "_CHECKPOINT_METADATA").read_text() == written[s] for s in (2, 4)] \
        == [True, False]
    init = leaves(M.init_variables(CONFIG.seed, ARCH)["params"])
    for step, d in (*found.items(), (6, run / "kept" / "6")):
        variables, config, meta = D.load(d)
        assert config == CONFIG and meta["data_fingerprint"] == samples.fingerprint
        for got, x in zip(leaves(variables["params"]), init):
            np.testing.assert_array_equal(got, stepped(x, step, 1.0))
    (tmp_path / "kept" / "8").mkdir(parents=True)
    D.clear(tmp_path)  # --force: the kept steps go with the rest
    assert not (tmp_path / "kept").exists()


@pytest.fixture(scope="module")
def run(resumed):
    return resumed[0]


def test_average_script_end_to_end(run, samples, tmp_path, capsys):
    out = tmp_path / "avg"
    assert average_egomotion.main(["--runs", str(run), "--out", str(out), "--bn-steps", "3"]) == 0
    printed = capsys.readouterr().out
    assert f"averaging 3 checkpoints: {run}:2, {run}:4, {run}:6" in printed and "over 3 batches of 2" in printed
    variables, config, meta = D.load(out)  # evaluate_egomotion's loader
    assert config == CONFIG and (out / "model" / "6").is_dir()
    assert meta["averaged"] == [{"run": str(run), "step": s} for s in (2, 4, 6)]
    assert meta["batch_stats"]["batches"] == 3
    trained = model_meta(run / "model" / "6")  # what evaluate_egomotion reads beside the weights
    assert meta["target_mean_m"] == trained["target_mean_m"] and meta["data"] == trained["data"]
    record = json.loads((out / "average.json").read_text())
    assert record["averaged"] == meta["averaged"] and record["config"] == CONFIG.to_dict()
    # the mean of steps 2, 4 and 6, BatchNorm over the first 3 batches of the training order
    init = M.init_variables(CONFIG.seed, ARCH)
    for got, x in zip(leaves(variables["params"]), leaves(init["params"])):
        mean = sum(stepped(x, s, 1.0).astype(np.float64) for s in (2, 4, 6)) / 3
        np.testing.assert_array_equal(got, mean.astype(np.float32))
    batches = [D.batch_of(samples, samples.ends[idx]) for idx in A.training_ends(len(samples.ends), 2, 0, 3)]
    want, _ = A.batch_statistics(variables, batches, ARCH)
    for got, w in zip(leaves(variables["batch_stats"]), leaves(want)):
        np.testing.assert_array_equal(got, w)
    # RUN:STEP, --bn-steps 0 (the mean of the running statistics: one checkpoint's own), the average replaced
    assert average_egomotion.main(["--runs", f"{run}:2", "--out", str(out), "--bn-steps", "0"]) == 0
    assert [p.name for p in (out / "model").iterdir()] == ["2"]
    v2, _, m2 = D.load(out)
    assert m2["averaged"] == [{"run": str(run), "step": 2}] and "batches" not in m2["batch_stats"]
    assert json.loads((out / "average.json").read_text())["averaged"] == m2["averaged"]
    for got, x in zip(leaves(v2["batch_stats"]), leaves(init["batch_stats"])):
        np.testing.assert_array_equal(got, stepped(x, 2, 0.5))


def model_meta(step_dir):
    """A checkpoint's metadata, read from its file."""
    return json.loads((step_dir / "meta" / "metadata").read_text())


def one_line_error(capsys, *needles):
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err and "error: " in lines[0], err
    for needle in needles:
        assert needle in lines[0], (needle, err)


def test_average_script_help_and_one_line_errors(run, seq_dirs, tmp_path, capsys):
    assert average_egomotion.main(["--help"]) == 0
    assert "--bn-steps" in capsys.readouterr().out
    a, b, c = f"{run}:6", tmp_path / "b", tmp_path / "c"
    meta = model_meta(run / "model" / "6")
    variables = random_variables(4)  # runs with only a final model: another seed, other data
    save_variables(b / "model", variables, 4, {**meta, "config": dataclasses.replace(CONFIG, seed=1).to_dict()})
    save_variables(c / "model", variables, 1, {**meta, "data_fingerprint": "0123456789abcdef"})
    out = str(tmp_path / "out")
    average = tmp_path / "avg"
    average.mkdir()
    (average / average_egomotion.RECORD).write_text("{}")
    cases = [
        (["--runs", str(tmp_path / "missing")], ("missing", "does not exist")),
        (["--runs", f"{a},{b}"], ("another config", "seed: 0 -> 1")),
        (["--runs", f"{a},{c}"], ("other data", "fingerprint")),
        (["--runs", f"{run}:7"], ("no inference checkpoint of step 7", "steps 2, 4, 6")),
        (["--runs", f"{run},{run}:2"], ("named twice",)),
        (["--runs", f"{a},"], ("comma-separated",)),
        (["--runs", str(a), "--bn-steps", "-1"], ("--bn-steps must be >= 0",)),
        (["--runs", f"{a},{average}"], ("is an average",)),
        (["--runs", str(tmp_path)], ("no inference checkpoint",)),
    ]
    for argv, needles in cases:
        assert average_egomotion.main([*argv, "--out", out]) == 2, argv
        one_line_error(capsys, *needles)
    for other in (b, c / "model" / "1"):  # a run, a step folder
        assert average_egomotion.main(["--runs", str(a), "--out", str(other)]) == 2
        one_line_error(capsys, str(other), "holds no average")
    moved = tmp_path / "moved"
    seq_dirs[1].rename(moved)
    try:
        assert average_egomotion.main(["--runs", str(a), "--out", out]) == 2
        one_line_error(capsys, str(seq_dirs[1]), "does not exist")
    finally:
        moved.rename(seq_dirs[1])
    assert train_egomotion.main(["--out", str(tmp_path / "d"), "--keep-every", "0"]) == 2
    one_line_error(capsys, "--keep-every must be >= 1")
