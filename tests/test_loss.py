"""Eq. 1 against a direct NumPy evaluation, term by term."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.loss import TERMS, LossWeights, loss


def numpy_eq1(pred, target, lam):
    """Eq. 1 written out cell by cell with explicit loops (sum over cells, mean over batch)."""
    b, rows, cols, _ = pred.shape
    terms = dict.fromkeys(TERMS, 0.0)
    for n in range(b):
        for i in range(rows):
            for j in range(cols):
                p, t = pred[n, i, j].astype(np.float64), target[n, i, j].astype(np.float64)
                one = float(t[0])
                terms["coord"] += lam["coord"] * one * ((p[1] - t[1]) ** 2 + (p[2] - t[2]) ** 2)
                terms["dist"] += lam["dist"] * one * (p[3] - t[3]) ** 2
                terms["ori"] += lam["ori"] * one * (p[4] - t[4]) ** 2
                terms["obj"] += lam["obj"] * one * (p[0] - t[0]) ** 2
                terms["noobj"] += lam["noobj"] * (1 - one) * (p[0] - t[0]) ** 2
    return {k: v / b for k, v in terms.items()}


def random_problem(seed, b=6, rows=3, cols=4):
    rng = np.random.default_rng(seed)
    pred = rng.normal(size=(b, rows, cols, 5)).astype(np.float32)
    target = rng.normal(size=(b, rows, cols, 5)).astype(np.float32)
    target[..., 0] = rng.uniform(size=(b, rows, cols)) < 0.3
    target[..., 1:] *= target[..., :1]  # empty cells are all zero, as encode() makes them
    return pred, target


def test_defaults_are_the_authors_lambdas():
    assert LossWeights() == LossWeights(coord=5.0, obj=5.0, noobj=0.5, dist=5.0, ori=5.0)


@pytest.mark.parametrize("seed,grid", [(0, (3, 4)), (1, (2, 5)), (2, (1, 1))])
def test_loss_matches_numpy_term_by_term(seed, grid):
    pred, target = random_problem(seed, rows=grid[0], cols=grid[1])
    lam = dict(zip(LossWeights._fields, np.random.default_rng(seed + 10).uniform(0.1, 3.0, 5)))
    total, parts = loss(jnp.asarray(pred), jnp.asarray(target), LossWeights(**lam))
    ref = numpy_eq1(pred, target, lam)
    assert set(parts) == set(TERMS)
    for name in TERMS:
        np.testing.assert_allclose(float(parts[name]), ref[name], rtol=1e-5, err_msg=name)
    np.testing.assert_allclose(float(total), sum(ref.values()), rtol=1e-5)


def test_target_values_in_empty_cells_do_not_matter():
    pred, target = random_problem(3)
    noisy = target.copy()
    noisy[..., 1:] += (1 - target[..., :1]) * 7.0  # garbage offsets/distances in empty cells
    a, _ = loss(pred, target)
    b, _ = loss(pred, noisy)
    np.testing.assert_allclose(float(a), float(b), rtol=1e-6)


def test_perfect_prediction_has_zero_loss():
    _, target = random_problem(4)
    total, parts = loss(jnp.asarray(target), jnp.asarray(target))
    assert float(total) == 0.0 and all(float(v) == 0.0 for v in parts.values())


def test_lambdas_are_data_vmap_over_a_sweep():
    pred, target = random_problem(5)
    sweep = LossWeights(
        coord=jnp.array([1.0, 5.0, 0.0]), obj=jnp.array([5.0, 2.0, 1.0]),
        noobj=jnp.array([0.5, 0.1, 1.0]), dist=jnp.array([5.0, 0.0, 1.0]), ori=jnp.array([5.0, 1.0, 2.0]),
    )
    totals, parts = jax.jit(jax.vmap(loss, in_axes=(None, None, 0)))(pred, target, sweep)
    assert totals.shape == (3,) and parts["coord"].shape == (3,)
    for k in range(3):
        one = LossWeights(*(float(v[k]) for v in sweep))
        np.testing.assert_allclose(float(totals[k]), float(loss(pred, target, one)[0]), rtol=1e-6)
    assert float(parts["coord"][2]) == 0.0 and float(parts["dist"][1]) == 0.0
