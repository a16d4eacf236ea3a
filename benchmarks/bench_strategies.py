"""Selection strategies inside every local map, against one lax.top_k and against numpy.

Scores: F float32 normal scores in maps of 200 features listed map by map (5,000 maps for 1e6
features); n = 100 (half a map), p = 0.5. Per size:

- `n_best`, `quantile`, `monte_carlo`: `tj.strategies.*` as a user calls them (host checks,
  padding, transfer included); `... kernel`: the same compiled inside `jax.jit` on device arrays
  (what the repeat step runs). `n_best kernel, ties`: integer scores 0..9, so that every map breaks
  ties by the index.
- `lax.top_k k=n`: one `lax.top_k` of the n best over all the scores (no maps): the yardstick of
  the target (per-map selection within 3x of it); `lax.top_k k=n x maps`: as many as the per-map
  selection keeps; `lax.sort 3 keys`: one sort by (map, -score, index), the textbook way.
- numpy: the same per-map selection vectorised: `np.lexsort` by (map, -score) (stable: ties by the
  index), the rank inside the map, `rank < n`; the quantile from the ascending order statistic
  x_ceil(p (s - 1)) of each map; Monte-Carlo with the kernel's exponential noise (drawn on the
  host beforehand, not timed).

Results are checked against numpy's. Candidates of a size run interleaved (same background load);
figures are medians.

Run: python -m benchmarks strategies --sizes 1e4,1e5,1e6 --repeats 9
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

import tempjax as tj

from ._harness import Row, median, time_interleaved

FEATURES_PER_MAP = 200
N = 100
P = 0.5


def numpy_n_best(scores, groups, n):
    order = np.lexsort((-scores, groups))
    sorted_groups = groups[order]
    starts = np.searchsorted(sorted_groups, sorted_groups, side="left")
    keep = np.zeros(len(scores), bool)
    keep[order] = np.arange(len(scores)) - starts < n
    return keep


def numpy_quantile(scores, groups, p):
    order = np.lexsort((scores, groups))
    sorted_groups = groups[order]
    sizes = np.bincount(groups)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    rank = np.ceil(p * (sizes - 1)).astype(np.int64)
    present = sizes > 0
    threshold = np.full(len(sizes), np.inf, np.float32)
    threshold[present] = scores[order][starts[present] + rank[present]]
    del sorted_groups
    return scores >= threshold[groups]


def numpy_monte_carlo(scores, groups, n, exponential, eps=tj.strategies.DEFAULT_EPS):
    """The exponential race: the n largest weight / E of every map (E: Exp(1) noise)."""
    lowest = np.full(groups.max() + 1, np.inf, np.float32)
    np.minimum.at(lowest, groups, scores)
    return numpy_n_best((scores - lowest[groups] + np.float32(eps)) / exponential, groups, n)


MIX_GAMMA = np.uint64(0x9E3779B97F4A7C15)


def _mix64(z):
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def kernel_exponential(key, features: int) -> np.ndarray:
    """The Exp(1) noise E = -log(u) that the Monte-Carlo kernel running here (C++ on a CPU where
    built, else pure JAX) draws from `key` for a row of `features`, for numpy's Monte-Carlo: the
    C++ kernels' uniforms as kernels.cc documents them (SplitMix64 seeded by the key's words,
    element c is (2k + 1) / 2**24 for k the top 23 bits of output c + 1), else 1 / the pure-JAX
    keys of unit weights (scores 0 with eps 1: weight 1, scale 1)."""
    S = tj.strategies
    if tj._native.on_host():
        words = np.asarray(jax.random.key_data(key)).astype(np.uint64).reshape(-1)
        seed = np.uint64(0)
        with np.errstate(over="ignore"):
            for i in range(0, len(words), 2):
                chunk = (words[i] << np.uint64(32) | words[i + 1] if i + 1 < len(words)
                         else words[i])
                seed = _mix64((seed ^ chunk) + MIX_GAMMA)
            bits = _mix64(seed + (np.arange(features, dtype=np.uint64) + np.uint64(1)) * MIX_GAMMA)
        uniform = ((bits >> np.uint64(40)) | np.uint64(1)).astype(np.float64) * 2.0 ** -24
        return (-np.log(uniform)).astype(np.float32)

    def unit_keys(scores):
        segments = S._segments(S._JAX_KERNELS, scores.shape, None, 1)
        return S._perturbed_jax(scores, key, segments, 1.0)

    keys = jax.jit(unit_keys)(jnp.zeros((1, features), jnp.float32))
    return (1.0 / np.asarray(keys, np.float64)).astype(np.float32)


def run(sizes, repeats) -> list[Row]:
    rows = []
    S = tj.strategies
    for features in sizes:
        rng = np.random.default_rng(0)
        maps = max(1, features // FEATURES_PER_MAP)
        groups = np.minimum(np.arange(features) // FEATURES_PER_MAP, maps - 1).astype(np.int32)
        scores = rng.standard_normal(features).astype(np.float32)
        tied = rng.integers(0, 10, features).astype(np.float32)
        key = jax.random.key(1)
        device_scores, device_tied = jax.device_put(scores), jax.device_put(tied)
        device_groups = jax.device_put(groups)
        kept = int(np.minimum(np.bincount(groups), N).sum())

        n_best = jax.jit(lambda s, g: S.n_best(s, N, g, num_groups=maps))
        quantile = jax.jit(lambda s, g: S.quantile(s, P, g, num_groups=maps))
        monte_carlo = jax.jit(lambda s, g: S.monte_carlo(s, N, key, g, num_groups=maps))
        top_n = jax.jit(lambda s: lax.top_k(s, N))
        top_kept = jax.jit(lambda s: lax.top_k(s, kept))
        sort = jax.jit(lambda s, g: lax.sort((g, -s, jnp.arange(len(s), dtype=jnp.int32)),
                                             num_keys=3))
        exponential = kernel_exponential(key, features)

        calls = {
            "n_best": lambda: S.n_best(scores, N, groups, maps),
            "n_best kernel": lambda: n_best(device_scores, device_groups),
            "n_best kernel, ties": lambda: n_best(device_tied, device_groups),
            "quantile": lambda: S.quantile(scores, P, groups, maps),
            "quantile kernel": lambda: quantile(device_scores, device_groups),
            "monte_carlo": lambda: S.monte_carlo(scores, N, key, groups, maps),
            "monte_carlo kernel": lambda: monte_carlo(device_scores, device_groups),
            "lax.top_k k=n": lambda: top_n(device_scores),
            "lax.top_k k=n x maps": lambda: top_kept(device_scores),
            "lax.sort 3 keys": lambda: sort(device_scores, device_groups),
            "numpy n_best": lambda: numpy_n_best(scores, groups, N),
            "numpy n_best, ties": lambda: numpy_n_best(tied, groups, N),
            "numpy quantile": lambda: numpy_quantile(scores, groups, P),
            "numpy monte_carlo": lambda: numpy_monte_carlo(scores, groups, N, exponential),
        }
        first = {name: time_interleaved({name: call}, 1)[name][0]
                 for name, call in calls.items() if not name.startswith("numpy")}
        for ours, reference in (("n_best kernel", "numpy n_best"),
                                ("n_best kernel, ties", "numpy n_best, ties"),
                                ("quantile kernel", "numpy quantile")):
            np.testing.assert_array_equal(np.asarray(calls[ours]()), calls[reference](),
                                          err_msg=f"{ours} at {features} features")
        # The noise recovered from the kernel's keys may be a float32 rounding off: a map's n-th
        # and next draws may swap where their keys are that close.
        drawn, expected = np.asarray(calls["monte_carlo kernel"]()), calls["numpy monte_carlo"]()
        np.testing.assert_array_equal(np.bincount(groups[drawn], minlength=maps),
                                      np.bincount(groups[expected], minlength=maps))
        assert (drawn != expected).sum() <= 2 * max(1, features // 100_000), (
            f"monte_carlo kernel at {features} features: {(drawn != expected).sum()} differ")
        seconds = time_interleaved(calls, repeats)
        top_k = median(seconds["lax.top_k k=n"])
        notes = {"maps": maps, "features_per_map": FEATURES_PER_MAP, "n": N, "p": P,
                 "kept": kept, "top_k_s": top_k, "device": str(jax.devices()[0]),
                 "repeats": repeats}
        numpy_of = {"n_best": "numpy n_best", "n_best kernel": "numpy n_best",
                    "n_best kernel, ties": "numpy n_best, ties", "quantile": "numpy quantile",
                    "quantile kernel": "numpy quantile", "monte_carlo": "numpy monte_carlo",
                    "monte_carlo kernel": "numpy monte_carlo",
                    "lax.sort 3 keys": "numpy n_best"}
        for name in first:
            runs = seconds[name]
            reference = numpy_of.get(name)
            numpy_runs = seconds[reference] if reference else []
            rows.append(Row("strategies", name, features, 1, first[name], median(runs),
                            median(numpy_runs) if reference else None, runs, numpy_runs,
                            {**notes, "x_top_k": median(runs) / top_k}))
    return rows
