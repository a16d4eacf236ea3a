"""The histogram vote over many maps at once, against numpy.

Matches: B maps x K = 1000 match slots (a size is B x K, so 1e7 is 1e4 maps), 70% of the slots
are matches; per map 40% of the matches agree on a shift (+- 3 px), the rest are spread over the
image. Per size:

- `vote [B, K]`: `tj.heading.histogram_vote(dx, mask)` on numpy arrays as a user calls it (host
  checks included; on a CPU the C++ kernel votes on the arrays as they are, elsewhere they are
  padded and transferred); `vote kernel [B, K]`: `tj.heading.vote` inside `jax.jit` on device
  arrays.
- `vote kernel, groups`: the same matches as one [B K] row with the map of every match
  (`groups`), the layout of a route's features (what the repeat step runs).
- numpy: the same rule vectorised: bins `clip(floor((dx + 10) / 20) + 20, 0, 40)`, one
  `np.bincount` over map x bin, `argmax`, the inlier mask, per-map sums.

Histograms, winners and inliers are checked against numpy's. Candidates run interleaved; medians.

Run: python -m benchmarks heading --sizes 1e5,1e6,1e7 --repeats 7
"""
from __future__ import annotations

import jax
import numpy as np

import tempjax as tj

from ._harness import Row, median, time_interleaved

MATCHES_PER_MAP = 1000
BINS, WIDTH, TOLERANCE, MIN_INLIERS = 41, 20.0, 30.0, 3


def numpy_vote(dx, mask):
    maps = len(dx)
    bins = np.clip(np.floor((dx + np.float32(WIDTH / 2)) / np.float32(WIDTH)) + BINS // 2,
                   0, BINS - 1).astype(np.int64)
    slots = (np.arange(maps)[:, None] * BINS + bins)[mask]
    histogram = np.bincount(slots, minlength=maps * BINS).reshape(maps, BINS)
    winner = histogram.argmax(axis=1)
    centre = ((winner - BINS // 2) * WIDTH).astype(np.float32)
    inliers = mask & (np.abs(dx - centre[:, None]) < TOLERANCE)
    count = inliers.sum(axis=1)
    total = np.where(inliers, dx, 0).sum(axis=1)
    shift = np.where(count >= MIN_INLIERS, total / np.maximum(count, 1), 0.0)
    return shift, winner, histogram, inliers


def make_matches(maps: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    shape = (maps, MATCHES_PER_MAP)
    true_shift = rng.normal(0, 60, (maps, 1)).astype(np.float32)
    agree = rng.random(shape) < 0.4
    dx = np.where(agree, true_shift + rng.normal(0, 3, shape),
                  rng.uniform(-700, 700, shape)).astype(np.float32)
    return dx, rng.random(shape) < 0.7


def run(sizes, repeats) -> list[Row]:
    rows = []
    H = tj.heading
    settings = H.VoteSettings(BINS, WIDTH, TOLERANCE, MIN_INLIERS)
    for size in sizes:
        maps = max(1, size // MATCHES_PER_MAP)
        dx, mask = make_matches(maps)
        device_dx, device_mask = jax.device_put(dx), jax.device_put(mask)
        groups = np.repeat(np.arange(maps, dtype=np.int32), MATCHES_PER_MAP)
        flat_dx, flat_mask = device_dx.reshape(-1), device_mask.reshape(-1)
        device_groups = jax.device_put(groups)
        dense = jax.jit(lambda d, m: H.vote(d, m, H.Rows(), settings))
        grouped = jax.jit(lambda d, m, g: H.vote(d, m, H.Rows(g, maps), settings))
        calls = {
            "vote [B, K]": lambda: H.histogram_vote(dx, mask),
            "vote kernel [B, K]": lambda: dense(device_dx, device_mask),
            "vote kernel, groups": lambda: grouped(flat_dx, flat_mask, device_groups),
            "numpy": lambda: numpy_vote(dx, mask),
        }
        first = {name: time_interleaved({name: call}, 1)[name][0]
                 for name, call in calls.items() if name != "numpy"}
        shift, winner, histogram, inliers = calls["numpy"]()
        for name in first:
            vote = calls[name]()
            np.testing.assert_array_equal(np.asarray(vote.histogram).reshape(histogram.shape),
                                          histogram, err_msg=name)
            np.testing.assert_array_equal(np.asarray(vote.winner).reshape(winner.shape), winner,
                                          err_msg=name)
            np.testing.assert_array_equal(np.asarray(vote.inliers).reshape(inliers.shape),
                                          inliers, err_msg=name)
            np.testing.assert_allclose(np.asarray(vote.shift).reshape(shift.shape), shift,
                                       rtol=1e-4, atol=1e-3, err_msg=name)
        seconds = time_interleaved(calls, repeats)
        notes = {"maps": maps, "matches_per_map": MATCHES_PER_MAP, "device":
                 str(jax.devices()[0]), "repeats": repeats}
        for name in first:
            rows.append(Row("heading", name, maps, MATCHES_PER_MAP, first[name],
                            median(seconds[name]), median(seconds["numpy"]), seconds[name],
                            seconds["numpy"], dict(notes)))
    return rows
