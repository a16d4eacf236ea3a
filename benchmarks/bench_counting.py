"""The counting and sliding-average models against numpy and against one streaming pass over the states.

Histories: map layout, F features x 128 visits, 200 features per map, listed map by map (as
`tempjax.datasets` builds them), 90% of the visits made, states -1/0/+1 at random, unix-second
times over eight weeks. Per size and model (sum, weighted_sum(2), sliding_average(43200)):

- `fit+predict`: `tj.fit(model, history)` then `model.predict(state, t)`, what a user calls: the host
  wrapper (validation, padding, transfers, slicing) included.
- `kernel`: `model.kernel.update` + `model.kernel.predict` compiled together, on arrays already on the
  device; the difference to `fit+predict` is the host wrapper's share.
- numpy: the same formula from the user's arrays (`visit_times`, `states`, `feature_map`,
  `visit_mask`), vectorised: `mask = visit_mask[feature_map]`, counts of `(states == 1) & mask` and
  `(states == -1) & mask`; for the sliding average the weights `exp((t - latest) / tau)` of every map
  (float64, latest visit of the map), gathered per feature as float32.
- stream: one pass over the int8 states, numpy `states.view(np.int64).sum()` and an XLA max-reduce;
  `/ stream` divides by the faster of the two.

All candidates of a size run interleaved, one call each per round, so that every one sees the same
background load; figures are medians over the rounds. The scores are checked against numpy's.

Run: python -m benchmarks counting --sizes 1e4,1e5,1e6 --repeats 15
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import tempjax as tj

from ._harness import Row, bare_kernel, median, time_interleaved

STEPS = 128
FEATURES_PER_MAP = 200
VISITED = 0.9
W = 2.0
TAU = 43200.0
EPOCH = 1_700_000_000


def make_history(features: int, seed: int = 0):
    """(history, the user's arrays (visit_times, states, feature_map, visit_mask))."""
    rng = np.random.default_rng(seed)
    maps = max(1, features // FEATURES_PER_MAP)
    visit_times = EPOCH + np.sort(rng.integers(0, 56 * 86400, (maps, STEPS)), axis=1)
    visit_mask = rng.random((maps, STEPS)) < VISITED
    feature_map = np.minimum(np.arange(features) // FEATURES_PER_MAP, maps - 1).astype(np.int32)
    states = rng.integers(-1, 2, (features, STEPS), dtype=np.int8)
    arrays = (visit_times, states, feature_map, visit_mask)
    return tj.History.from_maps(*arrays), arrays


def numpy_counts(states, feature_map, visit_mask):
    mask = visit_mask[feature_map]
    return ((states == 1) & mask).sum(axis=1), ((states == -1) & mask).sum(axis=1)


def numpy_sum(visit_times, states, feature_map, visit_mask):
    matched, mismatched = numpy_counts(states, feature_map, visit_mask)
    return (matched - mismatched).astype(np.float32)


def numpy_weighted_sum(visit_times, states, feature_map, visit_mask):
    matched, mismatched = numpy_counts(states, feature_map, visit_mask)
    return (matched - W * mismatched).astype(np.float32)


def numpy_sliding_average(visit_times, states, feature_map, visit_mask):
    latest = np.where(visit_mask, visit_times, -np.inf).max(axis=1, keepdims=True)
    weights = np.where(visit_mask, np.exp((visit_times - latest) / TAU), 0.0)
    numerator = (weights.astype(np.float32)[feature_map] * states).sum(axis=1)
    denominator = weights.sum(axis=1)[feature_map]
    return np.where(denominator > 0, numerator / np.where(denominator > 0, denominator, 1), 0.0)


MODELS = {
    "sum": (tj.models.sum, numpy_sum),
    "weighted_sum": (lambda: tj.models.weighted_sum(W), numpy_weighted_sum),
    "sliding_average": (lambda: tj.models.sliding_average(TAU), numpy_sliding_average),
}


def run(sizes, repeats) -> list[Row]:
    rows = []
    for features in sizes:
        history, arrays = make_history(features)
        query = float(arrays[0].max() + 3600)
        padded = history.observations(pad=True)
        states = padded.states[:features]  # the int8 bytes the kernels read, contiguous
        device_states = jax.device_put(states)
        stream_max = jax.jit(jnp.max)
        calls = {"stream numpy int64 sum": lambda: states.view(np.int64).sum(),
                 "stream xla max": lambda: stream_max(device_states)}
        first = {"stream xla max": _first_call(calls["stream xla max"])}
        checks = {}
        for name, (build, numpy_model) in MODELS.items():
            model = build()
            calls[f"{name} fit+predict"] = (
                lambda model=model: model.predict(tj.fit(model, history), query))
            kernel_call, kernel_args = bare_kernel(model, history, query)
            calls[f"{name} kernel"] = lambda f=kernel_call, a=kernel_args: f(*a)
            calls[f"{name} numpy"] = lambda f=numpy_model: f(*arrays)
            for case in ("fit+predict", "kernel"):
                first[f"{name} {case}"] = _first_call(calls[f"{name} {case}"])
            checks[name] = (calls[f"{name} fit+predict"], calls[f"{name} numpy"])
        for name, (ours, reference) in checks.items():
            np.testing.assert_allclose(np.asarray(ours()), reference(), rtol=1e-5, atol=1e-5,
                                       err_msg=f"{name} at {features} features")
        seconds = time_interleaved(calls, repeats)
        stream_s = min(median(seconds["stream numpy int64 sum"]),
                       median(seconds["stream xla max"]))
        notes = {"steps": STEPS, "features_per_map": FEATURES_PER_MAP, "padded_features":
                 len(padded.states), "device": str(jax.devices()[0]), "repeats": repeats}
        for name in ("stream numpy int64 sum", "stream xla max"):
            rows.append(Row("counting", name, features, STEPS, first.get(name, 0.0),
                            median(seconds[name]), None, seconds[name], [], dict(notes),
                            stream_s))
        for name in MODELS:
            numpy_runs = seconds[f"{name} numpy"]
            for case in ("fit+predict", "kernel"):
                runs = seconds[f"{name} {case}"]
                rows.append(Row("counting", f"{name} {case}", features, STEPS,
                                first[f"{name} {case}"], median(runs), median(numpy_runs), runs,
                                numpy_runs, dict(notes), stream_s))
        del history, arrays, padded, states, device_states, calls, checks
    return rows


def _first_call(call) -> float:
    """Seconds of the first call (it compiles)."""
    seconds = time_interleaved({"first": call}, 1)["first"]
    return seconds[0]
