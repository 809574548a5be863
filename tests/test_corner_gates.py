"""gatejax.corners.gates: GateNet's labels from a gate's four corners, against the renderer's labels."""

import jax
import numpy as np
import pytest

from gatejax import encoding
from gatejax.corners import gates as cg
from gatejax.data import audr, synthetic

SIZE = (160, 120)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("cg") / "set"
    synthetic.generate_dataset(root, samples=30, seed=11, size=SIZE, workers=1, progress=False)
    return audr.read_dataset(root, size=SIZE)


def test_the_renderers_corners_give_its_centre_distance_and_yaw(rendered):
    """Labels come from the 3-D geometry, the corners too: one-gate PnP on the exact corners
    must return the label's centre pixel, distance and relative yaw (with the drone's pitch and
    roll of every scene, and the camera's 18 deg mount)."""
    ds = rendered
    whole = ds.mask & ds.corner_visible.all(-1)  # every corner in the image and the lens's field
    assert whole.sum() >= 20
    with jax.enable_x64(True):
        q = cg.quantities(ds.camera, ds.corners_px[whole])
    assert q["ok"].all()
    np.testing.assert_allclose(q["center_px"], ds.center_px[whole], atol=2e-3)
    np.testing.assert_allclose(q["distance_m"], ds.distance_m[whole], rtol=1e-5, atol=1e-5)
    d_yaw = np.asarray(encoding.yaw_difference(q["yaw_rad"], ds.yaw_rad[whole]))
    assert np.abs(d_yaw).max() < 1e-4
    assert np.abs(ds.yaw_rad[whole]).max() > 0.3  # the check sees real yaws, of both signs
    assert (ds.yaw_rad[whole] > 0.1).any() and (ds.yaw_rad[whole] < -0.1).any()
    # a 1 px error in one corner moves the answer: the test could fail
    moved = ds.corners_px[whole].copy()
    moved[:, 0, 0] += 1.0
    with jax.enable_x64(True):
        q2 = cg.quantities(ds.camera, moved)
    assert np.abs(q2["distance_m"] - ds.distance_m[whole]).max() > 1e-3


def test_grid_follows_the_encoders_cell_rule(rendered):
    """grid() of the true labels is encoding.encode's target (nearest gate wins a cell)."""
    ds = rendered
    for i in range(len(ds.mask)):
        m = ds.mask[i]
        out = cg.grid(ds.center_px[i][m].astype(np.float64), ds.distance_m[i][m], ds.yaw_rad[i][m],
                      np.ones(m.sum()), (3, 4), SIZE)
        ref = np.asarray(encoding.encode(ds.center_px[i], ds.distance_m[i], ds.yaw_rad[i], m, (3, 4), SIZE))
        np.testing.assert_allclose(out, ref, atol=1e-5)
    assert cg.grid(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), (3, 4), SIZE).sum() == 0


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match=r"\(n, 4, 2\)"):
        cg.quantities(None, np.zeros((2, 3, 2)))
    assert cg.quantities(None, np.zeros((0, 4, 2)))["ok"].shape == (0,)
