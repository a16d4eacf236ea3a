"""The warped hypertime fit, batched, against a per-feature loop of the same code and plain numpy.

Histories: event layout, F features x 128 observations at random unix-second times over four weeks;
feature f is +1 with probability 0.9 within a daily event of 1-4 hours (random start), 0.05
otherwise. Model: `tj.models.hypertime(periods=2, components=2)` (30 EM iterations).

- `fit`: `tj.fit(model, history)`, what a user calls (host wrapper included).
- `kernel`: `model.kernel.update` compiled, on device arrays.
- `loop`: the same `tj.fit`, one single-feature history at a time (the way a per-feature
  implementation runs), timed on `LOOP_FEATURES` features and scaled linearly to F.
- numpy (every row's ratio): the same algorithm written plainly in numpy (float64), vectorised
  over features: the residual spectra over FreMEn's 84 candidates, the expansion, the EM. The notes
  give the share of features where both choose the same periods and, on those, the largest
  difference of their predictions over a day.

Run: python -m benchmarks hypertime --sizes 1e4 --repeats 3
"""
from __future__ import annotations

import time

import jax
import numpy as np

import tempjax as tj
from tempjax._time import bucket
from tempjax.models.base import device_observations
from tempjax.models.fremen import default_periods

from ._harness import Row, median, time_interleaved, time_numpy

STEPS = 128
PERIODS = 2
COMPONENTS = 2
ITERATIONS = 30
REGULARIZATION = 1e-3
LOOP_FEATURES = 32
EPOCH = 1_700_000_000
DAY = 86400


def make_history(features: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    times = EPOCH + np.sort(rng.integers(0, 28 * DAY, (features, STEPS)), axis=1)
    start = rng.uniform(0, 24, features)[:, None]
    length = rng.uniform(1, 4, features)[:, None]
    hour = np.mod(times, DAY) / 3600.0
    inside = np.mod(hour - start, 24.0) < length
    states = (rng.random((features, STEPS)) < np.where(inside, 0.9, 0.05)).astype(np.int8)
    return tj.History.from_events(times, states), (times, states)


# -- plain numpy --------------------------------------------------------------------------------


def numpy_fit(times, states):
    """(period indices [F, K], mixtures) of every feature, in float64."""
    candidates = default_periods(604800)
    origin = times.min()  # the history's origin, so that both start from the same angles
    offsets = (times - origin).astype(np.float64)
    x = (states == 1).astype(np.float64)
    membership = np.stack([x, 1 - x], axis=1)
    features, steps = x.shape
    estimate = x.mean(axis=1, keepdims=True)
    rows = np.arange(features)
    chosen = []
    for _ in range(PERIODS):
        residual = (x - estimate) / steps
        power = np.empty((features, len(candidates)))
        for k, period in enumerate(candidates):
            angle = 2 * np.pi * np.mod(offsets, period) / period
            power[:, k] = ((residual * np.cos(angle)).sum(1) ** 2
                           + (residual * np.sin(angle)).sum(1) ** 2)
        for index in chosen:
            power[rows, index] = -np.inf
        chosen.append(np.argmax(power, axis=1))
        index = np.stack(chosen, axis=1)
        points = numpy_points(offsets, candidates[index])
        first = 2 * np.pi * np.mod(offsets, candidates[index[:, :1]]) / candidates[index[:, :1]]
        mixtures = numpy_em(points, membership, np.angle(np.exp(1j * first)))
        estimate = numpy_predict(mixtures, points)
    return np.stack(chosen, axis=1), mixtures, origin


def numpy_points(offsets, periods):
    """[F, N, 2K] hypertime points of offsets [F, N] for periods [F, K]."""
    angle = 2 * np.pi * np.mod(offsets[:, :, None], periods[:, None, :]) / periods[:, None, :]
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1).reshape(angle.shape[:2] + (-1,))


def numpy_em(points, membership, angle):
    features, steps, dimensions = points.shape
    eye = np.eye(dimensions)
    counts = membership.sum(axis=2)                                            # [F, S]
    key = np.where(membership > 0, angle[:, None, :], np.inf)
    order = np.argsort(key, axis=2, kind="stable")
    rank = np.floor((np.arange(COMPONENTS) + 0.5)[None, None] * counts[..., None]
                    / COMPONENTS).astype(np.int64)
    rank = np.clip(rank, 0, np.maximum(counts.astype(np.int64) - 1, 0)[..., None])
    chosen = np.take_along_axis(order, rank, axis=2)
    means = np.take_along_axis(points[:, None], chosen[..., None], axis=2)
    weight = membership / np.maximum(counts, 1e-30)[..., None]
    mean = np.einsum("fsn,fnd->fsd", weight, points)
    spread = points[:, None] - mean[:, :, None]
    covariance = np.einsum("fsn,fsnd,fsne->fsde", weight, spread, spread)
    covariance = np.repeat(covariance[:, :, None], COMPONENTS, axis=2)
    log_weights = np.full(means.shape[:-1], -np.log(COMPONENTS))
    for _ in range(ITERATIONS):
        inverse, log_scale = numpy_factors(covariance + REGULARIZATION * eye)
        joint = numpy_log_joint(points, log_weights, means, inverse, log_scale)
        joint -= joint.max(axis=2, keepdims=True)
        responsibility = np.exp(joint)
        responsibility *= membership[:, :, None] / responsibility.sum(axis=2, keepdims=True)
        mass = responsibility.sum(axis=3)
        share = responsibility / np.maximum(mass, 1e-30)[..., None]
        means = np.einsum("fscn,fnd->fscd", share, points)
        spread = points[:, None, None] - means[..., None, :]
        covariance = np.einsum("fscn,fscnd,fscne->fscde", share, spread, spread)
        log_weights = np.log(np.maximum(mass / np.maximum(counts, 1e-30)[..., None], 1e-30))
    inverse, log_scale = numpy_factors(covariance + REGULARIZATION * eye)
    return counts, log_weights, means, inverse, log_scale


def numpy_factors(covariance):
    dimensions = covariance.shape[-1]
    sign, log_det = np.linalg.slogdet(covariance)
    return np.linalg.inv(covariance), -0.5 * log_det - 0.5 * dimensions * np.log(2 * np.pi)


def numpy_log_joint(points, log_weights, means, inverse, log_scale):
    diff = points[:, None, None] - means[..., None, :]                         # [F, S, C, N, D]
    distance = np.einsum("fscnd,fscde,fscne->fscn", diff, inverse, diff)
    return (log_weights + log_scale)[..., None] - 0.5 * distance


def numpy_predict(mixtures, points):
    counts, log_weights, means, inverse, log_scale = mixtures
    joint = numpy_log_joint(points, log_weights, means, inverse, log_scale)
    top = joint.max(axis=2, keepdims=True)
    density = (top + np.log(np.exp(joint - top).sum(axis=2, keepdims=True)))[:, :, 0]
    logit = (np.log(np.maximum(counts[:, :1], 1e-30)) + density[:, 0]
             - np.log(np.maximum(counts[:, 1:], 1e-30)) - density[:, 1])
    p = 0.5 * (1 + np.tanh(0.5 * logit))  # the logistic function, without overflow
    p = np.where(counts[:, 1:] > 0, p, 1.0)
    return np.where(counts[:, :1] > 0, p, 0.0)


def agreement(model, state, numpy_result, times):
    """(share of features with the same periods, largest |difference| of the predictions over a
    day on those)."""
    index, mixtures, origin = numpy_result
    features = len(times)
    same = np.all(np.sort(np.asarray(state.stats.index)[:features], 1) == np.sort(index, 1), 1)
    query = times.max() + np.arange(0, DAY, 1800)
    ours = np.asarray(model.predict(state, query))
    candidates = default_periods(604800)
    offsets = np.broadcast_to((query - origin).astype(np.float64), (features, len(query)))
    theirs = numpy_predict(mixtures, numpy_points(offsets, candidates[index]))
    return float(same.mean()), float(np.abs(ours - theirs)[same].max(initial=0.0))


def run(sizes, repeats) -> list[Row]:
    rows = []
    model = tj.models.hypertime(periods=PERIODS, components=COMPONENTS, iterations=ITERATIONS,
                                regularization=REGULARIZATION)
    for features in sizes:
        history, (times, states) = make_history(features)
        kernel = jax.jit(model.kernel.update)
        stats = model.init(features).stats
        obs = device_observations(history, bucket(features), history.origin)
        calls = {"fit": lambda: tj.fit(model, history).stats,
                 "kernel": lambda: kernel(stats, obs)}
        first = {name: time_interleaved({name: call}, 1)[name][0] for name, call in calls.items()}
        seconds = time_interleaved(calls, repeats)
        subset = min(features, LOOP_FEATURES)
        singles = [tj.History.from_events(times[f:f + 1], states[f:f + 1]) for f in range(subset)]
        start = time.perf_counter()
        tj.fit(model, singles[0])
        loop_compile = time.perf_counter() - start
        start = time.perf_counter()
        for single in singles:
            jax.block_until_ready(tj.fit(model, single).stats)
        loop_s = (time.perf_counter() - start) * features / subset
        numpy_seconds = time_numpy(numpy_fit, times, states, repeats=max(1, min(repeats, 2)))
        same, difference = agreement(model, tj.fit(model, history), numpy_fit(times, states),
                                     times)
        notes = {"steps": STEPS, "periods": PERIODS, "components": COMPONENTS,
                 "iterations": ITERATIONS, "padded_features": bucket(features),
                 "loop_features": subset, "loop": "tj.fit per single-feature history",
                 "same_periods_as_numpy": same, "max_prediction_difference": difference,
                 "device": str(jax.devices()[0]), "repeats": repeats}
        numpy_s = median(numpy_seconds)
        for case in ("fit", "kernel"):
            rows.append(Row("hypertime", case, features, STEPS, first[case],
                            median(seconds[case]), numpy_s, seconds[case], numpy_seconds,
                            dict(notes)))
        rows.append(Row("hypertime", "loop", features, STEPS, loop_compile, loop_s, numpy_s,
                        [loop_s], numpy_seconds,
                        {**notes, "batched_fit_vs_loop": loop_s / median(seconds["fit"])}))
        del history, times, states, obs, stats, calls, singles
    return rows
