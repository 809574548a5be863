"""The shipped model restores from the repository and detects gates on freshly rendered images."""

from pathlib import Path

import numpy as np
import pytest

from gatejax import checkpoint as ck
from gatejax import driver, inference
from gatejax.data import splits

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "gatenet-3x4-synth40k"


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    from gatejax.data import synthetic

    root = tmp_path_factory.mktemp("shipped") / "d"
    synthetic.generate_dataset(root, samples=60, seed=123, workers=1, progress=False)
    return root


def test_shipped_checkpoint_is_small_and_complete():
    assert SHIPPED.is_dir(), "the shipped model is missing from checkpoints/"
    size = sum(p.stat().st_size for p in SHIPPED.rglob("*") if p.is_file())
    assert size < 1_000_000
    meta = ck.read_meta(SHIPPED)
    assert meta["format"] == ck.INFERENCE_FORMAT and meta["camera"]["width"] == 160
    model = inference.load(SHIPPED)
    assert model.config.grid == (3, 4) and model.camera_note is None and model.step == 10_500


def test_shipped_model_detects_gates_on_a_fresh_seed(fresh):
    state, config, _ = driver.load_for_eval(SHIPPED)
    data = splits.load_data(fresh, config.image_size)
    result, _, _ = driver.assess(state, data, np.arange(len(data.ds)), 0.7)
    single = result["labels"]["single"]
    # far from chance (an untrained net has recall ~0.1 and E_c > 1): a trained detector
    assert result["overall"]["recall"] > 0.7 and result["overall"]["precision"] > 0.5
    assert single["e_c"] < 0.3 and single["e_d"] < 0.8
