"""Perpetua (Saavedra-Ruiz et al., IROS 2025): a feature that comes and goes, batched over features.

Each feature has a mixture of persistence filters (will the present feature disappear?) and a
mixture of emergence filters (will the absent one reappear?). Every pair (emergence component i,
persistence component j), weighted tau_e[i] + tau_p[j], is simulated forward from the latest
observation: while in persistence, a belief at or below `delta_low` starts a fresh emergence
filter; while in emergence, a belief at or above `delta_high` starts a fresh persistence filter.
Times are refined `num_steps`-fold between the points simulated, and the belief of the
highest-weight pair is the prediction.

An observation at t first replays that switching at L + k (t - L) / num_steps, k = 0..num_steps
(L: the previous observation), with the pairs built once from the state before it; a switch
re-initialises the mixture it enters at that time with weights (1 - eps) tau + eps pi (pi: the
prior's weights). Then both mixtures take the observation (the emergence mixture once started).
The arithmetic is the original's, in float32 (see `_mixture_filter`).

Only the highest-weight pair's belief is a prediction, so update and predict simulate that pair
alone. Until its first switch a pair follows its data filters, whose beliefs are monotone in time:
where the belief at the observation is clear of the threshold, no sub-step before it switches and
the replay is skipped; the replays of the others run on them gathered in chunks.

predict simulates each query time on its own path from L (a function of the state and that
time); `chained=True` simulates the query times as one path in the order given, as the original
does, so that a prediction then depends on the earlier query times of the same call.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks
from ..history import History
from . import _mixture_filter as mixture
from ._mixture_filter import FilterState, Prior
from ._prior_fit import fit_priors, phase_durations
from ._survival import (P_HIGH, P_LOW, SurvivalPrior, as_prior, check_family, exponential_prior,
                        log_survival)
from .base import Kernel, ModelState, TemporalModel, make_model
from .persistence import _check_time_order, _parameter, _probability
from .registry import ModelSpec, Option, flag, integer, number, number_or_numbers, register

__all__ = ["perpetua", "fit_perpetua"]


class PerpetuaStats(NamedTuple):
    """Perpetua's state, every array [F, ...] float32 unless said (times: offsets).

    persistence, emergence: the two mixtures (FilterState; the emergence mixture starts at +inf,
    inactive). persistence_prior, emergence_prior: Prior [F, K]. persistence_pi, emergence_pi
    [F, K]: the priors' own weights (restored in part at every switch). mode [F] int32: 1 while
    persistence is active, 0 emergence. switches [F] int32: persistence phases begun (from 1).
    latest [F]: time of the latest observation (NaN before the feature starts). p_miss, p_false,
    delta_low, delta_high, eps [F].
    """

    persistence: FilterState
    emergence: FilterState
    persistence_prior: Prior
    emergence_prior: Prior
    persistence_pi: jax.Array
    emergence_pi: jax.Array
    mode: jax.Array
    switches: jax.Array
    latest: jax.Array
    p_miss: jax.Array
    p_false: jax.Array
    delta_low: jax.Array
    delta_high: jax.Array
    eps: jax.Array


class Families(NamedTuple):
    persistence: str
    emergence: str


def refine(points, num_steps: int):
    """The original's interpolation: `num_steps` equally spaced points (float32 linspace, end
    excluded) from each of points[..., n] to the next, then the last: [..., (n - 1) num_steps + 1]."""
    fraction = jnp.arange(num_steps, dtype=jnp.float32) / jnp.float32(num_steps)
    starts, stops = points[..., :-1, None], points[..., 1:, None]
    between = starts * (1 - fraction) + stops * fraction
    return jnp.concatenate([between.reshape(points.shape[:-1] + (-1,)), points[..., -1:]], axis=-1)


def pair_weights(stats: PerpetuaStats):
    """Normalised weights [F, P] of the pairs c = i K_p + j: tau_e[i] + tau_p[j]."""
    tau_e = jnp.exp(mixture.log_weights(stats.emergence))
    tau_p = jnp.exp(mixture.log_weights(stats.persistence))
    weights = (tau_e[:, :, None] + tau_p[:, None, :]).reshape(len(tau_e), -1)
    return weights / weights.sum(axis=1, keepdims=True)


def _pair_parts(stats: PerpetuaStats, pairs):
    """The emergence and persistence filters and priors of pairs c = i K_p + j, their component
    axis indexed by pair: pairs [P'] (static, every feature) or [F, P'] (per feature)."""
    num_persistence = stats.persistence_pi.shape[1]
    if isinstance(pairs, np.ndarray):
        def take(values, components):
            return values[:, components]
    else:
        def take(values, components):
            # A select per component: XLA's gather on a CPU costs far more for so few columns.
            taken = jnp.broadcast_to(values[:, :1], components.shape)
            for component in range(1, values.shape[1]):
                taken = jnp.where(components == component, values[:, component:component + 1],
                                  taken)
            return taken
    parts = []
    for state, prior, components in ((stats.emergence, stats.emergence_prior,
                                      pairs // num_persistence),
                                     (stats.persistence, stats.persistence_prior,
                                      pairs % num_persistence)):
        parts.append((state._replace(evidence=take(state.evidence, components)),
                      Prior(take(prior.first, components), take(prior.second, components))))
    return parts


def simulate(stats: PerpetuaStats, families: Families, times, pairs=None, record: bool = True,
             unroll: int | bool = 1):
    """Switching of pairs along times [F, B, S] (B paths of S sub-steps from each feature's
    latest observation): (belief, mode) [S, F, B, P'] of each pair at each sub-step, or only at
    the last ([F, B, P']) where not `record`. pairs: the pairs simulated, [F, P'] int32 (None:
    all P, in order); each pair's switching is independent of the others'. `unroll`: sub-steps
    per iteration of the loop.

    A sub-step evaluates one filter per pair, the one its mode follows: the data filter until
    the pair's first switch into that mode, then one started at the switch (no observation).
    """
    if pairs is None:
        pairs = np.arange(stats.persistence_pi.shape[1] * stats.emergence_pi.shape[1])
    (emergence, e_prior), (persistence, p_prior) = _pair_parts(stats, pairs)

    def per_pair(values):   # [F, P'] -> [F, 1, P']
        return values[:, None]

    def per_feature(values):   # [F] -> [F, 1, 1]
        return values[:, None, None]

    e_first, e_second = per_pair(e_prior.first), per_pair(e_prior.second)
    p_first, p_second = per_pair(p_prior.first), per_pair(p_prior.second)
    e_started = mixture.fresh_belief(families.emergence, 0.0, e_first, e_second, True)
    p_started = mixture.fresh_belief(families.persistence, 0.0, p_first, p_second, False)
    # ln p(Y | unchanged) - ln p(Y | component), as mixture.component_beliefs adds it to ln S.
    e_offset = per_pair(emergence.log_likelihood[:, None] - emergence.evidence)
    p_offset = per_pair(persistence.log_likelihood[:, None] - persistence.evidence)
    e_start, p_start = per_feature(emergence.start), per_feature(persistence.start)
    inactive = per_feature(jnp.isinf(emergence.latest))
    low, high = per_feature(stats.delta_low), per_feature(stats.delta_high)

    def step(carry, now):
        mode, e_since, p_since, _ = carry  # e_since, p_since: NaN while the data filter holds
        now = now[..., None]
        persistent = mode == 1
        since = jnp.where(persistent, p_since, e_since)
        data = jnp.isnan(since)
        origin = jnp.where(data, jnp.where(persistent, p_start, e_start), since)
        # A started filter has no observation: its belief is the prior's, ln S plus 0.
        offset = jnp.where(data, jnp.where(persistent, p_offset, e_offset), 0.0)
        if families.persistence == families.emergence:
            log_s = log_survival(families.persistence, now - origin,
                                 jnp.where(persistent, p_first, e_first),
                                 jnp.where(persistent, p_second, e_second))
        else:
            log_s = jnp.where(persistent,
                              log_survival(families.persistence, now - origin, p_first, p_second),
                              log_survival(families.emergence, now - origin, e_first, e_second))
        survival = jnp.clip(jnp.exp(offset + log_s), P_LOW, P_HIGH)   # persistence's belief
        emerged = jnp.nan_to_num(1 - survival, nan=P_LOW, neginf=P_LOW, posinf=P_HIGH)
        emerged = jnp.where(data & inactive, 0.0, emerged)              # emergence's belief
        vanished = persistent & (survival <= low)
        e_belief = jnp.where(vanished, e_started, emerged)
        e_since = jnp.where(vanished, now, e_since)
        mode = jnp.where(vanished, 0, mode)
        appeared = (mode == 0) & (e_belief >= high)
        p_since = jnp.where(appeared, now, p_since)
        belief = jnp.where(appeared, p_started, jnp.where(mode == 1, survival, e_belief))
        mode = jnp.where(appeared, 1, mode)
        return (mode, e_since, p_since, belief), (belief, mode) if record else None

    shape = times.shape[:2] + (pairs.shape[-1],)
    never = jnp.full(shape, jnp.nan, jnp.float32)
    initial = (jnp.broadcast_to(stats.mode[:, None, None], shape), never, never, never)
    (mode, _, _, belief), recorded = jax.lax.scan(step, initial, jnp.moveaxis(times, -1, 0),
                                                  unroll=unroll)
    return recorded if record else (belief, mode)


def query_paths(latest, offsets, num_steps: int, chained: bool):
    """Sub-step times [F, B, S] and the sub-step of each query [Q] for query offsets [F, Q]:
    one path per query (B = Q), or one path through all of them (B = 1)."""
    offsets = jnp.maximum(offsets, latest[:, None])
    if chained:
        points = jnp.concatenate([latest[:, None], offsets], axis=1)[:, None, :]
    else:
        points = jnp.stack([jnp.broadcast_to(latest[:, None], offsets.shape), offsets], axis=-1)
    outer = refine(points, num_steps)
    inner = refine(jnp.concatenate([points[..., :1], outer], axis=-1), num_steps)
    if not chained:
        return inner, np.full(offsets.shape[1], inner.shape[-1] - 1)
    queries = offsets.shape[1]
    at = (np.arange(1, queries) * num_steps + 1) * num_steps
    return inner, np.append(at, inner.shape[-1] - 1)


def predict_pairs(stats: PerpetuaStats, families: Families, offsets, num_steps: int,
                  chained: bool, pairs=None):
    """(belief, mode) [F, Q, P'] of the pairs `pairs` ([F, P'] int32; None: all P) at offsets
    [F, Q], and the pair weights [F, P]."""
    paths, at = query_paths(stats.latest, offsets, num_steps, chained)
    if not chained:
        belief, mode = simulate(stats, families, paths, pairs, record=False)   # [F, Q, P']
        return belief, mode, pair_weights(stats)
    belief, mode = simulate(stats, families, paths, pairs)
    belief, mode = belief[at, :, 0], mode[at, :, 0]                           # [Q, F, P']
    return jnp.moveaxis(belief, 0, 1), jnp.moveaxis(mode, 0, 1), pair_weights(stats)


def best_pair(weights):
    """[F, 1] int32: the highest-weight pair of weights [F, P] (first on ties, the first NaN
    where there is one), as jnp.argmax picks it; from two plain reductions, since XLA's
    arg-max reduction on a CPU costs about as much as the rest of an observation's update."""
    top = weights.max(axis=1, keepdims=True)
    highest = (weights == top) | jnp.isnan(weights)
    pairs = jnp.arange(weights.shape[1], dtype=jnp.int32)
    return jnp.where(highest, pairs, weights.shape[1]).min(axis=1, keepdims=True)


def best(belief, weights):
    """The belief of the highest-weight pair (first on ties): [F, Q] of belief [F, Q, P]."""
    return jnp.take_along_axis(belief, jnp.argmax(weights, axis=1)[:, None, None], axis=2)[..., 0]


def _restart(state: FilterState, at, pi, where) -> FilterState:
    restarted = mixture.fresh_filter(at, pi)
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(where.reshape(where.shape + (1,) * (a.ndim - 1)), a, b),
        restarted, state)


# How close to a threshold (as a share of its distance from 0, for delta_low, or from 1, for
# delta_high) a belief at an observation may be for the replay to be skipped: the beliefs are
# monotone in time, float32 rounding (a few ulp of exp, log and the normal's log tail) aside.
_MARGIN = np.float32(1e-3)
# The switching replays of an update run on at most this share of a block's features at once.
_REPLAY_SHARE = 8


def _may_switch(stats: PerpetuaStats, families: Families, pair, until):
    """[F] bool: the pair `pair` [F, 1] may switch at a sub-step up to `until` [F]. Until its
    first switch a pair follows its data filter, whose belief only falls (persistence) or rises
    (emergence) with time: a belief at `until` clear of the threshold holds at every sub-step."""
    (emergence, e_prior), (persistence, p_prior) = _pair_parts(stats, pair)
    now = until[:, None]
    e_belief = mixture.component_beliefs(emergence, e_prior, families.emergence, now,
                                         True)[:, 0, 0]
    p_belief = mixture.component_beliefs(persistence, p_prior, families.persistence, now,
                                         False)[:, 0, 0]
    low, high = stats.delta_low, stats.delta_high
    clear = jnp.where(stats.mode == 1, p_belief > low * (1 + _MARGIN),
                      e_belief < high - (1 - high) * _MARGIN - np.float32(1e-6))
    return ~clear   # NaN beliefs are replayed


def _replay(stats: PerpetuaStats, families: Families, pair, checkpoints, paths):
    """(persistence, emergence, mode, switches) after the switches at checkpoints [F, n + 1]
    predicted along paths [F, n + 1, n + 1] by the pair `pair` [F, 1]."""
    belief, _ = simulate(stats, families, paths, pair, record=False)
    predictions = belief[..., 0]                                             # [F, n + 1]
    eps = stats.eps

    def switch(carry, checkpoint):
        persistence, emergence, mode, switches = carry
        at, prediction = checkpoint
        vanished = (mode == 1) & (prediction <= stats.delta_low)
        pi = (jnp.exp(mixture.log_weights(emergence)) * (1 - eps)[:, None]
              + stats.emergence_pi * eps[:, None])
        emergence = _restart(emergence, at, pi, vanished)
        mode = jnp.where(vanished, 0, mode)
        appeared = (mode == 0) & (prediction >= stats.delta_high)
        pi = (jnp.exp(mixture.log_weights(persistence)) * (1 - eps)[:, None]
              + stats.persistence_pi * eps[:, None])
        persistence = _restart(persistence, at, pi, appeared)
        return (persistence, emergence, jnp.where(appeared, 1, mode),
                switches + appeared.astype(jnp.int32)), None

    return jax.lax.scan(switch, (stats.persistence, stats.emergence, stats.mode,
                                 stats.switches), (checkpoints.T, predictions.T))[0]


def observe(stats: PerpetuaStats, families: Families, num_steps: int, detected, time,
            valid) -> PerpetuaStats:
    """Fold one observation per feature (detected [F] bool at `time` [F], where `valid`)."""
    begin = valid & jnp.isnan(stats.latest)
    persistence = stats.persistence._replace(
        start=jnp.where(begin, time, stats.persistence.start),
        latest=jnp.where(begin, time, stats.persistence.latest))
    stats = stats._replace(persistence=persistence,
                           latest=jnp.where(begin, time, stats.latest))
    latest = jnp.where(valid, stats.latest, time)  # keeps invalid rows finite
    checkpoints = refine(jnp.stack([latest, time], axis=1), num_steps)       # [F, n + 1]
    paths = refine(jnp.stack([jnp.broadcast_to(latest[:, None], checkpoints.shape), checkpoints],
                             axis=-1), num_steps)                            # [F, n + 1, n + 1]
    # Only the highest-weight pair's belief is a prediction; a feature whose pair cannot switch
    # keeps its state through the replay, which then runs only on the others, gathered in
    # chunks (most features switch at few observations).
    pair = best_pair(pair_weights(stats))
    replayed = valid & _may_switch(stats, families, pair, paths.max(axis=(1, 2)))
    features = len(replayed)
    chunk = max(features // _REPLAY_SHARE, 1)
    rank = jnp.cumsum(replayed.astype(jnp.int32)) - 1
    rows_of = jnp.arange(features, dtype=jnp.int32)

    def replay_chunk(carry):
        first, switched = carry
        slot = jnp.where(replayed & (rank >= first), rank - first, chunk)
        rows = jnp.full(chunk, features, jnp.int32).at[slot].set(rows_of, mode="drop")
        taken = jax.tree_util.tree_map(lambda a: a[jnp.minimum(rows, features - 1)],
                                       (stats, pair, checkpoints, paths))
        new = _replay(*taken[:1], families, *taken[1:])
        switched = jax.tree_util.tree_map(lambda a, b: a.at[rows].set(b, mode="drop"),
                                          switched, new)
        return first + chunk, switched

    _, (persistence, emergence, mode, switches) = jax.lax.while_loop(
        lambda carry: carry[0] <= rank[-1], replay_chunk,
        (jnp.int32(0), (stats.persistence, stats.emergence, stats.mode, stats.switches)))
    p_miss, p_false = mixture.detector(stats.p_miss, stats.p_false, False)
    persistence = mixture.observe(persistence, stats.persistence_prior, families.persistence,
                                  detected, time, p_miss, p_false, valid)
    p_miss, p_false = mixture.detector(stats.p_miss, stats.p_false, True)
    emergence = mixture.observe(emergence, stats.emergence_prior, families.emergence, detected,
                                time, p_miss, p_false, valid)
    return stats._replace(persistence=persistence, emergence=emergence, mode=mode,
                          switches=switches, latest=jnp.where(valid, time, stats.latest))


def _init(num_features, start, persistence_first, persistence_second, persistence_pi,
         emergence_first, emergence_second, emergence_pi, p_miss, p_false, delta_low,
         delta_high, eps):
    del num_features
    infinite = jnp.full_like(start, jnp.inf)
    return PerpetuaStats(
        mixture.fresh_filter(start, persistence_pi), mixture.fresh_filter(infinite,
                                                                           emergence_pi),
        Prior(persistence_first, persistence_second), Prior(emergence_first,
                                                            emergence_second),
        persistence_pi, emergence_pi, jnp.ones(start.shape, jnp.int32),
        jnp.ones(start.shape, jnp.int32), start, p_miss, p_false, delta_low, delta_high, eps)


# Features filtered together: a block's simulation stays in cache, and a block with no
# observation at a step (padding, shorter histories) skips that step.
_FEATURE_BLOCK = 1024


def _update(stats: PerpetuaStats, obs, families: Families, num_steps: int):
    features = len(obs.states)
    block = _FEATURE_BLOCK if features % _FEATURE_BLOCK == 0 else features

    def run(stats, times, valid, states):
        def step(stats, row):
            times, valid, states = row
            return jax.lax.cond(jnp.any(valid), lambda s: observe(s, families, num_steps,
                                                                  states == 1, times, valid),
                                lambda s: s, stats), None

        return jax.lax.scan(step, stats, (times.T, valid.T, states.T))[0]

    arrays = (stats, obs.feature_times, obs.feature_mask, obs.states)
    if block == features:
        return run(*arrays)
    blocks = jax.lax.map(lambda a: run(*a), jax.tree_util.tree_map(
        lambda a: a.reshape((features // block, block) + a.shape[1:]), arrays))
    return jax.tree_util.tree_map(lambda a: a.reshape((features,) + a.shape[2:]), blocks)


@functools.lru_cache(maxsize=None)
def _updater(families: Families, num_steps: int):
    # One object per configuration: kernels that differ only in `chained` share its compiled code.
    return functools.partial(_update, families=families, num_steps=num_steps)


@functools.lru_cache(maxsize=None)
def _kernel(families: Families, num_steps: int, chained: bool) -> Kernel:
    """The kernel of one (prior families, num_steps, chained): every other parameter is state."""

    def predict(stats: PerpetuaStats, offsets):
        # A feature not started yet predicts as one started at the query time.
        started = ~jnp.isnan(stats.latest)
        queries = jnp.broadcast_to(offsets[None, :], (len(started), len(offsets)))
        stats = stats._replace(
            latest=jnp.where(started, stats.latest, queries[:, 0]),
            persistence=stats.persistence._replace(
                start=jnp.where(started, stats.persistence.start, queries[:, 0]),
                latest=jnp.where(started, stats.persistence.latest, queries[:, 0])))
        queries = jnp.where(started[:, None], queries, queries[:, :1])
        # Only the highest-weight pair's belief is the prediction: only that pair is simulated.
        pair = best_pair(pair_weights(stats))
        return predict_pairs(stats, families, queries, num_steps, chained, pair)[0][..., 0]

    return Kernel(_init, _updater(families, num_steps), predict)


def perpetua(persistence: SurvivalPrior = exponential_prior([1 / 3600, 1 / 86400], [0.6, 0.4]),
             emergence: SurvivalPrior = exponential_prior([1 / 3600, 1 / 86400], [0.6, 0.4]),
             P_M=0.1, P_F=0.1, delta_low=0.05, delta_high=0.95, eps=0.1,  # noqa: N803
             num_steps: int = 5, chained: bool = False) -> TemporalModel:
    """Perpetua; predict gives P(the feature is present at t) [F].

    persistence, emergence: SurvivalPriors of how long a feature stays present / absent (any
    family, [K] or [F, K] components; `fit_perpetua` learns them from a history). P_M, P_F: the
    detector's miss and false-alarm probabilities. delta_low < delta_high: the beliefs at which
    a present feature is taken as gone and an absent one as back; eps: the share of the prior's
    weights restored at a switch; num_steps >= 1: the refinement of the switching simulation.
    All but num_steps and chained are scalars or [F]. chained: predict the query times of a call
    as one path (the original's behaviour) instead of one path each.
    `init(F, initialization_time=None)`: when each feature was known present (absolute seconds);
    None: its first observation.
    """
    persistence, emergence = as_prior("persistence", persistence), as_prior("emergence", emergence)
    scalars = {"P_M": _parameter("P_M", P_M, _probability),
               "P_F": _parameter("P_F", P_F, _probability),
               "delta_low": _parameter("delta_low", delta_low, _probability),
               "delta_high": _parameter("delta_high", delta_high, _probability),
               "eps": _parameter("eps", eps, _probability)}
    low, high = np.broadcast_arrays(scalars["delta_low"], scalars["delta_high"])
    bad = np.flatnonzero(np.atleast_1d(low >= high))
    if bad.size:
        index = "" if low.ndim == 0 else f"[{bad[0]}]"
        raise ValueError(f"delta_low{index} = {float(low.flat[bad[0]])!r} must be < "
                         f"delta_high{index} = {float(high.flat[bad[0]])!r}")
    if isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)) \
            or num_steps < 1:
        raise ValueError(f"num_steps = {num_steps!r} must be an integer >= 1")
    if not isinstance(chained, (bool, np.bool_)):
        raise TypeError(f"chained must be True or False, got {chained!r}")
    lengths = {name: value.size for name, value in scalars.items() if value.ndim == 1}
    for name, prior in (("persistence", persistence), ("emergence", emergence)):
        if prior.num_features is not None:
            lengths[name] = prior.num_features
    if len(set(lengths.values())) > 1:
        raise ValueError(f"per-feature parameters must have one length, got {lengths}")
    kernel = _kernel(Families(persistence.family, emergence.family), int(num_steps),
                     bool(chained))

    def init_options(num_features, padded, initialization_time=None):
        for name, size in lengths.items():
            _checks.check_same("num_features", num_features, f"the length of {name}", size)
        reference, start = mixture.start_times(num_features, padded, initialization_time)
        arrays = {"start": start}
        for name, prior in (("persistence", persistence), ("emergence", emergence)):
            first, second, weights = prior.arrays(num_features, padded)
            arrays.update({f"{name}_first": first, f"{name}_second": second,
                           f"{name}_pi": weights})
        names = {"P_M": "p_miss", "P_F": "p_false", "delta_low": "delta_low",
                 "delta_high": "delta_high", "eps": "eps"}
        for name, value in scalars.items():
            arrays[names[name]] = np.resize(np.broadcast_to(value, (num_features,)),
                                            padded).astype(np.float32)
        return reference, arrays

    params = {"persistence": persistence, "emergence": emergence, **scalars,
              "num_steps": int(num_steps), "chained": bool(chained)}
    return make_model("perpetua", params, kernel, _check_time_order, init_options)


def fit_perpetua(history: History, family: str = "exponential", max_components: int = 2,
                 **settings) -> TemporalModel:
    """A Perpetua model whose priors are learned from `history`: per feature, mixtures of
    `family` ("exponential", "lognormal" or "weibull") fitted to the durations of its presence
    phases (persistence prior) and absence phases (emergence prior), with 1..max_components
    components chosen by BIC (see `tempjax.models._prior_fit`). `settings`: the other parameters
    of `perpetua` (P_M, P_F, delta_low, ...). Then `tj.fit(model, history)` filters the history.
    """
    if not isinstance(history, History):
        raise TypeError(f"history must be a tempjax History, got {type(history).__name__}")
    check_family(family)
    if isinstance(max_components, bool) or not isinstance(max_components, (int, np.integer)) \
            or max_components < 1:
        raise ValueError(f"max_components = {max_components!r} must be an integer >= 1")
    unknown = sorted(set(settings) - {"P_M", "P_F", "delta_low", "delta_high", "eps",
                                      "num_steps", "chained"})
    if unknown:
        raise TypeError(f"fit_perpetua got an unexpected parameter {unknown[0]!r}")
    _check_time_order(ModelState(None, None, history.num_features), history)
    obs = history.observations()
    durations, present, censored, valid = phase_durations(history.states, obs.feature_times,
                                                          obs.feature_mask)
    priors = {name: fit_priors(family, durations, censored, valid & kind, int(max_components))
              for name, kind in (("persistence", present), ("emergence", ~present))}
    return perpetua(priors["persistence"], priors["emergence"], **settings)


register(ModelSpec(
    "perpetua", perpetua,
    options=(Option("P_M", number_or_numbers, "probability of missing a present feature"),
             Option("P_F", number_or_numbers, "probability of detecting an absent feature"),
             Option("delta_low", number, "belief at which a present feature is taken as gone"),
             Option("delta_high", number, "belief at which an absent feature is taken as back"),
             Option("eps", number, "share of the prior weights restored at a switch"),
             Option("num_steps", integer, "refinement of the switching simulation"),
             Option("chained", flag, "predict the query times of a call as one path")),
    examples={"perpetua": {"num_steps": 2}},
    invalid=({"P_M": 1.5}, {"P_F": -0.1}, {"delta_low": 0.9, "delta_high": 0.5},
             {"delta_low": 0.5, "delta_high": 0.5}, {"eps": 1.2}, {"num_steps": 0},
             {"delta_high": float("nan")}),
    tolerance=1e-5))
