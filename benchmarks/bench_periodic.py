"""The periodic model's fit against a per-feature loop (numpy start + scipy L-BFGS per feature).

Histories: event layout, F features x 128 observations at random unix-second times over four weeks;
feature f has logit p(t) = -0.5 + 2 cos(2 pi t / P_f + phase_f), P_f drawn from 12 h, 24 h, 26.3 h
and 168 h, states +1 / 0 drawn from p. Model: `tj.models.periodic(order=2)` (its defaults: at most
150 Adam steps with the early stop, 8 Newton steps).

- `fit`: `tj.fit(model, history)`, what a user calls (host wrapper included).
- `kernel`: `model.kernel.update` compiled, on device arrays.
- loop: what one would write without the batched kernel, for one feature at a time: the same start
  (FreMEn's spectrum over its 84 candidates in numpy, the strongest 2, each refined on the same
  17-point grid) and the same objective (Bernoulli negative log-likelihood + l2 |coefficients|^2)
  minimised over frequencies and coefficients by scipy.optimize.minimize (L-BFGS-B, analytic
  gradient), then the model's rule (frequencies within the data's resolution of their FreMEn
  candidate put back on it) and L-BFGS-B on the coefficients again. Timed on `LOOP_FEATURES`
  features and scaled linearly to F (each feature costs the same on average); the mean objective
  reached by both, per feature, is in the notes.

Run: python -m benchmarks periodic --sizes 1e4,1e5 --repeats 3
"""
from __future__ import annotations

import time

import jax
import numpy as np

import tempjax as tj
from tempjax._optional import require
from tempjax._time import bucket
from tempjax.models.base import device_observations
from tempjax.models.fremen import default_periods

from ._harness import Row, median, time_interleaved

STEPS = 128
ORDER = 2
L2 = 0.5
LOOP_FEATURES = 64
REFINE = 17
EPOCH = 1_700_000_000
PERIODS_H = (12.0, 24.0, 26.3, 168.0)


def make_history(features: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    times = EPOCH + np.sort(rng.integers(0, 28 * 86400, (features, STEPS)), axis=1)
    period = 3600.0 * rng.choice(PERIODS_H, features)
    phase = rng.uniform(0, 2 * np.pi, features)
    logit = -0.5 + 2.0 * np.cos(2 * np.pi * (times - EPOCH) / period[:, None] + phase[:, None])
    states = (rng.random((features, STEPS)) < 1 / (1 + np.exp(-logit))).astype(np.int8)
    return tj.History.from_events(times, states), (times, states)


def loop_fit(times, states):
    """Per-feature fits; returns the objective reached by each."""
    optimize = require("scipy.optimize", "the periodic benchmark's baseline")
    candidates = 2 * np.pi / default_periods(604800)
    spacing = 2 * np.pi / 604800
    objectives = []
    for row_times, row_states in zip(times, states):
        t = row_times.astype(np.float64)
        centre, half = 0.5 * (t[0] + t[-1]), max(0.5 * (t[-1] - t[0]), 1.0)
        t = t - centre
        x = (row_states == 1).astype(np.float64)
        deviation = (x - x.mean()) / len(x)

        def power(frequencies):
            phase = np.outer(t, frequencies)
            return (deviation @ np.cos(phase)) ** 2 + (deviation @ np.sin(phase)) ** 2

        strongest = candidates[np.argsort(-power(candidates), kind="stable")[:ORDER]]
        nearby = strongest[:, None] + np.linspace(-0.5, 0.5, REFINE)[None, :] * spacing
        start = nearby[np.arange(ORDER), np.argmax(power(nearby.ravel()).reshape(ORDER, REFINE),
                                                   axis=1)]
        initial = np.concatenate([[np.log((x.sum() + 0.5) / (len(x) - x.sum() + 0.5))],
                                  np.zeros(2 * ORDER), start * half])

        def objective(parameters):
            a0, a, b = parameters[0], parameters[1:1 + ORDER], parameters[1 + ORDER:1 + 2 * ORDER]
            frequencies = parameters[1 + 2 * ORDER:] / half
            phase = np.outer(t, frequencies)
            cos, sin = np.cos(phase), np.sin(phase)
            z = a0 + cos @ a + sin @ b
            residual = 1 / (1 + np.exp(-z)) - x
            value = np.sum(np.logaddexp(0, z) - x * z) + L2 * (a0 ** 2 + a @ a + b @ b)
            gradient = np.concatenate([
                [residual.sum() + 2 * L2 * a0], residual @ cos + 2 * L2 * a,
                residual @ sin + 2 * L2 * b,
                ((residual * t) @ (b * cos - a * sin)) / half])
            return value, gradient

        result = optimize.minimize(objective, initial, jac=True, method="L-BFGS-B")
        # The model's rule: a frequency within the data's resolution of its FreMEn candidate goes
        # back to it, then the coefficients are fitted again at the final frequencies.
        theta = result.x[1 + 2 * ORDER:]
        grid = strongest * half
        theta = np.where(np.abs(theta - grid) < np.pi, grid, theta)

        def coefficients_only(coefficients):
            value, gradient = objective(np.concatenate([coefficients, theta]))
            return value, gradient[:1 + 2 * ORDER]

        refit = optimize.minimize(coefficients_only, result.x[:1 + 2 * ORDER], jac=True,
                                  method="L-BFGS-B")
        objectives.append(refit.fun)
    return np.array(objectives)


def kernel_objectives(state, times, states):
    """The objective that the fit in `state` reaches on each feature (float64, from the state)."""
    stats = jax.tree_util.tree_map(np.asarray, state.stats)
    features = len(times)
    centre = stats.centre[:features, None].astype(np.float64)
    t = times - state.reference - centre
    phase = t[:, :, None] * stats.frequencies[:features, None, :]
    z = (stats.intercept[:features, None]
         + np.sum(np.cos(phase) * stats.coefficients[:features, None, 0], axis=2)
         + np.sum(np.sin(phase) * stats.coefficients[:features, None, 1], axis=2))
    x = (states == 1)
    penalty = L2 * (stats.intercept[:features] ** 2
                    + np.sum(stats.coefficients[:features] ** 2, axis=(1, 2)))
    return np.sum(np.logaddexp(0, z) - x * z, axis=1) + penalty


def run(sizes, repeats) -> list[Row]:
    rows = []
    model = tj.models.periodic(order=ORDER, l2=L2)
    for features in sizes:
        history, (times, states) = make_history(features)
        kernel = jax.jit(model.kernel.update)
        obs = device_observations(history, bucket(features), history.origin)
        stats = model.init(features).stats
        calls = {"fit": lambda: tj.fit(model, history).stats,
                 "kernel": lambda: kernel(stats, obs)}
        first = {name: time_interleaved({name: call}, 1)[name][0] for name, call in calls.items()}
        seconds = time_interleaved(calls, repeats)
        subset = min(features, LOOP_FEATURES)
        start = time.perf_counter()
        loop_objective = loop_fit(times[:subset], states[:subset])
        loop_s = (time.perf_counter() - start) * features / subset
        ours = kernel_objectives(tj.fit(model, history), times[:subset], states[:subset])
        notes = {"steps": STEPS, "order": ORDER, "padded_features": bucket(features),
                 "loop_features": subset, "loop": "numpy start + scipy L-BFGS-B per feature",
                 "mean_objective_kernel": float(ours.mean()),
                 "mean_objective_loop": float(loop_objective.mean()),
                 "kernel_at_least_as_good": float(np.mean(ours <= loop_objective + 1e-3)),
                 "device": str(jax.devices()[0]), "repeats": repeats}
        for case in ("fit", "kernel"):
            rows.append(Row("periodic", case, features, STEPS, first[case], median(seconds[case]),
                            loop_s, seconds[case], [loop_s], dict(notes)))
        del history, times, states, obs, stats, calls
    return rows
