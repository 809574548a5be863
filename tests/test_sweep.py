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
from gatejax import parallel, train

ROOT = Path(__file__).resolve().parents[1]


def _spec(**kw):
    spec = dict(sweep.DEFAULTS)
    spec.update(kw)
    return spec


def test_ablation_varies_one_knob_at_a_time_and_dedups_the_base():
    runs = sweep.build_runs(_spec())
    # base + 2 other values for each of coord, dist, ori + 2 other grids = 9
    assert len(runs) == 9
    base = [r for r in runs if r.varied == "base"]
    assert len(base) == 1 and base[0].grid == (3, 4) and base[0].weights == sweep.DEFAULT_LAMBDAS
    for r in runs:
        diff = [n for n in sweep.LAMBDA_NAMES if r.weights[n] != sweep.DEFAULT_LAMBDAS[n]]
        assert len(diff) + (r.grid != (3, 4)) <= 1
    assert len({r.name for r in runs}) == len(runs)
    two_seeds = sweep.build_runs(_spec(seeds=[0, 1]))
    assert len(two_seeds) == 18


def test_grid_mode_is_the_full_product_and_bad_values_are_rejected():
    runs = sweep.build_runs(_spec(mode="grid", lambda_coord=[1, 5], lambda_dist=[5], lambda_ori=[2, 5, 9], grid=[(3, 4), (2, 3)]))
    assert len(runs) == 2 * 1 * 3 * 2
    with pytest.raises(ValueError, match="lambda-coord"):
        sweep.build_runs(_spec(lambda_coord=[-1]))
    with pytest.raises(ValueError, match="mode"):
        sweep.build_runs(_spec(mode="nope"))


def test_spec_file_and_cli_errors(tmp_path, capsys):
    f = tmp_path / "s.yaml"
    f.write_text("lambda-coord: [1, 2]\ngrid: [2x3, 3x4]\nseeds: 3\n")
    spec = sweep.load_spec_file(f)
    assert spec["lambda_coord"] == [1, 2] and spec["grid"] == [(2, 3), (3, 4)] and spec["seeds"] == [3]
    f.write_text('{"lambda_typo": [1]}')
    with pytest.raises(ValueError, match="unknown option"):
        sweep.load_spec_file(f)
    with pytest.raises(SystemExit):
        sweep.parse_args(["--epochs", "0"])
    assert "must be positive" in capsys.readouterr().err


SMALL = train.TrainConfig(grid=(2, 2), image_size=(64, 48), batch_size=4, epochs=2)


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


def test_strategies_train_exactly_what_one_run_alone_trains():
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
        s, m = jax.jit(train.train_epoch)(s, data, orders[i], w)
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
    with pytest.raises(ValueError, match="unknown strategy"):
        parallel.train_epochs("nope", *(_stack(1, 4)[:1]), data, _stack(1, 4)[2], _stack(1, 4)[1])


SHARDED = textwrap.dedent(
    """
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    sys.path.insert(0, {root!r})
    from tests.test_sweep import _data, _stack
    from gatejax import parallel
    assert jax.device_count() == 2, jax.devices()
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
    assert res["max_loss_rel_diff"] < 1e-5  # the same training, up to float reassociation


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from gatejax.data import synthetic

    root = tmp_path_factory.mktemp("sweepdata") / "d"
    synthetic.generate_dataset(root, samples=72, seed=3, workers=1, progress=False)
    return root


def test_end_to_end_outputs_checkpoints_hparams_and_resume(tiny_data, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "sw"
    argv = ["--data", str(tiny_data), "--out", str(out), "--quiet", "--epochs", "2", "--batch-size", "16",
            "--lambda-coord", "1,5", "--lambda-dist", "5", "--lambda-ori", "5", "--grid", "3x4,2x3", "--seeds", "0,1"]
    assert sweep.main(argv) == 0
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 6  # (base, coord=1, grid 2x3) x 2 seeds
    assert {r["grid"] for r in rows} == {"3x4", "2x3"}
    assert {r["params"] for r in rows if r["grid"] == "3x4"} == {"31356"}
    md = (out / "results.md").read_text()
    assert "±" in md and "single" in md
    assert (out / "plots" / "lambda_coord.png").stat().st_size > 1000
    assert (out / "plots" / "grid.png").stat().st_size > 1000

    # the checkpoint restores with its own lambdas and reproduces the reported test metrics
    from experiments import _trainloop as TL
    from gatejax import metrics as gm

    r = next(x for x in rows if x["lambda_coord"] == "1.0" and x["seed"] == "1")
    result = json.loads((out / "runs" / r["name"] / "result.json").read_text())
    state, meta = TL.restore_checkpoint(result["checkpoint"])
    assert state.config.lambdas.coord == 1.0 and state.config.seed == 1
    data = TL.load_data(tiny_data, state.config)
    pred, target, _ = TL.predict(state, data, data.test, state.config)
    found = gm.evaluate(pred, target, data.ds.scene[data.test])
    assert abs(found["overall"]["e_c"] - result["overall"]["e_c"]) < 1e-5

    # TensorBoard's own reader sees the HParams plugin and the scalars
    from tensorboard.backend.event_processing import event_accumulator

    acc = event_accumulator.EventAccumulator(str(out / "tb" / r["name"]))
    acc.Reload()
    assert "train/loss" in acc.Tags()["scalars"] and "val/e_c" in acc.Tags()["scalars"]
    assert len(acc.Scalars("val/loss")) == int(r["epochs"])
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    plugins = set()
    for p in (out / "tb" / r["name"]).rglob("events.out.tfevents.*"):
        for event in EventFileLoader(str(p)).Load():
            for v in event.summary.value:
                plugins.add((v.metadata.plugin_data.plugin_name, v.tag))
    assert ("hparams", "_hparams_/experiment") in plugins and ("hparams", "_hparams_/session_start_info") in plugins

    # a rerun with the same --out skips every finished run
    capsys.readouterr()
    assert sweep.main(argv) == 0
    assert "6 runs already finished, 0 to go" in capsys.readouterr().out
    assert list(csv.DictReader(open(out / "results.csv"))) == rows
