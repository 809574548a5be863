"""The sweep: run building, strategies that agree, sharding on 2 fake devices, end to end."""

import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import sweep
from gatejax import cli
from gatejax.detectors.gatenet import checkpoint as ck
from gatejax.detectors.gatenet import train
from gatejax.training import parallel
from tests import _fast_compile

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _drawn_gatenet_init(monkeypatch):
    """GateNet's fresh variables drawn with numpy in every test here (tests/_fast_compile.py): the
    init's distributions from the seed's bits, nothing to compile per grid; every comparison here
    is between runs of this process (the strategies' test keeps the real init: its level-1 build,
    _fast_strategies, wraps this one and traces the real init)."""
    _fast_compile.patch_gatenet_init_drawn(monkeypatch)


def _spec(**kw):
    spec = sweep.merge(dict(sweep.DEFAULTS), {})
    return sweep.merge(spec, kw)


def test_ablation_varies_one_field_at_a_time_and_dedups_the_base():
    runs = sweep.build_runs(_spec(seeds=[0]))
    # base + 2 other values for each of coord, ori + 1 other grid = 6
    assert len(runs) == 6
    base = [r for r in runs if r["varied"] == "base"]
    assert len(base) == 1 and base[0]["config"].grid == (3, 4) and base[0]["config"].lambdas == train.LossWeights()
    # the default recipe with the base's rate drops fitted to the 4 epochs
    assert base[0]["config"].learning_rate == train.RECIPES[train.DEFAULT_RECIPE]["learning_rate"]
    assert base[0]["config"].lr_boundaries == (3, 4) and base[0]["config"].kernels == "fastconv"
    for r in runs:
        c = r["config"]
        diff = [n for n in train.LossWeights._fields if getattr(c.lambdas, n) != getattr(train.LossWeights(), n)]
        assert len(diff) + (c.grid != (3, 4)) <= 1
        assert c.epochs == 4 and c.patience == 4  # the default sweep's base
    assert len({r["name"] for r in runs}) == len(runs)
    two_seeds = sweep.build_runs(_spec())  # the default: two seeds
    assert len(two_seeds) == 12 and {r["config"].seed for r in two_seeds} == {0, 1}


def test_any_field_can_vary_grid_mode_is_the_full_product_and_bad_values_are_rejected():
    spec = {**_spec(mode="grid", seeds=[0]), "vary": {"lambda_coord": [1.0, 5.0], "learning_rate": [1e-3, 1e-2, 3e-2],
                                           "grid": [(3, 4), (2, 3)]}}
    runs = sweep.build_runs(spec)
    assert len(runs) == 2 * 3 * 2
    assert {r["config"].learning_rate for r in runs} == {1e-3, 1e-2, 3e-2}
    with pytest.raises(cli.UsageError, match="--lambda-coord"):
        sweep.build_runs(_spec(vary={"lambda_coord": [-1.0]}))
    with pytest.raises(cli.UsageError, match="--flip-prob"):
        sweep.build_runs(_spec(vary={"flip_prob": [0.0, 2.0]}))


def test_spec_file_and_cli_errors(tmp_path, capsys):
    f = tmp_path / "s.yaml"
    f.write_text("samples: 200\nseeds: 3\nbase: {epochs: 2, learning-rate: 0.01}\n"
                 "vary: {lambda-coord: [1, 2], grid: [2x3, 3x4]}\nflip_prob: 0.0\nlr_boundaries: [3, 4]\n")
    spec = sweep.load_spec_file(f)
    assert spec["vary"]["lambda_coord"] == [1.0, 2.0] and spec["vary"]["grid"] == [(2, 3), (3, 4)]
    assert spec["base"] == {"epochs": 2, "learning_rate": 0.01, "flip_prob": 0.0, "lr_boundaries": (3, 4)}
    assert spec["seeds"] == [3]
    for text, message in [('{"lambda_typo": [1]}', "unknown key 'lambda_typo'"),
                          ("vary: {lambda_cord: [1]}", "unknown configuration field 'lambda_cord'"),
                          ("vary: {lambda_coord: []}", "non-empty list"),
                          ("base: {grid: 3x4}\nvary: {grid: [2x3]}", "both in base and vary"),
                          ("vary: {grid: [3by4]}", "ROWSxCOLS"),
                          ("vary: {epochs: [1.5]}", "not an integer"),
                          ("vary: [1, 2", "not valid YAML")]:
        f.write_text(text)
        with pytest.raises(cli.UsageError, match=message):
            sweep.load_spec_file(f)
    # a file's vary replaces the default sweep's; flags add to it
    f.write_text("vary: {lambda_coord: [1, 2]}\n")
    _, spec = sweep.parse_args(["--config", str(f), "--grid", "2x3,3x4"])
    assert spec["vary"] == {"lambda_coord": [1.0, 2.0], "grid": [(2, 3), (3, 4)]}
    _, spec = sweep.parse_args(["--preset", "tiny"])
    assert set(spec["vary"]) == {"lambda_coord", "grid"} and len(sweep.build_runs(spec)) == 2
    assert sweep.main(["--epochs", "0", "--quiet"]) == 2
    assert "--epochs must be >= 1" in capsys.readouterr().err
    assert sweep.main(["--config", str(tmp_path / "missing.yaml")]) == 2
    err = capsys.readouterr().err
    assert "missing.yaml does not exist" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


# one conv layer on a small input: the strategies' stacking, not the architecture, is under test
# (a smaller train step to compile, here and in the two-device subprocess)
SMALL = train.TrainConfig(grid=(2, 2), image_size=(32, 24), batch_size=4, epochs=2, filters=(4,))


def _fast_strategies(patch):
    """Every strategy's step, and the init, in the faster-compiling build (tests/_fast_compile.py): each
    configuration is compared with its own run in this process, under the same build. (The
    strategies' test's reference, train_epoch, was run at XLA's default level 3 too: within 1e-4
    of that test's tolerance of the level-1 one, every strategy within 1 % of it.)"""
    _fast_compile.patch_gatenet_init(patch)
    for name in ("_step_one", "_step_vmap", "_step_map"):
        patch.setattr(parallel, name, _fast_compile.jit(getattr(parallel, name).__wrapped__, donate_argnums=(0,)))


def _data(n=16, seed=0):
    rng = np.random.default_rng(seed)
    w, h = SMALL.image_size
    return {
        "images": jnp.asarray(rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)),
        "center_px": jnp.asarray(np.stack([rng.uniform(0, w, (n, 1)), rng.uniform(0, h, (n, 1))], -1), jnp.float32),
        "distance_m": jnp.asarray(rng.uniform(1, 10, (n, 1)), jnp.float32),
        "yaw_rad": jnp.asarray(rng.uniform(-1, 1, (n, 1)), jnp.float32),
        "mask": jnp.ones((n, 1), bool),
    }


def _stack(k, steps):
    states = parallel.stack([train.create_train_state(jax.random.PRNGKey(i), SMALL, steps) for i in range(k)])
    weights = parallel.stack_weights([train.LossWeights(coord=1.0 + 4 * i, ori=5.0 - i) for i in range(k)])
    orders = jnp.asarray(np.stack([np.random.default_rng(i).permutation(16).reshape(4, 4) for i in range(k)]))
    return states, weights, orders


def test_strategies_train_exactly_what_one_run_alone_trains(monkeypatch):
    _fast_strategies(monkeypatch)
    data = _data()
    results = {}
    for strategy in parallel.STRATEGIES:
        states, weights, orders = _stack(3, 4)
        states, m = parallel.train_epochs(strategy, states, data, orders, weights)
        results[strategy] = (jax.device_get(states.params), np.asarray(m["loss"]))
    # the reference: each configuration alone through the plain train_epoch
    states, weights, orders = _stack(3, 4)
    for i, s in enumerate(parallel.unstack(states, 3)):
        w = jax.tree_util.tree_map(lambda x: x[i], weights)
        s, m = _fast_compile.jit(train.train_epoch)(s, data, orders[i], w)
        for strategy, (params, loss) in results.items():
            np.testing.assert_allclose(loss[i], np.asarray(m["loss"]), rtol=2e-4, err_msg=strategy)
            got = jax.tree_util.tree_map(lambda x: x[i], params)
            for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree_util.tree_leaves(s.params)):
                name = jax.tree_util.keystr(path)
                if "conv" in name and "bias" in name:
                    # BatchNorm cancels a conv bias, so its gradient is float noise that Adam
                    # normalises to full-size steps of arbitrary sign: not comparable.
                    continue
                np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-5, err_msg=f"{strategy} {name}")
    # different lambdas really train differently
    assert not np.allclose(results["vmap"][1][0], results["vmap"][1][1])
    with pytest.raises(ValueError, match="unknown strategy"):  # said before the stack is looked at
        parallel.train_epochs("nope", None, data, None, None)


SHARDED = textwrap.dedent(
    """
    import json, sys
    import jax, jax.numpy as jnp, numpy as np, pytest
    sys.path.insert(0, {root!r})
    from tests.test_sweep import _data, _fast_strategies, _stack
    from gatejax import parallel
    assert jax.device_count() == 2, jax.devices()
    _fast_strategies(pytest.MonkeyPatch())
    data = _data()
    states, weights, orders = _stack(4, 4)
    ref, mref = parallel.train_epochs("vmap", states, data, orders, weights)
    mesh = parallel.config_mesh()
    states, weights, orders = _stack(4, 4)
    states, weights, orders = (parallel.shard(x, mesh) for x in (states, weights, orders))
    out, m = parallel.train_epochs("vmap", states, parallel.replicate(data, mesh), orders, weights)
    leaf = jax.tree_util.tree_leaves(out.params)[0]
    print(json.dumps({{
        "devices": sorted(str(d) for d in leaf.sharding.device_set),
        "shard_rows": sorted(s.data.shape[0] for s in leaf.addressable_shards),
        "max_loss_rel_diff": float(np.max(np.abs(np.asarray(m["loss"]) - np.asarray(mref["loss"])) / np.abs(np.asarray(mref["loss"])))),
    }}))
    """
)


def test_configs_are_sharded_over_two_fake_cpu_devices(tmp_path):
    script = tmp_path / "sharded.py"
    script.write_text(SHARDED.format(root=str(ROOT)))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(res["devices"]) == 2
    assert res["shard_rows"] == [2, 2]  # 4 configurations, 2 per device
    # the same training, up to float reassociation (oneDNN's convolutions, the default backend, sum in
    # another order per shard; Adam amplifies it after the first update): the tolerance of the
    # strategies' test above
    assert res["max_loss_rel_diff"] < 2e-4


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from gatejax.data import synthetic

    root = tmp_path_factory.mktemp("sweepdata") / "d"
    synthetic.generate_dataset(root, samples=72, seed=3, size=(80, 60), workers=1, progress=False)
    return root


# two conv layers: the sweep's plumbing is under test, not the network (a smaller train step to compile)
NET = ["--filters", "8,8"]
SWEEP_ARGS = ["--quiet", "--epochs", "2", "--batch-size", "16", "--image-size", "80x60", "--bn-recalibration-batches", "2",
              *NET]


def test_end_to_end_outputs_checkpoints_hparams_and_resume(tiny_data, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "sw"
    argv = ["--data", str(tiny_data), "--out", str(out), *SWEEP_ARGS,
            "--lambda-coord", "1,5", "--lambda-dist", "5", "--lambda-ori", "5", "--grid", "3x4,2x3", "--seeds", "0,1"]
    assert sweep.main(argv) == 0
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 6  # (base, coord=1, grid 2x3) x 2 seeds
    assert {r["grid"] for r in rows} == {"3x4", "2x3"}
    assert len({r["params"] for r in rows if r["grid"] == "3x4"}) == 1
    md = (out / "results.md").read_text()
    assert "±" in md and "single" in md
    assert "Differences from `coord5-grid3x4`" in md and "Beyond the seed spread:" in md
    assert (out / "plots" / "lambda_coord.png").stat().st_size > 1000
    assert (out / "plots" / "grid.png").stat().st_size > 1000

    # the checkpoint carries its own lambdas, seed and camera
    r = next(x for x in rows if x["lambda_coord"] == "1" and x["seed"] == "1")
    result = json.loads((out / "runs" / r["name"] / "result.json").read_text())
    meta = ck.read_meta(result["checkpoint"])
    config = ck.config_of(meta)
    assert config.lambdas.coord == 1.0 and config.seed == 1 and meta["camera"]["fx"] > 0

    # TensorBoard's own reader sees the HParams plugin and the scalars
    from tensorboard.backend.event_processing import event_accumulator

    tb = out / "runs" / r["name"] / "tb"
    acc = event_accumulator.EventAccumulator(str(tb))
    acc.Reload()
    assert "train/loss" in acc.Tags()["scalars"] and "val/e_c" in acc.Tags()["scalars"]
    assert len(acc.Scalars("val/loss")) == int(r["epochs"])
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    plugins = set()
    for p in tb.rglob("events.out.tfevents.*"):
        for event in EventFileLoader(str(p)).Load():
            for v in event.summary.value:
                plugins.add((v.metadata.plugin_data.plugin_name, v.tag))
    assert ("hparams", "_hparams_/experiment") in plugins and ("hparams", "_hparams_/session_start_info") in plugins

    # a rerun with the same --out trains nothing and reports the same table
    capsys.readouterr()
    assert sweep.main(argv) == 0
    assert capsys.readouterr().out.count("run already finished") == 6
    assert list(csv.DictReader(open(out / "results.csv"))) == [
        {**row, "train_seconds": row["train_seconds"]} for row in rows]
    # ... and with other settings stops with a message naming what differs (never a stale result)
    assert sweep.main([*argv[:-1], "0,1", "--learning-rate", "0.003"]) == 2
    err = capsys.readouterr().err
    assert "another config" in err and "learning_rate" in err and "Traceback" not in err


def test_one_config_sweep_equals_train_and_reports_what_evaluate_says(tiny_data, tmp_path, monkeypatch):
    """The issue's acceptance test: same weights as experiments.train, same metrics as experiments.evaluate."""
    from experiments import evaluate
    from experiments import train as train_cli

    monkeypatch.chdir(tmp_path)
    common = ["--epochs", "2", "--batch-size", "16", "--image-size", "80x60", "--lambda-coord", "2", "--lr-boundaries", "3,4",
              "--seed", "4", "--patience", "10", "--bn-recalibration-batches", "2", *NET, "--quiet"]
    assert train_cli.main(["--data", str(tiny_data), "--out", str(tmp_path / "tr"), *common]) == 0
    assert sweep.main(["--data", str(tiny_data), "--out", str(tmp_path / "sw"), *common[:-1],
                       "--lambda-dist", "5", "--lambda-ori", "5", "--grid", "3x4", "--quiet"]) == 0
    run_dir = next((tmp_path / "sw" / "runs").iterdir())
    a, _ = ck.restore_checkpoint(tmp_path / "tr" / "latest")
    b, _ = ck.restore_checkpoint(run_dir / "latest")
    for x, y in zip(jax.tree_util.tree_leaves((a.params, a.batch_stats)), jax.tree_util.tree_leaves((b.params, b.batch_stats))):
        np.testing.assert_array_equal(x, y)
    assert evaluate.main(["--checkpoint", str(tmp_path / "tr"), "--json", str(tmp_path / "ev.json"),
                          "--fps-frames", "5"]) == 0
    ev = json.loads((tmp_path / "ev.json").read_text())
    reported = json.loads((run_dir / "result.json").read_text())
    assert reported["overall"] == ev["overall"] and reported["labels"] == ev["labels"]
    assert reported["test_loss"] == ev["loss"]["loss"]


def test_a_vmap_stack_through_the_driver_trains_what_sequential_trains(tiny_data, tmp_path):
    from gatejax.data import splits
    from gatejax.detectors.gatenet import driver

    configs = [train.TrainConfig(image_size=(80, 60), batch_size=16, epochs=1, seed=s, bn_recalibration_batches=2,
                                 lambdas=train.LossWeights(coord=c), learning_rate=lr, filters=(8, 8))
               for s, c, lr in ((0, 1.0, 1e-3), (1, 5.0, 3e-3))]
    data = splits.load_data(tiny_data, (80, 60))
    seq = driver.train(configs, data, [tmp_path / "a0", tmp_path / "a1"], strategy="sequential", progress=False,
                       log=lambda s: None)
    vm = driver.train(configs, data, [tmp_path / "b0", tmp_path / "b1"], strategy="vmap", progress=False,
                      log=lambda s: None)
    for m_seq, m_vm in zip(seq, vm):
        assert m_seq["epoch"] == m_vm["epoch"] == 1
        np.testing.assert_allclose(m_vm["history"][-1]["train"]["loss"], m_seq["history"][-1]["train"]["loss"], rtol=1e-3)
        np.testing.assert_allclose(m_vm["history"][-1]["val"]["loss"], m_seq["history"][-1]["val"]["loss"], rtol=1e-2)
    assert seq[0]["history"][-1]["train"]["loss"] != seq[1]["history"][-1]["train"]["loss"]


def _result(config, varied, seed, **overall):
    full = {k: 0.5 for k in ("e_c", "e_d", "e_theta", "precision", "recall", "false_negative_pct")}
    return {"config": config, "varied": varied, "seed": seed, "overall": {**full, **overall}, "labels": {}}


def test_conclusions_tell_differences_beyond_the_seed_spread_from_noise():
    from gatejax.sweep_report import conclusions, format_conclusions

    results = [_result("base", "base", 0, e_c=0.30, e_theta=0.40), _result("base", "base", 1, e_c=0.32, e_theta=0.42),
               _result("ori20", "lambda_ori", 0, e_c=0.31, e_theta=0.30), _result("ori20", "lambda_ori", 1, e_c=0.34, e_theta=0.31)]
    found = conclusions(results)
    assert found["reference"] == "base" and found["seeds"] == 2
    (row,) = found["rows"]
    assert row["e_theta"]["diff"] == pytest.approx(-0.105) and row["e_theta"]["beyond"] is True
    # E_c: +0.015 against a spread of 0.03 (ori20's seeds) -> noise
    assert row["e_c"]["diff"] == pytest.approx(0.015) and row["e_c"]["spread"] == pytest.approx(0.03)
    assert row["e_c"]["beyond"] is False
    text = format_conclusions(found)
    assert "**-0.105**" in text and "+0.015 |" in text and "ori20 E_θ" in text
    # one seed: nothing is judged, and the report says why
    one = conclusions([r for r in results if r["seed"] == 0])
    assert all(one["rows"][0][k]["beyond"] is None for k in ("e_c", "e_theta"))
    assert "one seed" in format_conclusions(one) and "**" not in format_conclusions(one)


def test_hparams_file_never_replaces_the_training_log_opened_in_the_same_second(tmp_path, monkeypatch):
    """A writer's event file is named by the second it opens in and the host: a short run's
    training writer and the sweep's HParams writer opened in the same second wrote the same
    file, and the second replaced the training scalars (seen once in a full suite run)."""
    import time

    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboardX import SummaryWriter

    from gatejax.detectors.gatenet import sweep as gsweep

    monkeypatch.setattr(time, "time", lambda: 1_797_945_404.25)  # both writers in one second
    run_dir = tmp_path / "run"
    with SummaryWriter(str(run_dir / "tb")) as w:
        w.add_scalar("train/loss", 1.5, 1)
    gsweep.log_hparams(run_dir, {"values": {"lambda_coord": 5.0}, "seed": 0},
                       {"overall": {k: 0.5 for k in gsweep.METRIC_KEYS}})
    monkeypatch.undo()
    files = sorted((run_dir / "tb").glob("events.out.tfevents.*"))
    assert len(files) == 2  # TensorBoard's own loader: the training scalar and the HParams, each in a file
    tags = [{v.tag for e in EventFileLoader(str(f)).Load() for v in e.summary.value} for f in files]
    assert "train/loss" in tags[0] and "_hparams_/experiment" in tags[1] and "hparam/e_c" in tags[1]
