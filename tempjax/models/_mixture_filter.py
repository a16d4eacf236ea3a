"""Mixtures of persistence / emergence filters over a `_survival` prior, batched over features.

A persistence filter (Rosen et al.) with a K-component prior keeps one recursion per component
over the shared detector likelihood; an emergence filter is the persistence filter of "still
absent" (P_M, P_F replaced by 1 - P_F, 1 - P_M), predicting 1 minus its belief. The arithmetic
follows Perpetua's (Saavedra-Ruiz et al.) float32 implementation step for step, clipping included,
so that the models agree with it to float32 rounding:

    log_likelihood_n = log_likelihood_{n-1} + ln(1 - P_M if y_n else P_M)
    lower_0 = ln(P_F if y_0 else 1 - P_F) + ln(1 - S(u_0))
    lower_n = logaddexp(lower_{n-1}, log_likelihood_{n-1} + ln(S(u_{n-1}) - S(u_n)))
              + ln(P_F if y_n else 1 - P_F)
    evidence_n = logaddexp(lower_n, log_likelihood_n + ln S(u_n))
    p(present at t) = clip(exp(log_likelihood_N - evidence_N + ln S(t - t0)))

with u = t - t0 and ln(S(a) - S(b)) taken as ln 1e-10 where S(b) / S(a) is within 1e-5 of 1 for
every component at once (the original's joint test). The component weights are
tau_k = softmax_k(evidence_k + ln pi_k).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks
from .._time import earliest, to_offsets
from .base import Kernel, TemporalModel, make_model
from ._survival import LOG_HIGH, LOG_LOW, P_HIGH, P_LOW, SurvivalPrior, log_survival

# jnp.allclose's atol + rtol * 1, in numpy so that importing the module runs no JAX program.
_CLOSE = np.float32(1e-8) + np.float32(1e-5)


class FilterState(NamedTuple):
    """One mixture filter per feature (float32; times are offsets from the model's reference).

    start: initialization time t0 [F] (NaN: not started; +inf: an inactive emergence filter).
    latest: time of the latest observation [F] (t0 before any). log_likelihood [F]: ln p(Y | the
    feature never changed). lower, evidence [F, K]: the log lower evidence sum and log conditional
    evidence of each component. fresh [F] bool: no observation yet. pi [F, K]: mixing weights.
    """

    start: jax.Array
    latest: jax.Array
    log_likelihood: jax.Array
    lower: jax.Array
    evidence: jax.Array
    fresh: jax.Array
    pi: jax.Array


class Prior(NamedTuple):
    """A prior as kernel data: first, second [F, K] float32 (see `SurvivalPrior`)."""

    first: jax.Array
    second: jax.Array


def fresh_filter(start, pi) -> FilterState:
    """Filters initialised at `start` [F] with weights `pi` [F, K], before any observation."""
    zeros = jnp.zeros_like(pi)
    return FilterState(start, start, jnp.zeros_like(start), zeros, zeros,
                       jnp.ones(start.shape, bool), pi)


def detector(p_miss, p_false, emergence: bool):
    """The (P_M, P_F) the persistence recursion uses: swapped to 1 - P_F, 1 - P_M for emergence
    (in float32, as the original computes them)."""
    p_miss, p_false = jnp.asarray(p_miss, jnp.float32), jnp.asarray(p_false, jnp.float32)
    return (1 - p_false, 1 - p_miss) if emergence else (p_miss, p_false)


def observe(state: FilterState, prior: Prior, family: str, detected, time, p_miss, p_false,
            valid) -> FilterState:
    """Fold one observation per feature (detected [F] bool at `time` [F]) into the filters where
    `valid` [F]; (p_miss, p_false) as given by `detector`."""
    start = state.start[:, None]
    log_now = log_survival(family, time[:, None] - start, prior.first, prior.second)
    log_before = log_survival(family, state.latest[:, None] - start, prior.first, prior.second)
    ratio = jnp.exp(log_now - log_before)
    unchanged = jnp.all(jnp.abs(ratio - 1) <= _CLOSE, axis=1, keepdims=True)
    difference = jnp.nan_to_num(log_before + jnp.log1p(-ratio), nan=LOG_LOW, neginf=LOG_LOW,
                                posinf=LOG_HIGH)
    vanished = jnp.where(unchanged, LOG_LOW, difference)
    log_gone = jnp.log(jnp.where(detected, p_false, 1 - p_false))[:, None]
    continuing = _logaddexp(state.lower, state.log_likelihood[:, None] + vanished) + log_gone
    first = log_gone + jnp.log1p(-jnp.clip(jnp.exp(log_now), P_LOW, P_HIGH))
    lower = jnp.where(state.fresh[:, None], first, continuing)
    log_likelihood = state.log_likelihood + jnp.log(jnp.where(detected, 1 - p_miss, p_miss))
    evidence = _logaddexp(lower, log_likelihood[:, None] + log_now)
    new = FilterState(state.start, time, log_likelihood, lower, evidence,
                      jnp.zeros_like(state.fresh), state.pi)
    keep = valid & jnp.isfinite(state.start)   # an emergence filter at +inf is not updated
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(keep.reshape(keep.shape + (1,) * (a.ndim - 1)), a, b), new, state)


def log_weights(state: FilterState):
    """ln tau [F, K]: the components' posterior weights."""
    joint = state.evidence + jnp.log(state.pi)
    return joint - jax.scipy.special.logsumexp(joint, axis=1, keepdims=True)


def component_beliefs(state: FilterState, prior: Prior, family: str, times, emergence: bool):
    """p(present at times | component k) [F, K, ...] for times [F, ...] (at or after `latest`)."""
    extra = times.ndim - 1
    expand = (slice(None), slice(None)) + (None,) * extra
    log_s = log_survival(family, times[:, None] - state.start.reshape((-1, 1) + (1,) * extra),
                         prior.first[expand], prior.second[expand])
    persistent = jnp.clip(jnp.exp((state.log_likelihood[:, None] - state.evidence)[expand]
                                  + log_s), P_LOW, P_HIGH)
    if not emergence:
        return persistent
    emerged = jnp.nan_to_num(1 - persistent, nan=P_LOW, neginf=P_LOW, posinf=P_HIGH)
    inactive = jnp.isinf(state.latest).reshape((-1, 1) + (1,) * extra)
    return jnp.where(inactive, 0.0, emerged)


def fresh_belief(family: str, elapsed, first, second, emergence: bool):
    """The belief of a filter with no observation, `elapsed` after its initialization."""
    persistent = jnp.clip(jnp.exp(log_survival(family, elapsed, first, second)), P_LOW, P_HIGH)
    if not emergence:
        return persistent
    return jnp.nan_to_num(1 - persistent, nan=P_LOW, neginf=P_LOW, posinf=P_HIGH)


def mode_belief(state: FilterState, prior: Prior, family: str, times, emergence: bool):
    """The belief of each feature's highest-weight component (first on ties) [F, ...]."""
    beliefs = component_beliefs(state, prior, family, times, emergence)
    best = jnp.argmax(log_weights(state), axis=1)
    return jnp.take_along_axis(beliefs, best.reshape((-1, 1) + (1,) * (beliefs.ndim - 2)),
                               axis=1)[:, 0]


def _logaddexp(a, b):
    # The original's form (max + log of the two shifted exponentials), for equal rounding.
    top = jnp.maximum(a, b)
    return jnp.log(jnp.exp(a - top) + jnp.exp(b - top)) + top


# -- the persistence-mixture and emergence models ------------------------------------------------


class MixtureStats(NamedTuple):
    """State of a mixture-filter model: `filter` (FilterState), `prior` (Prior) and the detector's
    p_miss, p_false [F] (already swapped for an emergence filter)."""

    filter: FilterState
    prior: Prior
    p_miss: jax.Array
    p_false: jax.Array

    @property
    def latest(self):
        """Time of each feature's latest observation (what the time-order check reads)."""
        return self.filter.latest


def filter_model(name: str, prior: SurvivalPrior, P_M, P_F, emergence: bool,  # noqa: N803
                 check) -> TemporalModel:
    """A model of one mixture filter per feature over `prior` (validated SurvivalPrior); P_M, P_F
    scalars or [F] validated probabilities."""
    family = prior.family
    per_feature = {key: value.size for key, value in (("P_M", P_M), ("P_F", P_F))
                   if value.ndim == 1}
    if prior.num_features is not None:
        per_feature["prior"] = prior.num_features
    if len(set(per_feature.values())) > 1:
        raise ValueError(f"per-feature parameters must have one length, got {per_feature}")

    def init_options(num_features, padded, initialization_time=None):
        for key, size in per_feature.items():
            _checks.check_same("num_features", num_features, f"the length of {key}", size)
        first, second, weights = prior.arrays(num_features, padded)
        reference, start = start_times(num_features, padded, initialization_time)
        p_miss, p_false = (np.resize(np.broadcast_to(value, (num_features,)), padded)
                           .astype(np.float32) for value in (P_M, P_F))
        return reference, {"start": start, "first": first, "second": second, "weights": weights,
                           "p_miss": p_miss, "p_false": p_false}

    def init(num_features, start, first, second, weights, p_miss, p_false):
        del num_features
        p_miss, p_false = detector(p_miss, p_false, emergence)
        return MixtureStats(fresh_filter(start, weights), Prior(first, second), p_miss, p_false)

    def update(stats: MixtureStats, obs):
        def step(state, row):
            times, valid, states = row
            if obs.group is not None:
                times, valid = times[obs.group], valid[obs.group]
            state = start_where_unset(state, times, valid)
            return observe(state, stats.prior, family, states == 1, times, stats.p_miss,
                           stats.p_false, valid), None

        state, _ = jax.lax.scan(step, stats.filter, (obs.times.T, obs.mask.T, obs.states.T))
        return stats._replace(filter=state)

    def predict(stats: MixtureStats, offsets):
        state = stats.filter
        started = ~jnp.isnan(state.start)
        times = jnp.maximum(offsets[None, :], state.latest[:, None])
        # A filter not started yet predicts as one started at the query time (elapsed 0).
        state = state._replace(start=jnp.where(started, state.start, 0.0))
        times = jnp.where(started[:, None], times, 0.0)
        return mode_belief(state, stats.prior, family, times, emergence)

    params = {"prior": prior, "P_M": P_M, "P_F": P_F}
    return make_model(name, params, Kernel(init, update, predict), check, init_options)


def start_where_unset(state: FilterState, times, valid) -> FilterState:
    """Filters not started yet (start NaN) start at their first valid observation."""
    unset = valid & jnp.isnan(state.start)
    return state._replace(start=jnp.where(unset, times, state.start),
                          latest=jnp.where(unset, times, state.latest))


def start_times(num_features: int, padded: int, initialization_time):
    """(reference, start [padded] float32 offsets, NaN where unset) of init's option."""
    start = np.full(padded, np.nan, np.float32)
    if initialization_time is None:
        return None, start
    times = _checks.as_numeric("initialization_time", initialization_time)
    if times.ndim > 1 or (times.ndim == 1 and len(times) != num_features):
        raise ValueError(f"initialization_time must be a scalar or have shape ({num_features},), "
                         f"got {times.shape}")
    _checks.check_finite("initialization_time", times)
    times = np.broadcast_to(times, (num_features,))
    reference = earliest(times)
    start[:num_features] = to_offsets(times, reference)
    return reference, start
