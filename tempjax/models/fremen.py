"""FreMEn, the frequency map enhancement model (Krajnik et al., IEEE T-RO 2017).

Signal x_i = [s_i == +1]. With n observations, p0 = sum x / n and, for every candidate period
P_k (w_k = 2 pi / P_k), c_k = (1/n) sum (x_i - p0) e^{j w_k t_i}. The `order` periods of largest
|c_k| are kept (ties: the longer period) and p(t) = p0 + sum 2 |c_k| cos(w_k t - arg c_k), clipped.

The state holds sufficient statistics, so any split of the observations into updates gives the
batch result: n, sum x, and per period sum x e^{jwt} and sum e^{jwt}, with times relative to the
state's exact integer reference. Phases are reduced modulo each period before any float32
trigonometry (tempjax._phase), so epoch clocks lose nothing.

Kernels. Map layout: a tile is up to 256 features of one local map, whose phasors [K, T] are
computed once and enter a [2K, T] x [T, features] product (periods-major, so every later stage
runs along contiguous features); a feature never matched needs no tile row at all. The sums
e^{jwt} come from one more row of the same product (the tile's mask), or, where every feature
needs them (`update`), once per map. An `update` of a few steps (the repeat loop's one-step
update) needs no tiles: one phasor per map, period and step, gathered and weighed for every feature
(_direct_sums). Event layout: every feature has its own times, so there is
one phasor per observation and period; a block of 256 features accumulates its sums [K, 256]
over its observations, a few at a time, in registers and the L2 cache (`_event_sums`). The lean
fit weighs each observation by x - p0, so one cos and one sin per observation and period give c;
`update` keeps the signal and the balance sums apart (four sums of the same cos and sin).
Batches of tiles or blocks run inside one compiled loop, so no [F, T, K] array ever exists, and
the memory-lean `fremen_fit_predict` / `fremen_components(model, history)` keep only the selected
components of every tile or block, never the [F, K] statistics.
"""
from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import _checks
from .._phase import (PeriodTable, cosine, period_table, reduced_angle, sine, take,
                     unit_phasor)
from .._time import bucket
from ..history import History, Observations
from .base import (ModelState, TemporalModel, _slice_scores,
                   device_observations, make_model, prediction_offsets)
from .counting import tally
from .registry import ModelSpec, Option, integer, numbers, or_none, register

__all__ = ["fremen", "fremen_components", "fremen_spectrum", "fremen_fit_predict",
           "fremen_order_errors", "FremenComponents", "FremenKernel", "OrderErrors"]

SHORTEST_DEFAULT_PERIOD = 7200
# The supported candidate periods: at most MAX_CANDIDATES of them (the statistics hold two float32
# sums per feature and period), each within PERIOD_RANGE seconds, where its float32 constants
# (the period, 2 pi / P) are finite and predictions within 2**31 s of the reference resolve it.
MAX_CANDIDATES = 8192
PERIOD_RANGE = (1.0, float(1 << 31))
MAX_PERIOD_RANGE = (SHORTEST_DEFAULT_PERIOD, (MAX_CANDIDATES + 1) * SHORTEST_DEFAULT_PERIOD - 1)
# Times per block of the spectral sums, tile rows per batch, features per map tile, features per
# block of the per-feature stages: a batch's phasors and products stay within the L2 cache (tuned
# on the CPU; the GPU is not sensitive to them).
_TIME_BLOCK = 256
_BATCH_ROWS = 1024
_MAX_TILE_FEATURES = 256
_FEATURE_BLOCK = 2048
# Event layout: features per block, and observations per step of its loop with one weight and
# with several (_event_sums). A block's sums (2 or 4 x [K, 256] float32) stay in the L2 cache;
# each step's fusions evaluate its observations' phasors in registers (measured on the CPU: the
# reduction of several weights is slower over 8 observations, and three times slower over 16).
_EVENT_FEATURES = 256
# Map layout: the most steps whose sums `update` forms elementwise (_direct_sums), as a
# step of the repeat loop needs, rather than in tiles.
_DIRECT_STEPS = 4
_EVENT_STEPS = 8
_EVENT_SHARED_STEPS = 4
# The largest order and number of candidate periods for which _strongest streams over the periods
# instead of calling lax.top_k, and the periods per step of its loop (measured on the CPU: one
# fused step of two periods is about 1.3 times as fast as one of a single period, more gain
# nothing; a fully unrolled loop was three times as slow and compiled for a second more).
_STREAMED_ORDER = 2
_STREAMED_PERIODS = 128
_STREAMED_UNROLL = 2


class FremenStats(NamedTuple):
    """Sufficient statistics; times relative to the state's reference.

    count: [F] int32 valid observations. positives: [F] int32 observations with state +1.
    signal: [F, 2, K] float32, sum x_i (cos, sin)(w_k t_i). balance: [F, 2, K] float32,
    sum (cos, sin)(w_k t_i). Periods are in the model's candidate order (longest first).
    """

    count: jax.Array
    positives: jax.Array
    signal: jax.Array
    balance: jax.Array


class FremenComponents(NamedTuple):
    """Fitted FreMEn components per feature (numpy), for plots and reports.

    mean: [F] p0 (0.5 for a feature never observed). periods: [F, J] seconds.
    amplitudes: [F, J] |c|.
    phases: [F, J] radians on the user's clock (the clock of the history's times), so that
    p(t) = mean + sum_j 2 amplitudes_j cos(2 pi t / periods_j - phases_j) before clipping.
    J is the model's order (components sorted by amplitude) or, for `fremen_spectrum`, every
    candidate period (in candidate order).
    """

    mean: np.ndarray
    periods: np.ndarray
    amplitudes: np.ndarray
    phases: np.ndarray


class OrderErrors(NamedTuple):
    """errors: [F, order + 1] mean error of the predictions of orders 0..order at the observations
    (NaN for a feature without any). best_order: [F] the order FreMEn's evaluate picks: the lowest
    one that no higher order beats by more than 0.001."""

    errors: np.ndarray
    best_order: np.ndarray


class FremenKernel(NamedTuple):
    """The kernel of a FreMEn model: a `Kernel`'s init, update and predict, and the engine (the
    compiled functions of its configuration) that the FreMEn helpers need. The helpers recognise
    a FreMEn model by this type."""

    init: Callable
    update: Callable
    predict: Callable
    engine: "_Engine"


class _Fitted(NamedTuple):
    """Kept components on the device: mean [F], index [F, J] into the candidate periods,
    coefficients [F, 2, J] (real, imaginary parts of c on the state's clock)."""

    mean: jax.Array
    index: jax.Array
    coefficients: jax.Array


def default_periods(max_period: int) -> np.ndarray:
    """FreMEn's candidates: max_period // k for k = 1 .. max_period // 7200 (integer division)."""
    harmonics = np.arange(1, max_period // SHORTEST_DEFAULT_PERIOD + 1)
    return (max_period // harmonics).astype(np.float64)


def fremen(order: int = 2, max_period: int = 604800, periods=None,
           clip=(0.01, 0.99)) -> TemporalModel:
    """The FreMEn model.

    order: number of periodic components kept (0: the mean only). max_period: seconds; the candidate
    periods are max_period // k, k = 1 .. max_period // 7200 (84 for a week). periods: explicit
    candidate periods in seconds instead (then max_period is not used). clip: (low, high) bounds of
    the predicted probability, or None for the raw estimate.
    """
    order = _checks.count("order", order)
    max_period = _checks.count("max_period", max_period)
    if periods is None:
        if max_period < SHORTEST_DEFAULT_PERIOD:
            raise ValueError(f"max_period must be >= {SHORTEST_DEFAULT_PERIOD} s, so that there is "
                             f"a candidate period (max_period // k for k = 1 .. max_period // "
                             f"{SHORTEST_DEFAULT_PERIOD}), got {max_period}")
        if max_period > MAX_PERIOD_RANGE[1]:
            raise ValueError(f"max_period = {max_period} s is outside the supported range "
                             f"[{MAX_PERIOD_RANGE[0]}, {MAX_PERIOD_RANGE[1]}] s (at most "
                             f"{MAX_CANDIDATES} candidate periods); give explicit periods for "
                             "longer ones")
        candidates = default_periods(max_period)
    else:
        candidates = _candidate_periods(periods)
    if order > len(candidates):
        raise ValueError(f"order = {order} is more than the {len(candidates)} candidate periods")
    clip = _clip(clip)
    engine = _engine(order, tuple(candidates.tolist()), clip)
    params = {"order": order, "max_period": max_period, "periods": engine.periods, "clip": clip}
    return make_model("fremen", params, engine.kernel)


def fremen_components(model: TemporalModel, fitted) -> FremenComponents:
    """The kept components of every feature: from a state of `model`, or fitted straight from a
    History without forming the [F, K] statistics (memory: the history plus O(F x order))."""
    engine = _model_engine(model)
    if isinstance(fitted, History):
        obs = device_observations(fitted, bucket(fitted.num_features), fitted.origin)
        kept = engine.fit_compiled(obs)
        return engine.describe(kept, fitted.origin, fitted.num_features)
    _check_state(fitted, "fitted", " or a History")
    return engine.describe(engine.components_compiled(fitted.stats), fitted.reference,
                           fitted.num_features)


def fremen_spectrum(model: TemporalModel, state: ModelState) -> FremenComponents:
    """Every candidate period's component of every feature ([F, K] arrays, candidate order)."""
    engine = _model_engine(model)
    _check_state(state)
    return engine.describe(engine.spectrum_compiled(state.stats), state.reference,
                           state.num_features)


def fremen_fit_predict(model: TemporalModel, history: History, times) -> jax.Array:
    """`model.predict(tj.fit(model, history), times)` without forming the [F, K] statistics.

    For large routes: the device holds the history, O(F x order) components and the scores. The
    fit is compiled once per shape bucket, the evaluation once per number of times.
    """
    engine = _model_engine(model)
    if not isinstance(history, History):
        raise TypeError(f"history must be a tempjax History, got {type(history).__name__}")
    offsets, scalar = prediction_offsets(times, history.origin)
    obs = device_observations(history, bucket(history.num_features), history.origin)
    # Two calls, the evaluation compiled for the exact number of times: its scores [F', Q] are
    # then returned without a copy (_slice_scores); the fit is compiled once per shape bucket.
    scores = engine.evaluate_compiled(engine.fit_compiled(obs), jnp.asarray(offsets))
    return _slice_scores(scores, history.num_features, len(offsets), scalar)


def fremen_order_errors(model: TemporalModel, history: History, evaluate_on: History | None = None,
                        metric: str = "absolute") -> OrderErrors:
    """Error of orders 0 .. model's order, fitted on `history`, at the observations of `evaluate_on`
    (default: `history` itself, the training error of FreMEn's evaluate).

    metric: "absolute" (mean |x - p|, FreMEn's evaluate) or "squared" (mean (x - p)^2, the Brier
    score). p is the model's clipped prediction (build the model with clip=None for the raw
    estimate that FreMEn's evaluate uses).
    """
    engine = _model_engine(model)
    if metric not in ("absolute", "squared"):
        raise ValueError(f"metric must be 'absolute' or 'squared', got {metric!r}")
    state = model.update(model.init(history.num_features), history)
    target = history if evaluate_on is None else evaluate_on
    if not isinstance(target, History):
        raise TypeError(f"evaluate_on must be a tempjax History, got {type(target).__name__}")
    _checks.check_same("evaluate_on.num_features", target.num_features,
                       "history.num_features", history.num_features)
    obs = device_observations(target, bucket(history.num_features), state.reference)
    errors = np.asarray(engine.order_errors_compiled(state.stats, obs, metric == "squared"),
                        np.float64)[: history.num_features]
    return OrderErrors(errors, _best_order(errors))


# -- the engine: compiled functions of one (order, periods, clip) ---------------------------------


class _Engine:
    def __init__(self, order: int, periods: tuple, clip):
        self.order = order
        self.periods = periods
        self.clip = clip
        self.table = period_table(np.asarray(periods))
        self.kernel = FremenKernel(self.init, self.update, self.predict, self)
        self.components_compiled = jax.jit(self.components)
        self.spectrum_compiled = jax.jit(self.spectrum)
        self.fit_compiled = jax.jit(self.fit)
        self.evaluate_compiled = jax.jit(self.evaluate)
        self.order_errors_compiled = jax.jit(self.order_errors, static_argnums=2)

    @property
    def num_periods(self) -> int:
        return len(self.periods)

    # Kernel ------------------------------------------------------------------------------------

    def init(self, num_features: int) -> FremenStats:
        counts = jnp.zeros(num_features, jnp.int32)
        sums = jnp.zeros((num_features, 2, self.num_periods), jnp.float32)
        return FremenStats(counts, counts, sums, sums)

    def update(self, stats: FremenStats, obs: Observations) -> FremenStats:
        count, positives = _counts(obs)
        if obs.group is None:
            def weights(members, states, valid):
                return jnp.stack([states == 1, valid]).astype(jnp.float32)

            def rows(members, sums):  # [2, 2, K, B] -> signal, balance [B, 2, K]
                return jnp.moveaxis(sums[0], -1, 0), jnp.moveaxis(sums[1], -1, 0)
            signal, balance = _event_spectra(obs, self.table, weights, rows)
        else:
            if obs.times.shape[1] <= _DIRECT_STEPS:
                signal, balance = _direct_sums(obs, self.table)
            else:
                # A feature never matched adds nothing to its signal sums: it needs no tile row.
                map_balance = _map_balance(obs, self.table)
                signal = _tile_spectra(obs, self.table,
                                       lambda members, signal, balance: jnp.moveaxis(signal, -1, 1),
                                       positives > 0, map_balance)
                balance = map_balance[obs.group]
        return FremenStats(stats.count + count, stats.positives + positives,
                           stats.signal + signal, stats.balance + balance)

    def predict(self, stats: FremenStats, offsets: jax.Array) -> jax.Array:
        return self.evaluate(self.components(stats), offsets)

    # Stages --------------------------------------------------------------------------------------

    def components(self, stats: FremenStats) -> _Fitted:
        def kept(s):
            # In the stored layout: only the amplitudes [B, K] are turned features-last for the
            # selection, and only the kept coefficients are gathered.
            mean, scale = _factors(s.count, s.positives)
            coefficients = (s.signal - mean[:, None, None] * s.balance) * scale[:, None, None]
            amplitude = jnp.sqrt(coefficients[:, 0] ** 2 + coefficients[:, 1] ** 2)
            index = _strongest(amplitude.T, self.order).T                   # [B, J]
            return _Fitted(mean, index, jnp.take_along_axis(coefficients, index[:, None, :],
                                                            axis=2))
        return _blocks(kept, stats)

    def spectrum(self, stats: FremenStats) -> _Fitted:
        def everything(s):
            index = jnp.broadcast_to(jnp.arange(self.num_periods, dtype=jnp.int32),
                                     s.count.shape + (self.num_periods,))
            return _Fitted(_mean(s.count, s.positives), index, stats_coefficients(s))
        return _blocks(everything, stats)

    def evaluate(self, fitted: _Fitted, offsets: jax.Array) -> jax.Array:
        cos, sin = unit_phasor(reduced_angle(offsets[:, None], self.table))  # [Q, K]
        cos, sin = cos.T, sin.T

        # One fused loop over [F, Q] (its only array), with one row gather per kept component:
        # cheaper than a [F, J, Q] gather.
        scores = fitted.mean[:, None]
        for j in range(fitted.index.shape[1]):
            scores = scores + 2.0 * (fitted.coefficients[:, 0, j, None] * cos[fitted.index[:, j]]
                                     + fitted.coefficients[:, 1, j, None] * sin[fitted.index[:, j]])
        return self._clip(jnp.broadcast_to(scores, fitted.mean.shape + offsets.shape))

    def fit(self, obs: Observations) -> _Fitted:
        count, positives = _counts(obs)
        # A constant signal has c = 0 at every period: its components need no spectral sums.
        varying = (positives > 0) & (positives < count)

        mean, scale = _factors(count, positives)
        # An empty tile or block slot (member F) reads the last feature's factors; it is unused.
        if obs.group is None:
            def weights(members, states, valid):  # x - p0 at the valid observations: [1, B, T]
                centre = jnp.take(mean, members, mode="clip")[:, None]
                return jnp.where(valid, (states == 1) - centre, 0.0)[None]

            def kept(members, sums):
                return _select(jnp.take(mean, members, mode="clip"),
                               sums[0] * jnp.take(scale, members, mode="clip"), self.order)
            fitted = _event_spectra(obs, self.table, weights, kept, varying)
        else:
            def kept(members, signal, balance):
                member_mean = jnp.take(mean, members, mode="clip")
                coefficients = _coefficients(member_mean, jnp.take(scale, members, mode="clip"),
                                             signal, balance[..., None])
                return _select(member_mean, coefficients, self.order)

            # The balance sums of a tile's row come from the same products as its features' sums.
            fitted = _tile_spectra(obs, self.table, kept, varying)
        longest = jnp.arange(self.order, dtype=jnp.int32)  # where every |c| ties at 0
        return _Fitted(mean, jnp.where(varying[:, None], fitted.index, longest),
                       fitted.coefficients)

    def order_errors(self, stats: FremenStats, obs: Observations, squared: bool) -> jax.Array:
        fitted = self.components(stats)
        rows = (jnp.arange(obs.states.shape[0], dtype=jnp.int32) if obs.group is None
                else obs.group)

        def block(args):
            f, states, row = args
            times, valid = obs.times[row][..., None], obs.mask[row]            # [B, T, 1]
            angle = reduced_angle(times, take(self.table, f.index[:, None, :]))  # [B, T, J]
            cos, sin = unit_phasor(angle)
            waves = 2.0 * (cos * f.coefficients[:, None, 0] + sin * f.coefficients[:, None, 1])
            cumulative = jnp.concatenate([jnp.zeros_like(times), jnp.cumsum(waves, axis=-1)],
                                         axis=-1)                                # [B, T, J + 1]
            deviation = (states == 1)[..., None] - self._clip(f.mean[:, None, None] + cumulative)
            deviation = deviation ** 2 if squared else jnp.abs(deviation)
            total = jnp.sum(jnp.where(valid[..., None], deviation, 0.0), axis=1)
            n = jnp.sum(valid, axis=1)[:, None]
            return jnp.where(n > 0, total / jnp.maximum(n, 1), jnp.nan)
        return _blocks(block, (fitted, obs.states, rows))

    # Host side -----------------------------------------------------------------------------------

    def describe(self, fitted: _Fitted, reference: int | None, num_features: int):
        index = np.asarray(fitted.index)[:num_features]
        coefficients = np.asarray(fitted.coefficients, np.float64)[:num_features]
        periods = np.asarray(self.periods)[index]
        # arg c on the user's clock = arg c on the state's clock + w * reference, with the
        # reference reduced modulo each period in float64 (exact for integer periods).
        turn = np.fmod(float(reference or 0), periods) / periods
        phases = np.arctan2(coefficients[:, 1], coefficients[:, 0]) + 2.0 * np.pi * turn
        phases = np.angle(np.exp(1j * phases))
        amplitudes = np.hypot(coefficients[:, 0], coefficients[:, 1])
        return FremenComponents(np.asarray(fitted.mean, np.float64)[:num_features], periods,
                                amplitudes, phases)

    def _clip(self, probability):
        return probability if self.clip is None else jnp.clip(probability, *self.clip)


@functools.lru_cache(maxsize=None)
def _engine(order: int, periods: tuple, clip) -> _Engine:
    # One engine (and so one set of compiled functions) per distinct configuration.
    return _Engine(order, periods, clip)


def _model_engine(model) -> _Engine:
    if not (isinstance(model, TemporalModel) and isinstance(model.kernel, FremenKernel)):
        what = model.name if isinstance(model, TemporalModel) else type(model).__name__
        raise TypeError(f"model must be a tempjax FreMEn model (tj.models.fremen(...)), got "
                        f"{what!r}")
    return model.kernel.engine


# -- array stages ------------------------------------------------------------------------------


def _counts(obs: Observations):
    """[F] int32 valid observations and observations with state +1 (no [F, T] int32 temporary)."""
    valid = jnp.sum(obs.mask, axis=1, dtype=jnp.int32)
    nonzero, mismatched = tally(obs.states)
    return valid if obs.group is None else valid[obs.group], nonzero - mismatched


def _mean(count, positives):
    """p0 = positives / count; 0.5 (no information) without observations."""
    n = jnp.maximum(count, 1).astype(jnp.float32)
    return jnp.where(count > 0, positives.astype(jnp.float32) / n, 0.5)


def _factors(count, positives):
    """Per feature: p0 (_mean) and the scale of its coefficients, 1 / n, or 0 for a constant
    signal, whose c is exactly 0 at every period."""
    n = jnp.maximum(count, 1).astype(jnp.float32)
    constant = (positives == 0) | (positives == count)
    return _mean(count, positives), jnp.where(constant, 0.0, 1.0 / n)


def _columns(stats: FremenStats):
    """A block of stored statistics ([B], [B, 2, K]) as the arguments of _coefficients (features
    last): mean, scale [B], signal, balance [2, K, B]."""
    return (*_factors(stats.count, stats.positives), jnp.moveaxis(stats.signal, 0, -1),
            jnp.moveaxis(stats.balance, 0, -1))


def stats_coefficients(stats: FremenStats) -> jax.Array:
    """c [F, 2, K] of every candidate period from the statistics of F features."""
    return jnp.moveaxis(_coefficients(*_columns(stats)), -1, 0)


def _coefficients(mean, scale, signal, balance):
    """c [..., 2, K, C] = (sum x e^{jwt} - p0 sum e^{jwt}) / n of C features from their factors
    mean, scale [..., C] (_factors)."""
    mean, scale = jnp.expand_dims(mean, (-3, -2)), jnp.expand_dims(scale, (-3, -2))
    return (signal - mean * balance) * scale


def _select(mean, coefficients, order: int) -> _Fitted:
    """The `order` components of largest |c|, the lower index (the longer period) first among
    equal amplitudes, of C features in the features-last layout (mean [..., C], coefficients c
    [..., 2, K, C]), which keeps every stage contiguous across features. Returns mean [..., C],
    index [..., C, J], coefficients [..., C, 2, J]."""
    amplitude = jnp.sqrt(coefficients[..., 0, :, :] ** 2 + coefficients[..., 1, :, :] ** 2)
    index = _strongest(amplitude, order)
    kept = jnp.take_along_axis(coefficients, index[..., None, :, :], axis=-2)
    return _Fitted(mean, jnp.moveaxis(index, -1, -2), jnp.moveaxis(kept, -1, -3))


def _strongest(amplitude, order: int):
    """Indices [..., order, C] of the largest values along axis -2 (the periods of C features), in
    decreasing order, the lower index first among equals (as lax.top_k).

    Up to _STREAMED_ORDER components of up to _STREAMED_PERIODS periods, a loop over the periods
    keeps a sorted list of the best `order` values of every feature: elementwise across features,
    each step is one fused loop, faster than lax.top_k on the CPU, and the program does not grow
    with the periods (so neither does its compile time).
    """
    periods = amplitude.shape[-2]
    features = amplitude.shape[:-2] + amplitude.shape[-1:]
    if order == 0:
        return jnp.zeros(amplitude.shape[:-2] + (0,) + amplitude.shape[-1:], jnp.int32)
    if order > _STREAMED_ORDER or periods > _STREAMED_PERIODS:
        return jnp.moveaxis(lax.top_k(jnp.moveaxis(amplitude, -2, -1), order)[1], -1, -2)

    def step(k, lists):
        best, index = lists
        value = lax.dynamic_index_in_dim(amplitude, k, amplitude.ndim - 2, keepdims=False)
        # best is sorted decreasingly, so `above` is False, then True along the list: the value
        # enters where it first beats an entry (strictly, so an equal earlier period stays ahead)
        # and pushes the rest down by one.
        above = [value > b for b in best]
        return tuple(zip(*[_insert(above, j, value, k, best, index) for j in range(order)]))

    start = ((jnp.full(features, -jnp.inf, amplitude.dtype),) * order,
             (jnp.zeros(features, jnp.int32),) * order)
    _, index = lax.fori_loop(0, periods, step, start, unroll=_STREAMED_UNROLL)
    return jnp.stack(index, axis=-2)


def _insert(above, j, value, k, best, index):
    """Entry j of the sorted list once `value` (period k) has entered it."""
    entry = (jnp.where(above[j], value, best[j]), jnp.where(above[j], k, index[j]))
    if j == 0:
        return entry
    return (jnp.where(above[j - 1], best[j - 1], entry[0]),
            jnp.where(above[j - 1], index[j - 1], entry[1]))


def _blocks(function, tree):
    """`function` (of arrays with a leading feature axis) on `tree`, a block of features at a time,
    so that no stage holds more than a block's temporaries."""
    features = jax.tree_util.tree_leaves(tree)[0].shape[0]
    block = min(features, _FEATURE_BLOCK)
    blocks = -(-features // block)

    def split(leaf):  # explicit shapes: leaves may be empty ([F, 0] at order 0)
        leaf = jnp.pad(leaf, [(0, blocks * block - features)] + [(0, 0)] * (leaf.ndim - 1))
        return leaf.reshape((blocks, block) + leaf.shape[1:])

    def join(leaf):
        return leaf.reshape((blocks * block,) + leaf.shape[2:])[:features]

    return jax.tree_util.tree_map(join, lax.map(function, jax.tree_util.tree_map(split, tree)))


def _gather(values, index):
    return jnp.take(values, index, axis=0, mode="fill", fill_value=0)


class _Tiles(NamedTuple):
    """members: [batches, N, C] feature rows of every tile (num_features where there is none).
    rows: [batches, N] the row of obs.times / obs.mask that each tile's features share.
    used: how many batches hold any feature (the others come last). slot: [F] the position of every
    feature among the flattened [batches * N * C] tile rows (past the end for a feature in no
    tile), or None when the tile rows are the features in order."""

    members: jax.Array
    rows: jax.Array
    used: jax.Array | int
    slot: jax.Array | None


def _tiles(obs: Observations, active) -> _Tiles:
    """Map layout: tiles of the features where `active` [F] is True (None: all)."""
    features, steps = obs.states.shape
    maps = obs.mask.shape[0]
    # Features per tile: about the mean number per map, so tiles are mostly full.
    width = 1 << max(0, min((features // maps).bit_length() - 1,
                            _MAX_TILE_FEATURES.bit_length() - 1))
    tiles = -(-features // width) + maps  # at least the number of tiles needed
    per_batch = max(1, min(tiles, _BATCH_ROWS // width,
                           _BATCH_ROWS * _TIME_BLOCK // (width * steps)))
    tiles = -(-tiles // per_batch) * per_batch
    # Inactive features get the key `maps`, past every map: they sort last and fill no tile.
    key = obs.group if active is None else jnp.where(active, obs.group, maps)
    sizes = jnp.zeros(maps + 1, jnp.int32).at[key].add(1)
    tiles_of_map = ((sizes + width - 1) // width).at[maps].set(0)
    first_tile = jnp.cumsum(tiles_of_map) - tiles_of_map
    first_feature = jnp.cumsum(sizes) - sizes
    order = _stable_order(key, maps)
    sorted_key = key[order]
    rank = jnp.arange(features, dtype=jnp.int32) - first_feature[sorted_key]
    sorted_tile = first_tile[sorted_key] + rank // width
    sorted_slot = jnp.where(sorted_key < maps, sorted_tile * width + rank % width, tiles * width)
    members = jnp.full(tiles * width, features, jnp.int32).at[sorted_slot].set(order, mode="drop")
    rows = jnp.zeros(tiles, jnp.int32).at[sorted_tile].set(sorted_key, mode="drop")
    slot = jnp.zeros(features, jnp.int32).at[order].set(sorted_slot)
    return _Tiles(members.reshape(-1, per_batch, width), rows.reshape(-1, per_batch),
                  -(-jnp.sum(tiles_of_map) // per_batch), slot)


def _stable_order(key, largest: int):
    """The stable argsort [F] int32 of `key` [F] (values 0 .. largest).

    One sort of key * F + index (unique, so stability is free) where it fits 32 bits: a single
    operand sorts about four times as fast as the (key, index) pairs of a stable argsort on the CPU.
    """
    features = key.shape[0]
    if (largest + 1) * features > 2 ** 32:
        return jnp.argsort(key, stable=True).astype(jnp.int32)
    index = jnp.arange(features, dtype=jnp.uint32)
    packed = lax.sort(key.astype(jnp.uint32) * jnp.uint32(features) + index)
    return (packed % jnp.uint32(features)).astype(jnp.int32)


def _tile_spectra(obs: Observations, table: PeriodTable, function, active=None,
                  map_balance=None):
    """Map layout: function(members [N, C], signal [N, 2, K, C], balance [N, 2, K]) -> pytree of
    [N, C, ...], for the active features grouped into tiles, a batch of tiles at a time in one
    compiled loop (batches without features are skipped). Returns the pytree as [F, ...] arrays in
    feature order, zero for inactive features.

    signal is sum x e^{jwt} of each feature; balance is sum e^{jwt} of the tile's times: from the
    tile's mask row, one more row of the product, or `map_balance` [G, 2, K] of the tile's map
    where given.
    """
    tiles = _tiles(obs, active)

    def compute(i):
        members, rows = tiles.members[i], tiles.rows[i]
        signal = (_gather(obs.states, members) == 1).astype(jnp.float32)   # [N, C, T]
        times = jnp.take(obs.times, rows, axis=0, mode="clip")             # [N, T]
        if map_balance is None:
            valid = jnp.take(obs.mask, rows, axis=0, mode="clip")[:, None, :]
            sums = _spectral_sums(jnp.concatenate([signal, valid.astype(jnp.float32)], axis=1),
                                  times, table)
            return function(members, sums[..., :-1], sums[..., -1])
        return function(members, _spectral_sums(signal, times, table), map_balance[rows])

    return _batches(compute, tiles.members.shape[0], tiles.used, tiles.slot,
                    obs.states.shape[0], 2)


def _event_spectra(obs: Observations, table: PeriodTable, weights, function, active=None):
    """Event layout: function(members [B], sums [R, 2, K, B]) -> pytree of [B, ...] for the
    active features (None: all) in blocks of B, a block at a time in one compiled loop (blocks
    without active features are skipped). sums[r] = sum_t w_r (cos, sin)(w_k t) with the weights
    weights(members [B], states [B, T], valid [B, T]) -> [R, B, T] (0 where not valid). Returns the
    pytree as [F, ...] arrays in feature order, zero for inactive features."""
    features = obs.states.shape[0]
    block = min(features, _EVENT_FEATURES)
    blocks = -(-features // block)
    rows = jnp.arange(blocks * block, dtype=jnp.int32)
    if active is None:
        members, used, slot = jnp.where(rows < features, rows, features), blocks, None
    else:
        order = _stable_order((~active).astype(jnp.int32), 1)            # active features first
        count = jnp.sum(active, dtype=jnp.int32)
        members = jnp.where(rows < count, jnp.pad(order, (0, len(rows) - features)), features)
        slot = jnp.zeros(features, jnp.int32).at[order].set(jnp.arange(features, dtype=jnp.int32))
        slot = jnp.where(active, slot, len(rows))
        used = -(-count // block)
    members = members.reshape(blocks, block)

    def compute(i):
        rows = members[i]
        valid = _gather(obs.mask, rows)                                    # [B, T]
        w = weights(rows, _gather(obs.states, rows), valid)
        return function(rows, _event_sums(_gather(obs.times, rows).T, jnp.swapaxes(w, 1, 2),
                                          jnp.max(jnp.where(valid, jnp.arange(valid.shape[1]) + 1,
                                                            0)), table))

    return _batches(compute, blocks, used, slot, features, 1)


def _batches(compute, batches: int, used, slot, features: int, lead: int):
    """compute(i) for i < `used` of `batches` in one compiled loop (the others stay zero): a
    pytree whose leaves have `lead` axes of feature slots, returned as [F, ...] leaves in feature
    order (slot [F]: every feature's position among the slots, past the end for none; None: the
    slots are the features in order)."""
    empty = jax.tree_util.tree_map(lambda a: jnp.zeros((batches,) + a.shape, a.dtype),
                                   jax.eval_shape(compute, 0))

    def batch(i, stacked):
        return jax.tree_util.tree_map(lambda whole, part: whole.at[i].set(part), stacked,
                                      compute(i))

    stacked = lax.fori_loop(0, used, batch, empty)

    def in_feature_order(a):
        # explicit shape: [..., 0] leaves at order 0
        a = a.reshape((int(np.prod(a.shape[:lead + 1])),) + a.shape[lead + 1:])
        return a[:features] if slot is None else _gather(a, slot)

    return jax.tree_util.tree_map(in_feature_order, stacked)


def _map_balance(obs: Observations, table: PeriodTable):
    """sum e^{jwt} over the valid visits of every map: [G, 2, K]."""
    maps, steps = obs.mask.shape
    per_batch = max(1, min(maps, _BATCH_ROWS * _TIME_BLOCK // (8 * steps)))
    batches = -(-maps // per_batch)
    padding = batches * per_batch - maps
    valid = jnp.pad(obs.mask, ((0, padding), (0, 0))).astype(jnp.float32)
    times = jnp.pad(obs.times, ((0, padding), (0, 0)))

    def batch(i):
        rows = lax.dynamic_slice_in_dim(valid, i * per_batch, per_batch)[:, None, :]
        return _spectral_sums(rows, lax.dynamic_slice_in_dim(times, i * per_batch, per_batch),
                              table)[..., 0]

    sums = lax.map(batch, jnp.arange(batches))
    return sums.reshape((batches * per_batch,) + sums.shape[2:])[:maps]


def _direct_sums(obs: Observations, table: PeriodTable):
    """Map layout, a few steps: signal sum x e^{jwt} and balance sum e^{jwt} [F, 2, K] from one
    phasor per map, period and step ([G, 2, K, T]), gathered for every feature and weighed
    elementwise (a tile's product would cost its sort and gathers for as little arithmetic)."""
    column = PeriodTable(*(np.asarray(field)[:, None] for field in table))   # [K, 1]
    phasors = jnp.stack(unit_phasor(reduced_angle(obs.times[:, None, :], column)), axis=1)
    map_balance = sum(jnp.where(obs.mask[:, None, None, t], phasors[..., t], 0.0)
                      for t in range(obs.times.shape[1]))
    # Both are formed once per map: fused into the gathers, XLA would evaluate every phasor
    # once per feature.
    phasors, map_balance = lax.optimization_barrier((phasors, map_balance))
    signal = 0.0
    for t in range(obs.times.shape[1]):
        # states are 0 wherever an observation is not valid: x = 0 there.
        positive = (obs.states[:, t] == 1).astype(jnp.float32)[:, None, None]
        signal = signal + positive * jnp.take(phasors[..., t], obs.group, axis=0, mode="clip")
    return signal, jnp.take(map_balance, obs.group, axis=0, mode="clip")


def _spectral_sums(weights, times, table: PeriodTable):
    """sum_t weights[n, r, t] (cos, sin)(w_k times[n, t]) -> [N, 2, K, R], a block of times at a
    time (weights are 0 wherever a time is not valid)."""
    steps = times.shape[-1]
    block = min(steps, _TIME_BLOCK)
    blocks = -(-steps // block)
    padding = blocks * block - steps
    if padding:
        weights = jnp.pad(weights, ((0, 0), (0, 0), (0, padding)))
        times = jnp.pad(times, ((0, 0), (0, padding)))

    column = PeriodTable(*(np.asarray(field)[:, None] for field in table))

    def sums(w, t):
        # Times along the minor axis (a multiple of the vector width), periods along the other.
        cos, sin = unit_phasor(reduced_angle(t[:, None, :], column))   # [N, K, block]
        phasors = jnp.concatenate([cos, sin], axis=1)
        # HIGHEST: float32 products everywhere (GPUs would otherwise round the inputs to TF32).
        return jnp.einsum("njt,nrt->njr", phasors, w, precision=lax.Precision.HIGHEST)

    if blocks == 1:
        total = sums(weights, times)
    else:
        w = jnp.moveaxis(weights.reshape(weights.shape[:2] + (blocks, block)), 2, 0)
        t = jnp.moveaxis(times.reshape(times.shape[0], blocks, block), 1, 0)
        total = lax.fori_loop(0, blocks, lambda b, acc: acc + sums(w[b], t[b]),
                              jnp.zeros((weights.shape[0], 2 * len(table.whole), weights.shape[1]),
                                        jnp.float32))
    return total.reshape((total.shape[0], 2, -1, total.shape[-1]))


def _event_sums(times, weights, steps, table: PeriodTable):
    """sum_t weights[r, t, b] (cos, sin)(w_k times[t, b]) -> [R, 2, K, B] over the first `steps`
    (traced) of the T observations of B features (times [T, B]; weights 0 where not valid).

    One loop step adds a few observations to the 2R sums [K, B], every observation and period
    costing one cos and one sin. With one weight (R = 1), each sum is its own loop carry, whose
    fusion evaluates the one polynomial it needs. With more, a fusion per sum would evaluate the
    phasor R times (XLA's CPU fusions have one output and share no work), so one variadic
    reduction over the step's observations gives every sum: its operands share the phasor at
    each index.
    The next step's observations are sliced into the carry ahead of it: a slice fused into the
    phasor fusions keeps LLVM from vectorising them.
    """
    rows = weights.shape[0]
    sums = 2 * rows
    per_step = _EVENT_STEPS if rows == 1 else _EVENT_SHARED_STEPS
    padding = -times.shape[0] % per_step
    if padding:
        times = jnp.pad(times, ((0, padding), (0, 0)))
        weights = jnp.pad(weights, ((0, 0), (0, padding), (0, 0)))
    column = PeriodTable(*(np.asarray(field)[:, None] for field in table))   # [K, 1]

    def observations(i):
        return (lax.dynamic_slice_in_dim(times, i * per_step, per_step, 0),
                lax.dynamic_slice_in_dim(weights, i * per_step, per_step, 1))

    def add(a, b):
        return tuple(x + y for x, y in zip(a, b))

    def step(i, carry):
        totals, (t, w) = carry
        if rows == 1:
            angles = [reduced_angle(t[j], column) for j in range(per_step)]    # [K, B] each
            parts = tuple(sum(w[0, j] * wave(angle) for j, angle in enumerate(angles))
                          for wave in (cosine, sine))
        else:
            angle = reduced_angle(t[:, None, :], column)                       # [S, K, B]
            waves = (cosine(angle), sine(angle))
            terms = tuple(w[r // 2, :, None, :] * waves[r % 2] for r in range(sums))
            parts = lax.reduce(terms, (np.float32(0),) * sums, add, (0,))
        return add(totals, parts), observations(i + 1)

    zero = jnp.zeros((len(table.whole), times.shape[1]), jnp.float32)
    totals, _ = lax.fori_loop(0, -(-steps // per_step), step,
                              ((zero,) * sums, observations(0)))
    return jnp.stack(totals).reshape((rows, 2) + zero.shape)


# -- host-side checks ----------------------------------------------------------------------------


def _candidate_periods(periods) -> np.ndarray:
    """Explicit periods as float64, longest first (so that ties go to the longer one)."""
    array = _checks.as_numeric("periods", periods)
    if array.ndim != 1 or len(array) == 0:
        raise ValueError(f"periods must be a non-empty 1-D list of seconds, got shape "
                         f"{array.shape}")
    if len(array) > MAX_CANDIDATES:
        raise ValueError(f"periods has {len(array)} entries; at most {MAX_CANDIDATES} are "
                         "supported")
    array = array.astype(np.float64)
    _checks.check_finite("periods", array)
    bad = np.flatnonzero(array <= 0)
    if len(bad):
        raise ValueError(f"periods[{bad[0]}] = {float(array[bad[0]])!r} is not > 0")
    bad = np.flatnonzero((array < PERIOD_RANGE[0]) | (array > PERIOD_RANGE[1]))
    if len(bad):
        raise ValueError(f"periods[{bad[0]}] = {float(array[bad[0]])!r} s is outside the "
                         f"supported range [1, 2**31] s")
    values, counts = np.unique(array, return_counts=True)
    if (counts > 1).any():
        repeated = float(values[counts > 1][0])
        where = np.flatnonzero(array == repeated)
        raise ValueError(f"periods[{where[1]}] = {repeated!r} repeats periods[{where[0]}]")
    return np.sort(array)[::-1].copy()


def _clip(clip):
    if clip is None:
        return None
    try:
        low, high = clip
    except (TypeError, ValueError):
        raise TypeError(f"clip must be a pair (low, high) or None, got {clip!r}") from None
    low, high = _checks.probability("clip[0]", low), _checks.probability("clip[1]", high)
    if not low < high:
        raise ValueError(f"clip must have clip[0] < clip[1], got {clip!r}")
    return (low, high)


def _check_state(state, name: str = "state", alternative: str = "") -> None:
    if not isinstance(state, ModelState):
        raise TypeError(f"{name} must be a ModelState of a FreMEn model{alternative}, got "
                        f"{type(state).__name__}")


def _best_order(errors: np.ndarray) -> np.ndarray:
    """FreMEn's choice: walking up the orders, move to one only if it lowers the error by more
    than 0.001."""
    best = np.zeros(len(errors), np.int64)
    lowest = np.full(len(errors), math.inf)
    for order in range(errors.shape[1]):
        better = errors[:, order] < lowest - 0.001
        best = np.where(better, order, best)
        lowest = np.where(better, errors[:, order], lowest)
    return best


register(ModelSpec(
    "fremen", fremen,
    options=(Option("order", integer, "number of periodic components kept"),
             Option("max_period", integer, "seconds; candidate periods max_period // k"),
             Option("periods", or_none(numbers), "explicit candidate periods in seconds"),
             Option("clip", or_none(numbers), "low,high bounds of the probability")),
    examples={"fremen": {"order": 2}},
    invalid=({"order": -1}, {"periods": [86400.0, 0.0]}, {"periods": [86400.0, -3600.0]},
             {"periods": [3600.0, float("nan")]}, {"periods": [3600.0, 3600.0]},
             {"periods": []}, {"max_period": 3600}, {"order": 85}, {"clip": (0.9, 0.1)},
             {"clip": (-0.1, 0.9)}, {"clip": (0.1, 1.5)}, {"clip": (0.1, float("nan"))},
             {"max_period": 10**11}, {"periods": [86400.0, 1e39]}),
    # The contract's histories have fractional times up to 14 days from their origins, where
    # float32 offsets are 0.06 s apart; through a 2-hour period that moves a prediction by ~2e-5
    # when visits are rebased onto another origin. Integer-second times are exact (test_fremen.py).
    tolerance=5e-5))
