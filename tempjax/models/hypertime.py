"""Warped hypertime (Krajnik et al., "Warped Hypertime Representations for Long-Term Autonomy of
Mobile Robots", RA-L 2019): time projected onto circles of its strongest periods, the state
modelled by Gaussian mixtures in that space.

Hypertime. A time t becomes the point y(t) = (cos 2 pi t / T_k, sin 2 pi t / T_k), k = 1 .. K, of a
2K-dimensional torus. The periods are given, or chosen as the authors' expansion does: T_1 is the
strongest period of FreMEn's spectrum of the states (largest |c| among the candidates
max_period // k, ties to the longer period; powers that float32 rounding cannot tell apart are
ties, so that the choice does not depend on the batch's layout), and each further T_k the
strongest period of the spectrum of the residual x - P(t) of the model with the periods before it
(a period already taken excluded). The authors stop expanding when the error grows; here K is
fixed, so that every fit is one fixed sequence of array operations (batched over features,
jit-able). The phases come from the project's exact reduction (tempjax._phase): t is reduced
modulo T_k before any float32 trigonometry, so epoch clocks lose nothing.

Mixtures. As the authors' CHyperTime (chronorobotics' hypertime-RAL, fremen_basic): one
C-component Gaussian mixture (full covariances) is fitted by EM to the hypertime points of the
observations with state +1, one to the others, and

    P(state = +1 | t) = n+ p+(y(t)) / (n+ p+(y(t)) + n- p-(y(t))),

n+/- the numbers of positive and negative observations (0.5 without any observation; 1 or 0 where
one class has none). This class-conditional formulation, rather than one mixture over the joint
space with the state as an extra dimension, is the authors' for binary states.

EM, per class: a fixed number `iterations` of steps (static). Start: the C means are the class's
observations at the ranks (j + 1/2) n / C in the order of their angle on the strongest circle, the
covariances the class's covariance, equal weights. Every covariance gets `regularization` added to
its diagonal: points lie on circles, so a component of equal phases would otherwise collapse, and
the class densities' ratio would be overconfident between the observed phases.

`shared=True` takes the periods per local map: each group of features observed at exactly the same
times (in the map layout, the features of one map) chooses its periods on the power summed over
the group, while every feature keeps its own mixtures.

State. EM has no finite sufficient statistics: as the periodic model, the state holds each
feature's valid observations sorted by time in a buffer (grown by the public `update`), and the fit
is a deterministic function of the buffer, recomputed at every update. Any split of a history into
updates gives the batch result.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks
from .._phase import period_table, reduced_angle, take, unit_phasor
from ..history import History, Observations
from .base import Kernel, ModelState, TemporalModel, make_model
from .fremen import _spectral_sums, default_periods, fremen
from .periodic import INITIAL_CAPACITY, _groups_of_identical_times, _merge, _with_capacity
from .registry import ModelSpec, Option, flag, integer, number, numbers, register

__all__ = ["hypertime"]

_POWER_BLOCK = 64  # features per block of the residual spectra
_TINY = 1e-30  # floor of weights and counts inside logarithms and divisions
# Amplitudes of residual spectra closer than this are ties: 32 float32 steps of 1, the scale of
# the states (phasor and summation rounding over a buffer, the estimate's own rounding).
_AMPLITUDE_ROUNDING = 32 * float(np.finfo(np.float32).eps)
_HALF_LOG_TAU = 0.5 * math.log(2 * math.pi)
_EXACT = jax.lax.Precision.HIGHEST  # float32 products (GPUs would round inputs to TF32)
# The covariances of points on unit circles are O(1), summed in float32: a regularization
# below a few of their rounding steps leaves them singular or indefinite, and the Cholesky factors
# NaN (1e-10 did on four observations). Above float32's largest number it is inf.
REGULARIZATION_RANGE = (8 * float(np.finfo(np.float32).eps), float(np.finfo(np.float32).max))


class HypertimeStats(NamedTuple):
    """Buffer and fit per feature; times are float32 offsets from the state's reference. Class
    axis: 0 = state +1, 1 = the others; D = 2K hypertime dimensions.

    times: [F, N] valid observation times, ascending, then zeros. hits: [F, N] bool, state == +1.
    count: [F] int32 valid entries. index: [F, K] int32 periods (into the model's candidates).
    class_count: [F, 2] float32 n+, n-. log_weights: [F, 2, C]. means: [F, 2, C, D].
    whitening: [F, 2, C, D, D] the inverse of each covariance's Cholesky factor.
    log_scale: [F, 2, C] -log det(factor) - D/2 log 2 pi.
    """

    times: jax.Array
    hits: jax.Array
    count: jax.Array
    index: jax.Array
    class_count: jax.Array
    log_weights: jax.Array
    means: jax.Array
    whitening: jax.Array
    log_scale: jax.Array


class _Settings(NamedTuple):
    periods: tuple          # candidate periods, seconds (longest first)
    selected: int           # K, how many of them a feature uses
    select: bool            # True: the K strongest in FreMEn's spectrum; False: all candidates
    components: int
    iterations: int
    shared: bool
    regularization: float


# Components per class: each one is a [F, S, N, D] slice of the EM's and predict's temporaries,
# so their memory grows with them; EM steps: an int32 loop of iterations + 1 steps.
MAX_COMPONENTS = 64
_MAX_ITERATIONS = 2**31 - 2


def hypertime(periods=2, components: int = 2, iterations: int = 30, shared: bool = False,
              max_period: int = 604800, regularization: float = 0.1) -> TemporalModel:
    """Warped hypertime model; predict gives P(state == +1 at t) [F].

    periods: K >= 1, the number of the strongest FreMEn periods used (candidates max_period // k),
    or a sequence of periods in seconds, all used. components: C in [1, MAX_COMPONENTS] Gaussians
    per class and feature. iterations: EM steps (static). shared: the periods chosen per group of
    features observed at the same times (a local map). regularization: variance added to every
    covariance's diagonal (hypertime coordinates are in [-1, 1]): the smoothing bandwidth, 0.1
    about 1.2 h on a daily circle; smaller values follow shorter events and overfit more.
    The state holds every observation (see the module's notes); its memory grows with the history.
    """
    if isinstance(periods, (bool, np.bool_)):
        raise TypeError(f"periods must be a count or a sequence of seconds, got {periods!r}")
    if isinstance(periods, (int, np.integer)):
        selected = _checks.count("periods", periods)
        if selected < 1:
            raise ValueError(f"periods must be >= 1, got {selected}")
        # FreMEn validates max_period and that there are that many candidate periods.
        max_period = fremen(order=selected, max_period=max_period).params["max_period"]
        candidates, select = tuple(default_periods(max_period).tolist()), True
    else:
        candidates = fremen(order=0, periods=periods).params["periods"]
        selected, select = len(candidates), False
        max_period = _checks.count("max_period", max_period)
    components = _checks.count("components", components)
    if not 1 <= components <= MAX_COMPONENTS:
        raise ValueError(f"components = {components} is outside the supported range "
                         f"[1, {MAX_COMPONENTS}]")
    iterations = _checks.count("iterations", iterations)
    if not 1 <= iterations <= _MAX_ITERATIONS:
        raise ValueError(f"iterations = {iterations} is outside the supported range "
                         f"[1, {_MAX_ITERATIONS}]")
    if not isinstance(shared, (bool, np.bool_)):
        raise TypeError(f"shared must be True or False, got {shared!r}")
    regularization = _checks.within("regularization", regularization, *REGULARIZATION_RANGE)
    settings = _Settings(tuple(float(p) for p in candidates), selected, select, components,
                         iterations, bool(shared), regularization)
    params = {"periods": periods if select else settings.periods, "components": components,
              "iterations": iterations, "shared": bool(shared), "max_period": max_period,
              "regularization": regularization}
    model = make_model("hypertime", params, _kernel(settings))

    def grow_and_update(state: ModelState, history: History) -> ModelState:
        return model.update(_with_capacity(state, history), history)

    # Fitting grows the initial buffer too: update(init(F), history), with no fused fit.
    return model._replace(update=grow_and_update, fit=None)


@functools.lru_cache(maxsize=None)
def _kernel(settings: _Settings) -> Kernel:
    """The kernel of one configuration: models built alike share their compiled functions."""
    table = period_table(np.asarray(settings.periods))
    dimensions = 2 * settings.selected
    shape = (2, settings.components)

    def init(num_features: int) -> HypertimeStats:
        identity = jnp.broadcast_to(jnp.eye(dimensions, dtype=jnp.float32),
                                    (num_features,) + shape + (dimensions, dimensions))
        zeros = jnp.zeros((num_features,) + shape, jnp.float32)
        return HypertimeStats(
            jnp.zeros((num_features, INITIAL_CAPACITY), jnp.float32),
            jnp.zeros((num_features, INITIAL_CAPACITY), bool), jnp.zeros(num_features, jnp.int32),
            jnp.broadcast_to(jnp.arange(settings.selected, dtype=jnp.int32),
                             (num_features, settings.selected)),
            jnp.zeros((num_features, 2), jnp.float32), zeros,
            jnp.zeros((num_features,) + shape + (dimensions,), jnp.float32), identity, zeros)

    def update(stats: HypertimeStats, obs: Observations) -> HypertimeStats:
        times, hits, count = _merge(stats, obs)
        valid = jnp.arange(times.shape[1])[None, :] < count[:, None]
        membership = jnp.stack([valid & hits, valid & ~hits], axis=1).astype(jnp.float32)

        def fitted_at(index, start):
            points = _hypertime(times[:, :, None], table, index[:, None, :])
            fitted = _em(points, membership, start, settings.iterations, settings.regularization)
            return HypertimeStats(times, hits, count, index, *fitted)

        def start_at(first):
            """The EM's start (see _start) by the angle on the periods `first` [F]: the first
            period stays at every step of the expansion, and so does the start (one sort)."""
            angle = reduced_angle(times, take(table, first[:, None]))
            return _start(membership, angle, settings.components)

        if not settings.select:
            index = jnp.broadcast_to(jnp.arange(settings.selected, dtype=jnp.int32),
                                     (times.shape[0], settings.selected))
            return fitted_at(index, start_at(index[:, 0]))
        # The authors' expansion: each period is the strongest of the spectrum of what the
        # hypertime model with the periods before it gets wrong (the first: FreMEn's spectrum).
        x = hits.astype(jnp.float32)
        n = jnp.maximum(count, 1).astype(jnp.float32)[:, None]
        estimate = jnp.sum(x, axis=1, keepdims=True) / n
        groups = _groups_of_identical_times(times, count) if settings.shared else None
        chosen = []
        for _ in range(settings.selected):
            power = _power(jnp.where(valid, x - estimate, 0.0) / n, times, table)
            rounding = _rounding(power)
            if groups is not None:
                power = jax.ops.segment_sum(power, groups, num_segments=len(count))[groups]
                rounding = jax.ops.segment_sum(rounding, groups, num_segments=len(count))[groups]
            candidate = jnp.arange(len(settings.periods))[None, :]
            for index in chosen:
                power = jnp.where(candidate == index[:, None], -jnp.inf, power)
            # Powers that float32 rounding cannot tell apart are ties (a flat spectrum: a residual
            # of one observation, or one of rounding noise only), which would otherwise go to
            # whichever candidate the buffer's size and the batch's blocking favour: the longer
            # period among them (the first), as FreMEn.
            tie = power >= jnp.max(power, axis=1, keepdims=True) - rounding
            chosen.append(jnp.argmax(tie, axis=1).astype(jnp.int32))
            start = start_at(chosen[0]) if len(chosen) == 1 else start
            fitted = fitted_at(jnp.stack(chosen, axis=1), start)
            estimate = predict(fitted, times, own_times=True)
        return fitted

    def predict(stats: HypertimeStats, offsets: jax.Array, own_times: bool = False):
        """[F, Q] at offsets [Q], or at each feature's own offsets [F, Q] with own_times (the
        classes and components at once: a [F, 2, C, Q, D] temporary)."""
        offsets = offsets if own_times else offsets[None, :]
        points = _hypertime(offsets[..., None], table, stats.index[:, None, :])  # [F, Q, D]
        joint = _log_joint(points, stats.log_weights, stats.means, stats.whitening,
                           stats.log_scale)                                  # [F, S, C, Q]
        density = jax.nn.logsumexp(joint, axis=2)                            # [F, S, Q]
        positives, negatives = stats.class_count[:, 0:1], stats.class_count[:, 1:2]
        logit = (jnp.log(jnp.maximum(positives, _TINY)) + density[:, 0]
                 - jnp.log(jnp.maximum(negatives, _TINY)) - density[:, 1])
        probability = jax.nn.sigmoid(logit)
        probability = jnp.where(negatives > 0, probability, 1.0)
        probability = jnp.where(positives > 0, probability, 0.0)
        return jnp.where(positives + negatives > 0, probability, 0.5)

    return Kernel(init, update, predict)


def _power(residual, times, table):
    """|c_k|^2 [F, candidates] of residual [F, N] (already divided by n) at times [F, N]: FreMEn's
    spectral sums, a block of features at a time (the phasors of a block stay small)."""
    features, steps = residual.shape
    block = min(features, _POWER_BLOCK)
    blocks = -(-features // block)
    padding = blocks * block - features
    residual = jnp.pad(residual, ((0, padding), (0, 0))).reshape(blocks, block, steps)
    times = jnp.pad(times, ((0, padding), (0, 0))).reshape(blocks, block, steps)

    def one(arrays):
        sums = _spectral_sums(arrays[0][:, None, :], arrays[1], table)[..., 0]  # [B, 2, K]
        return jnp.sum(sums ** 2, axis=1)

    return jax.lax.map(one, (residual, times)).reshape(blocks * block, -1)[:features]


def _rounding(power):
    """[F, 1] bound of the float32 rounding error of a feature's powers [F, candidates].

    The residual is at most 1 per observation and is itself known to about one float32 step of 1
    (the estimate's rounding), so each |c_k| is uncertain by about _AMPLITUDE_ROUNDING and each
    power |c_k|^2 by 2 |c_k| delta + delta^2 (delta that bound, |c_k| the feature's strongest).
    """
    amplitude = jnp.sqrt(jnp.max(power, axis=1, keepdims=True))
    return 2 * _AMPLITUDE_ROUNDING * amplitude + _AMPLITUDE_ROUNDING ** 2


def _hypertime(offsets, table, index):
    """Hypertime points [..., 2K] (cos, sin of every period in turn) of offsets broadcast against
    the periods `index` [..., K]."""
    cos, sin = unit_phasor(reduced_angle(offsets, take(table, index)))
    return jnp.stack([cos, sin], axis=-1).reshape(cos.shape[:-1] + (2 * cos.shape[-1],))


def fit_mixtures(points, membership, angle, components: int, iterations: int,
                 regularization: float):
    """EM of a C-component Gaussian mixture per feature and class.

    points: [F, N, D] hypertime points. membership: [F, S, N] 1 where observation n belongs to
    class s (0 for padding). angle: [F, N] the ordering key of the start (angle on the strongest
    circle). Returns class_count [F, S], log_weights [F, S, C], means [F, S, C, D], whitening
    [F, S, C, D, D] and log_scale [F, S, C] (see HypertimeStats).
    """
    return _em(points, membership, _start(membership, angle, components), iterations,
               regularization)


def _start(membership, angle, components: int):
    """[F, S, C] the observations whose points start the means: the class's observations at
    ranks (j + 1/2) n / C by angle."""
    counts = jnp.sum(membership, axis=2)
    key = jnp.where(membership > 0, angle[:, None, :], jnp.inf)             # [F, S, N]
    order = jnp.argsort(key, axis=2, stable=True)
    rank = jnp.floor((jnp.arange(components) + 0.5)[None, None, :] * counts[..., None]
                     / components).astype(jnp.int32)
    rank = jnp.clip(rank, 0, jnp.maximum(counts.astype(jnp.int32) - 1, 0)[..., None])
    return jnp.take_along_axis(order, rank, axis=2)


def _em(points, membership, start, iterations: int, regularization: float):
    """fit_mixtures from the start's observations `start` [F, S, C]. A loop step factorises the
    covariances and then, in all but the last of iterations + 1 steps, improves them: one copy of
    the factorisation in the program."""
    dimensions = points.shape[-1]
    counts = jnp.sum(membership, axis=2)                                    # [F, S]
    means = points[jnp.arange(points.shape[0])[:, None, None], start]       # [F, S, C, D]
    weight = membership / jnp.maximum(counts, _TINY)[..., None]
    mean = jnp.einsum("fsn,fnd->fsd", weight, points, precision=_EXACT)
    spread = points[:, None] - mean[:, :, None]                             # [F, S, N, D]
    covariance = jnp.einsum("fsn,fsnd,fsne->fsde", weight, spread, spread, precision=_EXACT)
    covariance = jnp.broadcast_to(covariance[:, :, None], means.shape + (dimensions,))
    log_weights = jnp.full(means.shape[:-1], -math.log(start.shape[2]), jnp.float32)

    def improve(log_weights, means, whitening, log_scale):
        joint = _log_joint(points, log_weights, means, whitening, log_scale)    # [F, S, C, N]
        responsibility = jax.nn.softmax(joint, axis=2) * membership[:, :, None]
        mass = jnp.sum(responsibility, axis=3)                                   # [F, S, C]
        share = responsibility / jnp.maximum(mass, _TINY)[..., None]
        means = jnp.einsum("fscn,fnd->fscd", share, points, precision=_EXACT)
        spread = points[:, None, None] - means[..., None, :]                    # [F, S, C, N, D]
        covariance = jnp.einsum("fscn,fscnd,fscne->fscde", share, spread, spread,
                                precision=_EXACT)
        log_weights = jnp.log(jnp.maximum(mass / jnp.maximum(counts, _TINY)[..., None], _TINY))
        return log_weights, means, covariance

    def step(i, parameters):
        log_weights, means, covariance = parameters[:3]
        whitening, log_scale = _factors(covariance, regularization)
        improved = jax.lax.cond(i < iterations, improve, lambda w, m, *_: (w, m, covariance),
                                log_weights, means, whitening, log_scale)
        return improved + (whitening, log_scale)

    shape = means.shape[:-1]
    factors = (jnp.zeros(shape + (dimensions, dimensions), jnp.float32),
               jnp.zeros(shape, jnp.float32))
    log_weights, means, _, whitening, log_scale = jax.lax.fori_loop(
        0, iterations + 1, step, (log_weights, means, covariance) + factors)
    return counts, log_weights, means, whitening, log_scale


def _factors(covariance, regularization: float):
    """(whitening, log_scale) of regularised covariances [..., D, D].

    The Cholesky factor L and its inverse are unrolled over the (static, small) dimensions, so
    every step is elementwise across the batch of matrices: XLA's batched factorisation and
    triangular solve of 4 x 4 matrices are about six times slower on the CPU. Reciprocal square
    roots and products rather than divisions: XLA compiles them in about half the time.
    """
    dimensions = covariance.shape[-1]
    factor = [[None] * dimensions for _ in range(dimensions)]
    reciprocal = [None] * dimensions                                        # 1 / L_ii
    for i in range(dimensions):
        for j in range(i + 1):
            value = covariance[..., i, j] + (regularization if i == j else 0.0)
            for k in range(j):
                value = value - factor[i][k] * factor[j][k]
            if i == j:
                reciprocal[i] = jax.lax.rsqrt(value)
                factor[i][i] = value * reciprocal[i]
            else:
                factor[i][j] = value * reciprocal[j]
    inverse = [[None] * dimensions for _ in range(dimensions)]
    zero = jnp.zeros_like(reciprocal[0])
    for i in range(dimensions):
        inverse[i][i] = reciprocal[i]
        for j in range(i):
            value = factor[i][j] * inverse[j][j]
            for k in range(j + 1, i):
                value = value + factor[i][k] * inverse[k][j]
            inverse[i][j] = -value * reciprocal[i]
    whitening = jnp.stack([jnp.stack([inverse[i][j] if j <= i else zero
                                      for j in range(dimensions)], axis=-1)
                           for i in range(dimensions)], axis=-2)
    log_scale = sum(jnp.log(reciprocal[i]) for i in range(dimensions))     # -log det L
    return whitening, log_scale - dimensions * _HALF_LOG_TAU


def _log_joint(points, log_weights, means, whitening, log_scale):
    """log w_c + log N(y_n; mu_c, Sigma_c): [F, S, C, N] for points [F, N, D]."""
    projected = jnp.einsum("fscde,fne->fscnd", whitening, points, precision=_EXACT)
    centre = jnp.einsum("fscde,fsce->fscd", whitening, means, precision=_EXACT)
    distance = jnp.sum((projected - centre[..., None, :]) ** 2, axis=-1)
    return (log_weights + log_scale)[..., None] - 0.5 * distance


def _periods_option(text: str):
    """A count of periods, or comma-separated periods in seconds (one period: a trailing comma)."""
    if "," in text:
        return tuple(value for value in numbers(text.rstrip().rstrip(",")))
    return integer(text)


register(ModelSpec(
    "hypertime", hypertime,
    options=(Option("periods", _periods_option,
                     "number of strongest FreMEn periods, or comma-separated periods (s)"),
             Option("components", integer, "Gaussians per class and feature"),
             Option("iterations", integer, "EM iterations"),
             Option("shared", flag, "true: the periods chosen per local map"),
             Option("max_period", integer, "seconds; candidate periods max_period // k"),
             Option("regularization", number, "added to every covariance's diagonal")),
    examples={"hypertime": {"periods": 2, "components": 2},
              "hypertime_shared": {"periods": 1, "components": 1, "shared": True}},
    invalid=({"components": 0}, {"components": -1}, {"periods": 0}, {"periods": -2},
             {"periods": [86400.0, 0.0]}, {"periods": [-3600.0]}, {"periods": []},
             {"iterations": 0}, {"regularization": 0.0}, {"regularization": 1e-10},
             {"regularization": 1e39}, {"periods": 85}),
    # As FreMEn's (fremen.py): float32 offsets of fractional times move the hypertime points of
    # short periods by ~5e-5 when visits are rebased onto another origin.
    tolerance=5e-4))
