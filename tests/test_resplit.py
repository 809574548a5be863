"""A rendered flight set re-split without rendering (gatejax.data.flights.resplit,
``make_dataset --kind flights --resplit``): the index a render with that split writes, the
images the source's, and a clear error on a folder that is not a flight set.

Tiny images (64x48, one ray per pixel), three flights over one track, every 60th frame.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import make_dataset
from gatejax.data import audr, flights

KW = dict(flights=3, seed=4, tracks=1, size=(64, 48), supersample=1, every=60, workers=1, progress=False)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("resplit")
    flights.generate_flight_dataset(root / "random", split="random", **KW)
    flights.generate_flight_dataset(root / "flight", split="flight", **KW)
    return root


def test_resplit_equals_a_render_with_that_split(rendered, capsys):
    out = rendered / "again-flight"
    assert make_dataset.main(["--kind", "flights", "--resplit", str(rendered / "random"), "--split", "flight",
                              "--out", str(out)]) == 0
    assert "split flight" in capsys.readouterr().out
    for name in ("train", "val", "test"):
        np.testing.assert_array_equal(np.load(out / f"{name}-indices.npy"),
                                      np.load(rendered / "flight" / f"{name}-indices.npy"))
    assert (out / audr.ANNOTATIONS).read_text() == (rendered / "flight" / audr.ANNOTATIONS).read_text()
    assert (out / audr.CAMERA).read_text() == (rendered / "flight" / audr.CAMERA).read_text()
    assert (out / audr.IMAGES).resolve() == (rendered / "random" / audr.IMAGES).resolve()
    meta, ref = (json.loads((d / flights.FLIGHTS_FILE).read_text()) for d in (out, rendered / "flight"))
    assert meta["split"] == "flight" and [f["splits"] for f in meta["flights"]] == [f["splits"] for f in ref["flights"]]
    # every flight in one split, and the set reads back through the loader
    data, ref_data = audr.read_dataset(out, cache=False), audr.read_dataset(rendered / "flight", cache=False)
    np.testing.assert_array_equal(data.images, ref_data.images)
    assert sum(len(v) for v in data.splits.values()) == len(data.images)
    assert all(len(f["splits"]) == 1 for f in meta["flights"])


def test_resplit_back_to_random_and_a_bad_source(rendered, tmp_path):
    flights.resplit(rendered / "flight", tmp_path / "r", "random")
    for name in ("train", "val", "test"):
        np.testing.assert_array_equal(np.load(tmp_path / "r" / f"{name}-indices.npy"),
                                      np.load(rendered / "random" / f"{name}-indices.npy"))
    with pytest.raises(SystemExit) as e:
        make_dataset.main(["--kind", "flights", "--resplit", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        make_dataset.main(["--resplit", str(rendered / "random"), "--out", str(tmp_path / "o2")])
