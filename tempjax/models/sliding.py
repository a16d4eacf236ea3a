"""Sliding (exponentially weighted) average of the observed states."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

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
        if obs.group is not None:
            row_latest, row_weights = row_latest[obs.group], row_weights[obs.group]
        latest = jnp.maximum(stats.latest, row_latest)
        scale = _decay(latest, row_latest, tau)
        old = _decay(latest, stats.latest, tau)
        return SlidingStats(
            latest,
            old * stats.weighted_states + scale * jnp.sum(row_weights * obs.states, axis=1),
            old * stats.weights + scale * jnp.sum(row_weights, axis=1))

    def predict(stats: SlidingStats, offsets: jax.Array) -> jax.Array:
        positive = stats.weights > 0
        score = jnp.where(positive, stats.weighted_states / jnp.where(positive, stats.weights, 1.0),
                          0.0)
        return jnp.broadcast_to(score[:, None], (len(score), len(offsets)))

    return make_model("sliding_average", {"tau": tau}, Kernel(init, update, predict))


def _decay(latest: jax.Array, earlier: jax.Array, tau: float) -> jax.Array:
    """exp(-(latest - earlier) / tau), 0 where `earlier` is -inf (nothing observed)."""
    finite = jnp.isfinite(earlier)
    return jnp.where(finite, jnp.exp((jnp.where(finite, earlier, latest) - latest) / tau), 0.0)
