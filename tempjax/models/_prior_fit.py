"""Survival priors learned from histories: mixtures fitted to each feature's phase durations.

A feature's valid observations split into phases, maximal runs of equal detector output (detected =
state +1). A phase begins halfway between the last observation of the previous phase and its own
first one (the first phase at the feature's first observation) and lasts until the next phase
begins; the last phase is right-censored at the last observation. The presence phases give the
persistence prior, the absence phases the emergence prior.

Each feature's mixture maximises the censored log-likelihood sum(log f(d)) + sum(log S(d_censored))
with optax's Adam on unconstrained parameters (log rates, log spreads, mixing logits), all
features at once in one compiled call, from starts at the quantiles of the feature's durations;
the number of components is chosen per feature by BIC, -2 log L + p ln n.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.scipy.stats import norm

from .._time import bucket
from ._survival import (FAMILIES, SurvivalPrior, check_family, exponential_prior,
                        lognormal_prior, weibull_prior)

_STEPS = 600          # Adam steps per fit
_LEARNING_RATE = 0.05
_FLOOR = 1e-3         # s: shorter durations are taken as this (log densities stay finite)


def phase_durations(states: np.ndarray, times: np.ndarray, mask: np.ndarray):
    """Phases of each feature's observations ([F, T], valid times not decreasing).

    Returns durations [F, R] float64 (s), present [F, R] (a presence phase), censored [F, R] (the
    last phase) and valid [F, R], R the most phases of any feature.
    """
    features, steps = states.shape
    order = np.argsort(~mask, axis=1, kind="stable")          # valid observations first
    rows = np.arange(features)[:, None]
    detected, when, valid = (states == 1)[rows, order], times[rows, order], mask[rows, order]
    count = valid.sum(axis=1)
    change = np.zeros((features, steps), bool)
    change[:, 0] = count > 0
    change[:, 1:] = valid[:, 1:] & (detected[:, 1:] != detected[:, :-1])
    phases = np.maximum(change.sum(axis=1), 1)
    width = int(phases.max()) if features else 1
    durations = np.zeros((features, width))
    present = np.zeros((features, width), bool)
    censored = np.zeros((features, width), bool)
    valid_phase = np.zeros((features, width), bool)
    starts = np.where(change, when, np.nan)
    starts[:, 1:] = np.where(change[:, 1:], 0.5 * (when[:, 1:] + when[:, :-1]), np.nan)
    starts[:, 0] = when[:, 0]
    last = when[np.arange(features), np.maximum(count - 1, 0)]
    for feature in np.flatnonzero(count):
        at = np.flatnonzero(change[feature])
        begin = starts[feature, at]
        end = np.append(begin[1:], last[feature])
        size = len(at)
        durations[feature, :size] = end - begin
        present[feature, :size] = detected[feature, at]
        censored[feature, size - 1] = True
        valid_phase[feature, :size] = True
    return durations, present, censored, valid_phase


def _log_components(family: str, params, log_u, u):
    """(log f, log S) [F, K, R] of every component (unclipped) at durations u [F, 1, R]."""
    first, second = params
    if family == "exponential":
        log_rate = first[..., None]
        rate = jnp.exp(log_rate)
        return log_rate - rate * u, -rate * u
    if family == "lognormal":
        mean, spread = first[..., None], jnp.exp(second[..., None])
        z = (log_u - mean) / spread
        return norm.logpdf(z) - jnp.log(spread) - log_u, norm.logsf(z)
    log_shape, log_scale = first[..., None], second[..., None]
    power = jnp.exp(jnp.exp(log_shape) * (log_u - log_scale))
    return (log_shape - log_scale + (jnp.exp(log_shape) - 1) * (log_u - log_scale) - power,
            -power)


def _log_likelihood(family, params, logits, log_u, u, censored, valid):
    """[F] censored log-likelihood of each feature's durations."""
    log_f, log_s = _log_components(family, params, log_u, u)
    log_pi = jax.nn.log_softmax(logits, axis=1)[..., None]
    terms = jax.scipy.special.logsumexp(log_pi + jnp.where(censored[:, None], log_s, log_f),
                                        axis=1)
    return jnp.where(valid, terms, 0.0).sum(axis=1)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _fit(family: str, components: int, durations, censored, valid):
    """Maximum-likelihood mixtures [F, K]: ((first, second), logits, log-likelihood [F])."""
    u = jnp.maximum(durations, _FLOOR)[:, None, :]
    log_u = jnp.log(u)
    # Starts at the quantiles of each feature's (log) durations.
    masked = jnp.where(valid, jnp.log(jnp.maximum(durations, _FLOOR)), jnp.nan)
    levels = (jnp.arange(components) + 0.5) / components
    quantiles = jnp.nanquantile(masked, levels, axis=1).T                      # [F, K]
    quantiles = jnp.where(jnp.isnan(quantiles), 0.0, quantiles)
    spread = jnp.nan_to_num(jnp.nanstd(masked, axis=1, keepdims=True), nan=1.0)
    spread = jnp.broadcast_to(jnp.log(jnp.maximum(spread / components, 0.1)), quantiles.shape)
    if family == "exponential":
        params = (-quantiles, jnp.zeros_like(quantiles))
    elif family == "lognormal":
        params = (quantiles, spread)
    else:
        params = (jnp.zeros_like(quantiles), quantiles)
    logits = jnp.zeros_like(quantiles)
    counts = jnp.maximum(valid.sum(axis=1), 1)

    def loss(variables):
        params, logits = variables
        return -(_log_likelihood(family, params, logits, log_u, u, censored, valid)
                 / counts).sum()

    optimiser = optax.adam(_LEARNING_RATE)
    variables = (params, logits)

    def step(carry, _):
        variables, state = carry
        gradient = jax.grad(loss)(variables)
        if family == "exponential":  # the unused second parameter stays put
            gradient = ((gradient[0][0], jnp.zeros_like(gradient[0][1])), gradient[1])
        updates, state = optimiser.update(gradient, state, variables)
        return (optax.apply_updates(variables, updates), state), None

    (variables, _), _ = jax.lax.scan(step, (variables, optimiser.init(variables)), None,
                                     length=_STEPS)
    params, logits = variables
    return params, logits, _log_likelihood(family, params, logits, log_u, u, censored, valid)


def fit_priors(family: str, durations, censored, valid, max_components: int) -> SurvivalPrior:
    """Per-feature priors [F, max_components] fitted to phase durations [F, R] (padded with
    zero-weight copies of the first component where BIC chose fewer components). A feature with
    no phase gets the prior fitted to every feature's phases together."""
    family = check_family(family)
    # Phases padded to a shape bucket: histories of similar sizes share the compiled fits.
    width = np.shape(durations)[1]
    pad = ((0, 0), (0, bucket(width) - width))
    durations, censored, valid = (np.pad(np.asarray(a), pad) for a in (durations, censored,
                                                                         valid))
    empty = ~valid.any(axis=1)
    if empty.all():
        raise ValueError("the history has no phase to learn this prior from")
    prior = _select(family, durations, censored, valid, max_components)
    if empty.any():
        total = int(valid.sum())
        pad = ((0, 0), (0, bucket(total) - total))
        pooled = _select(family, np.pad(durations[valid][None], pad),
                         np.pad(censored[valid][None], pad),
                         np.pad(np.ones((1, total), bool), pad), max_components)
        prior = SurvivalPrior(family, *(np.where(empty[:, None], shared, own) for own, shared in
                                        zip(prior[1:], pooled[1:])))
    # Through the constructors: a fit that went wrong is a ValueError, never a bad prior.
    if family == "exponential":
        return exponential_prior(prior.first, prior.weights)
    build = lognormal_prior if family == "lognormal" else weibull_prior
    return build(prior.first, prior.second, prior.weights)


def _select(family: str, durations, censored, valid, max_components: int) -> SurvivalPrior:
    arguments = (jnp.asarray(durations, jnp.float32), jnp.asarray(censored),
                 jnp.asarray(valid))
    count = np.maximum(np.asarray(valid).sum(axis=1), 1)
    per_component = 1 if FAMILIES[family][1] is None else 2
    best_score = np.full(len(count), np.inf)
    first = np.zeros((len(count), max_components))
    second = np.zeros_like(first)
    weights = np.zeros_like(first)
    for components in range(1, max_components + 1):
        (raw_first, raw_second), logits, log_likelihood = jax.tree_util.tree_map(
            lambda a: np.asarray(a, np.float64), _fit(family, components, *arguments))
        parameters = components * per_component + components - 1
        score = -2 * log_likelihood + parameters * np.log(count)
        better = score < best_score
        best_score = np.where(better, score, best_score)
        natural = _natural(family, raw_first, raw_second)
        pi = np.exp(logits - logits.max(axis=1, keepdims=True))
        pi /= pi.sum(axis=1, keepdims=True)
        padding = max_components - components
        for target, values, fill in ((first, natural[0], natural[0][:, :1]),
                                     (second, natural[1], natural[1][:, :1]),
                                     (weights, pi, np.zeros((len(pi), 1)))):
            padded = np.concatenate([values, np.repeat(fill, padding, axis=1)], axis=1)
            target[better] = padded[better]
    return SurvivalPrior(family, first, second, weights)


def _natural(family: str, first, second):
    """The prior's parameters (see SurvivalPrior) of the unconstrained ones."""
    if family == "exponential":
        return np.exp(first), np.zeros_like(second)
    if family == "lognormal":
        return first, np.exp(second)
    return np.exp(first), np.exp(second)
