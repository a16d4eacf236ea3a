"""Counting models: static (no information), sum and weighted sum of the observed states."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import _checks
from ..history import Observations
from .base import Kernel, TemporalModel, make_model
from .registry import ModelSpec, Option, number, register

__all__ = ["static", "sum", "weighted_sum"]

W_RANGE = (float(np.finfo(np.float32).tiny), float(np.finfo(np.float32).max))


class Counts(NamedTuple):
    """matched: [F] int32 number of +1 states; mismatched: [F] int32 number of -1 states."""

    matched: jax.Array
    mismatched: jax.Array


def _init(num_features: int) -> Counts:
    zeros = jnp.zeros(num_features, jnp.int32)
    return Counts(zeros, zeros)


def _update(counts: Counts, obs: Observations) -> Counts:
    # States are 0 wherever nothing was observed, so the mask is not needed.
    nonzero, mismatched = tally(obs.states)
    return Counts(counts.matched + nonzero - mismatched, counts.mismatched + mismatched)


def tally(states: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(number of nonzero states, number of -1 states) of every row of int8 `states` [F, T].

    Counting `states == 1` with an int32 sum widens every byte, which XLA:CPU does several times
    slower than it reads the array. Instead the bytes 0x01 (+1) and 0xFF (-1), masked with 0x11,
    become a nibble pair (low: observed and nonzero, high: -1); groups of up to 8 rows of 16 bytes
    are summed in uint8 (at most 8 per nibble, so no carry), and only the 16 times smaller result
    is widened and summed, both counts packed in one int32 while they fit in 16 bits. Rows of at
    most 15 states (one or a few visits) are summed in uint8 directly.
    """
    features, steps = states.shape
    codes = lax.bitcast_convert_type(states, jnp.uint8) & jnp.uint8(0x11)
    if steps < 16:
        packed = jnp.sum(codes, axis=1, dtype=jnp.uint8).astype(jnp.int32)
        return packed & 15, packed >> 4
    if steps % _LANES == 0 and steps > _LANES:
        rows = steps // _LANES
        group = max(d for d in range(1, _GROUP + 1) if rows % d == 0)
        codes = jnp.sum(codes.reshape(features, rows // group, group, _LANES), axis=2,
                        dtype=jnp.uint8).reshape(features, -1)
    wide = codes.astype(jnp.int32)
    if steps < 1 << 15:
        packed = jnp.sum((wide & 15) + ((wide >> 4) << 16), axis=1)
        return packed & 0xFFFF, packed >> 16
    return jnp.sum(wide & 15, axis=1), jnp.sum(wide >> 4, axis=1)


_LANES = 16  # bytes summed side by side
_GROUP = 8   # rows summed per nibble (at most 15)


def _counting_model(name: str, params: dict, score) -> TemporalModel:
    def predict(counts: Counts, offsets: jax.Array) -> jax.Array:
        return jnp.broadcast_to(score(counts)[:, None], (len(counts.matched), len(offsets)))

    return make_model(name, params, Kernel(_init, _update, predict))


def static() -> TemporalModel:
    """Score 1 for every feature: the unfiltered baseline."""
    return _counting_model("static", {}, lambda c: jnp.ones(c.matched.shape, jnp.float32))


def weighted_sum(w: float = 2.0) -> TemporalModel:
    """Score n+ - w n- (correct matches minus w times incorrect ones; unmatched add nothing)."""
    w = _checks.non_negative("w", w)
    if w != 0.0:  # float32 would round it to inf (every mismatched feature tied) or to 0
        w = _checks.within("w", w, W_RANGE[0], W_RANGE[1])
    return _counting_model(
        "weighted_sum", {"w": w},
        lambda c: c.matched.astype(jnp.float32) - w * c.mismatched.astype(jnp.float32))


def sum() -> TemporalModel:  # noqa: A001 - the model's name in the literature
    """Score = sum of the states = n+ - n-."""
    return _counting_model(
        "sum", {}, lambda c: (c.matched - c.mismatched).astype(jnp.float32))


register(ModelSpec("static", static))
register(ModelSpec("sum", sum))
register(ModelSpec(
    "weighted_sum", weighted_sum,
    options=(Option("w", number, "weight of an incorrect match (score n+ - w n-)"),),
    examples={"weighted_sum": {"w": 2.0}}, invalid=({"w": -1.0}, {"w": float("nan")}, {"w": 1e39}, {"w": 1e-50})))
