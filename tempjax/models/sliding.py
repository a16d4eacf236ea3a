"""Sliding (exponentially weighted) average of the observed states."""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import _checks, _native
from ..history import Observations
from .base import Kernel, TemporalModel, make_model
from .registry import ModelSpec, Option, number, register

__all__ = ["sliding_average"]


class SlidingStats(NamedTuple):
    """Sums relative to each feature's latest observation, so nothing overflows or underflows.

    latest: [F] float32 offset of the latest valid observation (-inf: none yet).
    weighted_states: [F] sum of exp(-(latest - t_i) / tau) s_i. weights: [F] sum of exp(-(latest - t_i) / tau).
    """

    latest: jax.Array
    weighted_states: jax.Array
    weights: jax.Array


TAU_RANGE = (float(np.finfo(np.float32).tiny), float(np.finfo(np.float32).max))


def sliding_average(tau: float = 43200.0) -> TemporalModel:
    """Score = sum_i e^{-(t - t_i)/tau} s_i / sum_i e^{-(t - t_i)/tau}; 0 without observations.

    tau: time constant in seconds (> 0). The e^{-(t - latest)/tau} factor is common to both sums, so the
    score does not depend on t once every observation is in the past.
    """
    tau = _checks.positive("tau", tau)
    # tau is a float32 on the device: below float32's smallest normal number it is 0 (every
    # weight NaN), above its largest it is infinite.
    tau = _checks.within("tau", tau, TAU_RANGE[0], TAU_RANGE[1], " s")

    def init(num_features: int) -> SlidingStats:
        zeros = jnp.zeros(num_features, jnp.float32)
        return SlidingStats(jnp.full(num_features, -jnp.inf, jnp.float32), zeros, zeros)

    def update(stats: SlidingStats, obs: Observations) -> SlidingStats:
        # Weights are computed per row of `times` (a map, or a feature in the event layout) relative
        # to that row's latest observation, then rescaled per feature: the map layout forms no
        # [F, T] float array.
        if obs.group is None:
            latest, total, weighted = _event_sums(obs.times, obs.mask, obs.states, tau)
        else:
            latest, weights, total = _row_weights(obs.times, obs.mask, tau)
            weighted = _weighted_by_group(weights, obs.group, obs.states)
            latest, total = latest[obs.group], total[obs.group]
        # One exponential per feature: the older of the stored and the new sums decays to the
        # later latest observation. -inf (nothing observed) on one side decays to 0; on both, the
        # gap is NaN and the sums stay 0.
        gap = stats.latest - latest
        decay = jnp.where(jnp.isnan(gap), 0.0, jnp.exp(-jnp.abs(gap) / tau))
        stored_is_later = gap > 0
        old = jnp.where(stored_is_later, 1.0, decay)
        scale = jnp.where(stored_is_later, decay, 1.0)
        return SlidingStats(jnp.maximum(stats.latest, latest),
                            old * stats.weighted_states + scale * weighted,
                            old * stats.weights + scale * total)

    def predict(stats: SlidingStats, offsets: jax.Array) -> jax.Array:
        positive = stats.weights > 0
        score = jnp.where(positive, stats.weighted_states / jnp.where(positive, stats.weights, 1.0),
                          0.0)
        return jnp.broadcast_to(score[:, None], (len(score), len(offsets)))

    return make_model("sliding_average", {"tau": tau}, Kernel(init, update, predict))


def _row_weights(times: jax.Array, mask: jax.Array, tau: float):
    """Per row: latest valid time [R] (-inf: none), weights exp((t - latest) / tau) [R, T] (0 where
    not valid) and their sum [R]."""
    latest = jnp.max(jnp.where(mask, times, -jnp.inf), axis=1)
    weights = jnp.where(mask, jnp.exp((times - latest[:, None]) / tau), 0.0)
    return latest, weights, _row_sum(weights)


def _weighted_by_group(row_weights: jax.Array, group: jax.Array, states: jax.Array) -> jax.Array:
    """sum_t row_weights[group[f], t] * states[f, t] for every feature f: [F] float32."""
    cpu = _native.weighted_by_group if _native.available() else _weighted_in_blocks
    return lax.platform_dependent(row_weights, group, states, cpu=cpu, default=_weighted_gathered)


def _weighted_gathered(row_weights, group, states):
    # A GPU fuses the gather into the reduction.
    return jnp.sum(row_weights[group] * states, axis=1)


def _weighted_in_blocks(row_weights, group, states):
    """`_weighted_gathered` for XLA:CPU where the C++ kernel is not available. XLA:CPU evaluates
    a gather fused into a reduction element by element (and whole, `row_weights[group]` is an
    [F, T] float array, 4 bytes per state). A block of features at a time: gather its weight
    rows, multiply by the states, reduce, all in cache."""
    def block(block_group, block_states):
        weights = lax.optimization_barrier(row_weights[block_group])
        return _row_sum(weights * block_states)

    return _in_blocks(block, group, states)


def _event_sums(times, mask, states, tau: float):
    """Event layout (a row per feature): (latest [F], sum of weights [F], weighted states [F])."""
    rows = functools.partial(_event_rows, tau=tau)
    # On a CPU a block of features at a time, so that no [F, T] float array is formed.
    return lax.platform_dependent(times, mask, states, default=rows,
                                  cpu=lambda *arrays: _in_blocks(rows, *arrays))


def _event_rows(times, mask, states, tau: float):
    latest, weights, total = _row_weights(times, mask, tau)
    return latest, total, _row_sum(weights * states)


def _row_sum(values: jax.Array) -> jax.Array:
    """Sum over the last axis as a matrix-vector product: XLA:CPU reduces a float row in one serial
    chain of additions, several times slower than the product."""
    ones = jnp.ones(values.shape[-1], values.dtype)
    return jnp.dot(values, ones, precision=lax.Precision.HIGHEST)


def _in_blocks(function, *arrays):
    """`function(*arrays)` evaluated on blocks of rows one after the other (the outputs are per
    row), each block holding about `_BLOCK_VALUES` values of the widest array, so that it stays in
    cache."""
    rows = len(arrays[0])
    width = max(int(np.prod(a.shape[1:])) for a in arrays)
    block = max(min(rows, _BLOCK_VALUES // max(width, 1)), 1)
    whole = rows - rows % block
    outputs = lax.map(lambda blocks: function(*blocks),
                      tuple(a[:whole].reshape(-1, block, *a.shape[1:]) for a in arrays))
    outputs = jax.tree_util.tree_map(lambda o: o.reshape(-1, *o.shape[2:]), outputs)
    if whole < rows:
        rest = function(*(a[whole:] for a in arrays))
        outputs = jax.tree_util.tree_map(lambda o, r: jnp.concatenate([o, r]), outputs, rest)
    return outputs


_BLOCK_VALUES = 1 << 18  # per block: 1 MB of float32 weights (2048 features at 128 steps)


register(ModelSpec(
    "sliding_average", sliding_average,
    options=(Option("tau", number, "time constant in seconds"),),
    examples={"sliding_average": {"tau": 43200.0}},
    invalid=({"tau": 0.0}, {"tau": -5.0}, {"tau": float("inf")}, {"tau": 1e-50})))
