"""The persistence filter (Rosen, Mason & Leonard, ICRA 2016): P(a feature still exists at t).

A feature exists from its initialization time t0 until an unknown time T with prior
P(T - t0 > t) = S(t), the general-purpose survival function
S(t) = [E1(lambda_l t) - E1(lambda_u t)] / ln(lambda_u / lambda_l). Every valid observation is a
detector output y = (state == +1) with P(y | exists) = 1 - P_M and P(y | gone) = P_F. After
observations y_1..y_N at t_1 <= ... <= t_N the posterior is

    P(T > t | Y) = p(Y | T >= t_N) S(t - t0) / p(Y),   t >= t_N,

where p(Y) = L_N + p(Y | T >= t_N) S(t_N - t0) and Rosen's lower partial sum obeys, with L_0 = 0,
L_n = p(y_n | gone) [L_{n-1} + p(Y_{1:n-1} | T >= t_{n-1}) (S(t_{n-1} - t0) - S(t_n - t0))].
The filter keeps r_N = log(L_N / p(Y | T >= t_N)), for which the recursion reads

    r_n = log(p(y_n | gone) / p(y_n | exists)) + logaddexp(r_{n-1}, log(S(t_{n-1}) - S(t_n))),

and P(T > t | Y) = exp(log S(t - t0) - logaddexp(r_N, log S(t_N - t0))): everything is in log
space, so nothing underflows however long a feature has been observed, and the log-likelihoods,
which grow with every observation, never need to be subtracted from one another in float32. The
vanishing probability S(t_{n-1}) - S(t_n) of a short interval is integrated from the prior's
density rather than taken as a difference of two float32 log S values (see `log_vanished`).

Order matters: observations are folded in time order. Within a history every feature's valid times
must not decrease along the step axis, and an update may not contain observations older than the
state's latest one (nor older than the initialization time): both are a ValueError, never a silent
reordering. Equal times are allowed (their order does not change the posterior).

On a CPU the update runs as a C++ kernel (tempjax/_native) where it is built; elsewhere, and with
TEMPJAX_NATIVE=0, as a lax.scan over the steps. Both compute the recursion above in float32.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks, _native
from .._special import log1mexp, log_e1
from .._time import to_absolute
from ..history import History, Observations
from ._mixture_filter import start_times
from .base import Kernel, ModelState, TemporalModel, make_model
from .registry import ModelSpec, Option, number_or_numbers, register

__all__ = ["persistence"]


_SHORT = 0.2  # intervals below this fraction of the elapsed time (and of 1 / lambda_l) are short
# The supported rates: lambda_u >= MIN_LAMBDA_U and lambda_u >= MIN_RATE_RATIO * lambda_l; any
# positive lambda_l below (its logarithm is taken on the host) and any finite lambda_u above.
MIN_LAMBDA_U = 1e-30
MIN_RATE_RATIO = 1.01


class PersistenceStats(NamedTuple):
    """Filter state and parameters, all [F] float32 (times are offsets from the state's reference).

    start: initialization time t0 (NaN until set: the first observation sets it).
    latest: time of the latest observation (t0 before any).
    log_survival: log S(latest - t0). log_ratio: r_N = log(L_N / p(Y | T >= latest)), with L_N
    Rosen's lower partial sum (-inf before any observation).
    lambda_l, lambda_u: rates (1/s) of the survival prior, and their logarithms log_lambda_l,
    log_lambda_u (taken in float64 on the host: a rate below float32's range rounds to 0 on the
    device, its logarithm does not); log_norm = log ln(lambda_u / lambda_l).
    log_hit_ratio, log_miss_ratio: log(P(y | gone) / P(y | exists)) of a detection, of a miss.
    """

    start: jax.Array
    latest: jax.Array
    log_survival: jax.Array
    log_ratio: jax.Array
    lambda_l: jax.Array
    lambda_u: jax.Array
    log_lambda_l: jax.Array
    log_lambda_u: jax.Array
    log_norm: jax.Array
    log_hit_ratio: jax.Array
    log_miss_ratio: jax.Array


class Prior(NamedTuple):
    """The survival prior's constants (shapes broadcast against the elapsed times)."""

    lambda_l: jax.Array
    lambda_u: jax.Array
    log_lambda_l: jax.Array
    log_lambda_u: jax.Array
    log_norm: jax.Array


def prior(stats: PersistenceStats, index=...) -> Prior:
    """The prior's constants of `stats` (each indexed by `index`, e.g. [:, None] to broadcast
    against [F, Q] times)."""
    return Prior(stats.lambda_l[index], stats.lambda_u[index], stats.log_lambda_l[index],
                 stats.log_lambda_u[index], stats.log_norm[index])


def log_survival(elapsed, constants: Prior, log_elapsed=None):
    """log S(elapsed) of the general-purpose prior; 0 for elapsed <= 0. `log_elapsed`, if the
    caller has it (for elapsed > 0), saves a logarithm."""
    positive = elapsed > 0
    elapsed = jnp.where(positive, elapsed, 1.0)
    if log_elapsed is None:
        log_elapsed = jnp.log(elapsed)
    log_e1_low = log_e1(constants.lambda_l * elapsed, constants.log_lambda_l + log_elapsed)
    # The smaller of the two (lambda_u > lambda_l).
    log_e1_high = log_e1(constants.lambda_u * elapsed, constants.log_lambda_u + log_elapsed)
    log_difference = log_e1_low + log1mexp(log_e1_high - log_e1_low)
    return jnp.where(positive, jnp.minimum(log_difference - constants.log_norm, 0.0), 0.0)


def log_density(elapsed, log_elapsed, constants: Prior):
    """log f(elapsed) of the prior's density f = -S' = (e^-lambda_l s - e^-lambda_u s) /
    (s ln(lambda_u / lambda_l)), elapsed > 0."""
    return (-constants.lambda_l * elapsed
            + log1mexp(-(constants.lambda_u - constants.lambda_l) * elapsed)
            - log_elapsed - constants.log_norm)


def log_vanished(earlier, later, log_s_earlier, log_s_later, log_f_earlier, log_f_later,
                 constants: Prior):
    """log(S(earlier) - S(later)) for elapsed times 0 <= earlier <= later, given log S and log f
    at both: the log-probability that the feature vanished in between.

    Over a short interval the difference of the two float32 log S values keeps too few digits of
    its small result; there Simpson's rule integrates the density f instead (relative error below
    2e-5 while the interval is under a fifth of the elapsed time and of 1 / lambda_l).
    """
    gap = later - earlier
    short = (gap > 0) & (gap < _SHORT * earlier) & (gap * constants.lambda_l < _SHORT)
    middle = jnp.where(short, 0.5 * (earlier + later), 1.0)
    log_f_middle = log_density(middle, jnp.log(middle), constants)
    # (gap / 6) (f(a) + 4 f(m) + f(b)), relative to f(b), which differs little from the others.
    simpson = (jnp.log(jnp.where(short, gap, 6.0) / 6.0) + log_f_later
               + jnp.log(jnp.exp(log_f_earlier - log_f_later)
                         + 4.0 * jnp.exp(log_f_middle - log_f_later) + 1.0))
    difference = log_s_earlier + log1mexp(log_s_later - log_s_earlier)
    return jnp.where(short, simpson, difference)


def persistence(lambda_l: float = 1e-7, lambda_u: float = 1e-3, P_M: float = 0.1,
                P_F: float = 0.05) -> TemporalModel:  # noqa: N803 - the names of the paper
    """Rosen et al.'s persistence filter; predict gives P(the feature still exists at t) [F].

    lambda_l < lambda_u: rates (1/s) bounding the survival prior (features live between ~1/lambda_u
    and ~1/lambda_l seconds); supported: lambda_u >= 1e-30 and lambda_u >= 1.01 lambda_l (else a
    ValueError), any positive lambda_l and finite lambda_u otherwise. P_M: probability of missing
    an existing feature; P_F: probability of a false detection of a gone one. Each is a scalar or
    one value per feature ([F]).
    `init(F, initialization_time=None)`: t0 per feature ([F] or a scalar, absolute seconds); None
    starts every feature at its first observation. A feature with neither predicts 1. Times before
    a feature's latest observation are predicted as at that observation (the filter's belief is
    about the present and the future).
    """
    params = {"lambda_l": _parameter("lambda_l", lambda_l, _positive),
              "lambda_u": _parameter("lambda_u", lambda_u, _positive),
              "P_M": _parameter("P_M", P_M, _probability),
              "P_F": _parameter("P_F", P_F, _probability)}
    lengths = {name: value.size for name, value in params.items() if value.ndim == 1}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"per-feature parameters must have one length, got {lengths}")
    low, high = np.broadcast_arrays(params["lambda_l"], params["lambda_u"])
    bad = np.flatnonzero(low >= high)
    if bad.size:
        index = "" if low.ndim == 0 else f"[{bad[0]}]"
        raise ValueError(f"lambda_l{index} = {float(low.flat[bad[0]])!r} must be < "
                         f"lambda_u{index} = {float(high.flat[bad[0]])!r}")
    # S(t) is a difference of two E1 values divided by ln(lambda_u / lambda_l): for closer rates
    # float32 keeps too few of its digits (posterior errors of 2e-4 at a ratio of 1.001).
    bad = np.flatnonzero(high < MIN_RATE_RATIO * low)
    if bad.size:
        index = "" if low.ndim == 0 else f"[{bad[0]}]"
        raise ValueError(f"lambda_u{index} = {float(high.flat[bad[0]])!r} must be at least "
                         f"{MIN_RATE_RATIO} x lambda_l{index} = {float(low.flat[bad[0]])!r}: "
                         "float32 cannot resolve the survival prior of closer rates")
    # The prior's density needs lambda_u - lambda_l as a normal float32.
    bad = np.flatnonzero(np.atleast_1d(params["lambda_u"]) < MIN_LAMBDA_U)
    if bad.size:
        index = "" if params["lambda_u"].ndim == 0 else f"[{bad[0]}]"
        raise ValueError(f"lambda_u{index} = {float(params['lambda_u'].flat[bad[0]])!r} must be "
                         f">= {MIN_LAMBDA_U!r} (1/s): float32 cannot hold the prior's density "
                         "below")
    num_parameters = next(iter(lengths.values()), None)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_feature = {
            "lambda_l": params["lambda_l"], "lambda_u": params["lambda_u"],
            "log_lambda_l": np.log(params["lambda_l"]), "log_lambda_u": np.log(params["lambda_u"]),
            # A difference of logarithms: lambda_u / lambda_l itself may overflow float64.
            "log_norm": np.log(np.log(params["lambda_u"]) - np.log(params["lambda_l"])),
            "log_hit_ratio": np.log(params["P_F"]) - np.log1p(-params["P_M"]),
            "log_miss_ratio": np.log1p(-params["P_F"]) - np.log(params["P_M"])}

    def init_options(num_features, padded, initialization_time=None):
        if num_parameters is not None:
            _checks.check_same("num_features", num_features, "the number of per-feature parameters",
                               num_parameters)
        arrays = {name: _pad(np.broadcast_to(value, (num_features,)), padded, value.flat[0])
                  for name, value in per_feature.items()}
        reference, arrays["start"] = start_times(num_features, padded, initialization_time)
        return reference, arrays

    return make_model("persistence", params, _KERNEL, _check_time_order, init_options)


# The kernel reads every parameter from the state: all persistence models share its compiled code.

def _init(num_features: int, start, **parameters) -> PersistenceStats:
    zeros = jnp.zeros(num_features, jnp.float32)
    return PersistenceStats(start=start, latest=start, log_survival=zeros,
                            log_ratio=jnp.full(num_features, -jnp.inf, jnp.float32),
                            **parameters)


def _update(stats: PersistenceStats, obs: Observations) -> PersistenceStats:
    if not _native.available():
        return _update_scan(stats, obs)
    return jax.lax.platform_dependent(stats, obs, cpu=_update_native, default=_update_scan)


def _update_native(stats: PersistenceStats, obs: Observations) -> PersistenceStats:
    # The C++ kernel (tempjax/_native/persistence.h): the same recursion in float32, with fewer
    # transcendental functions per step than the scan's fusions, over blocks of features in
    # vector registers (benchmarks/bench_persistence.py compares the two).
    start, latest, log_s, log_ratio = _native.persistence(obs.times, obs.mask, obs.states,
                                                          obs.group, tuple(stats))
    return stats._replace(start=start, latest=latest, log_survival=log_s, log_ratio=log_ratio)


def _update_scan(stats: PersistenceStats, obs: Observations) -> PersistenceStats:
    constants = prior(stats)

    def at(elapsed):
        # (positive, elapsed (1 where not), its logarithm): shared by log S and log f.
        positive = elapsed > 0
        elapsed = jnp.where(positive, elapsed, 1.0)
        return positive, elapsed, jnp.log(elapsed)

    def step(filter_state, row):
        start, latest, log_s, log_f, log_ratio = filter_state
        times, valid, states = row
        if obs.group is not None:
            times, valid = times[obs.group], valid[obs.group]
        hit = states == 1
        start = jnp.where(valid & jnp.isnan(start), times, start)
        positive, elapsed, log_elapsed = at(times - start)
        log_s_now = log_survival(jnp.where(positive, elapsed, 0.0), constants, log_elapsed)
        log_f_now = log_density(elapsed, log_elapsed, constants)
        vanished = log_vanished(latest - start, times - start, log_s, log_s_now, log_f, log_f_now,
                                constants)
        new = (start, times, log_s_now, log_f_now,
               jnp.where(hit, stats.log_hit_ratio, stats.log_miss_ratio)
               + jnp.logaddexp(log_ratio, vanished))
        return tuple(jnp.where(valid, a, b) for a, b in zip(new, filter_state)), None

    _, elapsed, log_elapsed = at(stats.latest - stats.start)
    initial = (stats.start, stats.latest, stats.log_survival,
               log_density(elapsed, log_elapsed, constants), stats.log_ratio)
    (start, latest, log_s, _, log_ratio), _ = jax.lax.scan(
        step, initial, (obs.times.T, obs.mask.T, obs.states.T))
    return stats._replace(start=start, latest=latest, log_survival=log_s, log_ratio=log_ratio)


def _predict(stats: PersistenceStats, offsets: jax.Array) -> jax.Array:
    started = ~jnp.isnan(stats.start)
    start = jnp.where(started, stats.start, 0.0)[:, None]
    times = jnp.maximum(offsets[None, :], stats.latest[:, None])
    log_s = log_survival(times - start, prior(stats, (slice(None), None)))
    # log(p(Y) / p(Y | T >= t_N)); NaN only for observations the parameters call impossible.
    log_relative_evidence = jnp.logaddexp(stats.log_ratio, stats.log_survival)[:, None]
    posterior = jnp.where(jnp.isnan(log_relative_evidence), 0.0,
                          jnp.exp(log_s - log_relative_evidence))
    return jnp.where(started[:, None], jnp.minimum(posterior, 1.0), 1.0)


_KERNEL = Kernel(_init, _update, _predict)


def _check_time_order(state: ModelState, history: History) -> None:
    """Valid times must not decrease along the steps, nor go before the state's latest / t0."""
    obs = history.observations()
    rows = "visit_times" if obs.group is not None else "times"
    every = bool(obs.mask.all())  # the usual case, checked in one pass
    if every or np.all(obs.mask[:, 1:] <= obs.mask[:, :-1]):
        # Every row's valid steps come first: neighbours are enough.
        before = obs.times[:, :-1]
    else:
        before = np.maximum.accumulate(np.where(obs.mask, obs.times, -np.inf), axis=1)[:, :-1]
    bad = obs.times[:, 1:] < before
    if not every:
        bad &= obs.mask[:, 1:]
    if bad.any():
        row, column = (int(i) for i in np.argwhere(bad)[0])
        value = float(to_absolute(obs.times[row, column + 1], history.origin))
        earlier = float(to_absolute(before[row, column], history.origin))
        raise ValueError(f"{rows}[{row}, {column + 1}] = {value!r} is earlier than {earlier!r} at "
                         "a previous step: the persistence filter needs observations in time order")
    if state.reference is None:
        return
    # Each row's first valid time (the earliest, as times do not decrease), as the kernel will see
    # it: float64 shift, one rounding to float32.
    observed = obs.mask.any(axis=1)
    first = obs.times[np.arange(len(obs.mask)), np.argmax(obs.mask, axis=1)]
    first = np.where(observed, (first.astype(np.float64) + (history.origin - state.reference))
                     .astype(np.float32), np.inf)
    if obs.group is not None:
        first = first[obs.group]
    latest = np.asarray(state.stats.latest)[: state.num_features]
    bad = np.flatnonzero(first < latest)  # NaN (not started) compares False
    if bad.size:
        feature = int(bad[0])
        when = float(to_absolute(first[feature], state.reference))
        since = float(to_absolute(latest[feature], state.reference))
        raise ValueError(f"feature {feature} has an observation at {when!r}, before the state's "
                         f"latest observation or initialization time {since!r}: the persistence "
                         "filter needs observations in time order")


def _positive(value: np.ndarray) -> np.ndarray:
    return np.isfinite(value) & (value > 0)


def _probability(value: np.ndarray) -> np.ndarray:
    return (value >= 0) & (value <= 1)


def _parameter(name: str, value, valid) -> np.ndarray:
    """A scalar or a 1-D array of float64 whose every entry passes `valid`."""
    array = _checks.as_numeric(name, value).astype(np.float64)
    if array.ndim > 1:
        raise ValueError(f"{name} must be a scalar or one value per feature, got shape "
                         f"{array.shape}")
    ok = valid(array)
    if not np.all(ok):
        flat = int(np.flatnonzero(~np.atleast_1d(ok))[0])
        index = "" if array.ndim == 0 else f"[{flat}]"
        rule = "in [0, 1]" if valid is _probability else "finite and > 0"
        raise ValueError(f"{name}{index} = {array.flat[flat].item()!r} must be {rule}")
    return array


def _pad(values: np.ndarray, size: int, fill) -> np.ndarray:
    """float32 [size]; padded features get a valid parameter so that they stay finite.

    A lambda_u beyond float32's range becomes +inf, which the prior handles as the limit it is:
    E1(lambda_u t) is below float32's range already for any t > 1e-36 s."""
    with np.errstate(over="ignore"):
        return np.concatenate([values, np.full(size - len(values), fill)]).astype(np.float32)


register(ModelSpec(
    "persistence", persistence,
    options=(Option("lambda_l", number_or_numbers,
                    "lower rate (1/s) of the survival prior; one per feature, comma-separated"),
             Option("lambda_u", number_or_numbers, "upper rate (1/s) of the survival prior"),
             Option("P_M", number_or_numbers, "probability of missing an existing feature"),
             Option("P_F", number_or_numbers, "probability of detecting a gone feature")),
    examples={"persistence": {"lambda_l": 1e-7, "lambda_u": 1e-4, "P_M": 0.2, "P_F": 0.05}},
    invalid=({"P_M": 1.5}, {"P_F": -0.1}, {"P_M": [0.1, 2.0]}, {"lambda_l": 1e-3},
             {"lambda_l": 0.0}, {"lambda_u": -1.0}, {"lambda_l": float("nan")},
             {"lambda_l": [1e-7, 1e-6], "lambda_u": [1e-4]})))
