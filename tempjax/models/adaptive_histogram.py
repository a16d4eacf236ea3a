"""Adaptive time-of-period histogram: bins that split where the data changes.

The period is divided into 2**depth base bins, counted as in `time_histogram` (observations and
+1 states per bin, bins starting at the state's reference): exact sufficient statistics, so any
split of a history into updates gives the batch result. The bins used for prediction are the
leaves of the binary tree over the base bins (the root is the whole period, each node's children
its two halves), with this rule, applied from the base bins up:

    a node is split  iff  one of its halves is split, or both halves hold at least
    `min_observations` observations and their rates differ significantly: the two-proportion
    z statistic |p1 - p2| / sqrt(p (1 - p) (1 / n1 + 1 / n2)), p the pooled rate, exceeds `z`.

So a short event is kept at the resolution where it shows (a node over an event centred on its
midpoint has halves of equal rates but split children), while a stretch of constant rate merges
into one wide bin. p(t) is the +1 fraction of the leaf holding t; a leaf without observations takes
the rate of its nearest ancestor that has some (0.5 for a feature never observed).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import _checks
from .base import Kernel, TemporalModel, make_model
from .histogram import SECONDS_RANGE, _bin_counts
from .registry import ModelSpec, Option, integer, number, register

__all__ = ["adaptive_histogram"]

MAX_DEPTH = 16
MAX_OBSERVATIONS = 2**31 - 1


class AdaptiveHistogramStats(NamedTuple):
    """observed: [F, 2**depth] int32 observations per base bin; matched: [F, 2**depth] int32 those
    with state +1."""

    observed: jax.Array
    matched: jax.Array


def adaptive_histogram(period: float = 604800.0, depth: int = 8, min_observations: int = 5,
                       z: float = 3.0) -> TemporalModel:
    """Adaptive histogram of (t mod period) over 2**depth base bins (default: the week in 256 bins
    of 39.4 minutes); predict gives P(state == +1) [F]. min_observations: the fewest observations
    in each half of a bin for it to split on its rates; z: the z statistic above which the halves'
    rates differ (3.0: about 0.3 % two-sided false splits per test)."""
    depth = _checks.count("depth", depth)
    if not 1 <= depth <= MAX_DEPTH:
        raise ValueError(f"depth must be in 1 .. {MAX_DEPTH} (2**depth base bins), got {depth}")
    # The base bins' width must be a normal float32 number too.
    period = _checks.within("period", period, SECONDS_RANGE[0] * (1 << depth), SECONDS_RANGE[1],
                            " s")
    min_observations = _checks.count("min_observations", min_observations)
    if not 1 <= min_observations <= MAX_OBSERVATIONS:
        raise ValueError(f"min_observations = {min_observations} is outside the supported range "
                         f"[1, {MAX_OBSERVATIONS}] (the counts are int32)")
    z = _checks.positive("z", z)
    bins = 1 << depth
    bin_width = period / bins

    bin_of, init, update = _bin_counts(AdaptiveHistogramStats, period, bin_width, bins)

    def predict(stats: AdaptiveHistogramStats, offsets: jax.Array) -> jax.Array:
        return jnp.take(leaf_rates(stats, min_observations, z), bin_of(offsets), axis=1)

    params = {"period": period, "depth": depth, "min_observations": min_observations, "z": z}
    return make_model("adaptive_histogram", params, Kernel(init, update, predict))


def leaf_rates(stats: AdaptiveHistogramStats, min_observations: int, z: float) -> jax.Array:
    """[F, B] the prediction of every base bin: the rate of the leaf holding it (module notes)."""
    observed = stats.observed.astype(jnp.float32)
    matched = stats.matched.astype(jnp.float32)
    levels = [(observed, matched, jnp.zeros(observed.shape, bool))]  # base bins: never split
    while levels[-1][0].shape[1] > 1:
        n, k, split = levels[-1]
        n1, n2, k1, k2 = n[:, 0::2], n[:, 1::2], k[:, 0::2], k[:, 1::2]
        pooled = (k1 + k2) / jnp.maximum(n1 + n2, 1.0)
        p1, p2 = k1 / jnp.maximum(n1, 1.0), k2 / jnp.maximum(n2, 1.0)
        variance = pooled * (1 - pooled) * (1 / jnp.maximum(n1, 1.0) + 1 / jnp.maximum(n2, 1.0))
        # |p1 - p2| > z sqrt(variance), squared; equal rates (variance 0 included) never split.
        differ = (p1 - p2) ** 2 > z * z * variance
        enough = (n1 >= min_observations) & (n2 >= min_observations)
        levels.append((n1 + n2, k1 + k2, (enough & differ) | split[:, 0::2] | split[:, 1::2]))
    # Top down: every node's rate (an empty node takes its parent's), and the rate of the leaf
    # above each node (a node whose parent is split is a leaf or below one).
    n, k, _ = levels[-1]
    rate = jnp.where(n > 0, k / jnp.maximum(n, 1.0), 0.5)
    leaf = rate
    for level in range(len(levels) - 2, -1, -1):
        n, k, _ = levels[level]
        parent_split = jnp.repeat(levels[level + 1][2], 2, axis=1)
        rate = jnp.where(n > 0, k / jnp.maximum(n, 1.0), jnp.repeat(rate, 2, axis=1))
        leaf = jnp.where(parent_split, rate, jnp.repeat(leaf, 2, axis=1))
    return leaf


register(ModelSpec(
    "adaptive_histogram", adaptive_histogram,
    options=(Option("period", number, "seconds of the period the bins divide (a week)"),
             Option("depth", integer, "2**depth base bins per period"),
             Option("min_observations", integer, "fewest observations per half to split"),
             Option("z", number, "z statistic above which two halves' rates differ")),
    examples={"adaptive_histogram": {"period": 86400.0, "depth": 6}},
    invalid=({"period": 0.0}, {"period": -1.0}, {"depth": 0}, {"depth": 17},
             {"min_observations": 0}, {"min_observations": 2**31}, {"period": 1e39},
             {"z": 0.0}, {"z": -1.0})))
