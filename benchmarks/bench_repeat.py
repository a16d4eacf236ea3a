"""The whole repeat step (predict + select + vote + label + update) for a route, against numpy.

Route: F features in maps of 200 (5,000 maps for 1e6 features), listed map by map; the `sum`
model fitted on 16 earlier traversals; one traversal: every map visited, 45% of the features
matched, the matches of a map agreeing on its shift (+- 3 px) 80% of the time, the others spread
over the image. Strategy: n_best with n = 100 (half a map). Per size:

- `repeat_step`: `tj.repeat_step(model, state, 'n_best:100', visits)` as a user calls it (host
  checks, padding, transfers included): one compiled call for the whole route;
- `step kernel`: the same compiled step on device arrays (`tempjax.repeat.step` inside
  `jax.jit`), what every iteration of `replay`'s `lax.scan` runs;
- `replay x8 / 8`: eight traversals in one `tj.replay` call (one `lax.scan`), per traversal.
- numpy: the same step vectorised for the sum model: scores n+ - n-, per-map n best by
  `np.lexsort`, the vote by `np.bincount` over map x bin, labels against the winning bin, the
  counts updated.

Selections, labels and updated scores are checked against numpy's. Candidates run interleaved;
medians. Observations per feature: 1 (one traversal).

Run: python -m benchmarks repeat --sizes 1e4,1e5,1e6 --repeats 7
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import tempjax as tj
from tempjax import repeat

from ._harness import Row, median, time_interleaved

FEATURES_PER_MAP = 200
N = 100
TRAINING = 16
EPOCH = 1_700_000_000
BINS, WIDTH, TOLERANCE = 41, 20.0, 30.0


def make_route(features: int, traversals: int, seed: int = 0):
    """(training History, Visits of `traversals` later traversals)."""
    rng = np.random.default_rng(seed)
    maps = max(1, features // FEATURES_PER_MAP)
    feature_map = np.minimum(np.arange(features) // FEATURES_PER_MAP, maps - 1).astype(np.int32)
    times = EPOCH + np.sort(rng.integers(0, 30 * 86400, (maps, TRAINING + traversals)), axis=1)
    states = rng.choice(np.array([-1, 0, 1], np.int8), (features, TRAINING), p=[0.15, 0.4, 0.45])
    history = tj.History.from_maps(times[:, :TRAINING], states, feature_map)
    shape = (traversals, features)
    matched = rng.random(shape) < 0.45
    shifts = rng.normal(0, 40, (traversals, maps)).astype(np.float32)
    agree = rng.random(shape) < 0.8
    dx = np.where(agree, shifts[:, feature_map] + rng.normal(0, 3, shape),
                  rng.uniform(-700, 700, shape)).astype(np.float32)
    visits = repeat.Visits(times[:, TRAINING:].T, matched, dx, feature_map, expected=shifts)
    return history, visits


def numpy_step(matched_counts, mismatched_counts, feature_map, matched, dx, n):
    """(selected, labels, new counts) of the sum model's repeat step."""
    maps = feature_map.max() + 1
    scores = (matched_counts - mismatched_counts).astype(np.float32)
    order = np.lexsort((-scores, feature_map))
    starts = np.searchsorted(feature_map[order], feature_map[order], side="left")
    selected = np.zeros(len(scores), bool)
    selected[order] = np.arange(len(scores)) - starts < n
    voting = selected & matched
    bins = np.clip(np.floor((dx + np.float32(WIDTH / 2)) / np.float32(WIDTH)) + BINS // 2,
                   0, BINS - 1).astype(np.int64)
    histogram = np.bincount((feature_map * BINS + bins)[voting], minlength=maps * BINS)
    winner = histogram.reshape(maps, BINS).argmax(axis=1)
    centre = ((winner - BINS // 2) * WIDTH).astype(np.float32)
    agrees = matched & (np.abs(dx - centre[feature_map]) < TOLERANCE)
    labels = np.where(matched, np.where(agrees, 1, -1), 0).astype(np.int8)
    return (selected, labels, matched_counts + (labels == 1),
            mismatched_counts + (labels == -1))


def run(sizes, repeats) -> list[Row]:
    rows = []
    model = tj.models.sum()
    strategy = tj.strategies.strategy("n_best", N)
    settings = repeat.RepeatSettings()
    for features in sizes:
        history, visits = make_route(features, 8)
        state = tj.fit(model, history)
        one = visits[0]
        prepared = repeat._prepare(model, state, strategy, one, None, settings)
        device_visit = jax.tree_util.tree_map(lambda array: array[0], prepared.visits)
        kernel = jax.jit(lambda strategy, groups, stats, visit, key: repeat.step(
            model.kernel, prepared.settings, prepared.num_maps, strategy, groups, stats, visit,
            key))
        key = jax.random.key(0)
        counts = [np.asarray(leaf)[:features] for leaf in state.stats]
        calls = {
            "repeat_step": lambda: tj.repeat_step(model, state, strategy, one),
            "step kernel": lambda: kernel(prepared.strategy, prepared.groups, state.stats,
                                          device_visit, key),
            "replay x8": lambda: tj.replay(model, state, strategy, visits),
            "numpy": lambda: numpy_step(*counts, visits.feature_map, one.matched[0],
                                        one.dx[0], N),
        }
        first = {name: time_interleaved({name: call}, 1)[name][0]
                 for name, call in calls.items() if name != "numpy"}
        new_state, outcome = calls["repeat_step"]()
        selected, labels, matched_counts, mismatched_counts = calls["numpy"]()
        np.testing.assert_array_equal(np.asarray(outcome.selected), selected)
        np.testing.assert_array_equal(np.asarray(outcome.labels), labels)
        np.testing.assert_array_equal(np.asarray(model.predict(new_state, 0.0)),
                                      matched_counts - mismatched_counts)
        seconds = time_interleaved(calls, repeats)
        seconds["replay x8"] = [value / len(visits) for value in seconds["replay x8"]]
        notes = {"maps": prepared.num_maps - 1, "features_per_map": FEATURES_PER_MAP, "n": N,
                 "model": model.name, "device": str(jax.devices()[0]), "repeats": repeats}
        for name, label in (("repeat_step", "repeat_step"), ("step kernel", "step kernel"),
                            ("replay x8", "replay x8 / 8")):
            rows.append(Row("repeat", label, features, 1, first[name], median(seconds[name]),
                            median(seconds["numpy"]), seconds[name], seconds["numpy"],
                            dict(notes)))
    return rows
