"""Weight averaging of ego-motion checkpoints and BatchNorm re-estimation (pure).

Stochastic Weight Averaging (Izmailov et al. 2018, "Averaging Weights Leads to Wider Optima
and Better Generalization"): at a constant learning rate the weights wander around a
minimum; the mean of checkpoints along the trajectory lies nearer its centre. The mean of
the weights is not a network any of the checkpoints' BatchNorm statistics belong to, so
they are estimated again with a pass over training stacks in training mode
(:func:`batch_statistics`), the weights left as they are.

What :func:`batch_statistics` computes, per BatchNorm layer and channel: the mean over the
pass's batches of each batch's own statistics, the ones the layer normalises that batch with
in training mode (Flax's ``nn.BatchNorm``: mean and biased variance over the batch, height
and width of the layer's input, no Bessel correction)::

    mean = 1/K sum_k mean_k        var = 1/K sum_k var_k

This is what the running statistics of training estimate (Flax updates them as
``momentum * running + (1 - momentum) * batch``, an exponential average of the same per-batch
statistics), with equal weights over the pass instead of weights decaying with age. It is not
the variance of the layer's input pooled over the whole pass, which adds the variance of the
batch means (``1/K sum_k (mean_k - mean)^2``). The per-batch statistics come from the network
built with momentum 0 (``running = batch`` exactly, whatever the running value was); the
sum over batches is kept in float64.
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gatejax.data import batching
from gatejax.egomotion import model as M

Variables = dict[str, Any]


def mean_variables(trees: Sequence[Variables]) -> Variables:
    """The elementwise mean of several variable trees of one shape (``params`` and
    ``batch_stats`` alike), summed in float64 and cast back to each leaf's dtype: the mean of
    two float32 leaves is their exact mean rounded once, and N copies of one tree give it
    back exactly. ValueError when empty or when the trees differ in structure or shapes."""
    if not trees:
        raise ValueError("no variables to average")
    first = jax.tree_util.tree_structure(trees[0])
    for k, t in enumerate(trees[1:], 1):
        if jax.tree_util.tree_structure(t) != first:
            raise ValueError(f"variable tree {k} has another structure than tree 0")

    def mean(*leaves):
        shapes = {np.shape(x) for x in leaves}
        if len(shapes) > 1:
            raise ValueError(f"leaves of different shapes {sorted(shapes)}")
        total = np.sum([np.asarray(x, np.float64) for x in leaves], axis=0)
        return jnp.asarray((total / len(leaves)).astype(np.asarray(leaves[0]).dtype))

    return jax.tree_util.tree_map(mean, *trees)


def per_batch_statistics(variables: Variables, grey, edges, arch: M.Arch):
    """Each BatchNorm layer's ``{mean, var}`` of this batch: the network in training mode built
    with momentum 0, so the running statistics it returns are the batch's own."""
    _, stats = M.apply_train(variables, grey, edges, arch._replace(bn_momentum=0.0))
    return stats


_per_batch_statistics = jax.jit(per_batch_statistics, static_argnums=(3,))


def batch_statistics(variables: Variables, batches: Iterable[Mapping[str, Any]], arch: M.Arch) -> tuple[Any, int]:
    """``(batch_stats, K)``: the BatchNorm statistics of ``variables`` over ``batches``
    (module docstring: the mean over the K batches of each batch's mean and biased variance,
    the layer inputs those of the network in training mode), in ``variables["batch_stats"]``'s
    structure; its values are not used and ``params`` is not changed.

    ``batches``: dicts with ``grey`` and ``edges`` ``(B, S, S, 6)`` stacks (other keys are
    ignored), e.g. :func:`gatejax.egomotion.driver.batch_of` of :func:`training_ends`.
    ValueError when there is none."""
    fresh = {"params": variables["params"], "batch_stats": jax.tree_util.tree_map(jnp.zeros_like,
                                                                                  variables["batch_stats"])}
    total, count = None, 0
    for batch in batches:
        stats = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64),
                                       _per_batch_statistics(fresh, batch["grey"], batch["edges"], arch))
        total = stats if total is None else jax.tree_util.tree_map(np.add, total, stats)
        count += 1
    if count == 0:
        raise ValueError("no batches to estimate the BatchNorm statistics on")
    dtype = lambda like: np.asarray(like).dtype  # noqa: E731
    out = jax.tree_util.tree_map(lambda s, like: jnp.asarray((s / count).astype(dtype(like))), total,
                                 variables["batch_stats"])
    return out, count


def reestimate(variables: Variables, batches: Iterable[Mapping[str, Any]], arch: M.Arch) -> tuple[Variables, int]:
    """``({"params": variables["params"], "batch_stats": new}, K)`` with :func:`batch_statistics`."""
    stats, count = batch_statistics(variables, batches, arch)
    return {"params": variables["params"], "batch_stats": stats}, count


def training_ends(n_stacks: int, batch_size: int, seed: int, count: int) -> list[np.ndarray]:
    """The index arrays (into the ``n_stacks`` stacks) of the first ``count`` batches of a
    run's training order (:func:`gatejax.data.batching.batches` of ``(seed, epoch)``, epoch
    after epoch, as :func:`gatejax.egomotion.driver.train` draws them)."""
    per_epoch = batching.num_batches(n_stacks, batch_size)
    if per_epoch < 1:
        raise ValueError(f"batch size {batch_size} is larger than the {n_stacks} stacks")
    out, epoch = [], 0
    while len(out) < count:
        out.extend(batching.batches(n_stacks, batch_size, seed, epoch))
        epoch += 1
    return out[:count]
