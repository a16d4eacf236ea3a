"""Sliding (exponentially weighted) average of the observed states."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .. import _checks
from ..history import Observations
from .base import Kernel, TemporalModel, make_model


class SlidingStats(NamedTuple):
    """Sums relative to each feature's latest observation, so nothing overflows or underflows.

    latest: [F] float32 offset of the latest valid observation (-inf: none yet).
    weighted_states: [F] sum of exp(-(latest - t_i) / tau) s_i. weights: [F] sum of exp(-(latest - t_i) / tau).
    """

    latest: jax.Array
    weighted_states: jax.Array
    weights: jax.Array


def sliding_average(tau: float = 43200.0) -> TemporalModel:
    """Score = sum_i e^{-(t - t_i)/tau} s_i / sum_i e^{-(t - t_i)/tau}; 0 without observations.

    tau: time constant in seconds (> 0). The e^{-(t - latest)/tau} factor is common to both sums, so the
    score does not depend on t once every observation is in the past.
    """
    tau = _checks.positive("tau", tau)

    def init(num_features: int) -> SlidingStats:
        zeros = jnp.zeros(num_features, jnp.float32)
        return SlidingStats(jnp.full(num_features, -jnp.inf, jnp.float32), zeros, zeros)

    def update(stats: SlidingStats, obs: Observations) -> SlidingStats:
        # Weights are computed per row of `times` (a map, or a feature in the event layout) relative
        # to that row's latest observation, then rescaled per feature: the map layout forms no
        # [F, T] float array.
        row_latest = jnp.max(jnp.where(obs.mask, obs.times, -jnp.inf), axis=1)
        row_weights = jnp.where(obs.mask, jnp.exp((obs.times - row_latest[:, None]) / tau), 0.0)
        row_total = jnp.sum(row_weights, axis=1)
        if obs.group is None:
            weighted = jnp.sum(row_weights * obs.states, axis=1)
        else:
            weighted = _weighted_by_group(row_weights, obs.group, obs.states)
            row_latest, row_total = row_latest[obs.group], row_total[obs.group]
        latest = jnp.maximum(stats.latest, row_latest)
        scale = _decay(latest, row_latest, tau)
        old = _decay(latest, stats.latest, tau)
        return SlidingStats(latest, old * stats.weighted_states + scale * weighted,
                            old * stats.weights + scale * row_total)

    def predict(stats: SlidingStats, offsets: jax.Array) -> jax.Array:
        positive = stats.weights > 0
        score = jnp.where(positive, stats.weighted_states / jnp.where(positive, stats.weights, 1.0),
                          0.0)
        return jnp.broadcast_to(score[:, None], (len(score), len(offsets)))

    return make_model("sliding_average", {"tau": tau}, Kernel(init, update, predict))


def _weighted_by_group(row_weights: jax.Array, group: jax.Array, states: jax.Array) -> jax.Array:
    """sum_t row_weights[group[f], t] * states[f, t] for every feature f: [F] float32.

    Gathered whole, `row_weights[group]` is an [F, T] float array (4 bytes per state), and fused
    into the reduction XLA:CPU evaluates the gather element by element; its float reductions along
    a row are also one serial chain of additions. So blocks of features are done one at a time:
    gather the block's weight rows, multiply by the states (vectorised), and reduce each row with
    a matrix-vector product, all in cache.
    """
    features, steps = states.shape
    block = min(features, _BLOCK)
    whole = features - features % block
    ones = jnp.ones(steps, jnp.float32)

    def one_block(block_states_and_group):
        block_states, block_group = block_states_and_group
        weights = lax.optimization_barrier(row_weights[block_group])
        return jnp.dot(weights * block_states, ones, precision=lax.Precision.HIGHEST)

    weighted = lax.map(one_block, (states[:whole].reshape(-1, block, steps),
                                   group[:whole].reshape(-1, block))).reshape(-1)
    if whole < features:
        weighted = jnp.concatenate([weighted, one_block((states[whole:], group[whole:]))])
    return weighted


_BLOCK = 2048  # features per gathered block: 1 MB of float32 weights at 128 steps


def _decay(latest: jax.Array, earlier: jax.Array, tau: float) -> jax.Array:
    """exp(-(latest - earlier) / tau), 0 where `earlier` is -inf (nothing observed)."""
    finite = jnp.isfinite(earlier)
    return jnp.where(finite, jnp.exp((jnp.where(finite, earlier, latest) - latest) / tau), 0.0)
