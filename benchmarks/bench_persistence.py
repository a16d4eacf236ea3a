"""The persistence filter against a numpy implementation of the same log-space recursion.

Histories: event layout, F features x 128 observations each at random unix-second times over four
weeks, states -1/0/+1 at random (detected = +1), one parameter set for all features (lambda_l =
1e-7, lambda_u = 1e-4 1/s, P_M = 0.2, P_F = 0.05), each feature starting at its first observation.

- `fit+predict`: `tj.fit(model, history)` then `model.predict(state, t)` (one time), what a user
  calls: validation (including the time-order check), padding and transfers included.
- `kernel`: `model.kernel.update` + `model.kernel.predict` compiled together on device arrays.
  On a CPU the update is the C++ kernel (tempjax/_native/persistence.h) where it is built, the
  pure-JAX lax.scan with TEMPJAX_NATIVE=0 (run both to compare them).
- numpy: the same (log-ratio) recursion, vectorised over the features with a loop over the 128
  steps, in float64, with the same log E1 (series for x <= 1, the Abramowitz-Stegun rational form
  above; float64 keeps enough digits in the difference of log S values that it needs no Simpson
  rule for short intervals); timed on at most `NUMPY_FEATURES` features and scaled linearly.
  (It is the faster of the two float64 versions: scipy.special.exp1 takes twice its log E1.)
- reference (not timed): the recursion in float64 with scipy.special.exp1, on at most
  `REFERENCE_FEATURES` features; the largest absolute difference of the posteriors (fit+predict's,
  float32) from it is printed on stderr and kept as the rows' `error` note.

The candidates of a size run interleaved (one call each per round); figures are medians. The
posteriors are checked against numpy's (1e-4).

Run: python -m benchmarks persistence --sizes 1e4,1e5 --repeats 5
"""
from __future__ import annotations

import math
import sys

import jax
import numpy as np

import tempjax as tj
from tempjax._time import bucket

from ._harness import Row, bare_kernel, median, time_interleaved

STEPS = 128
NUMPY_FEATURES = 100_000
REFERENCE_FEATURES = 20_000
EPOCH = 1_700_000_000
PARAMETERS = {"lambda_l": 1e-7, "lambda_u": 1e-4, "P_M": 0.2, "P_F": 0.05}
_EIN = [(-1) ** (k + 1) / (k * math.factorial(k)) for k in range(1, 15)]
_NUMERATOR = (1.0, 8.5733287401, 18.0590169730, 8.6347608925, 0.2677737343)
_DENOMINATOR = (1.0, 9.5733223454, 25.6329561486, 21.0996530827, 3.9584969228)


def make_history(features: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    times = EPOCH + np.sort(rng.integers(0, 28 * 86400, (features, STEPS)), axis=1)
    states = rng.integers(-1, 2, (features, STEPS), dtype=np.int8)
    return tj.History.from_events(times, states), (times, states)


def numpy_log_e1(x):
    with np.errstate(divide="ignore", invalid="ignore"):
        small = np.minimum(x, 1.0)
        ein = small * np.polyval(_EIN[::-1], small)
        series = np.log(-0.5772156649015329 - np.log(small) + ein)
        u = 1.0 / np.maximum(x, 1.0)
        rational = np.polyval(_NUMERATOR[::-1], u) / np.polyval(_DENOMINATOR[::-1], u)
        asymptotic = -x - np.log(np.maximum(x, 1.0)) + np.log(rational)
    return np.where(x <= 1.0, series, asymptotic)


def numpy_log1mexp(x):
    x = np.minimum(x, 0.0)
    with np.errstate(divide="ignore"):
        return np.where(x > -math.log(2.0), np.log(-np.expm1(x)), np.log1p(-np.exp(x)))


def numpy_log_survival(elapsed, lambda_l, lambda_u):
    positive = elapsed > 0
    elapsed = np.where(positive, elapsed, 1.0)
    low, high = numpy_log_e1(lambda_l * elapsed), numpy_log_e1(lambda_u * elapsed)
    value = low + numpy_log1mexp(high - low) - math.log(math.log(lambda_u / lambda_l))
    return np.where(positive, np.minimum(value, 0.0), 0.0)


def numpy_filter(times, states, query):
    """Posterior at `query` of every feature: the same log-ratio recursion, in float64."""
    lambda_l, lambda_u = PARAMETERS["lambda_l"], PARAMETERS["lambda_u"]
    p_m, p_f = PARAMETERS["P_M"], PARAMETERS["P_F"]
    hit_ratio, miss_ratio = math.log(p_f) - math.log1p(-p_m), math.log1p(-p_f) - math.log(p_m)
    start = times[:, 0].astype(np.float64)
    log_s = np.zeros(len(times))
    log_ratio = np.full(len(times), -np.inf)
    for step in range(times.shape[1]):
        log_now = numpy_log_survival(times[:, step] - start, lambda_l, lambda_u)
        vanished = log_s + numpy_log1mexp(log_now - log_s)
        log_ratio = (np.where(states[:, step] == 1, hit_ratio, miss_ratio)
                     + np.logaddexp(log_ratio, vanished))
        log_s = log_now
    log_query = numpy_log_survival(query - start, lambda_l, lambda_u)
    return np.exp(log_query - np.logaddexp(log_ratio, log_s))


def reference_filter(times, states, query):
    """Posterior at `query` of every feature in float64 with scipy's E1: S itself (not its
    logarithm) is representable here (lambda_l t <= 0.25), so the vanishing probabilities are
    plain differences."""
    from scipy.special import exp1

    lambda_l, lambda_u = PARAMETERS["lambda_l"], PARAMETERS["lambda_u"]
    p_m, p_f = PARAMETERS["P_M"], PARAMETERS["P_F"]
    norm = math.log(lambda_u / lambda_l)

    def survival(elapsed):
        elapsed = np.maximum(elapsed, 0.0)
        safe = np.where(elapsed > 0, elapsed, 1.0)
        return np.where(elapsed > 0, (exp1(lambda_l * safe) - exp1(lambda_u * safe)) / norm, 1.0)

    start = times[:, 0].astype(np.float64)
    previous = np.ones(len(times))
    log_ratio = np.full(len(times), -np.inf)
    hit_ratio, miss_ratio = math.log(p_f) - math.log1p(-p_m), math.log1p(-p_f) - math.log(p_m)
    for step in range(times.shape[1]):
        now = survival(times[:, step] - start)
        with np.errstate(divide="ignore"):
            vanished = np.log(previous - now)
        log_ratio = (np.where(states[:, step] == 1, hit_ratio, miss_ratio)
                     + np.logaddexp(log_ratio, vanished))
        previous = now
    return np.exp(np.log(survival(query - start)) - np.logaddexp(log_ratio, np.log(previous)))


def run(sizes, repeats) -> list[Row]:
    rows = []
    model = tj.models.persistence(**PARAMETERS)
    for features in sizes:
        history, (times, states) = make_history(features)
        query = float(times.max() + 3600)
        subset = min(features, NUMPY_FEATURES)
        scale = features / subset
        calls = {"fit+predict": lambda: model.predict(tj.fit(model, history), query)}
        kernel_call, kernel_args = bare_kernel(model, history, query)
        calls["kernel"] = lambda: kernel_call(*kernel_args)
        calls["numpy"] = lambda: numpy_filter(times[:subset], states[:subset], query)
        first = {name: time_interleaved({name: calls[name]}, 1)[name][0]
                 for name in ("fit+predict", "kernel")}
        posterior = np.asarray(calls["fit+predict"]())
        np.testing.assert_allclose(posterior[:subset], calls["numpy"](),
                                   atol=1e-4, err_msg=f"persistence at {features} features")
        checked = min(features, REFERENCE_FEATURES)
        error = float(np.abs(posterior[:checked]
                             - reference_filter(times[:checked], states[:checked], query)).max())
        print(f"persistence: {features:.0e} features: largest |float32 - float64 reference| = "
              f"{error:.2e} (first {checked} features)", file=sys.stderr, flush=True)
        seconds = time_interleaved(calls, repeats)
        numpy_runs = [s * scale for s in seconds["numpy"]]
        notes = {"steps": STEPS, "padded_features": bucket(features),
                 "numpy_features": subset, "device": str(jax.devices()[0]), "repeats": repeats,
                 "error": error, "reference_features": checked}
        for case in ("fit+predict", "kernel"):
            rows.append(Row("persistence", case, features, STEPS, first[case],
                            median(seconds[case]), median(numpy_runs), seconds[case], numpy_runs,
                            dict(notes)))
        del history, times, states, calls, kernel_args
    return rows


