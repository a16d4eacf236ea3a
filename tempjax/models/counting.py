"""Counting models: static (no information), sum and weighted sum of the observed states."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import _checks
from ..history import Observations
from .base import Kernel, TemporalModel, make_model


class Counts(NamedTuple):
    """matched: [F] int32 number of +1 states; mismatched: [F] int32 number of -1 states."""

    matched: jax.Array
    mismatched: jax.Array


def _init(num_features: int) -> Counts:
    zeros = jnp.zeros(num_features, jnp.int32)
    return Counts(zeros, zeros)


def _update(counts: Counts, obs: Observations) -> Counts:
    # States are 0 wherever nothing was observed, so the mask is not needed.
    matched = jnp.sum(obs.states == 1, axis=1, dtype=jnp.int32)
    mismatched = jnp.sum(obs.states == -1, axis=1, dtype=jnp.int32)
    return Counts(counts.matched + matched, counts.mismatched + mismatched)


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
    return _counting_model(
        "weighted_sum", {"w": w},
        lambda c: c.matched.astype(jnp.float32) - w * c.mismatched.astype(jnp.float32))


def sum() -> TemporalModel:  # noqa: A001 - the model's name in the literature
    """Score = sum of the states = n+ - n-."""
    return _counting_model(
        "sum", {}, lambda c: (c.matched - c.mismatched).astype(jnp.float32))
