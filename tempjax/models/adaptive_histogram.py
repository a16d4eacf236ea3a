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
        query = bin_of(offsets)
        if query.shape[0] <= bins:
            return leaf_rates(stats, query, min_observations, z)
        # More times than bins: every bin once, then each time's.
        every = leaf_rates(stats, jnp.arange(bins, dtype=jnp.int32), min_observations, z)
        return jnp.take(every, query, axis=1)

    params = {"period": period, "depth": depth, "min_observations": min_observations, "z": z}
    return make_model("adaptive_histogram", params, Kernel(init, update, predict))


def leaf_rates(stats: AdaptiveHistogramStats, bins: jax.Array, min_observations: int,
               z: float) -> jax.Array:
    """[F, Q] the prediction of the base bins `bins` [Q] int32: the rate of the leaf holding each
    (module notes).

    One loop step per level, so that the program does not grow with the depth: the nodes of
    level l fill the first B >> l columns of arrays of one width (the rest is not read).
    Splits only propagate upwards, so the leaf holding a bin is the highest unsplit node above
    it, and its rate (an empty node taking its parent's) is that of the first node with
    observations from the leaf up: the first level, going up, whose parent is split and which
    holds observations, else the root's. Only the asked bins follow their nodes.
    """
    def merge(l, n, k, split, rate):
        # Level l ([F, W] nodes in the first columns) into level l + 1 ([F, W / 2]).
        n1, n2, k1, k2 = n[:, 0::2], n[:, 1::2], k[:, 0::2], k[:, 1::2]
        pooled = (k1 + k2) / jnp.maximum(n1 + n2, 1.0)
        p1, p2 = k1 / jnp.maximum(n1, 1.0), k2 / jnp.maximum(n2, 1.0)
        variance = pooled * (1 - pooled) * (1 / jnp.maximum(n1, 1.0) + 1 / jnp.maximum(n2, 1.0))
        # |p1 - p2| > z sqrt(variance), squared; equal rates (variance 0 included) never split.
        differ = (p1 - p2) ** 2 > z * z * variance
        enough = (n1 >= min_observations) & (n2 >= min_observations)
        parent = (enough & differ) | split[:, 0::2] | split[:, 1::2]
        # rate: the bin's leaf rate once found, -1 (no rate is negative) before.
        node_rate = jnp.where(n > 0, k / jnp.maximum(n, 1.0), -1.0)
        take = jnp.take(parent, bins >> (l + 1), axis=1) & (rate < 0)
        rate = jnp.where(take, jnp.take(node_rate, bins >> l, axis=1), rate)
        return n1 + n2, k1 + k2, parent, rate

    depth = stats.observed.shape[1].bit_length() - 1
    carry = (stats.observed.astype(jnp.float32), stats.matched.astype(jnp.float32),
             jnp.zeros(stats.observed.shape, bool),  # base bins are never split
             jnp.full((stats.observed.shape[0], bins.shape[0]), -1.0))
    # The widest level, half of the work, at its own width: the loop keeps one width, so each of
    # its levels costs as much as its first. The loop's body is traced on two columns or more:
    # depth 1 leaves its one level to it.
    first = 1 if depth > 1 else 0
    if first:
        carry = merge(0, *carry)

    def level(l, carry):
        n, k, split, rate = merge(l, *carry)
        return jnp.tile(n, 2), jnp.tile(k, 2), jnp.tile(split, 2), rate

    n, k, _, rate = jax.lax.fori_loop(first, depth, level, carry)
    root = jnp.where(n[:, :1] > 0, k[:, :1] / jnp.maximum(n[:, :1], 1.0), 0.5)
    return jnp.where(rate < 0, root, rate)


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
