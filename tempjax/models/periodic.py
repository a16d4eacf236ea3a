"""A logistic periodic model whose frequencies, as well as its coefficients, are fitted (optax).

    logit p(t) = a0 + sum_k a_k cos(w_k (t - c)) + b_k sin(w_k (t - c)),   k = 1 .. order,

with c the centre of a feature's observed time span. The fit maximises the Bernoulli likelihood of
x_i = [s_i == +1] minus l2 (a0^2 + sum_k a_k^2 + b_k^2):

1. start: the `order` strongest periods of FreMEn's spectrum (largest |c_k| among its candidates,
   ties to the longer period), each moved to the spectral peak within half a candidate spacing,
   with FreMEn's coefficients linearised in logit space;
2. Adam (optax) on frequencies and coefficients for at most `steps` steps (cosine-decayed step),
   stopped early once no feature's objective fell by more than `tolerance` (relative) over the
   last `check_every` steps. A frequency moves in units of the phase it accumulates over half the
   span, so one learning rate suits every period;
3. a frequency the data cannot tell from its FreMEn candidate (Rayleigh: their phases part by less
   than 2 pi over the span) is put back on the candidate: clock-driven processes keep their exact
   periods, while periods off FreMEn's grid (26.3 h) are found;
4. Newton's method on the coefficients at those frequencies (convex), so the coefficients are the
   exact optimum.

`shared=True` fits one set of frequencies per local map: each group of features observed at exactly
the same times (in the map layout, the features of one map) shares its frequencies, fitted jointly
on the summed objective, while every feature keeps its own coefficients. Grouping by times rather
than by the history's layout gives the same result in both layouts.

State. The likelihood has no finite sufficient statistics, so the state holds the observations: per
feature, its valid (time, x) pairs sorted by time in a buffer, and the fit is a deterministic
function of the buffer, recomputed at every update. Any split of a history into updates gives the
same buffer, hence the same fit, as one batch update. The public `update` widens the buffer (to a
shape bucket) to hold every observation; `kernel.update`, for use inside other compiled code, keeps
the latest C observations of each feature, C being the width of the buffer it is given.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg
import numpy as np
import optax

from .. import _checks
from .._phase import PeriodTable, period_table, reduced_angle, unit_phasor
from .._time import bucket
from ..history import History, Observations
from .base import (Clock, Kernel, ModelState, TemporalModel, _check_history,
                   device_observations, make_model)
from .fremen import default_periods, fremen
from .registry import ModelSpec, Option, flag, integer, number, register

__all__ = ["periodic"]

INITIAL_CAPACITY = 128
_REFINE = 17  # points of the spectral refinement around each starting period
_BLOCK_FEATURES = 512  # features fitted together (per-feature frequencies)
# Shared frequencies: the widest buffer whose starting spectrum comes from the groups' Gram
# matrices ([F, C, C]) rather than per-feature phasors, and the groups per step of that loop.
_GRAM_CAPACITY = 16
# Times per step of the starting spectrum's loop: its phasors [features, candidates, times] take
# 44 MB for a block of 512 features and FreMEn's 84 candidates.
_SPECTRUM_TIMES = 128
_GROUP_BATCH = 8


class PeriodicStats(NamedTuple):
    """Buffer and fit, per feature (times are float32 offsets from the state's reference).

    times: [F, C] valid observation times, ascending, then zeros. hits: [F, C] bool, x = [s == +1].
    count: [F] int32 valid entries. centre: [F] the time c of the fit. intercept: [F] a0.
    coefficients: [F, 2, K] (a_k, b_k). frequencies: [F, K] w_k in rad/s.
    """

    times: jax.Array
    hits: jax.Array
    count: jax.Array
    centre: jax.Array
    intercept: jax.Array
    coefficients: jax.Array
    frequencies: jax.Array


# The supported l2 and learning_rate: beyond them the penalty's gradient (2 l2 a) or Adam's steps
# overflow float32, and the scores are NaN.
MAX_L2 = 1e30
MAX_LEARNING_RATE = 1e4


def periodic(order: int = 4, shared: bool = False, l2: float = 0.5, steps: int = 150,
             learning_rate: float = 0.05, tolerance: float = 1e-6, check_every: int = 25,
             newton_steps: int = 8, max_period: int = 604800) -> TemporalModel:
    """Logistic periodic model fitted by gradient descent; predict gives P(state == +1 at t) [F].

    order: number of frequencies K. shared: one set of frequencies per group of features observed at
    the same times (a local map). l2: weight of the squared coefficients (a Gaussian prior of
    variance 1 / (2 l2) on each; at most MAX_L2). steps, learning_rate, tolerance, check_every:
    the Adam budget, its initial step (at most MAX_LEARNING_RATE), and the early stop (relative
    decrease of every feature's objective over `check_every` steps below `tolerance`).
    newton_steps: Newton iterations on the coefficients.
    max_period: seconds; the starting periods are FreMEn's candidates max_period // k.
    The state holds every observation (see the module's notes); its memory grows with the history.
    """
    order = _checks.count("order", order)
    if order == 0:
        raise ValueError("order must be >= 1 (a model with no frequency is the mean)")
    if not isinstance(shared, (bool, np.bool_)):
        raise TypeError(f"shared must be True or False, got {shared!r}")
    l2 = _checks.within("l2", l2, 0.0, MAX_L2)
    steps = _checks.count("steps", steps)
    learning_rate = _checks.within("learning_rate", _checks.positive("learning_rate",
                                                                     learning_rate),
                                   0.0, MAX_LEARNING_RATE)
    tolerance = _checks.non_negative("tolerance", tolerance)
    check_every = _checks.count("check_every", check_every)
    if check_every == 0:
        raise ValueError("check_every must be >= 1, got 0")
    newton_steps = _checks.count("newton_steps", newton_steps)
    # FreMEn validates max_period and that there are `order` candidate periods.
    max_period = fremen(order=order, max_period=max_period).params["max_period"]
    settings = _Settings(order, bool(shared), l2, steps, learning_rate, tolerance, check_every,
                         newton_steps, max_period)

    params = {"order": order, "shared": bool(shared), "l2": l2, "steps": steps,
              "learning_rate": learning_rate, "tolerance": tolerance, "check_every": check_every,
              "newton_steps": newton_steps, "max_period": max_period}
    model = make_model("periodic", params, _kernel(settings))

    def grow_and_update(state: ModelState, history: History) -> ModelState:
        return model.update(_with_capacity(state, history), history)

    compiled_fit = _compiled_fit(settings)

    def fit(history: History) -> ModelState:
        # update(init(F), history) as one program whose empty buffer, as wide as the history
        # needs (the width grow_and_update gives it), is a constant: no init or slicing programs.
        _check_history(history)
        clock = Clock.of(history.origin)  # an unrepresentable clock is refused before device work
        capacity = bucket(int(history.mask.sum(axis=1).max(initial=0)))
        padded = bucket(history.num_features)
        obs = device_observations(history, padded, history.origin)
        return ModelState(compiled_fit(padded, capacity, obs), clock, history.num_features)

    return model._replace(update=grow_and_update, fit=fit)


class _Settings(NamedTuple):
    order: int
    shared: bool
    l2: float
    steps: int
    learning_rate: float
    tolerance: float
    check_every: int
    newton_steps: int
    max_period: int


@functools.lru_cache(maxsize=None)
def _kernel(settings: _Settings) -> Kernel:
    """The kernel of one configuration: models built alike share their compiled functions."""
    def init(num_features: int) -> PeriodicStats:
        return _empty(num_features, INITIAL_CAPACITY, settings.order)

    def update(stats: PeriodicStats, obs: Observations) -> PeriodicStats:
        return _fit(*_merge(stats, obs), settings)

    return Kernel(init, update, _predict)


@functools.lru_cache(maxsize=None)
def _compiled_fit(settings: _Settings):
    """update(empty buffer of static width, observations), compiled, of one configuration."""
    update = _kernel(settings).update
    return jax.jit(lambda num_features, capacity, obs: update(
        _empty(num_features, capacity, settings.order), obs), static_argnums=(0, 1))


def _empty(num_features: int, capacity: int, order: int) -> PeriodicStats:
    """The statistics of features with no observation, a buffer of `capacity` slots."""
    zeros = jnp.zeros(num_features, jnp.float32)
    return PeriodicStats(
        jnp.zeros((num_features, capacity), jnp.float32), jnp.zeros((num_features, capacity), bool),
        jnp.zeros(num_features, jnp.int32), zeros, zeros,
        jnp.zeros((num_features, 2, order), jnp.float32), jnp.zeros((num_features, order),
                                                                   jnp.float32))


def _predict(stats: PeriodicStats, offsets: jax.Array) -> jax.Array:
    return jax.nn.sigmoid(_logits(stats.intercept, stats.coefficients, stats.frequencies,
                                  offsets[None, :] - stats.centre[:, None]))


# -- the buffer ---------------------------------------------------------------------------------


def _with_capacity(state, history):
    """The state with a buffer of the shape bucket of its observations plus the history's (host
    side): wide enough for all of them, and no wider, as every step of the fit costs in proportion
    to the buffer's width (a seasonal history of a few visits needs 8 slots, not the initial 128)."""
    if not (isinstance(state, ModelState) and isinstance(history, History)
            and history.num_features == state.num_features):
        return state  # the model's update reports what is wrong
    stats = state.stats
    capacity = stats.times.shape[1]
    count = np.asarray(stats.count)[: state.num_features]
    wanted = bucket(int((count + history.mask.sum(axis=1)).max(initial=0)))
    if wanted > capacity:
        extra = ((0, 0), (0, wanted - capacity))
        stats = stats._replace(times=jnp.pad(stats.times, extra), hits=jnp.pad(stats.hits, extra))
    elif wanted < capacity:
        # Valid entries come first in the buffer: the slots cut off are all empty.
        stats = stats._replace(times=stats.times[:, :wanted], hits=stats.hits[:, :wanted])
    return ModelState(stats, state.clock, state.num_features)


def _merge(stats: PeriodicStats, obs: Observations):
    """The buffer with the new valid observations folded in: valid entries first, by time (stable,
    so equal times keep their order of arrival), the latest `capacity` of them kept."""
    capacity = stats.times.shape[1]
    times = obs.feature_times
    valid = obs.feature_mask
    all_times = jnp.concatenate([stats.times, times], axis=1)
    all_hits = jnp.concatenate([stats.hits, obs.states == 1], axis=1)
    all_valid = jnp.concatenate([jnp.arange(capacity)[None, :] < stats.count[:, None], valid],
                                axis=1)
    order = jnp.argsort(jnp.where(all_valid, all_times, jnp.inf), axis=1, stable=True)
    total = stats.count + jnp.sum(valid, axis=1, dtype=jnp.int32)
    dropped = jnp.maximum(total - capacity, 0)
    order = jnp.take_along_axis(order, jnp.arange(capacity)[None, :] + dropped[:, None], axis=1)
    count = jnp.minimum(total, capacity)
    kept = jnp.arange(capacity)[None, :] < count[:, None]
    merged_times = jnp.where(kept, jnp.take_along_axis(all_times, order, axis=1), 0.0)
    merged_hits = kept & jnp.take_along_axis(all_hits, order, axis=1)
    return merged_times, merged_hits, count


# -- the fit ------------------------------------------------------------------------------------

# 2 pi = _TURN_HIGH + _TURN_LOW, the high part with few mantissa bits so that turns * _TURN_HIGH is
# exact (Cody-Waite reduction): the reduced angle is as accurate as the phase itself.
_TURN_HIGH = np.float32(6.28125)
_TURN_LOW = np.float32(2 * np.pi - 6.28125)
# float32 products everywhere (GPUs would otherwise round matrix-product inputs to TF32).
_EXACT = jax.lax.Precision.HIGHEST


def _phasors(frequencies, centred):
    """(cos, sin) [F, K, N] of w_k t for frequencies [F, K] and centred times [F, N].

    The phase is reduced to [-pi, pi] before the fast polynomial phasor. The [F, K, N] arrays are
    formed once and consumed by matrix products (XLA would otherwise recompute the phasors inside
    every reduction that reads them).
    """
    phase = frequencies[:, :, None] * centred[:, None, :]
    turns = jnp.floor(phase * np.float32(1 / (2 * np.pi)) + 0.5)
    return unit_phasor((phase - turns * _TURN_HIGH) - turns * _TURN_LOW)


def _logits(intercept, coefficients, frequencies, centred):
    """a0 + sum_k a_k cos(w_k t) + b_k sin(w_k t) at centred times [F, N] -> [F, N]."""
    cos, sin = _phasors(frequencies, centred)
    return (intercept[:, None] + _combine(coefficients[:, 0], cos)
            + _combine(coefficients[:, 1], sin))


def _combine(coefficients, phasors):
    """sum_k coefficients[f, k] phasors[f, k, n] -> [F, N]."""
    return jnp.einsum("fk,fkn->fn", coefficients, phasors, precision=_EXACT)


def _project(weights, phasors):
    """sum_n weights[f, n] phasors[f, k, n] -> [F, K]."""
    return jnp.einsum("fn,fkn->fk", weights, phasors, precision=_EXACT)


def _fit(times, hits, count, settings: _Settings) -> PeriodicStats:
    """The fit of every feature from the buffer (a deterministic function of it)."""
    if settings.shared:
        fitted = _fit_features(times, hits, count, _groups_of_identical_times(times, count),
                               settings)
    else:
        fitted = _per_block(lambda *block: _fit_features(*block, None, settings),
                            (times, hits, count), functools.partial(_unfitted, settings.order))
    return PeriodicStats(times, hits, count, *fitted)


def _per_block(function, arrays, empty):
    """`function` on blocks of features, one after the other, skipping blocks with no observation
    (padding): independent fits need not share an optimisation loop, and small blocks stay in cache.
    empty(features) is the result for a block of padding, given rather than found by tracing
    `function` once more (a second trace of the whole fit).
    """
    features = len(arrays[-1])
    block = max(1, min(_BLOCK_FEATURES, features // 8))  # features is a power of two or 65536 k

    def one(block_arrays):
        return jax.lax.cond(jnp.any(block_arrays[-1] > 0), lambda a: function(*a),
                            lambda a: empty(block), block_arrays)

    split = [a.reshape((features // block, block) + a.shape[1:]) for a in arrays]
    result = jax.lax.map(one, split)
    return jax.tree_util.tree_map(lambda a: a.reshape((features,) + a.shape[2:]), result)


def _unfitted(order: int, features: int):
    """The (centre, intercept, coefficients, frequencies) of features never observed: zeros."""
    zeros = jnp.zeros(features, jnp.float32)
    return (zeros, zeros, jnp.zeros((features, 2, order), jnp.float32),
            jnp.zeros((features, order), jnp.float32))


def _fit_features(times, hits, count, groups, settings: _Settings):
    """(centre, intercept, coefficients, frequencies) of a set of features; `groups` [F] labels the
    features that share frequencies (None: none do)."""
    capacity = times.shape[1]
    valid = jnp.arange(capacity)[None, :] < count[:, None]
    observed = count > 0
    first = times[:, 0]
    last = jnp.take_along_axis(times, jnp.maximum(count - 1, 0)[:, None], axis=1)[:, 0]
    centre = jnp.where(observed, 0.5 * (first + last), 0.0)
    # Half the span, the unit of the frequency parameters (phase accumulated from the centre to the
    # end); at least a second, for features observed once.
    half_span = jnp.maximum(0.5 * (last - first), 1.0)
    centred = jnp.where(valid, times - centre[:, None], 0.0)
    x = hits.astype(jnp.float32)
    weight = valid.astype(jnp.float32)

    intercept, coefficients, start, grid = _fremen_start(centred, hits, valid, groups, settings)
    theta_grid = grid * half_span[:, None]
    params = {"intercept": intercept, "coefficients": coefficients,
              "theta": start * half_span[:, None]}

    def objective_and_gradients(params):
        frequencies = params["theta"] / half_span[:, None]
        cos, sin = _phasors(frequencies, centred)
        a, b = params["coefficients"][:, 0], params["coefficients"][:, 1]
        z = params["intercept"][:, None] + _combine(a, cos) + _combine(b, sin)
        residual = (jax.nn.sigmoid(z) - x) * weight
        l2 = settings.l2
        objective = (jnp.sum(weight * (jax.nn.softplus(z) - x * z), axis=1)
                     + l2 * (params["intercept"] ** 2
                             + jnp.sum(params["coefficients"] ** 2, axis=(1, 2))))
        grad_coefficients = jnp.stack([_project(residual, cos), _project(residual, sin)], axis=1)
        grad_frequency = (_project(residual * centred, cos) * b
                          - _project(residual * centred, sin) * a)
        grad_theta = grad_frequency / half_span[:, None]
        if groups is not None:
            grad_theta = jax.ops.segment_sum(grad_theta, groups, num_segments=len(groups))[groups]
        gradients = {"intercept": jnp.sum(residual, axis=1) + 2 * l2 * params["intercept"],
                     "coefficients": grad_coefficients + 2 * l2 * params["coefficients"],
                     "theta": grad_theta}
        return objective, gradients

    params = _adam(objective_and_gradients, params, len(count), settings)
    # A frequency the data cannot tell from its FreMEn candidate (their phases part by less than
    # 2 pi over the span, i.e. |theta - theta_grid| < pi) goes back to the candidate.
    theta = params["theta"]
    theta = jnp.where(jnp.abs(theta - theta_grid) < math.pi, theta_grid, theta)
    frequencies = theta / half_span[:, None]
    intercept, coefficients = _newton(params["intercept"], params["coefficients"], frequencies,
                                      centred, x, weight, settings)
    return centre, intercept, coefficients, frequencies


def _adam(objective_and_gradients, params, features: int, settings: _Settings):
    """At most `settings.steps` Adam steps (cosine-decayed), stopped once no feature's objective
    fell by more than `tolerance` (relative) over the last `check_every` steps."""
    optimizer = optax.adam(optax.cosine_decay_schedule(settings.learning_rate,
                                                       max(settings.steps, 1)))

    def keep_going(carry):
        step, _, _, _, done = carry
        return (step < settings.steps) & ~done

    def adam_step(carry):
        step, params, opt_state, checkpoint, _ = carry
        objective, gradients = objective_and_gradients(params)
        updates, opt_state = optimizer.update(gradients, opt_state, params)
        params = optax.apply_updates(params, updates)
        at_check = (step + 1) % settings.check_every == 0
        decrease = (checkpoint - objective) / (jnp.abs(objective) + 1.0)
        done = at_check & jnp.all(decrease <= settings.tolerance)
        checkpoint = jnp.where(at_check, objective, checkpoint)
        return step + 1, params, opt_state, checkpoint, done

    carry = (jnp.int32(0), params, optimizer.init(params),
             jnp.full(features, jnp.inf, jnp.float32), jnp.bool_(False))
    return jax.lax.while_loop(keep_going, adam_step, carry)[1]


def _fremen_start(centred, hits, valid, groups, settings: _Settings):
    """Starting intercept [F], coefficients [F, 2, K], frequencies [F, K] (rad/s) and the FreMEn
    candidates they were refined from [F, K].

    FreMEn's spectrum of the buffer picks the K candidates of largest |c_k| (|c_k|^2 summed over a
    group when frequencies are shared); each then moves to the largest |c(w)| within half a
    candidate spacing (candidates are harmonics of max_period, 1 / max_period apart), on a grid of
    `_REFINE` points, so that gradient descent starts in the basin of the spectral peak rather than
    of a side lobe: that is what finds periods off FreMEn's grid.
    """
    features = len(hits)
    x = hits.astype(jnp.float32)
    weight = valid.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(weight, axis=1), 1.0)
    mean = jnp.sum(x * weight, axis=1) / n
    deviation = (x - mean[:, None]) * weight / n[:, None]
    if groups is not None and hits.shape[1] <= _GRAM_CAPACITY:
        index = _group_strongest(centred, deviation, groups, settings)
    else:
        # [F, candidates], longest first
        power = _candidate_power(centred, deviation, settings.max_period)
        if groups is not None:
            power = jax.ops.segment_sum(power, groups, num_segments=features)[groups]
        # top_k puts the lower index (the longer period) first among equal powers, as FreMEn does.
        index = jax.lax.top_k(power, settings.order)[1]
    candidates = jnp.asarray(2 * np.pi / default_periods(settings.max_period), jnp.float32)[index]
    spacing = 2 * np.pi / settings.max_period
    offsets = jnp.asarray(np.linspace(-0.5, 0.5, _REFINE) * spacing, jnp.float32)
    nearby = (candidates[:, :, None] + offsets).reshape(features, -1)  # [F, K * R]
    cos, sin = _phasors(nearby, centred)
    c = jnp.stack([_project(deviation, cos), _project(deviation, sin)], axis=1)
    power = jnp.sum(c ** 2, axis=1)
    if groups is not None:
        power = jax.ops.segment_sum(power, groups, num_segments=features)[groups]
    best = jnp.argmax(power.reshape(features, settings.order, _REFINE), axis=2)
    pick = (jnp.arange(settings.order) * _REFINE)[None, :] + best
    kept = jnp.take_along_axis(c, pick[:, None, :], axis=2)
    # p ~ p0 + 2 Re(c e^{-jwt}) linearised in logit space around p0.
    p0 = jnp.clip(mean, 0.05, 0.95)
    coefficients = jnp.clip(2.0 * kept / (p0 * (1 - p0))[:, None, None], -3.0, 3.0)
    matched = jnp.sum(x * weight, axis=1)
    intercept = jnp.log((matched + 0.5) / (jnp.sum(weight, axis=1) - matched + 0.5))
    return intercept, coefficients, jnp.take_along_axis(nearby, pick, axis=1), candidates


def _candidate_power(centred, deviation, max_period: int):
    """|c_k|^2 [F, candidates] of FreMEn's candidate periods max_period // k (longest first),
    c_k = sum_t d_t e^{j w_k t} with the deviations d [F, C] = (x - p0) / n: FreMEn's spectrum,
    its phases reduced exactly modulo each period (tempjax._phase). The phasors [F, candidates,
    block] of `_SPECTRUM_TIMES` times at a time feed two matrix products: one fusion and two
    products to compile, where FreMEn's update (four sums kept apart) costs several times as many.
    """
    features, capacity = centred.shape
    table = period_table(default_periods(max_period))
    column = PeriodTable(*(np.asarray(field)[:, None] for field in table))
    block = min(capacity, _SPECTRUM_TIMES)
    blocks = -(-capacity // block)
    padding = blocks * block - capacity  # zero deviations: the padding adds nothing
    centred = jnp.pad(centred, ((0, 0), (0, padding))).reshape(features, blocks, block)
    deviation = jnp.pad(deviation, ((0, 0), (0, padding))).reshape(features, blocks, block)

    def add(i, sums):
        cos, sin = unit_phasor(reduced_angle(centred[:, i, None, :], column))
        weights = deviation[:, i]
        return sums[0] + _project(weights, cos), sums[1] + _project(weights, sin)

    zero = jnp.zeros((features, len(table.whole)), jnp.float32)
    if blocks == 1:
        real, imaginary = add(0, (zero, zero))
    else:
        real, imaginary = jax.lax.fori_loop(0, blocks, add, (zero, zero))
    return real ** 2 + imaginary ** 2


def _group_strongest(centred, deviation, groups, settings: _Settings):
    """[F, K] indices of the `order` candidates of largest |c_k|^2 summed over each group, from
    one row of phasors per group rather than per feature.

    The features of a group share their times, so sum_f |c_fk|^2 = e_k^H M e_k with e_k the
    group's phasors [C] and M = sum_f d_f d_f^T the Gram matrix [C, C] of its members'
    deviations d = (x - p0) / n: the FreMEn spectrum (c_k = sum_t d_t e^{j w_k t}) summed over the
    group. Groups (labels 0 .. G - 1) are handled a batch at a time in a loop of G / batch steps.
    """
    features, capacity = centred.shape
    group_times = jnp.zeros_like(centred).at[groups].set(centred)  # members' times are the same
    gram = jax.ops.segment_sum(deviation[:, :, None] * deviation[:, None, :], groups,
                               num_segments=features)
    table = period_table(default_periods(settings.max_period))
    column = PeriodTable(*(np.asarray(field)[:, None] for field in table))
    batch = min(features, _GROUP_BATCH)
    rows = -(-features // batch) * batch
    group_times = jnp.pad(group_times, ((0, rows - features), (0, 0)))
    gram = jnp.pad(gram, ((0, rows - features), (0, 0), (0, 0)))

    def strongest(i, index):
        start = i * batch
        times = jax.lax.dynamic_slice_in_dim(group_times, start, batch)
        members = jax.lax.dynamic_slice_in_dim(gram, start, batch)
        cos, sin = unit_phasor(reduced_angle(times[:, None, :], column))  # [B, candidates, C]
        power = (jnp.sum(jnp.einsum("bkt,btu->bku", cos, members, precision=_EXACT) * cos, 2)
                 + jnp.sum(jnp.einsum("bkt,btu->bku", sin, members, precision=_EXACT) * sin, 2))
        # top_k puts the lower index (the longer period) first among equal powers, as FreMEn does.
        return jax.lax.dynamic_update_slice_in_dim(
            index, jax.lax.top_k(power, settings.order)[1], start, axis=0)

    used = -(-(jnp.max(groups) + 1) // batch)
    index = jax.lax.fori_loop(0, used, strongest, jnp.zeros((rows, settings.order), jnp.int32))
    return index[groups]


def _newton(intercept, coefficients, frequencies, centred, x, weight, settings: _Settings):
    """Newton iterations on beta = (a0, a, b) at fixed frequencies (convex: L2 makes the Hessian
    positive definite); a step is halved, or not taken, if it would raise the objective."""
    cos, sin = _phasors(frequencies, centred)
    design = jnp.concatenate([jnp.ones_like(centred)[:, None, :], cos, sin], axis=1)  # [F, 2K+1, N]
    beta = jnp.concatenate([intercept[:, None], coefficients[:, 0], coefficients[:, 1]], axis=1)
    size = beta.shape[1]
    l2 = settings.l2

    def objective(beta):
        z = _combine(beta, design)
        return jnp.sum(weight * (jax.nn.softplus(z) - x * z), axis=1) + l2 * jnp.sum(beta ** 2, 1)

    def step(_, beta):
        p = jax.nn.sigmoid(_combine(beta, design))
        gradient = _project((p - x) * weight, design) + 2 * l2 * beta
        curvature = weight * p * (1 - p)
        hessian = (jnp.einsum("fdn,fen->fde", design * curvature[:, None, :], design,
                              precision=_EXACT)
                   + (2 * l2 + 1e-6) * jnp.eye(size))
        # Cholesky: the Hessian is positive definite (and compiles far faster than a general solve);
        # should it fail (NaN), the objective test below keeps beta.
        factor = jnp.linalg.cholesky(hessian)
        full = beta - jax.scipy.linalg.cho_solve((factor, True), gradient[..., None])[..., 0]
        half = 0.5 * (beta + full)
        before, after, halfway = objective(beta), objective(full), objective(half)
        return jnp.where((after <= before)[:, None], full,
                         jnp.where((halfway <= before)[:, None], half, beta))

    beta = jax.lax.fori_loop(0, settings.newton_steps, step, beta)
    order = settings.order
    return beta[:, 0], jnp.stack([beta[:, 1:order + 1], beta[:, order + 1:]], axis=1)


def _groups_of_identical_times(times, count):
    """[F] int32 group label per feature: features with exactly the same valid times share one.

    Rows are hashed (two 32-bit mixes of the float bits) and sorted by hash; a row starts a new
    group unless it equals its predecessor exactly, so different rows never share a group.
    """
    bits = jax.lax.bitcast_convert_type(times, jnp.uint32)
    slots = jnp.arange(times.shape[1], dtype=jnp.uint32)[None, :]
    valid = slots < count[:, None].astype(jnp.uint32)
    keys = []
    for salt in (np.uint32(0x9E3779B9), np.uint32(0x85EBCA6B)):
        mixed = _mix(bits ^ (slots * salt))
        keys.append(jnp.sum(jnp.where(valid, mixed, 0), axis=1, dtype=jnp.uint32)
                    ^ _mix(count.astype(jnp.uint32) + salt))
    order = jnp.lexsort((keys[1], keys[0]))
    ordered_times, ordered_count = times[order], count[order]
    same = jnp.concatenate([jnp.array([False]),
                            (ordered_count[1:] == ordered_count[:-1])
                            & jnp.all(ordered_times[1:] == ordered_times[:-1], axis=1)])
    label = jnp.cumsum(~same) - 1
    return jnp.zeros(len(count), jnp.int32).at[order].set(label.astype(jnp.int32))


def _mix(value):
    """A 32-bit integer finaliser (MurmurHash3's fmix32)."""
    value = value ^ (value >> 16)
    value = value * np.uint32(0x85EBCA6B)
    value = value ^ (value >> 13)
    value = value * np.uint32(0xC2B2AE35)
    return value ^ (value >> 16)


register(ModelSpec(
    "periodic", periodic,
    options=(Option("order", integer, "number of frequencies"),
             Option("shared", flag, "true: one set of frequencies per local map"),
             Option("l2", number, "weight of the squared coefficients"),
             Option("steps", integer, "most Adam steps"),
             Option("learning_rate", number, "initial Adam step"),
             Option("tolerance", number, "relative decrease that stops Adam early"),
             Option("check_every", integer, "steps between the early-stop checks"),
             Option("newton_steps", integer, "Newton iterations on the coefficients"),
             Option("max_period", integer, "seconds; starting periods max_period // k")),
    examples={"periodic": {"order": 2}, "periodic_shared": {"order": 2, "shared": True}},
    invalid=({"order": 0}, {"order": -1}, {"l2": -1.0}, {"learning_rate": 0.0},
             {"max_period": 3600}, {"order": 85}, {"check_every": 0}, {"tolerance": -1.0},
             {"steps": -3}),
    # FreMEn's float32 phase error (fremen.py), plus the Adam fit's float32 rounding, which differs
    # between a jitted and an eager fit on older XLA (7.9e-5 seen on jax 0.6.1).
    tolerance=2e-4))
